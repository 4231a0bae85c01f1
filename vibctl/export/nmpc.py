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
``ShootingOCP.predictor``.  The glue (:data:`NMPC_RUNTIME`) mirrors the
per-sample logic of :class:`vibctl.controllers.nmpc.controllers._NMPC` with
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
from vibctl.controllers.nmpc.qp import conic_feedback, riccati_stage, SCALAR_MAX
from vibctl.controllers.lqr import flag_indices
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.trim import trim as solve_trim, TrimError
from vibctl.export.tables import run_context, STANDARD_PASSES
from vibctl import __version__
from vibctl.registry import make_controller
from vibctl.loop.simulate import measurement_names
from vibctl.export.c_text import c_array, c_identifier, c_literal as _lit, ekf_fields, generated_numerics, header_text, INIT_EKF, SOURCE_HEAD, STEP_EKF
from vibctl.export.readme import nmpc_readme_text, state_bytes_lp64
from vibctl.export.writer import base_name, ekf_part, write_export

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
    if not isinstance(ctrl, NMPCDrive):
        raise ParameterError(f"controller {ctrl.name!r} is not nmpc-drive")
    rs, qps = ctrl.runtime_settings, ctrl.qp_settings
    bad = [(k, v) for k, v, ok in (("solver", rs.solver, rs.solver == "rti"), ("split", rs.split, rs.split),
                                   ("fast_path", rs.fast_path, rs.fast_path),
                                   ("time_budget", rs.time_budget, rs.time_budget is None),
                                   ("qp_solver", qps.qp_solver,
                                    qps.qp_solver in ("hpipm", QP_NAME, NO_QP, CONDENSED_QP, IPM_QP, None))) if not ok]
    if bad:
        k, v = bad[0]
        raise ParameterError(f"export of nmpc-drive supports solver='rti', split=True, fast_path=True, "
                             f"time_budget=None, qp_solver ipm, hpipm, condensed, qrqp or none (got {k}={v!r})")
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
    """``(zh, theta) -> u``: the fallback law ``u = -Du K (zh - zh_eq(theta))`` of ``_NMPC._lqr`` (SI units)."""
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


def nmpc_functions(design: NMPCDesign, cname: str) -> list:
    """The CasADi functions of the generated NMPC, named ``cname_*`` (see the module docstring)."""
    ocp, d = design.ocp, design.description
    fs = [_named(getattr(ocp, n), f"{cname}_{n}") for n in ("prep_qp", "fast_feedback", "rollout", "F")]
    fs.append(riccati_stage_function(ocp, f"{cname}_ric_stage"))
    if c_qp_solver(d) in (CONDENSED_QP, IPM_QP):  # the Python design's own compiled function
        # (condensed: (qp_data, zh0, active, warm), ipm: (qp_data, zh0)) -> as conic_feedback's output
        fs.append(_named(d.qp_function, f"{cname}_full_qp"))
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


