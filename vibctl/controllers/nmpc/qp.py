"""QP back-ends of the real-time iteration: one Gauss-Newton QP per sample, three ways to solve it.

* the *fast path*: the QP restricted to the active set guessed from the previous plan
  (inputs on their bounds or rate bounds, slacks at zero) is an equality-constrained
  QP solved by a Riccati recursion; its backward pass is part of the compiled
  preparation (:func:`riccati_active_set`), its forward pass for the measured state
  and the KKT check that proves the guess right are one compiled call
  (:func:`fast_feedback_function`);
* HPIPM's OCP-structured interior-point method called directly on the same QP data
  (:class:`vibctl.native.HpipmQP`), when the guess is wrong;
* CasADi's QP plugins (:data:`QP_SOLVERS`, :func:`conic_feedback`) on the same data
  mapped to a general sparse QP, for comparison.

The functions take the :class:`~.ocp.ShootingOCP` whose QP data layout they read.
"""
from __future__ import annotations

import os

import casadi as ca
import numpy as np
import scipy.sparse

from ...params import ParameterError

__all__ = ["QP_SOLVERS", "available_qp_solvers", "riccati_active_set", "riccati_function", "fast_feedback_function",
           "conic_feedback",
           "NOISY_PLUGINS", "quiet_stdout"]

QP_SOLVERS = ("hpipm", "qrqp", "osqp", "daqp", "fatrop", "qpoases")
SCALAR_MAX = 16  # augmented states up to which the Riccati code is scalar (SX), else matrix (MX) products



def available_qp_solvers() -> tuple[str, ...]:
    """The QP solvers of :data:`QP_SOLVERS` this CasADi build provides."""
    out = []
    for s in QP_SOLVERS:
        try:
            if ca.has_conic(s):
                out.append(s)
        except Exception:  # pragma: no cover - plugin loader errors
            pass
    return tuple(out)


