"""Does the default sensor-noise model hurt a user's own record? The safety on HAKUSAN.

A real ship's record carries its own noise, and its windows are not a nearly deterministic
sea's. A hybrid of the README's HAKUSAN configuration (``configs/hakusan.yaml`` with
``model.skip: linear``) is trained with ``--seeds`` seeds; each is scored on the test part
with its safety (the robust map, the switch, the persistence hand-off and the still gate of
``models/safety.py``, at the default ``data.sensor_noise``) and without it, next to the
clean-tuned map and persistence; and the share of test windows on which the switch moved
the output toward the robust map.

    python benchmarks/safety_hakusan.py [--seeds 3] [--out benchmarks/results/safety-hakusan.csv]

Writes the per-variable table (seed means, with the seeds' range of the safe model's ratio
to the model without its safety) and ``safety-hakusan-versions.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import load_config  # noqa: E402
from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.metrics import nrmse  # noqa: E402
from hpo_nowcast.models.baselines import linear_baseline, persistence  # noqa: E402
from hpo_nowcast.models.training import predict, train  # noqa: E402
from hpo_nowcast.tables import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/safety-hakusan.csv")
    args = parser.parse_args()
    config = load_config(ROOT / "configs/hakusan.yaml").replace("model", skip="linear")
    data = prepare_data(config.data)
    test = data.test
    x, y = test.tensors()
    truth = data.to_physical(y.numpy())
    linear = nrmse(truth, data.to_physical(linear_baseline(data).predict(x)))
    held = persistence(x, data.inputs, data.targets, test.decoder_steps)
    rows, ratios, switched, handed, gated = [], [], [], [], []
    for seed in range(args.seeds):
        run = config.replace("training", seed=seed)
        model = train(run, data, progress=False).model
        safe = nrmse(truth, data.to_physical(predict(model, test)))
        with torch.no_grad():
            switched.append(float((model.safety.switch_weight(x) > 0).float().mean()))
        handed.append([data.targets[k] for k, _ in model.safety.spec["persistence"]])
        gated.append([data.targets[k] for k, _, _ in model.safety.spec["still_persistence"]])
        spec = model.safety.spec
        model.set_safety(None)
        plain = nrmse(truth, data.to_physical(predict(model, test)))
        model.set_safety(spec)
        rows.append(pd.DataFrame({"with safety": safe, "without": plain}, index=data.targets))
        ratios.append(safe / plain)
    mean = sum(rows) / len(rows)
    table = pd.DataFrame(
        {
            "model with safety": mean["with safety"],
            "model without": mean["without"],
            "linear": linear,
            "persistence": nrmse(truth, data.to_physical(held)),
            "with / without (seed mean)": np.mean(ratios, axis=0),
            "min": np.min(ratios, axis=0),
            "max": np.max(ratios, axis=0),
            "with safety / linear": mean["with safety"] / linear,
        },
        index=list(data.targets),
    )
    table.loc["mean"] = table.mean(axis=0)
    for column in ("with / without (seed mean)", "min", "max", "with safety / linear"):
        table.loc["mean", column] = np.nan
    table.index.name = "variable"
    print(markdown_table(table, ".4g"))
    print(f"test windows switched toward the robust map, per seed: {switched}")
    print(f"targets handed to persistence, per seed: {handed}")
    print(f"targets held by the still gate, per seed: {gated}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, float_format="%.5g")
    side = write_versions(
        args.out,
        extra={
            "switched test windows per seed": switched,
            "handed to persistence per seed": handed,
            "still gate per seed": gated,
        },
    )
    print(f"wrote {args.out} and {side}")


if __name__ == "__main__":
    main()
