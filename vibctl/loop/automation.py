"""The mill's basic automation run discretely on measurements (field conditions).

Under ``conditions="ideal"`` the stands' speed PI loops, their load-torque
feedforward and the looper angle loops live inside the continuous plant
(:mod:`vibctl.plant.model`) and read the true state and schedule.  Under
``conditions="field"`` the plant's speed loops are opened (schedule entry
``speed_loop`` = 0) and :class:`BasicAutomation` does their job at the sample times,
on what the drive has:

* per stand, the speed PI on the *measured* motor speed (same gains ``Kp``, ``Ki`` and
  the same back-calculation anti-windup against the torque limit ``T_M_max`` as the
  plant's PI, time constant ``TAU_AW``), error
  ``e = omega_ref + speed_trim + looper trim - omega_M measured``, integrated by
  forward Euler over the sample;
* the set-up load-torque feedforward, switched by the *detected* schedule
  (:mod:`vibctl.loop.events`) instead of the true one;
* per looper gap, the looper angle PI (strip-speed trim of the upstream stand) on
  the *measured* looper angle, active while the gap is detected full.

Its output is a torque reference per stand (N m): integrator + proportional part +
feedforward, applied through the plant's ``torque_trim`` input with the same one
sample of computation delay as the controllers' commands.  The looper motors'
tension-holding torque feedforward stays in the plant (a torque feedforward of the looper
drive, not a loop closed on measurements), switched under field conditions by the
*detected* ``looper_ff`` schedule entry with the same one sample of computation delay
(:class:`vibctl.loop.conditions.FieldConditions` writes it into the plant's schedule).

A missing (NaN) reading is replaced by the last valid one, and so is an implausible
motor-speed reading (the drive's encoder plausibility check): one that jumps from the
last accepted value by more than ``SPEED_JUMP_FACTOR`` times the largest change the
drive can make in one sample, ``2 T_M_max / J_M * dt`` (motor and shaft torque both at
the limit).  After ``RESYNC_SAMPLES`` consecutive rejections the reading is accepted
again (a real step, or a sensor that stays off: the loop follows what it is given).
Rejected readings are counted in :attr:`BasicAutomation.rejected`.
"""
from __future__ import annotations

import numpy as np

from vibctl.plant.model import TAU_AW

__all__ = ["BasicAutomation", "AutomationProgram", "load_feedforward", "speed_pi_gains", "SPEED_JUMP_FACTOR",
           "RESYNC_SAMPLES"]

SPEED_JUMP_FACTOR = 5.0
RESYNC_SAMPLES = 20
FF_VALUES_KEPT = 64  # per model: the feedforward's columns evaluated, kept for the next run asking for them




