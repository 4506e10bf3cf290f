"""Monte Carlo dropout evaluation: the band, its calibration, and the scores of a model.

:func:`monte_carlo_forecast` draws ``samples`` dropout realizations of every window in
batches (many realizations in one forward pass, see :meth:`Seq2Seq.sample`), chunked so that
one pass stays within a memory budget, and keeps only the mean and the variance per window,
step and variable. The band is mean +- 2 sqrt(Var) (the paper's).

MC dropout alone usually gives too narrow a band. :func:`fit_calibration` fits a variance
scale per predicted step and variable on the validation windows: the 95 % quantile of
|y - mean| / (2 std), squared, so that mean +- 2 sqrt(scale Var) holds 95 % of the
validation truths. The scale is stored with the model (a checkpoint's ``calibration``) so that
export and the nowcaster apply it.

A scale fitted once cannot follow a sea that differs from the validation windows (on a fresh
sea of the surrogate, the quick GRU's static band held 85 % of surge, against 95 % on
validation). :class:`AdaptiveBand` corrects the width online from the forecasts already
verified, as a real-time nowcaster can: adaptive conformal inference (Gibbs and Candes, 2021,
"Adaptive conformal inference under distribution shift"), on the log of a width factor per
variable. :func:`adaptive_std` replays it causally over a part's windows, so the report shows
the band a nowcaster would have given.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from hpo_nowcast.data.windows import PreparedData, WindowSet
from hpo_nowcast.evaluation.band import (
    ADAPTIVE_GAIN,
    CALIBRATIONS,
    COVERAGE_TARGET,
    AdaptiveBand,
    Calibration,
)
from hpo_nowcast.metrics import coverage, crps_gaussian, nrmse, nrmse_by_step
from hpo_nowcast.models.baselines import LinearBaseline, linear_baseline, persistence
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.models.training import device_of

#: Bytes one forward pass may use, roughly; sets how many windows go into one pass.
PASS_MEMORY_BYTES = 512 * 2**20


@dataclass
class MonteCarloForecast:
    """Truth, MC mean and MC standard deviation of some windows, in physical units."""

    truth: np.ndarray  # (N, T', K)
    mean: np.ndarray  # (N, T', K)
    std: np.ndarray  # (N, T', K), uncalibrated
    index: np.ndarray  # which windows of the part (N,)
    start: np.ndarray | None = None  # (N,) each window's first sample in the part's series
    segment: np.ndarray | None = None  # (N,) the segment (contiguous piece of a run) it is in

    def calibrated_std(self, calibration: Calibration | None) -> np.ndarray:
        return self.std if calibration is None else self.std * calibration.std_factor


def adaptive_std(
    forecast: MonteCarloForecast, std: np.ndarray, gain: float = ADAPTIVE_GAIN
) -> np.ndarray:
    """The std an :class:`AdaptiveBand` gives each window, replayed causally: (N, T', K).

    Windows are taken in order, as a nowcaster issues them; before window j, every step of an
    earlier window of the same segment whose truth lies at or before window j's last observed
    sample updates the band (a step ``h`` of window i is known ``h`` samples after it was
    issued). Truths never cross a segment's end, and the factor carries from one segment to
    the next, as it would over a stream with gaps. ``std``: the band before adaptation
    (usually the calibrated one).
    """
    if forecast.start is None or forecast.segment is None:
        raise ValueError("adaptive_std needs the windows' start samples and segments")
    count, steps, variables = std.shape
    band = AdaptiveBand(variables, gain)
    adapted = np.empty_like(std)
    recent: list[int] = []  # earlier windows of this segment that still have unverified steps
    for j in range(count):
        if j and forecast.segment[j] != forecast.segment[j - 1]:
            recent = []
        if recent:
            now, before = forecast.start[j], forecast.start[j - 1]
            outside = []
            for i in recent:
                lo, hi = before - forecast.start[i], min(now - forecast.start[i], steps)
                if lo < hi:
                    error = np.abs(forecast.truth[i, lo:hi] - forecast.mean[i, lo:hi])
                    outside.append(error > 2 * adapted[i, lo:hi])
            if outside:
                band.update(np.concatenate(outside), steps=int(now - before))
            recent = [i for i in recent if now - forecast.start[i] < steps]
        adapted[j] = std[j] * band.factor
        recent.append(j)
    return adapted


def windows_per_pass(model: Seq2Seq, samples: int) -> int:
    """How many windows one batched forward pass of ``samples`` realizations takes."""
    c = model.config
    width = c.hidden_units * (4 if c.cell == "lstm" else 3)  # gate pre-activations per step
    per_sequence = 4 * model.decoder_steps * (width + 4 * c.hidden_units) * c.num_layers
    return max(1, PASS_MEMORY_BYTES // (per_sequence * samples))


@torch.no_grad()
def monte_carlo_forecast(
    model: Seq2Seq,
    windows: WindowSet,
    data: PreparedData,
    samples: int = 200,
    seed: int = 0,
    index: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
) -> MonteCarloForecast:
    """``samples`` MC-dropout realizations of the chosen windows: their mean and std."""
    index = np.arange(len(windows)) if index is None else np.asarray(index)
    generator = torch.Generator().manual_seed(seed)
    was_training, was_mc = model.training, model.mc_dropout
    model.eval()
    model.mc_dropout = True
    step = windows_per_pass(model, samples)
    device = next(model.parameters()).device  # the masks follow the input there
    means, variances, truths = [], [], []
    try:
        for start in range(0, len(index), step):
            chunk = index[start : start + step].tolist()
            x, y = windows[chunk]
            draws = model.sample(x.to(device), samples, generator)  # (S, n, T', K)
            means.append(draws.mean(0).cpu().numpy())
            variances.append(draws.var(0, correction=0).cpu().numpy())
            truths.append(y.numpy())
            if progress:
                progress(len(chunk))
    finally:
        model.train(was_training)
        model.mc_dropout = was_mc
    half_range = (data.to_physical(np.ones(1)) - data.to_physical(-np.ones(1))) / 2  # (K,)
    return MonteCarloForecast(
        truth=data.to_physical(np.concatenate(truths)),
        mean=data.to_physical(np.concatenate(means)),
        std=np.sqrt(np.concatenate(variances)) * half_range,
        index=index,
        start=windows.starts.numpy()[index],
        segment=windows.segment_of[index],
    )


def fit_calibration(
    forecast: MonteCarloForecast, target: float = COVERAGE_TARGET, kind: str = "per-variable"
) -> Calibration:
    """The variance scale that makes the validation band hold ``target`` of the truths.

    ``per-variable``: one scale per variable, pooled over the predicted steps; ``per-step``:
    one per step and variable. Both are stored as (T', K), so users of a calibration need not
    know which was fitted. Per-variable is the default: decided on cross-fitted validation
    windows and a fresh sea, never test (``benchmarks/band_defaults.py``, its largest distance
    from 95 % 1.08 points against per-step's 2.17 on the fresh sea, ``band-defaults.json``).
    """
    if kind not in CALIBRATIONS:
        raise ValueError(f"calibration: {kind!r} is not one of {', '.join(CALIBRATIONS)}")
    tiny = 1e-12 * np.maximum(np.abs(forecast.truth).max(axis=(0, 1)), 1.0)
    ratio = np.abs(forecast.truth - forecast.mean) / (2 * np.maximum(forecast.std, tiny))
    if kind == "per-step":
        factor = np.quantile(ratio, target, axis=0)  # (T', K)
    else:
        pooled = np.quantile(ratio.reshape(-1, ratio.shape[-1]), target, axis=0)  # (K,)
        factor = np.broadcast_to(pooled, ratio.shape[1:]).copy()
    return Calibration(np.maximum(factor, 1e-6) ** 2, target, kind=kind)


def baseline_predictions(
    data: PreparedData, windows: WindowSet, index: np.ndarray, linear: LinearBaseline
) -> dict[str, np.ndarray | None]:
    """Persistence and the linear map on the same windows, in physical units."""
    x, _ = windows[index.tolist()]
    held = persistence(x, data.inputs, data.targets, decoder_steps=windows.decoder_steps)
    return {
        "persistence": None if held is None else data.to_physical(held),
        "linear": data.to_physical(linear.predict(x)),
    }


def score_table(
    forecast: MonteCarloForecast,
    calibration: Calibration | None,
    targets: tuple[str, ...],
    adapted: np.ndarray | None = None,
) -> pd.DataFrame:
    """Per variable: NRMSE, band coverage and CRPS of the MC band, the calibrated band and,
    where given, the adaptive band (``adapted``: its std, from :func:`adaptive_std`)."""
    bands = {"": forecast.std, "_calibrated": forecast.calibrated_std(calibration)}
    if adapted is not None:
        bands["_adaptive"] = adapted
    columns = {"nrmse": nrmse(forecast.truth, forecast.mean)}
    for suffix, std in bands.items():
        columns[f"coverage{suffix}"] = coverage(forecast.truth, forecast.mean, std)
    for suffix, std in bands.items():
        columns[f"crps{suffix}"] = crps_gaussian(forecast.truth, forecast.mean, std)
    for suffix, std in bands.items():
        columns[f"band_width{suffix}_mean"] = (4 * std).reshape(-1, std.shape[-1]).mean(axis=0)
    table = pd.DataFrame(columns, index=list(targets))
    table.loc["mean"] = table.mean(axis=0)
    return table


def step_table(forecast: MonteCarloForecast, targets: tuple[str, ...], rate_hz: float):
    """NRMSE at each predicted step (rows: step 1..T', with its lead time in seconds)."""
    by_step = nrmse_by_step(forecast.truth, forecast.mean)
    frame = pd.DataFrame(by_step, columns=list(targets))
    frame.insert(0, "lead_s", (np.arange(len(frame)) + 1) / rate_hz)
    frame.index = pd.RangeIndex(1, len(frame) + 1, name="step")
    return frame


def every_nth(windows: WindowSet, stride: int) -> np.ndarray:
    """Every ``stride``-th window (neighbouring windows overlap almost entirely)."""
    return np.arange(0, len(windows), max(1, stride))


def is_finite_band(forecast: MonteCarloForecast) -> bool:
    return bool(np.isfinite(forecast.mean).all() and np.isfinite(forecast.std).all())


def fraction(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{100 * value:.1f} %"


@dataclass
class TrialEvaluation:
    """Everything computed for one trial; the report writes it out."""

    label: str  # e.g. "GRU trial 12"
    trial: int
    params: dict
    targets: tuple[str, ...]
    inputs: tuple[str, ...]
    rate_hz: float
    forecasts: dict[str, MonteCarloForecast]  # train (strided), validation, test
    baselines: dict[str, dict[str, np.ndarray | None]]  # part -> name -> (N, T', K)
    calibration: Calibration
    observed_test: np.ndarray  # (N, T, D) physical inputs of the test windows
    adapted_test_std: np.ndarray  # (N, T', K) the adaptive band's std on the test windows
    scores: pd.DataFrame  # test scores per variable (score_table)
    validation_scores: pd.DataFrame
    steps: pd.DataFrame  # test NRMSE by step
    seconds: float = 0.0
    files: list[Path] = field(default_factory=list)
    linear: str = ""  # the linear baseline's ridge(s), as LinearBaseline.describe says


def evaluate_model(
    model: Seq2Seq,
    data: PreparedData,
    label: str,
    trial: int = -1,
    params: dict | None = None,
    samples: int = 200,
    seed: int = 0,
    train_stride: int = 16,
    validation_stride: int = 4,
    progress: Callable[[int], None] | None = None,
    calibration: str = "per-variable",
    linear_ridge: float | str = "auto",
    accelerator: str = "cpu",
) -> TrialEvaluation:
    """MC forecasts of the training and validation windows (every ``train_stride``-th and
    ``validation_stride``-th: neighbours overlap almost entirely) and of every test window;
    the calibration fitted on validation, the baselines on the same windows, the scores."""
    import time

    started = time.perf_counter()
    indices = {
        "train": every_nth(data.train, train_stride),
        "validation": every_nth(data.validation, validation_stride),
        "test": np.arange(len(data.test)),
    }
    model.to(device_of(accelerator))
    try:
        forecasts = {
            part: monte_carlo_forecast(
                model,
                data.part(part),
                data,
                samples=samples,
                seed=seed + i,
                index=indices[part],
                progress=progress,
            )
            for i, part in enumerate(("train", "validation", "test"))
        }
    finally:
        model.cpu()
    fitted = fit_calibration(forecasts["validation"], kind=calibration)
    adapted = {
        part: adaptive_std(
            forecasts[part], forecasts[part].calibrated_std(fitted), fitted.adaptive_gain
        )
        for part in ("validation", "test")
    }
    linear = linear_baseline(data, linear_ridge)
    baselines = {
        part: baseline_predictions(data, data.part(part), indices[part], linear=linear)
        for part in ("train", "test")
    }
    x_test, _ = data.test.tensors()
    observed = data.scaler.subset(data.inputs).inverse(x_test.numpy())
    return TrialEvaluation(
        label=label,
        trial=trial,
        params=params or {},
        targets=data.targets,
        inputs=data.inputs,
        rate_hz=data.config.rate_hz,
        forecasts=forecasts,
        baselines=baselines,
        calibration=fitted,
        observed_test=observed,
        adapted_test_std=adapted["test"],
        scores=score_table(forecasts["test"], fitted, data.targets, adapted=adapted["test"]),
        validation_scores=score_table(
            forecasts["validation"], fitted, data.targets, adapted=adapted["validation"]
        ),
        steps=step_table(forecasts["test"], data.targets, data.config.rate_hz),
        seconds=time.perf_counter() - started,
        linear=linear.describe(),
    )
