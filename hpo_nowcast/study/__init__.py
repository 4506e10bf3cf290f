"""Studies: one study and its final model, each module one job.

``definitions`` (search spaces, samplers, pruners, budgets) -> ``attrs`` (every key a study
stores) -> ``storage`` (the RDB storage) and ``artifacts`` (the artifact store, a folder or
S3) -> ``front`` (the Pareto front) -> ``plan`` (one study, opened on its storage) ->
``grid_once`` (each grid point once) and ``ladder`` -> ``objective`` (one trial) ->
``processes`` and ``progress`` (worker processes and what they report) -> ``workers`` and
``climb`` (the ladder's rungs) -> ``run`` (``study``) -> ``tables``; then ``lookups`` (the
study, its trials, the model to take), ``refit_record`` and ``refit`` (the final model),
``evaluate``, ``export``, ``importance``, ``stopping``. Above it, :mod:`hpo_nowcast.experiments`
runs many studies.
"""
