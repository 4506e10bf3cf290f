"""The artifact store: the files every host of a study shares, by their path under the runs root.

A command builds one :class:`ArtifactStore` from its paths (:meth:`ArtifactStore.of`) and
passes it to whatever writes or reads a shared file: a trial's checkpoint, a ladder's
training state, the refit's record and models, a calibrated model, the figures. The store is
a folder (Optuna's ``FileSystemArtifactStore``) or an S3 bucket, ``s3://bucket/prefix``
(Optuna's ``Boto3ArtifactStore``; its endpoint and credentials come the way boto3 users
expect, from its environment variables and config files, or ``--s3-endpoint``).

A file's id is derived from its path relative to the runs root, so every host names it
alike: :meth:`~ArtifactStore.get` on one host finds what :meth:`~ArtifactStore.put` wrote on
another, into the same place under its own runs root, and a file put again replaces its
content under the same id. ``put(path, attach_to=study_or_trial)`` also records the file as
an Optuna artifact of that study or trial (the record ``optuna.artifacts.upload_artifact``
writes, under this id rather than a fresh one), so the dashboard lists it, once.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import mimetypes
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
from optuna.artifacts import ArtifactMeta, FileSystemArtifactStore
from optuna.artifacts.exceptions import ArtifactNotFound

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import RunPaths, portable, replace_atomically

_logger = logging.getLogger(__name__)

S3 = "s3://"
_RECORD = "artifacts:"  # the system attribute prefix of optuna.artifacts.upload_artifact


@dataclass(frozen=True)
class ArtifactStore:
    """One command's artifact store: ``location`` (a folder, or ``s3://bucket/prefix``) for the
    files of the runs root ``root``."""

    location: str
    root: Path
    endpoint: str | None = None  # an S3 endpoint URL; None: boto3's own configuration

    @classmethod
    def of(cls, paths: RunPaths) -> ArtifactStore:
        """The store of a command's paths (:attr:`hpo_nowcast.paths.RunPaths.artifact_store`)."""
        return cls(str(paths.artifact_store), paths.root, paths.s3_endpoint)

    @functools.cached_property
    def backend(self) -> Any:
        """The Optuna artifact store underneath (what optuna-dashboard serves)."""
        if not self.location.startswith(S3):
            Path(self.location).mkdir(parents=True, exist_ok=True)
            return FileSystemArtifactStore(self.location)
        try:
            import boto3
        except ImportError:
            raise NowcastError(
                f"--artifacts {self.location}: boto3 is not installed: "
                "pip install 'hpo-nowcast[s3]'"
            ) from None
        bucket, _, prefix = self.location.removeprefix(S3).partition("/")
        client = boto3.client("s3", endpoint_url=self.endpoint)
        store = optuna.artifacts.Boto3ArtifactStore(bucket, client=client)
        return _Prefixed(store, prefix.strip("/") + "/") if prefix.strip("/") else store

    def __getstate__(self) -> dict:  # a worker process builds its own client
        return {k: v for k, v in self.__dict__.items() if k != "backend"}

    def key(self, path: Path) -> str:
        """``path``'s id in the store: from its path relative to the runs root."""
        relative = portable(path, self.root)
        return "runs-" + hashlib.sha256(relative.encode()).hexdigest()[:40]

    def put(
        self,
        path: Path,
        attach_to: optuna.Study | optuna.Trial | optuna.trial.FrozenTrial | None = None,
        storage: optuna.storages.BaseStorage | None = None,
    ) -> str:
        """Upload ``path`` (replacing an earlier copy) and return its id; ``attach_to``: the
        study or trial it is an artifact of (``storage``: a finished trial's storage)."""
        artifact = self.key(path)
        with Path(path).open("rb") as content:
            self.backend.write(artifact, content)
        if attach_to is not None:
            _attach(attach_to, storage, artifact=artifact, filename=Path(path).name)
        return artifact

    def get(self, path: Path, artifact: str | None = None) -> Path:
        """``path``, fetched into place from the store where this host lacks it (another host
        put it); as it is where neither has it. ``artifact``: its id where not :meth:`key`'s."""
        path = Path(path)
        if path.is_file():
            return path

        def download(temporary: Path) -> None:
            with self.backend.open_reader(artifact or self.key(path)) as reader:
                temporary.write_bytes(reader.read())

        try:
            replace_atomically(path, download)
        except ArtifactNotFound:
            return path
        _logger.info("%s: fetched from the artifact store %s", path, self.location)
        return path

    def drop(self, path: Path) -> None:
        """Remove ``path``'s copy from the store (the file is no longer needed)."""
        try:
            self.backend.remove(self.key(path))
        except (FileNotFoundError, ArtifactNotFound):
            pass  # never put, or another process removed it first


def _attach(target, storage, artifact: str, filename: str) -> None:
    """Record ``artifact`` as an Optuna artifact of a study or trial, unless it is already."""
    guessed, encoding = mimetypes.guess_type(filename)
    meta = ArtifactMeta(artifact, filename, guessed or "application/octet-stream", encoding)
    key, value = _RECORD + artifact, json.dumps(dataclasses.asdict(meta))
    if isinstance(target, optuna.Study):
        storage, number = target._storage, target._study_id
        if key not in storage.get_study_system_attrs(number):
            storage.set_study_system_attr(number, key, value)
        return
    storage, number = storage or target.storage, target._trial_id
    if key in storage.get_trial_system_attrs(number):
        return
    if isinstance(target, optuna.Trial) or not target.state.is_finished():
        storage.set_trial_system_attr(number, key, value)
        return
    # A storage refuses to change a finished trial; an evaluation comes after the trial, so
    # the check is lifted on this storage object for this one record.
    storage.check_trial_is_updatable = lambda trial_id, state: None
    try:
        storage.set_trial_system_attr(number, key, value)
    finally:
        del storage.check_trial_is_updatable


class _Prefixed:
    """An artifact store whose ids all live under one key prefix of a bucket."""

    def __init__(self, store: Any, prefix: str) -> None:
        self.store, self.prefix = store, prefix

    def open_reader(self, artifact_id: str):
        return self.store.open_reader(self.prefix + artifact_id)

    def write(self, artifact_id: str, content_body) -> None:
        self.store.write(self.prefix + artifact_id, content_body)

    def remove(self, artifact_id: str) -> None:
        self.store.remove(self.prefix + artifact_id)
