"""Training: the thin LightningModule around :class:`Seq2Seq`, the trainer, and evaluation.

The loss is the paper's eq. (1): the mean squared error on targets scaled to [-1, 1],
unweighted over variables and steps. Adam, batch 512, early stopping on the validation loss,
at most 1000 epochs; the weights of the best validation epoch are restored at the end.
A training can continue a paused one (:mod:`hpo_nowcast.models.training_state`): the grid's ladder
trains each rung on from where the last one stopped.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping
from lightning.pytorch.callbacks.early_stopping import EarlyStoppingReason
from torch import nn

from hpo_nowcast.config import ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.data.windows import PreparedData, WindowSet
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import LinearBaseline, linear_baseline
from hpo_nowcast.models.model import Seq2Seq
from hpo_nowcast.models.safety import fit_safety, noise_std
from hpo_nowcast.models.training_state import (
    TrainingState,
    random_states,
    restore_random_states,
    save_training_state,
    training_identity,
)

_logger = logging.getLogger(__name__)


class NowcastModule(pl.LightningModule):
    """Trains a :class:`Seq2Seq` on scaled windows with MSE and Adam."""

    def __init__(
        self, model: Seq2Seq, learning_rate: float, optimizer_state: dict | None = None
    ) -> None:
        super().__init__()
        self.model = model
        self.learning_rate = learning_rate
        self.optimizer_state = optimizer_state  # a paused training's Adam, to continue it
        # (D,) the sensor-noise std put on the training inputs (scaled), or None
        self.input_noise: torch.Tensor | None = None
        self.censored = False  # training.censored_loss: the output held at its lower bounds
        self.loss = nn.MSELoss()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)

    def training_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_index: int):
        x, y = batch
        if self.input_noise is not None:  # drawn from torch's stream: resumable, seeded
            x = x + torch.randn_like(x) * self.input_noise.to(x)
        out = self.model(x)
        if self.censored and self.model.lower_bound is not None:
            out = torch.maximum(out, self.model.lower_bound)  # as validation scores it
        loss = self.loss(out, y)
        self.log("train_loss", loss, on_step=False, on_epoch=True, prog_bar=True, batch_size=len(x))
        return loss

    def validation_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_index: int):
        x, y = batch
        loss = self.loss(self.model(x), y)
        self.log("val_loss", loss, on_step=False, on_epoch=True, prog_bar=True, batch_size=len(x))
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        optimizer = torch.optim.Adam(self.model.parameters(), lr=self.learning_rate)
        if self.optimizer_state is not None:
            # Fresh moments would restart Adam's bias correction: a jolt the one run lacks.
            optimizer.load_state_dict(self.optimizer_state)
        return optimizer


class BestWeights(Callback):
    """Keeps the weights of the best validation epoch and restores them when fitting ends.

    Continuing a paused training, it starts from that training's best and counts its epochs.
    """

    def __init__(self, paused: TrainingState | None = None) -> None:
        self.best_loss = math.inf
        self.best_epoch = -1
        self.epochs_before = 0  # epochs of the paused training this fit continues
        self._state: dict | None = None
        if paused is not None:
            self.best_loss, self.best_epoch = paused.best_loss, paused.best_epoch
            self.epochs_before = paused.epochs
            if paused.best_weights:
                self._state = {f"model.{k}": v for k, v in paused.best_weights.items()}

    def on_validation_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        loss = trainer.callback_metrics.get("val_loss")
        if loss is not None and math.isfinite(float(loss)) and float(loss) < self.best_loss:
            self.best_loss = float(loss)
            self.best_epoch = self.epochs_before + trainer.current_epoch
            self._state = copy.deepcopy(module.state_dict())

    @property
    def best_model_weights(self) -> dict[str, torch.Tensor]:
        """The best epoch's weights, keyed as the :class:`Seq2Seq`'s own state_dict."""
        return {k.removeprefix("model."): v for k, v in (self._state or {}).items()}

    def on_fit_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        if self._state is not None:
            module.load_state_dict(self._state)


class Pause(Callback):
    """Takes, as training ends, what continuing it needs (before the best weights return)."""

    def __init__(self, shuffle: torch.Generator) -> None:
        self.shuffle = shuffle
        self.weights: dict[str, torch.Tensor] = {}
        self.optimizer: dict = {}
        self.random: dict[str, torch.Tensor] = {}

    def on_train_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        self.weights = copy.deepcopy(module.model.state_dict())
        self.optimizer = copy.deepcopy(trainer.optimizers[0].state_dict())
        self.random = random_states(self.shuffle)


class SaveProgress(Callback):
    """Writes, every ``every`` epochs, what continuing the training needs, so that a long
    training that is stopped continues from its last save instead of its first epoch.

    Placed after the early-stopping callback, it sees this epoch's count.
    The state at the end of an epoch is the one :class:`Pause` would take had the training
    ended there, so a continuation from it is the same run (tests/test_training.py).
    """

    def __init__(
        self,
        path: Path,
        every: int,
        shuffle: torch.Generator,
        best: BestWeights,
        stopper: EarlyStopping,
        clock: TrainingClock,
        identity: str | None = None,
    ) -> None:
        self.path, self.every, self.taken = Path(path), every, Pause(shuffle)
        self.best, self.stopper, self.clock, self.identity = best, stopper, clock, identity

    def on_train_epoch_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        # after the epoch's validation and its early-stopping check (Lightning's order)
        epochs = self.best.epochs_before + trainer.current_epoch + 1
        if epochs % self.every or trainer.should_stop:
            return
        self.taken.on_train_end(trainer, module)  # what Pause takes had training ended here
        state = _training_state(
            self.taken,
            self.best,
            self.stopper,
            epochs=epochs,
            stopped=False,
            model=module.model,
            seconds=self.clock.seconds(),
            cpu_seconds=self.clock.cpu_seconds(),
            identity=self.identity,
        )
        save_training_state(self.path, state)


def _training_state(
    pause: Pause,
    best: BestWeights,
    stopper: EarlyStopping,
    epochs: int,
    stopped: bool,
    model,
    seconds: float,
    cpu_seconds: float,
    identity: str | None = None,
) -> TrainingState:
    """What continuing a training needs, from the callbacks that followed it."""
    return TrainingState(
        weights=pause.weights,
        best_weights=best.best_model_weights,
        optimizer=pause.optimizer,
        epochs=epochs,
        best_loss=best.best_loss,
        best_epoch=best.best_epoch,
        wait_count=stopper.wait_count,
        stopped=stopped,
        random=pause.random,
        linear_ridges=getattr(model, "linear_ridges", None),
        seconds=seconds,
        cpu_seconds=cpu_seconds,
        identity=identity,
    )


@dataclass
class TrainingClock:
    """Wall-clock and CPU seconds of one training (CPU: all threads of this process),
    counted on from those of the calls before it."""

    before: float = 0.0
    cpu_before: float = 0.0
    started: float = field(default_factory=time.perf_counter)
    cpu_started: float = field(default_factory=time.process_time)

    def seconds(self) -> float:
        return self.before + self.this_call()

    def this_call(self) -> float:
        return time.perf_counter() - self.started

    def cpu_seconds(self) -> float:
        return self.cpu_before + self.cpu_this_call()

    def cpu_this_call(self) -> float:
        return time.process_time() - self.cpu_started


class EpochClock(Callback):
    """Wall-clock seconds of each training epoch (its validation included)."""

    def __init__(self) -> None:
        self.seconds: list[float] = []
        self._start = 0.0

    def on_train_epoch_start(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        self._start = time.perf_counter()

    def on_validation_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        if not trainer.sanity_checking and self._start:
            self.seconds.append(time.perf_counter() - self._start)


@dataclass
class TrainResult:
    """A trained model and how its training went."""

    model: Seq2Seq
    best_val_loss: float
    best_epoch: int
    epochs: int
    seconds: float
    epoch_seconds: list[float] = field(default_factory=list)
    stopped_early: bool = False
    state: TrainingState | None = None  # where it stopped, to continue it (training_state)

    @property
    def seconds_per_epoch(self) -> float:
        return float(np.mean(self.epoch_seconds)) if self.epoch_seconds else math.nan


def make_trainer(
    training: TrainingConfig, callbacks: list[Callback], progress: bool, **overrides
) -> pl.Trainer:
    """A trainer on ``training.accelerator`` with no logger and no Lightning checkpoints
    (we write our own)."""
    options = dict(
        accelerator=training.accelerator,
        devices=1,
        max_epochs=training.max_epochs,
        callbacks=callbacks,
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=progress,
        num_sanity_val_steps=0,
    )
    options.update(overrides)
    return pl.Trainer(**options)


def build_model(config: ModelConfig, data: PreparedData) -> Seq2Seq:
    """The (untrained) network for a model config and the shape of prepared data, held at
    the data's lower bounds."""
    model = Seq2Seq(
        len(data.inputs),
        len(data.targets),
        data.config.encoder_length,
        data.config.decoder_length,
        config,
    )
    model.set_lower_bound(data.lower_bound())
    return model


