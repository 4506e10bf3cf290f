"""Does the uncertainty band notice when the sea changes? A replay through a switch.

The record is two runs spliced with a crossfade: the first half of a run of one sea condition
(default the paper's), then, after a raised-cosine crossfade of ``--crossfade-s`` seconds,
the second half of the run of the same index in another (default beam seas), both at the
model's rate and drawn with a seed the model never trained on (``--seed 1``). A splice, not
one simulated run whose sea changes: the ship's state jumps within the crossfade, which a
real change of heading or sea would spread over minutes, so this is the harder case.

The record is replayed through the exported, calibrated model (``hpo-nowcast nowcast``'s
path) with the adaptive band and with the static band. For every forecast step whose truth
has arrived: inside the band or not. Coverage is the share inside over a rolling 60 s window
of verification times, per target and its mean over the targets. The recovery time is how
long after the end of the crossfade the mean coverage comes back within 95 +- 2 % and stays
there for at least 60 s.

    python benchmarks/condition_switch.py --model MODEL.safetensors [--before paper]
        [--after beam-seas] [--seed 1] [--run 1] [--samples N]
        [--out benchmarks/results/sea-conditions]

Writes ``switch-coverage.csv`` (about once a second of verification time: each target's and
the mean rolling coverage, adaptive and static), ``switch.json`` (the recovery times and the
mean coverage before and after) and ``switch.png``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

from hpo_nowcast.data.records import Record, surrogate_records, write_records
from hpo_nowcast.onboard.replay import ReplayOptions, forecast_frame, replay_record
from hpo_nowcast.onboard.runtime import load_model

ROOT = Path(__file__).resolve().parents[1]
WINDOW_S, TARGET, TOLERANCE = 60.0, 0.95, 0.02


def spliced(before: Record, after: Record, crossfade_s: float) -> tuple[Record, float, float]:
    """The first half of ``before``, then the second half of ``after``, blended over
    ``crossfade_s`` seconds; and the crossfade's start and end times."""
    n = min(len(before.values), len(after.values))
    fade = max(1, int(round(crossfade_s * before.rate_hz)))
    start = n // 2 - fade // 2
    weight = np.zeros(n)
    weight[start : start + fade] = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    weight[start + fade :] = 1.0
    columns = [after.variables.index(v) for v in before.variables]
    values = (1 - weight[:, None]) * before.values[:n] + weight[:, None] * after.values[:n, columns]
    record = Record("switch", before.rate_hz, before.variables, values, before.start_s)
    rate = before.rate_hz
    return record, before.start_s + start / rate, before.start_s + (start + fade) / rate


def rolling_coverage(
    record_csv: Path, model: Path, adapt: bool, samples: int | None = None
) -> pd.DataFrame:
    """Per verification time, the share of truths inside the band over the last 60 s."""
    replay = replay_record(model, record_csv, ReplayOptions(samples=samples, adapt=adapt))
    targets = replay.nowcaster.targets
    frame = forecast_frame(replay.forecasts, targets)
    times = replay.record.start_s + np.arange(len(replay.record.values)) / replay.record.rate_hz
    index = np.round((frame["time_s"].to_numpy() - times[0]) * replay.record.rate_hz).astype(int)
    known = index < len(times)
    frame, index = frame[known], index[known]
    inside = {}
    for target in targets:
        truth = replay.record.values[index, replay.record.variables.index(target)]
        inside[target] = (frame[f"{target}_lower"].to_numpy() <= truth) & (
            truth <= frame[f"{target}_upper"].to_numpy()
        )
    # on the record's own sample times, so that both bands' curves share one index
    verified = pd.DataFrame(inside, index=pd.to_timedelta(times[index], unit="s"))
    verified = verified.sort_index().astype(float)
    rolled = verified.rolling(f"{int(WINDOW_S)}s").mean()
    rolled = rolled.groupby(level=0).last()
    rolled.index = rolled.index.total_seconds()
    rolled["mean"] = rolled[list(targets)].mean(axis=1)
    return rolled


def recovery_s(coverage: pd.Series, switch_end_s: float) -> float:
    """Seconds after the switch until the mean coverage is within 95 +- 2 % and stays there
    for at least 60 s (NaN: never within the record)."""
    after = coverage[coverage.index >= switch_end_s + WINDOW_S / 2]
    within = (after - TARGET).abs() <= TOLERANCE
    times = after.index.to_numpy()
    for i in np.flatnonzero(within.to_numpy()):
        stay = (times >= times[i]) & (times <= times[i] + WINDOW_S)
        if within.to_numpy()[stay].all() and times[-1] >= times[i] + WINDOW_S:
            return float(times[i] - switch_end_s)
    return float("nan")


def figure(curves: dict[str, pd.DataFrame], switch: tuple[float, float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(12, 4), sharey=True)
    for ax, (label, frame) in zip(np.atleast_1d(axes), curves.items(), strict=True):
        for column in frame.columns:
            if column != "mean":
                ax.plot(frame.index, 100 * frame[column], lw=0.6, alpha=0.5, label=column)
        ax.plot(frame.index, 100 * frame["mean"], color="black", lw=1.8, label="mean")
        ax.axvspan(*switch, color="tab:red", alpha=0.2, label="crossfade")
        ax.axhspan(
            100 * (TARGET - TOLERANCE), 100 * (TARGET + TOLERANCE), color="tab:green", alpha=0.15
        )
        ax.set(title=f"{label} band", xlabel="time (s)", ylim=(0, 101))
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("coverage over the last 60 s (%)")
    np.atleast_1d(axes)[-1].legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--before", default="paper")
    parser.add_argument("--after", default="beam-seas")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--run", type=int, default=1)
    parser.add_argument("--crossfade-s", type=float, default=10.0)
    parser.add_argument("--samples", type=int, help="MC realizations per forecast (the model's)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/sea-conditions")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rate = float(load_model(args.model).metadata["data"]["rate_hz"])
    before, after = (
        surrogate_records(args.seed, rate, condition=c)[args.run - 1]
        for c in (args.before, args.after)
    )
    record, *switch = spliced(before, after, args.crossfade_s)
    with tempfile.TemporaryDirectory() as folder:
        (path,) = write_records([record], Path(folder))
        curves = {
            "adaptive": rolling_coverage(path, args.model, adapt=True, samples=args.samples),
            "static": rolling_coverage(path, args.model, adapt=False, samples=args.samples),
        }
    table = pd.concat(curves, axis=1)
    table.index.name = "time_s"
    step = max(1, int(round(rate)))  # the file keeps one row a second; the figure has all
    table.iloc[::step].to_csv(args.out / "switch-coverage.csv", float_format="%.4f")
    write_versions(args.out / "switch-coverage.csv")
    summary = {
        "record": f"{args.before} -> {args.after}, seed {args.seed}, run {args.run}, "
        f"crossfade {args.crossfade_s:g} s from {switch[0]:.0f} s",
        **{
            f"{label} recovery_s": recovery_s(frame["mean"], switch[1])
            for label, frame in curves.items()
        },
        **{
            f"{label} coverage before / after (%)": [
                round(100 * frame["mean"][frame.index < switch[0]].mean(), 1),
                round(100 * frame["mean"][frame.index > switch[1] + WINDOW_S].mean(), 1),
            ]
            for label, frame in curves.items()
        },
    }
    (args.out / "switch.json").write_text(json.dumps(summary, indent=1) + "\n")
    figure(curves, tuple(switch), args.out / "switch.png")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
