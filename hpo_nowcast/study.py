"""Optuna studies: the objective, the storage, resuming, and the paper's exact grid.

The embedded storage is one SQLite file for all studies (``studies.db`` in the runs root,
:mod:`hpo_nowcast.paths`), which ``optuna-dashboard`` opens as it is. It runs in WAL mode
with a busy timeout, so concurrent writers wait instead of failing, with transactions that
take the write lock as they begin, so two processes never take the same enqueued trial, and
with Optuna's heartbeat, so a trial left RUNNING by a dead worker is failed as stale and
retried (Optuna's journal file storage has no heartbeat). A server URL
(``postgresql://...``) uses the same code.

A grid point runs exactly once, however many processes join the study and whenever they do.
Each process enqueues the points no trial has visited and runs until none is waiting. A grid
trial runs its point only if no other trial has done that point and no other live copy of it
(waiting or running) has a lower number; otherwise it ends at once as PRUNED, marked
``skipped``, and counts for nothing. Trial numbers never change and a finished trial never
becomes live again, so of two copies enqueued by two processes exactly one runs; another
only after that run failed without counting (interrupted, or stale and so retried).

A grid under a budget with a ladder (``paper-ladder``) runs in synchronous rungs
(:mod:`hpo_nowcast.ladder`): one trial per (point, rung), enqueued by the process that runs
the study once the rung before is complete, and run once each by the rule above. A rung's
trial continues its point's training from the state the last rung's trial wrote. Below the
finalists' rung a trial ends PRUNED, with its validation loss as its value (Optuna records
a pruned trial's last report); the finalists' trials are the study's COMPLETE ones, so its
best trial, ``refit --top K`` and the kept checkpoints are the finalists'.

A study records a fingerprint of its data, model and training config, study definition and
budget, and refuses to resume when any of them changed: its trials would not be comparable.
What changes no trial's result is left out: where the records lie (their content counts),
the torch thread count, how many checkpoints are kept, the baselines' settings.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import multiprocessing
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
import sqlalchemy
import torch

from hpo_nowcast.baselines import linear_baseline, persistence
from hpo_nowcast.checkpoint import save_checkpoint
from hpo_nowcast.config import RunConfig
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.front import (
    COST_MODEL,
    NEAR_BEST,
    OVER_LIMIT,
    fastest_near_best,
    loss,
    pareto_front,
    proxy_check,
    write_front,
)
from hpo_nowcast.ladder import LadderState, Rung, RungResult, ladder_state
from hpo_nowcast.latency import CostModel, architecture, cost_model, measure_latency, nowcast_work
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.model import parameter_count
from hpo_nowcast.paths import COST_MODEL_FILE, RUN_FOLDER, RunPaths, StudyPaths, record
from hpo_nowcast.search import (
    BUDGETS,
    Budget,
    StudyDefinition,
    apply_params,
    definition_file,
    load_study_definition,
    make_pruner,
    make_sampler,
)
from hpo_nowcast.training import predict, train
from hpo_nowcast.training_state import TrainingState, load_training_state, save_training_state
from hpo_nowcast.windows import PreparedData

_logger = logging.getLogger(__name__)

DEFAULT_TRIALS = 24
DEFAULT_SPACES = {  # packaged study definitions, by name (search.packaged_definitions)
    "grid": "paper-grid",
    "tpe": "hybrid-space",  # the main job: the hybrid, never worse than the tuned map
    "gp": "hybrid-space",
    "random": "hybrid-space",
    "nsga2": "wide-latency",
}
_FINISHED = (
    optuna.trial.TrialState.COMPLETE,
    optuna.trial.TrialState.PRUNED,
    optuna.trial.TrialState.FAIL,
)
HEARTBEAT_SECONDS = 30
GRACE_SECONDS = 120
STALE_RETRIES = 3  # runs of a point again after its worker died; then the point is given up
_OPEN_TRIES = 5  # of a new storage that another process is creating at the same moment
_FINGERPRINT = "fingerprint"
BASELINES = "baselines"  # study user attr: the baselines' value of the objective
_SKIPPED = "skipped"  # user attr of a grid trial that ran nothing, and why
_LIVE = (optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.WAITING)
_READING = ("delimiter", "decimal", "skip_rows", "time_format", "limits")  # records' dialect
_TRIAL_SECTIONS = ("data", "model", "training")  # the config a trial's result depends on
# User attrs of a ladder's trial: its rung (0 first), its point's place in the grid's order,
# the trial of the rung before that it continues, and the training state it wrote.
RUNG, POINT, CONTINUES, STATE = "rung", "point", "continues", "state"
FINALIST_SAVE_EVERY = 10  # epochs between a finalist's saves of its progress
# Tests only: called between reading the trials and enqueueing the grid's missing points, so
# that two processes can be made to read the same empty study (tests/test_grid_once.py).
_before_enqueue: Callable[[], None] | None = None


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
    folder: Path  # the study's run folder: checkpoints, refit, report (paths.StudyPaths)
    space: Path | None = None  # the study definition's file, where it came from one
    max_latency_ms: float | None = None  # two objectives: prune a trial over it before training
    cost_model_file: Path | None = None  # this machine's latency cost model (paths.RunPaths)

    @property
    def paths(self) -> StudyPaths:
        return StudyPaths(Path(self.folder).absolute())

    def fingerprint(self, data: PreparedData) -> str:
        """A hash of what makes trials comparable (not of how many trials are asked for)."""
        digest = hashlib.sha256()
        for name in ("train", "validation", "test"):
            windows = data.part(name)
            for tensor in (windows.series_in, windows.series_out, windows.starts):
                digest.update(tensor.numpy().tobytes())
        # Only what a trial's result depends on: the same records reached by another path
        # (the digest covers their content), another thread count, other kept checkpoints
        # or other baselines give the same trials.
        config = {k: v for k, v in self.config.to_dict().items() if k in _TRIAL_SECTIONS}
        if config["data"]["records"] is not None:
            # How the files are read: the windows' digest covers what it changes.
            for key in ("files", "folder", *_READING):
                config["data"]["records"].pop(key, None)
        del config["training"]["threads"]
        del config["training"]["accelerator"]  # where it runs, not what it computes
        definition = self.definition.to_dict()
        del definition["keep_best"]
        if not self.definition.multi_objective:
            del definition["objectives"]  # one-objective studies hash as before objectives
        payload = {
            "data": digest.hexdigest(),
            "config": config,
            "definition": definition,
            "sampler": self.sampler,
            "budget": self.budget.fingerprint(),
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def study_name(
    cell: str, sampler: str, budget: str, seed: int = 0, space: str = "", data: str = ""
) -> str:
    """``<cell>-<sampler>-<budget>``, then ``-<space>``, ``-<data>`` and ``-seed<S>`` where
    not default (``data``: the run config's name, where one was given)."""
    return (
        f"{cell}-{sampler}-{budget}"
        + (f"-{space}" if space else "")
        + (f"-{data}" if data else "")
        + (f"-seed{seed}" if seed else "")
    )


def space_label_of(space: Path) -> str:
    """How a default study name tells a space that is not the paper's: ``wide-space.yaml``
    gives ``wide``; the paper's own definitions give nothing."""
    label = space.stem.removesuffix("-space").removesuffix("-grid")
    return "" if label == "paper" else label


def plan_study(
    config: RunConfig,
    cell: str,
    sampler: str,
    budget: str | Budget,
    seed: int = 0,
    space: str | Path | None = None,
    paths: RunPaths | None = None,
    name: str | None = None,
    space_label: str = "",
    data_label: str = "",
    max_latency_ms: float | None = None,
) -> StudyPlan:
    """The plan of one study as the command line describes it, with our defaults filled in.

    The grid trains the paper's model exactly (no linear skip). The study's training seed and
    its sampler's seed are both ``seed``. ``space``: a packaged definition's name or a YAML
    path (default: the paper's, for the sampler). ``paths`` (default: the runs root of
    :func:`hpo_nowcast.paths.runs_root`) gives the storage and the study's folder,
    ``<runs root>/<name>``.
    """
    config = config.replace("model", cell=cell)
    if sampler == "grid":
        config = config.replace("model", skip="none")  # the paper's model, exactly
    plan_budget = budget if isinstance(budget, Budget) else BUDGETS[budget]
    budget = plan_budget.name
    if plan_budget.ladder is not None and sampler != "grid":
        raise ConfigError(f"budget {budget}: rungs of the grid's points; use --sampler grid")
    config = plan_budget.apply(config).replace("training", seed=seed)
    space = definition_file(space or DEFAULT_SPACES[sampler])
    definition = load_study_definition(space)
    if sampler == "grid" and definition.sampler != "grid":
        raise ConfigError(f"{space}: not a grid definition (sampler: {definition.sampler})")
    definition = dataclasses.replace(definition, sampler=sampler)
    if max_latency_ms is not None and not definition.multi_objective:
        raise ConfigError(
            f"{space}: --max-latency-ms needs a study with the latency objective "
            "(objectives: [val_loss, latency], e.g. --space wide-latency)"
        )
    name = name or study_name(
        cell,
        sampler,
        budget,
        seed=seed,
        space=space_label or space_label_of(space),
        data=data_label,
    )
    paths = paths or RunPaths.resolve()
    return StudyPlan(
        name,
        config,
        definition,
        sampler,
        plan_budget,
        seed,
        paths.create_storage(),
        paths.study(name).folder,
        space,
        max_latency_ms=max_latency_ms,
        cost_model_file=paths.cost_model,
    )


def default_storage_url(runs: Path) -> str:
    """The embedded SQLite file in the folder ``runs``, created in WAL mode."""
    return RunPaths(Path(runs)).create_storage()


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
    engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 60}}
    if not url.startswith("sqlite"):
        # A server restarted under a study drops the pooled connections: test each before use.
        engine_kwargs = {"pool_pre_ping": True}
    try:
        storage = _rdb_storage(url, engine_kwargs)
    except Exception as error:  # SQLAlchemy raises many types for a bad URL or server
        # The driver's first line ("file is not a database"), not SQLAlchemy's SQL and link.
        reason = str(getattr(error, "orig", None) or error).partition("\n")[0]
        raise ConfigError(f"storage {url}: cannot open ({reason})") from None
    if url.startswith("sqlite"):
        _begin_immediate(storage.engine)
    return storage


