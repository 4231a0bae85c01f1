"""The export of a designed controller: the LQR designs written here, the NMPC by :mod:`vibctl.export.nmpc`."""
from __future__ import annotations

import numpy as np

from vibctl import __version__
from vibctl.plant.params import ParameterError
from vibctl.registry import make_controller
from vibctl.controllers.bite import BiteFeedforward
from vibctl.loop.simulate import measurement_names
from vibctl.export.c_text import bite_tables, c_identifier, generated_numerics, header_text, source_text, state_fields
from vibctl.export.numerics import lqr_law
from vibctl.export.nmpc import export_nmpc
from vibctl.export.readme import readme_text, state_bytes_lp64
from vibctl.export.tables import drive_limit, lqr_tables
from vibctl.export.writer import EXPORTABLE, base_name, check_out_dir, ekf_part, validate_request, write_export

__all__ = ["EXPORTABLE", "export_controller"]


def _design(ctrl):
    return ctrl.inner if isinstance(ctrl, BiteFeedforward) else ctrl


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
    inner = _design(make_controller(controller)[0])
    if getattr(inner, "tail", None) is not None and getattr(inner, "neighbour_torque", False):
        # the neighbours' torque trims through a strip end (vibctl.controllers.tail) are Python only
        plain = f"{controller}{',' if ':' in controller else ':'}tail_brake=none"
        raise ParameterError(f"controller {controller}: its tail brake (tail_brake={inner.tail.gain:g}) has no C "
                             f"export; export {plain} (the design without it)")
    if not (np.isfinite(dt) and 1e-4 <= dt <= 0.05):
        raise ParameterError(f"dt={dt!r} s out of range; valid [1e-4, 0.05] s")
    out = check_out_dir(out)
    preset = preset or model.mill.name
    if base_name(controller).startswith("nmpc-"):
        return export_nmpc(model, controller, out, preset=preset, scenario=scenario, dt=dt, conditions=conditions)
    cname = c_identifier(base_name(controller))
    has_ekf = base_name(controller).endswith("+ekf")
    # the design's own tables (a design composed with the head-bite feedforward: the design inside)
    tables = lqr_tables(model, lambda: _design(make_controller(controller)[0]), scenario, dt, conditions)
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
    # under field conditions the drives' own torque limits from their readings, as the Python design
    # holds them (its DriveLimit), bound the torque trims, and their integrals are held while a drive
    # does not follow
    limit = drive_limit(model, tables, y_read) if has_ekf else None
    bite = None
    ff = make_controller(controller)[0]
    if isinstance(ff, BiteFeedforward):
        # the head-bite feedforward on the export's set-up: the stands it waits for, their constants
        ff.reset(tables.ctx)
        if ff.tracked():  # else no stand waits for a head on this pass: the C without it
            bite = bite_tables(ff, y_names, model.mill.stand_names)
    fields = state_fields(cname, has_ekf, sz, len(tables.flag_index), work, model.np_, ekf_data, limit, bite)
    dims = {"ny": len(y_names), "ny_read": len(y_read), "np": model.np_}
    h = header_text(cname, controller, preset, __version__, dt, len(y_names), model.nu, model.np_, model.nx,
                    model.nx + len(model.stands) if has_ekf else model.nx, fields, bite is not None)
    c = source_text(cname, controller, preset, __version__, numerics, tables, has_ekf, ekf_data, dims, limit, bite)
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
        "drive_limit": limit is not None,
        "bite": None if bite is None else {"stands": list(bite["stands"]), "amp_Nm": [float(a) for a in bite["amp_Nm"]],
                                           "source": bite["settings"].source, "speed": bite["settings"].speed},
        "configurations": [{"flags": [int(v) for v in cf.flags], "inputs": list(cf.inputs)} for cf in tables.configs],
        "flag_names": [model.schedule_names[i] for i in tables.flag_index],
        "vibctl": __version__,
    }
    meta["state_bytes_lp64"] = state_bytes_lp64(fields)
    readme = readme_text(meta, model, tables)
    write_export(out, cname, h, c, readme, meta)
    return meta
