"""Export of ``nmpc-drive+ekf``: the real-time NMPC and its EKF as self-contained C99.

The numerics are the CasADi functions the Python design runs (:class:`~vibctl.controllers.nmpc.ocp.ShootingOCP`:
the preparation ``prep`` in two parts -- ``prep_qp``, the linearization at the shifted plan
and the QP data, then the Riccati factorization of the guessed active set stage by stage in
place with the stage function of an active-set correction --, the fast feedback, the rollout,
the RK4 step ``F``), the QP solver for the samples where the fast path fails -- the Python
design's own compiled function for the interior point
(:func:`~vibctl.controllers.nmpc.ipm.ipm_feedback_function`, the default) or the condensed
QP, ``qrqp`` on the full QP for a design with that, none for a design with HPIPM (a library)
or ``qp_solver=none`` (:func:`c_qp_solver`) --, and a
few small functions built here from the design's data: the tooth-line observer
(:class:`~vibctl.controllers.nmpc.observer.LineObserver`), the active-set guess after a full QP
solve and the LQR fallback law; the state predicted through the computation delay is
``ShootingOCP.predictor``.  The glue (the C template :data:`NMPC_RUNTIME`) mirrors the
per-sample logic of :class:`vibctl.controllers.nmpc.base.NMPCBase` with
``solver="rti"``: theta and the predicted scaled state, fast path with active-set corrections, the QP when it fails, accept / hold, the fallbacks
(shifted plan, LQR law, previous input), clipping, and the split preparation after the
command (``NAME_prepare``; ``NAME_step`` = ``NAME_feedback`` + ``NAME_prepare``).
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from vibctl.controllers.nmpc.rti import CONDENSED_QP, IPM_QP, NO_QP
from vibctl.plant.params import ParameterError
from vibctl.export.c_text import reset_and_schedule_c
from vibctl.controllers.nmpc import NMPCDrive
from vibctl.controllers.nmpc.rti import SLACK_ACTIVE
from vibctl.controllers.nmpc.ipm import IPM_MU0, ipm_feedback_function
from vibctl.controllers.nmpc.budget import operation_count
from vibctl.controllers.nmpc.qp import conic_feedback, riccati_stage, SCALAR_MAX
from vibctl.controllers.lqr import flag_indices
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.trim import trim as solve_trim, TrimError
from vibctl.export.tables import run_context, STANDARD_PASSES
from vibctl import __version__
from vibctl.registry import make_controller
from vibctl.loop.simulate import measurement_names
from vibctl.export.c_text import (bite_c, bite_tables, c_array, c_identifier, c_literal as _lit, ekf_fields,
                                  generated_numerics, header_text, source_head)
from vibctl.controllers.bite import BiteFeedforward
from vibctl.export.readme import nmpc_readme_text, state_bytes_lp64
from vibctl.export.writer import base_name, ekf_part, write_export
from vibctl.export.templating import fill, template

__all__ = ["NMPCDesign", "nmpc_design", "nmpc_functions", "restart_trims", "QP_NAME", "NMPC_RUNTIME"]

QP_NAME = "qrqp"  # CasADi's active-set QP solver (code-generatable): in the generated code for a qrqp design
# (10-60 ms per such sample here: not real time at 1 ms).  The interior point and the condensed QP are
# generated from the Python design's own functions; a design with HPIPM behind the fast path (a
# library) is generated with no QP solver there (as qp_solver="none": the fast path and its
# corrections only, in bounded time; a sample they do not solve gets the fallback input, the shifted
# plan).


class NMPCDesign:
    """The Python ``nmpc-drive`` design as the export reads it: controller, its export description
    (:class:`~vibctl.controllers.nmpc.description.NMPCExportDescription`), prediction model,
    transcription."""

    def __init__(self, ctrl, ctx):
        self.ctrl, self.ctx = ctrl, ctx
        self.description = d = ctrl.export_description()
        self.pm, self.ocp = d.pm, d.ocp
        self.n_delay = int(d.n_delay)
        self.line_obs = d.line_observer


def nmpc_design(model, ctrl, ctx, with_estimator: bool = True) -> NMPCDesign:
    """Set ``ctrl`` (a fresh :class:`~vibctl.controllers.nmpc.NMPCDrive`) up for the run context ``ctx``.

    With an estimator the Python controller switches, at its first sample, to the prediction
    model with the tooth-line internal model; the export starts there.

    Raises
    ------
    ParameterError
        For options the generated runtime does not carry (``solver`` other than ``"rti"``,
        ``split=False``, ``fast_path=False``, a ``time_budget``, ``qp_solver`` other than
        HPIPM, the interior point, the condensed QP, qrqp or none).
    """
    if isinstance(ctrl, BiteFeedforward):  # the head-bite feedforward composed around it: its design
        ctrl = ctrl.inner
    if not isinstance(ctrl, NMPCDrive):
        raise ParameterError(f"controller {ctrl.name!r} is not nmpc-drive")
    rs, qps = ctrl.runtime_settings, ctrl.qp_settings
    bad = [(k, v) for k, v, ok in (("solver", rs.solver, rs.solver == "rti"), ("split", rs.split, rs.split),
                                   ("fast_path", rs.fast_path, rs.fast_path),
                                   ("time_budget", rs.time_budget, rs.time_budget is None),
                                   ("deadline_clock", rs.deadline_clock, rs.deadline_clock in ("flops", "off")),
                                   ("qp_solver", qps.qp_solver,
                                    qps.qp_solver in ("hpipm", QP_NAME, NO_QP, CONDENSED_QP, IPM_QP, None))) if not ok]
    if bad:
        k, v = bad[0]
        raise ParameterError(f"export of nmpc-drive supports solver='rti', split=True, fast_path=True, "
                             f"time_budget=None, deadline_clock flops or off, qp_solver ipm, hpipm, condensed, qrqp or none "
                             f"(got {k}={v!r})")
    ctrl.reset(ctx)
    if with_estimator:  # as the first sample with a disturbance estimate does
        ctrl.use_line_model()
    return NMPCDesign(ctrl, ctx)


def _named(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (its generated C symbol), same inputs and outputs: ``f``'s own
    expression graph (SX or MX), not a call of ``f`` (which would copy every output once more)."""
    if f.is_a("SXFunction"):
        ins = f.sx_in()
        return ca.Function(name, ins, f.call(ins), f.name_in(), f.name_out(), {"cse": True})
    ins = f.mx_in()
    # an MX function inlined; any other kind (a map, a solver plugin) called
    return ca.Function(name, ins, f.call(ins, f.is_a("MXFunction"), False), f.name_in(), f.name_out())


