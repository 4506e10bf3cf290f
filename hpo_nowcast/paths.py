"""Where runs go: one runs root, and under it the storage, the artifact store and each study.

The runs root holds the embedded storage (``studies.db``), the Optuna artifact store
(``artifacts/``), one folder per study, ``train/`` and the comparisons. It is
``./studies/runs`` under the working directory unless ``--runs DIR`` or the environment
variable ``HPO_NOWCAST_RUNS`` moves it. Precedence: an explicit ``--storage`` or
``--artifacts``, then ``--runs``, then ``HPO_NOWCAST_RUNS``, then the default.

A study's folder holds what its commands write::

    <study>/checkpoints/trial-N.safetensors     study: each trial's search-budget model
    <study>/rungs/trial-N.safetensors           study (a ladder): a rung's training state
    <study>/refit/refit.json, trial-N-seed-S.*  refit: the full-budget models and their record
    <study>/report/trial-N/model.safetensors    evaluate (or --out DIR): the calibrated model
    <study>/exports/trial-N.<format>            export, where --out is not given

and ``reproduce-<horizon>/`` holds a reproduction of the paper (its record, tables, figures
and ``reproduce.md``), copied to ``benchmarks/results/reproduce-<horizon>/`` for committing.

Commands record what they write as study user attributes, with absolute paths, and later
commands read the records instead of deriving the paths again: ``study`` records its run
folder, ``refit`` its record (``refit``), ``evaluate`` its report folder, the artifact store
it attached to and each calibrated model. So ``evaluate --out X`` then ``export`` exports
the model calibrated in X, and every command works from any folder.

The paths are plain values; the records go through the study object a command holds.
"""

from __future__ import annotations

import contextlib
import glob
import os
import secrets
import socket
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hpo_nowcast.errors import ConfigError, NowcastError

if TYPE_CHECKING:
    import optuna

#: The environment variable that moves the runs root.
RUNS_VARIABLE = "HPO_NOWCAST_RUNS"
#: The environment variable that names the artifact store, as --artifacts does.
STORE_VARIABLE = "HPO_NOWCAST_ARTIFACTS"
#: The runs root where neither ``--runs`` nor the variable says otherwise.
DEFAULT_RUNS = Path("studies", "runs")
STORAGE_FILE = "studies.db"
ARTIFACTS = "artifacts"
COST_MODEL_FILE = "latency-cost-model.json"  # this machine's nowcast latency cost model

# Study user attributes: where a command wrote what a later command reads.
RUN_FOLDER = "run_folder"  # by study
REPORT = "report"  # by evaluate: its report folder
CALIBRATED = "calibrated"  # by evaluate: trial number -> its calibrated model
ARTIFACT_STORE = "artifact_store"  # by evaluate (and study --artifacts)
# refit.REFIT_ATTRIBUTE ("refit"), by refit: the path of its record

PRECEDENCE = (
    f"Paths: an explicit --storage or --artifacts wins, then --runs, then ${RUNS_VARIABLE}, "
    f"then ./{DEFAULT_RUNS.as_posix()} under the working directory. The runs root holds the "
    f"storage ({STORAGE_FILE}), the artifact store ({ARTIFACTS}/) and one folder per study; "
    f"${STORE_VARIABLE} stands for --artifacts."
)


def packaged_files(folder: str) -> dict[str, Path]:
    """The YAML files the package ships in ``hpo_nowcast/<folder>/``, by name (the stem)."""
    import importlib.resources

    entries = importlib.resources.files("hpo_nowcast").joinpath(folder).iterdir()
    return {e.name.removesuffix(".yaml"): Path(str(e)) for e in entries if e.name.endswith(".yaml")}


def packaged_or_file(name: str | Path, folder: str, what: str) -> Path:
    """A packaged file of ``folder`` by name, else the file at that path; a missing one is a
    ConfigError that lists the packaged names (``what``: what the file holds)."""
    packaged = packaged_files(folder)
    if str(name) in packaged:
        return packaged[str(name)]
    path = Path(name)
    if not path.is_file():
        raise ConfigError(
            f"{path}: no such {what} (the packaged ones, given by name: "
            f"{', '.join(sorted(packaged))})"
        )
    return path


