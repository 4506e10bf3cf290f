"""refit: the study's final model, resumable, and the model evaluate and export take."""

import json
from pathlib import Path

import optuna
import pytest
from helpers import run_tiny_grid_study

from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.paths import RunPaths, portable
from hpo_nowcast.study import refit as refit_module
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import REFIT
from hpo_nowcast.study.lookups import best_trials, refit_record
from hpo_nowcast.study.refit import refit_study

STUDY = "gru-grid-quick-tiny-run"


def store(tmp_path) -> ArtifactStore:
    return ArtifactStore.of(RunPaths(tmp_path / "studies" / "runs"))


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
        refit_study(study, store(tmp_path), top=2, seeds=3, budget="quick", progress=False)
    record = refit_record(load(tmp_path), store(tmp_path))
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
    result = refit_study(
        load(tmp_path), store(tmp_path), top=2, seeds=3, budget="quick", progress=False
    )
    assert result.trained == 2 and trained == [1, 2]
    assert sorted((r.trial, r.seed) for r in result.record.runs) == sorted(
        (t.number, s) for t in best_trials(study, 2) for s in (0, 1, 2)
    )
    table = result.tables[result.record.runs[0].trial]
    assert list(table.columns) == [
        "refit mean",
        "refit std",
        "linear",
        "persistence",
        "ratio to linear",
        "best",  # the plain model of the grid has no guard: no gain column
    ]
    assert table.loc["mean"].notna().all()
    path = load(tmp_path).user_attrs[REFIT]  # relative to the runs root
    assert path == f"{STUDY}/refit/refit.json"
    assert json.loads((tmp_path / "studies" / "runs" / path).read_text())["budget"] == "quick"
    for run in result.record.runs:  # each refit model trained at the refit budget, its seed
        checkpoint = load_checkpoint(run.checkpoint)
        assert checkpoint.config.training.seed == run.seed
        assert checkpoint.config.training.max_epochs == 12


@pytest.mark.slow
def test_a_refit_seed_stopped_midway_continues_from_its_saved_progress(tmp_path, monkeypatch):
    """A refit seed saves its progress (here every epoch); stopped after 3 epochs, the next
    refit continues it from epoch 3 and ends with the model of one uninterrupted training."""
    import torch

    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.models.training_state import load_training_state

    run_tiny_grid_study(tmp_path, monkeypatch)
    monkeypatch.setattr(refit_module, "REFIT_SAVE_EVERY", 1)
    real_train, continued = refit_module.train, []

    def stopped_after_3_epochs(config, data, **kwargs):
        if not continued:
            continued.append(None)
            real_train(config.replace("training", max_epochs=3), data, **kwargs)
            raise KeyboardInterrupt  # the process dies here
        continued.append(kwargs["paused"].epochs)
        return real_train(config, data, **kwargs)

    monkeypatch.setattr(refit_module, "train", stopped_after_3_epochs)
    with pytest.raises(KeyboardInterrupt):
        refit_study(load(tmp_path), store(tmp_path), top=1, seeds=2, budget="quick", progress=False)
    (saved,) = tmp_path.glob("studies/runs/*/refit/*-seed-1-progress.safetensors")
    cut_off = load_training_state(saved)
    assert cut_off.epochs == 3 and cut_off.seconds > 0
    result = refit_study(
        load(tmp_path), store(tmp_path), top=1, seeds=2, budget="quick", progress=False
    )
    assert continued[1] == 3 and not saved.exists()  # continued from epoch 3, then deleted
    run = result.record.choose(seed=1)
    trial = next(t for t in load(tmp_path).trials if t.number == run.trial)
    config = refit_module.BUDGETS["quick"].apply(refit_module.trial_config(trial, store(tmp_path)))
    config = config.replace("training", seed=1)
    whole = real_train(config, prepare_data(config.data), progress=False)
    assert (run.val_loss, run.epochs) == (whole.best_val_loss, whole.epochs)
    assert run.seconds >= round(cut_off.seconds, 1)  # both parts counted
    model = load_checkpoint(run.checkpoint).model
    for name, tensor in whole.model.state_dict().items():
        assert torch.equal(tensor, model.state_dict()[name]), name


