"""The hybrid (linear-skip) seq2seq: a linear map of the window plus the recurrent output."""

import numpy as np
import pytest
import torch

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.models.baselines import linear_baseline
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
from hpo_nowcast.models.training import build_model, fit_linear_map, predict, train


@pytest.fixture
def hybrid_config(tiny_config):
    return tiny_config.replace("model", skip="linear")  # skip_ridge: auto


@pytest.mark.slow
def test_untrained_hybrid_is_the_tuned_linear_map_on_the_embedded_data():
    """Its weights reach 1e4 at the tiny ridges chosen there: the skip runs in float64."""
    config = RunConfig().replace("model", skip="linear", hidden_units=8)
    data = prepare_data(config.data)
    model = build_model(config.model, data)
    fit_linear_map(model, data)
    tuned = linear_baseline(data)
    assert model.linear_ridges == tuned.ridges.tolist() and min(tuned.ridges) < 1e-8
    x, _ = data.test.tensors()
    np.testing.assert_allclose(predict(model, data.test), tuned.predict(x), rtol=0, atol=1e-5)


@pytest.mark.parametrize("cell", ["rnn", "gru", "lstm"])
def test_untrained_hybrid_is_exactly_the_ridge_map(runs, hybrid_config, cell):
    config = hybrid_config.replace("model", cell=cell)
    data = prepare_data(config.data, runs)
    model = build_model(config.model, data)
    ridge = fit_linear_map(model, data)
    x, _ = data.test.tensors()
    np.testing.assert_allclose(predict(model, data.test), ridge.predict(x), atol=1e-5)
    # MC dropout on: the recurrent part is still zero, so every realization is the ridge map.
    model.mc_dropout = True
    samples = model.sample(x, samples=4)
    torch.testing.assert_close(samples[0], samples[3])


@pytest.mark.parametrize("mode", ["frozen", "joint"])
def test_linear_part_is_frozen_or_trained(runs, hybrid_config, mode):
    config = hybrid_config.replace("model", skip_training=mode)
    data = prepare_data(config.data, runs)
    start = linear_baseline(data).weights
    model = train(config, data, progress=False).model
    weights = model.skip.weight.detach().numpy()
    changed = not np.allclose(weights, start[:-1].T, atol=1e-6)
    assert changed == (mode == "joint")
    assert model.head.weight.abs().sum() > 0  # the recurrent residual has learned something


def test_mc_band_comes_from_the_recurrent_residual(runs, hybrid_config):
    data = prepare_data(hybrid_config.data, runs)
    model = train(hybrid_config.replace("training", max_epochs=2), data, progress=False).model
    x, _ = data.test.tensors()
    model.mc_dropout = True
    samples = model.sample(x[:16], samples=50)  # (50, 16, T', K)
    band = samples.std(dim=0)
    assert torch.isfinite(band).all()
    # Every step and variable the guard keeps the network for (variable a of the tiny data
    # is exactly linear: the guard gives it to the map).
    kept = model.residual_gain > 1e-3
    assert kept.sum() >= 2 and (band[..., kept] > 0).all()
    linear = model.skip(x[:16].flatten(1).double()).float().view_as(samples[0])
    # The linear part is identical in every realization: it adds no variance.
    torch.testing.assert_close((samples - linear).std(dim=0), band)
    model.mc_dropout = False
    still = model.sample(x[:16], samples=5)
    assert torch.equal(still[0], still[4])


def test_hybrid_checkpoint_rebuilds_the_model(runs, hybrid_config, tmp_path):
    data = prepare_data(hybrid_config.data, runs)
    model = train(hybrid_config, data, progress=False).model
    path = save_checkpoint(tmp_path / "h.safetensors", model, hybrid_config, data.describe())
    loaded = load_checkpoint(path)
    assert loaded.config.model.skip == "linear"
    np.testing.assert_allclose(predict(loaded.model, data.test), predict(model, data.test))