def line_observer_function(lo, name: str) -> ca.Function:
    """``(xo, d) -> (xo_next, d0, xd)``: one update of the :class:`LineObserver` ``lo`` (steady-state gain,
    prediction and correction in one product as there: ``x+ = M x + L d``)."""
    n = lo.F.shape[0]
    x = ca.SX.sym("xo", n)
    y = ca.SX.sym("d")
    xn = ca.mtimes(ca.DM(lo.M), x) + ca.DM(lo.L) * y
    lines = xn[1:] if lo.G is None else ca.mtimes(ca.DM(lo.G), xn[1:])
    return ca.Function(name, [x, y], [xn, xn[0], lines], ["xo", "d"], ["xo_next", "d0", "xd"])


def lqr_function(ocp, K: np.ndarray, name: str) -> ca.Function:
    """``(zh, theta) -> u``: the fallback law ``u = -Du K (zh - zh_eq(theta))`` of ``NMPCBase._lqr`` (SI units)."""
    zh = ca.MX.sym("zh", ocp.nzh)
    th = ca.MX.sym("theta", ocp.pm.ntheta)
    zeq = ocp.equilibrium(th)
    zeq_s = ca.vertcat((zeq - ca.DM(ocp.z_off)) / ca.DM(ocp.Dz), ca.DM.zeros(ocp.pm.nu))
    u = ca.DM(ocp.Du) * (-ca.mtimes(ca.DM(K), zh - zeq_s))
    return ca.Function(name, [zh, th], [u], ["zh", "theta"], ["u"])


