"""``hpo-nowcast train``: one network trained and scored next to the tuned baselines.

:func:`nrmse_table` scores models, persistence and the tuned linear map on the same windows
(the paper's Table 2 layout); :func:`train_run` is the ``train`` command's work.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from hpo_nowcast.config import ModelConfig, RunConfig
from hpo_nowcast.data.windows import PreparedData, prepare_data
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.baselines import linear_baseline, persistence
from hpo_nowcast.models.checkpoint import save_checkpoint
from hpo_nowcast.models.model import Seq2Seq, parameter_count
from hpo_nowcast.models.training import TrainResult, build_model, predict, train
from hpo_nowcast.tables import markdown_table


def model_label(config: ModelConfig) -> str:
    """How tables name a model: the cell, with '+linear' for the hybrid."""
    return config.cell.upper() + ("+linear" if config.skip == "linear" else "")


def nrmse_table(
    models: Seq2Seq | dict[str, Seq2Seq],
    data: PreparedData,
    parts: tuple[str, ...] = ("validation", "test"),
    linear_ridge: float | str = "auto",
) -> pd.DataFrame:
    """NRMSE per target variable of the models and both baselines on the same windows.

    Columns are (part, predictor); the last row is the mean over variables, as in the
    paper's Table 2. A single model is labelled by :func:`model_label`. The linear map's
    ridge(s) are in ``frame.attrs["linear"]``.
    """
    if isinstance(models, Seq2Seq):
        models = {model_label(models.config): models}
    linear = linear_baseline(data, linear_ridge)
    columns, table = [], []
    for part in parts:
        windows = data.part(part)
        x, y = windows.tensors()
        truth = data.to_physical(y.numpy())
        guesses = {name: predict(model, windows) for name, model in models.items()}
        guesses["persistence"] = persistence(
            x, data.inputs, data.targets, decoder_steps=windows.decoder_steps
        )
        guesses["linear"] = linear.predict(x)
        bound = data.lower_bound()  # the baselines are held to the model's bounds too
        for label, guess in guesses.items():
            if guess is not None and bound is not None:
                guess = np.maximum(guess, bound)
            columns.append((part, label))
            if guess is None:
                table.append(np.full(len(data.targets), np.nan))
            else:
                table.append(nrmse(truth, data.to_physical(guess)))
    frame = pd.DataFrame(
        np.array(table).T, index=list(data.targets), columns=pd.MultiIndex.from_tuples(columns)
    )
    frame.loc["mean"] = frame.mean(axis=0, skipna=True)
    frame.attrs["linear"] = linear.describe()
    frame.attrs["linear_ridges"] = linear.ridges.tolist()
    return frame


def format_table(frame: pd.DataFrame) -> str:
    """An NRMSE table in Markdown; a missing NRMSE reads 'no spread' (or 'n/a' for
    persistence, which has nothing to hold where an output is not an input)."""
    shown = frame.astype(object)
    for column in frame.columns:
        blank = "n/a" if column[1] == "persistence" else "no spread"
        shown[column] = [blank if np.isnan(v) else v for v in frame[column]]
    shown.index.name = "variable"
    text = markdown_table(shown, digits=".4f")
    if "linear" in frame.attrs:
        text += f"\n\nlinear: the linear map, {frame.attrs['linear']}"
    return text


@dataclass
class TrainRun:
    """What :func:`train_run` returns: each trained model's result, the NRMSE table of all
    of them next to the baselines, and where the checkpoint went."""

    data: PreparedData
    results: dict[str, TrainResult]  # label -> result; the config's model first
    table: pd.DataFrame
    checkpoint: Path


def train_run(
    config: RunConfig,
    out: Path,
    with_plain: bool = True,
    progress: bool = True,
    announce: Callable[[str], None] = print,
    stamp: str = "",
) -> TrainRun:
    """``hpo-nowcast train``: train ``config``'s network (and, for a hybrid with
    ``with_plain``, the plain model with the same settings, to compare), write
    ``out/model.safetensors``, ``nrmse.csv`` and ``nrmse.md``."""
    checkpoint_path = out / "model.safetensors"
    if checkpoint_path.exists():
        raise ConfigError(f"{checkpoint_path}: exists; choose another --out")
    data = prepare_data(config.data)
    m, t = config.model, config.training
    announce(
        f"data: {len(data.runs)} runs at {config.data.rate_hz:.4g} Hz, windows "
        f"{data.config.encoder_length} -> {data.config.decoder_length} steps; "
        f"train/validation/test windows {len(data.train)}/{len(data.validation)}/"
        f"{len(data.test)}; inputs {len(data.inputs)}, targets {len(data.targets)}"
    )
    announce(
        f"model: {model_label(m)}, {m.num_layers} layer(s) x {m.hidden_units} units, dropout "
        f"{m.dropout}, {parameter_count(build_model(m, data))} parameters; batch "
        f"{t.batch_size}, lr {t.learning_rate:g}, at most {t.max_epochs} epochs, patience "
        f"{t.patience}, seed {t.seed}"
        + (f"; linear part {m.skip_training}, ridge {m.skip_ridge}" if m.skip != "none" else "")
    )
    configs = {model_label(m): config}
    if m.skip != "none" and with_plain:
        plain = config.replace("model", skip="none")
        configs[model_label(plain.model)] = plain
    results = {}
    for label, run_config in configs.items():
        announce(f"training {label}")
        result = results[label] = train(run_config, data, progress=progress)
        announce(
            f"{label}: {result.epochs} epochs in {result.seconds:.1f} s "
            f"({result.seconds_per_epoch:.2f} s per epoch); best validation loss "
            f"{result.best_val_loss:.5f} at epoch {result.best_epoch + 1}"
            + ("; stopped early" if result.stopped_early else "")
        )
        guard = getattr(result.model, "guard", None)
        if guard:
            announce(
                f"{label} guard, the gain on the network's residual per variable (fitted on "
                "validation; 0 gives the channel to the linear map): "
                + ", ".join(f"{v} {g['gain']:.2f}" for v, g in guard.items())
            )
    result = results[model_label(m)]
    models = {label: r.model for label, r in results.items()}
    table = nrmse_table(models, data, linear_ridge=config.baselines.linear_ridge)
    out.mkdir(parents=True, exist_ok=True)
    extra = {
        "best_val_loss": result.best_val_loss,
        "best_epoch": result.best_epoch,
        "epochs": result.epochs,
        "train_seconds": result.seconds,
        "seconds_per_epoch": result.seconds_per_epoch,
        "created": stamp,
        "linear_baseline": table.attrs["linear"],
    }
    save_checkpoint(checkpoint_path, result.model, config, data=data.describe(), extra=extra)
    table.to_csv(out / "nrmse.csv")
    (out / "nrmse.md").write_text(format_table(table) + "\n")
    return TrainRun(data, results, table, checkpoint_path)
