"""The streaming nowcaster under bad streams: each fault one reported gap, and the same
forecasts whatever the blocks the stream comes in.

A stub model stands in for an exported one: its realizations are a fixed function of the
window, so equal windows give equal forecasts bit for bit, and "the same forecasts" is a
strict check. The reference for a faulty stream is a fresh nowcaster per clean stretch of it:
a forecast that reached across a gap would differ from it.
"""

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.onboard.formats import ExportedModel
from hpo_nowcast.onboard.nowcaster import Forecast, Gap, Nowcaster

INPUTS = ["a", "b", "c"]
ENCODER_STEPS, DECODER_STEPS, REALIZATIONS = 8, 5, 4
MODEL_RATE_HZ = 10.0
RATE_HZ = 25.0  # 2.5 stream samples per model sample: filtered and interpolated
PERIOD = 1 / RATE_HZ
# The fuzz: each example pushes its stream three times (whole, in random blocks, per clean
# stretch), within the 200,000 samples in all.
FUZZ_EXAMPLES, FUZZ_LENGTH = 8, 3000
assert FUZZ_EXAMPLES * 3 * FUZZ_LENGTH <= 200_000


def stub_model() -> ExportedModel:
    """An exported model of 3 inputs and 2 targets whose realizations depend on the window
    alone (not on the dropout masks): a fixed map, spread over the realizations."""
    weights = np.random.default_rng(0).standard_normal((ENCODER_STEPS * 3, DECODER_STEPS * 2))
    spread = 1 + 0.1 * np.arange(REALIZATIONS)[:, None, None]

    def run(x: np.ndarray, masks: dict[str, np.ndarray]) -> np.ndarray:
        base = np.tanh(x.reshape(1, -1) @ weights / 5).reshape(DECODER_STEPS, 2)
        return spread * base  # (S, T', K)

    data = {
        "inputs": INPUTS,
        "targets": ["a", "b"],
        "rate_hz": MODEL_RATE_HZ,
        "encoder_steps": ENCODER_STEPS,
        "decoder_steps": DECODER_STEPS,
        "scaler": {"variables": INPUTS, "minimum": [-1.0, -2.0, 0.0], "maximum": [1.0, 2.0, 3.0]},
    }
    mc = {"samples": REALIZATIONS, "dropout": 0.2, "masks": {"hidden": 4}}
    return ExportedModel(Path("stub"), "stub", {"data": data, "mc_dropout": mc}, run)


MODEL = stub_model()


def push_blocks(
    nowcaster: Nowcaster, values: np.ndarray, times: np.ndarray, sizes: list[int]
) -> list[Forecast]:
    """The forecasts from pushing the stream in blocks of ``sizes``, the rest in one block."""
    forecasts, start = [], 0
    for size in sizes:
        forecasts += nowcaster.push(values[start : start + size], times[start : start + size])
        start += size
    return forecasts + nowcaster.push(values[start:], times[start:])


def per_stretch(
    values: np.ndarray,
    times: np.ndarray,
    stretches: list[tuple[int, int]],
    rate_hz: float = RATE_HZ,
) -> list[Forecast]:
    """The forecasts of a fresh nowcaster for each clean stretch [start, stop) of the stream."""
    forecasts = []
    for start, stop in stretches:
        nowcaster = Nowcaster(MODEL, rate_hz=rate_hz)
        forecasts += nowcaster.push(values[start:stop], times[start:stop])
        assert nowcaster.gaps == []
    return forecasts


def assert_same(forecasts: list[Forecast], expected: list[Forecast]) -> None:
    """Equal forecasts, bit for bit: times, means and bands."""
    assert len(forecasts) == len(expected)
    for got, want in zip(forecasts, expected, strict=True):
        assert (got.time_s, got.issued_s) == (want.time_s, want.issued_s)
        for field in ("times_s", "mean", "std"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field))


