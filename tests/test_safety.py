"""The model's safety and the on-board checks: fitted without test windows, switching to the
robust map and to the fallbacks where the inputs leave what training showed, the same in every
export format."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from hpo_nowcast.config import SensorNoiseConfig, config_from_dict
from hpo_nowcast.data.windows import Segment, WindowSet, prepare_data
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hpo_nowcast.models.safety import REST_SHARE, STILL_SHARE, fit_safety
from hpo_nowcast.models.training import train
from hpo_nowcast.onboard.export import export_model
from hpo_nowcast.onboard.health import BLEND_STEPS, CONFIRM_S, HOLD_S, MODEL, Health
from hpo_nowcast.onboard.nowcaster import Nowcaster
from hpo_nowcast.onboard.runtime import load_model

logging.getLogger("torch.onnx").setLevel(logging.ERROR)


@pytest.fixture(scope="module")
def hybrid(tmp_path_factory):
    """A tiny trained hybrid with its safety, saved, and the data it was trained on."""
    from helpers import make_runs

    from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig

    torch.manual_seed(0)
    config = RunConfig(
        data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5),
        model=ModelConfig(cell="gru", hidden_units=8, dropout=0.1, skip="linear"),
        training=TrainingConfig(batch_size=64, max_epochs=3, patience=5, threads=1),
    )
    runs = make_runs(samples=600)
    data = prepare_data(config.data, runs)
    result = train(config, data, progress=False)
    path = tmp_path_factory.mktemp("hybrid") / "hybrid.safetensors"
    save_checkpoint(path, result.model, config, data.describe())
    return path, data, runs


def stream(runs, scale_from: int | None = None, back_at: int | None = None) -> np.ndarray:
    """Two runs end to end; from ``scale_from`` to ``back_at`` every value times 10: inputs
    far outside the training range."""
    values = np.concatenate([runs[0].values, runs[1].values])
    if scale_from is not None:
        values = values.copy()
        values[scale_from:back_at] *= 10
    return values


def test_the_safety_is_fitted_on_training_and_validation_windows_only(hybrid):
    path, data, _ = hybrid
    model = load_checkpoint(path).model
    spec = fit_safety(model, data)
    garbage = [
        Segment(s.run, s.start, s.values * 50 + 3) for s in data.test.segments
    ]  # test windows nothing like the others
    other = dataclasses.replace(
        data,
        test=WindowSet(garbage, data.scaler, data.inputs, data.targets, 8, 5),
    )
    again = fit_safety(model, other)
    assert again["novelty"] == spec["novelty"]
    assert again["robust_map"] == spec["robust_map"]
    assert again["validation_nrmse"] == spec["validation_nrmse"]
    # and the threshold is the validation windows' 99.9th percentile, times the margin
    assert spec["novelty"]["threshold"] == pytest.approx(2 * spec["novelty"]["validation_p999"])


def test_a_window_far_outside_training_is_served_by_the_robust_map(hybrid):
    path, data, _ = hybrid
    model = load_checkpoint(path).model
    x, _ = data.validation.tensors()
    with torch.no_grad():
        inside = model.safety.switch_weight(x)
        outside = model.safety.switch_weight(10 * x)
        served = model(10 * x)
        robust = (10 * x).flatten(1).double() @ model.safety.robust_weight
        robust = (robust + model.safety.robust_bias).view(served.shape)
    assert float((inside > 0).float().mean()) <= 0.002  # validation: the switch is off
    assert bool((outside == 1).all())
    handed = model.safety.handed
    np.testing.assert_allclose(served[..., ~handed], robust.float()[..., ~handed], atol=1e-5)


def test_the_fallback_serves_when_inputs_leave_the_training_range_and_then_hands_back(hybrid):
    path, _, runs = hybrid
    nowcaster = Nowcaster.load(path, samples=4, deterministic_mean=True)
    start, back = 400, 500
    forecasts = nowcaster.push(stream(runs, start, back))
    steps = nowcaster.encoder_steps
    # forecast i is made once sample i + steps - 1 has arrived
    before = forecasts[: start - steps]
    during = forecasts[start - steps + int(CONFIRM_S * 10) + 2 : back - steps]
    after = forecasts[-100:]  # the errors of the forecasts made before the jump have faded
    handed = [k for k, reason in enumerate(forecasts[0].reasons) if reason == "hand-off"]
    free = [k for k in range(len(nowcaster.targets)) if k not in handed]
    assert free
    assert all(f.served_by[k] == MODEL for f in before for k in free)
    assert all(f.novelty > 1 for f in during)
    assert all(
        f.served_by[k] != MODEL and f.reasons[k] == "novel window" for f in during for k in free
    )
    assert all(f.served_by[k] == MODEL for f in after for k in free)
    assert all(
        f.served_by[k] != MODEL
        for f in forecasts[back - steps : back + int(HOLD_S * 10) - 5]
        for k in free
    )
    assert nowcaster.health.alarms >= len(during)


def test_a_change_of_predictor_is_blended_not_jumped(hybrid):
    path, data, _ = hybrid
    exported = load_model(path)
    meta = exported.metadata
    health = Health(meta["safety"], data.inputs, data.targets, 8, 5, 10.0)
    familiar = data.validation.tensors()[0][0].numpy().astype(float)
    novel = 10 * familiar
    zeros, ones = np.zeros((5, 3)), np.ones((5, 3))
    mean, _, verdict = health.serve(familiar, zeros, ones)
    assert verdict.served_by[0] == MODEL and not verdict.reasons[0]
    for _ in range(int(CONFIRM_S * 10) - 1):  # novelty must last before it trips
        mean, _, verdict = health.serve(novel, zeros, ones)
        assert verdict.served_by[0] == MODEL and verdict.novelty > 1
    for step in range(1, BLEND_STEPS + 2):
        mean, std, verdict = health.serve(novel, zeros, ones)
        fallback = verdict.served_by[0]
        assert fallback != MODEL and verdict.reasons[0] == "novel window"
        own = health.candidates(novel, zeros)[fallback]
        weight = min(step / BLEND_STEPS, 1.0)
        np.testing.assert_allclose(mean[:, 0], weight * own[:, 0])


@pytest.mark.slow
def test_checks_and_fallbacks_are_the_same_through_every_export_format(hybrid, tmp_path):
    path, _, runs = hybrid
    checkpoint = load_checkpoint(path)
    spec = dict(checkpoint.model.safety.spec)
    spec["persistence"] = [[1, 1]]  # hand target b to persistence, whatever validation said
    checkpoint.model.set_safety(spec)
    checkpoint = Checkpoint(checkpoint.model, checkpoint.config, checkpoint.data, {})
    x = torch.tensor(stream(runs)[:8][None] * 10, dtype=torch.float32)  # a novel window
    masks = checkpoint.model.draw_masks(16, torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = checkpoint.model.sample(x, 16, masks=masks)[:, 0].numpy()
    np.testing.assert_allclose(expected[..., 1], np.broadcast_to(x[0, -1, 1], (16, 5)))
    values = stream(runs, 300, 420)
    served = {}
    for suffix in (".safetensors", ".pt2", ".onnx"):
        exported = export_model(checkpoint, tmp_path / f"m{suffix}")
        got = load_model(exported).run(x.numpy(), {k: v.numpy() for k, v in masks.items()})
        np.testing.assert_allclose(got, expected, atol=1e-5)
        nowcaster = Nowcaster.load(exported, samples=4, deterministic_mean=True)
        served[suffix] = nowcaster.push(values)
    reference = served[".safetensors"]
    for suffix in (".pt2", ".onnx"):
        assert [f.served_by for f in served[suffix]] == [f.served_by for f in reference]
        assert [f.reasons for f in served[suffix]] == [f.reasons for f in reference]
        means = np.stack([f.mean for f in served[suffix]])
        np.testing.assert_allclose(means, np.stack([f.mean for f in reference]), atol=1e-4)
    assert all(f.served_by[1] == "persistence" for f in reference)
    assert any(f.served_by[0] != MODEL for f in reference)


def test_the_sensor_noise_is_configuration(hybrid):
    path, data, _ = hybrid
    with pytest.raises(ConfigError, match="data.sensor_noise.relative: must be non-negative"):
        config_from_dict({"data": {"sensor_noise": {"relative": -1}}})
    with pytest.raises(ConfigError, match="unknown key 'data.sensor_noise.white'"):
        config_from_dict({"data": {"sensor_noise": {"white": 0.1}}})
    config = config_from_dict({"data": {"sensor_noise": {"channels": {"a": 0.5}}}})
    assert config.data.sensor_noise == SensorNoiseConfig(channels={"a": 0.5})
    assert "sensor_noise" not in config_from_dict({}).to_dict()["data"]  # the default: unchanged
    off = dataclasses.replace(
        data, config=dataclasses.replace(data.config, sensor_noise=SensorNoiseConfig(relative=0))
    )
    model = load_checkpoint(path).model
    spec = fit_safety(model, off)
    assert spec["robust_map"] is None and spec["validation_nrmse"]["robust_map"] is None


def test_a_target_is_still_only_when_still_for_longer_than_ever_in_training(hybrid):
    """A target that has not moved is served by persistence only once it has been still
    longer than its longest still stretch in training (the spec's still_s): a probe dry for a
    while, as in training, stays the model's."""
    from hpo_nowcast.models.safety import _longest_within

    assert _longest_within(np.array([0.0, 5, 5.01, 5.0, 4.99, 9, 9.0]), width=0.02) == 4
    path, data, _ = hybrid
    spec = dict(load_model(path).metadata["safety"])
    assert len(spec["still_s"]) == len(data.targets)
    spec["still_s"] = [2.0] * len(data.targets)  # 20 samples at 10 Hz
    health = Health(spec, data.inputs, data.targets, 8, 5, 10.0)
    window = data.validation.tensors()[0][0].numpy().astype(float)
    zeros, ones = np.zeros((5, len(data.targets))), np.ones((5, len(data.targets)))
    handed = {k for k, _ in spec["persistence"]}
    free = next(k for k in range(len(data.targets)) if k not in handed)
    reasons = []
    for _ in range(30):
        health.verify(np.full(len(data.targets), 0.3))
        reasons.append(health.serve(window, zeros, ones)[2].reasons[free])
    assert all(reason != "still" for reason in reasons[:19])
    assert all(reason == "still" for reason in reasons[20:])
    # a target of the model's still gate is the model's to hold: no fallback, no alarm
    gated = Health(
        dict(spec, still_persistence=[[free, free, 0.01]]), data.inputs, data.targets, 8, 5, 10.0
    )
    for _ in range(30):
        gated.verify(np.full(len(data.targets), 0.3))
        assert gated.serve(window, zeros, ones)[2].reasons[free] != "still"


def test_a_still_window_is_held_at_its_last_value_with_each_samples_spread_kept(hybrid, tmp_path):
    """The still gate: where the target kept still over the window (a dry probe), the output
    is its last value, Monte Carlo samples keep their spread about it, in every format, and
    the Nowcaster's deterministic mean is the held value; a window where it moves is the
    model's."""
    path, data, _ = hybrid
    checkpoint = load_checkpoint(path)
    spec = dict(checkpoint.model.safety.spec, persistence=[])
    x, _ = data.validation.tensors()
    ranges = (x[:, :, 2].amax(1) - x[:, :, 2].amin(1)).numpy()
    dry, wet = x[[int(np.flatnonzero(ranges == 0)[0])]], x[[int(np.flatnonzero(ranges > 0.1)[0])]]
    masks = checkpoint.model.draw_masks(16, torch.Generator().manual_seed(1))
    with torch.no_grad():
        checkpoint.model.set_safety(dict(spec, still_persistence=[]))
        free = [checkpoint.model.sample(w, 16, masks=masks)[:, 0].numpy() for w in (dry, wet)]
        checkpoint.model.set_safety(dict(spec, still_persistence=[[2, 2, 0.01]]))
        gated = [checkpoint.model.sample(w, 16, masks=masks)[:, 0].numpy() for w in (dry, wet)]
    np.testing.assert_allclose(gated[0][..., 2].mean(0), dry[0, -1, 2].item(), atol=1e-6)
    np.testing.assert_allclose(gated[0][..., 2].std(0), free[0][..., 2].std(0), atol=1e-6)
    assert np.all(free[0][..., 2].std(0) > 0)
    np.testing.assert_allclose(gated[0][..., :2], free[0][..., :2], atol=1e-6)  # the others
    np.testing.assert_allclose(gated[1], free[1], atol=1e-6)  # the wet window: the model's
    checkpoint = Checkpoint(checkpoint.model, checkpoint.config, checkpoint.data, {})
    numpy_masks = {k: v.numpy() for k, v in masks.items()}
    for suffix in (".safetensors", ".pt2", ".onnx"):
        path = export_model(checkpoint, tmp_path / f"gate{suffix}")
        exported = load_model(path)
        for window, expected in zip((dry, wet), gated, strict=True):
            np.testing.assert_allclose(
                exported.run(window.numpy(), numpy_masks), expected, atol=1e-5
            )
    nowcaster = Nowcaster.load(path, samples=8, deterministic_mean=True, checks=False)  # .onnx
    raw = data.scaler.subset(data.inputs).inverse(dry[0].numpy())
    forecast = nowcaster.push(raw)[-1]
    held = data.scaler.subset(data.targets).inverse(dry[0, -1].numpy()[None])[0, 2]
    np.testing.assert_allclose(forecast.mean[:, 2], held, atol=1e-5)
    assert np.all(forecast.upper[:, 2] > forecast.lower[:, 2])  # the model's band, not 0


def test_the_still_gate_holds_the_targets_at_rest_in_training(hybrid):
    """fit_safety gates the targets still over at least REST_SHARE of the training windows
    (the clipped channel c, dry most of the time; not the oscillations), whatever the gate
    does on validation, and the recorded validation NRMSE is the gated model's."""
    path, data, _ = hybrid
    model = load_checkpoint(path).model
    spec = fit_safety(model, data)
    handed = {k for k, _ in spec["persistence"]}
    scale = np.asarray(spec["target_scale"])
    x, _ = data.train.with_stride(1).tensors()
    at_rest = set()
    for k, target in enumerate(data.targets):
        window = x[:, :, data.inputs.index(target)].numpy()
        share = np.mean(window.max(axis=1) - window.min(axis=1) <= STILL_SHARE * scale[k])
        if share >= REST_SHARE and k not in handed:
            at_rest.add(k)
    assert {k for k, _, _ in spec["still_persistence"]} == at_rest
    assert data.targets.index("c") in at_rest | handed
    assert not ({data.targets.index("a"), data.targets.index("b")} & at_rest)
    xv, yv = data.validation.with_stride(1).tensors()
    model.set_safety(spec)
    model.eval()
    with torch.no_grad():
        out = model(xv).double().numpy()
    validation = np.mean(np.sqrt(np.mean(((yv.double().numpy() - out) / scale) ** 2, axis=1)), 0)
    np.testing.assert_allclose(validation, spec["validation_nrmse"]["model"], rtol=1e-6)
