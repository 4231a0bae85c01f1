"""Discrete-time LQR designs for torsional damping."""
from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["dlqr"]


def dlqr(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray, N: np.ndarray | None = None):
    """Discrete LQR: gain ``K`` (u = -K x) and Riccati solution ``S``.

    Minimises sum x'Qx + u'Ru + 2x'Nu for x+ = Ad x + Bd u.

    Returns
    -------
    K : (m, n) ndarray
    S : (n, n) ndarray, the stabilising solution of the discrete algebraic Riccati equation
    """
    n, m = Bd.shape
    N = np.zeros((n, m)) if N is None else N
    S = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R, s=N)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad + N.T)
    return K, S
