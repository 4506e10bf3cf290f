"""The study's storage: Optuna's RDB storage, safe for concurrent processes, and trial artifacts.

The embedded storage is one SQLite file for all studies (``studies.db`` in the runs root,
:mod:`hpo_nowcast.paths`), which ``optuna-dashboard`` opens as it is. It runs in WAL mode
with a busy timeout, so concurrent writers wait instead of failing, with transactions that
take the write lock as they begin, so two processes never take the same enqueued trial, and
with Optuna's heartbeat, so a trial left RUNNING by a dead worker is failed as stale and
retried (Optuna's journal file storage has no heartbeat). A server URL
(``postgresql://...``) uses the same code.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy
from optuna.artifacts.exceptions import ArtifactNotFound

from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import STORE_VARIABLE, RunPaths, located, portable, replace_atomically

_logger = logging.getLogger(__name__)

HEARTBEAT_SECONDS = 30

GRACE_SECONDS = 120

STALE_RETRIES = 3  # runs of a point again after its worker died; then the point is given up

_OPEN_TRIES = 5  # of a new storage that another process is creating at the same moment


def default_storage_url(runs: Path) -> str:
    """The embedded SQLite file in the folder ``runs``, created in WAL mode."""
    return RunPaths(Path(runs)).create_storage()


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage with heartbeat and retry of stale trials."""
    engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 60}}
    if not url.startswith("sqlite"):
        # A server restarted under a study drops the pooled connections: test each before use.
        engine_kwargs = {"pool_pre_ping": True}
    try:
        storage = _rdb_storage(url, engine_kwargs)
    except Exception as error:  # SQLAlchemy raises many types for a bad URL or server
        # The driver's first line ("file is not a database"), not SQLAlchemy's SQL and link.
        reason = str(getattr(error, "orig", None) or error).partition("\n")[0]
        raise ConfigError(f"storage {url}: cannot open ({reason})") from None
    if url.startswith("sqlite"):
        _begin_immediate(storage.engine)
    return storage


