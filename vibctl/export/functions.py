"""The numerics of an exported controller as CasADi functions (the source of the generated C).

Three functions cover one sample of an output-feedback LQR (``lqr-*+ekf``), or the
control law alone for state feedback:

* :func:`ekf_predict` -- the EKF prior ``z = phi(z, u, p)``, ``P = F P F' + Q`` built on
  :func:`vibctl.estimation.augmented_step_function`, the same symbolic prediction and
  exact Jacobian the Python :class:`~vibctl.estimation.MillEKF` compiles;
* :func:`ekf_update` -- the measurement update of :class:`~vibctl.estimation.DriveEKF`
  with a 0/1 mask for missing readings (a missing reading's row of ``S`` becomes a unit
  row, its gain column exactly zero: the reduced update of :meth:`DriveEKF.update_partial`).
  ``S = U' U`` by Cholesky and, with ``W = P H' U^-1``, ``K = W U'^-1`` and
  ``P+ = P - W W'``: the Joseph form ``(I-KH) P (I-KH)' + K R K'`` of the Python filter
  for its (optimal) gain, symmetric by construction, at a fifth of the operations
  (the two differ by rounding only; the export check measures the command difference);
* :func:`lqr_law` -- one call of :class:`vibctl.controllers.lqr._LQRController`:
  ``[v; c+] = M [x - ref; c]``, the tooth-line feedforward of ``d``, saturation with
  anti-windup, the (optionally delayed) applied command and the reference motion.
  The design matrices are *inputs*: one function serves every gain-scheduled
  configuration, whose data are tables in the generated C.

Everything is dense and zero-padded to the largest configuration; padding only ever
multiplies exact zeros, so a padded entry adds nothing.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..params import ParameterError

__all__ = ["ekf_predict", "ekf_update", "ekf_mean", "ekf_gate", "load_feedforward_function", "lqr_law", "LawSizes"]


def _sym_lower(name: str, n: int):
    """A symmetric ``n x n`` symbol stored as its lower triangle (column-major), and the full matrix."""
    low = ca.SX.sym(name, n * (n + 1) // 2)
    M = ca.SX(n, n)
    k = 0
    for j in range(n):
        for i in range(j, n):
            M[i, j] = low[k]
            M[j, i] = low[k]
            k += 1
    return low, M


def _lower(M) -> ca.SX:
    """Lower triangle (column-major) of a square SX matrix as a vector."""
    n = M.shape[0]
    return ca.vertcat(*[M[i, j] for j in range(n) for i in range(j, n)])


def lower_index(n: int) -> np.ndarray:
    """Positions of the lower-triangle entries in a column-major ``n x n`` array (for packing in Python)."""
    return np.array([i + n * j for j in range(n) for i in range(j, n)], dtype=int)


def ekf_predict(model, step_sx: ca.Function, Q: np.ndarray, name: str) -> ca.Function:
    """``(z, P, u, p) -> (z_next, P_next)`` with ``P`` as its lower triangle.

    ``step_sx`` is :func:`vibctl.estimation.augmented_step_function` (symbolic); ``Q``
    the process-noise covariance per sample.  The prediction of the mill EKF does not
    depend on time (the excitation is switched off inside it); a model that does is
    refused, since the generated step carries no clock.
    """
    nz = step_sx.size1_in(0)
    z = ca.SX.sym("z", nz)
    u = ca.SX.sym("u", step_sx.size1_in(1))
    p = ca.SX.sym("p", step_sx.size1_in(2))
    t = ca.SX.sym("t")
    z_next, F = step_sx(z, u, p, t)
    if ca.depends_on(ca.vertcat(z_next, ca.vec(F)), t):
        raise ParameterError(f"the EKF prediction of preset {model.mill.name} depends on time; export needs a "
                             "time-invariant prediction")
    F = ca.sparsify(F)  # structural zeros of the Jacobian cost nothing below
    Pl, P = _sym_lower("P", nz)
    Pn = ca.mtimes([F, P, F.T]) + ca.DM(Q)
    return ca.Function(name, [z, Pl, u, p], [z_next, _lower(Pn)], ["z", "P", "u", "p"], ["z_next", "P_next"])


def ekf_mean(step_sx: ca.Function, name: str) -> ca.Function:
    """``(z, u, p) -> z_next``: the mean-only prediction (forward prediction through a measurement delay)."""
    z = ca.SX.sym("z", step_sx.size1_in(0))
    u = ca.SX.sym("u", step_sx.size1_in(1))
    p = ca.SX.sym("p", step_sx.size1_in(2))
    z_next, _ = step_sx(z, u, p, 0.0)
    return ca.Function(name, [z, u, p], [z_next], ["z", "u", "p"], ["z_next"])


def ekf_gate(h_index, R: np.ndarray, nz: int, name: str) -> ca.Function:
    """``(z, P, y, y2) -> (innov, scale)``: innovation ``y - z[h]`` and the gate's scale per reading.

    The scale is the innovation variance ``P_hh + R_hh`` or, when larger, ``y2``, the running
    mean square of the reading's accepted innovations; the chi-square gate of
    :class:`~vibctl.estimation.MillEKF` compares ``innov**2`` with ``gate * scale``."""
    h_index = [int(i) for i in h_index]
    r = np.diag(np.asarray(R, dtype=float))
    z = ca.SX.sym("z", nz)
    Pl, P = _sym_lower("P", nz)
    y = ca.SX.sym("y", len(h_index))
    y2 = ca.SX.sym("y2", len(h_index))
    s = ca.vertcat(*[P[i, i] + r[k] for k, i in enumerate(h_index)])
    return ca.Function(name, [z, Pl, y, y2], [y - z[h_index], ca.fmax(s, y2)], ["z", "P", "y", "y2"],
                       ["innov", "scale"])


def load_feedforward_function(model, x_ref: np.ndarray, name: str, automation_on: bool | None = None) -> ca.Function:
    """``p -> T_ff``: the set-up load-torque feedforward per stand (N m) of
    :func:`vibctl.automation.load_feedforward` with the same arguments: the model's
    ``S.setup_feedforward`` output (speed-loop flag from ``p``, or forced by
    ``automation_on``), or, for a model without that output, the ``torque_ref`` output
    with the speed loop opened, the speed integrators at zero and no input."""
    p = ca.SX.sym("p", model.np_)
    x = np.array(x_ref, dtype=float).copy()
    i_sl = model.schedule_index("speed_loop")
    direct = f"{model.stands[0]}.setup_feedforward" in model.output_names
    sl = p[i_sl] if automation_on is None else ca.SX(1.0 if automation_on else 0.0)
    if direct:
        rows = [model.output_index(f"{s}.setup_feedforward") for s in model.stands]
    else:
        sl = ca.SX(0.0)
        for s in model.stands:
            x[model.index(f"{s}.speed_int")] = 0.0
        rows = [model.output_index(f"{s}.torque_ref") for s in model.stands]
    p_used = ca.vertcat(*[sl if i == i_sl else p[i] for i in range(model.np_)])
    y = model.y(ca.DM(x), ca.DM.zeros(model.nu), p_used, 0.0)
    return ca.Function(name, [p], [y[rows]], ["p"], ["T_ff"])


def _forward(U, B):
    """``U'^-1 B`` for upper-triangular ``U`` (forward substitution)."""
    n = U.shape[0]
    Y = ca.SX(n, B.shape[1])
    for i in range(n):
        acc = B[i, :]
        for k in range(i):
            acc = acc - U[k, i] * Y[k, :]
        Y[i, :] = acc / U[i, i]
    return Y


