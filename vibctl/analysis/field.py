"""The field analysis of a record (measured, or written by ``vibctl simulate --record``): :func:`analyze`.

From the record alone:

* **events** (:func:`detect_events`): per stand, a step of the torque channels (``S.shaft_torque``,
  ``S.motor_torque``) found by the difference of the means over :data:`STEP_WINDOW_S` after and before
  each sample, then a level-ramp-level fit around it.  The levels are read against the stand's loaded
  level (the 95th percentile of its torque trend) with the thresholds of the drive's event detector
  (:data:`vibctl.loop.events.BITE_FRACTION`, :data:`~vibctl.loop.events.TAIL_FRACTION`): falling through
  the tail fraction is a ``tail_out`` (at the end of the ramp: the stand is empty), rising through the
  bite fraction a ``bite`` (at the start of the ramp: the head arrives), anything else a ``load_step``;
* **windows**: ``all`` (after :data:`~vibctl.loop.scenarios.SETTLE_S`), and ``before`` / ``after`` the
  first event (the first bite or tail-out, else the largest step) as the simulator's windows are cut,
  ``before_K`` / ``after_K`` for the K-th further event;
* per channel and window: mean, oscillation RMS about the 5 Hz trend, peak, TAF (peak over the
  steady level: the median trend of the window before the first event), dominant frequency (Welch,
  5-100 Hz) and every damping estimator of :mod:`vibctl.analysis.signals`, with the one that applies:
  a **free decay** (the oscillation's RMS in the first third of an ``after`` window at least
  :data:`DECAY_RATIO` times the last third's) takes the envelope / decrement fit
  (:func:`~vibctl.analysis.signals.estimate_damping`, a matrix-pencil fit for decays too short for it,
  as the simulator's metrics do); a **forced** window takes the half-power bandwidth of the spectrum,
  where the peak spans at least :data:`HALF_POWER_BINS` bins;
* with a preset, the model's torsional modes at its set point beside the measured ones.

The result's :attr:`FieldAnalysis.document` is the ``metrics.json`` of ``vibctl analyze``
(docs/analyze.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vibctl.analysis import signals
from vibctl.analysis.metrics import MIN_WINDOW_SAMPLES, TREND_CUTOFF_HZ, hf_rms
from vibctl.loop.events import BITE_FRACTION, TAIL_FRACTION
from vibctl.loop.scenarios import SETTLE_S
from vibctl.records.io import Record, RecordError, load

__all__ = ["analyze", "check_record", "detect_events", "channel_metrics", "FieldAnalysis", "TORQUE_SIGNALS", "STEP_WINDOW_S",
           "STEP_FRACTION", "DECAY_RATIO", "HALF_POWER_BINS", "MIN_ANALYSIS_S", "DAMPING_BAND_HZ"]

TORQUE_SIGNALS = ("shaft_torque", "motor_torque")  # the channels analysed, per stand
STEP_WINDOW_S = 0.1  # s: means compared after and before each sample (two periods of a 20 Hz mode)
STEP_FRACTION = 0.04  # a step of at least this fraction of the stand's loaded level is an event
STEP_NOISE = 6.0  # ... and at least this many robust deviations of the step signal
DECAY_RATIO = 2.0  # oscillation RMS, first third over last third of an after window: a free decay
HALF_POWER_BINS = 3.0  # the half-power bandwidth must span this many Welch bins to apply
MIN_ANALYSIS_S = 0.5  # s after the settle time a record must hold
DAMPING_BAND_HZ = (5.0, 60.0)  # band of the damping estimators (the torsional modes)
FIT_SPAN_S = 0.3  # s either side of a step: the span of the level-ramp-level fit
_GRID = 120  # candidate ramp starts / ends per side of the coarse fit


def _fill(x: np.ndarray) -> np.ndarray:
    """``x`` with missing values (NaN) interpolated linearly (held at the ends)."""
    ok = np.isfinite(x)
    if ok.all() or not ok.any():
        return x
    i = np.arange(x.size)
    return np.interp(i, i[ok], x[ok])


def _finite(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# --- events --------------------------------------------------------------------------------------

def _step_signal(x: np.ndarray, w: int) -> np.ndarray:
    """Mean of ``x[i:i+w]`` minus mean of ``x[i-w:i]`` (NaN where either does not fit)."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    d = np.full(x.size, np.nan)
    i = np.arange(w, x.size - w + 1)
    d[i] = (c[i + w] - c[i]) / w - (c[i] - c[i - w]) / w
    return d


