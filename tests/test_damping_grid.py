"""The linear closed-loop damping of one design over many plants (vibctl.analysis.closed_loop.damping_grid,
assert_damping_grid, ``vibctl sweep --linear``): the batched path against the single-plant functions."""
import json

import numpy as np
import pytest

import vibctl.analysis.closed_loop as cl
import vibctl.analysis.damping_grid_batched as batched
from vibctl.analysis.closed_loop import damping_grid
from vibctl.cli import main
from vibctl.plant.params import ParameterError
from vibctl.testing import assert_damping_grid

from cli_errors import cli_error

NAMES = ("F3.K", "F3.J_L", "F3.C", "F2-F3.E_s", "F3-F4.E_s", "F3.mu_b")


def _plants(model, factors):
    """Plants whose six parameters are ``factors`` (rows) times the preset's values."""
    mill = model.mill
    nominal = [mill.stand("F3").K, mill.stand("F3").J_L, mill.stand("F3").C, mill.gap("F2-F3").E_s,
               mill.gap("F3-F4").E_s, mill.stand("F3").mu_b]
    f = np.asarray(factors, float)
    return {n: v * f[:, j] for j, (n, v) in enumerate(zip(NAMES, nominal))}


@pytest.fixture(scope="module")
def drawn(mill_model):
    rng = np.random.default_rng(3)
    return _plants(mill_model, rng.uniform(0.85, 1.15, (3, len(NAMES))))


@pytest.mark.parametrize("controller, conditions", [("pi", "ideal"), ("none", "ideal"), ("lqr-drive", "ideal"),
                                                    ("lqr-drive+ekf", "field")])
def test_grid_equals_single_plant_path(mill_model, drawn, controller, conditions):
    """The batched path (one parametric model, a mapped Newton trim and Jacobian, batched expm and
    eigenvalues, the output-feedback loop deflated) against each plant built, trimmed and analysed on
    its own with the single-plant functions (build_model, trim, linearize, closed_loop_matrix /
    output_feedback_loop with ``plant``, the modes' participation or nearest-pole marking)."""
    g = damping_grid(mill_model, controller, drawn, conditions=conditions)
    r = damping_grid(mill_model, controller, drawn, conditions=conditions, method="per-plant")
    assert g.status == r.status == ("ok",) * 3
    assert g.trim_fallbacks == 0  # the batched trim settled every plant itself
    # the same eigenvalues through different linear algebra: rounding (1e-16) amplified by the
    # conditioning of the 69- to 82-state loops' eigenvalues; measured <= 4e-12 on zeta
    np.testing.assert_allclose(g.zeta, r.zeta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.freq_hz, r.freq_hz, rtol=1e-9)
    np.testing.assert_allclose(g.growth_per_s, r.growth_per_s, rtol=1e-6, atol=1e-6)
    assert g.stable.all() and r.stable.all()
    # the mismatch moves the mode: the three plants do not all have the nominal plant's damping
    assert np.ptp(g.zeta) > 1e-4


def test_trim_fallback_gives_the_same_plants(mill_model, drawn, monkeypatch):
    """With no Newton iteration allowed every plant goes to trim(): the same numbers."""
    ref = damping_grid(mill_model, "pi", drawn)
    monkeypatch.setattr(batched, "GRID_TRIM_ITER", 0)
    g = damping_grid(mill_model, "pi", drawn)
    assert g.trim_fallbacks == 3
    np.testing.assert_allclose(g.zeta, ref.zeta, rtol=0, atol=1e-9)  # trim tolerance 1e-9, same linearization


def test_low_shaft_damping_is_found(mill_model):
    """The spindle's viscous damping C sets the open loop's torsional damping (zeta ~ C / (2 sqrt(K J)),
    the speed PI adds little at 20 Hz): a grid over C finds the drop at the smallest C, and the
    assertion names that plant; the LQR design on the same plants keeps its damping."""
    C0 = mill_model.mill.stand("F3").C
    plants = {"F3.C": C0 * np.array([1.0, 0.4, 1.6])}
    g = damping_grid(mill_model, "pi", plants)
    assert g.zeta[1] < g.zeta[0] < g.zeta[2]
    assert g.zeta[1] / g.zeta[0] < 0.6  # C x 0.4: the drop follows C (the PI's share keeps it above 0.4)
    with pytest.raises(AssertionError, match=r"on 1 of 3 plants.*F3\.C': %s" % repr(float(C0 * 0.4))[:6]):
        assert_damping_grid(mill_model, "pi", float(g.zeta[1] + g.zeta[0]) / 2, plants)
    ekf = assert_damping_grid(mill_model, "lqr-drive+ekf", 0.5, plants, conditions="field")
    assert ekf.zeta.min() > 0.5


def test_no_trim_plant_is_a_status(f3_model):
    """A plant whose drive cannot deliver the steady torque has no operating point: its row says so."""
    T = cl.operating_point(f3_model).output("F3.motor_torque")
    g = damping_grid(f3_model, "pi", {"F3.T_M_max": [1.5 * T, 0.8 * T]})
    assert g.status[0] == "ok" and g.status[1] == "no_trim"
    assert "T_M_max" in g.error[1] and np.isnan(g.zeta[1])


