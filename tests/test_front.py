"""Two-objective studies: validation loss against nowcast latency, the front, and picking a
model for a time budget."""

import dataclasses
import json
import math

import optuna
import pytest
from helpers import plan_for

from hpo_nowcast.config import ModelConfig
from hpo_nowcast.errors import ConfigError, NowcastError
from hpo_nowcast.onboard import latency
from hpo_nowcast.study.definitions import make_sampler, study_definition_from_dict
from hpo_nowcast.study.front import fastest_near_best, front_table, pareto_front, within_budget
from hpo_nowcast.study.plan import open_study, window_shape
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.tables import summarize, trials_table

TWO = {
    "sampler": "tpe",
    "n_startup_trials": 3,
    "objectives": ["val_loss", "latency"],
    "pruner": "none",
    "keep_best": 1,
    "space": {"num_layers": {"low": 1, "high": 2}, "hidden_units": {"low": 4, "high": 24}},
}
# ms = 1 + 1000 * GFLOP + 0 * steps: deterministic, and far apart for these sizes
COST = latency.CostModel(1.0, 1000.0, 0.0, "eager", latency.machine_id())


@pytest.fixture(autouse=True)
def eager_and_few_repeats(monkeypatch):
    """Measure with the eager program (no ONNX export per trial) and few repeats."""
    monkeypatch.setattr(latency, "runtime_name", lambda: "eager")
    measure = latency.measure_latency
    monkeypatch.setattr(
        "hpo_nowcast.study.objective.measure_latency",
        lambda model: measure(model, samples=8, repeats=3),
    )


def two_objective_plan(tmp_path, config, data, **changes):
    definition = study_definition_from_dict({**TWO, **changes})
    plan = plan_for(tmp_path, config, "tpe", definition, name="two")
    path = tmp_path / "cost.json"
    path.write_text(json.dumps({"shape": list(window_shape(data)), "model": COST.to_dict()}))
    return dataclasses.replace(plan, cost_model_file=path)


def test_the_work_counts_the_encoder_per_realization_once_a_mask_acts_on_it():
    shape = (10, 10, 25, 30)
    one = latency.nowcast_work(latency.architecture(ModelConfig(hidden_units=100), shape))
    two = latency.nowcast_work(
        latency.architecture(ModelConfig(num_layers=2, hidden_units=100), shape)
    )
    # one layer: the encoder (25 steps x 2 x (10 + 100) x 300) once, the decoder per realization
    assert one.flops == 25 * 2 * 110 * 300 + 200 * 2 * 100 * 300 + 6000 * 2 * 100 * (300 + 10)
    # two layers: the second layer's input mask makes the encoder run per realization
    encoder = 25 * 2 * (110 + 200) * 300
    decoder = 200 * 2 * 100 * 300 + 6000 * 2 * 100 * 300 + 6000 * 2 * 200 * 300
    assert two.flops == 200 * encoder + decoder + 6000 * 2 * 100 * 10
    assert (one.steps, two.steps) == (55, 110)


def test_definitions_refuse_what_two_objectives_cannot_do():
    with pytest.raises(ConfigError, match="objectives"):
        study_definition_from_dict({**TWO, "objectives": ["latency"]})
    with pytest.raises(ConfigError, match="pruner: none with two objectives"):
        study_definition_from_dict({**TWO, "pruner": "median"})
    with pytest.raises(ConfigError, match="one objective only"):
        study_definition_from_dict({**TWO, "sampler": "gp"})
    sampler = make_sampler("nsga2", 8, seed=0)
    assert isinstance(sampler, optuna.samplers.NSGAIISampler)