def guess_function(ocp, name: str) -> ca.Function:
    """``(w, qp_data) -> act``: the active-set guess of ``RTISolver.accept`` after a full QP solve.

    From the plan ``w`` and the QP just solved (``qp_data``, its linearization point and rows),
    per stage ``[bound (nu), rate (nu), slack (ns), hard row (hard_fix)]``, -1 lower / +1 upper
    / 0 (``RTISolver._set_guess`` and ``RTISolver._soft_guess``): a bound and a rate limit at
    once keep the tighter (on the same side the rate limit where the rate-limited input stays
    inside the bound), else the bound; a slack above ``SLACK_ACTIVE`` on the side of its soft
    row that holds at the QP step (the smaller gap to its bound); no hard row.  (After the fast
    path the guess is the fast feedback's own output.)
    """
    N, nzh, nw, nu, nz = ocp.N, ocp.nzh, ocp.nw, ocp.pm.nu, ocp.pm.nz
    ns, nhf, nh, ng = ocp.nv - nu, ocp.hard_fix.size, ocp.hard.size, ocp.ng
    w = ca.SX.sym("w", ocp.n_w)
    data = ca.SX.sym("qp_data", ocp.n_data)
    dw = w - data[ocp.off_w:ocp.off_w + ocp.n_w]
    atol = 1e-6 * (ocp.uub_s - ocp.ulb_s)
    lo, hi = ocp.ulb_s + atol, ocp.uub_s - atol
    rlo, rhi = -ocp.du_s + atol, ocp.du_s - atol
    out = []
    for k in range(N):
        U = w[k * nw + nzh:k * nw + nzh + nu]
        Up = w[k * nw + nz:k * nw + nzh]
        Sl = w[k * nw + nzh + nu:(k + 1) * nw]
        dU = U - Up
        ab, ar = [], []
        for j in range(nu):
            b = ca.if_else(U[j] >= hi[j], 1, 0) - ca.if_else(U[j] <= lo[j], 1, 0)
            r = ca.if_else(dU[j] >= rhi[j], 1, 0) - ca.if_else(dU[j] <= rlo[j], 1, 0)
            rl = Up[j] + r * ocp.du_s[j]  # the rate-limited input
            tight = ca.logic_and(b * r > 0, ca.if_else(b > 0, ocp.uub_s[j] - rl, rl - ocp.ulb_s[j]) > 0)
            b = ca.if_else(tight, 0, b)
            ab.append(b)
            ar.append(ca.if_else(b != 0, 0, r))
        soft = []
        if ns:
            C = ca.reshape(data[ocp.layout["C"][k]:ocp.layout["C"][k] + ng * nzh], ng, nzh)
            D = ca.reshape(data[ocp.layout["D"][k]:ocp.layout["D"][k] + ng * ocp.nv], ng, ocp.nv)
            lg = data[ocp.layout["lg"][k]:ocp.layout["lg"][k] + ng]
            ug = data[ocp.layout["ug"][k]:ocp.layout["ug"][k] + ng]
            y = ca.mtimes(C, dw[k * nw:k * nw + nzh]) + ca.mtimes(D, dw[k * nw + nzh:(k + 1) * nw])
            for j in range(ns):
                iu, il = nh + 2 * j, nh + 2 * j + 1
                side = ca.if_else(ug[iu] - y[iu] <= y[il] - lg[il], 1, -1)
                soft.append(ca.if_else(Sl[j] > SLACK_ACTIVE, side, 0))
        out += ab + ar + soft + [ca.DM(0)] * nhf
    return ca.Function(name, [w, data], [ca.vertcat(*out)], ["w", "qp_data"], ["act"])


def riccati_stage_function(ocp, name: str) -> ca.Function:
    """``(P, p, blk, act) -> (P, p, ric)``: one stage of the active-set Riccati recursion of
    ``ocp.riccati`` (:func:`~vibctl.controllers.nmpc.qp.riccati_stage`), the cost-to-go dense.

    An active-set correction that changes the guess only up to stage ``k`` leaves the Riccati
    blocks of the later stages as they are: the generated code repeats the recursion from stage
    ``k`` down to 0 only, starting from the cost-to-go stored in stage ``k``'s block (the terminal
    weight for the last stage).  The same stage function on the same inputs as the full sweep:
    the blocks are those of ``ocp.riccati``, exactly.
    """
    back, sp_P, sp_p = riccati_stage(ocp)
    nzh = ocp.nzh
    # scalar code (the stage's SX inlined, one flat function: no sparse copies around the call)
    # where the recursion itself is scalar, else the MX call of the stage
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    P, p = X.sym("P", nzh, nzh), X.sym("p", nzh)
    blk, a = X.sym("blk", ocp.L), X.sym("act", ocp.n_act)
    Pn, pn, ric = back(ca.project(ca.tril(P), sp_P), ca.project(p, sp_p), blk, a)
    return ca.Function(name, [P, p, blk, a], [ca.densify(ca.tril2symm(Pn)), ca.densify(pn), ca.densify(ric)],
                       ["P", "p", "blk", "act"], ["P_prev", "p_prev", "ric"], {"cse": X is ca.SX})


