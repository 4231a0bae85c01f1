"""The per-sample loop the NMPC designs share (:class:`NMPCBase`; the designs: :mod:`.drive`, :mod:`.tension`).

The controller interface (:mod:`vibctl.loop.contracts`) around the solvers: at
``reset`` the prediction model (the design's ``_prediction_model``), its transcription
(cached per process, native code on disk) and the LQR terminal weight and fallback gain
at the run's trim, those of the other strip configurations as they are met; every
sample the parameter vector from the observation (measured state, schedule,
disturbance estimate through the :class:`~.observer.LineObserver`), the real-time
iteration with the preparation split off after the input is out, the fallbacks
(shifted plan, LQR law, previous input) and the clipping to the input bounds; the
step-time and solver statistics (``stats()``) and the open-loop OCP solve for
analysis (``solve_ocp``).
"""
from __future__ import annotations

import math
import time

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.plant.trim import TrimError
from vibctl.native.calls import NativeFunction
from vibctl.controllers.nmpc.description import NMPCExportDescription
from vibctl.controllers.nmpc.observer import LineObserver
from vibctl.controllers.nmpc.ocp import OCPSolution, ShootingOCP
from vibctl.controllers.nmpc.prediction import PredictionModel
from vibctl.controllers.nmpc.rti import IPM_QP, RTISolver
from vibctl.controllers.nmpc.budget import sample_budget
from vibctl.controllers import design_cache
from vibctl.controllers.lqr import LQRController, flag_indices
from vibctl.controllers.nmpc.settings import (SETTINGS_GROUPS, OCPSettings, QPSettings, RuntimeSettings,
                                              settings_group)

__all__ = ["NMPCBase"]


_OCP_CACHE: dict = {}  # in-process cache of transcriptions (their native libraries are cached on disk)


def _flat_keywords(cls_name: str, flat: dict) -> None:
    """Raise the TypeError of keywords given flat that are now fields of a settings group (or unknown)."""
    unknown = [k for k in flat if settings_group(k) is None]
    if unknown:
        raise TypeError(f"{cls_name}.__init__() got an unexpected keyword argument {unknown[0]!r}")
    by_group = {g: [k for k in flat if settings_group(k) == g] for g in SETTINGS_GROUPS}
    by_group = {g: ks for g, ks in by_group.items() if ks}
    names = ", ".join(f"{k} is now {SETTINGS_GROUPS[g].__name__}({k}=...)" for g, ks in by_group.items() for k in ks)
    how = ", ".join(f"{g}={SETTINGS_GROUPS[g].__name__}({', '.join(f'{k}={flat[k]!r}' for k in ks)})"
                    for g, ks in by_group.items())
    raise TypeError(f"{cls_name}: {names}: pass {how}")


def _percentile(a, q):
    return float(np.percentile(a, q)) if len(a) else 0.0


_clock = time.perf_counter  # (the sample's clock, one global lookup per reading)
_sum = np.add.reduce  # ndarray.sum's reduction without its Python wrapper (the same sum, bit for bit)
_any = np.logical_or.reduce  # ndarray.any's, the same way


def _finite_sum(a: np.ndarray, b: np.ndarray, ab: np.ndarray | None = None) -> bool:
    """``math.isfinite(a.sum() + b.sum())``, first by the squares' sums (two dot products, ``ndarray.dot``:
    the BLAS product of ``@`` without the matmul ufunc's dispatch): finite, every entry is finite and below
    1e154, so is the sum; else the sums themselves decide.  ``ab``: one array holding the entries of ``a``
    and ``b`` (the buffer both are views of): its squares' sum is the first test, one dot product.  (The
    controller's sample runs the same test inline, or the predictor's library runs its first part:
    :meth:`~.rti.RTISolver.predict_first_trial`.)"""
    return math.isfinite(a.dot(a) + b.dot(b) if ab is None else ab.dot(ab)) or math.isfinite(_sum(a) + _sum(b))


def _float_bytes(a) -> bytes | None:
    """The bytes of a float64 array (equal bytes and shapes: equal bit for bit), None for anything else."""
    return a.tobytes() if type(a) is np.ndarray and a.dtype == np.float64 else None


_NO_BYTES = object()  # a schedule's bytes not taken yet (_float_bytes computes them)


