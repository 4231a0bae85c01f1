"""The files of an export folder, so a new export into it replaces an earlier one whole."""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ["export_files", "earlier_export_files"]


def export_files(name: str) -> list[str]:
    """The files an export named ``name`` writes (``check.json`` with ``--check``)."""
    return [f"{name}.h", f"{name}.c", "README.md", "export.json", "check.json"]


def earlier_export_files(out) -> list[str]:
    """The files of the export already in ``out`` (named by its ``export.json``; none without one)."""
    try:
        name = json.loads((Path(out) / "export.json").read_text())["name"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    if not isinstance(name, str) or not name or Path(name).name != name:
        return []
    return export_files(name)
