"""Health on board: is the window like training, is the forecast still as good as on
validation, and what serves each variable when it is not (numpy only).

Per forecast, :class:`Health` takes the model's forecast and the fallbacks' (persistence, the
robust map, the on-line map), and says per target which one is served and why:

- **novelty**: the window's squared Mahalanobis distance to the training windows (the
  model's own switch, :mod:`hpo_nowcast.models.safety`) above the threshold fitted on
  validation windows for :data:`CONFIRM_S` seconds of forecasts in a row trips every target;
- **realized error**: each forecast's truth is complete ``T'`` steps after it was made. Per
  target and per candidate, a running NRMSE is kept over the last :data:`RUNNING_S` seconds
  of forecasts (fast) and over the last :data:`RIVAL_S` (slow; it starts from the validation
  NRMSE as from :data:`RIVAL_PRIOR_S` seconds of them). Both are normalised, as the NRMSE is,
  by the spread of the sea the ship is in: each target's running standard deviation over the
  last :data:`SCALE_S` seconds (until then, over every truth so far; a target whose spread is
  still under :data:`SCALE_FLOOR` of the training part's, a probe dry so far, is not judged),
  so that a calmer sea,
  where the model's errors are small in metres but large against the signal, shows as the
  NRMSE would score it. A target trips when the model's fast NRMSE is over
  :data:`ERROR_FACTOR` times its validation NRMSE and over a fallback's (the model has gone
  wrong), or its slow NRMSE over :data:`RIVAL_FACTOR` times a fallback's (a sea where
  persistence is plainly better, whatever validation said: the slow average keeps the quiet
  stretches of an intermittent signal, a dry probe that persistence gets exactly, from
  tripping it). The check waits for :data:`WARM_UP_S` seconds of scored forecasts. The
  model's errors count only on windows the novelty check passed (on the others the model
  switches to its robust map, and novelty has tripped anyway), so a stretch of novel windows
  does not hold the fallback after it has passed. The factors were chosen on fresh seas of the
  paper's condition (seeds 2 and 3: no more than 1 % of forecasts on a fallback) and of sea
  state 5 (seed 2: the model several times worse than persistence on the immersion probes);
- a tripped target is served by the fallback whose running NRMSE is lowest (a serving one
  gives way only to one under :data:`CHOICE_MARGIN` times its own), until both checks have
  been clear for :data:`HOLD_S` seconds;
- a target that has not moved since the stream began (its spread under the floor: a probe dry
  so far) for longer than its longest still stretch in training (the safety's ``still_s``: a
  probe dry for a while, as in training, stays the model's) is served by persistence, exact
  so far, with the reason ``still``; not a target of the model's still gate, which the model
  itself holds at its last value while it keeps still (models/safety.py);
- every change of what serves a target is blended linearly over :data:`BLEND_STEPS` forecasts,
  so the served stream has no jump a controller would act on;
- the band of a fallback is its own: persistence's and the robust map's error quantiles per
  lead step from validation, the on-line map's running RMS error per lead step.

A target that the model hands to persistence for good (the guard's hand-off, fitted on
validation) is served by persistence with the reason ``hand-off``: not an alarm.

Stream gaps carry the health state (running errors, alarms, hold times, the on-line map: the
sea does not change in a gap) and drop the forecasts that wait for their truth.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hpo_nowcast.onboard.online_map import OnlineLinearMap

#: The realized-error check trips at this many times the model's validation NRMSE (where a
#: fallback does better), or where the model's slow running NRMSE is RIVAL_FACTOR times a
#: fallback's.
ERROR_FACTOR = 10.0
RIVAL_FACTOR = 6.0
#: The running errors' time constants, in seconds of forecasts: the fast one for the level
#: check and for choosing a fallback, the slow one to compare the model with its fallbacks
#: over the quiet stretches of an intermittent signal (a dry probe, exact for persistence).
RUNNING_S = 30.0
RIVAL_S = 300.0
RIVAL_PRIOR_S = 60.0  # the slow average starts from validation, as from this much of it
#: The time constant of each target's running spread, which normalises the running errors,
#: and its floor (a share of the training spread) for a target that barely moves.
SCALE_S = 300.0
SCALE_FLOOR = 0.01
#: Seconds of scored forecasts before the realized-error check judges (the spread of a new
#: stream is not known before).
WARM_UP_S = 10.0
#: How long both checks must be clear before the model serves again.
HOLD_S = 10.0
#: How long windows must stay novel before novelty trips: a single novel window (a wave
#: higher than any in training) is the model's own switch's to handle, a new sea is not.
CONFIRM_S = 1.0
#: Forecasts over which a change of predictor is blended.
BLEND_STEPS = 9
#: A serving fallback gives way to another only where that one's running NRMSE is under this
#: share of its own (no flicker between fallbacks that score alike: chosen on the fresh seas
#: of seed 2, where it took the short-crested sea's IP5 from 1.07 to 1.03 times persistence).
CHOICE_MARGIN = 0.8

MODEL, PERSISTENCE, ROBUST, ONLINE = "model", "persistence", "robust map", "on-line map"


@dataclass(frozen=True)
class Verdict:
    """What serves each target of one forecast, and why (empty: nothing tripped)."""

    served_by: tuple[str, ...]
    reasons: tuple[str, ...]
    novelty: float  # the window's novelty over its threshold (1: at the threshold)


class Health:
    """The on-board checks and fallbacks of one stream (see the module's doc).

    Arguments are the model's safety spec (decoded), its targets, and the stream's shape.
    """

    def __init__(
        self,
        safety: dict,
        inputs: tuple[str, ...],
        targets: tuple[str, ...],
        encoder_steps: int,
        decoder_steps: int,
        rate_hz: float,
        online: bool = True,
        online_forgetting: float = 0.998,
        online_floor: float = 1e-2,
    ) -> None:
        from hpo_nowcast.models.files import decode_array

        self.targets, self.decoder_steps = targets, decoder_steps
        novelty = safety["novelty"]
        self._mean = decode_array(novelty["mean"])
        self._whitening = decode_array(novelty["whitening"])
        self._threshold = float(novelty["threshold"])
        # the sea the ship is in: each target's running mean and variance (scaled), which
        # normalise the running errors as the NRMSE normalises by the scored set's sigma
        scale = np.asarray(safety["target_scale"])  # 2 sigma per target on training, scaled
        self._floor = (SCALE_FLOOR * scale / 2) ** 2
        # over every truth so far until SCALE_S, then exponentially
        self._truth_mean = np.zeros(len(targets))
        self._truth_var = np.zeros(len(targets))
        self._truths_seen = 0
        self._still_after = _still_after(safety, len(targets), rate_hz)
        count = len(targets)
        handed = {k for k, _ in safety["persistence"]}
        self._handed = np.array([k in handed for k in range(count)])
        verifiable = set(targets) <= set(inputs)
        self._columns = [inputs.index(t) for t in targets] if verifiable else None
        robust = safety.get("robust_map")
        self._robust = None if robust is None else decode_array(robust["weights"])
        reference = safety["validation_nrmse"]
        self._reference = np.asarray(reference["model"])
        # the candidates that can serve a tripped target, with their bands (scaled std)
        bands = safety["bands"]
        self.fallbacks: list[str] = []
        self._band: dict[str, np.ndarray] = {}
        self._running: dict[str, np.ndarray] = {MODEL: self._reference.copy()}
        if self._columns is not None:
            self.fallbacks.append(PERSISTENCE)
            self._band[PERSISTENCE] = decode_array(bands["persistence"])
            self._running[PERSISTENCE] = np.asarray(reference["persistence"], dtype=float)
        if self._robust is not None:
            self.fallbacks.append(ROBUST)
            self._band[ROBUST] = decode_array(bands["robust_map"])
            self._running[ROBUST] = np.asarray(reference["robust_map"], dtype=float)
        self.online: OnlineLinearMap | None = None
        if online and self._robust is not None and self._columns is not None:
            self.online = OnlineLinearMap(self._robust, online_forgetting, online_floor)
            self.fallbacks.append(ONLINE)
            self._running[ONLINE] = self._running[ROBUST].copy()
            self._online_square = self._band[ROBUST] ** 2  # running MSE per lead step
            self._band[ONLINE] = self._band[ROBUST].copy()
        self._decay = 1 / max(1.0, RUNNING_S * rate_hz)
        self._scale_decay = 1 / max(1.0, SCALE_S * rate_hz)
        self._slow_decay = 1 / max(1.0, RIVAL_S * rate_hz)
        self._rival_prior = RIVAL_PRIOR_S * rate_hz
        self._slow = {name: errors.copy() for name, errors in self._running.items()}
        self._warm_up = int(round(WARM_UP_S * rate_hz))  # forecasts scored before it judges
        self._scored = 0

        self._hold = int(round(HOLD_S * rate_hz))
        self._confirm = max(1, int(round(CONFIRM_S * rate_hz)))
        self._novel_for = 0  # forecasts in a row whose window was novel
        self._clear_for = np.full(count, self._hold)  # forecasts since a target last tripped

        self._serving = [MODEL] * count
        self._previous = [MODEL] * count
        self._ramp = np.full(count, BLEND_STEPS)  # forecasts into the current blend
        # forecasts waiting for their truths: (window, every candidate's forecast, truths)
        self._pending: deque[tuple[np.ndarray, dict[str, np.ndarray], list]] = deque(
            maxlen=decoder_steps
        )
        self.alarms = 0  # forecasts with a fallback on any target

    def novelty(self, window: np.ndarray) -> float:
        """The window's (T, D scaled) novelty over the threshold, from the float32 window the
        model reads (the threshold was fitted on float32 windows, as the model's switch)."""
        centred = window.reshape(-1).astype(np.float32).astype(np.float64) - self._mean
        return float(np.mean((self._whitening @ centred) ** 2)) / self._threshold

    def candidates(self, window: np.ndarray, model: np.ndarray) -> dict[str, np.ndarray]:
        """Every predictor's forecast (T', K scaled) of one window, the model's given."""
        out = {MODEL: model}
        flat = window.reshape(-1)
        if self._columns is not None:
            out[PERSISTENCE] = np.repeat(window[-1, self._columns][None], self.decoder_steps, 0)
        if self._robust is not None:
            out[ROBUST] = (flat @ self._robust[:-1] + self._robust[-1]).reshape(model.shape)
        if self.online is not None:
            out[ONLINE] = self.online.predict(flat).reshape(model.shape)
        return out

    def serve(
        self, window: np.ndarray, model_mean: np.ndarray, model_std: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, Verdict]:
        """The served mean and std (T', K scaled) for one window, and the verdict."""
        forecasts = self.candidates(window, model_mean)
        novelty = self.novelty(window) if self.fallbacks else 0.0
        if self._columns is not None:
            scored = (
                forecasts if novelty <= 1 else {n: f for n, f in forecasts.items() if n != MODEL}
            )
            self._pending.append((window, scored, []))
        count = len(self.targets)
        reasons = [""] * count
        self._novel_for = self._novel_for + 1 if novelty > 1 else 0
        novel = self._novel_for >= self._confirm

        for k in range(count):
            if self._handed[k]:
                self._serving[k], reasons[k] = PERSISTENCE, "hand-off"
                continue
            error_trip = self._error_trips(k)
            if self.fallbacks and (novel or error_trip):
                self._clear_for[k] = 0
                reasons[k] = "novel window" if novel else "realized error"
            else:
                self._clear_for[k] += 1
            wanted = MODEL if self._clear_for[k] >= self._hold else self._best_fallback(k)
            if wanted != MODEL and not reasons[k]:
                reasons[k] = "holding"
            if wanted == MODEL and self._still(k):
                wanted, reasons[k] = PERSISTENCE, "still"
            if wanted != self._serving[k]:
                self._previous[k], self._serving[k], self._ramp[k] = self._serving[k], wanted, 0
        mean = np.empty_like(model_mean)
        std = np.empty_like(model_std)
        for k in range(count):
            new = self._serving[k]
            mean[:, k] = forecasts[new if not self._handed[k] else MODEL][:, k]
            std[:, k] = model_std[:, k] if new == MODEL else self._band[new][:, k]
            if self._ramp[k] < BLEND_STEPS:  # blend from the previous predictor
                self._ramp[k] += 1
                weight = self._ramp[k] / BLEND_STEPS
                old = self._previous[k]
                old_std = model_std[:, k] if old == MODEL else self._band[old][:, k]
                mean[:, k] = (1 - weight) * forecasts[old][:, k] + weight * mean[:, k]
                std[:, k] = (1 - weight) * old_std + weight * std[:, k]
        if any(r and r != "hand-off" for r in reasons):
            self.alarms += 1
        verdict = Verdict(tuple(self._serving), tuple(reasons), novelty)
        return mean, std, verdict

    def _error_trips(self, k: int) -> bool:
        """The realized-error check (see the module's doc)."""
        if not self.fallbacks or self._scored < self._warm_up:
            return False
        model = self._running[MODEL][k]
        best = min(self._running[name][k] for name in self.fallbacks)
        fast = model > best and model > ERROR_FACTOR * self._reference[k]
        rival = min(self._slow[name][k] for name in self.fallbacks)
        return fast or bool(self._slow[MODEL][k] > RIVAL_FACTOR * rival)

    def _still(self, k: int) -> bool:
        """Whether target k has not moved since the stream began (a probe dry so far), and
        persistence, exact so far, can serve it."""
        return (
            self._columns is not None
            and self._truths_seen >= max(self.decoder_steps, self._still_after[k])
            and self._truth_var[k] <= self._floor[k]
        )

    def _best_fallback(self, k: int) -> str:
        best = min(self.fallbacks, key=lambda name: self._running[name][k])
        now = self._serving[k]
        if now in self.fallbacks and self._running[best][k] > CHOICE_MARGIN * self._running[now][k]:
            return now
        return best

    def verify(self, truth_row: np.ndarray) -> None:
        """A new model-rate sample (scaled targets): the oldest pending forecast is complete
        once it has ``T'`` truths; score every candidate on it and teach the on-line map."""
        for _, _, truths in self._pending:
            truths.append(truth_row)
        if np.all(np.isfinite(truth_row)):
            self._truths_seen += 1
            decay = max(self._scale_decay, 1 / self._truths_seen)
            deviation = truth_row - self._truth_mean
            self._truth_mean += decay * deviation
            self._truth_var += decay * ((1 - decay) * deviation**2 - self._truth_var)
        if not self._pending or len(self._pending[0][2]) < self.decoder_steps:
            return
        window, forecasts, truths = self._pending.popleft()
        truth = np.stack(truths)  # (T', K)
        self._scored += 1
        # the slow average starts from validation as from RIVAL_PRIOR_S seconds of forecasts,
        # then weighs every forecast alike until RIVAL_S
        slow_decay = max(self._slow_decay, 1 / (self._scored + self._rival_prior))

        for name, forecast in forecasts.items():
            error = (truth - forecast) / (2 * np.sqrt(np.maximum(self._truth_var, self._floor)))
            score = np.sqrt(np.mean(error**2, axis=0))  # (K,)
            # a target that has not moved yet in this stream (a probe dry so far) is not
            # judged: its spread, hence its NRMSE, is not known
            finite = np.isfinite(score) & (self._truth_var > self._floor)
            running, slow = self._running[name], self._slow[name]
            running[finite] += self._decay * (score[finite] - running[finite])
            slow[finite] += slow_decay * (score[finite] - slow[finite])
            if name == ONLINE:
                self._online_square += self._decay * ((truth - forecast) ** 2 - self._online_square)
                self._band[ONLINE] = np.sqrt(self._online_square)
        if self.online is not None:
            self.online.update(window.reshape(-1), truth.reshape(-1))

    def reset_stream(self) -> None:
        """A gap: the forecasts waiting for truths are dropped; everything else carries."""
        self._pending.clear()


def _still_after(safety: dict, count: int, rate_hz: float) -> np.ndarray:
    """Per target, the forecasts after which a target still since the stream began is
    served by persistence: longer than it ever was in training (a probe never wet on this
    sea); never for a target of the model's still gate, which the model holds itself."""
    after = np.asarray(safety.get("still_s", [0.0] * count), dtype=float) * rate_hz
    for k, _, _ in safety.get("still_persistence", []):
        after[k] = np.inf
    return after
