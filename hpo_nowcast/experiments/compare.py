"""Grid, random search and Bayesian optimization at equal compute: the paper's open question.

A comparison runs, in each space, the paper's 24 grid points under every training seed, then
every sampler under the same seeds. All runs train on one torch thread with pruning off (the
grid prunes nothing, so neither does any other method: a pruned trial is a cheaper, different
measurement). Every sampler's run gets the same CPU seconds, those of the median grid seed's 24
trials, and ends at the first trial that finishes past them; that trial counts
(:class:`CPUBudget`). The grid's curve takes its points in a seeded random order
(:meth:`RunHistory.in_order`): its trials do not depend on the order they ran in.

Each finished run is one small JSON file (:func:`save_part`), so a comparison that spans
sessions commits its finished runs, never the storage, and a fresh clone takes them from
there. :mod:`hpo_nowcast.experiments.compare_report` turns the histories into the table and figure.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData, prepare_data
from hpo_nowcast.errors import ConfigError, NowcastError
from hpo_nowcast.paths import RunPaths, write_atomically
from hpo_nowcast.study.attrs import BASELINES, CPU_SECONDS, INTERRUPTED
from hpo_nowcast.study.grid_once import is_done
from hpo_nowcast.study.plan import StudyPlan, plan_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import open_storage

NOT_REACHED = "not reached"


@dataclass(frozen=True)
class Space:
    """A space compared: the definition the samplers search, and the grid on its model."""

    name: str
    searched: str  # a packaged study definition (or a path)
    grid: str  # the paper's 24 points, on this space's model, the rest at the defaults


SPACES = {
    "paper": Space("paper", "paper-space", "paper-grid"),  # the paper's plain model
    "default": Space("default", "hybrid-space", "hybrid-grid"),  # the main job's hybrid
}


@dataclass(frozen=True)
class Method:
    """A search method: an Optuna sampler, with its start-up trials where not the space's."""

    name: str
    sampler: str
    n_startup_trials: int | None = None

    @property
    def bayesian(self) -> bool:
        return self.sampler in ("tpe", "gp")


METHODS = {
    method.name: method
    for method in (
        Method("grid", "grid"),
        Method("random", "random"),
        Method("tpe", "tpe"),  # as the main job runs it: 8 random start-up trials
        Method("tpe-startup4", "tpe", n_startup_trials=4),  # modelling from the 5th trial
        Method("gp", "gp"),
    )
}
COMPARED = ("random", "tpe", "tpe-startup4", "gp")  # the methods given the grid's budget


@dataclass(frozen=True)
class CPUBudget:
    """Stops a study at the first trial that finishes with the study's CPU seconds at or past
    ``seconds``; that trial counts. Every finished trial's CPU seconds count, pruned and failed
    ones too; an interrupted trial's do not (it runs again)."""

    seconds: float

    def spent(self, study: optuna.Study) -> float:
        return sum(trial_cpu_seconds(t) for t in study.get_trials(deepcopy=False) if counts(t))

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if self.spent(study) >= self.seconds:
            study.stop()


def counts(trial: optuna.trial.FrozenTrial) -> bool:
    """A trial that is part of a run's result: done, neither skipped nor interrupted."""
    return is_done(trial) and INTERRUPTED not in trial.user_attrs


def trial_cpu_seconds(trial: optuna.trial.FrozenTrial) -> float:
    return float(trial.user_attrs.get(CPU_SECONDS, 0.0))


