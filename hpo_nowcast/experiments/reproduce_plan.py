"""The paper's experiment, planned: its horizons, the paper's published Table 2, what one
:func:`~hpo_nowcast.experiments.reproduce.reproduce` call runs (:class:`ReproductionPlan`), and
``reproduce.json``, the record that lets it resume (:class:`ReproductionRecord`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from hpo_nowcast.config import CELLS, RunConfig, config_from_dict
from hpo_nowcast.errors import ConfigError, NowcastError
from hpo_nowcast.paths import RunPaths, write_atomically
from hpo_nowcast.study.definitions import BUDGETS, Budget
from hpo_nowcast.study.evaluate import EvaluationOptions

#: Whole runs, 6 train, 1 validates, 1 tests: the split the 20 s windows need.
RUNS_SPLIT = {
    "mode": "runs",
    "train_runs": [1, 2, 3, 4, 5, 6],
    "validation_runs": [7],
    "test_runs": [8],
}


@dataclass(frozen=True)
class Horizon:
    """A reproduction's data: overrides of the default data config, and a name for studies."""

    name: str
    data: dict
    label: str  # in the grid studies' names, e.g. gru-grid-paper-ladder-20s
    about: str

    def config(self) -> RunConfig:
        return config_from_dict({"data": self.data}, f"horizon {self.name}")


HORIZONS = {
    "3.5": Horizon(
        "3.5",
        {},
        "",
        "the paper's windows, 25 -> 30 steps at 8.6 Hz (2.9 s observed, 3.5 s predicted); "
        "every run split chronologically, 70 / 24 / 6 %",
    ),
    "3.5-runs": Horizon(
        "3.5-runs",
        {"split": RUNS_SPLIT},
        "runs",
        "the paper's windows (3.5 s predicted) on whole runs, 6 train / 1 validates / 1 "
        "tests: the 20 s horizon's split, so the two compare",
    ),
    "20": Horizon(
        "20",
        # 129.2 Hz / 90, as configs/embedded-20s.yaml writes it
        {"rate_hz": 1.435555556, "encoder_steps": 25, "decoder_steps": 30, "split": RUNS_SPLIT},
        "20s",
        "the paper's stated horizon: 25 -> 30 steps at 1.44 Hz (17.4 s observed, 20.9 s "
        "predicted), on whole runs, 6 train / 1 validates / 1 tests",
    ),
}

#: The paper's Table 2 (NRMSE): variable -> (train RNN, GRU, LSTM, test RNN, GRU, LSTM).
PAPER_TABLE2 = {
    "wave": (0.079, 0.057, 0.052, 0.186, 0.175, 0.191),
    "surge": (0.008, 0.005, 0.005, 0.028, 0.022, 0.029),
    "sway": (0.022, 0.012, 0.011, 0.059, 0.075, 0.115),
    "heave": (0.086, 0.050, 0.049, 0.140, 0.132, 0.140),
    "roll": (0.017, 0.010, 0.009, 0.026, 0.025, 0.026),
    "pitch": (0.062, 0.036, 0.035, 0.121, 0.105, 0.102),
    "yaw": (0.046, 0.031, 0.028, 0.146, 0.135, 0.151),
    "rudder": (0.024, 0.016, 0.014, 0.037, 0.033, 0.036),
    "ip3": (0.068, 0.041, 0.038, 0.111, 0.106, 0.121),
    "ip5": (0.100, 0.062, 0.057, 0.156, 0.146, 0.154),
    "mean": (0.051, 0.032, 0.030, 0.101, 0.095, 0.107),
}
PAPER_BEST = {"num_layers": 1, "hidden_units": 100, "dropout": 0.2}  # for every cell
PARTS = ("grid", "refit", "evaluate")


@dataclass(frozen=True)
class ReproductionPlan:
    """What :func:`reproduce` runs; :func:`plan_reproduction` fills in the paper's settings."""

    horizon: str
    config: RunConfig
    cells: tuple[str, ...] = CELLS
    budget: Budget = BUDGETS["paper-ladder"]
    grid: str | Path = "paper-grid"  # packaged grid definition, or a YAML file
    label: str = ""  # in the studies' names
    seeds: int = 3
    evaluation: EvaluationOptions = EvaluationOptions()
    jobs: int = 1  # worker processes for the grid's rungs and the refit's seeds

    @property
    def refit_budget(self) -> Budget:
        """The finalists' own settings (the budget without its rungs): refit's seed 0 is then
        the winning finalist itself."""
        return dataclasses.replace(
            self.budget, ladder=None, name=self.budget.name.split("-ladder")[0]
        )

    def study_plan(self, cell: str, paths: RunPaths, store=None):
        from hpo_nowcast.study.plan import plan_study

        return plan_study(
            self.config,
            cell,
            sampler="grid",
            budget=self.budget,
            space=self.grid,
            paths=paths,
            store=store,
            data_label=self.label,
        )

    def steps(self) -> int:
        """The progress bar's steps per cell: the ladder's trials, the refits, the evaluation."""
        from hpo_nowcast.study.definitions import definition_file, load_study_definition

        points = len(load_study_definition(definition_file(self.grid)).grid())
        return sum(self.budget.ladder.sizes(points)) + self.seeds + 1


