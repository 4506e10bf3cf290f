"""The paper's experiment in full: its grid for each cell, the winner refit, evaluated.

:func:`reproduce` runs, per cell, the paper's 24-point grid at the multi-fidelity paper
budget (the ladder of :mod:`hpo_nowcast.ladder`; its finalists train to the paper's early
stopping), refits the winner with ``seeds`` seeds (:func:`hpo_nowcast.refit.refit_study`;
seed 0 is the finalist's own training, not trained twice) and evaluates the refit model with
200 MC-dropout realizations (:func:`hpo_nowcast.study_evaluation.evaluate_study`). Then it
writes, under ``<runs root>/reproduce-<horizon>/``:

- ``table2.csv``: the paper's Table 2, train and test NRMSE per variable, the cells side by
  side with persistence and the tuned linear map; ``table2-vs-paper.csv``: test next to the
  paper's published values;
- ``grid.csv``: every cell's 24 points, each at the last rung it reached; ``refit.csv``;
- ``fig3-residual-stats.png``, ``fig4-residual-pdfs.png``, ``fig5-examples.png``: the
  paper's Figs. 3 to 5, the cells together;
- ``reproduce.md``, which ties them together, with the wall time of every part;

and copies them to ``benchmarks/results/reproduce-<horizon>/`` for committing. Every part
resumes: the grid from its trials in the storage, the refit from its record, and
``reproduce.json`` says which evaluations are done and how long each part took, summed over
the calls that resumed it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
from tqdm import tqdm

from hpo_nowcast.config import CELLS, RunConfig, config_from_dict
from hpo_nowcast.errors import ConfigError, NowcastError
from hpo_nowcast.metrics import normalized_residuals, nrmse, residual_moments
from hpo_nowcast.paths import RESULTS, ReportPaths, RunPaths, write_atomically
from hpo_nowcast.search import BUDGETS, Budget
from hpo_nowcast.study_evaluation import (
    EvaluationOptions,
    evaluate_study,
    final_trial,
    model_source,
)

#: Whole runs, 6 train, 1 validates, 1 tests: the split the 20 s windows need.
RUNS_SPLIT = {
    "mode": "runs",
    "train_runs": [1, 2, 3, 4, 5, 6],
    "validation_runs": [7],
    "test_runs": [8],
}


@dataclass(frozen=True)
class Horizon:
    """A reproduction's data: overrides of the default data config, and a name for studies."""

    name: str
    data: dict
    label: str  # in the grid studies' names, e.g. gru-grid-paper-ladder-20s
    about: str

    def config(self) -> RunConfig:
        return config_from_dict({"data": self.data}, f"horizon {self.name}")


HORIZONS = {
    "3.5": Horizon(
        "3.5",
        {},
        "",
        "the paper's windows, 25 -> 30 steps at 8.6 Hz (2.9 s observed, 3.5 s predicted); "
        "every run split chronologically, 70 / 24 / 6 %",
    ),
    "3.5-runs": Horizon(
        "3.5-runs",
        {"split": RUNS_SPLIT},
        "runs",
        "the paper's windows (3.5 s predicted) on whole runs, 6 train / 1 validates / 1 "
        "tests: the 20 s horizon's split, so the two compare",
    ),
    "20": Horizon(
        "20",
        # 129.2 Hz / 90, as configs/embedded-20s.yaml writes it
        {"rate_hz": 1.435555556, "encoder_steps": 25, "decoder_steps": 30, "split": RUNS_SPLIT},
        "20s",
        "the paper's stated horizon: 25 -> 30 steps at 1.44 Hz (17.4 s observed, 20.9 s "
        "predicted), on whole runs, 6 train / 1 validates / 1 tests",
    ),
}

