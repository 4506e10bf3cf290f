"""The study's storage: Optuna's RDB storage, safe for concurrent processes.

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
import logging
import time
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy

from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import RunPaths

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
