"""C text of an exported controller: CasADi-generated numerics plus a small templated runtime.

The numerics (EKF prediction with its exact Jacobian, the Joseph update, the gain law)
come from ``casadi.CodeGenerator`` on the functions of :mod:`vibctl.export.numerics`;
the runtime around them (state struct, init / reset / step, schedule selection, restart
and missing-reading handling, the head-bite feedforward's tracker and pulse) is C in the template files of ``vibctl/export/templates``
(package data, read by :mod:`vibctl.export.templating`), filled with the design tables of
:mod:`vibctl.export.tables`.
"""
from __future__ import annotations

import math
import re

import casadi as ca
import numpy as np

from vibctl.estimation.ekf import GATE_MS_RATE
from vibctl.controllers.lqr import LIMIT_SAMPLES
from vibctl.plant.params import ParameterError
from vibctl.export.templating import fill, template

__all__ = ["bite_tables", "bite_c", "BITE_SOURCES", "c_identifier", "c_literal", "generated_numerics", "c_array",
           "header_text", "source_head", "source_text", "ekf_fields", "state_fields"]


def c_identifier(name: str) -> str:
    """Controller name as a C identifier: ``lqr-drive+ekf`` -> ``lqr_drive_ekf``."""
    s = re.sub(r"[^0-9A-Za-z_]+", "_", name).strip("_").lower()
    if not s or s[0].isdigit():
        s = "c_" + s
    return s


# a function definition at file level: return type (and qualifiers), name, parameters, opening brace
_FN_DEF = re.compile(r"^(?:[A-Za-z_][\w]*\**\s+\**)+(\w+)\(([^)]*)\)\s*\{\s*$")
_IO_INCLUDES = ("#include <stdarg.h>", "#include <stdio.h>")


def _void_unused(src: str) -> str:
    """Mark every parameter of every generated function as possibly unused (``(void)p;``).

    CasADi's generated entry points take the full ``(arg, res, iw, w, mem)`` signature
    whether or not a function needs all of it (and the QP solver's printing helpers keep
    theirs with printing compiled out); ``-Wextra -Werror`` would refuse that.
    """
    out = []
    lines = src.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        out.append(line)
        i += 1
        head = line
        # a signature over several lines: joined up to its opening brace
        while (re.match(r"^[A-Za-z_]", head) and "(" in head and not head.rstrip().endswith(("{", ";"))
               and i < len(lines) and len(head) < 2000):
            out.append(lines[i])
            head = head.rstrip() + " " + lines[i].strip()
            i += 1
        mt = _FN_DEF.match(head)
        if not mt or mt.group(2).strip() in ("", "void"):
            continue
        for par in mt.group(2).split(","):
            nm = re.findall(r"(\w+)\s*$", par.strip())
            if nm:
                out.append(f"  (void){nm[0]};")
    return "\n".join(out) + "\n"


def generated_numerics(cname: str, functions) -> tuple[str, dict]:
    """C source of ``functions`` (one CodeGenerator, internal symbols prefixed ``cname_``) and work sizes."""
    cg = ca.CodeGenerator(cname, {"with_header": False, "casadi_int": "int", "casadi_real": "double"})
    for f in functions:
        cg.add(f)
    src = _void_unused(cg.dump())
    if not re.search(r"\b(v?s?n?printf|va_start|va_list|fputs|puts|FILE)\b", src):
        # the QP solver's printing is compiled out (no CASADI_SNPRINTF): libm is the only dependency
        src = "\n".join(ln for ln in src.splitlines() if ln.strip() not in _IO_INCLUDES) + "\n"
    sizes = {"arg": max(f.sz_arg() for f in functions), "res": max(f.sz_res() for f in functions),
             "iw": max(max(f.sz_iw() for f in functions), 1), "w": max(max(f.sz_w() for f in functions), 1)}
    return src, sizes


def c_literal(v: float) -> str:
    """``v`` as a C double literal that reads back to the same double (ParameterError if not finite)."""
    v = float(v)
    if not math.isfinite(v):
        raise ParameterError(f"design table entry {v!r} is not finite; cannot export")
    r = repr(v)
    return r if ("e" in r or "." in r) else r + ".0"


_lit = c_literal  # the short name of the table code below


def c_array(ctype: str, name: str, values, per_line: int = 6) -> str:
    """``static const ctype name[n] = {...};`` with exact (round-trip) literals, column-major for matrices."""
    a = np.asarray(values)
    flat = a.ravel(order="F") if a.ndim > 1 else a.ravel()
    if ctype == "double":
        items = [_lit(v) for v in flat]
    else:
        items = [str(int(v)) for v in flat]
    if not items:
        items = ["0"]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return f"static const {ctype} {name}[{len(items)}] = {{\n  " + ",\n  ".join(lines) + "\n};\n"


