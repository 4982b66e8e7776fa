"""The layers of docs/architecture.md, enforced on every import in ``src/rotorswarm`` (#architecture-2, item 2).

The "Layers" table of ``docs/architecture.md`` is read here, row by row: a layer's modules are the paths in
backticks at the top level of its "packages" cell (``vehicle/`` a package and everything under it,
``sim/runner.py`` one module; backticks inside parentheses are description). A module belongs to the layer
of the longest path that names it, so ``mpc/obstacle_planner.py`` (references) is carved out of ``mpc/``
(maths). Every module of the package must belong to a layer, and every path the table names must exist.

Every ``import`` and ``from … import`` statement is read with :mod:`ast` — at module level, inside functions
and classes (a lazy import is a dependency too), relative ones resolved. An import of ``a.b.c`` is an edge
to the module ``a.b.c`` only, not to the packages ``a`` and ``a.b`` whose ``__init__`` Python runs first:
a package that imports its own submodules would otherwise form a circle with each of them. An
``__init__`` is a module like any other, and ``from a.b import name`` is an edge to ``a.b.name`` if that is
a module, to ``a.b`` otherwise. Imports by name at run time (:func:`importlib.import_module`: the
controller registry's ``BUILTIN``, ``rotorswarm --plugin``) are not statements and are not seen.

Two rules:

* **direction**: no module imports a module of a layer *below* its own (later in the table). Imports
  under ``if TYPE_CHECKING:`` count: an annotation names a dependency as much as a call does.
* **no circle**: the graph of every import that can run — module level and inside functions; only those
  under ``if TYPE_CHECKING:`` are left out, as they never run — has no cycle between modules. A cycle is
  reported as its path, ``a → b → … → a``.

The self-tests at the end run the same checker on the package plus a synthetic module holding a
deliberate back-edge or circle, and assert that it is reported.
"""

from __future__ import annotations

import ast
import functools
import re
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIR = ROOT / "src" / "rotorswarm"
PACKAGE = "rotorswarm"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# Back-edges and circles through files that were being edited by others when this test was written
# (a fix needs an edit inside them): (importing module, imported module) → the edit that removes it.
# Only such files may be listed; remove an entry with its fix (test_known_exceptions_are_still_needed).
KNOWN: dict[tuple[str, str], str] = {}


# -- the table ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layer:
    """One row of the table: its name, its position (0 the top) and the paths its packages cell names.

    Parameters
    ----------
    name : str
        The ``layer`` cell.
    rank : int
        The row's position, 0 for the first: a module may import from ranks up to its own.
    paths : tuple of str
        Paths relative to ``src/rotorswarm``: ``"vehicle/"`` (a package and all under it) or ``"sim/runner.py"``.
    """

    name: str
    rank: int
    paths: tuple[str, ...]


def _top_level_code(cell: str) -> list[str]:
    """The backticked spans of a markdown table cell that are outside every pair of parentheses."""
    out, depth = [], 0
    for i, part in enumerate(re.split(r"(`[^`]*`)", cell)):
        if i % 2:  # a code span
            if depth == 0:
                out.append(part.strip("`"))
            continue
        for ch in part:
            depth += {"(": 1, ")": -1}.get(ch, 0)
        depth = max(depth, 0)
    return out


def parse_layers(markdown: str) -> list[Layer]:
    """The rows of the ``## Layers`` table of ``markdown``, in order.

    Parameters
    ----------
    markdown : str
        The text of ``docs/architecture.md``.

    Returns
    -------
    list of Layer

    Raises
    ------
    ValueError
        No such section or table, a row without three cells, or a top-level code span that is not a path
        (ending in ``.py`` or ``/``).
    """
    section = re.search(r"^## Layers\n(.*?)(?=^## |\Z)", markdown, re.M | re.S)
    if section is None:
        raise ValueError("no '## Layers' section")
    rows = [line.strip() for line in section.group(1).splitlines() if line.strip().startswith("|")]
    if len(rows) < 3 or not re.fullmatch(r"\|\s*layer\s*\|\s*packages\s*\|\s*what\s*\|", rows[0]):
        raise ValueError("the Layers table must start with the header | layer | packages | what |")
    layers = []
    for row in rows[2:]:  # after the header and its |---| line
        cells = [c.strip() for c in row.strip("|").split("|")]
        if len(cells) != 3:
            raise ValueError(f"a Layers row needs 3 cells, got {len(cells)}: {row[:80]}")
        paths = _top_level_code(cells[1])
        bad = [p for p in paths if not (p.endswith(".py") or p.endswith("/"))]
        if bad or not paths:
            raise ValueError(f"layer {cells[0]!r}: every top-level `…` of its packages must be a path, got {bad}")
        layers.append(Layer(cells[0], len(layers), tuple(paths)))
    return layers


