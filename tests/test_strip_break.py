"""Strip break (``break:GAP@T``), its detection, the looper feedforward on the detected schedule and the
hot-metal detectors' lag spread (docs/field-conditions.md)."""
import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from cli_errors import cli_error
from vibctl.controllers import SpeedPI
from vibctl.loop.events import BREAK_FRACTION, HMD_LAG_S, EventDetector, break_detection_delay_s, setup_forces
from vibctl.loop.faults import FaultInjector, parse_fault
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.sensors import HMD_LAG_RANGE_S, measurement_names
from vibctl.loop.simulate import STATUS_SEVERITY, simulate
from vibctl.plant.model import TAU_RELAX
from vibctl.plant.params import ParameterError
from vibctl.registry import make_controller

T_BREAK = 5.3
GAP = "F3-F4"
DURATION = 1.7  # tail-out 3.78 .. 5.48 s: the tail leaves F2 at 4.78 s, the strip parts at 5.3 s


def _run(model, name, conditions="field", faults=(f"break:{GAP}@{T_BREAK}",), seed=0, duration=DURATION):
    ctrl, est = make_controller(name)
    r = simulate(model, get_scenario("tail-out"), ctrl, estimator=est, conditions=conditions, faults=list(faults),
                 seed=seed, duration=duration)
    return r, ctrl


@pytest.fixture(scope="module")
def pi_break(mill_model):
    return _run(mill_model, "pi")[0]


@pytest.fixture(scope="module")
def lqr_tension_break(mill_model):
    return _run(mill_model, "lqr-tension+ekf")


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize("spec, words", [
    ("break:F3-F4@5.3+0.1", r"no \+DURATION"),
    ("break:F3-F4@5.3=1", "break takes no =VALUE"),
])
def test_break_spec_errors(spec, words):
    with pytest.raises(ParameterError, match=words):
        parse_fault(spec)


def test_break_checked_against_the_mill_and_the_run(mill_model):
    sc = get_scenario("tail-out")
    t = sc.times(1e-3)
    names = measurement_names(mill_model)
    with pytest.raises(ParameterError, match="break acts on a gap; valid: F2-F3, F3-F4"):
        FaultInjector([parse_fault("break:F4-F5@5.0")], mill_model, names, t)
    with pytest.raises(ParameterError, match=r"outside the run \[3.78, 5.78\] s"):
        FaultInjector([parse_fault("break:F3-F4@6.5")], mill_model, names, t)
    # after the tail has left F2 (4.78 s) the gap F2-F3 holds no strip: nothing to break
    inj = FaultInjector([parse_fault("break:F2-F3@5.0")], mill_model, names, t)
    with pytest.raises(ParameterError, match="gap F2-F3 holds no strip at T0=5 s"):
        inj.break_strip(mill_model, sc.schedule(mill_model, t), t)


def test_break_cli_error_is_one_line(capsys, tmp_path):
    err = cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--conditions", "field",
                    "--fault", "break:F9-F10@5.0", "--out", tmp_path / "o")
    assert "break acts on a gap" in err and not (tmp_path / "o").exists()


# ---------------------------------------------------------------- the plant and the detection
def test_break_detected_as_its_own_event(mill_model, pi_break):
    r = pi_break
    assert "strip_break" in STATUS_SEVERITY and r.status == "strip_break"
    hits = [e for e in r.detections if e["event"] == "strip_break"]
    assert len(hits) == 1 and hits[0]["signal"] == f"{GAP}.present" and hits[0]["source"] == "tension_load_cell"
    t_det = hits[0]["t"]
    # the plant's tension relaxes with TAU_RELAX: below 10 % of its set point no sooner than
    # TAU_RELAX ln 10 (11.5 ms) after the break, and the reading is one sample late
    assert t_det >= T_BREAK + TAU_RELAX * math.log(1 / BREAK_FRACTION) + 1e-3 - 1e-9
    # ... and the estimate back-dates by that and the count: within 2 samples of the break (the
    # sampling of the threshold crossing, which the relaxing tension passes at 2 % of its set point
    # per ms against the reading's 1 % noise, and of the break itself)
    assert abs(hits[0]["t_est"] - T_BREAK) <= 2e-3
    assert t_det <= T_BREAK + break_detection_delay_s(1e-3, 1) + 2e-3
    ev = [e for e in r.events if e["event"] == "strip_break"]
    assert ev == [{"event": "strip_break", "gap": GAP, "t": T_BREAK, "cause": "fault", "t_detected": t_det, "t_est": hits[0]["t_est"],
                   "detected_as": "strip_break"}]
    # both stands keep rolling their pieces; the detected schedule drops the gap, keeps the stands
    k = int(np.searchsorted(r.t, t_det)) + 1
    for s in ("F3", "F4"):
        assert r.p_detected[mill_model.schedule_index(f"{s}.load"), k] == 1.0
        assert r[f"{s}.rolling_force"][-1] > 0.5 * r[f"{s}.rolling_force"][0]
    assert r.p_detected[mill_model.schedule_index(f"{GAP}.present"), k] == 0.0
    # the gap's tension is gone in the plant (the stands see none: F3's front, F4's back tension)
    assert abs(r[f"{GAP}.tension"][-1]) < 1e-6 * mill_model.mill.gap(GAP).sigma_ref
    assert r["F3.front_tension"][-1] == 0.0 and r["F4.back_tension"][-1] == 0.0


