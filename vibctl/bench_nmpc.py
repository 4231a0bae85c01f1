"""NMPC benchmarks (DESIGN section 5, "Speed"): real-time NMPC against do-mpc, side by side in one run.

:func:`bench_nmpc` measures, in one process:

* ``nmpc_drive_step_ms_median`` / ``_p99``: wall time of one
  :class:`~vibctl.controllers.nmpc.NMPCDrive` sample (SQP real-time iteration,
  horizon 30 at 1 ms, HPIPM) as the simulator times the controller call, on the
  one-stand preset ``csp-f3`` under the ``impact`` scenario (a constraint-active
  transient, then free decay);  ``nmpc_drive_feedback_ms_median`` (state to
  torque) and ``nmpc_drive_preparation_ms_median`` split it;
* ``dompc_drive_step_ms_median``: the same one-stand OCP (same continuous model,
  stage and terminal cost, input bounds and torque constraints, horizon and
  sample time) built in do-mpc with its defaults (orthogonal collocation, Radau,
  degree 2, IPOPT), one ``make_step`` per sample in the same kind of closed loop
  (the samples around the force step); ``nmpc_vs_dompc_speedup`` is the ratio of
  the medians.  do-mpc has no input-rate bound: the OCP compared is the NMPC's
  without it (``rate_bound=False``; the input-rate cost is do-mpc's ``rterm``; the
  terminal weight acts on the model states only, not on the previous input), and
  ``dompc_vs_nmpc_max_input_dev_Nm`` / ``..._shaft_torque_dev_Nm`` compare the two
  closed loops (collocation against RK4 transcription);
* ``nmpc_tension_step_ms_median`` / ``_p99``: :class:`~vibctl.controllers.nmpc.NMPCTension`
  on the three-stand ``csp-f2-f4`` (23-state plant model, 4 inputs, horizon 10) in ``steady``;
* ``horizon_scaling``: drive step time for horizons 10 / 20 / 30 / 50;
* ``qp_solvers``: the drive step with each QP back end (HPIPM called directly,
  with and without the active-set fast path, and CasADi's ``hpipm``, ``qrqp``,
  ``osqp``, ``daqp``, ``fatrop``, ``qpoases`` plugins, which get the same QP data) on
  the samples around the ``impact`` force step (constraints switching), and its
  largest input deviation from the direct HPIPM run (back ends slower than 5 ms
  per step run only 30 samples);
* ``closed_loop``: oscillation RMS ratios on ``csp-f2-f4`` (``nmpc-drive`` and an
  LQR drive design against ``pi`` in ``impact`` and ``tail-out``, ``nmpc-tension``
  against ``pi`` and ``lqr-tension`` in ``steady`` and ``tail-out``);
* ``rti_vs_ipopt`` (full mode): the real-time path's closed loop (split preparation and
  not) against the converged IPOPT path on the same OCP.

Each timing figure is the best of ``repeats`` runs (other load on the machine only
adds time); ``machine.load_average`` says how loaded the machine was.

Examples
--------
>>> figs = bench_nmpc(quick=True)                       # doctest: +SKIP
>>> figs["nmpc_drive_step_ms_median"] < 0.3             # doctest: +SKIP
True
"""
from __future__ import annotations

import dataclasses
import os
import time
import warnings

import casadi as ca
import numpy as np

from .controllers.base import SpeedPI
from .controllers.nmpc import DRIVE_WEIGHTS, NMPCDrive, NMPCTension, available_qp_solvers
from .model import build_model
from .presets import load_preset
from .scenarios import get_scenario
from .signals import oscillation_rms
from .simulate import simulate

__all__ = ["bench_nmpc", "DoMPCDrive", "TARGETS"]

TARGETS = {
    "nmpc_drive_step_ms_median": ("<=", 0.3),
    "nmpc_drive_step_ms_p99": ("<=", 1.0),
    "nmpc_vs_dompc_speedup": (">=", 20.0),
    "nmpc_tension_step_ms_median": ("<=", 2.0),
}


