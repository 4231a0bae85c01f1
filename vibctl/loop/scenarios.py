"""Scenarios: the strip-presence and event schedules of a run, with field timings.

A :class:`Scenario` is a list of :class:`Event` s on a clock (``t_start`` to
``t_start + duration``); it maps time to the plant's schedule vector ``p`` (see
:mod:`vibctl.plant.model`) and names the analysis windows.  Event kinds:

* ``bite`` at stand S: the strip head reaches S.  Before the first bite, S and the
  stands after it are empty; S's load ramps in over the head's transit of the roll
  gap (contact arc / entry speed, :func:`gap_transit_s`, 8 ms at F4), the gap before
  S fills and its looper's tension feedforward ramps in over 0.3 s.
  ``stand="exit"``: the head reaches the stand after the mill's last one (its
  front tension ramps in over 10 ms).
* ``tail_out`` at stand S: the tail leaves S.  The stands before S are empty from
  the start (the tail has passed them), the stand the entry tension stands for among
  them: with S the mill's first stand the entry tension is off from the start too (on
  ``csp-f2-f4`` the tail left F1 one span transit before F2: 5.5 m at F2's entry speed
  of 0.71 m/s, about 7.8 s, long before the run starts); S's load ramps out over the tail's transit
  of its roll gap ending at the event (0.105 s at F2: a strip end leaves the arc
  gradually, and a faster release would unwind the spindle violently enough to
  spin the emptied roll backwards), when the gap after S loses its strip.
  ``stand="entry"``: the tail leaves the stand before the mill's first one (its
  back tension ramps out over 10 ms).
* ``load_step`` at stand S: the rolling force steps by the fraction ``size``
  (``0.1``: +10 %).
* ``speed_change``: the speed set point of stand S (default every stand, i.e. the
  mill speed, keeping mass flow) changes by the fraction ``size`` over ``ramp_s``
  (default 0.5 s).
* ``tension``: the boundary tension at ``entry`` / ``exit`` is switched to
  ``size`` (1 on, 0 off) as a step.
* ``strip_break`` in the gap ``stand`` (a gap name, ``"F3-F4"``): the strip parts there; the
  gap holds no strip (``present`` and ``looper_ff`` 0) from the event on while both stands
  keep rolling their pieces: the same as the fault ``break:GAP@T``
  (:mod:`vibctl.loop.faults`; the gap must hold strip at the event).

A stand is named as in the preset (``"F4"``) or relative to the speed pivot
(``"pivot"``, ``"pivot+1"``, ``"pivot-1"``; past either end of the mill these
become ``"exit"`` / ``"entry"``), so one scenario fits every mill.  The shipped
scenarios are instances (times on the clock of the F3 field record, docs/model.md):

* ``steady``: rolling at the set point, excitation on.
* ``bite``: head bite of the stand after the pivot (F4 at 1.64 s in the F3 record).
* ``tail-out``: the tail leaves the stand before the pivot (F2 at 4.78 s; on ``csp-f2-f4``
  F2 rolls without back tension throughout: the tail left F1 before the run starts).
* ``impact``: excitation off, a 10 % rolling-force step on the pivot stand at
  0.5 s, then free decay (the damping test).
* ``paper-fig4``: one stand, three 2 s phases: both tensions, no back tension,
  no front tension (the published tension cases), each case at its own operating point
  (``setup_torque``: under ``none`` the constant motor torque is re-set to each case's steady
  torque; with the first case's torque kept, the later cases' heavier load stalls the open loop's roll).

A scenario may carry an :class:`Injection`: sampled sequences (input name -> values, from a
starting time) that the simulator adds to the controller's command before it is actuated, with
any controller and under ideal and field conditions: an identification experiment
(:mod:`vibctl.identification.experiment`) is steady rolling plus one.

A scenario of one's own comes from :func:`load_scenario` (a JSON or TOML file) or
directly from the classes:

>>> sc = Scenario("my-bite", "F4 bites at 1.2 s", t_start=0.5, duration=1.5,
...               events=(Event("bite", 1.2, stand="F4"),))
>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> sc.describe(build_model(load_preset("csp-f2-f4")))
'head bite at F4 at 1.20 s'
"""
from __future__ import annotations

import dataclasses
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vibctl.plant.params import ParameterError, read_document

__all__ = ["Event", "Injection", "Scenario", "SCENARIOS", "EVENT_KINDS", "get_scenario", "scenario_names", "load_scenario",
           "gap_transit_s", "RunSpanWarning"]

SETTLE_S = 0.2  # s: start-up transient excluded from every window
BITE_RAMP_S = 0.010
LOOPER_RAMP_S = 0.3
TAIL_RAMP_S = 0.010
SPEED_RAMP_S = 0.5

