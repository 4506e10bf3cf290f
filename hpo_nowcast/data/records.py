"""Runs as records: read users' CSV/Parquet files, validate them, down-sample them causally.

A record is one run: a uniformly sampled multivariate time series. Users bring one CSV or
Parquet file per run (a header row; a ``time`` column in seconds or ISO clock strings, or a
declared sample rate), in their laboratory's CSV dialect: a delimiter and decimal character
declared or detected where unambiguous, rows of units to skip, a byte-order mark. Every
refusal is one line naming the file, the column and the file's row. The embedded
sea-state-7 surrogate produces the same records, so both go through one path.

Down-sampling to the model's rate uses :class:`CausalResampler`: a causal Butterworth low-pass
(no sample of the future leaks into an encoder window) followed by linear interpolation at
each output instant between the two filtered samples that bracket it (plain decimation for an
integer ratio). Every resampled sample is stamped with the raw instant it represents, the
filter's group delay taken off. The filter keeps its state between blocks, so a replayed
record and a live stream pushed sample by sample give identical outputs.
"""

from __future__ import annotations

import codecs
import csv
import dataclasses
import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.config import DataConfig, RecordsConfig
from hpo_nowcast.data.resampling import RATE_TOLERANCE, CausalResampler
from hpo_nowcast.errors import RecordError

_logger = logging.getLogger(__name__)

