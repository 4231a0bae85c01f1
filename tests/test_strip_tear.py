"""The strip tearing by itself: a span pulled beyond its strength parts as under ``break:GAP@T``
(``G.sigma_tear``, :func:`vibctl.plant.model.tear_strengths`, :class:`vibctl.loop.faults.StripTear`)."""
import math

import numpy as np
import pytest

from cli_errors import cli_error
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import TEAR_FACTOR, build_model, tear_strengths
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.registry import make_controller

GAP = "F3-F4"
STALL = "torque_limit:F3@3.9=0.15"  # F3 stalls at 15 % of its torque while F4 pulls the strip


def _run(model, name, conditions, faults=(), plant_overrides=None, scenario="tail-out", duration=None):
    ctrl, est = make_controller(name)
    return simulate(model, get_scenario(scenario), ctrl, estimator=est, conditions=conditions, faults=list(faults),
                    plant_overrides=plant_overrides, duration=duration)


def _same_record(a, b):
    """Every signal of ``b`` equals ``a``'s to 1e-9 of its own size (the pins' tolerance: one code path,
    rounding apart)."""
    assert a.t.size == b.t.size
    for n, v in a.signals.items():
        w = b.signals[n]
        scale = max(float(np.nanmax(np.abs(v))), 1e-30)
        assert np.allclose(v, w, rtol=1e-9, atol=1e-9 * scale, equal_nan=True), n


def _tears(r):
    return [e for e in r.events if e["event"] == "strip_break" and e["cause"] == "strip_tear"]


# ---------------------------------------------------------------- the strength
def test_default_strength_is_the_downstream_flow_stress(mill_model):
    s = tear_strengths(mill_model)
    for j, g in enumerate(mill_model.mill.gaps):
        # von Mises: the plane-strain resistance K_d is 2/sqrt(3) times the uniaxial flow stress
        assert s[j] == pytest.approx(mill_model.passes[g.downstream].K_d * math.sqrt(3) / 2, rel=1e-12)
    assert TEAR_FACTOR == pytest.approx(math.sqrt(3) / 2, rel=1e-15)
    # 0 and inf: never; a given value is taken as it is
    for v, want in ((0.0, math.inf), (math.inf, math.inf), (150e6, 150e6)):
        m = build_model(apply_overrides(mill_model.mill, {f"{GAP}.sigma_tear": v}))
        assert tear_strengths(m)[1] == want


@pytest.mark.parametrize("value", [-1.0, 2e10, math.nan])
def test_bad_strength_is_one_line_naming_it(value):
    with pytest.raises(ParameterError, match=r"F3-F4\.sigma_tear=.*valid range \[0, 1e\+10\] Pa"):
        apply_overrides(build_model_mill(), {f"{GAP}.sigma_tear": value})


def build_model_mill():
    from vibctl.plant.presets import load_preset

    return load_preset("csp-f2-f4")


def test_bad_strength_cli_exits_2_before_any_work(capsys, tmp_path):
    err = cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--scenario", "tail-out", "--plant-set",
                    f"{GAP}.sigma_tear=-5", "--out", tmp_path / "o")
    assert "sigma_tear" in err and "valid range" in err and not (tmp_path / "o").exists()


