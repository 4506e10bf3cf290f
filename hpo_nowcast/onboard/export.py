"""Exported models that run without the study, its storage or this package's training code.

Three formats, chosen by the file's suffix:

- ``.safetensors`` (``ckpt``): our checkpoint (weights and JSON metadata); rebuilt as the
  eager :class:`Seq2Seq`.
- ``.pt2`` (``export``): a ``torch.export`` program with the metadata as an extra file.
- ``.onnx``: an ONNX graph run by ONNX Runtime, the metadata in the model's metadata props.

What is exported is one function, ``(x, *masks) -> realizations``: ``x`` is one scaled window
(1, T, D) and each mask (S, n) holds the inverted-dropout mask of one site for S realizations
(:meth:`Seq2Seq.mask_shapes`); it returns (S, T', K). Masks of ones give the deterministic
forecast, so one graph serves both, and a test can pass the same masks to every format.

The metadata (format name and version, run config, variables, scaler, rate, window lengths,
MC-dropout settings, the band's calibration, the study and trial) is JSON. Loading never
unpickles: safetensors for our checkpoints; for ``.pt2``, ``torch.export.load`` unpickles
tensors an archive marks ``use_pickle`` and falls back to an unrestricted unpickler when its
weights-only load of the sample inputs fails, so both are refused before or while loading
(:func:`_refuse_pickled_payloads`, :func:`_strict_torch_artifacts`); ONNX is protobuf.
"""

from __future__ import annotations

import contextlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.models.checkpoint import Checkpoint, load_checkpoint
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.onboard.formats import (
    FORMAT,
    METADATA_KEY,
    VERSION,
    ExportedModel,
    check_metadata,
    format_of,
)

_EXTRA = METADATA_KEY
DEFAULT_SAMPLES = 200


class MonteCarloProgram(nn.Module):
    """The exported function: one window and explicit masks to (S, T', K) realizations."""

    def __init__(self, model: Seq2Seq) -> None:
        super().__init__()
        self.model = model.eval()
        self.mask_names = list(model.mask_shapes(1))
        self.eval()

    def forward(self, x: torch.Tensor, *masks: torch.Tensor) -> torch.Tensor:
        samples = masks[0].shape[0] // x.shape[0]
        out = self.model.sample(x, samples, masks=dict(zip(self.mask_names, masks, strict=True)))
        return out[:, 0]  # one window: (S, T', K)


def export_metadata(checkpoint: Checkpoint, provenance: dict[str, Any]) -> dict[str, Any]:
    """Everything a nowcaster needs besides the weights, as JSON-ready values."""
    model = checkpoint.model
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": checkpoint.config.to_dict(),
        "data": checkpoint.data,
        "mc_dropout": {
            "dropout": model.config.dropout,
            "samples": int(checkpoint.extra.get("mc_samples", DEFAULT_SAMPLES)),
            "masks": {name: shape[1] for name, shape in model.mask_shapes(1).items()},
        },
        "calibration": checkpoint.calibration,
        "safety": None if model.safety is None else model.safety.spec,
        "provenance": provenance,
    }


