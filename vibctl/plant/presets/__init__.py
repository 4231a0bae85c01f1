"""Presets: mills as data files (JSON or TOML), every assumed value documented in ``notes``.

A shipped preset is named (``csp-f3``); a mill of one's own is a file in the same
format (``load_preset("my_mill.json")``, ``--preset my_mill.json``).  The format
(every field, its unit, valid range and default) is :func:`preset_schema`,
generated from the parameter table :data:`vibctl.plant.params.PARAMETER_SPEC`.

>>> from vibctl.plant.presets import load_preset, preset_names
>>> preset_names()
('csp-f1-f6', 'csp-f2-f4', 'csp-f3')
>>> load_preset("csp-f2-f4").stand_names
('F2', 'F3', 'F4')
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from importlib import resources
from pathlib import Path
from typing import Mapping

from vibctl.plant.params import (read_document, PARAMETER_SPEC, STRAIN_RATE_MODES, GapParams, LooperParams, MillParams, ParameterError,
                      StandParams, apply_overrides)

__all__ = ["load_preset", "preset_names", "preset_notes", "preset_document", "preset_schema", "schema_markdown",
           "undocumented_values"]

_TOP = {"name": "preset name (default: the file name)", "description": "one line describing the mill",
        "paper_mode": "true: the one-stand published model (frozen force, constant tension forces)",
        "pivot": "the speed-pivot stand (default: the middle stand)",
        "strain_rate": f"deformation-resistance strain rate: {' or '.join(STRAIN_RATE_MODES)}",
        "strip_grade": "steel grade of the strip (vibctl.plant.params.GRADES)",
        "stand_defaults": "stand fields shared by every stand (a stand's own value wins)",
        "stands": "list of stands in rolling order, each {\"name\": ..., stand fields}",
        "gap_defaults": "gap fields shared by every gap, with an optional \"looper\" object",
        "gaps": "list of len(stands) - 1 gaps, each {\"upstream\", \"downstream\", gap fields, \"looper\"}",
        "notes": "free text: where each assumed value comes from"}
# may be null (JSON) / "none" (TOML), with the meaning given in the schema
_OPTIONAL = {"P0": "from the rolling-force model", "omega_r": "by mass flow from the pivot",
             "sigma_B0": "the force T_B0 is used", "sigma_F0": "the force T_F0 is used",
             "Kp": "follows the inertias", "Ki": "follows the inertias",
             "sigma_tear": "sqrt(3)/2 of the downstream stand's K_d"}


def preset_names() -> tuple[str, ...]:
    """The shipped preset names."""
    files = resources.files(__package__)
    return tuple(sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".json")))


def _is_file_ref(name) -> bool:
    return isinstance(name, Path) or Path(str(name)).suffix.lower() in (".json", ".toml") or Path(str(name)).exists()


def _read(name) -> tuple[dict, str]:
    """The preset document and where it came from (name or file)."""
    if isinstance(name, str) and name in preset_names():
        return json.loads(resources.files(__package__).joinpath(name + ".json").read_text()), name
    if not isinstance(name, (str, Path)):
        raise TypeError(f"preset must be a shipped name or a file path, got {type(name).__name__}")
    if not _is_file_ref(name):
        raise ParameterError(f"unknown preset {str(name)!r}; valid: {', '.join(preset_names())} or a preset file "
                             "(.json/.toml)")
    p = Path(name)
    d = read_document(p, "preset file")
    if not isinstance(d, dict):
        raise ParameterError(f"preset file {p}: expected an object with fields {', '.join(_TOP)}")
    d.setdefault("name", p.stem)
    return d, f"preset file {p}"


def preset_notes(name) -> dict[str, str]:
    """The documented sources and reasons of a preset's assumed values."""
    return dict(_read(name)[0].get("notes", {}))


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


def undocumented_values(name) -> list[str]:
    """Parameter names set in preset ``name`` that no note documents (should be empty).

    A value is documented when its name appears as a word in a note's key (``"F2.J_L,
    F4.J_L"`` documents ``J_L``), or in the text of the note ``"published"``.

    Examples
    --------
    >>> undocumented_values("csp-f2-f4")
    []
    """
    d = _read(name)[0]
    notes = d.get("notes", {})
    words: set[str] = set()
    for key, text in notes.items():
        words |= set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", key))
        if key == "published":
            words |= set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    return sorted(_value_names(d) - words)


