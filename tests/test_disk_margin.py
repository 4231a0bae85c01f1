"""Disk margins of the linear loops at the drives' torque inputs (``vibctl linearize --json``)."""
import json
import math

import numpy as np
import pytest

from vibctl.analysis.margins import disk_margin


@pytest.mark.parametrize("k", [0.2, 0.5, 0.8])
def test_scalar_delay_loop_closed_form(k):
    # L(z) = k / z: |S - T| = |z - k| / |z + k| on the unit circle, largest at z = -1 (Nyquist):
    # alpha = 2 (1 - k) / (1 + k)
    dm = disk_margin([[0.0]], [[1.0]], [[k]], dt=1e-3)
    assert dm["alpha"] == pytest.approx(2 * (1 - k) / (1 + k), rel=1e-9)
    assert dm["freq_hz"] == pytest.approx(500.0, rel=1e-9)
    a = dm["alpha"] / 2
    assert dm["gain_margin_db"] == pytest.approx(20 * math.log10((1 + a) / (1 - a)), rel=1e-12)
    assert dm["phase_margin_deg"] == pytest.approx(math.degrees(2 * math.atan(a)), rel=1e-12)


def test_continuous_loop_against_the_sensitivity_by_hand():
    # L(s) = k / (s (s + 1)): S - T = (s^2 + s - k) / (s^2 + s + k); its peak on a fine grid
    k = 2.0
    A, B, C = [[0.0, 1.0], [0.0, -1.0]], [[0.0], [1.0]], [[k, 0.0]]
    w = np.linspace(1e-3, 20.0, 200001)
    s = 1j * w
    peak = np.max(np.abs((s**2 + s - k) / (s**2 + s + k)))
    dm = disk_margin(A, B, C)
    assert dm["alpha"] == pytest.approx(2 / peak, rel=1e-6)
    assert dm["freq_hz"] * 2 * math.pi == pytest.approx(w[np.argmax(np.abs((s**2 + s - k) / (s**2 + s + k)))], rel=1e-3)


def test_decoupled_loops_take_the_smaller_margin():
    # two independent delay loops k1 / z, k2 / z: the multi-loop margin is the worse one
    dm = disk_margin(np.zeros((2, 2)), np.eye(2), np.diag([0.3, 0.6]), dt=1e-3)
    assert dm["alpha"] == pytest.approx(2 * 0.4 / 1.6, rel=1e-6)


def test_coupled_margin_is_stability_under_the_disk():
    # a coupled 2x2 loop: inside the disk every simultaneous complex gain keeps the loop stable,
    # just outside it one does (the definition, checked on the closed-loop eigenvalues)
    rng = np.random.default_rng(0)
    A = np.diag([0.5, -0.3, 0.8]) + 0.05 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    C = 0.3 * rng.standard_normal((2, 3))
    dm = disk_margin(A, B, C, dt=1e-3)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ C))) < 1

    def worst(radius):
        out = 0.0
        for p1 in np.linspace(0, 2 * np.pi, 73):
            for p2 in np.linspace(0, 2 * np.pi, 73):
                for r1, r2 in ((radius, radius), (radius, 0.0), (0.0, radius)):
                    d = np.array([r1 * np.exp(1j * p1), r2 * np.exp(1j * p2)])
                    f = np.diag((1 + d / 2) / (1 - d / 2))
                    out = max(out, np.max(np.abs(np.linalg.eigvals(A - B @ f @ C))))
        return out

    assert worst(0.98 * dm["alpha"]) < 1.0
    assert worst(1.05 * dm["alpha"]) > 1.0


def test_linearize_json_reports_the_disk_margin_of_lqr_drive_ekf(capsys):
    from vibctl.cli import main

    rc = main(["linearize", "--preset", "csp-f3", "--controller", "lqr-drive+ekf", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0
    dm = d["disk_margin"]
    assert set(dm) >= {"alpha", "freq_hz", "gain_margin_db", "phase_margin_deg", "inputs"}
    assert dm["inputs"] == ["F3.torque_trim"] and 0 < dm["alpha"] <= 2 and dm["freq_hz"] > 0


def test_unstable_loop_has_no_margin():
    # L(z) = -1.5 / z closes to the pole z = 1.5
    assert disk_margin([[0.0]], [[1.0]], [[-1.5]], dt=1e-3)["alpha"] == 0.0


@pytest.mark.slow
def test_output_feedback_lqr_keeps_a_disk_margin_of_half_at_the_torque_inputs():
    """csp-f2-f4 ``lqr-drive+ekf`` under field conditions (both delays), broken at the three drives'
    torque inputs at once: the estimator's input-side process noise (loop-transfer recovery) holds
    the margin at 0.618 (docs/output-feedback.md, "Disk margins"; 0.128 with the earlier tuning)."""
    from vibctl.analysis.closed_loop import linearize_document
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    dm = linearize_document(build_model(load_preset("csp-f2-f4")), "steady", "lqr-drive+ekf",
                            conditions="field")["disk_margin"]
    # the target of docs/output-feedback.md, alpha >= 0.5: +-4.4 dB of gain and +-28 deg of phase at once
    assert dm["alpha"] >= 0.5


def test_slow_band_leaves_out_a_slow_unstable_pole_and_keeps_the_fast_margin():
    """The loop L(z) = k/z (k = 0.5, dt = 1 ms: alpha = 2 (1 - k)/(1 + k) = 2/3 at Nyquist) beside a
    decoupled state with a pole at z = 1.0005 (a 0.08 Hz-scale divergence, |ln z| / (2 pi dt) = 0.08 Hz):
    the closed loop is unstable, so the whole-loop margin is 0; above 1 Hz the margin is the loop's
    own 2/3 (to 1e-9: the closed form sits on the grid's Nyquist point) and the slow pole is counted."""
    from vibctl.analysis.margins import disk_margin

    k, dt = 0.5, 1e-3
    A = np.array([[0.0, 0.0], [0.0, 1.0005]])
    B = np.array([[1.0], [0.0]])
    C = np.array([[k, 0.0]])
    assert disk_margin(A, B, C, dt=dt)["alpha"] == 0.0
    dm = disk_margin(A, B, C, dt=dt, slow_hz=1.0)
    assert dm["slow_unstable_poles"] == 1 and dm["band_hz"][0] == 1.0 and abs(dm["band_hz"][1] - 500.0) < 1e-9
    assert abs(dm["alpha"] - 2 * (1 - k) / (1 + k)) < 1e-9, dm
