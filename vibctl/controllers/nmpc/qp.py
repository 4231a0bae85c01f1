"""QP back-ends of the real-time iteration: one Gauss-Newton QP per sample, three ways to solve it.

* the *fast path*: the QP restricted to the active set guessed from the previous plan
  (inputs on their bounds or rate bounds, slacks at zero) is an equality-constrained
  QP solved by a Riccati recursion; its backward pass is part of the compiled
  preparation (:func:`riccati_active_set`), its forward pass for the measured state
  and the KKT check that proves the guess right are one compiled call
  (:func:`fast_feedback_function`);
* HPIPM's OCP-structured interior-point method called directly on the same QP data
  (:class:`vibctl.native.calls.HpipmQP`), when the guess is wrong;
* CasADi's QP plugins (:data:`QP_SOLVERS`, :func:`conic_feedback`) on the same data
  mapped to a general sparse QP, for comparison.

The functions take the :class:`~.ocp.ShootingOCP` whose QP data layout they read.
"""
from __future__ import annotations

import os
import sys

import casadi as ca
import numpy as np
import scipy.sparse

from vibctl.plant.params import ParameterError

__all__ = ["QP_SOLVERS", "available_qp_solvers", "riccati_active_set", "riccati_stage", "riccati_function",
           "fast_feedback_function", "exogenous_states", "reduced_qp_function", "reduced_step_gather",
           "conic_feedback", "condensed_feedback",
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


def riccati_active_set(ocp, blocks, QN, qN, act, stage=None):
    """Riccati recursion of the QP restricted to a guessed active set.

    The guess, per stage ``act = [bound (nu), rate (nu), slack (ns), hard row
    (ocp.hard_fix)]`` with -1 lower / +1 upper / 0 inactive, fixes inputs at their
    bounds, at the rate bound relative to the previous input or (one input) on an
    active hard path row or limit row (``ocp.hard_fix``; a limit row's slack then at zero: the
    exact penalty's solution while the limit can be met; affine laws in the augmented state), and each
    slack either at zero (0) or on its soft row (-1: the lower row ``c + s >= lb``
    holds with equality, so ``s = lb - c``; +1: the upper row ``c - s <= ub``): an
    affine law in the state and the inputs.  Every other inequality is dropped.  The
    equality-constrained QP that remains is solved by a backward Riccati recursion
    here (the preparation); the forward pass for the measured state and the KKT
    check (every dropped row satisfied, every slack non-negative, every active
    row's multiplier of the right sign) are the compiled fast feedback.  When the
    check passes the result is the QP's solution (convexity), else the guess is
    corrected or the QP solver runs.

    Small models use scalar code on the structural sparsity of the stage blocks
    (fastest), large ones sparse-dense MX matrix products (compact generated code
    for the whole-mill model).  ``stage``: :func:`riccati_stage`'s result where the caller has it.
    """
    back, sp_P, sp_p = riccati_stage(ocp) if stage is None else stage
    N = ocp.N
    # the stages called from the last to the first on their columns of the data as they lie (no
    # reversed copies of the blocks and the result)
    P, p = ca.project(ca.tril(QN), sp_P), ca.project(qN, sp_p)
    ric = [None] * N
    for k in range(N - 1, -1, -1):
        P, p, ric[k] = back(P, p, blocks[:, k], act[:, k])
    return ca.horzcat(*ric)


def riccati_stage(ocp):
    """One stage of the recursion of :func:`riccati_active_set`: ``(back, sp_P, sp_p)`` with
    ``back(P_l, p, blk, act) -> (P_l, p, ric)`` from the next stage's cost-to-go (``P_l`` the lower
    triangle on ``sp_P``, ``p`` on ``sp_p``) to this stage's, and the stage's Riccati block."""
    nzh, nv, nu = ocp.nzh, ocp.nv, ocp.pm.nu
    nz, ns, nh = ocp.pm.nz, nv - nu, ocp.hard.size
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    Rs = ca.SX.sym("R", nu, nu)
    Ms = ca.SX.sym("M", nu, nzh + 1)
    small = ca.Function("ric_solve", [Rs, Ms], [-ca.solve(Rs, Ms)])
    blk = X.sym("blk", ocp.L)
    sp_P, sp_p = _cost_to_go_sparsity(ocp)
    P_l = X.sym("P", sp_P)  # the cost-to-go Hessian by its lower triangle
    P = ca.tril2symm(P_l)
    p = X.sym("p", sp_p)
    a = X.sym("act", ocp.n_act)
    A, B, Q, Sm, R = (ocp.stage_field(blk, k) for k in ("A", "B", "Q", "S", "R"))
    C, D = ocp.stage_field(blk, "C"), ocp.stage_field(blk, "D")
    b, q, r = ocp.stage_field(blk, "b"), ocp.stage_field(blk, "q"), ocp.stage_field(blk, "r")
    lbu, ubu = ocp.stage_field(blk, "lbu"), ocp.stage_field(blk, "ubu")
    lg, ug = ocp.stage_field(blk, "lg"), ocp.stage_field(blk, "ug")
    ab, ar = a[:nu], a[nu:2 * nu]
    lo_b, hi_b = ab * (ab - 1) / 2, ab * (ab + 1) / 2  # -1 / +1 selectors without branches
    lo_r, hi_r = ar * (ar - 1) / 2, ar * (ar + 1) / 2
    e = 1 - lo_b - hi_b - lo_r - hi_r  # free inputs
    i_rate = ocp.ng - nu  # first rate row
    # fixed inputs: du = Lz dzh + l (bound: constant; rate: previous input + rate bound)
    l = lo_b * lbu[:nu] + hi_b * ubu[:nu] + lo_r * lg[i_rate:] + hi_r * ug[i_rate:]
    Lz = ca.horzcat(X.zeros(nu, nz), ca.diag(lo_r + hi_r))
    sgn = lo_b + lo_r - hi_b - hi_r  # -sign of the admissible objective gradient
    hf = [int(i) for i in ocp.hard_fix]
    if hf:  # one input, fixed by an active hard row: du = (bound - C_r dzh) / D_r
        # (a limit row's: with its slack held at zero, ds = lbu_s, which enters the row by D_s)
        ah = a[2 * nu + ns:]
        lo_h, hi_h = ah * (ah - 1) / 2, ah * (ah + 1) / 2
        sel = lo_h + hi_h
        Dh = D[hf, 0]
        den = Dh * sel + (1 - sel)
        l = l + ca.sum1((lo_h * lg[hf] + hi_h * ug[hf]) / den)
        if ns and (ocp.hard_fix_slack >= 0).any():
            l = l - ca.sum1(sel * ca.mtimes(D[hf, nu:], lbu[nu:]) / den)
        Lz = Lz - ca.mtimes((sel / den).T, C[hf, :])
        e = e - ca.sum1(sel)
        sgn = sgn + ca.sum1((lo_h - hi_h) * ca.sign(Dh))
    E = ca.diag(e)
    if ns:  # slacks: ds = Gz dzh + Gu du + g0 (zero, or on their lower / upper soft row)
        asl = a[2 * nu:2 * nu + ns]
        lo_s, hi_s = asl * (asl - 1) / 2, asl * (asl + 1) / 2
        i_up = [nh + 2 * j for j in range(ns)]
        i_lo = [nh + 2 * j + 1 for j in range(ns)]
        Gz = ca.mtimes(ca.diag(hi_s), C[i_up, :]) - ca.mtimes(ca.diag(lo_s), C[i_lo, :])
        Gu = ca.mtimes(ca.diag(hi_s), D[i_up, :nu]) - ca.mtimes(ca.diag(lo_s), D[i_lo, :nu])
        g0 = (1 - lo_s - hi_s) * lbu[nu:] + lo_s * lg[i_lo] - hi_s * ug[i_up]
        Vz = ca.vertcat(Lz, Gz + ca.mtimes(Gu, Lz))
        Vu = ca.vertcat(E, ca.mtimes(Gu, E))
        v0 = ca.vertcat(l, g0 + ca.mtimes(Gu, l))
    else:
        Gu = X(0, nu)
        Vz, Vu, v0 = Lz, E, l
    # substitute dv = Vz dz + Vu du_f + v0 (du_f: the free inputs)
    At = A + ca.mtimes(B, Vz)
    bt = b + ca.mtimes(B, v0)
    SV = Sm + ca.mtimes(R, Vz)
    SvV = ca.mtimes(Sm.T, Vz)
    Qt = Q + SvV + SvV.T + ca.mtimes(Vz.T, ca.mtimes(R, Vz))
    rv = r + ca.mtimes(R, v0)
    qt = q + ca.mtimes(Vz.T, rv) + ca.mtimes(Sm.T, v0)
    Pb = ca.mtimes(P, bt) + p
    Bt = ca.mtimes(B, Vu)
    PB = ca.mtimes(P, Bt)
    Rh = ca.mtimes(Vu.T, ca.mtimes(R, Vu)) + ca.mtimes(Bt.T, PB) + ca.diag(1 - e)
    Sh = ca.mtimes(Vu.T, SV) + ca.mtimes(PB.T, At)
    rh = ca.mtimes(Vu.T, rv) + ca.mtimes(Bt.T, Pb)
    Kk = small(Rh, ca.horzcat(Sh, rh))
    K, k = Kk[:, :nzh], Kk[:, nzh]
    Pn = ca.project(ca.tril(Qt + ca.mtimes(At.T, ca.mtimes(P, At)) + ca.mtimes(Sh.T, K)), sp_P)
    pn = ca.project(qt + ca.mtimes(At.T, Pb) + ca.mtimes(Sh.T, k), sp_p)
    # total law dv = (Vz + Vu K) dz + (v0 + Vu k): K, k vanish on fixed rows
    out = ca.densify(ca.vertcat(ca.vec(Vz + ca.mtimes(Vu, K)), v0 + ca.mtimes(Vu, k), ca.vec(P), p, -sgn, ca.vec(Gu)))
    back = ca.Function("ric_back", [P_l, p, blk, a], [Pn, pn, out], {"cse": X is ca.SX})
    return back, sp_P, sp_p


def exogenous_states(ocp) -> np.ndarray:
    """Mask of the *exogenous* augmented states: no stage control enters them and they evolve among
    themselves (the disturbance-line oscillators), by the structural sparsity of the dynamics."""
    A = np.array(ocp.stage_sparsity["A"]) != 0
    B = np.array(ocp.stage_sparsity["B"]) != 0
    exo = ~B.any(axis=1)
    while True:
        drop = exo & (A & ~exo[None, :]).any(axis=1)
        if not drop.any():
            break
        exo &= ~drop
    return exo


def _cost_to_go_sparsity(ocp):
    """Sparsity of the cost-to-go ``(P, p)`` the recursion needs: ``P``'s lower triangle, and neither
    the block of ``P`` nor the entries of ``p`` of the exogenous states (:func:`exogenous_states`).
    Those entries never reach the gains, the feedforward or the multipliers of the inputs (exactly:
    the stage blocks' structural zeros)."""
    nzh = ocp.nzh
    exo = exogenous_states(ocp)
    i, j = np.tril_indices(nzh)
    keep = ~(exo[i] & exo[j])
    sp_P = ca.Sparsity.triplet(nzh, nzh, i[keep].tolist(), j[keep].tolist())
    rows = np.flatnonzero(~exo).tolist()
    sp_p = ca.Sparsity.triplet(nzh, 1, rows, [0] * len(rows))
    return sp_P, sp_p


def _stage_data(ocp, data):
    """The prepared QP buffer ``data`` (MX) read as ``(blocks, QN, qN)``: the stage blocks one per
    column (``L`` by ``N``), the terminal weight and its linear term."""
    N, nzh, L = ocp.N, ocp.nzh, ocp.L
    o = N * L
    return (ca.reshape(data[:o], L, N), ca.reshape(data[o:o + nzh * nzh], nzh, nzh),
            data[o + nzh * nzh:o + nzh * nzh + nzh])


def riccati_function(ocp) -> ca.Function:
    """``(qp_data, active) -> ric``: the Riccati blocks of the prepared QP for another active-set guess.

    The backward recursion of :func:`riccati_active_set` on the QP data already in the
    buffer (no new linearization): an active-set correction costs one Riccati sweep.
    """
    N = ocp.N
    data = ca.MX.sym("qp_data", ocp.n_data)
    act = ca.MX.sym("active", N * ocp.n_act)
    blocks, QN, qN = _stage_data(ocp, data)
    ric = riccati_active_set(ocp, blocks, QN, qN, ca.reshape(act, ocp.n_act, N))
    return ca.Function("nmpc_riccati", [data, act], [ca.vec(ric)], ["qp_data", "active"], ["ric"])


def fast_feedback_function(ocp) -> ca.Function:
    """``(qp_data, zh0, active) -> [u_0, primal violation, dual violation, hard-row violation, dw, next guess]``.

    For the guessed active set ``active`` (the one the loaded Riccati blocks were
    computed for): ``zh0`` is the (scaled, augmented) initial state, ``u_0`` the first
    input in SI units (the linearization point's plus the step), the violations are > 0
    where the KKT check fails (any row or bound, a negative slack; a fixed input's or an
    active soft row's multiplier of the wrong sign; a hard path row the guess cannot
    hold: only those count in the hard-row violation), ``dw`` the whole primal step and
    the next guess the corrected active set (:func:`_next_guess`, per stage as
    ``active``).  State to input in one compiled call.
    """
    N, nzh, nv, nu = ocp.N, ocp.nzh, ocp.nv, ocp.pm.nu
    ns, nh = nv - nu, ocp.hard.size
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    blk = X.sym("blk", ocp.L)
    rb = X.sym("ric", ocp.L_ric)
    dz = X.sym("dz", nzh)
    o, f = 0, {}
    for k, n in ocp.ric_sizes.items():
        f[k] = rb[o:o + n]
        o += n
    K = ca.reshape(f["K"], nv, nzh)
    P1 = ca.reshape(f["P1"], nzh, nzh)
    A, B, C, D = (ocp.stage_field(blk, k) for k in ("A", "B", "C", "D"))
    Sm, R, r, b = ocp.stage_field(blk, "S"), ocp.stage_field(blk, "R"), ocp.stage_field(blk, "r"), \
        ocp.stage_field(blk, "b")
    lg, ug, lbu, ubu = (ocp.stage_field(blk, k) for k in ("lg", "ug", "lbu", "ubu"))
    dv = ca.mtimes(K, dz) + f["kf"]
    du, ds = dv[:nu], dv[nu:]
    dz1 = ca.mtimes(A, dz) + ca.mtimes(B, dv) + b
    y = ca.mtimes(C, dz) + ca.mtimes(D, dv)
    tol = 1e-9
    viol = ca.mmax(ca.vertcat(lg - y, y - ug, lbu - dv, du - ubu[:nu])) - tol
    lam1 = ca.mtimes(P1, dz1) + f["p1"]
    grad = ca.mtimes(R, dv) + ca.mtimes(Sm, dz) + r + ca.mtimes(B.T, lam1)
    gu = grad[:nu]
    if ns:  # an active soft row's multiplier is the slack's gradient; it acts on u through the row
        gu = gu + ca.mtimes(ca.reshape(f["Gu"], ns, nu).T, grad[nu:])
    g_act = f["act"] * gu  # > 0: a fixed input's bound multiplier has the wrong sign
    hf = [int(i) for i in ocp.hard_fix]
    a = X.sym("act", ocp.n_act)
    d_parts = [g_act, -grad[nu:]]  # slack gradients: bound or row multipliers >= 0
    lim = [(k, int(j)) for k, j in enumerate(ocp.hard_fix_slack) if j >= 0]
    if lim:  # a limit row held with its slack at zero: its multiplier |gu / D_u| at most the slack's
        # gradient (else the slack would pay: the exact penalty's solution is not the held one)
        ah = a[2 * nu + ns:]
        for k, j in lim:
            d_parts.append(ca.fabs(ah[k]) * (ca.fabs(gu[0]) - ca.fabs(D[hf[k], 0]) * grad[nu + j]))
    dual = ca.mmax(ca.vertcat(*d_parts)) - tol
    h_left = [i for i in range(nh) if i not in hf]  # hard rows the guess cannot hold
    viol_gen = (ca.mmax(ca.vertcat(lg[h_left] - y[h_left], y[h_left] - ug[h_left])) - tol) if h_left else X(-tol)

    def soft_need(y):  # the soft rows' slack guess at row values y (the trial's, or with its input held)
        if not ns:
            return X(0, 1)
        # slack each soft row needs at (z, u): lower row lb - c, upper row c - ub
        i_up = [nh + 2 * j for j in range(ns)]
        i_lo = [nh + 2 * j + 1 for j in range(ns)]
        need_lo = lg[i_lo] - y[i_lo] + ds - lbu[nu:]
        need_up = y[i_up] + ds - ug[i_up] - lbu[nu:]
        return ca.if_else(need_lo > tol, -1.0, 0.0) * (need_lo >= need_up) \
            + ca.if_else(need_up > tol, 1.0, 0.0) * (need_up > need_lo)

    act_next = _next_guess(ocp, a, dz, du, y, lg, ug, lbu, ubu, g_act, soft_need, tol, D)
    step = ca.Function("fast_step", [dz, blk, rb, a], [dz1, ca.vertcat(dz, dv), viol, dual, viol_gen, act_next],
                       {"cse": X is ca.SX})
    data = ca.MX.sym("qp_data", ocp.n_data)
    zh0 = ca.MX.sym("zh0", nzh)
    wbar = data[ocp.off_w:ocp.off_w + nzh + nu]
    dz0 = zh0 - wbar[:nzh]
    blocks = ca.reshape(data[:N * ocp.L], ocp.L, N)
    rics = ca.reshape(data[ocp.off_ric:ocp.off_ric + N * ocp.L_ric], ocp.L_ric, N)
    act = ca.MX.sym("active", N * ocp.n_act)
    zs, wk, vs, dl, vg, an = step.mapaccum("fast_N", N, 1)(dz0, blocks, rics, ca.reshape(act, ocp.n_act, N))
    dw = ca.vertcat(ca.vec(wk), zs[:, N - 1])
    u0 = ca.DM(ocp.Du) * (wbar[nzh:] + wk[nzh:nzh + nu, 0])
    out = ca.vertcat(u0, ca.mmax(vs), ca.mmax(dl), ca.mmax(vg), dw, ca.vec(an))
    return ca.Function("nmpc_fast_feedback", [data, zh0, act], [out], ["qp_data", "zh0", "active"], ["out"])


def _next_guess(ocp, a, dz, du, y, lg, ug, lbu, ubu, g_act, soft_need, tol, D):
    """The active-set guess of one stage after a trial step (primal-dual active-set update).

    Inputs on or beyond a bound or a rate bound at the trial are fixed there (where both,
    the tighter: on the same side the rate limit where the rate-limited input stays
    inside the bound, else the bound).  With one input, the rows are then judged with the
    input where the guess fixes it: the trial's row values ``y`` moved by the rows' input
    column of ``D`` times the input's move onto that bound, the stage's state held (an input
    inside its bounds, or fixed on one, does not move).  A hard row still violated there takes
    the stage (it is tighter than what fixed the input); one the input at its bound meets does
    not (a trial far beyond a bound violates the drive's limit rows too, where the bound alone
    holds them: measured on the head bite, such guesses cycled through ten corrections); a hard
    row that fixed the input stays unless a bound or rate is now hit.  Fixed inputs whose
    multiplier has the wrong sign (``g_act`` > tol) are released.  Each slack goes to the soft
    row violated with the input there (``soft_need`` of the row values), but a limit row's is
    held by the input while it can be (its slack stays at zero; a limit row whose slack is on
    it is not held by the input), and at a released input the slacks of the soft rows the
    input enters keep their guess (those rows' trial values are the ones at the bound the
    input leaves).  At a solution whose KKT check passed this is the guess for the next
    sample's (shifted) QP.
    """
    nu, nz, ng = ocp.pm.nu, ocp.pm.nz, ocp.ng
    ns, nh = ocp.nv - nu, ocp.hard.size
    hf = [int(i) for i in ocp.hard_fix]
    atol = ca.DM(1e-6 * (ocp.uub_s - ocp.ulb_s))
    ir = ng - nu  # the rate rows
    yr, lgr, ugr, up = y[ir:], lg[ir:], ug[ir:], dz[nz:]

    def flag(x, lo, hi, t):
        return ca.if_else(x >= hi - t, 1.0, 0.0) - ca.if_else(x <= lo + t, 1.0, 0.0)

    fb = flag(du, lbu[:nu], ubu[:nu], atol)
    fr = flag(yr, lgr, ugr, atol)
    same = (fb * fr) > 0
    tight = ca.if_else(fb > 0, ubu[:nu] - ugr - up > 0, lgr + up - lbu[:nu] > 0)
    fb = fb * (1 - same * tight)
    fr = fr * (fb == 0)
    rel = g_act > tol
    # the slacks of the soft rows (upper 2 j, lower 2 j + 1 after the hard rows) the input enters
    d_in = np.asarray(ca.DM(ocp.stage_sparsity["D"], 1.0)[:, 0]).ravel() != 0
    moved = {j for j in range(ns) if d_in[nh + 2 * j] or d_in[nh + 2 * j + 1]}
    if hf and nu == 1:  # the rows with the input where the guess fixes it (the state held)
        # the input's move onto the tighter of its bound and its rate bound on the side it is beyond
        # (the rate row is u - u_prev: its value moves with the input one to one; fb's and fr's rule
        # above); zero inside both
        room_dn = ca.fmax(lbu[0] - du[0], lgr[0] - yr[0])
        room_up = ca.fmin(ubu[0] - du[0], ugr[0] - yr[0])
        y = y + D[:, 0] * ca.fmin(ca.fmax(room_dn, 0.0), room_up)
    s_new = soft_need(y)
    if hf and nu == 1 and moved:
        # a released input: the slacks of the soft rows it enters keep their guess (the trial's values of
        # those rows are the ones at the bound the input leaves)
        s_new = ca.vertcat(*[s_new[j] + rel[0] * (a[2 * nu + j] - s_new[j]) if j in moved else s_new[j]
                             for j in range(ns)])
    parts = [fb * (1 - rel), fr * (1 - rel), s_new]
    if hf:
        ah = a[2 * nu + ns:]
        h = flag(y[hf], lg[hf], ug[hf], tol)
        hs = [int(j) for j in ocp.hard_fix_slack]
        # a limit row whose slack is on it (the guess's) is held by the slack, not by the input
        h = ca.vertcat(*[h[i] * (a[2 * nu + j] == 0) if j >= 0 else h[i] for i, j in enumerate(hs)])
        new = [ca.logic_and(h[i] != 0, h[i] != ah[i]) for i in range(len(hf))]
        st_new = new[0]
        first = [new[0]]
        for i in range(1, len(hf)):
            first.append(ca.logic_and(new[i], 1 - st_new))
            st_new = ca.logic_or(st_new, new[i])
        free_br = ca.logic_and(fb[0] == 0, fr[0] == 0)
        ah_next = ca.vertcat(*[first[i] * h[i] + ca.logic_and(ca.logic_and(ah[i] != 0, h[i] == ah[i]),
                                                              ca.logic_and(1 - st_new, free_br)) * ah[i]
                               for i in range(len(hf))])
        keep = (1 - st_new) * (1 - rel[0])
        ah_next = ah_next * (1 - rel[0])
        if ns and any(j >= 0 for j in hs):  # a held limit row's slack stays at zero
            held = [0] * ns
            for i, j in enumerate(hs):
                if j >= 0:
                    held[j] = held[j] + ca.fabs(ah_next[i])
            s_new = ca.vertcat(*[s_new[j] * (held[j] == 0) for j in range(ns)])
        parts = [fb * keep, fr * keep, s_new, ah_next]
    return ca.vertcat(*parts)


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
    if qp_solver == "qrqp" and ocp.limit_slack.any():
        # qrqp's dual-residual tolerance is absolute (1e-8): the limit slacks' gradient is their penalty
        # (limit_l1, 1e5), on which rounding alone leaves more (measured: 43 of 560 samples of csp-f3
        # impact unsolved, every one solved with 1e-8 of the penalty)
        defaults["qrqp"]["dual_inf_tol"] = 1e-8 * max(1.0, ocp.limit_l1)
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
        sys.stdout.flush()
        self._fd = os.dup(1)
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)

    def __exit__(self, *exc):
        os.dup2(self._fd, 1)
        os.close(self._fd)
        os.close(self._null)


