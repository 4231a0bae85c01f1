"""Bad input fails cleanly: one line naming the culprit and its valid type or range (CLI: status 2).

Files that are not UTF-8 or nested absurdly deep, scenario fields of the wrong type, settings and
parameters out of range, a broken ``VIBCTL_CACHE``, a ``--scheduler`` that is no Dask scheduler
and studies too large to build.  The servers here listen on 127.0.0.1 only, for a few seconds.
"""
from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest

from cli_errors import cli_error, command_error
from vibctl.cli import main
from vibctl.plant.params import ParameterError, StandParams
from vibctl.plant.presets import load_preset, preset_document

ROOT = Path(__file__).resolve().parents[1]


def _scenario(tmp_path, name, **fields):
    p = tmp_path / f"{name}.json"
    p.write_text(json.dumps({"t_start": 0.0, "duration": 1.0, **fields}))
    return p


# ----------------------------------------------------------------------------------------------
# 1. preset and scenario files
# ----------------------------------------------------------------------------------------------

@pytest.fixture()
def latin1_preset(tmp_path):
    d = preset_document("csp-f3")
    d["notes"] = {**d.get("notes", {}), "F3.K": "measured by Müller"}
    p = tmp_path / "latin1.json"
    p.write_bytes(json.dumps(d, ensure_ascii=False).encode("latin-1"))
    return p


def test_binary_preset_file_is_one_line(capsys, tmp_path):
    p = tmp_path / "image.json"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(ParameterError, match=r"preset file .*image\.json: not UTF-8"):
        load_preset(p)
    assert "not UTF-8" in cli_error(capsys, "preset", "show", p)


def test_latin1_preset_names_file_and_line(capsys, latin1_preset):
    err = cli_error(capsys, "preset", "show", latin1_preset, "--json")
    assert "latin1.json" in err and "not UTF-8" in err and "0xfc" in err and "UTF-8" in err
    err = cli_error(capsys, "linearize", "--preset", latin1_preset)
    assert "preset file" in err and "not UTF-8" in err


def test_latin1_preset_through_the_command(latin1_preset):
    err = command_error("preset", "show", latin1_preset)
    assert "latin1.json" in err and "not UTF-8" in err


def test_latin1_scenario_file(capsys, tmp_path):
    p = tmp_path / "mine.json"
    p.write_bytes('{"description": "Stoß", "t_start": 0, "duration": 1}'.encode("latin-1"))
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--scenario", p, "--out", tmp_path / "o")
    assert "scenario file" in err and "mine.json" in err and "not UTF-8" in err


@pytest.mark.parametrize("suffix, depth", [(".json", 50_000), (".json", 100_000), (".toml", 50_000),
                                           (".toml", 100_000)])
def test_deeply_nested_documents(capsys, tmp_path, suffix, depth):
    p = tmp_path / f"deep{suffix}"
    body = "[" * depth + "]" * depth
    p.write_text(body if suffix == ".json" else f"a = {body}\n")
    err = cli_error(capsys, "preset", "show", p)
    assert "nested too deeply" in err and p.name in err
    err = cli_error(capsys, "simulate", "--preset", "csp-f3", "--scenario", p, "--out", tmp_path / "o")
    assert "scenario file" in err and "nested too deeply" in err


def test_deep_objects_in_json(tmp_path):
    p = tmp_path / "deep.json"
    p.write_text('{"a":' * 60_000 + "1" + "}" * 60_000)
    with pytest.raises(ParameterError, match="nested too deeply"):
        load_preset(p)


@pytest.mark.parametrize("fields, words", [
    ({"event_s": "x"}, ("event_s='x'", "time in s")),
    ({"excitation": "1"}, ("excitation='1'", "[0, 1]")),
    ({"one_stand": "yes"}, ("one_stand='yes'", "true or false")),
    ({"setup_torque": 1}, ("setup_torque=1", "true or false")),
    ({"events": [{"kind": "speed_change", "t": 0.5, "size": "0.1"}]}, ("events[0]", "size='0.1'", "[-0.5, 0.5]")),
    ({"events": [{"kind": "load_step", "t": 0.5, "size": "0.1"}]}, ("size='0.1'", "[-0.9, 2]")),
    ({"events": [{"kind": "speed_change", "t": 0.5, "size": 0.1, "ramp_s": "0.2"}]},
     ("events[0]", "ramp_s='0.2'", "[0, 60] s")),
])
def test_scenario_fields_of_the_wrong_type(capsys, tmp_path, fields, words):
    p = _scenario(tmp_path, "typed", **fields)
    err = cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--scenario", p, "--out", tmp_path / "o")
    assert "scenario file" in err and "typed.json" in err, err
    for w in words:
        assert w in err, err
    assert "one-stand study" not in err