def test_no_break_detected_without_one(mill_model):
    # the tail-out (the tension of F2-F3 collapses while F2's tail passes) and the head bite are no break
    for sc in ("tail-out", "bite"):
        r = simulate(mill_model, get_scenario(sc), SpeedPI(), conditions="field", duration=1.2)
        assert not [e for e in r.detections if e["event"] == "strip_break"], sc
        assert r.status == "ok"


def test_ideal_break_seen_in_the_true_schedule(mill_model):
    r, _ = _run(mill_model, "pi", conditions="ideal")
    assert r.status == "strip_break"
    (ev,) = [e for e in r.events if e["event"] == "strip_break"]
    assert ev["t_detected"] == pytest.approx(T_BREAK, abs=1e-9) and ev["detected_as"] == "schedule"


# ---------------------------------------------------------------- looper feedforward
def test_looper_feedforward_follows_the_detected_schedule(mill_model, pi_break):
    # pi commands no looper torque: the looper motor's torque is its tension feedforward alone. The
    # true schedule drops the gap at the break; the looper drive keeps holding tension until the
    # detection has seen the break, one sample of computation delay later it lets go
    r = pi_break
    t_det = next(e["t"] for e in r.detections if e["event"] == "strip_break")
    T_lp = r[f"{GAP}.looper_motor_torque"]
    k_brk, k_det = int(np.searchsorted(r.t, T_BREAK - 1e-9)), int(np.searchsorted(r.t, t_det - 1e-9))
    assert np.all(np.abs(T_lp[k_brk:k_det + 1]) > 0.5 * abs(T_lp[k_brk - 1]))  # held through the detector's delay
    assert np.all(T_lp[k_det + 1:] == 0.0)
    assert r.t[k_det + 1] - T_BREAK >= 0.0125  # the lag: the detector's (>= 11.5 ms + 1 sample) + 1 sample


# ---------------------------------------------------------------- the tension designs
def test_tension_design_never_pulls_on_a_broken_strip(mill_model, lqr_tension_break):
    r, ctrl = lqr_tension_break
    m = mill_model
    t_det = next(e["t"] for e in r.detections if e["event"] == "strip_break")
    k_det = int(np.searchsorted(r.t, t_det - 1e-9))
    u_lp, T_lp = r[f"{GAP}.looper_torque"], r[f"{GAP}.looper_motor_torque"]
    assert np.max(np.abs(u_lp[:k_det])) > 1e3  # the design did act on that looper before the break
    # the gain switches after SCHEDULE_DEBOUNCE = 2 samples (at k_det + 1), its command acts 1 sample later
    assert np.all(u_lp[k_det + 2:] == 0.0) and np.all(T_lp[k_det + 2:] == 0.0)
    # the design in use at the end: the configuration without the gap, no state of the gap in it
    cfg_rows = [m.schedule_names[i] for i in np.flatnonzero(np.isin(np.arange(m.np_), _flag_rows(m)))]
    assert dict(zip(cfg_rows, ctrl.active_configuration))[f"{GAP}.present"] == 0
    gap_states = [m.index(n) for n in m.state_names if n.startswith(GAP + ".")]
    assert not np.isin(gap_states, ctrl.design.state_index).any()
    # (so no command, looper torque or speed trim, reacts to the gap's tension: the gain law reads
    # only the design's states, ``x[state_index]``)


def _flag_rows(m):
    from vibctl.controllers.lqr import flag_indices

    return flag_indices(m)


def test_nmpc_tension_holds_the_broken_gaps_looper_at_zero(mill_model):
    r, _ = _run(mill_model, "nmpc-tension+ekf")
    t_det = next(e["t"] for e in r.detections if e["event"] == "strip_break")
    k_det = int(np.searchsorted(r.t, t_det - 1e-9))
    u_lp = r[f"{GAP}.looper_torque"]
    assert np.max(np.abs(u_lp[:k_det])) > 1e3
    assert np.all(u_lp[k_det + 1:] == 0.0)  # from the detected schedule, one sample of computation delay
    assert r.status in ("ok", *STATUS_SEVERITY)


