"""Presets: mills as data files (JSON), every assumed value documented in ``notes``.

>>> from vibctl.presets import load_preset, preset_names
>>> preset_names()
('csp-f1-f6', 'csp-f2-f4', 'csp-f3')
>>> load_preset("csp-f2-f4").stand_names
('F2', 'F3', 'F4')
"""
from __future__ import annotations

import json
import re
from importlib import resources
from typing import Mapping

from ..params import GapParams, LooperParams, MillParams, ParameterError, StandParams, apply_overrides

__all__ = ["load_preset", "preset_names", "preset_notes", "undocumented_values"]


def preset_names() -> tuple[str, ...]:
    files = resources.files(__package__)
    return tuple(sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".json")))


def _read(name: str) -> dict:
    if name not in preset_names():
        raise ParameterError(f"unknown preset {name!r}; valid: {', '.join(preset_names())}")
    return json.loads(resources.files(__package__).joinpath(name + ".json").read_text())


def preset_notes(name: str) -> dict[str, str]:
    """The documented sources and reasons of a preset's assumed values."""
    return dict(_read(name).get("notes", {}))


def _value_names(d: dict) -> set[str]:
    """Every parameter name a preset file sets (stand, gap and looper values)."""
    names: set[str] = set()
    for block in [d.get("stand_defaults", {}), *d.get("stands", []), d.get("gap_defaults", {}), *d.get("gaps", [])]:
        for k, v in block.items():
            if k == "looper" and isinstance(v, dict):
                names |= set(v)
            elif k not in ("name", "upstream", "downstream"):
                names.add(k)
    return names


def undocumented_values(name: str) -> list[str]:
    """Parameter names set in preset ``name`` that no note documents (should be empty).

    A value is documented when its name appears as a word in a note's key (``"F2.J_L,
    F4.J_L"`` documents ``J_L``), or in the text of the note ``"published"``.

    Examples
    --------
    >>> undocumented_values("csp-f2-f4")
    []
    """
    d = _read(name)
    notes = d.get("notes", {})
    words: set[str] = set()
    for key, text in notes.items():
        words |= set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", key))
        if key == "published":
            words |= set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    return sorted(_value_names(d) - words)


def load_preset(name: str, overrides: Mapping[str, object] | None = None) -> MillParams:
    """Load preset ``name`` and apply ``overrides`` (see :func:`vibctl.params.apply_overrides`)."""
    d = _read(name)
    sd = d.get("stand_defaults", {})
    stands = tuple(StandParams(**{**sd, **s}) for s in d["stands"])
    gd = d.get("gap_defaults", {})
    gaps = []
    for g in d.get("gaps", []):
        kw = {**gd, **g}
        lp = kw.pop("looper", None)
        if isinstance(lp, dict):
            lp = LooperParams(**{**gd.get("looper", {}), **g.get("looper", {})})
        gaps.append(GapParams(looper=lp, **kw))
    mill = MillParams(
        name=d["name"],
        stands=stands,
        gaps=tuple(gaps),
        pivot=d.get("pivot", ""),
        strain_rate=d.get("strain_rate", "setpoint"),
        paper_mode=bool(d.get("paper_mode", False)),
        strip_grade=d.get("strip_grade", "SPA-H"),
        notes=d.get("notes", {}),
    )
    return apply_overrides(mill, overrides) if overrides else mill
