"""Each grid point runs exactly once, and a study never runs more trials than its total,
however many processes join it.

A grid point runs exactly once, however many processes join the study and whenever they do.
Each process enqueues the points no trial has visited and runs until none is waiting. A grid
trial runs its point only if no other trial has done that point and no other live copy of it
(waiting or running) has a lower number; otherwise it ends at once as PRUNED, marked
``skipped``, and counts for nothing. Trial numbers never change and a finished trial never
becomes live again, so of two copies enqueued by two processes exactly one runs; another
only after that run failed without counting (interrupted, or stale and so retried).

A sampled study's total (``--n-trials N``) is kept the same way (:func:`claim_slot`): a trial
runs only if fewer than N trials of lower number count, done or live; otherwise it ends at
once, skipped, and its process stops. A final rung's trial (:mod:`hpo_nowcast.study.final_rung`)
takes no slot, and runs only if no other trial of its configuration's rung holds it
(:func:`claim_finalist`).
"""

from __future__ import annotations

from typing import Any

import optuna

from hpo_nowcast.study.attrs import FAIL_REASON, FINAL_RUNG, INTERRUPTED, RUNG, SKIPPED
from hpo_nowcast.study.definitions import StudyDefinition
from hpo_nowcast.study.storage import STALE_RETRIES

FINISHED = (
    optuna.trial.TrialState.COMPLETE,
    optuna.trial.TrialState.PRUNED,
    optuna.trial.TrialState.FAIL,
)

LIVE = (optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.WAITING)


def enqueue_missing_grid_points(study: optuna.Study, definition: StudyDefinition) -> int:
    """Enqueue each grid point no trial has visited yet; returns how many were enqueued.

    A diverged trial, or one whose worker died more often than the storage retries it, is a
    visit: it is not run again. An interrupted trial, or a stale one before its retry (the
    storage's callback enqueues that), is no visit; nor is a skipped one.
    """
    trials = study.get_trials(deepcopy=False)
    seen = {point_of(t) for t in trials if visited(t)}
    missing = [p for p in definition.grid() if params_key(p) not in seen]
    for point in missing:
        study.enqueue_trial(point)  # skip_if_exists would also skip interrupted points
    return len(missing)


def is_done(trial: optuna.trial.FrozenTrial) -> bool:
    """Finished for good: complete, pruned, or failed for a reason (not interrupted or stale)."""
    if SKIPPED in trial.user_attrs:
        return False
    state = trial.state
    return state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED) or (
        state == optuna.trial.TrialState.FAIL and fail_reason(trial) is not None
    )


def fail_reason(trial: optuna.trial.FrozenTrial) -> str | None:
    """Why a FAIL trial counts as done: divergence, or a worker that kept dying; else None.

    A trial whose worker dies is failed as stale and enqueued again by the storage's callback,
    which lists the failed runs in the ``retry_history`` system attr; after STALE_RETRIES
    retries it enqueues nothing more, and the last run stays FAIL with no reason of ours.
    """
    if trial.state != optuna.trial.TrialState.FAIL:
        return None
    if FAIL_REASON in trial.user_attrs:
        return trial.user_attrs[FAIL_REASON]
    retried = len(trial.system_attrs.get("retry_history", ()))
    if retried >= STALE_RETRIES and not trial.user_attrs.get(INTERRUPTED):
        return f"stale {retried + 1} times: its worker died each time (given up)"
    return None


def visited(trial: optuna.trial.FrozenTrial) -> bool:
    """A grid point is visited by a trial that is done, running or waiting to run."""
    if SKIPPED in trial.user_attrs:
        return False
    return is_done(trial) or trial.state in LIVE


def point_of(trial: optuna.trial.FrozenTrial) -> tuple | None:
    """The grid point of a trial, with its rung in a ladder; None for one not enqueued.

    The enqueued parameters come first: a running trial's ``params`` fill in one by one.
    """
    params = trial.system_attrs.get("fixed_params") or trial.params
    if not params:
        return None
    return rung_key(params, trial.user_attrs.get(RUNG))


def rung_key(params: dict[str, Any], rung: int | None) -> tuple:
    return params_key(params) + (() if rung is None else ((RUNG, str(rung)),))


def params_key(params: dict[str, Any]) -> tuple:
    return tuple(sorted((k, str(v)) for k, v in params.items()))


def claim_grid_point(trial: optuna.Trial) -> None:
    """Let a grid trial go on only if its point is its to run; else end it as skipped (PRUNED).

    The rule (see the module's docstring) is read from the storage after Optuna set this trial
    RUNNING. Of two copies of a point, the higher sees the lower as live or done and yields;
    the lower yields only to a copy that is done, or to a live one lower still. The runs a
    stale trial's retry copy continues (its ``retry_history``) are not its rivals.
    """
    trials = trial.study.get_trials(deepcopy=False)
    mine = next(t for t in trials if t.number == trial.number)
    point = point_of(mine)
    if point is None:  # the queue ran dry between our look and Optuna's ask
        trial.study.stop()
        _skip(trial, "no grid point was waiting")
    retried = set(mine.system_attrs.get("retry_history", ()))
    for other in trials:
        if other.number == mine.number or other.number in retried or SKIPPED in other.user_attrs:
            continue
        if point_of(other) != point:
            continue
        if is_done(other) or (other.state in LIVE and other.number < mine.number):
            _skip(trial, f"a duplicate of trial {other.number}")


def claim_finalist(trial: optuna.Trial) -> None:
    """Let a final-rung trial go on only if no other trial of its configuration is done or
    live with a lower number; else end it as skipped (PRUNED)."""
    trials = trial.study.get_trials(deepcopy=False)
    mine = next(t for t in trials if t.number == trial.number)
    retried = set(mine.system_attrs.get("retry_history", ()))
    for other in trials:
        if other.number in (mine.number, *retried) or SKIPPED in other.user_attrs:
            continue
        if other.user_attrs.get(FINAL_RUNG) != mine.user_attrs[FINAL_RUNG]:
            continue
        if is_done(other) or (other.state in LIVE and other.number < mine.number):
            _skip(trial, f"a duplicate of trial {other.number}")


def _skip(trial: optuna.Trial, why: str) -> None:
    trial.set_user_attr(SKIPPED, why)
    raise optuna.TrialPruned(why)


def is_search_trial(trial: optuna.trial.FrozenTrial) -> bool:
    """A trial of the search, not of a final rung (:mod:`hpo_nowcast.study.final_rung`)."""
    return FINAL_RUNG not in trial.user_attrs


def counts_for_total(trial: optuna.trial.FrozenTrial) -> bool:
    """A trial that takes one of a study's ``--n-trials`` slots: a search trial done, or
    running; not a skipped one, nor one interrupted (it runs again) or stale before its retry."""
    if not is_search_trial(trial):
        return False
    if SKIPPED in trial.user_attrs or trial.user_attrs.get(INTERRUPTED):
        return False
    return is_done(trial) or trial.state == optuna.trial.TrialState.RUNNING


def claim_slot(trial: optuna.Trial, total: int) -> None:
    """Let a sampled trial go on only if fewer than ``total`` trials of lower number take a
    slot (:func:`counts_for_total`); else end it as skipped (PRUNED) and stop this process's
    study. Trial numbers follow the order the storage created the trials in, so of the
    processes that race for the last slot, the trial created first takes it."""
    trials = trial.study.get_trials(deepcopy=False)
    taken = sum(counts_for_total(t) for t in trials if t.number < trial.number)
    if taken >= total:
        trial.study.stop()
        _skip(trial, f"the study has its {total} trials")
