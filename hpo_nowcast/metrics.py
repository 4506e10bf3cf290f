"""Accuracy measures, fixed once for the whole package.

NRMSE exactly as the paper defines it: the residual r = (y - f) / (2 sigma_i), with sigma_i
the standard deviation of variable i's true values over the evaluated set, in physical units;
the RMS of r over the predicted steps of each window; then the mean over windows. sigma_i is
taken over all true target values of the evaluated windows. A variable with no spread in the
evaluated set has no NRMSE: it is NaN, and tables say so instead of dividing by zero.
"""

from __future__ import annotations

import numpy as np

#: Below this (relative to the variable's magnitude) a standard deviation counts as zero.
NO_SPREAD = 1e-12


def target_sigma(y_true: np.ndarray) -> np.ndarray:
    """Per-variable standard deviation over all windows and steps of (N, T', K) values."""
    flat = y_true.reshape(-1, y_true.shape[-1])
    sigma = flat.std(axis=0)
    magnitude = np.maximum(np.abs(flat).max(axis=0), 1.0)
    return np.where(sigma > NO_SPREAD * magnitude, sigma, np.nan)


def nrmse(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """The paper's NRMSE per variable for (N, T', K) arrays in physical units: (K,)."""
    if y_true.shape != y_pred.shape:
        raise ValueError(f"shapes differ: {y_true.shape} and {y_pred.shape}")
    residual = (y_true - y_pred) / (2 * target_sigma(y_true))  # (N, T', K)
    per_window = np.sqrt(np.mean(residual**2, axis=1))  # RMS over the horizon: (N, K)
    return per_window.mean(axis=0)
