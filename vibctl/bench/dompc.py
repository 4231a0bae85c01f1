"""The one-stand drive NMPC's OCP built in do-mpc: the external reference of the NMPC benchmark.

This module owns :class:`DoMPCDrive`, a controller (the simulator's controller interface)
that solves the optimal-control problem of :class:`~vibctl.controllers.nmpc.NMPCDrive`
(same continuous prediction model, stage and terminal cost, input bounds and torque
constraints, horizon, sample time and variable scaling) with do-mpc, once per sample.
do-mpc transcribes it by orthogonal collocation and solves it with IPOPT.  Two set-ups:
do-mpc's defaults (``best=False``: the NLP evaluated by CasADi's virtual machine,
IPOPT's cold start from do-mpc's primal guess), and do-mpc at its best (``best=True``:
the NLP compiled to C by do-mpc's ``compile_nlp`` and IPOPT warm-started from the
previous sample's primal and dual solution).  It exists for benchmarking only; do-mpc is
the ``bench`` extra.
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
import time
import warnings

import casadi as ca
import numpy as np

from vibctl.controllers.nmpc import DRIVE_WEIGHTS, NMPCDrive, OCPSettings
from vibctl.native.build import cflags, have_compiler

__all__ = ["DoMPCDrive", "WARM_START_OPTIONS"]

# IPOPT warm start (IPOPT documentation, "warm_start_init_point"): start from the previous primal
# and dual solution, with the bound pushes small so that the warm point is not pushed back into
# the interior, and a small initial barrier parameter matching a point close to optimal.
WARM_START_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                      "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_init": 1e-4}


class DoMPCDrive:
    """``dompc-drive``: the OCP of :class:`~vibctl.controllers.nmpc.NMPCDrive` solved by do-mpc (benchmark only).

    The model is the NMPC's continuous prediction model; its parameters (the measured
    rest of the mill and the schedule) and equilibrium are do-mpc time-varying
    parameters updated every sample as the NMPC's are; the stage cost is the NMPC's
    residual without the rate term (which becomes do-mpc's ``rterm``), the terminal
    cost its LQR weight on the model states, the torque-reference and torque-rate rows
    nonlinear constraints, the input bounds do-mpc bounds, the variable scaling the
    NMPC's.  Collocation is do-mpc's default (Radau, degree 2, one element per
    interval).  do-mpc has no bound on the input change per sample, so the NMPC this
    OCP equals is the one built with ``rate_bound=False`` (the rate keeps its cost).

    Parameters
    ----------
    horizon : prediction horizon in samples.
    best : ``False`` do-mpc's defaults; ``True`` the NLP compiled to C (``compile_nlp``,
        needs a C compiler; without one the figure notes it) and IPOPT warm-started
        (:data:`WARM_START_OPTIONS`).
    **nmpc_kw : further :class:`~vibctl.controllers.nmpc.NMPCDrive` keywords (``qp=``, ``runtime=``; the OCP is
        ``OCPSettings(horizon=horizon)``).

    Attributes
    ----------
    step_times_s : wall time (s) of each sample's step (parameters, equilibrium, ``make_step``).
    solver_times_s, iterations : wall time (s) of the NLP solve inside ``make_step`` (IPOPT
        and the NLP's function evaluations) and IPOPT's iteration count, per sample.
    compiled : whether the compiled NLP is in use; ``compile_s`` the time it took to build.
    failures : samples where do-mpc returned a non-finite input (zero input applied).

    Examples
    --------
    >>> DoMPCDrive(horizon=30, best=True).name
    'dompc-drive-best'
    """

    speed_loop = True

    def __init__(self, horizon: int = 30, best: bool = False, **nmpc_kw):
        self.horizon = int(horizon)
        self.best = bool(best)
        self.name = "dompc-drive-best" if self.best else "dompc-drive"
        self.nmpc_kw = nmpc_kw
        self.compiled = False
        self.compile_s = 0.0
        self.compile_note = ""

    def reset(self, ctx) -> None:
        import do_mpc  # deferred: do-mpc is the optional bench extra

        ref = NMPCDrive(ocp=OCPSettings(horizon=self.horizon), rate_bound=False, **self.nmpc_kw)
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
        opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        if self.best:
            opts.update(WARM_START_OPTIONS)
        mpc.settings.nlpsol_opts = opts
        r = pm.residual(z, u, u, th, zeq)  # u_prev = u: the rate term is do-mpc's rterm
        S = ref.S[:nz, :nz] / np.outer(ocp.Dz, ocp.Dz)  # terminal weight in SI units
        dzv = z - zeq
        mpc.set_objective(lterm=ca.sumsqr(r), mterm=ca.bilin(ca.DM(S), dzv, dzv))
        w_du = ref.ocp_settings.weights.get("input_rate", DRIVE_WEIGHTS["input_rate"])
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
        if self.best:
            self._compile(mpc)
        x0 = np.concatenate([ctx.trim.x[pm.z_index], np.zeros(pm.n_aux)])
        mpc.x0 = x0
        mpc.set_initial_guess()
        solve = mpc.solve

        def timed_solve():  # make_step's NLP solve (IPOPT), timed apart from do-mpc's bookkeeping
            t0 = time.perf_counter()
            solve()
            self.solver_times_s.append(time.perf_counter() - t0)

        mpc.solve = timed_solve
        self.mpc = mpc
        self._u_full = np.zeros(ctx.model.nu)
        self._xi = np.zeros(pm.n_aux)
        a = np.exp(-ctx.dt / pm.aux_tau)
        self._a, self._b = a, pm.aux_tau * (1 - a)
        self.failures = 0
        self.step_times_s = []
        self.solver_times_s = []
        self.iterations = []

    def _compile(self, mpc) -> None:
        """What do-mpc's ``compile_nlp`` does (its own ``gcc -O1`` command: ``cflags("dompc")``, which
        ``$VIBCTL_CFLAGS`` replaces), in a temporary folder.

        do-mpc 5.1's ``compile_nlp`` generates and compiles the C code, then fails on a
        missing import before loading it; the same three steps are done here: generate
        the NLP's C code, compile it, replace the optimizer's solver by IPOPT on the
        library with do-mpc's solver options.
        """
        if not have_compiler():
            self.compile_note = "no C compiler: do-mpc's NLP runs in CasADi's virtual machine"
            return
        t0 = time.perf_counter()
        # CasADi writes the C file under the given name into the working directory
        with tempfile.TemporaryDirectory() as d, contextlib.chdir(d):
            lib = os.path.join(d, "dompc_nlp.so")
            mpc.S.generate_dependencies("dompc_nlp.c")
            flags = cflags("dompc")
            cmd = ["gcc", "-fPIC", "-shared", *flags, "dompc_nlp.c", "-o", lib, "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"compiling do-mpc's NLP failed: {done.stderr.strip()[:300]}")
            mpc.S = ca.nlpsol("solver_compiled", "ipopt", lib, mpc.settings.nlpsol_opts)
        self.compiled = True
        self.compile_s = time.perf_counter() - t0
        self.compile_note = (f"do-mpc's NLP generated to C, gcc {' '.join(flags)} (do-mpc compile_nlp's command"
                             f"{'' if flags == ('-O1',) else ' with $VIBCTL_CFLAGS'}), IPOPT on the library")

    def __call__(self, obs) -> np.ndarray:
        z = np.concatenate([np.asarray(obs.x)[self.pm.z_index], self._xi])
        t0 = time.perf_counter()
        # the parameters and equilibrium of this sample, as the NMPC computes them (the equilibrium
        # call is part of the step: the NMPC does it inside its compiled preparation)
        self._theta[:] = self.pm.theta(obs.x, obs.p)
        self._zeq[:] = np.asarray(self.ref.rti.equilibrium(self._theta), float)
        u = np.asarray(self.mpc.make_step(z.reshape(-1, 1)), float).ravel()
        self.step_times_s.append(time.perf_counter() - t0)
        self.iterations.append(int(self.mpc.solver_stats.get("iter_count", -1)))
        if not np.all(np.isfinite(u)):
            self.failures += 1
            u = np.zeros(self.pm.nu)
        self._xi = self._a * self._xi + self._b * u
        out = self._u_full
        out[:] = 0.0
        out[self.pm.u_index] = u
        return out.copy()

    def stats(self) -> dict:
        t = np.asarray(self.step_times_s) * 1e3
        return {"failures": int(self.failures), "fallbacks": 0,
                "make_step_ms_median": float(np.median(t)) if t.size else 0.0,
                "ipopt_ms_median": float(np.nanmedian(self.solver_times_s) * 1e3) if t.size else 0.0,
                "ipopt_iterations_median": float(np.median(self.iterations)) if t.size else 0.0,
                "compiled_nlp": self.compiled}
