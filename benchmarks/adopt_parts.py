"""Take a comparison's committed runs over onto this machine, where they reproduce here.

A finished run of ``hpo-nowcast compare`` is kept with the fingerprint of the data and
settings it ran on, and ``compare`` trains again a run whose fingerprint is not this
machine's. The surrogate sea is built with numpy, whose vector kernels (AVX-512 or AVX2, by
the CPU) may differ in the last bit, so a machine of another CPU hashes other windows, even
where what a trial computes is the same. This script checks that it is: it trains again,
here, the first trial of every grid seed in every space, exactly as the comparison trained
it, and only if every value equals the committed one to the last bit does it record this
machine's fingerprint in the runs (and appends to ``adopted.csv`` the old and the new one,
and the values compared). Otherwise it changes nothing and says what differs.

    PYTHONPATH=CLONE python benchmarks/adopt_parts.py CLONE/benchmarks/results/compare-.../studies

Run by ``benchmarks/compare_equal_cpu.sh`` in the clone, at its fixed commit.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import warnings
from datetime import date
from pathlib import Path

import optuna
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.experiments.compare import ComparisonPlan
from hpo_nowcast.paths import RunPaths
from hpo_nowcast.study.objective import objective


def check_trial(plan: ComparisonPlan, part: dict, data, root: Path) -> dict:
    """The part's first trial trained again here, beside its committed value."""
    study_plan = plan.study(
        RunConfig(), part["method"], part["space"], seed=part["seed"], paths=RunPaths(root)
    )
    trial = optuna.trial.FixedTrial(part["params"][0])
    value = float(objective(trial, study_plan, data))
    return {
        "part": part["study"],
        "params": json.dumps(part["params"][0], sort_keys=True),
        "committed": part["values"][0],
        "here": value,
        "equal": value == part["values"][0],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="the comparison's studies/ folder")
    args = parser.parse_args()
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    plan = ComparisonPlan()
    paths = sorted(args.folder.glob("*.json"))
    parts = {path: json.loads(path.read_text()) for path in paths}
    data = prepare_data(plan.study(RunConfig(), "random", "paper", seed=0).config.data)

    def here(part: dict) -> str:
        study_plan = plan.study(RunConfig(), part["method"], part["space"], seed=part["seed"])
        return study_plan.fingerprint(data)

    fingerprints = {path: here(part) for path, part in parts.items()}
    moved = {p: f for p, f in fingerprints.items() if parts[p]["fingerprint"] != f}
    if not moved:
        print("every run's fingerprint is this machine's: nothing to adopt")
        return 0
    checks = []
    with tempfile.TemporaryDirectory() as root:
        for part in parts.values():
            if part["method"] == "grid":
                checks.append(check_trial(plan, part, data, Path(root)))
                print(
                    f"{checks[-1]['part']}: committed {checks[-1]['committed']!r}, "
                    f"here {checks[-1]['here']!r}"
                )
    table = pd.DataFrame(checks)
    if not table["equal"].all():
        print("some trials do not reproduce here: nothing adopted", file=sys.stderr)
        return 1
    for path, fingerprint in moved.items():
        record = {**parts[path], "fingerprint": fingerprint}
        path.write_text(json.dumps(record, indent=1) + "\n")
    log = pd.DataFrame(
        [
            {"part": parts[p]["study"], "old": parts[p]["fingerprint"], "new": f}
            for p, f in moved.items()
        ]
    )
    log.insert(0, "adopted", date.today().isoformat())
    out = args.folder.parent / "adopted.csv"  # appended to: each machine the runs moved to
    log.merge(table, on="part", how="left").to_csv(
        out, mode="a", header=not out.exists(), index=False
    )
    write_versions(out)
    print(f"{len(table)} trials reproduce to the last bit: {len(moved)} runs adopted ({out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
