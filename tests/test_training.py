import json

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from safetensors.torch import save_file

from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.models.checkpoint import load_checkpoint, save_checkpoint
from hpo_nowcast.models.train_run import nrmse_table
from hpo_nowcast.models.training import predict, train
from hpo_nowcast.models.training_state import load_training_state, save_training_state


@pytest.mark.parametrize("cell", ["rnn", "gru", "lstm"])
def test_short_training_lowers_the_loss(runs, tiny_config, cell):
    config = tiny_config.replace("model", cell=cell).replace("training", max_epochs=8)
    data = prepare_data(config.data, runs)
    from hpo_nowcast.models.model import Seq2Seq

    torch.manual_seed(config.training.seed)
    untrained = Seq2Seq(3, 3, 8, 5, config.model).eval()
    x, y = data.validation.tensors()
    before = torch.nn.functional.mse_loss(untrained(x), y).item()
    result = train(config, data, progress=False)
    after = torch.nn.functional.mse_loss(result.model(x), y).item()
    assert after < 0.7 * before
    assert result.best_val_loss == pytest.approx(after, rel=1e-4)  # best weights restored
    assert result.epochs == 8 and len(result.epoch_seconds) == 8


def test_table_has_model_and_both_baselines(runs, tiny_config):
    data = prepare_data(tiny_config.data, runs)
    result = train(tiny_config, data, progress=False)
    table = nrmse_table(result.model, data)
    assert list(table.columns) == [
        (p, m) for p in ("validation", "test") for m in ("GRU", "persistence", "linear")
    ]
    assert list(table.index) == ["a", "b", "c", "mean"]
    assert np.isfinite(table.to_numpy()).all()


def test_checkpoint_round_trip(runs, tiny_config, tmp_path):
    data = prepare_data(tiny_config.data, runs)
    result = train(tiny_config, data, progress=False)
    path = save_checkpoint(
        tmp_path / "m.safetensors",
        result.model,
        tiny_config,
        data.describe(),
        {"epochs": result.epochs},
    )
    loaded = load_checkpoint(path)
    assert loaded.config == tiny_config
    assert loaded.data["targets"] == ["a", "b", "c"] and loaded.data["rate_hz"] == 10.0
    assert loaded.extra == {"epochs": result.epochs}
    np.testing.assert_allclose(predict(loaded.model, data.test), predict(result.model, data.test))
    np.testing.assert_allclose(loaded.scaler.maximum, data.scaler.maximum)


def test_foreign_and_tampered_checkpoints(runs, tiny_config, tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")
    pickled = tmp_path / "model.ckpt"
    torch.save({"state_dict": {}}, pickled)
    with pytest.raises(CheckpointError, match="not an hpo-nowcast checkpoint"):
        load_checkpoint(pickled)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="no hpo_nowcast metadata"):
        load_checkpoint(foreign)

    data = prepare_data(tiny_config.data, runs)
    model = train(tiny_config, data, progress=False).model
    path = save_checkpoint(tmp_path / "m.safetensors", model, tiny_config, data.describe())
    raw = bytearray(path.read_bytes())
    raw[-3] ^= 0xFF  # flip bits in the last weight
    tampered = tmp_path / "tampered.safetensors"
    tampered.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="do not match their recorded digest"):
        load_checkpoint(tampered)
    with path.open("rb") as handle:
        size = int.from_bytes(handle.read(8), "little")
        header = json.loads(handle.read(size))
    meta = json.loads(header["__metadata__"]["hpo_nowcast"])
    meta["version"] = 99
    state = {k: v for k, v in model.state_dict().items()}
    newer = tmp_path / "newer.safetensors"
    save_file(state, str(newer), metadata={"hpo_nowcast": json.dumps(meta)})
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(newer)


