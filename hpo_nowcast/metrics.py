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


def normalized_residuals(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """The paper's r = (y - f) / (2 sigma_i) for (N, T', K) arrays: (N, T', K)."""
    return (y_true - y_pred) / (2 * target_sigma(y_true))


def nrmse_by_step(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """RMS over windows of r at each predicted step: (T', K); how error grows with lead."""
    return np.sqrt(np.mean(normalized_residuals(y_true, y_pred) ** 2, axis=0))


def coverage(y_true: np.ndarray, mean: np.ndarray, std: np.ndarray, k: float = 2.0) -> np.ndarray:
    """Share of true values inside mean +- k std, per variable over windows and steps: (K,)."""
    inside = np.abs(y_true - mean) <= k * std
    return inside.reshape(-1, inside.shape[-1]).mean(axis=0)


def crps_gaussian(y_true: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Mean CRPS of the Gaussian N(mean, std^2) per variable, divided by 2 sigma_i: (K,).

    The closed form of Gneiting and Raftery (2007); divided like the NRMSE so variables
    compare. It reduces to the mean absolute error (over 2 sigma_i) as std goes to zero.
    """
    from scipy.stats import norm

    std = np.maximum(std, 1e-12 * np.maximum(np.abs(mean), 1.0))
    z = (y_true - mean) / std
    crps = std * (z * (2 * norm.cdf(z) - 1) + 2 * norm.pdf(z) - 1 / np.sqrt(np.pi))
    flat = crps.reshape(-1, crps.shape[-1]).mean(axis=0)
    return flat / (2 * target_sigma(y_true))


def residual_moments(residuals: np.ndarray) -> dict[str, np.ndarray]:
    """Mean, variance, skewness and kurtosis (3 for a Gaussian) per variable of (..., K)."""
    from scipy.stats import kurtosis, skew

    flat = residuals.reshape(-1, residuals.shape[-1])
    return {
        "mean": flat.mean(axis=0),
        "variance": flat.var(axis=0),
        "skewness": skew(flat, axis=0),
        "kurtosis": kurtosis(flat, axis=0, fisher=False),
    }