#: The paper's Table 2 (NRMSE): variable -> (train RNN, GRU, LSTM, test RNN, GRU, LSTM).
PAPER_TABLE2 = {
    "wave": (0.079, 0.057, 0.052, 0.186, 0.175, 0.191),
    "surge": (0.008, 0.005, 0.005, 0.028, 0.022, 0.029),
    "sway": (0.022, 0.012, 0.011, 0.059, 0.075, 0.115),
    "heave": (0.086, 0.050, 0.049, 0.140, 0.132, 0.140),
    "roll": (0.017, 0.010, 0.009, 0.026, 0.025, 0.026),
    "pitch": (0.062, 0.036, 0.035, 0.121, 0.105, 0.102),
    "yaw": (0.046, 0.031, 0.028, 0.146, 0.135, 0.151),
    "rudder": (0.024, 0.016, 0.014, 0.037, 0.033, 0.036),
    "ip3": (0.068, 0.041, 0.038, 0.111, 0.106, 0.121),
    "ip5": (0.100, 0.062, 0.057, 0.156, 0.146, 0.154),
    "mean": (0.051, 0.032, 0.030, 0.101, 0.095, 0.107),
}
PAPER_BEST = {"num_layers": 1, "hidden_units": 100, "dropout": 0.2}  # for every cell
PARTS = ("grid", "refit", "evaluate")


@dataclass(frozen=True)
class ReproductionPlan:
    """What :func:`reproduce` runs; :func:`plan_reproduction` fills in the paper's settings."""

    horizon: str
    config: RunConfig
    cells: tuple[str, ...] = CELLS
    budget: Budget = BUDGETS["paper-ladder"]
    grid: str | Path = "paper-grid"  # packaged grid definition, or a YAML file
    label: str = ""  # in the studies' names
    seeds: int = 3
    evaluation: EvaluationOptions = EvaluationOptions()
    jobs: int = 1  # worker processes for the grid's rungs and the refit's seeds

    @property
    def refit_budget(self) -> Budget:
        """The finalists' own settings (the budget without its rungs): refit's seed 0 is then
        the winning finalist itself."""
        return dataclasses.replace(
            self.budget, ladder=None, name=self.budget.name.split("-ladder")[0]
        )

    def study_plan(self, cell: str, paths: RunPaths):
        from hpo_nowcast.study import plan_study

        return plan_study(
            self.config,
            cell,
            sampler="grid",
            budget=self.budget,
            space=self.grid,
            paths=paths,
            data_label=self.label,
        )

    def steps(self) -> int:
        """The progress bar's steps per cell: the ladder's trials, the refits, the evaluation."""
        from hpo_nowcast.search import definition_file, load_study_definition

        points = len(load_study_definition(definition_file(self.grid)).grid())
        return sum(self.budget.ladder.sizes(points)) + self.seeds + 1


def plan_reproduction(
    horizon: str = "3.5",
    cells: tuple[str, ...] = CELLS,
    config: RunConfig | None = None,
    train_stride: int = 1,
    rung_epochs: int | None = None,
    accelerator: str | None = None,
    **settings,
) -> ReproductionPlan:
    """The paper's experiment at ``horizon`` (a key of :data:`HORIZONS`); ``config`` replaces
    the horizon's data config (what a user's own records would need). ``train_stride``: every
    Nth training window for the grid and the refit alike (``benchmarks/train_stride.py``
    measures what it costs); its studies and refit are then named for it (``-stride4``).
    ``rung_epochs``: the ladder's rung 0 (default 40, validated on the 20 s windows; a horizon
    with more windows per epoch may take fewer, ``benchmarks/ladder_validation.py`` says
    whether they still pick the full grid's best); its studies are named for it (``-r4``).
    ``accelerator``: where the grid, the refit and the MC realizations run (the config's,
    ``cpu``, by default); it names no study, as it changes where they run, not what."""
    if horizon not in HORIZONS:
        raise ConfigError(f"horizon {horizon!r}: one of {', '.join(HORIZONS)}")
    unknown = set(cells) - set(CELLS)
    if unknown or not cells:
        raise ConfigError(f"cells {sorted(unknown)}: choose among {', '.join(CELLS)}")
    chosen = HORIZONS[horizon]
    if train_stride < 1:
        raise ConfigError(f"train_stride {train_stride}: at least 1")
    paper = BUDGETS["paper-ladder"]
    ladder = paper.ladder
    if rung_epochs is not None and rung_epochs != ladder.rung_epochs:
        ladder = dataclasses.replace(ladder, rung_epochs=rung_epochs)
    if (train_stride > 1 or ladder != paper.ladder) and "budget" not in settings:
        stride = f"-stride{train_stride}" if train_stride > 1 else ""
        rungs = f"-r{ladder.rung_epochs}" if ladder != paper.ladder else ""
        settings["budget"] = dataclasses.replace(
            paper, name=f"paper{stride}-ladder{rungs}", train_stride=train_stride, ladder=ladder
        )
    config = config or chosen.config()
    if accelerator is not None:
        config = config.replace("training", accelerator=accelerator)
        evaluation = settings.get("evaluation", EvaluationOptions())
        settings["evaluation"] = dataclasses.replace(evaluation, accelerator=accelerator)
    return ReproductionPlan(horizon, config, tuple(cells), label=chosen.label, **settings)


