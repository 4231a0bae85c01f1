"""Field conditions (docs/field-conditions.md): delays, the discrete basic automation, detected events, faults."""
import json

import numpy as np
import pytest

from vibctl.cli import main
from vibctl.controllers import SpeedPI
from vibctl.loop.events import HMD_LAG_S, TENSION_LOST_FRACTION, TENSION_LOST_SAMPLES
from vibctl.loop.faults import parse_fault
from vibctl.analysis.metrics import compute_metrics
from vibctl.plant.params import ParameterError
from vibctl.registry import make_controller
from vibctl.loop.scenarios import gap_transit_s, get_scenario
from vibctl.loop.sensors import HMD_LAG_RANGE_S, SensorModel
from vibctl.loop.simulate import simulate

QUIET = SensorModel(omega_noise=0.0, torque_noise=0.0, tension_noise=0.0, angle_noise=0.0, encoder_counts=0,
                    delay_steps=1)


class Probe(SpeedPI):
    """The ``pi`` baseline plus an optional torque-trim step on F3; records what it is shown."""

    zero_input = False

    def __init__(self, t_step=None, step=1e5):
        self.t_step, self.step, self.seen = t_step, step, []

    def reset(self, ctx):
        super().reset(ctx)
        self.ctx = ctx
        self.i = ctx.model.input_index("F3.torque_trim")
        self.seen = []

    def __call__(self, obs):
        self.seen.append((obs.t, np.array(obs.y), np.array(obs.p), np.array(obs.x)))
        u = np.zeros(self.ctx.model.nu)
        if self.t_step is not None and obs.t >= self.t_step - 1e-9:
            u[self.i] = self.step
        return u


class InPlaceProbe(Probe):
    """Returns the same buffer every sample, overwritten in place (as compiled controllers may)."""

    def reset(self, ctx):
        super().reset(ctx)
        self._buf = np.zeros(ctx.model.nu)

    def __call__(self, obs):
        self._buf[:] = super().__call__(obs)
        return self._buf


class NaNController(SpeedPI):
    zero_input = False
    name = "nan"

    def __call__(self, obs):
        return np.full(self._u.size, np.nan)


class Raising(SpeedPI):
    zero_input = False
    name = "raising"

    def __call__(self, obs):
        raise RuntimeError("solver crashed")


def _osc(r, stand="F3", window="after"):
    return compute_metrics(r)["windows"][window][stand]["shaft_torque_osc_rms_Nm"]


@pytest.fixture(scope="module")
def pi_tail_out(mill_model):
    sc = get_scenario("tail-out")
    return {c: simulate(mill_model, sc, SpeedPI(), conditions=c) for c in ("ideal", "field")}


def test_pi_under_field_runs_the_discrete_automation(pi_tail_out, mill_model):
    ideal, fld = pi_tail_out["ideal"], pi_tail_out["field"]
    assert fld.status == "ok" and fld.conditions == "field" and ideal.conditions == "ideal"
    # the speed PI is outside the plant: its torque reference is logged, varies, and the plant's
    # torque reference is exactly what it commands (the controller trim of pi is zero)
    T_auto = fld["F3.automation_torque"]
    assert np.ptp(T_auto) > 1e4
    lim = mill_model.mill.stand("F3").T_M_max
    # (the plant's own PI integrator and feedforward are cancelled exactly, to float rounding)
    assert np.allclose(fld["F3.torque_ref"][:-1], np.clip(T_auto[:-1], -lim, lim), rtol=0, atol=1e-3)
    # same law as the plant's PI and looper loop, run discretely on delayed readings: F3's mean motor
    # speed after the event (set by the speed PI and the F3-F4 looper trim) matches the continuous
    # loops' within 0.1 % (measured 0.003 %)
    after = fld.t >= 5.28
    assert abs(fld["F3.omega_M"][after].mean() / ideal["F3.omega_M"][after].mean() - 1) < 1e-3
    # a 1 ms discrete PI with 2 samples of delay on a loop of a few rad/s bandwidth behaves like the
    # continuous one: F3's oscillation after tail-out within 25 % of the ideal run (measured 0.995)
    ratio = _osc(fld) / _osc(ideal)
    assert 0.75 < ratio < 1.25