NMPC_STATE_FIELDS = """\
  double p[{np}];        /* schedule in use */
  double u_prev[{nu_plant}];   /* command returned by the last call (plant input vector) */
  double u_act[{nu_plant}];    /* command that acted during the last sample */
  double theta[{ntheta}];   /* NMPC parameters of the sample: [x_hat, p, d0] */
  double zh[{nzh}];      /* scaled augmented state (predicted through the computation delay) */
  double zh_tmp[{nzh}];
  double v[{nv}];        /* stage controls [u, slacks] of a prediction step */
  double w[{n_w}];      /* the plan (scaled) */
  double act[{nact}];     /* guessed active set, per stage [bound, rate, slack, hard row]: -1 / 0 / +1 */
  double act1[{nact}];    /* the guesses one and two corrections back (stall and cycle test) */
  double act2[{nact}];
  double act_prep[{nact}];  /* the guess the preparation factorizes */
  double data[{n_data}];   /* prepared QP: stage data, terminal cost, linearization point, Riccati blocks */
  double fast[{n_fast}];   /* fast feedback: [u0, violations (3), dw, next guess] */
  double qp_out[{n_qp}];  /* QP: [u0, violation (KKT residual), two solver figures, w] */
  double S[{nS}];       /* terminal weight (design) */
  double ric_P[{nS2}];   /* cost-to-go of a partial Riccati sweep (dense), two buffers */
  double ric_p[{nzh2}];
  double xo[{nxo}];       /* tooth-line observer state [d0, c1, s1, ...] */
  double xd[{nxd}];       /* tooth-line states of the prediction */
  double xi[{nxi}];       /* input integrals */
  double uc[{nu}];       /* the NMPC's last computed input (N m) */
  double u_applied[{nu}];  /* its input applied during this sample */
  double pending[{npend}];  /* computed inputs not yet applied (computation delay) */
  double p_prep[{np}];   /* schedule of the last preparation */
  double d0;             /* slow part of the load-torque estimate, N m */
  int plan_ok;           /* a plan exists */
  int prepared;          /* the QP of the plan is prepared */
  int shift;             /* the next preparation shifts the plan (every INTERVAL_ samples) */
  int since_shift;       /* samples since the plan was last shifted by one shooting interval */
  int have_prep;         /* p_prep holds a schedule */
  int n_bad;             /* samples in a row without a solved QP */
  int lq;                /* the last solution came from the fast path */
  int prep_due;          /* the preparation of the next sample is due */
  int prep_shift;        /* the loaded QP's guess is act shifted by one stage */
  long failures;         /* samples whose QP failed or was not tried */
  long fallbacks;        /* samples on a fallback input (shifted plan, LQR law, previous input) */
  long lqr_fallbacks;    /* of which on the LQR law */
  long clipped;          /* samples where clipping changed the input by more than 1e-6 of its scale */
  long fast_path;        /* samples solved by the fast path (Riccati of the guessed active set) */
  long qp_solves;        /* samples the fast path did not solve (handed to the QP solver, if any) */
  long corrections;      /* active-set corrections of the fast path */
  long restarts;         /* estimator restarts */
  long missing_samples;  /* samples with a missing (non-finite) reading */
  const double *arg[{arg}];
  double *res[{res}];
  int iw[{iw}];
  double w_work[{w}];"""