def _backward(U, Y):
    """``U^-1 Y`` for upper-triangular ``U`` (back substitution)."""
    n = U.shape[0]
    X = ca.SX(n, Y.shape[1])
    for i in reversed(range(n)):
        acc = Y[i, :]
        for k in range(i + 1, n):
            acc = acc - U[i, k] * X[k, :]
        X[i, :] = acc / U[i, i]
    return X


def ekf_update(h_index, R: np.ndarray, nz: int, name: str) -> ca.Function:
    """``(z, P, y, mask) -> (z_post, P_post, nis)``: update for readings ``y = z[h_index] + v``.

    ``R`` is the (diagonal) measurement covariance; ``mask[i]`` is 1 for a reading
    present, 0 for a missing one (its ``y[i]`` must be finite, e.g. 0).  ``P`` in and
    out as its lower triangle; ``P_post = P - W W'`` equals the Joseph form of
    :class:`~vibctl.estimation.DriveEKF` for the optimal gain (module docstring).
    """
    h_index = [int(i) for i in h_index]
    m = len(h_index)
    Rd = np.asarray(R, dtype=float)
    if not np.allclose(Rd, np.diag(np.diag(Rd)), rtol=0, atol=0):
        raise ParameterError("export needs a diagonal measurement covariance R")
    r = np.diag(Rd)
    z = ca.SX.sym("z", nz)
    Pl, P = _sym_lower("P", nz)
    y = ca.SX.sym("y", m)
    mask = ca.SX.sym("mask", m)
    PHt = P[:, h_index]
    HPHt = P[h_index, h_index]
    S = ca.SX(m, m)
    for i in range(m):
        for j in range(m):
            if i == j:
                S[i, i] = mask[i] * mask[i] * (HPHt[i, i] + r[i]) + (1 - mask[i])
            else:
                S[i, j] = mask[i] * mask[j] * HPHt[i, j]
    B = PHt * ca.repmat(mask.T, nz, 1)  # columns of missing readings are zero
    U = ca.chol(S)  # S = U' U
    Wt = _forward(U, B.T)  # W = B U^-1, as W' = U'^-1 B'
    K = _backward(U, Wt).T  # K = B S^-1 = W U'^-1
    innov = mask * (y - z[h_index])
    z_post = z + ca.mtimes(K, innov)
    # Joseph form with the optimal gain: (I-KH) P (I-KH)' + K R K' = P - K S K' = P - W W'
    P_post = P - ca.mtimes(Wt.T, Wt)
    v = _forward(U, innov)
    nis = ca.dot(v, v)
    return ca.Function(name, [z, Pl, y, mask], [z_post, _lower(P_post), nis],
                       ["z", "P", "y", "mask"], ["z_post", "P_post", "nis"])


