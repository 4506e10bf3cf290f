"""The one exception family the command line turns into a one-line message."""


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
