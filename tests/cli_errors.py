"""Helpers of the bad-input tests: a command that must end with status 2 and one line on stderr."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from vibctl.cli import main

ROOT = Path(__file__).resolve().parents[1]


def cli_error(capsys, *argv) -> str:
    """``vibctl.cli.main(argv)``: status 2 and one line on stderr, no traceback; the line."""
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def command_error(*argv, env=None, timeout=120) -> str:
    """The installed command (``python -m vibctl``): status 2 and one line on stderr; the line."""
    r = subprocess.run([sys.executable, "-m", "vibctl", *map(str, argv)], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT, env=env)
    err = r.stderr.strip()
    assert r.returncode == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err