# the fields of a stage block of the prepared QP (ShootingOCP.stage_field), in HPIPM's order
STAGE_FIELDS = ("A", "B", "b", "Q", "S", "R", "q", "r", "C", "D", "lg", "ug", "lbu", "ubu")
CONDENSED_QRQP_OPTIONS = {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 200}


def condensed_feedback(ocp, options: dict | None = None) -> ca.Function:
    """``(qp_data, zh0, active, warm) -> [u0, violation, dual residual, cost, w_new]``: the prepared QP
    condensed onto the stage controls and solved by CasADi's active-set solver ``qrqp``.

    The states are eliminated by the stage dynamics of the loaded QP (``dz_{k+1} = A_k dz_k +
    B_k dv_k + b_k`` from ``dz_0 = zh0 - zh_bar_0``): the decision variables are the ``N nv``
    stage controls (inputs and slacks), the Hessian and gradient come from a backward sweep of the
    cost's adjoint per column block (``O(N^2)`` block products), the path rows become dense
    lower block-triangular rows in the controls.  ``qrqp`` starts from the bounds active in
    ``active`` (the fast path's last guess, per stage ``[bound, rate, slack, hard row]``: inputs
    fixed on a bound, slacks of inactive soft rows at zero, given as the signs of the initial
    multipliers) where ``warm`` is 1, from no active bound where it is 0.  qrqp has returned
    "success" from a warm start at a point that violates a row (0.14 on a floor row, with the
    guess "every slack at zero"): the violation is tested here, and the caller repeats a failed
    warm-started solve cold.  The full step (states by the dynamics) and the output
    are laid out as :func:`conic_feedback`'s, the violation and residual those of the condensed QP
    (the violation includes complementarity: a solve stopped before optimality does not pass as
    solved).
    Built once per transcription and options (cached on ``ocp.conic_cache``).  Measured on
    ``nmpc-drive+ekf`` (csp-f2-f4, horizon 15: 45 variables, 75 rows): condensing 55 us, qrqp about
    220 us per iteration (its sparse QR of the whole KKT matrix at every active-set change), 4-12
    iterations warm-started; see docs/controllers.md.
    """
    key = ("condensed", repr(sorted((options or {}).items())))
    if key in ocp.conic_cache:
        return ocp.conic_cache[key]
    N, nzh, nv, nu = ocp.N, ocp.nzh, ocp.nv, ocp.pm.nu
    ns = nv - nu
    data = ca.MX.sym("qp_data", ocp.n_data)
    zh0 = ca.MX.sym("zh0", nzh)
    act = ca.MX.sym("active", N * ocp.n_act)
    warm = ca.MX.sym("warm")
    blocks, QN, qN = _stage_data(ocp, data)
    fld = [{n: ocp.stage_field(blocks[:, k], n) for n in STAGE_FIELDS} for k in range(N)]
    Wb = data[ocp.off_w:ocp.off_w + ocp.n_w]
    dz0 = zh0 - Wb[:nzh]
    # forward: free response xf_k and the blocks G[k][j] = d dz_k / d dv_j (j < k)
    xf = [dz0]
    G = [[]]
    for k in range(N):
        A, B = fld[k]["A"], fld[k]["B"]
        xf.append(ca.mtimes(A, xf[k]) + fld[k]["b"])
        G.append([ca.mtimes(A, G[k][j]) for j in range(k)] + [B])
    # gradient at dv = 0: adjoint of the free response
    lam = ca.mtimes(QN, xf[N]) + qN
    g = [None] * N
    for k in range(N - 1, -1, -1):
        f = fld[k]
        g[k] = f["r"] + ca.mtimes(f["S"], xf[k]) + ca.mtimes(f["B"].T, lam)
        if k:
            lam = ca.mtimes(f["Q"], xf[k]) + f["q"] + ca.mtimes(f["A"].T, lam)
    # Hessian blocks H[i][j], i >= j: W_k = d lambda_k / d dv_j by a backward sweep from the terminal cost
    H = [[None] * N for _ in range(N)]
    for j in range(N):
        W = ca.mtimes(QN, G[N][j])
        for i in range(N - 1, j - 1, -1):
            f = fld[i]
            BtW = ca.mtimes(f["B"].T, W)
            if i > j:
                H[i][j] = ca.mtimes(f["S"], G[i][j]) + BtW
                W = ca.mtimes(f["Q"], G[i][j]) + ca.mtimes(f["A"].T, W)
            else:
                H[i][j] = f["R"] + BtW
    Hm = ca.blockcat([[H[i][j] if i >= j else H[j][i].T for j in range(N)] for i in range(N)])
    Hm = 0.5 * (Hm + Hm.T)  # exactly symmetric (the blocks above the diagonal are the transposes)
    gc = ca.vertcat(*g)
    # path rows lg - C xf <= C G v + D v_k <= ug - C xf: the rows with a bound (a soft row's free side
    # is no row), absent bounds infinite
    lg_f, ug_f = np.isfinite(ocp.g_lb), np.isfinite(ocp.g_ub)
    keep = [int(i) for i in np.flatnonzero(lg_f | ug_f)]
    inf_lo = ca.DM(np.where(lg_f, 0.0, -np.inf)[keep])
    inf_up = ca.DM(np.where(ug_f, 0.0, np.inf)[keep])
    sel_lo, sel_up = ca.DM(lg_f[keep].astype(float)), ca.DM(ug_f[keep].astype(float))
    rows, lba, uba = [], [], []
    for k in range(N):
        f = fld[k]
        Ck = f["C"][keep, :]
        c0 = ca.mtimes(Ck, xf[k])
        rows.append(ca.horzcat(*([ca.mtimes(Ck, G[k][j]) for j in range(k)] + [f["D"][keep, :]]
                                 + [ca.MX(len(keep), nv)] * (N - k - 1))))
        # (the QP data's large finite stand-ins of absent bounds are replaced by infinities)
        lba.append(ca.if_else(sel_lo, f["lg"][keep] - c0, inf_lo))
        uba.append(ca.if_else(sel_up, f["ug"][keep] - c0, inf_up))
    Am = ca.vertcat(*rows)
    lba, uba = ca.vertcat(*lba), ca.vertcat(*uba)
    lbx = ca.vertcat(*[fld[k]["lbu"] for k in range(N)])
    ub_in = ca.DM([1.0] * nu + [0.0] * ns)  # slacks: no upper bound
    ubx = ca.vertcat(*[ca.if_else(ub_in, fld[k]["ubu"], np.inf) for k in range(N)])
    # warm start: the guessed active bounds as the signs of the initial multipliers (qrqp: > 0 upper,
    # < 0 lower): fixed inputs on their bound, slacks of inactive soft rows at zero.  The guessed
    # active rows (rate, soft, hard) are left out: on the captured samples where the fast path failed
    # they made qrqp's first KKT system singular on some (no search direction), bounds alone never did
    Ac = ca.reshape(act, ocp.n_act, N)
    lx = []
    for k in range(N):
        lx += [Ac[:nu, k], -(Ac[2 * nu:2 * nu + ns, k] == 0)] if ns else [Ac[:nu, k]]
    lam_x0 = warm * ca.vertcat(*lx)
    opts = {"error_on_fail": False, **CONDENSED_QRQP_OPTIONS, **(options or {})}
    qp = ca.conic("nmpc_cqp", "qrqp", {"h": Hm.sparsity(), "a": Am.sparsity()}, opts)
    sol = qp(h=Hm, g=gc, a=Am, lba=lba, uba=uba, lbx=lbx, ubx=ubx, lam_x0=lam_x0)
    V, lam_x, lam_a = sol["x"], sol["lam_x"], sol["lam_a"]
    AV = ca.mtimes(Am, V)
    # primal violation, and complementarity: a multiplier > 0 (< 0) only on a row or bound at its upper
    # (lower) bound -- an iterate qrqp stopped at before optimality (iteration limit) fails it
    viol = ca.mmax(ca.vertcat(ca.fmax(lba - AV, 0), ca.fmax(AV - uba, 0), ca.fmax(lbx - V, 0), ca.fmax(V - ubx, 0),
                              ca.if_else(lam_a > 0, uba - AV, 0), ca.if_else(lam_a < 0, AV - lba, 0),
                              ca.if_else(lam_x > 0, ubx - V, 0), ca.if_else(lam_x < 0, V - lbx, 0)))
    dual = ca.mmax(ca.fabs(ca.mtimes(Hm, V) + gc + ca.mtimes(Am.T, lam_a) + lam_x))
    # the full step: the states by the stage dynamics
    z, parts = dz0, []
    for k in range(N):
        vk = V[k * nv:(k + 1) * nv]
        parts += [z, vk]
        z = ca.mtimes(fld[k]["A"], z) + ca.mtimes(fld[k]["B"], vk) + fld[k]["b"]
    parts.append(z)
    Wn = Wb + ca.vertcat(*parts)
    u0 = ca.DM(ocp.Du) * Wn[nzh:nzh + nu]
    fn = ca.Function("nmpc_condensed_qp", [data, zh0, act, warm], [ca.vertcat(u0, viol, dual, sol["cost"], Wn)],
                     ["qp_data", "zh0", "active", "warm"], ["out"])
    ocp.conic_cache[key] = fn
    return fn