def c_qp_solver(design) -> str:
    """The QP solver of the generated code behind the fast path: the interior point
    (:data:`~vibctl.controllers.nmpc.rti.IPM_QP`), the condensed QP
    (:data:`~vibctl.controllers.nmpc.rti.CONDENSED_QP`) or qrqp on the full QP for a design with
    that, else none (:data:`~vibctl.controllers.nmpc.rti.NO_QP`: the fast path only, bounded time);
    ``design`` an :class:`~vibctl.controllers.nmpc.description.NMPCExportDescription` (or anything
    with its ``qp_solver``)."""
    return design.qp_solver if design.qp_solver in (QP_NAME, CONDENSED_QP, IPM_QP) else NO_QP


def budget_qp_iterations(d) -> int:
    """The interior-point iterations of the generated code: the design's ``qp_iter_max``, or fewer
    where the per-sample operation budget cuts them (:attr:`~vibctl.controllers.nmpc.budget.SampleBudget.qp_iterations`)."""
    b = d.budget
    if b is None or b.limit is None or c_qp_solver(d) != IPM_QP:
        return int(d.qp_iter_max)
    return int(b.qp_iterations)


def budget_defines(d) -> str:
    """The C ``#define`` lines of the per-sample operation budget (``HAS_BUDGET_ 0`` without one)."""
    b = d.budget
    if b is None or b.limit is None:
        return "#define HAS_BUDGET_ 0\n#define QP_CUT_ 0\n#define QP_NONE_FITS_ 0\n#define BUDGET_LIMIT_ 0.0\n" \
               "#define OPS_PREDICT_ 0.0\n#define OPS_PREP_ 0.0\n#define OPS_FAST_ 0.0\n#define OPS_RIC_ 0.0\n" \
               "#define OPS_QP_RESERVE_ 0.0\n#define OPS_QP_BASE_ 0.0\n#define OPS_QP_ITER_ 0.0\n#define QP_ITER_K_ 0"
    ipm = c_qp_solver(d) == IPM_QP
    k = b.qp_iterations if ipm else int(d.qp_iter_max)
    rows = [("HAS_BUDGET_", 1), ("QP_CUT_", int(ipm and k < d.qp_iter_max)), ("QP_NONE_FITS_", int(ipm and k == 0)),
            ("BUDGET_LIMIT_", _lit(float(b.limit))), ("OPS_PREDICT_", _lit(float(b.predict))),
            ("OPS_PREP_", _lit(float(b.prep))), ("OPS_FAST_", _lit(float(b.fast))), ("OPS_RIC_", _lit(float(b.ric))),
            ("OPS_QP_RESERVE_", _lit(float(b.qp_reserve if ipm else 0))), ("OPS_QP_BASE_", _lit(float(b.qp_base))),
            ("OPS_QP_ITER_", _lit(float(b.qp_iter))), ("QP_ITER_K_", int(k))]
    return "\n".join(f"#define {n} {v}" for n, v in rows)


