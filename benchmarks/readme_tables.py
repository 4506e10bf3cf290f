"""Put the measured tables into the README and docs/ from the files the benchmarks and
commands wrote.

The README and each page of ``docs/`` mark each included table with a pair of comments::

    <!-- table: benchmarks/results/resampling-50hz.csv -->
    ... (generated: the file as a Markdown table) ...
    <!-- end table -->

A ``.md`` file is included as it is; a ``.csv`` file becomes a Markdown table with its cells
exactly as written (a ``|`` in one escaped); ``code:NAME`` is a table the package computes
(:data:`CODE_TABLES`), such as the surrogate's parameters, which stand only in the code.
``tests/test_readme_tables.py`` checks that the README agrees with the files, so a figure is
never retyped by hand. Paths are relative to the repository's root.

    python benchmarks/readme_tables.py          # rewrite the tables of README.md and docs/
    python benchmarks/readme_tables.py --check  # exit 1 where one is stale
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- table: (?P<path>\S+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def _surrogate_parameters() -> list[list[str]]:
    from hpo_nowcast.data.seakeeping import parameter_table

    table = parameter_table()
    return [list(table.columns)] + [[str(v) for v in row] for row in table.itertuples(index=False)]


#: Tables computed by the package, by name: rows of cells, the header first.
CODE_TABLES = {"surrogate-parameters": _surrogate_parameters}


def _rows_markdown(rows: list[list[str]]) -> str:
    rows = [[cell.replace("|", "\\|") for cell in row] for row in rows]  # a "|" in a cell
    header, body = rows[0], rows[1:]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def markdown_of(path: Path) -> str:
    """The file as the README shows it."""
    if path.suffix == ".md":
        return path.read_text().strip() + "\n"
    with path.open(newline="") as handle:
        return _rows_markdown(list(csv.reader(handle)))


def render(text: str, root: Path = ROOT) -> str:
    """``text`` with every marked table replaced by its file's current content."""

    def replace(match: re.Match) -> str:
        if match["path"].startswith("code:"):
            return (
                match.group(1) + _rows_markdown(CODE_TABLES[match["path"][5:]]()) + match.group(4)
            )
        path = root / match["path"]
        if not path.is_file():
            raise FileNotFoundError(f"README table {match['path']}: no such file")
        return match.group(1) + markdown_of(path) + match.group(4)

    return BLOCK.sub(replace, text)


def pages(root: Path = ROOT) -> list[Path]:
    """The README and the docs pages, which may include tables."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 if stale")
    args = parser.parse_args()
    stale = []
    for page in pages():
        text = page.read_text()
        fresh = render(text)
        if fresh == text:
            continue
        stale.append(page)
        if not args.check:
            page.write_text(fresh)
            print(f"{page}: {len(BLOCK.findall(text))} tables from their files")
    if args.check and stale:
        print(f"{', '.join(map(str, stale))}: tables differ from their files; run {sys.argv[0]}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