def test_every_command_that_trains_or_samples_takes_an_accelerator(tiny_config):
    from hpo_nowcast.arguments import build_parser as _parser
    from hpo_nowcast.errors import ConfigError
    from hpo_nowcast.models.training import device_of

    parser = _parser()
    for command in ("train", "study", "compare", "evaluate", "refit"):
        args = parser.parse_args([command, "--accelerator", "auto", *_required(command)])
        assert args.accelerator == "auto"
    assert tiny_config.training.accelerator == "cpu"  # the default: the 2-CPU budgets
    assert device_of("cpu").type == "cpu"
    if not torch.cuda.is_available():
        assert device_of("auto").type == "cpu"
        with pytest.raises(ConfigError, match="no CUDA device"):
            device_of("gpu")


def _required(command: str) -> list[str]:
    return ["--study", "s"] if command in ("evaluate", "refit") else []


def test_training_on_auto_runs_here_and_returns_a_cpu_model(runs, tiny_config):
    config = tiny_config.replace("training", accelerator="auto", max_epochs=1)
    result = train(config, prepare_data(config.data, runs), progress=False)
    assert next(result.model.parameters()).device.type == "cpu"


class ValidationCurve(Callback):
    """The validation loss of every epoch, in order."""

    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_validation_end(self, trainer, module) -> None:
        self.losses.append(float(trainer.callback_metrics["val_loss"]))


@pytest.mark.parametrize("pause", [2, 5, 6])
def test_a_paused_training_continues_as_the_one_run(runs, tiny_config, tmp_path, pause):
    """E epochs, a saved and loaded state, then the rest: the very run of one call (weights,
    Adam, early stopping, dropout and shuffle streams), here one that stops early at 6."""
    config = tiny_config.replace("training", max_epochs=12, patience=1, learning_rate=0.05)
    data = prepare_data(config.data, runs)
    whole = ValidationCurve()
    one_run = train(config, data, progress=False, callbacks=[whole])
    assert one_run.stopped_early and one_run.epochs == 6  # the case that tests the counter
    first, second = ValidationCurve(), ValidationCurve()
    paused = train(
        config.replace("training", max_epochs=pause), data, progress=False, callbacks=[first]
    )
    path = save_training_state(tmp_path / "state.safetensors", paused.state)
    resumed = train(
        config, data, progress=False, callbacks=[second], paused=load_training_state(path)
    )
    assert first.losses + second.losses == whole.losses
    assert paused.state.stopped == (pause == 6)  # stopped at its last epoch: nothing left
    assert len(second.losses) == 6 - pause
    assert (resumed.epochs, resumed.best_epoch, resumed.best_val_loss, resumed.stopped_early) == (
        one_run.epochs,
        one_run.best_epoch,
        one_run.best_val_loss,
        True,
    )
    for name, tensor in one_run.model.state_dict().items():
        assert torch.equal(tensor, resumed.model.state_dict()[name]), name  # the best weights


def test_a_training_cut_off_continues_from_its_last_saved_progress(runs, tiny_config, tmp_path):
    """Progress saved every 2 epochs of a training cut off after 5: continuing from the save
    at epoch 4 gives the very run of one call (as a finalist stopped and run again does)."""
    config = tiny_config.replace("training", max_epochs=12, patience=1, learning_rate=0.05)
    data = prepare_data(config.data, runs)
    whole, first, second = ValidationCurve(), ValidationCurve(), ValidationCurve()
    one_run = train(config, data, progress=False, callbacks=[whole])
    path = tmp_path / "progress.safetensors"
    train(
        config.replace("training", max_epochs=5),
        data,
        progress=False,
        callbacks=[first],
        save_progress=(path, 2),
    )
    saved = load_training_state(path)
    assert saved.epochs == 4 and not saved.stopped
    resumed = train(config, data, progress=False, callbacks=[second], paused=saved)
    assert first.losses[:4] + second.losses == whole.losses
    assert (resumed.epochs, resumed.best_epoch, resumed.stopped_early) == (
        6,
        one_run.best_epoch,
        True,
    )
    for name, tensor in one_run.model.state_dict().items():
        assert torch.equal(tensor, resumed.model.state_dict()[name]), name


