"""The import graph of our packages: no circles, and imports point one way (DESIGN.md).

Every import statement counts, at module level or inside a function, `TYPE_CHECKING`
blocks included: a circle dodged by a late import is still a circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("linslam", "sim", "frontends")


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def _import_graph() -> dict[str, set[str]]:
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package, `level - 1` steps up
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join([*anchor, *([base] if base else [])])
                # `from a.b import c` imports the module a.b.c when there is one
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                           for a in node.names]  # fmt: skip
            for target in targets:
                while target and target not in modules:  # `import a.b.c` of a non-module
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return circles


def test_the_graph_sees_our_imports():
    graph = _import_graph()
    assert "linslam.online.backend" in graph["linslam.online.stream"]
    assert "linslam.outliers.options" in graph["linslam.outliers.paths"]
    assert "linslam.cli" in graph["sim.cli"]  # `from linslam.cli import main`


def test_there_are_no_import_circles():
    assert _circles(_import_graph()) == []


def test_a_circle_would_be_found():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_point_one_way():
    graph = _import_graph()
    for module, targets in graph.items():
        top = module.split(".")[0]
        ours = {t for t in targets if t.split(".")[0] in PACKAGES}
        if top == "linslam":  # the library imports nothing of the front-end or the harness
            assert all(t.startswith("linslam") for t in ours), (module, ours)
        elif top == "frontends":  # the front-end: linslam only
            assert all(t.split(".")[0] in ("linslam", "frontends") for t in ours), (module, ours)
        elif module.startswith("sim.world"):  # the world, robot and sensors: nothing of ours
            assert all(t.startswith("sim.world") or t == "sim.errors" for t in ours), (
                module,
                ours,
            )
