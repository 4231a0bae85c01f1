"""Nonlinear model-predictive damping controllers: ``nmpc-drive`` and ``nmpc-tension``.

Both controllers solve, every sample, the same kind of optimal control problem
(OCP) on a prediction model extracted from the plant of :func:`vibctl.model.build_model`::

    min   sum_k ||r(z_k, u_k, u_{k-1})||^2 + rho_1 1's_k + rho_2 ||s_k||^2 + ||z_N - z_eq||^2_S
    s.t.  z_{k+1} = F(z_k, u_k)                    (RK4 of the nonlinear model, dt = 1 ms)
          lb <= c(z_k, u_k) <= ub                  (hard: torque, torque rate)
          lb - s_k <= c_soft(z_k, u_k) <= ub + s_k (soft: tension band, looper angle)
          u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= du_max
          z_0 = measured state

transcribed by multiple shooting.  ``r`` holds the torsional motion (shaft-torque
oscillation about its equilibrium value and the twist rate), speed tracking,
tension tracking, input size and input rate; ``S`` is the Riccati solution of the
LQR problem with the same weights at the trim (:func:`vibctl.controllers.lqr.dlqr`),
``z_eq`` the equilibrium of the prediction model under the current schedule
(a few Levenberg-Marquardt steps in compiled code).

Two solver paths share one transcription:

* ``solver="rti"`` (default, real time): SQP real-time iteration.  One structured
  QP (Gauss-Newton Hessian) per sample, warm-started by shifting the previous plan.
  The step is split into a *preparation* (linearize the OCP at the shifted plan,
  assemble the QP: one compiled call, done right after the feedback of the
  previous sample) and a *feedback* (insert the measured state, solve the QP: one
  call).  Both calls are CasADi functions compiled by gcc (:func:`vibctl.codegen.compiled`,
  cached on disk); HPIPM's Riccati interior-point method is the default QP solver
  (``qp_solver`` also accepts ``qrqp``, ``osqp``, ``daqp``, ``fatrop``, ``qpoases``).
* ``solver="ipopt"`` (reference): the same NLP solved to convergence by IPOPT.

``solver="lqr"`` applies only the fallback law (the LQR of the same weights).

Robustness: if the QP fails (solver status, primal infeasibility of the returned
step, a non-finite value) or, with ``time_budget`` set, the step is late, the
controller applies the next input of the previous plan (shifted plan) while one
is left, else the LQR law; every such sample counts in ``stats()["fallbacks"]``.
The returned input is always finite and inside the input and rate bounds.

Examples
--------
>>> from vibctl.presets import load_preset
>>> from vibctl.model import build_model
>>> from vibctl.scenarios import get_scenario
>>> from vibctl.simulate import simulate
>>> m = build_model(load_preset("csp-f2-f4"))
>>> r = simulate(m, get_scenario("impact"), NMPCDrive(), duration=0.3)   # doctest: +SKIP
>>> r.status                                                                # doctest: +SKIP
'ok'
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.sparse

from ..codegen import cache_dir, compiled, have_compiler
from ..model import STAND_STATES
from ..params import ParameterError
from .lqr import dlqr

__all__ = [
    "NMPCDrive",
    "NMPCTension",
    "PredictionModel",
    "ShootingOCP",
    "OCPSolution",
    "drive_prediction_model",
    "tension_prediction_model",
    "QP_SOLVERS",
    "available_qp_solvers",
]

QP_SOLVERS = ("hpipm", "qrqp", "osqp", "daqp", "fatrop", "qpoases")
_STRUCTURED = ("hpipm", "fatrop")  # solvers told the OCP structure (N, nx, nu, ng)
_CASADI_DIR = os.path.dirname(ca.__file__)


def available_qp_solvers() -> tuple[str, ...]:
    """The QP solvers of :data:`QP_SOLVERS` this CasADi build provides."""
    out = []
    for s in QP_SOLVERS:
        try:
            if ca.has_conic(s):
                out.append(s)
        except Exception:  # pragma: no cover - plugin loader errors
            pass
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# prediction models
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PredictionModel:
    """A continuous-time prediction model with the cost and constraint pieces of an NMPC.

    All functions take physical (SI) values.  ``theta`` is the parameter vector
    held over the horizon (``[x_meas, p, d]``: the measured plant state, the
    schedule and the load-torque disturbances, see :meth:`theta`).

    Attributes
    ----------
    f : ``(z, u, theta) -> dz/dt``.
    residual : ``(z, u, u_prev, theta, z_eq) -> r``, weighted, dimensionless; the stage cost is ``||r||^2``.
    constraint : ``(z, u, theta) -> c``, dimensionless rows with bounds ``c_lb``, ``c_ub``;
        rows with ``c_soft`` are softened by slacks.
    equilibrium : ``theta -> z_eq``, the steady state of ``f`` with ``u = 0``.
    u_lb, u_ub, du_rate : input bounds (input units) and the largest input rate (input units per s).
    z_scale, z_offset, u_scale : scaling of the QP variables ``z = z_offset + z_scale * z_s``.
    z_index : plant-state indices of the first ``nz - n_aux`` entries of ``z``.
    u_index : plant-input indices of ``u``.
    n_aux, aux_tau, n_int, lines : the last ``n_aux`` entries of ``z`` are kept by the
        controller: ``n_int`` leaky integrals of the inputs, ``d(xi)/dt = u - xi / aux_tau``
        (their cost makes steady trims expensive: the basic automation, not the damping
        controller, holds the operating point, while the oscillating damping action stays
        cheap), then two oscillator states per disturbance line (initialized by a
        :class:`LineObserver` from the estimated load-torque disturbance).
    """

    name: str
    f: ca.Function
    residual: ca.Function
    constraint: ca.Function
    c_lb: np.ndarray
    c_ub: np.ndarray
    c_soft: np.ndarray
    equilibrium: ca.Function
    u_lb: np.ndarray
    u_ub: np.ndarray
    du_rate: np.ndarray
    z_scale: np.ndarray
    z_offset: np.ndarray
    u_scale: np.ndarray
    z_index: np.ndarray
    u_index: np.ndarray
    z_names: tuple
    u_names: tuple
    n_x: int  # plant states
    n_p: int  # schedule entries
    n_d: int  # disturbance entries
    n_u_plant: int
    key: str = ""  # identifies the model and options (compiled-code cache)
    n_aux: int = 0  # trailing states of z kept by the controller: input integrals, then line oscillators
    aux_tau: float = 1.0  # time constant of the input integrals: d(xi)/dt = u - xi / aux_tau (s)
    n_int: int = 0  # number of input integrals among the aux states
    lines: tuple = ()  # disturbance internal model: angular frequencies (rad/s), two states each

    @property
    def nz(self) -> int:
        return int(self.z_scale.size)

    @property
    def nu(self) -> int:
        return int(self.u_scale.size)

    @property
    def ntheta(self) -> int:
        return self.n_x + self.n_p + self.n_d

    def theta(self, x: np.ndarray, p: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Parameter vector ``[x, p, d]`` (``d`` defaults to zero)."""
        dd = np.zeros(self.n_d) if d is None else np.asarray(d, dtype=float).ravel()
        return np.concatenate([np.asarray(x, dtype=float).ravel(), np.asarray(p, dtype=float).ravel(), dd])


def _levenberg_marquardt(res: ca.Function, z0: ca.Function, n_theta: int, scale: np.ndarray, n_iter: int,
                         lam: float = 1e-9, max_step: float = 20.0) -> ca.Function:
    """``theta -> z``: ``n_iter`` Levenberg-Marquardt steps on ``res(z, theta) = 0`` from ``z0(theta)``.

    Variables and equations are scaled by ``scale`` (z in units of ``scale``, f in
    ``scale`` per second); ``lam`` damps directions the equations leave free (they
    stay at ``z0``), as the least-squares step of :func:`vibctl.trim.trim` does.
    The residual Jacobian is sparse scalar code, the normal equations are solved by
    a sparse LDL factorization (compact generated code for the whole-mill model).
    """
    nz = scale.size
    z = ca.SX.sym("z", nz)
    th = ca.SX.sym("theta", n_theta)
    r = res(z, th) / ca.DM(scale)
    J = ca.jacobian(r, z) @ ca.diag(ca.DM(scale))
    rj = ca.Function("lm_rj", [z, th], [r, J])
    TH = ca.MX.sym("theta", n_theta)
    Z0 = z0(TH)
    Z = Z0
    for _ in range(n_iter):
        rv, Jv = rj(Z, TH)
        H = ca.mtimes(Jv.T, Jv) + lam * ca.MX.eye(nz)
        dz = ca.solve(H, ca.mtimes(Jv.T, rv), "ldl")
        # trust region: at most max_step scale units per step (far from equilibrium the
        # linearization is poor and a full step can leave the model's domain)
        dz = dz / ca.fmax(1.0, ca.mmax(ca.fabs(dz)) / max_step)
        Z = Z - ca.DM(scale) * dz
    s = ca.sum1(Z)
    Z = ca.if_else(s - s == 0, Z, Z0)  # a non-finite result falls back to the starting point
    return ca.Function("equilibrium", [TH], [Z], ["theta"], ["z_eq"])


def _sub_expr(vec, idx, values):
    """``vec`` with entries ``idx`` replaced by ``values`` (SX)."""
    out = [vec[i] for i in range(vec.shape[0])]
    for j, i in enumerate(idx):
        out[int(i)] = values[j]
    return ca.vertcat(*out)


DRIVE_WEIGHTS = {
    # stage residuals (weight, physical scale): cost = (weight * value / scale)^2.  Tuned on the
    # nonlinear csp-f2-f4 impact and tail-out runs: a stiff twist-rate weight is what damps the
    # torsional mode; the speed loop keeps the speed, so its weight is small; the trim integral
    # keeps the operating point to the basic automation.
    "shaft_torque": (1.0, 5.0e4),  # N m: shaft-torque deviation from its equilibrium value
    "twist_rate": (1.0, 0.02),  # rad/s: omega_M / n - omega_L
    "speed": (1.0, 10.0),  # rad/s: roll-speed deviation from the equilibrium speed
    "input": (1.0, 1.0e6),  # N m: torque trim
    "input_rate": (1.0, 3.0e5),  # N m per sample
    "input_integral": (1.0, 5.0e3),  # N m s: leaky integral of the trim (no steady trims)
    "regularization": 1e-3,  # on every scaled state deviation from equilibrium
}
AUX_TAU = 0.2  # s: time constant of the input integrals
LINE_SCALE = 1.0e4  # N m: scale of the disturbance-line states


def tooth_line_frequencies(model, stand: str) -> tuple[float, ...]:
    """Angular frequencies (rad/s) ``(z_a -+ 1) omega_r`` of the stand's spindle-tooth force lines.

    ``P (1 + kappa cos(w_r t) cos(z_a w_r t))`` holds exactly these two lines; a stand
    with ``kappa = 0`` has none.
    """
    sp = model.mill.stand(stand)
    if sp.kappa <= 0 or sp.z_a <= 1:
        return ()
    w_r = float(model.nominal_schedule[model.schedule_index(f"{stand}.omega_ref")]) / sp.gear_ratio
    return ((sp.z_a - 1) * w_r, (sp.z_a + 1) * w_r)


