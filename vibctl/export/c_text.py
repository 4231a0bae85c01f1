"""C text of an exported controller: CasADi-generated numerics plus a small templated runtime.

The numerics (EKF prediction with its exact Jacobian, the Joseph update, the gain law)
come from ``casadi.CodeGenerator`` on the functions of :mod:`vibctl.export.numerics`;
the runtime around them (state struct, init / reset / step, schedule selection, restart
and missing-reading handling) is the template below, filled with the design tables of
:mod:`vibctl.export.tables`.
"""
from __future__ import annotations

import math
import re

import casadi as ca
import numpy as np

from vibctl.estimation.ekf import GATE_MS_RATE
from vibctl.plant.params import ParameterError

__all__ = ["c_identifier", "c_literal", "generated_numerics", "c_array", "header_text", "source_text", "ekf_fields", "state_fields"]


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


HEADER = """\
/* {cname}.h -- {controller} for preset {preset}, exported by vibctl {version}.
 *
 * Sample time {dt_ms} ms.  Call {cname}_init once, then {cname}_step once per sample:
 * y = the {ny} readings of the sample (order in README.md, SI units),
 * u = the {nu} plant inputs to apply during the next sample (SI units).
 * No dynamic memory: the whole controller lives in one {cname}_state (C99, libm only).
 */
#ifndef {guard}
#define {guard}

#define {CN}_NY {ny}      /* readings per sample */
#define {CN}_NU {nu}      /* commands per sample */
#define {CN}_NP {np}      /* schedule entries */
#define {CN}_NX {nx}      /* plant states */
#define {CN}_NZ {nz}      /* estimator states */
#define {CN}_DT {dt!r}   /* sample time, s */

#define {CN}_OK 0        /* command computed from a full update */
#define {CN}_FALLBACK 1  /* command computed, degraded: a reading missing or no gain for the configuration */
#define {CN}_FAULT 2     /* estimator restarted or command not finite (u set to 0) */

typedef struct {{
{fields}
}} {cname}_state;

/* Initialise (or restart) the controller at its design point; returns {CN}_OK. */
int {cname}_init({cname}_state *s);
/* Same as {cname}_init: back to the design point, counters cleared. */
int {cname}_reset({cname}_state *s);
/* The schedule of the coming samples (strip presence, load and looper ramps, speed
   references; order in README.md) as the mill's tracking knows it; kept until the next call. */
int {cname}_set_schedule({cname}_state *s, const double *p);
/* One sample: readings y[{CN}_NY] -> commands u[{CN}_NU]; returns {CN}_OK / _FALLBACK / _FAULT. */
int {cname}_step({cname}_state *s, const double *y, double *u);

#endif
"""


def header_text(cname, controller, preset, version, dt, ny, nu, np_, nx, nz, fields) -> str:
    """The whole ``NAME.h``: sizes, status codes, the state struct (``fields`` from :func:`state_fields`), the API."""
    return HEADER.format(cname=cname, CN=cname.upper(), controller=controller, preset=preset, version=version,
                         dt_ms=f"{dt * 1e3:g}", dt=float(dt), ny=ny, nu=nu, np=np_, nx=nx, nz=nz,
                         guard=cname.upper() + "_H", fields=fields)


