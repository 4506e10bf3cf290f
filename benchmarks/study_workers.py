"""Trials per hour on 2 CPUs: two worker processes of one torch thread against one of two.

Runs the same grid of quick-budget GRU trials on the embedded data twice, into fresh
temporary SQLite storages: ``--jobs 2`` with one thread per worker, and one process with two
torch threads; alternating, ``--repeats`` times. Prints trials per hour of each and the ratio.

    python benchmarks/study_workers.py [--hidden 50 100] [--repeats 1]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
import warnings
from pathlib import Path

import optuna
import torch

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.study.definitions import BUDGETS, study_definition_from_dict
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.run import run_study
from hpo_nowcast.study.storage import default_storage_url


def run(jobs: int, config: RunConfig, definition, data) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as folder:
        plan = StudyPlan(
            "bench",
            config,
            definition,
            "grid",
            BUDGETS["quick"],
            0,
            default_storage_url(Path(folder)),
            Path(folder) / "bench",
        )
        torch.set_num_threads(2 if jobs == 1 else 1)
        started = time.perf_counter()
        study = run_study(plan, data, None, None, progress=False, jobs=jobs)
        seconds = time.perf_counter() - started
        return seconds, len(study.trials)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", type=int, nargs="+", default=[50, 100])
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    config = BUDGETS["quick"].apply(RunConfig())
    definition = study_definition_from_dict(
        {
            "sampler": "grid",
            "pruner": "none",
            "space": {
                "hidden_units": {"choices": args.hidden},
                "dropout": {"choices": [0.1, 0.2, 0.5]},
            },
        }
    )
    data = prepare_data(config.data)
    rates: dict[str, list[float]] = {"one process, 2 threads": [], "2 workers, 1 thread each": []}
    for _ in range(args.repeats):
        for label, jobs in (("one process, 2 threads", 1), ("2 workers, 1 thread each", 2)):
            seconds, trials = run(jobs, config, definition, data)
            rates[label].append(trials / seconds * 3600)
            print(f"{label}: {trials} trials in {seconds:.1f} s", flush=True)
    one, two = (sum(v) / len(v) for v in rates.values())
    print(
        f"| setting | trials per hour |\n|---|---|\n| one process, 2 threads | {one:.0f} |\n"
        f"| 2 workers, 1 thread each | {two:.0f} |\n| ratio (2 workers / 1 process) | "
        f"{two / one:.2f} |"
    )


if __name__ == "__main__":
    main()
