"""The layout shows the architecture: stages that import only downwards, with no cycle, modules
of one job, a README that lists them all, and a repository that stops growing."""

import ast
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hpo_nowcast"
#: The stages in the order data flows; a module imports only its own stage and those before.
#: The base layer comes first (every stage may import it), the entry layer last (it may
#: import every stage).
LAYERS = (
    ("base", {"errors", "config", "paths", "metrics", "tables"}),
    ("data", None),
    ("models", None),
    ("evaluation", None),
    ("onboard", None),
    ("study", None),
    ("experiments", None),
    ("entry", {"cli", "arguments", "dashboard", "__init__"}),
)
LONG_MODULES = {"data/seakeeping.py"}  # one physical model whose docstring derives it: kept whole
MAX_LINES = 600


def modules() -> dict[str, Path]:
    """Every module of the package by dotted name below ``hpo_nowcast``."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        found[".".join(parts)] = path
    return found


def layer_of(module: str) -> int:
    top = module.split(".")[0]
    for rank, (name, members) in enumerate(LAYERS):
        if (members is None and top == name) or (members is not None and module in members):
            return rank
    raise AssertionError(f"hpo_nowcast.{module} belongs to no layer: add it to LAYERS")


def imports_of(path: Path, known: set[str]) -> dict[str, int]:
    """The package's modules that ``path`` imports, anywhere in it (functions too), with the
    line of the first import of each."""
    found: dict[str, int] = {}

    def add(name: str, line: int) -> None:
        name = name.removeprefix("hpo_nowcast").removeprefix(".")
        if name in known:
            found.setdefault(name, line)
        elif name and f"{name}.__init__" in known:
            found.setdefault(f"{name}.__init__", line)

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("hpo_nowcast."):
                    add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "hpo_nowcast" or node.module.startswith("hpo_nowcast."):
                for alias in node.names:  # ``from hpo_nowcast.study import refit``: a module
                    submodule = f"{node.module}.{alias.name}".removeprefix("hpo_nowcast.")
                    if submodule in known:
                        add(submodule, node.lineno)
                    else:
                        add(node.module, node.lineno)
    return found


def import_graph() -> dict[str, dict[str, int]]:
    found = modules()
    return {name: imports_of(path, set(found)) for name, path in found.items()}


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph[node]:
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                other = stack.pop()
                on_stack.discard(other)
                component.append(other)
                if other == node:
                    break
            if len(component) > 1 or node in graph[node]:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def test_imports_only_go_down_the_stages():
    upward = []
    for module, imported in import_graph().items():
        if module == "__init__":  # the lazy table of public names imports nothing itself
            continue
        for other, line in imported.items():
            if layer_of(other) > layer_of(module):
                upward.append(f"hpo_nowcast.{module}:{line} imports hpo_nowcast.{other}")
    assert not upward, "\n".join(upward)


def test_no_import_cycle_even_through_imports_inside_functions():
    assert cycles(import_graph()) == []


def test_the_direction_test_sees_an_upward_import_inside_a_function(tmp_path):
    source = tmp_path / "bad.py"
    source.write_text("def f():\n    from hpo_nowcast.study.refit import refit_study\n")
    assert imports_of(source, set(modules())) == {"study.refit": 2}
    assert cycles({"a": {"b": 1}, "b": {"a": 3}, "c": {}}) == [["a", "b"]]


def test_the_public_names_stay_importable_from_the_package():
    import hpo_nowcast

    for name in hpo_nowcast.__all__:
        assert getattr(hpo_nowcast, name) is not None


def test_no_module_is_over_600_lines():
    long = [
        f"{path.relative_to(PACKAGE)}: {lines} lines"
        for path in PACKAGE.rglob("*.py")
        if (lines := len(path.read_text().splitlines())) > MAX_LINES
        and str(path.relative_to(PACKAGE)) not in LONG_MODULES
    ]
    assert not long, long


def test_the_readme_lists_every_module():
    text = (ROOT / "README.md").read_text()
    layout = text.split("## Development", 1)[1].split("```", 2)[1]
    listed, folder = set(), ""
    for line in layout.splitlines():
        words = [w.rstrip(":;,") for w in line.split()]
        if line.startswith("  ") and not line.startswith("   "):  # an entry of hpo_nowcast/
            folder = words[0] if words[0].endswith("/") else ""
        elif not line.startswith("    "):
            continue  # the repository's other folders
        listed |= {folder + w for w in words if w.endswith(".py")}
    in_tree = {
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if path.name != "__init__.py"
    }
    assert listed == in_tree, (
        f"missing from the README: {sorted(in_tree - listed)}; "
        f"listed but gone: {sorted(listed - in_tree)}"
    )


#: What never goes into git: run state and archives (a result is a small table or figure).
NEVER_TRACKED = (
    ".tar",
    ".tar.gz",
    ".tgz",
    ".zip",
    ".gz",
    ".xz",
    ".bz2",
    ".7z",
    ".db",
    ".sqlite",
    ".sqlite3",
    ".ckpt",
    ".pt",
    ".pth",
    ".pt2",
    ".onnx",
    ".npz",
    ".safetensors",
)
MAX_TRACKED_BYTES = 1_000_000


def tracked_files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    return [ROOT / name for name in listed.split("\0") if name]


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
def test_no_tracked_file_is_large_or_run_state():
    bad = []
    for path in tracked_files():
        if not path.is_file():  # deleted in the work tree, not yet committed
            continue
        if path.name.endswith(NEVER_TRACKED):
            bad.append(f"{path.relative_to(ROOT)}: an archive, checkpoint or database")
        elif path.stat().st_size > MAX_TRACKED_BYTES:
            bad.append(f"{path.relative_to(ROOT)}: {path.stat().st_size:,} bytes")
    assert not bad, bad


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
@pytest.mark.parametrize(
    "name",
    ["runs/a/trial-3.safetensors", "x/state.tar.gz", "studies.db", "model.onnx", "p.pt2"],
)
def test_git_ignores_run_state_and_archives(name):
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", "-q", f"benchmarks/results/{name}"], cwd=ROOT
    )
    assert ignored.returncode == 0, f"{name} is not ignored by .gitignore"


def test_only_the_entry_layer_reads_the_environment():
    """The runs root, the artifact store and the surrogate's cache reach the library as
    arguments: no module below the entry layer reads ``os.environ`` or ``getenv``."""
    entry = LAYERS[-1][1]
    readers = []
    for name, path in modules().items():
        if name in entry:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in {"environ", "getenv", "environb"}:
                readers.append(f"{name}:{node.lineno}")
            elif isinstance(node, ast.ImportFrom) and node.module == "os":
                if {a.name for a in node.names} & {"environ", "getenv"}:
                    readers.append(f"{name}:{node.lineno}")
    assert not readers, f"modules outside the entry layer read the environment: {readers}"
