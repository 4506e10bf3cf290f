"""Experiments: what runs many studies, and writes them up.

``compare`` (grid, random search and Bayesian optimization at equal CPU seconds) ->
``compare_report``; ``reproduce_plan`` (the paper's experiment, planned) -> ``reproduce``
(run: per cell a grid study, its refit and its evaluation) -> ``reproduce_report``. The
stage above :mod:`hpo_nowcast.study`: it may import every stage below it.
"""
