"""The anti-aliasing filter and the resampler's clock, measured.

1. **Filters.** For Butterworth low-passes of several orders and cutoffs (a fraction of the
   output Nyquist frequency), from 129.2, 50 and 40 Hz to the model's 8.6133 Hz: the
   attenuation at the output Nyquist frequency and at the lowest frequency that folds into
   the motion band (output rate minus 1 Hz), the group delay over the motion band
   (0.05 to 1 Hz), and the largest error of resampled unit sines (0.05, 0.2, 0.5 Hz) against
   the raw sine at their stamped times, with ours (delay taken off, linear interpolation)
   and with the previous resampler (8th order, latest sample at or before each instant,
   stamps without the delay).
2. **Records at 50 Hz.** The embedded surrogate written at 50 Hz (``hpo-nowcast data
   generate --rate-hz 50``), read back as records and down-sampled to the model's rate
   (a ratio of 5.805): the test NRMSE of the linear map tuned on validation, with the
   previous resampler and with ours, next to the native 129.2 Hz path (a ratio of 15).

    python benchmarks/resampling.py [--out benchmarks/results]

Writes ``resampling-filters.csv`` and ``resampling-50hz.csv`` under ``--out``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder
from scipy import signal

from hpo_nowcast.cli import main as cli
from hpo_nowcast.config import DataConfig, RecordsConfig
from hpo_nowcast.data import seakeeping
from hpo_nowcast.data.records import Record, load_records
from hpo_nowcast.data.resampling import FILTER_CUTOFF, FILTER_ORDER, MOTION_BAND_HZ, CausalResampler
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import linear_baseline

MODEL_RATE_HZ = 129.2 / 15
CANDIDATES = [(8, 0.8), (8, 1.0), (6, 0.8), (6, 1.0), (4, 0.6), (4, 0.8), (4, 1.0), (2, 0.8)]
SINES_HZ = (0.05, 0.2, 0.5)


def previous_resample(values: np.ndarray, rate_in: float, rate_out: float) -> np.ndarray:
    """The resampler before this change: 8th order at 0.8, the latest sample at or before."""
    sos = signal.butter(8, 0.8 * rate_out / rate_in, output="sos")
    zi = signal.sosfilt_zi(sos)[:, :, None] * values[0]
    filtered, _ = signal.sosfilt(sos, values, axis=0, zi=zi)
    ratio = rate_in / rate_out
    ratio = round(ratio) if abs(ratio - round(ratio)) < 1e-6 * ratio else ratio
    count = int(np.floor((len(values) - 1) / ratio + 1e-9)) + 1
    return filtered[np.floor(np.arange(count) * ratio + 1e-9).astype(int)]


def sine_error(rate_in: float, order: int | None, cutoff: float | None) -> float:
    """Largest |resampled - raw sine at the stamp| over SINES_HZ (None: the previous one)."""
    worst = 0.0
    t = np.arange(int(200 * rate_in)) / rate_in
    for frequency in SINES_HZ:
        raw = np.sin(2 * np.pi * frequency * t)[:, None]
        if order is None:
            out = previous_resample(raw, rate_in, MODEL_RATE_HZ)[:, 0]
            stamps = np.arange(len(out)) / MODEL_RATE_HZ  # the stamps it claimed
        else:
            resampler = CausalResampler(rate_in, MODEL_RATE_HZ, 1, order, cutoff)
            out, stamps = resampler.push(raw, t)
            out = out[:, 0]
        settled = stamps > 10.0
        error = out[settled] - np.sin(2 * np.pi * frequency * stamps[settled])
        worst = max(worst, float(np.max(np.abs(error))))
    return worst


def filter_table() -> pd.DataFrame:
    rows = []
    nyquist, folds = MODEL_RATE_HZ / 2, MODEL_RATE_HZ - MOTION_BAND_HZ[1]
    for rate_in in (129.2, 50.0, 40.0):
        for order, cutoff in [(None, None), *CANDIDATES]:
            shown_order, shown_cutoff = (8, 0.8) if order is None else (order, cutoff)
            sos = signal.butter(shown_order, shown_cutoff * MODEL_RATE_HZ / rate_in, output="sos")
            _, response = signal.sosfreqz(sos, worN=[nyquist, folds], fs=rate_in)
            b, a = signal.sos2tf(sos)
            _, delay = signal.group_delay((b, a), w=np.linspace(*MOTION_BAND_HZ, 50), fs=rate_in)
            delay = delay / rate_in
            label = "previous resampler" if order is None else "ours"
            if (order, cutoff) == (FILTER_ORDER, FILTER_CUTOFF):
                label = "ours, chosen"
            rows.append(
                {
                    "from_hz": rate_in,
                    "order": shown_order,
                    "cutoff": shown_cutoff,
                    "resampler": label,
                    "dB_at_nyquist": -20 * np.log10(abs(response[0])),
                    "dB_folding_into_band": -20 * np.log10(abs(response[1])),
                    "delay_min_s": delay.min(),
                    "delay_max_s": delay.max(),
                    "max_sine_error": sine_error(rate_in, order, cutoff),
                }
            )
    return pd.DataFrame(rows)


def tuned_linear_test_nrmse(records: list[Record]) -> tuple[np.ndarray, str]:
    data = prepare_data(DataConfig(), records)
    linear = linear_baseline(data)
    x, y = data.test.tensors()
    scores = nrmse(data.to_physical(y.numpy()), data.to_physical(linear.predict(x)))
    return scores, linear.describe()


def records_at_50hz_table() -> pd.DataFrame:
    raw = seakeeping.generate(seakeeping.SurrogateConfig())
    variables = seakeeping.VARIABLES
    paths = {}
    # previous: written at 50 Hz and read back down-sampled, both with the previous resampler
    previous = [
        Record(
            f"run{i + 1}",
            MODEL_RATE_HZ,
            variables,
            previous_resample(previous_resample(v, 129.2, 50.0), 50.0, MODEL_RATE_HZ),
        )
        for i, v in enumerate(raw)
    ]
    paths["129.2 -> 50 -> 8.61 Hz, previous resampler"] = previous
    with tempfile.TemporaryDirectory() as folder:
        cli(["data", "generate", "--out", folder, "--rate-hz", "50"])
        config = DataConfig(source="records", records=RecordsConfig(folder=folder))
        paths["129.2 -> 50 -> 8.61 Hz, ours (data generate, read back)"] = load_records(config)
    paths["129.2 -> 8.61 Hz directly, ours (the embedded data)"] = load_records(DataConfig())
    rows = []
    for name, records in paths.items():
        scores, ridge = tuned_linear_test_nrmse(records)
        rows.append({"path": name, **dict(zip(variables, scores, strict=True))})
        rows[-1]["mean"] = float(np.mean(scores))
        rows[-1]["linear map"] = ridge
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    filters = filter_table()
    filters.to_csv(out / "resampling-filters.csv", index=False, float_format="%.4g")
    print(filters.to_markdown(index=False, floatfmt=".4g"))
    records = records_at_50hz_table()
    records.to_csv(out / "resampling-50hz.csv", index=False, float_format="%.4f")
    write_versions(out / "resampling-50hz.csv")
    print(records.to_markdown(index=False, floatfmt=".4f"))


if __name__ == "__main__":
    main()
