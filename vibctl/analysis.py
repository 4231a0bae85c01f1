"""Analysis on top of the designs: the linearization document with open- or closed-loop modes."""
from __future__ import annotations

__all__ = ["linearize_document"]


def _output_feedback_modes(model, tr, controller_name, dt, conditions):
    """Modes of the linear output-feedback loop of an ``lqr-*+ekf`` design, torsional modes marked.

    Under ``field`` the loop holds one sample of measurement and one of computation delay
    (:func:`vibctl.controllers.lqg_design.output_feedback_loop`); the basic automation's speed
    PI is the design model's (continuous) one.  A stand's torsional mode is the loop's
    continuation of the design's torsional mode (with the nominal model the loop's
    eigenvalues are the LQR's and the Kalman filter's: separation), so estimator, observer
    and filter modes are never marked.
    """
    import numpy as np

    from .controllers.base import Context
    from .controllers.lqg_design import output_feedback_loop, output_feedback_modes
    from .controllers.lqr_design import torsional_mode_cl
    from .registry import make_controller

    field = conditions == "field"
    ctrl, est = make_controller(controller_name)
    D = 1 if field else 0
    ctx = Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=D, comp_delay_steps=D)
    ctrl.reset(ctx)
    d = ctrl.design
    loop = output_feedback_loop(model, d, meas_delay_steps=D, comp_delay_steps=D,
                                feedforward_lead=ctrl.feedforward_lead, tuning=est.tuning)
    ms = output_feedback_modes(loop, (0.1, 0.5 / dt), stands=model.stands)
    marks = {}
    for s in model.stands:
        sf = torsional_mode_cl(d, s)
        if np.isfinite(sf.freq_hz) and ms:
            k = min(range(len(ms)), key=lambda i: abs(ms[i].eigenvalue - sf.eigenvalue))
            if 5.0 <= ms[k].freq_hz <= 60.0:
                marks[k] = s
    return ms, marks


def _torsional_marks(ms, stands) -> dict:
    """Per stand, the 5-60 Hz mode with the largest participation of its twist (index -> stand)."""
    marks = {}
    for s in stands:
        cand = [i for i, m in enumerate(ms) if 5.0 <= m.freq_hz <= 60.0 and m.twist_participation.get(s, 0.0) > 0]
        if cand:
            marks[max(cand, key=lambda i: ms[i].twist_participation[s])] = s
    return marks


def linearize_document(model, scenario_name="steady", controller_name=None, dt=1e-3, conditions="ideal") -> dict:
    """The ``vibctl linearize --json`` document (DESIGN section 4).

    With an ``lqr-*+ekf`` controller the modes are those of the output-feedback loop
    (estimator and, under ``conditions="field"``, both one-sample delays included).
    """
    from .linearize import linearize, modes
    from .scenarios import get_scenario
    from .trim import trim

    sc = get_scenario(scenario_name)
    p0 = sc.initial_schedule(model)
    tr = trim(model, p0)
    lin = linearize(model, tr)
    if controller_name:
        from .controllers.base import Context
        from .controllers.lqr import closed_loop_modes
        from .registry import make_controller

        ctrl, _ = make_controller(controller_name)
        if not (controller_name in ("none", "pi") or controller_name.split("+")[0].startswith("lqr-")):
            from .params import ParameterError

            raise ParameterError(
                f"--controller {controller_name}: no linear closed loop to analyse (nonlinear MPC); "
                "closed-loop modes are available for none, pi, lqr-drive, lqr-tension, lqr-combined"
            )
        if not ctrl.speed_loop:  # open loop: the trim holds the motor torque as a constant reference
            p0[model.schedule_index("speed_loop")] = 0.0
            tr = trim(model, p0)
            lin = linearize(model, tr)
        marks = None
        if controller_name in ("none", "pi"):
            ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
        elif controller_name.endswith("+ekf"):
            ms, marks = _output_feedback_modes(model, tr, controller_name, dt, conditions)
        else:
            ctrl.reset(Context(model=model, trim=tr, dt=dt))
            ms = closed_loop_modes(ctrl, model, tr, dt)
    else:
        marks = None
        ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
    if marks is None:
        marks = _torsional_marks(ms, model.stands)
    o = tr.outputs
    mill = model.mill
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
        "conditions": conditions,
        "modes": [dict({"freq_hz": m.freq_hz, "zeta": m.zeta, "stand": marks.get(i, m.stand),
                        "participation": float(m.twist_participation.get(marks.get(i, m.stand), 0.0))},
                       **({"torsional": True} if i in marks else {})) for i, m in enumerate(ms)],
    }
