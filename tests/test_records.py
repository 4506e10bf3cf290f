import numpy as np
import pandas as pd
import pytest
from helpers import HAKUSAN

from hpo_nowcast.config import DataConfig, RecordsConfig
from hpo_nowcast.data.records import CausalResampler, Record, load_records, read_record, resample
from hpo_nowcast.errors import RecordError


def write_csv(path, text):
    path.write_text(text)
    return path


GOOD = "time,a,b\n0.0,1,2\n0.1,2,3\n0.2,3,4\n0.3,4,5\n"


def test_reads_a_good_csv(tmp_path):
    record = read_record(write_csv(tmp_path / "r.csv", GOOD), RecordsConfig(files=("x",)))
    assert record.variables == ("a", "b")
    assert record.rate_hz == pytest.approx(10.0)
    np.testing.assert_array_equal(record.values[:, 0], [1, 2, 3, 4])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty file"),
        ("time,a,b\n", "empty file (a header but no rows)"),
        ("time,a,a\n0,1,2\n0.1,1,2\n", "duplicate column 'a'"),
        ("time,a,b\n0,1,2\n0.1,x,2\n", "column 'a', row 3: non-numeric value 'x'"),
        ("time,a,b\n0,1,2\n0.1,,2\n", "column 'a', row 3: NaN or empty value"),
        ("time,a,b\n0,1,2\n0.1,nan,2\n", "column 'a', row 3: NaN or empty value"),
        ("time,a,b\n0,1,2\n0.1,1,inf\n", "column 'b', row 3: infinite value"),
        ("time,a,b\n0,1,2\n0.1,1,2\n0.1,1,2\n", "row 4: time not strictly increasing"),
        ("time,a,b\n0,1,2\n0.1,1,2\n0.2,1,2\n0.5,1,2\n", "row 5: time step 0.3 s differs"),
    ],
)
def test_bad_csv_gets_a_one_line_error(tmp_path, text, message):
    path = write_csv(tmp_path / "bad.csv", text)
    with pytest.raises(RecordError) as info:
        read_record(path, RecordsConfig(files=("x",)))
    assert str(path) in str(info.value) and message in str(info.value)
    assert "\n" not in str(info.value)


def test_column_mapping_errors(tmp_path):
    path = write_csv(tmp_path / "r.csv", GOOD)
    with pytest.raises(RecordError, match="missing column 'roll'"):
        read_record(path, RecordsConfig(files=("x",), columns={"roll": "roll_deg"}))
    with pytest.raises(RecordError, match="duplicate column 'a' \\(from 'a' and 'b'\\)"):
        read_record(path, RecordsConfig(files=("x",), columns={"b": "a"}))


def test_unused_columns_are_not_checked(tmp_path):
    path = write_csv(tmp_path / "r.csv", "time,a,notes\n0,1,calm\n0.1,2,gust\n")
    data = DataConfig(
        source="records", records=RecordsConfig(files=(str(path),)), rate_hz=10.0, variables=("a",)
    )
    (record,) = load_records(data)
    assert record.variables == ("a",)
    with pytest.raises(RecordError, match="column 'notes', row 2: non-numeric value 'calm'"):
        load_records(
            DataConfig(source="records", records=RecordsConfig(files=(str(path),)), rate_hz=10.0)
        )


def test_no_time_needs_a_declared_rate(tmp_path):
    path = write_csv(tmp_path / "r.csv", "a,b\n1,2\n3,4\n")
    with pytest.raises(RecordError, match="no 'time' column and no data.records.sample_rate_hz"):
        read_record(path, RecordsConfig(files=("x",)))
    record = read_record(path, RecordsConfig(files=("x",), sample_rate_hz=2.0))
    assert record.rate_hz == 2.0


def test_unknown_variable_in_config(tmp_path):
    path = write_csv(tmp_path / "r.csv", GOOD)
    data = DataConfig(
        source="records",
        records=RecordsConfig(files=(str(path),)),
        rate_hz=10.0,
        targets=("a", "heave"),
    )
    with pytest.raises(RecordError, match="data.targets: unknown variable 'heave'"):
        load_records(data)


def test_never_up_samples(tmp_path):
    record = Record("slow", 1.0, ("a",), np.zeros((100, 1)))
    with pytest.raises(RecordError, match="slower than the model's rate 8.6 Hz.*set data.rate_hz"):
        resample(record, 8.6)


