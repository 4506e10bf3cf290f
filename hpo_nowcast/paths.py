"""Where runs go: one runs root, and under it the storage, the artifact store and each study.

The runs root holds the embedded storage (``studies.db``), the Optuna artifact store
(``artifacts/``), one folder per study, ``train/`` and the comparisons. It is
``./studies/runs`` under the working directory unless the command line moves it (the entry
layer, :mod:`hpo_nowcast.arguments`, says how); an explicit storage URL or artifact store
(a folder, or ``s3://bucket/prefix``) wins over the runs root's own.

A study's folder holds what its commands write::

    <study>/checkpoints/trial-N.safetensors     study: each trial's search-budget model
    <study>/rungs/trial-N.safetensors           study (a ladder): a rung's training state
    <study>/refit/refit.json, trial-N-seed-S.*  refit: the full-budget models and their record
    <study>/report/trial-N/model.safetensors    evaluate (or --out DIR): the calibrated model
    <study>/exports/trial-N.<format>            export, where --out is not given

and ``reproduce-<horizon>/`` holds a reproduction of the paper (its record, tables, figures
and ``reproduce.md``), copied to ``benchmarks/results/reproduce-<horizon>/`` for committing.

Commands record what they write as study user attributes (:mod:`hpo_nowcast.study.attrs`),
relative to the runs root (:func:`portable`), and later commands read the records instead of
deriving the paths again. The paths here are plain values, passed as arguments: nothing in
the library reads them from the environment.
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

from hpo_nowcast.errors import ConfigError, NowcastError

#: The runs root where the command line gives none.
DEFAULT_RUNS = Path("studies", "runs")
STORAGE_FILE = "studies.db"
ARTIFACTS = "artifacts"
COST_MODEL_FILE = "latency-cost-model.json"  # this machine's nowcast latency cost model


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
    """The runs root: ``runs``, else ``./studies/runs``; absolute."""
    return Path(runs or DEFAULT_RUNS).expanduser().absolute()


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

    def final_rung_progress(self, search_trial: int) -> Path:
        """A final-rung trial's training so far (of the configuration of ``search_trial``),
        which a rerun of it continues."""
        return self.folder / "rungs" / f"final-{search_trial}-progress.safetensors"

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
    artifacts: str | None = None  # an explicit artifact store: a folder or s3://bucket/prefix
    s3_endpoint: str | None = None  # an S3 endpoint URL; None: boto3's own configuration

    @classmethod
    def resolve(
        cls,
        runs: str | Path | None = None,
        storage: str | None = None,
        artifacts: str | Path | None = None,
        s3_endpoint: str | None = None,
    ) -> RunPaths:
        """The paths as the command line gives them: folders made absolute."""
        store = str(artifacts) if artifacts else None
        if store and not store.startswith("s3://"):
            store = str(Path(store).expanduser().absolute())
        return cls(
            runs_root(runs),
            storage=storage or None,
            artifacts=store,
            s3_endpoint=s3_endpoint or None,
        )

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
    def artifact_store(self) -> Path | str:
        """The explicit artifact store; else next to an SQLite storage file; else under the
        runs root: a folder, or an ``s3://`` URL
        (:class:`hpo_nowcast.study.artifacts.ArtifactStore` opens it)."""
        if self.artifacts is not None:
            return self.artifacts if self.artifacts.startswith("s3://") else Path(self.artifacts)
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


def portable(path: str | Path, root: str | Path) -> str:
    """``path`` as the storage records it: relative to the runs root ``root`` where it lies
    under it, so that the runs root moved or copied elsewhere, or mounted elsewhere on another
    host, still finds it; absolute where it lies outside (a folder the user named)."""
    path, root = Path(path).absolute(), Path(root).absolute()
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def located(value: str | Path, root: str | Path) -> Path:
    """Where a recorded path lies now: a relative one under the runs root ``root``; an
    absolute one as it is."""
    path = Path(value)
    return path if path.is_absolute() else Path(root) / path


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


#: Listed first in a versions file: the packages the results depend on most.
KEY_PACKAGES = ("hpo-nowcast", "torch", "numpy", "scipy", "optuna", "lightning", "pandas")


def package_versions() -> dict[str, str]:
    """The Python and package versions a result is computed with: the key packages, then
    every dependency of hpo-nowcast (its extras' included) that is installed."""
    import platform
    import re
    from importlib import metadata

    try:
        requires = metadata.requires("hpo-nowcast") or []
    except metadata.PackageNotFoundError:
        requires = []
    names = {re.match(r"[A-Za-z0-9._-]+", line).group(0).lower() for line in requires}
    found = {"python": platform.python_version()}
    for name in dict.fromkeys([*KEY_PACKAGES, *sorted(names - {"hpo-nowcast"})]):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name in KEY_PACKAGES:
                found[name] = "not installed"
    return found


def checkout_commit() -> str:
    """The commit of the checkout this ``hpo_nowcast`` is imported from, ``+changes`` where
    its tracked files differ from it; ``unknown`` for an installed wheel."""
    import subprocess

    checkout = Path(__file__).resolve().parents[1]
    if not (checkout / "pyproject.toml").is_file():  # site-packages, perhaps inside a checkout
        return "unknown"
    try:
        run = {"cwd": checkout, "capture_output": True, "text": True, "check": True}
        head = subprocess.run(["git", "rev-parse", "HEAD"], **run).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "-uno"], **run).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if changed else "")


def write_versions(result: Path | str, command: str, extra: dict | None = None) -> Path:
    """Write ``<result stem>-versions.json`` beside ``result``: the command that wrote it,
    ``extra`` facts, the commit and :func:`package_versions`; return its path."""
    import json

    result = Path(result)
    side = result.with_name(result.stem + "-versions.json")
    record = {"command": command, **(extra or {}), "commit": checkout_commit()}
    return write_atomically(side, json.dumps({**record, **package_versions()}, indent=1) + "\n")
