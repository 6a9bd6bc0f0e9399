"""The project's import graph: no circles, lazy imports included, and imports point one way.

Every `import` / `from ... import` statement of every module is read with `ast` (function-level
ones too, which Python would only run later and which would otherwise hide a circle). An edge
goes to the module named, or to the submodule where `from pkg import name` names one, and to
the packages above it whose `__init__` Python runs first, except the importer's own packages (a
package's `__init__` re-exporting its own modules is not a circle).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cerevla_data", "cerevla_models", "cerevla_deploy")  # in the order imports may point: right to left


def project_modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package) for every module of the three packages."""
    mods = {}
    for pkg in PACKAGES:
        for f in (root / pkg).rglob("*.py"):
            parts = list(f.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            mods[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return mods


def import_graph(mods: dict[str, tuple[Path, bool]]) -> dict[str, set[str]]:
    """Module -> the project's modules its import statements name, at any depth of the file."""

    def resolve(name: str) -> str | None:  # the longest project module that `name` lies in
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, (path, is_pkg) in mods.items():
        package = mod if is_pkg else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                named = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                named = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                continue
            targets = {t for t in map(resolve, named) if t and t != mod}
            # importing a.b.c runs a/__init__ and a/b/__init__ first: edges too, but not to the
            # importer's own packages (Python has them under way already)
            for t in list(targets):
                parts = t.split(".")
                for i in range(1, len(parts)):
                    pkg = ".".join(parts[:i])
                    if pkg in mods and not (mod == pkg or mod.startswith(pkg + ".")):
                        targets.add(pkg)
            graph[mod] |= targets
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph(project_modules())


def test_no_import_circles(graph):
    assert circles(graph) == []


def test_imports_point_one_way(graph):
    """cerevla_deploy -> cerevla_models -> cerevla_data, never back."""
    rank = {p: i for i, p in enumerate(PACKAGES)}
    back = sorted((m, t) for m, ts in graph.items() for t in ts if rank[t.split(".")[0]] > rank[m.split(".")[0]])
    assert back == []


def test_the_scan_finds_a_circle_and_a_lazy_one(tmp_path):
    """The scan itself: a circle made only of a function-level import is found, and a package
    re-exporting its own module is not one."""
    pkg = tmp_path / "cerevla_data"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from cerevla_data.sub import a\n")
    (pkg / "sub" / "__init__.py").write_text("from cerevla_data.sub.a import f\n")
    (pkg / "sub" / "a.py").write_text("from cerevla_data import b\n\ndef f():\n    return b\n")
    (pkg / "b.py").write_text("def g():\n    from .sub.a import f\n    return f\n")
    for other in PACKAGES[1:]:
        (tmp_path / other).mkdir()
    found = circles(import_graph(project_modules(tmp_path)))
    assert found == [["cerevla_data.b", "cerevla_data.sub", "cerevla_data.sub.a"]]  # sub/__init__ runs on the way