def ekf_fields(nz: int, nu: int, ns: int, np_: int, ekf: dict) -> list[str]:
    """Member declarations of the estimator part of a state struct (``nz`` estimator states, ``nu``
    plant inputs, ``ns`` stands, ``np_`` schedule entries, ``ekf`` the set-up: ``delay``, ``ny``)."""
    f = []
    npl = nz * (nz + 1) // 2
    D = ekf["delay"] + 1  # entries: the delay line plus the interval just appended
    f += [f"  double z[{nz}];          /* filter estimate [x; d] at the readings' time (d: extra load torque per stand, N m) */",
          f"  double P[{npl}];         /* its covariance, lower triangle column by column */",
          f"  double zf[{nz}];         /* estimate forward-predicted to the sample time */",
          f"  double z_tmp[{nz}];",
          f"  double P_tmp[{npl}];",
          f"  double p_prev[{np_}];",
          f"  double hist_u[{D * nu}];  /* inputs and schedules of the samples since the readings' time */",
          f"  double hist_p[{D * np_}];",
          f"  double innov[{ekf['ny']}];",
          f"  double s_innov[{ekf['ny']}];",
          f"  double tff[{ns}];",
          "  double nis;              /* normalised innovation squared of the last update */",
          f"  double y2[{ekf['ny']}];       /* running mean square of the accepted innovations (gate scale floor) */",
          f"  int streak[{ekf['ny']}];      /* consecutive gate rejections per reading */",
          f"  double y_last[{ekf['ny']}];   /* last finite reading (frozen-sensor detection) */",
          f"  int same[{ekf['ny']}];        /* consecutive samples the reading repeated bit for bit */",
          "  int n_hist;",
          "  int have_prev;",
          "  long rejected;           /* readings rejected by the innovation gate */"]
    return f


def state_fields(cname: str, has_ekf: bool, sz, nf: int, work: dict, np_: int, ekf: dict | None = None) -> str:
    """Member declarations of ``NAME_state``: estimator, controller states, counters, CasADi work arrays.

    ``sz`` are the padded law sizes, ``nf`` the number of strip-presence flags, ``work``
    the work sizes of :func:`generated_numerics`, ``np_`` the schedule length, ``ekf``
    the estimator set-up (``delay``, ``ny``) of an output-feedback export.
    """
    f = ekf_fields(sz.nx + sz.ns, sz.nu, sz.ns, np_, ekf) if has_ekf else []
    f += [f"  double p[{np_}];        /* schedule in use */",
          f"  double u_prev[{sz.nu}];   /* command returned by the last call */",
          f"  double u_act[{sz.nu}];    /* command that acted during the last sample */",
          f"  double ref[{sz.nx}];       /* reference of the state deviation */",
          f"  double c[{sz.nc}];         /* controller states (filters, input integrals, delayed command) */",
          f"  double w[{sz.nw}];         /* tooth-line feedforward states */",
          f"  double u_off[{sz.nu}];",
          "  double moving;           /* reference still moving toward the configuration's trim */",
          f"  double flags_prev[{nf}];",
          f"  unsigned char flags[{nf}]; /* strip-presence configuration in use */",
          "  int cfg;                 /* index of the gain-scheduled configuration */",
          "  int pending;             /* samples a new configuration has persisted */",
          f"  double tmp[{2 * sz.nx + sz.nc + sz.nw + 2 * sz.nu + 2}];",
          "  long restarts;           /* estimator restarts */",
          "  long missing_samples;    /* samples with a missing (non-finite) reading */",
          "  long fallbacks;          /* configurations without a designed gain */",
          "  long switches;           /* gain switches */",
          "  long saturated_samples;  /* samples with a clipped command */",
          f"  const double *arg[{work['arg']}];",
          f"  double *res[{work['res']}];",
          f"  int iw[{work['iw']}];",
          f"  double w_work[{work['w']}];"]
    return "\n".join(f)


SOURCE_HEAD = """\
/* {cname}.c -- {controller} for preset {preset}, exported by vibctl {version}.
 * The numerical functions below are generated by CasADi {casadi} from the functions the
 * Python design uses; the runtime at the end of the file is the vibctl export template.
 * Compiles with: cc -std=c99 -Wall -Wextra -Werror -O1 -c {cname}.c
 */
#include <math.h>
#include <string.h>
#include "{cname}.h"

"""

