"""Reference predictors on the same windows: persistence and a linear least-squares map."""

from __future__ import annotations

import numpy as np
import torch

from hpo_nowcast.windows import WindowSet


def persistence(
    x: torch.Tensor, inputs: tuple[str, ...], targets: tuple[str, ...], decoder_steps: int
) -> np.ndarray | None:
    """Hold the last observed value of every target: (N, T', K) scaled, or None.

    Persistence needs every target among the inputs; otherwise it is undefined (None).
    """
    if not set(targets) <= set(inputs):
        return None
    last = x[:, -1, [inputs.index(v) for v in targets]].numpy()  # (N, K)
    return np.repeat(last[:, None, :], decoder_steps, axis=1)


class LinearBaseline:
    """Ridge-regularised least squares from the flattened window (T x D) to (T' x K).

    Fitted in closed form on scaled training windows: W = (X'X/N + ridge I)^-1 X'Y/N, with
    an unpenalised intercept.
    """

    def __init__(self, ridge: float = 1e-4) -> None:
        self.ridge = ridge
        self.weights: np.ndarray | None = None  # (T*D + 1, T'*K)
        self.output_shape: tuple[int, int] | None = None

    def fit(self, windows: WindowSet) -> LinearBaseline:
        x, y = windows.tensors()
        features = _with_intercept(x)
        n = len(features)
        gram = features.T @ features / n
        penalty = self.ridge * np.eye(len(gram))
        penalty[-1, -1] = 0.0
        self.weights = np.linalg.solve(gram + penalty, features.T @ y.reshape(n, -1).numpy() / n)
        self.output_shape = tuple(y.shape[1:])
        return self

    def predict(self, x: torch.Tensor) -> np.ndarray:
        """(N, T', K) scaled predictions for (N, T, D) scaled windows."""
        if self.weights is None:
            raise RuntimeError("fit the linear baseline first")
        return (_with_intercept(x) @ self.weights).reshape(len(x), *self.output_shape)


def _with_intercept(x: torch.Tensor) -> np.ndarray:
    flat = x.reshape(len(x), -1).double().numpy()
    return np.hstack([flat, np.ones((len(flat), 1))])