def _ramp_fit(t: np.ndarray, x: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares level ``L1`` until ``ta``, a line to ``L2`` at ``tb``, ``L2`` after: ``(ta, tb, L1, L2)``."""
    n = t.size

    def best(ia, ib):
        A, B = np.meshgrid(ia, ib, indexing="ij")
        ok = B >= A
        A, B = A[ok], B[ok]
        ta, tb = t[A][:, None], t[B][:, None]
        u = np.clip((t[None, :] - ta) / np.maximum(tb - ta, 1e-12), 0.0, 1.0)
        u = np.where(t[None, :] >= tb, 1.0, u)
        # x ~ L1 (1 - u) + L2 u, solved per candidate (2 x 2 normal equations)
        a11, a12, a22 = np.sum((1 - u) ** 2, 1), np.sum((1 - u) * u, 1), np.sum(u * u, 1)
        b1, b2 = (1 - u) @ x, u @ x
        det = np.where(np.abs(a11 * a22 - a12 ** 2) > 1e-12, a11 * a22 - a12 ** 2, np.inf)
        L1, L2 = (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
        res = np.sum((x[None, :] - L1[:, None] * (1 - u) - L2[:, None] * u) ** 2, 1)
        k = int(np.argmin(res))
        return int(A[k]), int(B[k]), float(L1[k]), float(L2[k])

    step = max(1, n // _GRID)
    grid = np.arange(1, n - 1, step)
    a, b, *_ = best(grid, grid)
    a, b, L1, L2 = best(np.arange(max(1, a - step), min(n - 1, a + step + 1)),
                        np.arange(max(1, b - step), min(n - 1, b + step + 1)))
    return float(t[a]), float(t[b]), L1, L2


def _stand_channels(record: Record, stand: str) -> list[str]:
    return [f"{stand}.{s}" for s in TORQUE_SIGNALS if f"{stand}.{s}" in record.signals]


def _stands(record: Record) -> list[str]:
    out = []
    for name in record.names:
        unit, _, sig = name.partition(".")
        if sig in TORQUE_SIGNALS and "-" not in unit and unit not in out:
            out.append(unit)
    return out


def detect_events(record: Record, settle_s: float = SETTLE_S) -> list[dict]:
    """Strip events found in the torque channels of ``record``, in time order.

    Returns ``[{"event", "signal", "t", "source", "t_est", "stand", "t_ramp", "level_before_Nm",
    "level_after_Nm", "size", "by_channel"}]``: ``event`` is ``bite``, ``tail_out`` or ``load_step``,
    ``t`` = ``t_est`` its estimated time (s, the record's clock), ``t_ramp`` the fitted ramp
    ``[start, end]``, ``size`` the change of level over the level before, ``by_channel`` each torque
    channel's own estimate of the time.
    """
    fs = 1.0 / record.dt
    w = max(4, int(round(STEP_WINDOW_S * fs)))
    half = max(8, int(round(FIT_SPAN_S * fs)))
    start = float(record.t[0]) + settle_s
    out = []
    for s in _stands(record):
        chans = _stand_channels(record, s)
        found = []  # (index, channel) candidates of this stand
        levels = {}
        for ch in chans:
            x = _fill(np.asarray(record[ch], float))
            if not np.isfinite(x).all() or x.size < 4 * w:
                continue
            level = float(np.percentile(np.abs(signals.trend(x, fs, TREND_CUTOFF_HZ)), 95))
            levels[ch] = (x, level)
            d = _step_signal(x, w)
            d[record.t < start] = np.nan
            ad = np.abs(d)
            if not np.isfinite(ad).any() or level <= 0:
                continue
            noise = 1.4826 * float(np.nanmedian(np.abs(d - np.nanmedian(d))))
            thr = max(STEP_FRACTION * level, STEP_NOISE * noise)
            order = np.argsort(np.where(np.isfinite(ad), -ad, np.inf))
            for i in order:
                if not ad[i] > thr:
                    break
                if all(abs(int(i) - j) > 3 * w for j, _ in found):
                    found.append((int(i), ch))
        for i, _ in sorted(found):
            fits = {}
            for ch, (x, level) in levels.items():
                a, b = max(0, i - half), min(x.size, i + half)
                ta, tb, L1, L2 = _ramp_fit(np.asarray(record.t[a:b]), x[a:b])
                fits[ch] = (ta, tb, L1, L2, level)
            ta, tb, L1, L2, level = (float(np.median([f[k] for f in fits.values()])) for k in range(5))
            if L1 >= BITE_FRACTION * level and L2 < TAIL_FRACTION * level:
                kind, te = "tail_out", tb
            elif L1 < TAIL_FRACTION * level and L2 >= BITE_FRACTION * level:
                kind, te = "bite", ta
            else:
                kind, te = "load_step", ta
            by = {ch: (f[1] if kind == "tail_out" else f[0]) for ch, f in fits.items()}
            gauge = f"{s}.shaft_torque"
            if gauge in by:  # the strain gauge sees the roll's load without the speed loop's lag
                te = by[gauge]
            out.append({"event": kind, "signal": f"{s}.load", "t": te, "source": "torque_step:" + ",".join(fits),
                        "t_est": te, "stand": s, "t_ramp": [ta, tb], "level_before_Nm": L1, "level_after_Nm": L2,
                        "size": _finite((L2 - L1) / abs(L1)) if abs(L1) > 1.0 else None, "by_channel": by})
    return sorted(out, key=lambda e: e["t"])


def _primary(events: list[dict]) -> list[dict]:
    """The events that cut windows: one per occasion (events within :data:`STEP_WINDOW_S` are one),
    the first bite or tail-out first, else the largest step."""
    occasions: list[list[dict]] = []
    for e in events:
        if occasions and e["t"] - occasions[-1][0]["t"] <= STEP_WINDOW_S:
            occasions[-1].append(e)
        else:
            occasions.append([e])

    def rank(group):
        strip = [e for e in group if e["event"] != "load_step"]
        return strip[0] if strip else max(group, key=lambda e: abs(e["size"] or 0.0))

    reps = [rank(g) for g in occasions]
    if not reps:
        return []
    first = next((e for e in reps if e["event"] != "load_step"), None)
    if first is None:
        first = max(reps, key=lambda e: abs(e["size"] or 0.0))
    return [first] + [e for e in reps if e is not first]


def _windows(t0: float, t_end: float, cuts: list[dict]) -> dict[str, tuple[float, float]]:
    w = {"all": (t0, t_end)}
    times = sorted(e["t"] for e in cuts)
    for k, e in enumerate(cuts):
        te = e["t"]
        prev = max([t0] + [x for x in times if x < te])
        nxt = min([t_end] + [x for x in times if x > te])
        half = min(te - prev, nxt - te)
        if half <= 0:
            continue
        sfx = "" if k == 0 else f"_{k + 1}"
        w["before" + sfx] = (te - half, te)
        w["after" + sfx] = (te, te + half)
    return w


# --- per channel and window -------------------------------------------------------------------

def _damping(x: np.ndarray, osc: np.ndarray, fs: float, after: bool) -> dict:
    """Every damping estimator on one window, the one that applies and why."""
    est, why = {}, {}

    def attempt(key, fn):
        try:
            v = fn()
            est[key] = None if v is None else _finite(v)
        except (ValueError, np.linalg.LinAlgError) as err:
            est[key], why[key] = None, str(err).splitlines()[0] if str(err) else type(err).__name__

    band = DAMPING_BAND_HZ if DAMPING_BAND_HZ[1] < 0.5 * fs else None
    attempt("log_decrement", lambda: signals.log_decrement(osc, fs, band))
    attempt("hilbert", lambda: signals.hilbert_damping(osc, fs, band)[0])
    robust = {}

    def front():
        e = signals.estimate_damping(osc, fs, f_band=band)
        robust["method"] = None if e is None else e.method
        return None if e is None else e.zeta

    attempt("estimate", front)
    attempt("matrix_pencil", lambda: (lambda e: None if e is None else e.zeta)(
        signals.free_decay_damping(x, fs, f_band=band or (5.0, 0.45 * fs))))
    f_psd, p_psd = signals.welch_psd(osc, fs)
    df = float(f_psd[1] - f_psd[0])
    attempt("half_power", lambda: signals.half_power_damping_from_signal(osc, fs, f_band=band))
    n3 = osc.size // 3
    first, last = (float(np.sqrt(np.mean(osc[sl] ** 2))) for sl in (slice(0, n3), slice(osc.size - n3, None)))
    ratio = first / last if last > 0 else math.inf
    out = {"estimators": est}
    if why:
        out["estimator_errors"] = why
    if after and ratio >= DECAY_RATIO:
        zeta, method = est.get("estimate"), robust.get("method")
        if zeta is None and est.get("matrix_pencil") is not None:
            zeta, method = est["matrix_pencil"], "matrix-pencil"
        basis = (f"free decay: the oscillation falls {ratio:.1f}x from the first to the last third of the "
                 f"window after the event (>= {DECAY_RATIO:g}x)")
    else:
        zeta, method = None, None
        hp = est.get("half_power")
        f_dom = None
        try:
            f_dom = signals.dominant_frequency(osc, fs, 5.0, min(100.0, 0.45 * fs))
        except ValueError:
            pass
        bins = None if hp is None or f_dom is None else 2.0 * hp * f_dom / df
        what = "a window after an event" if after else "a steady window"
        basis = (f"forced: {what} whose oscillation falls only {ratio:.1f}x over it (< {DECAY_RATIO:g}x "
                 "for a free decay)") if after else f"forced: {what} (no free decay)"
        if bins is not None and bins >= HALF_POWER_BINS:
            zeta, method = hp, "half_power"
            basis += f"; half-power bandwidth spans {bins:.1f} Welch bins of {df:.2g} Hz"
        elif bins is not None:
            basis += (f"; the half-power bandwidth spans {bins:.1f} Welch bins of {df:.2g} Hz "
                      f"(< {HALF_POWER_BINS:g}): the window is too short to resolve it")
    out.update({"damping_ratio_est": _finite(zeta), "damping_method": method, "damping_basis": basis,
                "decay_ratio": _finite(ratio)})
    return out


def channel_metrics(x, fs: float, steady: float | None, after: bool = False) -> dict:
    """Metrics of one channel's samples ``x`` of a window (sample rate ``fs``, Hz).

    ``steady``: the steady level the TAF refers to (None or about 0: no TAF); ``after``: the window
    follows an event (a free decay is looked for).
    """
    x = _fill(np.asarray(x, float))
    osc = x - signals.trend(x, fs, TREND_CUTOFF_HZ) if x.size >= 64 else x - x.mean()
    peak = float(np.max(np.abs(x)))
    m = {"mean": float(x.mean()), "osc_rms": float(np.sqrt(np.mean(osc ** 2))), "peak": peak,
         "steady": _finite(steady),
         "taf": _finite(peak / abs(steady)) if steady is not None and abs(steady) > 1.0 else None}
    try:
        m["dominant_freq_hz"] = _finite(signals.dominant_frequency(osc, fs, 5.0, min(100.0, 0.45 * fs)))
    except ValueError:
        m["dominant_freq_hz"] = None
    m.update(_damping(x, osc, fs, after))
    return m


# --- the whole analysis --------------------------------------------------------------------------

@dataclass
class FieldAnalysis:
    """What :func:`analyze` found: the ``metrics.json`` :attr:`document`, the record, the windows
    (``name -> (t0, t1)`` s), the detected events and, with a preset, the model's modes."""

    record: Record
    document: dict
    windows: dict
    events: list
    modes: dict = field(default_factory=dict)
    model: object = None

    def write(self, out) -> Path:
        """Write ``out/metrics.json`` and ``out/report.html`` (the folder is created); returns ``out``."""
        from vibctl.io import write_json
        from vibctl.reports.field import write_field_report  # deferred: matplotlib, and the report layer

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "metrics.json", self.document)
        write_field_report(out, self)
        return out


def _model_modes(model, stands) -> dict:
    from vibctl.plant.linearize import linearize, torsional_mode  # deferred: loads CasADi, only with a preset

    tr = _trim(model)
    lin = linearize(model, tr)
    out = {}
    for s in stands:
        if s not in model.stands:
            continue
        try:
            md = torsional_mode(lin, s)
        except ValueError:
            continue
        out[s] = {"freq_hz": float(md.freq_hz), "zeta": float(md.zeta), "mode_stand": md.stand,
                  "trim_shaft_torque_Nm": float(tr.output(f"{s}.shaft_torque"))}
    return out


def check_record(record: Record, channels=None, settle_s: float = SETTLE_S) -> list[str]:
    """The torque channels of ``record``; :class:`~vibctl.records.io.RecordError` (one line) for a record
    :func:`analyze` cannot take: no torque channel, a missing one of ``channels``, too short a record."""
    src = record.source or "record"
    torque = [n for n in record.names if n.partition(".")[2] in TORQUE_SIGNALS]
    if not torque:
        raise RecordError(f"{src}: no torque channel (S.shaft_torque or S.motor_torque); have "
                          f"{', '.join(record.names) or 'none'}")
    for c in channels or ():
        if c not in record.signals:
            raise RecordError(f"{src}: no channel {c}; have {', '.join(record.names)}")
    t0 = float(record.t[0]) + settle_s
    t_end = float(record.t[-1]) + record.dt
    n = int(np.sum(record.t >= t0 - 1e-9))
    need = max(MIN_WINDOW_SAMPLES, 64, int(math.ceil(MIN_ANALYSIS_S / record.dt)))
    if t_end - t0 < MIN_ANALYSIS_S - 1e-9 or n < need:
        raise RecordError(f"{src}: too short for the analysis: {record.duration:.4g} s ({record.t.size} samples at "
                          f"dt={record.dt:g} s); the window after the first {settle_s:g} s needs {MIN_ANALYSIS_S:g} s "
                          f"and {need} samples")
    if 0.45 / record.dt <= 5.0:
        raise RecordError(f"{src}: sample time {record.dt:g} s is too long for the torsional band (5-60 Hz)")
    return torque


def analyze(record, preset=None, map=None, *, channels=None, settle_s: float = SETTLE_S, out=None) -> FieldAnalysis:
    """The field analysis of a record (see the module text and docs/analyze.md).

    Parameters
    ----------
    record : a :class:`~vibctl.records.io.Record` or a record file (read by :func:`vibctl.records.load`
        with ``map``).
    preset : optional preset name or file, MillParams or MillModel: the record is checked against it
        and its torsional modes at the set point are set beside the measured ones.
    map : the column map of a record file (docs/records.md).
    channels : the channels analysed (default every torque channel, ``S.shaft_torque``,
        ``S.motor_torque``); a missing one is a :class:`~vibctl.records.io.RecordError`.
    settle_s : s at the start of the record left out of every window.
    out : a folder: ``metrics.json`` and ``report.html`` are written there.

    Raises
    ------
    RecordError : before any work, one line: a file :func:`~vibctl.records.load` refuses, a missing
        channel, no torque channel, a record too short for a window.
    """
    model = None
    if preset is not None:
        from vibctl.plant.model import MillModel, build_model  # deferred: loads CasADi, only with a preset
        from vibctl.plant.params import MillParams
        from vibctl.plant.presets import load_preset

        model = preset if isinstance(preset, MillModel) else build_model(
            preset if isinstance(preset, MillParams) else load_preset(str(preset)))
    if not isinstance(record, Record):
        record = load(record, map, preset=model)
    torque = check_record(record, channels, settle_s)
    chosen = list(channels) if channels else torque
    fs = 1.0 / record.dt
    t = record.t
    t0, t_end = float(t[0]) + settle_s, float(t[-1]) + record.dt
    events = detect_events(record, settle_s)
    cuts = _primary(events)
    spans = _windows(t0, t_end, cuts)
    ref = spans.get("before", spans["all"])

    def sel(a, b):
        return (t >= a - 1e-9) & (t < b - 1e-9)

    steady = {}
    for c in chosen:
        x = _fill(np.asarray(record[c], float))
        xs = x[sel(*ref)]
        steady[c] = float(np.median(signals.trend(xs, fs, TREND_CUTOFF_HZ))) if xs.size >= 8 else None
    stands = _stands(record)
    windows, chan_doc = {}, {}
    for name, (a, b) in spans.items():
        k = sel(a, b)
        if int(k.sum()) < MIN_WINDOW_SAMPLES:
            windows[name] = {"absent": f"the window {a:.4g}-{b:.4g} s holds {int(k.sum())} samples at "
                                       f"dt={record.dt:g} s; its metrics need {MIN_WINDOW_SAMPLES}"}
            continue
        after = name.startswith("after")
        cm = {c: channel_metrics(np.asarray(record[c])[k], fs, steady[c], after) for c in chosen}
        chan_doc[name] = cm
        w = {}
        for s in stands:
            src = next((c for c in (f"{s}.shaft_torque", f"{s}.motor_torque") if c in cm), None)
            if src is None:
                continue
            m = cm[src]
            d = {"torque_channel": src, "shaft_torque_mean_Nm": m["mean"], "shaft_torque_osc_rms_Nm": m["osc_rms"],
                 "shaft_torque_peak_Nm": m["peak"], "taf": m["taf"], "steady_torque_Nm": m["steady"],
                 "dominant_freq_hz": m["dominant_freq_hz"], "damping_ratio_est": m["damping_ratio_est"],
                 "damping_method": m["damping_method"], "damping_basis": m["damping_basis"]}
            if f"{s}.motor_torque" in record.signals:
                d["motor_torque_peak_Nm"] = float(np.nanmax(np.abs(np.asarray(record[f"{s}.motor_torque"])[k])))
            for key, sig in (("torque_trim_hf_rms_Nm", "torque_trim"), ("motor_torque_hf_rms_Nm", "motor_torque")):
                if f"{s}.{sig}" in record.signals:
                    v, why = hf_rms(record, f"{s}.{sig}", a, b)
                    d[key] = v
                    if why:
                        d.setdefault("hf_rms_absent", why)
            if model is not None:
                tr_T = _trim_torque(model, s)
                d["taf_trim"] = _finite(m["peak"] / abs(tr_T)) if tr_T and abs(tr_T) > 1.0 else None
            w[s] = d
        for name_g in record.names:
            unit, _, sig = name_g.partition(".")
            if sig == "tension" and "-" in unit:
                v = _fill(np.asarray(record[name_g], float))[k]
                w[unit] = {"tension_mean_Pa": float(v.mean()), "tension_dev_rms_Pa": float(v.std())}
        windows[name] = w
    modes = _model_modes(model, stands) if model is not None else {}
    comparison = {}
    for s in stands:
        meas = windows["all"].get(s, {}) if "absent" not in windows["all"] else {}
        entry = {"measured_freq_hz": meas.get("dominant_freq_hz")}
        free = [(n, windows[n][s]) for n in windows if n.startswith("after") and s in windows[n]
                and windows[n][s].get("damping_method") not in (None, "half_power")]
        if free:
            entry["measured_zeta"], entry["zeta_window"] = free[0][1]["damping_ratio_est"], free[0][0]
        if s in modes:
            entry.update({"model_freq_hz": modes[s]["freq_hz"], "model_zeta": modes[s]["zeta"]})
            if entry["measured_freq_hz"]:
                entry["freq_diff_pct"] = 100.0 * (entry["measured_freq_hz"] / modes[s]["freq_hz"] - 1.0)
        comparison[s] = entry
    meta = dict(record.meta)
    doc = {
        "record": record.source,
        "preset": (model.mill.name if model is not None else meta.get("preset")),
        "scenario": meta.get("scenario"),
        "controller": meta.get("controller"),
        "status": meta.get("status", "record"),
        "conditions": meta.get("conditions"),
        "dt": record.dt,
        "samples": int(t.size),
        "span_s": [float(t[0]), t_end],
        "settle_s": settle_s,
        "window_spans": {k: list(v) for k, v in spans.items()},
        "windows": windows,
        "channels": chan_doc,
        "detections": events,
        "events": [{"event": e["event"], "stand": e["stand"], "t": e["t"]} for e in cuts],
        "modes": comparison,
        "map": [list(m) for m in record.map],
    }
    res = FieldAnalysis(record=record, document=doc, windows=spans, events=events, modes=modes, model=model)
    if out is not None:
        res.write(out)
    return res


def _trim(model):
    """The model's trim at its set point (cached on the model)."""
    from vibctl.plant.trim import trim  # deferred: loads CasADi, only with a preset

    key = ("field_trim",)
    if key not in model.cache:
        model.cache[key] = trim(model)
    return model.cache[key]


def _trim_torque(model, stand: str) -> float:
    return float(_trim(model).output(f"{stand}.shaft_torque"))
