"""``nmpc-tension`` (:class:`NMPCTension`): NMPC of the looper torques and the neighbours' trims on the whole mill.

The design's prediction model (:func:`~.prediction.tension_prediction_model`), its known
disturbances (the tail brake's torques) and the neighbours' torque trims released while a
strip end passes (:mod:`vibctl.controllers.tail`); the per-sample loop is
:class:`~.base.NMPCBase`'s.
"""
from __future__ import annotations

import math

import numpy as np

from vibctl.controllers.lqr_design import input_limits, tension_inputs
from vibctl.controllers.nmpc.base import NMPCBase
from vibctl.controllers.nmpc.prediction import tension_prediction_model, tooth_line_frequencies
from vibctl.controllers.nmpc.settings import OCPSettings, RuntimeSettings
from vibctl.controllers.tail import NeighbourEnds, TailBrake

__all__ = ["NMPCTension"]


class NMPCTension(NMPCBase):
    """``nmpc-tension``: NMPC of the looper torques, the neighbours' speed trims (and torques) on the whole mill.

    The prediction model (:func:`tension_prediction_model`) is the full nonlinear
    multi-stand plant (excitation off) with the pivot stand's torsional motion, the
    tensions and looper angles in the cost and the tension band and looper range as
    soft constraints.  The pivot's own motor is not used.

    Parameters
    ----------
    inputs : plant inputs used (default: looper torques and the pivot's neighbours' speed trims).
    neighbour_torque : also the pivot's neighbours' motor-torque trims (within their drives'
        headroom at the trim) and their shaft torques in the cost (see
        :func:`tension_prediction_model`).
    tension_band, looper_range, looper_max, speed_trim_max : see :func:`tension_prediction_model`.
    hold : plant states (names or kinds) held at their measured values over the horizon: a
        reduced-order prediction model (see :func:`tension_prediction_model`); default none.
    tail_brake, tail_until : with ``neighbour_torque``: release the neighbours' torque trims while
        a strip end passes their roll gaps and brake a neighbour the tail leaves by ``tail_brake``
        times its set-up load torque until its detected load is down to ``tail_until``, eased as its
        measured motor speed falls to ``tail_floor`` of its set-up speed (0: no speed guard)
        (:class:`~vibctl.controllers.tail.TailBrake`); ``tail_brake=None`` (default): neither.
    tooth_lines : predict the pivot's tooth lines (:func:`tooth_line_frequencies`) with an
        internal model started from the estimated load torque (``lines`` of
        :func:`tension_prediction_model`; the :class:`LineObserver` with ``line_lead`` and
        ``slow_sigma`` of the OCP settings); default ``False``: the estimated disturbance is
        held over the horizon.  Without a disturbance estimate (no estimator) the line states
        stay zero.
    lines : angular frequencies (rad/s) of that internal model instead of the pivot's tooth
        lines (with ``tooth_lines``; e.g. one of them only).
    ocp : :class:`~.settings.OCPSettings`, default ``OCPSettings(horizon=10)``: horizon 10 shooting
        intervals (the LQR terminal cost carries the tail; on the nonlinear runs 10 damped better
        than 20 and costs half); pass ``horizon`` with any other OCP setting.
    runtime : :class:`~.settings.RuntimeSettings`, default ``RuntimeSettings(deadline_clock="off")``:
        no per-sample budget (the whole-mill model's preparation alone is above the default
        operation budget: 2.6 million operations per sample on csp-f2-f4 against 1.6 million).
    **kw : other parameters as :class:`NMPCDrive`.

    Examples
    --------
    >>> NMPCTension().name
    'nmpc-tension'
    """

    name = "nmpc-tension"

    def __init__(self, *, inputs=None, tension_band: float = 0.15,
                 looper_range: float = math.radians(10.0), looper_max: float | None = None,
                 speed_trim_max: float = 0.02, hold=(), neighbour_torque: bool = False,
                 tail_brake: float | None = None, tail_until: float = 0.5, tail_floor: float = 0.0,
                 tooth_lines: bool = False, lines=None, ocp: OCPSettings = OCPSettings(horizon=10),
                 runtime: RuntimeSettings = RuntimeSettings(deadline_clock="off"), **kw):
        super().__init__(ocp=ocp, runtime=runtime, **kw)
        self.neighbour_torque = bool(neighbour_torque)
        self.tail = None if tail_brake is None else TailBrake(tail_brake, tail_until, tail_floor)
        self.tooth_lines = bool(tooth_lines)
        self.lines = None if lines is None else tuple(float(x) for x in lines)
        self.inputs, self.tension_band, self.looper_range = inputs, tension_band, looper_range
        self.looper_max, self.speed_trim_max = looper_max, speed_trim_max
        self.hold = (hold,) if isinstance(hold, str) else tuple(hold or ())

    def _prediction_model(self, model, trim):
        torque_max = None
        if self.neighbour_torque:  # the neighbours' drives: their symmetric headroom at this run's trim
            names = tension_inputs(model, loopers=False, speed_trims=False, neighbour_torque=True)
            lo, hi = input_limits(model, trim, names)
            torque_max = {n: float(min(-a, b)) for n, a, b in zip(names, lo, hi)}
        lines = ((tooth_line_frequencies(model, model.mill.pivot) if self.lines is None else self.lines)
                 if self.tooth_lines else ())
        known = () if (self.tail is None or not self.neighbour_torque) else tuple(torque_max)
        return tension_prediction_model(model, self.inputs, self.ocp_settings.weights, self.tension_band,
                                        self.looper_range, self.looper_max, self.speed_trim_max, hold=self.hold,
                                        neighbour_torque=self.neighbour_torque, torque_max=torque_max, lines=lines,
                                        known=known)

    def _disturbance(self, obs):
        d = None if obs.d is None else np.asarray(obs.d, float).ravel()
        nk = self.pm.n_d - len(self._ctx.model.stands)  # the tail brake's torques, known over the horizon
        if nk <= 0:
            return d
        brake = self._ends_now[1] if self._ends is not None and self._ends_now is not None else np.zeros(nk)
        return np.concatenate([np.zeros(self.pm.n_d - nk) if d is None else d, brake])

    def reset(self, ctx) -> None:
        self._ends = self._ends_now = None
        super().reset(ctx)
        if self.tail is not None and self.neighbour_torque:
            names = [n for n in self.pm.u_names if n.endswith(".torque_trim")]
            known = tension_inputs(ctx.model, loopers=False, speed_trims=False, neighbour_torque=True)
            if tuple(names) != tuple(known):  # pragma: no cover - the prediction's known torques, in its order
                raise RuntimeError(f"internal error: torque trims {names} against the known torques {known}")
            self._ends = NeighbourEnds(ctx.model, ctx.trim, names, self.tail)
            self._ends_rows = np.array([self.pm.u_names.index(n) for n in names], dtype=int)
            self._ends_plant = np.array([ctx.model.input_index(n) for n in names], dtype=int)