@dataclass
class ReproductionRecord:
    """``reproduce.json``: per cell, its grid study, evaluated model, and seconds per part."""

    horizon: str
    cells: dict[str, dict] = field(default_factory=dict)

    def cell(self, cell: str, study: str) -> dict:
        entry = self.cells.setdefault(cell, {"study": study, "seconds": {}})
        if entry["study"] != study:
            raise NowcastError(
                f"reproduce-{self.horizon}: {cell} was reproduced by study '{entry['study']}', "
                f"not '{study}'; delete its reproduce.json to start over"
            )
        return entry

    def add_seconds(self, cell: str, part: str, seconds: float) -> None:
        spent = self.cells[cell]["seconds"]
        spent[part] = round(spent.get(part, 0.0) + seconds, 1)

    def seconds(self, cell: str | None = None) -> float:
        cells = [cell] if cell else list(self.cells)
        return sum(sum(self.cells[c]["seconds"].values()) for c in cells)

    def save(self, path: Path) -> None:
        write_atomically(path, json.dumps(dataclasses.asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path, horizon: str) -> ReproductionRecord:
        return cls(**json.loads(path.read_text())) if path.is_file() else cls(horizon)


@dataclass
class Reproduction:
    """What :func:`reproduce` returns."""

    plan: ReproductionPlan
    record: ReproductionRecord
    table2: pd.DataFrame
    versus_paper: pd.DataFrame
    grid: pd.DataFrame
    refit: pd.DataFrame
    cells: pd.DataFrame  # one row per cell: winner, test mean and its ratios, hours
    report: Path
    results: Path | None  # the copy for committing
    files: list[Path]


@dataclass
class _Run:
    """What the parts of one :func:`reproduce` call share."""

    plan: ReproductionPlan
    paths: RunPaths
    storage: optuna.storages.BaseStorage
    record: ReproductionRecord
    record_path: Path
    bar: tqdm
    data: object = None  # the prepared data, once a grid needs them (one data set)

    def save(self) -> None:
        self.record.save(self.record_path)

    def timed(self, cell: str, part: str, started: float) -> None:
        self.record.add_seconds(cell, part, time.perf_counter() - started)
        self.save()

    def show(self, cell: str, study_plan, what: str) -> None:
        self.bar.n = _done_steps(self.plan, study_plan, self.storage, record=self.record, upto=cell)
        self.bar.set_description(f"reproduce {self.plan.horizon}: {cell} {what}")


def reproduce(
    plan: ReproductionPlan,
    paths: RunPaths | None = None,
    results: Path | None = RESULTS,
    progress: bool = True,
    announce: Callable[[str], None] = print,
) -> Reproduction:
    """Run (or resume) the reproduction of ``plan``; ``results``: where the tables and figures
    are copied for committing (None: no copy)."""
    from hpo_nowcast.study import open_storage

    paths = paths or RunPaths.resolve()
    folder = paths.reproduction(plan.horizon)
    record = ReproductionRecord.load(folder / "reproduce.json", plan.horizon)
    storage = open_storage(paths.create_storage())
    total = plan.steps() * len(plan.cells)
    with tqdm(total=total, desc=f"reproduce {plan.horizon}", disable=not progress) as bar:
        run = _Run(plan, paths, storage, record, folder / "reproduce.json", bar)
        for cell in plan.cells:
            study_plan = plan.study_plan(cell, paths)
            record.cell(cell, study_plan.name)
            run.save()
            study = _grid(run, cell, study_plan)
            _refit(run, cell, study_plan, study=study)
            trial = _evaluate(run, cell, study_plan)
            run.show(cell, study_plan, "done")
            announce(
                f"{cell}: study {study_plan.name}, trial {trial.number} {trial.params}; "
                f"{record.seconds(cell):.0f} s in all"
            )
    return write_reproduction(
        plan=plan, record=record, storage=storage, paths=paths, folder=folder, results=results
    )


def _grid(run: _Run, cell: str, study_plan) -> optuna.Study:
    """The cell's grid study, its ladder run (or resumed) to the end."""
    from hpo_nowcast.study import ladder_progress, run_study
    from hpo_nowcast.windows import prepare_data

    study = _existing(study_plan.name, run.storage)
    if study is not None and ladder_progress(study, study_plan).finished:
        return study
    run.show(cell, study_plan, "grid")
    run.data = run.data or prepare_data(study_plan.config.data)
    started = time.perf_counter()
    count = functools.partial(_done_steps, run.plan, study_plan, run.storage, run.record, cell)
    try:
        with _Watch(run.bar, count):
            run_study(
                study_plan,
                run.data,
                n_trials=None,
                timeout=None,
                progress=False,
                jobs=run.plan.jobs,
            )
    finally:  # an interrupted call's seconds count too: the run is the sum of its calls
        run.timed(cell, "grid", started)
    study = optuna.load_study(study_name=study_plan.name, storage=run.storage)
    if not ladder_progress(study, study_plan).finished:
        raise NowcastError(
            f"{study_plan.name}: the grid's last rung runs elsewhere; run reproduce again "
            "once it is done"
        )
    return study


def _refit(run: _Run, cell: str, study_plan, study: optuna.Study) -> None:
    """The winner refit with the plan's seeds, ``--jobs`` of them training at once."""
    from hpo_nowcast.refit import refit_study

    run.show(cell, study_plan, "refit")
    started = time.perf_counter()
    count = functools.partial(_done_steps, run.plan, study_plan, run.storage, run.record, cell)
    try:
        with _Watch(run.bar, count):
            refit = refit_study(
                study,
                top=1,
                seeds=run.plan.seeds,
                budget=run.plan.refit_budget,
                progress=False,
                paths=study_plan.paths,
                accelerator=run.plan.config.training.accelerator,
                jobs=run.plan.jobs,
            )
    except BaseException:  # an interrupted call's seconds count too, as the grid's do
        run.timed(cell, "refit", started)
        raise
    if refit.trained:
        run.timed(cell, "refit", started)
    run.bar.n = count()
    run.bar.refresh()


def _evaluate(run: _Run, cell: str, study_plan) -> optuna.trial.FrozenTrial:
    """The refit model evaluated with the plan's MC realizations, unless already done."""
    study = optuna.load_study(study_name=study_plan.name, storage=run.storage)
    trial = final_trial(study)
    source, _ = model_source(study, trial)
    entry = run.record.cells[cell]
    done = {"source": str(source), "samples": run.plan.evaluation.samples}
    previous = entry.get("evaluated", {})
    if {key: previous.get(key) for key in done} == done and _report_complete(previous):
        return trial
    run.show(cell, study_plan, "evaluate")
    started = time.perf_counter()
    evaluation = evaluate_study(
        study=study,
        storage=run.storage,
        paths=run.paths,
        trials=[trial],
        options=run.plan.evaluation,
        command=f"hpo-nowcast reproduce --horizon {run.plan.horizon}",
        progress=False,
        announce=lambda line: None,
    )
    report = ReportPaths(evaluation.report.parent).trial(trial.number)
    entry["evaluated"] = {
        **done,
        "trial": trial.number,
        "params": trial.params,
        "report": str(report),
    }
    run.timed(cell, "evaluate", started)
    run.bar.update()
    return trial


def _report_complete(evaluated: dict) -> bool:
    """Whether the recorded report still holds what the tables and figures read (a carried
    or pruned runs root may have dropped it; then the model is evaluated again)."""
    report = Path(evaluated.get("report", ""))
    return all((report / name).is_file() for name in ("nrmse.csv", "forecasts.npz"))


def _existing(name: str, storage) -> optuna.Study | None:
    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return None


def _done_steps(plan, study_plan, storage, record: ReproductionRecord, upto: str) -> int:
    """Steps done: all of the cells before ``upto``, and what ``upto`` has done so far."""
    from hpo_nowcast.refit import refit_record
    from hpo_nowcast.study import rungs_done

    per_cell = plan.steps()
    before = plan.cells.index(upto) * per_cell
    study = _existing(study_plan.name, storage)
    if study is None:
        return before
    refits = refit_record(study)
    done = min(rungs_done(study), per_cell - plan.seeds - 1)
    done += min(len(refits.runs), plan.seeds) if refits else 0
    done += "evaluated" in record.cells.get(upto, {})
    return before + done


class _Watch:
    """Moves the bar to ``count()`` every few seconds while a block runs (the grid's trials
    may run in worker processes, which cannot move it themselves)."""

    def __init__(self, bar: tqdm, count: Callable[[], int], every_s: float = 5.0) -> None:
        self.bar, self.count, self.every_s = bar, count, every_s
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(self.every_s):
            try:
                self.bar.n = self.count()
                self.bar.refresh()
            except Exception:  # a busy storage: try again at the next tick
                pass

    def __enter__(self) -> _Watch:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def write_reproduction(
    plan: ReproductionPlan,
    record: ReproductionRecord,
    storage,
    paths: RunPaths,
    folder: Path,
    results: Path | None,
) -> Reproduction:
    """Tables, figures and ``reproduce.md`` from the cells' studies and evaluations."""
    from hpo_nowcast.refit import refit_record, refit_rows
    from hpo_nowcast.report import variable_units
    from hpo_nowcast.study import trials_table

    folder.mkdir(parents=True, exist_ok=True)
    reports, grids, refits, studies = {}, [], [], {}
    for cell in plan.cells:
        entry = record.cells[cell]
        study = optuna.load_study(study_name=entry["study"], storage=storage)
        studies[cell] = study
        reports[cell] = Path(entry["evaluated"]["report"])
        grid = trials_table(study)
        grids.append(grid.assign(cell=cell, winner=grid.trial == entry["evaluated"]["trial"]))
        rows = refit_rows(refit_record(study)).assign(cell=cell)
        refits.append(rows)
    table2 = combined_table2({cell: reports[cell] / "nrmse.csv" for cell in plan.cells})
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
    forecasts = {cell: np.load(reports[cell] / "forecasts.npz") for cell in plan.cells}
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
    from hpo_nowcast.report import STATISTIC_LABELS, _pyplot, _save

    plt = _pyplot()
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
    return _save(plt, figure, path)


def plot_residual_pdfs(forecasts: dict, path: Path, points: int = 20000) -> Path:
    """Fig. 4: the test residuals' PDFs by kernel density, the cells together."""
    from hpo_nowcast.report import _columns, _grid, _pyplot, _save, label_residual_pdf, plot_kde

    plt = _pyplot()
    variables = [str(v) for v in next(iter(forecasts.values()))["targets"]]
    figure, axes = _grid(plt, len(variables))
    rng = np.random.default_rng(0)
    for i, (axis, variable) in enumerate(zip(axes, variables, strict=False)):
        for cell, forecast in forecasts.items():
            truth, mean, _ = _test(forecast)
            plot_kde(
                axis, normalized_residuals(truth, mean)[..., i], rng, points=points, label=cell
            )
        label_residual_pdf(axis, variable, i, columns=_columns(len(variables)))
    axes[0].legend(fontsize=8)
    figure.suptitle("Test residual PDFs (kernel density), r = (y - f) / (2 sigma) (Fig. 4)")
    return _save(plt, figure, path)


def plot_examples(
    forecasts: dict, rate_hz: float, path: Path, units: dict[str, str] | None = None
) -> Path:
    """Fig. 5: one test window (the same for every cell), each cell's mean and calibrated
    band mean +- 2 sigma, and the truth, against the time ahead (s); each panel's y axis is
    its variable with its unit (``units``: variable -> unit; none: the bare name)."""
    from hpo_nowcast.report import _grid, _pyplot, _save, axis_label

    plt = _pyplot()
    first = next(iter(forecasts.values()))
    variables = [str(v) for v in first["targets"]]
    window = int(np.argmax(first["test_truth"].std(axis=1).sum(axis=1)))  # the liveliest
    steps = first["test_truth"].shape[1]
    future = (np.arange(steps) + 1) / rate_hz
    figure, axes = _grid(plt, len(variables))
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
    return _save(plt, figure, path)


def _markdown(plan, record, table2, versus, grid, refit, summary) -> str:
    from hpo_nowcast.report import markdown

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
