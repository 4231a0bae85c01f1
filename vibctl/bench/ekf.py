"""EKF benchmarks: the step time of :class:`~vibctl.estimation.ekf.MillEKF` against a plain filterpy EKF.

This module owns the estimator's speed figure (docs/targets.md: EKF step <= 150 us) and
:func:`ekf_study`, the estimation-quality figures the tests of ``tests/test_estimation.py``
bound.  For the timing, both filters run the same one-stand model (``csp-f3``), the same compiled
prediction (:func:`~vibctl.estimation.ekf.augmented_step`), the same ``Q``, ``R``,
``P0`` and the same recorded sensor readings (a ``steady`` run under ``pi``),
interleaved sample by sample in one process, so the figures are a side-by-side
ratio.  The *plain* filter is filterpy's documented nonlinear use: an
``ExtendedKalmanFilter`` whose ``predict_x`` calls the CasADi function in the
ordinary way (``f(x, u, p, t)``, outputs converted to numpy) and sets ``F``,
followed by filterpy's generic ``predict`` covariance step and ``update(z,
HJacobian, Hx)``.  :class:`MillEKF` differs only in the call (a zero-copy CasADi
function buffer) and in its own numpy Joseph update with the shape guard.  Sharing the
prediction makes this a comparison of call paths, so ``ekf_vs_plain_max_rel_diff`` only
shows that the two run the same filter; the filter itself is checked against an
independent one (numerically integrated prediction) in the test suite.

Examples
--------
>>> r = bench_ekf(quick=True)                                    # doctest: +SKIP
>>> r["ekf_speedup_vs_plain"] > 1                                # doctest: +SKIP
True
"""
from __future__ import annotations

import gc
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vibctl.controllers import SpeedPI
from vibctl.controllers.lqr import LQRDrive, TrueDisturbance
from vibctl.estimation.ekf import MillEKF
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.estimation.consistency import consistency_runs
from vibctl.estimation.ekf import EKFTuning, nominal_torques
from vibctl.plant.trim import trim
from vibctl.analysis.metrics import compute_metrics
from vibctl.loop.simulate import SensorModel
from vibctl.registry import LQR_EKF_OPTIONS, make_controller

__all__ = ["bench_ekf", "ekf_study", "PlainFilterpyEKF", "TARGET_STEP_US"]

TARGET_STEP_US = 150.0  # docs/targets.md: EKF step on the one-stand model


class PlainFilterpyEKF(ExtendedKalmanFilter):
    """filterpy's generic EKF on the augmented model (the benchmark's reference).

    ``predict((u, p, t))`` evaluates the CasADi prediction ``step(z, u, p, t) ->
    (z_next, F)`` by an ordinary call, then filterpy's ``P = F P F' + Q``;
    ``update(z, HJacobian, Hx)`` is filterpy's own (Joseph form).
    """

    def __init__(self, step, H, Q, R, x0, P0):
        dim_z, dim_x = H.shape
        super().__init__(dim_x, dim_z)
        self._f = step
        self.H = H
        self.Q, self.R = Q.copy(), R.copy()
        self.x = np.asarray(x0, dtype=float).reshape(dim_x, 1).copy()
        self.P = P0.copy()

    def predict_x(self, u=0):
        uu, p, t = u
        z_next, F = self._f(self.x, uu, p, t)
        self.x = np.asarray(z_next)
        self.F = np.asarray(F)


class _Recorder:
    """Estimator stand-in that records what the simulator hands an estimator."""

    name = "record"

    def reset(self, ctx, y_names):
        self.ctx, self.y_names, self.calls = ctx, tuple(y_names), []
        self._nx, self._ns = ctx.model.nx, len(ctx.model.stands)
        self._x = ctx.trim.x.copy()

    def update(self, y, u_prev, p, t, torque_automation=None):
        self.calls.append((np.array(y), np.array(u_prev), np.array(p), float(t)))
        return self._x, np.zeros(self._ns)


def _record(preset: str, duration: float):
    model = build_model(load_preset(preset))
    rec = _Recorder()
    simulate(model, get_scenario("steady"), SpeedPI(), estimator=rec, duration=duration)
    return model, rec


def _time_mill_ekf(preset: str, n_steps: int) -> np.ndarray:
    model, rec = _record(preset, n_steps * 1e-3)
    est = MillEKF()
    est.reset(rec.ctx, rec.y_names)
    times = np.empty(len(rec.calls))
    gc.disable()  # as timeit does: a collection is not the filter's cost
    try:
        for k, (y, u, p, t) in enumerate(rec.calls):
            c0 = time.perf_counter()
            est.update(y, u, p, t)
            times[k] = time.perf_counter() - c0
    finally:
        gc.enable()
    return times


