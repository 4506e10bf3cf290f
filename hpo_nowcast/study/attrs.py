"""Every key a study stores, with who writes it and who reads it, and the schema version.

Study user attributes (``study.user_attrs``):

=====================  =====================================  ==============================
key                    written by                             read by
=====================  =====================================  ==============================
``schema``             ``plan.open_study``                    a later schema's migration
``fingerprint``        ``plan.open_study``                    ``plan.open_study`` (resume)
``baselines``          ``plan.open_study``                    ``tables``, ``front``, compare
``sampler``            ``plan.open_study``                    the dashboard (a person)
``budget``             ``plan.open_study``                    the dashboard
``definition``         ``plan.open_study``                    the dashboard
``ladder``             ``plan.open_study`` (a ladder)         the dashboard
``latency_cost_model`` ``plan.open_study`` (two objectives)   ``objective``
``run_folder``         ``plan.open_study``                    :func:`study_paths`
``refit``              ``refit.refit_study``                  ``lookups.refit_record``
``report``             ``evaluate.evaluate_study``            ``evaluate.evaluated_table2``
``calibrated``         ``evaluate.evaluate_study``            :func:`calibrated_model` (export)
``front_artifact``     ``front.write_front``                  a person (the front's trials)
``stopped_below_noise````stopping.StopBelowNoise``             a person
``sampler:H:P:W``      ``plan.connect_study`` (a joiner)      a person replaying its draws
=====================  =====================================  ==============================

Trial user attributes (``trial.user_attrs``), all written by ``objective`` unless named:

- ``checkpoint``: the trial's model (read by ``lookups``, ``workers.keep_best_checkpoints``);
- ``epochs``, ``train_seconds``, ``cpu_seconds``, ``parameters``, ``val_nrmse``,
  ``val_nrmse_mean``: what it trained (``tables``, ``front``, ``refit``, ``compare``);
- ``point_seconds``: a ladder point's seconds so far (``objective``, the next rung);
- ``fail_reason``, ``interrupted``: why it failed, or that it was stopped (``grid_once``);
- ``latency``, ``latency_gflop``, ``latency_ms``, ``over_latency_limit``: two objectives
  (``front``, ``tables``);
- ``rung``, ``point``, ``continues``, ``state``: a ladder's trial, by ``climb`` and ``objective``
  (``climb``, ``tables``, ``objective``); ``final_rung``: a trial of a study's final rung, the
  number of the search trial whose configuration it trains at the refit's budget
  (``final_rung``; read by ``objective``, ``grid_once``, ``front.rank``); ``skipped``: a grid
  trial that ran nothing (``grid_once``, by ``grid_once``).

Files go to the artifact store (:mod:`hpo_nowcast.study.artifacts`); the Optuna artifact
records of the files attached to a study or trial are system attributes (``artifacts:<id>``),
as ``optuna.artifacts.upload_artifact`` writes them.

Paths are recorded relative to the runs root where they lie under it
(:func:`hpo_nowcast.paths.portable`), records relative to the records root
(:func:`hpo_nowcast.models.checkpoint.save_checkpoint`).
"""

from __future__ import annotations

from pathlib import Path

import optuna

from hpo_nowcast.paths import RunPaths, StudyPaths, located, portable

#: The version of what a study stores; 2: files in the artifact store by path, records by
#: name. A study of version 1 (no ``schema`` key) still reads: see :data:`PRE_SCHEMA_2`.
SCHEMA = 2

# Study user attributes.
SCHEMA_KEY = "schema"
FINGERPRINT = "fingerprint"
BASELINES = "baselines"
SAMPLER = "sampler"
BUDGET = "budget"
DEFINITION = "definition"
LADDER = "ladder"
COST_MODEL = "latency_cost_model"
RUN_FOLDER = "run_folder"
REFIT = "refit"
REPORT = "report"
CALIBRATED = "calibrated"
FRONT = "front_artifact"
STOPPED = "stopped_below_noise"
JOINED = "sampler:{host}:{pid}:{worker}"

# Trial user attributes.
CHECKPOINT = "checkpoint"
EPOCHS = "epochs"
TRAIN_SECONDS = "train_seconds"
CPU_SECONDS = "cpu_seconds"
POINT_SECONDS = "point_seconds"
PARAMETERS = "parameters"
VAL_NRMSE = "val_nrmse"
VAL_NRMSE_MEAN = "val_nrmse_mean"
FAIL_REASON = "fail_reason"
INTERRUPTED = "interrupted"
LATENCY = "latency"
LATENCY_GFLOP = "latency_gflop"
LATENCY_MS = "latency_ms"
OVER_LIMIT = "over_latency_limit"
RUNG, POINT, CONTINUES, STATE = "rung", "point", "continues", "state"
FINAL_RUNG = "final_rung"  # the search trial whose configuration a final-rung trial trains
SKIPPED = "skipped"

#: What a study of schema 1 (written before the artifact store keyed files by path) holds
#: that schema 2 does not: a trial's checkpoint as an Optuna artifact under a random id.
#: The one pre-release fallback: :func:`legacy_checkpoint_id`.
PRE_SCHEMA_2 = {"checkpoint_artifact": "a trial's checkpoint id in the artifact store"}


def legacy_checkpoint_id(trial: optuna.trial.FrozenTrial) -> str | None:
    """The artifact id a schema-1 study gave the trial's checkpoint (None in schema 2)."""
    return trial.user_attrs.get("checkpoint_artifact")


def record(study: optuna.Study, key: str, path: Path, *, root: Path) -> None:
    """Record where a command wrote something, relative to the runs root ``root``."""
    value = portable(path, root)
    if study.user_attrs.get(key) != value:
        study.set_user_attr(key, value)


def recorded(study: optuna.Study, key: str, root: Path) -> Path | None:
    value = study.user_attrs.get(key)
    return located(value, root) if value else None


def study_paths(study: optuna.Study, runs: RunPaths) -> StudyPaths:
    """A study's folder as ``study`` recorded it; else (a study not made by ``study``) where
    ``study`` would put it, ``<runs root>/<name>``."""
    folder = recorded(study, RUN_FOLDER, runs.root)
    return StudyPaths(folder) if folder is not None else runs.study(study.study_name)


def record_calibrated(study: optuna.Study, trial: int, path: Path, *, root: Path) -> None:
    """Record the calibrated model ``evaluate`` wrote for ``trial``."""
    models = dict(study.user_attrs.get(CALIBRATED, {}))
    models[str(trial)] = portable(path, root)
    study.set_user_attr(CALIBRATED, models)


def calibrated_model(study: optuna.Study, trial: int, root: Path) -> Path | None:
    """The calibrated model of ``trial`` as ``evaluate`` recorded it; None if none."""
    value = study.user_attrs.get(CALIBRATED, {}).get(str(trial))
    return located(value, root) if value else None
