"""The band's defaults and the guard's loss, decided without the test part or the scoring sea.

Three choices of the package were first judged on test windows: the band's calibration kind
(``per-variable`` or ``per-step``, ``fit_calibration``), the adaptive band's gain
(``ADAPTIVE_GAIN``) and the hybrid guard's loss (the NRMSE gain of
``training.fit_residual_gain`` against the closed-form MSE gain it replaced). This benchmark
decides them again on data no choice or score of the package uses:

- **validation, cross-fitted**: the model's validation windows, split by segment into odd and
  even pieces; a calibration fitted on one half is scored on the other, both ways, so no
  window scores the scale fitted on it;
- **a fresh sea**: the surrogate at ``--fresh-seed`` (default 2: new wave phases, same
  condition; seed 1 is the sea ``score`` and the docs report, never used here), the
  calibration fitted on all the validation windows (as ``evaluate`` fits it).

Every window by default (``--validation-stride 1 --fresh-stride 1``): the adaptive band is
replayed as the nowcaster runs it, one update per sample. At stride s it would update once
per s samples with s samples' worth of correction, which overshoots at the larger gains and
would bias the choice against them. The price is fewer MC realizations (``--samples 50``;
``evaluate`` draws 200): the calibration scales the spread anyway.

The rules, fixed before the run:

- **calibration**: the kind whose static band is nearest 95 % on its worst variable
  (``worst |x - 95|``, the criterion the first choice used) on the fresh sea; the
  cross-fitted validation is shown beside it.
- **gain**: among ``--gains``, the one with the lowest mean interval score of the adaptive
  band (the Winkler score of mean +- 2 sigma at alpha 0.05: its width plus 40 times each miss,
  over 2 sigma_i like the NRMSE; a proper score, so a band cannot win by being wide or by
  chasing the target), applied to the chosen calibration, compared on the variables where
  every gain's band stays finite; where the fresh sea and the cross-fitted validation prefer
  different gains, the default ``ADAPTIVE_GAIN`` stays. (The first run, on the main job's
  trial 4, decided on the fresh sea alone; it preferred 0.01 by 0.2 % where validation
  preferred 0.03 by 1.7 %, and the default was kept by judgement: this rule says so in
  advance for the next run.)

Both band rules leave out a target the model's safety hands to persistence (it is served with
persistence's band, and its MC spread is 0).
- **guard**: per variable, the gain on the residual fitted on every validation window by
  each loss (the NRMSE's bounded minimum; the MSE's ``<r, e> / <r, r>`` clipped to [0, 1]),
  scored on every window of the fresh sea (dropout off) as a ratio to the model's own linear
  part; the loss whose worst variable is lower wins.

    python benchmarks/band_defaults.py --model PATH.safetensors [--fresh-seed 2]
        [--gains 0 0.003 0.01 0.03 0.1 0.3] [--samples 50] [--out benchmarks/results]

Writes ``band-defaults.csv`` (per evaluation set and choice: coverage per variable in %, the
worst deviation from 95, the mean interval score and CRPS, the interval score per variable),
``band-defaults-summary.csv`` (the same, the coverage as its range over the variables),
``band-defaults-guard.csv`` (per variable: both gains and their fresh-sea ratios to the
linear part), ``band-defaults.json`` (the decisions, the model's digest and the data) and
``band-defaults-versions.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from robust_map import versions  # benchmarks/, the script's own folder

from hpo_nowcast.data.records import load_records
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data
from hpo_nowcast.evaluation.band import ADAPTIVE_GAIN, CALIBRATIONS, COVERAGE_TARGET
from hpo_nowcast.evaluation.forecasts import (
    MonteCarloForecast,
    adaptive_std,
    every_nth,
    fit_calibration,
    monte_carlo_forecast,
)
from hpo_nowcast.metrics import coverage, crps_gaussian, nrmse, target_sigma
from hpo_nowcast.models.checkpoint import load_checkpoint
from hpo_nowcast.models.training import predict

ALPHA = 0.05  # the band mean +- 2 sigma is read as a central 95 % interval


def interval_score(forecast: MonteCarloForecast, std: np.ndarray) -> np.ndarray:
    """Mean Winkler score of mean +- 2 std per variable, over 2 sigma_i: (K,)."""
    miss = np.maximum(np.abs(forecast.truth - forecast.mean) - 2 * std, 0.0)
    score = 4 * std + (2 / ALPHA) * miss
    return score.reshape(-1, score.shape[-1]).mean(axis=0) / (2 * target_sigma(forecast.truth))


def subset(forecast: MonteCarloForecast, keep: np.ndarray) -> MonteCarloForecast:
    return MonteCarloForecast(
        forecast.truth[keep],
        forecast.mean[keep],
        forecast.std[keep],
        forecast.index[keep],
        forecast.start[keep],
        forecast.segment[keep],
    )


def fresh_windows(checkpoint, data, seed: int, stride: int) -> WindowSet:
    """Every ``stride``-th window of the surrogate's runs at ``seed``, in the model's scaling."""
    fresh = load_records(checkpoint.config.replace("data", surrogate_seed=seed).data)
    segments = [Segment(record.name, 0, record.values) for record in fresh]
    config = checkpoint.config.data
    return WindowSet(
        segments,
        data.scaler,
        data.inputs,
        data.targets,
        config.encoder_length,
        config.decoder_length,
        stride,
    )


def row(name: str, forecast: MonteCarloForecast, std: np.ndarray, targets, judged) -> dict:
    """Coverage per variable (%); over the ``judged`` variables (a boolean mask), its worst
    deviation from 95 and the mean interval score and CRPS, and per variable the interval
    score, to compare candidates on the variables where all of them are finite."""
    shares = 100 * coverage(forecast.truth, forecast.mean, std)
    with np.errstate(invalid="ignore", over="ignore"):
        scores = interval_score(forecast, std)
        crps = crps_gaussian(forecast.truth, forecast.mean, std)
    return {
        "set and band": name,
        **dict(zip(targets, shares, strict=True)),
        "worst |x - 95|": float(np.abs(shares[judged] - 100 * COVERAGE_TARGET).max()),
        "interval score": float(np.mean(scores[judged])),
        "crps": float(np.mean(crps[judged])),
        **{f"interval score {t}": float(v) for t, v in zip(targets, scores, strict=True)},
    }


def cross_fitted(validation: MonteCarloForecast, kind: str, gain: float | None) -> tuple:
    """The validation windows scored by a calibration fitted on the other half's segments."""
    odd = validation.segment % 2 == 1
    parts, stds = [], []
    for fit_on in (odd, ~odd):
        scored = subset(validation, ~fit_on)
        calibration = fit_calibration(subset(validation, fit_on), kind=kind)
        std = scored.calibrated_std(calibration)
        stds.append(std if gain is None else adaptive_std(scored, std, gain))
        parts.append(scored)
    joined = MonteCarloForecast(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in ("truth", "mean", "std")),
        *(np.concatenate([getattr(p, f) for p in parts]) for f in ("index", "start", "segment")),
    )
    return joined, np.concatenate(stds)


