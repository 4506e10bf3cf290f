"""The objective's noise: how much a study's value moves with the training seed alone.

Six configurations, three in each space the comparison searches (``hpo-nowcast compare``),
each trained under five training seeds at the quick budget, exactly as a comparison's trial
trains it (one torch thread, no pruning: :meth:`ComparisonPlan.study` and the study's
objective). For each configuration: the mean, standard deviation and range of the best
validation loss over the seeds; for each space: the same spread across the configurations'
means, to set beside it.

    python benchmarks/objective_noise.py [--seeds 5] [--out benchmarks/results]

Writes ``objective-noise-runs.csv`` (one row per training, appended as each ends: kill it
and run it again, it trains only what is not there yet), ``objective-noise.csv`` (per
configuration), ``objective-noise-spaces.csv`` and ``objective-noise.md`` (the two spreads
per space).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
import warnings
from pathlib import Path

import optuna
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.experiments.compare import ComparisonPlan
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.objective import objective
from hpo_nowcast.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]

#: Across each space: small, the paper's best, large; in the default space the hybrid, with
#: the main job's README best (1 x 136, dropout 0.41, learning rate 5.5e-3) among them.
CONFIGURATIONS = {
    "paper": [
        {"num_layers": 1, "hidden_units": 20, "dropout": 0.1},
        {"num_layers": 1, "hidden_units": 100, "dropout": 0.2},
        {"num_layers": 2, "hidden_units": 200, "dropout": 0.5},
    ],
    "default": [
        {"num_layers": 1, "hidden_units": 50, "dropout": 0.2, "learning_rate": 1e-3},
        {"num_layers": 1, "hidden_units": 136, "dropout": 0.41, "learning_rate": 5.5e-3},
        {"num_layers": 2, "hidden_units": 200, "dropout": 0.1, "learning_rate": 1e-4},
    ],
}
SKIP = {"paper": {}, "default": {"skip": "linear"}}  # the default space's fixed dimension


def label(params: dict) -> str:
    text = f"{params['num_layers']}x{params['hidden_units']} d{params['dropout']:g}"
    return text + (f" lr{params['learning_rate']:g}" if "learning_rate" in params else "")


def train_one(
    plan: ComparisonPlan, config: RunConfig, space: str, params: dict, seed: int, data, root: Path
) -> dict:
    """One training as a comparison's trial of ``space`` trains ``params`` at ``seed``."""
    study_plan = plan.study(config, "random", space, seed=seed, paths=RunPaths(root))
    trial = optuna.trial.FixedTrial({**params, **SKIP[space]})
    started = time.perf_counter()
    value = objective(trial, study_plan, data)
    return {
        "space": space,
        "config": label(params),
        "params": json.dumps(params, sort_keys=True),
        "seed": seed,
        "val_loss": float(value),
        "epochs": trial.user_attrs["epochs"],
        "cpu_seconds": trial.user_attrs["cpu_seconds"],
        "wall_seconds": round(time.perf_counter() - started, 2),
    }


def summarize(runs: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    grouped = runs.groupby(["space", "config"], sort=False)["val_loss"]
    per_config = grouped.agg(["count", "mean", "std", "min", "max"]).reset_index()
    per_config = per_config.rename(columns={"count": "seeds"})
    per_config["cv"] = per_config["std"] / per_config["mean"]
    per_config["range / mean"] = (per_config["max"] - per_config["min"]) / per_config["mean"]
    rows = []
    for space, group in per_config.groupby("space", sort=False):
        means = group["mean"]
        rows.append(
            {
                "space": space,
                "configurations": len(group),
                "seed std (median over configurations)": group["std"].median(),
                "seed range / mean (median)": group["range / mean"].median(),
                "std of the configurations' means": means.std(),
                "range of the configurations' means / their mean": (means.max() - means.min())
                / means.mean(),
                "seed std / std across configurations": group["std"].median() / means.std(),
            }
        )
    return per_config, pd.DataFrame(rows)


def four_digits(table: pd.DataFrame) -> pd.DataFrame:
    """Floats to 4 significant digits, as the docs show them."""
    floats = table.select_dtypes("float").columns
    return table.assign(**{c: table[c].map(lambda v: float(f"{v:.4g}")) for c in floats})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    plan, config = ComparisonPlan(), RunConfig()
    runs_file = args.out / "objective-noise-runs.csv"
    runs = pd.read_csv(runs_file) if runs_file.exists() else pd.DataFrame()
    done = set() if runs.empty else set(zip(runs["config"], runs["seed"], strict=True))
    todo = [
        (space, params, seed)
        for space, configurations in CONFIGURATIONS.items()
        for params in configurations
        for seed in range(args.seeds)
        if (label(params), seed) not in done
    ]
    data = prepare_data(plan.study(config, "random", "paper", seed=0).config.data) if todo else None
    with tempfile.TemporaryDirectory() as root:
        for index, (space, params, seed) in enumerate(todo, start=1):
            row = train_one(plan, config, space, params, seed, data, Path(root))
            runs = pd.concat([runs, pd.DataFrame([row])], ignore_index=True)
            runs.to_csv(runs_file, index=False)
            print(
                f"[{index}/{len(todo)}] {space} {row['config']} seed {seed}: "
                f"{row['val_loss']:.5f} ({row['epochs']} epochs, {row['cpu_seconds']:.0f} CPU s)",
                flush=True,
            )
    per_config, per_space = summarize(runs)
    per_config, per_space = (four_digits(t) for t in (per_config, per_space))
    per_config.to_csv(args.out / "objective-noise.csv", index=False)
    write_versions(args.out / "objective-noise.csv")
    per_space.to_csv(args.out / "objective-noise-spaces.csv", index=False)
    text = (
        "Per configuration (5 training seeds, quick budget, one thread):\n\n"
        + markdown_table(per_config, ".4g", index=False)
        + "\n\nPer space: the seed noise beside the spread across configurations:\n\n"
        + markdown_table(per_space, ".4g", index=False)
        + "\n"
    )
    (args.out / "objective-noise.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