@pytest.mark.slow
def test_a_two_objective_study_runs_resumes_and_keeps_the_front(tmp_path, tiny_config, data):
    plan = two_objective_plan(tmp_path, tiny_config, data)
    run_study(plan, data, n_trials=4, timeout=None, progress=False)
    study = run_study(plan, data, n_trials=7, timeout=None, progress=False)  # resumes: 3 more
    complete = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(study.trials) == 7 and len(complete) == 7
    front = pareto_front(study)
    assert [t.values[0] for t in front] == sorted(t.values[0] for t in front)
    kept = {
        t.number
        for t in complete
        if (tmp_path / "two" / "checkpoints").joinpath(f"trial-{t.number}.safetensors").is_file()
    }
    assert kept == {t.number for t in front}  # keep_best is 1: the front is kept, no more
    for t in complete:
        gflop = t.user_attrs["latency_gflop"]
        assert t.values[1] == pytest.approx(COST.predict_ms(latency.Work(gflop * 1e9, 0)), 1e-3)
        assert t.user_attrs["latency"]["latency_runtime"] == "eager"
        assert (
            t.user_attrs["latency"]["latency_p99_ms"]
            >= t.user_attrs["latency"]["latency_median_ms"]
            > 0
        )
    table = trials_table(study)
    assert {"latency_ms", "measured_median_ms", "measured_p99_ms"} <= set(table.columns)
    summary = summarize(study)
    assert summary.best.number == front[0].number
    assert summary.fastest_near_best is fastest_near_best(study) or (
        summary.fastest_near_best.number == fastest_near_best(study).number
    )
    lines = summary.describe(plan.paths, plan.store)
    assert any(line.startswith("Pareto front of") for line in lines)
    assert plan.paths.front_figure.is_file() and plan.paths.front_table.is_file()
    assert study.user_attrs["front_artifact"]["trials"] == sorted(t.number for t in front)
    summary.describe(plan.paths, plan.store)  # the same front: attached once
    again = optuna.load_study(study_name="two", storage=plan.storage_url)
    assert len(optuna.artifacts.get_all_artifact_meta(again)) == 1


def test_a_trial_over_the_limit_is_pruned_before_it_trains(
    tmp_path, tiny_config, data, monkeypatch
):
    plan = two_objective_plan(
        tmp_path, tiny_config, data, space={"hidden_units": {"choices": [4, 64]}}
    )
    small = latency.architecture(ModelConfig(hidden_units=4), window_shape(data))
    limit = COST.predict_ms(latency.nowcast_work(small)) * 1.01
    plan = dataclasses.replace(plan, max_latency_ms=limit)
    trained = []
    monkeypatch.setattr(
        "hpo_nowcast.study.objective.train",
        lambda config, *a, **k: trained.append(config.model.hidden_units) or pytest.fail("trained"),
    )
    study = open_study(plan, data)
    study.enqueue_trial({"hidden_units": 64})
    run_study(plan, data, n_trials=1, timeout=None, progress=False)
    (trial,) = optuna.load_study(study_name="two", storage=plan.storage_url).trials
    assert trial.state == optuna.trial.TrialState.PRUNED and trained == []
    assert "over the limit" in trial.user_attrs["over_latency_limit"]
    assert pareto_front(study) == []


def frozen(number, loss, ms):
    return optuna.trial.create_trial(
        values=[loss, ms],
        params={"hidden_units": number + 1},
        distributions={"hidden_units": optuna.distributions.IntDistribution(1, 500)},
        user_attrs={"val_nrmse_mean": math.sqrt(loss)},
    )


def hand_built_front():
    study = optuna.create_study(directions=["minimize", "minimize"])
    # (loss, predicted ms): trials 0, 1, 2, 3 are the front; 4 is dominated by 1
    for number, (value, ms) in enumerate(
        [(1.0, 1.0), (0.5, 4.0), (0.3, 9.0), (0.2, 30.0), (0.6, 5.0)]
    ):
        study.add_trial(frozen(number, value, ms))
    return study


def test_max_latency_takes_the_most_accurate_front_trial_measured_within_it():
    study = hand_built_front()
    front = pareto_front(study)
    assert [t.number for t in front] == [3, 2, 1, 0]
    # here the measurement says trial 2 is slower than its prediction: 11 ms
    measured = {3: 28.0, 2: 11.0, 1: 4.5, 0: 1.2}
    chosen, tried = within_budget(front, lambda t: measured[t.number], max_latency_ms=10)
    assert chosen.number == 1
    assert tried == [(3, None), (2, 11.0), (1, 4.5)]  # 3: predicted over 2x, not measured
    chosen, _ = within_budget(front, lambda t: measured[t.number], max_latency_ms=30)
    assert chosen.number == 3
    assert within_budget(front, lambda t: measured[t.number], max_latency_ms=1)[0] is None
    table = front_table(study)
    assert list(table.trial) == [3, 2, 1, 0]
    from hpo_nowcast.study.lookups import best_trials

    assert [t.number for t in best_trials(study, 2)] == [3, 2]  # --top 2 of evaluate, refit
    assert fastest_near_best(study).number == 3  # none other within 5 % of 0.2


