"""A grid point runs exactly once, however many processes join the study, and when."""

import multiprocessing
import time
import warnings

import optuna
import pytest
from helpers import TINY_BUDGET, plan_for, postgres_or_skip

from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import storage as storage_module
from hpo_nowcast.study import workers as workers_module
from hpo_nowcast.study.definitions import study_definition_from_dict
from hpo_nowcast.study.grid_once import enqueue_missing_grid_points
from hpo_nowcast.study.plan import StudyPlan, open_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.tables import trials_table

GRID = study_definition_from_dict(
    {
        "sampler": "grid",
        "pruner": "none",
        "space": {"hidden_units": {"choices": [4, 6, 8]}, "dropout": {"choices": [0.1, 0.3]}},
    }
)
POINTS = {(p["hidden_units"], p["dropout"]) for p in GRID.grid()}


def quick_objective(trial, plan, data):
    """Stands in for training: the tests are about who runs which point, not the networks."""
    params = {d.name: d.suggest(trial) for d in plan.definition.space}
    if STARTED is not None and not STARTED.is_set():
        # Each process holds its first trial until the other has started one, so that the
        # two really run side by side however slowly either of them starts.
        STARTED.set()
        OTHER_STARTED.wait(120)
    time.sleep(0.05)
    return params["hidden_units"] * params["dropout"]


STARTED = OTHER_STARTED = None  # events, set in each study process


def join_study(plan, data, started, other_started):
    global STARTED, OTHER_STARTED
    STARTED, OTHER_STARTED = started, other_started
    objective_module.objective = quick_objective
    run_study(plan, data, None, None, progress=False)


def run_side_by_side(plan, data, first_begins_alone: bool):
    context = multiprocessing.get_context("spawn")
    started = [context.Event(), context.Event()]
    processes = []
    for mine, other in ((0, 1), (1, 0)):
        process = context.Process(
            target=join_study, args=(plan, data, started[mine], started[other])
        )
        process.start()
        processes.append(process)
        if first_begins_alone and mine == 0 and not started[0].wait(120):
            pytest.fail("the first process never started a trial")
    for process in processes:
        process.join(180)
    assert [p.exitcode for p in processes] == [0, 0]
    assert all(e.is_set() for e in started)  # both ran trials, side by side


def assert_each_point_ran_once(plan):
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert sorted((t.params["hidden_units"], t.params["dropout"]) for t in complete) == sorted(
        POINTS
    )
    assert len(trials_table(study)) == len(POINTS)  # what the study command shows and counts
    skipped = [t for t in study.trials if t not in complete]
    assert all(t.state.name == "PRUNED" and t.user_attrs["skipped"] for t in skipped)
    return study


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def grid_plan(request, tmp_path, tiny_config):
    if request.param == "sqlite":
        yield plan_for(tmp_path, tiny_config, "grid", GRID, name="grid")
        return
    url = postgres_or_skip()
    name = f"pytest-grid-{time.time_ns()}"
    yield StudyPlan(name, tiny_config, GRID, "grid", TINY_BUDGET, 0, url, tmp_path / name)
    optuna.delete_study(study_name=name, storage=url)


@pytest.mark.slow
def test_a_second_study_command_joining_a_running_grid_runs_each_point_once(grid_plan, data):
    run_side_by_side(grid_plan, data, first_begins_alone=True)
    assert_each_point_ran_once(grid_plan)


@pytest.mark.slow
@pytest.mark.parametrize(
    "grid_plan", ["sqlite"], indirect=True
)  # the claim is storage-neutral; its race is tested on both below
def test_two_processes_that_both_enqueued_the_grid_run_each_point_once(grid_plan, data):
    study = open_study(grid_plan, data)
    for point in GRID.grid() * 2:  # as when two commands start at the same moment
        study.enqueue_trial(point)
    run_side_by_side(grid_plan, data, first_begins_alone=False)
    study = assert_each_point_ran_once(grid_plan)
    skipped = [t.user_attrs["skipped"] for t in study.trials if t.state.name == "PRUNED"]
    duplicates = [why for why in skipped if why.startswith("a duplicate of trial")]
    assert len(duplicates) == len(POINTS)  # each second copy ended as skipped
    # A process that saw a point waiting may ask just after the other took the last one:
    # that trial ends at once, skipped, with no point to run (at most once per process).
    dry = [why for why in skipped if why not in duplicates]
    assert len(dry) <= 2 and all(why == "no grid point was waiting" for why in dry)