def riccati_active_set(ocp, blocks, QN, qN, act):
    """Riccati recursion of the QP restricted to a guessed active set.

    The guess (per stage: ``act = [bound, rate, soft]``, per input and per soft row, with
    -1 lower / +1 upper / 0 inactive) fixes those inputs at their bounds or at the rate
    bound relative to the previous input (an affine law in the augmented state), and each
    slack at zero (inactive) or at the soft row's excess over the bound of the guessed
    side (the row holds with equality: an affine law in state and inputs, eliminated from
    the stage QP); every other inequality is dropped.  The equality-constrained QP that
    remains is solved by a backward Riccati recursion here (the preparation); the
    forward pass for the measured state and the KKT check (every dropped row
    satisfied, every active row's multiplier of the right sign) are the compiled
    fast feedback.  When the check passes the result is the QP's solution
    (convexity), else the QP solver runs.

    Small models use scalar code (fastest), large ones sparse-dense MX matrix
    products (compact generated code for the whole-mill model).
    """
    N, nzh, nv, nu = ocp.N, ocp.nzh, ocp.nv, ocp.pm.nu
    nz, ns = ocp.pm.nz, nv - nu
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    Rs = ca.SX.sym("R", nu, nu)
    Ms = ca.SX.sym("M", nu, nzh + 1)
    small = ca.Function("ric_solve", [Rs, Ms], [-ca.solve(Rs, Ms)])
    blk = X.sym("blk", ocp.L)
    P = X.sym("P", nzh, nzh)
    p = X.sym("p", nzh)
    a = X.sym("act", ocp.n_act)
    A, B, Q, Sm, R = (ocp.stage_field(blk, k) for k in ("A", "B", "Q", "S", "R"))
    b, q, r = ocp.stage_field(blk, "b"), ocp.stage_field(blk, "q"), ocp.stage_field(blk, "r")
    lbu, ubu = ocp.stage_field(blk, "lbu"), ocp.stage_field(blk, "ubu")
    lg, ug = ocp.stage_field(blk, "lg"), ocp.stage_field(blk, "ug")
    C, D = ocp.stage_field(blk, "C"), ocp.stage_field(blk, "D")
    Bu, Su, Ruu, ru = B[:, :nu], Sm[:nu, :], R[:nu, :nu], r[:nu]
    ab, ar = a[:nu], a[nu:2 * nu]
    lo_b, hi_b = ab * (ab - 1) / 2, ab * (ab + 1) / 2  # -1 / +1 selectors without branches
    lo_r, hi_r = ar * (ar - 1) / 2, ar * (ar + 1) / 2
    e = 1 - lo_b - hi_b - lo_r - hi_r  # free inputs
    i_rate = ocp.ng - nu  # first rate row
    # fixed inputs: du = Lz dzh + l (bound: constant; rate: previous input + rate bound)
    l = lo_b * lbu[:nu] + hi_b * ubu[:nu] + lo_r * lg[i_rate:] + hi_r * ug[i_rate:]
    Lz = ca.horzcat(X.zeros(nu, nz), ca.diag(lo_r + hi_r))
    if ns:  # slacks: ds = Mz dzh + Mu du + m, eliminated from the stage QP
        Mz, Mu, m = _slack_law(ocp, a[2 * nu:], C, D, lg, ug, lbu)
        Bs, Ss, Rus, Rss = B[:, nu:], Sm[nu:, :], R[:nu, nu:], R[nu:, nu:]
        SsM = ca.mtimes(Ss.T, Mz)
        RM = ca.mtimes(Rss, Mz)
        gs = r[nu:] + ca.mtimes(Rss, m)
        A = A + ca.mtimes(Bs, Mz)
        Bu = Bu + ca.mtimes(Bs, Mu)
        bh = b + ca.mtimes(Bs, m)
        Q = Q + SsM + SsM.T + ca.mtimes(Mz.T, RM)
        Su = Su + ca.mtimes(Rus, Mz) + ca.mtimes(Mu.T, Ss) + ca.mtimes(Mu.T, RM)
        RuM = ca.mtimes(Rus, Mu)
        Ruu = Ruu + RuM + RuM.T + ca.mtimes(Mu.T, ca.mtimes(Rss, Mu))
        q = q + ca.mtimes(Ss.T, m) + ca.mtimes(Mz.T, gs)
        ru = ru + ca.mtimes(Rus, m) + ca.mtimes(Mu.T, gs)
    else:
        bh = b
    # substitute du = E du_f + Lz dz + l
    At = A + ca.mtimes(Bu, Lz)
    bt = bh + ca.mtimes(Bu, l)
    SuL = ca.mtimes(Su.T, Lz)
    Qt = Q + SuL + SuL.T + ca.mtimes(Lz.T, ca.mtimes(Ruu, Lz))
    St = Su + ca.mtimes(Ruu, Lz)
    rl = ru + ca.mtimes(Ruu, l)
    qt = q + ca.mtimes(Lz.T, rl) + ca.mtimes(Su.T, l)
    Pb = ca.mtimes(P, bt) + p
    PB = ca.mtimes(P, Bu)
    E = ca.diag(e)
    Rh = ca.mtimes(E, ca.mtimes(Ruu + ca.mtimes(Bu.T, PB), E)) + ca.diag(1 - e)
    Sh = ca.mtimes(E, St + ca.mtimes(PB.T, At))
    rh = e * (rl + ca.mtimes(Bu.T, Pb))
    Kk = small(Rh, ca.horzcat(Sh, rh))
    K, k = Kk[:, :nzh], Kk[:, nzh]
    Pn = Qt + ca.mtimes(At.T, ca.mtimes(P, At)) + ca.mtimes(Sh.T, K)
    Pn = 0.5 * (Pn + Pn.T)
    pn = qt + ca.mtimes(At.T, Pb) + ca.mtimes(Sh.T, k)
    # total law du = (K + Lz) dz + (k + l): K, k vanish on fixed rows
    sgn = lo_b + lo_r - hi_b - hi_r  # -sign of the admissible objective gradient
    out = ca.vertcat(ca.vec(K + Lz), k + l, bh, ca.vec(P), p, -sgn)
    if ns:
        out = ca.vertcat(out, ca.vec(ca.densify(ca.horzcat(Mz, Mu, m))), a[2 * nu:])
    back = ca.Function("ric_back", [P, p, blk, a], [Pn, pn, out])
    rev = list(range(N - 1, -1, -1))
    _, _, ric = back.mapaccum("ric_back_N", N, 2)(QN, qN, blocks[:, rev], act[:, rev])
    return ric[:, rev]


