"""One study, planned then opened: its name, config, definition, budget, seed and storage.

``plan_study`` turns the command line into a frozen :class:`StudyPlan`; ``open_study``
creates or resumes the study on its storage, and ``connect_study`` is how every process
of it (the first, a worker, a command that joins later) gets its sampler and pruner.

A study records a fingerprint of its data, model and training config, study definition and
budget, and refuses to resume when any of them changed: its trials would not be comparable.
What changes no trial's result is left out: where the records lie (their content counts),
the torch thread count, how many checkpoints are kept, the baselines' settings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import secrets
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.models.baselines import linear_baseline, persistence
from hpo_nowcast.onboard.latency import CostModel, cost_model
from hpo_nowcast.paths import COST_MODEL_FILE, RunPaths, StudyPaths
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import (
    BASELINES,
    BUDGET,
    COST_MODEL,
    DEFINITION,
    FINGERPRINT,
    JOINED,
    LADDER,
    RUN_FOLDER,
    SAMPLER,
    SCHEMA,
    SCHEMA_KEY,
    record,
)
from hpo_nowcast.study.definitions import (
    BUDGETS,
    REFIT_BUDGET,
    Budget,
    StudyDefinition,
    definition_file,
    load_study_definition,
    make_pruner,
    make_sampler,
)
from hpo_nowcast.study.storage import open_storage

_logger = logging.getLogger(__name__)

DEFAULT_TRIALS = 24

DEFAULT_SPACES = {  # packaged study definitions, by name (search.packaged_definitions)
    "grid": "paper-grid",
    # the main job: the hybrid, never worse than the tuned map, searched at the quick budget,
    # its best 3 trained again at refit's budget (the final rung)
    "tpe": "hybrid-rung-space",
    "gp": "hybrid-rung-space",
    "random": "hybrid-rung-space",
    "nsga2": "wide-latency",
}

_READING = ("delimiter", "decimal", "skip_rows", "time_format", "limits")  # records' dialect

_TRIAL_SECTIONS = ("data", "model", "training")  # the config a trial's result depends on


@dataclass(frozen=True)
class StudyPlan:
    """Everything one study run needs."""

    name: str
    config: RunConfig
    definition: StudyDefinition
    sampler: str
    budget: Budget
    seed: int
    storage_url: str
    folder: Path  # the study's run folder: checkpoints, refit, report (paths.StudyPaths)
    space: Path | None = None  # the study definition's file, where it came from one
    max_latency_ms: float | None = None  # two objectives: prune a trial over it before training
    cost_model_file: Path | None = None  # this machine's latency cost model (paths.RunPaths)
    store: ArtifactStore | None = None  # where each trial's checkpoint goes, for every host
    final_budget: Budget | None = None  # the final rung's (None: refit's, REFIT_BUDGET)

    def __post_init__(self) -> None:
        if self.store is None and self.folder is not None:  # that of the folder's runs root
            object.__setattr__(self, "store", ArtifactStore.of(RunPaths(self.paths.folder.parent)))

    def describe(self) -> str:
        """The budget each trial trains at, in numbers (and the final rung's, if any)."""
        if not self.definition.final_rung:
            return self.budget.describe()
        return (
            f"{self.budget.describe()}; then the best {self.definition.final_rung} "
            f"configurations again, as the final rung, at {self.final_rung_budget.describe()}"
        )

    @property
    def final_rung_budget(self) -> Budget:
        """The budget a final rung's trials train at (:mod:`hpo_nowcast.study.final_rung`)."""
        return self.final_budget or BUDGETS[REFIT_BUDGET]

    @property
    def paths(self) -> StudyPaths:
        return StudyPaths(Path(self.folder).absolute())

    def fingerprint(self, data: PreparedData) -> str:
        """A hash of what makes trials comparable (not of how many trials are asked for)."""
        digest = hashlib.sha256()
        for name in ("train", "validation", "test"):
            windows = data.part(name)
            for tensor in (windows.series_in, windows.series_out, windows.starts):
                digest.update(tensor.numpy().tobytes())
        # Only what a trial's result depends on: the same records reached by another path
        # (the digest covers their content), another thread count, other kept checkpoints
        # or other baselines give the same trials.
        config = {k: v for k, v in self.config.to_dict().items() if k in _TRIAL_SECTIONS}
        if config["data"]["records"] is not None:
            # How the files are read: the windows' digest covers what it changes.
            for key in ("files", "folder", *_READING):
                config["data"]["records"].pop(key, None)
        del config["training"]["threads"]
        del config["training"]["accelerator"]  # where it runs, not what it computes
        definition = self.definition.to_dict()
        del definition["keep_best"]
        if not self.definition.multi_objective:
            del definition["objectives"]  # one-objective studies hash as before objectives
        if not self.definition.final_rung:
            del definition["final_rung"]  # and those without a final rung as before it
        payload = {
            "data": digest.hexdigest(),
            "config": config,
            "definition": definition,
            "sampler": self.sampler,
            "budget": self.budget.fingerprint(),
        }
        if self.definition.final_rung:
            payload["final_budget"] = self.final_rung_budget.fingerprint()
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def study_name(
    cell: str, sampler: str, budget: str, seed: int = 0, space: str = "", data: str = ""
) -> str:
    """``<cell>-<sampler>-<budget>``, then ``-<space>``, ``-<data>`` and ``-seed<S>`` where
    not default (``data``: the run config's name, where one was given)."""
    return (
        f"{cell}-{sampler}-{budget}"
        + (f"-{space}" if space else "")
        + (f"-{data}" if data else "")
        + (f"-seed{seed}" if seed else "")
    )


def default_study_name(cell: str, sampler: str, budget: str = "quick", data: str = "") -> str:
    """The name ``hpo-nowcast study --cell CELL --sampler SAMPLER`` gives its study (the
    sampler's default space): what a script that follows the README refers to."""
    space = space_label_of(definition_file(DEFAULT_SPACES[sampler]))
    return study_name(cell, sampler, budget, space=space, data=data)


def space_label_of(space: Path) -> str:
    """How a default study name tells a space that is not the paper's: ``wide-space.yaml``
    gives ``wide``; the paper's own definitions give nothing."""
    label = space.stem.removesuffix("-space").removesuffix("-grid")
    return "" if label == "paper" else label


def plan_study(
    config: RunConfig,
    cell: str,
    sampler: str,
    budget: str | Budget,
    seed: int = 0,
    space: str | Path | None = None,
    paths: RunPaths | None = None,
    name: str | None = None,
    space_label: str = "",
    data_label: str = "",
    max_latency_ms: float | None = None,
    store: ArtifactStore | None = None,
) -> StudyPlan:
    """The plan of one study as the command line describes it, with our defaults filled in.

    The grid trains the paper's model exactly (no linear skip). The study's training seed and
    its sampler's seed are both ``seed``. ``space``: a packaged definition's name or a YAML
    path (default: the paper's, for the sampler). ``paths`` (default: the runs root of
    :func:`hpo_nowcast.paths.runs_root`) gives the storage and the study's folder,
    ``<runs root>/<name>``.
    """
    config = config.replace("model", cell=cell)
    if sampler == "grid":
        config = config.replace("model", skip="none")  # the paper's model, exactly
    plan_budget = budget if isinstance(budget, Budget) else BUDGETS[budget]
    budget = plan_budget.name
    if plan_budget.ladder is not None and sampler != "grid":
        raise ConfigError(f"budget {budget}: rungs of the grid's points; use --sampler grid")
    config = plan_budget.apply(config).replace("training", seed=seed)
    space = definition_file(space or DEFAULT_SPACES[sampler])
    definition = load_study_definition(space)
    if sampler == "grid" and definition.sampler != "grid":
        raise ConfigError(f"{space}: not a grid definition (sampler: {definition.sampler})")
    definition = dataclasses.replace(definition, sampler=sampler)
    if definition.final_rung and sampler == "grid":
        raise ConfigError(f"{space}: final_rung is for sampled studies (the grid: paper-ladder)")
    if max_latency_ms is not None and not definition.multi_objective:
        raise ConfigError(
            f"{space}: --max-latency-ms needs a study with the latency objective "
            "(objectives: [val_loss, latency], e.g. --space wide-latency)"
        )
    name = name or study_name(
        cell,
        sampler,
        budget,
        seed=seed,
        space=space_label or space_label_of(space),
        data=data_label,
    )
    paths = paths or RunPaths.resolve()
    return StudyPlan(
        name,
        config,
        definition,
        sampler,
        plan_budget,
        seed,
        paths.create_storage(),
        paths.study(name).folder,
        space,
        max_latency_ms=max_latency_ms,
        cost_model_file=paths.cost_model,
        store=store or ArtifactStore.of(paths),
    )


def open_study(plan: StudyPlan, data: PreparedData) -> optuna.Study:
    """Create or resume the study; refuse to resume one whose fingerprint differs."""
    study = connect_study(plan, worker=0, create=True)
    recorded = study.user_attrs.get(FINGERPRINT)
    fingerprint = plan.fingerprint(data)
    if BASELINES not in study.user_attrs:
        study.set_user_attr(BASELINES, baseline_objectives(data, plan.config))
    if recorded is None:
        study.set_user_attr(SCHEMA_KEY, SCHEMA)
        study.set_user_attr(FINGERPRINT, fingerprint)
        study.set_user_attr(SAMPLER, plan.sampler)
        study.set_user_attr(BUDGET, plan.budget.name)
        study.set_user_attr(DEFINITION, plan.definition.to_dict())
        if plan.budget.ladder is not None:
            study.set_user_attr(LADDER, dataclasses.asdict(plan.budget.ladder))
        if plan.definition.multi_objective:
            study.set_metric_names(["val_loss", "latency_ms"])
            study.set_user_attr(COST_MODEL, _cost_model(plan, data).to_dict())
    elif recorded != fingerprint:
        raise ConfigError(
            f"study '{plan.name}' was run with other data, model config, study definition or "
            "budget; its trials would not be comparable. Use another --study-name, or the "
            "settings it was started with"
        )
    # where refit, evaluate and export find its files
    record(study, RUN_FOLDER, plan.folder, root=plan.store.root)
    return study


def connect_study(plan: StudyPlan, worker: int, create: bool = False) -> optuna.Study:
    """The study as process ``worker`` of a run sees it, with its own sampler and pruner: the
    one factory of both. ``create``: create the study where it does not exist yet.

    The process that creates the study samples with ``seed`` (worker *i*: ``seed + i``), so
    a single-process study is the same from scratch every time. Every other process (one
    that joins or resumes a study, a spawned worker) mixes fresh entropy into its seed: two
    processes seeded alike would propose the same points. It records what it drew as the
    study's user attr ``sampler:<host>:<pid>:<worker>`` (seed, entropy, the trial count it
    joined at), so its draws can be replayed: ``SeedSequence([seed, worker, entropy])``.
    """
    pruner = make_pruner(plan.definition.pruner if plan.sampler != "grid" else "none")
    storage = open_storage(plan.storage_url)
    created = False
    if create:
        try:
            study = optuna.create_study(
                study_name=plan.name,
                storage=storage,
                pruner=pruner,
                directions=["minimize"] * len(plan.definition.objectives),
            )
            created = True  # the storage's unique name: exactly one process creates it
        except optuna.exceptions.DuplicatedStudyError:
            pass
    if not created:
        study = optuna.load_study(study_name=plan.name, storage=storage, pruner=pruner)
    entropy = None if created else secrets.randbits(63)
    seed = plan.seed + worker
    if entropy is not None:
        seed = int(np.random.SeedSequence([plan.seed, worker, entropy]).generate_state(1)[0])
        key = JOINED.format(host=socket.gethostname(), pid=os.getpid(), worker=worker)
        study.set_user_attr(
            key, {"seed": plan.seed, "entropy": entropy, "joined_at_trial": len(study.trials)}
        )
    study.sampler = make_sampler(plan.sampler, plan.definition.n_startup_trials, seed)
    return study


def baseline_objectives(data: PreparedData, config: RunConfig) -> dict[str, Any]:
    """The trials' objective (MSE on the scaled validation windows the trials use) of the
    tuned linear map and of persistence, so every study result stands next to them."""
    x, y = data.validation.tensors()
    linear = linear_baseline(data, config.baselines.linear_ridge)
    bound = data.lower_bound()  # held to the model's bounds, as the model is
    guess = linear.predict(x) if bound is None else np.maximum(linear.predict(x), bound)
    values: dict[str, Any] = {"linear": float(np.mean((guess - y.numpy()) ** 2))}
    held = persistence(x, data.inputs, data.targets, decoder_steps=data.validation.decoder_steps)
    held = held if held is None or bound is None else np.maximum(held, bound)
    values["persistence"] = None if held is None else float(np.mean((held - y.numpy()) ** 2))
    values["linear_ridge"] = linear.describe()
    return values


def _cost_model(plan: StudyPlan, data: PreparedData) -> CostModel:
    """This machine's latency cost model, fitted once (see :mod:`hpo_nowcast.onboard.latency`)."""
    path = plan.cost_model_file or Path(plan.folder).parent / COST_MODEL_FILE
    return cost_model(path, window_shape(data), progress=_logger.info)


def window_shape(data: PreparedData) -> tuple[int, int, int, int]:
    """(inputs, outputs, T, T') of the networks trained on ``data``."""
    windows = data.validation
    return (len(data.inputs), len(data.targets), windows.encoder_steps, windows.decoder_steps)