RUNTIME = """
/* ---------------------------------------------------------------- design tables */
#define NX_ {nx}
#define NU_ {nu}
#define NY_ {ny}
#define NP_ {np}
#define NS_ {ns}
#define NZ_ {nz}
#define NPL_ {npl}
#define M_ {m}
#define NC_ {nc}
#define NW_ {nw}
#define NF_ {nf}
#define NCFG_ {ncfg}
#define DEBOUNCE_ {debounce}
#define COMP_DELAY_ {comp}
{ekf_defs}
{tables}
typedef struct {{
  const int *flags;
  int nc;
  const int *active;
  const double *M, *Bc, *lo, *hi, *ffL, *ffH, *ffW, *Kw, *Sd, *Sel, *ref_target, *u_off_target, *trim_x;
  double has_ff, delay;
}} cfg_t_;

static const cfg_t_ CFG_[NCFG_] = {{
{cfg_rows}
}};

/* ---------------------------------------------------------------- runtime */
static void activate_(struct_t_ *s, int k)
{{
  int i;
  if (s->cfg < 0 || CFG_[k].nc != CFG_[s->cfg].nc) {{
    for (i = 0; i < NC_; ++i) s->c[i] = 0.0;
  }}
  for (i = 0; i < NW_; ++i) s->w[i] = 0.0;
  s->cfg = k;
  s->moving = 1.0;
}}

static int reschedule_(struct_t_ *s, const double *x)
{{
  unsigned char dest[NF_];
  int i, k, same = 1, old;
  for (i = 0; i < NF_; ++i) {{
    double v = s->p[FLAG_INDEX_[i]], dv = v - s->flags_prev[i];
    s->flags_prev[i] = v;
    dest[i] = (unsigned char)(dv < -1e-12 ? 0 : (dv > 1e-12 ? 1 : v > 0.5));
    if (dest[i] != s->flags[i]) same = 0;
  }}
  if (same) {{ s->pending = 0; return 0; }}
  if (++s->pending < DEBOUNCE_) return 0;
  s->pending = 0;
  memcpy(s->flags, dest, sizeof dest);
  old = s->cfg;
  for (k = 0; k < NCFG_; ++k) {{
    for (i = 0; i < NF_ && CFG_[k].flags[i] == dest[i]; ++i) {{}}
    if (i == NF_) break;
  }}
  if (k == NCFG_) {{ /* no gain designed for this configuration: keep the previous one */
    s->fallbacks++;
    activate_(s, old);
    return 1;
  }}
  activate_(s, k);
  s->switches++;
  for (i = 0; i < NX_; ++i)  /* states new to the design start at their present value */
    if (CFG_[k].active[i] && !CFG_[old].active[i]) s->ref[i] = x[i];
  return 0;
}}

int {cname}_init(struct_t_ *s)
{{
  int i;
  memset(s, 0, sizeof *s);
{init_ekf}
  memcpy(s->p, P_INIT_, sizeof s->p);
  memcpy(s->ref, X_INIT_, sizeof s->ref);
  for (i = 0; i < NF_; ++i) {{
    s->flags_prev[i] = P_INIT_[FLAG_INDEX_[i]];
    s->flags[i] = (unsigned char)(s->flags_prev[i] > 0.5);
  }}
  s->cfg = 0;
  for (i = 0; i < NC_; ++i) s->c[i] = 0.0;
  activate_(s, 0);
  return {CN}_OK;
}}

{reset_schedule}
int {cname}_step(struct_t_ *s, const double *y, double *u)
{{
  int i, status = {CN}_OK;
  const double *x, *d;
  const cfg_t_ *g;
  double *ref_n = s->tmp, *c_n = ref_n + NX_, *w_n = c_n + NC_, *uo_n = w_n + NW_, *mv_n = uo_n + NU_;
  double *sat = mv_n + 1, *u_n = sat + 1;
{step_ekf}
  if (reschedule_(s, x)) status = {CN}_FALLBACK;
  g = &CFG_[s->cfg];
  s->arg[0] = x; s->arg[1] = s->ref; s->arg[2] = s->c; s->arg[3] = s->w; s->arg[4] = d;
  s->arg[5] = s->u_off; s->arg[6] = &s->moving; s->arg[7] = g->M; s->arg[8] = g->Bc; s->arg[9] = g->lo;
  s->arg[10] = g->hi; s->arg[11] = g->ffL; s->arg[12] = g->ffH; s->arg[13] = g->ffW; s->arg[14] = g->Kw;
  s->arg[15] = &g->has_ff; s->arg[16] = g->Sd; s->arg[17] = &g->delay; s->arg[18] = g->Sel;
  s->arg[19] = g->ref_target; s->arg[20] = g->u_off_target;
  s->res[0] = u_n; s->res[1] = ref_n; s->res[2] = c_n; s->res[3] = w_n; s->res[4] = uo_n; s->res[5] = mv_n;
  s->res[6] = sat;
  {cname}_law(s->arg, s->res, s->iw, s->w_work, 0);
  memcpy(s->ref, ref_n, sizeof s->ref);
  memcpy(s->c, c_n, sizeof s->c);
  memcpy(s->w, w_n, sizeof s->w);
  memcpy(s->u_off, uo_n, sizeof s->u_off);
  s->moving = *mv_n;
  if (*sat > 0.5) s->saturated_samples++;
  for (i = 0; i < NU_; ++i) {{
    if (!isfinite(u_n[i])) {{
      for (i = 0; i < NU_; ++i) u_n[i] = 0.0;
      status = {CN}_FAULT;
      break;
    }}
  }}
  /* the command that acts during the next sample: this one, or under a computation delay the last one */
  memcpy(s->u_act, COMP_DELAY_ ? s->u_prev : u_n, sizeof s->u_act);
  for (i = 0; i < NU_; ++i) u[i] = s->u_prev[i] = u_n[i];
  return status;
}}
"""