def header_text(cname, controller, preset, version, dt, ny, nu, np_, nx, nz, fields, bite: bool = False) -> str:
    """The whole ``NAME.h``: sizes, status codes, the state struct (``fields`` from :func:`state_fields`), the API
    (with ``bite`` the head-bite feedforward's clock and head events)."""
    return fill("header.h.in", cname=cname, CN=cname.upper(), controller=controller, preset=preset,
                version=version, dt_ms=f"{dt * 1e3:g}", dt=repr(float(dt)), ny=ny, nu=nu, np=np_, nx=nx, nz=nz,
                guard=cname.upper() + "_H", fields=fields,
                bite_api=fill("bite_api.h.in", cname=cname) if bite else "") + "\n"


def ekf_fields(nz: int, nu: int, ns: int, np_: int, ekf: dict) -> list[str]:
    """Member declarations of the estimator part of a state struct (``nz`` estimator states, ``nu``
    plant inputs, ``ns`` stands, ``np_`` schedule entries, ``ekf`` the set-up: ``delay``, ``ny``)."""
    D = ekf["delay"] + 1  # entries: the delay line plus the interval just appended
    return fill("ekf_fields.h.in", nz=nz, npl=nz * (nz + 1) // 2, np=np_, nhist_u=D * nu, nhist_p=D * np_,
                ny=ekf["ny"], ns=ns).splitlines()


def state_fields(cname: str, has_ekf: bool, sz, nf: int, work: dict, np_: int, ekf: dict | None = None,
                 drive_limit=None, bite=None) -> str:
    """Member declarations of ``NAME_state``: estimator, controller states, counters, CasADi work arrays.

    ``sz`` are the padded law sizes, ``nf`` the number of strip-presence flags, ``work``
    the work sizes of :func:`generated_numerics`, ``np_`` the schedule length, ``ekf``
    the estimator set-up (``delay``, ``ny``) of an output-feedback export, ``drive_limit`` the
    :class:`~vibctl.controllers.lqr.DriveLimit` of a field export (:func:`vibctl.export.tables.drive_limit`),
    ``bite`` the head-bite feedforward's tables (:func:`bite_tables`; ``None``: none).
    """
    f = ekf_fields(sz.nx + sz.ns, sz.nu, sz.ns, np_, ekf) if has_ekf else []
    n_resp = (drive_limit.delay + 1 if drive_limit is not None else 1) * sz.ns
    f += fill("lqr_state_fields.h.in", np=np_, nu=sz.nu, nx=sz.nx, nc=sz.nc, nw=sz.nw, nf=nf, ns=sz.ns, m=sz.m,
              ndl_resp=n_resp, ndl_u=2 * sz.ns, ntmp=2 * sz.nx + sz.nc + sz.nw + 2 * sz.nu + 2, **work).splitlines()
    if bite is not None:
        f += fill("bite_fields.h.in", nb=len(bite["stands"])).splitlines()
    return "\n".join(f)


def source_head(cname, controller, preset, version) -> str:
    """The comment and includes at the top of ``NAME.c``, up to the generated numerics (blank line included)."""
    return fill("source_head.c.in", cname=cname, controller=controller, preset=preset, version=version,
                casadi=ca.__version__) + "\n\n"


