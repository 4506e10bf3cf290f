"""``hpo-nowcast dashboard``: optuna-dashboard on the studies' storage and artifact store."""

from __future__ import annotations

from collections.abc import Callable

from hpo_nowcast.errors import NowcastError
from hpo_nowcast.paths import RunPaths


def serve(
    paths: RunPaths,
    store,
    study: str | None = None,
    port: int = 8080,
    announce: Callable[..., None] = print,
) -> None:
    """Serve the dashboard on 127.0.0.1 until Ctrl-C; announces the URL (the study's page
    where ``study`` is given) and the artifact store it shows, the command's ``store``
    (:class:`~hpo_nowcast.study.artifacts.ArtifactStore`: a folder or an S3 bucket)."""
    try:
        import optuna_dashboard
    except ImportError:
        raise NowcastError(
            "optuna-dashboard is not installed: pip install -c constraints.txt -e '.[dashboard]'"
        ) from None
    from hpo_nowcast.study.storage import open_storage

    storage_url = paths.create_storage()
    storage = open_storage(storage_url)
    page = "/dashboard"
    if study:
        try:
            page += f"/studies/{storage.get_study_id_from_name(study)}"
        except KeyError:
            raise NowcastError(f"no study '{study}' in {storage_url}") from None
    backend = store.backend  # a missing boto3 is an error before the server starts
    announce(
        f"dashboard: http://127.0.0.1:{port}{page} (storage {storage_url}, artifacts "
        f"{store.location}); Ctrl-C stops it",
        flush=True,
    )
    optuna_dashboard.run_server(storage, host="127.0.0.1", port=port, artifact_store=backend)
