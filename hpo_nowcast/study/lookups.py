"""The study lookups every later command makes: the study, its trials, the model to take.

``load_study`` opens a study by name; ``complete_trial``, ``best_trials`` and ``final_trial``
pick its trials; ``refit_record`` reads what ``refit`` recorded; ``trial_checkpoint`` and
``model_source`` find a trial's model on this host, fetched from the artifact store where
another host wrote it.
"""

from __future__ import annotations

from pathlib import Path

import optuna

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import RunPaths, located
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import CHECKPOINT, REFIT, legacy_checkpoint_id
from hpo_nowcast.study.front import is_multi_objective, pareto_front, rank
from hpo_nowcast.study.refit_record import RefitRecord, describe
from hpo_nowcast.study.storage import open_storage


def load_study(paths: RunPaths, name: str) -> tuple[optuna.Study, optuna.storages.BaseStorage]:
    """The study ``name`` in the storage of ``paths``, and that storage."""
    storage_url = paths.existing_storage()
    storage = open_storage(storage_url)
    try:
        return optuna.load_study(study_name=name, storage=storage), storage
    except KeyError:
        names = ", ".join(s.study_name for s in optuna.get_all_study_summaries(storage)) or "none"
        raise NowcastError(f"no study '{name}' in {storage_url} (studies there: {names})") from None


def complete_trial(study: optuna.Study, number: int) -> optuna.trial.FrozenTrial:
    """A complete trial of a study by number."""
    matching = [t for t in study.get_trials(deepcopy=False) if t.number == number]
    if not matching or matching[0].state != optuna.trial.TrialState.COMPLETE:
        raise NowcastError(f"study '{study.study_name}': no complete trial {number}")
    return matching[0]


def best_trials(study: optuna.Study, top: int) -> list[optuna.trial.FrozenTrial]:
    """The ``top`` complete trials with the lowest validation loss (a final rung's first,
    :func:`~hpo_nowcast.study.front.rank`); with two objectives, the
    first ``top`` of the Pareto front by loss (a trial off the front is beaten on both)."""
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        raise NowcastError(f"study '{study.study_name}' has no complete trial yet")
    if is_multi_objective(study):
        return pareto_front(study)[:top]
    return sorted(complete, key=rank)[:top]


def refit_record(study: optuna.Study, store: ArtifactStore) -> RefitRecord | None:
    """The study's refit record (fetched from the artifact store where another host wrote
    it), or None before any refit."""
    path = study.user_attrs.get(REFIT)
    record = store.get(located(path, store.root)) if path else None
    return RefitRecord.load(record, store.root) if record is not None and record.is_file() else None


def final_trial(
    study: optuna.Study, store: ArtifactStore, number: int | None = None
) -> optuna.trial.FrozenTrial:
    """The trial a command takes: ``number``; else the best refit configuration's; else the
    best trial."""
    if number is not None:
        return complete_trial(study, number)
    record = refit_record(study, store)
    if record is not None and record.runs:
        return complete_trial(study, record.choose().trial)
    return best_trials(study, 1)[0]


def trial_checkpoint(trial: optuna.trial.FrozenTrial, store: ArtifactStore) -> Path:
    """A trial's checkpoint file on this host: where the trial wrote it, fetched from the
    artifact store where this host lacks it. Where neither has it, the recorded path (the
    caller says it is missing)."""
    local = located(trial.user_attrs.get(CHECKPOINT, ""), store.root)
    if CHECKPOINT not in trial.user_attrs:
        return local
    return store.get(local, artifact=legacy_checkpoint_id(trial))


def model_source(
    study: optuna.Study,
    trial: optuna.trial.FrozenTrial,
    store: ArtifactStore,
    seed: int | None = None,
) -> tuple[Path, str]:
    """The model a command takes for a trial: its refit model where there is one (the seed
    with the lowest validation loss, or ``seed``), else the trial's own checkpoint."""
    record = refit_record(study, store)
    if record is not None and record.of_trial(trial.number):
        run = record.choose(trial.number, seed)
        return store.get(Path(run.checkpoint)), describe(record, run)
    if seed is not None:
        raise NowcastError(f"trial {trial.number} has no refit models (run hpo-nowcast refit)")
    path = trial_checkpoint(trial, store)
    if not path.is_file():
        raise NowcastError(
            f"study '{study.study_name}': no checkpoint file for trial {trial.number} (a study "
            "keeps only its keep_best best checkpoints; ask for fewer with --top)"
        )
    return path, (
        f"the trial's search-budget checkpoint {path} (no refit model; "
        f"hpo-nowcast refit --study {study.study_name} trains the final one)"
    )
