"""Latency of one nowcast with 200 MC-dropout realizations, on one CPU thread.

For RNN, GRU and LSTM (1 layer, 100 hidden units, 10 variables, 25 -> 30 steps), measured in
one run, side by side:

- ``plain eager``: what one writes first in PyTorch: the window repeated 200 times through an
  ``nn.GRU`` (``nn.LSTM``, ``nn.RNN``) encoder and decoder, the decoder fed z_T at all 30 steps,
  masks multiplied in;
- ``ours eager``: :class:`MonteCarloProgram` on the eager model (the encoder once per window,
  z_T's input projection once, only the recurrent product per step and realization);
- ``ours torch.export`` and ``ours onnxruntime``: the same function exported;
- ``nowcast (...)``: :meth:`Nowcaster.forecast` end to end on the fastest format: drawing the
  masks, scaling, the forward pass, mean and band in physical units.

Next to them, the FLOP bound: the floating-point work of our algorithm divided by this
machine's measured single-thread GEMM rate on the decoder's matrix shape.

The table is printed and written to ``benchmarks/results/nowcast-latency.csv`` (``--results``
moves it). Last, ``--cold-start`` fresh processes each load the GRU's ``.onnx`` nowcaster and
make its first forecast (``benchmarks/results/nowcast-cold-start.csv``): the wall time, the
peak resident memory, and which of torch, Lightning, Optuna and pandas they loaded (none
should).

    python benchmarks/nowcast_latency.py [--repeats 300] [--samples 200] [--cold-start 5]

``--model CHECKPOINT [...]`` measures instead saved hybrids (a study's final model: ``refit``'s
checkpoint), and ``--architecture 1x34`` untrained GRU hybrids of that shape (the 5 ms pick of
``benchmarks/results/latency-budgets.csv``), as their users get them: exported to ``.onnx``
and ``.pt2``, one 200-realization nowcast end to end (:meth:`Nowcaster.forecast`), with
the guard and with the guard taken out (the residual unscaled, as before the guard), the two
formats and variants in turn, round after round, in one run; writes
``benchmarks/results/nowcast-latency-guard.csv``.

    python benchmarks/nowcast_latency.py --model PATH/refit/trial-T-seed-S.safetensors \
        --architecture 1x20 1x34
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from provenance import write_versions  # benchmarks/, the script's own folder
from torch import nn

from hpo_nowcast.config import RunConfig
from hpo_nowcast.models.checkpoint import Checkpoint
from hpo_nowcast.models.model import CELL_TYPES, Seq2Seq
from hpo_nowcast.onboard.export import MonteCarloProgram, export_model
from hpo_nowcast.onboard.nowcaster import Nowcaster
from hpo_nowcast.onboard.runtime import load_model

T, T2, D, H = 25, 30, 10, 100
GATES = {"rnn": 1, "gru": 3, "lstm": 4}


class PlainSeq2Seq(nn.Module):
    """The straightforward eager MC version: every realization runs the whole network."""

    def __init__(self, cell: str) -> None:
        super().__init__()
        self.encoder = CELL_TYPES[cell](D, H, batch_first=True)
        self.decoder = CELL_TYPES[cell](H, H, batch_first=True)
        self.head = nn.Linear(H, D)

    def forward(self, x: torch.Tensor, decoder_mask: torch.Tensor, output_mask: torch.Tensor):
        out, state = self.encoder(x)
        z = (out[:, -1:] * decoder_mask[:, None]).expand(-1, T2, -1)
        d, _ = self.decoder(z, state)
        return self.head(d * output_mask[:, None])


def timed(function, repeats: int) -> tuple[float, float]:
    for _ in range(max(10, repeats // 10)):
        function()
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        seconds.append(time.perf_counter() - started)
    ms = 1000 * np.array(seconds)
    return float(np.median(ms)), float(np.percentile(ms, 99))


def gemm_rate(samples: int, gates: int) -> float:
    """Single-thread GFLOP/s of the decoder's per-step product (samples x H) @ (H x gates*H)."""
    a, b = torch.randn(samples, H), torch.randn(H, gates * H)
    flops = 2 * samples * H * gates * H
    for _ in range(200):
        a @ b
    count, started = 2000, time.perf_counter()
    for _ in range(count):
        a @ b
    return flops * count / (time.perf_counter() - started) / 1e9


def our_flops(cell: str, samples: int) -> float:
    g = GATES[cell] * H
    encoder = T * 2 * (D * g + H * g)  # one window
    projection = 2 * H * g  # z_T's input projection, once per window
    decoder = samples * T2 * 2 * H * g  # the recurrent product per step and realization
    head = samples * T2 * 2 * H * D
    return encoder + projection + decoder + head


