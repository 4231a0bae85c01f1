"""What the C export generates from an NMPC design: :class:`NMPCExportDescription`.

A frozen record of a set-up controller (after ``reset``): its prediction model and
transcription (the CasADi functions the generated code is made of), the QP solver's
compiled function, the LQR terminal weight and fallback gain, the tooth-line
observer and the per-sample constants of its run-time logic.  Handed out by
:meth:`vibctl.controllers.nmpc.drive.NMPCDrive.export_description`; the export
(:mod:`vibctl.export.nmpc`) reads nothing else of the controller.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only
    import casadi as ca

    from vibctl.controllers.nmpc.observer import LineObserver
    from vibctl.controllers.nmpc.ocp import ShootingOCP
    from vibctl.controllers.nmpc.prediction import PredictionModel

__all__ = ["NMPCExportDescription"]


@dataclass(frozen=True)
class NMPCExportDescription:
    """An NMPC design as the C export generates it (see the module docstring).

    Attributes
    ----------
    name : controller name (``"nmpc-drive"``).
    stand : the damped stand (``None`` for a controller of the whole mill).
    i_stand : its index in ``model.stands`` (``None`` likewise): the entry of the estimator's
        load-torque disturbance estimate the controller reads.
    solver : ``"rti"``, ``"ipopt"`` or ``"lqr"``.
    qp_solver : the QP solver behind the fast path (``"hpipm"``, ``"ipm"``, ``"condensed"``,
        ``"none"`` or a CasADi QP plugin).
    qp_iter_max : iteration limit of that QP solver.
    qp_tol : its tolerance (dimensionless, on the scaled QP).
    split : whether the preparation runs after the command is out.
    fast_path : whether the Riccati solution of the guessed active set is tried first.
    time_budget : seconds per sample after which the shifted plan is applied (``None``: off).
    max_corrections : active-set corrections of the fast path before the QP solver.
    reprepare_tol : relative schedule change above which the prepared QP is prepared again.
    interval : controller samples per shooting interval.
    dt : controller sample time in s.
    n_delay : computation delay in samples (the state is predicted through it).
    pm : the prediction model in use (:class:`~.prediction.PredictionModel`; with an estimator,
        the one with the tooth-line internal model).
    ocp : its multiple-shooting transcription (:class:`~.ocp.ShootingOCP`): ``prep_qp``,
        ``fast_feedback``, ``rollout``, ``F``, ``predictor``, ``equilibrium``, the QP layout.
    qp_function : the compiled CasADi function of the QP solver for ``qp_solver`` ``"ipm"`` or
        ``"condensed"`` (``None`` otherwise).
    K : LQR fallback gain on the scaled augmented state, ``(nu, nzh)`` (scaled units).
    S : LQR terminal weight, column-major ``(nzh * nzh,)`` (scaled units).
    du_max : bound of the input change per controller sample, N m, ``(nu,)``.
    aux_a, aux_b : exact zero-order-hold update of the input integrals over one sample,
        ``xi+ = aux_a xi + aux_b u`` (``aux_a`` dimensionless, ``aux_b`` in s).
    line_observer : the tooth-line observer (:class:`~.observer.LineObserver`, its matrices
        ``F``, ``L``, ``M``, ``G``), ``None`` without tooth lines.
    qp_backup_function : for ``qp_solver`` ``"condensed"``, the interior point's compiled function
        (``"ipm"``'s) that solves the QP where qrqp fails warm and cold (``None`` otherwise).
    budget : the per-sample operation budget and counts (:class:`~.budget.SampleBudget`; ``None``
        with ``deadline_clock="off"``).
    deadline_clock : ``"flops"``, ``"wall"`` or ``"off"`` (:class:`~.settings.RuntimeSettings`).
    """

    name: str
    stand: str | None
    i_stand: int | None
    solver: str
    qp_solver: str
    qp_iter_max: int
    qp_tol: float
    split: bool
    fast_path: bool
    time_budget: float | None
    max_corrections: int
    reprepare_tol: float
    interval: int
    dt: float
    n_delay: int
    pm: PredictionModel
    ocp: ShootingOCP
    qp_function: ca.Function | None
    K: np.ndarray
    S: np.ndarray
    du_max: np.ndarray
    aux_a: float
    aux_b: float
    line_observer: LineObserver | None
    qp_backup_function: ca.Function | None = None
    budget: object | None = None
    deadline_clock: str = "flops"
