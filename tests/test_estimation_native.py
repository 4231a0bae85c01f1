"""The field EKF's one-call sample (vibctl.estimation.ekf_numerics.ekf_sample): compiled, interpreted, reference.

Under field conditions :class:`MillEKF` runs one compiled call per sample; without a compiler
CasADi's virtual machine evaluates the same function; the reference path (``native=False``: the
filterpy-based :class:`DriveEKF`, numpy gate and queue) is the same filter written the textbook
way.  All get the same recorded readings here: compiled and interpreted must agree bit for bit,
the reference to rounding (sequential scalar updates against the Joseph form with an inverse).
"""
import os
import stat

import numpy as np
import pytest

from vibctl.native.build import have_compiler
from vibctl.controllers import SpeedPI
from vibctl.estimation.ekf import MillEKF
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from recorders import Recorder

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler: the native sample cannot be built")


FAULTS = ["spike:F3.omega_M@4.3=1000", "dropout:F3.motor_torque@4.4+0.05", "stuck:F2.omega_M@4.9+0.1"]


@pytest.fixture(scope="module")
def field_record(mill_model):
    c, e = make_controller("lqr-drive+ekf")
    rec = Recorder(e)
    simulate(mill_model, get_scenario("tail-out"), c, estimator=rec, seed=0, conditions="field", faults=FAULTS,
             duration=1.6)
    return rec


@needs_cc
def test_native_sample_agrees_with_the_reference_path(mill_model, field_record):
    rec = field_record
    ctx = rec.ctx
    nat, ref = make_controller("lqr-drive+ekf")[1], make_controller("lqr-drive+ekf")[1]
    nat.native, ref.native = True, False
    nat.reset(ctx, rec.y_names)
    ref.reset(ctx, rec.y_names)
    assert nat.is_native and not ref.is_native
    nx = mill_model.nx
    # scale of the augmented state: the model's state scale, the bound's torque unit for d
    scale = np.concatenate([mill_model.state_scale, nat._bound[nx:] / 3.0])
    calls = list(rec.calls)
    # a persistent 1000 rad/s error on every speed reading for 8 samples: gated gate_reset = 5 times,
    # then accepted as a real change; the estimate leaves its bounds and the filter restarts
    iw = [i for i, n in enumerate(rec.y_names) if n.endswith("omega_M")]
    k0 = 1100
    for k in range(k0, k0 + 8):
        y = calls[k][0].copy()
        y[iw] += 1000.0
        calls[k] = (y,) + calls[k][1:]
    worst_z = worst_x = worst_P = 0.0
    for y, u, p, t, applied in calls:
        xa, da = nat.update(y, u, p, t, torque_automation=applied)
        xb, db = ref.update(y, u, p, t, torque_automation=applied)
        assert nat.stats() == ref.stats()
        worst_x = max(worst_x, float(np.max(np.abs(np.r_[xa, da] - np.r_[xb, db]) / scale)))
        worst_z = max(worst_z, float(np.max(np.abs(nat.x - ref.x)[:, 0] / scale)))
        Pb = ref.P
        sd = np.sqrt(np.diag(Pb))
        worst_P = max(worst_P, float(np.max(np.abs(nat.P - Pb) / np.outer(sd, sd))))
    st = nat.stats()
    # every fault was seen: the spike and the stuck encoder are rejected, the forced error restarts
    assert st["rejected_measurements"] >= 1 + 100 and st["estimator_restarts"] >= 1
    # rounding only: measured 1.2e-9 of the state scale (at the restart) and 4e-13 of the
    # standard deviations (covariance); 1e-7 leaves room for other compilers, while a slip
    # (the forward prediction through the delay left out) shows at 9 state scales
    assert worst_z <= 1e-7 and worst_x <= 1e-7
    assert worst_P <= 1e-7
    assert np.isnan(nat.nis) == np.isnan(ref.nis)


@needs_cc
def test_native_sample_checks_its_inputs(mill_model, field_record):
    est = make_controller("lqr-drive+ekf")[1]
    est.reset(field_record.ctx, field_record.y_names)
    y, u, p, t, _ = field_record.calls[0]
    assert est.is_native
    with pytest.raises(ParameterError, match="readings"):
        est.update(y[:-1], u, p, t)
    with pytest.raises(ParameterError, match="p has shape"):
        est.update(y, u, p[:-1], t)
    est.update(y, u, p, t)  # the first update predicts nothing: no automation torque read yet
    y1, u1, p1, t1, T1 = field_record.calls[1]
    with pytest.raises(ParameterError, match="needs torque_automation"):
        est.update(y1, u1, p1, t1)
    with pytest.raises(ParameterError, match="torque_automation has shape"):
        est.update(y1, u1, p1, t1, torque_automation=T1[:-1])
    with pytest.raises(ParameterError, match="native"):
        MillEKF(native="yes")


