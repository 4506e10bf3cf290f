"""Laboratory records as they come: other dialects are read, and every bad input is refused
in one line that names the file, the column and the row."""

from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hpo_nowcast.config import DataConfig, ModelConfig, RecordsConfig, RunConfig, config_from_dict
from hpo_nowcast.data.records import Record, load_records, read_record
from hpo_nowcast.errors import ConfigError, RecordError
from hpo_nowcast.models.checkpoint import Checkpoint

HAKUSAN_SEMICOLON = "YawRate;Rolling\n-2,92;-1,39\n-2,63;-2,34\n-1,48;-2,46\n"
ISO = "time,a\n2024-05-01T12:00:00.000,1\n2024-05-01T12:00:00.100,2\n2024-05-01T12:00:00.200,3\n"


def read(path: Path, content: str | bytes, **records) -> Record:
    """Write ``content`` to ``path`` and read it with a records config of ``records``."""
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return read_record(path, RecordsConfig(files=(str(path),), **records))


@pytest.mark.parametrize(
    ("content", "records", "first", "rate_hz"),
    [
        (
            HAKUSAN_SEMICOLON,
            {"delimiter": ";", "time_column": None, "sample_rate_hz": 1.0},
            [-2.92, -1.39],
            1.0,
        ),
        ("time\ta\tb\n0\t1.5\t2\n0.1\t2\t3\n", {}, [1.5, 2.0], 10.0),  # a tab, detected
        ("time|a\n0|1,5\n0,5|2,5\n", {}, [1.5], 2.0),  # a pipe and decimal commas, detected
        (b"\xef\xbb\xbftime,a\n0,1\n0.1,2\n", {}, [1.0], 10.0),  # a UTF-8 byte-order mark
        ("time\ta\n0\t1\n0.1\t2\n".encode("utf-16"), {}, [1.0], 10.0),  # UTF-16 with its mark
        ("time,roll\ns,deg\n0,1\n0.1,2\n", {"skip_rows": 1}, [1.0], 10.0),  # a unit row
        (ISO, {"time_format": "iso"}, [1.0], 10.0),
        ("time,a\n12:00:00.0,1\n12:00:00.5,2\n12:00:01.0,3\n", {"time_format": "iso"}, [1.0], 2.0),
        ("time,a\r\n0,1\r\n0.1,2\r\n", {}, [1.0], 10.0),  # Windows line ends
        ("time,a,\n0,1,\n0.1,2,\n", {}, [1.0], 10.0),  # a delimiter that ends every line
        ('time,a\n0,"1,5"\n"0,1","2,5"\n', {"decimal": ","}, [1.5], 10.0),  # quoted decimal commas
        ("time,a\n0,1\n\n0.1,2\n", {}, [1.0], 10.0),  # a blank line
    ],
)
def test_other_dialects_are_read(tmp_path, content, records, first, rate_hz):
    record = read(tmp_path / "r.csv", content, **records)
    assert record.values[0].tolist() == first
    assert record.rate_hz == pytest.approx(rate_hz)


def test_iso_time_counts_seconds_from_the_first_across_time_zones(tmp_path):
    text = (
        "time,a\n2024-05-01T12:00:00+02:00,1\n2024-05-01T10:00:01Z,2\n2024-05-01T12:00:02+02:00,3\n"
    )
    record = read(tmp_path / "r.csv", text, time_format="iso")
    assert record.rate_hz == pytest.approx(1.0) and record.start_s == 0.0