def module_path(module: str, is_package: bool) -> str:
    """``rotorswarm.sim.runner`` → ``"sim/runner.py"``; a package → ``"…/__init__.py"``; the root → ``"__init__.py"``."""
    parts = module.split(".")[1:]
    return "/".join([*parts, "__init__.py"]) if is_package else "/".join(parts) + ".py"


def layer_of(path: str, layers: Iterable[Layer]) -> Layer | None:
    """The layer of the longest table path naming ``path`` (relative to ``src/rotorswarm``), None if none does."""
    best: tuple[int, Layer] | None = None
    for layer in layers:
        for p in layer.paths:
            if path == p or (p.endswith("/") and path.startswith(p)):
                if best is None or len(p) > best[0]:
                    best = (len(p), layer)
    return None if best is None else best[1]


# -- the imports -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Source:
    """A module's text, by its dotted name.

    Parameters
    ----------
    text : str
        Its Python source.
    is_package : bool
        An ``__init__.py``.
    """

    text: str
    is_package: bool = False


@dataclass(frozen=True)
class Import:
    """One import edge.

    Parameters
    ----------
    source : str
        The importing module.
    target : str
        The imported module (dotted; need not exist yet).
    line : int
        The statement's line.
    lazy : bool
        Inside a function (runs when it is called, not when the module is imported).
    type_only : bool
        Under ``if TYPE_CHECKING:`` (never runs).
    """

    source: str
    target: str
    line: int
    lazy: bool
    type_only: bool


def package_sources(root: Path = PACKAGE_DIR) -> dict[str, Source]:
    """Every module under ``root`` (the package directory), by dotted name."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = [root.name, *path.relative_to(root).with_suffix("").parts]
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = Source(path.read_text(), is_package)
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(module: str, source: Source, known: Collection[str]) -> list[Import]:
    """The ``rotorswarm`` imports of one module.

    Parameters
    ----------
    module : str
        Its dotted name.
    source : Source
        Its text.
    known : collection of str
        Every module's dotted name (``from a import b`` is an edge to ``a.b`` if that is one of them).

    Returns
    -------
    list of Import
    """
    out: list[Import] = []

    def target_names(node: ast.Import | ast.ImportFrom) -> list[str]:
        if isinstance(node, ast.Import):
            return [alias.name for alias in node.names]
        if node.level:
            base = module.split(".")
            if not source.is_package:
                base = base[:-1]
            base = base[: len(base) - (node.level - 1)]
            origin = ".".join([*base, *([node.module] if node.module else [])])
        else:
            origin = node.module or ""
        return [f"{origin}.{a.name}" if f"{origin}.{a.name}" in known else origin for a in node.names]

    def visit(node: ast.AST, lazy: bool, type_only: bool) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            for target in dict.fromkeys(target_names(node)):
                if target == PACKAGE or target.startswith(PACKAGE + "."):
                    out.append(Import(module, target, node.lineno, lazy, type_only))
            return
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, lazy, True)
            for child in node.orelse:
                visit(child, lazy, type_only)
            return
        inner = lazy or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner, type_only)

    visit(ast.parse(source.text, filename=module), False, False)
    return out


@functools.lru_cache(maxsize=4096)
def _imports_cached(module: str, source: Source, known: frozenset[str]) -> tuple[Import, ...]:
    return tuple(imports_of(module, source, known))


def all_imports(sources: Mapping[str, Source]) -> list[Import]:
    """Every ``rotorswarm`` import of every module in ``sources``."""
    known = frozenset(sources)
    return [imp for name, src in sources.items() for imp in _imports_cached(name, src, known)]


# -- the rules ---------------------------------------------------------------------------------------------
def _empty(source: Source) -> bool:
    """Nothing but a docstring (an ``__init__.py`` that only makes a folder a package)."""
    body = ast.parse(source.text).body
    return not body or (len(body) == 1 and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant))


def unassigned(sources: Mapping[str, Source], layers: list[Layer]) -> list[str]:
    """The modules no layer names (empty ones need none: they import nothing, and nothing from them)."""
    return [m for m, s in sources.items() if layer_of(module_path(m, s.is_package), layers) is None and not _empty(s)]


def back_edges(imports: Iterable[Import], sources: Mapping[str, Source], layers: list[Layer]) -> list[str]:
    """Every import of a module from a layer below the importer's, one line each (KNOWN ones left out).

    Parameters
    ----------
    imports : iterable of Import
    sources : mapping
        The modules, for which are packages.
    layers : list of Layer

    Returns
    -------
    list of str
        ``"a.b (maths) imports c.d (assembly and running), line 12, in a function"``.
    """
    out = []
    for imp in imports:
        src = layer_of(module_path(imp.source, sources[imp.source].is_package), layers)
        tgt_src = sources.get(imp.target)
        tgt = layer_of(module_path(imp.target, tgt_src is not None and tgt_src.is_package), layers)
        if src is None or tgt is None or tgt.rank <= src.rank or (imp.source, imp.target) in KNOWN:
            continue
        where = "under TYPE_CHECKING" if imp.type_only else "in a function" if imp.lazy else "at module level"
        out.append(f"{imp.source} ({src.name}) imports {imp.target} ({tgt.name}), line {imp.line}, {where}")
    return out


def cycles(imports: Iterable[Import]) -> list[list[str]]:
    """The circles of the graph of imports that run (all but ``TYPE_CHECKING`` ones), one path per strongly
    connected component: ``[a, b, …, a]``."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if not imp.type_only and (imp.source, imp.target) not in KNOWN:
            graph.setdefault(imp.source, set()).add(imp.target)
            graph.setdefault(imp.target, set())
    # Tarjan's strongly connected components, iteratively.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    component.append(top)
                    if top == node:
                        break
                if len(component) > 1 or node in graph[node]:
                    components.append(sorted(component))
    return [_circle(sorted(c)[0], set(c), graph) for c in components]


