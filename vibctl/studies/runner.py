"""The Dask side of a study: :func:`run_case`, one case run on a worker into a flat row of headline
metrics (the design model cached per worker process, and the controllers and estimators made on it:
a controller's designs per operating point are kept across the cases it runs), :func:`run_cases`,
several cases in one Dask task, :func:`worker_figures`, what a worker compiled in its first case and
after it, :func:`worker_setup`, a worker's start-up, and
the cluster a study runs on (:func:`connect_cluster`: a LocalCluster, or a scheduler address checked
and its Dask handshake probed first within :data:`HANDSHAKE_TIMEOUT_S`).
"""
from __future__ import annotations

import logging
import os
import re
import time
import warnings

import numpy as np

from vibctl.analysis.metrics import compute_metrics
from vibctl.loop.scenarios import RunSpanWarning, get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.studies.cases import Case

__all__ = ["run_case", "run_cases", "worker_figures", "worker_setup", "batch_size", "connect_cluster", "close_cluster",
           "check_scheduler", "one_line", "HANDSHAKE_TIMEOUT_S", "BATCH_MAX", "BATCHES_PER_WORKER"]

# cases per Dask task at most: a task costs the scheduler and the client a few ms, so 10^4 one-case tasks
# are a minute of their time on the cores the cases run on; 16 cases (16 to 30 s of work today) keep
# a result arriving every few seconds and a lost worker's batch short
BATCH_MAX = 16
BATCHES_PER_WORKER = 4  # at least this many tasks per worker, so that the last ones spread over all
# s: a scheduler address must complete the Dask handshake (and say it is a scheduler) this soon
HANDSHAKE_TIMEOUT_S = 10.0
_STAND_KEYS = ("shaft_torque_osc_rms_Nm", "shaft_torque_peak_Nm", "shaft_torque_mean_Nm", "taf",
               "dominant_freq_hz", "damping_ratio_est", "motor_torque_peak_Nm", "shaft_torque_est_rms_err_Nm",
               "torque_trim_hf_rms_Nm", "motor_torque_hf_rms_Nm")
_SOLVER_KEYS = ("step_time_ms_median", "step_time_ms_p99", "overruns", "failures", "controller_failures", "fallbacks",
                "estimator_restarts", "rejected_measurements")


_DESIGN_MODELS: dict = {}  # per worker process: (preset, overrides) -> MillModel (its compiled code cached on it)
_MAX_MODELS = 32


def _design_model(preset: str, overrides: tuple):
    key = (preset, overrides)
    m = _DESIGN_MODELS.get(key)
    if m is None:
        if len(_DESIGN_MODELS) >= _MAX_MODELS:
            _DESIGN_MODELS.pop(next(iter(_DESIGN_MODELS)))
        m = _DESIGN_MODELS[key] = build_model(load_preset(preset, dict(overrides)))
    return m


_IDLE: dict = {}  # per worker process: (controller spec, id(design model)) -> [(model, controller, estimator), ...]
_MAX_IDLE = 4  # idle pairs kept per controller and design model (one per thread of a worker is enough)


def _take_controller(spec: str, model):
    """A ``(controller, estimator)`` of ``spec`` for a run on ``model``: an idle pair that ran on this very
    model before (its designs per operating point cached on it: ``simulate`` resets both, so the run is
    the same as on a new pair), else a new one.  A pair is used by one run at a time."""
    idle = _IDLE.get((spec, id(model)), [])
    while idle:
        m, ctrl, est = idle.pop()
        if m is model:
            return ctrl, est
    return make_controller(spec)


def _give_back(spec: str, model, ctrl, est) -> None:
    idle = _IDLE.setdefault((spec, id(model)), [])
    if len(idle) < _MAX_IDLE:
        idle.append((model, ctrl, est))


_FIGURES = {"cases": 0, "builds_first": 0, "compile_s_first": 0.0, "builds_after": 0, "compile_s_after": 0.0}


def _compile_marks() -> tuple[int, float]:
    from vibctl.loop.compiled import compile_seconds
    from vibctl.native.build import build_count

    return build_count(), compile_seconds()


def worker_figures() -> dict:
    """What this worker process compiled: ``{"pid", "cases", "builds_first", "compile_s_first",
    "builds_after", "compile_s_after"}``, the native libraries built (:func:`vibctl.native.build.build_count`)
    and the seconds spent building compiled loops (:func:`vibctl.loop.compiled.compile_seconds`) up to the end
    of its first case and after it (``client.run(worker_figures)``)."""
    return {"pid": os.getpid(), **_FIGURES}


def one_line(e: BaseException) -> str:
    """``e`` as one line of at most 500 characters: its type and its message."""
    msg = " ".join(str(e).split()) or "(no message)"
    return f"{type(e).__name__}: {msg}"[:500]


