"""``hpo-nowcast dashboard``: optuna-dashboard on the studies' storage and artifact store."""

from __future__ import annotations

from collections.abc import Callable

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import RunPaths, recorded_artifact_store


def serve(
    paths: RunPaths,
    study: str | None = None,
    port: int = 8080,
    announce: Callable[..., None] = print,
) -> None:
    """Serve the dashboard on 127.0.0.1 until Ctrl-C; announces the URL (the study's page
    where ``study`` is given) and the artifact store it shows (the one ``evaluate``
    recorded, unless ``paths`` gives one)."""
    try:
        import optuna_dashboard
    except ImportError:
        raise NowcastError(
            "optuna-dashboard is not installed: pip install -c constraints.txt -e '.[dashboard]'"
        ) from None
    from optuna.artifacts import FileSystemArtifactStore

    from hpo_nowcast.study.storage import open_storage

    storage_url = paths.create_storage()
    storage = open_storage(storage_url)
    page = "/dashboard"
    if study:
        try:
            page += f"/studies/{storage.get_study_id_from_name(study)}"
        except KeyError:
            raise NowcastError(f"no study '{study}' in {storage_url}") from None
    folder = paths.artifacts or recorded_artifact_store(storage, study) or paths.artifact_store
    folder.mkdir(parents=True, exist_ok=True)
    announce(
        f"dashboard: http://127.0.0.1:{port}{page} (storage {storage_url}, artifacts "
        f"{folder}); Ctrl-C stops it",
        flush=True,
    )
    optuna_dashboard.run_server(
        storage, host="127.0.0.1", port=port, artifact_store=FileSystemArtifactStore(folder)
    )