def drive_prediction_model(model, stand: str | None = None, weights: dict | None = None,
                           u_max: float | None = None, torque_margin: float = 0.95,
                           lines=None, n_newton: int = 3) -> PredictionModel:
    """One-stand drive prediction model for :class:`NMPCDrive`, extracted from ``model``.

    The states are the stand's ``twist``, ``omega_M``, ``omega_L``, ``motor_torque``
    and ``speed_int``, the input its ``torque_trim``.  The right-hand side is the
    plant's own (``model.f``) with every other plant state frozen at its measured
    value (strip tensions, looper states, neighbour stands: "held over the
    horizon"), the excitation off and the load-torque disturbance (N m, from an
    estimator) added to the stand's load torque: its slow part ``d`` held, its
    spindle-tooth lines predicted by an internal model (harmonic oscillators at the
    line frequencies, started from :class:`LineObserver`'s estimate), so that the
    controller can counteract the forcing it sees coming.

    ``z = [twist, omega_M, omega_L, motor_torque, speed_int, xi, c_1, s_1, ...]``:
    the drive states, the leaky integral ``xi`` of the trim and the line oscillators.

    Parameters
    ----------
    model : :class:`vibctl.model.MillModel`.
    stand : stand name (default: the mill's pivot).
    weights : overrides of :data:`DRIVE_WEIGHTS`.
    u_max : torque-trim bound in N m (default ``0.25 T_M_max``).
    torque_margin : the torque reference and the torque rate are kept within this
        fraction of the drive's ``T_M_max`` and ``dT_M_max``, in (0, 1].
    lines : angular frequencies (rad/s) of the disturbance internal model (default the
        stand's tooth lines, :func:`tooth_line_frequencies`; ``()`` for none).
    n_newton : Levenberg-Marquardt steps of the equilibrium solve.

    Returns
    -------
    PredictionModel
    """
    stand = stand or model.mill.pivot
    if stand not in model.stands:
        raise ParameterError(f"stand={stand!r} is not a stand of {model.mill.name}; valid: {', '.join(model.stands)}")
    if not 0 < torque_margin <= 1:
        raise ParameterError(f"torque_margin={torque_margin!r} out of range; valid (0, 1]")
    w = dict(DRIVE_WEIGHTS)
    for k, v in (weights or {}).items():
        if k not in w:
            raise ParameterError(f"unknown weight {k!r}; valid: {', '.join(w)}")
        w[k] = v
    sp = model.mill.stand(stand)
    idx = np.array([model.index(f"{stand}.{s}") for s in STAND_STATES])
    iu = np.array([model.input_index(f"{stand}.torque_trim")])
    i_exc = model.schedule_index("excitation")
    nx, nu_p, np_ = model.nx, model.nu, model.np_
    n_d = 1
    tau = AUX_TAU
    lines = tooth_line_frequencies(model, stand) if lines is None else tuple(float(x) for x in lines)
    for x in lines:
        if not (math.isfinite(x) and 0 < x < math.pi / 1e-4):
            raise ParameterError(f"lines: {x!r} rad/s out of range; valid (0, pi / 1e-4)")
    nl = len(lines)
    nz = 6 + 2 * nl
    z = ca.SX.sym("z", nz)  # 5 drive states, the torque-trim integral, the line oscillators
    u = ca.SX.sym("u", 1)
    up = ca.SX.sym("u_prev", 1)
    th = ca.SX.sym("theta", nx + np_ + n_d)
    zeq = ca.SX.sym("z_eq", nz)
    xm, p, d = th[:nx], th[nx:nx + np_], th[nx + np_]
    p0 = _sub_expr(p, [i_exc], [0.0])

    def plant(zz, uu):
        x_full = _sub_expr(xm, idx, [zz[i] for i in range(5)])
        u_full = _sub_expr(ca.SX.zeros(nu_p), iu, [uu[0]])
        return x_full, u_full

    xf, uf = plant(z, u)
    xdot = model.f(xf, uf, p0, 0.0)[idx.tolist()]
    d_lines = sum(z[6 + 2 * i] for i in range(nl)) if nl else 0
    xdot[2] -= (d + d_lines) / sp.J_L  # omega_L: disturbance load torque (slow part + lines)
    osc = []
    for i, wl in enumerate(lines):  # c' = w s, s' = -w c: the line c = A cos(w t + phi)
        osc += [wl * z[7 + 2 * i], -wl * z[6 + 2 * i]]
    xdot = ca.vertcat(xdot, u - z[5] / tau, *osc)
    f = ca.Function("drive_f", [z, u, th], [xdot], ["z", "u", "theta"], ["zdot"])
    yv = model.y(xf, uf, p0, 0.0)
    T_ML = yv[model.output_index(f"{stand}.shaft_torque")]
    T_ref = yv[model.output_index(f"{stand}.torque_ref")]
    xf_eq, _ = plant(zeq, ca.SX.zeros(1))
    T_ML_eq = model.y(xf_eq, ca.DM.zeros(nu_p), p0, 0.0)[model.output_index(f"{stand}.shaft_torque")]
    n = sp.gear_ratio
    z_scale = np.concatenate([np.asarray(model.state_scale)[idx], [w["input_integral"][1]],
                              np.full(2 * nl, LINE_SCALE)])
    wt = lambda k: w[k][0] / w[k][1]  # noqa: E731
    r = ca.vertcat(
        wt("shaft_torque") * (T_ML - T_ML_eq),
        wt("twist_rate") * (z[1] / n - z[2]),
        wt("speed") * (z[2] - zeq[2]),
        wt("input") * u,
        wt("input_rate") * (u - up),
        wt("input_integral") * z[5],
        w["regularization"] * (z[:6] - zeq[:6]) / ca.DM(z_scale[:6]),  # not the (uncontrollable) lines
    )
    residual = ca.Function("drive_r", [z, u, up, th, zeq], [r], ["z", "u", "u_prev", "theta", "z_eq"], ["r"])
    T_lim = torque_margin * sp.T_M_max
    dT_lim = torque_margin * sp.dT_M_max
    c = ca.vertcat(T_ref / T_lim, xdot[3] / dT_lim)
    constraint = ca.Function("drive_c", [z, u, th], [c], ["z", "u", "theta"], ["c"])
    # equilibrium with u = 0 from the measured drive state
    res = ca.Function("drive_eq_res", [z, th], [f(z, 0.0, th)])
    guess = ca.Function("drive_eq_guess", [th], [ca.vertcat(xm[idx.tolist()], ca.DM.zeros(1 + 2 * nl))])
    equilibrium = _levenberg_marquardt(res, guess, th.numel(), z_scale, n_newton)
    umax = 0.25 * sp.T_M_max if u_max is None else float(u_max)
    if not (math.isfinite(umax) and umax > 0):
        raise ParameterError(f"u_max={u_max!r} N m out of range; valid (0, inf)")
    z_off = np.zeros(nz)  # no trim-dependent constants in the generated code: one build per model
    key = hashlib.sha1(repr((model.mill, stand, w, umax, torque_margin, n_newton, tau, lines)).encode()).hexdigest()
    return PredictionModel(
        name=f"drive_{stand}",
        f=f,
        residual=residual,
        constraint=constraint,
        c_lb=-np.ones(2),
        c_ub=np.ones(2),
        c_soft=np.zeros(2, dtype=bool),
        equilibrium=equilibrium,
        u_lb=np.array([-umax]),
        u_ub=np.array([umax]),
        du_rate=np.array([torque_margin * sp.dT_M_max]),
        z_scale=z_scale,
        z_offset=z_off,
        u_scale=np.asarray(model.input_scale)[iu],
        z_index=idx,
        u_index=iu,
        z_names=tuple(f"{stand}.{s}" for s in STAND_STATES) + (f"{stand}.torque_trim_integral",)
        + tuple(f"{stand}.line{i}_{c}" for i in range(nl) for c in ("cos", "sin")),
        u_names=(f"{stand}.torque_trim",),
        n_x=nx,
        n_p=np_,
        n_d=n_d,
        n_u_plant=nu_p,
        key=key[:16],
        n_aux=1 + 2 * nl,
        aux_tau=tau,
        n_int=1,
        lines=lines,
    )


TENSION_WEIGHTS = {
    # stage residuals (weight, physical scale): cost = (weight * value / scale)^2.  Tuned on the
    # nonlinear csp-f2-f4 steady and tail-out runs; the tension channel's authority, not the
    # weights, limits the damping (DESIGN section 5).
    "shaft_torque": (1.0, 5.0e3),  # N m: pivot-stand shaft-torque deviation from equilibrium
    "twist_rate": (1.0, 0.05),  # rad/s: pivot-stand omega_M / n - omega_L
    "tension": (1.0, 3.0e6),  # Pa: gap tension deviation from its set point (5 % of 60 MPa)
    "looper_angle": (1.0, 0.05),  # rad: looper angle deviation from its set point
    "looper_input": (1.0, 2.0e4),  # N m: looper torque trim
    "speed_input": (1.0, 0.01),  # fraction of the stand's speed reference: speed trim
    "input_rate": (1.0, 0.05),  # per sample, as a fraction of the input's bound
    "regularization": 1e-3,
}


def tension_prediction_model(model, inputs=None, weights: dict | None = None,
                             tension_band: float = 0.10, looper_range: float = math.radians(10.0),
                             looper_max: float | None = None, speed_trim_max: float = 0.02,
                             n_newton: int = 2) -> PredictionModel:
    """Whole-mill prediction model for :class:`NMPCTension` (``model.f`` with the excitation off).

    The inputs are the loopers' torque trims and the speed-reference trims of the
    pivot stand's neighbours (the tension actuators; the pivot's own motor is not
    used).  The cost weighs the pivot stand's torsional motion, the gap tensions
    and looper angles against their set points, input size and rate; the tension
    band and the looper angle range are soft constraints.

    Parameters
    ----------
    model : :class:`vibctl.model.MillModel` with at least one gap.
    inputs : plant input names (default: every ``G.looper_torque`` and the pivot's neighbours' ``S.speed_trim``).
    weights : overrides of :data:`TENSION_WEIGHTS`.
    tension_band : allowed relative tension deviation, in (0, 1).
    looper_range : allowed looper angle deviation in rad, in (0, 1].
    looper_max : looper torque-trim bound in N m (default ``min(1e5, T_lp_max / 2)``: a looper
        motor of the usual 1e5 N m class, headroom left for the tension-holding feedforward).
    speed_trim_max : speed-trim bound as a fraction of the stand's speed reference, in (0, 0.2].
    n_newton : Levenberg-Marquardt steps of the equilibrium solve.

    Returns
    -------
    PredictionModel
    """
    mill = model.mill
    if not mill.gaps:
        raise ParameterError(f"preset {mill.name} has no strip gaps: nmpc-tension needs a multi-stand mill")
    if not 0 < tension_band < 1:
        raise ParameterError(f"tension_band={tension_band!r} out of range; valid (0, 1)")
    if not 0 < looper_range <= 1:
        raise ParameterError(f"looper_range={looper_range!r} rad out of range; valid (0, 1]")
    if not 0 < speed_trim_max <= 0.2:
        raise ParameterError(f"speed_trim_max={speed_trim_max!r} out of range; valid (0, 0.2]")
    w = dict(TENSION_WEIGHTS)
    for k, v in (weights or {}).items():
        if k not in w:
            raise ParameterError(f"unknown weight {k!r}; valid: {', '.join(w)}")
        w[k] = v
    names = mill.stand_names
    ip = names.index(mill.pivot)
    if inputs is None:
        inputs = [f"{g.name}.looper_torque" for g in mill.gaps if g.looper is not None]
        inputs += [f"{names[j]}.speed_trim" for j in (ip - 1, ip + 1) if 0 <= j < len(names)]
    inputs = list(inputs)
    for n in inputs:
        if n not in model.input_names:
            raise ParameterError(f"unknown input {n!r}; valid: {', '.join(model.input_names)}")
        if n.endswith("torque_trim") and n.split(".")[0] == mill.pivot:
            raise ParameterError(f"input {n!r} is the pivot's own motor: nmpc-tension acts through tension only")
    iu = np.array([model.input_index(n) for n in inputs])
    nx, nu_p, np_ = model.nx, model.nu, model.np_
    nz, nu = nx, len(inputs)
    n_d = len(names)
    z = ca.SX.sym("z", nz)
    u = ca.SX.sym("u", nu)
    up = ca.SX.sym("u_prev", nu)
    th = ca.SX.sym("theta", nx + np_ + n_d)
    zeq = ca.SX.sym("z_eq", nz)
    xm, p, d = th[:nx], th[nx:nx + np_], th[nx + np_:]
    p0 = _sub_expr(p, [model.schedule_index("excitation")], [0.0])
    u_full = _sub_expr(ca.SX.zeros(nu_p), iu, [u[i] for i in range(nu)])
    xdot = model.f(z, u_full, p0, 0.0)
    wl = [model.index(f"{s.name}.omega_L") for s in mill.stands]
    xdot = _sub_expr(xdot, wl, [xdot[j] - d[i] / mill.stands[i].J_L for i, j in enumerate(wl)])
    f = ca.Function("tension_f", [z, u, th], [xdot], ["z", "u", "theta"], ["zdot"])
    piv = mill.stand(mill.pivot)
    yv = model.y(z, u_full, p0, 0.0)
    i_T = model.output_index(f"{mill.pivot}.shaft_torque")
    T_ML = yv[i_T]
    T_ML_eq = model.y(zeq, ca.DM.zeros(nu_p), p0, 0.0)[i_T]
    z_scale = np.asarray(model.state_scale)
    wt = lambda k: w[k][0] / w[k][1]  # noqa: E731
    iwM, iwL = model.index(f"{mill.pivot}.omega_M"), model.index(f"{mill.pivot}.omega_L")
    res = [wt("shaft_torque") * (T_ML - T_ML_eq), wt("twist_rate") * (z[iwM] / piv.gear_ratio - z[iwL])]
    cons, clb, cub = [], [], []
    for g in mill.gaps:
        pres = p[model.schedule_index(f"{g.name}.present")]
        sig = z[model.index(f"{g.name}.tension")]
        res.append(wt("tension") * pres * (sig - g.sigma_ref))
        cons.append(pres * (sig - g.sigma_ref) / (tension_band * g.sigma_ref))
        if g.looper is not None:
            th_l = z[model.index(f"{g.name}.looper_angle")]
            res.append(wt("looper_angle") * pres * (th_l - g.looper.theta_ref))
            cons.append(pres * (th_l - g.looper.theta_ref) / looper_range)
    u_lb, u_ub, du_rate, u_unit = [], [], [], []
    for n in inputs:
        owner, kind = n.split(".")[0], n.split(".")[-1]
        if kind == "looper_torque":
            lp = mill.gap(owner).looper
            bound = min(1e5, 0.5 * lp.T_lp_max) if looper_max is None else float(looper_max)
            unit = w["looper_input"][1]
            rate = 100.0 * bound  # full trim in 10 ms (the looper's current loop is fast)
        else:
            s = mill.stand(owner)
            w_ref = model.nominal_schedule[model.schedule_index(f"{owner}.omega_ref")]
            bound = speed_trim_max * w_ref
            unit = w["speed_input"][1] * w_ref
            rate = 20.0 * bound  # full trim in 50 ms
            del s
        if not (math.isfinite(bound) and bound > 0):
            raise ParameterError(f"bound of input {n!r} = {bound!r} must be finite and > 0")
        u_lb.append(-bound)
        u_ub.append(bound)
        du_rate.append(rate)
        u_unit.append(unit)
    u_unit = np.array(u_unit)
    w_in = np.array([w["looper_input"][0] if n.endswith("looper_torque") else w["speed_input"][0] for n in inputs])
    res += [w_in * u / ca.DM(u_unit)]
    res += [w["input_rate"][0] / w["input_rate"][1] * (u - up) / ca.DM(np.array(u_ub))]
    res += [w["regularization"] * (z - zeq) / ca.DM(z_scale)]
    r = ca.vertcat(*res)
    residual = ca.Function("tension_r", [z, u, up, th, zeq], [r], ["z", "u", "u_prev", "theta", "z_eq"], ["r"])
    c = ca.vertcat(*cons)
    constraint = ca.Function("tension_c", [z, u, th], [c], ["z", "u", "theta"], ["c"])
    resf = ca.Function("tension_eq_res", [z, th], [f(z, ca.DM.zeros(nu), th)])
    guess = ca.Function("tension_eq_guess", [th], [xm])
    equilibrium = _levenberg_marquardt(resf, guess, th.numel(), z_scale, n_newton, lam=1e-6)
    z_off = np.zeros(nz)
    key = hashlib.sha1(repr((model.mill, inputs, w, tension_band, looper_range, looper_max, speed_trim_max,
                             n_newton)).encode()).hexdigest()
    nc = int(c.numel())
    return PredictionModel(
        name="tension",
        f=f,
        residual=residual,
        constraint=constraint,
        c_lb=-np.ones(nc),
        c_ub=np.ones(nc),
        c_soft=np.ones(nc, dtype=bool),
        equilibrium=equilibrium,
        u_lb=np.array(u_lb),
        u_ub=np.array(u_ub),
        du_rate=np.array(du_rate),
        z_scale=z_scale,
        z_offset=z_off,
        u_scale=np.array(u_ub) * 0.1,
        z_index=np.arange(nx),
        u_index=iu,
        z_names=tuple(model.state_names),
        u_names=tuple(inputs),
        n_x=nx,
        n_p=np_,
        n_d=n_d,
        n_u_plant=nu_p,
        key=key[:16],
    )



