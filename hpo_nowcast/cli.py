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

from hpo_nowcast.arguments import (
    artifact_store,
    command_config,
    options_from,
    parse_command_line,
    run_config,
    run_paths,
    train_config,
    write_versions,
)
from hpo_nowcast.errors import NowcastError, interrupt_on_stop_signals, storage_lost
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.tables import markdown_table


def cmd_data_generate(args: argparse.Namespace) -> int:
    """Write the embedded surrogate's runs as CSV records, in the format users bring."""
    from hpo_nowcast.data.records import surrogate_records, write_records

    runs = surrogate_records(args.seed, args.rate_hz, condition=args.condition)
    written = write_records(runs, Path(args.out), args.overwrite)
    for run, path in zip(runs, written, strict=True):
        print(f"wrote {path} ({len(run.values)} samples at {run.rate_hz:.4g} Hz)")
    return 0


def cmd_data_stats(args: argparse.Namespace) -> int:
    """Print the statistics of the embedded surrogate's runs."""
    from hpo_nowcast.data.conditions import describe

    line, table = describe(args.seed, args.condition)
    print(line)
    print(markdown_table(table, ".3f", missing=""))  # NaN: not applicable
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train one network and report its NRMSE next to persistence and the linear map."""
    from hpo_nowcast.models.train_run import format_table, train_run

    config = train_config(args)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else run_paths(args).train(config.model.cell, stamp)
    run = train_run(config, out, not args.no_plain, progress=not args.no_progress, stamp=stamp)
    print("NRMSE (the paper's definition; dropout off):")
    print(format_table(run.table))
    print(f"checkpoint: {run.checkpoint}; versions: {write_versions(out / 'nrmse.csv', args)}")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run or resume an Optuna study of one cell: the paper's grid or Bayesian optimization."""
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.study.plan import plan_study
    from hpo_nowcast.study.run import run_study
    from hpo_nowcast.study.stopping import StopBelowNoise
    from hpo_nowcast.study.tables import summarize

    config = command_config(args)
    paths = run_paths(args)
    store = artifact_store(paths)
    plan = plan_study(
        config,
        args.cell,
        sampler=args.sampler,
        budget=args.budget,
        seed=args.seed,
        space=args.space,
        paths=paths,
        name=args.study_name,
        # a study of other data is another study: its config names it
        data_label=Path(args.config).stem if args.config else "",
        max_latency_ms=args.max_latency_ms,
        store=store,
    )
    storage = plan.storage_url
    print(
        f"study {plan.name}: {plan.sampler} over {plan.space}, {plan.describe()}; storage {storage}"
    )
    data = prepare_data(plan.config.data)
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # our log line per trial says it
    study = run_study(
        plan,
        data,
        n_trials=args.n_trials,
        timeout=args.timeout,
        progress=not args.no_progress,
        jobs=args.jobs,
        callbacks=[StopBelowNoise(args.stop_below_noise)] if args.stop_below_noise else None,
    )
    summary = summarize(study)
    if len(summary.table):
        print(markdown_table(summary.table, ".5g", index=False, missing=""))
    for line in summary.describe(plan.paths, store):
        print(line)
    if summary.baselines:
        linear, held = summary.baselines["linear"], summary.baselines["persistence"]
        print(
            f"baselines on the same validation windows: linear map {linear:.5f} "
            f"({summary.baselines['linear_ridge']}), persistence "
            + ("n/a" if held is None else f"{held:.5f}")
        )
    if summary.best is not None:
        how = (
            "more seeds of the final rung's best, its own model as seed 0"
            if plan.definition.final_rung
            else "the best trial trained at the full budget"
        )
        print(
            f"next: hpo-nowcast refit --study {plan.name} --seeds 3 ({how}: the study's "
            "final model), then evaluate and export"
        )
    d = "" if store.location.startswith("s3://") else f"--artifact-dir {store.location} "
    print(f"optuna-dashboard {storage} {d}(or: hpo-nowcast dashboard --study {plan.name})")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """Grid, random, TPE and GP at equal CPU seconds: table, CSV and figure."""
    import optuna

    from hpo_nowcast.experiments.compare import ComparisonPlan, run_comparison
    from hpo_nowcast.experiments.compare_report import read_noise, write_comparison

    seeds, methods, spaces = tuple(range(args.seeds)), tuple(args.methods), tuple(args.spaces)
    plan = ComparisonPlan(args.cell, args.budget, seeds, methods, spaces, args.max_trials)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    started = time.perf_counter()
    paths = run_paths(args)
    config = command_config(args)
    out = Path(args.out) if args.out else paths.comparison(args.cell, args.budget)
    parts, progress, only = paths.comparison_parts(out), not args.no_progress, args.report_only
    histories, budgets = run_comparison(
        plan, config, paths, progress=progress, report_only=only, parts=parts
    )
    noise = read_noise(Path(args.noise)) if args.noise else None
    files = write_comparison(histories, budgets, out, noise=noise)
    files.append(write_versions(files[0], args))
    print(f"{len(histories)} runs in {time.perf_counter() - started:.0f} s (this call)")
    print(files[1].read_text().strip() + f"\nwrote {', '.join(map(str, files))}")
    return 0


