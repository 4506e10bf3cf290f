"""The code stays small: the CLI only parses and prints, and no function grows past 80 lines."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "hpo_nowcast"
#: Numerical kernels that may be long, with the reason in their docstrings.
KERNELS = {("seakeeping.py", "simulate_run")}


def test_the_cli_is_under_450_lines():
    assert len((PACKAGE / "cli.py").read_text().splitlines()) < 450


def test_no_function_outside_the_kernels_is_over_80_lines():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > 80 and (path.name, node.name) not in KERNELS:
                    long.append(f"{path.name}:{node.name} ({lines} lines)")
    assert not long, long


def test_calls_of_more_than_three_arguments_pass_them_by_keyword():
    trees = {path.name: ast.parse(path.read_text()) for path in sorted(PACKAGE.rglob("*.py"))}
    functions = {
        node.name
        for tree in trees.values()
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef)
    } - {"_add", "command"}  # the parser's option lists: one spec per argument
    positional = [
        f"{name}:{node.lineno}"
        for name, tree in trees.items()
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and getattr(node.func, "id", getattr(node.func, "attr", None)) in functions
        and len(node.args) > 3
    ]
    assert not positional, positional
