"""A study's final model against the tuned baselines: study, refit, and a fresh sea.

Each case runs (or resumes) a GRU study at the quick budget (TPE, 24 trials, two workers),
refits its best configuration at the full budget (every training window, patience 20, at
most 1000 epochs) with ``--seeds`` seeds, and writes the refit model's test NRMSE next to
the tuned linear map and persistence. ``wide`` also scores the refit model, without
retraining, on a fresh sea (the surrogate at seed 1, runs it never saw). Every step resumes:
kill it and run it again.

    python benchmarks/final_models.py --case wide [--seeds 3]
    python benchmarks/final_models.py --case paper --seeds 1
    python benchmarks/final_models.py --case hakusan

Writes ``benchmarks/results/final-<case>.csv`` (per variable: refit mean and std over
seeds, linear, persistence, and the refit's ratio to the linear map) and, for ``wide``,
``final-wide-fresh-sea.csv``.
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings
from pathlib import Path

import optuna
import pandas as pd

from hpo_nowcast.cli import main as cli
from hpo_nowcast.config import RunConfig, load_config
from hpo_nowcast.paths import REPORT, recorded
from hpo_nowcast.refit import refit_study
from hpo_nowcast.scoring import score_model
from hpo_nowcast.study import plan_study, run_study
from hpo_nowcast.windows import prepare_data

ROOT = Path(__file__).resolve().parents[1]
CASES = {  # (config in configs/, packaged study definition)
    "wide": (None, "wide-space"),
    "paper": (None, "paper-space"),
    "hakusan": ("hakusan.yaml", "wide-space"),
}


def with_ratio(table: pd.DataFrame) -> pd.DataFrame:
    table = table.copy()
    table["ratio to linear"] = table.iloc[:, 0] / table["linear"]
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=tuple(CASES), required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--trials", type=int, default=24)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    parser.add_argument(
        "--evaluate",
        action="store_true",
        help="also hpo-nowcast evaluate the final model (200 MC realizations): its Table 2 "
        "and band scores go to final-<case>-table2.csv and final-<case>-scores.csv",
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config_file, space = CASES[args.case]
    config = load_config(ROOT / "configs" / config_file) if config_file else RunConfig()
    # the records' own name: a study of other data is another study
    name = f"gru-tpe-quick-wide-{args.case}" if config_file else None
    plan = plan_study(config, "gru", "tpe", "quick", space=space, name=name)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    study = run_study(plan, prepare_data(plan.config.data), args.trials, None, jobs=args.jobs)
    print(f"study {plan.name}: {time.perf_counter() - started:.0f} s this run", flush=True)
    started = time.perf_counter()
    result = refit_study(study, top=1, seeds=args.seeds)
    print(f"refit: {time.perf_counter() - started:.0f} s this run", flush=True)
    (trial, table), *_ = result.tables.items()
    table = with_ratio(table)
    table.to_csv(out / f"final-{args.case}.csv", float_format="%.4g", index_label="variable")
    print(f"study {plan.name}, trial {trial} ({study.trials[trial].params}), refit:")
    print(table.to_markdown(floatfmt=".4f"))
    print(f"linear: {result.record.linear}")
    if args.evaluate:
        started = time.perf_counter()
        assert cli(["evaluate", "--study", plan.name, "--no-progress"]) == 0
        report = recorded(study_again(plan), REPORT)
        chosen = result.record.choose()
        evaluated = report / f"trial-{chosen.trial}"
        write_evaluation(report, evaluated, out, args.case)
        print(f"evaluate: {time.perf_counter() - started:.0f} s; report {report}")
    if args.case == "wide":
        chosen = result.record.choose()
        fresh = score_model(chosen.checkpoint, RunConfig().replace("data", surrogate_seed=1).data)
        frame = fresh.table.rename(columns={"model": f"refit seed {chosen.seed}"})
        frame = with_ratio(frame)
        frame.to_csv(out / "final-wide-fresh-sea.csv", float_format="%.4g", index_label="variable")
        print(f"fresh sea (seed 1), {fresh.windows} windows:")
        print(frame.to_markdown(floatfmt=".4f"))


def write_evaluation(report: Path, evaluated: Path, out: Path, case: str) -> None:
    """The report's Table 2 and the trial's band scores, as the README shows them."""
    table = pd.read_csv(report / "table2.csv", header=[0, 1], index_col=0)
    table.columns = [f"{part} {label}" for part, label in table.columns]
    table.to_csv(out / f"final-{case}-table2.csv", float_format="%.4g", index_label="variable")
    scores = pd.read_csv(evaluated / "scores.csv", index_col=0)
    shown = ["nrmse", "coverage", "coverage_calibrated", "coverage_adaptive", "crps_adaptive"]
    scores[shown].to_csv(
        out / f"final-{case}-scores.csv", float_format="%.4g", index_label="variable"
    )


def study_again(plan) -> optuna.Study:
    """The study as stored now (evaluate recorded its report folder in it)."""
    return optuna.load_study(study_name=plan.name, storage=plan.storage_url)


if __name__ == "__main__":
    main()
