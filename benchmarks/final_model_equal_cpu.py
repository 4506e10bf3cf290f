"""Issue 43, item 5: at the main job's CPU seconds, which study hands over the better model?

Each method runs a GRU study of the main job's space on the embedded data, then ``refit``
with 3 seeds at refit's budget (``paper-stride2``; a model the study already trained exactly
so is reused, not trained again), and hands over what ``refit`` chooses (the seed with the
lowest validation loss). Every training runs on one torch thread, so CPU seconds compare:

- ``default``: today's default study (``hybrid-rung-space``: 24 quick trials, median
  pruning, then the final rung of 3). Its CPU seconds, study plus refit, median over its
  seeds, are the budget ``B`` of the two below.
- ``quick-tpe``: the default before the final rung (``hybrid-space``: the same 24 quick
  trials without the rung), then refit; it runs at its own CPU seconds (reported: below B).
- ``random-full``: random search over the same space with every trial at refit's budget,
  unpruned, until its trials' CPU seconds and the refit's two further seeds of the best so
  far (estimated as twice that trial's) reach B; then refit (its seed is the trial's own).

The paper's grid at refit's budget does not fit B: ``report`` prints its estimated cost from
the fidelity runs (``benchmarks/results/fidelity/``), 24 points at their refit CPU seconds.

    python benchmarks/final_model_equal_cpu.py run --part P/N [--seeds 0 1 2] [--out DIR]
        [--config FILE]
    python benchmarks/final_model_equal_cpu.py report [--out DIR]

``run`` takes every N-th (method, seed) from the P-th, default's seeds first (two processes,
``--part 0/2`` and ``--part 1/2``, use both cores); ``random-full`` waits for every seed of
``default``. Everything resumes: the studies and refits from their storage under
``DIR/studies``, each finished run from ``DIR/results/<method>-seed<S>.json``. ``report`` writes
``DIR/methods.csv`` (per method: seeds, CPU seconds, the handed-over model's test NRMSE
against the tuned map and the refit's 3-seed mean of it, as median and range; the chosen
configuration's 3-seed validation loss) and ``DIR/rank-tests.csv`` (each method against
``default``: the two-sided Mann-Whitney U test on the seeds' ratios; with 3 seeds a side
its smallest possible p is 0.1, so it can tell little), and the figure ``DIR/methods.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from provenance import write_versions  # noqa: E402

METHODS = ("default", "quick-tpe", "random-full")
REFIT_SEEDS = 3
QUICK_TRIALS = 24  # the main job's
MAX_FULL_TRIALS = 60  # a cap far past what B allows at refit's budget
OUT = ROOT / "benchmarks" / "results" / "final-model-equal-cpu"
RUNS_FOLDER = "studies"  # the runs root of its studies, under --out


def plan_of(method: str, seed: int, out: Path, config_file: Path | None = None):
    """The study of one run: one torch thread, under ``out/runs``; the embedded data, or a run
    config's (a small one checks the script: ``tests/test_final_rung.py``)."""
    from hpo_nowcast.config import RunConfig, load_config
    from hpo_nowcast.paths import RunPaths
    from hpo_nowcast.study.definitions import REFIT_BUDGET
    from hpo_nowcast.study.plan import plan_study

    config = load_config(config_file) if config_file else RunConfig()
    config = config.replace("training", threads=1)
    paths = RunPaths.resolve(out.absolute() / RUNS_FOLDER)
    name = f"gru-{method}-seed{seed}"
    if method in ("default", "quick-tpe"):
        space = None if method == "default" else "hybrid-space"  # the default before the rung
        return plan_study(
            config, "gru", "tpe", "quick", seed=seed, space=space, paths=paths, name=name
        )
    plan = plan_study(
        config,
        "gru",
        "random",
        REFIT_BUDGET,
        seed=seed,
        space="hybrid-space",
        paths=paths,
        name=name,
    )
    return dataclasses.replace(plan, definition=dataclasses.replace(plan.definition, pruner="none"))


