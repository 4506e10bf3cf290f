"""One ridge for every variable against the noise-model map: the paper-trained linear map on
fresh seas of the packaged conditions.

The map is fitted on the paper's embedded training windows (as every model of the main job),
with one fixed ridge for every variable (0, 1e-8, 1e-6, 1e-4), with the ridge chosen per
variable on the clean validation windows (``auto``: the tuned map every table shows as
``linear``), and as the hybrid's robust map (:mod:`hpo_nowcast.models.safety`): least squares
for inputs carrying the sensor-noise model ``data.sensor_noise`` (1 % of each channel's
spread), its penalty's multiple chosen per variable on noisy validation windows. Each is scored
on every window of a fresh sea (seed 1) of each condition, with the training data's scaler,
as ``hpo-nowcast score`` scores; persistence beside them. No choice here looks at these seas.

    python benchmarks/robust_map.py [--conditions paper noisy-sensors ...] [--seed 1]
        [--out benchmarks/results/robust-map.csv]

Writes the table of test NRMSE means (rows: the maps and persistence; columns: conditions),
and ``robust-map-versions.json`` (the packages it ran with) beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from provenance import versions, write_versions  # noqa: F401 - versions: for older scripts

from hpo_nowcast.config import DataConfig
from hpo_nowcast.data.conditions import packaged_conditions
from hpo_nowcast.data.records import load_records
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import LinearBaseline, persistence
from hpo_nowcast.models.safety import _robust_map, noise_std
from hpo_nowcast.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
RIDGES = (0.0, 1e-8, 1e-6, 1e-4)


def fresh_windows(data, condition: str, seed: int) -> WindowSet:
    named = None if condition == "paper" else condition
    runs = load_records(dataclasses.replace(data.config, surrogate_seed=seed, condition=named))
    runs = [run.select(data.scaler.variables) for run in runs]
    segments = [Segment(run.name, 0, run.values) for run in runs]
    return WindowSet(segments, data.scaler, data.inputs, data.targets, 25, 30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", nargs="+", default=sorted(packaged_conditions()))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/robust-map.csv")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    data = prepare_data(DataConfig())
    train, validation = data.train.with_stride(1), data.validation.with_stride(1)
    maps = {f"ridge {r:g}": LinearBaseline(r).fit(train) for r in RIDGES}
    maps["ridge auto (the tuned map)"] = LinearBaseline("auto").fit(train, validation)
    x, y = train.tensors()
    xv, yv = validation.tensors()
    std = noise_std(data, data.config.sensor_noise)
    noisy = xv.double().numpy() + np.random.default_rng(0).normal(size=xv.shape) * std
    weights, _ = _robust_map(
        x.reshape(len(x), -1).double().numpy(),
        y.reshape(len(y), -1).double().numpy(),
        noisy_validation=noisy.reshape(len(xv), -1),
        truth=yv.double().numpy(),
        std=std,
        shape=tuple(x.shape),
    )

    def robust(window: torch.Tensor) -> np.ndarray:
        flat = window.reshape(len(window), -1).double().numpy()
        return (flat @ weights[:-1] + weights[-1]).reshape(len(window), 30, -1)

    unscale = data.scaler.subset(data.targets).inverse
    table = {}
    for condition in args.conditions:
        fx, fy = fresh_windows(data, condition, args.seed).tensors()
        truth = unscale(fy.numpy())
        guesses = {name: m.predict(fx) for name, m in maps.items()}
        guesses["robust map (noise model, the hybrid's)"] = robust(fx)
        guesses["persistence"] = persistence(fx, data.inputs, data.targets, 30)
        table[condition] = {
            n: float(np.nanmean(nrmse(truth, unscale(g)))) for n, g in guesses.items()
        }
        print(f"{condition}: done", flush=True)
    frame = pd.DataFrame(table)
    frame.index.name = "paper-trained map"
    print(markdown_table(frame, ".4g"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(args.out, float_format="%.6g")
    side = write_versions(args.out)
    print(f"wrote {args.out} and {side}")


if __name__ == "__main__":
    main()
