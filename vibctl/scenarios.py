"""Scenarios: the strip-presence and event schedules of a run, with field timings.

A :class:`Scenario` maps time to the plant's schedule vector ``p`` (see
:mod:`vibctl.model`) and names the analysis windows.  Times are on the clock of the
field record the scenario reproduces (DESIGN section 3):

* ``steady``: rolling at the set point, excitation on.
* ``bite``: the strip head is bitten by the stand after the pivot (F4 at 1.64 s in
  the F3 record); before it, that stand runs empty and the pivot has no front
  tension. Load ramps in over the head's transit of the roll gap (contact arc /
  entry speed, 8 ms at F4), the looper's tension feedforward over 0.3 s.
* ``tail-out``: the tail leaves the stand before the pivot (F2 at 4.78 s in the F3
  record); the pivot loses its back tension. Stands further upstream are empty.
  The load of the stand the tail leaves ramps out over the tail's transit of its
  roll gap (contact arc / entry speed, 0.105 s at F2) ending at the event, when the
  span loses its tension: a strip end leaves the arc gradually (the tension torques
  act on the roll only through the strip in the arc), and a faster release would
  unwind the spindle violently enough to spin the emptied roll backwards.
* ``impact``: excitation off, a 10 % rolling-force step on the pivot stand at
  0.5 s, then free decay (the damping test).
* ``paper-fig4``: one stand, three 2 s phases: both tensions, no back tension,
  no front tension (the published tension cases).

In a one-stand preset ``bite`` and ``tail-out`` switch the boundary front / back
tension instead.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .params import ParameterError

__all__ = ["Scenario", "SCENARIOS", "get_scenario", "scenario_names", "gap_transit_s"]

SETTLE_S = 0.2  # s: start-up transient excluded from every window
BITE_RAMP_S = 0.010
LOOPER_RAMP_S = 0.3
TAIL_RAMP_S = 0.010


def _ramp(t, t0, width):
    return np.clip((t - t0) / width, 0.0, 1.0)


def gap_transit_s(model, stand: str) -> float:
    """Time a strip end needs to pass the roll gap of ``stand`` (s): contact arc / entry speed.

    Examples
    --------
    >>> from vibctl.model import build_model
    >>> from vibctl.presets import load_preset
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> round(gap_transit_s(m, "F2"), 3), round(gap_transit_s(m, "F4"), 4)
    (0.105, 0.0083)
    """
    s = model.mill.stand(stand)
    w = model.nominal_schedule[model.schedule_index(f"{stand}.omega_ref")] / s.gear_ratio
    v_in = (1.0 + model.slip0[stand]) * s.R * w * s.h / s.H
    return float(model.passes[stand].l_c / v_in)


@dataclass(frozen=True)
class Scenario:
    """A named schedule.  ``event_s`` is the event time on the record clock (None: no event)."""

    name: str
    description: str
    t_start: float
    duration: float
    event_s: float | None = None
    excitation: float = 1.0
    phases: tuple = field(default=())  # ((name, t0, t1), ...) for paper-fig4

    def times(self, dt: float, duration: float | None = None) -> np.ndarray:
        T = self.duration if duration is None else duration
        n = int(round(T / dt))
        return self.t_start + dt * np.arange(n + 1)

    def schedule(self, model, t) -> np.ndarray:
        """Schedule matrix ``(np, len(t))`` for sample times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        P = np.repeat(model.nominal_schedule[:, None], t.size, axis=1)
        P[model.schedule_index("excitation")] = self.excitation
        mill = model.mill
        names = mill.stand_names
        ip = names.index(mill.pivot)
        row = model.schedule_index

        def set_(name, val):
            P[row(name)] = val

        if self.name == "bite":
            te = self.event_s
            if len(names) == 1 or ip == len(names) - 1:
                set_("exit_tension", _ramp(t, te, BITE_RAMP_S))
            else:
                for k in range(ip + 1, len(names)):
                    set_(f"{names[k]}.load", 0.0)
                for g in mill.gap_names[ip:]:
                    set_(f"{g}.present", 0.0)
                    set_(f"{g}.looper_ff", 0.0)
                set_("exit_tension", 0.0)
                set_(f"{names[ip + 1]}.load", _ramp(t, te, gap_transit_s(model, names[ip + 1])))
                g = mill.gap_names[ip]
                set_(f"{g}.present", (t >= te).astype(float))
                set_(f"{g}.looper_ff", _ramp(t, te, LOOPER_RAMP_S))
        elif self.name == "tail-out":
            te = self.event_s
            if len(names) == 1 or ip == 0:
                set_("entry_tension", 1.0 - _ramp(t, te, TAIL_RAMP_S))
            else:
                for k in range(0, ip - 1):
                    set_(f"{names[k]}.load", 0.0)
                for g in mill.gap_names[: ip - 1]:
                    set_(f"{g}.present", 0.0)
                    set_(f"{g}.looper_ff", 0.0)
                if ip - 1 > 0:
                    set_("entry_tension", 0.0)
                # the tail crosses the roll gap during the transit before te (the load and the tension
                # torques it carries ramp out); at te it is out and the span loses its tension
                tr_s = gap_transit_s(model, names[ip - 1])
                set_(f"{names[ip - 1]}.load", 1.0 - _ramp(t, te - tr_s, tr_s))
                g = mill.gap_names[ip - 1]
                set_(f"{g}.present", (t < te).astype(float))
                set_(f"{g}.looper_ff", (t < te).astype(float))
        elif self.name == "impact":
            set_(f"{mill.pivot}.force_factor", 1.0 + 0.1 * (t >= self.event_s))
        elif self.name == "paper-fig4":
            (_, a0, a1), (_, b0, b1), (_, c0, c1) = self.phases
            set_("entry_tension", np.where((t >= b0) & (t < b1), 0.0, 1.0))
            set_("exit_tension", np.where(t >= c0, 0.0, 1.0))
        return P

    def initial_schedule(self, model) -> np.ndarray:
        """Schedule at the first sample: the configuration the run is trimmed in."""
        return self.schedule(model, [self.t_start])[:, 0]

    def windows(self, t_end: float) -> dict[str, tuple[float, float]]:
        """Analysis windows ``name -> (t0, t1)`` in s on the record clock."""
        t0 = self.t_start + SETTLE_S
        w = {"all": (t0, t_end)}
        if self.event_s is not None and t_end > self.event_s:
            half = min(self.event_s - t0, t_end - self.event_s)
            w["before"] = (self.event_s - half, self.event_s)
            w["after"] = (self.event_s, self.event_s + half)
        for name, a, b in self.phases:
            if a < t_end:
                w[name] = (max(a + SETTLE_S, t0), min(b, t_end))
        return w

    def check(self, model) -> None:
        if self.name == "paper-fig4" and len(model.mill.stands) != 1:
            raise ParameterError(
                f"scenario paper-fig4 is the one-stand published study; use preset csp-f3 (got {model.mill.name})"
            )


SCENARIOS = {
    "steady": Scenario("steady", "steady rolling at the set point", t_start=0.0, duration=2.0),
    "bite": Scenario("bite", "head bite of the stand after the pivot (F4 at 1.64 s)", t_start=0.64,
                     duration=2.0, event_s=1.64),
    "tail-out": Scenario("tail-out", "tail leaves the stand before the pivot (F2 at 4.78 s)", t_start=3.78,
                         duration=2.0, event_s=4.78),
    "impact": Scenario("impact", "10 % rolling-force step on the pivot at 0.5 s, free decay, no excitation",
                       t_start=0.0, duration=2.0, event_s=0.5, excitation=0.0),
    "paper-fig4": Scenario("paper-fig4", "one stand: both tensions / no back tension / no front tension",
                           t_start=0.0, duration=6.0,
                           phases=(("both", 0.0, 2.0), ("no_back", 2.0, 4.0), ("no_front", 4.0, 6.0))),
}


def scenario_names() -> tuple[str, ...]:
    return tuple(SCENARIOS)


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ParameterError(f"unknown scenario {name!r}; valid: {', '.join(SCENARIOS)}") from None
