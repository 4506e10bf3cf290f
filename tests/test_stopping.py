"""A study that stops once its regret bound is below the objective's noise."""

import argparse

import optuna
import pytest

from hpo_nowcast.study.stopping import MIN_TRIALS, Noise, StopBelowNoise, replay


def quadratic(trial):
    x = trial.suggest_float("x", -1.0, 1.0)
    return (x - 0.3) ** 2 + 1.0


def test_the_noise_is_a_number_or_a_share_of_the_best_value():
    assert Noise.parse("0.0002") == Noise(0.0002)
    assert Noise.parse("3%") == Noise(0.03, relative=True) and Noise.parse("3%").at(2.0) == 0.06
    for bad in ("a lot", "0", "-1%"):
        with pytest.raises(argparse.ArgumentTypeError):
            Noise.parse(bad)


def test_a_study_stops_once_the_bound_is_below_the_noise_and_not_before():
    loud = StopBelowNoise(Noise(10.0))  # far above any improvement left: stops at once
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(quadratic, n_trials=40, callbacks=[loud])
    assert len(study.trials) == MIN_TRIALS  # never before min_trials complete trials
    assert study.user_attrs["stopped_below_noise"]["noise"] == 10.0
    quiet = StopBelowNoise(Noise(1e-9))  # below anything the bound can reach on 20 trials
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(quadratic, n_trials=20, callbacks=[quiet])
    assert len(study.trials) == 20
    # Replayed on a finished study's trials, the rule says where it would have stopped.
    assert replay(loud, study.trials) == MIN_TRIALS and replay(quiet, study.trials) is None
    stop, bound, noise = quiet.should_stop(study.trials)
    assert not stop and 0 < bound and noise == 1e-9


@pytest.mark.slow
def test_the_study_command_stops_below_the_noise_and_a_rerun_starts_no_trial(
    tmp_path, monkeypatch, capsys
):
    """With a noise no study can get under, the command stops after its 10th trial of the 24
    asked for; run again, it starts none."""
    from helpers import write_records_config, write_runs

    from hpo_nowcast.cli import main
    from hpo_nowcast.study import run as run_module

    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    write_records_config(
        tmp_path / "run.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    (tmp_path / "tiny.yaml").write_text(
        "sampler: random\npruner: none\nspace:\n  hidden_units: {low: 4, high: 8}\n"
    )
    study = ["study", "--sampler", "random", "--config", "run.yaml", "--space", "tiny.yaml"]
    study += ["--n-trials", "24", "--stop-below-noise", "1000%", "--no-progress"]
    assert main(study) == 0
    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/studies/runs/studies.db")
    name = optuna.get_all_study_summaries(storage)[0].study_name
    assert len(optuna.load_study(study_name=name, storage=storage).trials) == MIN_TRIALS
    monkeypatch.setattr(run_module, "run_trials", no_trial)
    assert main(study) == 0


def no_trial(*args, **kwargs):
    raise AssertionError("a stopped study started a trial")
