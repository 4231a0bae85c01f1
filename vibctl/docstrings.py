"""Shared docstring sections, filled in at class definition.

A string expression built with ``+`` is not a docstring (Python keeps only a
literal as ``__doc__``), so shared sections are written once and substituted
into the literal by :func:`fill_doc`.

Examples
--------
>>> @fill_doc(common="x : a shared parameter.\\n")
... class A:
...     '''Example.
...
...     Parameters
...     ----------
...     {common}    y : own parameter.
...     '''
>>> "x : a shared parameter" in A.__doc__ and "{common}" not in A.__doc__
True
"""
from __future__ import annotations

__all__ = ["fill_doc"]


def fill_doc(**sections: str):
    """Class or function decorator replacing ``{NAME}`` in the docstring by ``sections[NAME]``.

    Parameters
    ----------
    **sections : text of each named section (inserted verbatim, with its own indentation).

    Returns
    -------
    callable
        The decorator; it raises ``KeyError`` at import if a placeholder has no section.
    """

    def deco(obj):
        doc = obj.__doc__ or ""
        for k, v in sections.items():
            if "{" + k + "}" not in doc:
                raise KeyError(f"{obj.__qualname__}: docstring has no placeholder {{{k}}}")
            doc = doc.replace("{" + k + "}", v)
        obj.__doc__ = doc
        return obj

    return deco
