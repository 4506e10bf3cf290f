"""Which targets are at rest in training? Per packaged condition (the training windows of its
embedded surrogate sea), each target's share of windows over which it kept still: the still gate
holds a target whose share is at least ``safety.REST_SHARE``.

    python benchmarks/still_shares.py [--out benchmarks/results/onboard/still-shares.csv]

Writes one row per condition and target: the share, and whether the gate would hold it.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import write_versions  # noqa: E402

from hpo_nowcast.config import DataConfig  # noqa: E402
from hpo_nowcast.data.conditions import DEFAULT_CONDITION, packaged_conditions  # noqa: E402
from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.models.safety import REST_SHARE, still_shares  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks/results/onboard/still-shares.csv"
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    rows = []
    for condition in sorted(packaged_conditions()):
        named = None if condition == DEFAULT_CONDITION else condition
        data = prepare_data(DataConfig(condition=named))
        x, y = data.train.with_stride(1).tensors()
        scale = 2 * y.double().numpy().reshape(-1, y.shape[2]).std(axis=0)  # as fit_safety
        for k, share in still_shares(x, data, scale).items():
            rows.append(
                {
                    "condition": condition,
                    "target": data.targets[k],
                    "still share": share,
                    "gated": share >= REST_SHARE,
                }
            )
    table = pd.DataFrame(rows)
    print(table.pivot(index="condition", columns="target", values="still share").round(3))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False, float_format="%.4g")
    write_versions(args.out)


if __name__ == "__main__":
    main()
