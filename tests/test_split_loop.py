"""The split loop (vibctl.loop.split, a controller whose sample needs Python) is the per-sample loop.

A controller without a compiled sample (the NMPC's active-set logic, a plain Python controller) runs
with the rest of each sample compiled: one call up to its command (sensors with the run's seeded
noise, the encoders' counts, the delay line, the sensor faults, the filter's sample) and one after it
(the injection, the actuators' range, the basic automation, the actuation delay, the plant's step).
Those calls are the same SX and native functions the chunked loop runs, which computes the per-sample
loop's doubles for a bitwise controller program; here the controller is the Python object itself,
so the records are asserted equal bit for bit (``np.array_equal``: no tolerance, a NaN equal to a
NaN), the readings, the detected schedule and the detections included.
"""
import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore::vibctl.loop.scenarios.RunSpanWarning")  # short runs

from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.loop.split import SPLIT
from vibctl.registry import make_controller


def _bitwise(a, b):
    """The two runs' records the same bit for bit: signals, readings, detected schedule, detections, events."""
    assert a.t.size == b.t.size and set(a.signals) == set(b.signals)
    differ = [k for k, v in a.signals.items() if not np.array_equal(v, b.signals[k], equal_nan=True)]
    assert not differ, differ
    for k, v in a.readings.items():
        assert np.array_equal(v, b.readings[k], equal_nan=True), k
    if a.p_detected is not None:
        assert np.array_equal(a.p_detected, b.p_detected)
    assert a.detections == b.detections and a.events == b.events and a.status == b.status
    for k in ("failures", "controller_failures", "clipped_commands", "rejected_measurements", "estimator_restarts",
              "automation_rejected"):
        assert a.solver.get(k) == b.solver.get(k), k


def _pair(model, scenario, name, native=None, **kw):
    """The run on the per-sample loop and on the default loop (fresh controllers, the same seed; ``native``:
    the filter's one-call sample, the ideal default being its reference path)."""
    out = []
    for loop in ("per_sample", "auto"):
        ctrl, est = make_controller(name)
        if native is not None:
            est.native = native
        out.append(simulate(model, get_scenario(scenario), ctrl, est, loop=loop, **kw))
    return out


def test_nmpc_field_with_faults_is_the_per_sample_record(mill_model):
    # tail-out under field conditions: the detection sees the tail leave F2 (the detected
    # schedule switches), a stuck speed reading and an actuator lag (the plant switches twice)
    a, b = _pair(mill_model, "tail-out", "nmpc-drive+ekf", conditions="field", duration=1.2,
                 faults=("stuck:F3.omega_M@4.3+0.3", "lag:F4@4.6+0.3=2"))
    assert a.solver["loop"] == "per_sample" and a.solver["loop_reason"] == "loop=per_sample"
    assert b.solver["loop"] == "compiled" and b.solver["loop_chunk"] == SPLIT, b.solver["loop_reason"]
    assert "compiled sample" in b.solver["loop_chunk_reason"]
    assert b.solver["loop_python_samples"] == b.t.size - 1 and b.solver["loop_chunks"] == 2 * (b.t.size - 1)
    assert np.ptp(b.p_detected, axis=1).max() > 0  # the detected schedule changed during the run
    # the detection ran one sample at a time only where it may act (the first samples, the known points,
    # the load cells near a threshold, a span's tension low): a small part of the run's 1200 samples
    assert 0 < b.solver["loop_detected_singly"] < 0.1 * (b.t.size - 1)
    _bitwise(a, b)


def test_nmpc_ideal_with_sensor_fault_is_the_per_sample_record(mill_model):
    # ideal conditions: the true schedule, no delays; the filter on a reading with a spike, and the NMPC
    # without a filter (the true state) on the same run
    for name, native in (("nmpc-drive+ekf", True), ("nmpc-drive", None)):
        a, b = _pair(mill_model, "tail-out", name, native=native, duration=0.4, faults=("spike:F3.omega_M@4.0=50",))
        assert b.solver["loop_chunk"] == SPLIT, b.solver["loop_reason"]
        _bitwise(a, b)


class _Flaky:
    """A plain Python controller (no compiled sample) that raises at one sample and returns NaN at another."""

    name, speed_loop = "flaky", True

    def reset(self, ctx):
        self.k, self.i = 0, ctx.model.input_index("F3.torque_trim")
        self.nu, self.x_ref = ctx.model.nu, ctx.trim.x.copy()

    def __call__(self, obs):
        self.k += 1
        if self.k == 30:
            raise RuntimeError("solver diverged")
        u = np.zeros(self.nu)
        u[self.i] = -2e3 * float(obs.x[0] - self.x_ref[0]) + 5e3 * np.sin(40.0 * obs.t)
        if self.k == 60:
            u[self.i] = np.nan
        return u


def test_failing_python_controller_counted_as_per_sample(f3_model):
    # a failure (raised, non-finite) holds the last good command on both loops: the same record and counts
    runs = [simulate(f3_model, get_scenario("impact"), _Flaky(), duration=0.15, loop=loop)
            for loop in ("per_sample", "auto")]
    a, b = runs
    assert b.solver["loop_chunk"] == SPLIT
    assert a.solver["controller_failures"] == 2 and "solver diverged" in a.solver["controller_error"]
    assert b.solver["controller_error"] == a.solver["controller_error"]
    _bitwise(a, b)


