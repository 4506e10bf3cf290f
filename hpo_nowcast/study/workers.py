"""Running trials: here, or in worker processes of one torch thread each on the same storage.

Each worker is a spawned process (:mod:`hpo_nowcast.study.processes`) that opens the study
with a sampler of its own (:func:`hpo_nowcast.study.plan.connect_study`), ends with its
parent, and is interrupted cleanly by SIGINT.
"""

from __future__ import annotations

import logging
import time

import optuna

from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.paths import located
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import CHECKPOINT, EPOCHS, RUNG, SKIPPED
from hpo_nowcast.study.front import loss, pareto_front, rank
from hpo_nowcast.study.objective import TrialDiverged, run_trial
from hpo_nowcast.study.plan import StudyPlan, connect_study
from hpo_nowcast.study.processes import setup_worker, start, wait
from hpo_nowcast.study.storage import open_storage

_logger = logging.getLogger(__name__)


def run_trials(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    count: int,
    limit: int | None,
    timeout: float | None,
    progress: bool,
    jobs: int,
    callbacks: list | None = None,
    total: int | None = None,
) -> optuna.Study:
    """Run ``limit`` trials (None: until no grid point waits) here or in ``jobs`` workers;
    ``callbacks``: Optuna's, after each trial, in every process; ``total``: the sampled
    study's trial total, that no trial of any process may pass (``claim_slot``)."""
    callbacks = callbacks or []
    if jobs == 1:
        optimize(
            study,
            plan,
            data,
            n_trials=limit,
            timeout=timeout,
            progress=progress,
            callbacks=callbacks,
            total=total,
        )
        return study
    jobs = min(jobs, count)
    if limit is None:
        shares = [None] * jobs
    else:
        shares = [limit // jobs + (1 if i < limit % jobs else 0) for i in range(jobs)]
    arguments = [
        (plan, data, n, timeout, index, callbacks, total) for index, n in enumerate(shares)
    ]
    failed = [code for code in wait(start(_worker, arguments)) if code != 0]
    if failed:
        raise RuntimeError(f"{len(failed)} study worker(s) failed (exit codes {failed})")
    return optuna.load_study(study_name=plan.name, storage=open_storage(plan.storage_url))


def _worker(
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    index: int,
    callbacks: list,
    total: int | None,
) -> None:
    setup_worker()
    logging.basicConfig(level=logging.INFO, format=f"worker {index} %(levelname)s: %(message)s")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = connect_study(plan, worker=index)
    try:
        optimize(
            study,
            plan,
            data,
            n_trials=n_trials,
            timeout=timeout,
            progress=False,
            callbacks=callbacks,
            total=total,
        )
    except KeyboardInterrupt:  # its trial is marked interrupted; exit 130, no traceback
        raise SystemExit(130) from None


def optimize(
    study: optuna.Study,
    plan: StudyPlan,
    data: PreparedData,
    n_trials: int | None,
    timeout: float | None,
    progress: bool,
    callbacks: list | None = None,
    total: int | None = None,
) -> None:
    """Run ``n_trials`` trials here; the grid: that many points, or (None) until none waits;
    ``total``: a sampled study's trial total, over every process that runs it."""
    started = time.perf_counter()
    grid = plan.sampler == "grid"
    if grid and not any_waiting(study):
        return  # with nothing enqueued, Optuna would sample a point of its own
    ran = 0
    asked = None if grid else n_trials  # skipped grid trials count for nothing

    def after_trial(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        nonlocal ran
        if SKIPPED in trial.user_attrs:
            _logger.info("trial %d skipped: %s", trial.number, trial.user_attrs[SKIPPED])
        else:
            ran += 1
            keep_best_checkpoints(study, plan.definition.keep_best, store=plan.store)
            best = min((loss(t) for t in pareto_front(study)), default=None)
            rung = trial.user_attrs.get(RUNG)
            _logger.info(
                "trial %d %s%s values=%s params=%s (best loss so far %s, %.0f s in this process)",
                trial.number,
                trial.state.name,
                "" if rung is None else f" (rung {rung}, {trial.user_attrs.get(EPOCHS)} epochs)",
                trial.values,
                trial.params,
                "none yet" if best is None else f"{best:.5f}",
                time.perf_counter() - started,
            )
        if grid and (ran == n_trials or not any_waiting(study)):
            study.stop()

    study.optimize(
        lambda trial: run_trial(trial, plan, data, total=total),
        n_trials=asked,
        timeout=timeout,
        catch=(TrialDiverged,),
        callbacks=[after_trial, *(callbacks or [])],
        show_progress_bar=progress and (asked is not None or timeout is not None),
        gc_after_trial=True,
    )


def any_waiting(study: optuna.Study) -> bool:
    return bool(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)))


def keep_best_checkpoints(study: optuna.Study, keep: int, store: ArtifactStore) -> None:
    """Delete the checkpoints of all but the ``keep`` best finished trials; with two
    objectives, of all but the trials on the Pareto front."""
    done = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))]
    kept = {t.number for t in pareto_front(study)} if len(study.directions) > 1 else set()
    done.sort(key=rank)
    for trial in done[keep:] if not kept else [t for t in done if t.number not in kept]:
        path = trial.user_attrs.get(CHECKPOINT)
        if path:
            located(path, store.root).unlink(missing_ok=True)
            store.drop(located(path, store.root))
