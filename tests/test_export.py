"""Export formats against the PyTorch model, the nowcaster's stream, and every bad input."""

import json
import logging
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig
from hpo_nowcast.data.records import CausalResampler, Record, resample
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import CheckpointError, NowcastError
from hpo_nowcast.models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.onboard.export import export_model
from hpo_nowcast.onboard.nowcaster import Nowcaster
from hpo_nowcast.onboard.runtime import load_model

logging.getLogger("torch.onnx").setLevel(logging.ERROR)


def tiny_checkpoint(cell: str, skip: str = "none", dropout: float = 0.3) -> Checkpoint:
    torch.manual_seed(0)
    config = RunConfig(
        data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
        model=ModelConfig(cell=cell, hidden_units=8, dropout=dropout, skip=skip),
    )
    model = Seq2Seq(3, 2, 8, 5, config.model).eval()
    torch.nn.init.normal_(model.head.weight)
    if skip == "linear":  # a guard that scales the residual, as a fitted one does
        torch.nn.init.normal_(model.skip.weight)
        model.residual_gain.copy_(torch.tensor([0.3, 0.8]))
    names = ["a", "b", "c"]
    data = {
        "variables": names,
        "inputs": names,
        "targets": ["a", "b"],
        "rate_hz": 10.0,
        "encoder_steps": 8,
        "decoder_steps": 5,
        "scaler": {"variables": names, "minimum": [-1.0, -2.0, 0.0], "maximum": [1.0, 2.0, 3.0]},
    }
    return Checkpoint(model, config, data, {})


CASES = [
    ("gru", "none", ".pt2"),
    ("gru", "linear", ".onnx"),
    ("gru", "linear", ".pt2"),
    ("lstm", "linear", ".safetensors"),
    ("lstm", "none", ".pt2"),
    ("lstm", "none", ".onnx"),
    ("rnn", "none", ".pt2"),
]


