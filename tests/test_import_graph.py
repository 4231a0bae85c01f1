"""The package's module-level import graph has no cycle and no import against the layers.

The graph is read with ``ast`` from the sources: an edge for every ``import`` / ``from ... import``
at a module's top level (inside a top-level ``if`` or ``try`` too, but not inside
``if TYPE_CHECKING:``), none for the imports inside functions.  The layer table is the one of
docs/architecture.md; a module may import from its own layer and the ones below.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vibctl"

# bottom first; a module belongs to the layer of its longest listed prefix (docs/architecture.md,
# "The layers as the tests check them")
LAYERS = (
    ("bottom", ("vibctl", "vibctl.plant", "vibctl.plant.result_cache", "vibctl.native", "vibctl.io", "vibctl.progress",
                "vibctl.records", "vibctl.interrupts")),
    # loop parts: contracts, sensors, stepping, sample_parts, compiled, split, events, automation, faults, scenarios
    ("loop parts", ("vibctl.loop", "vibctl.identification")),  # but loop.simulate, below
    # closed loop: estimation (ekf, tuning, reference, sample, consistency, ekf_numerics); controllers.nmpc
    # (base, drive, tension, prediction, ocp, rti, qp, ipm, observer, budget, settings, description)
    ("closed loop", ("vibctl.loop.simulate", "vibctl.controllers", "vibctl.controllers.design_cache",
                     "vibctl.controllers.lqr_program", "vibctl.controllers.lqr_closed_loop",
                     "vibctl.estimation")),
    ("names", ("vibctl.registry",)),
    # analysis: signals (signal_checks, spectra, signal_filters, decay_damping, half_power, matrix_pencil,
    # drive_figures), metrics, modal, margins, closed_loop (linear_setup, design_loops, nmpc_loop, mode_marks,
    # linearization_document, damping_grid, damping_grid_batched), field
    ("analysis", ("vibctl.analysis", "vibctl.identification.fit", "vibctl.identification.fit_problem",
                  "vibctl.identification.fit_solver", "vibctl.identification.fit_result")),
    # studies: sweep, spec, cases, runner, store, linear
    ("uses runs", ("vibctl.studies", "vibctl.bench", "vibctl.reports", "vibctl.export")),
    ("top", ("vibctl.testing", "vibctl.cli", "vibctl.launch", "vibctl.__main__")),
)
# within "closed loop": the simulator knows controllers and estimators only through loop.contracts
SIMULATOR, NOT_FROM_SIMULATOR = "vibctl.loop.simulate", ("vibctl.controllers", "vibctl.estimation")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _layer(module: str) -> int:
    best, layer = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for pre in prefixes:
            inside = module.startswith(pre + ".") and pre != "vibctl"  # the package itself: its __init__ only
            if (module == pre or inside) and len(pre) > best:
                best, layer = len(pre), i
    assert layer is not None, f"{module} is in no layer of the table"
    return layer


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _top_level_imports(body):
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and not _type_checking(node):
            yield from _top_level_imports(node.body)
            yield from _top_level_imports(node.orelse)
        elif isinstance(node, ast.Try):
            yield from _top_level_imports(node.body)
            for handler in node.handlers:
                yield from _top_level_imports(handler.body)
            yield from _top_level_imports(node.orelse)
            yield from _top_level_imports(node.finalbody)


def _known(name: str) -> str | None:
    """The package module ``name`` is (or is inside), None outside the package."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _targets(module: str, is_package: bool, node) -> set[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = (module if is_package else module.rpartition(".")[0]).split(".")
            base = base[:len(base) - (node.level - 1)]
            origin = ".".join(base) + (f".{node.module}" if node.module else "")
        else:
            origin = node.module
        names = [origin] + [f"{origin}.{a.name}" for a in node.names]
    return {m for m in map(_known, (n for n in names if n.split(".")[0] == "vibctl")) if m and m != module}


def import_graph() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        graph[module] = set()
        for node in _top_level_imports(tree.body):
            graph[module] |= _targets(module, path.name == "__init__.py", node)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module, or a module importing itself."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _documented_layers():
    text = (ROOT / "docs" / "architecture.md").read_text().split("### The layers as the tests check them", 1)[1]
    rows = re.findall(r"^\| ([a-z ]+) \| (`vibctl.*) \|$", text, flags=re.M)
    return tuple((name, tuple(re.findall(r"`(vibctl[\w.]*)`", cells))) for name, cells in rows)


def test_import_graph_has_no_cycles_and_follows_the_layers():
    graph = import_graph()
    assert "vibctl.plant.params" in graph and "vibctl.cli" in graph  # the walk found the package
    assert not _cycles(graph), f"import cycles: {_cycles(graph)}"
    name = {m: LAYERS[_layer(m)][0] for m in graph}
    against = sorted(f"{m} ({name[m]}) imports {t} ({name[t]})"
                     for m, targets in graph.items() for t in targets if _layer(t) > _layer(m))
    assert not against, "imports against the layers:\n" + "\n".join(against)
    inside = sorted(t for t in graph[SIMULATOR] if t.startswith(NOT_FROM_SIMULATOR))
    assert not inside, f"{SIMULATOR} imports {inside}"


def test_layer_table_is_the_documented_one():
    assert _documented_layers() == LAYERS


def test_the_graph_sees_a_cycle_and_an_upward_import():
    """The checks above would fail on the faults they look for; a new module must join the table."""
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _layer("vibctl.plant.params") == _layer("vibctl.plant.rolling") < _layer("vibctl.cli")
    assert _layer("vibctl.controllers.nmpc.qp") == _layer("vibctl.controllers") == _layer("vibctl.loop.simulate")
    assert _layer("vibctl.loop.events") < _layer("vibctl.loop.simulate")
    assert _layer("vibctl.loop.sample_parts") == _layer("vibctl.loop.split") == _layer("vibctl.loop.compiled")
    try:
        _layer("vibctl.not_in_the_table")
    except AssertionError:
        pass
    else:
        raise AssertionError("a module missing from the table must fail")
