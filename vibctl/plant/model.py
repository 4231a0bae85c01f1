"""The nonlinear mill plant as CasADi functions.

:func:`build_model` turns a :class:`~vibctl.plant.params.MillParams` into a
:class:`MillModel` whose CasADi functions serve simulation, trim, linearization,
estimation and optimal control alike:

* ``f(x, u, p, t) -> xdot``     right-hand side,
* ``y(x, u, p, t) -> y``        named physical outputs (shaft torque, forces, ...),
* ``step(x, u, p, t) -> x_next`` one sample of RK4 substeps (see :meth:`MillModel.step_function`).

``x`` are the states, ``u`` the actuator trims a damping controller sets, ``p`` the
*schedule* (strip presence, event factors, excitation switch, speed references)
which the simulator holds constant over a sample, and ``t`` the time in s (for the
excitation phases).

Per stand ``S`` (drive, actuator and basic speed PI; see docs/model.md)::

    J_M dw_M/dt = n T_M (1 + xi cos w_m t) ... referred:  J_M dw_M/dt = T_M r(t) - T_ML / n - C_M w_M
    J_L dw_L/dt = T_ML - lambda T_L - C_L w_L
    d(dtheta)/dt = w_M / n - w_L
    T_ML = K (1 - dtheta^2 / 6) dtheta + C (1 + gamma dw^2) dw,     dw = w_M / n - w_L
           (with a spindle clearance b = backlash_rad > 0: dtheta -> dz(dtheta) = dtheta - clip(dtheta,
           -b/2, b/2), dw -> dz'(dtheta) dw, dz smoothed over 1 % of b)
    T_L  = P R mu g(w_L) + (T_B - T_F) R,   mu = a exp(-b R |w_L| + c)
           (g = turning_sign: the deformation torque opposes the roll's turning; g = 1 from STALL_SPEED up)
    P    = B l_c' Q_P (K_d - 0.7 s_b - 0.3 s_f) (1 + kappa cos(w_r t) cos(z_a w_r t))
    tau_T dT_M/dt = sat(T_ref) - T_M,   T_ref = x_I + K_p e + u_T + s lambda T_ff,   dx_I/dt = K_i e,
    e = s (w_ref + u_w + (looper trim) - w_M),   s: speed_loop (basic automation on), T_ff: set-up
    load-torque feedforward; P is force_adapt x the formula's force (output S.rolling_force_raw)

Drive-train options of a stand (default off; their states after every other state, docs/model.md)::

    J_S > 0 (three inertias):  J_M dw_M/dt = T_M r(t) - T_MS / n - C_M w_M,   J_S dw_S/dt = T_MS - T_ML,
        d(dtheta_S)/dt = w_M / n - w_S,   T_MS = K_S dtheta_S + C_S (w_M / n - w_S),
        T_ML on the spindle's twist dtheta - dtheta_S and rate w_S - w_L (dtheta stays the whole train's)
    torque_loop_hz > 0:  dT_M/dt = clip(r_T, +-dT_M_max),  dr_T/dt = w_T^2 (sat(T_ref) - T_M) - 2 zeta_T w_T r_T

Per gap ``G`` between stand i and i+1 (tension stress s in Pa)::

    v_out,i = (1 + f_i(s_b, s_f)) R_i w_L,i,     v_in,i+1 = v_out,i+1 h_i+1 / H_i+1
    ds/dt = E_s / (L + l(theta)) (v_in,i+1 - v_out,i + l'(theta) dtheta/dt)       (s >= 0)
    J_lp theta'' = T_lp - s B h l'(theta) - T_w(theta) - D_lp theta'
    T_lp = s_ref B h l'(theta) + T_w(theta) + u_lp        (tension-holding feedforward)

The arm has end stops at 5 and 45 deg.

with the looper geometry l(theta) of Choi, Rossiter & Fleming (2007), the tension
torque from virtual work (force times dl/dtheta) and the gravity moment of arm and
strip.  The angle PI trims the upstream stand's speed (mass-flow loop).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from vibctl.plant.params import LOOPER_PARAMS, LooperParams, MillParams, ParameterError, StandParams, apply_overrides
from vibctl.plant.rolling import PassState, forward_slip, solve_pass

__all__ = ["MillModel", "build_model", "rk4_step_function", "ModelFamily", "model_family", "looper_strip_length", "STAND_STATES", "GAP_STATES", "DRIVE_TRAIN_STATES", "ParametricModel",
           "parametric_model", "parameter_target", "tear_strengths", "TEAR_FACTOR", "STALL_SPEED",
           "turning_sign"]

G_ACC = 9.81
TAU_RELAX = 0.005  # s: a gap without strip relaxes its (numerical) tension state to zero
TEAR_FACTOR = 3**0.5 / 2  # a span's tear strength per Pa of its downstream stand's K_d (tear_strengths)
TAU_AW = 0.05  # s: back-calculation anti-windup time constant of the speed PI
#: rad/s: roll speed below which the roll-gap deformation torque turns with a stalling or reversing roll
#: (:func:`turning_sign`); at and above it the torque law is the forward-rolling one exactly
STALL_SPEED = 0.5
LOOPER_THETA_MIN = math.radians(5.0)  # rad: looper arm end stops (working range 5-45 deg)
LOOPER_THETA_MAX = math.radians(45.0)
LOOPER_STOP_K = 1e7  # N m/rad: end-stop stiffness
LOOPER_STOP_D = 2e5  # N m s/rad: end-stop damping (about critical for J_lp ~ 1500 kg m^2)

STAND_STATES = ("twist", "omega_M", "omega_L", "motor_torque", "speed_int")
#: a stand's states of the drive-train options, after every other state: ``motor_twist`` and ``omega_S``
#: with ``J_S > 0`` (three inertias), ``motor_torque_rate`` with ``torque_loop_hz > 0``
DRIVE_TRAIN_STATES = ("motor_twist", "omega_S", "motor_torque_rate")
LOOPER_STATES = ("looper_angle", "looper_rate", "looper_int")
GAP_STATES = ("tension",) + LOOPER_STATES
STAND_INPUTS = ("torque_trim", "speed_trim")
STAND_SCHEDULE = ("load", "force_factor", "omega_ref")
GAP_SCHEDULE = ("present", "looper_ff")
MILL_SCHEDULE = ("entry_tension", "exit_tension", "excitation", "speed_loop")


def turning_sign(omega, speed: float = STALL_SPEED):
    """Smooth sign of a roll speed ``omega`` (rad/s): the direction the roll-gap deformation torque opposes.

    ``g(x) = x (3 - x^2) / 2`` of ``x = clip(omega / speed, -1, 1)``: odd, continuously differentiable
    (slope ``1.5 / speed`` at standstill, 0 at ``|omega| = speed``) and exactly ``+1`` / ``-1`` for
    ``|omega| >= speed``, so a roll turning forward faster than ``speed`` (every set point) sees the
    forward-rolling torque law bit for bit.  Floats or CasADi symbols.

    Examples
    --------
    >>> [float(turning_sign(w)) for w in (-2.0, -0.25, 0.0, 0.25, 0.5, 7.45)]
    [-1.0, -0.6875, 0.0, 0.6875, 1.0, 1.0]
    """
    x = ca.fmin(ca.fmax(omega / speed, -1.0), 1.0)
    return x * (3.0 - x * x) / 2.0


def looper_strip_length(lp: LooperParams, L: float, theta):
    """Extra strip length taken up by a looper at angle ``theta`` (m).

    Choi, Rossiter & Fleming, "Looper and tension control in hot rolling mills: a
    survey", J. Process Control 17 (2007) 509-521: the strip runs from the upstream
    stand over the looper roll (pivot ``a`` downstream, ``H_p`` below the pass
    line, arm ``R1``, roll radius ``R2``) to the downstream stand.
    """
    y = lp.R1 * ca.sin(theta) + lp.R2 - lp.H_p
    x1 = lp.a + lp.R1 * ca.cos(theta)
    x2 = L - lp.a - lp.R1 * ca.cos(theta)
    return ca.sqrt(y**2 + x1**2) + ca.sqrt(y**2 + x2**2) - L


@dataclass(frozen=True)
class MillModel:
    """Symbolic plant of one mill, built once by :func:`build_model`."""

    mill: MillParams
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    schedule_names: tuple[str, ...]
    output_names: tuple[str, ...]
    f: ca.Function
    y: ca.Function
    passes: dict  # stand -> PassState at the set-point tensions
    nominal_schedule: np.ndarray
    input_scale: np.ndarray  # a physically sized unit of each input (Bryson scaling)
    state_scale: np.ndarray
    slip0: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def cache(self) -> dict:
        """The model's cache of what is derived from it (compiled functions, index arrays, ...),
        shared by the modules that build them; keys are tuples whose first entry names the kind."""
        return self._cache

    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def np_(self) -> int:
        return len(self.schedule_names)

    def index(self, name: str) -> int:
        """Index of a state by its ``STAND.SIGNAL`` name."""
        return self.state_names.index(name)

    def states_of(self, design: "MillModel") -> np.ndarray:
        """Indices into this model's states of ``design``'s states, by name (a plant with drive-train
        options has the design model's states and its own after them); cached.

        Raises
        ------
        ParameterError
            ``design`` has a state this model has not (a design model with a drive-train option the
            plant lacks).
        """
        key = ("states_of", design.state_names)
        if key not in self._cache:
            missing = [n for n in design.state_names if n not in self.state_names]
            if missing:
                raise ParameterError(f"the design model's states {', '.join(missing)} are not the plant's: the "
                                     "design model has a drive-train option (J_S, torque_loop_hz) the plant lacks")
            self._cache[key] = np.array([self.state_names.index(n) for n in design.state_names], dtype=int)
        return self._cache[key]

    def input_index(self, name: str) -> int:
        return self.input_names.index(name)

    def schedule_index(self, name: str) -> int:
        return self.schedule_names.index(name)

    def output_index(self, name: str) -> int:
        return self.output_names.index(name)

    def schedule(self, **values) -> np.ndarray:
        """Nominal schedule with entries replaced, e.g. ``schedule(excitation=0)``.

        Keys use ``__`` for the dot and ``_`` for the dash of a name
        (``F3__load``) or pass a dict as ``schedule(**{"F3.load": 0})``.
        """
        p = self.nominal_schedule.copy()
        for k, v in values.items():
            p[self.schedule_index(k)] = v
        return p

    def step_function(self, dt: float, n_sub: int = 4) -> ca.Function:
        """One controller sample: ``n_sub`` classic RK4 substeps of ``f`` (inputs held); cached."""
        key = ("step", float(dt), int(n_sub))
        if key not in self._cache:
            self._cache[key] = rk4_step_function(self, float(dt), int(n_sub))
        return self._cache[key]

    @cached_property
    def tension_indices(self) -> tuple[int, ...]:
        return tuple(self.index(f"{g}.tension") for g in self.gaps)

    @cached_property
    def stands(self) -> tuple[str, ...]:
        return self.mill.stand_names

    @cached_property
    def gaps(self) -> tuple[str, ...]:
        return self.mill.gap_names


class _SymbolList:
    """Named CasADi symbols declared one by one, with a number attached to each (scale or nominal)."""

    def __init__(self, symbolic: bool = True):
        self.syms, self.names, self.values, self.symbolic = [], [], [], symbolic

    def add(self, name: str, value: float) -> ca.SX | None:
        s = ca.SX.sym(name) if self.symbolic else None
        self.syms.append(s)
        self.names.append(name)
        self.values.append(value)
        return s


def rk4_step_function(model: MillModel, dt: float, n_sub: int, f: ca.Function | None = None,
                      n_numbers: int = 0) -> ca.Function:
    """One sample of ``n_sub`` classic RK4 substeps of ``f`` (inputs held), tension states clipped at zero.

    Parameters
    ----------
    model : the plant (its sizes and tension states).
    dt : the sample in s.
    n_sub : substeps per sample.
    f : ``(x, u, p, t) -> xdot`` (default ``model.f``), or, with ``n_numbers > 0``,
        ``(x, u, p, t, c) -> xdot``: ``model.f`` with its numbers as the input ``c``
        (:func:`vibctl.native.lifting.lifted_function`).
    n_numbers : the size of ``c`` (0: ``f`` has no such input).

    Returns
    -------
    casadi.Function
        ``step(x, u, p, t) -> x_next``, or ``step(x, u, p, t, c) -> x_next`` with ``n_numbers``: the
        same operations in the same order, so with ``c`` the numbers of ``model.f`` it computes
        ``model.step_function(dt, n_sub)`` bit for bit.
    """
    f = model.f if f is None else f
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    p = ca.SX.sym("p", model.np_)
    t = ca.SX.sym("t")
    c = [ca.SX.sym("c", n_numbers)] if n_numbers else []
    h = dt / n_sub
    xk = x
    for k in range(n_sub):
        tk = t + k * h
        k1 = f(xk, u, p, tk, *c)
        k2 = f(xk + 0.5 * h * k1, u, p, tk + 0.5 * h, *c)
        k3 = f(xk + 0.5 * h * k2, u, p, tk + 0.5 * h, *c)
        k4 = f(xk + h * k3, u, p, tk + h, *c)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    # a strip cannot push: tension states are clipped at zero (slack is reported by the simulator)
    for i in model.tension_indices:
        xk[i] = ca.fmax(xk[i], 0)
    # common subexpressions merged: what the substeps' stages share (terms of the schedule and of the
    # numbers, a stage's own repeated terms) is computed once, the same operations on the same values
    # (csp-f2-f4: 9988 -> 8454 instructions, 208 -> 87 cosines a step; records unchanged)
    opts = {"cse": True}
    if c:
        return ca.Function("step_c", [x, u, p, t, *c], [xk], ["x", "u", "p", "t", "c"], ["x_next"], opts)
    return ca.Function("step", [x, u, p, t], [xk], ["x", "u", "p", "t"], ["x_next"], opts)


#: smoothing width of the spindle-clearance dead zone, as a fraction of the clearance
BACKLASH_SMOOTHING = 0.01


def _softplus(z):
    """``log(1 + exp(z))`` without overflow."""
    return ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z)))


def _dead_zone(tw, b: float):
    """Twist beyond a clearance of total width ``b``: ``tw - clip(tw, -b/2, b/2)``, smoothed by softplus
    over ``BACKLASH_SMOOTHING * b`` (exact to ``e * exp(-|tw - b/2| / e)`` away from the edges)."""
    e = BACKLASH_SMOOTHING * b
    return e * (_softplus((tw - b / 2) / e) - _softplus((-tw - b / 2) / e))


def _dead_zone_slope(tw, b: float):
    """``d _dead_zone / d tw``: 1 in contact, 0 inside the clearance (logistic edges)."""
    e = BACKLASH_SMOOTHING * b
    return 1 + 0.5 * (ca.tanh((tw - b / 2) / (2 * e)) - ca.tanh((tw + b / 2) / (2 * e)))


def _boundary_sigma(mill: MillParams) -> tuple[float, float]:
    first, last = mill.stands[0], mill.stands[-1]
    return first.sigma_b0, last.sigma_f0


def stand_tensions(mill: MillParams) -> dict[str, tuple[float, float]]:
    """Set-point (back, front) tension stresses of every stand in Pa."""
    sb0, sf0 = _boundary_sigma(mill)
    out = {}
    n = len(mill.stands)
    for i, s in enumerate(mill.stands):
        sb = sb0 if i == 0 else mill.gaps[i - 1].sigma_ref
        sf = sf0 if i == n - 1 else mill.gaps[i].sigma_ref
        out[s.name] = (sb, sf)
    return out


def nominal_speeds(mill: MillParams) -> tuple[dict[str, float], dict[str, PassState], dict[str, float]]:
    """Roll speeds (rad/s) by mass flow from the pivot stand, passes and slips at set points."""
    tens = stand_tensions(mill)
    pivot = mill.stand(mill.pivot)
    # pass state at the pivot (speed enters only through the strain rate of K_d)
    speeds: dict[str, float] = {}
    passes: dict[str, PassState] = {}
    slips: dict[str, float] = {}
    w_piv = pivot.omega_r
    grade = mill.strip_grade
    ps = solve_pass(pivot, *tens[pivot.name], w_piv, grade=grade)
    f_piv = forward_slip(pivot, ps.R_flat, ps.K_d, *tens[pivot.name]) if not mill.paper_mode else 0.0
    flow = pivot.h * (1 + f_piv) * pivot.R * w_piv  # m^2/s per unit width
    for s in mill.stands:
        if s.omega_r is not None:
            w = s.omega_r
        else:
            # fixed point: slip and strain rate depend (weakly) on the speed
            w = flow / (s.h * s.R)
            for _ in range(50):
                ps_i = solve_pass(s, *tens[s.name], w, grade=grade)
                f_i = forward_slip(s, ps_i.R_flat, ps_i.K_d, *tens[s.name])
                w_new = flow / (s.h * (1 + f_i) * s.R)
                if abs(w_new - w) < 1e-12 * w:
                    break
                w = w_new
        speeds[s.name] = w
        passes[s.name] = solve_pass(s, *tens[s.name], w, grade=grade)
        slips[s.name] = (
            0.0 if mill.paper_mode else float(forward_slip(s, passes[s.name].R_flat, passes[s.name].K_d, *tens[s.name]))
        )
    return speeds, passes, slips


def tear_strengths(model: MillModel) -> np.ndarray:
    """The tension stress (Pa) at which each gap's strip tears, in ``model.mill.gaps`` order (inf: never).

    A gap's ``sigma_tear`` where given (0 or inf: the strip never tears); by default
    ``TEAR_FACTOR * K_d`` of the gap's downstream stand at the trim (``model.passes``).  Reason:
    ``K_d`` is the strip's plane-strain deformation resistance, which under von Mises is
    ``2 / sqrt(3)`` times its uniaxial flow stress; the span's strip is pulled uniaxially and, hot
    steel hardening hardly at all, necks and parts once its tension reaches that flow stress,
    ``sqrt(3) / 2 K_d``.  The downstream stand's ``K_d`` is taken at its entry temperature, the
    temperature of the strip in the span (the upstream stand's is at the hotter entry of its own
    pass); its strain-rate term is the pass's, where a neck strains faster than the span's
    elastic strip.  For csp-f2-f4 this gives 232 MPa in F2-F3 and 280 MPa in F3-F4 (set points
    60 MPa); csp-f1-f6's F1-F2 holds 189 MPa at a 109 MPa set point.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> [round(s / 1e6) for s in tear_strengths(build_model(load_preset("csp-f2-f4")))]
    [232, 280]
    """
    out = np.empty(len(model.mill.gaps))
    for j, g in enumerate(model.mill.gaps):
        if g.sigma_tear is None:
            out[j] = TEAR_FACTOR * model.passes[g.downstream].K_d
        else:
            out[j] = math.inf if g.sigma_tear in (0.0, math.inf) else float(g.sigma_tear)
    return out


def build_model(mill: MillParams) -> MillModel:
    """Build the symbolic plant of ``mill`` (see the module docstring for the equations).

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> m.nx, m.nu
    (23, 8)
    """
    if not isinstance(mill, MillParams):
        hint = f" (load it first: build_model(load_preset({mill!r})))" if isinstance(mill, str) else ""
        raise TypeError(f"build_model expects a MillParams, got {type(mill).__name__}{hint}")
    eq = _equations(mill, mill)
    f = ca.Function("f", [eq.x, eq.u, eq.p, eq.t], [eq.xdot], ["x", "u", "p", "t"], ["xdot"])
    yf = ca.Function("y", [eq.x, eq.u, eq.p, eq.t], [eq.yv], ["x", "u", "p", "t"], ["y"])
    return MillModel(
        mill=mill,
        state_names=eq.state_names,
        input_names=eq.input_names,
        schedule_names=eq.schedule_names,
        output_names=eq.output_names,
        f=f,
        y=yf,
        passes=eq.passes,
        nominal_schedule=eq.nominal_schedule,
        input_scale=eq.input_scale,
        state_scale=eq.state_scale,
        slip0=eq.slips,
    )


@dataclass(frozen=True)
class _Equations:
    """The symbols and expressions of the plant's equations (what :func:`build_model` wraps)."""

    x: ca.SX
    u: ca.SX
    p: ca.SX
    t: ca.SX
    xdot: ca.SX
    yv: ca.SX
    state_names: tuple
    input_names: tuple
    schedule_names: tuple
    output_names: tuple
    passes: dict
    slips: dict
    nominal_schedule: np.ndarray
    input_scale: np.ndarray
    state_scale: np.ndarray


def _declarations(mill: MillParams, speeds: dict, passes: dict, symbolic: bool = True):
    """The states, inputs and schedule of ``mill`` in their order, each with its scale or nominal value
    (numbers of ``mill``, its set-point ``speeds`` and ``passes``), their symbols (None without
    ``symbolic``: the numbers only) and the time symbol: ``(states, inputs, schedule, t, S, Gs,
    p_entry, p_exit, exc, speed_loop)``, ``S`` and ``Gs`` the symbols per stand and per gap."""
    states, inputs, schedule = _SymbolList(symbolic), _SymbolList(symbolic), _SymbolList(symbolic)
    state, inp, sched = states.add, inputs.add, schedule.add  # (name, scale or nominal value) -> symbol

    t = ca.SX.sym("t") if symbolic else None
    S = {}  # per-stand symbols
    for s in mill.stands:  # declarations: the scales are numbers of the preset
        T_nom = passes[s.name].P * s.R * 0.16 + 1.0
        S[s.name] = dict(
            twist=state(f"{s.name}.twist", T_nom / s.K),
            omega_M=state(f"{s.name}.omega_M", 0.01 * speeds[s.name] * s.gear_ratio),
            omega_L=state(f"{s.name}.omega_L", 0.01 * speeds[s.name]),
            T_M=state(f"{s.name}.motor_torque", 0.05 * T_nom),
            x_I=state(f"{s.name}.speed_int", 0.05 * T_nom),
        )
    Gs = {}
    for g in mill.gaps:
        d = dict(sigma=state(f"{g.name}.tension", 0.05 * g.sigma_ref))
        if g.looper is not None:
            d.update(
                theta=state(f"{g.name}.looper_angle", math.radians(1.0)),
                theta_dot=state(f"{g.name}.looper_rate", math.radians(5.0)),
                x_th=state(f"{g.name}.looper_int", 0.01),
            )
        Gs[g.name] = d
    for s in mill.stands:  # drive-train options: their states follow all others (the default layout unchanged)
        T_nom = passes[s.name].P * s.R * 0.16 + 1.0
        if s.J_S > 0:
            S[s.name]["tw_S"] = state(f"{s.name}.motor_twist", T_nom / s.K_S)
            S[s.name]["omega_S"] = state(f"{s.name}.omega_S", 0.01 * speeds[s.name])
        if s.torque_loop_hz > 0:
            S[s.name]["r_T"] = state(f"{s.name}.motor_torque_rate", 0.05 * T_nom * 2 * math.pi * s.torque_loop_hz)
    for s in mill.stands:
        T_nom = passes[s.name].P * s.R * 0.16
        S[s.name]["u_T"] = inp(f"{s.name}.torque_trim", 0.05 * T_nom)
        S[s.name]["u_w"] = inp(f"{s.name}.speed_trim", 0.01 * speeds[s.name] * s.gear_ratio)
    for g in mill.gaps:
        if g.looper is not None:
            Gs[g.name]["u_lp"] = inp(f"{g.name}.looper_torque", 0.1 * g.looper.T_lp_max)
    for s in mill.stands:
        S[s.name]["load"] = sched(f"{s.name}.load", 1.0)
        S[s.name]["force_factor"] = sched(f"{s.name}.force_factor", 1.0)
        S[s.name]["omega_ref"] = sched(f"{s.name}.omega_ref", speeds[s.name] * s.gear_ratio)
    for g in mill.gaps:
        Gs[g.name]["present"] = sched(f"{g.name}.present", 1.0)
        Gs[g.name]["looper_ff"] = sched(f"{g.name}.looper_ff", 1.0)
    p_entry = sched("entry_tension", 1.0)
    p_exit = sched("exit_tension", 1.0)
    exc = sched("excitation", 1.0)
    speed_loop = sched("speed_loop", 1.0)
    return states, inputs, schedule, t, S, Gs, p_entry, p_exit, exc, speed_loop


def _equations(mill: MillParams, view) -> _Equations:
    """The plant's equations of ``mill``, their parameters read from ``view``.

    ``view`` is ``mill`` itself (:func:`build_model`) or a :class:`_ParameterView` of it whose
    chosen attributes are CasADi symbols (:func:`parametric_model`).  What the trim and the
    rolling model compute numerically from the parameters (passes, set-point speeds, slips), the
    scales and the nominal schedule come from ``mill``'s numbers.
    """
    speeds, passes, slips = nominal_speeds(mill)
    tens = stand_tensions(mill)
    stands, gaps = view.stands, view.gaps
    n = len(stands)

    states, inputs, schedule, t, S, Gs, p_entry, p_exit, exc, speed_loop = _declarations(mill, speeds, passes)

    sb0, sf0 = _boundary_sigma(mill)
    rhs = {}
    outs: dict[str, ca.SX] = {}

    # looper geometry and the speed trims they command
    looper_trim = {s.name: 0 for s in stands}
    for j, g in enumerate(gaps):
        d = Gs[g.name]
        if g.looper is None:
            d["ell"] = 0
            d["dell"] = 0
            continue
        lp = g.looper
        th = d["theta"]
        ell = looper_strip_length(lp, g.L, th)
        d["ell"] = ell
        d["dell"] = ca.jacobian(ell, th)
        up = stands[j]
        e_th = lp.theta_ref - th
        dv = d["present"] * (lp.K_p_theta * e_th + d["x_th"])  # strip speed trim, m/s
        looper_trim[up.name] = dv / ((1 + slips[up.name]) * up.R) * up.gear_ratio

    strip_speed = {}
    load_ff = {}
    for i, s in enumerate(stands):
        # set-up load-torque feedforward of the basic automation (impact-drop compensation): the
        # set-up model's steady rolling torque for the current strip configuration (schedule only,
        # no measured state), set-point tensions switched by the presence of strip on each side
        ps = passes[s.name]
        sb_set, sf_set = tens[s.name]
        pb = p_entry if i == 0 else Gs[gaps[i - 1].name]["present"]
        pf = p_exit if i == n - 1 else Gs[gaps[i].name]["present"]
        mu0 = s.mu_a * ca.exp(-s.mu_b * s.R * speeds[s.name] + s.mu_c)  # ca: mu_b may be a symbol
        P_set = s.P0 if s.P0 is not None else ps.torque_arm_force * (ps.K_d - 0.7 * sb_set * pb - 0.3 * sf_set * pf)
        load_ff[s.name] = (P_set * s.R * mu0 + (sb_set * pb * s.B * s.H - sf_set * pf * s.B * s.h) * s.R) / s.gear_ratio
    for i, s in enumerate(stands):
        d = S[s.name]
        lam = d["load"]
        if i == 0:
            sig_b = sb0 * p_entry
        else:
            sig_b = Gs[gaps[i - 1].name]["sigma"] * Gs[gaps[i - 1].name]["present"]
        if i == n - 1:
            sig_f = sf0 * p_exit
        else:
            sig_f = Gs[gaps[i].name]["sigma"] * Gs[gaps[i].name]["present"]
        sig_b_r = sig_b * (1 + exc * s.zeta_B * ca.cos(s.omega_TB * t))
        sig_f_r = sig_f * (1 + exc * s.zeta_F * ca.cos(s.omega_TF * t))
        ps = passes[s.name]
        w_r = speeds[s.name]
        wL = d["omega_L"]
        if s.P0 is not None:
            P_base = s.P0
        elif mill.paper_mode:
            # published model: P0 from the force model at the (unrippled) constant tension forces
            P_base = ps.torque_arm_force * (ps.K_d - 0.7 * sig_b - 0.3 * sig_f)
        else:
            K_d = ps.K_d
            if mill.strain_rate == "instantaneous":
                K_d = ps.K_d * (ca.fmax(wL, 0.01 * w_r) / w_r) ** 0.15
            P_base = ps.torque_arm_force * (K_d - 0.7 * sig_b_r - 0.3 * sig_f_r)
        P = ca.fmax(d["force_factor"] * P_base * (1 + exc * s.kappa * ca.cos(w_r * t) * ca.cos(s.z_a * w_r * t)), 0)
        P_raw = P / s.force_adapt if s.P0 is None else (
            ps.torque_arm_force / s.force_adapt * (ps.K_d - 0.7 * sig_b - 0.3 * sig_f))
        # the friction law falls with the roll's speed whichever way it turns, and the deformation torque
        # P R mu opposes the turning (turning_sign).  From STALL_SPEED up |w_L| = w_L and the sign is 1:
        # there the forward-rolling law is taken as it is (if_else), so that a roll turning forward sees
        # its values and derivatives bit for bit; at STALL_SPEED the two agree to the first derivative
        mu_fwd = s.mu_a * ca.exp(-s.mu_b * s.R * wL + s.mu_c)
        mu_any = s.mu_a * ca.exp(-s.mu_b * s.R * ca.fabs(wL) + s.mu_c)
        rolling = wL >= STALL_SPEED
        mu = ca.if_else(rolling, mu_fwd, mu_any)  # output S.friction
        mu_turn = ca.if_else(rolling, mu_fwd, mu_any * turning_sign(wL))
        T_B = sig_b_r * s.B * s.H
        T_F = sig_f_r * s.B * s.h
        T_L = lam * (P * s.R * mu_turn + (T_B - T_F) * s.R)
        ng = s.gear_ratio
        three = "omega_S" in d  # three inertias: motor - motor-side shaft - J_S - spindle - roll
        if three:
            # the twist state stays the whole train's (motor to roll); the spindle's is what the motor-side
            # shaft does not take
            dw = d["omega_S"] - wL
            tw = d["twist"] - d["tw_S"]
        else:
            dw = d["omega_M"] / ng - wL
            tw = d["twist"]
        if s.backlash_rad > 0:
            # spindle clearance: spring and damper act on the twist beyond it (smooth dead zone)
            tw_e, dw_e = _dead_zone(tw, s.backlash_rad), _dead_zone_slope(tw, s.backlash_rad) * dw
            T_ML = s.K * (1 - tw_e**2 / 6) * tw_e + s.C * (1 + s.gamma * dw_e**2) * dw_e
        else:
            T_ML = s.K * (1 - tw**2 / 6) * tw + s.C * (1 + s.gamma * dw**2) * dw
        e = speed_loop * (d["omega_ref"] + d["u_w"] + looper_trim[s.name] - d["omega_M"])
        # the basic automation (speed_loop = 1: controller pi and above) adds the set-up load-torque
        # feedforward, switched with the strip presence; without it (controller none) the torque
        # reference is the constant x_I (+ trim): the published open-loop motor torque
        T_ff = speed_loop * lam * load_ff[s.name]
        Kp, Ki = s.speed_pi_gains()
        T_ref = d["x_I"] + Kp * e + d["u_T"] + T_ff
        T_ref_sat = ca.fmin(ca.fmax(T_ref, -s.T_M_max), s.T_M_max)
        if "r_T" in d:
            # second-order torque loop: T_M'' + 2 zeta w_T T_M' + w_T^2 T_M = w_T^2 sat(T_ref), the rate limited
            w_T = 2 * math.pi * s.torque_loop_hz
            dT = ca.fmin(ca.fmax(d["r_T"], -s.dT_M_max), s.dT_M_max)
            rhs[d["r_T"]] = w_T**2 * (T_ref_sat - d["T_M"]) - 2 * s.torque_loop_zeta * w_T * d["r_T"]
        else:
            dT = ca.fmin(ca.fmax((T_ref_sat - d["T_M"]) / s.tau_T, -s.dT_M_max), s.dT_M_max)
        dxI = Ki * e + speed_loop * (T_ref_sat - T_ref) / TAU_AW
        T_mot = d["T_M"] * (1 + exc * s.xi * ca.cos(s.omega_m * t))
        if three:
            dw_S = d["omega_M"] / ng - d["omega_S"]
            T_MS = s.K_S * d["tw_S"] + s.C_S * dw_S  # motor-side shaft (linear, no clearance)
            rhs[d["twist"]] = d["omega_M"] / ng - wL
            rhs[d["tw_S"]] = dw_S
            rhs[d["omega_M"]] = (T_mot - T_MS / ng - s.C_M * d["omega_M"]) / s.J_M
            rhs[d["omega_S"]] = (T_MS - T_ML) / s.J_S
        else:
            rhs[d["twist"]] = dw
            rhs[d["omega_M"]] = (T_mot - T_ML / ng - s.C_M * d["omega_M"]) / s.J_M
        rhs[d["omega_L"]] = (T_ML - T_L - s.C_L * wL) / s.J_L
        rhs[d["T_M"]] = dT
        rhs[d["x_I"]] = dxI
        if mill.paper_mode:
            f_slip = 0.0
        else:
            f0 = slips[s.name]
            sb_set, sf_set = tens[s.name]
            f_sym = forward_slip(s, ps.R_flat, ps.K_d, sig_b, sig_f)
            f_ref = forward_slip(s, ps.R_flat, ps.K_d, sb_set, sf_set)
            f_slip = f0 + s.slip_gain * (f_sym - f_ref)
        v_out = (1 + f_slip) * s.R * wL
        strip_speed[s.name] = (v_out, v_out * s.h / s.H)
        pre = s.name + "."
        outs.update(
            {
                pre + "shaft_torque": T_ML,
                pre + "twist": d["twist"],
                pre + "omega_M": d["omega_M"],
                pre + "omega_L": wL,
                pre + "motor_torque": d["T_M"],
                pre + "torque_ref": T_ref_sat,
                pre + "load_torque": T_L,
                pre + "rolling_force": lam * P,
                pre + "rolling_force_raw": lam * P_raw,
                pre + "setup_feedforward": T_ff,
                pre + "friction": mu,
                pre + "forward_slip": f_slip,
                pre + "strip_speed": v_out,
                pre + "back_tension": sig_b,
                pre + "front_tension": sig_f,
            }
        )
        if three:
            outs.update({pre + "spindle_twist": tw, pre + "motor_shaft_torque": T_MS, pre + "omega_S": d["omega_S"]})

    for j, g in enumerate(gaps):
        d = Gs[g.name]
        up, dn = stands[j], stands[j + 1]
        v_out_up = strip_speed[up.name][0]
        v_in_dn = strip_speed[dn.name][1]
        sig = d["sigma"]
        pres = d["present"]
        take_up = d["dell"] * d["theta_dot"] if g.looper is not None else 0
        rate = g.E_s / (g.L + d["ell"]) * (v_in_dn - v_out_up + take_up)
        rate = ca.if_else(sig > 0, rate, ca.fmax(rate, 0))
        rhs[sig] = pres * rate - (1 - pres) * sig / TAU_RELAX
        outs[g.name + ".tension"] = sig
        outs[g.name + ".tension_force"] = sig * dn.B * up.h
        if g.looper is not None:
            lp = g.looper
            th, thd = d["theta"], d["theta_dot"]
            A_strip = dn.B * up.h
            T_w = G_ACC * (0.5 * lp.rho_strip * A_strip * g.L * lp.R1 + lp.m_rG) * ca.cos(th)
            T_ff = d["looper_ff"] * (g.sigma_ref * A_strip * d["dell"] + T_w)
            T_lp = ca.fmin(ca.fmax(T_ff + d["u_lp"], -lp.T_lp_max), lp.T_lp_max)
            T_sig = sig * A_strip * d["dell"]
            # mechanical end stops of the arm (stiff spring-damper outside the working range)
            over = ca.fmax(th - LOOPER_THETA_MAX, 0) + ca.fmin(th - LOOPER_THETA_MIN, 0)
            in_stop = ca.if_else(ca.fabs(over) > 0, 1, 0)
            T_stop = -LOOPER_STOP_K * over - in_stop * LOOPER_STOP_D * thd
            acc = (T_lp - T_sig - T_w - lp.D_lp * thd + T_stop) / lp.J_lp
            rhs[th] = thd
            rhs[thd] = pres * acc - (1 - pres) * thd / 0.05
            rhs[d["x_th"]] = pres * lp.K_i_theta * (lp.theta_ref - th)
            outs[g.name + ".looper_angle"] = th
            outs[g.name + ".looper_motor_torque"] = T_lp

    x = ca.vertcat(*states.syms)
    u = ca.vertcat(*inputs.syms) if inputs.syms else ca.SX(0, 1)
    p = ca.vertcat(*schedule.syms)
    xdot = ca.vertcat(*[rhs[s] for s in states.syms])
    onames = tuple(outs)
    yv = ca.vertcat(*[outs[k] for k in onames])
    return _Equations(
        x=x, u=u, p=p, t=t, xdot=xdot, yv=yv,
        state_names=tuple(states.names),
        input_names=tuple(inputs.names),
        schedule_names=tuple(schedule.names),
        output_names=onames,
        passes=passes,
        slips=slips,
        nominal_schedule=np.array(schedule.values, dtype=float),
        input_scale=np.array(inputs.values, dtype=float),
        state_scale=np.array(states.values, dtype=float),
    )


class _ParameterView:
    """A parameter object (stand, gap, looper, mill) whose chosen attributes read as CasADi symbols.

    Every other attribute reads through to the object; its methods and properties run on the view
    (``speed_pi_gains`` with a symbolic ``J_L``), and ``children`` replace attributes holding
    parameter objects (a mill's stands and gaps, a gap's looper) by their views.
    """

    def __init__(self, obj, symbols: dict, children: dict | None = None):
        self._obj, self._symbols, self._children = obj, dict(symbols), dict(children or {})

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._symbols:
            return self._symbols[name]
        if name in self._children:
            return self._children[name]
        member = getattr(type(self._obj), name, None)
        if isinstance(member, property):
            return member.fget(self)
        if callable(member):
            return member.__get__(self)
        return getattr(self._obj, name)


@dataclass(frozen=True)
class ParametricModel:
    """The plant's equations with chosen parameters as a CasADi parameter vector ``theta``.

    Made by :func:`parametric_model`.  ``f(x, u, p, t, theta) -> xdot`` and
    ``y(x, u, p, t, theta) -> y`` are :func:`build_model`'s ``f`` and ``y`` with the parameters
    ``names`` (``--set`` names, ``F3.K``) read from ``theta``; at ``theta = nominal`` they are the
    preset's.  ``model`` is :func:`build_model` of the same mill (names, indices, scales).
    """

    model: MillModel
    names: tuple[str, ...]
    nominal: np.ndarray
    f: ca.Function
    y: ca.Function

    def step_function(self, dt: float, n_sub: int = 4) -> ca.Function:
        """``(x, u, p, t, theta) -> x_next``: ``n_sub`` classic RK4 substeps (as
        :meth:`MillModel.step_function`, tension states clipped at zero); cached."""
        key = ("parametric_step", self.names, float(dt), int(n_sub))
        cache = self.model.cache
        if key not in cache:
            m = self.model
            x, u = ca.SX.sym("x", m.nx), ca.SX.sym("u", m.nu)
            p, t, th = ca.SX.sym("p", m.np_), ca.SX.sym("t"), ca.SX.sym("theta", len(self.names))
            h = float(dt) / int(n_sub)
            xk = x
            for k in range(int(n_sub)):
                tk = t + k * h
                k1 = self.f(xk, u, p, tk, th)
                k2 = self.f(xk + 0.5 * h * k1, u, p, tk + 0.5 * h, th)
                k3 = self.f(xk + 0.5 * h * k2, u, p, tk + 0.5 * h, th)
                k4 = self.f(xk + h * k3, u, p, tk + h, th)
                xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            for i in m.tension_indices:
                xk[i] = ca.fmax(xk[i], 0)
            cache[key] = ca.Function("step_theta", [x, u, p, t, th], [xk], ["x", "u", "p", "t", "theta"],
                                     ["x_next"])
        return cache[key]


def parameter_target(mill: MillParams, name: str) -> tuple[str, str, str]:
    """Where the ``--set`` name ``name`` lives: ``(kind, owner, attribute)``, kind ``"stand"``,
    ``"gap"`` or ``"looper"`` (``F3.K`` -> ``("stand", "F3", "K")``, ``F2-F3.E_s`` ->
    ``("gap", "F2-F3", "E_s")``, ``F2-F3.J_lp`` or ``F2-F3.looper.J_lp`` -> ``("looper", "F2-F3",
    "J_lp")``).

    Raises
    ------
    ParameterError
        An unknown name (the message of :func:`~vibctl.plant.params.apply_overrides`), a bare name
        (every stand: name one), or a parameter without a number in the preset (``P0`` unset).
    """
    if not isinstance(name, str) or not name.strip():
        raise ParameterError(f"parameter name {name!r}: expected STAND.NAME or GAP.NAME, e.g. F3.K or F2-F3.E_s")
    parts = name.split(".")
    if len(parts) == 1:
        if name not in StandParams.__dataclass_fields__:
            apply_overrides(mill, {name: 1.0})  # an unknown name: its one-line error
        raise ParameterError(f"parameter {name!r} names no stand or gap; name one, e.g. "
                             f"{mill.stands[len(mill.stands) // 2].name}.{name}")
    owner, attr = parts[0], parts[-1]
    if owner in mill.stand_names and len(parts) == 2 and attr in StandParams.__dataclass_fields__ \
            and attr != "name":
        kind, value = "stand", getattr(mill.stand(owner), attr)
    elif owner in mill.gap_names and attr in ("L", "E_s", "sigma_ref") and len(parts) == 2:
        kind, value = "gap", getattr(mill.gap(owner), attr)
    elif owner in mill.gap_names and attr in LOOPER_PARAMS and (len(parts) == 2 or parts[1] == "looper") \
            and len(parts) in (2, 3):
        lp = mill.gap(owner).looper
        if lp is None:
            raise ParameterError(f"{name}: gap {owner} has no looper")
        kind, value = "looper", getattr(lp, attr)
    else:
        apply_overrides(mill, {name: 1.0})  # raises the one-line error naming what is valid
        raise ParameterError(f"unknown parameter {name!r}; expected STAND.NAME or GAP.NAME, e.g. F3.K")
    if value is None:
        raise ParameterError(f"{name} has no value in preset {mill.name} (it is derived); give it one with "
                             f"--set {name}=VALUE first")
    return kind, owner, attr


def _parametric_equations(mill: MillParams, names: tuple, leaf=None):
    """:func:`_equations` of ``mill`` with the parameters ``names`` CasADi symbols: ``(eq, theta, nominal)``,
    ``theta`` the symbols and ``nominal`` the preset's values, in the order of ``names``.  ``leaf(i, name)``,
    when given, makes the stand-in of parameter ``i`` instead of a symbol.

    Raises
    ------
    ParameterError
        A name that selects how the equations are built, or that the model reads as a number.
    """
    symbols: dict = {}
    nominal = []
    theta = []
    for n in names:
        kind, owner, attr = parameter_target(mill, n)
        if attr in ("backlash_rad", "J_S", "torque_loop_hz", "P0", "sigma_B0", "sigma_F0", "T_B0", "T_F0", "gear_ratio"):
            raise ParameterError(f"{n}: {attr} selects how the equations are built (or the boundary tension); "
                                 "it cannot be fitted as a symbol")
        obj = mill.stand(owner) if kind == "stand" else mill.gap(owner) if kind == "gap" else mill.gap(owner).looper
        sym = ca.SX.sym(n) if leaf is None else leaf(len(theta), n)
        symbols.setdefault((kind, owner), {})[attr] = sym
        theta.append(sym)
        nominal.append(float(getattr(obj, attr)))
    stand_views = tuple(_ParameterView(s, symbols.get(("stand", s.name), {})) for s in mill.stands)
    gap_views = []
    for g in mill.gaps:
        children = {}
        if g.looper is not None:
            children["looper"] = _ParameterView(g.looper, symbols.get(("looper", g.name), {}))
        gap_views.append(_ParameterView(g, symbols.get(("gap", g.name), {}), children))
    view = _ParameterView(mill, {}, {"stands": stand_views, "gaps": tuple(gap_views)})
    try:
        eq = _equations(mill, view)
    except (TypeError, RuntimeError) as e:  # a parameter read as a number (math.*, a branch on its value)
        raise ParameterError(f"parameters {', '.join(names)}: one of them is read as a number by the model "
                             f"(rolling model or a branch), it cannot be a symbol ({str(e).splitlines()[0][:120]})"
                             ) from None
    return eq, theta, nominal


def parametric_model(mill: MillParams, names) -> ParametricModel:
    """The equations of :func:`build_model` with the parameters ``names`` as a symbol vector ``theta``.

    The same code builds the equations (:func:`_equations`), evaluated with a view of the parameter
    objects whose chosen attributes are CasADi symbols: the equations are written once.

    Parameters
    ----------
    mill : the preset.
    names : ``--set`` names of stand, gap or looper parameters (``F3.K``, ``F3.C``, ``F3.J_L``,
        ``F3.tau_T``, ``F3.mu_b``, ``F2-F3.E_s``, ``F2-F3.J_lp``, ...), each once.

    Returns
    -------
    ParametricModel
        ``f(x, u, p, t, theta)``, ``y(x, u, p, t, theta)``, the ``names`` and their preset values
        (``nominal``).

    Notes
    -----
    What the trim and the rolling model compute numerically from the parameters stays at the
    preset's numbers: the passes (rolling force coefficient, deformation resistance, flattened
    radius), the set-point speeds by mass flow and the set-point slips (:func:`nominal_speeds`), the
    state and input scales and the nominal schedule.  Of the names one would fit this touches:

    * the friction law (``S.mu_a``, ``S.mu_b``, ``S.mu_c``): the load torque follows ``theta``, the
      set-point speeds and forces do not depend on it (the rolling model has its own Coulomb
      friction ``mu_s``);
    * ``S.mu_s``, ``S.slip_gain``: the slip's tension sensitivity follows ``theta``, the set-point
      slip ``f0`` (by which the speeds are set) stays the preset's;
    * the pass and geometry values (``S.R``, ``S.H``, ``S.h``, ``S.B``): the torques, strip speeds
      and slip sensitivity follow ``theta``, the rolling force and the set-point speeds stay the
      preset's.

    It is acceptable for a fit from records of steady rolling: the set-point values fix the
    operating point the record was taken at (speeds from the speed references, forces from the
    pass schedule), and a fit (:func:`vibctl.identification.fit.identify`) starts from the record's
    own steady state, so a parameter that moves the steady load torque (``mu_b``: the steady
    friction) is determined by what it does to the dynamics around it.
    Stand parameters that select a branch of the equations (``S.backlash_rad``, ``S.P0``) and the
    boundary tensions of the line's first and last stand are refused.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> pm = parametric_model(load_preset("csp-f2-f4"), ["F3.K", "F3.J_L"])
    >>> pm.names, pm.f.name_in()
    (('F3.K', 'F3.J_L'), ['x', 'u', 'p', 't', 'theta'])
    """
    if not isinstance(mill, MillParams):
        raise TypeError(f"parametric_model expects a MillParams, got {type(mill).__name__}")
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    names = tuple(str(n).strip() for n in names)
    if not names:
        raise ParameterError("parametric_model: no parameter names given; e.g. ['F3.K', 'F3.J_L']")
    if len(set(names)) != len(names):
        raise ParameterError(f"parameter names given twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
    eq, theta, nominal = _parametric_equations(mill, names)
    both = ca.vertcat(eq.xdot, eq.yv)
    for n, sym in zip(names, theta):
        if not ca.depends_on(both, sym):
            raise ParameterError(f"{n} enters the model only through what the rolling model computes at the set "
                                 "point (the passes, speeds and slips stay the preset's numbers): it cannot be fitted")
    th = ca.vertcat(*theta)
    args, arg_names = [eq.x, eq.u, eq.p, eq.t, th], ["x", "u", "p", "t", "theta"]
    f = ca.Function("f_theta", args, [eq.xdot], arg_names, ["xdot"])
    y = ca.Function("y_theta", args, [eq.yv], arg_names, ["y"])
    model = build_model(mill)
    # a value read as a number (float() of a symbol is NaN, silently): the equations differ from build_model's
    from vibctl.plant.trim import initial_guess  # deferred: trim imports this module

    x_g, u_0, p_n = initial_guess(model, model.nominal_schedule), np.zeros(model.nu), model.nominal_schedule
    for mine, theirs in ((f, model.f), (y, model.y)):
        a = np.asarray(mine(x_g, u_0, p_n, 0.1, np.array(nominal))).ravel()
        b = np.asarray(theirs(x_g, u_0, p_n, 0.1)).ravel()
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            raise ParameterError(f"parameters {', '.join(names)}: one of them is read as a number by the model, "
                                 "it cannot be a symbol")
    return ParametricModel(model=model, names=names, nominal=np.array(nominal), f=f, y=y)


class _Traced:
    """A parameter of a :class:`ModelFamily`, or a number computed from parameters, that records how.

    Python arithmetic with numbers and other such values gives a new one (its recipe: the operation and
    its operands), so that the family computes it for other values of the parameters by the same
    operations in the same order (:meth:`value`), exactly as the plant built from numbers does; where it
    meets anything else (a CasADi expression, a CasADi function's argument) it stands in as a symbol of
    the family's number vector ``c`` (:meth:`__SX__`).  Comparing one, or reading it as a float (a
    branch, ``math.*``), raises TypeError: such a parameter cannot be a family's.
    """

    __array_ufunc__ = None  # numpy scalars defer to the reflected operations below
    __slots__ = ("recipe", "sink", "sym")

    def __init__(self, recipe: tuple, sink: list):
        self.recipe, self.sink, self.sym = recipe, sink, None

    def value(self, theta, memo: dict) -> float:
        """The value at the parameters ``theta`` (``memo``: values computed so far, by id)."""
        v = memo.get(id(self))
        if v is None:
            op, *args = self.recipe
            if op == "theta":
                v = theta[args[0]]
            else:
                a = [x.value(theta, memo) if isinstance(x, _Traced) else x for x in args]
                v = _TRACED_OPS[op](*a)
            memo[id(self)] = v
        return v

    def __SX__(self):
        if self.sym is None:
            self.sym = ca.SX.sym(f"c{len(self.sink)}")
            self.sink.append(self)
        return self.sym

    def _op(self, op: str, *args):
        if all(isinstance(x, (_Traced, numbers.Real)) and not isinstance(x, bool) for x in args):
            return _Traced((op, *args), self.sink)
        a = [x.__SX__() if isinstance(x, _Traced) else x for x in args]
        return _TRACED_OPS[op](*a)

    def __add__(self, o): return self._op("add", self, o)
    def __radd__(self, o): return self._op("add", o, self)
    def __sub__(self, o): return self._op("sub", self, o)
    def __rsub__(self, o): return self._op("sub", o, self)
    def __mul__(self, o): return self._op("mul", self, o)
    def __rmul__(self, o): return self._op("mul", o, self)
    def __truediv__(self, o): return self._op("div", self, o)
    def __rtruediv__(self, o): return self._op("div", o, self)
    def __pow__(self, o): return self._op("pow", self, o)
    def __rpow__(self, o): return self._op("pow", o, self)
    def __neg__(self): return _Traced(("neg", self), self.sink)
    def __pos__(self): return _Traced(("pos", self), self.sink)

    def _refuse(self, *_):
        raise TypeError("a family's parameter is compared or read as a number")

    __lt__ = __le__ = __gt__ = __ge__ = __eq__ = __ne__ = __bool__ = __float__ = __int__ = __index__ = _refuse
    __hash__ = object.__hash__


_TRACED_OPS = {"add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b,
               "div": lambda a, b: a / b, "pow": lambda a, b: a ** b, "neg": lambda a: -a, "pos": lambda a: +a}


@dataclass(frozen=True)
class ModelFamily:
    """The plants of one mill that differ from it in some of its parameters only, made without
    running the equations' Python code again.

    Made by :func:`model_family`.  The mill's equations (:func:`_equations`, written once) are run
    once with the parameters ``names`` as recording stand-ins: what the code computes from them in
    Python arithmetic is kept as a recipe, and where such a number meets the CasADi expressions it
    is a symbol of a number vector ``c``.  ``f(x, u, p, t, c)`` and ``y(x, u, p, t, c)`` are those
    expressions.  :meth:`plant` gives the :class:`MillModel` of the mill with other values: ``c``
    by the recipes (the same Python operations in the same order as the code), ``f`` and ``y``
    these functions evaluated at ``c`` as numbers, which CasADi folds and simplifies exactly as it
    does when :func:`build_model` builds them (in C++: about 1 ms instead of 13 ms of Python),
    the scales the mill's own.  The plant computes what :func:`build_model` of that mill
    computes, bit for bit; :meth:`plant` checks it for the first plant and keeps to mills whose
    set-point numbers (speeds, passes, slips, tensions: computed by the rolling model, numbers in
    the equations) are the family's mill's.
    """

    model: MillModel
    names: tuple[str, ...]
    f: ca.Function
    y: ca.Function
    numbers: tuple  # the recipes of c
    _state: dict = field(default_factory=dict, compare=False, repr=False)

    def plant(self, values: dict) -> MillModel | None:
        """The plant of the mill with ``values`` (``name -> value`` of each of :attr:`names`): as
        :func:`build_model` of :func:`~vibctl.plant.params.apply_overrides`, or None where it cannot be
        made so (the set-point numbers of the rolling model differ from the mill's, or the first
        plant's check failed: the caller builds it).

        The first plant asked for is also built by :func:`build_model` and compared (:func:`_same_plant`):
        ``f``, ``y`` and the trim's Jacobian of ``f`` at two sets of inputs bit for bit, and the scales.

        Raises
        ------
        ParameterError
            A value out of its range (:func:`~vibctl.plant.params.apply_overrides`), or ``values``
            naming other parameters than :attr:`names`.
        """
        if set(values) != set(self.names):
            raise ParameterError(f"values name {', '.join(sorted(values))}; the family's parameters are "
                                 f"{', '.join(self.names)}")
        mill = apply_overrides(self.model.mill, dict(values))
        if self._state.get("failed"):
            return None
        speeds, passes, slips = nominal_speeds(mill)
        m0 = self.model
        ref = self._state.get("ref")
        if ref is None:
            ref = self._state["ref"] = nominal_speeds(m0.mill) + (stand_tensions(m0.mill), _boundary_sigma(m0.mill))
        if (speeds, passes, slips, stand_tensions(mill), _boundary_sigma(mill)) != ref:
            return None
        theta = [_parameter_value(mill, n) for n in self.names]
        memo: dict = {}
        c = ca.DM([r.value(theta, memo) for r in self.numbers]) if self.numbers else ca.DM(0, 1)
        x, u, p, t = ca.SX.sym("x", m0.nx), ca.SX.sym("u", m0.nu), ca.SX.sym("p", m0.np_), ca.SX.sym("t")
        args, arg_names = [x, u, p, t], ["x", "u", "p", "t"]
        states, inputs, schedule = _declarations(mill, speeds, passes, symbolic=False)[:3]
        plant = MillModel(
            mill=mill, state_names=m0.state_names, input_names=m0.input_names, schedule_names=m0.schedule_names,
            output_names=m0.output_names,
            f=ca.Function("f", args, [self.f(x, u, p, t, c)], arg_names, ["xdot"]),
            y=ca.Function("y", args, [self.y(x, u, p, t, c)], arg_names, ["y"]),
            passes=passes, nominal_schedule=np.array(schedule.values, dtype=float),
            input_scale=np.array(inputs.values, dtype=float), state_scale=np.array(states.values, dtype=float),
            slip0=slips)
        if not self._state.get("checked"):
            if not _same_plant(plant, build_model(mill)):
                self._state["failed"] = True
                return None
            self._state["checked"] = True
        return plant


def _parameter_value(mill: MillParams, name: str) -> float:
    kind, owner, attr = parameter_target(mill, name)
    obj = mill.stand(owner) if kind == "stand" else mill.gap(owner) if kind == "gap" else mill.gap(owner).looper
    return getattr(obj, attr)


def _same_plant(a: MillModel, b: MillModel) -> bool:
    """Whether two plants of one mill compute the same ``f``, ``y`` and ``d f / d x`` bit for bit (NaN where NaN)
    at random inputs near 1 and at scaled random states at the nominal schedule, and have the same numbers."""
    if not (np.array_equal(a.state_scale, b.state_scale) and np.array_equal(a.input_scale, b.input_scale)
            and np.array_equal(a.nominal_schedule, b.nominal_schedule) and a.passes == b.passes
            and a.slip0 == b.slip0 and a.output_names == b.output_names and a.state_names == b.state_names):
        return False
    rng = np.random.default_rng(0)
    sets = [[rng.uniform(0.5, 1.5, n) for n in (a.nx, a.nu, a.np_, 1)],
            [b.state_scale * rng.uniform(-50.0, 50.0, a.nx), b.input_scale * rng.uniform(-1, 1, a.nu),
             b.nominal_schedule, np.array([0.37])]]
    jacs = []
    for m in (a, b):  # as the trim's Newton iteration forms it: d f(x, 0, p, 0) / d (x, p)
        xs, ps = ca.SX.sym("x", m.nx), ca.SX.sym("p", m.np_)
        r = m.f(xs, ca.DM.zeros(m.nu), ps, 0.0)
        jacs.append(ca.Function("residual_jac", [xs, ps], [r, ca.jacobian(r, ca.vertcat(xs, ps))]))
    for args in sets:
        for fa, fb in ((a.f, b.f), (a.y, b.y)):
            if not np.array_equal(np.asarray(fa(*args)), np.asarray(fb(*args)), equal_nan=True):
                return False
        ra, rb = jacs[0](args[0], args[2]), jacs[1](args[0], args[2])
        if not all(np.array_equal(np.asarray(v), np.asarray(w), equal_nan=True) for v, w in zip(ra, rb)):
            return False
    return True


def model_family(model: MillModel, names) -> ModelFamily | None:
    """The plants of ``model``'s mill that differ from it in the parameters ``names`` (:class:`ModelFamily`),
    or None where they cannot be made from one set of equations: a parameter that selects how the
    equations are built or that the model reads as a number (:func:`parametric_model` refuses it), or
    one that passes through an operation other than exact arithmetic and the C library's functions
    before meeting a state (``x ** 2`` of a number is ``pow``, of a symbol ``x * x``).  Cached on
    ``model``.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> fam = model_family(build_model(load_preset("csp-f2-f4")), ["F3.K", "F3.mu_b"])
    >>> pl = fam.plant({"F3.K": 9.0e6, "F3.mu_b": 0.021})
    >>> pl.mill.stand("F3").K, pl.f.name_in()
    (9000000.0, ['x', 'u', 'p', 't'])
    """
    names = tuple(sorted(str(n) for n in names))
    key = ("family", names)
    cache = model.cache
    if key not in cache:
        fam = None
        sink: list = []
        try:
            if len({parameter_target(model.mill, n) for n in names}) < len(names):
                raise ParameterError("two names of one parameter")
            eq = _parametric_equations(model.mill, names, lambda i, n: _Traced(("theta", i), sink))[0]
        except ParameterError:
            eq = None
        if eq is not None:
            c = ca.vertcat(*(r.sym for r in sink)) if sink else ca.SX(0, 1)
            args, arg_names = [eq.x, eq.u, eq.p, eq.t, c], ["x", "u", "p", "t", "c"]
            f = ca.Function("f_family", args, [eq.xdot], arg_names, ["xdot"])
            y = ca.Function("y_family", args, [eq.yv], arg_names, ["y"])
            fam = ModelFamily(model=model, names=names, f=f, y=y, numbers=tuple(sink))
        cache[key] = fam
    return cache[key]
