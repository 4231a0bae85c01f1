"""The package's modules talk to each other through public names only.

A name with one leading underscore is its module's own business: another module that
imports it, or reads such an attribute of an object it was handed, breaks as soon as
the owner changes its internals.  The check is static (``ast``), over every module of
``vibctl``.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "vibctl"

# Underscored attributes of other libraries that are their public API, each with the reason.
ALLOWED_ATTRIBUTES = {
    # the standard library's way to end the process at once (no cleanup handlers), after
    # Ctrl-C: documented public API despite the underscore
    ("os", "_exit"),
}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _import_source(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module an ``ImportFrom`` reads (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _own_names(tree: ast.AST) -> set[str]:
    """Names the module defines itself: functions, classes, module and class-body assignments,
    attributes it sets on ``self`` / ``cls`` (so that one instance may read another's)."""
    own = set()

    def targets(t):
        if isinstance(t, ast.Name):
            own.add(t.id)
        elif isinstance(t, (ast.Tuple, ast.List)):
            for e in t.elts:
                targets(e)

    def visit_body(body):
        for st in body:
            if isinstance(st, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                for t in (st.targets if isinstance(st, ast.Assign) else [st.target]):
                    targets(t)
            elif isinstance(st, ast.ClassDef):
                visit_body(st.body)

    visit_body(tree.body)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif (isinstance(node, ast.Attribute) and isinstance(node.ctx, (ast.Store, ast.Del))
              and isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
            own.add(node.attr)
    return own


def private_reads(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, what)`` for every private name of another module that ``source`` (the text of
    module ``module``) imports, and every private attribute it reads of an object that is not
    its own (``self``, ``cls``, or a name the module defines)."""
    tree = ast.parse(source)
    own = _own_names(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            src = _import_source(node, module, is_package)
            if (src == "vibctl" or src.startswith("vibctl.")) and src != module:
                found += [(node.lineno, f"from {src} import {a.name}") for a in node.names if _private(a.name)]
        elif isinstance(node, ast.Attribute) and _private(node.attr):
            value = ast.unparse(node.value)
            if value in ("self", "cls") or node.attr in own or (value, node.attr) in ALLOWED_ATTRIBUTES:
                continue
            found.append((node.lineno, f"{value}.{node.attr}"))
    return found


def test_no_module_reads_another_modules_private_names():
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path, PACKAGE)
        for line, what in private_reads(path.read_text(), module, path.name == "__init__.py"):
            bad.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}")
    assert not bad, ("private names of other modules read (make them public, or ask their owner "
                     "through a public method):\n" + "\n".join(bad))


def test_the_check_sees_private_reads():
    src = """
from vibctl.io import _atomic, write_json
from .c_text import _lit
from . import c_text
import os

class A:
    def __init__(self):
        self._x = 1

    def same(self, other):
        return other._x + self._x

def f(ctrl, est):
    os._exit(0)
    ctrl._setup = 1
    return est._gate, ctrl.__class__
"""
    found = [what for _, what in private_reads(src, "vibctl.export.nmpc")]
    assert found == ["from vibctl.io import _atomic", "from vibctl.export.c_text import _lit",
                     "ctrl._setup", "est._gate"]
    assert private_reads("from ._x import _y\n", "vibctl.loop", is_package=True) == [
        (1, "from vibctl.loop._x import _y")]