SEMICOLON_HEADER = "(header 'YawRate;Rolling')"
REFUSED = [
    (
        HAKUSAN_SEMICOLON,
        {"columns": {"YawRate": "yaw_rate"}},  # the mapping no longer hides the real problem
        f"looks semicolon-delimited {SEMICOLON_HEADER}; declare it with "
        "data.records.delimiter: ';' (nowcast: --delimiter ';')",
    ),
    (
        HAKUSAN_SEMICOLON,
        {"delimiter": ","},
        f"looks semicolon-delimited {SEMICOLON_HEADER}, but the delimiter is ','; "
        "set data.records.delimiter: ';'",
    ),
    (
        "time,a;b\n0,1;2\n0.1,2;3\n",
        {},
        "the header 'time,a;b' splits on ',' and ';' alike; set data.records.delimiter",
    ),
    (
        HAKUSAN_SEMICOLON,
        {"delimiter": ";", "decimal": "."},
        "column 'YawRate', row 2: non-numeric value '-2,92' "
        "(a decimal comma? set data.records.decimal: ',')",
    ),
    (
        "t;a\n0;1.234,5\n1;2\n",
        {"delimiter": ";", "decimal": ","},
        "column 'a', row 2: non-numeric value '1.234,5' "
        "(data.records.decimal is ',', so a '.' would be a thousands separator)",
    ),
    (
        "t;a\n0;1,5\n1.0;2\n",
        {"delimiter": ";"},
        "numbers with decimal commas (column 'a', row 2: '1,5') and points "
        "(column 't', row 3: '1.0'); set data.records.decimal",
    ),
    (
        "time,roll\ns,deg\n0,1\n0.1,2\n",
        {},
        "column 'time', row 2: non-numeric value 's' "
        "(units under the header? data.records.skip_rows skips such rows)",
    ),
    (
        "time,roll\ns,deg\n0,1\n0.1,x\n",
        {"skip_rows": 1},
        "column 'roll', row 4: non-numeric value 'x'",
    ),
    (
        ISO,
        {},
        "column 'time', row 2: non-numeric value '2024-05-01T12:00:00.000' "
        "(a clock time? set data.records.time_format: iso)",
    ),
    (
        ISO.replace("12:00:00.100", "12h00"),
        {"time_format": "iso"},
        "column 'time', row 3: '2024-05-01T12h00' is not an ISO 8601 time "
        "(data.records.time_format: iso)",
    ),
    (
        ISO.replace("00.200", "00.050"),
        {"time_format": "iso"},
        "column 'time', row 4: time not strictly increasing (0.1 then 0.05)",
    ),
    (
        "time,roll\n0,1\n0.1,1e30\n",
        {"limits": {"roll": [-90, 90]}},
        "column 'roll', row 3: value 1e+30 outside data.records.limits.roll [-90, 90]",
    ),
    (
        "time,roll\n0,1\n0.1,2\n",
        {"limits": {"heave": [-9, 9]}},
        "data.records.limits names 'heave', which the file lacks (its variables: time, roll)",
    ),
    (
        "time,roll\ns,\xb0\n".encode("latin-1"),
        {},
        "row 2: not UTF-8 text (byte 0xb0); save the file as UTF-8",
    ),
    (
        "time,a\n0,1,2\n0.1,2,3\n",
        {},
        "row 2: 3 fields but the header has 2 (a stray delimiter, or a name missing from the "
        "header)",
    ),
    ("time,a,b\n0,1,2\n0.1,2\n", {}, "column 'b', row 3: NaN or empty value"),
    (
        "time,a\n0,1\n0.1,2\ntime,a\n0.2,3\n",
        {},
        "column 'time', row 4: non-numeric value 'time' (the header again: two files joined?)",
    ),
    ("time,a\n0,1\n\n0.1,x\n", {}, "column 'a', row 4: non-numeric value 'x'"),  # blank lines count
]


@pytest.mark.parametrize(("content", "records", "message"), REFUSED)
def test_messy_records_are_refused_in_one_line(tmp_path, content, records, message):
    path = tmp_path / "bad.csv"
    with pytest.raises(RecordError) as info:
        read(path, content, **records)
    assert str(info.value) == f"{path}: {message}"


