"""A stand whose front gap holds no strip yet (csp-f2-f4 ``bite``: F4 empty until 1.64 s).

Without the F3-F4 tension reading the filter of ``lqr-drive+ekf`` sees F3's torsion through its
motor-torque reading and the F2-F3 gap only; with that reading trusted 100x less than its noise
(the loop-transfer recovery of the threaded mill) it lost F3's shaft torque and the tooth lines
rang F3's roll at 0.40 rad/s std against the state feedback's 0.155.  While a loaded stand's front
gap is empty its reading is trusted at ``EKFTuning.torque_reading_scale_no_front`` (4) times its
noise (docs/output-feedback.md, "Before the head reaches the next stand").
"""
import numpy as np
import pytest

from vibctl.estimation.ekf import EKFTuning
from vibctl.estimation.tuning import front_gap_flags, reading_noise_at
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.sensors import measurement_names
from vibctl.loop.simulate import simulate
from vibctl.native.build import have_compiler
from vibctl.registry import make_controller
from recorders import Recorder

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler: the native sample cannot be built")


def test_only_a_loaded_stand_without_front_strip_reads_its_torque_otherwise(mill_model):
    m = mill_model
    y = measurement_names(m)
    tun = EKFTuning(torque_reading_scale=100.0, torque_reading_scale_no_front=3.0)
    sc_bite, sc_tail = get_scenario("bite"), get_scenario("tail-out")
    i3 = y.index("F3.motor_torque")
    # F4 empty (the head in the F3-F4 gap): F3's reading at 3 x its 1e4 N m noise, every other as before
    R_pre = np.sqrt(np.diag(reading_noise_at(m, y, tun, sc_bite.schedule(m, sc_bite.t_start)[:, 0])))
    R_thr = np.sqrt(np.diag(reading_noise_at(m, y, tun, sc_bite.schedule(m, sc_bite.t_start + 1.8)[:, 0])))
    assert R_pre[i3] == pytest.approx(3e4, rel=1e-12) and R_thr[i3] == pytest.approx(1e6, rel=1e-12)
    others = np.arange(len(y)) != i3
    np.testing.assert_array_equal(R_pre[others], R_thr[others])
    # after the tail-out F2 carries no strip (its front gap is empty too): nothing changes
    R_tail = reading_noise_at(m, y, tun, sc_tail.schedule(m, sc_tail.t_start + sc_tail.duration)[:, 0])
    np.testing.assert_array_equal(np.sqrt(np.diag(R_tail)), R_thr)
    # F4, the last stand, has no front gap in the model: its reading keeps one variance
    assert front_gap_flags(m, y, tun)[y.index("F4.motor_torque")] is None
    assert all(f is None for f in front_gap_flags(m, y, EKFTuning()))


pytestmark = pytest.mark.filterwarnings("ignore::vibctl.loop.scenarios.RunSpanWarning")  # runs end before the bite


@pytest.mark.parametrize("conditions", ["field", "ideal"])
def test_f3_rings_no_more_than_under_state_feedback_before_f4_bites(mill_model, conditions):
    """Before F4's bite F3's roll speed deviates about as under the state-feedback ``lqr-drive``
    (0.155 rad/s std, ideal), not the 0.40 rad/s of the filter that lost F3's torsion."""
    sc = get_scenario("bite")
    c, e = make_controller("lqr-drive+ekf")
    r = simulate(mill_model, sc, c, e, conditions=conditions, seed=0, duration=0.95)  # the bite is at 1.0 s
    assert r.status == "ok"
    t = r.t - r.t[0]
    k = t > 0.05  # the start's first samples left out
    w_std = float(np.std(r["F3.omega_L"][k]))
    err = r["F3.shaft_torque_est"][k] - r["F3.shaft_torque"][k]
    # measured (seeds 0-2) 0.161-0.165 (ideal) / 0.165-0.169 (field) rad/s and 1.21e4-1.25e4 /
    # 1.40e4-1.45e4 N m of shaft-torque error; with the reading at 100x its noise 0.400-0.404 /
    # 0.395-0.400 rad/s and 3.26e4-3.45e4 N m: the bounds lie between, 0.2 rad/s 20 % above the
    # state feedback's 0.155 (ideal)
    assert w_std <= 0.2
    assert float(np.std(err)) <= 2.2e4


@needs_cc
def test_one_call_sample_and_reference_path_switch_the_reading_alike(mill_model):
    """The compiled sample picks the variance from the schedule it is handed as the reference path does:
    both agree to rounding on F4-empty readings, and the trusted reading shrinks F3's shaft-torque
    variance well below that of the filter reading it at 100x its noise."""
    c, e = make_controller("lqr-drive+ekf")
    rec = Recorder(e)
    simulate(mill_model, get_scenario("bite"), c, estimator=rec, seed=0, conditions="field", duration=0.3)
    nat, ref = make_controller("lqr-drive+ekf")[1], make_controller("lqr-drive+ekf")[1]
    old = make_controller("lqr-drive+ekf:ekf.torque_reading_scale_no_front=100")[1]
    nat.native, ref.native, old.native = True, False, True
    for f in (nat, ref, old):
        f.reset(rec.ctx, rec.y_names)
    nx = mill_model.nx
    scale = np.concatenate([mill_model.state_scale, nat._bound[nx:] / 3.0])
    worst = 0.0
    for y, u, p, t, applied in rec.calls:
        xa, da = nat.update(y, u, p, t, torque_automation=applied)
        xb, db = ref.update(y, u, p, t, torque_automation=applied)
        old.update(y, u, p, t, torque_automation=applied)
        worst = max(worst, float(np.max(np.abs(np.r_[xa, da] - np.r_[xb, db]) / scale)))
    # rounding only: measured 1.3e-10 of the state scale over the 300 samples; the filter with the
    # reading at 100x its noise differs by 8.7 state scales, so 1e-7 tells them apart
    assert worst <= 1e-7
    it = mill_model.index("F3.twist")
    # the filter's own F3 twist std after 0.3 s: measured 1.33e-3 rad trusted (4x) against 4.78e-3 rad
    # (100x), the reference path's equal; half of the latter is far from both
    assert np.sqrt(nat.P[it, it]) < 0.5 * np.sqrt(old.P[it, it])
