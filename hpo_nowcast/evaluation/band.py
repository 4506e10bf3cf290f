"""The band a nowcast carries: its calibration and its online adaptation (no torch, no pandas).

What runs on board needs only these and numpy: :class:`Calibration` scales the MC-dropout
variance per step and variable (fitted on validation windows by ``hpo-nowcast evaluate``), and
:class:`AdaptiveBand` widens or narrows it from the truths of earlier forecasts as they arrive.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

COVERAGE_TARGET = 0.95
#: Step of the adaptive band's log width per model-rate step, per unit of coverage error.
ADAPTIVE_GAIN = 0.03
#: The adaptive factor stays within 1/1000 and 1000 times the band: a band of zero width (a
#: target served by persistence, exact so far) misses every truth and would widen forever.
ADAPTIVE_LIMIT = 1000.0
CALIBRATIONS = ("per-variable", "per-step")  # a variance scale per variable, or per step too


@dataclass(frozen=True)
class Calibration:
    """A variance scale per predicted step and variable, fitted on validation windows."""

    variance_scale: np.ndarray  # (T', K)
    target: float = COVERAGE_TARGET
    fitted_on: str = "validation"
    kind: str = "per-variable"
    adaptive_gain: float = ADAPTIVE_GAIN  # for the nowcaster's AdaptiveBand; 0: static band

    @property
    def std_factor(self) -> np.ndarray:
        return np.sqrt(self.variance_scale)

    def to_dict(self) -> dict[str, Any]:
        return {
            "variance_scale": self.variance_scale.tolist(),
            "target": self.target,
            "fitted_on": self.fitted_on,
            "kind": self.kind,
            "band": "mean +- 2 sqrt(variance_scale * Var)",
            "adaptive_gain": self.adaptive_gain,
        }

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Calibration:
        return cls(
            np.array(raw["variance_scale"]),
            raw["target"],
            raw["fitted_on"],
            raw.get("kind", "per-step"),
            raw.get("adaptive_gain", 0.0),
        )


class AdaptiveBand:
    """Online width factor per variable, from truths of earlier forecasts as they arrive.

    Each model-rate step, the truths that step verifies (one step of each earlier forecast
    still within its horizon) move ``log factor`` by ``gain * (share outside - (1 - target))``:
    a band that misses widens, one that always holds narrows. Over a stream, the share of
    truths outside the band tends to ``1 - target`` whatever the sea does (adaptive conformal
    inference); ``gain`` sets how fast it follows (0.03: a band missing every truth widens by
    3 % per step).
    """

    def __init__(self, variables: int, gain: float = ADAPTIVE_GAIN, target=COVERAGE_TARGET):
        if gain < 0:
            raise ValueError(f"adaptive gain: {gain} is negative")
        self.gain, self.target = gain, target
        self.log_factor = np.zeros(variables)

    @property
    def factor(self) -> np.ndarray:
        return np.exp(self.log_factor)

    def update(self, outside: np.ndarray, steps: int = 1) -> None:
        """``outside``: (n, K), whether each truth verified over the last ``steps`` model-rate
        steps fell outside the band its forecast gave."""
        if len(outside):
            share = np.asarray(outside, dtype=float).mean(axis=0)
            self.log_factor += self.gain * steps * (share - (1 - self.target))
            limit = np.log(ADAPTIVE_LIMIT)
            np.clip(self.log_factor, -limit, limit, out=self.log_factor)
