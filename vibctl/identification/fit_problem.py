"""The fit's problem: a request checked and each record's simulation as CasADi functions.

:func:`check_fit_request` refuses, in one line, what :func:`~vibctl.identification.fit.identify`
cannot take (names, channels, records, their excitation); :func:`build_problem` makes one record's
simulation-error problem: the commands that drive the model, the schedule of its strip event, the
initial state at rest for every parameter value, the measured channels with their noise levels,
the RK4 simulation ``mapaccum``-ed over the record and its exact Jacobian.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from vibctl.plant.model import MillModel, ParametricModel, parameter_target, parametric_model
from vibctl.plant.params import MillParams, ParameterError
from vibctl.records.io import Record, RecordError

__all__ = ["check_fit_request", "build_problem", "noise_level", "strip_events", "mill_of", "as_records",
           "fit_names", "default_channels", "MEASURED_SIGNALS", "READING_SIGNALS", "MIN_PERIODS",
           "EXCITATION_RATIO"]

MEASURED_SIGNALS = ("omega_M", "motor_torque", "shaft_torque", "tension", "looper_angle")
READING_SIGNALS = ("omega_M", "motor_torque", "tension", "looper_angle")  # delayed by the drive; the gauge is not
MIN_PERIODS = 20  # a record spans at least this many periods of the slowest torsional mode fitted
EXCITATION_RATIO = 3.0  # band RMS of the response over the noise's share of the band, at least
TORSIONAL_BAND = (0.7, 1.4)  # the torsional band searched for excitation, as factors of the preset's frequency
START_S = 0.05  # s: the record's start, whose mean speed is checked against the preset's set point
SPEED_TOLERANCE = 0.02  # relative: a record starting further from the set-point speed is refused
EVENT_MARGIN_S = 0.3  # s of steady rolling a record needs before a strip event (a tail-out's ramp is 0.1 s)


# --- the request ---------------------------------------------------------------------------------

def mill_of(model_or_mill) -> MillParams:
    """The preset a fit starts from: a MillModel's mill, a MillParams, or a preset name loaded."""
    if isinstance(model_or_mill, MillModel):
        return model_or_mill.mill
    if isinstance(model_or_mill, MillParams):
        return model_or_mill
    if isinstance(model_or_mill, (str, Path)):
        from vibctl.plant.presets import load_preset  # deferred: presets read files

        return load_preset(model_or_mill)
    raise TypeError(f"identify expects a MillModel, a MillParams or a preset name, got {type(model_or_mill).__name__}")


def as_records(records, map=None) -> list[Record]:
    """The records of a fit as a list of :class:`~vibctl.records.io.Record` (files loaded with ``map``)."""
    if isinstance(records, (Record, str, Path)):
        records = [records]
    out = []
    for r in records:
        if isinstance(r, Record):
            out.append(r)
        elif isinstance(r, (str, Path)):
            from vibctl.records.io import load  # deferred: pandas / pyarrow only for files

            out.append(load(r, map))
        else:
            raise TypeError(f"a record is a vibctl.records.Record or a record file, got {type(r).__name__}")
    if not out:
        raise ParameterError("identify: no record given")
    return out


def fit_names(fit) -> tuple[str, ...]:
    """The ``--set`` names fitted, from a list or a comma-separated string (at least one)."""
    if isinstance(fit, str):
        fit = fit.split(",")
    names = tuple(str(n).strip() for n in (fit or ()) if str(n).strip())
    if not names:
        raise ParameterError("--fit: no parameter named; e.g. --fit F3.K,F3.J_L,F3.C")
    return names


def default_channels(mill: MillParams, rec: Record) -> list[str]:
    """The measured channels of ``rec`` a fit compares when none are given."""
    out = []
    for s in mill.stand_names:
        out += [f"{s}.{k}" for k in ("omega_M", "motor_torque", "shaft_torque") if f"{s}.{k}" in rec.signals]
    for g in mill.gaps:
        out += [f"{g.name}.{k}" for k in ("tension", "looper_angle") if f"{g.name}.{k}" in rec.signals]
    return out