EVENT_KINDS = ("bite", "tail_out", "load_step", "speed_change", "tension", "strip_break")
_KIND_TEXT = {"bite": "head bite at", "tail_out": "tail-out at", "load_step": "rolling-force step at",
              "speed_change": "speed change at", "tension": "boundary tension at", "strip_break": "strip break in"}
_EVENT_NOUN = {"bite": "head bite", "tail_out": "tail-out", "load_step": "rolling-force step",
               "speed_change": "speed change", "tension": "boundary-tension switch", "strip_break": "strip break"}
_STAND_REF = re.compile(r"^pivot([+-]\d+)?$")


class RunSpanWarning(UserWarning):
    """A run cut short (``duration``) before some of its scenario's events: their windows are absent."""


def _is_number(v) -> bool:
    """A real number (not a bool, not text): what a time, size or factor field must be."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _ramp(t, t0, width):
    if width <= 0:
        return (t >= t0).astype(float)
    return np.clip((t - t0) / width, 0.0, 1.0)


def gap_transit_s(model, stand: str) -> float:
    """Time a strip end needs to pass the roll gap of ``stand`` (s): contact arc / entry speed.

    Examples
    --------
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.presets import load_preset
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> round(gap_transit_s(m, "F2"), 3), round(gap_transit_s(m, "F4"), 4)
    (0.105, 0.0083)
    """
    s = model.mill.stand(stand)
    w = model.nominal_schedule[model.schedule_index(f"{stand}.omega_ref")] / s.gear_ratio
    v_in = (1.0 + model.slip0[stand]) * s.R * w * s.h / s.H
    return float(model.passes[stand].l_c / v_in)


@dataclass(frozen=True)
class Event:
    """One event of a scenario.

    Parameters
    ----------
    kind : one of :data:`EVENT_KINDS`.
    t : event time in s on the scenario clock.
    stand : stand name, ``"pivot"``, ``"pivot+N"`` / ``"pivot-N"``, ``"entry"`` or
        ``"exit"`` (default: ``"pivot"``; every stand for ``speed_change``); for ``strip_break``
        the gap's name (``"F3-F4"``, required).
    size : ``load_step``: relative force step (e.g. 0.1); ``speed_change``: relative
        speed change (e.g. -0.05); ``tension``: new boundary tension factor (0 or 1).
    ramp_s : ramp time in s (``speed_change`` only; default 0.5 s).
    """

    kind: str
    t: float
    stand: str | None = None
    size: float | None = None
    ramp_s: float | None = None

    def __post_init__(self):
        if self.kind not in EVENT_KINDS:
            raise ParameterError(f"event kind {self.kind!r}; valid: {', '.join(EVENT_KINDS)}")
        if isinstance(self.t, bool) or not isinstance(self.t, (int, float, np.integer, np.floating)) \
                or not np.isfinite(self.t):
            raise ParameterError(f"{self.kind} event: t={self.t!r} must be a finite time in s")
        if self.stand is not None and not isinstance(self.stand, str):
            raise ParameterError(f"{self.kind} event: stand={self.stand!r} must be a stand name")
        if self.kind in ("load_step", "speed_change", "tension"):
            lo, hi = {"load_step": (-0.9, 2.0), "speed_change": (-0.5, 0.5), "tension": (0.0, 1.0)}[self.kind]
            if not _is_number(self.size) or not np.isfinite(self.size):
                raise ParameterError(f"{self.kind} event at {self.t:g} s: size={self.size!r} must be a number in "
                                     f"[{lo:g}, {hi:g}]")
            if not lo <= float(self.size) <= hi:
                raise ParameterError(f"{self.kind} event: size={self.size!r} out of range; valid [{lo:g}, {hi:g}]")
        elif self.size is not None:
            raise ParameterError(f"{self.kind} event: size is not used (only load_step, speed_change, tension)")
        if self.kind == "strip_break" and self.stand is None:
            raise ParameterError(f"strip_break event at {self.t:g} s: stand must name the gap, e.g. 'F3-F4'")
        if self.kind == "tension" and self.stand not in ("entry", "exit"):
            raise ParameterError(f"tension event: stand must be 'entry' or 'exit', got {self.stand!r}")
        if self.ramp_s is not None and not (_is_number(self.ramp_s) and np.isfinite(self.ramp_s)
                                            and 0 <= self.ramp_s <= 60):
            raise ParameterError(f"{self.kind} event: ramp_s={self.ramp_s!r} must be a number in [0, 60] s")


INJECTION_HOLD_TOL = 1e-6  # of a sample: a run's sample time this close to a sequence sample counts as on it


@dataclass(frozen=True)
class Injection:
    """Sampled sequences added to the controller's command before it is actuated.

    Sample ``j`` of a sequence acts from ``t_start + j * dt`` to ``t_start + (j + 1) * dt`` (held); before
    ``t_start`` and after the last sample it adds nothing.  The simulator adds it to whatever the
    controller commands (``pi``, ``lqr-drive+ekf``, ...), under ideal and field conditions alike; the
    sum is the command sent (the result's ``S.torque_trim``, the record's).

    Parameters
    ----------
    signals : ``{input name: values}`` or ``((input name, values), ...)``; input names of the model
        (``model.input_names``: ``F3.torque_trim`` in N m, ``F3.speed_trim`` in rad/s,
        ``F2-F3.looper_torque`` in N m), values finite, all sequences of one length.
    t_start : time of the first sample on the scenario clock, s.
    dt : the sequences' sample time, s (a whole multiple of the run's sample time, so that no sample
        is skipped).

    Examples
    --------
    >>> inj = Injection({"F3.torque_trim": [5e3, 1e4, -1e4]}, t_start=0.2, dt=1e-3)
    >>> inj.values_at("F3.torque_trim", [0.1, 0.2, 0.2015, 0.2025, 0.203]).tolist()
    [0.0, 5000.0, 10000.0, -10000.0, 0.0]
    """

    signals: tuple
    t_start: float
    dt: float

    def __post_init__(self):
        items = self.signals.items() if isinstance(self.signals, dict) else self.signals
        try:
            items = [(k, v) for k, v in items]
        except (TypeError, ValueError):
            raise ParameterError("injection: signals must be {input name: values}") from None
        if not items:
            raise ParameterError("injection: signals is empty; give at least one {input name: values}")
        out, n = [], None
        for k, v in items:
            if not isinstance(k, str) or not k:
                raise ParameterError(f"injection: input name {k!r} must be a model input name such as F3.torque_trim")
            try:
                a = np.asarray(v, dtype=float).ravel()
            except (TypeError, ValueError):
                raise ParameterError(f"injection {k}: values must be numbers") from None
            if a.size == 0 or not np.all(np.isfinite(a)):
                raise ParameterError(f"injection {k}: values must be a non-empty sequence of finite numbers")
            if n is not None and a.size != n:
                raise ParameterError(f"injection {k}: {a.size} samples; every sequence needs the same length ({n})")
            n = a.size
            out.append((k, tuple(float(x) for x in a)))
        if len({k for k, _ in out}) != len(out):
            raise ParameterError("injection: an input name appears twice")
        object.__setattr__(self, "signals", tuple(out))
        for nm in ("t_start", "dt"):
            v = getattr(self, nm)
            if not _is_number(v) or not np.isfinite(v):
                raise ParameterError(f"injection: {nm}={v!r} must be a finite number of s")
            object.__setattr__(self, nm, float(v))
        if not 0 < self.dt <= 1.0:
            raise ParameterError(f"injection: dt={self.dt!r} s out of range; valid (0, 1] s")

    def __repr__(self) -> str:
        return (f"Injection({', '.join(self.names)}: {self.samples} samples at dt={self.dt:g} s from "
                f"{self.t_start:g} s)")

    @property
    def names(self) -> tuple[str, ...]:
        """The input names."""
        return tuple(k for k, _ in self.signals)

    @property
    def samples(self) -> int:
        """Samples per sequence."""
        return len(self.signals[0][1])

    @property
    def t_end(self) -> float:
        """End of the last sample's hold, s."""
        return self.t_start + self.samples * self.dt

    def sequence(self, name: str) -> np.ndarray:
        """The values of input ``name``."""
        for k, v in self.signals:
            if k == name:
                return np.array(v)
        raise ParameterError(f"injection: no input {name!r}; have {', '.join(self.names)}")

    def values_at(self, name: str, t) -> np.ndarray:
        """What input ``name`` gets at the times ``t`` (s): the held sample, 0 outside the sequence."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        v = self.sequence(name)
        j = np.floor((t - self.t_start) / self.dt + INJECTION_HOLD_TOL).astype(np.int64)
        inside = (j >= 0) & (j < v.size)
        return np.where(inside, v[np.clip(j, 0, v.size - 1)], 0.0)

    def matrix(self, model, t) -> np.ndarray:
        """The injection on every input of ``model`` at the times ``t``: shape ``(model.nu, len(t))``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        U = np.zeros((model.nu, t.size))
        self.check(model)
        for k in self.names:
            U[model.input_index(k)] = self.values_at(k, t)
        return U

    def check(self, model) -> None:
        """Every input name is one of ``model``'s (ParameterError naming the valid ones)."""
        for k in self.names:
            if k not in model.input_names:
                raise ParameterError(f"injection: unknown input {k!r}; valid: {', '.join(model.input_names)}")

    def check_dt(self, dt: float) -> None:
        """The run's sample time ``dt`` (s) divides the sequences' (no sample skipped)."""
        r = self.dt / dt
        if r < 1 - INJECTION_HOLD_TOL or abs(r - round(r)) > INJECTION_HOLD_TOL * max(1.0, r):
            raise ParameterError(f"injection sampled at dt={self.dt:g} s: the run's dt={dt:g} s must divide it "
                                 f"(valid dt: {self.dt:g} s / N)")