@dataclass
class OCPSolution:
    """A solved (or iterated) OCP: inputs ``u`` (N, nu), states ``z`` (N+1, nz) in SI units."""

    u: np.ndarray
    z: np.ndarray
    cost: float
    success: bool
    iterations: int
    w: np.ndarray = field(repr=False, default=None)



# ----------------------------------------------------------------------------------------------
# native code: CasADi functions called through ctypes, HPIPM's OCP-QP interior-point solver
# ----------------------------------------------------------------------------------------------

_BIG = 1e10  # stands for an infinite bound in QP data (masked out for HPIPM)


def native_library(f: ca.Function, flags: tuple[str, ...] = ("-O3", "-march=native")) -> Path | None:
    """Shared library of the C code CasADi generates for ``f`` (built once with gcc, cached on disk).

    Same cache folder and policy as :func:`vibctl.codegen.compiled`, but returns the
    library path so that the hot path can call it through ``ctypes`` without
    CasADi's Python call overhead (~15 us per call).  ``None`` without a compiler,
    with ``VIBCTL_NO_CODEGEN`` set or if the build fails.
    """
    if not have_compiler() or os.environ.get("VIBCTL_NO_CODEGEN"):
        return None
    try:
        cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False, "casadi_int": "long long int"})
        cg.add(f)
        src = cg.dump()
    except Exception:
        return None
    key = hashlib.sha1((src + " ".join(flags) + ca.__version__).encode()).hexdigest()[:16]
    lib = cache_dir() / f"nmpc_{f.name()}_{key}.so"
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory() as tmp:
        c_file = Path(tmp) / f"{f.name()}.c"
        c_file.write_text(src)
        tmp_lib = Path(tmp) / lib.name
        cc = os.environ.get("CC", "gcc")
        r = subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file), "-lm"],
                           capture_output=True, text=True)
        if r.returncode != 0 and "-march=native" in flags:
            r = subprocess.run([cc, "-O3", "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file), "-lm"],
                               capture_output=True, text=True)
        if r.returncode != 0:
            return None
        fd, part = tempfile.mkstemp(dir=cache_dir(), suffix=".part")
        os.close(fd)
        shutil.copyfile(tmp_lib, part)
        os.replace(part, lib)
    return lib


_c_dbl_p = ctypes.POINTER(ctypes.c_double)


def _ptr(a: np.ndarray, offset: int = 0):
    return ctypes.cast(a.ctypes.data + 8 * offset, _c_dbl_p)


class NativeFunction:
    """Call a CasADi function with dense vector inputs and outputs through ``ctypes``.

    The inputs are copied into preallocated buffers (``inputs[i][:] = ...`` or
    :meth:`__call__`), the outputs land in preallocated arrays ``outputs``;
    without a native library the CasADi function itself is called.
    """

    def __init__(self, f: ca.Function, lib: Path | None):
        self.f = f
        self.inputs = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.outputs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"{f.name()}: input {i} must be dense")
        self.native = lib is not None
        if not self.native:
            return
        self._lib = ctypes.CDLL(str(lib))
        name = f.name()
        work = getattr(self._lib, f"{name}_work")
        ll = ctypes.c_longlong
        sz = [ll(), ll(), ll(), ll()]
        work(*[ctypes.byref(v) for v in sz])
        n_arg, n_res, n_iw, n_w = (max(int(v.value), 1) for v in sz)
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._arg = (_c_dbl_p * n_arg)()
        self._res = (_c_dbl_p * n_res)()
        for i, a in enumerate(self.inputs):
            self._arg[i] = _ptr(a)
        for i, a in enumerate(self.outputs):
            self._res[i] = _ptr(a)
        getattr(self._lib, f"{name}_incref")()
        self._fn = getattr(self._lib, name)
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._args = (ctypes.addressof(self._arg), ctypes.addressof(self._res), self._iw.ctypes.data,
                      self._w.ctypes.data, 0)

    def set_input(self, i: int, buf: np.ndarray) -> None:
        """Make input ``i`` read from ``buf`` (float64, contiguous, right size): no copy per call."""
        if buf.size != self.inputs[i].size or buf.dtype != np.float64 or not buf.flags.c_contiguous:
            raise ValueError("input buffer of the wrong size or type")
        self.inputs[i] = buf
        if self.native:
            self._arg[i] = _ptr(buf)

    def set_output(self, i: int, buf: np.ndarray) -> None:
        """Make output ``i`` write into ``buf`` (float64, contiguous, right size) from now on."""
        if buf.size != self.outputs[i].size or buf.dtype != np.float64 or not buf.flags.c_contiguous:
            raise ValueError("output buffer of the wrong size or type")
        self.outputs[i] = buf
        if self.native:
            self._res[i] = _ptr(buf)

    def run(self) -> int:
        """Evaluate with the current input buffers; returns 0 on success."""
        if self.native:
            return self._fn(*self._args)
        try:
            out = self.f.call([ca.DM(a) for a in self.inputs])
        except RuntimeError:
            return 1
        for buf, o in zip(self.outputs, out):
            buf[:] = np.asarray(o).ravel()
        return 0

    def __call__(self, *inputs) -> np.ndarray:
        for buf, v in zip(self.inputs, inputs):
            buf[:] = v
        if self.run() != 0:
            for o in self.outputs:
                o[:] = np.nan
        return self.outputs[0]


def _hpipm_library():
    for name in ("libhpipm.so", "libhpipm.dylib", "hpipm.dll"):
        p = os.path.join(_CASADI_DIR, name)
        if os.path.exists(p):
            try:
                return ctypes.CDLL(p)
            except OSError:  # pragma: no cover
                return None
    return None  # pragma: no cover


_HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}


class HpipmQP:
    """HPIPM's OCP-structured QP interior-point solver (the library shipped with CasADi), via ctypes.

    Stage ``k`` has ``nx[k]`` states and ``nu[k]`` controls; the initial state is
    fixed by a box, the controls have boxes (``nbu`` of them, the first ones),
    ``ng[k]`` general constraints.  The QP data are read from one float64 buffer
    whose per-stage layout is given by ``offsets`` (see :meth:`ShootingOCP.layout`),
    so a new QP is one :meth:`load` (``d_ocp_qp_set_all``) and a solve is one
    :meth:`solve` after :meth:`set_x0`.

    Parameters
    ----------
    N, nx, nu, nbu, ng : dimensions (``nx`` is the same at every stage).
    data : the QP data buffer; ``layout`` maps field names (``A B b Q S R q r C D lg ug lbu ubu``)
        to their offsets in ``data``, one per stage.
    lg_mask, ug_mask, ubu_mask : 0 where a bound is absent (one-sided rows, slacks).
    mode : HPIPM mode (``speed_abs``, ``speed``, ``balance``, ``robust``).
    iter_max : interior-point iteration limit (0 forces a failure: used in tests).
    tol : stationarity / equality / inequality / complementarity tolerances.
    """

    def __init__(self, N: int, nx: int, nu: int, nbu: int, ng: int, data: np.ndarray, layout: dict,
                 lg_mask: np.ndarray, ug_mask: np.ndarray, ubu_mask: np.ndarray, mode: str = "speed",
                 iter_max: int = 30, tol: float = 1e-8):
        lib = _hpipm_library()
        if lib is None:  # pragma: no cover
            raise RuntimeError("HPIPM library not found next to CasADi")
        self.lib = lib
        for fn in ("d_ocp_qp_dim_strsize", "d_ocp_qp_dim_memsize", "d_ocp_qp_strsize", "d_ocp_qp_memsize",
                   "d_ocp_qp_sol_strsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_strsize",
                   "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_ipm_ws_memsize"):
            getattr(lib, fn).restype = ctypes.c_size_t
        self.N, self.nx, self.nu = N, nx, nu
        self._keep = []  # keep every buffer handed to C alive

        def buf(nbytes):
            b = np.zeros(int(nbytes) + 128, dtype=np.uint8)
            self._keep.append(b)
            addr = b.ctypes.data
            return ctypes.c_void_p(addr + (-addr) % 64)  # 64-byte aligned

        def ivec(vals):
            a = np.ascontiguousarray(vals, dtype=np.int32)
            self._keep.append(a)
            return a.ctypes.data_as(ctypes.POINTER(ctypes.c_int))

        self.dim = buf(lib.d_ocp_qp_dim_strsize())
        lib.d_ocp_qp_dim_create(N, self.dim, buf(lib.d_ocp_qp_dim_memsize(N)))
        nxv = [nx] * (N + 1)
        nuv = [nu] * N + [0]
        nbxv = [nx] + [0] * N
        nbuv = [nbu] * N + [0]
        ngv = [ng] * N + [0]
        lib.d_ocp_qp_dim_set_all(ivec(nxv), ivec(nuv), ivec(nbxv), ivec(nbuv), ivec(ngv), ivec([0] * (N + 1)),
                                 self.dim)
        self.qp = buf(lib.d_ocp_qp_strsize())
        lib.d_ocp_qp_create(self.dim, self.qp, buf(lib.d_ocp_qp_memsize(self.dim)))
        self.sol = buf(lib.d_ocp_qp_sol_strsize())
        lib.d_ocp_qp_sol_create(self.dim, self.sol, buf(lib.d_ocp_qp_sol_memsize(self.dim)))
        self.arg = buf(lib.d_ocp_qp_ipm_arg_strsize())
        lib.d_ocp_qp_ipm_arg_create(self.dim, self.arg, buf(lib.d_ocp_qp_ipm_arg_memsize(self.dim)))
        lib.d_ocp_qp_ipm_arg_set_default(_HPIPM_MODES[mode], self.arg)
        it = ctypes.c_int(int(iter_max))
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(it), self.arg)
        t = ctypes.c_double(float(tol))
        for fn in ("stat", "eq", "ineq", "comp"):
            getattr(lib, f"d_ocp_qp_ipm_arg_set_tol_{fn}")(ctypes.byref(t), self.arg)
        self.ws = buf(lib.d_ocp_qp_ipm_ws_strsize())
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws, buf(lib.d_ocp_qp_ipm_ws_memsize(self.dim, self.arg)))

        # pointer tables into the data buffer (fixed: the buffer is reused every sample)
        self.data = data
        scratch = np.zeros(max(nx, nu, ng, 1) * 4)
        self._keep += [data, scratch]

        def table(field, n):
            tab = (_c_dbl_p * (N + 1))()
            offsets = layout[field]
            for k in range(n):
                tab[k] = _ptr(data, int(offsets[k]))
            for k in range(n, N + 1):
                tab[k] = _ptr(scratch)
            self._keep.append(tab)
            return tab

        self.x0 = np.zeros(nx)
        self._keep.append(self.x0)
        idx_u = np.arange(nbu, dtype=np.int32)
        idx_x = np.arange(nx, dtype=np.int32)
        self._keep += [idx_u, idx_x]
        iptr = ctypes.POINTER(ctypes.c_int)
        idxbu = (iptr * (N + 1))(*([idx_u.ctypes.data_as(iptr)] * (N + 1)))
        idxbx = (iptr * (N + 1))(*([idx_x.ctypes.data_as(iptr)] * (N + 1)))
        lbx = (_c_dbl_p * (N + 1))(*([_ptr(self.x0)] * (N + 1)))
        nulls = (_c_dbl_p * (N + 1))()
        inulls = (iptr * (N + 1))()
        self._keep += [idxbu, idxbx, lbx, nulls, inulls]
        self._set_all_args = (
            table("A", N), table("B", N), table("b", N), table("Q", N + 1), table("S", N), table("R", N),
            table("q", N + 1), table("r", N), idxbx, lbx, lbx, idxbu, table("lbu", N), table("ubu", N),
            table("C", N), table("D", N), table("lg", N), table("ug", N), nulls, nulls, nulls, nulls, inulls,
            None, nulls, nulls, self.qp)
        # solution tables: dw in the layout of w = [x_0, u_0, x_1, ..., x_N]
        self.dw = np.zeros(N * (nx + nu) + nx)
        self._keep.append(self.dw)
        ut = (_c_dbl_p * (N + 1))(*[_ptr(self.dw, k * (nx + nu) + nx) for k in range(N)], _ptr(scratch))
        xt = (_c_dbl_p * (N + 1))(*[_ptr(self.dw, k * (nx + nu)) for k in range(N + 1)])
        sc = (_c_dbl_p * (N + 1))(*([_ptr(scratch)] * (N + 1)))
        big = np.zeros(2 * (nx + nu + ng) + 8)
        bt = (_c_dbl_p * (N + 1))(*([_ptr(big)] * (N + 1)))
        self._keep += [ut, xt, sc, big, bt]
        self._get_all_args = (self.sol, ut, xt, sc, sc, bt, bt, bt, bt, bt, sc, sc)
        self.load()
        # masks are not touched by set_all: set once
        for k in range(N):
            for fn, m in (("lg", lg_mask), ("ug", ug_mask), ("ubu", ubu_mask)):
                mm = np.ascontiguousarray(m, dtype=float)
                self._keep.append(mm)
                if mm.size:
                    getattr(lib, f"d_ocp_qp_set_{fn}_mask")(k, _ptr(mm), self.qp)
        self._status = ctypes.c_int()
        self._iter = ctypes.c_int()
        self._status_ref = ctypes.byref(self._status)
        self._iter_ref = ctypes.byref(self._iter)
        self._x0p = _ptr(self.x0)
        self._u0 = np.zeros(nu)
        self._u0p = _ptr(self._u0)

    def load(self) -> None:
        """Read the QP data from the data buffer (its current values)."""
        self.lib.d_ocp_qp_set_all(*self._set_all_args)

    def solve(self, dx0: np.ndarray) -> int:
        """Solve with the initial-state step ``dx0``; HPIPM status (0: success)."""
        self.x0[:] = dx0
        lib = self.lib
        lib.d_ocp_qp_set_lbx(0, self._x0p, self.qp)
        lib.d_ocp_qp_set_ubx(0, self._x0p, self.qp)
        lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        lib.d_ocp_qp_ipm_get_status(self.ws, self._status_ref)
        return self._status.value

    def u0(self) -> np.ndarray:
        """First control step of the last solution."""
        self.lib.d_ocp_qp_sol_get_u(0, self.sol, self._u0p)
        return self._u0

    def step(self) -> np.ndarray:
        """The whole primal step ``dw`` of the last solution (layout of ``w``)."""
        self.lib.d_ocp_qp_sol_get_all(*self._get_all_args)
        return self.dw

    @property
    def iterations(self) -> int:
        self.lib.d_ocp_qp_ipm_get_iter(self.ws, self._iter_ref)
        return self._iter.value


