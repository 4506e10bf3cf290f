"""The refit's record (``refit.json``): what a study's refit has done so far, and its tables.

:mod:`hpo_nowcast.study.refit` writes it after each seed; ``evaluate``, ``export`` and
``reproduce`` read it (:func:`hpo_nowcast.study.lookups.refit_record`). Its models' paths are
relative to the runs root where they lie under it, so the record reads on every host.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import located, portable, write_atomically


@dataclass(frozen=True)
class RefitRun:
    """One configuration retrained with one seed."""

    trial: int
    seed: int
    checkpoint: str
    val_loss: float
    epochs: int
    seconds: float
    test_nrmse: dict[str, float]  # per target variable, dropout off
    guard: dict[str, float] | None = None  # a hybrid's guard: its gain per target variable

    @property
    def test_nrmse_mean(self) -> float:
        return float(np.nanmean(list(self.test_nrmse.values())))


@dataclass
class RefitRecord:
    """What a study's refit has done so far (``refit.json``)."""

    study: str
    budget: str
    runs: list[RefitRun] = field(default_factory=list)
    baselines: dict[str, dict[str, float]] = field(default_factory=dict)  # name -> variable
    linear: str = ""  # the linear map's ridge(s)

    def done(self, trial: int, seed: int) -> bool:
        return any(r.trial == trial and r.seed == seed for r in self.runs)

    def of_trial(self, trial: int) -> list[RefitRun]:
        return sorted((r for r in self.runs if r.trial == trial), key=lambda r: r.seed)

    def choose(self, trial: int | None = None, seed: int | None = None) -> RefitRun:
        """The refit model to use: the seed with the lowest validation loss of the best
        configuration (the lowest mean validation loss over its seeds), unless given."""
        runs = self.runs if trial is None else self.of_trial(trial)
        if not runs:
            raise NowcastError(f"study '{self.study}': no refit model of trial {trial}")
        if trial is None:
            trials = {r.trial for r in runs}
            trial = min(trials, key=lambda t: np.mean([r.val_loss for r in self.of_trial(t)]))
            runs = self.of_trial(trial)
        if seed is not None:
            runs = [r for r in runs if r.seed == seed]
            if not runs:
                raise NowcastError(f"study '{self.study}': trial {trial} has no refit seed {seed}")
        return min(runs, key=lambda r: r.val_loss)

    def table(self, trial: int) -> pd.DataFrame:
        """Test NRMSE per variable: the refit model (mean and spread over seeds), the tuned
        linear map and persistence, the model's ratio to the map, a hybrid's guard gain (mean
        over seeds) and which of the three is best; the last row is the mean over variables.
        """
        runs = self.of_trial(trial)
        scores = pd.DataFrame([r.test_nrmse for r in runs]).T  # variables x seeds
        scores.loc["mean"] = scores.mean(axis=0)
        frame = pd.DataFrame(
            {
                "refit mean": scores.mean(axis=1),
                "refit std": scores.std(axis=1, ddof=1) if len(runs) > 1 else np.nan,
                **{name: pd.Series(values) for name, values in self.baselines.items()},
            }
        )
        for name in self.baselines:
            frame.loc["mean", name] = np.nanmean(list(self.baselines[name].values()))
        frame = frame.reindex([*runs[0].test_nrmse, "mean"])  # the variables' own order
        if "linear" in frame:
            frame["ratio to linear"] = frame["refit mean"] / frame["linear"]
        if all(r.guard for r in runs):
            gains = pd.DataFrame([r.guard for r in runs]).mean(axis=0)
            frame["guard gain"] = gains.reindex(frame.index)
        frame["best"] = [_best_of(row) for _, row in frame.iterrows()]
        frame.attrs["seeds"] = [r.seed for r in runs]
        return frame

    def save(self, path: Path, root: Path) -> None:
        """Written whole (never half a record), its models' paths relative to the runs root
        ``root`` where they lie under it (:func:`hpo_nowcast.paths.portable`)."""
        raw = asdict(self)
        for run in raw["runs"]:
            run["checkpoint"] = portable(run["checkpoint"], root)
        write_atomically(path, json.dumps(raw, indent=1) + "\n")

    @classmethod
    def load(cls, path: Path, root: Path) -> RefitRecord:
        raw = json.loads(path.read_text())
        runs = [{**run, "checkpoint": str(located(run["checkpoint"], root))} for run in raw["runs"]]
        return cls(**{**raw, "runs": [RefitRun(**run) for run in runs]})


def _best_of(row: pd.Series) -> str:
    """Who is best on a variable: ``persistence`` where it beats the model and the map;
    ``map (guard)`` where a hybrid's guard gave the channel to its linear part (gain under
    0.05); else ``network`` or ``linear map``, whichever has the lower NRMSE."""
    model, linear = row.get("refit mean"), row.get("linear", np.nan)
    held = row.get("persistence", np.nan)
    if pd.notna(held) and held < model and not held >= linear:
        return "persistence"
    gain = row.get("guard gain", np.nan)
    if pd.notna(gain) and gain < 0.05:
        return "map (guard)"
    return "linear map" if pd.notna(linear) and linear < model else "network"


def describe(record: RefitRecord, run: RefitRun) -> str:
    """One line naming the refit model a command took."""
    return (
        f"refit model of trial {run.trial}, seed {run.seed} ({record.budget} budget, "
        f"{run.epochs} epochs, validation loss {run.val_loss:.5f}): {run.checkpoint}"
    )


def refit_rows(record: RefitRecord) -> pd.DataFrame:
    """One row per refit model: trial, seed, epochs, validation loss, test NRMSE mean."""
    return pd.DataFrame(
        [
            {
                "trial": r.trial,
                "seed": r.seed,
                "epochs": r.epochs,
                "val_loss": r.val_loss,
                "test_nrmse_mean": r.test_nrmse_mean,
            }
            for r in record.runs
        ]
    )