def reduced_step_gather(ocp, exo: np.ndarray) -> np.ndarray:
    """Indices taking ``[reduced step, exogenous trajectory]`` to the full QP's step (layout of ``w``).

    The reduced step is the QP's step without the exogenous states ``exo``
    (:func:`reduced_qp_function`) in its stage order ``[x_0, v_0, ..., x_{N-1}, v_{N-1}, x_N]``, the
    exogenous trajectory ``de = [de_0, ..., de_N]`` follows it.
    """
    N, nzh, nv = ocp.N, ocp.nzh, ocp.nv
    inn, ie = np.flatnonzero(~exo), np.flatnonzero(exo)
    nn, ne = inn.size, ie.size
    nr = N * (nn + nv) + nn
    perm = np.zeros(ocp.n_w, dtype=np.intp)
    for k in range(N + 1):
        perm[k * (nzh + nv) + inn] = k * (nn + nv) + np.arange(nn)
        perm[k * (nzh + nv) + ie] = nr + k * ne + np.arange(ne)
        if k < N:
            perm[k * (nzh + nv) + nzh + np.arange(nv)] = k * (nn + nv) + nn + np.arange(nv)
    return perm


def reduced_qp_function(ocp) -> tuple[ca.Function, dict, np.ndarray]:
    """The prepared QP without its exogenous states, for HPIPM: ``(f, layout, exo)``.

    The exogenous states (:func:`exogenous_states`, mask ``exo``) evolve autonomously
    from their part of the initial step, ``de_{k+1} = A_ee de_k + b_e``, so their effect
    on the other states (``b``), the cost's linear terms (``q``, ``r``, terminal ``q``) and
    the path rows' bounds (``lg``, ``ug``) is known once the initial state is: the QP in
    the remaining states alone has the same minimizer (the dropped terms are constant).
    ``f(qp_data, dx0) -> (reduced_data, de)``: the reduced QP in HPIPM's per-stage layout
    ``layout`` (the fields of :attr:`.ocp.ShootingOCP.layout` but ``cost``, offsets per
    stage, the terminal ``Q``, ``q`` after the stages) and the exogenous trajectory
    ``de = [de_0, ..., de_N]``.
    """
    N, nzh, nv, ng, L = ocp.N, ocp.nzh, ocp.nv, ocp.ng, ocp.L
    exo = exogenous_states(ocp)
    ie, inn = np.flatnonzero(exo).tolist(), np.flatnonzero(~exo).tolist()
    ne, nn = len(ie), len(inn)
    X = ca.SX if nzh <= SCALAR_MAX else ca.MX
    blk = X.sym("blk", L)
    de = X.sym("de", ne)
    A, B, Q, Sm, C = (ocp.stage_field(blk, k) for k in ("A", "B", "Q", "S", "C"))
    b, q, r, lg, ug = (ocp.stage_field(blk, k) for k in ("b", "q", "r", "lg", "ug"))
    Ce = ca.mtimes(C[:, ie], de)
    red = {"A": A[inn, inn], "B": B[inn, :], "b": b[inn] + ca.mtimes(A[inn, ie], de), "Q": Q[inn, inn],
           "S": Sm[:, inn], "R": ocp.stage_field(blk, "R"), "q": q[inn] + ca.mtimes(Q[inn, ie], de),
           "r": r + ca.mtimes(Sm[:, ie], de), "C": C[:, inn], "D": ocp.stage_field(blk, "D"), "lg": lg - Ce,
           "ug": ug - Ce, "lbu": ocp.stage_field(blk, "lbu"), "ubu": ocp.stage_field(blk, "ubu")}
    de1 = ca.mtimes(A[ie, ie], de) + b[ie]
    stage = ca.Function("qp_reduce_stage", [de, blk],
                        [de1, ca.vertcat(*[ca.vec(ca.densify(red[k])) for k in STAGE_FIELDS])])
    sizes = {k: int(red[k].numel()) for k in STAGE_FIELDS}
    Lr = sum(sizes.values())
    data = ca.MX.sym("qp_data", ocp.n_data)
    dx0 = ca.MX.sym("dx0", nzh)
    blocks, QN, qN = _stage_data(ocp, data)
    de0 = dx0[ie]
    DE, RB = stage.mapaccum("qp_reduce", N)(de0, blocks)
    deN = DE[:, N - 1]
    qNr = qN[inn] + ca.mtimes(QN[inn, ie], deN)
    out = ca.vertcat(ca.vec(RB), ca.vec(QN[inn, inn]), qNr)
    f = ca.Function("nmpc_qp_reduce", [data, dx0], [out, ca.vec(ca.horzcat(de0, DE))], ["qp_data", "dx0"],
                    ["reduced_data", "de"])
    off, o = {}, 0
    for k in STAGE_FIELDS:
        off[k] = o
        o += sizes[k]
    layout = {k: np.array([j * Lr + off[k] for j in range(N)]) for k in STAGE_FIELDS}
    layout["Q"] = np.append(layout["Q"], N * Lr)
    layout["q"] = np.append(layout["q"], N * Lr + nn * nn)
    return f, layout, exo
