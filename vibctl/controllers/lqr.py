"""The LQR controllers that run the designs of :mod:`vibctl.controllers.lqr_design` in the loop.

Three controllers share one run-time machinery (designed at :meth:`reset` from
the linearization at ``ctx.trim``, ZOH at ``ctx.dt``, by the design functions):

* :class:`LQRDrive` (``lqr-drive``): the stands' motor-torque trims;
* :class:`LQRTension` (``lqr-tension``): looper torques and the speed trims of
  the stands next to the target stand (not the target stand's own drive);
* :class:`LQRCombined` (``lqr-combined``): both sets of inputs.

The speed PI loops stay closed (they are part of the plant, so the design
model contains their integrators and the torque lag).  The controller acts on
the deviation of the state from a slowly moving reference (the trim of the
current strip configuration, approached smoothly after a change; or a washout
of the state); it saturates its trims to the actuator limits with anti-windup;
it redesigns its gain when the strip-presence configuration changes (gain
scheduling).

Disturbance rejection, two options measured in ``docs/tension-channel.md``:

* feedforward of ``obs.d`` (estimated extra load torque per stand, N m,
  positive = braking): an observer of the spindle-tooth lines
  ``(z_a +- 1) omega_r`` extracts them from ``d`` and the feedforward gain
  of the design cancels their effect;
* an internal model (``internal_model=True``): resonant states at the tooth
  lines driven by the target stand's shaft-torque deviation are added to the
  design model, so the LQR puts zeros of the loop at those lines (best under
  steady tooth forcing; its lightly damped controller modes ring in a free
  decay, so it is off by default).

One sample of the controllers is a CasADi function
(:class:`~vibctl.controllers.lqr_program.LQRSampleProgram`, re-exported here) that the per-sample
loop and the compiled loop both evaluate.

The design functions (:func:`~vibctl.controllers.lqr_design.dlqr`,
:func:`~vibctl.controllers.lqr_design.design_drive`, ...) and the closed-loop analysis
(:func:`~vibctl.controllers.lqr_closed_loop.closed_loop_modes`, ...,
:func:`~vibctl.controllers.lqr_closed_loop.tune_for_damping`) are re-exported here.

Examples
--------
>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> from vibctl.plant.trim import trim
>>> m = build_model(load_preset("csp-f3")); tr = trim(m)
>>> ms = closed_loop_modes(LQRDrive(), m, tr, 1e-3, band_hz=(5, 60))
>>> bool(max(ms, key=lambda x: x.twist_participation["F3"]).zeta > 0.5)
True
"""
from __future__ import annotations

import copy
import dataclasses
import math
import weakref

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.plant.trim import Trim, TrimError, trim as solve_trim
from vibctl.controllers import design_cache, lqr_closed_loop, lqr_design
from vibctl.controllers.tail import NeighbourEnds, TailBrake
from vibctl.controllers.lqr_design import *  # noqa: F401,F403  (the design functions, re-exported)
from vibctl.controllers.lqr_closed_loop import *  # noqa: F401,F403  (the closed-loop analysis, re-exported)
from vibctl.controllers.lqr_design import (FEEDFORWARD_MODES, LQRDesign, LQRWeights, check_limits, design_combined, design_drive,
                         design_tension, front_tension_offset)
from vibctl.controllers.lqr_program import LQRSampleLaw, LQRSampleProgram

__all__ = list(lqr_design.__all__) + list(lqr_closed_loop.__all__) + [
    "LQRController", "LQRDrive", "LQRTension", "LQRCombined", "TrueDisturbance", "LQRExportDescription", "DriveLimit",
    "flag_indices", "LQRSampleProgram"]


# --------------------------------------------------------------------------
# controllers
# --------------------------------------------------------------------------
_FLAG_SCHEDULE = ("load", "present", "entry_tension", "exit_tension")
REFERENCES = ("trim", "washout")
SCHEDULE_DEBOUNCE = 2  # samples a new strip configuration must persist before the gain switches
# the drive's torque limit seen in its readings (field conditions, DriveLimit): a stand's measured
# motor torque this far (fraction of the design's T_M_max) below its current loop's response to
# the torque reference that acted, on this many samples in a row, is held at a lower limit
LIMIT_MARGIN = 0.1
LIMIT_MARGIN_HELD = 0.02  # the same test once a limit is held (the reading stays at it)
LIMIT_SAMPLES = 3
LIMIT_RELAX_S = 2.0  # s: time constant of the held limit's return to the design's T_M_max


def flag_indices(model) -> np.ndarray:
    """Schedule rows of the strip-presence flags (``load``, ``present``, ``entry_tension``,
    ``exit_tension`` entries): the gain-scheduling key's rows (cached on ``model``)."""
    key = ("lqr_flag_indices",)
    if key not in model.cache:
        model.cache[key] = np.array([i for i, nm in enumerate(model.schedule_names)
                                      if nm.split(".")[-1] in _FLAG_SCHEDULE], dtype=int)
    return model.cache[key]


