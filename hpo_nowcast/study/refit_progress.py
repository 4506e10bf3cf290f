"""The refit's progress, per model and epoch: what a refit worker sends and how it is shown.

Each model's training sends an :class:`EpochReport` after every validation epoch
(:class:`ReportEpochs`, a Lightning callback), from worker processes through a queue; the
:class:`EpochBoard` shows one line per model under the models' bar (in a terminal; elsewhere
a log line every few epochs).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import lightning.pytorch as pl
from tqdm import tqdm

_logger = logging.getLogger("hpo_nowcast.study.refit")  # the refit's log lines, as before


@dataclass(frozen=True)
class EpochReport:
    """Where one refit model's training stands after an epoch (sent from its worker)."""

    trial: int
    seed: int
    epoch: int  # epochs done, a continued training's earlier ones included
    val_loss: float
    best_loss: float
    best_epoch: int  # 1-based
    patience: int
    max_epochs: int
    seconds_per_epoch: float  # this call's mean

    @property
    def epochs_without_improvement(self) -> int:
        return self.epoch - self.best_epoch

    @property
    def seconds_left_at_least(self) -> float:
        """Early stopping ends it after ``patience`` epochs without improvement: at least
        this many seconds are left (more each time it improves)."""
        left = min(self.patience - self.epochs_without_improvement, self.max_epochs - self.epoch)
        return max(left, 0) * self.seconds_per_epoch

    def line(self) -> str:
        return (
            f"trial {self.trial} seed {self.seed}: epoch {self.epoch}, best validation loss "
            f"{self.best_loss:.5f} at epoch {self.best_epoch} ({self.epochs_without_improvement}"
            f"/{self.patience} without improvement), {self.seconds_per_epoch:.0f} s per epoch, "
            f"at least {_duration(self.seconds_left_at_least)} left"
        )


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


class ReportEpochs(pl.Callback):
    """Sends an :class:`EpochReport` after each validation epoch of a refit model."""

    def __init__(
        self,
        report: Callable[[EpochReport], None],
        trial: int,
        seed: int,
        training,
        paused=None,
    ) -> None:
        self.report, self.trial, self.seed = report, trial, seed
        self.patience, self.max_epochs = training.patience, training.max_epochs
        self.before = 0 if paused is None else paused.epochs
        self.best_loss = math.inf if paused is None else paused.best_loss
        self.best_epoch = 0 if paused is None else paused.best_epoch + 1
        self.started = time.perf_counter()

    def on_validation_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        loss = trainer.callback_metrics.get("val_loss")
        if loss is None or trainer.sanity_checking:
            return
        epoch = self.before + trainer.current_epoch + 1
        if float(loss) < self.best_loss:
            self.best_loss, self.best_epoch = float(loss), epoch
        done = trainer.current_epoch + 1
        self.report(
            EpochReport(
                self.trial,
                self.seed,
                epoch,
                float(loss),
                self.best_loss,
                self.best_epoch,
                self.patience,
                self.max_epochs,
                (time.perf_counter() - self.started) / done,
            )
        )


class EpochBoard:
    """The refit's progress per model: one line per model under the models' bar, updated
    at each of its epochs (in a terminal; elsewhere, a log line every ``log_every`` epochs)."""

    def __init__(self, bar: tqdm, log_every: int = 10) -> None:
        self.bar, self.log_every = bar, log_every
        self.lines: dict[tuple[int, int], tqdm] = {}
        self.latest: dict[tuple[int, int], EpochReport] = {}

    def show(self, report: EpochReport) -> None:
        key = (report.trial, report.seed)
        self.latest[key] = report
        if self.bar.disable:
            if report.epoch % self.log_every == 0:
                _logger.info("refit %s", report.line())
            return
        if key not in self.lines:
            self.lines[key] = tqdm(
                total=0, position=len(self.lines) + 1, bar_format="  {desc}", leave=True
            )
        self.lines[key].set_description_str(report.line())

    def finish(self, done: tuple) -> tuple:
        """Mark a model done on its line; ``done``: (RefitRun, its table), returned as given."""
        run = done[0]
        line = self.lines.get((run.trial, run.seed))
        text = (
            f"trial {run.trial} seed {run.seed}: done, {run.epochs} epochs in "
            f"{_duration(run.seconds)}, validation loss {run.val_loss:.5f}, test NRMSE mean "
            f"{run.test_nrmse_mean:.4f}"
        )
        if line is not None:
            line.set_description_str(text)
        elif self.bar.disable:
            _logger.info("refit %s", text)
        return done

    def close(self) -> None:
        for line in self.lines.values():
            line.close()

    def listen(self, reports) -> None:
        """Show the reports a queue brings until it brings None."""
        while (report := reports.get()) is not None:
            self.show(report)
