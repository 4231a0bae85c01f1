"""Compiled plant stepping of the simulator: one sample, whole zero-input blocks, the output map.

The plant's sample step (``n_sub`` RK4 substeps, :meth:`vibctl.plant.model.MillModel.step_function`),
its zero-input runs as ``mapaccum`` blocks of ``BLOCK`` samples and its named outputs (single and in
blocks) are compiled once per mill *structure*, not once per plant: the functions take the plant's
numbers (what its parameters, trim and rolling model give) as their last input
(:mod:`vibctl.native.lifting`), so every plant of a study (drawn, varied, faulted) runs the same
native library with its own vector, and computes what its own compiled functions compute, bit for
bit.  :func:`step_call`, :func:`output_call`, :func:`run_blocks` and :func:`evaluate_outputs` are
what the simulator calls.  With ``$VIBCTL_PER_PLANT_CODE`` set (not ``0``) they compile each
plant's own functions instead (the reference).  :func:`compiled_step` and :func:`block_function`
are the per-model compiled step and block (the estimator's truth model, the benchmarks).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np

from vibctl.native.build import BufferedCall, cflags, compiled
from vibctl.native.lifting import LiftError, lift, lifted_function
from vibctl.plant.model import MillModel, rk4_step_function
from vibctl.plant.params import ParameterError

__all__ = ["BLOCK", "compiled_step", "evaluate_outputs", "block_function", "run_blocks", "check_step_resolves",
           "RK4_STABLE", "step_call", "output_call", "structure_function", "PER_PLANT_ENV", "per_plant_code"]

PER_PLANT_ENV = "VIBCTL_PER_PLANT_CODE"
"""The environment variable that makes the simulator compile each plant's own functions (set, not ``0``)."""

BLOCK = 200  # samples per compiled block of the open-loop path
# classic RK4 is stable for h |lambda| up to 2.785 on the negative real axis and 2.828 on the imaginary
# axis; the smaller bound holds for any eigenvalue in the left half plane within that radius
RK4_STABLE = 2.78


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


def per_plant_code() -> bool:
    """Whether ``$VIBCTL_PER_PLANT_CODE`` asks for each plant's own compiled functions."""
    return os.environ.get(PER_PLANT_ENV, "").strip() not in ("", "0")


@dataclass(frozen=True)
class _Numbers:
    """A plant function's structure and numbers: ``signature`` names the structure's function ``(..., c)``,
    ``constants`` are the plant's ``c`` and ``build()`` makes the function (once per signature and process)."""

    signature: str
    constants: np.ndarray
    build: object


def _lifted(model: MillModel, base: str, dt: float, n_sub: int) -> _Numbers:
    """The plant's ``base`` function (``"step"`` or ``"y"``) as a structure's function and the plant's numbers
    (cached on the model)."""
    key = ("lifted", base, float(dt), int(n_sub))
    if key not in model.cache:
        nums = _step_of_f(model, dt, n_sub) if base == "step" else None
        if nums is None:
            lf = lift(model.step_function(dt, n_sub) if base == "step" else model.y)
            nums = _Numbers(lf.signature, lf.constants, lambda lf=lf: lifted_function(lf))
        model.cache[key] = nums
    return model.cache[key]


_STEP_OF_F: dict = {}  # per process: (f's signature, dt, n_sub) -> the structure's step (x, u, p, t, c), or None


