"""Disk margins of discrete or continuous linear loops (the symmetric disk margin, multi-loop).

:func:`disk_margin` gives ``alpha = 1 / max_w mu(S - I/2)`` of a loop ``L`` with the input
sensitivity ``S = (I + L)^-1``, from a D-scaled upper bound of the structured singular value;
:func:`input_disk_margin` breaks a closed loop at its drives' torque-trim inputs.
"""
from __future__ import annotations

import numpy as np

__all__ = ["disk_margin", "input_disk_margin"]


def _perron_scaled(M: np.ndarray) -> tuple:
    """``sigma_max(D M D^-1)`` with the Perron scaling ``D`` of ``|M|`` (an upper bound of the
    structured singular value for a diagonal complex ``Delta``) and ``log D`` (first entry 0);
    ``M`` one matrix or a stack of them (then arrays of both)."""
    Ms = M[None] if M.ndim == 2 else M
    m = Ms.shape[-1]
    full = np.linalg.norm(Ms, 2, axis=(1, 2))
    if m == 1:
        v, ld = full, np.zeros((len(Ms), 0))
    else:
        a = np.abs(Ms) + 1e-300
        w, vr = np.linalg.eig(a)
        wl, vl = np.linalg.eig(np.swapaxes(a, 1, 2))
        k = np.arange(len(Ms))
        x = np.abs(vr[k, :, np.argmax(w.real, axis=1)])
        y = np.abs(vl[k, :, np.argmax(wl.real, axis=1)])
        ld = 0.5 * np.log(np.maximum(y, 1e-300) / np.maximum(x, 1e-300))
        ld = np.clip(ld[:, 1:] - ld[:, :1], -30.0, 30.0)
        d = np.exp(np.concatenate([np.zeros((len(Ms), 1)), ld], axis=1))
        v = np.minimum(np.linalg.norm(d[:, :, None] * Ms / d[:, None, :], 2, axis=(1, 2)), full)
    return (float(v[0]), ld[0]) if M.ndim == 2 else (v, ld)


def _mu_upper(M: np.ndarray) -> float:
    """Upper bound of the structured singular value of ``M`` for a diagonal complex ``Delta``
    (one scalar block per loop): ``min_d sigma_max(D M D^-1)`` over positive diagonal ``D``,
    started from the Perron scaling of ``|M|``.  Exact for up to three loops."""
    best, d0 = _perron_scaled(M)
    if M.shape[0] == 1:
        return best
    from scipy.optimize import minimize  # deferred: only the multi-loop margin needs it

    def sv(logd):
        d = np.exp(np.concatenate([[0.0], logd]))
        return float(np.linalg.norm(d[:, None] * M / d[None, :], 2))

    r = minimize(sv, d0, method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-13 * best, "maxiter": 600})
    return min(best, float(r.fun))


def _sensitivity_balanced(A, B, C, D, dt, omega):
    """``S(jw) - I/2 = (S - T)/2`` of the loop ``L = C (sI - A)^-1 B + D`` (``z = exp(jw dt)``
    when ``dt``), ``S = (I + L)^-1``, for each ``w``: shape (nw, m, m)."""
    from scipy.linalg import matrix_balance, schur, solve_triangular  # deferred: only the margins need them

    m = B.shape[1]
    pts = np.exp(1j * omega * dt) if dt else 1j * omega
    out = np.empty((len(omega), m, m), dtype=complex)
    eye_m = np.eye(m)
    # balanced (the states' units span many decades), then the complex Schur form A = Q R Q^H:
    # each frequency is one triangular solve
    Ab, (sc, _) = matrix_balance(A, permute=False, separate=True)
    R, Q = schur(Ab.astype(complex), output="complex")
    Bq, Cq = Q.conj().T @ (B / sc[:, None]), (C * sc[None, :]) @ Q
    for k, z in enumerate(pts):
        Rz = -R
        Rz[np.diag_indices_from(Rz)] += z
        L = Cq @ solve_triangular(Rz, Bq, check_finite=False) + D
        out[k] = np.linalg.inv(eye_m + L) - 0.5 * eye_m
    return out


