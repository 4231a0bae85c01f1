"""Result files, written atomically (temporary name, then rename): no half-written file is left."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
import fnmatch
import shutil

import numpy as np

from vibctl import interrupts
from vibctl.plant.params import ParameterError

__all__ = ["write_json", "write_text", "write_timeseries_csv", "write_timeseries_parquet", "write_timeseries",
           "select_signals", "save_figure", "to_jsonable", "StagedOutput", "write_atomic", "remove_stale_staging"]


def to_jsonable(obj):
    """Convert numpy scalars/arrays and non-finite floats (-> None) for strict JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_atomic(path: Path, write):
    """Write ``path`` atomically: ``write(fh)`` fills a binary temporary file in the same folder,
    which then replaces ``path`` (created with its parents; mode as an ordinary file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    write_atomic(path, lambda fh: fh.write(text.encode()))


def write_json(path, obj) -> None:
    write_text(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


TIMESERIES_FORMATS = ("csv", "parquet")


def select_signals(result, patterns=None) -> list[str]:
    """Signal names of ``result`` matching any of the glob ``patterns`` (default: every signal).

    Examples: ``["F3.*"]``, ``["*.shaft_torque", "*.tension"]``.  A pattern that
    matches nothing raises :class:`~vibctl.plant.params.ParameterError` listing the signals.
    """
    names = list(result.signals)
    if not patterns:
        return names
    if isinstance(patterns, str):
        patterns = [p for p in patterns.split(",") if p.strip()]
        if not patterns:
            raise ParameterError("--signals selects no signal; give comma-separated glob patterns, e.g. "
                                 "'F3.*,*.tension' (or leave --signals out for every signal)")
    keep = set()
    for pat in patterns:
        hit = fnmatch.filter(names, pat.strip())
        if not hit:
            raise ParameterError(f"--signals {pat!r} matches no signal; valid: {', '.join(names)}")
        keep.update(hit)
    return [n for n in names if n in keep]


def write_timeseries_csv(path, result, signals=None) -> None:
    """``t`` in s, then every ``STAND.SIGNAL`` / ``GAP.SIGNAL`` column in SI units (or the selected ones)."""
    names = select_signals(result, signals)
    data = np.column_stack([result.t] + [result.signals[n] for n in names])

    def w(fh):
        fh.write((",".join(["t"] + names) + "\n").encode())
        np.savetxt(fh, data, delimiter=",", fmt="%.9g")

    write_atomic(path, w)


def write_timeseries_parquet(path, result, signals=None) -> None:
    """The time series as Parquet (float64 columns ``t`` and ``STAND.SIGNAL``, SI units, exact values).

    The file's metadata holds ``preset``, ``scenario``, ``controller`` and ``status``.
    """
    import pyarrow as pa  # deferred: pyarrow only for --format parquet
    import pyarrow.parquet as pq  # deferred: as above

    names = select_signals(result, signals)
    cols = {"t": np.asarray(result.t, dtype=float)}
    cols.update({n: np.asarray(result.signals[n], dtype=float) for n in names})
    meta = {"preset": str(result.preset), "scenario": str(result.scenario.name), "controller": str(result.controller),
            "status": str(result.status), "units": "SI"}
    table = pa.table(cols).replace_schema_metadata({f"vibctl.{k}": v for k, v in meta.items()})
    write_atomic(path, lambda fh: pq.write_table(table, fh))


def write_timeseries(folder, result, format: str = "csv", signals=None) -> Path:
    """Write ``folder/timeseries.csv`` or ``folder/timeseries.parquet``; returns the path."""
    if format not in TIMESERIES_FORMATS:
        raise ParameterError(f"--format {format!r}; valid: {', '.join(TIMESERIES_FORMATS)}")
    path = Path(folder) / f"timeseries.{format}"
    (write_timeseries_csv if format == "csv" else write_timeseries_parquet)(path, result, signals)
    return path


def save_figure(fig, path) -> None:
    import matplotlib.pyplot as plt  # deferred: matplotlib (~0.5 s) only for figures

    write_atomic(path, lambda fh: fig.savefig(fh, format=Path(path).suffix[1:] or "png", dpi=110))
    plt.close(fig)


MANIFEST = ".vibctl-run.json"  # the files of the last run written into an output folder


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a process of another user
        return True
    return True


def remove_stale_staging(out) -> list[Path]:
    """Remove the ``.staging-PID-*`` folders in ``out`` whose process no longer runs; returns them."""
    gone = []
    for d in Path(out).glob(".staging-*"):
        pid = d.name.split("-")[1]
        if d.is_dir() and pid.isdigit() and int(pid) != os.getpid() and not _running(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
    return gone


class StagedOutput:
    """An output folder filled by one run at a time: files are staged, then moved into place.

    Creating the object creates ``out`` (and its parents) and a staging folder inside
    it, so an unwritable place fails (``OSError``) before any work.  Write the
    run's files under :attr:`path`; :meth:`commit` then removes the files of the
    previous run into ``out`` (listed in its manifest; other files are left alone)
    and moves the new ones in under a lock, so a folder never mixes two runs.
    :meth:`discard` (or leaving a ``with`` block by an exception) removes the stage.
    A staging folder is named after its process (``.staging-PID-*``); one left by a
    process that no longer runs (killed while writing) is removed when the next run starts.

    Parameters
    ----------
    out : the output folder.
    previous : optional ``previous(out) -> [relative names]``: files of an earlier result in
        ``out`` not listed in a manifest (e.g. an export written before manifests), removed too
        at :meth:`commit` (called under the lock).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp()) / "run"
    >>> with StagedOutput(d) as st:
    ...     write_text(st.path / "a.txt", "1")
    >>> sorted(p.name for p in d.iterdir())  # the run's file, its manifest and the lock
    ['.vibctl-run.json', '.vibctl.lock', 'a.txt']
    """

    def __init__(self, out, previous=None):
        self.out = Path(out)
        self.previous = previous
        if self.out.exists() and not self.out.is_dir():
            raise NotADirectoryError(20, "exists and is not a folder", str(self.out))
        self._created = [p for p in (self.out, *self.out.parents) if not p.exists()]
        self.out.mkdir(parents=True, exist_ok=True)
        remove_stale_staging(self.out)
        self.path = Path(tempfile.mkdtemp(dir=self.out, prefix=f".staging-{os.getpid()}-"))

    def __enter__(self) -> "StagedOutput":
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.discard()
        return False

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        for d in self._created:  # folders this run created stay only with a result in them
            try:
                d.rmdir()
            except OSError:
                break

    def commit(self) -> None:
        import fcntl  # deferred: POSIX only

        if interrupts.interrupted():  # a Ctrl-C that code run since swallowed: the run is not complete
            self.discard()
            raise KeyboardInterrupt
        files = sorted(p.relative_to(self.path) for p in self.path.rglob("*") if p.is_file())
        with open(self.out / ".vibctl.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                old = json.loads((self.out / MANIFEST).read_text()).get("files", [])
            except (OSError, ValueError):
                old = []
            if self.previous is not None:
                old = [*old, *(r for r in self.previous(self.out) if r not in old)]
            for rel in old:
                p = self.out / rel
                if p.is_file() and ".." not in Path(rel).parts:
                    p.unlink()
            for rel in files:
                dst = self.out / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(self.path / rel, dst)
            write_json(self.out / MANIFEST, {"files": [str(f) for f in files]})
        shutil.rmtree(self.path, ignore_errors=True)
        for d in sorted({(self.out / r).parent for r in old}, key=lambda p: -len(p.parts)):
            if d != self.out:
                try:
                    d.rmdir()  # an emptied folder of the previous run (e.g. a controller not run again)
                except OSError:
                    pass
