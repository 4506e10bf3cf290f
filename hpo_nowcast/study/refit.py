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

import json
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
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
from hpo_nowcast.paths import StudyPaths, located, portable, study_paths, write_atomically
from hpo_nowcast.study.definitions import BUDGETS, REFIT_BUDGET, Budget
from hpo_nowcast.study.refit_progress import EpochBoard, EpochReport, ReportEpochs
from hpo_nowcast.study.storage import fetch, share, trial_checkpoint, unshare

_logger = logging.getLogger(__name__)

#: The study user attribute that holds the path of the refit record.
REFIT_ATTRIBUTE = "refit"
REFIT_SAVE_EVERY = 10  # epochs between a refit model's saves of its progress


@dataclass(frozen=True)
class RefitRun:
    """One configuration retrained with one seed."""

    trial: int
    seed: int
    checkpoint: str
    val_loss: float
    epochs: int
    seconds: float
    test_nrmse: dict[str, float]  # per target variable, dropout off
    guard: dict[str, float] | None = None  # a hybrid's guard: its gain per target variable

    @property
    def test_nrmse_mean(self) -> float:
        return float(np.nanmean(list(self.test_nrmse.values())))


@dataclass
class RefitRecord:
    """What a study's refit has done so far (``refit.json``)."""

    study: str
    budget: str
    runs: list[RefitRun] = field(default_factory=list)
    baselines: dict[str, dict[str, float]] = field(default_factory=dict)  # name -> variable
    linear: str = ""  # the linear map's ridge(s)

    def done(self, trial: int, seed: int) -> bool:
        return any(r.trial == trial and r.seed == seed for r in self.runs)

    def of_trial(self, trial: int) -> list[RefitRun]:
        return sorted((r for r in self.runs if r.trial == trial), key=lambda r: r.seed)

    def choose(self, trial: int | None = None, seed: int | None = None) -> RefitRun:
        """The refit model to use: the seed with the lowest validation loss of the best
        configuration (the lowest mean validation loss over its seeds), unless given."""
        runs = self.runs if trial is None else self.of_trial(trial)
        if not runs:
            raise NowcastError(f"study '{self.study}': no refit model of trial {trial}")
        if trial is None:
            trials = {r.trial for r in runs}
            trial = min(trials, key=lambda t: np.mean([r.val_loss for r in self.of_trial(t)]))
            runs = self.of_trial(trial)
        if seed is not None:
            runs = [r for r in runs if r.seed == seed]
            if not runs:
                raise NowcastError(f"study '{self.study}': trial {trial} has no refit seed {seed}")
        return min(runs, key=lambda r: r.val_loss)

    def table(self, trial: int) -> pd.DataFrame:
        """Test NRMSE per variable: the refit model (mean and spread over seeds), the tuned
        linear map and persistence, the model's ratio to the map, a hybrid's guard gain (mean
        over seeds) and which of the three is best; the last row is the mean over variables.
        """
        runs = self.of_trial(trial)
        scores = pd.DataFrame([r.test_nrmse for r in runs]).T  # variables x seeds
        scores.loc["mean"] = scores.mean(axis=0)
        frame = pd.DataFrame(
            {
                "refit mean": scores.mean(axis=1),
                "refit std": scores.std(axis=1, ddof=1) if len(runs) > 1 else np.nan,
                **{name: pd.Series(values) for name, values in self.baselines.items()},
            }
        )
        for name in self.baselines:
            frame.loc["mean", name] = np.nanmean(list(self.baselines[name].values()))
        frame = frame.reindex([*runs[0].test_nrmse, "mean"])  # the variables' own order
        if "linear" in frame:
            frame["ratio to linear"] = frame["refit mean"] / frame["linear"]
        if all(r.guard for r in runs):
            gains = pd.DataFrame([r.guard for r in runs]).mean(axis=0)
            frame["guard gain"] = gains.reindex(frame.index)
        frame["best"] = [_best_of(row) for _, row in frame.iterrows()]
        frame.attrs["seeds"] = [r.seed for r in runs]
        return frame

    def save(self, path: Path) -> None:
        """Written whole (never half a record), its models' paths relative to the runs root
        where they lie under it (:func:`hpo_nowcast.paths.portable`)."""
        raw = asdict(self)
        for run in raw["runs"]:
            run["checkpoint"] = portable(run["checkpoint"])
        write_atomically(path, json.dumps(raw, indent=1) + "\n")
        share(path)

    @classmethod
    def load(cls, path: Path) -> RefitRecord:
        raw = json.loads(path.read_text())
        runs = [{**run, "checkpoint": str(located(run["checkpoint"]))} for run in raw["runs"]]
        return cls(**{**raw, "runs": [RefitRun(**run) for run in runs]})