@pytest.mark.slow
def test_evaluate_and_export_take_the_refit_model(tmp_path, monkeypatch):
    from hpo_nowcast.study.evaluate import EvaluationOptions, evaluate_study
    from hpo_nowcast.study.export import export_study_model
    from hpo_nowcast.study.lookups import load_study

    run_tiny_grid_study(tmp_path, monkeypatch)
    paths = RunPaths(tmp_path / "studies" / "runs")
    study, storage = load_study(paths, STUDY)
    result = refit_study(study, store(tmp_path), top=1, seeds=2, budget="quick", progress=False)
    chosen = result.record.choose()
    assert chosen.val_loss == min(r.val_loss for r in result.record.runs)
    study, storage = load_study(paths, STUDY)
    trial = next(t for t in study.trials if t.number == chosen.trial)
    evaluation = evaluate_study(
        study=study,
        storage=storage,
        paths=paths,
        trials=[trial],
        options=EvaluationOptions(samples=10),
        progress=False,
        announce=lambda line: None,
    )
    assert evaluation.sources[chosen.trial].startswith(
        f"refit model of trial {chosen.trial}, seed {chosen.seed}"
    )
    calibrated = load_checkpoint(evaluation.calibrated[chosen.trial])
    # the model it calibrated, by its path in the runs root (any host's export reads it so)
    assert (
        calibrated.extra["source"] == portable(chosen.checkpoint, paths.root)
        and calibrated.calibration
    )
    exported = export_study_model(
        study, paths, store(tmp_path), out=tmp_path / "m.safetensors", announce=lambda line: None
    )
    assert exported.trial == chosen.trial and exported.calibrated  # the evaluated refit model
    assert exported.taken.startswith(f"refit model of trial {chosen.trial}")
    other = export_study_model(
        study,
        paths,
        store(tmp_path),
        seed=1 - chosen.seed,
        out=tmp_path / "o.safetensors",
        announce=print,
    )
    assert f"seed {1 - chosen.seed}" in other.taken and not other.calibrated  # not evaluated


@pytest.mark.slow
def test_refit_seeds_in_worker_processes_train_the_same_models(tmp_path, monkeypatch):
    import torch

    from hpo_nowcast.study import refit

    run_tiny_grid_study(tmp_path, monkeypatch)
    seen = []  # the epoch reports the workers send, as this process shows them
    show = refit.EpochBoard.show
    monkeypatch.setattr(refit.EpochBoard, "show", lambda self, r: (seen.append(r), show(self, r)))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the workers, so the sums run in the same order
    try:
        parallel = refit_study(
            load(tmp_path), store(tmp_path), top=1, seeds=3, budget="quick", jobs=2, progress=False
        )
        parallel.path.unlink()
        reported = {(r.seed, r.epoch) for r in seen}
        for run in parallel.record.runs[1:]:  # seeds 1 and 2, trained in the workers
            assert {(run.seed, e) for e in range(1, run.epochs + 1)} <= reported
        assert all(r.best_loss <= r.val_loss and r.seconds_left_at_least >= 0 for r in seen)
        serial = refit_study(
            load(tmp_path), store(tmp_path), top=1, seeds=3, budget="quick", progress=False
        )
    finally:
        torch.set_num_threads(threads)
    assert parallel.trained == serial.trained == 3  # seed 0 the trial itself, 1 and 2 trained
    assert [(r.trial, r.seed) for r in parallel.record.runs] == [
        (r.trial, r.seed) for r in serial.record.runs
    ]
    for a, b in zip(parallel.record.runs, serial.record.runs, strict=True):
        assert a.val_loss == pytest.approx(b.val_loss, rel=1e-6)
        assert a.epochs == b.epochs


