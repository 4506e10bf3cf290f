"""Optuna studies on tiny data and a temporary SQLite storage."""

import math
import time
from pathlib import Path

import optuna
import pytest
from helpers import TINY_BUDGET, plan_for, postgres_or_skip

from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import storage as storage_module
from hpo_nowcast.study.definitions import BUDGETS, load_study_definition, study_definition_from_dict
from hpo_nowcast.study.plan import StudyPlan, default_study_name, plan_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import default_storage_url


def test_the_paper_grid_is_exactly_24_points():
    definition = load_study_definition("paper-grid")
    points = definition.grid()
    assert len(points) == 24
    assert {(p["num_layers"], p["hidden_units"], p["dropout"]) for p in points} == {
        (layers, units, dropout)
        for layers in (1, 2)
        for units in (20, 50, 100, 200)
        for dropout in (0.1, 0.2, 0.5)
    }
    assert definition.pruner == "none"


def test_study_files_load_and_the_wide_space_has_the_hybrid():
    wide = load_study_definition("wide-space")
    names = {d.name: d for d in wide.space}
    assert names["skip"].choices == ("none", "linear")
    assert names["dropout"].low > 0 and names["hidden_units"].log
    load_study_definition("paper-space")
    with pytest.raises(ConfigError, match="space.dropout.low: must be above 0"):
        study_definition_from_dict({"space": {"dropout": {"low": 0.0, "high": 0.5}}})
    with pytest.raises(ConfigError, match="space.heads: not a tunable parameter"):
        study_definition_from_dict({"space": {"heads": {"choices": [1]}}})


def test_a_default_study_name_tells_a_space_that_is_not_the_papers(
    tmp_path, monkeypatch, tiny_config
):
    monkeypatch.chdir(tmp_path)  # plan_study creates the default storage
    wide = plan_study(tiny_config, "gru", "tpe", "quick", space="wide-space")
    paper = plan_study(tiny_config, "gru", "tpe", "quick", space="paper-space")
    grid = plan_study(tiny_config, "gru", "grid", "quick", space="paper-grid")
    own = tmp_path / "wide-space.yaml"  # a file of one's own is named by its stem too
    own.write_text(wide.space.read_text())
    assert (wide.name, paper.name, grid.name) == (
        "gru-tpe-quick-wide",
        "gru-tpe-quick",
        "gru-grid-quick",
    )
    assert plan_study(tiny_config, "gru", "tpe", "quick", space=own).name == "gru-tpe-quick-wide"
    assert grid.folder == tmp_path / "studies" / "runs" / "gru-grid-quick"


def test_the_default_sampled_study_ends_with_a_final_rung_under_its_own_name(
    tmp_path, monkeypatch, tiny_config, data
):
    """The main job (issue 43): the hybrid's search, then its 3 best at refit's budget; a study
    of the search alone, the default before, keeps its name and so resumes as it was."""
    monkeypatch.chdir(tmp_path)
    for sampler in ("tpe", "gp", "random"):
        plan = plan_study(tiny_config, "gru", sampler, "quick")
        assert plan.name == f"gru-{sampler}-quick-hybrid-rung" == default_study_name("gru", sampler)
        assert plan.definition.final_rung == 3 and plan.definition.pruner == "median"
    before = plan_study(tiny_config, "gru", "tpe", "quick", space="hybrid-space")
    assert before.name == "gru-tpe-quick-hybrid" and before.definition.final_rung == 0
    after = plan_study(tiny_config, "gru", "tpe", "quick")
    assert before.fingerprint(data) != after.fingerprint(data)


