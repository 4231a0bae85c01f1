"""The fit's solver: Levenberg-Marquardt on the stacked weighted residuals of the records' problems
(:func:`levenberg_marquardt`), the strip events' times refined by golden section
(:func:`refine_events`) and the readings' delay chosen by the smallest residual (:func:`estimate_delays`).
"""
from __future__ import annotations

import math

import numpy as np

from vibctl.plant.params import ParameterError

__all__ = ["levenberg_marquardt", "refine_events", "estimate_delays", "STEP_TOL", "CHI2_TOL"]

STEP_TOL = 1e-5  # a step below this in every log parameter (a relative change of 1e-5) ends the iteration
CHI2_TOL = 0.01  # a step lowering the cost by less than this times the residual variance ends the iteration


def _stack(problems, Ys, jac=None, nz=0):
    rs, js = [], []
    for k, pr in enumerate(problems):
        R = pr.residual(Ys[k])
        ok = np.isfinite(R)
        rs.append(R[ok])
        if jac is not None:
            J = pr.jac_rows(jac[k], nz)
            js.append(J[ok])
    r = np.concatenate(rs)
    return (r, np.concatenate(js, axis=0)) if jac is not None else r


def levenberg_marquardt(problems, nz: int, max_iter: int, estimate_delay: bool, z0=None):
    """Levenberg-Marquardt on the stacked weighted residuals; returns z, r, J, iterations.

    Ends when a step lowers the cost by less than :data:`CHI2_TOL` times the residual variance
    (a change of the fit far below one standard error), or every log parameter moves by less than
    :data:`STEP_TOL`.  With ``estimate_delay`` the readings' delay is chosen again (0-3 samples,
    the smallest residual) at every accepted point, from the simulation already made there.
    """
    z = np.zeros(nz) if z0 is None else np.array(z0, dtype=float)
    m = sum(int(np.isfinite(pr.Y).sum()) for pr in problems)

    def full(zz):
        Ys, Js = [], []
        for pr in problems:
            Y, dY = pr.sim_jac(zz)
            Ys.append(np.asarray(Y))
            Js.append(np.asarray(dY))
        if estimate_delay:
            for pr, Y in zip(problems, Ys):
                pr.delay = min(range(4), key=lambda d: np.nansum(pr.residual(Y, d)[pr.reading] ** 2))
        return _stack(problems, Ys, Js, nz)

    def value(zz):
        return _stack(problems, [np.asarray(pr.sim(zz)) for pr in problems])

    r, J = full(z)
    if not np.all(np.isfinite(r)) or not np.all(np.isfinite(J)):
        raise ParameterError("the model's simulation of the record is not finite at the preset's values; check "
                             "that the record matches the preset (speeds, torques, the stands it names)")
    cost = float(r @ r)
    lam = 1e-4
    it = 0
    for it in range(1, max_iter + 1):
        A = J.T @ J
        g = J.T @ r
        d = np.diag(A).copy()
        d[d <= 0] = 1.0
        improved = False
        for _ in range(12):
            try:
                dz = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            big = np.max(np.abs(dz)) if dz.size else 0.0
            if big > 0.5:  # at most a factor 1.65 per step
                dz *= 0.5 / big
            r_new = value(z + dz)
            c_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
            if c_new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        z = z + dz
        s2 = c_new / max(m - nz, 1)
        small = cost - c_new < CHI2_TOL * s2 or np.max(np.abs(dz)) < STEP_TOL
        lam = max(lam / 10.0, 1e-9)
        r, J = full(z)
        cost = float(r @ r)
        if small:
            break
    return z, r, J, it


def refine_events(problems, z, span_s: float) -> float:
    """Each record's strip-event times moved, one by one, to the smallest cost at ``z`` within
    ``+- span_s`` (golden-section search; the detector's time is within a few samples, the schedule's
    ramp is sampled, so the cost is smooth between them).  Returns the largest move, s."""
    moved = 0.0
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for pr in problems:
        if pr.scenario_of is None:
            continue
        times = list(pr.event_times)
        for j in range(len(times)):
            def cost(tt, j=j):
                trial = list(times)
                trial[j] = tt
                pr.P = pr.scenario_of(trial)
                return float(np.nansum(pr.residual(np.asarray(pr.sim(z))) ** 2))

            a, b = times[j] - span_s, times[j] + span_s
            c, d = b - g * (b - a), a + g * (b - a)
            fc, fd = cost(c), cost(d)
            for _ in range(14):  # the interval shrinks to 0.0012 of its width
                if fc < fd:
                    b, d, fd = d, c, fc
                    c = b - g * (b - a)
                    fc = cost(c)
                else:
                    a, c, fc = c, d, fd
                    d = a + g * (b - a)
                    fd = cost(d)
            best = c if fc < fd else d
            if cost(times[j]) <= min(fc, fd):
                best = times[j]
            moved = max(moved, abs(best - times[j]))
            times[j] = best
        pr.event_times = tuple(times)
        pr.P = pr.scenario_of(times)
    return moved


def estimate_delays(problems, z) -> None:
    """Each record's readings' delay (0-3 samples): the one with the smallest residual at ``z``."""
    for pr in problems:
        Y = np.asarray(pr.sim(z))
        pr.delay = min(range(4), key=lambda d: np.nansum(pr.residual(Y, d)[pr.reading] ** 2))