def test_estimator_restart_runs_the_case_per_sample(f3_model):
    # a disturbance estimate beyond its bound restarts the filter at the first sample: the split loop does not
    # follow a restart, the case runs on the per-sample loop (never a record mixing the two), the reason named
    _, est = make_controller("lqr-drive+ekf")
    est.native, est.x0 = True, None
    est.d0 = np.full(len(f3_model.stands), 1e12)
    r = simulate(f3_model, get_scenario("impact"), _Flaky(), est, loop="compiled", duration=0.05)
    assert r.solver["loop"] == "per_sample"
    assert "restart" in r.solver["loop_reason"] and "sample 0" in r.solver["loop_reason"]
    assert r.solver["estimator_restarts"] >= 1


class _Readings:
    """A plain Python controller on the readings alone (no estimator): a small trim on F3 from its motor speed."""

    name, speed_loop, measurement_only = "readings", True, True

    def reset(self, ctx):
        self.nu, self.i = ctx.model.nu, ctx.model.input_index("F3.torque_trim")
        self.j, self.w0 = None, None

    def __call__(self, obs):
        if self.j is None:
            self.j = list(obs.y_names).index("F3.omega_M")
            self.w0 = float(obs.y[self.j])
        u = np.zeros(self.nu)
        u[self.i] = -50.0 * (float(obs.y[self.j]) - self.w0)
        return u


def test_python_controller_field_is_the_per_sample_record(mill_model):
    # a controller on the readings under field conditions: the bulk detection passes most samples, the
    # record is the per-sample loop's bit for bit
    runs = [simulate(mill_model, get_scenario("tail-out"), _Readings(), conditions="field", duration=1.2, loop=loop)
            for loop in ("per_sample", "auto")]
    a, b = runs
    assert b.solver["loop_chunk"] == SPLIT
    assert 0 < b.solver["loop_detected_singly"] < 0.1 * (b.t.size - 1)
    _bitwise(a, b)


def test_detection_missed_by_the_prefilter_runs_the_case_per_sample(mill_model, monkeypatch):
    # a blind pre-filter (no known point, no load cell near a threshold): the controller gets the schedule ahead
    # where the detection acts; the bulk detection finds it, and the case runs on the per-sample loop
    import casadi as ca

    import vibctl.loop.split as split_loop
    from vibctl.loop.conditions import FieldConditions

    monkeypatch.setattr(split_loop, "CHUNK_FUNCTIONS", {})  # functions built with the blind pre-filter stay in this test
    monkeypatch.setattr(split_loop, "_load_cell_sides", lambda *a: (ca.MX(0), ca.MX(0)))
    monkeypatch.setattr(FieldConditions, "next_known", lambda self, k0, k1: k1)
    a = simulate(mill_model, get_scenario("tail-out"), _Readings(), conditions="field", duration=1.2,
                 loop="per_sample")
    b = simulate(mill_model, get_scenario("tail-out"), _Readings(), conditions="field", duration=1.2, loop="auto")
    assert b.solver["loop"] == "per_sample" and "schedule ahead" in b.solver["loop_reason"], b.solver["loop_reason"]
    _bitwise(a, b)


@pytest.mark.parametrize("delay", [0, 3])
def test_field_measurement_delay_is_the_per_sample_record(mill_model, delay):
    # the load cells' readings reach the detection delay_steps samples late: the pre-filter compares the sides
    # of the forces the detection reads at each sample (no delay, and three samples of it)
    from vibctl.loop.sensors import SensorModel

    sens = SensorModel(delay_steps=delay)
    a, b = (simulate(mill_model, get_scenario("tail-out"), _Readings(), conditions="field", duration=1.2,
                     sensors=sens, loop=loop) for loop in ("per_sample", "auto"))
    assert b.solver["loop_chunk"] == SPLIT
    assert 0 < b.solver["loop_detected_singly"] < 0.1 * (b.t.size - 1)
    _bitwise(a, b)


def test_detection_outputs_are_the_detections_own(mill_model, monkeypatch):
    # the chunk's load-cell forces and the split loop's pre-filter take the plant's outputs from
    # detection_outputs: the library the per-sample detection calls (output_call) with the plant's numbers,
    # so equal doubles at any state (exact equality: one compiled code on the same inputs); under the
    # plant's own code there is none, and both then leave the forces to the detection or to plant.y
    import casadi as ca

    from vibctl.loop.sample_parts import detection_outputs
    from vibctl.loop.stepping import PER_PLANT_ENV, output_call
    from vibctl.plant.trim import initial_guess

    monkeypatch.delenv(PER_PLANT_ENV, raising=False)
    p = mill_model.nominal_schedule.copy()
    rng = np.random.default_rng(3)
    x = initial_guess(mill_model, p) * (1.0 + 0.01 * rng.standard_normal(mill_model.nx))  # off the trim
    u = 1e3 * rng.standard_normal(mill_model.nu)
    f, c = detection_outputs(mill_model)
    assert f is not None and c.size > 0
    call = output_call(mill_model)
    call.args[0][:], call.args[1][:], call.args[2][:], call.args[3][0] = x, u, p, 0.7
    call()
    rows = [mill_model.output_index(f"{s}.rolling_force") for s in mill_model.stands]
    mine = np.array(f(x, u, p, 0.7, ca.DM(c))).ravel()
    assert np.all(np.isfinite(mine[rows])) and np.all(mine[rows] > 0)  # rolling forces of a strip in the gaps
    assert np.array_equal(mine, call.res[0])
    monkeypatch.setenv(PER_PLANT_ENV, "1")
    assert detection_outputs(mill_model) == (None, None)