def test_parquet_round_trip(tmp_path):
    pytest.importorskip("pyarrow")
    frame = pd.DataFrame({"time": np.arange(50) / 5.0, "a": np.sin(np.arange(50.0))})
    frame.to_parquet(tmp_path / "r.parquet")
    record = read_record(tmp_path / "r.parquet", RecordsConfig(files=("x",)))
    assert record.rate_hz == pytest.approx(5.0)
    np.testing.assert_allclose(record.values[:, 0], frame["a"])


def test_resampler_is_causal():
    """An impulse at input sample 300 changes no output sample standing for an earlier time."""
    rate_in, rate_out = 129.2, 129.2 / 15
    base = np.zeros((1500, 1))
    kicked = base.copy()
    kicked[300] = 1.0
    out_base, _ = CausalResampler(rate_in, rate_out, 1).push(base)
    out_kick, _ = CausalResampler(rate_in, rate_out, 1).push(kicked)
    changed = np.flatnonzero(np.abs(out_kick - out_base)[:, 0] > 0)
    assert changed.size and changed[0] * 15 >= 300  # output k stands for input sample 15 k


def test_stream_and_replay_give_identical_outputs():
    rng = np.random.default_rng(1)
    values = rng.standard_normal((2000, 2)).cumsum(axis=0)
    whole, whole_times = CausalResampler(50.0, 8.6, 2).push(values)  # non-integer ratio
    stream = CausalResampler(50.0, 8.6, 2)
    pieces = [
        stream.push(values[i : i + n]) for i, n in zip(range(0, 2000, 7), [7] * 286, strict=True)
    ]
    np.testing.assert_allclose(np.concatenate([p[0] for p in pieces]), whole, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([p[1] for p in pieces]), whole_times, atol=1e-12)


@pytest.mark.parametrize("rate_in", [129.2, 50.0])
@pytest.mark.parametrize("frequency_hz", [0.05, 0.2, 0.5])
def test_resampled_sines_match_the_raw_sine_at_their_stamped_times(rate_in, frequency_hz):
    """The stamps are true times: the filter's delay is taken off, and the steps are even."""
    rate_out = 129.2 / 15
    t = 3.0 + np.arange(int(200 * rate_in)) / rate_in  # a stream that starts at 3 s
    raw = np.sin(2 * np.pi * frequency_hz * t)
    out, stamps = CausalResampler(rate_in, rate_out, 1).push(raw[:, None], t)
    settled = stamps > t[0] + 10  # past the start-up transient of a signal already moving
    error = out[settled, 0] - np.sin(2 * np.pi * frequency_hz * stamps[settled])
    assert np.max(np.abs(error)) < 0.02
    np.testing.assert_allclose(np.diff(stamps), 1 / rate_out, rtol=1e-9)


def test_a_non_integer_ratio_interpolates_and_waits_at_most_one_input_period():
    resampler = CausalResampler(50.0, 50.0 / 5.805, 1)
    ramp = np.arange(200.0)[:, None]  # a ramp is interpolated exactly, once filtered
    out, stamps = resampler.push(ramp)
    # each output needs the input sample after its instant, and no later one
    instants = np.arange(len(out)) * 5.805
    assert np.all(np.ceil(instants - 1e-9) <= 199) and np.ceil(instants[-1] + 5.805) > 199
    np.testing.assert_allclose(stamps + resampler.delay_s, instants / 50.0)


def test_resampler_removes_aliases_and_keeps_slow_signals():
    rate_in, rate_out = 100.0, 10.0
    t = np.arange(20000) / rate_in
    slow = np.sin(2 * np.pi * 0.2 * t)
    fast = np.sin(2 * np.pi * 9.0 * t)  # would alias to 1 Hz
    out, _ = CausalResampler(rate_in, rate_out, 2).push(np.column_stack([slow, fast]))
    assert len(out) == 2000
    assert np.std(out[200:, 1]) < 0.03  # 28 dB down at 9 Hz (the 4th order at 4 Hz)
    assert np.std(out[200:, 0]) == pytest.approx(np.std(slow), rel=0.02)


def test_hakusan_reads_with_its_config():
    if not HAKUSAN.is_file():
        pytest.skip(f"{HAKUSAN} is not there (the shared data folder beside the checkout)")
    record = read_record(
        HAKUSAN,
        RecordsConfig(
            files=(str(HAKUSAN),), time_column=None, sample_rate_hz=1.0, columns={"Rolling": "roll"}
        ),
    )
    assert record.values.shape == (1000, 4)
    assert record.variables == ("YawRate", "roll", "Pitching", "Rudder")
