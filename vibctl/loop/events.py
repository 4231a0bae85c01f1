"""Strip events from measurements: the *detected* schedule of a run under field conditions.

A drive does not know the true schedule (strip presence, load ramps, force factors).
:class:`EventDetector` builds a schedule vector with the layout of the true one from
set-up knowledge (the pass schedule: set-up rolling forces, the transit time of a
strip end through each roll gap, the nominal force factor 1) and from signals a mill
has:

* **roll-force load cells** on every stand (``LOAD_CELL_NOISE`` = 0.5 % of the set-up
  force, white, seeded; the same measurement delay as the drive's readings): the
  force rising through ``BITE_FRACTION`` (50 %) of the set-up force is a head bite,
  falling through ``TAIL_FRACTION`` (30 %) a tail entering the roll gap;
* **hot-metal detectors** (HMD) at every stand and at the mill's entry and exit
  (the boundary tensions): a presence signal that switches when the strip arrives
  (head: the load starts to rise) or leaves (tail: the load starts to fall), delivered
  after a detection lag drawn per switching in ``[hmd_lag_min_s, hmd_lag_max_s]``
  (optical HMDs respond in 5-20 ms; the sensor model's bounds, 5-20 ms under field
  conditions) from the run's seeded generator; the detection knows only the nominal
  lag ``HMD_LAG_S`` = 10 ms and back-dates by it, so an HMD's estimated event time is
  off by the drawn lag's distance from the nominal (at most 10 ms, and the rounding
  of the lag to whole samples); the only source for the boundary tensions;
* **tension load cells** of the loopers (the drive's ``G.tension`` readings): while the
  upstream stand's tail is passing, a span whose tension reading stays below
  ``TENSION_LOST_FRACTION`` (2 %, twice the load cell's noise) of its set point for
  ``TENSION_LOST_SAMPLES`` (3) samples holds no strip any more.  An established tension
  below ``BREAK_FRACTION`` (10 %, ten times the load cell's noise) of its set point for
  ``TENSION_LOST_SAMPLES`` samples while both stands' HMDs still see metal and neither
  stand's strip end is passing is a **strip break** (event ``strip_break``): the gap holds
  no strip from then on (until one of its stands is empty and the gap fills again),
  estimated to have parted when the relaxing tension (``TAU_RELAX`` of the plant, from the
  set point) crossed the threshold, the load cell's delay and the count before the
  detection (:func:`break_detection_delay_s`).

Per stand the detector follows the strip end through the roll gap: on the first
source that sees a head (or a tail) it starts the set-up load ramp, back-dated to the
estimated arrival (the detector's nominal lag, or the load cell's delay plus the part
of the set-up ramp before its threshold), over the set-up transit time
(:func:`vibctl.loop.scenarios.gap_transit_s`, contact arc over entry speed); the stand is
empty when the tail's ramp has run out (or the span's tension is lost). A gap holds
strip while both of its stands do. Detected events go to :attr:`EventDetector.events`
with the time the detector knew (``t``) and the estimated event time (``t_est``).
The drawn HMD lags are logged in :attr:`EventDetector.hmd_lags` (the sensor model's
truth, for the record; the detection does not read them).
``force_factor`` stays at its set-up value 1; ``omega_ref`` is the speed reference the
automation itself commands, ``speed_loop`` the design configuration, ``excitation``
its set-up value.

Examples
--------
>>> from vibctl.plant.model import build_model
>>> from vibctl.plant.presets import load_preset
>>> m = build_model(load_preset("csp-f2-f4"))
>>> det = EventDetector(m, dt=1e-3)
>>> det.hmd_lag_steps
10
"""
from __future__ import annotations

import math

import numpy as np

from vibctl.loop.scenarios import BITE_RAMP_S, LOOPER_RAMP_S, TAIL_RAMP_S, gap_transit_s
from vibctl.loop.sensors import HMD_LAG_RANGE_S, HMD_LAG_S
from vibctl.loop.stepping import output_call
from vibctl.plant.model import TAU_RELAX
from vibctl.plant.trim import trim
from vibctl.plant.params import ParameterError

__all__ = ["EventDetector", "span_counts", "setup_forces", "head_flight_s", "heads_in_flight", "bite_forces", "HMD_LAG_S", "LOAD_CELL_NOISE", "BITE_FRACTION", "TAIL_FRACTION",
           "TENSION_LOST_FRACTION", "TENSION_LOST_SAMPLES", "BREAK_FRACTION", "break_detection_delay_s"]

LOAD_CELL_NOISE = 0.005  # relative to the set-up rolling force
BITE_FRACTION = 0.5
TAIL_FRACTION = 0.3
TENSION_LOST_FRACTION = 0.02  # twice the load cell's noise: the span holds no strip
TENSION_LOST_SAMPLES = 3
BREAK_FRACTION = 0.1  # a strip break: an established tension below 10 % of its set point (10 x the noise)


