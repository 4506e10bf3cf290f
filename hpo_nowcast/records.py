"""Runs as records: read users' CSV/Parquet files, validate them, down-sample them causally.

A record is one run: a uniformly sampled multivariate time series. Users bring one CSV or
Parquet file per run (a header row; a ``time`` column in seconds, or a declared sample rate);
the embedded sea-state-7 surrogate produces the same records, so both go through one path.

Down-sampling to the model's rate uses :class:`CausalResampler`: a causal Butterworth low-pass
(no sample of the future leaks into an encoder window) followed by linear interpolation at
each output instant between the two filtered samples that bracket it (plain decimation for an
integer ratio). Every resampled sample is stamped with the raw instant it represents, the
filter's group delay taken off. The filter keeps its state between blocks, so a replayed
record and a live stream pushed sample by sample give identical outputs.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import signal

from hpo_nowcast.config import DataConfig, RecordsConfig
from hpo_nowcast.errors import RecordError

_logger = logging.getLogger(__name__)

#: Relative tolerance on the sampling interval before a time column counts as non-uniform.
TIME_JITTER_TOLERANCE = 0.01
#: Rates within this relative distance count as equal (no resampling).
RATE_TOLERANCE = 1e-3
#: Order and cutoff (fraction of the output Nyquist frequency) of the anti-aliasing filter,
#: chosen by measurement (``benchmarks/resampling.py``, docs in the README's "Rates"): at
#: 0.8 x Nyquist a 4th order attenuates by 28 to 30 dB what would alias into the motion band,
#: with half the group delay of the 8th order used before (0.12 s against 0.24 s).
FILTER_ORDER = 4
FILTER_CUTOFF = 0.8
#: Ship-motion frequencies (Hz): the filter's delay is its group delay averaged over these.
MOTION_BAND_HZ = (0.05, 1.0)


@dataclass(frozen=True)
class Record:
    """One run: ``values[i, j]`` is variable ``variables[j]`` at ``start_s + i / rate_hz``."""

    name: str
    rate_hz: float
    variables: tuple[str, ...]
    values: np.ndarray  # (samples, variables), float64, physical units
    start_s: float = 0.0  # the time of values[0]: after resampling, the raw instant it holds

    def select(self, variables: tuple[str, ...]) -> Record:
        """The same run restricted to (and ordered as) ``variables``."""
        index = [self.variables.index(v) for v in variables]
        return Record(self.name, self.rate_hz, variables, self.values[:, index], self.start_s)


class CausalResampler:
    """Stateful causal down-sampler from ``input_rate_hz`` to ``output_rate_hz``.

    Output sample k is the low-passed input at the instant k / output_rate_hz after the first
    input sample: exactly an input sample when the rate ratio is an integer (plain
    decimation), else interpolated linearly between the two filtered input samples that
    bracket that instant, so the output steps stay uniform. Interpolating waits for the later
    of the two, at most one input period.

    The low-pass delays the signal by its group delay, ``delay_s`` (about 0.12 s for the
    default filter, whatever the input rate). An output value therefore represents the raw
    signal at its instant minus ``delay_s``, and :meth:`push` stamps it so: its true time.
    """

    def __init__(
        self,
        input_rate_hz: float,
        output_rate_hz: float,
        channels: int,
        order: int = FILTER_ORDER,
        cutoff: float = FILTER_CUTOFF,
    ) -> None:
        if input_rate_hz < output_rate_hz * (1 - RATE_TOLERANCE):
            raise RecordError(
                f"cannot up-sample from {input_rate_hz:g} Hz to {output_rate_hz:g} Hz"
            )
        self.input_rate_hz = input_rate_hz
        self.output_rate_hz = output_rate_hz
        self.channels = channels
        self.passthrough = abs(input_rate_hz / output_rate_hz - 1) <= RATE_TOLERANCE
        self._sos = anti_aliasing_filter(input_rate_hz, output_rate_hz, order, cutoff)
        self.delay_s = 0.0 if self.passthrough else filter_delay_s(self._sos, input_rate_hz)
        ratio = input_rate_hz / output_rate_hz
        # A ratio within rounding of an integer is that integer: plain decimation, no drift.
        self.ratio = round(ratio) if abs(ratio - round(ratio)) < 1e-6 * ratio else ratio
        self._state: np.ndarray | None = None
        self._consumed = 0  # input samples seen so far
        self._emitted = 0  # output samples produced so far
        self._last: tuple[np.ndarray, float] | None = None  # last filtered sample and its stamp

    def push(
        self, block: np.ndarray, times_s: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Feed input samples ``(n, channels)`` stamped ``times_s`` (default: input sample i
        of the stream at i / input_rate_hz); return the output samples now complete and their
        true times (the raw instants they represent, the filter's delay taken off)."""
        block = np.asarray(block, dtype=float).reshape(-1, self.channels)
        if times_s is None:
            times_s = (self._consumed + np.arange(len(block))) / self.input_rate_hz
        times_s = np.asarray(times_s, dtype=float)
        if self.passthrough or len(block) == 0:
            self._consumed += len(block)
            return block, times_s
        if self._state is None:
            # Start in steady state at the first sample, so there is no start-up transient.
            self._state = signal.sosfilt_zi(self._sos)[:, :, None] * block[0]
        filtered, self._state = signal.sosfilt(self._sos, block, axis=0, zi=self._state)
        first, end = self._consumed, self._consumed + len(block)
        self._consumed = end
        # Index first - 1 (the previous block's last sample) may be one end of an interval.
        if self._last is not None:
            filtered = np.vstack([self._last[0][None], filtered])
            times_s = np.concatenate([[self._last[1]], times_s])
            first -= 1
        self._last = (filtered[-1], float(times_s[-1]))
        rows, stamps = [], []
        while True:
            position = self._emitted * self.ratio
            index = int(np.floor(position + 1e-9))
            fraction = max(position - index, 0.0) if position - index > 1e-9 else 0.0
            if index + (fraction > 0) >= end:
                break  # the bracketing sample has not arrived yet
            i = index - first
            if fraction:
                rows.append(filtered[i] + fraction * (filtered[i + 1] - filtered[i]))
                stamps.append(times_s[i] + fraction * (times_s[i + 1] - times_s[i]))
            else:
                rows.append(filtered[i])
                stamps.append(times_s[i])
            self._emitted += 1
        values = np.array(rows).reshape(-1, self.channels)
        return values, np.array(stamps) - self.delay_s

    def completed_by(self, output: int) -> int:
        """The input sample whose arrival completes output sample ``output``."""
        if self.passthrough:
            return output
        return int(np.ceil(output * self.ratio - 1e-9))


