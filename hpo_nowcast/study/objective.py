"""The objective: one trial trains one network with the trial's parameters.

A grid trial first claims its point (:mod:`hpo_nowcast.study.grid_once`); a ladder's trial
continues its point from the rung before (:mod:`hpo_nowcast.study.climb`); a trial of a
two-objective study over the latency limit ends PRUNED before it trains.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import optuna

from hpo_nowcast.config import RunConfig
from hpo_nowcast.data.windows import PreparedData, prepare_data
from hpo_nowcast.metrics import nrmse
from hpo_nowcast.models.checkpoint import save_checkpoint
from hpo_nowcast.models.model import parameter_count
from hpo_nowcast.models.training_state import (
    TrainingState,
    load_training_state,
    save_training_state,
    training_identity,
)
from hpo_nowcast.onboard.latency import CostModel, architecture, measure_latency, nowcast_work
from hpo_nowcast.paths import located, portable
from hpo_nowcast.study.attrs import (
    CHECKPOINT,
    CONTINUES,
    COST_MODEL,
    CPU_SECONDS,
    EPOCHS,
    FAIL_REASON,
    FINAL_RUNG,
    INTERRUPTED,
    LATENCY,
    LATENCY_GFLOP,
    LATENCY_MS,
    OVER_LIMIT,
    PARAMETERS,
    POINT,
    POINT_SECONDS,
    RUNG,
    STATE,
    TRAIN_SECONDS,
    VAL_NRMSE,
    VAL_NRMSE_MEAN,
)
from hpo_nowcast.study.definitions import apply_params
from hpo_nowcast.study.grid_once import claim_finalist, claim_grid_point, claim_slot
from hpo_nowcast.study.plan import StudyPlan, window_shape

_logger = logging.getLogger(__name__)

FINALIST_SAVE_EVERY = 10  # epochs between a finalist's saves of its progress


def train(config: RunConfig, data: PreparedData, **options):
    """:func:`hpo_nowcast.models.training.train`, with Lightning imported at the first
    training: a process that only claims, skips or waits for grid points (a command that
    joins a study whose points run elsewhere) starts without it."""
    from hpo_nowcast.models.training import train as train_now

    return train_now(config, data, **options)


def predict(model, windows):
    from hpo_nowcast.models.training import predict as predict_now

    return predict_now(model, windows)


class TrialDiverged(Exception):
    """A trial whose loss became NaN or infinite; it ends as FAIL and the study goes on."""


def run_trial(
    trial: optuna.Trial, plan: StudyPlan, data: PreparedData, total: int | None = None
) -> float:
    """One trial of the study: a grid trial first makes sure that its point is its to run,
    a sampled one that the study's ``total`` leaves it a slot, a final rung's that no copy
    holds its configuration."""
    if plan.sampler == "grid":
        claim_grid_point(trial)
    elif FINAL_RUNG in trial.user_attrs:
        claim_finalist(trial)
    elif total is not None and RUNG not in trial.user_attrs:
        claim_slot(trial, total)
    return objective(trial, plan, data)


def objective(
    trial: optuna.Trial, plan: StudyPlan, data: PreparedData
) -> float | tuple[float, float]:
    """Train one network with the trial's parameters; return its best validation loss (and
    the latency its nowcast costs, for two objectives).

    A ladder's trial continues its point from the rung before and trains to its rung's end;
    below the finalists' rung it reports its loss and ends PRUNED. A final rung's trial trains
    at the refit's budget, unpruned (:mod:`hpo_nowcast.study.final_rung`). A trial whose
    latency is over ``plan.max_latency_ms`` ends PRUNED before it trains.
    """
    params = {d.name: d.suggest(trial) for d in plan.definition.space}
    finalist = FINAL_RUNG in trial.user_attrs  # at the final budget (its own or the study's)
    config = (plan.final_rung_budget if finalist else plan.budget).apply(
        apply_params(plan.config, params)
    )
    if finalist:  # the final budget's windows (every 2nd, not the search's every 8th), as
        data = _final_rung_data(config, data)  # refit prepares them: its seed is this model
    latency_ms = _latency_before_training(trial, plan, data, config=config)
    rung = trial.user_attrs.get(RUNG)
    paused, final, before, saving = None, True, (0.0, 0.0), None
    if rung is not None:
        config, paused, final, before = _rung_start(trial, plan, config, data=data, rung=rung)
    if rung is not None and final:  # a finalist may train for an hour: keep its progress
        saving = (plan.paths.finalist_progress(trial.user_attrs[POINT]), FINALIST_SAVE_EVERY)
    if finalist:
        paused, saving = _final_rung_start(trial, plan, config, data=data)
    callbacks = []
    if plan.sampler != "grid" and plan.definition.pruner != "none" and not finalist:
        from optuna_integration import PyTorchLightningPruningCallback

        callbacks.append(PyTorchLightningPruningCallback(trial, monitor="val_loss"))
    cpu_started = time.process_time()  # all threads of this process
    try:
        result = train(
            config, data, progress=False, callbacks=callbacks, paused=paused, save_progress=saving
        )
    except optuna.TrialPruned:
        trial.set_user_attr(CPU_SECONDS, round(time.process_time() - cpu_started, 2))
        raise
    except (KeyboardInterrupt, SystemExit):  # Lightning turns Ctrl-C into sys.exit(1)
        trial.set_user_attr(INTERRUPTED, True)  # run again on resume, not counted as done
        _progress_done(plan, saving, kept=True)
        raise KeyboardInterrupt from None
    _record_training(
        trial, result, cpu_started=cpu_started, before=before if rung is not None else None
    )
    if not math.isfinite(result.best_val_loss):
        trial.set_user_attr(FAIL_REASON, "diverged: validation loss NaN or infinite")
        raise TrialDiverged(f"trial {trial.number} diverged")
    x, y = data.validation.tensors()
    scores = nrmse(
        data.to_physical(y.numpy()), data.to_physical(predict(result.model, data.validation))
    )
    trial.set_user_attr(VAL_NRMSE, dict(zip(data.targets, map(float, scores), strict=True)))
    trial.set_user_attr(VAL_NRMSE_MEAN, float(np.nanmean(scores)))
    if rung is not None:
        trial.report(result.best_val_loss, step=result.epochs)  # the value if it ends PRUNED
        if not final:
            state = save_training_state(plan.paths.training_state(trial.number), result.state)
            plan.store.put(state)  # the next rung may run on another host
            trial.set_user_attr(STATE, portable(state, plan.store.root))
            raise optuna.TrialPruned(f"rung {rung}: {result.epochs} epochs in all")
    path = plan.paths.checkpoint(trial.number)
    save_checkpoint(
        path,
        result.model,
        config,
        data=data.describe(),
        extra={"study": plan.name, "trial": trial.number, "params": params},
    )
    trial.set_user_attr(CHECKPOINT, portable(path, plan.store.root))
    plan.store.put(path, attach_to=trial)  # for the hosts that did not train it
    _progress_done(plan, saving, kept=False)
    if latency_ms is not None:
        # What the proxy stands for, measured with the runtime export would use.
        trial.set_user_attr(LATENCY, measure_latency(result.model).to_attrs())
        return result.best_val_loss, latency_ms
    return result.best_val_loss


def _record_training(
    trial: optuna.Trial, result, *, cpu_started: float, before: tuple[float, float] | None
) -> None:
    """A trained trial's epochs, seconds and parameter count; a ladder's trial (``before``:
    its point's [wall, CPU] seconds before this rung) records this rung's seconds, with those
    of an earlier try that saved its progress."""
    trial.set_user_attr(EPOCHS, result.epochs)
    if before is None:
        trial.set_user_attr(TRAIN_SECONDS, round(result.seconds, 2))
        trial.set_user_attr(CPU_SECONDS, round(time.process_time() - cpu_started, 2))
    else:
        state = result.state
        trial.set_user_attr(POINT_SECONDS, [round(state.seconds, 2), round(state.cpu_seconds, 2)])
        trial.set_user_attr(TRAIN_SECONDS, round(state.seconds - before[0], 2))
        trial.set_user_attr(CPU_SECONDS, round(state.cpu_seconds - before[1], 2))
    trial.set_user_attr(PARAMETERS, parameter_count(result.model))


def _progress_done(plan: StudyPlan, saving: tuple | None, kept: bool) -> None:
    """A finalist's saved progress once its training ended: shared, that any host may continue
    it (``kept``: it was stopped), or deleted with its shared copy (it completed)."""
    if saving is None:
        return
    if kept:
        if saving[0].is_file():
            plan.store.put(saving[0])
    else:
        saving[0].unlink(missing_ok=True)
        plan.store.drop(saving[0])


def _latency_before_training(
    trial: optuna.Trial, plan: StudyPlan, data: PreparedData, config: RunConfig
) -> float | None:
    """The trial's latency from its architecture (two objectives; else None); a trial over
    the limit ends PRUNED here, having trained nothing."""
    if not plan.definition.multi_objective:
        return None
    model = CostModel.from_dict(trial.study.user_attrs[COST_MODEL])
    work = nowcast_work(architecture(config.model, window_shape(data)), samples=model.samples)
    latency_ms = model.predict_ms(work)
    trial.set_user_attr(LATENCY_GFLOP, round(work.gflop, 6))
    trial.set_user_attr(LATENCY_MS, round(latency_ms, 4))
    if plan.max_latency_ms is not None and latency_ms > plan.max_latency_ms:
        why = f"latency {latency_ms:.2f} ms is over the limit {plan.max_latency_ms:g} ms"
        trial.set_user_attr(OVER_LIMIT, why)
        raise optuna.TrialPruned(why)
    return latency_ms


_FINAL_RUNG_DATA: dict[str, PreparedData] = {}  # this process's, by data config: one


def _final_rung_data(config: RunConfig, search: PreparedData) -> PreparedData:
    """The windows a final-rung trial trains on: its budget's, prepared as ``refit`` prepares
    them (:func:`hpo_nowcast.study.refit._data`), so that its model is the very one ``refit``
    would train with the study's seed; the search's own where the budgets' windows agree."""
    if config.data == search.config:
        return search
    key = repr(config.data)
    if key not in _FINAL_RUNG_DATA:
        _FINAL_RUNG_DATA.clear()
        _FINAL_RUNG_DATA[key] = prepare_data(config.data)
    return _FINAL_RUNG_DATA[key]


def _final_rung_start(
    trial: optuna.Trial, plan: StudyPlan, config: RunConfig, data: PreparedData
) -> tuple[TrainingState | None, tuple]:
    """A final-rung trial's training so far (an earlier try of it was stopped; None: none)
    and where it keeps its progress."""
    progress = plan.paths.final_rung_progress(trial.user_attrs[FINAL_RUNG])
    paused = None
    if plan.store.get(progress).exists():
        _logger.info("trial %d continues its configuration's progress %s", trial.number, progress)
        paused = load_training_state(progress, identity=training_identity(config, data))
    return paused, (progress, FINALIST_SAVE_EVERY)


def _rung_start(
    trial: optuna.Trial, plan: StudyPlan, config: RunConfig, data: PreparedData, rung: int
) -> tuple[RunConfig, TrainingState | None, bool, tuple[float, float]]:
    """A ladder trial's config (its rung's epochs), the training it continues, whether it is
    a finalist (trains on to early stopping), and its point's seconds, [wall, CPU], before
    this rung. A saved state of another training (another study's under the same name, say)
    is refused (``load_training_state``)."""
    ladder = plan.budget.ladder
    final = rung == len(ladder.sizes(len(plan.definition.grid()))) - 1
    if not final:
        config = config.replace("training", max_epochs=ladder.epochs(rung, plan.budget.max_epochs))
    identity = training_identity(config, data)
    progress = plan.paths.finalist_progress(trial.user_attrs[POINT])
    before = None  # the trial of the rung before (none at rung 0)
    if rung > 0:
        number = trial.user_attrs[CONTINUES]
        before = next(t for t in trial.study.get_trials(deepcopy=False) if t.number == number)
    paused = None
    if final and plan.store.get(progress).exists():  # an earlier try of this finalist was stopped
        _logger.info("trial %d continues its point's progress %s", trial.number, progress)
        paused = load_training_state(progress, identity=identity)
    elif before is not None:
        # written here or on another host
        continued = plan.store.get(located(before.user_attrs[STATE], plan.store.root))
        paused = load_training_state(continued, identity=identity)
    if before is None:
        return config, paused, final, (0.0, 0.0)
    seconds = before.user_attrs[POINT_SECONDS]
    return config, paused, final, (float(seconds[0]), float(seconds[1]))
