"""How far ahead each sea condition is predictable: the tuned linear map and persistence.

For every packaged sea condition (``hpo_nowcast/conditions/``) and lead times from 0.5 s to
20 s: the surrogate's 8 runs at the rate that makes 30 predicted steps reach the lead (129.2 Hz
decimated by a whole factor, as the 20 s configuration's 1.44 Hz is), the paper's 25 observed
steps, whole runs split 6 / 1 / 1 (the 20 s configuration's split), and the test NRMSE per
variable of the tuned linear map (ridge chosen on the validation run) and of persistence.
NRMSE is the package's: the residual over 2 sigma of the variable, RMS over the 30 steps;
``last step`` is the same at the lead itself. A variable that does not move in a condition
(a long-crested head sea does not sway the ship) has no NRMSE.

    python benchmarks/predictability.py [--conditions NAME ...] [--out benchmarks/results]

Writes ``predictability.csv`` (one row per condition, lead, variable and predictor),
``predictability.md`` (the linear map's mean NRMSE per condition and lead, then per variable
at 3.5 s and 20 s), ``predictability.png`` and ``conditions-generation.csv`` (the time to
generate each condition's 8 runs, from nothing, in this process). Resumable: conditions
already in the CSV are kept.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.config import config_from_dict
from hpo_nowcast.data import seakeeping
from hpo_nowcast.data.conditions import condition_surrogate, packaged_conditions
from hpo_nowcast.data.records import Record, resample
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.metrics import nrmse, nrmse_by_step
from hpo_nowcast.models.baselines import linear_baseline, persistence
from hpo_nowcast.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
LEADS_S = (0.5, 1.0, 2.0, 3.5, 5.0, 10.0, 15.0, 20.0)
ORDER = (
    "paper",
    "noisy-sensors",
    "short-crested",
    "sea-state-5",
    "bow-quartering",
    "beam-seas",
    "head-seas",
)
SPLIT = {"mode": "runs", "train_runs": [1, 2, 3, 4, 5, 6], "validation_runs": [7], "test_runs": [8]}
ENCODER_STEPS, DECODER_STEPS = 25, 30


def decimation(lead_s: float) -> int:
    """The whole factor of 129.2 Hz at which 30 steps come nearest the lead."""
    return max(1, round(seakeeping.GENERATOR_RATE_HZ * lead_s / DECODER_STEPS))


def generated(condition: str, cache: Path) -> tuple[list[Record], dict]:
    """The condition's 8 runs as records at 129.2 Hz, and what generating them took."""
    config = condition_surrogate(condition)
    wall, cpu = time.perf_counter(), time.process_time()
    runs = seakeeping.generate(config, cache_dir=cache)
    cost = {
        "condition": condition,
        "runs": len(runs),
        "components": config.sea.n_components,
        "wall_s": round(time.perf_counter() - wall, 1),
        "cpu_s": round(time.process_time() - cpu, 1),
    }
    records = [
        Record(f"run{i + 1}", seakeeping.GENERATOR_RATE_HZ, seakeeping.VARIABLES, values)
        for i, values in enumerate(runs)
    ]
    return records, cost


def scored(condition: str, records: list[Record], lead_s: float) -> list[dict]:
    """The linear map's and persistence's test NRMSE per variable at one lead time."""
    rate = seakeeping.GENERATOR_RATE_HZ / decimation(lead_s)
    data_config = config_from_dict(
        {
            "data": {
                "rate_hz": rate,
                "encoder_steps": ENCODER_STEPS,
                "decoder_steps": DECODER_STEPS,
                "split": SPLIT,
            }
        }
    ).data
    data = prepare_data(data_config, [resample(r, rate) for r in records])
    linear = linear_baseline(data)
    test = data.part("test")
    x, y = test.tensors()
    truth = data.to_physical(y.numpy())
    guesses = {
        "linear": linear.predict(x),
        "persistence": persistence(x, data.inputs, data.targets, decoder_steps=DECODER_STEPS),
    }
    moves = truth.reshape(-1, truth.shape[-1]).std(axis=0) > 1e-9
    rows = []
    for predictor, guess in guesses.items():
        guess = data.to_physical(guess)
        horizon, last = nrmse(truth, guess), nrmse_by_step(truth, guess)[-1]
        for k, variable in enumerate(data.targets):
            rows.append(
                {
                    "condition": condition,
                    "lead_s": round(DECODER_STEPS / rate, 3),
                    "rate_hz": round(rate, 4),
                    "variable": variable,
                    "predictor": predictor,
                    "nrmse": float(horizon[k]) if moves[k] else np.nan,
                    "last_step_nrmse": float(last[k]) if moves[k] else np.nan,
                }
            )
    return rows