def _check_channel_name(mill: MillParams, ch: str) -> None:
    owner, _, sig = ch.partition(".")
    if sig not in MEASURED_SIGNALS or (owner not in mill.stand_names and owner not in mill.gap_names) or (
            sig in ("omega_M", "motor_torque", "shaft_torque") and owner not in mill.stand_names) or (
            sig in ("tension", "looper_angle") and owner not in mill.gap_names):
        raise ParameterError(f"channel {ch!r}: a fit compares measured channels S.omega_M, S.motor_torque, "
                             f"S.shaft_torque (stands {', '.join(mill.stand_names)}), G.tension, G.looper_angle "
                             f"(gaps {', '.join(mill.gap_names) or 'none'})")
    if sig == "looper_angle" and mill.gap(owner).looper is None:
        raise ParameterError(f"channel {ch!r}: gap {owner} has no looper")


def noise_level(x: np.ndarray) -> float:
    """A channel's white-noise level from its second difference: ``1.4826 MAD(d2 x) / sqrt(6)``
    (NaN left out; the standard deviation of the second difference where its MAD is 0, as for a
    coarsely quantised channel)."""
    x = np.asarray(x, float)
    d2 = np.diff(x[np.isfinite(x)], 2)
    if d2.size < 8:
        return float("nan")
    s = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    if not s > 0:
        s = float(np.std(d2)) / math.sqrt(6.0)
    return s


def _torsional_frequencies(model: MillModel, stands) -> dict[str, float]:
    from vibctl.plant.linearize import linearize, torsional_mode  # deferred: scipy
    from vibctl.plant.trim import trim  # deferred: as above

    key = ("torsional_hz",)
    if key not in model.cache:
        lin = linearize(model, trim(model))
        model.cache[key] = {s: float(torsional_mode(lin, s).freq_hz) for s in model.stands}
    return {s: model.cache[key][s] for s in stands}


def _band_rms(x: np.ndarray, dt: float, lo: float, hi: float) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    x = x - np.mean(x)
    n = x.size
    X = np.fft.rfft(x * np.hanning(n))
    f = np.fft.rfftfreq(n, dt)
    w = np.hanning(n)
    sel = (f >= lo) & (f <= hi)
    return float(np.sqrt(2.0 * np.sum(np.abs(X[sel]) ** 2) / (n * np.sum(w ** 2))))


