"""Grey-box identification of a mill's parameters from its records: :func:`identify`.

A simulation-error least-squares fit of the nonlinear CasADi plant
(:func:`vibctl.plant.model.parametric_model`) to measured channels, driven by the record's
commands:

* **what drives the model**: under field conditions the stands' speed PI loops run in the basic
  automation, outside the plant, and the data acquisition records its torque reference
  ``S.automation_torque``.  The model's own speed loops are opened (schedule entry
  ``speed_loop`` = 0) and its torque reference is the recorded ``S.automation_torque +
  S.torque_trim``; the recorded looper torques ``G.looper_torque`` drive the loopers and the
  recorded speed trims ``S.speed_trim`` are passed on (with the speed loops open they act only
  through the automation's torque, which is recorded).  A command channel that is missing is no
  command (zero); ``S.automation_torque`` of every stand is required.
* **what it is compared with**: measured channels only, ``S.omega_M``, ``S.motor_torque``,
  ``S.shaft_torque`` (a strain gauge), ``G.tension``, ``G.looper_angle``.  The drive's readings
  lag the plant by ``delay_steps`` samples (estimated from the record when not given: the lag of
  0-3 samples with the smallest residual, see :func:`identify`); the strain gauge is
  not delayed.  Missing values (NaN) are left out.  Give the delay where it is known: from a
  record with little excitation the estimate can trade a sample of lag against the parameters.
* **weights**: each channel's residual is divided by its noise level, estimated from the record
  itself as the robust standard deviation of its second difference
  (``1.4826 MAD(d2 y) / sqrt(6)``: white noise of standard deviation s has a second difference of
  standard deviation ``sqrt(6) s``, while a 20 Hz oscillation sampled at 1 kHz is attenuated
  ``(2 pi 0.02)^2 = 0.016`` times by it).
* **schedule**: a record of steady rolling, with at most one head bite or tail-out (detected by
  :func:`vibctl.analysis.field.detect_events`): the schedule of the scenario with that event
  (:class:`vibctl.loop.scenarios.Scenario`, the strip's presence, the stand's load ramp over the
  strip end's transit), the speed loops open, the excitation (ripple) terms on, on the record's own
  clock.  The event's time is searched (golden section, :data:`EVENT_SEARCH_S`) for the smallest
  cost around the detected time before the fit and around that after it: a strip end is the
  largest excitation of a record, and a detection a few samples off would be fitted by the
  parameters.
* **initial state**: the preset's trim at that schedule, with each stand's twist and motor torque
  solved (three Newton steps, symbolic in ``theta``) so that the model is at rest at the first
  sample for every ``theta``; the difference between that motor torque and the recorded torque
  reference at the first sample is held as a constant torque offset over the record (the model's
  error in the steady load torque at this operating point, e.g. through the friction law).  The
  fit thus starts from the record's own steady state, whatever the parameters.
* **the problem**: ``z = log(theta / theta_preset)`` (parameters positive), the simulation one
  CasADi function (the RK4 sample step of :meth:`ParametricModel.step_function` ``mapaccum``-ed
  over the record) and its exact Jacobian with respect to ``z`` by CasADi's algorithmic
  differentiation, solved by Levenberg-Marquardt (a damped Gauss-Newton step on the weighted
  residuals).  Simulation error rather than multiple shooting: the records are seconds long,
  the plant is stable open-loop over that span around steady rolling, and the output-error
  problem has as many unknowns as parameters, so each iteration is one simulation with its
  sensitivities.
* **uncertainty**: the Gauss-Newton covariance ``s^2 (J^T J)^-1`` in ``z`` scaled by the
  residual variance ``s^2 = |r|^2 / (m - n)``; standard errors ``theta sigma_z``, 95 % intervals
  ``theta exp(+-1.96 sigma_z)``.  A parameter is *not determined* when its relative standard
  error exceeds :data:`MAX_RELATIVE_SE` or its correlation with another exceeds
  :data:`MAX_CORRELATION` in magnitude: it is then left at its preset value, reported with the
  reason, and the others are fitted again with it held.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from vibctl.plant.model import MillModel, ParametricModel, parameter_target, parametric_model
from vibctl.plant.params import MillParams, ParameterError, apply_overrides
from vibctl.records.io import Record, RecordError

__all__ = ["identify", "Identification", "check_fit_request", "MEASURED_SIGNALS", "MAX_RELATIVE_SE",
           "MAX_CORRELATION", "MIN_PERIODS", "EXCITATION_RATIO"]

MEASURED_SIGNALS = ("omega_M", "motor_torque", "shaft_torque", "tension", "looper_angle")
READING_SIGNALS = ("omega_M", "motor_torque", "tension", "looper_angle")  # delayed by the drive; the gauge is not
MAX_RELATIVE_SE = 0.5  # a relative standard error above this: not determined
MAX_CORRELATION = 0.99  # |correlation| with another parameter above this: not determined
MIN_PERIODS = 20  # a record spans at least this many periods of the slowest torsional mode fitted
EXCITATION_RATIO = 3.0  # band RMS of the response over the noise's share of the band, at least
TORSIONAL_BAND = (0.7, 1.4)  # the torsional band searched for excitation, as factors of the preset's frequency
Z95 = 1.959963984540054
STEP_TOL = 1e-5  # a step below this in every log parameter (a relative change of 1e-5) ends the iteration
CHI2_TOL = 0.01  # a step lowering the cost by less than this times the residual variance ends the iteration
START_S = 0.05  # s: the record's start, whose mean speed is checked against the preset's set point
SPEED_TOLERANCE = 0.02  # relative: a record starting further from the set-point speed is refused
EVENT_MARGIN_S = 0.3  # s of steady rolling a record needs before a strip event (a tail-out's ramp is 0.1 s)
EVENT_SEARCH_S = (0.01, 0.003)  # s: the event time is searched +- this around the detected one, then the fitted one


# --- the request ---------------------------------------------------------------------------------

def _mill_of(model_or_mill) -> MillParams:
    if isinstance(model_or_mill, MillModel):
        return model_or_mill.mill
    if isinstance(model_or_mill, MillParams):
        return model_or_mill
    if isinstance(model_or_mill, (str, Path)):
        from vibctl.plant.presets import load_preset  # deferred: presets read files

        return load_preset(model_or_mill)
    raise TypeError(f"identify expects a MillModel, a MillParams or a preset name, got {type(model_or_mill).__name__}")


def _records(records, map=None) -> list[Record]:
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


def _fit_names(fit) -> tuple[str, ...]:
    if isinstance(fit, str):
        fit = fit.split(",")
    names = tuple(str(n).strip() for n in (fit or ()) if str(n).strip())
    if not names:
        raise ParameterError("--fit: no parameter named; e.g. --fit F3.K,F3.J_L,F3.C")
    return names


def _default_channels(mill: MillParams, rec: Record) -> list[str]:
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
    preset's set point (the fit starts from the preset's steady state), a record with more than one
    strip event (bite, tail-out) or one within :data:`EVENT_MARGIN_S` of its start, and a stand
    parameter fitted from a record with no excitation in that stand's torsional band: the band RMS (0.7-1.4 times the preset's
    torsional frequency) of the stand's strain gauge (else its motor torque) must exceed
    :data:`EXCITATION_RATIO` times what the channel's noise level alone puts in the band.

    Returns
    -------
    dict : ``{"mill", "records", "names", "channels", "torsional_hz", "parametric", "model"}`` as checked
        (the parametric model of :func:`~vibctl.plant.model.parametric_model`, the preset's model).
    """
    mill = _mill_of(model_or_mill)
    names = _fit_names(fit)
    for n in names:
        parameter_target(mill, n)
    pm = parametric_model(mill, names)  # a name that cannot be a symbol: one line
    for n, v in zip(pm.names, pm.nominal):
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(f"--fit {n}: its preset value {v:g} is not positive; the fit is in log scale "
                                 "(give it a positive starting value with --set)")
    recs = _records(records, map)
    model = model_or_mill if isinstance(model_or_mill, MillModel) else pm.model
    if isinstance(channels, str):
        channels = [c.strip() for c in channels.split(",") if c.strip()]
    for c in channels or ():
        _check_channel_name(mill, c)
    fit_stands = sorted({parameter_target(mill, n)[1] for n in names if parameter_target(mill, n)[0] == "stand"},
                        key=mill.stand_names.index)
    f_t = _torsional_frequencies(model, fit_stands) if fit_stands else {}
    from vibctl.plant.trim import trim  # deferred: as above

    p_open = model.nominal_schedule.copy()
    p_open[model.schedule_index("speed_loop")] = 0.0
    x_trim = trim(model, p_open).x
    chans_of = []
    for r in recs:
        src = r.source or "record"
        for s in mill.stand_names:  # the record was taken at the preset's operating point
            c = f"{s}.omega_M"
            if c in r.signals:
                w = r[c][:max(2, int(round(START_S / r.dt)))]
                w = float(np.mean(w[np.isfinite(w)])) if np.isfinite(w).any() else float("nan")
                w0 = float(x_trim[model.index(c)])
                if np.isfinite(w) and abs(w / w0 - 1) > SPEED_TOLERANCE:
                    raise RecordError(f"{src}: {c} starts at {w:.4g} rad/s, the preset's set point is {w0:.4g} rad/s "
                                      f"({100 * (w / w0 - 1):+.1f} %, more than {100 * SPEED_TOLERANCE:g} %): the fit "
                                      "starts from the preset's steady state; set the preset's speed (--set "
                                      f"{mill.pivot}.omega_r=...) or its pass to the record's")
        chans = list(channels) if channels else _default_channels(mill, r)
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