def runs_root(runs: str | Path | None = None) -> Path:
    """The runs root: ``runs``, else ``$HPO_NOWCAST_RUNS``, else ``./studies/runs``; absolute."""
    chosen = runs or os.environ.get(RUNS_VARIABLE) or DEFAULT_RUNS
    return Path(chosen).expanduser().absolute()


def sqlite_file(url: str) -> Path | None:
    """The file of an SQLite storage URL; None for a server (or an in-memory database)."""
    if not url.startswith("sqlite:///"):
        return None
    path = url.removeprefix("sqlite:///").split("?", 1)[0]
    return None if path in ("", ":memory:") else Path(path)


@dataclass(frozen=True)
class ReportPaths:
    """An evaluation report's folder: ``report.md`` and one folder per evaluated trial."""

    folder: Path

    def trial(self, number: int) -> Path:
        return self.folder / f"trial-{number}"

    def calibrated(self, number: int) -> Path:
        """The trial's model with its band calibration, for export and the nowcaster."""
        return self.trial(number) / "model.safetensors"

    @property
    def table2(self) -> Path:
        return self.folder / "table2.csv"


@dataclass(frozen=True)
class StudyPaths:
    """One study's run folder and the files its commands write there."""

    folder: Path

    def checkpoint(self, trial: int) -> Path:
        return self.folder / "checkpoints" / f"trial-{trial}.safetensors"

    def training_state(self, trial: int) -> Path:
        """A ladder rung's paused training, which the point's next rung continues."""
        return self.folder / "rungs" / f"trial-{trial}.safetensors"

    def finalist_progress(self, point: int) -> Path:
        """A ladder finalist's training so far, which a rerun of its point continues."""
        return self.folder / "rungs" / f"point-{point}-progress.safetensors"

    @property
    def front_table(self) -> Path:
        """A two-objective study's Pareto front, one row per trial (front.front_table)."""
        return self.folder / "front.csv"

    @property
    def front_figure(self) -> Path:
        return self.folder / "front.png"

    @property
    def refit(self) -> Path:
        return self.folder / "refit"

    @property
    def refit_record(self) -> Path:
        return self.refit / "refit.json"

    def refit_model(self, trial: int, seed: int) -> Path:
        return self.refit / f"trial-{trial}-seed-{seed}.safetensors"

    def refit_progress(self, trial: int, seed: int) -> Path:
        """A refit model's training so far, which a rerun of the refit continues."""
        return self.refit / f"trial-{trial}-seed-{seed}-progress.safetensors"

    def refit_table(self, trial: int) -> Path:
        return self.refit / f"trial-{trial}-test-nrmse.csv"

    @property
    def report(self) -> ReportPaths:
        return ReportPaths(self.folder / "report")

    def export(self, trial: int, suffix: str, seed: int | None = None) -> Path:
        seeded = "" if seed is None else f"-seed-{seed}"
        return self.folder / "exports" / f"trial-{trial}{seeded}{suffix}"


