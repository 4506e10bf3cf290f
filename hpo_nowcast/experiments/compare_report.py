"""The comparison's table and figure, from its runs' histories (:mod:`.compare`).

Per space and method, over the seeds: the final best at the space's CPU budget (median and
range), the CPU seconds to reach the grid's seed-median best (median, range, and in how many
seeds), and a rank test of each sampler's final bests against random search's. The figure draws
the best-so-far validation loss against cumulative CPU seconds, the median and interquartile
band of each method, with the tuned linear map as a line.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.experiments.compare import METHODS, NOT_REACHED, RunHistory
from hpo_nowcast.tables import markdown_table

COLORS = {
    "grid": "black",
    "random": "tab:green",
    "tpe": "tab:blue",
    "tpe-startup4": "tab:purple",
    "gp": "tab:orange",
}


def budgeted(histories: list[RunHistory], budgets: dict[str, float]) -> list[RunHistory]:
    """Each run in its order, cut at its space's budget (the rule every run ran under)."""
    return [h.in_order().within(budgets.get(h.space)) for h in histories]


def grid_target(runs: list[RunHistory], space: str) -> float:
    """The grid's seed-median best in ``space``: the value the other methods race to."""
    bests = [h.best() for h in runs if h.space == space and h.method == "grid"]
    return float(np.median(bests)) if bests else math.nan


def _median_and_range(values: list[float], digits: str) -> tuple[str, str]:
    def show(v: float) -> str:
        return NOT_REACHED if math.isinf(v) else format(v, digits)

    values = [v for v in values if not math.isnan(v)]
    if not values:
        return "", ""
    ordered = sorted(values)
    low, high = show(ordered[0]), show(ordered[-1])
    return show(float(np.median(ordered))), low if low == high else f"{low} to {high}"


def rank_test(values: list[float], against: list[float]) -> float:
    """Two-sided Mann-Whitney U p-value of two sets of final bests (NaN if either is short)."""
    from scipy.stats import mannwhitneyu

    a = [v for v in values if math.isfinite(v)]
    b = [v for v in against if math.isfinite(v)]
    if len(a) < 2 or len(b) < 2:
        return math.nan
    return float(mannwhitneyu(a, b, alternative="two-sided").pvalue)


def comparison_table(
    histories: list[RunHistory], budgets: dict[str, float], noise: dict[str, float] | None = None
) -> pd.DataFrame:
    """One row per space and method, the grid first in each space."""
    runs = budgeted(histories, budgets)
    rows = []
    for space in dict.fromkeys(h.space for h in runs):
        target = grid_target(runs, space)
        groups: dict[str, list[RunHistory]] = {}
        for history in runs:
            if history.space == space:
                groups.setdefault(history.method, []).append(history)
        random_bests = [h.best() for h in groups.get("random", [])]
        for method, group in groups.items():
            bests = [h.best() for h in group]
            reach = [h.cpu_to_reach(target) for h in group]
            best_median, best_range = _median_and_range(bests, ".5f")
            reach_median, reach_range = _median_and_range(reach, ".0f")
            trials_median, trials_range = _median_and_range([len(h.values) for h in group], ".0f")
            p = math.nan if method in ("random", "grid") else rank_test(bests, random_bests)
            rows.append(
                {
                    "space": space,
                    "method": method,
                    "seeds": len(group),
                    "CPU s budget": round(budgets.get(space, math.nan)),
                    "trials (median)": trials_median,
                    "trials (range)": trials_range,
                    "best (median)": best_median,
                    "best (range)": best_range,
                    "reached grid median best": f"{sum(map(math.isfinite, reach))}/{len(group)}",
                    "CPU s to grid median best (median)": reach_median,
                    "CPU s to grid median best (range)": reach_range,
                    "rank test vs random (p)": "" if math.isnan(p) else f"{p:.3f}",
                    "seed noise (std)": ""
                    if not noise or space not in noise
                    else f"{noise[space]:.3g}",
                    "CPU s in all": round(sum(sum(h.cpu_seconds) for h in group)),
                }
            )
    return pd.DataFrame(rows)


def runs_table(histories: list[RunHistory], budgets: dict[str, float]) -> pd.DataFrame:
    """One row per run: the raw numbers behind :func:`comparison_table`."""
    runs = budgeted(histories, budgets)
    rows = []
    for h in runs:
        target = grid_target(runs, h.space)
        rows.append(
            {
                "study": h.study,
                "method": h.method,
                "space": h.space,
                "seed": h.seed,
                "trials": len(h.values),
                "complete": sum(not math.isnan(v) for v in h.values),
                "best": h.best(),
                "best_params": h.best_params(),
                "cpu_seconds": round(float(sum(h.cpu_seconds)), 1),
                "cpu_to_grid_median_best": h.cpu_to_reach(target),
                "trials_to_grid_median_best": h.trials_to_reach(target),
            }
        )
    return pd.DataFrame(rows)


