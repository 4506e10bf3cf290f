"""A sampled study's final rung: its best configurations trained again at the final model's budget.

A study whose definition sets ``final_rung: K`` searches as any other (``--n-trials`` trials at
its budget, the quick one by default) and then, once those are done, trains the K best
configurations again at the refit's budget (:data:`~hpo_nowcast.study.definitions.REFIT_BUDGET`),
each as a trial of its own with the study's seed. The search budget only has to put the best
configuration among its top K, not first (the quick budget mis-ranks configurations: issue 43).

The final rung's trials rank first (:func:`hpo_nowcast.study.front.rank`): the study's best trial
is the best of them, and its value is the validation loss of the model the user gets. ``refit``
takes that trial's own model as its seed of the study's seed
(:func:`hpo_nowcast.study.refit.trained_as`), so it is not trained twice.

Which configurations the rung trains is decided from the finished search trials only (by
validation loss, ties to the lower trial number, each configuration once), so it depends on no
worker's order. Any process that finds the search done enqueues the rung's missing trials;
of two copies of one, the lower-numbered runs and the other ends at once, skipped.
"""

from __future__ import annotations

import logging

import optuna

from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.study.attrs import FINAL_RUNG
from hpo_nowcast.study.front import loss
from hpo_nowcast.study.grid_once import is_done, is_search_trial, params_key, visited
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.workers import run_trials

_logger = logging.getLogger(__name__)


def finalists(study: optuna.Study, count: int) -> list[optuna.trial.FrozenTrial]:
    """The ``count`` best complete search trials, one per configuration."""
    complete = [
        t
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if is_search_trial(t)
    ]
    chosen, seen = [], set()
    for trial in sorted(complete, key=lambda t: (loss(t), t.number)):
        key = params_key(trial.params)
        if key not in seen:
            seen.add(key)
            chosen.append(trial)
    return chosen[:count]


def enqueue_final_rung(study: optuna.Study, count: int) -> int:
    """Enqueue each finalist that no final-rung trial has visited yet; returns how many."""
    promoted = {
        t.user_attrs[FINAL_RUNG]
        for t in study.get_trials(deepcopy=False)
        if not is_search_trial(t) and visited(t)
    }
    missing = [t for t in finalists(study, count) if t.number not in promoted]
    for trial in missing:
        study.enqueue_trial(trial.params, user_attrs={FINAL_RUNG: trial.number})
    return len(missing)


def run_final_rung(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    total: int,
    progress: bool,
    jobs: int,
    callbacks: list | None = None,
) -> optuna.Study:
    """Train the final rung's missing trials, once the study's ``total`` search trials are done."""
    trials = study.get_trials(deepcopy=False)
    searched = sum(is_done(t) for t in trials if is_search_trial(t))
    if searched < total:
        _logger.info("final rung: waits for the search (%d of %d trials done)", searched, total)
        return study
    enqueue_final_rung(study, plan.definition.final_rung)
    waiting = [
        t
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,))
        if not is_search_trial(t)
    ]
    if not waiting:
        return study
    _logger.info(
        "final rung: the best %d configurations at the refit's budget; %d to run",
        plan.definition.final_rung,
        len(waiting),
    )
    return run_trials(
        study,
        plan,
        data,
        count=len(waiting),
        limit=len(waiting),
        timeout=None,
        progress=progress,
        jobs=jobs,
        callbacks=callbacks,
        total=total,  # a sampled trial past the search's total is skipped, not trained
    )
