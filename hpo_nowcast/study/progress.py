"""One progress channel: what worker processes (or this one) report, shown by this process.

A :class:`Channel` is a queue that spawned workers send to and a thread of this process that
hands each message to one handler: the refit's workers send each model's epoch reports and
its result (:mod:`hpo_nowcast.study.refit`); a reproduction's grid workers send a word after
each trial, and its bar moves (:mod:`hpo_nowcast.experiments.reproduce`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from hpo_nowcast.study.processes import SPAWN

_logger = logging.getLogger(__name__)


class Channel:
    """Messages from any process to ``handle``, called in this process's listening thread,
    in the order they came; a worker gets the channel pickled, with the queue alone."""

    def __init__(self, handle: Callable[[Any], None]) -> None:
        self.handle = handle
        self.queue = SPAWN.Queue()
        self._thread: threading.Thread | None = None

    def send(self, message: Any) -> None:
        self.queue.put(message)

    def __call__(self, *args) -> None:
        """An Optuna callback: after each trial, in whichever process ran it."""
        self.send("trial")

    def __getstate__(self) -> dict:
        return {"queue": self.queue, "handle": None, "_thread": None}

    def __enter__(self) -> Channel:
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.queue.put(None)  # the listener's end
        self._thread.join(timeout=5)

    def _listen(self) -> None:
        while (message := self.queue.get()) is not None:
            try:
                self.handle(message)
            except Exception as error:  # a busy storage, say: the next message tries again
                _logger.debug("progress: %s", error)