def test_scenario_type_error_through_the_command(tmp_path):
    p = _scenario(tmp_path, "typed", event_s="x")
    err = command_error("simulate", "--preset", "csp-f3", "--scenario", p, "--out", tmp_path / "o")
    assert "event_s='x'" in err


def test_preset_number_given_as_text_names_range(tmp_path):
    d = preset_document("csp-f3")
    d["stands"][0]["K"] = "1.1e7"
    p = tmp_path / "text.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ParameterError, match=r"text\.json: stands\[0\] \(F3\)\.K='1\.1e7' must be a number in \[1, "):
        load_preset(p)


@pytest.mark.parametrize("name", ["F.3", "F-3", "F3 ", "3F", "pivot", ""])
def test_stand_names_that_break_the_naming(capsys, tmp_path, name):
    d = json.loads(json.dumps(preset_document("csp-f2-f4")))
    d["stands"][1]["name"] = name
    d["gaps"][0]["downstream"] = d["gaps"][1]["upstream"] = name
    p = tmp_path / "names.json"
    p.write_text(json.dumps(d))
    err = cli_error(capsys, "preset", "show", p)
    assert "stand" in err and "gap" not in err.split(":")[-1], err
    if name:
        assert "letter followed by letters, digits or _" in err
    assert StandParams("F_3b").name == "F_3b"


# ----------------------------------------------------------------------------------------------
# 3. API misuse
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("overrides", [["F3.K=1e7"], "F3.K=1e7", ("F3.K", 1e7)])
def test_load_preset_overrides_must_be_a_mapping(overrides):
    with pytest.raises(TypeError, match=r"overrides must be a mapping .*parse_overrides"):
        load_preset("csp-f3", overrides)


@pytest.mark.parametrize("dt, exc", [("x", TypeError), (None, TypeError), (True, TypeError),
                                     (float("nan"), ParameterError), (0.2, ParameterError)])
def test_assert_damping_names_dt(dt, exc):
    from vibctl.testing import assert_damping

    with pytest.raises(exc, match="dt="):
        assert_damping("csp-f3", "lqr-drive", 0.1, dt=dt)


# ----------------------------------------------------------------------------------------------
# 4. messages that name the right thing
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["nan", "inf", "abc", "", "-1"])
def test_lqr_q_named_with_its_range(capsys, value):
    err = cli_error(capsys, "linearize", "--preset", "csp-f3", "--controller", f"lqr-drive:q={value}")
    assert "q=" in err and "(0, inf)" in err and "ufunc" not in err


def test_lqr_q_through_the_command():
    err = command_error("linearize", "--preset", "csp-f3", "--controller", "lqr-drive:q=nan")
    assert "q='nan'" in err and "(0, inf)" in err


@pytest.mark.parametrize("setting, words", [
    ("limits.torque_limit=-5", ("limits.torque_limit=-5", "(0, inf) N m")),
    ("limits.torque_limit=0", ("limits.torque_limit=0", "(0, inf) N m")),
    ("limits.speed_trim_limit=x", ("limits.speed_trim_limit='x'", "(0, 0.2]")),
    ("input_integral_s=abc", ("input_integral_s='abc'", "(0, inf) s or none")),
])
def test_lqr_limits_refused(capsys, setting, words):
    err = cli_error(capsys, "linearize", "--preset", "csp-f3", "--controller", f"lqr-drive:{setting}")
    for w in words:
        assert w in err, err


def test_positive_torque_limit_still_accepted():
    from vibctl.registry import make_controller

    c, _ = make_controller("lqr-drive:limits.torque_limit=1e5")
    assert c.limits == {"torque_limit": 1e5}


def test_torque_limit_below_trim_names_both_torques(capsys):
    err = cli_error(capsys, "linearize", "--preset", "csp-f3", "--set", "F3.T_M_max=1e6")
    assert "F3.T_M_max=1e+06 N m" in err and "1.73e+06 N m" in err and "check speeds" not in err


def test_torque_limit_just_above_trim_is_fine(f3_model):
    from vibctl.plant.model import build_model
    from vibctl.plant.trim import trim

    tr = trim(build_model(load_preset("csp-f3", {"F3.T_M_max": 1.74e6})))
    assert tr.output("F3.motor_torque") == pytest.approx(trim(f3_model).output("F3.motor_torque"), rel=1e-9)
    assert tr.output("F3.omega_L") > 0


@pytest.mark.parametrize("name, value", [("F3.J_M", 0.001), ("F3.J_L", 0.001), ("F3.dT_M_max", 1.0)])
def test_in_range_drive_values_trim(f3_model, name, value):
    from vibctl.plant.model import build_model
    from vibctl.plant.trim import trim

    ref = trim(f3_model)
    tr = trim(build_model(load_preset("csp-f3", {name: value})))
    for out in ("F3.motor_torque", "F3.shaft_torque", "F3.omega_L"):
        assert tr.output(out) == pytest.approx(ref.output(out), rel=1e-6), out


