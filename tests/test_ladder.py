"""The grid's synchronous ladder: promotion, continuation, order independence and resume."""

import dataclasses
import math

import pytest
from helpers import TINY_LADDER_BUDGET, make_runs

from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.models.training import train
from hpo_nowcast.study import ladder as ladder_module
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study.definitions import (
    BUDGETS,
    Ladder,
    apply_params,
    load_study_definition,
    study_definition_from_dict,
)
from hpo_nowcast.study.ladder import RungResult, ladder_state
from hpo_nowcast.study.plan import StudyPlan, plan_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import default_storage_url
from hpo_nowcast.study.tables import trials_table

GRID = study_definition_from_dict(
    {
        "sampler": "grid",
        "pruner": "none",
        "space": {
            "hidden_units": {"choices": [4, 6, 8]},
            "dropout": {"choices": [0.1, 0.2, 0.3]},
        },
    }
)
CONFIG = RunConfig(
    data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
    model=ModelConfig(cell="gru", hidden_units=8, dropout=0.1),
    training=TrainingConfig(batch_size=64, threads=1),
)


def ladder_plan(folder, name="ladder"):
    return StudyPlan(
        name,
        CONFIG,
        GRID,
        "grid",
        TINY_LADDER_BUDGET,
        0,
        default_storage_url(folder),
        folder / name,
    )


def outcome(study):
    """What a ladder decides: each point's last rung, loss and epochs, and the finalists."""
    table = trials_table(study)
    rows = [(r.point, r.rung, r.val_loss, r.epochs) for r in table.itertuples()]
    return rows, sorted(table.point[table.state == "COMPLETE"])


@pytest.fixture(scope="module")
def data():
    return prepare_data(CONFIG.data, make_runs())


@pytest.fixture(scope="module")
def climbed(tmp_path_factory, data):
    """One ladder run to its end, that the other tests compare with."""
    folder = tmp_path_factory.mktemp("climbed")
    plan = ladder_plan(folder)
    return plan, run_study(plan, data, None, None, progress=False)


def result(point, value, rung=0, trial=None):
    return RungResult(point, rung, value, point if trial is None else trial)


def test_a_rung_promotes_the_best_third_rounded_up_ties_to_the_grid_order():
    ladder = Ladder(rung_epochs=1, reduction=3, finalists=1)
    assert ladder.sizes(7) == [7, 3, 1] and Ladder().sizes(24) == [24, 12, 6]
    values = [0.5, 0.2, 0.2, math.nan, 0.1, 0.9, 0.2]  # ties at 0.2; point 3 failed (nan)
    results = [result(p, None if math.isnan(v) else v) for p, v in enumerate(values)]
    incomplete = ladder_state(ladder, 7, results[:-1])
    assert incomplete.current.number == 0 and incomplete.current.waiting == (6,)
    assert len(incomplete.rungs) == 1  # rung 1 waits for all of rung 0
    state = ladder_state(ladder, 7, reversed(results))  # the order results came in: none
    assert state.rungs[1].points == (1, 2, 4)  # ceil(7 / 3) = 3: 0.1, then 0.2 x2 by order
    assert state.current.number == 1 and not state.finished
    rung1 = [result(p, v, rung=1, trial=10 + p) for p, v in ((1, 0.15), (2, 0.05), (4, 0.08))]
    state = ladder_state(ladder, 7, results + rung1)
    assert state.rungs[2].points == (2,) and state.rungs[2].final
    assert state.needed() == {12}  # only the finalist's rung-1 state is still to continue
    failed = [result(p, None) for p in range(7)]
    assert ladder_state(ladder, 7, failed).finished  # no point left to promote