@dataclass(frozen=True)
class RunHistory:
    """One run of a comparison: its trials in the order they ran, as the table needs them."""

    method: str
    space: str
    seed: int
    study: str
    values: tuple[float, ...]  # per trial; NaN for a pruned or failed trial
    cpu_seconds: tuple[float, ...]  # per trial
    params: tuple[dict[str, Any], ...]  # per trial
    distributions: dict[str, str] = dataclasses.field(default_factory=dict)  # Optuna's JSON
    linear: float | None = None  # the tuned linear map's value of the objective

    @classmethod
    def of(cls, study: optuna.Study, method: str, space: str, seed: int) -> RunHistory:
        trials = sorted(
            (t for t in study.get_trials(deepcopy=False) if counts(t)), key=lambda t: t.number
        )
        complete = optuna.trial.TrialState.COMPLETE
        distributions: dict[str, str] = {}
        for trial in trials:
            for name, distribution in trial.distributions.items():
                distributions[name] = optuna.distributions.distribution_to_json(distribution)
        return cls(
            method=method,
            space=space,
            seed=seed,
            study=study.study_name,
            values=tuple(t.values[0] if t.state == complete else math.nan for t in trials),
            cpu_seconds=tuple(trial_cpu_seconds(t) for t in trials),
            params=tuple(dict(t.params) for t in trials),
            distributions=distributions,
            linear=study.user_attrs.get(BASELINES, {}).get("linear"),
        )

    def in_order(self) -> RunHistory:
        """The trials in the order this run takes them: the grid's points in an order drawn
        from its seed (it ran them in the grid's fixed order, each with the run's training
        seed, so the order changes no result), every other run as it ran."""
        if self.method != "grid":
            return self
        order = np.random.default_rng(self.seed).permutation(len(self.values))
        return dataclasses.replace(
            self,
            values=tuple(self.values[i] for i in order),
            cpu_seconds=tuple(self.cpu_seconds[i] for i in order),
            params=tuple(self.params[i] for i in order),
        )

    def within(self, budget: float | None) -> RunHistory:
        """The trials up to and with the first that finishes past ``budget`` CPU seconds."""
        if budget is None:
            return self
        spent = np.cumsum(self.cpu_seconds)
        past = np.flatnonzero(spent >= budget)
        end = int(past[0]) + 1 if len(past) else len(self.values)
        return dataclasses.replace(
            self,
            values=self.values[:end],
            cpu_seconds=self.cpu_seconds[:end],
            params=self.params[:end],
        )

    def spent(self) -> np.ndarray:
        """The run's CPU seconds at the end of each trial."""
        return np.cumsum(np.asarray(self.cpu_seconds, dtype=float))

    def best_so_far(self) -> np.ndarray:
        values = np.asarray(self.values, dtype=float)
        return np.minimum.accumulate(np.where(np.isnan(values), np.inf, values))

    def best(self) -> float:
        best = self.best_so_far()
        return float(best[-1]) if len(best) and np.isfinite(best[-1]) else math.nan

    def best_params(self) -> dict[str, Any] | None:
        values = np.asarray(self.values, dtype=float)
        if not np.isfinite(values).any():
            return None
        return self.params[int(np.nanargmin(values))]

    def cpu_to_reach(self, target: float) -> float:
        """CPU seconds at the end of the trial whose best so far first reached ``target``;
        inf if none did."""
        reached = np.flatnonzero(self.best_so_far() <= target)
        return float(self.spent()[reached[0]]) if len(reached) else math.inf

    def trials_to_reach(self, target: float) -> float:
        reached = np.flatnonzero(self.best_so_far() <= target)
        return float(reached[0] + 1) if len(reached) else math.inf

    def frozen_trials(self) -> list[optuna.trial.FrozenTrial]:
        """The run's trials as Optuna's (for importances and the stopping rule)."""
        distributions = {
            name: optuna.distributions.json_to_distribution(text)
            for name, text in self.distributions.items()
        }
        complete, failed = optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL
        trials = []
        for number, (value, params) in enumerate(zip(self.values, self.params, strict=True)):
            finished = not math.isnan(value)
            trial = optuna.trial.create_trial(
                params=params,
                distributions={name: distributions[name] for name in params},
                value=value if finished else None,
                state=complete if finished else failed,
            )
            trial.number = number
            trials.append(trial)
        return trials


@dataclass(frozen=True)
class ComparisonPlan:
    """Which runs a comparison makes: every method and seed in every space."""

    cell: str = "gru"
    budget: str = "quick"
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    methods: tuple[str, ...] = COMPARED
    spaces: tuple[str, ...] = tuple(SPACES)
    max_trials: int = 240  # a cap on a run's trials, far past what the CPU budget allows

    def __post_init__(self) -> None:
        unknown = sorted(set(self.methods) - set(COMPARED)) + sorted(set(self.spaces) - set(SPACES))
        if unknown:
            raise ConfigError(f"compare: unknown method or space {unknown[0]!r}")
        if not self.seeds:
            raise ConfigError("compare: at least one seed")

    def study(
        self, config: RunConfig, method: str, space: str, seed: int, paths: RunPaths | None = None
    ) -> StudyPlan:
        """One run's study: one torch thread, no pruning, the method's start-up trials."""
        chosen, where = METHODS[method], SPACES[space]
        plan = plan_study(
            config.replace("training", threads=1),  # CPU seconds of one thread, comparable
            self.cell,
            sampler=chosen.sampler,
            budget=self.budget,
            seed=seed,
            space=where.grid if chosen.sampler == "grid" else where.searched,
            paths=paths,
            name=f"{self.cell}-compare-{self.budget}-{space}-{method}-seed{seed}",
        )
        startup = chosen.n_startup_trials
        definition = dataclasses.replace(
            plan.definition,
            pruner="none",
            n_startup_trials=plan.definition.n_startup_trials if startup is None else startup,
        )
        return dataclasses.replace(plan, definition=definition)


