"""Analysis on top of the designs: the linearization document with open- or closed-loop modes."""
from __future__ import annotations

__all__ = ["linearize_document"]


def linearize_document(model, scenario_name="steady", controller_name=None, dt=1e-3) -> dict:
    """The ``vibctl linearize --json`` document (DESIGN section 4)."""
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
        if controller_name in ("none", "pi"):
            ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
        else:
            ctrl.reset(Context(model=model, trim=tr, dt=dt))
            ms = closed_loop_modes(ctrl, model, tr, dt)
    else:
        ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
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
        "modes": [{"freq_hz": m.freq_hz, "zeta": m.zeta, "stand": m.stand} for m in ms],
    }
