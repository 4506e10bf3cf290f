"""Self-describing checkpoints that load without unpickling anything.

One ``.safetensors`` file: the weights as tensors and, in its JSON header, our versioned
metadata (format name and version, the run config, the data description with the scaler,
variable names, rate and window lengths, and a SHA-256 of the weights). safetensors never
executes code on load; the digest catches a file whose weights were altered after writing.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from hpo_nowcast.config import RunConfig, config_from_dict
from hpo_nowcast.data.windows import MinMaxScaler
from hpo_nowcast.errors import CheckpointError, ConfigError
from hpo_nowcast.models.files import load_tensors, save_tensors
from hpo_nowcast.models.model import Seq2Seq

FORMAT = "hpo-nowcast-checkpoint"
VERSION = 1


@dataclass
class Checkpoint:
    """A rebuilt model with everything needed to use it on new data."""

    model: Seq2Seq
    config: RunConfig
    data: dict[str, Any]  # as PreparedData.describe(): variables, scaler, rate, windows
    extra: dict[str, Any]  # free-form results (metrics, training time, provenance)

    @property
    def scaler(self) -> MinMaxScaler:
        return MinMaxScaler.from_dict(self.data["scaler"])

    @property
    def calibration(self) -> dict[str, Any] | None:
        """The band's variance scale (``hpo-nowcast evaluate`` writes it), or None."""
        return self.extra.get("calibration")


def save_checkpoint(
    path: str | Path,
    model: Seq2Seq,
    config: RunConfig,
    data: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the model and its metadata atomically to ``path`` (a .safetensors file)."""
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    metadata = {
        "format": FORMAT,
        "version": VERSION,
        "config": config.to_dict(),
        "data": data,
        "extra": {**_linear_ridges(model), **(extra or {})},
        "weights_sha256": _digest(tensors),
    }
    return save_tensors(path, tensors, metadata)


def _linear_ridges(model: Seq2Seq) -> dict[str, Any]:
    """The ridge(s) a hybrid's linear part was started from (chosen on validation)."""
    ridges, guard = getattr(model, "linear_ridges", None), getattr(model, "guard", None)
    return {
        **({} if ridges is None else {"skip_ridges": list(ridges)}),
        **({} if guard is None else {"guard": guard}),  # training.fit_residual_gain's report
        **({} if model.safety is None else {"safety": model.safety.spec}),  # models/safety.py
    }


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Rebuild a model from a checkpoint; a foreign or altered file is a CheckpointError."""
    path = Path(path)
    tensors, metadata = load_tensors(path, FORMAT, version=VERSION, kind="checkpoint")
    if metadata.get("weights_sha256") != _digest(tensors):
        raise CheckpointError(
            f"{path}: the weights do not match their recorded digest (tampered or corrupted)"
        )
    try:
        config = config_from_dict(metadata["config"], source=str(path))
        data = metadata["data"]
        model = Seq2Seq(
            len(data["inputs"]),
            len(data["targets"]),
            data["encoder_steps"],
            data["decoder_steps"],
            config.model,
        )
        model.load_state_dict(tensors)
    except (KeyError, TypeError, RuntimeError, ConfigError) as error:
        raise CheckpointError(f"{path}: inconsistent checkpoint ({error})") from None
    model.eval()
    extra = metadata.get("extra", {})
    if "guard" in extra:
        model.guard = extra["guard"]  # so that saving the model again keeps its report
    try:
        model.set_safety(extra.get("safety"))
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: inconsistent safety ({error})") from None
    return Checkpoint(model, config, data, extra)


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for key in sorted(tensors):
        tensor = tensors[key].contiguous()
        digest.update(key.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()
