"""Issue 43, item 6: does a loss made for a censored signal give the bounded probes more?

A dry immersion probe's truth sits at its dry level; a bounded model serves its forecast held
at that level (``data.lower_bounds``). The plain MSE still charges the unclipped output below
the bound, so the network spends capacity forecasting the dry level exactly.
``training.censored_loss`` trains on the output as it is served, held at the bound: a forecast
below it costs what one at it costs (a Tobit-like loss for a point forecast).

Both losses train the main job's configuration at the refit's budget (the configuration and
budget of ``--model``, a refit checkpoint), the probes bounded at 0 m as in
``configs/bounded-probes.yaml``, with seeds ``--seeds``. Each model is judged on its validation
windows (the guard's validation NRMSE, from its checkpoint) and on a fresh sea (``score``'s
``model`` column, the model as exported, on the surrogate at ``--sea-seed``, default 2; seed
1 is the scoring sea, never used here). No test window is scored.

The rule, fixed before the run: the censored loss is better if its seed mean of the mean
NRMSE over the ten variables is lower both on validation and on the fresh sea.

    python benchmarks/censored_loss.py train --model REFIT.safetensors --loss mse --seed 0
        [--work DIR]
    python benchmarks/censored_loss.py report [--work DIR] [--sea-seed 2]
        [--out benchmarks/results/censored-loss]

``train`` is one model (run several at once, one per core; a trained model in ``--work`` is
not trained again). ``report`` writes ``models.csv`` (per loss and seed: best validation loss,
epochs, validation and fresh-sea NRMSE, mean and per probe) and ``summary.csv`` (per loss:
the seed mean, min and max of each) with ``summary-versions.json``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import DataConfig  # noqa: E402
from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.evaluation.scoring import score_model  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from hpo_nowcast.models.training import train  # noqa: E402
from hpo_nowcast.tables import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = {"ip3": 0.0, "ip5": 0.0}  # configs/bounded-probes.yaml
PROBES = ("ip3", "ip5")


def train_one(model: Path, loss: str, seed: int, work: Path) -> Path:
    path = work / f"{loss}-seed-{seed}.safetensors"
    if path.is_file():
        return path
    config = (
        load_checkpoint(model)
        .config.replace("data", lower_bounds=BOUNDS)
        .replace("training", censored_loss=loss == "censored", seed=seed, threads=1)
    )
    data = prepare_data(config.data)
    result = train(config, data, progress=False)
    extra = {"best_val_loss": result.best_val_loss, "epochs": result.epochs}
    save_checkpoint(path, result.model, config, data=data.describe(), extra=extra)
    print(f"{loss} seed {seed}: {result.epochs} epochs, {result.best_val_loss:.6g}", flush=True)
    return path


def model_row(path: Path, sea_seed: int) -> dict:
    checkpoint = load_checkpoint(path)
    guard = checkpoint.extra["guard"]  # training.fit_residual_gain's validation figures
    validation = {v: row["val_nrmse_guarded"] for v, row in guard.items()}
    fresh = score_model(path, DataConfig(surrogate_seed=sea_seed)).table["model"]
    loss, _, seed = path.stem.rpartition("-seed-")
    return {
        "loss": loss,
        "seed": int(seed),
        "best val loss": checkpoint.extra["best_val_loss"],
        "epochs": checkpoint.extra["epochs"],
        "validation NRMSE": float(np.mean(list(validation.values()))),
        **{f"validation {p}": validation[p] for p in PROBES},
        f"fresh sea {sea_seed}": fresh["mean"],
        **{f"fresh sea {sea_seed} {p}": fresh[p] for p in PROBES},
    }


def report(work: Path, sea_seed: int, out: Path) -> None:
    if sea_seed == 1:
        raise SystemExit("seed 1 is the scoring sea: decide on another (--sea-seed 2)")
    rows = [model_row(path, sea_seed) for path in sorted(work.glob("*-seed-*.safetensors"))]
    frame = pd.DataFrame(rows).sort_values(["loss", "seed"])
    figures = [c for c in frame.columns if c not in ("loss", "seed")]
    summary = frame.groupby("loss")[figures].agg(["mean", "min", "max"])
    summary.columns = [f"{figure} ({stat})" for figure, stat in summary.columns]
    summary.insert(0, "seeds", frame.groupby("loss")["seed"].count())
    out.mkdir(parents=True, exist_ok=True)
    frame.to_csv(out / "models.csv", index=False, float_format="%.6g")
    summary.reset_index().to_csv(out / "summary.csv", index=False, float_format="%.5g")
    write_versions(out / "summary.csv")
    print(markdown_table(summary, ".4g"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("train", "report"))
    parser.add_argument("--model", type=Path, help="a refit checkpoint: configuration, budget")
    parser.add_argument("--loss", choices=("mse", "censored"))
    parser.add_argument("--seed", type=int)
    parser.add_argument("--sea-seed", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("censored-loss-models"))
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/censored-loss")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("lightning").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.command == "train":
        if args.model is None or args.loss is None or args.seed is None:
            parser.error("train needs --model, --loss and --seed")
        train_one(args.model, args.loss, args.seed, args.work)
    else:
        report(args.work, args.sea_seed, args.out)


if __name__ == "__main__":
    main()