@dataclasses.dataclass(frozen=True)
class FullBudgetStop:
    """Stops a study of full-budget trials once its CPU seconds, and the refit's further seeds
    of its best trial so far (each estimated at that trial's CPU seconds), reach ``seconds``."""

    seconds: float
    further_seeds: int = REFIT_SEEDS - 1

    def __call__(self, study, trial) -> None:
        done = [t for t in study.get_trials(deepcopy=False) if t.state.is_finished()]
        finished = [t for t in done if t.values]
        if not finished:
            return
        best = min(finished, key=lambda t: t.values[0])
        if study_cpu(done) + self.further_seeds * cpu_of(best) >= self.seconds:
            study.stop()


def cpu_of(trial) -> float:
    from hpo_nowcast.study.attrs import CPU_SECONDS

    return float(trial.user_attrs.get(CPU_SECONDS, 0.0))


def study_cpu(trials) -> float:
    return float(sum(cpu_of(t) for t in trials if t.state.is_finished()))


def result_path(out: Path, method: str, seed: int) -> Path:
    return out / "results" / f"{method}-seed{seed}.json"


def budget_of_default(out: Path, seeds: list[int]) -> float | None:
    """B: the median over ``default``'s seeds of its CPU seconds, once every seed is done."""
    paths = [result_path(out, "default", s) for s in seeds]
    if not all(p.is_file() for p in paths):
        return None
    return float(np.median([json.loads(p.read_text())["cpu_seconds"] for p in paths]))


def run_one(method: str, seed: int, out: Path, seeds: list[int], config: Path | None) -> dict:
    """One (method, seed): its study, its refit, and what it hands over."""
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.paths import RunPaths
    from hpo_nowcast.study.artifacts import ArtifactStore
    from hpo_nowcast.study.refit import refit_study
    from hpo_nowcast.study.run import run_study

    plan = plan_of(method, seed, out, config)
    paths = RunPaths.resolve(out.absolute() / RUNS_FOLDER)
    data = prepare_data(plan.config.data)
    budget = None
    if method == "random-full":
        while (budget := budget_of_default(out, seeds)) is None:
            print(f"{plan.name}: waiting for every seed of default (its budget)", flush=True)
            time.sleep(60)
        callbacks, trials = [FullBudgetStop(budget)], MAX_FULL_TRIALS
    else:
        callbacks, trials = [], QUICK_TRIALS
    study = run_study(
        plan, data, n_trials=trials, timeout=None, progress=False, callbacks=callbacks
    )
    store = ArtifactStore.of(paths)
    result = refit_study(study, store, top=1, seeds=REFIT_SEEDS, progress=False)
    record = result.record
    chosen = record.choose()
    runs = record.of_trial(chosen.trial)
    trial = study.trials[chosen.trial]
    reused = [r for r in runs if r.seed == seed and trained_at_refit_budget(method, trial)]
    refit_cpu = sum(r.seconds for r in runs if r not in reused)  # one thread: wall = CPU
    linear = np.nanmean(list(record.baselines["linear"].values()))
    table = record.table(chosen.trial)
    row = {
        "method": method,
        "seed": seed,
        "budget B": budget,
        "trials": len([t for t in study.trials if t.state.is_finished()]),
        "study cpu_seconds": study_cpu(study.trials),
        "refit cpu_seconds": refit_cpu,
        "cpu_seconds": study_cpu(study.trials) + refit_cpu,
        "chosen trial": chosen.trial,
        "chosen params": {k: v for k, v in trial.params.items()},
        "chosen seed": chosen.seed,
        "chosen val_loss": chosen.val_loss,
        "3-seed val_loss mean": float(np.mean([r.val_loss for r in runs])),
        "test / map": chosen.test_nrmse_mean / linear,
        "3-seed test / map": float(table.loc["mean", "ratio to linear"]),
        "worst variable, 3-seed test / map": float(
            table.drop(index="mean")["ratio to linear"].max()
        ),
    }
    path = result_path(out, method, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=1) + "\n")
    return row


