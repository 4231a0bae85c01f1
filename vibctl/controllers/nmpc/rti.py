"""The real-time iteration (RTI): one SQP iteration per sample on a :class:`~.ocp.ShootingOCP`.

:class:`RTISolver` holds the mutable state of one controller's iteration on a shared,
immutable transcription: the current plan (warm start, shifted by one sample), the
guessed active set, the QP data buffer and the native callables.  ``prepare``
linearizes at the shifted plan (one compiled call: QP data and the Riccati
factorization of the guessed active set), ``feedback`` maps the measured state to the
first input (the compiled fast path, else a QP back-end of :mod:`.qp`), ``accept``
makes the solution the plan and guesses the next active set, ``hold`` keeps the old
plan after a failure.
"""
from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from vibctl.native.calls import HPIPM_MODES, HpipmQP, NativeFunction
from vibctl.plant.params import ParameterError
from vibctl.controllers.nmpc.ocp import ShootingOCP
from vibctl.controllers.nmpc.ipm import IPM_MU0, ipm_feedback_function
from vibctl.controllers.nmpc.qp import (NOISY_PLUGINS, QP_SOLVERS, condensed_feedback, conic_feedback, exogenous_states, quiet_stdout,
                 reduced_qp_function, reduced_step_gather)
from vibctl.native.calls import ctypes_library

__all__ = ["RTISolver", "SLACK_ACTIVE", "NO_QP", "CONDENSED_QP", "IPM_QP", "qp_output_solved"]

NO_QP = "none"  # qp_solver: no QP solver behind the fast path (bounded time; a sample it fails is a failure)
CONDENSED_QP = "condensed"  # qp_solver: the QP condensed onto the stage controls, qrqp (qp.condensed_feedback)
IPM_QP = "ipm"  # qp_solver: the Riccati-based interior point compiled in one function (ipm.ipm_feedback_function)

_sum = np.add.reduce  # ndarray.sum's reduction without its Python wrapper (the same sum, bit for bit)
_max = np.maximum.reduce
_add = np.add

SLACK_ACTIVE = 1e-6  # a plan's slack above this (units of its dimensionless row) guesses the soft row
# active; an interior-point solution leaves inactive rows' slacks at about the QP tolerance


def qp_output_solved(out: np.ndarray, nu: int) -> bool:
    """Whether a QP solver's output ``[u0 (nu), violation, two figures, w]`` (:func:`~.qp.conic_feedback`,
    :func:`~.qp.condensed_feedback`, :func:`~.ipm.ipm_feedback_function`) is a solution: finite, its
    violation (KKT residual) below 1e-6 of the plan's size (at least 1)."""
    return bool(np.isfinite(out).all()) and out[nu] < 1e-6 * max(1.0, np.abs(out[nu + 3:]).max())