@dataclasses.dataclass(frozen=True)
class LQRExportDescription:
    """One design's run-time law as :class:`LQRController` runs it (:meth:`LQRController.export_description`).

    Per sample, with ``e`` the state deviation from the reference on the design's states
    (``design.state_index``) and ``c`` the controller states (input filter, integrals, delayed
    command, internal model): ``[v; c+] = M [e; c]``, the command ``v`` saturated to
    ``[design.lo, design.hi]`` and ``c+ += Bc (v_sat - v)`` (anti-windup).  With the basic
    automation's torque in the observation (field conditions) the bounds of ``torque_rows`` are
    narrowed to the drive's limits (:meth:`DriveLimit.bounds`) and their ``input_integrals`` are
    held while the drive does not follow (:meth:`DriveLimit.following`).  Arrays are read-only copies.

    Attributes
    ----------
    design : the :class:`~vibctl.controllers.lqr_design.LQRDesign` (inputs, bounds, feedforward
        observer ``ff_L``, ``ff_H``, ``ff_W``, trim).
    M : the one-product form of the gain law, ``(m + nc, n + nc)`` (SI units of the inputs and states).
    Bc : input column of the controller states, ``(nc, m)``.
    nc : number of controller states.
    Kw : feedforward gain on the tooth-line states predicted ``feedforward_lead`` (plus the
        context's delays) samples ahead, ``(m, nw)``; ``None`` without feedforward.
    delayed_command : the controller states holding the delayed command (a slice of ``c``).
    ref_target : the state reference the controller moves to in this design, ``(nx,)``.
    u_off_target : the input offset held outside the LQR in this design, ``(nu,)``.
    a_ref : per-sample rate of the reference's first-order approach, ``1 - exp(-dt / tau)``.
    torque_rows : positions in ``design.inputs`` of the motor-torque trims, ``(k,)`` int (their drives'
        :class:`DriveLimit` bounds and held integrals act on these rows).
    torque_stands : the stand (index in ``model.stands``) of each of ``torque_rows``.
    input_integrals : the controller states holding the input integrals, one per input (a slice
        of ``c``; empty without ``input_integral_s``).
    """

    design: LQRDesign
    M: np.ndarray
    Bc: np.ndarray
    nc: int
    Kw: np.ndarray | None
    delayed_command: slice
    ref_target: np.ndarray
    u_off_target: np.ndarray
    a_ref: float
    torque_rows: np.ndarray = None
    torque_stands: np.ndarray = None
    input_integrals: slice = None


def _frozen(a) -> np.ndarray:
    """A read-only copy of ``a`` (same values, bit for bit)."""
    out = np.array(a)
    out.setflags(write=False)
    return out

class DriveLimit:
    """The drives' torque limits as their readings show them (field conditions).

    The design knows each stand's torque limit ``T_M_max``; a drive may deliver less (a
    converter derated in the mill).  Per stand, a first-order model of the current loop
    (``tau_T``, rate limit ``dT_M_max``) follows the torque reference that acted (the basic
    automation's plus the controller's own torque trim, clipped to ``+-T_M_max``), aligned with
    the readings' delay.  When a positive motor-torque reading stays ``LIMIT_MARGIN * T_M_max``
    below that response (a negative one above it, for the lower limit) on ``LIMIT_SAMPLES``
    samples in a row, the drive is at a limit of its own: the limit is held at the reading,
    tightened by later readings ``LIMIT_MARGIN_HELD * T_M_max`` short of the response, and
    relaxes back to ``T_M_max`` with time constant ``LIMIT_RELAX_S`` (a reading beyond the held
    limit moves it out at once).  :meth:`bounds` are the torque-trim bounds that keep the
    drive's reference within the held limits.  Only the controller's own commands and the
    readings are used (docs/output-feedback.md, "A drive at a limit of its own").

    The controller's sample runs this logic as CasADi (:class:`LQRSampleProgram`, on both loops);
    :meth:`update` is the same logic in numpy, and the object holds its state between samples.
    """

    def __init__(self, model, dt: float, delay: int, y_names):
        st = [model.mill.stand(s) for s in model.stands]
        names = list(y_names)
        self.iy = np.array([names.index(f"{s}.motor_torque") for s in model.stands])
        self.iu = np.array([model.input_index(f"{s}.torque_trim") for s in model.stands])
        self.T_max = np.array([s.T_M_max for s in st])
        self.a = np.array([1.0 - math.exp(-dt / s.tau_T) for s in st])
        self.rate = np.array([s.dT_M_max for s in st]) * dt
        self.margin = LIMIT_MARGIN * self.T_max
        self.margin_held = LIMIT_MARGIN_HELD * self.T_max
        self.relax = 1.0 - math.exp(-dt / LIMIT_RELAX_S)
        self.delay = int(delay)
        self.samples = LIMIT_SAMPLES  # samples in a row short of the response that hold a limit
        self.hi, self.lo = self.T_max.copy(), -self.T_max
        self._neg_T_max, self._neg_rate = -self.T_max, -self.rate  # the clip bounds, per run
        self.n_hi = np.zeros(len(st), dtype=int)
        self.n_lo = np.zeros(len(st), dtype=int)
        self.T_hat = None  # the current loop's response per sample, the newest last
        self.u = [np.zeros(len(st)), np.zeros(len(st))]  # own torque trims returned, the newest last
        self.limited = False
        self.short = False  # whether a stand's reading was short of its response in the last update

    def update(self, y, torque_automation) -> None:
        """One sample's readings ``y`` and the automation's torque reference that acted."""
        T = np.asarray(y, dtype=float)[self.iy]
        if self.T_hat is None:
            if not np.isfinite(T).all():
                return
            self.T_hat = [T.copy() for _ in range(self.delay + 1)]
        # the reference that acted over the last sample: the automation's and the trim returned two samples ago
        R = np.minimum(np.maximum(np.asarray(torque_automation, dtype=float) + self.u[0], self._neg_T_max), self.T_max)
        last = self.T_hat[-1]
        nxt = last + np.minimum(np.maximum(self.a * (R - last), self._neg_rate), self.rate)
        self.T_hat.pop(0)
        self.T_hat.append(np.where(np.isfinite(nxt), nxt, last))
        resp = self.T_hat[0]  # at the readings' time
        margin = self.margin_held if self.limited else self.margin
        # (a missing reading, NaN, compares False: neither)
        hi = (T > 0) & (resp - T > margin)  # short of a positive response: at the upper limit
        lo = (T < 0) & (T - resp > margin)
        self.short = bool((hi | lo).any())
        if self.short:
            self.n_hi = np.where(hi, self.n_hi + 1, 0)
            self.n_lo = np.where(lo, self.n_lo + 1, 0)
        else:  # no stand short of its response: every count starts again
            self.n_hi = np.zeros(self.n_hi.size, dtype=int)
            self.n_lo = np.zeros(self.n_lo.size, dtype=int)
        if self.limited:  # back toward the design's limits; a reading beyond a held limit moves it out
            ok = np.isfinite(T)
            self.hi += self.relax * (self.T_max - self.hi)
            self.lo += self.relax * (-self.T_max - self.lo)
            self.hi = np.where(ok & (T > self.hi), np.minimum(T, self.T_max), self.hi)
            self.lo = np.where(ok & (T < self.lo), np.maximum(T, -self.T_max), self.lo)
        if not self.short:  # a count of LIMIT_SAMPLES needs a stand short this sample
            return
        at_hi, at_lo = self.n_hi >= self.samples, self.n_lo >= self.samples
        if at_hi.any() or at_lo.any():
            self.hi = np.where(at_hi, np.minimum(self.hi, T), self.hi)
            self.lo = np.where(at_lo, np.maximum(self.lo, T), self.lo)
            self.limited = True

    def returned(self, u) -> None:
        """The command the controller returned this sample (full input vector)."""
        self.u = [self.u[1], np.asarray(u, dtype=float)[self.iu]]

    def following(self, stand_index) -> tuple[np.ndarray, np.ndarray]:
        """Per stand of ``stand_index``: whether its readings show the torque short of the current
        loop's response this sample, below a positive response (``above``: it cannot rise) and above
        a negative one (``below``: it cannot fall) by the detection margin -- the first samples of a
        limit the design does not know, before :data:`LIMIT_SAMPLES` of them hold it."""
        return self.n_hi[stand_index] > 0, self.n_lo[stand_index] > 0

    def bounds(self, torque_automation, stand_index):
        """Torque-trim bounds ``(lo, hi)`` of the stands ``stand_index`` that keep the drive's
        reference within the held limits, given the automation's latest torque reference."""
        Ta = np.asarray(torque_automation, dtype=float)[stand_index]
        return self.lo[stand_index] - Ta, self.hi[stand_index] - Ta


