"""The ``hpo-nowcast`` command line: a table of small commands.

Every command is a function ``(args) -> int``. Problems with the user's input
(:class:`NowcastError`) become one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import warnings
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

from hpo_nowcast.config import ACCELERATORS, CELLS, RunConfig, load_config
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import (
    ARTIFACT_STORE,
    DEFAULT_RUNS,
    PRECEDENCE,
    RUNS_VARIABLE,
    STORAGE_FILE,
    RunPaths,
    record,
    recorded,
    study_paths,
)

_logger = logging.getLogger(__name__)


def _paths(args: argparse.Namespace) -> RunPaths:
    """The run paths of a command's --runs, --storage and --artifacts (hpo_nowcast.paths)."""
    runs, storage, artifacts = (getattr(args, k, None) for k in ("runs", "storage", "artifacts"))
    return RunPaths.resolve(runs, storage, artifacts)


def _config(path: str | None) -> RunConfig:
    """The run config of ``--config``; its record paths come out absolute, so the checkpoints
    that record it find their data from any folder."""
    return load_config(Path(path).absolute()) if path else RunConfig()


def _run_config(args: argparse.Namespace) -> RunConfig:
    config = _with_accelerator(_config(args.config), args)
    model_changes = {
        key: getattr(args, key)
        for key in ("cell", "skip", "skip_training", "skip_ridge")
        if getattr(args, key, None) is not None
    }
    if model_changes:
        config = config.replace("model", **model_changes)
    training_changes = {
        key: getattr(args, key)
        for key in ("max_epochs", "seed", "patience", "threads")
        if getattr(args, key, None) is not None
    }
    if training_changes:
        config = config.replace("training", **training_changes)
    if getattr(args, "linear_ridge", None) is not None:
        config = config.replace("baselines", linear_ridge=args.linear_ridge)
    return config


RIDGE_HELP = (
    "auto (the default): chosen on the validation windows, per target variable, over 0 "
    "(least squares) and 1e-16 to 1e-1 in decades; or a number, which fixes it"
)


