"""The reproduction's models on a fresh sea: each cell's evaluated model (the refit seed that
``reproduce`` evaluated) scored on the surrogate with other random wave phases, every window of
its 8 runs, next to the tuned linear map fitted on the model's own training data and
persistence (``hpo_nowcast.evaluation.scoring.score_model``, what ``hpo-nowcast score``
runs; dropout off).

    python benchmarks/reproduce_fresh_sea.py [--horizon 20] [--surrogate-seed 1] [--folder DIR]

Reads ``benchmarks/results/reproduce-<horizon>/reproduce.json`` (each cell's evaluated model;
the checkpoints stay under the runs root that made them) and writes ``fresh-sea.csv`` next to
it: NRMSE per variable and the mean, one column per cell, then the linear map and persistence,
and a last row with each column's mean over its ratio to the linear map's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import DataConfig
from hpo_nowcast.evaluation.scoring import score_model

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", default="20")
    parser.add_argument("--surrogate-seed", type=int, default=1)
    parser.add_argument(
        "--folder", help="the reproduction's folder (default: benchmarks/results/reproduce-H)"
    )
    args = parser.parse_args()
    folder = Path(args.folder) if args.folder else RESULTS / f"reproduce-{args.horizon}"
    record = json.loads((folder / "reproduce.json").read_text())
    sea = dataclasses.replace(DataConfig(), surrogate_seed=args.surrogate_seed)
    columns, baselines = {}, None
    evaluated = {c: e for c, e in record["cells"].items() if "evaluated" in e}
    for cell, entry in evaluated.items():  # a reproduction under way: the cells done so far
        result = score_model(entry["evaluated"]["source"], sea)
        columns[cell.upper()] = result.table["model"]
        baselines = result.table[["linear", "persistence"]]  # one data set: the same for all
        print(f"{cell}: {result.windows} windows of {', '.join(result.runs)}", flush=True)
    table = pd.concat([pd.DataFrame(columns), baselines], axis=1)
    table.loc["to linear"] = table.loc["mean"] / table.loc["mean", "linear"]
    out = folder / "fresh-sea.csv"
    table.to_csv(out, float_format="%.4g", index_label="variable")
    write_versions(out)
    print(table.to_markdown(floatfmt=".4f"))
    print(f"written: {out}")


if __name__ == "__main__":
    main()
