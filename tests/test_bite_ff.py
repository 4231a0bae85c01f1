"""Head-end tracking and the head-bite feedforward (vibctl.controllers.bite) on csp-f2-f4 ``bite``, field."""
import numpy as np
import pytest

from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.bite import BiteFeedforward, BiteSettings, bite_pulse
from vibctl.loop.events import bite_forces, head_flight_s, heads_in_flight, setup_forces
from vibctl.loop.scenarios import gap_transit_s
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.registry import controller_settings, make_controller

T_BITE = 1.64  # the scenario's bite of F4 (the plant's true bite: its load ramp starts there)


@pytest.fixture(scope="module")
def model():
    return build_model(load_preset("csp-f2-f4"))


def _overshoot(model, spec, backlash=0.0, seed=0):
    c, e = make_controller(spec)
    po = {"F4.backlash_rad": backlash} if backlash else None
    r = simulate(model, get_scenario("bite"), c, estimator=e, seed=seed, conditions="field", plant_overrides=po)
    assert r.status == "ok"
    return compute_metrics(r)["windows"]["all"]["F4"]["shaft_torque_overshoot_Nm"]


def _heads(model, scenario, seed=0, **kw):
    sc = get_scenario(scenario)
    t = sc.times(1e-3)
    P = sc.schedule(model, t[:1])
    x0 = trim(model, P[:, 0]).x
    return heads_in_flight(model, model, sc, P, x0, float(t[0]), 1e-3, delay_steps=1,
                           rng=np.random.default_rng([seed, 5]),
                           bite_force=bite_forces(model, x0, P[:, 0]), **kw)


def test_head_detections_bound_their_errors(model):
    # the upstream (F3) bite of the head flying to F4, before the run. F3 bites with no strip
    # tension yet, so its force is above the set-up force and the load cell crosses 50 % of it
    # before half the ramp: the detection's estimate (the set-up rule) is early. Back-dated by the
    # ramp's fraction at the crossing at the bite force (the tracker's rule), it is off by at most
    # one sample of the crossing (1 ms) plus the noise's shift of it (0.5 % of the force over F3's
    # ~30 ms ramp: 0.15 ms a sigma; 0.5 ms is > 3 sigma). The hot-metal detector's by the drawn lag
    # (5-20 ms, whole samples) less the nominal 10 ms and the sample the switching falls in:
    # within [-5, +11] ms
    sc = get_scenario("bite")
    x0 = trim(model, sc.schedule(model, [sc.t_start])[:, 0]).x
    F_bite = bite_forces(model, x0, sc.schedule(model, [sc.t_start])[:, 0])["F3"]
    F_set = setup_forces(model)[model.stands.index("F3")]
    assert F_bite > F_set
    lam = 0.5 * F_set / F_bite
    T = gap_transit_s(model, "F3")
    for seed in range(5):
        ev = _heads(model, "bite", seed, hmd_lag_range_s=(0.005, 0.020))
        lc = next(e for e in ev if e["source"] == "load_cell")
        hmd = next(e for e in ev if e["source"] == "hmd")
        assert lc["stand"] == "F4" and lc["signal"] == "F3.load"
        assert lc["t_est"] < lc["t_true"]
        assert abs(lc["t"] - 1e-3 - lam * T - lc["t_true"]) <= 1.5e-3
        assert -5e-3 - 1e-9 <= hmd["t_est"] - hmd["t_true"] <= 11e-3 + 1e-9
        # the truth: the head's flight at F3's trim roll speed ends at the scenario's bite
        w = trim(model, get_scenario("bite").schedule(model, [0.64])[:, 0]).output("F3.omega_L")
        assert lc["t_true"] + head_flight_s(model, "F3", "F4", w) == pytest.approx(T_BITE, abs=1e-12)


def test_no_head_in_flight_in_the_other_scenarios(model):
    # tail-out, steady, impact: every stand rolls at the start, no head is on its way (so the runs
    # of those scenarios see no head_track event and stay as they were)
    for sc in ("tail-out", "steady", "impact"):
        assert _heads(model, sc) == []


@pytest.mark.parametrize("speed", ["reference", "measured"])
def test_prediction_error_against_the_true_bite(model, speed):
    # pi holds F3 at its speed reference (integral action), so both speeds give the trim speed the
    # plant's head flies at to within the reading noise averaged over ~1000 samples; the error is the
    # load cell's (<= 1.5 ms, above) and the speed's over the 1.74 s flight: 2 ms bounds both
    c, e = make_controller("pi")
    c = BiteFeedforward(c, BiteSettings(on=True, speed=speed))
    simulate(model, get_scenario("bite"), c, estimator=e, seed=1, conditions="field")
    p = c.predictions["F4"]
    assert p["fired"]
    assert abs(p["t_pred"] - T_BITE) <= 2e-3


