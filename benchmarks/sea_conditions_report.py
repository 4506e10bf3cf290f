"""The tables of ``benchmarks/sea_conditions.sh``, from the score CSVs it wrote.

    python benchmarks/sea_conditions_report.py [benchmarks/results/sea-conditions]

Writes ``domain-shift.csv`` and ``sea-conditions.md``: the paper-trained final model's mean
test NRMSE on every condition next to the tuned linear map fitted on the paper's condition, a
linear map of that condition's own records and persistence; the mixed-trained model on the
sea it never saw and on the paper's (``mixed-training.csv``); and, per variable, the final
models trained on the short-crested and the noisy conditions against the tuned map, with how
many variables each wins and, where each refit seed was scored alone (``NAME-seed<S>.csv``),
the seeds' mean and range (``NAME-summary.csv``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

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
    out = variables.assign(
        **{
            "model / map": variables["model"] / variables["linear"],
            "model / persistence": variables["model"] / variables["persistence"],
        }
    )
    wins = int((variables["model"] < variables["linear"]).sum())
    clear_wins = int((out["model / map"] < 0.99).sum())
    behind_persistence = out.index[out["model / persistence"] > 1].tolist()
    moving = int(variables["model"].notna().sum())
    mean = table.loc["mean"]
    verdict = (
        f"mean {mean['model']:.4f} against the tuned map's {mean['linear']:.4f} "
        f"({mean['model'] / mean['linear']:.2f} times: "
        f"{'beats' if mean['model'] < mean['linear'] else 'does not beat'} it), "
        f"better on {wins} of {moving} variables, by more than 1 % on {clear_wins}"
    )
    if behind_persistence:
        verdict += f"; worse than persistence on {', '.join(behind_persistence)}"
    return out, verdict


def mixed_training(folder: Path) -> pd.DataFrame:
    """The mixed-trained model next to the paper-trained one, on the sea neither trained on
    and on the paper's: mean test NRMSE, 3 significant digits."""
    pairs = (
        ("the paper's sea", "bow-quartering", "domain-shift-bow-quartering"),
        ("paper + head + beam", "bow-quartering", "mixed-on-bow-quartering"),
        ("the paper's sea", "the paper's sea", "domain-shift-paper"),
        ("paper + head + beam", "the paper's sea", "mixed-on-paper"),
    )
    rows = []
    for trained, scored, name in pairs:
        if not (folder / f"{name}.csv").exists():
            return pd.DataFrame()
        mean = read(folder / f"{name}.csv").loc["mean"]
        rows.append(
            {
                "trained on": trained,
                "scored on": scored,
                "final model": f"{mean['model']:.3g}",
                "its tuned map": f"{mean['linear']:.3g}",
                "persistence": f"{mean['persistence']:.3g}",
                "a map of that sea's records": f"{mean[HERE]:.3g}",
            }
        )
    return pd.DataFrame(rows)


def over_seeds(folder: Path, name: str) -> tuple[pd.DataFrame, str] | None:
    """Every refit seed of a job scored on its own (``NAME-seed<S>.csv``): per variable, the
    model against the tuned map, the mean over the seeds and their range."""
    paths = sorted(folder.glob(f"{name}-seed[0-9]*.csv"))
    if not paths:
        return None
    ratios = pd.DataFrame(
        {path.stem.removeprefix(f"{name}-"): _model_over_map(read(path)) for path in paths}
    )
    out = pd.DataFrame(
        {"mean": ratios.mean(axis=1), "min": ratios.min(axis=1), "max": ratios.max(axis=1)}
    )
    out = pd.concat([ratios, out], axis=1)
    out.index.name = "model / tuned map"
    out = out.rename(index={"mean": "mean of the variables"})
    mean_row = out.loc["mean of the variables"]
    means = pd.Series([read(path).loc["mean", "model"] for path in paths])
    verdict = (
        f"over the {len(paths)} refit seeds, the mean NRMSE is {means.mean():.4g} "
        f"({means.min():.4g} to {means.max():.4g}), {mean_row['mean']:.2f} times the "
        f"tuned map's ({mean_row['min']:.2f} to {mean_row['max']:.2f})"
    )
    return out, verdict


def summary(final: pd.DataFrame, ratios: pd.DataFrame) -> pd.DataFrame:
    """The docs' table of one job: the final model, the tuned map and persistence per
    variable, and the model against the map over the refit seeds (mean, range)."""
    final = final.rename(index={"mean": "mean of the variables"})
    out = pd.DataFrame(
        {
            "final model": final["model"].map("{:.4g}".format),
            "tuned map": final["linear"].map("{:.4g}".format),
            "persistence": final["persistence"].map("{:.4g}".format),
            "model / map, seed mean (range)": [
                f"{row['mean']:.3f} ({row['min']:.3f} to {row['max']:.3f})"
                for _, row in ratios.loc[final.index].iterrows()
            ],
        },
        index=final.index,
    )
    out.index.name = "variable"
    return out.replace("nan", "-")


def _model_over_map(table: pd.DataFrame) -> pd.Series:
    return table["model"] / table["linear"]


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
    mixed = mixed_training(folder)
    if not mixed.empty:
        mixed.to_csv(folder / "mixed-training.csv", index=False)
        parts += ["Mixed training, mean test NRMSE:", markdown_table(mixed, index=False)]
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
        if not path.exists():
            continue
        final = read(path)
        table, verdict = per_variable(final)
        parts += [f"{title}: {verdict}.", markdown_table(table, ".4f", missing="-")]
        seeds = over_seeds(folder, name)
        if seeds is not None:
            ratios, seeds_verdict = seeds
            parts += [
                f"Each seed scored alone: {seeds_verdict}.",
                markdown_table(ratios, ".3f", missing="-"),
            ]
            summary(final, ratios).to_csv(folder / f"{name}-summary.csv")
    text = "\n\n".join(parts) + "\n"
    (folder / "sea-conditions.md").write_text(text)
    write_versions(folder / "sea-conditions.md")
    print(text)


if __name__ == "__main__":
    main()