def plan_reproduction(
    horizon: str = "3.5",
    cells: tuple[str, ...] = CELLS,
    config: RunConfig | None = None,
    train_stride: int = 1,
    rung_epochs: int | None = None,
    accelerator: str | None = None,
    **settings,
) -> ReproductionPlan:
    """The paper's experiment at ``horizon`` (a key of :data:`HORIZONS`); ``config`` replaces
    the horizon's data config (what a user's own records would need). ``train_stride``: every
    Nth training window for the grid and the refit alike (``benchmarks/train_stride.py``
    measures what it costs); its studies and refit are then named for it (``-stride4``).
    ``rung_epochs``: the ladder's rung 0 (default 40, validated on the 20 s windows; a horizon
    with more windows per epoch may take fewer, ``benchmarks/ladder_validation.py`` says
    whether they still pick the full grid's best); its studies are named for it (``-r4``).
    ``accelerator``: where the grid, the refit and the MC realizations run (the config's,
    ``cpu``, by default); it names no study, as it changes where they run, not what."""
    if horizon not in HORIZONS:
        raise ConfigError(f"horizon {horizon!r}: one of {', '.join(HORIZONS)}")
    unknown = set(cells) - set(CELLS)
    if unknown or not cells:
        raise ConfigError(f"cells {sorted(unknown)}: choose among {', '.join(CELLS)}")
    chosen = HORIZONS[horizon]
    if train_stride < 1:
        raise ConfigError(f"train_stride {train_stride}: at least 1")
    paper = BUDGETS["paper-ladder"]
    ladder = paper.ladder
    if rung_epochs is not None and rung_epochs != ladder.rung_epochs:
        ladder = dataclasses.replace(ladder, rung_epochs=rung_epochs)
    if (train_stride > 1 or ladder != paper.ladder) and "budget" not in settings:
        stride = f"-stride{train_stride}" if train_stride > 1 else ""
        rungs = f"-r{ladder.rung_epochs}" if ladder != paper.ladder else ""
        settings["budget"] = dataclasses.replace(
            paper, name=f"paper{stride}-ladder{rungs}", train_stride=train_stride, ladder=ladder
        )
    config = config or chosen.config()
    if accelerator is not None:
        config = config.replace("training", accelerator=accelerator)
        evaluation = settings.get("evaluation", EvaluationOptions())
        settings["evaluation"] = dataclasses.replace(evaluation, accelerator=accelerator)
    return ReproductionPlan(horizon, config, tuple(cells), label=chosen.label, **settings)


@dataclass
class ReproductionRecord:
    """``reproduce.json``: per cell, its grid study, evaluated model, and seconds per part."""

    horizon: str
    cells: dict[str, dict] = field(default_factory=dict)

    def cell(self, cell: str, study: str) -> dict:
        entry = self.cells.setdefault(cell, {"study": study, "seconds": {}})
        if entry["study"] != study:
            raise NowcastError(
                f"reproduce-{self.horizon}: {cell} was reproduced by study '{entry['study']}', "
                f"not '{study}'; delete its reproduce.json to start over"
            )
        return entry

    def add_seconds(self, cell: str, part: str, seconds: float) -> None:
        spent = self.cells[cell]["seconds"]
        spent[part] = round(spent.get(part, 0.0) + seconds, 1)

    def seconds(self, cell: str | None = None) -> float:
        cells = [cell] if cell else list(self.cells)
        return sum(sum(self.cells[c]["seconds"].values()) for c in cells)

    def save(self, path: Path) -> None:
        write_atomically(path, json.dumps(dataclasses.asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path, horizon: str) -> ReproductionRecord:
        return cls(**json.loads(path.read_text())) if path.is_file() else cls(horizon)


@dataclass
class Reproduction:
    """What :func:`reproduce` returns."""

    plan: ReproductionPlan
    record: ReproductionRecord
    table2: pd.DataFrame
    versus_paper: pd.DataFrame
    grid: pd.DataFrame
    refit: pd.DataFrame
    cells: pd.DataFrame  # one row per cell: winner, test mean and its ratios, hours
    report: Path
    results: Path | None  # the copy for committing
    files: list[Path]
