"""The paper's experiment in full: its grid for each cell, the winner refit, evaluated.

:func:`reproduce` runs, per cell, the paper's 24-point grid at the multi-fidelity paper
budget (the ladder of :mod:`hpo_nowcast.study.ladder`; its finalists train to the paper's early
stopping), refits the winner with ``seeds`` seeds (:func:`hpo_nowcast.study.refit.refit_study`;
seed 0 is the finalist's own training, not trained twice) and evaluates the refit model with
200 MC-dropout realizations (:func:`hpo_nowcast.study.evaluate.evaluate_study`). Then it
writes, under ``<runs root>/reproduce-<horizon>/``:

- ``table2.csv``: the paper's Table 2, train and test NRMSE per variable, the cells side by
  side with persistence and the tuned linear map; ``table2-vs-paper.csv``: test next to the
  paper's published values;
- ``grid.csv``: every cell's 24 points, each at the last rung it reached; ``refit.csv``;
- ``fig3-residual-stats.png``, ``fig4-residual-pdfs.png``, ``fig5-examples.png``: the
  paper's Figs. 3 to 5, the cells together;
- ``reproduce.md``, which ties them together, with the wall time of every part
  (:mod:`hpo_nowcast.experiments.reproduce_report`);

and copies them to ``benchmarks/results/reproduce-<horizon>/`` for committing. Every part
resumes: the grid from its trials in the storage, the refit from its record, and
``reproduce.json`` says which evaluations are done and how long each part took, summed over
the calls that resumed it. Each finished cell is also written as small tables under
``reproduce-<horizon>/cells/<cell>/`` of the results; a later call whose runs root holds
nothing of that cell (a fresh clone of the repository, say) takes it from there and does not
run it again, so a reproduction that spans sessions commits its finished cells, never its
checkpoints or storage.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import optuna
from tqdm import tqdm

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.experiments.reproduce_plan import (
    Reproduction,
    ReproductionPlan,
    ReproductionRecord,
)
from hpo_nowcast.experiments.reproduce_report import (
    cell_part_folder,
    local_cell,
    read_cell_part,
    write_cell_part,
    write_reproduction,
)
from hpo_nowcast.paths import RESULTS, ReportPaths, RunPaths
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.evaluate import evaluate_study
from hpo_nowcast.study.lookups import final_trial, model_source
from hpo_nowcast.study.progress import Channel


@dataclass
class _Run:
    """What the parts of one :func:`reproduce` call share."""

    plan: ReproductionPlan
    paths: RunPaths
    store: ArtifactStore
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

    def move(self, count: Callable[[], int]) -> None:
        """The bar at ``count()`` steps done."""
        self.bar.n = count()
        self.bar.refresh()

    def show(self, cell: str, study_plan, what: str) -> None:
        self.bar.n = _done_steps(self.plan, study_plan, self.storage, record=self.record, upto=cell)
        self.bar.set_description(f"reproduce {self.plan.horizon}: {cell} {what}")


def reproduce(
    plan: ReproductionPlan,
    paths: RunPaths | None = None,
    results: Path | None = RESULTS,
    progress: bool = True,
    announce: Callable[[str], None] = print,
    store: ArtifactStore | None = None,
) -> Reproduction:
    """Run (or resume) the reproduction of ``plan``; ``results``: where the tables and figures
    are copied for committing (None: no copy); ``store``: the command's artifact store
    (default: that of ``paths``)."""
    from hpo_nowcast.study.storage import open_storage

    paths = paths or RunPaths.resolve()
    store = store or ArtifactStore.of(paths)
    folder = paths.reproduction(plan.horizon)
    record = ReproductionRecord.load(folder / "reproduce.json", plan.horizon)
    storage = open_storage(paths.create_storage())
    total = plan.steps() * len(plan.cells)
    cells = {}
    with tqdm(total=total, desc=f"reproduce {plan.horizon}", disable=not progress) as bar:
        run = _Run(plan, paths, store, storage, record, folder / "reproduce.json", bar)
        for cell in plan.cells:
            study_plan = plan.study_plan(cell, paths, store)
            part = cell_part_folder(results, plan.horizon, cell) if results else None
            committed = read_cell_part(part, study_plan.name) if part else None
            if committed is not None and _existing(study_plan.name, storage) is None:
                # Nothing of it in this runs root (a fresh clone, say): its committed files
                # are its result, and it is not run again.
                record.cells[cell] = committed.record
                run.save()
                cells[cell] = committed
                bar.update(plan.steps())
                announce(f"{cell}: taken from its committed results in {part}")
                continue
            record.cell(cell, study_plan.name)
            run.save()
            study = _grid(run, cell, study_plan)
            _refit(run, cell, study_plan, study=study)
            trial = _evaluate(run, cell, study_plan)
            run.show(cell, study_plan, "done")
            cells[cell] = local_cell(record.cells[cell], storage, store)
            if part is not None:
                write_cell_part(cells[cell], part)
            announce(
                f"{cell}: study {study_plan.name}, trial {trial.number} {trial.params}; "
                f"{record.seconds(cell):.0f} s in all"
            )
    return write_reproduction(plan=plan, record=record, parts=cells, folder=folder, results=results)


def _grid(run: _Run, cell: str, study_plan) -> optuna.Study:
    """The cell's grid study, its ladder run (or resumed) to the end."""
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.study.climb import ladder_progress
    from hpo_nowcast.study.run import run_study

    study = _existing(study_plan.name, run.storage)
    if study is not None and ladder_progress(study, study_plan).finished:
        return study
    run.show(cell, study_plan, "grid")
    run.data = run.data or prepare_data(study_plan.config.data)
    started = time.perf_counter()
    count = functools.partial(_done_steps, run.plan, study_plan, run.storage, run.record, cell)
    try:  # the grid's workers report each trial; the bar moves to what the storage holds
        with Channel(lambda _: run.move(count)) as trials:
            run_study(
                study_plan,
                run.data,
                n_trials=None,
                timeout=None,
                progress=False,
                jobs=run.plan.jobs,
                callbacks=[trials],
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
    from hpo_nowcast.study.refit import refit_study

    run.show(cell, study_plan, "refit")
    started = time.perf_counter()
    count = functools.partial(_done_steps, run.plan, study_plan, run.storage, run.record, cell)
    try:
        with Channel(lambda _: run.move(count)) as models:
            refit = refit_study(
                study,
                run.store,
                top=1,
                seeds=run.plan.seeds,
                budget=run.plan.refit_budget,
                progress=False,
                paths=study_plan.paths,
                accelerator=run.plan.config.training.accelerator,
                jobs=run.plan.jobs,
                channel=models,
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
    trial = final_trial(study, run.store)
    source, _ = model_source(study, trial, run.store)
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
        store=run.store,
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
    from hpo_nowcast.study.climb import rungs_done
    from hpo_nowcast.study.lookups import refit_record

    per_cell = plan.steps()
    before = plan.cells.index(upto) * per_cell
    study = _existing(study_plan.name, storage)
    if study is None:
        return before
    refits = refit_record(study, study_plan.store)
    done = min(rungs_done(study), per_cell - plan.seeds - 1)
    done += min(len(refits.runs), plan.seeds) if refits else 0
    done += "evaluated" in record.cells.get(upto, {})
    return before + done
