"""Compiled plant stepping of the simulator: one sample, whole zero-input blocks, the output map.

The model's sample step (``n_sub`` RK4 substeps, :meth:`vibctl.plant.model.MillModel.step_function`)
compiled to native code and cached per model; zero-input runs as ``mapaccum`` blocks of
``BLOCK`` samples on bound buffers; named outputs evaluated in compiled blocks.
"""
from __future__ import annotations

import numpy as np

from vibctl.native.build import BufferedCall, compiled
from vibctl.plant.model import MillModel

__all__ = ["BLOCK", "compiled_step", "evaluate_outputs", "block_function", "run_blocks"]

BLOCK = 200  # samples per compiled block of the open-loop path


def compiled_step(model: MillModel, dt: float, n_sub: int):
    """The model's sample step compiled to native code (cached per model)."""
    key = ("step_c", float(dt), int(n_sub))
    if key not in model.cache:
        model.cache[key] = compiled(model.step_function(dt, n_sub))
    return model.cache[key]


def block_function(model: MillModel, dt: float, n_sub: int):
    """``BLOCK`` sample steps in one compiled call (``mapaccum`` of the step, cached per model)."""
    key = ("block_c", float(dt), int(n_sub))
    if key not in model.cache:
        model.cache[key] = compiled(model.step_function(dt, n_sub).mapaccum("sim_block", BLOCK))
    return model.cache[key]


def _output_block(model: MillModel):
    key = ("ymap_c", BLOCK)
    if key not in model.cache:
        model.cache[key] = BufferedCall(compiled(model.y.map(BLOCK)))
    return model.cache[key]


def _pad(M: np.ndarray, n: int) -> np.ndarray:
    """Columns of ``M`` padded to ``n`` by repeating the last one."""
    return M if M.shape[1] == n else np.concatenate([M, np.repeat(M[:, -1:], n - M.shape[1], axis=1)], axis=1)


def run_blocks(model: MillModel, dt: float, n_sub: int, x0, P, t, X) -> None:
    """Zero-input run: compiled blocks of ``BLOCK`` samples on bound buffers, into ``X``."""
    N = t.size - 1
    call = model.cache.get(("block_buf", dt, n_sub))
    if call is None:
        call = model.cache[("block_buf", dt, n_sub)] = BufferedCall(block_function(model, dt, n_sub))
    nb = -(-N // BLOCK)
    Ppad = _pad(P[:, :N], nb * BLOCK)
    tpad = t[0] + dt * np.arange(nb * BLOCK)
    xa, ua, pa, ta = call.args
    xo = call.res[0].reshape((model.nx, BLOCK), order="F")
    ua[:] = 0.0
    xa[:] = x0
    for b in range(nb):
        sl = slice(b * BLOCK, (b + 1) * BLOCK)
        pa[:] = Ppad[:, sl].ravel(order="F")
        ta[:] = tpad[sl]
        call()
        n_keep = min(BLOCK, N - b * BLOCK)
        X[:, 1 + b * BLOCK: 1 + b * BLOCK + n_keep] = xo[:, :n_keep]
        xa[:] = xo[:, -1]
        if not np.all(np.isfinite(xa)):
            X[:, 1 + b * BLOCK + n_keep:] = np.nan
            break


def evaluate_outputs(model: MillModel, X, U, P, t) -> np.ndarray:
    """The model's named outputs at every sample (compiled, in blocks), shape ``(n_y, len(t))``."""
    call = _output_block(model)
    n = t.size
    nb = -(-n // BLOCK)
    Y = np.empty((len(model.output_names), nb * BLOCK))
    Xp, Up, Pp = _pad(X, nb * BLOCK), _pad(U, nb * BLOCK), _pad(P, nb * BLOCK)
    tp = np.concatenate([t, np.full(nb * BLOCK - n, t[-1])])
    yo = call.res[0].reshape((len(model.output_names), BLOCK), order="F")
    for b in range(nb):
        sl = slice(b * BLOCK, (b + 1) * BLOCK)
        call.args[0][:] = Xp[:, sl].ravel(order="F")
        call.args[1][:] = Up[:, sl].ravel(order="F")
        call.args[2][:] = Pp[:, sl].ravel(order="F")
        call.args[3][:] = tp[sl]
        call()
        Y[:, sl] = yo
    return Y[:, :n]