INIT_EKF = """\
  memcpy(s->z, Z_INIT_, sizeof s->z);
  memcpy(s->zf, Z_INIT_, sizeof s->zf);
  memcpy(s->P, P0_, sizeof s->P);
  memcpy(s->y2, R_DIAG_, sizeof s->y2);
  for (i = 0; i < NY_; ++i) s->y_last[i] = NAN;
  s->have_prev = 0;
  s->n_hist = 0;"""

STEP_EKF = """\
  {{
    double yc[NY_], mask[NY_];
    int n_ok = 0, j, k, fine;
    if (s->have_prev) {{ /* the interval since the last sample: its input and schedule */
      double *uu = s->hist_u + NU_ * s->n_hist, *pp = s->hist_p + NP_ * s->n_hist;
      memcpy(uu, s->u_act, sizeof s->u_act);
      memcpy(pp, s->p_prev, sizeof s->p_prev);
#if HAS_AUTO_
      /* the model's speed loop opened, the basic automation's torque that acted as input */
      pp[I_SL_] = 0.0;
      s->arg[0] = pp; s->res[0] = s->tff;
      {cname}_ffwd(s->arg, s->res, s->iw, s->w_work, 0);
      for (j = 0; j < NS_; ++j) uu[IUT_[j]] += y[NY_ + j] - s->z[IXI_[j]] - s->tff[j];
#endif
      s->n_hist++;
    }}
    if (s->n_hist > DELAY_) {{ /* prior at the readings' time */
      s->arg[0] = s->z; s->arg[1] = s->P; s->arg[2] = s->hist_u; s->arg[3] = s->hist_p;
      s->res[0] = s->z_tmp; s->res[1] = s->P_tmp;
      {cname}_ekf_predict(s->arg, s->res, s->iw, s->w_work, 0);
      memcpy(s->z, s->z_tmp, sizeof s->z);
      memcpy(s->P, s->P_tmp, sizeof s->P);
      s->n_hist--;
      memmove(s->hist_u, s->hist_u + NU_, sizeof(double) * NU_ * (size_t)s->n_hist);
      memmove(s->hist_p, s->hist_p + NP_, sizeof(double) * NP_ * (size_t)s->n_hist);
    }}
    for (i = 0; i < NY_; ++i) {{ /* a missing reading (NaN) is left out of this update */
      int ok = isfinite(y[i]) != 0;
      yc[i] = ok ? y[i] : 0.0;
      mask[i] = ok ? 1.0 : 0.0;
      n_ok += ok;
    }}
    if (n_ok < NY_) {{ s->missing_samples++; status = {CN}_FALLBACK; }}
#if STALE_SAMPLES_ > 0
    for (i = 0; i < NY_; ++i) {{ /* a reading repeated bit for bit STALE_SAMPLES_ times running is a frozen sensor */
      int ok = mask[i] > 0.5;
      s->same[i] = (ok && y[i] == s->y_last[i]) ? s->same[i] + 1 : 0;
      if (ok) s->y_last[i] = y[i];
      if (s->same[i] >= STALE_SAMPLES_) {{ s->rejected++; mask[i] = 0.0; n_ok--; status = {CN}_FALLBACK; }}
    }}
#endif
#if HAS_GATE_
    if (n_ok > 0) {{ /* chi-square gate per reading; rejected GATE_RESET_ times running it is a real change: accepted */
      s->arg[0] = s->z; s->arg[1] = s->P; s->arg[2] = yc; s->arg[3] = s->y2; s->res[0] = s->innov; s->res[1] = s->s_innov;
      {cname}_ekf_gate(s->arg, s->res, s->iw, s->w_work, 0);
      for (i = 0; i < NY_; ++i) {{
        double e2 = s->innov[i] * s->innov[i];
        int bad = mask[i] > 0.5 && !(e2 <= GATE_ * s->s_innov[i]);
        int lost = bad && s->streak[i] + 1 >= GATE_RESET_;
        s->streak[i] = bad ? s->streak[i] + 1 : 0;
        if (lost) {{ s->streak[i] = 0; bad = 0; }}
        if (mask[i] > 0.5 && !bad) s->y2[i] += GATE_MS_RATE_ * (e2 - s->y2[i]);
        if (bad) {{ s->rejected++; mask[i] = 0.0; n_ok--; status = {CN}_FALLBACK; }}
      }}
    }}
#endif
    if (n_ok > 0) {{
      s->arg[0] = s->z; s->arg[1] = s->P; s->arg[2] = yc; s->arg[3] = mask;
      s->res[0] = s->z_tmp; s->res[1] = s->P_tmp; s->res[2] = &s->nis;
      {cname}_ekf_update(s->arg, s->res, s->iw, s->w_work, 0);
      memcpy(s->z, s->z_tmp, sizeof s->z);
      memcpy(s->P, s->P_tmp, sizeof s->P);
    }}
    fine = 1;  /* finite, within the physical bounds around the trim, variances >= 0 */
    for (i = 0; i < NZ_; ++i)
      if (!(fabs(s->z[i] - ZREF_[i]) <= BOUND_[i])) fine = 0;
    for (j = 0; j < NZ_; ++j)
      if (!(s->P[j * NZ_ - j * (j - 1) / 2] >= 0.0)) fine = 0;
    if (!fine) {{ /* restart at the trim of the configuration the schedule names, initial covariance */
      const double *xr = X_INIT_;
      for (k = 0; k < NCFG_; ++k) {{
        for (j = 0; j < NF_ && CFG_[k].flags[j] == (s->p[FLAG_INDEX_[j]] > 0.5); ++j) {{}}
        if (j == NF_) {{ xr = CFG_[k].trim_x; break; }}
      }}
      for (i = 0; i < NZ_; ++i) s->z[i] = i < NX_ ? xr[i] : 0.0;
      memcpy(s->P, P0_, sizeof s->P);
      for (i = 0; i < NY_; ++i) s->streak[i] = 0;
      s->restarts++;
      s->n_hist = 0;
      status = {CN}_FAULT;
    }}
    memcpy(s->p_prev, s->p, sizeof s->p_prev);
    s->have_prev = 1;
    memcpy(s->zf, s->z, sizeof s->zf);
    for (k = 0; k < s->n_hist; ++k) {{ /* forward prediction through the measurement delay (mean only) */
      s->arg[0] = s->zf; s->arg[1] = s->hist_u + NU_ * k; s->arg[2] = s->hist_p + NP_ * k;
      s->res[0] = s->z_tmp;
      {cname}_ekf_mean(s->arg, s->res, s->iw, s->w_work, 0);
      memcpy(s->zf, s->z_tmp, sizeof s->zf);
    }}
    x = s->zf;
    d = s->zf + NX_;
  }}"""

