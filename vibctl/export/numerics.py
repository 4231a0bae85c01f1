"""The numerics of an exported controller as CasADi functions (the source of the generated C).

The EKF functions are those of :mod:`vibctl.estimation.ekf_numerics`, the module the Python
:class:`~vibctl.estimation.ekf.MillEKF` compiles its native sample from, re-exported here
with unchanged names and signatures:

* :func:`ekf_predict` -- the EKF prior ``z = phi(z, u, p)``, ``P = F P F' + Q`` on
  :func:`vibctl.estimation.ekf_numerics.augmented_step_function` (exact Jacobian);
* :func:`ekf_update` -- the masked measurement update (sequential scalar updates of the
  independent readings: the Joseph form for the optimal gain, symmetric by construction);
* :func:`ekf_gate`, :func:`ekf_mean`, :func:`load_feedforward_function`;
* :func:`ekf_sample` -- one whole sample of the filter (queue through the measurement
  delay, prediction, stale check, gate, update, bound check, forward prediction).

The control law is defined here:

* :func:`lqr_law` -- one call of :class:`vibctl.controllers.lqr.LQRController`:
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

from vibctl.estimation.ekf_numerics import (SampleLayout, ekf_gate, ekf_mean, ekf_predict, ekf_sample, ekf_update,
                             load_feedforward_function, lower_index)

__all__ = ["ekf_predict", "ekf_update", "ekf_mean", "ekf_gate", "ekf_sample", "SampleLayout",
           "load_feedforward_function", "lower_index", "lqr_law", "LawSizes"]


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
    ``u_off_target``, ``live`` (per plant input 0/1: 0 for an input held at zero in this
    configuration, a looper of a gap without strip; its offset is zeroed).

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
    ref_target, u_off_target, live = S("ref_target", nx), S("u_off_target", nu), S("live", nu)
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
    uo_new = live * ca.if_else(mv, ca.if_else(done, u_off_target, uo1), u_off)
    moving_new = ca.if_else(mv, 1 - done, 0)
    u = uo_new + ca.mtimes(Sel, applied)
    ins = [x, ref, c, w, d, u_off, moving, M, Bc, lo, hi, ffL, ffH, ffW, Kw, has_ff, Sd, delay, Sel, ref_target,
           u_off_target, live]
    names = ["x", "ref", "c", "w", "d", "u_off", "moving", "M", "Bc", "lo", "hi", "ffL", "ffH", "ffW", "Kw", "has_ff",
             "Sd", "delay", "Sel", "ref_target", "u_off_target", "live"]
    return ca.Function(name, ins, [u, ref_new, c_new, w_new, uo_new, moving_new, saturated], names,
                       ["u", "ref_next", "c_next", "w_next", "u_off_next", "moving_next", "saturated"], {"cse": True})