def disk_margin(A, B, C, D=None, dt: float | None = None, omega=None, slow_hz: float | None = None) -> dict:
    """Symmetric (balanced, skew 0) disk margin of the loop ``L = C (zI - A)^-1 B + D`` closed by
    negative unit feedback.

    ``alpha = 1 / max_w mu(S(jw) - I/2) = 2 / max_w mu(S - T)``, ``S = (I + L)^-1``,
    ``T = L S``, ``mu`` over a diagonal complex perturbation (each loop its own gain and
    phase, all at once; one loop: ``|S - T|``).  The loop stays stable for every
    simultaneous gain ``(1 + delta/2)/(1 - delta/2)`` with ``|delta| < alpha`` per loop: a
    gain margin of ``(1 + alpha/2)/(1 - alpha/2)`` both ways and a phase margin of
    ``2 atan(alpha/2)``.

    Parameters
    ----------
    A, B, C, D : the loop (``m`` inputs, ``m`` outputs); ``D`` default zero.
    dt : sample time in s (``None``: continuous time).
    omega : frequencies in rad/s (default: 2000 log-spaced from 1e-2 rad/s up to the Nyquist
        frequency, or 1e4 rad/s in continuous time, with the closed-loop pole frequencies, then
        finer grids between the neighbours of the eight highest peaks, twice).
    slow_hz : with a frequency in Hz, the margin in the band above it only: closed-loop poles
        below ``slow_hz`` (modulus, as ``|ln z| / (2 pi dt)``) are not checked for stability and the
        default grid starts at ``2 pi slow_hz``; the result then holds ``"slow_unstable_poles"``
        (how many poles below the band lie outside the unit circle) and ``"band_hz"``.

    Returns
    -------
    dict ``{"alpha", "freq_hz", "gain_margin_db", "phase_margin_deg"}`` (``alpha`` capped at 2:
    the margin of a loop that does not respond at all; 0 at frequency 0 when the nominal closed
    loop is unstable already).

    Examples
    --------
    >>> dm = disk_margin([[0.0]], [[1.0]], [[0.5]], dt=1.0)   # L(z) = 0.5 / z
    >>> round(dm["alpha"], 6), round(dm["freq_hz"], 3)      # 2 (1 - 0.5) / (1 + 0.5) at Nyquist
    (0.666667, 0.5)
    """
    A, B, C = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (A, B, C))
    m = B.shape[1]
    D = np.zeros((m, m)) if D is None else np.atleast_2d(np.asarray(D, dtype=float))
    w_max = np.pi / dt if dt else 1e4
    poles = np.linalg.eigvals(A - B @ np.linalg.solve(np.eye(m) + D, C))
    w_min = 1e-2
    extra = {}
    if slow_hz is not None:
        w_min = 2 * np.pi * float(slow_hz)
        s_poles = np.log(poles.astype(complex) + 1e-300) / dt if dt else poles.astype(complex)
        slow = np.abs(s_poles) < w_min
        unstable = (np.abs(poles) > 1 + 1e-9) if dt else (poles.real > 1e-9 * max(1.0, np.max(np.abs(poles))))
        extra = {"slow_unstable_poles": int(np.count_nonzero(slow & unstable)),
                 "band_hz": [float(slow_hz), float(w_max / (2 * np.pi))]}
        poles = poles[~slow]
    # (a pole on the boundary, such as an uncontrollable integrator, within rounding, is not unstable)
    if len(poles) and ((np.max(np.abs(poles)) > 1 + 1e-9) if dt
                       else (np.max(poles.real) > 1e-9 * max(1.0, np.max(np.abs(poles))))):
        return {"alpha": 0.0, "freq_hz": 0.0, "gain_margin_db": 0.0, "phase_margin_deg": 0.0, **extra}
    if omega is None:
        # a log grid with the closed-loop pole frequencies (the peaks of S lie near them), then
        # finer grids between the neighbours of the highest local peaks
        wp = np.abs(np.angle(poles)) / dt if dt else np.abs(poles.imag)
        w = np.unique(np.concatenate([np.logspace(np.log10(w_min), np.log10(w_max), 2000),
                                      wp[(wp > w_min) & (wp <= w_max)]]))
        cand_w, cand_M = [w], [_sensitivity_balanced(A, B, C, D, dt, w)]
        for _ in range(2):
            ww, MM = cand_w[-1], cand_M[-1]
            b = _perron_scaled(MM)[0]
            peaks = [k for k in range(len(b)) if b[k] >= b[max(k - 1, 0)] and b[k] >= b[min(k + 1, len(b) - 1)]]
            peaks = sorted(peaks, key=lambda k: -b[k])[:8]
            fine = np.unique(np.concatenate([np.linspace(ww[max(k - 1, 0)], ww[min(k + 1, len(ww) - 1)], 41)
                                             for k in peaks]))
            cand_w.append(fine)
            cand_M.append(_sensitivity_balanced(A, B, C, D, dt, fine))
        w, M = np.concatenate(cand_w), np.concatenate(cand_M)
    else:
        w = np.asarray(omega, dtype=float)
        M = _sensitivity_balanced(A, B, C, D, dt, w)
    bound = _perron_scaled(M)[0]  # >= mu
    order = np.argsort(-bound)
    mu, k_best = -1.0, int(order[0])
    for k in order:  # mu only where the bound can still beat the best mu found
        if bound[k] <= mu:
            break
        v = _mu_upper(M[k])
        if v > mu:
            mu, k_best = v, int(k)
    alpha = min(2.0, 1.0 / mu) if mu > 0 else 2.0
    a = alpha / 2
    gm = float("inf") if a >= 1 else 20 * np.log10((1 + a) / (1 - a))
    return {"alpha": float(alpha), "freq_hz": float(w[k_best] / (2 * np.pi)), "gain_margin_db": float(gm),
            "phase_margin_deg": float(np.degrees(2 * np.arctan(a))), **extra}


def input_disk_margin(A, Bu, Cu, input_names, dt: float, slow_hz: float | None = None) -> dict | None:
    """Disk margins of a discrete closed loop ``s+ = A s`` broken at the drives' torque inputs.

    ``Bu`` is where the applied inputs ``Cu s`` enter the plant (``A`` contains ``Bu Cu``).
    Broken at the inputs named ``*.torque_trim`` (the others stay closed), the loop is
    ``L = -Cu_t (zI - (A - Bu_t Cu_t))^-1 Bu_t``.  Returns the multi-loop margin
    (:func:`disk_margin`: every torque input perturbed at once) with ``"inputs"``, and
    ``"loop_at_a_time"``: per input, the margin with only that loop broken (None without a
    torque input).  ``slow_hz``: the margin above that frequency only (:func:`disk_margin`).
    """
    sel = [i for i, nm in enumerate(input_names) if nm.endswith(".torque_trim")]
    if not sel:
        return None

    def margin(cols):
        B, C = Bu[:, cols], Cu[cols]
        return disk_margin(A - B @ C, B, -C, dt=dt, slow_hz=slow_hz)

    out = margin(sel)
    out["inputs"] = [input_names[i] for i in sel]
    if len(sel) > 1:
        out["loop_at_a_time"] = {input_names[i]: margin([i]) for i in sel}
    return out
