"""Running an exported model on board: loading it, its metadata, its realizations.

This is the deploy side of :mod:`hpo_nowcast.export`. It needs numpy, and ONNX Runtime for an
``.onnx`` model; torch, Lightning, Optuna and pandas are not imported for that format, so a
ship's computer that runs the nowcaster needs none of them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hpo_nowcast.errors import CheckpointError

FORMAT = "hpo-nowcast-export"
VERSION = 1
FORMATS = {"ckpt": ".safetensors", "export": ".pt2", "onnx": ".onnx"}
METADATA_KEY = "hpo_nowcast.json"  # where an export keeps its metadata
_KEY = "hpo_nowcast"  # our checkpoints' metadata key


def format_of(path: Path) -> str:
    for kind, suffix in FORMATS.items():
        if path.name.endswith(suffix):
            return kind
    raise CheckpointError(
        f"{path}: unknown model format (use {', '.join(FORMATS.values())} for {', '.join(FORMATS)})"
    )


@dataclass
class ExportedModel:
    """A loaded model of any format: its metadata and its ``run(x, masks)`` function."""

    path: Path
    kind: str
    metadata: dict[str, Any]
    _run: Any

    @property
    def mask_sizes(self) -> dict[str, int]:
        return self.metadata["mc_dropout"]["masks"]

    def run(self, x: np.ndarray, masks: dict[str, np.ndarray]) -> np.ndarray:
        """(S, T', K) scaled realizations for one scaled window x (1, T, D)."""
        return self._run(np.ascontiguousarray(x, np.float32), masks)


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
    from hpo_nowcast import export  # torch

    return export.load_checkpoint_model(path) if kind == "ckpt" else export.load_program(path)


def read_metadata(
    path: Path, raw: str | None, format_name: str, version: int, kind: str
) -> dict[str, Any]:
    """Our JSON metadata of a file, checked for format name and version."""
    if not raw:
        raise CheckpointError(f"{path}: not an hpo-nowcast {kind} (no {_KEY} metadata)")
    try:
        metadata = json.loads(raw)
    except json.JSONDecodeError:
        raise CheckpointError(f"{path}: damaged metadata (not valid JSON)") from None
    if metadata.get("format") != format_name:
        raise CheckpointError(f"{path}: not an hpo-nowcast {kind} (format mismatch)")
    if metadata.get("version") != version:
        raise CheckpointError(
            f"{path}: {kind} format version {metadata.get('version')!r}; this hpo-nowcast "
            f"reads version {version}"
        )
    return metadata


def check_metadata(path: Path, raw: str | None) -> dict[str, Any]:
    return read_metadata(path, raw, FORMAT, version=VERSION, kind="model")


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