NMPC_RUNTIME = """
/* ---------------------------------------------------------------- design tables */
#define NX_ {nx}
#define NU_ {nu_plant}
#define NY_ {ny}
#define NP_ {np}
#define NS_ {ns}
#define NZ_ {nz}
#define NPL_ {npl}
#define NF_ {nf}
#define NCFG_ {ncfg}
#define COMP_DELAY_ {comp}
#define N_ {N}
#define NUC_ {nu}
#define NV_ {nv}
#define NZH_ {nzh}
#define NW_ {n_w}
#define NTH_ {ntheta}
#define NDATA_ {n_data}
#define OFF_W_ {off_w}
#define OFF_RIC_ {off_ric}
#define OFF_QN_ {off_qn}
#define NSTAGE_ {nstage}
#define NRIC1_ {nric1}
#define OFF_P1_ {off_p1}
#define NRIC_ {nric}
#define NDELAY_ {n_delay}
#define HORIZON_ {N}
#define MAX_CORR_ {max_corr}
#define INTERVAL_ {interval}
#define HAS_QP_ {has_qp}
#define HAS_CQP_ {has_cqp}
#define HAS_REPREP_TOL_ {has_tol}
#define REPREP_TOL_ {tol}
#define HAS_LINES_ {has_lines}
#define I_D_ {i_d}
{ekf_defs}
{tables}
typedef struct {{
  const int *flags;
  const double *trim_x;
}} cfg_t_;

static const cfg_t_ CFG_[NCFG_] = {{
{cfg_rows}
}};

/* ---------------------------------------------------------------- runtime */
static int finite_(const double *a, int n)
{{
  int i;
  for (i = 0; i < n; ++i)
    if (!isfinite(a[i])) return 0;
  return 1;
}}

static int same_(const double *a, const double *b, int n)
{{
  int i;
  for (i = 0; i < n; ++i)
    if (a[i] != b[i]) return 0;
  return 1;
}}

#define CALL_(f) f(s->arg, s->res, s->iw, s->w_work, 0)

static void riccati_from_(struct_t_ *s, int kmax, const double *act);

/* linearize at the (shifted) plan and build the QP, then the Riccati blocks of the guess (shifted
   by one stage with the plan: the last stage's repeated) in place, by the stage function of the
   corrections -- ocp.prep of the Python design in two parts, the same operations; 1 if the data
   are finite (a non-finite entry reaches the Riccati blocks: they and the linearization point are
   tested) */
static int prepare_(struct_t_ *s, double shift)
{{
  s->arg[0] = s->w; s->arg[1] = s->theta; s->arg[2] = &shift; s->arg[3] = s->S;
  s->res[0] = s->data;
  CALL_({cname}_prep_qp);
  s->prep_shift = shift != 0.0;
  if (s->prep_shift) {{
    memcpy(s->act_prep, s->act + NA_, sizeof(double) * (NACT_ - NA_));
    memcpy(s->act_prep + NACT_ - NA_, s->act + NACT_ - NA_, sizeof(double) * NA_);
  }} else {{
    memcpy(s->act_prep, s->act, sizeof s->act_prep);
  }}
  riccati_from_(s, N_ - 1, s->act_prep);
  return finite_(s->data + OFF_RIC_, NRIC_) && finite_(s->data + OFF_W_, NW_);
}}

#if HAS_QP_
/* active-set guess from the plan w after a full QP solve */
static void guess_(struct_t_ *s, const double *w)
{{
  s->arg[0] = w; s->arg[1] = s->data; s->res[0] = s->act;
  CALL_({cname}_guess);
}}
#endif

/* the Riccati blocks of stages kmax .. 0 for the guess act (the later ones are unchanged): the
   recursion of ocp.riccati from the cost-to-go stored in stage kmax's block (the terminal weight
   after the last stage), copied first since that block is rewritten */
static void riccati_from_(struct_t_ *s, int kmax, const double *act)
{{
  int k, c = 0;
  const double *src = kmax == N_ - 1 ? s->data + OFF_QN_ : s->data + OFF_RIC_ + kmax * NRIC1_ + OFF_P1_;
  memcpy(s->ric_P, src, sizeof(double) * NZH_ * NZH_);
  memcpy(s->ric_p, src + NZH_ * NZH_, sizeof(double) * NZH_);
  for (k = kmax; k >= 0; --k, c = 1 - c) {{
    s->arg[0] = s->ric_P + c * NZH_ * NZH_; s->arg[1] = s->ric_p + c * NZH_;
    s->arg[2] = s->data + k * NSTAGE_; s->arg[3] = act + k * NA_;
    s->res[0] = s->ric_P + (1 - c) * NZH_ * NZH_; s->res[1] = s->ric_p + (1 - c) * NZH_;
    s->res[2] = s->data + OFF_RIC_ + k * NRIC1_;
    CALL_({cname}_ric_stage);
  }}
}}

#if HAS_QP_
/* the QP solver's output solved it: finite, violation below 1e-6 of the plan's size */
static int qp_solved_(const struct_t_ *s)
{{
  int i;
  double big = 1.0;
  for (i = NUC_ + 3; i < NUC_ + 3 + NW_; ++i) if (fabs(s->qp_out[i]) > big) big = fabs(s->qp_out[i]);
  return finite_(s->qp_out, NUC_ + 3 + NW_) && s->qp_out[NUC_] < 1e-6 * big;
}}
#endif

/* the prepared QP solved for the state zh: first input (N m) and 1 on success */
static int feedback_qp_(struct_t_ *s, double *u)
{{
  int k, i, kmax;
  if (s->prep_shift) {{ /* the preparation factorized the guess shifted by one stage: make it act */
    memmove(s->act, s->act + NA_, sizeof(double) * (NACT_ - NA_));  /* the last stage repeated */
    s->prep_shift = 0;
  }}
  memcpy(s->act1, s->act, sizeof s->act1);
  for (k = 0; k <= MAX_CORR_; ++k) {{ /* fast path: Riccati of the guessed active set and its KKT check */
    s->arg[0] = s->data; s->arg[1] = s->zh; s->arg[2] = s->act; s->res[0] = s->fast;
    CALL_({cname}_fast_feedback);
    if (s->fast[NUC_] <= 0.0 && s->fast[NUC_ + 1] <= 0.0) {{
      if (!finite_(s->fast, NUC_)) break;
      for (i = 0; i < NUC_; ++i) u[i] = s->fast[i];
      s->lq = 1;
      s->fast_path++;
      return 1;
    }}
    if (k == MAX_CORR_ || s->fast[NUC_ + 2] > 0.0) break;  /* a hard row it cannot hold: the QP solver */
    memcpy(s->act, s->fast + NUC_ + 3 + NW_, sizeof s->act);  /* the corrected guess */
    if (same_(s->act, s->act1, NACT_) || (k && same_(s->act, s->act2, NACT_)))
      break;  /* the guess stalls or cycles: the QP solver */
    for (kmax = N_ - 1; kmax > 0 && same_(s->act + kmax * NA_, s->act1 + kmax * NA_, NA_); --kmax) {{}}
    memcpy(s->act2, s->act1, sizeof s->act);
    memcpy(s->act1, s->act, sizeof s->act);
    riccati_from_(s, kmax, s->act);  /* one Riccati sweep, from the last stage whose guess changed */
    s->corrections++;
  }}
  s->lq = 0;
  s->qp_solves++;
#if !HAS_QP_
  return 0;  /* no QP solver: not solved within the bound, the fallback input */
#else
#if HAS_CQP_
  {{ /* the condensed QP (qrqp on the stage controls): warm-started from the guess act, then cold */
    double warm;
    for (warm = 1.0; warm >= 0.0; warm -= 1.0) {{
      s->arg[0] = s->data; s->arg[1] = s->zh; s->arg[2] = s->act; s->arg[3] = &warm; s->res[0] = s->qp_out;
      CALL_({cname}_full_qp);
      if (qp_solved_(s)) break;
    }}
    if (warm < 0.0) return 0;
  }}
#else
  s->arg[0] = s->data; s->arg[1] = s->zh; s->res[0] = s->qp_out;
  CALL_({cname}_full_qp);
  if (!qp_solved_(s)) return 0;
#endif
  for (i = 0; i < NUC_; ++i) u[i] = s->qp_out[i];
  return 1;
#endif
}}

/* the NMPC of one sample from the estimate x (plant state), d (load torque per stand): input uc (N m);
   returns 1 on a fallback input */
static int nmpc_(struct_t_ *s, const double *x, const double *d, double *uc)
{{
  int i, finite, ok = 0, p_new;
  double dd = d[I_D_];
  /* theta = [x, p, d0]; the tooth-line observer on the load-torque estimate */
  for (i = 0; i < NX_; ++i) s->theta[i] = x[i];
  for (i = 0; i < NP_; ++i) s->theta[NX_ + i] = s->p[i];
#if HAS_LINES_
  if (!isfinite(dd)) {{
    for (i = 0; i < NXD_; ++i) s->xd[i] = 0.0;  /* no usable estimate: no line prediction */
  }} else {{
    double xo_n[NXO_];
    s->arg[0] = s->xo; s->arg[1] = &dd; s->res[0] = xo_n; s->res[1] = &s->d0; s->res[2] = s->xd;
    CALL_({cname}_lineobs);
    memcpy(s->xo, xo_n, sizeof xo_n);
    dd = s->d0;
  }}
#endif
  s->theta[NX_ + NP_] = dd;
  /* scaled augmented state, predicted through the computation delay with the inputs waiting
     (one generated function: ShootingOCP.predictor) */
  {{
    double aux[NXI_ + NXD_ + 1];
    for (i = 0; i < NXI_; ++i) aux[i] = s->xi[i];
    for (i = 0; i < NXD_; ++i) aux[NXI_ + i] = s->xd[i];
    s->arg[0] = s->theta; s->arg[1] = aux; s->arg[2] = s->u_applied; s->arg[3] = s->pending; s->res[0] = s->zh;
    CALL_({cname}_predict);
  }}
  finite = finite_(s->theta, NTH_) && finite_(s->zh, NZH_);
  if (finite) {{
    if (!s->plan_ok) {{ /* (re)start: a plan that holds the last input */
      for (i = 0; i < NV_; ++i) s->v[i] = i < NUC_ ? s->uc[i] / DU_[i] : 0.0;
      s->arg[0] = s->zh; s->arg[1] = s->v; s->arg[2] = s->theta; s->res[0] = s->w;
      CALL_({cname}_rollout);
      for (i = 0; i < NACT_; ++i) s->act[i] = 0.0;
      s->plan_ok = finite_(s->w, NW_);
      s->prepared = 0;
      s->shift = 0;
      s->since_shift = 0;
    }}
    /* the split preparation used the last sample's schedule: prepare again when it changed */
    p_new = !s->have_prep;
#if HAS_REPREP_TOL_  /* a change above REPREP_TOL_ relative to max(1, |p|) in any entry */
    for (i = 0; i < NP_ && !p_new; ++i)
      if (fabs(s->p[i] - s->p_prep[i]) > REPREP_TOL_ * (fabs(s->p[i]) > 1.0 ? fabs(s->p[i]) : 1.0)) p_new = 1;
#else
    for (i = 0; i < NP_ && !p_new; ++i) if (s->p[i] != s->p_prep[i]) p_new = 1;
#endif
    if (s->plan_ok && (!s->prepared || p_new)) s->prepared = prepare_(s, s->shift ? 1.0 : 0.0);
    if (s->prepared) ok = feedback_qp_(s, uc);
  }}
  if (ok) {{ /* the solution becomes the plan; its active bounds the next guess */
    const double *wbar = s->data + OFF_W_;
    s->n_bad = 0;
    if (s->lq) {{
      for (i = 0; i < NW_; ++i) s->w[i] = wbar[i] + s->fast[NUC_ + 3 + i];
      memcpy(s->act, s->fast + NUC_ + 3 + NW_, sizeof s->act);  /* the guess at the solution */
    }} else {{
#if HAS_QP_
      memcpy(s->w, s->qp_out + NUC_ + 3, sizeof s->w);
      guess_(s, s->w);
#endif
    }}
  }} else {{
    int have = 0;
    s->failures++;
    s->n_bad++;
    s->fallbacks++;
    if (s->n_bad <= HORIZON_ && s->plan_ok) {{ /* the shifted previous plan */
      const double *wbar = s->data + OFF_W_;
      for (i = 0; i < NUC_; ++i) uc[i] = DU_[i] * wbar[NZH_ + i];
      have = finite_(uc, NUC_);
    }}
    if (!have && finite_(s->theta, NTH_)) {{ /* the LQR law */
      s->lqr_fallbacks++;
      s->arg[0] = s->zh; s->arg[1] = s->theta; s->res[0] = uc;
      CALL_({cname}_lqr);
      have = finite_(uc, NUC_);
    }}
    if (!have) for (i = 0; i < NUC_; ++i) uc[i] = s->uc[i];  /* the previous input */
    if (s->prepared) {{ /* hold: the shifted previous plan stays the plan */
      memcpy(s->w, s->data + OFF_W_, sizeof s->w);
      for (i = 0; i < NACT_; ++i) s->act[i] = 0.0;
    }} else {{
      s->plan_ok = 0;
    }}
  }}
  {{ /* clip to the rate bound and the input bounds; never non-finite */
    int changed = 0;
    for (i = 0; i < NUC_; ++i) {{
      double v = isfinite(uc[i]) ? uc[i] : s->uc[i], lo = s->uc[i] - DU_MAX_[i], hi = s->uc[i] + DU_MAX_[i];
      v = v < lo ? lo : (v > hi ? hi : v);
      v = v < U_LB_[i] ? U_LB_[i] : (v > U_UB_[i] ? U_UB_[i] : v);
      if (!(fabs(v - uc[i]) <= 1e-6 * DU_[i])) changed = 1;
      uc[i] = v;
    }}
    if (changed) s->clipped++;
  }}
  memcpy(s->uc, uc, sizeof s->uc);
#if NDELAY_ > 0
  memcpy(s->u_applied, s->pending, sizeof s->u_applied);  /* applied during this sample */
  memmove(s->pending, s->pending + NUC_, sizeof(double) * NUC_ * (NDELAY_ - 1));
  memcpy(s->pending + NUC_ * (NDELAY_ - 1), uc, sizeof(double) * NUC_);
#else
  memcpy(s->u_applied, uc, sizeof s->u_applied);
#endif
  for (i = 0; i < NXI_; ++i) s->xi[i] = AUX_A_ * s->xi[i] + AUX_B_ * s->u_applied[INT_U_[i]];
  /* the plan moves on by one shooting interval every INTERVAL_ samples (in between, the next QP starts
     from the same linearization point) */
  s->since_shift++;
  s->shift = s->since_shift >= INTERVAL_;
  if (s->shift) s->since_shift = 0;
  s->prep_due = finite && s->plan_ok;
  if (!s->prep_due) s->prepared = 0;
  return !ok;
}}

int {cname}_init(struct_t_ *s)
{{
  int i;
  memset(s, 0, sizeof *s);
{init_ekf}
  memcpy(s->p, P_INIT_, sizeof s->p);
  memcpy(s->S, S_TERM_, sizeof s->S);
  return {CN}_OK;
}}

{reset_schedule}
int {cname}_prepare(struct_t_ *s)
{{
  if (!s->prep_due) return {CN}_OK;
  s->prep_due = 0;
  memcpy(s->p_prep, s->p_fb, sizeof s->p_prep);
  s->have_prep = 1;
  s->prepared = prepare_(s, s->shift ? 1.0 : 0.0);
  if (!s->prepared) {{ s->plan_ok = 0; return {CN}_FALLBACK; }}
  return {CN}_OK;
}}

int {cname}_feedback(struct_t_ *s, const double *y, double *u)
{{
  int i, status = {CN}_OK;
  const double *x, *d;
  double uc[NUC_];
  if (s->prep_due) {cname}_prepare(s);  /* the last sample's preparation, if it was not called */
{step_ekf}
  memcpy(s->p_fb, s->p, sizeof s->p_fb);
  if (nmpc_(s, x, d, uc) && status == {CN}_OK) status = {CN}_FALLBACK;
  for (i = 0; i < NU_; ++i) u[i] = 0.0;
  for (i = 0; i < NUC_; ++i) u[U_INDEX_[i]] = uc[i];
  /* the command that acts during the next sample: this one, or under a computation delay the last one */
  memcpy(s->u_act, COMP_DELAY_ ? s->u_prev : u, sizeof s->u_act);
  memcpy(s->u_prev, u, sizeof s->u_prev);
  return status;
}}

int {cname}_step(struct_t_ *s, const double *y, double *u)
{{
  int status = {cname}_feedback(s, y, u);
  int st2 = {cname}_prepare(s);
  return status == {CN}_OK ? st2 : status;
}}
"""


