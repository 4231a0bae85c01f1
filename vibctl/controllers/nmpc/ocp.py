"""The multiple-shooting transcription of an NMPC's optimal control problem (OCP).

:class:`ShootingOCP` turns a :class:`~.prediction.PredictionModel` into the OCP on
``N`` shooting intervals (RK4 of the model per sample, the input-rate and slack
variables, the path constraints) and builds, once per model, the compiled functions
the solvers run on: the *preparation* (linearization at the shifted plan: the QP in
HPIPM's per-stage layout, :attr:`ShootingOCP.layout`, plus the active-set Riccati
factorization of :mod:`.qp`), the shift, the rollout and the equilibrium; the LQR of
the stage cost (terminal weight and fallback gain, :meth:`ShootingOCP.lqr`); and the
same transcription as an NLP for IPOPT (:meth:`ShootingOCP.solve_nlp`, the reference
path).  :class:`OCPSolution` is a solved OCP in SI units.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from vibctl.native.calls import NativeFunction, ctypes_library
from vibctl.plant.params import ParameterError
from vibctl.controllers.lqr_design import dlqr
from vibctl.controllers.nmpc.prediction import PredictionModel
from vibctl.controllers.nmpc.qp import fast_feedback_function, riccati_active_set, riccati_function, riccati_stage

__all__ = ["ShootingOCP", "OCPSolution"]


@dataclass
class OCPSolution:
    """A solved (or iterated) OCP: inputs ``u`` (N, nu), states ``z`` (N+1, nz) in SI units."""

    u: np.ndarray
    z: np.ndarray
    cost: float
    success: bool
    iterations: int
    w: np.ndarray = field(repr=False, default=None)


_BIG = 1e10  # stands for an infinite bound in QP data (masked out for HPIPM)

_CSE = {"cse": True}  # CasADi's common-subexpression elimination of an SX function (exact)

_FIELDS = ("A", "B", "b", "Q", "S", "R", "q", "r", "C", "D", "lg", "ug", "lbu", "ubu", "cost")


class ShootingOCP:
    """Multiple-shooting transcription of a :class:`PredictionModel` OCP, built once.

    Decision variables (scaled, see :class:`PredictionModel`): ``w = [zh_0, v_0, zh_1,
    v_1, ..., zh_N]`` with the augmented state ``zh = [z, u_prev]`` (for the input-rate
    cost and bound) and the stage controls ``v = [u, s]`` (``s``: slacks of the soft
    constraints, ``s >= 0``).  Per stage: dynamics ``zh_{k+1} = F(zh_k, v_k)``, path
    rows ``[hard c; c_soft - s <= ub; c_soft + s >= lb; u - u_prev]``.

    The preparation function ``prep(w, theta, shift) -> data`` linearizes the OCP at
    ``w`` (shifted by one sample if ``shift = 1``) and returns the QP in HPIPM's
    per-stage layout (dynamics ``A B b``, Gauss-Newton Hessian ``Q S R``, gradient
    ``q r``, path rows ``C D lg ug``, control bounds ``lbu ubu``; see :attr:`layout`)
    followed by the linearization point ``w_bar`` and its cost (and the Riccati blocks
    of the guessed active set); ``prep_qp(w, theta, shift, S)`` is the same without the
    Riccati blocks, for a caller that runs the recursion stage by stage on the data in
    place (the generated C of :mod:`vibctl.export.nmpc`).  The same
    transcription gives the NLP solved by IPOPT (:meth:`solve_nlp`).

    Parameters
    ----------
    pm : the prediction model.
    horizon : number of shooting intervals N, in [2, 500].
    dt : sample time of the prediction in s, in [1e-5, 1].
    n_sub : RK4 substeps per sample, in [1, 20].
    soft_l1, soft_l2 : exact (L1) and quadratic penalties on the slacks, per unit of the
        dimensionless constraint row.
    limit_l1 : the L1 penalty of the slacks of the limit rows (``pm.c_limit``: the drive's torque
        and torque rate), in (0, inf), default 1e5: above any multiplier those rows take while the
        limits can be met (the exact penalty: the solution is then the hard-constrained one, the
        slack zero), and still a solution that violates them least when they cannot (a saturated
        drive).  Their quadratic penalty is ``soft_l2``.
    codegen : build native libraries (gcc) of the preparation and helper functions.
    """

    def __init__(self, pm: PredictionModel, horizon: int, dt: float, n_sub: int = 1, soft_l1: float = 1e3,
                 soft_l2: float = 1e2, codegen: bool = True, limit_l1: float = 1e5):
        if not (isinstance(horizon, (int, np.integer)) and 2 <= horizon <= 500):
            raise ParameterError(f"horizon={horizon!r} out of range; valid integer [2, 500]")
        if not (isinstance(n_sub, (int, np.integer)) and 1 <= n_sub <= 20):
            raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 20]")
        if not (np.isfinite(dt) and 1e-5 <= dt <= 1.0):
            raise ParameterError(f"dt={dt!r} s out of range; valid [1e-5, 1] s")
        for name, v in (("soft_l1", soft_l1), ("soft_l2", soft_l2), ("limit_l1", limit_l1)):
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"{name}={v!r} out of range; valid (0, inf)")
        self.pm, self.N, self.dt, self.n_sub = pm, int(horizon), float(dt), int(n_sub)
        self.soft_l1, self.soft_l2, self.limit_l1 = float(soft_l1), float(soft_l2), float(limit_l1)
        nz, nu = pm.nz, pm.nu
        self.soft = np.flatnonzero(pm.c_soft)
        self.hard = np.flatnonzero(~pm.c_soft)
        ns = self.soft.size
        c_limit = np.zeros(np.size(pm.c_lb), bool) if pm.c_limit is None else np.asarray(pm.c_limit, bool)
        if (c_limit & ~np.asarray(pm.c_soft, bool)).any():  # pragma: no cover - model bookkeeping
            raise ParameterError(f"{pm.name}: a limit row (c_limit) must be soft (c_soft)")
        self.limit_slack = c_limit[self.soft]  # per slack: its row is a limit (exact penalty limit_l1)
        self.slack_l1 = np.where(self.limit_slack, self.limit_l1, self.soft_l1)  # L1 penalty per slack
        self.nzh = nz + nu  # augmented state
        self.nv = nu + ns  # stage controls
        self.nw = self.nzh + self.nv
        self.ng = self.hard.size + 2 * ns + nu
        self.n_w = self.N * self.nw + self.nzh
        self.Dz, self.Du = np.asarray(pm.z_scale, float), np.asarray(pm.u_scale, float)
        self.z_off = np.asarray(pm.z_offset, float)
        self.ulb_s, self.uub_s = pm.u_lb / self.Du, pm.u_ub / self.Du
        self.du_s = pm.du_rate * self.dt / self.Du
        self._build_functions()
        self._build_layout()
        self._build_prep()
        if self.prep.nnz_out(0) != self.n_data:  # pragma: no cover - layout bookkeeping
            raise RuntimeError("internal error: QP data layout does not match the preparation function")
        self.key = hashlib.sha1(repr((pm.key, self.N, self.dt, self.n_sub, self.soft_l1, self.soft_l2,
                                      self.limit_l1, tuple(self.limit_slack))).encode()
                                ).hexdigest()[:16]
        self.libs = {}
        self._codegen = bool(codegen)
        self._predictors = {}
        self._predict_feedback = {}  # predict_feedback's functions and libraries, per delay and sample time
        if codegen:
            head, stage, tail, back = self._prep_parts
            self.libs["prep"] = ctypes_library(head, prefix="nmpc_", also=(stage, tail, back),
                                               extra_source=self._prep_source())
            for name in ("fast_feedback", "riccati", "shift", "equilibrium", "rollout", "F"):
                self.libs[name] = ctypes_library(getattr(self, name), prefix="nmpc_")
        self._nlp = None
        self.conic_cache = {}  # CasADi QP-plugin feedback functions built so far (qp.conic_feedback)

    @property
    def codegen(self) -> bool:
        """Whether the transcription's functions run as native libraries (``codegen`` of the constructor)."""
        return self._codegen

    @property
    def stage_sparsity(self) -> dict:
        """Structural sparsity of one stage's QP blocks: ``ca.Sparsity`` per block name
        (``"A"``, ``"B"`` the dynamics' Jacobians, ``"C"``, ``"D"`` the constraints', ``"Q"``,
        ``"S"``, ``"R"`` the Gauss-Newton Hessian's), the structure the Riccati recursion exploits."""
        return self._stage_sp

    def predictor(self, n_delay: int, dt: float | None = None) -> tuple[ca.Function, object]:
        """``(theta, aux, u_applied, pending) -> zh``: the scaled augmented state at the sample the input
        computed now is applied, and its native library (built once per delay and sample time).

        ``z = [theta_x[z_index], aux]`` (the measured plant states of the model, then the controller's
        own states), scaled with the applied input as ``u_prev``, and propagated over ``n_delay``
        controller samples of ``dt`` s (default: the shooting interval, i.e. :attr:`F`; else
        :meth:`step_function`) with the inputs already computed and waiting (``pending``, oldest
        first, SI units).
        """
        dt = self.dt if dt is None else float(dt)
        key = (int(n_delay), dt)
        if key not in self._predictors:
            pm, nu, nd = self.pm, self.pm.nu, key[0]
            F = self.F if dt == self.dt else self.step_function(dt)
            th = ca.SX.sym("theta", pm.ntheta)
            aux = ca.SX.sym("aux", pm.n_aux)
            ua = ca.SX.sym("u_applied", nu)
            pend = ca.SX.sym("pending", nd * nu)
            z = ca.vertcat(th[[int(i) for i in pm.z_index]], aux)
            zh = ca.vertcat((z - ca.DM(self.z_off)) / ca.DM(self.Dz), ua / ca.DM(self.Du))
            for j in range(nd):
                v = ca.vertcat(pend[j * nu:(j + 1) * nu] / ca.DM(self.Du), ca.DM.zeros(self.nv - nu))
                zh = F(zh, v, th)
            name = f"nmpc_predict_{nd}" if dt == self.dt else f"nmpc_predict_{nd}_dt{round(dt * 1e6)}us"
            f = ca.Function(name, [th, aux, ua, pend], [zh], ["theta", "aux", "u_applied", "pending"], ["zh"], _CSE)
            self._predictors[key] = (f, ctypes_library(f, prefix="nmpc_") if self._codegen else None)
        return self._predictors[key]

    def predict_feedback(self, n_delay: int, dt: float | None = None) -> tuple[ca.Function, object]:
        """The predictor and the fast feedback's first trial in one native call, and its library (None
        without native code): ``(theta, aux, u_applied, pending, qp_data, active, shift) -> (zh, out)``.

        The function computes ``zh`` as :meth:`predictor` and ``out`` as :attr:`fast_feedback` on
        ``(qp_data, zh, active)``, ``active`` first moved on by one stage where ``shift`` is 1
        (``active[:-n_act] = active[n_act:]``, the last stage's guess kept).  The library's entry point
        (the same generated code of both, called from C) runs the predictor (a failed one leaves ``zh``
        NaN) and returns 2 where the squares' sum of ``theta`` and ``zh`` is not finite, having done
        nothing else; else it moves the guess in place (``active`` is the caller's buffer), runs the
        fast feedback and returns 0, or 3 where that call failed.  Built once per delay and sample time.
        """
        dt = self.dt if dt is None else float(dt)
        key = (int(n_delay), dt)
        if key in self._predict_feedback:
            return self._predict_feedback[key]
        pre, pre_lib = self.predictor(n_delay, dt)
        fast = self.fast_feedback
        N, na = self.N, self.n_act
        ins = [ca.MX.sym(pre.name_in(i), pre.sparsity_in(i)) for i in range(4)]
        data, act, sh = ca.MX.sym("qp_data", self.n_data), ca.MX.sym("active", N * na), ca.MX.sym("shift")
        zh = pre(*ins)
        act_b = sh * ca.vertcat(act[na:], act[(N - 1) * na:]) + (1 - sh) * act
        name = f"{pre.name()}_feedback"
        f = ca.Function(name, ins + [data, act, sh], [zh, fast(data, zh, act_b)],
                        [pre.name_in(i) for i in range(4)] + ["qp_data", "active", "shift"], ["zh", "out"])
        lib = None
        if self._codegen and pre_lib is not None and self.libs.get("fast_feedback") is not None:
            lib = ctypes_library(pre, prefix="nmpc_", also=(fast,), extra_source=self._predict_feedback_source(f, pre, fast))
        self._predict_feedback[key] = (f, lib)
        return f, lib

    def _predict_feedback_source(self, f: ca.Function, pre: ca.Function, fast: ca.Function) -> str:
        """C of :meth:`predict_feedback`'s entry point (named as ``f``), calling ``pre`` and ``fast``
        (generated into the same library)."""
        nm, N, na = f.name(), self.N, self.n_act
        nth, nzh = pre.nnz_in(0), pre.nnz_out(0)
        n_arg = max(pre.sz_arg(), fast.sz_arg())
        n_res = max(pre.sz_res(), fast.sz_res())
        n_iw = max(pre.sz_iw(), fast.sz_iw(), 1)
        n_w = max(pre.sz_w(), fast.sz_w(), 1)
        n_in, n_out = f.n_in(), f.n_out()
        sps = "\n".join(f"static const casadi_int {nm}_s{i}[3] = {{{f.nnz_in(i)}, 1, 1}};" for i in range(n_in))
        spo = "\n".join(f"static const casadi_int {nm}_so{i}[3] = {{{f.nnz_out(i)}, 1, 1}};" for i in range(n_out))
        names_in = ", ".join(f'"{f.name_in(i)}"' for i in range(n_in))
        names_out = ", ".join(f'"{f.name_out(i)}"' for i in range(n_out))
        return f"""
/* vibctl nmpc: the predictor and the fast feedback's first trial in one call ({nm}) */
{sps}
{spo}

CASADI_SYMBOL_EXPORT int {nm}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + {n_out};
  const casadi_real* th = arg[0];
  casadi_real* zh = res[0];
  casadi_real* act = (casadi_real*) arg[5];
  casadi_real s0 = 0, s1 = 0;
  long long k;
  (void) mem;
  if (!zh || !res[1]) return 1;
  a[0] = arg[0]; a[1] = arg[1]; a[2] = arg[2]; a[3] = arg[3];
  r[0] = zh;
  if ({pre.name()}(a, r, iw, w, 0)) {{
    for (k = 0; k < {nzh}; ++k) zh[k] = NAN;
    return 2;
  }}
  /* the sample's finiteness test of theta and zh (the controller's): their squares' sum */
  for (k = 0; k < {nth}; ++k) s0 += th[k] * th[k];
  for (k = 0; k < {nzh}; ++k) s1 += zh[k] * zh[k];
  s0 += s1;
  if (!(s0 - s0 == 0.0)) return 2;
  if (arg[6] && arg[6][0] != 0.0) {{
    for (k = 0; k < {(N - 1) * na}; ++k) act[k] = act[k + {na}];  /* the guess moved on by one stage */
  }}
  a[0] = arg[4]; a[1] = zh; a[2] = act;
  r[0] = res[1];
  return {fast.name()}(a, r, iw, w, 0) ? 3 : 0;
}}

CASADI_SYMBOL_EXPORT int {nm}_checkout(void) {{ return 0; }}
CASADI_SYMBOL_EXPORT void {nm}_release(int mem) {{ (void) mem; }}
CASADI_SYMBOL_EXPORT void {nm}_incref(void) {{}}
CASADI_SYMBOL_EXPORT void {nm}_decref(void) {{}}
CASADI_SYMBOL_EXPORT casadi_int {nm}_n_in(void) {{ return {n_in}; }}
CASADI_SYMBOL_EXPORT casadi_int {nm}_n_out(void) {{ return {n_out}; }}
CASADI_SYMBOL_EXPORT casadi_real {nm}_default_in(casadi_int i) {{ (void) i; return 0; }}
CASADI_SYMBOL_EXPORT const char* {nm}_name_in(casadi_int i) {{
  static const char* names[{n_in}] = {{{names_in}}};
  return i >= 0 && i < {n_in} ? names[i] : 0;
}}
CASADI_SYMBOL_EXPORT const char* {nm}_name_out(casadi_int i) {{
  static const char* names[{n_out}] = {{{names_out}}};
  return i >= 0 && i < {n_out} ? names[i] : 0;
}}
CASADI_SYMBOL_EXPORT const casadi_int* {nm}_sparsity_in(casadi_int i) {{
  static const casadi_int* sp[{n_in}] = {{{", ".join(f"{nm}_s{i}" for i in range(n_in))}}};
  return i >= 0 && i < {n_in} ? sp[i] : 0;
}}
CASADI_SYMBOL_EXPORT const casadi_int* {nm}_sparsity_out(casadi_int i) {{
  static const casadi_int* sp[{n_out}] = {{{", ".join(f"{nm}_so{i}" for i in range(n_out))}}};
  return i >= 0 && i < {n_out} ? sp[i] : 0;
}}
CASADI_SYMBOL_EXPORT int {nm}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = {n_in + n_arg};
  if (sz_res) *sz_res = {n_out + n_res};
  if (sz_iw) *sz_iw = {n_iw};
  if (sz_w) *sz_w = {n_w};
  return 0;
}}
CASADI_SYMBOL_EXPORT int {nm}_work_bytes(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                                         casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = {n_in + n_arg} * sizeof(const casadi_real*);
  if (sz_res) *sz_res = {n_out + n_res} * sizeof(casadi_real*);
  if (sz_iw) *sz_iw = {n_iw} * sizeof(casadi_int);
  if (sz_w) *sz_w = {n_w} * sizeof(casadi_real);
  return 0;
}}
"""

    # -- scaling -------------------------------------------------------------------------------
    def scale_state(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Augmented scaled state ``[(z - z_offset) / z_scale, u_prev / u_scale]``."""
        return np.concatenate([(np.asarray(z, float) - self.z_off) / self.Dz, np.asarray(u_prev, float) / self.Du])

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``(N+1, nz)`` and inputs ``(N, nu)`` in SI units from a scaled ``w``."""
        nz, nu = self.pm.nz, self.pm.nu
        W = np.asarray(w[: self.N * self.nw]).reshape(self.N, self.nw)
        Z = np.vstack([W[:, :nz], np.asarray(w[self.N * self.nw:])[None, :nz]]) * self.Dz + self.z_off
        U = W[:, self.nzh:self.nzh + nu] * self.Du
        return Z, U

    # -- symbolic pieces -----------------------------------------------------------------------
    def _build_functions(self):
        pm = self.pm
        nz, nu, ns = pm.nz, pm.nu, self.soft.size
        zh = ca.SX.sym("zh", self.nzh)
        v = ca.SX.sym("v", self.nv)
        th = ca.SX.sym("theta", pm.ntheta)
        zeq = ca.SX.sym("z_eq", nz)
        Dz, Du = ca.DM(self.Dz), ca.DM(self.Du)
        z = ca.DM(self.z_off) + Dz * zh[:nz]
        up = Du * zh[nz:]
        u = Du * v[:nu]
        s = v[nu:] if ns else ca.SX(0, 1)
        zh_next = self._rk4(z, u, v, th, self.dt)
        # common subexpressions merged ("cse") in every compiled SX function here: the same operations,
        # fewer of them (identical results), shorter generated code
        self.F = ca.Function("ocp_F", [zh, v, th], [zh_next], ["zh", "v", "theta"], ["zh_next"], _CSE)
        r = pm.residual(z, u, up, th, zeq)
        c = pm.constraint(z, u, th)
        rows = [c[int(i)] for i in self.hard]
        lb = [pm.c_lb[i] for i in self.hard]
        ub = [pm.c_ub[i] for i in self.hard]
        for j, i in enumerate(self.soft):
            rows += [c[int(i)] - s[j], c[int(i)] + s[j]]
            lb += [-np.inf, pm.c_lb[i]]
            ub += [pm.c_ub[i], np.inf]
        for j in range(nu):
            rows.append(v[j] - zh[nz + j])
            lb.append(-self.du_s[j])
            ub.append(self.du_s[j])
        G = ca.vertcat(*rows)
        self.g_lb, self.g_ub = np.array(lb, float), np.array(ub, float)
        l1 = ca.DM(self.slack_l1) if ns else None
        slack_cost = ca.dot(l1, s) + self.soft_l2 * ca.sumsqr(s) if ns else ca.SX(0)
        stage_cost = ca.sumsqr(r) + slack_cost
        self.stage_r = ca.Function("ocp_r", [zh, v, th, zeq], [r])
        self.stage_nlp = ca.Function("ocp_stage", [zh, v, th, zeq], [zh_next, G, stage_cost])
        # QP of one stage at a linearization point (Gauss-Newton Hessian), HPIPM layout
        zh1 = ca.SX.sym("zh1", self.nzh)
        y = ca.vertcat(zh, v)
        Jr_sp = ca.jacobian(r, y)
        Jr = ca.densify(Jr_sp)
        H = 2 * Jr.T @ Jr + 1e-9 * ca.SX.eye(self.nw)
        g = 2 * Jr.T @ r
        if ns:
            H = H + ca.diag(ca.vertcat(ca.SX.zeros(self.nzh + nu), 2 * self.soft_l2 * ca.SX.ones(ns)))
            g = g + ca.vertcat(ca.SX.zeros(self.nzh + nu), l1 + 2 * self.soft_l2 * s)
        nzh = self.nzh
        big = lambda a: ca.DM(np.clip(a, -_BIG, _BIG))  # noqa: E731
        lbu = ca.vertcat(ca.DM(self.ulb_s) - v[:nu], -s) if ns else ca.DM(self.ulb_s) - v[:nu]
        ubu = ca.vertcat(ca.DM(self.uub_s) - v[:nu], _BIG * ca.SX.ones(ns)) if ns else ca.DM(self.uub_s) - v[:nu]
        Jz, Jv = ca.jacobian(zh_next, zh), ca.jacobian(zh_next, v)
        JGz, JGv = ca.jacobian(G, zh), ca.jacobian(G, v)
        # structural sparsity (used by the Riccati recursion; the QP data stay dense per stage)
        Hs = Jr_sp.T @ Jr_sp + ca.SX.eye(self.nw)  # Gauss-Newton Hessian's structure (+ regularization, slacks)
        self._stage_sp = {"A": Jz.sparsity(), "B": Jv.sparsity(), "C": JGz.sparsity(), "D": JGv.sparsity(),
                          "Q": Hs[:nzh, :nzh].sparsity(), "S": Hs[nzh:, :nzh].sparsity(),
                          "R": Hs[nzh:, nzh:].sparsity()}
        pieces = {
            "A": ca.densify(Jz),
            "B": ca.densify(Jv),
            "b": zh_next - zh1,
            "Q": H[:nzh, :nzh],
            "S": H[nzh:, :nzh],
            "R": H[nzh:, nzh:],
            "q": g[:nzh],
            "r": g[nzh:],
            "C": ca.densify(JGz),
            "D": ca.densify(JGv),
            "lg": big(self.g_lb) - G,
            "ug": big(self.g_ub) - G,
            "lbu": lbu,
            "ubu": ubu,
            "cost": stage_cost,
        }
        self._sizes = {k: int(pieces[k].numel()) for k in _FIELDS}
        blk = ca.vertcat(*[ca.vec(pieces[k]) for k in _FIELDS])
        self.stage_qp = ca.Function("ocp_stage_qp", [zh, v, zh1, th, zeq], [blk], _CSE)
        self.L = int(blk.numel())

    def _rk4(self, z, u, v, th, dt):
        """Scaled augmented state after ``dt`` s from ``z`` (SI) with ``u`` held: ``n_sub`` classic RK4 steps."""
        h = dt / self.n_sub
        xk = z
        for _ in range(self.n_sub):  # input and parameters held over the step
            k1 = self.pm.f(xk, u, th)
            k2 = self.pm.f(xk + 0.5 * h * k1, u, th)
            k3 = self.pm.f(xk + 0.5 * h * k2, u, th)
            k4 = self.pm.f(xk + h * k3, u, th)
            xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.vertcat((xk - ca.DM(self.z_off)) / ca.DM(self.Dz), v[:self.pm.nu])

    def step_function(self, dt: float) -> ca.Function:
        """``(zh, v, theta) -> zh_next`` as :attr:`F`, over ``dt`` s instead of the shooting interval."""
        if not (np.isfinite(dt) and 1e-5 <= dt <= 1.0):
            raise ParameterError(f"dt={dt!r} s out of range; valid [1e-5, 1] s")
        zh = ca.SX.sym("zh", self.nzh)
        v = ca.SX.sym("v", self.nv)
        th = ca.SX.sym("theta", self.pm.ntheta)
        z = ca.DM(self.z_off) + ca.DM(self.Dz) * zh[:self.pm.nz]
        u = ca.DM(self.Du) * v[:self.pm.nu]
        return ca.Function("ocp_F_step", [zh, v, th], [self._rk4(z, u, v, th, float(dt))], ["zh", "v", "theta"],
                           ["zh_next"], _CSE)

    def lqr(self, theta: np.ndarray, z_eq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LQR of the stage cost linearized at the equilibrium ``z_eq`` under ``theta``.

        Returns ``(S, K)`` in scaled augmented coordinates: ``S`` the stabilizing Riccati
        solution (the terminal weight, passed to the preparation at run time, so one
        compiled transcription serves every operating point of a model) and ``K`` the
        gain of the fallback law ``v = -K (zh - zh_eq)``.
        """
        nu = self.pm.nu
        zh = ca.SX.sym("zh", self.nzh)
        v = ca.SX.sym("v", self.nv)
        th = ca.DM(np.asarray(theta, float))
        z_eq = np.asarray(z_eq, float)
        zh0 = self.scale_state(z_eq, np.zeros(nu))
        r = self.stage_r(zh, v, th, ca.DM(z_eq))
        zn = self.F(zh, v, th)
        J = ca.Function("lin", [zh, v], [ca.jacobian(zn, zh), ca.jacobian(zn, v[:nu]), ca.jacobian(r, zh),
                                         ca.jacobian(r, v[:nu])])
        A, B, Jz, Ju = (np.asarray(M, float) for M in J(zh0, np.zeros(self.nv)))
        Q = Jz.T @ Jz + 1e-9 * np.eye(self.nzh)
        R, Nc = Ju.T @ Ju, Jz.T @ Ju
        try:
            K, S = dlqr(A, B, Q, R, Nc)
        except (np.linalg.LinAlgError, ValueError):
            # uncontrollable marginal modes (states of an empty gap): contract them slightly
            K, S = dlqr(A * (1 - 1e-4), B, Q, R, Nc)
        return 0.5 * (S + S.T), K

    def _build_layout(self):
        N, L = self.N, self.L
        off, o = {}, 0
        for k in _FIELDS:
            off[k] = o
            o += self._sizes[k]
        self.layout = {k: np.array([j * L + off[k] for j in range(N)]) for k in _FIELDS}
        n_stage = N * L
        self.layout["Q"] = np.append(self.layout["Q"], n_stage)
        self.layout["q"] = np.append(self.layout["q"], n_stage + self.nzh ** 2)
        self._stage_off = off
        self.off_w = n_stage + self.nzh ** 2 + self.nzh
        self.off_cost = self.off_w + self.n_w
        # Riccati blocks of the equality-constrained QP for a guessed active set (see :func:`.qp.riccati_active_set`)
        nzh, nu = self.nzh, self.pm.nu
        nv, ns = self.nv, self.nv - nu
        # path rows the fast path can hold: with one input, the hard rows it enters (the input is then
        # fixed by the row), and the upper and lower rows of each limit row's slack that it enters (held
        # with the slack at zero: the exact penalty's solution while the limit can be met); other hard
        # rows are left to the QP solver.  hard_fix_slack: the slack of each such row, -1 for a hard row
        Dsp = np.array(self._stage_sp["D"])
        nh = self.hard.size
        hf = list(np.flatnonzero(Dsp[:nh, 0] != 0)) if nu == 1 else []
        hfs = [-1] * len(hf)
        if nu == 1:
            for j in np.flatnonzero(self.limit_slack):
                for i in (nh + 2 * j, nh + 2 * j + 1):  # the upper row c - s <= ub, the lower c + s >= lb
                    if Dsp[i, 0] != 0:
                        hf.append(i)
                        hfs.append(int(j))
        self.hard_fix = np.array(hf, dtype=int)
        self.hard_fix_slack = np.array(hfs, dtype=int)
        # active-set guess per stage: [input bound (nu), input rate (nu), slack (ns), hard row (hard_fix)]
        self.n_act = 2 * nu + ns + self.hard_fix.size
        self.ric_sizes = {"K": nv * nzh, "kf": nv, "P1": nzh * nzh, "p1": nzh, "act": nu, "Gu": ns * nu}
        # K, kf: the stage's control law dv = K dzh + kf; P1, p1: the next stage's cost-to-go;
        # act: +1 where a fixed input's objective gradient must be <= 0 (upper bound/rate active),
        # -1 where it must be >= 0 (lower), 0 for free inputs; Gu: d(slack)/d(input) of active soft rows
        self.L_ric = sum(self.ric_sizes.values())
        self.off_ric = self.off_cost + 1
        self.n_data = self.off_ric + N * self.L_ric

    def _build_prep(self):
        N, nzh, nw, nu = self.N, self.nzh, self.nw, self.pm.nu
        W = ca.MX.sym("w", self.n_w)
        th = ca.MX.sym("theta", self.pm.ntheta)
        sh = ca.MX.sym("shift")
        na = self.n_act
        act = ca.MX.sym("act", N * na)
        Sv = ca.MX.sym("S", nzh * nzh)
        # shift: drop the first stage, extend by simulating the last state with the last input
        Wm = ca.reshape(W[: N * nw], nw, N)
        zN = W[N * nw:]
        v_last = Wm[nzh:, N - 1]
        Ws = ca.vertcat(ca.vec(ca.horzcat(Wm[:, 1:], ca.vertcat(zN, v_last))), self.F(zN, v_last, th))
        self.shift = ca.Function("nmpc_shift", [W, th], [Ws], ["w", "theta"], ["w_shifted"])
        zeq = self.pm.equilibrium(th)
        self.equilibrium = ca.Function("nmpc_equilibrium", [th], [zeq], ["theta"], ["z_eq"])
        # rollout: hold v from zh0
        zh0 = ca.MX.sym("zh0", nzh)
        v0 = ca.MX.sym("v0", self.nv)
        X = self.F.mapaccum("roll", N)(zh0, ca.repmat(v0, 1, N), ca.repmat(th, 1, N))
        Wr = ca.vertcat(ca.vec(ca.vertcat(ca.horzcat(zh0, X[:, :N - 1]), ca.repmat(v0, 1, N))), X[:, N - 1])
        self.rollout = ca.Function("nmpc_rollout", [zh0, v0, th], [Wr], ["zh0", "v0", "theta"], ["w"])
        # preparation
        Wb = sh * Ws + (1 - sh) * W
        Wm = ca.reshape(Wb[: N * nw], nw, N)
        zN = Wb[N * nw:]
        Z1 = ca.horzcat(Wm[:nzh, 1:], zN)
        blocks = self.stage_qp.map(N, "serial")(Wm[:nzh, :], Wm[nzh:, :], Z1, ca.repmat(th, 1, N),
                                                 ca.repmat(zeq, 1, N))
        zeq_s = ca.vertcat((zeq - ca.DM(self.z_off)) / ca.DM(self.Dz), ca.DM.zeros(nu))
        S = ca.reshape(Sv, nzh, nzh)
        QN = 2 * S + 1e-9 * ca.DM.eye(nzh)
        qN = 2 * S @ (zN - zeq_s)
        cost = ca.sum2(blocks[self.L - 1, :]) + ca.bilin(S, zN - zeq_s, zN - zeq_s)
        act_s = ca.vertcat(act[na:], act[(N - 1) * na:])
        act_b = sh * act_s + (1 - sh) * act
        ric_stage = riccati_stage(self)
        ric = riccati_active_set(self, blocks, QN, qN, ca.reshape(act_b, na, N), stage=ric_stage)
        qp = ca.vertcat(ca.vec(blocks), ca.vec(QN), qN, Wb, cost)
        self.prep = ca.Function("nmpc_prep", [W, th, sh, act, Sv], [ca.vertcat(qp, ca.vec(ric))],
                                ["w", "theta", "shift", "active", "S"], ["qp_data"])
        # the same preparation in pieces, for its native library (_prep_source): the head (shifted plan,
        # shifted guess, equilibrium), the stage QP, the tail (terminal weight and gradient, cost, the
        # recursion's start) and the Riccati stage, each the same expressions as in prep; the library's
        # C calls them on the QP buffer in place (no copy of the stage blocks or the Riccati blocks)
        head = ca.Function("nmpc_prep_head", [W, th, sh, act], [Wb, act_b, zeq],
                           ["w", "theta", "shift", "active"], ["w_bar", "active_b", "z_eq"])
        zN_t, zeq_t = ca.MX.sym("zN", nzh), ca.MX.sym("z_eq", zeq.numel())
        crow = ca.MX.sym("stage_cost", 1, N)
        zeq_st = ca.vertcat((zeq_t - ca.DM(self.z_off)) / ca.DM(self.Dz), ca.DM.zeros(nu))
        qN_t = 2 * S @ (zN_t - zeq_st)
        cost_t = ca.sum2(crow) + ca.bilin(S, zN_t - zeq_st, zN_t - zeq_st)
        back, sp_P, sp_p = ric_stage
        tail = ca.Function("nmpc_prep_tail", [Sv, zN_t, zeq_t, crow],
                           [QN, qN_t, cost_t, ca.project(ca.tril(QN), sp_P), ca.project(qN_t, sp_p)],
                           ["S", "zN", "z_eq", "stage_cost"], ["QN", "qN", "cost", "P", "p"])
        self._prep_parts = (head, self.stage_qp, tail, back)
        # the same without the Riccati blocks (the first off_ric entries of qp_data): for a caller that
        # runs the recursion stage by stage on the data in place (the generated C)
        self.prep_qp = ca.Function("nmpc_prep_qp", [W, th, sh, Sv], [qp], ["w", "theta", "shift", "S"],
                                   ["qp_data_head"])
        self.fast_feedback = fast_feedback_function(self)
        self.riccati = riccati_function(self)

    def _prep_source(self) -> str:
        """C of the preparation ``nmpc_prep`` (the arguments, result and work of :attr:`prep`) from its
        pieces (``_prep_parts``, generated into the same library): the head writes the linearization point
        into the QP buffer, the stage QPs and the Riccati blocks are written where they lie in it, the
        recursion's cost-to-go passed between the stages in two small buffers.  Last it sums the squares
        of the data from the linearization point through the Riccati blocks and returns 2 where that sum
        is not finite (a NaN or inf entry, or entries above about 1e154): the first part of
        :meth:`~.rti.RTISolver.prepare`'s finiteness test, on the data just written."""
        head, stage, tail, back = self._prep_parts
        N, L, nw, nzh, na, L_ric = self.N, self.L, self.nw, self.nzh, self.n_act, self.L_ric
        nP, np_ = back.nnz_in(0), back.nnz_in(1)
        parts = (head, stage, tail, back)
        n_arg = max(g.sz_arg() for g in parts)
        n_res = max(g.sz_res() for g in parts)
        n_iw = max(max(g.sz_iw() for g in parts), 1)
        # scratch at the start of w: shifted guess, equilibrium, stage costs, two cost-to-go buffers
        o_z = N * na
        o_c = o_z + head.nnz_out(2)
        o_P = o_c + N
        o_p = o_P + 2 * nP
        n_s = o_p + 2 * np_
        n_w = n_s + max(g.sz_w() for g in parts)
        o_Q, o_q = N * L, N * L + nzh * nzh
        if self.off_w + self.n_w > self.off_ric:  # pragma: no cover - layout bookkeeping
            raise RuntimeError("internal error: the linearization point must lie before the Riccati blocks")
        n_check = self.off_ric + N * L_ric - self.off_w  # the test's range, from the linearization point on
        nin = [self.prep.nnz_in(i) for i in range(5)]
        names_in = ", ".join(f'"{self.prep.name_in(i)}"' for i in range(5))
        sp_in = ", ".join(f"vibctl_prep_s{i}" for i in range(5))
        sps = "\n".join(f"static const casadi_int vibctl_prep_s{i}[3] = {{{n}, 1, 1}};" for i, n in enumerate(nin))
        return f"""
/* vibctl nmpc: the preparation (nmpc_prep) on the QP buffer in place, from its pieces */
{sps}
static const casadi_int vibctl_prep_so[3] = {{{self.n_data}, 1, 1}};

CASADI_SYMBOL_EXPORT int nmpc_prep(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
                                   int mem) {{
  const casadi_real** a = arg + 5;
  casadi_real** r = res + 1;
  casadi_real* out = res[0];
  casadi_real *actb = w, *zeq = w + {o_z}, *crow = w + {o_c}, *ws = w + {n_s};
  casadi_real *Pc = w + {o_P}, *Pn = w + {o_P + nP}, *pc = w + {o_p}, *pn = w + {o_p + np_}, *t;
  casadi_real* wb;
  long long k;
  (void) mem;
  if (!out) return 0;
  wb = out + {self.off_w};
  a[0] = arg[0]; a[1] = arg[1]; a[2] = arg[2]; a[3] = arg[3];
  r[0] = wb; r[1] = actb; r[2] = zeq;
  if ({head.name()}(a, r, iw, ws, 0)) return 1;
  for (k = 0; k < {N}; ++k) {{
    a[0] = wb + k * {nw}; a[1] = wb + k * {nw} + {nzh}; a[2] = wb + (k + 1) * {nw};
    a[3] = arg[1]; a[4] = zeq;
    r[0] = out + k * {L};
    if ({stage.name()}(a, r, iw, ws, 0)) return 1;
    crow[k] = out[k * {L} + {L - 1}];
  }}
  a[0] = arg[4]; a[1] = wb + {N * nw}; a[2] = zeq; a[3] = crow;
  r[0] = out + {o_Q}; r[1] = out + {o_q}; r[2] = out + {self.off_cost}; r[3] = Pc; r[4] = pc;
  if ({tail.name()}(a, r, iw, ws, 0)) return 1;
  for (k = {N - 1}; k >= 0; --k) {{
    a[0] = Pc; a[1] = pc; a[2] = out + k * {L}; a[3] = actb + k * {na};
    r[0] = k ? Pn : 0; r[1] = k ? pn : 0; r[2] = out + {self.off_ric} + k * {L_ric};
    if ({back.name()}(a, r, iw, ws, 0)) return 1;
    t = Pc; Pc = Pn; Pn = t;
    t = pc; pc = pn; pn = t;
  }}
  {{ /* the finiteness test of the prepared data (RTISolver.prepare): the squares' sum of the
        linearization point, the cost and the Riccati blocks (one range of the buffer), in eight
        partial sums; not finite (a NaN or inf entry, or squares that overflow): 2 */
    const casadi_real* v = wb;
    casadi_real s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, s5 = 0, s6 = 0, s7 = 0;
    for (k = 0; k + 8 <= {n_check}; k += 8) {{
      s0 += v[k] * v[k]; s1 += v[k + 1] * v[k + 1]; s2 += v[k + 2] * v[k + 2]; s3 += v[k + 3] * v[k + 3];
      s4 += v[k + 4] * v[k + 4]; s5 += v[k + 5] * v[k + 5]; s6 += v[k + 6] * v[k + 6]; s7 += v[k + 7] * v[k + 7];
    }}
    for (; k < {n_check}; ++k) s0 += v[k] * v[k];
    s0 = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7));
    if (!(s0 - s0 == 0.0)) return 2;
  }}
  return 0;
}}

CASADI_SYMBOL_EXPORT int nmpc_prep_checkout(void) {{ return 0; }}
CASADI_SYMBOL_EXPORT void nmpc_prep_release(int mem) {{ (void) mem; }}
CASADI_SYMBOL_EXPORT void nmpc_prep_incref(void) {{}}
CASADI_SYMBOL_EXPORT void nmpc_prep_decref(void) {{}}
CASADI_SYMBOL_EXPORT casadi_int nmpc_prep_n_in(void) {{ return 5; }}
CASADI_SYMBOL_EXPORT casadi_int nmpc_prep_n_out(void) {{ return 1; }}
CASADI_SYMBOL_EXPORT casadi_real nmpc_prep_default_in(casadi_int i) {{ (void) i; return 0; }}
CASADI_SYMBOL_EXPORT const char* nmpc_prep_name_in(casadi_int i) {{
  static const char* names[5] = {{{names_in}}};
  return i >= 0 && i < 5 ? names[i] : 0;
}}
CASADI_SYMBOL_EXPORT const char* nmpc_prep_name_out(casadi_int i) {{ return i == 0 ? "{self.prep.name_out(0)}" : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* nmpc_prep_sparsity_in(casadi_int i) {{
  static const casadi_int* sp[5] = {{{sp_in}}};
  return i >= 0 && i < 5 ? sp[i] : 0;
}}
CASADI_SYMBOL_EXPORT const casadi_int* nmpc_prep_sparsity_out(casadi_int i) {{ return i == 0 ? vibctl_prep_so : 0; }}
CASADI_SYMBOL_EXPORT int nmpc_prep_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                                        casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = {5 + n_arg};
  if (sz_res) *sz_res = {1 + n_res};
  if (sz_iw) *sz_iw = {n_iw};
  if (sz_w) *sz_w = {n_w};
  return 0;
}}
CASADI_SYMBOL_EXPORT int nmpc_prep_work_bytes(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                                              casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = {5 + n_arg} * sizeof(const casadi_real*);
  if (sz_res) *sz_res = {1 + n_res} * sizeof(casadi_real*);
  if (sz_iw) *sz_iw = {n_iw} * sizeof(casadi_int);
  if (sz_w) *sz_w = {n_w} * sizeof(casadi_real);
  return 0;
}}
"""

    def stage_field(self, blk, name):
        """Field ``name`` of a stage block (column) as a matrix."""
        o = self._stage_off[name]
        shapes = {"A": (self.nzh, self.nzh), "B": (self.nzh, self.nv), "Q": (self.nzh, self.nzh),
                  "S": (self.nv, self.nzh), "R": (self.nv, self.nv), "C": (self.ng, self.nzh),
                  "D": (self.ng, self.nv)}
        x = blk[o:o + self._sizes[name]]
        if name not in shapes:
            return x
        M = ca.reshape(x, *shapes[name])
        sp = self._stage_sp.get(name)
        # drop the structural zeros of the dynamics and constraint Jacobians (exact)
        return ca.project(M, sp) if sp is not None else M

    # -- reference path ------------------------------------------------------------------------
    def nlp_solver(self, options: dict | None = None) -> ca.Function:
        """IPOPT on the same transcription (exact Hessian), parameters ``[zh0, theta, z_eq, S]``; built on first use
        (one solver per set of IPOPT ``options``)."""
        okey = repr(sorted((options or {}).items()))
        if self._nlp is not None and okey in self._nlp:
            return self._nlp[okey]
        N, nzh, nw, nu = self.N, self.nzh, self.nw, self.pm.nu
        W = ca.MX.sym("w", self.n_w)
        nt = self.pm.ntheta
        nz = self.pm.nz
        P = ca.MX.sym("p", nzh + nt + nz + nzh * nzh)  # [zh0, theta, z_eq, S]: z_eq computed outside
        th = P[nzh:nzh + nt]
        zeq = P[nzh + nt:nzh + nt + nz]
        S = ca.reshape(P[nzh + nt + nz:], nzh, nzh)
        Wm = ca.reshape(W[: N * nw], nw, N)
        zN = W[N * nw:]
        Z, V = Wm[:nzh, :], Wm[nzh:, :]
        Z1 = ca.horzcat(Wm[:nzh, 1:], zN)
        Fn, G, cst = self.stage_nlp.map(N, "serial")(Z, V, ca.repmat(th, 1, N), ca.repmat(zeq, 1, N))
        zeq_s = ca.vertcat((zeq - ca.DM(self.z_off)) / ca.DM(self.Dz), ca.DM.zeros(nu))
        J = ca.sum2(cst) + ca.bilin(S, zN - zeq_s, zN - zeq_s)
        g = ca.vec(ca.vertcat(Fn - Z1, G))
        self._nlp_lbg = np.tile(np.concatenate([np.zeros(nzh), self.g_lb]), N)
        self._nlp_ubg = np.tile(np.concatenate([np.zeros(nzh), self.g_ub]), N)
        lbx = np.full((N, nw), -np.inf)
        ubx = np.full((N, nw), np.inf)
        lbx[:, nzh:nzh + nu] = self.ulb_s
        ubx[:, nzh:nzh + nu] = self.uub_s
        lbx[:, nzh + nu:] = 0.0
        self._nlp_lbx = np.concatenate([lbx.ravel(), np.full(nzh, -np.inf)])
        self._nlp_ubx = np.concatenate([ubx.ravel(), np.full(nzh, np.inf)])
        # bound_relax_factor 0: IPOPT's default relaxes bounds by 1e-8, which the L1 slack
        # penalty would turn into a (tiny) cost advantage over the exact solution
        # tol: IPOPT's stopping test is on its error scaled by the multipliers' size; a slack's bound
        # multiplier is about its L1 penalty (the limit rows' limit_l1, 1e5), and with tol 1e-10 the
        # solution stopped 6e-9 (scaled) from the exact one on the first input, the limits inactive
        # (2e-11 with the soft rows' 1e3 alone); the tolerance scaled down by the largest penalty
        # over 1e3 gives 8e-11 again
        big = float(self.slack_l1.max()) if self.slack_l1.size else 1e3
        opts = {"ipopt": {"print_level": 0, "tol": 1e-10 * min(1.0, 1e3 / big), "acceptable_tol": 1e-8,
                          "max_iter": 500, "sb": "yes", "bound_relax_factor": 0.0},
                "print_time": False, "error_on_fail": False, "expand": True}
        if options:
            opts["ipopt"].update(options)
        solver = ca.nlpsol("nmpc_ref", "ipopt", {"x": W, "p": P, "f": J, "g": g}, opts)
        self._nlp = self._nlp or {}
        self._nlp[okey] = solver
        return solver

    def solve_nlp(self, zh0: np.ndarray, theta: np.ndarray, w0: np.ndarray, S: np.ndarray,
                  options: dict | None = None):
        """IPOPT solution from the initial guess ``w0`` (terminal weight ``S``): ``(w, cost, success, iterations)``."""
        solver = self.nlp_solver(options)
        if getattr(self, "_eq_fun", None) is None:
            self._eq_fun = NativeFunction(self.equilibrium, self.libs.get("equilibrium"))
        lbx, ubx = self._nlp_lbx.copy(), self._nlp_ubx.copy()
        lbx[: self.nzh] = zh0
        ubx[: self.nzh] = zh0
        w0 = np.asarray(w0, float).copy()
        w0[: self.nzh] = zh0
        zeq = np.asarray(self._eq_fun(theta), float).ravel()
        sol = solver(x0=w0, p=np.concatenate([zh0, theta, zeq, np.asarray(S, float).ravel(order="F")]), lbx=lbx,
                     ubx=ubx, lbg=self._nlp_lbg, ubg=self._nlp_ubg)
        st = solver.stats()
        return (np.asarray(sol["x"]).ravel(), float(sol["f"]), bool(st.get("success", False)),
                int(st.get("iter_count", -1)))

    def cost(self, w: np.ndarray, theta: np.ndarray, S: np.ndarray) -> float:
        """OCP objective at ``w`` (scaled) with terminal weight ``S``."""
        out = self.prep(w, theta, 0.0, np.zeros(self.N * self.n_act), np.asarray(S, float).ravel(order="F"))
        return float(np.asarray(out).ravel()[self.off_cost])

