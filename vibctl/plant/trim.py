"""Steady rolling state (trim) of a mill model, solved with CasADi derivatives.

The trim solves ``f(x, 0, p, 0) = 0`` with the excitation switched off and the
speed loops closed, by a damped Gauss-Newton iteration on scaled variables whose
Jacobian is CasADi's exact one.  The least-squares step leaves states that the
schedule makes irrelevant (a parked looper, a stand without strip) at their
initial guess instead of failing on a singular Jacobian.  For a gap without a
looper the tension is held at its set point and the upstream stand's speed
reference is solved instead.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import casadi as ca
import numpy as np

from vibctl.plant.model import MillModel, build_model
from vibctl.plant.params import ParameterError

__all__ = ["Trim", "TrimError", "trim", "initial_guess"]


class TrimError(RuntimeError):
    """No steady rolling state exists (or none was found) for the given operating point."""


@dataclass(frozen=True)
class Trim:
    """A steady operating point: states ``x``, inputs ``u`` (zero trims), schedule ``p``."""

    x: np.ndarray
    u: np.ndarray
    p: np.ndarray
    outputs: dict
    residual: float  # max |f_k| / scale_k at the solution (1/s)

    def output(self, name: str) -> float:
        return float(self.outputs[name])


def _twist_for(K: float, T: float) -> float:
    tw = T / K
    for _ in range(30):  # Newton on K (1 - tw^2/6) tw = T
        g = K * (tw - tw**3 / 6) - T
        tw -= g / (K * (1 - tw**2 / 2))
    return tw


def initial_guess(model: MillModel, p: np.ndarray) -> np.ndarray:
    """Physically consistent starting point for the trim iteration."""
    mill = model.mill
    x = np.zeros(model.nx)
    for i, s in enumerate(mill.stands):
        w_M = p[model.schedule_index(f"{s.name}.omega_ref")]
        w_L = w_M / s.gear_ratio
        load = p[model.schedule_index(f"{s.name}.load")]
        ps = model.passes[s.name]
        mu = s.mu_a * np.exp(-s.mu_b * s.R * w_L + s.mu_c)
        T_L = load * ps.P * s.R * mu
        T_ML = T_L + s.C_L * w_L
        T_M = T_ML / s.gear_ratio + s.C_M * w_M
        tw0 = _twist_for(s.K, T_ML)
        if s.backlash_rad > 0:  # the steady twist lies on the loaded side of the spindle clearance
            tw0 += np.copysign(s.backlash_rad / 2, T_ML)
        if s.J_S > 0:  # three inertias: the motor-side shaft carries the spindle's torque too
            tw_S = T_ML / s.K_S
            tw0 += tw_S
            x[model.index(f"{s.name}.motor_twist")] = tw_S
            x[model.index(f"{s.name}.omega_S")] = w_L
        for nm, v in (("twist", tw0), ("omega_M", w_M), ("omega_L", w_L),
                      ("motor_torque", T_M), ("speed_int", 0.1 * T_M)):
            x[model.index(f"{s.name}.{nm}")] = v
    for g in mill.gaps:
        pres = p[model.schedule_index(f"{g.name}.present")]
        x[model.index(f"{g.name}.tension")] = g.sigma_ref * pres
        if g.looper is not None:
            x[model.index(f"{g.name}.looper_angle")] = g.looper.theta_ref
    return x


def _relaxed_trim(model: MillModel, p, tol: float, max_iter: int) -> np.ndarray | None:
    """The closed-loop steady state of ``model`` with its torque and torque-rate limits lifted
    (None if there is none, or the limits are already lifted).

    The rate limit does not act in a steady state, but a tight one clips the torque equation and
    leaves the iteration without a gradient: the state found without it starts the real trim.  A
    torque limit below the steady state's motor torque is a :class:`TrimError` naming both."""
    mill = model.mill
    lifted = dataclasses.replace(mill, stands=tuple(
        dataclasses.replace(s, T_M_max=1e9, dT_M_max=1e12) for s in mill.stands))
    if lifted == mill:
        return None
    q = model.nominal_schedule.copy() if p is None else np.asarray(p, dtype=float).copy()
    q[model.schedule_index("speed_loop")] = 1.0
    try:
        tr = trim(build_model(lifted), q, tol=tol, max_iter=max_iter)
    except TrimError:
        return None
    for s in mill.stands:
        T = tr.output(f"{s.name}.motor_torque")
        if abs(T) > s.T_M_max:
            raise TrimError(f"{s.name}.T_M_max={s.T_M_max:.6g} N m is below the motor torque of the steady rolling "
                            f"state, {abs(T):.4g} N m: the torque limit must exceed it (or lower the load: speeds, "
                            "tensions, force)")
    return tr.x


