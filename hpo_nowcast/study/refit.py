"""A study's final model: its best trials' configurations retrained at the full budget.

A study's trials train at a search budget (the quick one: 12 epochs on every 8th window), a
proxy for ranking configurations, not a model to hand over. :func:`refit_study` retrains the
best ``top`` configurations at the paper's budget (early-stopping patience 20, at most 1000
epochs; by default on every 2nd training and validation window, ``paper-stride2``, half the
epoch's cost) with ``seeds`` seeds each, and scores each refit model on every test window
next to the tuned linear map and persistence.

Everything it writes lives under ``<run folder>/refit/`` (:class:`hpo_nowcast.paths.StudyPaths`):
one checkpoint per configuration and seed, a test NRMSE table per configuration, and
``refit.json``, the record of what is done. The study's user attribute ``refit`` names that
record; later commands (``evaluate``, ``export``) read it there, never re-derive the path.
The record is written after each seed, so a refit killed and run again trains only the seeds
not yet done; a seed in training saves its progress every ``REFIT_SAVE_EVERY`` epochs, and
the next run continues it from there (the same model as one uninterrupted training).
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import optuna
import pandas as pd
from tqdm import tqdm

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData, prepare_data
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
from hpo_nowcast.models.train_run import nrmse_table
from hpo_nowcast.models.training import train
from hpo_nowcast.models.training_state import load_training_state, training_identity
from hpo_nowcast.paths import RunPaths, StudyPaths, portable
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import EPOCHS, REFIT, TRAIN_SECONDS, study_paths
from hpo_nowcast.study.definitions import BUDGETS, REFIT_BUDGET, Budget
from hpo_nowcast.study.lookups import best_trials, trial_checkpoint
from hpo_nowcast.study.processes import SPAWN, setup_worker, start, stop, wait
from hpo_nowcast.study.progress import Channel
from hpo_nowcast.study.refit_progress import EpochBoard, EpochReport, ReportEpochs
from hpo_nowcast.study.refit_record import RefitRecord, RefitRun

_logger = logging.getLogger(__name__)

REFIT_SAVE_EVERY = 10  # epochs between a refit model's saves of its progress


@dataclass
class RefitResult:
    """What :func:`refit_study` returns: the record, its path and the tables it wrote."""

    record: RefitRecord
    path: Path
    tables: dict[int, pd.DataFrame]  # trial -> RefitRecord.table
    trained: int  # seeds trained by this call (the rest were done before)


def trial_config(trial: optuna.trial.FrozenTrial, store: ArtifactStore) -> RunConfig:
    """The run config a trial trained with, read from its checkpoint."""
    path = trial_checkpoint(trial, store)
    if not path.is_file():
        raise NowcastError(
            f"trial {trial.number}: no checkpoint file (a study keeps only its keep_best best "
            "checkpoints; ask for fewer with --top)"
        )
    return load_checkpoint(path).config


def refit_study(
    study: optuna.Study,
    store: ArtifactStore,
    top: int = 1,
    seeds: int = 1,
    budget: str | Budget | None = None,
    progress: bool = True,
    paths: StudyPaths | None = None,
    accelerator: str | None = None,
    trials: list[optuna.trial.FrozenTrial] | None = None,
    jobs: int = 1,
    channel: Channel | None = None,
) -> RefitResult:
    """Retrain the best ``top`` configurations (or the given ``trials``) at ``budget`` (a name of
    :data:`~hpo_nowcast.study.definitions.BUDGETS`, or a budget) with seeds 0 .. ``seeds`` - 1.

    Resumable: seeds already in the record are not trained again. ``store``: the command's
    artifact store, where the record and models go for every host. ``paths``: the study's
    folder (default: the one the study recorded, :func:`hpo_nowcast.study.attrs.study_paths`).
    ``jobs``: models trained at once, each in a worker process of one torch thread (a seed's
    training does not depend on where it runs: the same seed gives the same model).
    ``channel``: a progress channel (:mod:`hpo_nowcast.study.progress`) told of each model
    as it is done.
    """
    paths = paths or study_paths(study, RunPaths(store.root))
    path = paths.refit_record
    earlier = RefitRecord.load(path, store.root) if path.is_file() else None
    if budget is None:  # resume a refit at its own budget; a new one at the default
        budget = earlier.budget if earlier is not None else REFIT_BUDGET
    budget = budget if isinstance(budget, Budget) else BUDGETS[budget]
    record = earlier or RefitRecord(study.study_name, budget.name)
    if record.budget != budget.name:
        raise NowcastError(
            f"{path}: refit at budget '{record.budget}', not '{budget.name}'; delete it and "
            "the refit's *-progress.safetensors beside it to start over"
        )
    study.set_user_attr(REFIT, portable(path, store.root))
    chosen = trials or best_trials(study, top)
    configs = {t.number: budget.apply(trial_config(t, store)) for t in chosen}
    tasks = []
    for number, seed in ((t, s) for t in configs for s in range(seeds) if not record.done(t, s)):
        config = configs[number].replace("training", seed=seed)
        if accelerator is not None:  # where it trains, not what: the record stays valid
            config = config.replace("training", accelerator=accelerator)
        trial = next(t for t in chosen if t.number == number)
        tasks.append(_RefitTask(study.study_name, trial, config, budget, paths, store))
    trained = 0
    with tqdm(total=len(tasks), unit="model", desc="refit", disable=not progress) as bar:
        for run, table in _run_tasks(tasks, bar, jobs=jobs):
            record.runs.append(run)
            record.runs.sort(key=lambda r: (r.trial, r.seed))
            columns = table.drop(index="mean")
            record.baselines = {
                name: columns[("test", name)].astype(float).to_dict()
                for name in ("linear", "persistence")
            }
            record.linear = table.attrs["linear"]
            record.save(path, store.root)
            store.put(path)
            if channel is not None:
                channel.send("model")
            trained += 1
            bar.update()
    tables = {}
    for number in configs:
        if record.of_trial(number):
            tables[number] = record.table(number)
            tables[number].to_csv(paths.refit_table(number))
    return RefitResult(record, path, tables, trained)


@dataclass(frozen=True)
class _RefitTask:
    """One refit model to make: what a worker process needs to train, save and score it."""

    study_name: str
    trial: optuna.trial.FrozenTrial
    config: RunConfig
    budget: Budget
    paths: StudyPaths
    store: ArtifactStore


def _run_tasks(tasks: list[_RefitTask], bar: tqdm, jobs: int):
    """Each task's (run, test table), as they finish: in this process one after another, or,
    with ``jobs`` > 1, the trainings in that many worker processes (a trial's own model, taken
    as its refit, is taken here). Each training reports its epochs to ``bar``'s
    :class:`EpochBoard`."""
    prepared: dict[str, PreparedData] = {}
    remote = [t for t in tasks if not trained_as(t.trial, t.config, t.store)] if jobs > 1 else []
    if len(remote) < 2:
        remote = []
    board = EpochBoard(bar)
    for task in tasks:
        if all(task is not r for r in remote):
            bar.set_description(f"refit trial {task.trial.number} seed {task.config.training.seed}")
            yield board.finish(_refit_one(task, _data(prepared, task.config), report=board.show))
    if not remote:
        board.close()
        return
    workers = min(jobs, len(remote))
    bar.set_description(f"refit: {len(remote)} models in {workers} processes")
    finished: queue.SimpleQueue = queue.SimpleQueue()  # the workers' results, as they come

    def handle(message) -> None:  # in this process: epochs shown, results kept
        if isinstance(message, EpochReport):
            board.show(message)
        else:
            finished.put(message)

    todo = SPAWN.Queue()
    for task in [*remote, *[None] * workers]:  # None: a worker's end
        todo.put(task)
    with Channel(handle) as channel:
        processes = start(_refit_worker, [(todo, channel)] * workers)
        try:
            for _ in remote:
                yield board.finish(_next_result(finished, processes))
        except BaseException:  # Ctrl-C or `kill PID`: end the trainings, not wait for them
            stop(processes)  # a seed cut off is trained again by the next run
            raise
        finally:
            board.close()
        wait(processes)


def _next_result(finished: queue.SimpleQueue, processes: list):
    """The next model a worker finished; a worker's error is raised here."""
    while True:
        try:
            kind, value = finished.get(timeout=1.0)
        except queue.Empty:
            if any(process.is_alive() for process in processes):
                continue
            try:
                kind, value = finished.get(timeout=5.0)  # the last messages on their way
            except queue.Empty:
                codes = [process.exitcode for process in processes]
                raise RuntimeError(f"the refit workers ended early (exit codes {codes})") from None
        if kind == "failed":
            raise value
        return value


