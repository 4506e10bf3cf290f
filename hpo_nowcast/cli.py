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
    RESULTS,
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
    from hpo_nowcast.records import surrogate_records, write_records

    runs = surrogate_records(args.seed, args.rate_hz)
    written = write_records(runs, Path(args.out), args.overwrite)
    for run, path in zip(runs, written, strict=True):
        print(f"wrote {path} ({len(run.values)} samples at {run.rate_hz:.4g} Hz)")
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
    from hpo_nowcast.training import format_table, train_run

    config = _run_config(args)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else _paths(args).train(config.model.cell, stamp)
    run = train_run(config, out, not args.no_plain, not args.no_progress, stamp=stamp)
    print("NRMSE (the paper's definition; dropout off):")
    print(format_table(run.table))
    print(f"checkpoint: {run.checkpoint}")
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

    from hpo_nowcast.compare import ComparisonPlan, run_comparison, write_comparison

    plan = ComparisonPlan(
        cell=args.cell,
        budget=args.budget,
        seeds=tuple(range(args.seeds)),
        samplers=tuple(args.samplers),
        spaces=tuple(args.spaces),
        n_trials=args.n_trials,
    )
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    started = time.perf_counter()
    paths = _paths(args)
    config = _with_accelerator(_config(args.config), args)
    histories = run_comparison(
        plan, config, paths, progress=not args.no_progress, report_only=args.report_only
    )
    out = Path(args.out) if args.out else paths.comparison(args.cell, args.budget)
    files = write_comparison(histories, out, within=args.n_trials)
    print(f"{len(histories)} studies in {time.perf_counter() - started:.0f} s (this run)")
    print(files[1].read_text().strip())
    print(f"wrote {', '.join(map(str, files))}")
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
    from hpo_nowcast.export import export_study_model, format_of

    paths = _paths(args)
    study, _ = _load_study(paths, args.study)
    result = export_study_model(
        study,
        paths,
        trial=args.trial,
        seed=args.seed,
        out=Path(args.out) if args.out else None,
        kind=args.format,
        overwrite=args.overwrite,
    )
    path = result.path
    print(
        f"exported trial {result.trial} of {args.study} ({result.params}) as {format_of(path)}: "
        f"{path} ({path.stat().st_size / 1024:.0f} KiB)"
        + ("; band calibrated" if result.calibrated else "")
    )
    return 0


