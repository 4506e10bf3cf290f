"""Grid search against Bayesian optimization: the paper's open question, measured.

:func:`run_comparison` runs (or resumes, or simply reads) the paper's grid study of one cell
and seeded studies of the other samplers in the paper's space and the widened one, all at one
budget on one storage. :func:`comparison_table` says, per sampler and space, how many trials
each run needed to reach the grid's best validation loss (a run that never got there counts as
*not reached*, not as its trial count), the best loss within the first ``within`` trials, and
the CPU time spent; :func:`plot_histories` draws the best-so-far curve of every run.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import optuna
import pandas as pd

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData, prepare_data
from hpo_nowcast.errors import ConfigError, NowcastError
from hpo_nowcast.paths import RunPaths, write_atomically
from hpo_nowcast.study.plan import StudyPlan, plan_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import open_storage
from hpo_nowcast.tables import markdown_table

#: The two spaces compared: the paper's three dimensions as ranges, and the widened one;
#: and the paper's grid that the samplers race. Packaged study definitions, by name.
SPACES = {"paper": "paper-space", "wide": "wide-space"}
GRID = "paper-grid"
NOT_REACHED = "not reached"


COMPARED = ("tpe", "gp", "random")  # the one-objective samplers that race the grid


@dataclass(frozen=True)
class RunHistory:
    """One study of a comparison, reduced to what the table and the plot need."""

    sampler: str
    space: str  # "paper" or "wide"; the grid is "paper"
    seed: int
    study: str
    values: tuple[float, ...]  # per trial in trial order; NaN for pruned or failed trials
    cpu_seconds: float
    linear: float | None = None  # the tuned linear map's value of the objective

    @classmethod
    def of(cls, study: optuna.Study, sampler: str, space: str, seed: int) -> RunHistory:
        trials = [
            t
            for t in study.get_trials(deepcopy=False)
            # not the grid's duplicates, nor a trial interrupted (it ran again, on resume)
            if t.state.is_finished() and not {"skipped", "interrupted"} & set(t.user_attrs)
        ]
        trials.sort(key=lambda t: t.number)
        values = tuple(
            t.values[0] if t.state == optuna.trial.TrialState.COMPLETE else math.nan for t in trials
        )
        cpu = sum(float(t.user_attrs.get("cpu_seconds", 0.0)) for t in trials)
        linear = study.user_attrs.get("baselines", {}).get("linear")
        return cls(sampler, space, seed, study.study_name, values, cpu, linear)

    def best_so_far(self) -> np.ndarray:
        values = np.array(self.values, dtype=float)
        return np.minimum.accumulate(np.where(np.isnan(values), np.inf, values))

    def trials_to_reach(self, target: float) -> float:
        """1-based trial count at which the best so far first reached ``target``; inf if never."""
        reached = np.flatnonzero(self.best_so_far() <= target)
        return float(reached[0] + 1) if len(reached) else math.inf

    def best_within(self, trials: int) -> float:
        best = self.best_so_far()[:trials]
        return float(best[-1]) if len(best) and np.isfinite(best[-1]) else math.nan


@dataclass(frozen=True)
class ComparisonPlan:
    """Which studies a comparison runs."""

    cell: str
    budget: str = "quick"
    seeds: tuple[int, ...] = (0, 1, 2)
    samplers: tuple[str, ...] = COMPARED
    spaces: tuple[str, ...] = ("paper", "wide")
    n_trials: int = 24

    def studies(
        self, config: RunConfig, paths: RunPaths | None = None
    ) -> list[tuple[str, str, int, StudyPlan]]:
        """(sampler, space, seed, plan) of every study, the grid first."""
        grid = plan_study(
            config, self.cell, sampler="grid", budget=self.budget, space=GRID, paths=paths
        )
        plans = [("grid", "paper", 0, grid)]
        for sampler in self.samplers:
            for seed in self.seeds:
                for space in self.spaces:
                    plan = plan_study(
                        config,
                        self.cell,
                        sampler=sampler,
                        budget=self.budget,
                        seed=seed,
                        space=SPACES[space],
                        paths=paths,
                        space_label="" if space == "paper" else space,
                    )
                    plans.append((sampler, space, seed, plan))
        return plans


def run_comparison(
    plan: ComparisonPlan,
    config: RunConfig,
    paths: RunPaths | None = None,
    progress: bool = True,
    announce: Callable[[str], None] = print,
    data: PreparedData | None = None,
    report_only: bool = False,
    parts: Path | None = None,
) -> list[RunHistory]:
    """Run or resume every study of the comparison; returns their histories, the grid first.

    With ``report_only`` nothing trains: studies not in the storage yet are left out (and
    said so), unfinished ones count with the trials they have. ``parts``: a folder of one small
    file per finished study (:func:`save_part`), written as each study ends; a study found
    there, of the same fingerprint, is taken from it and not run again, so that a comparison
    that spans sessions (or a fresh clone) commits its finished studies, never the storage.
    """
    studies = plan.studies(config, paths)
    if not report_only:
        data = data or prepare_data(studies[0][3].config.data)  # one budget: one data set
    histories = []
    for index, (sampler, space, seed, study_plan) in enumerate(studies, start=1):
        head = f"[{index}/{len(studies)}] {study_plan.name}: {sampler}, {space} space, seed {seed}"
        fingerprint = None if data is None else study_plan.fingerprint(data)
        part = None if parts is None else load_part(parts, study_plan.name, fingerprint)
        if part is not None:
            announce(f"{head}: finished, taken from {parts / (study_plan.name + '.json')}")
            histories.append(part)
            continue
        if report_only:
            try:
                study = optuna.load_study(
                    study_name=study_plan.name, storage=open_storage(study_plan.storage_url)
                )
            except KeyError:
                announce(f"{head}: not run yet, left out")
                continue
            history = RunHistory.of(study, sampler, space, seed=seed)
            expected = len(study_plan.definition.grid()) if sampler == "grid" else plan.n_trials
            if len(history.values) < expected:
                announce(f"{head}: unfinished, {len(history.values)} of {expected} trials")
        else:
            announce(head)
            n_trials = None if sampler == "grid" else plan.n_trials
            study = run_study(study_plan, data, n_trials=n_trials, timeout=None, progress=progress)
            history = RunHistory.of(study, sampler, space, seed=seed)
            if parts is not None:
                save_part(parts, history, fingerprint)
        histories.append(history)
    if not any(h.sampler == "grid" for h in histories):
        raise ConfigError("the grid study has not been run yet: run compare without --report-only")
    return histories


def save_part(folder: Path, history: RunHistory, fingerprint: str | None) -> Path:
    """A finished study of a comparison as one small JSON file (its history and fingerprint)."""
    path = Path(folder) / f"{history.study}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {**dataclasses.asdict(history), "fingerprint": fingerprint}
    return write_atomically(path, json.dumps(record, indent=1) + "\n")


def load_part(folder: Path, name: str, fingerprint: str | None) -> RunHistory | None:
    """The history :func:`save_part` wrote for study ``name``; None where there is none, or
    where it was run on other data or settings (``fingerprint``; None: not checked)."""
    path = Path(folder) / f"{name}.json"
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        recorded = record.pop("fingerprint", None)
        history = RunHistory(**{**record, "values": tuple(record["values"])})
    except (json.JSONDecodeError, TypeError, KeyError) as error:
        raise NowcastError(
            f"{path}: not a finished study of compare ({type(error).__name__}: {error}); "
            "delete it to run that study again"
        ) from None
    return None if fingerprint is not None and recorded != fingerprint else history


def _median_and_range(values: list[float], digits: str) -> tuple[str, str]:
    def show(v: float) -> str:
        return NOT_REACHED if math.isinf(v) else format(v, digits)

    if not values:
        return "", ""
    ordered = sorted(values)
    low, high = show(ordered[0]), show(ordered[-1])
    return show(float(np.median(ordered))), low if low == high else f"{low} to {high}"


def comparison_table(histories: list[RunHistory], within: int = 24) -> pd.DataFrame:
    """One row per sampler and space, the grid first; numbers as the README shows them."""
    grid = next(h for h in histories if h.sampler == "grid")
    target = min(v for v in grid.values if not math.isnan(v))
    groups: dict[tuple[str, str], list[RunHistory]] = {}
    for history in histories:
        groups.setdefault((history.sampler, history.space), []).append(history)
    rows = []
    for (sampler, space), runs in groups.items():
        reach = [h.trials_to_reach(target) for h in runs]
        best = [h.best_within(within) for h in runs]
        reach_median, reach_range = _median_and_range(reach, ".0f")
        best_median, best_range = _median_and_range([b for b in best if not math.isnan(b)], ".5f")
        rows.append(
            {
                "sampler": sampler,
                "space": space,
                "runs": len(runs),
                "reached grid best": f"{sum(math.isfinite(r) for r in reach)}/{len(runs)}",
                "trials to grid best (median)": reach_median,
                "trials to grid best (range)": reach_range,
                f"best in {within} trials (median)": best_median,
                f"best in {within} trials (range)": best_range,
                "CPU s per run (mean)": round(float(np.mean([h.cpu_seconds for h in runs]))),
                "CPU s in all": round(sum(h.cpu_seconds for h in runs)),
            }
        )
    return pd.DataFrame(rows)


def runs_table(histories: list[RunHistory], within: int = 24) -> pd.DataFrame:
    """One row per study: the raw numbers behind :func:`comparison_table`."""
    grid = next(h for h in histories if h.sampler == "grid")
    target = min(v for v in grid.values if not math.isnan(v))
    return pd.DataFrame(
        [
            {
                "study": h.study,
                "sampler": h.sampler,
                "space": h.space,
                "seed": h.seed,
                "trials": len(h.values),
                "complete": sum(not math.isnan(v) for v in h.values),
                "trials_to_grid_best": h.trials_to_reach(target),
                f"best_in_{within}": h.best_within(within),
                "cpu_seconds": round(h.cpu_seconds, 1),
            }
            for h in histories
        ]
    )


def plot_histories(histories: list[RunHistory], path: Path, within: int = 24) -> Path:
    """Best validation loss so far against trials: one panel per space, the grid in both."""
    from hpo_nowcast.evaluation.figures import pyplot

    plt = pyplot()

    grid = next(h for h in histories if h.sampler == "grid")
    target = float(np.min(grid.best_so_far()))
    spaces = [s for s in SPACES if any(h.space == s and h.sampler != "grid" for h in histories)]
    spaces = spaces or ["paper"]
    colors = {"tpe": "tab:blue", "gp": "tab:orange", "random": "tab:green"}
    figure, axes = plt.subplots(
        1, len(spaces), figsize=(6.5 * len(spaces), 4.5), sharey=True, squeeze=False
    )
    for axis, space in zip(axes[0], spaces, strict=True):
        runs = [h for h in histories if h.sampler != "grid" and h.space == space]
        seeds = {s: sum(h.sampler == s for h in runs) for s in {h.sampler for h in runs}}
        labelled = set()
        for history in runs:
            best = history.best_so_far()
            label = None if history.sampler in labelled else history.sampler
            labelled.add(history.sampler)
            axis.step(
                np.arange(1, len(best) + 1),
                best,
                where="post",
                color=colors.get(history.sampler, "tab:gray"),
                alpha=0.8,
                label=label and f"{label} ({seeds[label]} seed{'s' if seeds[label] != 1 else ''})",
            )
        grid_best = grid.best_so_far()
        axis.step(
            np.arange(1, len(grid_best) + 1),
            grid_best,
            where="post",
            color="black",
            linewidth=2,
            label="paper's grid (fixed order)",
        )
        axis.axhline(target, color="black", linestyle=":", linewidth=1)
        linear = next((h.linear for h in histories if h.linear is not None), None)
        if linear is not None:
            axis.axhline(linear, color="tab:red", linewidth=1.2, label="tuned linear map")
        axis.axvline(within, color="gray", linestyle="--", linewidth=0.8)
        axis.set_yscale("log")
        axis.set_xlabel("trial")
        axis.set_title(
            f"{space} space" + (" (grid: the paper's 24 points)" if space == "paper" else "")
        )
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    axes[0][0].set_ylabel("best validation loss so far (MSE, scaled)")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_comparison(histories: list[RunHistory], out: Path, within: int = 24) -> list[Path]:
    """``comparison.csv`` and ``.md``, ``runs.csv`` and ``history.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(histories, within=within)
    table.to_csv(out / "comparison.csv", index=False)
    (out / "comparison.md").write_text(markdown_table(table, "g", index=False) + "\n")
    runs_table(histories, within=within).to_csv(out / "runs.csv", index=False)
    figure = plot_histories(histories, out / "history.png", within=within)
    return [out / "comparison.csv", out / "comparison.md", out / "runs.csv", figure]