def _interleaved(est, plain, rec, hj, hx, scale, t_ekf, t_plain, diffs):
    """One pass over the recorded samples, the two filters timed alternately."""
    est.reset(rec.ctx, rec.y_names)
    plain.x, plain.P = est.ekf.x.copy(), est.ekf.P.copy()
    p_prev = t_prev = None
    for k, (y, u, p, t) in enumerate(rec.calls):
        c0 = time.perf_counter()
        est.update(y, u, p, t)
        c1 = time.perf_counter()
        if k > 0:
            plain.predict((u, p_prev, t_prev))
        plain.update(y.reshape(-1, 1), hj, hx)
        c2 = time.perf_counter()
        p_prev, t_prev = p, t
        t_ekf.append(c1 - c0)
        t_plain.append(c2 - c1)
        diffs.append(float(np.max(np.abs(est.ekf.x - plain.x)[:, 0] / scale)))


def bench_ekf(quick: bool = False) -> dict:
    """Median / p99 EKF step time (us) of :class:`MillEKF` and the plain filterpy EKF, side by side.

    Parameters
    ----------
    quick : a short run (0.3 s of samples, for tests) instead of 3 passes over 2 s.

    Returns
    -------
    dict
        ``ekf_step_us_median``, ``ekf_step_us_p99`` (one-stand ``csp-f3``,
        predict + update + boundary checks), ``filterpy_plain_step_us_median``,
        ``filterpy_plain_step_us_p99`` (same data, interleaved), ``ekf_speedup_vs_plain``,
        ``ekf_vs_plain_max_rel_diff`` (largest difference of the two filters'
        state estimates relative to the state scale: the same filter through
        two call paths), ``ekf_mill_step_us_median`` (three-stand ``csp-f2-f4``) and
        ``ekf_n_steps``; ``targets`` (``{figure: {target, value, met}}``, as in
        :func:`vibctl.bench.run_benchmarks`).
    """
    duration = 0.3 if quick else 2.0
    passes = 1 if quick else 3
    model, rec = _record("csp-f3", duration)
    est = MillEKF()
    est.reset(rec.ctx, rec.y_names)
    ref = est.ekf
    plain = PlainFilterpyEKF(ref.step, ref.H, ref.Q, ref.R, ref.x, ref.P)
    H = ref.H
    hj = lambda x: H  # noqa: E731 - filterpy's callables
    hx = lambda x: H @ x  # noqa: E731
    t_ekf, t_plain, diffs = [], [], [0.0]
    scale = np.concatenate([model.state_scale, np.ones(len(model.stands)) * 1e3])
    gc.disable()  # as timeit does: a collection is not the filters' cost
    try:
        for _ in range(passes):
            _interleaved(est, plain, rec, hj, hx, scale, t_ekf, t_plain, diffs)
    finally:
        gc.enable()
    max_diff = max(diffs)
    te = np.array(t_ekf) * 1e6
    tp = np.array(t_plain) * 1e6
    tm = _time_mill_ekf("csp-f2-f4", 300 if quick else 2000) * 1e6
    med = float(np.median(te))
    return {
        "ekf_step_us_median": med,
        "ekf_step_us_p99": float(np.percentile(te, 99)),
        "filterpy_plain_step_us_median": float(np.median(tp)),
        "filterpy_plain_step_us_p99": float(np.percentile(tp, 99)),
        "ekf_speedup_vs_plain": float(np.median(tp) / np.median(te)),
        "ekf_vs_plain_max_rel_diff": max_diff,
        "ekf_mill_step_us_median": float(np.median(tm)),
        "ekf_mill_step_us_p99": float(np.percentile(tm, 99)),
        "ekf_n_steps": int(te.size),
        "targets": {"ekf_step_us_median": {"target": f"<= {TARGET_STEP_US:g}", "value": med,
                                           "met": bool(med <= TARGET_STEP_US)}},
    }


def _window_err(r, stand, window):
    a, b = r.scenario.windows(r.t[-1] + r.dt)[window]
    sel = (r.t >= a) & (r.t < b)
    T = r[f"{stand}.shaft_torque"][sel]
    e = r[f"{stand}.shaft_torque_est"][sel] - T
    return 100 * float(np.sqrt(np.mean(e**2)) / abs(T.mean()))


def _convergence_s(model, n_seconds=0.6):
    sc = get_scenario("steady")
    tr = trim(model, sc.initial_schedule(model))
    x0 = tr.x.copy()
    x0[model.index("F3.twist")] *= 1.2
    x0[model.index("F3.omega_L")] *= 1.01
    d0 = 0.05 * np.array(list(nominal_torques(model).values()))
    r = simulate(model, sc, SpeedPI(), estimator=MillEKF(x0=x0, d0=d0), duration=n_seconds)
    T = r["F3.shaft_torque"]
    e = r["F3.shaft_torque_est"] - T
    rms10 = np.sqrt(np.convolve(e**2, np.ones(10) / 10, mode="valid"))
    bad = np.flatnonzero(rms10 > 0.02 * T.mean())
    return float(r.t[bad[-1] + 10] - r.t[0]) if bad.size else 0.0, 100 * float(e[0] / T.mean())