def _trim_key(tr: Trim) -> tuple:
    """An exact key of the operating point ``tr`` (as :func:`~vibctl.controllers.design_cache.value_key`: equal
    only for trims a design cannot tell apart), its outputs' numbers as the bytes of one array: a key per
    design, ~10 us instead of ~60 us of a float's ``repr`` per output (a tail-out run makes three)."""
    vals = list(tr.outputs.values())
    if not all(type(v) in (float, np.float64) for v in vals):
        return design_cache.value_key(tr)
    return ("trim", design_cache.value_key(tr.x), design_cache.value_key(tr.u), design_cache.value_key(tr.p),
            tuple(tr.outputs), np.array(vals, dtype=float).tobytes(), design_cache.value_key(tr.residual))


class LQRController:
    """Shared runtime: reference, saturation, anti-windup, gain scheduling, feedforward."""

    name = "lqr"
    speed_loop = True
    _ends = None  # LQRTension: its neighbours' torque trims through a strip end (vibctl.controllers.tail)
    # s: the longest sample time the designs support (measured, docs/controllers.md "Sample
    # time"): the torsional modes of the shipped presets reach 36 Hz, above the Nyquist
    # frequency of a longer sample (33 Hz at 15 ms), which then aliases them
    DT_MAX = 0.01

    def __init__(self, q: float = 1.0, weights: LQRWeights | None = None, reference: str = "trim",
                 ref_tau_s: float = 0.2, washout_s: float = 0.5, input_integral_s: float | None = 0.1,
                 shaft_torque_hp_hz: float | None = 3.0, feedforward_lead: int = 0,
                 input_filter_hz: float | None = None,
                 delay: bool = False, internal_model=False, feedforward="cancel", stand: str | None = None,
                 schedule: bool = True, limits: dict | None = None):
        if reference not in REFERENCES:
            raise ParameterError(f"reference={reference!r}; valid: {', '.join(REFERENCES)}")
        for nm, v, opt in (("q", q, False), ("ref_tau_s", ref_tau_s, False), ("washout_s", washout_s, False),
                           ("input_integral_s", input_integral_s, True),
                           ("shaft_torque_hp_hz", shaft_torque_hp_hz, True),
                           ("input_filter_hz", input_filter_hz, True)):
            unit = {"q": "", "input_filter_hz": " Hz", "shaft_torque_hp_hz": " Hz"}.get(nm, " s")
            if v is None and opt:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ParameterError(f"{nm}={v!r} must be a number in (0, inf){unit}" + (" or none" if opt else ""))
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"{nm}={v!r} out of range; valid (0, inf){unit}" + (" or none" if opt else ""))
        check_limits(**dict(limits or {}))
        self.q = float(q)
        self.weights = weights
        self.reference = reference
        self.ref_tau_s = float(ref_tau_s)
        self.washout_s = float(washout_s)
        self.input_integral_s = input_integral_s
        self.shaft_torque_hp_hz = shaft_torque_hp_hz
        if not (isinstance(feedforward_lead, (int, np.integer)) and 0 <= feedforward_lead <= 100):
            raise ParameterError(f"feedforward_lead={feedforward_lead!r} out of range; valid integer [0, 100] samples")
        self.feedforward_lead = int(feedforward_lead)
        self.input_filter_hz = input_filter_hz
        self.delay = bool(delay)
        self.internal_model = internal_model
        if feedforward not in (True, False, None) + FEEDFORWARD_MODES:
            raise ParameterError(f"feedforward={feedforward!r}; valid: False, True, {', '.join(FEEDFORWARD_MODES)}")
        self.feedforward = feedforward or False
        self.stand = stand
        self.schedule = bool(schedule)
        self.limits = dict(limits or {})
        self._designs: dict = {}
        self._stats = self._zero_stats()

    def __getstate__(self):
        # a copy (copy, deepcopy, pickle) makes its sample's program, function and buffers again at its
        # next sample
        state = self.__dict__.copy()
        state["_sample"] = None
        return state

    @staticmethod
    def _zero_stats():
        return {"failures": 0, "fallbacks": 0, "redesigns": 0, "saturated_samples": 0, "integrals_held": 0}

    # --- design ------------------------------------------------------
    def _design(self, model, tr, dt) -> LQRDesign:  # pragma: no cover - overridden
        raise NotImplementedError

    def _kw(self):
        # a computation delay of the loop (ctx.comp_delay_steps) is designed in: through the
        # input filter's state when there is one (its output is one sample old), else a delay state
        comp = getattr(self, "_comp_delay", 0) > 0
        delay = self.delay or (comp and not self.input_filter_hz)
        return dict(stand=self.stand, input_integral_s=self.input_integral_s, delay=delay,
                    input_filter_hz=self.input_filter_hz,
                    shaft_torque_hp_hz=self.shaft_torque_hp_hz,
                    internal_model=self.internal_model, feedforward=self.feedforward, limits=self.limits)

    def design_at(self, model, tr: Trim, dt: float) -> LQRDesign:
        """The design this controller uses at operating point ``tr`` (cached)."""
        key = (id(model), float(dt), tr.p.tobytes(), tr.x.tobytes(), getattr(self, "_comp_delay", 0))
        if key not in self._designs:
            self._designs[key] = design_cache.DESIGNS.get(
                self._design_key(model, tr, dt), lambda: design_cache.read_only(
                    self._design(model, design_cache.read_only_trim(tr), dt)))
        return self._designs[key]

    def _design_key(self, model, tr: Trim, dt: float):
        """The key of this controller's design at ``tr`` in :data:`~vibctl.controllers.design_cache.DESIGNS`:
        its class, every setting (public attribute) and computation delay, the design model's
        numbers, the operating point and ``dt``; ``None`` (uncached) for a setting without an exact key."""
        try:
            settings = {k: v for k, v in vars(self).items() if not k.startswith("_")}
            return ("lqr", type(self).__module__, type(self).__qualname__, design_cache.value_key(settings),
                    getattr(self, "_comp_delay", 0), design_cache.model_key(model), _trim_key(tr),
                    design_cache.value_key(float(dt)))
        except design_cache.Uncacheable:
            return None

    @staticmethod
    def configuration(model, p) -> tuple:
        """Strip-presence configuration of schedule ``p``: the gain-scheduling key (0/1 flags)."""
        return tuple(int(v) for v in np.asarray(p)[flag_indices(model)] > 0.5)

    @staticmethod
    def settled_schedule(model, p) -> np.ndarray:
        """The schedule once the current ramps have settled (flags snapped to 0/1,
        looper feedforward equal to the strip presence): where a new gain is designed."""
        q = np.asarray(p, dtype=float).copy()
        for i, nm in enumerate(model.schedule_names):
            if nm.split(".")[-1] in _FLAG_SCHEDULE:
                q[i] = float(q[i] > 0.5)
        for g in model.gaps:
            q[model.schedule_index(f"{g}.looper_ff")] = q[model.schedule_index(f"{g}.present")]
        return q

    # --- runtime -----------------------------------------------------
    def reset(self, ctx) -> None:
        """Design at ``ctx.trim`` (ZOH at ``ctx.dt``) and clear the controller states."""
        self._model = model = ctx.model
        self._dt = float(ctx.dt)
        if not 1e-4 <= self._dt <= self.DT_MAX:
            raise ParameterError(f"{type(self).name} supports dt in [1e-4, {self.DT_MAX:g}] s; got dt={self._dt:g} s")
        comp = int(getattr(ctx, "comp_delay_steps", 0) or 0)
        if comp not in (0, 1):
            raise ParameterError(f"comp_delay_steps={comp!r} not supported by {self.name}; valid 0 or 1 samples")
        self._comp_delay = comp
        # the estimate obs.d is older by the measurement delay, and acts one sample later
        self._lead_extra = comp + int(getattr(ctx, "meas_delay_steps", 0) or 0)
        self._stats = self._zero_stats()
        self._u = np.zeros(model.nu)
        self._ref = ctx.trim.x.copy()  # absolute reference of the state deviation
        self._ref_target = ctx.trim.x.copy()
        self._cfg = self.configuration(model, ctx.trim.p)
        self._flags_idx = flag_indices(model)
        self._flags_prev = ctx.trim.p[self._flags_idx].copy()
        self._flags = (self._flags_prev > 0.5).tobytes()
        self._pending = 0
        self._by_cfg = {self._cfg: self.design_at(model, ctx.trim, self._dt)}
        self._c = None
        self._u_off = np.zeros(model.nu)
        self._limit = None  # DriveLimit, made at the first observation with the automation's torque
        self._sample = None  # the LQRSampleProgram of the design in use, made at the first sample
        self._meas_delay = int(getattr(ctx, "meas_delay_steps", 0) or 0)
        self._activate(self._by_cfg[self._cfg])
        self._a_ref = 1.0 - math.exp(-self._dt / (self.washout_s if self.reference == "washout" else self.ref_tau_s))

    def _activate(self, d: LQRDesign):
        old = self._c
        self._d = d
        self._sample = None  # the sample's function is the design's
        n, m = d.n_active, len(d.inputs)
        c = np.zeros(d.Ad.shape[0] - n)
        if old is not None and old.shape == c.shape:
            c[:] = old  # same structure: carry the filter, integral, delay and internal-model states
        self._c = c
        Kx, Kc = d.block("x"), d.K[:, n:]
        Acc, Acx, Bc = d.Ad[n:, n:], d.Ad[n:, :n], d.Bd[n:]
        # one product per sample: [v; c+ (unsaturated)] = M [e; c]
        self._M = np.block([[-Kx, -Kc], [Acx - Bc @ Kx, Acc - Bc @ Kc]])
        self._Bc = Bc
        self._m = m
        self._ec = np.zeros(n + c.size)
        idx = d.state_index
        self._sl = slice(0, len(idx)) if np.array_equal(idx, np.arange(len(idx))) else idx
        self._sd = slice(d.blocks["u_prev"].start - n, d.blocks["u_prev"].stop - n)
        self._sxi = slice(d.blocks["xi"].start - n, d.blocks["xi"].stop - n)
        self._sq = slice(d.blocks["q"].start - n, d.blocks["q"].stop - n)  # the input integrals
        self._Kxi_pinv = np.linalg.pinv(d.block("xi")) if d.n_xi else None
        # the design's torque trims: their rows of the command and their stands
        jT = [j for j, nm in enumerate(d.inputs) if nm.endswith(".torque_trim")]
        self._jT = np.array(jT, dtype=int)
        self._sT = np.array([list(self._model.stands).index(d.inputs[j].rsplit(".", 1)[0]) for j in jT], dtype=int)
        self._lo_T, self._hi_T = d.lo[self._jT], d.hi[self._jT]  # the design's bounds of those trims
        # looper torques of gaps without strip in this configuration (a lost or broken strip): held at
        # zero (their rows of the gain law, of its delayed command and of the feedforward, and their
        # offset); the design's states of that gap are out of it (lqr_design.active_states), so
        # neither a looper nor a speed trim acts on the gap's tension; in a configuration with a broken
        # gap every input is held so (held_inputs)
        dead = self.held_inputs(self._model, d)
        self._dead_u = d.input_index[dead]
        if dead.size:
            self._M[dead] = 0.0
            if self._sd.stop > self._sd.start:
                rows = self._sd.start + dead
                self._M[m + rows] = 0.0
                self._Bc = self._Bc.copy()  # (a view of the design's matrices otherwise)
                self._Bc[rows] = 0.0
                self._c[rows] = 0.0
        self._w = np.zeros(d.ff_W.shape[0]) if d.ff_W is not None else None
        if d.ff_W is not None:  # act on the line states predicted `feedforward_lead` samples ahead
            self._Kw = d.ff_gain @ np.linalg.matrix_power(d.ff_W, self.feedforward_lead + self._lead_extra)
            self._Kw[dead] = 0.0
        du, dx = self._offset(d)
        self._u_off_target = du
        self._ref_target = d.trim.x + dx
        self._ref_moving = True

    @staticmethod
    def dead_inputs(model, d: LQRDesign) -> np.ndarray:
        """Positions in ``d.inputs`` of the inputs held at zero in ``d``'s configuration: the looper
        torques of gaps without strip there (a strip lost or broken) and the motor-torque trims of
        the stands the tail has left (:meth:`emptied_stands`)."""
        p = d.trim.p
        emptied = set(LQRController.emptied_stands(model, d))
        return np.array([j for j, nm in enumerate(d.inputs) if (
            nm.endswith(".looper_torque") and p[model.schedule_index(nm.rsplit(".", 1)[0] + ".present")] < 0.5)
            or (nm.endswith(".torque_trim") and nm.rsplit(".", 1)[0] in emptied)], dtype=int)

    @staticmethod
    def emptied_stands(model, d: LQRDesign) -> list:
        """The stands the tail has left in ``d``'s configuration: empty (``load`` flag 0), with a
        loaded stand downstream.

        From the sample the detection sees such a stand's load fall, the design is the one of that
        stand empty, trimmed with its spindle untwisted; the stand still unwinds from its loaded
        twist and its span loses its tension with the tail, which no torque of that stand holds.
        Driven by the design, its trim acted against both (its speed-loop integrator's and the
        span's tension deviations: -1.25 MN m on ``csp-f2-f4``'s F2 through the tail-out, the motor
        down to 45 % of its speed) and the free roll, swinging about that motor speed with its
        spindle's amplitude, turned backwards; its trim is held at zero, as the basic automation
        alone rolls an empty stand.  A stand ahead of the head (empty, nothing loaded downstream)
        is not one: it sits at its empty trim, where the design's trim on it is nil.
        """
        p = d.trim.p
        loaded = [p[model.schedule_index(f"{s}.load")] > 0.5 for s in model.stands]
        return [s for i, s in enumerate(model.stands) if not loaded[i] and any(loaded[i + 1:])]

    @classmethod
    def held_inputs(cls, model, d: LQRDesign) -> np.ndarray:
        """Positions in ``d.inputs`` held at zero in ``d``'s configuration: :meth:`dead_inputs`, or
        every input when the configuration has a broken gap (:meth:`broken_gaps`): no operating
        point of the design, whose states the EKF mispredicted until the break was detected
        (docs/field-conditions.md, "Strip break"), so the basic automation alone rolls on."""
        if cls.broken_gaps(model, d):
            return np.arange(len(d.inputs), dtype=int)
        return cls.dead_inputs(model, d)

    @staticmethod
    def broken_gaps(model, d: LQRDesign) -> list:
        """The gaps without strip between two loaded stands in ``d``'s configuration: a strip
        break (a tail leaving empties its stand as the gap is lost, so a planned configuration has
        none)."""
        p = d.trim.p
        return [g.name for g in model.mill.gaps if p[model.schedule_index(f"{g.name}.present")] < 0.5
                and all(p[model.schedule_index(f"{s}.load")] > 0.5 for s in (g.upstream, g.downstream))]

    def _offset(self, d: LQRDesign):
        """Input offset (full ``nu``) held outside the LQR and the state shift it causes (full ``nx``)."""
        return np.zeros(self._model.nu), np.zeros(self._model.nx)

    def _reschedule(self, p):
        v = np.asarray(p)[self._flags_idx]
        dv = v - self._flags_prev
        self._flags_prev = v
        # a ramping flag counts at its destination (falling: 0, rising: 1) from its first step on
        dest = np.where(dv < -1e-12, False, np.where(dv > 1e-12, True, v > 0.5))
        key = dest.tobytes()
        if key == self._flags:
            self._pending = 0
            return
        self._pending += 1
        if self._pending < SCHEDULE_DEBOUNCE:
            return
        self._pending = 0
        old_flags = np.frombuffer(self._flags, dtype=bool)
        self._flags = key
        cfg = tuple(int(f) for f in dest)
        if cfg not in self._by_cfg:
            q = np.asarray(p, dtype=float).copy()
            q[self._flags_idx] = dest
            try:
                tr = design_cache.cached_trim(self._model, self.settled_schedule(self._model, q))
                self._by_cfg[cfg] = self.design_at(self._model, tr, self._dt)
                self._stats["redesigns"] += 1
            except (TrimError, np.linalg.LinAlgError, ValueError):
                self._stats["fallbacks"] += 1  # keep the gain of the previous configuration
                self._by_cfg[cfg] = self._d
        self._cfg = cfg
        d_old = self._d
        self._activate(self._by_cfg[cfg])
        # the reference moves on smoothly; states new to the design start at their present value
        new = np.setdiff1d(self._d.state_index, d_old.state_index)
        self._ref[new] = self._x_last[new]
        # a stand that bites: its shaft twist follows the load within the shaft's period, so its
        # reference goes to the loaded trim's twist at once (docs/output-feedback.md, "Head bite")
        if self._d is not d_old:
            for i in self.bite_twist(self._model, old_flags, dest):
                self._ref[i] = self._ref_target[i]

    @staticmethod
    def bite_twist_rows(model) -> np.ndarray:
        """Per strip-presence flag (:func:`flag_indices`), the state row of the shaft twist whose
        reference goes to the new trim when the flag rises (a stand's ``load``), else -1."""
        names = model.schedule_names
        rows = []
        for r in flag_indices(model):
            tw = f"{names[r].rsplit('.', 1)[0]}.twist"
            rows.append(model.index(tw) if names[r].endswith(".load") and tw in model.state_names else -1)
        return np.array(rows, dtype=int)

    @classmethod
    def bite_twist(cls, model, old_flags, dest):
        """State rows of the shaft twists of the stands whose ``load`` flag rises from ``old_flags`` to ``dest``."""
        return [int(i) for i, was, now in zip(cls.bite_twist_rows(model), old_flags, dest) if now and not was and i >= 0]

    def __call__(self, obs) -> np.ndarray:
        """The command of one sample (full input vector), from the observation ``obs``.

        The sample is evaluated by the CasADi function of this controller's
        :class:`LQRSampleProgram` (the one the compiled closed loop runs, :mod:`vibctl.loop.compiled`),
        called on bound buffers: the gain law's sums, the feedforward, the drive-limit logic and the
        command's bounds in the same operations and order on both loops, so the two compute the same
        doubles.  A sample whose ``event`` is 1 (a new strip configuration) runs the gain scheduling in
        Python (:meth:`LQRSampleProgram.decide`) and the function again with it done.  A state seen
        that is not finite gives a non-finite command and leaves the controller's states as they were
        (the simulator counts a failure and holds its last good command).
        """
        x = np.asarray(obs.x, dtype=float)
        self._x_last = x
        if not np.isfinite(x).all():
            return np.full(self._model.nu, np.nan)
        Ta = obs.torque_automation
        field = Ta is not None
        if field and self._jT.size and self._limit is None:
            self._drive_limit(obs)  # its readings' rows from the observation's names
        prog = self._sample
        if prog is None or prog.field != field or prog.estimate != (obs.d is not None):
            prog = self._sample = LQRSampleProgram(self, obs.d is not None, field=field)
        released = brake = None
        if self._ends is not None:  # neighbours' torque trims released while a strip end passes (tail.py)
            free, brake = self._ends.update(obs.p, self._ends.speeds(obs), obs.t)
            released = self._ends_free(free)

        def run(prog, skip: float):
            call = prog.call()
            call.args[0][:] = prog.state()
            prog.bind(call, x, obs.d, obs.p, obs.y, Ta)
            call.args[4][0] = skip
            if prog.release:
                prog.bind_release(call, released, brake, self._ends_plant)
            call()
            return call

        call = run(prog, 0.0)
        if call.res[2][0] > 0:  # the gain scheduling acts: decided in Python, the sample again
            prog = self._sample = prog.decide(call.args[0].copy(), x, obs.p)
            call = run(prog, 1.0)
        r = call.res
        prog.load(r[0])
        if r[3][0] > 0:
            self._stats["saturated_samples"] += 1
        if field and r[4][0] > 0:
            self._stats["integrals_held"] += 1
        return r[1].copy()

    def _drive_limit(self, obs):
        """The :class:`DriveLimit` of the run (``None`` without motor-torque readings)."""
        if self._limit is None:
            names = tuple(obs.y_names or ())
            if all(f"{s}.motor_torque" in names for s in self._model.stands):
                self._limit = DriveLimit(self._model, self._dt, self._meas_delay, names)
            else:
                self._limit = False
        return self._limit or None

    @property
    def design(self) -> LQRDesign:
        """The design in use (after :meth:`reset`; it changes with the strip configuration)."""
        return self._d

    @property
    def active_configuration(self) -> tuple:
        """The strip-presence configuration (0/1 flags, :meth:`configuration`) of the design in use."""
        return self._cfg

    @property
    def designs_by_configuration(self) -> dict:
        """The designs of the configurations met since :meth:`reset`, in the order met
        (configuration -> :class:`~vibctl.controllers.lqr_design.LQRDesign`; a copy)."""
        return dict(self._by_cfg)

    def share_designs(self, other: "LQRController") -> None:
        """Use ``other``'s design cache (one design per operating point for both controllers)."""
        self._designs = other._designs

    def reschedule(self, p, x) -> None:
        """The gain scheduling of one sample with schedule ``p`` and state ``x``, without a command
        (no plant: the designs a pass's schedule leads to)."""
        self._x_last = x
        self._reschedule(p)

    def export_description(self, design: LQRDesign | None = None) -> LQRExportDescription:
        """The run-time law of a design as this controller would run it (after :meth:`reset`).

        Parameters
        ----------
        design : one of the designs of :attr:`designs_by_configuration` (or of a controller that
            shares this one's designs, :meth:`share_designs`); default: the design in use.

        Returns
        -------
        LQRExportDescription
            Its one-product gain law, anti-windup column, feedforward gain and reference targets;
            the controller itself is left as it is.

        Raises
        ------
        RuntimeError
            Before :meth:`reset`.
        """
        if "_d" not in self.__dict__:
            raise RuntimeError(f"{self.name}: call reset(ctx) first")
        c = copy.copy(self)
        c._activate(self._d if design is None else design)
        d = c._d
        return LQRExportDescription(design=d, M=_frozen(c._M), Bc=_frozen(c._Bc), nc=c._c.size,
                                    Kw=_frozen(c._Kw) if d.ff_W is not None else None, delayed_command=c._sd,
                                    ref_target=_frozen(c._ref_target), u_off_target=_frozen(c._u_off_target),
                                    a_ref=c._a_ref, torque_rows=_frozen(c._jT), torque_stands=_frozen(c._sT),
                                    input_integrals=c._sq)

    def stats(self) -> dict:
        """``failures``, ``fallbacks`` (configurations without a new design), ``redesigns``, ``saturated_samples``."""
        return dict(self._stats)

    def count_samples(self, saturated: int = 0, integrals_held: int = 0) -> None:
        """Add samples run outside :meth:`__call__` (the compiled loop's) to :meth:`stats`: those whose command
        saturated and those whose input integrals were held."""
        self._stats["saturated_samples"] += int(saturated)
        self._stats["integrals_held"] += int(integrals_held)

    def sample_law(self, field: bool) -> LQRSampleLaw:
        """The design in use as one sample computes it (:class:`~vibctl.controllers.lqr_program.LQRSampleLaw`:
        the controller's own arrays, not copies), after :meth:`reset`.  With ``field`` (the basic
        automation's torque observed) and torque trims in the design, the run's :class:`DriveLimit` is
        made from the readings the simulator delivers if no observation has made it yet."""
        field = bool(field)
        if field and self._jT.size and self._limit is None:  # as the first observation makes it
            from types import SimpleNamespace

            from vibctl.loop.sensors import measurement_names  # the readings the simulator delivers

            self._drive_limit(SimpleNamespace(y_names=measurement_names(self._model)))
        d = self._d
        return LQRSampleLaw(
            model=self._model, design=d, schedule=self.schedule, reference=self.reference,
            comp_delay=self._comp_delay, flags=self._flags, flags_idx=self._flags_idx, a_ref=self._a_ref, m=self._m,
            M=self._M, Bc=self._Bc, Kw=self._Kw if self._w is not None else None, Kxi_pinv=self._Kxi_pinv,
            dead_u=self._dead_u, ref_target=self._ref_target, u_off_target=self._u_off_target,
            delayed_command=self._sd, xi=self._sxi, input_integrals=self._sq, torque_rows=self._jT,
            torque_stands=self._sT, torque_lo=self._lo_T, torque_hi=self._hi_T,
            limit=(self._limit or None) if (field and self._jT.size) else None,
            nc=self._c.size, nw=0 if self._w is None else self._w.size, release=self._ends is not None)

    def sample_state(self) -> tuple:
        """The run-time state a sample goes on from (after :meth:`reset`): the reference (``nx``), the input
        offset (``nu``), the controller states, the feedforward line states (``None`` without feedforward),
        whether the reference still moves, the last strip-presence flags and the debounce count."""
        return (self._ref, self._u_off, self._c, self._w, self._ref_moving, self._flags_prev, self._pending)

    def load_sample_state(self, ref, u_off, c, w, moving: bool, flags_prev, pending: int) -> None:
        """Go on from the run-time state of :meth:`sample_state` (``w`` is kept out without feedforward)."""
        self._ref, self._u_off, self._c = ref, u_off, c
        if self._w is not None:
            self._w = w
        self._ref_moving = moving
        self._flags_prev = flags_prev
        self._pending = pending

    def compiled_sample(self, ctx, estimate: bool = False):
        """This controller's sample as CasADi (:class:`LQRSampleProgram`), after :meth:`reset`; under field
        conditions (the basic automation's torque observed) with the drive-limit logic
        (:class:`DriveLimit`) in it."""
        if self._ends is not None:  # the strip ends at the neighbours are decided in Python
            return None
        return LQRSampleProgram(self, estimate, field=getattr(ctx, "automation", None) is not None)