def _step_of_f(model: MillModel, dt: float, n_sub: int) -> _Numbers | None:
    """The sample step of the structure of ``model.f``: RK4 of ``f`` with its numbers ``c`` an input.

    Only ``f`` is read instruction by instruction (:func:`~vibctl.native.lifting.lift`, some 700
    instructions, not the step's 10^4), and its numbers are the step's: the step inlines ``f``'s
    operations, and with ``c`` an input it performs the plant's own step's operations in the same
    order (:func:`~vibctl.plant.model.rk4_step_function`).  Checked once per structure and process
    against the plant's own step, bit for bit on two sets of inputs; None where it differs (or ``f``
    cannot take its numbers as an input): the caller lifts the whole step.
    """
    lf = lift(model.f)
    key = (lf.signature, float(dt), int(n_sub))
    if key not in _STEP_OF_F:
        try:
            g = rk4_step_function(model, float(dt), int(n_sub), lifted_function(lf), lf.constants.size)
        except LiftError:
            g = None
        if g is not None and not _same_step(g, model.step_function(dt, n_sub), model, lf.constants):
            g = None
        _STEP_OF_F[key] = g
    g = _STEP_OF_F[key]
    if g is None:
        return None
    sig = hashlib.sha1(f"rk4 {lf.signature} {float(dt)!r} {int(n_sub)}".encode()).hexdigest()[:20]
    return _Numbers(sig, lf.constants, lambda: g)


def _same_step(g, step, model: MillModel, c: np.ndarray) -> bool:
    """Whether ``g(x, u, p, t, c)`` equals ``step(x, u, p, t)`` bit for bit (NaN where NaN) on random inputs
    near 1 and on scaled random states at the nominal schedule."""
    rng = np.random.default_rng(0)
    sets = [[rng.uniform(0.5, 1.5, n) for n in (model.nx, model.nu, model.np_, 1)],
            [model.state_scale * rng.uniform(-50.0, 50.0, model.nx), model.input_scale * rng.uniform(-1, 1, model.nu),
             model.nominal_schedule, np.array([0.37])]]
    for args in sets:
        mine = np.asarray(g(*args, c)).ravel()
        theirs = np.asarray(step(*args)).ravel()
        if not np.array_equal(mine, theirs, equal_nan=True):
            return False
    return True


_STRUCTURE_CODE: dict = {}  # per process: (signature, kind) -> compiled function of every plant of a structure


def structure_function(model: MillModel, kind: str, dt: float = 0.0, n_sub: int = 0):
    """The compiled function ``kind`` of ``model``'s structure and the plant's numbers for it.

    ``kind``: ``"step"`` ``(x, u, p, t, c) -> x_next``; ``"block"`` its ``mapaccum`` over ``BLOCK``
    samples (``c`` repeated per sample); ``"y"`` the outputs ``(x, u, p, t, c) -> y``; ``"ymap"``
    the outputs mapped over ``BLOCK`` samples (``c`` repeated).  Compiled once per structure and
    process, its native library once per structure in the cache folder: the step's structure is
    that of the plant's ``f`` (its numbers are ``f``'s, :func:`_step_of_f`), the outputs' the
    signature of :func:`vibctl.native.lifting.lift`.  Returns ``(function, c)``, or ``(None, None)``
    where the plant's function cannot take its numbers as an input
    (:class:`~vibctl.native.lifting.LiftError`).
    """
    if kind not in ("step", "block", "y", "ymap"):
        raise ValueError(f"kind={kind!r}; valid: step, block, y, ymap")
    base = "step" if kind in ("step", "block") else "y"
    lf = _lifted(model, base, dt if base == "step" else 0.0, n_sub if base == "step" else 0)
    # the native build's settings are part of the key: a changed (or invalid) VIBCTL_CFLAGS or
    # VIBCTL_NO_CODEGEN reaches the build, as it did when every plant compiled its own code
    key = (lf.signature, kind, cflags(), bool(os.environ.get("VIBCTL_NO_CODEGEN")))
    f = _STRUCTURE_CODE.get(key)
    if f is None:
        try:
            g = lf.build()
        except LiftError:
            return None, None
        if kind == "block":
            g = g.mapaccum(g.name() + "_block", BLOCK)
        elif kind == "ymap":
            g = g.map(BLOCK)
        f = _STRUCTURE_CODE[key] = compiled(g)
    return f, lf.constants


