"""Records: reading and checking measured files, and the simulator's records read by the same code."""
from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from vibctl.cli import main
from vibctl.records import Record, RecordError, RecordWarning, load, parse_map, simulated_record, write_record

ROOT = Path(__file__).resolve().parents[1]


def _csv(path: Path, columns: dict) -> Path:
    names = list(columns)
    rows = np.column_stack([np.asarray(columns[n], float) for n in names])
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        np.savetxt(fh, rows, delimiter=",", fmt="%.10g")
    return path


def _t(n=200, dt=1e-3):
    return np.arange(n) * dt


@pytest.fixture(scope="module")
def runs(mill_model):
    """A short ideal run (integrated in blocks) and a short field run with a dropout."""
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    sc = get_scenario("steady")
    ideal = simulate(mill_model, sc, make_controller("pi")[0], duration=0.2, seed=3)
    t0 = float(sc.times(1e-3, 0.2)[0])
    ctrl, est = make_controller("lqr-drive+ekf")
    field = simulate(mill_model, sc, ctrl, estimator=est, duration=0.2, seed=3, conditions="field",
                     faults=(f"dropout:F3.omega_M@{t0 + 0.05:.3f}+0.01",))
    return {"ideal": ideal, "field": field}


def test_import_records_does_not_import_casadi():
    code = ("import sys, vibctl.records; heavy = [m for m in ('casadi', 'pandas', 'pyarrow', 'matplotlib', 'dask', "
            "'scipy') if m in sys.modules]; print(','.join(heavy))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert proc.stdout.strip() == "", f"import vibctl.records imported {proc.stdout.strip()}"


def test_load_csv_record(tmp_path):
    t = _t()
    p = _csv(tmp_path / "r.csv", {"t": t, "F3.omega_M": 7 + 0 * t, "F3.motor_torque": 1.8e6 + t})
    r = load(p)
    assert isinstance(r, Record) and r.names == ("F3.omega_M", "F3.motor_torque")
    assert r.dt == pytest.approx(1e-3) and r.source == str(p) and r.map == ()
    np.testing.assert_array_equal(r["F3.motor_torque"], 1.8e6 + t)
    df = r.to_dataframe()
    assert list(df.columns) == ["t", "F3.omega_M", "F3.motor_torque"] and len(df) == t.size
    with pytest.raises(ValueError):
        r.t[0] = 1.0  # frozen
    with pytest.raises(KeyError, match="F3.shaft_torque"):
        r["F3.shaft_torque"]


def test_non_uniform_time_names_the_worst_gap(tmp_path):
    t = _t()
    t[120:] += 0.004  # a 5 ms step between rows 120 and 121
    t[50:] += 0.0005
    p = _csv(tmp_path / "gap.csv", {"t": t, "F3.omega_M": 0 * t})
    with pytest.raises(RecordError) as e:
        load(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and "'t'" in msg and "not uniform" in msg
    assert "0.005 s" in msg and "t=0.119" in msg and "rows 120-121" in msg and "2 step(s)" in msg


def test_time_not_increasing(tmp_path):
    t = _t()
    t[10] = t[9]
    with pytest.raises(RecordError, match=r"not increasing: row 11"):
        load(_csv(tmp_path / "rep.csv", {"t": t, "F3.omega_M": 0 * t}))


def test_no_time_column(tmp_path):
    with pytest.raises(RecordError, match=r"no time column 't'.*--map COLUMN=t"):
        load(_csv(tmp_path / "nt.csv", {"time": _t(), "F3.omega_M": _t()}))


def test_nan_runs_are_a_warning_naming_channel_start_and_length(tmp_path):
    t = _t()
    w = np.ones_like(t)
    w[30:42] = np.nan
    w[100] = np.nan
    p = _csv(tmp_path / "nan.csv", {"t": t, "F3.omega_M": w, "F3.motor_torque": t})
    with pytest.warns(RecordWarning) as rec:
        r = load(p)
    msg = str(rec[0].message)
    assert "F3.omega_M" in msg and "F3.motor_torque" not in msg
    assert "t=0.03 s (row 31) for 12 samples" in msg and "t=0.1 s (row 101) for 1 sample" in msg
    assert np.isnan(r["F3.omega_M"]).sum() == 13


def test_unit_1000x_off_the_preset_names_the_factor(tmp_path, mill_model):
    t = _t()
    p = _csv(tmp_path / "knm.csv", {"t": t, "F3.omega_M": 7.45 + 0 * t, "kNm_F3": 1.83e3 + 0 * t})
    with pytest.raises(RecordError) as e:
        load(p, {"kNm_F3": "F3.motor_torque"}, preset=mill_model)
    msg = str(e.value)
    assert str(p) in msg and "kNm_F3" in msg and "kN m?" in msg
    assert "F3.motor_torque is 1.8e3, 1000x below the preset's trim torque 1.8e6 N m" in msg
    assert "--map kNm_F3=F3.motor_torque*1000" in msg
    r = load(p, {"kNm_F3": "F3.motor_torque*1000"}, preset=mill_model)  # the suggested map passes
    assert r["F3.motor_torque"][0] == pytest.approx(1.83e6)


def test_speed_in_rpm_is_named(tmp_path, mill_model):
    t = _t()
    p = _csv(tmp_path / "rpm.csv", {"t": t, "n_F3": 71.2 + 0 * t})
    with pytest.raises(RecordError, match=r"rpm\? use --map n_F3=F3.omega_M\*0.10472"):
        load(p, ["n_F3=F3.omega_M"], preset=mill_model)


def test_channel_unknown_to_the_preset(tmp_path, mill_model):
    t = _t()
    with pytest.raises(RecordError, match=r"'F9.omega_M'.*no stand or gap F9"):
        load(_csv(tmp_path / "f9.csv", {"t": t, "F9.omega_M": t}), preset=mill_model)


def test_missing_required_channel(tmp_path):
    t = _t()
    p = _csv(tmp_path / "req.csv", {"t": t, "F3.omega_M": t})
    with pytest.raises(RecordError) as e:
        load(p, require=["F3.omega_M", "F3.shaft_torque"])
    msg = str(e.value)
    assert str(p) in msg and "no channel F3.shaft_torque (required)" in msg and "F3.omega_M" in msg


def test_column_map_with_scale(tmp_path):
    k = np.arange(100)
    p = _csv(tmp_path / "daq.csv", {"time_ms": k * 2.0, "Drehzahl_F3": 60 + 0 * k, "Status": 0 * k})
    with pytest.warns(RecordWarning, match="left out.*Status"):
        r = load(p, ["time_ms=t*1e-3", "Drehzahl_F3=F3.omega_M*0.10472"])
    assert r.names == ("F3.omega_M",) and r.dt == pytest.approx(2e-3)
    np.testing.assert_array_equal(r["F3.omega_M"], 60 * 0.10472)
    assert r.map == (("time_ms", "t", 1e-3), ("Drehzahl_F3", "F3.omega_M", 0.10472))
    assert parse_map({"a": ("F3.omega_M", 2)}) == (("a", "F3.omega_M", 2.0),)
    with pytest.raises(RecordError, match="not in the file"):
        load(p, ["Drehzahl_F4=F4.omega_M"])
    for bad, word in (("x", "COLUMN=NAME"), ("a=F3.omega_M*z", "not a number"), ("a=F3.omega_M*0", "not 0"),
                      ("a=omega", "not a vibctl signal name")):
        with pytest.raises(RecordError, match=word):
            parse_map([bad])


@pytest.mark.parametrize("content, word", [
    (b"t,F3.omega_M\n0,1\n0.001,\xff\xfe\n", "not a UTF-8 text file"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not a UTF-8"),
    (b"", "empty file"),
    (b"t,F3.omega_M\n0,1\n0.001,abc\n0.002,1\n", "column 'F3.omega_M' is not numeric (row 2: 'abc')"),
    (b"t,F3.omega_M\n0,1,2,3\n0.001,1\n", "not a CSV table"),
    (b"just some words\n", "no time column"),
])
def test_bad_csv_is_one_line(tmp_path, capsys, content, word):
    p = tmp_path / "bad.csv"
    p.write_bytes(content)
    with pytest.raises(RecordError, match=re.escape(word)) as e:
        load(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)
    assert main(["record", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and word.split("(")[0].strip() in err and "Traceback" not in err


def test_bad_parquet_and_suffix_are_one_line(tmp_path):
    p = tmp_path / "bad.parquet"
    p.write_bytes(b"PAR1 not really")
    with pytest.raises(RecordError, match="not a readable Parquet file"):
        load(p)
    with pytest.raises(RecordError, match="unknown record format"):
        load(tmp_path / "r.xlsx")
    with pytest.raises(RecordError, match="no such file"):
        load(tmp_path / "none.csv")


def test_simulated_record_holds_readings_gauges_and_commands(runs, mill_model):
    for name, res in runs.items():
        rec = simulated_record(res)
        n = res.t.size - 1  # the last sample is not read
        assert rec.t.size == n and rec.dt == pytest.approx(1e-3)
        for s in mill_model.stands:
            for ch in (f"{s}.omega_M", f"{s}.motor_torque", f"{s}.shaft_torque", f"{s}.torque_trim", f"{s}.speed_trim"):
                assert ch in rec.signals, (name, ch)
        assert "F2-F3.tension" in rec.signals and "F2-F3.looper_torque" in rec.signals
        assert ("F3.automation_torque" in rec.signals) == (name == "field")
        assert np.all(np.isfinite(rec["F3.motor_torque"])) and np.all(np.isfinite(rec["F3.shaft_torque"]))
        np.testing.assert_array_equal(rec["F3.torque_trim"], res["F3.torque_trim"][:n])
        noise = rec["F3.shaft_torque"] - res["F3.shaft_torque"][:n]  # the gauge: shaft torque + its noise
        assert 0.3 * res.sensors.gauge_noise < np.std(noise) < 3 * res.sensors.gauge_noise
    nan = np.isnan(simulated_record(runs["field"])["F3.omega_M"])
    assert nan.sum() == 10  # the dropout, as the estimator got it


def test_readings_are_delayed_as_the_drive_delivers_them(mill_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    quiet = {"omega_noise": 0, "torque_noise": 0, "tension_noise": 0, "angle_noise": 0, "encoder_counts": 0,
             "gauge_noise": 0}
    ctrl, est = make_controller("lqr-drive+ekf")
    res = simulate(mill_model, get_scenario("steady"), ctrl, estimator=est, duration=0.05, conditions="field",
                   sensors=quiet)
    rec = simulated_record(res)
    n = rec.t.size
    np.testing.assert_array_equal(rec["F3.motor_torque"][1:], res["F3.motor_torque"][:n - 1])  # one sample old
    np.testing.assert_array_equal(rec["F3.shaft_torque"], res["F3.shaft_torque"][:n])  # the gauge: undelayed


def test_gauge_has_its_own_random_stream(mill_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    out = []
    for g in (0.0, 5e4):
        r = simulate(mill_model, get_scenario("steady"), make_controller("pi")[0], duration=0.05, seed=1,
                     sensors={"gauge_noise": g})
        out.append(r.readings)
    for k in out[0]:
        if not k.endswith("shaft_torque"):
            np.testing.assert_array_equal(out[0][k], out[1][k])
    assert not np.array_equal(out[0]["F3.shaft_torque"], out[1]["F3.shaft_torque"])


def test_gauge_noise_is_checked():
    from vibctl.loop.sensors import SensorModel
    from vibctl.plant.params import ParameterError

    with pytest.raises(ParameterError, match="gauge_noise"):
        SensorModel(gauge_noise=-1.0)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_of_a_simulated_record(runs, tmp_path, suffix):
    rec = simulated_record(runs["field"])
    path = write_record(tmp_path / f"rec{suffix}", rec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordWarning)  # the dropout's NaN run
        back = load(path, require=rec.names)
    assert back.names == rec.names and back.t.size == rec.t.size
    assert back.dt == pytest.approx(rec.dt, rel=1e-9)
    if suffix == ".parquet":  # bit-exact
        np.testing.assert_array_equal(back.t, rec.t)
        for k in rec.names:
            np.testing.assert_array_equal(back[k], rec[k])
        assert back.meta["vibctl.controller"] == "lqr-drive+ekf"
    else:  # exact within the printed precision
        printed = np.vectorize(lambda v: float(f"{v:.10g}"))
        np.testing.assert_array_equal(back.t, printed(rec.t))
        for k in rec.names:
            np.testing.assert_array_equal(back[k], printed(rec[k]))


def test_cli_simulate_record_and_map(tmp_path, capsys, mill_model):
    rec = tmp_path / "daq.csv"
    args = ["simulate", "--preset", "csp-f2-f4", "--scenario", "steady", "--controller", "pi", "--duration", "0.1",
            "--no-plots", "--out", str(tmp_path / "run"), "--record", str(rec)]
    assert main(args) == 0
    capsys.readouterr()
    assert rec.is_file() and (tmp_path / "run" / "metrics.json").is_file()
    assert main(["record", str(rec), "--preset", "csp-f2-f4", "--require", "F3.shaft_torque,F3.omega_M"]) == 0
    out = capsys.readouterr().out
    assert "100 samples at dt=0.001 s" in out and "F3.shaft_torque" in out
    # a user's column names and units: rpm and kN m, mapped back
    import pandas as pd

    df = pd.read_csv(rec).rename(columns={"F3.omega_M": "Drehzahl_F3", "F3.motor_torque": "M_F3"})
    df["Drehzahl_F3"] *= 60 / (2 * np.pi)
    df["M_F3"] /= 1000
    user = tmp_path / "user.csv"
    df.to_csv(user, index=False)
    assert main(["record", str(user), "--preset", "csp-f2-f4", "--map", "Drehzahl_F3=F3.omega_M"]) == 2
    assert "rpm? use --map Drehzahl_F3=F3.omega_M*0.10472" in capsys.readouterr().err
    assert main(["record", str(user), "--preset", "csp-f2-f4", "--map", "Drehzahl_F3=F3.omega_M*0.104719755",
                 "--map", "M_F3=F3.motor_torque", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1000x below" in err and "--map M_F3=F3.motor_torque*1000" in err
    assert main(["record", str(user), "--preset", "csp-f2-f4", "--map", "Drehzahl_F3=F3.omega_M*0.104719755",
                 "--map", "M_F3=F3.motor_torque*1000", "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert "F3.omega_M" in doc["channels"] and ["M_F3", "F3.motor_torque", 1000.0] in doc["map"]


def test_cli_record_bad_suffix_before_any_work(tmp_path, capsys):
    args = ["simulate", "--preset", "csp-f2-f4", "--scenario", "steady", "--out", str(tmp_path / "run"),
            "--record", str(tmp_path / "daq.xlsx")]
    assert main(args) == 2
    assert "--record" in capsys.readouterr().err and not (tmp_path / "run").exists()
    args[-1] = str(tmp_path / "no" / "daq.csv")
    assert main(args) == 2
    assert "no folder" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_readings_of_a_run_in_blocks_are_those_of_the_sample_loop(mill_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    runs = []
    for blocks in (True, False):
        ctrl = make_controller("pi")[0]
        if not blocks:
            ctrl.zero_input = False  # the same zero command, computed per sample
        runs.append(simulate(mill_model, get_scenario("steady"), ctrl, duration=0.05, seed=2,
                             sensors={"encoder_counts": 0}))
    assert runs[0].step_times_s.size == 0 and runs[1].step_times_s.size == 50  # blocks, then the sample loop
    for k, v in runs[0].readings.items():
        np.testing.assert_allclose(v, runs[1].readings[k], rtol=1e-9, atol=1e-9, err_msg=k)


def test_semicolon_csv_with_decimal_commas_and_parquet_timestamps(tmp_path):
    p = tmp_path / "de.csv"
    p.write_text("# Messung F3\nZeit;Drehzahl_F3\n0,000;600,5\n0,001;601,0\n0,002;600,0\n", encoding="utf-8")
    r = load(p, ["Zeit=t", "Drehzahl_F3=F3.omega_M*0.10472"])
    np.testing.assert_allclose(r["F3.omega_M"], np.array([600.5, 601.0, 600.0]) * 0.10472)
    assert r.dt == pytest.approx(1e-3)
    import pandas as pd

    stamps = pd.Timestamp("2026-12-24 10:00") + pd.to_timedelta(np.arange(50) * 2, unit="ms")
    q = tmp_path / "ts.parquet"
    pd.DataFrame({"t": stamps, "F3.omega_M": np.ones(50)}).to_parquet(q)
    r = load(q)
    assert r.t[0] == 0.0 and r.dt == pytest.approx(2e-3)


def test_an_idle_stand_is_no_unit_error(tmp_path, mill_model):
    t = _t()
    p = _csv(tmp_path / "idle.csv", {"t": t, "F3.motor_torque": 3e4 + 0 * t, "F3.omega_M": 7.4 + 0 * t})
    assert load(p, preset=mill_model)["F3.motor_torque"][0] == 3e4  # 1.6 % of the trim torque
    q = _csv(tmp_path / "mnm.csv", {"t": t, "F3.shaft_torque": 1.76 + 0 * t})
    with pytest.raises(RecordError, match=r"1000000x below .*MN m\? use --map F3.shaft_torque=F3.shaft_torque\*1e6"):
        load(q, preset=mill_model)


def test_cli_record_warns_of_nan_runs_in_one_line_each(tmp_path, capsys):
    t = _t()
    w = np.ones_like(t)
    w[5:8] = np.nan
    p = _csv(tmp_path / "nan.csv", {"t": t, "F3.omega_M": w, "Status": 0 * t})
    assert main(["record", str(p), "--json"]) == 0
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 2 and all(n.startswith("vibctl: warning: ") for n in lines)
    assert "Status" in lines[0] and "F3.omega_M at t=0.005 s (row 6) for 3 samples" in lines[1]
    assert '"samples": 200' in cap.out
