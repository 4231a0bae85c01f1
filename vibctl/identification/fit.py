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

import numpy as np

# the parts of the fit, their public names also importable from here
from vibctl.identification.fit_problem import (EVENT_MARGIN_S, EXCITATION_RATIO, MEASURED_SIGNALS,  # noqa: F401
                                               MIN_PERIODS, READING_SIGNALS, SPEED_TOLERANCE, START_S,
                                               TORSIONAL_BAND, as_records, build_problem, check_fit_request,
                                               default_channels, fit_names, mill_of, noise_level, strip_events)
from vibctl.identification.fit_result import (MAX_CORRELATION, MAX_RELATIVE_SE, Z95,  # noqa: F401
                                              Identification, mill_document)
from vibctl.identification.fit_solver import (CHI2_TOL, STEP_TOL, estimate_delays,  # noqa: F401
                                              levenberg_marquardt, refine_events)
from vibctl.plant.model import MillModel, parametric_model
from vibctl.plant.params import MillParams, ParameterError, apply_overrides

__all__ = ["identify", "Identification", "check_fit_request", "MEASURED_SIGNALS", "MAX_RELATIVE_SE",
           "MAX_CORRELATION", "MIN_PERIODS", "EXCITATION_RATIO"]

EVENT_SEARCH_S = (0.01, 0.003)  # s: the event time is searched +- this around the detected one, then the fitted one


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
        mill = mill_of(model_or_mill)
        names = fit_names(fit)
        pm = parametric_model(mill, names)
        recs = as_records(records, map)
        chans = [list(channels) if channels else default_channels(mill, r) for r in recs]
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
        problems = [build_problem(pm, free, theta_fixed, r, c, n_sub, excitation) for r, c in zip(recs, chans)]
        built = list(free)
        nz = len(free)
        if delay_steps is None:
            estimate_delays(problems, np.zeros(nz))
        else:
            for pr in problems:
                pr.delay = int(delay_steps)
        refine_events(problems, np.zeros(nz), EVENT_SEARCH_S[0])
        z, r, J, it = levenberg_marquardt(problems, nz, max_iter, delay_steps is None)
        iterations += it
        if refine_events(problems, z, EVENT_SEARCH_S[1]) > 0.0:
            z, r, J, it = levenberg_marquardt(problems, nz, max_iter, delay_steps is None, z0=z)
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
                zt, rt, Jt, it = levenberg_marquardt(problems, nz, max_iter, False, z0=z)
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
        problems = [build_problem(pm, free, theta_fixed, r, c, n_sub, excitation) for r, c in zip(recs, chans)]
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
