"""Causal down-sampling to the model's rate, with true time stamps (numpy and scipy only).

The import path (:func:`hpo_nowcast.data.records.resample`) and the live nowcaster share this one
resampler, so a replayed record and a live stream give identical inputs.
"""

from __future__ import annotations

import numpy as np

from hpo_nowcast.errors import RecordError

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
        self._sos = anti_aliasing_filter(input_rate_hz, output_rate_hz, order, cutoff=cutoff)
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
        signal = _signal()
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
    return _signal().butter(order, cutoff * output_rate_hz / input_rate_hz, output="sos")


def filter_delay_s(sos: np.ndarray, input_rate_hz: float) -> float:
    """The filter's group delay averaged over the motion band, in seconds."""
    signal = _signal()
    b, a = signal.sos2tf(sos)
    band = np.linspace(*MOTION_BAND_HZ, 50)
    _, delay = signal.group_delay((b, a), w=band, fs=input_rate_hz)  # in input samples
    return float(np.mean(delay)) / input_rate_hz


def _signal():
    """``scipy.signal``, imported when a stream is first resampled: it takes seconds to import,
    and most processes that import this package (a study's workers, say) never resample."""
    from scipy import signal

    return signal
