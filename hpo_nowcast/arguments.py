"""Every command's options: ``hpo-nowcast``'s argument parser.

Shared options come from parent parsers (the paths of :mod:`hpo_nowcast.paths`, the
accelerator, the progress bar, the study); every set of choices comes from the module that
owns it. :func:`run_paths` is where the environment's two variables become paths: no module
of the library reads them. :func:`parse_command_line` does the same for the surrogate's
cache folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

from hpo_nowcast.config import ACCELERATORS, CELLS, TIME_FORMATS, RunConfig, load_config
from hpo_nowcast.paths import ARTIFACTS, DEFAULT_RUNS, RESULTS, STORAGE_FILE, RunPaths, portable

#: The environment variable that moves the runs root, as --runs does.
RUNS_VARIABLE = "HPO_NOWCAST_RUNS"
#: The environment variable that names the artifact store, as --artifacts does.
STORE_VARIABLE = "HPO_NOWCAST_ARTIFACTS"
#: The environment variable that moves the surrogate's cache of generated seas.
CACHE_VARIABLE = "HPO_NOWCAST_CACHE"

PRECEDENCE = (
    f"Paths: an explicit --storage or --artifacts wins, then --runs, then ${RUNS_VARIABLE}, "
    f"then ./{DEFAULT_RUNS.as_posix()} under the working directory. The runs root holds the "
    f"storage ({STORAGE_FILE}), the artifact store ({ARTIFACTS}/) and one folder per study; "
    f"${STORE_VARIABLE} stands for --artifacts (a folder, or s3://bucket/prefix). A model "
    "names its records relative to the working directory: run a study's later commands, on "
    "any host, from a folder that holds them at the same relative path."
)


class _WholeNames(argparse.HelpFormatter):
    """Help wrapped at spaces only, so names such as ``hybrid-rung-space`` stay whole."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return textwrap.fill(
            " ".join(text.split()),
            width,
            initial_indent=indent,
            subsequent_indent=indent,
            break_on_hyphens=False,
        )


def run_paths(args: argparse.Namespace, environment=os.environ) -> RunPaths:
    """The run paths of a command's --runs, --storage, --artifacts and --s3-endpoint, with
    ``$HPO_NOWCAST_RUNS`` and ``$HPO_NOWCAST_ARTIFACTS`` where the options are not given."""
    given = {k: getattr(args, k, None) for k in ("runs", "storage", "artifacts", "s3_endpoint")}
    return RunPaths.resolve(
        runs=given["runs"] or environment.get(RUNS_VARIABLE),
        storage=given["storage"],
        artifacts=given["artifacts"] or environment.get(STORE_VARIABLE),
        s3_endpoint=given["s3_endpoint"],
    )


def parse_command_line(argv: list[str] | None, environment=os.environ) -> argparse.Namespace:
    """The command's arguments, with ``command_line``, the command as typed; and generated
    seas cached where ``$HPO_NOWCAST_CACHE`` says, if it is set (the library reads no
    environment variable)."""
    import shlex

    from hpo_nowcast.data.seakeeping import use_cache_folder

    if folder := environment.get(CACHE_VARIABLE):
        use_cache_folder(folder)
    args = build_parser().parse_args(argv)
    args.command_line = shlex.join(["hpo-nowcast", *(sys.argv[1:] if argv is None else argv)])
    return args


def artifact_store(paths: RunPaths):
    """The command's one artifact store, built from its paths and passed to what it calls."""
    from hpo_nowcast.study.artifacts import ArtifactStore

    return ArtifactStore.of(paths)


def run_config(path: str | None) -> RunConfig:
    """The run config of ``--config``; its records named relative to the working directory
    where they lie under it (records by name), else absolute: a checkpoint that records them
    finds the copy of whichever host runs from a folder that holds them at the same place."""
    if not path:
        return RunConfig()
    config = load_config(Path(path).absolute())
    records, here = config.data.records, Path.cwd()
    if records is None:
        return config

    def named(value: str) -> str:
        return portable(value, here) if Path(value).is_relative_to(here) else value

    files = tuple(named(f) for f in records.files)
    folder = None if records.folder is None else named(records.folder)
    return config.replace("data", records=dataclasses.replace(records, files=files, folder=folder))


_OVERRIDES = {  # train's options that replace a config key, by section
    "model": ("cell", "skip", "skip_training", "skip_ridge"),
    "training": ("max_epochs", "seed", "patience", "threads"),
    "baselines": ("linear_ridge",),
}


def command_config(args: argparse.Namespace) -> RunConfig:
    """The run config of ``--config`` with the command's ``--accelerator``, if it has one."""
    config = run_config(args.config)
    accelerator = getattr(args, "accelerator", None)
    return config if accelerator is None else config.replace("training", accelerator=accelerator)