class DoMPCDrive:
    """``dompc-drive``: the OCP of :class:`~vibctl.controllers.nmpc.NMPCDrive` built in do-mpc (benchmark only).

    The model is the NMPC's continuous prediction model, its parameters (the
    measured rest of the mill and the schedule) and equilibrium do-mpc
    time-varying parameters updated every sample as the NMPC's are; the stage cost
    is the NMPC's residual without the rate term (which becomes do-mpc's
    ``rterm``), the terminal cost its LQR weight on the model states, the
    torque-reference and torque-rate rows nonlinear constraints, the input bounds
    do-mpc bounds, the variable scaling the NMPC's.  do-mpc's defaults are kept:
    orthogonal collocation (Radau, degree 2, one element per interval), IPOPT.  do-mpc has no bound on the input
    change per sample, so the reference NMPC is the one built with
    ``rate_bound=False`` (the rate keeps its cost, do-mpc's ``rterm``).
    """

    name = "dompc-drive"
    speed_loop = True

    def __init__(self, horizon: int = 30, **nmpc_kw):
        self.horizon = int(horizon)
        self.nmpc_kw = nmpc_kw

    def reset(self, ctx) -> None:
        import do_mpc

        ref = NMPCDrive(horizon=self.horizon, rate_bound=False, **self.nmpc_kw)
        ref.reset(ctx)  # the same prediction model, trim and terminal weight
        self.ref = ref
        pm, ocp = ref.pm, ref.ocp
        self.pm = pm
        nz = pm.nz
        model = do_mpc.model.Model("continuous", "SX")
        z = model.set_variable("_x", "z", shape=(nz, 1))
        u = model.set_variable("_u", "u", shape=(pm.nu, 1))
        th = model.set_variable("_tvp", "theta", shape=(pm.ntheta, 1))
        zeq = model.set_variable("_tvp", "z_eq", shape=(nz, 1))
        model.set_rhs("z", pm.f(z, u, th))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = self.horizon
        mpc.settings.t_step = float(ctx.dt)
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        r = pm.residual(z, u, u, th, zeq)  # u_prev = u: the rate term is do-mpc's rterm
        S = ref.S[:nz, :nz] / np.outer(ocp.Dz, ocp.Dz)  # terminal weight in SI units
        dzv = z - zeq
        mpc.set_objective(lterm=ca.sumsqr(r), mterm=ca.bilin(ca.DM(S), dzv, dzv))
        w_du = ref.weights.get("input_rate", DRIVE_WEIGHTS["input_rate"])
        mpc.set_rterm(u=(w_du[0] / w_du[1]) ** 2)
        mpc.bounds["lower", "_u", "u"] = pm.u_lb
        mpc.bounds["upper", "_u", "u"] = pm.u_ub
        c = pm.constraint(z, u, th)
        mpc.set_nl_cons("c_upper", c, ub=1.0)
        mpc.set_nl_cons("c_lower", -c, ub=1.0)
        # the NMPC's variable scaling (do-mpc's own option; unscaled, IPOPT needs ~50 iterations
        # per sample and often stops at its acceptable level)
        mpc.scaling["_x", "z"] = pm.z_scale
        mpc.scaling["_u", "u"] = pm.u_scale
        tvp = mpc.get_tvp_template()
        self._theta = ref.theta_trim.copy()
        self._zeq = ref.z_trim.copy()

        def tvp_fun(t_now):
            tvp["_tvp", :, "theta"] = self._theta
            tvp["_tvp", :, "z_eq"] = self._zeq
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mpc.setup()
        x0 = np.concatenate([ctx.trim.x[pm.z_index], np.zeros(pm.n_aux)])
        mpc.x0 = x0
        mpc.set_initial_guess()
        self.mpc = mpc
        self._u_full = np.zeros(ctx.model.nu)
        self._xi = np.zeros(pm.n_aux)
        a = np.exp(-ctx.dt / pm.aux_tau)
        self._a, self._b = a, pm.aux_tau * (1 - a)
        self.failures = 0
        self._t = []

    def __call__(self, obs) -> np.ndarray:
        z = np.concatenate([np.asarray(obs.x)[self.pm.z_index], self._xi])
        t0 = time.perf_counter()
        # the parameters and equilibrium of this sample, as the NMPC computes them (the equilibrium
        # call is part of the step: the NMPC does it inside its compiled preparation)
        self._theta[:] = self.pm.theta(obs.x, obs.p)
        self._zeq[:] = np.asarray(self.ref.rti.equilibrium(self._theta), float)
        u = np.asarray(self.mpc.make_step(z.reshape(-1, 1)), float).ravel()
        self._t.append(time.perf_counter() - t0)
        if not np.all(np.isfinite(u)):
            self.failures += 1
            u = np.zeros(self.pm.nu)
        self._xi = self._a * self._xi + self._b * u
        out = self._u_full
        out[:] = 0.0
        out[self.pm.u_index] = u
        return out.copy()

    def stats(self) -> dict:
        t = np.asarray(self._t) * 1e3
        return {"failures": int(self.failures), "fallbacks": 0,
                "make_step_ms_median": float(np.median(t)) if t.size else 0.0}


