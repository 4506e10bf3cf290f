"""Does the grid's ladder pick the full grid's best point? Both on one cheap proxy, side by side.

Runs the paper's 24-point grid twice on the same data, one study after the other: every point
trained to the paper's early stopping (patience 20, at most 1000 epochs), and the ladder
(``paper-ladder``: :class:`hpo_nowcast.study.definitions.Ladder`) with the same stopping for its
finalists. The proxy: configs/embedded-20s.yaml, the RNN, every ``--stride``-th training
window, one torch thread per process. The ladder passes when its pick is the full grid's best
point and that point is among its finalists; the top-3 overlap says how many of the full
grid's 3 best are the ladder's 3 best (its finalists, with the default ladder).

Writes benchmarks/results/ladder-validation.csv (one row per point: the full grid's loss,
rank and epochs, the ladder's last rung, its loss and epochs there) and
ladder-validation-summary.csv (the pick, the finalists, the overlap, epochs and seconds of
each). The studies go to a storage in ``--runs`` (default: a temporary folder); given a
folder, a killed run resumes there.

``--ladder-study NAME --ladder-storage URL`` takes the ladder from a study that ran it
already, with the same proxy: ``hpo-nowcast reproduce``'s grid study of the cell, whose
config, budget and seed are the proxy's, so the ladder runs once for both. A study's
seconds, here as there, are those in which any of its trials ran (a resumed run's pauses
left out). ``finalists_equal_full`` checks that it is the proxy's ladder: a finalist trains
as the full grid's point does, to the same loss.

    python benchmarks/ladder_validation.py [--stride 4] [--rung-epochs 20] [--reduction 3]
        [--finalists 3] [--jobs 1] [--runs DIR] [--ladder-study NAME --ladder-storage URL]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import tempfile
import warnings
from pathlib import Path

import optuna
import pandas as pd
import torch
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import load_config
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.study.definitions import BUDGETS, Ladder, load_study_definition
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import default_storage_url
from hpo_nowcast.study.tables import trials_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PARAMS = ["num_layers", "hidden_units", "dropout"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "embedded-20s.yaml"))
    parser.add_argument("--cell", default="rnn")
    parser.add_argument("--stride", type=int, default=4, help="every Nth training window (4)")
    parser.add_argument("--rung-epochs", type=int, default=Ladder().rung_epochs)
    parser.add_argument("--reduction", type=int, default=Ladder().reduction)
    parser.add_argument("--growth", type=int, default=Ladder().growth)
    parser.add_argument("--finalists", type=int, default=Ladder().finalists)
    parser.add_argument("--patience", type=int, default=BUDGETS["paper"].patience)
    parser.add_argument("--max-epochs", type=int, default=BUDGETS["paper"].max_epochs)
    parser.add_argument("--jobs", type=int, default=1, help="worker processes per study (1)")
    parser.add_argument("--runs", help="keep the studies here (resumable); default: temporary")
    parser.add_argument("--out", default=str(RESULTS / "ladder-validation.csv"))
    parser.add_argument(
        "--full-from",
        help="the full grid's losses from an earlier run's ladder-validation CSV (same proxy): "
        "only the ladder runs",
    )
    parser.add_argument("--ladder-study", help="take the ladder from this study (see above)")
    parser.add_argument("--ladder-storage", help="the storage URL of --ladder-study")
    args = parser.parse_args()
    if bool(args.ladder_study) != bool(args.ladder_storage):
        parser.error("--ladder-study and --ladder-storage go together")
    warnings.filterwarnings("ignore")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    torch.set_num_threads(1)

    ladder = Ladder(args.rung_epochs, args.reduction, args.growth, args.finalists)
    paper = dataclasses.replace(
        BUDGETS["paper"],
        name=f"paper-stride{args.stride}-p{args.patience}-e{args.max_epochs}",
        max_epochs=args.max_epochs,
        patience=args.patience,
        train_stride=args.stride,
    )
    studies = {"full": paper, "ladder": dataclasses.replace(paper, ladder=ladder)}
    config = load_config(args.config).replace("model", cell=args.cell, skip="none")
    config = paper.apply(config).replace("training", seed=0, threads=1)
    definition = load_study_definition("paper-grid")
    data = prepare_data(config.data)
    print(
        f"proxy: {Path(args.config).name}, {args.cell.upper()}, {len(data.train)} training "
        f"windows (every {args.stride}th), {len(data.validation)} validation; "
        f"ladder: {ladder.describe(len(definition.grid()))}",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as temporary:
        runs = Path(args.runs or temporary).absolute()
        runs.mkdir(parents=True, exist_ok=True)
        tables, seconds = {}, {}
        if args.full_from:  # the same proxy's full grid, measured before
            earlier = pd.read_csv(args.full_from)
            tables["full"] = earlier.rename(
                columns={"full_val_loss": "val_loss", "full_epochs": "epochs"}
            )[["num_layers", "hidden_units", "dropout", "val_loss", "epochs"]]
            summary_file = Path(args.full_from).with_name(
                Path(args.full_from).stem + "-summary.csv"
            )
            seconds["full"] = float(pd.read_csv(summary_file)["full_seconds"].iloc[0])
            del studies["full"]
        if args.ladder_study:  # the same ladder, run by another command
            ran = optuna.load_study(study_name=args.ladder_study, storage=args.ladder_storage)
            tables["ladder"], seconds["ladder"] = trials_table(ran), busy_seconds(ran)
            del studies["ladder"]
        for label, budget in studies.items():
            rungs = ladder_label(ladder) if label == "ladder" else "all"
            name = f"{args.cell}-grid-{budget.name}-{rungs}"
            plan = StudyPlan(
                name, config, definition, "grid", budget, 0, default_storage_url(runs), runs / name
            )
            study = run_study(plan, data, None, None, progress=False, jobs=args.jobs)
            seconds[label] = busy_seconds(study)  # also right for a run resumed here
            tables[label] = trials_table(study)
            print(f"{label}: {seconds[label]:.0f} s", flush=True)
    points, summary = compare(tables["full"], tables["ladder"], definition.grid())
    summary.update(
        proxy=f"{Path(args.config).stem} {args.cell} train stride {args.stride}",
        patience=args.patience,
        max_epochs=args.max_epochs,
        ladder=ladder_label(ladder),
        full_seconds=round(seconds["full"]),
        ladder_seconds=round(seconds["ladder"]),
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    points.to_csv(out, index=False)
    write_versions(out)
    pd.DataFrame([summary]).to_csv(out.with_name(out.stem + "-summary.csv"), index=False)
    print(points.to_markdown(index=False, floatfmt=".5g"))
    for key, value in summary.items():
        print(f"{key}: {value}")
    print(f"written: {out} and {out.with_name(out.stem + '-summary.csv')}")


def busy_seconds(study: optuna.Study) -> float:
    """Wall seconds during which at least one of the study's trials ran (the union of their
    spans): a run's wall time, without the pauses between the calls that resumed it."""
    spans = sorted(
        (t.datetime_start, t.datetime_complete)
        for t in study.trials
        if t.datetime_start and t.datetime_complete
    )
    total, end = 0.0, None
    for start, complete in spans:
        if end is None or start > end:
            total, end = total + (complete - start).total_seconds(), complete
        elif complete > end:
            total, end = total + (complete - end).total_seconds(), complete
    return total


