"""The on-board path through a change of sea: the served forecast's error and band, with and
without the on-line map, against the new sea's own offline map.

The record is :mod:`condition_switch`'s splice (the first half of a paper-sea run, a 10 s
crossfade, the second half of the same run of beam seas; fresh seed 1), streamed in time order
through the :class:`Nowcaster` of ``--model`` at the model's rate, its mean the deterministic
forecast (as ``score``'s), once with the on-line map and once without. Every forecast whose
truth is in the record is scored: its residual per target over 2 sigma of that target on the
record's beam-sea half (one normaliser for every predictor, the windows scaled with the
model's scaler), RMS over the horizon, averaged over a sliding 60 s window of forecast times
and over the targets that move on beam seas (their sigma at least 1 % of the training sea's).
The reference is the beam sea's own offline map: the tuned linear map fitted on the other
beam-sea runs of the same fresh sea (runs 3 to 8, its ridge chosen on run 2), on the same
windows. The recovery time is how long after the crossfade's end the served NRMSE comes
within 1.5 times the reference's and stays there to the record's end.

Also the steady paper sea: the same run of the paper's sea unspliced, with the on-line map and
without (their mean NRMSE ratio is the on-line map's cost there).

    python benchmarks/onboard_switch.py --model MODEL.safetensors [--seed 1] [--run 1]
        [--out benchmarks/results/onboard]

Writes ``switch-served.csv`` (one row a second: each variant's served NRMSE, band coverage
and share of targets on a fallback over the last 60 s, and the reference's NRMSE),
``switch-served.json`` (recovery times, the steady-sea cost, the fallbacks' counts) and
``switch-served.png``, with ``switch-served-versions.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from condition_switch import spliced  # noqa: E402
from provenance import write_versions  # noqa: E402

from hpo_nowcast.data.records import surrogate_records  # noqa: E402
from hpo_nowcast.data.windows import Segment, WindowSet  # noqa: E402
from hpo_nowcast.models.baselines import LinearBaseline  # noqa: E402
from hpo_nowcast.models.checkpoint import load_checkpoint  # noqa: E402
from hpo_nowcast.onboard.nowcaster import Nowcaster  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WINDOW_S, RATIO, MOVES = 60.0, 1.5, 0.01


@dataclasses.dataclass
class Served:
    """Per forecast of a record: the served mean, band, and what served it."""

    mean: np.ndarray  # (N, T', K)
    std: np.ndarray
    on_fallback: np.ndarray  # (N,) share of the targets served by a fallback
    counts: dict[str, int]


def serve(model: Path, values: np.ndarray, variables: tuple, rate: float, online: bool) -> Served:
    nowcaster = Nowcaster.load(model, samples=2, threads=1, deterministic_mean=True, online=online)
    columns = [variables.index(v) for v in nowcaster.inputs]
    forecasts = nowcaster.push(values[:, columns], np.arange(len(values)) / rate)
    counts: dict[str, int] = {}
    for forecast in forecasts:
        for name, reason in zip(forecast.served_by, forecast.reasons, strict=True):
            if name != "model":
                key = f"{name} ({reason})"
                counts[key] = counts.get(key, 0) + 1
    return Served(
        np.stack([f.mean for f in forecasts]),
        np.stack([f.std for f in forecasts]),
        np.array([np.mean([n != "model" for n in f.served_by]) for f in forecasts]),
        counts,
    )


def rolling(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The mean over the last 60 s of forecast times."""
    series = pd.Series(values, index=pd.to_timedelta(times, unit="s"))
    return series.rolling(f"{int(WINDOW_S)}s").mean().to_numpy()