def check_fit_request(model_or_mill, records, fit, channels=None, map=None) -> dict:
    """Check a fit request before any work; one-line :class:`~vibctl.plant.params.ParameterError`
    (:class:`~vibctl.records.io.RecordError` for a record) for what :func:`identify` cannot take.

    Refused: an unknown parameter name or one that cannot be a symbol of the model
    (:func:`~vibctl.plant.model.parametric_model`), a preset value that is not positive (the fit
    is in log scale), a missing measured or command channel (``S.automation_torque`` of every
    stand), a record too short (fewer than :data:`MIN_PERIODS` periods of the slowest torsional
    mode of a stand whose parameter is fitted, or 200 samples), a sample time the torsional band
    does not fit under, a record whose motor speeds start more than :data:`SPEED_TOLERANCE` off the
    preset's steady state at the record's first schedule (the fit starts from it), a record with more than one
    strip event (bite, tail-out) or one within :data:`EVENT_MARGIN_S` of its start, and a stand
    parameter fitted from a record with no excitation in that stand's torsional band: the band RMS (0.7-1.4 times the preset's
    torsional frequency) of the stand's strain gauge (else its motor torque) must exceed
    :data:`EXCITATION_RATIO` times what the channel's noise level alone puts in the band.

    Returns
    -------
    dict : ``{"mill", "records", "names", "channels", "torsional_hz", "parametric", "model"}`` as checked
        (the parametric model of :func:`~vibctl.plant.model.parametric_model`, the preset's model).
    """
    mill = mill_of(model_or_mill)
    names = fit_names(fit)
    for n in names:
        parameter_target(mill, n)
    pm = parametric_model(mill, names)  # a name that cannot be a symbol: one line
    for n, v in zip(pm.names, pm.nominal):
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(f"--fit {n}: its preset value {v:g} is not positive; the fit is in log scale "
                                 "(give it a positive starting value with --set)")
    recs = as_records(records, map)
    model = model_or_mill if isinstance(model_or_mill, MillModel) else pm.model
    if isinstance(channels, str):
        channels = [c.strip() for c in channels.split(",") if c.strip()]
    for c in channels or ():
        _check_channel_name(mill, c)
    fit_stands = sorted({parameter_target(mill, n)[1] for n in names if parameter_target(mill, n)[0] == "stand"},
                        key=mill.stand_names.index)
    f_t = _torsional_frequencies(model, fit_stands) if fit_stands else {}
    from vibctl.plant.trim import trim  # deferred: as above

    trims: dict = {}  # the preset's steady state per starting schedule (speed loops open)
    chans_of = []
    for r in recs:
        src = r.source or "record"
        chans = list(channels) if channels else default_channels(mill, r)
        for c in chans:
            if c not in r.signals:
                raise RecordError(f"{src}: no channel {c} to fit; have {', '.join(r.names)}")
        if not chans:
            raise RecordError(f"{src}: no measured channel ({', '.join('S.' + s for s in MEASURED_SIGNALS[:3])}, "
                              "G.tension, G.looper_angle) to fit")
        for s in mill.stand_names:
            c = f"{s}.automation_torque"
            if c not in r.signals:
                raise RecordError(f"{src}: no channel {c}: the fit drives the model with the basic automation's "
                                  "recorded torque reference (a field record; docs/records.md)")
            if not np.isfinite(r[c][0]):
                raise RecordError(f"{src}: {c} is missing at the first sample")
        if not 1e-4 <= r.dt <= 0.05:
            raise RecordError(f"{src}: sample time {r.dt:g} s out of range; valid [1e-4, 0.05] s")
        f_max = max(f_t.values()) if f_t else 0.0
        if f_max and TORSIONAL_BAND[1] * f_max >= 0.5 / r.dt:
            raise RecordError(f"{src}: sample time {r.dt:g} s is too long for the torsional band up to "
                              f"{TORSIONAL_BAND[1] * f_max:.3g} Hz (Nyquist {0.5 / r.dt:.3g} Hz)")
        need = max(200, int(math.ceil(MIN_PERIODS / min(f_t.values()) / r.dt))) if f_t else 200
        if r.t.size < need:
            span = f"{MIN_PERIODS} periods of the {min(f_t.values()):.3g} Hz torsional mode, " if f_t else ""
            raise RecordError(f"{src}: too short to fit: {r.t.size} samples ({r.duration:.4g} s); the fit needs "
                              f"{span}at least {need} samples")
        ev = strip_events(r)
        if len(ev) > 1:
            raise RecordError(f"{src}: {len(ev)} strip events ({', '.join(e['event'] + ' ' + e['stand'] for e in ev)}); "
                              "the fit takes a record of steady rolling with at most one bite or tail-out: cut the "
                              "record between them")
        if ev and ev[0]["t"] - float(r.t[0]) < EVENT_MARGIN_S:
            raise RecordError(f"{src}: the {ev[0]['event'].replace('_', '-')} of {ev[0]['stand']} at "
                              f"{ev[0]['t']:.3f} s is within {EVENT_MARGIN_S:g} s of the record's start; the fit "
                              "starts from steady rolling: keep the record's steady part before the event")
        # the steady state the fit starts from: the preset's trim at the record's first schedule (the
        # strip's presence of its event's scenario: before a tail-out at the mill's first stand its entry
        # tension is gone)
        p0 = _scenario_of(model, r, ev, 1.0)(tuple(e["t"] for e in ev))[:, 0].copy()
        key = p0.tobytes()
        if key not in trims:
            trims[key] = trim(model, p0).x
        x_trim = trims[key]
        for s in mill.stand_names:  # the record was taken at the preset's operating point
            c = f"{s}.omega_M"
            if c in r.signals:
                w = r[c][:max(2, int(round(START_S / r.dt)))]
                w = float(np.mean(w[np.isfinite(w)])) if np.isfinite(w).any() else float("nan")
                w0 = float(x_trim[model.index(c)])
                if np.isfinite(w) and abs(w / w0 - 1) > SPEED_TOLERANCE:
                    raise RecordError(f"{src}: {c} starts at {w:.4g} rad/s, the preset's steady state has {w0:.4g} "
                                      f"rad/s ({100 * (w / w0 - 1):+.1f} %, more than {100 * SPEED_TOLERANCE:g} %): the "
                                      "fit starts from the preset's steady state; set the preset's speed (--set "
                                      f"{mill.pivot}.omega_r=...) or its pass to the record's")
        for s in fit_stands:
            ch = f"{s}.shaft_torque" if f"{s}.shaft_torque" in r.signals else f"{s}.motor_torque"
            if ch not in r.signals:
                raise RecordError(f"{src}: no {s}.shaft_torque or {s}.motor_torque: the fit of "
                                  f"{', '.join(n for n in names if n.startswith(s + '.'))} needs the response of "
                                  f"{s}'s torsional mode")
            lo, hi = TORSIONAL_BAND[0] * f_t[s], TORSIONAL_BAND[1] * f_t[s]
            x = r[ch]
            band = _band_rms(x, r.dt, lo, hi)
            sig = noise_level(x)
            noise_band = sig * math.sqrt(2.0 * (hi - lo) * r.dt)  # white noise's share of the band
            if not band > EXCITATION_RATIO * noise_band:
                fitted = ", ".join(n for n in names if n.startswith(s + "."))
                raise RecordError(
                    f"{src}: {fitted} not identifiable from this record: {ch} has no excitation in {s}'s torsional "
                    f"band {lo:.3g}-{hi:.3g} Hz (band RMS {band:.3g} against {noise_band:.3g} of its noise); "
                    f"record an experiment that excites it (a torque-trim injection, vibctl experiment)")
        chans_of.append(chans)
    return {"mill": mill, "records": recs, "names": names, "channels": chans_of, "torsional_hz": f_t,
            "parametric": pm, "model": model}


