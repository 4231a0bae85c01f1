"""Write an exported controller: ``DIR/NAME.h``, ``DIR/NAME.c``, ``DIR/README.md``, ``DIR/export.json``."""
from __future__ import annotations

import inspect
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.registry import CONTROLLER_NAMES, EXPORTABLE, make_controller, parse_controller_spec
from vibctl.export.numerics import ekf_gate, ekf_mean, ekf_predict, ekf_update, load_feedforward_function, lower_index
from vibctl.registry import parse_controller_spec
from vibctl.loop.simulate import simulate
from vibctl.estimation.ekf import augmented_step_function

__all__ = ["EXPORTABLE", "check_out_dir", "validate_request", "base_name"]

def base_name(controller: str) -> str:
    """The controller name of a ``NAME[:KEY=VALUE,...]`` spec (settings checked by the registry)."""
    if ":" not in controller:
        return controller
    return parse_controller_spec(controller)[0]


def validate_request(controller: str, conditions: str) -> None:
    """ParameterError for a controller name (``NAME[:KEY=VALUE,...]``) or conditions the export does not take."""
    if conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={conditions!r}; valid: ideal, field")
    spec, controller = controller, base_name(controller)
    if controller not in CONTROLLER_NAMES:
        raise ParameterError(f"unknown controller {controller!r}; valid: {', '.join(CONTROLLER_NAMES)}")
    if conditions == "field" and not controller.endswith("+ekf") and controller + "+ekf" in EXPORTABLE:
        raise ParameterError(f"controller {controller!r} is state feedback: under field conditions it has no "
                             f"state to act on; use {controller}+ekf")
    if controller not in EXPORTABLE:
        raise ParameterError(f"controller {controller!r} cannot be exported; exportable: {', '.join(EXPORTABLE)}")
    if conditions == "field" and not field_available():
        raise ParameterError("conditions='field' needs the field simulator (event detection from measurements), "
                             "which this build does not have; valid here: ideal")


def field_available() -> bool:
    """Whether :func:`vibctl.loop.simulate.simulate` runs field conditions (see docs/field-conditions.md)."""
    return "conditions" in inspect.signature(simulate).parameters


def check_out_dir(out) -> Path:
    """Create ``out`` if needed and make sure it is writable (ParameterError otherwise)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ParameterError(f"--out {str(out)!r} is not a writable directory ({e.strerror or e})") from None
    return out


def _write_atomic(path: Path, text: str) -> None:
    fd, part = tempfile.mkstemp(dir=path.parent, suffix=".part")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(part, path)


def write_export(out: Path, cname: str, header: str, source: str, readme: str, meta: dict) -> None:
    """The files of an export folder, each written atomically: ``NAME.h``, ``NAME.c``, ``README.md``, ``export.json``."""
    _write_atomic(out / f"{cname}.h", header)
    _write_atomic(out / f"{cname}.c", source)
    _write_atomic(out / "README.md", readme)
    _write_atomic(out / "export.json", json.dumps(meta, indent=1))


def ekf_part(model, controller: str, ctx, cname: str, dt: float, y_read: tuple):
    """The estimator of an output-feedback export: its CasADi functions (predict, update, gate,
    mean prediction and, under field conditions, the set-up feedforward), its tables and the
    reading names (sensor readings, then the basic automation's torques under field conditions)."""
    _, est = make_controller(controller)
    est.reset(ctx, y_read)
    d = est.export_description()
    nz = model.nx + len(model.stands)
    h_index = [int(np.argmax(r)) for r in d.H]
    step_sx = augmented_step_function(model, dt, d.n_sub)
    # a torque reading with its own variance while its stand has no front strip: the update and gate
    # read the previous sample's schedule (the readings' time) as the filter does
    open_flags = d.open_flags if any(f is not None for f in d.open_flags) else None
    # the covariance prior as compact C (vibctl.native.kernels): the same numbers, a fraction of the code
    functions = [ekf_predict(model, step_sx, d.Q, f"{cname}_ekf_predict", covariance="kernel"),
                 ekf_update(h_index, d.R, nz, f"{cname}_ekf_update", d.R_open, open_flags, model.np_),
                 ekf_gate(h_index, d.R, nz, f"{cname}_ekf_gate", d.R_open, open_flags, model.np_),
                 ekf_mean(step_sx, f"{cname}_ekf_mean")]
    y_names = y_read
    auto = getattr(ctx, "automation", None)
    if auto is not None:
        # as the estimator evaluates it: auto.feedforward(pp), the speed-loop flag as pp says
        functions.append(load_feedforward_function(model, auto.x_ref, f"{cname}_ffwd"))
        y_names = y_read + tuple(f"{s}.automation_torque" for s in model.stands)
    li = lower_index(nz)
    ekf_data = {"z0": d.z0.copy(), "P0_lower": d.P0.ravel(order="F")[li],
                "zref": np.concatenate([ctx.trim.x, np.zeros(len(model.stands))]), "bound": d.bound.copy(),
                "h_index": h_index, "iuT": d.iuT, "ixI": d.ixI, "i_sl": d.i_sl, "delay": d.delay,
                "auto": auto is not None, "gate": d.gate,
                "gate_reset": d.gate_reset, "ny": len(y_read),
                "r_diag": np.diag(d.R).copy(), "stale_samples": d.stale_samples, "open_r": open_flags is not None}
    return functions, ekf_data, y_names