def _osc(r, scenario, stand="F3", window="after"):
    w = scenario.windows(r.t[-1])
    t0, t1 = w.get(window, w["all"])
    sel = (r.t >= t0) & (r.t < t1)
    T = r[f"{stand}.shaft_torque"][sel]
    return float(oscillation_rms(T, 1.0 / r.dt)), float(np.max(np.abs(T)))


def _step_ms(r):
    st = np.asarray(r.step_times_s) * 1e3
    return float(np.median(st)), float(np.percentile(st, 99))


def _best(runs):
    """Best (smallest) median and p99 over repeated runs."""
    return min(r[0] for r in runs), min(r[1] for r in runs)


def _machine() -> dict:
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    return {"load_average_1_5_15min": [round(v, 2) for v in load], "cpu_count": os.cpu_count(),
            "casadi": ca.__version__, "hpipm_direct": True}


def bench_nmpc(quick: bool = False) -> dict:
    """Run the NMPC benchmarks; figures at the top level, details under their keys.

    Parameters
    ----------
    quick : short runs and one repeat (< 60 s including first-time code generation
        of a few horizons; the figures are then indicative only).

    Returns
    -------
    dict
        ``nmpc_drive_step_ms_median``, ``nmpc_drive_step_ms_p99``,
        ``nmpc_drive_feedback_ms_median``, ``nmpc_drive_preparation_ms_median``,
        ``dompc_drive_step_ms_median``, ``nmpc_vs_dompc_speedup``,
        ``nmpc_tension_step_ms_median``, ``nmpc_tension_step_ms_p99``,
        ``horizon_scaling``, ``qp_solvers``, ``closed_loop``, ``rti_vs_ipopt``
        (full mode), ``targets`` (``{figure: {target, value, met}}``), ``machine``, ``notes``.
    """
    t_start = time.perf_counter()
    sections: dict = {}

    def _mark(name, t0=[t_start]):  # noqa: B006 - running clock of the sections
        t = time.perf_counter()
        sections[name] = t - t0[0]
        t0[0] = t

    repeats = 1 if quick else 3
    out: dict = {"quick": quick}
    one = build_model(load_preset("csp-f3"))
    mill = build_model(load_preset("csp-f2-f4"))
    impact = get_scenario("impact")
    dur = 0.8 if quick else 2.0

    # --- one-stand drive NMPC: the headline figure -----------------------------------------
    runs, stats = [], None
    for _ in range(repeats):
        c = NMPCDrive(horizon=30)
        r = simulate(one, impact, c, duration=dur)  # quiet samples, the force step, the free decay
        runs.append(_step_ms(r))
        if stats is None or runs[-1][0] <= min(x[0] for x in runs):
            stats = c.stats()
    med, p99 = _best(runs)
    out["nmpc_drive_step_ms_median"] = med
    out["nmpc_drive_step_ms_p99"] = p99
    out["nmpc_drive_feedback_ms_median"] = stats["feedback_ms_median"]
    out["nmpc_drive_preparation_ms_median"] = stats["preparation_ms_median"]
    out["nmpc_drive_fast_path_fraction"] = stats.get("qp_fast_path_fraction", 0.0)
    out["nmpc_drive_fallbacks"] = stats["fallbacks"]
    out["nmpc_drive_stats"] = stats
    _mark("drive")

    # --- the same OCP in do-mpc ------------------------------------------------------------
    try:
        # samples around the force step (quiet samples, the step, the constrained transient)
        dm_sc = dataclasses.replace(impact, t_start=0.47, duration=0.06 if quick else 0.2)
        d = DoMPCDrive(horizon=30)
        rd = simulate(one, dm_sc, d)
        out["dompc_drive_step_ms_median"] = float(np.median(np.asarray(d._t) * 1e3))
        out["nmpc_vs_dompc_speedup"] = out["dompc_drive_step_ms_median"] / med
        out["dompc_samples"] = len(d._t)
        out["dompc_failures"] = d.failures
        # the same OCP: do-mpc's inputs against the NMPC's over the same samples
        rn = simulate(one, dm_sc, NMPCDrive(horizon=30, rate_bound=False))
        out["dompc_window_nmpc_step_ms_median"] = _step_ms(rn)[0]
        out["dompc_input_range_Nm"] = float(np.ptp(rd[f"{one.mill.pivot}.torque_trim"]))
        out["dompc_vs_nmpc_max_shaft_torque_dev_Nm"] = float(np.max(np.abs(
            rd[f"{one.mill.pivot}.shaft_torque"] - rn[f"{one.mill.pivot}.shaft_torque"])))
        un, ud = rn[f"{one.mill.pivot}.torque_trim"], rd[f"{one.mill.pivot}.torque_trim"]
        out["dompc_vs_nmpc_max_input_dev_Nm"] = float(np.max(np.abs(un - ud)))
    except ImportError as e:  # pragma: no cover - do-mpc is a bench extra
        out["dompc_drive_step_ms_median"] = None
        out["nmpc_vs_dompc_speedup"] = None
        out["dompc_error"] = f"do-mpc not available: {e}"

    _mark("dompc")
    # --- horizon scaling and where the time goes ---------------------------------------------
    hs = {}
    for N in (10, 20, 30, 50):
        c = NMPCDrive(horizon=N)
        r = simulate(one, impact, c, duration=0.4 if quick else 1.0)
        s = c.stats()
        hs[str(N)] = {"step_ms_median": _step_ms(r)[0], "step_ms_p99": _step_ms(r)[1],
                      "feedback_ms_median": s["feedback_ms_median"],
                      "preparation_ms_median": s["preparation_ms_median"],
                      "fast_path_fraction": s.get("qp_fast_path_fraction", 0.0)}
    out["horizon_scaling"] = hs
    _mark("horizon_scaling")

    # --- QP back ends: the constraint-active samples around the force step ----------------------
    qs = {}
    probe = dataclasses.replace(impact, t_start=0.49, duration=0.03)  # the event at its 10th sample
    window = dataclasses.replace(impact, t_start=0.45, duration=0.15 if not quick else 0.07)
    cases = [("hpipm-direct", dict(qp_solver="hpipm")),
             ("hpipm-direct-no-fast-path", dict(qp_solver="hpipm", fast_path=False))]
    cases += [(s, dict(qp_solver="casadi-hpipm" if s == "hpipm" else s)) for s in available_qp_solvers()]
    ref_u = {}
    for label, kw in cases:
        try:
            c = NMPCDrive(horizon=30, **kw)
            r = simulate(one, probe, c)
            sc_used = probe
            if _step_ms(r)[0] < 5.0:  # fast enough for the longer window
                c = NMPCDrive(horizon=30, **kw)
                r = simulate(one, window, c)
                sc_used = window
            u = r[f"{one.mill.pivot}.torque_trim"]
            ref = ref_u.setdefault(sc_used.t_start, u)
            s = c.stats()
            qs[label] = {"step_ms_median": _step_ms(r)[0], "step_ms_p99": _step_ms(r)[1], "samples": int(u.size - 1),
                         "fallbacks": s["fallbacks"], "max_input_dev_Nm": float(np.max(np.abs(u - ref)))}
        except Exception as e:  # noqa: BLE001 - a plugin that fails is reported, not fatal
            qs[label] = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
    out["qp_solvers"] = qs
    _mark("qp_solvers")

    # --- three-stand tension NMPC --------------------------------------------------------------
    steady = get_scenario("steady")
    truns, tstats = [], None
    for _ in range(repeats):
        c = NMPCTension()
        r = simulate(mill, steady, c, duration=0.5 if quick else 1.5)
        truns.append(_step_ms(r))
        tstats = c.stats()
    tmed, tp99 = _best(truns)
    out["nmpc_tension_step_ms_median"] = tmed
    out["nmpc_tension_step_ms_p99"] = tp99
    out["nmpc_tension_fast_path_fraction"] = tstats.get("qp_fast_path_fraction", 0.0)
    out["nmpc_tension_stats"] = tstats
    _mark("tension")

    # --- closed-loop quality on the nonlinear three-stand plant --------------------------------
    from .controllers.lqr import LQRDrive, LQRTension

    cl = {}
    for scn in ("impact", "tail-out"):
        sc = get_scenario(scn)
        base = _osc(simulate(mill, sc, SpeedPI()), sc)
        row = {"pi_osc_rms_Nm": base[0], "pi_peak_Nm": base[1]}
        for label, ctrl in (("nmpc-drive", NMPCDrive()), ("lqr-drive", LQRDrive())):
            rr = simulate(mill, sc, ctrl)
            o = _osc(rr, sc)
            row[label] = {"osc_rms_Nm": o[0], "peak_Nm": o[1], "ratio_to_pi": o[0] / base[0], "status": rr.status,
                          "step_ms_median": _step_ms(rr)[0], "step_ms_p99": _step_ms(rr)[1]}
        cl[scn] = row
    for scn, window in (("steady", "all"), ("tail-out", "after")):
        sc = get_scenario(scn)
        base = _osc(simulate(mill, sc, SpeedPI()), sc, window=window)
        row = {"pi_osc_rms_Nm": base[0]}
        for label, ctrl in (("nmpc-tension", NMPCTension()), ("lqr-tension", LQRTension())):
            rr = simulate(mill, sc, ctrl)
            o = _osc(rr, sc, window=window)
            w = sc.windows(rr.t[-1])[window]
            sel = (rr.t >= w[0]) & (rr.t < w[1])
            dev = {g: float(np.sqrt(np.mean((rr[f"{g}.tension"][sel] / mill.mill.gap(g).sigma_ref - 1) ** 2)))
                   for g in mill.gaps}
            row[label] = {"osc_rms_Nm": o[0], "ratio_to_pi": o[0] / base[0], "tension_dev_rms_rel": dev,
                          "status": rr.status}
        cl[f"tension/{scn}"] = row
    out["closed_loop"] = cl
    out["nmpc_drive_vs_lqr_drive_rms_ratio_tail_out"] = (cl["tail-out"]["nmpc-drive"]["osc_rms_Nm"]
                                                         / cl["tail-out"]["lqr-drive"]["osc_rms_Nm"])
    out["nmpc_drive_vs_lqr_drive_rms_ratio_impact"] = (cl["impact"]["nmpc-drive"]["osc_rms_Nm"]
                                                       / cl["impact"]["lqr-drive"]["osc_rms_Nm"])
    out["nmpc_tension_vs_pi_rms_ratio_steady"] = cl["tension/steady"]["nmpc-tension"]["ratio_to_pi"]
    _mark("closed_loop")

    # --- real-time path against the converged reference path ----------------------------------
    if not quick:
        sc = get_scenario("impact")
        kw = dict(duration=0.56)  # 60 ms after the force step: the constraint-active transient
        rb = simulate(mill, sc, NMPCDrive(solver="ipopt"), **kw)
        ub, Tb = rb["F3.torque_trim"], rb["F3.shaft_torque"]
        rv = {"input_range_Nm": float(np.ptp(ub)), "ipopt_step_ms_median": _step_ms(rb)[0]}
        for split in (True, False):
            ra = simulate(mill, sc, NMPCDrive(split=split), **kw)
            rv[f"split={split}"] = {"max_input_dev_Nm": float(np.max(np.abs(ra["F3.torque_trim"] - ub))),
                                    "max_shaft_torque_dev_Nm": float(np.max(np.abs(ra["F3.shaft_torque"] - Tb)))}
        out["rti_vs_ipopt"] = rv
        _mark("rti_vs_ipopt")

    targets = {}
    for k, (op, v) in TARGETS.items():
        val = out.get(k)
        met = None if val is None else (val <= v if op == "<=" else val >= v)
        targets[k] = {"target": f"{op} {v:g}", "value": val, "met": met}
    out["targets"] = targets
    out["machine"] = _machine()
    out["notes"] = ("timings: best of %d runs (simulator's wall time of the controller call); "
                    "do-mpc: same continuous OCP, default collocation + IPOPT, no input-rate bound" % repeats)
    out["section_wall_s"] = sections
    out["total_wall_s"] = time.perf_counter() - t_start
    return out