def fit_linear_map(model: Seq2Seq, data: PreparedData) -> LinearBaseline:
    """Start a hybrid's linear part from the tuned linear baseline (``model.skip_ridge``)."""
    baseline = linear_baseline(data, model.config.skip_ridge)
    weights = torch.tensor(baseline.weights)  # (T*D + 1, T'*K), float64
    model.set_linear_map(weights[:-1].T, weights[-1])
    model.linear_ridges = baseline.ridges.tolist()  # recorded in the checkpoint
    return baseline


#: How much worse than its linear part on validation (NRMSE, share of the map's) the guard
#: lets a channel get that the network cannot help: its gain stays above 0, so that the
#: channel's Monte Carlo spread (scaled by the gain) keeps a width for the band's calibration.
GUARD_TOLERANCE = 1e-4


@torch.no_grad()
def fit_residual_gain(model: Seq2Seq, data: PreparedData) -> dict[str, dict[str, float]]:
    """The hybrid's guard, fitted on every validation window (never the test part).

    Per target variable, the gain g in [0, 1] on the recurrent residual r that minimizes the
    validation NRMSE of ``linear + g r``, the paper's metric that every table ranks by (the
    mean over windows of the RMS over the horizon; convex in g, so its bounded minimum is
    exact). At g = 0 the channel is the linear map's, so the guarded hybrid is never worse than
    its own linear part on validation. The gain is kept only where the residual helps on
    held-out windows too (:func:`_guard_gain`: fitted on each contiguous half of the validation
    windows, it must lower the other half's NRMSE, both ways); elsewhere it is the largest
    within :data:`GUARD_TOLERANCE` of the map's NRMSE (the band needs a spread). Sets
    ``model.residual_gain`` and ``model.guard``; returns, per variable, the gain, whether it
    held out (``held_out``, 1 or 0) and the validation NRMSE of the linear part, the unguarded
    and the guarded hybrid.

    The gain is fitted on the NRMSE, not the MSE that training minimizes: the closed-form MSE
    gain kept residuals that lower a few large errors and add small ones to many windows,
    which the MSE rewards and the NRMSE does not. Judged again without test, on a fresh sea
    (``benchmarks/band_defaults.py``, ``band-defaults-guard.csv``): worst variable 1.000 times
    the map with the NRMSE gain, 1.008 with the MSE gain (on the final model).
    """
    if model.skip is None:
        raise ValueError("the guard is the hybrid's (model.skip: linear)")
    windows = data.validation.with_stride(1)
    model.safety = None  # fitted on the guarded model, after this
    model.residual_gain.fill_(1.0)
    x, y = windows.tensors()
    full = predict(model, windows).astype(np.float64)  # (N, T', K)
    linear = model._linear(x).double().numpy()
    residual, error = full - linear, y.double().numpy() - linear
    fits = [_guard_gain(residual[..., k], error[..., k]) for k in range(len(data.targets))]
    gains = np.array([gain for gain, _ in fits])
    model.residual_gain.copy_(torch.as_tensor(gains, dtype=model.residual_gain.dtype))
    truth = data.to_physical(y.numpy())

    def scores(gain: np.ndarray) -> np.ndarray:
        return nrmse(truth, data.to_physical(linear + gain * residual))

    table = {
        "val_nrmse_linear": scores(np.zeros_like(gains)),
        "val_nrmse_hybrid": scores(np.ones_like(gains)),
        "val_nrmse_guarded": scores(gains),
    }
    report = {
        variable: {
            "gain": float(gains[k]),
            "held_out": float(fits[k][1]),
            **{name: float(v[k]) for name, v in table.items()},
        }
        for k, variable in enumerate(data.targets)
    }
    model.guard = report  # recorded in the checkpoint
    return report