def start_at_the_same_moment(plan, data, barrier, claim):
    """A study command that reads the trials when the other one does, then enqueues."""
    objective_module.objective = quick_objective
    enqueue, waited = optuna.Study.enqueue_trial, []

    def enqueue_once_both_have_read(study, *args, **kwargs):
        if not waited:  # both processes have read the empty study: now both enqueue
            waited.append(barrier.wait(120))
        return enqueue(study, *args, **kwargs)

    optuna.Study.enqueue_trial = enqueue_once_both_have_read  # this spawned process only
    if not claim:  # the code before the fix: a trial runs whatever point it was given
        objective_module.claim_grid_point = lambda trial: None
    run_study(plan, data, n_trials=None, timeout=None, progress=False)


def run_started_at_the_same_moment(plan, data, claim=True):
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(2)  # both read an empty study, so both enqueue every point
    processes = [
        context.Process(target=start_at_the_same_moment, args=(plan, data, barrier, claim))
        for _ in range(2)
    ]
    for process in processes:
        process.start()
    for process in processes:
        process.join(180)
    assert [p.exitcode for p in processes] == [0, 0]
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    enqueued = [t for t in study.trials if t.system_attrs.get("fixed_params")]
    assert len(enqueued) == 2 * len(POINTS)  # the race happened: every point twice
    return study


def test_two_study_commands_started_at_the_same_moment_run_each_point_once(grid_plan, data):
    run_started_at_the_same_moment(grid_plan, data)
    assert_each_point_ran_once(grid_plan)


@pytest.mark.slow
@pytest.mark.parametrize(
    "grid_plan", ["sqlite"], indirect=True
)  # proves the race is real; once is enough
def test_the_same_moment_without_the_claim_runs_points_twice(grid_plan, data):
    # Proves the hook forces the race on both storages: without the claim at trial start, as
    # before the fix, both copies of a point run.
    study = run_started_at_the_same_moment(grid_plan, data, claim=False)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    runs = [(t.params["hidden_units"], t.params["dropout"]) for t in complete]
    assert set(runs) == POINTS and len(runs) > len(POINTS)


ENQUEUED = 60


def take_enqueued_trials(url, name, taken):
    """Ask for trials until the queue is empty; put the numbers of the enqueued ones taken."""
    study = optuna.load_study(study_name=name, storage=storage_module.open_storage(url))
    numbers = []
    while (number := study.ask().number) < ENQUEUED:
        numbers.append(number)
    taken.put(numbers)


@pytest.mark.slow
@pytest.mark.parametrize(
    "grid_plan", ["sqlite"], indirect=True
)  # SQLite's missing FOR UPDATE; PostgreSQL has it
def test_two_processes_never_take_the_same_enqueued_trial(grid_plan, data):
    # Optuna takes an enqueued trial with SELECT ... FOR UPDATE, which SQLite ignores.
    study = open_study(grid_plan, data)
    for number in range(ENQUEUED):
        study.enqueue_trial({"hidden_units": number}, skip_if_exists=False)
    context = multiprocessing.get_context("spawn")
    taken = context.Queue()
    processes = [
        context.Process(
            target=take_enqueued_trials, args=(grid_plan.storage_url, grid_plan.name, taken)
        )
        for _ in range(2)
    ]
    for process in processes:
        process.start()
    numbers = [n for _ in processes for n in taken.get(timeout=180)]
    for process in processes:
        process.join(60)
    assert sorted(numbers) == list(range(ENQUEUED))


@pytest.mark.slow
def test_a_point_enqueued_twice_runs_once_in_one_process(tmp_path, tiny_config, data, monkeypatch):
    monkeypatch.setattr(objective_module, "objective", quick_objective)
    plan = plan_for(tmp_path, tiny_config, "grid", GRID)
    study = open_study(plan, data)
    for point in GRID.grid() * 2:
        study.enqueue_trial(point)
    run_study(plan, data, None, None, progress=False)
    study = assert_each_point_ran_once(plan)
    duplicate = next(t for t in study.trials if t.user_attrs.get("skipped"))
    assert duplicate.user_attrs["skipped"].startswith("a duplicate of trial")
    assert duplicate.params == {}  # it sampled nothing
    assert enqueue_missing_grid_points(study, GRID) == 0  # skipped copies are no visits