STEP_SF = """\
  x = y;  /* state feedback: the readings are the plant state */
  d = ZERO_D_;"""


def source_text(cname, controller, preset, version, numerics, tables, has_ekf, ekf_data, dims) -> str:
    """The whole ``NAME.c``: the generated ``numerics``, the design ``tables`` and the runtime template.

    ``ekf_data`` holds the estimator's tables (initial state and covariance, bounds,
    reading indices, gate, delays) of an output-feedback export; ``dims`` the reading
    counts (``ny_read``: sensor readings) and the schedule length ``np``.
    """
    sz = tables.sizes
    nz = sz.nx + sz.ns
    tab = []
    tab.append(c_array("int", "FLAG_INDEX_", tables.flag_index))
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
                              f"#define STALE_SAMPLES_ {int(e['stale_samples'] or 0)}"])
    else:
        tab.append(c_array("double", "ZERO_D_", np.zeros(sz.ns)))
    rows = []
    for k, c in enumerate(tables.configs):
        for nm in ("M", "Bc", "lo", "hi", "ffL", "ffH", "ffW", "Kw", "Sd", "Sel", "ref_target", "u_off_target",
                   "trim_x"):
            tab.append(c_array("double", f"{nm}_{k}_", getattr(c, nm)))
        tab.append(c_array("int", f"FLAGS_{k}_", c.flags))
        tab.append(c_array("int", f"ACTIVE_{k}_", c.active))
        rows.append(f"  {{FLAGS_{k}_, {c.nc}, ACTIVE_{k}_, M_{k}_, Bc_{k}_, lo_{k}_, hi_{k}_, ffL_{k}_, ffH_{k}_, ffW_{k}_, "
                    f"Kw_{k}_, Sd_{k}_, Sel_{k}_, ref_target_{k}_, u_off_target_{k}_, trim_x_{k}_, {_lit(c.has_ff)}, "
                    f"{_lit(c.delay)}}}")
    CN = cname.upper()
    rt = RUNTIME.format(cname=cname, CN=CN, nx=sz.nx, nu=sz.nu, ny=dims["ny_read"], np=dims["np"], ns=sz.ns, nz=nz,
                        npl=nz * (nz + 1) // 2, m=sz.m, nc=sz.nc, nw=sz.nw, nf=len(tables.flag_index),
                        ncfg=len(tables.configs), debounce=tables.debounce, tables="\n".join(tab),
                        comp=int(tables.comp_delay), ekf_defs=ekf_defs,
                        cfg_rows=",\n".join(rows),
                        init_ekf=INIT_EKF if has_ekf else "", reset_schedule=reset_and_schedule_c(cname, CN),
                        step_ekf=STEP_EKF.format(cname=cname, CN=CN) if has_ekf else STEP_SF)
    rt = rt.replace("struct_t_", f"{cname}_state")
    head = SOURCE_HEAD.format(cname=cname, controller=controller, preset=preset, version=version, casadi=ca.__version__)
    return head + numerics + rt


def reset_and_schedule_c(cname: str, CN: str) -> str:
    """C of ``NAME_reset`` (a fresh init) and ``NAME_set_schedule`` (a finite schedule vector), shared by every export."""
    return f"""int {cname}_reset(struct_t_ *s)
{{
  return {cname}_init(s);
}}

int {cname}_set_schedule(struct_t_ *s, const double *p)
{{
  int i;
  for (i = 0; i < NP_; ++i)
    if (!isfinite(p[i])) return {CN}_FAULT;
  memcpy(s->p, p, sizeof s->p);
  return {CN}_OK;
}}
"""