@dataclass(frozen=True)
class RunPaths:
    """Every path of the runs: the root, the storage, the artifact store, each study's folder."""

    root: Path
    storage: str | None = None  # an explicit storage URL (--storage)
    artifacts: Path | None = None  # an explicit artifact store (--artifacts)

    @classmethod
    def resolve(
        cls,
        runs: str | Path | None = None,
        storage: str | None = None,
        artifacts: str | Path | None = None,
    ) -> RunPaths:
        """The paths as the command line gives them, with the precedence of the module doc."""
        artifacts = artifacts or os.environ.get(STORE_VARIABLE)
        store = Path(artifacts).expanduser().absolute() if artifacts else None
        return cls(runs_root(runs), storage or None, store)

    @staticmethod
    @contextlib.contextmanager
    def one_command():
        """A command's length, for :meth:`for_this_command`: ``$HPO_NOWCAST_RUNS`` and
        ``$HPO_NOWCAST_ARTIFACTS`` are restored after it (a command called in-process, as the
        tests do, leaves no trace)."""
        before = {name: os.environ.get(name) for name in (RUNS_VARIABLE, STORE_VARIABLE)}
        try:
            yield
        finally:
            for name, value in before.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value

    def for_this_command(self) -> RunPaths:
        """These paths, with their runs root and artifact store made this process's
        (``$HPO_NOWCAST_RUNS``, ``$HPO_NOWCAST_ARTIFACTS``, which the workers it spawns
        inherit): what the storage's relative paths resolve against, and where a trial's
        checkpoint is fetched from when this host has no copy."""
        os.environ[RUNS_VARIABLE] = str(self.root)
        os.environ[STORE_VARIABLE] = str(self.artifact_store)
        return self

    @property
    def storage_url(self) -> str:
        return self.storage or f"sqlite:///{self.root / STORAGE_FILE}"

    def create_storage(self) -> str:
        """The storage URL; the embedded SQLite file is created first, in WAL mode."""
        if self.storage is None:
            self.root.mkdir(parents=True, exist_ok=True)
            # WAL is a property of the file: set it once
            with contextlib.closing(sqlite3.connect(self.root / STORAGE_FILE)) as connection:
                try:
                    connection.execute("PRAGMA journal_mode=WAL")
                except sqlite3.DatabaseError as error:  # truncated, or not a database at all
                    message = f"storage {self.storage_url}: cannot open ({error})"
                    raise NowcastError(message) from None
        return self.storage_url

    def existing_storage(self) -> str:
        """The storage URL of a storage that must exist already (commands that read a study)."""
        file = sqlite_file(self.storage_url)
        if file is not None and not file.is_file():
            raise NowcastError(
                f"no storage {file} (run hpo-nowcast study first, or give --runs or --storage)"
            )
        return self.storage_url

    @property
    def cost_model(self) -> Path:
        """This machine's latency cost model (:mod:`hpo_nowcast.onboard.latency`), fitted once."""
        return self.root / COST_MODEL_FILE

    @property
    def artifact_store(self) -> Path:
        """``--artifacts``; else next to an SQLite storage file; else under the runs root."""
        if self.artifacts is not None:
            return self.artifacts
        file = sqlite_file(self.storage_url)
        return (file.parent.absolute() if file else self.root) / ARTIFACTS

    def study(self, name: str) -> StudyPaths:
        """Where a study run now writes: ``<runs root>/<name>``."""
        return StudyPaths(self.root / name)

    def train(self, cell: str, stamp: str) -> Path:
        """``train``'s default output folder."""
        return self.root / "train" / f"{cell}-{stamp}"

    def comparison(self, cell: str, budget: str) -> Path:
        """``compare``'s default output folder."""
        return self.root / f"compare-{cell}-{budget}"

    @staticmethod
    def comparison_parts(folder: Path) -> Path:
        """Where ``compare`` keeps one small file per finished study, in its output folder."""
        return Path(folder) / "studies"

    def reproduction(self, horizon: str) -> Path:
        """``reproduce``'s folder: its record, tables, figures and ``reproduce.md``."""
        return self.root / f"reproduce-{horizon}"


#: Where the tables and small figures that are committed go, under the working directory
#: (``reproduce --results`` moves it): the README takes its tables from there.
RESULTS = Path("benchmarks", "results")


def portable(path: str | Path, root: str | Path | None = None) -> str:
    """``path`` as the storage records it: relative to the runs root ``root`` (default: this
    command's, :func:`runs_root`) where it lies under it, so that the runs root moved or
    copied elsewhere, or mounted elsewhere on another host, still finds it; absolute where
    it lies outside (a folder the user named)."""
    path, root = Path(path).absolute(), runs_root(root)
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def located(value: str | Path, root: str | Path | None = None) -> Path:
    """Where a recorded path lies now: a relative one under the runs root ``root`` (default:
    this command's); an absolute one (recorded before paths were portable) as it is."""
    path = Path(value)
    return path if path.is_absolute() else runs_root(root) / path