@pytest.mark.parametrize("value, words", [("", ("VIBCTL_CACHE", "empty")),
                                          ("FILE", ("VIBCTL_CACHE=", "is not a folder")),
                                          ("FILE/sub", ("VIBCTL_CACHE=", "cannot be created"))])
def test_vibctl_cache_named(monkeypatch, tmp_path, value, words):
    from vibctl.native import build

    f = tmp_path / "a_file"
    f.write_text("")
    monkeypatch.setenv("VIBCTL_CACHE", value.replace("FILE", str(f)))
    with pytest.raises(ParameterError) as e:
        build.cache_dir()
    for w in words:
        assert w in str(e.value)
    assert "writable folder" in str(e.value)


def test_vibctl_cache_read_only(monkeypatch, tmp_path):
    from vibctl.native import build

    monkeypatch.setenv("VIBCTL_CACHE", str(tmp_path))
    monkeypatch.setattr(build.os, "access", lambda *a, **k: False)  # root may write anywhere
    with pytest.raises(ParameterError, match="VIBCTL_CACHE=.* is not writable"):
        build.cache_dir()


def test_vibctl_cache_relative_is_made_absolute(monkeypatch, tmp_path):
    from vibctl.native import build

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("VIBCTL_CACHE", "rel")
    assert build.cache_dir() == (tmp_path / "rel").resolve()


def test_vibctl_cache_through_the_command(tmp_path):
    import os

    f = tmp_path / "a_file"
    f.write_text("")
    for value, word in (("", "empty"), (str(f), "is not a folder")):
        env = {**os.environ, "VIBCTL_CACHE": value}
        err = command_error("simulate", "--preset", "csp-f3", "--scenario", "steady", "--controller", "lqr-drive",
                             "--duration", "0.2", "--no-plots", "--out", tmp_path / "o", env=env)
        assert "VIBCTL_CACHE" in err and word in err
    assert not list(ROOT.glob("*.so"))


# ----------------------------------------------------------------------------------------------
# 5. sweeps: schedulers that are none, studies too large
# ----------------------------------------------------------------------------------------------

class _Server:
    """A TCP server on 127.0.0.1 that answers every connection with ``reply`` (None: silence)."""

    def __init__(self, reply: bytes | None):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.reply, self.stop, self.conns = reply, threading.Event(), []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self.stop.is_set():
            try:
                c, _ = self.sock.accept()
            except OSError:
                continue
            self.conns.append(c)
            if self.reply is not None:
                try:
                    c.sendall(self.reply)
                except OSError:
                    pass

    def close(self):
        self.stop.set()
        self.thread.join(5)
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.fixture()
def short_handshake(monkeypatch):
    from vibctl.studies import runner

    monkeypatch.setattr(runner, "HANDSHAKE_TIMEOUT_S", 2.0)


_SWEEP = ("sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi")


@pytest.mark.parametrize("reply, word", [
    (b"\xff" * 64, "not a Dask scheduler"),
    (b"HTTP/1.0 400 Bad Request\r\nContent-Length: 0\r\n\r\n", "not a Dask scheduler"),
    (None, "no Dask scheduler answered within 2 s"),
])
def test_scheduler_that_is_not_dask(capsys, tmp_path, short_handshake, reply, word):
    srv = _Server(reply)
    try:
        t0 = time.monotonic()
        err = cli_error(capsys, *_SWEEP, "--scheduler", f"tcp://127.0.0.1:{srv.port}", "--out", tmp_path / "o")
        assert time.monotonic() - t0 < 30
    finally:
        srv.close()
    assert word in err and f"127.0.0.1:{srv.port}" in err
    assert not list((tmp_path / "o").glob("cases/*.json"))


def test_http_server_as_scheduler(capsys, tmp_path, short_handshake):
    import http.server

    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):  # the test's stderr is the command's
            pass

    srv = http.server.HTTPServer(("127.0.0.1", 0), Quiet)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        err = cli_error(capsys, *_SWEEP, "--scheduler", f"tcp://127.0.0.1:{srv.server_address[1]}",
                         "--out", tmp_path / "o")
    finally:
        srv.shutdown()
        srv.server_close()
    assert "Dask scheduler" in err


def test_garbage_scheduler_through_the_command(tmp_path):
    srv = _Server(b"\xff" * 64)
    try:
        err = command_error(*_SWEEP, "--scheduler", f"tcp://127.0.0.1:{srv.port}", "--out", tmp_path / "o",
                             timeout=60)
    finally:
        srv.close()
    assert "not a Dask scheduler" in err


