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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hpo_nowcast.checkpoint import Checkpoint, load_checkpoint
from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.model import Seq2Seq
from hpo_nowcast.runtime import (  # noqa: F401 (load_model, format_of: this module's API too)
    FORMAT,
    FORMATS,
    METADATA_KEY,
    VERSION,
    ExportedModel,
    check_metadata,
    format_of,
    load_model,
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
        "provenance": provenance,
    }


def export_model(
    checkpoint: Checkpoint, out: str | Path, provenance: dict[str, Any] | None = None
) -> Path:
    """Write ``checkpoint``'s model in the format its suffix names; returns the path."""
    from hpo_nowcast.checkpoint import save_checkpoint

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


@dataclass(frozen=True)
class StudyExport:
    """What :func:`export_study_model` returns."""

    path: Path
    trial: int
    params: dict
    taken: str  # which model of the trial, in words
    calibrated: bool  # whether the band's calibration from evaluate went with it


def export_study_model(
    study,
    paths,
    trial: int | None = None,
    seed: int | None = None,
    out: Path | None = None,
    kind: str | None = None,
    overwrite: bool = False,
    announce=print,
    max_latency_ms: float | None = None,
) -> StudyExport:
    """``hpo-nowcast export``: the study's final model (the best refit configuration's best
    seed, else the best trial), or the given ``trial`` and ``seed``, as one self-describing
    file of format ``kind`` (default: ``out``'s suffix, else our checkpoint); calibrated where
    ``evaluate`` calibrated exactly that model. Default ``out``: the study's ``exports/``.
    ``max_latency_ms``: the most accurate trial on the study's front whose nowcast's p99
    latency, measured here and now, is within it (:func:`pick_for_latency`)."""
    from hpo_nowcast.errors import NowcastError
    from hpo_nowcast.paths import calibrated_model, study_paths
    from hpo_nowcast.study_evaluation import final_trial, model_source

    if max_latency_ms is not None:
        if trial is not None:
            raise NowcastError("give --trial or --max-latency-ms, not both")
        chosen = pick_for_latency(study, max_latency_ms, announce=announce)
    else:
        chosen = final_trial(study, trial)
    source_path, taken = model_source(study, chosen, seed)
    if out is None:
        out = study_paths(study, paths).export(chosen.number, FORMATS[kind or "ckpt"], seed)
    if kind is not None and not out.name.endswith(FORMATS[kind]):
        out = out.with_name(out.name + FORMATS[kind])
    format_of(out)  # a clear error for an unknown suffix, before any work
    if out.exists() and not overwrite:
        raise NowcastError(f"{out}: exists; choose another --out or pass --overwrite")
    announce(f"exporting trial {chosen.number}: {taken}")
    source = calibrated_model(study, chosen.number)  # where evaluate recorded it
    if not (
        source is not None
        and source.is_file()
        and load_checkpoint(source).extra.get("source") == str(source_path)
    ):
        source = source_path
        announce(
            f"note: this model of trial {chosen.number} has not been evaluated, so it has no "
            f"band calibration; run: hpo-nowcast evaluate --study {study.study_name}"
        )
    checkpoint = load_checkpoint(source)
    provenance = {
        "study": study.study_name,
        "trial": chosen.number,
        "params": chosen.params,
        "val_loss": chosen.values[0],
        "source": str(source),
        "storage": paths.storage_url,
    }
    path = export_model(checkpoint, out, provenance)
    load_model(path)  # it loads on its own
    return StudyExport(path, chosen.number, chosen.params, taken, bool(checkpoint.calibration))


def pick_for_latency(study, max_latency_ms: float, announce=print):
    """The most accurate trial on ``study``'s front whose model (its refit model where there
    is one) runs one nowcast within ``max_latency_ms`` at the tail: its p99 latency, measured
    on this machine now with the runtime the nowcaster uses
    (:func:`hpo_nowcast.latency.measure_latency`), is at most the budget. An on-board budget
    has to hold for (nearly) every nowcast, not for the typical one, so the median is shown
    beside the p99 but does not decide."""
    from hpo_nowcast.errors import NowcastError
    from hpo_nowcast.front import CLEARLY_OVER, pareto_front, within_budget
    from hpo_nowcast.latency import measure_latency
    from hpo_nowcast.study_evaluation import model_source

    def measure(candidate) -> float:
        model = load_checkpoint(model_source(study, candidate)[0]).model
        timing = measure_latency(model)
        verdict = "within" if timing.p99_ms <= max_latency_ms else "over"
        announce(
            f"trial {candidate.number}: measured {timing.p99_ms:.2f} ms p99 "
            f"({timing.median_ms:.2f} ms median; {timing.runtime}, one thread, "
            f"{timing.repeats} runs): {verdict} {max_latency_ms:g} ms"
        )
        return timing.p99_ms

    front = pareto_front(study)
    if not front:
        raise NowcastError(f"study '{study.study_name}' has no complete trial yet")
    chosen, tried = within_budget(front, measure, max_latency_ms)
    if chosen is None:
        shown = ", ".join(
            f"{n}: "
            + (f"{ms:.2f} ms p99" if ms is not None else f"over {CLEARLY_OVER:g}x, unmeasured")
            for n, ms in tried
        )
        raise NowcastError(
            f"no trial on the front of '{study.study_name}' runs within {max_latency_ms:g} ms "
            f"p99 here ({shown})"
        )
    announce(
        f"took trial {chosen.number}: the most accurate with a p99 within {max_latency_ms:g} ms"
    )
    return chosen
