"""What an exported model is, without torch: its formats, its metadata check, the loaded model.

The formats (by suffix), the metadata's format name and version, and :class:`ExportedModel`,
the one interface every format loads to (:mod:`hpo_nowcast.onboard.runtime`). numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.models.files import read_metadata

FORMAT = "hpo-nowcast-export"
VERSION = 1
FORMATS = {"ckpt": ".safetensors", "export": ".pt2", "onnx": ".onnx"}
METADATA_KEY = "hpo_nowcast.json"  # where an export keeps its metadata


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


def check_metadata(path: Path, raw: str | None) -> dict[str, Any]:
    return read_metadata(path, raw, FORMAT, version=VERSION, kind="model")