def preset_document(name) -> dict:
    """The preset as the JSON document it is stored as (a starting point for a mill of one's own).

    Saving it to a file and loading that file gives the same mill as the name
    (``vibctl preset show NAME --json > my_mill.json``).

    Examples
    --------
    >>> d = preset_document("csp-f3")
    >>> d["name"], [s["name"] for s in d["stands"]]
    ('csp-f3', ['F3'])
    """
    return _read(name)[0]


def _unknown(where: str, key: str, valid) -> ParameterError:
    close = difflib.get_close_matches(key, list(valid), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ParameterError(f"{where}: unknown field {key!r}{hint}; valid: {', '.join(valid)}")


def _fields(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _values(src: str, where: str, d, cls, skip=()) -> dict:
    if not isinstance(d, dict):
        raise ParameterError(f"{src}: {where} must be an object of fields")
    valid = [f for f in _fields(cls) if f not in skip]
    out = {}
    for k, v in d.items():
        if k in skip:
            continue
        if k not in valid:
            raise _unknown(f"{src}: {where}", k, valid)
        if k in _OPTIONAL and (v is None or (isinstance(v, str) and v.lower() in ("none", "null", "model"))):
            v = None
        elif k in PARAMETER_SPEC and not (isinstance(v, (int, float)) and not isinstance(v, bool)):
            lo, hi, unit, _ = PARAMETER_SPEC[k]
            rng = f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}] {unit}"
            raise ParameterError(f"{src}: {where}.{k}={v!r} must be a number in {rng}, not {type(v).__name__}")
        out[k] = v
    return out


def _build(d: dict, src: str) -> MillParams:
    for k in d:
        if k not in _TOP:
            raise _unknown(src, k, _TOP)
    for k in ("stands",):
        if not isinstance(d.get(k), list) or not d[k]:
            raise ParameterError(f"{src}: 'stands' must be a non-empty list of stands")

    def make(where, cls, **kw):
        try:
            return cls(**kw)
        except ParameterError as e:
            raise ParameterError(f"{src}: {where}: {e}") from None

    sd = _values(src, "stand_defaults", d.get("stand_defaults", {}), StandParams, skip=("name",))
    stands = []
    for i, s in enumerate(d["stands"]):
        nm = s.get("name") if isinstance(s, dict) else None
        where = f"stands[{i}]" + (f" ({nm})" if nm else "")
        if not isinstance(nm, str) or not nm:
            raise ParameterError(f"{src}: {where}: every stand needs a \"name\"")
        stands.append(make(where, StandParams, **{**sd, **_values(src, where, s, StandParams)}))
    gd_raw = d.get("gap_defaults", {})
    gd = _values(src, "gap_defaults", gd_raw, GapParams, skip=("looper", "upstream", "downstream"))
    lpd = gd_raw.get("looper") if isinstance(gd_raw, dict) else None  # absent: gaps without a looper
    gaps = []
    raw_gaps = d.get("gaps", [])
    if not isinstance(raw_gaps, list):
        raise ParameterError(f"{src}: 'gaps' must be a list")
    for i, g in enumerate(raw_gaps):
        where = f"gaps[{i}]"
        kw = {**gd, **_values(src, where, g, GapParams, skip=("looper",))}
        lp = g["looper"] if "looper" in g else lpd
        if isinstance(lp, dict):
            lvals = {**(_values(src, "gap_defaults.looper", lpd, LooperParams) if isinstance(lpd, dict) else {}),
                     **(_values(src, f"{where}.looper", g["looper"], LooperParams) if "looper" in g else {})}
            lp = make(f"{where}.looper", LooperParams, **lvals)
        elif lp is not None:
            raise ParameterError(f"{src}: {where}.looper must be an object or null")
        for k in ("upstream", "downstream"):
            if not isinstance(kw.get(k), str):
                raise ParameterError(f"{src}: {where}: needs \"upstream\" and \"downstream\" stand names")
        gaps.append(make(where, GapParams, looper=lp, **kw))
    for k, typ in (("name", str), ("pivot", str), ("strain_rate", str), ("strip_grade", str), ("paper_mode", bool),
                   ("notes", dict)):
        if k in d and not isinstance(d[k], typ):
            raise ParameterError(f"{src}: {k}={d[k]!r} must be a {typ.__name__}")
    return make("mill", MillParams, name=d["name"], stands=tuple(stands), gaps=tuple(gaps), pivot=d.get("pivot", ""),
                strain_rate=d.get("strain_rate", "setpoint"), paper_mode=bool(d.get("paper_mode", False)),
                strip_grade=d.get("strip_grade", "SPA-H"), notes=d.get("notes", {}))


