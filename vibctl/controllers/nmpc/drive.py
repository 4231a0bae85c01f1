"""``nmpc-drive`` (:class:`NMPCDrive`): NMPC of one stand's motor torque trim on its drive model.

The design's prediction model (:func:`~.prediction.drive_prediction_model`), the disturbance
entry it reads and the switch to the tooth-line internal model; the per-sample loop is
:class:`~.base.NMPCBase`'s.
"""
from __future__ import annotations

import numpy as np

from vibctl.controllers.nmpc.base import NMPCBase
from vibctl.controllers.nmpc.prediction import drive_prediction_model, tooth_line_frequencies
from vibctl.controllers.nmpc.settings import OCPSettings, QPSettings  # noqa: F401 (the docstring's examples)

__all__ = ["NMPCDrive"]


class NMPCDrive(NMPCBase):
    """``nmpc-drive``: NMPC of one stand's motor torque trim on its nonlinear drive model.

    The prediction model (:func:`drive_prediction_model`) is the stand's two-inertia
    drive with the torque lag and the speed PI, extracted from the plant, with the
    strip tensions, looper states and neighbours held at their measured values and
    the estimated load-torque disturbance (``obs.d``) held over the horizon.

    The solver settings come in three groups (``ocp``, ``qp``, ``runtime`` below); a settings
    string of :mod:`vibctl.registry` keeps their flat names (``nmpc-drive:horizon=20,qp_solver=ipm``),
    given directly to the constructor they are a TypeError naming their group.

    Parameters
    ----------
    stand : the damped stand (default: the mill's pivot).
    u_max : torque-trim bound in N m (default ``0.25 T_M_max``).
    torque_margin : torque reference and torque rate kept within this fraction of the drive's limits.
    lines : angular frequencies (rad/s) of the disturbance internal model.  Default
        (``None``): the stand's tooth lines as soon as the observation carries a
        disturbance estimate ``obs.d`` (with an estimator), none without; ``reset`` builds
        the solvers of both, so the switch costs no time at the sample.
    rate_bound : bound the trim's rate (default); ``False`` keeps only its cost.
    tension_floor : predict the neighbouring gaps' tensions and keep them above this fraction
        of their set points by a soft constraint (see :func:`drive_prediction_model`); None
        (default): tensions held at their measured values.
    ocp : :class:`~.settings.OCPSettings`, the optimal control problem (the controller's
        ``ocp_settings``):

        horizon : shooting intervals (1 ms each by default), an integer in [2, 500]; 30 by default.
        interval : samples per shooting interval, in [1, 20] (default 1): the OCP's ``horizon``
            intervals span ``horizon * interval`` samples, its inputs are held over an interval (move
            blocking: the same prediction time for a fraction of the QP size); the controller still
            solves a QP every sample from the measured state, and the plan is shifted by one interval
            every ``interval`` samples.  The input-rate bound and cost apply per interval, the applied
            input is clipped to the rate bound per sample.
        n_sub : RK4 substeps per prediction sample.
        weights : overrides of :data:`DRIVE_WEIGHTS`.
        soft_l1, soft_l2 : see :class:`ShootingOCP` (slack penalties).
        limit_l1 : the exact penalty of the torque and torque-rate rows' slacks (default 1e5): the
            QP stays feasible when the drive saturates; ``stats()["limit_slack_active"]`` counts the
            samples whose solution uses one of those slacks (``"slack_active"`` any slack).
        line_lead : samples by which the tooth-line states are advanced (:class:`LineObserver`),
            against the lag of the estimator's disturbance estimate; default 0.
        slow_sigma : process noise (N m per sample) of the slow disturbance part in the
            :class:`LineObserver`, i.e. its bandwidth; default 1e3.
        line_sigma : process noise (N m per sample) of each line state in the
            :class:`LineObserver` (the lines' bandwidth); default 300.
    qp : :class:`~.settings.QPSettings`, the QP solver behind the fast path (``qp_settings``):

        qp_solver : ``"hpipm"`` (direct, default), ``"ipm"`` (vibctl's Riccati-based interior point in
            one compiled function, the default of ``nmpc-drive+ekf``), ``"condensed"`` (the QP condensed
            onto the stage controls, qrqp), ``"none"`` (the fast path only) or a CasADi QP plugin (see
            :class:`RTISolver`).
        qp_iter_max, qp_tol, hpipm_mode, hpipm_mu0 : HPIPM settings (``hpipm_mu0``: initial barrier
            parameter, None for the mode's default); ``qp_iter_max``, ``qp_tol`` and ``hpipm_mu0``
            (None: 1e3) are also the interior point's (``qp_solver="ipm"``).  ``qp_iter_max`` an
            integer in [1, 200] with the interior point, [0, 1000] otherwise; ``qp_tol`` in (0, 1e-2].
        qp_corrections : active-set corrections of the fast path's guess before the QP solver (see
            :class:`~vibctl.controllers.nmpc.rti.RTISolver`, ``max_corrections``), default 3.
    runtime : :class:`~.settings.RuntimeSettings`, how the OCP is run every sample (``runtime_settings``):

        solver : ``"rti"`` (real time, default), ``"ipopt"`` (reference) or ``"lqr"`` (fallback law only).
        split : preparation right after the feedback (True) or both in one go per sample.
        fast_path : try the Riccati solution for the active set guessed from the previous plan
            before the interior-point QP solver (same result when its KKT check passes).
        reprepare_tol : with the split preparation, the QP is prepared again at the sample when the
            schedule changed since (a strip event is seen at its sample); changes of at most this
            fraction of ``max(1, |entry|)`` in every entry (the samples of a load ramp) keep the
            prepared QP.  Default 0: any change.
        time_budget : seconds per sample after which the shifted plan is applied instead (None: off,
            so that simulations do not depend on the machine's load).
        deadline, deadline_clock, flop_rate : the per-sample budget (:class:`RuntimeSettings`): a
            fraction of the sample time (default 0.8), counted in floating-point operations at
            ``flop_rate`` flop/s (``"flops"``, default: the same decisions on every machine), in wall
            time (``"wall"``) or ``"off"``; a sample over it applies the fast path's or the fallback's
            command and counts in ``deadline_misses``.
        codegen : see :class:`ShootingOCP` (native libraries).
        ipopt_options : options of the ``solver="ipopt"`` reference (API only).

    With ``ctx.comp_delay_steps`` samples of computation delay (``conditions="field"``)
    the state is predicted to the sample the input is applied in, with the inputs
    already computed (:meth:`_predicted_state`).

    Examples
    --------
    >>> c = NMPCDrive(ocp=OCPSettings(horizon=20), qp=QPSettings(qp_solver="ipm"))
    >>> c.name, c.speed_loop, c.ocp_settings.horizon, c.qp_settings.qp_solver
    ('nmpc-drive', True, 20, 'ipm')
    >>> NMPCDrive(horizon=20)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    TypeError: NMPCDrive: horizon is now OCPSettings(horizon=...): pass ocp=OCPSettings(horizon=20)
    """

    name = "nmpc-drive"

    def __init__(self, stand: str | None = None, *, u_max: float | None = None,
                 torque_margin: float = 0.95, lines=None, rate_bound: bool = True,
                 tension_floor: float | None = None, **kw):
        super().__init__(**kw)
        self.stand, self.u_max, self.torque_margin = stand, u_max, torque_margin
        self.tension_floor = tension_floor
        self.rate_bound = bool(rate_bound)
        self.lines = None if lines is None else tuple(lines)
        self._lines_pending = False
        self._with_lines = None

    def _prediction_model(self, model, trim, lines=()):
        self._stand = self.stand or model.mill.pivot
        self._i_stand = model.stands.index(self._stand) if self._stand in model.stands else 0
        if self.lines is not None:
            lines = self.lines
        return drive_prediction_model(model, self._stand, self.ocp_settings.weights, self.u_max, self.torque_margin,
                                      lines, self.rate_bound, tension_floor=self.tension_floor)

    def _disturbance(self, obs):
        d = obs.d
        if d is None:
            return None
        if type(d) is not np.ndarray or d.dtype != np.float64 or d.ndim != 1:
            d = np.asarray(d, float).ravel()
        i = self._i_stand
        return d[i:i + 1]

    def _disturbance_entry(self) -> int | None:
        return self._i_stand

    def _damped_stand(self) -> tuple[str | None, int | None]:
        return self._stand, self._i_stand

    def use_line_model(self) -> None:
        """Switch now (after :meth:`reset`) to the prediction model with the tooth-line internal
        model, as the first sample with a disturbance estimate does (nothing when ``lines`` was
        given or the switch was made)."""
        if not self._lines_pending:
            return
        self._lines_pending = False
        built = self._with_lines  # the tooth-line model's solvers, built in reset
        if built is not None:
            self._setup(built["pm"], built)
            self._with_lines = None
        else:
            ctx = self._ctx
            lines = tooth_line_frequencies(ctx.model, self._stand)
            if lines:
                self._setup(self._prediction_model(ctx.model, ctx.trim, lines))

    def _switch_lines(self) -> None:
        """A disturbance estimate is there (the sample's ``obs.d``): switch (once) to the model with the
        tooth-line internal model; without an estimator the line states would stay zero.  Its solvers
        were built in reset: the switch costs no time at the sample (and is not counted in its time)."""
        self._lines_pending = False
        if self._with_lines is not None and self._ready:
            self._setup(self._with_lines["pm"], self._with_lines)
        self._with_lines = None

    def reset(self, ctx) -> None:
        self._lines_pending = self.lines is None
        super().reset(ctx)
        self._with_lines = None
        if self._lines_pending:
            lines = tooth_line_frequencies(ctx.model, self._stand)
            if lines:
                self._with_lines = self._build(self._prediction_model(ctx.model, ctx.trim, lines))