# ---------------------------------------------------------------- hot-metal-detector lag spread
def _detector_run(model, seed, lag_range):
    """The event detection alone on the true tail-out schedule (load cells without news: the set-up
    forces times the true load; no tension readings): the HMD at F2 sees the tail first."""
    sc = get_scenario("tail-out")
    dt = 1e-3
    t = sc.times(dt)
    P = sc.schedule(model, t)
    F = setup_forces(model)
    names = measurement_names(model)
    det = EventDetector(model, dt, delay_steps=1, rng=np.random.default_rng([seed, 1]), hmd_lag_range_s=lag_range,
                        lag_rng=np.random.default_rng([seed, 4]))
    i_load = [model.schedule_index(f"{s}.load") for s in model.stands]
    i_ref = [model.schedule_index(f"{s}.omega_ref") for s in model.stands]
    y = np.full(len(names), np.nan)
    for k in range(t.size):
        det.sense(F * P[i_load, k], P[:, k])
        det.update(t[k], y, names, P[i_ref, k])
    return det, t, P


def test_hmd_lag_drawn_per_event_and_back_dated_by_the_nominal(mill_model):
    lo, hi = HMD_LAG_RANGE_S
    dt = 1e-3
    lags = []
    for seed in range(8):
        det, t, P = _detector_run(mill_model, seed, HMD_LAG_RANGE_S)
        (sw,) = [h for h in det.hmd_lags if h["channel"] == "F2"]  # the tail reaching F2's roll gap
        lags.append(sw["lag_s"])
        assert lo <= sw["lag_s"] <= hi
        # the true switching: the first sample at which F2's load falls
        k_true = int(np.argmax(np.diff(P[mill_model.schedule_index("F2.load")]) < 0)) + 1
        assert sw["k_switch"] == k_true and sw["k_delivered"] - k_true == max(1, round(sw["lag_s"] / dt))
        (ev,) = [e for e in det.events if e["event"] == "tail_in" and e["signal"] == "F2.load"]
        assert ev["source"] == "hmd"
        # the detection reads the detector at the delivered sample and back-dates by the nominal lag
        assert ev["t"] == pytest.approx(t[sw["k_delivered"]], abs=1e-12)
        assert ev["t_est"] == pytest.approx(ev["t"] - HMD_LAG_S, abs=1e-12)
        # the guaranteed bound: the drawn lag's distance from the nominal (<= 10 ms) and half a
        # sample of its rounding to whole samples
        err = ev["t_est"] - t[k_true]
        assert abs(err - (sw["lag_s"] - HMD_LAG_S)) <= 0.5 * dt + 1e-12
        assert abs(err) <= max(hi - HMD_LAG_S, HMD_LAG_S - lo) + 0.5 * dt + 1e-12
    assert max(lags) - min(lags) > 5e-3  # a spread, seeded per run (8 uniform draws on 15 ms)
    again, _, _ = _detector_run(mill_model, 3, HMD_LAG_RANGE_S)
    assert [h["lag_s"] for h in again.hmd_lags if h["channel"] == "F2"] == [lags[3]]


def test_fixed_hmd_lag_times_the_event_exactly(mill_model):
    det, t, P = _detector_run(mill_model, 0, (HMD_LAG_S, HMD_LAG_S))
    k_true = int(np.argmax(np.diff(P[mill_model.schedule_index("F2.load")]) < 0)) + 1
    (ev,) = [e for e in det.events if e["event"] == "tail_in" and e["signal"] == "F2.load"]
    assert ev["t_est"] == pytest.approx(t[k_true], abs=1e-9)


def test_hmd_lag_bounds_checked():
    from vibctl.loop.sensors import sensor_model

    assert (sensor_model("field").hmd_lag_min_s, sensor_model("field").hmd_lag_max_s) == HMD_LAG_RANGE_S
    assert sensor_model("ideal").hmd_lag_min_s == sensor_model("ideal").hmd_lag_max_s == HMD_LAG_S
    with pytest.raises(ParameterError, match=r"hmd_lag_max_s=0.05 out of range; valid \[0.005, 0.02\] s"):
        sensor_model("field", {"hmd_lag_max_s": "0.05"})
    with pytest.raises(ParameterError, match="hmd_lag_min_s=0.015 must be <= hmd_lag_max_s=0.01"):
        sensor_model("field", {"hmd_lag_min_s": 0.015, "hmd_lag_max_s": 0.01})


