"""What a study shows: its trials table (a ladder's: one row per grid point) and its summary."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import optuna
import pandas as pd

from hpo_nowcast.paths import StudyPaths
from hpo_nowcast.study.attrs import (
    BASELINES,
    EPOCHS,
    FINAL_RUNG,
    LATENCY,
    LATENCY_MS,
    OVER_LIMIT,
    POINT,
    RUNG,
    SKIPPED,
    TRAIN_SECONDS,
    VAL_NRMSE_MEAN,
)
from hpo_nowcast.study.front import (
    NEAR_BEST,
    fastest_near_best,
    loss,
    pareto_front,
    proxy_check,
    write_front,
)
from hpo_nowcast.study.grid_once import FINISHED, fail_reason, is_done
from hpo_nowcast.tables import markdown_table


def trials_table(study: optuna.Study) -> pd.DataFrame:
    """One row per trial: parameters, state, validation loss, mean NRMSE, epochs, seconds.

    Skipped grid trials ran nothing and are left out; a FAIL trial that is done says why. A
    final rung's trial names the search trial whose configuration it trained again.
    A ladder's table has one row per grid point instead, at the last rung it reached.
    """
    rows = []
    shown = (*FINISHED, optuna.trial.TrialState.RUNNING)
    trials = [
        t for t in study.get_trials(deepcopy=False, states=shown) if SKIPPED not in t.user_attrs
    ]
    if any(RUNG in t.user_attrs for t in trials):
        return _grid_table(trials)
    two = len(study.directions) > 1
    final_rung = any(FINAL_RUNG in t.user_attrs for t in trials)
    for t in trials:
        row = {"trial": t.number, "state": t.state.name, **t.params, "val_loss": loss(t)}
        if final_rung:  # the search trial whose configuration it trains at the final budget
            row["final_rung_of"] = t.user_attrs.get(FINAL_RUNG)
        if two:  # the latency objective, and what it stands for, measured after training
            timing = t.user_attrs.get(LATENCY, {})
            row["latency_ms"] = t.user_attrs.get(LATENCY_MS)
            row["measured_median_ms"] = timing.get("latency_median_ms")
            row["measured_p99_ms"] = timing.get("latency_p99_ms")
        rows.append(
            {
                **row,
                "val_nrmse_mean": t.user_attrs.get(VAL_NRMSE_MEAN),
                "epochs": t.user_attrs.get(EPOCHS),
                "seconds": t.user_attrs.get(TRAIN_SECONDS),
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
        point, done = t.user_attrs[POINT], is_done(t)
        if done:
            seconds[point] = seconds.get(point, 0.0) + t.user_attrs.get(TRAIN_SECONDS, 0.0)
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
                "val_nrmse_mean": t.user_attrs.get(VAL_NRMSE_MEAN),
                "epochs": t.user_attrs.get(EPOCHS),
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

    def describe(self, paths: StudyPaths, store) -> list[str]:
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
            markdown_table(report.table, ".4g", index=False),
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
        dict(study.user_attrs.get(BASELINES, {})),
        front=front,
        fastest_near_best=fastest_near_best(study),
        study=study,
    )