def _slack_law(ocp, a_s, C, D, lg, ug, lbu):
    """``(Mz, Mu, m)`` of the slacks' law ``ds = Mz dzh + Mu du + m`` for the soft-row guess ``a_s``.

    Soft row ``j`` is the pair of rows ``c - s <= ub`` (row ``n_hard + 2 j``) and
    ``c + s >= lb`` (the next): guessed upper (+1), the first holds with equality,
    ``ds = C dzh + D_u du - ug``; lower (-1), ``ds = lg - C dzh - D_u du``; inactive (0),
    the slack is zero, ``ds = -s = lbu``.
    """
    nu, ns, nh = ocp.pm.nu, ocp.nv - ocp.pm.nu, ocp.hard.size
    iu = [nh + 2 * j for j in range(ns)]
    il = [nh + 2 * j + 1 for j in range(ns)]
    hi, lo = a_s * (a_s + 1) / 2, a_s * (a_s - 1) / 2
    Hi, Lo = ca.diag(hi), ca.diag(lo)
    Mz = ca.mtimes(Hi, C[iu, :]) - ca.mtimes(Lo, C[il, :])
    Mu = ca.mtimes(Hi, D[iu, :nu]) - ca.mtimes(Lo, D[il, :nu])
    m = -hi * ug[iu] + lo * lg[il] + (1 - hi - lo) * lbu[nu:]
    return Mz, Mu, m


def riccati_function(ocp) -> ca.Function:
    """``(qp_data, active) -> ric``: the Riccati blocks of the prepared QP for another active-set guess.

    The backward recursion of :func:`riccati_active_set` on the QP data already in the
    buffer (no new linearization): an active-set correction costs one Riccati sweep.
    """
    N, nzh, L = ocp.N, ocp.nzh, ocp.L
    data = ca.MX.sym("qp_data", ocp.n_data)
    act = ca.MX.sym("active", N * ocp.n_act)
    blocks = ca.reshape(data[:N * L], L, N)
    QN = ca.reshape(data[N * L:N * L + nzh * nzh], nzh, nzh)
    qN = data[N * L + nzh * nzh:N * L + nzh * nzh + nzh]
    ric = riccati_active_set(ocp, blocks, QN, qN, ca.reshape(act, ocp.n_act, N))
    return ca.Function("nmpc_riccati", [data, act], [ca.vec(ric)], ["qp_data", "active"], ["ric"])


