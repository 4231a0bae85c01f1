"""The uncertainty-box study (benchmarks/box_study.py): its specification, and a drawn case rerun from
its listed command.  The full study (>= 500 draws, every +ekf design) is the slow benchmark itself."""
from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest

from vibctl.cli import main
from vibctl.plant.params import ParameterError
from vibctl.studies.sweep import build_cases, case_command, parse_draw, run_case

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import box_study  # noqa: E402

DUR = 1.3  # s: tail-out run from 3.78 s, the tail leaves F2 at 4.78 s, 0.3 s after it (about 5 cycles at 17 Hz)


def test_box_spec_parses_into_drawn_cases():
    cases = build_cases(box_study.box_spec(3, designs=("lqr-drive+ekf",), duration=DUR))
    assert len(cases) == 6 and {c.controller for c in cases} == {"pi", "lqr-drive+ekf"}
    names = [n for n, _ in cases[0].factors]
    assert names == list(box_study.BOX)
    for c in cases:
        f = dict(c.factors)
        ov = dict(c.plant_overrides)
        sens = dict(c.sensors)
        # every draw inside its box (the draws' own bounds: uniform / log-uniform between LO and HI)
        for n, (spec, _) in box_study.BOX.items():
            _, lo, hi = spec.split(":")
            assert float(lo) <= f[n] <= float(hi), n
        # the gain error is a sensor setting of the case, the drawn value itself
        assert sens["torque_gain_error"] == f["sensor.torque_gain_error"]
        # a bare tau_T multiplies every stand's current-loop time constant by the same factor
        assert ov["F2.tau_T"] == ov["F3.tau_T"] == ov["F4.tau_T"]
        assert {"F2-F3.E_s", "F3-F4.E_s", "F3.K", "F3.J_L", "F3.C", "F3.mu_b"} <= set(ov)
        assert f"--sensor torque_gain_error={sens['torque_gain_error']!r}" in case_command(c)
    # pi and the design of one draw share the plant
    assert cases[0].plant_key == cases[1].plant_key and cases[0].plant_key != cases[2].plant_key


@pytest.mark.parametrize("text, words", [
    ("sensor.torque_gain=uniform:-0.05:0.05", "unknown sensor field"),
    ("F3.C=loguniform:0:2", "must be > 0"),
    ("F3.C=loguniform:2:0.5", "must be < HI"),
    ("F3.C=lognormal:1:2", "unknown distribution"),
])
def test_bad_draws_are_one_line(text, words):
    with pytest.raises(ParameterError, match=words) as e:
        parse_draw(text)
    assert "\n" not in str(e.value)


def test_a_gain_error_outside_the_sensor_range_is_refused_before_any_case():
    from vibctl.studies.sweep import StudySpec

    spec = StudySpec("csp-f2-f4", "tail-out", ["pi"], draws=[parse_draw("sensor.torque_gain_error=uniform:0.1:0.3")],
                     n_draws=4, conditions="field", seed=1)
    with pytest.raises(ParameterError, match=r"torque_gain_error.*\[-0.2, 0.2\]"):
        build_cases(spec)


