"""The model to export for each on-board time budget, from a two-objective study's front.

For each budget (ms of one 200-realization nowcast on one thread), the trial
``hpo-nowcast export --max-latency-ms B`` takes: the most accurate on the front whose model,
measured here, is within B. Each chosen trial is then refit at ``--refit-budget`` (``refit``,
resumable: seeds already trained are kept) and its refit model measured again. Written:

- ``latency-budgets.csv``: budget, trial, parameters, validation loss, refit test NRMSE mean,
  the refit model's measured median and p99 latency, the runtime;
- ``latency-proxy.csv``: every front trial's latency objective (the cost model) next to the
  median measured after training and again now, with the Spearman rank correlation and the
  worst relative error in ``latency-proxy-summary.csv`` (and the rank correlation over all
  the study's trials, against their medians measured after training).

Run it on a quiet machine: a measurement shares the cores with whatever else runs.

    python benchmarks/latency_budgets.py --study gru-tpe-quick-wide-latency
        [--budgets 2 5 10] [--refit-budget paper] [--seeds 1] [--repeats 200] [--runs DIR]
        [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import optuna
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder
from scipy.stats import spearmanr

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.onboard.latency import measure_latency
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.export import pick_for_latency
from hpo_nowcast.study.front import latency_ms, loss, measured, pareto_front
from hpo_nowcast.study.lookups import load_study, model_source
from hpo_nowcast.study.refit import refit_study


def proxy_rows(study, store, repeats: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Each front trial's latency objective against its measured medians (then and now)."""
    rows = []
    for trial in pareto_front(study):
        model = load_checkpoint(model_source(study, trial, store)[0]).model
        now = measure_latency(model, repeats=repeats)
        rows.append(
            {
                "trial": trial.number,
                "latency_objective_ms": latency_ms(trial),
                "measured_after_training_ms": measured(trial).get("latency_median_ms"),
                "measured_now_median_ms": now.median_ms,
                "measured_now_p99_ms": now.p99_ms,
                "runtime": now.runtime,
                **trial.params,
            }
        )
    table = pd.DataFrame(rows)
    error = (table.latency_objective_ms - table.measured_now_median_ms).abs()
    relative = error / table.measured_now_median_ms
    again = (table.measured_after_training_ms / table.measured_now_median_ms - 1).abs()
    summary = pd.DataFrame(
        [
            {
                "front_trials": len(table),
                "spearman_objective_vs_now": spearmanr(
                    table.latency_objective_ms, table.measured_now_median_ms
                ).statistic,
                "spearman_after_training_vs_now": spearmanr(
                    table.measured_after_training_ms, table.measured_now_median_ms
                ).statistic,
                "spearman_all_trials_after_training": _all_trials_spearman(study),
                "worst_relative_error": relative.max(),
                "worst_trial": int(table.trial[relative.idxmax()]),
                "median_relative_error": relative.median(),
                "remeasured_median_change_max": again.max(),
            }
        ]
    )
    return table, summary


def _all_trials_spearman(study) -> float:
    """Over every complete trial: the latency objective against the median measured right
    after its training (while another worker may have trained beside it)."""
    pairs = [
        (latency_ms(t), measured(t)["latency_median_ms"])
        for t in study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
        if measured(t)
    ]
    return spearmanr(*zip(*pairs, strict=True)).statistic


def budget_rows(study, store, budgets: list[float], refit_budget: str, seeds: int) -> pd.DataFrame:
    rows = []
    for budget in budgets:
        try:
            chosen = pick_for_latency(study, store, max_latency_ms=budget)
        except NowcastError as error:  # nothing on the front is that fast here
            rows.append({"budget_ms": budget, "trial": None, "note": str(error)})
            continue
        result = refit_study(study, store, seeds=seeds, budget=refit_budget, trials=[chosen])
        run = result.record.choose(chosen.number)
        timing = measure_latency(load_checkpoint(Path(run.checkpoint)).model)
        rows.append(
            {
                "budget_ms": budget,
                "trial": chosen.number,
                **chosen.params,
                "val_loss": loss(chosen),
                "refit_test_nrmse_mean": run.test_nrmse_mean,
                "refit_seeds": len(result.record.of_trial(chosen.number)),
                "median_ms": timing.median_ms,
                "p99_ms": timing.p99_ms,
                "runtime": timing.runtime,
            }
        )
    return pd.DataFrame(rows)


def rounded(table: pd.DataFrame) -> pd.DataFrame:
    """Four significant digits, as the tables are read (the CSVs keep no more)."""
    return table.apply(
        lambda column: column.map(lambda v: float(f"{v:.4g}") if isinstance(v, float) else v)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", required=True)
    parser.add_argument("--budgets", type=float, nargs="+", default=[2.0, 5.0, 10.0])
    parser.add_argument("--refit-budget", default="paper")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=200, help="runs per front trial (200)")
    parser.add_argument("--runs")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    paths = RunPaths.resolve(args.runs)
    study, _ = load_study(paths, args.study)
    store = ArtifactStore.of(paths)
    out = Path(args.out)
    proxy, summary = proxy_rows(study, store, args.repeats)
    rounded(proxy).to_csv(out / "latency-proxy.csv", index=False)
    rounded(summary).to_csv(out / "latency-proxy-summary.csv", index=False)
    print(summary.to_markdown(index=False, floatfmt=".3f"))
    budgets = budget_rows(
        study, store, budgets=args.budgets, refit_budget=args.refit_budget, seeds=args.seeds
    )
    rounded(budgets).to_csv(out / "latency-budgets.csv", index=False)
    write_versions(out / "latency-budgets.csv")
    print(budgets.to_markdown(index=False, floatfmt=".4g"))


if __name__ == "__main__":
    main()
