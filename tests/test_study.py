"""Robustness studies on Dask (docs/studies.md): specs, case store, engine, report.

Sweeps here are tiny (one-stand preset, 0.8 s impact runs, 2 workers) and run the case
functions interpreted (``codegen=False``): a distinct plant then costs no C compilation.
"""
from __future__ import annotations

import json
import re
import shlex
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vibctl.cli import main
from vibctl.plant.params import ParameterError
from vibctl.studies.sweep import StudySpec, build_cases, parse_draw, parse_vary, run_case, run_study

# timing ratios / clusters of worker processes: run alone, after the parallel part of `make test`
pytestmark = pytest.mark.serial

DUR = 0.8  # s: impact at 0.5 s, 0.3 s of free decay after it (about 5 cycles at 17 Hz)


def _cli_error(capsys, *argv):
    rc = main(list(argv))
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("extra, needle", [
    (["--vary", "F3.nope=0.9:1.1:3"], "nope"),
    (["--vary", "F9.K=0.9:1.1:3"], "F9"),
    (["--vary", "F3.K=0.9:1.1:0"], "empty grid"),
    (["--vary", "F3.K=0.9:1.1"], "LO:HI:N"),
    (["--draw", "F3.K=gamma:1:2", "--draws", "3"], "unknown distribution"),
    (["--draw", "F3.K=normal:1:0.05", "--draws", "0"], "--draws"),
    (["--vary", "F3.K=0.5:-1:3"], "out of range"),  # a negative stiffness, caught before any case runs
    (["--vary", "F3.K=0.9:1.1:2", "--baseline", "lqr-drive"], "baseline"),
    (["--scheduler", "not-an-address"], "tcp://HOST:PORT"),
    (["--fault", "spike:F3.omega_M@9.0=1000"], "outside the run"),
    (["--sensor", "nope=1"], "nope"),
    (["--controllers", "pi,bogus"], "bogus"),
])
def test_bad_specs_one_line_exit_2(capsys, tmp_path, extra, needle):
    argv = ["sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi", "--out", str(tmp_path / "o")]
    if "--controllers" in extra:
        argv[argv.index("--controllers") + 1] = extra[extra.index("--controllers") + 1]
        extra = []
    assert needle in _cli_error(capsys, *argv, *extra)
    assert not list((tmp_path / "o").glob("cases/*.json"))


