"""vibctl.testing: the assertions users pin their designs with, used on the project's own designs."""
from __future__ import annotations

import re

import pytest

from vibctl.plant.params import ParameterError
from vibctl.testing import assert_damping, assert_reduction


def test_lqr_drive_damping_pinned_across_stiffness():
    # docs/targets.md: drive-side LQR >= 0.5 at nominal, >= 0.3 across the envelope; here the
    # linear closed loop on the mill preset, nominal and with the spindle 15 % softer / stiffer
    assert assert_damping("csp-f2-f4", "lqr-drive", 0.5) >= 0.5
    for k in (0.85 * 1.1e7, 1.15 * 1.1e7):
        assert_damping("csp-f2-f4", "lqr-drive", 0.3, overrides={"F3.K": k})


def test_output_feedback_damping_under_field_conditions():
    # docs/targets.md (field conditions): the linear loop of lqr-drive+ekf with estimator and both one-sample
    # delays keeps F3's torsional zeta >= 0.5 (the same loop `vibctl linearize --conditions field` shows)
    zeta = assert_damping("csp-f2-f4", "lqr-drive+ekf", 0.5, conditions="field")
    assert zeta < 1.0
    from vibctl.controllers.lqr import LQRDrive

    with pytest.raises(ParameterError, match="spec string"):
        assert_damping("csp-f3", LQRDrive(), 0.5, conditions="field")


def test_assert_damping_failure_message():
    # the PI baseline leaves F3's torsional mode lightly damped (open-loop zeta ~ 0.07, docs/model.md)
    with pytest.raises(AssertionError) as e:
        assert_damping("csp-f3", "pi", 0.3, overrides={"F3.C": 2.4e4})
    msg = str(e.value)
    zeta = float(re.search(r"zeta = ([0-9.]+)", msg).group(1))
    assert 0.03 < zeta < 0.2
    assert "zeta_min = 0.3" in msg and "Hz" in msg
    assert "vibctl linearize --preset csp-f3 --controller pi --set F3.C=24000.0 --json" in msg


def test_assert_damping_bad_input():
    with pytest.raises(ParameterError, match="zeta_min"):
        assert_damping("csp-f3", "lqr-drive", 1.5)
    with pytest.raises(ParameterError, match="F7"):
        assert_damping("csp-f3", "lqr-drive", 0.5, stand="F7")
    with pytest.raises(ParameterError, match="conditions='lab'; valid: ideal, field"):
        assert_damping("csp-f3", "lqr-drive", 0.5, conditions="lab")
    # the NMPC without an estimator has no field loop to analyse: refused, pointing at +ekf
    with pytest.raises(ParameterError, match="nmpc-drive\\+ekf"):
        assert_damping("csp-f3", "nmpc-drive", 0.5, conditions="field")
    with pytest.raises(TypeError, match="controller"):
        assert_damping("csp-f3", 42, 0.5)


def test_lqr_drive_tail_out_reduction_pinned():
    # docs/targets.md (ideal information): lqr-drive <= 0.35 x PI after the tail leaves F2
    r = assert_reduction("csp-f2-f4", "tail-out", "lqr-drive", max_ratio=0.35, conditions="ideal")
    assert r["status"] == r["baseline_status"] == "ok"
    # a limit the design cannot meet: the message carries numbers, case and commands
    with pytest.raises(AssertionError) as e:
        assert_reduction("csp-f2-f4", "tail-out", "lqr-drive", max_ratio=0.5 * r["ratio"], conditions="ideal")
    msg = str(e.value)
    assert f"ratio = {r['ratio']:.4f} >" in msg and "window 'after'" in msg
    assert "vibctl simulate --preset csp-f2-f4 --scenario tail-out --controller lqr-drive --conditions ideal" in msg
    assert "--controller pi" in msg


def test_assert_reduction_controller_object_and_window():
    from vibctl.controllers.lqr import LQRDrive

    r = assert_reduction("csp-f3", "impact", LQRDrive(), max_ratio=0.6, conditions="ideal", duration=0.8)
    assert 0 < r["ratio"] < 0.6
    with pytest.raises(ParameterError, match="window"):
        assert_reduction("csp-f3", "steady", "lqr-drive", max_ratio=0.5, conditions="ideal", duration=0.5)


def test_assert_reduction_trim_noise_budget():
    # csp-f2-f4 steady under field conditions: lqr-drive+ekf keeps its torque-trim command within the
    # drives' 50 kN m above 30 Hz (about 39 kN m on F3, docs/output-feedback.md); a bound below what it
    # carries fails, naming the stand and both numbers
    from vibctl.testing import TRIM_NOISE_BUDGET_NM

    r = assert_reduction("csp-f2-f4", "steady", "lqr-drive+ekf", max_ratio=0.5, window="all",
                         max_trim_noise_Nm=TRIM_NOISE_BUDGET_NM)
    assert set(r["trim_noise_Nm"]) == {"F2", "F3", "F4"}
    f3 = r["trim_noise_Nm"]["F3"]
    assert 20e3 < f3 <= 50e3 and max(r["trim_noise_Nm"].values()) == f3
    bound = 0.8 * f3
    with pytest.raises(AssertionError) as e:
        assert_reduction("csp-f2-f4", "steady", "lqr-drive+ekf", max_ratio=0.5, window="all",
                         max_trim_noise_Nm=bound)
    msg = str(e.value)
    assert f"max_trim_noise_Nm = {bound:g} N m" in msg and f"F3 {f3:.4g} N m" in msg
    assert "vibctl simulate --preset csp-f2-f4 --scenario steady --controller lqr-drive+ekf" in msg
    with pytest.raises(ParameterError, match="max_trim_noise_Nm"):
        assert_reduction("csp-f2-f4", "steady", "lqr-drive+ekf", max_ratio=0.5, window="all",
                         max_trim_noise_Nm=-1.0)
