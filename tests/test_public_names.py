"""``import vibctl`` is the public face: every name it lists resolves, and importing it stays light."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import vibctl

ROOT = Path(__file__).resolve().parents[1]


def test_every_public_name_resolves():
    for name in vibctl.__all__:
        assert getattr(vibctl, name) is not None, name
    assert set(vibctl.__all__) <= set(dir(vibctl))


def test_import_vibctl_does_not_import_casadi():
    code = ("import sys, vibctl; heavy = [m for m in ('casadi', 'numpy', 'scipy', 'control', 'matplotlib', 'pandas') "
            "if m in sys.modules]; print(','.join(heavy))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert proc.stdout.strip() == "", f"import vibctl imported {proc.stdout.strip()}"
