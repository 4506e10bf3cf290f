"""Running trials: here, or in worker processes of one torch thread each on the same storage.

Each worker is a spawned process that opens the study with a sampler of its own
(:func:`hpo_nowcast.study.plan.connect_study`), ends with its parent, and is interrupted
cleanly by SIGINT (:func:`stop_workers`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
import warnings

import optuna
import torch

from hpo_nowcast.data.windows import PreparedData
from hpo_nowcast.errors import interrupt_on_stop_signals
from hpo_nowcast.paths import located
from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.attrs import CHECKPOINT, EPOCHS, RUNG, SKIPPED
from hpo_nowcast.study.front import loss, pareto_front
from hpo_nowcast.study.objective import TrialDiverged, run_trial
from hpo_nowcast.study.plan import StudyPlan, connect_study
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
    context = multiprocessing.get_context("spawn")
    workers = [
        context.Process(target=_worker, args=(plan, data, share, timeout, index, callbacks, total))
        for index, share in enumerate(shares)
    ]
    for worker in workers:
        worker.start()
    try:
        for worker in workers:
            worker.join()
    except BaseException:  # Ctrl-C or `kill PID` here: the workers stop too, not train on
        stop_workers(workers)
        raise
    failed = [w.exitcode for w in workers if w.exitcode != 0]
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


def stop_workers(workers: list, grace_s: float = 3.0, wait_s: float = 60.0) -> None:
    """Stop the study's workers once their parent is interrupted. A Ctrl-C reached them too:
    ``grace_s`` lets them end their trials as interrupted. Those still running (the parent
    alone got `kill PID`) get SIGINT, which does the same; any not ended ``wait_s`` later is
    terminated, its trial then failed as stale by the next run."""
    deadline = time.monotonic() + grace_s
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
    for worker in workers:
        if worker.is_alive():
            os.kill(worker.pid, signal.SIGINT)
    deadline = time.monotonic() + wait_s
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
        if worker.is_alive():
            worker.terminate()
            worker.join()


def setup_worker() -> None:
    """A spawned training worker: one torch thread, gone with its parent, interrupted by
    SIGINT and SIGTERM alike (a scheduler stops a job's whole process group with SIGTERM;
    Lightning's own SIGTERM handler would only end the training at the epoch's end, and
    calls ours too), Lightning quiet."""
    exit_with_parent()
    interrupt_on_stop_signals()  # stop_workers interrupts with SIGINT
    torch.set_num_threads(1)
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")  # a fresh (spawned) process: the CLI's filters are gone


def exit_with_parent(every_s: float = 1.0) -> None:
    """End this worker process as soon as the process that started it is gone (killed, say,
    with SIGTERM, which runs no clean-up): an orphan would train on unseen. Its running trial
    is then failed as stale by the next run, and run again."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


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
    done.sort(key=loss)
    for trial in done[keep:] if not kept else [t for t in done if t.number not in kept]:
        path = trial.user_attrs.get(CHECKPOINT)
        if path:
            located(path, store.root).unlink(missing_ok=True)
            store.drop(located(path, store.root))
