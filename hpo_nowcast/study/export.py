"""``hpo-nowcast export``: a study's final model as one file, and the model for a latency budget.

Which model of the study (:func:`hpo_nowcast.study.lookups.final_trial`), calibrated where
``evaluate`` calibrated it; the file itself is written by :mod:`hpo_nowcast.onboard.export`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.onboard.export import export_model
from hpo_nowcast.onboard.formats import FORMATS, format_of
from hpo_nowcast.onboard.runtime import load_model
from hpo_nowcast.paths import portable
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import calibrated_model, study_paths
from hpo_nowcast.study.front import CLEARLY_OVER, pareto_front, within_budget
from hpo_nowcast.study.lookups import final_trial, model_source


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
    store: ArtifactStore,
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
    if max_latency_ms is not None:
        if trial is not None:
            raise NowcastError("give --trial or --max-latency-ms, not both")
        chosen = pick_for_latency(study, store, max_latency_ms=max_latency_ms, announce=announce)
    else:
        chosen = final_trial(study, store, trial)
    source_path, taken = model_source(study, chosen, store, seed=seed)
    if out is None:
        out = study_paths(study, paths).export(chosen.number, FORMATS[kind or "ckpt"], seed)
    if kind is not None and not out.name.endswith(FORMATS[kind]):
        out = out.with_name(out.name + FORMATS[kind])
    format_of(out)  # a clear error for an unknown suffix, before any work
    if out.exists() and not overwrite:
        raise NowcastError(f"{out}: exists; choose another --out or pass --overwrite")
    announce(f"exporting trial {chosen.number}: {taken}")
    source = calibrated_model(study, chosen.number, store.root)  # where evaluate recorded it
    source = None if source is None else store.get(source)  # evaluated on another host
    names = (str(source_path), portable(source_path, store.root))
    if not (
        source is not None
        and source.is_file()
        and load_checkpoint(source).extra.get("source") in names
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


def pick_for_latency(study, store: ArtifactStore, max_latency_ms: float, announce=print):
    """The most accurate trial on ``study``'s front whose model (its refit model where there
    is one) runs one nowcast within ``max_latency_ms`` at the tail: its p99 latency, measured
    on this machine now with the runtime the nowcaster uses
    (:func:`hpo_nowcast.onboard.latency.measure_latency`), is at most the budget. An on-board budget
    has to hold for (nearly) every nowcast, not for the typical one, so the median is shown
    beside the p99 but does not decide."""
    from hpo_nowcast.onboard.latency import measure_latency  # torch and ONNX Runtime

    def measure(candidate) -> float:
        model = load_checkpoint(model_source(study, candidate, store)[0]).model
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