def _guard_gain(residual: np.ndarray, error: np.ndarray) -> tuple[float, bool]:
    """One variable's guard gain on its residual (N, T') against the map's error (N, T'), and
    whether the residual helped on held-out windows.

    The NRMSE-optimal gain over every window is kept only if the gain fitted on each
    contiguous half of the windows also lowers the other half's NRMSE below the map's: a gain
    that buys a fraction of a percent on overlapping windows of one sea is noise. Otherwise
    the tolerance path: the largest gain within :data:`GUARD_TOLERANCE` of the map's NRMSE on
    every window and on each half.
    """
    from scipy.optimize import minimize_scalar

    if not np.any(residual):
        return 1.0, False  # an untrained residual: nothing to guard
    everything, half = slice(None), len(residual) // 2
    first, second = slice(None, half), slice(half, None)

    def nrmse_at(g: float, rows: slice = everything) -> float:  # up to the 2-sigma scale
        return float(np.sqrt(np.mean((error[rows] - g * residual[rows]) ** 2, axis=1)).mean())

    def fitted(rows: slice) -> float:
        return minimize_scalar(nrmse_at, bounds=(0.0, 1.0), args=(rows,), method="bounded").x

    best = fitted(everything)
    held_out = half > 0 and all(
        nrmse_at(fitted(fit), check) < nrmse_at(0.0, check)
        for fit, check in ((first, second), (second, first))
    )
    if held_out and nrmse_at(best) < nrmse_at(0.0):
        return best, True

    parts = (everything, first, second) if half > 0 else (everything,)

    def tolerated(g: float) -> bool:  # on every window and on each half
        return all(
            nrmse_at(g, rows) <= (1 + GUARD_TOLERANCE) * nrmse_at(0.0, rows) for rows in parts
        )

    # Each NRMSE is convex in g and tolerated at 0: the largest tolerated g, by bisection.
    low, high = 0.0, 1.0
    if tolerated(high):
        return high, False
    for _ in range(50):
        middle = (low + high) / 2
        low, high = (middle, high) if tolerated(middle) else (low, middle)
    return low, False