def recovery_s(times: np.ndarray, ratio: np.ndarray, end_s: float) -> float:
    """Seconds after ``end_s`` from which ``ratio`` stays within RATIO to the end."""
    after = times >= end_s
    bad = np.flatnonzero(after & ~(ratio <= RATIO))
    if not len(bad):
        return 0.0
    if bad[-1] == len(times) - 1:
        return float("nan")
    return float(times[bad[-1] + 1] - end_s)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--run", type=int, default=1)
    parser.add_argument("--crossfade-s", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/onboard")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = load_checkpoint(args.model)
    data = checkpoint.data
    rate, steps, ahead = float(data["rate_hz"]), data["encoder_steps"], data["decoder_steps"]
    inputs, targets = tuple(data["inputs"]), tuple(data["targets"])
    scaler = checkpoint.scaler
    paper = surrogate_records(args.seed, rate)
    beam = surrogate_records(args.seed, rate, condition="beam-seas")
    record, start_s, end_s = spliced(paper[args.run - 1], beam[args.run - 1], args.crossfade_s)
    variables = record.variables

    def windows(runs) -> WindowSet:
        segments = [
            Segment(r.name, 0, r.values[:, [r.variables.index(v) for v in scaler.variables]])
            for r in runs
        ]
        return WindowSet(segments, scaler, inputs, targets, steps, ahead)

    others = [r for i, r in enumerate(beam) if i != args.run - 1]
    beam_map = LinearBaseline("auto").fit(windows(others[1:]), windows(others[:1]))
    spliced_windows = windows([record])
    x, y = spliced_windows.tensors()
    unscale = scaler.subset(targets).inverse
    truth = unscale(y.numpy())
    reference = unscale(beam_map.predict(x))
    n = len(truth)
    times = (np.arange(n) + steps - 1) / rate + record.start_s  # forecast (window-end) times
    half = times >= end_s
    sigma = truth[half].reshape(-1, len(targets)).std(axis=0)
    train_sigma = (
        (scaler.maximum - scaler.minimum)
        / 2
        * np.asarray(checkpoint.model.safety.spec["target_scale"])
        / 2
    )
    moving = sigma >= MOVES * train_sigma
    print(
        "targets that move on beam seas:",
        ", ".join(t for t, m in zip(targets, moving, strict=True) if m),
    )

    def per_forecast(guess: np.ndarray) -> np.ndarray:
        error = (truth - guess) / (2 * sigma)
        return np.sqrt(np.mean(error**2, axis=1))[:, moving].mean(axis=1)

    columns = {"reference NRMSE (beam map)": rolling(per_forecast(reference), times)}
    summary: dict = {
        "record": f"paper -> beam-seas, seed {args.seed}, run {args.run}, crossfade "
        f"{args.crossfade_s:g} s from {start_s:.0f} s to {end_s:.0f} s",
        "moving targets": [t for t, m in zip(targets, moving, strict=True) if m],
    }
    for label, online in (("on-line map", True), ("no on-line map", False)):
        served = serve(args.model, record.values, variables, rate, online)
        mean, std = served.mean[:n], served.std[:n]
        inside = (np.abs(truth - mean) <= 2 * std)[:, :, moving].mean(axis=(1, 2))
        columns[f"{label}: served NRMSE"] = rolling(per_forecast(mean), times)
        columns[f"{label}: coverage"] = rolling(inside.astype(float), times)
        columns[f"{label}: on fallback"] = rolling(served.on_fallback[:n], times)
        ratio = columns[f"{label}: served NRMSE"] / columns["reference NRMSE (beam map)"]
        summary[f"{label}: recovery_s"] = recovery_s(times, ratio, end_s)
        summary[f"{label}: served / reference 120 s after the crossfade"] = float(
            ratio[np.searchsorted(times, end_s + 120)]
        )
        summary[f"{label}: fallbacks (target-forecasts)"] = served.counts
    # the steady paper sea: the on-line map's cost
    steady = windows([paper[args.run - 1]])
    xs, ys = steady.tensors()
    steady_truth = unscale(ys.numpy())
    sigma_paper = steady_truth.reshape(-1, len(targets)).std(axis=0)
    scores = {}
    for label, online in (("on-line map", True), ("no on-line map", False)):
        run = paper[args.run - 1]
        served = serve(args.model, run.values, run.variables, rate, online)
        error = (steady_truth - served.mean[: len(steady_truth)]) / (2 * sigma_paper)
        scores[label] = float(np.sqrt(np.mean(error**2, axis=1)).mean())
        summary[f"steady paper sea, {label}: served NRMSE mean"] = scores[label]
        summary[f"steady paper sea, {label}: forecasts on a fallback"] = int(
            (served.on_fallback > 0).sum()
        )
    summary["steady paper sea: on-line / no on-line"] = (
        scores["on-line map"] / scores["no on-line map"]
    )
    table = pd.DataFrame(columns, index=pd.Index(np.round(times, 3), name="time_s"))
    step = max(1, int(round(rate)))
    table.iloc[::step].to_csv(args.out / "switch-served.csv", float_format="%.5g")
    (args.out / "switch-served.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_versions(args.out / "switch-served.csv")
    figure(table, (start_s, end_s), args.out / "switch-served.png")
    print(json.dumps(summary, indent=1))


def figure(table: pd.DataFrame, switch: tuple[float, float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    times = table.index.to_numpy()
    top.semilogy(
        times,
        table["reference NRMSE (beam map)"],
        color="black",
        lw=1.5,
        label="beam sea's own map",
    )
    for label, color in (("on-line map", "tab:blue"), ("no on-line map", "tab:orange")):
        top.semilogy(
            times, table[f"{label}: served NRMSE"], color=color, lw=1.2, label=f"served, {label}"
        )
        bottom.plot(
            times,
            100 * table[f"{label}: coverage"],
            color=color,
            lw=1.2,
            label=f"coverage, {label}",
        )
        bottom.fill_between(
            times,
            0,
            100 * table[f"{label}: on fallback"],
            color=color,
            alpha=0.15,
            label=f"targets on a fallback (%), {label}",
        )
    for axis in (top, bottom):
        axis.axvspan(*switch, color="tab:red", alpha=0.2)
        axis.grid(alpha=0.3)
    top.set(ylabel="NRMSE over the last 60 s", title="paper sea -> beam seas: the served forecast")
    bottom.axhline(95, color="green", lw=0.8)
    bottom.set(ylabel="%", xlabel="time (s)", ylim=(0, 101))
    top.legend(fontsize=7)
    bottom.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
