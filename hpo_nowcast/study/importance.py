"""Which hyperparameters matter: Optuna's fANOVA and PED-ANOVA importances of a study.

fANOVA fits a random forest to the trials' values and splits its variance among the
parameters (it needs scikit-learn: ``pip install 'hpo-nowcast[importance]'``); PED-ANOVA
compares the parameters' distribution in the best trials with that in all of them, without a
model. Both are normalized to sum to 1 over the searched parameters; a dimension with one
choice (the hybrid space's ``skip``) is no parameter of the search and is left out.
``evaluate`` puts the table and figure in the study's report and attaches both to the study,
so the dashboard shows them; ``benchmarks/compare_analysis.py`` does it for a comparison.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import optuna
import pandas as pd

#: The evaluators, by the column they fill (fANOVA's forest is seeded: a table is reproducible).
EVALUATORS = ("fanova", "ped_anova")
MIN_TRIALS = 4  # complete trials below which no importance is worth reading


def _evaluator(name: str) -> optuna.importance.BaseImportanceEvaluator | None:
    if name == "fanova":
        try:
            import sklearn  # noqa: F401  (fANOVA's random forest)
        except ImportError:
            return None
        return optuna.importance.FanovaImportanceEvaluator(seed=0)
    return optuna.importance.PedAnovaImportanceEvaluator()


def importance_table(trials: list[optuna.trial.FrozenTrial]) -> pd.DataFrame:
    """One row per searched parameter: its fANOVA and PED-ANOVA importance (NaN where an
    evaluator cannot say: too few trials, or no scikit-learn for fANOVA), and how many
    complete trials they came from. Empty when fewer than :data:`MIN_TRIALS` are complete."""
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    if len(complete) < MIN_TRIALS:
        return pd.DataFrame(columns=["parameter", *EVALUATORS, "trials"])
    objectives = len(complete[0].values)
    study = optuna.create_study(directions=["minimize"] * objectives)  # in memory
    study.add_trials(complete)
    target = None if objectives == 1 else (lambda t: t.values[0])  # two: the loss
    searched = sorted({n for t in complete for n, d in t.distributions.items() if not d.single()})
    if not searched:
        return pd.DataFrame(columns=["parameter", *EVALUATORS, "trials"])
    values: dict[str, dict[str, float]] = {}
    for name in EVALUATORS:
        evaluator = _evaluator(name)
        if evaluator is None:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experimental-API and small-sample warnings
            try:
                found = optuna.importance.get_param_importances(
                    study, evaluator=evaluator, params=searched, target=target
                )
            except (ValueError, RuntimeError):  # e.g. every trial has the same value
                continue
        for parameter, importance in found.items():
            values.setdefault(parameter, {})[name] = float(importance)
    rows = [
        {
            "parameter": parameter,
            **{name: found.get(name, math.nan) for name in EVALUATORS},
            "trials": len(complete),
        }
        for parameter, found in values.items()
    ]
    table = pd.DataFrame(rows, columns=["parameter", *EVALUATORS, "trials"])
    return table.sort_values(
        "fanova" if table["fanova"].notna().any() else "ped_anova", ascending=False
    )


def plot_importances(table: pd.DataFrame, path: Path, title: str) -> Path:
    """Horizontal bars: each parameter's two importances."""
    from hpo_nowcast.evaluation.figures import pyplot, save_figure

    plt = pyplot()
    figure, axis = plt.subplots(figsize=(6.0, 0.6 + 0.55 * max(len(table), 1)))
    rows = list(range(len(table)))[::-1]
    height = 0.38
    for offset, (name, color) in enumerate((("fanova", "tab:blue"), ("ped_anova", "tab:orange"))):
        axis.barh(
            [r + (0.5 - offset) * height for r in rows],
            table[name].fillna(0.0),
            height=height,
            color=color,
            label={"fanova": "fANOVA", "ped_anova": "PED-ANOVA"}[name],
        )
    axis.set_yticks(rows, list(table["parameter"]))
    axis.set_xlabel("importance (normalized: sums to 1 per evaluator)")
    axis.set_xlim(0, 1)
    trials = int(table["trials"].iloc[0]) if len(table) else 0
    axis.set_title(f"{title} ({trials} complete trials)", fontsize=9)
    axis.legend(fontsize=8, loc="lower right")
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(plt, figure, path)


def write_importances(
    trials: list[optuna.trial.FrozenTrial], folder: Path, title: str, stem: str = "importances"
) -> tuple[pd.DataFrame, list[Path]]:
    """``<stem>.csv`` and ``<stem>.png`` under ``folder``; no file when the table is empty."""
    table = importance_table(trials)
    if table.empty:
        return table, []
    folder.mkdir(parents=True, exist_ok=True)
    table.to_csv(folder / f"{stem}.csv", index=False)
    return table, [folder / f"{stem}.csv", plot_importances(table, folder / f"{stem}.png", title)]