_PARAMS_DOC = """
    Parameters
    ----------
    q : scale of the performance weights.
    weights : :class:`LQRWeights` (default per controller).
    reference : ``"trim"`` (the trim of the current strip configuration, approached
        with time constant ``ref_tau_s`` after a change) or ``"washout"`` (a
        first-order low-pass of the state, time constant ``washout_s``).
    input_integral_s : see :func:`design_lqr` (no steady trims); ``None`` to drop it.
    shaft_torque_hp_hz : high-pass corner (Hz) of the shaft-torque weight (see :func:`design_lqr`).
    delay : design for, and apply, a one-sample computation delay inside the controller.  A
        delay of the loop itself (``ctx.comp_delay_steps = 1``, field conditions) is designed
        in automatically (through the input filter's state when there is one).
    input_filter_hz : first-order low-pass on the command, designed in (see :func:`design_lqr`);
        for output feedback, to roll off estimation noise.
    internal_model : resonant states at the tooth lines (``True``) or at the given
        angular frequencies (rad/s).
    feedforward : feed ``obs.d`` forward at the tooth lines when the observation has it:
        ``"cancel"`` (default, null the target shaft torque's line response), ``"lq"``
        (LQ-optimal for the design's cost) or ``False``.
    feedforward_lead : samples by which the estimate ``obs.d`` lags the true disturbance; the
        line states are predicted that far ahead (exact for the known tooth lines).  The
        context's ``meas_delay_steps`` and ``comp_delay_steps`` are added to it.
    stand : target stand (default the pivot).
    schedule : redesign when the strip-presence configuration changes.
    limits : keyword arguments of :func:`input_limits` (``torque_limit``,
        ``speed_trim_limit``, ``looper_torque_limit``).
"""


