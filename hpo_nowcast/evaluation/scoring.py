"""Scoring a saved model on other records, without retraining: does it hold on a new sea?

Every window of every run of the other records is scored (there is no split: none of them
was trained on), scaled with the model's own scaler, next to the two baselines fitted as the
model was: the linear map tuned on the model's own training and validation windows, and
persistence.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.config import DataConfig
from hpo_nowcast.data.records import load_records
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data
from hpo_nowcast.errors import RecordError
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import linear_baseline, persistence
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.models.training import predict


@dataclass
class ScoreResult:
    """Test NRMSE per target variable on the other records (the last row: the mean)."""

    table: pd.DataFrame  # columns: model, linear, persistence
    windows: int
    runs: tuple[str, ...]
    linear: str  # the linear map's ridge(s)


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
    windows = WindowSet(
        [Segment(run.name, 0, run.values) for run in runs],
        scaler,
        inputs,
        targets,
        int(described["encoder_steps"]),
        int(described["decoder_steps"]),
    )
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
    }
    table = pd.DataFrame(
        {
            name: nrmse(truth, unscale(guess)) if guess is not None else np.nan
            for name, guess in guesses.items()
        },
        index=list(targets),
    )
    table.loc["mean"] = table.mean(axis=0)
    return ScoreResult(table, len(windows), tuple(r.name for r in runs), linear.describe())