# --- one record's simulation -----------------------------------------------------------------------

@dataclass
class _RecordProblem:
    """One record's data and its simulation as CasADi functions of ``z`` (the free log parameters)."""

    record: Record
    channels: list[str]
    Y: np.ndarray  # measured (nc, N)
    sigma: np.ndarray  # noise level per channel
    reading: np.ndarray  # bool per channel: delayed by the drive's readings
    sim_fun: ca.Function  # (z, P) -> Ysim (nc, N)
    sim_jac_fun: ca.Function  # (z, P) -> Ysim, dvec(Ysim)/dz
    P: np.ndarray  # the schedule per sample (np, N)
    scenario_of: object  # event times -> the record's scenario (None: no strip event)
    event_times: tuple = ()  # the strip events' times, s (detected, then refined)
    delay: int = 0

    def sim(self, z):
        return self.sim_fun(z, self.P)

    def sim_jac(self, z):
        return self.sim_jac_fun(z, self.P)

    def residual(self, Ysim: np.ndarray, delay: int | None = None) -> np.ndarray:
        """Weighted residuals (nc, N) with NaN where nothing is compared."""
        d = self.delay if delay is None else delay
        R = np.full(self.Y.shape, np.nan)
        for i in range(len(self.channels)):
            k = d if self.reading[i] else 0
            if k:
                R[i, k:] = (self.Y[i, k:] - Ysim[i, :-k]) / self.sigma[i]
            else:
                R[i] = (self.Y[i] - Ysim[i]) / self.sigma[i]
        return R

    def jac_rows(self, dY: np.ndarray, nz: int) -> np.ndarray:
        """d residual / dz, shape (nc, N, nz) (NaN rows where nothing is compared)."""
        nc, N = self.Y.shape
        D = _unvec(dY, nc, N, nz)
        J = np.full((nc, N, nz), np.nan)
        for i in range(nc):
            k = self.delay if self.reading[i] else 0
            if k:
                J[i, k:] = -D[i, :-k] / self.sigma[i]
            else:
                J[i] = -D[i] / self.sigma[i]
        return J