STOPPED_REFIT = """
import os, sys, time
sys.path.insert(0, {tests!r})
from pathlib import Path
from types import SimpleNamespace
from tqdm import tqdm
from helpers import make_runs
from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.models.training import train
from hpo_nowcast.study import refit
from hpo_nowcast.errors import interrupt_on_stop_signals

# module level, so the spawned workers (which import this file again) train so too
def never_ending(task, data, report=None):
    config = RunConfig(data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
                       model=ModelConfig(hidden_units=8, dropout=0.1),
                       training=TrainingConfig(batch_size=64, threads=1, max_epochs=100000,
                                               patience=100000))
    prepared = prepare_data(config.data, make_runs())
    Path({folder!r}, str(os.getpid())).touch()
    train(config, prepared, progress=False)  # Lightning's, with its own SIGTERM handler

refit.trained_as = lambda trial, config, store: False
refit.prepare_data = lambda data: None
refit._refit_one = never_ending

if __name__ == "__main__":
    interrupt_on_stop_signals()  # as the command line does
    tasks = [SimpleNamespace(trial=None, config=SimpleNamespace(data=None), store=None)
             for _ in range(3)]
    try:
        list(refit._run_tasks(tasks, bar=tqdm(disable=True), jobs=2))
    except KeyboardInterrupt:
        sys.exit(130)
"""


@pytest.mark.slow
def test_a_sigterm_to_the_process_group_stops_a_refit_and_its_worker_processes(tmp_path):
    """A scheduler's SIGTERM to the whole process group of a refit training its seeds in
    worker processes ends them at once, instead of waiting for their trainings; no worker
    takes the next seed (a seed cut off is trained again next time). (`kill PID` to the
    parent alone: the same pool, study.processes, whose test of it is the study's,
    tests/test_study.py.)"""
    import os
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "started"
    folder.mkdir()
    script = tmp_path / "stopped.py"
    tests = str(Path(__file__).parent)
    script.write_text(STOPPED_REFIT.format(folder=str(folder), tests=tests))
    parent = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.time() + 120
        while len(list(folder.iterdir())) < 2 and time.time() < deadline:
            time.sleep(0.2)
        workers = [int(p.name) for p in folder.iterdir()]
        assert len(workers) == 2, "the workers never started their trainings"
        time.sleep(2)  # into their epochs, Lightning's SIGTERM handler set
        os.killpg(parent.pid, signal.SIGTERM)
        assert parent.wait(timeout=60) == 130
    finally:
        if parent.poll() is None:
            os.killpg(parent.pid, signal.SIGKILL)
    assert len(list(folder.iterdir())) == 2  # no worker took the third seed
    for worker in workers:
        with pytest.raises(ProcessLookupError):
            os.kill(worker, 0)  # gone


def test_an_epoch_report_says_where_a_refit_model_stands():
    from hpo_nowcast.study.refit_progress import EpochReport

    report = EpochReport(
        trial=10,
        seed=2,
        epoch=23,
        val_loss=0.0031,
        best_loss=0.003,
        best_epoch=18,
        patience=20,
        max_epochs=1000,
        seconds_per_epoch=30.0,
    )
    assert report.epochs_without_improvement == 5
    assert report.seconds_left_at_least == 15 * 30.0  # early stopping after 15 more at least
    assert report.line() == (
        "trial 10 seed 2: epoch 23, best validation loss 0.00300 at epoch 18 (5/20 without "
        "improvement), 30 s per epoch, at least 8 min left"
    )


def test_a_hybrids_refit_table_shows_its_guard_and_who_wins_each_variable():
    from hpo_nowcast.study.refit_record import RefitRecord, RefitRun

    runs = [
        RefitRun(
            trial=4,
            seed=seed,
            checkpoint="",
            val_loss=0.01,
            epochs=9,
            seconds=1.0,
            test_nrmse={"heave": 1.0 + seed * 1e-4, "roll": 0.9, "ip3": 0.5, "ip5": 0.3},
            guard={"heave": 0.01, "roll": 0.6, "ip3": 1.0, "ip5": 0.9},
        )
        for seed in (0, 1)
    ]
    record = RefitRecord(
        "s",
        "paper-stride2",
        runs,
        baselines={
            "linear": {"heave": 1.0, "roll": 1.0, "ip3": 0.8, "ip5": 0.6},
            "persistence": {"heave": 3.0, "roll": 2.0, "ip3": 0.6, "ip5": 0.2},
        },
    )
    table = record.table(4)
    assert table["guard gain"].drop(index="mean").tolist() == [0.01, 0.6, 1.0, 0.9]
    assert table.loc["roll", "ratio to linear"] == pytest.approx(0.9)
    assert table["best"].drop(index="mean").tolist() == [
        "map (guard)",  # gain 0.01: the guard gave the channel to the map
        "network",
        "network",
        "persistence",  # 0.2 against the model's 0.3 and the map's 0.6
    ]