def _best_of(row: pd.Series) -> str:
    """Who is best on a variable: ``persistence`` where it beats the model and the map;
    ``map (guard)`` where a hybrid's guard gave the channel to its linear part (gain under
    0.05); else ``network`` or ``linear map``, whichever has the lower NRMSE."""
    model, linear = row.get("refit mean"), row.get("linear", np.nan)
    held = row.get("persistence", np.nan)
    if pd.notna(held) and held < model and not held >= linear:
        return "persistence"
    gain = row.get("guard gain", np.nan)
    if pd.notna(gain) and gain < 0.05:
        return "map (guard)"
    return "linear map" if pd.notna(linear) and linear < model else "network"


@dataclass
class RefitResult:
    """What :func:`refit_study` returns: the record, its path and the tables it wrote."""

    record: RefitRecord
    path: Path
    tables: dict[int, pd.DataFrame]  # trial -> RefitRecord.table
    trained: int  # seeds trained by this call (the rest were done before)


def refit_record(study: optuna.Study) -> RefitRecord | None:
    """The study's refit record (fetched from the artifact store where another host wrote
    it), or None before any refit."""
    path = study.user_attrs.get(REFIT_ATTRIBUTE)
    record = fetch(located(path)) if path else None
    return RefitRecord.load(record) if record is not None and record.is_file() else None


def best_trials(study: optuna.Study, top: int) -> list[optuna.trial.FrozenTrial]:
    """The ``top`` complete trials with the lowest validation loss; with two objectives, the
    first ``top`` of the Pareto front by loss (a trial off the front is beaten on both)."""
    from hpo_nowcast.study.front import is_multi_objective, loss, pareto_front

    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        raise NowcastError(f"study '{study.study_name}' has no complete trial yet")
    if is_multi_objective(study):
        return pareto_front(study)[:top]
    return sorted(complete, key=loss)[:top]


def trial_config(trial: optuna.trial.FrozenTrial) -> RunConfig:
    """The run config a trial trained with, read from its checkpoint."""
    path = trial_checkpoint(trial)
    if not path.is_file():
        raise NowcastError(
            f"trial {trial.number}: no checkpoint file (a study keeps only its keep_best best "
            "checkpoints; ask for fewer with --top)"
        )
    return load_checkpoint(path).config


def refit_study(
    study: optuna.Study,
    top: int = 1,
    seeds: int = 1,
    budget: str | Budget | None = None,
    progress: bool = True,
    paths: StudyPaths | None = None,
    accelerator: str | None = None,
    trials: list[optuna.trial.FrozenTrial] | None = None,
    jobs: int = 1,
) -> RefitResult:
    """Retrain the best ``top`` configurations (or the given ``trials``) at ``budget`` (a name of
    :data:`~hpo_nowcast.study.definitions.BUDGETS`, or a budget) with seeds 0 .. ``seeds`` - 1.

    Resumable: seeds already in the record are not trained again. ``paths``: the study's
    folder (default: the one the study recorded, :func:`hpo_nowcast.paths.study_paths`).
    ``jobs``: models trained at once, each in a worker process of one torch thread (a seed's
    training does not depend on where it runs: the same seed gives the same model).
    """
    paths = paths or study_paths(study)
    path = paths.refit_record
    earlier = RefitRecord.load(path) if path.is_file() else None
    if budget is None:  # resume a refit at its own budget; a new one at the default
        budget = earlier.budget if earlier is not None else REFIT_BUDGET
    budget = budget if isinstance(budget, Budget) else BUDGETS[budget]
    record = earlier or RefitRecord(study.study_name, budget.name)
    if record.budget != budget.name:
        raise NowcastError(
            f"{path}: refit at budget '{record.budget}', not '{budget.name}'; delete it and "
            "the refit's *-progress.safetensors beside it to start over"
        )
    study.set_user_attr(REFIT_ATTRIBUTE, portable(path))
    chosen = trials or best_trials(study, top)
    configs = {t.number: budget.apply(trial_config(t)) for t in chosen}
    tasks = []
    for number, seed in ((t, s) for t in configs for s in range(seeds) if not record.done(t, s)):
        config = configs[number].replace("training", seed=seed)
        if accelerator is not None:  # where it trains, not what: the record stays valid
            config = config.replace("training", accelerator=accelerator)
        trial = next(t for t in chosen if t.number == number)
        tasks.append(_RefitTask(study.study_name, trial, config, budget, paths))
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
            record.save(path)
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


