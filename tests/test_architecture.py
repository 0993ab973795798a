"""The house stays drawn: no import cycle between modules, and no import from a lower layer of
docs/ARCHITECTURE.md to a higher one.

Every ``import handuq...`` counts, also one inside a function: a lazy import hides a cycle
from the interpreter, not from the design. The graph is read from the source with :mod:`ast`,
so nothing is imported to build it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# docs/ARCHITECTURE.md's layers, top to bottom: a unit (a top-level module or subpackage of
# handuq) imports only units of the layers below its own.
LAYERS: tuple[frozenset[str], ...] = tuple(
    frozenset(layer.split())
    for layer in (
        "cli",
        "commands __init__",
        "demo",
        "training",
        "inference",
        "models",
        "data evaluation uncertainty temporal",
        "hand weights geometry",
        "safe_load",
        "fileio signals",
        "errors topology compiled registry lazy",
    )
)


def module_name(path: Path, src: Path = SRC) -> str:
    parts = path.relative_to(src).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """``{module: {handuq modules it imports}}`` for every module under ``src/handuq``.

    ``from handuq.pkg import name`` points at ``handuq.pkg.name`` when that is a module, else
    at ``handuq.pkg``.
    """
    files = {module_name(path, src): path for path in (src / "handuq").rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        targets: set[str] = set()
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    base = f"{anchor}.{base}" if base else anchor
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.add(sub if sub in files else base)
        graph[module] = {t for t in targets if t in files and t != module}
    return graph


def unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def layer_of(name: str) -> int:
    for index, layer in enumerate(LAYERS):
        if name in layer:
            return index
    raise KeyError(name)


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    found = []
    for module, targets in sorted(graph.items()):
        for target in sorted(targets):
            a, b = unit(module), unit(target)
            if a != b and layer_of(b) <= layer_of(a):
                found.append(f"{module} -> {target}")
    return found


GRAPH = import_graph()


def test_every_unit_has_a_layer():
    units = {unit(module) for module in GRAPH}
    unplaced = sorted(u for u in units if not any(u in layer for layer in LAYERS))
    assert not unplaced, f"units missing from LAYERS (and docs/ARCHITECTURE.md): {unplaced}"


def test_no_import_cycle():
    assert find_cycles(GRAPH) == []


def test_no_upward_or_sideways_import():
    assert upward_imports(GRAPH) == []


@pytest.mark.parametrize(
    "files, expected",
    [
        ({"a.py": "import handuq.b\n", "b.py": "def f():\n    from handuq import a\n"}, 1),
        ({"a.py": "from handuq.b import x\n", "b.py": "x = 1\n"}, 0),
        ({"p/__init__.py": "", "p/m.py": "from . import n\n", "p/n.py": "from .m import y\n"}, 1),
    ],
)
def test_cycle_finder_sees_lazy_and_relative_imports(tmp_path, files, expected):
    for name, text in files.items():
        path = tmp_path / "handuq" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (tmp_path / "handuq" / "__init__.py").write_text("")
    assert len(find_cycles(import_graph(tmp_path))) == expected


def test_layer_rule_sees_an_upward_import():
    graph = {"handuq.errors": {"handuq.models.hamer"}, "handuq.models.hamer": set()}
    assert upward_imports(graph) == ["handuq.errors -> handuq.models.hamer"]


# top-level test files that are about the whole package rather than one module of it
WHOLE_PACKAGE_TESTS = {"architecture", "cli_inputs", "cli_reliability", "packaging", "readme"}


def test_the_tests_mirror_the_code():
    """``tests/PKG/test_*.py`` for a package ``handuq.PKG``; ``tests/test_NAME.py`` for a
    top-level module ``handuq.NAME`` or the whole package."""
    tests = Path(__file__).resolve().parent
    package = SRC / "handuq"
    for path in tests.rglob("test_*.py"):
        folder = path.parent.relative_to(tests)
        if folder.parts:
            assert (package / folder).is_dir(), f"{path}: no package for {folder}"
        else:
            name = path.stem.removeprefix("test_")
            assert (package / f"{name}.py").is_file() or name in WHOLE_PACKAGE_TESTS, path