def stream(steps: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Values (len(steps), 3) of a smooth sea, stamped by the running sum of ``steps``."""
    times = np.cumsum(steps)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    clean = np.arange(len(steps)) * PERIOD
    values = np.sin(0.9 * clean[:, None] + phase) + 0.05 * rng.standard_normal((len(steps), 3))
    return values, times


BLOCKINGS = {"whole": [], "ones": [1] * 100, "threes": [3] * 34, "ragged": [7, 1, 0, 40, 2]}


@pytest.mark.parametrize("blocks", BLOCKINGS)
@pytest.mark.parametrize(
    "step, what",
    [
        (-3 * PERIOD, "backwards"),
        (0.0, "a repeated stamp"),
        (0.3 * PERIOD, "under 0.5 of a period"),
        (4 * PERIOD, "over 1.5 periods"),
    ],
    ids=["backwards", "repeated", "short", "long"],
)
def test_each_bad_time_step_is_one_gap_and_the_window_restarts(step, what, blocks, caplog):
    steps = np.full(100, PERIOD)
    steps[60] = step
    values, times = stream(steps)
    nowcaster = Nowcaster(MODEL, rate_hz=RATE_HZ)
    with caplog.at_level(logging.WARNING):
        forecasts = push_blocks(nowcaster, values, times, sizes=BLOCKINGS[blocks])
    reason = f"time steps {step:+.3f} s after {times[59]:.3f} s (expected 0.040 s): {what}"
    assert nowcaster.gaps == [Gap(times[60], reason)]
    assert f"stream gap at {times[60]:.3f} s" in caplog.text
    # The sample after the bad step starts the new window: no forecast reaches across.
    assert_same(forecasts, per_stretch(values, times, [(0, 60), (60, 100)]))


def test_steps_within_half_a_period_of_the_rate_are_not_gaps():
    steps = np.full(100, PERIOD)
    steps[30], steps[60] = 0.55 * PERIOD, 1.45 * PERIOD  # jitter, not a break
    values, times = stream(steps)
    nowcaster = Nowcaster(MODEL, rate_hz=RATE_HZ)
    forecasts = nowcaster.push(values, times)
    assert nowcaster.gaps == []
    assert_same(forecasts, per_stretch(values, times, [(0, 100)]))


@pytest.mark.parametrize("blocks", BLOCKINGS)
@pytest.mark.parametrize("burst", ["nan values", "inf values", "nan stamps", "mixed"])
def test_a_burst_of_missing_samples_is_one_gap(burst, blocks):
    values, times = stream(np.full(100, PERIOD))
    if burst == "nan values":
        values[40:50, 1] = np.nan
    elif burst == "inf values":
        values[40:50, 0], values[45:50, 2] = np.inf, -np.inf
    elif burst == "nan stamps":
        times[40:50] = np.nan
    else:  # values first, then stamps, then both
        values[40:44, 2], times[44:47], values[47:50], times[49] = np.nan, np.nan, np.nan, np.inf
    nowcaster = Nowcaster(MODEL, rate_hz=RATE_HZ)
    forecasts = push_blocks(nowcaster, values, times, sizes=BLOCKINGS[blocks])
    expected = {
        "nan values": Gap(times[40], "no finite value of b"),
        "inf values": Gap(times[40], "no finite value of a"),
        "nan stamps": Gap(times[39], "time stamp nan"),  # the last stamp before it
        "mixed": Gap(times[40], "no finite value of c"),
    }
    assert nowcaster.gaps == [expected[burst]]
    assert_same(forecasts, per_stretch(values, times, [(0, 40), (50, 100)]))


def test_a_missing_first_stamp_is_a_gap_with_no_time():
    values, times = stream(np.full(30, PERIOD))
    times[0] = np.nan
    nowcaster = Nowcaster(MODEL, rate_hz=RATE_HZ)
    nowcaster.push(values, times)
    assert [gap.reason for gap in nowcaster.gaps] == ["time stamp nan"]
    assert np.isnan(nowcaster.gaps[0].time_s)


@pytest.mark.parametrize("blocks", BLOCKINGS)
def test_a_stream_at_another_rate_is_an_error_whatever_the_blocks(blocks):
    # 40 Hz stamps declared at 25 Hz: every step short, and most of the last 32 steps say so.
    values, times = stream(np.full(100, 0.025))
    with pytest.raises(NowcastError, match=r"step 0\.025 s \(40 Hz\).*declared at 25 Hz"):
        push_blocks(Nowcaster(MODEL, rate_hz=RATE_HZ), values, times, sizes=BLOCKINGS[blocks])


STEP_FAULTS = {  # a stamp fault: the time step into the sample, in periods
    "backwards": lambda rng: -rng.uniform(0.01, 5),
    "repeated": lambda rng: 0.0,
    "short": lambda rng: rng.uniform(0.02, 0.48),
    "long": lambda rng: rng.uniform(1.52, 50),
}
STEP_REASONS = {
    "backwards": "backwards",
    "repeated": "a repeated stamp",
    "short": "under 0.5 of a period",
    "long": "over 1.5 periods",
}
FAULTS = (*STEP_FAULTS, "missing values", "missing stamps")


def faulty_stream(
    seed: int, length: int, rate_hz: float, spacing: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[float, str]], list[tuple[int, int]]]:
    """A stream with faults at random, at least 8 clean samples apart (so each is one gap and
    they stay a minority of any 32 steps); returns its values, stamps, the gaps expected
    (time, what the reason says) and the clean stretches [start, stop)."""
    rng = np.random.default_rng(seed)
    steps = np.full(length, 1 / rate_hz)
    faults, start = [], int(rng.integers(8, spacing + 9))
    while start < length:
        kind = FAULTS[rng.integers(len(FAULTS))]
        stop = start + 1 if kind in STEP_FAULTS else min(start + int(rng.integers(1, 30)), length)
        if kind in STEP_FAULTS:
            steps[start] = STEP_FAULTS[kind](rng) / rate_hz
        faults.append((kind, start, stop))
        start = stop + int(rng.integers(8, spacing + 9))
    values, times = stream(steps, seed)
    gaps, stretches, clean = [], [], 0
    for kind, start, stop in faults:
        if kind == "missing values":
            columns = rng.random((stop - start, 3)) < 0.5
            columns[np.arange(stop - start), rng.integers(3, size=stop - start)] = True
            values[start:stop][columns] = rng.choice([np.nan, np.inf, -np.inf])
            times[start + 1 : stop][rng.random(stop - start - 1) < 0.2] = np.nan
            gaps.append((times[start], "no finite value of"))
        elif kind == "missing stamps":
            times[start:stop] = rng.choice([np.nan, np.inf])
            gaps.append((times[start - 1], "time stamp"))
        else:
            gaps.append((times[start], STEP_REASONS[kind]))
        stretches.append((clean, start))
        clean = start if kind in STEP_FAULTS else stop
    return values, times, gaps, [*stretches, (clean, length)]


@contextmanager
def quiet_gaps() -> Iterator[None]:
    """No gap warnings for a while: a fuzzed stream has hundreds."""
    logger = logging.getLogger("hpo_nowcast.onboard.nowcaster")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def random_blocks(rng: np.random.Generator, length: int) -> list[int]:
    """Block sizes of 0 to a few thousand samples, many of them tiny, covering ``length``."""
    sizes = []
    while sum(sizes) < length:
        tiny = rng.random() < 0.4
        sizes.append(int(rng.integers(0, 5) if tiny else np.exp(rng.uniform(0, np.log(3000)))))
    return sizes


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    length=st.integers(0, 100) | st.integers(500, FUZZ_LENGTH),
    rate_hz=st.sampled_from([MODEL_RATE_HZ, RATE_HZ, 30.0]),  # as the model's, 2.5 and 3 times
    spacing=st.integers(0, 400),
)
def test_fuzz_random_blocks_and_faults(seed, length, rate_hz, spacing):
    values, times, gaps, stretches = faulty_stream(seed, length, rate_hz=rate_hz, spacing=spacing)
    whole = Nowcaster(MODEL, rate_hz=rate_hz)
    with quiet_gaps():
        forecasts = whole.push(values, times)
    assert [gap.time_s for gap in whole.gaps] == [time for time, _ in gaps]
    for gap, (_, what) in zip(whole.gaps, gaps, strict=True):
        assert what in gap.reason
    assert_same(forecasts, per_stretch(values, times, stretches, rate_hz=rate_hz))
    blocks = Nowcaster(MODEL, rate_hz=rate_hz)
    sizes = random_blocks(np.random.default_rng(seed), length)
    with quiet_gaps():
        assert_same(push_blocks(blocks, values, times, sizes=sizes), forecasts)
    assert blocks.gaps == whole.gaps
