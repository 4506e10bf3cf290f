"""hpo-nowcast: Bayesian hyperparameter studies for recurrent seq2seq ship-motion nowcasting.

Data flows one way: records -> windows -> model -> training -> (studies, reports, export).

Names load lazily, each from its module on first use: ``from hpo_nowcast import Nowcaster``
with an ``.onnx`` model loads no torch, Lightning, Optuna or pandas.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Each public name and the module that defines it.
_WHERE = {
    "Checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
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
    "export_model": "export",
    "load_model": "runtime",
    "nrmse": "metrics",
    "Seq2Seq": "model",
    "Forecast": "nowcaster",
    "Nowcaster": "nowcaster",
    "CausalResampler": "resampling",
    "Record": "records",
    "load_records": "records",
    "read_record": "records",
    "TrainResult": "training",
    "nrmse_table": "training",
    "train": "training",
    "MinMaxScaler": "scaling",
    "PreparedData": "windows",
    "prepare_data": "windows",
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