# ----------------------------------------------------------------------------------------------
# the multiple-shooting OCP
# ----------------------------------------------------------------------------------------------

_FIELDS = ("A", "B", "b", "Q", "S", "R", "q", "r", "C", "D", "lg", "ug", "lbu", "ubu", "cost")


class ShootingOCP:
    """Multiple-shooting transcription of a :class:`PredictionModel` OCP, built once.

    Decision variables (scaled, see :class:`PredictionModel`): ``w = [zh_0, v_0, zh_1,
    v_1, ..., zh_N]`` with the augmented state ``zh = [z, u_prev]`` (for the input-rate
    cost and bound) and the stage controls ``v = [u, s]`` (``s``: slacks of the soft
    constraints, ``s >= 0``).  Per stage: dynamics ``zh_{k+1} = F(zh_k, v_k)``, path
    rows ``[hard c; c_soft - s <= ub; c_soft + s >= lb; u - u_prev]``.

    The preparation function ``prep(w, theta, shift) -> data`` linearizes the OCP at
    ``w`` (shifted by one sample if ``shift = 1``) and returns the QP in HPIPM's
    per-stage layout (dynamics ``A B b``, Gauss-Newton Hessian ``Q S R``, gradient
    ``q r``, path rows ``C D lg ug``, control bounds ``lbu ubu``; see :attr:`layout`)
    followed by the linearization point ``w_bar`` and its cost.  The same
    transcription gives the NLP solved by IPOPT (:meth:`solve_nlp`).

    Parameters
    ----------
    pm : the prediction model.
    horizon : number of shooting intervals N, in [2, 500].
    dt : sample time of the prediction in s, in [1e-5, 1].
    n_sub : RK4 substeps per sample, in [1, 20].
    soft_l1, soft_l2 : exact (L1) and quadratic penalties on the slacks, per unit of the
        dimensionless constraint row.
    codegen : build native libraries (gcc) of the preparation and helper functions.
    """

    def __init__(self, pm: PredictionModel, horizon: int, dt: float, n_sub: int = 1, soft_l1: float = 1e3,
                 soft_l2: float = 1e2, codegen: bool = True):
        if not (isinstance(horizon, (int, np.integer)) and 2 <= horizon <= 500):
            raise ParameterError(f"horizon={horizon!r} out of range; valid integer [2, 500]")
        if not (isinstance(n_sub, (int, np.integer)) and 1 <= n_sub <= 20):
            raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 20]")
        if not (np.isfinite(dt) and 1e-5 <= dt <= 1.0):
            raise ParameterError(f"dt={dt!r} s out of range; valid [1e-5, 1] s")
        for name, v in (("soft_l1", soft_l1), ("soft_l2", soft_l2)):
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"{name}={v!r} out of range; valid (0, inf)")
        self.pm, self.N, self.dt, self.n_sub = pm, int(horizon), float(dt), int(n_sub)
        self.soft_l1, self.soft_l2 = float(soft_l1), float(soft_l2)
        nz, nu = pm.nz, pm.nu
        self.soft = np.flatnonzero(pm.c_soft)
        self.hard = np.flatnonzero(~pm.c_soft)
        ns = self.soft.size
        self.nzh = nz + nu  # augmented state
        self.nv = nu + ns  # stage controls
        self.nw = self.nzh + self.nv
        self.ng = self.hard.size + 2 * ns + nu
        self.n_w = self.N * self.nw + self.nzh
        self.Dz, self.Du = np.asarray(pm.z_scale, float), np.asarray(pm.u_scale, float)
        self.z_off = np.asarray(pm.z_offset, float)
        self.ulb_s, self.uub_s = pm.u_lb / self.Du, pm.u_ub / self.Du
        self.du_s = pm.du_rate * self.dt / self.Du
        self._build_functions()
        self._build_layout()
        self._build_prep()
        if self.prep.nnz_out(0) != self.n_data:  # pragma: no cover - layout bookkeeping
            raise RuntimeError("internal error: QP data layout does not match the preparation function")
        self.key = hashlib.sha1(repr((pm.key, self.N, self.dt, self.n_sub, self.soft_l1, self.soft_l2)).encode()
                                ).hexdigest()[:16]
        self.libs = {}
        if codegen:
            for name in ("prep", "fast_feedback", "shift", "equilibrium", "rollout"):
                self.libs[name] = native_library(getattr(self, name), _native_flags())
        self._nlp = None
        self._conic = {}

    # -- scaling -------------------------------------------------------------------------------
    def scale_state(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Augmented scaled state ``[(z - z_offset) / z_scale, u_prev / u_scale]``."""
        return np.concatenate([(np.asarray(z, float) - self.z_off) / self.Dz, np.asarray(u_prev, float) / self.Du])

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``(N+1, nz)`` and inputs ``(N, nu)`` in SI units from a scaled ``w``."""
        nz, nu = self.pm.nz, self.pm.nu
        W = np.asarray(w[: self.N * self.nw]).reshape(self.N, self.nw)
        Z = np.vstack([W[:, :nz], np.asarray(w[self.N * self.nw:])[None, :nz]]) * self.Dz + self.z_off
        U = W[:, self.nzh:self.nzh + nu] * self.Du
        return Z, U

    # -- symbolic pieces -----------------------------------------------------------------------
    def _build_functions(self):
        pm = self.pm
        nz, nu, ns = pm.nz, pm.nu, self.soft.size
        zh = ca.SX.sym("zh", self.nzh)
        v = ca.SX.sym("v", self.nv)
        th = ca.SX.sym("theta", pm.ntheta)
        zeq = ca.SX.sym("z_eq", nz)
        Dz, Du = ca.DM(self.Dz), ca.DM(self.Du)
        z = ca.DM(self.z_off) + Dz * zh[:nz]
        up = Du * zh[nz:]
        u = Du * v[:nu]
        s = v[nu:] if ns else ca.SX(0, 1)
        h = self.dt / self.n_sub
        xk = z
        for _ in range(self.n_sub):  # classic RK4, input and parameters held over the sample
            k1 = pm.f(xk, u, th)
            k2 = pm.f(xk + 0.5 * h * k1, u, th)
            k3 = pm.f(xk + 0.5 * h * k2, u, th)
            k4 = pm.f(xk + h * k3, u, th)
            xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        zh_next = ca.vertcat((xk - ca.DM(self.z_off)) / Dz, v[:nu])
        self.F = ca.Function("ocp_F", [zh, v, th], [zh_next], ["zh", "v", "theta"], ["zh_next"])
        r = pm.residual(z, u, up, th, zeq)
        c = pm.constraint(z, u, th)
        rows = [c[int(i)] for i in self.hard]
        lb = [pm.c_lb[i] for i in self.hard]
        ub = [pm.c_ub[i] for i in self.hard]
        for j, i in enumerate(self.soft):
            rows += [c[int(i)] - s[j], c[int(i)] + s[j]]
            lb += [-np.inf, pm.c_lb[i]]
            ub += [pm.c_ub[i], np.inf]
        for j in range(nu):
            rows.append(v[j] - zh[nz + j])
            lb.append(-self.du_s[j])
            ub.append(self.du_s[j])
        G = ca.vertcat(*rows)
        self.g_lb, self.g_ub = np.array(lb, float), np.array(ub, float)
        slack_cost = self.soft_l1 * ca.sum1(s) + self.soft_l2 * ca.sumsqr(s) if ns else ca.SX(0)
        stage_cost = ca.sumsqr(r) + slack_cost
        self.stage_r = ca.Function("ocp_r", [zh, v, th, zeq], [r])
        self.stage_nlp = ca.Function("ocp_stage", [zh, v, th, zeq], [zh_next, G, stage_cost])
        # QP of one stage at a linearization point (Gauss-Newton Hessian), HPIPM layout
        zh1 = ca.SX.sym("zh1", self.nzh)
        y = ca.vertcat(zh, v)
        Jr = ca.densify(ca.jacobian(r, y))
        H = 2 * Jr.T @ Jr + 1e-9 * ca.SX.eye(self.nw)
        g = 2 * Jr.T @ r
        if ns:
            H = H + ca.diag(ca.vertcat(ca.SX.zeros(self.nzh + nu), 2 * self.soft_l2 * ca.SX.ones(ns)))
            g = g + ca.vertcat(ca.SX.zeros(self.nzh + nu), self.soft_l1 + 2 * self.soft_l2 * s)
        nzh = self.nzh
        big = lambda a: ca.DM(np.clip(a, -_BIG, _BIG))  # noqa: E731
        lbu = ca.vertcat(ca.DM(self.ulb_s) - v[:nu], -s) if ns else ca.DM(self.ulb_s) - v[:nu]
        ubu = ca.vertcat(ca.DM(self.uub_s) - v[:nu], _BIG * ca.SX.ones(ns)) if ns else ca.DM(self.uub_s) - v[:nu]
        Jz, Jv = ca.jacobian(zh_next, zh), ca.jacobian(zh_next, v)
        JGz, JGv = ca.jacobian(G, zh), ca.jacobian(G, v)
        # structural sparsity (used by the Riccati recursion; the QP data stay dense per stage)
        self._stage_sp = {"A": Jz.sparsity(), "B": Jv.sparsity(), "C": JGz.sparsity(), "D": JGv.sparsity()}
        pieces = {
            "A": ca.densify(Jz),
            "B": ca.densify(Jv),
            "b": zh_next - zh1,
            "Q": H[:nzh, :nzh],
            "S": H[nzh:, :nzh],
            "R": H[nzh:, nzh:],
            "q": g[:nzh],
            "r": g[nzh:],
            "C": ca.densify(JGz),
            "D": ca.densify(JGv),
            "lg": big(self.g_lb) - G,
            "ug": big(self.g_ub) - G,
            "lbu": lbu,
            "ubu": ubu,
            "cost": stage_cost,
        }
        self._sizes = {k: int(pieces[k].numel()) for k in _FIELDS}
        blk = ca.vertcat(*[ca.vec(pieces[k]) for k in _FIELDS])
        self.stage_qp = ca.Function("ocp_stage_qp", [zh, v, zh1, th, zeq], [blk])
        self.L = int(blk.numel())

    def lqr(self, theta: np.ndarray, z_eq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LQR of the stage cost linearized at the equilibrium ``z_eq`` under ``theta``.

        Returns ``(S, K)`` in scaled augmented coordinates: ``S`` the stabilizing Riccati
        solution (the terminal weight, passed to the preparation at run time, so one
        compiled transcription serves every operating point of a model) and ``K`` the
        gain of the fallback law ``v = -K (zh - zh_eq)``.
        """
        nu = self.pm.nu
        zh = ca.SX.sym("zh", self.nzh)
        v = ca.SX.sym("v", self.nv)
        th = ca.DM(np.asarray(theta, float))
        z_eq = np.asarray(z_eq, float)
        zh0 = self.scale_state(z_eq, np.zeros(nu))
        r = self.stage_r(zh, v, th, ca.DM(z_eq))
        zn = self.F(zh, v, th)
        J = ca.Function("lin", [zh, v], [ca.jacobian(zn, zh), ca.jacobian(zn, v[:nu]), ca.jacobian(r, zh),
                                         ca.jacobian(r, v[:nu])])
        A, B, Jz, Ju = (np.asarray(M, float) for M in J(zh0, np.zeros(self.nv)))
        Q = Jz.T @ Jz + 1e-9 * np.eye(self.nzh)
        R, Nc = Ju.T @ Ju, Jz.T @ Ju
        try:
            K, S = dlqr(A, B, Q, R, Nc)
        except (np.linalg.LinAlgError, ValueError):
            # uncontrollable marginal modes (states of an empty gap): contract them slightly
            K, S = dlqr(A * (1 - 1e-4), B, Q, R, Nc)
        return 0.5 * (S + S.T), K

    def _build_layout(self):
        N, L = self.N, self.L
        off, o = {}, 0
        for k in _FIELDS:
            off[k] = o
            o += self._sizes[k]
        self.layout = {k: np.array([j * L + off[k] for j in range(N)]) for k in _FIELDS}
        n_stage = N * L
        self.layout["Q"] = np.append(self.layout["Q"], n_stage)
        self.layout["q"] = np.append(self.layout["q"], n_stage + self.nzh ** 2)
        self._stage_off = off
        self.off_w = n_stage + self.nzh ** 2 + self.nzh
        self.off_cost = self.off_w + self.n_w
        # Riccati blocks of the equality-constrained QP for a guessed active set (see _riccati_expr)
        nzh, nu = self.nzh, self.pm.nu
        self._ric_sizes = {"K": nu * nzh, "kf": nu, "bh": nzh, "P1": nzh * nzh, "p1": nzh, "act": nu}
        # act: +1 where a fixed input's objective gradient must be <= 0 (upper bound/rate active),
        # -1 where it must be >= 0 (lower), 0 for free inputs
        self.L_ric = sum(self._ric_sizes.values())
        self.off_ric = self.off_cost + 1
        self.n_data = self.off_ric + N * self.L_ric

    def _build_prep(self):
        N, nzh, nw, nu = self.N, self.nzh, self.nw, self.pm.nu
        W = ca.MX.sym("w", self.n_w)
        th = ca.MX.sym("theta", self.pm.ntheta)
        sh = ca.MX.sym("shift")
        act = ca.MX.sym("act", N * 2 * nu)
        Sv = ca.MX.sym("S", nzh * nzh)
        # shift: drop the first stage, extend by simulating the last state with the last input
        Wm = ca.reshape(W[: N * nw], nw, N)
        zN = W[N * nw:]
        v_last = Wm[nzh:, N - 1]
        Ws = ca.vertcat(ca.vec(ca.horzcat(Wm[:, 1:], ca.vertcat(zN, v_last))), self.F(zN, v_last, th))
        self.shift = ca.Function("nmpc_shift", [W, th], [Ws], ["w", "theta"], ["w_shifted"])
        zeq = self.pm.equilibrium(th)
        self.equilibrium = ca.Function("nmpc_equilibrium", [th], [zeq], ["theta"], ["z_eq"])
        # rollout: hold v from zh0
        zh0 = ca.MX.sym("zh0", nzh)
        v0 = ca.MX.sym("v0", self.nv)
        X = self.F.mapaccum("roll", N)(zh0, ca.repmat(v0, 1, N), ca.repmat(th, 1, N))
        Wr = ca.vertcat(ca.vec(ca.vertcat(ca.horzcat(zh0, X[:, :N - 1]), ca.repmat(v0, 1, N))), X[:, N - 1])
        self.rollout = ca.Function("nmpc_rollout", [zh0, v0, th], [Wr], ["zh0", "v0", "theta"], ["w"])
        # preparation
        Wb = sh * Ws + (1 - sh) * W
        Wm = ca.reshape(Wb[: N * nw], nw, N)
        zN = Wb[N * nw:]
        Z1 = ca.horzcat(Wm[:nzh, 1:], zN)
        blocks = self.stage_qp.map(N, "serial")(Wm[:nzh, :], Wm[nzh:, :], Z1, ca.repmat(th, 1, N),
                                                 ca.repmat(zeq, 1, N))
        zeq_s = ca.vertcat((zeq - ca.DM(self.z_off)) / ca.DM(self.Dz), ca.DM.zeros(nu))
        S = ca.reshape(Sv, nzh, nzh)
        QN = 2 * S + 1e-9 * ca.DM.eye(nzh)
        qN = 2 * S @ (zN - zeq_s)
        cost = ca.sum2(blocks[self.L - 1, :]) + ca.bilin(S, zN - zeq_s, zN - zeq_s)
        act_s = ca.vertcat(act[2 * nu:], act[(N - 1) * 2 * nu:])
        act_b = sh * act_s + (1 - sh) * act
        ric = self._riccati_expr(blocks, QN, qN, ca.reshape(act_b, 2 * nu, N))
        data = ca.vertcat(ca.vec(blocks), ca.vec(QN), qN, Wb, cost, ca.vec(ric))
        self.prep = ca.Function("nmpc_prep", [W, th, sh, act, Sv], [data], ["w", "theta", "shift", "active", "S"],
                                ["qp_data"])
        self._build_fast_feedback()

    def _field(self, blk, name):
        """Field ``name`` of a stage block (column) as a matrix."""
        o = self._stage_off[name]
        shapes = {"A": (self.nzh, self.nzh), "B": (self.nzh, self.nv), "Q": (self.nzh, self.nzh),
                  "S": (self.nv, self.nzh), "R": (self.nv, self.nv), "C": (self.ng, self.nzh),
                  "D": (self.ng, self.nv)}
        x = blk[o:o + self._sizes[name]]
        if name not in shapes:
            return x
        M = ca.reshape(x, *shapes[name])
        sp = self._stage_sp.get(name)
        # drop the structural zeros of the dynamics and constraint Jacobians (exact)
        return ca.project(M, sp) if sp is not None and isinstance(M, ca.MX) else M

    def _riccati_expr(self, blocks, QN, qN, act):
        """Riccati recursion of the QP restricted to a guessed active set.

        The guess (per stage and input: ``act = [bound, rate]`` with -1 lower / +1 upper
        / 0 inactive) fixes those inputs at their bounds or at the rate bound relative to
        the previous input (an affine law in the augmented state), and the slacks at
        zero; every other inequality is dropped.  The equality-constrained QP that
        remains is solved by a backward Riccati recursion here (the preparation); the
        forward pass for the measured state and the KKT check (every dropped row
        satisfied, every active row's multiplier of the right sign) are the compiled
        fast feedback.  When the check passes the result is the QP's solution
        (convexity), else the QP solver runs.

        Small models use scalar code (fastest), large ones sparse-dense MX matrix
        products (compact generated code for the whole-mill model).
        """
        N, nzh, nv, nu = self.N, self.nzh, self.nv, self.pm.nu
        nz, ns = self.pm.nz, nv - nu
        X = ca.SX if nzh <= 12 else ca.MX
        Rs = ca.SX.sym("R", nu, nu)
        Ms = ca.SX.sym("M", nu, nzh + 1)
        small = ca.Function("ric_solve", [Rs, Ms], [-ca.solve(Rs, Ms)])
        blk = X.sym("blk", self.L)
        P = X.sym("P", nzh, nzh)
        p = X.sym("p", nzh)
        a = X.sym("act", 2 * nu)
        A, B, Q, Sm, R = (self._field(blk, k) for k in ("A", "B", "Q", "S", "R"))
        b, q, r = self._field(blk, "b"), self._field(blk, "q"), self._field(blk, "r")
        lbu, ubu = self._field(blk, "lbu"), self._field(blk, "ubu")
        lg, ug = self._field(blk, "lg"), self._field(blk, "ug")
        Bu, Su, Ruu, ru = B[:, :nu], Sm[:nu, :], R[:nu, :nu], r[:nu]
        ab, ar = a[:nu], a[nu:]
        lo_b, hi_b = ab * (ab - 1) / 2, ab * (ab + 1) / 2  # -1 / +1 selectors without branches
        lo_r, hi_r = ar * (ar - 1) / 2, ar * (ar + 1) / 2
        e = 1 - lo_b - hi_b - lo_r - hi_r  # free inputs
        i_rate = self.ng - nu  # first rate row
        # fixed inputs: du = Lz dzh + l (bound: constant; rate: previous input + rate bound)
        l = lo_b * lbu[:nu] + hi_b * ubu[:nu] + lo_r * lg[i_rate:] + hi_r * ug[i_rate:]
        Lz = ca.horzcat(X.zeros(nu, nz), ca.diag(lo_r + hi_r))
        if ns:  # slacks fixed at zero: ds = lbu_s = -s
            ds = lbu[nu:]
            bh = b + ca.mtimes(B[:, nu:], ds)
            q = q + ca.mtimes(Sm[nu:, :].T, ds)
            ru = ru + ca.mtimes(R[:nu, nu:], ds)
        else:
            bh = b
        # substitute du = E du_f + Lz dz + l
        At = A + ca.mtimes(Bu, Lz)
        bt = bh + ca.mtimes(Bu, l)
        SuL = ca.mtimes(Su.T, Lz)
        Qt = Q + SuL + SuL.T + ca.mtimes(Lz.T, ca.mtimes(Ruu, Lz))
        St = Su + ca.mtimes(Ruu, Lz)
        rl = ru + ca.mtimes(Ruu, l)
        qt = q + ca.mtimes(Lz.T, rl) + ca.mtimes(Su.T, l)
        Pb = ca.mtimes(P, bt) + p
        PB = ca.mtimes(P, Bu)
        E = ca.diag(e)
        Rh = ca.mtimes(E, ca.mtimes(Ruu + ca.mtimes(Bu.T, PB), E)) + ca.diag(1 - e)
        Sh = ca.mtimes(E, St + ca.mtimes(PB.T, At))
        rh = e * (rl + ca.mtimes(Bu.T, Pb))
        Kk = small(Rh, ca.horzcat(Sh, rh))
        K, k = Kk[:, :nzh], Kk[:, nzh]
        Pn = Qt + ca.mtimes(At.T, ca.mtimes(P, At)) + ca.mtimes(Sh.T, K)
        Pn = 0.5 * (Pn + Pn.T)
        pn = qt + ca.mtimes(At.T, Pb) + ca.mtimes(Sh.T, k)
        # total law du = (K + Lz) dz + (k + l): K, k vanish on fixed rows
        sgn = lo_b + lo_r - hi_b - hi_r  # -sign of the admissible objective gradient
        out = ca.vertcat(ca.vec(K + Lz), k + l, bh, ca.vec(P), p, -sgn)
        back = ca.Function("ric_back", [P, p, blk, a], [Pn, pn, out])
        rev = list(range(N - 1, -1, -1))
        _, _, ric = back.mapaccum("ric_back_N", N, 2)(QN, qN, blocks[:, rev], act[:, rev])
        return ric[:, rev]

    def _build_fast_feedback(self):
        """``(qp_data, dz0) -> [du_0, primal violation, dual violation, dw]`` for the guessed active set."""
        N, nzh, nv, nu, ng = self.N, self.nzh, self.nv, self.pm.nu, self.ng
        ns = nv - nu
        X = ca.SX if nzh <= 12 else ca.MX
        blk = X.sym("blk", self.L)
        rb = X.sym("ric", self.L_ric)
        dz = X.sym("dz", nzh)
        o, f = 0, {}
        for k, n in self._ric_sizes.items():
            f[k] = rb[o:o + n]
            o += n
        K = ca.reshape(f["K"], nu, nzh)
        P1 = ca.reshape(f["P1"], nzh, nzh)
        A, B, C, D = (self._field(blk, k) for k in ("A", "B", "C", "D"))
        Sm, R, r = self._field(blk, "S"), self._field(blk, "R"), self._field(blk, "r")
        lg, ug, lbu, ubu = (self._field(blk, k) for k in ("lg", "ug", "lbu", "ubu"))
        du = ca.mtimes(K, dz) + f["kf"]
        ds = lbu[nu:] if ns else X(0, 1)
        dz1 = ca.mtimes(A, dz) + ca.mtimes(B[:, :nu], du) + f["bh"]
        y = ca.mtimes(C, dz) + ca.mtimes(D[:, :nu], du) + (ca.mtimes(D[:, nu:], ds) if ns else 0)
        tol = 1e-9
        viol = ca.mmax(ca.vertcat(lg - y, y - ug, lbu[:nu] - du, du - ubu[:nu])) - tol
        lam1 = ca.mtimes(P1, dz1) + f["p1"]
        gu = ca.mtimes(R[:nu, :nu], du) + ca.mtimes(Sm[:nu, :], dz) + r[:nu] + ca.mtimes(B[:, :nu].T, lam1)
        if ns:
            gu = gu + ca.mtimes(R[:nu, nu:], ds)
        dual = ca.mmax(f["act"] * gu) - tol  # > 0: a fixed input's bound multiplier has the wrong sign
        step = ca.Function("fast_step", [dz, blk, rb], [dz1, ca.vertcat(dz, du, ds), viol, dual])
        data = ca.MX.sym("qp_data", self.n_data)
        dz0 = ca.MX.sym("dz0", nzh)
        blocks = ca.reshape(data[:N * self.L], self.L, N)
        rics = ca.reshape(data[self.off_ric:self.off_ric + N * self.L_ric], self.L_ric, N)
        zs, wk, vs, dl = step.mapaccum("fast_N", N, 1)(dz0, blocks, rics)
        dw = ca.vertcat(ca.vec(wk), zs[:, N - 1])
        out = ca.vertcat(wk[nzh:nzh + nu, 0], ca.mmax(vs), ca.mmax(dl), dw)
        self.fast_feedback = ca.Function("nmpc_fast_feedback", [data, dz0], [out], ["qp_data", "dz0"], ["out"])

    # -- QP data as a general sparse QP (for CasADi's QP plugins) -------------------------------
    def _qp_maps(self):
        """Index maps from ``ext = [data, -data, -1, BIG, -BIG]`` to the sparse QP of CasADi's ``conic``."""
        N, nzh, nv, ng, nw = self.N, self.nzh, self.nv, self.ng, self.nw
        nd = self.n_data
        NEG, M1, PB, MB = nd, 2 * nd, 2 * nd + 1, 2 * nd + 2
        lay = self.layout
        rows, cols, src = [], [], []

        def block(r0, c0, nr, nc, o, sym=False):
            i, j = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
            rows.append((r0 + i).ravel())
            cols.append((c0 + j).ravel())
            src.append((o + j * nr + i).ravel())
            if sym:
                rows.append((c0 + j).ravel())
                cols.append((r0 + i).ravel())
                src.append((o + j * nr + i).ravel())

        for k in range(N):
            c = k * nw
            block(c, c, nzh, nzh, lay["Q"][k])
            block(c + nzh, c, nv, nzh, lay["S"][k], sym=True)
            block(c + nzh, c + nzh, nv, nv, lay["R"][k])
        block(N * nw, N * nw, nzh, nzh, lay["Q"][N])
        H_sp, H_map = _csc_perm(self.n_w, self.n_w, *(np.concatenate(a) for a in (rows, cols, src)))
        rows, cols, src = [], [], []
        nr = nzh + ng
        for k in range(N):
            r0, c0 = k * nr, k * nw
            block(r0, c0, nzh, nzh, lay["A"][k])
            block(r0, c0 + nzh, nzh, nv, lay["B"][k])
            rows.append(r0 + np.arange(nzh))
            cols.append(c0 + nw + np.arange(nzh))
            src.append(np.full(nzh, M1))
            block(r0 + nzh, c0, ng, nzh, lay["C"][k])
            block(r0 + nzh, c0 + nzh, ng, nv, lay["D"][k])
        A_sp, A_map = _csc_perm(N * nr, self.n_w, *(np.concatenate(a) for a in (rows, cols, src)))
        g_map = np.concatenate([np.concatenate([lay["q"][k] + np.arange(nzh), lay["r"][k] + np.arange(nv)])
                                for k in range(N)] + [lay["q"][N] + np.arange(nzh)])
        lba = np.concatenate([np.concatenate([NEG + lay["b"][k] + np.arange(nzh), lay["lg"][k] + np.arange(ng)])
                              for k in range(N)])
        uba = np.concatenate([np.concatenate([NEG + lay["b"][k] + np.arange(nzh), lay["ug"][k] + np.arange(ng)])
                              for k in range(N)])
        lbx = np.concatenate([np.concatenate([np.full(nzh, MB), lay["lbu"][k] + np.arange(nv)]) for k in range(N)]
                             + [np.full(nzh, MB)])
        ubx = np.concatenate([np.concatenate([np.full(nzh, PB), lay["ubu"][k] + np.arange(nv)]) for k in range(N)]
                             + [np.full(nzh, PB)])
        return H_sp, H_map, A_sp, A_map, g_map, lba, uba, lbx, ubx

    def conic_feedback(self, qp_solver: str, options: dict | None = None) -> ca.Function:
        """``(qp_data, zh0) -> [u0, primal violation, dual residual, cost, w_new]`` with a CasADi QP plugin."""
        key = (qp_solver, repr(sorted((options or {}).items())))
        if key in self._conic:
            return self._conic[key]
        if qp_solver not in available_qp_solvers():
            raise ParameterError(f"qp_solver={qp_solver!r} is not available; valid: {', '.join(available_qp_solvers())}")
        N, nzh, nu = self.N, self.nzh, self.pm.nu
        H_sp, H_map, A_sp, A_map, g_map, lba_m, uba_m, lbx_m, ubx_m = self._qp_maps()
        opts = {"error_on_fail": False}
        if qp_solver in ("hpipm", "fatrop"):
            opts.update({"N": N, "nx": [nzh] * (N + 1), "nu": [self.nv] * N + [0], "ng": [self.ng] * N + [0]})
        if qp_solver == "fatrop":
            opts["structure_detection"] = "manual"
        defaults = {
            "hpipm": {"hpipm": {"iter_max": 50, "mode": "speed", "res_g_max": 1e-8, "res_b_max": 1e-8,
                                "res_d_max": 1e-8, "res_m_max": 1e-8}},
            "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 500},
            "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 20000,
                              "polishing": True}},
            "daqp": {},
            "fatrop": {"fatrop": {"print_level": 0}},
            "qpoases": {"printLevel": "none", "sparse": True},
        }
        for k, val in {**defaults.get(qp_solver, {}), **(options or {})}.items():
            opts[k] = {**opts[k], **val} if isinstance(val, dict) and isinstance(opts.get(k), dict) else val
        qp = ca.conic("nmpc_qp_" + qp_solver, qp_solver, {"h": H_sp, "a": A_sp}, opts)
        data = ca.MX.sym("qp_data", self.n_data)
        zh0 = ca.MX.sym("zh0", nzh)
        ext = ca.vertcat(data, -data, ca.DM([-1.0, _BIG, -_BIG]))
        Hm = ca.sparsity_cast(ext[H_map.tolist()], H_sp)
        Am = ca.sparsity_cast(ext[A_map.tolist()], A_sp)
        g = ext[g_map.tolist()]
        lba, uba = ext[lba_m.tolist()], ext[uba_m.tolist()]
        Wb = data[self.off_w:self.off_w + self.n_w]
        dz0 = zh0 - Wb[:nzh]
        lbx = ca.vertcat(dz0, ext[lbx_m[nzh:].tolist()])
        ubx = ca.vertcat(dz0, ext[ubx_m[nzh:].tolist()])
        sol = qp(h=Hm, g=g, a=Am, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        dw = sol["x"]
        Adw = Am @ dw
        viol = ca.mmax(ca.vertcat(ca.fmax(lba - Adw, 0), ca.fmax(Adw - uba, 0), ca.fmax(lbx - dw, 0),
                                  ca.fmax(dw - ubx, 0)))
        # stationarity of the QP Lagrangian; using every output also keeps plugins that write all
        # of them (HPIPM) from writing through null pointers
        dual = ca.mmax(ca.fabs(Hm @ dw + g + Am.T @ sol["lam_a"] + sol["lam_x"]))
        Wn = Wb + dw
        u0 = ca.DM(self.Du) * Wn[nzh:nzh + nu]
        f = ca.Function("nmpc_fb_" + qp_solver, [data, zh0], [ca.vertcat(u0, viol, dual, sol["cost"], Wn)],
                        ["qp_data", "zh0"], ["out"])
        self._conic[key] = f
        return f

    # -- reference path ------------------------------------------------------------------------
    def nlp_solver(self, options: dict | None = None) -> ca.Function:
        """IPOPT on the same transcription (exact Hessian), parameters ``[zh0, theta, z_eq, S]``; built on first use."""
        if self._nlp is not None and options is None:
            return self._nlp
        N, nzh, nw, nu = self.N, self.nzh, self.nw, self.pm.nu
        W = ca.MX.sym("w", self.n_w)
        nt = self.pm.ntheta
        nz = self.pm.nz
        P = ca.MX.sym("p", nzh + nt + nz + nzh * nzh)  # [zh0, theta, z_eq, S]: z_eq computed outside
        th = P[nzh:nzh + nt]
        zeq = P[nzh + nt:nzh + nt + nz]
        S = ca.reshape(P[nzh + nt + nz:], nzh, nzh)
        Wm = ca.reshape(W[: N * nw], nw, N)
        zN = W[N * nw:]
        Z, V = Wm[:nzh, :], Wm[nzh:, :]
        Z1 = ca.horzcat(Wm[:nzh, 1:], zN)
        Fn, G, cst = self.stage_nlp.map(N, "serial")(Z, V, ca.repmat(th, 1, N), ca.repmat(zeq, 1, N))
        zeq_s = ca.vertcat((zeq - ca.DM(self.z_off)) / ca.DM(self.Dz), ca.DM.zeros(nu))
        J = ca.sum2(cst) + ca.bilin(S, zN - zeq_s, zN - zeq_s)
        g = ca.vec(ca.vertcat(Fn - Z1, G))
        self._nlp_lbg = np.tile(np.concatenate([np.zeros(nzh), self.g_lb]), N)
        self._nlp_ubg = np.tile(np.concatenate([np.zeros(nzh), self.g_ub]), N)
        lbx = np.full((N, nw), -np.inf)
        ubx = np.full((N, nw), np.inf)
        lbx[:, nzh:nzh + nu] = self.ulb_s
        ubx[:, nzh:nzh + nu] = self.uub_s
        lbx[:, nzh + nu:] = 0.0
        self._nlp_lbx = np.concatenate([lbx.ravel(), np.full(nzh, -np.inf)])
        self._nlp_ubx = np.concatenate([ubx.ravel(), np.full(nzh, np.inf)])
        # bound_relax_factor 0: IPOPT's default relaxes bounds by 1e-8, which the L1 slack
        # penalty would turn into a (tiny) cost advantage over the exact solution
        opts = {"ipopt": {"print_level": 0, "tol": 1e-10, "acceptable_tol": 1e-8, "max_iter": 500,
                          "sb": "yes", "bound_relax_factor": 0.0},
                "print_time": False, "error_on_fail": False, "expand": True}
        if options:
            opts["ipopt"].update(options)
        solver = ca.nlpsol("nmpc_ref", "ipopt", {"x": W, "p": P, "f": J, "g": g}, opts)
        if options is None:
            self._nlp = solver
        return solver

    def solve_nlp(self, zh0: np.ndarray, theta: np.ndarray, w0: np.ndarray, S: np.ndarray,
                  options: dict | None = None):
        """IPOPT solution from the initial guess ``w0`` (terminal weight ``S``): ``(w, cost, success, iterations)``."""
        solver = self.nlp_solver(options)
        if getattr(self, "_eq_fun", None) is None:
            self._eq_fun = NativeFunction(self.equilibrium, self.libs.get("equilibrium"))
        lbx, ubx = self._nlp_lbx.copy(), self._nlp_ubx.copy()
        lbx[: self.nzh] = zh0
        ubx[: self.nzh] = zh0
        w0 = np.asarray(w0, float).copy()
        w0[: self.nzh] = zh0
        zeq = np.asarray(self._eq_fun(theta), float).ravel()
        sol = solver(x0=w0, p=np.concatenate([zh0, theta, zeq, np.asarray(S, float).ravel(order="F")]), lbx=lbx,
                     ubx=ubx, lbg=self._nlp_lbg, ubg=self._nlp_ubg)
        st = solver.stats()
        return (np.asarray(sol["x"]).ravel(), float(sol["f"]), bool(st.get("success", False)),
                int(st.get("iter_count", -1)))

    def cost(self, w: np.ndarray, theta: np.ndarray, S: np.ndarray) -> float:
        """OCP objective at ``w`` (scaled) with terminal weight ``S``."""
        out = self.prep(w, theta, 0.0, np.zeros(self.N * 2 * self.pm.nu), np.asarray(S, float).ravel(order="F"))
        return float(np.asarray(out).ravel()[self.off_cost])


def _csc_perm(nrow: int, ncol: int, rows, cols, src):
    """CasADi sparsity of the triplets and ``src`` in column-major (CCS) order."""
    m = scipy.sparse.coo_matrix((np.asarray(src, dtype=float) + 1.0, (rows, cols)), shape=(nrow, ncol)).tocsc()
    m.sort_indices()
    sp = ca.Sparsity(nrow, ncol, m.indptr.tolist(), m.indices.tolist())
    return sp, (m.data - 1.0).round().astype(np.int64)


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))][:2]
        return "".join(lines)
    except OSError:  # pragma: no cover
        import platform

        return platform.processor()


