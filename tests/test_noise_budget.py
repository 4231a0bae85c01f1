"""The noise budget: torque-trim command and motor torque above 30 Hz in metrics.json."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import butter, filtfilt

from vibctl.analysis.metrics import HF_CORNER_HZ, HF_DROP_S, HF_ORDER, TRIM_NOISE_BUDGET_NM, compute_metrics, hf_rms
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.registry import make_controller


@pytest.fixture(scope="module")
def steady_lqr(mill_model):
    c, e = make_controller("lqr-drive+ekf")
    return simulate(mill_model, get_scenario("steady"), c, estimator=e, seed=0, conditions="field")


def test_lqr_drive_meets_trim_noise_budget(steady_lqr):
    # pinned: csp-f2-f4 steady, field conditions, seed 0: the largest driven stand's torque trim
    # 47.2 kN m above 30 Hz against the 50 kN m budget (docs/output-feedback.md, "A soft strip";
    # about 39 kN m before the estimator's tension noise), every stand within it
    w = compute_metrics(steady_lqr)["windows"]["all"]
    assert steady_lqr.status == "ok"
    assert w["F3"]["torque_trim_hf_rms_Nm"] <= TRIM_NOISE_BUDGET_NM == 50e3
    assert w["F3"]["torque_trim_hf_rms_Nm"] > 20e3  # the figure measures the design's noise, not nothing
    assert all(w[s]["torque_trim_hf_rms_Nm"] <= TRIM_NOISE_BUDGET_NM for s in ("F2", "F3", "F4"))
    assert 0 < w["F3"]["motor_torque_hf_rms_Nm"] < 50e3
    assert "hf_rms_absent" not in w["F3"]


def test_hf_rms_method(steady_lqr):
    # one method: the first 0.5 s of the run dropped, 4th-order Butterworth high-pass at 30 Hz, forward-backward
    r = steady_lqr
    assert (HF_CORNER_HZ, HF_ORDER, HF_DROP_S) == (30.0, 4, 0.5)
    k = r.t >= r.t[0] + 0.5 - 1e-9
    b, a = butter(4, 30.0, btype="high", fs=1.0 / r.dt)
    ref = float(np.sqrt(np.mean(filtfilt(b, a, r["F3.torque_trim"][k]) ** 2)))
    v, why = hf_rms(r, "F3.torque_trim")
    assert why is None and v == pytest.approx(ref, rel=1e-12)
    # the all window (from 0.2 s) is counted from 0.5 s on: the same figure
    assert compute_metrics(r)["windows"]["all"]["F3"]["torque_trim_hf_rms_Nm"] == pytest.approx(ref, rel=1e-12)
    # a window inside the dropped start, or too short for the filter: None with the reason
    v, why = hf_rms(r, "F3.torque_trim", 0.2, 0.45)
    assert v is None and "first 0.5 s of the run dropped" in why
    v, why = hf_rms(r, "F3.torque_trim", 1.0, 1.05)
    assert v is None and "needs at least 100" in why
    v, _ = hf_rms(r, "F3.torque_trim", 1.0, 1.1)
    assert v is not None and v > 0


def test_short_run_hf_null_with_reason(mill_model):
    # a run of 0.6 s: its all window holds 0.1 s after the dropped start (just enough); a run of 0.55 s does not
    c, e = make_controller("pi")
    r = simulate(mill_model, get_scenario("steady"), c, estimator=e, duration=0.55, conditions="field")
    m = compute_metrics(r)["windows"]["all"]["F3"]
    assert m["torque_trim_hf_rms_Nm"] is None and m["motor_torque_hf_rms_Nm"] is None
    assert "the 30 Hz high-pass needs" in m["hf_rms_absent"]
    r = simulate(mill_model, get_scenario("steady"), c, estimator=e, duration=0.6, conditions="field")
    m = compute_metrics(r)["windows"]["all"]["F3"]
    assert m["torque_trim_hf_rms_Nm"] == 0.0 and m["motor_torque_hf_rms_Nm"] > 0


def test_comparison_summary_and_field_bench_use_the_metric(steady_lqr):
    # the comparison summary and benchmarks/bench_field_design.py read the one method
    import importlib.util
    from pathlib import Path

    from vibctl.reports.comparison import summary_rows

    rows, *_ = summary_rows({"lqr-drive+ekf": steady_lqr}, {"lqr-drive+ekf": compute_metrics(steady_lqr)})
    v, _ = hf_rms(steady_lqr, "F3.torque_trim")
    assert rows[0]["trim_hf_Nm"] == v and rows[0]["trim_hf_worst_stand"] == "F3" and rows[0]["trim_hf_worst_Nm"] == v
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_field_design.py"
    spec = importlib.util.spec_from_file_location("bench_field_design", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.trim_noise_hp(steady_lqr) == v


def test_nmpc_drive_ekf_meets_trim_noise_budget(mill_model):
    # pinned: csp-f2-f4 steady, field conditions, seed 0: F3's torque trim 37.8 kN m above 30 Hz
    # (seeds 1 / 2: 38.1 / 33.3; 45.4 before the box retune, registry.NMPC_EKF_FORMER; 421 before
    # the retune of registry.NMPC_EKF_OPTIONS and NMPC_LOAD_RW_GAIN, 43.9 before NMPC_EKF_TUNING),
    # the only driven stand.  The bound is the budget itself: the figure has 24 % of it to spare,
    # so tuning drift fails here before the budget is spent; the lower bound
    # keeps the figure a measurement of the trim (a design that stops acting would pass the budget)
    c, e = make_controller("nmpc-drive+ekf")
    r = simulate(mill_model, get_scenario("steady"), c, estimator=e, seed=0, conditions="field")
    w = compute_metrics(r)["windows"]["all"]
    assert r.status == "ok"
    assert w["F3"]["torque_trim_hf_rms_Nm"] <= TRIM_NOISE_BUDGET_NM == 50e3
    assert w["F3"]["torque_trim_hf_rms_Nm"] > 10e3
    assert all(w[s]["torque_trim_hf_rms_Nm"] <= TRIM_NOISE_BUDGET_NM for s in ("F2", "F3", "F4"))
    assert all(w[s]["torque_trim_hf_rms_Nm"] == 0.0 for s in ("F2", "F4"))  # F3's drive only
