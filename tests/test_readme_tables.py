"""The README's measured tables are the files the benchmarks and commands wrote, not retyped."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _generator():
    spec = importlib.util.spec_from_file_location(
        "readme_tables", ROOT / "benchmarks" / "readme_tables.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_and_docs_tables_equal_their_files():
    generator = _generator()
    texts = {page.name: page.read_text() for page in generator.pages()}
    assert "measured.md" in texts and any(generator.BLOCK.search(t) for t in texts.values())
    for name, text in texts.items():
        assert generator.render(text) == text, f"{name}: run python benchmarks/readme_tables.py"


def test_the_readme_is_a_quick_start_and_links_every_docs_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 220
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name}" in text, f"the README does not link docs/{page.name}"


def test_a_csv_becomes_a_markdown_table_with_its_cells_as_written(tmp_path):
    generator = _generator()
    (tmp_path / "t.csv").write_text("a,b\n0.0100,x y\n")
    text = "before\n<!-- table: t.csv -->\nold\n<!-- end table -->\nafter\n"
    assert generator.render(text, tmp_path) == (
        "before\n<!-- table: t.csv -->\n| a | b |\n|---|---|\n| 0.0100 | x y |\n"
        "<!-- end table -->\nafter\n"
    )


def test_the_surrogates_parameters_table_is_the_codes():
    from hpo_nowcast.data.seakeeping import Hull, parameter_table

    table = parameter_table()
    row = table[table.parameter == "gm_m"].iloc[0]
    assert row.value == Hull().gm_m and row.note == "H"  # the value and its source, from code
    assert "code:surrogate-parameters" in (ROOT / "docs" / "data.md").read_text()


def test_the_readme_shows_each_horizons_reproduction_from_its_committed_file():
    text = (ROOT / "README.md").read_text()
    for horizon in ("3.5", "20"):
        marker = f"<!-- table: benchmarks/results/reproduce-{horizon}/cells.csv -->"
        assert marker in text, f"the README does not show reproduce-{horizon}/cells.csv"
        assert (ROOT / "benchmarks" / "results" / f"reproduce-{horizon}" / "cells.csv").is_file()


def test_every_prose_figure_that_names_its_file_agrees_with_it():
    generator = _generator()
    texts = {page.name: page.read_text() for page in generator.pages()}
    assert sum(len(generator.FIGURE.findall(t)) for t in texts.values()) >= 10
    for name, text in texts.items():
        assert generator.figure_errors(text) == [], name


def test_a_prose_figure_is_its_files_cell_as_rounded_in_the_prose(tmp_path):
    generator = _generator()
    (tmp_path / "t.csv").write_text(
        'variable,ratio,seeds\nwave,1.0019,"0.888 (0.874 to 0.910)"\nmean,0.6486,x\n'
    )
    (tmp_path / "t.json").write_text('{"a": {"b": [0.25, 12.5]}}')

    def errors(prose: str) -> list[str]:
        return generator.figure_errors(prose, tmp_path)

    assert errors("0.65<!-- figure: t.csv row=mean col=ratio -->") == []
    assert errors("0.6486<!-- figure: t.csv row=mean col=ratio -->") == []
    assert errors("64.9 %<!-- figure: t.csv row=mean col=ratio scale=100 -->") == []
    assert errors("at most 1.002<!-- figure: t.csv variable!=mean col=ratio agg=max -->") == []
    assert errors("0.874<!-- figure: t.csv row=wave col=seeds part=1 -->") == []
    assert errors("12.5 s<!-- figure: t.json key=a.b.1 -->") == []
    assert errors("0.67<!-- figure: t.csv row=mean col=ratio -->") == [
        "0.67: t.csv row=mean col=ratio: the file says 0.6486"
    ]
    assert errors("1.003<!-- figure: t.csv variable!=mean col=ratio agg=max -->") != []
    assert "2 rows match" in errors("1<!-- figure: t.csv col=ratio -->")[0]
    assert "no column" in errors("1<!-- figure: t.csv row=wave col=gain -->")[0]
    assert "no such file" in errors("1<!-- figure: u.csv row=wave col=ratio -->")[0]
    (tmp_path / "c.csv").write_text("budgets,spearman\nquick -> mid,0.627\n")
    assert errors('0.63<!-- figure: c.csv budgets="quick -> mid" col=spearman -->') == []
    assert errors('0.73<!-- figure: c.csv budgets="quick -> mid" col=spearman -->') != []
