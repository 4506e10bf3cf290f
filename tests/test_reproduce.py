"""The paper's experiment, on a tiny config: grid ladder, refit, evaluation, tables, resume."""

import json
from pathlib import Path

import pandas as pd
import pytest
from helpers import TINY_LADDER_BUDGET, write_records_config, write_runs

from hpo_nowcast.arguments import build_parser
from hpo_nowcast.config import load_config
from hpo_nowcast.data.seakeeping import VARIABLES
from hpo_nowcast.experiments.reproduce import reproduce
from hpo_nowcast.experiments.reproduce_plan import HORIZONS, PAPER_TABLE2, plan_reproduction
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study import objective as objective_module
from hpo_nowcast.study import refit as refit_module
from hpo_nowcast.study.evaluate import EvaluationOptions

GRID = """sampler: grid
pruner: none
space:
  hidden_units: {choices: [4, 6, 8]}
  dropout: {choices: [0.1, 0.3]}
"""


def tiny_plan(tmp_path, cells=("rnn", "gru")):
    write_runs(tmp_path / "runs", samples=600)
    config = load_config(write_records_config(tmp_path / "run.yaml", str(tmp_path / "runs")))
    (tmp_path / "grid.yaml").write_text(GRID)
    return plan_reproduction(
        "3.5",
        cells,
        config=config,
        budget=TINY_LADDER_BUDGET,  # 6 points -> 2 -> 1 finalist
        grid=tmp_path / "grid.yaml",
        seeds=2,
        evaluation=EvaluationOptions(samples=4, train_stride=4, validation_stride=2),
    )


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """A reproduction killed in the first cell's rung 1, then run again to its end."""
    tmp_path = tmp_path_factory.mktemp("reproduce")
    plan = tiny_plan(tmp_path)
    paths = RunPaths(tmp_path / "studies")
    real_train, calls = objective_module.train, []

    def killed_in_rung_1(config, data, **kwargs):
        calls.append(1)
        if len(calls) == 7:  # rung 0 trained all 6 points
            raise SystemExit(1)  # what Lightning does on Ctrl-C
        return real_train(config, data, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(objective_module, "train", killed_in_rung_1)
        with pytest.raises(KeyboardInterrupt):
            reproduce(plan, paths, tmp_path / "results", progress=False)
    killed = json.loads((paths.reproduction(plan.horizon) / "reproduce.json").read_text())
    refits = []
    real_refit_train = refit_module.train
    with pytest.MonkeyPatch.context() as patch:

        def counted(config, data, **kwargs):
            refits.append(config.training.seed)
            return real_refit_train(config, data, **kwargs)

        patch.setattr(refit_module, "train", counted)
        result = reproduce(plan, paths, tmp_path / "results", progress=False)
    return tmp_path, plan, paths, result, refits, killed["cells"]["rnn"]["seconds"]


@pytest.mark.slow
def test_a_killed_reproduction_resumes_and_runs_no_grid_point_twice(reproduced):
    tmp_path, plan, paths, result, _, killed_call = reproduced
    import optuna

    storage = optuna.storages.RDBStorage(paths.storage_url)
    for cell in plan.cells:
        study = optuna.load_study(study_name=result.record.cells[cell]["study"], storage=storage)
        ran = [
            (t.user_attrs["point"], t.user_attrs["rung"])
            for t in study.trials
            if not t.user_attrs.get("interrupted")
        ]
        assert len(ran) == len(set(ran)) == 6 + 2 + 1
    # The killed call's seconds count: the run's time is the sum of the calls that made it.
    assert 0 < killed_call["grid"] < result.record.cells["rnn"]["seconds"]["grid"]
    assert set(result.grid.cell) == {"rnn", "gru"} and len(result.grid) == 12
    assert result.grid.winner.sum() == 2


@pytest.mark.slow
def test_the_refit_trains_only_the_new_seeds_the_finalist_is_seed_0(reproduced):
    _, plan, _, result, refits, _ = reproduced
    assert refits == [1, 1]  # seed 0 of each cell is its winning finalist, not trained again
    winners = result.grid[result.grid.winner]
    for cell in plan.cells:
        rows = result.refit[result.refit.cell == cell]
        assert sorted(rows.seed) == [0, 1]
        finalist = winners[winners.cell == cell].iloc[0]
        assert rows[rows.seed == 0].val_loss.iloc[0] == pytest.approx(finalist.val_loss)


@pytest.mark.slow
def test_the_reproduction_writes_table_2_figures_and_a_copy_for_committing(reproduced):
    tmp_path, plan, paths, result, *_ = reproduced
    table2 = pd.read_csv(result.report.parent / "table2.csv", index_col=0)
    assert [c for c in table2.columns if c.startswith("test")] == [
        "test RNN",
        "test GRU",
        "test persistence",
        "test linear",
    ]
    assert list(table2.index) == ["a", "b", "c", "mean"]
    assert table2.loc["mean", "test GRU"] == pytest.approx(
        result.table2.loc["mean", ("test", "GRU")], rel=1e-3
    )
    copy = tmp_path / "results" / "reproduce-3.5"
    for name in ("table2.csv", "cells.csv", "grid.csv", "refit.csv", "reproduce.md"):
        assert (copy / name).is_file(), name
    assert (copy / "fig5-examples.png").is_file()
    record = json.loads((copy / "reproduce.json").read_text())
    assert set(record["cells"]) == {"rnn", "gru"}
    text = result.report.read_text()
    assert "to the tuned linear map" in text and "summed over resumed calls" in text
    cells = pd.read_csv(copy / "cells.csv", index_col="cell")
    assert list(cells.index) == ["RNN", "GRU"]
    for cell in plan.cells:
        row, mean = cells.loc[cell.upper()], result.table2.loc["mean"]
        winner = result.grid[result.grid.winner & (result.grid.cell == cell)].iloc[0]
        assert row["best point"].startswith(f"1 x {int(winner.hidden_units)}, dropout")
        assert row["to persistence"] == pytest.approx(
            mean[("test", cell.upper())] / mean[("test", "persistence")], rel=1e-3
        )
        assert row["test NRMSE mean"] == pytest.approx(mean[("test", cell.upper())], rel=1e-3)


@pytest.mark.slow
def test_a_finished_reproduction_runs_nothing_again(reproduced, monkeypatch):
    tmp_path, plan, paths, result, *_ = reproduced

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(objective_module, "train", no_training)
    monkeypatch.setattr(refit_module, "train", no_training)
    again = reproduce(plan, paths, None, progress=False)
    assert again.table2.equals(result.table2) and again.results is None


@pytest.mark.slow
def test_a_report_gone_from_the_runs_root_is_evaluated_again_without_training(
    reproduced, monkeypatch
):
    tmp_path, plan, paths, result, *_ = reproduced
    record = json.loads((paths.reproduction(plan.horizon) / "reproduce.json").read_text())
    report = Path(record["cells"][plan.cells[0]]["evaluated"]["report"])
    (report / "forecasts.npz").unlink()  # as a carried runs root leaves it out

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(objective_module, "train", no_training)
    monkeypatch.setattr(refit_module, "train", no_training)
    again = reproduce(plan, paths, None, progress=False)
    assert (report / "forecasts.npz").is_file()
    pd.testing.assert_frame_equal(again.table2, result.table2, rtol=1e-6)


@pytest.mark.slow
def test_a_cell_whose_results_are_committed_is_not_run_again(reproduced, monkeypatch):
    """A fresh clone has the committed results and no run state: it takes the finished cells
    from their committed tables, trains nothing, and leaves the committed figures alone."""
    tmp_path, plan, _, result, *_ = reproduced
    copy = tmp_path / "results" / "reproduce-3.5"
    for cell in plan.cells:
        assert sorted(p.name for p in (copy / "cells" / cell).iterdir()) == sorted(
            ["grid.csv", "nrmse.csv", "record.json", "refit.csv"]
        )
    figure = (copy / "fig5-examples.png").stat().st_mtime_ns

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(objective_module, "train", no_training)
    monkeypatch.setattr(refit_module, "train", no_training)
    lines = []
    fresh = RunPaths(tmp_path / "fresh-clone-runs")
    again = reproduce(plan, fresh, tmp_path / "results", progress=False, announce=lines.append)
    assert [line.split(":")[0] for line in lines] == list(plan.cells)
    assert all("taken from its committed results" in line for line in lines)
    pd.testing.assert_frame_equal(again.table2, result.table2)
    assert again.cells.equals(result.cells)
    assert (copy / "fig5-examples.png").stat().st_mtime_ns == figure  # not redrawn
    # A part of other settings (another study) is not taken: the cell would run.
    record = json.loads((copy / "cells" / "rnn" / "record.json").read_text())
    from hpo_nowcast.experiments.reproduce_report import read_cell_part

    assert read_cell_part(copy / "cells" / "rnn", record["study"]) is not None
    assert read_cell_part(copy / "cells" / "rnn", "another-study") is None


def test_the_horizons_match_their_committed_configs():
    root = Path(__file__).resolve().parents[1]
    for horizon, file in (("20", "embedded-20s.yaml"), ("3.5-runs", "embedded-runs.yaml")):
        assert HORIZONS[horizon].config().data == load_config(root / "configs" / file).data
    assert list(PAPER_TABLE2) == [*VARIABLES, "mean"]


def test_a_strided_reproduction_trains_grid_and_refit_on_every_nth_window(tmp_path):
    plan = plan_reproduction("20", ("gru",), train_stride=4)
    assert plan.budget.train_stride == plan.refit_budget.train_stride == 4
    assert plan.budget.ladder is not None and plan.refit_budget.ladder is None
    assert plan.refit_budget.name == "paper-stride4"
    assert plan.study_plan("gru", RunPaths(tmp_path)).name == ("gru-grid-paper-stride4-ladder-20s")
    assert plan_reproduction("20").refit_budget.name == "paper"  # the paper's, unstrided


def test_a_shorter_rung_0_is_its_own_study_and_the_refit_keeps_the_paper_budget(tmp_path):
    plan = plan_reproduction("3.5", ("rnn",), train_stride=2, rung_epochs=4)
    assert plan.budget.ladder.rung_epochs == 4 and plan.budget.ladder.finalists == 6
    assert plan.budget.name == "paper-stride2-ladder-r4"
    assert plan.refit_budget.name == "paper-stride2" and plan.refit_budget.ladder is None
    assert plan.study_plan("rnn", RunPaths(tmp_path)).name == "rnn-grid-paper-stride2-ladder-r4"
    assert plan_reproduction("3.5", rung_epochs=40).budget == plan_reproduction("3.5").budget
    assert plan_reproduction("3.5", rung_epochs=8).budget.fingerprint() != (
        plan_reproduction("3.5").budget.fingerprint()
    )


def test_the_accelerator_moves_grid_refit_and_evaluation_but_names_no_new_study(tmp_path):
    plan = plan_reproduction("20", ("gru",), accelerator="auto")
    assert plan.config.training.accelerator == plan.evaluation.accelerator == "auto"
    on_cpu = plan_reproduction("20", ("gru",))
    assert on_cpu.config.training.accelerator == on_cpu.evaluation.accelerator == "cpu"
    paths = RunPaths(tmp_path)
    assert plan.study_plan("gru", paths).name == on_cpu.study_plan("gru", paths).name
    args = build_parser().parse_args(["reproduce", "--accelerator", "gpu"])
    assert args.accelerator == "gpu"


def test_a_damaged_committed_cell_is_one_line_naming_it(tmp_path):
    from hpo_nowcast.errors import NowcastError
    from hpo_nowcast.experiments.reproduce_report import CELL_FILES, read_cell_part

    for name in CELL_FILES:
        (tmp_path / name).write_text("a\n1\n")
    assert read_cell_part(tmp_path / "absent", "s") is None
    with pytest.raises(NowcastError, match=r"record\.json: damaged"):
        read_cell_part(tmp_path, "s")
    (tmp_path / "record.json").write_text('{"study": "other", "evaluated": {}}')
    assert read_cell_part(tmp_path, "s") is None  # of other settings: not taken
