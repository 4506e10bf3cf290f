"""Studies: the workflows over many trainings, each module one job.

``definitions`` (search spaces, samplers, pruners, budgets) -> ``plan`` (one study, opened on
its storage) -> ``storage`` -> ``grid_once`` (each grid point once) -> ``objective`` ->
``workers`` and ``climb`` (the ladder's rungs, ``ladder``) -> ``run`` -> ``tables``; then
``refit``, ``evaluate`` and ``export`` of a study, ``compare``, ``front``, ``reproduce``.
The last stage: it may import every stage below it.
"""
