"""Write an exported controller: ``DIR/NAME.h``, ``DIR/NAME.c``, ``DIR/README.md``, ``DIR/export.json``."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from vibctl import __version__
from vibctl.plant.params import ParameterError
from vibctl.registry import CONTROLLER_NAMES, make_controller
from vibctl.loop.simulate import measurement_names
from vibctl.export.c_text import c_identifier, generated_numerics, header_text, source_text, state_fields
from vibctl.export.numerics import ekf_gate, ekf_mean, ekf_predict, ekf_update, load_feedforward_function, lower_index, lqr_law
from vibctl.export.tables import lqr_tables, run_context

__all__ = ["EXPORTABLE", "export_controller", "check_out_dir", "validate_request", "base_name"]

EXPORTABLE = ("lqr-drive", "lqr-tension", "lqr-drive+ekf", "lqr-tension+ekf", "nmpc-drive+ekf")


def base_name(controller: str) -> str:
    """The controller name of a ``NAME[:KEY=VALUE,...]`` spec (settings checked by the registry)."""
    if ":" not in controller:
        return controller
    from vibctl.registry import parse_controller_spec

    return parse_controller_spec(controller)[0]


def validate_request(controller: str, conditions: str) -> None:
    """ParameterError for a controller name (``NAME[:KEY=VALUE,...]``) or conditions the export does not take."""
    if conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={conditions!r}; valid: ideal, field")
    controller = base_name(controller)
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
    import inspect

    from vibctl.loop.simulate import simulate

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
    from vibctl.estimation.ekf import augmented_step_function

    _, est = make_controller(controller)
    est.reset(ctx, y_read)
    d = est.export_description()
    nz = model.nx + len(model.stands)
    h_index = [int(np.argmax(r)) for r in d.H]
    step_sx = augmented_step_function(model, dt, d.n_sub)
    functions = [ekf_predict(model, step_sx, d.Q, f"{cname}_ekf_predict"),
                 ekf_update(h_index, d.R, nz, f"{cname}_ekf_update"),
                 ekf_gate(h_index, d.R, nz, f"{cname}_ekf_gate"),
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
                "r_diag": np.diag(d.R).copy(), "stale_samples": d.stale_samples}
    return functions, ekf_data, y_names


def export_controller(model, controller: str, out, *, preset: str | None = None, scenario: str = "tail-out",
                      dt: float = 1e-3, conditions: str = "ideal") -> dict:
    """Write ``controller`` designed on ``model`` as self-contained C99 into ``out``.

    Parameters
    ----------
    model : the design model (:func:`vibctl.plant.model.build_model`).
    controller : one of :data:`EXPORTABLE` (``lqr-drive``, ``lqr-tension``, their ``+ekf`` variants and
        ``nmpc-drive+ekf``, see :mod:`vibctl.export.nmpc`), optionally with settings
        (``NAME:KEY=VALUE,...`` as for :func:`vibctl.registry.make_controller`; the C names stay
        NAME's).
    out : output folder (created).
    preset : preset name recorded in the files (default ``model.mill.name``).
    scenario : the pass whose set-up the controller starts from (initial trim and strip
        configuration) and whose configurations it is scheduled for first.
    dt : sample time in s.
    conditions : ``"ideal"`` or ``"field"`` (state-feedback names refused under ``field``).

    Returns
    -------
    dict
        The contents of ``out/export.json`` (names, sizes, signal order).

    Examples
    --------
    >>> import tempfile
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> m = build_model(load_preset("csp-f3"))
    >>> meta = export_controller(m, "lqr-drive", tempfile.mkdtemp())
    >>> meta["name"], meta["ny"] == m.nx
    ('lqr_drive', True)
    """
    validate_request(controller, conditions)
    if not (np.isfinite(dt) and 1e-4 <= dt <= 0.05):
        raise ParameterError(f"dt={dt!r} s out of range; valid [1e-4, 0.05] s")
    out = check_out_dir(out)
    preset = preset or model.mill.name
    if base_name(controller).startswith("nmpc-"):
        from vibctl.export.nmpc import export_nmpc

        return export_nmpc(model, controller, out, preset=preset, scenario=scenario, dt=dt, conditions=conditions)
    cname = c_identifier(base_name(controller))
    has_ekf = base_name(controller).endswith("+ekf")
    tables = lqr_tables(model, lambda: make_controller(controller)[0], scenario, dt, conditions)
    sz = tables.sizes
    law = lqr_law(sz, tables.a_ref, tables.state_scale, f"{cname}_law", comp_delay=tables.comp_delay)
    functions = [law]
    ekf_data = None
    y_read = tuple(measurement_names(model)) if has_ekf else tuple(model.state_names)
    y_names = y_read
    if has_ekf:
        ekf_functions, ekf_data, y_names = ekf_part(model, controller, tables.ctx, cname, dt, y_read)
        functions = ekf_functions[:4] + [law] + ekf_functions[4:]
    numerics, work = generated_numerics(cname, functions)
    fields = state_fields(cname, has_ekf, sz, len(tables.flag_index), work, model.np_, ekf_data)
    dims = {"ny": len(y_names), "ny_read": len(y_read), "np": model.np_}
    h = header_text(cname, controller, preset, __version__, dt, len(y_names), model.nu, model.np_, model.nx,
                    model.nx + len(model.stands) if has_ekf else model.nx, fields)
    c = source_text(cname, controller, preset, __version__, numerics, tables, has_ekf, ekf_data, dims)
    meta = {
        "name": cname, "controller": controller, "preset": preset, "scenario": scenario, "conditions": conditions,
        "dt": float(dt), "ny": len(y_names), "nu": model.nu, "np": model.np_, "nx": model.nx,
        "y_names": list(y_names), "u_names": list(model.input_names), "p_names": list(model.schedule_names),
        "estimator": "ekf" if has_ekf else None,
        "meas_delay_steps": int(getattr(tables.ctx, "meas_delay_steps", 0) or 0),
        "comp_delay_steps": int(tables.comp_delay),
        "automation_inputs": bool(ekf_data and ekf_data["auto"]),
        "stale_samples": int(ekf_data["stale_samples"] or 0) if ekf_data else 0,
        "gate_reset": int(ekf_data["gate_reset"]) if ekf_data else 0,
        "configurations": [{"flags": [int(v) for v in cf.flags], "inputs": list(cf.inputs)} for cf in tables.configs],
        "flag_names": [model.schedule_names[i] for i in tables.flag_index],
        "vibctl": __version__,
    }
    from vibctl.export.readme import readme_text, state_bytes_lp64

    meta["state_bytes_lp64"] = state_bytes_lp64(fields)
    readme = readme_text(meta, model, tables)
    write_export(out, cname, h, c, readme, meta)
    return meta
