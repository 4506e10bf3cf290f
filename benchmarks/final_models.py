"""A study's final model against the tuned baselines: study, refit, and a fresh sea.

Each case runs (or resumes) a GRU study at the quick budget (TPE, 24 trials, two workers),
refits its best configuration at the full budget (every training window, patience 20, at
most 1000 epochs) with ``--seeds`` seeds, and writes the refit model's test NRMSE next to
the tuned linear map and persistence. ``wide`` also scores the refit model, without
retraining, on a fresh sea (the surrogate at seed 1, runs it never saw). Every step resumes:
kill it and run it again.

    python benchmarks/final_models.py --case main [--config configs/hakusan.yaml]
    python benchmarks/final_models.py --case wide [--seeds 3]
    python benchmarks/final_models.py --case paper --seeds 1
    python benchmarks/final_models.py --case hakusan

``main`` is the README's walk-through, command for command, through the CLI: the main job
(``hpo-nowcast study --cell gru``, the guarded hybrid of the ``hybrid-rung-space`` definition,
one process), ``refit --seeds 3 --jobs 2``, ``score`` on the fresh sea (``configs/fresh-sea.yaml``),
``evaluate`` and the band's coverage (``benchmarks/band_coverage.py``), each step timed. With
``--config configs/hakusan.yaml`` the same study and refit on the HAKUSAN record
(``final-main-hakusan*``; no fresh sea there).

Writes ``benchmarks/results/final-<case>.csv`` (per variable: refit mean and std over
seeds, linear, persistence, the refit's ratio to the linear map; for a hybrid, the guard's
gain and who is best), for ``wide`` ``final-wide-fresh-sea.csv``, and for ``main``
``final-main-fresh-sea.csv``, ``final-main-guard.csv`` (the chosen seed's guard and the
validation figures behind it), ``final-main-times.csv`` and the band coverage files.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import optuna
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.cli import main as cli
from hpo_nowcast.config import RunConfig, load_config
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.evaluation.scoring import score_model
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import REPORT, recorded
from hpo_nowcast.study.plan import plan_study
from hpo_nowcast.study.refit import refit_study
from hpo_nowcast.study.run import run_study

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


def walk_through(out: Path, config: str | None) -> None:
    """The README's main job and walk-through, through the CLI, each step timed."""
    from hpo_nowcast.models.checkpoint import load_checkpoint
    from hpo_nowcast.study.plan import default_study_name
    from hpo_nowcast.study.refit_record import RefitRecord

    data = ["--config", config] if config else []
    label = Path(config).stem if config else ""
    case = "main" + (f"-{label}" if label else "")
    name = default_study_name("gru", "tpe", data=label)
    times = {}

    def step(what: str, argv: list[str]) -> None:
        started = time.perf_counter()
        print(f"$ hpo-nowcast {' '.join(argv)}", flush=True)
        assert cli(argv) == 0, what
        times[what] = round(time.perf_counter() - started, 1)
        print(f"{what}: {times[what]:.0f} s", flush=True)

    step("study", ["study", "--cell", "gru", "--no-progress", *data])
    step("refit", ["refit", "--study", name, "--seeds", "3", "--jobs", "2"])
    study = study_again_named(name)
    root = RunPaths.resolve().root
    record = RefitRecord.load(root / study.user_attrs["refit"], root)
    chosen = record.choose()
    table = record.table(chosen.trial)
    table.to_csv(out / f"final-{case}.csv", float_format="%.4g", index_label="variable")
    print(table.to_markdown(floatfmt=".4f"))
    guard = pd.DataFrame(load_checkpoint(chosen.checkpoint).extra["guard"]).T
    guard.to_csv(out / f"final-{case}-guard.csv", float_format="%.4g", index_label="variable")
    print(f"the guard of trial {chosen.trial} seed {chosen.seed}, on validation:")
    print(guard.to_markdown(floatfmt=".4g"))
    if not config:
        fresh = out / f"final-{case}-fresh-sea.csv"
        step(
            "score fresh sea",
            [
                "score",
                "--study",
                name,
                "--config",
                str(ROOT / "configs" / "fresh-sea.yaml"),
                "--out",
                str(fresh),
            ],
        )
        frame = with_ratio(pd.read_csv(fresh, index_col=0))
        frame.to_csv(fresh, float_format="%.4g", index_label="variable")
        step("evaluate", ["evaluate", "--study", name, "--no-progress"])
        report = recorded(study_again_named(name), REPORT, RunPaths.resolve().root)
        write_evaluation(report, report / f"trial-{chosen.trial}", out, case)
        # the paper's Fig. 5 for the final model: a test window, its band and the truth
        shutil.copy(
            report / f"trial-{chosen.trial}" / "examples.png", out / f"final-{case}-fig5.png"
        )
        started = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                str(ROOT / "benchmarks" / "band_coverage.py"),
                "--study",
                name,
                "--out",
                str(out),
            ],
            check=True,
        )
        times["band coverage"] = round(time.perf_counter() - started, 1)
    pd.Series(times, name="seconds").to_csv(out / f"final-{case}-times.csv", index_label="step")
    print(pd.Series(times, name="seconds").to_markdown())


def study_again_named(name: str) -> optuna.Study:
    """A study of the default runs root, as stored now."""
    return optuna.load_study(study_name=name, storage=RunPaths.resolve().create_storage())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=("main", *CASES), required=True)
    parser.add_argument("--config", help="main: a run config (configs/hakusan.yaml)")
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
    if args.case == "main":
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        walk_through(out, args.config)
        return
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
    store = ArtifactStore.of(RunPaths.resolve())
    result = refit_study(study, store, top=1, seeds=args.seeds, budget="paper")  # as then
    print(f"refit: {time.perf_counter() - started:.0f} s this run", flush=True)
    (trial, table), *_ = result.tables.items()
    table = with_ratio(table)
    table.to_csv(out / f"final-{args.case}.csv", float_format="%.4g", index_label="variable")
    write_versions(out / f"final-{args.case}.csv")
    print(f"study {plan.name}, trial {trial} ({study.trials[trial].params}), refit:")
    print(table.to_markdown(floatfmt=".4f"))
    print(f"linear: {result.record.linear}")
    if args.evaluate:
        started = time.perf_counter()
        assert cli(["evaluate", "--study", plan.name, "--no-progress"]) == 0
        report = recorded(study_again(plan), REPORT, store.root)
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
