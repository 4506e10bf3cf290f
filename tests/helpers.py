"""Helpers the tests share: tiny synthetic runs and records, tiny study plans and budgets.

Imported as ``from helpers import ...`` (pytest puts ``tests/`` on the path); the fixtures
built on them are in ``conftest.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hpo_nowcast.data.records import Record
from hpo_nowcast.study.definitions import Budget, Ladder
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.storage import default_storage_url

SHARED = Path(__file__).resolve().parents[2] / "shared"
HAKUSAN = SHARED / "data" / "hakusan.csv"


def make_runs(
    n_runs: int = 3, samples: int = 400, rate_hz: float = 10.0, seed: int = 0
) -> list[Record]:
    """Runs of three variables: two coupled oscillations and a clipped (wet/dry) channel."""
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(n_runs):
        t = np.arange(samples) / rate_hz
        phase = rng.uniform(0, 2 * np.pi, 3)
        a = np.sin(0.9 * t + phase[0]) + 0.5 * np.sin(2.1 * t + phase[1])
        b = 0.8 * np.sin(0.9 * t + phase[0] - 0.7) + 0.05 * rng.standard_normal(samples)
        c = np.maximum(0.0, a - 0.8)
        runs.append(Record(f"run{i + 1}", rate_hz, ("a", "b", "c"), np.column_stack([a, b, c])))
    return runs


def write_runs(folder: Path, **runs) -> None:
    """make_runs(samples=1000, or ``runs``) as CSV records with a time column, in ``folder``."""
    folder.mkdir()
    for record in make_runs(**{"samples": 1000, **runs}):
        t = np.arange(len(record.values)) / record.rate_hz
        np.savetxt(
            folder / f"{record.name}.csv",
            np.column_stack([t, record.values]),
            delimiter=",",
            header="time,a,b,c",
            comments="",
        )


def write_records_config(
    path: Path,
    folder: str = "runs",
    windows: str = "encoder_steps: 10\n  decoder_steps: 5",
    model: str = "{hidden_units: 8}",
    training: str = "{batch_size: 64, max_epochs: 2, threads: 1}",
) -> Path:
    """A run config over the CSV runs of write_runs, at 5 Hz."""
    path.write_text(
        f"data:\n  source: records\n  records: {{folder: {folder}}}\n  rate_hz: 5.0\n"
        f"  {windows}\nmodel: {model}\ntraining: {training}\n"
    )
    return path


def run_tiny_grid_study(folder: Path, monkeypatch, hidden: tuple[int, ...] = (4, 8)) -> str:
    """Run, from ``folder``, the quick grid study of tiny GRUs on write_runs records."""
    monkeypatch.chdir(folder)
    write_runs(folder / "records")
    write_records_config(
        folder / "run.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    (folder / "tiny-grid.yaml").write_text(
        f"sampler: grid\npruner: none\nspace:\n  hidden_units: {{choices: {list(hidden)}}}\n"
    )
    from hpo_nowcast.cli import main

    arguments = ["study", "--sampler", "grid", "--config", "run.yaml", "--space", "tiny-grid.yaml"]
    assert main([*arguments, "--no-progress"]) == 0
    return "gru-grid-quick-tiny-run"


TINY_BUDGET = Budget("tiny", max_epochs=2, patience=2, train_stride=4)


def plan_for(tmp_path, config, sampler, definition, name="s", seed=0):
    return StudyPlan(
        name,
        config,
        definition,
        sampler,
        TINY_BUDGET,
        seed,
        default_storage_url(tmp_path),
        tmp_path / name,
    )


# 9 points -> 3 -> 1: rung 0 trains 1 epoch, rung 1 to 2 in all, the finalist to 4 at most.
TINY_LADDER = Ladder(rung_epochs=1, reduction=3, growth=2, finalists=1)
TINY_LADDER_BUDGET = Budget(
    "tiny-ladder", max_epochs=4, patience=2, train_stride=4, ladder=TINY_LADDER
)


POSTGRES = "postgresql://postgres@127.0.0.1:5432/test"


def postgres_or_skip() -> str:
    sqlalchemy = pytest.importorskip("sqlalchemy")
    pytest.importorskip("psycopg", reason="the postgres extra (psycopg) is not installed")
    try:
        with sqlalchemy.create_engine(POSTGRES).connect():
            pass
    except Exception as error:  # no server, or it refuses us
        pytest.skip(f"no PostgreSQL server answers at {POSTGRES} ({type(error).__name__})")
    return POSTGRES


def make_host(folder: Path, space: str) -> Path:
    """A host of the multi-host tests: its own working folder with a copy of the records, a
    run config naming them by a relative path, and the search space ``tiny.yaml``."""
    folder.mkdir()
    write_runs(folder / "records")
    write_records_config(
        folder / "run.yaml", folder="records", training="{batch_size: 64, threads: 1}"
    )
    (folder / "tiny.yaml").write_text(space)
    return folder
