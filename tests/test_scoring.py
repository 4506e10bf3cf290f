"""score: a saved model on other records, every window, next to its own baselines."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import write_records_config, write_runs

from hpo_nowcast.cli import main
from hpo_nowcast.config import load_config
from hpo_nowcast.errors import RecordError
from hpo_nowcast.evaluation.scoring import score_model


def trained_model(folder: Path) -> Path:
    """A tiny model trained from the CSV records of write_runs under ``folder``."""
    write_runs(folder / "runs")
    config = write_records_config(folder / "run.yaml")
    out = folder / "out"
    assert main(["train", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    return out


def test_a_model_is_scored_on_every_window_of_other_records(tmp_path, capsys):
    out = trained_model(tmp_path)
    write_runs(tmp_path / "other", n_runs=2, samples=600, seed=7)  # another sea, 10 -> 5 Hz
    records = write_records_config(tmp_path / "other.yaml", folder="other")
    result = score_model(out / "model.safetensors", load_config(records).data)
    assert result.runs == ("run1", "run2")
    assert result.windows == 2 * (300 - 15 + 1)  # every window of both runs, no split
    assert list(result.table.columns) == ["model", "linear", "persistence"]
    assert result.table.notna().all().all() and "ridge" in result.linear
    capsys.readouterr()
    csv = tmp_path / "score.csv"
    arguments = ["--model", str(out / "model.safetensors"), "--config", str(records)]
    assert main(["score", *arguments, "--out", str(csv)]) == 0
    printed = capsys.readouterr().out
    assert "every one scored" in printed and csv.is_file()
    # the result's command and the package versions it ran with, beside it; train's too
    for result, command in ((csv, "score"), (out / "nrmse.csv", "train")):
        versions = json.loads(result.with_name(f"{result.stem}-versions.json").read_text())
        assert versions["command"].startswith(f"hpo-nowcast {command} --")
        assert {"commit", "python", "torch", "optuna", "numpy"} <= set(versions)
    assert "on board: each run streamed in time order through the Nowcaster" in printed
    table = pd.read_csv(csv, index_col=0)
    assert list(table.columns) == ["model", "on board", "linear", "persistence"]
    # a plain model has no safety: the Nowcaster serves its deterministic forecast, as offline
    np.testing.assert_allclose(table["on board"], table["model"], rtol=1e-4)
    assert main(["score", "--config", str(records)]) == 2
    assert "--model PATH or --study NAME" in capsys.readouterr().err


def test_with_three_runs_or_more_a_linear_map_of_the_records_themselves_is_scored(tmp_path):
    """The best a user could do with these records alone: each run predicted by a linear map
    fitted on the others (its ridge tuned on one of them), never on itself."""
    out = trained_model(tmp_path)
    write_runs(tmp_path / "other", n_runs=3, samples=600, seed=7)
    records = load_config(write_records_config(tmp_path / "other.yaml", folder="other")).data
    result = score_model(out / "model.safetensors", records)
    assert list(result.table.columns) == [
        "model",
        "linear",
        "persistence",
        "linear (these records)",
    ]
    here = result.table["linear (these records)"]
    assert here.notna().all() and not np.allclose(here, result.table["linear"])


def test_other_records_must_carry_the_models_variables(tmp_path):
    out = trained_model(tmp_path)
    other = tmp_path / "two"
    other.mkdir()
    t = np.arange(300) / 10.0
    np.savetxt(
        other / "r.csv", np.column_stack([t, t, t]), delimiter=",", header="time,a,b", comments=""
    )
    with pytest.raises(RecordError, match="unknown variable .c."):
        score_model(
            out / "model.safetensors",
            load_config(write_records_config(tmp_path / "two.yaml", folder="two")).data,
        )