def _resolve(model, ref: str | None, kind: str) -> int | None:
    """Stand index of a reference: 0..n-1, -1 for ``entry``, n for ``exit``; None: every stand."""
    names = model.mill.stand_names
    n = len(names)
    if kind == "strip_break":  # a gap, not a stand
        gaps = model.mill.gap_names
        if ref not in gaps:
            raise ParameterError(f"strip_break event: unknown gap {ref!r}; valid: {', '.join(gaps) or 'none'}")
        return None
    if ref is None:
        return None if kind == "speed_change" else names.index(model.mill.pivot)
    if ref == "entry":
        return -1
    if ref == "exit":
        return n
    m = _STAND_REF.match(ref)
    if m:
        k = names.index(model.mill.pivot) + int(m.group(1) or 0)
        return min(max(k, -1), n)
    if ref in names:
        return names.index(ref)
    raise ParameterError(f"{kind} event: unknown stand {ref!r}; valid: {', '.join(names)}, pivot, pivot+N, "
                         "pivot-N, entry, exit")


@dataclass(frozen=True)
class Scenario:
    """A named schedule of events.

    Parameters
    ----------
    name : scenario name (used in reports and ``metrics.json``).
    description : one line for reports (default: generated from the events).
    t_start : first sample time in s on the scenario clock.
    duration : default run length in s.
    events : the :class:`Event` s.
    event_s : time of the event the ``before`` / ``after`` windows straddle
        (default: the first event other than ``tension``; None: no such windows).
    excitation : 1 with the roll-gap / motor / tension excitation on, 0 off.
    phases : ``((name, t0, t1), ...)`` extra analysis windows.
    one_stand : the scenario needs a one-stand preset.
    settle_s : start-up transient in s excluded from every window, in [0, duration)
        (default :data:`SETTLE_S`; 0 for a short timing window around an event).
    injection : an :class:`Injection` added to the controller's command, or None.
    setup_torque : with the speed loops open (controller ``none``), re-set the constant motor torque at
        every change of the strip configuration to the set-up rolling torque of the new one (the
        load-torque feedforward the basic automation switches with its loops closed), so that each
        configuration is run at its own operating point; False (default): the trim's motor torque
        throughout, the open loop as published.  No effect with the speed loops closed (``pi`` and
        the designs built on it carry that feedforward already).

    Events, ``event_s`` and phases lie inside the run (see :meth:`check_span`).
    """

    name: str
    description: str
    t_start: float
    duration: float
    event_s: float | None = None
    excitation: float = 1.0
    phases: tuple = field(default=())
    events: tuple = field(default=())
    one_stand: bool = False
    settle_s: float = SETTLE_S
    injection: Injection | None = None
    setup_torque: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ParameterError(f"scenario name {self.name!r} must be a non-empty string")
        for nm in ("t_start", "duration"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ParameterError(f"scenario {self.name}: {nm}={v!r} must be a finite number of s"
                                     + (" in (0, 600]" if nm == "duration" else ""))
        if not 0 < self.duration <= 600:
            raise ParameterError(f"scenario {self.name}: duration={self.duration!r} s out of range; valid (0, 600] s")
        if not _is_number(self.settle_s) or not (np.isfinite(self.settle_s) and 0 <= self.settle_s < self.duration):
            raise ParameterError(f"scenario {self.name}: settle_s={self.settle_s!r} s out of range; valid "
                                 f"[0, duration={self.duration:g}) s")
        if not (_is_number(self.excitation) and np.isfinite(self.excitation) and 0 <= self.excitation <= 1):
            raise ParameterError(f"scenario {self.name}: excitation={self.excitation!r} must be a number in [0, 1]")
        if self.event_s is not None and not (_is_number(self.event_s) and np.isfinite(self.event_s)):
            raise ParameterError(f"scenario {self.name}: event_s={self.event_s!r} must be a finite time in s "
                                 "(or absent: the first event)")
        if not isinstance(self.description, str):
            raise ParameterError(f"scenario {self.name}: description={self.description!r} must be a string")
        for nm in ("one_stand", "setup_torque"):
            if not isinstance(getattr(self, nm), (bool, np.bool_)):
                raise ParameterError(f"scenario {self.name}: {nm}={getattr(self, nm)!r} must be true or false")
        if self.injection is not None and not isinstance(self.injection, Injection):
            raise TypeError(f"scenario {self.name}: injection must be an Injection or None, "
                            f"got {type(self.injection).__name__}")
        evs = tuple(self.events)
        if not all(isinstance(e, Event) for e in evs):
            raise TypeError(f"scenario {self.name}: events must be Event objects")
        object.__setattr__(self, "events", tuple(sorted(evs, key=lambda e: e.t)))
        if self.event_s is None:
            main = [e.t for e in self.events if e.kind != "tension"]
            if main:
                object.__setattr__(self, "event_s", float(main[0]))

    def times(self, dt: float, duration: float | None = None) -> np.ndarray:
        """Sample times (s) from ``t_start`` over ``duration`` (default the scenario's)."""
        T = self.duration if duration is None else duration
        n = int(round(T / dt))
        return self.t_start + dt * np.arange(n + 1)

    def resolved(self, model) -> list[tuple[Event, int | None]]:
        """The events with their stand index on ``model`` (-1 entry, ``n`` exit, None every stand)."""
        return [(e, _resolve(model, e.stand, e.kind)) for e in self.events]

    def _strip(self, model):
        """Initial head / tail indices and the bite / tail-out times per stand index."""
        n = len(model.mill.stands)
        bites, tails = {}, {}
        for e, k in self.resolved(model):
            if e.kind == "bite":
                if k < 0:
                    raise ParameterError(f"bite event at {e.t:g} s: the head cannot bite 'entry'")
                bites.setdefault(k, e.t)
            elif e.kind == "tail_out":
                if k >= n:
                    raise ParameterError(f"tail_out event at {e.t:g} s: the tail cannot leave 'exit'")
                tails.setdefault(k, e.t)
        head0 = min(bites) - 1 if bites else n
        tail0 = min(tails) - 1 if tails else -2
        for k, tt in tails.items():  # the tail leaves a stand only after the head has reached it
            if k <= head0:
                continue
            tb = min((t for kk, t in bites.items() if kk >= k), default=None)
            if tb is None or tt <= tb:
                where = model.mill.stand_names[k] if 0 <= k < n else "entry"
                after = "never bites it" if tb is None else f"bites it at {tb:g} s"
                raise ParameterError(f"scenario {self.name}: tail_out event at {tt:g} s: the tail leaves {where} "
                                     f"before its head arrives (the head {after}); a tail-out follows the bite")
        return head0, tail0, bites, tails

    def schedule(self, model, t) -> np.ndarray:
        """Schedule matrix ``(np, len(t))`` for sample times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        P = np.repeat(model.nominal_schedule[:, None], t.size, axis=1)
        P[model.schedule_index("excitation")] = self.excitation
        mill = model.mill
        names = mill.stand_names
        n = len(names)
        row = model.schedule_index
        head0, tail0, bites, tails = self._strip(model)
        if bites or tails:
            def first_after(d, k):  # time the head (tail) passes index k: its first event at an index >= k
                ts = [tt for kk, tt in d.items() if kk >= k]
                return min(ts) if ts else None

            for j, s in enumerate(names):
                if j <= head0:
                    lam_in = 1.0
                else:
                    tb = first_after(bites, j)
                    lam_in = 0.0 if tb is None else _ramp(t, tb, gap_transit_s(model, s))
                if j <= tail0:
                    lam_out = 0.0
                else:
                    tt = first_after(tails, j)
                    if tt is None:
                        lam_out = 1.0
                    else:  # the tail crosses the roll gap during the transit before the event
                        tr_s = gap_transit_s(model, s)
                        lam_out = 1.0 - _ramp(t, tt - tr_s, tr_s)
                if not (np.isscalar(lam_in) and lam_in == 1.0 and np.isscalar(lam_out) and lam_out == 1.0):
                    P[row(f"{s}.load")] = lam_in * lam_out
            head = np.full(t.size, head0)
            for k, tb in bites.items():
                head = np.where(t >= tb, np.maximum(head, k), head)
            tail = np.full(t.size, tail0)
            for k, tt in tails.items():
                tail = np.where(t >= tt, np.maximum(tail, k), tail)
            for j, g in enumerate(mill.gap_names):
                present = ((head >= j + 1) & (tail < j)).astype(float)
                if head0 >= j + 1 and tail0 < j and not tails:
                    continue  # present throughout: nominal
                P[row(f"{g}.present")] = present
                if head0 >= j + 1:
                    P[row(f"{g}.looper_ff")] = present
                else:
                    tf = first_after(bites, j + 1)
                    P[row(f"{g}.looper_ff")] = present * (0.0 if tf is None else _ramp(t, tf, LOOPER_RAMP_S))
            if head0 < n:
                P[row("exit_tension")] = _ramp(t, bites[n], BITE_RAMP_S) if n in bites else 0.0
            if tail0 >= -1:  # the tail has passed the stand the entry tension stands for (before S = the first)
                P[row("entry_tension")] = 0.0
            elif -1 in tails:
                P[row("entry_tension")] = 1.0 - _ramp(t, tails[-1], TAIL_RAMP_S)
        for e, k in self.resolved(model):
            if e.kind == "load_step":
                if not 0 <= k < n:
                    raise ParameterError(f"load_step event at {e.t:g} s needs a stand of the mill, got {e.stand!r}")
                P[row(f"{names[k]}.force_factor")] += e.size * (t >= e.t)
            elif e.kind == "speed_change":
                ks = range(n) if k is None else [k]
                ramp = SPEED_RAMP_S if e.ramp_s is None else e.ramp_s
                for kk in ks:
                    if not 0 <= kk < n:
                        raise ParameterError(f"speed_change event at {e.t:g} s needs a stand of the mill")
                    r = row(f"{names[kk]}.omega_ref")
                    P[r] = P[r] * (1.0 + e.size * _ramp(t, e.t, ramp))
            elif e.kind == "tension":
                r = row("entry_tension" if e.stand == "entry" else "exit_tension")
                P[r] = np.where(t >= e.t, float(e.size), P[r])
        breaks = [e for e in self.events if e.kind == "strip_break"]  # last: a break cuts what the ends set up
        if breaks:
            plain = dataclasses.replace(self, events=tuple(e for e in self.events if e.kind != "strip_break"))
        for e in breaks:
            ip = row(f"{e.stand}.present")
            earlier = any(b.stand == e.stand and b.t < e.t for b in breaks)
            if earlier or plain.schedule(model, [e.t])[ip, 0] < 0.5:
                raise ParameterError(f"strip_break event at {e.t:g} s: gap {e.stand} holds no strip then "
                                     "(a break needs strip in the gap: both stands rolling it)")
            after = t >= e.t - 1e-9 * max(1.0, abs(e.t))
            for r in (ip, row(f"{e.stand}.looper_ff")):
                P[r] = np.where(after, 0.0, P[r])
        return P

    def initial_schedule(self, model) -> np.ndarray:
        """Schedule at the first sample: the configuration the run is trimmed in."""
        return self.schedule(model, [self.t_start])[:, 0]

    def windows(self, t_end: float) -> dict[str, tuple[float, float]]:
        """Analysis windows ``name -> (t0, t1)`` in s on the scenario clock."""
        t0 = self.t_start + self.settle_s
        w = {"all": (t0, t_end)}
        if self.event_s is not None and t_end > self.event_s:
            half = min(self.event_s - t0, t_end - self.event_s)
            w["before"] = (self.event_s - half, self.event_s)
            w["after"] = (self.event_s, self.event_s + half)
        for name, a, b in self.phases:
            if max(a + self.settle_s, t0) < min(b, t_end):
                w[name] = (max(a + self.settle_s, t0), min(b, t_end))
        return w

    def _event_text(self, t: float) -> str:
        kinds = [e.kind for e in self.events if e.t == t]
        return f"{_EVENT_NOUN[kinds[0]]} at {t:.2f} s" if kinds else f"event at event_s={t:.2f} s"

    def absent_windows(self, t_end: float) -> dict[str, str]:
        """Windows a run ending at ``t_end`` (s) does not reach: ``name -> reason`` (one line).

        >>> get_scenario("tail-out").absent_windows(4.08)["after"]
        'the run ends at 4.08 s, before the tail-out at 4.78 s'
        """
        out = {}
        if self.event_s is not None and t_end <= self.event_s:
            out["before"] = out["after"] = f"the run ends at {t_end:.2f} s, before the {self._event_text(self.event_s)}"
        t0 = self.t_start + self.settle_s
        for name, a, b in self.phases:
            if not max(a + self.settle_s, t0) < min(b, t_end):
                out[name] = f"the run ends at {t_end:.2f} s, before phase {name} ({a:.2f} .. {b:.2f} s)"
        return out

    def check_span(self, dt: float, duration: float | None = None) -> list[str]:
        """Check the events, ``event_s`` and phases against the run ``t_start .. t_start + duration``.

        Every event lies after the settle time and before the end of the scenario
        (``t_start + settle_s < t < t_start + self.duration``), so does ``event_s``; a phase
        ``(name, t0, t1)`` has ``t0 < t1`` inside the run; the clock advances by ``dt`` at
        ``t_start``.  A problem is one :class:`~vibctl.plant.params.ParameterError` naming the
        event and the run's span.  A ``duration`` shorter than the scenario's that ends the run
        before some events is no error: one :class:`RunSpanWarning` names them (their windows
        are absent from the metrics, :meth:`absent_windows`).

        Returns
        -------
        list of str
            The warnings' texts (empty for a run that reaches every event).
        """
        t0 = float(self.t_start)
        t1 = t0 + float(self.duration)
        run = f"the run {t0:g} .. {t1:g} s of scenario {self.name}"
        T = float(self.duration if duration is None else duration)
        eps = np.finfo(float).eps
        if not (t0 + dt > t0 and np.spacing(max(abs(t0), abs(t0 + T))) <= 1e-6 * dt):
            lim = 1e-6 * dt / eps / 2
            raise ParameterError(f"scenario {self.name}: t_start={t0:g} s: the clock does not advance by dt={dt:g} s "
                                 f"there; valid |t_start| <= {lim:.3g} s")
        lo = t0 + float(self.settle_s)
        valid = f"valid event times ({lo:g}, {t1:g}) s"
        for e in self.events:
            what = f"{e.kind} event at {e.t:g} s"
            if e.t < t0:
                raise ParameterError(f"{what} is before the start of {run}; {valid}")
            if e.t == t0:
                raise ParameterError(f"{what} is at the start of {run} (the run is trimmed in it); {valid}")
            if e.t <= lo:
                raise ParameterError(f"{what} is inside the settle time ({self.settle_s:g} s) of {run}; {valid}")
            if e.t >= t1:
                raise ParameterError(f"{what} is after the end of {run}; {valid}")
        if self.event_s is not None and not lo < self.event_s < t1:
            raise ParameterError(f"event_s={self.event_s:g} s is outside {run} (after its settle time); "
                                 f"valid ({lo:g}, {t1:g}) s")
        for name, a, b in self.phases:
            if not a < b:
                raise ParameterError(f"phase {name} [{a:g}, {b:g}] s of scenario {self.name} ends before it starts; "
                                     f"valid: t0 < t1 inside {t0:g} .. {t1:g} s")
            if a < t0 or b > t1 + 1e-9 * max(1.0, abs(t1)):
                raise ParameterError(f"phase {name} [{a:g}, {b:g}] s is outside {run}; valid inside {t0:g} .. {t1:g} s")
        if self.injection is not None:
            self.injection.check_dt(dt)
            if not t0 <= self.injection.t_start < t1:
                raise ParameterError(f"injection starting at {self.injection.t_start:g} s is outside {run}; "
                                     f"valid [{t0:g}, {t1:g}) s")
        t_run = t0 + T
        late = [e for e in self.events if e.t >= t_run]
        if not late:
            return []
        absent = self.absent_windows(t_run)
        more = f" and {len(late) - 1} later event(s)" if len(late) > 1 else ""
        text = (f"scenario {self.name}: the run ends at {t_run:.2f} s, before the {_EVENT_NOUN[late[0].kind]} at "
                f"{late[0].t:.2f} s{more}"
                + (f" (windows {', '.join(absent)} absent)" if absent else ""))
        warnings.warn(text, RunSpanWarning, stacklevel=5)
        return [text]

    def check(self, model) -> None:
        """Raise :class:`~vibctl.plant.params.ParameterError` if the scenario does not fit ``model``."""
        if self.one_stand and len(model.mill.stands) != 1:
            raise ParameterError(
                f"scenario {self.name} is a one-stand study; use a one-stand preset such as csp-f3 "
                f"(got {model.mill.name})")
        self._strip(model)
        self.schedule(model, [self.t_start])
        if self.injection is not None:
            self.injection.check(model)

    def event_labels(self, model) -> list[tuple[float, str]]:
        """``(t, text)`` of every event with the mill's own stand names, e.g. ``(4.78, "tail-out at F2")``."""
        names = model.mill.stand_names
        out = []
        for e, k in self.resolved(model):
            where = "every stand" if k is None else ("entry" if k < 0 else "exit" if k >= len(names) else names[k])
            if e.kind == "strip_break":
                where = e.stand
            if e.kind == "bite" and k >= len(names):
                where = f"the stand after {names[-1]}"
            if e.kind == "tail_out" and k < 0:
                where = f"the stand before {names[0]}"
            size = "" if e.size is None else (f" ({e.size:+.0%})" if e.kind != "tension" else
                                              (" on" if e.size else " off"))
            out.append((e.t, f"{_KIND_TEXT[e.kind]} {where}{size}"))
        return out

    def describe(self, model) -> str:
        """One line naming the events on ``model``'s stands with their times."""
        labels = self.event_labels(model)
        if not labels:
            return self.description
        return "; ".join(f"{txt} at {tt:.2f} s" for tt, txt in labels)


SCENARIOS = {
    "steady": Scenario("steady", "steady rolling at the set point", t_start=0.0, duration=2.0),
    "bite": Scenario("bite", "head bite of the stand after the pivot", t_start=0.64, duration=2.0,
                     events=(Event("bite", 1.64, stand="pivot+1"),)),
    "tail-out": Scenario("tail-out", "tail leaves the stand before the pivot", t_start=3.78, duration=2.0,
                         events=(Event("tail_out", 4.78, stand="pivot-1"),)),
    "impact": Scenario("impact", "10 % rolling-force step on the pivot, free decay, no excitation",
                       t_start=0.0, duration=2.0, excitation=0.0,
                       events=(Event("load_step", 0.5, stand="pivot", size=0.1),)),
    "paper-fig4": Scenario("paper-fig4", "one stand: both tensions / no back tension / no front tension",
                           t_start=0.0, duration=6.0, one_stand=True, setup_torque=True,
                           phases=(("both", 0.0, 2.0), ("no_back", 2.0, 4.0), ("no_front", 4.0, 6.0)),
                           events=(Event("tension", 2.0, stand="entry", size=0.0),
                                   Event("tension", 4.0, stand="entry", size=1.0),
                                   Event("tension", 4.0, stand="exit", size=0.0))),
}


def scenario_names() -> tuple[str, ...]:
    """The shipped scenario names."""
    return tuple(SCENARIOS)


_SCENARIO_FIELDS = ("name", "description", "t_start", "duration", "event_s", "excitation", "phases", "events",
                    "one_stand", "settle_s", "setup_torque")
_EVENT_FIELDS = ("kind", "t", "stand", "size", "ramp_s")


def load_scenario(path) -> Scenario:
    """Read a scenario file (JSON, or TOML with ``[[events]]`` tables).

    Fields: ``name`` (default the file name), ``description``, ``t_start`` (s),
    ``duration`` (s), ``settle_s`` (s, default 0.2), ``excitation`` (0-1, default 1), ``setup_torque``
    (true/false, default false: see :class:`Scenario`), ``event_s``, ``phases``
    (``[[name, t0, t1], ...]``) and ``events``: a list of ``{"kind", "t", "stand",
    "size", "ramp_s"}`` (see :class:`Event`).  A problem is one
    :class:`~vibctl.plant.params.ParameterError` naming the file and the field.

    Parameters
    ----------
    path : file name (``.json`` or ``.toml``).

    Returns
    -------
    Scenario
    """
    p = Path(path)
    d = read_document(p, "scenario file")
    if not isinstance(d, dict):
        raise ParameterError(f"scenario file {p}: expected an object with fields {', '.join(_SCENARIO_FIELDS)}")
    for k in d:
        if k not in _SCENARIO_FIELDS:
            raise ParameterError(f"scenario file {p}: unknown field {k!r}; valid: {', '.join(_SCENARIO_FIELDS)}")
    events = []
    if not isinstance(d.get("events", []), list):
        raise ParameterError(f"scenario file {p}: events={d['events']!r} must be a list of objects with "
                             f"{', '.join(_EVENT_FIELDS)}")
    for i, e in enumerate(d.get("events", [])):
        if not isinstance(e, dict):
            raise ParameterError(f"scenario file {p}: events[{i}] must be an object with {', '.join(_EVENT_FIELDS)}")
        for k in e:
            if k not in _EVENT_FIELDS:
                raise ParameterError(f"scenario file {p}: events[{i}].{k}: unknown field; valid: "
                                     f"{', '.join(_EVENT_FIELDS)}")
        try:
            events.append(Event(**e))
        except (ParameterError, TypeError, ValueError) as err:
            raise ParameterError(f"scenario file {p}: events[{i}]: {err}") from None
    kw = {k: v for k, v in d.items() if k != "events"}
    kw.setdefault("name", p.stem)
    kw.setdefault("description", "")
    for req in ("t_start", "duration"):
        if req not in kw:
            raise ParameterError(f"scenario file {p}: missing field {req!r} (s)")
    if "phases" in kw:
        try:
            kw["phases"] = tuple((str(a), float(b), float(c)) for a, b, c in kw["phases"])
        except (TypeError, ValueError):
            raise ParameterError(f"scenario file {p}: phases must be [[name, t0, t1], ...]") from None
    try:
        return Scenario(events=tuple(events), **kw)
    except (ParameterError, TypeError) as err:
        raise ParameterError(f"scenario file {p}: {err}") from None


def get_scenario(name) -> Scenario:
    """A shipped scenario by name, a :class:`Scenario` itself, or a scenario file (``.json`` / ``.toml``).

    Examples
    --------
    >>> get_scenario("tail-out").events
    (Event(kind='tail_out', t=4.78, stand='pivot-1', size=None, ramp_s=None),)
    """
    if isinstance(name, Scenario):
        return name
    if not isinstance(name, (str, Path)):
        raise TypeError(f"scenario must be a name, a file or a Scenario, got {type(name).__name__}")
    if str(name) in SCENARIOS:
        return SCENARIOS[str(name)]
    if Path(name).suffix.lower() in (".json", ".toml") or Path(name).exists():
        return load_scenario(name)
    raise ParameterError(f"unknown scenario {str(name)!r}; valid: {', '.join(SCENARIOS)} or a scenario file "
                         "(.json/.toml)")
