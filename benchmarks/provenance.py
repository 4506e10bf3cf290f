"""What a result file was computed with: the command, the commit, and the Python and package
versions, written as ``<result>-versions.json`` beside the file.

Every benchmark that writes a result calls :func:`write_versions` once, after its main file;
a shell script records what its commands wrote the same way:

    python benchmarks/provenance.py RESULT COMMAND...

The versions are those of the project's own dependencies as installed (every extra that is),
so a result can be rerun with ``constraints.txt`` or with the versions it names.
"""

from __future__ import annotations

import importlib.util
import json
import platform
import re
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Listed first: the packages the committed figures depend on most.
PACKAGES = ("hpo-nowcast", "torch", "numpy", "scipy", "optuna", "lightning", "pandas")


def _dependencies() -> list[str]:
    """The distribution names hpo-nowcast requires, its extras' included."""
    try:
        requires = metadata.requires("hpo-nowcast") or []
    except metadata.PackageNotFoundError:
        return []
    names = (re.match(r"[A-Za-z0-9._-]+", line).group(0) for line in requires)
    return sorted({n.lower() for n in names} - {"hpo-nowcast"})


def versions() -> dict[str, str]:
    """The Python and package versions a result was computed with."""
    found = {"python": platform.python_version()}
    for name in dict.fromkeys([*PACKAGES, *_dependencies()]):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name in PACKAGES:
                found[name] = "not installed"
    return found


def commit() -> str:
    """The commit of the checkout whose ``hpo_nowcast`` this Python imports, ``+changes``
    where its tracked files differ from it; ``unknown`` for an installed wheel."""
    spec = importlib.util.find_spec("hpo_nowcast")
    if spec is None or spec.origin is None:
        return "unknown"
    checkout = Path(spec.origin).resolve().parents[1]
    if not (checkout / "pyproject.toml").is_file():  # site-packages, perhaps inside a checkout
        return "unknown"
    try:
        run = {"cwd": checkout, "capture_output": True, "text": True, "check": True}
        head = subprocess.run(["git", "rev-parse", "HEAD"], **run).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "-uno"], **run).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if changed else "")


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
    result = Path(result)
    side = result.with_name(result.stem + "-versions.json")
    record = {"command": command or this_command(), **(extra or {}), "commit": commit()}
    side.parent.mkdir(parents=True, exist_ok=True)
    side.write_text(json.dumps({**record, **versions()}, indent=1) + "\n")
    return side


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python benchmarks/provenance.py RESULT COMMAND...")
    print(write_versions(sys.argv[1], command=shlex.join(sys.argv[2:])))