def _bound(model: MillModel, kind: str, dt: float = 0.0, n_sub: int = 0) -> BufferedCall | None:
    """A :class:`BufferedCall` of the structure's one-sample function ``kind`` (``"step"``, ``"y"``) with the
    plant's numbers (its last input) filled in; the caller writes the others."""
    f, c = structure_function(model, kind, dt, n_sub)
    if f is None:
        return None
    call = BufferedCall(f)
    call.args[-1][:] = c
    return call


def step_call(model: MillModel, dt: float, n_sub: int) -> BufferedCall:
    """The plant's compiled sample step on bound buffers: write ``args[0..3]`` (``x``, ``u``, ``p``,
    ``t``), call, read ``res[0]`` (the next state); the structure's step with the plant's numbers
    bound, or the plant's own under ``$VIBCTL_PER_PLANT_CODE``."""
    call = None if per_plant_code() else _bound(model, "step", dt, n_sub)
    return call if call is not None else BufferedCall(compiled_step(model, dt, n_sub))


def output_call(model: MillModel) -> BufferedCall:
    """The plant's compiled outputs ``y(x, u, p, t)`` on bound buffers (as :func:`step_call`)."""
    call = None if per_plant_code() else _bound(model, "y")
    if call is None:
        key = ("y_c",)
        if key not in model.cache:
            model.cache[key] = compiled(model.y)
        call = BufferedCall(model.cache[key])
    return call


_BLOCK_CALLS: dict = {}  # per process: (signature, kind, dt, n_sub) -> one BufferedCall of a block function


def _block_call(model: MillModel, kind: str, dt: float = 0.0, n_sub: int = 0) -> BufferedCall | None:
    """The structure's block function ``kind`` (``"block"``, ``"ymap"``) on buffers shared by every plant of
    the structure in this process, the plant's numbers written in (a block's buffers are large: one set
    per structure, not per plant)."""
    f, c = structure_function(model, kind, dt, n_sub)
    if f is None:
        return None
    base = "step" if kind == "block" else "y"
    key = (_lifted(model, base, dt if base == "step" else 0.0, n_sub if base == "step" else 0).signature, kind,
           float(dt), int(n_sub))
    call = _BLOCK_CALLS.get(key)
    if call is None:
        call = _BLOCK_CALLS[key] = BufferedCall(f)
    call.args[-1][:] = np.tile(c, BLOCK)
    return call


def _output_block(model: MillModel):
    if not per_plant_code():
        call = _block_call(model, "ymap")
        if call is not None:
            return call
    key = ("ymap_c", BLOCK)
    if key not in model.cache:
        model.cache[key] = BufferedCall(compiled(model.y.map(BLOCK)))
    return model.cache[key]


def _pad(M: np.ndarray, n: int) -> np.ndarray:
    """Columns of ``M`` padded to ``n`` by repeating the last one."""
    return M if M.shape[1] == n else np.concatenate([M, np.repeat(M[:, -1:], n - M.shape[1], axis=1)], axis=1)


def _rows_padded(M: np.ndarray, n: int) -> np.ndarray:
    """``M``'s columns as the rows of a new C-ordered ``(n, rows)`` array, padded by repeating the last one."""
    R = np.empty((n, M.shape[0]))
    R[:M.shape[1]] = M.T
    if M.shape[1] < n:
        R[M.shape[1]:] = M[:, -1]
    return R