def anti_aliasing_filter(
    input_rate_hz: float,
    output_rate_hz: float,
    order: int = FILTER_ORDER,
    cutoff: float = FILTER_CUTOFF,
) -> np.ndarray:
    """The causal Butterworth low-pass run before down-sampling, as second-order sections;
    ``cutoff`` is a fraction of the output Nyquist frequency."""
    return signal.butter(order, cutoff * output_rate_hz / input_rate_hz, output="sos")


def filter_delay_s(sos: np.ndarray, input_rate_hz: float) -> float:
    """The filter's group delay averaged over the motion band, in seconds."""
    b, a = signal.sos2tf(sos)
    band = np.linspace(*MOTION_BAND_HZ, 50)
    _, delay = signal.group_delay((b, a), w=band, fs=input_rate_hz)  # in input samples
    return float(np.mean(delay)) / input_rate_hz


def resample(record: Record, rate_hz: float) -> Record:
    """Down-sample a whole record causally (the same filter a live stream goes through)."""
    if record.rate_hz < rate_hz * (1 - RATE_TOLERANCE):
        raise RecordError(
            f"{record.name}: sampled at {record.rate_hz:g} Hz, slower than the model's rate "
            f"{rate_hz:g} Hz; records are never up-sampled: set data.rate_hz to "
            f"{record.rate_hz:g} or lower in the config"
        )
    resampler = CausalResampler(record.rate_hz, rate_hz, len(record.variables))
    if resampler.passthrough:
        return record
    times_s = record.start_s + np.arange(len(record.values)) / record.rate_hz
    values, true_times = resampler.push(record.values, times_s)
    return Record(record.name, rate_hz, record.variables, values, float(true_times[0]))


