"""A record replayed through an exported model as a live stream: ``hpo-nowcast nowcast``.

:func:`replay_record` reads a record, pushes it into a
:class:`~hpo_nowcast.onboard.nowcaster.Nowcaster` one second at a time, as a stream would come,
and returns every forecast with the band; :func:`forecast_frame` lays them out as a table (one
row per forecast and step) and :func:`plot_replay` draws the forecasts made some steps ahead
against the record's truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.data.records import Record
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.onboard.nowcaster import Forecast, Nowcaster


@dataclass(frozen=True)
class ReplayOptions:
    """How a record is read and replayed (the command line's defaults)."""

    samples: int | None = None  # MC realizations per forecast (None: the model's)
    seed: int = 0
    adapt: bool = True  # the band adapts online where the stream carries the targets
    time_column: str | None = "time"  # None: rows are evenly spaced at sample_rate_hz
    sample_rate_hz: float | None = None
    delimiter: str | None = None  # the CSV dialect, as in data.records (None: detected)
    decimal: str | None = None
    skip_rows: int = 0
    time_format: str = "seconds"


@dataclass
class Replay:
    """What :func:`replay_record` returns."""

    record: Record
    nowcaster: Nowcaster
    forecasts: list[Forecast]
    seconds: float  # wall time of the replay itself

    @property
    def horizon_s(self) -> float:
        """The median effective horizon past the latest raw sample."""
        return float(np.median([f.horizon_s for f in self.forecasts]))

    def describe(self) -> list[str]:
        """What the replay read and how far ahead it forecast, in words."""
        record, nowcaster = self.record, self.nowcaster
        step_s = 1 / nowcaster.model_rate_hz
        return [
            f"{record.name}: {len(record.values)} samples at {record.rate_hz:g} Hz -> model "
            f"rate {nowcaster.model_rate_hz:.4g} Hz; {nowcaster.samples} MC samples per "
            "forecast"
            + ("" if nowcaster.calibrated else "; no calibration in the model (raw MC band)")
            + ("; the band adapts online" if nowcaster.adaptive else ""),
            f"effective horizon {self.horizon_s:.3f} s past the latest raw sample "
            f"({nowcaster.decoder_steps} steps of {step_s:.3f} s from the window's latest "
            f"sample, which holds the raw signal {nowcaster.delay_s:.3f} s earlier: the "
            "anti-aliasing filter's delay; forecast times are true times)",
        ]

    def fallbacks(self) -> str | None:
        """What served the forecasts other than the model (the on-board checks), in words;
        None where the model served every target of every forecast."""
        served = served_counts(self.forecasts, self.nowcaster.targets)
        if served is None:
            return None
        alarms = sum(any(r and r != "hand-off" for r in f.reasons) for f in self.forecasts)
        return (
            f"on-board checks: a fallback served some target in {alarms} of "
            f"{len(self.forecasts)} forecasts ({100 * alarms / len(self.forecasts):.2f} %); per "
            "target, what else served (columns <target>_served_by and <target>_reason):\n" + served
        )

    def coverage(self) -> str | None:
        """The band's coverage over the replay per target, where the stream verified it."""
        if not self.nowcaster.verifies:
            return None
        pairs = zip(self.nowcaster.targets, self.nowcaster.coverage, strict=True)
        return ", ".join(f"{v} {100 * c:.1f}" for v, c in pairs)


def replay_record(
    model: str | Path,
    path: str | Path,
    options: ReplayOptions = ReplayOptions(),
    progress: Callable[[int], None] | None = None,
) -> Replay:
    """Replay the record at ``path`` through the exported ``model``; ``progress`` is called
    with the samples pushed at each block."""
    from hpo_nowcast.config import RecordsConfig
    from hpo_nowcast.data.records import read_record

    path = Path(path)
    loaded = Nowcaster.load(model, samples=options.samples, seed=options.seed, threads=1)
    records = RecordsConfig(
        files=(str(path),),
        time_column=options.time_column,
        sample_rate_hz=options.sample_rate_hz,
        delimiter=options.delimiter,
        decimal=options.decimal,
        skip_rows=options.skip_rows,
        time_format=options.time_format,
    )
    if not path.is_file():
        raise NowcastError(f"{path}: no such input file")
    record = read_record(path, records, set(loaded.inputs) | set(loaded.targets))
    missing = [v for v in loaded.inputs if v not in record.variables]
    if missing:
        raise NowcastError(
            f"{path}: missing column(s) {', '.join(missing)} that the model reads "
            f"(it has: {', '.join(record.variables)})"
        )
    nowcaster = Nowcaster(
        loaded.model, record.rate_hz, options.samples, options.seed, adapt=options.adapt
    )
    values = record.values[:, [record.variables.index(v) for v in nowcaster.inputs]]
    times = record.start_s + np.arange(len(values)) / record.rate_hz  # the record's clock
    started = time.perf_counter()
    forecasts: list[Forecast] = []
    block = max(1, int(round(record.rate_hz)))  # one second at a time, as a stream would come
    for start in range(0, len(values), block):
        forecasts += nowcaster.push(values[start : start + block], times[start : start + block])
        if progress is not None:
            progress(min(block, len(values) - start))
    if not forecasts:
        raise NowcastError(f"{path}: too short for one window of {nowcaster.encoder_steps} steps")
    return Replay(record, nowcaster, forecasts, time.perf_counter() - started)


@dataclass
class OnBoardScore:
    """The on-board path's NRMSE per target over records, and what served it."""

    nrmse: np.ndarray  # (K,)
    forecasts: int
    alarms: int  # forecasts with a fallback on some target (a hand-off is not one)
    served: dict[str, dict[str, int]]  # target -> predictor -> forecasts it served

    def column(self) -> list[float]:
        """The ``on board`` column of ``score``'s table: per target, then the mean."""
        return [*self.nrmse, float(np.nanmean(self.nrmse))]

    def describe(self) -> str:
        """What the column is, and what served other than the model, in words."""
        share = self.alarms / max(self.forecasts, 1)
        lines = [
            "on board: each run streamed in time order through the Nowcaster (checks, "
            f"fallbacks, the on-line map); a fallback served some variable in {self.alarms} "
            f"of {self.forecasts} forecasts ({100 * share:.2f} %)"
        ]
        for target, counts in self.served.items():
            others = {n: c for n, c in counts.items() if n != "model"}
            if others:
                words = ", ".join(f"{n} {c}" for n, c in sorted(others.items()))
                lines.append(f"  {target}: {words} of {self.forecasts}")
        return "\n".join(lines)


def score_on_board(
    model: str | Path,
    runs: list[tuple[np.ndarray, tuple[str, ...]]],
    online: bool = True,
    samples: int = 2,
) -> OnBoardScore:
    """Each run (model-rate values and their variables) streamed in time order through a
    :class:`Nowcaster` of ``model`` (checks, fallbacks, adaptation) at the model's rate, its
    served forecast scored on every window that :func:`evaluation.scoring.score_model`
    scores. The mean is the deterministic forecast, as the offline ``model`` column's; one
    health state runs through all runs (a run boundary is a gap)."""
    from hpo_nowcast.metrics import nrmse

    nowcaster = Nowcaster.load(
        model, samples=samples, threads=1, deterministic_mean=True, online=online
    )
    steps, ahead = nowcaster.encoder_steps, nowcaster.decoder_steps
    truths, guesses, alarms = [], [], 0
    served: dict[str, dict[str, int]] = {t: {} for t in nowcaster.targets}
    clock = 0.0
    for values, variables in runs:
        columns = [variables.index(v) for v in nowcaster.inputs]
        targets = values[:, [variables.index(v) for v in nowcaster.targets]]
        times = clock + np.arange(len(values)) / nowcaster.model_rate_hz
        clock = times[-1] + 10.0  # the next run comes after a gap
        forecasts = nowcaster.push(values[:, columns], times)
        count = len(values) - steps - ahead + 1
        for i, forecast in enumerate(forecasts[:count]):
            guesses.append(forecast.mean)
            truths.append(targets[i + steps : i + steps + ahead])
            alarms += any(r and r != "hand-off" for r in forecast.reasons)
            for target, name in zip(nowcaster.targets, forecast.served_by, strict=True):
                served[target][name] = served[target].get(name, 0) + 1
    return OnBoardScore(nrmse(np.stack(truths), np.stack(guesses)), len(guesses), alarms, served)


def score_with_on_board(model: str | Path, records, on_board: bool = True) -> tuple:
    """``score``'s table (:func:`evaluation.scoring.score_model`) with, unless ``on_board`` is
    False, its ``on board`` column (:func:`score_on_board`) second; and the on-board score."""
    from hpo_nowcast.evaluation.scoring import score_model

    result = score_model(model, records)
    if not on_board:
        return result, None
    board = score_on_board(model, [(r.values, r.variables) for r in result.records])
    result.table.insert(1, "on board", board.column())
    return result, board


def forecast_frame(forecasts: list[Forecast], targets: tuple[str, ...]) -> pd.DataFrame:
    """One row per forecast and step: when it was issued, its origin, the step's time, and
    per target the mean and the band's lower and upper edges."""
    steps = len(forecasts[0].times_s)
    columns = {
        "issued_s": np.repeat([f.issued_s for f in forecasts], steps),
        "origin_s": np.repeat([f.time_s for f in forecasts], steps),
        "time_s": np.concatenate([f.times_s for f in forecasts]),
        "step": np.tile(np.arange(1, steps + 1), len(forecasts)),
    }
    for k, variable in enumerate(targets):
        for name in ("mean", "lower", "upper"):
            columns[f"{variable}_{name}"] = np.concatenate(
                [getattr(f, name)[:, k] for f in forecasts]
            )
        if forecasts[0].served_by:  # which predictor served it, and why (onboard/health.py)
            columns[f"{variable}_served_by"] = np.repeat([f.served_by[k] for f in forecasts], steps)
            columns[f"{variable}_reason"] = np.repeat([f.reasons[k] for f in forecasts], steps)
    return pd.DataFrame(columns)


def served_counts(forecasts: list[Forecast], targets: tuple[str, ...]) -> str | None:
    """Per target, the forecasts each predictor served and why, in words; None where the
    model served every forecast of every target."""
    lines = []
    for k, target in enumerate(targets):
        counts: dict[str, int] = {}
        for forecast in forecasts:
            if forecast.served_by and forecast.served_by[k] != "model":
                key = f"{forecast.served_by[k]} ({forecast.reasons[k]})"
                counts[key] = counts.get(key, 0) + 1
        if counts:
            parts = ", ".join(f"{name} {n}" for name, n in sorted(counts.items()))
            lines.append(f"  {target}: {parts} of {len(forecasts)}")
    return "\n".join(lines) or None


def plot_replay(replay: Replay, path: Path, step: int) -> Path:
    """Forecasts made ``step`` steps ahead against the record's truth, per target."""
    from hpo_nowcast.evaluation.figures import axis_label, pyplot

    plt = pyplot()
    record, nowcaster, forecasts = replay.record, replay.nowcaster, replay.forecasts
    trained_on = nowcaster.model.metadata.get("config", {}).get("data", {}).get("source")
    if trained_on == "embedded":  # the surrogate's variables, in its units (m, deg)
        from hpo_nowcast.data.seakeeping import UNITS as units
    else:
        units = {}  # users' records: the package is not told their units
    step = min(max(step, 1), nowcaster.decoder_steps) - 1
    times = np.array([f.times_s[step] for f in forecasts])
    truth_t = record.start_s + np.arange(len(record.values)) / record.rate_hz
    count = len(nowcaster.targets)
    rows = -(-count // 2)
    figure, axes = plt.subplots(rows, 2, figsize=(14, 2.2 * rows), sharex=True, squeeze=False)
    for axis in axes.flat[count:]:
        axis.set_visible(False)
    for k, (axis, variable) in enumerate(zip(axes.flat, nowcaster.targets, strict=False)):
        if variable in record.variables:
            truth = record.values[:, record.variables.index(variable)]
            axis.plot(truth_t, truth, color="black", linewidth=0.8, label="truth")
        low = np.array([f.lower[step, k] for f in forecasts])
        high = np.array([f.upper[step, k] for f in forecasts])
        axis.fill_between(times, low, high, color="tab:blue", alpha=0.25, label="+-2 sigma")
        mean = np.array([f.mean[step, k] for f in forecasts])
        axis.plot(times, mean, color="tab:blue", linewidth=0.9, label="forecast")
        axis.set_ylabel(axis_label(variable, units))
        axis.grid(True, alpha=0.3)
    axes.flat[0].legend(fontsize=7, loc="upper right")
    lead = (step + 1) / nowcaster.model_rate_hz
    figure.suptitle(
        f"{record.name}: forecasts {step + 1} steps ({lead:.1f} s) ahead against the truth"
    )
    for axis in axes[-1]:
        axis.set_xlabel("time (s)")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