def _native_flags() -> tuple[str, ...]:
    # -march=native code is tied to this CPU: its signature goes into the cache key via a define
    sig = hashlib.sha1(_cpu_signature().encode()).hexdigest()[:8]
    return ("-O3", "-march=native", f"-DVIBCTL_CPU_{sig}")


# ----------------------------------------------------------------------------------------------
# real-time iteration runtime
# ----------------------------------------------------------------------------------------------

_NOISY_PLUGINS = ("fatrop", "qpoases")  # print to the C stdout whatever their options say


class _stdout_to_devnull:
    """Silence the process's C-level stdout (QP plugins that print) for a block."""

    def __enter__(self):
        import sys

        sys.stdout.flush()
        self._fd = os.dup(1)
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)

    def __exit__(self, *exc):
        os.dup2(self._fd, 1)
        os.close(self._fd)
        os.close(self._null)


class RTISolver:
    """Mutable real-time-iteration state of one controller on a (shared, immutable) :class:`ShootingOCP`.

    ``prepare(w, theta)`` linearizes at the shifted plan and loads the QP;
    ``feedback(zh0)`` solves it for the measured state and returns the first input;
    ``accept()`` makes the QP solution the new plan.

    Parameters
    ----------
    ocp : the transcription.
    qp_solver : ``"hpipm"`` (HPIPM called directly, the default) or a CasADi QP plugin
        (``"casadi-hpipm"``, ``"qrqp"``, ``"osqp"``, ``"daqp"``, ``"fatrop"``, ``"qpoases"``).
    hpipm_mode, iter_max, tol : HPIPM settings (direct interface).
    qp_options : options of a CasADi QP plugin.
    """

    def __init__(self, ocp: ShootingOCP, qp_solver: str = "hpipm", hpipm_mode: str = "speed",
                 iter_max: int = 30, tol: float = 1e-8, qp_options: dict | None = None, fast_path: bool = True):
        valid = ("hpipm", "casadi-hpipm") + tuple(s for s in QP_SOLVERS if s != "hpipm")
        if qp_solver not in valid:
            raise ParameterError(f"qp_solver={qp_solver!r}; valid: {', '.join(valid)}")
        if hpipm_mode not in _HPIPM_MODES:
            raise ParameterError(f"hpipm_mode={hpipm_mode!r}; valid: {', '.join(_HPIPM_MODES)}")
        if not (isinstance(iter_max, (int, np.integer)) and 0 <= iter_max <= 1000):
            raise ParameterError(f"iter_max={iter_max!r} out of range; valid integer [0, 1000]")
        self.ocp = ocp
        self.qp_solver = qp_solver
        self.prep = NativeFunction(ocp.prep, ocp.libs.get("prep"))
        self.shift = NativeFunction(ocp.shift, ocp.libs.get("shift"))
        self.equilibrium = NativeFunction(ocp.equilibrium, ocp.libs.get("equilibrium"))
        self.rollout = NativeFunction(ocp.rollout, ocp.libs.get("rollout"))
        self.data = d = self.prep.outputs[0]
        o = ocp.off_w
        self.wbar = d[o:o + ocp.n_w]  # view: the linearization point of the loaded QP
        self.w = np.zeros(ocp.n_w)  # the current plan
        nzh, nu = ocp.nzh, ocp.pm.nu
        self._iu = slice(nzh, nzh + nu)
        self.fast = NativeFunction(ocp.fast_feedback, ocp.libs.get("fast_feedback"))
        self.fast.set_input(0, d)
        self._fast_out = self.fast.outputs[0]
        # guessed active set of the plan, per stage [bound (nu), rate (nu)], -1 lower / +1 upper / 0
        self.act = np.zeros(ocp.N * 2 * nu)
        self.prep.set_input(3, self.act)
        self.S = np.zeros(nzh * nzh)  # terminal weight (column-major), see set_terminal
        self.prep.set_input(4, self.S)
        Wst = self.w[:ocp.N * ocp.nw].reshape(ocp.N, ocp.nw)
        self._U = Wst[:, nzh:nzh + nu]  # views of the plan's inputs and previous inputs
        self._Up = Wst[:, ocp.pm.nz:nzh]
        rng = ocp.uub_s - ocp.ulb_s
        atol = 1e-6 * rng
        self._act_lo, self._act_hi = ocp.ulb_s + atol, ocp.uub_s - atol
        self._rate_lo, self._rate_hi = -ocp.du_s + atol, ocp.du_s - atol
        A2 = self.act.reshape(ocp.N, 2 * nu)
        self._actb, self._actr = A2[:, :nu], A2[:, nu:]
        sh = self._U.shape
        self._m1, self._m2, self._dU = np.zeros(sh), np.zeros(sh), np.zeros(sh)
        self.fast_path = bool(fast_path)
        self._dx0 = np.zeros(nzh)
        self._lq = False
        self._loaded = False
        self.iterations = 0
        self.n_lq = self.n_qp = 0
        self._quiet = False
        if qp_solver == "hpipm":
            ns = ocp.nv - nu
            lg_mask = (ocp.g_lb > -np.inf).astype(float)
            ug_mask = (ocp.g_ub < np.inf).astype(float)
            ubu_mask = np.concatenate([np.ones(nu), np.zeros(ns)])
            self.qp = HpipmQP(ocp.N, nzh, ocp.nv, ocp.nv, ocp.ng, self.data, ocp.layout, lg_mask, ug_mask,
                              ubu_mask, mode=hpipm_mode, iter_max=iter_max, tol=tol)
            self._fb = None
        else:
            name = "hpipm" if qp_solver == "casadi-hpipm" else qp_solver
            opts = dict(qp_options or {})
            if name == "hpipm":
                opts.setdefault("hpipm", {})["iter_max"] = int(iter_max)
            self.qp = None
            self._quiet = name in _NOISY_PLUGINS
            if self._quiet:
                with _stdout_to_devnull():
                    self._fb = ocp.conic_feedback(name, opts)
            else:
                self._fb = ocp.conic_feedback(name, opts)
            self._fb_out = None

    def set_terminal(self, S: np.ndarray) -> None:
        """Terminal weight of the QPs prepared from now on (scaled, from :meth:`ShootingOCP.lqr`)."""
        self.S[:] = np.asarray(S, float).ravel(order="F")

    def initialize(self, zh0: np.ndarray, v0: np.ndarray, theta: np.ndarray) -> None:
        """Plan that holds ``v0`` from the scaled augmented state ``zh0``."""
        self.w[:] = self.rollout(zh0, v0, theta)
        self.act[:] = 0.0

    def prepare(self, theta: np.ndarray, shift: bool = True) -> bool:
        """Linearize at the (shifted) plan and build the QP; False if the data are not finite."""
        p = self.prep
        p.inputs[0][:] = self.w
        p.inputs[1][:] = theta
        p.inputs[2][0] = 1.0 if shift else 0.0
        self._loaded = False
        return p.run() == 0 and bool(np.isfinite(self.data).all())

    def feedback(self, zh0: np.ndarray) -> tuple[np.ndarray, bool]:
        """Solve the prepared QP for the state ``zh0``: first input (SI units) and success.

        First the compiled fast feedback: forward pass of the Riccati solution for the
        guessed active set and its KKT check; if that fails, the QP solver.
        """
        ocp = self.ocp
        dx0 = self._dx0
        np.subtract(zh0, self.wbar[:ocp.nzh], out=dx0)
        nu = ocp.pm.nu
        if self.fast_path and self.qp is not None:
            f = self.fast
            f.inputs[1][:] = dx0
            out = self._fast_out
            if f.run() == 0 and out[nu] <= 0.0 and out[nu + 1] <= 0.0:
                u = ocp.Du * (self.wbar[self._iu] + out[:nu])
                if np.isfinite(u).all():
                    self._lq = True
                    self.n_lq += 1
                    return u, True
        self._lq = False
        self.n_qp += 1
        if self.qp is not None:
            if not self._loaded:
                self.qp.load()
                self._loaded = True
            status = self.qp.solve(dx0)
            du = self.qp.u0()
            u = ocp.Du * (self.wbar[self._iu] + du[:nu])
            return u, status == 0 and bool(np.isfinite(u).all())
        if self._quiet:
            with _stdout_to_devnull():
                out = np.asarray(self._fb(self.data, zh0)).ravel()
        else:
            out = np.asarray(self._fb(self.data, zh0)).ravel()
        self._fb_out = out
        u = out[:nu]
        ok = bool(np.isfinite(out).all()) and out[nu] < 1e-6 * max(1.0, np.abs(out[nu + 3:]).max())
        return u, ok

    def accept(self) -> None:
        """The solved QP step becomes the plan; its active input bounds the next guess."""
        if self._lq:
            self.iterations = 0
            np.add(self.wbar, self._fast_out[self.ocp.pm.nu + 2:], out=self.w)
        elif self.qp is not None:
            self.iterations = self.qp.iterations
            np.add(self.wbar, self.qp.step(), out=self.w)
        else:
            self.w[:] = self._fb_out[self.ocp.pm.nu + 3:]
        U, m1, m2 = self._U, self._m1, self._m2
        np.greater_equal(U, self._act_hi, out=m1, casting="unsafe")
        np.less_equal(U, self._act_lo, out=m2, casting="unsafe")
        np.subtract(m1, m2, out=self._actb)
        np.subtract(U, self._Up, out=self._dU)
        np.greater_equal(self._dU, self._rate_hi, out=m1, casting="unsafe")
        np.less_equal(self._dU, self._rate_lo, out=m2, casting="unsafe")
        np.subtract(m1, m2, out=self._actr)
        self._actr[self._actb != 0] = 0.0  # a bound and a rate limit at once: keep the bound

    def hold(self) -> None:
        """Keep the linearization point (the shifted old plan) as the plan (after a failed QP)."""
        self.w[:] = self.wbar
        self.act[:] = 0.0

    def plan_input(self) -> np.ndarray:
        """First input of the loaded linearization point (the shifted previous plan), SI units."""
        return self.ocp.Du * self.wbar[self._iu]