@pytest.mark.slow
def test_the_ladder_promotes_continues_and_reports_every_point(climbed, data):
    plan, study = climbed
    trials = study.get_trials(deepcopy=False)
    assert len(trials) == 9 + 3 + 1  # one trial per (point, rung), none run twice
    by_rung = {k: [t for t in trials if t.user_attrs["rung"] == k] for k in range(3)}
    rung0 = sorted(by_rung[0], key=lambda t: (t.value, t.user_attrs["point"]))
    promoted = sorted(t.user_attrs["point"] for t in rung0[:3])  # ceil(9 / 3)
    assert sorted(t.user_attrs["point"] for t in by_rung[1]) == promoted
    finalist = min(by_rung[1], key=lambda t: (t.value, t.user_attrs["point"]))
    (final,) = by_rung[2]
    assert final.user_attrs["point"] == finalist.user_attrs["point"]
    for t in (*by_rung[1], final):  # each continues its own point's trial of the rung before
        before = next(b for b in trials if b.number == t.user_attrs["continues"])
        assert before.params == t.params and before.user_attrs["rung"] == t.user_attrs["rung"] - 1
    assert {t.state.name for t in (*by_rung[0], *by_rung[1])} == {"PRUNED"}
    assert final.state.name == "COMPLETE" and study.best_trial.number == final.number
    assert [t.user_attrs["epochs"] for t in (rung0[0], by_rung[1][0])] == [1, 2]
    rows, finalists = outcome(study)
    assert [r[0] for r in rows] == list(range(9)) and finalists == [final.user_attrs["point"]]
    last_rung = {t.user_attrs["point"]: t for t in sorted(trials, key=lambda t: t.number)}
    for point, rung, loss, _ in rows:  # every point: the loss of the last rung it reached
        assert (rung, loss) == (last_rung[point].user_attrs["rung"], last_rung[point].value)
        assert loss is not None and math.isfinite(loss)
    assert not list((plan.folder / "rungs").glob("*.safetensors"))  # all continued or out
    assert [p.name for p in (plan.folder / "checkpoints").iterdir()] == [
        f"trial-{final.number}.safetensors"
    ]


def test_each_rung_runs_its_costliest_points_first(climbed):
    """Workers that take a rung's long trials first leave less idle at the rung's end."""
    _, study = climbed
    trials = sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)
    rung0 = [t for t in trials if t.user_attrs["rung"] == 0]
    units = [t.params["hidden_units"] for t in rung0]
    assert units == sorted(units, reverse=True)  # layers x units squared, ties in grid order
    points = [t.user_attrs["point"] for t in rung0]
    assert points == sorted(points, key=lambda p: (-units[points.index(p)], p))
    seconds = {t.number: t.user_attrs["train_seconds"] for t in rung0}
    rung1 = [seconds[t.user_attrs["continues"]] for t in trials if t.user_attrs["rung"] == 1]
    assert rung1 == sorted(rung1, reverse=True)  # the seconds their rung 0 took


@pytest.mark.slow
def test_a_continued_rung_trains_on_from_the_rung_before(climbed, data):
    """A point's loss after rung 1 is that of one uninterrupted training of 2 epochs, and not
    that of 1 epoch from scratch (what training the extra epoch alone would give)."""
    _, study = climbed
    trial = next(t for t in study.trials if t.user_attrs["rung"] == 1)
    config = TINY_LADDER_BUDGET.apply(apply_params(CONFIG, trial.params))
    one_run = train(config.replace("training", max_epochs=2), data, progress=False)
    scratch = train(config.replace("training", max_epochs=1), data, progress=False)
    assert trial.value == one_run.best_val_loss != scratch.best_val_loss


@pytest.mark.slow
def test_the_ladder_does_not_depend_on_the_order_rung_0_ran_in(
    climbed, data, tmp_path, monkeypatch
):
    backwards = property(
        lambda rung: tuple(p for p in reversed(rung.points) if p not in rung.results)
    )
    monkeypatch.setattr(ladder_module.Rung, "waiting", backwards)
    study = run_study(ladder_plan(tmp_path), data, None, None, progress=False)
    first = {t.user_attrs["point"]: t.number for t in study.trials if t.user_attrs["rung"] == 0}
    assert first[8] == 0 and first[0] == 8  # the points really ran the other way round
    assert outcome(study) == outcome(climbed[1])


