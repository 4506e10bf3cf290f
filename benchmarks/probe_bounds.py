"""Issue 43, item 6, a first measurement: what a lower bound gives the immersion probes.

A probe's wetted height is never below its dry level, yet the model's forecasts go below it.
This scores a trained model's deterministic forecast (its guard and safety included) on every
window of fresh seas, per probe, as it is and clipped from below at two bounds: the training
minimum at the model's rate (-1 in the [-1, 1] scaling, which the training data define; the
causal resampler rings a little below 0 m there) and the dry level, 0 m. Persistence beside
them (it never goes below the smallest value it has seen). Fresh seas at seeds 2 and 3 only:
seed 1 is the scoring sea.

    python benchmarks/probe_bounds.py --model FINAL.safetensors
        [--seas paper:2 paper:3 sea-state-5:2 short-crested:2 noisy-sensors:2]
        [--out benchmarks/results/probe-bounds.csv]

Per sea and probe: the NRMSE of the model, clipped at the training minimum, clipped at 0 m,
and persistence; and the mean over the ten variables for each.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from health_choices import streams  # noqa: E402
from provenance import write_versions  # noqa: E402

from hpo_nowcast.metrics import nrmse  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROBES = ("ip3", "ip5")
SEAS = ("paper:2", "paper:3", "sea-state-5:2", "short-crested:2", "noisy-sensors:2")


def score_sea(checkpoint, condition: str, seed: int) -> list[dict]:
    described = checkpoint.data
    steps, ahead = int(described["encoder_steps"]), int(described["decoder_steps"])
    inputs, targets = tuple(described["inputs"]), tuple(described["targets"])
    columns = [inputs.index(t) for t in targets]
    dry = checkpoint.scaler.subset(targets).transform(np.zeros((1, len(targets))))[0]
    truths, models, held = [], [], []
    for xs, ys, outputs in streams(checkpoint, condition, seed):
        count = len(xs) - steps - ahead + 1
        windows = np.lib.stride_tricks.sliding_window_view(ys[steps:], ahead, axis=0)
        truths.append(windows[:count].transpose(0, 2, 1))
        models.append(outputs[:count])
        held.append(np.repeat(xs[steps - 1 : steps - 1 + count, columns][:, None], ahead, 1))
    truth, model, persistence = (np.concatenate(a) for a in (truths, models, held))
    forecasts = {"model": model, "persistence": persistence}
    for name, bound in (("clipped at the training minimum", -1.0), ("clipped at 0 m", None)):
        clipped = model.copy()
        for probe in PROBES:
            k = targets.index(probe)
            clipped[..., k] = np.maximum(clipped[..., k], dry[k] if bound is None else bound)
        forecasts[name] = clipped
    scores = {name: nrmse(truth, forecast) for name, forecast in forecasts.items()}
    rows = [
        {
            "sea": f"{condition}:{seed}",
            "variable": p,
            **{n: s[targets.index(p)] for n, s in scores.items()},
        }
        for p in PROBES
    ]
    rows.append(
        {
            "sea": f"{condition}:{seed}",
            "variable": "mean",
            **{n: s.mean() for n, s in scores.items()},
        }
    )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--seas", nargs="+", default=list(SEAS), help="condition:seed")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/probe-bounds.csv")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = load_checkpoint(args.model)
    rows = []
    for sea in args.seas:
        condition, seed = sea.split(":")
        rows += score_sea(checkpoint, condition, int(seed))
        print(pd.DataFrame(rows[-3:]).to_string(index=False, float_format="%.4g"), flush=True)
    pd.DataFrame(rows).to_csv(args.out, index=False, float_format="%.5g")
    write_versions(args.out)


if __name__ == "__main__":
    main()
