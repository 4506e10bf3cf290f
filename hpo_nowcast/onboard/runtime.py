"""Running an exported model on board: loading it, its metadata, its realizations.

This is the deploy side of :mod:`hpo_nowcast.onboard.export`. It needs numpy, and ONNX Runtime
for an ``.onnx`` model; torch, Lightning, Optuna and pandas are not imported for that format,
so a ship's computer that runs the nowcaster needs none of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.onboard.formats import (
    METADATA_KEY,
    ExportedModel,
    check_metadata,
    format_of,
)


def load_model(path: str | Path, threads: int | None = None) -> ExportedModel:
    """Load an exported model of any format; a foreign or damaged file is a CheckpointError.

    An ``.onnx`` file loads with numpy and ONNX Runtime alone; torch is imported only for
    the formats that need it (``.safetensors``, ``.pt2``)."""
    path = Path(path)
    kind = format_of(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such model file")
    if kind == "onnx":
        return _load_onnx(path, threads)
    from hpo_nowcast.onboard import export  # torch

    if threads:
        import torch

        torch.set_num_threads(threads)
    return export.load_checkpoint_model(path) if kind == "ckpt" else export.load_program(path)


def _load_onnx(path: Path, threads: int | None) -> ExportedModel:
    try:
        import onnxruntime
    except ImportError:
        raise CheckpointError(
            "onnxruntime is not installed: pip install -c constraints.txt -e '.[onnx]'"
        ) from None
    options = onnxruntime.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    try:
        session = onnxruntime.InferenceSession(
            str(path), options, providers=["CPUExecutionProvider"]
        )
    except Exception as error:  # onnxruntime raises its own types for a bad file
        raise CheckpointError(f"{path}: not a valid ONNX model ({error})") from None
    metadata = check_metadata(path, session.get_modelmeta().custom_metadata_map.get(METADATA_KEY))
    names = list(metadata["mc_dropout"]["masks"])

    def run(x: np.ndarray, masks: dict[str, np.ndarray]) -> np.ndarray:
        feeds = {"x": x, **{n: np.ascontiguousarray(masks[n], np.float32) for n in names}}
        return session.run(["realizations"], feeds)[0]

    return ExportedModel(path, "onnx", metadata, run)