@pytest.mark.parametrize(
    ("column", "first"),
    [
        (["1.5", "2"], "'1.5'"),
        ([True, False], "'True'"),
        (pd.to_datetime(["2024-05-01", "2024-05-02"]), "'2024-05-01 00:00:00'"),
    ],
)
def test_a_parquet_column_of_another_type_is_refused(tmp_path, column, first):
    pytest.importorskip("pyarrow")
    path = tmp_path / "r.parquet"
    pd.DataFrame({"time": [0.0, 0.1], "a": column, "notes": ["calm", "gust"]}).to_parquet(path)
    records = RecordsConfig(files=(str(path),))
    with pytest.raises(RecordError) as info:
        read_record(path, records, wanted={"a"})  # the notes go unchecked
    dtype = pd.read_parquet(path)["a"].dtype  # its name depends on the pandas version
    assert str(info.value).startswith(f"{path}: column 'a': Parquet type {dtype}, not a number")
    assert str(info.value).endswith(f"(row 1: {first}); write it as float64")


def test_parquet_timestamps_and_missing_values(tmp_path):
    pytest.importorskip("pyarrow")
    stamps = pd.Timestamp("2024-05-01 12:00") + pd.to_timedelta([0.0, 0.5, 1.0], unit="s")
    pd.DataFrame({"time": stamps, "a": [1.0, 2.0, 3.0]}).to_parquet(tmp_path / "t.parquet")
    record = read_record(tmp_path / "t.parquet", RecordsConfig(files=("x",)))
    assert record.rate_hz == pytest.approx(2.0) and record.start_s == 0.0
    holes = pd.array([1, None, 3], dtype="Int64")
    pd.DataFrame({"time": [0.0, 0.1, 0.2], "a": holes}).to_parquet(tmp_path / "n.parquet")
    with pytest.raises(RecordError, match=r"n.parquet: column 'a', row 2: NaN or empty value$"):
        read_record(tmp_path / "n.parquet", RecordsConfig(files=("x",)))


def test_no_automatic_check_flags_a_wet_probes_spikes(tmp_path):
    """Immersion probes are dry (zero) most of the time and spike when wet: that is data."""
    t = np.arange(400) / 10.0
    probe = np.where(np.arange(400) % 37 == 0, 5.0, 0.0)  # rare, tall, one sample wide
    text = "time,ip3\n" + "".join(f"{a:g},{b:g}\n" for a, b in zip(t, probe, strict=True))
    record = read(tmp_path / "r.csv", text)
    np.testing.assert_array_equal(record.values[:, 0], probe)
    limited = read(tmp_path / "r.csv", text, limits={"ip3": [0.0, 10.0]})
    np.testing.assert_array_equal(limited.values[:, 0], probe)


@pytest.mark.parametrize(
    ("records", "message"),
    [
        ({"delimiter": "ab"}, "data.records.delimiter: one character such as"),
        ({"delimiter": "."}, "data.records.delimiter: one character such as"),
        ({"decimal": ";"}, "data.records.decimal: '.' or ',', got ';'"),
        ({"skip_rows": -1}, "data.records.skip_rows: must be non-negative"),
        ({"limits": {"roll": [5, -5]}}, "data.records.limits.roll: [low, high] with low < high"),
        ({"limits": {"roll": [1, 2, 3]}}, "data.records.limits.roll: expected 2 items, got 3"),
        ({"time_format": "clock"}, "data.records.time_format: 'clock' is not one of seconds, iso"),
        ({"time_format": "iso", "time_column": None}, "iso needs a time_column"),
    ],
)
def test_bad_dialect_keys_name_the_key(records, message):
    raw = {"data": {"source": "records", "records": {"files": ["r.csv"], **records}}}
    with pytest.raises(ConfigError, match="^x.yaml: ") as info:
        config_from_dict(raw, source="x.yaml")
    assert message in str(info.value)