def window_data() -> dict:
    """What a checkpoint records of the data: D variables in and out, T -> T' steps."""
    names = [f"v{i}" for i in range(D)]
    return {
        "variables": names,
        "inputs": names,
        "targets": names,
        "rate_hz": 8.6,
        "encoder_steps": T,
        "decoder_steps": T2,
        "scaler": {"variables": names, "minimum": [-1.0] * D, "maximum": [1.0] * D},
    }


def measure(cell: str, S: int, repeats: int, folder: Path) -> list[tuple]:
    """Rows (cell, what, median ms, p99 ms, share of the FLOP bound, file bytes) of one cell."""
    torch.manual_seed(0)
    config = RunConfig().replace("model", cell=cell, hidden_units=H, dropout=0.2)
    model = Seq2Seq(D, D, T, T2, config.model).eval()
    checkpoint = Checkpoint(model, config, window_data(), {"mc_samples": S})
    x = torch.randn(1, T, D)
    masks = model.draw_masks(S, torch.Generator().manual_seed(1))
    plain = PlainSeq2Seq(cell).eval()
    repeated = x.repeat(S, 1, 1)
    program = MonteCarloProgram(model)
    tensors = list(masks.values())
    results: dict[str, tuple] = {}
    with torch.no_grad():
        results["plain eager"] = timed(
            lambda: plain(repeated, masks["decoder_input.0"], masks["output"]), repeats
        )
        results["ours eager"] = timed(lambda: program(x, *tensors), repeats)
    arrays = {k: v.numpy() for k, v in masks.items()}
    window = x.numpy()
    loaded = {}
    for label, suffix in (("ours torch.export", ".pt2"), ("ours onnxruntime", ".onnx")):
        path = export_model(checkpoint, folder / f"{cell}{suffix}")
        loaded[label] = load_model(path, threads=1)
        run = loaded[label].run
        results[label] = (*timed(lambda run=run: run(window, arrays), repeats), path.stat().st_size)
    fastest = min(loaded, key=lambda k: results[k][0])
    nowcaster = Nowcaster(loaded[fastest], samples=S)
    for row in np.random.default_rng(0).standard_normal((T, D)) * 0.5:
        nowcaster.push(row)
    results[f"nowcast ({fastest.removeprefix('ours ')})"] = timed(nowcaster.forecast, repeats)
    rate = gemm_rate(S, GATES[cell])
    bound_ms = 1000 * our_flops(cell, S) / (rate * 1e9)
    rows = [
        (cell, label, p50, p99, bound_ms / p50, size[0] if size else None)
        for label, (p50, p99, *size) in results.items()
    ]
    rows.append((cell, f"FLOP bound ({rate:.0f} GFLOP/s GEMM)", bound_ms, None, 1.0, None))
    return rows


class _Unguarded(Seq2Seq):
    """The same hybrid with its guard taken out: the residual unscaled."""

    def _guarded(self, residual: torch.Tensor) -> torch.Tensor:
        return residual


def hybrid_of(architecture: str) -> Checkpoint:
    """An untrained GRU hybrid of ``LAYERSxUNITS`` with a guard (gains in [0, 1]) on the
    embedded data's shape: the latency of a model depends on its shape, not its weights."""
    layers, units = (int(n) for n in architecture.lower().split("x"))
    torch.manual_seed(0)
    config = RunConfig().replace(
        "model", cell="gru", num_layers=layers, hidden_units=units, dropout=0.1, skip="linear"
    )
    model = Seq2Seq(D, D, T, T2, config.model).eval()
    nn.init.normal_(model.head.weight, std=0.01)
    model.residual_gain.copy_(torch.rand(D))
    return Checkpoint(model, config, window_data(), {})


