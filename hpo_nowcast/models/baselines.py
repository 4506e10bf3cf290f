"""Reference predictors on the same windows: persistence and a linear least-squares map."""

from __future__ import annotations

import numpy as np
import torch

from hpo_nowcast.data.windows import PreparedData, WindowSet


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


#: The ridge path ``auto`` searches: 0 (least squares, pseudo-inverse) and 1e-16 to 1e-1.
RIDGE_PATH: tuple[float, ...] = (0.0, *(10.0**e for e in range(-16, 0)))


def linear_baseline(data: PreparedData, ridge: float | str = "auto") -> LinearBaseline:
    """The linear map of prepared data, fitted on every training window whatever the
    study's stride (it is cheap), its ridge chosen on every validation window."""
    return LinearBaseline(ridge).fit(data.train.with_stride(1), data.validation.with_stride(1))


class LinearBaseline:
    """Ridge-regularised least squares from the flattened window (T x D) to (T' x K).

    Fitted in closed form on scaled training windows, always every one of them, with an
    unpenalised intercept (the same as ridge on centred data). The centred float64 windows
    are decomposed once (an SVD, so the Gram matrix X'X/N = V diag(lambda) V' is known to full
    precision); each ridge alpha then costs only W = V diag(1 / (lambda + alpha)) V' X'Y/N,
    with no refit. Directions below the float64 round-off are cut (ridge 0: a pseudo-inverse).

    ``ridge="auto"`` chooses, per target variable, the ridge of :data:`RIDGE_PATH` with the
    lowest validation MSE (per variable, since near-linear motions want almost none and the
    wet/dry probes more); ``ridges`` holds the chosen values.
    """

    def __init__(self, ridge: float | str = "auto") -> None:
        if ridge != "auto" and not (isinstance(ridge, int | float) and ridge >= 0):
            raise ValueError(f"ridge: 'auto' or a non-negative number, not {ridge!r}")
        self.ridge = ridge
        self.ridges: np.ndarray | None = None  # (K,) the ridge each target variable got
        self.weights: np.ndarray | None = None  # (T*D + 1, T'*K)
        self.output_shape: tuple[int, int] | None = None

    def fit(self, train: WindowSet, validation: WindowSet | None = None) -> LinearBaseline:
        x, y = train.tensors()
        features = _flat(x)
        targets = y.reshape(len(y), -1).double().numpy()
        steps, count = y.shape[1:]
        self.output_shape = (steps, count)
        path = _RidgePath(features, targets)
        if self.ridge == "auto":
            if validation is None:
                raise ValueError("ridge 'auto' is chosen on validation windows: pass them")
            xv, yv = validation.tensors()
            errors = path.validation_mse(_flat(xv), yv.double().numpy())  # (ridges, K)
            self.ridges = np.array(RIDGE_PATH)[np.argmin(errors, axis=0)]
        else:
            self.ridges = np.full(count, float(self.ridge))
        weights = np.empty((features.shape[1] + 1, steps * count))
        for ridge in np.unique(self.ridges):
            columns = np.flatnonzero(np.tile(self.ridges == ridge, steps))  # (step, K) order
            weights[:, columns] = path.weights(ridge)[:, columns]
        self.weights = weights
        return self

    def predict(self, x: torch.Tensor) -> np.ndarray:
        """(N, T', K) scaled predictions for (N, T, D) scaled windows."""
        if self.weights is None:
            raise RuntimeError("fit the linear baseline first")
        return (_with_intercept(x) @ self.weights).reshape(len(x), *self.output_shape)

    def describe(self) -> str:
        """The ridge(s) used, for the tables that show this baseline."""
        if self.ridges is None:
            return f"ridge {self.ridge}"
        low, high = float(self.ridges.min()), float(self.ridges.max())
        chosen = "chosen on validation " if self.ridge == "auto" else ""
        return f"ridge {chosen}" + (
            f"{low:g}" if low == high else f"per variable, {low:g} to {high:g}"
        )


class _RidgePath:
    """Ridge solutions for any alpha from one SVD of the centred windows.

    X = U S V' (X the centred features): the Gram matrix X'X/N has eigenvalues S^2/N and
    eigenvectors V. The SVD resolves eigenvalues down to the round-off of the largest singular
    value squared (about 1e-32 of the largest eigenvalue), where an eigendecomposition of X'X
    stops at 1e-13: the surrogate's near-collinear windows have real structure down there, and
    an eigendecomposition's round-off there moved the near-exact maps of its motions by up to
    40 % with the number of BLAS threads.
    """

    def __init__(self, features: np.ndarray, targets: np.ndarray) -> None:
        n = len(features)
        self.x_mean, self.y_mean = features.mean(axis=0), targets.mean(axis=0)
        centred = features - self.x_mean
        u, singular, vt = np.linalg.svd(centred, full_matrices=False)
        self.eigenvalues, self.eigenvectors = singular**2 / n, vt.T
        # V' X'Y / N, in the eigenbasis: S U' Y / N
        self.projected = singular[:, None] * (u.T @ (targets - self.y_mean)) / n
        resolved = float(singular.max(initial=0.0)) * max(centred.shape) * np.finfo(float).eps
        self.cut = resolved**2 / n  # eigenvalues below are round-off

    def _inverse(self, ridge: float) -> np.ndarray:
        # Directions below the round-off are numerically zero, whatever the ridge.
        keep = self.eigenvalues > self.cut
        shifted = self.eigenvalues + ridge
        return np.where(keep, 1 / np.where(keep, shifted, 1), 0.0)

    def weights(self, ridge: float) -> np.ndarray:
        """(P + 1, Q): the map's weights with its intercept last."""
        slope = self.eigenvectors @ (self._inverse(ridge)[:, None] * self.projected)
        return np.vstack([slope, self.y_mean - self.x_mean @ slope])

    def validation_mse(
        self, features: np.ndarray, targets: np.ndarray, ridges: tuple[float, ...] = RIDGE_PATH
    ) -> np.ndarray:
        """(ridges, K): MSE per target variable of ``targets`` (N, T', K) at each ridge."""
        rotated = (features - self.x_mean) @ self.eigenvectors
        count = targets.shape[2]
        errors = np.empty((len(ridges), count))
        for i, ridge in enumerate(ridges):
            predicted = rotated @ (self._inverse(ridge)[:, None] * self.projected) + self.y_mean
            residual = predicted.reshape(targets.shape) - targets
            errors[i] = np.mean(residual**2, axis=(0, 1))
        return errors


def _flat(x: torch.Tensor) -> np.ndarray:
    return x.reshape(len(x), -1).double().numpy()


def _with_intercept(x: torch.Tensor) -> np.ndarray:
    flat = _flat(x)
    return np.hstack([flat, np.ones((len(flat), 1))])