def test_the_dialect_keys_round_trip_through_the_config():
    records = {"files": ["r.csv"], "delimiter": "\t", "decimal": ",", "skip_rows": 2}
    raw = {"data": {"source": "records", "records": {**records, "limits": {"roll": [-90, 90]}}}}
    config = config_from_dict(raw)
    assert config.data.records.limits == {"roll": (-90.0, 90.0)}
    assert config_from_dict(config.to_dict()) == config


def test_a_run_whose_columns_differ_names_both_files(tmp_path):
    (tmp_path / "a.csv").write_text("time,a,b\n0,1,2\n0.1,1,2\n")
    (tmp_path / "b.csv").write_text("time,a\n0,1\n0.1,1\n")
    data = DataConfig(source="records", records=RecordsConfig(folder=str(tmp_path)), rate_hz=10.0)
    with pytest.raises(RecordError) as info:
        load_records(data)
    assert str(info.value) == (
        f"{tmp_path / 'b.csv'}: variables ['a'] differ from {tmp_path / 'a.csv'}'s ['a', 'b']"
    )


def tiny_model(folder: Path) -> Path:
    """An exported GRU over variables a and b at 10 Hz (8 steps in, 5 out), untrained."""
    from hpo_nowcast.models.model import Seq2Seq
    from hpo_nowcast.onboard.export import export_model

    torch.manual_seed(0)
    config = RunConfig(data=DataConfig(rate_hz=10.0), model=ModelConfig(hidden_units=8))
    model = Seq2Seq(
        input_size=2, output_size=2, encoder_steps=8, decoder_steps=5, config=config.model
    ).eval()
    scaler = {"variables": ["a", "b"], "minimum": [-1.0, -1.0], "maximum": [1.0, 1.0]}
    data = {"variables": ["a", "b"], "inputs": ["a", "b"], "targets": ["a", "b"], "rate_hz": 10.0}
    data |= {"encoder_steps": 8, "decoder_steps": 5, "scaler": scaler}
    return export_model(Checkpoint(model, config, data, {}), folder / "m.safetensors")


def test_nowcast_reads_a_lab_record_with_its_flags_and_refuses_it_without(tmp_path, capsys):
    """Semicolons, decimal commas (in the clock times too, as ISO 8601 allows) and units."""
    from hpo_nowcast.cli import main

    start = datetime(2024, 5, 1, 12)
    rows = [
        f"{(start + timedelta(seconds=i / 10)).isoformat(timespec='milliseconds')};"
        f"{np.sin(i / 10):.4f};{np.cos(i / 10):.4f}".replace(".", ",")
        for i in range(60)
    ]
    (tmp_path / "lab.csv").write_text("time;a;b\nUTC;m;deg\n" + "\n".join(rows) + "\n")
    model = tiny_model(tmp_path)
    common = ["nowcast", "--model", str(model), "--input", str(tmp_path / "lab.csv")]
    common += ["--out", str(tmp_path / "out.csv"), "--samples", "4", "--no-progress"]
    assert main(common) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "looks semicolon-delimited" in error
    flags = ["--delimiter", ";", "--skip-rows", "1", "--time-format", "iso"]
    assert main([*common, *flags]) == 0
    assert "60 samples at 10 Hz" in capsys.readouterr().out


# The property: random valid records in random dialects read as pandas reads them when it is
# told the dialect; defined corruptions are refused in one line, never with a traceback.

NAMES = st.lists(
    st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,6}", fullmatch=True).filter(lambda n: n != "time"),
    min_size=1,
    max_size=4,
    unique=True,
)
FLOATS = st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False)


@dataclass(frozen=True)
class Dialect:
    """How a random record is written: the CSV conventions of one laboratory."""

    delimiter: str
    decimal: str
    bom: bool
    crlf: bool
    skip_rows: int
    iso: bool
    declared: bool  # the dialect is given in the config (a semicolon always is)

    def records(self, path: Path) -> RecordsConfig:
        declared = self.declared or self.delimiter == ";"
        return RecordsConfig(
            files=(str(path),),
            delimiter=self.delimiter if declared else None,
            decimal=self.decimal if declared else None,
            skip_rows=self.skip_rows,
            time_format="iso" if self.iso else "seconds",
        )


