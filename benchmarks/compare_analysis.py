"""What a finished comparison (``hpo-nowcast compare``) says beyond its table, from its
committed runs (``<out>/studies/*.json``) alone: no storage is needed.

    python benchmarks/compare_analysis.py importance [--out DIR]
    python benchmarks/compare_analysis.py stopping [--noise benchmarks/results/objective-noise.csv]
    python benchmarks/compare_analysis.py accounting
    python benchmarks/compare_analysis.py fidelity [--threads 2] [--spaces S..] [--methods M..]

- ``importance``: fANOVA and PED-ANOVA importances per space, over every sampled trial of the
  space's runs (random, TPE and GP search the same distributions) and over the grid's
  (categorical points, apart), and per method: ``importance-<space>-sampled.csv`` and
  ``.png``, ``importance-<space>-grid.csv`` and ``.png``, ``importance-by-method.csv``.
- ``stopping``: each sampled run replayed through ``study --stop-below-noise``
  (:mod:`hpo_nowcast.study.stopping`) at four noise levels: the space's measured seed noise
  (the median over its configurations), its largest configuration's, and 1 % and 3 % of the
  best value; where it would have stopped, the trials it saves against the 24-trial default,
  and the loss it gives up: ``stopping.csv`` and ``stopping-summary.csv``.
- ``accounting``: how steady the currency is. At a seed every sampled method starts with
  the same random trials (the same parameters, the same training seed, the same values): the
  same work. Per run, those shared trials' CPU seconds against the seed's median run:
  ``cpu-accounting.csv`` and ``cpu-accounting-summary.csv``.
- ``fidelity``: each method's best configuration (over its seeds, at the budget) trained once
  at refit's full budget (``paper-stride2``, seed 0), its validation loss and test NRMSE, and
  the rank correlation of the quick objective with the full-budget loss over them:
  ``fidelity.csv`` (appended per configuration: kill it and run it again, it trains only
  what is not there; ``--spaces`` and ``--methods`` split the work over processes) and
  ``fidelity-summary.csv``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import warnings
from pathlib import Path

import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.experiments.compare import COMPARED, RunHistory, grid_budget, load_part
from hpo_nowcast.experiments.compare_report import budgeted
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.importance import importance_table, plot_importances
from hpo_nowcast.study.stopping import Noise

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
COMPARISON = RESULTS / "compare-gru-quick-equal-cpu"
DEFAULT_TRIALS = 24  # the main job's fixed trial count, that the stopping rule is set against


def histories(folder: Path) -> tuple[list[RunHistory], dict[str, float]]:
    """Every committed run, each in its order and cut at its space's budget."""
    parts = RunPaths.comparison_parts(folder)
    runs = [load_part(parts, path.stem, None) for path in sorted(parts.glob("*.json"))]
    budgets = {
        space: grid_budget([h for h in runs if h.space == space and h.method == "grid"])
        for space in {h.space for h in runs}
        if any(h.space == space and h.method == "grid" for h in runs)
    }
    return budgeted(runs, budgets), budgets


def importance(folder: Path, out: Path) -> None:
    runs, _ = histories(folder)
    by_method = []
    for space in sorted({h.space for h in runs}):
        here = [h for h in runs if h.space == space]
        for label, methods in (("sampled", COMPARED), ("grid", ("grid",))):
            trials = [t for h in here if h.method in methods for t in h.frozen_trials()]
            table = importance_table(trials)
            if table.empty:
                print(f"{space} space, {label} trials: too few to say")
                continue
            table.to_csv(out / f"importance-{space}-{label}.csv", index=False, float_format="%.4g")
            title = f"{space} space, {'every sampled run' if label == 'sampled' else 'the grid'}"
            plot_importances(table, out / f"importance-{space}-{label}.png", title=title)
            print(f"{space} space, {label} trials:\n{table.to_string(index=False)}")
        for method in ("grid", *COMPARED):
            trials = [t for h in here if h.method == method for t in h.frozen_trials()]
            found = importance_table(trials)
            if len(found):
                by_method.append(found.assign(space=space, method=method))
    if by_method:
        pd.concat(by_method).to_csv(
            out / "importance-by-method.csv", index=False, float_format="%.4g"
        )


def noise_levels(noise_file: Path) -> dict[str, dict[str, Noise]]:
    """Per space, the noise levels the stopping rule is replayed at: the measured seed noise
    (the median over the configurations; the rule's default), the largest configuration's,
    and 1 % and 3 % of the best value."""
    from hpo_nowcast.study.stopping import Noise

    table = pd.read_csv(noise_file)
    return {
        space: {
            "median seed std": Noise(float(group["std"].median())),
            "largest seed std": Noise(float(group["std"].max())),
            "1 % of the best": Noise(0.01, relative=True),
            "3 % of the best": Noise(0.03, relative=True),
        }
        for space, group in table.groupby("space")
    }