def trained_at_refit_budget(method: str, trial) -> bool:
    """Whether the trial trained at refit's budget with the study's seed, so that refit took
    it as that seed's model (a final-rung trial; every trial of ``random-full``)."""
    from hpo_nowcast.study.attrs import FINAL_RUNG

    return method == "random-full" or FINAL_RUNG in trial.user_attrs


def run(out: Path, part: int, parts: int, seeds: list[int], config: Path | None = None) -> None:
    order = [(m, s) for m in METHODS for s in seeds]
    for method, seed in order[part::parts]:
        if result_path(out, method, seed).is_file():
            print(f"{method} seed {seed}: done", flush=True)
            continue
        started = time.perf_counter()
        row = run_one(method, seed, out, seeds, config)
        print(f"{method} seed {seed}: {time.perf_counter() - started:.0f} s, {row}", flush=True)


def report(out: Path) -> None:
    from scipy.stats import mannwhitneyu

    rows = [json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))]
    if not rows:
        raise SystemExit(f"no finished run under {out / 'results'}")
    frame = pd.DataFrame(rows)
    summary = []
    for method, runs in frame.groupby("method", sort=False):
        line = {"method": method, "seeds": len(runs)}
        for column in ("cpu_seconds", "test / map", "3-seed test / map", "3-seed val_loss mean"):
            values = runs[column]
            line[f"{column}, median (range)"] = (
                f"{values.median():.4g} ({values.min():.4g} to {values.max():.4g})"
            )
        line["worst variable, max"] = runs["worst variable, 3-seed test / map"].max()
        summary.append(line)
    pd.DataFrame(summary).to_csv(out / "methods.csv", index=False)
    tests = []
    base = frame[frame["method"] == "default"]["test / map"]
    for method in frame["method"].unique():
        other = frame[frame["method"] == method]["test / map"]
        if method == "default" or len(other) < 2 or len(base) < 2:
            continue
        p = mannwhitneyu(other, base, alternative="two-sided").pvalue
        tests.append({"method": method, "against": "default", "seeds": len(other), "p": p})
    pd.DataFrame(tests).to_csv(out / "rank-tests.csv", index=False, float_format="%.3g")
    frame.to_csv(out / "runs.csv", index=False, float_format="%.6g")
    _figure(frame, out / "methods.png")
    write_versions(out / "methods.csv")
    print(pd.DataFrame(summary).to_string(index=False))
    print(_grid_estimate())


def _grid_estimate() -> str:
    """The paper's grid at refit's budget, from the fidelity runs' refit CPU seconds."""
    runs = ROOT / "benchmarks" / "results" / "fidelity"
    files = sorted(runs.glob("runs-*.csv"))
    if not files:
        return "the grid at refit's budget: no fidelity runs to estimate it from"
    fidelity = pd.concat([pd.read_csv(f) for f in files])
    refit = fidelity[fidelity["budget"] == "refit"]["cpu_seconds"]
    return (
        f"the paper's grid at refit's budget: 24 points at a median {refit.median():.0f} CPU s "
        f"each ({len(refit)} fidelity refits) is about {24 * refit.median():.0f} CPU s"
    )


def _figure(frame: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(frame["method"]))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, method in enumerate(methods):
        runs = frame[frame["method"] == method]
        ax.scatter(np.full(len(runs), i), runs["test / map"], color="C0", zorder=3)
        ax.hlines(runs["test / map"].median(), i - 0.2, i + 0.2, color="k")
    ax.set_xticks(range(len(methods)), methods)
    ax.set_ylabel("final model's test NRMSE / tuned map")
    ax.set_title("At the main job's CPU seconds: each seed, and the median")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("run", "report"))
    parser.add_argument("--part", default="0/1", help="P/N: this process's share of the runs")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--config", type=Path, help="a run config (default: the embedded data)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.basicConfig(level=logging.WARNING)
    if args.command == "report":
        report(args.out)
        return
    part, parts = (int(x) for x in args.part.split("/"))
    run(args.out, part, parts, args.seeds, args.config)


if __name__ == "__main__":
    main()