def test_ideal_is_the_default_and_unchanged(mill_model, pi_tail_out):
    r = simulate(mill_model, get_scenario("tail-out"), SpeedPI())
    assert np.array_equal(r["F3.shaft_torque"], pi_tail_out["ideal"]["F3.shaft_torque"])
    assert r.p_detected is None and r.detections == []


def test_measurement_and_computation_delay(mill_model):
    """Independent check: the motor-torque state responds to a command step one sample later under
    field than under ideal, and the reading of sample k is the true state of sample k-1."""
    sc = get_scenario("steady")
    t_step = 0.1
    runs = {}
    for cond in ("ideal", "field"):
        base = simulate(mill_model, sc, Probe(), duration=0.2, conditions=cond, sensors=QUIET)
        p = Probe(t_step)
        stepped = simulate(mill_model, sc, p, duration=0.2, conditions=cond, sensors=QUIET)
        d = np.abs(stepped["F3.motor_torque"] - base["F3.motor_torque"])
        runs[cond] = (int(np.argmax(d > 1.0)), stepped, p)
    k_step = int(round(t_step / 1e-3))
    # ideal: the command of sample k acts during [k, k+1], so T_M differs first at k+1; field: at k+2
    assert runs["ideal"][0] == k_step + 1
    assert runs["field"][0] == k_step + 2
    # the same with a controller that reuses its output buffer: the held command is a copy
    base = simulate(mill_model, sc, Probe(), duration=0.2, conditions="field", sensors=QUIET)
    stepped = simulate(mill_model, sc, InPlaceProbe(t_step), duration=0.2, conditions="field", sensors=QUIET)
    assert int(np.argmax(np.abs(stepped["F3.motor_torque"] - base["F3.motor_torque"]) > 1.0)) == k_step + 2
    # one sample of measurement delay: the quiet reading at sample k is the true motor torque at k-1
    _, r, p = runs["field"]
    y = np.array([s[1] for s in p.seen])
    iy = 3  # reading order F2.omega_M, F2.motor_torque, F3.omega_M, F3.motor_torque, ...
    assert np.allclose(y[1:150, iy], r["F3.motor_torque"][0:149], rtol=1e-12, atol=1e-6)
    assert p.ctx.meas_delay_steps == 1 and p.ctx.comp_delay_steps == 1 and p.ctx.conditions == "field"
    # the controller never sees the true state under field without an estimator
    assert all(np.isnan(s[3]).all() for s in p.seen)


@pytest.mark.parametrize("scenario,signal,event,t_event", [
    ("bite", "F4.load", "bite", 1.64),
    ("tail-out", "F2.load", "tail_out", 4.78),
])
def test_event_detection_within_documented_lag(mill_model, scenario, signal, event, t_event):
    sc = get_scenario(scenario)
    r = simulate(mill_model, sc, SpeedPI(), conditions="field", duration=1.2)
    _check_detection(mill_model, sc, r, signal, event, t_event)


def test_boundary_tension_from_hot_metal_detector(f3_model):
    # one stand: no load cell sees the exit tension, only the detector (its lag drawn in 5-20 ms,
    # + 1 sample); the estimated event time is the detection back-dated by the nominal 10 ms
    sc = get_scenario("bite")
    r = simulate(f3_model, sc, SpeedPI(), conditions="field", duration=1.2)
    hit = [e for e in r.detections if e["signal"] == "exit_tension"]
    assert len(hit) == 1 and hit[0]["source"] == "hmd"
    lo, hi = HMD_LAG_RANGE_S
    assert lo - 1e-9 <= hit[0]["t"] - 1.64 <= hi + 1e-3 + 1e-9
    assert hit[0]["t_est"] == pytest.approx(hit[0]["t"] - HMD_LAG_S, abs=1e-12)