# ---------------------------------------------------------------- the tear
@pytest.mark.filterwarnings("ignore::UserWarning")  # a run cut before the tail-out: no windows wanted
def test_overpull_tears_at_the_crossing_sample_as_a_break_there(mill_model):
    # F3 stalled, F4 pulling: the F3-F4 tension climbs past its strength (280 MPa) within ~0.1 s
    dur = 0.3
    torn = _run(mill_model, "pi", "field", faults=[STALL], duration=dur)
    (ev,) = _tears(torn)
    assert ev["gap"] == GAP and ev["detected_as"] == "strip_break"
    k = int(np.argmin(np.abs(torn.t - ev["t"])))
    strength = tear_strengths(mill_model)[1]
    sig = torn[f"{GAP}.tension"]
    # the tear is at the first sample above the strength, not one later or earlier
    assert sig[k] > strength >= sig[:k].max()
    assert ev["sigma_Pa"] == sig[k] and ev["sigma_tear_Pa"] == strength
    # the same plant that never tears goes on pulling past the strength (the tear changed the run) ...
    never = _run(mill_model, "pi", "field", faults=[STALL], plant_overrides={f"{GAP}.sigma_tear": 0.0}, duration=dur)
    assert not _tears(never) and np.allclose(never[f"{GAP}.tension"][:k + 1], sig[:k + 1], rtol=1e-9)
    assert never[f"{GAP}.tension"][k + 5] > strength and sig[k + 5] < 0.5 * strength
    # ... and a break fault at that sample on it gives the tear's record: the tear is that break
    brk = _run(mill_model, "pi", "field", faults=[STALL, f"break:{GAP}@{float(torn.t[k])!r}"],
               plant_overrides={f"{GAP}.sigma_tear": 0.0}, duration=dur)
    (eb,) = [e for e in brk.events if e["event"] == "strip_break"]
    assert eb["cause"] == "fault" and eb["t_detected"] == ev["t_detected"]
    _same_record(torn, brk)


@pytest.mark.parametrize("name, loop", [("none", "blocks"), ("lqr-drive", "compiled")])
def test_tear_in_the_compiled_loops(mill_model, name, loop):
    # a forced overpull on an ideal tail-out: the strength halfway between the F3-F4 tension at the
    # start and its peak, so that the run crosses it in the tail-out transient (not by rounding)
    never = _run(mill_model, name, "ideal", plant_overrides={f"{GAP}.sigma_tear": 0.0})
    assert never.solver["loop"] == loop and never.status == "ok"
    sig0 = never[f"{GAP}.tension"]
    limit = 0.5 * (sig0[0] + sig0.max())
    k_cross = int(np.argmax(sig0 > limit))
    torn = _run(mill_model, name, "ideal", plant_overrides={f"{GAP}.sigma_tear": limit})
    (ev,) = _tears(torn)
    assert ev["t"] == pytest.approx(torn.t[k_cross], abs=1e-9) and ev["detected_as"] == "schedule"
    assert torn.status != "ok"  # strip_break, or worse (an undamped stand losing its front tension reverses)
    if loop == "compiled":  # the compiled loop hands a tearing run to the per-sample loop
        assert torn.solver["loop"] == "per_sample" and "tears" in torn.solver["loop_reason"]
    else:
        assert torn.solver["loop"] == "blocks"
    brk = _run(mill_model, name, "ideal", faults=[f"break:{GAP}@{float(torn.t[k_cross])!r}"],
               plant_overrides={f"{GAP}.sigma_tear": 0.0})
    _same_record(torn, brk)


@pytest.mark.parametrize("preset, scenario, name, conditions, duration", [
    ("csp-f2-f4", "tail-out", "pi", "field", None), ("csp-f2-f4", "steady", "lqr-drive+ekf", "field", 0.5),
    ("csp-f1-f6", "steady", "none", "ideal", 0.5)])
def test_no_tear_in_normal_rolling(preset, scenario, name, conditions, duration):
    from vibctl.plant.presets import load_preset

    m = build_model(load_preset(preset))
    r = _run(m, name, conditions, scenario=scenario, duration=duration)
    assert r.status == "ok" and not [e for e in r.events if e["event"] == "strip_break"]
    s = tear_strengths(m)
    # measured: the largest tension of normal rolling is 0.58 of its gap's strength (csp-f1-f6's
    # F1-F2, 109 MPa set point against 189 MPa), the others below 0.3; 0.7 leaves that a margin
    for j, g in enumerate(m.mill.gaps):
        assert r[f"{g.name}.tension"].max() < 0.7 * s[j], g.name