def train(
    config: RunConfig,
    data: PreparedData,
    progress: bool = True,
    callbacks: list[Callback] | None = None,
    paused: TrainingState | None = None,
    save_progress: tuple[Path, int] | None = None,
) -> TrainResult:
    """Train one network on prepared windows; returns it with the best weights restored.

    ``paused``: continue that training (``result.state`` of an earlier call with the same
    config) up to ``config.training.max_epochs`` epochs in all, with its optimizer, early
    stopping and random streams: the same run as one call that trained all the epochs.
    ``save_progress``: (path, N): write the training state every N epochs, to continue from.
    """
    training = config.training
    if training.threads is not None:
        torch.set_num_threads(training.threads)
    pl.seed_everything(training.seed, verbose=False)
    # the hybrid's ridge fit counts in its training time
    clock = TrainingClock(*((0.0, 0.0) if paused is None else (paused.seconds, paused.cpu_seconds)))
    model = build_model(config.model, data)
    if paused is not None:
        model.load_state_dict(paused.weights)
        if paused.linear_ridges is not None:
            model.linear_ridges = paused.linear_ridges
    elif model.skip is not None:
        fit_linear_map(model, data)
    shuffle = torch.Generator().manual_seed(training.seed)
    epochs_before = 0 if paused is None else paused.epochs
    if paused is not None:
        if paused.stopped or epochs_before >= training.max_epochs:
            return _nothing_left(model, paused, data=data, clock=clock)
        restore_random_states(paused.random, shuffle)
    module = NowcastModule(model, training.learning_rate, paused and paused.optimizer)
    module.input_noise, module.censored = _input_noise(training, data), training.censored_loss
    best, epoch_clock, pause = BestWeights(paused), EpochClock(), Pause(shuffle)
    stopper = _early_stopping(training.patience, paused)
    identity, saving = training_identity(config, data), []
    if save_progress is not None:
        saving = [SaveProgress(*save_progress, shuffle, best, stopper, clock, identity)]
    trainer = make_trainer(
        training,
        [best, epoch_clock, stopper, *saving, pause, *(callbacks or [])],
        progress,
        max_epochs=training.max_epochs - epochs_before,
    )
    trainer.fit(
        module,
        train_dataloaders=data.train.loader(training.batch_size, shuffle=True, generator=shuffle),
        val_dataloaders=data.validation.loader(4096, shuffle=False),
    )
    model.cpu().eval()  # checkpoints, tables and exports take it on the CPU
    if model.skip is not None:
        fit_residual_gain(model, data)  # after the best weights; the paused state keeps gain 1
        fit_safety(model, data)  # the guarded hybrid's robust switch (models/safety.py)
    seconds = clock.this_call()
    epochs = epochs_before + trainer.current_epoch
    stopped = stopper.stopping_reason != EarlyStoppingReason.NOT_STOPPED
    state = _training_state(
        pause,
        best,
        stopper,
        epochs=epochs,
        stopped=stopped,
        model=model,
        seconds=clock.before + seconds,
        cpu_seconds=clock.cpu_seconds(),
        identity=identity,
    )
    return TrainResult(
        model=model,
        best_val_loss=best.best_loss,
        best_epoch=best.best_epoch,
        epochs=epochs,
        seconds=seconds,
        epoch_seconds=epoch_clock.seconds,
        stopped_early=stopped,
        state=state,
    )