@pytest.mark.parametrize("extra, words", [
    (["--vary", "F3.K=0.9:1.1:1000000"], ("N=1000000", "N <= 100000")),
    (["--draw", "F3.K=normal:1:0.05", "--draws", "100000000"], ("100000000 cases", "at most 100000")),
    (["--vary", "F3.K=0.9:1.1:1000", "--vary", "F3.J_L=0.9:1.1:1000"], ("1000000 cases", "at most 100000")),
])
def test_study_size_capped_before_building(capsys, tmp_path, extra, words):
    t0 = time.monotonic()
    err = cli_error(capsys, *_SWEEP, *extra, "--out", tmp_path / "o")
    assert time.monotonic() - t0 < 20
    for w in words:
        assert w in err, err


def test_study_size_cap_through_the_command(tmp_path):
    err = command_error(*_SWEEP, "--draw", "F3.K=normal:1:0.05", "--draws", "100000000", "--out", tmp_path / "o")
    assert "at most 100000" in err


# ----------------------------------------------------------------------------------------------
# 2. sample times the designs do not support
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("controller, limit", [
    ("nmpc-drive", "nmpc-drive supports dt in [1e-4, 0.005] s"),
    ("nmpc-tension", "nmpc-tension supports dt in [1e-4, 0.005] s"),
    ("lqr-drive", "lqr-drive supports dt in [1e-4, 0.01] s"),
    ("lqr-tension", "lqr-tension supports dt in [1e-4, 0.01] s"),
    ("lqr-combined:q=2", "lqr-combined supports dt in [1e-4, 0.01] s"),
])
def test_design_names_its_dt_range(capsys, tmp_path, controller, limit):
    err = cli_error(capsys, "simulate", "--preset", "csp-f2-f4", "--scenario", "impact", "--controller", controller,
                     "--dt", "0.05", "--out", tmp_path / "o", "--no-plots")
    assert limit in err and "dt=0.05 s" in err
    assert "LinAlgError" not in err and "shaft_torque_hp_hz" not in err and "input_filter_hz" not in err


def test_ekf_names_its_dt_range(tmp_path, f3_model):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    c, est = make_controller("lqr-drive+ekf")
    with pytest.raises(ParameterError, match=r"EKF of a \+ekf controller supports dt in \[1e-4, 0.005\] s"):
        simulate(f3_model, get_scenario("impact"), c, estimator=est, dt=0.0075, duration=0.3)


def test_dt_range_through_the_command(tmp_path):
    err = command_error("simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "nmpc-drive",
                         "--dt", "0.05", "--no-plots", "--out", tmp_path / "o")
    assert "nmpc-drive supports dt in [1e-4, 0.005] s" in err


def test_supported_dt_still_runs(capsys, tmp_path):
    rc = main(["simulate", "--preset", "csp-f3", "--scenario", "impact", "--controller", "lqr-drive", "--dt", "0.01",
               "--duration", "0.6", "--no-plots", "--out", str(tmp_path / "o")])
    assert rc == 0, capsys.readouterr().err


def test_lqr_design_names_dt_with_the_filter():
    from vibctl.controllers.lqr_design import design_drive
    from vibctl.plant.model import build_model
    from vibctl.plant.trim import trim

    m = build_model(load_preset("csp-f3"))
    with pytest.raises(ParameterError, match=r"shaft_torque_hp_hz=3.0 out of range at dt=0.05 s"):
        design_drive(m, trim(m), dt=0.05, shaft_torque_hp_hz=3.0)


@pytest.mark.parametrize("controllers, limit", [("pi,nmpc-drive", "controller nmpc-drive supports dt in [1e-4, 0.005] s"),
                                                ("lqr-drive+ekf", "controller lqr-drive+ekf supports dt in [1e-4, 0.005] s"),
                                                ("lqr-drive", "controller lqr-drive supports dt in [1e-4, 0.01] s")])
def test_sweep_checks_dt_before_any_case(capsys, tmp_path, controllers, limit):
    err = cli_error(capsys, "sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", controllers,
                     "--dt", "0.02", "--out", tmp_path / "o")
    assert limit in err
    assert not list((tmp_path / "o").glob("cases/*.json"))


@pytest.mark.parametrize("fields, words", [
    ({"events": 5}, ("events=5", "must be a list")),
    ({"duration": "2"}, ("duration='2'", "(0, 600]")),
    ({"description": 5}, ("description=5", "string")),
])
def test_more_scenario_fields(tmp_path, fields, words):
    from vibctl.loop.scenarios import load_scenario

    with pytest.raises(ParameterError) as e:
        load_scenario(_scenario(tmp_path, "more", **fields))
    for w in words:
        assert w in str(e.value)