def load_feedforward(model, P: np.ndarray, x_ref: np.ndarray, automation_on: bool | None = None) -> np.ndarray:
    """The plant's set-up load-torque feedforward (N m, per stand) for the schedule columns ``P``.

    The set-up rolling torque switched by the strip presence, as the continuous plant
    adds it to the torque reference: the model's ``S.setup_feedforward`` output where it
    has one, else what remains of the ``torque_ref`` output with the speed loop opened,
    the speed integrators at zero and no input.

    Parameters
    ----------
    model : :class:`~vibctl.plant.model.MillModel`.
    P : schedule, shape ``(np,)`` or ``(np, n)``.
    x_ref : a state vector (the feedforward does not depend on it; the trim's will do).
    automation_on : evaluate with the basic automation on (True) / off (False); None: as ``P`` says.

    Returns
    -------
    numpy.ndarray, shape ``(n_stands, n)`` (or ``(n_stands,)`` for one column).
    """
    P = np.asarray(P, dtype=float)
    one = P.ndim == 1
    P2 = (P[:, None] if one else P).copy()
    isl = model.schedule_index("speed_loop")
    if automation_on is not None:
        P2[isl] = 1.0 if automation_on else 0.0
    x = np.array(x_ref, dtype=float).copy()
    direct = f"{model.stands[0]}.setup_feedforward" in model.output_names
    if direct:
        rows = [model.output_index(f"{s}.setup_feedforward") for s in model.stands]
    else:  # the feedforward does not depend on speed_loop: isolate it in the torque reference
        P2[isl] = 0.0
        for s in model.stands:
            x[model.index(f"{s}.speed_int")] = 0.0
        rows = [model.output_index(f"{s}.torque_ref") for s in model.stands]
    runs = None
    if P2.shape[1] > 1:  # a schedule holds few distinct columns: each evaluated once (column by column as before)
        # the distinct columns sought among the first column of each run of equal ones (a schedule changes
        # seldom: a few runs instead of a column per sample to sort), then spread back over each run
        first = np.concatenate([[True], np.any(P2[:, 1:] != P2[:, :-1], axis=0)])
        starts = np.flatnonzero(first)
        P2, runs = P2[:, starts], np.diff(np.append(starts, first.size))
    # the model's outputs at the distinct columns: evaluated once per model, columns and state in the process
    # (a repeated run asks for the same runs of columns: found by their first columns, without sorting them
    # again; the numbers are those of the evaluation)
    vals = model.cache.setdefault(("ff_values",), {})
    vkey = (runs is not None, P2.tobytes(), x.tobytes(), tuple(rows))
    hit = vals.get(vkey)
    if hit is None:
        inv_runs = None
        if runs is not None:
            P2, inv_runs = np.unique(P2, axis=1, return_inverse=True)
        n = P2.shape[1]
        key = ("ff_map", n)
        if key not in model.cache:
            model.cache[key] = model.y.map(n)
        Y = np.asarray(model.cache[key](np.repeat(x[:, None], n, axis=1), np.zeros((model.nu, n)), P2, np.zeros(n)))
        Yr = Y[rows]
        Yr.setflags(write=False)
        if len(vals) >= FF_VALUES_KEPT:
            vals.pop(next(iter(vals)), None)
        hit = vals[vkey] = (Yr, None if inv_runs is None else inv_runs.ravel())
    Yr, inv_runs = hit
    inverse = None if inv_runs is None else np.repeat(inv_runs, runs)
    out = Yr.copy() if inverse is None else Yr[:, inverse.ravel()]
    return out[:, 0] if one else out


def speed_pi_gains(stand) -> tuple[float, float]:
    """``(Kp, Ki)`` of a stand's speed PI, as the plant uses them."""
    g = getattr(stand, "speed_pi_gains", None)
    return tuple(g()) if callable(g) else (stand.Kp, stand.Ki)


