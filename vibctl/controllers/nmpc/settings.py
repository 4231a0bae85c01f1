"""The NMPC controllers' settings in three groups: the OCP, the QP behind the fast path, the runtime.

:class:`OCPSettings` is the optimal control problem (prediction horizon and shooting interval,
integration, cost weights, soft-constraint penalties, the disturbance model of the prediction),
:class:`QPSettings` the QP solver behind the fast path (which solver, its iteration limit,
tolerance and barrier settings, the fast path's active-set corrections before it),
:class:`RuntimeSettings` how the controller runs the OCP every sample (the real-time iteration or
a reference, the split preparation, the fast path, the re-preparation at schedule changes, the
time budget, native code).  Each is frozen and checks its values on construction (a
:class:`~vibctl.plant.params.ParameterError` naming the setting and its valid range); a changed
copy is ``dataclasses.replace(s, horizon=20)``.

A settings string (:mod:`vibctl.registry`) keeps the flat names (``nmpc-drive:horizon=20,qp_solver=ipm``):
every field name is unique over the three groups (:data:`SETTINGS_GROUPS`).

>>> OCPSettings(horizon=20).horizon, QPSettings(qp_solver=None).qp_solver
(20, 'none')
>>> RuntimeSettings(solver="sqp")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
vibctl.plant.params.ParameterError: solver='sqp'; valid: rti, ipopt, lqr
"""
from __future__ import annotations

import dataclasses

import numpy as np

from vibctl.plant.params import ParameterError

__all__ = ["OCPSettings", "QPSettings", "RuntimeSettings", "SETTINGS_GROUPS", "SOLVERS", "DEADLINE_CLOCKS", "FLOP_RATE",
           "settings_group"]

SOLVERS = ("rti", "ipopt", "lqr")
DEADLINE_CLOCKS = ("flops", "wall", "off")
FLOP_RATE = 2e9  # flop/s the default budget assumes: about what the exported C (-O1) reaches on the
# development machine (docs/export.md, "A bounded sample"); a drive's CPU sets its own


def _set(obj, name, value) -> None:
    object.__setattr__(obj, name, value)  # normalizing a frozen dataclass's field in __post_init__