def stopping(folder: Path, out: Path, noise_file: Path) -> None:
    from hpo_nowcast.study.stopping import StopBelowNoise, replay

    runs, _ = histories(folder)
    levels = noise_levels(noise_file)
    rows = []
    for h in runs:
        if h.method not in COMPARED or h.space not in levels:
            continue
        trials = h.frozen_trials()
        for level, noise in levels[h.space].items():
            stop = replay(StopBelowNoise(noise), trials)
            at_stop = h.best_so_far()[(stop or len(trials)) - 1]
            fixed = h.best_so_far()[min(DEFAULT_TRIALS, len(trials)) - 1]
            rows.append(
                {
                    "space": h.space,
                    "method": h.method,
                    "seed": h.seed,
                    "noise_level": level,
                    "noise": noise.value,
                    "trials_in_run": len(trials),
                    "stopped_after": stop,
                    "best_at_stop": at_stop,
                    "best_at_24": fixed,
                    "best_at_budget": h.best(),
                    "trials_saved_vs_24": None if stop is None else max(0, DEFAULT_TRIALS - stop),
                    "loss_given_up_vs_24": None if stop is None else at_stop - fixed,
                    "loss_given_up_vs_24_relative": None
                    if stop is None
                    else (at_stop - fixed) / fixed,
                }
            )
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    table.to_csv(out / "stopping.csv", index=False)
    summary = (
        table.groupby(["space", "noise_level", "method"], sort=False)
        .agg(
            runs=("seed", "size"),
            stopped=("stopped_after", lambda s: int(s.notna().sum())),
            stopped_after_median=("stopped_after", "median"),
            trials_saved_median=("trials_saved_vs_24", "median"),
            loss_given_up_relative_median=("loss_given_up_vs_24_relative", "median"),
            loss_given_up_relative_max=("loss_given_up_vs_24_relative", "max"),
        )
        .reset_index()
    )
    summary.to_csv(out / "stopping-summary.csv", index=False)
    print(summary.to_string(index=False))


def accounting(folder: Path, out: Path) -> None:
    runs, _ = histories(folder)
    by_seed: dict[tuple[str, int], list[RunHistory]] = {}
    for h in runs:
        if h.method in COMPARED:
            by_seed.setdefault((h.space, h.seed), []).append(h)
    rows = []
    for (space, seed), here in sorted(by_seed.items()):
        shared = 0  # the leading trials every run of this seed shares: the same parameters
        while all(len(h.values) > shared for h in here) and all(
            h.params[shared] == here[0].params[shared] for h in here
        ):
            shared += 1
        # the same work gives the same value to the last bit on one CPU, not across CPUs
        values = [[h.values[i] for h in here] for i in range(shared)]
        spread = max((max(v) - min(v)) / min(v) for v in values) if shared else None
        seconds = {h.method: sum(h.cpu_seconds[:shared]) for h in here}
        median = float(pd.Series(seconds).median())
        rows += [
            {
                "space": space,
                "seed": seed,
                "method": method,
                "shared_trials": shared,
                "cpu_seconds_of_shared_trials": round(value, 1),
                "relative_to_seed_median": round(value / median, 3) if median else None,
                "value_spread_relative": spread,
            }
            for method, value in seconds.items()
        ]
    table = pd.DataFrame(rows)
    table.to_csv(out / "cpu-accounting.csv", index=False)
    summary = (
        table.groupby("space")
        .agg(
            runs=("seed", "size"),
            cpu_relative_min=("relative_to_seed_median", "min"),
            cpu_relative_median=("relative_to_seed_median", "median"),
            cpu_relative_max=("relative_to_seed_median", "max"),
            value_spread_relative_max=("value_spread_relative", "max"),
        )
        .reset_index()
    )
    summary.to_csv(out / "cpu-accounting-summary.csv", index=False)
    print(table.to_string(index=False), summary.to_string(index=False), sep="\n\n")