def fast_feedback_function(ocp) -> ca.Function:
    """``(qp_data, zh0) -> [u_0, primal violation, dual violation, hard-row violation, dw, g, a_s]``.

    For the guessed active set: ``zh0`` is the (scaled, augmented) initial state, ``u_0``
    the first input in SI units (the linearization point's plus the step), the
    violations are > 0 where the KKT check fails (any row or bound; a fixed input's or
    an active soft row's multiplier of the wrong sign; a hard path row), ``dw`` the whole
    primal step, ``g`` per stage and input the fixed inputs' signed gradients (> 0: release
    it) and ``a_s`` per stage and soft row the corrected soft-row guess.
    State to input in one compiled call.
    """
    N, nzh, nv, nu = ocp.N, ocp.nzh, ocp.nv, ocp.pm.nu
    ns = nv - nu
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    blk = X.sym("blk", ocp.L)
    rb = X.sym("ric", ocp.L_ric)
    dz = X.sym("dz", nzh)
    o, f = 0, {}
    for k, n in ocp.ric_sizes.items():
        f[k] = rb[o:o + n]
        o += n
    K = ca.reshape(f["K"], nu, nzh)
    P1 = ca.reshape(f["P1"], nzh, nzh)
    A, B, C, D = (ocp.stage_field(blk, k) for k in ("A", "B", "C", "D"))
    Sm, R, r = ocp.stage_field(blk, "S"), ocp.stage_field(blk, "R"), ocp.stage_field(blk, "r")
    lg, ug, lbu, ubu = (ocp.stage_field(blk, k) for k in ("lg", "ug", "lbu", "ubu"))
    du = ca.mtimes(K, dz) + f["kf"]
    if ns:  # the slacks' law of the guess
        Msl = ca.reshape(f["Ms"], ns, nzh + nu + 1)
        ds = ca.mtimes(Msl[:, :nzh], dz) + ca.mtimes(Msl[:, nzh:nzh + nu], du) + Msl[:, nzh + nu]
        dz1 = ca.mtimes(A, dz) + ca.mtimes(B[:, :nu], du) + ca.mtimes(B[:, nu:], ds) + ocp.stage_field(blk, "b")
    else:
        ds = X(0, 1)
        dz1 = ca.mtimes(A, dz) + ca.mtimes(B[:, :nu], du) + f["bh"]
    y = ca.mtimes(C, dz) + ca.mtimes(D[:, :nu], du) + (ca.mtimes(D[:, nu:], ds) if ns else 0)
    tol = 1e-9
    rows = [lg - y, y - ug, lbu[:nu] - du, du - ubu[:nu]] + ([lbu[nu:] - ds] if ns else [])  # slacks >= 0
    viol = ca.mmax(ca.vertcat(*rows)) - tol
    lam1 = ca.mtimes(P1, dz1) + f["p1"]
    gu = ca.mtimes(R[:nu, :nu], du) + ca.mtimes(Sm[:nu, :], dz) + r[:nu] + ca.mtimes(B[:, :nu].T, lam1)
    n_h = ocp.hard.size  # hard path rows, then the soft rows' pairs, then the rate rows
    if ns:
        gu = gu + ca.mtimes(R[:nu, nu:], ds)
        # the slacks' gradient: the multiplier of an active soft row or of an inactive slack's bound
        gs = (ca.mtimes(R[nu:, :nu], du) + ca.mtimes(R[nu:, nu:], ds) + ca.mtimes(Sm[nu:, :], dz) + r[nu:]
              + ca.mtimes(B[:, nu:].T, lam1))
        gu = gu + ca.mtimes(Msl[:, nzh:nzh + nu].T, gs)  # a fixed input moves the active rows' slacks
        a_s = f["as"]
        iu = [n_h + 2 * j for j in range(ns)]
        il = [n_h + 2 * j + 1 for j in range(ns)]
        on = a_s * a_s
        # next guess: an active row stays while its slack is positive, an inactive one becomes active
        # on the side it violates
        sg = on * a_s * (ds - lbu[nu:] > tol) + (1 - on) * ((y[iu] - ug[iu] > tol) - (lg[il] - y[il] > tol))
    else:
        sg = X(0, 1)
    g_act = f["act"] * gu  # > 0: a fixed input's bound multiplier has the wrong sign
    dual = ca.mmax(ca.vertcat(g_act, -gs if ns else X(0, 1))) - tol
    viol_gen = (ca.mmax(ca.vertcat(lg[:n_h] - y[:n_h], y[:n_h] - ug[:n_h])) - tol) if n_h else X(-tol)
    step = ca.Function("fast_step", [dz, blk, rb], [dz1, ca.vertcat(dz, du, ds), viol, dual, viol_gen, g_act, sg])
    data = ca.MX.sym("qp_data", ocp.n_data)
    zh0 = ca.MX.sym("zh0", nzh)
    wbar = data[ocp.off_w:ocp.off_w + nzh + nu]
    dz0 = zh0 - wbar[:nzh]
    blocks = ca.reshape(data[:N * ocp.L], ocp.L, N)
    rics = ca.reshape(data[ocp.off_ric:ocp.off_ric + N * ocp.L_ric], ocp.L_ric, N)
    zs, wk, vs, dl, vg, ga, sg = step.mapaccum("fast_N", N, 1)(dz0, blocks, rics)
    dw = ca.vertcat(ca.vec(wk), zs[:, N - 1])
    u0 = ca.DM(ocp.Du) * (wbar[nzh:] + wk[nzh:nzh + nu, 0])
    out = ca.vertcat(u0, ca.mmax(vs), ca.mmax(dl), ca.mmax(vg), dw, ca.vec(ga), ca.vec(sg))
    return ca.Function("nmpc_fast_feedback", [data, zh0], [out], ["qp_data", "zh0"], ["out"])