def _build_problem(pm: ParametricModel, free: list[int], theta_fixed: np.ndarray, rec: Record, channels: list[str],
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


# --- the result ----------------------------------------------------------------------------------

@dataclass
class Identification:
    """The result of :func:`identify`.

    Attributes
    ----------
    mill : MillParams
        The preset the fit started from.
    names : tuple of str
        The parameters asked for (``--set`` names).
    nominal : numpy.ndarray
        Their preset values.
    estimate : numpy.ndarray
        The fitted values (the estimate of the fit in which the parameter was free, also for one
        not determined).
    values : numpy.ndarray
        What the identified preset carries: ``estimate`` where determined, the preset's value else.
    std_errors : numpy.ndarray
        Standard errors of ``estimate`` (same units).
    covariance : numpy.ndarray
        Covariance of ``log(estimate)`` (the fit's scale), rows in the order of ``names``; of the
        determined parameters from the final fit, of the others from the fit they were free in.
    correlation : numpy.ndarray
        Correlations of the first fit (every parameter free).
    determined : dict
        Name to ``None`` (determined) or the reason it is not.
    channels : dict
        Per record file, per channel: ``{"nrmse", "noise", "residual_rms", "delay_steps"}``.
    events : dict
        Per record file, its strip event (a bite or tail-out): ``[{"event", "stand", "t_detected", "t"}]``,
        ``t`` the time the fit scheduled it at (s).
    records : list of Record
    iterations, cost, wall_time_s : the solver's figures.
    """

    mill: MillParams
    names: tuple
    nominal: np.ndarray
    estimate: np.ndarray
    values: np.ndarray
    std_errors: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    determined: dict
    channels: dict
    events: dict
    records: list
    iterations: int = 0
    cost: float = 0.0
    wall_time_s: float = 0.0
    # record key -> {"record": Record, "channels": {channel: (fitted, preset simulation as read, delay)}}
    simulated: dict = field(default_factory=dict, repr=False)
    # record key -> {"measured", "preset", "identified"} FRFs (vibctl.identification.frf), or {"none": why}
    frf: dict = field(default_factory=dict, repr=False)

    @property
    def relative_std_errors(self) -> np.ndarray:
        return self.std_errors / np.abs(self.estimate)

    @property
    def intervals95(self) -> np.ndarray:
        """95 % intervals ``(lo, hi)`` per parameter, from the log scale: ``estimate exp(+-1.96 sigma_log)``."""
        s = np.minimum(np.sqrt(np.maximum(np.diag(self.covariance), 0.0)), 300.0)  # exp of more is inf anyway
        return np.column_stack([self.estimate * np.exp(-Z95 * s), self.estimate * np.exp(Z95 * s)])

    def is_determined(self, name: str) -> bool:
        return self.determined[name] is None

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def preset(self) -> MillParams:
        """The preset with the determined parameters at their fitted values (the others as they were)."""
        ov = {n: float(v) for n, v, e in zip(self.names, self.values, self.estimate) if self.determined[n] is None}
        mill = apply_overrides(self.mill, ov) if ov else self.mill
        notes = dict(self.mill.notes)
        notes.update(self.notes())
        import dataclasses  # noqa: PLC0415 - only here

        return dataclasses.replace(mill, notes=notes)

    def notes(self) -> dict[str, str]:
        """A note per fitted parameter: the record(s), the value and its standard error, or why it is not set."""
        src = ", ".join(Path(r.source).name if r.source else "a record in memory" for r in self.records)
        out = {}
        for i, n in enumerate(self.names):
            if self.determined[n] is None:
                out[n] = (f"identified from {src} (vibctl identify): {self.estimate[i]:.6g} +- "
                          f"{self.std_errors[i]:.3g} (standard error, {100 * self.relative_std_errors[i]:.2g} %); "
                          f"preset value {self.nominal[i]:.6g}")
            else:
                out[n] = (f"not determined by {src} ({self.determined[n]}): left at the preset value "
                          f"{self.nominal[i]:.6g}")
        return out

    def draws(self, n: int, seed: int = 0, as_overrides: bool = False):
        """``n`` plants drawn from the estimate: the determined parameters from the normal
        distribution of their logarithms (mean ``log(estimate)``, :attr:`covariance`), the others at
        their preset values.  Returns MillParams (or ``NAME -> value`` dicts with ``as_overrides``)."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ParameterError(f"draws: n={n!r} must be an integer >= 1")
        idx = [i for i, nm in enumerate(self.names) if self.determined[nm] is None]
        rng = np.random.default_rng(seed)
        out = []
        if idx:
            C = self.covariance[np.ix_(idx, idx)]
            Z = rng.multivariate_normal(np.log(self.estimate[idx]), C, size=int(n), method="eigh")
        for k in range(int(n)):
            ov = {self.names[i]: float(np.exp(Z[k, j])) for j, i in enumerate(idx)} if idx else {}
            out.append(ov if as_overrides else (apply_overrides(self.mill, ov) if ov else self.mill))
        return out

    def document(self) -> dict:
        """``identification.json`` (docs/contract.md)."""
        ci = self.intervals95
        params = {}
        for i, n in enumerate(self.names):
            params[n] = {
                "preset": float(self.nominal[i]), "estimate": float(self.estimate[i]), "value": float(self.values[i]),
                "std_error": float(self.std_errors[i]), "relative_std_error": float(self.relative_std_errors[i]),
                "ci95": [float(ci[i, 0]), float(ci[i, 1])], "determined": self.determined[n] is None,
                "reason": self.determined[n],
            }
        return {
            "preset": self.mill.name,
            "records": [r.source or "" for r in self.records],
            "fit": list(self.names),
            "parameters": params,
            "correlation": {"names": list(self.names), "matrix": self.correlation.tolist()},
            "covariance_log": {"names": list(self.names), "matrix": self.covariance.tolist()},
            "channels": self.channels,
            "events": self.events,
            "frf": {k: ({"none": v["none"]} if "none" in v else {kind: f.document() for kind, f in v.items()})
                    for k, v in self.frf.items()},
            "solver": {"method": "Levenberg-Marquardt on the simulation error, CasADi derivatives",
                       "iterations": int(self.iterations), "cost": float(self.cost),
                       "wall_time_s": float(self.wall_time_s)},
            "limits": {"max_relative_std_error": MAX_RELATIVE_SE, "max_correlation": MAX_CORRELATION},
        }

    def summary(self) -> str:
        """The result as a few lines of text."""
        ci = self.intervals95
        lines = [f"identified from {len(self.records)} record(s) on {self.mill.name}: "
                 f"{self.iterations} iterations, {self.wall_time_s:.1f} s"]
        for i, n in enumerate(self.names):
            state = "determined" if self.determined[n] is None else f"NOT determined ({self.determined[n]})"
            lines.append(f"  {n:14s} {self.estimate[i]:12.6g} +- {self.std_errors[i]:.3g} "
                         f"(95 % {ci[i, 0]:.6g} .. {ci[i, 1]:.6g}; preset {self.nominal[i]:.6g}) {state}")
        for src, chans in self.channels.items():
            fit = ", ".join(f"{c} {v['nrmse']:.3g}" for c, v in chans.items())
            lines.append(f"  {Path(src).name or 'record'}: normalised RMS error {fit}")
        return "\n".join(lines)

    def write(self, out) -> Path:
        """``identified.json``, ``identification.json`` and ``report.html`` into the folder ``out``."""
        from vibctl.io import write_json  # deferred: only to write
        from vibctl.reports.identification import write_identification_report  # deferred: matplotlib

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "identified.json", mill_document(self.preset()))
        write_json(out / "identification.json", self.document())
        write_identification_report(out, self)
        return out


def mill_document(mill: MillParams) -> dict:
    """A preset file's document of ``mill`` (every value explicit), which
    :func:`vibctl.plant.presets.load_preset` reads back as ``mill``."""
    import dataclasses  # noqa: PLC0415 - only here

    def values(obj, skip=()):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name not in skip}

    stands = [values(s) for s in mill.stands]
    gaps = []
    for g in mill.gaps:
        d = values(g, skip=("looper",))
        d["looper"] = values(g.looper) if g.looper is not None else None
        gaps.append(d)
    return {"name": mill.name, "description": f"{mill.name} with identified parameters (vibctl identify)",
            "paper_mode": mill.paper_mode, "pivot": mill.pivot, "strain_rate": mill.strain_rate,
            "strip_grade": mill.strip_grade, "stands": stands, "gaps": gaps, "notes": dict(mill.notes)}


# --- the fit ---------------------------------------------------------------------------------------

def _stack(problems, Ys, jac=None, nz=0):
    rs, js = [], []
    for k, pr in enumerate(problems):
        R = pr.residual(Ys[k])
        ok = np.isfinite(R)
        rs.append(R[ok])
        if jac is not None:
            J = pr.jac_rows(jac[k], nz)
            js.append(J[ok])
    r = np.concatenate(rs)
    return (r, np.concatenate(js, axis=0)) if jac is not None else r


def _lm(problems, nz: int, max_iter: int, estimate_delay: bool, z0=None):
    """Levenberg-Marquardt on the stacked weighted residuals; returns z, r, J, iterations.

    Ends when a step lowers the cost by less than :data:`CHI2_TOL` times the residual variance
    (a change of the fit far below one standard error), or every log parameter moves by less than
    :data:`STEP_TOL`.  With ``estimate_delay`` the readings' delay is chosen again (0-3 samples,
    the smallest residual) at every accepted point, from the simulation already made there.
    """
    z = np.zeros(nz) if z0 is None else np.array(z0, dtype=float)
    m = sum(int(np.isfinite(pr.Y).sum()) for pr in problems)

    def full(zz):
        Ys, Js = [], []
        for pr in problems:
            Y, dY = pr.sim_jac(zz)
            Ys.append(np.asarray(Y))
            Js.append(np.asarray(dY))
        if estimate_delay:
            for pr, Y in zip(problems, Ys):
                pr.delay = min(range(4), key=lambda d: np.nansum(pr.residual(Y, d)[pr.reading] ** 2))
        return _stack(problems, Ys, Js, nz)

    def value(zz):
        return _stack(problems, [np.asarray(pr.sim(zz)) for pr in problems])

    r, J = full(z)
    if not np.all(np.isfinite(r)) or not np.all(np.isfinite(J)):
        raise ParameterError("the model's simulation of the record is not finite at the preset's values; check "
                             "that the record matches the preset (speeds, torques, the stands it names)")
    cost = float(r @ r)
    lam = 1e-4
    it = 0
    for it in range(1, max_iter + 1):
        A = J.T @ J
        g = J.T @ r
        d = np.diag(A).copy()
        d[d <= 0] = 1.0
        improved = False
        for _ in range(12):
            try:
                dz = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            big = np.max(np.abs(dz)) if dz.size else 0.0
            if big > 0.5:  # at most a factor 1.65 per step
                dz *= 0.5 / big
            r_new = value(z + dz)
            c_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
            if c_new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        z = z + dz
        s2 = c_new / max(m - nz, 1)
        small = cost - c_new < CHI2_TOL * s2 or np.max(np.abs(dz)) < STEP_TOL
        lam = max(lam / 10.0, 1e-9)
        r, J = full(z)
        cost = float(r @ r)
        if small:
            break
    return z, r, J, it


def _refine_events(problems, z, span_s: float) -> float:
    """Each record's strip-event times moved, one by one, to the smallest cost at ``z`` within
    ``+- span_s`` (golden-section search; the detector's time is within a few samples, the schedule's
    ramp is sampled, so the cost is smooth between them).  Returns the largest move, s."""
    moved = 0.0
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for pr in problems:
        if pr.scenario_of is None:
            continue
        times = list(pr.event_times)
        for j in range(len(times)):
            def cost(tt, j=j):
                trial = list(times)
                trial[j] = tt
                pr.P = pr.scenario_of(trial)
                return float(np.nansum(pr.residual(np.asarray(pr.sim(z))) ** 2))

            a, b = times[j] - span_s, times[j] + span_s
            c, d = b - g * (b - a), a + g * (b - a)
            fc, fd = cost(c), cost(d)
            for _ in range(14):  # the interval shrinks to 0.0012 of its width
                if fc < fd:
                    b, d, fd = d, c, fc
                    c = b - g * (b - a)
                    fc = cost(c)
                else:
                    a, c, fc = c, d, fd
                    d = a + g * (b - a)
                    fd = cost(d)
            best = c if fc < fd else d
            if cost(times[j]) <= min(fc, fd):
                best = times[j]
            moved = max(moved, abs(best - times[j]))
            times[j] = best
        pr.event_times = tuple(times)
        pr.P = pr.scenario_of(times)
    return moved


def _frfs(model: MillModel, mill: MillParams, names, determined, est, recs, delay: int) -> dict:
    """Per record with a torque-trim injection: the measured frequency response (H1, coherence) from the
    trim to the stand's strain gauge and motor speed, the preset model's and the identified model's
    (:mod:`vibctl.identification.frf`); ``{"measured", "preset", "identified"}`` FRFs, or ``{"none": why}``."""
    from vibctl.identification.frf import excitation_lines_Hz, measured_frf, model_frf  # deferred: scipy
    from vibctl.plant.model import build_model  # deferred: as above

    ov = {n: float(v) for n, v in zip(names, est) if determined[n] is None}
    ident = build_model(apply_overrides(mill, ov)) if ov else model
    out = {}
    for k, rec in enumerate(recs):
        key = rec.source or f"record {k}"
        trims = [(float(np.nanstd(rec[f"{s}.torque_trim"])), s) for s in mill.stand_names
                 if f"{s}.torque_trim" in rec.signals]
        trims = [ts for ts in trims if ts[0] > 0]
        if not trims:
            out[key] = {"none": "no torque-trim injection in the record"}
            continue
        stand = max(trims)[1]
        u = np.asarray(rec[f"{stand}.torque_trim"], float)
        on = np.flatnonzero(np.isfinite(u) & (u != 0))
        outputs = tuple(c for c in (f"{stand}.shaft_torque", f"{stand}.omega_M") if c in rec.signals)
        try:
            meas = measured_frf(rec, f"{stand}.torque_trim", outputs, band_Hz=(5.0, 60.0),
                                t_span=(float(rec.t[on[0]]), float(rec.t[on[-1]])),
                                lines_Hz=excitation_lines_Hz(model, 0.5 / rec.dt))
            sensors = {"delay_steps": int(delay)}
            base = model_frf(model, f"{stand}.torque_trim", outputs, meas.f_Hz, dt=rec.dt, sensors=sensors)
            fitted = model_frf(ident, f"{stand}.torque_trim", outputs, meas.f_Hz, dt=rec.dt, sensors=sensors)
        except (ParameterError, ValueError) as e:
            out[key] = {"none": str(e).splitlines()[0]}
            continue
        out[key] = {"measured": meas, "preset": base, "identified": fitted}
    return out


def _estimate_delay(problems, z) -> None:
    """Each record's readings' delay (0-3 samples): the one with the smallest residual at ``z``."""
    for pr in problems:
        Y = np.asarray(pr.sim(z))
        pr.delay = min(range(4), key=lambda d: np.nansum(pr.residual(Y, d)[pr.reading] ** 2))


def identify(model_or_mill, records, fit, channels=None, *, map=None, delay_steps: int | None = None,
             n_sub: int = 2, excitation: float = 1.0, max_iter: int = 30,
             check: bool = True) -> Identification:
    """Fit the parameters ``fit`` of the plant to ``records`` (see the module docstring).

    Parameters
    ----------
    model_or_mill : MillModel, MillParams or preset name: the preset the fit starts from.
    records : a :class:`~vibctl.records.io.Record`, a record file or a list of them (field records
        of steady rolling; docs/records.md).
    fit : ``--set`` names, a list or a comma-separated string (``"F3.K,F3.J_L,F3.C"``).
    channels : measured channels compared (default every ``S.omega_M``, ``S.motor_torque``,
        ``S.shaft_torque``, ``G.tension``, ``G.looper_angle`` in the record).
    map : the column map of record files.
    delay_steps : samples by which the drive's readings lag the plant and the commands (None: the
        records' ``delay_steps`` metadata, which a simulated Parquet record carries, else estimated:
        the lag of 0-3 samples with the smallest residual at each accepted iterate, then the lags
        one either side, each fitted again, the lowest cost chosen).
    n_sub : RK4 substeps per sample of the model's simulation (2: the fastest pole of the presets'
        plant with the speed loops open, the torque loop's 1 / tau_T = 333 1/s, gives |lambda| h =
        0.17 at 1 kHz, where RK4's error is below 1e-6 of that mode per step).
    excitation : the schedule's excitation (ripple) switch, 1 as in steady rolling.
    max_iter : Levenberg-Marquardt iterations at most.
    check : check the request first (:func:`check_fit_request`).

    Returns
    -------
    Identification

    Raises
    ------
    ParameterError, RecordError : a request :func:`check_fit_request` refuses (one line).
    """
    import time

    t_wall = time.perf_counter()
    req = check_fit_request(model_or_mill, records, fit, channels, map) if check else None
    if req is None:
        mill = _mill_of(model_or_mill)
        names = _fit_names(fit)
        pm = parametric_model(mill, names)
        recs = _records(records, map)
        chans = [list(channels) if channels else _default_channels(mill, r) for r in recs]
    else:
        mill, names, pm, recs, chans = req["mill"], req["names"], req["parametric"], req["records"], req["channels"]
    if delay_steps is not None and not (isinstance(delay_steps, (int, np.integer)) and 0 <= delay_steps <= 100):
        raise ParameterError(f"delay_steps={delay_steps!r} must be an integer in [0, 100] (samples)")
    if delay_steps is None:  # a simulated record names its readings' delay (a Parquet file: vibctl.delay_steps)
        known = {r.meta.get("delay_steps", r.meta.get("vibctl.delay_steps")) for r in recs}
        if len(known) == 1 and None not in known:
            try:
                delay_steps = int(next(iter(known)))
            except ValueError:
                delay_steps = None
    npar = len(names)
    free = list(range(npar))
    theta_fixed = pm.nominal.copy()
    determined: dict = {n: None for n in names}
    first = None
    iterations = 0
    est = pm.nominal.copy()
    cov_full = np.zeros((npar, npar))
    while True:
        problems = [_build_problem(pm, free, theta_fixed, r, c, n_sub, excitation) for r, c in zip(recs, chans)]
        built = list(free)
        nz = len(free)
        if delay_steps is None:
            _estimate_delay(problems, np.zeros(nz))
        else:
            for pr in problems:
                pr.delay = int(delay_steps)
        _refine_events(problems, np.zeros(nz), EVENT_SEARCH_S[0])
        z, r, J, it = _lm(problems, nz, max_iter, delay_steps is None)
        iterations += it
        if _refine_events(problems, z, EVENT_SEARCH_S[1]) > 0.0:
            z, r, J, it = _lm(problems, nz, max_iter, delay_steps is None, z0=z)
            iterations += it
        if delay_steps is None:  # the delay next to the one chosen, each with its own fit: the lowest cost wins
            chosen = [pr.delay for pr in problems]
            best = (float(r @ r), chosen, z, r, J)
            for step in (-1, 1):
                trial = [min(max(d + step, 0), 3) for d in chosen]
                if trial == chosen:
                    continue
                for pr, d in zip(problems, trial):
                    pr.delay = d
                zt, rt, Jt, it = _lm(problems, nz, max_iter, False, z0=z)
                iterations += it
                if float(rt @ rt) < best[0]:
                    best = (float(rt @ rt), trial, zt, rt, Jt)
            _, chosen, z, r, J = best
            for pr, d in zip(problems, chosen):
                pr.delay = d
        m_res = r.size
        s2 = float(r @ r) / max(m_res - nz, 1)
        cov = s2 * np.linalg.pinv(J.T @ J)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        corr = cov / np.outer(np.where(se > 0, se, 1), np.where(se > 0, se, 1))
        for j, i in enumerate(free):
            est[i] = pm.nominal[i] * math.exp(z[j])
        for a, i in enumerate(free):
            for b, k in enumerate(free):
                cov_full[i, k] = cov[a, b]
        if first is None:
            first = np.eye(npar)
            first[np.ix_(free, free)] = corr
        # the parameters the data do not determine: held at the preset's value, the others fitted again
        # first the pairs the data cannot tell apart (the one with the larger error of each held), then,
        # once none is left, the parameters the data leave too uncertain
        bad = {}
        pairs = sorted(((abs(corr[a, b]), a, b) for a in range(nz) for b in range(a + 1, nz)
                        if abs(corr[a, b]) > MAX_CORRELATION), reverse=True)
        for _, a, b in pairs:
            i, k = free[a], free[b]
            if i in bad or k in bad:
                continue
            worse, other = (i, k) if se[a] >= se[b] else (k, i)
            bad[worse] = f"correlation {corr[a, b]:+.4f} with {names[other]} (|r| > {MAX_CORRELATION})"
        if not bad:
            for a, i in enumerate(free):
                if se[a] > MAX_RELATIVE_SE:
                    bad[i] = f"relative standard error {100 * se[a]:.3g} % > {100 * MAX_RELATIVE_SE:.0f} %"
        if not bad:
            break
        for i, why in bad.items():
            determined[names[i]] = why
            free.remove(i)
        if not free:
            break
    values = np.array([est[i] if determined[n] is None else pm.nominal[i] for i, n in enumerate(names)])
    se_full = est * np.sqrt(np.maximum(np.diag(cov_full), 0.0))
    # fit per channel, and the simulations for the report (fitted and preset)
    z_final = np.array([math.log(est[i] / pm.nominal[i]) for i in free]) if free else np.zeros(0)
    if free != built:  # the last fit freed what is now held: its simulation again without them
        old = problems
        problems = [_build_problem(pm, free, theta_fixed, r, c, n_sub, excitation) for r, c in zip(recs, chans)]
        for pr, o in zip(problems, old):
            pr.delay, pr.event_times, pr.P = o.delay, o.event_times, o.P
    chan_doc, sims, events_doc = {}, {}, {}
    for k, pr in enumerate(problems):
        Yf = np.asarray(pr.sim(z_final))
        Y0 = np.asarray(pr.sim(np.zeros(len(free))))
        R = pr.residual(Yf)
        key = pr.record.source or f"record {k}"
        chan_doc[key] = {}
        sims[key] = {"record": pr.record, "channels": {}}
        detected = strip_events(pr.record) if pr.event_times else []
        events_doc[key] = [{"event": e["event"], "stand": e["stand"], "t_detected": e["t"], "t": float(tt)}
                           for e, tt in zip(detected, pr.event_times)]
        for i, c in enumerate(pr.channels):
            y = pr.Y[i]
            res = R[i] * pr.sigma[i]
            ok = np.isfinite(res)
            spread = float(np.std(y[ok])) if ok.any() else float("nan")
            rms = float(np.sqrt(np.mean(res[ok] ** 2))) if ok.any() else float("nan")
            chan_doc[key][c] = {"nrmse": rms / spread if spread > 0 else None, "residual_rms": rms,
                                "noise": float(pr.sigma[i]), "delay_steps": int(pr.delay if pr.reading[i] else 0)}
            d = pr.delay if pr.reading[i] else 0
            sims[key]["channels"][c] = (np.roll(Yf[i], d), np.roll(Y0[i], d), d)
    cost = float(sum(np.nansum(pr.residual(np.asarray(pr.sim(z_final))) ** 2) for pr in problems))
    frfs = _frfs(pm.model, mill, names, determined, est, recs, delay_steps if delay_steps is not None else
                 (problems[0].delay if problems else 0))
    return Identification(mill=mill, names=tuple(names), nominal=pm.nominal.copy(), estimate=est, values=values,
                          std_errors=se_full, covariance=cov_full, correlation=first, determined=determined,
                          channels=chan_doc, events=events_doc, records=recs, iterations=iterations, cost=cost,
                          wall_time_s=time.perf_counter() - t_wall, simulated=sims, frf=frfs)
