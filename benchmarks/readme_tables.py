"""Put the measured tables into the README from the files the benchmarks and commands wrote.

The README marks each included table with a pair of comments::

    <!-- table: benchmarks/results/resampling-50hz.csv -->
    ... (generated: the file as a Markdown table) ...
    <!-- end table -->

A ``.md`` file is included as it is; a ``.csv`` file becomes a Markdown table with its cells
exactly as written. ``tests/test_readme_tables.py`` checks that the README agrees with the
files, so a figure is never retyped by hand.

    python benchmarks/readme_tables.py          # rewrite README.md's tables
    python benchmarks/readme_tables.py --check  # exit 1 where the README is stale
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- table: (?P<path>\S+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def markdown_of(path: Path) -> str:
    """The file as the README shows it."""
    if path.suffix == ".md":
        return path.read_text().strip() + "\n"
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def render(text: str, root: Path = ROOT) -> str:
    """``text`` with every marked table replaced by its file's current content."""

    def replace(match: re.Match) -> str:
        path = root / match["path"]
        if not path.is_file():
            raise FileNotFoundError(f"README table {match['path']}: no such file")
        return match.group(1) + markdown_of(path) + match.group(4)

    return BLOCK.sub(replace, text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 if stale")
    parser.add_argument("--readme", default=str(ROOT / "README.md"))
    args = parser.parse_args()
    readme = Path(args.readme)
    text = readme.read_text()
    fresh = render(text)
    if args.check:
        if fresh != text:
            print(f"{readme}: tables differ from benchmarks/results; run {sys.argv[0]}")
            return 1
        return 0
    readme.write_text(fresh)
    print(f"{readme}: {len(BLOCK.findall(text))} tables from their files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