def train_config(args: argparse.Namespace) -> RunConfig:
    """``train``'s run config: :func:`command_config` with the options that replace keys."""
    config = command_config(args)
    for section, keys in _OVERRIDES.items():
        given = {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}
        config = config.replace(section, **given) if given else config
    return config


def write_versions(result: Path | str, args: argparse.Namespace) -> Path:
    """Record beside a result file the command that wrote it and the package versions."""
    from hpo_nowcast.paths import write_versions as write

    return write(result, args.command_line)


RIDGE_HELP = (
    "auto (the default): chosen on the validation windows, per target variable, over 0 "
    "(least squares) and 1e-16 to 1e-1 in decades; or a number, which fixes it"
)


def ridge(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'auto' or a number, not {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError("a ridge is non-negative")
    return value


def delimiter(text: str) -> str:
    """A CSV delimiter as typed on a command line: one character, or 'tab' (or '\\t')."""
    text = {"tab": "\t", "\\t": "\t"}.get(text, text)
    if len(text) != 1:
        raise argparse.ArgumentTypeError(f"one character or 'tab', not {text!r}")
    return text


def _options(*specs: tuple) -> argparse.ArgumentParser:
    """A parent parser of shared options, each ``(flag, help, keyword arguments)``."""
    parent = argparse.ArgumentParser(add_help=False)
    for flag, text, *extra in specs:
        parent.add_argument(flag, help=text, **(extra[0] if extra else {}))
    return parent


class Deprecated(argparse.Action):
    """An option's old spelling: it sets the new option's value and says that it is old."""

    def __init__(self, *args, new: str, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"warning: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def _add(command: argparse.ArgumentParser, *specs: tuple) -> argparse.ArgumentParser:
    for flag, text, *extra in specs:
        command.add_argument(flag, help=text, **(extra[0] if extra else {}))
    return command


def build_parser() -> argparse.ArgumentParser:
    """Every command and its options; ``p`` holds what several commands share."""
    from hpo_nowcast.study.definitions import BUDGETS

    runs = (
        "--runs",
        f"runs root: storage, artifact store, a folder per study, train/ and compare-*/ "
        f"(default: ${RUNS_VARIABLE}, else ./{DEFAULT_RUNS.as_posix()})",
        {"metavar": "DIR"},
    )
    storage = ("--storage", f"Optuna storage URL (default: <runs root>/{STORAGE_FILE})")
    store = (
        "--artifacts",
        "Optuna artifact store: a folder, or s3://bucket/prefix (default: next to an SQLite "
        "storage, else <runs root>/artifacts)",
        {"metavar": "DIR|URL"},
    )
    endpoint = (
        "--s3-endpoint",
        "the S3 endpoint URL of an s3:// artifact store (default: boto3's own, from its "
        "environment and config files)",
        {"metavar": "URL"},
    )
    quiet = ("--no-progress", "no progress bar", {"action": "store_true"})
    accelerator = (
        "--accelerator",
        "where to train and sample: cpu (the default, what the 2-CPU budgets assume), gpu "
        "(CUDA), or auto (a GPU where there is one)",
        {"choices": ACCELERATORS},
    )
    p = SimpleNamespace(quiet=quiet)
    p.runs_only, p.paths, p.paths_store = (
        _options(runs),
        _options(runs, storage),
        _options(*(runs, storage, store, endpoint)),  # the store's options: one list
    )
    p.trains = _options(accelerator, quiet)
    p.a_study = _options(("--study", "study name, e.g. gru-tpe-quick", {"required": True}))
    p.config = ("--config", "YAML run config (default: embedded data, the paper's best model)")
    p.refit_budgets = tuple(b for b, budget in BUDGETS.items() if budget.ladder is None)
    parser = argparse.ArgumentParser(
        formatter_class=_WholeNames,
        prog="hpo-nowcast",
        description="Hyperparameter studies for recurrent seq2seq ship-motion nowcasting.",
        epilog=PRECEDENCE,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True)

    def command(name: str, text: str, *parents, epilog: str = PRECEDENCE):
        return commands.add_parser(
            name, help=text, parents=list(parents), epilog=epilog, formatter_class=_WholeNames
        )

    from hpo_nowcast.data.conditions import packaged_conditions

    data = commands.add_parser("data", help="the embedded surrogate's sea conditions")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    condition = (
        "--condition",
        f"sea condition: {', '.join(sorted(packaged_conditions()))}, or a YAML file (paper)",
        {"metavar": "NAME|FILE"},
    )
    generate = data_commands.add_parser("generate", help="write the surrogate's runs as CSV")
    _add(
        generate,
        ("--out", "folder for run1.csv .. run8.csv", {"required": True}),
        condition,
        ("--seed", "random phases (5415)", {"type": int, "default": 5415}),
        ("--rate-hz", "down-sample (causally) to this rate (129.2 Hz)", {"type": float}),
        ("--overwrite", "replace existing files", {"action": "store_true"}),
    )
    stats = data_commands.add_parser("stats", help="print the surrogate's statistics")
    _add(stats, condition, ("--seed", "random phases (5415)", {"type": int, "default": 5415}))

    _training_commands(command, p)
    _model_commands(command, p)
    _experiment_commands(command, p)
    _deployment_commands(command, p)
    return parser


def _training_commands(command, p: SimpleNamespace) -> None:
    """train, study and compare."""
    from hpo_nowcast.study.definitions import BUDGETS, SAMPLERS
    from hpo_nowcast.study.stopping import Noise

    _add(
        command("train", "train one network and report its NRMSE", p.runs_only, p.trains),
        ("--cell", "recurrent cell (default: the config's)", {"choices": CELLS}),
        p.config,
        (
            "--skip",
            "linear: the hybrid, a linear map plus the network",
            {"choices": ("none", "linear")},
        ),
        ("--skip-training", "train the hybrid's linear part?", {"choices": ("frozen", "joint")}),
        ("--skip-ridge", f"the hybrid's linear map: {RIDGE_HELP}", {"type": ridge}),
        ("--linear-ridge", f"the linear baseline: {RIDGE_HELP}", {"type": ridge}),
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
            p.paths_store,
            p.trains,
            epilog=PRECEDENCE + " The study's checkpoints go to <runs root>/<study name>/.",
        ),
        ("--cell", "recurrent cell (gru)", {"choices": CELLS, "default": "gru"}),
        (
            "--sampler",
            "tpe (default), gp, random, nsga2 or grid",
            {"choices": SAMPLERS, "default": "tpe"},
        ),
        ("--n-trials", "sampled trials (default 24; grid: all)", {"type": int}),
        ("--timeout", "stop starting trials after this many s", {"type": float}),
        ("--study-name", "default <cell>-<sampler>-<budget>[-space][-config][-seedS]"),
        p.config,
        (
            "--space",
            "a packaged study definition by name (hybrid-rung-space: with a final rung, "
            "hybrid-space, paper-grid, hybrid-grid, paper-space, wide-space, wide-latency: two "
            "objectives) or a YAML file (default: paper-grid for the grid, nsga2: "
            "wide-latency, else hybrid-rung-space)",
        ),
        (
            "--budget",
            "; ".join(b.describe() for b in BUDGETS.values()),
            {"choices": tuple(BUDGETS), "default": "quick"},
        ),
        ("--seed", "the study's training and sampler seed (0)", {"type": int, "default": 0}),
        ("--jobs", "worker processes of one torch thread each (1)", {"type": int, "default": 1}),
        ("--max-latency-ms", "two objectives: prune trials slower, untrained", {"type": float}),
        (
            "--stop-below-noise",
            "end the study once its regret bound is below this noise of the objective: a "
            "number, or a share of the best value (3%%); see docs/studies.md",
            {"type": Noise.parse, "metavar": "NOISE"},
        ),
    )
    _compare_command(command, p)


def _compare_command(command, p: SimpleNamespace) -> None:
    from hpo_nowcast.experiments.compare import COMPARED, SPACES

    _add(
        command(
            "compare",
            "grid, random, TPE and GP at equal CPU seconds, over seeds, in two spaces",
            p.paths,
            p.trains,
        ),
        ("--cell", "recurrent cell (gru)", {"choices": CELLS, "default": "gru"}),
        ("--seeds", "runs per method and space (5)", {"type": int, "default": 5}),
        ("--budget", "of every trial (quick)", {"choices": ("quick", "paper"), "default": "quick"}),
        (
            "--methods",
            "the methods given the grid's CPU seconds",
            {"nargs": "+", "choices": COMPARED, "default": list(COMPARED)},
        ),
        (
            "--spaces",
            "paper: the paper's model and space; default: the main job's hybrid space",
            {"nargs": "+", "choices": tuple(SPACES), "default": list(SPACES)},
        ),
        ("--max-trials", "a cap on one run's trials (240)", {"type": int, "default": 240}),
        (
            "--noise",
            "the objective's seed noise (benchmarks/objective_noise.py's CSV), for the table",
            {"metavar": "CSV"},
        ),
        p.config,
        ("--out", "folder of the table and figure (default <runs root>/compare-CELL-BUDGET)"),
        ("--report-only", "train nothing: the runs made so far", {"action": "store_true"}),
    )


def _model_commands(command, p: SimpleNamespace) -> None:
    """evaluate and refit."""
    from hpo_nowcast.evaluation.band import CALIBRATIONS
    from hpo_nowcast.study.definitions import BUDGETS, REFIT_BUDGET

    _add(
        command(
            "evaluate",
            "MC-dropout evaluation of a study's best trials",
            p.paths_store,
            p.trains,
            p.a_study,
        ),
        (
            "--top",
            "evaluate the best K trials (1; two objectives: the front's, by loss)",
            {"type": int, "default": 1},
        ),
        ("--trial", "evaluate this trial instead", {"type": int}),
        (
            "--refit-seed",
            "its refit model of this seed (default: lowest validation loss)",
            {"type": int},
        ),
        ("--samples", "MC realizations (200)", {"type": int, "default": 200}),
        ("--seed", "seed of the dropout masks (0)", {"type": int, "default": 0}),
        ("--reseed", "first refit each trial with this many seeds", {"type": int, "default": 0}),
        ("--refit-budget", "of --reseed", {"choices": p.refit_budgets, "default": REFIT_BUDGET}),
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
            p.paths_store,
            p.trains,
            p.a_study,
        ),
        (
            "--top",
            "the best K configurations (1; two objectives: the front's, by loss)",
            {"type": int, "default": 1},
        ),
        ("--seeds", "seeds 0 .. S-1 of each (1)", {"type": int, "default": 1}),
        (
            "--budget",
            f"default {REFIT_BUDGET} ({BUDGETS[REFIT_BUDGET].describe()}), or the budget of "
            "the refit this one resumes; paper: every window",
            {"choices": p.refit_budgets},
        ),
        (
            "--jobs",
            "models trained at once, one torch thread each (1)",
            {"type": int, "default": 1},
        ),
    )


def _experiment_commands(command, p: SimpleNamespace) -> None:
    """reproduce and score."""
    from hpo_nowcast.experiments.reproduce_plan import HORIZONS

    _add(
        command(
            "reproduce",
            "the paper's experiment in full, per cell",
            p.paths_store,
            p.trains,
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
        (
            "--jobs",
            "worker processes for the grid and the refit seeds (1)",
            {"type": int, "default": 1},
        ),
        (
            "--window-stride",
            "every Nth training window, grid and refit (1: every one, the paper's)",
            {"type": int, "default": 1},
        ),
        (
            "--train-stride",  # evaluate's --train-stride is another thing: its MC subsample
            "deprecated spelling of --window-stride",
            {"type": int, "dest": "window_stride", "action": Deprecated, "new": "--window-stride"},
        ),
        (
            "--rung-epochs",
            "the ladder's rung 0 in epochs (40, validated at 20 s; see docs/reproduce.md)",
            {"type": int},
        ),
        (
            "--results",
            "where the tables and figures are copied, to reproduce-<horizon>/",
            {"default": str(RESULTS)},
        ),
    )
    _add(
        command("score", "score a saved model on other records, with the baselines", p.paths_store),
        ("--model", "a .safetensors checkpoint"),
        ("--study", "or a study: its final (refit) model"),
        ("--config", "YAML whose data section names the other records", {"required": True}),
        ("--out", "CSV of the table"),
        (
            "--no-on-board",
            "leave out the 'on board' column (every run streamed through the Nowcaster)",
            {"action": "store_true"},
        ),
    )


def _deployment_commands(command, p: SimpleNamespace) -> None:
    """export, nowcast and dashboard."""
    from hpo_nowcast.onboard.formats import FORMATS

    _add(
        command(
            "export",
            "export a study's final model, loadable without the study",
            p.paths_store,
            p.a_study,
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
        (
            "--max-latency-ms",
            "two objectives: the most accurate trial on the front whose nowcast's p99 "
            "latency, measured here now, is at most this many ms",
            {"type": float},
        ),
    )
    _add(
        command(
            "nowcast", "replay a record through an exported model", _options(p.quiet), epilog=""
        ),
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
        ("--delimiter", "CSV delimiter or 'tab' (detected, except ';')", {"type": delimiter}),
        ("--decimal", "decimal character (detected)", {"choices": (".", ",")}),
        ("--skip-rows", "rows under the header to skip, such as units (0)", {"type": int}),
        ("--time-format", "time as seconds or ISO clock strings", {"choices": TIME_FORMATS}),
        ("--overwrite", "replace existing outputs", {"action": "store_true"}),
    )
    _add(
        command("dashboard", "serve optuna-dashboard on 127.0.0.1", p.paths_store),
        ("--study", "print the URL of this study's page"),
        ("--port", "(8080)", {"type": int, "default": 8080}),
    )


def options_from(cls, args: argparse.Namespace, **given):
    """A ``cls`` (a dataclass of options) from the command's options of the same names."""
    names = {f.name for f in dataclasses.fields(cls)} - set(given)
    return cls(
        **{n: getattr(args, n) for n in names if getattr(args, n, None) is not None}, **given
    )