def nmpc_functions(design: NMPCDesign, cname: str) -> list:
    """The CasADi functions of the generated NMPC, named ``cname_*`` (see the module docstring)."""
    ocp, d = design.ocp, design.description
    fs = [_named(getattr(ocp, n), f"{cname}_{n}") for n in ("prep_qp", "fast_feedback", "rollout", "F")]
    fs.append(riccati_stage_function(ocp, f"{cname}_ric_stage"))
    if c_qp_solver(d) == CONDENSED_QP:  # the Python design's own compiled functions: qrqp on the condensed
        # QP (qp_data, zh0, active, warm) and the interior point behind it (qp_data, zh0); cname_full_qp
        # (templates/nmpc_cqp.c.in) calls them as the Python design does
        fs.append(_named(d.qp_function, f"{cname}_cqp"))
        fs.append(_named(d.qp_backup_function, f"{cname}_cqp_ipm"))
    elif c_qp_solver(d) == IPM_QP:  # the Python design's own compiled function
        # (qp_data, zh0) -> as conic_feedback's output; under an operation budget that cuts its
        # iterations, the same function with the budget's iterations (the rest are skipped anyway)
        k = budget_qp_iterations(d)
        mu0 = design.ctrl.qp_settings.hpipm_mu0
        qf = d.qp_function if k >= d.qp_iter_max else ipm_feedback_function(
            ocp, max(k, 1), float(d.qp_tol), IPM_MU0 if mu0 is None else float(mu0))
        fs.append(_named(qf, f"{cname}_full_qp"))
    elif c_qp_solver(d) != NO_QP:
        fs.append(_named(conic_feedback(ocp, QP_NAME, {}), f"{cname}_full_qp"))
    fs.append(lqr_function(ocp, d.K, f"{cname}_lqr"))
    if c_qp_solver(d) != NO_QP:
        fs.append(guess_function(ocp, f"{cname}_guess"))
    # over the controller's sample (the shooting interval is `interval` samples)
    fs.append(_named(ocp.predictor(design.n_delay, d.dt)[0], f"{cname}_predict"))
    if design.line_obs is not None:
        fs.append(line_observer_function(design.line_obs, f"{cname}_lineobs"))
    return fs


def restart_trims(model, scenario: str, dt: float, conditions: str, ctx) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(flags, trim_x)`` per strip-presence configuration of the pass and the preset's standard
    passes, the pass's initial one first: the estimator's restart points (``MillEKF._restart``
    solves the trim of the schedule it is told; the export solves it ahead, per configuration)."""
    fi = flag_indices(model)
    out, seen = [], set()

    def add(p):
        key = tuple(int(v > 0.5) for v in np.asarray(p)[fi])
        if key in seen:
            return
        seen.add(key)
        try:
            x = solve_trim(model, np.asarray(p, float)).x
        except (TrimError, ValueError, np.linalg.LinAlgError):
            x = ctx.trim.x
        out.append((np.array(key, dtype=int), np.asarray(x, float).copy()))

    seen.add(tuple(int(v > 0.5) for v in np.asarray(ctx.trim.p)[fi]))
    out.append((np.array([int(v > 0.5) for v in np.asarray(ctx.trim.p)[fi]], dtype=int), ctx.trim.x.copy()))
    for name in (scenario,) + tuple(n for n in STANDARD_PASSES if n != scenario):
        sc = get_scenario(name)
        try:
            sc.check(model)
        except ParameterError:
            continue
        P = sc.schedule(model, sc.times(dt))
        # configurations settled for a while (not the 10 ms load ramps)
        for k in range(P.shape[1]):
            if k + 20 < P.shape[1] and np.array_equal(P[fi, k], P[fi, k + 20]):
                add(P[:, k])
    return out


NMPC_RUNTIME = "nmpc_runtime.c.in"
"""The template file (in ``vibctl/export/templates``) of the generated NMPC's runtime: tables, the
per-sample logic, init / reset / schedule / prepare / feedback / step."""
NMPC_CQP = "nmpc_cqp.c.in"
"""The template file of ``cname_full_qp`` for ``qp_solver=condensed``: qrqp on the condensed QP, a failed
solve's output made not finite, the interior point where the cold solve fails too."""


def _sizes(design, model) -> dict:
    ocp, pm = design.ocp, design.pm
    lo = design.line_obs
    f = ocp.fast_feedback
    return {"nx": model.nx, "nu_plant": model.nu, "np": model.np_, "ns": len(model.stands), "N": ocp.N, "nu": pm.nu,
            "nv": ocp.nv, "nzh": ocp.nzh, "n_w": ocp.n_w, "ntheta": pm.ntheta, "n_data": ocp.n_data,
            "off_w": ocp.off_w, "off_ric": ocp.off_ric, "off_qn": ocp.N * ocp.L, "nstage": ocp.L,
            "nric1": ocp.L_ric, "off_p1": ocp.ric_sizes["K"] + ocp.ric_sizes["kf"],
            "nS2": 2 * ocp.nzh ** 2, "nzh2": 2 * ocp.nzh, "nric": ocp.N * ocp.L_ric, "n_delay": design.n_delay,
            "nact": ocp.N * ocp.n_act, "na": ocp.n_act, "n_fast": f.nnz_out(0), "n_qp": pm.nu + 3 + ocp.n_w if c_qp_solver(design.description) != NO_QP else 1, "nS": ocp.nzh ** 2,
            "nxo": lo.F.shape[0] if lo is not None else 1, "nxd": max(2 * len(pm.lines), 1),
            "nxi": max(pm.n_int, 1), "npend": max(design.n_delay * pm.nu, 1)}