# ----------------------------------------------------------------------------------------------
# the controllers
# ----------------------------------------------------------------------------------------------


class LineObserver:
    """Steady-state Kalman filter of a load-torque disturbance ``d = d0 + sum_i c_i``.

    ``d0`` is a random walk (the slow part), each line ``i`` a harmonic oscillator
    ``(c_i, s_i)`` at the known angular frequency ``lines[i]`` (rad/s), sampled
    exactly at ``dt``.  :meth:`update` takes one measurement (e.g. the EKF's ``d_hat``,
    N m) and returns ``(d0, [c_1, s_1, ...])``: the initial state of the NMPC's
    disturbance internal model.

    Parameters
    ----------
    lines : angular frequencies in rad/s.
    dt : sample time in s.
    sigma_slow, sigma_line : process noise per sample (N m) of ``d0`` and of each line state.
    sigma_meas : measurement noise (N m) of ``d``.
    """

    def __init__(self, lines, dt: float, sigma_slow: float = 1e3, sigma_line: float = 3e2,
                 sigma_meas: float = 2e4):
        import scipy.linalg

        n = 1 + 2 * len(lines)
        F = np.zeros((n, n))
        F[0, 0] = 1.0
        H = np.zeros((1, n))
        H[0, 0] = 1.0
        for i, wl in enumerate(lines):
            c, s_ = math.cos(wl * dt), math.sin(wl * dt)
            j = 1 + 2 * i
            F[j:j + 2, j:j + 2] = [[c, s_], [-s_, c]]
            H[0, j] = 1.0
        Q = np.diag([sigma_slow ** 2] + [sigma_line ** 2] * (n - 1))
        Rm = np.array([[sigma_meas ** 2]])
        P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, Rm)
        self.L = (P @ H.T / (H @ P @ H.T + Rm)).ravel()
        self.F, self.H = F, H.ravel()
        self.x = np.zeros(n)

    def update(self, y: float) -> tuple[float, np.ndarray]:
        xp = self.F @ self.x
        self.x = xp + self.L * (float(y) - self.H @ xp)
        return float(self.x[0]), self.x[1:]

