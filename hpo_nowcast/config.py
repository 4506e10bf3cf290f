"""Typed configuration for data, model and training: YAML in, validated frozen dataclasses out.

YAML is turned into dataclasses once, here, at the edge. Unknown keys, wrong types and values
out of range raise :class:`ConfigError` naming the file and the dotted key
(``configs/x.yaml: data.encoder_steps: ...``). Nothing past this module reads raw dicts.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from hpo_nowcast.errors import ConfigError

#: The embedded surrogate is generated at 129.2 Hz and decimated by 15, as in the paper.
EMBEDDED_RATE_HZ = 129.2 / 15

Cell = Literal["rnn", "gru", "lstm"]
CELLS: tuple[str, ...] = typing.get_args(Cell)
Accelerator = Literal["cpu", "gpu", "auto"]
ACCELERATORS: tuple[str, ...] = typing.get_args(Accelerator)
#: How a record's time column is written: seconds, or ISO 8601 clock strings
#: ("2024-05-01T12:00:00.125", "12:00:00.125"), converted to seconds from the first.
TimeFormat = Literal["seconds", "iso"]
TIME_FORMATS: tuple[str, ...] = typing.get_args(TimeFormat)
#: A linear map's ridge: a number fixes it; "auto" chooses it on validation, per target
#: variable, over 0 and 1e-16 to 1e-1 (``baselines.RIDGE_PATH``).
Ridge = float | Literal["auto"]


@dataclass(frozen=True)
class RecordsConfig:
    """Where users' own records are and how their columns map to variables."""

    files: tuple[str, ...] = ()  # one CSV or Parquet file per run; relative to the config file
    folder: str | None = None  # or every *.csv / *.parquet in this folder, sorted by name
    time_column: str | None = "time"  # None when the file has no time column
    sample_rate_hz: float | None = None  # the declared rate of files without a time column
    columns: dict[str, str] = field(default_factory=dict)  # file column -> variable name
    # A CSV's dialect. None detects the delimiter from the header (',', tab, '|'); a semicolon
    # must be declared, since such files come from decimal-comma locales (docs/data.md).
    delimiter: str | None = None
    decimal: str | None = None  # "." or ","; None: "," where cells have it and none a point
    skip_rows: int = 0  # rows under the header that hold no data (units, descriptions)
    time_format: TimeFormat = "seconds"  # iso: ISO 8601 clock strings, seconds from the first
    # variable -> [low, high]: a value outside is refused. Nothing is flagged automatically:
    # a wet probe's spikes are data.
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.files and self.folder is None:
            raise ConfigError("data.records: give 'files' (a list) or 'folder'")
        if self.files and self.folder is not None:
            raise ConfigError("data.records: give either 'files' or 'folder', not both")
        if self.sample_rate_hz is not None and self.sample_rate_hz <= 0:
            raise ConfigError("data.records.sample_rate_hz: must be positive")
        delimiter = self.delimiter
        if delimiter is not None and (len(delimiter) != 1 or delimiter in '"\r\n.+-0123456789'):
            raise ConfigError(
                f"data.records.delimiter: one character such as ',' ';' '|' or a tab "
                f'("\\t" in double quotes), got {delimiter!r}'
            )
        if self.decimal not in (None, ".", ","):
            raise ConfigError(f"data.records.decimal: '.' or ',', got {self.decimal!r}")
        if self.skip_rows < 0:
            raise ConfigError("data.records.skip_rows: must be non-negative")
        if self.time_format == "iso" and self.time_column is None:
            raise ConfigError("data.records.time_format: iso needs a time_column")
        for name, (low, high) in self.limits.items():
            if not low < high:
                raise ConfigError(f"data.records.limits.{name}: [low, high] with low < high")


