"""Worker processes, one way: spawned, set up alike, stopped alike.

The study's workers (:mod:`hpo_nowcast.study.workers`) and the refit's
(:mod:`hpo_nowcast.study.refit`) are spawned processes (:func:`start`) that train on one torch
thread each and end with their parent (:func:`setup_worker`). Interrupted (Ctrl-C, or
``kill PID`` to the parent or its process group), the parent stops them with :func:`stop`:
SIGINT, so that each ends its training as interrupted, then termination of any still running.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable

from hpo_nowcast.errors import interrupt_on_stop_signals

SPAWN = multiprocessing.get_context("spawn")


def start(target: Callable, arguments: list[tuple]) -> list:
    """One spawned process of ``target`` per tuple of ``arguments``, started, with this
    process's settings (the surrogate's cache folder)."""
    from hpo_nowcast.data.seakeeping import cache_folder

    folder = cache_folder()
    processes = [
        SPAWN.Process(target=_run_with_settings, args=(folder, target, args)) for args in arguments
    ]
    for process in processes:
        process.start()
    return processes


def wait(processes: list) -> list[int]:
    """Wait for the processes to end and return their exit codes; interrupted here (Ctrl-C
    or ``kill PID``), stop them too (:func:`stop`) rather than let them train on."""
    try:
        for process in processes:
            process.join()
    except BaseException:
        stop(processes)
        raise
    return [process.exitcode for process in processes]


def stop(processes: list, grace_s: float = 3.0, wait_s: float = 60.0) -> None:
    """Stop worker processes once their parent is interrupted. A Ctrl-C reached them too:
    ``grace_s`` lets them end their trainings as interrupted. Those still running (the parent
    alone got `kill PID`) get SIGINT, which does the same; any not ended ``wait_s`` later is
    terminated (a study's trial is then failed as stale by the next run, and a refit's seed
    is trained again from its last save)."""
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            os.kill(process.pid, signal.SIGINT)
    deadline = time.monotonic() + wait_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.terminate()
            process.join()


def _run_with_settings(folder, target: Callable, args: tuple) -> None:
    """A spawned process's start: the parent's settings, then ``target(*args)``."""
    from hpo_nowcast.data.seakeeping import use_cache_folder

    use_cache_folder(folder)
    target(*args)


def setup_worker() -> None:
    """A spawned training worker: one torch thread, gone with its parent, interrupted by
    SIGINT and SIGTERM alike (a scheduler stops a job's whole process group with SIGTERM;
    Lightning's own SIGTERM handler would only end the training at the epoch's end, and
    calls ours too), Lightning quiet."""
    import torch

    exit_with_parent()
    interrupt_on_stop_signals()  # stop interrupts with SIGINT
    torch.set_num_threads(1)
    for noisy in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")  # a fresh (spawned) process: the CLI's filters are gone


def exit_with_parent(every_s: float = 1.0) -> None:
    """End this worker process as soon as the process that started it is gone (killed, say,
    with SIGTERM, which runs no clean-up): an orphan would train on unseen."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