class LawSizes:
    """Padded sizes of the control-law tables: plant ``nx``, ``nu``, ``ns`` (stands) and the
    largest ``m`` (inputs), ``nc`` (controller states) and ``nw`` (feedforward states)."""

    def __init__(self, nx, nu, ns, m, nc, nw):
        self.nx, self.nu, self.ns, self.m, self.nc, self.nw = int(nx), int(nu), int(ns), int(m), int(nc), int(nw)


def lqr_law(sz: LawSizes, a_ref: float, state_scale: np.ndarray, name: str, comp_delay: bool = False) -> ca.Function:
    """One sample of the LQR runtime of :mod:`vibctl.controllers.lqr` with the design as data.

    Inputs: ``x`` (state the law acts on), ``ref``, ``c`` (controller states), ``w``
    (feedforward line states), ``d`` (estimated extra load torque per stand, N m),
    ``u_off``, ``moving`` (reference still moving, 0/1), and the configuration's tables
    ``M`` ((m + nc) x (nx + nc)), ``Bc``, ``lo``, ``hi``, ``ffL``, ``ffH``, ``ffW``,
    ``Kw``, ``has_ff``, ``Sd`` (picks the delayed command out of ``c``), ``delay``,
    ``Sel`` (design inputs into the plant input vector), ``ref_target``,
    ``u_off_target``.

    Outputs: ``u`` (plant input vector), the next ``ref``, ``c``, ``w``, ``u_off``,
    ``moving`` and ``saturated`` (1 if a command was clipped).  With ``comp_delay`` (a
    computation delay designed in, field conditions) the command is the delayed-input
    state of the *next* sample, as the Python controller returns it.
    """
    nx, nu, ns, m, nc, nw = sz.nx, sz.nu, sz.ns, sz.m, sz.nc, sz.nw
    S = ca.SX.sym
    x, ref, c, w, d, u_off, moving = S("x", nx), S("ref", nx), S("c", nc), S("w", nw), S("d", ns), S("u_off", nu), S("moving")
    M, Bc, lo, hi = S("M", m + nc, nx + nc), S("Bc", nc, m), S("lo", m), S("hi", m)
    ffL, ffH, ffW, Kw, has_ff = S("ffL", nw, ns), S("ffH", ns, nw), S("ffW", nw, nw), S("Kw", m, nw), S("has_ff")
    Sd, delay, Sel = S("Sd", m, nc), S("delay"), S("Sel", nu, m)
    ref_target, u_off_target = S("ref_target", nx), S("u_off_target", nu)
    yv = ca.mtimes(M, ca.vertcat(x - ref, c))
    v, c_new = yv[:m], yv[m:]
    # tooth-line feedforward of d
    w1 = w + ca.mtimes(ffL, d - ca.mtimes(ffH, w))
    dv_ff = ca.mtimes(Kw, w1)
    on = has_ff > 0.5
    v = ca.if_else(on, v - dv_ff, v)
    c_new = ca.if_else(on, c_new - ca.mtimes(Bc, dv_ff), c_new)
    w_new = ca.if_else(on, ca.mtimes(ffW, w1), w)
    # saturation with anti-windup (controller states follow the applied command)
    vs = ca.fmin(ca.fmax(v, lo), hi)
    dv = vs - v
    c_new = c_new + ca.mtimes(Bc, dv)
    saturated = ca.mmax(ca.fabs(dv)) > 0
    if comp_delay:
        applied = ca.mtimes(Sd, c_new)
    else:
        applied = ca.if_else(delay > 0.5, ca.mtimes(Sd, c), vs)
    # reference: toward the configuration's trim, snapped once within 1e-9 of the state scale
    ref1 = ref + a_ref * (ref_target - ref)
    uo1 = u_off + a_ref * (u_off_target - u_off)
    done = ca.mmax(ca.fabs(ref1 - ref_target) / ca.DM(state_scale)) < 1e-9
    mv = moving > 0.5
    ref_new = ca.if_else(mv, ca.if_else(done, ref_target, ref1), ref)
    uo_new = ca.if_else(mv, ca.if_else(done, u_off_target, uo1), u_off)
    moving_new = ca.if_else(mv, 1 - done, 0)
    u = uo_new + ca.mtimes(Sel, applied)
    ins = [x, ref, c, w, d, u_off, moving, M, Bc, lo, hi, ffL, ffH, ffW, Kw, has_ff, Sd, delay, Sel, ref_target,
           u_off_target]
    names = ["x", "ref", "c", "w", "d", "u_off", "moving", "M", "Bc", "lo", "hi", "ffL", "ffH", "ffW", "Kw", "has_ff",
             "Sd", "delay", "Sel", "ref_target", "u_off_target"]
    return ca.Function(name, ins, [u, ref_new, c_new, w_new, uo_new, moving_new, saturated], names,
                       ["u", "ref_next", "c_next", "w_next", "u_off_next", "moving_next", "saturated"])
