"""Our ``.safetensors`` files: tensors plus versioned JSON metadata, read and written one way.

Checkpoints (:mod:`hpo_nowcast.models.checkpoint`) and paused trainings
(:mod:`hpo_nowcast.models.training_state`) are both one ``.safetensors`` file: the tensors,
and in its header, under one key, our JSON metadata with a format name and version. Writing
is atomic; reading never unpickles, and a foreign, damaged or newer file is a
:class:`CheckpointError` that names it. :func:`read_metadata` is the check every format of
ours shares, the exports' too (:mod:`hpo_nowcast.onboard.formats`); it needs neither torch
nor safetensors, so the on-board path imports it freely.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.paths import replace_atomically

METADATA_KEY = "hpo_nowcast"  # the header entry that holds our metadata


def save_tensors(path: str | Path, tensors: dict[str, Any], metadata: dict[str, Any]) -> Path:
    """Write ``tensors`` (torch tensors by name) and ``metadata`` atomically to ``path``."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    encoded = {METADATA_KEY: json.dumps(metadata)}
    return replace_atomically(path, lambda temporary: save_file(tensors, str(temporary), encoded))


def load_tensors(
    path: str | Path, format_name: str, version: int, kind: str
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The tensors and checked metadata of a file :func:`save_tensors` wrote as
    ``format_name`` ``version``; ``kind`` names the file in errors ("checkpoint")."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such {kind} file")
    try:
        with safe_open(str(path), framework="pt") as handle:
            header = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(
            f"{path}: not an hpo-nowcast {kind} (not a safetensors file: {error})"
        ) from None
    raw = header.get(METADATA_KEY)
    return tensors, read_metadata(path, raw, format_name, version=version, kind=kind)


def read_metadata(
    path: Path, raw: str | None, format_name: str, version: int, kind: str
) -> dict[str, Any]:
    """Our JSON metadata of a file, checked for format name and version."""
    if not raw:
        raise CheckpointError(f"{path}: not an hpo-nowcast {kind} (no {METADATA_KEY} metadata)")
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


def encode_array(values: Any) -> dict[str, Any]:
    """A float64 array as JSON, exactly: its shape and its bytes in base64 (the safety's
    novelty whitening reaches 1e8 and must round-trip to the bit)."""
    import base64

    import numpy as np

    array = np.ascontiguousarray(values, dtype="<f8")
    return {"shape": list(array.shape), "float64": base64.b64encode(array.tobytes()).decode()}


def decode_array(encoded: dict[str, Any]) -> Any:
    """The array :func:`encode_array` wrote (numpy float64)."""
    import base64

    import numpy as np

    raw = base64.b64decode(encoded["float64"])
    return np.frombuffer(raw, dtype="<f8").reshape(encoded["shape"]).copy()