#: Relative tolerance on the sampling interval before a time column counts as non-uniform.
TIME_JITTER_TOLERANCE = 0.01
#: The delimiters a CSV's header is tried with, each by the word errors use for it.
DELIMITERS = {",": "comma", "\t": "tab", ";": "semicolon", "|": "pipe"}
_SNIFF_CHARS = 1 << 16  # the head of a CSV that delimiter detection reads
_SNIFF_LINES = 20  # rows under the header that delimiter detection compares with it
_SNIFF_ROWS = 1000  # rows whose cells decide a detected decimal character
_EXPECTED_FIELDS = re.compile(r"Expected (\d+) fields in line (\d+), saw (\d+)")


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
        raw = pooled_surrogate_records(data.surrogate_seed, data.condition)
        available = raw[0].variables
    else:
        assert data.records is not None
        paths = record_paths(data.records)
        named = (data.variables, data.inputs, data.targets)
        wanted = {v for names in named for v in names or ()} if any(named) else None
        raw = [read_record(p, data.records, wanted) for p in paths]
        available = raw[0].variables
        for path, record in zip(paths[1:], raw[1:], strict=True):
            if set(record.variables) != set(available):
                raise RecordError(
                    f"{path}: variables {sorted(record.variables)} differ from "
                    f"{paths[0]}'s {sorted(available)}"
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


def _by_name(path: Path) -> str:
    """What a missing record named relative to the working folder (records by name) needs."""
    if path.is_absolute():
        return ""
    return f" under {Path.cwd()} (a model names its records relative to the folder it ran in)"


def record_paths(records: RecordsConfig) -> list[Path]:
    """The files a records config names, in run order."""
    if records.folder is not None:
        folder = Path(records.folder)
        if not folder.is_dir():
            raise RecordError(f"{folder}: no such folder{_by_name(folder)}")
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
    frame, delimiter = _read_table(path, records)
    names = _variable_names(list(frame.columns), path, records)
    if len(frame) == 0:
        raise RecordError(f"{path}: empty file (a header but no rows)")
    for name in records.limits:
        if name not in names.values():
            raise RecordError(
                f"{path}: data.records.limits names '{name}', which the file lacks "
                f"(its variables: {', '.join(names.values())})"
            )
    time_name = records.time_column
    kept = [c for c, n in names.items() if wanted is None or n in wanted or n == time_name]
    time_column = next((c for c in kept if names[c] == time_name), None)
    declared = records.decimal or ("." if delimiter in (None, ",") else None)
    parsed = _parse_columns(frame[kept], path, records=records, time=time_column, decimal=declared)
    numeric = {names[c]: series for c, series in parsed.items()}
    _check_limits(numeric, path, records.limits)
    start_s = 0.0
    if time_column is not None:
        time = numeric.pop(time_name)
        rate, start_s = _rate_from_time(time, path), float(time.iloc[0])
        if records.sample_rate_hz is not None and abs(rate / records.sample_rate_hz - 1) > 0.01:
            raise RecordError(
                f"{path}: column '{time_column}' gives {rate:g} Hz but "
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
    values = np.column_stack([series.to_numpy() for series in numeric.values()])
    return Record(path.stem, rate, tuple(numeric), values, start_s)


def _variable_names(header: list[str], path: Path, records: RecordsConfig) -> dict[str, str]:
    """Each file column's variable name (``data.records.columns`` applied), checked unique."""
    for column in records.columns:
        if column not in header:
            raise RecordError(
                f"{path}: missing column '{column}' (named in data.records.columns; "
                f"the file has: {', '.join(header)})"
            )
    names: dict[str, str] = {}
    seen: dict[str, str] = {}
    for column in header:
        name = records.columns.get(column, column)
        if name in seen:
            raise RecordError(
                f"{path}: duplicate column '{name}'"
                + (f" (from '{seen[name]}' and '{column}')" if seen[name] != column else "")
            )
        seen[name], names[column] = column, name
    return names


def _parse_columns(
    frame: pd.DataFrame,
    path: Path,
    records: RecordsConfig,
    time: str | None,
    decimal: str | None,
) -> dict[str, pd.Series]:
    """The kept columns as float Series indexed by file row; the time column in seconds."""
    clock = time is not None and (
        records.time_format == "iso" or pd.api.types.is_datetime64_any_dtype(frame[time].dtype)
    )
    if path.suffix.lower() == ".parquet":
        for column in frame:
            _check_parquet_type(frame[column], path, clock=clock and column == time)
    numbers = [c for c in frame.columns if not (clock and c == time)]
    decimal = decimal or _detect_decimal(frame[numbers], path)
    return {
        column: _clock_seconds(frame[column], path)
        if clock and column == time
        else _numeric_column(frame[column], path, decimal=decimal)
        for column in frame.columns
    }


def _read_table(path: Path, records: RecordsConfig) -> tuple[pd.DataFrame, str | None]:
    """A run file's cells under its header, indexed by file row, and its CSV delimiter."""
    if not path.is_file():
        raise RecordError(f"{path}: no such file{_by_name(path)}")
    if path.stat().st_size == 0:
        raise RecordError(f"{path}: empty file")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        return _read_parquet(path), None
    if suffix != ".csv":
        raise RecordError(f"{path}: unsupported file type '{suffix}' (use .csv or .parquet)")
    return _read_csv(path, records)


def _read_csv(path: Path, records: RecordsConfig) -> tuple[pd.DataFrame, str]:
    """A CSV's cells as text, and its delimiter (numbers are parsed per column later, so that
    errors can name the row)."""
    text = _decoded(path)
    lines = text[:_SNIFF_CHARS].splitlines()
    if not lines or not lines[0].strip():
        raise RecordError(f"{path}: empty file (no header row)")
    head = [line for line in lines if line.strip()]
    delimiter = _delimiter(head[: _SNIFF_LINES + 1], path, records.delimiter)
    try:
        cells = pd.read_csv(
            io.StringIO(text),
            sep=delimiter,
            header=None,
            dtype=str,
            keep_default_na=False,
            skipinitialspace=True,
        )
    except pd.errors.ParserError as error:
        found = _EXPECTED_FIELDS.search(str(error))
        if found is None:
            raise RecordError(f"{path}: not a readable CSV file ({_one_line(error)})") from None
        expected, row, saw = found.groups()
        raise RecordError(
            f"{path}: row {row}: {saw} fields but the header has {expected} "
            "(a stray delimiter, or a name missing from the header)"
        ) from None
    cells.index = _row_numbers(text, len(cells))
    header = [name or f"Unnamed: {i}" for i, name in enumerate(cells.iloc[0])]
    if header[-1].startswith("Unnamed") and (cells.iloc[1:, -1] == "").all():
        cells, header = cells.iloc[:, :-1], header[:-1]  # a delimiter that ends every line
    _check_unique(header, path)
    body = cells.iloc[1 + records.skip_rows :]
    body.columns = header
    return body, delimiter


def _decoded(path: Path) -> str:
    """A text file's content: UTF-8 with or without a byte-order mark, or UTF-16 with one."""
    raw = path.read_bytes()
    utf16 = raw[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)
    try:
        return raw.decode("utf-16" if utf16 else "utf-8-sig")
    except UnicodeDecodeError as error:
        row = raw.count(b"\n", 0, error.start) + 1
        raise RecordError(
            f"{path}: row {row}: not {'UTF-16' if utf16 else 'UTF-8'} text (byte "
            f"0x{raw[error.start]:02x}); save the file as UTF-8"
        ) from None


def _delimiter(head: list[str], path: Path, declared: str | None) -> str:
    """The delimiter: the declared one, else the one that splits the header into fields and
    most of the rows under it into as many (or, where rows are broken, the header alone). A
    semicolon is never taken undeclared."""
    fits = [c for c in DELIMITERS if _splits(head, c)]
    fits = fits or [c for c in DELIMITERS if _fields(head[0], c) > 1]
    shown = head[0] if len(head[0]) <= 60 else head[0][:57] + "..."
    if declared is not None:
        if fits and declared not in fits and _fields(head[0], declared) == 1:
            raise RecordError(
                f"{path}: looks {DELIMITERS[fits[0]]}-delimited (header {shown!r}), but "
                f"the delimiter is {declared!r}; set data.records.delimiter: {fits[0]!r}"
            )
        return declared
    if len(fits) > 1:
        raise RecordError(
            f"{path}: the header {shown!r} splits on "
            f"{' and '.join(repr(c) for c in fits)} alike; set data.records.delimiter"
        )
    if fits == [";"]:
        # Semicolon files come from spreadsheets of decimal-comma locales: the user says so
        # once, rather than the reader guessing two conventions at a time.
        raise RecordError(
            f"{path}: looks semicolon-delimited (header {shown!r}); declare it with "
            "data.records.delimiter: ';' (nowcast: --delimiter ';')"
        )
    if fits:
        return fits[0]
    # One column: any delimiter that splits no line will do (a decimal comma is not one).
    return next((c for c in DELIMITERS if all(_fields(line, c) == 1 for line in head)), ",")


def _splits(head: list[str], delimiter: str) -> bool:
    counts = [_fields(line, delimiter) for line in head]
    matching = sum(n == counts[0] for n in counts[1:])
    return counts[0] > 1 and 2 * matching >= len(counts) - 1


def _fields(line: str, delimiter: str) -> int:
    return len(next(csv.reader([line], delimiter=delimiter), []))


def _row_numbers(text: str, count: int) -> np.ndarray:
    """The file row of each of ``count`` rows read: pandas skips blank lines, a user counts
    them. Where the two counts disagree (a quoted line break), rows are counted as read."""
    lines = text.count("\n") + (not text.endswith("\n"))
    if lines != count:
        numbers = [i for i, line in enumerate(text.splitlines(), 1) if line.strip()]
        if len(numbers) == count:
            return np.array(numbers)
    return np.arange(1, count + 1)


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
        raise RecordError(f"{path}: not a readable Parquet file ({_one_line(error)})") from None
    _check_unique(table.column_names, path)
    frame = table.to_pandas()
    frame.index = np.arange(1, len(frame) + 1)  # no header row: row 1 is the first
    return frame


def _check_unique(header: list[str], path: Path) -> None:
    seen = set()
    for name in header:
        if name in seen:
            raise RecordError(f"{path}: duplicate column '{name}'")
        seen.add(name)


def _check_parquet_type(column: pd.Series, path: Path, clock: bool = False) -> None:
    """Refuse a Parquet column of a type that is not a number (or, for time, a clock)."""
    dtype = column.dtype
    types = pd.api.types
    if clock and (types.is_datetime64_any_dtype(dtype) or types.is_string_dtype(dtype)):
        return
    if types.is_numeric_dtype(dtype) and not types.is_bool_dtype(dtype):
        return
    raise RecordError(
        f"{path}: column '{column.name}': Parquet type {dtype}, not a number (row 1: "
        f"{str(column.iloc[0])!r}); write it as float64"
    )


def _detect_decimal(cells: pd.DataFrame, path: Path) -> str:
    """A comma where the first rows' cells have decimal commas and none a decimal point."""
    found: dict[str, str] = {}
    for mark, pattern in ((",", r"\d,\d|^[-+]?,\d"), (".", r"\d\.\d|^[-+]?\.\d")):
        for column in cells:
            head = cells[column].iloc[:_SNIFF_ROWS].astype(str)
            hit = head.str.contains(pattern).to_numpy()
            if hit.any():
                row = int(np.argmax(hit))
                found[mark] = f"column '{column}', row {head.index[row]}: {head.iloc[row]!r}"
                break
    if set(found) == {",", "."}:
        raise RecordError(
            f"{path}: numbers with decimal commas ({found[',']}) and points ({found['.']}); "
            "set data.records.decimal"
        )
    return "," if "," in found else "."


def _numeric_column(column: pd.Series, path: Path, decimal: str = ".") -> pd.Series:
    """A column as float64; the first bad cell is reported with its row in the file."""
    name = column.name
    if pd.api.types.is_numeric_dtype(column.dtype) and not pd.api.types.is_bool_dtype(column.dtype):
        values = column.to_numpy(dtype=float, na_value=np.nan)
    else:
        text = column.astype(str).str.strip()
        number = text.str.replace(",", ".", regex=False) if decimal == "," else text
        values = pd.to_numeric(number, errors="coerce").to_numpy(dtype=float)
        unparsed = np.isnan(values) & ~text.str.lower().isin(["nan", ""]).to_numpy()
        if decimal == ",":  # a point there is a thousands separator: 1.234 means 1234
            unparsed |= text.str.contains(".", regex=False).to_numpy()
        if unparsed.any():
            row = int(np.argmax(unparsed))
            cell = text.iloc[row]
            raise RecordError(
                f"{path}: column '{name}', row {column.index[row]}: non-numeric value {cell!r}"
                + _hint(cell, name=str(name), first=row == 0, decimal=decimal)
            )
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argmax(bad))
        what = "NaN or empty" if np.isnan(values[row]) else "infinite"
        raise RecordError(f"{path}: column '{name}', row {column.index[row]}: {what} value")
    return pd.Series(values, index=column.index, name=name)


def _hint(cell: str, name: str, first: bool, decimal: str) -> str:
    """What a non-numeric cell most likely is, where it looks like a known mistake."""
    if cell == name:
        return " (the header again: two files joined?)"
    if decimal == "," and "." in cell:
        return " (data.records.decimal is ',', so a '.' would be a thousands separator)"
    if re.fullmatch(r"[-+]?\d*,\d+([eE][-+]?\d+)?", cell):
        return " (a decimal comma? set data.records.decimal: ',')"
    if re.search(r"\d:\d\d", cell):
        return " (a clock time? set data.records.time_format: iso)"
    if first:
        return " (units under the header? data.records.skip_rows skips such rows)"
    return ""


def _clock_seconds(column: pd.Series, path: Path) -> pd.Series:
    """ISO 8601 times (dated or clock-only strings, or Parquet timestamps) as seconds from
    the first."""
    if pd.api.types.is_datetime64_any_dtype(column.dtype):
        stamps = column
    else:
        text = column.astype(str).str.strip().str.replace(",", ".", regex=False)  # ISO: either
        if text.str.fullmatch(r"\d{1,2}:\d{2}:\d{2}(\.\d+)?").all():
            stamps = pd.to_timedelta(text, errors="coerce")
        else:
            stamps = pd.to_datetime(text, format="ISO8601", utc=True, errors="coerce")
    bad = stamps.isna().to_numpy()
    if bad.any():
        row = int(np.argmax(bad))
        cell = column.iloc[row]
        what = "empty value" if pd.isna(cell) or not str(cell).strip() else repr(cell)
        raise RecordError(
            f"{path}: column '{column.name}', row {column.index[row]}: {what} is not an "
            "ISO 8601 time (data.records.time_format: iso)"
        )
    seconds = (stamps - stamps.iloc[0]) / pd.Timedelta(seconds=1)
    return pd.Series(seconds.to_numpy(dtype=float), index=column.index, name=column.name)


def _check_limits(
    numeric: dict[str, pd.Series], path: Path, limits: dict[str, tuple[float, float]]
) -> None:
    """Refuse the first value outside its variable's declared [low, high]."""
    for name, (low, high) in limits.items():
        if name not in numeric:
            continue  # a column the config does not use
        values = numeric[name]
        outside = ((values < low) | (values > high)).to_numpy()
        if outside.any():
            row = int(np.argmax(outside))
            raise RecordError(
                f"{path}: column '{values.name}', row {values.index[row]}: value "
                f"{values.iloc[row]:g} outside data.records.limits.{name} [{low:g}, {high:g}]"
            )


def _rate_from_time(time: pd.Series, path: Path) -> float:
    """The sample rate of a strictly increasing, uniform time column (seconds)."""
    name, values, rows = time.name, time.to_numpy(), time.index
    if len(values) < 2:
        raise RecordError(f"{path}: column '{name}' has one row; cannot tell the rate")
    step = np.diff(values)
    not_increasing = step <= 0
    if not_increasing.any():
        row = int(np.argmax(not_increasing)) + 1
        raise RecordError(
            f"{path}: column '{name}', row {rows[row]}: time not strictly increasing "
            f"({values[row - 1]:g} then {values[row]:g})"
        )
    period = float(np.median(step))
    off = np.abs(step - period) > TIME_JITTER_TOLERANCE * period
    if off.any():
        row = int(np.argmax(off)) + 1
        raise RecordError(
            f"{path}: column '{name}', row {rows[row]}: time step {step[row - 1]:g} s differs "
            f"from the typical {period:g} s by more than {TIME_JITTER_TOLERANCE:.0%} "
            "(a gap or non-uniform sampling)"
        )
    # The mean step over the whole span: exact to the precision of the first and last stamps,
    # where a median of rounded steps can be off enough to shift decimation by a sample.
    return (len(values) - 1) / float(values[-1] - values[0])


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


def surrogate_records(
    seed: int = 5415, rate_hz: float | None = None, condition: str | None = None
) -> list[Record]:
    """The embedded surrogate's 8 runs as records (at ``rate_hz``, causally resampled), in the
    sea ``condition`` (a packaged name or a file; None: the paper's)."""
    from hpo_nowcast.data import seakeeping
    from hpo_nowcast.data.conditions import condition_surrogate

    runs = seakeeping.generate(condition_surrogate(condition, seed))
    records = [
        Record(f"run{i + 1}", seakeeping.GENERATOR_RATE_HZ, seakeeping.VARIABLES, values)
        for i, values in enumerate(runs)
    ]
    return records if rate_hz is None else [resample(r, rate_hz) for r in records]


def pooled_surrogate_records(seed: int, condition: str | tuple[str, ...] | None) -> list[Record]:
    """The runs of one sea condition (run1 .. run8), or of several pooled (named
    ``<condition>-run1`` ..., a file's condition by its file's stem)."""
    if condition is None or isinstance(condition, str):
        return surrogate_records(seed, condition=condition)
    pooled = []
    for named in condition:
        stem = Path(named).stem
        pooled += [
            dataclasses.replace(record, name=f"{stem}-{record.name}")
            for record in surrogate_records(seed, condition=named)
        ]
    return pooled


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