def _unvec(dY: np.ndarray, nc: int, N: int, nz: int) -> np.ndarray:
    """Jacobian of CasADi's column-major vec(Y) (Y: nc x N) to (nc, N, nz)."""
    return np.asarray(dY).reshape(N, nc, nz).transpose(1, 0, 2)


def _hold(x: np.ndarray) -> np.ndarray:
    """NaN replaced by the last value before it (the first by the first finite one, else 0)."""
    x = np.asarray(x, float).copy()
    ok = np.isfinite(x)
    if not ok.any():
        return np.zeros_like(x)
    if not ok[0]:
        x[0] = x[ok][0]
    for k in np.flatnonzero(~np.isfinite(x)):
        x[k] = x[k - 1]
    return x


def strip_events(record: Record) -> list[dict]:
    """The record's head bites and tail-outs (:func:`vibctl.analysis.field.detect_events`): ``{"event", "stand",
    "t"}``, ``t`` the scenario's event time (a bite's load ramp starts at it, a tail-out's ends at it)."""
    from vibctl.analysis.field import detect_events  # deferred: scipy

    return [{"event": e["event"], "stand": e["stand"], "t": float(e["t"])} for e in detect_events(record)
            if e["event"] in ("bite", "tail_out")]


def _scenario_of(model: MillModel, rec: Record, events: list[dict], excitation: float):
    """Event times -> the record's schedule (np, N): the scenario of its strip events, speed loops open."""
    from vibctl.loop.scenarios import Event, Scenario  # deferred: the loop's schedules

    def schedule(times) -> np.ndarray:
        evs = tuple(Event(e["event"], float(tt), stand=e["stand"]) for e, tt in zip(events, times))
        sc = Scenario("record", "the record's strip events", t_start=float(rec.t[0]),
                      duration=max(rec.duration, rec.dt), events=evs, excitation=excitation)
        P = sc.schedule(model, np.asarray(rec.t, float))
        P[model.schedule_index("speed_loop")] = 0.0
        return P

    return schedule