def guard_gains(residual: np.ndarray, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per variable, the NRMSE gain (bounded minimum) and the MSE gain (closed form), [0, 1]."""
    from scipy.optimize import minimize_scalar

    by_nrmse, by_mse = np.ones(residual.shape[-1]), np.ones(residual.shape[-1])
    for k in range(residual.shape[-1]):
        r, e = residual[..., k], error[..., k]
        if not np.any(r):
            continue

        def nrmse_at(g: float, r=r, e=e) -> float:
            return float(np.sqrt(np.mean((e - g * r) ** 2, axis=1)).mean())

        by_nrmse[k] = minimize_scalar(nrmse_at, bounds=(0.0, 1.0), method="bounded").x
        by_mse[k] = float(np.clip(np.sum(r * e) / np.sum(r * r), 0.0, 1.0))
    return by_nrmse, by_mse


@torch.no_grad()
def parts_of(model, windows: WindowSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truth, the linear part and the unguarded residual (N, T', K), scaled, float64."""
    x, y = windows.tensors()
    linear = model._linear(x).double().numpy()
    return y.double().numpy(), linear, predict(model, windows).astype(np.float64) - linear


def unguarded_parts(model, *sets: WindowSet) -> list[tuple[np.ndarray, ...]]:
    """:func:`parts_of` each window set with the guard and safety off, as
    ``training.fit_residual_gain`` fits the guard; the model's own are restored after."""
    kept_gain, kept_safety = model.residual_gain.clone(), model.safety
    model.safety = None
    model.residual_gain.fill_(1.0)
    try:
        return [parts_of(model, windows) for windows in sets]
    finally:
        model.residual_gain.copy_(kept_gain)
        model.safety = kept_safety


def guard_table(checkpoint, data, fresh_all: WindowSet) -> pd.DataFrame:
    model = checkpoint.model
    kept_gain = model.residual_gain.clone()
    (y, linear, residual), (truth, fresh_linear, fresh_residual) = unguarded_parts(
        model, data.validation.with_stride(1), fresh_all
    )
    by_nrmse, by_mse = guard_gains(residual, y - linear)
    physical = data.to_physical
    truth = physical(truth)

    def score(gain: np.ndarray) -> np.ndarray:
        return nrmse(truth, physical(fresh_linear + gain * fresh_residual))

    map_score = score(np.zeros_like(by_nrmse))
    return pd.DataFrame(
        {
            "gain (NRMSE, validation)": by_nrmse,
            "gain (MSE, validation)": by_mse,
            "gain (the model's)": kept_gain.numpy(),
            "fresh sea: linear part": map_score,
            "fresh sea: NRMSE gain / linear": score(by_nrmse) / map_score,
            "fresh sea: MSE gain / linear": score(by_mse) / map_score,
            "fresh sea: unguarded / linear": score(np.ones_like(by_nrmse)) / map_score,
        },
        index=list(data.targets),
    )


def summary(table: pd.DataFrame, targets: list[str]) -> pd.DataFrame:
    """The docs' view of ``band-defaults.csv``: per set and band, the coverage's range over
    the variables, its worst deviation from 95 and the mean scores, at 4 digits."""
    shares = table[targets]
    return pd.DataFrame(
        {
            "set and band": table["set and band"],
            "coverage % (lowest)": shares.min(axis=1).map("{:.2f}".format),
            "coverage % (highest)": shares.max(axis=1).map("{:.2f}".format),
            "worst |x - 95| (judged)": table["worst |x - 95|"].map("{:.2f}".format),
            "interval score (judged)": table["interval score"].map("{:.4g}".format),
            "CRPS (judged)": table["crps"].map("{:.4g}".format),
        }
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True, help="a checkpoint (.safetensors)")
    parser.add_argument("--fresh-seed", type=int, default=2)
    parser.add_argument("--fresh-stride", type=int, default=1)
    parser.add_argument("--validation-stride", type=int, default=1)
    parser.add_argument("--gains", type=float, nargs="+", default=[0, 0.003, 0.01, 0.03, 0.1, 0.3])
    parser.add_argument("--samples", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    if args.fresh_seed == 1:
        raise SystemExit("seed 1 is the scoring sea: decide on another (--fresh-seed 2)")
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()

    checkpoint = load_checkpoint(args.model)
    config = checkpoint.config.replace("data", train_stride=1, validation_stride=1)
    data = prepare_data(config.data)
    targets = list(data.targets)
    model = checkpoint.model
    # A target the safety hands to persistence is served with persistence's band, not the
    # MC band (its MC spread is 0): the band's choices are judged on the others.
    handed = {t for t, _ in (checkpoint.extra.get("safety") or {}).get("persistence", [])}
    judged = np.array([k not in handed for k in range(len(targets))])
    validation = monte_carlo_forecast(
        model,
        data.validation,
        data,
        args.samples,
        seed=1,  # evaluate's seed for its validation part
        index=every_nth(data.validation, args.validation_stride),
    )
    fresh_all = fresh_windows(checkpoint, data, args.fresh_seed, 1)
    fresh = monte_carlo_forecast(
        model,
        fresh_all,
        data,
        args.samples,
        seed=args.fresh_seed,
        index=every_nth(fresh_all, args.fresh_stride),
    )

    rows = [row("validation: MC dropout band", validation, validation.std, targets, judged)]
    rows.append(row("fresh sea: MC dropout band", fresh, fresh.std, targets, judged))
    static, worst = {}, {}
    for kind in CALIBRATIONS:
        scored, std = cross_fitted(validation, kind, None)
        rows.append(row(f"validation, cross-fitted: static {kind}", scored, std, targets, judged))
        static[kind] = fresh.calibrated_std(fit_calibration(validation, kind=kind))
        rows.append(row(f"fresh sea: static {kind}", fresh, static[kind], targets, judged))
        worst[kind] = rows[-1]["worst |x - 95|"]
    kind = min(CALIBRATIONS, key=lambda k: worst[k])
    scores = {"validation": {}, "fresh sea": {}}
    for gain in args.gains:
        scored, std = cross_fitted(validation, kind, gain)
        name = f"validation, cross-fitted: {kind}, gain {gain:g}"
        rows.append(row(name, scored, std, targets, judged))
        fresh_row = row(
            f"fresh sea: {kind}, gain {gain:g}",
            fresh,
            adaptive_std(fresh, static[kind], gain),
            targets,
            judged,
        )
        rows.append(fresh_row)
        for part, scored_row in zip(scores, rows[-2:], strict=True):
            scores[part][gain] = np.array([scored_row[f"interval score {t}"] for t in targets])
    # Compared on the judged variables where every gain's band stays finite.
    common = judged & np.all(
        [np.isfinite(v) for part in scores.values() for v in part.values()], axis=0
    )
    means = {
        part: {g: float(v[common].mean()) for g, v in found.items()}
        for part, found in scores.items()
    }
    best = {part: min(found, key=found.get) for part, found in means.items()}
    # The default changes only where both sets prefer the same other gain.
    gain = best["fresh sea"] if len(set(best.values())) == 1 else ADAPTIVE_GAIN
    guard = guard_table(checkpoint, data, fresh_all)
    loss = (
        "NRMSE"
        if guard["fresh sea: NRMSE gain / linear"].max()
        <= guard["fresh sea: MSE gain / linear"].max()
        else "MSE"
    )

    args.out.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame(rows)
    table.to_csv(args.out / "band-defaults.csv", index=False, float_format="%.4g")
    summary(table, targets).to_csv(args.out / "band-defaults-summary.csv", index=False)
    guard.index.name = "variable"
    guard.to_csv(args.out / "band-defaults-guard.csv", float_format="%.4g")
    decision = {
        "model": str(args.model),
        "model_sha256": hashlib.sha256(Path(args.model).read_bytes()).hexdigest(),
        "validation_windows": int(len(validation.index)),
        "fresh_seed": args.fresh_seed,
        "fresh_windows_band": int(len(fresh.index)),
        "fresh_windows_guard": len(fresh_all),
        "samples": args.samples,
        "handed_to_persistence": [targets[k] for k in sorted(handed)],
        "calibration": {
            "chosen": kind,
            "default": "per-variable",
            "fresh_worst": worst,
        },
        "adaptive_gain": {
            "chosen": gain,
            "default": ADAPTIVE_GAIN,
            "best": {part: found for part, found in best.items()},
            "interval_score": {
                part: {f"{g:g}": v for g, v in found.items()} for part, found in means.items()
            },
            "compared_on": [t for t, c in zip(targets, common, strict=True) if c],
        },
        "guard_loss": {
            "chosen": loss,
            "default": "NRMSE",
            "fresh_worst_ratio": {
                "NRMSE": float(guard["fresh sea: NRMSE gain / linear"].max()),
                "MSE": float(guard["fresh sea: MSE gain / linear"].max()),
            },
        },
        "seconds": round(time.perf_counter() - started, 1),
    }
    (args.out / "band-defaults.json").write_text(json.dumps(decision, indent=1) + "\n")
    command = "python benchmarks/band_defaults.py " + " ".join(sys.argv[1:])
    (args.out / "band-defaults-versions.json").write_text(
        json.dumps({"command": command, **versions()}, indent=1) + "\n"
    )
    print(table.set_index("set and band").to_markdown(floatfmt=".4g"))
    print(guard.to_markdown(floatfmt=".4g"))
    print(json.dumps(decision, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