def _flatten(metrics: dict, result, pivot: str) -> dict:
    row: dict = {"status": metrics["status"]}
    for w, per in metrics["windows"].items():
        for k in _STAND_KEYS:
            if k in per.get(pivot, {}):
                row[f"{w}.{pivot}.{k}"] = per[pivot][k]
        hf = [sm["torque_trim_hf_rms_Nm"] for sm in per.values()
              if isinstance(sm, dict) and sm.get("torque_trim_hf_rms_Nm") is not None]
        if hf:  # the torque-trim noise above 30 Hz of the stand where it is largest
            row[f"{w}.torque_trim_hf_rms_max_Nm"] = max(hf)
        for g, gm in per.items():
            if "tension_dev_rms_Pa" in gm:
                row[f"{w}.{g}.tension_dev_rms_Pa"] = gm["tension_dev_rms_Pa"]
                mean = gm.get("tension_mean_Pa")
                row[f"{w}.{g}.tension_dev_rel"] = gm["tension_dev_rms_Pa"] / mean if mean else None
    solver = dict(metrics.get("solver", {}))
    st = np.asarray(result.step_times_s, dtype=float) * 1e3
    if "step_time_ms_p99" not in solver:  # step times cover estimator and controller where the simulator times both
        solver["step_time_ms_p99"] = float(np.percentile(st, 99)) if st.size else 0.0
    for k in _SOLVER_KEYS:
        if k in solver:
            row[k] = solver[k]
    row["events"] = ";".join(f"{e.get('event')}@{e.get('t', 0):.3f}" for e in metrics.get("events", []))
    row["sim_wall_s"] = float(result.wall_time_s)
    return row


def run_case(case: Case) -> dict:
    """Run one case (on a worker) and return its flat row; a case that raises is a row with
    ``status`` ``"error"`` and the one-line ``error``.

    Parameters
    ----------
    case : Case

    Returns
    -------
    dict
        ``status``, ``error``, headline metrics ``WINDOW.STAND.METRIC`` of the pivot stand,
        ``WINDOW.GAP.tension_dev_rms_Pa`` / ``tension_dev_rel``, solver figures, ``case_wall_s``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    b0, s0 = _compile_marks()
    try:
        model = _design_model(case.preset, case.overrides)  # plants are cached on it (simulate.plant_model)
        ctrl, est = _take_controller(case.controller, model)
        sc = get_scenario(case.scenario) if isinstance(case.scenario, str) else case.scenario
        with warnings.catch_warnings():  # a run cut short: warned once by the sweep's checks
            warnings.simplefilter("ignore", RunSpanWarning)
            r = simulate(model, sc, ctrl, est, dt=case.dt, duration=case.duration,
                         seed=case.seed, conditions=case.conditions, plant_overrides=dict(case.plant_overrides),
                         faults=list(case.faults), sensors=dict(case.sensors) or None,
                         loop=getattr(case, "loop", "auto"))
        _give_back(case.controller, model, ctrl, est)  # only after a run that ended normally
        m = compute_metrics(r, stands=(model.mill.pivot,))  # the row: the pivot's metrics, the others' noise
        row = _flatten(m, r, model.mill.pivot)
        row["error"] = ""
    except Exception as e:  # noqa: BLE001 - a failing case is a row, never a lost sweep
        row = {"status": "error", "error": one_line(e)}
    row["case_wall_s"] = time.perf_counter() - t0
    row["case_cpu_s"] = time.process_time() - c0
    row["worker_pid"] = os.getpid()
    b1, s1 = _compile_marks()
    part = "first" if _FIGURES["cases"] == 0 else "after"
    _FIGURES["cases"] += 1
    _FIGURES[f"builds_{part}"] += b1 - b0
    _FIGURES[f"compile_s_{part}"] += s1 - s0
    return row


def run_cases(cases: list) -> list[dict]:
    """:func:`run_case` of each of ``cases`` in turn (one Dask task for several short cases): their rows."""
    return [run_case(c) for c in cases]


_NO_CODEGEN_SET = False  # this module set VIBCTL_NO_CODEGEN in the worker (and may take it back)


def worker_setup(codegen: bool) -> int:
    """Import the simulation stack once per worker (counted in start-up) and set its code generation."""
    global _NO_CODEGEN_SET
    if not codegen and not os.environ.get("VIBCTL_NO_CODEGEN"):
        os.environ["VIBCTL_NO_CODEGEN"] = "1"
        _NO_CODEGEN_SET = True
    elif codegen and _NO_CODEGEN_SET:
        os.environ.pop("VIBCTL_NO_CODEGEN", None)
        _NO_CODEGEN_SET = False
    from vibctl import registry  # noqa: F401
    from vibctl.analysis import metrics  # noqa: F401
    from vibctl.loop import simulate  # noqa: F401
    from vibctl.controllers import lqr  # noqa: F401  (the first case's modules, loaded in the start-up)

    return os.getpid()


def batch_size(n_cases: int, n_workers: int) -> int:
    """Cases per Dask task for ``n_cases`` on ``n_workers``: at most :data:`BATCH_MAX`, and at least
    :data:`BATCHES_PER_WORKER` tasks per worker (one case per task for a small study)."""
    return int(max(1, min(BATCH_MAX, n_cases // max(1, n_workers * BATCHES_PER_WORKER))))


def close_cluster(client, cluster, timeout_s: float = 30.0) -> None:
    """Close a study's own cluster in order, so that nothing is printed: the workers first (each closes
    while the scheduler still answers it: no heartbeat meets a closed scheduler), then the client, then
    the scheduler (``cluster``; None when the client joined a cluster it does not own)."""
    from distributed import Status  # deferred: Dask only for a study run

    if cluster is not None:
        try:
            cluster.scale(0)  # the workers close themselves; their nannies end
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end and (client.scheduler_info().get("workers")
                                                or any(w.status != Status.closed for w in cluster.workers.values())):
                time.sleep(0.05)
        except Exception:  # noqa: BLE001 - the close below still runs
            pass
    client.close()
    if cluster is not None:
        cluster.close()


def check_scheduler(address: str) -> None:
    """Refuse ``address`` unless it reads as a scheduler address, ``tcp://HOST:PORT``."""
    if not re.match(r"^(tcp|tls|inproc|ucx)://[^\s:/]+(:\d+)?$", address or ""):
        raise ParameterError(f"--scheduler {address!r}: expected an address like tcp://HOST:PORT")


