"""The package imports only downward (docs/design.md, "Layering"), and no module imports itself back.

Every import counts, including those inside functions (a lazy import is still a dependency: it only
moves the failure to run time). The graph is read from the source with `ast`, so nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from pow3rmap.testing import REPO

PACKAGE = REPO / "pow3rmap"

# Modules at the bottom of the package: they import only each other.
BASE = {"<root>", "errors", "config", "device", "frames", "timing", "types", "outputs", "version"}
# The root package re-exports the public API (``pow3rmap.Mapper``, imported on first use); no module imports the
# root back (`test_nothing_imports_the_root_package`), so this edge closes no cycle.
ROOT_EXPORTS = {"api"}
# What each layer may import besides BASE and itself (geometry is the lowest layer).
ALLOWED = {
    "geometry": set(),
    "io": {"geometry"},
    "models": {"geometry", "io"},
    "mapping": {"geometry", "io"},  # not models: the map holds pointmaps, whoever predicted them
    "retrieval": {"geometry", "io", "models"},
    "tracking": {"geometry", "io", "models", "mapping", "retrieval"},  # not backend, not eval
    "backend": {"geometry", "io", "models", "mapping", "retrieval", "tracking"},
    "eval": {"geometry", "io"},  # not runner: panels run `pow3rmap run` as a subprocess
    "viewer": {"geometry", "io", "mapping"},
}
# pipeline, runner, cli, tools, testing and __main__ sit on top and may import any layer.


def module_graph(package: Path) -> dict[str, set[str]]:
    """{module: modules it imports} over the package's .py files (names relative to the package)."""
    modules = {}
    for path in package.rglob("*.py"):
        parts = list(path.relative_to(package).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    top = package.name
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        here = name.split(".") if name else []
        if path.name != "__init__.py":
            here = here[:-1]  # the package the module is in
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[: len(here) - (node.level - 1)] if node.level > 1 else here
                    prefix = ".".join([top, *base, *([node.module] if node.module else [])])
                else:
                    prefix = node.module or ""
                targets = [f"{prefix}.{a.name}" for a in node.names] + [prefix]
            for target in targets:
                if target != top and not target.startswith(top + "."):
                    continue
                rel = target[len(top) + 1:] if target != top else ""
                while rel not in modules and "." in rel:
                    rel = rel.rsplit(".", 1)[0]
                if rel in modules and rel != name:
                    graph[name].add(rel)
    return graph


def layer(module: str) -> str:
    return module.split(".")[0] if module else "<root>"


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]; counter[0] += 1; stack.append(root); on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]; counter[0] += 1; stack.append(w); on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop(); on_stack.discard(w); component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return out


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Imports that go up (or sideways) between layers."""
    bad = []
    for module, imports in sorted(graph.items()):
        src = layer(module)
        for target in sorted(imports):
            dst = layer(target)
            if dst == src or dst in BASE or (module == "" and target in ROOT_EXPORTS):
                continue
            if src in BASE or (src in ALLOWED and dst not in ALLOWED[src]):
                bad.append(f"{module or '<root>'} imports {target}")
    return bad


@pytest.fixture(scope="module")
def graph():
    return module_graph(PACKAGE)


def test_the_package_has_no_import_cycle(graph):
    assert cycles(graph) == []


def test_every_layer_imports_only_downward(graph):
    assert violations(graph) == []


def test_nothing_imports_the_root_package(graph):
    assert [m for m, imports in sorted(graph.items()) if "" in imports] == []


def test_the_graph_sees_lazy_and_relative_imports(graph):
    # Known edges of each kind: a relative import at module level, one inside a function, and `from . import`.
    assert "geometry.lie" in graph["tracking.sim3_solver"]
    assert "pipeline" in graph["runner"]  # imported inside run_sequence's helper
    assert "backend.edges" in graph["backend.backend"]


def test_the_checks_catch_an_upward_import_and_a_cycle(tmp_path):
    pkg = tmp_path / "pow3rmap"
    for sub in ("geometry", "tracking", "backend"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "geometry" / "lie.py").write_text("def f():\n    from ..tracking import icp\n")
    (pkg / "tracking" / "icp.py").write_text("from ..backend.edges import X\n")
    (pkg / "backend" / "edges.py").write_text("from pow3rmap.tracking.icp import Y\n")
    g = module_graph(pkg)
    # `from ..tracking import icp` runs tracking/__init__.py too: both are dependencies.
    assert violations(g) == ["geometry.lie imports tracking", "geometry.lie imports tracking.icp",
                             "tracking.icp imports backend.edges"]
    assert cycles(g) == [["backend.edges", "tracking.icp"]]
