"""``hpo-nowcast study``: run or resume a study, the grid's missing points or sampled trials."""

from __future__ import annotations

import logging
from collections.abc import Callable

import optuna

from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.study.climb import climb
from hpo_nowcast.study.final_rung import run_final_rung
from hpo_nowcast.study.grid_once import enqueue_missing_grid_points, is_done, is_search_trial
from hpo_nowcast.study.plan import DEFAULT_TRIALS, StudyPlan, open_study
from hpo_nowcast.study.workers import run_trials

_logger = logging.getLogger(__name__)


def run_study(
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool = True,
    jobs: int = 1,
    callbacks: list[Callable[[optuna.Study, optuna.trial.FrozenTrial], None]] | None = None,
) -> optuna.Study:
    """Run (or resume) a study: the grid's missing points, or ``n_trials`` sampled trials
    (then, where the definition has one, the final rung: :mod:`hpo_nowcast.study.final_rung`).

    With ``jobs`` > 1 the trials run in that many worker processes of one torch thread each,
    on the same storage. The grid's points are enqueued first; without ``n_trials`` each
    process, and each other command that joins, runs until no point is waiting, and a copy
    of a point that another trial holds is skipped (see the module's docstring).
    ``callbacks``: Optuna's, called after each trial in every process (picklable, for
    workers), e.g. :class:`hpo_nowcast.experiments.compare.CPUBudget` or a stopping rule.
    """
    study = open_study(plan, data)
    # Trials a dead worker left RUNNING fail as stale now, and the storage's retry callback
    # enqueues each again before we count what is left to run.
    optuna.storages.fail_stale_trials(study)
    if plan.budget.ladder is not None:
        return climb(
            study,
            plan,
            data,
            n_trials=n_trials,
            timeout=timeout,
            progress=progress,
            jobs=jobs,
            callbacks=callbacks,
        )
    count = trials_to_run(study, plan, n_trials)
    if _rule_holds(callbacks or [], study):
        return study
    # None: until no grid point is waiting, as other processes may take some of them.
    limit = None if plan.sampler == "grid" and n_trials is None else count
    total = None if plan.sampler == "grid" else (n_trials or DEFAULT_TRIALS)
    if count:
        study = run_trials(
            study,
            plan,
            data,
            count=count,
            total=total,
            limit=limit,
            timeout=timeout,
            progress=progress,
            jobs=jobs,
            callbacks=callbacks or [],
        )
    if plan.definition.final_rung:
        study = run_final_rung(
            study, plan, data, total=total, progress=progress, jobs=jobs, callbacks=callbacks
        )
    return study


def trials_to_run(study: optuna.Study, plan: StudyPlan, n_trials: int | None) -> int:
    """How many trials this run starts: the grid's waiting points, or up to the total."""
    if plan.sampler == "grid":
        enqueue_missing_grid_points(study, plan.definition)
        waiting = len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))
        _logger.info("grid: %d of %d points still to run", waiting, len(plan.definition.grid()))
        return waiting if n_trials is None else min(n_trials, waiting)
    # n_trials is the study's total, so running the same command again resumes it.
    target = DEFAULT_TRIALS if n_trials is None else n_trials
    searched = sum(is_done(t) and is_search_trial(t) for t in study.get_trials(deepcopy=False))
    return max(0, target - searched)


def _rule_holds(callbacks: list, study: optuna.Study) -> bool:
    """A stopping rule among the callbacks that holds already: a resumed study it stopped
    (:class:`hpo_nowcast.study.stopping.StopBelowNoise`) starts no trial."""
    for rule in callbacks:
        if hasattr(rule, "should_stop") and rule.should_stop(study.get_trials(deepcopy=False))[0]:
            _logger.warning("the study's stopping rule holds already: no trial to run")
            return True
    return False