def summary_tables(table: pd.DataFrame) -> str:
    """The Markdown: the linear map's mean per condition and lead, then per variable."""
    linear = table[table["predictor"] == "linear"]
    mean = linear.groupby(["condition", "lead_s"], sort=False)["nrmse"].mean().unstack()
    mean.columns = [f"{c:g} s" for c in mean.columns]
    persistence_mean = (
        table[table["predictor"] == "persistence"]
        .groupby(["condition", "lead_s"], sort=False)["nrmse"]
        .mean()
        .unstack()
    )
    persistence_mean.columns = [f"{c:g} s" for c in persistence_mean.columns]
    parts = [
        "The tuned linear map's test NRMSE, mean over the variables that move:",
        markdown_table(mean, ".4f"),
        "Persistence, the same:",
        markdown_table(persistence_mean, ".4f"),
    ]
    for lead in (3.5, 20.0):
        near = linear["lead_s"].sub(lead).abs()
        at = linear[near == near.min()]
        per_variable = at.pivot(index="condition", columns="variable", values="nrmse")
        per_variable = per_variable[list(dict.fromkeys(at["variable"]))]
        parts += [
            f"The linear map per variable at {at['lead_s'].iloc[0]:g} s:",
            markdown_table(per_variable.reindex(mean.index), ".4f", missing="-"),
        ]
    return "\n\n".join(parts) + "\n"


def figure(table: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharex=True)
    panels = (
        ("mean over the variables that move", None),
        ("wave", "wave"),
        ("roll", "roll"),
    )
    colors = plt.get_cmap("tab10")
    for ax, (title, variable) in zip(axes, panels, strict=True):
        for i, condition in enumerate(dict.fromkeys(table["condition"])):
            for predictor, style in (("linear", "-"), ("persistence", ":")):
                rows = table[(table["condition"] == condition) & (table["predictor"] == predictor)]
                if variable is not None:
                    rows = rows[rows["variable"] == variable]
                curve = rows.groupby("lead_s")["nrmse"].mean()
                if curve.notna().any():
                    ax.plot(
                        curve.index,
                        curve.values,
                        style,
                        marker="o" if predictor == "linear" else None,
                        ms=3,
                        color=colors(i),
                        label=condition if predictor == "linear" else None,
                    )
        ax.set(xscale="log", yscale="log", title=title, xlabel="lead time (s), 30 steps")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("test NRMSE (solid: tuned linear map; dotted: persistence)")
    axes[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", nargs="+", default=None)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.conditions or [c for c in ORDER if c in packaged_conditions()]
    csv, costs_csv = args.out / "predictability.csv", args.out / "conditions-generation.csv"
    table = pd.read_csv(csv) if csv.exists() else pd.DataFrame()
    costs = pd.read_csv(costs_csv) if costs_csv.exists() else pd.DataFrame()
    with tempfile.TemporaryDirectory() as cache:  # every condition generated from nothing
        for name in names:
            if not table.empty and name in set(table["condition"]):
                continue
            records, cost = generated(name, Path(cache))
            print(f"{name}: 8 runs generated in {cost['wall_s']} s ({cost['cpu_s']} CPU s)")
            rows = [row for lead in LEADS_S for row in scored(name, records, lead)]
            table = pd.concat([table, pd.DataFrame(rows)], ignore_index=True)
            costs = pd.concat([costs, pd.DataFrame([cost])], ignore_index=True)
            table.to_csv(csv, index=False, float_format="%.6g")
            costs.to_csv(costs_csv, index=False)
    order = {c: i for i, c in enumerate(ORDER)}
    table = table.sort_values("condition", key=lambda c: c.map(order), kind="stable")
    (args.out / "predictability.md").write_text(summary_tables(table))
    write_versions(args.out / "predictability.csv")
    figure(table, args.out / "predictability.png")
    print((args.out / "predictability.md").read_text())


if __name__ == "__main__":
    main()