def _run_tasks(tasks: list[_RefitTask], bar: tqdm, jobs: int):
    """Each task's (run, test table), as they finish: in this process one after another, or,
    with ``jobs`` > 1, the trainings in that many worker processes (a trial's own model, taken
    as its refit, is taken here). Each training reports its epochs to ``bar``'s
    :class:`EpochBoard`."""
    prepared: dict[str, PreparedData] = {}
    remote = [t for t in tasks if not trained_as(t.trial, t.config)] if jobs > 1 else []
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
    context = multiprocessing.get_context("spawn")
    workers = min(jobs, len(remote))
    bar.set_description(f"refit: {len(remote)} models in {workers} processes")
    epochs = context.Queue()  # the workers' epoch reports, shown here as they come
    listening = threading.Thread(target=board.listen, args=(epochs,), daemon=True)
    listening.start()
    with ProcessPoolExecutor(
        workers, mp_context=context, initializer=_setup_refit_worker, initargs=(epochs,)
    ) as pool:
        try:
            for future in as_completed([pool.submit(_refit_in_worker, t) for t in remote]):
                yield board.finish(future.result())
        except BaseException:  # Ctrl-C or `kill PID`: end the trainings, not wait for them
            processes = list(pool._processes.values())  # shutdown forgets them
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:  # a seed cut off is trained again by the next run
                process.terminate()
                process.join()
            raise
        finally:
            epochs.put(None)  # the listener's end
            listening.join(timeout=5)
            board.close()


_worker_epochs = None  # a refit worker's queue of epoch reports (set by its initializer)


def _setup_refit_worker(epochs) -> None:
    from hpo_nowcast.study.workers import setup_worker

    global _worker_epochs
    setup_worker()
    _worker_epochs = epochs


def _refit_in_worker(task: _RefitTask) -> tuple[RefitRun, pd.DataFrame]:
    report = None if _worker_epochs is None else _worker_epochs.put
    try:
        return _refit_one(task, prepare_data(task.config.data), report=report)
    except (KeyboardInterrupt, SystemExit):  # stopped (Lightning exits on an interrupt)
        # End the process: a pool worker that returned would take the next seed and train
        # on. This seed continues from its last saved progress next time.
        os._exit(130)


def _refit_one(
    task: _RefitTask, data: PreparedData, report: Callable[[EpochReport], None] | None = None
) -> tuple[RefitRun, pd.DataFrame]:
    """Train (or, where the trial trained exactly so, take) one refit model; save it and
    score it on the test windows next to the baselines."""
    trial, config, budget, paths = task.trial, task.config, task.budget, task.paths
    seed = config.training.seed
    if trained_as(trial, config):  # the trial's own training is this very run
        _logger.info("refit trial %d seed %d: the trial's own model", trial.number, seed)
        model = load_checkpoint(trial_checkpoint(trial)).model
        val_loss, epochs = float(trial.values[0]), int(trial.user_attrs.get("epochs", 0))
        seconds = float(trial.user_attrs.get("train_seconds", 0.0))
    else:
        progress = paths.refit_progress(trial.number, seed)  # a paper-budget refit takes hours
        identity = training_identity(config, data)  # a state of another training: refused
        fetch(progress)  # another host's try of this seed, stopped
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
            share(progress)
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
    share(checkpoint)  # for evaluate and export on any host
    paths.refit_progress(trial.number, seed).unlink(missing_ok=True)  # saved: not needed
    unshare(paths.refit_progress(trial.number, seed))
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


def trained_as(trial: optuna.trial.FrozenTrial, config: RunConfig) -> bool:
    """Whether the trial's checkpoint was trained exactly as ``config`` would train it (same
    data, model, budget and seed; threads and accelerator aside): a ladder's finalist trains
    to the paper's early stopping, so its refit with the study's seed is the trial itself."""
    path = trial_checkpoint(trial)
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


def describe(record: RefitRecord, run: RefitRun) -> str:
    """One line naming the refit model a command took."""
    return (
        f"refit model of trial {run.trial}, seed {run.seed} ({record.budget} budget, "
        f"{run.epochs} epochs, validation loss {run.val_loss:.5f}): {run.checkpoint}"
    )


def refit_rows(record: RefitRecord) -> pd.DataFrame:
    """One row per refit model: trial, seed, epochs, validation loss, test NRMSE mean."""
    return pd.DataFrame(
        [
            {
                "trial": r.trial,
                "seed": r.seed,
                "epochs": r.epochs,
                "val_loss": r.val_loss,
                "test_nrmse_mean": r.test_nrmse_mean,
            }
            for r in record.runs
        ]
    )
