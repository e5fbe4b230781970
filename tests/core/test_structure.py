"""Sizes a reader can hold and seams a module keeps (issue 27): no function of the library longer than 80 lines
(the benchmark programs in tools/ aside), no class longer than 300, and no module importing another module's
private (underscore) name; and (issue 37) no class made of several of the project's classes, since parts are
objects given their collaborators, not mixins sharing ``self``. Read from the source with `ast`, so nothing is
imported."""

from __future__ import annotations

import ast
from pathlib import Path

from pow3rmap.testing import REPO

PACKAGE = REPO / "pow3rmap"
MAX_FUNCTION_LINES = 80
MAX_CLASS_LINES = 300


def _sources(package: Path):
    for path in sorted(package.rglob("*.py")):
        yield path.relative_to(package), ast.parse(path.read_text(encoding="utf-8"))


def too_long(package: Path) -> list[str]:
    """'path:line name (N lines)' for every function over MAX_FUNCTION_LINES (outside tools/) and every class
    over MAX_CLASS_LINES, decorators and docstrings included."""
    out = []
    for rel, tree in _sources(package):
        for node in ast.walk(tree):
            n = node.end_lineno - node.lineno + 1 if hasattr(node, "end_lineno") else 0
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and rel.parts[0] != "tools":
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
            elif isinstance(node, ast.ClassDef) and n > MAX_CLASS_LINES:
                out.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
    return out


def private_imports(package: Path) -> list[str]:
    """'path:line name' for every `from X import _name` (a module's private name used by another module)."""
    out = []
    for rel, tree in _sources(package):
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                out += [f"{rel}:{node.lineno} {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    return out


def mixed_classes(package: Path) -> list[str]:
    """'path:line name (A, B)' for every class with more than one base class defined in the package."""
    sources = list(_sources(package))
    ours = {node.name for _, tree in sources for node in ast.walk(tree) if isinstance(node, ast.ClassDef)}
    out = []
    for rel, tree in sources:
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                bases = [b.id if isinstance(b, ast.Name) else b.attr for b in node.bases
                         if isinstance(b, (ast.Name, ast.Attribute))]
                mine = [b for b in bases if b in ours]
                if len(mine) > 1:
                    out.append(f"{rel}:{node.lineno} {node.name} ({', '.join(mine)})")
    return out


def test_no_function_over_80_lines_and_no_class_over_300():
    assert too_long(PACKAGE) == []


def test_no_module_imports_a_private_name_of_another():
    assert private_imports(PACKAGE) == []


def test_no_class_is_made_of_several_of_ours():
    assert mixed_classes(PACKAGE) == []


def test_the_checks_catch_what_they_look_for(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "tools").mkdir(parents=True)
    long_body = "".join(f"    x{i} = {i}\n" for i in range(80))
    (pkg / "a.py").write_text("from .b import _hidden, shown\n\ndef long():\n" + long_body
                              + "\ndef short():\n    return 1\n")
    (pkg / "tools" / "bench.py").write_text("def long_benchmark():\n" + long_body)  # tools are exempt
    (pkg / "c.py").write_text("class Big:\n" + "".join(f"    def m{i}(self):\n        return {i}\n" for i in range(150)))
    assert too_long(pkg) == ["a.py:3 long (81 lines)", "c.py:1 Big (301 lines)"]
    assert private_imports(pkg) == ["a.py:1 _hidden"]
    (pkg / "d.py").write_text("import enum\n\nclass A:\n    pass\n\nclass B:\n    pass\n\n"
                              "class One(A, enum.Enum):\n    pass\n\nclass Two(A, B):\n    pass\n")
    assert mixed_classes(pkg) == ["d.py:12 Two (A, B)"]  # one of ours beside a library base is no mixture
