"""Run a benchmark's snippet on another source tree's package: the helper of the side-by-side benchmarks.

``bench_against_release.py`` and ``bench_loop_parts.py`` time the same run on this tree and on another
(a checkout of 0.2, a worktree of an earlier commit), one process per tree and round, so that both
see the same machine load; :func:`run_snippet` is that process.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def run_snippet(tree: Path, snippet: str, args, what: str) -> dict:
    """``python -c snippet *args`` with ``tree`` first on the import path, in ``tree``; the JSON object
    its last output line holds.  A failed run ends the benchmark with one line naming ``tree`` and
    ``what`` (and the run's last error line)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    p = subprocess.run([sys.executable, "-c", snippet, *[str(v) for v in args]], env=env, cwd=str(tree),
                       capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"{tree}: {what}: the run failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])