def source_text(cname, controller, preset, version, numerics, tables, has_ekf, ekf_data, dims,
                drive_limit=None, bite=None) -> str:
    """The whole ``NAME.c``: the generated ``numerics``, the design ``tables`` and the runtime template.

    ``ekf_data`` holds the estimator's tables (initial state and covariance, bounds,
    reading indices, gate, delays) of an output-feedback export; ``dims`` the reading
    counts (``ny_read``: sensor readings) and the schedule length ``np``; ``drive_limit`` the
    :class:`~vibctl.controllers.lqr.DriveLimit` whose limits, current-loop model and margins become
    the drive-limit tables (``None``: the design's bounds alone, no integral held); ``bite`` the
    head-bite feedforward's tables (:func:`bite_tables`; ``None``: none), its pulse added to the
    command after the design's law and bounds, in the command the estimator predicts with.
    """
    sz = tables.sizes
    nz = sz.nx + sz.ns
    tab = []
    tab.append(c_array("int", "FLAG_INDEX_", tables.flag_index))
    tab.append(c_array("int", "BITE_TWIST_", tables.bite_twist))
    tab.append(c_array("double", "P_INIT_", tables.p0))
    tab.append(c_array("double", "X_INIT_", tables.x0))
    ekf_defs = ""
    if has_ekf:
        e = ekf_data
        tab.append(c_array("double", "Z_INIT_", e["z0"]))
        tab.append(c_array("double", "P0_", e["P0_lower"]))
        tab.append(c_array("double", "R_DIAG_", e["r_diag"]))
        tab.append(c_array("double", "ZREF_", e["zref"]))
        tab.append(c_array("double", "BOUND_", np.where(np.isfinite(e["bound"]), e["bound"], 1e300)))
        if e["auto"]:
            tab.append(c_array("int", "IUT_", e["iuT"]))
            tab.append(c_array("int", "IXI_", e["ixI"]))
        ekf_defs = "\n".join([f"#define DELAY_ {e['delay']}", f"#define HAS_AUTO_ {int(e['auto'])}",
                              f"#define I_SL_ {e['i_sl']}", f"#define HAS_GATE_ {int(e['gate'] is not None)}",
                              f"#define GATE_ {_lit(e['gate'] or 0.0)}", f"#define GATE_RESET_ {e['gate_reset']}",
                              f"#define GATE_MS_RATE_ {_lit(GATE_MS_RATE)}",
                              f"#define STALE_SAMPLES_ {int(e['stale_samples'] or 0)}",
                              f"#define HAS_OPEN_R_ {int(bool(e.get('open_r')))}"])
    else:
        tab.append(c_array("double", "ZERO_D_", np.zeros(sz.ns)))
    tab.append(_drive_limit_tables(drive_limit, sz.ns))
    rows = []
    for k, c in enumerate(tables.configs):
        for nm in ("M", "Bc", "lo", "hi", "ffL", "ffH", "ffW", "Kw", "Sd", "Sel", "ref_target", "u_off_target",
                   "trim_x", "live"):
            tab.append(c_array("double", f"{nm}_{k}_", getattr(c, nm)))
        tab.append(c_array("int", f"FLAGS_{k}_", c.flags))
        tab.append(c_array("int", f"ACTIVE_{k}_", c.active))
        tab.append(c_array("int", f"JT_{k}_", c.torque_rows))
        tab.append(c_array("int", f"ST_{k}_", c.torque_stands))
        rows.append(f"  {{FLAGS_{k}_, {c.nc}, ACTIVE_{k}_, M_{k}_, Bc_{k}_, lo_{k}_, hi_{k}_, ffL_{k}_, ffH_{k}_, ffW_{k}_, "
                    f"Kw_{k}_, Sd_{k}_, Sel_{k}_, ref_target_{k}_, u_off_target_{k}_, trim_x_{k}_, live_{k}_, {_lit(c.has_ff)}, "
                    f"{_lit(c.delay)}, JT_{k}_, ST_{k}_, {len(c.torque_rows)}, {int(c.q_start)}}}")
    CN = cname.upper()
    rt = fill("lqr_runtime.c.in", cname=cname, CN=CN, nx=sz.nx, nu=sz.nu, ny=dims["ny_read"], np=dims["np"], ns=sz.ns, nz=nz,
                        npl=nz * (nz + 1) // 2, m=sz.m, nc=sz.nc, nw=sz.nw, nf=len(tables.flag_index),
                        ncfg=len(tables.configs), debounce=tables.debounce, tables="\n".join(tab),
                        comp=int(tables.comp_delay), ekf_defs=ekf_defs,
                        cfg_rows=",\n".join(rows),
                        init_ekf=template("ekf_init.c.in") if has_ekf else "",
                        reset_schedule=reset_and_schedule_c(cname, CN),
                        step_ekf=fill("ekf_step.c.in", cname=cname, CN=CN) if has_ekf else template("sf_step.c.in"),
                        bite_code=bite_c(cname, CN, bite) if bite is not None else "",
                        bite_call="  bite_step_(s, y, u_n);\n" if bite is not None else "")
    return source_head(cname, controller, preset, version) + numerics + "\n" + rt + "\n"


def _drive_limit_tables(lim, ns: int) -> str:
    """C tables and macros of the drives' torque limits as their readings show them: the arrays and
    constants of ``lim`` (a :class:`~vibctl.controllers.lqr.DriveLimit`), exact literals; ``HAS_DL_ 0``
    without one."""
    if lim is None:
        return "#define HAS_DL_ 0\n#define DL_DELAY_ 0\n"
    out = ["#define HAS_DL_ 1", f"#define DL_DELAY_ {int(lim.delay)}", f"#define DL_SAMPLES_ {int(LIMIT_SAMPLES)}",
           f"#define DL_RELAX_ {_lit(lim.relax)}", ""]
    text = "\n".join(out)
    for nm, v in (("DL_IY_", lim.iy), ("DL_IU_", lim.iu)):
        text += c_array("int", nm, v)
    for nm, v in (("DL_TMAX_", lim.T_max), ("DL_A_", lim.a), ("DL_RATE_", lim.rate), ("DL_MARGIN_", lim.margin),
                  ("DL_MARGIN_HELD_", lim.margin_held)):
        if np.asarray(v).shape != (ns,):
            raise ParameterError(f"drive-limit table {nm} has shape {np.asarray(v).shape}; expected ({ns},)")
        text += c_array("double", nm, v)
    return text


