"""Grid against Bayesian optimization: the numbers of the table, and the command end to end."""

import math
import shutil

import pandas as pd
import pytest
from helpers import write_records_config, write_runs

from hpo_nowcast.cli import main
from hpo_nowcast.study import compare
from hpo_nowcast.study.compare import NOT_REACHED, RunHistory, comparison_table

NAN = math.nan


def history(sampler, values, space="paper", seed=0, cpu=10.0):
    return RunHistory(sampler, space, seed, f"{sampler}-{space}-{seed}", tuple(values), cpu)


def test_trials_to_reach_the_grid_best_and_not_reached_runs():
    grid = history("grid", [0.5, 0.3, 0.4, 0.2, 0.6])  # its best, 0.2, at trial 4
    runs = [
        history("tpe", [0.4, NAN, 0.2, 0.1], seed=0),  # reaches 0.2 at trial 3 (2 is pruned)
        history("tpe", [0.3, 0.25, 0.21, 0.22], seed=1),  # never does
        history("tpe", [0.19], seed=2),  # at trial 1
    ]
    assert runs[0].trials_to_reach(0.2) == 3 and math.isinf(runs[1].trials_to_reach(0.2))
    assert runs[0].best_within(2) == 0.4 and runs[0].best_within(24) == 0.1
    table = comparison_table([grid, *runs], within=3).set_index("sampler")
    assert table.loc["grid", "trials to grid best (median)"] == "4"
    tpe = table.loc["tpe"]
    assert tpe["reached grid best"] == "2/3"
    assert tpe["trials to grid best (median)"] == "3"  # median of 1, 3 and not reached
    assert tpe["trials to grid best (range)"] == f"1 to {NOT_REACHED}"
    assert tpe["best in 3 trials (median)"] == "0.20000"  # of 0.2, 0.21 and 0.19
    assert tpe["CPU s in all"] == 30


def test_a_median_of_mostly_unreached_runs_is_not_reached():
    grid = history("grid", [0.1])
    runs = [history("random", [0.5], seed=s) for s in range(2)] + [
        history("random", [0.05], seed=2)
    ]
    table = comparison_table([grid, *runs]).set_index("sampler")
    assert table.loc["random", "trials to grid best (median)"] == NOT_REACHED
    assert table.loc["random", "reached grid best"] == "1/3"


@pytest.mark.slow
def test_compare_command_writes_table_runs_and_figure(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "records")
    write_records_config(
        tmp_path / "run.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    spaces = tmp_path / "spaces"  # tiny stand-ins for the packaged definitions
    spaces.mkdir()
    (spaces / "paper-grid.yaml").write_text(
        "sampler: grid\npruner: none\nspace:\n  hidden_units: {choices: [4, 8]}\n"
    )
    for name in ("paper-space", "wide-space"):
        (spaces / f"{name}.yaml").write_text(
            "sampler: tpe\nn_startup_trials: 1\npruner: median\n"
            "space:\n  hidden_units: {low: 4, high: 8}\n"
        )
    monkeypatch.setattr(compare, "GRID", spaces / "paper-grid.yaml")
    monkeypatch.setattr(
        compare, "SPACES", {s: spaces / f"{s}-space.yaml" for s in ("paper", "wide")}
    )
    args = ["compare", "--config", "run.yaml", "--seeds", "2", "--samplers", "tpe", "random"]
    assert main([*args, "--n-trials", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "[9/9] gru-random-quick-wide-seed1: random, wide space, seed 1" in out
    folder = tmp_path / "studies" / "runs" / "compare-gru-quick"
    table = pd.read_csv(folder / "comparison.csv")
    assert list(zip(table["sampler"], table["space"], strict=True)) == [
        ("grid", "paper"),
        ("tpe", "paper"),
        ("tpe", "wide"),
        ("random", "paper"),
        ("random", "wide"),
    ]
    assert (table["runs"] == [1, 2, 2, 2, 2]).all() and (table["CPU s in all"] >= 0).all()
    runs = pd.read_csv(folder / "runs.csv")
    assert len(runs) == 9 and (runs["trials"] == [2] + [2] * 8).all()
    assert (folder / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| sampler" in (folder / "comparison.md").read_text()
    # Run again: every study is finished, so nothing trains and the table is the same.
    assert main([*args, "--n-trials", "2", "--no-progress"]) == 0
    assert pd.read_csv(folder / "comparison.csv").equals(table)
    # Report only, with a sampler never run: it is left out, and nothing trains.
    assert main([*args, "gp", "--n-trials", "2", "--report-only"]) == 0
    assert "gru-gp-quick: gp, paper space, seed 0: not run yet, left out" in capsys.readouterr().out
    assert "gp" not in set(pd.read_csv(folder / "comparison.csv")["sampler"])
    # Each finished study is a small file beside the table; a fresh clone with the folder and
    # no storage takes the studies from there and trains nothing.
    assert len(list((folder / "studies").glob("*.json"))) == 9
    committed = tmp_path / "committed"
    shutil.copytree(folder, committed)
    shutil.rmtree(tmp_path / "studies")
    monkeypatch.setattr("hpo_nowcast.study.compare.run_study", trained_again)
    assert main([*args, "--n-trials", "2", "--no-progress", "--out", str(committed)]) == 0
    assert "finished, taken from" in capsys.readouterr().out
    assert pd.read_csv(committed / "comparison.csv").equals(table)


def trained_again(*args, **kwargs):
    raise AssertionError("a committed study was run again")


def test_a_history_leaves_out_skipped_and_interrupted_trials():
    import optuna

    study = optuna.create_study()
    attrs = ({}, {"skipped": "a duplicate"}, {"interrupted": True}, {})
    for value, user_attrs in zip((0.3, 0.1, 0.05, 0.2), attrs, strict=True):
        study.add_trial(
            optuna.trial.create_trial(
                params={}, distributions={}, value=value, user_attrs=user_attrs
            )
        )
    history = compare.RunHistory.of(study, "tpe", "paper", 0)
    assert history.values == (0.3, 0.2)  # a skipped or interrupted trial is no result


def test_a_damaged_committed_study_is_one_line_naming_it(tmp_path):
    from hpo_nowcast.errors import NowcastError

    compare.save_part(tmp_path, history("tpe", [0.3, NAN]), fingerprint="abc")
    loaded = compare.load_part(tmp_path, "tpe-paper-0", "abc")
    assert loaded.values[0] == 0.3 and math.isnan(loaded.values[1])
    assert compare.load_part(tmp_path, "tpe-paper-0", "other settings") is None
    assert compare.load_part(tmp_path, "never-run", "abc") is None
    (tmp_path / "tpe-paper-0.json").write_text("{ half a fi")
    with pytest.raises(NowcastError, match=r"tpe-paper-0\.json: not a finished study"):
        compare.load_part(tmp_path, "tpe-paper-0", "abc")