def _circle(start: str, members: set[str], graph: Mapping[str, set[str]]) -> list[str]:
    """The shortest path ``start → … → start`` inside one strongly connected component (breadth first)."""
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start, *reversed(path[:-1]), start] if node != start else [start, start]
                if child not in parent:
                    parent[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"{start} is in no circle")  # pragma: no cover (a component always has one)


def check(sources: Mapping[str, Source], layers: list[Layer]) -> tuple[list[str], list[list[str]]]:
    """Both rules over ``sources``: the back-edges and the circles (each empty when the package obeys)."""
    imports = all_imports(sources)
    return back_edges(imports, sources, layers), cycles(imports)


# -- the package -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def layers() -> list[Layer]:
    return parse_layers(ARCHITECTURE.read_text())


@pytest.fixture(scope="module")
def sources() -> dict[str, Source]:
    return package_sources()


def test_the_table_names_existing_paths_in_rows(layers):
    assert [layer.name for layer in layers][:2] == ["foundation", "maths"]
    assert layers[-1].name == "front ends"
    missing = [p for layer in layers for p in layer.paths if not (PACKAGE_DIR / p).exists()]
    assert not missing, f"docs/architecture.md's Layers table names paths that do not exist: {missing}"
    seen: dict[str, str] = {}
    for layer in layers:
        for p in layer.paths:
            assert p not in seen, f"{p} is in two layers: {seen[p]} and {layer.name}"
            seen[p] = layer.name


def test_every_module_has_a_layer(sources, layers):
    missing = unassigned(sources, layers)
    assert not missing, (
        "modules that no row of docs/architecture.md's Layers table names (add them to one): " + ", ".join(missing)
    )


def test_no_module_imports_from_a_layer_below_its_own(sources, layers):
    found, _ = check(sources, layers)
    assert not found, "imports against docs/architecture.md's Layers table:\n" + "\n".join(found)


def test_the_import_graph_has_no_circle(sources, layers):
    _, found = check(sources, layers)
    assert not found, "import circles:\n" + "\n".join(" → ".join(c) for c in found)


