"""What a result file was computed with: the command, the commit, and the Python and package
versions, written as ``<result>-versions.json`` beside the file (the package's own
:func:`hpo_nowcast.paths.write_versions`, which the CLI's result-writing commands call too).

Every benchmark that writes a result calls :func:`write_versions` once, after its main file;
a shell script records what its commands wrote the same way:

    python benchmarks/provenance.py RESULT COMMAND...

The versions are those of the project's own dependencies as installed (every extra that is),
so a result can be rerun with ``constraints.txt`` or with the versions it names.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from hpo_nowcast import paths

ROOT = Path(__file__).resolve().parents[1]
versions, commit = paths.package_versions, paths.checkout_commit


def this_command() -> str:
    """The command line of this process, the script named from the checkout's root."""
    script = Path(sys.argv[0]).resolve()
    name = str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else sys.argv[0]
    return shlex.join(["python", name, *sys.argv[1:]])


def write_versions(
    result: Path | str, command: str | None = None, extra: dict | None = None
) -> Path:
    """Write ``<result stem>-versions.json`` beside ``result``; return its path.

    Args:
        result: The result file the versions describe (``summary.csv``, ``robust-map.csv``).
        command: The command that wrote it; by default this process's own.
        extra: Further facts about the run (the model it scored, counts), listed first.
    """
    return paths.write_versions(result, command or this_command(), extra)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python benchmarks/provenance.py RESULT COMMAND...")
    print(write_versions(sys.argv[1], command=shlex.join(sys.argv[2:])))