def record(study: optuna.Study, key: str, path: Path, root: Path | None = None) -> None:
    """Record, as a study user attribute, where a command wrote something (:func:`portable`).
    The artifact store is recorded only under the runs root: one outside it (shared by the
    hosts of a study, each mounting it where it likes) is given to every command
    (``--artifacts`` or ``$HPO_NOWCAST_ARTIFACTS``), not kept as one host's path."""
    value = portable(path, root)
    if key == ARTIFACT_STORE and Path(value).is_absolute():
        return
    if study.user_attrs.get(key) != value:
        study.set_user_attr(key, value)


def recorded(study: optuna.Study, key: str, root: Path | None = None) -> Path | None:
    value = study.user_attrs.get(key)
    return located(value, root) if value else None


def study_paths(study: optuna.Study, runs: RunPaths | None = None) -> StudyPaths:
    """A study's folder as ``study`` recorded it; for a study started before that record,
    where its trials' checkpoints lie; else (no trial yet) under ``runs``."""
    root = None if runs is None else runs.root
    folder = recorded(study, RUN_FOLDER, root)
    if folder is not None:
        return StudyPaths(folder)
    for trial in study.get_trials(deepcopy=False):
        path = trial.user_attrs.get("checkpoint")
        if path:  # <run folder>/checkpoints/trial-N.safetensors
            return StudyPaths(located(path, root).parent.parent)
    if runs is not None:
        return runs.study(study.study_name)
    raise NowcastError(f"study '{study.study_name}' has no trial with a checkpoint yet")


def record_calibrated(
    study: optuna.Study, trial: int, path: Path, root: Path | None = None
) -> None:
    """Record the calibrated model ``evaluate`` wrote for ``trial``."""
    models = dict(study.user_attrs.get(CALIBRATED, {}))
    models[str(trial)] = portable(path, root)
    study.set_user_attr(CALIBRATED, models)


def calibrated_model(study: optuna.Study, trial: int) -> Path | None:
    """The calibrated model of ``trial`` as ``evaluate`` recorded it; for a study evaluated
    before that record, where ``evaluate`` wrote it by default; None if neither."""
    value = study.user_attrs.get(CALIBRATED, {}).get(str(trial))
    if value:
        return located(value)
    try:
        return study_paths(study).report.calibrated(trial)
    except NowcastError:
        return None


def recorded_artifact_store(storage, study: str | None = None) -> Path | None:
    """The artifact store ``evaluate`` recorded: the given study's, else the one all the
    storage's studies that recorded one agree on."""
    stores = {
        frozen.user_attrs[ARTIFACT_STORE]
        for frozen in storage.get_all_studies()
        if ARTIFACT_STORE in frozen.user_attrs and study in (None, frozen.study_name)
    }
    return located(stores.pop()) if len(stores) == 1 else None


def replace_atomically(path: Path, write: Callable[[Path], object]) -> Path:
    """Have ``write`` write a temporary file beside ``path``, then rename it to ``path``: a
    kill leaves the old file or the new one, never half of one, and a failed write (a full
    disk, say) leaves no ``.tmp``. The temporary name is this process's own (host, pid): two
    processes writing one file each write their own, and the last rename wins whole. A
    temporary that a killed process of this host left is removed by the next write."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphaned_temporaries(path)
    host = socket.gethostname().replace(".", "_")
    temporary = path.with_name(f"{path.name}.{host}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        write(temporary)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path


def _remove_orphaned_temporaries(path: Path) -> None:
    """Delete the temporaries of ``path`` whose writer, a process of this host, is gone (and
    those of the older fixed name, ``<name>.tmp``)."""
    host = socket.gethostname().replace(".", "_")
    for temporary in path.parent.glob(f"{glob.escape(path.name)}.*tmp"):
        parts = temporary.name[len(path.name) + 1 :].split(".")
        if parts == ["tmp"] or (len(parts) == 4 and parts[0] == host and not _alive(parts[1])):
            temporary.unlink(missing_ok=True)


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def write_atomically(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`replace_atomically`)."""
    return replace_atomically(path, lambda temporary: temporary.write_text(text))
