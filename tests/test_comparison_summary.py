"""The comparison summary's honest figures: the other stands' oscillation against the baseline's
on the same stand, and the damping ratio of a real (overdamped) pole named as such."""
import json

import pytest

from vibctl.io import write_json
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.registry import make_controller

CONTROLLERS = ("pi", "lqr-tension+ekf", "nmpc-drive+ekf")


@pytest.fixture(scope="module")
def field_comparison(mill_model, tmp_path_factory):
    # a short field comparison across the tail-out (1.1 s reaches the after window, as in test_field)
    results, metrics = {}, {}
    out = tmp_path_factory.mktemp("cmp")
    from vibctl.analysis.metrics import compute_metrics

    for name in CONTROLLERS:
        ctrl, est = make_controller(name)
        r = simulate(mill_model, get_scenario("tail-out"), ctrl, estimator=est, duration=1.1, conditions="field")
        results[name] = r
        write_json(out / f"{name}.json", compute_metrics(r))
        metrics[name] = json.loads((out / f"{name}.json").read_text())  # the metrics.json as written
    from vibctl.reports.comparison import write_report

    html = write_report(out, results, metrics).read_text()
    return results, metrics, html


def test_other_stands_worst_ratio_is_read_from_metrics_json(field_comparison):
    from vibctl.reports.comparison import summary_rows

    results, metrics, html = field_comparison
    rows, base, window, pivot, _ = summary_rows(results, metrics)
    assert base == "pi" and window == "after" and pivot == "F3"
    by = {r["controller"]: r for r in rows}
    for name in CONTROLLERS:
        # independently: every stand but the pivot, its oscillation over pi's on it, in the window
        w, wb = metrics[name]["windows"][window], metrics["pi"]["windows"][window]
        ratios = {s: w[s]["shaft_torque_osc_rms_Nm"] / wb[s]["shaft_torque_osc_rms_Nm"]
                  for s in ("F2", "F4")}
        stand = max(ratios, key=ratios.get)
        assert by[name]["others_worst_stand"] == stand
        # the same two floats divided: equal up to the rounding of one division
        assert by[name]["others_worst_ratio"] == pytest.approx(ratios[stand], rel=1e-12)
    # pi against itself is 1 on every stand (same numbers divided)
    assert by["pi"]["others_worst_ratio"] == pytest.approx(1.0, rel=1e-12)
    # the tension design trades the pivot for F4: a factor of more than 1.5 over pi there (2.2 in
    # the demo's 5.6 s run), so the column shows what the pivot's percentage hides
    assert by["lqr-tension+ekf"]["others_worst_stand"] == "F4" and by["lqr-tension+ekf"]["others_worst_ratio"] > 1.5
    assert "other stands' oscillation, worst (× their pi level)" in html
    row = by["lqr-tension+ekf"]
    assert f"<td>F4 ×{row['others_worst_ratio']:.2f}</td>" in html


def test_overdamped_pivot_mode_is_named_not_printed_as_zeta_one(field_comparison):
    from vibctl.analysis.closed_loop import torsional_damping
    from vibctl.reports.comparison import summary_rows

    results, metrics, html = field_comparison
    rows, *_, at = summary_rows(results, metrics)
    by = {r["controller"]: r for r in rows}
    r = results["nmpc-drive+ekf"]
    m = torsional_damping(r.model, "nmpc-drive+ekf", r.scenario, at=at, dt=r.dt, conditions="field")
    # the NMPC's high drive gain splits the pivot's torsional pair into real poles (closed_loop.py)
    assert m is not None and m.eigenvalue.imag == 0.0
    row = by["nmpc-drive+ekf"]
    assert row["zeta_real_pole"] is True and row["zeta"] == 1.0
    assert row["zeta_freq_hz"] == pytest.approx(abs(m.eigenvalue.real) / (2 * 3.141592653589793), rel=1e-9)
    # pi's loop keeps an oscillatory pair: a bare damping ratio
    assert by["pi"]["zeta_real_pole"] is False and 0.0 < by["pi"]["zeta"] < 1.0
    summary = html.split("<table class='summary'>", 1)[1].split("</table>", 1)[0]
    assert f"<td>overdamped (real pole, {row['zeta_freq_hz']:.1f} Hz)</td>" in summary
    assert "<td>1.000</td>" not in summary


def test_the_box_studys_worst_draw_stands_beside_the_ratios(field_comparison):
    from html import escape

    from vibctl.reports.comparison import box_results

    *_, html = field_comparison
    box = box_results()
    assert box is not None  # the packaged summary of benchmarks/box_study.py --package-data
    # the box section follows the summary, before the first window's tables
    head = html.split("<h2>Window", 1)[0]
    assert "<h2 id='box'>Uncertainty box</h2>" in head and f"<b>{box['draws']} draws</b>" in head
    for name in CONTROLLERS[1:]:
        w = box["designs"][name]["worst"]
        assert f"<td>{name}</td><td>{box['draws']}</td>" in head
        assert escape(w["command"]) in head


def test_the_trim_noise_budget_is_named_a_steady_limit_outside_steady(field_comparison):
    # the drives' budget is a limit in steady rolling (the designs are tuned to it there); in a window
    # with a strip event the summary says so and marks a design above it as above the steady budget
    from vibctl.analysis.metrics import TRIM_NOISE_BUDGET_NM
    from vibctl.reports.comparison import summary_rows

    results, metrics, html = field_comparison
    assert "a limit in steady rolling" in html
    rows = summary_rows(results, metrics)[0]
    over = [r for r in rows if r["trim_hf_worst_Nm"] is not None and r["trim_hf_worst_Nm"] > TRIM_NOISE_BUDGET_NM]
    assert ("above the steady budget" in html) == bool(over)
    assert ", over budget" not in html