def _probe_scheduler(address: str, timeout: float | None = None) -> None:
    """Refuse ``address`` unless a Dask scheduler answers there within ``timeout`` s
    (:data:`HANDSHAKE_TIMEOUT_S`): the Dask handshake and an ``identity`` reply of type Scheduler.

    ``distributed.Client(timeout=...)`` bounds the TCP connect only: a server that accepts and never
    answers would hold it forever, and one that answers with other bytes fails it deep inside."""
    import asyncio
    import threading

    from distributed.comm import CommClosedError, connect  # deferred: Dask only for a study run

    timeout = HANDSHAKE_TIMEOUT_S if timeout is None else timeout
    outcome: dict = {}

    async def probe():
        comm = await connect(address, timeout=min(5.0, timeout))  # the TCP connect, as Client(timeout="5s")
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    def run():  # a thread of its own: works under a running event loop too (notebooks)
        try:
            outcome["reply"] = asyncio.run(asyncio.wait_for(probe(), timeout))
        except BaseException as e:  # noqa: BLE001 - reported below as one line
            outcome["error"] = e

    th = threading.Thread(target=run, name="vibctl-scheduler-probe", daemon=True)
    th.start()
    th.join(timeout + 2.0)
    err = outcome.get("error")
    if th.is_alive() or isinstance(err, (asyncio.TimeoutError, TimeoutError)):
        raise ParameterError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s (the "
                             "handshake timed out)")
    if isinstance(err, OSError) and not isinstance(err, CommClosedError):
        raise ParameterError(f"--scheduler {address}: unreachable ({one_line(err)})")
    reply = outcome.get("reply")
    if err is not None or not (isinstance(reply, dict) and reply.get("type") == "Scheduler"):
        raise ParameterError(f"--scheduler {address}: something answers, but not a Dask scheduler (its handshake "
                             "or identity reply is not Dask's)")


def connect_cluster(scheduler: str | None, workers: int | None, codegen: bool):
    """(client, cluster_or_None, n_workers): a LocalCluster of ``workers`` processes or a connection."""
    from distributed import Client, LocalCluster  # deferred: Dask (~0.5 s) only for a study run

    if scheduler:
        check_scheduler(scheduler)
        _probe_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as e:
            raise ParameterError(f"--scheduler {scheduler}: unreachable ({one_line(e)})") from None
        cluster = None
    else:
        n = workers or os.cpu_count() or 1
        with warnings.catch_warnings():  # "port 8787 in use, HTTP server on another port": not the user's concern
            warnings.filterwarnings("ignore", message=".*already in use.*", category=UserWarning)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
        client = Client(cluster)
    client.run(worker_setup, codegen)
    n_workers = len(client.scheduler_info()["workers"])
    if n_workers < 1:
        client.close()
        raise ParameterError(f"--scheduler {scheduler}: the cluster has no workers")
    return client, cluster, n_workers