SOLVERS = ("rti", "ipopt", "lqr")
_OCP_CACHE: dict = {}  # in-process cache of transcriptions (their native libraries are cached on disk)


def _percentile(a, q):
    return float(np.percentile(a, q)) if len(a) else 0.0


class _NMPC:
    """Common machinery of :class:`NMPCDrive` and :class:`NMPCTension` (see the module docstring)."""

    name = "nmpc"
    speed_loop = True

    def __init__(self, horizon: int = 30, solver: str = "rti", qp_solver: str = "hpipm", n_sub: int = 1,
                 weights: dict | None = None, time_budget: float | None = None, qp_iter_max: int = 50,
                 qp_tol: float = 1e-8, hpipm_mode: str = "speed", split: bool = True, fast_path: bool = True,
                 soft_l1: float = 1e3, soft_l2: float = 1e2, codegen: bool = True, ipopt_options: dict | None = None):
        if solver not in SOLVERS:
            raise ParameterError(f"solver={solver!r}; valid: {', '.join(SOLVERS)}")
        if not (isinstance(horizon, (int, np.integer)) and 2 <= horizon <= 500):
            raise ParameterError(f"horizon={horizon!r} out of range; valid integer [2, 500]")
        if time_budget is not None and not (np.isfinite(time_budget) and time_budget >= 0):
            raise ParameterError(f"time_budget={time_budget!r} s out of range; valid None or [0, inf)")
        self.horizon, self.solver, self.qp_solver, self.n_sub = int(horizon), solver, qp_solver, n_sub
        self.weights = dict(weights or {})
        self.time_budget = time_budget
        self.qp_iter_max, self.qp_tol, self.hpipm_mode = qp_iter_max, qp_tol, hpipm_mode
        self.split, self.fast_path = bool(split), bool(fast_path)
        self.soft_l1, self.soft_l2, self.codegen = soft_l1, soft_l2, codegen
        self.ipopt_options = ipopt_options
        self._ready = False

    # -- to be provided by the subclasses ------------------------------------------------------
    def _prediction_model(self, model, trim) -> PredictionModel:  # pragma: no cover - abstract
        raise NotImplementedError

    def _disturbance(self, obs) -> np.ndarray | None:
        return None

    # -- interface -----------------------------------------------------------------------------
    def reset(self, ctx) -> None:
        """Build (or fetch from the caches) the prediction model, transcription and solvers."""
        model, tr = ctx.model, ctx.trim
        self.dt = float(ctx.dt)
        pm = self._prediction_model(model, tr)
        self.pm = pm
        key = (pm.key, self.horizon, self.dt, self.n_sub, self.soft_l1, self.soft_l2, self.codegen)
        ocp = _OCP_CACHE.get(key)
        if ocp is None:
            ocp = ShootingOCP(pm, self.horizon, self.dt, n_sub=self.n_sub, soft_l1=self.soft_l1,
                              soft_l2=self.soft_l2, codegen=self.codegen)
            _OCP_CACHE[key] = ocp
        self.ocp = ocp
        # terminal weight and fallback gain: LQR of the same cost at this run's trim
        self.theta_trim = pm.theta(tr.x, np.asarray(tr.p, float))
        self.z_trim = np.asarray(pm.equilibrium(self.theta_trim), float).ravel()
        self.S, self.K = ocp.lqr(self.theta_trim, self.z_trim)
        self.rti = RTISolver(ocp, self.qp_solver if self.solver == "rti" else "hpipm", hpipm_mode=self.hpipm_mode,
                             iter_max=self.qp_iter_max, tol=self.qp_tol, fast_path=self.fast_path)
        self.rti.set_terminal(self.S)
        if self.solver == "ipopt":
            ocp.nlp_solver(self.ipopt_options)
        self._u_full = np.zeros(model.nu)
        self._u_prev = np.zeros(pm.nu)
        self._xi = np.zeros(pm.n_int)
        self._xd = np.zeros(2 * len(pm.lines))
        self._line_obs = LineObserver(pm.lines, self.dt) if pm.lines else None
        a = math.exp(-self.dt / pm.aux_tau)
        self._aux_a, self._aux_b = a, pm.aux_tau * (1 - a)
        self._du_max = pm.du_rate * self.dt
        self._zh = np.zeros(ocp.nzh)
        self._prepared = False
        self._plan_ok = False
        self._shift = False
        self._p_prep = None
        self._n_bad = 0
        self._t_step, self._t_fb, self._t_prep = [], [], []
        self.failures = self.fallbacks = self.lqr_fallbacks = self.deadline_misses = self.clipped = 0
        self._iters = []
        self._ready = True

    def _theta(self, obs, observe: bool = True) -> np.ndarray:
        d = self._disturbance(obs)
        if self._line_obs is not None:
            if d is None or not np.all(np.isfinite(d)):
                self._xd[:] = 0.0  # no (usable) disturbance estimate: no line prediction
            elif observe:
                d0, xd = self._line_obs.update(d[0])
                self._xd[:] = xd
                d = np.array([d0])
            else:
                d = np.array([self._line_obs.x[0]])
        return self.pm.theta(obs.x, obs.p, d)

    def _state(self, obs) -> np.ndarray:
        ocp, pm = self.ocp, self.pm
        zh = self._zh
        npl = pm.nz - pm.n_aux
        zh[:npl] = (np.asarray(obs.x)[pm.z_index] - ocp.z_off[:npl]) / ocp.Dz[:npl]
        aux = np.concatenate([self._xi, self._xd])
        zh[npl:pm.nz] = (aux - ocp.z_off[npl:pm.nz]) / ocp.Dz[npl:pm.nz]
        zh[pm.nz:] = self._u_prev / ocp.Du
        return zh

    def _advance_aux(self, u) -> None:
        """Exact zero-order-hold update of the input integrals ``d(xi)/dt = u - xi / tau``."""
        if self.pm.n_int:
            self._xi = self._aux_a * self._xi + self._aux_b * u

    def _lqr(self, zh, theta) -> np.ndarray:
        ocp = self.ocp
        zeq = np.asarray(self.rti.equilibrium(theta), float)
        zeq_s = np.concatenate([(zeq - ocp.z_off) / ocp.Dz, np.zeros(ocp.pm.nu)])
        return ocp.Du * (-(self.K @ (zh - zeq_s)))

    def _safe(self, u) -> np.ndarray:
        """Clip to the input bounds and the rate bound; never non-finite.

        A solved QP already satisfies them (up to its tolerance): ``stats()["clipped"]``
        counts the samples where clipping changed the input by more than 1e-6 of its scale.
        """
        pm = self.pm
        v = np.where(np.isfinite(u), u, self._u_prev)
        v = np.clip(v, self._u_prev - self._du_max, self._u_prev + self._du_max)
        v = np.clip(v, pm.u_lb, pm.u_ub)
        if not np.all(np.abs(v - u) <= 1e-6 * self.ocp.Du):
            self.clipped += 1
        return v

    def _fallback(self, zh, theta) -> np.ndarray:
        self.fallbacks += 1
        u = None
        if self._n_bad <= self.horizon and self._plan_ok and self.solver != "lqr":
            u = self.rti.plan_input()  # the shifted previous plan
            if not np.all(np.isfinite(u)):
                u = None
        if u is None and np.all(np.isfinite(theta)):
            self.lqr_fallbacks += 1
            u = self._lqr(zh, theta)
        if u is None or not np.all(np.isfinite(u)):
            u = self._u_prev.copy()
        return u

    def __call__(self, obs) -> np.ndarray:
        t0 = time.perf_counter()
        if not self._ready:
            raise RuntimeError(f"{self.name}: call reset(ctx) before the first sample")
        theta = self._theta(obs)
        zh = self._state(obs)
        rti, ocp = self.rti, self.ocp
        finite = bool(np.all(np.isfinite(theta)) and np.all(np.isfinite(zh)))
        t_fb = t_prep = 0.0
        ok = False
        u = None
        if self.solver == "lqr":
            if finite:
                u = self._lqr(zh, theta)
                ok = bool(np.all(np.isfinite(u)))
        elif finite and self.solver == "ipopt":
            u, ok = self._ipopt_step(zh, theta)
        elif finite:
            if not self._plan_ok:  # (re)start: a plan that holds the last input
                v0 = np.concatenate([self._u_prev / ocp.Du, np.zeros(ocp.nv - self.pm.nu)])
                rti.initialize(zh, v0, theta)
                self._plan_ok = bool(np.all(np.isfinite(rti.w)))
                self._prepared, self._shift = False, False
            # the split preparation used the previous sample's parameters: prepare again when the
            # schedule changed since (strip events), so the event is seen at its sample
            p_new = self._p_prep is None or not np.array_equal(obs.p, self._p_prep)
            if self._plan_ok and (not self._prepared or not self.split or p_new):
                tp = time.perf_counter()
                self._prepared = rti.prepare(theta, shift=self._shift)  # the plan w is unchanged
                t_prep += time.perf_counter() - tp
            if self._prepared:
                tf = time.perf_counter()
                u, ok = rti.feedback(zh)
                t_fb = time.perf_counter() - tf
                if ok and self.time_budget is not None and time.perf_counter() - t0 > self.time_budget:
                    ok = False  # late: the shifted plan is applied instead
                    self.deadline_misses += 1
        if ok:
            self._n_bad = 0
            if self.solver == "rti":
                rti.accept()
                self._iters.append(rti.iterations)
        else:
            if self.solver != "lqr":
                self.failures += 1
            self._n_bad += 1
            u = self._fallback(zh, theta)
            if self.solver == "rti":
                if self._prepared:
                    rti.hold()  # the shifted previous plan stays the plan
                else:
                    self._plan_ok = False
        u = self._safe(np.asarray(u, float))
        self._u_prev = u
        self._advance_aux(u)
        self._shift = True
        if self.solver == "rti" and self.split and finite and self._plan_ok:
            # preparation of the next sample, after this sample's input is out
            tp = time.perf_counter()
            self._p_prep = np.array(obs.p, dtype=float)
            self._prepared = rti.prepare(theta, shift=True)
            t_prep += time.perf_counter() - tp
            if not self._prepared:
                self._plan_ok = False
        elif self.split:
            self._prepared = False
        out = self._u_full
        out[:] = 0.0
        out[self.pm.u_index] = u
        self._t_fb.append(t_fb)
        self._t_prep.append(t_prep)
        self._t_step.append(time.perf_counter() - t0)
        return out.copy()

    def _ipopt_step(self, zh, theta):
        rti, ocp = self.rti, self.ocp
        if self._plan_ok:
            w0 = np.asarray(rti.shift(rti.w, theta), float).copy()
        else:
            rti.initialize(zh, np.concatenate([self._u_prev / ocp.Du, np.zeros(ocp.nv - self.pm.nu)]), theta)
            w0 = rti.w.copy()
        rti.wbar[:] = w0  # the shifted plan (fallback input)
        w, _, ok, it = ocp.solve_nlp(zh, theta, w0, self.S, self.ipopt_options)
        ok = ok and bool(np.all(np.isfinite(w)))
        if ok:
            rti.w[:] = w
            self._plan_ok = True
            self._iters.append(it)
        else:
            rti.w[:] = w0
            self._plan_ok = bool(np.all(np.isfinite(w0)))
        return ocp.Du * w[ocp.nzh:ocp.nzh + self.pm.nu], ok

    def stats(self) -> dict:
        """Failures, fallbacks and timing (ms) of the run so far."""
        st = np.asarray(self._t_step) * 1e3
        fb = np.asarray(self._t_fb) * 1e3
        pr = np.asarray(self._t_prep) * 1e3
        out = {
            "failures": int(self.failures),
            "fallbacks": int(self.fallbacks),
            "lqr_fallbacks": int(self.lqr_fallbacks),
            "deadline_misses": int(self.deadline_misses),
            "clipped": int(self.clipped),
            "solver_name": self.solver,
            "qp_solver": self.qp_solver if self.solver == "rti" else ("ipopt" if self.solver == "ipopt" else "none"),
            "horizon": self.horizon,
            "nmpc_step_ms_median": float(np.median(st)) if st.size else 0.0,
            "nmpc_step_ms_p99": _percentile(st, 99),
            "nmpc_step_ms_max": float(st.max()) if st.size else 0.0,
            "feedback_ms_median": float(np.median(fb)) if fb.size else 0.0,
            "feedback_ms_p99": _percentile(fb, 99),
            "preparation_ms_median": float(np.median(pr)) if pr.size else 0.0,
            "preparation_ms_p99": _percentile(pr, 99),
            "overruns": int(np.sum(st > 1e3 * getattr(self, "dt", 1e-3))),
        }
        if self._ready and self.solver == "rti":
            n = self.rti.n_lq + self.rti.n_qp
            out["qp_fast_path_fraction"] = float(self.rti.n_lq / n) if n else 0.0
        if self._iters:
            out["iterations_mean"] = float(np.mean(self._iters))
        return out

    # -- analysis ------------------------------------------------------------------------------
    def solve_ocp(self, obs, method: str = "ipopt", iterations: int = 1, u_prev=None) -> OCPSolution:
        """Solve the OCP at one observation without advancing the controller.

        ``method="ipopt"``: converged NLP solution; ``"rti"``: ``iterations`` real-time
        iterations at the fixed state (no shifting), from the plan that holds ``u_prev``.
        """
        if not self._ready:
            raise RuntimeError(f"{self.name}: call reset(ctx) first")
        ocp = self.ocp
        up = np.zeros(self.pm.nu) if u_prev is None else np.asarray(u_prev, float)
        theta = self._theta(obs, observe=False)
        pm = self.pm
        npl = pm.nz - pm.n_aux
        z = np.concatenate([np.asarray(obs.x)[pm.z_index], np.zeros(pm.n_aux)])
        zh = np.concatenate([(z - ocp.z_off) / ocp.Dz, up / ocp.Du])
        del npl
        rti = RTISolver(ocp, self.qp_solver, hpipm_mode=self.hpipm_mode, iter_max=self.qp_iter_max, tol=self.qp_tol,
                        fast_path=self.fast_path)
        rti.set_terminal(self.S)
        rti.initialize(zh, np.concatenate([up / ocp.Du, np.zeros(ocp.nv - self.pm.nu)]), theta)
        if method == "ipopt":
            w, cost, ok, it = ocp.solve_nlp(zh, theta, rti.w.copy(), self.S, self.ipopt_options)
        elif method == "rti":
            ok = True
            for _ in range(int(iterations)):
                ok = rti.prepare(theta, shift=False)
                if ok:
                    _, ok = rti.feedback(zh)
                if not ok:
                    break
                rti.accept()
            w, it = rti.w.copy(), int(iterations)
            cost = ocp.cost(w, theta, self.S)
        else:
            raise ParameterError(f"method={method!r}; valid: ipopt, rti")
        Z, U = ocp.unpack(w)
        return OCPSolution(u=U, z=Z, cost=float(cost), success=bool(ok), iterations=it, w=w)


