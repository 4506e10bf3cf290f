"""The one exception family the command line turns into a one-line message, and the stop
signals it turns into an interruption."""

import signal
import threading


class NowcastError(Exception):
    """A problem with the user's input (a config, a record, a checkpoint), not a bug.

    The message names the file, the key or column and, where it applies, the row, so that
    the command line can print it as one line and exit non-zero without a traceback.
    """


class ConfigError(NowcastError):
    """A configuration file or value that cannot be used."""


class RecordError(NowcastError):
    """A record (CSV or Parquet run) that cannot be used."""


class CheckpointError(NowcastError):
    """A checkpoint file that is missing, foreign, tampered with or of an unknown version."""


def storage_lost(error: BaseException) -> str | None:
    """The one line for a study storage lost in mid-run (a database server restarted or
    gone: SQLAlchemy's OperationalError); None for any other error."""
    if type(error).__name__ != "OperationalError" or "sqlalchemy" not in type(error).__module__:
        return None
    first = str(getattr(error, "orig", error)).splitlines()[0]
    return f"lost the study storage ({first}); run the same command again to resume"


def interrupt_on_stop_signals() -> None:
    """Make ``kill PID`` (SIGTERM) and SIGINT stop this process as Ctrl-C does, with its
    clean-up run: a reproduction then records the seconds its call spent, and the same command
    resumes. SIGINT is restored even where a shell started the process in the background with
    SIGINT ignored; only SIGKILL still ends it with no clean-up."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():
        return  # only the main thread may set handlers (main() called from a worker thread)
    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
