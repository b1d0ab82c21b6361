"""The import graph of epm_mpi/ has no circle (issue 29): no module imports one that imports it back, directly or
through other modules, whether the import is at the top, inside a function or under ``TYPE_CHECKING``; and no
import points down the layer table of docs/architecture.md (each layer imports only itself and the ones above).

The graph is read from the sources with ``ast`` (nothing is imported). An edge is every ``import`` and
``from ... import`` statement anywhere in a module: ``from . import registry`` is an edge to the module
``epm_mpi.registry``; ``from .analysis import Estimate`` (a name, not a module) an edge to the package's
``__init__``. A package's ``__init__`` is not counted as imported by each of its submodules: Python runs it
before any of them whatever they import, so it cannot be half-initialised by them.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "epm_mpi"
ARCHITECTURE = PACKAGE.parent / "docs" / "architecture.md"


def module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """module -> the modules of the package it imports (anywhere in its source)."""
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        here = name.split(".") if is_pkg else name.split(".")[:-1]  # the package a relative import starts from
        out = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[:len(here) - (node.level - 1)] if node.level > 1 else list(here)
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                # a module imported by name (from . import registry) is the edge; a name defined in the
                # module (from .scene import Scene) makes the module itself the edge
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in files else mod for a in node.names]
            else:
                continue
            for t in targets:
                # ``import a.b.c`` of a module of the package; a name below a module resolves to that module
                while t and t not in files and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in files and t != name:
                    out.add(t)
        graph[name] = out
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted; a module in one
    imports a module that imports it back, directly or through the others."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _path(graph, a, b) -> list[str]:
    """One shortest import path from a to b (breadth first), for the failure message."""
    prev, todo = {a: None}, [a]
    while todo:
        v = todo.pop(0)
        for w in sorted(graph[v]):
            if w not in prev:
                prev[w] = v
                todo.append(w)
    if b not in prev:
        return []
    p = [b]
    while p[-1] != a:
        p.append(prev[p[-1]])
    return p[::-1]


def test_no_module_imports_one_that_imports_it_back():
    graph = import_graph()
    found = cycles(graph)
    msgs = []
    for comp in found:
        a = comp[0]
        back = next(b for b in comp if b != a and a in _path(graph, b, a))
        msgs.append(f"{', '.join(comp)}: " + " -> ".join(_path(graph, a, back) + _path(graph, back, a)[1:]))
    assert not found, "import circles:\n" + "\n".join(msgs)


def test_the_graph_sees_every_kind_of_import(tmp_path):
    """The reader finds top-level, in-function and TYPE_CHECKING imports, relative and absolute, and a circle
    through a third module (so the test above can fail)."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .c import thing\n")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .b import B\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n")
    (pkg / "sub" / "c.py").write_text("import pkg.d\nthing = 1\n")
    (pkg / "d.py").write_text("from .sub import thing\nfrom .sub.c import thing as t2\n")
    g = import_graph(pkg)
    assert g["pkg.a"] == {"pkg.b"} and g["pkg.b"] == {"pkg.a"}
    assert g["pkg.sub.c"] == {"pkg.d"} and g["pkg.d"] == {"pkg.sub", "pkg.sub.c"}
    assert g["pkg.sub"] == {"pkg.sub.c"}
    assert cycles(g) == [["pkg.a", "pkg.b"], ["pkg.d", "pkg.sub", "pkg.sub.c"]]


def layers(text: str, root: Path = PACKAGE) -> list[tuple[str, list[str]]]:
    """The layer table of docs/architecture.md: (layer, its modules as dotted prefixes), top row first. In the
    modules column, `x.py` is a module of the package, `pkg/` a subpackage (every module in it), and
    `pkg/` (`a.py`, `b.py`) names some of its modules, each of which must exist."""
    rows, base = [], root.name
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) < 4 or not cells[2].startswith("`"):
            continue
        names = []
        for m in re.finditer(r"`([^`]+)`(\s*\(([^)]*)\))?", cells[2]):
            tok, inner = m.group(1), m.group(3)
            if tok.endswith("/"):
                pkg = tok.rstrip("/")
                assert (root / pkg / "__init__.py").exists(), f"architecture.md names a package {tok} that is not there"
                names.append(f"{base}.{pkg.replace('/', '.')}")
                for sub in re.findall(r"`([^`]+)`", inner or ""):
                    assert (root / pkg / sub).exists(), f"architecture.md names {tok}{sub}, which is not there"
            else:
                assert (root / tok).exists(), f"architecture.md names {tok}, which is not there"
                mod = tok[:-3].replace("/", ".")
                names.append(base if mod == "__init__" else f"{base}.{mod}")
        rows.append((cells[1], names))
    return rows


def layer_of(module: str, rows) -> int | None:
    """The row of the longest prefix naming ``module`` (a module, or the subpackage it is in)."""
    best = None
    for i, (_, names) in enumerate(rows):
        for n in names:
            if (module == n or module.startswith(n + ".") and n != PACKAGE.name) and (best is None or len(n) > best[1]):
                best = (i, len(n))
    return None if best is None else best[0]