@dataclass(frozen=True)
class SplitConfig:
    """How runs are split into training, validation and test parts without leakage.

    ``chronological`` cuts every run in time: its first 70 % trains, the next 24 % validates,
    the last 6 % tests (the paper's 70/24/6; it does not say how it split). ``runs`` assigns
    whole runs by name or 1-based index (for example 6/1/1 of the 8 embedded runs).
    """

    mode: Literal["chronological", "runs"] = "chronological"
    fractions: tuple[float, float, float] = (0.70, 0.24, 0.06)
    train_runs: tuple[str, ...] = ()
    validation_runs: tuple[str, ...] = ()
    test_runs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if any(f <= 0 for f in self.fractions) or abs(sum(self.fractions) - 1) > 1e-6:
            raise ConfigError("data.split.fractions: three positive numbers that sum to 1")
        named = (self.train_runs, self.validation_runs, self.test_runs)
        if self.mode == "runs" and not all(named):
            raise ConfigError(
                "data.split: mode 'runs' needs train_runs, validation_runs and test_runs"
            )
        if self.mode == "chronological" and any(named):
            raise ConfigError("data.split: *_runs lists need mode: runs")
        flat = [str(r) for group in named for r in group]
        if len(flat) != len(set(flat)):
            raise ConfigError("data.split: a run is listed in more than one part")


@dataclass(frozen=True)
class SensorNoiseConfig:
    """The noise a ship's sensors put on the inputs, which the model must not over-trust.

    Each input channel's noise standard deviation is ``relative`` times the channel's standard
    deviation over the training part, unless ``channels`` gives it in the channel's physical
    unit. The hybrid's robust map is fitted for inputs with this noise, and switched in where a
    window leaves what training showed (models/safety.py). The default, 1 % of each channel's
    spread, is about what a ship's motion sensors, wave radar and probes add at the model's
    rate (the ``noisy-sensors`` condition: 0.6 to 1.5 %). ``relative: 0`` with no channels turns
    the model off: no robust map and no switch (the on-board checks still run).
    """

    relative: float = 0.01
    channels: dict[str, float] = field(default_factory=dict)  # channel -> std, physical unit

    def __post_init__(self) -> None:
        if self.relative < 0:
            raise ConfigError("data.sensor_noise.relative: must be non-negative")
        for name, std in self.channels.items():
            if std < 0:
                raise ConfigError(f"data.sensor_noise.channels.{name}: must be non-negative")

    @property
    def off(self) -> bool:
        return self.relative == 0 and not any(self.channels.values())


@dataclass(frozen=True)
class DataConfig:
    """The records, the variables, the model's sampling rate and the window lengths.

    Window lengths (the paper's T = 25 observed steps and T' - T = 30 predicted steps) are
    given either in steps or in seconds at ``rate_hz``, never both.
    """

    source: Literal["embedded", "records"] = "embedded"
    records: RecordsConfig | None = None
    surrogate_seed: int = 5415  # the embedded surrogate's random phases
    # the embedded sea: a packaged condition or a file (the paper's), or several, their runs pooled
    condition: str | tuple[str, ...] | None = None
    variables: tuple[str, ...] | None = None  # variables to keep; default: all in the records
    inputs: tuple[str, ...] | None = None  # default: all variables
    targets: tuple[str, ...] | None = None  # default: all variables
    rate_hz: float = EMBEDDED_RATE_HZ  # the model's rate; faster records are down-sampled
    encoder_steps: int | None = None
    encoder_seconds: float | None = None
    decoder_steps: int | None = None
    decoder_seconds: float | None = None
    train_stride: int = 1  # step between consecutive training windows
    validation_stride: int = 1  # step between validation windows (the test set: always 1)
    split: SplitConfig = field(default_factory=SplitConfig)
    sensor_noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    # target -> the value its forecasts, samples and band never go below, physical unit (an
    # immersion probe's dry level, 0 m); the baselines are held to it too. None by default.
    lower_bounds: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, bound in self.lower_bounds.items():
            if not math.isfinite(bound):
                raise ConfigError(f"data.lower_bounds.{name}: must be a finite number")
        if self.source == "records" and self.records is None:
            raise ConfigError("data.records: required when data.source is 'records'")
        if self.source == "embedded" and self.records is not None:
            raise ConfigError("data.records: only with data.source: records")
        if isinstance(self.condition, tuple) and len(self.condition) == 1:
            object.__setattr__(self, "condition", self.condition[0])
        if self.condition == "paper":  # the default, named: the same config as unnamed
            object.__setattr__(self, "condition", None)
        if isinstance(self.condition, tuple) and len(set(self.condition)) < len(self.condition):
            raise ConfigError("data.condition: a condition is listed twice")
        if self.source == "records" and self.condition is not None:
            raise ConfigError("data.condition: only with data.source: embedded")
        if self.rate_hz <= 0:
            raise ConfigError("data.rate_hz: must be positive")
        for name in ("train_stride", "validation_stride"):
            if getattr(self, name) < 1:
                raise ConfigError(f"data.{name}: must be at least 1")
        for name in ("encoder", "decoder"):
            steps, seconds = getattr(self, f"{name}_steps"), getattr(self, f"{name}_seconds")
            if steps is not None and seconds is not None:
                raise ConfigError(f"data: give {name}_steps or {name}_seconds, not both")
            if (steps is not None and steps < 1) or (seconds is not None and seconds <= 0):
                raise ConfigError(f"data.{name}_*: must be positive")
            if self._steps(steps, seconds, 1) < 1:
                raise ConfigError(f"data.{name}_seconds: shorter than one step at rate_hz")
        for key in ("variables", "inputs", "targets"):
            names = getattr(self, key)
            if names is not None and (not names or len(names) != len(set(names))):
                raise ConfigError(f"data.{key}: a non-empty list without repeats")

    def _steps(self, steps: int | None, seconds: float | None, default: int) -> int:
        if steps is not None:
            return steps
        if seconds is not None:
            return round(seconds * self.rate_hz)
        return default

    @property
    def encoder_length(self) -> int:
        """Observed steps per window (the paper's T; 25 by default)."""
        return self._steps(self.encoder_steps, self.encoder_seconds, 25)

    @property
    def decoder_length(self) -> int:
        """Predicted steps per window (the paper's T' - T; 30 by default)."""
        return self._steps(self.decoder_steps, self.decoder_seconds, 30)


