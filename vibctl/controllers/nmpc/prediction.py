"""Prediction models of the NMPCs: what the controllers predict, what they pay for, what they must respect.

A :class:`PredictionModel` bundles the continuous-time right-hand side, the weighted
stage residual (the cost is its squared norm), the constraint rows with their bounds
and softness, the equilibrium solve (compiled Levenberg-Marquardt steps), the input
bounds and the scaling of the QP variables.  :func:`drive_prediction_model` extracts
one stand's drive (two inertias, torque lag, speed PI, the load-torque disturbance
with an internal model of the spindle-tooth lines, :func:`tooth_line_frequencies`)
from the plant of :func:`vibctl.plant.model.build_model`; :func:`tension_prediction_model`
is the whole nonlinear mill with the tension actuators as inputs.  The default cost
weights are :data:`DRIVE_WEIGHTS` and :data:`TENSION_WEIGHTS`.  This module knows
nothing of the transcription or the solvers.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from vibctl.plant.model import STAND_STATES
from vibctl.plant.params import ParameterError

__all__ = ["PredictionModel", "drive_prediction_model", "tension_prediction_model", "tooth_line_frequencies",
           "DRIVE_WEIGHTS", "TENSION_WEIGHTS", "AUX_TAU", "LINE_SCALE"]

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
    c_limit : None, or the rows (among the soft ones) that are limits of the plant (the drive's
        torque and torque rate): softened with the exact penalty ``limit_l1``
        (:class:`~.ocp.ShootingOCP`), so that their solution is the hard-constrained one
        whenever that exists, and the QP stays feasible when the drive cannot meet them.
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
    line_d_index : the entry of ``d`` (a stand's load-torque disturbance) the line oscillators
        belong to: the :class:`LineObserver` splits that entry into its slow part and the lines.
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
    line_d_index: int = 0  # the entry of the disturbance d whose lines the oscillators model
    c_limit: np.ndarray | None = None  # soft rows with the exact (limit) penalty, see the docstring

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
    stay at ``z0``), as the least-squares step of :func:`vibctl.plant.trim.trim` does.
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


def _weights(defaults: dict, overrides: dict | None) -> dict:
    """``defaults`` updated by ``overrides``; an unknown key is a :class:`ParameterError`."""
    w = dict(defaults)
    for k, v in (overrides or {}).items():
        if k not in w:
            raise ParameterError(f"unknown weight {k!r}; valid: {', '.join(w)}")
        w[k] = v
    return w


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
    "tension": (1.0, 6.0e6),  # Pa: neighbouring gap tension from its equilibrium (with tension_floor)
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
                           lines=None, rate_bound: bool = True, n_newton: int = 3,
                           tension_floor: float | None = None) -> PredictionModel:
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
    model : :class:`vibctl.plant.model.MillModel`.
    stand : stand name (default: the mill's pivot).
    weights : overrides of :data:`DRIVE_WEIGHTS`.
    u_max : torque-trim bound in N m (default ``0.25 T_M_max``).
    torque_margin : the torque reference and the torque rate are kept within this
        fraction of the drive's ``T_M_max`` and ``dT_M_max``, in (0, 1]: two soft rows with
        the exact penalty (``c_limit``; a drive that cannot meet them leaves the QP feasible).
    lines : angular frequencies (rad/s) of the disturbance internal model (default the
        stand's tooth lines, :func:`tooth_line_frequencies`; ``()`` for none).
    rate_bound : bound the trim's change per sample by ``torque_margin * dT_M_max * dt``
        (``False``: only its cost; e.g. to compare with tools without input-rate bounds).
    n_newton : Levenberg-Marquardt steps of the equilibrium solve.
    tension_floor : ``None`` (default): the strip tensions are held at their measured values.
        A fraction of the set point in [0, 1): the tensions of the gaps next to the stand
        are predicted too (the plant's tension dynamics, neighbours and loopers held), weighed
        against their equilibrium (``tension`` weight) while the gap holds strip (the back gap's
        only while the stand's front holds strip too, see below), and kept above
        ``tension_floor * sigma_ref`` by a soft constraint: the strip must not go slack.
        The back tension acts on the upstream neighbour's roll far more than on the stand's
        (csp-f2-f4: the F2-F3 tension moves F2's load torque by 1.05e4 N m per MPa, F3's by 562,
        the F3-F4 tension F3's by 4.63e3), and the prediction holds that neighbour.  With a front
        strip the stand's own roll is held by the front tension and the back tension follows it;
        without one (F3 before F4's head bite) the back-tension cost has the drive steer a
        tension whose answer runs through the neighbour's torsional mode (F2 at 17.35 Hz, F3
        without front tension at 17.2 Hz), which the prediction does not have: ``nmpc-drive+ekf``
        drove the pair into a growing 15 Hz oscillation (F3's roll-speed std 1.89 rad/s, the
        trim saturated), also on the true state.

    Returns
    -------
    PredictionModel
    """
    stand = stand or model.mill.pivot
    if stand not in model.stands:
        raise ParameterError(f"stand={stand!r} is not a stand of {model.mill.name}; valid: {', '.join(model.stands)}")
    if not 0 < torque_margin <= 1:
        raise ParameterError(f"torque_margin={torque_margin!r} out of range; valid (0, 1]")
    w = _weights(DRIVE_WEIGHTS, weights)
    sp = model.mill.stand(stand)
    gaps = [g for g in model.mill.gaps if stand in (g.upstream, g.downstream)] if tension_floor is not None else []
    if tension_floor is not None and not (math.isfinite(tension_floor) and 0 <= tension_floor < 1):
        raise ParameterError(f"tension_floor={tension_floor!r} out of range; valid None or [0, 1)")
    i_drive = [model.index(f"{stand}.{s}") for s in STAND_STATES]
    i_ten = [model.index(f"{g.name}.tension") for g in gaps]
    idx = np.array(i_drive + i_ten)  # plant states predicted: the drive, then the neighbouring tensions
    npl = idx.size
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
    i_xi, i_l = npl, npl + 1  # the torque-trim integral, the first line state
    nz = npl + 1 + 2 * nl
    z = ca.SX.sym("z", nz)  # drive states, neighbouring tensions, the torque-trim integral, the line oscillators
    u = ca.SX.sym("u", 1)
    up = ca.SX.sym("u_prev", 1)
    th = ca.SX.sym("theta", nx + np_ + n_d)
    zeq = ca.SX.sym("z_eq", nz)
    xm, p, d = th[:nx], th[nx:nx + np_], th[nx + np_]
    p0 = _sub_expr(p, [i_exc], [0.0])

    def plant(zz, uu):
        x_full = _sub_expr(xm, idx, [zz[i] for i in range(npl)])
        u_full = _sub_expr(ca.SX.zeros(nu_p), iu, [uu[0]])
        return x_full, u_full

    xf, uf = plant(z, u)
    xdot = model.f(xf, uf, p0, 0.0)[idx.tolist()]
    d_lines = sum(z[i_l + 2 * i] for i in range(nl)) if nl else 0
    xdot[2] -= (d + d_lines) / sp.J_L  # omega_L: disturbance load torque (slow part + lines)
    osc = []
    for i, wl in enumerate(lines):  # c' = w s, s' = -w c: the line c = A cos(w t + phi)
        osc += [wl * z[i_l + 1 + 2 * i], -wl * z[i_l + 2 * i]]
    xdot = ca.vertcat(xdot, u - z[i_xi] / tau, *osc)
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
    pres = [p[model.schedule_index(f"{g.name}.present")] for g in gaps]
    # the tension rows' weights: the gap's strip, and for the back gap the stand's front strip too (the
    # back tension acts on the held upstream neighbour's roll; see tension_floor in the docstring)
    ist = model.stands.index(stand)
    front = (p[model.schedule_index("exit_tension")] if ist == len(model.stands) - 1
             else p[model.schedule_index(f"{model.mill.gaps[ist].name}.present")])
    w_ten = [pres[j] * (front if g.downstream == stand else 1) for j, g in enumerate(gaps)]
    r = ca.vertcat(
        wt("shaft_torque") * (T_ML - T_ML_eq),
        wt("twist_rate") * (z[1] / n - z[2]),
        wt("speed") * (z[2] - zeq[2]),
        *[wt("tension") * w_ten[j] * (z[5 + j] - zeq[5 + j]) for j in range(len(gaps))],
        wt("input") * u,
        wt("input_rate") * (u - up),
        wt("input_integral") * z[i_xi],
        w["regularization"] * (z[:i_l] - zeq[:i_l]) / ca.DM(z_scale[:i_l]),  # not the (uncontrollable) lines
    )
    residual = ca.Function("drive_r", [z, u, up, th, zeq], [r], ["z", "u", "u_prev", "theta", "z_eq"], ["r"])
    T_lim = torque_margin * sp.T_M_max
    dT_lim = torque_margin * sp.dT_M_max
    # tension floor (soft): a gap holding strip keeps at least tension_floor of its set point;
    # the row is 1 at the set point and 0 at the floor (scaled by the set point's distance to it)
    floor = [pres[j] * (z[5 + j] - g.sigma_ref) / ((1 - tension_floor) * g.sigma_ref) for j, g in enumerate(gaps)]
    c = ca.vertcat(T_ref / T_lim, xdot[3] / dT_lim, *floor)
    n_c = 2 + len(gaps)
    constraint = ca.Function("drive_c", [z, u, th], [c], ["z", "u", "theta"], ["c"])
    # equilibrium with u = 0 from the measured drive state
    res = ca.Function("drive_eq_res", [z, th], [f(z, 0.0, th)])
    guess = ca.Function("drive_eq_guess", [th], [ca.vertcat(xm[idx.tolist()], ca.DM.zeros(1 + 2 * nl))])
    # lam = 1e-6 (as the tension model's): the neighbouring tensions are only weakly determined by the
    # equilibrium equations; with 1e-9 rounding noise of 1e-13 in theta moved them by 4e-4 of their
    # scale (csp-f2-f4, hundreds of N m in the command between two evaluations of the same design),
    # with 1e-6 by 1.5e-7, the equilibrium itself moving by less than that noise did
    equilibrium = _levenberg_marquardt(res, guess, th.numel(), z_scale, n_newton, lam=1e-6)
    umax = 0.25 * sp.T_M_max if u_max is None else float(u_max)
    if not (math.isfinite(umax) and umax > 0):
        raise ParameterError(f"u_max={u_max!r} N m out of range; valid (0, inf)")
    z_off = np.zeros(nz)  # no trim-dependent constants in the generated code: one build per model
    key = hashlib.sha1(repr((model.mill, stand, w, umax, torque_margin, n_newton, tau, lines, rate_bound,
                             tension_floor, "back tension weighed with the front strip")).encode()).hexdigest()
    return PredictionModel(
        name=f"drive_{stand}",
        f=f,
        residual=residual,
        constraint=constraint,
        c_lb=np.concatenate([-np.ones(2), -np.ones(len(gaps))]),
        c_ub=np.concatenate([np.ones(2), np.full(len(gaps), np.inf)]),
        # every row soft: the torque and torque-rate limits by the exact penalty (a QP stays
        # feasible when the drive saturates), the tension floors by the ordinary one
        c_soft=np.ones(n_c, dtype=bool),
        c_limit=np.arange(n_c) < 2,
        equilibrium=equilibrium,
        u_lb=np.array([-umax]),
        u_ub=np.array([umax]),
        du_rate=np.array([torque_margin * sp.dT_M_max if rate_bound else np.inf]),
        z_scale=z_scale,
        z_offset=z_off,
        u_scale=np.asarray(model.input_scale)[iu],
        z_index=idx,
        u_index=iu,
        z_names=tuple(f"{stand}.{s}" for s in STAND_STATES) + tuple(f"{g.name}.tension" for g in gaps)
        + (f"{stand}.torque_trim_integral",) + tuple(f"{stand}.line{i}_{c}" for i in range(nl) for c in ("cos", "sin")),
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


def _held_states(model, hold) -> list[int]:
    """Plant-state indices of ``hold`` (state names or kinds) for :func:`tension_prediction_model`."""
    if isinstance(hold, str):
        hold = (hold,)
    mill = model.mill
    kinds = {n.split(".", 1)[1] for n in model.state_names}
    kept = {f"{mill.pivot}.{s}" for s in STAND_STATES if s != "speed_int"}
    kept |= {f"{g.name}.{s}" for g in mill.gaps for s in ("tension", "looper_angle", "looper_rate")}
    out = []
    for h in hold:
        h = str(h).strip()
        names = [n for n in model.state_names if n == h or n.split(".", 1)[1] == h]
        if not names:
            raise ParameterError(f"hold: {h!r} is neither a state nor a state kind; valid: "
                                 f"{', '.join(sorted(kinds))} or a state name")
        for n in names:
            if n in kept:
                raise ParameterError(f"hold: {n!r} must be predicted (cost, constraints or inputs act on it); "
                                     f"valid: other states, e.g. speed_int, looper_int")
            out.append(model.index(n))
    return sorted(set(out))


TENSION_WEIGHTS = {
    # stage residuals (weight, physical scale): cost = (weight * value / scale)^2.  Tuned on the
    # nonlinear csp-f2-f4 steady and tail-out runs; the tension channel's authority, not the
    # weights, limits the damping (docs/targets.md).
    "shaft_torque": (1.0, 5.0e3),  # N m: pivot-stand shaft-torque deviation from equilibrium
    "twist_rate": (1.0, 0.05),  # rad/s: pivot-stand omega_M / n - omega_L
    "roll_speed": (0.0, 0.05),  # rad/s: pivot-stand roll-speed deviation (weight 0: not in the cost)
    "tension": (1.0, 3.0e6),  # Pa: gap tension deviation from its set point (5 % of 60 MPa)
    "looper_angle": (1.0, 0.05),  # rad: looper angle deviation from its set point
    "looper_input": (1.0, 2.0e4),  # N m: looper torque trim
    "speed_input": (1.0, 0.01),  # fraction of the stand's speed reference: speed trim
    "torque_input": (1.0, 1.0e5),  # N m: a neighbour's motor-torque trim (neighbour_torque)
    "neighbour_shaft_torque": (1.0, 1.0e3),  # N m: a neighbour's shaft-torque deviation (neighbour_torque)
    # rad/s: a neighbour's omega_M / n - omega_L and its roll-speed deviation (neighbour_torque;
    # weight 0, the default, leaves the term out of the cost)
    "neighbour_twist_rate": (0.0, 0.05),
    "neighbour_roll_speed": (0.0, 0.05),
    "input_rate": (1.0, 0.05),  # per sample, as a fraction of the input's bound
    "regularization": 1e-3,
}


def tension_prediction_model(model, inputs=None, weights: dict | None = None,
                             tension_band: float = 0.15, looper_range: float = math.radians(10.0),
                             looper_max: float | None = None, speed_trim_max: float = 0.02,
                             n_newton: int = 2, hold=(), neighbour_torque: bool = False,
                             torque_max=None, lines=(), known=()) -> PredictionModel:
    """Whole-mill prediction model for :class:`NMPCTension` (``model.f`` with the excitation off).

    The inputs are the loopers' torque trims and the speed-reference trims of the
    pivot stand's neighbours (the tension actuators; the pivot's own motor is not
    used), with ``neighbour_torque`` also the neighbours' motor-torque trims.  The cost
    weighs the pivot stand's torsional motion, the gap tensions and looper angles
    against their set points (with ``neighbour_torque`` also the neighbours' shaft-torque
    deviations from their equilibrium), input size and rate; the tension band and the
    looper angle range are soft constraints.

    Parameters
    ----------
    model : :class:`vibctl.plant.model.MillModel` with at least one gap.
    inputs : plant input names (default: every ``G.looper_torque`` and the pivot's neighbours' ``S.speed_trim``).
    weights : overrides of :data:`TENSION_WEIGHTS`.
    tension_band : allowed relative tension deviation (a soft bound on the peak), in (0, 1).
        Default 0.15: the target is an RMS deviation of 10 %, whose sinusoidal peak is 14 %; a
        10 % peak band is touched by the tooth-forced F3-F4 tension ripple at Table 1's speeds
        (RMS 7.4 %) and made two thirds of the steps solve the full QP.
    looper_range : allowed looper angle deviation in rad, in (0, 1].
    looper_max : looper torque-trim bound in N m (default ``min(1e5, T_lp_max / 2)``: a looper
        motor of the usual 1e5 N m class, headroom left for the tension-holding feedforward).
    speed_trim_max : speed-trim bound as a fraction of the stand's speed reference, in (0, 0.2].
    n_newton : Levenberg-Marquardt steps of the equilibrium solve.
    hold : plant states held at their measured values over the horizon instead of predicted
        (a reduced-order prediction model): state names (``"F2.speed_int"``) or state kinds
        (``"speed_int"``: that state of every stand or gap).  Default ``()``: every state
        predicted.  States the cost, the constraints or the inputs act on directly cannot be
        held (the pivot's torsional states, gap tensions and looper angles and rates).
    neighbour_torque : also the pivot's neighbours' ``S.torque_trim`` as inputs (default inputs
        only) and their shaft torques in the cost (``neighbour_shaft_torque``).
    torque_max : ``{input name: bound in N m}`` of the torque-trim inputs (the drive's headroom
        at the trim); default ``T_M_max / 2`` of the stand.
    lines : angular frequencies (rad/s) of an internal model of the pivot's load-torque
        disturbance lines (its tooth lines, :func:`tooth_line_frequencies`), as in
        :func:`drive_prediction_model`: harmonic oscillators, two states each appended to ``z``
        and started from a :class:`LineObserver`'s split of the pivot's estimated load torque,
        added to the pivot's load torque over the horizon, so that the predicted oscillation
        holds the tooth forcing the design must answer.  Default ``()``: the disturbance is
        held over the horizon.
    known : plant input names (torque trims) on which a known torque acts besides the model's
        own inputs (the tail brake, :mod:`vibctl.controllers.tail`): one more entry of ``d`` per
        name (N m, after the stands' disturbances), added to that input over the horizon.
        Default ``()``.

    Returns
    -------
    PredictionModel

    Examples
    --------
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.presets import load_preset
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> tension_prediction_model(m, hold=("speed_int", "looper_int")).nz
    18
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
    w = _weights(TENSION_WEIGHTS, weights)
    names = mill.stand_names
    ip = names.index(mill.pivot)
    if inputs is None:
        inputs = [f"{g.name}.looper_torque" for g in mill.gaps if g.looper is not None]
        inputs += [f"{names[j]}.speed_trim" for j in (ip - 1, ip + 1) if 0 <= j < len(names)]
        if neighbour_torque:
            inputs += [f"{names[j]}.torque_trim" for j in (ip - 1, ip + 1) if 0 <= j < len(names)]
    inputs = list(inputs)
    torque_max = dict(torque_max or {})
    for n in inputs:
        if n not in model.input_names:
            raise ParameterError(f"unknown input {n!r}; valid: {', '.join(model.input_names)}")
        if n.endswith("torque_trim") and n.split(".")[0] == mill.pivot:
            raise ParameterError(f"input {n!r} is the pivot's own motor: nmpc-tension acts through tension only")
    iu = np.array([model.input_index(n) for n in inputs])
    nx, nu_p, np_ = model.nx, model.nu, model.np_
    i_held = _held_states(model, hold)
    idx = np.array([i for i in range(nx) if i not in i_held])  # plant states predicted
    pos = {int(i): j for j, i in enumerate(idx)}  # plant state index -> entry of z
    lines = tuple(float(x) for x in (lines or ()))
    for x in lines:
        if not (math.isfinite(x) and 0 < x < math.pi / 1e-4):
            raise ParameterError(f"lines: {x!r} rad/s out of range; valid (0, pi / 1e-4)")
    nl = len(lines)
    npl = idx.size  # plant states predicted; then two oscillator states per line
    nz, nu = npl + 2 * nl, len(inputs)
    known = tuple(known or ())
    for n in known:
        if n not in model.input_names:
            raise ParameterError(f"unknown input {n!r}; valid: {', '.join(model.input_names)}")
    n_d = len(names) + len(known)
    z = ca.SX.sym("z", nz)
    u = ca.SX.sym("u", nu)
    up = ca.SX.sym("u_prev", nu)
    th = ca.SX.sym("theta", nx + np_ + n_d)
    zeq = ca.SX.sym("z_eq", nz)
    xm, p, d = th[:nx], th[nx:nx + np_], th[nx + np_:]
    p0 = _sub_expr(p, [model.schedule_index("excitation")], [0.0])
    u_full = _sub_expr(ca.SX.zeros(nu_p), iu, [u[i] for i in range(nu)])
    if known:  # the known torques (d after the stands' entries) on their inputs
        ik = [model.input_index(n) for n in known]
        u_full = _sub_expr(u_full, ik, [u_full[i] + d[len(names) + k] for k, i in enumerate(ik)])
    x_full = _sub_expr(xm, idx, [z[j] for j in range(npl)])  # held states: their measured values
    xdot = model.f(x_full, u_full, p0, 0.0)
    wl = [model.index(f"{s.name}.omega_L") for s in mill.stands]
    xdot = _sub_expr(xdot, wl, [xdot[j] - d[i] / mill.stands[i].J_L for i, j in enumerate(wl)])[idx.tolist()]
    piv = mill.stand(mill.pivot)
    if nl:  # the pivot's disturbance lines: c' = w s, s' = -w c, their sum added to its load torque
        j_wl = pos[model.index(f"{mill.pivot}.omega_L")]
        xdot[j_wl] -= sum(z[npl + 2 * i] for i in range(nl)) / piv.J_L
        osc = []
        for i, w_l in enumerate(lines):
            osc += [w_l * z[npl + 2 * i + 1], -w_l * z[npl + 2 * i]]
        xdot = ca.vertcat(xdot, *osc)
    f = ca.Function("tension_f", [z, u, th], [xdot], ["z", "u", "theta"], ["zdot"])
    yv = model.y(x_full, u_full, p0, 0.0)
    i_T = model.output_index(f"{mill.pivot}.shaft_torque")
    T_ML = yv[i_T]
    T_ML_eq = model.y(_sub_expr(xm, idx, [zeq[j] for j in range(npl)]), ca.DM.zeros(nu_p), p0, 0.0)[i_T]
    z_scale = np.concatenate([np.asarray(model.state_scale)[idx], np.full(2 * nl, LINE_SCALE)])
    wt = lambda k: w[k][0] / w[k][1]  # noqa: E731
    zs = lambda name: z[pos[model.index(name)]]  # noqa: E731
    res = [wt("shaft_torque") * (T_ML - T_ML_eq),
           wt("twist_rate") * (zs(f"{mill.pivot}.omega_M") / piv.gear_ratio - zs(f"{mill.pivot}.omega_L"))]
    x_eq = _sub_expr(xm, idx, [zeq[j] for j in range(npl)])
    if w["roll_speed"][0] > 0:
        i_L = model.index(f"{mill.pivot}.omega_L")
        res.append(wt("roll_speed") * (x_full[i_L] - x_eq[i_L]))
    if neighbour_torque:
        # the neighbours' shaft torques against their equilibrium (their drives move them)
        y_eq = model.y(x_eq, ca.DM.zeros(nu_p), p0, 0.0)
        for j in (ip - 1, ip + 1):
            if 0 <= j < len(names):
                k = model.output_index(f"{names[j]}.shaft_torque")
                load = p[model.schedule_index(f"{names[j]}.load")]
                res.append(wt("neighbour_shaft_torque") * load * (yv[k] - y_eq[k]))
                nb = mill.stands[j]
                i_M, i_L = model.index(f"{nb.name}.omega_M"), model.index(f"{nb.name}.omega_L")
                if w["neighbour_twist_rate"][0] > 0:
                    res.append(wt("neighbour_twist_rate") * load * (x_full[i_M] / nb.gear_ratio - x_full[i_L]))
                if w["neighbour_roll_speed"][0] > 0:
                    res.append(wt("neighbour_roll_speed") * load * (x_full[i_L] - x_eq[i_L]))
    cons = []
    for g in mill.gaps:
        pres = p[model.schedule_index(f"{g.name}.present")]
        sig = zs(f"{g.name}.tension")
        res.append(wt("tension") * pres * (sig - g.sigma_ref))
        cons.append(pres * (sig - g.sigma_ref) / (tension_band * g.sigma_ref))
        if g.looper is not None:
            th_l = zs(f"{g.name}.looper_angle")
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
        elif kind == "torque_trim":
            sp = mill.stand(owner)
            bound = float(torque_max.get(n, 0.5 * sp.T_M_max))
            unit = w["torque_input"][1]
            rate = sp.dT_M_max  # the drive's own torque rate
        else:
            w_ref = model.nominal_schedule[model.schedule_index(f"{owner}.omega_ref")]
            bound = speed_trim_max * w_ref
            unit = w["speed_input"][1] * w_ref
            rate = 20.0 * bound  # full trim in 50 ms
        if not (math.isfinite(bound) and bound > 0):
            raise ParameterError(f"bound of input {n!r} = {bound!r} must be finite and > 0")
        u_lb.append(-bound)
        u_ub.append(bound)
        du_rate.append(rate)
        u_unit.append(unit)
    u_unit = np.array(u_unit)
    w_in = np.array([w["looper_input"][0] if n.endswith("looper_torque") else
                     w["torque_input"][0] if n.endswith("torque_trim") else w["speed_input"][0] for n in inputs])
    res += [w_in * u / ca.DM(u_unit)]
    res += [w["input_rate"][0] / w["input_rate"][1] * (u - up) / ca.DM(np.array(u_ub))]
    res += [w["regularization"] * (z[:npl] - zeq[:npl]) / ca.DM(z_scale[:npl])]  # not the (uncontrollable) lines
    r = ca.vertcat(*res)
    residual = ca.Function("tension_r", [z, u, up, th, zeq], [r], ["z", "u", "u_prev", "theta", "z_eq"], ["r"])
    c = ca.vertcat(*cons)
    constraint = ca.Function("tension_c", [z, u, th], [c], ["z", "u", "theta"], ["c"])
    # equilibrium of the whole mill (held states included: where the plant settles), restricted
    # to the predicted states
    xa = ca.SX.sym("x", nx)
    u_known = ca.SX.zeros(nu_p)  # u = 0 but the known torques: the equilibrium they hold the plant in
    if known:
        u_known = _sub_expr(u_known, ik, [d[len(names) + k] for k in range(len(ik))])
    xdot_a = model.f(xa, u_known, p0, 0.0)
    xdot_a = _sub_expr(xdot_a, wl, [xdot_a[j] - d[i] / mill.stands[i].J_L for i, j in enumerate(wl)])
    resf = ca.Function("tension_eq_res", [xa, th], [xdot_a])
    guess = ca.Function("tension_eq_guess", [th], [xm])
    equilibrium = _levenberg_marquardt(resf, guess, th.numel(), np.asarray(model.state_scale), n_newton, lam=1e-6)
    if i_held or nl:
        TH = ca.MX.sym("theta", th.numel())
        equilibrium = ca.Function("equilibrium", [TH], [ca.vertcat(equilibrium(TH)[idx.tolist()], ca.MX.zeros(2 * nl))],
                                  ["theta"], ["z_eq"])
    z_off = np.zeros(nz)
    key = hashlib.sha1(repr((model.mill, inputs, w, tension_band, looper_range, looper_max, speed_trim_max,
                             n_newton) + ((tuple(i_held),) if i_held else ())
                            + ((True, tuple(sorted(torque_max.items()))) if neighbour_torque else ())
                            + ((("lines",) + lines) if nl else ())
                            + ((("known",) + known) if known else ())).encode()).hexdigest()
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
        z_index=idx,
        u_index=iu,
        z_names=tuple(model.state_names[i] for i in idx)
        + tuple(f"{mill.pivot}.line{i}_{c}" for i in range(nl) for c in ("cos", "sin")),
        u_names=tuple(inputs),
        n_x=nx,
        n_p=np_,
        n_d=n_d,
        n_u_plant=nu_p,
        key=key[:16],
        n_aux=2 * nl,
        lines=lines,
        line_d_index=ip,
    )