def reset_and_schedule_c(cname: str, CN: str) -> str:
    """C of ``NAME_reset`` (a fresh init) and ``NAME_set_schedule`` (a finite schedule vector), shared by every export."""
    return fill("reset_schedule.c.in", cname=cname, CN=CN) + "\n"


BITE_SOURCES = ("load_cell", "hmd", "schedule")  # the source codes of NAME_head_event, in order


def bite_tables(ff, y_names, stand_names) -> dict:
    """The tables of a head-bite feedforward ``ff`` (a :class:`~vibctl.controllers.bite.BiteFeedforward`
    reset on the export's set-up): its settings and, per stand it waits for
    (:meth:`~vibctl.controllers.bite.BiteFeedforward.tracked`), the constants of its tracking and
    pulse; ``y_names`` the readings in the C's order (the upstream motor speed's index), ``stand_names``
    the mill's stands (a stand's number in ``NAME_head_event``)."""
    st, tr = ff.settings, ff.tracked()
    names, stands = list(y_names), list(stand_names)
    return {"settings": st, "stands": [d["stand"] for d in tr],
            "stand_index": [stands.index(d["stand"]) for d in tr],
            "i_u": [d["i_u"] for d in tr], "i_load": [d["i_load"] for d in tr], "i_ref": [d["i_ref"] for d in tr],
            "i_speed": [names.index(f"{d['up']}.omega_M") if f"{d['up']}.omega_M" in names else -1 for d in tr],
            "v_per_omega": [d["v_per_omega"] for d in tr], "distance_m": [d["distance_m"] for d in tr],
            "transit_s": [d["transit_s"] for d in tr], "lam_cross": [d["lam_cross"] for d in tr],
            "amp_Nm": [d["amp_Nm"] for d in tr],
            "delay_steps": tr[0]["delay_steps"] if tr else 0, "dt": tr[0]["dt"] if tr else 0.0,
            "t_ahead_s": tr[0]["t_ahead_s"] if tr else 0.0}


def bite_c(cname: str, CN: str, bite: dict) -> str:
    """C of the head-bite feedforward (template ``bite_ff.c.in``) with its tables (:func:`bite_tables`):
    ``NAME_set_clock``, ``NAME_head_event`` and the pulse added in ``NAME_step``."""
    st, n = bite["settings"], len(bite["stands"])
    pad = (lambda v: list(v) if n else [0])  # C has no empty arrays: one unused entry
    tab = [f"#define BT_N_ {n}", f"#define BT_LOAD_CELL_ 0", f"#define BT_SCHEDULE_ 2",
           f"#define BT_SOURCE_ {BITE_SOURCES.index(st.source)}", f"#define BT_MEASURED_ {int(st.speed == 'measured')}",
           f"#define BT_DELAY_ {int(bite['delay_steps'])}", f"#define BT_DT_ {c_literal(bite['dt'])}",
           f"#define BT_AHEAD_ {c_literal(bite['t_ahead_s'])}", f"#define BT_LEAD_ {c_literal(st.lead_s)}",
           f"#define BT_ON_ {c_literal(st.on_s)}", f"#define BT_BRAKE_ {c_literal(st.brake_s)}",
           f"#define BT_SHIFT_ {c_literal(st.shift_s)}", ""]
    text = "\n".join(tab)
    for nm, key in (("BT_STAND_", "stand_index"), ("BT_IU_", "i_u"), ("BT_ILOAD_", "i_load"), ("BT_IREF_", "i_ref"),
                    ("BT_ISPEED_", "i_speed")):
        text += c_array("int", nm, pad(bite[key]))
    for nm, key in (("BT_VPO_", "v_per_omega"), ("BT_DIST_", "distance_m"), ("BT_TRANSIT_", "transit_s"),
                    ("BT_LAM_", "lam_cross"), ("BT_AMP_", "amp_Nm")):
        text += c_array("double", nm, pad(bite[key]))
    return fill("bite_ff.c.in", cname=cname, CN=CN, bite_tables=text)
