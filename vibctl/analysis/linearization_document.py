"""The ``vibctl linearize --json`` document of a plant at an operating point, open loop or closed
by a design (docs/contract.md).

:func:`linearize_document` trims and linearizes the plant (the design model, or another plant
under ``--plant-set``), reports its matrices and trim, and the modes of the open loop or of the
design's linear loop with each stand's torsional mode marked and, where the design has one, the
disk margin at the drives' torque inputs.  The loops are those of
:mod:`~vibctl.analysis.design_loops` (``none``, ``pi``, ``lqr-*``, ``lqr-*+ekf``) and
:mod:`~vibctl.analysis.nmpc_loop` (``nmpc-drive``, ``nmpc-*+ekf``); the operating point and the
checks of the spec are :mod:`~vibctl.analysis.linear_setup`'s, the marks
:mod:`~vibctl.analysis.mode_marks`'.
"""
from __future__ import annotations

from vibctl.analysis.design_loops import output_feedback_design_modes, state_feedback_input_maps
from vibctl.analysis.linear_setup import (base_controller, is_nmpc, linear_design_check, operating_point,
                                          with_ekf, with_speed_loop)
from vibctl.analysis.margins import input_disk_margin
from vibctl.analysis.mode_marks import drive_train_modes, torsional_marks
from vibctl.analysis.nmpc_loop import (nmpc_input_disk_margin, nmpc_modes, nmpc_output_feedback_loop,
                                       nmpc_torsional_mode)
from vibctl.controllers.lqr import closed_loop_modes
from vibctl.loop.contracts import Context
from vibctl.plant.linearize import linearize, modes
from vibctl.plant.model import DRIVE_TRAIN_STATES
from vibctl.plant.params import ParameterError
from vibctl.registry import parse_controller_spec

__all__ = ["linearize_document"]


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
        base, ctrl = base_controller(controller_name)
        linear_design_check(base, controller_name, conditions, dt)
        if plant is not model and not (base in ("none", "pi") or with_ekf(controller_name)):
            raise ParameterError(f"--controller {controller_name} with --plant-set: the loop on a changed plant is "
                                 "analysed for none, pi and the +ekf designs (they act on readings only)")
        if not ctrl.speed_loop:
            tr = with_speed_loop(model, tr, False)
            tr_p = tr if plant is model else with_speed_loop(plant, tr_p, False)
            lin = linearize(plant, tr_p)
            lin_loop = None if plant is model and not has_dt else lin
        marks = None
        if base in ("none", "pi"):
            ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
        elif is_nmpc(base) and with_ekf(controller_name):  # with the estimator (nmpc_output_feedback_loop)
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
            ms, marks, dm, of_loop = output_feedback_design_modes(model, tr, controller_name, dt, conditions,
                                                            plant=lin_loop)
            loop_names = loop_names if lin_loop is None else of_loop.names
        else:
            ctrl.reset(Context(model=model, trim=tr, dt=dt))
            ms, loop_names = closed_loop_modes(ctrl, model, tr, dt), None  # (a state-feedback loop's own names)
            d = ctrl.design_at(model, tr, dt)
            wo = ctrl.washout_s if ctrl.reference == "washout" else None
            dm = input_disk_margin(*state_feedback_input_maps(d, d.lin, wo), d.inputs, d.dt)
    else:
        marks = None
        ms = modes(lin.A, lin.state_names, 0.1, 500.0, stands=lin.stands)
    if marks is None:
        marks = torsional_marks(ms, model.stands)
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
