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
run resumes where it stopped; processes share the runs left by claiming each under
``claims/`` (every configuration at one budget and seed before the next), so two fill two
parts side by side:

    python benchmarks/fidelity.py run --part 0/2 [--out benchmarks/results/fidelity]
    python benchmarks/fidelity.py run --part 1/2
    python benchmarks/fidelity.py report   # correlations, table and figure from what is done

``report`` writes ``correlations.csv`` (per pair of budgets: Spearman and Kendall over the
configurations done at both, with 95 % bootstrap intervals over configurations, 2000
resamples), ``configurations.csv`` (per configuration: its parameters, each budget's loss and
rank, the refit seeds' mean and range), ``disagreement.csv`` (per pair of budgets, Spearman of each
hyperparameter with the rank change: which one the budgets disagree on) and
``quick-vs-refit.png`` (rank at the quick budget against rank at the refit budget, the seed
range as bars), ``final-rung.csv`` (what a final rung of K would have picked) and
``right-pick.csv``: the main job's chosen configuration's validation losses at refit's budget
(``--main-job``, a refit runs file such as ``final-main-refit-runs.csv``: its 3 seeds) against
the seed range of the best configuration here (the lowest 3-seed mean of those with 3 seeds):
the issue's "right pick" is that mean inside that range.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "fidelity"
MAIN_JOB = ROOT / "benchmarks" / "results" / "final-main-refit-runs.csv"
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
    """Train the (configuration, budget, seed) runs that no process has done or holds, one
    after another, into ``runs-<part>.csv`` (``parts``: how many processes share them)."""
    import torch

    from hpo_nowcast.config import RunConfig
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.models.training import train
    from hpo_nowcast.study.definitions import apply_params

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    file = out / f"runs-{part}.csv"
    prepared: dict[str, object] = {}
    number = 0
    while (claimed := _claim_next(out)) is not None:
        name, budget_name, seed = claimed
        number += 1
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
        _claim_path(out, claimed).unlink(missing_ok=True)
        print(f"[{number}] {json.dumps(row)}", flush=True)
    write_versions(file)


def _claim_path(out: Path, run: tuple) -> Path:
    name, budget_name, seed = run
    return out / "claims" / f"{name.replace('/', '_').replace(' ', '_')}-{budget_name}-{seed}"


def _in_order(runs: pd.DataFrame) -> list[tuple]:
    """Every (configuration, budget, seed) in BUDGET_SEEDS' order, every configuration at one
    budget and seed before the next; the refit's seed 0 goes to the configurations by their
    quick rank (what a final rung trains first), its later seeds to the configurations in the
    order of their refit seed 0 (best first; those without one yet last): the best
    configurations' seed ranges are what the issue's right pick is judged by."""
    names = list(configurations())
    quick = runs[runs["budget"] == "quick"].set_index("configuration")["validation_loss"]
    if len(quick) == len(names):  # the refit's seed 0 by quick rank: a final rung's top first
        first = list(quick.sort_values().index)
    else:
        first = names
    seed0 = runs[(runs["budget"] == "refit") & (runs["seed"] == 0)]
    # best seed 0 first; those whose seed 0 is still running last (a slow low learning rate
    # would otherwise hold a process before the best configurations' seeds)
    done0 = list(seed0.sort_values("validation_loss")["configuration"])
    names_later = done0 + [n for n in names if n not in done0]
    order = []
    for b, s in BUDGET_SEEDS:
        later = b == "refit" and s > 0
        order += [(n, b, s) for n in (names_later if later else first if b == "refit" else names)]
    if done0:  # seeds 1 and 2 of one configuration before the next's
        head = [r for r in order if not (r[1] == "refit" and r[2] > 0)]
        tail = [(n, "refit", s) for n in names_later for s in (1, 2)]
        order = head + tail
    return order


def _claim_next(out: Path) -> tuple | None:
    """The first (configuration, budget, seed) in :func:`_in_order` that no part has done or
    holds, claimed for this process: a file under ``claims/`` with its pid, made exclusively;
    a claim whose process is gone is taken over. So any number of processes share the runs."""
    runs = done_runs(out)
    done = set(map(tuple, runs[["configuration", "budget", "seed"]].values.tolist()))
    (out / "claims").mkdir(exist_ok=True)
    for run in _in_order(runs):
        if run in done:
            continue
        path = _claim_path(out, run)
        if path.exists():
            try:
                os.kill(int(path.read_text()), 0)
                continue  # another live process runs it
            except (ProcessLookupError, ValueError):
                path.unlink(missing_ok=True)  # its process died: take it over
        try:
            with open(path, "x") as handle:
                handle.write(str(os.getpid()))
        except FileExistsError:
            continue
        if run in set(map(tuple, done_runs(out)[["configuration", "budget", "seed"]].values)):
            path.unlink()  # finished by another process between the two looks
            continue
        return run
    return None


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