@dataclasses.dataclass(frozen=True)
class OCPSettings:
    """The optimal control problem.

    Parameters
    ----------
    horizon : shooting intervals, an integer in [2, 500] (default 30; :class:`~.NMPCTension`'s
        default is ``OCPSettings(horizon=10)``).
    interval : samples per shooting interval, an integer in [1, 20] (default 1): move blocking.
    n_sub : RK4 substeps per prediction sample.
    weights : overrides of the controller's cost weights (``DRIVE_WEIGHTS`` / ``TENSION_WEIGHTS``).
    soft_l1, soft_l2 : linear and quadratic penalties of the soft constraints' slacks.
    limit_l1 : the exact (L1) penalty of the slacks of the drive's torque and torque-rate rows,
        in (0, inf) (default 1e5, per unit of the row: the row is the torque reference over
        ``torque_margin * T_M_max``, the torque rate over ``torque_margin * dT_M_max``).  Above
        the multipliers those rows take while the limits can be met, so the solution is the
        hard-constrained one then (slacks zero); when the drive cannot meet them (it saturates,
        its limit is lower than the design believes) the QP stays feasible and violates them
        least.  Their quadratic penalty is ``soft_l2``.
    line_lead : samples by which the tooth-line states are advanced, in [0, 1000] (default 0).
    slow_sigma : process noise (N m per sample) of the slow disturbance part, in (0, inf).
    line_sigma : process noise (N m per sample) of each line state, in (0, inf) (default 300;
        lower: a narrower, slower line observer that passes less estimation noise to the lines).
    """

    horizon: int = 30
    interval: int = 1
    n_sub: int = 1
    weights: dict | None = None
    soft_l1: float = 1e3
    soft_l2: float = 1e2
    limit_l1: float = 1e5
    line_lead: float = 0.0
    slow_sigma: float = 1e3
    line_sigma: float = 3e2

    def __post_init__(self):
        h = self.horizon
        if not (isinstance(h, (int, np.integer)) and 2 <= h <= 500):
            raise ParameterError(f"horizon={h!r} out of range; valid integer [2, 500]")
        _set(self, "horizon", int(h))
        iv = self.interval
        if not (isinstance(iv, (int, np.integer)) and not isinstance(iv, bool) and 1 <= iv <= 20):
            raise ParameterError(f"interval={iv!r} samples out of range; valid integer [1, 20]")
        _set(self, "interval", int(iv))
        _set(self, "weights", dict(self.weights or {}))
        if not (np.isfinite(self.line_lead) and 0 <= self.line_lead <= 1000):
            raise ParameterError(f"line_lead={self.line_lead!r} samples out of range; valid [0, 1000]")
        _set(self, "line_lead", float(self.line_lead))
        if not (np.isfinite(self.slow_sigma) and self.slow_sigma > 0):
            raise ParameterError(f"slow_sigma={self.slow_sigma!r} N m out of range; valid (0, inf)")
        _set(self, "slow_sigma", float(self.slow_sigma))
        if not (np.isfinite(self.line_sigma) and self.line_sigma > 0):
            raise ParameterError(f"line_sigma={self.line_sigma!r} N m out of range; valid (0, inf)")
        _set(self, "line_sigma", float(self.line_sigma))
        for name in ("soft_l1", "soft_l2", "limit_l1"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                    and np.isfinite(v) and v > 0):
                raise ParameterError(f"{name}={v!r} out of range; valid (0, inf)")
            _set(self, name, float(v))


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """The QP solver behind the fast path.

    Parameters
    ----------
    qp_solver : ``"hpipm"`` (default), ``"ipm"``, ``"condensed"``, ``"none"`` (None reads as
        ``"none"``) or a CasADi QP plugin (see :class:`~.rti.RTISolver`).
    qp_iter_max : iteration limit, an integer in [1, 200] with the interior point
        (``qp_solver="ipm"``), [0, 1000] otherwise (default 50).
    qp_tol : tolerance, in (0, 1e-2] (default 1e-8).
    hpipm_mode : HPIPM's mode (default ``"speed"``).
    hpipm_mu0 : initial barrier parameter of HPIPM and the interior point, None or in (0, inf)
        (None: the mode's default; the interior point's 1e3).
    qp_corrections : active-set corrections of the fast path's guess before the QP solver
        (:class:`~.rti.RTISolver`'s ``max_corrections``), default 3.
    """

    qp_solver: str | None = "hpipm"
    qp_iter_max: int = 50
    qp_tol: float = 1e-8
    hpipm_mode: str = "speed"
    hpipm_mu0: float | None = None
    qp_corrections: int = 3

    def __post_init__(self):
        qp_solver = "none" if self.qp_solver is None else self.qp_solver  # a settings string's "none" reads as None
        _set(self, "qp_solver", qp_solver)
        it, tol, mu0 = self.qp_iter_max, self.qp_tol, self.hpipm_mu0
        lo_it, hi_it = (1, 200) if qp_solver == "ipm" else (0, 1000)  # the interior point's and HPIPM's ranges
        if not (isinstance(it, (int, np.integer)) and not isinstance(it, bool) and lo_it <= it <= hi_it):
            raise ParameterError(f"qp_iter_max={it!r} out of range for qp_solver={qp_solver!r}; "
                                 f"valid integer [{lo_it}, {hi_it}]")
        if not (isinstance(tol, (int, float, np.floating)) and 0 < tol <= 1e-2):
            raise ParameterError(f"qp_tol={tol!r} out of range; valid (0, 1e-2]")
        _set(self, "qp_iter_max", int(it))
        _set(self, "qp_tol", float(tol))
        if mu0 is not None and not (isinstance(mu0, (int, float, np.floating)) and np.isfinite(mu0) and mu0 > 0):
            raise ParameterError(f"hpipm_mu0={mu0!r} out of range; valid None or (0, inf)")
        _set(self, "hpipm_mu0", None if mu0 is None else float(mu0))


