"""Every example notebook executes top to bottom in FAST mode and ends in its physical ``assert``.

The notebooks are stored without outputs; nbclient runs each on a kernel of *this* interpreter
(a kernel spec written to a temporary Jupyter path, so a fresh venv needs no
``ipykernel install`` and no ``python`` on PATH) with ``VIBCTL_FAST=1``. A notebook that uses a
controller still being written (its metadata ``vibctl.requires_controllers``) is skipped only while
``make_controller(name)`` raises ImportError/AttributeError, with that error as the reason.
"""
from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
NOTEBOOKS = sorted(EXAMPLES.glob("*.ipynb"))
CELL_TIMEOUT_S = 300
KERNEL = "vibctl-test-python3"


def test_at_least_five_notebooks_stored_clean():
    assert len(NOTEBOOKS) >= 5, [p.name for p in NOTEBOOKS]
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, path.name
        # stored unexecuted: outputs belong to runs, not to the repository
        assert all(not c.outputs and c.execution_count is None for c in code), f"{path.name} has outputs"
        assert "VIBCTL_FAST" in "".join(c.source for c in code), f"{path.name} has no FAST mode"
        assert "assert " in code[-1].source, f"{path.name} must end with an assert on a physical result"


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A kernel spec that starts this interpreter (``sys.executable``) with the test's environment."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "vibctl tests", "language": "python"}))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", str(root))
    mp.setenv("VIBCTL_FAST", "1")
    mp.setenv("MPLBACKEND", "Agg")
    yield root
    mp.undo()


def _missing_controller(nb) -> str | None:
    from vibctl.registry import make_controller

    for name in nb.metadata.get("vibctl", {}).get("requires_controllers", []):
        try:
            make_controller(name)
        except (ImportError, AttributeError) as err:
            return f"controller {name!r} is not available yet ({type(err).__name__}: {err})"
    return None


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, kernel_env):
    nb = nbformat.read(path, as_version=4)
    reason = _missing_controller(nb)
    if reason:
        pytest.skip(reason)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL,
                                     resources={"metadata": {"path": str(EXAMPLES)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as err:
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))  # drop the kernel's ANSI colours
        pytest.fail(f"{path.name} failed:\n{text[-4000:]}", pytrace=False)
    wall = time.perf_counter() - t0
    # FAST mode keeps the whole suite of notebooks within ~3 min: one notebook in well under a minute
    assert wall < 90, f"{path.name} took {wall:.0f} s in FAST mode"