def test_a_grid_run_with_no_waiting_point_samples_nothing(tmp_path, tiny_config, data):
    plan = plan_for(tmp_path, tiny_config, "grid", GRID)
    study = open_study(plan, data)  # nothing enqueued: as when another process took the last
    workers_module.optimize(study, plan, data, 2, None, progress=False)
    assert study.trials == []
    # Should a trial start anyway (the last point taken between the look and the ask), it
    # ends at once, stops the study, samples nothing and is no visit of any point.
    study.optimize(lambda trial: objective_module.run_trial(trial, plan, data), n_trials=3)
    (trial,) = study.trials
    assert trial.state.name == "PRUNED" and trial.params == {}
    assert trial.user_attrs["skipped"] == "no grid point was waiting"
    assert len(trials_table(study)) == 0
    assert enqueue_missing_grid_points(study, GRID) == len(POINTS)


def add_stale_trial(study, point):
    """A FAIL trial of ``point`` as a stale run leaves it: no reason recorded by our code."""
    distributions = {
        name: optuna.distributions.CategoricalDistribution(list(d.choices))
        for name, d in zip(point, GRID.space, strict=True)
    }
    study.add_trial(
        optuna.create_trial(
            state=optuna.trial.TrialState.FAIL,
            params=point,
            distributions=distributions,
            system_attrs={"fixed_params": point},
        )
    )


@pytest.mark.slow
def test_a_point_that_keeps_killing_its_worker_is_done_after_its_retries(
    tmp_path, tiny_config, data, monkeypatch
):
    monkeypatch.setattr(objective_module, "objective", quick_objective)
    plan = plan_for(tmp_path, tiny_config, "grid", GRID)
    study = open_study(plan, data)
    point = GRID.grid()[0]
    add_stale_trial(study, point)
    # Each stale run goes through the storage's own retry callback, as fail_stale_trials does;
    # a worker takes the retry and dies again.
    retry = storage_module.open_storage(plan.storage_url).get_heartbeat_stale_trial_callback()
    while True:
        retry(study, study.trials[-1])
        if not study.get_trials(states=(optuna.trial.TrialState.WAITING,)):
            break
        with warnings.catch_warnings():  # ask and tell without optimize's heartbeat
            warnings.simplefilter("ignore")
            study.tell(study.ask(), state=optuna.trial.TrialState.FAIL)
    assert len(study.trials) == 1 + storage_module.STALE_RETRIES
    run_study(plan, data, None, None, progress=False)
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    runs = [t for t in study.trials if t.params == point]
    assert [t.state.name for t in runs] == ["FAIL"] * (1 + storage_module.STALE_RETRIES)
    table = trials_table(study)
    given_up = table[table.trial == runs[-1].number].iloc[0]
    assert given_up.reason.startswith(f"stale {1 + storage_module.STALE_RETRIES} times")
    assert (table.state == "COMPLETE").sum() == len(POINTS) - 1
    assert enqueue_missing_grid_points(study, GRID) == 0


@pytest.mark.slow
def test_a_retried_stale_trial_is_no_duplicate_of_the_trial_it_retries(
    tmp_path, tiny_config, data, monkeypatch
):
    monkeypatch.setattr(objective_module, "objective", quick_objective)
    plan = plan_for(tmp_path, tiny_config, "grid", GRID)
    study = open_study(plan, data)
    point = GRID.grid()[0]
    add_stale_trial(study, point)
    storage_module.open_storage(plan.storage_url).get_heartbeat_stale_trial_callback()(
        study, study.trials[0]
    )
    run_study(plan, data, None, None, progress=False)
    study = optuna.load_study(study_name=plan.name, storage=plan.storage_url)
    runs = [t for t in study.trials if t.params == point]
    assert [t.state.name for t in runs] == ["FAIL", "COMPLETE"]
    assert runs[1].system_attrs["failed_trial"] == runs[0].number
    assert not any(t.user_attrs.get("skipped") for t in study.trials)
