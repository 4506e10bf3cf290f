"""What one on-board nowcast costs: its floating-point work, a per-machine cost model, and a
measurement with the runtime ``export`` would use.

A nowcast is one window through the exported Monte Carlo program with S realizations
(:class:`hpo_nowcast.onboard.export.MonteCarloProgram`), on one thread. Its work follows from the
architecture alone (:func:`nowcast_work`): so a study knows a trial's cost before it trains
it, and prunes a trial over the user's limit at once. The cost model turns that work into
milliseconds on this machine: ``ms = overhead + per_gflop * GFLOP + per_step * steps``,
fitted once per machine and runtime on a few reference networks
(:func:`fit_cost_model`) and kept in the runs root. ``steps`` counts the sequential
recurrent steps, the cost a small network pays per operator launch whatever its size.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hpo_nowcast.config import ModelConfig
from hpo_nowcast.errors import NowcastError
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.paths import write_atomically

_logger = logging.getLogger(__name__)

SAMPLES = 200  # realizations of one nowcast, as the paper's band
GATES = {"rnn": 1, "gru": 3, "lstm": 4}
#: The reference networks a cost model is fitted on: (layers, hidden units), GRU, dropout 0.2.
REFERENCES = ((1, 16), (1, 64), (1, 128), (1, 256), (2, 32), (2, 96), (2, 192), (3, 64))


@dataclass(frozen=True)
class Work:
    """The floating-point work and sequential recurrent steps of one nowcast."""

    flops: float
    steps: int

    @property
    def gflop(self) -> float:
        return self.flops / 1e9


def nowcast_work(model: Seq2Seq, samples: int = SAMPLES) -> Work:
    """The work of one window's ``samples``-realization forecast, as :meth:`Seq2Seq.sample`
    does it: the encoder once per window unless a mask acts on it (a second layer's input,
    observation dropout), then once per realization; the first decoder layer projects z_T
    once and runs only its recurrent product per step; deeper layers run both per step."""
    c = model.config
    hidden, gates = c.hidden_units, GATES[c.cell] * c.hidden_units
    encoder_runs = samples if (c.num_layers > 1 or c.observation_dropout) else 1
    encoder = 0.0
    for layer in range(c.num_layers):
        inputs = model.input_size if layer == 0 else hidden
        encoder += model.encoder_steps * 2 * (inputs + hidden) * gates
    steps = model.decoder_steps * samples
    first_inputs = hidden + (model.output_size if c.skip == "linear" else 0)
    decoder = samples * 2 * first_inputs * gates + steps * 2 * hidden * gates
    decoder += (c.num_layers - 1) * steps * 2 * (2 * hidden) * gates
    head = steps * 2 * hidden * model.output_size
    skip = 0.0
    if c.skip == "linear":
        skip = encoder_runs * 2 * model.encoder_steps * model.input_size * model.decoder_steps
        skip *= model.output_size
    flops = encoder_runs * encoder + decoder + head + skip
    sequential = (model.encoder_steps + model.decoder_steps) * c.num_layers
    return Work(flops=float(flops), steps=sequential)


def architecture(config: ModelConfig, shape: tuple[int, int, int, int]) -> Seq2Seq:
    """An untrained network of ``config``: ``shape`` is (inputs, outputs, T, T')."""
    inputs, outputs, encoder_steps, decoder_steps = shape
    return Seq2Seq(inputs, outputs, encoder_steps, decoder_steps, config)


@dataclass(frozen=True)
class Latency:
    """A measured nowcast latency on one thread."""

    median_ms: float
    p99_ms: float
    runtime: str  # onnxruntime, or eager (the onnx extra is not installed)
    repeats: int

    def to_attrs(self) -> dict:
        return {
            "latency_median_ms": round(self.median_ms, 4),
            "latency_p99_ms": round(self.p99_ms, 4),
            "latency_runtime": self.runtime,
            "latency_repeats": self.repeats,
        }


def runtime_name() -> str:
    """The runtime ``export`` would run a nowcaster with here."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return "eager"
    return "onnxruntime"


@contextlib.contextmanager
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def measure_latency(
    model: Seq2Seq, samples: int = SAMPLES, repeats: int = 40, runtime: str | None = None
) -> Latency:
    """Median and p99 of one ``samples``-realization nowcast of ``model`` on one thread,
    with ``runtime`` (default: :func:`runtime_name`), after a warm-up."""
    from hpo_nowcast.onboard.export import MonteCarloProgram, example_inputs

    runtime = runtime or runtime_name()
    model = model.eval()
    x, *masks = example_inputs(model, samples)
    with _one_thread(), tempfile.TemporaryDirectory() as folder:
        if runtime == "onnxruntime":
            run = _onnx_runner(model, Path(folder) / "model.onnx", (x, *masks))
        else:
            program = MonteCarloProgram(model)

            def run() -> None:
                with torch.inference_mode():
                    program(x, *masks)

        for _ in range(3):
            run()
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            run()
            times.append(1000 * (time.perf_counter() - started))
    return Latency(float(np.median(times)), float(np.percentile(times, 99)), runtime, repeats)


def _onnx_runner(model: Seq2Seq, path: Path, inputs: tuple[torch.Tensor, ...]):
    import onnxruntime

    from hpo_nowcast.config import RunConfig
    from hpo_nowcast.models.checkpoint import Checkpoint
    from hpo_nowcast.onboard.export import export_model

    checkpoint = Checkpoint(model=model, config=RunConfig(), data={}, extra={})
    with _quiet_export():
        export_model(checkpoint, path)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    feeds = {n: t.numpy() for n, t in zip(names, inputs, strict=True)}
    return lambda: session.run(None, feeds)


@contextlib.contextmanager
def _quiet_export():
    """torch.onnx.export logs its passes at INFO and warns about training mode."""
    import warnings

    names = ("torch.onnx", "onnxscript", "onnx_ir", "torch.export")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with (
            open(os.devnull, "w") as sink,
            warnings.catch_warnings(),
            contextlib.redirect_stdout(sink),
        ):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


@dataclass(frozen=True)
class CostModel:
    """``ms = overhead_ms + per_gflop_ms * GFLOP + per_step_ms * steps`` on one machine."""

    overhead_ms: float
    per_gflop_ms: float
    per_step_ms: float
    runtime: str
    machine: str
    samples: int = SAMPLES
    fitted_on: tuple = ()  # (layers, units, work GFLOP, steps, measured median ms) per reference

    def predict_ms(self, work: Work) -> float:
        return self.overhead_ms + self.per_gflop_ms * work.gflop + self.per_step_ms * work.steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict) -> CostModel:
        return cls(**{**raw, "fitted_on": tuple(tuple(r) for r in raw.get("fitted_on", ()))})


def machine_id() -> str:
    """What a cost model is valid for: the CPU model and the Python platform."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return f"{cpu} / {platform.system()}"


def fit_cost_model(
    shape: tuple[int, int, int, int],
    cell: str = "gru",
    runtime: str | None = None,
    repeats: int = 30,
    progress=None,
) -> CostModel:
    """Measure :data:`REFERENCES` of ``cell`` and fit the cost model by least squares."""
    runtime = runtime or runtime_name()
    rows = []
    for layers, units in REFERENCES:
        config = ModelConfig(cell=cell, num_layers=layers, hidden_units=units, dropout=0.2)
        model = architecture(config, shape)
        work = nowcast_work(model)
        measured = measure_latency(model, repeats=repeats, runtime=runtime)
        rows.append((layers, units, round(work.gflop, 6), work.steps, round(measured.median_ms, 4)))
        if progress is not None:
            progress(f"cost model: {layers} x {units}: {measured.median_ms:.2f} ms")
    return fitted(rows, runtime)


def fitted(rows: list[tuple], runtime: str) -> CostModel:
    """The cost model that fits ``rows`` (layers, units, GFLOP, steps, measured ms) with the
    least squared relative error: a 2 ms network matters as much as a 200 ms one."""
    features = np.array([[1.0, r[2], r[3]] for r in rows])
    measured_ms = np.array([r[4] for r in rows])
    weights = 1 / measured_ms
    coefficients, *_ = np.linalg.lstsq(
        features * weights[:, None], measured_ms * weights, rcond=None
    )
    overhead, per_gflop, per_step = (float(c) for c in coefficients)
    return CostModel(overhead, per_gflop, per_step, runtime, machine_id(), fitted_on=tuple(rows))


def cost_model(path: Path, shape: tuple[int, int, int, int], progress=None) -> CostModel:
    """This machine's cost model for the runtime ``export`` would use, fitted once and kept
    at ``path`` (refitted when the file is for another machine, runtime or window shape)."""
    runtime = runtime_name()
    if path.is_file():
        try:
            raw = json.loads(path.read_text())
        except ValueError:
            raise NowcastError(f"{path}: not a cost model (delete it to refit)") from None
        model = CostModel.from_dict(raw["model"])
        if (
            model.runtime == runtime
            and model.machine == machine_id()
            and raw["shape"] == list(shape)
        ):
            return model
    _logger.info("fitting this machine's latency cost model (%s), once", runtime)
    model = fit_cost_model(shape, runtime=runtime, progress=progress)
    write_atomically(path, json.dumps({"shape": list(shape), "model": model.to_dict()}, indent=1))
    return model