class RTISolver:
    """Mutable real-time-iteration state of one controller on a (shared, immutable) :class:`ShootingOCP`.

    ``prepare(w, theta)`` linearizes at the shifted plan and loads the QP;
    ``feedback(zh0)`` solves it for the measured state and returns the first input;
    ``accept()`` makes the QP solution the new plan.

    Parameters
    ----------
    ocp : the transcription.
    qp_solver : ``"hpipm"`` (HPIPM called directly, the default) or a CasADi QP plugin
        (``"casadi-hpipm"``, ``"qrqp"``, ``"osqp"``, ``"daqp"``, ``"fatrop"``, ``"qpoases"``), or
        ``"none"`` or None (:data:`NO_QP`): the fast path and its corrections only, so a sample costs at most
        ``max_corrections + 1`` fast feedbacks and ``max_corrections`` Riccati sweeps; where they do
        not prove the guess right, ``feedback`` fails (the controller applies its fallback, the
        shifted previous plan).  Needs ``fast_path=True``.  Or ``"condensed"``
        (:data:`CONDENSED_QP`): behind the fast path, the loaded QP condensed onto the stage
        controls and solved by CasADi's active-set ``qrqp``, warm-started from the fast path's
        last guess (:func:`~.qp.condensed_feedback`, compiled; the algorithm the C export
        generates), then cold; where both fail (a failed solve's output is not finite), the
        interior point of ``"ipm"`` on the same QP (``iter_max`` clipped to [1, 200]).  Needs
        ``fast_path=True``.  Or ``"ipm"`` (:data:`IPM_QP`): the
        Riccati-based primal-dual interior point of :mod:`.ipm` (Mehrotra's predictor-corrector,
        HPIPM's algorithm), every iteration and its stopping test in one compiled function, at
        most ``iter_max`` iterations to ``tol``; the C export generates the same code.
    hpipm_mode, iter_max, tol, hpipm_mu0 : HPIPM settings (direct interface; ``hpipm_mu0`` the
        initial barrier parameter, None: the mode's default).  HPIPM solves the QP without
        its exogenous states (:func:`~.qp.reduced_qp_function`) where there are any.
        ``iter_max``, ``tol`` and ``hpipm_mu0`` (None: :data:`~.ipm.IPM_MU0`) are also the
        interior point's (``"ipm"``).
    max_corrections : active-set corrections of the fast path before the QP solver, in [0, 20]:
        where the guess fails only on input bounds, rate bounds or soft rows (no hard
        path row violated), the guess is corrected (primal-dual active-set step: the
        inputs the trial solution puts on a bound are fixed there, fixed inputs whose
        multiplier has the wrong sign are released, each slack is put on the soft row
        that the trial violates, or back to zero) and the Riccati sweep repeated on the
        loaded QP.
        A passed KKT check is the QP's solution, whatever the number of corrections.
    qp_options : options of a CasADi QP plugin.
    """

    def __init__(self, ocp: ShootingOCP, qp_solver: str = "hpipm", hpipm_mode: str = "speed",
                 iter_max: int = 30, tol: float = 1e-8, qp_options: dict | None = None, fast_path: bool = True,
                 max_corrections: int = 0, hpipm_mu0: float | None = None):
        qp_solver = NO_QP if qp_solver is None else qp_solver  # (a settings string's "none" reads as None)
        valid = ("hpipm", "casadi-hpipm") + tuple(s for s in QP_SOLVERS if s != "hpipm") + (NO_QP, CONDENSED_QP,
                                                                                             IPM_QP)
        if qp_solver not in valid:
            raise ParameterError(f"qp_solver={qp_solver!r}; valid: {', '.join(valid)}")
        if qp_solver in (NO_QP, CONDENSED_QP) and not fast_path:
            raise ParameterError(f"qp_solver={qp_solver!r} needs fast_path=True (it runs behind the fast path)")
        if hpipm_mode not in HPIPM_MODES:
            raise ParameterError(f"hpipm_mode={hpipm_mode!r}; valid: {', '.join(HPIPM_MODES)}")
        if not (isinstance(max_corrections, (int, np.integer)) and 0 <= max_corrections <= 20):
            raise ParameterError(f"max_corrections={max_corrections!r} out of range; valid integer [0, 20]")
        if not (isinstance(iter_max, (int, np.integer)) and 0 <= iter_max <= 1000):
            raise ParameterError(f"iter_max={iter_max!r} out of range; valid integer [0, 1000]")
        if hpipm_mu0 is not None and not (isinstance(hpipm_mu0, (int, float, np.floating)) and math.isfinite(hpipm_mu0)
                                          and hpipm_mu0 > 0):
            raise ParameterError(f"hpipm_mu0={hpipm_mu0!r} out of range; valid None or (0, inf)")
        self.ocp = ocp
        self.qp_solver = qp_solver
        self.prep = NativeFunction(ocp.prep, ocp.libs.get("prep"))
        self._prep_tested = self.prep.native  # its library tests the data's finiteness (see prepare)
        self.shift = NativeFunction(ocp.shift, ocp.libs.get("shift"))
        self.equilibrium = NativeFunction(ocp.equilibrium, ocp.libs.get("equilibrium"))
        self.rollout = NativeFunction(ocp.rollout, ocp.libs.get("rollout"))
        self.data = d = self.prep.outputs[0]
        o = ocp.off_w
        self.wbar = d[o:o + ocp.n_w]  # view: the linearization point of the loaded QP
        self.w = np.zeros(ocp.n_w)  # the current plan (the preparation reads it in place)
        self.prep.set_input(0, self.w)
        nzh, nu = ocp.nzh, ocp.pm.nu
        self._iu = slice(nzh, nzh + nu)
        self.fast = NativeFunction(ocp.fast_feedback, ocp.libs.get("fast_feedback"))
        self.fast.set_input(0, d)
        self._fast_out = self.fast.outputs[0]
        o = nu + 3  # fast feedback output: [u_0, violation, dual violation, hard-row violation, dw, next guess]
        ns = ocp.nv - nu
        self._fast_dw = self._fast_out[o:o + ocp.n_w]
        self._fast_next = self._fast_out[o + ocp.n_w:]
        # guessed active set of the plan, per stage [bound (nu), rate (nu), slack (ns), hard row (hard_fix)],
        # -1 lower / +1 upper / 0
        self.act = np.zeros(ocp.N * ocp.n_act)
        self.fast.set_input(2, self.act)
        self._act_1, self._act_2 = np.zeros_like(self.act), np.zeros_like(self.act)
        na = ocp.n_act  # the guess shifted by one stage: views (feedback)
        self._shift_views = (self.act[:-na], self.act[na:])
        self.prep.set_input(3, self.act)
        # active-set corrections: a new Riccati sweep on the loaded QP for a corrected guess
        self.ric = NativeFunction(ocp.riccati, ocp.libs.get("riccati"))
        self.ric.set_input(0, d)
        self.ric.set_input(1, self.act)
        self._ric_view = d[ocp.off_ric:ocp.off_ric + ocp.N * ocp.L_ric]
        # one view from the linearization point to the end of the Riccati blocks (the cost between them)
        self._check_view = (d[ocp.off_w:ocp.off_ric + ocp.N * ocp.L_ric] if ocp.off_w + ocp.n_w <= ocp.off_ric
                            else None)
        self.ric.set_output(0, self._ric_view)
        self.max_corrections = int(max_corrections)
        self.S = np.zeros(nzh * nzh)  # terminal weight (column-major), see set_terminal
        self.prep.set_input(4, self.S)
        Wst = self.w[:ocp.N * ocp.nw].reshape(ocp.N, ocp.nw)
        self._U = Wst[:, nzh:nzh + nu]  # views of the plan's inputs and previous inputs
        self._Up = Wst[:, ocp.pm.nz:nzh]
        rng = ocp.uub_s - ocp.ulb_s
        atol = 1e-6 * rng
        self._act_lo, self._act_hi = ocp.ulb_s + atol, ocp.uub_s - atol
        self._rate_lo, self._rate_hi = -ocp.du_s + atol, ocp.du_s - atol
        A2 = self.act.reshape(ocp.N, ocp.n_act)
        self._actb, self._actr = A2[:, :nu], A2[:, nu:2 * nu]
        self._acts, self._acth = A2[:, 2 * nu:2 * nu + ns], A2[:, 2 * nu + ns:]
        self._S = Wst[:, nzh + nu:ocp.nw]  # view of the plan's slacks
        if ns:  # soft rows' data (row pairs after the hard rows), for the guess after an interior-point solve
            st = self.data.strides[0]
            nh, ng = ocp.hard.size, ocp.ng
            C = np.lib.stride_tricks.as_strided(self.data[ocp.layout["C"][0]:], (ocp.N, nzh, ng),
                                                (ocp.L * st, ng * st, st), writeable=False)
            D = np.lib.stride_tricks.as_strided(self.data[ocp.layout["D"][0]:], (ocp.N, ocp.nv, ng),
                                                (ocp.L * st, ng * st, st), writeable=False)
            lg = np.lib.stride_tricks.as_strided(self.data[ocp.layout["lg"][0]:], (ocp.N, ng), (ocp.L * st, st),
                                                 writeable=False)
            ug = np.lib.stride_tricks.as_strided(self.data[ocp.layout["ug"][0]:], (ocp.N, ng), (ocp.L * st, st),
                                                 writeable=False)
            self._soft_rows = (C, D, ug, lg, nh + 2 * np.arange(ns), nh + 2 * np.arange(ns) + 1)  # views
        sh = self._U.shape
        self._m1, self._m2, self._dU = np.zeros(sh), np.zeros(sh), np.zeros(sh)
        self.fast_path = bool(fast_path)
        self._dx0 = np.zeros(nzh)
        self._prep_shift = False
        self._lq = False
        self._loaded = False
        self.iterations = 0
        self.n_lq = self.n_qp = self.n_corrections = 0
        self.n_cold = 0  # condensed QP: warm-started solves that failed and were repeated cold
        self._quiet = False
        # the per-sample budget (:mod:`.budget`): set by the controller; ops counts the sample's
        # operations, wall_deadline the perf_counter time of a wall-clock budget, budget_hit where it stopped
        self.budget = None
        self.ops = 0
        self.wall_deadline = None
        self.budget_hit = False
        self.qp_function = None  # the compiled CasADi function behind the fast path ("condensed", "ipm")
        self.qp_backup_function = None  # "condensed": the interior point where qrqp fails warm and cold
        self.n_backup = 0  # condensed QP: samples qrqp failed warm and cold, handed to the interior point
        if qp_solver == "hpipm":
            ns = ocp.nv - nu
            lg_mask = (ocp.g_lb > -np.inf).astype(float)
            ug_mask = (ocp.g_ub < np.inf).astype(float)
            ubu_mask = np.concatenate([np.ones(nu), np.zeros(ns)])
            if _ReducedHpipmQP.applies(ocp):
                self.qp = _ReducedHpipmQP(ocp, self.data, lg_mask, ug_mask, ubu_mask, hpipm_mode, iter_max, tol,
                                          hpipm_mu0)
            else:
                self.qp = HpipmQP(ocp.N, nzh, ocp.nv, ocp.nv, ocp.ng, self.data, ocp.layout, lg_mask, ug_mask,
                                  ubu_mask, mode=hpipm_mode, iter_max=iter_max, tol=tol, mu0=hpipm_mu0)
            self._fb = None
        elif qp_solver == NO_QP:
            self.qp = self._fb = None
        elif qp_solver == CONDENSED_QP:
            self.qp = self._fb = None
            self.qp_function = condensed_feedback(ocp)
            self._cqp = _qp_data_function(ocp, self.qp_function, "condensed", d)
            self._cqp.set_input(2, self.act)
            # where qrqp fails warm and cold (it can cycle on a degenerate QP, and which such QPs it
            # solves is rounding's choice): the interior point on the same QP (the C export's too)
            mu0 = IPM_MU0 if hpipm_mu0 is None else float(hpipm_mu0)
            it = min(max(int(iter_max), 1), 200)
            self.qp_backup_function = ipm_feedback_function(ocp, it, float(tol), mu0)
            self._cqp_ipm = _qp_data_function(ocp, self.qp_backup_function, f"ipm_{it}_{float(tol):g}_{mu0:g}", d)
        elif qp_solver == IPM_QP:
            self.qp = self._fb = None
            mu0 = IPM_MU0 if hpipm_mu0 is None else float(hpipm_mu0)
            self.qp_function = ipm_feedback_function(ocp, int(iter_max), float(tol), mu0)
            self._ipm = _qp_data_function(ocp, self.qp_function, f"ipm_{int(iter_max)}_{float(tol):g}_{mu0:g}", d)
            # one solve of a trivial QP (unit Hessian, unit bounds, no dynamics) touches its code and work
            # arrays here, not at the first sample that needs it (measured: 40-120 us more there)
            for field, n, v in (("Q", nzh, 1.0), ("R", ocp.nv, 1.0)):
                for o in ocp.layout[field]:
                    d[o:o + n * n:n + 1] = v
            for field, n, v in (("lbu", ocp.nv, -1.0), ("ubu", ocp.nv, 1.0), ("lg", ocp.ng, -1.0), ("ug", ocp.ng, 1.0)):
                for o in ocp.layout[field]:
                    d[o:o + n] = v
            self._ipm.run()
            d[:] = 0.0
        else:
            name = "hpipm" if qp_solver == "casadi-hpipm" else qp_solver
            opts = dict(qp_options or {})
            if name == "hpipm":
                opts.setdefault("hpipm", {})["iter_max"] = int(iter_max)
            self.qp = None
            self._quiet = name in NOISY_PLUGINS
            if self._quiet:
                with quiet_stdout():
                    self._fb = conic_feedback(ocp, name, opts)
            else:
                self._fb = conic_feedback(ocp, name, opts)
            self._fb_out = None
        self._nu = nu
        # whether the fast path runs in front of the QP solver (HPIPM's, or a compiled one; a CasADi
        # plugin's solves the QP on its own); a QP object set later (the export check's reference sets
        # one) puts the fast path in front too: ``feedback`` tests ``qp`` beside this flag
        self._fast_first = qp_solver in (NO_QP, CONDENSED_QP, IPM_QP)
        self._fused = None  # the predictor and the first fast trial in one call (bind_prediction)

    def bind_prediction(self, f: ca.Function, lib, theta: np.ndarray, aux: np.ndarray, u_applied: np.ndarray,
                        pending: np.ndarray, zh: np.ndarray) -> None:
        """Run a controller's predictor and the fast feedback's first trial in one native call from now on
        (:meth:`predict_first_trial`): ``f`` and ``lib`` from :meth:`ShootingOCP.predict_feedback`, the
        predictor's buffers (read and written in place: ``zh`` the predicted state, as the fast feedback's
        ``zh0``).  Nothing without a library."""
        if lib is None:
            self._fused = None
            return
        nf = NativeFunction(f, lib)
        for i, buf in enumerate((theta, aux, u_applied, pending, self.data, self.act)):
            nf.set_input(i, buf)
        nf.set_output(0, zh)
        nf.set_output(1, self._fast_out)
        self._fused = nf

    @property
    def fused_ready(self) -> bool:
        """Whether :meth:`predict_first_trial` can stand for the predictor and the first trial of
        :meth:`feedback`: a bound library, and the fast path in front of the QP solver."""
        return self._fused is not None and self.fast_path and (self._fast_first or self.qp is not None)

    def predict_first_trial(self) -> int:
        """The bound predictor and, where theta and the predicted state pass their finiteness test, the
        fast feedback's first trial on the loaded QP (after :meth:`prepare`, with :attr:`fused_ready`).

        Returns 2 where the squares' sum of theta and the predicted state is not finite (nothing else
        done: the caller tests their sums), else the trial's status for ``feedback(zh0, tried=...)``:
        0, or 3 where the call failed."""
        nf = self._fused
        nf.inputs[6][0] = 1.0 if self._prep_shift else 0.0  # the guess moves on with the shifted plan
        rc = nf.run()
        if rc != 2:
            self._prep_shift = False  # (moved in place: from now on the loaded QP's guess)
        return rc

    def set_terminal(self, S: np.ndarray) -> None:
        """Terminal weight of the QPs prepared from now on (scaled, from :meth:`ShootingOCP.lqr`)."""
        self.S[:] = np.asarray(S, float).ravel(order="F")

    def initialize(self, zh0: np.ndarray, v0: np.ndarray, theta: np.ndarray) -> None:
        """Plan that holds ``v0`` from the scaled augmented state ``zh0``."""
        self.w[:] = self.rollout(zh0, v0, theta)
        self.act[:] = 0.0

    def prepare(self, theta: np.ndarray, shift: bool = True) -> bool:
        """Linearize at the (shifted) plan and build the QP; False if the data are not finite."""
        p = self.prep
        if theta is not p.inputs[1]:  # (a controller may bind its parameter buffer, NativeFunction.set_input)
            p.inputs[1][:] = theta
        p.inputs[2][0] = 1.0 if shift else 0.0
        self._prep_shift = bool(shift)
        self._loaded = False
        # a non-finite QP entry reaches the Riccati blocks (every field the solvers read enters them,
        # with symbolic selectors: 0 * nan is nan); one sum over them and the linearization point tests it.
        # First the squares' sum of the view over both: finite, every entry is finite and below 1e154, so
        # is that sum; else the sum itself decides.  The transcription's library sums the squares itself,
        # on the data it has just written (ShootingOCP._prep_source: status 2 where that sum is not
        # finite); without it, one dot product here (``ndarray.dot``: ``@``'s product without the matmul
        # ufunc's dispatch)
        rc = p.run()
        if self._prep_tested:
            return rc == 0 or (rc == 2 and math.isfinite(_sum(self._ric_view) + _sum(self.wbar)))
        if rc != 0:
            return False
        v = self._check_view
        return (v is not None and math.isfinite(v.dot(v))) or math.isfinite(_sum(self._ric_view) + _sum(self.wbar))

    def feedback(self, zh0: np.ndarray, tried: int | None = None) -> tuple[np.ndarray, bool]:
        """Solve the prepared QP for the state ``zh0``: first input (SI units) and success.

        First the compiled fast feedback: forward pass of the Riccati solution for the
        guessed active set and its KKT check; if that fails, the QP solver.  ``tried``: the status of
        the first fast trial where :meth:`predict_first_trial` ran it (its output in place).
        """
        nu = self._nu
        if self.fast_path and (self._fast_first or self.qp is not None):
            f = self.fast
            if zh0 is not f.inputs[1]:  # (a controller may bind its predicted state, NativeFunction.set_input)
                f.inputs[1][:] = zh0
            out = self._fast_out
            a1, a2 = self._act_1, self._act_2  # the guesses one and two corrections back
            if self._prep_shift:  # the preparation factorized the guess shifted by one stage
                head, tail = self._shift_views  # act[:-na], act[na:]: the last stage's guess kept
                head[...] = tail  # (numpy copies overlapping views as if through a temporary)
                self._prep_shift = False  # from now on act is the guess of the loaded QP, stage by stage
            bud = self.budget
            for k in range(self.max_corrections + 1):
                if (f.run() if tried is None or k else tried) != 0:
                    break
                if bud is not None:
                    self.ops += bud.fast
                if out[nu] <= 0.0 and out[nu + 1] <= 0.0:
                    u = out[:nu].copy()
                    if math.isfinite(out[0] if nu == 1 else _sum(u)):
                        self._lq = True
                        self.n_lq += 1
                        return u, True
                    break
                if k == self.max_corrections or out[nu + 2] > 0.0:
                    break  # a hard path row is violated: the guess cannot hold it, the QP solver does
                if self._out_of_budget(bud.ric + bud.fast + bud.qp_reserve if bud is not None else 0):
                    break  # the next correction does not fit in the sample's budget: the QP solver (if it fits)
                if not k:  # the guess one correction back: the one the loaded QP was factorized for
                    a1[...] = self.act  # (unchanged since the first trial; copied only where one follows)
                self.act[:] = self._fast_next  # the corrected guess (computed with the trial)
                if np.array_equal(self.act, a1) or (k and np.array_equal(self.act, a2)):
                    break  # the guess stalls or cycles (e.g. a bound and a rate limit both active): the QP solver
                a2[:] = a1
                a1[:] = self.act
                if self.ric.run() != 0:
                    break
                if bud is not None:
                    self.ops += bud.ric
                self.n_corrections += 1
        self._lq = False
        self.n_qp += 1
        if self.qp_solver == NO_QP:
            return self.plan_input(), False  # not solved within the bound: the caller's fallback
        bud = self.budget
        k_qp = bud.qp_iterations if bud is not None and self.qp_solver == IPM_QP else None
        if k_qp == 0 or self._out_of_budget(0):
            self.budget_hit = True  # no QP solve fits in the sample's budget: the caller's fallback
            return self.plan_input(), False
        if self.qp_solver == CONDENSED_QP:  # warm start from self.act, the fast path's last guess, then cold
            c = self._cqp
            c.inputs[1][:] = zh0
            out = self._fb_out = c.outputs[0]
            for warm in (1.0, 0.0):
                c.inputs[3][0] = warm
                if c.run() != 0:
                    out[:] = np.nan
                ok = qp_output_solved(out, nu)
                if ok:
                    break
                self.n_cold += warm > 0
            if not ok:  # qrqp failed warm and cold: the interior point on the same QP
                self.n_backup += 1
                c = self._cqp_ipm
                c.inputs[1][:] = zh0
                out = self._fb_out = c.outputs[0]
                if c.run() != 0:
                    out[:] = np.nan
                ok = qp_output_solved(out, nu)
            return out[:nu].copy(), ok
        if self.qp_solver == IPM_QP:
            c = self._ipm
            c.inputs[1][:] = zh0
            out = self._fb_out = c.outputs[0]
            if c.run() != 0:
                out[:] = np.nan
            self.iterations = int(out[nu + 1]) if math.isfinite(out[nu + 1]) else 0
            ok = qp_output_solved(out, nu)
            if k_qp is not None and k_qp < bud.qp_iter_max:
                self.ops += bud.qp_base + min(self.iterations, k_qp) * bud.qp_iter
                if self.iterations >= k_qp:  # cut at the budget's k_qp iterations (the C stops there)
                    self.budget_hit = True
                    return self.plan_input(), False
            return out[:nu].copy(), ok
        if self.qp is not None:
            ocp = self.ocp
            if not self._loaded:
                self.qp.load()
                self._loaded = True
            dx0 = self._dx0
            np.subtract(zh0, self.wbar[:ocp.nzh], out=dx0)
            status = self.qp.solve(dx0)
            du = self.qp.u0()
            u = ocp.Du * (self.wbar[self._iu] + du[:nu])
            return u, status == 0 and bool(np.isfinite(u).all())
        if self._quiet:
            with quiet_stdout():
                out = np.asarray(self._fb(self.data, zh0)).ravel()
        else:
            out = np.asarray(self._fb(self.data, zh0)).ravel()
        self._fb_out = out
        u = out[:nu]
        ok = qp_output_solved(out, nu)
        return u, ok

    def _out_of_budget(self, more: int) -> bool:
        """Whether ``more`` operations (the operation budget) or any more time (the wall-clock
        budget) exceed the sample's budget; sets :attr:`budget_hit` where they do."""
        bud = self.budget
        hit = ((bud is not None and bud.limit is not None and self.ops + more > bud.limit)
               or (self.wall_deadline is not None and time.perf_counter() > self.wall_deadline))
        if hit:
            self.budget_hit = True
        return hit

    def accept(self) -> None:
        """The solved QP step becomes the plan; its active input bounds the next guess."""
        if self._lq:
            self.iterations = 0
            _add(self.wbar, self._fast_dw, self.w)
            self.act[...] = self._fast_next  # the guess at the accepted solution (its check passed)
            return
        if self.qp is not None:
            self.iterations = self.qp.iterations
            np.add(self.wbar, self.qp.step(), out=self.w)
        else:
            self.w[:] = self._fb_out[self.ocp.pm.nu + 3:]
        self._set_guess(self._U, self._Up)
        self._soft_guess(self.w - self.wbar)
        self._acth[:] = 0.0

    def _soft_guess(self, dw) -> None:
        """Soft-row part of the guess after an interior-point solve, from its step ``dw``: a slack above
        :data:`SLACK_ACTIVE` is active on the side of its row that holds (the smaller gap to its bound)."""
        if not self._acts.size:
            return
        pos = self._S > SLACK_ACTIVE
        if not pos.any():
            self._acts[:] = 0.0
            return
        ocp = self.ocp
        W = np.asarray(dw[:ocp.N * ocp.nw]).reshape(ocp.N, ocp.nw)
        C, D, ug, lg, iu, il = self._soft_rows
        y = np.einsum("kij,ki->kj", C, W[:, :ocp.nzh]) + np.einsum("kij,ki->kj", D, W[:, ocp.nzh:])
        gap_u = ug[:, iu] - y[:, iu]  # >= 0, 0 where the upper side is active
        gap_l = y[:, il] - lg[:, il]
        self._acts[:] = np.where(pos, np.where(gap_u <= gap_l, 1.0, -1.0), 0.0)

    def _set_guess(self, U, Up) -> None:
        """Input part of the active-set guess from a plan's inputs ``U`` and previous inputs ``Up`` (scaled,
        per stage), after an interior-point solve: the rules of the compiled guess (:func:`.qp._next_guess`)."""
        m1, m2 = self._m1, self._m2
        np.greater_equal(U, self._act_hi, out=m1, casting="unsafe")
        np.less_equal(U, self._act_lo, out=m2, casting="unsafe")
        np.subtract(m1, m2, out=self._actb)
        np.subtract(U, Up, out=self._dU)
        np.greater_equal(self._dU, self._rate_hi, out=m1, casting="unsafe")
        np.less_equal(self._dU, self._rate_lo, out=m2, casting="unsafe")
        np.subtract(m1, m2, out=self._actr)
        # a bound and a rate limit at once: keep the tighter of the two (on the same side, the rate
        # limit where the rate-limited input stays inside the bound), else the bound
        np.multiply(self._actb, self._actr, out=m1)
        if m1.any():
            np.multiply(self._actr, self.ocp.du_s, out=m2)
            m2 += Up  # the rate-limited input
            tight = (m1 > 0) & (np.where(self._actb > 0, self.ocp.uub_s - m2, m2 - self.ocp.ulb_s) > 0)
            self._actb[tight] = 0.0
        self._actr[self._actb != 0] = 0.0

    def slack_active(self, limits: bool = False) -> bool:
        """Whether the plan (after :meth:`accept`) has a slack above :data:`SLACK_ACTIVE`: a soft row is
        violated somewhere on the horizon; with ``limits``, a limit row's (``pm.c_limit``: the drive
        cannot meet its torque or torque-rate limit)."""
        S = self._S[:, self.ocp.limit_slack] if limits else self._S
        if not S.size:
            return False
        m = _max(S, axis=None)  # one reduction; NaN where a slack is NaN, then the entries one by one
        return bool(m > SLACK_ACTIVE) if m == m else bool((S > SLACK_ACTIVE).any())

    def hold(self) -> None:
        """Keep the linearization point (the shifted old plan) as the plan (after a failed QP)."""
        self.w[:] = self.wbar
        self.act[:] = 0.0

    def plan_input(self) -> np.ndarray:
        """First input of the loaded linearization point (the shifted previous plan), SI units."""
        return self.ocp.Du * self.wbar[self._iu]