def headline(histories: list[RunHistory], budgets: dict[str, float], space: str) -> str:
    """One line: the CPU seconds the best Bayesian sampler needs to reach the grid's
    seed-median best, against random search and the grid, and in how many seeds."""
    runs = [h for h in budgeted(histories, budgets) if h.space == space]
    target = grid_target(runs, space)
    if math.isnan(target):
        return f"{space} space: no grid run yet"

    def reach(method: str) -> tuple[float, int, int]:
        times = [h.cpu_to_reach(target) for h in runs if h.method == method]
        return (
            (float(np.median(times)) if times else math.inf),
            sum(math.isfinite(t) for t in times),
            len(times),
        )

    def show(method: str) -> str:
        median, reached, seeds = reach(method)
        shown = NOT_REACHED if math.isinf(median) else f"{median:.0f} CPU s"
        return f"{method} {shown} (median; reached in {reached} of {seeds} seeds)"

    methods = dict.fromkeys(h.method for h in runs)
    bayesian = [m for m in methods if m in METHODS and METHODS[m].bayesian]
    if not bayesian:
        return f"{space} space: no Bayesian run yet"
    best = min(bayesian, key=lambda m: (reach(m)[0], -reach(m)[1]))
    third = budgets[space] / 3
    within = sum(h.cpu_to_reach(target) <= third for h in runs if h.method == best)
    return (
        f"{space} space, to the grid's seed-median best {target:.5f} at a budget of "
        f"{budgets[space]:.0f} CPU s: {show(best)}; {show('random')}; {show('grid')}. "
        f"Within a third of the grid's CPU s ({third:.0f}): {best} in {within} of "
        f"{sum(h.method == best for h in runs)} seeds"
    )


def plot_comparison(histories: list[RunHistory], budgets: dict[str, float], path: Path) -> Path:
    """Best validation loss so far against cumulative CPU seconds: one panel per space, the
    median of each method's seeds and their interquartile band."""
    from hpo_nowcast.evaluation.figures import pyplot, save_figure

    plt = pyplot()
    runs = budgeted(histories, budgets)
    spaces = list(dict.fromkeys(h.space for h in runs))
    figure, axes = plt.subplots(1, len(spaces), figsize=(6.5 * len(spaces), 4.6), squeeze=False)
    for axis, space in zip(axes[0], spaces, strict=True):
        here = [h for h in runs if h.space == space]
        end = max(float(h.spent()[-1]) for h in here if len(h.values))
        seconds = np.linspace(0.0, max(end, budgets.get(space, end)), 400)
        for method in dict.fromkeys(h.method for h in here):
            curves = np.array([_best_at(h, seconds) for h in here if h.method == method])
            with np.errstate(all="ignore"):  # a seed with no trial yet counts as worst (inf)
                quartiles = np.percentile(curves, [25, 50, 75], axis=0)
            quartiles[~np.isfinite(quartiles)] = np.nan  # drawn once half the seeds have one
            color = COLORS.get(method, "tab:gray")
            axis.plot(seconds, quartiles[1], color=color, label=f"{method} ({len(curves)} seeds)")
            axis.fill_between(seconds, quartiles[0], quartiles[2], color=color, alpha=0.15)
        linear = next((h.linear for h in here if h.linear is not None), None)
        if linear is not None:
            axis.axhline(linear, color="tab:red", linewidth=1.2, label="tuned linear map")
        target = grid_target(runs, space)
        axis.axhline(
            target, color="black", linestyle=":", linewidth=1, label="grid's seed-median best"
        )
        if space in budgets:
            axis.axvline(budgets[space], color="gray", linestyle="--", linewidth=0.8)
        axis.set_yscale("log")
        axis.set_xlabel("cumulative CPU time of the run (s, one thread)")
        axis.set_title(f"{space} space")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    axes[0][0].set_ylabel("best validation loss so far (MSE, scaled)")
    return save_figure(plt, figure, path)


def _best_at(history: RunHistory, seconds: np.ndarray) -> np.ndarray:
    """The run's best so far at each of ``seconds``: inf before its first trial finished,
    its final best after it ended."""
    spent, best = history.spent(), history.best_so_far()
    if not len(best):
        return np.full(len(seconds), np.inf)
    index = np.searchsorted(spent, seconds, side="right") - 1
    return np.where(index >= 0, best[np.clip(index, 0, None)], np.inf)


def write_comparison(
    histories: list[RunHistory],
    budgets: dict[str, float],
    out: Path,
    noise: dict[str, float] | None = None,
) -> list[Path]:
    """``comparison.csv`` and ``.md``, ``runs.csv`` and ``history.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(histories, budgets, noise)
    table.to_csv(out / "comparison.csv", index=False)
    lines = [headline(histories, budgets, s) for s in dict.fromkeys(h.space for h in histories)]
    text = markdown_table(table, "g", index=False) + "\n\n" + "\n\n".join(lines) + "\n"
    (out / "comparison.md").write_text(text)
    runs_table(histories, budgets).to_csv(out / "runs.csv", index=False)
    figure = plot_comparison(histories, budgets, out / "history.png")
    return [out / "comparison.csv", out / "comparison.md", out / "runs.csv", figure]


def read_noise(path: Path) -> dict[str, float]:
    """Each space's seed noise of the objective: the median, over the configurations that
    ``benchmarks/objective_noise.py`` trained in it, of the seed-to-seed standard deviation."""
    table = pd.read_csv(path)
    return {space: float(group["std"].median()) for space, group in table.groupby("space")}