@pytest.mark.slow
def test_grid_runs_each_point_once_and_resumes_without_duplicates(tmp_path, tiny_config, data):
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "keep_best": 2,
            "space": {"hidden_units": {"choices": [4, 8]}, "dropout": {"choices": [0.1, 0.3]}},
        }
    )
    plan = plan_for(tmp_path, tiny_config, "grid", definition)
    study = run_study(plan, data, n_trials=3, timeout=None, progress=False)
    assert len(study.trials) == 4  # 3 run, 1 still waiting
    study = run_study(plan, data, n_trials=None, timeout=None, progress=False)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 4 and len(study.trials) == 4
    assert {(t.params["hidden_units"], t.params["dropout"]) for t in done} == {
        (4, 0.1),
        (4, 0.3),
        (8, 0.1),
        (8, 0.3),
    }
    run_study(plan, data, n_trials=None, timeout=None, progress=False)
    assert len(optuna.load_study(study_name="s", storage=plan.storage_url).trials) == 4
    best = done[0].user_attrs
    recorded = {"epochs", "train_seconds", "cpu_seconds", "parameters", "val_nrmse", "checkpoint"}
    assert recorded <= set(best)
    kept = list((tmp_path / "s" / "checkpoints").glob("*.safetensors"))
    assert len(kept) == 2  # keep_best


@pytest.mark.parametrize("sampler", ["tpe", "gp", "random"])
def test_bayesian_and_random_samplers_run(tmp_path, tiny_config, data, sampler):
    definition = study_definition_from_dict(
        {
            "sampler": sampler,
            "n_startup_trials": 1,
            "pruner": "median",
            "space": {
                "hidden_units": {"low": 4, "high": 12},
                "dropout": {"low": 0.05, "high": 0.4},
                "learning_rate": {"low": 1e-3, "high": 1e-2, "log": True},
            },
        }
    )
    plan = plan_for(tmp_path, tiny_config, sampler, definition, name=sampler)
    study = run_study(plan, data, n_trials=3, timeout=None, progress=False)
    assert len([t for t in study.trials if t.state.is_finished()]) == 3
    if sampler == "tpe":
        assert study.sampler._n_startup_trials == 1
        assert study.sampler._multivariate is True and study.sampler._constant_liar is True
    if sampler == "gp":
        assert study.sampler._n_startup_trials == 1
    for trial in study.trials:  # every trial sampled inside the space
        assert 4 <= trial.params["hidden_units"] <= 12 and 0.05 <= trial.params["dropout"] <= 0.4
    assert len({t.params["dropout"] for t in study.trials}) == 3  # and no point twice
    again = run_study(plan, data, n_trials=3, timeout=None, progress=False)
    assert len(again.trials) == 3  # the total was reached: resuming adds nothing


def test_a_diverged_trial_fails_and_the_study_goes_on(tmp_path, tiny_config, data, monkeypatch):
    real_train = objective_module.train
    calls = []

    def sometimes_diverging(config, data, **kwargs):
        result = real_train(config, data, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            result.best_val_loss = math.nan
        return result

    monkeypatch.setattr(objective_module, "train", sometimes_diverging)
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "space": {"hidden_units": {"choices": [4, 8]}},
        }
    )
    study = run_study(
        plan_for(tmp_path, tiny_config, "grid", definition), data, None, None, progress=False
    )
    states = sorted(t.state.name for t in study.trials)
    assert states == ["COMPLETE", "FAIL"]
    failed = next(t for t in study.trials if t.state.name == "FAIL")
    assert failed.user_attrs["fail_reason"].startswith("diverged")
    # Resuming does not run the diverged grid point again.
    again = run_study(
        plan_for(tmp_path, tiny_config, "grid", definition), data, None, None, progress=False
    )
    assert len(again.trials) == 2


def test_a_changed_config_refuses_to_resume(tmp_path, tiny_config, data, runs):
    definition = study_definition_from_dict(
        {
            "sampler": "random",
            "pruner": "none",
            "space": {"hidden_units": {"low": 4, "high": 8}},
        }
    )
    run_study(plan_for(tmp_path, tiny_config, "random", definition), data, 1, None, progress=False)
    changed = tiny_config.replace("training", learning_rate=0.01)
    with pytest.raises(ConfigError, match="would not be comparable"):
        run_study(plan_for(tmp_path, changed, "random", definition), data, 2, None, progress=False)
    runs[0].values[5, 0] += 1.0  # the same config on edited records
    edited = prepare_data(tiny_config.data, runs)
    with pytest.raises(ConfigError, match="with other data"):
        run_study(
            plan_for(tmp_path, tiny_config, "random", definition), edited, 2, None, progress=False
        )


