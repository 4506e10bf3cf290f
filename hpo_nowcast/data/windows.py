"""From records to model inputs: splits, the [-1, 1] scaler, encoder/decoder windows, loaders.

Splits come first and windows are cut inside each part, so no window straddles two parts
(no leakage). The scaler is fitted on the training part only and travels with the model.
A variable that is constant over the training part cannot be scaled by its spread: it is
dropped from inputs and targets with a warning (a probe that never got wet carries nothing
to learn from); if that leaves no input or no target, it is an error.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, RandomSampler, SequentialSampler
from torch.utils.data.sampler import BatchSampler

from hpo_nowcast.config import DataConfig, SplitConfig
from hpo_nowcast.data.records import Record, load_records
from hpo_nowcast.data.scaling import MinMaxScaler
from hpo_nowcast.errors import ConfigError, RecordError

_logger = logging.getLogger(__name__)

PARTS = ("train", "validation", "test")


@dataclass(frozen=True)
class Segment:
    """A contiguous piece of one run that belongs to one part."""

    run: str
    start: int  # index of its first sample in the run
    values: np.ndarray  # (samples, variables), physical units


class WindowSet(Dataset):
    """All encoder/decoder windows of one part; indexing by a list of window numbers.

    Window w observes ``inputs`` at steps s .. s+T-1 and predicts ``targets`` at steps
    s+T .. s+T+T'-1 of one segment, scaled to [-1, 1]. Windows are gathered from one
    concatenated series per batch, never materialised all at once.
    """

    def __init__(
        self,
        segments: list[Segment],
        scaler: MinMaxScaler,
        inputs: tuple[str, ...],
        targets: tuple[str, ...],
        encoder_steps: int,
        decoder_steps: int,
        stride: int = 1,
    ) -> None:
        self.segments = segments
        self.encoder_steps, self.decoder_steps = encoder_steps, decoder_steps
        length = encoder_steps + decoder_steps
        chunks = [scaler.transform(segment.values) for segment in segments]
        series = np.concatenate(chunks) if chunks else np.zeros((0, len(scaler.variables)))
        columns = list(scaler.variables)
        self.series_in = torch.tensor(
            series[:, [columns.index(v) for v in inputs]], dtype=torch.float32
        )
        self.series_out = torch.tensor(
            series[:, [columns.index(v) for v in targets]], dtype=torch.float32
        )
        #: the first sample of each window in the concatenated series, and which segment
        #: (index into ``segments``) it was cut from
        self.starts, self.segment_of = _window_starts(segments, length, stride)
        self._enc = torch.arange(encoder_steps)
        self._dec = torch.arange(encoder_steps, length)

    def __len__(self) -> int:
        return len(self.starts)

    def with_stride(self, stride: int) -> WindowSet:
        """The same part's windows at another stride (the series are shared, not copied)."""
        other = copy.copy(self)
        length = self.encoder_steps + self.decoder_steps
        other.starts, other.segment_of = _window_starts(self.segments, length, stride)
        return other

    def __getitem__(self, index: int | list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """One window (x, y), or a batch of windows for a list of window numbers."""
        if isinstance(index, int):
            x, y = self[[index]]
            return x[0], y[0]
        start = self.starts[torch.as_tensor(index, dtype=torch.long)][:, None]
        x = self.series_in[start + self._enc]  # (batch, encoder_steps, inputs)
        y = self.series_out[start + self._dec]  # (batch, decoder_steps, targets)
        return x, y

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every window at once: ``x`` (N, T, D) and ``y`` (N, T', K)."""
        return self[list(range(len(self)))]

    def loader(
        self,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ) -> DataLoader:
        """Batches gathered in one indexing operation each (no per-sample collation).

        ``generator``: the shuffle's random stream (default: a new one seeded with ``seed``).
        """
        generator = generator or torch.Generator().manual_seed(seed)
        sampler = RandomSampler(self, generator=generator) if shuffle else SequentialSampler(self)
        return DataLoader(
            self,
            sampler=BatchSampler(sampler, batch_size, drop_last=False),
            batch_size=None,  # the sampler yields whole batches; __getitem__ gathers them
        )


def _window_starts(
    segments: list[Segment], length: int, stride: int
) -> tuple[torch.Tensor, np.ndarray]:
    """Every ``stride``-th window start of each segment in the concatenated series, and the
    segment each window belongs to."""
    starts, owners, offset = [], [], 0
    for number, segment in enumerate(segments):
        count = len(segment.values) - length + 1
        if count > 0:
            starts.append(offset + np.arange(0, count, stride))
            owners.append(np.full(len(starts[-1]), number))
        offset += len(segment.values)
    return (
        torch.tensor(np.concatenate(starts) if starts else [], dtype=torch.long),
        np.concatenate(owners) if owners else np.zeros(0, dtype=int),
    )


@dataclass
class PreparedData:
    """The windows of the three parts and everything needed to map them back to units."""

    config: DataConfig
    variables: tuple[str, ...]  # used, in record order
    inputs: tuple[str, ...]
    targets: tuple[str, ...]
    dropped: tuple[str, ...]  # constant over the training part, hence not used
    scaler: MinMaxScaler  # over ``variables``
    train: WindowSet
    validation: WindowSet
    test: WindowSet
    runs: tuple[str, ...]

    def part(self, name: str) -> WindowSet:
        return {"train": self.train, "validation": self.validation, "test": self.test}[name]

    def to_physical(self, scaled: np.ndarray) -> np.ndarray:
        """Scaled targets or predictions (..., K) back to physical units."""
        return self.scaler.subset(self.targets).inverse(scaled)

    def lower_bound(self) -> np.ndarray | None:
        """Per target, the scaled value forecasts never go below (-inf where unbounded;
        ``data.lower_bounds``); None where no target is bounded."""
        return scaled_lower_bound(self.config.lower_bounds, self.targets, self.scaler)

    def describe(self) -> dict:
        """What the checkpoint records about the data, so a model can be used without it."""
        bounds = (
            {"lower_bounds": dict(self.config.lower_bounds)} if self.config.lower_bounds else {}
        )
        return bounds | {
            "variables": list(self.variables),
            "inputs": list(self.inputs),
            "targets": list(self.targets),
            "dropped": list(self.dropped),
            "rate_hz": self.config.rate_hz,
            "encoder_steps": self.config.encoder_length,
            "decoder_steps": self.config.decoder_length,
            "scaler": self.scaler.to_dict(),
            "runs": list(self.runs),
            "windows": {name: len(self.part(name)) for name in PARTS},
        }


def scaled_lower_bound(bounds: dict, targets, scaler) -> np.ndarray | None:
    """``bounds`` (target -> physical value) as a scaled (K,) vector, -inf where a target is
    unbounded; None where none is. A bound on no target is a ConfigError."""
    if not bounds:
        return None
    unknown = sorted(set(bounds) - set(targets))
    if unknown:
        raise ConfigError(f"data.lower_bounds.{unknown[0]}: not a target ({', '.join(targets)})")
    physical = np.array([[bounds.get(t, 0.0) for t in targets]])
    scaled = scaler.subset(tuple(targets)).transform(physical)[0]
    return np.where([t in bounds for t in targets], scaled, -np.inf)


def split_runs(records: list[Record], split: SplitConfig) -> dict[str, list[Segment]]:
    """Cut runs into the three parts: chronologically within each run, or by whole runs."""
    parts: dict[str, list[Segment]] = {name: [] for name in PARTS}
    if split.mode == "chronological":
        for record in records:
            n = len(record.values)
            edges = np.round(np.cumsum((0,) + split.fractions) * n).astype(int)
            for name, lo, hi in zip(PARTS, edges[:-1], edges[1:], strict=True):
                parts[name].append(Segment(record.name, int(lo), record.values[lo:hi]))
        return parts
    by_name = {r.name: r for r in records}
    groups = (split.train_runs, split.validation_runs, split.test_runs)
    placed: dict[str, str] = {}  # run name -> the part it went to
    for name, group in zip(PARTS, groups, strict=True):
        for run in group:
            record = by_name.get(run)
            if record is None and run.isdigit() and 1 <= int(run) <= len(records):
                record = records[int(run) - 1]
            if record is None:
                raise RecordError(
                    f"data.split.{name}_runs: unknown run '{run}' "
                    f"(runs: {', '.join(by_name)}; or 1-based indices)"
                )
            # Checked on the resolved name: "1" and "run1" are the same run (no leakage).
            if record.name in placed:
                raise RecordError(
                    f"data.split.{name}_runs: '{run}' is run {record.name}, already in "
                    f"{placed[record.name]}_runs: a run belongs to one part"
                )
            placed[record.name] = name
            parts[name].append(Segment(record.name, 0, record.values))
    return parts


def prepare_data(data: DataConfig, records: list[Record] | None = None) -> PreparedData:
    """Load (or take) the records, split, fit the scaler on training data, cut windows."""
    records = load_records(data) if records is None else records
    if not records:
        raise RecordError("no runs to train on")
    variables = records[0].variables
    inputs = data.inputs or variables
    targets = data.targets or variables
    length = data.encoder_length + data.decoder_length
    for record in records:
        if len(record.values) < length:
            raise RecordError(
                f"{record.name}: {len(record.values)} samples at {data.rate_hz:g} Hz, shorter "
                f"than one window ({data.encoder_length} + {data.decoder_length} steps)"
            )
    parts = split_runs(records, data.split)
    for name in PARTS:
        for segment in parts[name]:
            if len(segment.values) < length:
                raise RecordError(
                    f"{segment.run}: its {name} part has {len(segment.values)} samples, "
                    f"fewer than one window ({length} steps); use shorter windows, other "
                    "split fractions or data.split.mode: runs"
                )
    train_values = np.concatenate([s.values for s in parts["train"]])
    scaler = MinMaxScaler.fit(train_values, variables)
    dropped = scaler.constant
    if dropped:
        _logger.warning(
            "dropping %s: constant over the training part, so it cannot be scaled "
            "(nothing to learn from it)",
            ", ".join(dropped),
        )
    inputs = tuple(v for v in inputs if v not in dropped)
    targets = tuple(v for v in targets if v not in dropped)
    if not inputs or not targets:
        raise RecordError(
            f"every {'input' if not inputs else 'target'} variable is constant over the "
            f"training part ({', '.join(dropped)}): nothing to learn"
        )
    used = tuple(v for v in variables if v in set(inputs) | set(targets))
    scaler = scaler.subset(used)
    parts = {
        name: [
            Segment(s.run, s.start, s.values[:, [variables.index(v) for v in used]])
            for s in segments
        ]
        for name, segments in parts.items()
    }
    T, T2 = data.encoder_length, data.decoder_length
    sets = {
        name: WindowSet(
            parts[name],
            scaler,
            inputs,
            targets,
            T,
            T2,
            stride={"train": data.train_stride, "validation": data.validation_stride}.get(name, 1),
        )
        for name in PARTS
    }
    return PreparedData(
        data,
        used,
        inputs,
        targets,
        dropped,
        scaler,
        sets["train"],
        sets["validation"],
        sets["test"],
        tuple(r.name for r in records),
    )