def _tension_gone(model, r, gap, t_det, t_event):
    """A tail-out the span's tension load cell found (``source`` ``tension_load_cell``): while the tail
    crossed the upstream stand's roll gap (after it entered the gap, no later than the strip end left
    it plus the detector's reach) the true tension had fallen below the level the reading has to stay
    under for ``TENSION_LOST_SAMPLES`` samples."""
    up = gap.split("-")[0]
    dt = float(r.t[1] - r.t[0])
    lo, hi = HMD_LAG_RANGE_S
    assert t_event - gap_transit_s(model, up) < t_det <= t_event + hi + 2e-3 + 1e-9
    k = int(np.argmin(np.abs(r.t - t_det))) - 1  # the reading is one sample old (measurement delay)
    # the reading's noise is half the lost level (TENSION_LOST_FRACTION is twice the load cell's
    # noise): three readings below it with the true tension above three times it would be three
    # excursions of four standard deviations
    sig = r[f"{gap}.tension"][k - TENSION_LOST_SAMPLES + 1:k + 1]
    assert np.all(sig < 3 * TENSION_LOST_FRACTION * model.mill.gap(gap).sigma_ref), sig


def _check_detection(mill_model, sc, r, signal, event, t_event):
    hits = [e for e in r.detections if e["event"] == event and e["signal"] == signal]
    assert len(hits) == 1, r.detections  # detected once, no chatter
    lag = hits[0]["t"] - t_event
    lo, hi = HMD_LAG_RANGE_S
    gap = "F3-F4" if sc.name == "bite" else "F2-F3"
    if hits[0]["source"] == "tension_load_cell":
        # the tail's end still in F2's roll gap, its load fading, the emptying roll speeds up and
        # slackens the span: the tension is gone before the end leaves the gap (on csp-f2-f4, F2
        # rolling without back tension, about 14 ms before)
        _tension_gone(mill_model, r, gap, hits[0]["t"], t_event)
    else:
        # no later than the hot-metal detector's longest lag plus one sample of measurement delay and
        # one of sampling (the load cells usually see it first); a detection timed from the detector's
        # nominal lag is early by at most that lag minus the shortest drawn one (5 ms)
        assert lo - HMD_LAG_S - 1e-9 <= lag <= hi + 2e-3 + 1e-9
    # the detected schedule is not the true one: until the detector has seen the strip end, the true
    # load has moved (by >= 5 %: 9 of the 113 ms tail transit of F2, half of F4's 9 ms bite ramp)
    # and the detected one has not
    P_true = sc.schedule(mill_model, r.t)
    i = mill_model.schedule_index(signal)
    first = min(e["t"] for e in r.detections if e["signal"] == signal)
    k = int(np.argmin(np.abs(r.t - first))) - 1
    assert r.p_detected[i, k] == r.p_detected[i, 0] and abs(P_true[i, k] - P_true[i, 0]) > 0.05
    assert r.p_detected[i, -1] == P_true[i, -1]  # and it ends in the true configuration
    ig = mill_model.schedule_index(f"{gap}.present")
    assert r.p_detected[ig, -1] == P_true[ig, -1]


def _fault_run(model, spec, cond="field", duration=0.3):
    p = Probe()
    r = simulate(model, get_scenario("steady"), p, duration=duration, conditions=cond, sensors=QUIET,
                 faults=[spec] if spec else [])
    return r, np.array([s[1] for s in p.seen]), np.array([s[0] for s in p.seen])


@pytest.fixture(scope="module")
def clean(mill_model):
    return _fault_run(mill_model, None)


def test_sensor_faults_do_what_they_say(mill_model, clean):
    _, y0, t = clean
    i = 2  # F3.omega_M in the reading order F2.omega_M, F2.motor_torque, F3.omega_M, ...
    j = 3  # F3.motor_torque
    win = (t >= 0.1 - 1e-9) & (t < 0.15 - 1e-9)

    r, y, _ = _fault_run(mill_model, "spike:F3.omega_M@0.1=1000")
    k = int(np.argmax(t >= 0.1 - 1e-9))
    assert y[k, i] - y0[k, i] == pytest.approx(1000.0)
    # before the spike the readings are identical (same seed, same plant)
    assert np.array_equal(y[:k], y0[:k])
    assert r.solver["faults"] == ["spike:F3.omega_M@0.1=1000"] and r.status == "ok"

    r, y, _ = _fault_run(mill_model, "dropout:F3.motor_torque@0.1+0.05")
    assert np.isnan(y[win, j]).all() and np.isfinite(y[~win, j]).all()
    assert r.status == "ok" and np.isfinite(r["F3.shaft_torque"]).all()

    r, y, _ = _fault_run(mill_model, "stuck:F3.omega_M@0.1+0.05")
    kb = int(np.argmax(win)) - 1
    assert np.all(y[win, i] == y[kb, i]) and np.ptp(y0[win, i]) > 0

    _, y, _ = _fault_run(mill_model, "bias:F3.motor_torque@0.1+0.05=5e4")
    assert np.allclose(y[win, j] - y0[win, j], 5e4) and np.array_equal(y[~win][:kb], y0[~win][:kb])

    _, y, _ = _fault_run(mill_model, "gain:F3.motor_torque@0.1=0.9")
    k2 = int(np.argmax(t >= 0.1 - 1e-9))
    assert np.allclose(y[k2, j] / y0[k2, j], 0.9)