def _qp_maps(ocp):
    """Index maps from ``ext = [data, -data, -1, inf, -inf]`` to the sparse QP of CasADi's ``conic``
    (absent bounds become infinite: some plugins treat the QP data's large finite stand-ins as bounds)."""
    N, nzh, nv, ng, nw = ocp.N, ocp.nzh, ocp.nv, ocp.ng, ocp.nw
    nu = ocp.pm.nu
    nd = ocp.n_data
    NEG, M1, PB, MB = nd, 2 * nd, 2 * nd + 1, 2 * nd + 2
    lay = ocp.layout
    rows, cols, src = [], [], []

    def block(r0, c0, nr, nc, o, sym=False):
        i, j = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        rows.append((r0 + i).ravel())
        cols.append((c0 + j).ravel())
        src.append((o + j * nr + i).ravel())
        if sym:
            rows.append((c0 + j).ravel())
            cols.append((r0 + i).ravel())
            src.append((o + j * nr + i).ravel())

    for k in range(N):
        c = k * nw
        block(c, c, nzh, nzh, lay["Q"][k])
        block(c + nzh, c, nv, nzh, lay["S"][k], sym=True)
        block(c + nzh, c + nzh, nv, nv, lay["R"][k])
    block(N * nw, N * nw, nzh, nzh, lay["Q"][N])
    H_sp, H_map = _csc_perm(ocp.n_w, ocp.n_w, *(np.concatenate(a) for a in (rows, cols, src)))
    rows, cols, src = [], [], []
    nr = nzh + ng
    for k in range(N):
        r0, c0 = k * nr, k * nw
        block(r0, c0, nzh, nzh, lay["A"][k])
        block(r0, c0 + nzh, nzh, nv, lay["B"][k])
        rows.append(r0 + np.arange(nzh))
        cols.append(c0 + nw + np.arange(nzh))
        src.append(np.full(nzh, M1))
        block(r0 + nzh, c0, ng, nzh, lay["C"][k])
        block(r0 + nzh, c0 + nzh, ng, nv, lay["D"][k])
    A_sp, A_map = _csc_perm(N * nr, ocp.n_w, *(np.concatenate(a) for a in (rows, cols, src)))
    g_map = np.concatenate([np.concatenate([lay["q"][k] + np.arange(nzh), lay["r"][k] + np.arange(nv)])
                            for k in range(N)] + [lay["q"][N] + np.arange(nzh)])
    lg_i = np.where(np.isfinite(ocp.g_lb), np.arange(ng), -1)
    ug_i = np.where(np.isfinite(ocp.g_ub), np.arange(ng), -1)

    def rows(base, idx, inf):
        return np.where(idx >= 0, base + idx, inf)

    lba = np.concatenate([np.concatenate([NEG + lay["b"][k] + np.arange(nzh), rows(lay["lg"][k], lg_i, MB)])
                          for k in range(N)])
    uba = np.concatenate([np.concatenate([NEG + lay["b"][k] + np.arange(nzh), rows(lay["ug"][k], ug_i, PB)])
                          for k in range(N)])
    ub_v = np.concatenate([np.arange(nu), np.full(nv - nu, -1)])  # slacks: no upper bound
    lbx = np.concatenate([np.concatenate([np.full(nzh, MB), lay["lbu"][k] + np.arange(nv)]) for k in range(N)]
                         + [np.full(nzh, MB)])
    ubx = np.concatenate([np.concatenate([np.full(nzh, PB), rows(lay["ubu"][k], ub_v, PB)]) for k in range(N)]
                         + [np.full(nzh, PB)])
    return H_sp, H_map, A_sp, A_map, g_map, lba, uba, lbx, ubx