def fidelity(
    folder: Path,
    out: Path,
    threads: int,
    budget_name: str | None = None,
    spaces: tuple = (),
    methods: tuple = (),
) -> None:
    import torch

    from hpo_nowcast.config import RunConfig
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.experiments.compare import ComparisonPlan
    from hpo_nowcast.models.train_run import nrmse_table
    from hpo_nowcast.models.training import train
    from hpo_nowcast.study.definitions import BUDGETS, REFIT_BUDGET, apply_params

    torch.set_num_threads(threads)
    runs, _ = histories(folder)
    file = out / "fidelity.csv"
    done = pd.read_csv(file) if file.exists() else pd.DataFrame()
    seen = set() if done.empty else set(zip(done["space"], done["method"], strict=True))
    plan, budget = ComparisonPlan(), BUDGETS[budget_name or REFIT_BUDGET]
    scored: dict[str, object] = {}
    for space in sorted({h.space for h in runs if not spaces or h.space in spaces}):
        for method in ("grid", *COMPARED):
            here = [h for h in runs if h.space == space and h.method == method]
            if not here or (space, method) in seen or (methods and method not in methods):
                continue
            best = min(here, key=lambda h: h.best())
            params = best.best_params()
            key = json.dumps(params, sort_keys=True)
            done = pd.read_csv(file) if file.exists() else pd.DataFrame()
            same = pd.DataFrame() if done.empty else done[done["params"] == key]
            same = same[same["space"] == space] if len(same) else same
            if len(same):  # the same configuration, seed and budget train the same model
                row = same.iloc[0].to_dict() | {
                    "method": method,
                    "from_seed": best.seed,
                    "quick_objective": best.best(),
                    "seconds": 0.0,
                }
                done = pd.concat([done, pd.DataFrame([row])], ignore_index=True)
                done.to_csv(file, index=False)
                print(f"{space} {method}: {same.iloc[0]['method']}'s configuration, taken from it")
                continue
            study = plan.study(RunConfig(), method, space, seed=0)
            config = budget.apply(apply_params(study.config, params))
            config = config.replace("training", seed=0, threads=threads)
            started = time.perf_counter()
            result = train(config, prepare_data(config.data), progress=False)
            if space not in scored:  # every window, as refit scores
                scored[space] = prepare_data(
                    config.replace("data", train_stride=1, validation_stride=1).data
                )
            table = nrmse_table(result.model, scored[space], parts=("test",))
            row = {
                "space": space,
                "method": method,
                "params": key,
                "from_seed": best.seed,
                "quick_objective": best.best(),
                "full_val_loss": result.best_val_loss,
                "epochs": result.epochs,
                "seconds": round(time.perf_counter() - started, 1),
                "test_nrmse_mean": float(table.iloc[-1, 0]),
                "test_nrmse_linear_mean": float(table[("test", "linear")].iloc[-1]),
            }
            # read again before appending: two processes may fill two spaces side by side
            done = pd.read_csv(file) if file.exists() else pd.DataFrame()
            done = pd.concat([done, pd.DataFrame([row])], ignore_index=True)
            done.to_csv(file, index=False)
            print(row, flush=True)
    fidelity_summary(done, out)


def configuration(params: dict) -> str:
    text = f"{params['num_layers']}x{params['hidden_units']} d{params['dropout']:.2g}"
    return text + (f" lr{params['learning_rate']:.2g}" if "learning_rate" in params else "")


def fidelity_summary(done: pd.DataFrame, out: Path) -> None:
    """The rank correlation over the distinct configurations (methods that ended on the same
    one count once), and the table for docs/studies.md."""
    from scipy.stats import spearmanr

    distinct = done.drop_duplicates(["space", "params"])
    rows = []
    for space, group in [*distinct.groupby("space"), ("both", distinct)]:
        rho = spearmanr(group["quick_objective"], group["full_val_loss"])
        rows.append(
            {
                "space": space,
                "configurations": len(group),
                "spearman_quick_vs_full_val": float(rho.statistic),
                "p": float(rho.pvalue),
            }
        )
    pd.DataFrame(rows).to_csv(out / "fidelity-summary.csv", index=False)
    print(pd.DataFrame(rows).to_string(index=False))
    table = pd.DataFrame(
        {
            "space": done["space"],
            "method": done["method"],
            "best configuration (over its seeds)": [
                configuration(json.loads(p)) for p in done["params"]
            ],
            "quick objective": done["quick_objective"].map("{:.5f}".format),
            "full-budget val loss": done["full_val_loss"].map("{:.5f}".format),
            "epochs": done["epochs"],
            "test NRMSE (mean)": done["test_nrmse_mean"].map("{:.4f}".format),
            "/ tuned map's": (done["test_nrmse_mean"] / done["test_nrmse_linear_mean"]).map(
                "{:.3f}".format
            ),
        }
    )
    table.to_csv(out / "fidelity-table.csv", index=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("importance", "stopping", "accounting", "fidelity"))
    parser.add_argument("--comparison", type=Path, default=COMPARISON)
    parser.add_argument("--out", type=Path, default=None, help="default: the comparison's folder")
    parser.add_argument("--noise", type=Path, default=RESULTS / "objective-noise.csv")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--budget", default=None, help="fidelity's (default: refit's)")
    parser.add_argument(
        "--spaces", nargs="+", default=(), help="fidelity's spaces (default: every space)"
    )
    parser.add_argument(
        "--methods", nargs="+", default=(), help="fidelity's methods (default: every method)"
    )
    args = parser.parse_args()
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    out = args.out or args.comparison
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "importance":
        importance(args.comparison, out)
    elif args.what == "stopping":
        stopping(args.comparison, out, args.noise)
    elif args.what == "accounting":
        accounting(args.comparison, out)
    else:
        fidelity(
            args.comparison,
            out,
            args.threads,
            budget_name=args.budget,
            spaces=tuple(args.spaces),
            methods=tuple(args.methods),
        )
    main_file = {"importance": "importance-by-method", "accounting": "cpu-accounting"}
    write_versions(out / f"{main_file.get(args.what, args.what)}.csv")


if __name__ == "__main__":
    main()
