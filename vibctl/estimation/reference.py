"""The reference filter: :class:`DriveEKF`, a filterpy ``ExtendedKalmanFilter`` with a compiled prediction.

Role: the textbook EKF on numpy arrays (the equations in :mod:`vibctl.estimation.ekf`): the
prediction ``x = phi(x, u, p, t)``, ``P = F P F' + Q`` through a zero-copy call of the compiled
step (:func:`vibctl.estimation.tuning.augmented_step`), the Joseph-form update, and the masked
update of the readings that are there.  :class:`~vibctl.estimation.ekf.MillEKF` runs it on its
reference path (``native=False``) and keeps its ``H``, ``Q``, ``R`` and initial values on the
one-call sample (:mod:`vibctl.estimation.sample`), whose results it matches to rounding.  Start
reading at :meth:`DriveEKF.predict`, then :meth:`DriveEKF.joseph_update`; :func:`as_column` is
the boundary that refuses a reading of the wrong shape.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vibctl.plant.params import ParameterError

__all__ = ["DriveEKF", "as_column"]


def as_column(v, n: int, what: str) -> np.ndarray:
    """``v`` as an ``(n, 1)`` float column; a flat ``(n,)`` is accepted, anything else is an error."""
    a = np.asarray(v, dtype=float)
    if a.shape == (n, 1):
        return a
    if a.shape == (n,):
        return a.reshape(n, 1)
    raise ParameterError(f"{what} has shape {a.shape}; expected ({n},) or ({n}, 1)")


class DriveEKF(ExtendedKalmanFilter):
    """filterpy ``ExtendedKalmanFilter`` with a compiled nonlinear prediction and a Joseph update.

    Parameters
    ----------
    step : CasADi function ``(z, u, p, t) -> (z_next, F)`` (e.g. :func:`~vibctl.estimation.tuning.augmented_step`).
    H : (dim_z, dim_x) measurement matrix (linear measurement ``h(x) = H x``).
    Q : (dim_x, dim_x) process-noise covariance per step.
    R : (dim_z, dim_z) measurement-noise covariance.
    x0 : (dim_x,) initial estimate.
    P0 : (dim_x, dim_x) initial covariance.

    Attributes
    ----------
    x, P, F, H, Q, R, K, S, SI, y, x_prior, P_prior, x_post, P_post : as in filterpy
        (``x`` is a ``(dim_x, 1)`` column).
    nis : float, normalised innovation squared ``y' S^-1 y`` of the last update.
    """

    def __init__(self, step: ca.Function, H, Q, R, x0, P0):
        H = np.asarray(H, dtype=float)
        dim_z, dim_x = H.shape
        super().__init__(dim_x, dim_z)
        if step.size1_in(0) != dim_x or step.size1_out(0) != dim_x:
            raise ParameterError(f"step function state size {step.size1_in(0)} does not match H ({dim_x} columns)")
        self.H = H
        self.Q = np.asarray(Q, dtype=float).reshape(dim_x, dim_x)
        self.R = np.asarray(R, dtype=float).reshape(dim_z, dim_z)
        self.x = as_column(x0, dim_x, "x0").copy()
        self.P = np.asarray(P0, dtype=float).reshape(dim_x, dim_x).copy()
        self.nis = float("nan")
        self._step = step
        # zero-copy call of the compiled prediction: inputs/outputs live in these arrays
        self._nu, self._np = step.size1_in(1), step.size1_in(2)
        self._z_in = np.zeros(dim_x)
        self._u_in = np.zeros(self._nu)
        self._p_in = np.zeros(self._np)
        self._t_in = np.zeros(1)
        self._z_out = np.zeros(dim_x)
        self._F_out = np.zeros(dim_x * dim_x)
        self._buf, self._eval = step.buffer()
        for i, a in enumerate((self._z_in, self._u_in, self._p_in, self._t_in)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._z_out))
        self._buf.set_res(1, memoryview(self._F_out))

    @property
    def step(self) -> ca.Function:
        """The compiled prediction ``(z, u, p, t) -> (z_next, F)`` the filter was built with."""
        return self._step

    def predict(self, u=0, p=None, t: float = 0.0):
        """Prior ``x = phi(x, u, p, t)``, ``F = dphi/dx`` (exact), ``P = F P F' + Q``.

        ``u`` (dim_u,) held over the step, ``p`` (schedule) and ``t`` (s) as in the plant.
        """
        self._z_in[:] = self.x[:, 0]
        self._u_in[:] = u
        if p is None:
            raise ParameterError("DriveEKF.predict needs the schedule p")
        self._p_in[:] = p
        self._t_in[0] = t
        self._eval()
        self.x = self._z_out.reshape(-1, 1).copy()
        self.F = self._F_out.reshape(self.dim_x, self.dim_x, order="F").copy()
        self.P = self.F @ self.P @ self.F.T + self.Q
        self.x_prior = self.x
        self.P_prior = self.P

    def update(self, z, HJacobian=None, Hx=None, R=None, args=(), hx_args=(), residual=np.subtract):
        """Joseph-form update with ``z`` of shape ``(dim_z,)`` or ``(dim_z, 1)``.

        The measurement is linear (``H``) unless ``HJacobian`` and ``Hx`` are given
        (filterpy's signature).  Unlike filterpy's generic update, a flat ``z`` is
        reshaped to a column instead of broadcasting ``z - H x`` into a
        ``(dim_z, dim_z)`` matrix, and a wrong size raises
        :class:`~vibctl.plant.params.ParameterError`.
        """
        if z is None:
            self.x_post, self.P_post = self.x, self.P
            return
        z = as_column(z, self.dim_z, "measurement z")
        H = self.H if HJacobian is None else np.asarray(HJacobian(self.x, *args), dtype=float)
        R = self.R if R is None else (np.eye(self.dim_z) * R if np.isscalar(R) else R)
        hx = H @ self.x if Hx is None else as_column(Hx(self.x, *hx_args), self.dim_z, "Hx(x)")
        self.joseph_update(z, H, R, hx, residual)

    def joseph_update(self, z, H, R, hx, residual=np.subtract):
        """Joseph-form update with the readings ``z`` ``(k, 1)`` of the rows ``H`` ``(k, dim_x)``,
        their covariance ``R`` ``(k, k)`` and prediction ``hx`` ``(k, 1)`` (no shape checks: the
        callers' boundary has made them); sets ``x``, ``P``, ``S``, ``K``, ``y`` and ``nis``."""
        P = self.P
        PHT = P @ H.T
        self.S = H @ PHT + R
        self.SI = np.linalg.inv(self.S)
        self.K = PHT @ self.SI
        self.y = residual(z, hx)
        self.x = self.x + self.K @ self.y
        I_KH = self._I - self.K @ H
        P = I_KH @ P @ I_KH.T + self.K @ R @ self.K.T
        self.P = 0.5 * (P + P.T)
        self.nis = float((self.y.T @ self.SI @ self.y)[0, 0])
        self.z = z
        self.x_post, self.P_post = self.x, self.P
        self._log_likelihood = self._likelihood = self._mahalanobis = None

    def update_partial(self, z, mask):
        """Update with only the measurements where ``mask`` is True (the others are missing)."""
        z = as_column(z, self.dim_z, "measurement z")
        mask = np.asarray(mask, dtype=bool).ravel()
        if not mask.any():
            self.x_post, self.P_post = self.x, self.P
            self.nis = float("nan")
            return
        H = self.H[mask]
        self.joseph_update(z[mask], H, self.R[np.ix_(mask, mask)], H @ self.x)