def test_unreachable_scheduler_exit_2(capsys, tmp_path):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = _cli_error(capsys, "sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi",
                     "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "o"))
    assert "unreachable" in err
    assert not list((tmp_path / "o").glob("cases/*.json"))


def test_grid_is_full_factorial_times_controllers():
    spec = StudySpec("csp-f2-f4", "tail-out", ["pi", "lqr-drive", "lqr-tension"],
                     vary=[parse_vary("F3.K=0.85:1.15:3"), parse_vary("E_s=0.5:1.5:2")])
    cases = build_cases(spec)
    assert len(cases) == 3 * 2 * 3
    c = next(c for c in cases if dict(c.factors) == {"F3.K": 1.15, "E_s": 1.5})
    p = dict(c.plant_overrides)
    # the factor multiplies the preset's value; a bare gap name varies every gap
    assert p["F3.K"] == pytest.approx(1.15 * 1.1e7)
    assert {"F2-F3.E_s", "F3-F4.E_s"} <= set(p)
    assert c.overrides == ()  # design nominal
    assert len({c.key for c in cases}) == len(cases)
    assert len({c.plant_key for c in cases}) == 6  # three controllers per plant


def test_monte_carlo_draws_are_seeded():
    spec = StudySpec("csp-f3", "impact", ["pi"], draws=[parse_draw("F3.K=normal:1:0.05"),
                                                       parse_draw("F3.J_L=uniform:0.9:1.1")], n_draws=50, seed=3)
    f = np.array([[dict(c.factors)["F3.K"], dict(c.factors)["F3.J_L"]] for c in build_cases(spec)])
    assert f.shape == (50, 2)
    assert [c.key for c in build_cases(spec)] == [c.key for c in build_cases(spec)]
    # 50 draws: the sample mean is within 4 standard errors of the distribution's mean
    assert abs(f[:, 0].mean() - 1.0) < 4 * 0.05 / np.sqrt(50)
    assert f[:, 1].min() >= 0.9 and f[:, 1].max() <= 1.1


def test_case_raising_is_an_error_row():
    # a torque limit at 10 % of the rated one leaves the stand without a steady rolling state
    spec = StudySpec("csp-f3", "impact", ["pi"], vary=[parse_vary("F3.T_M_max=0.1:0.1:1", design=True)],
                     duration=DUR)
    row = run_case(build_cases(spec)[0])
    assert row["status"] == "error"
    assert "TrimError" in row["error"] and "\n" not in row["error"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("sweep")


@pytest.fixture(scope="module")
def client():
    """One 2-worker LocalCluster for the API tests (each CLI run starts its own)."""
    import logging

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as c:
        yield c


def _spec():
    # plant stiffness mismatched (design nominal); the torque limit on design and plant
    return StudySpec("csp-f3", "impact", ["pi", "lqr-drive"],
                     vary=[parse_vary("F3.K=0.9:1.1:2"),
                           parse_vary("F3.T_M_max=0.1:1:2", design=True)], duration=DUR)


def test_sweep_localcluster_store_rerun_retry(sweep_dir, client):
    res = run_study(_spec(), sweep_dir, codegen=False, client=client)
    s = res.summary
    assert (s["cases"], s["computed"], s["cached"], s["workers"]) == (8, 8, 0, 2)
    df = res.table
    assert s["failed"] == 4 == int((df["status"] == "error").sum())  # T_M_max x0.1: no trim
    assert len(list((sweep_dir / "cases").glob("*.json"))) == 8
    ok = df[df["status"] == "ok"]
    assert set(ok["F3.T_M_max"]) == {1.0}
    assert {"F3.K", "F3.K_value", "controller", "seed", "status", "error", "after.F3.shaft_torque_osc_rms_Nm",
            "after.F3.damping_ratio_est", "step_time_ms_p99", "ratio", "command"} <= set(df.columns)
    assert np.allclose(ok["F3.K_value"], ok["F3.K"] * 1.1e7)
    pi, lqr = ok[ok.controller == "pi"], ok[ok.controller == "lqr-drive"]
    assert np.all(pi["ratio"] == 1.0)
    # lqr-drive is designed for zeta >= 0.5 against the open loop's ~0.07 (docs/targets.md):
    # its free decay after the impact is several times shorter, far below half the PI oscillation
    assert np.all(lqr["ratio"] < 0.5)
    assert np.all(lqr["after.F3.damping_ratio_est"] > 0.3)
    # the torque-trim noise above 30 Hz: 0 where the controller commands no trim (pi), > 0 under lqr-drive
    assert {"all.F3.torque_trim_hf_rms_Nm", "all.torque_trim_hf_rms_max_Nm", "all.F3.motor_torque_hf_rms_Nm"} \
        <= set(df.columns)
    assert np.all(pi["all.torque_trim_hf_rms_max_Nm"] == 0.0)
    assert np.all(lqr["all.torque_trim_hf_rms_max_Nm"] >= lqr["all.F3.torque_trim_hf_rms_Nm"])
    assert set(df.loc[df.status == "error", "ratio"].isna()) == {True}
    for f in ("results.parquet", "results.csv", "summary.json", "report.html"):
        assert (sweep_dir / f).stat().st_size > 0
    # throughput as written: the 8 computed cases over the measured wall time (same two floats divided)
    written = json.loads((sweep_dir / "summary.json").read_text())
    assert written["cases_per_s"] > 0 and written["wall_s"] > 0
    assert written["cases_per_s"] == pytest.approx(8 / written["wall_s"], rel=1e-12)
    import pandas as pd

    stored = pd.read_parquet(sweep_dir / "results.parquet")
    assert len(stored) == 8
    # typed columns read back (tests/test_study_scale.py has the full list): names and statuses
    # categorical, counts nullable integers (NA on the raised cases), metrics float64
    assert all(isinstance(stored[c].dtype, pd.CategoricalDtype) for c in ("controller", "status", "scenario"))
    assert stored["failures"].dtype == "Int64" and stored.loc[stored.status == "error", "failures"].isna().all()
    assert stored["after.F3.shaft_torque_osc_rms_Nm"].dtype == "float64"
    html = (sweep_dir / "report.html").read_text()
    assert html.index("Summary") < html.index("Worst cases") and "vibctl simulate" in html

    # nothing changed: nothing computed, the same numbers
    again = run_study(_spec(), sweep_dir, codegen=False, client=client)
    assert (again.summary["computed"], again.summary["cached"]) == (0, 8)
    assert again.summary["cases_per_s"] is None  # nothing computed: no throughput to state
    col = "after.F3.shaft_torque_osc_rms_Nm"
    assert again.table[col].equals(df[col])
    # a lost case file is recomputed, and gives the same result (a case is a pure function)
    key = ok.iloc[0]["case"]
    (sweep_dir / "cases" / f"{key}.json").unlink()
    third = run_study(_spec(), sweep_dir, codegen=False, report=False, client=client)
    assert third.summary["computed"] == 1
    assert third.table.set_index("case").loc[key, col] == pytest.approx(ok.iloc[0][col], rel=1e-12)
    # failures are kept unless retried
    retry = run_study(_spec(), sweep_dir, codegen=False, retry_failed=True, report=False, client=client)
    assert (retry.summary["computed"], retry.summary["failed"]) == (4, 4)


def test_field_mismatch_sweep_cli(tmp_path, capsys):
    out = tmp_path / "f"
    rc = main(["sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi,lqr-drive+ekf",
               "--conditions", "field", "--vary", "F3.J_L=0.85:1.15:2", "--duration", str(DUR), "--workers", "2",
               "--no-codegen", "--json", "--out", str(out)])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["cases"], s["failed"], s["workers"]) == (4, 0, 2)
    import pandas as pd

    df = pd.read_csv(out / "results.csv")
    assert set(df["conditions"]) == {"field"} and set(df["status"]) == {"ok"}
    ekf = df[df.controller == "lqr-drive+ekf"]
    assert np.all(df[df.controller == "pi"]["ratio"] == 1.0) and np.all(np.isfinite(ekf["ratio"]))
    assert np.all(ekf["step_time_ms_p99"] > 0)
    cmd = ekf.iloc[0]["command"]
    assert "--conditions field" in cmd and "--plant-set F3.J_L=" in cmd
    # the row's command reproduces the row: the same number from an independent `vibctl simulate`
    argv = shlex.split(cmd)[1:-2] + ["--out", str(tmp_path / "repro"), "--no-plots", "--json"]
    assert main(argv) == 0
    m = json.loads(capsys.readouterr().out)
    col = "after.F3.shaft_torque_osc_rms_Nm"
    assert m["windows"]["after"]["F3"]["shaft_torque_osc_rms_Nm"] == pytest.approx(ekf.iloc[0][col], rel=1e-9)


def test_scheduler_path_joins_existing_cluster(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    env = dict(os.environ, VIBCTL_NO_CODEGEN="1")
    sched = subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    worker = subprocess.Popen([str(bindir / "dask"), "worker", addr, "--nworkers", "1", "--nthreads", "1",
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        from distributed import Client

        deadline = time.time() + 60
        while True:
            try:
                with Client(addr, timeout="2s") as c:
                    if c.scheduler_info()["workers"]:
                        break
            except OSError:
                pass
            assert time.time() < deadline, "scheduler/worker did not come up"
            time.sleep(0.5)
        spec = StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("F3.K=0.9:0.9:1")],
                         duration=DUR)
        res = run_study(spec, tmp_path / "remote", scheduler=addr, codegen=False, report=False)
        assert res.summary["workers"] == 1 and res.summary["computed"] == 2
        local = run_case(build_cases(spec)[1])
        # the same case on another engine: bit-identical physics (seeded noise, same code)
        assert res.table.iloc[1]["after.F3.shaft_torque_osc_rms_Nm"] == local["after.F3.shaft_torque_osc_rms_Nm"]
        assert res.table.iloc[1]["ratio"] < 0.5
    finally:
        for p in (worker, sched):
            p.send_signal(signal.SIGINT)
        for p in (worker, sched):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_killed_sweep_keeps_finished_cases(tmp_path):
    out = tmp_path / "k"
    argv = [sys.executable, "-m", "vibctl", "sweep", "--preset", "csp-f3", "--scenario", "impact",
            "--controllers", "pi,lqr-drive", "--vary-design", "F3.K=0.8:1.2:6", "--duration", str(DUR),
            "--workers", "1", "--no-codegen", "--out", str(out)]
    p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        while len(list(out.glob("cases/*.json"))) < 2:
            assert p.poll() is None, "sweep ended before it could be killed"
            assert time.time() < deadline
            time.sleep(0.05)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    stored = list(out.glob("cases/*.json"))
    assert 2 <= len(stored) < 12
    for f in stored:
        assert json.loads(f.read_text())["row"]["status"] == "ok"  # atomic: no half-written case
    rc = main(argv[3:])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["cached"] >= len(stored) and s["computed"] == 12 - s["cached"]


def _dask_process(*args, env):
    bindir = Path(sys.executable).parent
    return subprocess.Popen([str(bindir / "dask"), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)


@pytest.mark.slow  # ~40 s on 2 busy cores: a scheduler and two workers start, 8 cases, one case rerun
def test_sweep_survives_a_worker_killed_mid_sweep(tmp_path):
    """A scheduler with two separate worker processes (no nanny: the process killed is the worker);
    one is SIGKILLed while it runs a case. Dask reruns its lost cases on the other: every case is
    in the results exactly once, and the killed worker's last case comes from the survivor."""
    import threading

    from distributed import Client

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, VIBCTL_NO_CODEGEN="1")
    procs = [_dask_process("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", env=env)]
    workers = [_dask_process("worker", addr, "--nthreads", "1", "--no-nanny", "--no-dashboard", env=env)
               for _ in range(2)]
    procs += workers
    spec = StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("F3.K=0.9:1.1:4")], duration=DUR)
    expected = {c.key for c in build_cases(spec)}
    out = tmp_path / "killed-worker"
    try:
        with Client(addr, timeout="30s") as watch:
            watch.wait_for_workers(2, timeout=60)
            w_addr = next(a for a, pid in watch.run(os.getpid).items() if pid == workers[0].pid)
            outcome = {}

            def sweep():
                try:
                    outcome["res"] = run_study(spec, out, scheduler=addr, codegen=False, report=False,
                                               progress=False)
                except BaseException as e:  # noqa: BLE001 - re-raised by the test below
                    outcome["error"] = e

            th = threading.Thread(target=sweep, daemon=True)
            th.start()
            victim = workers[0]
            deadline = time.time() + 120
            in_flight = []
            while True:  # two cases stored, and the victim busy with a case
                assert th.is_alive(), outcome
                assert time.time() < deadline, "the sweep did not get going"
                # a task's key names its batch's first case, vibctl-cases-<case>-<ns> (one case a
                # task in a study this small, runner.batch_size)
                in_flight = [k for k in watch.processing(workers=[w_addr]).get(w_addr, ())
                             if str(k).startswith("vibctl-cases-")]
                if len(list((out / "cases").glob("*.json"))) >= 2 and in_flight:
                    break
                time.sleep(0.02)
            stored_before = {p.stem for p in (out / "cases").glob("*.json")}
            victim.send_signal(signal.SIGKILL)
            victim.wait(10)
            th.join(180)
            assert not th.is_alive(), "the sweep did not finish after the worker was killed"
        assert "error" not in outcome, outcome.get("error")
        res = outcome["res"]
        df = res.table
        # every case once: the keys of the results are the study's, none twice, none missing
        assert len(df) == len(expected) == 8
        assert df["case"].is_unique and set(df["case"]) == expected
        assert "error" not in set(df["status"]) and res.summary["failed"] == 0  # no case lost as an error row
        assert {p.stem for p in (out / "cases").glob("*.json")} == expected
        # the case the victim was running when killed was run again, on the survivor
        lost = [k for k in expected if any(str(f).startswith(f"vibctl-cases-{k}-") for f in in_flight)]
        assert lost and all(k not in stored_before for k in lost)
        pid = dict(zip(df["case"], df["worker_pid"]))
        assert all(pid[k] == workers[1].pid for k in lost)
        assert set(df["worker_pid"]) <= {victim.pid, workers[1].pid}
        # the victim computed nothing after its death: its rows are the ones stored before the kill (and
        # at most one whose result arrived in the milliseconds between listing the store and the kill)
        assert len({k for k in expected if pid[k] == victim.pid} - stored_before) <= 1
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_loop_option_reaches_cases_and_commands():
    base = StudySpec("csp-f3", "impact", ["pi"], vary=[parse_vary("F3.K=0.9:1.1:2")], duration=DUR)
    auto = build_cases(base)
    comp = build_cases(StudySpec(**{**base.__dict__, "loop": "compiled"}))
    assert [c.loop for c in comp] == ["compiled"] * 2
    # the default loop keeps a case's identity (its stored result stays valid); another loop is another case
    assert "loop" not in auto[0].identity() and comp[0].identity()["loop"] == "compiled"
    assert {c.key for c in auto}.isdisjoint(c.key for c in comp)
    from vibctl.studies.sweep import case_command

    assert "--loop compiled" in case_command(comp[0]) and "--loop" not in case_command(auto[0])
    with pytest.raises(ParameterError, match="--loop"):
        build_cases(StudySpec(**{**base.__dict__, "loop": "fast"}))


