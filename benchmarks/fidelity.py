"""Issue 43, item 1: does the quick budget rank configurations as the final model's budget does?

Twenty configurations of the main job's space (``hpo_nowcast/studies/hybrid-space.yaml``):
sixteen from a scrambled Sobol design over layers, hidden units (log), dropout and learning
rate (log), and the four that earlier runs picked (the comparison's grid point 2 x 100 at the
default learning rate, TPE-startup4's 2 x 43, random/TPE/GP's 1 x 87, and the main job's
1 x 136). Each is trained as a study trial would be (the guarded hybrid, one torch thread) at
three budgets:

- ``quick``: the study's (12 epochs, patience 5, every 8th training and 4th validation window);
- ``mid``: 60 epochs, patience 10, every 4th training and 2nd validation window;
- ``refit``: refit's ``paper-stride2`` (at most 1000 epochs, patience 20, every 2nd window),
  with seeds 0, 1 and 2.

Each run's best validation loss (the study's objective at that budget) is what is ranked; no
test window is scored. Runs are appended to ``runs-<part>.csv`` as they finish, so a killed
run resumes where it stopped, and two processes fill two parts side by side:

    python benchmarks/fidelity.py run --part 0/2 [--out benchmarks/results/fidelity]
    python benchmarks/fidelity.py run --part 1/2
    python benchmarks/fidelity.py report   # correlations, table and figure from what is done

``report`` writes ``correlations.csv`` (per pair of budgets: Spearman and Kendall over the
configurations done at both, with 95 % bootstrap intervals over configurations, 2000
resamples), ``configurations.csv`` (per configuration: its parameters, each budget's loss and
rank, the refit seeds' mean and range), ``disagreement.csv`` (per pair of budgets, Spearman of each
hyperparameter with the rank change: which one the budgets disagree on) and
``quick-vs-refit.png`` (rank at the quick budget against rank at the refit budget, the seed
range as bars).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "fidelity"
SOBOL_SEED, SOBOL_POINTS = 43, 16
#: The configurations earlier runs picked (benchmarks/results/compare-gru-quick-equal-cpu,
#: final-main.csv); the grid point has no learning rate of its own: the default 1e-3.
PICKS = {
    "grid 2x100": {"num_layers": 2, "hidden_units": 100, "dropout": 0.1, "learning_rate": 1e-3},
    "tpe-startup4 2x43": {
        "num_layers": 2,
        "hidden_units": 43,
        "dropout": 0.14588028239263703,
        "learning_rate": 0.008598738060782379,
    },
    "random/tpe/gp 1x87": {
        "num_layers": 1,
        "hidden_units": 87,
        "dropout": 0.15734131496361858,
        "learning_rate": 0.007750644796341917,
    },
    "main job 1x136": {
        "num_layers": 1,
        "hidden_units": 136,
        "dropout": 0.41126270037994017,
        "learning_rate": 0.005495716186411619,
    },
}
BUDGET_SEEDS = (("quick", 0), ("mid", 0), ("refit", 0), ("refit", 1), ("refit", 2))
HYPERPARAMETERS = ("num_layers", "hidden_units", "dropout", "learning_rate")


def configurations() -> dict[str, dict]:
    """The twenty configurations by name: the Sobol points, then the picks."""
    from scipy.stats import qmc

    points = qmc.Sobol(d=4, scramble=True, seed=SOBOL_SEED).random_base2(m=4)
    found = {}
    for i, (layers, hidden, dropout, rate) in enumerate(points[:SOBOL_POINTS]):
        found[f"sobol {i:02d}"] = {
            "num_layers": 1 + int(layers >= 0.5),
            "hidden_units": int(round(20 * 10**hidden)),  # 20 to 200, log
            "dropout": 0.1 + 0.4 * float(dropout),
            "learning_rate": float(1e-4 * 100**rate),  # 1e-4 to 1e-2, log
        }
    return found | PICKS


def budget(name: str):
    from hpo_nowcast.study.definitions import BUDGETS, REFIT_BUDGET, Budget

    if name == "mid":
        return Budget("mid", max_epochs=60, patience=10, train_stride=4, validation_stride=2)
    return BUDGETS[{"quick": "quick", "refit": REFIT_BUDGET}[name]]


def run(out: Path, part: int, parts: int) -> None:
    """Train this part's share of the (configuration, budget, seed) runs not yet done."""
    import torch

    from hpo_nowcast.config import RunConfig
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.models.training import train
    from hpo_nowcast.study.definitions import apply_params

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    file = out / f"runs-{part}.csv"
    done = set(map(tuple, done_runs(out)[["configuration", "budget", "seed"]].values.tolist()))
    every = [(name, b, seed) for b, seed in BUDGET_SEEDS for name in configurations()]
    todo = [run for run in every[part::parts] if run not in done]  # parts split all, stably
    prepared: dict[str, object] = {}
    for number, (name, budget_name, seed) in enumerate(todo):
        params = configurations()[name] | {"skip": "linear"}
        base = RunConfig().replace("model", cell="gru")
        config = budget(budget_name).apply(apply_params(base, params))
        config = config.replace("training", seed=seed, threads=1)
        if budget_name not in prepared:
            prepared[budget_name] = prepare_data(config.data)
        started, cpu = time.perf_counter(), time.process_time()
        result = train(config, prepared[budget_name], progress=False)
        row = {
            "configuration": name,
            "budget": budget_name,
            "seed": seed,
            **{k: params[k] for k in HYPERPARAMETERS},
            "validation_loss": result.best_val_loss,
            "best_epoch": result.best_epoch,
            "epochs": result.epochs,
            "seconds": round(time.perf_counter() - started, 1),
            "cpu_seconds": round(time.process_time() - cpu, 1),
        }
        frame = pd.read_csv(file) if file.exists() else pd.DataFrame()
        pd.concat([frame, pd.DataFrame([row])], ignore_index=True).to_csv(file, index=False)
        print(f"[{number + 1}/{len(todo)}] {json.dumps(row)}", flush=True)
    write_versions(file)