@st.composite
def dialects(draw) -> Dialect:
    delimiter = draw(st.sampled_from([",", ";", "\t", "|"]))
    return Dialect(
        delimiter=delimiter,
        decimal="." if delimiter == "," else draw(st.sampled_from([".", ","])),
        bom=draw(st.booleans()),
        crlf=draw(st.booleans()),
        skip_rows=draw(st.integers(0, 2)),
        iso=draw(st.booleans()),
        declared=draw(st.booleans()),
    )


@st.composite
def tables(draw) -> tuple[list[str], list[list[str]], float]:
    """A header, rows of cells (time first, '.' as the decimal point) and the sample rate."""
    names = draw(NAMES)
    rows = draw(st.integers(3, 25))
    values = draw(arrays(np.float64, (rows, len(names)), elements=FLOATS))
    rate_hz = draw(st.sampled_from([1.0, 2.0, 8.6, 10.0, 50.0, 129.2]))
    start_s = draw(st.integers(0, 10_000)) / 8
    cells = [
        [f"{start_s + i / rate_hz:.6f}", *map(repr, row.tolist())] for i, row in enumerate(values)
    ]
    return ["time", *names], cells, rate_hz


def in_dialect(cells: list[list[str]], dialect: Dialect) -> list[list[str]]:
    """The cells as ``dialect`` writes them: ISO clock times (across a midnight), decimal
    commas."""
    start = datetime(2024, 5, 1, 23, 59)
    rows = []
    for time, *values in cells:
        if dialect.iso:
            time = (start + timedelta(seconds=float(time))).isoformat()
        elif dialect.decimal == ",":
            time = time.replace(".", ",")
        rows.append([time, *(v.replace(".", dialect.decimal) for v in values)])
    return rows


def written(path: Path, header: list[str], rows: list[list[str]], dialect: Dialect) -> Path:
    """A CSV of ``rows`` under ``header``, with ``dialect``'s unit rows, line ends and BOM."""
    units = [["UTC" if dialect.iso else "s", *("m/s" for _ in header[1:])]] * dialect.skip_rows
    lines = [dialect.delimiter.join(row) for row in [header, *units, *rows]]
    text = ("\r\n" if dialect.crlf else "\n").join(lines) + "\n"
    path.write_bytes(("\ufeff" if dialect.bom else "").encode() + text.encode())
    return path


def pandas_reads(path: Path, dialect: Dialect) -> pd.DataFrame:
    """The same file read by pandas, told the dialect."""
    return pd.read_csv(
        path,
        sep=dialect.delimiter,
        decimal=dialect.decimal,
        skiprows=range(1, 1 + dialect.skip_rows),
        encoding="utf-8-sig",
        dtype={"time": str} if dialect.iso else None,
    )


@settings(max_examples=80, deadline=None)
@given(table=tables(), dialect=dialects())
def test_random_records_in_random_dialects_read_as_pandas_reads_them(
    tmp_path_factory, table, dialect
):
    header, cells, _ = table
    path = tmp_path_factory.mktemp("r") / "run.csv"
    written(path, header, in_dialect(cells, dialect), dialect)
    record = read_record(path, dialect.records(path))
    frame = pandas_reads(path, dialect)
    assert record.variables == tuple(header[1:])
    np.testing.assert_array_equal(record.values, frame[header[1:]].to_numpy(dtype=float))
    if dialect.iso:
        stamps = pd.to_datetime(frame["time"], format="ISO8601")
        seconds = ((stamps - stamps.iloc[0]) / pd.Timedelta(seconds=1)).to_numpy()
    else:
        seconds = frame["time"].to_numpy(dtype=float)
    assert record.start_s == seconds[0]
    span = (len(seconds) - 1) / (seconds[-1] - seconds[0])
    assert record.rate_hz == pytest.approx(span, rel=1e-12)


