"""Optuna studies: the objective, the storage, resuming, and the paper's exact grid.

The embedded storage is one SQLite file for all studies (``studies/runs/studies.db``), which
``optuna-dashboard`` opens as it is. It runs in WAL mode with a busy timeout, so concurrent
writers wait instead of failing, and with Optuna's heartbeat, so a trial left RUNNING by a
dead worker is failed as stale and retried (Optuna's journal file storage has no heartbeat).
A server URL (``postgresql://...``) uses the same code.

A study records a fingerprint of its data, model and training config, study definition and
budget, and refuses to resume when any of them changed: its trials would not be comparable.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing
import sqlite3
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import torch

from hpo_nowcast.checkpoint import save_checkpoint
from hpo_nowcast.config import RunConfig
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.model import parameter_count
from hpo_nowcast.search import (
    BUDGETS,
    Budget,
    StudyDefinition,
    apply_params,
    load_study_definition,
    make_pruner,
    make_sampler,
)
from hpo_nowcast.training import predict, train
from hpo_nowcast.windows import PreparedData

_logger = logging.getLogger(__name__)

DEFAULT_TRIALS = 24
STUDIES = Path("studies")  # committed study definitions; results under studies/runs/
DEFAULT_SPACES = {
    "grid": "paper-grid.yaml",
    "tpe": "paper-space.yaml",
    "gp": "paper-space.yaml",
    "random": "paper-space.yaml",
}
_FINISHED = (
    optuna.trial.TrialState.COMPLETE,
    optuna.trial.TrialState.PRUNED,
    optuna.trial.TrialState.FAIL,
)
HEARTBEAT_SECONDS = 30
GRACE_SECONDS = 120
_FINGERPRINT = "fingerprint"


class TrialDiverged(Exception):
    """A trial whose loss became NaN or infinite; it ends as FAIL and the study goes on."""


@dataclass(frozen=True)
class StudyPlan:
    """Everything one study run needs."""

    name: str
    config: RunConfig
    definition: StudyDefinition
    sampler: str
    budget: Budget
    seed: int
    storage_url: str
    artifacts: Path  # per-study folder for checkpoints and reports
    space: Path | None = None  # the study definition's file, where it came from one

    def fingerprint(self, data: PreparedData) -> str:
        """A hash of what makes trials comparable (not of how many trials are asked for)."""
        digest = hashlib.sha256()
        for name in ("train", "validation", "test"):
            windows = data.part(name)
            for tensor in (windows.series_in, windows.series_out, windows.starts):
                digest.update(tensor.numpy().tobytes())
        payload = {
            "data": digest.hexdigest(),
            "config": self.config.to_dict(),
            "definition": self.definition.to_dict(),
            "sampler": self.sampler,
            "budget": self.budget.__dict__,
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def study_name(cell: str, sampler: str, budget: str, seed: int = 0, space: str = "") -> str:
    """``<cell>-<sampler>-<budget>``, then ``-<space>`` and ``-seed<S>`` where not default."""
    return (
        f"{cell}-{sampler}-{budget}"
        + (f"-{space}" if space else "")
        + (f"-seed{seed}" if seed else "")
    )


def plan_study(
    config: RunConfig,
    cell: str,
    sampler: str,
    budget: str,
    seed: int = 0,
    space: str | Path | None = None,
    storage: str | None = None,
    name: str | None = None,
    artifacts: str | Path | None = None,
    space_label: str = "",
) -> StudyPlan:
    """The plan of one study as the command line describes it, with our defaults filled in.

    The grid trains the paper's model exactly (no linear skip). The study's training seed and
    its sampler's seed are both ``seed``. Storage: the embedded SQLite file under
    ``studies/runs/``; artifacts: ``studies/runs/<name>/``.
    """
    config = config.replace("model", cell=cell)
    if sampler == "grid":
        config = config.replace("model", skip="none")  # the paper's model, exactly
    plan_budget = BUDGETS[budget]
    config = plan_budget.apply(config).replace("training", seed=seed)
    space = Path(space) if space else STUDIES / DEFAULT_SPACES[sampler]
    definition = load_study_definition(space)
    if sampler == "grid" and definition.sampler != "grid":
        raise ConfigError(f"{space}: not a grid definition (sampler: {definition.sampler})")
    definition = dataclasses.replace(definition, sampler=sampler)
    name = name or study_name(cell, sampler, budget, seed, space_label)
    runs = STUDIES / "runs"
    return StudyPlan(
        name,
        config,
        definition,
        sampler,
        plan_budget,
        seed,
        storage or default_storage_url(runs),
        Path(artifacts) if artifacts else runs / name,
        space,
    )


def default_storage_url(runs: Path) -> str:
    """The embedded SQLite file, created in WAL mode."""
    runs.mkdir(parents=True, exist_ok=True)
    path = runs / "studies.db"
    with sqlite3.connect(path) as connection:  # WAL is a property of the file: set it once
        connection.execute("PRAGMA journal_mode=WAL")
    return f"sqlite:///{path}"


def artifact_folder(storage_url: str, artifacts: str | Path | None = None) -> Path:
    """Where a study's Optuna artifacts go: next to an SQLite file, else ``artifacts``."""
    if artifacts:
        return Path(artifacts)
    if storage_url.startswith("sqlite:///"):
        return Path(storage_url.removeprefix("sqlite:///")).parent / "artifacts"
    return STUDIES / "runs" / "artifacts"