@dataclass(frozen=True)
class ModelConfig:
    """The seq2seq network: cell type, depth, width and dropout (the paper's grid axes)."""

    cell: Cell = "gru"
    num_layers: int = 1
    hidden_units: int = 100  # the paper's M
    dropout: float = 0.2  # time-locked MC-dropout masks on hidden layer inputs and outputs
    observation_dropout: bool = False  # also mask the observed variables (see model.py)
    recurrent_dropout: bool = False  # also mask the state carried between steps (slower)
    skip: Literal["none", "linear"] = "none"  # hybrid: add a linear map of the window
    skip_ridge: Ridge = "auto"  # ridge of the linear map's closed-form start (see Ridge)
    skip_training: Literal["frozen", "joint"] = "frozen"  # train the linear map too, or not

    def __post_init__(self) -> None:
        if self.skip_ridge != "auto" and self.skip_ridge < 0:
            raise ConfigError("model.skip_ridge: must be non-negative")
        if self.num_layers < 1:
            raise ConfigError("model.num_layers: must be at least 1")
        if self.hidden_units < 1:
            raise ConfigError("model.hidden_units: must be at least 1")
        if not 0 <= self.dropout < 1:
            raise ConfigError("model.dropout: must be in [0, 1)")


@dataclass(frozen=True)
class TrainingConfig:
    """Optimisation: the paper's Adam, batch 512, early stopping and at most 1000 epochs."""

    batch_size: int = 512
    learning_rate: float = 1e-3
    max_epochs: int = 1000
    patience: int = 20  # epochs without a better validation loss before stopping
    seed: int = 0
    threads: int | None = None  # torch intra-op threads; None keeps torch's default
    accelerator: Accelerator = "cpu"  # where to train and sample (cpu, gpu, auto)
    #: put data.sensor_noise on the training windows' inputs (fresh draws every batch; the
    #: targets stay clean), so that the network learns from what a ship's sensors give
    input_noise: bool = False
    #: train on the output held at data.lower_bounds, as it is served: a forecast below a
    #: bound costs what one at the bound costs (a loss for a censored signal, a dry probe)
    censored_loss: bool = False

    def __post_init__(self) -> None:
        for key in ("batch_size", "max_epochs", "patience"):
            if getattr(self, key) < 1:
                raise ConfigError(f"training.{key}: must be at least 1")
        if self.learning_rate <= 0:
            raise ConfigError("training.learning_rate: must be positive")
        if self.threads is not None and self.threads < 1:
            raise ConfigError("training.threads: must be at least 1")