def test_a_training_state_refuses_a_foreign_file(tmp_path):
    with pytest.raises(CheckpointError, match="no such training state"):
        load_training_state(tmp_path / "absent.safetensors")
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="not an hpo-nowcast training state"):
        load_training_state(foreign)


def test_a_bounded_target_is_held_at_its_bound_and_so_are_its_baselines(
    runs, tiny_config, tmp_path
):
    """data.lower_bounds on the wet/dry channel: the trained model's forecasts never go
    below it, the checkpoint keeps the bound, and the tables hold the baselines to it too; a
    bound on no target is refused, and an unbounded config reads as before."""
    from hpo_nowcast.config import RunConfig, config_from_dict
    from hpo_nowcast.errors import ConfigError

    config = tiny_config.replace("data", lower_bounds={"c": 0.05})
    assert "lower_bounds" not in RunConfig().to_dict()["data"]  # fingerprints unchanged
    assert config_from_dict(config.to_dict()) == config
    data = prepare_data(config.data, runs)
    floor = data.lower_bound()
    assert np.isneginf(floor[:2]).all() and np.isfinite(floor[2])
    result = train(config, data, progress=False)
    guess = predict(result.model, data.test)
    assert guess[..., 2].min() >= floor[2] - 1e-6
    path = save_checkpoint(tmp_path / "m.safetensors", result.model, config, data=data.describe())
    loaded = load_checkpoint(path)
    np.testing.assert_allclose(predict(loaded.model, data.test), guess, atol=1e-6)
    assert loaded.data["lower_bounds"] == {"c": 0.05}
    table = nrmse_table(result.model, data, parts=("test",))
    free = nrmse_table(result.model, prepare_data(tiny_config.data, runs), parts=("test",))
    assert table.loc["c", ("test", "linear")] != free.loc["c", ("test", "linear")]
    with pytest.raises(ConfigError, match="lower_bounds.z: not a target"):
        prepare_data(tiny_config.replace("data", lower_bounds={"z": 0.0}).data, runs).lower_bound()


def test_the_censored_loss_charges_a_forecast_below_the_bound_as_one_at_it(runs, tiny_config):
    """training.censored_loss: the training loss is the MSE of the output held at the bounds
    (the plain MSE charges the unclipped output); off, the config reads as before."""
    from hpo_nowcast.config import RunConfig, config_from_dict
    from hpo_nowcast.models.training import NowcastModule, build_model

    assert "censored_loss" not in RunConfig().to_dict()["training"]  # fingerprints unchanged
    config = tiny_config.replace("data", lower_bounds={"c": 0.05})
    censored = config.replace("training", censored_loss=True)
    assert config_from_dict(censored.to_dict()) == censored
    data = prepare_data(config.data, runs)
    model = build_model(config.model, data)  # bounded, as train builds it
    assert np.isfinite(model.lower_bound[2])
    model.set_lower_bound([-np.inf, -np.inf, 0.1])  # scaled: above some untrained outputs
    module = NowcastModule(model, 1e-3)
    module.log = lambda *args, **kwargs: None
    x, y = data.train.tensors()
    model.train()
    torch.manual_seed(0)
    plain = module.training_step((x, y), 0)
    module.censored = True
    torch.manual_seed(0)
    held = module.training_step((x, y), 0)
    torch.manual_seed(0)
    out = model(x)
    assert (out[..., 2] < model.lower_bound[2]).any()  # the case this is about
    expected = torch.nn.functional.mse_loss(torch.maximum(out, model.lower_bound), y)
    assert plain.item() == pytest.approx(torch.nn.functional.mse_loss(out, y).item(), rel=1e-6)
    assert held.item() == pytest.approx(expected.item(), rel=1e-6)
    assert held.item() != pytest.approx(plain.item(), rel=1e-6)
    result = train(censored.replace("training", max_epochs=2), data, progress=False)
    assert np.isfinite(result.best_val_loss)
