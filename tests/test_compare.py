"""Grid, random and Bayesian search at equal compute: the budget rule, the table's numbers,
and the command end to end."""

import math
import shutil

import optuna
import pandas as pd
import pytest
from helpers import write_records_config, write_runs

from hpo_nowcast.cli import main
from hpo_nowcast.experiments import compare
from hpo_nowcast.experiments.compare import CPUBudget, RunHistory, Space, grid_budget
from hpo_nowcast.experiments.compare_report import NOT_REACHED, comparison_table, headline

NAN = math.nan


def history(method, values, cpu=None, space="paper", seed=0, params=None):
    cpu = cpu or [10.0] * len(values)
    params = params or [{"hidden_units": i} for i in range(len(values))]
    return RunHistory(
        method, space, seed, f"{method}-{space}-{seed}", tuple(values), tuple(cpu), tuple(params)
    )


def test_a_study_stops_at_the_first_trial_past_the_cpu_budget_and_that_trial_counts():
    study = optuna.create_study()
    costs = iter([40.0, 30.0, 45.0, 10.0, 10.0])

    def objective(trial):
        trial.set_user_attr("cpu_seconds", next(costs))
        return trial.suggest_float("x", 0, 1)

    study.optimize(objective, n_trials=5, callbacks=[CPUBudget(100.0)])
    assert [t.user_attrs["cpu_seconds"] for t in study.trials] == [40.0, 30.0, 45.0]
    assert CPUBudget(100.0).spent(study) == 115.0  # the trial that crossed it counts
    # The same rule cuts a history, so every run is read at one budget.
    run = history("tpe", [0.3, 0.2, 0.1, 0.05], cpu=[40.0, 30.0, 45.0, 10.0])
    assert run.within(100.0).values == (0.3, 0.2, 0.1)
    assert run.within(70.0).values == (0.3, 0.2)  # a trial that ends on the budget counts
    assert run.within(1e9).values == run.values


def test_the_budget_is_the_median_grid_seeds_cpu_seconds():
    grids = [
        history("grid", [0.1] * 3, cpu=c, seed=s) for s, c in enumerate(([1] * 3, [2] * 3, [9] * 3))
    ]
    assert grid_budget(grids) == 6.0


def test_the_grid_takes_its_points_in_an_order_drawn_from_its_seed():
    values = [0.1 * i for i in range(1, 25)]
    orders = [history("grid", values, seed=s).in_order().values for s in (0, 1)]
    assert sorted(orders[0]) == sorted(values) and orders[0] != orders[1]
    assert history("grid", values, seed=1).in_order().values == orders[1]  # drawn, not random
    assert history("tpe", values).in_order().values == tuple(values)  # samplers: as they ran


def test_cpu_seconds_to_the_grid_median_best_and_the_rank_test():
    grids = [
        history("grid", [0.5, 0.2], cpu=[10, 10], seed=0),  # best 0.2
        history("grid", [0.3, 0.4], cpu=[10, 10], seed=1),  # best 0.3
        history("grid", [0.25, 0.6], cpu=[10, 10], seed=2),  # best 0.25: the median
    ]
    budgets = {"paper": 20.0}
    tpe = [
        history("tpe", [0.3, 0.24, 0.1], cpu=[5, 5, 5], seed=0),  # reaches 0.25 at 10 s
        history("tpe", [0.3, 0.26, 0.27], cpu=[5, 5, 5], seed=1),  # never does
        history("tpe", [0.2], cpu=[25], seed=2),  # at 25 s, past the budget: it counts
    ]
    random = [history("random", [0.4, 0.35], cpu=[10, 10], seed=s) for s in range(3)]
    runs = [*grids, *tpe, *random]
    table = comparison_table(runs, budgets).set_index("method")
    row = table.loc["tpe"]
    assert row["reached grid median best"] == "2/3"
    assert row["CPU s to grid median best (median)"] == "25"  # of 10, 25 and not reached
    assert row["CPU s to grid median best (range)"] == f"10 to {NOT_REACHED}"
    assert row["best (median)"] == "0.20000"  # of 0.1, 0.26 and 0.2
    assert float(row["rank test vs random (p)"]) < 0.1  # every tpe best beats every random one
    assert table.loc["random", "rank test vs random (p)"] == ""
    line = headline(runs, budgets, "paper")
    assert "tpe 25 CPU s (median; reached in 2 of 3 seeds)" in line
    assert "random not reached" in line


