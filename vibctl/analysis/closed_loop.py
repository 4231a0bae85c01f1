"""Analysis on top of the designs: operating points of a scenario, the linearization document with
open- or closed-loop modes, and the closed loop of a design as a python-control system.

A disturbance-to-shaft-torque Bode plot of a design in three lines:

>>> import control
>>> from vibctl.plant.model import build_model
>>> from vibctl.plant.presets import load_preset
>>> cl = closed_loop(build_model(load_preset("csp-f3")), "lqr-drive",
...                  inputs=["F3.load_torque_dist"], outputs=["F3.shaft_torque"])
>>> cl.name, cl.input_labels, cl.output_labels, cl.dt
('csp-f3 lqr-drive closed loop', ['F3:load_torque_dist'], ['F3:shaft_torque'], 0.001)
>>> # control.bode_plot(cl)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.trim import trim
from vibctl.registry import make_controller, parse_controller_spec
from vibctl.loop.contracts import Context
from vibctl.controllers.lqg_design import block_layout, output_feedback_loop, output_feedback_modes
from vibctl.controllers.lqr_design import zoh, closed_loop_matrix, torsional_mode_cl, active_states
from vibctl.plant.linearize import Mode, select_indices, linearize, modes, signal_label
from vibctl.plant.model import DRIVE_TRAIN_STATES
from vibctl.controllers.lqr import closed_loop_modes
from vibctl.analysis.margins import input_disk_margin

__all__ = ["linearize_document", "drive_train_modes", "DRIVE_TRAIN_MODE_STATES", "operating_point", "closed_loop", "torsional_damping", "nmpc_feedback_gain",
           "nmpc_closed_loop", "nmpc_input_disk_margin", "nmpc_modes", "nmpc_output_feedback_loop", "nmpc_output_feedback_modes",
           "nmpc_torsional_mode", "damping_grid", "DampingGrid"]


def operating_point(model, scenario="steady", at: float | None = None):
    """The trim of ``model`` in the strip configuration of ``scenario`` at time ``at``.

    Parameters
    ----------
    model : from :func:`vibctl.plant.model.build_model`.
    scenario : name, file or :class:`~vibctl.loop.scenarios.Scenario`.
    at : time in s on the scenario clock, within the scenario's run (default its
        first sample), e.g. after a tail-out to analyse the post-event mill.

    Returns
    -------
    vibctl.plant.trim.Trim
    """
    sc = get_scenario(scenario)
    sc.check(model)
    if at is None:
        return trim(model, sc.initial_schedule(model))
    if isinstance(at, bool) or not isinstance(at, (int, float, np.integer, np.floating)):
        raise TypeError(f"at must be a time in s, got {type(at).__name__} {at!r}")
    t_end = sc.t_start + sc.duration
    if not (np.isfinite(at) and sc.t_start <= at <= t_end):
        raise ParameterError(f"--at {at!r} s is outside scenario {sc.name}: valid [{sc.t_start:g}, {t_end:g}] s "
                             "(scenario clock)")
    return trim(model, sc.schedule(model, [float(at)])[:, 0])


def _controller(spec):
    name, _ = parse_controller_spec(spec)
    ctrl, _ = make_controller(spec)
    return name.partition("+")[0], ctrl


def _with_ekf(spec: str) -> bool:
    return parse_controller_spec(spec)[0].endswith("+ekf")


def _linear_design_check(base: str, spec: str, conditions: str = "ideal", dt: float | None = None):
    nmpc_ekf = _is_nmpc(base) and _with_ekf(spec)
    if not (base in ("none", "pi") or base.startswith("lqr-") or base == "nmpc-drive" or nmpc_ekf):
        raise ParameterError(
            f"--controller {spec}: no linear closed loop to analyse (nonlinear MPC); "
            "closed-loop modes are available for none, pi, lqr-drive, lqr-tension, lqr-combined, nmpc-drive "
            "(and every +ekf variant, nmpc-tension+ekf too)")
    if conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={conditions!r}; valid: ideal, field")
    if base == "nmpc-drive" and not nmpc_ekf and conditions != "ideal":
        # without the estimator the NMPC's linearized law is analysed as state feedback without delays
        raise ParameterError(f"--controller {spec}: the NMPC's linearized loop without an estimator is the ideal "
                             f"state-feedback loop; use --conditions ideal (or {spec.partition(':')[0]}+ekf "
                             "for the loop with the estimator and the field delays)")
    if conditions == "field" and base not in ("none", "pi") and not parse_controller_spec(spec)[0].endswith("+ekf"):
        # the same refusal as a field run's (vibctl.loop.simulate): no true state to feed back
        name, colon, settings = spec.partition(":")
        raise ParameterError(f"{spec} reads the true state; under --conditions field use "
                             f"{name}+ekf{colon}{settings} (or a measurement-only controller: none, pi)")
    if dt is not None:  # the estimator's sample-time limit, as a run's estimator refuses it (MillEKF.reset)
        _, est = make_controller(spec)
        check_dt = getattr(est, "check_dt", None)
        if check_dt is not None:
            check_dt(dt)


def _with_speed_loop(model, tr, on: bool):
    """The operating point with the speed loops open (``none``): re-trimmed, so the motor torque
    is held as a constant reference."""
    if on:
        return tr
    p = tr.p.copy()
    p[model.schedule_index("speed_loop")] = 0.0
    return trim(model, p)


def _output_feedback_modes(model, tr, controller_name, dt, conditions, margin: bool = True, plant=None):
    """Modes of the linear output-feedback loop of an ``lqr-*+ekf`` design, torsional modes marked,
    its disk margin at the drives' torque inputs (:func:`input_disk_margin`) and the loop itself
    (:func:`~vibctl.controllers.lqg_design.output_feedback_loop`).

    ``plant``: a :class:`~vibctl.plant.linearize.Linearization` of another plant (model mismatch:
    the design and its estimator stay those of ``model`` at ``tr``).

    Under ``field`` the loop holds one sample of measurement and one of computation delay
    (:func:`vibctl.controllers.lqg_design.output_feedback_loop`); the basic automation's speed
    PI is the design model's (continuous) one.  A stand's torsional mode is the loop's
    continuation of the design's torsional mode (with the nominal model the loop's
    eigenvalues are the LQR's and the Kalman filter's: separation), so estimator, observer
    and filter modes are never marked.
    """
    field = conditions == "field"
    ctrl, est = make_controller(controller_name)
    D = 1 if field else 0
    ctx = Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=D, comp_delay_steps=D)
    ctrl.reset(ctx)
    d = ctrl.design
    loop = output_feedback_loop(model, d, meas_delay_steps=D, comp_delay_steps=D,
                                feedforward_lead=ctrl.feedforward_lead, tuning=est.tuning, plant=plant)
    ms = output_feedback_modes(loop, (0.1, 0.5 / dt), stands=model.stands)
    dm = input_disk_margin(loop.A, loop.plant_input, loop.Cu, d.inputs, loop.dt) if margin else None
    marks = {}
    for s in model.stands:
        sf = torsional_mode_cl(d, s)
        if np.isfinite(sf.freq_hz) and ms:
            k = min(range(len(ms)), key=lambda i: abs(ms[i].eigenvalue - sf.eigenvalue))
            if 5.0 <= ms[k].freq_hz <= 60.0:
                marks[k] = s
    return ms, marks, dm, loop


#: the states of a drive-train option by the mode they carry: ``shaft`` (the second shaft mode of a
#: three-inertia train) and ``torque_loop`` (a second-order torque loop's own pair)
DRIVE_TRAIN_MODE_STATES = {"shaft": ("motor_twist", "omega_S"), "torque_loop": ("motor_torque_rate",)}


def _state_share(m: Mode, names, wanted) -> float:
    """The participation |w_i v_i| (normalised to sum 1) of the states ``wanted`` in mode ``m``."""
    part = np.abs(np.conj(m.left) * m.right)
    part = part / part.sum()
    return float(sum(part[i] for i, n in enumerate(names) if n in wanted))


def drive_train_modes(ms, names, open_ms, open_names, stands) -> list[dict]:
    """Per stand and drive-train option of the plant, the loop's mode that carries it.

    ``ms`` are the loop's modes on the state ``names``, ``open_ms`` the plant's own (open-loop: its
    basic automation only) on ``open_names``. A mode carries a stand's option when its states
    (:data:`DRIVE_TRAIN_MODE_STATES`) take the largest participation among the oscillatory modes;
    an option whose pair is real in the plant (an overdamped torque loop) or in the loop is left out.

    Returns
    -------
    list of dict
        ``{"stand", "kind", "freq_hz", "zeta", "participation", "open_loop_freq_hz", "open_loop_zeta"}``.
    """
    out = []
    for s in stands:
        for kind, states in DRIVE_TRAIN_MODE_STATES.items():
            wanted = {f"{s}.{n}" for n in states}
            if not wanted & set(open_names):
                continue
            shares = [_state_share(m, names, wanted) for m in ms]
            o_shares = [_state_share(m, open_names, wanted) for m in open_ms]
            if not shares or not o_shares or max(shares) < 0.05 or max(o_shares) < 0.05:
                continue  # not oscillatory (a real pair) in the loop or in the plant
            m, mo = ms[int(np.argmax(shares))], open_ms[int(np.argmax(o_shares))]
            out.append({"stand": s, "kind": kind, "freq_hz": m.freq_hz, "zeta": m.zeta,
                        "participation": max(shares), "open_loop_freq_hz": mo.freq_hz, "open_loop_zeta": mo.zeta})
    return out


def _torsional_marks(ms, stands) -> dict:
    """Per stand, the 5-60 Hz mode with the largest participation of its twist (index -> stand)."""
    marks = {}
    for s in stands:
        cand = [i for i, m in enumerate(ms) if 5.0 <= m.freq_hz <= 60.0 and m.twist_participation.get(s, 0.0) > 0]
        if cand:
            marks[max(cand, key=lambda i: ms[i].twist_participation[s])] = s
    return marks


def _state_feedback_input_maps(d, lin, washout_s):
    """The discrete state-feedback loop ``Acl`` (as :func:`closed_loop_matrix`), where the applied
    design inputs enter it (``Bu``, the plant rows) and the applied inputs as a map of its state (``Cu``)."""
    Acl, _ = closed_loop_matrix(d, washout_s)
    n, N, m = d.n_active, Acl.shape[0], d.K.shape[0]
    idx = d.state_index
    _, Bd = zoh(lin.A[np.ix_(idx, idx)], lin.B[np.ix_(idx, d.input_index)], d.dt)
    Bu = np.zeros((N, m))
    Bu[:n] = Bd
    Cu = np.zeros((m, N))
    nzd = d.K.shape[1]
    if d.delay:
        Cu[:, d.blocks["u_prev"]] = np.eye(m)
    else:
        Cu[:, :nzd] = -d.K
        if washout_s:
            Cu[:, nzd:] = d.block("x")
    return Acl, Bu, Cu


def linearize_document(model, scenario_name="steady", controller_name=None, dt=1e-3, at: float | None = None,
                       conditions="ideal", plant_overrides=None) -> dict:
    """The ``vibctl linearize --json`` document (see docs/contract.md).

    With an ``lqr-*+ekf`` controller the modes are those of the output-feedback loop
    (estimator and, under ``conditions="field"``, both one-sample delays included); with
    ``nmpc-drive`` those of its fast-path gain at the trim as ideal state feedback
    (:func:`nmpc_closed_loop`: no estimator, no delays; the document's ``loop`` says so).

    Parameters
    ----------
    model : plant.
    scenario_name : scenario (name, file or object) whose schedule sets the operating point.
    controller_name : controller spec for closed-loop modes (``None``: open loop).
    dt : controller sample time in s.
    at : scenario-clock time of the operating point (default the first sample).
    conditions : ``"ideal"`` or ``"field"`` (delays in the output-feedback loop).
    plant_overrides : dict ``NAME -> value`` (``--plant-set``): the loop is the design (on ``model``)
        on this plant (its linearization at its own trim under the same schedule); the document's
        ``A``..``D``, ``states`` and open-loop modes are the plant's, ``drive_train_modes`` reports
        the loop's mode of each drive-train option the plant has (:func:`drive_train_modes`).
        Closed loops of ``none``, ``pi`` and the ``+ekf`` designs only.
    """
    from vibctl.loop.simulate import plant_model  # deferred: the run layer's cache of plants

    plant = plant_model(model, plant_overrides)
    tr = operating_point(model, scenario_name, at)
    tr_p = tr if plant is model else operating_point(plant, scenario_name, at)
    lin = linearize(plant, tr_p)
    dm = loop = torsional = None
    # the true plant of the loop (None: the design model's own); given explicitly when the plant has
    # drive-train states, so that the loop's state names come back for drive_train_modes
    has_dt = any(n.split(".", 1)[1] in DRIVE_TRAIN_STATES for n in plant.state_names)
    lin_loop = None if plant is model and not has_dt else lin
    loop_names = lin.state_names
    if controller_name:
        base, ctrl = _controller(controller_name)
        _linear_design_check(base, controller_name, conditions, dt)
        if plant is not model and not (base in ("none", "pi") or _with_ekf(controller_name)):
            raise ParameterError(f"--controller {controller_name} with --plant-set: the loop on a changed plant is "
                                 "analysed for none, pi and the +ekf designs (they act on readings only)")
        if not ctrl.speed_loop:
            tr = _with_speed_loop(model, tr, False)
            tr_p = tr if plant is model else _with_speed_loop(plant, tr_p, False)
            lin = linearize(plant, tr_p)
            lin_loop = None if plant is model and not has_dt else lin
        marks = None
        if base in ("none", "pi"):
            ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
        elif _is_nmpc(base) and _with_ekf(controller_name):  # with the estimator (nmpc_output_feedback_loop)
            from vibctl.controllers.lqg_design import output_feedback_modes as _of_modes

            nl = nmpc_output_feedback_loop(controller_name, model, tr, dt, conditions, plant=lin_loop)
            ms = _of_modes(nl, (0.1, 0.5 / dt), stands=model.stands)
            if lin_loop is not None:
                loop_names = nl.names
            dm = nmpc_input_disk_margin(nl)
            tm, share = nmpc_torsional_mode(controller_name, model, tr, dt, conditions, plant=lin_loop)
            loop = ("output feedback: the NMPC's fast-path gain at the trim on the EKF's steady-state Kalman "
                    "filter" + (", one sample each of measurement and computation delay" if conditions == "field"
                                else ", no delays"))
            marks = {}
            if tm is not None:
                torsional = {"stand": tm.stand, "freq_hz": tm.freq_hz, "zeta": tm.zeta, "energy_share": share,
                             "pole": "pair" if tm.eigenvalue.imag else "real"}
                if tm.eigenvalue.imag and ms:
                    k = min(range(len(ms)), key=lambda i: abs(ms[i].eigenvalue - tm.eigenvalue))
                    if abs(ms[k].eigenvalue - tm.eigenvalue) < 1e-6 * abs(tm.eigenvalue):
                        marks[k] = tm.stand
        elif base == "nmpc-drive":  # its fast-path gain at the trim, as state feedback (nmpc_closed_loop)
            ms, loop_names = nmpc_modes(ctrl, model, tr, dt), None
            loop = "state feedback (ideal): the NMPC's fast-path gain at the trim"
        elif parse_controller_spec(controller_name)[0].endswith("+ekf"):
            ms, marks, dm, of_loop = _output_feedback_modes(model, tr, controller_name, dt, conditions,
                                                            plant=lin_loop)
            loop_names = loop_names if lin_loop is None else of_loop.names
        else:
            ctrl.reset(Context(model=model, trim=tr, dt=dt))
            ms, loop_names = closed_loop_modes(ctrl, model, tr, dt), None  # (a state-feedback loop's own names)
            d = ctrl.design_at(model, tr, dt)
            wo = ctrl.washout_s if ctrl.reference == "washout" else None
            dm = input_disk_margin(*_state_feedback_input_maps(d, d.lin, wo), d.inputs, d.dt)
    else:
        marks = None
        ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
    if marks is None:
        marks = _torsional_marks(ms, model.stands)
    dtm = None
    if (plant is not model or has_dt) and loop_names is not None:
        open_ms = modes(lin.A, lin.state_names, 0.1, 0.5 / dt, stands=lin.stands)
        dtm = drive_train_modes(ms, loop_names, open_ms, lin.state_names, model.stands)
    tr = tr_p  # the document's trim and matrices are the plant's
    o = tr.outputs
    mill = plant.mill
    trim_doc = {
        "stands": {s: {"rolling_force_N": o[f"{s}.rolling_force"], "shaft_torque_Nm": o[f"{s}.shaft_torque"],
                       "motor_torque_Nm": o[f"{s}.motor_torque"], "omega_L_rad_s": o[f"{s}.omega_L"],
                       # roll peripheral speed R w_L, the power through the spindle T_shaft w_L, and the
                       # force formula's value before the set-up adaptation coefficient
                       "rolling_velocity_m_s": mill.stand(s).R * o[f"{s}.omega_L"],
                       "rolling_power_W": o[f"{s}.shaft_torque"] * o[f"{s}.omega_L"],
                       "rolling_force_raw_N": o[f"{s}.rolling_force_raw"],
                       "force_adapt": mill.stand(s).force_adapt}
                   for s in model.stands},
        "strip_grade": mill.strip_grade,
        "gaps": {g: {"tension_Pa": o[f"{g}.tension"]} for g in model.gaps},
        "residual": tr.residual,
    }
    return {
        "preset": model.mill.name,
        "trim": trim_doc,
        "states": list(lin.state_names),
        "inputs": list(lin.input_names),
        "outputs": list(lin.output_names),
        "A": lin.A, "B": lin.B, "C": lin.C, "D": lin.D,
        "disturbances": list(lin.disturbance_names), "Bw": lin.Bw, "Dw": lin.Dw,
        "at_s": at,
        "conditions": conditions,
        "modes": [dict({"freq_hz": m.freq_hz, "zeta": m.zeta, "stand": marks.get(i, m.stand),
                        "participation": float(m.twist_participation.get(marks.get(i, m.stand), 0.0))},
                       **({"torsional": True} if i in marks else {})) for i, m in enumerate(ms)],
        **({"loop": loop} if loop is not None else {}),
        # an nmpc-*+ekf design: the pivot's torsional mode (nmpc_torsional_mode), a real pole when overdamped
        **({"torsional_mode": torsional} if torsional is not None else {}),
        # the LQR loops broken at the controlled drives' torque inputs (input_disk_margin)
        **({"disk_margin": dm} if dm is not None else {}),
        # the design on a changed plant (--plant-set): what was changed, the modes of its drive-train options
        **({"plant_overrides": {str(k): v for k, v in (plant_overrides or {}).items()}, "drive_train_modes": dtm}
           if dtm is not None else {}),
    }


def closed_loop(model, controller="pi", scenario="steady", at: float | None = None, dt: float = 1e-3,
                inputs=None, outputs=None, conditions: str = "ideal"):
    """The closed loop of a design at an operating point as a named ``control.StateSpace``.

    Inputs are the disturbances (``S.load_torque_dist`` in N m, ``S.rolling_force_dist``
    in N) followed by the plant's trim inputs as additive input disturbances
    (``S.torque_trim`` ...); outputs are the plant's outputs (``S.shaft_torque`` ...).

    Parameters
    ----------
    model : plant.
    controller : spec (``"pi"``, ``"lqr-drive:q=0.3"``, ...): ``none`` and ``pi`` give the
        continuous-time plant with its basic automation, an LQR design the discrete
        loop at ``dt`` (plant ZOH-sampled, controller states included, reference =
        the trim; gain scheduling and disturbance feedforward are not part of the
        linear loop), an ``lqr-*+ekf`` design its output-feedback loop (plant, estimator,
        tooth-line feedforward of the estimated disturbance and, under ``field``, one
        sample each of measurement and computation delay:
        :func:`vibctl.controllers.lqg_design.output_feedback_loop`); its disturbance inputs act
        on the plant only, unknown to the estimator (in a simulation under ``ideal``
        conditions the estimator knows the schedule, so a scheduled force change is not
        an unknown disturbance there).
    scenario, at : operating point (see :func:`operating_point`).
    dt : controller sample time in s.
    inputs, outputs : vibctl names to keep (``.`` or ``:`` separated), default all.
    conditions : ``"ideal"`` or ``"field"`` (the delays of an output-feedback loop).

    Returns
    -------
    control.StateSpace
        Named ``"<preset> <controller> closed loop"``; states carry the vibctl names,
        input and output labels use ``:`` for their ``.`` (python-control refuses ``.``
        there: in ``interconnect`` it separates system and signal).
    """
    import control  # deferred: python-control takes ~2 s to import

    if isinstance(controller, str):
        spec = controller
        base, ctrl = _controller(controller)
    else:
        raise TypeError(f"controller must be a spec string such as 'lqr-drive', got {type(controller).__name__}")
    _linear_design_check(base, spec, conditions, dt)
    if _is_nmpc(base):
        raise ParameterError(f"controller {spec}: no state-space closed loop of an NMPC design here; its modes: "
                             "torsional_damping, linearize_document (vibctl linearize --controller)")
    tr = _with_speed_loop(model, operating_point(model, scenario, at), ctrl.speed_loop)
    lin = linearize(model, tr)
    in_names = list(lin.disturbance_names) + list(lin.input_names)
    Bext = np.hstack([lin.Bw, lin.B])
    Dext = np.hstack([lin.Dw, lin.D])
    io = select_indices(lin.output_names, outputs, "output")
    ii = select_indices(in_names, inputs, "input")
    labels = dict(inputs=[signal_label(in_names[i]) for i in ii], outputs=[signal_label(lin.output_names[i]) for i in io],
                  name=f"{model.mill.name} {spec} closed loop")
    if base in ("none", "pi"):
        return control.ss(lin.A, Bext[:, ii], lin.C[io], Dext[np.ix_(io, ii)],
                          states=list(lin.state_names), **labels)
    idx_in = ii
    if parse_controller_spec(spec)[0].endswith("+ekf"):
        return _output_feedback_closed_loop(model, spec, tr, lin, Bext, Dext, io, idx_in, dt, conditions, labels)
    ctrl.reset(Context(model=model, trim=tr, dt=dt))
    d = ctrl.design_at(model, tr, dt)
    wo = ctrl.washout_s if ctrl.reference == "washout" else None
    Acl, znames = closed_loop_matrix(d, wo)
    n, nz_all = d.n_active, Acl.shape[0]
    idx = d.state_index
    _, Bw_d = zoh(lin.A[np.ix_(idx, idx)], Bext[np.ix_(idx, ii)], d.dt)
    Bcl = np.zeros((nz_all, len(ii)))
    Bcl[:n] = Bw_d
    # applied command on the design inputs: -K z (+ K_x r with a washout reference), or the
    # delayed / filtered command held in the u_prev block
    nzd = d.K.shape[1]
    G = np.zeros((d.K.shape[0], nz_all))
    if d.delay:
        G[:, d.blocks["u_prev"]] = np.eye(d.K.shape[0])
    else:
        G[:, :nzd] = -d.K
        if wo:
            G[:, nzd:] = d.block("x")
    Cx = np.zeros((len(io), nz_all))
    Cx[:, :n] = lin.C[np.ix_(io, idx)]
    Cx += lin.D[np.ix_(io, d.input_index)] @ G
    Dcl = Dext[np.ix_(io, ii)]
    return control.ss(Acl, Bcl, Cx, Dcl, d.dt, states=list(znames), **labels)


def _output_feedback_closed_loop(model, spec, tr, lin, Bext, Dext, io, ii, dt, conditions, labels):
    """The output-feedback loop of ``spec`` with the disturbance / input-disturbance columns and
    the plant outputs (the disturbances act on the plant only: the estimator has to estimate them)."""
    import control  # deferred: python-control takes ~2 s to import

    D = 1 if conditions == "field" else 0
    ctrl, est = make_controller(spec)
    ctrl.reset(Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=D, comp_delay_steps=D))
    d = ctrl.design
    loop = output_feedback_loop(model, d, meas_delay_steps=D, comp_delay_steps=D,
                                feedforward_lead=ctrl.feedforward_lead, tuning=est.tuning)
    N, n, idx = loop.A.shape[0], d.n_active, d.state_index
    _, Bw_d = zoh(lin.A[np.ix_(idx, idx)], Bext[np.ix_(idx, ii)], d.dt)
    B = np.zeros((N, len(ii)))
    B[:n] = Bw_d  # the loop's first states are the design's active plant states
    C = np.zeros((len(io), N))
    C[:, :n] = lin.C[np.ix_(io, idx)]
    C += lin.D[np.ix_(io, d.input_index)] @ loop.Cu
    return control.ss(loop.A, B, C, Dext[np.ix_(io, ii)], d.dt, states=list(loop.names),
                      **labels)


def torsional_damping(model, controller="pi", scenario="steady", at: float | None = None, dt: float = 1e-3,
                      stand: str | None = None, conditions: str = "ideal"):
    """The torsional mode of ``stand`` (default the pivot) in the closed loop of a design.

    The 5-60 Hz mode with the largest participation of the stand's twist (see
    docs/targets.md), of the open loop with the basic automation (``none``, ``pi``) or of the
    discrete LQR loop, or of the output-feedback loop of an ``lqr-*+ekf`` design (with the field
    delays under ``conditions="field"``), or of ``nmpc-drive``'s linearized fast path as ideal
    state feedback (:func:`nmpc_closed_loop`); ``None`` if the feedback left no oscillatory mode in the band.

    Returns
    -------
    vibctl.plant.linearize.Mode or None
    """
    base, ctrl = _controller(controller)
    _linear_design_check(base, controller, conditions, dt)
    stand = stand or model.mill.pivot
    tr = _with_speed_loop(model, operating_point(model, scenario, at), ctrl.speed_loop)
    if base in ("none", "pi"):
        lin = linearize(model, tr)
        ms = modes(lin.A, lin.state_names, 5.0, 60.0, stands=lin.stands)
    elif _is_nmpc(base) and _with_ekf(controller):
        return nmpc_torsional_mode(controller, model, tr, dt, conditions, stand=stand)[0]
    elif base == "nmpc-drive":
        ms = nmpc_modes(ctrl, model, tr, dt, band_hz=(5.0, 60.0))
    elif parse_controller_spec(controller)[0].endswith("+ekf"):
        ms, marks, _, _ = _output_feedback_modes(model, tr, controller, dt, conditions, margin=False)
        ks = [k for k, s in marks.items() if s == stand]
        return ms[ks[0]] if ks else None
    else:
        ctrl.reset(Context(model=model, trim=tr, dt=dt))
        ms = closed_loop_modes(ctrl, model, tr, dt, band_hz=(5.0, 60.0))
    if not ms:
        return None
    return max(ms, key=lambda m: m.twist_participation.get(stand, 0.0))


def _is_nmpc(base: str) -> bool:
    return base.startswith("nmpc-")


def nmpc_feedback_gain(ctrl, model, tr, dt: float = 1e-3, h: float = 1e-4, conditions: str = "ideal",
                       estimator: bool = False) -> dict:
    """The NMPC's feedback law linearized at the trim ``tr``: its fast path's first input.

    The controller is reset at ``tr`` and run one sample at the trim, which prepares the QP of
    the trim; then the first-stage input of the fast path (the Riccati solution of the guessed
    active set, the unconstrained feedback at the trim) is differentiated by central differences
    of step ``h`` (scaled units) along each entry of the scaled augmented state
    ``zh = [(z - z_offset) / z_scale, u_prev / u_scale]``.

    Parameters
    ----------
    ctrl : an NMPC controller (``nmpc-drive``, ``nmpc-tension``).
    model, tr : design model and operating point.
    dt : sample time in s.
    h : difference step (scaled units).
    conditions : ``"ideal"`` (no delays) or ``"field"`` (the controller set up for one sample of
        measurement and one of computation delay, as in a field run: it predicts its state through
        the computation delay).
    estimator : set up as behind an estimator (the sample at the trim carries a zero disturbance
        estimate: ``nmpc-drive`` then uses its prediction model with the tooth-line internal model).

    Returns
    -------
    dict with ``K`` (SI, ``du_0 = K dzh`` with ``dzh`` scaled: ``(nu, nzh)``), ``u0`` (the fast
    path's input at the trim, N m), ``desc`` (:meth:`export_description`), ``zh0``.
    """
    from vibctl.loop.contracts import Observation

    D = 1 if conditions == "field" else 0
    ctrl.reset(Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=D, comp_delay_steps=D))
    obs = Observation(t=0.0, x=np.asarray(tr.x, float).copy(), y=np.zeros(0), y_names=(),
                      p=np.asarray(tr.p, float).copy(), d=np.zeros(len(model.stands)) if estimator else None)
    ctrl(obs)  # prepares the QP at the trim (behind an estimator: with the prediction model it then uses)
    desc = ctrl.export_description()
    pm, ocp = desc.pm, desc.ocp
    z0 = np.concatenate([np.asarray(tr.x, float)[pm.z_index], np.zeros(pm.n_aux)])
    zh0 = np.concatenate([(z0 - ocp.z_off) / ocp.Dz, np.zeros(pm.nu)])
    u0, ok = ctrl.rti.feedback(zh0.copy())
    if not ok:
        raise ParameterError(f"{desc.name}: the fast path does not solve the QP at the trim")
    K = np.zeros((pm.nu, zh0.size))
    for j in range(zh0.size):
        e = np.zeros_like(zh0)
        e[j] = h
        up, _ = ctrl.rti.feedback(zh0 + e)
        um, _ = ctrl.rti.feedback(zh0 - e)
        K[:, j] = (up - um) / (2 * h)
    return {"K": K, "u0": np.asarray(u0, float), "desc": desc, "zh0": zh0}


def nmpc_closed_loop(ctrl, model, tr, dt: float = 1e-3, estimator: bool = False):
    """The discrete state-feedback loop of the NMPC's linearized feedback law (ideal conditions).

    States: the plant's active states, the controller's input integrals (and tooth-line states,
    held at zero) and the last input (the input-rate reference).  Returns ``(Acl, names, gain)``.
    ``estimator=True``: the gain of the controller as it runs behind an estimator
    (:func:`nmpc_feedback_gain`), its tooth-line states held at zero too.
    """
    g = nmpc_feedback_gain(ctrl, model, tr, dt, estimator=estimator)
    K, desc = g["K"], g["desc"]
    pm, ocp = desc.pm, desc.ocp
    nx_z = len(pm.z_index)
    nu, n_aux = pm.nu, pm.n_aux
    lin = linearize(model, tr)
    idx = active_states(model, tr.p)
    Ad, Bd = zoh(lin.A[np.ix_(idx, idx)], lin.B[idx][:, pm.u_index], dt)
    n = len(idx)
    pos = {int(s): i for i, s in enumerate(idx)}
    # u = Kx dx + Ka aux + Ku u_prev (SI)
    Kx = np.zeros((nu, n))
    for c, s in enumerate(pm.z_index):
        if int(s) in pos:
            Kx[:, pos[int(s)]] += K[:, c] / ocp.Dz[c]
    Ka = K[:, nx_z:nx_z + n_aux] / ocp.Dz[nx_z:nx_z + n_aux]
    Ku = K[:, nx_z + n_aux:] / ocp.Du
    N = n + n_aux + nu
    G = np.hstack([Kx, Ka, Ku])  # u as a function of the loop state
    Acl = np.zeros((N, N))
    Acl[:n, :n] = Ad
    Acl[:n] += Bd @ G
    a, b = desc.aux_a, desc.aux_b
    for i in range(pm.n_int):  # leaky integrals of the inputs (the tooth-line states stay at zero)
        Acl[n + i, n + i] = a
        Acl[n + i] += b * G[i]
    Acl[n + n_aux:] = G
    names = tuple(model.state_names[i] for i in idx) + tuple(f"ctrl.aux{i}" for i in range(n_aux)) \
        + tuple(f"ctrl.u_prev{i}" for i in range(nu))
    return Acl, names, g


def nmpc_modes(ctrl, model, tr, dt: float = 1e-3, band_hz=(0.1, None)):
    """Modes of :func:`nmpc_closed_loop` (discrete eigenvalues mapped by ``s = ln(z) / dt``)."""
    Acl, names, _ = nmpc_closed_loop(ctrl, model, tr, dt)
    lam, V = np.linalg.eig(Acl)
    s = np.log(np.where(np.abs(lam) < 1e-300, 1e-300, lam).astype(complex)) / dt
    Ac = (V @ np.diag(s) @ np.linalg.inv(V)).real  # same eigenvectors: the participations carry over
    f_max = 0.5 / dt if band_hz[1] is None else band_hz[1]
    return modes(Ac, names, band_hz[0], f_max, stands=model.stands)


def nmpc_output_feedback_loop(spec: str, model, tr, dt: float = 1e-3, conditions: str = "field",
                              with_open: bool = False, plant=None):
    """The linear loop of an ``nmpc-*+ekf`` design: plant, delays, estimator and the NMPC's
    fast-path gain at the trim.

    Closed as the ``lqr-*+ekf`` loops are (:func:`vibctl.controllers.lqg_design.output_feedback_loop`:
    the plant ZOH-sampled with its continuous speed PI, the EKF as its steady-state Kalman filter at
    the trim, under ``field`` one sample of measurement delay and one of computation delay), with
    the NMPC's sample in place of the LQR's, linearized at the trim as the controller runs it:
    the EKF's state and disturbance estimates; for ``nmpc-drive`` the tooth-line observer on the
    damped stand's disturbance estimate (:class:`~vibctl.controllers.nmpc.observer.LineObserver`,
    its ``M``, ``L``, ``G``); the prediction through the computation delay with the input computed
    and not yet applied (the Jacobian of :meth:`~vibctl.controllers.nmpc.ocp.ShootingOCP.predictor`);
    the fast-path gain on that state (:func:`nmpc_feedback_gain`, the QP prepared at the trim);
    the input integrals (``aux_a``, ``aux_b``). Left out, as bounds are: the QP's own dependence on
    the measured parameters between preparations (held at the trim).

    Parameters
    ----------
    spec : controller spec (``"nmpc-drive+ekf"``, ``"nmpc-tension+ekf"``, with settings).
    model, tr : design model and operating point.
    dt : sample time in s.
    conditions : ``"ideal"`` (no delays) or ``"field"``.
    with_open : also return the loop's matrix with the NMPC's gain zero (the plant, the
        estimator and the controller's own states, the loop open): the loop's matrix is affine in
        the gain, ``A(a) = A_open + a (A - A_open)`` with the gain scaled by ``a``.
    plant : a :class:`~vibctl.plant.linearize.Linearization` of the true plant (default the design
        model's at ``tr``): the design on a plant it does not know
        (:func:`vibctl.controllers.lqg_design.loop_plant`).

    Returns
    -------
    vibctl.controllers.lqg_design.OutputFeedbackLoop, or ``(loop, A_open)`` with ``with_open``
        ``design`` is None; ``Cu`` maps the loop state to the applied inputs ``u_index`` of the
        prediction model (SI); the loop's states are named as the LQG loop's (``ctrl.*`` for the
        NMPC's own states).
    """
    import casadi as ca  # deferred: as the controllers import it

    from vibctl.controllers.lqg_design import OutputFeedbackLoop, kalman_design, loop_plant

    ctrl, est = make_controller(spec)
    D = 1 if conditions == "field" else 0
    g = nmpc_feedback_gain(ctrl, model, tr, dt, conditions=conditions, estimator=True)
    K, desc = g["K"], g["desc"]
    pm, ocp = desc.pm, desc.ocp
    nd = int(desc.n_delay)
    idx = active_states(model, tr.p)
    kd = kalman_design(model, tr, dt, tuning=getattr(est, "tuning", None), states=idx)
    nx, ns = len(idx), len(model.stands)
    ne, ny = nx + ns, kd.H.shape[0]
    nu, n_int, n_aux = pm.nu, pm.n_int, pm.n_aux
    lo = desc.line_observer
    n_lo = 0 if lo is None else lo.M.shape[0]
    n_d = pm.ntheta - pm.n_x - pm.n_p  # disturbance entries of theta: the damped stand's, or every stand's
    lin = linearize(model, tr) if plant is None else plant
    lp = loop_plant(model, idx, pm.u_index, dt, lin, kd.y_names)
    Ap, Bp, Hx = lp.Ad, lp.Bd, lp.Hx
    nxp = len(lp.names)  # the plant's loop states: the design's, then the plant's own
    Gam_u = kd.Gamma[:, pm.u_index]
    # the predictor's Jacobians at the trim (theta = [x, p, d], aux, u_applied, pending)
    f, _ = ocp.predictor(nd, dt)
    th0 = np.concatenate([np.asarray(tr.x, float), np.asarray(tr.p, float), np.zeros(n_d)])
    syms = [ca.MX.sym("theta", pm.ntheta), ca.MX.sym("aux", n_aux), ca.MX.sym("ua", nu), ca.MX.sym("pend", nd * nu)]
    out = f(*syms)
    jac = ca.Function("nmpc_predictor_jacobian", syms, [ca.jacobian(out, v) for v in syms])
    J = [np.asarray(j, float) for j in jac(th0, np.zeros(n_aux), np.zeros(nu), np.zeros(nd * nu))]
    J_th, J_aux, J_ua, J_pend = J[0], J[1], J[2], J[3] if nd else np.zeros((K.shape[1], 0))
    J_x = J_th[:, idx]  # the estimate of the active states (the others stay at the trim)
    J_d = J_th[:, pm.n_x + pm.n_p:]
    sizes = [("x", nxp), ("meas", ny * D), ("est", ne), ("uh", nu * (D + 1)), ("lo", n_lo), ("xi", n_int),
             ("pend", nu * nd), ("ua", nu), ("xh", nxp * (D + 1))]
    sl, N, rows = block_layout(sizes)

    # the estimator, as in output_feedback_loop (noise left out: the modes only)
    uh = [rows("uh")[j * nu:(j + 1) * nu] for j in range(D + 1)]
    reading = rows("meas")[:ny] if D else Hx @ rows("x")
    zm = kd.Phi @ rows("est") + Gam_u @ uh[0]
    zp = zm + kd.L @ (reading - kd.H @ zm)
    zf = zp
    for j in range(1, D + 1):
        zf = kd.Phi @ zf + Gam_u @ uh[j]
    d_hat = zf[nx:]
    # the NMPC's sample
    if desc.i_stand is not None:
        d_in = d_hat[desc.i_stand:desc.i_stand + 1]
    else:
        d_in = d_hat[:n_d]
    if lo is not None:
        lo_new = lo.M @ rows("lo") + np.outer(lo.L, d_in[0])
        d_theta = lo_new[:1]
        xd = lo_new[1:] if lo.G is None else lo.G @ lo_new[1:]
    else:
        lo_new = np.zeros((0, N))
        d_theta = d_in
        xd = np.zeros((n_aux - n_int, N))
    aux = np.vstack([rows("xi"), xd])
    dzh = J_x @ zf[:nx] + J_d @ d_theta + J_aux @ aux + J_ua @ rows("ua")
    if nd:
        dzh = dzh + J_pend @ rows("pend")

    def loop_matrix(gain):
        v = gain @ dzh  # the input computed now (N m)
        if nd:
            u_now = rows("pend")[:nu]  # computed nd samples ago, applied over this sample
            pend_new = np.vstack([rows("pend")[nu:], v])
        else:
            u_now, pend_new = v, np.zeros((0, N))
        A = np.zeros((N, N))
        A[sl["x"]] = Ap @ rows("x") + Bp @ u_now
        if D:
            sm = sl["meas"]
            A[sm.start:sm.start + ny * (D - 1)] = rows("meas")[ny:]
            A[sm.stop - ny:sm.stop] = Hx @ rows("x")
        A[sl["est"]] = zp
        su = sl["uh"]
        A[su.start:su.stop - nu] = rows("uh")[nu:]
        A[su.stop - nu:su.stop] = u_now
        A[sl["lo"]] = lo_new
        A[sl["xi"]] = desc.aux_a * rows("xi") + desc.aux_b * u_now[:n_int]
        A[sl["pend"]] = pend_new
        A[sl["ua"]] = u_now
        sh = sl["xh"]
        A[sh.start:sh.start + nxp] = rows("x")
        A[sh.start + nxp:sh.stop] = rows("xh")[:nxp * D]
        return A, u_now

    A, u_now = loop_matrix(K)
    A_open, _ = loop_matrix(np.zeros_like(K))
    pnames = list(lp.names)
    names = list(pnames)
    names += [f"meas.{k}.{y}" for k in range(D) for y in kd.y_names]
    names += [f"est.{s}" for s in kd.state_names]
    names += [f"uhist.{j}.{model.input_names[i]}" for j in range(D + 1) for i in pm.u_index]
    names += [f"ctrl.line{k}" for k in range(n_lo)] + [f"ctrl.int{k}" for k in range(n_int)]
    names += [f"ctrl.pending{k}" for k in range(nu * nd)] + [f"ctrl.u_applied{k}" for k in range(nu)]
    names += [f"hist.{j}.{x}" for j in range(D + 1) for x in pnames]
    # error coordinates (as output_feedback_loop): estimates, delayed readings, replayed inputs as errors
    T = np.eye(N)
    xh = [sl["xh"].start + j * nxp for j in range(D + 1)]
    T[sl["est"].start + np.arange(nx), xh[D] + np.arange(nx)] = -1.0
    for k in range(D):
        r0 = sl["meas"].start + k * ny
        T[r0:r0 + ny, xh[D - 1 - k]:xh[D - 1 - k] + nxp] -= Hx
    Bu = np.zeros((N, nu))
    Bu[sl["x"]] = Bp
    loop = OutputFeedbackLoop(A, np.zeros((N, 0)), u_now, tuple(names), dt, None, kd, T, Bu)
    return (loop, A_open) if with_open else loop


NMPC_MARGIN_SLOW_HZ = 1.0  # the NMPC loops' disk margin: the band above this frequency (Hz)


def nmpc_input_disk_margin(loop) -> dict | None:
    """Disk margin of an ``nmpc-*+ekf`` design's linear loop (:func:`nmpc_output_feedback_loop`)
    broken at the controlled drives' torque inputs (:func:`input_disk_margin`).

    The loop is broken where the applied inputs enter the plant (``loop.plant_input``); the
    controller's own copies of what it applied (the estimator's replay, the input integrals)
    stay closed, as in the ``lqr-*+ekf`` loops. The inputs are named by the loop's replayed-input
    states (``uhist.0.<input>``, in the order of ``loop.Cu``). None when the design commands no
    torque trim.

    The margin is taken above :data:`NMPC_MARGIN_SLOW_HZ` (1 Hz): the linear loop of
    ``nmpc-drive+ekf`` holds a slow pole pair at 0.12 Hz outside the unit circle (the QP's
    dependence on the measured parameters held at the trim; the nonlinear runs do not show it),
    which would make the margin of the whole loop 0 at every setting; ``"slow_unstable_poles"``
    counts such poles and ``"band_hz"`` gives the band.
    """
    names = [n[len("uhist.0."):] for n in loop.names if n.startswith("uhist.0.")]
    return input_disk_margin(loop.A, loop.plant_input, loop.Cu, names, loop.dt, slow_hz=NMPC_MARGIN_SLOW_HZ)


def nmpc_output_feedback_modes(spec: str, model, tr, dt: float = 1e-3, conditions: str = "field",
                               band_hz=(0.1, None), plant=None):
    """Modes of :func:`nmpc_output_feedback_loop` (error coordinates, as the LQG loops'); ``plant``:
    a linearization of the true plant, as there."""
    from vibctl.controllers.lqg_design import output_feedback_modes

    loop = nmpc_output_feedback_loop(spec, model, tr, dt, conditions, plant=plant)
    f_max = 0.5 / dt if band_hz[1] is None else band_hz[1]
    return output_feedback_modes(loop, (band_hz[0], f_max), stands=model.stands)


def nmpc_torsional_mode(spec: str, model, tr, dt: float = 1e-3, conditions: str = "field",
                        stand: str | None = None, band_hz=(5.0, 60.0), plant=None):
    """The torsional mode of ``stand`` (default the pivot) in :func:`nmpc_output_feedback_loop`.

    The loop's pole in ``band_hz`` (an oscillatory pair, or a real pole: an overdamped mode, ``zeta``
    1) that carries the largest share of the energy ``sum_k y_k^2`` of the stand's shaft-torque
    response to a load-torque impulse on its roll (an initial roll-speed step, unknown to the
    estimator): the mode a tail-out or an impact rings in. (The twist participation that marks the
    LQG loops' modes does not do here: the NMPC's high gain on the drive's states splits the
    torsional pair into real poles and leaves the twist's participation spread over several
    poles of a few per cent each.)

    ``plant``: a linearization of the true plant, as for :func:`nmpc_output_feedback_loop`.

    Returns
    -------
    (vibctl.plant.linearize.Mode, float)
        The mode and its share of the response energy in the band (0..1).
    """
    stand = stand or model.mill.pivot
    loop = nmpc_output_feedback_loop(spec, model, tr, dt, conditions, plant=plant)
    lin = linearize(model, tr) if plant is None else plant
    pnames = list(loop.names[:next(i for i, n in enumerate(loop.names) if n.startswith(("meas.", "est.")))])
    idx = [list(lin.state_names).index(n) for n in pnames]
    N = loop.A.shape[0]
    c = np.zeros(N)
    c[:len(idx)] = lin.C[list(lin.output_names).index(f"{stand}.shaft_torque"), idx]
    s0 = np.zeros(N)
    s0[pnames.index(f"{stand}.omega_L")] = 1.0
    import scipy.linalg  # deferred: as the design modules

    lam, W, V = scipy.linalg.eig(loop.A, left=True, right=True)
    best, total = None, 0.0
    for k, z in enumerate(lam):
        if abs(z) < 1e-9 or z.imag < -1e-12:
            continue
        s = np.log(complex(z)) / dt
        f = abs(s) / (2 * np.pi)
        if not band_hz[0] <= f <= band_hz[1] or abs(z) >= 1.0:
            continue
        v = V[:, k]
        w = W[:, k] / np.conj(np.vdot(W[:, k], v))
        r = (c @ v) * (np.conj(w) @ s0)
        pair = z.imag > 1e-12
        e = abs(r) ** 2 / (1.0 - abs(z) ** 2) * (2.0 if pair else 1.0)
        total += e
        if best is None or e > best[0]:
            best = (e, s, f, v, w, pair)
    if best is None:
        return None, 0.0
    e, s, f, v, w, pair = best
    zeta = float(-s.real / abs(s)) if pair else 1.0
    return Mode(complex(s) if pair else complex(s.real, 0.0), float(f), zeta, stand, {}, {}, v, w), float(e / total)


# ----------------------------------------------------------------------------------------------
# the linear closed loop of one design over a grid of plants
# ----------------------------------------------------------------------------------------------

#: plants per chunk of the batched eigenvalue problems (bounds the memory: a chunk of 82-state
#: loops is 1000 x 82 x 82 doubles, 54 MB)
GRID_CHUNK = 1000
#: the batched trim's accepted scaled residual max |f_k| / scale_k (1/s), as :func:`vibctl.plant.trim.trim`
GRID_TRIM_TOL = 1e-9
GRID_TRIM_ITER = 20


@dataclass(frozen=True)
class DampingGrid:
    """The torsional mode of one design's linear closed loop on each of ``N`` plants
    (:func:`damping_grid`).

    ``values[i, j]`` is plant ``i``'s value of ``names[j]``; ``zeta``, ``freq_hz`` the damping ratio
    and undamped natural frequency (Hz) of ``stand``'s torsional mode in the loop of the design on
    that plant (NaN where ``status`` is not ``"ok"``); ``growth_per_s`` the loop's largest pole
    growth rate in 1/s (``max Re s`` of the continuous loop of ``none``/``pi``, ``max ln|z| / dt`` of
    a discrete one; NaN without a trim), ``stable`` ``growth_per_s < 1e-6`` (a state held at zero rate,
    the open speed loops' integrators under ``none``, counts as stable); ``status`` ``"ok"``,
    ``"no_trim"`` (no steady rolling state: ``error`` says why) or ``"no_mode"`` (no torsional mode of
    the stand in 5-60 Hz); ``trim_fallbacks`` how many plants the batched trim handed to
    :func:`vibctl.plant.trim.trim`.
    """

    names: tuple
    values: np.ndarray
    zeta: np.ndarray
    freq_hz: np.ndarray
    growth_per_s: np.ndarray
    status: tuple
    error: tuple
    stand: str
    controller: str
    conditions: str
    method: str
    trim_fallbacks: int = 0

    @property
    def stable(self) -> np.ndarray:
        """Per plant: every pole of the loop stable (``growth_per_s < 1e-6``)."""
        return self.growth_per_s < GRID_STABLE_GROWTH


#: 1/s: a loop whose largest pole growth rate is below this is stable (a held state's pole at
#: exactly zero rate, the open speed loops' integrators under ``none``, computes as +-1e-12)
GRID_STABLE_GROWTH = 1e-6


def _grid_inputs(model, controller, plants, stand, conditions, dt, method):
    """Validated ``(spec, base, names, values (N, k), stand)`` of :func:`damping_grid`; one-line errors."""
    from vibctl.plant.model import MillModel

    if not isinstance(model, MillModel):
        raise TypeError(f"model must be a MillModel (vibctl.plant.model.build_model), got {type(model).__name__}")
    if not isinstance(controller, str):
        raise TypeError(f"controller must be a spec string such as 'lqr-drive+ekf', got {type(controller).__name__}")
    if method not in ("batched", "per-plant"):
        raise ParameterError(f"method={method!r}; valid: batched, per-plant")
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)) \
            or not (np.isfinite(dt) and 1e-4 <= dt <= 0.05):
        raise ParameterError(f"dt={dt!r} s out of range; valid [1e-4, 0.05] s")
    base, _ = _controller(controller)
    if not (base in ("none", "pi") or base.startswith("lqr-")):
        raise ParameterError(f"controller {controller}: the damping grid takes none, pi and the LQR designs "
                             "(lqr-drive, lqr-tension, lqr-combined, each with +ekf)")
    _linear_design_check(base, controller, conditions, dt)
    stand = model.mill.pivot if stand is None else stand
    if stand not in model.stands:
        raise ParameterError(f"stand={stand!r}; valid: {', '.join(model.stands)}")
    if not hasattr(plants, "items") or not plants:
        raise ParameterError("plants must be a mapping NAME -> values (one value per plant), e.g. "
                             "{'F3.K': [1.0e7, 1.1e7]}")
    names = tuple(str(n) for n in plants)
    cols = []
    for n in names:
        try:
            v = np.asarray(plants[n], dtype=float).ravel()
        except (TypeError, ValueError):
            raise ParameterError(f"plants[{n!r}]: expected numbers, got {plants[n]!r:.60}") from None
        if v.size == 0 or not np.all(np.isfinite(v)):
            raise ParameterError(f"plants[{n!r}]: expected a non-empty vector of finite numbers")
        cols.append(v)
    N = cols[0].size
    if any(c.size != N for c in cols):
        raise ParameterError("plants: every parameter needs one value per plant; got lengths "
                             + ", ".join(f"{n} {c.size}" for n, c in zip(names, cols)))
    values = np.column_stack(cols)
    from vibctl.plant.params import apply_overrides

    for row in (values.min(axis=0), values.max(axis=0)):  # every value in its range (the box's corners)
        apply_overrides(model.mill, dict(zip(names, row.tolist())))
    return controller, base, names, values, stand


def damping_grid(model, controller: str, plants, *, stand: str | None = None, conditions: str = "ideal",
                 dt: float = 1e-3, scenario="steady", method: str = "batched", threads: int = 1) -> DampingGrid:
    """The damping ratio and frequency of a stand's torsional mode in one design's linear closed loop
    on each of many plants.

    The design is made once, on ``model`` at the operating point of ``scenario`` (controller and
    estimator fixed, as commissioned); each plant is ``model``'s mill with the values of ``plants``
    (model mismatch, as ``vibctl sweep --vary``/``--draw`` and ``--plant-set``), trimmed at the same
    schedule and linearized there; the loop is the one :func:`linearize_document` analyses, with the
    plant's matrices in place of the design model's:

    * ``none``, ``pi``: the continuous plant with its basic automation (``none``: the speed loops open,
      the torque reference held); the torsional mode is the 5-60 Hz mode with the largest
      participation of the stand's twist;
    * ``lqr-*``: the discrete state-feedback loop (:func:`~vibctl.controllers.lqr_design.closed_loop_matrix`
      with ``plant``), the same rule;
    * ``lqr-*+ekf``: the output-feedback loop (:func:`~vibctl.controllers.lqg_design.output_feedback_loop`
      with ``plant``: estimator, feedforward and, under ``field``, one sample each of measurement and
      computation delay); the torsional mode is the loop's pole nearest the design's own torsional
      pole, kept if within 5-60 Hz (as the linearization document marks it).

    ``method="batched"`` trims the plants by a Newton iteration mapped over them (CasADi
    :func:`~vibctl.plant.model.parametric_model` with the names as its parameter vector, the
    Jacobians exact; a plant it does not bring below the residual 1e-9 goes to
    :func:`~vibctl.plant.trim.trim`), takes ``A``, ``B`` of every plant from one mapped Jacobian
    call, discretizes them (batched matrix exponential), stacks the loops as ``(N, n, n)`` arrays and
    computes their eigenvalues batched (the loop's plant-state history, which nothing reads, left
    out: it adds poles at ``z = 0`` only).  ``method="per-plant"`` builds, trims and analyses each
    plant on its own with the single-plant functions (the reference of the batched path; slow).

    Parameters
    ----------
    model : the design model (:func:`vibctl.plant.model.build_model`).
    controller : ``none``, ``pi``, ``lqr-drive``, ``lqr-tension``, ``lqr-combined``, each with
        ``+ekf`` and ``NAME:KEY=VALUE`` settings.
    plants : mapping ``NAME -> values``: ``--set`` names of the parameters that differ (``F3.K``,
        ``F3.J_L``, ``F3.C``, ``F2-F3.E_s``, ``F3.mu_b``, ...) and their absolute values, one per
        plant (all of the same length ``N``).  Names of what the rolling model computes at the set
        point (the passes, speeds and slips: ``S.R``, ``S.h``, ...) are refused by the batched path.
    stand : the stand whose torsional mode is reported (default the pivot).
    conditions : ``"ideal"`` or ``"field"`` (the delays of an output-feedback loop).
    dt : controller sample time in s.
    scenario : scenario (name, file or object) whose first sample sets the operating point.
    method : ``"batched"`` (default) or ``"per-plant"``.
    threads : threads the batched path spreads its chunks of ``GRID_CHUNK`` plants over (numpy's
        eigenvalue and matrix routines run in parallel; the CasADi calls one at a time), >= 1.

    Returns
    -------
    DampingGrid

    Raises
    ------
    vibctl.plant.params.ParameterError
        A controller without a linear loop here (NMPC), ``conditions``, ``dt``, ``stand`` or a value
        out of its parameter's range (one line naming it).

    Examples
    --------
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.presets import load_preset
    >>> m = build_model(load_preset("csp-f3"))
    >>> g = damping_grid(m, "lqr-drive", {"F3.K": [0.9 * 1.1e7, 1.1e7, 1.1 * 1.1e7]})
    >>> g.status, bool(g.zeta.min() > 0.3)
    (('ok', 'ok', 'ok'), True)
    """
    spec, base, names, values, stand = _grid_inputs(model, controller, plants, stand, conditions, dt, method)
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= 64:
        raise ParameterError(f"threads={threads!r}; valid integer [1, 64]")
    if method == "per-plant":
        return _grid_per_plant(model, spec, base, names, values, stand, conditions, float(dt), scenario)
    return _grid_batched(model, spec, base, names, values, stand, conditions, float(dt), scenario, threads)


def _design_loop(model, spec, base, tr, dt, conditions):
    """The design's loop at the design model: ``(kind, A0, Cu, Sx_index, names, target_s, dt_or_None)``.

    ``kind`` ``"continuous"`` (none, pi: the plant itself), ``"state"`` (lqr-*) or ``"output"``
    (lqr-*+ekf); the loop's plant rows are ``A[:nx] = Ad Sx + Bd Cu`` with ``Sx`` the selection of
    the plant states (the first ``nx`` of the loop state)."""
    if base in ("none", "pi"):
        return "continuous", None, None, None, None, None
    ctrl, est = make_controller(spec)
    if _with_ekf(spec):
        D = 1 if conditions == "field" else 0
        ctrl.reset(Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=D, comp_delay_steps=D))
        d = ctrl.design
        loop = output_feedback_loop(model, d, meas_delay_steps=D, comp_delay_steps=D,
                                    feedforward_lead=ctrl.feedforward_lead, tuning=est.tuning)
        keep = np.array([i for i, n in enumerate(loop.names) if not n.startswith("hist.")], dtype=int)
        A0, Cu = loop.A, loop.Cu
        names = tuple(loop.names[i] for i in keep)
        A0, Cu = A0[np.ix_(keep, keep)], Cu[:, keep]
        return "output", A0, Cu, d, names, None
    ctrl.reset(Context(model=model, trim=tr, dt=dt))
    d = ctrl.design_at(model, tr, dt)
    wo = ctrl.washout_s if ctrl.reference == "washout" else None
    Acl, _, Cu = _state_feedback_input_maps(d, d.lin, wo)
    names = tuple(closed_loop_matrix(d, wo)[1])
    return "state", Acl, Cu, d, names, wo


def _grid_per_plant(model, spec, base, names, values, stand, conditions, dt, scenario):
    """:func:`damping_grid` plant by plant with the single-plant functions (the reference)."""
    from vibctl.plant.model import build_model
    from vibctl.plant.params import apply_overrides
    from vibctl.plant.trim import TrimError

    tr0 = _with_speed_loop(model, operating_point(model, scenario), True)
    kind, A0, Cu, d, lnames, wo = _design_loop(model, spec, base, tr0, dt, conditions)
    N = values.shape[0]
    zeta, freq = np.full(N, np.nan), np.full(N, np.nan)
    growth = np.full(N, np.nan)
    status, error = [], []
    speed_loop = make_controller(spec)[0].speed_loop
    for i in range(N):
        plant = build_model(apply_overrides(model.mill, dict(zip(names, values[i].tolist()))))
        try:
            trp = _with_speed_loop(plant, operating_point(plant, scenario), speed_loop)
        except TrimError as e:
            status.append("no_trim")
            error.append(" ".join(str(e).split()))
            continue
        lin = linearize(plant, trp)
        if kind == "continuous":
            ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
            marks = _torsional_marks(ms, model.stands)
            growth[i] = float(np.max(np.linalg.eigvals(lin.A).real))
            m = next((ms[k] for k, s in marks.items() if s == stand), None)
        elif kind == "state":
            Acl, _ = closed_loop_matrix(d, wo, plant=lin)
            growth[i] = float(np.log(np.max(np.abs(np.linalg.eigvals(Acl))))) / dt
            m = torsional_mode_cl(d, stand, wo, (5.0, 60.0), plant=lin)
            m = m if np.isfinite(m.freq_hz) else None
        else:
            ms, marks, _, loop = _output_feedback_modes(model, tr0, spec, dt, conditions, margin=False, plant=lin)
            growth[i] = float(np.log(np.max(np.abs(np.linalg.eigvals(loop.A))))) / dt
            m = next((ms[k] for k, s in marks.items() if s == stand), None)
        if m is None:
            status.append("no_mode")
            error.append(f"no torsional mode of {stand} in 5-60 Hz")
            continue
        zeta[i], freq[i] = m.zeta, m.freq_hz
        status.append("ok")
        error.append("")
    return DampingGrid(names, values, zeta, freq, growth, tuple(status), tuple(error), stand, spec, conditions,
                       "per-plant", 0)


def _grid_functions(model, names, values=None):
    """The parametric model of ``names`` and its mapped-able CasADi functions (cached on ``model``):
    ``(pm, x, p, theta, residual, linearization(x, p, theta))``; ``values`` (plants x names, in
    range) give the plant the equations are checked against."""
    key = ("damping_grid", names)
    if key in model.cache:
        return model.cache[key]
    import casadi as ca  # deferred: as the design modules

    from vibctl.plant.model import build_model, parametric_model
    from vibctl.plant.params import apply_overrides

    pm = parametric_model(model.mill, names)
    # the batched trim and linearization read the equations with theta; a name whose value also moves
    # what the rolling model computes at the set point (passes, speeds, slips) differs there from its
    # own plant's model: refused (checked on the plants' corner farthest from the preset, a valid
    # value, against build_model of that plant)
    probe = pm.nominal * 1.1
    if values is not None:
        lo, hi = values.min(axis=0), values.max(axis=0)
        probe = np.where(np.abs(hi - pm.nominal) >= np.abs(lo - pm.nominal), hi, lo)
    other = build_model(apply_overrides(model.mill, dict(zip(names, probe.tolist()))))
    from vibctl.plant.trim import initial_guess

    xg = initial_guess(other, other.nominal_schedule)
    a = np.asarray(pm.f(xg, np.zeros(model.nu), other.nominal_schedule, 0.1, probe)).ravel()
    b = np.asarray(other.f(xg, np.zeros(model.nu), other.nominal_schedule, 0.1)).ravel()
    if not (np.array_equal(other.nominal_schedule, model.nominal_schedule)
            and np.allclose(a, b, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(b))))):
        raise ParameterError(f"damping_grid: {', '.join(names)}: one of them moves what the rolling model computes "
                             "at the set point (passes, speeds, slips), which the batched trim holds at the "
                             "preset's; use method='per-plant' for it")
    x = ca.SX.sym("x", model.nx)
    p = ca.SX.sym("p", model.np_)
    u = ca.SX.sym("u", model.nu)
    th = ca.SX.sym("theta", len(names))
    f = pm.f(x, u, p, 0.0, th)
    lin = ca.Function("grid_linearization", [x, p, th],
                      [ca.densify(ca.substitute(ca.jacobian(f, x), u, ca.DM.zeros(model.nu))),
                       ca.densify(ca.substitute(ca.jacobian(f, u), u, ca.DM.zeros(model.nu)))])
    r = pm.f(x, ca.DM.zeros(model.nu), p, 0.0, th)
    out = model.cache[key] = (pm, x, p, th, r, lin)
    return out


def _trim_swaps(model, p):
    """As :func:`vibctl.plant.trim.trim`: (held tension state, solved speed-reference schedule entry,
    set point) of every present gap without a looper."""
    swaps = []
    for j, g in enumerate(model.mill.gaps):
        if g.looper is None and p[model.schedule_index(f"{g.name}.present")] > 0.5:
            swaps.append((model.index(f"{g.name}.tension"),
                          model.schedule_index(f"{model.mill.stands[j].name}.omega_ref"), g.sigma_ref))
    return swaps


def _map_call(model, fun, *args):
    """``fun`` (dense outputs) mapped over the columns of its arguments in one call; output ``k`` as
    an ``(n, rows_k, cols_k)`` array, written in place through CasADi's buffer interface (no
    conversion of a large DM).  The mapped function is made once per size (cached on ``model``)."""
    n = np.shape(args[0])[1]
    key = ("damping_grid_map", id(fun), n)
    if key not in model.cache:
        model.cache[key] = (fun, fun.map(n))
    fm = model.cache[key][1]
    buf, run = fm.buffer()
    keep = []
    for i, a in enumerate(args):
        a = np.ascontiguousarray(np.asarray(a, float).T)  # (n, rows): CasADi's column-major (rows, n)
        keep.append(a)
        buf.set_arg(i, memoryview(a))
    outs = []
    for k in range(fun.n_out()):
        o = np.empty((n * fun.size2_out(k), fun.size1_out(k)))
        buf.set_res(k, memoryview(o))
        outs.append(o)
    run()
    return [o.reshape(n, fun.size2_out(k), fun.size1_out(k)).transpose(0, 2, 1) for k, o in enumerate(outs)]


def _chunks(idx):
    return [idx[c:c + GRID_CHUNK] for c in range(0, len(idx), GRID_CHUNK)]


def _run_chunks(work, chunks, threads: int):
    """``work(chunk)`` for every chunk, on ``threads`` threads (numpy's linear algebra releases the GIL)."""
    if threads <= 1 or len(chunks) <= 1:
        return [work(c) for c in chunks]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads) as ex:
        return list(ex.map(work, chunks))


def _batched_trims(model, names, values, p0, x0, scenario, threads=1):
    """Trim every plant: Newton on ``f(x, 0, p, 0; theta) = 0`` mapped over the plants, from the
    design's trim, in :func:`~vibctl.plant.trim.trim`'s scaled unknowns; the plants it does not
    settle go to :func:`~vibctl.plant.trim.trim`.  Returns ``(X (nx, N), P (np, N), errors, fallbacks)``."""
    import casadi as ca

    from vibctl.plant.model import build_model
    from vibctl.plant.params import apply_overrides
    from vibctl.plant.trim import TrimError

    pm, x, p, th, r, _ = _grid_functions(model, names, values)
    N = values.shape[0]
    p0 = np.asarray(p0, float).copy()
    p0[model.schedule_index("excitation")] = 0.0
    p0[model.schedule_index("speed_loop")] = 1.0
    swaps = _trim_swaps(model, p0)
    key = ("damping_grid_trim", names, tuple(swaps))
    if key not in model.cache:
        z = [x[k] for k in range(model.nx)]
        for ix, ip, _ in swaps:
            z[ix] = p[ip]
        model.cache[key] = ca.Function("grid_trim", [x, p, th], [r, ca.densify(ca.jacobian(r, ca.vertcat(*z)))])
    fr = model.cache[key]
    X = np.repeat(np.asarray(x0, float)[:, None], N, axis=1)
    P = np.repeat(p0[:, None], N, axis=1)
    TH = values.T.copy()
    ss = model.state_scale
    scale = ss.copy()
    for ix, ip, _ in swaps:
        scale[ix] = 0.01 * abs(p0[ip])
    res = np.full(N, np.inf)

    def newton(sel):  # one chunk of plants; a converged plant is left as it is
        for _ in range(GRID_TRIM_ITER):
            R, J = _map_call(model, fr, X[:, sel], P[:, sel], TH[:, sel])
            Rs = R[:, :, 0].T / ss[:, None]
            res[sel] = np.max(np.abs(Rs), axis=0)
            go = np.isfinite(res[sel]) & (res[sel] >= GRID_TRIM_TOL)
            if not go.any():
                return
            cols = sel[go]
            Js = J[go] * scale[None, None, :] / ss[None, :, None]
            try:
                dz = np.linalg.solve(Js, -Rs[:, go].T[..., None])[..., 0].T * scale[:, None]
            except np.linalg.LinAlgError:  # a singular Jacobian: the chunk's open plants to the per-plant trim
                res[cols] = np.inf
                return
            for ix, ip, _ in swaps:  # the solved speed references in place of the held tensions
                P[ip, cols] += dz[ix]
                dz[ix] = 0.0
            X[:, cols] += dz

    _run_chunks(newton, _chunks(np.arange(N)), threads)
    bad = ~(res < GRID_TRIM_TOL)
    # what trim() refuses as an operating point: a motor torque on its limit, a negative tension, a
    # twist on the falling branch of the spindle spring (the per-plant trim then says which)
    for s in model.mill.stands:
        j = names.index(f"{s.name}.T_M_max") if f"{s.name}.T_M_max" in names else None
        t_max = values[:, j] if j is not None else s.T_M_max
        bad |= np.abs(X[model.index(f"{s.name}.motor_torque")]) >= t_max * (1 - 1e-9)
        bad |= 1.0 - X[model.index(f"{s.name}.twist")] ** 2 / 2.0 <= 0.0
    for g in model.gaps:
        bad |= X[model.index(f"{g}.tension")] < -1e-6
    errors = {}
    for i in np.flatnonzero(bad):
        plant = build_model(apply_overrides(model.mill, dict(zip(names, values[i].tolist()))))
        try:
            tr = operating_point(plant, scenario)
        except TrimError as e:
            errors[int(i)] = " ".join(str(e).split())
            X[:, i], P[:, i] = np.nan, np.nan
            continue
        X[:, i], P[:, i] = tr.x, tr.p
    return X, P, errors, int(bad.sum())


def _batched_modes(kind, Acl, dt, stand_row, target_s):
    """Per loop of the stack ``Acl`` (chunk, n, n): (zeta, freq_hz, growth_per_s) of the torsional mode.

    ``continuous``/``state``: the 5-60 Hz mode (of those with ``Im s > 1e-9``) with the largest
    participation ``|v_i w_i|`` (``w^H v = 1``, normalised over the states) of the twist state
    ``stand_row``; ``output``: the pole nearest ``target_s`` among those with ``Im z > 1e-12``,
    ``|z| >= 1e-9`` in 0.1 Hz to Nyquist, kept if within 5-60 Hz."""
    M = Acl.shape[0]
    if kind == "output":
        z = np.linalg.eigvals(Acl)
        growth = np.log(np.max(np.abs(z), axis=1)) / dt
        ok = (np.abs(z) >= 1e-9) & (z.imag > 1e-12)
        s = np.log(np.where(ok, z, 1.0).astype(complex)) / dt
        f = np.abs(s) / (2 * np.pi)
        ok &= (f >= 0.1) & (f <= 0.5 / dt)
        dist = np.where(ok, np.abs(s - target_s), np.inf)
        k = np.argmin(dist, axis=1)
        sk, fk = s[np.arange(M), k], f[np.arange(M), k]
        found = np.isfinite(dist[np.arange(M), k]) & (fk >= 5.0) & (fk <= 60.0)
    else:
        lam, V = np.linalg.eig(Acl)
        if kind == "state":
            lam = np.where(np.abs(lam) < 1e-300, 1e-300, lam)
            s = np.log(lam.astype(complex)) / dt
            growth = np.max(np.log(np.abs(lam)), axis=1) / dt
        else:
            s = lam.astype(complex)
            growth = np.max(s.real, axis=1)
        Vinv = np.linalg.inv(V)
        part = np.abs(V * np.swapaxes(Vinv, 1, 2))  # [b, i, k] = |v_ik w*_ik|
        part = part / part.sum(axis=1, keepdims=True)
        tw = part[:, stand_row, :]
        f = np.abs(s) / (2 * np.pi)
        ok = (s.imag > 1e-9) & (f >= 5.0) & (f <= 60.0) & (tw > 0)
        score = np.where(ok, tw, -1.0)
        k = np.argmax(score, axis=1)
        sk, fk = s[np.arange(M), k], f[np.arange(M), k]
        found = score[np.arange(M), k] > 0
    zeta = np.where(found, -sk.real / np.abs(sk), np.nan)
    return zeta, np.where(found, fk, np.nan), growth


def _grid_batched(model, spec, base, names, values, stand, conditions, dt, scenario, threads):
    import scipy.linalg  # deferred: as the design modules

    tr0 = _with_speed_loop(model, operating_point(model, scenario), True)
    kind, A0, Cu, d, lnames, _ = _design_loop(model, spec, base, tr0, dt, conditions)
    _, _, _, _, _, linf = _grid_functions(model, names, values)
    X, P, errors, fallbacks = _batched_trims(model, names, values, tr0.p, tr0.x, scenario, threads)
    speed_loop = make_controller(spec)[0].speed_loop
    if not speed_loop:  # controller none: the motor torque held as the torque reference (trim's open loop)
        for s in model.stands:
            X[model.index(f"{s}.speed_int")] = X[model.index(f"{s}.motor_torque")]
        P[model.schedule_index("speed_loop")] = 0.0
    N = values.shape[0]
    zeta, freq, growth = np.full(N, np.nan), np.full(N, np.nan), np.full(N, np.nan)
    good = np.flatnonzero(np.all(np.isfinite(X), axis=0))
    target = None
    if kind == "continuous":
        row = model.index(f"{stand}.twist")
    else:
        idx, iu = d.state_index, d.input_index
        n, m = len(idx), len(iu)
        # the loop's plant rows are Ad Sx + Bd Cu: checked on the design's own plant
        Ad0, Bd0 = zoh(d.lin.A[np.ix_(idx, idx)], d.lin.B[np.ix_(idx, iu)], dt)
        top = Bd0 @ Cu
        top[:, :n] += Ad0
        if not np.allclose(top, A0[:n], rtol=0, atol=1e-9 * max(1.0, float(np.abs(A0[:n]).max()))):
            raise RuntimeError("damping_grid: the design loop's plant rows are not Ad x + Bd u (loop layout changed)")
        row = list(lnames).index(f"{stand}.twist") if f"{stand}.twist" in lnames else None
        if kind == "output":
            sf = torsional_mode_cl(d, stand)
            target = sf.eigenvalue if np.isfinite(sf.freq_hz) else None
            # the loop's structural poles at z = 0 (the delay lines, the readings' rounding memory)
            # deflated, in the nominal loop's balanced coordinates (a diagonal similarity t: the SI
            # states span many decades, which an orthogonal basis would mix): U0 spans the vectors
            # the balanced A0 and the plant rows' inputs [Sx; Cu] map to zero, so A(p) U0 = 0 for
            # every plant and, with [U1 U0] orthonormal, the eigenvalues of A(p) are those of
            # U1' A(p) U1 and k zeros (which the torsional pick skips anyway)
            _, (t, _) = scipy.linalg.matrix_balance(A0, permute=False, separate=True)
            A0b, Cub, tx = A0 * t[None, :] / t[:, None], Cu * t[None, :], t[:n]
            U0 = scipy.linalg.null_space(np.vstack([A0b, np.eye(n, A0.shape[0]) * t[None, :], Cub]))
            U1 = scipy.linalg.null_space(U0.T) if U0.shape[1] else np.eye(A0.shape[0])
            P1 = U1[:n]
            C0 = U1.T @ A0b @ U1 - P1.T @ (A0b[:n] @ U1)
            CuU = Cub @ U1

    def work(sel):
        A, B = _map_call(model, linf, X[:, sel], P[:, sel], values[sel].T)
        if kind == "continuous":
            Acl = A
        else:
            Mz = np.zeros((sel.size, n + m, n + m))
            Mz[:, :n, :n] = A[:, idx][:, :, idx]
            Mz[:, :n, n:] = B[:, idx][:, :, iu]
            E = scipy.linalg.expm(Mz * dt)
            if kind == "output":  # U1' A(p) U1 with the (balanced) plant rows Ad Sx + Bd Cu
                Adb = E[:, :n, :n] * (tx[None, None, :] / tx[None, :, None])
                Bdb = E[:, :n, n:] / tx[None, :, None]
                Acl = C0[None] + P1.T[None] @ (Adb @ P1[None] + Bdb @ CuU[None])
            else:
                Acl = np.repeat(A0[None], sel.size, axis=0)
                Acl[:, :n, :] = E[:, :n, n:] @ Cu
                Acl[:, :n, :n] += E[:, :n, :n]
        if row is None or (kind == "output" and target is None):
            _, _, g_ = _batched_modes(kind, Acl, dt, 0, 0j)
            zeta[sel], freq[sel], growth[sel] = np.nan, np.nan, g_
        else:
            zeta[sel], freq[sel], growth[sel] = _batched_modes(kind, Acl, dt, row, target)

    _run_chunks(work, _chunks(good), threads)
    status, error = [], []
    for i in range(N):
        if i in errors:
            status.append("no_trim")
            error.append(errors[i])
        elif not np.isfinite(zeta[i]):
            status.append("no_mode")
            error.append(f"no torsional mode of {stand} in 5-60 Hz")
        else:
            status.append("ok")
            error.append("")
    return DampingGrid(names, values, zeta, freq, growth, tuple(status), tuple(error), stand, spec, conditions,
                       "batched", fallbacks)