def _documented(summary: str, extra: str = "", examples: str = ""):
    """Class decorator: numpydoc ``__doc__`` = summary, the shared parameters, ``extra``, examples.

    (A docstring built by ``+`` in the class body is an expression, not a docstring.)
    """
    def deco(cls):
        cls.__doc__ = summary.rstrip() + "\n" + _PARAMS_DOC + extra + examples
        return cls
    return deco


@_documented("""``lqr-drive``: LQR on the stands' motor-torque trims, the speed PI loops kept.
""", """    stands : stands whose torque trims are used (default every stand).
""", """
    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.loop.scenarios import get_scenario
    >>> from vibctl.loop.simulate import simulate
    >>> r = simulate(build_model(load_preset("csp-f3")), get_scenario("impact"), LQRDrive(), duration=0.5)
    >>> r.status
    'ok'
""")
class LQRDrive(LQRController):

    name = "lqr-drive"

    def __init__(self, *args, stands=None, **kw):
        super().__init__(*args, **kw)
        self.stands = stands

    def _design(self, model, tr, dt):
        return design_drive(model, tr, dt=dt, q=self.q, weights=self.weights, stands=self.stands, **self._kw())


@_documented("""``lqr-tension``: LQR on the looper torques, the other stands' speed trims and optionally the neighbours' torques.

    Never the target stand's own drive.  Limits: looper torque within +-1e5 N m
    (and the looper motor's headroom), speed trims within +-2 %.
""", """    loopers, speed_trims : which tension-channel inputs to use.
    neighbour_torque : also the motor-torque trims of the target stand's neighbours (for F3:
        F2 and F4), with every loaded stand's oscillation in the cost
        (:data:`~vibctl.controllers.lqr_design.NEIGHBOUR_WEIGHTS`); their bounds are the
        drives' headroom, narrowed by :class:`DriveLimit` under field conditions.
    hold_force : after a configuration change that removes the target stand's back
        tension, raise its front tension by up to ``band`` (fraction of the set
        point) with a looper-torque offset, to hold its rolling force (``K_q`` path).
    band : tension band, fraction of the set point, in [0, 0.5].
    feedforward : as above; default ``False`` (with ``neighbour_torque``, ``"lq"`` feeds the tooth
        lines forward through the neighbours' torques: measured no better after tail-out, and its
        observer in the loop leaves a lightly damped F3 mode, docs/tension-channel.md).
    tail_brake, tail_until : with ``neighbour_torque``: release the neighbours' torque trims while
        a strip end passes their roll gaps and brake a neighbour the tail leaves by ``tail_brake``
        (in [0, 2]) times its set-up load torque, scaled down to zero as its detected load falls to
        ``tail_until`` and as its measured motor speed falls to ``tail_floor`` of its set-up speed
        (0: no speed guard) (:class:`~vibctl.controllers.tail.TailBrake`); ``tail_brake=None``
        (default): neither.
""")
class LQRTension(LQRController):

    name = "lqr-tension"

    def __init__(self, *args, loopers: bool = True, speed_trims: bool = True, neighbour_torque: bool = False,
                 hold_force: bool = True, band: float = 0.1, feedforward=False, tail_brake: float | None = None,
                 tail_until: float = 0.5, tail_floor: float = 0.0, **kw):
        super().__init__(*args, feedforward=feedforward, **kw)
        if not (0 <= band <= 0.5):
            raise ParameterError(f"band={band!r} out of range; valid [0, 0.5] (fraction of the tension set point)")
        self.loopers, self.speed_trims = bool(loopers), bool(speed_trims)
        self.neighbour_torque = bool(neighbour_torque)
        self.hold_force, self.band = bool(hold_force), float(band)
        self.tail = None if tail_brake is None else TailBrake(tail_brake, tail_until, tail_floor)

    def reset(self, ctx) -> None:
        super().reset(ctx)
        self._ends = None
        if self.tail is not None and self.neighbour_torque:
            names = tension_inputs(ctx.model, loopers=False, speed_trims=False, neighbour_torque=True)
            self._ends = NeighbourEnds(ctx.model, ctx.trim, names, self.tail)
            self._ends_plant = np.array([ctx.model.input_index(n) for n in names], dtype=int)

    def _ends_free(self, free) -> set:
        """Names of the neighbours' torque trims released at this sample."""
        return {n for n, f in zip(self._ends.inputs, free) if f}

    def _design(self, model, tr, dt):
        d = design_tension(model, tr, dt=dt, q=self.q, weights=self.weights, loopers=self.loopers,
                           speed_trims=self.speed_trims, neighbour_torque=self.neighbour_torque, **self._kw())
        off = front_tension_offset(model, d, self.band) if (self.hold_force and self.band > 0) else None
        if off is None:
            return d
        # the input bounds hold for the whole looper trim, the held offset (ramping in from 0) inside
        du = off[0][d.input_index]
        d = dataclasses.replace(d, lo=np.minimum(d.lo - np.minimum(du, 0.0), 0.0),
                                hi=np.maximum(d.hi - np.maximum(du, 0.0), 0.0))
        _HELD[d] = off
        return d

    @staticmethod
    def dead_inputs(model, d: LQRDesign) -> np.ndarray:
        """Positions in ``d.inputs`` of the inputs held at zero in ``d``'s configuration: the looper
        torques of gaps without strip there (a strip lost or broken)."""
        return np.array([j for j, nm in enumerate(d.inputs) if nm.endswith(".looper_torque")
                         and d.trim.p[model.schedule_index(nm.rsplit(".", 1)[0] + ".present")] < 0.5], dtype=int)

    def _offset(self, d: LQRDesign):
        return _HELD.get(d) or super()._offset(d)


