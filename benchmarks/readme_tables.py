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

A number in prose that comes from a result file carries the cell it comes from in a comment
right after it (rendered, the comment is invisible)::

    test NRMSE 0.0287<!-- figure: benchmarks/results/final-main.csv row=mean col="refit mean" -->
    seeds 0.89<!-- figure: PATH row="mean of the variables" col=C part=0 --> on average
    at most 1.002<!-- figure: PATH variable!=mean col="ratio to linear" agg=max -->
    12.5 s<!-- figure: PATH row=paper col=wall_s --> (a unit may stand between)

The file's value, rounded as the prose writes it, must be the prose's number (``0.65``
stands for 0.6486, ``0.67`` does not). In a ``.csv``: ``row=V`` picks the rows whose first
column is V, ``COLUMN=V`` and ``COLUMN!=V`` filter on any column, ``col=`` names the cell,
``part=N`` takes the N-th number in a cell that holds several (``0.888 (0.874 to 0.910)``),
``agg=min|max|mean|count`` reduces the rows picked (without it exactly one must be picked).
In a ``.json``: ``key=a.b.c``. ``scale=100`` turns a share into a percentage. Quote values
with spaces. :func:`figure_errors` checks them; ``--check`` and the test run it.

    python benchmarks/readme_tables.py          # rewrite the tables of README.md and docs/
    python benchmarks/readme_tables.py --check  # exit 1 where a table is stale or a figure wrong
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shlex
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- table: (?P<path>\S+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)
_NUMBER = r"[-+]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:[eE][-+]?\d+)?"
#: A prose number, an optional unit, and the comment that names its file and cell.
FIGURE = re.compile(
    rf"(?P<number>{_NUMBER})(?: ?(?:%|s|ms|h|times|CPU s))?<!-- figure: (?P<spec>[^\n]*?) -->"
)
_AGGREGATES = {"min": min, "max": max, "mean": statistics.fmean, "count": len}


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


def _half_unit(number: str) -> float:
    """Half a unit of the last digit the prose writes: how far rounding can move it."""
    mantissa, _, exponent = number.lower().replace(",", "").partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exponent or 0) - decimals)


def figure_value(spec: str, root: Path = ROOT) -> float:
    """The value a figure comment's ``spec`` names (see the module's docstring)."""
    path, *terms = shlex.split(spec)
    file = root / path
    if not file.is_file():
        raise ValueError(f"no such file {path}")
    options, filters = {}, []
    for term in terms:
        name, negated, value = re.fullmatch(r"(.+?)(!?)=(.*)", term).groups()
        if name in ("col", "agg", "scale", "key", "part") and not negated:
            options[name] = value
        else:
            filters.append((name, bool(negated), value))
    if file.suffix == ".json":
        found = json.loads(file.read_text())
        for step in options["key"].split("."):
            found = found[int(step)] if isinstance(found, list) else found[step]
        values = [float(found)]
    else:
        with file.open(newline="") as handle:
            rows = list(csv.DictReader(handle))
        first = next(iter(rows[0]))
        for name, negated, value in filters:
            column = first if name == "row" else name
            if column not in rows[0]:
                raise ValueError(f"{path} has no column {column!r}")
            rows = [r for r in rows if (r[column] == value) != negated]
        if not rows:
            raise ValueError(f"{path}: no row matches")
        column = options.get("col")
        if column not in rows[0]:
            raise ValueError(f"{path} has no column {column!r}")
        cells = [re.findall(_NUMBER, r[column].replace(",", "")) for r in rows]
        if options.get("agg"):
            cells = [numbers for numbers in cells if numbers]  # an empty cell: no value
        values = [float(numbers[int(options.get("part", 0))]) for numbers in cells]
    aggregate = options.get("agg")
    if aggregate is None and len(values) != 1:
        raise ValueError(f"{path}: {len(values)} rows match, not one (filter more, or agg=)")
    value = _AGGREGATES[aggregate](values) if aggregate else values[0]
    return value * float(options.get("scale", 1))


def figure_errors(text: str, root: Path = ROOT) -> list[str]:
    """Each prose figure whose file does not say it, as ``number: spec: why``."""
    errors = []
    for match in FIGURE.finditer(text):
        number, spec = match["number"], match["spec"].strip()
        try:
            value = figure_value(spec, root)
        except (ValueError, KeyError, IndexError, AttributeError, StopIteration) as error:
            errors.append(f"{number}: {spec}: {error}")
            continue
        written = float(number.replace(",", ""))
        if not math.isclose(written, value) and abs(written - value) > _half_unit(number) * (
            1 + 1e-9
        ):
            errors.append(f"{number}: {spec}: the file says {value:.6g}")
    return errors


def pages(root: Path = ROOT) -> list[Path]:
    """The README and the docs pages, which may include tables."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 if stale")
    args = parser.parse_args()
    stale, wrong = [], []
    for page in pages():
        text = page.read_text()
        wrong += [f"{page.relative_to(ROOT)}: {error}" for error in figure_errors(text)]
        fresh = render(text)
        if fresh == text:
            continue
        stale.append(page)
        if not args.check:
            page.write_text(fresh)
            print(f"{page}: {len(BLOCK.findall(text))} tables from their files")
    print("\n".join(wrong) or "", end="\n" if wrong else "")
    if args.check and stale:
        print(f"{', '.join(map(str, stale))}: tables differ from their files; run {sys.argv[0]}")
    return 1 if wrong or (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