class BasicAutomation:
    """Discrete speed PI, load feedforward and looper angle PI of every stand (see the module docstring).

    Parameters
    ----------
    model : the design model (gains, limits and set-up values are read from it).
    trim : :class:`~vibctl.plant.trim.Trim` the run starts from (initial integrator values).
    dt : sample time, s.
    y_names : names of the readings the automation receives.
    speed_loop : run the speed PI loops (False: feedforward only, as for ``none``).

    Attributes
    ----------
    torque_reference_trim : torque reference per stand (N m) at the trim the automation starts
        from (integrators and feedforward): what acts before its first sample.
    rejected : implausible speed readings replaced so far.

    Examples
    --------
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.trim import trim
    >>> from vibctl.loop.sensors import measurement_names
    >>> m = build_model(load_preset("csp-f3"))
    >>> a = BasicAutomation(m, trim(m), 1e-3, measurement_names(m))
    >>> y = trim(m).x[[m.index(n) for n in measurement_names(m)]]
    >>> T = a(y, trim(m).p, np.zeros(m.nu))
    >>> bool(abs(T[0] - a.torque_reference_trim[0]) < 1e-6 * abs(T[0]))
    True
    """

    def __init__(self, model, trim, dt: float, y_names, speed_loop: bool = True):
        self.model = model
        self.dt = float(dt)
        self.speed_loop = bool(speed_loop)
        mill = model.mill
        names = list(y_names)
        st = [mill.stand(s) for s in model.stands]
        self.Kp, self.Ki = (np.array(v, dtype=float) for v in zip(*(speed_pi_gains(s) for s in st)))
        self.T_max = np.array([s.T_M_max for s in st])
        self.jump = SPEED_JUMP_FACTOR * 2 * self.T_max / np.array([s.J_M for s in st]) * self.dt  # rad/s per sample
        self.n_bad = np.zeros(len(st), dtype=int)
        self.rejected = 0
        self.iw = np.array([names.index(f"{s}.omega_M") for s in model.stands])
        self.i_ref = np.array([model.schedule_index(f"{s}.omega_ref") for s in model.stands])
        self.i_uT = np.array([model.input_index(f"{s}.torque_trim") for s in model.stands])
        self.i_uw = np.array([model.input_index(f"{s}.speed_trim") for s in model.stands])
        self.loopers = []
        for j, g in enumerate(mill.gaps):
            if g.looper is None or f"{g.name}.looper_angle" not in names:
                continue
            up = st[j]
            k_up = g.looper
            self.loopers.append(dict(
                j=j, iy=names.index(f"{g.name}.looper_angle"), ip=model.schedule_index(f"{g.name}.present"),
                lp=k_up, scale=up.gear_ratio / ((1 + model.slip0[up.name]) * up.R),
                x=float(trim.x[model.index(f"{g.name}.looper_int")])))
        # the looper PIs as arrays (one entry per looper of self.loopers, in order): per run
        lps = self.loopers
        self._lp_j = np.array([lp["j"] for lp in lps], dtype=int)
        self._lp_iy = np.array([lp["iy"] for lp in lps], dtype=int)
        self._lp_ip = np.array([lp["ip"] for lp in lps], dtype=int)
        self._lp_theta_ref = np.array([lp["lp"].theta_ref for lp in lps], dtype=float)
        self._lp_Kp = np.array([lp["lp"].K_p_theta for lp in lps], dtype=float)
        self._lp_Ki = np.array([lp["lp"].K_i_theta for lp in lps], dtype=float)
        self._lp_scale = np.array([lp["scale"] for lp in lps], dtype=float)
        self.x_looper = np.array([lp.pop("x") for lp in lps], dtype=float)  # the looper PIs' integrators
        self._neg_T_max = -self.T_max
        self.x_I = np.array([trim.x[model.index(f"{s}.speed_int")] for s in model.stands], dtype=float)
        self._x_ref = trim.x.copy()
        self._ff_cache: dict = {}
        self._y_last = np.asarray(trim.x, dtype=float)[[model.index(n) for n in names]] if all(
            n in model.state_names for n in names) else np.zeros(len(names))
        self.torque_reference_trim = self.x_I + self.feedforward(trim.p, self.speed_loop)

    @property
    def x_ref(self) -> np.ndarray:
        """The set-up trim state the load feedforward is evaluated at (``trim.x`` of the constructor)."""
        return self._x_ref

    def feedforward(self, p: np.ndarray, automation_on: bool | None = None) -> np.ndarray:
        """Set-up load-torque feedforward (N m per stand) of the continuous model for the schedule ``p``.

        As ``p``'s ``speed_loop`` entry says (None; on a model whose feedforward belongs to the
        basic automation, 0 gives none), or with the automation on (True) / off (False); cached.
        """
        key = (p.tobytes(), automation_on)
        v = self._ff_cache.get(key)
        if v is None:
            v = self._ff_cache[key] = load_feedforward(self.model, p, self._x_ref, automation_on=automation_on)
        return v

    def __call__(self, y: np.ndarray, p: np.ndarray, u_ctrl: np.ndarray) -> np.ndarray:
        """One sample: torque references (N m per stand) from readings ``y``, detected schedule ``p``
        and the controller's command ``u_ctrl`` of the same sample (its speed trims enter the
        speed error, its torque trims the saturation check of the anti-windup)."""
        y = np.where(np.isfinite(y), y, self._y_last)
        w = y[self.iw]
        bad = np.abs(w - self._y_last[self.iw]) > self.jump
        if bad.any():
            self.n_bad = np.where(bad, self.n_bad + 1, 0)
            bad &= self.n_bad <= RESYNC_SAMPLES
            if bad.any():
                self.rejected += int(bad.sum())
                y = y.copy()
                y[self.iw[bad]] = self._y_last[self.iw[bad]]
        elif self.n_bad.any():  # every speed reading plausible: the counts start again
            self.n_bad = np.zeros(self.n_bad.size, dtype=int)
        self._y_last = y
        trim_w = np.zeros(self.x_I.size)
        if self._lp_j.size:  # looper angle PI -> strip speed trim of the upstream stand (one per gap)
            pres = p[self._lp_ip]
            e_th = self._lp_theta_ref - y[self._lp_iy]
            trim_w[self._lp_j] += pres * (self._lp_Kp * e_th + self.x_looper) * self._lp_scale
            self.x_looper = self.x_looper + self.dt * pres * self._lp_Ki * e_th
        ff = self.feedforward(p, self.speed_loop)  # the automation's own feedforward on the detected schedule
        if not self.speed_loop:
            return self.x_I + ff
        e = p[self.i_ref] + u_ctrl[self.i_uw] + trim_w - y[self.iw]
        T_ref = self.x_I + self.Kp * e + ff
        T_tot = T_ref + u_ctrl[self.i_uT]
        T_sat = np.minimum(np.maximum(T_tot, self._neg_T_max), self.T_max)
        self.x_I = self.x_I + self.dt * (self.Ki * e + (T_sat - T_tot) / TAU_AW)
        return T_ref


