"""A status that tells the truth: the trim's physical branch and the run's operating envelope."""
import numpy as np
import pytest

from vibctl.cli import main
from vibctl.loop.envelope import envelope_events
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import TrimError, trim


def test_trim_refuses_the_falling_branch_of_the_spindle_spring():
    """F3.K = 1e6 N m/rad is inside the parameter's range, but the cubic spring K (1 - tw^2/6) tw carries
    at most 2 sqrt(2)/3 K = 0.94 MN m, below F3's 1.76 MN m: the only steady state has a twist beyond
    sqrt(2) rad, where the spring's stiffness is negative.  It is refused, not linearized."""
    model = build_model(load_preset("csp-f2-f4", {"F3.K": 1e6}))
    with pytest.raises(TrimError, match=r"F3.*falling branch.*F3\.K"):
        trim(model)


def test_linearize_on_the_falling_branch_exits_2_with_one_line(capsys):
    rc = main(["linearize", "--preset", "csp-f2-f4", "--set", "F3.K=1e6"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "F3.K" in err[0] and "falling branch" in err[0], err


def test_a_soft_spindle_on_its_rising_branch_still_trims():
    """F3.K = 2e6 N m/rad carries up to 1.9 MN m: the trim exists, with a twist below sqrt(2) rad."""
    model = build_model(load_preset("csp-f2-f4", {"F3.K": 2e6}))
    tr = trim(model)
    assert abs(tr.x[model.index("F3.twist")]) < np.sqrt(2.0)


def test_field_analysis_of_a_state_feedback_design_is_refused_as_a_field_run_is(capsys):
    """Under field conditions there is no true state to feed back: ``linearize`` refuses ``lqr-drive`` the
    way ``simulate`` does (exit 2, one line naming the +ekf design), and so does ``assert_damping``."""
    import vibctl
    from vibctl.plant.params import ParameterError

    rc = main(["linearize", "--preset", "csp-f3", "--controller", "lqr-drive:q=0.3", "--conditions", "field"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "use lqr-drive+ekf:q=0.3" in err[0], err
    with pytest.raises(ParameterError, match=r"lqr-drive reads the true state.*lqr-drive\+ekf"):
        vibctl.assert_damping("csp-f3", "lqr-drive", 0.1, conditions="field")


@pytest.fixture(scope="module")
def f2f4():
    return build_model(load_preset("csp-f2-f4"))


def test_a_wrecked_run_is_not_ok(f2f4):
    """lqr-drive designed on the nominal mill, run on a plant whose F3 spindle is 0.3x as stiff: within 50 ms
    the design stalls F3's roll (measured: down to 4 % of its set speed, inside the stall zone of the
    roll-gap torque, STALL_SPEED) and F3-F4's tension runs to about 4x its set point: the mill leaves its
    operating point.  The deformation torque opposes the roll's turning, so the stalled roll does not run
    backwards.  The run is named by the worst check, with the time it fired."""
    import vibctl
    from vibctl.loop.envelope import ROLL_REVERSED_FRACTION
    from vibctl.plant.model import STALL_SPEED

    c, _ = vibctl.make_controller("lqr-drive")
    r = vibctl.simulate(f2f4, vibctl.get_scenario("impact"), c, plant_overrides={"F3.K": 3.3e6})
    assert r.status == "tension_out_of_band"
    fired = {e["event"] for e in r.events}
    assert {"speed_off", "tension_out_of_band"} <= fired and "roll_reversed" not in fired
    band = next(e for e in r.events if e["event"] == "tension_out_of_band" and e["gap"] == "F3-F4")
    assert band["value"] > 2.0 and r.t[0] <= band["t"] <= r.t[-1]  # the band's upper edge is 2x the set point
    w = r["F3.omega_L"]
    # the stall zone is reached (the reversing-roll branch of the torque law runs) and the roll stays
    # above the reversal check's -2 % of its set speed
    assert w.min() < STALL_SPEED and w.min() > -ROLL_REVERSED_FRACTION * w[0]
    m = vibctl.compute_metrics(r)
    assert m["status"] == "tension_out_of_band" and any(e["event"] == "tension_out_of_band" for e in m["events"])


class ConstantTrim:
    """A controller that commands a constant F3 torque trim (N m), whatever it observes."""

    speed_loop = True

    def __init__(self, value):
        self.value, self.name = value, f"trim={value:g}"

    def reset(self, ctx):
        self.u = np.zeros(ctx.model.nu)
        self.u[ctx.model.input_names.index("F3.torque_trim")] = self.value

    def __call__(self, obs):
        return self.u


@pytest.mark.parametrize("value", [1e7, 1e30])
def test_commands_beyond_the_drive_are_clipped_counted_and_not_ok(f2f4, value):
    """A trim of 1e7 or 1e30 N m on F3 (torque limit 4 MN m, so no trim beyond 8 MN m can act): every command
    is clipped to that range and counted, and the run is not ok (the overload slackens the strip and drives
    F3 off its speed, to about 4x its set speed)."""
    import vibctl
    from vibctl.loop.envelope import ActuatorRange

    r = vibctl.simulate(f2f4, vibctl.get_scenario("impact"), ConstantTrim(value))
    assert r.solver["clipped_commands"] == r.t.size - 1  # every sample's command
    assert r.status != "ok"
    assert any(e["event"] == "speed_off" and e["stand"] == "F3" for e in r.events)
    lo, hi = ActuatorRange(f2f4)(np.zeros(f2f4.np_))
    i = f2f4.input_names.index("F3.torque_trim")
    assert hi[i] == 2 * f2f4.mill.stand("F3").T_M_max and lo[i] == -hi[i]


def test_assert_reduction_fails_on_a_wrecked_run_with_its_status():
    import vibctl

    with pytest.raises(AssertionError, match="tension_out_of_band"):
        vibctl.assert_reduction("csp-f2-f4", "impact", "lqr-drive", max_ratio=0.9, conditions="ideal",
                                plant_overrides={"F3.K": 3.3e6})


def _osc_signals(model, t, amp_of_t, f_hz=55.0):
    """Every stand's shaft torque: a 1.8 MN m steady part plus a sine of amplitude ``amp_of_t`` (N m)."""
    x = 1.8e6 + amp_of_t * np.sin(2 * np.pi * f_hz * t)
    return {f"{s}.shaft_torque": x for s in model.stands}


def test_a_growing_shaft_oscillation_is_named_and_a_ring_down_is_not(f2f4):
    """oscillation_events on constructed signals (4 s at 1 kHz, a 55 Hz sine, well above the check's 30 Hz
    corner, so the high-pass keeps it within a few per cent): an amplitude growing from 30 kN m to a
    280 kN m limit cycle (rms 21 -> 200 kN m, 9.4x against the threshold's 3x) fires on every stand; a
    ring-down after an event at 3.6 s (the last window's second half far below its first) and a
    constant 30 kN m oscillation (ratio 1) do not; a growth to 100 kN m amplitude (rms 71 kN m, below the
    100 kN m floor) does not either."""
    from vibctl.loop.envelope import OSC_FLOOR_NM, OSC_GROWTH, oscillation_events

    t = np.arange(4000) * 1e-3
    grow = 3e4 + 2.5e5 * np.clip((t - 0.5) / 1.5, 0.0, 1.0)
    ev = oscillation_events(f2f4, _osc_signals(f2f4, t, grow), t)
    assert [e["stand"] for e in ev] == list(f2f4.stands)
    assert all(e["event"] == "oscillation_growing" and e["value"] > 2 * OSC_GROWTH for e in ev), ev
    assert all(e["rms_last_Nm"] > OSC_FLOOR_NM for e in ev)
    ring = 3e4 + 5e5 * np.where(t >= 3.6, np.exp(-(t - 3.6) / 0.05), 0.0)
    assert oscillation_events(f2f4, _osc_signals(f2f4, t, ring), t) == []
    assert oscillation_events(f2f4, _osc_signals(f2f4, t, np.full_like(t, 3e4)), t) == []
    small = 1e4 + 9e4 * np.clip((t - 0.5) / 1.5, 0.0, 1.0)
    assert oscillation_events(f2f4, _osc_signals(f2f4, t, small), t) == []


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "the NMPC design has changed since this case was measured: with the earlier estimator it no longer "
    "drives this plant's 60 Hz mode unstable (the run ends ok; also at 45-70 Hz and with the reading "
    "trusted 0.3x): the end-to-end case needs a loop that does; the classifier itself is tested on "
    "constructed signals above"))
def test_a_destabilised_second_shaft_mode_ends_oscillation_growing(f2f4):
    """The earlier nmpc-drive+ekf estimator (the motor torque trusted as a clean reading, no input-side
    noise) on a plant whose F3 has a second shaft mode at 60 Hz: its loop holds that mode at zeta -0.007
    and in a 4 s field steady run the motor-side shaft torque above 30 Hz grows from about 29 to about
    200 kN m rms (a limit cycle from 2 s on). No envelope check trips; the run is named by the growth."""
    import sys
    from pathlib import Path

    import vibctl

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_drive_train import second_mode_overrides

    po = second_mode_overrides(f2f4.mill, ["F3"], 60.0)
    c, e = vibctl.make_controller("nmpc-drive+ekf:ekf.actuator=1e-4,ekf.torque_reading_scale=1")
    r = vibctl.simulate(f2f4, vibctl.get_scenario("steady"), c, estimator=e, seed=0, conditions="field",
                        plant_overrides=po, duration=4.0)
    assert r.status == "oscillation_growing", (r.status, r.events)
    ev = [x for x in r.events if x["event"] == "oscillation_growing"]
    assert [x["stand"] for x in ev] == ["F3"]