def load_records(data: DataConfig) -> list[Record]:
    """All runs of a data config at the model's rate, restricted to the variables it uses."""
    if data.source == "embedded":
        from hpo_nowcast import seakeeping

        runs = seakeeping.generate(seakeeping.SurrogateConfig(seed=data.surrogate_seed))
        raw = [
            Record(f"run{i + 1}", seakeeping.GENERATOR_RATE_HZ, seakeeping.VARIABLES, values)
            for i, values in enumerate(runs)
        ]
        available = seakeeping.VARIABLES
    else:
        assert data.records is not None
        paths = record_paths(data.records)
        named = (data.variables, data.inputs, data.targets)
        wanted = {v for names in named for v in names or ()} if any(named) else None
        raw = [read_record(p, data.records, wanted) for p in paths]
        available = raw[0].variables
        for record in raw[1:]:
            if set(record.variables) != set(available):
                raise RecordError(
                    f"{record.name}: variables {sorted(record.variables)} differ from "
                    f"{raw[0].name}'s {sorted(available)}"
                )
    variables = used_variables(data, available)
    return [resample(r.select(variables), data.rate_hz) for r in raw]


def used_variables(data: DataConfig, available: tuple[str, ...]) -> tuple[str, ...]:
    """The variables a config keeps, in record order; unknown names are errors."""
    for key in ("variables", "inputs", "targets"):
        for name in getattr(data, key) or ():
            if name not in available:
                raise RecordError(
                    f"data.{key}: unknown variable '{name}' (the records have: "
                    f"{', '.join(available)})"
                )
    keep = set(data.variables or available)
    if data.variables is None and (data.inputs or data.targets):
        keep = set(data.inputs or available) | set(data.targets or available)
    for key in ("inputs", "targets"):
        outside = set(getattr(data, key) or ()) - keep
        if outside:
            raise RecordError(f"data.{key}: {sorted(outside)} not in data.variables")
    return tuple(v for v in available if v in keep)


def record_paths(records: RecordsConfig) -> list[Path]:
    """The files a records config names, in run order."""
    if records.folder is not None:
        folder = Path(records.folder)
        if not folder.is_dir():
            raise RecordError(f"{folder}: no such folder")
        paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".csv", ".parquet"))
        if not paths:
            raise RecordError(f"{folder}: no .csv or .parquet files")
        return paths
    return [Path(f) for f in records.files]


def read_record(path: Path, records: RecordsConfig, wanted: set[str] | None = None) -> Record:
    """Read and validate one run file; every problem is a one-line :class:`RecordError`.

    ``wanted`` names the variables a config uses; other columns are ignored unchecked (a
    column of notes does not stop a run). None keeps every column.
    """
    frame = _read_table(path)
    header = list(frame.columns)
    renamed = [records.columns.get(c, c) for c in header]
    for column in records.columns:
        if column not in header:
            raise RecordError(
                f"{path}: missing column '{column}' (named in data.records.columns; "
                f"the file has: {', '.join(header)})"
            )
    seen: dict[str, str] = {}
    for column, name in zip(header, renamed, strict=True):
        if name in seen:
            raise RecordError(
                f"{path}: duplicate column '{name}'"
                + (f" (from '{seen[name]}' and '{column}')" if seen[name] != column else "")
            )
        seen[name] = column
    frame.columns = renamed
    if len(frame) == 0:
        raise RecordError(f"{path}: empty file (a header but no rows)")
    time_name = records.time_column
    numeric = {
        name: _numeric_column(frame[name], path, seen[name])
        for name in renamed
        if wanted is None or name in wanted or name == time_name
    }
    start_s = 0.0
    if time_name is not None and time_name in numeric:
        time = numeric.pop(time_name)
        rate, start_s = _rate_from_time(time, path, time_name), float(time[0])
        if records.sample_rate_hz is not None and abs(rate / records.sample_rate_hz - 1) > 0.01:
            raise RecordError(
                f"{path}: column '{time_name}' gives {rate:g} Hz but "
                f"data.records.sample_rate_hz says {records.sample_rate_hz:g}"
            )
    elif records.sample_rate_hz is not None:
        rate = records.sample_rate_hz
    else:
        raise RecordError(
            f"{path}: no '{time_name}' column and no data.records.sample_rate_hz declared"
        )
    if not numeric:
        raise RecordError(f"{path}: no variable columns besides time")
    values = np.column_stack(list(numeric.values()))
    return Record(path.stem, rate, tuple(numeric), values, start_s)