def test_batch_size_spreads_cases_over_workers():
    from vibctl.studies.runner import BATCH_MAX, BATCHES_PER_WORKER, batch_size

    assert batch_size(8, 2) == 1  # a small study: one case per task
    assert batch_size(10_000, 2) == BATCH_MAX  # 625 tasks instead of 10^4
    for n, w in ((40, 2), (100, 3), (10_000, 2), (7, 8)):
        b = batch_size(n, w)
        # every task at most BATCH_MAX cases, and at least BATCHES_PER_WORKER tasks per worker where there are
        assert 1 <= b <= BATCH_MAX and (-(-n // b) >= BATCHES_PER_WORKER * w or b == 1)


_MACHINE_SLOW = re.compile(r"distributed\.\S+ - WARNING - (Event loop was unresponsive|full garbage collections took)")


def test_sweep_cli_compiled_loop_quiet_shutdown(tmp_path, capfd):
    # two workers, the compiled loop: nothing built after each worker's first case, and the cluster
    # closes without a word on stderr (no heartbeat traceback)
    out = tmp_path / "c"
    rc = main(["sweep", "--preset", "csp-f3", "--scenario", "impact", "--controllers", "pi,lqr-drive",
               "--vary", "F3.K=0.9:1.1:3", "--duration", str(DUR), "--workers", "2", "--loop", "compiled",
               "--quiet", "--json", "--out", str(out)])
    cap = capfd.readouterr()
    assert rc == 0, cap.err
    # a loaded machine may make Dask say its event loop was slow or its garbage collection long: words about
    # the machine, not the sweep; nothing else may be said
    said = [ln for ln in cap.err.splitlines() if ln.strip() and not _MACHINE_SLOW.search(ln)]
    assert said == [], cap.err
    s = json.loads(cap.out)
    assert (s["cases"], s["failed"]) == (6, 0) and s["batch_size"] == 1
    assert len(s["worker_compiles"]) == 2 and s["builds_after_first_case"] == 0
    assert sum(f["cases"] for f in s["worker_compiles"]) == 6
    import pandas as pd

    df = pd.read_csv(out / "results.csv")
    assert all("--loop compiled" in c for c in df["command"])


def test_pivot_only_metrics_are_the_full_metrics_numbers():
    from vibctl.analysis.metrics import compute_metrics
    from vibctl.controllers import SpeedPI
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    r = simulate(build_model(load_preset("csp-f2-f4")), get_scenario("steady"), SpeedPI(), duration=DUR,
                 plant_overrides={"F3.K": 1.0e7})
    full, part = compute_metrics(r), compute_metrics(r, stands=("F3",))
    hf = ("torque_trim_hf_rms_Nm", "motor_torque_hf_rms_Nm")
    for w, per in full["windows"].items():
        # the same functions on the same samples: the very same numbers, not merely close ones
        assert part["windows"][w]["F3"] == per["F3"]
        for s in ("F2", "F4"):
            assert {k: part["windows"][w][s][k] for k in hf} == {k: per[s][k] for k in hf}
            assert "shaft_torque_osc_rms_Nm" not in part["windows"][w][s]  # what the study's row does not read
        for g in ("F2-F3", "F3-F4"):
            assert part["windows"][w][g] == per[g]


def test_feedforward_per_distinct_column_and_plant_cache_bounded():
    from vibctl.loop.automation import load_feedforward
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import PLANT_CACHE, plant_model
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset

    model = build_model(load_preset("csp-f2-f4"))
    sc = get_scenario("tail-out")
    t = sc.times(1e-3, None)
    P = sc.schedule(model, t)
    x = np.zeros(model.nx)
    ff = load_feedforward(model, P, x)
    assert ff.shape == (3, t.size)
    cols = np.unique(P, axis=1)
    assert cols.shape[1] < t.size // 5  # the schedule holds few distinct columns (its ramps and steps)
    # every column evaluated on its own (the one-column path): the same arithmetic, the same numbers
    for k in (0, 500, 1000, 1500, t.size - 1):
        assert np.array_equal(ff[:, k], load_feedforward(model, P[:, k], x))
    # the drawn plants cached on the design model: the last PLANT_CACHE of them, the newest the same object
    plants = [plant_model(model, {"F3.K": 1.0e7 + i}) for i in range(PLANT_CACHE + 4)]
    assert sum(1 for k in model.cache if isinstance(k, tuple) and k[0] == "plant") == PLANT_CACHE
    assert plant_model(model, {"F3.K": 1.0e7 + PLANT_CACHE + 3}) is plants[-1]
    assert plant_model(model, {"F3.K": 1.0e7}) is not plants[0]  # dropped, built again