def test_actuator_faults(mill_model):
    # torque limit scaled to 0.4 of 4 MN m = 1.6 MN m, below F3's steady torque: the motor torque
    # is held at the new limit from T0 on (after the current loop has followed, 10 tau_T = 30 ms)
    r, _, t = _fault_run(mill_model, "torque_limit:F3@0.1=0.4", cond="ideal")
    lim = 0.4 * mill_model.mill.stand("F3").T_M_max
    late = r.t >= 0.13
    # residual of the first-order current loop 30 ms = 10 tau_T after the limit dropped: at most
    # e^-10 of the step from the steady torque (x 1.5 for the torque ripple)
    tau = mill_model.mill.stand("F3").tau_T
    step = r["F3.motor_torque"][r.t < 0.1].max() - lim
    assert r["F3.motor_torque"][late].max() <= lim + 1.5 * step * np.exp(-0.03 / tau)
    assert r["F3.motor_torque"][r.t < 0.1].min() > lim  # it was above before the fault
    # current-loop lag x4: the first-sample response to a torque step is 1-exp(-dt/(4 tau)) instead
    # of 1-exp(-dt/tau) (first-order lag, exact for a held input; rate limit not reached)
    resp = {}
    for spec in (None, "lag:F3@0.05=4"):
        faults = [spec] if spec else []
        sc = get_scenario("steady")
        b = simulate(mill_model, sc, Probe(), duration=0.2, sensors=QUIET, faults=faults)
        s = simulate(mill_model, sc, Probe(0.1), duration=0.2, sensors=QUIET, faults=faults)
        resp[spec] = (s["F3.motor_torque"] - b["F3.motor_torque"])[101]
    tau, dt = mill_model.mill.stand("F3").tau_T, 1e-3
    expect = (1 - np.exp(-dt / (4 * tau))) / (1 - np.exp(-dt / tau))
    assert resp["lag:F3@0.05=4"] / resp[None] == pytest.approx(expect, rel=0.02)


def test_status_names_controller_failures(mill_model):
    sc = get_scenario("steady")
    r = simulate(mill_model, sc, NaNController(), duration=0.1, conditions="field")
    assert r.status == "controller_failure" and r.solver["controller_failures"] == 100
    r = simulate(mill_model, sc, Raising(), duration=0.05)
    assert r.status == "controller_failure" and "solver crashed" in r.solver["controller_error"]
    assert np.isfinite(r["F3.shaft_torque"]).all()  # the safe hold keeps the plant running


def test_state_feedback_refused_under_field(mill_model):
    ctrl, _ = make_controller("lqr-drive")
    with pytest.raises(ParameterError, match="lqr-drive reads the true state; under --conditions field use lqr-drive"):
        simulate(mill_model, get_scenario("steady"), ctrl, conditions="field", duration=0.05)


@pytest.mark.parametrize("spec", [
    "spike:F3.omega_M@5.0",            # no value
    "spike:F3.omega_M@5.0+0.1=1",      # a spike has no duration
    "dropout:F3.motor_torque@5.0=1",   # dropout takes no value
    "melt:F3.omega_M@5.0=1",           # unknown kind
    "torque_limit:F3@5.0=0",           # scale out of range
    "spike:F3.omega_M@soon=1",         # not a number
    "bias:F3.motor_torque@5.0+0=1",    # zero duration
    "F3.omega_M=1000",                 # no form at all
])
def test_bad_fault_specs(spec):
    with pytest.raises(ParameterError) as e:
        parse_fault(spec)
    assert "\n" not in str(e.value)


