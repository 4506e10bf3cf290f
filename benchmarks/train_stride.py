"""A cheaper epoch: the paper model's final accuracy at training strides 1, 2 and 4.

Neighbouring windows at 8.6 Hz overlap almost entirely (24 of their 25 observed steps), so
training on every 2nd or 4th window may lose nothing but time. For each stride and seed this
trains the paper's model (GRU, 1 x 100, dropout 0.2, batch 512, Adam, early stopping with
patience 20, at most 1000 epochs) on the default data and records its final validation and
test NRMSE mean over every validation and test window (dropout off), its epochs and time.
Then it names the largest stride whose 3-seed mean validation NRMSE is within ``--tolerance``
(2 %) of stride 1's.

    python benchmarks/train_stride.py [--strides 1 2 4] [--seeds 3] [--cell gru]
        [--config FILE] [--threads 1] [--torch-kernels] [--out benchmarks/results]

Writes ``train-stride.csv`` (one row per run, appended as each run ends: kill it and run it
again, it trains only the runs not yet there) and ``train-stride-summary.csv`` (per stride:
mean and spread over seeds, and the ratio to stride 1). ``--torch-kernels`` trains as the
trainer did before the constant-input decoder (torch's kernels for every layer, in
training): it writes ``train-stride-torch-kernels*.csv``, to compare the two trainers'
final accuracy on the same seeds.
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import RunConfig, load_config
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.models import training as training_module
from hpo_nowcast.models.train_run import nrmse_table
from hpo_nowcast.models.training import train

ROOT = Path(__file__).resolve().parents[1]


def use_torch_kernels() -> None:
    """Every model built from now on trains its decoder with torch's kernels."""
    build = training_module.build_model

    def built_with_torch_kernels(*args, **kwargs):
        model = build(*args, **kwargs)
        model.constant_input_training = False
        return model

    training_module.build_model = built_with_torch_kernels


def summary(runs: pd.DataFrame, tolerance: float) -> tuple[pd.DataFrame, int]:
    """Per stride: 3-seed means and spreads, the ratio to stride 1; and the chosen stride."""
    grouped = runs.groupby("stride")
    table = pd.DataFrame(
        {
            "seeds": grouped.size(),
            "val NRMSE mean": grouped["val_nrmse_mean"].mean(),
            "val NRMSE std": grouped["val_nrmse_mean"].std(ddof=1),
            "test NRMSE mean": grouped["test_nrmse_mean"].mean(),
            "test NRMSE std": grouped["test_nrmse_mean"].std(ddof=1),
            "epochs (mean)": grouped["epochs"].mean().round(0),
            "seconds (mean)": grouped["seconds"].mean().round(0),
        }
    )
    reference = table.loc[1, "val NRMSE mean"] if 1 in table.index else np.nan
    table["val ratio to stride 1"] = table["val NRMSE mean"] / reference
    table["test ratio to stride 1"] = table["test NRMSE mean"] / table.loc[1, "test NRMSE mean"]
    within = table.index[table["val ratio to stride 1"] <= 1 + tolerance]
    return table.reset_index(), int(max(within)) if len(within) else 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--strides", type=int, nargs="+", default=[4, 2, 1])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--cell", default="gru")
    parser.add_argument("--config", help="run config (default: the defaults)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--tolerance", type=float, default=0.02)
    parser.add_argument("--torch-kernels", action="store_true", help="the trainer of before")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    if args.torch_kernels:
        use_torch_kernels()
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    base = load_config(args.config) if args.config else RunConfig()
    base = base.replace("model", cell=args.cell).replace("training", threads=args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "train-stride-torch-kernels" if args.torch_kernels else "train-stride"
    runs_path = out / f"{stem}.csv"
    runs = pd.read_csv(runs_path) if runs_path.is_file() else pd.DataFrame()
    for stride in args.strides:
        data = None
        for seed in range(args.seeds):
            if len(runs) and ((runs["stride"] == stride) & (runs["seed"] == seed)).any():
                continue
            config = base.replace("data", train_stride=stride).replace("training", seed=seed)
            data = data or prepare_data(config.data)
            started = time.perf_counter()
            result = train(config, data, progress=False)
            table = nrmse_table(result.model, data, parts=("validation", "test"))
            label = table.columns[0][1]
            row = {
                "cell": args.cell,
                "stride": stride,
                "seed": seed,
                "train_windows": len(data.train),
                "val_loss": result.best_val_loss,
                "val_nrmse_mean": float(table.loc["mean", ("validation", label)]),
                "test_nrmse_mean": float(table.loc["mean", ("test", label)]),
                "epochs": result.epochs,
                "seconds": round(time.perf_counter() - started, 1),
            }
            print(row, flush=True)
            runs = pd.concat([runs, pd.DataFrame([row])], ignore_index=True)
            runs.to_csv(runs_path, index=False)
    table, chosen = summary(runs, args.tolerance)
    table.to_csv(out / f"{stem}-summary.csv", index=False, float_format="%.5g")
    write_versions(out / f"{stem}-summary.csv")
    print(table.to_markdown(index=False, floatfmt=".5g"))
    print(
        f"largest stride within {100 * args.tolerance:g} % of stride 1's validation NRMSE: {chosen}"
    )


if __name__ == "__main__":
    main()