def measure_guard(
    checkpoint: Checkpoint, label: str, samples: int, repeats: int, rounds: int, folder: Path
) -> pd.DataFrame:
    """Nowcast latency of a hybrid with and without its guard, in .onnx and .pt2."""
    if checkpoint.model.skip is None:
        raise SystemExit(f"{label}: not a hybrid (model.skip: none); it has no guard")
    unguarded = _Unguarded(
        checkpoint.model.input_size,
        checkpoint.model.output_size,
        checkpoint.model.encoder_steps,
        checkpoint.model.decoder_steps,
        checkpoint.model.config,
    )
    unguarded.load_state_dict(checkpoint.model.state_dict())
    unguarded.eval()
    variants = {"guarded": checkpoint.model, "unguarded": unguarded}
    extra = {**checkpoint.extra, "mc_samples": samples}
    nowcasters = {}
    for name, model in variants.items():
        variant = Checkpoint(model, checkpoint.config, checkpoint.data, extra)
        for suffix in (".onnx", ".pt2"):
            exported = load_model(export_model(variant, folder / f"{name}{suffix}"), threads=1)
            nowcaster = Nowcaster(exported, samples=samples)
            window = np.random.default_rng(0).standard_normal(
                (nowcaster.encoder_steps, len(nowcaster.inputs))
            )
            for row in window * 0.1:
                nowcaster.push(row)
            nowcasters[(name, suffix.lstrip("."))] = nowcaster
    times: dict[tuple[str, str], list[float]] = {key: [] for key in nowcasters}
    for _ in range(rounds):  # interleaved: the machine's noise falls on every variant alike
        for key, nowcaster in nowcasters.items():
            for _ in range(max(5, repeats // 20)):
                nowcaster.forecast()
            for _ in range(repeats):
                started = time.perf_counter()
                nowcaster.forecast()
                times[key].append(1000 * (time.perf_counter() - started))
    rows = []
    for (name, runtime), ms in times.items():
        reference = np.array(times[("unguarded", runtime)])
        rows.append(
            {
                "model": label,
                "guard": name,
                "runtime": runtime,
                "median_ms": float(np.median(ms)),
                "p99_ms": float(np.percentile(ms, 99)),
                "p99_to_unguarded": float(np.percentile(ms, 99) / np.percentile(reference, 99)),
                "forecasts": len(ms),
            }
        )
    frame = pd.DataFrame(rows)
    c = checkpoint.model.config
    frame.attrs["model"] = (
        f"{label}: {c.cell.upper()}+linear, {c.num_layers} x {c.hidden_units}, "
        f"dropout {c.dropout:.3g}, {samples} realizations, 1 thread"
    )
    return frame


def measure_checks(
    checkpoint: Checkpoint, label: str, samples: int, repeats: int, rounds: int, folder: Path
) -> pd.DataFrame:
    """One step of the Nowcaster on a real stream (a fresh paper sea, seed 1, run 1, at the
    model's rate): a sample pushed, the forecast it completes, in .onnx. ``today``: the model
    without its safety and the Nowcaster without checks, as before the safety existed;
    ``checks``: the model with its switch and hand-off, the Nowcaster with its novelty and
    realized-error checks, fallbacks and the on-line map (and ``checks, no on-line map``)."""
    from hpo_nowcast.data.records import surrogate_records

    if checkpoint.model.safety is None:
        raise SystemExit(f"{label}: has no safety (trained before models/safety.py)")
    spec = checkpoint.model.safety.spec
    extra = {**checkpoint.extra, "mc_samples": samples}
    paths = {}
    for name, safety in (("today", None), ("checks", spec)):
        checkpoint.model.set_safety(safety)
        variant = Checkpoint(checkpoint.model, checkpoint.config, checkpoint.data, extra)
        paths[name] = export_model(variant, folder / f"{name}.onnx")
    checkpoint.model.set_safety(spec)
    variants = {
        "today": (paths["today"], {"checks": False}),
        "checks": (paths["checks"], {"checks": True, "online": True}),
        "checks, no on-line map": (paths["checks"], {"checks": True, "online": False}),
    }
    data = checkpoint.data
    run = surrogate_records(1, float(data["rate_hz"]))[0]
    values = run.values[:, [run.variables.index(v) for v in data["inputs"]]]
    nowcasters, positions = {}, {}
    for name, (path, options) in variants.items():
        nowcaster = Nowcaster(load_model(path, threads=1), samples=samples, **options)
        nowcaster.push(values[:400])  # past the first window and the first verified forecasts
        nowcasters[name], positions[name] = nowcaster, 400
    times: dict[str, list[float]] = {name: [] for name in nowcasters}
    for _ in range(rounds):  # interleaved: the machine's noise falls on every variant alike
        for name, nowcaster in nowcasters.items():
            for _ in range(repeats):
                row = values[positions[name] % len(values)]
                positions[name] += 1
                started = time.perf_counter()
                nowcaster.push(row)
                times[name].append(1000 * (time.perf_counter() - started))
    reference = np.array(times["today"])
    rows = [
        {
            "model": label,
            "nowcaster": name,
            "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)),
            "p99_to_today": float(np.percentile(ms, 99) / np.percentile(reference, 99)),
            "steps": len(ms),
        }
        for name, ms in times.items()
    ]
    return pd.DataFrame(rows)


COLD_START = """
import sys, time
started = time.perf_counter()
import numpy as np
from hpo_nowcast import Nowcaster
nowcaster = Nowcaster.load(sys.argv[1], samples=200, threads=1)
window = np.zeros((nowcaster.encoder_steps, len(nowcaster.inputs)))
assert nowcaster.push(window)  # the first forecast
seconds = time.perf_counter() - started
heavy = [m for m in ("torch", "lightning", "optuna", "pandas") if m in sys.modules]
# VmHWM: this process's peak resident memory (getrusage's maxrss would count the parent's
# memory at fork time)
status = open("/proc/self/status").read().split("VmHWM:")[1]
rss = float(status.split()[0]) / 1024
print(seconds, rss, ",".join(heavy) or "none")
"""


def cold_start(path: Path, repeats: int) -> dict:
    """A fresh process that loads the model and makes its first forecast: wall time (the
    interpreter's start included), time from its first import, peak resident memory."""
    walls, insides, peaks, heavy = [], [], [], ""
    for _ in range(repeats):
        started = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-c", COLD_START, str(path)],
            capture_output=True,
            text=True,
            check=True,
        )
        walls.append(time.perf_counter() - started)
        inside, rss, heavy = done.stdout.split()
        insides.append(float(inside))
        peaks.append(float(rss))
    return {
        "model": path.name,
        "wall_s_median": float(np.median(walls)),
        "wall_s_max": float(np.max(walls)),
        "from_import_s_median": float(np.median(insides)),
        "peak_rss_mib_median": float(np.median(peaks)),
        "training_stack_loaded": heavy,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--cells", nargs="+", default=["rnn", "gru", "lstm"])
    parser.add_argument(
        "--cold-start",
        type=int,
        default=5,
        help="fresh processes that load the GRU .onnx and forecast once (0: none)",
    )
    parser.add_argument("--results", default=str(Path(__file__).resolve().parent / "results"))
    parser.add_argument(
        "--model", nargs="+", help="saved hybrids: their nowcast with and without the guard"
    )
    parser.add_argument(
        "--architecture",
        nargs="+",
        default=[],
        help="with --model: also untrained GRU hybrids of these shapes, LAYERSxUNITS (1x34)",
    )
    parser.add_argument("--rounds", type=int, default=5, help="--model: interleaved rounds")
    parser.add_argument(
        "--checks",
        action="store_true",
        help="with --model: one Nowcaster step with its on-board checks against today's",
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    for noisy in ("torch.onnx", "torch.export", "torch._export", "onnxscript"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    torch.set_num_threads(1)
    folder = Path(tempfile.mkdtemp())
    if args.model:
        from hpo_nowcast.models.checkpoint import load_checkpoint

        models = {Path(m).name: load_checkpoint(m) for m in args.model}
        if args.checks:
            frame = pd.concat(
                [
                    measure_checks(c, label, args.samples, args.repeats, args.rounds, folder)
                    for label, c in models.items()
                ],
                ignore_index=True,
            )
            results = Path(args.results)
            results.mkdir(parents=True, exist_ok=True)
            frame.to_csv(results / "nowcast-latency-checks.csv", index=False, float_format="%.4g")
            print(frame.to_markdown(index=False, floatfmt=".3f"))
            return
        models.update({f"untrained {a}": hybrid_of(a) for a in args.architecture})
        frames = []
        for label, checkpoint in models.items():
            frames.append(
                measure_guard(checkpoint, label, args.samples, args.repeats, args.rounds, folder)
            )
            print(frames[-1].attrs["model"])
        frame = pd.concat(frames, ignore_index=True)
        results = Path(args.results)
        results.mkdir(parents=True, exist_ok=True)
        frame.to_csv(results / "nowcast-latency-guard.csv", index=False, float_format="%.4g")
        print(frame.to_markdown(index=False, floatfmt=".3f"))
        return
    rows = [row for cell in args.cells for row in measure(cell, args.samples, args.repeats, folder)]
    print(
        f"one nowcast, {args.samples} MC realizations, 1 thread, hidden {H}, 1 layer, "
        f"{args.repeats} repeats; the sample period at 8.6 Hz is 116 ms\n"
    )
    table = [
        {
            "cell": cell,
            "what": label,
            "median (ms)": f"{p50:.2f}",
            "p99 (ms)": "" if p99 is None else f"{p99:.2f}",
            "share of FLOP bound": f"{share:.2f}",
            "file": "" if size is None else f"{size / 1024:.0f} KiB",
        }
        for cell, label, p50, p99, share, size in rows
    ]
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(table).to_csv(results / "nowcast-latency.csv", index=False)
    write_versions(results / "nowcast-latency.csv")
    print("| " + " | ".join(table[0]) + " |")
    print("|" + "---|" * len(table[0]))
    for row in table:
        print("| " + " | ".join(row.values()) + " |")
    onnx = folder / "gru.onnx"
    if args.cold_start and onnx.is_file():
        row = cold_start(onnx, args.cold_start)
        results = Path(args.results)
        results.mkdir(parents=True, exist_ok=True)
        frame = pd.DataFrame([row])
        frame.to_csv(results / "nowcast-cold-start.csv", index=False, float_format="%.3f")
        print("\nA fresh process: load the GRU .onnx nowcaster, make its first forecast")
        print(frame.to_markdown(index=False, floatfmt=".3f"))


if __name__ == "__main__":
    main()
