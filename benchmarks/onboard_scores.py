"""The main job's final model on a fresh sea of every packaged condition, offline and on board.

For each condition, ``hpo-nowcast score``'s table on the fresh sea (seed 1) of that condition:
the exported model (its switch and hand-off included), the ``on board`` path (every run
streamed in time order through the Nowcaster of its ``.onnx`` export on one thread: checks,
fallbacks, the on-line map), the
clean-tuned map and persistence; and the share of forecasts on which a fallback served some
target. A variable *moves* on a sea where its standard deviation there is at least 1 % of
the training sea's; the summary's worst ratio is over those.

    python benchmarks/onboard_scores.py --model PATH.safetensors
        [--conditions paper noisy-sensors ...] [--out benchmarks/results/onboard]

Writes ``score-<condition>.csv`` (per variable) and ``summary.csv`` (per condition: the
means, on board / persistence, the worst moving variable's on board / persistence, model /
persistence, on board / map, and the fallback share), with ``summary-versions.json``.
Resumable: a condition whose table exists for the same model (its file's SHA-256, in
``score-<condition>.json``) is read, not scored again; another model's is scored afresh.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import DataConfig  # noqa: E402
from hpo_nowcast.data.conditions import packaged_conditions  # noqa: E402
from hpo_nowcast.evaluation.scoring import score_model  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint  # noqa: E402
from hpo_nowcast.onboard.export import export_model  # noqa: E402
from hpo_nowcast.onboard.replay import score_on_board  # noqa: E402
from hpo_nowcast.tables import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MOVES = 0.01


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--conditions", nargs="+", default=sorted(packaged_conditions()))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/onboard")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    for noisy in ("torch.onnx", "torch.export", "onnxscript", "hpo_nowcast.onboard.nowcaster"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = load_checkpoint(args.model)
    # the on-board path runs the model as a ship's computer would: its .onnx export, one thread
    streamed = Path(tempfile.mkdtemp()) / "model.onnx"
    export_model(checkpoint, streamed)
    scaler = checkpoint.scaler.subset(tuple(checkpoint.data["targets"]))
    # each target's training spread: the model's safety records it (2 sigma, scaled)
    scale = np.asarray(checkpoint.model.safety.spec["target_scale"]) / 2
    training_sigma = pd.Series(
        scale * (scaler.maximum - scaler.minimum) / 2, index=scaler.variables
    )
    digest = hashlib.sha256(args.model.read_bytes()).hexdigest()
    rows = []
    for condition in args.conditions:
        path = args.out / f"score-{condition}.csv"
        meta = args.out / f"score-{condition}.json"
        extra = json.loads(meta.read_text()) if meta.exists() else {}
        if path.exists() and extra.get("model_sha256") == digest:
            table = pd.read_csv(path, index_col=0)
        else:
            named = None if condition == "paper" else condition
            records = DataConfig(surrogate_seed=args.seed, condition=named)
            result = score_model(args.model, records)
            board = score_on_board(streamed, [(r.values, r.variables) for r in result.records])
            table = result.table
            table.insert(1, "on board", [*board.nrmse, float(np.nanmean(board.nrmse))])
            sigma = {
                v: float(
                    np.concatenate(
                        [r.values[:, r.variables.index(v)] for r in result.records]
                    ).std()
                )
                for v in scaler.variables
            }
            extra = {
                "model_sha256": digest,
                "forecasts": board.forecasts,
                "fallback forecasts": board.alarms,
                "served": board.served,
                "sigma": sigma,
            }
            table.to_csv(path, float_format="%.6g")
            meta.write_text(json.dumps(extra, indent=1) + "\n")
        variables = [v for v in table.index if v != "mean"]
        moving = [v for v in variables if extra["sigma"][v] >= MOVES * training_sigma[v]]
        ratio = table.loc[variables, "on board"] / table.loc[variables, "persistence"]
        worst = ratio[moving].idxmax()
        mean = table.loc["mean"]
        rows.append(
            {
                "condition": condition,
                "model": mean["model"],
                "on board": mean["on board"],
                "linear": mean["linear"],
                "persistence": mean["persistence"],
                "on board / persistence": mean["on board"] / mean["persistence"],
                "model / persistence": mean["model"] / mean["persistence"],
                "on board / linear": mean["on board"] / mean["linear"],
                "worst moving variable": worst,
                "its on board / persistence": ratio[worst],
                "not moving": ", ".join(v for v in variables if v not in moving) or "-",
                "fallback share (%)": 100 * extra["fallback forecasts"] / extra["forecasts"],
            }
        )
        print(f"{condition}: done", flush=True)
    summary = pd.DataFrame(rows).set_index("condition")
    summary.to_csv(args.out / "summary.csv", float_format="%.4g")
    write_versions(args.out / "summary.csv", extra={"model": str(args.model)})
    print(markdown_table(summary, ".4g"))


if __name__ == "__main__":
    main()