def _nees_nis(model, states=None, **kw):
    res = consistency_runs(model, get_scenario("steady"), states=states, **kw)
    skip = res.t >= res.t[0] + 0.05
    an, ai = res.nees.mean(0)[skip], res.nis.mean(0)[skip]
    lo, hi = res.chi2_band(len(res.states))
    lo_i, hi_i = res.chi2_band(res.nm)
    return {"anees": float(an.mean()), "anees_band": [float(lo), float(hi)],
            "anees_in_band_fraction": float(np.mean((an >= lo) & (an <= hi))),
            "anis": float(ai.mean()), "anis_band": [float(lo_i), float(hi_i)],
            "anis_in_band_fraction": float(np.mean((ai >= lo_i) & (ai <= hi_i))), "n_states": len(res.states),
            "n_meas": res.nm, "seeds": res.n_runs}


def ekf_study() -> dict:
    """Accuracy, convergence, consistency and output-feedback figures of the default :class:`MillEKF`.

    The numbers the tests of ``tests/test_estimation.py`` bound, printed (about 30 s):
    shaft-torque RMS error in % of each stand's mean shaft torque (``pi``,
    default sensors), convergence time from a 20 % twist / 1 % roll-speed / 5 %
    load error (10 ms moving RMS below 2 %), NEES / NIS over 20 seeds (with the
    model true, on the real plant, and with the consistent tuning), and the F3
    oscillation after ``tail-out`` under ``LQRDrive`` on the true state and on the EKF's estimate
    (like with like: the disturbance fed forward on both sides, true or estimated, or on neither).

    Returns
    -------
    dict
    """
    out: dict = {"rms_err_pct": {}, "convergence": {}, "consistency": {}}
    mill = build_model(load_preset("csp-f2-f4"))
    one = build_model(load_preset("csp-f3"))
    for sc, wins in (("steady", ("all",)), ("tail-out", ("before", "after"))):
        r = simulate(mill, get_scenario(sc), SpeedPI(), estimator=MillEKF())
        for w in wins:
            out["rms_err_pct"][f"csp-f2-f4/{sc}/{w}"] = {s: _window_err(r, s, w) for s in mill.stands}
    r = simulate(one, get_scenario("steady"), SpeedPI(), estimator=MillEKF())
    out["rms_err_pct"]["csp-f3/steady/all"] = {"F3": _window_err(r, "F3", "all")}
    for name, m in (("csp-f3", one), ("csp-f2-f4", mill)):
        t_c, e0 = _convergence_s(m)
        out["convergence"][name] = {"t_conv_s": t_c, "initial_err_pct": e0}
    f3 = [f"F3.{s}" for s in ("twist", "omega_M", "omega_L", "motor_torque", "speed_int", "load_disturbance")]
    gauss = SensorModel(encoder_counts=0)
    c = out["consistency"]
    consistent = EKFTuning(load_rw_gain=1.5)  # keeps the model-truth random walk physical
    for name, m in (("csp-f3", one), ("csp-f2-f4", mill)):
        c[f"{name}/model-truth/load_rw_gain=1.5"] = _nees_nis(
            m, duration=0.2, n_sub=1, sensors=gauss, estimator=MillEKF(sensors=gauss, tuning=consistent), truth="model")
    c["csp-f3/plant"] = _nees_nis(one, duration=0.5)
    c["csp-f2-f4/plant/F3-states"] = _nees_nis(mill, states=f3, duration=0.5)
    c["csp-f3/plant/load_rw_gain=1.5"] = _nees_nis(one, duration=0.5, estimator=MillEKF(tuning=consistent))
    c["csp-f2-f4/plant/F3-states/load_rw_gain=1.5"] = _nees_nis(mill, states=f3, duration=0.5,
                                                                estimator=MillEKF(tuning=consistent))
    sc = get_scenario("tail-out")

    def osc(ctrl, est=None):
        return compute_metrics(simulate(mill, sc, ctrl, estimator=est))["windows"]["after"]["F3"][
            "shaft_torque_osc_rms_Nm"]

    # like with like: the same law on the true state and on the EKF's estimate, without
    # feedforward, and with the (true / estimated) load-torque disturbance fed forward
    base = osc(SpeedPI())
    pairs = {"damping": (LQRDrive(feedforward=False), (LQRDrive(feedforward=False), MillEKF())),
             "feedforward": (TrueDisturbance(LQRDrive(input_filter_hz=LQR_EKF_OPTIONS["input_filter_hz"])),
                             make_controller("lqr-drive+ekf"))}
    res = {"pi_Nm": base}
    for label, (sf_ctrl, (of_ctrl, of_est)) in pairs.items():
        sf, of = osc(sf_ctrl), osc(of_ctrl, of_est)
        res[label] = {"state_feedback_ratio": sf / base, "ekf_ratio": of / base,
                      "retained_reduction": (base - of) / (base - sf)}
    out["lqr_drive_tail_out_F3_osc"] = res
    return out
