"""An S3 artifact store: two runs roots share one bucket and both run the study; a third
refits and exports, taking the checkpoints from the bucket. The bucket is served by moto's
server mode, a real HTTP server in this process's thread, which boto3 talks to over the
network as it would to any S3 endpoint. Each host runs from its own folder, with its own
runs root and copy of the records."""

import socket
import sys

import pytest
from helpers import make_host

moto_server = pytest.importorskip("moto.server", reason="moto[server] is not installed")
boto3 = pytest.importorskip("boto3")

SPACE = (
    "sampler: tpe\nn_startup_trials: 2\npruner: none\n"
    "space:\n  hidden_units: {low: 4, high: 12}\n  dropout: {low: 0.1, high: 0.5}\n"
)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def endpoint():
    """An S3 endpoint URL with one empty bucket, ``studies``."""
    port = free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    url = f"http://127.0.0.1:{port}"
    try:
        client = boto3.client("s3", endpoint_url=url, **CREDENTIALS)
        client.create_bucket(Bucket="studies")
        yield url
    finally:
        server.stop()


CREDENTIALS = {
    "aws_access_key_id": "testing",
    "aws_secret_access_key": "testing",
    "region_name": "us-east-1",
}


def host(folder):
    """A host: its own working folder, runs root and copy of the records."""
    return make_host(folder, SPACE)


def run(folder, monkeypatch, capsys, *arguments) -> str:
    """A command on the host of ``folder``, its runs root given as users give it."""
    from hpo_nowcast.cli import main

    monkeypatch.chdir(folder)
    monkeypatch.setenv("HPO_NOWCAST_RUNS", str(folder / "runs"))
    capsys.readouterr()
    assert main(list(arguments)) == 0
    return capsys.readouterr().out


@pytest.mark.slow
def test_two_runs_roots_share_a_bucket_and_a_third_refits_and_exports(
    tmp_path, endpoint, monkeypatch, capsys
):
    import optuna
    from optuna.artifacts import get_all_artifact_meta

    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):  # as boto3 users give them
        monkeypatch.setenv(name, "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")

    storage = f"sqlite:///{tmp_path / 'shared.db'}"
    shared = ["--storage", storage, "--artifacts", "s3://studies/runs/a", "--s3-endpoint", endpoint]
    folders = [host(tmp_path / f"host{i}") for i in range(3)]
    study = ["study", "--config", "run.yaml", "--space", "tiny.yaml", "--study-name", "s3"]
    for total, index in ((2, 0), (3, 1)):  # the second joins and runs the study to 3
        arguments = [*study, *shared, "--n-trials", str(total), "--no-progress"]
        run(folders[index], monkeypatch, capsys, *arguments)
    client = boto3.client("s3", endpoint_url=endpoint, **CREDENTIALS)
    keys = [o["Key"] for o in client.list_objects_v2(Bucket="studies")["Contents"]]
    assert keys and all(key.startswith("runs/a/runs-") for key in keys)  # under the prefix
    loaded = optuna.load_study(study_name="s3", storage=storage)
    best = loaded.best_trial
    metas = get_all_artifact_meta(best, storage=loaded._storage)
    (meta,) = [m for m in metas if m.filename == f"trial-{best.number}.safetensors"]
    from hpo_nowcast.study.artifacts import ArtifactStore

    served = ArtifactStore("s3://studies/runs/a", tmp_path, endpoint).backend  # the dashboard's
    with served.open_reader(meta.artifact_id) as reader:
        assert reader.read(8)  # what the dashboard serves for the trial's checkpoint
    refit = ["refit", "--study", "s3", *shared, "--seeds", "1", "--budget", "quick"]
    assert "final model: refit model of trial" in run(
        folders[2], monkeypatch, capsys, *refit, "--no-progress"
    )
    assert list((folders[2] / "runs" / "s3" / "checkpoints").glob("*.safetensors"))  # fetched
    run(folders[2], monkeypatch, capsys, "export", "--study", "s3", *shared, "--format", "ckpt")
    (exported,) = (folders[2] / "runs" / "s3" / "exports").glob("*.safetensors")
    from hpo_nowcast.models.checkpoint import load_checkpoint

    assert load_checkpoint(exported).model is not None


def test_an_s3_store_without_boto3_says_how_to_install_it(tmp_path, monkeypatch):
    from hpo_nowcast.errors import NowcastError
    from hpo_nowcast.study.artifacts import ArtifactStore

    monkeypatch.setitem(sys.modules, "boto3", None)  # an import of it fails
    (tmp_path / "any.bin").write_bytes(b"x")
    with pytest.raises(NowcastError, match=r"pip install 'hpo-nowcast\[s3\]'"):
        ArtifactStore("s3://bucket/prefix", tmp_path).put(tmp_path / "any.bin")
