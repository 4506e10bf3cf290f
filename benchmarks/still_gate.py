"""The still gate on the embedded test windows: a main job's refit seeds with the safety as
trained, and with it fitted again by this checkout (benchmarks/refit_safety.py), side by side.

    python benchmarks/still_gate.py --before SEED0 SEED1 SEED2 --after SEED0 SEED1 SEED2
        [--out benchmarks/results/onboard/still-gate-test.csv]

Writes, per variable: the test NRMSE mean over seeds with its range, before and after, the
clean-tuned map and persistence, and after / map. Test windows are looked at once, here, to
report; nothing is chosen on them (the gate is chosen on the training windows).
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

from hpo_nowcast.data.windows import prepare_data  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint  # noqa: E402
from hpo_nowcast.models.train_run import nrmse_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_tables(paths: list[Path]) -> tuple[pd.DataFrame, pd.Series, pd.Series]:
    """Per seed the model's test NRMSE (variables x seeds), and the map's and persistence's."""
    columns, linear, held = {}, None, None
    for path in paths:
        checkpoint = load_checkpoint(path)
        table = nrmse_table(checkpoint.model, prepare_data(checkpoint.config.data), ("test",))
        table = table["test"]
        model = [c for c in table.columns if c not in ("linear", "persistence")][0]
        columns[path.stem] = table[model]
        linear, held = table["linear"], table["persistence"]
    return pd.DataFrame(columns), linear, held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", nargs="+", type=Path, required=True)
    parser.add_argument("--after", nargs="+", type=Path, required=True)
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks/results/onboard/still-gate-test.csv"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    before, linear, held = test_tables(args.before)
    after, _, _ = test_tables(args.after)
    rows = pd.DataFrame(
        {
            "before mean": before.mean(axis=1),
            "before min": before.min(axis=1),
            "before max": before.max(axis=1),
            "after mean": after.mean(axis=1),
            "after min": after.min(axis=1),
            "after max": after.max(axis=1),
            "linear": linear,
            "persistence": held,
        }
    )
    # the mean row: the mean over variables of each seed, then over seeds
    rows.loc["mean", ["before mean", "after mean"]] = [
        before.iloc[:-1].mean().mean(),
        after.iloc[:-1].mean().mean(),
    ]
    rows["after / linear"] = rows["after mean"] / rows["linear"]
    rows["before / linear"] = rows["before mean"] / rows["linear"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows.to_csv(args.out, float_format="%.5g")
    write_versions(args.out)
    print(rows.to_string(float_format=lambda v: f"{v:.4g}"))
    print("seeds' test means after:", np.round(after.iloc[-1].to_numpy(), 5))


if __name__ == "__main__":
    main()