def test_drawn_case_reruns_from_its_command(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VIBCTL_NO_CODEGEN", "1")  # interpreted: no compilation per drawn plant; same numbers
    cases = build_cases(box_study.box_spec(1, designs=("lqr-drive+ekf",), duration=DUR, seed=3))
    rows = {c.controller: run_case(c) for c in cases}
    assert {r["status"] for r in rows.values()} <= {"ok", "roll_reversed", "strip_slack", "tension_out_of_band",
                                                   "speed_off", "torque_saturated"}, rows
    col = "after.F3.shaft_torque_osc_rms_Nm"
    ratio = rows["lqr-drive+ekf"][col] / rows["pi"][col]
    rerun = {}
    for c in cases:
        cmd = case_command(c)
        assert "--sensor torque_gain_error=" in cmd and "--plant-set F3.mu_b=" in cmd
        argv = shlex.split(cmd)[1:-2] + ["--out", str(tmp_path / c.controller), "--no-plots", "--json"]
        assert main(argv) == 0
        m = json.loads(capsys.readouterr().out)
        rerun[c.controller] = (m["status"], m["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"])
    # the same inputs (floats written to read back exactly) and the same seeded noise: the same run,
    # up to the summation order of the metric (1e-9 relative leaves room for nothing else)
    for c, r in rows.items():
        assert rerun[c][0] == r["status"]
    assert rerun["lqr-drive+ekf"][1] / rerun["pi"][1] == pytest.approx(ratio, rel=1e-9)


def _fake_study(rows):
    import pandas as pd
    from types import SimpleNamespace

    df = pd.DataFrame([{**{n: 1.0 for n in box_study.BOX}, **r} for r in rows])
    return SimpleNamespace(table=df, summary={})


def test_package_summary_names_the_worst_draw_and_its_command():
    # three draws of one design: a failed run ranks first even with a smaller ratio
    res = _fake_study([
        {"controller": "pi", "ratio": 1.0, "status": "ok", "command": "vibctl simulate pi"},
        {"controller": "lqr-drive+ekf", "ratio": 0.2, "status": "ok", "command": "cmd-a"},
        {"controller": "lqr-drive+ekf", "ratio": 0.7, "status": "ok", "command": "cmd-b"},
        {"controller": "lqr-drive+ekf", "ratio": 0.4, "status": "roll_reversed", "command": "cmd-c"},
    ])
    doc = box_study.package_summary(box_study.summarize(res), 3, 5, "abc1234", "2026-12-24")
    d = doc["designs"]["lqr-drive+ekf"]
    assert set(doc["designs"]) == {"lqr-drive+ekf"}  # pi is the reference, not a row
    assert d["draws"] == 3 and d["ok_share"] == pytest.approx(2 / 3, rel=1e-12)
    assert d["ratio_worst"] == 0.7 and d["failed_draws"] == 2  # 0.7 > 0.5 and the roll_reversed run
    assert d["worst"] == {"status": "roll_reversed", "ratio": 0.4, "command": "cmd-c"}
    assert (doc["draws"], doc["seed"], doc["commit"], doc["date"]) == (3, 5, "abc1234", "2026-12-24")
    assert "--draws 3 --seed 5" in doc["command"]


def test_packaged_box_summary_covers_every_ekf_design():
    from vibctl.reports.comparison import box_results, box_table_html

    box = box_results()
    assert box is not None and box["preset"] == box_study.PRESET and box["draws"] >= 1
    assert set(box["designs"]) == set(box_study.DESIGNS)
    for d, v in box["designs"].items():
        assert 0.0 <= v["ok_share"] <= 1.0 and v["draws"] == box["draws"], d
        assert v["worst"]["command"].startswith("vibctl simulate --preset csp-f2-f4"), d
    text = box_table_html(["pi", "lqr-drive+ekf", "lqr-drive"], "csp-f2-f4")
    v = box["designs"]["lqr-drive+ekf"]
    assert f"<td>{100 * v['ok_share']:.1f} %</td>" in text and "Not in the box study: lqr-drive." in text
    assert box_table_html(["pi"], "csp-f3") == ""  # another mill: not its box


def test_merged_package_summary_replaces_only_the_rerun_designs():
    def summary(commit, designs, draws=500):
        return {"preset": "csp-f2-f4", "scenario": "tail-out", "conditions": "field", "pass_ratio": 0.5,
                "draws": draws, "seed": 0, "commit": commit, "date": "d-" + commit, "command": "cmd-" + commit,
                "designs": {d: {"draws": draws, "ratio_worst": r} for d, r in designs.items()}}

    old = summary("a", {"lqr-drive+ekf": 0.48, "lqr-combined+ekf": 0.55})
    m = box_study.merge_package_summary(old, summary("b", {"lqr-combined+ekf": 0.47}))
    assert m["designs"]["lqr-drive+ekf"]["ratio_worst"] == 0.48 and m["designs"]["lqr-drive+ekf"]["commit"] == "a"
    assert m["designs"]["lqr-combined+ekf"] == {"draws": 500, "ratio_worst": 0.47, "commit": "b", "date": "d-b",
                                                "command": "cmd-b"}
    # another box (here: another number of draws) is not merged into: the new summary alone
    other = summary("c", {"nmpc-drive+ekf": 0.3}, draws=40)
    assert box_study.merge_package_summary(old, other) is other
