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

from hpo_nowcast.config import DataConfig, RecordsConfig
from hpo_nowcast.errors import RecordError
from hpo_nowcast.resampling import RATE_TOLERANCE, CausalResampler

_logger = logging.getLogger(__name__)

#: Relative tolerance on the sampling interval before a time column counts as non-uniform.
TIME_JITTER_TOLERANCE = 0.01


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
        raw = surrogate_records(data.surrogate_seed)
        available = raw[0].variables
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


def surrogate_records(seed: int = 5415, rate_hz: float | None = None) -> list[Record]:
    """The embedded surrogate's 8 runs as records (at ``rate_hz``, causally resampled)."""
    from hpo_nowcast import seakeeping

    runs = seakeeping.generate(seakeeping.SurrogateConfig(seed=seed))
    records = [
        Record(f"run{i + 1}", seakeeping.GENERATOR_RATE_HZ, seakeeping.VARIABLES, values)
        for i, values in enumerate(runs)
    ]
    return records if rate_hz is None else [resample(r, rate_hz) for r in records]


def write_records(records: list[Record], folder: Path, overwrite: bool = False) -> list[Path]:
    """Each record as ``<folder>/<name>.csv`` with a time column of true times (a resampled
    run starts at the raw instant its first sample holds): the format users bring."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{record.name}.csv" for record in records]
    for path in paths:
        if path.exists() and not overwrite:
            raise RecordError(f"{path}: exists; pass --overwrite to replace it")
    for record, path in zip(records, paths, strict=True):
        time_s = record.start_s + np.arange(len(record.values)) / record.rate_hz
        np.savetxt(
            path,
            np.column_stack([time_s, record.values]),
            delimiter=",",
            header=",".join(("time", *record.variables)),
            comments="",
            fmt="%.8g",
        )
    return paths
