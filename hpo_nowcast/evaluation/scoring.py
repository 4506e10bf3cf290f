"""Scoring a saved model on other records, without retraining: does it hold on a new sea?

Every window of every run of the other records is scored (there is no split: none of them
was trained on), scaled with the model's own scaler, next to the two baselines fitted as the
model was: the linear map tuned on the model's own training and validation windows, and
persistence; and, with 3 runs or more, the best a user could do with a linear map and these
records alone: each run predicted by a map fitted on the others (leave one run out).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.config import DataConfig
from hpo_nowcast.data.records import load_records
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data, scaled_lower_bound
from hpo_nowcast.errors import RecordError
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import LinearBaseline, linear_baseline, persistence
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.models.training import predict


@dataclass
class ScoreResult:
    """Test NRMSE per target variable on the other records (the last row: the mean)."""

    table: pd.DataFrame  # columns: model, linear, persistence, linear (these records)
    windows: int
    runs: tuple[str, ...]
    linear: str  # the linear map's ridge(s)
    records: list = dataclasses.field(default_factory=list)  # the runs scored, model rate

    def describe(self) -> str:
        """The table and what its columns are, in words (what ``score`` prints)."""
        from hpo_nowcast.tables import markdown_table

        lines = [
            f"{len(self.runs)} runs ({', '.join(self.runs)}), {self.windows} windows, every one "
            "scored; NRMSE, dropout off:",
            markdown_table(self.table, ".4f"),
            f"linear: the linear map fitted on the model's own training data, {self.linear}",
        ]
        if "linear (these records)" in self.table:
            lines.append("linear (these records): each run by a linear map fitted on the others")
        return "\n".join(lines)


def score_model(model_path: str | Path, records: DataConfig) -> ScoreResult:
    """Score the checkpoint at ``model_path`` on every window of the runs ``records`` names.

    Only where the runs come from is taken from ``records`` (its source, records, or
    surrogate seed and sea condition); the rate, windows and variables are the model's.
    """
    checkpoint = load_checkpoint(model_path)
    own = checkpoint.config.data
    described = checkpoint.data
    other = dataclasses.replace(
        own,
        source=records.source,
        records=records.records,
        surrogate_seed=records.surrogate_seed,
        condition=records.condition,
        variables=tuple(described["variables"]),
        inputs=tuple(described["inputs"]),
        targets=tuple(described["targets"]),
    )
    scaler = checkpoint.scaler
    runs = load_records(other)
    for run in runs:
        if set(run.variables) != set(scaler.variables):
            raise RecordError(
                f"{run.name}: variables {', '.join(run.variables)}; the model reads "
                f"{', '.join(scaler.variables)}"
            )
    runs = [run.select(scaler.variables) for run in runs]
    inputs, targets = tuple(described["inputs"]), tuple(described["targets"])
    steps = (int(described["encoder_steps"]), int(described["decoder_steps"]))

    def windows_of(chosen: list) -> WindowSet:
        return WindowSet(
            [Segment(r.name, 0, r.values) for r in chosen], scaler, inputs, targets, *steps
        )

    windows = windows_of(runs)
    if not len(windows):
        raise RecordError("the records are shorter than one window of the model")
    trained_on = prepare_data(own)  # the model's own data, for the baselines fitted as it was
    linear = linear_baseline(trained_on, checkpoint.config.baselines.linear_ridge)
    x, y = windows.tensors()
    unscale = scaler.subset(targets).inverse
    truth = unscale(y.numpy())
    guesses = {
        "model": predict(checkpoint.model, windows),
        "linear": linear.predict(x),
        "persistence": persistence(x, inputs, targets, decoder_steps=windows.decoder_steps),
        "linear (these records)": _linear_of_these_records(runs, windows_of, linear.ridge),
    }
    bound = scaled_lower_bound(described.get("lower_bounds", {}), targets, scaler)
    if bound is not None:  # the baselines are held to the model's bounds too
        guesses = {n: None if g is None else np.maximum(g, bound) for n, g in guesses.items()}
    table = pd.DataFrame(
        {
            name: nrmse(truth, unscale(guess)) if guess is not None else np.nan
            for name, guess in guesses.items()
        },
        index=list(targets),
    )
    table.loc["mean"] = table.mean(axis=0)
    if guesses["linear (these records)"] is None:
        table = table.drop(columns="linear (these records)")
    return ScoreResult(table, len(windows), tuple(r.name for r in runs), linear.describe(), runs)


def _linear_of_these_records(runs: list, windows_of, ridge: float | str) -> np.ndarray | None:
    """The best a user could do with a linear map and these records alone: every run's
    windows predicted by a map fitted on the other runs, its ridge tuned (as the model's was)
    on one of them, the next. None with fewer than 3 runs."""
    if len(runs) < 3:
        return None
    guesses = []
    for i, run in enumerate(runs):
        validation = runs[(i + 1) % len(runs)]
        train = [r for r in runs if r is not run and r is not validation]
        fold = LinearBaseline(ridge).fit(windows_of(train), windows_of([validation]))
        guesses.append(fold.predict(windows_of([run]).tensors()[0]))
    return np.concatenate(guesses)