def break_detection_delay_s(dt: float, delay_steps: int) -> float:
    """Time (s) from a strip break to its detection, as the detection estimates it: the plant's
    tension relaxing from its set point (``TAU_RELAX``) through ``BREAK_FRACTION``, the load
    cell's delay of ``delay_steps`` samples and the ``TENSION_LOST_SAMPLES - 1`` samples of the count."""
    return TAU_RELAX * math.log(1.0 / BREAK_FRACTION) + (delay_steps + TENSION_LOST_SAMPLES - 1) * dt


def head_flight_s(model, upstream: str, downstream: str, omega_L: float) -> float:
    """Time (s) a strip head takes from its bite at ``upstream`` to its bite at ``downstream``.

    Through the upstream roll gap at its set-up transit time (:func:`gap_transit_s`), then at the
    upstream stand's exit speed ``(1 + f) R omega_L`` (``f`` the model's forward slip of the pass,
    ``omega_L`` the roll speed, rad/s) over the span ``L`` less the downstream stand's contact arc
    (the head bites where the arc begins).
    """
    s = model.mill.stand(upstream)
    gap = next(g for g in model.mill.gaps if g.upstream == upstream and g.downstream == downstream)
    v_out = (1.0 + model.slip0[upstream]) * s.R * omega_L
    return float(gap_transit_s(model, upstream) + (gap.L - model.passes[downstream].l_c) / v_out)


def bite_forces(model, x: np.ndarray, p: np.ndarray, t: float = 0.0) -> dict:
    """Rolling force (N) per stand of ``model`` fully in the strip before any strip tension (a head
    biting it, its gaps just filling): the model's output at the state ``x`` with every gap's tension
    0 and the schedule ``p`` with the stand's ``load`` 1 and no boundary tension."""
    c = output_call(model)
    x = np.array(x, dtype=float)
    for g in model.mill.gaps:
        x[model.index(f"{g.name}.tension")] = 0.0
    out = {}
    for s in model.stands:
        q = np.array(p, dtype=float)
        q[model.schedule_index(f"{s}.load")] = 1.0
        q[model.schedule_index("entry_tension")] = q[model.schedule_index("exit_tension")] = 0.0
        c.args[0][:], c.args[1][:], c.args[2][:], c.args[3][0] = x, 0.0, q, t
        c()
        out[s] = float(c.res[0][model.output_index(f"{s}.rolling_force")])
    return out


def heads_in_flight(plant, model, scenario, P: np.ndarray, x0: np.ndarray, t0: float, dt: float,
                    delay_steps: int = 1, rng=None, hmd_lag_range_s=None, exact: bool = False,
                    bite_force=None) -> list[dict]:
    """Detections of the strip heads already on their way to a stand when a run starts (head-end tracking).

    A stand empty at the first sample (``P``: the plant's true schedule, first column) that the
    scenario has bitten later while the stand before it rolls holds a head in flight: it bit the
    upstream stand at ``t_b - head_flight_s`` (the plant's pass and trim roll speed ``x0``, before the
    run), when the upstream stand's load cell (``LOAD_CELL_NOISE``, its ``delay_steps``, the set-up
    load ramp over the plant's transit time; the same rule as :class:`EventDetector`: through
    ``BITE_FRACTION`` of the set-up force, back-dated by the delay and the ramp's part before the
    threshold) and its hot-metal detector (a lag drawn uniformly in ``hmd_lag_range_s``, back-dated by
    the nominal ``HMD_LAG_S``) saw it, on the run's sample grid continued backwards.  The load cell
    reads ``lambda * bite_force[UP]`` (a mapping or a callable of the stand's name) through the
    ramp ``lambda`` (N; the plant's force with the
    stand fully in the strip and no strip tension yet, the gaps filling; default the set-up force),
    so a force above the set-up one crosses the threshold before half the ramp, which the
    detection's rule does not know.  ``rng`` draws the noise and the lags (a generator of its own:
    the run's other draws stay as they are).

    Returns
    -------
    list of dict
        Per head and source: ``{"event": "head_track", "signal": "UP.load", "t", "source", "t_est",
        "t_true", "stand"}``: ``t`` when it was known (s, before the run), ``t_est`` the estimated bite
        at the upstream stand ``UP``, ``t_true`` the plant's, ``stand`` the stand the head flies to;
        ``source`` ``"load_cell"`` or ``"hmd"`` (``exact``: one ``"schedule"`` detection, the true time).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    lo, hi = (HMD_LAG_S, HMD_LAG_S) if hmd_lag_range_s is None else (float(v) for v in hmd_lag_range_s)
    names = list(plant.mill.stand_names)
    out = []
    bites = {}
    for e, k in scenario.resolved(plant):
        if e.kind == "bite" and k is not None and 1 <= k < len(names):
            bites.setdefault(k, float(e.t))
    for k, t_b in sorted(bites.items()):
        up, down = names[k - 1], names[k]
        if not (P[plant.schedule_index(f"{down}.load"), 0] == 0.0 and P[plant.schedule_index(f"{up}.load"), 0] > 0.5
                and t_b > t0):
            continue
        t_up = t_b - head_flight_s(plant, up, down, float(x0[plant.index(f"{up}.omega_L")]))
        base = {"event": "head_track", "signal": f"{up}.load", "t_true": float(t_up), "stand": down}
        if exact:
            out.append({**base, "t": float(t_up), "source": "schedule", "t_est": float(t_up)})
            continue
        # the load cell on the grid t0 + j dt (j < 0), from the last sample before the head on
        T_up = max(float(gap_transit_s(plant, up)), 1e-3)
        T_set = max(float(gap_transit_s(model, up)), 1e-3)
        j = math.floor((t_up - t0) / dt) - 1
        i_up = names.index(up)
        F_set = setup_forces(model)
        f_prev = -np.inf
        for _ in range(int(T_up / dt) + 1000):  # the ramp is up within T_up: a crossing well before the cap
            tj = t0 + j * dt
            F_bite = F_set[i_up] if bite_force is None else float(
                bite_force(up) if callable(bite_force) else bite_force[up])
            f = F_bite * _ramp(tj, t_up, T_up) + F_set[i_up] * LOAD_CELL_NOISE * rng.standard_normal()
            if f > BITE_FRACTION * F_set[i_up] >= f_prev:
                t_known = tj + delay_steps * dt
                out.append({**base, "t": float(t_known), "source": "load_cell",
                            "t_est": float(t_known - delay_steps * dt - BITE_FRACTION * T_set)})
                break
            f_prev, j = f, j + 1
        lag = rng.uniform(lo, hi) if hi > lo else HMD_LAG_S
        k_sw = math.ceil((t_up - t0) / dt - 1e-9)  # the first sample with the head at the stand
        t_known = t0 + (k_sw + max(1, int(round(lag / dt)))) * dt
        nominal = max(1, int(round(HMD_LAG_S / dt))) * dt
        out.append({**base, "t": float(t_known), "source": "hmd", "t_est": float(t_known - nominal),
                    "lag_s": float(lag)})
    return out


def setup_forces(model) -> np.ndarray:
    """Set-up rolling force per stand (N): the design model's steady force with every stand loaded (cached)."""
    key = ("setup_forces",)
    if key not in model.cache:
        tr = trim(model)
        model.cache[key] = np.array([tr.output(f"{s}.rolling_force") for s in model.stands])
    return model.cache[key]