@dataclass(frozen=True)
class BaselinesConfig:
    """The reference predictors every result is shown next to."""

    linear_ridge: Ridge = "auto"  # the linear map's ridge (see Ridge)

    def __post_init__(self) -> None:
        if self.linear_ridge != "auto" and self.linear_ridge < 0:
            raise ConfigError("baselines.linear_ridge: must be non-negative")


@dataclass(frozen=True)
class RunConfig:
    """Everything one training run needs."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)

    def replace(self, section: str, **changes: Any) -> RunConfig:
        """A copy with some fields of one section changed (validated again)."""
        try:
            new = dataclasses.replace(getattr(self, section), **changes)
        except ConfigError as error:
            raise ConfigError(f"{section}: {error}") from None
        return dataclasses.replace(self, **{section: new})

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form (tuples become lists); :func:`config_from_dict` reverses it.
        The paper's condition (``data.condition`` unset), the default sensor noise, clean
        training inputs, the plain MSE and no lower bounds are left out, so that every config,
        checkpoint and study fingerprint from before they existed reads the same."""
        plain = _plain(dataclasses.asdict(self))
        if plain["data"]["condition"] is None:
            del plain["data"]["condition"]
        if self.data.sensor_noise == SensorNoiseConfig():
            del plain["data"]["sensor_noise"]
        for flag in ("input_noise", "censored_loss"):
            if not getattr(self.training, flag):
                del plain["training"][flag]
        if not self.data.lower_bounds:
            del plain["data"]["lower_bounds"]
        return plain


def load_config(path: str | Path) -> RunConfig:
    """Read a YAML run configuration; relative record paths, and a sea condition's file (a
    name ending in .yaml), resolve against its folder."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({error})") from None
    config = config_from_dict(raw or {}, source=str(path))
    base, data = path.parent, config.data
    if data.condition is not None:  # a condition's file resolves beside the config
        named = (data.condition,) if isinstance(data.condition, str) else data.condition
        named = tuple(str(base / c) if c.endswith((".yaml", ".yml")) else c for c in named)
        data = dataclasses.replace(data, condition=named[0] if len(named) == 1 else named)
    if data.records is not None:
        records = data.records
        data = dataclasses.replace(
            data,
            records=dataclasses.replace(
                records,
                files=tuple(str(base / f) for f in records.files),
                folder=None if records.folder is None else str(base / records.folder),
            ),
        )
    return dataclasses.replace(config, data=data)


def config_from_dict(raw: dict[str, Any], source: str = "config") -> RunConfig:
    """Validate a nested mapping into a :class:`RunConfig`; errors name ``source`` and the key."""
    try:
        return _build(RunConfig, raw, "")
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None


def build_typed(cls: type, raw: Any, source: str) -> Any:
    """Validate a mapping into dataclass ``cls`` (as a run config is); errors name ``source``."""
    try:
        return _build(cls, raw, "")
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None


def _build(cls: type, raw: Any, where: str) -> Any:
    """Build dataclass ``cls`` from ``raw``, checking keys and types field by field."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where or 'top level'}: expected a mapping, got {raw!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"unknown key '{where}{unknown[0]}' (known: {', '.join(sorted(known))})")
    values = {key: _convert(hints[key], value, f"{where}{key}") for key, value in raw.items()}
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(str(error)) from None


def _convert(hint: Any, value: Any, key: str) -> Any:
    """Check one value against its type hint and convert lists to tuples."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        for option in inner[:-1]:  # the first that takes the value; the last one's error
            try:
                return _convert(option, value, key)
            except ConfigError:
                pass
        return _convert(inner[-1], value, key)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, f"{key}.")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, args))}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        item_hints = [args[0]] * len(value) if args[-1] is Ellipsis else list(args)
        if len(item_hints) != len(value):
            raise ConfigError(f"{key}: expected {len(item_hints)} items, got {len(value)}")
        return tuple(
            _convert(h, v, f"{key}[{i}]")
            for i, (h, v) in enumerate(zip(item_hints, value, strict=True))
        )
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return {str(k): _convert(args[1], v, f"{key}.{k}") for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if isinstance(value, bool) or not isinstance(value, str | int):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    raise TypeError(f"unsupported config type {hint!r} at {key}")  # a bug, not user input


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
