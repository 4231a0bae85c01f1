"""Steady rolling force (Orowan type, hot rolling) and forward slip.

All functions accept floats or CasADi symbols, so the same formulas serve the
steady pass calculation and the symbolic plant.

Rolling force (the published model; see docs/model.md)::

    P0   = B l_c' Q_P K_d K_q
    l_c' = m p R + sqrt(R dh + (m p R)^2),  m = 8 (1 - nu^2) / (pi E_R),  p = P0 / (B l_c')
    Q_P  = 0.8205 + 0.2376 l/h_m + 0.1006 eps l/h_m - 0.3768 eps
    K_q  = 1 - (0.7 q_b + 0.3 q_f) / K_d
    K_d  = 5922.5 exp(-2.95 T) eps^-0.01 epsdot^0.15  [MPa],  T = absolute temperature / 1000 K
    epsdot = (pi N / 30) sqrt(R / h_1) (1 / sqrt(eps)) ln(1 / (1 - eps))

Forward slip: Bland & Ford neutral point with tension terms (Coulomb friction
``mu_s``) and Sims' slip f = (R'/h) phi_n^2, with R' = l_c'^2 / dh.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

from vibctl.plant.params import DEFAULT_GRADE, get_grade
from vibctl.plant.params import ParameterError, StandParams

__all__ = [
    "PassState",
    "deformation_resistance",
    "strain_rate",
    "force_function_QP",
    "solve_pass",
    "forward_slip",
]


def _is_sym(*xs) -> bool:
    return any(isinstance(x, (ca.SX, ca.MX, ca.DM)) for x in xs)


def _exp(x):
    return ca.exp(x) if _is_sym(x) else math.exp(x)


def _sqrt(x):
    return ca.sqrt(x) if _is_sym(x) else math.sqrt(x)


def _log(x):
    return ca.log(x) if _is_sym(x) else math.log(x)


def _atan(x):
    return ca.atan(x) if _is_sym(x) else math.atan(x)


def _tan(x):
    return ca.tan(x) if _is_sym(x) else math.tan(x)


def _clip(x, lo, hi):
    return ca.fmin(ca.fmax(x, lo), hi) if _is_sym(x) or _is_sym(lo) or _is_sym(hi) else min(max(x, lo), hi)


#: the largest tension-to-deformation-resistance ratio the neutral-point formula takes: at ``k`` the
#: strip between the stands would yield; beyond it the log of the formula has no value
SIGMA_RATIO_MAX = 0.999


def strain_rate(N_rpm, R, H, eps):
    """Mean strain rate in the roll gap (1/s) for roll speed ``N_rpm`` (rev/min)."""
    return (math.pi * N_rpm / 30.0) * _sqrt(R / H) / _sqrt(eps) * _log(1.0 / (1.0 - eps))


def deformation_resistance(T_C, eps, eps_dot, grade: str = DEFAULT_GRADE):
    """Deformation resistance K_d in Pa of strip grade ``grade`` (:class:`vibctl.plant.params.Grade`)."""
    return get_grade(grade).resistance(T_C, eps, eps_dot)


def force_function_QP(l_c, h_m, eps):
    """Geometry factor Q_P of the Orowan-type force model."""
    r = l_c / h_m
    return 0.8205 + 0.2376 * r + 0.1006 * eps * r - 0.3768 * eps


@dataclass(frozen=True)
class PassState:
    """Steady state of one pass at given tensions and roll speed (SI units)."""

    P: float  # rolling force, N (force_adapt x the formula's force)
    P_raw: float  # the formula's rolling force before the set-up adaptation, N
    l_c: float  # flattened contact arc length, m
    l_c_rigid: float  # unflattened arc sqrt(R dh), m
    R_flat: float  # Hitchcock flattened radius l_c^2 / dh, m
    Q_P: float
    K_d: float  # deformation resistance, Pa
    K_q: float
    eps: float
    eps_dot: float  # 1/s
    sigma_b: float  # Pa
    sigma_f: float  # Pa
    torque_arm_force: float  # force_adapt B l_c Q_P: the force per Pa of (K_d - 0.7 q_b - 0.3 q_f), m^2
    grade: str = DEFAULT_GRADE


def solve_pass(stand: StandParams, sigma_b: float, sigma_f: float, omega_L: float, tol: float = 1e-10,
               grade: str = DEFAULT_GRADE) -> PassState:
    """Steady rolling force of ``stand`` with tension stresses ``sigma_b``/``sigma_f`` (Pa).

    The Hitchcock flattening is solved as a fixed point in the contact arc
    (a contraction: converges in ~10 iterations here) on the formula's force
    ``P_raw``; the set-up model's adaptation coefficient ``stand.force_adapt``
    then scales it to ``P`` (adaptation corrects the model's output, as an
    industrial set-up model does, so the contact arc stays the formula's).

    Parameters
    ----------
    stand : the stand and its pass.
    sigma_b, sigma_f : back and front tension stress, Pa.
    omega_L : roll speed, rad/s (enters through the strain rate).
    tol : relative tolerance of the flattening fixed point.
    grade : strip grade (:func:`vibctl.plant.params.grade_names`).

    Returns
    -------
    PassState

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> F3 = load_preset("csp-f2-f4").stand("F3")
    >>> ps = solve_pass(F3, 60.24e6, 60.15e6, F3.omega_r)
    >>> round(ps.P_raw / 1e6, 1), round(ps.P / 1e6, 2)  # MN; measured mean 25.165 MN
    (26.3, 25.17)
    """
    s = stand
    dh = s.H - s.h
    eps = dh / s.H
    N_rpm = omega_L * 30.0 / math.pi
    eps_dot = strain_rate(N_rpm, s.R, s.H, eps)
    K_d = deformation_resistance(s.T_entry_C, eps, eps_dot, grade)
    K_dq = K_d - 0.7 * sigma_b - 0.3 * sigma_f
    if K_dq <= 0:
        raise ParameterError(
            f"{s.name}: tensions (back {sigma_b / 1e6:.1f} MPa, front {sigma_f / 1e6:.1f} MPa) exceed the "
            f"deformation resistance {K_d / 1e6:.1f} MPa; valid: 0.7 q_b + 0.3 q_f < K_d"
        )
    m = 8.0 * (1.0 - s.nu_R**2) / (math.pi * s.E_R)
    h_m = 0.5 * (s.H + s.h)
    l_rigid = math.sqrt(s.R * dh)
    l_c = l_rigid
    for _ in range(200):
        Q = force_function_QP(l_c, h_m, eps)
        P = s.B * l_c * Q * K_dq
        p = P / (s.B * l_c)
        mpR = m * p * s.R
        l_new = mpR + math.sqrt(s.R * dh + mpR**2)
        if abs(l_new - l_c) < tol * l_rigid:
            l_c = l_new
            break
        l_c = l_new
    else:  # pragma: no cover - the map is a contraction for physical data
        raise ParameterError(f"{s.name}: Hitchcock flattening did not converge (check E_R, R, H, h)")
    Q = force_function_QP(l_c, h_m, eps)
    P_raw = s.force_scale * s.B * l_c * Q * K_dq
    return PassState(
        P=s.force_adapt * P_raw,
        P_raw=P_raw,
        l_c=l_c,
        l_c_rigid=l_rigid,
        R_flat=l_c**2 / dh,
        Q_P=Q,
        K_d=K_d,
        K_q=K_dq / K_d,
        eps=eps,
        eps_dot=eps_dot,
        sigma_b=sigma_b,
        sigma_f=sigma_f,
        torque_arm_force=s.force_adapt * s.force_scale * s.B * l_c * Q,
        grade=grade,
    )


def forward_slip(stand: StandParams, R_flat: float, K_d: float, sigma_b, sigma_f):
    """Forward slip f from the Bland–Ford neutral point with tension (floats or CasADi).

    ``H_n = H(alpha)/2 - ln[(H/h) (1 - sigma_f/k) / (1 - sigma_b/k)] / (2 mu_s)``
    with ``H(phi) = 2 sqrt(R'/h) atan(sqrt(R'/h) phi)``, ``k = K_d`` and
    ``f = tan^2(H_n / (2 sqrt(R'/h)))``.

    Each tension ratio ``sigma/k`` is held within ``(-1/SIGMA_RATIO_MAX, SIGMA_RATIO_MAX)``
    (:data:`SIGMA_RATIO_MAX`): at ``k`` the strip between the stands would yield, and beyond it
    the formula's log has no value.  The bound never acts with tensions anywhere near their set
    points; it keeps an overpulled stand's equations finite (a stand stalled at a fraction of
    its torque while its neighbour pulls), so that the run ends with the status its tensions and
    speeds name, not a non-finite state.
    """
    s = stand
    dh = s.H - s.h
    r = _sqrt(R_flat / s.h)  # _sqrt, _atan: the stand's values may be symbols (parametric_model)
    alpha = _sqrt(dh / R_flat)
    H1 = 2.0 * r * _atan(r * alpha)
    k = K_d
    rf = _clip(sigma_f / k, -1.0 / SIGMA_RATIO_MAX, SIGMA_RATIO_MAX)
    rb = _clip(sigma_b / k, -1.0 / SIGMA_RATIO_MAX, SIGMA_RATIO_MAX)
    Hn = 0.5 * H1 - _log((s.H / s.h) * (1.0 - rf) / (1.0 - rb)) / (2.0 * s.mu_s)
    return _tan(Hn / (2.0 * r)) ** 2