class NMPCDrive(_NMPC):
    """``nmpc-drive``: NMPC of one stand's motor torque trim on its nonlinear drive model.

    The prediction model (:func:`drive_prediction_model`) is the stand's two-inertia
    drive with the torque lag and the speed PI, extracted from the plant, with the
    strip tensions, looper states and neighbours held at their measured values and
    the estimated load-torque disturbance (``obs.d``) held over the horizon.

    Parameters
    ----------
    stand : the damped stand (default: the mill's pivot).
    horizon : shooting intervals (1 ms each by default), >= 2; 30 by default.
    solver : ``"rti"`` (real time, default), ``"ipopt"`` (reference) or ``"lqr"`` (fallback law only).
    qp_solver : ``"hpipm"`` (direct, default) or a CasADi QP plugin (see :class:`RTISolver`).
    weights : overrides of :data:`DRIVE_WEIGHTS`.
    u_max : torque-trim bound in N m (default ``0.25 T_M_max``).
    torque_margin : torque reference and torque rate kept within this fraction of the drive's limits.
    time_budget : seconds per sample after which the shifted plan is applied instead (None: off,
        so that simulations do not depend on the machine's load).
    qp_iter_max, qp_tol, hpipm_mode : HPIPM settings.
    split : preparation right after the feedback (True) or both in one go per sample.
    fast_path : use the equality-constrained solution when no inequality is active.
    n_sub : RK4 substeps per prediction sample.

    Examples
    --------
    >>> c = NMPCDrive(horizon=30)
    >>> c.name, c.speed_loop
    ('nmpc-drive', True)
    """

    name = "nmpc-drive"

    def __init__(self, stand: str | None = None, horizon: int = 30, u_max: float | None = None,
                 torque_margin: float = 0.95, **kw):
        super().__init__(horizon=horizon, **kw)
        self.stand, self.u_max, self.torque_margin = stand, u_max, torque_margin

    def _prediction_model(self, model, trim):
        self._stand = self.stand or model.mill.pivot
        self._i_stand = model.stands.index(self._stand) if self._stand in model.stands else 0
        return drive_prediction_model(model, self._stand, self.weights, self.u_max, self.torque_margin)

    def _disturbance(self, obs):
        if obs.d is None:
            return None
        return np.asarray(obs.d, float).ravel()[self._i_stand:self._i_stand + 1]


class NMPCTension(_NMPC):
    """``nmpc-tension``: NMPC of the looper torques and the neighbours' speed trims on the whole mill.

    The prediction model (:func:`tension_prediction_model`) is the full nonlinear
    multi-stand plant (excitation off) with the pivot stand's torsional motion, the
    tensions and looper angles in the cost and the tension band and looper range as
    soft constraints.  The pivot's own motor is not used.

    Parameters
    ----------
    horizon : shooting intervals, >= 2 (default 10: the LQR terminal cost carries the tail; on the
        nonlinear runs 10 damped better than 20 and costs half).
    inputs : plant inputs used (default: looper torques and the pivot's neighbours' speed trims).
    tension_band, looper_range, looper_max, speed_trim_max : see :func:`tension_prediction_model`.
    Other parameters as :class:`NMPCDrive`.

    Examples
    --------
    >>> NMPCTension().name
    'nmpc-tension'
    """

    name = "nmpc-tension"

    def __init__(self, horizon: int = 10, inputs=None, tension_band: float = 0.10,
                 looper_range: float = math.radians(10.0), looper_max: float | None = None,
                 speed_trim_max: float = 0.02, **kw):
        super().__init__(horizon=horizon, **kw)
        self.inputs, self.tension_band, self.looper_range = inputs, tension_band, looper_range
        self.looper_max, self.speed_trim_max = looper_max, speed_trim_max

    def _prediction_model(self, model, trim):
        return tension_prediction_model(model, self.inputs, self.weights, self.tension_band, self.looper_range,
                                        self.looper_max, self.speed_trim_max)

    def _disturbance(self, obs):
        return None if obs.d is None else np.asarray(obs.d, float).ravel()