def _read_table(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise RecordError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise RecordError(f"{path}: empty file")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        return _read_parquet(path)
    if suffix != ".csv":
        raise RecordError(f"{path}: unsupported file type '{suffix}' (use .csv or .parquet)")
    with path.open(newline="") as handle:
        header = next(csv.reader(handle), [])
    if not any(h.strip() for h in header):
        raise RecordError(f"{path}: empty file (no header row)")
    _check_unique(header, path)
    try:
        # Read as text: numeric parsing happens per column so errors can name the row.
        return pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, UnicodeDecodeError) as error:
        raise RecordError(f"{path}: not a readable CSV file ({error})") from None


def _read_parquet(path: Path) -> pd.DataFrame:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise RecordError(
            f"{path}: reading Parquet needs pyarrow: pip install 'hpo-nowcast[parquet]'"
        ) from None
    try:
        table = pq.read_table(path)
    except Exception as error:  # pyarrow raises several types for a broken file
        raise RecordError(f"{path}: not a readable Parquet file ({error})") from None
    _check_unique(table.column_names, path)
    return table.to_pandas()


def _check_unique(header: list[str], path: Path) -> None:
    seen = set()
    for name in header:
        if name in seen:
            raise RecordError(f"{path}: duplicate column '{name}'")
        seen.add(name)


def _numeric_column(column: pd.Series, path: Path, name: str) -> np.ndarray:
    """A column as float64; the first bad cell is reported with its row in the file."""
    if pd.api.types.is_numeric_dtype(column.dtype) and not pd.api.types.is_bool_dtype(column.dtype):
        values = column.to_numpy(dtype=float)
    else:
        text = column.astype(str).str.strip()
        values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=float)
        unparsed = np.isnan(values) & ~text.str.lower().isin(["nan", ""]).to_numpy()
        if unparsed.any():
            row = int(np.argmax(unparsed))
            raise RecordError(
                f"{path}: column '{name}', row {row + 2}: non-numeric value {text.iloc[row]!r}"
            )
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argmax(bad))
        what = "NaN or empty" if np.isnan(values[row]) else "infinite"
        raise RecordError(f"{path}: column '{name}', row {row + 2}: {what} value")
    return values


def _rate_from_time(time: np.ndarray, path: Path, name: str) -> float:
    """The sample rate of a strictly increasing, uniform time column (seconds)."""
    if len(time) < 2:
        raise RecordError(f"{path}: column '{name}' has one row; cannot tell the rate")
    step = np.diff(time)
    not_increasing = step <= 0
    if not_increasing.any():
        row = int(np.argmax(not_increasing)) + 1
        raise RecordError(
            f"{path}: column '{name}', row {row + 2}: time not strictly increasing "
            f"({time[row - 1]:g} then {time[row]:g})"
        )
    period = float(np.median(step))
    off = np.abs(step - period) > TIME_JITTER_TOLERANCE * period
    if off.any():
        row = int(np.argmax(off)) + 1
        raise RecordError(
            f"{path}: column '{name}', row {row + 2}: time step {step[row - 1]:g} s differs "
            f"from the typical {period:g} s by more than {TIME_JITTER_TOLERANCE:.0%} "
            "(a gap or non-uniform sampling)"
        )
    # The mean step over the whole span: exact to the precision of the first and last stamps,
    # where a median of rounded steps can be off enough to shift decimation by a sample.
    return (len(time) - 1) / float(time[-1] - time[0])