@dataclasses.dataclass(frozen=True)
class RuntimeSettings:
    """How the controller runs the OCP every sample.

    Parameters
    ----------
    solver : ``"rti"`` (real time, default), ``"ipopt"`` (reference) or ``"lqr"`` (fallback law only).
    split : preparation right after the feedback (True) or both in one go per sample.
    fast_path : try the Riccati solution for the active set guessed from the previous plan before
        the QP solver.
    reprepare_tol : with the split preparation, schedule changes of at most this fraction of
        ``max(1, |entry|)`` keep the prepared QP; in [0, inf), default 0 (any change re-prepares).
    time_budget : seconds per sample after which the shifted plan is applied instead, None
        (default: off) or in [0, inf).
    deadline : the per-sample budget as a fraction of the sample time, in [0, 10] (default 0.8).
        Where it is spent, the fast path's corrections stop and the QP solver is not run or its
        iterations are cut: the sample's command is the fallback (shifted plan, LQR law), counted
        in ``stats()["deadline_misses"]``.
    deadline_clock : how the budget is counted: ``"flops"`` (default) the floating-point operations
        of the sample's compiled calls against ``deadline * dt * flop_rate`` -- deterministic, the
        same decisions on every machine and in the exported C; ``"wall"`` the wall time of the
        sample against ``deadline * dt`` -- the real-time form, which depends on the machine's
        load; ``"off"`` (or None, False) no budget.
    flop_rate : floating-point operations per second the ``"flops"`` budget assumes, in (0, inf)
        (default :data:`FLOP_RATE`): the drive CPU's rate on the generated code.
    codegen : native libraries of the transcription's functions (see :class:`~.ocp.ShootingOCP`).
    ipopt_options : options of the ``solver="ipopt"`` reference (API only).
    """

    solver: str = "rti"
    split: bool = True
    fast_path: bool = True
    reprepare_tol: float = 0.0
    time_budget: float | None = None
    deadline: float = 0.8
    deadline_clock: str = "flops"
    flop_rate: float = FLOP_RATE
    codegen: bool = True
    ipopt_options: dict | None = None

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ParameterError(f"solver={self.solver!r}; valid: {', '.join(SOLVERS)}")
        tb = self.time_budget
        if tb is not None and not (np.isfinite(tb) and tb >= 0):
            raise ParameterError(f"time_budget={tb!r} s out of range; valid None or [0, inf)")
        dl = self.deadline
        if not (isinstance(dl, (int, float, np.integer, np.floating)) and not isinstance(dl, bool)
                and np.isfinite(dl) and 0 <= dl <= 10):
            raise ParameterError(f"deadline={dl!r} of the sample time out of range; valid [0, 10]")
        _set(self, "deadline", float(dl))
        if self.deadline_clock is None or self.deadline_clock is False:  # a settings string's "off" / "none"
            _set(self, "deadline_clock", "off")
        if self.deadline_clock not in DEADLINE_CLOCKS:
            raise ParameterError(f"deadline_clock={self.deadline_clock!r}; valid: {', '.join(DEADLINE_CLOCKS)}")
        fr = self.flop_rate
        if not (isinstance(fr, (int, float, np.integer, np.floating)) and not isinstance(fr, bool)
                and np.isfinite(fr) and fr > 0):
            raise ParameterError(f"flop_rate={fr!r} flop/s out of range; valid (0, inf)")
        _set(self, "flop_rate", float(fr))
        _set(self, "split", bool(self.split))
        _set(self, "fast_path", bool(self.fast_path))
        if not (np.isfinite(self.reprepare_tol) and self.reprepare_tol >= 0):
            raise ParameterError(f"reprepare_tol={self.reprepare_tol!r} out of range; valid [0, inf)")
        _set(self, "reprepare_tol", float(self.reprepare_tol))


# constructor keyword -> its settings class (the NMPC controllers' ocp=, qp=, runtime=)
SETTINGS_GROUPS = {"ocp": OCPSettings, "qp": QPSettings, "runtime": RuntimeSettings}


def settings_group(name: str) -> str | None:
    """The constructor keyword (``"ocp"``, ``"qp"``, ``"runtime"``) whose settings have field ``name``, else None.

    >>> settings_group("qp_corrections"), settings_group("stand")
    ('qp', None)
    """
    for group, cls in SETTINGS_GROUPS.items():
        if name in {f.name for f in dataclasses.fields(cls)}:
            return group
    return None