@pytest.mark.slow
def test_a_study_resumes_from_moved_records_and_with_another_thread_count(tmp_path):
    import dataclasses
    import shutil

    from helpers import write_records_config, write_runs

    from hpo_nowcast.config import load_config

    write_runs(tmp_path / "records")
    definition = study_definition_from_dict(
        {"sampler": "random", "pruner": "none", "space": {"hidden_units": {"low": 4, "high": 8}}}
    )

    def run(folder, n_trials, threads=1, **plan_changes):
        path = write_records_config(
            tmp_path / "run.yaml",
            folder=str(folder),
            training=f"{{batch_size: 64, threads: {threads}}}",
        )
        config = load_config(path)
        plan = dataclasses.replace(plan_for(tmp_path, config, "random", definition), **plan_changes)
        return run_study(plan, prepare_data(config.data), n_trials, None, progress=False)

    run(tmp_path / "records", 1)
    moved = tmp_path / "elsewhere" / "the-same-records"
    moved.parent.mkdir()
    shutil.move(tmp_path / "records", moved)
    assert len(run(moved, 2).trials) == 2  # the same data by another path: resumed
    assert len(run(moved, 3, threads=2).trials) == 3
    fewer_kept = dataclasses.replace(definition, keep_best=1)
    assert len(run(moved, 4, definition=fewer_kept).trials) == 4
    with pytest.raises(ConfigError, match="would not be comparable"):
        run(moved, 5, budget=dataclasses.replace(TINY_BUDGET, max_epochs=3))
    wider = dataclasses.replace(
        definition, space=(dataclasses.replace(definition.space[0], high=9),)
    )
    with pytest.raises(ConfigError, match="would not be comparable"):
        run(moved, 5, definition=wider)


def test_budgets_describe_themselves():
    assert "at most 12 epochs" in BUDGETS["quick"].describe()
    assert BUDGETS["paper"].max_epochs == 1000 and BUDGETS["paper"].train_stride == 1


def test_study_command_runs_and_resumes(tmp_path, monkeypatch, capsys):
    from helpers import write_records_config, write_runs

    from hpo_nowcast.cli import main

    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    write_records_config(
        tmp_path / "run.yaml",
        folder="records",
        model="{hidden_units: 8, skip: linear}",
        training="{batch_size: 64, threads: 1}",
    )
    (tmp_path / "tiny-grid.yaml").write_text(
        "sampler: grid\npruner: none\nspace:\n  hidden_units: {choices: [4, 8]}\n"
    )
    args = [
        "study",
        "--cell",
        "rnn",
        "--sampler",
        "grid",
        "--config",
        "run.yaml",
        "--space",
        "tiny-grid.yaml",
        "--no-progress",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "study rnn-grid-quick-tiny-run: grid over tiny-grid.yaml, budget quick" in out
    assert out.count("| COMPLETE |") == 2 and "optuna-dashboard sqlite:///" in out
    assert "baselines on the same validation windows: linear map" in out
    assert "next: hpo-nowcast refit --study rnn-grid-quick-tiny-run" in out
    study = optuna.load_study(
        study_name="rnn-grid-quick-tiny-run",
        storage=f"sqlite:///{tmp_path}/studies/runs/studies.db",
    )
    baselines = study.user_attrs["baselines"]
    assert 0 < baselines["linear"] < baselines["persistence"]  # both on the trials' objective
    assert (tmp_path / "studies" / "runs" / "studies.db").is_file()
    from hpo_nowcast.models.checkpoint import load_checkpoint

    kept = sorted(
        (tmp_path / "studies" / "runs" / "rnn-grid-quick-tiny-run").rglob("*.safetensors")
    )
    assert kept and load_checkpoint(kept[0]).config.model.skip == "none"  # the paper's model
    assert main(args) == 0  # resuming: nothing left to run
    assert capsys.readouterr().out.count("| COMPLETE |") == 2
    assert main(args[:-3] + ["--space", "missing.yaml"]) == 2
    assert "missing.yaml: no such study file" in capsys.readouterr().err


@pytest.mark.slow
def test_two_workers_run_the_grid_once(tmp_path, tiny_config, data):
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "space": {"hidden_units": {"choices": [4, 6, 8]}, "dropout": {"choices": [0.1, 0.3]}},
        }
    )
    plan = plan_for(tmp_path, tiny_config, "grid", definition)
    study = run_study(plan, data, None, None, progress=False, jobs=2)
    counted = [t for t in study.trials if "skipped" not in t.user_attrs]  # see the PostgreSQL test
    points = [(t.params["hidden_units"], t.params["dropout"]) for t in counted]
    assert len(points) == 6 and len(set(points)) == 6
    assert all(t.state.name == "COMPLETE" for t in counted)


