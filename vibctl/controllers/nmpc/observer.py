"""The tooth-line observer: the initial state of the NMPC's load-torque disturbance model.

The drive NMPC predicts the spindle-tooth forcing with harmonic oscillators at the
known line frequencies (:func:`~.prediction.tooth_line_frequencies`).
:class:`LineObserver`, a steady-state Kalman filter on the estimator's load-torque
estimate, splits that estimate into a slow part and the lines' phase and amplitude,
which start the oscillators at every sample.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from vibctl.plant.params import ParameterError

__all__ = ["LineObserver"]

_multiply, _add = np.multiply, np.add  # (the ufuncs, one global lookup each)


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
    lead : samples, >= 0: the line states returned are advanced by this many samples
        (phase ``w * lead * dt``), compensating the lag of an estimate ``d`` that follows
        the true disturbance late (a random-walk EKF disturbance state).
    """

    def __init__(self, lines, dt: float, sigma_slow: float = 1e3, sigma_line: float = 3e2,
                 sigma_meas: float = 2e4, lead: float = 0.0):
        if not (np.isfinite(lead) and 0 <= lead <= 1000):
            raise ParameterError(f"line lead={lead!r} samples out of range; valid [0, 1000]")
        n = 1 + 2 * len(lines)
        G = np.zeros((n - 1, n - 1))  # rotation of the line states by the lead
        F = np.zeros((n, n))
        F[0, 0] = 1.0
        H = np.zeros((1, n))
        H[0, 0] = 1.0
        for i, wl in enumerate(lines):
            c, s_ = math.cos(wl * dt), math.sin(wl * dt)
            j = 1 + 2 * i
            F[j:j + 2, j:j + 2] = [[c, s_], [-s_, c]]
            H[0, j] = 1.0
            cl, sl = math.cos(wl * dt * lead), math.sin(wl * dt * lead)
            G[j - 1:j + 1, j - 1:j + 1] = [[cl, sl], [-sl, cl]]
        Q = np.diag([sigma_slow ** 2] + [sigma_line ** 2] * (n - 1))
        Rm = np.array([[sigma_meas ** 2]])
        P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, Rm)
        self.L = (P @ H.T / (H @ P @ H.T + Rm)).ravel()
        self.F, self.H = F, H.ravel()
        self._M = F - np.outer(self.L, self.H @ F)  # x+ = M x + L y: prediction and correction in one product
        self.x = np.zeros(n)
        self._xn = np.zeros(n)
        self._Ly = np.zeros(n)  # L * y of the update (a buffer reused every sample)
        self._G = G if lead else None
        # update_into's bound products and the line states' views of both state buffers (x and the spare
        # swap every update): the same products as update's, without a lookup or a view made per sample
        self._Mdot, self._Gdot = self._M.dot, (G.dot if lead else None)
        self._x_tail, self._xn_tail = self.x[1:], self._xn[1:]

    @property
    def M(self) -> np.ndarray:
        """One update in one product, ``x+ = M x + L y``: ``M = F - L H F`` (``(n, n)``, dimensionless)."""
        return self._M

    @property
    def G(self) -> np.ndarray | None:
        """Rotation of the line states by ``lead`` samples (``(n - 1, n - 1)``), ``None`` without a lead."""
        return self._G

    def update(self, y: float) -> tuple[float, np.ndarray]:
        """One measurement ``y`` (N m) in: the slow part ``d0`` (N m) and the line states out."""
        xn = self._advance(y)
        lines = xn[1:] if self._G is None else self._G @ xn[1:]
        return float(xn[0]), lines

    def update_into(self, y: float, lines: np.ndarray) -> float:
        """:meth:`update` with the line states written into ``lines`` (``(n - 1,)`` float64, contiguous;
        the same products, no array made per sample); returns the slow part ``d0`` (N m)."""
        xn, x = self._xn, self.x  # (_advance's products, without its call)
        self._Mdot(x, xn)  # (ndarray.dot with its output: np.dot's product, without np.dot's dispatch)
        Ly = self._Ly
        _multiply(self.L, float(y), Ly)
        _add(xn, Ly, xn)
        self._xn, self.x = x, xn
        tail = self._xn_tail
        self._xn_tail, self._x_tail = self._x_tail, tail
        Gdot = self._Gdot
        if Gdot is None:
            lines[...] = tail
        else:
            Gdot(tail, lines)
        return float(xn[0])

    def _advance(self, y: float) -> np.ndarray:
        """``x+ = M x + L y`` into the spare buffer, which becomes ``x``; returns it."""
        xn = self._xn
        np.dot(self._M, self.x, out=xn)
        np.multiply(self.L, float(y), out=self._Ly)
        xn += self._Ly
        self._xn, self.x = self.x, xn
        self._xn_tail, self._x_tail = self._x_tail, self._xn_tail
        return xn