def export_nmpc(model, controller: str, out, *, preset: str, scenario: str, dt: float, conditions: str) -> dict:
    """Write ``nmpc-drive+ekf`` designed on ``model`` into ``out`` (see
    :func:`vibctl.export.export_controller`); returns the contents of ``out/export.json``."""
    base = base_name(controller)
    if not base.endswith("+ekf"):
        raise ParameterError(f"controller {controller!r}: the export of the NMPC carries its estimator; "
                             f"use {base}+ekf")
    cname = c_identifier(base)
    ctrl, _ = make_controller(controller)
    ff = ctrl if isinstance(ctrl, BiteFeedforward) else None  # the head-bite feedforward: the design inside
    ctrl = ff.inner if ff is not None else ctrl
    sc = get_scenario(scenario)
    ctx = run_context(model, sc, dt, ctrl, conditions)
    bite = None
    if ff is not None:  # the stands it waits for on this pass and their constants (none: the C without it)
        ff.reset(ctx)
        bite = bite_tables(ff, measurement_names(model), model.mill.stand_names) if ff.tracked() else None
    design = nmpc_design(model, ctrl, ctx)
    ocp, pm, d = design.ocp, design.pm, design.description
    if pm.n_int not in (0, pm.nu) and pm.nu != 1:
        raise ParameterError(f"export needs one input integral per input (got {pm.n_int} for {pm.nu} inputs)")
    y_read = tuple(measurement_names(model))
    ekf_functions, e, y_names = ekf_part(model, controller, ctx, cname, dt, y_read)
    functions = ekf_functions + nmpc_functions(design, cname)
    numerics, work = generated_numerics(cname, functions)
    z = _sizes(design, model)
    fields = ekf_fields(model.nx + len(model.stands), model.nu, len(model.stands), model.np_, e)
    fields += fill("nmpc_state_fields.h.in", **z, **work).splitlines()
    fields.append(f"  double p_fb[{model.np_}];     /* schedule of the last feedback */")
    if bite is not None:
        fields += fill("bite_fields.h.in", nb=len(bite["stands"])).splitlines()
    fields = "\n".join(fields)
    nz = model.nx + len(model.stands)
    h = header_text(cname, controller, preset, __version__, dt, len(y_names), model.nu, model.np_, model.nx, nz,
                    fields, bite is not None)
    h = h.replace("\n#endif\n", "\n" + fill("nmpc_api.h.in", cname=cname) + "\n\n#endif\n")
    h = h.replace("a reading missing or no gain for the configuration */",
                  "a reading missing or rejected, or the QP failed (fallback input) */")
    h = h.replace("estimator restarted or command not finite (u set to 0) */", "estimator restarted */")
    # tables
    trims = restart_trims(model, scenario, dt, conditions, ctx)
    fi = flag_indices(model)
    tab = [c_array("int", "FLAG_INDEX_", fi), c_array("double", "P_INIT_", ctx.trim.p), c_array("double", "X_INIT_", ctx.trim.x),
           c_array("double", "Z_INIT_", e["z0"]), c_array("double", "P0_", e["P0_lower"]),
           c_array("double", "R_DIAG_", e["r_diag"]), c_array("double", "ZREF_", e["zref"]),
           c_array("double", "BOUND_", np.where(np.isfinite(e["bound"]), e["bound"], 1e300))]
    if e["auto"]:
        tab += [c_array("int", "IUT_", e["iuT"]), c_array("int", "IXI_", e["ixI"])]
    lo_mask = np.asarray(pm.u_lb, float)
    tab += [c_array("double", "DU_", ocp.Du), c_array("double", "DU_MAX_", d.du_max),
            c_array("double", "U_LB_", lo_mask), c_array("double", "U_UB_", np.asarray(pm.u_ub, float)),
            c_array("double", "S_TERM_", d.S),
            c_array("int", "U_INDEX_", pm.u_index),
            c_array("int", "INT_U_", [i if pm.nu == pm.n_int else 0 for i in range(max(pm.n_int, 1))])]
    rows = []
    for k, (flags, tx) in enumerate(trims):
        # the terminal weight of the configuration (the Python design's terminal_weight, the layout of S)
        s_k = np.asarray(design.ctrl.terminal_weight(flags), float).ravel(order="F")
        tab += [c_array("int", f"FLAGS_{k}_", flags), c_array("double", f"trim_x_{k}_", tx),
                c_array("double", f"S_TERM_{k}_", s_k)]
        rows.append(f"  {{FLAGS_{k}_, trim_x_{k}_, S_TERM_{k}_}}")
    ekf_defs = "\n".join([f"#define DELAY_ {e['delay']}", f"#define HAS_AUTO_ {int(e['auto'])}",
                          f"#define I_SL_ {e['i_sl']}", f"#define HAS_GATE_ {int(e['gate'] is not None)}",
                          f"#define GATE_ {_lit(e['gate'] or 0.0)}", f"#define GATE_RESET_ {e['gate_reset']}",
                          f"#define GATE_MS_RATE_ {_lit(__import__('vibctl.estimation.ekf', fromlist=['x']).GATE_MS_RATE)}",
                          f"#define STALE_SAMPLES_ {int(e['stale_samples'] or 0)}",
                          f"#define NXD_ {2 * len(pm.lines)}", f"#define NXO_ {z['nxo']}", f"#define NACT_ {z['nact']}",
                          f"#define NA_ {z['na']}",
                          f"#define NXI_ {pm.n_int}", f"#define AUX_A_ {_lit(d.aux_a)}",
                          f"#define AUX_B_ {_lit(d.aux_b)}"])
    CN = cname.upper()
    comp = int(getattr(ctx, "comp_delay_steps", 0) or 0)
    rt = fill(NMPC_RUNTIME, cname=cname, CN=CN, ny=len(y_read), nz=nz, npl=nz * (nz + 1) // 2, nf=len(fi),
                             ncfg=len(trims), comp=comp, max_corr=int(d.max_corrections),
                             interval=int(d.interval), has_qp=int(c_qp_solver(d) != NO_QP),
                             has_cqp=int(c_qp_solver(d) == CONDENSED_QP), has_tol=int(d.reprepare_tol > 0),
                             tol=_lit(d.reprepare_tol),
                             has_lines=int(design.line_obs is not None), i_d=int(d.i_stand),
                             ekf_defs=ekf_defs + "\n" + budget_defines(d),
                             tables="\n".join(tab), cfg_rows=",\n".join(rows),
                             init_ekf=template("ekf_init.c.in"), reset_schedule=reset_and_schedule_c(cname, CN),
                             step_ekf=fill("ekf_step.c.in", cname=cname, CN=CN),
                             bite_code=bite_c(cname, CN, bite) if bite is not None else "",
                             bite_call="  bite_step_(s, y, u);\n" if bite is not None else "",
                             **{k: v for k, v in z.items() if k not in ("nu_plant",)}, nu_plant=model.nu)
    if c_qp_solver(d) == CONDENSED_QP:
        numerics += "\n" + fill(NMPC_CQP, cname=cname, nu=pm.nu, n_qp=z["n_qp"]) + "\n"
    c = source_head(cname, controller, preset, __version__) + numerics + "\n" + rt + "\n"
    meta = {
        "name": cname, "controller": controller, "preset": preset, "scenario": scenario, "conditions": conditions,
        "dt": float(dt), "ny": len(y_names), "nu": model.nu, "np": model.np_, "nx": model.nx,
        "y_names": list(y_names), "u_names": list(model.input_names), "p_names": list(model.schedule_names),
        "estimator": "ekf", "meas_delay_steps": int(getattr(ctx, "meas_delay_steps", 0) or 0),
        "comp_delay_steps": comp, "automation_inputs": bool(e["auto"]),
        "configurations": [{"flags": [int(v) for v in f]} for f, _ in trims],
        "flag_names": [model.schedule_names[i] for i in fi],
        "bite": None if bite is None else {"stands": list(bite["stands"]), "amp_Nm": [float(a) for a in bite["amp_Nm"]],
                                           "source": bite["settings"].source, "speed": bite["settings"].speed},
        "nmpc": {"stand": d.stand, "horizon": ocp.N, "interval": int(d.interval),
                 "shooting_interval_s": float(ocp.dt), "reprepare_tol": float(d.reprepare_tol),
                 "qp_solver_c": c_qp_solver(d), "qp_solver_python": d.qp_solver,
                 "qp_iter_max": int(d.qp_iter_max), "qp_tol": float(d.qp_tol),
                 "max_corrections": int(d.max_corrections), "nzh": ocp.nzh, "nv": ocp.nv, "ng": ocp.ng,
                 "u_name": [model.input_names[i] for i in pm.u_index], "u_lb": [float(v) for v in pm.u_lb],
                 "u_ub": [float(v) for v in pm.u_ub], "lines_rad_s": [float(v) for v in pm.lines],
                 "split": True, "deadline_clock": d.deadline_clock, "deadline": float(ctrl.runtime_settings.deadline),
                 "budget": None if d.budget is None else d.budget.as_dict(),
                 "qp_iter_max_c": budget_qp_iterations(d),
                 "flops_ekf": int(sum(operation_count(f) for f in ekf_functions))},
        "counters": ["restarts", "missing_samples", "fallbacks", "lqr_fallbacks", "failures", "clipped",
                     "fast_path", "qp_solves", "corrections", "rejected", "deadline_misses",
                     "feedback_preparations"],
        "split_api": True,
        "vibctl": __version__,
    }
    meta["state_bytes_lp64"] = state_bytes_lp64(fields)
    readme = nmpc_readme_text(meta, model, ctx)
    write_export(out, cname, h, c, readme, meta)
    return meta


