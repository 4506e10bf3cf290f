"""Training throughput: our Lightning training step against the trainer of before and a
plain PyTorch loop.

For each cell (hidden 100, 1 layer, batch 512, the paper's 25 -> 30 windows of 10 variables)
and for one and two torch threads, measures training windows per second of

- ours: ``Trainer.fit`` of :class:`NowcastModule` over a :class:`WindowSet` loader (the
  package's real path: window gathering, MC-dropout masks, Lightning hooks, Adam), whose
  first decoder layer computes z_T's input projection once;
- before: the same with torch's kernels for that layer too (``constant_input_training``
  off: the projection recomputed at each of the 30 steps), the trainer before that change;
- plain: a hand-written eager loop over pre-built batches of the same network
  (``nn.GRU``/``nn.LSTM``/``nn.RNN`` encoder and decoder, ``nn.Dropout`` on the decoder's
  input and output as ours, but drawn per step, ``nn.Linear``, Adam),

side by side, alternating, median of several repeats; and the FLOP bound: training FLOPs per
window (3 x forward) over the float32 GEMM rate measured in the same run on a
(512 x 256) @ (256 x 768) product.

    python benchmarks/train_throughput.py [--batches 30] [--repeats 3] [--dropout 0.2]
        [--out benchmarks/results/train-throughput.csv]

With dropout 0.2 the plain loop draws ``nn.Dropout`` masks at every step, ours one
time-locked mask per window; ``--dropout 0`` compares the two paths without dropout.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pandas as pd
import torch
from provenance import write_versions  # benchmarks/, the script's own folder
from torch import nn

from hpo_nowcast.config import ModelConfig, TrainingConfig
from hpo_nowcast.data.windows import MinMaxScaler, Segment, WindowSet
from hpo_nowcast.models.model import CELL_TYPES, Seq2Seq
from hpo_nowcast.models.training import NowcastModule, make_trainer

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
GATES = {"rnn": 1, "gru": 3, "lstm": 4}
VARIABLES, ENCODER, DECODER, HIDDEN, BATCH = 10, 25, 30, 100, 512


class PlainSeq2Seq(nn.Module):
    """The same encoder-decoder written the ordinary way, for reference."""

    def __init__(self, cell: str, dropout: float = 0.2) -> None:
        super().__init__()
        kind = CELL_TYPES[cell]
        self.encoder = kind(VARIABLES, HIDDEN, batch_first=True)
        self.decoder = kind(HIDDEN, HIDDEN, batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(HIDDEN, VARIABLES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, state = self.encoder(x)
        z = out[:, -1:, :].expand(-1, DECODER, -1)
        d, _ = self.decoder(self.drop(z), state)
        return self.head(self.drop(d))


class _Timer(pl.Callback):
    def __init__(self, warmup: int) -> None:
        self.warmup, self.start, self.end, self.windows = warmup, 0.0, 0.0, 0

    def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
        if batch_idx == self.warmup:
            self.start = time.perf_counter()

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        if batch_idx >= self.warmup:
            self.windows += len(batch[0])
            self.end = time.perf_counter()


def window_set(batches: int) -> WindowSet:
    samples = batches * BATCH + ENCODER + DECODER - 1
    rng = np.random.default_rng(0)
    values = np.cumsum(rng.standard_normal((samples, VARIABLES)), axis=0)
    scaler = MinMaxScaler.fit(values, tuple(f"v{i}" for i in range(VARIABLES)))
    names = scaler.variables
    return WindowSet([Segment("run", 0, values)], scaler, names, names, ENCODER, DECODER)


def ours(
    cell: str, windows: WindowSet, warmup: int, dropout: float, constant_input: bool = True
) -> float:
    torch.manual_seed(0)
    config = ModelConfig(cell=cell, hidden_units=HIDDEN, dropout=dropout)
    model = Seq2Seq(VARIABLES, VARIABLES, ENCODER, DECODER, config)
    model.constant_input_training = constant_input
    module = NowcastModule(model, 1e-3)
    timer = _Timer(warmup)
    trainer = make_trainer(
        TrainingConfig(max_epochs=1), [timer], progress=False, limit_val_batches=0
    )
    trainer.fit(module, train_dataloaders=windows.loader(BATCH, shuffle=True))
    return timer.windows / (timer.end - timer.start)


def plain(
    cell: str, batches: list[tuple[torch.Tensor, torch.Tensor]], warmup: int, dropout: float
) -> float:
    torch.manual_seed(0)
    model = PlainSeq2Seq(cell, dropout).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = nn.MSELoss()
    windows, start = 0, 0.0
    for i, (x, y) in enumerate(batches):
        if i == warmup:
            start = time.perf_counter()
        optimizer.zero_grad()
        loss = loss_fn(model(x), y)
        loss.backward()
        optimizer.step()
        if i >= warmup:
            windows += len(x)
    return windows / (time.perf_counter() - start)


def gemm_rate(repeats: int = 50) -> float:
    a, b = torch.randn(512, 256), torch.randn(256, 768)
    for _ in range(5):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 512 * 256 * 768 * repeats / (time.perf_counter() - start)


def training_flops_per_window(cell: str) -> float:
    g, d, m = GATES[cell], VARIABLES, HIDDEN
    forward = ENCODER * 2 * g * (d * m + m * m) + DECODER * (2 * g * 2 * m * m + 2 * m * d)
    return 3 * forward  # backward costs about twice the forward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=30, help="timed batches per measurement")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--dropout", type=float, default=0.2, help="0 compares the frameworks alone (0.2)"
    )
    parser.add_argument("--out", default=str(RESULTS / "train-throughput.csv"))
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    import logging

    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    windows = window_set(args.batches + args.warmup)
    generator = torch.Generator().manual_seed(0)
    order = torch.randperm(len(windows), generator=generator).tolist()
    batches = [windows[order[i : i + BATCH]] for i in range(0, len(order), BATCH)]
    rows = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        rate = gemm_rate()
        for cell in ("rnn", "gru", "lstm"):
            runs: dict[str, list[float]] = {"ours": [], "before": [], "plain": []}
            for _ in range(args.repeats):  # alternating, so drifts in load hit all three
                runs["ours"].append(ours(cell, windows, args.warmup, args.dropout))
                runs["before"].append(ours(cell, windows, args.warmup, args.dropout, False))
                runs["plain"].append(plain(cell, batches, args.warmup, args.dropout))
            rate_of = {name: statistics.median(values) for name, values in runs.items()}
            bound = rate / training_flops_per_window(cell)
            rows.append(
                {
                    "threads": threads,
                    "cell": cell,
                    "ours (windows/s)": round(rate_of["ours"]),
                    "before (windows/s)": round(rate_of["before"]),
                    "plain (windows/s)": round(rate_of["plain"]),
                    "ours / before": round(rate_of["ours"] / rate_of["before"], 2),
                    "ours / plain": round(rate_of["ours"] / rate_of["plain"], 2),
                    "FLOP bound (windows/s)": round(bound),
                    "ours / bound": round(rate_of["ours"] / bound, 2),
                    "before / bound": round(rate_of["before"] / bound, 2),
                    "GEMM GFLOP/s": round(rate / 1e9, 1),
                }
            )
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False)
    write_versions(args.out)
    print(table.to_markdown(index=False))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