def _load_study(paths: RunPaths, name: str):
    from hpo_nowcast.study.lookups import load_study

    return load_study(paths, name)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """MC-dropout evaluation of a study's best trials: tables, figures, calibration, artifacts."""
    from hpo_nowcast.study.attrs import study_paths
    from hpo_nowcast.study.evaluate import EvaluationOptions, evaluate_study
    from hpo_nowcast.study.lookups import best_trials, complete_trial
    from hpo_nowcast.study.refit import refit_study
    from hpo_nowcast.study.refit_record import refit_rows

    paths = run_paths(args)
    store = artifact_store(paths)
    study, storage = _load_study(paths, args.study)
    reseed = None
    if args.reseed:  # the same code as hpo-nowcast refit
        refit = refit_study(
            study,
            store,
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
    options = options_from(EvaluationOptions, args)
    result = evaluate_study(
        study=study,
        storage=storage,
        paths=paths,
        trials=chosen,
        options=options,
        refit_seed=args.refit_seed,
        out=Path(args.out) if args.out else None,
        reseed=reseed,
        command=args.command_line,
        progress=not args.no_progress,
        store=store,
    )
    print(f"NRMSE (MC mean; every {args.train_stride}th training window, every test window):")
    print(markdown_table(result.table2))
    if reseed is not None:
        print(markdown_table(reseed, ".5f", index=False))
    print(
        f"report: {result.report}, {write_versions(result.report, args).name} "
        f"({result.seconds:.0f} s, peak {result.peak_mib:.0f} MiB); artifacts in {result.store}"
    )
    print(f"dashboard: hpo-nowcast dashboard --study {args.study}")
    return 0


def cmd_refit(args: argparse.Namespace) -> int:
    """Retrain a study's best configurations at the full budget: the study's final model."""
    import optuna

    from hpo_nowcast.study.attrs import study_paths
    from hpo_nowcast.study.refit import refit_study
    from hpo_nowcast.study.refit_record import describe

    paths = run_paths(args)
    study, _ = _load_study(paths, args.study)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    result = refit_study(
        study,
        artifact_store(paths),
        top=args.top,
        seeds=args.seeds,
        budget=args.budget,
        progress=not args.no_progress,
        paths=study_paths(study, paths),
        accelerator=args.accelerator,
        jobs=args.jobs,
    )
    write_versions(result.path, args)
    print(f"refit of {args.study}: {result.trained} model(s) trained now; record {result.path}")
    for trial, table in result.tables.items():
        seeds = table.attrs["seeds"]
        print(f"trial {trial} ({len(seeds)} seed(s) {seeds}), test NRMSE, dropout off:")
        print(markdown_table(table, ".4g"))
    print(f"linear: the linear map, {result.record.linear}")
    print(f"final model: {describe(result.record, result.record.choose())}")
    print(f"next: hpo-nowcast evaluate --study {args.study} (it takes the refit model)")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """The paper's experiment: grid per cell at the multi-fidelity paper budget, refit, MC."""
    import optuna

    from hpo_nowcast.experiments.reproduce import reproduce
    from hpo_nowcast.experiments.reproduce_plan import plan_reproduction
    from hpo_nowcast.study.evaluate import EvaluationOptions

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    keys = ("seeds", "jobs", "rung_epochs", "accelerator")
    settings = {k: getattr(args, k) for k in keys} | {"train_stride": args.window_stride}
    evaluation = EvaluationOptions(samples=args.samples)
    plan = plan_reproduction(args.horizon, tuple(args.cells), evaluation=evaluation, **settings)
    paths = run_paths(args)
    result = reproduce(
        plan, paths, Path(args.results), progress=not args.no_progress, store=artifact_store(paths)
    )
    print(markdown_table(result.table2))
    for folder in filter(None, (result.report.parent, result.results)):
        write_versions(folder / "reproduce.md", args)
    print(f"report: {result.report}; copied to {result.results}")
    print(f"{result.record.seconds() / 3600:.2f} h in all, summed over resumed calls")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    """Score a saved model on other records, next to the baselines fitted as it was."""
    from hpo_nowcast.onboard.replay import score_with_on_board

    if (args.model is None) == (args.study is None):
        raise NowcastError("score: give --model PATH or --study NAME (its final model)")
    model = args.model
    if args.study is not None:
        from hpo_nowcast.study.lookups import final_trial, model_source

        paths = run_paths(args)
        study, _ = _load_study(paths, args.study)
        store = artifact_store(paths)
        trial = final_trial(study, store)
        model, taken = model_source(study, trial, store)
        print(f"scoring trial {trial.number}: {taken}")
    records = run_config(args.config).data
    result, on_board = score_with_on_board(model, records, on_board=not args.no_on_board)
    print(result.describe() + ("" if on_board is None else "\n" + on_board.describe()))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        result.table.to_csv(args.out, float_format="%.6g")
        print(f"wrote {args.out} and {write_versions(args.out, args)}")
    return 0


def cmd_dashboard(args: argparse.Namespace) -> int:
    """Serve optuna-dashboard on the studies' storage and artifact store, on 127.0.0.1."""
    from hpo_nowcast.dashboard import serve

    paths = run_paths(args)
    serve(paths, artifact_store(paths), study=args.study, port=args.port)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export a study's best (or given) trial: self-describing, loadable without the study."""
    from hpo_nowcast.onboard.formats import format_of
    from hpo_nowcast.study.export import export_study_model

    paths = run_paths(args)
    study, _ = _load_study(paths, args.study)
    result = export_study_model(
        study,
        paths,
        artifact_store(paths),
        trial=args.trial,
        seed=args.seed,
        out=Path(args.out) if args.out else None,
        kind=args.format,
        overwrite=args.overwrite,
        max_latency_ms=args.max_latency_ms,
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

    from hpo_nowcast.onboard.replay import ReplayOptions, forecast_frame, plot_replay, replay_record

    for existing in filter(None, (args.out, args.plot)):
        if Path(existing).exists() and not args.overwrite:
            raise NowcastError(f"{existing}: exists; choose another file or pass --overwrite")
    options = options_from(
        ReplayOptions,
        args,
        adapt=not args.static_band,
        time_column=None if args.no_time_column else args.time_column,
    )
    with tqdm(unit="sample", disable=args.no_progress) as bar:
        replay = replay_record(args.model, args.input, options, progress=bar.update)
    print("\n".join(replay.describe()))
    forecasts, steps = replay.forecasts, replay.nowcaster.decoder_steps
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame = forecast_frame(forecasts, replay.nowcaster.targets)
    frame.to_csv(out, index=False, float_format="%.6g")
    write_versions(out, args)
    print(
        f"wrote {out}: {len(forecasts)} forecasts of {steps} steps ({replay.seconds:.1f} s, "
        f"{1000 * replay.seconds / len(forecasts):.1f} ms per forecast)"
    )
    if replay.coverage():
        print(f"band coverage over the replay (% of truths inside +-2 sigma): {replay.coverage()}")
    if replay.fallbacks():
        print(replay.fallbacks())
    if args.plot:
        print(f"plot: {plot_replay(replay, Path(args.plot), args.plot_step)}")
    return 0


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


_NOISY_LOGGERS = {  # Lightning's banners, and the exporters' chatter: not our news
    **dict.fromkeys(("lightning.pytorch", "lightning.fabric", "lightning"), logging.WARNING),
    **dict.fromkeys(("torch.onnx", "torch.export", "torch._export", "onnxscript"), logging.ERROR),
}
_IGNORED_WARNINGS = (
    {"module": "torch.onnx"},
    {"module": "onnxscript"},
    {"message": ".*does not have many workers.*"},
    {"message": ".*LeafSpec.*"},
    {"message": ".*were assigned during export.*|.*_check_is_size.*"},  # torch's own export
    {"message": ".*experimental.*"},
)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hpo-nowcast`` script."""
    args = parse_command_line(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    for noisy, level in _NOISY_LOGGERS.items():
        logging.getLogger(noisy).setLevel(level)
    for filters in _IGNORED_WARNINGS:
        warnings.filterwarnings("ignore", **filters)
    interrupt_on_stop_signals()
    try:
        key = " ".join(filter(None, (args.command, getattr(args, "data_command", None))))
        return _COMMANDS[key](args)
    except NowcastError as error:
        print(f"hpo-nowcast: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hpo-nowcast: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except Exception as error:  # a storage server gone in mid-run: one line, not SQL
        if (line := storage_lost(error)) is None:
            raise
        print(f"hpo-nowcast: error: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
