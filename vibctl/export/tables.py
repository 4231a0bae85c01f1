"""The design an exported controller carries: gain-scheduled LQR tables and the EKF set-up.

The Python LQR redesigns its gain when the strip-presence configuration changes
(trim + Riccati equation at run time).  A drive controller cannot solve a trim; the
export designs ahead, for every configuration the pass goes through, with the Python
controller's own scheduling logic run over the schedules of the pass (``scenario``)
and of the other standard events of the preset (``steady``, ``bite``, ``tail-out``,
``impact``).  A configuration outside the table keeps the previous gain at run time
and reports ``fallback`` (the Python controller's behaviour when a redesign fails).

Every matrix here is read out of the Python controller's own run-time law
(:meth:`~vibctl.controllers.lqr.LQRController.export_description`: the one-product form ``M``
of the gain law, the anti-windup column ``Bc``, the feedforward observer), so the C tables are
the Python design, bit for bit.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from vibctl.loop.contracts import Context
from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import RunSpanWarning, get_scenario
from vibctl.export.numerics import LawSizes
from vibctl.loop.simulate import simulate
from vibctl.controllers.lqr import DriveLimit, flag_indices, LQRController, SCHEDULE_DEBOUNCE

__all__ = ["ConfigTable", "LQRTables", "lqr_tables", "run_context", "drive_limit"]

STANDARD_PASSES = ("steady", "bite", "tail-out", "impact")


class _Probe:
    """Records the :class:`Context` :func:`vibctl.loop.simulate.simulate` builds, and applies nothing."""

    measurement_only = True

    def __init__(self, speed_loop: bool):
        self.name, self.speed_loop, self.ctx = "probe", speed_loop, None

    def reset(self, ctx):
        self.ctx = ctx
        self._u = np.zeros(ctx.model.nu)

    def __call__(self, obs):
        return self._u


def run_context(model, scenario, dt: float, controller, conditions: str = "ideal", seed: int = 0) -> Context:
    """The :class:`Context` :func:`vibctl.loop.simulate.simulate` gives a controller on ``scenario``.

    Taken from a one-sample run, so that the initial (under field conditions: detected)
    schedule, its trim, the delays and the basic automation are exactly the simulator's.
    """
    probe = _Probe(controller.speed_loop)
    kw = {} if conditions == "ideal" else {"conditions": conditions}
    with warnings.catch_warnings():  # one sample on purpose: the run ends before the scenario's events
        warnings.simplefilter("ignore", RunSpanWarning)
        simulate(model, scenario, probe, dt=dt, duration=dt, seed=seed, **kw)
    return probe.ctx


@dataclass
class ConfigTable:
    """One gain-scheduled configuration (arrays padded to the table's sizes)."""

    flags: np.ndarray  # 0/1 strip-presence flags (the schedule key)
    nc: int  # controller states in use
    active: np.ndarray  # 0/1 per plant state: part of this design
    M: np.ndarray
    Bc: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ffL: np.ndarray
    ffH: np.ndarray
    ffW: np.ndarray
    Kw: np.ndarray
    has_ff: float
    Sd: np.ndarray
    delay: float
    Sel: np.ndarray
    ref_target: np.ndarray
    u_off_target: np.ndarray
    inputs: tuple
    trim_p: np.ndarray  # schedule the design was made at
    trim_x: np.ndarray  # its trim state (the estimator's restart point in this configuration)
    live: np.ndarray  # per plant input 0/1: 0 for an input held at zero (a looper of a gap without strip)
    torque_rows: np.ndarray = None  # positions in `inputs` of the motor-torque trims
    torque_stands: np.ndarray = None  # their stands (index in model.stands)
    q_start: int = -1  # first controller state of the input integrals (one per input), -1: none


@dataclass
class LQRTables:
    sizes: LawSizes
    configs: list  # ConfigTable, the initial configuration first
    flag_index: np.ndarray  # schedule rows of the flags
    debounce: int
    a_ref: float
    state_scale: np.ndarray
    x0: np.ndarray  # initial trim state
    p0: np.ndarray  # initial schedule
    ctx: Context = None  # the run context the design was made in
    comp_delay: bool = False
    bite_twist: np.ndarray = None  # per flag: the twist's state row snapped to the new trim when it rises, -1: none


def _designs_over(ctrl, ctx, P) -> None:
    """Run the controller's own rescheduling over the schedule columns ``P`` (no plant)."""
    for k in range(P.shape[1]):
        ctrl.reschedule(P[:, k], ctx.trim.x)


def lqr_tables(model, ctrl_factory, scenario_name: str, dt: float, conditions: str = "ideal") -> LQRTables:
    """Design tables of an LQR controller (``ctrl_factory()`` makes a fresh Python controller).

    Raises
    ------
    ParameterError
        For LQR options the generated runtime does not carry (``reference="washout"``,
        an internal model).
    """
    ctrl = ctrl_factory()
    if not isinstance(ctrl, LQRController):
        raise ParameterError(f"controller {ctrl.name!r} is not an LQR design")
    if ctrl.reference != "trim":
        raise ParameterError(f"export supports reference='trim' only (got {ctrl.reference!r})")
    if ctrl.internal_model:
        raise ParameterError("export does not support the LQR internal model (internal_model=True)")
    sc = get_scenario(scenario_name)
    ctx = run_context(model, sc, dt, ctrl, conditions)
    ctrl.reset(ctx)
    by_cfg = {}  # cfg tuple -> design, the pass's own first
    order = []
    if ctrl.schedule:
        for name in (scenario_name,) + tuple(n for n in STANDARD_PASSES if n != scenario_name):
            other = get_scenario(name)
            try:
                other.check(model)
            except ParameterError:
                continue
            c2 = ctrl_factory()
            c2.share_designs(ctrl)  # share the design cache: one design per operating point
            octx = ctx if name == scenario_name else run_context(model, other, dt, c2, conditions)
            c2.reset(octx)
            _designs_over(c2, octx, other.schedule(model, other.times(dt)))
            for cfg, d in c2.designs_by_configuration.items():
                if cfg not in by_cfg:
                    by_cfg[cfg] = d
                    order.append(cfg)
    cfg0 = ctrl.active_configuration
    if cfg0 not in by_cfg:
        by_cfg[cfg0] = ctrl.design
        order.append(cfg0)
    order.remove(cfg0)
    order.insert(0, cfg0)
    by_cfg[cfg0] = ctrl.designs_by_configuration[cfg0]
    # read the runtime matrices out of the controller
    acts = []
    for cfg in order:
        law = ctrl.export_description(by_cfg[cfg])
        d = law.design
        n = d.n_active
        acts.append((cfg, d, law.M.copy(), law.Bc.copy(), law.nc, law.Kw,
                     law.delayed_command, law.ref_target.copy(), law.u_off_target.copy(), n, law))
    a_ref = ctrl.export_description().a_ref
    nx, nu, ns = model.nx, model.nu, len(model.stands)
    m = max(len(a[1].inputs) for a in acts)
    nc = max(max(a[4] for a in acts), 1)
    nw = max(max((a[1].ff_W.shape[0] if a[1].ff_W is not None else 0) for a in acts), 1)
    sizes = LawSizes(nx, nu, ns, m, nc, nw)
    configs = []
    for cfg, d, M, Bc, nci, Kw, sd, ref_t, uo_t, n, law in acts:
        mi = len(d.inputs)
        Mp = np.zeros((m + nc, nx + nc))
        cols = np.concatenate([d.state_index, nx + np.arange(nci)])
        rows = np.concatenate([np.arange(mi), m + np.arange(nci)])
        Mp[np.ix_(rows, cols)] = M
        Bp = np.zeros((nc, m))
        Bp[:nci, :mi] = Bc
        lo = np.zeros(m)
        hi = np.zeros(m)
        lo[:mi], hi[:mi] = d.lo, d.hi
        ffL, ffH, ffW, Kwp = np.zeros((nw, ns)), np.zeros((ns, nw)), np.zeros((nw, nw)), np.zeros((m, nw))
        has_ff = 0.0
        if d.ff_W is not None:
            k = d.ff_W.shape[0]
            ffL[:k], ffH[:, :k], ffW[:k, :k], Kwp[:mi, :k] = d.ff_L, d.ff_H, d.ff_W, Kw
            has_ff = 1.0
        Sd = np.zeros((m, nc))  # the delayed-command block (used with a delay or a computation delay)
        Sd[np.arange(sd.stop - sd.start), np.arange(sd.start, sd.stop)] = 1.0
        Sel = np.zeros((nu, m))
        Sel[d.input_index, np.arange(mi)] = 1.0
        active = np.zeros(nx)
        active[d.state_index] = 1.0
        live = np.ones(nu)
        live[d.input_index[LQRController.held_inputs(model, d)]] = 0.0
        configs.append(ConfigTable(flags=np.array(cfg, dtype=int), nc=nci, active=active, M=Mp, Bc=Bp, lo=lo, hi=hi,
                                   ffL=ffL, ffH=ffH, ffW=ffW, Kw=Kwp, has_ff=has_ff, Sd=Sd, delay=float(d.delay),
                                   Sel=Sel, ref_target=ref_t, u_off_target=uo_t, inputs=d.inputs, trim_p=d.trim.p.copy(),
                                   trim_x=d.trim.x.copy(), live=live,
                                   torque_rows=np.array(law.torque_rows, dtype=int),
                                   torque_stands=np.array(law.torque_stands, dtype=int),
                                   q_start=(law.input_integrals.start
                                            if law.input_integrals.stop > law.input_integrals.start else -1)))
    return LQRTables(sizes=sizes, configs=configs, flag_index=flag_indices(model).copy(), debounce=SCHEDULE_DEBOUNCE,
                     a_ref=float(a_ref), state_scale=np.asarray(model.state_scale, dtype=float),
                     x0=ctx.trim.x.copy(), p0=ctx.trim.p.copy(), ctx=ctx,
                     comp_delay=bool(getattr(ctx, "comp_delay_steps", 0)),
                     bite_twist=LQRController.bite_twist_rows(model))


def drive_limit(model, tables: LQRTables, y_names) -> DriveLimit | None:
    """The :class:`~vibctl.controllers.lqr.DriveLimit` the Python controller makes in the run
    context of ``tables`` with the readings ``y_names`` (its limits, current-loop model and margins
    are the exported C's drive-limit tables), or ``None`` where it makes none: no basic automation's
    torque in the observation (ideal conditions), a stand's motor torque not read, or no design with
    a motor-torque trim."""
    ctx = tables.ctx
    names = tuple(y_names)
    if getattr(ctx, "automation", None) is None or not all(f"{s}.motor_torque" in names for s in model.stands):
        return None
    if not any(len(cf.torque_rows) for cf in tables.configs):
        return None
    return DriveLimit(model, float(ctx.dt), int(getattr(ctx, "meas_delay_steps", 0) or 0), names)