def _rdb_storage(url: str, engine_kwargs: dict[str, Any]) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage, tried again where another process created its tables meanwhile.

    Optuna creates a new storage's tables with no lock, so of two commands that start on it at
    the same moment one may find a table the other has just created; by the next try the
    tables are there.
    """
    storage = functools.partial(
        optuna.storages.RDBStorage,
        url,
        engine_kwargs=engine_kwargs,
        heartbeat_interval=HEARTBEAT_SECONDS,
        grace_period=GRACE_SECONDS,
        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
            max_retry=STALE_RETRIES
        ),
    )
    for attempt in range(1, _OPEN_TRIES):
        try:
            return storage()
        except sqlalchemy.exc.DatabaseError as error:
            table = "already exists" in str(error)  # the other process created it
            if not (table or isinstance(error, sqlalchemy.exc.IntegrityError)):  # or a row
                raise
            time.sleep(0.1 * attempt)
    return storage()  # the last try: what fails now is the error


def _begin_immediate(engine: sqlalchemy.Engine) -> None:
    """Make each transaction on this SQLite engine take the write lock as it begins.

    Optuna takes an enqueued trial by reading that it is WAITING and then writing RUNNING,
    with SELECT ... FOR UPDATE to keep two processes from taking the same one. SQLite ignores
    FOR UPDATE (Optuna's FAQ says so), so two processes could run one trial. BEGIN IMMEDIATE
    makes the read and the write one step; readers elsewhere (the dashboard) are not blocked
    in WAL mode. This is SQLAlchemy's recipe for pysqlite transactions.
    """

    @sqlalchemy.event.listens_for(engine, "connect")
    def _no_implicit_begin(dbapi_connection: Any, record: Any) -> None:
        dbapi_connection.isolation_level = None  # pysqlite would BEGIN only before a write

    @sqlalchemy.event.listens_for(engine, "begin")
    def _begin(connection: sqlalchemy.Connection) -> None:
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    engine.dispose()  # connections pooled while Optuna set up the storage had no hook


def attach_to_trial(
    storage: optuna.storages.BaseStorage,
    trial: optuna.trial.FrozenTrial,
    store: optuna.artifacts.FileSystemArtifactStore,
    path: Path,
) -> str:
    """Upload ``path`` as an Optuna artifact of a *finished* trial; returns its id.

    ``optuna.artifacts.upload_artifact`` records the artifact as a system attribute of the
    trial, and storages refuse to change a finished trial. An evaluation comes after the
    trial, so the check is lifted on this storage object for this one call; the record is
    exactly the one ``upload_artifact`` writes, so the dashboard shows it on the trial's page.
    """
    storage.check_trial_is_updatable = lambda trial_id, state: None  # this instance only
    try:
        return optuna.artifacts.upload_artifact(
            artifact_store=store, file_path=str(path), study_or_trial=trial, storage=storage
        )
    finally:
        del storage.check_trial_is_updatable  # the class's check again


#: A trial's user attr: the artifact id of its checkpoint in the study's artifact store.
CHECKPOINT_ARTIFACT = "checkpoint_artifact"


def upload_checkpoint(trial: optuna.Trial, path: Path, store: Path) -> str:
    """Upload a running trial's checkpoint to the artifact store ``store`` (a folder every
    host of a study may share) and record its id on the trial."""
    store.mkdir(parents=True, exist_ok=True)
    artifact = optuna.artifacts.upload_artifact(
        artifact_store=optuna.artifacts.FileSystemArtifactStore(store),
        file_path=str(path),
        study_or_trial=trial,
    )
    trial.set_user_attr(CHECKPOINT_ARTIFACT, artifact)
    return artifact


def trial_checkpoint(trial: optuna.trial.FrozenTrial) -> Path:
    """A trial's checkpoint file on this host: where the trial wrote it, if it is here (the
    host that trained it, or a shared runs root); else its copy in the artifact store,
    fetched once into ``<runs root>/cache/``. Where neither exists, the recorded path (the
    caller says it is missing)."""
    local = located(trial.user_attrs.get("checkpoint", ""))
    artifact = trial.user_attrs.get(CHECKPOINT_ARTIFACT)
    if not artifact and "checkpoint" in trial.user_attrs:
        _logger.info(
            "trial %d: its checkpoint is a file only (trained before checkpoints went to the "
            "artifact store): %s",
            trial.number,
            local,
        )
    if local.is_file() or not artifact:
        return local
    paths = RunPaths.resolve()  # this command's runs root and store (for_this_command)
    cached = paths.root / "cache" / f"{artifact}.safetensors"
    if cached.is_file():
        return cached
    store = optuna.artifacts.FileSystemArtifactStore(paths.artifact_store)

    def download(temporary: Path) -> None:
        optuna.artifacts.download_artifact(
            artifact_store=store, artifact_id=artifact, file_path=str(temporary)
        )

    try:
        return replace_atomically(cached, download)
    except (FileNotFoundError, ArtifactNotFound):
        return local


def drop_checkpoint_artifact(trial: optuna.trial.FrozenTrial, store: Path | None) -> None:
    """Remove a trial's checkpoint from the artifact store (its checkpoint is not kept)."""
    artifact = trial.user_attrs.get(CHECKPOINT_ARTIFACT)
    if artifact and store is not None and store.is_dir():
        try:
            optuna.artifacts.FileSystemArtifactStore(store).remove(artifact)
        except (FileNotFoundError, ArtifactNotFound):
            pass  # another process removed it first


def share(path: Path) -> None:
    """Upload a file of the runs root (a refit record or model, a calibrated model, a
    training state) to this command's artifact store, under an id its path relative to the
    runs root names, so that :func:`fetch` on another host finds it. Nothing is shared where
    no command set the store (``RunPaths.for_this_command``) or the file lies outside the
    runs root."""
    store, artifact = _shared(path)
    if store is None or not Path(path).is_file():
        return
    store.mkdir(parents=True, exist_ok=True)
    with Path(path).open("rb") as content:
        optuna.artifacts.FileSystemArtifactStore(store).write(artifact, content)


def fetch(path: Path) -> Path:
    """``path``, fetched into place from the artifact store where this host lacks it (another
    host wrote and shared it); as it is where neither has it."""
    path = Path(path)
    store, artifact = _shared(path)
    if path.is_file() or store is None or not (store / artifact).is_file():
        return path
    source = optuna.artifacts.FileSystemArtifactStore(store)

    def download(temporary: Path) -> None:
        with source.open_reader(artifact) as reader, temporary.open("wb") as writer:
            shutil.copyfileobj(reader, writer)

    _logger.info("%s: fetched from the artifact store %s", path, store)
    return replace_atomically(path, download)


def _shared(path: Path) -> tuple[Path | None, str]:
    """The store files of the runs root go to (None: none set), and ``path``'s id there."""
    store = os.environ.get(STORE_VARIABLE)
    relative = portable(path)
    if not store or Path(relative).is_absolute():
        return None, ""
    return Path(store), "runs-" + hashlib.sha256(relative.encode()).hexdigest()[:40]


def unshare(path: Path) -> None:
    """Remove a file's copy from the artifact store (the file itself is no longer needed)."""
    store, artifact = _shared(path)
    if store is not None:
        (store / artifact).unlink(missing_ok=True)
