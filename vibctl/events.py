"""Strip events from measurements: the *detected* schedule of a run under field conditions.

A drive does not know the true schedule (strip presence, load ramps, force factors).
:class:`EventDetector` builds a schedule vector with the layout of the true one from
set-up knowledge (the pass schedule: set-up rolling forces, ramp times, the
nominal force factor 1) and from signals a mill has:

* **roll-force load cells** on every stand (``LOAD_CELL_NOISE`` = 0.5 % of the set-up
  force, white, seeded; the same measurement delay as the drive's readings): a
  stand is *loaded* from the sample its force rises above ``BITE_FRACTION`` (50 %) of
  the set-up force (head bite) until it falls below ``TAIL_FRACTION`` (30 %, tail-out);
* **tension load cells** of the loopers (the drive's ``G.tension`` readings): a gap
  whose strip has been established (tension above half its set point since it filled)
  loses its strip when the reading stays below ``TENSION_LOST_FRACTION`` (20 %) of the
  set point for ``TENSION_LOST_SAMPLES`` (3) samples (tail-out seen from the gap);
* **hot-metal detectors** (HMD) at every stand and at the mill's entry and exit
  (the boundary tensions): a presence signal that switches when the strip arrives
  (head: the load starts to rise) or leaves (tail: the load starts to fall), delivered
  with a detection lag of ``HMD_LAG_S`` = 10 ms (optical HMDs respond in 5-20 ms).
  They are the only source for the boundary tensions and the back-up for the stands.

A change of a stand's state is taken from whichever source sees it first.  A gap
holds strip while both of its stands are loaded and its tension has not been lost;
the detected ramps are the set-up ramps (:mod:`vibctl.scenarios`) started at the
detection time; ``force_factor`` stays at its set-up value 1; ``omega_ref`` is the
speed reference the automation itself commands, ``speed_loop`` the design
configuration, ``excitation`` its set-up value.

Examples
--------
>>> from vibctl.model import build_model
>>> from vibctl.presets import load_preset
>>> m = build_model(load_preset("csp-f2-f4"))
>>> det = EventDetector(m, dt=1e-3)
>>> det.hmd_lag_steps
10
"""
from __future__ import annotations

import numpy as np

from .scenarios import BITE_RAMP_S, LOOPER_RAMP_S, TAIL_RAMP_S

__all__ = ["EventDetector", "HMD_LAG_S", "LOAD_CELL_NOISE", "BITE_FRACTION", "TAIL_FRACTION"]

HMD_LAG_S = 0.010  # s: hot-metal-detector detection lag (documented range 5-20 ms)
LOAD_CELL_NOISE = 0.005  # relative to the set-up rolling force
BITE_FRACTION = 0.5
TAIL_FRACTION = 0.3
TENSION_LOST_FRACTION = 0.2
TENSION_LOST_SAMPLES = 3


def _ramp(t, t0, width):
    r = (t - t0) / width
    return 0.0 if r <= 0.0 else (1.0 if r >= 1.0 else r)