class _GeneratedQP:
    """The QP back-end of the generated C (:func:`~vibctl.controllers.nmpc.qp.conic_feedback` with
    ``qrqp``, same options, same success test) behind the interface the real-time iteration
    calls HPIPM through (``load``, ``solve``, ``u0``, ``step``, ``iterations``)."""

    def __init__(self, rti):
        self.rti, self.ocp = rti, rti.ocp
        self.f = conic_feedback(self.ocp, QP_NAME, {})
        self.iterations = 0
        self._dw = np.zeros(self.ocp.n_w)

    def load(self) -> None:
        pass

    def solve(self, dx0) -> int:
        ocp, nu = self.ocp, self.ocp.pm.nu
        wbar = self.rti.wbar
        out = np.asarray(self.f(self.rti.data, wbar[:ocp.nzh] + dx0)).ravel()
        W = out[nu + 3:]
        self._dw = W - wbar
        ok = bool(np.isfinite(out).all()) and out[nu] < 1e-6 * max(1.0, float(np.abs(W).max()))
        return 0 if ok else 1

    def u0(self) -> np.ndarray:
        nzh = self.ocp.nzh
        return self._dw[nzh:nzh + self.ocp.nv]

    def step(self) -> np.ndarray:
        return self._dw


class SameQPReference:
    """The Python ``nmpc-drive`` design with the generated C's algorithm where the fast path fails:
    no QP solver (``qp_solver="none"``, the shifted plan) or the fast path followed by ``qrqp``
    (the Python design with ``qp_solver="qrqp"`` has no fast path); every other step of the
    real-time iteration (fast path, corrections, accept / hold, fallbacks) is the Python
    controller's own.  The reference of the export check (see :func:`vibctl.export.check_export`).

    Parameters
    ----------
    ctrl : a fresh ``nmpc-drive`` controller (:class:`~vibctl.controllers.nmpc.NMPCDrive`).
    qp_solver : the generated code's, ``"none"`` or ``"qrqp"``.
    """

    speed_loop = True

    def __init__(self, ctrl, qp_solver: str = QP_NAME):
        if qp_solver not in (NO_QP, QP_NAME):
            raise ParameterError(f"qp_solver={qp_solver!r}; valid: {NO_QP}, {QP_NAME}")
        self.ctrl, self.qp_solver = ctrl, qp_solver
        if qp_solver == NO_QP:
            ctrl.qp_settings = dataclasses.replace(ctrl.qp_settings, qp_solver=NO_QP)
        self.name = ctrl.name + f" (qp {qp_solver})"

    def reset(self, ctx) -> None:
        nmpc_design(ctx.model, self.ctrl, ctx)  # reset, and the tooth-line model its first sample would switch to
        if self.qp_solver == QP_NAME:
            self.ctrl.rti.qp = _GeneratedQP(self.ctrl.rti)

    def __call__(self, obs):
        return self.ctrl(obs)

    def stats(self) -> dict:
        return self.ctrl.stats()