def grid_budget(grids: list[RunHistory]) -> float:
    """The CPU seconds every run of a space gets: the median grid seed's, all 24 points."""
    return float(np.median([sum(h.cpu_seconds) for h in grids]))


def run_comparison(
    plan: ComparisonPlan,
    config: RunConfig,
    paths: RunPaths | None = None,
    progress: bool = True,
    announce: Callable[[str], None] = print,
    data: PreparedData | None = None,
    report_only: bool = False,
    parts: Path | None = None,
) -> tuple[list[RunHistory], dict[str, float]]:
    """Run or resume every run of the comparison: in each space the grid's seeds first (they
    set the budget), then each seed's methods. Returns the histories and each space's budget.

    With ``report_only`` nothing trains: runs neither committed nor in the storage are left
    out (and said so). ``parts``: the folder of one file per finished run (:func:`save_part`).
    """
    if not report_only:
        data = data or prepare_data(
            plan.study(config, "random", plan.spaces[0], seed=0).config.data
        )
    histories: list[RunHistory] = []
    budgets: dict[str, float] = {}
    runs = len(plan.spaces) * len(plan.seeds) * (1 + len(plan.methods))
    done = 0

    def one(method: str, space: str, seed: int, budget: float | None) -> RunHistory | None:
        nonlocal done
        done += 1
        study_plan = plan.study(config, method, space, seed=seed, paths=paths)
        head = f"[{done}/{runs}] {study_plan.name}"
        fingerprint = None if data is None else study_plan.fingerprint(data)
        part = None if parts is None else load_part(parts, study_plan.name, fingerprint)
        if part is not None:
            announce(f"{head}: finished, taken from {parts / (study_plan.name + '.json')}")
            return part
        study = _stored(study_plan)
        if report_only:
            if study is None:
                announce(f"{head}: not run yet, left out")
                return None
            return RunHistory.of(study, method, space, seed=seed)
        limit = CPUBudget(budget) if budget is not None else None
        if study is None or limit is None or limit.spent(study) < limit.seconds:
            announce(head + ("" if budget is None else f" (budget {budget:.0f} CPU s)"))
            study = run_study(
                study_plan,
                data,
                n_trials=None if method == "grid" else plan.max_trials,
                timeout=None,
                progress=progress,
                callbacks=[] if limit is None else [limit],
            )
        history = RunHistory.of(study, method, space, seed=seed)
        if parts is not None:
            save_part(parts, history, fingerprint)
        return history

    for space in plan.spaces:
        grids = [
            h
            for seed in plan.seeds
            if (h := one("grid", space, seed=seed, budget=None)) is not None
        ]
        histories += grids
        if not grids:
            announce(f"{space} space: no grid run yet, so no budget: its other runs wait")
            done += len(plan.seeds) * len(plan.methods)
            continue
        budgets[space] = grid_budget(grids)
        announce(f"{space} space: {budgets[space]:.0f} CPU s per run, the median grid seed's")
        for seed in plan.seeds:
            for method in plan.methods:
                history = one(method, space, seed=seed, budget=budgets[space])
                if history is not None:
                    histories.append(history)
    if not histories:
        raise ConfigError("no run of this comparison yet: run compare without --report-only")
    return histories, budgets


def _stored(plan: StudyPlan) -> optuna.Study | None:
    try:
        return optuna.load_study(study_name=plan.name, storage=open_storage(plan.storage_url))
    except KeyError:
        return None


def save_part(folder: Path, history: RunHistory, fingerprint: str | None) -> Path:
    """A finished run of a comparison as one small JSON file (its history and fingerprint)."""
    path = Path(folder) / f"{history.study}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {**dataclasses.asdict(history), "fingerprint": fingerprint}
    return write_atomically(path, json.dumps(record, indent=1) + "\n")


def load_part(folder: Path, name: str, fingerprint: str | None) -> RunHistory | None:
    """The history :func:`save_part` wrote for run ``name``; None where there is none, or
    where it was run on other data or settings (``fingerprint``; None: not checked)."""
    path = Path(folder) / f"{name}.json"
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        recorded = record.pop("fingerprint", None)
        history = RunHistory(
            **{
                **record,
                "values": tuple(record["values"]),
                "cpu_seconds": tuple(record["cpu_seconds"]),
                "params": tuple(record["params"]),
            }
        )
    except (json.JSONDecodeError, TypeError, KeyError) as error:
        raise NowcastError(
            f"{path}: not a finished run of compare ({type(error).__name__}: {error}); "
            "delete it to run that study again"
        ) from None
    return None if fingerprint is not None and recorded != fingerprint else history