def test_training_the_hybrid_trains_the_plain_model_next_to_it(tmp_path, monkeypatch):
    from helpers import write_records_config, write_runs

    from hpo_nowcast.config import load_config
    from hpo_nowcast.models.train_run import train_run

    monkeypatch.chdir(tmp_path)
    write_runs(tmp_path / "runs")
    config = load_config(write_records_config(tmp_path / "run.yaml"))
    config = config.replace("model", skip="linear")
    run = train_run(config, tmp_path / "out", progress=False, announce=lambda line: None)
    assert list(run.results) == ["GRU+linear", "GRU"]  # the hybrid, then the plain model
    assert [label for part, label in run.table.columns if part == "test"] == [
        "GRU+linear",
        "GRU",
        "persistence",
        "linear",
    ]
    assert load_checkpoint(run.checkpoint).config.model.skip == "linear"


@pytest.mark.parametrize(("skip", "noise"), [("none", False), ("linear", False), ("linear", True)])
def test_a_resumed_training_is_the_one_run_for_the_hybrid_too(
    runs, tiny_config, tmp_path, skip, noise
):
    """2 + 2 epochs, through a saved training state, give the weights of 4 in one call (noisy
    training inputs too: their draws resume); a resumed frozen hybrid keeps its linear part
    frozen (it once trained it)."""
    from hpo_nowcast.models.training_state import load_training_state, save_training_state

    config = tiny_config.replace("model", skip=skip).replace(
        "training", max_epochs=4, patience=10, learning_rate=0.02, input_noise=noise
    )
    data = prepare_data(config.data, runs)
    one_run = train(config, data, progress=False)
    first = train(config.replace("training", max_epochs=2), data, progress=False)
    state = load_training_state(save_training_state(tmp_path / "s.safetensors", first.state))
    resumed = train(config, data, progress=False, paused=state)
    if skip == "linear":
        assert not any(p.requires_grad for p in resumed.model.skip.parameters())
        start = linear_baseline(data).weights
        np.testing.assert_allclose(
            resumed.model.skip.weight.detach().numpy(), start[:-1].T, rtol=0, atol=1e-12
        )
    for name, tensor in one_run.model.state_dict().items():
        assert torch.equal(tensor, resumed.model.state_dict()[name]), name


def test_a_hybrid_built_to_be_loaded_has_its_frozen_part_frozen(runs, hybrid_config):
    data = prepare_data(hybrid_config.data, runs)
    assert not any(
        p.requires_grad for p in build_model(hybrid_config.model, data).skip.parameters()
    )
    joint = hybrid_config.replace("model", skip_training="joint")
    assert all(p.requires_grad for p in build_model(joint.model, data).skip.parameters())


def test_the_guard_is_the_best_gain_in_0_1_and_never_worse_than_the_map(runs, hybrid_config):
    from hpo_nowcast.metrics import nrmse
    from hpo_nowcast.models.training import GUARD_TOLERANCE, fit_residual_gain

    data = prepare_data(hybrid_config.data, runs)
    model = train(hybrid_config.replace("training", max_epochs=4), data, progress=False).model
    gain = model.residual_gain.clone()
    assert ((gain > 0) & (gain <= 1)).all()
    report = fit_residual_gain(model, data)
    assert torch.equal(model.residual_gain, gain)  # the same fit train() made
    windows = data.validation.with_stride(1)
    truth = data.to_physical(windows.tensors()[1].numpy())

    def validation_nrmse() -> np.ndarray:
        return nrmse(truth, data.to_physical(predict(model, windows)))

    guarded = validation_nrmse()
    for k, variable in enumerate(data.targets):
        row = report[variable]
        assert row["val_nrmse_guarded"] == pytest.approx(guarded[k], rel=1e-4, abs=1e-6)
        assert row["val_nrmse_guarded"] <= row["val_nrmse_linear"] * (1 + GUARD_TOLERANCE) + 1e-9
        if not row["held_out"]:
            continue  # the tolerance path: within the tolerance of the map (above)
        assert row["val_nrmse_guarded"] < row["val_nrmse_linear"]
        # a gain that held out: no other gain in [0, 1] does better on validation
        for other in np.linspace(0, 1, 11):
            model.residual_gain[k] = float(other)
            tried = validation_nrmse()[k]
            assert row["val_nrmse_guarded"] <= tried * (1 + GUARD_TOLERANCE) + 1e-6
        model.residual_gain.copy_(gain)


def _windows_nrmse(error: np.ndarray, residual: np.ndarray, gain: float) -> float:
    return float(np.sqrt(np.mean((error - gain * residual) ** 2, axis=1)).mean())


