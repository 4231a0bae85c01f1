"""Result files, written atomically (temporary name, then rename): no half-written file is left."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_json", "write_text", "write_timeseries_csv", "save_figure", "to_jsonable"]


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


def _atomic(path: Path, write):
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
    _atomic(path, lambda fh: fh.write(text.encode()))


def write_json(path, obj) -> None:
    write_text(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def write_timeseries_csv(path, result) -> None:
    """``t`` in s, then every ``STAND.SIGNAL`` / ``GAP.SIGNAL`` column in SI units."""
    names = list(result.signals)
    data = np.column_stack([result.t] + [result.signals[n] for n in names])

    def w(fh):
        fh.write((",".join(["t"] + names) + "\n").encode())
        np.savetxt(fh, data, delimiter=",", fmt="%.9g")

    _atomic(path, w)


def save_figure(fig, path) -> None:
    import matplotlib.pyplot as plt

    _atomic(path, lambda fh: fig.savefig(fh, format=Path(path).suffix[1:] or "png", dpi=110))
    plt.close(fig)
