"""Presets: mills as data files (JSON), every assumed value documented in ``notes``.

>>> from vibctl.presets import load_preset, preset_names
>>> preset_names()
('csp-f1-f6', 'csp-f2-f4', 'csp-f3')
>>> load_preset("csp-f2-f4").stand_names
('F2', 'F3', 'F4')
"""
from __future__ import annotations

import json
from importlib import resources
from typing import Mapping

from ..params import GapParams, LooperParams, MillParams, ParameterError, StandParams, apply_overrides

__all__ = ["load_preset", "preset_names", "preset_notes"]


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
        notes=d.get("notes", {}),
    )
    return apply_overrides(mill, overrides) if overrides else mill
