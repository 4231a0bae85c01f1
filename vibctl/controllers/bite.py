"""Head-bite feedforward: head-end tracking predicts a stand's bite, a torque pulse meets it.

A stand that is empty at the start is waiting for a strip head. The head was seen biting the
upstream stand (:attr:`~vibctl.loop.contracts.Observation.events`: ``head_track``, the upstream
load cell's detection or its hot-metal detector's before the run; or, for a head that bites the
upstream stand during the run, the event detection's ``bite`` there, its first source); from there
:class:`HeadTracker` follows it through the upstream roll gap (its set-up transit time) and over
the span at the upstream stand's exit speed ``(1 + f) R omega / i`` (the design model's forward
slip ``f``, roll radius ``R``, gear ratio ``i``) from the motor speed ``omega``: the basic
automation's speed reference (``speed="reference"``, the default) or the motor-speed reading
(``"measured"``; before the first reading the first reading's speed: the mill ran steady), and
predicts the bite when the head has covered the span less the biting stand's contact arc
(:func:`~vibctl.loop.events.head_flight_s`'s geometry).  Its error: the detection's (load cell: a
sample and the noise; hot-metal detector: the drawn lag's distance from the nominal, -5..+10 ms
under field conditions) plus the speed's.  The plant's bite is the scenario's: its head flies at
the trim speed whatever the upstream stand does, so the measured speed errs by a design's own
speed offset there (``lqr-drive+ekf`` runs F3 0.5 % below its reference before the bite: +5 ms),
while a real head would follow it (docs/field-conditions.md, "Head-bite feedforward").

:class:`BiteFeedforward` composes a design with the feedforward: the design's command plus, on the
biting stand's torque trim, the impact-drop pulse of ``benchmarks/bench_bite_bound.py``'s optimum
(the linear programme's best command pre-loads the motor before the head arrives and brakes it
through the impact): ``+A`` for ``on_s`` from ``lead_s`` before the predicted bite (as it acts:
the computation delay of the context allowed for), then ``-A``
for ``brake_s``, with ``A = min(gain * T_L, T_M_max)``, ``T_L`` the biting stand's load torque
in the design model's rolling-force model at its set-up pass (every stand loaded).  The prediction
is frozen when the pulse starts; a bite detected before it (a late prediction) cancels the pulse.
The design itself is unchanged (its estimator sees the pulse in the command that acted).

Examples
--------
>>> s = BiteSettings(on=True)
>>> s.lead_s, s.on_s, s.brake_s
(0.011, 0.008, 0.018)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vibctl.loop.events import BITE_FRACTION, bite_forces, setup_forces
from vibctl.loop.scenarios import gap_transit_s
from vibctl.plant.params import ParameterError
from vibctl.plant.trim import trim

__all__ = ["BiteSettings", "HeadTracker", "BiteFeedforward", "bite_pulse", "predicted_load_torque"]

SOURCES = ("load_cell", "hmd")
SPEEDS = ("measured", "reference")


@dataclass(frozen=True)
class BiteSettings:
    """The head-bite feedforward of a drive-side design.

    Parameters
    ----------
    on : bool
        Add the feedforward (default off here; on by default for the registry's
        ``lqr-drive+ekf``, ``lqr-combined+ekf`` and ``nmpc-drive+ekf``).
    lead_s : float
        The pulse starts this long before the predicted bite, s, in (0, 0.05].
    on_s : float
        Length of the pre-loading pulse, s, in (0, 0.05].
    brake_s : float
        Length of the braking pulse after it, s, in [0, 0.05].
    gain : float
        Pulse amplitude over the predicted load torque, in [0, 10] (capped at the drive's limit).
    source : str
        Where the tracking starts: ``"load_cell"`` (the upstream stand's roll-force load cell) or
        ``"hmd"`` (its hot-metal detector).
    speed : str
        The upstream stand's speed the head is tracked with: ``"measured"`` (its motor-speed reading)
        or ``"reference"`` (the basic automation's speed reference in the schedule).
    shift_s : float
        Added to the predicted bite time, s, in [-0.02, 0.02] (a sensitivity study: 0 in use).
    """

    on: bool = False
    lead_s: float = 0.011
    on_s: float = 0.008
    brake_s: float = 0.018
    gain: float = 5.0
    source: str = "load_cell"
    speed: str = "reference"
    shift_s: float = 0.0

    def __post_init__(self):
        for n, lo, hi, lo_open in (("lead_s", 0.0, 0.05, True), ("on_s", 0.0, 0.05, True),
                                   ("brake_s", 0.0, 0.05, False), ("gain", 0.0, 10.0, False),
                                   ("shift_s", -0.02, 0.02, False)):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not ((lo < v) if lo_open else (lo <= v)) or v > hi:
                raise ParameterError(f"bite.{n}={v!r} out of range; valid {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        if self.source not in SOURCES:
            raise ParameterError(f"bite.source={self.source!r}; valid: {', '.join(SOURCES)}")
        if self.speed not in SPEEDS:
            raise ParameterError(f"bite.speed={self.speed!r}; valid: {', '.join(SPEEDS)}")
        if not isinstance(self.on, bool):
            raise ParameterError(f"bite.on={self.on!r}; valid: true or false")


def bite_pulse(t: float, t_bite: float, lead_s: float, on_s: float, brake_s: float, amp: float) -> float:
    """The impact-drop pulse at time ``t`` (s): ``+amp`` for ``on_s`` from ``lead_s`` before ``t_bite``,
    then ``-amp`` for ``brake_s`` (N m as ``amp``)."""
    t0 = t_bite - lead_s
    if t0 <= t < t0 + on_s:
        return amp
    if t0 + on_s <= t < t0 + on_s + brake_s:
        return -amp
    return 0.0


def predicted_load_torque(model, stand: str) -> float:
    """``stand``'s load torque (N m) in the design model's rolling-force model at its set-up pass
    (the trim with every stand loaded)."""
    key = ("bite_load_torque", stand)
    if key not in model.cache:
        model.cache[key] = abs(float(trim(model).output(f"{stand}.load_torque")))
    return model.cache[key]


class HeadTracker:
    """Predicted bite time of a head flying to ``stand`` (see the module docstring).

    Parameters
    ----------
    model : the design model.
    stand : the biting stand (it must have a stand before it).
    dt : sample time, s.
    delay_steps : samples by which a reading lags the plant.
    source : ``"load_cell"`` or ``"hmd"``: the detection the tracking starts from.
    speed : ``"measured"`` (the motor-speed reading) or ``"reference"`` (the schedule's speed reference).

    Attributes
    ----------
    t_start : float or None
        Estimated bite at the upstream stand (s), once a ``head_track`` detection was seen.
    distance_m : float
        Span the head covers at the exit speed: ``L`` less ``stand``'s contact arc, m.
    """

    def __init__(self, model, stand: str, dt: float, delay_steps: int = 0, source: str = "load_cell",
                 speed: str = "reference"):
        names = list(model.mill.stand_names)
        k = names.index(stand)
        if k == 0:
            raise ParameterError(f"bite feedforward: {stand} has no stand before it")
        self.up, self.stand = names[k - 1], stand
        s = model.mill.stand(self.up)
        gap = next(g for g in model.mill.gaps if g.upstream == self.up and g.downstream == stand)
        self.v_per_omega = (1.0 + model.slip0[self.up]) * s.R / s.gear_ratio  # m/s per rad/s of the motor
        self.distance_m = float(gap.L - model.passes[stand].l_c)
        self.transit_s = float(gap_transit_s(model, self.up))
        self.dt, self.delay, self.source, self.speed = float(dt), int(delay_steps), source, speed
        self.lam_cross = 0.5  # the load ramp's fraction at the load cell's threshold (set by BiteFeedforward)
        self.i_ref = model.schedule_index(f"{self.up}.omega_ref")
        self.t_start = None
        self._dist = None  # m covered by the reading time of the last reading
        self._t_read = None
        self._v = None

    def update(self, obs, i_speed: int) -> float | None:
        """One sample: the observation ``obs`` and the index of the upstream motor speed in ``obs.y``;
        returns the predicted bite time (s) or None (no head tracked)."""
        if self.t_start is None:
            for e in obs.events:
                if (e["event"] == "head_track" and e.get("stand") == self.stand
                        and e["source"] in (self.source, "schedule")) or \
                        (e["event"] == "bite" and e["signal"] == f"{self.up}.load"):
                    # a head tracked from before the run, or the upstream stand's bite detected in it;
                    # a load cell's crossing back-dated by the part of the ramp before it at the
                    # force of a bite (no strip tension yet), not at the set-up force
                    self.t_start = (e["t"] - self.delay * self.dt - self.lam_cross * self.transit_s
                                    if e["source"] == "load_cell" else float(e["t_est"]))
                    break
            if self.t_start is None:
                return None
        if self.speed == "reference":
            w, t_read = float(obs.p[self.i_ref]), obs.t
        else:
            w = float(obs.y[i_speed]) if i_speed >= 0 else math.nan
            t_read = obs.t - self.delay * self.dt  # the plant time of the reading
        if math.isfinite(w) and w > 0.0:
            v = self.v_per_omega * w
            if self._v is None:  # the mill ran steady before the first reading: the head at its speed
                self._dist = v * (t_read - (self.t_start + self.transit_s))
            else:
                self._dist += 0.5 * (v + self._v) * (t_read - self._t_read)
            self._v, self._t_read = v, t_read
        elif self._v is not None:  # a missing reading: the last speed held
            self._dist += self._v * (t_read - self._t_read)
            self._t_read = t_read
        if self._v is None:
            return None
        ahead = self._dist + self._v * (obs.t - self._t_read)  # m covered by now
        return obs.t + (self.distance_m - ahead) / self._v


class BiteFeedforward:
    """A design composed with the head-bite feedforward (see the module docstring).

    Parameters
    ----------
    design : the controller whose command the pulse is added to (any object of the
        :class:`~vibctl.loop.contracts.Controller` interface; its other attributes are its own).
    settings : :class:`BiteSettings`.

    Attributes
    ----------
    inner : the design composed (its other attributes, ``design`` among them, read through this object).
    predictions : dict
        ``stand -> {"t_pred", "t_start", "amp_Nm", "fired"}`` of the last run (the frozen prediction, s).
    """

    zero_input = False  # it applies a torque trim whatever the design does

    def __init__(self, design, settings: BiteSettings):
        self.inner, self.settings = design, settings
        self.predictions: dict = {}

    def __getattr__(self, name):  # the design's own attributes (speed_loop, stats, gains, ...)
        if name in ("inner", "settings"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def name(self):
        return self.inner.name

    @name.setter
    def name(self, value):
        self.inner.name = value

    def reset(self, ctx) -> None:
        self.inner.reset(ctx)
        m = ctx.model
        self._ctx = ctx
        self._trackers = {}
        self.predictions = {}
        names = list(m.mill.stand_names)
        load = {s: float(ctx.trim.p[m.schedule_index(f"{s}.load")]) for s in names}
        forces = bite_forces(m, ctx.trim.x, ctx.trim.p) if any(load[s] < 0.5 for s in names[1:]) else {}
        for k, s in enumerate(names[1:], start=1):
            if load[s] < 0.5:  # empty: a head may come from the stand before
                tr = HeadTracker(m, s, ctx.dt, ctx.meas_delay_steps, self.settings.source, self.settings.speed)
                # the design model's force of the upstream stand at a bite (no tension) through the
                # detection's threshold: the ramp's fraction at the crossing
                tr.lam_cross = min(1.0, BITE_FRACTION * setup_forces(m)[names.index(tr.up)] / forces[tr.up])
                amp = min(self.settings.gain * predicted_load_torque(m, s), m.mill.stand(s).T_M_max)
                self._trackers[s] = {"tracker": tr, "i_u": m.input_index(f"{s}.torque_trim"),
                                     "i_load": m.schedule_index(f"{s}.load"), "amp": amp, "frozen": None,
                                     "done": False}
                self.predictions[s] = {"t_pred": None, "t_start": None, "amp_Nm": amp, "fired": False}
        self._i_speed = None
        self._t_ahead = ctx.comp_delay_steps * ctx.dt  # a command computed now acts from this much later

    def compiled_sample(self, ctx, estimate: bool = False):
        """The design's compiled sample (:mod:`vibctl.loop.compiled`) where no head is in flight to an
        empty stand (the feedforward then adds nothing); None while one is (the sample runs in Python)."""
        if getattr(self, "_trackers", None) is None:
            self.reset(ctx)
        if self._trackers:
            return None
        own = getattr(self.inner, "compiled_sample", None)
        return own(ctx, estimate=estimate) if callable(own) else None

    def tracked(self) -> tuple:
        """The stands the feedforward waits for since the last :meth:`reset`, each a dict of the
        constants its tracking and pulse run on (the export writes them as tables): ``stand``,
        ``up`` (names), ``i_u`` (the torque trim's input index), ``i_load``, ``i_ref`` (schedule
        indices of the stand's load flag and the upstream speed reference), ``v_per_omega`` (m/s per
        rad/s), ``distance_m``, ``transit_s``, ``lam_cross``, ``delay_steps``, ``dt`` (s), ``amp_Nm``
        and ``t_ahead_s`` (the computation delay, s)."""
        out = []
        for s, d in self._trackers.items():
            tr = d["tracker"]
            out.append({"stand": s, "up": tr.up, "i_u": int(d["i_u"]), "i_load": int(d["i_load"]),
                        "i_ref": int(tr.i_ref), "v_per_omega": float(tr.v_per_omega), "distance_m": tr.distance_m,
                        "transit_s": tr.transit_s, "lam_cross": float(tr.lam_cross), "delay_steps": tr.delay,
                        "dt": tr.dt, "amp_Nm": float(d["amp"]), "t_ahead_s": float(self._t_ahead)})
        return tuple(out)

    def __call__(self, obs):
        u = self.inner(obs)
        if not self._trackers:
            return u
        if self._i_speed is None or self._y_names != obs.y_names:
            names = list(obs.y_names)
            self._y_names = obs.y_names
            self._i_speed = {s: (names.index(f"{d['tracker'].up}.omega_M") if f"{d['tracker'].up}.omega_M" in names
                                 else -1) for s, d in self._trackers.items()}
        st = self.settings
        u = np.array(u, dtype=float)
        for s, d in self._trackers.items():
            if d["done"]:
                continue
            tp = d["frozen"]
            if tp is None:
                if obs.p[d["i_load"]] > 0.0:  # the bite detected before the pulse began: too late
                    d["done"] = True
                    continue
                pred = d["tracker"].update(obs, self._i_speed[s])
                if pred is None:
                    continue
                pred += st.shift_s
                self.predictions[s].update(t_pred=pred, t_start=d["tracker"].t_start)
                if obs.t + self._t_ahead < pred - st.lead_s - 1e-9:
                    continue
                d["frozen"] = tp = pred
                self.predictions[s]["fired"] = True
            t_act = obs.t + self._t_ahead
            if t_act >= tp - st.lead_s + st.on_s + st.brake_s:
                d["done"] = True
                continue
            u[d["i_u"]] += bite_pulse(t_act, tp, st.lead_s, st.on_s, st.brake_s, d["amp"])
        return u