def load_preset(name, overrides: Mapping[str, object] | None = None) -> MillParams:
    """Load a shipped preset or a preset file and apply ``overrides``.

    Parameters
    ----------
    name : a shipped name (:func:`preset_names`) or a ``.json`` / ``.toml`` file in
        the format of :func:`preset_schema`.
    overrides : ``NAME -> value`` (see :func:`vibctl.plant.params.apply_overrides`).

    Returns
    -------
    MillParams

    Raises
    ------
    ParameterError
        Unknown name, unreadable or malformed file, unknown field or a value out of
        range: one line naming the file and the field.

    Examples
    --------
    >>> import json, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "mine.json")
    >>> with open(path, "w") as fh:
    ...     json.dump(preset_document("csp-f3"), fh)
    >>> load_preset(path) == load_preset("csp-f3")
    True
    """
    if overrides is not None and not isinstance(overrides, Mapping):
        hint = " (parse NAME=VALUE strings with vibctl.plant.params.parse_overrides)" \
            if isinstance(overrides, (str, list, tuple)) else ""
        raise TypeError(f"overrides must be a mapping NAME -> value, e.g. {{'F3.K': 1e7}}, not "
                        f"{type(overrides).__name__}{hint}")
    d, src = _read(name)
    mill = _build(d, src)
    return apply_overrides(mill, overrides) if overrides else mill


def _fmt(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def preset_schema() -> list[dict]:
    """Every preset field: ``{"section", "field", "unit", "min", "max", "default", "meaning"}``.

    Generated from :data:`vibctl.plant.params.PARAMETER_SPEC` and the parameter classes'
    defaults, so the documented format cannot drift from what is checked.
    """
    rows = [{"section": "mill", "field": k, "unit": "", "min": None, "max": None,
             "default": {"paper_mode": False, "strain_rate": "setpoint", "strip_grade": "SPA-H"}.get(k), "meaning": v}
            for k, v in _TOP.items()]
    for section, cls, skip in (("stand", StandParams, ()), ("gap", GapParams, ("looper",)),
                               ("looper", LooperParams, ())):
        for f in dataclasses.fields(cls):
            if f.name in skip:
                continue
            default = f.default if f.default is not dataclasses.MISSING else None
            if f.name in PARAMETER_SPEC:
                lo, hi, unit, meaning = PARAMETER_SPEC[f.name]
            else:
                lo, hi, unit, meaning = None, None, "", {"name": "stand name (unique)", "upstream": "upstream stand name",
                                                         "downstream": "downstream stand name"}.get(f.name, "")
            if f.name in _OPTIONAL:
                meaning += f" (null: {_OPTIONAL[f.name]})"
            if isinstance(default, float) and not math.isfinite(default):
                default = None
            rows.append({"section": section, "field": f.name, "unit": unit, "min": lo, "max": hi,
                         "default": default, "meaning": meaning})
    return rows


def schema_markdown() -> str:
    """The preset format as a Markdown table (the one in docs/own-mill.md, checked by the tests)."""
    lines = ["| section | field | unit | valid range | default | meaning |", "|---|---|---|---|---|---|"]
    for r in preset_schema():
        rng = "" if r["min"] is None and r["max"] is None else f"[{_fmt(r['min'])}, {_fmt(r['max'])}]"
        default = "" if r["default"] is None and r["section"] == "mill" else _fmt(r["default"])
        if r["field"] in ("name", "upstream", "downstream") and r["section"] != "mill":
            default = "required"
        lines.append(f"| {r['section']} | `{r['field']}` | {r['unit']} | {rng} | {default} | {r['meaning']} |")
    return "\n".join(lines) + "\n"
