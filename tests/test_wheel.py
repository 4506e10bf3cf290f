"""Installed from a wheel and run from an empty folder: it works, and writes only there.

The wheel is built from a copy of the sources (a build writes ``build/`` and ``*.egg-info``
next to them) and installed with ``--no-deps`` into a fresh venv. The dependencies come from
this test's own venv, put on the fresh venv's path by a ``.pth`` file as a plain folder: its
``.pth`` files, among them the editable install of the checkout, are not read from there, so
``hpo_nowcast`` is the wheel's (asserted). The commands run with their own home and temporary
folder and an environment that names no path of the checkout.
"""

import importlib.metadata
import os
import shutil
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import pytest
from helpers import write_records_config, write_runs

from hpo_nowcast.models.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# What other libraries cache under a home of their own: not ours to forbid.
LIBRARY_CACHES = (Path(".cache", "matplotlib"), Path(".config", "matplotlib"))
DATA_CACHE = Path(".cache", "hpo-nowcast")  # the embedded surrogate's (unused by records)


def build_wheel(folder: Path) -> Path:
    source = folder / "source"
    source.mkdir(parents=True)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "hpo_nowcast", source / "hpo_nowcast", ignore=ignore)
    command = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(folder)]
    # Offline where this venv's setuptools builds the project (torch brings a recent one);
    # else pip fetches the build backend from the index.
    try:
        offline = int(importlib.metadata.version("setuptools").split(".")[0]) >= 77
    except importlib.metadata.PackageNotFoundError:
        offline = False
    if offline:
        command += ["--no-build-isolation", "--no-index"]
    subprocess.run([*command, str(source)], check=True, capture_output=True, text=True)
    (wheel,) = folder.glob("hpo_nowcast-*.whl")
    return wheel


def fresh_venv(folder: Path, wheel: Path) -> Path:
    venv = folder / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)],
        check=True,
    )
    python = venv / "bin" / "python"
    install = ["install", "-q", "--no-deps", "--no-index", str(wheel)]
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), *install],
        check=True,
        capture_output=True,
        text=True,
    )
    site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    ours = dict.fromkeys(sysconfig.get_paths()[key] for key in ("purelib", "platlib"))
    (Path(site) / "zz-dependencies.pth").write_text("\n".join(ours) + "\n")
    return venv


def files(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in folder.rglob("*")
        if p.is_file()
    }


@pytest.mark.slow
def test_the_wheel_runs_study_evaluate_and_export_from_an_empty_folder(tmp_path):
    wheel = build_wheel(tmp_path / "dist")
    with zipfile.ZipFile(wheel) as archive:  # the package data loaded by name
        shipped = set(archive.namelist())
    assert {"hpo_nowcast/studies/paper-grid.yaml", "hpo_nowcast/conditions/paper.yaml"} <= shipped
    venv = fresh_venv(tmp_path, wheel)
    inputs, work, home, temporary = (tmp_path / n for n in ("inputs", "work", "home", "tmp"))
    for folder in (inputs, work, home, temporary):
        folder.mkdir()
    write_runs(inputs / "records")
    config = write_records_config(
        inputs / "tiny.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    ours = ("HPO_NOWCAST_RUNS", "HPO_NOWCAST_CACHE", "PYTHONPATH", "XDG_CACHE_HOME")
    environment = {
        key: value
        for key, value in os.environ.items()
        if str(ROOT) not in value and key not in ours  # the checkout's venv, PWD, ...
    }
    path = os.environ.get("PATH", os.defpath).split(os.pathsep)
    environment.update(
        HOME=str(home),
        TMPDIR=str(temporary),
        PYTHONDONTWRITEBYTECODE="1",
        PATH=os.pathsep.join([str(venv / "bin"), *(p for p in path if str(ROOT) not in p)]),
    )

    def run(*command: str) -> str:
        result = subprocess.run(
            command, cwd=work, env=environment, capture_output=True, text=True, timeout=300
        )
        assert result.returncode == 0, result.stdout + result.stderr
        return result.stdout

    where = run("python", "-c", "import hpo_nowcast; print(hpo_nowcast.__file__)")
    assert Path(where.strip()).is_relative_to(venv), where  # the wheel's, not the checkout's
    before = {"venv": files(venv), "inputs": files(inputs)}
    started = time.time()
    # hybrid-space, loaded from the wheel by name: the default's search without its final
    # rung, whose training at refit's budget (tests/test_final_rung.py) is no wheel's matter
    study = ["study", "--cell", "gru", "--n-trials", "1", "--config", str(config)]
    study += ["--space", "hybrid-space"]
    assert "study gru-tpe-quick-hybrid-tiny: tpe over" in run(
        "hpo-nowcast", *study, "--no-progress"
    )
    run(
        "hpo-nowcast",
        "evaluate",
        "--study",
        "gru-tpe-quick-hybrid-tiny",
        "--samples",
        "5",
        "--no-progress",
    )
    exported = run(
        "hpo-nowcast",
        "export",
        "--study",
        "gru-tpe-quick-hybrid-tiny",
        "--out",
        "gru.safetensors",
    )
    assert "band calibrated" in exported and "note:" not in exported

    runs = work / "studies" / "runs"
    assert sorted(p.name for p in work.iterdir()) == ["gru.safetensors", "studies"]
    assert (runs / "studies.db").is_file() and list((runs / "artifacts").iterdir())
    report = runs / "gru-tpe-quick-hybrid-tiny" / "report"
    assert (report / "report.md").is_file()
    checkpoints = runs / "gru-tpe-quick-hybrid-tiny" / "checkpoints"
    assert sorted(p.name for p in checkpoints.glob("trial-*.safetensors")) == [
        "trial-0.safetensors"
    ]
    trial = checkpoints / "trial-0.safetensors"
    calibrated = load_checkpoint(work / "gru.safetensors")
    assert calibrated.calibration  # of the trial's model, by its path in the runs root:
    assert calibrated.extra["source"] == str(trial.relative_to(runs))
    evaluated = report / trial.stem / "model.safetensors"  # trial-N
    assert calibrated.extra["provenance"]["source"] == str(evaluated)
    # Nothing anywhere else: not in the venv (nor the installed package), not in the inputs,
    # not in the home (beyond the caches of the data and of other libraries), not in the
    # temporary folder, not in the checkout's runs root.
    assert files(venv) == before["venv"] and files(inputs) == before["inputs"]
    allowed = (*LIBRARY_CACHES, DATA_CACHE)
    homeless = [p for p in files(home) if not any(Path(p).is_relative_to(a) for a in allowed)]
    assert homeless == [] and files(temporary) == {}
    checkout = ROOT / "studies" / "runs" / "gru-tpe-quick-hybrid-tiny"
    assert not checkout.exists() or all(
        p.stat().st_mtime < started for p in checkout.rglob("*") if p.is_file()
    )