# ---------------------------------------------------------------- the campaign's targets on a subset
def _campaign():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "fault_campaign.py"
    spec = importlib.util.spec_from_file_location("fault_campaign", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_campaign_subset_meets_its_targets():
    from vibctl.studies.sweep import run_case

    fc = _campaign()
    cases, labels = fc.campaign_cases(designs=("lqr-drive+ekf",), faults=(f"break:{GAP}@{T_BREAK}",), plant_cases={},
                                      sensor_cases={"hmd_lag:20ms": fc.SENSOR_CASES["hmd_lag:20ms"]}, timeout=False,
                                      duration=DURATION)
    cases = [c for c in cases if c.controller != "pi"]
    assert sorted(labels[c.key] for c in cases) == sorted(["none", f"break:{GAP}@{T_BREAK}", "hmd_lag:20ms"])
    rows = []
    for c in cases:
        row = run_case(c)
        rows.append({**row, "controller": c.controller, "faults": ";".join(c.faults)})
    assert fc.target_misses(rows) == []
    # and the helper does see a miss
    assert fc.target_misses([{"status": "error", "error": "x"}, {"status": "ok", "controller_failures": 2}])


# ---------------------------------------------------------------- as a scenario event
def test_break_as_a_scenario_event_is_the_fault(mill_model, pi_break):
    from vibctl.loop.scenarios import Event, Scenario

    b = get_scenario("tail-out")
    sc = Scenario("tail-out+break", "", t_start=b.t_start, duration=b.duration, event_s=b.event_s,
                  events=(*b.events, Event("strip_break", T_BREAK, stand=GAP)))
    assert sc.describe(mill_model).endswith(f"strip break in {GAP} at 5.30 s")
    r = simulate(mill_model, sc, SpeedPI(), conditions="field", duration=DURATION)
    assert r.status == "strip_break" and [e["t_detected"] for e in r.events] == [e["t_detected"] for e in pi_break.events]
    for k in ("F3.shaft_torque", f"{GAP}.tension", f"{GAP}.looper_motor_torque"):
        assert np.array_equal(r[k], pi_break[k]), k  # the same plant schedule, the same run
    with pytest.raises(ParameterError, match="unknown gap 'F3-F9'"):
        Scenario("x", "", t_start=b.t_start, duration=b.duration,
                 events=(Event("strip_break", T_BREAK, stand="F3-F9"),)).check(mill_model)
    with pytest.raises(ParameterError, match="gap F2-F3 holds no strip then"):
        Scenario("x", "", t_start=b.t_start, duration=b.duration,
                 events=(*b.events, Event("strip_break", 5.0, stand="F2-F3"))).check(mill_model)


# ---------------------------------------------------------------- the LQR drive designs over a break
def test_broken_configuration_found_only_between_loaded_stands(mill_model):
    from vibctl.controllers.lqr import LQRDrive
    from vibctl.plant.trim import trim as solve_trim

    m = mill_model
    ctrl = LQRDrive()
    p = get_scenario("tail-out").schedule(m, np.array([3.78]))[:, 0]
    q = ctrl.settled_schedule(m, p)
    design = ctrl.design_at(m, solve_trim(m, q), 1e-3)
    assert ctrl.broken_gaps(m, design) == []  # every gap holds strip between loaded stands
    q[m.schedule_index(f"{GAP}.present")] = 0.0  # the strip parts between two stands still rolling
    q[m.schedule_index(f"{GAP}.looper_ff")] = 0.0
    broken = dataclasses.replace(design, trim=solve_trim(m, q))
    assert LQRDrive.broken_gaps(m, broken) == [GAP]
    assert np.array_equal(LQRDrive.held_inputs(m, broken), np.arange(len(design.inputs)))  # every trim held
    assert LQRDrive.held_inputs(m, design).size == 0
    q[m.schedule_index("F3.load")] = 0.0  # F3 empty as well: a tail-out, no break
    assert LQRDrive.broken_gaps(m, dataclasses.replace(design, trim=solve_trim(m, q))) == []


@pytest.mark.parametrize("name", ["lqr-drive+ekf", "lqr-combined+ekf"])
def test_lqr_drive_designs_do_no_harm_over_a_break(mill_model, pi_break, name):
    r, ctrl = _run(mill_model, name)
    assert r.status == "strip_break"
    k = r.t >= T_BREAK
    w_min = float(np.min(r["F3.omega_L"][k]))
    w_pi = float(np.min(pi_break["F3.omega_L"][k]))
    # F3 (set speed 7.4 rad/s) stays at or above the basic automation's own lowest roll speed
    # (4.55 rad/s): measured 5.10-5.11 rad/s, the dip of the samples before the detection (with the
    # trims acting on the EKF's estimate the designs drove it to 0.19 / 0.04 rad/s)
    assert w_min >= w_pi, (w_min, w_pi)
    # from the gain switch on (SCHEDULE_DEBOUNCE = 2 samples after the detection, acting one sample
    # later) every trim of the design is held at zero: no design acts on the broken configuration
    t_det = next(e["t"] for e in r.detections if e["event"] == "strip_break")
    k_det = int(np.searchsorted(r.t, t_det - 1e-9))
    for inp in ctrl.design.inputs:
        assert np.all(r[inp][k_det + 3:] == 0.0), inp
