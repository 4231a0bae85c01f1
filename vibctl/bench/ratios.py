"""Same-process speed ratios: what compiled code, bound buffers and the real-time iteration each buy.

This module owns the speed claims that hold independently of how loaded the machine is,
because both sides of each ratio run in the same process, interleaved in short rounds, on
the same work: the plant step compiled to C against the same CasADi function in CasADi's
virtual machine (``codegen_step_speedup``), a compiled call on bound buffers against the
ordinary ``Function.__call__`` (``buffered_call_speedup``), and the NMPC's
real-time iteration against vibctl's converged IPOPT path on the same window and OCP
(``rti_vs_ipopt_step_speedup``).  :func:`speed_ratios` is quick (a few seconds once the
code is compiled); the test suite asserts its ratios, and ``vibctl bench`` reports them.

Examples
--------
>>> r = speed_ratios(rounds=3)                        # doctest: +SKIP
>>> r["codegen_step_speedup"] > 1                     # doctest: +SKIP
True
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from vibctl.native.build import BufferedCall, have_compiler
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import compiled_step, simulate
from vibctl.plant.trim import trim
from vibctl.controllers.nmpc import NMPCDrive, OCPSettings, RuntimeSettings

__all__ = ["speed_ratios", "interleaved_ratio"]

DT = 1e-3  # s, the simulator's sample
N_SUB = 4  # RK4 substeps per sample (the simulator's default)


def _per_call_s(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def interleaved_ratio(slow, fast, n_slow: int, n_fast: int, rounds: int) -> dict:
    """Median over ``rounds`` of (time per call of ``slow``) / (time per call of ``fast``).

    The two are timed alternately in short rounds, so a change of machine load between
    rounds scales both; the median discards a round a burst of other load hit.

    Parameters
    ----------
    slow, fast : callables without arguments doing the same work two ways.
    n_slow, n_fast : calls per round of each.
    rounds : number of rounds (>= 1).

    Returns
    -------
    dict
        ``ratio`` (median), ``slow_us`` and ``fast_us`` (median per call), ``ratios`` (per round).
    """
    slow(), fast()  # warm-up: first-call costs are not the steady cost
    ts, tf, rs = [], [], []
    for _ in range(max(1, int(rounds))):
        a = _per_call_s(slow, n_slow)
        b = _per_call_s(fast, n_fast)
        ts.append(a)
        tf.append(b)
        rs.append(a / b)
    return {"ratio": float(np.median(rs)), "slow_us": float(np.median(ts) * 1e6),
            "fast_us": float(np.median(tf) * 1e6), "ratios": [float(r) for r in rs]}


def _step_ratios(rounds: int) -> dict:
    model = build_model(load_preset("csp-f2-f4"))
    tr = trim(model, get_scenario("steady").initial_schedule(model))
    x, u, p = tr.x.copy(), np.zeros(model.nu), tr.p.copy()
    vm = BufferedCall(model.step_function(DT, N_SUB))  # CasADi's virtual machine
    cf = compiled_step(model, DT, N_SUB)
    c = BufferedCall(cf)
    for call in (vm, c):
        call.args[0][:], call.args[1][:], call.args[2][:] = x, u, p
    out = {"codegen_step": interleaved_ratio(vm, c, 200, 2000, rounds),
           "buffered_call": interleaved_ratio(lambda: cf(x, u, p, 0.0), c, 1000, 2000, rounds)}
    return out


def _rti_vs_ipopt(repeats: int) -> dict:
    one = build_model(load_preset("csp-f3"))
    win = dataclasses.replace(get_scenario("impact"), t_start=0.47, duration=0.05, settle_s=0.0)  # 30 quiet, 20 constrained
    rti, ipo = [], []
    simulate(one, win, NMPCDrive(ocp=OCPSettings(horizon=30), rate_bound=False,
                                runtime=RuntimeSettings(solver="ipopt")), duration=0.002)  # build outside
    for _ in range(max(1, repeats)):  # alternate whole window runs: load changes hit both
        rti.append(float(np.median(simulate(one, win, NMPCDrive(ocp=OCPSettings(horizon=30),
                                                                rate_bound=False)).step_times_s)))
        ipo.append(float(np.median(simulate(one, win, NMPCDrive(ocp=OCPSettings(horizon=30), rate_bound=False,
                                                                runtime=RuntimeSettings(solver="ipopt"))).step_times_s)))
    r = [b / a for a, b in zip(rti, ipo)]
    return {"ratio": float(np.median(r)), "rti_ms": float(np.median(rti) * 1e3),
            "ipopt_ms": float(np.median(ipo) * 1e3), "ratios": r, "window_s": [win.t_start, win.t_start + win.duration]}


def speed_ratios(rounds: int = 7, quick: bool = True) -> dict:
    """The same-process speed ratios of the module docstring.

    Parameters
    ----------
    rounds : interleaved rounds per step ratio (the median counts).
    quick : ignored beyond the suite convention (the ratios are always quick); with
        ``quick=False`` the NMPC ratio uses 3 window runs instead of 1.

    Returns
    -------
    dict
        ``codegen_step_speedup``, ``buffered_call_speedup``, ``rti_vs_ipopt_step_speedup`` (figures), ``details`` (per-call times, per-round
        ratios) and ``notes``.
    """
    st = _step_ratios(rounds)
    rv = _rti_vs_ipopt(1 if quick else 3)
    return {
        "codegen_step_speedup": st["codegen_step"]["ratio"],
        "buffered_call_speedup": st["buffered_call"]["ratio"],
        "rti_vs_ipopt_step_speedup": rv["ratio"],
        "details": {**st, "rti_vs_ipopt": rv, "codegen": bool(have_compiler())},
        "notes": {
            "codegen_step_speedup": ("csp-f2-f4 plant step (1 ms, 4 RK4 substeps): CasADi virtual machine / "
                                     "compiled C, both on bound buffers, interleaved rounds, median"),
            "buffered_call_speedup": "compiled step: Function.__call__ with numpy conversions / bound buffers",
            "rti_vs_ipopt_step_speedup": ("csp-f3 impact window 0.47-0.52 s, NMPCDrive(rate_bound=False) horizon "
                                          "30: median IPOPT step / median RTI step"),
        },
    }