def done_runs(out: Path) -> pd.DataFrame:
    files = sorted(out.glob("runs-*.csv"))
    if not files:
        return pd.DataFrame(columns=["configuration", "budget", "seed"])
    return pd.concat([pd.read_csv(f) for f in files], ignore_index=True)


def _bootstrap(x: np.ndarray, y: np.ndarray, statistic, draws: int = 2000) -> tuple:
    rng = np.random.default_rng(0)
    values = []
    for _ in range(draws):
        pick = rng.integers(0, len(x), len(x))
        if len(set(pick)) > 2:
            values.append(statistic(x[pick], y[pick])[0])
    return tuple(np.nanquantile(values, [0.025, 0.975]))


def report(out: Path) -> None:
    """Correlations between budgets, the per-configuration table, the disagreement, figure."""
    from scipy.stats import kendalltau, spearmanr

    runs = done_runs(out)
    seed0 = runs[runs["seed"] == 0].pivot(
        index="configuration", columns="budget", values="validation_loss"
    )
    refit = runs[runs["budget"] == "refit"].groupby("configuration")["validation_loss"]
    table = pd.DataFrame(index=list(configurations()))
    for k in HYPERPARAMETERS:
        table[k] = [configurations()[name][k] for name in table.index]
    for name in ("quick", "mid"):
        table[name] = seed0.get(name)
    table["refit seed 0"] = seed0.get("refit")
    table["refit mean"], table["refit min"] = refit.mean(), refit.min()
    table["refit max"], table["refit seeds"] = refit.max(), refit.count()
    for column in ("quick", "mid", "refit mean"):
        table[f"{column} rank"] = table[column].rank()
    table.to_csv(out / "configurations.csv", float_format="%.6g", index_label="configuration")
    rows = []
    for a, b in (("quick", "mid"), ("quick", "refit mean"), ("mid", "refit mean")):
        both = table[[a, b]].dropna()
        x, y = both[a].to_numpy(), both[b].to_numpy()
        if len(both) < 4:
            continue
        row = {"budgets": f"{a} -> {b}", "configurations": len(both)}
        for label, statistic in (("spearman", spearmanr), ("kendall", kendalltau)):
            low, high = _bootstrap(x, y, statistic)
            row |= {label: statistic(x, y)[0], f"{label} 95% low": low, f"{label} 95% high": high}
        rows.append(row)
    pd.DataFrame(rows).to_csv(out / "correlations.csv", index=False, float_format="%.3g")
    disagreement = []
    for a, b in (("quick", "mid"), ("quick", "refit mean")):
        both = table.dropna(subset=[a, b])
        if len(both) < 4:
            continue
        change = both[b].rank() - both[a].rank()
        for k in HYPERPARAMETERS:
            disagreement.append(
                {
                    "budgets": f"{a} -> {b}",
                    "configurations": len(both),
                    "hyperparameter": k,
                    "spearman with the rank change": spearmanr(both[k], change)[0],
                }
            )
    pd.DataFrame(disagreement).to_csv(out / "disagreement.csv", index=False, float_format="%.3g")
    both = table.dropna(subset=["quick", "refit mean"])
    if len(both) >= 4:
        _figure(both, out / "quick-vs-refit.png")
    write_versions(out / "configurations.csv")
    print(table.to_string(float_format=lambda v: f"{v:.5g}"))
    print(pd.DataFrame(rows).to_string())


def _figure(both: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    quick = both["quick"].rank()
    order = both["refit mean"].rank()
    # the seed range as bars, in rank units: where the range's ends would rank
    means = both["refit mean"].sort_values().to_numpy()
    low = np.searchsorted(means, both["refit min"].to_numpy(), side="left") + 1.0
    high = np.searchsorted(means, both["refit max"].to_numpy(), side="right") + 0.0
    figure, axes = plt.subplots(figsize=(5.5, 5))
    axes.errorbar(
        quick,
        order,
        yerr=[order - np.minimum(low, order), np.maximum(high, order) - order],
        fmt="o",
        capsize=3,
    )
    for name, x, y in zip(both.index, quick, order, strict=True):
        if not name.startswith("sobol"):
            axes.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    top = len(both) + 1
    axes.plot([0, top], [0, top], color="grey", lw=0.5)
    axes.set_xlabel("rank at the quick budget (seed 0)")
    axes.set_ylabel("rank at the refit budget (3-seed mean; bars: seed range)")
    axes.set_title("Does the quick budget rank as the final model's does?", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("run", "report"))
    parser.add_argument("--part", default="0/1", help="i/n: this process's share of the runs")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    if args.what == "run":
        part, parts = map(int, args.part.split("/"))
        run(args.out, part, parts)
    else:
        report(args.out)


if __name__ == "__main__":
    main()
