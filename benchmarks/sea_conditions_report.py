"""The tables of ``benchmarks/sea_conditions.sh``, from the score CSVs it wrote.

    python benchmarks/sea_conditions_report.py [benchmarks/results/sea-conditions]

Writes ``domain-shift.csv`` and ``sea-conditions.md``: the paper-trained final model's mean
test NRMSE on every condition next to the tuned linear map fitted on the paper's condition, a
linear map of that condition's own records and persistence; the mixed-trained model on the
sea it never saw; and, per variable, the final models trained on the short-crested and the
noisy conditions against the tuned map, with how many variables each wins.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from hpo_nowcast.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
HERE = "linear (these records)"


def read(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, index_col=0)


def domain_shift(folder: Path) -> pd.DataFrame:
    rows = {}
    for path in sorted(folder.glob("domain-shift-*.csv")):
        table = read(path)
        rows[path.stem.removeprefix("domain-shift-")] = table.loc["mean"]
    if not rows:
        return pd.DataFrame()
    frame = pd.DataFrame(rows).T
    frame["model / paper's map"] = frame["model"] / frame["linear"]
    if HERE in frame:
        frame["model / its own sea's map"] = frame["model"] / frame[HERE]
    frame.index.name = "condition (fresh seed 1)"
    return frame


def per_variable(table: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    variables = table.drop(index="mean")
    out = variables.assign(**{"model / map": variables["model"] / variables["linear"]})
    wins = int((variables["model"] < variables["linear"]).sum())
    moving = int(variables["model"].notna().sum())
    mean = table.loc["mean"]
    verdict = (
        f"mean {mean['model']:.4f} against the tuned map's {mean['linear']:.4f} "
        f"({'beats' if mean['model'] < mean['linear'] else 'does not beat'} it), "
        f"better on {wins} of {moving} variables"
    )
    return out, verdict


def main() -> None:
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "benchmarks/results/sea-conditions"
    parts = []
    shift = domain_shift(folder)
    if not shift.empty:
        shift.to_csv(folder / "domain-shift.csv", float_format="%.6g")
        parts += [
            "The paper-trained final model on a fresh sea (seed 1) of every condition, test "
            "NRMSE, mean over the variables:",
            markdown_table(shift, ".4f"),
        ]
    for name, title in (
        (
            "mixed-on-bow-quartering",
            "Trained on the paper's condition, head and beam seas, scored on bow-quartering seas",
        ),
        ("mixed-on-paper", "The same model on a fresh sea of the paper's condition"),
        ("own-short-crested", "Trained and scored (fresh seed) on the short-crested condition"),
        ("own-noisy-sensors", "Trained and scored (fresh seed) on the noisy condition"),
    ):
        path = folder / f"{name}.csv"
        if path.exists():
            table, verdict = per_variable(read(path))
            parts += [f"{title}: {verdict}.", markdown_table(table, ".4f", missing="-")]
    text = "\n\n".join(parts) + "\n"
    (folder / "sea-conditions.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