def conic_feedback(ocp, qp_solver: str, options: dict | None = None) -> ca.Function:
    """``(qp_data, zh0) -> [u0, primal violation, dual residual, cost, w_new]`` with a CasADi QP plugin."""
    key = (qp_solver, repr(sorted((options or {}).items())))
    if key in ocp.conic_cache:
        return ocp.conic_cache[key]
    if qp_solver not in available_qp_solvers():
        raise ParameterError(f"qp_solver={qp_solver!r} is not available; valid: {', '.join(available_qp_solvers())}")
    N, nzh, nu = ocp.N, ocp.nzh, ocp.pm.nu
    H_sp, H_map, A_sp, A_map, g_map, lba_m, uba_m, lbx_m, ubx_m = _qp_maps(ocp)
    opts = {"error_on_fail": False}
    if qp_solver in ("hpipm", "fatrop"):
        opts.update({"N": N, "nx": [nzh] * (N + 1), "nu": [ocp.nv] * N + [0], "ng": [ocp.ng] * N + [0]})
    if qp_solver == "fatrop":
        opts["structure_detection"] = "manual"
    defaults = {
        "hpipm": {"hpipm": {"iter_max": 50, "mode": "speed", "res_g_max": 1e-8, "res_b_max": 1e-8,
                            "res_d_max": 1e-8, "res_m_max": 1e-8}},
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 500},
        "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 20000,
                          "polishing": True}},
        "daqp": {},
        "fatrop": {"fatrop": {"print_level": 0}},
        "qpoases": {"printLevel": "none", "sparse": True},
    }
    for k, val in {**defaults.get(qp_solver, {}), **(options or {})}.items():
        opts[k] = {**opts[k], **val} if isinstance(val, dict) and isinstance(opts.get(k), dict) else val
    qp = ca.conic("nmpc_qp_" + qp_solver, qp_solver, {"h": H_sp, "a": A_sp}, opts)
    data = ca.MX.sym("qp_data", ocp.n_data)
    zh0 = ca.MX.sym("zh0", nzh)
    ext = ca.vertcat(data, -data, ca.DM([-1.0, np.inf, -np.inf]))
    Hm = ca.sparsity_cast(ext[H_map.tolist()], H_sp)
    Am = ca.sparsity_cast(ext[A_map.tolist()], A_sp)
    g = ext[g_map.tolist()]
    lba, uba = ext[lba_m.tolist()], ext[uba_m.tolist()]
    Wb = data[ocp.off_w:ocp.off_w + ocp.n_w]
    dz0 = zh0 - Wb[:nzh]
    lbx = ca.vertcat(dz0, ext[lbx_m[nzh:].tolist()])
    ubx = ca.vertcat(dz0, ext[ubx_m[nzh:].tolist()])
    sol = qp(h=Hm, g=g, a=Am, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
    dw = sol["x"]
    Adw = Am @ dw
    viol = ca.mmax(ca.vertcat(ca.fmax(lba - Adw, 0), ca.fmax(Adw - uba, 0), ca.fmax(lbx - dw, 0),
                              ca.fmax(dw - ubx, 0)))
    # stationarity of the QP Lagrangian; using every output also keeps plugins that write all
    # of them (HPIPM) from writing through null pointers
    dual = ca.mmax(ca.fabs(Hm @ dw + g + Am.T @ sol["lam_a"] + sol["lam_x"]))
    Wn = Wb + dw
    u0 = ca.DM(ocp.Du) * Wn[nzh:nzh + nu]
    f = ca.Function("nmpc_fb_" + qp_solver, [data, zh0], [ca.vertcat(u0, viol, dual, sol["cost"], Wn)],
                    ["qp_data", "zh0"], ["out"])
    ocp.conic_cache[key] = f
    return f


def _csc_perm(nrow: int, ncol: int, rows, cols, src):
    """CasADi sparsity of the triplets and ``src`` in column-major (CCS) order."""
    m = scipy.sparse.coo_matrix((np.asarray(src, dtype=float) + 1.0, (rows, cols)), shape=(nrow, ncol)).tocsc()
    m.sort_indices()
    sp = ca.Sparsity(nrow, ncol, m.indptr.tolist(), m.indices.tolist())
    return sp, (m.data - 1.0).round().astype(np.int64)


NOISY_PLUGINS = ("fatrop", "qpoases")  # print to the C stdout whatever their options say


class quiet_stdout:
    """Silence the process's C-level stdout (QP plugins that print) for a block."""

    def __enter__(self):
        import sys

        sys.stdout.flush()
        self._fd = os.dup(1)
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)

    def __exit__(self, *exc):
        os.dup2(self._fd, 1)
        os.close(self._fd)
        os.close(self._null)