def _ridge(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'auto' or a number, not {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError("a ridge is non-negative")
    return value


def cmd_data_generate(args: argparse.Namespace) -> int:
    """Write the embedded surrogate's runs as CSV records, in the format users bring."""
    import numpy as np

    from hpo_nowcast import seakeeping
    from hpo_nowcast.records import Record, resample

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = seakeeping.generate(seakeeping.SurrogateConfig(seed=args.seed))
    for i, values in enumerate(runs):
        record = Record(f"run{i + 1}", seakeeping.GENERATOR_RATE_HZ, seakeeping.VARIABLES, values)
        if args.rate_hz is not None:
            record = resample(record, args.rate_hz)
        path = out / f"{record.name}.csv"
        if path.exists() and not args.overwrite:
            raise NowcastError(f"{path}: exists; pass --overwrite to replace it")
        # true times: a resampled run starts at the raw instant its first sample holds
        time_s = record.start_s + np.arange(len(record.values)) / record.rate_hz
        header = ",".join(("time",) + record.variables)
        np.savetxt(
            path,
            np.column_stack([time_s, record.values]),
            delimiter=",",
            header=header,
            comments="",
            fmt="%.8g",
        )
        print(f"wrote {path} ({len(record.values)} samples at {record.rate_hz:.4g} Hz)")
    return 0


def cmd_data_stats(args: argparse.Namespace) -> int:
    """Print the statistics of the embedded surrogate's runs."""
    from hpo_nowcast import seakeeping

    config = seakeeping.SurrogateConfig(seed=args.seed)
    started = time.perf_counter()
    runs = seakeeping.generate(config)
    seconds = time.perf_counter() - started
    table = seakeeping.statistics_table(runs, config.rate_hz)
    total = sum(len(r) for r in runs) / config.rate_hz
    print(
        f"{len(runs)} runs, {total:.1f} s in all at {config.rate_hz:g} Hz "
        f"(loaded or generated in {seconds:.1f} s); natural roll period "
        f"{seakeeping.natural_roll_period_s(config.hull):.2f} s"
    )
    blank = table.astype(object).where(table.notna(), None)  # NaN: not applicable
    print(blank.to_markdown(floatfmt=".3f", missingval=""))
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train one network and report its NRMSE next to persistence and the linear map."""
    from hpo_nowcast.checkpoint import save_checkpoint
    from hpo_nowcast.model import parameter_count
    from hpo_nowcast.training import build_model, format_table, model_label, nrmse_table, train
    from hpo_nowcast.windows import prepare_data

    config = _run_config(args)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else _paths(args).train(config.model.cell, stamp)
    checkpoint_path = out / "model.safetensors"
    if checkpoint_path.exists():
        raise NowcastError(f"{checkpoint_path}: exists; choose another --out")
    data = prepare_data(config.data)
    m, t = config.model, config.training
    print(
        f"data: {len(data.runs)} runs at {config.data.rate_hz:.4g} Hz, windows "
        f"{data.config.encoder_length} -> {data.config.decoder_length} steps; "
        f"train/validation/test windows {len(data.train)}/{len(data.validation)}/"
        f"{len(data.test)}; inputs {len(data.inputs)}, targets {len(data.targets)}"
    )
    print(
        f"model: {model_label(m)}, {m.num_layers} layer(s) x {m.hidden_units} units, dropout "
        f"{m.dropout}, {parameter_count(build_model(m, data))} parameters; batch "
        f"{t.batch_size}, lr {t.learning_rate:g}, at most {t.max_epochs} epochs, patience "
        f"{t.patience}, seed {t.seed}"
        + (f"; linear part {m.skip_training}, ridge {m.skip_ridge}" if m.skip != "none" else "")
    )
    configs = {model_label(m): config}
    if m.skip != "none" and not args.no_plain:
        plain = config.replace("model", skip="none")
        configs[model_label(plain.model)] = plain  # the plain model, same settings, to compare
    results = {}
    for label, run_config in configs.items():
        print(f"training {label}")
        result = results[label] = train(run_config, data, progress=not args.no_progress)
        print(
            f"{label}: {result.epochs} epochs in {result.seconds:.1f} s "
            f"({result.seconds_per_epoch:.2f} s per epoch); best validation loss "
            f"{result.best_val_loss:.5f} at epoch {result.best_epoch + 1}"
            + ("; stopped early" if result.stopped_early else "")
        )
    result = results[model_label(m)]
    table = nrmse_table(
        {label: r.model for label, r in results.items()},
        data,
        linear_ridge=config.baselines.linear_ridge,
    )
    out.mkdir(parents=True, exist_ok=True)
    extra = {
        "best_val_loss": result.best_val_loss,
        "best_epoch": result.best_epoch,
        "epochs": result.epochs,
        "train_seconds": result.seconds,
        "seconds_per_epoch": result.seconds_per_epoch,
        "created": stamp,
        "linear_baseline": table.attrs["linear"],
    }
    save_checkpoint(checkpoint_path, result.model, config, data.describe(), extra)
    table.to_csv(out / "nrmse.csv")
    markdown = format_table(table)
    (out / "nrmse.md").write_text(markdown + "\n")
    print("NRMSE (the paper's definition; dropout off):")
    print(markdown)
    print(f"checkpoint: {checkpoint_path}")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run or resume an Optuna study of one cell: the paper's grid or Bayesian optimization."""
    from hpo_nowcast.study import plan_study, run_study, trials_table
    from hpo_nowcast.windows import prepare_data

    config = _with_accelerator(_config(args.config), args)
    paths = _paths(args)
    plan = plan_study(
        config,
        args.cell,
        args.sampler,
        args.budget,
        args.seed,
        space=args.space,
        paths=paths,
        name=args.study_name,
        # a study of other data is another study: its config names it
        data_label=Path(args.config).stem if args.config else "",
    )
    storage = plan.storage_url
    print(
        f"study {plan.name}: {plan.sampler} over {plan.space}, {plan.budget.describe()}; "
        f"storage {storage}"
    )
    data = prepare_data(plan.config.data)
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # our log line per trial says it
    study = run_study(
        plan, data, args.n_trials, args.timeout, progress=not args.no_progress, jobs=args.jobs
    )
    if paths.artifacts is not None:  # evaluate attaches its figures there
        record(study, ARTIFACT_STORE, paths.artifacts)
    table = trials_table(study)
    if len(table):
        blank = table.astype(object).where(table.notna(), None)
        print(blank.to_markdown(index=False, floatfmt=".5g", missingval=""))
    finished = [t for t in study.trials if t.state.name == "COMPLETE"]
    baselines = study.user_attrs.get("baselines", {})
    if finished:
        best = study.best_trial
        print(f"best trial {best.number}: validation loss {best.value:.5f}, {best.params}")
    if baselines:
        held = baselines["persistence"]
        print(
            f"baselines on the same validation windows: linear map {baselines['linear']:.5f} "
            f"({baselines['linear_ridge']}), persistence "
            + ("n/a" if held is None else f"{held:.5f}")
        )
    if finished:
        print(
            f"next: hpo-nowcast refit --study {plan.name} --seeds 3 (the best trial trained "
            f"at the full budget: the study's final model), then evaluate and export"
        )
    print(
        f"dashboard: optuna-dashboard {storage} --artifact-dir "
        f"{recorded(study, ARTIFACT_STORE) or paths.artifact_store}"
        f" (or: hpo-nowcast dashboard --study {plan.name})"
    )
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """Grid against TPE, GP and random search at one budget: table, CSV and figure."""
    import optuna

    from hpo_nowcast.compare import (
        ComparisonPlan,
        comparison_table,
        plot_histories,
        run_comparison,
        runs_table,
    )

    config = _with_accelerator(_config(args.config), args)
    plan = ComparisonPlan(
        args.cell,
        args.budget,
        tuple(range(args.seeds)),
        tuple(args.samplers),
        tuple(args.spaces),
        args.n_trials,
    )
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    started = time.perf_counter()
    paths = _paths(args)
    histories = run_comparison(
        plan, config, paths, progress=not args.no_progress, report_only=args.report_only
    )
    out = Path(args.out) if args.out else paths.comparison(args.cell, args.budget)
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(histories, within=args.n_trials)
    table.to_csv(out / "comparison.csv", index=False)
    runs_table(histories, within=args.n_trials).to_csv(out / "runs.csv", index=False)
    markdown = table.to_markdown(index=False)
    (out / "comparison.md").write_text(markdown + "\n")
    figure = plot_histories(histories, out / "history.png", within=args.n_trials)
    print(f"{len(histories)} studies in {time.perf_counter() - started:.0f} s (this run)")
    print(markdown)
    print(f"wrote {out / 'comparison.csv'}, {out / 'comparison.md'}, {out / 'runs.csv'}, {figure}")
    return 0


def _load_study(paths: RunPaths, name: str):
    """The study ``name`` in the storage of ``paths``, and that storage."""
    import optuna

    from hpo_nowcast.study import open_storage

    storage_url = paths.existing_storage()
    storage = open_storage(storage_url)
    try:
        return optuna.load_study(study_name=name, storage=storage), storage
    except KeyError:
        names = ", ".join(s.study_name for s in optuna.get_all_study_summaries(storage)) or "none"
        raise NowcastError(f"no study '{name}' in {storage_url} (studies there: {names})") from None


def cmd_evaluate(args: argparse.Namespace) -> int:
    """MC-dropout evaluation of a study's best trials: tables, figures, calibration, artifacts."""
    from hpo_nowcast.refit import best_trials, refit_rows, refit_study
    from hpo_nowcast.report import markdown
    from hpo_nowcast.study_evaluation import EvaluationOptions, complete_trial, evaluate_study

    paths = _paths(args)
    study, storage = _load_study(paths, args.study)
    reseed = None
    if args.reseed:  # the same code as hpo-nowcast refit
        refit = refit_study(
            study,
            top=args.top,
            seeds=args.reseed,
            budget=args.refit_budget,
            progress=not args.no_progress,
            paths=study_paths(study, paths),
            accelerator=args.accelerator,
        )
        study, storage = _load_study(paths, args.study)
        reseed = refit_rows(refit.record)
    chosen = (
        best_trials(study, args.top) if args.trial is None else [complete_trial(study, args.trial)]
    )
    options = EvaluationOptions(
        samples=args.samples,
        seed=args.seed,
        train_stride=args.train_stride,
        validation_stride=args.validation_stride,
        calibration=args.calibration,
        accelerator=args.accelerator or "cpu",
    )
    command = "hpo-nowcast " + " ".join(sys.argv[1:]) if sys.argv[1:] else "hpo-nowcast evaluate"
    result = evaluate_study(
        study,
        storage,
        paths,
        chosen,
        options,
        refit_seed=args.refit_seed,
        out=Path(args.out) if args.out else None,
        reseed=reseed,
        command=command,
        progress=not args.no_progress,
    )
    print(f"NRMSE (MC mean; every {args.train_stride}th training window, every test window):")
    print(markdown(result.table2))
    if reseed is not None:
        print(reseed.to_markdown(index=False, floatfmt=".5f"))
    print(
        f"report: {result.report} ({result.seconds:.0f} s, peak memory "
        f"{result.peak_mib:.0f} MiB); artifacts in {result.store}"
    )
    print(f"dashboard: hpo-nowcast dashboard --study {args.study}")
    return 0


def cmd_refit(args: argparse.Namespace) -> int:
    """Retrain a study's best configurations at the full budget: the study's final model."""
    import optuna

    from hpo_nowcast.refit import describe, refit_study

    paths = _paths(args)
    study, _ = _load_study(paths, args.study)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    result = refit_study(
        study,
        top=args.top,
        seeds=args.seeds,
        budget=args.budget,
        progress=not args.no_progress,
        paths=study_paths(study, paths),
        accelerator=args.accelerator,
    )
    print(f"refit of {args.study}: {result.trained} model(s) trained now; record {result.path}")
    for trial, table in result.tables.items():
        seeds = table.attrs["seeds"]
        print(f"trial {trial} ({len(seeds)} seed(s) {seeds}), test NRMSE, dropout off:")
        print(table.to_markdown(floatfmt=".4f"))
    print(f"linear: the linear map, {result.record.linear}")
    print(f"final model: {describe(result.record, result.record.choose())}")
    print(f"next: hpo-nowcast evaluate --study {args.study} (it takes the refit model)")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """The paper's experiment: grid per cell at the multi-fidelity paper budget, refit, MC."""
    import optuna

    from hpo_nowcast.report import markdown
    from hpo_nowcast.reproduce import plan_reproduction, reproduce
    from hpo_nowcast.study_evaluation import EvaluationOptions

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    plan = plan_reproduction(
        args.horizon,
        tuple(args.cells),
        seeds=args.seeds,
        evaluation=EvaluationOptions(samples=args.samples),
        jobs=args.jobs,
    )
    result = reproduce(plan, _paths(args), Path(args.results), progress=not args.no_progress)
    print(markdown(result.table2))
    print(f"report: {result.report}; copied to {result.results}")
    print(f"{result.record.seconds() / 3600:.2f} h in all, summed over resumed calls")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    """Score a saved model on other records, next to the baselines fitted as it was."""
    from hpo_nowcast.scoring import score_model

    if (args.model is None) == (args.study is None):
        raise NowcastError("score: give --model PATH or --study NAME (its final model)")
    model = args.model
    if args.study is not None:
        from hpo_nowcast.study_evaluation import final_trial, model_source

        study, _ = _load_study(_paths(args), args.study)
        trial = final_trial(study)
        model, taken = model_source(study, trial, None)
        print(f"scoring trial {trial.number}: {taken}")
    records = _config(args.config).data
    result = score_model(model, records)
    print(
        f"{len(result.runs)} runs ({', '.join(result.runs)}), "
        f"{result.windows} windows, every one scored; NRMSE, dropout off:"
    )
    print(result.table.to_markdown(floatfmt=".4f"))
    print(f"linear: the linear map fitted on the model's own training data, {result.linear}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        result.table.to_csv(args.out, float_format="%.6g")
        print(f"wrote {args.out}")
    return 0


def cmd_dashboard(args: argparse.Namespace) -> int:
    """Serve optuna-dashboard on the studies' storage and artifact store, on 127.0.0.1."""
    try:
        import optuna_dashboard
    except ImportError:
        raise NowcastError(
            "optuna-dashboard is not installed: pip install -c constraints.txt -e '.[dashboard]'"
        ) from None
    from optuna.artifacts import FileSystemArtifactStore

    from hpo_nowcast.study import open_storage

    paths = _paths(args)
    storage_url = paths.create_storage()
    storage = open_storage(storage_url)
    path = "/dashboard"
    if args.study:
        try:
            path += f"/studies/{storage.get_study_id_from_name(args.study)}"
        except KeyError:
            raise NowcastError(f"no study '{args.study}' in {storage_url}") from None
    folder = paths.artifacts or _recorded_store(storage, args.study) or paths.artifact_store
    folder.mkdir(parents=True, exist_ok=True)
    print(
        f"dashboard: http://127.0.0.1:{args.port}{path} (storage {storage_url}, artifacts "
        f"{folder}); Ctrl-C stops it",
        flush=True,
    )
    optuna_dashboard.run_server(
        storage, host="127.0.0.1", port=args.port, artifact_store=FileSystemArtifactStore(folder)
    )
    return 0


def _recorded_store(storage, study: str | None) -> Path | None:
    """The artifact store ``evaluate`` recorded: the given study's, else the one all the
    storage's studies that recorded one agree on."""
    stores = {
        frozen.user_attrs[ARTIFACT_STORE]
        for frozen in storage.get_all_studies()
        if ARTIFACT_STORE in frozen.user_attrs and study in (None, frozen.study_name)
    }
    return Path(stores.pop()) if len(stores) == 1 else None


def cmd_export(args: argparse.Namespace) -> int:
    """Export a study's best (or given) trial: self-describing, loadable without the study."""

    from hpo_nowcast.checkpoint import load_checkpoint
    from hpo_nowcast.export import FORMATS, export_model, format_of, load_model
    from hpo_nowcast.paths import calibrated_model
    from hpo_nowcast.study_evaluation import final_trial, model_source

    paths = _paths(args)
    study, _ = _load_study(paths, args.study)
    trial = final_trial(study, args.trial)
    source_path, taken = model_source(study, trial, args.seed)
    if args.out:
        out = Path(args.out)
    else:
        suffix = FORMATS[args.format or "ckpt"]
        out = study_paths(study, paths).export(trial.number, suffix, args.seed)
    if args.format is not None and not out.name.endswith(FORMATS[args.format]):
        out = out.with_name(out.name + FORMATS[args.format])
    format_of(out)  # a clear error for an unknown suffix, before any work
    if out.exists() and not args.overwrite:
        raise NowcastError(f"{out}: exists; choose another --out or pass --overwrite")
    print(f"exporting trial {trial.number}: {taken}")
    source = calibrated_model(study, trial.number)  # where evaluate recorded it
    evaluated = (
        source is not None
        and source.is_file()
        and load_checkpoint(source).extra.get("source") == str(source_path)
    )
    if not evaluated:
        source = source_path
        print(
            f"note: this model of trial {trial.number} has not been evaluated, so it has no "
            f"band calibration; run: hpo-nowcast evaluate --study {args.study}"
        )
    checkpoint = load_checkpoint(source)
    provenance = {
        "study": args.study,
        "trial": trial.number,
        "params": trial.params,
        "val_loss": trial.value,
        "source": str(source),
        "storage": paths.storage_url,
    }
    path = export_model(checkpoint, out, provenance)
    load_model(path)  # it loads on its own
    print(
        f"exported trial {trial.number} of {args.study} ({trial.params}) as {format_of(path)}: "
        f"{path} ({path.stat().st_size / 1024:.0f} KiB)"
        + ("; band calibrated" if checkpoint.calibration else "")
    )
    return 0


def cmd_nowcast(args: argparse.Namespace) -> int:
    """Replay a record through an exported model, as a live stream; write the forecasts."""
    import numpy as np
    import pandas as pd
    from tqdm import tqdm

    from hpo_nowcast.config import RecordsConfig
    from hpo_nowcast.nowcaster import Nowcaster
    from hpo_nowcast.records import read_record

    for existing in filter(None, (args.out, args.plot)):
        if Path(existing).exists() and not args.overwrite:
            raise NowcastError(f"{existing}: exists; choose another file or pass --overwrite")
    nowcaster = Nowcaster.load(args.model, samples=args.samples, seed=args.seed, threads=1)
    path = Path(args.input)
    records = RecordsConfig(
        files=(str(path),),
        time_column=None if args.no_time_column else args.time_column,
        sample_rate_hz=args.sample_rate_hz,
    )
    if not path.is_file():
        raise NowcastError(f"{path}: no such input file")
    wanted = set(nowcaster.inputs) | set(nowcaster.targets)
    record = read_record(path, records, wanted)
    missing = [v for v in nowcaster.inputs if v not in record.variables]
    if missing:
        raise NowcastError(
            f"{path}: missing column(s) {', '.join(missing)} that the model reads "
            f"(it has: {', '.join(record.variables)})"
        )
    nowcaster = Nowcaster(
        nowcaster.model, record.rate_hz, args.samples, args.seed, adapt=not args.static_band
    )
    values = record.values[:, [record.variables.index(v) for v in nowcaster.inputs]]
    times = record.start_s + np.arange(len(values)) / record.rate_hz  # the record's clock
    print(
        f"{path}: {len(values)} samples at {record.rate_hz:g} Hz -> model rate "
        f"{nowcaster.model_rate_hz:.4g} Hz; {nowcaster.samples} MC samples per forecast"
        + ("" if nowcaster.calibrated else "; no calibration in the model (raw MC band)")
        + ("; the band adapts online" if nowcaster.adaptive else "")
    )
    started = time.perf_counter()
    forecasts = []
    block = max(1, int(round(record.rate_hz)))  # one second at a time, as a stream would come
    with tqdm(total=len(values), unit="sample", disable=args.no_progress) as bar:
        for start in range(0, len(values), block):
            forecasts += nowcaster.push(values[start : start + block], times[start : start + block])
            bar.update(min(block, len(values) - start))
    seconds = time.perf_counter() - started
    if not forecasts:
        raise NowcastError(f"{path}: too short for one window of {nowcaster.encoder_steps} steps")
    steps = nowcaster.decoder_steps
    horizons = np.array([f.horizon_s for f in forecasts])
    print(
        f"effective horizon {np.median(horizons):.3f} s past the latest raw sample "
        f"({steps} steps of {1 / nowcaster.model_rate_hz:.3f} s from the window's latest "
        f"sample, which holds the raw signal {nowcaster.delay_s:.3f} s earlier: the "
        "anti-aliasing filter's delay; forecast times are true times)"
    )
    columns = {
        "issued_s": np.repeat([f.issued_s for f in forecasts], steps),
        "origin_s": np.repeat([f.time_s for f in forecasts], steps),
        "time_s": np.concatenate([f.times_s for f in forecasts]),
        "step": np.tile(np.arange(1, steps + 1), len(forecasts)),
    }
    for k, variable in enumerate(nowcaster.targets):
        for name, part in (("mean", "mean"), ("lower", "lower"), ("upper", "upper")):
            columns[f"{variable}_{name}"] = np.concatenate(
                [getattr(f, part)[:, k] for f in forecasts]
            )
    frame = pd.DataFrame(columns)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(out, index=False, float_format="%.6g")
    print(
        f"wrote {out}: {len(forecasts)} forecasts of {steps} steps ({seconds:.1f} s, "
        f"{1000 * seconds / len(forecasts):.1f} ms per forecast)"
    )
    if nowcaster.verifies:
        held = ", ".join(
            f"{v} {100 * c:.1f}" for v, c in zip(nowcaster.targets, nowcaster.coverage, strict=True)
        )
        print(f"band coverage over the replay (% of truths inside +-2 sigma): {held}")
    if args.plot:
        plot = _plot_replay(record, nowcaster, forecasts, Path(args.plot), args.plot_step)
        print(f"plot: {plot}")
    return 0


def _plot_replay(record, nowcaster, forecasts, path: Path, step: int) -> Path:
    """Forecasts made ``step`` steps ahead against the record's truth, per target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    step = min(max(step, 1), nowcaster.decoder_steps) - 1
    times = np.array([f.times_s[step] for f in forecasts])
    truth_t = record.start_s + np.arange(len(record.values)) / record.rate_hz
    count = len(nowcaster.targets)
    columns = 2
    rows = -(-count // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(14, 2.2 * rows), sharex=True, squeeze=False)
    for axis in axes.flat[count:]:
        axis.set_visible(False)
    for k, (axis, variable) in enumerate(zip(axes.flat, nowcaster.targets, strict=False)):
        mean = np.array([f.mean[step, k] for f in forecasts])
        low = np.array([f.lower[step, k] for f in forecasts])
        high = np.array([f.upper[step, k] for f in forecasts])
        if variable in record.variables:
            axis.plot(
                truth_t,
                record.values[:, record.variables.index(variable)],
                color="black",
                linewidth=0.8,
                label="truth",
            )
        axis.fill_between(times, low, high, color="tab:blue", alpha=0.25, label="+-2 sigma")
        axis.plot(times, mean, color="tab:blue", linewidth=0.9, label="forecast")
        axis.set_ylabel(variable)
        axis.grid(True, alpha=0.3)
    axes.flat[0].legend(fontsize=7, loc="upper right")
    lead = (step + 1) / nowcaster.model_rate_hz
    figure.suptitle(
        f"{record.name}: forecasts {step + 1} steps ({lead:.1f} s) ahead against the truth"
    )
    for axis in axes[-1]:
        axis.set_xlabel("time (s)")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _path_options(storage: bool = True, artifacts: bool = False) -> argparse.ArgumentParser:
    """The shared --runs, --storage and --artifacts options (see hpo_nowcast.paths)."""
    options = argparse.ArgumentParser(add_help=False)
    options.add_argument(
        "--runs",
        metavar="DIR",
        help=f"runs root: storage, artifact store, a folder per study, train/ and compare-*/ "
        f"(default: ${RUNS_VARIABLE}, else ./{DEFAULT_RUNS.as_posix()})",
    )
    if storage:
        options.add_argument(
            "--storage", help=f"Optuna storage URL (default: <runs root>/{STORAGE_FILE})"
        )
    if artifacts:
        options.add_argument(
            "--artifacts",
            metavar="DIR",
            help="Optuna artifact store (default: the one evaluate recorded, else next to an "
            "SQLite storage, else <runs root>/artifacts)",
        )
    return options


def _accelerator_option(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--accelerator",
        choices=ACCELERATORS,
        help="where to train and sample: cpu (the default, what the 2-CPU budgets assume), "
        "gpu (CUDA), or auto (a GPU where there is one)",
    )


def _with_accelerator(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    accelerator = getattr(args, "accelerator", None)
    return config if accelerator is None else config.replace("training", accelerator=accelerator)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hpo-nowcast",
        description="Hyperparameter studies for recurrent seq2seq ship-motion nowcasting.",
        epilog=PRECEDENCE,
    )
    runs_only = _path_options(storage=False)
    storage = _path_options()
    with_store = _path_options(artifacts=True)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True)

    data = commands.add_parser("data", help="the embedded sea-state-7 data set")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    generate = data_commands.add_parser(
        "generate", help="write the surrogate's runs as CSV records (the users' format)"
    )
    generate.add_argument("--out", required=True, help="folder for run1.csv .. run8.csv")
    generate.add_argument("--seed", type=int, default=5415, help="random phases (5415)")
    generate.add_argument(
        "--rate-hz",
        type=float,
        default=None,
        help="down-sample (causally) to this rate; default: 129.2 Hz as generated",
    )
    generate.add_argument("--overwrite", action="store_true", help="replace existing files")
    stats = data_commands.add_parser("stats", help="print the surrogate's statistics")
    stats.add_argument("--seed", type=int, default=5415)

    train = commands.add_parser(
        "train", help="train one network and report its NRMSE", parents=[runs_only]
    )
    _accelerator_option(train)
    train.add_argument("--cell", choices=CELLS, help="recurrent cell (default: the config's)")
    train.add_argument(
        "--config", help="YAML run config (default: embedded data, paper's best model)"
    )
    train.add_argument(
        "--skip",
        choices=("none", "linear"),
        help="linear: the hybrid, a linear map of the window plus the recurrent seq2seq",
    )
    train.add_argument(
        "--skip-training", choices=("frozen", "joint"), help="train the hybrid's linear part?"
    )
    train.add_argument("--skip-ridge", type=_ridge, help=f"the hybrid's linear map: {RIDGE_HELP}")
    train.add_argument("--linear-ridge", type=_ridge, help=f"the linear baseline: {RIDGE_HELP}")
    train.add_argument(
        "--no-plain",
        action="store_true",
        help="with --skip linear: do not also train the plain model",
    )
    train.add_argument("--max-epochs", type=int, help="at most this many epochs (1000)")
    train.add_argument("--patience", type=int, help="early-stopping patience in epochs (20)")
    train.add_argument("--seed", type=int, help="training seed (0)")
    train.add_argument("--threads", type=int, help="torch threads (torch's default)")
    train.add_argument("--out", help="output folder (default <runs root>/train/<cell>-<time>)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")

    study = commands.add_parser(
        "study",
        help="run or resume an Optuna study: the paper's grid, or Bayesian optimization",
        parents=[with_store],
        epilog=PRECEDENCE + " The study's checkpoints go to <runs root>/<study name>/.",
    )
    _accelerator_option(study)
    study.add_argument("--cell", choices=CELLS, default="gru")
    study.add_argument("--sampler", choices=("grid", "tpe", "gp", "random"), default="tpe")
    study.add_argument("--n-trials", type=int, help="sampled trials (default 24; grid: all)")
    study.add_argument("--timeout", type=float, help="stop starting trials after this many s")
    study.add_argument("--study-name", help="default <cell>-<sampler>-<budget>")
    study.add_argument("--config", help="data and model config, as for train")
    study.add_argument(
        "--space",
        help="study definition: a packaged one by name (paper-grid, paper-space, wide-space) "
        "or a YAML file (default: paper-grid for the grid, else paper-space)",
    )
    study.add_argument(
        "--budget",
        choices=("quick", "paper", "paper-ladder"),
        default="quick",
        help="quick: at most 12 epochs, patience 5, every 8th training and 4th validation "
        "window; paper: 1000 epochs, patience 20, every window; paper-ladder (grid only): "
        "every point 40 epochs, the best half on to 120, the best 6 of those on to the "
        "paper's early stopping",
    )
    study.add_argument("--seed", type=int, default=0)
    study.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="worker processes of one torch thread each (1: this process)",
    )
    study.add_argument("--no-progress", action="store_true")

    compare = commands.add_parser(
        "compare",
        help="the paper's grid against seeded TPE, GP and random studies, in two spaces",
        parents=[storage],
        epilog=PRECEDENCE,
    )
    _accelerator_option(compare)
    compare.add_argument("--cell", choices=CELLS, default="gru")
    compare.add_argument("--seeds", type=int, default=3, help="seeded studies per sampler (3)")
    compare.add_argument("--budget", choices=("quick", "paper"), default="quick")
    compare.add_argument(
        "--samplers", nargs="+", choices=("tpe", "gp", "random"), default=["tpe", "gp", "random"]
    )
    compare.add_argument(
        "--spaces", nargs="+", choices=("paper", "wide"), default=["paper", "wide"]
    )
    compare.add_argument("--n-trials", type=int, default=24, help="trials per study (24)")
    compare.add_argument("--config", help="data and model config, as for train")
    compare.add_argument(
        "--out", help="folder for the table and figure (default <runs root>/compare-CELL-BUDGET)"
    )
    compare.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: the table and figure of the studies run so far",
    )
    compare.add_argument("--no-progress", action="store_true")

    evaluate = commands.add_parser(
        "evaluate",
        help="MC-dropout evaluation of a study's best trials: report and figures",
        parents=[with_store],
        epilog=PRECEDENCE,
    )
    _accelerator_option(evaluate)
    evaluate.add_argument("--study", required=True, help="study name, e.g. gru-tpe-quick")
    evaluate.add_argument("--top", type=int, default=1, help="evaluate the best K trials (1)")
    evaluate.add_argument("--trial", type=int, help="evaluate this trial instead")
    evaluate.add_argument(
        "--refit-seed",
        type=int,
        help="the refit model of this seed (default: the seed with the lowest validation loss)",
    )
    evaluate.add_argument("--samples", type=int, default=200, help="MC realizations (200)")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the dropout masks (0)")
    evaluate.add_argument(
        "--reseed",
        type=int,
        default=0,
        help="first refit each trial with this many seeds (as hpo-nowcast refit --seeds)",
    )
    evaluate.add_argument(
        "--refit-budget", choices=("quick", "paper"), default="paper", help="of --reseed"
    )
    evaluate.add_argument(
        "--train-stride", type=int, default=16, help="every Nth training window (16)"
    )
    evaluate.add_argument(
        "--validation-stride",
        type=int,
        default=4,
        help="every Nth validation window, for the calibration (4); test: every window",
    )
    evaluate.add_argument(
        "--calibration",
        choices=("per-variable", "per-step"),
        default="per-variable",
        help="band variance scale per variable (default) or per step and variable",
    )
    evaluate.add_argument(
        "--out",
        help="report folder (default: the study's folder's report/); recorded in the study, "
        "so export takes the calibrated models from there",
    )
    evaluate.add_argument("--no-progress", action="store_true")

    refit = commands.add_parser(
        "refit",
        help="retrain a study's best configurations at the full budget: its final model",
        parents=[storage],
        epilog=PRECEDENCE,
    )
    _accelerator_option(refit)
    refit.add_argument("--study", required=True, help="study name, e.g. gru-tpe-quick")
    refit.add_argument("--top", type=int, default=1, help="the best K configurations (1)")
    refit.add_argument("--seeds", type=int, default=1, help="seeds 0 .. S-1 of each (1)")
    refit.add_argument(
        "--budget",
        choices=("quick", "paper"),
        default="paper",
        help="paper (default): every training window, patience 20, at most 1000 epochs",
    )
    refit.add_argument("--no-progress", action="store_true")

    reproduce = commands.add_parser(
        "reproduce",
        help="the paper's experiment in full: each cell's grid, its winner refit, evaluated",
        parents=[with_store],
        epilog=PRECEDENCE,
    )
    reproduce.add_argument(
        "--horizon",
        default="3.5",
        choices=("3.5", "3.5-runs", "20"),
        help="3.5 (default): the paper's windows and split; 3.5-runs: the same windows on "
        "whole runs 6/1/1; 20: 20.9 s ahead on whole runs 6/1/1",
    )
    reproduce.add_argument("--cells", nargs="+", choices=CELLS, default=list(CELLS))
    reproduce.add_argument("--seeds", type=int, default=3, help="refit seeds of each winner (3)")
    reproduce.add_argument("--samples", type=int, default=200, help="MC realizations (200)")
    reproduce.add_argument("--jobs", type=int, default=1, help="worker processes for the grid")
    reproduce.add_argument(
        "--results",
        default="benchmarks/results",
        help="where the tables and figures are copied for committing "
        "(default ./benchmarks/results; the copy goes to reproduce-<horizon>/)",
    )
    reproduce.add_argument("--no-progress", action="store_true")

    score = commands.add_parser(
        "score",
        help="score a saved model on other records (a fresh sea), with the baselines",
        parents=[storage],
        epilog=PRECEDENCE,
    )
    score.add_argument("--model", help="a .safetensors checkpoint")
    score.add_argument("--study", help="or a study: its final (refit) model")
    score.add_argument(
        "--config", required=True, help="YAML whose data section names the other records"
    )
    score.add_argument("--out", help="CSV of the table")

    export = commands.add_parser(
        "export",
        help="export a study's best (or given) trial, loadable without the study",
        parents=[storage],
        epilog=PRECEDENCE,
    )
    export.add_argument("--study", required=True)
    export.add_argument(
        "--trial",
        type=int,
        help="trial number (default: the best refit configuration, else the best trial)",
    )
    export.add_argument(
        "--seed", type=int, help="its refit model of this seed (default: lowest validation loss)"
    )
    export.add_argument(
        "--format",
        choices=("ckpt", "export", "onnx"),
        help="ckpt: .safetensors; export: torch.export .pt2; onnx: .onnx (default: from --out)",
    )
    export.add_argument(
        "--out", help="file to write (default: the study's folder's exports/trial-N.<format>)"
    )
    export.add_argument("--overwrite", action="store_true", help="replace an existing file")

    nowcast = commands.add_parser(
        "nowcast", help="replay a record through an exported model and write its forecasts"
    )
    nowcast.add_argument("--model", required=True, help=".safetensors, .pt2 or .onnx")
    nowcast.add_argument("--input", required=True, help="CSV or Parquet record, any rate")
    nowcast.add_argument("--out", required=True, help="CSV of forecasts (one row per step)")
    nowcast.add_argument("--plot", help="PNG of forecasts against the truth")
    nowcast.add_argument("--plot-step", type=int, default=30, help="lead step to plot (30)")
    nowcast.add_argument("--samples", type=int, help="MC realizations (the model's, 200)")
    nowcast.add_argument("--seed", type=int, default=0)
    nowcast.add_argument(
        "--static-band",
        action="store_true",
        help="keep the calibrated band fixed (default: it adapts online to the verified truths)",
    )
    nowcast.add_argument("--time-column", default="time")
    nowcast.add_argument("--no-time-column", action="store_true")
    nowcast.add_argument("--sample-rate-hz", type=float, help="rate of a file without time")
    nowcast.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    nowcast.add_argument("--no-progress", action="store_true")

    dashboard = commands.add_parser(
        "dashboard",
        help="serve optuna-dashboard on 127.0.0.1",
        parents=[with_store],
        epilog=PRECEDENCE,
    )
    dashboard.add_argument("--study", help="print the URL of this study's page")
    dashboard.add_argument("--port", type=int, default=8080)
    return parser


_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "data generate": cmd_data_generate,
    "data stats": cmd_data_stats,
    "train": cmd_train,
    "study": cmd_study,
    "compare": cmd_compare,
    "evaluate": cmd_evaluate,
    "dashboard": cmd_dashboard,
    "refit": cmd_refit,
    "reproduce": cmd_reproduce,
    "score": cmd_score,
    "export": cmd_export,
    "nowcast": cmd_nowcast,
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hpo-nowcast`` script."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    for noisy in ("torch.onnx", "torch.export", "torch._export", "onnxscript"):
        logging.getLogger(noisy).setLevel(logging.ERROR)  # exporter chatter, not our news
    warnings.filterwarnings("ignore", module="torch.onnx")
    warnings.filterwarnings("ignore", module="onnxscript")
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*LeafSpec.*")
    warnings.filterwarnings("ignore", message=".*experimental.*")
    try:
        key = " ".join(filter(None, (args.command, getattr(args, "data_command", None))))
        return _COMMANDS[key](args)
    except NowcastError as error:
        print(f"hpo-nowcast: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hpo-nowcast: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