def build_problem(pm: ParametricModel, free: list[int], theta_fixed: np.ndarray, rec: Record, channels: list[str],
                   n_sub: int, excitation: float, events=None) -> _RecordProblem:
    m = pm.model
    from vibctl.plant.trim import trim  # deferred: numpy only until here

    N = rec.t.size
    events = strip_events(rec) if events is None else events
    schedule = _scenario_of(m, rec, events, excitation)
    times = tuple(e["t"] for e in events)
    P = schedule(times)
    p = P[:, 0].copy()
    tr = trim(m, p)
    # the commands: torque reference = automation torque + torque trim (speed loops open), looper torques
    U = np.zeros((m.nu, N))
    for s in m.stands:
        U[m.input_index(f"{s}.torque_trim")] = _hold(rec[f"{s}.automation_torque"]) + (
            _hold(rec[f"{s}.torque_trim"]) if f"{s}.torque_trim" in rec.signals else 0.0)
        if f"{s}.speed_trim" in rec.signals:
            U[m.input_index(f"{s}.speed_trim")] = _hold(rec[f"{s}.speed_trim"])
    for g in m.mill.gaps:
        if g.looper is not None and f"{g.name}.looper_torque" in rec.signals:
            U[m.input_index(f"{g.name}.looper_torque")] = _hold(rec[f"{g.name}.looper_torque"])
    T = np.asarray(rec.t, float)
    Psym = ca.MX.sym("P", m.np_, N)

    nz = len(free)
    z = ca.MX.sym("z", nz)
    th_parts = []
    j = 0
    for i in range(len(pm.names)):
        if i in free:
            th_parts.append(pm.nominal[i] * ca.exp(z[j]))
            j += 1
        else:
            th_parts.append(ca.MX(float(theta_fixed[i])))
    th = ca.vertcat(*th_parts)
    # the initial state: at rest at the first sample for this theta (twists and motor torques solved)
    x0 = ca.MX(ca.DM(tr.x))
    i_tw = [m.index(f"{s}.twist") for s in m.stands]
    i_TM = [m.index(f"{s}.motor_torque") for s in m.stands]
    i_wL = [m.index(f"{s}.omega_L") for s in m.stands]
    i_wM = [m.index(f"{s}.omega_M") for s in m.stands]
    i_xI = [m.index(f"{s}.speed_int") for s in m.stands]
    iu_T = [m.input_index(f"{s}.torque_trim") for s in m.stands]
    p_rest = p.copy()
    p_rest[m.schedule_index("excitation")] = 0.0
    v_sym = ca.SX.sym("v", 2 * len(m.stands))
    xs = ca.SX(ca.DM(tr.x))
    for k, (a, b) in enumerate(zip(i_tw, i_TM)):
        xs[a] = v_sym[k]
        xs[b] = v_sym[len(m.stands) + k]
        xs[i_xI[k]] = v_sym[len(m.stands) + k]  # torque reference = motor torque (no input)
    th_sx = ca.SX.sym("th", len(pm.names))
    fx = pm.f(xs, ca.DM.zeros(m.nu), p_rest, T[0], th_sx)
    eqs = ca.vertcat(*[fx[i] for i in i_wL], *[fx[i] for i in i_wM])
    newton = ca.Function("rest_newton", [v_sym, th_sx], [v_sym - ca.solve(ca.jacobian(eqs, v_sym), eqs)])
    v = ca.MX(ca.DM(np.concatenate([tr.x[i_tw], tr.x[i_TM]])))
    for _ in range(3):
        v = newton(v, th)
    ns = len(m.stands)
    for k in range(ns):
        x0[i_tw[k]] = v[k]
        x0[i_TM[k]] = v[ns + k]
        x0[i_xI[k]] = 0.0  # the torque reference is carried by the input
    dT = ca.vertcat(*[v[ns + k] - float(U[iu_T[k], 0]) for k in range(ns)])
    offset = ca.MX.zeros(m.nu, 1)
    for k in range(ns):
        offset[iu_T[k]] = dT[k]
    Umx = ca.DM(U) + ca.repmat(offset, 1, N)
    step = pm.step_function(rec.dt, n_sub)
    F = step.mapaccum("simulate", N - 1)
    X = F(x0, Umx[:, :N - 1], Psym[:, :N - 1], ca.DM(T[None, :N - 1]), ca.repmat(th, 1, N - 1))
    Xall = ca.horzcat(x0, X)
    rows = [m.output_index(c) for c in channels]
    ymap = pm.y.map(N)
    Yall = ymap(Xall, Umx, Psym, ca.DM(T[None, :]), ca.repmat(th, 1, N))
    Ysim = ca.vertcat(*[Yall[r, :] for r in rows])
    sim = ca.Function("identify_sim", [z, Psym], [Ysim])
    sim_jac = ca.Function("identify_sim_jac", [z, Psym], [Ysim, ca.jacobian(ca.vec(Ysim), z)])
    Y = np.array([np.asarray(rec[c], float) for c in channels])
    sigma = np.array([noise_level(y) for y in Y])
    for i, c in enumerate(channels):
        if not (np.isfinite(sigma[i]) and sigma[i] > 0):
            level = float(np.nanstd(Y[i])) or 1.0
            sigma[i] = 1e-6 * level
    reading = np.array([c.partition(".")[2] in READING_SIGNALS for c in channels])
    return _RecordProblem(record=rec, channels=list(channels), Y=Y, sigma=sigma, reading=reading, sim_fun=sim,
                          sim_jac_fun=sim_jac, P=P, scenario_of=schedule if events else None, event_times=times)