CORRUPTIONS = (
    "non-numeric cell",
    "empty cell",
    "time step reversed",
    "duplicated column name",
    "header repeated as a row",
    "header name removed",
)


def corrupted(
    header: list[str], rows: list[list[str]], corruption: str, at: tuple[int, int]
) -> tuple[list[str], str]:
    """Apply ``corruption`` at ``at`` (row, column) in place; the header and what the error
    must say (row numbers count from 1 at the header, as the rows of ``written`` do)."""
    row, column = at
    if corruption in ("non-numeric cell", "empty cell"):
        rows[row][column] = "abc" if corruption == "non-numeric cell" else ""
        return header, f"column '{header[column]}', row {row + 2}"
    if corruption == "time step reversed":
        rows[row][0], rows[row + 1][0] = rows[row + 1][0], rows[row][0]
        return header, f"column 'time', row {row + 3}: time not strictly increasing"
    if corruption == "duplicated column name":
        for cells in rows:
            cells.append(cells[column])
        return [*header, header[column]], f"duplicate column '{header[column]}'"
    if corruption == "header repeated as a row":
        rows.insert(row + 1, list(header))
        return header, f"column 'time', row {row + 3}"
    return header[:column] + header[column + 1 :], "row 2: "  # the first row is one too long


@settings(max_examples=100, deadline=None)
@given(
    table=tables(),
    dialect=dialects(),
    corruption=st.sampled_from(CORRUPTIONS),
    data=st.data(),
)
def test_corrupted_records_get_one_error_line(tmp_path_factory, table, dialect, corruption, data):
    header, cells, _ = table
    at = (
        data.draw(st.integers(0, len(cells) - 2), label="row"),
        data.draw(st.integers(0, len(header) - 1), label="column"),
    )
    dialect = replace(dialect, skip_rows=0)  # so that rows count as corrupted() counts them
    rows = in_dialect(cells, dialect)
    header, expected = corrupted(header, rows, corruption, at)
    path = written(tmp_path_factory.mktemp("r") / "run.csv", header, rows, dialect)
    with pytest.raises(RecordError) as info:
        read_record(path, dialect.records(path))
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    if dialect.declared or dialect.delimiter == ";":  # detection may refuse a broken header first
        assert expected in message


@settings(max_examples=50, deadline=None)
@given(table=tables(), dialect=dialects(), data=st.data())
def test_a_removed_column_is_refused_in_one_line(tmp_path_factory, table, dialect, data):
    header, cells, rate_hz = table
    column = data.draw(st.integers(0, len(header) - 1), label="column")
    folder = tmp_path_factory.mktemp("r")
    rows = in_dialect(cells, dialect)
    written(folder / "a.csv", header, rows, dialect)
    fewer = [r[:column] + r[column + 1 :] for r in rows]
    written(folder / "b.csv", header[:column] + header[column + 1 :], fewer, dialect)
    records = replace(dialect.records(folder / "a.csv"), files=(), folder=str(folder))
    with pytest.raises(RecordError) as info:
        load_records(DataConfig(source="records", records=records, rate_hz=rate_hz))
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{folder / 'b.csv'}: ")
    if column == 0:
        assert "no 'time' column" in message
    elif len(header) == 2:
        assert "no variable columns besides time" in message
    else:
        assert "differ from" in message


@settings(max_examples=100, deadline=None)
@given(text=st.text(st.sampled_from(list('0123456789.,;\t|\n\r -+e"abc:T\x00\ufeff')), max_size=60))
def test_arbitrary_text_is_read_or_refused_never_a_traceback(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("r") / "run.csv"
    path.write_text("time,a\n" + text)
    try:
        read_record(path, RecordsConfig(files=(str(path),), sample_rate_hz=1.0))
    except RecordError as error:
        assert "\n" not in str(error) and str(error).startswith(f"{path}: ")