def export_model(
    checkpoint: Checkpoint, out: str | Path, provenance: dict[str, Any] | None = None
) -> Path:
    """Write ``checkpoint``'s model in the format its suffix names; returns the path."""
    from hpo_nowcast.models.checkpoint import save_checkpoint

    out = Path(out)
    kind = format_of(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    metadata = export_metadata(checkpoint, provenance or {})
    if kind == "ckpt":
        extra = {**checkpoint.extra, "provenance": metadata["provenance"]}
        return save_checkpoint(
            out, checkpoint.model, checkpoint.config, data=checkpoint.data, extra=extra
        )
    program = MonteCarloProgram(checkpoint.model)
    example = example_inputs(checkpoint.model, samples=4)
    samples = torch.export.Dim("samples", min=2, max=65536)
    dynamic = {"x": {}, "masks": tuple({0: samples} for _ in program.mask_names)}
    if kind == "export":
        exported = torch.export.export(program, example, dynamic_shapes=dynamic, strict=False)
        torch.export.save(exported, out, extra_files={_EXTRA: json.dumps(metadata)})
        return out
    import onnx

    with torch.no_grad():
        onnx_program = torch.onnx.export(
            program,
            example,
            dynamo=True,
            dynamic_shapes=dynamic,
            input_names=["x", *program.mask_names],
            output_names=["realizations"],
            optimize=True,
            verbose=False,
        )
    proto = onnx_program.model_proto
    entry = proto.metadata_props.add()
    entry.key, entry.value = _EXTRA, json.dumps(metadata)
    onnx.save(proto, str(out))
    return out


def example_inputs(model: Seq2Seq, samples: int) -> tuple[torch.Tensor, ...]:
    x = torch.zeros(1, model.encoder_steps, model.input_size)
    masks = model.draw_masks(samples, torch.Generator().manual_seed(0))
    return (x, *masks.values())


def load_checkpoint_model(path: Path) -> ExportedModel:
    """Our ``.safetensors`` checkpoint, run as the eager model."""
    checkpoint = load_checkpoint(path)
    metadata = export_metadata(checkpoint, checkpoint.extra.get("provenance", {}))
    return ExportedModel(path, "ckpt", metadata, _eager_runner(checkpoint.model))


def _eager_runner(model: Seq2Seq):
    program = MonteCarloProgram(model)

    @torch.no_grad()
    def run(x: np.ndarray, masks: dict[str, np.ndarray]) -> np.ndarray:
        tensors = [torch.from_numpy(masks[name]) for name in program.mask_names]
        return program(torch.from_numpy(x), *tensors).numpy()

    return run


@contextlib.contextmanager
def _strict_torch_artifacts():
    """Refuse ``torch.export.load``'s fallback to an unrestricted unpickler."""
    from torch._export.serde import serialize

    original = serialize.deserialize_torch_artifact

    def strict(serialized):
        if isinstance(serialized, dict | tuple) or len(serialized) == 0:
            return original(serialized)
        import io

        artifact = torch.load(io.BytesIO(serialized), weights_only=True)  # raises if unsafe
        if not isinstance(artifact, dict | tuple):
            raise CheckpointError("unexpected object in the exported program's weights")
        return artifact

    serialize.deserialize_torch_artifact = strict
    try:
        yield
    finally:
        serialize.deserialize_torch_artifact = original


def _refuse_pickled_payloads(path: Path) -> None:
    """Weights or constants marked ``use_pickle`` would be loaded with an unrestricted
    unpickler by ``torch.export.load``; we write none, so a file with any is refused."""

    def pickled(node) -> bool:
        if isinstance(node, dict):
            return node.get("use_pickle") is True or any(pickled(v) for v in node.values())
        return isinstance(node, list) and any(pickled(v) for v in node)

    with zipfile.ZipFile(path) as archive:
        for name in archive.namelist():
            if name.endswith("_config.json") and "/data/" in name:
                try:
                    config = json.loads(archive.read(name))
                except json.JSONDecodeError:
                    raise CheckpointError(f"{path}: damaged archive ({name})") from None
                if pickled(config):
                    raise CheckpointError(
                        f"{path}: {name} asks for pickled tensors, which could run code on "
                        "load; refused (hpo-nowcast never writes them)"
                    )


def load_program(path: Path) -> ExportedModel:
    """A ``.pt2`` program, its pickled payloads refused."""
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a torch.export program (not a zip archive)")
    _refuse_pickled_payloads(path)
    extra = {_EXTRA: ""}
    try:
        with _strict_torch_artifacts():
            exported = torch.export.load(path, extra_files=extra)
    except CheckpointError:
        raise
    except Exception as error:  # torch raises many types for a damaged archive
        raise CheckpointError(f"{path}: cannot load the exported program ({error})") from None
    metadata = check_metadata(path, extra[_EXTRA])
    module = exported.module()
    names = list(metadata["mc_dropout"]["masks"])

    @torch.no_grad()
    def run(x: np.ndarray, masks: dict[str, np.ndarray]) -> np.ndarray:
        return module(torch.from_numpy(x), *(torch.from_numpy(masks[n]) for n in names)).numpy()

    return ExportedModel(path, "export", metadata, run)
