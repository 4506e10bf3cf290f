"""The guard's rule, decided without the test part or the scoring sea.

Two rules fit a guarded hybrid's gain per variable on its validation windows:

- **every window** (the rule before): the NRMSE-optimal gain over every validation window,
  kept wherever it lowers their NRMSE at all; otherwise the largest gain within
  ``GUARD_TOLERANCE`` of the map's NRMSE;
- **held out** (``training._guard_gain``): that gain is kept only where the gain fitted on each
  contiguous half of the windows lowers the other half's NRMSE too; otherwise the largest gain
  within the tolerance on every window and on each half.

Each rule's guard is scored on fresh seas (the surrogate at ``--fresh-seeds``, default 2 and
3: new wave phases, same condition; seed 1 is the sea ``score`` and the docs report, never
used here), every window, dropout off, as a ratio to the model's own linear part.

The rule, fixed before the run: ``held out`` replaces ``every window`` if, over the models and
fresh seas, its worst variable (the largest ratio to the linear part) is lower and its mean
NRMSE over the variables (averaged over models and seas) is at most 1.001 times the other's.

    python benchmarks/guard_rules.py --model A.safetensors [B.safetensors ...]
        [--fresh-seeds 2 3] [--out benchmarks/results]

Writes ``guard-rules.csv`` (per model, sea and variable: both gains, whether the held-out
gain held out, each rule's fresh-sea ratio to the linear part), ``guard-rules-summary.csv``
(per rule: the worst variable's ratio and the mean NRMSE's ratio) and
``guard-rules-versions.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from band_defaults import fresh_windows, unguarded_parts  # benchmarks/, the script's own folder
from provenance import write_versions

from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.models.training import GUARD_TOLERANCE, _guard_gain


def every_window_gain(residual: np.ndarray, error: np.ndarray) -> float:
    """The rule before: the best gain over every window, or the tolerance path."""
    from scipy.optimize import minimize_scalar

    if not np.any(residual):
        return 1.0

    def nrmse_at(g: float) -> float:
        return float(np.sqrt(np.mean((error - g * residual) ** 2, axis=1)).mean())

    best = minimize_scalar(nrmse_at, bounds=(0.0, 1.0), method="bounded").x
    if nrmse_at(best) < nrmse_at(0.0):
        return best
    allowed = (1 + GUARD_TOLERANCE) * nrmse_at(0.0)
    low, high = 0.0, 1.0
    if nrmse_at(high) <= allowed:
        return high
    for _ in range(50):
        middle = (low + high) / 2
        low, high = (middle, high) if nrmse_at(middle) <= allowed else (low, middle)
    return low


def model_rows(path: Path, seeds: list[int]) -> list[dict]:
    checkpoint = load_checkpoint(path)
    config = checkpoint.config.replace("data", train_stride=1, validation_stride=1)
    data = prepare_data(config.data)
    fresh = [fresh_windows(checkpoint, data, seed, 1) for seed in seeds]
    (y, linear, residual), *parts = unguarded_parts(
        checkpoint.model, data.validation.with_stride(1), *fresh
    )
    seas = dict(zip(seeds, parts, strict=True))
    error = y - linear
    targets = list(data.targets)
    old = np.array(
        [every_window_gain(residual[..., k], error[..., k]) for k in range(len(targets))]
    )
    fits = [_guard_gain(residual[..., k], error[..., k]) for k in range(len(targets))]
    new = np.array([gain for gain, _ in fits])
    gains = {"every window": old, "held out": new}
    rows = []
    for seed, (truth, fresh_linear, fresh_residual) in seas.items():
        truth = data.to_physical(truth)
        scores = {
            name: nrmse(truth, data.to_physical(fresh_linear + gain * fresh_residual))
            for name, gain in {"linear": np.zeros_like(old), **gains}.items()
        }
        frame = pd.DataFrame(
            {
                "model": path.name,
                "fresh seed": seed,
                "variable": targets,
                "gain (every window)": old,
                "gain (held out)": new,
                "held out": [int(held) for _, held in fits],
                "linear": scores["linear"],
                **{f"{name} / linear": scores[name] / scores["linear"] for name in gains},
            }
        )
        mean = {"model": path.name, "fresh seed": seed, "variable": "mean"}
        mean["linear"] = scores["linear"].mean()
        mean |= {f"{name} / linear": scores[name].mean() / mean["linear"] for name in gains}
        rows += [*frame.to_dict("records"), mean]
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, nargs="+", required=True)
    parser.add_argument("--fresh-seeds", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    if 1 in args.fresh_seeds:
        raise SystemExit("seed 1 is the scoring sea: decide on others (--fresh-seeds 2 3)")
    torch.set_num_threads(1)
    started = time.perf_counter()
    table = pd.DataFrame([r for path in args.model for r in model_rows(path, args.fresh_seeds)])
    variables, means = table[table.variable != "mean"], table[table.variable == "mean"]
    summary = pd.DataFrame(
        {
            "rule": ["every window", "held out"],
            "worst variable / linear": [
                variables[f"{rule} / linear"].max() for rule in ("every window", "held out")
            ],
            "mean NRMSE / linear": [
                means[f"{rule} / linear"].mean() for rule in ("every window", "held out")
            ],
        }
    )
    old, new = summary.iloc[0], summary.iloc[1]
    adopt = (
        new["worst variable / linear"] < old["worst variable / linear"]
        and new["mean NRMSE / linear"] <= 1.001 * old["mean NRMSE / linear"]
    )
    summary["chosen"] = [not adopt, adopt]
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "guard-rules.csv", index=False, float_format="%.5g")
    summary.to_csv(args.out / "guard-rules-summary.csv", index=False, float_format="%.5g")
    write_versions(args.out / "guard-rules-versions.json", sys.argv)
    print(summary.to_string(index=False))
    print(f"{time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