def report(out: Path, main_job: Path = MAIN_JOB) -> None:
    """Correlations between budgets, the per-configuration table, the disagreement, figure,
    what a final rung would pick, and whether the main job's pick is the right one."""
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
    rung = final_rung_table(table, runs)
    rung.to_csv(out / "final-rung.csv", index=False, float_format="%.6g")
    pick = right_pick(table, pd.read_csv(main_job)["val_loss"]) if main_job.is_file() else None
    if pick is not None and not pick.empty:
        pick.to_csv(out / "right-pick.csv", index=False, float_format="%.6g")
        print(pick.to_string())
    both = table.dropna(subset=["quick", "refit mean"])
    if len(both) >= 4:
        _figure(both, out / "quick-vs-refit.png")
    write_versions(out / "configurations.csv")
    print(table.to_string(float_format=lambda v: f"{v:.5g}"))
    print(pd.DataFrame(rows).to_string())


def best_configuration(table: pd.DataFrame) -> tuple[str, float, float] | None:
    """The lowest 3-seed refit mean among the configurations with 3 refit seeds, and its seed
    range (min, max): what the issue's right pick is judged against; None before any."""
    full = table[table["refit seeds"] == 3]
    if full.empty:
        return None
    best = full["refit mean"].idxmin()
    return best, full.loc[best, "refit min"], full.loc[best, "refit max"]


def final_rung_table(table: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """What a final rung of K would have handed over, had the search trained these
    configurations: the K best at the search budget trained again at the refit's (with the
    refit seed S, as a study of seed S would), the best of them by that seed's validation
    loss picked. Per search budget, K and S: the pick, its 3-seed refit mean, whether that
    lies inside the best configuration's seed range (the issue's right pick; the best: the
    lowest 3-seed mean of the configurations with 3 seeds), and the rung's CPU seconds."""
    refit = runs[runs["budget"] == "refit"]
    loss = refit.pivot(index="configuration", columns="seed", values="validation_loss")
    cpu = refit.pivot(index="configuration", columns="seed", values="cpu_seconds")
    if (best := best_configuration(table)) is None:
        return pd.DataFrame()
    best, low, high = best
    rows = []
    for search in ("quick", "mid"):
        ranked = table[search].dropna().sort_values().index
        for k in (1, 2, 3, 4, 5, 6, 8, 10):
            top = list(ranked[:k])
            for seed in loss.columns:
                if loss.loc[top, seed].isna().any():
                    continue
                pick = loss.loc[top, seed].idxmin()
                mean = (
                    table.loc[pick, "refit mean"] if table.loc[pick, "refit seeds"] == 3 else None
                )
                rows.append(
                    {
                        "search budget": search,
                        "final rung K": k,
                        "seed": seed,
                        "pick": pick,
                        "pick's refit mean": mean,
                        "best": best,
                        "best's range low": low,
                        "best's range high": high,
                        "right pick": None if mean is None else bool(low <= mean <= high),
                        "rung CPU s": float(cpu.loc[top, seed].sum()),
                    }
                )
    return pd.DataFrame(rows)


def right_pick(table: pd.DataFrame, chosen: pd.Series) -> pd.DataFrame:
    """One row: the main job's pick's seed mean and range (``chosen``: its seeds' validation
    losses at refit's budget) against the best configuration's range, among those with 3
    refit seeds (none yet: no row)."""
    if (best := best_configuration(table)) is None:
        return pd.DataFrame()
    best, low, high = best
    return pd.DataFrame(
        [
            {
                "main job seeds": len(chosen),
                "main job mean": chosen.mean(),
                "main job min": chosen.min(),
                "main job max": chosen.max(),
                "best": best,
                "best mean": table.loc[best, "refit mean"],
                "best's range low": low,
                "best's range high": high,
                "configurations with 3 seeds": int((table["refit seeds"] == 3).sum()),
                "right pick": bool(low <= chosen.mean() <= high),
            }
        ]
    )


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
        if not name.startswith("sobol") or y <= 3:  # the earlier picks and the refit's best
            axes.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    top = len(both) + 1
    axes.plot([0, top], [0, top], color="grey", lw=0.5)
    axes.set_xlabel("rank at the quick budget (seed 0)")
    axes.set_ylabel("rank at the refit budget (seed mean; bars: range over 2-3 seeds)")
    axes.set_title("Does the quick budget rank as the final model's does?", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("run", "report"))
    parser.add_argument("--part", default="0/1", help="i/n: this process's share of the runs")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument(
        "--main-job", type=Path, default=MAIN_JOB, help="report: the main job's refit runs"
    )
    args = parser.parse_args()
    if args.what == "run":
        part, parts = map(int, args.part.split("/"))
        run(args.out, part, parts)
    else:
        report(args.out, args.main_job)


if __name__ == "__main__":
    main()
