"""A study's final rung: its best configurations trained again at the final model's budget,
the study's best trial among them, and refit taking that trial's model as its seed 0."""

import dataclasses

import pytest
from helpers import plan_for, write_records_config, write_runs

from hpo_nowcast.config import load_config
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import refit as refit_module
from hpo_nowcast.study.attrs import FINAL_RUNG
from hpo_nowcast.study.definitions import Budget, study_definition_from_dict
from hpo_nowcast.study.final_rung import finalists
from hpo_nowcast.study.lookups import best_trials
from hpo_nowcast.study.refit import refit_study
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.tables import trials_table

FINAL = Budget("tiny-final", max_epochs=5, patience=3, train_stride=2)


def definition(**changes):
    raw = {
        "sampler": "random",
        "pruner": "median",
        "final_rung": 2,
        "keep_best": 2,
        "space": {"hidden_units": {"low": 4, "high": 12}, "dropout": {"low": 0.05, "high": 0.4}},
    }
    return study_definition_from_dict({**raw, **changes})


def test_a_final_rung_needs_a_sampled_one_objective_study():
    with pytest.raises(ConfigError, match="final_rung"):
        definition(final_rung=-1)
    with pytest.raises(ConfigError, match="final_rung"):
        definition(objectives=["val_loss", "latency"], pruner="none")


@pytest.mark.slow
def test_the_best_configurations_train_again_and_refit_takes_the_best_as_seed_0(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    config = load_config(write_records_config(tmp_path / "run.yaml", folder="records"))
    plan = dataclasses.replace(
        plan_for(tmp_path, config, "random", definition(), name="rung"), final_budget=FINAL
    )
    data = prepare_data(plan.budget.apply(plan.config).data)  # the search's windows
    windows = []  # each trial's config's data section, and that of the windows it trains on
    real_objective_train = objective_module.train
    monkeypatch.setattr(
        objective_module,
        "train",
        lambda c, d, **k: windows.append((c.data, d.config)) or real_objective_train(c, d, **k),
    )
    study = run_study(plan, data, n_trials=4, timeout=None, progress=False)
    assert len(windows) == 6 and all(named == used for named, used in windows)
    assert sum(named.train_stride == 2 for named, _ in windows) == 2  # the rung's: refit's
    search = [t for t in study.trials if FINAL_RUNG not in t.user_attrs]
    final = [t for t in study.trials if FINAL_RUNG in t.user_attrs]
    assert len(search) == 4 and len(final) == 2
    promoted = sorted(search, key=lambda t: t.value)[:2]
    assert sorted(t.user_attrs[FINAL_RUNG] for t in final) == sorted(t.number for t in promoted)
    for trial in final:  # each the configuration it promotes, at the final budget
        source = next(t for t in search if t.number == trial.user_attrs[FINAL_RUNG])
        assert trial.params == source.params
        trained = load_checkpoint(
            tmp_path / "rung" / "checkpoints" / f"trial-{trial.number}.safetensors"
        )
        assert trained.config.training.max_epochs == 5 and trained.config.data.train_stride == 2
    # The study's best trial is the final rung's best, whatever a search trial scored, and
    # the kept checkpoints are the final rung's.
    best = min(final, key=lambda t: t.value)
    assert best_trials(study, 1)[0].number == best.number
    assert {
        t.number
        for t in study.trials
        if (tmp_path / "rung" / "checkpoints" / f"trial-{t.number}.safetensors").is_file()
    } == {t.number for t in final}
    shown = trials_table(study)
    assert shown.set_index("trial")["final_rung_of"].dropna().astype(int).to_dict() == {
        t.number: t.user_attrs[FINAL_RUNG] for t in final
    }
    again = run_study(plan, data, n_trials=4, timeout=None, progress=False)
    assert len(again.trials) == 6  # resumed: nothing more to run
    assert [t.number for t in finalists(again, 2)] == [t.number for t in promoted]
    # refit at the final rung's budget: seed 0 is the trial's own model, seed 1 trains
    trained_seeds = []
    real_train = refit_module.train
    monkeypatch.setattr(
        refit_module,
        "train",
        lambda *a, **k: trained_seeds.append(a[0].training.seed) or real_train(*a, **k),
    )
    result = refit_study(
        again, plan.store, top=1, seeds=2, budget=FINAL, paths=plan.paths, progress=False
    )
    assert trained_seeds == [1]
    seed_0 = next(r for r in result.record.runs if r.seed == 0)
    assert seed_0.trial == best.number and seed_0.val_loss == best.value
