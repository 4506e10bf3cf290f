"""MC-dropout evaluation of a study's best trials: what ``hpo-nowcast evaluate`` does.

:func:`evaluate_study` takes each chosen trial's model (its refit model where there is one,
:func:`hpo_nowcast.study.lookups.model_source`), forecasts with ``samples`` MC-dropout
realizations, fits the band's calibration on validation, writes the per-trial report and
the study's ``report.md`` and ``table2*.csv`` (:mod:`hpo_nowcast.evaluation.report`), saves
the calibrated model, attaches the files to the trial in the artifact store, and records
where all of it went in the study's user attributes. It returns what it computed; the
command line only prints it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import optuna
import pandas as pd

from hpo_nowcast.config import CELLS
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.evaluation.forecasts import TrialEvaluation, evaluate_model
from hpo_nowcast.paths import ReportPaths, RunPaths, portable
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import REPORT, record, record_calibrated, recorded, study_paths
from hpo_nowcast.study.lookups import model_source


@dataclass(frozen=True)
class EvaluationOptions:
    """How ``evaluate`` forecasts (the command line's defaults)."""

    samples: int = 200  # MC-dropout realizations
    seed: int = 0  # of the dropout masks
    train_stride: int = 16  # every Nth training window (neighbours overlap almost entirely)
    validation_stride: int = 4  # every Nth validation window, for the calibration
    calibration: str = "per-variable"  # or "per-step"
    accelerator: str = "cpu"


@dataclass
class StudyEvaluation:
    """What :func:`evaluate_study` returns."""

    study: str
    evaluations: list[TrialEvaluation]
    sources: dict[int, str]  # trial -> which model it took, in words
    calibrated: dict[int, Path]  # trial -> the calibrated model written
    table2: pd.DataFrame  # the trials and the other cells' evaluated studies side by side
    report: Path
    store: Path | str  # the artifact store's folder, or its s3:// URL
    seconds: float
    peak_mib: float


def evaluated_table2(storage: optuna.storages.BaseStorage, name: str, root: Path) -> Path | None:
    """The Table 2 that ``evaluate`` wrote for study ``name`` of this storage, if any."""
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return None
    folder = recorded(study, REPORT, root)
    report = ReportPaths(folder) if folder else study_paths(study, RunPaths(root)).report
    return report.table2 if report.table2.is_file() else None


def sibling_tables(storage: optuna.storages.BaseStorage, name: str, root: Path) -> dict[str, Path]:
    """The evaluated Table 2 of the same study for the other cells (``gru-x`` -> ``rnn-x``)."""
    cell, _, rest = name.partition("-")
    siblings = {}
    if rest and cell in CELLS:
        for other in CELLS:
            table = None if other == cell else evaluated_table2(storage, f"{other}-{rest}", root)
            if table is not None:
                siblings[f"{other}-{rest}"] = table
    return siblings


def _evaluate_trial(
    study: optuna.Study,
    trial: optuna.trial.FrozenTrial,
    source: Path,
    options: EvaluationOptions,
    report_paths: ReportPaths,
    prepared: dict,
    progress: bool,
    store: ArtifactStore,
) -> tuple[TrialEvaluation, Path]:
    """One trial's MC forecasts, report files and calibrated model (recorded in the study)."""
    from tqdm import tqdm

    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.evaluation.figures import variable_units
    from hpo_nowcast.evaluation.report import write_trial_report
    from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
    from hpo_nowcast.models.train_run import model_label

    checkpoint = load_checkpoint(source)
    config = checkpoint.config.replace("data", train_stride=1, validation_stride=1)
    key = repr(config.data)
    if key not in prepared:  # the trials of one study share their data
        prepared[key] = prepare_data(config.data)
    data = prepared[key]
    trained_on = checkpoint.scaler
    if trained_on.variables != data.scaler.variables or not np.allclose(
        trained_on.minimum, data.scaler.minimum
    ):
        raise NowcastError(
            f"trial {trial.number}: the data differ from those it was trained on "
            "(another scaler); evaluate it on the study's data"
        )
    label = f"{model_label(checkpoint.config.model)} trial {trial.number}"
    total = (
        -(-len(data.train) // options.train_stride)
        + -(-len(data.validation) // options.validation_stride)
        + len(data.test)
    )
    description = f"{label}: {options.samples} MC samples"
    with tqdm(total=total, desc=description, unit="window", disable=not progress) as bar:
        evaluation = evaluate_model(
            checkpoint.model,
            data,
            label,
            trial=trial.number,
            params=trial.params,
            samples=options.samples,
            seed=options.seed,
            train_stride=options.train_stride,
            validation_stride=options.validation_stride,
            progress=bar.update,
            calibration=options.calibration,
            linear_ridge=checkpoint.config.baselines.linear_ridge,
            accelerator=options.accelerator,
        )
    units = variable_units(checkpoint.config.data)  # the figures' axes
    write_trial_report(evaluation, report_paths.trial(trial.number), units=units)
    extra = {
        **checkpoint.extra,
        "calibration": evaluation.calibration.to_dict(),
        "mc_samples": options.samples,
        "study": study.study_name,
        "trial": trial.number,
        "source": portable(source, store.root),  # export takes this calibration for this model
    }
    calibrated = save_checkpoint(
        report_paths.calibrated(trial.number),
        checkpoint.model,
        checkpoint.config,
        data=checkpoint.data,
        extra=extra,
    )
    record_calibrated(study, trial.number, calibrated, root=store.root)  # where export takes it
    store.put(calibrated)  # for export on any host
    return evaluation, calibrated


def _summary(evaluation: TrialEvaluation, calibrated: Path) -> str:
    from hpo_nowcast.evaluation.forecasts import fraction

    scores = evaluation.scores
    calibrated_share = scores["coverage_calibrated"].drop("mean")
    adaptive_share = scores["coverage_adaptive"].drop("mean")
    return (
        f"{evaluation.label}: {evaluation.seconds:.0f} s; test NRMSE (MC mean) "
        f"{scores.loc['mean', 'nrmse']:.4f}; band coverage on test "
        f"{fraction(scores.loc['mean', 'coverage'])} -> "
        f"{fraction(scores.loc['mean', 'coverage_calibrated'])} calibrated "
        f"(per variable {fraction(calibrated_share.min())} to "
        f"{fraction(calibrated_share.max())}); adaptive "
        f"{fraction(adaptive_share.min())} to {fraction(adaptive_share.max())}; "
        f"calibrated model {calibrated}"
    )


def evaluate_study(
    study: optuna.Study,
    storage: optuna.storages.BaseStorage,
    paths: RunPaths,
    trials: list[optuna.trial.FrozenTrial],
    options: EvaluationOptions = EvaluationOptions(),
    refit_seed: int | None = None,
    out: Path | None = None,
    reseed: pd.DataFrame | None = None,
    command: str = "hpo-nowcast evaluate",
    progress: bool = True,
    announce: Callable[[str], None] = print,
    store: ArtifactStore | None = None,
) -> StudyEvaluation:
    """Evaluate ``trials`` of ``study`` (see the module's docstring); ``out``: the report
    folder (default: the study's ``report/``), recorded in the study; ``store``: the
    command's artifact store (default: that of ``paths``)."""
    import resource

    from hpo_nowcast.evaluation.report import table2, write_study_report
    from hpo_nowcast.study.importance import write_importances

    started = time.perf_counter()
    store = store or ArtifactStore.of(paths)
    sources = {t.number: model_source(study, t, store, seed=refit_seed) for t in trials}
    report_paths = ReportPaths(Path(out).absolute()) if out else study_paths(study, paths).report
    prepared: dict = {}
    evaluations, calibrated_models = [], {}
    for trial in trials:
        source, taken = sources[trial.number]
        announce(f"evaluating trial {trial.number}: {taken}")
        evaluation, calibrated = _evaluate_trial(
            study=study,
            trial=trial,
            source=source,
            options=options,
            report_paths=report_paths,
            prepared=prepared,
            progress=progress,
            store=store,
        )
        for path in evaluation.files:  # evaluating again replaces a file, attaches it once
            store.put(path, attach_to=trial, storage=storage)
        calibrated_models[trial.number] = calibrated
        announce(_summary(evaluation, calibrated))
        evaluations.append(evaluation)
    record(study, REPORT, report_paths.folder, root=store.root)
    importance, files = write_importances(
        study.get_trials(deepcopy=False), report_paths.folder, title=study.study_name
    )
    for path in files:
        store.put(path, attach_to=study)
    siblings = sibling_tables(storage, study.study_name, store.root)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report = write_study_report(
        study.study_name,
        evaluations,
        folder=report_paths.folder,
        siblings=siblings,
        command=command,
        seconds=time.perf_counter() - started,
        peak_mib=peak_mib,
        reseed=reseed,
        importance=importance,
    )
    return StudyEvaluation(
        study=study.study_name,
        evaluations=evaluations,
        sources={number: taken for number, (_, taken) in sources.items()},
        calibrated=calibrated_models,
        table2=table2(evaluations, siblings),
        report=report,
        store=paths.artifact_store,
        seconds=time.perf_counter() - started,
        peak_mib=peak_mib,
    )
