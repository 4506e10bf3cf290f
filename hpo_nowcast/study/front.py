"""Two-objective studies: the Pareto front of validation loss against nowcast latency.

A study with ``objectives: [val_loss, latency]`` (:mod:`hpo_nowcast.study.definitions`)
minimizes both; its result is not one best trial but the front of trials no other trial beats
on both. This module reads the front (ordered by loss, as ``--top K`` takes it), tabulates and
draws it, names the fastest trial within 5 % of the best loss, and picks the most accurate
trial whose latency fits a budget. One-objective studies go through the same functions: their
"front" is their best trial (a study with a final rung: the best of that rung, :func:`rank`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import optuna
import pandas as pd

from hpo_nowcast.study.attrs import (
    BASELINES,
    FINAL_RUNG,
    FRONT,
    LATENCY,
    LATENCY_GFLOP,
    VAL_NRMSE_MEAN,
)

COMPLETE = optuna.trial.TrialState.COMPLETE
CLEARLY_OVER = 2.0  # export measures no front trial predicted over this times the budget
NEAR_BEST = 0.05  # the summary names the fastest trial within this share of the best loss


def loss(trial: optuna.trial.FrozenTrial) -> float:
    """The trial's validation loss: its value, or the first of its values (NaN: none)."""
    return trial.values[0] if trial.values else math.nan


def rank(trial: optuna.trial.FrozenTrial) -> tuple[bool, float]:
    """How a one-objective study orders its complete trials, best first: the trials of its
    final rung (trained at the final model's budget, :mod:`hpo_nowcast.study.final_rung`)
    before its search trials, each by validation loss."""
    return FINAL_RUNG not in trial.user_attrs, loss(trial)


def latency_ms(trial: optuna.trial.FrozenTrial) -> float | None:
    """The latency objective of a two-objective trial (the cost model's), else None."""
    return trial.values[1] if trial.values and len(trial.values) > 1 else None


def measured(trial: optuna.trial.FrozenTrial) -> dict:
    """The latency measured after training: median, p99, runtime (empty: none)."""
    return dict(trial.user_attrs.get(LATENCY, {}))


def is_multi_objective(study: optuna.Study) -> bool:
    return len(study.directions) > 1


