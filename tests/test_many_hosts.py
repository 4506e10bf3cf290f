"""Three hosts that share only the PostgreSQL URL and one artifact folder run one study;
three more, given only those two, refit, evaluate and export its best trial, each taking what
the one before wrote from the artifact store. Every host has its own copy of the records, at
a path of its own: a model names its records relative to the folder a command runs in."""

import json
import os
import shutil
import subprocess
import sys
import uuid

import optuna
import pytest
from helpers import make_host, postgres_or_skip
from optuna.artifacts import get_all_artifact_meta

from hpo_nowcast.study.grid_once import counts_for_total

SPACE = (
    "sampler: tpe\nn_startup_trials: 4\npruner: none\n"
    "space:\n  hidden_units: {low: 4, high: 12}\n  dropout: {low: 0.1, high: 0.5}\n"
)


def host(folder):
    """A host: its own working folder, runs root and copy of the records."""
    make_host(folder, SPACE)
    return {**os.environ, "HPO_NOWCAST_RUNS": str(folder / "runs")}


def command(folder, env, *arguments):
    return subprocess.Popen(
        [sys.executable, "-m", "hpo_nowcast.cli", *arguments],
        cwd=folder,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


@pytest.mark.slow
def test_three_hosts_run_one_study_and_a_fourth_refits_evaluates_and_exports(tmp_path):
    url, store = postgres_or_skip(), tmp_path / "shared-artifacts"
    name = f"hosts-{uuid.uuid4().hex[:8]}"
    shared = ["--storage", url, "--artifacts", str(store)]
    folders = [tmp_path / f"host{i}" for i in range(4)]
    envs = [host(folder) for folder in folders]
    study = ["study", "--config", "run.yaml", "--space", "tiny.yaml", "--study-name", name]
    study += [*shared, "--n-trials", "6", "--jobs", "1", "--no-progress"]
    running = [command(folders[i], envs[i], *study) for i in range(3)]  # at the same moment
    for process in running:
        out, _ = process.communicate(timeout=600)
        assert process.returncode == 0, out
    storage = optuna.storages.RDBStorage(url)
    trials = optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False)
    counted = [t for t in trials if counts_for_total(t)]
    assert len(counted) == 6
    points = [json.dumps(t.params, sort_keys=True) for t in counted]
    assert len(set(points)) == 6  # no two hosts proposed the same point
    complete = [t for t in counted if t.state.name == "COMPLETE"]
    attached = [{m.filename for m in get_all_artifact_meta(t, storage=storage)} for t in complete]
    assert complete and all(
        f"trial-{t.number}.safetensors" in a for t, a in zip(complete, attached, strict=True)
    )
    for folder in folders[:3]:  # the study's hosts and their records are gone
        shutil.rmtree(folder)
    # Three more hosts, each given only the URL and the artifact folder: the fourth refits,
    # the fifth evaluates its refit model, the sixth exports the model the fifth calibrated.
    extra = [tmp_path / f"host{i}" for i in range(4, 6)]
    folders, envs = folders + extra, envs + [host(folder) for folder in extra]
    for index, arguments in (
        (3, ["refit", "--study", name, *shared, "--seeds", "1", "--budget", "quick"]),
        (4, ["evaluate", "--study", name, *shared, "--samples", "20", "--no-progress"]),
        (5, ["export", "--study", name, *shared, "--format", "onnx"]),
    ):
        process = command(folders[index], envs[index], *arguments)
        out, _ = process.communicate(timeout=600)
        assert process.returncode == 0, out
    # fetched from the store, into the place the trial recorded under this host's runs root
    assert list((folders[3] / "runs" / name / "checkpoints").glob("*.safetensors"))
    assert "refit model of trial" in out and "has not been evaluated" not in out  # calibrated
    (exported,) = (folders[5] / "runs" / name / "exports").glob("*.onnx")
    from hpo_nowcast.onboard.runtime import load_model

    assert load_model(exported) is not None
    recorded = []
    for frozen in storage.get_all_studies():
        if frozen.study_name == name:
            recorded.append(frozen.user_attrs)
            for trial in storage.get_all_trials(frozen._study_id):
                recorded += [trial.user_attrs, trial.system_attrs]
    assert str(tmp_path) not in json.dumps(recorded, default=str)  # no host's path, no store's


def test_a_file_one_host_puts_is_fetched_into_place_by_another(tmp_path):
    """Training states, refit records and models, calibrated models: put under their path
    relative to the runs root, fetched into the same place under another host's runs root."""
    from hpo_nowcast.study.artifacts import ArtifactStore

    first, second = tmp_path / "a" / "runs", tmp_path / "b" / "runs"
    here, there = (ArtifactStore(str(tmp_path / "store"), root) for root in (first, second))
    state = first / "study" / "rungs" / "trial-3.safetensors"
    state.parent.mkdir(parents=True)
    state.write_bytes(b"a training state")
    here.put(state)
    fetched = second / "study" / "rungs" / "trial-3.safetensors"
    assert there.get(fetched) == fetched and fetched.read_bytes() == b"a training state"
    missing = second / "study" / "rungs" / "trial-4.safetensors"
    assert there.get(missing) == missing and not missing.exists()  # nobody put it
    assert len(list((tmp_path / "store").iterdir())) == 1
    there.drop(fetched)  # no longer needed: its copy leaves the store
    assert not list((tmp_path / "store").iterdir())
