"""The operating envelope of a run: the checks that keep a wrecked mill from being called ``ok``.

A run can stay finite and its controller can report no failure while the mill is far from where a
mill engineer would let it be: a roll turning backwards, a stand off its speed, a tension far off
its set point, a drive held at its torque limit.  Each check below is a named status with its
threshold; :func:`envelope_events` returns the checks a run fails, each with the first time it
fired, and the simulator names the run by the worst of them (see ``STATUS_SEVERITY`` in
:mod:`vibctl.loop.simulate`).

==========================  ==============================================================  =========
status                      fires when                                                      threshold
==========================  ==============================================================  =========
``roll_reversed``           a stand's roll speed falls below ``-ROLL_REVERSED_FRACTION``    2 %
                            of its set speed (the roll turns backwards)
``speed_off``               a loaded stand's roll speed (strip in its gap, no strip end     50 %,
                            crossing it), its mean over the last ``TREND_S`` (0.1 s),       50 ms
                            stays off its set speed by more than ``SPEED_BAND`` for
                            ``SPEED_HOLD_S`` or longer
``tension_out_of_band``     the tension of a threaded span (strip in both stands, no strip  x0.5-x2,
                            end crossing either roll gap), its mean over the last           50 ms
                            ``TREND_S``, stays outside ``TENSION_BAND`` times its set
                            point for ``TENSION_HOLD_S``, once the span is established
                            (inside the band for ``ESTABLISHED_S``, 0.1 s, since it
                            threaded)
``torque_saturated``        a drive's torque reference sits at its limit ``T_M_max``        20 % of
                            (within ``SATURATION_MARGIN``) for more than                    the run
                            ``SATURATION_SHARE`` of the run's samples
==========================  ==============================================================  =========

The set speed of a stand is its roll speed at the run's trim (the speed loops hold it); the set
tension of a span is the span's ``sigma_ref``.

A run whose shaft torque oscillates and grows without tripping any of these checks (a drive-train
mode the loop destabilises, held at a limit cycle by the strip's nonlinearities) is
``oscillation_growing`` (:func:`oscillation_events`): a stand's shaft-torque RMS (the motor-side shaft's, ``S.motor_shaft_torque``, on a plant with a
second shaft mode) above
``OSC_CORNER_HZ`` (30 Hz, 4th-order Butterworth high-pass, forward-backward, per window) over the
run's last ``OSC_WINDOW_S`` (0.5 s) more than ``OSC_GROWTH`` (3) times that over its first
(after the first ``OSC_DROP_S``, 0.1 s, of the run), above ``OSC_FLOOR_NM`` (100 kN m), and not
decaying within the last window (its second half's RMS at least ``OSC_HOLD`` (0.8) of its first
half's): a ring-down after an event is not a growing oscillation.

A command beyond what the actuator can do is clipped to its range before it reaches the plant
(:class:`ActuatorRange`) and counted; a run with any clipped command is ``command_clipped``:

=========================  ========================================================================
input                      range
=========================  ========================================================================
``S.torque_trim``          ``+-2 T_M_max`` of the stand (the torque reference, the speed loop's
                           part plus the trim, is limited to ``+-T_M_max``: a larger trim can
                           never act)
``S.speed_trim``           ``+-SPEED_TRIM_RANGE`` (20 %) of the stand's speed reference
``G.looper_torque``        ``+-T_lp_max`` of the span's looper motor
=========================  ========================================================================  A slack strip (tension at zero) is the separate,
more specific ``strip_slack`` status of :func:`vibctl.loop.simulate.slack_events`.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy.signal import butter, filtfilt

__all__ = ["envelope_events", "oscillation_events", "OSC_CORNER_HZ", "OSC_WINDOW_S", "OSC_DROP_S", "OSC_GROWTH",
           "OSC_FLOOR_NM", "OSC_HOLD", "span_threaded", "ActuatorRange", "SPEED_TRIM_RANGE", "ENVELOPE_STATUSES", "ROLL_REVERSED_FRACTION", "SPEED_BAND", "SPEED_HOLD_S",
           "TENSION_BAND", "TENSION_HOLD_S", "TREND_S", "ESTABLISHED_S", "SATURATION_MARGIN", "SATURATION_SHARE"]

ENVELOPE_STATUSES = ("roll_reversed", "speed_off", "tension_out_of_band", "torque_saturated")
ROLL_REVERSED_FRACTION = 0.02  # of the set speed
SPEED_BAND = 0.5  # relative deviation from the set speed: the one-stand published mill (csp-f3) dips by up
# to 35 % (0.1 s mean) on impact's 10 % force step under the shipped drive-side designs (20 % under pi)
SPEED_HOLD_S = 0.05  # s
TENSION_BAND = (0.5, 2.0)  # times the set tension
TENSION_HOLD_S = 0.05  # s
SATURATION_MARGIN = 1e-3  # relative to the torque limit
SATURATION_SHARE = 0.2  # of the run's samples
SPEED_TRIM_RANGE = 0.2  # of the speed reference
OSC_CORNER_HZ = 30.0  # Hz: the growing-oscillation check's high-pass (above the torsional modes' 8-20 Hz)
OSC_WINDOW_S = 0.5  # s: its first and last windows
OSC_DROP_S = 0.1  # s: the start of the run left out (the loop settling from the trim)
OSC_GROWTH = 3.0  # the last window's RMS over the first's
OSC_FLOOR_NM = 1.0e5  # N m: the last window's RMS at least this (2-5 % of a stand's rated torque)
OSC_HOLD = 0.8  # the last window's second half against its first half: not a ring-down
TREND_S = 0.1  # s: the speed and tension checks read the mean over the last TREND_S (the torsional and
# tension oscillations, 14-20 Hz, average out; a set-point excursion does not)
ESTABLISHED_S = 0.1  # s in the tension band before a span counts as established after threading


def _trend(x: np.ndarray, n: int) -> np.ndarray:
    """Causal moving mean of ``x`` over ``n`` samples (over the samples so far at the start)."""
    c = np.cumsum(np.concatenate(([0.0], x)))
    k = np.arange(1, x.size + 1)
    lo = np.maximum(k - n, 0)
    return (c[k] - c[lo]) / (k - lo)


class ActuatorRange:
    """The range of every plant input (see the module docstring): ``lo, hi = ActuatorRange(model)(p)``.

    Parameters
    ----------
    model : the simulated plant (:class:`~vibctl.plant.model.MillModel`); its inputs in
        ``model.input_names`` order.
    """

    def __init__(self, model):
        n = len(model.input_names)
        self.lo, self.hi = np.full(n, -np.inf), np.full(n, np.inf)
        speed, ref = [], []
        for i, name in enumerate(model.input_names):
            owner, sig = name.rsplit(".", 1)
            if sig == "torque_trim":
                self.hi[i] = 2.0 * model.mill.stand(owner).T_M_max
            elif sig == "looper_torque":
                self.hi[i] = model.mill.gap(owner).looper.T_lp_max
            elif sig == "speed_trim":
                speed.append(i)
                ref.append(model.schedule_index(f"{owner}.omega_ref"))
            self.lo[i] = -self.hi[i]
        self._speed, self._ref = np.asarray(speed, dtype=int), np.asarray(ref, dtype=int)

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the inputs at the schedule ``p`` (N m, rad/s)."""
        if self._speed.size:
            w = SPEED_TRIM_RANGE * np.abs(p[self._ref])
            self.hi[self._speed], self.lo[self._speed] = w, -w
        return self.lo, self.hi

    def rows(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The bounds at every column of the schedules ``P`` (``(np, n)``) at once: ``(lo, hi)``, ``(nu, n)``
        each, new arrays (each column the numbers :meth:`__call__` gives at that schedule)."""
        n = P.shape[1]
        lo, hi = np.repeat(self.lo[:, None], n, axis=1), np.repeat(self.hi[:, None], n, axis=1)
        if self._speed.size:
            w = SPEED_TRIM_RANGE * np.abs(P[self._ref])
            hi[self._speed], lo[self._speed] = w, -w
        return lo, hi


def _first_held(mask: np.ndarray, n_hold: int) -> int | None:
    """Index of the first sample at which ``mask`` has been true for ``n_hold`` samples in a row."""
    if n_hold <= 1:
        return int(np.argmax(mask)) if mask.any() else None
    k = np.arange(mask.size)
    start = np.maximum.accumulate(np.where(mask, -1, k))  # last sample where mask was false
    run = np.where(mask, k - start, 0)
    hit = run >= n_hold
    return int(np.argmax(hit)) if hit.any() else None


def span_threaded(model, P: np.ndarray, gap) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, whether the span ``gap`` is threaded (strip present, no strip end crossing the roll
    gap of either of its stands), and the last sample before it that was not (-1: none).

    Parameters
    ----------
    model : the simulated plant; P : its schedule per sample; gap : one of ``model.mill.gaps``.
    """
    ends = ((P[model.schedule_index(f"{gap.upstream}.load")] < 1.0 - 1e-9)
            | (P[model.schedule_index(f"{gap.downstream}.load")] < 1.0 - 1e-9))
    threaded = (P[model.schedule_index(f"{gap.name}.present")] > 0.5) & ~ends
    k = np.arange(threaded.size)
    return threaded, np.maximum.accumulate(np.where(threaded, -1, k))


def envelope_events(model, trim, signals: dict, P: np.ndarray, t: np.ndarray) -> list[dict]:
    """The envelope checks a run fails, each once, with the first time it fired.

    Parameters
    ----------
    model : the simulated plant (:class:`~vibctl.plant.model.MillModel`).
    trim : its :class:`~vibctl.plant.trim.Trim` at the run's first sample (the set speeds).
    signals : the run's signals (``F3.omega_L`` in rad/s, ``F2-F3.tension`` in Pa, ``F3.torque_ref``
        in N m).
    P : the true schedule per sample (``model.schedule_names`` x samples).
    t : sample times in s.

    Returns
    -------
    list of dict
        ``{"event", "stand" or "gap", "t", "value", "threshold"}`` per failed check, in the order of
        ``ENVELOPE_STATUSES``; ``value`` is the worst value seen (relative to the set point where the
        threshold is relative).
    """
    if t.size < 2:
        return []
    dt = float(t[1] - t[0])
    hold = lambda s: max(int(round(s / dt)), 1)  # noqa: E731
    found = {k: [] for k in ENVELOPE_STATUSES}
    for s in model.mill.stands:
        w = np.asarray(signals[f"{s.name}.omega_L"], dtype=float)
        w_set = abs(float(trim.output(f"{s.name}.omega_L")))
        if w_set <= 0.0:
            continue
        rev = w < -ROLL_REVERSED_FRACTION * w_set
        if rev.any():
            k = int(np.argmax(rev))
            found["roll_reversed"].append({"event": "roll_reversed", "stand": s.name, "t": float(t[k]),
                                           "value": float(np.min(w) / w_set), "threshold": -ROLL_REVERSED_FRACTION})
        loaded = P[model.schedule_index(f"{s.name}.load")] >= 1.0 - 1e-9
        dev = np.where(loaded, np.abs(_trend(w, hold(TREND_S)) - w_set) / w_set, 0.0)
        k = _first_held(dev > SPEED_BAND, hold(SPEED_HOLD_S))
        if k is not None:
            found["speed_off"].append({"event": "speed_off", "stand": s.name, "t": float(t[k]),
                                       "value": float(np.max(dev)), "threshold": SPEED_BAND})
        T = np.asarray(signals[f"{s.name}.torque_ref"], dtype=float)
        sat = np.abs(T) >= (1.0 - SATURATION_MARGIN) * s.T_M_max
        share = float(np.mean(sat))
        if share > SATURATION_SHARE:
            found["torque_saturated"].append({"event": "torque_saturated", "stand": s.name,
                                              "t": float(t[int(np.argmax(sat))]), "value": share,
                                              "threshold": SATURATION_SHARE})
    lo, hi = TENSION_BAND
    k_all = np.arange(t.size)
    for g in model.mill.gaps:
        if g.sigma_ref <= 0.0:
            continue
        sig = _trend(np.asarray(signals[f"{g.name}.tension"], dtype=float), hold(TREND_S)) / g.sigma_ref
        threaded, gap_start = span_threaded(model, P, g)
        inside = threaded & (sig >= lo) & (sig <= hi)
        start_in = np.maximum.accumulate(np.where(inside, -1, k_all))  # last sample outside the band
        settled = inside & ((k_all - start_in >= hold(ESTABLISHED_S)) | (start_in < 0))  # or in band from the start
        established = np.maximum.accumulate(np.where(settled, k_all, -1))
        out = threaded & (established > gap_start) & ((sig < lo) | (sig > hi))
        k = _first_held(out, hold(TENSION_HOLD_S))
        if k is not None:
            worst = float(sig[out][np.argmax(np.abs(np.log(np.maximum(sig[out], 1e-12))))])
            found["tension_out_of_band"].append({"event": "tension_out_of_band", "gap": g.name, "t": float(t[k]),
                                                 "value": worst, "threshold": list(TENSION_BAND)})
    return [e for k in ENVELOPE_STATUSES for e in found[k]]


@functools.lru_cache(maxsize=16)
def _high_pass(dt: float) -> tuple:
    """The 4th-order Butterworth high-pass at :data:`OSC_CORNER_HZ` for sample time ``dt`` (s), ``(b, a)``
    (designed once per sample time)."""
    b, a = butter(4, OSC_CORNER_HZ, btype="high", fs=1.0 / dt)
    b.flags.writeable = a.flags.writeable = False
    return b, a


def oscillation_events(model, signals: dict, t: np.ndarray) -> list[dict]:
    """Stands whose shaft-torque oscillation grows over the run (``oscillation_growing``).

    Parameters
    ----------
    model : the simulated plant (its stands).
    signals : the run's signals (``F3.shaft_torque``, or ``F3.motor_shaft_torque`` when present, in N m).
    t : sample times in s (uniform).

    Returns
    -------
    list of dict
        ``{"event": "oscillation_growing", "stand", "t", "value", "threshold"}`` per stand that
        fires: ``t`` the last window's start, ``value`` its high-pass RMS over the first window's,
        ``threshold`` :data:`OSC_GROWTH`; ``"rms_first_Nm"`` and ``"rms_last_Nm"``.  Empty for a run
        shorter than :data:`OSC_DROP_S` plus two windows.
    """
    if t.size < 2:
        return []
    dt = float(t[1] - t[0])
    n_w = int(round(OSC_WINDOW_S / dt))
    n_0 = int(round(OSC_DROP_S / dt))
    if t.size < n_0 + 2 * n_w or OSC_CORNER_HZ >= 0.5 / dt:
        return []
    b, a = _high_pass(dt)

    def rms(y):
        return float(np.sqrt(np.mean(y ** 2)))

    stands, rows = [], []
    for s in model.mill.stands:
        key = f"{s.name}.motor_shaft_torque" if f"{s.name}.motor_shaft_torque" in signals else f"{s.name}.shaft_torque"
        x = np.asarray(signals[key], dtype=float)
        if np.all(np.isfinite(x)):
            stands.append(s)
            rows += [x[n_0:n_0 + n_w], x[-n_w:]]
    if not stands:
        return []
    # every stand's two windows high-passed in one call (row by row the same operations as one at a time)
    Y = filtfilt(b, a, np.stack(rows), axis=-1)
    out = []
    for j, s in enumerate(stands):
        y = Y[2 * j + 1]
        r0, r1 = rms(Y[2 * j]), rms(y)
        if r1 <= OSC_FLOOR_NM or r1 <= OSC_GROWTH * r0:
            continue
        h = n_w // 2
        if np.sqrt(np.mean(y[h:] ** 2)) < OSC_HOLD * np.sqrt(np.mean(y[:h] ** 2)):
            continue
        out.append({"event": "oscillation_growing", "stand": s.name, "t": float(t[-n_w]),
                    "value": r1 / max(r0, 1e-300), "threshold": OSC_GROWTH,
                    "rms_first_Nm": r0, "rms_last_Nm": r1})
    return out