@needs_cc
def test_native_sample_takes_any_input_form_alike(field_record):
    """Float vectors go into the sample's buffers as they are, other forms (columns, lists) are
    converted first: the same numbers, so the same estimates bit for bit; and an estimate handed
    out is the caller's own (the next sample writes elsewhere)."""
    rec = field_record
    a, b = make_controller("lqr-drive+ekf")[1], make_controller("lqr-drive+ekf")[1]
    a.reset(rec.ctx, rec.y_names)
    b.reset(rec.ctx, rec.y_names)
    kept = []
    for y, u, p, t, applied in rec.calls[:700]:  # through the spike (4.3 s) and the dropout (4.4 s)
        xa, da = a.update(y, u, p, t, torque_automation=applied)
        xb, db = b.update(y.reshape(-1, 1), u.tolist(), p.reshape(-1, 1),
                          t, torque_automation=None if applied is None else applied.tolist())
        # equal bit for bit: the conversions change no number (float64 values copied)
        assert np.array_equal(np.r_[xa, da], np.r_[xb, db])
        kept.append((xa, da, np.r_[xa, da]))
    assert np.array_equal(a._nat.cur, b._nat.cur, equal_nan=True)
    assert a.stats() == b.stats() and a.stats()["rejected_measurements"] >= 1
    # the estimates handed out are unchanged by the samples after them (exact: nothing writes them)
    assert all(np.array_equal(np.r_[x, d], both) for x, d, both in kept)
    assert len({np.r_[x, d].tobytes() for x, d, _ in kept[1:]}) > 100  # the estimates do move


@needs_cc
def test_compiled_and_interpreted_sample_agree_bit_for_bit(field_record):
    """The library is built without fused multiply-adds: it computes what CasADi's virtual machine
    computes (the path without a compiler), so runs with and without compiled code agree."""
    from vibctl.estimation.sample import NativeSample

    rec = field_record
    ctx = rec.ctx
    a, b = make_controller("lqr-drive+ekf")[1], make_controller("lqr-drive+ekf")[1]
    a.reset(ctx, rec.y_names)
    b.reset(ctx, rec.y_names)
    assert a.is_compiled
    st, par = b._nat.cur.copy(), b._nat.params.copy()
    b._nat = NativeSample(b._nat._fa.f, None, b._nat.layout)  # the same function, no library
    b._nat.cur[:], b._nat.params[:] = st, par
    assert b.is_native and not b.is_compiled
    for y, u, p, t, applied in rec.calls[:700]:  # through the spike (4.3 s) and the dropout (4.4 s)
        xa, da = a.update(y, u, p, t, torque_automation=applied)
        xb, db = b.update(y, u, p, t, torque_automation=applied)
        assert np.array_equal(np.r_[xa, da], np.r_[xb, db])
        assert np.array_equal(a._nat.cur, b._nat.cur, equal_nan=True)
    assert a.stats() == b.stats() and a.stats()["rejected_measurements"] >= 1


def _field_run_without_native(monkeypatch):
    model = build_model(load_preset("csp-f3"))  # a fresh model: nothing compiled cached in it
    est = MillEKF()
    r = simulate(model, get_scenario("steady"), SpeedPI(), estimator=est, conditions="field", duration=0.1)
    return est, r


def test_no_compiler_runs_the_sample_interpreted(monkeypatch):
    monkeypatch.setenv("VIBCTL_NO_CODEGEN", "1")
    est, r = _field_run_without_native(monkeypatch)
    assert est.is_native and not est.is_compiled
    assert r.status == "ok" and np.all(np.isfinite(r["F3.shaft_torque_est"]))


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a folder the user cannot write")
def test_unwritable_cache_runs_the_sample_interpreted(monkeypatch, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    monkeypatch.setenv("VIBCTL_CACHE", str(ro))
    try:
        est, r = _field_run_without_native(monkeypatch)
    finally:
        ro.chmod(stat.S_IRWXU)
    assert est.is_native and not est.is_compiled
    assert r.status == "ok" and np.all(np.isfinite(r["F3.shaft_torque_est"]))


@pytest.mark.parametrize("n_sub", [1, 2])
def test_chain_rule_jacobian_is_the_derivative_of_the_step(mill_model, n_sub):
    """The prediction Jacobian (chain rule through the RK4 stages) against CasADi's derivative of
    the whole step, at perturbed states and with a clipped (negative) tension."""
    import casadi as ca

    from vibctl.estimation.ekf_numerics import augmented_step_function
    from vibctl.plant.trim import trim

    m = mill_model
    tr = trim(m)
    nz = m.nx + len(m.stands)
    step = augmented_step_function(m, 1e-3, n_sub)
    z, u, p = ca.SX.sym("z", nz), ca.SX.sym("u", m.nu), ca.SX.sym("p", m.np_)
    z_next, F = step(z, u, p, 0.0)
    both = ca.Function("jac_check", [z, u, p], [F, ca.jacobian(z_next, z)])
    rng = np.random.default_rng(3)
    worst = 0.0
    for k in range(4):
        zz = np.r_[tr.x, np.zeros(len(m.stands))] * (1 + 0.01 * rng.standard_normal(nz))
        ti = list(m.tension_indices)
        if k == 3:
            zz[ti] = -1e8  # Pa: the step ends below zero, the clip acts
        Fc, Fa = (np.array(ca.densify(v)) for v in both(zz, tr.u, tr.p))
        if k == 3:
            assert np.all(Fa[ti] == 0.0)  # the case really exercises the clip
        worst = max(worst, float(np.max(np.abs(Fc - Fa)) / np.max(np.abs(Fa))))
    # the same derivative summed in another order: measured 2.2e-16 of the largest entry; a missing
    # clip leaves tension rows of 120 times the largest entry
    assert worst <= 1e-12