def attach_to_trial(
    storage: optuna.storages.BaseStorage,
    trial: optuna.trial.FrozenTrial,
    store: optuna.artifacts.FileSystemArtifactStore,
    path: Path,
) -> str:
    """Upload ``path`` as an Optuna artifact of a *finished* trial; returns its id.

    ``optuna.artifacts.upload_artifact`` records the artifact as a system attribute of the
    trial, and storages refuse to change a finished trial. An evaluation comes after the
    trial, so the check is lifted on this storage object for this one call; the record is
    exactly the one ``upload_artifact`` writes, so the dashboard shows it on the trial's page.
    """
    storage.check_trial_is_updatable = lambda trial_id, state: None  # this instance only
    try:
        return optuna.artifacts.upload_artifact(
            artifact_store=store, file_path=str(path), study_or_trial=trial, storage=storage
        )
    finally:
        del storage.check_trial_is_updatable  # the class's check again


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage with heartbeat and retry of stale trials."""
    engine_kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    try:
        return optuna.storages.RDBStorage(
            url,
            engine_kwargs=engine_kwargs,
            heartbeat_interval=HEARTBEAT_SECONDS,
            grace_period=GRACE_SECONDS,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=3
            ),
        )
    except Exception as error:  # SQLAlchemy raises many types for a bad URL or server
        raise ConfigError(f"storage {url}: cannot open ({error})") from None


def open_study(plan: StudyPlan, data: PreparedData) -> optuna.Study:
    """Create or resume the study; refuse to resume one whose fingerprint differs."""
    study = optuna.create_study(
        study_name=plan.name,
        storage=open_storage(plan.storage_url),
        sampler=make_sampler(plan.sampler, plan.definition.n_startup_trials, plan.seed),
        pruner=make_pruner(plan.definition.pruner if plan.sampler != "grid" else "none"),
        direction="minimize",
        load_if_exists=True,
    )
    recorded = study.user_attrs.get(_FINGERPRINT)
    fingerprint = plan.fingerprint(data)
    if recorded is None:
        study.set_user_attr(_FINGERPRINT, fingerprint)
        study.set_user_attr("sampler", plan.sampler)
        study.set_user_attr("budget", plan.budget.name)
        study.set_user_attr("definition", plan.definition.to_dict())
    elif recorded != fingerprint:
        raise ConfigError(
            f"study '{plan.name}' was run with other data, model config, study definition or "
            "budget; its trials would not be comparable. Use another --study-name, or the "
            "settings it was started with"
        )
    return study


def enqueue_missing_grid_points(study: optuna.Study, definition: StudyDefinition) -> int:
    """Enqueue each grid point no trial has visited yet; returns how many were enqueued.

    Any trial with a point's parameters, whatever its state, counts as a visit: a diverged
    trial (FAIL) is not run again; a stale one is retried by the storage's callback.
    """
    trials = study.get_trials(deepcopy=False)
    seen = {_key(t.params or t.system_attrs.get("fixed_params", {})) for t in trials if _visited(t)}
    missing = [p for p in definition.grid() if _key(p) not in seen]
    for point in missing:
        study.enqueue_trial(point)  # skip_if_exists would also skip interrupted points
    return len(missing)


def _done(trial: optuna.trial.FrozenTrial) -> bool:
    """Finished for good: complete, pruned, or failed by divergence (not interrupted or stale)."""
    state = trial.state
    return state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED) or (
        state == optuna.trial.TrialState.FAIL and "fail_reason" in trial.user_attrs
    )


def _visited(trial: optuna.trial.FrozenTrial) -> bool:
    """A grid point is visited by a trial that is done, running or waiting to run."""
    waiting = (optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.WAITING)
    return _done(trial) or trial.state in waiting


def _key(params: dict[str, Any]) -> tuple:
    return tuple(sorted((k, str(v)) for k, v in params.items()))


def objective(trial: optuna.Trial, plan: StudyPlan, data: PreparedData) -> float:
    """Train one network with the trial's parameters; return its best validation loss."""
    params = {d.name: d.suggest(trial) for d in plan.definition.space}
    config = plan.budget.apply(apply_params(plan.config, params))
    callbacks = []
    if plan.sampler != "grid" and plan.definition.pruner != "none":
        from optuna_integration import PyTorchLightningPruningCallback

        callbacks.append(PyTorchLightningPruningCallback(trial, monitor="val_loss"))
    cpu_started = time.process_time()  # all threads of this process
    try:
        result = train(config, data, progress=False, callbacks=callbacks)
    except optuna.TrialPruned:
        trial.set_user_attr("cpu_seconds", round(time.process_time() - cpu_started, 2))
        raise
    except (KeyboardInterrupt, SystemExit):  # Lightning turns Ctrl-C into sys.exit(1)
        trial.set_user_attr("interrupted", True)  # run again on resume, not counted as done
        raise KeyboardInterrupt from None
    trial.set_user_attr("epochs", result.epochs)
    trial.set_user_attr("train_seconds", round(result.seconds, 2))
    trial.set_user_attr("cpu_seconds", round(time.process_time() - cpu_started, 2))
    trial.set_user_attr("parameters", parameter_count(result.model))
    if not math.isfinite(result.best_val_loss):
        trial.set_user_attr("fail_reason", "diverged: validation loss NaN or infinite")
        raise TrialDiverged(f"trial {trial.number} diverged")
    x, y = data.validation.tensors()
    scores = nrmse(
        data.to_physical(y.numpy()), data.to_physical(predict(result.model, data.validation))
    )
    trial.set_user_attr("val_nrmse", dict(zip(data.targets, map(float, scores), strict=True)))
    trial.set_user_attr("val_nrmse_mean", float(np.nanmean(scores)))
    path = plan.artifacts / "checkpoints" / f"trial-{trial.number}.safetensors"
    save_checkpoint(
        path,
        result.model,
        config,
        data.describe(),
        {"study": plan.name, "trial": trial.number, "params": params},
    )
    trial.set_user_attr("checkpoint", str(path))
    return result.best_val_loss