def pareto_front(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """The non-dominated complete trials, by loss; one objective: the best trial alone."""
    complete = study.get_trials(deepcopy=False, states=(COMPLETE,))
    if not complete:
        return []
    if not is_multi_objective(study):
        return [min(complete, key=rank)]
    return sorted(study.best_trials, key=lambda t: (loss(t), latency_ms(t)))


def fastest_near_best(
    study: optuna.Study, share: float = NEAR_BEST
) -> optuna.trial.FrozenTrial | None:
    """The front's fastest trial whose loss is within ``share`` of the best loss."""
    front = pareto_front(study)
    if not front or not is_multi_objective(study):
        return None
    best = loss(front[0])
    near = [t for t in front if loss(t) <= best * (1 + share)]
    return min(near, key=latency_ms)


@dataclass(frozen=True)
class ProxyCheck:
    """How well the latency objective (the cost model) ranks and sizes the measured medians."""

    trials: int
    spearman: float  # rank correlation, proxy against measured median
    worst_relative_error: float  # max |proxy - measured| / measured
    worst_trial: int

    def describe(self) -> str:
        return (
            f"latency objective against the measured median over {self.trials} trials: "
            f"Spearman {self.spearman:.3f}, worst relative error "
            f"{self.worst_relative_error:.0%} (trial {self.worst_trial})"
        )


def proxy_check(trials: list[optuna.trial.FrozenTrial]) -> ProxyCheck | None:
    """Check the latency objective of ``trials`` against what was measured after training."""
    from scipy.stats import spearmanr

    pairs = [(t.number, latency_ms(t), measured(t).get("latency_median_ms")) for t in trials]
    pairs = [p for p in pairs if p[1] is not None and p[2]]
    if len(pairs) < 3:
        return None
    errors = [(abs(proxy - truth) / truth, number) for number, proxy, truth in pairs]
    worst, number = max(errors)
    rho = spearmanr([p[1] for p in pairs], [p[2] for p in pairs]).statistic
    return ProxyCheck(len(pairs), float(rho), float(worst), number)


def front_table(study: optuna.Study) -> pd.DataFrame:
    """One row per trial on the front: loss, validation NRMSE mean, latency (the objective,
    and the median and p99 measured after training), parameters."""
    rows = []
    for t in pareto_front(study):
        timing = measured(t)
        rows.append(
            {
                "trial": t.number,
                "val_loss": loss(t),
                "val_nrmse_mean": t.user_attrs.get(VAL_NRMSE_MEAN),
                "latency_ms": latency_ms(t),
                "measured_median_ms": timing.get("latency_median_ms"),
                "measured_p99_ms": timing.get("latency_p99_ms"),
                "runtime": timing.get("latency_runtime"),
                "gflop": t.user_attrs.get(LATENCY_GFLOP),
                **t.params,
            }
        )
    return pd.DataFrame(rows)


def plot_front(study: optuna.Study, path: Path) -> Path:
    """Every complete trial's loss against its latency, the front joined and labelled."""
    from hpo_nowcast.evaluation.figures import pyplot

    plt = pyplot()

    complete = study.get_trials(deepcopy=False, states=(COMPLETE,))
    front = sorted(pareto_front(study), key=latency_ms)
    figure, axis = plt.subplots(figsize=(6.4, 4.2))
    axis.scatter(
        [latency_ms(t) for t in complete],
        [loss(t) for t in complete],
        s=14,
        color="0.6",
        label="trials",
    )
    axis.plot(
        [latency_ms(t) for t in front],
        [loss(t) for t in front],
        "o-",
        color="C3",
        label="Pareto front",
    )
    for t in front:
        axis.annotate(
            str(t.number),
            (latency_ms(t), loss(t)),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
    linear = study.user_attrs.get(BASELINES, {}).get("linear")
    if linear is not None:  # the tuned linear map, on the same objective
        axis.axhline(linear, color="C0", linestyle="--", linewidth=1, label="tuned linear map")
    axis.set_xscale("log")
    axis.set_yscale("log")
    axis.set_xlabel("latency of one 200-realization nowcast, one thread (ms)")
    axis.set_ylabel("validation loss (MSE, scaled)")
    axis.set_title(f"{study.study_name}: accuracy against latency")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def within_budget(
    front: list[optuna.trial.FrozenTrial],
    measure,
    max_latency_ms: float,
    clearly_over: float = CLEARLY_OVER,
) -> tuple[optuna.trial.FrozenTrial | None, list[tuple[int, float | None]]]:
    """The most accurate trial of ``front`` whose latency, as ``measure(trial)`` gives it in
    ms on this machine, is within ``max_latency_ms``; and each (trial, ms) tried on the way.

    The front is tried in order of loss. A trial whose latency objective is over
    ``clearly_over`` times the budget is passed without measuring (its ms: None), as each
    measurement exports the model once.
    """
    tried: list[tuple[int, float | None]] = []
    for trial in sorted(front, key=loss):
        predicted = latency_ms(trial)
        if predicted is not None and predicted > clearly_over * max_latency_ms:
            tried.append((trial.number, None))
            continue
        ms = measure(trial)
        tried.append((trial.number, ms))
        if ms <= max_latency_ms:
            return trial, tried
    return None, tried


@dataclass(frozen=True)
class FrontReport:
    """What :func:`write_front` wrote: the front's table and figure."""

    table: pd.DataFrame
    csv: Path
    figure: Path
    artifact: str  # the figure's Optuna artifact id on the study (the dashboard's)


def write_front(study: optuna.Study, paths, store) -> FrontReport:
    """Write the front's table and figure into the study's folder (``paths``: its
    :class:`~hpo_nowcast.paths.StudyPaths`) and attach the figure to the study in the
    artifact store ``store`` (:class:`~hpo_nowcast.study.artifacts.ArtifactStore`; the
    figure written again replaces the one attached)."""
    table = front_table(study)
    paths.front_table.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(paths.front_table, index=False)
    figure = plot_front(study, paths.front_figure)
    artifact = store.put(figure, attach_to=study)
    numbers = sorted(int(n) for n in table.trial) if len(table) else []
    if study.user_attrs.get(FRONT, {}).get("trials") != numbers:
        study.set_user_attr(FRONT, {"trials": numbers})
    return FrontReport(table, paths.front_table, figure, artifact)
