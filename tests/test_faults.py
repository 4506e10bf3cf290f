"""Faults and bad inputs, each with the outcome a user can count on.

- Two commands open a new storage at the same moment: both open it.
- PostgreSQL restarted during a study: the study goes on; cut off while the server is down,
  the same command resumes it. No finished trial is lost. These stop the machine's server, so
  they run only where HPO_NOWCAST_TEST_RESTART_POSTGRES=1 allows it (.ci/run sets it).
- An SQLite file truncated, or not a database: one line naming the file; the file untouched.
- evaluate SIGKILLed while writing: the last calibrated model is intact until the new one
  replaces it; running it again gives a consistent report, with no artifact twice.
- A checkpoint write that fails: no partial file under the final name, no .tmp left behind.
- refit SIGKILLed: the same command trains only what is missing.

Elsewhere: two study commands of one grid started at the same moment run each point once
(tests/test_grid_once.py); a reproduction killed in a rung continues (tests/test_reproduce.py,
test_a_killed_reproduction_resumes_and_runs_no_grid_point_twice).
"""

import contextlib
import errno
import multiprocessing
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import optuna
import pytest
import safetensors.torch
import sqlalchemy
import torch
from helpers import (
    TINY_BUDGET,
    postgres_or_skip,
    run_tiny_grid_study,
    write_records_config,
    write_runs,
)
from optuna.artifacts import FileSystemArtifactStore, get_all_artifact_meta

from hpo_nowcast.cli import main
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.models.training_state import TrainingState, save_training_state
from hpo_nowcast.paths import RunPaths, located
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import refit as refit_module
from hpo_nowcast.study import storage as storage_module
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import calibrated_model
from hpo_nowcast.study.definitions import study_definition_from_dict
from hpo_nowcast.study.evaluate import EvaluationOptions, evaluate_study
from hpo_nowcast.study.lookups import load_study
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.refit_record import RefitRecord
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import default_storage_url, open_storage

SPAWN = multiprocessing.get_context("spawn")


# -- two commands open a new storage at the same moment ------------------------------------


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def new_storages(request, tmp_path):
    """URLs of storages no command has opened yet."""
    if request.param == "sqlite":
        yield [default_storage_url(tmp_path / str(i)) for i in range(ROUNDS)]
        return
    url = postgres_or_skip()
    server = sqlalchemy.create_engine(url, isolation_level="AUTOCOMMIT")
    schemas = [f"pytest_new_{time.time_ns()}_{i}" for i in range(ROUNDS)]
    with server.connect() as connection:
        for schema in schemas:
            connection.exec_driver_sql(f"CREATE SCHEMA {schema}")
    # Each storage in a schema of its own: the first of the connection's search path.
    yield [f"{url}?options=-csearch_path%3D{schema}" for schema in schemas]
    with server.connect() as connection:
        for schema in schemas:
            connection.exec_driver_sql(f"DROP SCHEMA {schema} CASCADE")
    server.dispose()


ROUNDS = 4  # before the fix, about one command in two failed to open a new storage


def test_commands_that_open_a_new_storage_at_the_same_moment_all_open_it(new_storages):
    # Optuna creates the tables with no lock: a command found one the other had just created
    # ("table studies already exists") and stopped.
    for url in new_storages:
        barrier, opened = threading.Barrier(3), []

        def command(url=url, barrier=barrier, opened=opened):
            barrier.wait(60)
            opened.append(open_storage(url))

        commands = [threading.Thread(target=command) for _ in range(3)]
        for thread in commands:
            thread.start()
        for thread in commands:
            thread.join(120)
        assert len(opened) == 3, url
        for storage in opened:
            storage.engine.dispose()


# -- PostgreSQL restarted during a study ----------------------------------------------------