def test_bad_arguments_to_simulate(mill_model):
    sc = get_scenario("tail-out")
    for kw, msg in [
        ({"faults": ["spike:F3.omega_M@3.0=1000"]}, "outside the run"),
        ({"faults": ["spike:F9.omega_M@3.8=1"]}, "unknown measurement"),
        ({"faults": ["lag:F2-F3@3.8=2"]}, "acts on a stand"),
        ({"conditions": "lab"}, "conditions"),
        ({"sensors": {"omega_nois": 1}}, "unknown sensor field"),
        ({"plant_overrides": {"F3.K": -1}}, "F3.K"),
    ]:
        with pytest.raises(ParameterError, match=msg):
            simulate(mill_model, sc, SpeedPI(), duration=0.05, **kw)


@pytest.mark.parametrize("extra", [
    ["--fault", "spike:F3.omega_M@3.0=1000"],
    ["--fault", "melt:F3@5=1"],
    ["--sensor", "omega_noise=-1"],
    ["--sensor", "nothing"],
    ["--plant-set", "F3.Q=1"],
    ["--conditions", "lab"],
    ["--controller", "lqr-drive", "--conditions", "field"],
])
def test_cli_bad_field_options_exit_2(tmp_path, capsys, extra):
    args = ["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--duration", "0.1", "--no-plots",
            "--out", str(tmp_path)] + extra
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "metrics.json").exists()


