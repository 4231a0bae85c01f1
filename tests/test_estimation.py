"""Shaft-torque EKF (vibctl.estimation.ekf): model, boundary, accuracy, convergence, consistency, output feedback.

Physical facts checked here, with the reason for each tolerance next to it.  Mean shaft torques
on csp-f2-f4 under ``pi``: F2 2.05e6, F3 1.69e6, F4 0.98e6 N m; the 2 % target of F3 is about
3.4e4 N m, below the F3 oscillation itself (5.4e4 N m rms), so the trim is no estimate.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.integrate import solve_ivp

from vibctl.native.build import BufferedCall, compiled

from vibctl.controllers import SpeedPI
from vibctl.loop.contracts import Context
from vibctl.estimation.ekf import (
    DriveEKF,
    EKFTuning,
    MillEKF,
    augmented_rhs,
    augmented_step,
    expected_load_rate,
    nominal_torques,
)
from vibctl.estimation.consistency import consistency_runs
from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import SensorModel, measurement_names, simulate
from vibctl.plant.trim import trim

# 20 seeds: the ensemble mean of 20 chi-square(n) variables has a 95 % band of about +-25 % of n
# for n = 6 (chi2(120) quantiles / 20 = [4.58, 7.61]) and +-12 % for n = 26: tight enough to catch
# a factor-2 error in P, the usual symptom of a wrong Jacobian or noise bookkeeping.
SEEDS = range(20)


def _window(r, name):
    a, b = r.scenario.windows(r.t[-1] + r.dt)[name]
    return (r.t >= a) & (r.t < b)


def _rms_err_pct(r, stand, sel):
    T = r[f"{stand}.shaft_torque"][sel]
    e = r[f"{stand}.shaft_torque_est"][sel] - T
    return 100 * np.sqrt(np.mean(e**2)) / abs(T.mean())


# --------------------------------------------------------------------------- the model
def test_disturbance_enters_the_roll_equation_only(f3_model):
    m = f3_model
    tr = trim(m)
    f = augmented_rhs(m)
    dx = np.asarray(f(tr.x, [1.0e4], tr.u, tr.p, 0.0) - f(tr.x, [0.0], tr.u, tr.p, 0.0)).ravel()
    expect = np.zeros(m.nx)
    expect[m.index("F3.omega_L")] = -1.0e4 / m.mill.stand("F3").J_L  # braking extra load torque
    np.testing.assert_allclose(dx, expect, atol=1e-9)  # round-off of O(1) rates only


def test_prediction_is_the_plant_step_without_excitation(f3_model):
    m = f3_model
    tr = trim(m)
    x = tr.x * (1 + 1e-3 * np.arange(m.nx))  # off trim, so the dynamics act
    p_on = tr.p.copy()
    p_on[m.schedule_index("excitation")] = 1.0
    p_off = tr.p.copy()
    p_off[m.schedule_index("excitation")] = 0.0
    z = np.concatenate([x, [0.0]])
    zn, _ = augmented_step(m, 1e-3, 4)(z, tr.u, p_on, 0.37)
    ref = m.step_function(1e-3, 4)(x, tr.u, p_off, 0.37)
    # same RK4 arithmetic on the same right-hand side: equal to round-off (relative to the state scale)
    np.testing.assert_allclose(np.asarray(zn).ravel()[: m.nx] / m.state_scale,
                               np.asarray(ref).ravel() / m.state_scale, atol=1e-9)


@pytest.mark.parametrize("preset", ["f3_model", "mill_model"])
def test_jacobian_matches_finite_differences(preset, request):
    m = request.getfixturevalue(preset)
    tr = trim(m)
    step = augmented_step(m, 1e-3, 1)
    ns = len(m.stands)
    scale = np.concatenate([m.state_scale, 0.01 * np.array(list(nominal_torques(m).values()))])
    z = np.concatenate([tr.x, np.zeros(ns)]) + 0.3 * scale  # a point away from the trim
    _, F = step(z, tr.u, tr.p, 0.1)
    F = np.asarray(F)
    Ffd = np.empty_like(F)
    for j in range(z.size):
        h = 1e-4 * scale[j]
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        fp, fm = (np.asarray(step(zz, tr.u, tr.p, 0.1)[0]).ravel() for zz in (zp, zm))
        Ffd[:, j] = (fp - fm) / (2 * h)
    # compare in scaled units; central differences at 1e-4 of the scale are good to ~1e-7 here
    Fs = F * scale[None, :] / scale[:, None]
    Ffds = Ffd * scale[None, :] / scale[:, None]
    assert np.max(np.abs(Fs - Ffds)) < 1e-5 * max(1.0, np.max(np.abs(Fs)))
    # the disturbance block is the identity (random walk)
    np.testing.assert_array_equal(F[m.nx:, m.nx:], np.eye(ns))


def test_expected_load_rate_matches_the_simulated_disturbance(f3_model):
    """The Q of d is scaled by expected_load_rate: it must be the rate the excitation really has."""
    m = f3_model
    sc = get_scenario("steady")
    r = simulate(m, sc, SpeedPI())
    P = sc.schedule(m, r.t)
    P_off = P.copy()
    P_off[m.schedule_index("excitation")] = 0.0
    X = np.vstack([r[n] if n in r.signals else np.zeros(r.t.size) for n in m.state_names])
    U = np.zeros((m.nu, r.t.size))
    i = m.output_index("F3.load_torque")
    ymap = m.y.map(r.t.size)
    d_true = np.asarray(ymap(X, U, P, r.t))[i] - np.asarray(ymap(X, U, P_off, r.t))[i]
    rate_sim = np.std(np.diff(d_true[200:])) / r.dt
    # the analytic rms rate adds independent lines in quadrature; 2 s hold ~30 beats of the
    # 1.6 Hz tooth-line difference, so 10 % covers the finite record
    assert rate_sim == pytest.approx(expected_load_rate(m)["F3"], rel=0.10)


# --------------------------------------------------------------------------- the boundary
def _f3_filter(f3_model):
    tr = trim(f3_model)
    est = MillEKF()
    est.reset(Context(f3_model, tr, 1e-3), measurement_names(f3_model))
    est.update(tr.x[[f3_model.index("F3.omega_M"), f3_model.index("F3.motor_torque")]], tr.u, tr.p, 0.0)
    return est, tr


def test_naive_filterpy_update_broadcasts_a_flat_measurement(f3_model):
    """The hazard the guard exists for: filterpy turns a flat (m,) reading into an (n, m) state."""
    est, tr = _f3_filter(f3_model)
    k = est.ekf
    naive = ExtendedKalmanFilter(k.dim_x, k.dim_z)
    naive.x, naive.P, naive.R, naive.Q = k.x.copy(), k.P.copy(), k.R.copy(), k.Q.copy()
    z = (k.H @ k.x)[:, 0] + np.array([1e-3, 1e3])
    naive.update(z, lambda x: k.H, lambda x: k.H @ x)
    assert naive.x.shape == (k.dim_x, k.dim_z)  # silently wrong, no error raised


def test_shape_guard_reshapes_flat_readings_and_rejects_wrong_sizes(f3_model):
    est, tr = _f3_filter(f3_model)
    k = est.ekf
    z = (k.H @ k.x)[:, 0] + np.array([1e-3, 1e3])
    a = DriveEKF(k._step, k.H, k.Q, k.R, k.x, k.P)
    b = DriveEKF(k._step, k.H, k.Q, k.R, k.x, k.P)
    a.update(z)  # flat, as a sensor array arrives: would broadcast in filterpy's update
    b.update(z.reshape(-1, 1))
    assert a.x.shape == (k.dim_x, 1) and a.P.shape == (k.dim_x, k.dim_x)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    # the estimator interface: same result for (m,) and (m, 1), errors for anything else
    x1, d1 = est.update(z, tr.u, tr.p, 1e-3)
    assert x1.shape == (f3_model.nx,) and d1.shape == (1,)
    for bad in (np.zeros(3), np.zeros((1, 2)), np.zeros((2, 2))):
        with pytest.raises(ParameterError, match="shape"):
            est.update(bad, tr.u, tr.p, 2e-3)
    with pytest.raises(ParameterError, match="u_prev"):
        est.update(z, np.zeros(f3_model.nu + 1), tr.p, 2e-3)


def test_missing_readings_are_left_out_of_the_update(f3_model):
    est, tr = _f3_filter(f3_model)
    ref, _ = _f3_filter(f3_model)
    z = (est.H @ est.x)[:, 0] + np.array([2e-3, 5e3])
    x_nan, _ = est.update(np.array([z[0], np.nan]), tr.u, tr.p, 1e-3)
    # the reference: the same prediction, then an update with the speed row only
    ref.ekf.predict(tr.u, tr.p, 0.0)
    ref.ekf.joseph_update(z[:1, None], ref.H[:1], ref.R[:1, :1], ref.H[:1] @ ref.x)
    assert np.all(np.isfinite(x_nan))
    np.testing.assert_allclose(x_nan, ref.x[: f3_model.nx, 0], rtol=1e-12)


def test_bad_settings_raise_parameter_errors(f3_model):
    with pytest.raises(ParameterError, match="load_rw_gain"):
        EKFTuning(load_rw_gain=-1.0)
    with pytest.raises(ParameterError, match="n_sub"):
        MillEKF(n_sub=0)
    est = MillEKF()
    with pytest.raises(ParameterError, match="before reset"):
        est.update(np.zeros(2), np.zeros(2), np.zeros(7), 0.0)
    with pytest.raises(ParameterError, match="not a state"):
        est.reset(Context(f3_model, trim(f3_model), 1e-3), ("F3.shaft_torque",))


# --------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("scenario, windows", [("steady", ("all",)), ("tail-out", ("before", "after"))])
def test_shaft_torque_error_within_2pct_on_the_mill(mill_model, scenario, windows):
    r = simulate(mill_model, get_scenario(scenario), SpeedPI(), estimator=MillEKF())
    assert r.status == "ok"
    for w in windows:
        sel = _window(r, w)
        # target: RMS error <= 2 % of the stand's mean shaft torque (docs/targets.md); measured
        # 0.4 % on F3, so the margin covers retuning, not luck
        assert _rms_err_pct(r, "F3", sel) <= 2.0, w
        if w != "after":  # after tail-out F2 runs empty: 2 % of ~0 is no criterion
            assert _rms_err_pct(r, "F2", sel) <= 2.0, w
        assert _rms_err_pct(r, "F4", sel) <= 2.0, w


def test_shaft_torque_error_within_2pct_on_one_stand(f3_model):
    # paper mode: 1 % motor ripple, 2 % tension ripples and the tooth lines all on F3
    r = simulate(f3_model, get_scenario("steady"), SpeedPI(), estimator=MillEKF())
    assert _rms_err_pct(r, "F3", _window(r, "all")) <= 2.0


@pytest.mark.parametrize("preset", ["f3_model", "mill_model"])
def test_converges_from_a_wrong_initial_estimate_within_three_periods(preset, request):
    m = request.getfixturevalue(preset)
    sc = get_scenario("steady")
    tr = trim(m, sc.initial_schedule(m))
    x0 = tr.x.copy()
    x0[m.index("F3.twist")] *= 1.2  # 20 % shaft-torque error
    x0[m.index("F3.omega_L")] *= 1.01  # roll 1 % fast (50 mrad/s)
    d0 = 0.05 * np.array(list(nominal_torques(m).values()))  # load-torque estimate 5 % off
    r = simulate(m, sc, SpeedPI(), estimator=MillEKF(x0=x0, d0=d0), duration=0.6)
    T = r["F3.shaft_torque"]
    e = r["F3.shaft_torque_est"] - T
    assert abs(e[0]) > 0.15 * T.mean()  # the test starts far off
    # 10 ms moving RMS: the error's noise (about 0.6 % rms on F3) is not a convergence failure
    rms10 = np.sqrt(np.convolve(e**2, np.ones(10) / 10, mode="valid"))
    bad = np.flatnonzero(rms10 > 0.02 * T.mean())
    t_conv = r.t[bad[-1] + 10] - r.t[0] if bad.size else 0.0
    # three torsional periods of the 17-20 Hz mode: 0.15 s
    assert t_conv <= 0.15


# --------------------------------------------------------------------------- consistency
def _mean_in_band(res, dof, values):
    lo, hi = res.chi2_band(dof)
    return lo, float(values.mean()), hi


@pytest.mark.parametrize("preset", ["f3_model", "mill_model"])
def test_nees_nis_consistent_when_the_filter_model_is_true(preset, request):
    """Truth = the augmented model driven by the filter's own Q (d a true random walk), Gaussian
    sensors: the ensemble NEES / NIS must follow chi-square(n) / chi-square(m).

    The check is of the machinery (Jacobian, Joseph update, noise bookkeeping), which does not
    depend on the Q values; the consistent tuning (load_rw_gain = 1.5) keeps the truth's random
    walk physical (about 3 % of T_nom in 0.2 s).  With the default gain 20 that walk moves F3's
    load by ~50 % of T_nom in 0.2 s and drives the mill into its torque and tension limits, where
    no Gaussian statistic holds."""
    m = request.getfixturevalue(preset)
    sens = SensorModel(encoder_counts=0)  # pure Gaussian speed noise, as R assumes
    res = consistency_runs(m, get_scenario("steady"), seeds=SEEDS, duration=0.2, n_sub=1, sensors=sens,
                           estimator=MillEKF(sensors=sens, tuning=EKFTuning(load_rw_gain=1.5)), truth="model")
    n, m = len(res.states), res.nm
    anees, anis = res.nees.mean(0), res.nis.mean(0)
    lo, mean, hi = _mean_in_band(res, n, anees)
    # the time mean of the ensemble NEES varies less than one sample of it, so the per-sample
    # 95 % band is a valid (conservative) band for the time mean as well
    assert lo <= mean <= hi
    lo_i, mean_i, hi_i = _mean_in_band(res, m, anis)
    assert lo_i <= mean_i <= hi_i
    # per sample: 95 % expected inside; the samples are correlated over a few ms, so 200 of them
    # are ~20 independent draws (binomial sd ~0.05): 0.85 is two standard deviations below
    assert np.mean((anees >= lo) & (anees <= hi)) >= 0.85
    assert np.mean((anis >= lo_i) & (anis <= hi_i)) >= 0.85


@pytest.mark.parametrize("preset", ["f3_model", "mill_model"])
def test_nees_nis_on_the_real_plant(preset, request):
    """Real plant (tooth lines, ripples, encoder quantization): the NIS, which a drive can check
    without the truth, is consistent; the NEES is not above the band (never overconfident)."""
    m = request.getfixturevalue(preset)
    states = [f"F3.{s}" for s in ("twist", "omega_M", "omega_L", "motor_torque", "speed_int", "load_disturbance")]
    res = consistency_runs(m, get_scenario("steady"), seeds=SEEDS, duration=0.5, states=states)
    skip = res.t >= res.t[0] + 0.05  # the first 50 ms carry the drawn initial errors
    lo_i, mean_i, hi_i = _mean_in_band(res, res.nm, res.nis.mean(0)[skip])
    assert lo_i <= mean_i <= hi_i
    _, mean, hi = _mean_in_band(res, len(states), res.nees.mean(0)[skip])
    assert mean <= hi
    # the shaft-torque error of these runs (initial errors included after 50 ms) stays below 2 %
    err = np.sqrt(np.mean(res.shaft_err[:, skip, m.stands.index("F3")] ** 2))
    assert err <= 0.02 * res.shaft_mean[m.stands.index("F3")]


def test_nees_two_sided_consistent_with_the_consistent_tuning(f3_model):
    """With load_rw_gain = 1.5 (documented) the random walk's covariance matches the lag error of
    the tooth lines: the NEES lies inside its two-sided band on the real plant too."""
    res = consistency_runs(f3_model, get_scenario("steady"), seeds=SEEDS, duration=0.5,
                           estimator=MillEKF(tuning=EKFTuning(load_rw_gain=1.5)))
    skip = res.t >= res.t[0] + 0.05
    lo, mean, hi = _mean_in_band(res, len(res.states), res.nees.mean(0)[skip])
    assert lo <= mean <= hi


# --------------------------------------------------------------------------- output feedback
@pytest.fixture(scope="module")
def tail_out_runs(mill_model):
    """F3 oscillation after tail-out: PI, and LQRDrive on the true state and on the EKF's estimate.

    Like with like: without feedforward both loops run the same damping law; with feedforward
    the state-feedback loop gets the true load-torque disturbance (``TrueDisturbance``) where
    the output-feedback loop gets the EKF's estimate of it (the registry's ``lqr-drive+ekf``:
    a lead for the estimate's lag, and a command filter, which the state-feedback loop gets too).
    """
    lqr = pytest.importorskip("vibctl.controllers.lqr")
    from vibctl.analysis.metrics import compute_metrics
    from vibctl.registry import LQR_EKF_OPTIONS, make_controller

    sc = get_scenario("tail-out")

    def osc(controller, estimator=None):
        r = simulate(mill_model, sc, controller, estimator=estimator)
        assert r.status == "ok"
        return compute_metrics(r)["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"]

    of_ff, ekf = make_controller("lqr-drive+ekf")
    return {
        "pi": osc(SpeedPI()),
        "sf": osc(lqr.LQRDrive(feedforward=False)),
        "of": osc(lqr.LQRDrive(feedforward=False), MillEKF()),
        "sf_ff": osc(lqr.TrueDisturbance(lqr.LQRDrive(input_filter_hz=LQR_EKF_OPTIONS["input_filter_hz"]))),
        "of_ff": osc(of_ff, ekf),
    }


@pytest.mark.parametrize("pair", [("sf", "of"), ("sf_ff", "of_ff")], ids=["damping", "with-feedforward"])
def test_output_feedback_keeps_80pct_of_the_state_feedback_reduction(tail_out_runs, pair):
    base = tail_out_runs["pi"]
    sf, of = (tail_out_runs[k] for k in pair)
    assert sf < 0.5 * base  # the state-feedback design reduces F3's oscillation a lot (0.20 / 0.042 of PI)
    # docs/targets.md: the output-feedback loop keeps >= 80 % of the state-feedback reduction;
    # measured 99 % (damping only: 0.208 against 0.203 of PI) and 93 % (estimated against true
    # disturbance fed forward: 0.112 against 0.042 of PI)
    assert (base - of) >= 0.8 * (base - sf)


# --------------------------------------------------------------------------- an independent filter
class _IntegratedEKF(ExtendedKalmanFilter):
    """filterpy's plain EKF whose prediction integrates the continuous augmented model numerically.

    ``x`` and the transition matrix ``F`` come from :func:`scipy.integrate.solve_ivp` (DOP853,
    ``rtol = 1e-10``) on the ODE ``z' = f_aug(z)`` together with its variational equation
    ``Phi' = (df_aug/dz) Phi``, inputs and schedule held over the sample, excitation off; the
    covariance step and the update are filterpy's own.  Nothing is shared with
    :class:`MillEKF` but the model equations, ``H``, ``Q``, ``R`` and the initial values.
    """

    def __init__(self, model, H, Q, R, x0, P0, dt, scale):
        dim_z, dim_x = H.shape
        super().__init__(dim_x, dim_z)
        nx, ns = model.nx, len(model.stands)
        z = ca.SX.sym("z", nx + ns)
        Phi = ca.SX.sym("Phi", nx + ns, nx + ns)
        u, p, t = ca.SX.sym("u", model.nu), ca.SX.sym("p", model.np_), ca.SX.sym("t")
        zdot = ca.vertcat(augmented_rhs(model)(z[:nx], z[nx:], u, p, t), ca.SX.zeros(ns))
        var = ca.densify(ca.vertcat(zdot, ca.vec(ca.mtimes(ca.jacobian(zdot, z), Phi))))
        self._rhs = BufferedCall(compiled(ca.Function("ekf_test_var", [z, Phi, u, p, t], [var])))
        self._iexc, self._n, self._dt = model.schedule_index("excitation"), nx + ns, dt
        self._atol = np.concatenate([scale, np.full((nx + ns) ** 2, 1e-3)]) * 1e-10
        self.H, self.Q, self.R = H, Q.copy(), R.copy()
        self.x = np.asarray(x0, dtype=float).reshape(-1, 1).copy()
        self.P = P0.copy()

    def predict_x(self, u=0):
        uu, p, t = u
        n, a = self._n, self._rhs.args
        a[2][:] = uu
        a[3][:] = p
        a[3][self._iexc] = 0.0

        def rhs(tt, w):
            a[0][:], a[1][:], a[4][0] = w[:n], w[n:], tt
            self._rhs()
            return self._rhs.res[0].copy()

        w0 = np.concatenate([self.x[:, 0], np.eye(n).ravel(order="F")])
        s = solve_ivp(rhs, (t, t + self._dt), w0, method="DOP853", rtol=1e-10, atol=self._atol)
        self.x = s.y[:n, -1].reshape(-1, 1)
        self.F = s.y[n:, -1].reshape(n, n, order="F")


class _Recorder:
    """Estimator stand-in: records what the simulator hands an estimator (readings, inputs, schedule)."""

    name = "record"

    def reset(self, ctx, y_names):
        self.ctx, self.y_names, self.calls = ctx, tuple(y_names), []
        self._x, self._ns = ctx.trim.x.copy(), len(ctx.model.stands)

    def update(self, y, u_prev, p, t, torque_automation=None):
        self.calls.append((np.array(y), np.array(u_prev), np.array(p), float(t)))
        return self._x, np.zeros(self._ns)


def test_mill_ekf_agrees_with_an_independent_integrated_filter(f3_model):
    """MillEKF (compiled RK4 prediction, exact discrete Jacobian, own Joseph update) against a plain
    filterpy EKF on a numerically integrated prediction, on the same recorded readings.

    The two differ by MillEKF's RK4 truncation error only, so the difference must be small and
    shrink as RK4's fourth order says: with 4 substeps instead of 1, by about 4^4 = 256.
    """
    m = f3_model
    rec = _Recorder()
    simulate(m, get_scenario("steady"), SpeedPI(), estimator=rec, duration=0.1)
    scale = np.concatenate([m.state_scale, 0.01 * np.array(list(nominal_torques(m).values()))])
    worst = {}
    for n_sub in (1, 4):
        est = MillEKF(n_sub=n_sub)
        est.reset(rec.ctx, rec.y_names)
        k = est.ekf
        ref = _IntegratedEKF(m, k.H, k.Q, k.R, k.x, k.P, rec.ctx.dt, scale)
        diff, p_prev, t_prev = 0.0, None, None
        for i, (y, u, p, t) in enumerate(rec.calls):
            est.update(y, u, p, t)
            if i > 0:
                ref.predict((u, p_prev, t_prev))
            ref.update(y.reshape(-1, 1), lambda x: k.H, lambda x: k.H @ x)
            p_prev, t_prev = p, t
            diff = max(diff, float(np.max(np.abs(est.ekf.x[:, 0] - ref.x[:, 0]) / scale)))
        worst[n_sub] = diff
    # one substep: measured 3.2e-4 of the state scale (roll speed and load estimate, where the
    # 1 ms step is coarsest against the motor-torque loop); 1e-3 is 0.1 % of the scale, well
    # below the filter's own error (~1 % of the scale)
    assert worst[1] <= 1e-3
    # fourth order: measured 1/310; at least 1/100 (a first-order error, or a shared bug in the
    # prediction that does not converge, gives ~1/4 or ~1)
    assert worst[4] <= worst[1] / 100


# --------------------------------------------------------------------------- speed
@pytest.mark.serial  # a speed ratio: run alone, after the parallel part of `make test`
def test_field_checks_do_not_make_the_filter_slower_than_plain_filterpy():
    from vibctl.bench.ekf import bench_ekf

    r = bench_ekf(quick=True)
    # the absolute step time (target 150 us on one stand, docs/targets.md) is a benchmark figure
    # (`vibctl bench`: ekf_step_us_median), not a unit test: it depends on the machine's load.
    assert np.isfinite(r["ekf_step_us_median"]) and r["ekf_step_us_median"] > 0.0
    # the same data through filterpy's generic EKF (no gate, no stale check), interleaved sample by
    # sample in one process, so machine load cancels: measured 1.17-1.23x (2.3x before the field
    # EKF's per-sample checks); the checks must not make the filter slower than the plain one
    assert r["ekf_speedup_vs_plain"] >= 1.0


def test_a_diverged_filter_never_hands_out_a_non_finite_estimate(f3_model):
    est, tr = _f3_filter(f3_model)
    x_good = est.x[:, 0].copy()
    est.ekf.P = np.full_like(est.ekf.P, np.inf)  # a numerical fault: the posterior becomes NaN
    z = (est.H @ est.x)[:, 0]
    with np.errstate(invalid="ignore"):
        x, d = est.update(z, tr.u, tr.p, 1e-3)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(d))
    assert est.stats()["estimator_restarts"] == 1
    np.testing.assert_allclose(x, x_good[: f3_model.nx])
