"""Spindle backlash (``backlash_rad``): the dead zone, its range check, the trim, the default off."""
import math

import casadi as ca
import numpy as np
import pytest

from vibctl.plant.model import BACKLASH_SMOOTHING, _dead_zone, _dead_zone_slope, build_model
from vibctl.plant.params import ParameterError, StandParams, apply_overrides, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim


def test_dead_zone_follows_the_sharp_one():
    b = 0.004
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [_dead_zone(x, b), _dead_zone_slope(x, b), ca.jacobian(_dead_zone(x, b), x)])
    eps = BACKLASH_SMOOTHING * b
    for v in np.linspace(-0.02, 0.02, 401):
        dz, slope, jac = (float(o) for o in f(v))
        assert abs(dz - (v - np.clip(v, -b / 2, b / 2))) <= eps * math.log(2) + 1e-15
        assert slope == pytest.approx(jac, abs=1e-12)
    assert float(f(0.0)[0]) == 0.0 and float(f(0.0)[1]) == 0.0  # no torque in the middle of the clearance
    assert float(f(0.2)[0]) == pytest.approx(0.2 - b / 2, rel=1e-14) and float(f(0.2)[1]) == 1.0
    assert float(f(-0.2)[0]) == pytest.approx(-0.2 + b / 2, rel=1e-14)


@pytest.mark.parametrize("value", ["-0.001", "nan", "0.06"])
def test_bad_backlash_is_one_line_naming_it_and_its_range(value):
    with pytest.raises(ParameterError) as e:
        apply_overrides(load_preset("csp-f2-f4"), parse_overrides([f"F3.backlash_rad={value}"]))
    msg = str(e.value)
    assert "F3.backlash_rad" in msg and "[0, 0.05] rad" in msg and "\n" not in msg


def test_default_off_and_settable():
    assert StandParams("F3").backlash_rad == 0.0
    m = apply_overrides(load_preset("csp-f2-f4"), parse_overrides(["F3.backlash_rad=0.001"]))
    assert m.stand("F3").backlash_rad == 0.001 and m.stand("F2").backlash_rad == 0.0


def test_trim_sits_on_the_loaded_side_of_the_clearance():
    m0 = build_model(load_preset("csp-f2-f4"))
    m = build_model(apply_overrides(load_preset("csp-f2-f4"), {"F3.backlash_rad": 0.005}))
    t0, t = trim(m0), trim(m)
    i = m.index("F3.twist")
    assert t.residual < 1e-8
    assert t.x[i] - t0.x[i] == pytest.approx(0.0025, rel=1e-9)
    assert t.output("F3.shaft_torque") == pytest.approx(t0.output("F3.shaft_torque"), rel=1e-9)
    # the clearance's flight: no torque anywhere inside it
    x = t.x.copy()
    x[i] = 0.001
    y = np.asarray(m.y(x, t.u, t.p, 0.0)).ravel()
    assert abs(y[m.output_index("F3.shaft_torque")]) < 1e-3
