"""Run paths: one object owns them, commands record what they write, and any folder works."""

import ast
import json
import tomllib
from pathlib import Path

import optuna
import pytest
from helpers import run_tiny_grid_study, write_records_config, write_runs

from hpo_nowcast.arguments import build_parser as _parser
from hpo_nowcast.arguments import run_paths
from hpo_nowcast.cli import main
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.paths import RunPaths, StudyPaths
from hpo_nowcast.study.attrs import CALIBRATED, REPORT, RUN_FOLDER
from hpo_nowcast.study.definitions import definition_file, packaged_definitions

ROOT = Path(__file__).resolve().parents[1]
STUDY = "gru-grid-quick-tiny-run"
# Names the paths module joins into run paths; nothing else joins them.
RUN_NAMES = {"studies", "runs", "studies.db", "artifacts", "checkpoints", "refit", "report"}
RUN_NAMES |= {"exports", "train"}


def test_the_runs_root_precedence(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    default = RunPaths.resolve()
    assert default.root == tmp_path / "studies" / "runs"
    assert default.storage_url == f"sqlite:///{tmp_path}/studies/runs/studies.db"
    assert default.artifact_store == default.root / "artifacts"
    assert default.study("s") == StudyPaths(default.root / "s")
    assert default.train("gru", "t") == default.root / "train" / "gru-t"
    variable = {"HPO_NOWCAST_RUNS": str(tmp_path / "variable")}  # only the entry layer reads it
    assert run_paths(_parser().parse_args(["export", "--study", "s"]), variable).root == (
        tmp_path / "variable"
    )
    flag = _parser().parse_args(["export", "--study", "s", "--runs", "flag"])
    assert run_paths(flag, variable).root == tmp_path / "flag"  # --runs before the variable
    store = {"HPO_NOWCAST_ARTIFACTS": "s3://bucket/prefix"}
    assert run_paths(flag, store).artifact_store == "s3://bucket/prefix"
    explicit = RunPaths.resolve("flag", storage=f"sqlite:///{tmp_path}/elsewhere/my.db")
    assert explicit.storage_url == f"sqlite:///{tmp_path}/elsewhere/my.db"
    assert explicit.artifact_store == tmp_path / "elsewhere" / "artifacts"  # beside its storage
    assert explicit.study("s").folder == tmp_path / "flag" / "s"
    server = RunPaths.resolve("flag", storage="postgresql://u@host/db", artifacts="store")
    assert server.artifact_store == tmp_path / "store"
    assert RunPaths.resolve("flag", "postgresql://u@host/db").artifact_store == (
        tmp_path / "flag" / "artifacts"
    )


def test_every_command_with_paths_says_the_precedence_in_its_help(capsys):
    for command in ("study", "compare", "evaluate", "refit", "score", "export", "dashboard"):
        with pytest.raises(SystemExit):
            _parser().parse_args([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "--runs DIR" in text and "an explicit --storage or --artifacts wins" in text
        assert "then $HPO_NOWCAST_RUNS, then ./studies/runs" in text, command
    with pytest.raises(SystemExit):
        _parser().parse_args(["study", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in packaged_definitions())


def test_study_definitions_ship_in_the_package_and_load_by_name_or_path(tmp_path):
    packaged = packaged_definitions()
    assert set(packaged) == {
        "hybrid-grid",
        "hybrid-rung-space",
        "hybrid-space",
        "paper-grid",
        "paper-space",
        "wide-space",
        "wide-latency",
    }
    assert all(p.parent == ROOT / "hpo_nowcast" / "studies" for p in packaged.values())
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "studies/*.yaml" in data["package-data"]["hpo_nowcast"]
    assert not list((ROOT / "studies").glob("*.yaml"))  # one source of truth
    own = tmp_path / "mine.yaml"
    own.write_text("space:\n  dropout: {low: 0.1, high: 0.2}\n")
    assert definition_file("wide-space") == packaged["wide-space"]
    assert definition_file(str(own)) == own
    with pytest.raises(ConfigError, match="studies/wide-space.yaml: no such study file .*by name"):
        definition_file("studies/wide-space.yaml")


def joined_run_paths(path: Path) -> list[str]:
    """Where a module joins a run-folder name into a path, or spells ``studies/runs``."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    found = []
    for node in ast.walk(tree):
        parts = []
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            parts = [node.left, node.right]
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Path":
            parts = node.args
        found += [
            f"{path.name}:{p.lineno} {p.value!r}"
            for p in parts
            if isinstance(p, ast.Constant) and p.value in RUN_NAMES
        ]
        if (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and "studies/runs" in node.value
            and id(node) not in docstrings
        ):
            found.append(f"{path.name}:{node.lineno} {node.value!r}")
    return found


def test_no_run_path_is_joined_outside_the_paths_module():
    modules = [*(ROOT / "hpo_nowcast").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
    assert ROOT / "hpo_nowcast" / "paths.py" in modules and len(modules) > 20
    found = [hit for m in modules if m.name != "paths.py" for hit in joined_run_paths(m)]
    assert found == []
    assert joined_run_paths(ROOT / "hpo_nowcast" / "paths.py")  # the check sees joins


@pytest.mark.slow
def test_evaluate_out_then_export_takes_the_calibrated_model_from_any_folder(
    tmp_path, monkeypatch, capsys
):
    """evaluate --out X records X; export, run from another folder, exports the model
    calibrated there, into the study's folder; refit and train follow the runs root."""
    run_tiny_grid_study(tmp_path, monkeypatch, hidden=(4,))
    runs = tmp_path / "studies" / "runs"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("HPO_NOWCAST_RUNS", str(runs))
    write_runs(elsewhere / "records")  # records by name: this folder holds its own copy
    out = tmp_path / "my-report"
    evaluate = ["evaluate", "--study", STUDY, "--samples", "10", "--out", str(out)]
    assert main([*evaluate, "--no-progress"]) == 0
    assert (out / "trial-0" / "model.safetensors").is_file()
    assert not (runs / STUDY / "report").exists()
    capsys.readouterr()
    assert main(["export", "--study", STUDY]) == 0
    printed = capsys.readouterr().out
    assert "band calibrated" in printed and "note:" not in printed
    exported = runs / STUDY / "exports" / "trial-0.safetensors"  # the default --out
    provenance = load_checkpoint(exported).extra["provenance"]
    assert provenance["source"] == str(out / "trial-0" / "model.safetensors")
    study = optuna.load_study(study_name=STUDY, storage=f"sqlite:///{runs}/studies.db")
    assert study.user_attrs[RUN_FOLDER] == STUDY  # under the runs root: relative to it
    assert study.user_attrs[REPORT] == str(out)
    assert study.user_attrs[CALIBRATED] == {"0": str(out / "trial-0" / "model.safetensors")}
    capsys.readouterr()
    assert main(["refit", "--study", STUDY, "--budget", "quick", "--no-progress"]) == 0
    assert (runs / STUDY / "refit" / "refit.json").is_file()
    printed = capsys.readouterr().out  # the printed form: the table and the model it hands over
    assert "refit mean" in printed and "final model: refit model of trial" in printed
    config = write_records_config(elsewhere / "run.yaml", folder="records")
    assert main(["train", "--config", str(config), "--max-epochs", "1", "--no-progress"]) == 0
    (trained,) = (runs / "train").glob("gru-*/model.safetensors")
    assert load_checkpoint(trained).config.training.max_epochs == 1
    assert sorted(p.name for p in elsewhere.iterdir()) == ["records", "run.yaml"]
    capsys.readouterr()
    assert main(["export", "--study", STUDY, "--runs", str(tmp_path / "empty")]) == 2
    assert "no storage" in capsys.readouterr().err


@pytest.mark.slow
def test_a_moved_runs_root_refits_evaluates_and_exports_and_the_storage_holds_no_path(
    tmp_path, monkeypatch, capsys
):
    """The storage records paths relative to the runs root: the whole root moved (or copied,
    or mounted elsewhere on another host), refit, evaluate and export go on from there."""
    import shutil

    run_tiny_grid_study(tmp_path, monkeypatch, hidden=(4, 6))
    first = tmp_path / "studies" / "runs"
    moved = tmp_path / "moved" / "runs"
    moved.parent.mkdir()
    shutil.move(first, moved)
    runs = ["--runs", str(moved)]
    assert main(["refit", "--study", STUDY, *runs, "--budget", "quick", "--no-progress"]) == 0
    assert main(["evaluate", "--study", STUDY, *runs, "--samples", "10", "--no-progress"]) == 0
    assert main(["export", "--study", STUDY, *runs, "--format", "onnx"]) == 0
    assert list((moved / STUDY / "exports").glob("*.onnx"))
    storage = optuna.storages.RDBStorage(f"sqlite:///{moved}/studies.db")
    recorded = []
    for frozen in storage.get_all_studies():
        recorded.append(frozen.user_attrs)
        for trial in storage.get_all_trials(frozen._study_id):
            recorded += [trial.user_attrs, trial.system_attrs]
    text = json.dumps(recorded, default=str)
    assert str(tmp_path) not in text  # neither the first place nor the second
    assert f'"{STUDY}/checkpoints/trial-' in text
