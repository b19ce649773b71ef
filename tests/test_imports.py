"""The import graph of visemespace: no cycles, and the layers only import downwards.

Walks every module of the three folders (``daemon``, ``drivers``, ``simulators``) with :mod:`ast`, nothing is
imported. An edge is a module-level import, including those under ``if TYPE_CHECKING:`` (a cycle that only
the type checker sees still ties the two modules together) and those in module-level ``try``/``if`` blocks.
Imports inside function or method bodies (lazy imports, e.g. the driver registry's ``importlib`` or a CLI
command importing matplotlib) are left out: they run after both modules have loaded, so they cannot form an
import-time cycle. Edges go to modules (``from .x import y`` is an edge to ``x``, or to ``x.y`` when that is
a module); a package's ``__init__`` counts as the package.

Layers, bottom up: ``drivers`` < ``simulators`` < ``daemon``. ``drivers`` imports neither of the others;
``simulators`` does not import ``daemon``.

A cycle is reported as its strongly connected component (every module that can reach every other, sorted)
with one shortest cycle through it as the example; there is no allowlist: any cycle fails.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "visemespace"
FOLDERS = ("daemon", "drivers", "simulators")
#: lower layers may not import higher ones: folder -> folders it must not import
FORBIDDEN = {"drivers": ("daemon", "simulators"), "simulators": ("daemon",)}

def module_files() -> dict[str, Path]:
    """``visemespace.x.y`` -> file, for every module under the three folders."""
    out: dict[str, Path] = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join([PACKAGE, *parts])] = path
    return out


def _module_level(body: list[ast.stmt]) -> list[ast.Import | ast.ImportFrom]:
    """Imports run when the module loads: top level, and inside top-level if/try/with blocks."""
    found: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif isinstance(node, ast.If | ast.With):
            found += _module_level(node.body) + _module_level(getattr(node, "orelse", []))
        elif isinstance(node, ast.Try):
            found += _module_level(node.body) + _module_level(node.orelse) + _module_level(node.finalbody)
            for handler in node.handlers:
                found += _module_level(handler.body)
    return found


def imports_of(name: str, path: Path, modules: set[str]) -> set[str]:
    """The project modules ``name`` imports at module level."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    out: set[str] = set()
    for node in _module_level(ast.parse(path.read_text(encoding="utf-8"), str(path)).body):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            targets = [f"{prefix}.{alias.name}" if f"{prefix}.{alias.name}" in modules else prefix
                       for alias in node.names]  # fmt: skip
        for target in targets:
            while target and target not in modules:  # `import a.b.c` of a name: the module holding it
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    names = set(files)
    return {name: imports_of(name, path, names) for name, path in files.items()}


def cycles(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """The strongly connected components of more than one module (Tarjan), each sorted; sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(tuple(sorted(comp)) for comp in components)


def a_cycle(graph: dict[str, set[str]], component: tuple[str, ...]) -> str:
    """A shortest cycle through the first module of a component, as ``a -> b -> a``."""
    comp = set(component)
    start = component[0]
    paths = {start: (start,)}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    return " -> ".join((*paths[v], start))
                if w not in paths:
                    paths[w] = (*paths[v], w)
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")  # unreachable for a real component


def test_the_walk_sees_the_project() -> None:
    graph = import_graph()
    assert "visemespace.drivers.base" in graph and "visemespace.daemon.service.service" in graph
    assert "visemespace.drivers.frame" in graph["visemespace.drivers.base"]
    assert len(graph) > 50


def test_cycle_finder_finds_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": {"e"}}
    assert cycles(graph) == [("a", "b", "c"), ("e", "e2")]
    assert a_cycle(graph, ("a", "b", "c")) == "a -> b -> c -> a"
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_type_checking_imports_are_edges(tmp_path: Path) -> None:
    pkg = tmp_path / "daemon"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .b import B\n")
    (pkg / "b.py").write_text("from . import a\n\ndef f():\n    from .c import C\n")
    (pkg / "c.py").write_text("")
    modules = {"visemespace.daemon", "visemespace.daemon.a", "visemespace.daemon.b", "visemespace.daemon.c"}
    assert imports_of("visemespace.daemon.a", pkg / "a.py", modules) == {"visemespace.daemon.b"}
    assert imports_of("visemespace.daemon.b", pkg / "b.py", modules) == {"visemespace.daemon.a"}  # not the lazy c


def test_no_import_cycles() -> None:
    graph = import_graph()
    new = cycles(graph)
    assert not new, "import cycle(s): " + "; ".join(f"{', '.join(c)} (e.g. {a_cycle(graph, c)})" for c in new)



def test_layers_import_only_downwards() -> None:
    wrong = []
    for module, targets in import_graph().items():
        folder = module.split(".")[1]
        for target in sorted(targets):
            if target.split(".")[1] in FORBIDDEN.get(folder, ()):
                wrong.append(f"{module} imports {target}")
    assert not wrong, "; ".join(wrong)


def test_every_package_folder_is_installed() -> None:
    """A folder with an ``__init__.py`` that ``pyproject.toml`` does not list works from the checkout (the
    editable install maps the three folders) but is missing from a wheel."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"])
    folders = {name for name, path in module_files().items() if path.name == "__init__.py"}
    assert folders - listed == set(), f"packages missing from pyproject.toml: {sorted(folders - listed)}"