GRID = study_definition_from_dict(
    {
        "sampler": "grid",
        "pruner": "none",
        "space": {"hidden_units": {"choices": [4, 6, 8]}, "dropout": {"choices": [0.1, 0.3]}},
    }
)
POINTS = {(p["hidden_units"], p["dropout"]) for p in GRID.grid()}
HELD = 2  # the trial that waits, inside its objective, while the server restarts
INSIDE = GO_ON = None  # events, set in the study process


def held_objective(trial, plan, data):
    """Stands in for training; trial HELD waits until the test lets it go on."""
    params = {d.name: d.suggest(trial) for d in plan.definition.space}
    if trial.number == HELD and INSIDE is not None:
        INSIDE.set()
        GO_ON.wait(120)
    return params["hidden_units"] * params["dropout"]


def study_process(plan, data, inside, go_on):
    global INSIDE, GO_ON
    INSIDE, GO_ON = inside, go_on
    objective_module.objective = held_objective
    run_study(plan, data, n_trials=None, timeout=None, progress=False)


#: The opt-in for the tests that restart PostgreSQL: without it, ``pytest`` on a user's machine
#: would stop their database server.
RESTART_POSTGRES = "HPO_NOWCAST_TEST_RESTART_POSTGRES"


def skip_unless_restarts_are_allowed() -> None:
    if os.environ.get(RESTART_POSTGRES) != "1":
        pytest.skip(f"restarts the PostgreSQL server: set {RESTART_POSTGRES}=1 to allow it")


def pg_cluster(action: str) -> int:
    """pg_ctlcluster on the cluster .ci/run starts (the first version in /etc/postgresql)."""
    skip_unless_restarts_are_allowed()  # a second guard, for a test that skips the fixture
    version = sorted(os.listdir("/etc/postgresql"))[0]
    command = ["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", action]
    return subprocess.run(command, capture_output=True, check=False).returncode


@contextlib.contextmanager
def cluster_restored():
    """The cluster runs again afterwards, whatever happened."""
    try:
        yield
    finally:
        if pg_cluster("status") != 0:
            pg_cluster("start")


@pytest.fixture
def pg_plan(tmp_path, tiny_config):
    skip_unless_restarts_are_allowed()
    url = postgres_or_skip()
    if shutil.which("pg_ctlcluster") is None or not Path("/etc/postgresql").is_dir():
        pytest.skip("no pg_ctlcluster to restart the server with")
    name = f"pytest-restart-{time.time_ns()}"
    yield StudyPlan(
        name=name,
        config=tiny_config,
        definition=GRID,
        sampler="grid",
        budget=TINY_BUDGET,
        seed=0,
        storage_url=url,
        folder=tmp_path / name,
    )
    optuna.delete_study(study_name=name, storage=url)


def start_held_study(plan, data):
    """The study in a process of its own, once trial HELD runs; and the trials done then."""
    inside, go_on = SPAWN.Event(), SPAWN.Event()
    process = SPAWN.Process(target=study_process, args=(plan, data, inside, go_on))
    process.start()
    if not inside.wait(180):
        process.kill()
        pytest.fail("the study never reached its held trial")
    return process, go_on, complete_trials(plan)


def complete_trials(plan) -> dict[int, float]:
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    return {t.number: t.value for t in study.trials if t.state.name == "COMPLETE"}


def assert_each_point_complete_once(plan, before):
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert sorted((t.params["hidden_units"], t.params["dropout"]) for t in complete) == sorted(
        POINTS
    )
    after = {t.number: t.value for t in complete}
    assert len(before) == HELD and {n: after.get(n) for n in before} == before  # none lost
    return study