class NMPCBase:
    """Common machinery of :class:`~.drive.NMPCDrive` and :class:`~.tension.NMPCTension` (see :mod:`vibctl.controllers.nmpc`)."""

    name = "nmpc"
    speed_loop = True
    # s: the longest sample time supported (measured, docs/controllers.md "Sample time"): at
    # 10 ms the loops fall back to the LQR or slacken the strip, at 50 ms the terminal LQR fails
    DT_MAX = 0.005
    settings_groups = SETTINGS_GROUPS  # constructor keyword -> settings class (flat names routed by the registry)
    _ends = None  # NMPCTension: its neighbours' torque trims through a strip end (vibctl.controllers.tail)
    _ends_now = None  # ... and this sample's (released, brake_Nm)
    _lines_pending = False  # NMPCDrive: the tooth-line model still to switch to (_switch_lines)

    def __init__(self, ocp: OCPSettings = OCPSettings(), qp: QPSettings = QPSettings(),
                 runtime: RuntimeSettings = RuntimeSettings(), **flat):
        if flat:  # the keywords of before the settings groups
            _flat_keywords(type(self).__name__, flat)
        for key, value in (("ocp", ocp), ("qp", qp), ("runtime", runtime)):
            cls = SETTINGS_GROUPS[key]
            if not isinstance(value, cls):
                raise TypeError(f"{type(self).__name__}: {key} must be {cls.__name__}(...), got {type(value).__name__}")
        self.ocp_settings, self.qp_settings, self.runtime_settings = ocp, qp, runtime
        self._ready = False

    # -- to be provided by the subclasses ------------------------------------------------------
    def _prediction_model(self, model, trim) -> PredictionModel:  # pragma: no cover - abstract
        raise NotImplementedError

    def _disturbance(self, obs) -> np.ndarray | None:
        return None

    def _disturbance_entry(self) -> int | None:
        """The entry of ``obs.d`` that :meth:`_disturbance` hands out alone (one float per sample), or
        None (none, or more than one)."""
        return None

    # -- interface -----------------------------------------------------------------------------
    def reset(self, ctx) -> None:
        """Build (or fetch from the caches) the prediction model, transcription and solvers."""
        if not 1e-4 <= float(ctx.dt) <= self.DT_MAX:
            raise ParameterError(f"{type(self).name} supports dt in [1e-4, {self.DT_MAX:g}] s; got dt={ctx.dt:g} s")
        self._ctx = ctx
        self._flag_rows = flag_indices(ctx.model)  # the strip-presence rows of the schedule (_configuration)
        self._setup(self._prediction_model(ctx.model, ctx.trim))
        self._t_step, self._t_fb, self._t_prep = [], [], []
        self.failures = self.fallbacks = self.lqr_fallbacks = self.deadline_misses = self.clipped = 0
        self.slack_active = 0  # samples whose accepted solution has a slack above SLACK_ACTIVE
        self.limit_slack_active = 0  # ... a slack of a limit row (torque, torque rate) above SLACK_ACTIVE
        self._iters = []
        self._ops_max = 0
        rs = self.runtime_settings
        self._wall_budget = rs.deadline * float(ctx.dt) if rs.deadline_clock == "wall" else None
        self._solver, self._split = rs.solver, rs.split  # (read every sample)
        self._time_budget = rs.time_budget
        self._tol0 = rs.reprepare_tol == 0.0  # any change of the schedule prepares again (_schedule_changed)
        self._ready = True

    def _setup(self, pm: PredictionModel, built: dict | None = None) -> None:
        """Make ``pm`` the prediction model: its solvers (:meth:`_build`, or ``built`` from an earlier
        call) and a fresh controller state."""
        model = self._ctx.model
        self.__dict__.update(built if built is not None else self._build(pm))
        ocp = self.ocp
        self._cfg = self._configuration(self._ctx.trim.p)  # the strip configuration of S and K in use
        self._u_full = np.zeros(model.nu)
        self._u_prev = np.zeros(pm.nu)  # the last computed input
        # looper torques among the inputs, with their gap's presence row: held at zero while the
        # schedule says the gap holds no strip (lost or broken): nothing to hold tension on
        names = [model.input_names[i] for i in pm.u_index]
        rows = [j for j, nm in enumerate(names) if nm.endswith(".looper_torque")]
        self._looper_rows = np.array(rows, dtype=int)
        self._loopers = bool(rows)
        self._looper_present = np.array([model.schedule_index(names[j].rsplit(".", 1)[0] + ".present")
                                         for j in rows], dtype=int)
        # computation delay: the input computed at sample k is applied during sample k + n_delay;
        # _pending holds the computed inputs not yet applied (applied during k .. k+n_delay-1, oldest
        # first, one after the other), _u_applied the one applied during the previous sample: both the
        # predictor's input buffers, which it reads in place (no copy per sample)
        pre = self._pre
        self._pending, self._u_applied = pre.inputs[3], pre.inputs[2]
        self._pending[:] = 0.0
        self._u_applied[:] = 0.0
        self._nu = pm.nu
        self._aux = np.zeros(pm.n_aux)  # the controller's own model states: input integrals, line oscillators
        self._xi, self._xd = self._aux[:pm.n_int], self._aux[pm.n_int:]
        self._pre.set_input(1, self._aux)
        a = math.exp(-self.dt / pm.aux_tau)
        self._aux_a, self._aux_b = a, pm.aux_tau * (1 - a)
        self._du_max = pm.du_rate * self.dt
        # the parameter vector [x, p, d], a buffer the predictor and the preparation read in place, and
        # behind it in the same array the predicted state the predictor writes (one finiteness test of both)
        self._th_zh = np.zeros(pm.ntheta + ocp.nzh)
        self._th = self._th_zh[:pm.ntheta]
        self._pre.set_output(0, self._th_zh[pm.ntheta:])
        n_xp = pm.n_x + pm.n_p
        self._th_x, self._th_p, self._th_d = self._th[:pm.n_x], self._th[pm.n_x:n_xp], self._th[n_xp:]
        self._pre.set_input(0, self._th)
        self.rti.prep.set_input(1, self._th)
        self.rti.fast.set_input(1, self._pre.outputs[0])  # the fast feedback reads the predicted state in place
        self.rti.bind_prediction(*self._pf, self._th, self._aux, self._u_applied, self._pending, self._pre.outputs[0])
        self._clip_tol = 1e-6 * ocp.Du
        # one input: the clipping's constants as floats (see _safe)
        self._safe_1 = ((float(self._du_max[0]), float(pm.u_lb[0]), float(pm.u_ub[0]), float(self._clip_tol[0]))
                        if pm.nu == 1 else None)
        # one input, no looper rows, no strip end to release (NMPCTension's _ends, set after reset's
        # _setup: tested per sample): the sample's input handled as a float from the clipping on, _u_prev
        # its buffer (written in place: nothing else holds it), one delay sample at most
        self._scalar = (self._safe_1 is not None and not self._loopers and self._pending.size <= 1
                        and (pm.n_int == 0 or self._xi.size == 1))
        # where the input lands in the plant's inputs: a slice for consecutive indices
        ui = np.asarray(pm.u_index, dtype=int).ravel()
        self._u_slot = (slice(int(ui[0]), int(ui[0]) + ui.size)
                        if ui.size and np.array_equal(ui, np.arange(ui[0], ui[0] + ui.size)) else ui)
        bud = self.rti.budget
        self._ops_start = bud.predict + bud.prep if bud is not None else 0  # a sample's operations before its QP
        self._interval = self.ocp_settings.interval
        self._prepared = False
        self._plan_ok = False
        self._shift = False
        self._since_shift = 0  # samples since the plan was last shifted by one shooting interval
        self._p_prep = None
        self._p_prep_bytes, self._p_prep_nan = b"", False  # its bytes, and whether it holds a NaN
        self._n_bad = 0
        # the disturbance a single float read from obs.d (NMPCDrive's stand), the line observer's entry
        self._d_entry = self._disturbance_entry() if pm.n_d == 1 and pm.line_d_index == 0 else None

    def _build(self, pm: PredictionModel) -> dict:
        """The solvers of prediction model ``pm`` (transcription, terminal weight, RTI, predictor):
        the costly part of :meth:`_setup`, as attributes."""
        tr = self._ctx.trim
        dt = float(self._ctx.dt)
        oc, qs, rs = self.ocp_settings, self.qp_settings, self.runtime_settings
        dt_ocp = dt * oc.interval  # the shooting interval
        key = (pm.key, oc.horizon, dt_ocp, oc.n_sub, oc.soft_l1, oc.soft_l2, oc.limit_l1, rs.codegen)
        ocp = _OCP_CACHE.get(key)
        if ocp is None:
            ocp = ShootingOCP(pm, oc.horizon, dt_ocp, n_sub=oc.n_sub, soft_l1=oc.soft_l1,
                              soft_l2=oc.soft_l2, codegen=rs.codegen, limit_l1=oc.limit_l1)
            _OCP_CACHE[key] = ocp
        # terminal weight and fallback gain: LQR of the same cost at this run's trim; those of the
        # other strip configurations as they are met (_terminal_design)
        theta_trim = pm.theta(tr.x, np.asarray(tr.p, float))
        z_trim = np.asarray(pm.equilibrium(theta_trim), float).ravel()
        S, K = ocp.lqr(theta_trim, z_trim)
        terminals = {self._configuration(tr.p): (S, K)}
        rti = RTISolver(ocp, qs.qp_solver if rs.solver == "rti" else "hpipm", hpipm_mode=qs.hpipm_mode,
                        iter_max=qs.qp_iter_max, tol=qs.qp_tol, fast_path=rs.fast_path,
                        max_corrections=qs.qp_corrections, hpipm_mu0=qs.hpipm_mu0)
        rti.set_terminal(S)
        if rs.solver == "ipopt":
            ocp.nlp_solver(rs.ipopt_options)
        n_delay = int(getattr(self._ctx, "comp_delay_steps", 0) or 0)
        # state scaling and delay prediction (over the controller's sample, not the shooting interval)
        pre_f = ocp.predictor(n_delay, dt)
        pre = NativeFunction(*pre_f)
        # the predictor and the fast feedback's first trial in one call (the samples that prepared before)
        pf = ocp.predict_feedback(n_delay, dt) if rs.solver == "rti" and rs.split else (None, None)
        # the per-sample budget: operation counts of the compiled calls (the bound with "flops")
        limit = rs.deadline * dt * rs.flop_rate if rs.deadline_clock == "flops" else None
        if rs.solver == "rti" and rs.deadline_clock != "off":
            rti.budget = sample_budget(ocp, pre_f[0], rti.qp_function if rti.qp_solver == IPM_QP else None,
                                       qs.qp_iter_max, limit, qs.qp_corrections)
        line_obs = (LineObserver(pm.lines, dt, sigma_slow=oc.slow_sigma, sigma_line=oc.line_sigma,
                                 lead=oc.line_lead)
                    if pm.lines else None)
        return {"dt": dt, "pm": pm, "ocp": ocp, "_ocp_key": key, "theta_trim": theta_trim, "z_trim": z_trim, "S": S,
                "K": K, "_terminals": terminals, "rti": rti, "n_delay": n_delay, "_pre": pre, "_pf": pf, "_line_obs": line_obs}

    def _theta(self, obs, observe: bool = True) -> np.ndarray:
        """The parameter vector ``[x, p, d]`` of this sample (a buffer reused every sample)."""
        i, d = self._d_entry, obs.d
        if i is not None and observe and d.__class__ is np.ndarray and d.dtype == np.float64 and d.ndim == 1:
            # one disturbance entry (_setup): what _disturbance hands out, as one float
            y = d[i]
            lo = self._line_obs
            if lo is None:
                self._th_d[0] = y
            elif math.isfinite(y):
                self._th_d[0] = lo.update_into(y, self._xd)
            else:
                self._th_d[0] = y
                self._xd[:] = 0.0  # no usable disturbance estimate: no line prediction
            self._th_x[...] = obs.x
            self._th_p[...] = obs.p
            return self._th
        d = self._disturbance(obs)
        th_d = self._th_d
        th_d[...] = 0.0 if d is None else d  # (an Ellipsis index: numpy's shortest path of a full copy)
        lo = self._line_obs
        if lo is not None:
            if d is None or not math.isfinite(float(d[0]) if d.size == 1 else _sum(d)):
                self._xd[:] = 0.0  # no (usable) disturbance estimate: no line prediction
            else:
                k = self.pm.line_d_index  # the entry the lines belong to: replaced by its slow part
                if observe:
                    th_d[k] = lo.update_into(th_d[k], self._xd)
                else:
                    th_d[k] = lo.x[0]
        self._th_x[...] = obs.x
        self._th_p[...] = obs.p
        return self._th

    def _state(self, obs) -> np.ndarray:
        """Scaled augmented state ``[z, u_applied]`` of the observation now (no delay prediction)."""
        ocp, pm = self.ocp, self.pm
        z = np.concatenate([np.asarray(obs.x, float)[pm.z_index], self._aux])
        return np.concatenate([(z - ocp.z_off) / ocp.Dz, self._u_applied / ocp.Du])

    def _predicted_state(self, theta) -> np.ndarray:
        """The scaled augmented state at the time the input computed now is applied.

        With ``n_delay`` samples of computation delay, the measured state (in ``theta``) and the
        controller's own states are propagated through the prediction model with the inputs
        already computed and waiting to be applied (one compiled call,
        :meth:`ShootingOCP.predictor`, reading the applied and the waiting inputs in place); the
        result's ``u_prev`` is the last computed input (the input-rate reference), else the applied one.
        """
        pre = self._pre
        if theta is not self._th:  # (the controller's own buffer is bound, _setup)
            pre.inputs[0][:] = theta
        if pre.run() != 0:
            pre.outputs[0][:] = np.nan
        return pre.outputs[0]

    def _advance_aux(self, u) -> None:
        """Exact zero-order-hold update of the input integrals ``d(xi)/dt = u - xi / tau``."""
        if self.pm.n_int:
            xi = self._xi
            if xi.size == 1 and u.size == 1:  # the same two roundings on floats
                xi[0] = xi[0] * self._aux_a + self._aux_b * float(u[0])
                return
            xi *= self._aux_a
            xi += self._aux_b * u

    def _lqr(self, zh, theta) -> np.ndarray:
        ocp = self.ocp
        zeq = np.asarray(self.rti.equilibrium(theta), float)
        zeq_s = np.concatenate([(zeq - ocp.z_off) / ocp.Dz, np.zeros(ocp.pm.nu)])
        return ocp.Du * (-(self.K @ (zh - zeq_s)))

    def _clip_one(self, u0: float, up0: float) -> float:
        """:meth:`_safe` of a one-input design on floats: the input ``u0`` (its last ``up0``) clipped to the
        bounds and the rate bound with np.maximum / np.minimum's comparisons for finite values, counted
        in ``clipped`` where that moved it by more than the tolerance."""
        du0, lb, ub, tol = self._safe_1
        v0 = u0 if math.isfinite(u0) else up0
        lo, hi = up0 - du0, up0 + du0
        lo = lo if lo >= lb else lb
        hi = hi if hi <= ub else ub
        v0 = v0 if v0 >= lo else lo
        v0 = v0 if v0 <= hi else hi
        if not abs(v0 - u0) <= tol:
            self.clipped += 1
        return v0

    def _safe(self, u) -> np.ndarray:
        """Clip to the input bounds and the rate bound; never non-finite.

        A solved QP already satisfies them (up to its tolerance): ``stats()["clipped"]``
        counts the samples where clipping changed the input by more than 1e-6 of its scale.
        """
        pm, up = self.pm, self._u_prev
        if u.size == 1 and self._safe_1 is not None:  # one input: the same comparisons on floats
            return np.array([self._clip_one(float(u[0]), float(up[0]))])
        v = u if math.isfinite(u.sum()) else np.where(np.isfinite(u), u, up)
        v = np.minimum(np.maximum(v, np.maximum(up - self._du_max, pm.u_lb)), np.minimum(up + self._du_max, pm.u_ub))
        if not (np.abs(v - u) <= self._clip_tol).all():
            self.clipped += 1
        return v

    def _fallback(self, zh, theta) -> np.ndarray:
        self.fallbacks += 1
        u = None
        if self._n_bad <= self.ocp_settings.horizon and self._plan_ok and self.runtime_settings.solver != "lqr":
            u = self.rti.plan_input()  # the shifted previous plan
            if not np.all(np.isfinite(u)):
                u = None
        if u is None and np.all(np.isfinite(theta)):
            self.lqr_fallbacks += 1
            u = self._lqr(zh, theta)
        if u is None or not np.all(np.isfinite(u)):
            u = self._u_prev.copy()
        return u

    def __call__(self, obs) -> np.ndarray:
        if self._lines_pending and obs.d is not None:
            self._switch_lines()  # (NMPCDrive: once, at the first sample with a disturbance estimate)
        t0 = _clock()
        if not self._ready:
            raise RuntimeError(f"{self.name}: call reset(ctx) before the first sample")
        if self._ends is not None:  # neighbours' torque trims released while a strip end passes (tail.py)
            self._ends_now = self._ends.update(obs.p, self._ends.speeds(obs), obs.t)
        theta = self._theta(obs)
        p = obs.p
        cfg = self._configuration(p)
        if cfg != self._cfg:  # a new strip configuration: its terminal weight and fallback gain from this sample on
            self._use_terminal(cfg)
        rti = self.rti
        solver, split = self._solver, self._split
        t_fb = t_prep = 0.0
        ok = False
        u = None
        pb = _NO_BYTES
        p_new = tried = None
        pre = self._pre
        zh = pre.outputs[0]
        thzh = self._th_zh
        rc = -1
        if split and self._prepared and self._plan_ok and solver == "rti" and self._p_prep is not None:
            # the schedule test first (the bytes taken once for it and the preparation's record below):
            # unchanged, the QP prepared after the last sample holds, and the predictor and the fast
            # feedback's first trial on it run in one call (RTISolver.predict_first_trial)
            pb = p.tobytes() if p.__class__ is np.ndarray and p.dtype == np.float64 else None
            if self._tol0 and pb is not None and pb == self._p_prep_bytes and p.shape == self._p_prep.shape:
                p_new = self._p_prep_nan  # (_schedule_changed's first test: the same bits)
            else:
                p_new = self._schedule_changed(p, pb)
            if not p_new and rti.fused_ready:
                tf = _clock()
                rc = rti.predict_first_trial()
                if rc != 2:
                    tried = rc  # theta and the predicted state finite: the trial ran
                    t_fb = _clock() - tf  # (the feedback's time, the predictor's with it)
        if rc == -1 and pre.run() != 0:
            # the predicted state (_predicted_state, inlined: theta is the bound parameter buffer), written
            # behind theta in one buffer: one finiteness test of both (_finite_sum's, on that buffer)
            zh[:] = np.nan
        finite = tried is not None or math.isfinite(thzh.dot(thzh)) or math.isfinite(_sum(theta) + _sum(zh))
        if solver == "lqr":
            if finite:
                u = self._lqr(zh, theta)
                ok = bool(np.all(np.isfinite(u)))
        elif finite and solver == "ipopt":
            u, ok = self._ipopt_step(zh, theta)
        elif finite:
            if not self._plan_ok:  # (re)start: a plan that holds the last input
                ocp = self.ocp
                v0 = np.concatenate([self._u_prev / ocp.Du, np.zeros(ocp.nv - self.pm.nu)])
                rti.initialize(zh, v0, theta)
                self._plan_ok = bool(np.all(np.isfinite(rti.w)))
                self._prepared, self._shift = False, False
                self._since_shift = 0
            # the split preparation used the previous sample's parameters: prepare again when the
            # schedule changed since (strip events), so the event is seen at its sample
            if self._p_prep is None:
                p_new = True
            elif p_new is None:  # (the schedule's bytes, taken once for this test and the preparation's record below)
                pb = p.tobytes() if p.__class__ is np.ndarray and p.dtype == np.float64 else None
                if self._tol0 and pb is not None and pb == self._p_prep_bytes and p.shape == self._p_prep.shape:
                    p_new = self._p_prep_nan  # (_schedule_changed's first test: the same bits)
                else:
                    p_new = self._schedule_changed(p, pb)
            bud = rti.budget
            if bud is not None:  # the sample's budget: the prediction and the next preparation first
                rti.ops = self._ops_start
                rti.budget_hit = False
                if self._wall_budget is not None:
                    rti.wall_deadline = t0 + self._wall_budget
            if self._plan_ok and (not self._prepared or not split or p_new):
                tp = _clock()
                self._prepared = rti.prepare(theta, self._shift)  # the plan w is unchanged
                t_prep += _clock() - tp
                if bud is not None:
                    rti.ops += bud.prep
            if self._prepared:
                tf = _clock()
                u, ok = rti.feedback(zh, tried)
                t_fb += _clock() - tf
                budget = self._time_budget
                if bud is not None and rti.budget_hit:
                    self.deadline_misses += 1  # the budget stopped the corrections or the QP solver
                elif ok and (rti.wall_deadline is not None or budget is not None) and \
                        _clock() - t0 > min(budget if budget is not None else math.inf,
                                                       self._wall_budget if self._wall_budget is not None else math.inf):
                    ok = False  # late: the shifted plan is applied instead
                    self.deadline_misses += 1
        if rti.budget is not None and rti.ops > self._ops_max:
            self._ops_max = rti.ops
        if ok:
            self._n_bad = 0
            if solver == "rti":
                rti.accept()
                self._iters.append(rti.iterations)
            if rti.slack_active():  # (one reduction over the plan's slacks)
                self.slack_active += 1
                if rti.slack_active(limits=True):
                    self.limit_slack_active += 1
        else:
            if solver != "lqr":
                self.failures += 1
            self._n_bad += 1
            u = self._fallback(zh, theta)
            if solver == "rti":
                if self._prepared:
                    rti.hold()  # the shifted previous plan stays the plan
                else:
                    self._plan_ok = False
        brake = None
        if self._scalar and self._ends is None:
            # one input (_setup): _safe's clipping on floats, the input kept in _u_prev's buffer, the
            # delay line and the input integral's update on floats (the same roundings)
            up = self._u_prev
            v0 = self._clip_one(float(u[0]), float(up[0]))
            up[0] = v0
            ua, pend = self._u_applied, self._pending
            if pend.size:  # the waiting input is applied during this sample, v0 waits
                ua[0] = pend[0]
                pend[0] = v0
            else:
                ua[0] = v0
            xi = self._xi
            if xi.size:  # (_advance_aux's update on floats)
                xi[0] = xi[0] * self._aux_a + self._aux_b * float(ua[0])
            u = v0
        else:
            u = self._safe(np.asarray(u, float))
            if self._loopers:
                dead = np.asarray(p)[self._looper_present] < 0.5
                if dead.any():
                    u = u.copy()
                    u[self._looper_rows[dead]] = 0.0
            if self._ends is not None:  # (this sample's, from above)
                free, brake = self._ends_now
                if free.any():
                    u = u.copy()
                    u[self._ends_rows[free]] = 0.0
            self._u_prev = u
            ua, pend = self._u_applied, self._pending
            if pend.size:  # the oldest waiting input is applied during this sample, u waits
                nu = self._nu
                ua[:] = pend[:nu]
                if pend.size > nu:
                    pend[:-nu] = pend[nu:]  # (numpy copies overlapping views as if through a temporary)
                pend[-nu:] = u
            else:
                ua[:] = u
            self._advance_aux(ua)
        # the plan moves on by one shooting interval every `interval` samples (in between, the next
        # QP starts from the same linearization point, at most interval - 1 samples old)
        self._since_shift += 1
        self._shift = self._since_shift >= self._interval
        if self._shift:
            self._since_shift = 0
        if solver == "rti" and split and finite and self._plan_ok:
            # preparation of the next sample, after this sample's input is out
            tp = _clock()
            if pb is _NO_BYTES or pb is None or pb != self._p_prep_bytes:  # (the same bytes: kept already)
                self._keep_schedule(p, pb)
            self._prepared = rti.prepare(theta, self._shift)
            t_prep += _clock() - tp
            if not self._prepared:
                self._plan_ok = False
        elif split:
            self._prepared = False
        out = self._u_full  # zero but at the controller's inputs (_setup), which are written every sample
        out[self._u_slot] = u
        if brake is not None:
            out[self._ends_plant] += brake  # the tail brake: a known input of the prediction (NMPCTension)
        self._t_fb.append(t_fb)
        self._t_prep.append(t_prep)
        self._t_step.append(_clock() - t0)
        return out.copy()

    def _configuration(self, p) -> bytes:
        """The strip-presence configuration of schedule ``p`` (its flags snapped to 0/1, as
        :meth:`~vibctl.controllers.lqr.LQRController.configuration`), as a key: the bytes of the
        flags as booleans, in the rows of :func:`~vibctl.controllers.lqr.flag_indices`."""
        return (np.asarray(p)[self._flag_rows] > 0.5).tobytes()

    def terminal_weight(self, flags) -> np.ndarray:
        """The terminal weight (scaled, :meth:`~.ocp.ShootingOCP.lqr`) of the strip configuration ``flags``.

        The LQR of the same cost at the trim of that configuration (this run's schedule with the
        strip-presence flags ``flags``, in the rows of :func:`~vibctl.controllers.lqr.flag_indices`,
        settled as :meth:`~vibctl.controllers.lqr.LQRController.settled_schedule`); the run's own
        configuration keeps the weight of its trim.  The cost beyond the horizon is the
        configuration's: a weight designed with a gap empty has no cost on that gap's tension
        and F3's roll on its 17.2 Hz mode (no front tension), against the 20 Hz mode and the
        tension's strong pull on the roll once F4 has bitten.  Cached per configuration; a
        configuration without a trim keeps the weight in use.

        Parameters
        ----------
        flags : 0/1 per flag row (sequence of int or bool).

        Returns
        -------
        ndarray ``(nzh, nzh)``
        """
        return self._terminal_design(flags)[0]

    def fallback_gain(self, flags) -> np.ndarray:
        """The LQR fallback's gain (scaled, :meth:`~.ocp.ShootingOCP.lqr`) of the strip configuration ``flags``.

        The gain of the same design as :meth:`terminal_weight` (one Riccati solution gives both):
        the controller's ``K`` from the sample a configuration is met on, so that a fallback after a
        strip event is the law of the configuration the mill is in.  A configuration without a trim
        keeps the gain in use.

        Parameters
        ----------
        flags : 0/1 per flag row (sequence of int or bool).

        Returns
        -------
        ndarray ``(nu, nzh)``
        """
        return self._terminal_design(flags)[1]

    def _terminal_design(self, flags) -> tuple[np.ndarray, np.ndarray]:
        """``(S, K)`` of the strip configuration ``flags``: the terminal weight and the fallback gain of
        the LQR at its trim (:meth:`terminal_weight`), cached per configuration and on ``model.cache``."""
        fl = np.asarray(flags, dtype=bool).ravel()
        key = fl.tobytes()
        SK = self._terminals.get(key)
        if SK is None:
            model = self._ctx.model
            q = np.asarray(self._ctx.trim.p, dtype=float).copy()
            q[self._flag_rows] = fl
            # the same design on the same plant and schedule: the weight and gain are kept per model and
            # process (a run of the same case meets the same configurations: one DARE each, not one per run)
            shared = ("nmpc_terminal", self._ocp_key, q.tobytes())
            SK = model.cache.get(shared)
            if SK is None:
                try:
                    tr = design_cache.cached_trim(model, LQRController.settled_schedule(model, q))
                    theta = self.pm.theta(tr.x, np.asarray(tr.p, float))
                    SK = self.ocp.lqr(theta, np.asarray(self.pm.equilibrium(theta), float).ravel())
                    SK = (np.asarray(SK[0], float), np.asarray(SK[1], float))
                    model.cache[shared] = SK
                except (TrimError, np.linalg.LinAlgError, ValueError):
                    SK = (np.array(self.rti.S, dtype=float).reshape(self.ocp.nzh, self.ocp.nzh, order="F"),
                          np.array(self.K, dtype=float))
            self._terminals[key] = SK
        return SK

    def _use_terminal(self, cfg: bytes) -> None:
        """Make the terminal weight and fallback gain of configuration ``cfg`` (a :meth:`_configuration`
        key) the ones in use: the weight of the QPs prepared from now on (the prepared QP is prepared
        again: the schedule changed), the gain of the LQR law (:meth:`_lqr`)."""
        S, K = self._terminal_design(np.frombuffer(cfg, dtype=bool))
        self.rti.set_terminal(S)
        self.S, self.K = S, K
        self._cfg = cfg

    def _keep_schedule(self, p, pb=_NO_BYTES) -> None:
        """Keep ``p`` as the schedule of the split preparation (``_p_prep``; a copy, and its bytes ``pb``
        where the caller has them, :func:`_float_bytes`)."""
        if pb is _NO_BYTES:
            pb = _float_bytes(p)
        if pb is None or pb != self._p_prep_bytes:  # (the same bytes: the same schedule, bit for bit)
            if self._p_prep is None:
                self._p_prep = np.array(p, dtype=float)
            else:
                self._p_prep[:] = p
            self._p_prep_bytes = b"" if pb is None else pb
            self._p_prep_nan = bool(np.isnan(self._p_prep).any())

    def _schedule_changed(self, p, pb=_NO_BYTES) -> bool:
        """Whether ``p`` differs from the schedule of the split preparation by more than
        ``reprepare_tol`` (relative to ``max(1, |p|)``) in any entry; any change with tolerance 0
        (``pb``: ``p``'s bytes where the caller has them, :func:`_float_bytes`)."""
        tol = self.runtime_settings.reprepare_tol
        if tol == 0.0:
            if pb is _NO_BYTES:
                pb = _float_bytes(p)
            if pb == self._p_prep_bytes and p.shape == self._p_prep.shape:
                return self._p_prep_nan  # the same bits: equal but where an entry is NaN
            return bool(_any(p != self._p_prep, axis=None))  # np.array_equal's test (a NaN entry is a change), shapes equal
        p = np.asarray(p, float)
        return bool(np.any(np.abs(p - self._p_prep) > tol * np.maximum(1.0, np.abs(p))))

    def _ipopt_step(self, zh, theta):
        rti, ocp = self.rti, self.ocp
        if self._plan_ok:
            w0 = np.asarray(rti.shift(rti.w, theta), float).copy()
        else:
            rti.initialize(zh, np.concatenate([self._u_prev / ocp.Du, np.zeros(ocp.nv - self.pm.nu)]), theta)
            w0 = rti.w.copy()
        rti.wbar[:] = w0  # the shifted plan (fallback input)
        w, _, ok, it = ocp.solve_nlp(zh, theta, w0, self.S, self.runtime_settings.ipopt_options)
        ok = ok and bool(np.all(np.isfinite(w)))
        if ok:
            rti.w[:] = w
            self._plan_ok = True
            self._iters.append(it)
        else:
            rti.w[:] = w0
            self._plan_ok = bool(np.all(np.isfinite(w0)))
        return ocp.Du * w[ocp.nzh:ocp.nzh + self.pm.nu], ok

    def stats(self) -> dict:
        """Failures, fallbacks and timing (ms) of the run so far."""
        solver = self.runtime_settings.solver
        st = np.asarray(self._t_step) * 1e3
        fb = np.asarray(self._t_fb) * 1e3
        pr = np.asarray(self._t_prep) * 1e3
        out = {
            "failures": int(self.failures),
            "fallbacks": int(self.fallbacks),
            "lqr_fallbacks": int(self.lqr_fallbacks),
            "deadline_misses": int(self.deadline_misses),
            "clipped": int(self.clipped),
            "slack_active": int(self.slack_active),
            "limit_slack_active": int(self.limit_slack_active),
            "solver_name": solver,
            "qp_solver": self.qp_settings.qp_solver if solver == "rti" else ("ipopt" if solver == "ipopt" else "none"),
            "horizon": self.ocp_settings.horizon,
            "nmpc_step_ms_median": float(np.median(st)) if st.size else 0.0,
            "nmpc_step_ms_p99": _percentile(st, 99),
            "nmpc_step_ms_max": float(st.max()) if st.size else 0.0,
            "feedback_ms_median": float(np.median(fb)) if fb.size else 0.0,
            "feedback_ms_p99": _percentile(fb, 99),
            "preparation_ms_median": float(np.median(pr)) if pr.size else 0.0,
            "preparation_ms_p99": _percentile(pr, 99),
            "overruns": int(np.sum(st > 1e3 * getattr(self, "dt", 1e-3))),
        }
        if self._ready and solver == "rti":
            n = self.rti.n_lq + self.rti.n_qp
            out["qp_fast_path_fraction"] = float(self.rti.n_lq / n) if n else 0.0
            out["qp_corrections"] = int(self.rti.n_corrections)
        if self._iters:
            out["iterations_mean"] = float(np.mean(self._iters))
        if self._ready and solver == "rti":
            rs, bud = self.runtime_settings, self.rti.budget
            out["deadline_clock"] = rs.deadline_clock
            out["deadline_s"] = rs.deadline * self.dt
            if bud is not None:
                out["sample_flops_max"] = int(self._ops_max)
                if bud.limit is not None:
                    out["deadline_flops"] = float(bud.limit)
                    out["deadline_qp_iterations"] = int(bud.qp_iterations)
        return out

    # -- analysis ------------------------------------------------------------------------------
    def solve_ocp(self, obs, method: str = "ipopt", iterations: int = 1, u_prev=None) -> OCPSolution:
        """Solve the OCP at one observation without advancing the controller.

        ``method="ipopt"``: converged NLP solution; ``"rti"``: ``iterations`` real-time
        iterations at the fixed state (no shifting), from the plan that holds ``u_prev``.
        """
        if not self._ready:
            raise RuntimeError(f"{self.name}: call reset(ctx) first")
        ocp = self.ocp
        up = np.zeros(self.pm.nu) if u_prev is None else np.asarray(u_prev, float)
        theta = self._theta(obs, observe=False)
        pm = self.pm
        npl = pm.nz - pm.n_aux
        z = np.concatenate([np.asarray(obs.x)[pm.z_index], np.zeros(pm.n_aux)])
        zh = np.concatenate([(z - ocp.z_off) / ocp.Dz, up / ocp.Du])
        del npl
        qs = self.qp_settings
        rti = RTISolver(ocp, qs.qp_solver, hpipm_mode=qs.hpipm_mode, iter_max=qs.qp_iter_max, tol=qs.qp_tol,
                        fast_path=self.runtime_settings.fast_path, hpipm_mu0=qs.hpipm_mu0)
        rti.set_terminal(self.S)
        rti.initialize(zh, np.concatenate([up / ocp.Du, np.zeros(ocp.nv - self.pm.nu)]), theta)
        if method == "ipopt":
            w, cost, ok, it = ocp.solve_nlp(zh, theta, rti.w.copy(), self.S, self.runtime_settings.ipopt_options)
        elif method == "rti":
            ok = True
            for _ in range(int(iterations)):
                ok = rti.prepare(theta, shift=False)
                if ok:
                    _, ok = rti.feedback(zh)
                if not ok:
                    break
                rti.accept()
            w, it = rti.w.copy(), int(iterations)
            cost = ocp.cost(w, theta, self.S)
        else:
            raise ParameterError(f"method={method!r}; valid: ipopt, rti")
        Z, U = ocp.unpack(w)
        return OCPSolution(u=U, z=Z, cost=float(cost), success=bool(ok), iterations=it, w=w)

    # -- export --------------------------------------------------------------------------------
    def _damped_stand(self) -> tuple[str | None, int | None]:
        """The stand whose disturbance estimate the controller reads, and its index (none here)."""
        return None, None

    def export_description(self) -> NMPCExportDescription:
        """The design in use as the C export generates it (after :meth:`reset`).

        Returns
        -------
        NMPCExportDescription
            The prediction model, transcription, QP function, LQR terminal weight and fallback
            gain, tooth-line observer and run-time constants of the present set-up (arrays
            copied, read-only).

        Raises
        ------
        RuntimeError
            Before :meth:`reset`.
        """
        if not self._ready:
            raise RuntimeError(f"{self.name}: call reset(ctx) first")
        stand, i_stand = self._damped_stand()
        rti = self.rti
        S = np.array(rti.S, dtype=float)
        K = np.array(self.K, dtype=float)
        du_max = np.array(self._du_max, dtype=float)
        for a in (S, K, du_max):
            a.setflags(write=False)
        qs, rs = self.qp_settings, self.runtime_settings
        return NMPCExportDescription(
            name=self.name, stand=stand, i_stand=i_stand, solver=rs.solver, qp_solver=qs.qp_solver,
            qp_iter_max=qs.qp_iter_max, qp_tol=qs.qp_tol, split=rs.split, fast_path=rs.fast_path,
            time_budget=rs.time_budget, max_corrections=int(rti.max_corrections),
            reprepare_tol=rs.reprepare_tol, interval=self.ocp_settings.interval, dt=self.dt, n_delay=int(self.n_delay),
            pm=self.pm, ocp=self.ocp, qp_function=rti.qp_function, K=K, S=S, du_max=du_max,
            aux_a=self._aux_a, aux_b=self._aux_b, line_observer=self._line_obs,
            qp_backup_function=rti.qp_backup_function, budget=rti.budget, deadline_clock=rs.deadline_clock)
