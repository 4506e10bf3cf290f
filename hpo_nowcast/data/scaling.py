"""The paper's scaling of every variable to [-1, 1] over its training range (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MinMaxScaler:
    """Maps each variable's training range [min, max] onto [-1, 1] (the paper's scaling)."""

    variables: tuple[str, ...]
    minimum: np.ndarray
    maximum: np.ndarray

    @classmethod
    def fit(cls, values: np.ndarray, variables: tuple[str, ...]) -> MinMaxScaler:
        return cls(variables, values.min(axis=0), values.max(axis=0))

    @property
    def constant(self) -> tuple[str, ...]:
        """Variables with no spread, which cannot be scaled."""
        span = self.maximum - self.minimum
        scale = np.maximum(np.abs(self.maximum), np.abs(self.minimum))
        return tuple(
            v for v, s, m in zip(self.variables, span, scale, strict=True) if s <= 1e-12 * max(m, 1)
        )

    def subset(self, variables: tuple[str, ...]) -> MinMaxScaler:
        index = [self.variables.index(v) for v in variables]
        return MinMaxScaler(variables, self.minimum[index], self.maximum[index])

    def transform(self, values: np.ndarray) -> np.ndarray:
        return 2 * (values - self.minimum) / (self.maximum - self.minimum) - 1

    def inverse(self, scaled: np.ndarray) -> np.ndarray:
        return (scaled + 1) / 2 * (self.maximum - self.minimum) + self.minimum

    def to_dict(self) -> dict:
        return {
            "variables": list(self.variables),
            "minimum": self.minimum.tolist(),
            "maximum": self.maximum.tolist(),
        }

    @classmethod
    def from_dict(cls, raw: dict) -> MinMaxScaler:
        return cls(tuple(raw["variables"]), np.array(raw["minimum"]), np.array(raw["maximum"]))
