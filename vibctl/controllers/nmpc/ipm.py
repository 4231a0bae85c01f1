"""A primal-dual interior-point method for the prepared QP by Riccati recursions: one compiled function.

The QP of a sample (:class:`~.ocp.ShootingOCP`'s data: stage blocks ``A, B, b, Q, S, R,
q, r, C, D, lg, ug, lbu, ubu`` and the terminal ``Q, q``) is solved by Mehrotra's
predictor-corrector interior-point method with the structure-exploiting linear algebra of
HPIPM: the Newton system of each iteration is the KKT system of an unconstrained LQ problem
(the inequality rows enter its stage Hessians as ``G' diag(lambda / t) G``), solved by one
backward Riccati factorization and two backward-forward solves (predictor and corrector)
over the horizon.  The QP is first reduced by its exogenous states
(:func:`~.qp.reduced_qp_function`: the disturbance-line oscillators, propagated outside).

Every iteration, the loop and its stopping test are CasADi expressions of one function
(:func:`ipm_feedback_function`): an iteration after convergence is skipped by a conditional
call, so a sample costs the iterations it needs and at most ``iter_max``.  The Python
design calls the compiled function and the C export generates the same code, so the two
make the same decisions and agree to rounding.

Each stage's inequality rows, in this order, as ``G w <= h`` with ``w = [x; v]``: the path
rows with a finite upper bound, those with a finite lower bound (negated), the inputs' upper
bounds, the stage controls' lower bounds (negated; slacks have no upper bound).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.controllers.nmpc.qp import STAGE_FIELDS, reduced_qp_function, reduced_step_gather

__all__ = ["IPM_ITER_MAX", "IPM_MU0", "IPM_TOL", "ipm_feedback_function"]

IPM_ITER_MAX = 30  # iterations of the interior point at most (a sample's time bound)
IPM_TOL = 1e-8  # on each scaled KKT residual: stationarity, dynamics, rows, mean complementarity
IPM_MU0 = 1e3  # complementarity of the start (the soft rows' multipliers are of the order of their
# L1 weight, 1e3): measured on the QPs the fast path failed on (field tail-out), 8 iterations median
# against 10.5 from unit multipliers
_DIVERGED = 1e6  # the iteration stops once the complementarity exceeds mu0 times this (infeasible)
_STALL = 1e-2  # stop at the complementarity's tol times this with the rest within _STALL_KKT
_STALL_KKT = 1e-6  # (the solvers' acceptance of a plan: residual below 1e-6 of its size)
_STEP_TO_BOUNDARY = 0.995  # fraction of the step to the boundary of t > 0, lambda > 0 taken


def _reduced_fields(ocp, exo, layout):
    """``field(rb, name)``: a field of a reduced stage block (column of the reduced QP data, at the
    offsets of :func:`~.qp.reduced_qp_function`'s ``layout``) as a matrix, the dynamics and row
    Jacobians on their structural sparsity (exact); and the block's length."""
    inn = np.flatnonzero(~exo).tolist()
    nn, nv, ng = len(inn), ocp.nv, ocp.ng
    shapes = {"A": (nn, nn), "B": (nn, nv), "b": (nn, 1), "Q": (nn, nn), "S": (nv, nn), "R": (nv, nv),
              "q": (nn, 1), "r": (nv, 1), "C": (ng, nn), "D": (ng, nv), "lg": (ng, 1), "ug": (ng, 1),
              "lbu": (nv, 1), "ubu": (nv, 1)}
    sp = {}
    for k, rows, cols in (("A", inn, inn), ("B", inn, None), ("C", None, inn), ("D", None, None)):
        Mk = ca.DM(ocp.stage_sparsity[k], 1.0)
        Mk = Mk[rows, :] if rows is not None else Mk
        sp[k] = (Mk[:, cols] if cols is not None else Mk).sparsity()
    off = {k: int(layout[k][0]) for k in STAGE_FIELDS}  # within the first stage's block
    Lr = int(layout["A"][1] - layout["A"][0])  # the stage blocks' stride (horizon >= 2)

    def field(rb, name):
        r, c = shapes[name]
        M = ca.reshape(rb[off[name]:off[name] + r * c], r, c)
        return ca.project(M, sp[name]) if name in sp else M

    return field, nn, Lr


def ipm_feedback_function(ocp, iter_max: int = IPM_ITER_MAX, tol: float = IPM_TOL, mu0: float = IPM_MU0) -> ca.Function:
    """``(qp_data, zh0) -> [u0, residual, iterations, complementarity, w_new]``: the prepared QP
    solved by the Riccati-based interior point of this module.

    ``u0`` is the first input in SI units, ``residual`` the largest scaled KKT residual at the
    returned point (stationarity, dynamics, rows with their slacks, mean complementarity: the
    point is a solution to ``tol`` where it is <= ``tol``; the iteration also stops where the
    complementarity is below 1e-2 ``tol`` and the rest below 1e-6, rounding's floor, and where
    it exceeds 1e6 ``mu0``, the divergence of an infeasible QP), ``iterations`` the iterations taken
    and ``w_new`` the new plan (the linearization point plus the step, layout of ``w``): the
    layout of :func:`~.qp.conic_feedback`'s output with the iterations and the complementarity
    in place of its dual residual and cost.

    Built once per transcription and settings (cached on ``ocp.conic_cache``).

    Parameters
    ----------
    ocp : the :class:`~.ocp.ShootingOCP` whose QP data the function reads.
    iter_max : iterations at most, in [1, 200].
    tol : stopping tolerance on every scaled KKT residual, in (0, 1e-2].
    """
    if not (isinstance(iter_max, (int, np.integer)) and 1 <= iter_max <= 200):
        raise ParameterError(f"iter_max={iter_max!r} out of range; valid integer [1, 200]")
    if not (isinstance(tol, (int, float, np.floating)) and 0 < tol <= 1e-2):
        raise ParameterError(f"tol={tol!r} out of range; valid (0, 1e-2]")
    if not (isinstance(mu0, (int, float, np.floating)) and 0 < mu0 < np.inf):
        raise ParameterError(f"mu0={mu0!r} out of range; valid (0, inf)")
    key = ("ipm", int(iter_max), float(tol), float(mu0))
    if key in ocp.conic_cache:
        return ocp.conic_cache[key]
    N, nzh, nv, nu = ocp.N, ocp.nzh, ocp.nv, ocp.pm.nu
    f_red, layout, exo = reduced_qp_function(ocp)
    fld, nn, Lr = _reduced_fields(ocp, exo, layout)
    inn = np.flatnonzero(~exo)
    up = np.flatnonzero(np.isfinite(ocp.g_ub)).tolist()
    lo = np.flatnonzero(np.isfinite(ocp.g_lb)).tolist()
    m = len(up) + len(lo) + nu + nv  # inequality rows per stage
    X = ca.SX

    # -- stage functions (scalar code on the structural sparsity) -------------------------------
    rb = X.sym("rb", Lr)
    x, v, x1 = X.sym("x", nn), X.sym("v", nv), X.sym("x1", nn)
    t, lam, sig = X.sym("t", m), X.sym("lam", m), X.sym("sig", m)
    A, B, b, Q, Sm, R, q, r, C, D = (fld(rb, k) for k in ("A", "B", "b", "Q", "S", "R", "q", "r", "C", "D"))
    lg, ug, lbu, ubu = (fld(rb, k) for k in ("lg", "ug", "lbu", "ubu"))
    Iu = ca.DM.eye(nv)[:nu, :]
    Gx = ca.vertcat(C[up, :], -C[lo, :], X(nu, nn), X(nv, nn))
    Gv = ca.vertcat(D[up, :], -D[lo, :], Iu, -ca.DM.eye(nv))
    h = ca.vertcat(ug[up], -lg[lo], ubu[:nu], -lbu)
    Gw = ca.mtimes(Gx, x) + ca.mtimes(Gv, v)
    # residuals of the iterate: rows with their slacks, the Lagrangian's gradient, the dynamics
    rp = Gw + t - h
    gx = ca.mtimes(Q, x) + ca.mtimes(Sm.T, v) + q + ca.mtimes(Gx.T, lam)
    gv = ca.mtimes(Sm, x) + ca.mtimes(R, v) + r + ca.mtimes(Gv.T, lam)
    e = ca.mtimes(A, x) + ca.mtimes(B, v) + b - x1
    f_eval = ca.Function("ipm_eval", [rb, x, v, t, lam, x1], [rp, gx, gv, e])
    f_init = ca.Function("ipm_init", [x, rb, v], [ca.mtimes(A, x) + ca.mtimes(B, v) + b, h - Gw])
    # Riccati factorization of the Newton system: stage Hessian plus G' diag(sig) G
    sp_P = ca.Sparsity.lower(nn)
    P, es = X.sym("P", sp_P), X.sym("e", nn)  # the cost-to-go Hessian by its lower triangle
    Ps = ca.tril2symm(P)
    Qt = Q + ca.mtimes(Gx.T, ca.mtimes(ca.diag(sig), Gx))
    St = Sm + ca.mtimes(Gv.T, ca.mtimes(ca.diag(sig), Gx))
    Rt = R + ca.mtimes(Gv.T, ca.mtimes(ca.diag(sig), Gv))
    PB = ca.mtimes(Ps, B)
    Rh = Rt + ca.mtimes(B.T, PB)
    Sh = St + ca.mtimes(PB.T, A)
    sol = ca.solve(Rh, ca.horzcat(Sh, ca.DM.eye(nv)))
    K, Rinv = -sol[:, :nn], sol[:, nn:]
    # only the lower triangle of the new cost-to-go is formed (the scalar code drops the rest)
    Pn = ca.project(ca.tril(Qt + ca.mtimes(A.T, ca.mtimes(Ps, A)) + ca.mtimes(Sh.T, K)), sp_P)
    f_factor = ca.Function("ipm_factor", [P, rb, sig, es], [Pn, ca.vec(K), ca.vec(Rinv), ca.mtimes(Ps, es)])
    # a backward solve for the right-hand side (gtx, gtv); the forward pass from dx_0 = 0
    p, Kv, Rv, Pe = X.sym("p", nn), X.sym("K", nn * nv), X.sym("Rinv", nv * nv), X.sym("Pe", nn)
    gtx, gtv = X.sym("gtx", nn), X.sym("gtv", nv)
    Km, Rm = ca.reshape(Kv, nv, nn), ca.reshape(Rv, nv, nv)
    s = Pe + p
    rh = gtv + ca.mtimes(B.T, s)
    f_solve = ca.Function("ipm_solve", [p, rb, Kv, Rv, Pe, gtx, gtv],
                          [gtx + ca.mtimes(A.T, s) + ca.mtimes(Km.T, rh), -ca.mtimes(Rm, rh)])
    dx, kk = X.sym("dx", nn), X.sym("kk", nv)
    dv = ca.mtimes(Km, dx) + kk
    f_fwd = ca.Function("ipm_fwd", [dx, rb, Kv, kk, es], [ca.mtimes(A, dx) + ca.mtimes(B, dv) + es, dv])
    # the Newton system's right-hand side for a complementarity target rc, and the row step
    rc, rps, gxs, gvs = X.sym("rc", m), X.sym("rp", m), X.sym("gx", nn), X.sym("gv", nv)
    corr = (lam * rps - rc) / t
    f_rhs = ca.Function("ipm_rhs", [rb, t, lam, rps, rc, gxs, gvs],
                        [gxs + ca.mtimes(Gx.T, corr), gvs + ca.mtimes(Gv.T, corr)])
    dvv = X.sym("dv", nv)
    dt = -rps - ca.mtimes(Gx, dx) - ca.mtimes(Gv, dvv)
    f_rows = ca.Function("ipm_rows", [rb, t, lam, rps, rc, dx, dvv], [dt, (-rc - lam * dt) / t])
    # the adjoint of the dynamics at the iterate: stationarity in v given stationarity in x
    pi = X.sym("pi", nn)
    f_adj = ca.Function("ipm_adj", [pi, rb, gxs, gvs], [gxs + ca.mtimes(A.T, pi), gvs + ca.mtimes(B.T, pi)])

    # -- the iteration on the whole horizon (MX: loops over the stages) -------------------------
    rev = list(range(N - 1, -1, -1))
    M = ca.MX
    RB = M.sym("RB", Lr, N)
    RBr = M.sym("RBr", Lr, N)  # the stages in reverse order, for the backward passes (copied once)
    QN, qN = M.sym("QN", nn, nn), M.sym("qN", nn)
    nZ = nn * (N + 1) + nv * N + 2 * m * N

    def unpack(Z):
        o = 0
        Xs = ca.reshape(Z[o:o + nn * (N + 1)], nn, N + 1)
        o += nn * (N + 1)
        Vs = ca.reshape(Z[o:o + nv * N], nv, N)
        o += nv * N
        Ts = ca.reshape(Z[o:o + m * N], m, N)
        o += m * N
        return Xs, Vs, Ts, ca.reshape(Z[o:o + m * N], m, N)

    def pack(Xs, Vs, Ts, Ls):
        return ca.vertcat(ca.vec(Xs), ca.vec(Vs), ca.vec(Ts), ca.vec(Ls))

    ev = f_eval.map(N)
    adj_N = f_adj.mapaccum("ipm_adj_N", N)
    Z = M.sym("Z", nZ)
    Xs, Vs, Ts, Ls = unpack(Z)
    rP, gX, gV, E = ev(RB, Xs[:, :N], Vs, Ts, Ls, Xs[:, 1:])
    _, rV = adj_N(ca.mtimes(QN, Xs[:, N]) + qN, RBr, gX[:, rev], gV[:, rev])
    mu = ca.sum1(ca.sum2(Ts * Ls)) / (m * N)
    kkt = ca.mmax(ca.vertcat(ca.vec(ca.fabs(rV)), ca.vec(ca.fabs(rP)), ca.vec(ca.fabs(E))))
    res = ca.fmax(kkt, mu)
    # the stopping test's value: the KKT residual, or tol where the complementarity is 100x past tol
    # and the rest within 1e-6 (_STALL_KKT): rounding alone held the stationarity at 4e-8 on QPs measured (the
    # soft rows' 1e3 weights in its terms), where more iterations only drove t or lambda to zero
    res_stop = ca.if_else(ca.logic_and(mu <= _STALL * tol, kkt <= _STALL_KKT), ca.fmin(res, tol), res)
    ev_out = ca.vertcat(ca.vec(rP), ca.vec(gX), ca.vec(gV), ca.vec(E), mu)
    f_res = ca.Function("ipm_residual", [Z, RB, RBr, QN, qN], [ev_out, res_stop, res])
    nE = int(ev_out.numel())
    Ev = M.sym("ev", nE)  # the iterate's residual evaluation, carried from the iteration before
    o = 0
    rP = ca.reshape(Ev[o:o + m * N], m, N)
    o += m * N
    gX = ca.reshape(Ev[o:o + nn * N], nn, N)
    o += nn * N
    gV = ca.reshape(Ev[o:o + nv * N], nv, N)
    o += nv * N
    E = ca.reshape(Ev[o:o + nn * N], nn, N)
    mu = Ev[nE - 1]
    Sig = Ls / Ts
    # the factorization in reverse stage order (as the backward solves read it)
    _, Kr, Rr, Per = f_factor.mapaccum("ipm_factor_N", N)(ca.project(ca.tril(QN), sp_P), RBr, Sig[:, rev], E[:, rev])
    Ks = Kr[:, rev]
    pN = ca.mtimes(QN, Xs[:, N]) + qN
    solve_N, fwd_N = f_solve.mapaccum("ipm_solve_N", N), f_fwd.mapaccum("ipm_fwd_N", N)
    rhs_N, rows_N = f_rhs.map(N), f_rows.map(N)

    def newton(Rc):
        Gtx, Gtv = rhs_N(RB, Ts, Ls, rP, Rc, gX, gV)
        _, kks = solve_N(pN, RBr, Kr, Rr, Per, Gtx[:, rev], Gtv[:, rev])
        dX1, dVs = fwd_N(M.zeros(nn), RB, Ks, kks[:, rev], E)
        dXs = ca.horzcat(M.zeros(nn), dX1)
        dTs, dLs = rows_N(RB, Ts, Ls, rP, Rc, dXs[:, :N], dVs)
        return dXs, dVs, dTs, dLs

    def max_step(Vals, dVals):
        return ca.fmin(1.0, ca.mmin(ca.if_else(dVals < 0, -Vals / dVals, np.inf)))

    # predictor (affine scaling), Mehrotra's centring, corrector
    dXa, dVa, dTa, dLa = newton(Ts * Ls)
    mu_a = ca.sum1(ca.sum2((Ts + max_step(Ts, dTa) * dTa) * (Ls + max_step(Ls, dLa) * dLa))) / (m * N)
    sigma = ca.fmin(1.0, (mu_a / mu) ** 3)
    dXs, dVs, dTs, dLs = newton(Ts * Ls + dTa * dLa - sigma * mu)
    # separate primal and dual step lengths (one for both stalled on some of the measured QPs: a
    # multiplier at its boundary held the primal step near zero)
    alpha_p = _STEP_TO_BOUNDARY * max_step(Ts, dTs)
    alpha_d = _STEP_TO_BOUNDARY * max_step(Ls, dLs)
    Zn = pack(Xs + alpha_p * dXs, Vs + alpha_p * dVs, Ts + alpha_p * dTs, Ls + alpha_d * dLs)
    ev_n, res_n, _ = f_res(Zn, RB, RBr, QN, qN)
    f_step = ca.Function("ipm_iteration", [Z, Ev, RB, RBr, QN, qN], [Zn, ev_n, res_n])
    Zs, Es, rs = M.sym("Z", nZ), M.sym("ev", nE), M.sym("res")
    f_skip = ca.Function("ipm_converged", [Zs, Es, RB, RBr, QN, qN, rs], [Zs, Es, rs])
    f_take = ca.Function("ipm_take", [Zs, Es, RB, RBr, QN, qN, rs], f_step(Zs, Es, RB, RBr, QN, qN))
    f_branch = ca.Function.if_else("ipm_branch", f_skip, f_take)

    # -- the whole solve ------------------------------------------------------------------------
    data = M.sym("qp_data", ocp.n_data)
    zh0 = M.sym("zh0", nzh)
    Wb = data[ocp.off_w:ocp.off_w + ocp.n_w]
    dz0 = zh0 - Wb[:nzh]
    red, de = f_red(data, dz0)
    RBd = ca.reshape(red[:N * Lr], Lr, N)
    QNd = ca.reshape(red[N * Lr:N * Lr + nn * nn], nn, nn)
    qNd = red[N * Lr + nn * nn:N * Lr + nn * nn + nn]
    # start: the linearization point's inputs (dv = 0), the states by the dynamics, the rows' slacks
    # at their distance to the bounds but at least 1, every pair centred on mu0 (t lambda = mu0)
    x0 = dz0[inn.tolist()]
    V0 = M.zeros(nv, N)
    X1, H0 = f_init.mapaccum("ipm_init_N", N)(x0, RBd, V0)
    X0 = ca.horzcat(x0, X1)
    T0 = ca.fmax(H0, 1.0)
    L0 = mu0 / T0
    Zk = pack(X0, V0, T0, L0)
    RBdr = RBd[:, rev]
    Ek, res, _ = f_res(Zk, RBd, RBdr, QNd, qNd)
    n_it = M(0)
    for _ in range(iter_max):
        # converged, or diverged: the complementarity grown past 1e6 mu0 (multipliers without bound,
        # the sign of an infeasible QP; measured: 1e28 two iterations later), so stop early
        done = ca.logic_or(res <= tol, Ek[nE - 1] > _DIVERGED * mu0)
        Zk, Ek, res = f_branch(done, Zk, Ek, RBd, RBdr, QNd, qNd, res)
        n_it = n_it + (1 - done)
    Xs, Vs, _, _ = unpack(Zk)
    mu = Ek[nE - 1]
    res = f_res(Zk, RBd, RBdr, QNd, qNd)[2]  # the KKT residual itself at the returned point
    # the whole step: [x_0, v_0, ..., x_N] of the reduced QP, then the exogenous states' trajectory
    cat = ca.vertcat(ca.vec(ca.vertcat(Xs[:, :N], Vs)), Xs[:, N], de)
    Wn = Wb + cat[reduced_step_gather(ocp, exo).tolist()]
    u0 = ca.DM(ocp.Du) * Wn[nzh:nzh + nu]
    fn = ca.Function("nmpc_ipm_qp", [data, zh0], [ca.vertcat(u0, res, n_it, mu, Wn)], ["qp_data", "zh0"], ["out"])
    ocp.conic_cache[key] = fn
    return fn
