"""The EKF's one-call sample: the compiled per-sample call of :class:`~vibctl.estimation.ekf.MillEKF`.

Role: under field conditions a whole sample of the filter (queue of held inputs through the
measurement delay, prediction with the exact Jacobian and covariance, stale check, gate, masked
update, bound check, forward prediction) is one call of
:func:`vibctl.estimation.ekf_numerics.ekf_sample`.  This module holds what calls it:
:class:`NativeSample` (the library through ``ctypes``, its state ping-ponged between two buffers),
:class:`EKFSampleProgram` (the same sample as a CasADi function, for the compiled closed loop),
:class:`Predictor` (the mean-only forward prediction of the reference path) and the two array
helpers :func:`as_flat` and :func:`unpack_index`.  Start reading at :class:`NativeSample`;
:meth:`MillEKF.update <vibctl.estimation.ekf.MillEKF.update>` runs its lines in its own frame.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from vibctl.estimation.ekf_numerics import SampleLayout
from vibctl.estimation.reference import as_column
from vibctl.native.calls import NativeFunction
from vibctl.native.kernels import unpack_index

if TYPE_CHECKING:
    from vibctl.estimation.ekf import MillEKF

__all__ = ["EKFSampleProgram", "NativeSample", "Predictor", "as_flat", "unpack_index"]


def as_flat(a, shapes: tuple, what: str) -> np.ndarray:
    """``a`` as a flat float vector of ``shapes[0] = (n,)``; a column ``shapes[1] = (n, 1)`` is accepted,
    anything else is the :class:`ParameterError` of :func:`as_column` naming ``what``."""
    a = np.asarray(a, dtype=float)
    if a.shape != shapes[0]:
        if a.shape not in shapes:
            as_column(a, shapes[0][0], what)  # raises
        a = a.reshape(-1)
    return a


class NativeSample:
    """:func:`vibctl.estimation.ekf_numerics.ekf_sample` through ``ctypes``, state ping-ponged between two buffers.

    Two :class:`~vibctl.native.calls.NativeFunction` views of the one library read the state
    from one buffer and write it into the other, alternately: no copy of the state per
    sample.  ``cur`` is the buffer holding the current state, ``buffers[k]``; ``runs[k]``
    is the library's entry point reading it (and writing ``buffers[1 - k]``).  The sample's inputs
    (``y``, ``u``, ``p``, ``t``, ``applied``, ``flags``, ``params``) and outputs
    (``x_est``, ``info``) are shared.
    """

    def __init__(self, f: ca.Function, lib, layout: SampleLayout):
        self.layout = layout
        self._fa, self._fb = NativeFunction(f, lib), NativeFunction(f, lib)
        self._s = (np.zeros(layout.size), np.zeros(layout.size))
        self.y, self.u, self.p, self.t, self.applied, self.flags, self.params = self._fa.inputs[1:]
        self.x_est, self.info = self._fa.outputs[1:]
        for i, buf in enumerate((self.y, self.u, self.p, self.t, self.applied, self.flags, self.params), start=1):
            self._fb.set_input(i, buf)
        for i, buf in enumerate((self.x_est, self.info), start=1):
            self._fb.set_output(i, buf)
        self._fa.set_input(0, self._s[0])
        self._fa.set_output(0, self._s[1])
        self._fb.set_input(0, self._s[1])
        self._fb.set_output(0, self._s[0])
        self.buffers = self._s
        self.runs = (self._fa.run, self._fb.run)
        self.k = 0
        self.cur = self._s[0]
        self.function = f
        self.lib = lib
        self.compiled = self._fa.native

    def state(self, name: str) -> np.ndarray:
        """View of a part of the current state (:class:`SampleLayout` names)."""
        return self.cur[self.layout.slices[name]]

    def run(self) -> int:
        """One sample from the current state; returns the library's status (0: success).
        (:meth:`MillEKF.update` runs the same lines in its own frame.)"""
        k = self.k
        rc = self.runs[k]()
        self.k = k = 1 - k
        self.cur = self.buffers[k]
        return rc


class EKFSampleProgram:
    """One sample of a :class:`MillEKF` as a CasADi function (the compiled closed loop).

    ``function(s, y, u_new, p_new, t_new, applied, flags, params) -> (s_next, x_est, info)``: the
    filter's one-call sample (:func:`~vibctl.estimation.ekf_numerics.ekf_sample`), its native library
    where there is one (the per-sample path's, bit for bit), with ``params`` its design data and
    ``flags`` (:meth:`flags`) the queue's per sample.  ``p_new``, ``t_new`` are the schedule and time
    of the previous update (the interval that starts there), ``applied`` the basic automation's torque
    that acted (field; else one zero).  Where ``info[0]`` is not 1 or ``x_est`` is not finite Python
    would restart the filter: the caller stops there.  ``library`` is the native library ``function`` is
    loaded from (None: the function is the SX sample itself); ``sample`` is that SX function (what
    ``function`` computes, e.g. to count its operations).

    Parameters
    ----------
    ekf : the reset :class:`MillEKF` on its one-call sample.
    """

    def __init__(self, ekf: "MillEKF"):
        self.ekf = ekf
        nat = ekf.native_sample
        f = nat.function
        self.function = f if nat.lib is None else _external(f.name(), str(nat.lib))
        self.sample = f  # the sample's CasADi expressions (SX), which ``function`` computes
        self.library = nat.lib  # the native library of ``function`` (None: CasADi's VM runs it)
        self.key = (f.name(), str(nat.lib), id(f))  # what the function computes (one library per source)
        self.params = nat.params.copy()
        self.nx = ekf.nx

    def state(self) -> np.ndarray:
        """The filter's state vector (the one-call sample's ``s``)."""
        return self.ekf.native_sample.cur.copy()

    def flags(self, n: int) -> np.ndarray:
        """The queue flags of the next ``n`` updates, ``(n, n_flags)`` (no restart among them;
        :meth:`MillEKF.queue_flags <vibctl.estimation.ekf.MillEKF.queue_flags>`)."""
        return self.ekf.queue_flags(n)

    def advance(self, s: np.ndarray, n: int, rejected: int, p_last: np.ndarray, t_last: float) -> None:
        """After ``n`` compiled updates: the state ``s``, the rejected readings, the last schedule and time
        (:meth:`MillEKF.advance_queue <vibctl.estimation.ekf.MillEKF.advance_queue>`)."""
        self.ekf.advance_queue(s, n, rejected, p_last, t_last)


_EXTERNALS: dict = {}  # per process: (name, library) -> the CasADi function loaded from it
_EXTERNALS_KEPT = 32


def _external(name: str, lib: str) -> ca.Function:
    """``casadi.external(name, lib)``, loaded once per process (a load takes ~0.3 ms; a library's code does
    not change under its path: one per source)."""
    f = _EXTERNALS.get((name, lib))
    if f is None:
        if len(_EXTERNALS) >= _EXTERNALS_KEPT:
            _EXTERNALS.pop(next(iter(_EXTERNALS)))
        f = _EXTERNALS[(name, lib)] = ca.external(name, lib)
    return f


class Predictor:
    """Mean-only multi-step prediction with the EKF's compiled model (zero-copy buffers).

    Parameters
    ----------
    step : the compiled prediction ``(z, u, p, t) -> (z_next, F)``
        (:func:`~vibctl.estimation.tuning.augmented_step`); ``F`` is computed and not read.
    """

    def __init__(self, step: ca.Function):
        self._buf, self._eval = step.buffer()
        n = step.size1_in(0)
        self.z = np.zeros(n)
        self.u = np.zeros(step.size1_in(1))
        self.p = np.zeros(step.size1_in(2))
        self.t = np.zeros(1)
        self.out = np.zeros(n)
        self._F = np.zeros(n * n)
        for i, a in enumerate((self.z, self.u, self.p, self.t)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self.out))
        self._buf.set_res(1, memoryview(self._F))

    def __call__(self, z0, hist):
        """``z0`` ``(nz,)`` predicted through the intervals ``hist`` (``(u, p, t)`` each, oldest first)."""
        self.z[:] = z0
        for u, p, t in hist:
            self.u[:] = u
            self.p[:] = p
            self.t[0] = t
            self._eval()
            self.z[:] = self.out
        return self.z.copy()
