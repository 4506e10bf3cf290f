"""refit: the study's final model, resumable, and the model evaluate and export take."""

import json

import optuna
import pytest
from conftest import run_tiny_grid_study

from hpo_nowcast import refit as refit_module
from hpo_nowcast.checkpoint import load_checkpoint
from hpo_nowcast.cli import main
from hpo_nowcast.refit import REFIT_ATTRIBUTE, refit_record, refit_study

STUDY = "gru-grid-quick-tiny-run"


def load(tmp_path) -> optuna.Study:
    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/studies/runs/studies.db")
    return optuna.load_study(study_name=STUDY, storage=storage)


@pytest.mark.slow
def test_refit_trains_each_seed_once_and_resumes_after_a_kill(tmp_path, monkeypatch):
    run_tiny_grid_study(tmp_path, monkeypatch)
    study = load(tmp_path)
    real_train, calls = refit_module.train, []

    def killed_after_two(*args, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process dies here
        calls.append(args[0].training.seed)
        return real_train(*args, **kwargs)

    # Refit at the study's own budget: seed 0 of each trial is the trial itself (trained
    # exactly so), not trained again; seeds 1 and 2 train.
    monkeypatch.setattr(refit_module, "train", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        refit_study(study, top=2, seeds=3, budget="quick", progress=False)
    record = refit_record(load(tmp_path))
    assert len(record.runs) == 4  # written after each seed: 0 (the trial), 1, 2, then 0
    values = {t.number: t.value for t in study.trials}
    for run in record.runs:
        if run.seed == 0:
            assert run.val_loss == values[run.trial]
    monkeypatch.setattr(refit_module, "train", real_train)
    trained = []
    monkeypatch.setattr(
        refit_module,
        "train",
        lambda *a, **k: trained.append(a[0].training.seed) or real_train(*a, **k),
    )
    result = refit_study(load(tmp_path), top=2, seeds=3, budget="quick", progress=False)
    assert result.trained == 2 and trained == [1, 2]
    assert sorted((r.trial, r.seed) for r in result.record.runs) == sorted(
        (t.number, s) for t in refit_module.best_trials(study, 2) for s in (0, 1, 2)
    )
    table = result.tables[result.record.runs[0].trial]
    assert list(table.columns) == ["refit mean", "refit std", "linear", "persistence"]
    assert table.loc["mean"].notna().all()
    path = load(tmp_path).user_attrs[REFIT_ATTRIBUTE]
    assert json.loads(open(path).read())["budget"] == "quick"
    for run in result.record.runs:  # each refit model trained at the refit budget, its seed
        checkpoint = load_checkpoint(run.checkpoint)
        assert checkpoint.config.training.seed == run.seed
        assert checkpoint.config.training.max_epochs == 12


@pytest.mark.slow
def test_evaluate_and_export_take_the_refit_model(tmp_path, monkeypatch, capsys):
    run_tiny_grid_study(tmp_path, monkeypatch)
    assert (
        main(["refit", "--study", STUDY, "--seeds", "2", "--budget", "quick", "--no-progress"]) == 0
    )
    printed = capsys.readouterr().out
    assert "refit mean" in printed and "final model: refit model of trial" in printed
    chosen = refit_record(load(tmp_path)).choose()
    assert main(["evaluate", "--study", STUDY, "--samples", "10", "--no-progress"]) == 0
    assert f"refit model of trial {chosen.trial}, seed {chosen.seed}" in capsys.readouterr().out
    report = tmp_path / "studies" / "runs" / STUDY / "report" / f"trial-{chosen.trial}"
    calibrated = load_checkpoint(report / "model.safetensors")
    assert calibrated.extra["source"] == chosen.checkpoint and calibrated.calibration
    assert main(["export", "--study", STUDY, "--out", str(tmp_path / "m.safetensors")]) == 0
    printed = capsys.readouterr().out
    assert f"exporting trial {chosen.trial}: refit model" in printed and "note:" not in printed
    assert load_checkpoint(tmp_path / "m.safetensors").calibration  # the evaluated refit model
    other = 1 - chosen.seed
    arguments = ["--seed", str(other), "--out", str(tmp_path / "other.safetensors")]
    assert main(["export", "--study", STUDY, *arguments]) == 0
    assert f"seed {other}" in capsys.readouterr().out  # not evaluated: no calibration, a note