def _transit(model, stand, default):
    """Set-up time (s) a strip end takes through ``stand``'s roll gap (the scenarios' load ramp)."""
    return max(float(gap_transit_s(model, stand)), 1e-3)


def _ramp(t, t0, width):
    r = (t - t0) / width
    return 0.0 if r <= 0.0 else (1.0 if r >= 1.0 else r)


def span_counts(v: np.ndarray, est: bool, low: int, brk: int, half: float, lost: float, br: float):
    """A span's tension counts through the readings ``v`` (the update's rules, all samples at once): the
    indices of the finite readings (a reading that is not finite changes nothing) and after each of them
    ``established`` (a reading ``>= half`` once), ``low_count`` and ``break_count`` (the readings running
    below ``lost`` / ``br`` since established)."""
    v = np.asarray(v, dtype=float)
    k_fin = np.flatnonzero(np.isfinite(v))
    vf = v[k_fin]
    E = np.logical_or.accumulate(vf >= half) | est
    idx = np.arange(vf.size)

    def run(cond, start):
        # the length of the run of True ending at each sample (0 where False), the first run from `start`
        last_false = np.maximum.accumulate(np.where(cond, -1, idx))
        return np.where(last_false >= 0, idx - last_false, start + idx + 1)

    return k_fin, E, run(E & (vf < lost), low), run(E & (vf < br), brk)


