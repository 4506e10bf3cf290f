"""How well the band holds 95 % of the truths: static calibration against the adaptive band.

Reads what ``hpo-nowcast evaluate --study NAME`` wrote for one trial (``forecasts.npz`` and
the calibrated ``model.safetensors`` under the report folder the study recorded, by default
``<runs root>/NAME/report/trial-N``) and reports, per variable, the share of truths inside
mean +- 2 sigma:

- on the test windows, with the band calibrated on validation (static) and a 95 % interval
  for that share from a block bootstrap (blocks of ``--block-s`` seconds of consecutive
  windows within a segment: neighbouring windows share their errors, so single windows are
  not independent), and with the adaptive band at each ``--gains`` (replayed causally, as the
  nowcaster gives it);
- on the validation windows, the same adaptive replays (validation is what the static scale
  was fitted on, so its static share is 95 % by construction);
- on a fresh sea of the surrogate (``--fresh-seed``: new wave phases, same sea state, runs the
  model never saw; embedded data only), ``--samples`` MC realizations of every
  ``--fresh-stride``-th window, static and adaptive.

    python benchmarks/band_coverage.py --study gru-tpe-quick [--trial N] [--runs DIR]
        [--gains 0.01 0.03 0.1] [--fresh-seed 1] [--fresh-stride 8] [--samples 200]
        [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.data.records import load_records
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data
from hpo_nowcast.evaluation.forecasts import (
    ADAPTIVE_GAIN,
    Calibration,
    MonteCarloForecast,
    adaptive_std,
    monte_carlo_forecast,
)
from hpo_nowcast.metrics import coverage, crps_gaussian
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.paths import ReportPaths, RunPaths
from hpo_nowcast.study.attrs import REPORT, recorded, study_paths
from hpo_nowcast.study.storage import open_storage


def stored_forecast(saved, part: str) -> MonteCarloForecast:
    return MonteCarloForecast(
        saved[f"{part}_truth"].astype(float),
        saved[f"{part}_mean"].astype(float),
        saved[f"{part}_std"].astype(float),
        saved[f"{part}_index"],
        saved[f"{part}_start"],
        saved[f"{part}_segment"],
    )


def block_interval(
    forecast: MonteCarloForecast, std: np.ndarray, block: int, draws: int = 2000
) -> np.ndarray:
    """95 % interval (2, K) of the coverage, resampling blocks of ``block`` consecutive windows."""
    inside = (np.abs(forecast.truth - forecast.mean) <= 2 * std).mean(axis=1)  # (N, K)
    blocks = []
    for segment in np.unique(forecast.segment):
        members = np.flatnonzero(forecast.segment == segment)
        blocks += [members[i : i + block] for i in range(0, len(members), block)]
    rng = np.random.default_rng(0)
    shares = []
    for _ in range(draws):
        chosen = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), len(blocks))])
        shares.append(inside[chosen].mean(axis=0))
    return np.percentile(shares, [2.5, 97.5], axis=0)


def fresh_sea(checkpoint, seed: int, stride: int, samples: int) -> MonteCarloForecast:
    """MC forecasts of every ``stride``-th window of the surrogate's runs at ``seed``."""
    config = checkpoint.config.replace("data", train_stride=1, validation_stride=1)
    data = prepare_data(config.data)
    fresh = load_records(config.replace("data", surrogate_seed=seed).data)
    segments = [Segment(record.name, 0, record.values) for record in fresh]
    windows = WindowSet(
        segments,
        data.scaler,
        data.inputs,
        data.targets,
        config.data.encoder_length,
        config.data.decoder_length,
        stride,
    )
    return monte_carlo_forecast(checkpoint.model, windows, data, samples, seed=seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--study", default="gru-tpe-quick")
    parser.add_argument("--runs", help="runs root, as hpo-nowcast --runs takes it")
    parser.add_argument("--trial", type=int, help="default: the first evaluated trial")
    parser.add_argument("--gains", type=float, nargs="+", default=[0.01, ADAPTIVE_GAIN, 0.1])
    parser.add_argument("--block-s", type=float, default=5.0)
    parser.add_argument("--fresh-seed", type=int, default=1, help="surrogate seed; -1: skip")
    parser.add_argument("--fresh-stride", type=int, default=8)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    paths = RunPaths.resolve(args.runs)
    storage = open_storage(paths.existing_storage())
    study = optuna.load_study(study_name=args.study, storage=storage)
    folder = recorded(study, REPORT, paths.root)
    report = ReportPaths(folder) if folder else study_paths(study, paths).report
    folders = sorted(report.folder.glob("trial-*"), key=lambda p: int(p.name.split("-")[1]))
    if args.trial is not None:
        folders = [report.trial(args.trial)]
    if not folders or not (folders[0] / "forecasts.npz").is_file():
        raise SystemExit(f"no evaluated trial under {report.folder}: run hpo-nowcast evaluate")
    folder = folders[0]
    saved = np.load(folder / "forecasts.npz")
    if "test_start" not in saved:
        raise SystemExit(f"{folder}: written by an older evaluate; run it again")
    checkpoint = load_checkpoint(folder / "model.safetensors")
    calibration = Calibration.from_dict(checkpoint.calibration)
    targets = [str(t) for t in saved["targets"]]
    rate = checkpoint.config.data.rate_hz
    block = max(1, int(round(args.block_s * rate)))

    rows: dict[str, np.ndarray] = {}
    test = stored_forecast(saved, "test")
    static = test.calibrated_std(calibration)
    rows["test: MC dropout band"] = coverage(test.truth, test.mean, test.std)
    rows["test: static (validation)"] = coverage(test.truth, test.mean, static)
    low, high = block_interval(test, static, block)
    rows["test: static, 95 % interval low"] = low
    rows["test: static, 95 % interval high"] = high
    adapted = {}
    for gain in args.gains:
        adapted[gain] = adaptive_std(test, static, gain)
        rows[f"test: adaptive, gain {gain:g}"] = coverage(test.truth, test.mean, adapted[gain])
    validation = stored_forecast(saved, "validation")
    valid_static = validation.calibrated_std(calibration)
    for gain in args.gains:
        rows[f"validation: adaptive, gain {gain:g}"] = coverage(
            validation.truth, validation.mean, adaptive_std(validation, valid_static, gain)
        )
    default = adapted[ADAPTIVE_GAIN] if ADAPTIVE_GAIN in adapted else adaptive_std(test, static)
    crps = {
        "test CRPS/(2 sigma): static": crps_gaussian(test.truth, test.mean, static),
        f"test CRPS/(2 sigma): adaptive, gain {ADAPTIVE_GAIN:g}": crps_gaussian(
            test.truth, test.mean, default
        ),
    }
    fresh = None
    if args.fresh_seed >= 0 and checkpoint.config.data.source == "embedded":
        started = time.perf_counter()
        fresh = fresh_sea(checkpoint, args.fresh_seed, args.fresh_stride, args.samples)
        seconds = time.perf_counter() - started
        fresh_static = fresh.calibrated_std(calibration)
        fresh_adapted = adaptive_std(fresh, fresh_static)
        rows["fresh sea: static (validation)"] = coverage(fresh.truth, fresh.mean, fresh_static)
        low, high = block_interval(fresh, fresh_static, max(1, block // args.fresh_stride))
        rows["fresh sea: static, 95 % interval low"] = low
        rows["fresh sea: static, 95 % interval high"] = high
        rows[f"fresh sea: adaptive, gain {ADAPTIVE_GAIN:g}"] = coverage(
            fresh.truth, fresh.mean, fresh_adapted
        )
        print(
            f"fresh sea: surrogate seed {args.fresh_seed}, {len(fresh.index)} windows "
            f"(every {args.fresh_stride}th) x {args.samples} MC samples in {seconds:.0f} s"
        )

    table = 100 * pd.DataFrame(rows, index=targets).T
    table["worst |x - 95|"] = (table - 95).abs().max(axis=1)
    for name in [r for r in table.index if "interval" in r]:
        table.loc[name, "worst |x - 95|"] = np.nan
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"band-coverage-{args.study}"
    table.to_csv(f"{stem}.csv", float_format="%.2f")
    write_versions(f"{stem}.csv")
    print(
        f"{args.study} {folder.name}: share of truths inside +-2 sigma (%), "
        f"{len(test.index)} test windows ({len(np.unique(test.segment))} segments), "
        f"bootstrap blocks of {block} windows"
    )
    print(table.to_markdown(floatfmt=".1f"))
    print()
    print(pd.DataFrame(crps, index=targets).T.to_markdown(floatfmt=".4f"))
    plot(table, targets, fresh is not None, f"{stem}.png", f"{args.study} {folder.name}")
    print(f"wrote {stem}.csv and {stem}.png")


def plot(table: pd.DataFrame, targets: list[str], fresh: bool, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = ["test"] + (["fresh sea"] if fresh else [])
    figure, axes = plt.subplots(1, len(sets), figsize=(6.5 * len(sets), 4), squeeze=False)
    position = np.arange(len(targets))
    for axis, name in zip(axes[0], sets, strict=True):
        static = table.loc[f"{name}: static (validation)"]
        low = table.loc[f"{name}: static, 95 % interval low"]
        high = table.loc[f"{name}: static, 95 % interval high"]
        adaptive = table.loc[f"{name}: adaptive, gain {ADAPTIVE_GAIN:g}"]
        axis.errorbar(
            position - 0.12,
            static[targets],
            yerr=[static[targets] - low[targets], high[targets] - static[targets]],
            fmt="o",
            capsize=3,
            label="static, calibrated on validation (95 % interval)",
        )
        axis.plot(
            position + 0.12, adaptive[targets], "s", label=f"adaptive, gain {ADAPTIVE_GAIN:g}"
        )
        axis.axhspan(93, 97, color="tab:green", alpha=0.12, label="target 95 +- 2 %")
        axis.set_xticks(position, targets, rotation=60)
        axis.set_ylabel("truths inside +-2 sigma (%)")
        axis.set_title(f"{title}: {name}")
        axis.set_ylim(min(80, float(np.nanmin(low[targets])) - 2), 100)
        axis.grid(True, alpha=0.3)
        axis.legend(fontsize=7, loc="lower left")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


if __name__ == "__main__":
    main()
