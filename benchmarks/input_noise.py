"""Train on what the ship's sensors give? The final model with and without noisy training inputs.

The study's refit models (clean training inputs, seeds 0 .. S-1) against the same
configuration, budget and seeds trained with ``training.input_noise`` (``data.sensor_noise``
drawn afresh on every training batch's inputs, clean targets). Each model is scored with
``hpo-nowcast score``'s ``model`` column (the exported model, its switch and hand-off
included) on fresh seas of the paper's condition (clean) and of ``noisy-sensors``.

The choice is made on fresh seas of seed 2 (``--seeds-of-sea 2``); seed 1, the sea of every
other committed figure, is scored once at the end (``--seeds-of-sea 2 1``).

    python benchmarks/input_noise.py --runs STUDY_RUNS_ROOT --study gru-tpe-quick-hybrid-rung \\
        [--seeds 3] [--seeds-of-sea 2 1] [--work DIR] [--out benchmarks/results/input-noise]

Writes ``models.csv`` (one row per training inputs, seed and sea), ``summary.csv`` (per
training inputs and sea, the seed mean and range of the mean NRMSE, and the ratio of the
means noisy / clean) and ``summary-versions.json``. Resumable: a trained model in ``--work``
and a scored row in ``models.csv`` are not done again.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path

import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import DataConfig  # noqa: E402
from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.evaluation.scoring import score_model  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from hpo_nowcast.models.training import train  # noqa: E402
from hpo_nowcast.paths import RunPaths  # noqa: E402
from hpo_nowcast.tables import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEAS = ("paper", "noisy-sensors")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, required=True, help="the study's runs root")
    parser.add_argument("--study", default="gru-tpe-quick-hybrid-rung")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seeds-of-sea", type=int, nargs="+", default=[2])
    parser.add_argument("--work", type=Path, default=Path("input-noise-models"))
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/input-noise")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("lightning").setLevel(logging.ERROR)
    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    refit = json.loads(RunPaths.resolve(runs=args.runs).study(args.study).refit_record.read_text())
    trial = min(refit["runs"], key=lambda r: r["val_loss"])["trial"]
    clean = {  # the record names them relative to the runs root
        r["seed"]: args.runs / r["checkpoint"]
        for r in refit["runs"]
        if r["trial"] == trial and r["seed"] < args.seeds
    }
    models = {("clean", s): p for s, p in clean.items()}
    for seed, path in sorted(clean.items()):
        noisy = args.work / f"trial-{trial}-seed-{seed}-noisy-inputs.safetensors"
        if not noisy.is_file():
            checkpoint = load_checkpoint(path)
            config = checkpoint.config.replace("training", input_noise=True, threads=1)
            data = prepare_data(config.data)
            result = train(config, data, progress=False)
            save_checkpoint(
                noisy,
                result.model,
                config,
                data=data.describe(),
                extra={
                    "best_val_loss": result.best_val_loss,
                    "epochs": result.epochs,
                },
            )
            print(f"seed {seed}: trained with noisy inputs, {result.epochs} epochs", flush=True)
        models[("noisy", seed)] = noisy
    table_path = args.out / "models.csv"
    rows = pd.read_csv(table_path).to_dict("records") if table_path.is_file() else []
    done = {(r["training inputs"], r["seed"], r["sea"], r["sea seed"]) for r in rows}
    for (inputs, seed), path in sorted(models.items()):
        for sea_seed in args.seeds_of_sea:
            for sea in SEAS:
                if (inputs, seed, sea, sea_seed) in done:
                    continue
                named = None if sea == "paper" else sea
                result = score_model(path, DataConfig(surrogate_seed=sea_seed, condition=named))
                mean = result.table.loc["mean"]
                rows.append(
                    {
                        "training inputs": inputs,
                        "seed": seed,
                        "sea": sea,
                        "sea seed": sea_seed,
                        "model": mean["model"],
                        "linear": mean["linear"],
                        "persistence": mean["persistence"],
                        "best val loss": load_checkpoint(path).extra.get("best_val_loss"),
                    }
                )
                pd.DataFrame(rows).to_csv(table_path, index=False, float_format="%.6g")
                print(f"{inputs} seed {seed} on {sea} (seed {sea_seed}): {mean['model']:.4g}")
    frame = pd.DataFrame(rows)
    summary = (
        frame.groupby(["sea", "sea seed", "training inputs"])["model"]
        .agg(mean="mean", min="min", max="max", seeds="count")
        .reset_index()
    )
    clean_means = summary[summary["training inputs"] == "clean"].set_index(["sea", "sea seed"])
    summary["/ clean"] = [
        row["mean"] / clean_means.loc[(row["sea"], row["sea seed"]), "mean"]
        for _, row in summary.iterrows()
    ]
    summary.to_csv(args.out / "summary.csv", index=False, float_format="%.5g")
    write_versions(args.out / "summary.csv")
    print(markdown_table(summary.set_index("sea"), ".4g"))


if __name__ == "__main__":
    main()
