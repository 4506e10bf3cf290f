"""hpo-nowcast: Bayesian hyperparameter studies for recurrent seq2seq ship-motion nowcasting.

Data flows one way, and each stage is a subpackage that imports only the stages before it
(``tests/test_layout.py`` holds the direction): ``data`` (the surrogate, records, windows) ->
``models`` (the Seq2Seq, training, baselines, checkpoints) -> ``evaluation`` (MC-dropout
forecasts, the band, reports) -> ``onboard`` (export, runtime, the Nowcaster) -> ``study``
(studies, refit, evaluate and export a study, compare, reproduce). Every stage may use the
base modules ``errors``, ``config``, ``paths``, ``metrics`` and ``tables``; ``cli``,
``arguments`` and ``dashboard`` sit on top.

Names load lazily, each from its module on first use: ``from hpo_nowcast import Nowcaster``
with an ``.onnx`` model loads no torch, Lightning, Optuna or pandas.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Each public name and the module that defines it.
_WHERE = {
    "Checkpoint": "models.checkpoint",
    "load_checkpoint": "models.checkpoint",
    "save_checkpoint": "models.checkpoint",
    "DataConfig": "config",
    "ModelConfig": "config",
    "RecordsConfig": "config",
    "RunConfig": "config",
    "SplitConfig": "config",
    "TrainingConfig": "config",
    "load_config": "config",
    "CheckpointError": "errors",
    "ConfigError": "errors",
    "NowcastError": "errors",
    "RecordError": "errors",
    "export_model": "onboard.export",
    "load_model": "onboard.runtime",
    "nrmse": "metrics",
    "Seq2Seq": "models.model",
    "Forecast": "onboard.nowcaster",
    "Nowcaster": "onboard.nowcaster",
    "CausalResampler": "data.resampling",
    "Record": "data.records",
    "load_records": "data.records",
    "read_record": "data.records",
    "TrainResult": "models.training",
    "nrmse_table": "models.train_run",
    "train": "models.training",
    "MinMaxScaler": "data.scaling",
    "PreparedData": "data.windows",
    "prepare_data": "data.windows",
}

__all__ = sorted(_WHERE)
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'hpo_nowcast' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"hpo_nowcast.{_WHERE[name]}"), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])