#: the front-tension offset of each lqr-tension design whose bounds were narrowed by it (designs
#: are shared between controller instances through their design cache)
_HELD: "weakref.WeakKeyDictionary[LQRDesign, tuple]" = weakref.WeakKeyDictionary()


@_documented("""``lqr-combined``: the drive and tension channels in one LQR.
""")
class LQRCombined(LQRController):

    name = "lqr-combined"

    def _design(self, model, tr, dt):
        return design_combined(model, tr, dt=dt, q=self.q, weights=self.weights, **self._kw())


class TrueDisturbance:
    """Wrap a controller so that it sees the true load-torque disturbance as ``obs.d``.

    ``d_s = T_L,s(x, p, t) - T_L,s(x, p with excitation off, t)`` (N m per
    stand, positive braking): the part of the load torque an estimator with an
    excitation-free model would attribute to a disturbance.  A benchmark of
    perfect disturbance estimation for state-feedback runs (the observation's
    ``x`` must be the true state).
    """

    def __init__(self, controller):
        self.inner = controller
        self.name = f"{controller.name}+true-d"
        self.speed_loop = controller.speed_loop

    def reset(self, ctx) -> None:
        m = ctx.model
        self._model = m
        self._rows = [m.output_index(f"{s}.load_torque") for s in m.stands]
        self._iexc = m.schedule_index("excitation")
        self._u0 = np.zeros(m.nu)
        self.inner.reset(ctx)

    def __call__(self, obs):
        p0 = np.array(obs.p, dtype=float)
        p0[self._iexc] = 0.0
        y1 = np.asarray(self._model.y(obs.x, self._u0, obs.p, obs.t)).ravel()[self._rows]
        y0 = np.asarray(self._model.y(obs.x, self._u0, p0, obs.t)).ravel()[self._rows]
        return self.inner(dataclasses.replace(obs, d=y1 - y0))

    def stats(self) -> dict:
        return dict(getattr(self.inner, "stats", dict)())
