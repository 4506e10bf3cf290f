"""hpo-nowcast: Bayesian hyperparameter studies for recurrent seq2seq ship-motion nowcasting.

Data flows one way: records -> windows -> model -> training -> (studies, reports, export).
"""

from hpo_nowcast.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hpo_nowcast.config import (
    DataConfig,
    ModelConfig,
    RecordsConfig,
    RunConfig,
    SplitConfig,
    TrainingConfig,
    load_config,
)
from hpo_nowcast.errors import CheckpointError, ConfigError, NowcastError, RecordError
from hpo_nowcast.export import export_model, load_model
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.model import Seq2Seq
from hpo_nowcast.nowcaster import Forecast, Nowcaster
from hpo_nowcast.records import CausalResampler, Record, load_records, read_record
from hpo_nowcast.training import TrainResult, nrmse_table, train
from hpo_nowcast.windows import MinMaxScaler, PreparedData, prepare_data

__all__ = [
    "CausalResampler",
    "Checkpoint",
    "CheckpointError",
    "ConfigError",
    "DataConfig",
    "Forecast",
    "MinMaxScaler",
    "ModelConfig",
    "NowcastError",
    "Nowcaster",
    "PreparedData",
    "Record",
    "RecordError",
    "RecordsConfig",
    "RunConfig",
    "Seq2Seq",
    "SplitConfig",
    "TrainResult",
    "TrainingConfig",
    "export_model",
    "load_checkpoint",
    "load_config",
    "load_model",
    "load_records",
    "nrmse",
    "nrmse_table",
    "prepare_data",
    "read_record",
    "save_checkpoint",
    "train",
]

__version__ = "0.1.0"