def test_without_the_opt_in_no_test_runs_pg_ctlcluster(request, monkeypatch):
    # As on a user's machine: pg_ctlcluster on the path, the opt-in unset.
    monkeypatch.delenv(RESTART_POSTGRES, raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")
    commands = []
    monkeypatch.setattr(subprocess, "run", lambda command, **_: commands.append(command))
    with pytest.raises(pytest.skip.Exception, match=RESTART_POSTGRES):
        request.getfixturevalue("pg_plan")
    for action in ("status", "stop", "restart"):
        with pytest.raises(pytest.skip.Exception, match=RESTART_POSTGRES):
            pg_cluster(action)
    assert commands == []


@pytest.mark.slow
def test_a_study_goes_on_through_a_postgresql_restart(pg_plan, data):
    # Before pool_pre_ping, the first use of a pooled connection after the restart failed and
    # the study stopped ("terminating connection due to administrator command").
    process, go_on, before = start_held_study(pg_plan, data)
    try:
        with cluster_restored():
            assert pg_cluster("restart") == 0
        go_on.set()
        process.join(180)
    finally:
        process.kill()
    assert process.exitcode == 0
    assert_each_point_complete_once(pg_plan, before)


@pytest.mark.slow
def test_a_study_cut_off_by_a_postgresql_restart_is_resumed_by_the_same_command(
    pg_plan, data, monkeypatch
):
    process, go_on, before = start_held_study(pg_plan, data)
    try:
        with cluster_restored():
            assert pg_cluster("stop") == 0
            go_on.set()  # the held trial ends while the server is down: it cannot be told
            process.join(180)
            assert process.exitcode not in (0, None)
    finally:
        process.kill()
    # Its trial stays RUNNING until its heartbeat is GRACE_SECONDS old; the same command run
    # after that fails it as stale and runs its point again (here the grace is a second).
    monkeypatch.setattr(storage_module, "GRACE_SECONDS", 1)
    monkeypatch.setattr(objective_module, "objective", held_objective)
    time.sleep(2)
    run_study(pg_plan, data, n_trials=None, timeout=None, progress=False)
    study = assert_each_point_complete_once(pg_plan, before)
    held = next(t for t in study.trials if t.number == HELD)
    assert held.state.name == "FAIL"  # stale, and run again by a copy


# -- SQLite file truncated, or not a database -----------------------------------------------


def damaged_storage(folder: Path, damage: str) -> Path:
    """A real studies.db of one small study in ``folder``, then damaged."""
    url = default_storage_url(folder)
    storage = open_storage(url)
    study = optuna.create_study(study_name="s", storage=storage)
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=3)
    storage.engine.dispose()  # the last connection folds the WAL into the file
    file = folder / "studies.db"
    content = file.read_bytes()
    file.write_bytes(content[: len(content) // 2] if damage == "truncated" else b"some notes\n")
    return file


@pytest.mark.parametrize("damage", ["truncated", "not a database"])
def test_a_damaged_sqlite_file_is_one_line_naming_it_and_is_left_untouched(
    tmp_path, monkeypatch, capsys, damage
):
    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    write_records_config(tmp_path / "run.yaml", folder="records")
    (tmp_path / "grid.yaml").write_text(
        "sampler: grid\npruner: none\nspace:\n  hidden_units: {choices: [4]}\n"
    )
    runs = tmp_path / "runs"
    runs.mkdir()
    file = damaged_storage(runs, damage)
    content = file.read_bytes()
    study = ["study", "--sampler", "grid", "--config", "run.yaml", "--space", "grid.yaml"]
    for command in (
        [*study, "--runs", str(runs)],  # the default storage, which study creates
        [*study, "--storage", f"sqlite:///{file}"],
        ["refit", "--study", "s", "--runs", str(runs)],  # a command that reads a study
    ):
        capsys.readouterr()
        assert main([*command, "--no-progress"]) == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and error.startswith("hpo-nowcast: error: storage ")
        assert str(file) in error and "cannot open" in error
        assert file.read_bytes() == content


# -- a checkpoint write that fails ----------------------------------------------------------


def write_checkpoint(path, config):
    model = Seq2Seq(
        input_size=3, output_size=3, encoder_steps=8, decoder_steps=5, config=config.model
    )
    save_checkpoint(path, model, config, data={})


def write_training_state(path, config):
    weights = {"w": torch.ones(3)}
    state = TrainingState(
        weights=weights,
        best_weights=weights,
        optimizer={"state": {}, "param_groups": []},
        epochs=1,
        best_loss=1.0,
        best_epoch=0,
        wait_count=0,
        stopped=False,
        random={"r": torch.zeros(2)},
    )
    save_training_state(path, state)


@pytest.mark.parametrize(
    ("module", "write"),
    [("checkpoint", write_checkpoint), ("training state", write_training_state)],
    ids=["checkpoint", "training state"],
)
def test_a_failing_checkpoint_write_leaves_the_last_file_and_no_tmp(
    tmp_path, tiny_config, monkeypatch, module, write
):
    path = tmp_path / "trial-0.safetensors"
    write(path, tiny_config)
    before = path.read_bytes()

    def disk_full(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 64)  # what it wrote before the disk was full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("safetensors.torch.save_file", disk_full)  # what models.files writes with
    with pytest.raises(OSError, match="No space left"):
        write(path, tiny_config)
    with pytest.raises(OSError, match="No space left"):
        write(tmp_path / "trial-1.safetensors", tiny_config)  # a first write
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


# -- evaluate and refit SIGKILLed -----------------------------------------------------------


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """A tiny grid study of one trial, evaluated once: what the kills below find."""
    folder = tmp_path_factory.mktemp("evaluated")
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("HPO_NOWCAST_RUNS", raising=False)
        name = run_tiny_grid_study(folder, patch, hidden=(4,))
        paths = RunPaths(folder / "studies" / "runs")
        evaluate(paths, name, seed=0)
    return folder, paths, name


def evaluate(paths, name, seed):
    study, storage = load_study(paths, name)
    return evaluate_study(
        study,
        storage,
        paths,
        trials=[study.best_trial],
        options=EvaluationOptions(samples=4, seed=seed, train_stride=8),
        progress=False,
        announce=lambda line: None,
    )


def half_then_killed(path) -> None:
    """Cut the file being written to half, then SIGKILL this process: nothing cleans up."""
    os.truncate(path, os.path.getsize(path) // 2)
    os.kill(os.getpid(), signal.SIGKILL)


def evaluate_killed(paths, name, what):
    """evaluate, killed halfway through writing ``what``."""
    if what == "the calibrated model":
        real_save = safetensors.torch.save_file  # what models.files writes every file with

        def save_file(tensors, filename, metadata=None):
            real_save(tensors, filename, metadata=metadata)
            half_then_killed(filename)

        safetensors.torch.save_file = save_file
    else:  # the store writes the file of an attached artifact again, in place
        real_write = FileSystemArtifactStore.write

        def write(store, artifact_id, content):
            real_write(store, artifact_id, content)
            half_then_killed(paths.artifact_store / artifact_id)

        FileSystemArtifactStore.write = write
    evaluate(paths, name, seed=1)


def run_killed(target, *args):
    process = SPAWN.Process(target=target, args=args)
    process.start()
    process.join(300)
    assert process.exitcode == -signal.SIGKILL


def assert_consistent(paths, name, result):
    """The report, the calibrated model and the trial's artifacts are those of ``result``."""
    study, storage = load_study(paths, name)
    (evaluation,) = result.evaluations
    trial = next(t for t in study.trials if t.number == evaluation.trial)
    model = load_checkpoint(calibrated_model(study, trial.number, paths.root))
    assert model.calibration == evaluation.calibration.to_dict()
    assert "examples.png" in result.report.read_text()
    store = ArtifactStore.of(paths)  # the trials' checkpoints, by their ids in the store
    checkpoints = {store.key(located(t.user_attrs["checkpoint"], paths.root)) for t in study.trials}
    metas = [
        m for m in get_all_artifact_meta(trial, storage=storage) if m.artifact_id not in checkpoints
    ]
    assert sorted(m.filename for m in metas) == sorted(p.name for p in evaluation.files)
    by_name = {p.name: p for p in evaluation.files}
    for meta in metas:
        assert (result.store / meta.artifact_id).read_bytes() == by_name[meta.filename].read_bytes()
    stored = {p.name for p in result.store.iterdir()} - checkpoints
    # the trial's files, and the calibrated model, shared for other hosts under its path
    shared = {m.artifact_id for m in metas} | {
        store.key(calibrated_model(study, trial.number, paths.root))
    }
    assert sorted(stored) == sorted(shared)  # no half-written one left
    assert not list(paths.root.rglob("*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("what", "seed"), [("the calibrated model", 2), ("an artifact", 3)], ids=["model", "artifact"]
)
def test_evaluate_killed_while_writing_keeps_the_last_model_and_runs_again(
    evaluated, monkeypatch, what, seed
):
    folder, paths, name = evaluated
    monkeypatch.chdir(folder)  # the config's records are relative to it
    study, _ = load_study(paths, name)
    model = calibrated_model(study, study.best_trial.number, paths.root)
    before = model.read_bytes()
    run_killed(evaluate_killed, paths, name, what)
    if what == "the calibrated model":
        assert model.read_bytes() == before  # intact until the new one replaces it
    load_checkpoint(model)  # never half a model under its name
    assert_consistent(paths, name, evaluate(paths, name, seed=seed))  # other masks
    assert model.read_bytes() != before


def refit_killed(arguments):
    real_save = safetensors.torch.save_file  # what models.files writes every file with

    def save_file(tensors, filename, metadata=None):
        real_save(tensors, filename, metadata=metadata)
        if "seed-2" in filename and "progress" not in filename:  # the model, not its progress
            half_then_killed(filename)

    safetensors.torch.save_file = save_file
    main(arguments)


@pytest.mark.slow
def test_refit_killed_while_saving_a_model_is_continued_by_the_same_command(evaluated, monkeypatch):
    folder, paths, name = evaluated
    monkeypatch.chdir(folder)
    refit = ["refit", "--study", name, "--runs", str(paths.root), "--budget", "quick"]
    refit += ["--seeds", "3", "--no-progress"]
    run_killed(refit_killed, refit)  # seed 0 is the trial's own model; seed 2 dies saving
    record = paths.study(name).refit_record
    assert [r.seed for r in RefitRecord.load(record, paths.root).runs] == [0, 1]
    real_train, trained = refit_module.train, []

    def train(config, data, **kwargs):
        trained.append(config.training.seed)
        return real_train(config, data, **kwargs)

    monkeypatch.setattr(refit_module, "train", train)
    assert main(refit) == 0
    assert trained == [2]
    runs = RefitRecord.load(record, paths.root).runs
    assert [r.seed for r in runs] == [0, 1, 2]
    for run in runs:
        assert load_checkpoint(run.checkpoint).extra["refit_seed"] == run.seed
    assert not list(paths.root.rglob("*.tmp"))


def test_a_storage_lost_in_mid_run_is_one_line_not_sql(monkeypatch, capsys):
    import sqlalchemy.exc

    from hpo_nowcast import cli

    def server_gone(args):
        raise sqlalchemy.exc.OperationalError(
            "SELECT 1", {}, Exception("server closed the connection unexpectedly\n\tdetail")
        )

    monkeypatch.setitem(cli._COMMANDS, "data stats", server_gone)
    assert cli.main(["data", "stats"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (
        "hpo-nowcast: error: lost the study storage (server closed the connection "
        "unexpectedly); run the same command again to resume"
    )


def test_a_failing_record_write_leaves_the_last_record_and_no_tmp(tmp_path, monkeypatch):
    from hpo_nowcast.paths import write_atomically

    path = write_atomically(tmp_path / "refit.json", "old\n")

    def full_disk(self, text):
        self.open("w").write(text[:2])  # half written, then the disk is full
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(type(path), "write_text", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_atomically(path, "new record\n")
    monkeypatch.undo()
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["refit.json"]
