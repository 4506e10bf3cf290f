"""The ladder's driver: a grid under a multi-fidelity budget (``paper-ladder``), rung by rung.

A grid under a budget with a ladder (``paper-ladder``) runs in synchronous rungs
(:mod:`hpo_nowcast.study.ladder`): one trial per (point, rung), enqueued by the process that runs
the study once the rung before is complete, and run once each by the rule above. A rung's
trial continues its point's training from the state the last rung's trial wrote. Below the
finalists' rung a trial ends PRUNED, with its validation loss as its value (Optuna records
a pruned trial's last report); the finalists' trials are the study's COMPLETE ones, so its
best trial, ``refit --top K`` and the kept checkpoints are the finalists'.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from typing import Any

import optuna

from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import located
from hpo_nowcast.study.attrs import CONTINUES, POINT, RUNG, STATE, TRAIN_SECONDS
from hpo_nowcast.study.grid_once import is_done, params_key, point_of, rung_key, visited
from hpo_nowcast.study.ladder import LadderState, Rung, RungResult, ladder_state
from hpo_nowcast.study.plan import StudyPlan
from hpo_nowcast.study.workers import run_trials

_logger = logging.getLogger(__name__)


def climb(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool,
    jobs: int,
    callbacks: list | None = None,
) -> optuna.Study:
    """Run a ladder rung by rung: enqueue the current rung's missing (point, rung) trials, run
    them, and only then decide the next rung; ``n_trials``: at most that many trials here;
    ``callbacks``: Optuna's, after each trial, in every process.

    A process whose rung's last trials run elsewhere returns: whoever finishes the rung goes
    on to the next. Killed and run again, it reads the rungs from the storage and goes on.
    """
    if plan.sampler != "grid":
        raise ConfigError(f"budget {plan.budget.name}: rungs of the grid's points; use the grid")
    started, done_before, seen = time.perf_counter(), rungs_done(study), None
    while True:
        state = ladder_progress(study, plan)
        drop_unneeded_states(study, state, plan)
        rung = state.current
        if rung is None:
            _logger.info("ladder: finished; finalists %s", list(state.rungs[-1].points))
            return study
        ran = rungs_done(study) - done_before
        left = None if timeout is None else timeout - (time.perf_counter() - started)
        if (n_trials is not None and ran >= n_trials) or (left is not None and left <= 0):
            return study
        if seen == (rung.number, len(rung.results)):  # the last pass moved nothing on
            return study
        seen = (rung.number, len(rung.results))
        _enqueue_rung(study, plan, state, rung=rung)
        waiting = len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))
        if not waiting:
            _logger.info("ladder: rung %d's last points run elsewhere", rung.number)
            return study
        _logger.info(
            "ladder: rung %d of 0..%d, %d points to %s; %d to run",
            rung.number,
            len(plan.budget.ladder.sizes(len(plan.definition.grid()))) - 1,
            len(rung.points),
            "early stopping" if rung.final else f"{_rung_epochs(plan, rung)} epochs in all",
            len(rung.waiting),
        )
        limit = None if n_trials is None else n_trials - ran
        study = run_trials(
            study,
            plan,
            data,
            count=waiting,
            limit=limit,
            timeout=left,
            progress=progress,
            jobs=jobs,
            callbacks=callbacks,
        )


def ladder_progress(study: optuna.Study, plan: StudyPlan) -> LadderState:
    """The ladder's rungs as the study's done trials decide them (:mod:`~.ladder`)."""
    index = {params_key(p): i for i, p in enumerate(plan.definition.grid())}
    results = []
    for t in study.get_trials(deepcopy=False):
        if RUNG not in t.user_attrs or not is_done(t):
            continue
        point = index.get(params_key(t.system_attrs.get("fixed_params") or t.params))
        if point is None:
            continue
        has_value = t.state != optuna.trial.TrialState.FAIL
        results.append(
            RungResult(point, t.user_attrs[RUNG], t.value if has_value else None, t.number)
        )
    return ladder_state(plan.budget.ladder, len(index), results)


def _rung_epochs(plan: StudyPlan, rung: Rung) -> int:
    return plan.budget.ladder.epochs(rung.number, plan.budget.max_epochs)


def rungs_done(study: optuna.Study) -> int:
    return sum(RUNG in t.user_attrs and is_done(t) for t in study.get_trials(deepcopy=False))


def _enqueue_rung(study: optuna.Study, plan: StudyPlan, state: LadderState, rung: Rung) -> int:
    """Enqueue each of the rung's points that no trial of this rung has visited yet, the
    costliest first: a rung ends with its last trial, so workers that take the long ones first
    leave less idle at its end (the rung's result does not depend on the order)."""
    trials = study.get_trials(deepcopy=False)
    seen = {point_of(t) for t in trials if visited(t)}
    seconds = {t.number: float(t.user_attrs.get(TRAIN_SECONDS, 0.0)) for t in trials}
    grid = plan.definition.grid()
    count = 0
    cost = functools.partial(_cost, plan, state, rung, seconds)
    for point in sorted(rung.waiting, key=lambda p: -cost(p)):
        if rung_key(grid[point], rung.number) in seen:
            continue
        attrs: dict[str, Any] = {RUNG: rung.number, POINT: point}
        if rung.number > 0:
            attrs[CONTINUES] = state.rungs[rung.number - 1].results[point].trial
        study.enqueue_trial(grid[point], user_attrs=attrs)
        count += 1
    return count


def _cost(
    plan: StudyPlan, state: LadderState, rung: Rung, seconds: dict[int, float], point: int
) -> float:
    """What a point's trial in ``rung`` is expected to cost, to order the rung by: above rung
    0, the seconds its trial of the rung before trained (``seconds``: by trial number); at
    rung 0, the recurrent work per step, layers x units squared."""
    if rung.number > 0:
        return seconds.get(state.rungs[rung.number - 1].results[point].trial, 0.0)
    params = dataclasses.asdict(plan.config.model) | plan.definition.grid()[point]
    return float(params["num_layers"]) * float(params["hidden_units"]) ** 2


def drop_unneeded_states(study: optuna.Study, state: LadderState, plan: StudyPlan) -> None:
    """Delete the training states no later rung continues: a point's state goes once its next
    rung is done, or once its rung is complete without promoting it. Only done trials' states
    go: a running trial may be about to finish."""
    needed = state.needed()
    for trial in study.get_trials(deepcopy=False):
        path = trial.user_attrs.get(STATE)
        if path and trial.number not in needed and is_done(trial):
            # another process may have deleted it first
            located(path, plan.store.root).unlink(missing_ok=True)
            plan.store.drop(located(path, plan.store.root))
