"""A paused training: what a rung of the grid's ladder needs to continue where the last stopped.

A model checkpoint (:mod:`hpo_nowcast.models.checkpoint`) holds the best weights only, which is what
refit, evaluate and export want. Continuing a training needs more: the weights of its last
epoch, Adam's moment estimates and step count, the early-stopping counter, the best epoch so
far with its weights, and the random streams (dropout's and the training shuffle's). With all
of them, training E epochs, pausing and training E' more gives the very run of E + E' epochs
(tests/test_ladder.py checks it to the bit on the CPU).

One ``.safetensors`` file, written atomically: the tensors, and our versioned metadata as
JSON in its header. Nothing is unpickled on load.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.models.files import load_tensors, save_tensors

_logger = logging.getLogger(__name__)

FORMAT = "hpo-nowcast-training-state"
VERSION = 1


@dataclass
class TrainingState:
    """Everything a paused training continues from (epochs are counted from its start)."""

    weights: dict[str, torch.Tensor]  # the model after its last epoch
    best_weights: dict[str, torch.Tensor]  # the model after its best validation epoch
    optimizer: dict[str, Any]  # Adam's state_dict: per-parameter moments and step
    epochs: int  # epochs trained so far
    best_loss: float  # the best validation loss so far
    best_epoch: int  # its epoch (0-based)
    wait_count: int  # epochs since the early-stopping monitor last improved
    stopped: bool  # early stopping ended the training: there is nothing to continue
    random: dict[str, torch.Tensor]  # the random streams' states (random_states)
    linear_ridges: list[float] | None = None  # a hybrid's ridges (checkpoint metadata)
    seconds: float = 0.0  # wall-clock training seconds so far, over the calls that continued it
    cpu_seconds: float = 0.0  # CPU seconds (all threads) so far, over the same calls
    identity: str | None = None  # the training it belongs to (training.training_identity)


def save_training_state(path: str | Path, state: TrainingState) -> Path:
    """Write ``state`` atomically to ``path`` (a .safetensors file)."""
    tensors = {f"weights.{k}": v for k, v in state.weights.items()}
    tensors.update({f"best.{k}": v for k, v in state.best_weights.items()})
    tensors.update({f"random.{k}": v for k, v in state.random.items()})
    moments = state.optimizer["state"]
    for index, values in moments.items():
        tensors.update({f"optimizer.{index}.{k}": v for k, v in values.items()})
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    metadata = {
        "format": FORMAT,
        "version": VERSION,
        "param_groups": state.optimizer["param_groups"],
        "epochs": state.epochs,
        "best_loss": state.best_loss,
        "best_epoch": state.best_epoch,
        "wait_count": state.wait_count,
        "stopped": state.stopped,
        "linear_ridges": state.linear_ridges,
        "seconds": state.seconds,
        "cpu_seconds": state.cpu_seconds,
        "identity": state.identity,
    }
    return save_tensors(path, tensors, metadata)


def load_training_state(path: str | Path, identity: str | None = None) -> TrainingState:
    """Read a state that :func:`save_training_state` wrote; else a CheckpointError.

    ``identity``: the training about to continue it (``training.training_identity``); a state
    saved by another training (other model or training settings, other data) is refused, one
    saved before states carried their identity is taken as it is, with a line saying so."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such training state (deleted, or never written)")
    tensors, metadata = load_tensors(path, FORMAT, version=VERSION, kind="training state")
    parts: dict[str, dict[str, torch.Tensor]] = {"weights": {}, "best": {}, "random": {}}
    moments: dict[int, dict[str, torch.Tensor]] = {}
    for key, tensor in tensors.items():
        part, name = key.split(".", 1)
        if part == "optimizer":
            index, name = name.split(".", 1)
            moments.setdefault(int(index), {})[name] = tensor
        else:
            parts[part][name] = tensor
    state = TrainingState(
        weights=parts["weights"],
        best_weights=parts["best"],
        optimizer={"state": moments, "param_groups": metadata["param_groups"]},
        epochs=metadata["epochs"],
        best_loss=float(metadata["best_loss"]),
        best_epoch=metadata["best_epoch"],
        wait_count=metadata["wait_count"],
        stopped=metadata["stopped"],
        random=parts["random"],
        linear_ridges=metadata["linear_ridges"],
        seconds=float(metadata.get("seconds", 0.0)),  # absent from states written before
        cpu_seconds=float(metadata.get("cpu_seconds", 0.0)),
        identity=metadata.get("identity"),
    )
    if identity is not None and state.identity is None:
        _logger.info("%s: saved before training states carried their identity; continued", path)
    elif identity is not None and state.identity != identity:
        raise CheckpointError(
            f"{path}: saved by another training than the one that would continue it (other "
            "model or training settings, or other data); delete it to start that training over"
        )
    return state


def training_identity(config: RunConfig, data: PreparedData) -> str:
    """What a paused training may only be continued under: the model and training settings
    (not ``max_epochs``, which a ladder's rung raises, nor threads or the accelerator) and a
    digest of the training and validation windows."""
    sections = config.to_dict()
    training = {
        k: v
        for k, v in sections["training"].items()
        if k not in ("max_epochs", "threads", "accelerator")
    }
    digest = hashlib.sha256()
    for name in ("train", "validation"):
        windows = data.part(name)
        for tensor in (windows.series_in, windows.series_out, windows.starts):
            digest.update(tensor.numpy().tobytes())
    payload = {"model": sections["model"], "training": training, "windows": digest.hexdigest()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def random_states(shuffle: torch.Generator) -> dict[str, torch.Tensor]:
    """The random streams a training draws from now: torch's CPU stream (dropout, the data
    loaders' seeds), the training shuffle's, and CUDA's where it runs on a GPU."""
    states = {"cpu": torch.get_rng_state(), "shuffle": shuffle.get_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state()
    return states


def restore_random_states(states: dict[str, torch.Tensor], shuffle: torch.Generator) -> None:
    torch.set_rng_state(states["cpu"])
    shuffle.set_state(states["shuffle"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state(states["cuda"])