def test_cli_records_conditions(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controller", "pi",
                 "--conditions", "field", "--plant-set", "F3.K=9.35e6", "--sensor", "omega_noise=4e-3",
                 "--fault", "spike:F3.omega_M@4.90=1000", "--set", "F3.C=500", "--duration", "1.2",
                 "--no-plots", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["conditions"] == "field" and m["plant_overrides"] == {"F3.K": "9.35e6"}
    assert m["overrides"] == {"F3.C": "500"} and m["sensor"]["omega_noise"] == 4e-3
    assert m["sensor"]["delay_steps"] == 1 and m["faults"] == ["spike:F3.omega_M@4.90=1000"]  # as given
    for k in ("overruns", "estimator_restarts", "rejected_measurements", "faults", "step_time_ms_p99"):
        assert k in m["solver"]
    assert main(["linearize", "--preset", "csp-f3", "--conditions", "field", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["conditions"] == "field"


class CountingEstimator:
    """A measurement-only estimator (the trim state, readings copied in) that reports restarts and rejections."""

    name = "counting"

    def reset(self, ctx, y_names):
        self.x0, self.idx = ctx.trim.x.copy(), [ctx.model.index(n) for n in y_names]
        self.calls, self.nan_seen = 0, 0

    def update(self, y, u_prev, p, t, torque_automation=None):
        self.calls += 1
        self.nan_seen += int(np.isnan(y).any())
        x = self.x0.copy()
        x[self.idx] = np.where(np.isfinite(y), y, x[self.idx])
        return x, None

    def stats(self):
        return {"restarts": 2, "rejected_measurements": 5}


def test_estimator_stats_reach_solver_and_status(mill_model):
    est = CountingEstimator()
    r = simulate(mill_model, get_scenario("steady"), SpeedPI(), est, duration=0.1, conditions="field",
                 faults=["dropout:F3.motor_torque@0.05+0.01"])
    assert r.solver["estimator_restarts"] == 2 and r.solver["rejected_measurements"] == 5
    assert r.status == "estimator_restart"
    assert est.calls == 100 and est.nan_seen == 10  # 10 samples of dropout delivered as NaN
    assert "F3.shaft_torque_est" in r.signals


class TorqueProbe(Probe):
    """:class:`Probe` that also records the basic automation's torque it is given."""

    def reset(self, ctx):
        super().reset(ctx)
        self.torques = []

    def __call__(self, obs):
        self.torques.append(None if obs.torque_automation is None else np.array(obs.torque_automation))
        return super().__call__(obs)


class TorqueEstimator(CountingEstimator):
    """:class:`CountingEstimator` that records the basic automation's torque it is given."""

    def reset(self, ctx, y_names):
        super().reset(ctx, y_names)
        self.torques = []

    def update(self, y, u_prev, p, t, torque_automation=None):
        self.torques.append(None if torque_automation is None else np.array(torque_automation))
        return super().update(y, u_prev, p, t)


@pytest.mark.parametrize("conditions", ["ideal", "field"])
def test_automation_torque_is_passed_to_estimator_and_controller(mill_model, conditions):
    """Under field conditions the estimator (``update(..., torque_automation=...)``) and the controller
    (``Observation.torque_automation``) are given the basic automation's torque reference that acted over
    the last sample: the logged ``S.automation_torque`` of the sample before (at the first sample the
    automation's initial reference, logged there too).  Under ideal conditions: None."""
    c, e = TorqueProbe(t_step=0.05), TorqueEstimator()
    r = simulate(mill_model, get_scenario("steady"), c, e, duration=0.1, conditions=conditions)
    assert len(e.torques) == len(c.torques) == 100
    if conditions == "ideal":
        assert all(T is None for T in e.torques + c.torques)
        return
    T_log = np.array([r[f"{s}.automation_torque"] for s in mill_model.stands])
    expect = np.concatenate([T_log[:, :1], T_log[:, :-2]], axis=1).T  # sample k: the column k - 1
    assert np.array_equal(np.array(e.torques), expect) and np.array_equal(np.array(c.torques), expect)
    assert np.ptp(T_log[0]) > 0  # the automation acted (the step at 0.05 s is answered by the speed PI)


def test_cli_compare_under_field(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--controllers", "none,pi",
                 "--conditions", "field", "--duration", "1.1", "--out", str(out)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["conditions"] == "field"
    assert all(m["conditions"] == "field" for m in doc["controllers"].values())
    assert doc["controllers"]["pi"]["status"] == "ok"  # (none, the published open loop, may go slack)
    assert "Conditions: <b>field</b>" in (out / "report.html").read_text()


def test_true_schedule_and_plant_stay_hidden(mill_model):
    # impact: the true force factor of F3 steps to 1.1 at 0.5 s; the controller only has the set-up value
    p = Probe()
    r = simulate(mill_model, get_scenario("impact"), p, duration=0.7, conditions="field",
                 plant_overrides={"F3.K": 0.85 * mill_model.mill.stand("F3").K})
    i = mill_model.schedule_index("F3.force_factor")
    assert np.all(np.array([s[2][i] for s in p.seen]) == 1.0)
    assert get_scenario("impact").schedule(mill_model, r.t)[i, -1] == pytest.approx(1.1)
    # model mismatch: the plant has the override, the controller's context the design model
    assert r.model.mill.stand("F3").K == pytest.approx(0.85 * mill_model.mill.stand("F3").K)
    assert p.ctx.model is mill_model and r.design_model is mill_model
    assert r.plant_overrides == {"F3.K": 0.85 * mill_model.mill.stand("F3").K} and r.status == "ok"


def test_missing_tension_readings_do_not_fake_a_tail_out(mill_model):
    # the looper load cell of F2-F3 drops out for 0.5 s before the tail: no reading is no evidence,
    # the gap stays full until the load cell of F2 sees the tail
    r = simulate(mill_model, get_scenario("tail-out"), SpeedPI(), conditions="field", duration=1.2,
                 faults=["dropout:F2-F3.tension@4.2+0.5"])
    lost = [e for e in r.detections if e["event"] == "gap_lost" and e["signal"] == "F2-F3.present"]
    lo, hi = HMD_LAG_RANGE_S  # the detector's drawn lag against the nominal it back-dates by
    assert len(lost) == 1 and lost[0]["t"] > 4.7  # not while the reading was missing
    out = [e for e in r.detections if e["event"] == "tail_out" and e["signal"] == "F2.load"]
    assert len(out) == 1 and out[0]["t"] == lost[0]["t"]
    if out[0]["source"] == "tension_load_cell":  # the returned reading saw the span's tension gone
        _tension_gone(mill_model, r, "F2-F3", out[0]["t"], 4.78)
    else:
        assert 4.78 + lo - HMD_LAG_S - 1e-9 <= lost[0]["t"] <= 4.78 + hi + 2e-3