@pytest.mark.slow
def test_two_workers_reach_the_requested_number_of_sampled_trials(tmp_path, tiny_config, data):
    definition = study_definition_from_dict(
        {
            "sampler": "tpe",
            "n_startup_trials": 1,
            "pruner": "none",
            "space": {"hidden_units": {"low": 4, "high": 12}},
        }
    )
    plan = plan_for(tmp_path, tiny_config, "tpe", definition, name="tpe2")
    study = run_study(plan, data, 4, None, progress=False, jobs=2)
    assert len([t for t in study.trials if t.state.is_finished()]) == 4


@pytest.mark.slow
def test_an_interrupted_trial_runs_again_on_resume(tmp_path, tiny_config, data, monkeypatch):
    real_train = objective_module.train
    calls = []

    def interrupted_once(config, data, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise SystemExit(1)  # what Lightning does on Ctrl-C
        return real_train(config, data, **kwargs)

    monkeypatch.setattr(objective_module, "train", interrupted_once)
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "space": {"hidden_units": {"choices": [4, 6, 8]}},
        }
    )
    plan = plan_for(tmp_path, tiny_config, "grid", definition)
    with pytest.raises(KeyboardInterrupt):
        run_study(plan, data, None, None, progress=False)
    study = run_study(plan, data, None, None, progress=False)
    done = sorted(t.params["hidden_units"] for t in study.trials if t.state.name == "COMPLETE")
    assert done == [4, 6, 8]
    interrupted = [t for t in study.trials if t.user_attrs.get("interrupted")]
    assert len(interrupted) == 1 and interrupted[0].state.name == "FAIL"


@pytest.mark.slow
def test_postgresql_storage_runs_two_workers(tmp_path, tiny_config, data):
    url = postgres_or_skip()
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "space": {"hidden_units": {"choices": [4, 6, 8]}},
        }
    )
    name = f"pytest-{tmp_path.name}-{time.time_ns()}"
    plan = StudyPlan(name, tiny_config, definition, "grid", TINY_BUDGET, 0, url, tmp_path / name)
    try:
        study = run_study(plan, data, None, None, progress=False, jobs=2)
        # a worker that asks as the last point goes ends a trial as skipped: it ran nothing
        counted = [t for t in study.trials if "skipped" not in t.user_attrs]
        assert sorted(t.params["hidden_units"] for t in counted) == [4, 6, 8]
        assert all(t.state.name == "COMPLETE" for t in counted)
    finally:
        optuna.delete_study(study_name=name, storage=url)


CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from pathlib import Path
from helpers import make_runs
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import storage as storage_module
from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.study.definitions import Budget, study_definition_from_dict
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.run import run_study
from hpo_nowcast.data.windows import prepare_data