def test_a_residual_that_helps_on_both_halves_of_validation_keeps_its_best_gain():
    from hpo_nowcast.models.training import _guard_gain

    rng = np.random.default_rng(0)
    residual = rng.normal(size=(200, 30))
    error = 0.5 * residual + 0.1 * rng.normal(size=(200, 30))
    gain, held_out = _guard_gain(residual, error)
    assert held_out and gain == pytest.approx(0.5, abs=0.02)
    around = [_windows_nrmse(error, residual, g) for g in (gain - 0.01, gain + 0.01)]
    assert _windows_nrmse(error, residual, gain) <= min(around)


def test_a_residual_that_helps_on_one_half_only_gets_the_tolerance_gain_not_its_best():
    """On the first half the residual is half the error; on the second, noise: the gain fitted
    on all windows (about 0.4) would lower their NRMSE, but it does not hold out."""
    from hpo_nowcast.models.training import GUARD_TOLERANCE, _guard_gain

    rng = np.random.default_rng(1)
    residual = rng.normal(size=(200, 30))
    error = 0.1 * rng.normal(size=(200, 30))
    error[:100] += 0.5 * residual[:100]
    assert _windows_nrmse(error, residual, 0.4) < _windows_nrmse(error, residual, 0.0)
    gain, held_out = _guard_gain(residual, error)
    assert not held_out and 0 < gain < 0.05
    for rows in (slice(None), slice(100, None)):
        assert (
            _windows_nrmse(error[rows], residual[rows], gain)
            <= (1 + GUARD_TOLERANCE) * _windows_nrmse(error[rows], residual[rows], 0.0) + 1e-12
        )


def test_the_guard_is_fitted_without_the_test_windows(runs, hybrid_config):
    """Another test part (here: the validation windows in its place) changes nothing."""
    import dataclasses

    from hpo_nowcast.models.training import fit_residual_gain

    data = prepare_data(hybrid_config.data, runs)
    model = train(hybrid_config.replace("training", max_epochs=3), data, progress=False).model
    gain = model.residual_gain.clone()
    other = dataclasses.replace(data, test=data.validation)
    assert fit_residual_gain(model, other) == fit_residual_gain(model, data)
    assert torch.equal(model.residual_gain, gain)
    assert not torch.equal(gain, torch.ones_like(gain))  # a fitted guard, not the default


def test_a_guarded_hybrid_keeps_its_guard_in_its_checkpoint(runs, hybrid_config, tmp_path):
    data = prepare_data(hybrid_config.data, runs)
    model = train(hybrid_config.replace("training", max_epochs=3), data, progress=False).model
    path = save_checkpoint(tmp_path / "h.safetensors", model, hybrid_config, data.describe())
    loaded = load_checkpoint(path)
    assert torch.equal(loaded.model.residual_gain, model.residual_gain)
    assert loaded.extra["guard"] == model.guard
    # a hybrid saved before the guard existed loads with gain 1 (no guard)
    weights = {k: v for k, v in model.state_dict().items() if k != "residual_gain"}
    fresh = build_model(hybrid_config.model, data)
    fresh.load_state_dict(weights)
    assert torch.equal(fresh.residual_gain, torch.ones_like(fresh.residual_gain))


def test_noisy_training_inputs_change_the_network_not_its_targets(runs, hybrid_config):
    """training.input_noise trains on inputs with data.sensor_noise drawn afresh every batch
    (another network than clean inputs train); it is off by default and then left out of the
    config's dict, so every fingerprint from before it reads the same."""
    from hpo_nowcast.config import SensorNoiseConfig

    config = hybrid_config.replace("training", max_epochs=2)
    assert "input_noise" not in config.to_dict()["training"]
    noisy = config.replace("training", input_noise=True)
    assert noisy.to_dict()["training"]["input_noise"] is True
    data = prepare_data(config.data, runs)
    clean = train(config, data, progress=False).model.state_dict()
    trained = train(noisy, data, progress=False).model.state_dict()
    assert not all(torch.equal(clean[n], trained[n]) for n in clean)
    silent = noisy.replace("data", sensor_noise=SensorNoiseConfig(relative=0.0))
    quiet = prepare_data(silent.data, runs)
    same = train(silent.replace("training", input_noise=False), quiet, progress=False)
    off = train(silent, quiet, progress=False)
    for name, tensor in same.model.state_dict().items():  # no noise model: nothing added
        assert torch.equal(tensor, off.model.state_dict()[name]), name
