"""Study definitions: search spaces, samplers, pruners and training budgets.

A study definition is a YAML file. Three ship inside the package (``hpo_nowcast/studies/``)
and are given by name: ``paper-grid``, ``paper-space``, ``wide-space``; any other is given by
its path. Every sampler option we rely on is set here explicitly, because Optuna's defaults
changed between 4.x and 5.x.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import optuna
import yaml

from hpo_nowcast.config import RunConfig
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import packaged_files, packaged_or_file

#: Search dimensions a study may tune, and the config section each belongs to.
PARAMETERS = {
    "num_layers": "model",
    "hidden_units": "model",
    "dropout": "model",
    "skip": "model",
    "learning_rate": "training",
}
INTEGER_PARAMETERS = {"num_layers", "hidden_units"}
Sampler = Literal["grid", "tpe", "gp", "random", "nsga2"]
SAMPLERS: tuple[str, ...] = ("grid", "tpe", "gp", "random", "nsga2")
#: What a study may minimize: the validation loss, and the on-board latency of one nowcast
#: (:mod:`hpo_nowcast.onboard.latency`); the loss always comes first.
OBJECTIVES: tuple[tuple[str, ...], ...] = (("val_loss",), ("val_loss", "latency"))


@dataclass(frozen=True)
class Dimension:
    """One tuned parameter: a list of choices, or a range (log-scaled if ``log``)."""

    name: str
    choices: tuple[Any, ...] | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False

    def suggest(self, trial: optuna.Trial) -> Any:
        if self.choices is not None:
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.name in INTEGER_PARAMETERS:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)


@dataclass(frozen=True)
class Ladder:
    """The grid's synchronous multi-fidelity rungs (successive halving, decided rung by rung).

    Rung 0 trains every point for ``rung_epochs`` epochs. Each later rung continues the best
    1/``reduction`` of the last (rounded up; ties go to the earlier point in the grid's order)
    from where it stopped, to ``growth`` times the last rung's epochs in all. Once at most
    ``finalists`` points are left, they train on to the budget's early stopping (its patience
    and ``max_epochs``). Early stopping watches every rung, so a finalist's training is the
    very run the full budget gives it (:mod:`hpo_nowcast.study.ladder`).
    """

    # The defaults passed the validation on the proxy (benchmarks/ladder_validation.py);
    # 20 epochs, a third kept and 3 finalists did not: at 60 epochs the wide models lead.
    rung_epochs: int = 40  # rung 0's epochs: two early-stopping patiences of the paper's
    reduction: int = 2  # each rung keeps the best 1/reduction of the last, rounded up
    growth: int = 3  # each rung trains to growth times the last rung's epochs, in all
    finalists: int = 6  # at most this many points train on to early stopping

    def __post_init__(self) -> None:
        if self.rung_epochs < 1 or self.reduction < 2 or self.growth < 1 or self.finalists < 1:
            raise ConfigError(
                "ladder: rung_epochs, growth and finalists must be at least 1, reduction at least 2"
            )

    def sizes(self, points: int) -> list[int]:
        """How many points each rung trains, rung 0 first; the last rung is the finalists'."""
        sizes = [points]
        while sizes[-1] > self.finalists:
            sizes.append(-(-sizes[-1] // self.reduction))  # ceil, in integers
        return sizes

    def epochs(self, rung: int, max_epochs: int) -> int:
        """The epochs in all at the end of a rung below the finalists' (at most max_epochs)."""
        return min(self.rung_epochs * self.growth**rung, max_epochs)

    def describe(self, points: int | None = None) -> str:
        sizes = "" if points is None else f" ({' -> '.join(map(str, self.sizes(points)))} points)"
        return (
            f"rung 0 trains every point {self.rung_epochs} epochs, each later rung the best "
            f"1/{self.reduction} to {self.growth} times the epochs, the last {self.finalists} "
            f"(at most) on to early stopping{sizes}"
        )


@dataclass(frozen=True)
class Budget:
    """How long each trial trains: the paper's settings, or far shorter for a first look."""

    name: str
    max_epochs: int
    patience: int
    train_stride: int  # step between training windows
    validation_stride: int = 1  # step between validation windows
    ladder: Ladder | None = None  # the grid in rungs (the finalists get the settings above)

    def describe(self) -> str:
        rungs = f"{self.ladder.describe()}; " if self.ladder is not None else ""
        return (
            f"budget {self.name}: {rungs}at most {self.max_epochs} epochs per trial, "
            f"early-stopping patience {self.patience}, "
            f"{_every(self.train_stride, 'training')} window, "
            f"{_every(self.validation_stride, 'validation')} window"
        )

    def fingerprint(self) -> dict[str, Any]:
        """What a study's fingerprint records of its budget."""
        fields = dataclasses.asdict(self)
        if fields["ladder"] is None:
            del fields["ladder"]  # budgets without rungs hash as before ladders existed
        return fields

    def apply(self, config: RunConfig) -> RunConfig:
        """The run config trained under this budget."""
        return config.replace(
            "data", train_stride=self.train_stride, validation_stride=self.validation_stride
        ).replace("training", max_epochs=self.max_epochs, patience=self.patience)


def _every(n: int, what: str) -> str:
    return (
        f"every {what}" if n == 1 else f"every { ({2: '2nd', 3: '3rd'}.get(n, f'{n}th')) } {what}"
    )


#: The budget ``refit`` trains a study's final model at, unless told or resuming another.
REFIT_BUDGET = "paper-stride2"
BUDGETS = {
    "quick": Budget("quick", max_epochs=12, patience=5, train_stride=8, validation_stride=4),
    "paper": Budget("paper", max_epochs=1000, patience=20, train_stride=1),
    # refit's default: the paper's budget on every 2nd training and validation window
    # (neighbours overlap 54 of 55 steps): half the epoch, for 1.002 times the validation
    # loss (benchmarks/results/train-stride-summary.csv); the guard and the scores still take
    # every window
    "paper-stride2": Budget(
        "paper-stride2", max_epochs=1000, patience=20, train_stride=2, validation_stride=2
    ),
    # the grid only: the paper's budget for the finalists of a ladder of rungs
    "paper-ladder": Budget(
        "paper-ladder", max_epochs=1000, patience=20, train_stride=1, ladder=Ladder()
    ),
}


@dataclass(frozen=True)
class StudyDefinition:
    """What a study searches and how: space, sampler, pruner, how many checkpoints to keep."""

    space: tuple[Dimension, ...]
    sampler: Sampler = "tpe"
    n_startup_trials: int = 8  # random trials before TPE or GP model the objective
    pruner: Literal["none", "median", "hyperband"] = "median"
    keep_best: int = 3  # checkpoints kept per study (two objectives: the front's); the rest go
    objectives: tuple[str, ...] = ("val_loss",)  # or (val_loss, latency): both minimized
    # after the search trials, this many of the best configurations train again at the
    # refit's budget, each a trial of the study's final rung (hpo_nowcast.study.final_rung)
    final_rung: int = 0

    @property
    def multi_objective(self) -> bool:
        return len(self.objectives) > 1

    def grid(self) -> list[dict[str, Any]]:
        """Every point of a grid space, in a fixed order."""
        if any(d.choices is None for d in self.space):
            raise ConfigError("a grid needs 'choices' for every dimension")
        names = [d.name for d in self.space]
        return [
            dict(zip(names, values, strict=True))
            for values in itertools.product(*(d.choices for d in self.space))
        ]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def packaged_definitions() -> dict[str, Path]:
    """The study definitions that ship with the package, by name (the file's stem)."""
    return packaged_files("studies")


def definition_file(space: str | Path) -> Path:
    """A study definition's file: a packaged one by name (``wide-space``), else a path."""
    return packaged_or_file(space, "studies", "study file")


def load_study_definition(space: str | Path) -> StudyDefinition:
    """Read a study definition, packaged (by name) or a YAML file; unknown keys and bad
    values name the file and the key."""
    path = definition_file(space)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({error})") from None
    try:
        return study_definition_from_dict(raw)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def study_definition_from_dict(raw: dict[str, Any]) -> StudyDefinition:
    known = {f.name for f in dataclasses.fields(StudyDefinition)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"unknown key '{unknown[0]}' (known: {', '.join(sorted(known))})")
    space = raw.get("space")
    if not isinstance(space, dict) or not space:
        raise ConfigError("space: a mapping of parameter -> {choices: [...]} or {low, high}")
    dimensions = []
    for name, spec in space.items():
        if name not in PARAMETERS:
            raise ConfigError(
                f"space.{name}: not a tunable parameter (tunable: {', '.join(PARAMETERS)})"
            )
        if not isinstance(spec, dict) or set(spec) - {"choices", "low", "high", "log"}:
            raise ConfigError(f"space.{name}: give choices: [...] or low, high (and log)")
        if "choices" in spec:
            if not isinstance(spec["choices"], list) or not spec["choices"]:
                raise ConfigError(f"space.{name}.choices: a non-empty list")
            dimensions.append(Dimension(name, choices=tuple(spec["choices"])))
            continue
        low, high = spec.get("low"), spec.get("high")
        if not all(isinstance(v, int | float) for v in (low, high)) or not low < high:
            raise ConfigError(f"space.{name}: low and high must be numbers with low < high")
        if name == "dropout" and low <= 0:
            raise ConfigError("space.dropout.low: must be above 0 (the MC band needs dropout)")
        dimensions.append(Dimension(name, low=low, high=high, log=bool(spec.get("log", False))))
    values = {k: v for k, v in raw.items() if k != "space"}
    if "objectives" in values:
        values["objectives"] = _objectives(values["objectives"])
    definition = StudyDefinition(space=tuple(dimensions), **values)
    if definition.sampler not in SAMPLERS:
        raise ConfigError(f"sampler: {definition.sampler!r} is not one of {', '.join(SAMPLERS)}")
    if definition.pruner not in ("none", "median", "hyperband"):
        raise ConfigError(f"pruner: {definition.pruner!r} is not one of none, median, hyperband")
    if definition.multi_objective and definition.pruner != "none":
        raise ConfigError(
            "pruner: none with two objectives (Optuna prunes by one intermediate value; a "
            "trial over the latency limit is pruned before it trains, see --max-latency-ms)"
        )
    if definition.multi_objective and definition.sampler in ("grid", "gp"):
        raise ConfigError(f"sampler {definition.sampler}: one objective only (use tpe or nsga2)")
    if definition.final_rung < 0 or (
        definition.final_rung and (definition.multi_objective or definition.sampler == "grid")
    ):
        raise ConfigError(
            "final_rung: a count of at least 0, for a sampled one-objective study (the grid's "
            "own rungs: --budget paper-ladder)"
        )
    if definition.keep_best < 1 or definition.n_startup_trials < 0:
        raise ConfigError("keep_best must be at least 1 and n_startup_trials at least 0")
    return definition


def _objectives(raw: Any) -> tuple[str, ...]:
    objectives = tuple(raw) if isinstance(raw, list) else None
    if objectives not in OBJECTIVES:
        known = " or ".join(f"[{', '.join(o)}]" for o in OBJECTIVES)
        raise ConfigError(f"objectives: {raw!r}; give {known}")
    return objectives


def make_sampler(sampler: str, n_startup_trials: int, seed: int) -> optuna.samplers.BaseSampler:
    """The sampler with every option we rely on set explicitly (grid: see study.py); TPE and
    NSGA-II serve one objective or two."""
    if sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(
            population_size=max(n_startup_trials, 2),  # the first generation is random
            mutation_prob=None,  # 1 / number of parameters, Optuna's default since 2.x
            crossover=optuna.samplers.nsgaii.UniformCrossover(swapping_prob=0.5),
            crossover_prob=0.9,
            seed=seed,
        )
    if sampler == "tpe":
        return optuna.samplers.TPESampler(
            n_startup_trials=n_startup_trials,
            n_ei_candidates=24,
            multivariate=True,  # Optuna 5's default; pinned since 4.x defaulted to False
            group=False,
            constant_liar=True,  # workers running side by side do not all pick one point
            seed=seed,
        )
    if sampler == "gp":
        return optuna.samplers.GPSampler(
            n_startup_trials=n_startup_trials, deterministic_objective=False, seed=seed
        )
    # random, and the grid: its points are enqueued, the sampler only fills nothing in.
    return optuna.samplers.RandomSampler(seed=seed)


def make_pruner(pruner: str) -> optuna.pruners.BasePruner:
    if pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=3)
    if pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=3, reduction_factor=3)
    return optuna.pruners.NopPruner()


def apply_params(config: RunConfig, params: dict[str, Any]) -> RunConfig:
    """The run config with a trial's parameters filled in."""
    for section in ("model", "training"):
        changes = {k: v for k, v in params.items() if PARAMETERS[k] == section}
        if changes:
            config = config.replace(section, **changes)
    return config