def test_every_import_points_up_the_layer_table():
    rows = layers(ARCHITECTURE.read_text())
    assert [r[0] for r in rows][:2] == ["declarations", "numerics"] and len(rows) >= 8, rows
    graph = import_graph()
    unplaced = sorted(m for m in graph if layer_of(m, rows) is None)
    assert not unplaced, f"modules in no row of the layer table of docs/architecture.md: {unplaced}"
    down = [f"{m} ({rows[layer_of(m, rows)][0]}) imports {t} ({rows[layer_of(t, rows)][0]})"
            for m in sorted(graph) for t in sorted(graph[m]) if layer_of(t, rows) > layer_of(m, rows)]
    assert not down, "imports pointing down the layer table:\n" + "\n".join(down)


def test_the_layer_check_catches_an_arrow_down(tmp_path):
    """The same reader on a made-up package: a module importing one of a row below it in the table is caught,
    and the table's `pkg/` (`a.py`) form places a subpackage."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    for f in ("__init__.py", "top.py", "low.py", "sub/__init__.py", "sub/a.py"):
        (pkg / f).write_text("")
    (pkg / "low.py").write_text("from .sub import a\n")  # up the table: allowed
    (pkg / "sub" / "a.py").write_text("from .. import top\n")
    table = ("| layer | modules | owns |\n|---|---|---|\n| top | `top.py`, `__init__.py` | x |\n"
             "| middle | `sub/` (`a.py`) | y |\n| bottom | `low.py` | z |\n")
    rows = layers(table, pkg)
    assert rows == [("top", ["pkg.top", "pkg"]), ("middle", ["pkg.sub"]), ("bottom", ["pkg.low"])]
    assert [layer_of(m, rows) for m in ("pkg.top", "pkg", "pkg.sub", "pkg.sub.a", "pkg.low")] == [0, 0, 1, 1, 2]

    def arrows_down(g):
        return [(m, t) for m in g for t in g[m] if layer_of(t, rows) > layer_of(m, rows)]

    assert arrows_down(import_graph(pkg)) == []
    (pkg / "top.py").write_text("def f():\n    from . import low\n")  # the top row reaching down
    assert arrows_down(import_graph(pkg)) == [("pkg.top", "pkg.low")]


#: The rooms of ``epm_mpi/analysis/`` (docs/architecture.md, "analysis"), lowest first, and the analysis modules
#: each may import besides its own room: the numerics on arrays know only the shared errors and windows; an
#: exponent's module knows the numerics and the report it fills; the output knows every estimate; the router
#: and the command lines at the root know all. Modules outside ``analysis`` are the layer table's business.
ANALYSIS = f"{PACKAGE.name}.analysis"
ANALYSIS_ROOMS = {
    "methods": {"common"},
    "exponents": {"common", "report", "methods"},
    "output": {"common", "report", "methods", "exponents"},
}


def analysis_room(module: str) -> str | None:
    """``methods``, ``exponents``, ``output``, or the root module's own name (``common``, ``pipeline``, ...)."""
    if not module.startswith(ANALYSIS + "."):
        return None
    return module[len(ANALYSIS) + 1:].split(".")[0]


def analysis_arrows_down(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for m in sorted(graph):
        room = analysis_room(m)
        if room not in ANALYSIS_ROOMS:
            continue
        for t in sorted(graph[m]):
            there = analysis_room(t)
            if there is not None and there != room and there not in ANALYSIS_ROOMS[room]:
                out.append(f"{m} ({room}) imports {t} ({there})")
    return out


def test_analysis_methods_know_no_estimate_and_estimates_know_no_output():
    graph = import_graph()
    rooms = {analysis_room(m) for m in graph}
    assert set(ANALYSIS_ROOMS) <= rooms, f"analysis/ lacks a room: {sorted(set(ANALYSIS_ROOMS) - rooms)}"
    down = analysis_arrows_down(graph)
    assert not down, "analysis imports against its rooms (methods < exponents < output):\n" + "\n".join(down)


def test_the_room_check_catches_a_method_reading_an_estimate():
    """The check above on made-up graphs: a method importing an exponent's module, an exponent importing the
    table, and a method importing the report are each caught; the allowed arrows are not."""
    a = ANALYSIS
    ok = {f"{a}.methods.fits": {f"{a}.common", f"{a}.methods.bootstrap"},
          f"{a}.exponents.tau": {f"{a}.methods.fits", f"{a}.report", f"{a}.exponents.theta"},
          f"{a}.output.table": {f"{a}.exponents", f"{a}.methods.bootstrap"},
          f"{a}.pipeline": {f"{a}.output.relations", f"{a}.exponents.tau"}}
    assert analysis_arrows_down(ok) == []
    bad = {f"{a}.methods.fits": {f"{a}.exponents.theta", f"{a}.report"},
           f"{a}.exponents.tau": {f"{a}.output.table"}}
    assert analysis_arrows_down(bad) == [
        f"{a}.exponents.tau (exponents) imports {a}.output.table (output)",
        f"{a}.methods.fits (methods) imports {a}.exponents.theta (exponents)",
        f"{a}.methods.fits (methods) imports {a}.report (report)"]