def trim(model: MillModel, p: np.ndarray | None = None, x0: np.ndarray | None = None,
         tol: float = 1e-9, max_iter: int = 60) -> Trim:
    """Solve the steady rolling state of ``model`` under schedule ``p``.

    Parameters
    ----------
    model : the plant from :func:`vibctl.plant.model.build_model`.
    p : schedule (defaults to the nominal one); excitation is switched off and the
        speed loops closed for the solve, whatever ``p`` says.  If ``p`` opens the
        speed loops (``speed_loop = 0``, controller ``none``), the returned state
        holds the solved motor torque as the constant torque reference (the
        speed integrator carries it) and the returned schedule keeps the loops open.
    x0 : initial guess (default :func:`initial_guess`).
    tol : accepted scaled residual max |f_k| / scale_k in 1/s.

    Returns
    -------
    Trim

    Raises
    ------
    TrimError
        If the iteration does not reach ``tol`` (no steady state at that point).

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> m = build_model(load_preset("csp-f3"))
    >>> tr = trim(m)
    >>> round(tr.output("F3.motor_torque") / 1e6, 2)   # MN m, published T_M0 = 2e6
    1.73
    """
    if not isinstance(model, MillModel):
        raise TypeError(f"model must be a MillModel from vibctl.plant.model.build_model, got {type(model).__name__}")
    for nm, v, n in (("p", p, model.np_), ("x0", x0, model.nx)):
        if v is not None:
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise TypeError(f"{nm} must be a vector of {n} numbers, got {v!r}") from None
            if a.shape != (n,):
                raise ParameterError(f"{nm} has shape {a.shape}; expected ({n},)")
    p_given = p
    p = model.nominal_schedule.copy() if p is None else np.asarray(p, dtype=float).copy()
    i_loop = model.schedule_index("speed_loop")
    open_loop = p[i_loop] < 0.5
    p[model.schedule_index("excitation")] = 0.0
    p[i_loop] = 1.0
    x = initial_guess(model, p) if x0 is None else np.asarray(x0, dtype=float).copy()
    nu = model.nu
    # unknown layout: states, except tensions of looper-less present gaps, which swap with
    # the upstream stand's speed reference
    swaps = []  # (state index of the held tension, schedule index of the solved speed, set point)
    for j, g in enumerate(model.mill.gaps):
        if g.looper is None and p[model.schedule_index(f"{g.name}.present")] > 0.5:
            swaps.append((model.index(f"{g.name}.tension"),
                          model.schedule_index(f"{model.mill.stands[j].name}.omega_ref"), g.sigma_ref))
    key = ("trim_res", tuple((ix, ip) for ix, ip, _ in swaps))  # the residual's function: one per unknowns' layout
    fr = model.cache.get(key)
    if fr is None:
        xs = ca.SX.sym("x", model.nx)
        ps = ca.SX.sym("p", model.np_)
        r = model.f(xs, ca.DM.zeros(nu), ps, 0.0)
        z_sym = [xs[k] for k in range(model.nx)]
        for ix, ip, _ in swaps:
            z_sym[ix] = ps[ip]
        fr = model.cache[key] = ca.Function("trim_res", [xs, ps], [r, ca.jacobian(r, ca.vertcat(*z_sym))])
    scale = model.state_scale.copy()
    for ix, ip, _ in swaps:
        scale[ix] = 0.01 * abs(p[ip])

    def unpack():
        zz = x.copy()
        for ix, ip, _ in swaps:
            zz[ix] = p[ip]
        return zz

    def pack(zz):
        x[:] = zz
        for ix, ip, sigma in swaps:
            p[ip] = zz[ix]
            x[ix] = sigma

    def newton(equilibrate: bool) -> float:
        """Damped Gauss-Newton from the current point; the last scaled residual."""
        res = np.inf
        for _ in range(max_iter):
            rv, J = fr(x, p)
            rv = np.asarray(rv).ravel() / model.state_scale
            res = float(np.max(np.abs(rv)))
            if not np.isfinite(res) or res < tol:
                break
            Js = np.asarray(J) * scale[None, :] / model.state_scale[:, None]
            # rows equilibrated (the second attempt): a tiny inertia (F3.J_M = 1e-3 kg m^2) makes its
            # speed row 1e7 times the others, past lstsq's rcond, which then drops a direction needed
            rn = np.max(np.abs(Js), axis=1) if equilibrate else np.ones(Js.shape[0])
            rn[rn == 0] = 1.0
            dz, *_ = np.linalg.lstsq(Js / rn[:, None], -rv / rn, rcond=1e-12)
            z0 = unpack()
            step = 1.0
            res_w = float(np.max(np.abs(rv / rn)))  # the decrease is judged on the (equilibrated) rows
            for _ in range(20):
                pack(z0 + step * dz * scale)
                r_new = np.asarray(fr(x, p)[0]).ravel() / model.state_scale
                if np.all(np.isfinite(r_new)) and np.max(np.abs(r_new / rn)) < (1 - 0.1 * step) * res_w + 1e-300:
                    break
                step *= 0.5
            else:
                pack(z0 + step * dz * scale)
        return res

    z_start = unpack()
    if not newton(False) < tol:
        pack(z_start)
        newton(True)
    rv, J = fr(x, p)
    rv = np.asarray(rv).ravel() / model.state_scale
    res = float(np.max(np.abs(rv)))
    converged = res < tol
    if np.isfinite(res) and not converged:
        # the rounding floor of each rate: a tiny inertia turns the rounding error of torques of
        # MN m into rates far above tol although the state is steady to machine precision
        floor = 64 * np.finfo(float).eps * (np.abs(np.asarray(J)) @ np.abs(unpack())) / model.state_scale
        converged = bool(np.all(np.abs(rv) <= tol + floor))
    saturated = [s.name for s in model.mill.stands
                 if abs(x[model.index(f"{s.name}.motor_torque")]) >= s.T_M_max * (1 - 1e-9)]
    if saturated or not converged:  # a state on the torque limit is not the operating point (speed off its set point)
        found = _relaxed_trim(model, p_given, tol, max_iter)  # raises on a torque limit below the torque needed
        if found is not None and x0 is None:  # start from the state without the limits (once)
            return trim(model, p_given, found, tol, max_iter)
        if converged:
            raise TrimError(f"the steady state has the motor torque of {', '.join(saturated)} on its limit T_M_max")
        raise TrimError(
            f"no steady rolling state found for preset {model.mill.name} (scaled residual {res:.2e} > {tol:.0e}); "
            "check speeds, tensions and force (e.g. tension above the deformation resistance)"
        )
    if np.any(x[[model.index(f"{g}.tension") for g in model.gaps]] < -1e-6):
        raise TrimError("the steady state has a negative strip tension: no taut-strip operating point exists")
    for s in model.mill.stands:
        tw = float(x[model.index(f"{s.name}.twist")])
        if 1.0 - tw**2 / 2.0 <= 0.0:  # tangent stiffness of K (1 - tw^2/6) tw
            raise TrimError(
                f"the steady state of {s.name} is on the falling branch of the cubic spindle spring (twist "
                f"{tw:.3g} rad; its stiffness turns negative beyond {np.sqrt(2.0):.3g} rad): {s.name}.K = "
                f"{s.K:.3g} N m/rad carries at most {s.K * 2.0 * np.sqrt(2.0) / 3.0:.3g} N m, the stand needs "
                f"{s.K * (1 - tw**2 / 6) * tw:.3g} N m of shaft torque")
    u = np.zeros(nu)
    if open_loop:  # constant torque reference = the trim motor torque (no feedforward, no PI)
        for s in model.stands:
            x[model.index(f"{s}.speed_int")] = x[model.index(f"{s}.motor_torque")]
        p[i_loop] = 0.0
    y = np.asarray(model.y(x, u, p, 0.0)).ravel()
    return Trim(x=x, u=u, p=p, outputs=dict(zip(model.output_names, y)), residual=res)