def test_export_with_a_latency_budget_names_each_measurement(monkeypatch):
    from hpo_nowcast.study import export

    study = hand_built_front()
    lines = []
    monkeypatch.setattr(export, "model_source", lambda s, t, store, seed=None: (t.number, ""))
    monkeypatch.setattr(export, "load_checkpoint", lambda number: type("C", (), {"model": number}))
    speeds = {3: 28.0, 2: 11.0, 1: 4.5, 0: 1.2}
    monkeypatch.setattr(
        latency, "measure_latency", lambda n: latency.Latency(speeds[n], speeds[n] * 1.2, "x", 40)
    )
    assert (
        export.pick_for_latency(study, None, max_latency_ms=10, announce=lines.append).number == 1
    )
    assert lines[0].startswith("trial 2: measured 13.20 ms p99 (11.00 ms median;")
    assert lines[0].endswith(": over 10 ms")
    assert lines[1].startswith("trial 1: measured 5.40 ms p99 (4.50 ms median;")
    assert lines[1].endswith(": within 10 ms")
    assert lines[-1] == "took trial 1: the most accurate with a p99 within 10 ms"
    with pytest.raises(NowcastError, match="no trial on the front .* within 1 ms p99"):
        export.pick_for_latency(study, None, max_latency_ms=1, announce=lines.append)


def test_a_latency_budget_holds_at_the_p99_not_the_median(monkeypatch):
    """An on-board budget must hold at the tail: a model whose median is within it but whose
    p99 is over it is refused, and the next, faster one is taken."""
    from hpo_nowcast.study import export

    study = hand_built_front()
    lines = []
    monkeypatch.setattr(export, "model_source", lambda s, t, store, seed=None: (t.number, ""))
    monkeypatch.setattr(export, "load_checkpoint", lambda number: type("C", (), {"model": number}))
    # (median, p99): trial 2 is over at both; trial 1 has a median of 4.5 ms, under a 5 ms
    # budget, and a p99 of 9 ms, over it (the 2 ms case of trial 42: 1.8 ms median, 3.5 p99)
    timings = {3: (28.0, 30.0), 2: (5.5, 7.0), 1: (4.5, 9.0), 0: (1.2, 1.6)}
    monkeypatch.setattr(latency, "measure_latency", lambda n: latency.Latency(*timings[n], "x", 40))
    assert export.pick_for_latency(study, None, max_latency_ms=5, announce=lines.append).number == 0
    assert [line.split(":")[0] for line in lines[:-1]] == ["trial 2", "trial 1", "trial 0"]
    assert lines[1].startswith("trial 1: measured 9.00 ms p99 (4.50 ms median;")
    assert lines[1].endswith(": over 5 ms")
    assert lines[-1] == "took trial 0: the most accurate with a p99 within 5 ms"
    # no trial's p99 is within 1.5 ms, though trial 0's median is: none is taken
    with pytest.raises(NowcastError, match=r"within 1.5 ms p99 here \(3: over 2x, unmeasured, "):
        export.pick_for_latency(study, None, max_latency_ms=1.5, announce=lines.append)


def test_the_packaged_two_objective_space_loads_and_a_limit_needs_it(tmp_path, capsys):
    from hpo_nowcast.cli import main
    from hpo_nowcast.study.definitions import load_study_definition

    definition = load_study_definition("wide-latency")
    assert definition.objectives == ("val_loss", "latency") and definition.pruner == "none"
    arguments = ["study", "--runs", str(tmp_path), "--max-latency-ms", "5", "--no-progress"]
    assert main(arguments) == 2
    assert "--max-latency-ms needs a study with the latency objective" in capsys.readouterr().err


def test_the_cost_model_is_fitted_once_per_machine_and_refitted_elsewhere(tmp_path, monkeypatch):
    monkeypatch.setattr(latency, "REFERENCES", ((1, 4), (1, 8), (2, 4), (2, 8)))
    fits = []
    fit = latency.fit_cost_model

    def counted(shape, **options):
        fits.append(shape)
        return fit(shape, repeats=3, **options)

    monkeypatch.setattr(latency, "fit_cost_model", counted)
    path, shape = tmp_path / "cost.json", (3, 3, 8, 5)
    model = latency.cost_model(path, shape)
    assert len(model.fitted_on) == 4 and model.runtime == "eager"
    assert latency.cost_model(path, shape) == model and len(fits) == 1  # kept, not refitted
    raw = json.loads(path.read_text())
    raw["model"]["machine"] = "another machine"
    path.write_text(json.dumps(raw))
    latency.cost_model(path, shape)
    assert len(fits) == 2