EXTRA_API = """\
/* The step split at the command: {cname}_feedback (readings -> command, the latency-critical
   part) and {cname}_prepare (linearization and QP set-up of the next sample, to call once the
   command is out, before the next sample); {cname}_step = {cname}_feedback + {cname}_prepare.
   A {cname}_prepare left out is made up at the start of the next {cname}_feedback. */
int {cname}_feedback({cname}_state *s, const double *y, double *u);
int {cname}_prepare({cname}_state *s);

"""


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
    sc = get_scenario(scenario)
    ctx = run_context(model, sc, dt, ctrl, conditions)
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
    fields += NMPC_STATE_FIELDS.format(**z, **work).splitlines()
    fields.append(f"  double p_fb[{model.np_}];     /* schedule of the last feedback */")
    fields = "\n".join(fields)
    nz = model.nx + len(model.stands)
    h = header_text(cname, controller, preset, __version__, dt, len(y_names), model.nu, model.np_, model.nx, nz,
                    fields)
    h = h.replace("\n#endif\n", "\n" + EXTRA_API.format(cname=cname) + "#endif\n")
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
        tab += [c_array("int", f"FLAGS_{k}_", flags), c_array("double", f"trim_x_{k}_", tx)]
        rows.append(f"  {{FLAGS_{k}_, trim_x_{k}_}}")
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
    rt = NMPC_RUNTIME.format(cname=cname, CN=CN, ny=len(y_read), nz=nz, npl=nz * (nz + 1) // 2, nf=len(fi),
                             ncfg=len(trims), comp=comp, max_corr=int(d.max_corrections),
                             interval=int(d.interval), has_qp=int(c_qp_solver(d) != NO_QP),
                             has_cqp=int(c_qp_solver(d) == CONDENSED_QP), has_tol=int(d.reprepare_tol > 0),
                             tol=_lit(d.reprepare_tol),
                             has_lines=int(design.line_obs is not None), i_d=int(d.i_stand), ekf_defs=ekf_defs,
                             tables="\n".join(tab), cfg_rows=",\n".join(rows),
                             init_ekf=INIT_EKF, reset_schedule=reset_and_schedule_c(cname, CN),
                             step_ekf=STEP_EKF.format(cname=cname, CN=CN),
                             **{k: v for k, v in z.items() if k not in ("nu_plant",)}, nu_plant=model.nu)
    rt = rt.replace("struct_t_", f"{cname}_state")
    c = SOURCE_HEAD.format(cname=cname, controller=controller, preset=preset, version=__version__,
                           casadi=ca.__version__) + numerics + rt
    meta = {
        "name": cname, "controller": controller, "preset": preset, "scenario": scenario, "conditions": conditions,
        "dt": float(dt), "ny": len(y_names), "nu": model.nu, "np": model.np_, "nx": model.nx,
        "y_names": list(y_names), "u_names": list(model.input_names), "p_names": list(model.schedule_names),
        "estimator": "ekf", "meas_delay_steps": int(getattr(ctx, "meas_delay_steps", 0) or 0),
        "comp_delay_steps": comp, "automation_inputs": bool(e["auto"]),
        "configurations": [{"flags": [int(v) for v in f]} for f, _ in trims],
        "flag_names": [model.schedule_names[i] for i in fi],
        "nmpc": {"stand": d.stand, "horizon": ocp.N, "interval": int(d.interval),
                 "shooting_interval_s": float(ocp.dt), "reprepare_tol": float(d.reprepare_tol),
                 "qp_solver_c": c_qp_solver(d), "qp_solver_python": d.qp_solver,
                 "qp_iter_max": int(d.qp_iter_max), "qp_tol": float(d.qp_tol),
                 "max_corrections": int(d.max_corrections), "nzh": ocp.nzh, "nv": ocp.nv, "ng": ocp.ng,
                 "u_name": [model.input_names[i] for i in pm.u_index], "u_lb": [float(v) for v in pm.u_lb],
                 "u_ub": [float(v) for v in pm.u_ub], "lines_rad_s": [float(v) for v in pm.lines],
                 "split": True},
        "counters": ["restarts", "missing_samples", "fallbacks", "lqr_fallbacks", "failures", "clipped",
                     "fast_path", "qp_solves", "corrections", "rejected"],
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