def keep_best_checkpoints(study: optuna.Study, keep: int) -> None:
    """Delete the checkpoints of all but the ``keep`` best finished trials."""
    done = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))]
    done.sort(key=lambda t: t.value)
    for trial in done[keep:]:
        path = trial.user_attrs.get("checkpoint")
        if path and Path(path).exists():
            Path(path).unlink()


def run_study(
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool = True,
    jobs: int = 1,
) -> optuna.Study:
    """Run (or resume) a study: the grid's missing points, or ``n_trials`` sampled trials.

    With ``jobs`` > 1 the trials run in that many worker processes of one torch thread each,
    on the same storage; the grid's points are enqueued first and the workers' shares add up
    to exactly the waiting points, so none runs twice and none is sampled outside the grid.
    """
    study = open_study(plan, data)
    # Trials a dead worker left RUNNING fail as stale now, and the storage's retry callback
    # enqueues each again before we count what is left to run.
    optuna.storages.fail_stale_trials(study)
    count = trials_to_run(study, plan, n_trials)
    if count == 0:
        return study
    if jobs == 1:
        _optimize(study, plan, data, count, timeout, progress)
        return study
    shares = [count // jobs + (1 if i < count % jobs else 0) for i in range(jobs)]
    context = multiprocessing.get_context("spawn")
    workers = [
        context.Process(target=_worker, args=(plan, data, share, timeout, index))
        for index, share in enumerate(shares)
        if share
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    failed = [w.exitcode for w in workers if w.exitcode != 0]
    if failed:
        raise RuntimeError(f"{len(failed)} study worker(s) failed (exit codes {failed})")
    return optuna.load_study(study_name=plan.name, storage=open_storage(plan.storage_url))


def trials_to_run(study: optuna.Study, plan: StudyPlan, n_trials: int | None) -> int:
    """How many trials this run starts: the grid's waiting points, or up to the total."""
    if plan.sampler == "grid":
        enqueue_missing_grid_points(study, plan.definition)
        waiting = len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))
        _logger.info("grid: %d of %d points still to run", waiting, len(plan.definition.grid()))
        return waiting if n_trials is None else min(n_trials, waiting)
    # n_trials is the study's total, so running the same command again resumes it.
    target = DEFAULT_TRIALS if n_trials is None else n_trials
    return max(0, target - sum(_done(t) for t in study.get_trials(deepcopy=False)))


