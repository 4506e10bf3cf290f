"""Small tables for the README and docs/, derived from result files already committed.

Some figures the docs quote are not a table any command writes, but follow from committed
files: the mean and range of a reproduction's refit seeds, the mean of a sampler's seeded
studies, the references the latency cost model was fitted on. This script computes them, and
nothing else: it trains and measures nothing, and imports nothing of the package.

    python benchmarks/doc_tables.py   # writes the files below, then run readme_tables.py

Writes, under ``benchmarks/results/``:

- ``reproduce-seeds.csv``: per reproduction (``reproduce-<horizon>/refit.csv``) and cell, the
  refit seeds' test NRMSE (dropout off) and validation loss, their mean and range, the rank by
  the test mean, and the cells whose test range overlaps;
- ``compare-gru-quick-seed-means.csv``: per sampler and space of
  ``compare-gru-quick/runs.csv``, the best validation loss in 24 trials, mean and range over
  the seeded studies, and the samplers of the same space whose range overlaps;
- ``latency-references.csv``: the reference networks of ``latency-front/cost-model.json``,
  each with its measured nowcast latency and the fitted cost model's prediction.
"""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

from provenance import write_versions  # benchmarks/, the script's own folder

RESULTS = Path(__file__).resolve().parent / "results"
#: The reproductions whose refit seeds are tabled: folders under results/.
REPRODUCTIONS = (
    "reproduce-3.5",
    "reproduce-3.5-runs",
    "reproduce-20",
    "reproduce-20-rnn-stride1",
)


def g4(value: float) -> str:
    return f"{value:.4g}"


def span(values: list[float]) -> str:
    return f"{g4(min(values))} to {g4(max(values))}"


def read(path: Path) -> list[dict]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def write(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)
    write_versions(path)
    print(f"{path.relative_to(RESULTS.parents[1])}: {len(rows)} rows")


def overlapping(groups: dict[str, list[float]], name: str) -> str:
    """The other groups whose [min, max] meets ``name``'s."""
    low, high = min(groups[name]), max(groups[name])
    others = [
        other
        for other, values in groups.items()
        if other != name and min(values) <= high and max(values) >= low
    ]
    return " ".join(others) or "none"


def reproduce_seeds() -> None:
    header = [
        "reproduction",
        "rank",
        "cell",
        "seeds",
        "test NRMSE, seed mean",
        "test NRMSE, seeds",
        "test range overlaps",
        "validation loss, seed mean",
        "validation loss, seeds",
    ]
    rows = []
    for folder in REPRODUCTIONS:
        test: dict[str, list[float]] = {}
        val: dict[str, list[float]] = {}
        for row in read(RESULTS / folder / "refit.csv"):
            cell = row["cell"].upper()
            test.setdefault(cell, []).append(float(row["test_nrmse_mean"]))
            val.setdefault(cell, []).append(float(row["val_loss"]))
        ranked = sorted(test, key=lambda cell: statistics.mean(test[cell]))
        for rank, cell in enumerate(ranked, 1):
            rows.append(
                [
                    folder,
                    str(rank),
                    cell,
                    str(len(test[cell])),
                    g4(statistics.mean(test[cell])),
                    span(test[cell]),
                    overlapping(test, cell),
                    g4(statistics.mean(val[cell])),
                    span(val[cell]),
                ]
            )
    write(RESULTS / "reproduce-seeds.csv", header, rows)


def compare_seed_means() -> None:
    header = [
        "sampler",
        "space",
        "runs",
        "best in 24 trials, mean",
        "best in 24 trials, runs",
        "range overlaps",
    ]
    best: dict[tuple[str, str], list[float]] = {}
    for row in read(RESULTS / "compare-gru-quick" / "runs.csv"):
        best.setdefault((row["sampler"], row["space"]), []).append(float(row["best_in_24"]))
    rows = []
    for (sampler, space), values in best.items():
        same_space = {s: v for (s, sp), v in best.items() if sp == space}
        rows.append(
            [
                sampler,
                space,
                str(len(values)),
                g4(statistics.mean(values)),
                span(values),
                overlapping(same_space, sampler),
            ]
        )
    write(RESULTS / "compare-gru-quick-seed-means.csv", header, rows)


def latency_references() -> None:
    model = json.loads((RESULTS / "latency-front" / "cost-model.json").read_text())["model"]
    header = [
        "layers",
        "hidden units",
        "GFLOP per nowcast",
        "sequential steps",
        "measured median (ms)",
        "cost model (ms)",
        "runtime",
    ]
    rows = []
    for layers, units, gflop, steps, measured in model["fitted_on"]:
        predicted = (
            model["overhead_ms"] + model["per_gflop_ms"] * gflop + model["per_step_ms"] * steps
        )
        rows.append(
            [
                str(layers),
                str(units),
                g4(gflop),
                str(steps),
                g4(measured),
                g4(predicted),
                model["runtime"],
            ]
        )
    write(RESULTS / "latency-references.csv", header, rows)


def main() -> None:
    reproduce_seeds()
    compare_seed_means()
    latency_references()


if __name__ == "__main__":
    main()