def ladder_label(ladder: Ladder) -> str:
    return f"r{ladder.rung_epochs}-keep1in{ladder.reduction}-x{ladder.growth}-f{ladder.finalists}"


def compare(
    full: pd.DataFrame, ladder: pd.DataFrame, grid: list[dict]
) -> tuple[pd.DataFrame, dict]:
    """Each point under both, and what the ladder decided against what the full grid says."""
    full = full.assign(point=[_index(grid, row) for _, row in full.iterrows()])
    points = pd.DataFrame(grid).rename_axis("point").reset_index()
    points = points.merge(
        full[["point", "val_loss", "epochs"]].rename(
            columns={"val_loss": "full_val_loss", "epochs": "full_epochs"}
        ),
        on="point",
    )
    points["full_rank"] = points.full_val_loss.rank(method="first").astype(int)
    points = points.merge(
        ladder[["point", "rung", "val_loss", "epochs", "state"]].rename(
            columns={
                "rung": "ladder_rung",
                "val_loss": "ladder_val_loss",
                "epochs": "ladder_epochs",
            }
        ),
        on="point",
    )
    points["finalist"] = points.pop("state") == "COMPLETE"
    # the ladder's order: the last rung reached first, then the loss there (its own ranking)
    order = points.sort_values(["ladder_rung", "ladder_val_loss"], ascending=[False, True])
    points["ladder_rank"] = 0
    points.loc[order.index, "ladder_rank"] = range(1, len(points) + 1)
    best_full = int(points.loc[points.full_rank == 1, "point"].iloc[0])
    pick = int(points.loc[points.ladder_rank == 1, "point"].iloc[0])
    finalists = sorted(points.loc[points.finalist, "point"])
    top_full = set(points.loc[points.full_rank <= 3, "point"])
    top_ladder = set(points.loc[points.ladder_rank <= 3, "point"])
    exact = points[points.finalist]
    summary = {
        "full_best": best_full,
        "ladder_pick": pick,
        "picks_the_full_best": pick == best_full,
        "full_best_among_finalists": best_full in finalists,
        "finalists": " ".join(map(str, finalists)),
        "top3_overlap": len(top_full & top_ladder),
        "finalists_equal_full": bool((exact.ladder_val_loss == exact.full_val_loss).all()),
        "full_epochs": int(points.full_epochs.sum()),
        "ladder_epochs": int(points.ladder_epochs.sum()),
    }
    summary["passes"] = summary["picks_the_full_best"] and summary["full_best_among_finalists"]
    return points, summary


def _index(grid: list[dict], row: pd.Series) -> int:
    return next(i for i, p in enumerate(grid) if all(row[k] == v for k, v in p.items()))


if __name__ == "__main__":
    main()
