"""The paper's experiment, written up: Table 2 of the cells side by side, the grid, the refit,
Figs. 3 to 5 and ``reproduce.md`` (:func:`write_reproduction`), from what
:func:`hpo_nowcast.experiments.reproduce.reproduce` ran (:mod:`~.reproduce_plan`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import optuna
import pandas as pd

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.experiments.reproduce_plan import (
    HORIZONS,
    PAPER_BEST,
    PAPER_TABLE2,
    PARTS,
    Reproduction,
    ReproductionPlan,
    ReproductionRecord,
)
from hpo_nowcast.metrics import normalized_residuals, nrmse, residual_moments
from hpo_nowcast.paths import write_atomically


@dataclass(frozen=True)
class CellResults:
    """One cell's finished part of a reproduction, as tables: what :func:`write_reproduction`
    needs of it. From the runs root (its study and report), or from the small files committed
    under ``benchmarks/results/reproduce-<horizon>/cells/<cell>/`` (:func:`write_cell_part`),
    which a fresh clone has without any run state."""

    record: dict  # the cell's entry of reproduce.json
    grid: pd.DataFrame  # the grid's trials table
    refit: pd.DataFrame  # refit_rows of the winner
    nrmse: Path  # the evaluated model's nrmse.csv
    forecasts: dict | None = None  # forecasts.npz, for the figures; None from committed files


CELL_FILES = ("record.json", "grid.csv", "refit.csv", "nrmse.csv")


def cell_part_folder(results: Path, horizon: str, cell: str) -> Path:
    return Path(results) / f"reproduce-{horizon}" / "cells" / cell


def local_cell(entry: dict, storage, store) -> CellResults:
    """A cell's results from the runs root: its grid study and its evaluation's report
    (``store``: the command's artifact store, where its refit record is)."""
    from hpo_nowcast.study.lookups import refit_record
    from hpo_nowcast.study.refit_record import refit_rows
    from hpo_nowcast.study.tables import trials_table

    study = optuna.load_study(study_name=entry["study"], storage=storage)
    report = Path(entry["evaluated"]["report"])
    return CellResults(
        record=entry,
        grid=trials_table(study),
        refit=refit_rows(refit_record(study, store)),
        nrmse=report / "nrmse.csv",
        forecasts=np.load(report / "forecasts.npz"),
    )


def write_cell_part(cell: CellResults, folder: Path) -> Path:
    """Commit-sized files of a finished cell (tables only, no run state): a later call, or a
    fresh clone, takes the cell from them instead of running it again."""
    folder.mkdir(parents=True, exist_ok=True)
    cell.grid.to_csv(folder / "grid.csv", index=False)
    cell.refit.to_csv(folder / "refit.csv", index=False)
    shutil.copy2(cell.nrmse, folder / "nrmse.csv")
    write_atomically(folder / "record.json", json.dumps(cell.record, indent=1) + "\n")
    return folder


def read_cell_part(folder: Path, study: str) -> CellResults | None:
    """A committed cell part of the study ``study``; None where there is none (or it is of
    another study, that is of other settings)."""
    if not all((folder / name).is_file() for name in CELL_FILES):
        return None
    try:
        record = json.loads((folder / "record.json").read_text())
    except json.JSONDecodeError:
        raise NowcastError(
            f"{folder / 'record.json'}: damaged (not valid JSON); restore it from git, or "
            "delete the folder to run that cell again"
        ) from None
    if record.get("study") != study or "evaluated" not in record:
        return None
    return CellResults(
        record=record,
        grid=pd.read_csv(folder / "grid.csv"),
        refit=pd.read_csv(folder / "refit.csv"),
        nrmse=folder / "nrmse.csv",
    )


def write_reproduction(
    plan: ReproductionPlan,
    record: ReproductionRecord,
    parts: dict[str, CellResults],
    folder: Path,
    results: Path | None,
) -> Reproduction:
    """Tables, figures and ``reproduce.md`` from the cells' results. The figures need every
    cell's forecasts: where a cell was taken from committed files, the committed figures
    stay as they are."""
    from hpo_nowcast.evaluation.figures import variable_units

    folder.mkdir(parents=True, exist_ok=True)
    grids, refits = [], []
    for cell in plan.cells:
        entry, part = record.cells[cell], parts[cell]
        grid = part.grid
        grids.append(grid.assign(cell=cell, winner=grid.trial == entry["evaluated"]["trial"]))
        refits.append(part.refit.assign(cell=cell))
    table2 = combined_table2({cell: parts[cell].nrmse for cell in plan.cells})
    versus = versus_paper(table2)
    grid = pd.concat(grids, ignore_index=True)
    grid = grid[["cell", *[c for c in grid.columns if c != "cell"]]]
    refit = pd.concat(refits, ignore_index=True)
    refit = refit[["cell", *[c for c in refit.columns if c != "cell"]]]
    cells = cell_summary(plan, record, table2=table2, refit=refit)
    files = [folder / name for name in ("table2.csv", "table2-vs-paper.csv", "grid.csv")]
    cells.to_csv(folder / "cells.csv", index=False, float_format="%.4g")
    files.append(folder / "cells.csv")
    flat = table2.copy()
    flat.columns = [f"{part} {label}" for part, label in flat.columns]  # as the README shows
    flat.to_csv(files[0], float_format="%.4g", index_label="variable")
    versus.to_csv(files[1], float_format="%.4g", index_label="variable")
    grid.to_csv(files[2], index=False, float_format="%.5g")
    files.append(folder / "refit.csv")
    refit.to_csv(files[-1], index=False, float_format="%.5g")
    if all(parts[cell].forecasts is not None for cell in plan.cells):
        forecasts = {cell: parts[cell].forecasts for cell in plan.cells}
        rate_hz, units = plan.config.data.rate_hz, variable_units(plan.config.data)
        files += [
            plot_residual_stats(forecasts, folder / "fig3-residual-stats.png"),
            plot_residual_pdfs(forecasts, folder / "fig4-residual-pdfs.png"),
            plot_examples(forecasts, rate_hz, folder / "fig5-examples.png", units=units),
        ]
    report = folder / "reproduce.md"
    report.write_text(
        _markdown(plan, record, table2=table2, versus=versus, grid=grid, refit=refit, summary=cells)
    )
    files.append(report)
    copied = None
    if results is not None:
        copied = Path(results) / f"reproduce-{plan.horizon}"
        copied.mkdir(parents=True, exist_ok=True)
        for path in [*files, folder / "reproduce.json"]:
            shutil.copy2(path, copied / path.name)
    return Reproduction(
        plan=plan,
        record=record,
        table2=table2,
        versus_paper=versus,
        grid=grid,
        refit=refit,
        cells=cells,
        report=report,
        results=copied,
        files=files,
    )


def combined_table2(nrmse_files: dict[str, Path]) -> pd.DataFrame:
    """The cells' ``nrmse.csv`` (train and test, model and baselines) as one Table 2: the
    cells side by side, then persistence and the tuned linear map (the same for every cell:
    one data set)."""
    frames = {cell: pd.read_csv(p, header=[0, 1], index_col=0) for cell, p in nrmse_files.items()}
    columns = {}
    baselines = ("persistence", "linear")
    for part in ("train", "test"):
        for cell, frame in frames.items():
            model = [c for c in frame.columns if c[0] == part and c[1] not in baselines]
            columns[(part, cell.upper())] = frame[model[0]]
        first = next(iter(frames.values()))
        for name in baselines:
            columns[(part, name)] = first[(part, name)]
    table = pd.DataFrame(columns)
    table.columns = pd.MultiIndex.from_tuples(table.columns)
    return table


def cell_summary(
    plan: ReproductionPlan, record: ReproductionRecord, table2: pd.DataFrame, refit: pd.DataFrame
) -> pd.DataFrame:
    """One row per cell: its grid's winner next to the paper's best, its test NRMSE mean next
    to the paper's and to the baselines', its refit seeds' spread, and its wall time (each
    part's seconds and the hours in all, summed over resumed calls)."""
    mean = table2.loc["mean"]
    paper_best = _point(PAPER_BEST)
    model = dataclasses.asdict(plan.config.model)  # a grid without an axis keeps its value
    rows = []
    for cell in plan.cells:
        ours = float(mean[("test", cell.upper())])
        paper = PAPER_TABLE2["mean"][3 + ("rnn", "gru", "lstm").index(cell)]
        seeds = refit.loc[refit.cell == cell, "test_nrmse_mean"]
        rows.append(
            {
                "cell": cell.upper(),
                "best point": _point(model | record.cells[cell]["evaluated"]["params"]),
                "paper's best": paper_best,
                "test NRMSE mean": ours,
                "paper's": paper,
                "to the paper's": ours / paper,
                "to persistence": ours / float(mean[("test", "persistence")]),
                "to the tuned linear map": ours / float(mean[("test", "linear")]),
                "refit seeds' test means": f"{seeds.min():.4f} to {seeds.max():.4f}",
                **{f"{part} s": record.cells[cell]["seconds"].get(part, 0.0) for part in PARTS},
                "hours": record.seconds(cell) / 3600,
            }
        )
    return pd.DataFrame(rows)


def _point(params: dict) -> str:
    return f"{params['num_layers']} x {params['hidden_units']}, dropout {params['dropout']:g}"


def versus_paper(table2: pd.DataFrame) -> pd.DataFrame:
    """Test NRMSE per variable: ours per cell next to the paper's, and their ratio."""
    rows = {}
    for variable in table2.index:
        row = {}
        for i, cell in enumerate(("RNN", "GRU", "LSTM")):
            if ("test", cell) not in table2:
                continue
            ours = float(table2.loc[variable, ("test", cell)])
            paper = PAPER_TABLE2.get(variable, (math.nan,) * 6)[3 + i]
            row |= {f"{cell} ours": ours, f"{cell} paper": paper, f"{cell} ratio": ours / paper}
        row["persistence"] = float(table2.loc[variable, ("test", "persistence")])
        row["linear"] = float(table2.loc[variable, ("test", "linear")])
        rows[variable] = row
    return pd.DataFrame(rows).T


def _test(forecast) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return forecast["test_truth"], forecast["test_mean"], forecast["test_std"]


def plot_residual_stats(forecasts: dict, path: Path) -> Path:
    """Fig. 3: test NRMSE and the residuals' mean, variance, skewness and kurtosis."""
    from hpo_nowcast.evaluation.figures import STATISTIC_LABELS, pyplot, save_figure

    plt = pyplot()
    figure, axes = plt.subplots(1, 5, figsize=(20, 3.8))
    variables = [str(v) for v in next(iter(forecasts.values()))["targets"]]
    position = np.arange(len(variables))
    width = 0.8 / len(forecasts)
    for k, (cell, forecast) in enumerate(forecasts.items()):
        truth, mean, _ = _test(forecast)
        stats = {"NRMSE": nrmse(truth, mean)}
        stats |= residual_moments(normalized_residuals(truth, mean))
        for axis, (name, values) in zip(axes, stats.items(), strict=True):
            axis.bar(position + (k - (len(forecasts) - 1) / 2) * width, values, width, label=cell)
            axis.set_title(name + (" (Gaussian: 3)" if name == "kurtosis" else ""))
            axis.set_ylabel(STATISTIC_LABELS[name])
    for axis in axes:
        axis.set_xticks(position, variables, rotation=60)
        axis.grid(True, axis="y", alpha=0.3)
    axes[0].legend()
    figure.suptitle("Test NRMSE and residual statistics, r = (y - f) / (2 sigma) (Fig. 3)")
    return save_figure(plt, figure, path)


def plot_residual_pdfs(forecasts: dict, path: Path, points: int = 20000) -> Path:
    """Fig. 4: the test residuals' PDFs by kernel density, the cells together."""
    from hpo_nowcast.evaluation.figures import panel_columns, panel_grid, pyplot, save_figure
    from hpo_nowcast.evaluation.report import label_residual_pdf, plot_kde

    plt = pyplot()
    variables = [str(v) for v in next(iter(forecasts.values()))["targets"]]
    figure, axes = panel_grid(plt, len(variables))
    rng = np.random.default_rng(0)
    for i, (axis, variable) in enumerate(zip(axes, variables, strict=False)):
        for cell, forecast in forecasts.items():
            truth, mean, _ = _test(forecast)
            plot_kde(
                axis, normalized_residuals(truth, mean)[..., i], rng, points=points, label=cell
            )
        label_residual_pdf(axis, variable, i, columns=panel_columns(len(variables)))
    axes[0].legend(fontsize=8)
    figure.suptitle("Test residual PDFs (kernel density), r = (y - f) / (2 sigma) (Fig. 4)")
    return save_figure(plt, figure, path)


def plot_examples(
    forecasts: dict, rate_hz: float, path: Path, units: dict[str, str] | None = None
) -> Path:
    """Fig. 5: one test window (the same for every cell), each cell's mean and calibrated
    band mean +- 2 sigma, and the truth, against the time ahead (s); each panel's y axis is
    its variable with its unit (``units``: variable -> unit; none: the bare name)."""
    from hpo_nowcast.evaluation.figures import axis_label, panel_grid, pyplot, save_figure

    plt = pyplot()
    first = next(iter(forecasts.values()))
    variables = [str(v) for v in first["targets"]]
    window = int(np.argmax(first["test_truth"].std(axis=1).sum(axis=1)))  # the liveliest
    steps = first["test_truth"].shape[1]
    future = (np.arange(steps) + 1) / rate_hz
    figure, axes = panel_grid(plt, len(variables))
    for i, (axis, variable) in enumerate(zip(axes, variables, strict=False)):
        for k, (cell, forecast) in enumerate(forecasts.items()):
            _, mean, std = _test(forecast)
            std = std * np.sqrt(forecast["variance_scale"])  # calibrated on validation
            color = f"C{k}"
            axis.fill_between(
                future,
                mean[window, :, i] - 2 * std[window, :, i],
                mean[window, :, i] + 2 * std[window, :, i],
                color=color,
                alpha=0.15,
            )
            axis.plot(future, mean[window, :, i], color=color, label=cell)
        axis.plot(future, first["test_truth"][window, :, i], color="black", label="truth")
        axis.set_title(variable)
        axis.set_xlabel("time ahead (s)")
        axis.set_ylabel(axis_label(variable, units))
        axis.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.suptitle(f"Test window {window}: MC mean and calibrated band +-2 sigma (Fig. 5)")
    return save_figure(plt, figure, path)


def _markdown(plan, record, table2, versus, grid, refit, summary) -> str:
    from hpo_nowcast.tables import markdown_table as markdown

    horizon = HORIZONS[plan.horizon]
    lines = [
        f"# The paper's experiment at the {plan.horizon} s horizon",
        "",
        f"Data: {horizon.about}. Grid: {len(grid) // len(plan.cells)} points per cell, "
        f"{plan.budget.describe()}. The winner refit with {plan.seeds} seeds (seed 0 is the "
        f"winning finalist itself), the refit seed with the lowest validation loss evaluated "
        f"with {plan.evaluation.samples} MC-dropout realizations.",
        "",
        "| cell | grid study | best point | grid s | refit s | evaluate s | all s |",
        "|---|---|---|---|---|---|---|",
    ]
    for cell in plan.cells:
        entry = record.cells[cell]
        point = ", ".join(f"{k} {v:g}" for k, v in entry["evaluated"]["params"].items())
        spent = entry["seconds"]
        lines.append(
            f"| {cell.upper()} | `{entry['study']}` | {point} | "
            + " | ".join(f"{spent.get(p, 0):.0f}" for p in PARTS)
            + f" | {record.seconds(cell):.0f} |"
        )
    lines += [
        "",
        f"All cells: {record.seconds() / 3600:.2f} h on this machine, summed over resumed calls.",
        "",
        "## Table 2: NRMSE, training and test",
        "",
        markdown(table2),
        "",
        "Each cell's test mean against the paper's and the baselines' (`cells.csv`):",
        "",
        markdown(summary.set_index("cell"), ".4g"),
        "",
        "## Test NRMSE against the paper's",
        "",
        markdown(versus.astype(float), ".4f"),
        "",
        "## The grid, each point at its last rung",
        "",
        markdown(grid.set_index("cell"), ".5f"),
        "",
        "## The refit",
        "",
        markdown(refit.set_index("cell"), ".5f"),
        "",
        "![Fig. 3](fig3-residual-stats.png)",
        "",
        "![Fig. 4](fig4-residual-pdfs.png)",
        "",
        "![Fig. 5](fig5-examples.png)",
        "",
    ]
    return "\n".join(lines)
