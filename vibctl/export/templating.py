"""The C templates of the export: files in ``vibctl/export/templates`` (package data), filled by markers.

A template is C as it will be written, with ``@key@`` markers where a value goes (``@cname@_step``,
``#define NX_ @nx@``); C has no ``@`` of its own, so a marker cannot clash with the code around it.
:func:`fill` replaces every marker in one pass; :func:`template` reads a file as it is.  Every file
ends with one newline that is not part of the text: the callers join the pieces with the newlines
between them.
"""
from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources

__all__ = ["template", "fill"]

_MARKER = re.compile(r"@(\w+)@")


@lru_cache(maxsize=None)
def template(name: str) -> str:
    """The text of template file ``name`` (e.g. ``"lqr_runtime.c.in"``), without the file's final newline."""
    text = resources.files("vibctl.export").joinpath("templates", name).read_text(encoding="utf-8")
    return text[:-1] if text.endswith("\n") else text


def fill(name: str, **values) -> str:
    """Template ``name`` with every marker ``@key@`` replaced by ``str(values[key])``.

    One pass: the inserted text is not searched for markers again.  A marker without a value
    raises ``KeyError`` naming the template and the marker; values no marker names are ignored.

    Examples
    --------
    >>> fill("reset_schedule.c.in", cname="ctl", CN="CTL").splitlines()[0]
    'int ctl_reset(ctl_state *s)'
    """
    def sub(mt):
        try:
            return str(values[mt.group(1)])
        except KeyError:
            raise KeyError(f"template {name}: no value for @{mt.group(1)}@") from None

    return _MARKER.sub(sub, template(name))
