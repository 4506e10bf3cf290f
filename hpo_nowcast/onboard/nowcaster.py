"""Real-time nowcasting from an exported model alone: push samples, get forecasts with a band.

>>> nowcaster = Nowcaster.load("gru.pt2", rate_hz=129.2)   # the stream's own rate
>>> for forecast in nowcaster.push(block, times):            # block: (n, inputs), physical
...     forecast.mean, forecast.lower, forecast.upper        # (30, targets), physical

Samples go through the same causal low-pass and down-sampling as the import path
(:class:`CausalResampler`), into a window of the encoder's length. Once it is full, each new
model-rate sample gives a forecast of every target for the decoder's steps: the mean of
``samples`` Monte Carlo dropout realizations and the band mean +- 2 sigma (sigma with the
model's calibration, where it has one), in physical units, with time stamps.

With a calibrated model whose targets are among its inputs, the band also adapts online
(:class:`~hpo_nowcast.evaluation.band.AdaptiveBand`): each new model-rate sample is the truth of
one step of each of the last forecasts, and their misses widen or narrow the band so that it
keeps holding 95 % of the truths when the sea differs from the validation data
(``adapt=False`` keeps the static band; ``band_factor`` is the factor now).

A NaN or infinite value or time stamp (a burst of them is one gap), or a time step that is not
the stream's (backwards, repeated, under 0.5 or over 1.5 sample periods at ``rate_hz``), is a
gap: it is reported (the ``gaps`` list and a warning), the window starts empty again, and no
forecast is made until it has filled with new samples. A forecast never reaches across a gap.
A missing sample is dropped; the sample after a bad step starts the new window. None of this
depends on how the stream is cut into blocks: blocks of one sample, or of many, give the same
gaps and the same forecasts as the whole stream in one block. A stream most of whose last
``RATE_STEPS`` steps say another rate than ``rate_hz`` is an error, not a gap: it was declared
at the wrong rate.

Forecast times are true times: the raw instants forecast, the anti-aliasing filter's delay
taken off (see :class:`Forecast`).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hpo_nowcast.data.resampling import CausalResampler
from hpo_nowcast.data.scaling import MinMaxScaler
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.evaluation.band import AdaptiveBand
from hpo_nowcast.onboard.formats import ExportedModel
from hpo_nowcast.onboard.health import MODEL, Health
from hpo_nowcast.onboard.runtime import load_model

_logger = logging.getLogger(__name__)
SHORT_STEP = 0.5  # a time step under half a sample period is a gap
LONG_STEP = 1.5  # and so is one over 1.5 sample periods
#: The rate check: when more than half of the stream's last RATE_STEPS time steps are under
#: 1 / RATE_FACTOR or over RATE_FACTOR sample periods (their median is off), the stream is not
#: at ``rate_hz``. A history, not one block, so that the verdict does not depend on the blocks.
RATE_STEPS = 32
RATE_FACTOR = 1.5


@dataclass(frozen=True)
class Forecast:
    """One nowcast of the raw signal at ``times_s``, issued at ``issued_s``.

    All times are true times in the stream's clock: ``time_s`` is the raw instant the
    window's latest model-rate sample represents. The anti-aliasing filter delays that sample
    (:attr:`CausalResampler.delay_s`), so ``time_s`` lies before ``issued_s``, the stamp of
    the latest raw sample received, and the effective horizon :attr:`horizon_s` is shorter
    than the decoder's steps by that delay.
    """

    time_s: float
    times_s: np.ndarray  # (T',)
    mean: np.ndarray  # (T', K) physical units
    std: np.ndarray  # (T', K), calibrated where the model has a calibration
    targets: tuple[str, ...]
    issued_s: float | None = None  # the latest raw sample's stamp when it was made
    # per target, the predictor that served it (onboard/health.py) and why ("" for the model)
    served_by: tuple[str, ...] = ()
    reasons: tuple[str, ...] = ()
    novelty: float = 0.0  # the window's novelty over its threshold (above 1: novel)
    floor: np.ndarray | None = None  # (K,) the targets' lower bounds (-inf: none), physical

    @property
    def horizon_s(self) -> float:
        """How far past the latest raw sample the last step reaches."""
        issued = self.time_s if self.issued_s is None else self.issued_s
        return float(self.times_s[-1] - issued)

    @property
    def lower(self) -> np.ndarray:
        """The band's lower edge, never below a target's lower bound."""
        lower = self.mean - 2 * self.std
        return lower if self.floor is None else np.maximum(lower, self.floor)

    @property
    def upper(self) -> np.ndarray:
        return self.mean + 2 * self.std


@dataclass(frozen=True)
class Gap:
    """Where a stream broke, and why.

    ``time_s`` is the stamp of the sample that broke it: the first of a burst of missing
    values, the one after a bad step; for a missing stamp, the last stamp before it (NaN when
    there was none).
    """

    time_s: float
    reason: str


class Nowcaster:
    """Streaming MC-dropout nowcasts from an exported model (any format of :mod:`export`)."""

    def __init__(
        self,
        model: ExportedModel,
        rate_hz: float | None = None,
        samples: int | None = None,
        seed: int = 0,
        adapt: bool = True,
        checks: bool = True,
        online: bool = True,
        deterministic_mean: bool = False,
    ) -> None:
        meta = model.metadata
        data = meta["data"]
        self.model = model
        self.inputs: tuple[str, ...] = tuple(data["inputs"])
        self.targets: tuple[str, ...] = tuple(data["targets"])
        self.model_rate_hz = float(data["rate_hz"])
        self.rate_hz = float(rate_hz or self.model_rate_hz)
        self.encoder_steps = int(data["encoder_steps"])
        self.decoder_steps = int(data["decoder_steps"])
        scaler = MinMaxScaler.from_dict(data["scaler"])
        self._inputs_scaler = scaler.subset(self.inputs)
        self._targets_scaler = scaler.subset(self.targets)
        self._half_range = (self._targets_scaler.maximum - self._targets_scaler.minimum) / 2
        bounds = data.get("lower_bounds", {})  # data.lower_bounds: mean, samples and band
        self.floor = (
            np.array([bounds.get(t, -np.inf) for t in self.targets], dtype=float)
            if bounds
            else None
        )
        calibration = meta.get("calibration")
        self.calibrated = calibration is not None
        self._std_factor = (
            np.sqrt(np.array(calibration["variance_scale"])) if calibration else np.ones(1)
        )
        gain = float(calibration.get("adaptive_gain", 0.0)) if calibration else 0.0
        verifiable = set(self.targets) <= set(self.inputs)  # truths arrive with the inputs
        self._adaptive = (
            AdaptiveBand(len(self.targets), gain) if adapt and gain > 0 and verifiable else None
        )
        self._truth_columns = [self.inputs.index(t) for t in self.targets] if verifiable else []
        self.verifies = verifiable
        self._inside = np.zeros(len(self.targets))  # verified truths inside their band
        self._verified = 0  # truths verified per target
        mc = meta["mc_dropout"]
        self.samples = int(samples or mc["samples"])
        if self.samples < 2:
            raise NowcastError("samples: at least 2 Monte Carlo realizations")
        self._keep = 1.0 - float(mc["dropout"])
        self._rng = np.random.default_rng(seed)
        # the mean: of the realizations, or the deterministic forecast (one more realization
        # with masks of ones), which is what ``score`` compares with the offline model
        self.deterministic_mean = deterministic_mean
        safety = meta.get("safety")
        self.health: Health | None = None
        if checks and safety is not None:
            self.health = Health(
                safety,
                self.inputs,
                self.targets,
                self.encoder_steps,
                self.decoder_steps,
                self.model_rate_hz,
                online=online,
            )
        self.gaps: list[Gap] = []
        self._clock: float | None = None  # the last finite stamp pushed
        self._last_time: float | None = None  # the last kept sample's stamp; None after a drop
        self._dropping = False  # within a burst of missing samples, already reported
        self._steps: deque[float] = deque()  # the last RATE_STEPS time steps, for the rate
        self._off_rate = {-1: 0, 0: 0, 1: 0}  # how many of them are short, fine, long
        # One resampler for the whole stream; rebuilt after a gap.
        CausalResampler(self.rate_hz, self.model_rate_hz, len(self.inputs))  # checks the rate
        self._reset(None)

    @classmethod
    def load(
        cls,
        path: str | Path,
        rate_hz: float | None = None,
        samples: int | None = None,
        seed: int = 0,
        threads: int | None = None,
        adapt: bool = True,
        checks: bool = True,
        online: bool = True,
        deterministic_mean: bool = False,
    ) -> Nowcaster:
        """A nowcaster for the model file at ``path`` and a stream at ``rate_hz``."""
        model = load_model(path, threads)
        return cls(model, rate_hz, samples, seed, adapt, checks, online, deterministic_mean)

    def _reset(self, time_s: float | None) -> None:
        self._resampler = CausalResampler(self.rate_hz, self.model_rate_hz, len(self.inputs))
        self._window: deque[np.ndarray] = deque(maxlen=self.encoder_steps)
        self._segment_start = time_s  # time of the segment's first input sample
        self._segment_count = 0  # input samples in this segment
        self._emitted = 0  # model-rate samples of this segment
        # forecasts of this segment still within their horizon, newest last: (mean, std)
        self._pending: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.decoder_steps)
        if self.health is not None:  # set before the first reset
            self.health.reset_stream()

    def push(self, values: np.ndarray, times_s: np.ndarray | None = None) -> list[Forecast]:
        """Feed samples ``(n, inputs)`` in physical units (columns in ``self.inputs`` order)
        at ``rate_hz``; returns the forecasts they complete. ``times_s``: their time stamps
        (default: continuing from the last sample at the stream's rate)."""
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = values[None]
        if values.ndim != 2 or values.shape[1] != len(self.inputs):
            raise NowcastError(
                f"push: expected samples of {len(self.inputs)} inputs ({', '.join(self.inputs)}), "
                f"got an array of shape {values.shape}"
            )
        if times_s is None:
            start = 0.0 if self._clock is None else self._clock + 1 / self.rate_hz
            times_s = start + np.arange(len(values)) / self.rate_hz
        times_s = np.asarray(times_s, dtype=float)
        if times_s.shape != (len(values),):
            raise NowcastError(f"push: {len(values)} samples but {times_s.size} time stamps")
        forecasts: list[Forecast] = []
        start = 0  # the first sample not yet fed
        for i in range(len(values)):
            gap, kept = self._check(values[i], float(times_s[i]))
            if gap is None and kept:
                continue
            forecasts += self._feed(values[start:i], times_s[start:i])
            start = i if kept else i + 1
            if gap is not None:
                self.gaps.append(gap)
                _logger.warning(
                    "stream gap at %.3f s: %s; the window starts again", gap.time_s, gap.reason
                )
                self._reset(None)
        forecasts += self._feed(values[start:], times_s[start:])
        return forecasts

    def _check(self, row: np.ndarray, time_s: float) -> tuple[Gap | None, bool]:
        """The gap this sample opens, if any, and whether it is kept.

        A missing value or stamp is dropped, and only the first of a burst is a gap (the
        window is already empty for the rest); a sample after a bad step is kept and starts
        the new window."""
        if not np.isfinite(time_s):
            before = np.nan if self._clock is None else self._clock
            return self._drop(Gap(before, f"time stamp {time_s}"))
        if self._clock is not None:
            self._check_rate(time_s - self._clock)
        self._clock = time_s
        bad = [v for v, x in zip(self.inputs, row, strict=True) if not np.isfinite(x)]
        if bad:
            return self._drop(Gap(time_s, f"no finite value of {', '.join(bad)}"))
        last, self._last_time, self._dropping = self._last_time, time_s, False
        reason = None if last is None else self._bad_step(time_s - last, last)
        return (None if reason is None else Gap(time_s, reason)), True

    def _drop(self, gap: Gap) -> tuple[Gap | None, bool]:
        """A missing sample: the gap it opens, unless its burst has one already."""
        first = not self._dropping
        self._dropping, self._last_time = True, None
        return (gap if first else None), False

    def _bad_step(self, step: float, last: float) -> str | None:
        """What is wrong with a time step from the stamp ``last``, if anything."""
        period = 1 / self.rate_hz
        if SHORT_STEP * period <= step <= LONG_STEP * period:
            return None
        if step < 0:
            what = "backwards"
        elif step == 0:
            what = "a repeated stamp"
        elif step < SHORT_STEP * period:
            what = f"under {SHORT_STEP:g} of a period"
        else:
            what = f"over {LONG_STEP:g} periods"
        return f"time steps {step:+.3f} s after {last:.3f} s (expected {period:.3f} s): {what}"

    def _check_rate(self, step: float) -> None:
        """Most of the stream's last steps are not its rate's: it was declared wrong."""
        self._steps.append(step)
        self._off_rate[self._rate_side(step)] += 1
        if len(self._steps) > RATE_STEPS:
            self._off_rate[self._rate_side(self._steps.popleft())] -= 1
        if max(self._off_rate[-1], self._off_rate[1]) <= RATE_STEPS // 2:
            return
        typical = float(np.median(self._steps))
        measured = f"{1 / typical:.4g} Hz" if typical > 0 else "no rate"
        raise NowcastError(
            f"push: the time stamps step {typical:.4g} s ({measured}), but the stream was "
            f"declared at {self.rate_hz:.4g} Hz: pass its real rate as rate_hz"
        )

    def _rate_side(self, step: float) -> int:
        """-1 for a step too short for the stream's rate, 1 too long, 0 for one that fits."""
        period = 1 / self.rate_hz
        return -1 if step < period / RATE_FACTOR else 1 if step > RATE_FACTOR * period else 0

    def _feed(self, values: np.ndarray, times_s: np.ndarray) -> list[Forecast]:
        if len(values) == 0:
            return []
        if self._segment_start is None:
            self._segment_start = float(times_s[0])
        first = self._segment_count
        self._segment_count += len(values)
        resampled, true_times = self._resampler.push(values, times_s)
        forecasts = []
        for row, time_s in zip(resampled, true_times, strict=True):
            # the input sample that completed this model-rate sample: the stream's "now"
            issued = self._resampler.completed_by(self._emitted) - first
            self._emitted += 1
            self._verify(row)
            if self.health is not None and self.verifies:
                self.health.verify(self._targets_scaler.transform(row[self._truth_columns]))
            self._window.append(self._inputs_scaler.transform(row))
            if len(self._window) == self.encoder_steps:
                forecast = self.forecast(float(time_s), float(times_s[issued]))
                if self.verifies:
                    self._pending.append((forecast.mean, forecast.std))
                forecasts.append(forecast)
        return forecasts

    def _verify(self, row: np.ndarray) -> None:
        """The new sample is step k of the forecast made k samples ago: score the band."""
        if not self._pending:
            return
        truth = row[self._truth_columns]
        outside = np.stack(
            [
                np.abs(truth - mean[age]) > 2 * std[age]
                for age, (mean, std) in enumerate(reversed(self._pending))
            ]
        )
        self._inside += (~outside).sum(axis=0)
        self._verified += len(outside)
        if self._adaptive is not None:
            self._adaptive.update(outside)

    @property
    def coverage(self) -> np.ndarray:
        """Share of the truths verified so far that fell inside their band, per target
        (NaN before any; the stream must carry the targets as inputs)."""
        if not self._verified:
            return np.full(len(self.targets), np.nan)
        return self._inside / self._verified

    @property
    def band_factor(self) -> np.ndarray:
        """The adaptive band's factor on sigma per target now (ones when it does not adapt)."""
        return np.ones(len(self.targets)) if self._adaptive is None else self._adaptive.factor

    @property
    def adaptive(self) -> bool:
        return self._adaptive is not None

    @property
    def delay_s(self) -> float:
        """How far the window's samples lag the raw stream: the anti-aliasing filter's delay."""
        return self._resampler.delay_s

    @property
    def ready(self) -> bool:
        """Whether the window is full (the next model-rate sample gives a forecast)."""
        return len(self._window) == self.encoder_steps

    def forecast(self, time_s: float = 0.0, issued_s: float | None = None) -> Forecast:
        """The forecast from the current window (full): mean and calibrated std per step.

        ``time_s``: the true time of the window's latest sample; ``issued_s``: the stamp of
        the latest raw sample (see :class:`Forecast`)."""
        if not self.ready:
            raise NowcastError(
                f"the window holds {len(self._window)} of {self.encoder_steps} samples"
            )
        window = np.stack(self._window)
        x = window[None].astype(np.float32)
        masks = {
            name: (self._rng.random((self.samples, size)) < self._keep).astype(np.float32)
            / np.float32(self._keep)
            for name, size in self.model.mask_sizes.items()
        }
        draws = self.model.run(x, masks)  # (S, T', K) scaled
        if self.deterministic_mean:  # a realization of its own with every unit kept (the
            # safety's still gate centres realizations run together on their mean)
            kept = {n: np.ones((1, m.shape[1]), np.float32) for n, m in masks.items()}
            centre = self.model.run(x, kept)[0]
        else:
            centre = draws.mean(axis=0)
        spread = draws.std(axis=0) * self._std_factor * self.band_factor
        count = len(self.targets)
        served_by, reasons, novelty = (MODEL,) * count, ("",) * count, 0.0
        if self.health is not None:
            centre, spread, verdict = self.health.serve(window, centre, spread)
            served_by, reasons, novelty = verdict.served_by, verdict.reasons, verdict.novelty
        mean = self._targets_scaler.inverse(centre)
        if self.floor is not None:  # a fallback's forecast is held to the bounds too
            mean = np.maximum(mean, self.floor)
        std = spread * self._half_range
        times = time_s + (np.arange(self.decoder_steps) + 1) / self.model_rate_hz
        return Forecast(
            time_s,
            times,
            mean,
            std,
            self.targets,
            issued_s,
            served_by,
            reasons,
            novelty,
            self.floor,
        )