def _rdb_storage(url: str, engine_kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage, tried again where another process created its tables meanwhile.

    Optuna creates a new storage's tables with no lock, so of two commands that start on it at
    the same moment one may find a table the other has just created; by the next try the
    tables are there.
    """
    storage = functools.partial(
        optuna.storages.RDBStorage,
        url,
        engine_kwargs=engine_kwargs,
        heartbeat_interval=HEARTBEAT_SECONDS,
        grace_period=GRACE_SECONDS,
        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
            max_retry=STALE_RETRIES
        ),
    )
    for attempt in range(1, _OPEN_TRIES):
        try:
            return storage()
        except sqlalchemy.exc.DatabaseError as error:
            table = "already exists" in str(error)  # the other process created it
            if not (table or isinstance(error, sqlalchemy.exc.IntegrityError)):  # or a row
                raise
            time.sleep(0.1 * attempt)
    return storage()  # the last try: what fails now is the error


def _begin_immediate(engine: sqlalchemy.Engine) -> None:
    """Make each transaction on this SQLite engine take the write lock as it begins.

    Optuna takes an enqueued trial by reading that it is WAITING and then writing RUNNING,
    with SELECT ... FOR UPDATE to keep two processes from taking the same one. SQLite ignores
    FOR UPDATE (Optuna's FAQ says so), so two processes could run one trial. BEGIN IMMEDIATE
    makes the read and the write one step; readers elsewhere (the dashboard) are not blocked
    in WAL mode. This is SQLAlchemy's recipe for pysqlite transactions.
    """

    @sqlalchemy.event.listens_for(engine, "connect")
    def _no_implicit_begin(dbapi_connection: Any, record: Any) -> None:
        dbapi_connection.isolation_level = None  # pysqlite would BEGIN only before a write

    @sqlalchemy.event.listens_for(engine, "begin")
    def _begin(connection: sqlalchemy.Connection) -> None:
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    engine.dispose()  # connections pooled while Optuna set up the storage had no hook


def open_study(plan: StudyPlan, data: PreparedData) -> optuna.Study:
    """Create or resume the study; refuse to resume one whose fingerprint differs."""
    study = optuna.create_study(
        study_name=plan.name,
        storage=open_storage(plan.storage_url),
        sampler=make_sampler(plan.sampler, plan.definition.n_startup_trials, plan.seed),
        pruner=make_pruner(plan.definition.pruner if plan.sampler != "grid" else "none"),
        directions=["minimize"] * len(plan.definition.objectives),
        load_if_exists=True,
    )
    if study.trials:  # resumed: the sampler goes on from fresh draws, not its first ones again
        study.sampler = _resumed_sampler(plan, worker=0, trials=len(study.trials))
    recorded = study.user_attrs.get(_FINGERPRINT)
    fingerprint = plan.fingerprint(data)
    if BASELINES not in study.user_attrs:
        study.set_user_attr(BASELINES, baseline_objectives(data, plan.config))
    if recorded is None:
        study.set_user_attr(_FINGERPRINT, fingerprint)
        study.set_user_attr("sampler", plan.sampler)
        study.set_user_attr("budget", plan.budget.name)
        study.set_user_attr("definition", plan.definition.to_dict())
        if plan.budget.ladder is not None:
            study.set_user_attr("ladder", dataclasses.asdict(plan.budget.ladder))
        if plan.definition.multi_objective:
            study.set_metric_names(["val_loss", "latency_ms"])
            study.set_user_attr(COST_MODEL, _cost_model(plan, data).to_dict())
    elif recorded != fingerprint:
        raise ConfigError(
            f"study '{plan.name}' was run with other data, model config, study definition or "
            "budget; its trials would not be comparable. Use another --study-name, or the "
            "settings it was started with"
        )
    record(study, RUN_FOLDER, plan.folder)  # where refit, evaluate and export find its files
    return study


def baseline_objectives(data: PreparedData, config: RunConfig) -> dict[str, Any]:
    """The trials' objective (MSE on the scaled validation windows the trials use) of the
    tuned linear map and of persistence, so every study result stands next to them."""
    x, y = data.validation.tensors()
    linear = linear_baseline(data, config.baselines.linear_ridge)
    values: dict[str, Any] = {"linear": float(np.mean((linear.predict(x) - y.numpy()) ** 2))}
    held = persistence(x, data.inputs, data.targets, decoder_steps=data.validation.decoder_steps)
    values["persistence"] = None if held is None else float(np.mean((held - y.numpy()) ** 2))
    values["linear_ridge"] = linear.describe()
    return values


def enqueue_missing_grid_points(study: optuna.Study, definition: StudyDefinition) -> int:
    """Enqueue each grid point no trial has visited yet; returns how many were enqueued.

    A diverged trial, or one whose worker died more often than the storage retries it, is a
    visit: it is not run again. An interrupted trial, or a stale one before its retry (the
    storage's callback enqueues that), is no visit; nor is a skipped one.
    """
    trials = study.get_trials(deepcopy=False)
    seen = {_point(t) for t in trials if _visited(t)}
    missing = [p for p in definition.grid() if _key(p) not in seen]
    if _before_enqueue is not None:
        _before_enqueue()
    for point in missing:
        study.enqueue_trial(point)  # skip_if_exists would also skip interrupted points
    return len(missing)


def _done(trial: optuna.trial.FrozenTrial) -> bool:
    """Finished for good: complete, pruned, or failed for a reason (not interrupted or stale)."""
    if _SKIPPED in trial.user_attrs:
        return False
    state = trial.state
    return state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED) or (
        state == optuna.trial.TrialState.FAIL and fail_reason(trial) is not None
    )


def fail_reason(trial: optuna.trial.FrozenTrial) -> str | None:
    """Why a FAIL trial counts as done: divergence, or a worker that kept dying; else None.

    A trial whose worker dies is failed as stale and enqueued again by the storage's callback,
    which lists the failed runs in the ``retry_history`` system attr; after STALE_RETRIES
    retries it enqueues nothing more, and the last run stays FAIL with no reason of ours.
    """
    if trial.state != optuna.trial.TrialState.FAIL:
        return None
    if "fail_reason" in trial.user_attrs:
        return trial.user_attrs["fail_reason"]
    retried = len(trial.system_attrs.get("retry_history", ()))
    if retried >= STALE_RETRIES and not trial.user_attrs.get("interrupted"):
        return f"stale {retried + 1} times: its worker died each time (given up)"
    return None


def _visited(trial: optuna.trial.FrozenTrial) -> bool:
    """A grid point is visited by a trial that is done, running or waiting to run."""
    if _SKIPPED in trial.user_attrs:
        return False
    return _done(trial) or trial.state in _LIVE


def _point(trial: optuna.trial.FrozenTrial) -> tuple | None:
    """The grid point of a trial, with its rung in a ladder; None for one not enqueued.

    The enqueued parameters come first: a running trial's ``params`` fill in one by one.
    """
    params = trial.system_attrs.get("fixed_params") or trial.params
    if not params:
        return None
    return _rung_key(params, trial.user_attrs.get(RUNG))


def _rung_key(params: dict[str, Any], rung: int | None) -> tuple:
    return _key(params) + (() if rung is None else ((RUNG, str(rung)),))


def _key(params: dict[str, Any]) -> tuple:
    return tuple(sorted((k, str(v)) for k, v in params.items()))


def run_trial(trial: optuna.Trial, plan: StudyPlan, data: PreparedData) -> float:
    """One trial of the study: a grid trial first makes sure that its point is its to run."""
    if plan.sampler == "grid":
        _claim_grid_point(trial)
    return objective(trial, plan, data)


def _claim_grid_point(trial: optuna.Trial) -> None:
    """Let a grid trial go on only if its point is its to run; else end it as skipped (PRUNED).

    The rule (see the module's docstring) is read from the storage after Optuna set this trial
    RUNNING. Of two copies of a point, the higher sees the lower as live or done and yields;
    the lower yields only to a copy that is done, or to a live one lower still. The runs a
    stale trial's retry copy continues (its ``retry_history``) are not its rivals.
    """
    trials = trial.study.get_trials(deepcopy=False)
    mine = next(t for t in trials if t.number == trial.number)
    point = _point(mine)
    if point is None:  # the queue ran dry between our look and Optuna's ask
        trial.study.stop()
        _skip(trial, "no grid point was waiting")
    retried = set(mine.system_attrs.get("retry_history", ()))
    for other in trials:
        if other.number == mine.number or other.number in retried or _SKIPPED in other.user_attrs:
            continue
        if _point(other) != point:
            continue
        if _done(other) or (other.state in _LIVE and other.number < mine.number):
            _skip(trial, f"a duplicate of trial {other.number}")


def _skip(trial: optuna.Trial, why: str) -> None:
    trial.set_user_attr(_SKIPPED, why)
    raise optuna.TrialPruned(why)


def objective(
    trial: optuna.Trial, plan: StudyPlan, data: PreparedData
) -> float | tuple[float, float]:
    """Train one network with the trial's parameters; return its best validation loss (and
    the latency its nowcast costs, for two objectives).

    A ladder's trial continues its point from the rung before and trains to its rung's end;
    below the finalists' rung it reports its loss and ends PRUNED. A trial whose latency is
    over ``plan.max_latency_ms`` ends PRUNED before it trains.
    """
    params = {d.name: d.suggest(trial) for d in plan.definition.space}
    config = plan.budget.apply(apply_params(plan.config, params))
    latency_ms = _latency_before_training(trial, plan, data, config=config)
    rung = trial.user_attrs.get(RUNG)
    paused, final = None, True
    if rung is not None:
        config, paused, final = _rung_start(trial, plan, config, rung=rung)
    callbacks = []
    if plan.sampler != "grid" and plan.definition.pruner != "none":
        from optuna_integration import PyTorchLightningPruningCallback

        callbacks.append(PyTorchLightningPruningCallback(trial, monitor="val_loss"))
    saving = None
    if rung is not None and final:  # a finalist may train for an hour: keep its progress
        saving = (plan.paths.finalist_progress(trial.user_attrs[POINT]), FINALIST_SAVE_EVERY)
    cpu_started = time.process_time()  # all threads of this process
    try:
        result = train(
            config, data, progress=False, callbacks=callbacks, paused=paused, save_progress=saving
        )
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
    if rung is not None:
        trial.report(result.best_val_loss, step=result.epochs)  # the value if it ends PRUNED
        if not final:
            state = save_training_state(plan.paths.training_state(trial.number), result.state)
            trial.set_user_attr(STATE, str(state))
            raise optuna.TrialPruned(f"rung {rung}: {result.epochs} epochs in all")
    path = plan.paths.checkpoint(trial.number)
    save_checkpoint(
        path,
        result.model,
        config,
        data=data.describe(),
        extra={"study": plan.name, "trial": trial.number, "params": params},
    )
    trial.set_user_attr("checkpoint", str(path))
    if saving is not None:
        saving[0].unlink(missing_ok=True)
    if latency_ms is not None:
        # What the proxy stands for, measured with the runtime export would use.
        trial.set_user_attr("latency", measure_latency(result.model).to_attrs())
        return result.best_val_loss, latency_ms
    return result.best_val_loss


def _cost_model(plan: StudyPlan, data: PreparedData) -> CostModel:
    """This machine's latency cost model, fitted once (see :mod:`hpo_nowcast.latency`)."""
    path = plan.cost_model_file or Path(plan.folder).parent / COST_MODEL_FILE
    return cost_model(path, window_shape(data), progress=_logger.info)


def window_shape(data: PreparedData) -> tuple[int, int, int, int]:
    """(inputs, outputs, T, T') of the networks trained on ``data``."""
    windows = data.validation
    return (len(data.inputs), len(data.targets), windows.encoder_steps, windows.decoder_steps)


def _latency_before_training(
    trial: optuna.Trial, plan: StudyPlan, data: PreparedData, config: RunConfig
) -> float | None:
    """The trial's latency from its architecture (two objectives; else None); a trial over
    the limit ends PRUNED here, having trained nothing."""
    if not plan.definition.multi_objective:
        return None
    model = CostModel.from_dict(trial.study.user_attrs[COST_MODEL])
    work = nowcast_work(architecture(config.model, window_shape(data)), samples=model.samples)
    latency_ms = model.predict_ms(work)
    trial.set_user_attr("latency_gflop", round(work.gflop, 6))
    trial.set_user_attr("latency_ms", round(latency_ms, 4))
    if plan.max_latency_ms is not None and latency_ms > plan.max_latency_ms:
        why = f"latency {latency_ms:.2f} ms is over the limit {plan.max_latency_ms:g} ms"
        trial.set_user_attr(OVER_LIMIT, why)
        raise optuna.TrialPruned(why)
    return latency_ms


def _rung_start(
    trial: optuna.Trial, plan: StudyPlan, config: RunConfig, rung: int
) -> tuple[RunConfig, TrainingState | None, bool]:
    """A ladder trial's config (its rung's epochs), the training it continues, and whether
    it is a finalist (trains on to early stopping)."""
    ladder = plan.budget.ladder
    final = rung == len(ladder.sizes(len(plan.definition.grid()))) - 1
    if not final:
        config = config.replace("training", max_epochs=ladder.epochs(rung, plan.budget.max_epochs))
    if rung == 0:
        return config, None, final
    progress = plan.paths.finalist_progress(trial.user_attrs[POINT])
    if final and progress.exists():  # an earlier try of this finalist was stopped
        _logger.info("trial %d continues its point's progress %s", trial.number, progress)
        return config, load_training_state(progress), final
    number = trial.user_attrs[CONTINUES]
    before = next(t for t in trial.study.get_trials(deepcopy=False) if t.number == number)
    return config, load_training_state(before.user_attrs[STATE]), final


def keep_best_checkpoints(study: optuna.Study, keep: int) -> None:
    """Delete the checkpoints of all but the ``keep`` best finished trials; with two
    objectives, of all but the trials on the Pareto front."""
    done = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))]
    kept = {t.number for t in pareto_front(study)} if len(study.directions) > 1 else set()
    done.sort(key=loss)
    for trial in done[keep:] if not kept else [t for t in done if t.number not in kept]:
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
    on the same storage. The grid's points are enqueued first; without ``n_trials`` each
    process, and each other command that joins, runs until no point is waiting, and a copy
    of a point that another trial holds is skipped (see the module's docstring).
    """
    study = open_study(plan, data)
    # Trials a dead worker left RUNNING fail as stale now, and the storage's retry callback
    # enqueues each again before we count what is left to run.
    optuna.storages.fail_stale_trials(study)
    if plan.budget.ladder is not None:
        return _climb(
            study, plan, data, n_trials=n_trials, timeout=timeout, progress=progress, jobs=jobs
        )
    count = trials_to_run(study, plan, n_trials)
    if count == 0:
        return study
    # None: until no grid point is waiting, as other processes may take some of them.
    limit = None if plan.sampler == "grid" and n_trials is None else count
    return _run_trials(
        study,
        plan,
        data,
        count=count,
        limit=limit,
        timeout=timeout,
        progress=progress,
        jobs=jobs,
    )


def _run_trials(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    count: int,
    limit: int | None,
    timeout: float | None,
    progress: bool,
    jobs: int,
) -> optuna.Study:
    """Run ``limit`` trials (None: until no grid point waits) here or in ``jobs`` workers."""
    if jobs == 1:
        _optimize(study, plan, data, n_trials=limit, timeout=timeout, progress=progress)
        return study
    jobs = min(jobs, count)
    if limit is None:
        shares = [None] * jobs
    else:
        shares = [limit // jobs + (1 if i < limit % jobs else 0) for i in range(jobs)]
    context = multiprocessing.get_context("spawn")
    workers = [
        context.Process(target=_worker, args=(plan, data, share, timeout, index))
        for index, share in enumerate(shares)
    ]
    for worker in workers:
        worker.start()
    try:
        for worker in workers:
            worker.join()
    except BaseException:  # Ctrl-C or `kill PID` here: the workers stop too, not train on
        stop_workers(workers)
        raise
    failed = [w.exitcode for w in workers if w.exitcode != 0]
    if failed:
        raise RuntimeError(f"{len(failed)} study worker(s) failed (exit codes {failed})")
    return optuna.load_study(study_name=plan.name, storage=open_storage(plan.storage_url))


def _climb(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool,
    jobs: int,
) -> optuna.Study:
    """Run a ladder rung by rung: enqueue the current rung's missing (point, rung) trials, run
    them, and only then decide the next rung; ``n_trials``: at most that many trials here.

    A process whose rung's last trials run elsewhere returns: whoever finishes the rung goes
    on to the next. Killed and run again, it reads the rungs from the storage and goes on.
    """
    if plan.sampler != "grid":
        raise ConfigError(f"budget {plan.budget.name}: rungs of the grid's points; use the grid")
    started, done_before, seen = time.perf_counter(), rungs_done(study), None
    while True:
        state = ladder_progress(study, plan)
        drop_unneeded_states(study, state)
        rung = state.current
        if rung is None:
            _logger.info("ladder: finished; finalists %s", list(state.rungs[-1].points))
            return study
        ran = rungs_done(study) - done_before
        left = None if timeout is None else timeout - (time.perf_counter() - started)
        if (n_trials is not None and ran >= n_trials) or (left is not None and left <= 0):
            return study
        if seen == (rung.number, len(rung.results)):  # the last pass moved nothing on
            return study
        seen = (rung.number, len(rung.results))
        _enqueue_rung(study, plan, state, rung=rung)
        waiting = len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))
        if not waiting:
            _logger.info("ladder: rung %d's last points run elsewhere", rung.number)
            return study
        _logger.info(
            "ladder: rung %d of 0..%d, %d points to %s; %d to run",
            rung.number,
            len(plan.budget.ladder.sizes(len(plan.definition.grid()))) - 1,
            len(rung.points),
            "early stopping" if rung.final else f"{_rung_epochs(plan, rung)} epochs in all",
            len(rung.waiting),
        )
        limit = None if n_trials is None else n_trials - ran
        study = _run_trials(
            study,
            plan,
            data,
            count=waiting,
            limit=limit,
            timeout=left,
            progress=progress,
            jobs=jobs,
        )


def ladder_progress(study: optuna.Study, plan: StudyPlan) -> LadderState:
    """The ladder's rungs as the study's done trials decide them (:mod:`hpo_nowcast.ladder`)."""
    index = {_key(p): i for i, p in enumerate(plan.definition.grid())}
    results = []
    for t in study.get_trials(deepcopy=False):
        if RUNG not in t.user_attrs or not _done(t):
            continue
        point = index.get(_key(t.system_attrs.get("fixed_params") or t.params))
        if point is None:
            continue
        has_value = t.state != optuna.trial.TrialState.FAIL
        results.append(
            RungResult(point, t.user_attrs[RUNG], t.value if has_value else None, t.number)
        )
    return ladder_state(plan.budget.ladder, len(index), results)


def _rung_epochs(plan: StudyPlan, rung: Rung) -> int:
    return plan.budget.ladder.epochs(rung.number, plan.budget.max_epochs)


def rungs_done(study: optuna.Study) -> int:
    return sum(RUNG in t.user_attrs and _done(t) for t in study.get_trials(deepcopy=False))


def _enqueue_rung(study: optuna.Study, plan: StudyPlan, state: LadderState, rung: Rung) -> int:
    """Enqueue each of the rung's points that no trial of this rung has visited yet, the
    costliest first: a rung ends with its last trial, so workers that take the long ones first
    leave less idle at its end (the rung's result does not depend on the order)."""
    trials = study.get_trials(deepcopy=False)
    seen = {_point(t) for t in trials if _visited(t)}
    seconds = {t.number: float(t.user_attrs.get("train_seconds", 0.0)) for t in trials}
    grid = plan.definition.grid()
    count = 0
    cost = functools.partial(_cost, plan, state, rung, seconds)
    for point in sorted(rung.waiting, key=lambda p: -cost(p)):
        if _rung_key(grid[point], rung.number) in seen:
            continue
        attrs: dict[str, Any] = {RUNG: rung.number, POINT: point}
        if rung.number > 0:
            attrs[CONTINUES] = state.rungs[rung.number - 1].results[point].trial
        study.enqueue_trial(grid[point], user_attrs=attrs)
        count += 1
    return count


def _cost(
    plan: StudyPlan, state: LadderState, rung: Rung, seconds: dict[int, float], point: int
) -> float:
    """What a point's trial in ``rung`` is expected to cost, to order the rung by: above rung
    0, the seconds its trial of the rung before trained (``seconds``: by trial number); at
    rung 0, the recurrent work per step, layers x units squared."""
    if rung.number > 0:
        return seconds.get(state.rungs[rung.number - 1].results[point].trial, 0.0)
    params = dataclasses.asdict(plan.config.model) | plan.definition.grid()[point]
    return float(params["num_layers"]) * float(params["hidden_units"]) ** 2


def drop_unneeded_states(study: optuna.Study, state: LadderState) -> None:
    """Delete the training states no later rung continues: a point's state goes once its next
    rung is done, or once its rung is complete without promoting it. Only done trials' states
    go: a running trial may be about to finish."""
    needed = state.needed()
    for trial in study.get_trials(deepcopy=False):
        path = trial.user_attrs.get(STATE)
        if path and trial.number not in needed and _done(trial):
            Path(path).unlink(missing_ok=True)  # another process may have deleted it first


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
    plan: StudyPlan, data: PreparedData, n_trials: int | None, timeout: float | None, index: int
) -> None:
    setup_worker()
    logging.basicConfig(level=logging.INFO, format=f"worker {index} %(levelname)s: %(message)s")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(
        study_name=plan.name,
        storage=open_storage(plan.storage_url),
        sampler=make_sampler(plan.sampler, plan.definition.n_startup_trials, plan.seed + index),
        pruner=make_pruner(plan.definition.pruner if plan.sampler != "grid" else "none"),
    )
    if study.trials:
        study.sampler = _resumed_sampler(plan, worker=index, trials=len(study.trials))
    try:
        _optimize(study, plan, data, n_trials=n_trials, timeout=timeout, progress=False)
    except KeyboardInterrupt:  # its trial is marked interrupted; exit 130, no traceback
        raise SystemExit(130) from None


def _resumed_sampler(plan: StudyPlan, worker: int, trials: int) -> optuna.samplers.BaseSampler:
    """The sampler of a process that joins a study which already has ``trials`` trials.

    A sampler seeded as the study's first process was would draw that process's random
    start-up points again (a resumed TPE study ran its first trials twice); the seed mixes in
    the trial count instead, so a resumed run is still reproducible from the same storage.
    """
    state = np.random.SeedSequence([plan.seed, worker, trials]).generate_state(1)[0]
    return make_sampler(plan.sampler, plan.definition.n_startup_trials, int(state))


def stop_workers(workers: list, grace_s: float = 3.0, wait_s: float = 60.0) -> None:
    """Stop the study's workers once their parent is interrupted. A Ctrl-C reached them too:
    ``grace_s`` lets them end their trials as interrupted. Those still running (the parent
    alone got `kill PID`) get SIGINT, which does the same; any not ended ``wait_s`` later is
    terminated, its trial then failed as stale by the next run."""
    deadline = time.monotonic() + grace_s
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
    for worker in workers:
        if worker.is_alive():
            os.kill(worker.pid, signal.SIGINT)
    deadline = time.monotonic() + wait_s
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
        if worker.is_alive():
            worker.terminate()
            worker.join()


def setup_worker() -> None:
    """A spawned training worker: one torch thread, gone with its parent, interrupted by
    SIGINT, Lightning quiet."""
    exit_with_parent()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # stop_workers interrupts with it
    torch.set_num_threads(1)
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")  # a fresh (spawned) process: the CLI's filters are gone


def exit_with_parent(every_s: float = 1.0) -> None:
    """End this worker process as soon as the process that started it is gone (killed, say,
    with SIGTERM, which runs no clean-up): an orphan would train on unseen. Its running trial
    is then failed as stale by the next run, and run again."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _optimize(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool,
) -> None:
    """Run ``n_trials`` trials here; the grid: that many points, or (None) until none waits."""
    started = time.perf_counter()
    grid = plan.sampler == "grid"
    if grid and not _waiting(study):
        return  # with nothing enqueued, Optuna would sample a point of its own
    ran = 0
    asked = None if grid else n_trials  # skipped grid trials count for nothing

    def after_trial(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        nonlocal ran
        if _SKIPPED in trial.user_attrs:
            _logger.info("trial %d skipped: %s", trial.number, trial.user_attrs[_SKIPPED])
        else:
            ran += 1
            keep_best_checkpoints(study, plan.definition.keep_best)
            best = min((loss(t) for t in pareto_front(study)), default=None)
            rung = trial.user_attrs.get(RUNG)
            _logger.info(
                "trial %d %s%s values=%s params=%s (best loss so far %s, %.0f s in this process)",
                trial.number,
                trial.state.name,
                "" if rung is None else f" (rung {rung}, {trial.user_attrs.get('epochs')} epochs)",
                trial.values,
                trial.params,
                "none yet" if best is None else f"{best:.5f}",
                time.perf_counter() - started,
            )
        if grid and (ran == n_trials or not _waiting(study)):
            study.stop()

    study.optimize(
        lambda trial: run_trial(trial, plan, data),
        n_trials=asked,
        timeout=timeout,
        catch=(TrialDiverged,),
        callbacks=[after_trial],
        show_progress_bar=progress and (asked is not None or timeout is not None),
        gc_after_trial=True,
    )


def _waiting(study: optuna.Study) -> bool:
    return bool(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))


def _has_complete(study: optuna.Study) -> bool:
    return bool(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))


def trials_table(study: optuna.Study) -> pd.DataFrame:
    """One row per trial: parameters, state, validation loss, mean NRMSE, epochs, seconds.

    Skipped grid trials ran nothing and are left out; a FAIL trial that is done says why.
    A ladder's table has one row per grid point instead, at the last rung it reached.
    """
    rows = []
    shown = (*_FINISHED, optuna.trial.TrialState.RUNNING)
    trials = [
        t for t in study.get_trials(deepcopy=False, states=shown) if _SKIPPED not in t.user_attrs
    ]
    if any(RUNG in t.user_attrs for t in trials):
        return _grid_table(trials)
    two = len(study.directions) > 1
    for t in trials:
        row = {"trial": t.number, "state": t.state.name, **t.params, "val_loss": loss(t)}
        if two:  # the latency objective, and what it stands for, measured after training
            timing = t.user_attrs.get("latency", {})
            row["latency_ms"] = t.user_attrs.get("latency_ms")
            row["measured_median_ms"] = timing.get("latency_median_ms")
            row["measured_p99_ms"] = timing.get("latency_p99_ms")
        rows.append(
            {
                **row,
                "val_nrmse_mean": t.user_attrs.get("val_nrmse_mean"),
                "epochs": t.user_attrs.get("epochs"),
                "seconds": t.user_attrs.get("train_seconds"),
                "reason": fail_reason(t) or t.user_attrs.get(OVER_LIMIT),
            }
        )
    return pd.DataFrame(rows)


def _grid_table(trials: list[optuna.trial.FrozenTrial]) -> pd.DataFrame:
    """A ladder's grid: each point at the last rung it reached, in the grid's order.

    ``val_loss`` is the point's validation loss at the end of that rung (PRUNED: it stopped
    there; COMPLETE: a finalist, trained on to early stopping), ``epochs`` its epochs in all,
    ``seconds`` its training time over all its rungs.
    """
    last: dict[int, tuple[tuple, optuna.trial.FrozenTrial]] = {}
    seconds: dict[int, float] = {}
    for t in trials:
        point, done = t.user_attrs[POINT], _done(t)
        if done:
            seconds[point] = seconds.get(point, 0.0) + t.user_attrs.get("train_seconds", 0.0)
        rank = (t.user_attrs[RUNG], done, t.state == optuna.trial.TrialState.RUNNING, t.number)
        if point not in last or rank > last[point][0]:
            last[point] = (rank, t)
    rows = []
    for point, (_, t) in sorted(last.items()):
        rows.append(
            {
                "point": point,
                "trial": t.number,
                "state": t.state.name,
                **t.params,
                "rung": t.user_attrs[RUNG],
                "val_loss": loss(t),
                "val_nrmse_mean": t.user_attrs.get("val_nrmse_mean"),
                "epochs": t.user_attrs.get("epochs"),
                "seconds": round(seconds.get(point, 0.0), 2),
                "reason": fail_reason(t),
            }
        )
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class StudySummary:
    """What a study's run ends with: its trials table, best trial and baselines."""

    table: pd.DataFrame  # trials_table
    best: optuna.trial.FrozenTrial | None  # lowest loss; None before any trial completes
    baselines: dict[str, Any]  # the tuned linear map's and persistence's objective
    front: list[optuna.trial.FrozenTrial] = dataclasses.field(default_factory=list)  # by loss
    fastest_near_best: optuna.trial.FrozenTrial | None = None  # two objectives: within 5 %
    study: optuna.Study | None = None

    def describe(self, paths: StudyPaths, store: Path | None) -> list[str]:
        """The lines ``study`` ends with; two objectives: the front, written and attached."""
        best = self.best
        if best is None:
            return []
        lines = [f"best trial {best.number}: validation loss {loss(best):.5f}, {best.params}"]
        if self.study is None or len(self.study.directions) == 1:
            return lines
        report = write_front(self.study, paths, store)
        fast = self.fastest_near_best
        lines += [
            f"Pareto front of {len(self.front)} trials (loss against latency):",
            report.table.to_markdown(index=False, floatfmt=".4g"),
            f"fastest within {NEAR_BEST:.0%} of the best loss: trial {fast.number}, loss "
            f"{loss(fast):.5f}, latency {fast.values[1]:.2f} ms ({fast.params})",
            *([check.describe()] if (check := proxy_check(self.front)) else []),
            f"front: {report.csv} and {report.figure}"
            + (f" (attached to the study: {report.artifact})" if report.artifact else ""),
        ]
        return lines


def summarize(study: optuna.Study) -> StudySummary:
    front = pareto_front(study)
    return StudySummary(
        trials_table(study),
        front[0] if front else None,
        dict(study.user_attrs.get("baselines", {})),
        front=front,
        fastest_near_best=fastest_near_best(study),
        study=study,
    )
