"""The import graph of ``wme`` (issue 15, item 2): no cycles between modules, and the one-way layering of
docs/architecture.md.

Every module under src/wme is parsed with ``ast`` (nothing is imported); an edge A -> B is an import of
wme-internal module B anywhere in A (module level or inside a function), with relative imports
resolved and ``from wme.x import y`` taken as an import of the submodule ``wme.x.y`` when there is one
(else of the package ``wme.x``, whose ``__init__`` re-exports ``y``). Imports under
``if TYPE_CHECKING:`` never run and are left out. The imports inside ``wme/__init__.py``'s module
``__getattr__`` are lazy exports (``wme.evaluate_policy``, ...): they are not edges of ``wme``, and
:func:`test_lazy_exports_resolve_and_import_wme_stays_light` checks that each of them resolves.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((SRC / "wme").rglob("*.py"))}


MODULES = _modules()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST, lazy_getattr: bool, type_checking: bool = False):
    """The Import / ImportFrom nodes of ``tree`` (any depth), without ``if TYPE_CHECKING:`` bodies (with
    them when ``type_checking``) and, with ``lazy_getattr``, without the body of a module-level
    ``__getattr__``."""
    stack = list(ast.iter_child_nodes(tree))
    if lazy_getattr:
        stack = [n for n in stack if not (isinstance(n, ast.FunctionDef) and n.name == "__getattr__")]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and _is_type_checking(node.test) and not type_checking:
            stack.extend(node.orelse)
        else:
            stack.extend(ast.iter_child_nodes(node))


def _package_of(module: str) -> str:
    """The package a module's relative imports start from (a package's own name for its __init__)."""
    return module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]


def _with_packages(module: str, target: str) -> set[str]:
    """``target`` and the packages above it that importing it runs, less ``module``'s own packages
    (those are initialised, or being initialised, whenever ``module`` runs)."""
    out, name = set(), target
    while name:
        if not module.startswith(name + "."):
            out.add(name)
        name = name.rpartition(".")[0]
    return out


def _targets(module: str, node) -> set[str]:
    """wme modules imported by one import statement of ``module``: ``import P.m`` imports P.m and
    the packages P; ``from P import y`` imports the submodule P.y (and P) when there is one, else P,
    whose ``__init__`` must bind ``y`` (a re-export), even when ``module`` is inside P."""
    if isinstance(node, ast.Import):
        pairs = [(a.name, None) for a in node.names]
    else:
        if node.level:
            base = _package_of(module).split(".")
            base = base[: len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        pairs = [(prefix, a.name) for a in node.names]
    out = set()
    for name, attr in pairs:
        if name != "wme" and not name.startswith("wme."):
            continue
        while name not in MODULES:  # ``import wme.x.Y`` of a non-module: its package
            name = name.rpartition(".")[0]
        if attr is not None and f"{name}.{attr}" in MODULES:
            out |= _with_packages(module, f"{name}.{attr}")
        else:
            out |= _with_packages(module, name)
            if attr is not None:
                out.add(name)
    out.discard(module)
    return out


def import_graph(type_checking: bool = False) -> dict[str, dict[str, int]]:
    """module -> {imported wme module: line of the first such import} (with ``type_checking``, also the
    imports under ``if TYPE_CHECKING:``, which a type checker and the API reference's resolver follow)."""
    graph = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges: dict[str, int] = {}
        for node in _import_nodes(tree, lazy_getattr=(module == "wme"), type_checking=type_checking):
            for t in _targets(module, node):
                edges[t] = min(edges.get(t, node.lineno), node.lineno)
        graph[module] = edges
    return graph


GRAPH = import_graph()


def _cycles(graph) -> list[list[str]]:
    """One cycle (as a path m0 -> m1 -> ... -> m0) per strongly connected component of size > 1 (Tarjan)."""
    index, low, on_stack, stack, comps = {}, {}, set(), [], []

    def visit(v):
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
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    cycles = []
    for comp in comps:
        start = min(comp)
        # shortest path back to ``start`` inside the component (breadth-first)
        prev, frontier, found = {start: None}, [start], None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w not in comp:
                        continue
                    if w == start:
                        found = v
                        break
                    if w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path, v = [], found
        while v is not None:
            path.append(v)
            v = prev[v]
        cycles.append(path[::-1] + [start])
    return cycles


def _fmt_path(path: list[str]) -> str:
    steps = [f"{a} (line {GRAPH[a][b]}) -> {b}" for a, b in zip(path, path[1:])]
    return "\n    ".join(steps)


def test_graph_is_parsed_and_resolved():
    """The parser sees the imports it must see (guards against a graph that is vacuously acyclic)."""
    assert len(MODULES) > 50
    assert "wme.data" in GRAPH["wme.api"]
    assert "wme.policy_checks" in GRAPH["wme.api"]
    assert "wme.agents.sac" in GRAPH["wme.api"]  # function-level import
    assert "wme.data.dataset" in GRAPH["wme.data"]  # package re-export
    assert GRAPH["wme"] == {}  # only lazy exports


def test_relative_imports_and_submodules_resolve():
    node = ast.parse("from . import dataset\nfrom .names import KINDS\nfrom .. import rundir\n").body
    assert _targets("wme.data.cache", node[0]) == {"wme.data.dataset"}
    assert _targets("wme.data.cache", node[1]) == {"wme.data.names"}
    assert _targets("wme.data.cache", node[2]) == {"wme.rundir"}
    assert _targets("wme.data", node[1]) == {"wme.data.names"}  # an __init__'s package is itself
    node = ast.parse("from wme import models\nfrom wme.models import EnsembleConfig\nimport wme.models.fit\n"
                     "import numpy\n").body
    assert _targets("wme.api", node[0]) == {"wme.models"}
    assert _targets("wme.api", node[1]) == {"wme.models"}
    assert _targets("wme.api", node[2]) == {"wme.models.fit", "wme.models"}  # the package's __init__ runs
    assert _targets("wme.api", node[3]) == set()
    # inside the package: its own __init__ is no new import for a submodule, but it is for a re-exported name
    assert _targets("wme.models.fit", ast.parse("from wme.models import ensemble").body[0]) == {"wme.models.ensemble"}
    assert _targets("wme.models.fit", ast.parse("from wme.models import EnsembleConfig").body[0]) == {"wme.models"}
    assert _targets("wme.models.fit", ast.parse("from . import EnsembleConfig").body[0]) == {"wme.models"}


def test_cycle_finder_reports_the_path():
    g = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}
    assert _cycles(g) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_cycles():
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles between wme modules:\n  " + "\n  ".join(_fmt_path(c) for c in cycles)


