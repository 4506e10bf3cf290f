"""Shared fixtures: tiny synthetic runs, configs and prepared data that make every test run in
seconds (the helpers they are built from are in ``helpers.py``)."""

from __future__ import annotations

import pytest
import torch
from helpers import make_runs

from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.data.records import Record
from hpo_nowcast.data.windows import PreparedData, prepare_data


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


@pytest.fixture
def data(runs, tiny_config) -> PreparedData:
    """The tiny runs prepared as ``tiny_config`` windows and splits them."""
    return prepare_data(tiny_config.data, runs)
