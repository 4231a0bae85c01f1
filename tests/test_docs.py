"""The documentation builds strictly and its worked controller example runs.

``mkdocs build --strict`` turns every warning (broken link, missing page, docstring the API
reference cannot parse) into a failure, so the docs cannot silently rot; the worked example of
docs/controllers.md is extracted and executed, so the interface it teaches stays true.
"""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = ("index.md", "getting-started.md", "model.md", "scenarios-metrics.md", "controllers.md", "cli.md",
         "notebooks.md", "api.md", "export.md", "own-mill.md", "architecture.md", "contract.md", "targets.md", "records.md",
         "analyze.md", "identification.md", "robustness.md")


def _need(module: str, why: str):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed ({why}); install the docs extra: pip install -e '.[docs]'")


def test_pages_exist_and_are_in_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in PAGES:
        assert (DOCS / page).is_file(), page
        assert page in nav, f"{page} missing from the mkdocs.yml nav"


_TEXT_SUFFIXES = {".py", ".md", ".ipynb", ".toml", ".yml", ".yaml", ".json", ".txt", ".cfg", ".c", ".h", ".in"}
_SKIP_DIRS = {".git", ".venv", "site", "__pycache__", "build", "out", ".pytest_cache", ".vibctl_cache", "node_modules"}


def _repo_text_files():
    for top, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in _SKIP_DIRS and not d.endswith(".egg-info")]
        for f in files:
            p = Path(top) / f
            if p.suffix in _TEXT_SUFFIXES or f == "Makefile":
                yield p


def test_references_name_docs_pages():
    """A reference names a page in docs/ (the repository explains itself), never a bare section number."""
    pattern = re.compile(r"\b" + "design".upper() + r"(\.md\b| sections? \d| \d)")
    found = []
    for p in _repo_text_files():
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if pattern.search(line):
                found.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not found, "point these at the docs page that explains them:\n" + "\n".join(found)


def test_api_reference_lists_every_module():
    """docs/api.md has a ``::: vibctl.x.y`` entry for every public module and package of vibctl."""
    mods = set()
    for p in (ROOT / "vibctl").rglob("*.py"):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        if parts[-1] == "__main__" or any(x.startswith("_") for x in parts):
            continue
        mods.add(".".join(parts))
    listed = set(re.findall(r"^::: ([\w.]+)", (DOCS / "api.md").read_text(), flags=re.M))
    assert not mods - listed, f"add to docs/api.md: {sorted(mods - listed)}"
    assert not listed - mods, f"no such module, remove from docs/api.md: {sorted(listed - mods)}"


def test_mkdocs_build_strict(tmp_path):
    _need("mkdocs", "the docs builder")
    _need("mkdocstrings", "the API reference plugin, mkdocstrings[python]")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    html = (tmp_path / "site" / "api" / "index.html").read_text()
    # the API reference really rendered the docstrings (not an empty page)
    assert "build_model" in html and "compute_metrics" in html and "simulate" in html
    # controller classes carry their own docstrings (settings documented on the API page)
    assert "lqr-drive" in html and "feedforward_lead" in html and "closed_loop" in html


def _worked_example() -> str:
    text = (DOCS / "controllers.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    found = [b for b in blocks if "class TwistRateDamper" in b]
    assert len(found) == 1, "docs/controllers.md must contain exactly one worked example block"
    return found[0]


def test_worked_controller_example_runs():
    code = _worked_example()
    # the page promises a ~20-line controller: keep the class short enough to read at a glance
    cls = code.split("class TwistRateDamper", 1)[1].split("\nmodel =", 1)[0]
    assert len([ln for ln in cls.splitlines() if ln.strip()]) <= 20
    ns: dict = {"__name__": "docs_example"}
    exec(compile(code, "docs/controllers.md", "exec"), ns)  # the block asserts its own physical result
    zeta = ns["zeta"]
    # the one-stand free decay under PI has zeta ~0.077 (open-loop mode 0.079); a relative-speed damper
    # of 3e5 N m s/rad must at least double it (measured 0.24): a loose bound that still fails if the
    # trim sign, the input index or the interface contract breaks
    assert 0.05 < zeta["pi"] < 0.12
    assert zeta["twist-rate"] > 2 * zeta["pi"]


@pytest.mark.parametrize("page", ["getting-started.md", "controllers.md"])
def test_page_python_blocks_run(page, monkeypatch, tmp_path):
    """Every ```python block of the page runs, in order, in one namespace (as a reader would paste them)."""
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(), flags=re.S)
    assert blocks, page
    ns: dict = {"__name__": "docs_page"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/{page}[block {i}]", "exec"), ns)
    if page == "getting-started.md":
        # the page quotes F3's mode under the PI baseline (20.01 Hz, zeta 0.070) and the tail-out growth
        assert abs(ns["mode"].freq_hz - 20.01) < 0.05 and abs(ns["mode"].zeta - 0.070) < 0.003
        assert ns["after"] > ns["before"]
    import matplotlib.pyplot as plt

    plt.close("all")
