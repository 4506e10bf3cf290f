"""benchmarks/fidelity.py's verdicts: the issue's "right pick" is the main job's seed mean
inside the seed range of the best configuration with 3 refit seeds."""

import importlib.util
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def _fidelity():
    spec = importlib.util.spec_from_file_location("fidelity", ROOT / "benchmarks" / "fidelity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_right_pick_is_judged_by_the_best_three_seed_configurations_range():
    table = pd.DataFrame(
        {
            "refit mean": [0.0023, 0.0021, 0.0024],
            "refit min": [0.0022, 0.0020, 0.0023],
            "refit max": [0.0024, 0.0022, 0.0025],
            "refit seeds": [3, 1, 3],  # b's one seed is no range
        },
        index=["a", "b", "c"],
    )
    fidelity = _fidelity()
    inside = fidelity.right_pick(table, pd.Series([0.00225, 0.00235, 0.0024]))
    assert inside.loc[0, "best"] == "a" and bool(inside.loc[0, "right pick"])
    outside = fidelity.right_pick(table, pd.Series([0.0024, 0.0025, 0.0026]))
    assert not bool(outside.loc[0, "right pick"])
    assert fidelity.right_pick(table.assign(**{"refit seeds": 1}), pd.Series([0.002])).empty