def cmd_nowcast(args: argparse.Namespace) -> int:
    """Replay a record through an exported model, as a live stream; write the forecasts."""
    from tqdm import tqdm

    from hpo_nowcast.replay import ReplayOptions, forecast_frame, plot_replay, replay_record

    for existing in filter(None, (args.out, args.plot)):
        if Path(existing).exists() and not args.overwrite:
            raise NowcastError(f"{existing}: exists; choose another file or pass --overwrite")
    options = ReplayOptions(
        samples=args.samples,
        seed=args.seed,
        adapt=not args.static_band,
        time_column=None if args.no_time_column else args.time_column,
        sample_rate_hz=args.sample_rate_hz,
    )
    with tqdm(unit="sample", disable=args.no_progress) as bar:
        replay = replay_record(args.model, args.input, options, progress=bar.update)
    record, nowcaster, forecasts = replay.record, replay.nowcaster, replay.forecasts
    print(
        f"{args.input}: {len(record.values)} samples at {record.rate_hz:g} Hz -> model rate "
        f"{nowcaster.model_rate_hz:.4g} Hz; {nowcaster.samples} MC samples per forecast"
        + ("" if nowcaster.calibrated else "; no calibration in the model (raw MC band)")
        + ("; the band adapts online" if nowcaster.adaptive else "")
    )
    steps = nowcaster.decoder_steps
    print(
        f"effective horizon {replay.horizon_s:.3f} s past the latest raw sample "
        f"({steps} steps of {1 / nowcaster.model_rate_hz:.3f} s from the window's latest "
        f"sample, which holds the raw signal {nowcaster.delay_s:.3f} s earlier: the "
        "anti-aliasing filter's delay; forecast times are true times)"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    forecast_frame(forecasts, nowcaster.targets).to_csv(out, index=False, float_format="%.6g")
    print(
        f"wrote {out}: {len(forecasts)} forecasts of {steps} steps ({replay.seconds:.1f} s, "
        f"{1000 * replay.seconds / len(forecasts):.1f} ms per forecast)"
    )
    if nowcaster.verifies:
        held = ", ".join(
            f"{v} {100 * c:.1f}" for v, c in zip(nowcaster.targets, nowcaster.coverage, strict=True)
        )
        print(f"band coverage over the replay (% of truths inside +-2 sigma): {held}")
    if args.plot:
        print(f"plot: {plot_replay(replay, Path(args.plot), args.plot_step)}")
    return 0


def _options(*specs: tuple) -> argparse.ArgumentParser:
    """A parent parser of shared options, each ``(flag, help, keyword arguments)``."""
    parent = argparse.ArgumentParser(add_help=False)
    for flag, text, *extra in specs:
        parent.add_argument(flag, help=text, **(extra[0] if extra else {}))
    return parent


def _add(command: argparse.ArgumentParser, *specs: tuple) -> argparse.ArgumentParser:
    for flag, text, *extra in specs:
        command.add_argument(flag, help=text, **(extra[0] if extra else {}))
    return command


def _with_accelerator(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    accelerator = getattr(args, "accelerator", None)
    return config if accelerator is None else config.replace("training", accelerator=accelerator)


def _parser() -> argparse.ArgumentParser:
    from hpo_nowcast.band import CALIBRATIONS
    from hpo_nowcast.compare import SPACES
    from hpo_nowcast.reproduce import HORIZONS
    from hpo_nowcast.runtime import FORMATS
    from hpo_nowcast.search import BUDGETS, SAMPLERS

    runs = (
        "--runs",
        f"runs root: storage, artifact store, a folder per study, train/ and compare-*/ "
        f"(default: ${RUNS_VARIABLE}, else ./{DEFAULT_RUNS.as_posix()})",
        {"metavar": "DIR"},
    )
    storage = ("--storage", f"Optuna storage URL (default: <runs root>/{STORAGE_FILE})")
    store = (
        "--artifacts",
        "Optuna artifact store (default: the one evaluate recorded, else next to an SQLite "
        "storage, else <runs root>/artifacts)",
        {"metavar": "DIR"},
    )
    quiet = ("--no-progress", "no progress bar", {"action": "store_true"})
    accelerator = (
        "--accelerator",
        "where to train and sample: cpu (the default, what the 2-CPU budgets assume), gpu "
        "(CUDA), or auto (a GPU where there is one)",
        {"choices": ACCELERATORS},
    )
    runs_only, paths, paths_store = (
        _options(runs),
        _options(runs, storage),
        _options(runs, storage, store),
    )
    trains = _options(accelerator, quiet)
    a_study = _options(("--study", "study name, e.g. gru-tpe-quick", {"required": True}))
    config = ("--config", "YAML run config (default: embedded data, the paper's best model)")
    refit_budgets = tuple(b for b, budget in BUDGETS.items() if budget.ladder is None)
    parser = argparse.ArgumentParser(
        prog="hpo-nowcast",
        description="Hyperparameter studies for recurrent seq2seq ship-motion nowcasting.",
        epilog=PRECEDENCE,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True)

    def command(name: str, text: str, *parents, epilog: str = PRECEDENCE):
        return commands.add_parser(name, help=text, parents=list(parents), epilog=epilog)

    data = commands.add_parser("data", help="the embedded sea-state-7 data set")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    generate = data_commands.add_parser("generate", help="write the surrogate's runs as CSV")
    _add(
        generate,
        ("--out", "folder for run1.csv .. run8.csv", {"required": True}),
        ("--seed", "random phases (5415)", {"type": int, "default": 5415}),
        ("--rate-hz", "down-sample (causally) to this rate (129.2 Hz)", {"type": float}),
        ("--overwrite", "replace existing files", {"action": "store_true"}),
    )
    stats = data_commands.add_parser("stats", help="print the surrogate's statistics")
    stats.add_argument("--seed", type=int, default=5415)

    _add(
        command("train", "train one network and report its NRMSE", runs_only, trains),
        ("--cell", "recurrent cell (default: the config's)", {"choices": CELLS}),
        config,
        (
            "--skip",
            "linear: the hybrid, a linear map plus the network",
            {"choices": ("none", "linear")},
        ),
        ("--skip-training", "train the hybrid's linear part?", {"choices": ("frozen", "joint")}),
        ("--skip-ridge", f"the hybrid's linear map: {RIDGE_HELP}", {"type": _ridge}),
        ("--linear-ridge", f"the linear baseline: {RIDGE_HELP}", {"type": _ridge}),
        ("--no-plain", "with --skip linear: not also the plain model", {"action": "store_true"}),
        ("--max-epochs", "at most this many epochs (1000)", {"type": int}),
        ("--patience", "early-stopping patience in epochs (20)", {"type": int}),
        ("--seed", "training seed (0)", {"type": int}),
        ("--threads", "torch threads (torch's default)", {"type": int}),
        ("--out", "output folder (default <runs root>/train/<cell>-<time>)"),
    )
    _add(
        command(
            "study",
            "run or resume an Optuna study: the paper's grid, or Bayesian optimization",
            paths_store,
            trains,
            epilog=PRECEDENCE + " The study's checkpoints go to <runs root>/<study name>/.",
        ),
        ("--cell", "recurrent cell (gru)", {"choices": CELLS, "default": "gru"}),
        ("--sampler", "tpe (default), gp, random or grid", {"choices": SAMPLERS, "default": "tpe"}),
        ("--n-trials", "sampled trials (default 24; grid: all)", {"type": int}),
        ("--timeout", "stop starting trials after this many s", {"type": float}),
        ("--study-name", "default <cell>-<sampler>-<budget>[-space][-config][-seedS]"),
        config,
        (
            "--space",
            "a packaged study definition by name (paper-grid, paper-space, wide-space) "
            "or a YAML file (default: paper-grid for the grid, else paper-space)",
        ),
        (
            "--budget",
            "; ".join(b.describe() for b in BUDGETS.values()),
            {"choices": tuple(BUDGETS), "default": "quick"},
        ),
        ("--seed", "the study's training and sampler seed (0)", {"type": int, "default": 0}),
        ("--jobs", "worker processes of one torch thread each (1)", {"type": int, "default": 1}),
    )
    _add(
        command("compare", "the grid against seeded TPE, GP and random studies", paths, trains),
        ("--cell", "recurrent cell (gru)", {"choices": CELLS, "default": "gru"}),
        ("--seeds", "seeded studies per sampler (3)", {"type": int, "default": 3}),
        ("--budget", "of every study (quick)", {"choices": ("quick", "paper"), "default": "quick"}),
        (
            "--samplers",
            "Bayesian and random samplers",
            {"nargs": "+", "choices": SAMPLERS[1:], "default": list(SAMPLERS[1:])},
        ),
        (
            "--spaces",
            "spaces searched",
            {"nargs": "+", "choices": tuple(SPACES), "default": list(SPACES)},
        ),
        ("--n-trials", "trials per study (24)", {"type": int, "default": 24}),
        config,
        ("--out", "folder of the table and figure (default <runs root>/compare-CELL-BUDGET)"),
        ("--report-only", "train nothing: the studies run so far", {"action": "store_true"}),
    )
    _add(
        command(
            "evaluate",
            "MC-dropout evaluation of a study's best trials",
            paths_store,
            trains,
            a_study,
        ),
        ("--top", "evaluate the best K trials (1)", {"type": int, "default": 1}),
        ("--trial", "evaluate this trial instead", {"type": int}),
        (
            "--refit-seed",
            "its refit model of this seed (default: lowest validation loss)",
            {"type": int},
        ),
        ("--samples", "MC realizations (200)", {"type": int, "default": 200}),
        ("--seed", "seed of the dropout masks (0)", {"type": int, "default": 0}),
        ("--reseed", "first refit each trial with this many seeds", {"type": int, "default": 0}),
        ("--refit-budget", "of --reseed", {"choices": refit_budgets, "default": "paper"}),
        ("--train-stride", "every Nth training window (16)", {"type": int, "default": 16}),
        (
            "--validation-stride",
            "every Nth validation window, for the calibration (4); test: every window",
            {"type": int, "default": 4},
        ),
        (
            "--calibration",
            "band variance scale per variable, or per step too",
            {"choices": CALIBRATIONS, "default": CALIBRATIONS[0]},
        ),
        ("--out", "report folder (default: the study's report/); recorded in the study"),
    )
    _add(
        command(
            "refit",
            "retrain a study's best configurations at the full budget",
            paths,
            trains,
            a_study,
        ),
        ("--top", "the best K configurations (1)", {"type": int, "default": 1}),
        ("--seeds", "seeds 0 .. S-1 of each (1)", {"type": int, "default": 1}),
        ("--budget", BUDGETS["paper"].describe(), {"choices": refit_budgets, "default": "paper"}),
    )
    _add(
        command(
            "reproduce", "the paper's experiment in full, per cell", paths_store, _options(quiet)
        ),
        (
            "--horizon",
            "; ".join(f"{k}: {h.about}" for k, h in HORIZONS.items()).replace("%", "%%"),
            {"choices": tuple(HORIZONS), "default": "3.5"},
        ),
        (
            "--cells",
            "the cells (all three)",
            {"nargs": "+", "choices": CELLS, "default": list(CELLS)},
        ),
        ("--seeds", "refit seeds of each winner (3)", {"type": int, "default": 3}),
        ("--samples", "MC realizations (200)", {"type": int, "default": 200}),
        ("--jobs", "worker processes for the grid (1)", {"type": int, "default": 1}),
        (
            "--results",
            "where the tables and figures are copied, to reproduce-<horizon>/",
            {"default": str(RESULTS)},
        ),
    )
    _add(
        command("score", "score a saved model on other records, with the baselines", paths),
        ("--model", "a .safetensors checkpoint"),
        ("--study", "or a study: its final (refit) model"),
        ("--config", "YAML whose data section names the other records", {"required": True}),
        ("--out", "CSV of the table"),
    )
    _add(
        command(
            "export", "export a study's final model, loadable without the study", paths, a_study
        ),
        (
            "--trial",
            "trial number (default: the best refit configuration's, else the best)",
            {"type": int},
        ),
        ("--seed", "its refit model of this seed (default: lowest validation loss)", {"type": int}),
        (
            "--format",
            "ckpt: .safetensors; export: .pt2; onnx: .onnx (default: from --out)",
            {"choices": tuple(FORMATS)},
        ),
        ("--out", "file to write (default: the study's exports/trial-N.<format>)"),
        ("--overwrite", "replace an existing file", {"action": "store_true"}),
    )
    _add(
        command("nowcast", "replay a record through an exported model", _options(quiet), epilog=""),
        ("--model", ".safetensors, .pt2 or .onnx", {"required": True}),
        ("--input", "CSV or Parquet record, any rate", {"required": True}),
        ("--out", "CSV of forecasts (one row per step)", {"required": True}),
        ("--plot", "PNG of forecasts against the truth"),
        ("--plot-step", "lead step to plot (30)", {"type": int, "default": 30}),
        ("--samples", "MC realizations (the model's, 200)", {"type": int}),
        ("--seed", "of the dropout masks (0)", {"type": int, "default": 0}),
        (
            "--static-band",
            "keep the calibrated band fixed (default: it adapts online)",
            {"action": "store_true"},
        ),
        ("--time-column", "the time column (time)", {"default": "time"}),
        ("--no-time-column", "rows evenly spaced at --sample-rate-hz", {"action": "store_true"}),
        ("--sample-rate-hz", "rate of a file without time", {"type": float}),
        ("--overwrite", "replace existing outputs", {"action": "store_true"}),
    )
    _add(
        command("dashboard", "serve optuna-dashboard on 127.0.0.1", paths_store),
        ("--study", "print the URL of this study's page"),
        ("--port", "(8080)", {"type": int, "default": 8080}),
    )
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
