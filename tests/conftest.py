"""Shared fixtures: tiny synthetic runs and configs that make every test run in seconds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.records import Record

SHARED = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared"
HAKUSAN = SHARED / "data" / "hakusan.csv"


def make_runs(
    n_runs: int = 3, samples: int = 400, rate_hz: float = 10.0, seed: int = 0
) -> list[Record]:
    """Runs of three variables: two coupled oscillations and a clipped (wet/dry) channel."""
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(n_runs):
        t = np.arange(samples) / rate_hz
        phase = rng.uniform(0, 2 * np.pi, 3)
        a = np.sin(0.9 * t + phase[0]) + 0.5 * np.sin(2.1 * t + phase[1])
        b = 0.8 * np.sin(0.9 * t + phase[0] - 0.7) + 0.05 * rng.standard_normal(samples)
        c = np.maximum(0.0, a - 0.8)
        runs.append(Record(f"run{i + 1}", rate_hz, ("a", "b", "c"), np.column_stack([a, b, c])))
    return runs


@pytest.fixture
def runs() -> list[Record]:
    return make_runs()


@pytest.fixture
def tiny_config() -> RunConfig:
    torch.manual_seed(0)
    return RunConfig(
        data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
        model=ModelConfig(cell="gru", hidden_units=8, dropout=0.1),
        training=TrainingConfig(batch_size=64, max_epochs=3, patience=5, threads=1),
    )


@pytest.fixture(autouse=True)
def runs_root_under_the_working_directory(monkeypatch):
    """Tests find their runs under the folder they run in; a user's HPO_NOWCAST_RUNS would
    move them (see hpo_nowcast.paths)."""
    monkeypatch.delenv("HPO_NOWCAST_RUNS", raising=False)