def test_bad_input_one_line(mill_model):
    K = mill_model.mill.stand("F3").K
    for kw, match in ((dict(controller="nmpc-drive+ekf"), "damping grid takes"),
                      (dict(plants={"F3.K": [K, K], "F3.C": [1.0]}), "one value per plant"),
                      (dict(plants={"F3.K": [-K]}), "F3.K"),
                      (dict(plants={"F3.nope": [1.0]}), "nope"),
                      (dict(plants={"F3.K": [np.nan]}), "finite"),
                      (dict(threads=0), "threads"),
                      (dict(stand="F9"), "stand"),
                      (dict(method="fast"), "method")):
        args = dict(controller="pi", plants={"F3.K": [K]}) | kw
        with pytest.raises(ParameterError, match=match) as e:
            damping_grid(mill_model, args.pop("controller"), args.pop("plants"), **args)
        assert len(str(e.value).splitlines()) == 1


def test_sweep_linear_cli(tmp_path, capsys):
    out = tmp_path / "lin"
    rc = main(["sweep", "--linear", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi,lqr-drive",
               "--vary", "F3.K=0.9:1.1:3", "--draw", "F3.C=uniform:0.8:1.2", "--draws", "2", "--workers", "1",
               "--json", "--out", str(out)])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["mode"] == "linear" and s["plants"] == 6 and s["cases"] == 12
    import pandas as pd

    df = pd.read_parquet(out / "results.parquet")
    assert len(df) == 12 and set(df["controller"]) == {"pi", "lqr-drive"}
    assert {"F3.K", "F3.K_value", "F3.C", "zeta", "freq_hz", "stable", "status"} <= set(df.columns)
    assert (df["status"] == "ok").all()
    # the rows are the grid's: the same plant through damping_grid
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    row = df[df["controller"] == "lqr-drive"].iloc[0]
    g = damping_grid(build_model(load_preset("csp-f3")), "lqr-drive",
                     {"F3.K": [row["F3.K_value"]], "F3.C": [row["F3.C_value"]]})
    assert abs(g.zeta[0] - row["zeta"]) < 1e-12  # the same computation on the same values


def test_sweep_linear_refuses_runs_only_options(capsys, tmp_path):
    base = ["sweep", "--linear", "--preset", "csp-f3", "--scenario", "steady", "--controllers", "pi",
            "--out", str(tmp_path / "x")]
    assert "--vary-design" in cli_error(capsys, *base, "--vary-design", "F3.K=0.9:1.1:2")
    assert "--fault" in cli_error(capsys, *base, "--vary", "F3.K=0.9:1.1:2", "--fault", "spike:F3.omega_M@0.5=10")
    assert "needs plants" in cli_error(capsys, *base)
    assert "damping grid takes" in cli_error(capsys, *base[:7], "nmpc-drive", *base[8:], "--vary", "F3.K=0.9:1.1:2")
    assert not (tmp_path / "x").exists()


def test_set_point_parameter_needs_the_per_plant_path(f3_model):
    """The roll radius moves the set-point speeds the batched trim holds at the preset's: refused there
    (one line naming the way out), analysed by the per-plant path."""
    R = f3_model.mill.stand("F3").R
    with pytest.raises(ParameterError, match="method='per-plant'"):
        damping_grid(f3_model, "pi", {"F3.R": [1.05 * R]})
    g = damping_grid(f3_model, "pi", {"F3.R": [1.05 * R]}, method="per-plant")
    assert g.status == ("ok",) and 0 < g.zeta[0] < 1


def test_chunks_on_threads_give_the_same_numbers(mill_model, drawn, monkeypatch):
    """Chunks of 2 plants spread over 2 threads (the last chunk shorter): the same numbers (each plant
    is computed by the same operations whatever its chunk; 1e-13 leaves room for a BLAS kernel that
    depends on the batch size)."""
    one = damping_grid(mill_model, "lqr-drive+ekf", drawn, conditions="field")
    monkeypatch.setattr(batched, "GRID_CHUNK", 2)
    two = damping_grid(mill_model, "lqr-drive+ekf", drawn, conditions="field", threads=2)
    np.testing.assert_allclose(two.zeta, one.zeta, rtol=1e-13, atol=0)
    np.testing.assert_allclose(two.freq_hz, one.freq_hz, rtol=1e-13, atol=0)


def test_assert_damping_grid_bad_input(mill_model):
    K = {"F3.K": [mill_model.mill.stand("F3").K]}
    with pytest.raises(ParameterError, match="zeta_min"):
        assert_damping_grid(mill_model, "pi", 1.5, K)
    with pytest.raises(TypeError, match="spec string"):
        assert_damping_grid(mill_model, object(), 0.5, K)


@pytest.mark.parametrize("controller, conditions", [("pi", "ideal"), ("lqr-drive", "ideal"),
                                                    ("lqr-drive+ekf", "field")])
def test_nominal_plant_is_the_linearization_documents(mill_model, controller, conditions):
    """On the design's own plant the grid's mode is the one `vibctl linearize --controller C` marks
    (vibctl.testing.assert_damping reads it from that document)."""
    from vibctl.testing import assert_damping

    g = damping_grid(mill_model, controller, {"F3.K": [mill_model.mill.stand("F3").K]}, conditions=conditions)
    zeta = assert_damping(mill_model, controller, 0.01, conditions=conditions)
    assert abs(g.zeta[0] - zeta) < 1e-9  # the same loop and pick; rounding of the two eigen-solvers only
