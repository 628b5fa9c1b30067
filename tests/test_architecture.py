"""The layer order of DESIGN.md as a tested contract: the import graph of gsffkit (imports inside
functions included) has no cycle, no module imports a layer above its own, and the engine never
imports io.

    core -> io -> priors -> engine -> eval -> export -> pipeline -> batch -> cli

core is the shared leaf modules (errors, structures, geometry, config, workspace, run layout,
frame views, ...). An edge is what an import statement names: ``from a.b import c`` is an edge
to module ``a.b.c`` when that is a module, else to ``a.b``; the implicit import of a parent
package's ``__init__`` does not count (a package re-exporting its submodules is not a cycle).
A string constant that is exactly a module's name counts as an import of it too: that is how
registries import lazily (``importlib.import_module(PROVIDERS[name])``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS = ("core", "io", "priors", "engine", "eval", "export", "pipeline", "batch", "cli")
"""Lowest first: a module may import its own layer and the ones before it."""

_LAYER_OF_PACKAGE = {"io": "io", "priors": "priors", "engine": "engine", "eval": "eval", "export": "export",
                     "cli": "cli", "pipeline": "pipeline", "system": "pipeline",
                     "query": "pipeline", "batch": "batch"}

FORBIDDEN = (("engine", "io"),)
"""(importer layer, imported layer) pairs that the order alone would allow."""


def layer_of(module: str) -> str:
    parts = module.split(".")
    return _LAYER_OF_PACKAGE.get(parts[1], "core") if len(parts) > 1 else "core"


def package_modules(root: Path = ROOT) -> dict[str, Path]:
    """Module name -> source file for gsffkit/ and the CLI (packaged as gsffkit.cli from cli/)."""
    mods = {}
    for base, prefix in ((root / "gsffkit", ("gsffkit",)), (root / "cli", ("gsffkit", "cli"))):
        for path in base.rglob("*.py"):
            parts = prefix + path.relative_to(base).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def imports_of(module: str, source: str, known: set[str], is_package: bool = False) -> set[str]:
    """The gsffkit modules that ``source`` (the text of ``module``) imports, anywhere in it."""
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in known:
            names = [node.value]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known]
            names = subs if len(subs) == len(node.names) else [target, *subs]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = package_modules(root)
    known = set(mods)
    return {m: imports_of(m, p.read_text(encoding="utf-8"), known, p.name == "__init__.py") for m, p in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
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
                        out.append(sorted(comp))
    return out


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for mod, targets in sorted(graph.items()):
        here = layer_of(mod)
        for t in sorted(targets):
            there = layer_of(t)
            if LAYERS.index(there) > LAYERS.index(here):
                bad.append(f"{mod} ({here}) imports {t} ({there}), a layer above")
            elif (here, there) in FORBIDDEN:
                bad.append(f"{mod} ({here}) imports {t} ({there}), which is forbidden")
    return bad


# ----------------------------------------------------------------------------- the package
def test_the_package_has_no_import_cycle():
    assert cycles(import_graph()) == []


def test_no_module_imports_a_layer_above_its_own():
    assert layer_violations(import_graph()) == []


def test_every_stage_package_is_assigned_a_layer():
    stages = {p.name for p in (ROOT / "gsffkit").iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert stages <= set(_LAYER_OF_PACKAGE), stages - set(_LAYER_OF_PACKAGE)


# ----------------------------------------------------------------------------- the checker
def _graph(sources: dict[str, str]) -> dict[str, set[str]]:
    known = set(sources)
    return {m: imports_of(m, s, known) for m, s in sources.items()}


def test_checker_finds_a_cycle_hidden_in_a_function():
    g = _graph({
        "gsffkit.engine.a": "from gsffkit.engine import b\n",
        "gsffkit.engine.b": "def f():\n    from gsffkit.engine.a import x\n",
        "gsffkit.engine.c": "import gsffkit.engine.a\n",
    })
    assert cycles(g) == [["gsffkit.engine.a", "gsffkit.engine.b"]]


def test_checker_finds_upward_and_forbidden_imports():
    g = _graph({
        "gsffkit.io.reader": "def f():\n    from gsffkit.engine.slam import run_slam\n",
        "gsffkit.engine.slam": "from gsffkit.io.store import SequenceStore\n",
        "gsffkit.io.store": "from gsffkit.errors import StoreError\n",
        "gsffkit.errors": "",
    })
    assert layer_violations(g) == [
        "gsffkit.engine.slam (engine) imports gsffkit.io.store (io), which is forbidden",
        "gsffkit.io.reader (io) imports gsffkit.engine.slam (engine), a layer above",
    ]


@pytest.mark.parametrize("source,expected", [
    ("from . import b\n", {"gsffkit.engine.b"}),  # relative, a submodule
    ("from .b import thing\n", {"gsffkit.engine.b"}),
    ("from gsffkit.engine import b, thing\n", {"gsffkit.engine", "gsffkit.engine.b"}),  # a name of the package too
    ("import numpy\n", set()),
    ("import importlib\nM = {'x': 'gsffkit.engine.b'}\nimportlib.import_module(M['x'])\n", {"gsffkit.engine.b"}),
])
def test_checker_resolves_import_forms(source, expected):
    known = {"gsffkit.engine", "gsffkit.engine.a", "gsffkit.engine.b"}
    assert imports_of("gsffkit.engine.a", source, known) == expected