def test_pulse_shape():
    # +amp from lead before the bite for on_s, then -amp for brake_s, zero outside
    args = (1.0, 0.011, 0.008, 0.018, 2.0)
    assert bite_pulse(1.0 - 0.0111, *args) == 0.0
    assert bite_pulse(1.0 - 0.011, *args) == 2.0
    assert bite_pulse(1.0 - 0.0031, *args) == 2.0
    assert bite_pulse(1.0 - 0.003, *args) == -2.0
    assert bite_pulse(1.0 + 0.0149, *args) == -2.0
    assert bite_pulse(1.0 + 0.015, *args) == 0.0


@pytest.mark.parametrize("backlash", [0.0, 1e-3])
def test_feedforward_on_pi_lowers_f4_overshoot(model, backlash):
    # the same pulse composed with pi (measurement-only, a fast run): pi's own overshoot is the
    # reference. The two-pulse feedforward at 3 MN m timed on the true bite gave 1.63x on this
    # plant (benchmarks/bench_bite_bound.py); here its amplitude is 5 x the 0.52 MN m predicted load
    # torque (2.6 MN m) on a prediction < 1 ms late: 1.55x measured, 1.45x (the target) leaves 6 %
    # for what a change of the plant's noise could move
    ref = _overshoot(model, "pi", backlash)
    c, e = make_controller("pi")
    c = BiteFeedforward(c, BiteSettings(on=True))
    po = {"F4.backlash_rad": backlash} if backlash else None
    r = simulate(model, get_scenario("bite"), c, estimator=e, seed=0, conditions="field", plant_overrides=po)
    assert r.status == "ok"
    on = compute_metrics(r)["windows"]["all"]["F4"]["shaft_torque_overshoot_Nm"]
    assert ref / on >= 1.45


@pytest.mark.slow
@pytest.mark.parametrize("backlash", [0.0, 1e-3])
def test_feedforward_lowers_f4_overshoot_past_the_target(model, backlash):
    # lqr-drive+ekf alone lowers F4's overshoot ~1.2x against pi (the bound of a command acting on
    # the load cell's detection: 1.10-1.30x); with the feedforward at least 1.45x (the published
    # field result; measured 1.83x without and with 1 mrad of backlash on seeds 0-2, so the bound has
    # a margin of 20 % for the seeds' noise), and more than the design does without it
    ref = _overshoot(model, "pi", backlash)
    off = _overshoot(model, "lqr-drive+ekf:bite.on=0", backlash)
    on = _overshoot(model, "lqr-drive+ekf", backlash)  # on by default
    assert ref / on >= 1.45
    assert on < off


def test_settings_defaults_and_bad_values(model):
    # on by default for the three drive-side designs; bite.on=0 and the state-feedback names: the design as it was
    for spec in ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf"):
        c, _ = make_controller(spec)
        assert isinstance(c, BiteFeedforward) and c.settings.on and c.name == spec
        assert controller_settings(spec)["bite.on"] is True
    for spec in ("lqr-drive+ekf:bite.on=0", "nmpc-drive+ekf:bite.on=0", "lqr-drive"):
        c, _ = make_controller(spec)
        assert not isinstance(c, BiteFeedforward)
    for bad, word in (("bite.lead_s=-0.01", "bite.lead_s"), ("bite.gain=11", "bite.gain"),
                      ("bite.source=camera", "bite.source"), ("bite.speed=fast", "bite.speed"),
                      ("bite.shift_s=0.1", "bite.shift_s")):
        with pytest.raises(ParameterError, match=word):
            make_controller(f"lqr-drive+ekf:{bad}")
    with pytest.raises(ParameterError, match="unknown setting 'bite.on'"):
        make_controller("lqr-tension+ekf:bite.on=1")


def test_prediction_from_a_bite_inside_the_run(model):
    # the head bites F3 at 0.5 s inside the run (F3 and F4 empty at the start) and F4 after the
    # flight at F3's trim roll speed: the tracker starts from the event detection's F3 bite (load
    # cell, back-dated at the bite force) and predicts F4's within 2 ms (the load cell's <= 1.5 ms
    # and the reference speed's exact flight). The run's status is the plant's own at F3's
    # tensionless start (pi alone ends the same): only the prediction is asserted
    from vibctl.loop.scenarios import Event, Scenario
    w = trim(model).output("F3.omega_L")
    t_f4 = round(0.5 + head_flight_s(model, "F3", "F4", w), 4)
    sc = Scenario("two-bites", "", t_start=0.0, duration=t_f4 + 0.1,
                  events=(Event("bite", 0.5, stand="F3"), Event("bite", t_f4, stand="F4")))
    c, e = make_controller("pi")
    c = BiteFeedforward(c, BiteSettings(on=True))
    simulate(model, sc, c, estimator=e, seed=0, conditions="field")
    p = c.predictions["F4"]
    assert p["fired"] and abs(p["t_start"] - 0.5) <= 1.5e-3
    assert abs(p["t_pred"] - t_f4) <= 2e-3