def test_a_history_keeps_its_trials_and_gives_them_back_to_optuna():
    study = optuna.create_study()
    distribution = optuna.distributions.IntDistribution(4, 8)
    attrs = ({"cpu_seconds": 3.0}, {"skipped": "a duplicate"}, {"interrupted": True}, {})
    for value, user_attrs in zip((0.3, 0.1, 0.05, 0.2), attrs, strict=True):
        study.add_trial(
            optuna.trial.create_trial(
                params={"hidden_units": 5},
                distributions={"hidden_units": distribution},
                value=value,
                user_attrs=user_attrs,
            )
        )
    run = RunHistory.of(study, "tpe", "paper", 0)
    assert run.values == (0.3, 0.2) and run.cpu_seconds == (3.0, 0.0)  # no skipped, interrupted
    trials = run.frozen_trials()
    assert [t.value for t in trials] == [0.3, 0.2]
    assert trials[0].distributions == {"hidden_units": distribution}


def test_a_damaged_committed_run_is_one_line_naming_it(tmp_path):
    from hpo_nowcast.errors import NowcastError

    compare.save_part(tmp_path, history("tpe", [0.3, NAN]), fingerprint="abc")
    loaded = compare.load_part(tmp_path, "tpe-paper-0", "abc")
    assert loaded.values[0] == 0.3 and math.isnan(loaded.values[1])
    assert loaded.params == ({"hidden_units": 0}, {"hidden_units": 1})
    assert compare.load_part(tmp_path, "tpe-paper-0", "other settings") is None
    assert compare.load_part(tmp_path, "never-run", "abc") is None
    (tmp_path / "tpe-paper-0.json").write_text("{ half a fi")
    with pytest.raises(NowcastError, match=r"tpe-paper-0\.json: not a finished run"):
        compare.load_part(tmp_path, "tpe-paper-0", "abc")


@pytest.mark.slow
def test_compare_command_runs_every_method_at_the_grid_budget_and_resumes(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    write_records_config(
        tmp_path / "run.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    spaces = tmp_path / "spaces"  # a tiny stand-in for the packaged definitions
    spaces.mkdir()
    (spaces / "grid.yaml").write_text(
        "sampler: grid\npruner: none\nspace:\n  hidden_units: {choices: [4, 8]}\n"
    )
    (spaces / "space.yaml").write_text(
        "sampler: tpe\nn_startup_trials: 1\npruner: median\n"
        "space:\n  hidden_units: {low: 4, high: 8}\n"
    )
    tiny = Space("paper", str(spaces / "space.yaml"), str(spaces / "grid.yaml"))
    monkeypatch.setattr(compare, "SPACES", {"paper": tiny})
    args = ["compare", "--config", "run.yaml", "--seeds", "2", "--spaces", "paper"]
    args += ["--methods", "random", "tpe", "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "[6/6] gru-compare-quick-paper-tpe-seed1" in out
    folder = tmp_path / "studies" / "runs" / "compare-gru-quick"
    runs = pd.read_csv(folder / "runs.csv")
    assert list(runs["method"]) == ["grid", "grid", "random", "tpe", "random", "tpe"]
    assert (runs["trials"][runs["method"] == "grid"] == 2).all()
    part = {s: compare.load_part(compare_parts(folder), s, None) for s in runs["study"]}
    budget = grid_budget([part[s] for s in runs["study"][runs["method"] == "grid"]])
    for study in runs["study"][runs["method"] != "grid"]:  # ended at the first trial past it
        assert sum(part[study].cpu_seconds) >= budget > sum(part[study].cpu_seconds[:-1])
    assert (folder / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| space" in (folder / "comparison.md").read_text()
    # Every run is a small file beside the table; a fresh clone with the folder and no
    # storage takes the runs from there and trains nothing.
    assert len(list(compare_parts(folder).glob("*.json"))) == 6
    committed = tmp_path / "committed"
    shutil.copytree(folder, committed)
    shutil.rmtree(tmp_path / "studies")
    monkeypatch.setattr("hpo_nowcast.experiments.compare.run_study", trained_again)
    assert main([*args, "--out", str(committed)]) == 0
    assert "finished, taken from" in capsys.readouterr().out
    assert pd.read_csv(committed / "runs.csv").equals(runs)


def compare_parts(folder):
    from hpo_nowcast.paths import RunPaths

    return RunPaths.comparison_parts(folder)


def trained_again(*args, **kwargs):
    raise AssertionError("a committed run was run again")
