"""One study, many processes: the study's trial total kept, and samplers that differ."""

import threading
import time
import uuid

import numpy as np
import optuna
import pytest
from helpers import plan_for, postgres_or_skip

from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study.definitions import make_sampler, study_definition_from_dict
from hpo_nowcast.study.grid_once import counts_for_total
from hpo_nowcast.study.plan import connect_study, open_study
from hpo_nowcast.study.run import run_study

RANDOM = study_definition_from_dict(
    {
        "sampler": "random",
        "pruner": "none",
        "space": {"dropout": {"low": 0.05, "high": 0.5}},
    }
)


def sleeping_objective(trial, plan, data):
    """Trains nothing: a trial that takes a moment, so that the commands overlap."""
    time.sleep(0.05)
    return trial.suggest_float("dropout", 0.05, 0.5)


@pytest.mark.parametrize("storage", ["sqlite", "postgresql"])
def test_three_commands_with_n_trials_12_run_12_trials_in_all(
    tmp_path, tiny_config, data, monkeypatch, storage
):
    """Each command counts 12 to run when it starts; the slots keep the study's total."""
    monkeypatch.setattr(objective_module, "objective", sleeping_objective)
    plan = plan_for(tmp_path, tiny_config, "random", RANDOM, name=f"total-{uuid.uuid4().hex[:8]}")
    if storage == "postgresql":
        plan = plan.__class__(**{**plan.__dict__, "storage_url": postgres_or_skip()})
    open_study(plan, data)  # created once: the three commands join it
    start = threading.Barrier(3)

    def command():
        start.wait()
        run_study(plan, data, n_trials=12, timeout=None, progress=False)

    threads = [threading.Thread(target=command) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    trials = connect_study(plan, worker=0).get_trials(deepcopy=False)
    assert sum(counts_for_total(t) for t in trials) == 12
    assert all(t.state.name == "COMPLETE" for t in trials if counts_for_total(t))
    skipped = [t for t in trials if not counts_for_total(t)]
    assert all("the study has its 12 trials" in t.user_attrs["skipped"] for t in skipped)
    # Run again: the total is reached, nothing starts.
    assert len(run_study(plan, data, n_trials=12, timeout=None, progress=False).trials) == len(
        trials
    )


@pytest.mark.parametrize("sampler", ["random", "tpe"])
def test_two_commands_opening_one_empty_study_propose_different_points(
    tmp_path, tiny_config, sampler
):
    """Of two commands that open an empty study at once, one creates it and samples with
    the seed; the other joins with fresh entropy, recorded, so its draws can be replayed."""
    space = {"dropout": {"low": 0.05, "high": 0.5}}
    definition = study_definition_from_dict({"sampler": sampler, "pruner": "none", "space": space})
    plan = plan_for(tmp_path, tiny_config, sampler, definition, name=sampler)
    first = connect_study(plan, worker=0, create=True)  # creates it
    second = connect_study(plan, worker=0, create=True)  # finds it: joins

    def draws(study, count=4):
        values = []
        for _ in range(count):
            trial = study.ask()
            values.append(trial.suggest_float("dropout", 0.05, 0.5))
            study.tell(trial, values[-1])
        return values

    ours, theirs = draws(first), draws(second)
    assert not set(ours) & set(theirs)
    (record,) = [v for k, v in second.user_attrs.items() if k.startswith("sampler:")]
    assert record["seed"] == 0 and record["joined_at_trial"] == 0
    seed = int(np.random.SeedSequence([0, 0, record["entropy"]]).generate_state(1)[0])
    replayed = optuna.create_study(sampler=make_sampler(sampler, 8, seed))
    assert draws(replayed) == theirs  # the recorded entropy replays the joiner's draws
    (tmp_path / "again").mkdir()
    fresh = connect_study(
        plan_for(tmp_path / "again", tiny_config, sampler, definition, name=sampler),
        worker=0,
        create=True,
    )
    assert draws(fresh) == ours  # the creator's stream: the seed's, from scratch every time