def run_blocks(model: MillModel, dt: float, n_sub: int, x0, P, t, X) -> None:
    """Zero-input run: compiled blocks of ``BLOCK`` samples on bound buffers, into ``X``."""
    N = t.size - 1
    call = None if per_plant_code() else _block_call(model, "block", dt, n_sub)
    if call is None:
        call = model.cache.get(("block_buf", dt, n_sub))
        if call is None:
            call = model.cache[("block_buf", dt, n_sub)] = BufferedCall(block_function(model, dt, n_sub))
    nb = -(-N // BLOCK)
    Ppad = _pad(P[:, :N], nb * BLOCK)
    tpad = t[0] + dt * np.arange(nb * BLOCK)
    xa, ua, pa, ta = call.args[:4]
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
    # samples as rows (one transposed copy each): a block's inputs are then contiguous rows, written as they are
    Xr, Ur, Pr = (_rows_padded(M, nb * BLOCK) for M in (X, U, P))
    tp = np.concatenate([t, np.full(nb * BLOCK - n, t[-1])])
    yo = call.res[0].reshape((len(model.output_names), BLOCK), order="F")
    for b in range(nb):
        sl = slice(b * BLOCK, (b + 1) * BLOCK)
        call.args[0][:] = Xr[sl].ravel()
        call.args[1][:] = Ur[sl].ravel()
        call.args[2][:] = Pr[sl].ravel()
        call.args[3][:] = tp[sl]
        call()
        Y[:, sl] = yo
    return Y[:, :n]


def check_step_resolves(model: MillModel, p: np.ndarray, dt: float, n_sub: int, dt_range=(1e-4, 0.05),
                        n_sub_max: int = 100) -> None:
    """Refuse (ParameterError) a plant whose fastest mode the RK4 substep ``h = dt / n_sub`` cannot follow.

    The eigenvalues of the plant linearized at its trim under the schedule ``p``
    (:func:`vibctl.plant.linearize.linearize`); ``max |lambda| h > RK4_STABLE`` makes the
    integration unstable, so the state of such a run grows without bound.  The line names the
    mode (its frequency, or its rate for a real one, and the state that dominates it), ``dt``
    and ``n_sub``, and the ``n_sub`` or ``dt`` that would resolve it.  A plant that does not
    trim, or whose fastest mode the step resolves, passes (the caller keeps its own finding).
    """
    from vibctl.plant.linearize import linearize  # deferred: scipy; only a run that went non-finite needs it
    from vibctl.plant.trim import TrimError, trim

    try:
        A = linearize(model, trim(model, np.asarray(p, dtype=float))).A
        w, V = np.linalg.eig(A)
    except (TrimError, np.linalg.LinAlgError, ParameterError, RuntimeError):  # no trim to analyse: the run's
        return  # own finding (non_finite_state) stands
    if not np.all(np.isfinite(w)) or w.size == 0:
        return
    i = int(np.argmax(np.abs(w)))
    lam, h = complex(w[i]), float(dt) / int(n_sub)
    if abs(lam) * h <= RK4_STABLE:
        return
    state = model.state_names[int(np.argmax(np.abs(V[:, i])))]
    what = f"mode at {abs(lam.imag) / (2 * np.pi):.3g} Hz" if abs(lam.imag) > 1e-6 * abs(lam) else "real mode"
    h_max = RK4_STABLE / abs(lam)
    n_need = int(np.ceil(float(dt) / h_max))
    fixes = []
    if n_need <= n_sub_max:
        fixes.append(f"n_sub >= {n_need} at dt={float(dt):g} s")
    if h_max * n_sub >= dt_range[0]:
        fixes.append(f"dt <= {h_max * n_sub:.3g} s at n_sub={int(n_sub)}")
    if not fixes and h_max * n_sub_max >= dt_range[0]:
        fixes.append(f"n_sub={n_sub_max} with dt <= {h_max * n_sub_max:.3g} s")
    fix = ("needs " + " or ".join(fixes) if fixes else
           f"no dt in [{dt_range[0]:g}, {dt_range[1]:g}] s with n_sub <= {n_sub_max} resolves it "
           f"(h <= {h_max:.3g} s); check the plant's parameters")
    raise ParameterError(f"the plant's fastest {what} (|lambda| = {abs(lam):.3g} 1/s, {state}) is beyond the "
                         f"RK4 step: dt={float(dt):g} s / n_sub={int(n_sub)} gives |lambda| h = {abs(lam) * h:.3g} > "
                         f"{RK4_STABLE:g}; {fix}")