class EventDetector:
    """Detected strip configuration of one run (stateful; one call per sample).

    Parameters
    ----------
    model : the design model (set-up knowledge: pass schedule, set points).
    dt : sample time, s.
    delay_steps : measurement delay of the load cells (samples; the sensor model's).
    hmd_lag_s : nominal hot-metal-detector lag, s, in [0.005, 0.020]: what the detection back-dates by.
    rng : numpy Generator for the load-cell noise (default: seeded 0).
    hmd_lag_range_s : ``(lo, hi)``, s: the detectors' actual lag, drawn uniformly per switching
        (default: ``(hmd_lag_s, hmd_lag_s)``, a fixed lag, no draws).
    lag_rng : numpy Generator of the drawn lags (default: seeded 0; used only when ``lo < hi``).

    Attributes
    ----------
    events : list of ``{"event", "signal", "t", "source", "t_est"}`` detections (s): ``bite``,
        ``tail_in`` (a tail enters the roll gap), ``tail_out`` (the stand is empty), ``gap_filled``,
        ``gap_lost``, ``strip_break``, ``entry_tension_on/lost``, ``exit_tension_on/lost``.
    hmd_lags : ``{"channel", "k_switch", "lag_s", "k_delivered"}`` per switching of a detector
        (``channel`` a stand name, ``entry`` or ``exit``; ``k_switch`` the sample (index of the run)
        at which the strip end arrived, ``lag_s`` the drawn lag, s, ``k_delivered`` the sample at
        which the detection saw it).
    """

    def __init__(self, model, dt: float, delay_steps: int = 1, hmd_lag_s: float = HMD_LAG_S, rng=None,
                 hmd_lag_range_s=None, lag_rng=None):
        lo_ok, hi_ok = HMD_LAG_RANGE_S
        if not (lo_ok <= hmd_lag_s <= hi_ok):
            raise ParameterError(f"hmd_lag_s={hmd_lag_s!r} out of range; valid [{lo_ok:g}, {hi_ok:g}] s")
        lo, hi = (hmd_lag_s, hmd_lag_s) if hmd_lag_range_s is None else (float(v) for v in hmd_lag_range_s)
        if not (lo_ok <= lo <= hi <= hi_ok):
            raise ParameterError(f"hmd_lag_range_s={hmd_lag_range_s!r} out of range; valid lo <= hi in "
                                 f"[{lo_ok:g}, {hi_ok:g}] s")
        self.model = model
        self.dt = float(dt)
        self.stands = tuple(model.stands)
        self.gaps = tuple(model.mill.gaps)
        self.F_set = setup_forces(model)
        self.hmd_lag_steps = max(1, int(round(hmd_lag_s / dt)))
        self.hmd_lag_s = self.hmd_lag_steps * self.dt  # nominal lag, known to the detector
        self.lag_range_s = (lo, hi)
        self.lag_rng = lag_rng if lag_rng is not None else np.random.default_rng(0)
        self.hmd_lags: list[dict] = []
        self._k = 0  # samples sensed
        self.delay = int(delay_steps)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        r = model.schedule_index
        self.i_load = np.array([r(f"{s}.load") for s in self.stands])
        self.i_ff = np.array([r(f"{s}.force_factor") for s in self.stands])
        self.i_wref = np.array([r(f"{s}.omega_ref") for s in self.stands])
        self.i_pres = np.array([r(f"{g.name}.present") for g in self.gaps], dtype=int)
        self.i_lff = np.array([r(f"{g.name}.looper_ff") for g in self.gaps], dtype=int)
        self.i_entry, self.i_exit = r("entry_tension"), r("exit_tension")
        self.i_speed_loop = r("speed_loop")
        # set-up transit times of a strip end through each roll gap: the detected load ramps
        self.T_bite = np.array([_transit(model, s, BITE_RAMP_S) for s in self.stands])
        self.T_tail = np.array([_transit(model, s, TAIL_RAMP_S) for s in self.stands])
        # per-run constants of the sample's detection (the same products the thresholds are written as)
        self._noise_scale = LOAD_CELL_NOISE * self.F_set  # N: the load cells' noise level per stand
        self._bite_force_list = (BITE_FRACTION * self.F_set).tolist()  # N: a head's threshold per stand
        self._tail_force_list = (TAIL_FRACTION * self.F_set).tolist()  # N: a tail's threshold per stand
        # N: per gap, the tension thresholds of the detection (established, lost, broken)
        self._sigma_half = [0.5 * g.sigma_ref for g in self.gaps]
        self._sigma_lost = [TENSION_LOST_FRACTION * g.sigma_ref for g in self.gaps]
        self._sigma_break = [BREAK_FRACTION * g.sigma_ref for g in self.gaps]
        self._i_load_list = self.i_load.tolist()
        self._i_hmd = np.concatenate([self.i_load, [self.i_entry, self.i_exit]]).astype(int)  # detector channels
        # the thresholds as columns, for the tests over many samples at once (advance_quiet)
        self._bite_col = (BITE_FRACTION * self.F_set)[:, None]
        self._tail_col = (TAIL_FRACTION * self.F_set)[:, None]
        self.base = model.nominal_schedule.copy()
        self.started = False
        self.events: list[dict] = []

    # ------------------------------------------------------------------ sensors
    def sense(self, force_true: np.ndarray, p_true: np.ndarray) -> None:
        """Feed one sample of the true rolling forces (N, per stand) and the true strip presence.

        The detector applies its own sensor models: load-cell noise and delay, the
        HMD lag.  Nothing else of ``p_true`` is used.
        """
        f = np.asarray(force_true, dtype=float) + self._noise_scale * self.rng.standard_normal(self.F_set.size)
        v = p_true[self._i_hmd]
        if not self.started:  # the detectors see the strip the moment it arrives or leaves (then lag)
            self._hmd, self._v_prev = v > 0.5, v
        raw_prev = self._hmd
        self._hmd = np.where(self._hmd, ~(v < self._v_prev - 1e-9), v > self._v_prev + 1e-9)
        self._v_prev = v
        if not self.started:
            self._f_line = [f] * (self.delay + 1)
            self._h_out = self._hmd.copy()  # what the detectors deliver
            self._h_due = [[] for _ in range(self._hmd.size)]  # per channel: (sample due, value) in order
        self._f_line.append(f)
        self._f_line.pop(0)
        k = self._k
        lo, hi = self.lag_range_s
        switched = [c for c, (a, b) in enumerate(zip(self._hmd.tolist(), raw_prev.tolist())) if a != b]
        for c in switched if self.started else ():
            lag = self.lag_rng.uniform(lo, hi) if hi > lo else self.hmd_lag_s
            steps = max(1, int(round(lag / self.dt)))
            self._h_due[c].append((k + steps, bool(self._hmd[c])))
            self.hmd_lags.append({"channel": self._channel(c), "k_switch": k, "lag_s": float(lag),
                                  "k_delivered": k + steps})
        if any(self._h_due):
            for c, due in enumerate(self._h_due):  # in order of the switchings: a later one waits for the earlier
                while due and due[0][0] <= k:
                    self._h_out[c] = due.pop(0)[1]
        self._h_line = [self._h_out.copy()]
        self._k = k + 1

    def _channel(self, c: int) -> str:
        n = len(self.stands)
        return self.stands[c] if c < n else ("entry" if c == n else "exit")

    # ------------------------------------------------------------------ detection
    def _init_state(self):
        f, h = self._f_line[0], self._h_line[0]
        n = len(self.stands)
        self.holding = f > BITE_FRACTION * self.F_set  # strip in the roll gap
        self.lam0 = self.holding.astype(float)  # detected load at the last edge
        self.t_edge = np.full(n, -np.inf)
        self.dir = np.zeros(n, dtype=int)  # +1 head ramping in, -1 tail ramping out, 0 steady
        self.f_prev = f.copy()
        self.entry, self.exit = bool(h[n]), bool(h[n + 1])
        self.t_entry = self.t_exit = -np.inf
        self.h_prev = h.copy()
        self.present = np.array([self.holding[j] and self.holding[j + 1] for j in range(len(self.gaps))], dtype=bool)
        self.t_pres = np.full(len(self.gaps), -np.inf)
        self.established = self.present.copy()
        self.low_count = np.zeros(len(self.gaps), dtype=int)
        self.break_count = np.zeros(len(self.gaps), dtype=int)
        self.broken = np.zeros(len(self.gaps), dtype=bool)  # a detected strip break, until a stand empties
        self.t_break_est = np.full(len(self.gaps), np.nan)
        self.started = True

    def _lam(self, i, t):
        if self.dir[i] > 0:
            return min(1.0, self.lam0[i] + (t - self.t_edge[i]) / self.T_bite[i])
        if self.dir[i] < 0:
            return max(0.0, self.lam0[i] - (t - self.t_edge[i]) / self.T_tail[i])
        return self.lam0[i]

    def _event(self, event, signal, t, source, t_est=None):
        self.events.append({"event": event, "signal": signal, "t": float(t), "source": source,
                            "t_est": float(t if t_est is None else t_est)})

    def update(self, t: float, y: np.ndarray, y_names, omega_ref: np.ndarray, speed_loop: float = 1.0) -> np.ndarray:
        """The detected schedule at sample time ``t`` (s) from the readings ``y`` (names ``y_names``).

        Parameters
        ----------
        t : sample time, s.
        y : the drive's readings (delayed; NaN = missing), used for the tension load cells.
        y_names : names of ``y``.
        omega_ref : the automation's motor-speed references per stand (rad/s).
        speed_loop : design configuration of the basic speed loops (1 on, 0 off).

        Returns
        -------
        numpy.ndarray : schedule vector, layout of ``model.schedule_names``.
        """
        if y_names is not getattr(self, "_y_names_given", None) and getattr(self, "_y_names", None) != tuple(y_names):
            names = list(y_names)
            self._y_names = tuple(y_names)
            self._y_names_given = y_names  # the same names object next sample: no look-up again
            self._i_sig = np.array([names.index(f"{g.name}.tension") if f"{g.name}.tension" in names else -1
                                    for g in self.gaps], dtype=int)
            self._sig_all = bool((self._i_sig >= 0).all())  # every gap has its tension reading
        y = np.asarray(y, dtype=float)
        sig = (y[self._i_sig] if self._sig_all else np.where(self._i_sig >= 0, y[self._i_sig], np.nan)).tolist()
        if not self.started:
            self._init_state()
        f, h = self._f_line[0], self._h_line[0]
        n = len(self.stands)
        # per stand, as Python numbers: the load cell's threshold crossings and the detector's edges
        fl, fpl, hl, hpl = f.tolist(), self.f_prev.tolist(), h.tolist(), self.h_prev.tolist()
        bite_force, tail_force = self._bite_force_list, self._tail_force_list
        ramping = self.dir.tolist()
        for i in range(n):
            cell_up = fl[i] > bite_force[i] >= fpl[i]
            cell_down = fl[i] < tail_force[i] <= fpl[i]
            hmd_up, hmd_down = hl[i] and not hpl[i], hpl[i] and not hl[i]
            if not (ramping[i] or cell_up or cell_down or hmd_up or hmd_down):
                continue  # a steady stand without an edge: nothing changes
            s = self.stands[i]
            lam = self._lam(i, t)
            if self.dir[i] < 0 and lam <= 0.0:  # the tail has passed the roll gap (set-up transit time)
                self.dir[i], self.lam0[i], self.holding[i] = 0, 0.0, False
                self._event("tail_out", f"{s}.load", t, "transit")
            elif self.dir[i] > 0 and lam >= 1.0:
                self.dir[i], self.lam0[i] = 0, 1.0
            if (cell_up or hmd_up) and not self.holding[i]:
                # back-dated to the estimated arrival: the detector's nominal lag, or the load cell's
                # delay plus the part of the set-up ramp before the threshold
                back = self.delay * self.dt + BITE_FRACTION * self.T_bite[i] if cell_up else self.hmd_lag_s
                self.holding[i], self.dir[i], self.lam0[i], self.t_edge[i] = True, 1, 0.0, t - back
                self._event("bite", f"{s}.load", t, "load_cell" if cell_up else "hmd", t - back)
            elif (cell_down or hmd_down) and self.holding[i] and self.dir[i] >= 0:
                back = self.delay * self.dt + (1 - TAIL_FRACTION) * self.T_tail[i] if cell_down else self.hmd_lag_s
                self.lam0[i] = self._lam(i, t - back) if self.dir[i] > 0 else 1.0
                self.dir[i], self.t_edge[i] = -1, t - back
                self._event("tail_in", f"{s}.load", t, "load_cell" if cell_down else "hmd", t - back)
        self.f_prev = f.copy()
        t_h = t - self.hmd_lag_s
        if hl[n] != hpl[n]:
            self.entry, self.t_entry = bool(hl[n]), t_h
            self._event("entry_tension_" + ("on" if hl[n] else "lost"), "entry_tension", t, "hmd", t_h)
        if hl[n + 1] != hpl[n + 1]:
            self.exit, self.t_exit = bool(hl[n + 1]), t_h
            self._event("exit_tension_" + ("on" if hl[n + 1] else "lost"), "exit_tension", t, "hmd", t_h)
        self.h_prev = h.copy()
        for j, g in enumerate(self.gaps):
            if self.present[j] and math.isfinite(sig[j]):
                if sig[j] >= self._sigma_half[j]:
                    self.established[j] = True
                low = self.established[j] and sig[j] < self._sigma_lost[j]
                self.low_count[j] = self.low_count[j] + 1 if low else 0
                brk = self.established[j] and sig[j] < self._sigma_break[j]
                self.break_count[j] = self.break_count[j] + 1 if brk else 0
                if self.low_count[j] >= TENSION_LOST_SAMPLES and self.dir[j] < 0:
                    # the span has lost its tension while the upstream stand's tail was passing:
                    # the tail is out (earlier than the set-up transit said)
                    self.dir[j], self.lam0[j], self.holding[j] = 0, 0.0, False
                    self._event("tail_out", f"{self.stands[j]}.load", t, "tension_load_cell")
                elif (self.break_count[j] >= TENSION_LOST_SAMPLES and self.dir[j] >= 0 and self.dir[j + 1] >= 0
                      and h[j] and h[j + 1] and self.holding[j] and self.holding[j + 1]):
                    # the tension collapsed while both stands' detectors see metal and no strip end is
                    # passing either roll gap: the strip has parted in the span
                    self.broken[j] = True
                    self.t_break_est[j] = t - break_detection_delay_s(self.dt, self.delay)
                    self._event("strip_break", f"{g.name}.present", t, "tension_load_cell", self.t_break_est[j])
            if self.broken[j] and not (self.holding[j] and self.holding[j + 1]):
                self.broken[j] = False  # a stand is empty: the next strip may fill the gap again
            pres = bool(self.holding[j] and self.holding[j + 1] and not self.broken[j])
            if pres != self.present[j]:
                # filled: from the downstream stand's estimated bite (the looper ramp starts there)
                self.present[j], self.t_pres[j] = pres, min(t, self.t_edge[j + 1]) if pres else t
                self.established[j], self.low_count[j], self.break_count[j] = False, 0, 0
                self._event("gap_filled" if pres else "gap_lost", f"{g.name}.present", t,
                            "strip_break" if self.broken[j] else "stands", self.t_pres[j])
        return self._schedule(t, omega_ref, speed_loop)

    def _schedule(self, t, omega_ref, speed_loop):
        p = self.base.copy()
        for i, row in enumerate(self._i_load_list):
            p[row] = self._lam(i, t)
        p[self.i_ff] = 1.0
        p[self.i_wref] = omega_ref
        for j in range(len(self.gaps)):
            p[self.i_pres[j]] = float(self.present[j])
            p[self.i_lff[j]] = _ramp(t, self.t_pres[j], LOOPER_RAMP_S) if self.present[j] else 0.0
        p[self.i_entry] = (_ramp(t, self.t_entry, BITE_RAMP_S) if self.entry
                           else 1.0 - _ramp(t, self.t_entry, TAIL_RAMP_S))
        p[self.i_exit] = (_ramp(t, self.t_exit, BITE_RAMP_S) if self.exit
                          else 1.0 - _ramp(t, self.t_exit, TAIL_RAMP_S))
        p[self.i_speed_loop] = speed_loop
        return p

    def advance_quiet(self, force_true: np.ndarray, p_true: np.ndarray, t: np.ndarray, y: np.ndarray) -> int:
        """:meth:`sense` and :meth:`update` of the next samples at once, as long as the detection sees
        nothing on them (no threshold crossed, no detector switching or delivered, no ramp ending, no
        span's tension lost or broken): the state afterwards is the one those calls would leave (the
        load cells' noise drawn in the same order, the tension counts, the delay lines), and
        :meth:`update` would have returned :meth:`schedule_ahead` on each.

        Parameters
        ----------
        force_true : the true rolling forces per stand and sample, N, ``(n_stands, n)``.
        p_true : the true schedule per sample, ``(np, n)`` (its strip presence reaches the detectors).
        t : the sample times, s, ``(n,)``.
        y : the readings per sample as delivered, ``(len(y_names), n)`` (the names of the last update).

        Returns
        -------
        int : how many of the samples were passed (0 .. n); the next one needs :meth:`sense` and
        :meth:`update`.
        """
        n = t.size
        if not self.started or n == 0:
            return 0
        ns = self.F_set.size
        rng = self.rng
        state = rng.bit_generator.state
        F = force_true + self._noise_scale[:, None] * rng.standard_normal((n, ns)).T
        # the generator now stands after the n samples' noise: set back and drawn again below only where
        # fewer are passed (the draws are sequential, so the first m of them are the m samples' noise)
        quiet = np.ones(n, dtype=bool)
        # the hot-metal detectors: no switching, nothing due to be delivered
        V = p_true[self._i_hmd]
        Vp = np.concatenate([self._v_prev[:, None], V[:, :-1]], axis=1)
        sw = np.where(self._hmd[:, None], V < Vp - 1e-9, V > Vp + 1e-9)
        quiet &= ~sw.any(axis=0)
        due = [d[0][0] for d in self._h_due if d]
        if due:
            quiet &= self._k + np.arange(n) < min(due)
        # the load cells (delayed): no threshold crossed, no ramp ending
        S = np.concatenate([np.array(self._f_line).T, F], axis=1)
        D, Dp = S[:, 1:n + 1], S[:, :n]
        bite, tail = self._bite_col, self._tail_col
        quiet &= ~(((D > bite) & (bite >= Dp)) | ((D < tail) & (tail <= Dp))).any(axis=0)
        for i in np.flatnonzero(self.dir).tolist():  # the stands whose load ramps (the operations of _lam)
            if self.dir[i] > 0:
                quiet &= ~(np.minimum(1.0, self.lam0[i] + (t - self.t_edge[i]) / self.T_bite[i]) >= 1.0)
            else:
                quiet &= ~(np.maximum(0.0, self.lam0[i] - (t - self.t_edge[i]) / self.T_tail[i]) <= 0.0)
        m = int(np.argmin(quiet)) if not quiet.all() else n
        # the spans: nothing changes while the counts stay below their thresholds
        h = self._h_line[0]
        counts = []
        m_quiet = m
        for j in range(len(self.gaps)):
            pres = bool(self.holding[j] and self.holding[j + 1] and not self.broken[j])
            if pres != bool(self.present[j]) or (self.broken[j] and not (self.holding[j] and self.holding[j + 1])):
                rng.bit_generator.state = state
                return 0  # the next update changes the span (never met after an update: kept for safety)
            est, low, brk = bool(self.established[j]), int(self.low_count[j]), int(self.break_count[j])
            i_y = int(self._i_sig[j])
            if self.present[j] and i_y >= 0 and m:
                v = y[i_y, :m]
                if est and (v >= self._sigma_break[j]).all():
                    # the common case, an established tension above the break threshold (so above the lost
                    # one too) on every sample: no count runs, nothing changes (span_counts would give so)
                    counts.append((True, 0, 0))
                    continue
                may_break = (self.dir[j] >= 0 and self.dir[j + 1] >= 0 and bool(h[j]) and bool(h[j + 1])
                             and self.holding[j] and self.holding[j + 1])
                k_fin, E, Lo, Br = span_counts(v, est, low, brk, self._sigma_half[j], self._sigma_lost[j],
                                                self._sigma_break[j])
                hit = np.zeros(k_fin.size, dtype=bool)
                if self.dir[j] < 0:
                    hit |= Lo >= TENSION_LOST_SAMPLES
                if may_break:
                    hit |= Br >= TENSION_LOST_SAMPLES
                if hit.any():  # the update of that sample changes the span: passed up to it
                    m = int(k_fin[int(np.argmax(hit))])
                    k_fin, E, Lo, Br = k_fin[k_fin < m], E[k_fin < m], Lo[k_fin < m], Br[k_fin < m]
                if k_fin.size:
                    est, low, brk = bool(E[-1]), int(Lo[-1]), int(Br[-1])
            counts.append((est, low, brk))
        if m < m_quiet:  # a later span stopped early: the earlier spans' counts over the m samples passed
            counts = []
            for j in range(len(self.gaps)):
                est, low, brk = bool(self.established[j]), int(self.low_count[j]), int(self.break_count[j])
                i_y = int(self._i_sig[j])
                if self.present[j] and i_y >= 0 and m:
                    k_fin, E, Lo, Br = span_counts(y[i_y, :m], est, low, brk, self._sigma_half[j],
                                                    self._sigma_lost[j], self._sigma_break[j])
                    if k_fin.size:
                        est, low, brk = bool(E[-1]), int(Lo[-1]), int(Br[-1])
                counts.append((est, low, brk))
        if m < n:  # the load cells' noise of the samples passed only
            rng.bit_generator.state = state
            if m:
                rng.standard_normal((m, ns))
        if m == 0:
            return 0
        for j, (est, low, brk) in enumerate(counts):
            self.established[j], self.low_count[j], self.break_count[j] = est, low, brk
        line = S[:, m:m + self.delay + 1]
        self._f_line = list(line.T.copy())  # the delay line: one vector per sample (rows of a fresh copy)
        self.f_prev = S[:, m].copy()
        self._v_prev = V[:, m - 1].copy()
        self._h_line = [self._h_out.copy()]
        self._k += m
        return m

    def next_known(self, t: np.ndarray, p_true: np.ndarray) -> int:
        """The first of the next samples at which the detection is known to act before it reads them, or
        ``n``: a hot-metal detector switching on the true strip presence (its delivery is then due,
        after the lag drawn at that sample), a detector's delivery due, or a stand's tail ramp ending
        (the set-up transit over: ``tail_out``).  What the load cells' noisy forces and the tension
        readings will show is not known ahead; the detector is not changed.

        Parameters
        ----------
        t : the sample times, s, ``(n,)`` (the samples the next :meth:`sense` calls get).
        p_true : the true schedule per sample, ``(np, n)``.

        Returns
        -------
        int : the index into ``t`` of the first such sample (0 .. n).
        """
        t = np.asarray(t, dtype=float)
        n = t.size
        if not self.started or n == 0:
            return n
        first = n
        V = p_true[self._i_hmd]
        Vp = np.concatenate([self._v_prev[:, None], V[:, :-1]], axis=1)
        sw = np.where(self._hmd[:, None], V < Vp - 1e-9, V > Vp + 1e-9).any(axis=0)
        if sw.any():
            first = int(np.argmax(sw))
        due = [d[0][0] for d in self._h_due if d]
        if due:
            first = min(first, max(0, min(due) - self._k))
        for i in np.flatnonzero(self.dir < 0).tolist():  # the operations of _lam
            ended = np.maximum(0.0, self.lam0[i] - (t - self.t_edge[i]) / self.T_tail[i]) <= 0.0
            if ended.any():
                first = min(first, int(np.argmax(ended)))
        return first

    def schedule_ahead(self, t: np.ndarray, omega_ref: np.ndarray, speed_loop: float = 1.0) -> np.ndarray:
        """The schedules :meth:`update` would return at the sample times ``t`` if it detected nothing
        new until then (the load, looper and boundary ramps running on), without changing the detector.

        Parameters
        ----------
        t : sample times, s, shape ``(n,)``.
        omega_ref : the automation's motor-speed references per stand and sample (rad/s), ``(n_stands, n)``.
        speed_loop : as for :meth:`update`.

        Returns
        -------
        numpy.ndarray, shape ``(np, n)``: per sample the schedule vector, the same numbers as
        :meth:`update`'s (the same operations on each sample's time).
        """
        t = np.asarray(t, dtype=float)
        if not self.started:
            raise RuntimeError("EventDetector.schedule_ahead before the first update")

        P = np.repeat(self.base[:, None], t.size, axis=1)
        for i, row in enumerate(self._i_load_list):
            if self.dir[i] > 0:
                P[row] = np.minimum(1.0, self.lam0[i] + (t - self.t_edge[i]) / self.T_bite[i])
            elif self.dir[i] < 0:
                P[row] = np.maximum(0.0, self.lam0[i] - (t - self.t_edge[i]) / self.T_tail[i])
            else:
                P[row] = self.lam0[i]
        P[self.i_ff] = 1.0
        P[self.i_wref] = omega_ref
        # the ramps of the gaps holding strip (their looper feedforward) and of the boundary tensions as the rows
        # of one array, each sample's ``(t - t0) / width`` clipped to [0, 1] (the operations of _ramp)
        pres = np.flatnonzero(self.present)
        t0 = np.concatenate([self.t_pres[pres], [self.t_entry, self.t_exit]])
        width = np.concatenate([np.full(pres.size, LOOPER_RAMP_S), [BITE_RAMP_S if self.entry else TAIL_RAMP_S,
                                                                    BITE_RAMP_S if self.exit else TAIL_RAMP_S]])
        r = (t[None, :] - t0[:, None]) / width[:, None]
        R = np.where(r <= 0.0, 0.0, np.where(r >= 1.0, 1.0, r))
        P[self.i_pres] = self.present[:, None]  # 1.0 where the gap holds strip, else 0.0
        P[self.i_lff] = 0.0
        P[self.i_lff[pres]] = R[:pres.size]
        P[self.i_entry] = R[-2] if self.entry else 1.0 - R[-2]
        P[self.i_exit] = R[-1] if self.exit else 1.0 - R[-1]
        P[self.i_speed_loop] = speed_loop
        return P

    def first(self, event: str, signal: str) -> float | None:
        """Time (s) of the first detection of ``event`` on ``signal`` (None: not detected)."""
        for e in self.events:
            if e["event"] == event and e["signal"] == signal:
                return e["t"]
        return None