objective_module.train = lambda *args, **kwargs: time.sleep(600)  # a trial that never ends
config = RunConfig(data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
                   model=ModelConfig(hidden_units=8, dropout=0.1),
                   training=TrainingConfig(batch_size=64, threads=1))
definition = study_definition_from_dict(
    {{"sampler": "grid", "pruner": "none", "space": {{"hidden_units": {{"choices": [4, 8]}}}}}})
plan = StudyPlan("killed", config, definition, "grid", Budget("tiny", 2, 2, 4), 0,
                 {url!r}, Path({folder!r}))
run_study(plan, prepare_data(config.data, make_runs()), None, None, progress=False)
"""


@pytest.mark.slow
def test_a_killed_worker_leaves_a_stale_trial_that_runs_again(tmp_path, monkeypatch):
    import os
    import signal
    import subprocess
    import sys

    from helpers import make_runs

    from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig

    url = default_storage_url(tmp_path)
    script = tmp_path / "child.py"
    tests = str(Path(__file__).parent)
    script.write_text(CHILD.format(tests=tests, url=url, folder=str(tmp_path / "killed")))
    child = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                trials = optuna.load_study(study_name="killed", storage=url).trials
            except KeyError:
                trials = []
            if any(t.state.name == "RUNNING" for t in trials):
                break
            time.sleep(0.5)
        else:
            pytest.fail("the child never started a trial")
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
    monkeypatch.setattr(storage_module, "HEARTBEAT_SECONDS", 1)
    monkeypatch.setattr(storage_module, "GRACE_SECONDS", 1)
    time.sleep(4)  # past the heartbeat and its grace (2 s) since the child's last beat
    config = RunConfig(
        data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
        model=ModelConfig(hidden_units=8, dropout=0.1),
        training=TrainingConfig(batch_size=64, threads=1),
    )
    definition = study_definition_from_dict(
        {"sampler": "grid", "pruner": "none", "space": {"hidden_units": {"choices": [4, 8]}}}
    )
    plan = StudyPlan("killed", config, definition, "grid", TINY_BUDGET, 0, url, tmp_path / "killed")
    study = run_study(plan, prepare_data(config.data, make_runs()), None, None, progress=False)
    states = sorted(t.state.name for t in study.trials)
    assert states == ["COMPLETE", "COMPLETE", "FAIL"]  # the stale one failed, its retry ran
    done = sorted(t.params["hidden_units"] for t in study.trials if t.state.name == "COMPLETE")
    assert done == [4, 8]


def test_where_a_study_trains_is_not_part_of_its_fingerprint(tmp_path, tiny_config, data):
    definition = study_definition_from_dict({"space": {"hidden_units": {"choices": [4, 8]}}})
    cpu = plan_for(tmp_path, tiny_config, "grid", definition)
    gpu = plan_for(tmp_path, tiny_config.replace("training", accelerator="gpu"), "grid", definition)
    assert cpu.fingerprint(data) == gpu.fingerprint(data)


ORPHAN = """
import multiprocessing, sys, time
from hpo_nowcast.study.processes import exit_with_parent

def worker(path):
    exit_with_parent(every_s=0.2)
    open(path, "w").write(str(multiprocessing.current_process().pid))
    time.sleep(600)  # a trial that never ends

if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    context.Process(target=worker, args=(sys.argv[1],)).start()
    time.sleep(600)