@pytest.mark.slow
def test_a_killed_ladder_resumes_without_running_a_point_twice(
    climbed, data, tmp_path, monkeypatch
):
    plan = ladder_plan(tmp_path)
    study = run_study(plan, data, 9, None, progress=False)  # rung 0 only, then it stops
    assert len(study.trials) == 9 and not (tmp_path / "ladder" / "checkpoints").exists()
    # the 3 promoted points' states wait for rung 1; the other 6 are gone
    assert len(list((tmp_path / "ladder" / "rungs").glob("*.safetensors"))) == 3
    real_train, calls = objective_module.train, []

    def interrupted_once(config, data, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise SystemExit(1)  # what Lightning does on Ctrl-C, in rung 1's second trial
        return real_train(config, data, **kwargs)

    monkeypatch.setattr(objective_module, "train", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        run_study(plan, data, None, None, progress=False)
    monkeypatch.setattr(objective_module, "train", real_train)
    study = run_study(plan, data, None, None, progress=False)
    ran = [(t.user_attrs["point"], t.user_attrs["rung"]) for t in study.trials]
    interrupted = [t for t in study.trials if t.user_attrs.get("interrupted")]
    assert len(interrupted) == 1 and interrupted[0].user_attrs["rung"] == 1
    assert len(ran) == 9 + 3 + 1 + 1 and len(set(ran)) == 13  # only the interrupted ran again
    assert outcome(study) == outcome(climbed[1])
    assert len(run_study(plan, data, None, None, progress=False).trials) == 14  # all done


def test_a_ladder_budget_is_for_the_grid_and_fingerprints_apart(
    tmp_path, monkeypatch, capsys, data
):
    from hpo_nowcast.cli import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="budget paper-ladder: rungs of the grid's points"):
        plan_study(CONFIG, "gru", "tpe", "paper-ladder")
    assert main(["study", "--sampler", "tpe", "--budget", "paper-ladder"]) == 2
    assert "use --sampler grid" in capsys.readouterr().err
    plan = plan_study(CONFIG, "gru", "grid", "paper-ladder")
    assert plan.name == "gru-grid-paper-ladder" and plan.budget.ladder == Ladder()
    assert "rung 0 trains every point 40 epochs" in plan.budget.describe()
    paper = StudyPlan("p", CONFIG, plan.definition, "grid", BUDGETS["paper"], 0, "", tmp_path)
    assert plan.fingerprint(data) != paper.fingerprint(data)


def test_budgets_without_a_ladder_fingerprint_as_before_ladders_existed(tiny_config):
    """Existing studies resume only while these stay: each changed hash refuses a study."""
    data = prepare_data(tiny_config.data, make_runs())
    expected = {
        ("grid", "paper-grid", "quick"): "a43112bfef14a8f3",
        ("grid", "paper-grid", "paper"): "30eafea8b1c47518",
        ("tpe", "paper-space", "quick"): "8e8fbf20119a53ab",
        ("tpe", "paper-space", "paper"): "3c9646a0426ca442",
    }
    for (sampler, space, budget), digest in expected.items():
        definition = load_study_definition(space)
        plan = StudyPlan("s", tiny_config, definition, sampler, BUDGETS[budget], 0, "", None)
        assert plan.fingerprint(data) == digest, (sampler, budget)


@pytest.mark.slow
def test_two_workers_climb_the_same_ladder(climbed, data, tmp_path):
    """Each rung split between two worker processes: the same rungs, losses and finalists."""
    study = run_study(ladder_plan(tmp_path), data, None, None, progress=False, jobs=2)
    assert len(study.trials) == 9 + 3 + 1
    assert outcome(study) == outcome(climbed[1])


@pytest.mark.slow
def test_a_finalist_stopped_midway_continues_from_its_saved_progress(
    climbed, data, tmp_path, monkeypatch
):
    """A finalist saves its progress (here every epoch); stopped after 3 of its epochs, its
    rerun continues from epoch 3, not from the rung before, and the ladder ends as one run."""
    monkeypatch.setattr(objective_module, "FINALIST_SAVE_EVERY", 1)
    plan = ladder_plan(tmp_path)
    real_train, continued = objective_module.train, []

    def stopped_after_3_epochs(config, data, **kwargs):
        if kwargs.get("save_progress") and not continued:
            continued.append(None)
            real_train(config.replace("training", max_epochs=3), data, **kwargs)
            raise SystemExit(1)  # what Lightning does on Ctrl-C
        if kwargs.get("save_progress"):
            continued.append(kwargs["paused"])
            resumed.append(real_train(config, data, **kwargs))
            return resumed[-1]
        return real_train(config, data, **kwargs)

    resumed = []
    monkeypatch.setattr(objective_module, "train", stopped_after_3_epochs)
    with pytest.raises(KeyboardInterrupt):
        run_study(plan, data, None, None, progress=False)
    assert len(list((tmp_path / "ladder" / "rungs").glob("point-*-progress.safetensors"))) == 1
    study = run_study(plan, data, None, None, progress=False)
    saved = continued[1]
    assert saved.epochs == 3  # the rerun finalist continued from its saved epoch 3
    assert outcome(study) == outcome(climbed[1])
    assert not list((tmp_path / "ladder" / "rungs").glob("point-*-progress.safetensors"))
    # Its recorded seconds are those of both tries at its rung: before the stop and after.
    finalist = next(t for t in study.trials if t.state.name == "COMPLETE")
    before = next(t for t in study.trials if t.number == finalist.user_attrs["continues"])
    rung_before = before.user_attrs[objective_module.POINT_SECONDS]
    first_try = (saved.seconds - rung_before[0], saved.cpu_seconds - rung_before[1])
    assert first_try[0] > 0 and first_try[1] > 0
    assert finalist.user_attrs["train_seconds"] == pytest.approx(
        first_try[0] + resumed[-1].seconds, abs=0.02
    )
    assert finalist.user_attrs["cpu_seconds"] >= first_try[1]
    table = trials_table(study).set_index("point")
    point = finalist.user_attrs["point"]
    spent = sum(
        t.user_attrs["train_seconds"]
        for t in study.trials
        if t.user_attrs.get("point") == point and t.state.name != "FAIL"
    )
    assert table.loc[point, "seconds"] == pytest.approx(spent, abs=0.02)


@pytest.mark.slow
def test_a_ladder_of_only_finalists_resumes_them_from_their_progress(data, tmp_path, monkeypatch):
    """Two points and two finalists: rung 0 is the finalists' rung, and a finalist stopped
    midway continues from its saved progress there too."""
    monkeypatch.setattr(objective_module, "FINALIST_SAVE_EVERY", 1)
    grid = study_definition_from_dict(
        {"sampler": "grid", "pruner": "none", "space": {"hidden_units": {"choices": [4, 6]}}}
    )
    budget = dataclasses.replace(
        TINY_LADDER_BUDGET, ladder=dataclasses.replace(TINY_LADDER_BUDGET.ladder, finalists=2)
    )
    plan = dataclasses.replace(ladder_plan(tmp_path, "small"), definition=grid, budget=budget)
    real_train, continued = objective_module.train, []

    def stopped_after_3_epochs(config, data, **kwargs):
        if not continued:
            continued.append(None)
            real_train(config.replace("training", max_epochs=3), data, **kwargs)
            raise SystemExit(1)
        continued.append(kwargs["paused"])
        return real_train(config, data, **kwargs)

    monkeypatch.setattr(objective_module, "train", stopped_after_3_epochs)
    with pytest.raises(KeyboardInterrupt):
        run_study(plan, data, None, None, progress=False)
    study = run_study(plan, data, None, None, progress=False)
    resumed = [state.epochs for state in continued[1:] if state is not None]
    assert resumed == [3]  # the stopped finalist went on from its epoch 3, not its first
    assert sorted(t.state.name for t in study.trials if "interrupted" not in t.user_attrs) == [
        "COMPLETE",
        "COMPLETE",
    ]