class EventDetector:
    """Detected strip configuration of one run (stateful; one call per sample).

    Parameters
    ----------
    model : the design model (set-up knowledge: pass schedule, set points).
    dt : sample time, s.
    delay_steps : measurement delay of the load cells (samples; the sensor model's).
    hmd_lag_s : hot-metal-detector lag, s, in [0.005, 0.020].
    rng : numpy Generator for the load-cell noise (default: seeded 0).

    Attributes
    ----------
    events : list of ``{"event", "signal", "t", "source"}`` detections (``t`` in s).
    """

    def __init__(self, model, dt: float, delay_steps: int = 1, hmd_lag_s: float = HMD_LAG_S, rng=None):
        from .params import ParameterError

        if not (0.005 <= hmd_lag_s <= 0.020):
            raise ParameterError(f"hmd_lag_s={hmd_lag_s!r} out of range; valid [0.005, 0.020] s")
        self.model = model
        self.dt = float(dt)
        self.stands = tuple(model.stands)
        self.gaps = tuple(model.mill.gaps)
        self.F_set = np.array([model.passes[s].P for s in self.stands])
        self.hmd_lag_steps = max(1, int(round(hmd_lag_s / dt)))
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
        self.base = model.nominal_schedule.copy()
        self.started = False
        self.events: list[dict] = []

    # ------------------------------------------------------------------ sensors
    def sense(self, force_true: np.ndarray, p_true: np.ndarray) -> None:
        """Feed one sample of the true rolling forces (N, per stand) and the true strip presence.

        The detector applies its own sensor models: load-cell noise and delay, the
        HMD lag.  Nothing else of ``p_true`` is used.
        """
        f = np.asarray(force_true, dtype=float) + LOAD_CELL_NOISE * self.F_set * self.rng.standard_normal(self.F_set.size)
        v = np.concatenate([p_true[self.i_load], [p_true[self.i_entry], p_true[self.i_exit]]])
        if not self.started:  # the detectors see the strip the moment it arrives or leaves (then lag)
            self._hmd, self._v_prev = v > 0.5, v
        self._hmd = np.where(self._hmd, ~(v < self._v_prev - 1e-9), v > self._v_prev + 1e-9)
        self._v_prev = v
        hmd = self._hmd.copy()
        if not self.started:
            self._f_line = [f] * (self.delay + 1)
            self._h_line = [hmd] * (self.hmd_lag_steps + 1)
        self._f_line.append(f)
        self._f_line.pop(0)
        self._h_line.append(hmd)
        self._h_line.pop(0)

    # ------------------------------------------------------------------ detection
    def _init_state(self, y_tension):
        f, h = self._f_line[0], self._h_line[0]
        self.loaded = f > BITE_FRACTION * self.F_set
        self.t_load = np.full(len(self.stands), -np.inf)
        self.entry, self.exit = bool(h[-2]), bool(h[-1])
        self.t_entry = self.t_exit = -np.inf
        self.h_prev = h.copy()
        self.f_prev_loaded = self.loaded.copy()
        self.present = np.array([self.loaded[j] and self.loaded[j + 1] for j in range(len(self.gaps))], dtype=bool)
        self.t_pres = np.full(len(self.gaps), -np.inf)
        self.established = self.present.copy()
        self.low_count = np.zeros(len(self.gaps), dtype=int)
        self.lost = np.zeros(len(self.gaps), dtype=bool)
        self.started = True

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
        if getattr(self, "_y_names", None) != tuple(y_names):
            names = list(y_names)
            self._y_names = tuple(y_names)
            self._i_sig = np.array([names.index(f"{g.name}.tension") if f"{g.name}.tension" in names else -1
                                    for g in self.gaps], dtype=int)
        sig = np.where(self._i_sig >= 0, np.asarray(y, dtype=float)[self._i_sig], np.nan) if self.gaps else np.zeros(0)
        if not self.started:
            self._init_state(sig)
        f, h = self._f_line[0], self._h_line[0]
        n = len(self.stands)
        for i, s in enumerate(self.stands):
            up_f = f[i] > BITE_FRACTION * self.F_set[i]
            down_f = f[i] < TAIL_FRACTION * self.F_set[i]
            h_edge = h[i] != self.h_prev[i]
            if not self.loaded[i] and (up_f or (h_edge and h[i])):
                self._set_load(i, True, t, "load_cell" if up_f else "hmd")
            elif self.loaded[i] and (down_f or (h_edge and not h[i])):
                self._set_load(i, False, t, "load_cell" if down_f else "hmd")
        if h[n] != self.h_prev[n]:
            self.entry, self.t_entry = bool(h[n]), t
            self.events.append({"event": "entry_tension_" + ("on" if h[n] else "lost"), "signal": "entry_tension",
                                "t": float(t), "source": "hmd"})
        if h[n + 1] != self.h_prev[n + 1]:
            self.exit, self.t_exit = bool(h[n + 1]), t
            self.events.append({"event": "exit_tension_" + ("on" if h[n + 1] else "lost"), "signal": "exit_tension",
                                "t": float(t), "source": "hmd"})
        self.h_prev = h.copy()
        for j, g in enumerate(self.gaps):
            both = bool(self.loaded[j] and self.loaded[j + 1])
            if not both:
                self.lost[j] = False
                self.established[j] = False
            elif self.present[j] and np.isfinite(sig[j]):
                if sig[j] >= 0.5 * g.sigma_ref:
                    self.established[j] = True
                if self.established[j] and sig[j] < TENSION_LOST_FRACTION * g.sigma_ref:
                    self.low_count[j] += 1
                else:
                    self.low_count[j] = 0
                if self.low_count[j] >= TENSION_LOST_SAMPLES:
                    self.lost[j] = True
            pres = both and not self.lost[j]
            if pres != self.present[j]:
                self.present[j], self.t_pres[j] = pres, t
                src = "tension_load_cell" if self.lost[j] else "stands"
                self.events.append({"event": "gap_filled" if pres else "gap_lost", "signal": f"{g.name}.present",
                                    "t": float(t), "source": src})
        return self._schedule(t, omega_ref, speed_loop)

    def _set_load(self, i, on, t, source):
        self.loaded[i], self.t_load[i] = on, t
        self.events.append({"event": "bite" if on else "tail_out", "signal": f"{self.stands[i]}.load",
                            "t": float(t), "source": source})

    def _schedule(self, t, omega_ref, speed_loop):
        p = self.base.copy()
        for i in range(len(self.stands)):
            p[self.i_load[i]] = (_ramp(t, self.t_load[i], BITE_RAMP_S) if self.loaded[i]
                                 else 1.0 - _ramp(t, self.t_load[i], TAIL_RAMP_S))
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

    def first(self, event: str, signal: str) -> float | None:
        """Time (s) of the first detection of ``event`` on ``signal`` (None: not detected)."""
        for e in self.events:
            if e["event"] == event and e["signal"] == signal:
                return e["t"]
        return None