def _input_noise(training: TrainingConfig, data: PreparedData) -> torch.Tensor | None:
    """(D,) the sensor-noise std put on the training inputs (``training.input_noise``), or
    None for clean inputs (a noise model that is off adds nothing)."""
    if not training.input_noise or data.config.sensor_noise.off:
        return None
    return torch.from_numpy(noise_std(data, data.config.sensor_noise)).float()


def _early_stopping(patience: int, paused: TrainingState | None) -> EarlyStopping:
    """Early stopping on the validation loss; a paused training's counter carries on."""
    stopper = EarlyStopping(monitor="val_loss", patience=patience, mode="min", check_finite=True)
    if paused is not None:
        stopper.load_state_dict(
            {
                "wait_count": paused.wait_count,
                "stopped_epoch": 0,
                "best_score": torch.tensor(paused.best_loss),  # float32, as it was logged
                "patience": patience,
            }
        )
    return stopper


def _nothing_left(
    model: Seq2Seq, paused: TrainingState, data: PreparedData, clock: TrainingClock
) -> TrainResult:
    """A paused training that early stopping ended, or that has all its epochs: as it was."""
    if paused.best_weights:
        model.load_state_dict(paused.best_weights)
    model.cpu().eval()
    if model.skip is not None:
        fit_residual_gain(model, data)
        fit_safety(model, data)
    return TrainResult(
        model=model,
        best_val_loss=paused.best_loss,
        best_epoch=paused.best_epoch,
        epochs=paused.epochs,
        seconds=clock.this_call(),
        stopped_early=paused.stopped,
        state=paused,
    )


@torch.no_grad()
def predict(model: Seq2Seq, windows: WindowSet, batch_size: int = 4096) -> np.ndarray:
    """Deterministic predictions (dropout off) for every window: (N, T', K), scaled."""
    was_training, was_mc = model.training, model.mc_dropout
    model.eval()
    model.mc_dropout = False
    device = next(model.parameters()).device
    try:
        out = [
            model(x.to(device)).cpu().numpy() for x, _ in windows.loader(batch_size, shuffle=False)
        ]
    finally:
        model.train(was_training)
        model.mc_dropout = was_mc
    return np.concatenate(out) if out else np.zeros((0, windows.decoder_steps, 0))


def device_of(accelerator: str) -> torch.device:
    """The torch device an accelerator setting means: ``gpu`` needs CUDA, ``auto`` takes it
    where there is one."""
    if accelerator == "gpu" and not torch.cuda.is_available():
        raise ConfigError("accelerator gpu: no CUDA device here (use cpu or auto)")
    cuda = accelerator == "gpu" or (accelerator == "auto" and torch.cuda.is_available())
    return torch.device("cuda" if cuda else "cpu")