@pytest.mark.parametrize("cell, skip, suffix", CASES)
def test_exported_models_match_pytorch_off_and_mask_for_mask(tmp_path, cell, skip, suffix):
    checkpoint = tiny_checkpoint(cell, skip)
    model = checkpoint.model
    exported = load_model(export_model(checkpoint, tmp_path / f"model{suffix}"))
    x = torch.randn(1, 8, 3)
    ones = {name: np.ones((4, size), np.float32) for name, size in exported.mask_sizes.items()}
    with torch.no_grad():
        deterministic = model(x)[0].numpy()  # dropout off (eval, MC switch off)
    off = exported.run(x.numpy(), ones)
    np.testing.assert_allclose(off, np.broadcast_to(deterministic, off.shape), atol=1e-5)
    masks = model.draw_masks(64, torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = model.sample(x, 64, masks=masks)[:, 0].numpy()
    got = exported.run(x.numpy(), {k: v.numpy() for k, v in masks.items()})
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert exported.metadata["data"]["targets"] == ["a", "b"]
    if skip == "linear":  # the guard's gains went with the model
        model.residual_gain.fill_(1.0)
        with torch.no_grad():
            unguarded = model.sample(x, 64, masks=masks)[:, 0].numpy()
        assert np.abs(got - unguarded).max() > 1e-3


@pytest.mark.slow
def test_every_format_carries_the_metadata_and_loads_alone(tmp_path):
    checkpoint = tiny_checkpoint("gru")
    checkpoint.extra["calibration"] = {
        "variance_scale": [[2.0, 3.0]] * 5,
        "target": 0.95,
        "fitted_on": "validation",
    }
    for suffix in (".safetensors", ".pt2", ".onnx"):
        path = export_model(checkpoint, tmp_path / f"m{suffix}", {"study": "s", "trial": 4})
        meta = load_model(path).metadata
        assert meta["provenance"] == {"study": "s", "trial": 4}
        assert meta["calibration"]["variance_scale"][0] == [2.0, 3.0]
        assert meta["mc_dropout"]["dropout"] == 0.3 and meta["data"]["rate_hz"] == 10.0


def test_foreign_and_tampered_model_files_are_refused(tmp_path):
    (tmp_path / "noise.pt2").write_bytes(b"not a zip")
    (tmp_path / "noise.onnx").write_bytes(b"\x00" * 64)
    (tmp_path / "noise.safetensors").write_bytes(b"\x00" * 64)
    for name in ("noise.pt2", "noise.onnx", "noise.safetensors"):
        with pytest.raises(CheckpointError):
            load_model(tmp_path / name)
    with pytest.raises(CheckpointError, match="unknown model format"):
        load_model(tmp_path / "model.pkl")
    # A torch.export archive that asks for pickled weights could run code: refused.
    path = export_model(tiny_checkpoint("gru"), tmp_path / "m.pt2")
    tampered = tmp_path / "tampered.pt2"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(tampered, "w") as target:
        for item in source.infolist():
            payload = source.read(item)
            if item.filename.endswith("model_weights_config.json"):
                config = json.loads(payload)
                first = next(iter(config["config"].values()))
                first["use_pickle"] = True
                payload = json.dumps(config).encode()
            target.writestr(item, payload)
    with pytest.raises(CheckpointError, match="pickled tensors"):
        load_model(tampered)
    # An ONNX model of someone else (no hpo-nowcast metadata).
    import onnx

    proto = onnx.load(str(export_model(tiny_checkpoint("gru"), tmp_path / "m.onnx")))
    del proto.metadata_props[:]
    onnx.save(proto, str(tmp_path / "foreign.onnx"))
    with pytest.raises(CheckpointError, match="not an hpo-nowcast model"):
        load_model(tmp_path / "foreign.onnx")


@pytest.mark.slow
def test_round_trip_export_load_nowcast_on_the_embedded_data(tmp_path):
    from hpo_nowcast.data import seakeeping

    config = RunConfig().replace("model", hidden_units=12, dropout=0.0)
    data = prepare_data(config.data)
    torch.manual_seed(0)
    model = Seq2Seq(len(data.inputs), len(data.targets), 25, 30, config.model).eval()
    torch.nn.init.normal_(model.head.weight, std=0.3)
    checkpoint_path = save_checkpoint(tmp_path / "m.safetensors", model, config, data.describe())
    exported = export_model(load_checkpoint(checkpoint_path), tmp_path / "m.pt2")
    # The first 20 s of embedded run 1, streamed at the generator's 129.2 Hz in blocks.
    run = seakeeping.generate(seakeeping.SurrogateConfig())[0][: int(20 * 129.2)]
    nowcaster = Nowcaster.load(exported, rate_hz=seakeeping.GENERATOR_RATE_HZ, samples=4)
    forecasts = []
    for start in range(0, len(run), 97):
        forecasts += nowcaster.push(run[start : start + 97])
    # Offline: the same causal resampling of the whole record, the same windows.
    offline = resample(Record("run1", 129.2, seakeeping.VARIABLES, run), data.config.rate_hz)
    scaled = data.scaler.transform(offline.values)
    assert len(forecasts) == len(offline.values) - 25 + 1
    for j in (0, len(forecasts) // 2, len(forecasts) - 1):
        x = torch.tensor(scaled[j : j + 25][None], dtype=torch.float32)
        with torch.no_grad():
            expected = data.to_physical(model(x)[0].numpy())
        np.testing.assert_allclose(forecasts[j].mean, expected, rtol=1e-4, atol=1e-4)
        assert np.abs(forecasts[j].std).max() < 1e-6  # no dropout, no band
        # The 25th model-rate sample is input sample 15 (j + 24), delayed by the filter.
        issued = (j + 24) * 15 / 129.2
        assert forecasts[j].issued_s == pytest.approx(issued, abs=1e-9)
        delay = CausalResampler(129.2, data.config.rate_hz, 1).delay_s
        assert 0.1 < delay < 0.13
        assert forecasts[j].time_s == pytest.approx(issued - delay, abs=1e-9)
        assert forecasts[j].times_s[0] == pytest.approx(issued - delay + 15 / 129.2)
        assert forecasts[j].horizon_s == pytest.approx(30 * 15 / 129.2 - delay)


def test_a_gap_or_nan_in_a_stream_is_reported_not_forecast_through(tmp_path, caplog):
    path = export_model(tiny_checkpoint("gru"), tmp_path / "m.safetensors")
    nowcaster = Nowcaster.load(path, samples=8)
    stream = np.random.default_rng(0).standard_normal((30, 3))
    assert len(nowcaster.push(stream[:10])) == 3  # windows of 8: the 8th, 9th, 10th sample
    stream[12, 1] = np.nan
    with caplog.at_level(logging.WARNING):
        forecasts = nowcaster.push(stream[10:20])
    assert len(forecasts) == 2  # samples 10 and 11; then the window starts again
    assert nowcaster.gaps[-1].reason == "no finite value of b"
    assert "stream gap" in caplog.text
    assert not nowcaster.ready  # 7 new samples after the gap: not yet a window
    assert len(nowcaster.push(stream[20:21])) == 1  # the 8th new sample
    jump = nowcaster.push(stream[21:23], times_s=np.array([5.0, 5.1]))
    assert jump == [] and "time steps" in nowcaster.gaps[-1].reason
    with pytest.raises(NowcastError, match="expected samples of 3 inputs"):
        nowcaster.push(np.zeros((2, 4)))


def test_a_stream_at_another_rate_or_with_bad_stamps_is_flagged(tmp_path):
    path = export_model(tiny_checkpoint("gru"), tmp_path / "m.safetensors")  # a 10 Hz model
    fast = np.random.default_rng(0).standard_normal((100, 3))
    # 25 Hz stamps pushed as if at the model's rate: an error naming the measured rate
    with pytest.raises(NowcastError, match=r"0\.04 s \(25 Hz\).*declared at 10 Hz"):
        Nowcaster.load(path, samples=4).push(fast, np.arange(100) / 25.0)
    nowcaster = Nowcaster.load(path, samples=4)
    times = np.arange(30) / 10.0
    times[12] = np.nan  # a missing stamp: the sample is dropped, the window starts again
    times[20] = times[19] + 0.04  # one step shorter than 1 / 1.5 sample periods
    nowcaster.push(fast[:30], times)
    reasons = [gap.reason for gap in nowcaster.gaps]
    assert reasons[0] == "time stamp nan" and "time steps +0.040 s" in reasons[1]
    assert len(reasons) == 3  # and the long step (0.16 s) back to the regular clock


STUDY = "gru-grid-quick-tiny-run"  # run_tiny_grid_study's
ON_BOARD = """
import sys
import numpy as np
from hpo_nowcast import Nowcaster
nowcaster = Nowcaster.load(sys.argv[1], samples=20, threads=1)
assert nowcaster.push(np.zeros((8, 3)))  # the first forecast
heavy = ("torch", "lightning", "optuna", "pandas")
print(",".join(name for name in heavy if name in sys.modules) or "none")
"""


@pytest.mark.slow
def test_an_onnx_nowcaster_loads_no_training_stack(tmp_path):
    """A ship's computer runs the nowcaster with numpy, scipy and ONNX Runtime alone."""
    import subprocess
    import sys

    pytest.importorskip("onnxruntime")
    path = export_model(tiny_checkpoint("gru", "linear"), tmp_path / "m.onnx")
    done = subprocess.run(
        [sys.executable, "-c", ON_BOARD, str(path)], capture_output=True, text=True, check=True
    )
    assert done.stdout.strip() == "none", done.stdout + done.stderr


def write_csv(path: Path, columns: np.ndarray, header: str) -> None:
    np.savetxt(path, columns, delimiter=",", header=header, comments="")


def test_nowcast_command_and_its_bad_inputs(tmp_path, capsys):
    from hpo_nowcast.cli import main

    model = export_model(tiny_checkpoint("gru"), tmp_path / "m.safetensors")
    t = np.arange(200) / 20.0  # 20 Hz, down-sampled to the model's 10 Hz
    values = np.column_stack([np.sin(t), np.cos(t), np.abs(np.sin(2 * t))])
    header = "time,a,b,c"
    write_csv(tmp_path / "run.csv", np.column_stack([t, values]), header)
    args = [
        "nowcast",
        "--model",
        str(model),
        "--input",
        str(tmp_path / "run.csv"),
        "--out",
        str(tmp_path / "out.csv"),
        "--samples",
        "8",
        "--no-progress",
        "--plot",
        str(tmp_path / "plot.png"),
    ]
    assert main(args) == 0
    import pandas as pd

    printed = capsys.readouterr().out
    assert "20 Hz" in printed  # the printed form: the stream's rate, from the record's stamps
    delay = CausalResampler(20.0, 10.0, 1).delay_s
    from hpo_nowcast.onboard.replay import ReplayOptions, replay_record

    replay = replay_record(model, tmp_path / "run.csv", ReplayOptions(samples=8))
    assert replay.record.rate_hz == pytest.approx(20.0)
    assert replay.horizon_s == pytest.approx(0.5 - delay, abs=1e-6)  # 5 steps of 0.1 s, delayed
    assert len(replay.forecasts) == 100 - 8 + 1
    frame = pd.read_csv(tmp_path / "out.csv")
    assert list(frame.columns[:4]) == ["issued_s", "origin_s", "time_s", "step"]
    np.testing.assert_allclose(frame["origin_s"], frame["issued_s"] - delay, atol=1e-5)
    assert {"a_mean", "a_lower", "a_upper", "b_upper"} <= set(frame.columns)
    assert len(frame) == (100 - 8 + 1) * 5
    assert (tmp_path / "plot.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    assert main(args) == 2  # the forecasts of the first run are not overwritten
    assert "out.csv: exists" in capsys.readouterr().err
    args.append("--overwrite")
    write_csv(tmp_path / "cols.csv", np.column_stack([t, values[:, :2]]), "time,a,b")
    assert main([*args[:4], str(tmp_path / "cols.csv"), *args[5:]]) == 2
    assert "missing column(s) c" in capsys.readouterr().err
    values[50, 2] = np.nan
    write_csv(tmp_path / "nan.csv", np.column_stack([t, values]), header)
    assert main([*args[:4], str(tmp_path / "nan.csv"), *args[5:]]) == 2
    assert "row" in capsys.readouterr().err
    slow = np.column_stack([t[::4] * 4, values[::4]])  # 5 Hz, slower than the model's 10 Hz
    write_csv(tmp_path / "slow.csv", slow, header)
    assert main([*args[:4], str(tmp_path / "slow.csv"), *args[5:]]) == 2
    assert "up-sample" in capsys.readouterr().err
    (tmp_path / "foreign.safetensors").write_bytes(b"\x00" * 32)
    assert main([args[0], "--model", str(tmp_path / "foreign.safetensors"), *args[3:]]) == 2
    assert "not an hpo-nowcast checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_export_of_a_study_trial(tmp_path, monkeypatch, capsys):
    from helpers import run_tiny_grid_study

    from hpo_nowcast.cli import main

    run_tiny_grid_study(tmp_path, monkeypatch, hidden=(4,))
    assert main(["evaluate", "--study", STUDY, "--samples", "10", "--no-progress"]) == 0
    capsys.readouterr()
    assert (
        main(
            ["export", "--study", "gru-grid-quick-tiny-run", "--format", "export", "--out", "best"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "exported trial 0 of gru-grid-quick-tiny-run" in out and "band calibrated" in out
    meta = load_model(Path("best.pt2")).metadata
    assert (
        meta["provenance"]["study"] == "gru-grid-quick-tiny-run" and meta["calibration"] is not None
    )
    again = ["export", "--study", STUDY, "--format", "export", "--out", "best"]
    assert main(again) == 2 and "best.pt2: exists" in capsys.readouterr().err
    assert main([*again, "--overwrite"]) == 0
    assert (
        main(["export", "--study", "gru-grid-quick-tiny-run", "--trial", "7", "--out", "x.onnx"])
        == 2
    )
    assert "no complete trial 7" in capsys.readouterr().err


def test_the_nowcaster_band_adapts_as_the_evaluation_replays_it(tmp_path):
    """Its adaptive band equals :func:`adaptive_std` over the same forecasts and truths."""
    from hpo_nowcast.data import seakeeping
    from hpo_nowcast.evaluation.forecasts import Calibration, MonteCarloForecast, adaptive_std

    config = RunConfig().replace("model", hidden_units=12, dropout=0.3)
    data = prepare_data(config.data)
    torch.manual_seed(0)
    model = Seq2Seq(len(data.inputs), len(data.targets), 25, 30, config.model).eval()
    too_narrow = Calibration(np.full((30, len(data.targets)), 0.01), adaptive_gain=0.05)
    extra = {"calibration": too_narrow.to_dict(), "mc_samples": 8}
    path = save_checkpoint(tmp_path / "m.safetensors", model, config, data.describe(), extra)
    run = seakeeping.generate(seakeeping.SurrogateConfig())[0][: int(20 * 129.2)]
    streams = {}
    for adapt in (False, True):
        nowcaster = Nowcaster.load(path, rate_hz=seakeeping.GENERATOR_RATE_HZ, adapt=adapt)
        forecasts = []
        for start in range(0, len(run), 97):
            forecasts += nowcaster.push(run[start : start + 97])
        streams[adapt] = nowcaster, forecasts
    static, adaptive = streams[False], streams[True]
    assert not static[0].adaptive and adaptive[0].adaptive
    np.testing.assert_array_equal(static[0].band_factor, 1.0)
    assert np.all(adaptive[0].band_factor > 1.5)  # the band was far too narrow: it widened
    assert np.all(adaptive[0].coverage > static[0].coverage)
    # Offline: the truths at the model's rate, the static forecasts (same masks, same seed).
    truth_series = resample(Record("run1", 129.2, seakeeping.VARIABLES, run), 8.613333333).values
    count = len(truth_series) - 55 + 1
    windows = np.arange(count)
    truth = np.stack([truth_series[j + 25 : j + 55] for j in windows])
    mean = np.stack([f.mean for f in static[1][:count]])
    std = np.stack([f.std for f in static[1][:count]])
    replay = MonteCarloForecast(truth, mean, np.zeros_like(std), windows, windows, 0 * windows)
    expected = adaptive_std(replay, std, gain=0.05)
    online = np.stack([f.std for f in adaptive[1][:count]])
    np.testing.assert_allclose(online, expected, rtol=1e-9)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt2", ".onnx"])
def test_a_lower_bound_holds_the_forecast_its_samples_and_its_band_in_every_format(
    tmp_path, suffix
):
    """data.lower_bounds (a probe's dry level): the deterministic output, every Monte Carlo
    realization and the nowcaster's band stay at or above it, through every export; the
    network trains unclipped (a clipped output would learn nothing there)."""
    from hpo_nowcast.data.scaling import MinMaxScaler
    from hpo_nowcast.data.windows import scaled_lower_bound

    checkpoint = tiny_checkpoint("gru", "linear")
    bounds = {"b": 0.5}  # in b's unit: scaled, (0.5 + 2) / 4 * 2 - 1 = 0.25
    scaler = MinMaxScaler.from_dict(checkpoint.data["scaler"])
    bound = scaled_lower_bound(bounds, ("a", "b"), scaler)
    np.testing.assert_allclose(bound, [-np.inf, 0.25])
    model = checkpoint.model
    x = torch.randn(1, 8, 3) * 3
    model.mc_dropout = True
    with torch.no_grad():
        free = model.sample(x, 64, generator=torch.Generator().manual_seed(1))
    model.set_lower_bound(bound)
    data = {**checkpoint.data, "lower_bounds": bounds}
    bounded = Checkpoint(model, checkpoint.config, data, {})
    with torch.no_grad():
        held = model.sample(x, 64, generator=torch.Generator().manual_seed(1))
        model.train()
        trained = model.sample(x, 64, generator=torch.Generator().manual_seed(1))
        model.eval()
    model.mc_dropout = False
    assert float(free[..., 1].min()) < 0.25 <= float(held[..., 1].min())  # it bites
    torch.testing.assert_close(held, torch.maximum(free, torch.tensor([-np.inf, 0.25])))
    assert float(trained[..., 1].min()) < 0.25  # training sees the unclipped output
    exported = load_model(export_model(bounded, tmp_path / f"model{suffix}"))
    masks = model.draw_masks(64, torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = model.sample(x, 64, masks=masks)[:, 0].numpy()
    got = exported.run(x.numpy(), {k: v.numpy() for k, v in masks.items()})
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert got[..., 1].min() >= 0.25 - 1e-6
    nowcaster = Nowcaster(exported, samples=50, checks=False)
    stream = np.random.default_rng(0).normal(size=(40, 3)) * [1.0, 3.0, 1.0]
    forecasts = nowcaster.push(stream, np.arange(40) / 10.0)
    assert forecasts and all(f.lower[:, 1].min() >= 0.5 - 1e-9 for f in forecasts)
    assert all(f.mean[:, 1].min() >= 0.5 - 1e-9 for f in forecasts)