"""


@pytest.mark.slow
def test_a_worker_ends_when_the_process_that_started_it_is_killed(tmp_path):
    """A study's worker whose parent dies without clean-up (SIGKILL, or SIGTERM) ends too,
    instead of training on as an orphan."""
    import os
    import signal
    import subprocess
    import sys

    script, pid_file = tmp_path / "parent.py", tmp_path / "worker.pid"
    script.write_text(ORPHAN)
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file)])
    try:
        deadline = time.time() + 60
        while not (pid_file.is_file() and pid_file.read_text()) and time.time() < deadline:
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                os.kill(worker, 0)  # still there?
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the worker outlived its parent")
    finally:
        if parent.poll() is None:
            parent.kill()


@pytest.mark.parametrize("sampler", ["tpe", "random", "nsga2"])
def test_a_resumed_study_does_not_draw_its_first_points_again(
    tmp_path, tiny_config, data, monkeypatch, sampler
):
    # A sampler seeded again as in the first run drew the first run's start-up points again.
    monkeypatch.setattr(
        objective_module,
        "objective",
        lambda trial, plan, data: trial.suggest_float("dropout", 0.05, 0.5),
    )
    definition = study_definition_from_dict(
        {
            "sampler": sampler,
            "n_startup_trials": 8,
            "pruner": "none",
            "space": {"dropout": {"low": 0.05, "high": 0.5}},
        }
    )
    plan = plan_for(tmp_path, tiny_config, sampler, definition, name=sampler)
    run_study(plan, data, n_trials=3, timeout=None, progress=False)
    study = run_study(plan, data, n_trials=6, timeout=None, progress=False)  # a new sampler
    assert len({t.params["dropout"] for t in study.trials}) == 6
    (tmp_path / "again").mkdir()
    fresh = plan_for(tmp_path / "again", tiny_config, sampler, definition, name=sampler)
    first = run_study(fresh, data, n_trials=3, timeout=None, progress=False)
    assert [t.params for t in first.trials] == [t.params for t in study.trials[:3]]  # seeded


STOPPED_STUDY = """
import sys, time
sys.path.insert(0, {tests!r})
from pathlib import Path
from helpers import make_runs
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import storage as storage_module
from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.errors import interrupt_on_stop_signals
from hpo_nowcast.study.definitions import Budget, study_definition_from_dict
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.run import run_study
from hpo_nowcast.data.windows import prepare_data

if __name__ == "__main__":
    interrupt_on_stop_signals()  # as the command line does
    config = RunConfig(data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
                       model=ModelConfig(hidden_units=8, dropout=0.1),
                       training=TrainingConfig(batch_size=64, threads=1))
    definition = study_definition_from_dict(
        {{"sampler": "grid", "pruner": "none", "space": {{"hidden_units": {{"choices": [4, 8]}}}}}})
    never_ending = Budget("long", max_epochs=100000, patience=100000, train_stride=4)
    plan = StudyPlan("stopped", config, definition, "grid", never_ending, 0,
                     {url!r}, Path({folder!r}))
    try:
        run_study(plan, prepare_data(config.data, make_runs()), None, None, progress=False,
                  jobs=2)
    except KeyboardInterrupt:
        sys.exit(130)
"""


@pytest.mark.slow
def test_kill_pid_stops_a_study_and_its_workers_their_trials_interrupted(tmp_path):
    """`kill PID` reaches the parent only: its workers, training on, are interrupted in
    turn, so the parent neither waits for their trials to end nor leaves them running. (A
    scheduler's SIGTERM to the whole process group: the same pool, study.processes, whose
    test of it is refit's, tests/test_refit.py.)"""
    import os
    import signal
    import subprocess
    import sys

    url = default_storage_url(tmp_path)
    script = tmp_path / "stopped.py"
    tests = str(Path(__file__).parent)
    script.write_text(STOPPED_STUDY.format(tests=tests, url=url, folder=str(tmp_path / "s")))
    parent = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                trials = optuna.load_study(study_name="stopped", storage=url).trials
            except KeyError:
                trials = []
            if sum(t.state.name == "RUNNING" for t in trials) == 2:
                break
            time.sleep(0.5)
        else:
            pytest.fail("the workers never started their trials")
        time.sleep(3)  # into their trainings (Lightning's)
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=60) == 130
    finally:
        if parent.poll() is None:
            os.killpg(parent.pid, signal.SIGKILL)
    trials = optuna.load_study(study_name="stopped", storage=url).trials
    assert [t.state.name for t in trials] == ["FAIL", "FAIL"]
    assert all(t.user_attrs.get("interrupted") for t in trials)  # run again on resume