def _qp_data_function(ocp: ShootingOCP, f, key: str, data: np.ndarray) -> NativeFunction:
    """``f(qp_data, ...)`` compiled once per transcription and ``key`` (``ocp.libs``), its first input
    bound to the QP buffer ``data``."""
    if key not in ocp.libs and ocp.codegen:
        ocp.libs[key] = ctypes_library(f, prefix="nmpc_")
    nf = NativeFunction(f, ocp.libs.get(key))
    nf.set_input(0, data)
    return nf


class _ReducedHpipmQP:
    """HPIPM on the prepared QP without its exogenous states (:func:`.qp.reduced_qp_function`).

    The interface of :class:`~vibctl.native.calls.HpipmQP` used by :class:`RTISolver`
    (``load``, ``solve``, ``u0``, ``step``, ``iterations``) on the full QP's data: a
    solve computes the reduced data for the initial step (one compiled call), loads
    and solves them; the step is the full one, the exogenous states' part from their
    propagation.  Same minimizer as HPIPM on the full QP, fewer states per stage.
    """

    @staticmethod
    def applies(ocp: ShootingOCP) -> bool:
        return bool(exogenous_states(ocp).any())

    def __init__(self, ocp: ShootingOCP, data: np.ndarray, lg_mask, ug_mask, ubu_mask, mode: str, iter_max: int,
                 tol: float, mu0: float | None = None):
        f, layout, exo = reduced_qp_function(ocp)
        self.red = _qp_data_function(ocp, f, "qp_reduce", data)
        N, nv = ocp.N, ocp.nv
        inn, ie = np.flatnonzero(~exo), np.flatnonzero(exo)
        nn, ne = inn.size, ie.size
        self._inn = inn
        self.qp = HpipmQP(N, nn, nv, nv, ocp.ng, self.red.outputs[0], layout, lg_mask, ug_mask, ubu_mask,
                          mode=mode, iter_max=iter_max, tol=tol, mu0=mu0)
        # the full step from [reduced step, exogenous trajectory]: one gather
        self._perm, self._nr = reduced_step_gather(ocp, exo), N * (nn + nv) + nn
        self._cat = np.zeros(self._nr + (N + 1) * ne)
        self.dw = np.zeros(ocp.n_w)
        # one solve of a trivial QP (unit Hessian, no dynamics, zero initial state) touches HPIPM's code and
        # workspace once here, not at the first sample that needs it (measured: 0.2-0.4 ms more there)
        buf = self.qp.data
        for field, n in (("Q", nn), ("R", nv)):
            for o in layout[field]:
                buf[o:o + n * n:n + 1] = 1.0
        self.qp.load()
        self.qp.solve(np.zeros(nn))
        buf[:] = 0.0

    def load(self) -> None:
        """Nothing to do: the reduced data depend on the initial step, :meth:`solve` builds them."""

    def solve(self, dx0: np.ndarray) -> int:
        """Reduce for the initial step ``dx0`` (full augmented state) and solve; HPIPM status (0: success)."""
        red = self.red
        red.inputs[1][:] = dx0
        if red.run() != 0:
            return -1
        self.qp.load()
        return self.qp.solve(dx0[self._inn])

    def u0(self) -> np.ndarray:
        return self.qp.u0()

    def step(self) -> np.ndarray:
        """The whole primal step of the full QP (layout of ``w``)."""
        self._cat[:self._nr] = self.qp.step()
        self._cat[self._nr:] = self.red.outputs[1]
        np.take(self._cat, self._perm, out=self.dw)
        return self.dw

    @property
    def iterations(self) -> int:
        return self.qp.iterations