class AutomationProgram:
    """One sample of a :class:`BasicAutomation` as a CasADi function (the compiled closed loop,
    :mod:`vibctl.loop.compiled`).

    ``function(a, y, p, u) -> (a_next, T_ref, rejected)``: :meth:`BasicAutomation.__call__` on the
    state vector ``a`` (:meth:`state`: speed integrators, looper integrators, the last accepted
    readings, the implausible-reading counts), the readings ``y`` (NaN: missing), the detected
    schedule ``p`` (its feedforward evaluated as :func:`load_feedforward` does) and the
    controller's command ``u``, the same operations in the same order.

    Parameters
    ----------
    automation : the run's :class:`BasicAutomation` (its state at the first compiled sample).

    Attributes
    ----------
    function : the sample's function, built once per model (its ``cache``) and automation numbers.
    key : a digest of what ``function`` computes (its serialized form).
    """

    def __init__(self, automation: BasicAutomation):
        a = self.automation = automation
        ns, nl, ny = a.x_I.size, a.x_looper.size, a._y_last.size
        self._sizes = (ns, nl, ny, ns)
        # the function depends on the model and on the numbers below only: built once per model and numbers
        key = ("automation_sample", self._sizes, bool(a.speed_loop), float(a.dt),
               *((np.shape(v), np.asarray(v).dtype.str, np.asarray(v).tobytes()) for v in (a.iw, a.jump, a._lp_ip, a._lp_theta_ref, a._lp_iy, a._lp_Kp,
                                                  a._lp_scale, a._lp_j, a._lp_Ki, a.i_ref, a.i_uw, a.i_uT, a.Kp,
                                                  a.Ki, a._neg_T_max, a.T_max, a.x_ref)))
        hit = a.model.cache.get(key)
        if hit is None:
            import hashlib

            f = self._build()
            hit = a.model.cache[key] = (f, hashlib.sha1(f.serialize().encode()).hexdigest())
        self.function, self.key = hit

    def _build(self):
        """The sample's CasADi function (see the class docstring)."""
        import casadi as ca  # deferred: the per-sample automation does not need CasADi

        a = self.automation
        ns, nl, ny, _ = self._sizes
        S = ca.SX.sym("a", sum(self._sizes))
        y, p, u = ca.SX.sym("y", ny), ca.SX.sym("p", a.model.np_), ca.SX.sym("u", a.model.nu)
        ff = self._feedforward(ca, p)
        x_I, x_lp, y_last, n_bad = S[:ns], S[ns:ns + nl], S[ns + nl:ns + nl + ny], S[ns + nl + ny:]
        yv = ca.if_else(ca.fabs(y) < np.inf, y, y_last)  # a missing (or infinite) reading: the last one
        yv = ca.vertcat(*[yv[i] for i in range(ny)])
        iw = [int(i) for i in a.iw]
        w = yv[iw]
        bad = ca.fabs(w - y_last[iw]) > ca.DM(a.jump)
        n_bad_n = ca.if_else(bad, n_bad + 1, 0)
        bad = bad * (n_bad_n <= RESYNC_SAMPLES)
        rejected = ca.sum1(bad)
        w_ok = ca.if_else(bad, y_last[iw], w)
        for j, i in enumerate(iw):
            yv[i] = w_ok[j]
        trim_w = [ca.SX(0)] * ns
        x_lp_n = x_lp
        if nl:
            pres = p[[int(i) for i in a._lp_ip]]
            e_th = ca.DM(a._lp_theta_ref) - yv[[int(i) for i in a._lp_iy]]
            v = pres * (ca.DM(a._lp_Kp) * e_th + x_lp) * ca.DM(a._lp_scale)
            for m, j in enumerate(a._lp_j):
                trim_w[int(j)] = trim_w[int(j)] + v[m]
            x_lp_n = x_lp + a.dt * pres * ca.DM(a._lp_Ki) * e_th
        trim_w = ca.vertcat(*trim_w)
        if not a.speed_loop:
            T_ref, x_I_n = x_I + ff, x_I
        else:
            e = p[[int(i) for i in a.i_ref]] + u[[int(i) for i in a.i_uw]] + trim_w - yv[iw]
            T_ref = x_I + ca.DM(a.Kp) * e + ff
            T_tot = T_ref + u[[int(i) for i in a.i_uT]]
            T_sat = ca.fmin(ca.fmax(T_tot, ca.DM(a._neg_T_max)), ca.DM(a.T_max))
            x_I_n = x_I + a.dt * (ca.DM(a.Ki) * e + (T_sat - T_tot) / TAU_AW)
        return ca.Function("automation_sample", [S, y, p, u],
                           [ca.vertcat(x_I_n, x_lp_n, yv, n_bad_n), T_ref, rejected],
                           ["a", "y", "p", "u"], ["a_next", "T_ref", "rejected"])

    def _feedforward(self, ca, p):
        """:meth:`BasicAutomation.feedforward` of the schedule ``p`` (SX) as :func:`load_feedforward`
        evaluates it: the model's outputs at the set-up state, no input, the speed-loop entry set."""
        a = self.automation
        model = a.model
        isl = model.schedule_index("speed_loop")
        x = np.array(a.x_ref, dtype=float).copy()
        direct = f"{model.stands[0]}.setup_feedforward" in model.output_names
        on = 1.0 if a.speed_loop else 0.0
        if direct:
            rows = [model.output_index(f"{s}.setup_feedforward") for s in model.stands]
        else:
            on = 0.0
            for s in model.stands:
                x[model.index(f"{s}.speed_int")] = 0.0
            rows = [model.output_index(f"{s}.torque_ref") for s in model.stands]
        p2 = ca.vertcat(*[p[i] if i != isl else ca.SX(on) for i in range(model.np_)])
        return model.y(ca.DM(x), ca.DM.zeros(model.nu), p2, 0)[rows]

    def state(self) -> np.ndarray:
        """The automation's state as the vector ``a`` of :attr:`function`."""
        a = self.automation
        return np.concatenate([a.x_I, a.x_looper, a._y_last, a.n_bad.astype(float)])

    def finish(self, s: np.ndarray, rejected: int) -> None:
        """After the compiled samples: the state ``s`` written back and the rejected readings counted."""
        a = self.automation
        ns, nl, ny, _ = self._sizes
        a.x_I, a.x_looper = s[:ns].copy(), s[ns:ns + nl].copy()
        a._y_last, a.n_bad = s[ns + nl:ns + nl + ny].copy(), np.round(s[ns + nl + ny:]).astype(int)
        a.rejected += int(rejected)