def test_the_onboard_half_imports_nothing_from_sim(sources):
    """docs/architecture.md: "the runtime's onboard half, ``swarm/node.py`` and its helpers, stays above
    ``sim/``" — nothing ``swarm/node.py`` imports, directly or through others, is under ``sim/``."""
    graph: dict[str, set[str]] = {}
    for imp in all_imports(sources):
        if not imp.type_only:
            graph.setdefault(imp.source, set()).add(imp.target)
    seen, todo, via = set(), ["rotorswarm.swarm.node"], {}
    while todo:
        node = todo.pop()
        for child in graph.get(node, ()):
            if child not in seen:
                seen.add(child)
                via[child] = node
                todo.append(child)
    bad = sorted(m for m in seen if m.startswith("rotorswarm.sim.") or m == "rotorswarm.sim")
    chains = []
    for m in bad:
        chain = [m]
        while chain[-1] in via:
            chain.append(via[chain[-1]])
        chains.append(" → ".join(reversed(chain)))
    assert not bad, "the onboard node reaches sim/:\n" + "\n".join(chains)


def test_known_exceptions_are_still_needed(sources):
    edges = {(imp.source, imp.target) for imp in all_imports(sources)}
    stale = [k for k in KNOWN if k not in edges]
    assert not stale, f"KNOWN lists imports that no longer exist (remove them): {stale}"


# -- the checker fails on what it must refuse ---------------------------------------------------------------
def with_module(sources: Mapping[str, Source], name: str, text: str) -> dict[str, Source]:
    """``sources`` with one more module (or one replaced)."""
    return {**sources, name: Source(text)}


def test_a_deliberate_back_edge_is_reported(sources, layers):
    baseline, _ = check(sources, layers)

    def added(name: str, text: str) -> list[str]:
        found, _ = check(with_module(sources, name, text), layers)
        return [f for f in found if f not in baseline]

    # The maths layer importing the simulation: at module level, in a function, under TYPE_CHECKING.
    for text, where in (
        ("import rotorswarm.sim.runner\n", "at module level"),
        ("def f():\n    from rotorswarm.sim import runner\n", "in a function"),
        (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from rotorswarm.sim.runner import Simulation\n",
            "TYPE",
        ),
    ):
        found = added("rotorswarm.mpc._back_edge", text)
        assert len(found) == 1, found
        assert found[0].startswith(
            "rotorswarm.mpc._back_edge (maths) imports rotorswarm.sim.runner (assembly and running)"
        ), found
        assert where in found[0]
    # A relative import resolves: geometry.py (maths) importing plugins.py (front ends).
    found = added("rotorswarm.geometry", sources["rotorswarm.geometry"].text + "\nfrom . import plugins\n")
    assert [f.split(",")[0] for f in found] == ["rotorswarm.geometry (maths) imports rotorswarm.plugins (front ends)"]
    # Importing from above, or from the same layer, is allowed.
    assert added("rotorswarm.sim._fine", "import rotorswarm.geometry\nimport rotorswarm.sim.clock\n") == []


def test_a_deliberate_circle_is_reported(sources, layers):
    _, baseline = check(sources, layers)
    a = "import rotorswarm.formation._b\n"
    b = "def f():\n    from rotorswarm.formation import _c\n"  # lazy: still a circle
    c = "from rotorswarm.formation._a import X\n"
    s = with_module(sources, "rotorswarm.formation._a", a)
    s = with_module(with_module(s, "rotorswarm.formation._b", b), "rotorswarm.formation._c", c)
    _, found = check(s, layers)
    assert [f for f in found if f not in baseline] == [
        ["rotorswarm.formation._a", "rotorswarm.formation._b", "rotorswarm.formation._c", "rotorswarm.formation._a"]
    ]
    # Under TYPE_CHECKING the same import never runs: no circle.
    c = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from rotorswarm.formation._a import X\n"
    _, found = check(with_module(s, "rotorswarm.formation._c", c), layers)
    assert [f for f in found if f not in baseline] == []


def test_the_table_parser():
    doc = """# x

## Layers

| layer | packages | what |
|---|---|---|
| low | `a.py` (its `b` kernels (nested `c.py`)), `d/` | one |
| high | `d/e.py`, `__init__.py` | two |

A module may import ...

## Next
| not | a | layer |
"""
    low, high = parse_layers(doc)
    assert (low.name, low.rank, low.paths) == ("low", 0, ("a.py", "d/"))
    assert (high.name, high.rank, high.paths) == ("high", 1, ("d/e.py", "__init__.py"))
    assert layer_of("d/e.py", [low, high]) is high and layer_of("d/f.py", [low, high]) is low
    assert layer_of("__init__.py", [low, high]) is high and layer_of("d/__init__.py", [low, high]) is low
    assert layer_of("x.py", [low, high]) is None
    with pytest.raises(ValueError, match="must be a path"):
        parse_layers(doc.replace("`d/`", "`d`"))