def _worker(
    plan: StudyPlan, data: PreparedData, n_trials: int, timeout: float | None, index: int
) -> None:
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format=f"worker {index} %(levelname)s: %(message)s")
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")  # a fresh (spawned) process: the CLI's filters are gone
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(
        study_name=plan.name,
        storage=open_storage(plan.storage_url),
        sampler=make_sampler(plan.sampler, plan.definition.n_startup_trials, plan.seed + index),
        pruner=make_pruner(plan.definition.pruner if plan.sampler != "grid" else "none"),
    )
    _optimize(study, plan, data, n_trials, timeout, progress=False)


def _optimize(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int,
    timeout: float | None,
    progress: bool,
) -> None:
    started = time.perf_counter()

    def after_trial(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        keep_best_checkpoints(study, plan.definition.keep_best)
        best = study.best_value if _has_complete(study) else float("nan")
        _logger.info(
            "trial %d %s value=%s params=%s (best so far %.5f, %.0f s)",
            trial.number,
            trial.state.name,
            trial.value,
            trial.params,
            best,
            time.perf_counter() - started,
        )

    study.optimize(
        lambda trial: objective(trial, plan, data),
        n_trials=n_trials,
        timeout=timeout,
        catch=(TrialDiverged,),
        callbacks=[after_trial],
        show_progress_bar=progress,
        gc_after_trial=True,
    )


def _has_complete(study: optuna.Study) -> bool:
    return bool(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))


def trials_table(study: optuna.Study) -> pd.DataFrame:
    """One row per trial: parameters, state, validation loss, mean NRMSE, epochs, seconds."""
    rows = []
    shown = (*_FINISHED, optuna.trial.TrialState.RUNNING)
    for t in study.get_trials(deepcopy=False, states=shown):
        rows.append(
            {
                "trial": t.number,
                "state": t.state.name,
                **t.params,
                "val_loss": t.value,
                "val_nrmse_mean": t.user_attrs.get("val_nrmse_mean"),
                "epochs": t.user_attrs.get("epochs"),
                "seconds": t.user_attrs.get("train_seconds"),
            }
        )
    return pd.DataFrame(rows)