def test_no_import_cycles_counting_type_checking_imports():
    """A cycle closed only by an ``if TYPE_CHECKING:`` import is still a circle of the design (the two modules
    know each other); none is allowed either."""
    graph = import_graph(type_checking=True)
    assert _cycles(graph) == [], _cycles(graph)


def test_type_checking_imports_are_seen():
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from wme import models\n")
    assert [n.module for n in _import_nodes(tree, False)] == ["typing"]
    assert sorted(n.module for n in _import_nodes(tree, False, type_checking=True)) == ["typing", "wme"]


def _in(module: str, layer: str) -> bool:
    if layer.endswith("*"):
        return module.startswith(layer[:-1])
    return module == layer or module.startswith(layer + ".")


CLI = "wme.cli*"
LAYERING = [
    ("wme.data", ["wme.agents", "wme.datasets", "wme.algorithms", "wme.bench", CLI]),
    ("wme.models", ["wme.algorithms", "wme.bench", CLI, "wme.agents"]),
    ("wme.ratio", ["wme.algorithms", "wme.bench", CLI, "wme.agents"]),
    ("wme.algorithms", ["wme.bench", CLI]),
]
"""(layer, layers it must not import): docs/architecture.md, imports go one way, upwards never."""


@pytest.mark.parametrize("layer,forbidden", LAYERING, ids=[lay for lay, _ in LAYERING])
def test_layering(layer, forbidden):
    bad = [f"{m} (line {line}) imports {t}" for m in sorted(GRAPH) if _in(m, layer)
           for t, line in sorted(GRAPH[m].items()) if any(_in(t, f) for f in forbidden)]
    assert not bad, f"{layer} must not import {', '.join(forbidden)}:\n  " + "\n  ".join(bad)


def test_only_the_cli_imports_the_cli():
    bad = [f"{m} (line {line}) imports {t}" for m in sorted(GRAPH) if not _in(m, CLI)
           for t, line in sorted(GRAPH[m].items()) if _in(t, CLI)]
    assert not bad, "only wme.cli* may import wme.cli*:\n  " + "\n  ".join(bad)


def lazy_exports() -> list[str]:
    """The names ``wme/__init__.py``'s ``__getattr__`` answers (the strings it compares ``name`` with)."""
    tree = ast.parse(MODULES["wme"].read_text())
    names = []
    for fn in tree.body:
        if isinstance(fn, ast.FunctionDef) and fn.name == "__getattr__":
            for node in ast.walk(fn):
                if isinstance(node, ast.Compare):
                    for c in node.comparators:
                        elts = c.elts if isinstance(c, (ast.Tuple, ast.List, ast.Set)) else [c]
                        names += [e.value for e in elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
    return names


def test_lazy_exports_resolve_and_import_wme_stays_light():
    names = lazy_exports()
    assert "evaluate_policy" in names
    code = ("import sys, wme\n"
            "heavy = sorted(m for m in ('jax', 'numpy', 'flax', 'gymnasium') if m in sys.modules)\n"
            "assert not heavy, f'import wme loaded {heavy}'\n"
            f"for n in {names!r}:\n"
            "    getattr(wme, n)\n"
            "try:\n"
            "    wme.no_such_name\n"
            "except AttributeError:\n"
            "    pass\n"
            "else:\n"
            "    raise AssertionError('wme.no_such_name resolved')\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