def _refit_worker(todo, channel: Channel) -> None:
    """A refit worker process: trains the models it takes until none is left."""
    setup_worker()
    while (task := todo.get()) is not None:
        try:
            done = _refit_one(task, prepare_data(task.config.data), report=channel.send)
        except (KeyboardInterrupt, SystemExit):  # stopped (Lightning exits on an interrupt)
            # End the process, not take the next seed: this one continues from its last
            # saved progress next time.
            raise SystemExit(130) from None
        except Exception as error:
            channel.send(("failed", error))
            raise
        channel.send(("done", done))


def _refit_one(
    task: _RefitTask, data: PreparedData, report: Callable[[EpochReport], None] | None = None
) -> tuple[RefitRun, pd.DataFrame]:
    """Train (or, where the trial trained exactly so, take) one refit model; save it and
    score it on the test windows next to the baselines."""
    trial, config, budget, paths, store = (
        task.trial,
        task.config,
        task.budget,
        task.paths,
        task.store,
    )
    seed = config.training.seed
    if trained_as(trial, config, store):  # the trial's own training is this very run
        _logger.info("refit trial %d seed %d: the trial's own model", trial.number, seed)
        model = load_checkpoint(trial_checkpoint(trial, store)).model
        val_loss, epochs = float(trial.values[0]), int(trial.user_attrs.get(EPOCHS, 0))
        seconds = float(trial.user_attrs.get(TRAIN_SECONDS, 0.0))
    else:
        progress = paths.refit_progress(trial.number, seed)  # a paper-budget refit takes hours
        identity = training_identity(config, data)  # a state of another training: refused
        store.get(progress)  # another host's try of this seed, stopped
        paused = load_training_state(progress, identity=identity) if progress.exists() else None
        callbacks = []
        if report is not None:
            callbacks = [ReportEpochs(report, trial.number, seed, config.training, paused)]
        try:
            result = train(
                config,
                data,
                progress=False,
                callbacks=callbacks,
                paused=paused,
                save_progress=(progress, REFIT_SAVE_EVERY),
            )
        except BaseException:  # stopped: any host may continue from its last save
            if progress.is_file():
                store.put(progress)
            raise
        model, val_loss, epochs = result.model, result.best_val_loss, result.epochs
        seconds = result.state.seconds  # over the calls that continued it
    table = nrmse_table(model, data, parts=("test",), linear_ridge=config.baselines.linear_ridge)
    checkpoint = save_checkpoint(
        paths.refit_model(trial.number, seed),
        model,
        config,
        data=data.describe(),
        extra={
            "study": task.study_name,
            "trial": trial.number,
            "refit_seed": seed,
            "budget": budget.name,
            "best_val_loss": val_loss,
            "epochs": epochs,
            "linear_baseline": table.attrs["linear"],
        },
    )
    store.put(checkpoint)  # for evaluate and export on any host
    paths.refit_progress(trial.number, seed).unlink(missing_ok=True)  # saved: not needed
    store.drop(paths.refit_progress(trial.number, seed))
    run = RefitRun(
        trial=trial.number,
        seed=seed,
        checkpoint=str(checkpoint),
        val_loss=val_loss,
        epochs=epochs,
        seconds=round(seconds, 1),
        test_nrmse=table.drop(index="mean").iloc[:, 0].astype(float).to_dict(),
        guard=_gains(model),
    )
    return run, table


def _gains(model) -> dict[str, float] | None:
    guard = getattr(model, "guard", None)
    return None if guard is None else {k: v["gain"] for k, v in guard.items()}


def trained_as(trial: optuna.trial.FrozenTrial, config: RunConfig, store: ArtifactStore) -> bool:
    """Whether the trial's checkpoint was trained exactly as ``config`` would train it (same
    data, model, budget and seed; threads and accelerator aside): a ladder's finalist trains
    to the paper's early stopping, so its refit with the study's seed is the trial itself."""
    path = trial_checkpoint(trial, store)
    if not path.is_file() or not trial.values:
        return False

    def what(c: RunConfig) -> dict:
        fields = c.to_dict()
        for key in ("threads", "accelerator"):
            fields["training"].pop(key, None)
        return fields

    return what(load_checkpoint(path).config) == what(config)


def _data(prepared: dict[str, PreparedData], config: RunConfig) -> PreparedData:
    key = repr(config.data)
    if key not in prepared:
        prepared[key] = prepare_data(config.data)
    return prepared[key]
