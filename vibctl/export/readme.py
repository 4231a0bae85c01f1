"""``README.md`` of an exported controller: API, signal order and units, sample time, memory, design point."""
from __future__ import annotations

import re

__all__ = ["readme_text", "nmpc_readme_text", "state_bytes_lp64"]

_UNITS = {
    "omega_M": "rad/s (motor side)", "motor_torque": "N m", "tension": "Pa (strip stress)", "looper_angle": "rad",
    "twist": "rad", "omega_L": "rad/s (roll side)", "speed_int": "N m (speed-PI integrator)",
    "looper_rate": "rad/s", "looper_int": "m/s (looper integrator)",
    "torque_trim": "N m, added to the speed PI's torque reference", "speed_trim": "rad/s, added to the speed reference",
    "looper_torque": "N m, added to the looper motor torque",
    "load": "0..1, strip in the stand (ramps over 10 ms)", "force_factor": "1, rolling-force factor",
    "omega_ref": "rad/s, motor speed reference", "present": "0/1, strip in the gap",
    "looper_ff": "0..1, looper tension feedforward", "entry_tension": "0/1, back tension at the mill entry",
    "exit_tension": "0/1, front tension at the mill exit", "excitation": "0/1 (ignored by the estimator)",
    "automation_torque": "N m, torque reference the stand's speed PI sent during the last sample",
    "speed_loop": "0/1, speed PI loops closed",
}

_SIZES = {"double": 8, "long": 8, "int": 4, "unsigned char": 1}


def state_bytes_lp64(fields: str) -> int:
    """``sizeof`` of the generated state struct on an LP64 target (x86-64, aarch64), from its field list."""
    off = 0
    align_max = 1
    for line in fields.splitlines():
        mt = re.match(r"\s*(const double \*|double \*|unsigned char|double|long|int)\s*\w+(?:\[(\d+)\])?;", line)
        if not mt:
            continue
        t, n = mt.group(1), int(mt.group(2) or 1)
        size = 8 if "*" in t else _SIZES[t]
        off = -(-off // size) * size + size * n
        align_max = max(align_max, size)
    return -(-off // align_max) * align_max


def _unit(name: str) -> str:
    return _UNITS.get(name.split(".")[-1], "SI")


def _table(names, values=None) -> str:
    rows = ["| index | signal | unit |" + (" design point |" if values is not None else ""),
            "|---:|---|---|" + ("---:|" if values is not None else "")]
    for i, n in enumerate(names):
        rows.append(f"| {i} | `{n}` | {_unit(n)} |" + (f" {values[i]:.6g} |" if values is not None else ""))
    return "\n".join(rows)


def _bite_text(cn: str, meta: dict) -> str:
    """The README's paragraph on the head-bite feedforward of an export that carries it (else empty)."""
    b = meta.get("bite")
    if not b:
        return ""
    amps = ", ".join(f"{s} {a / 1e6:.3g} MN m" for s, a in zip(b["stands"], b["amp_Nm"]))
    return (f"\n\nThe head-bite feedforward waits for a head at {', '.join(b['stands'])} (pulse {amps}; tracked from "
            f"the stand before's {b['source']} on its speed {b['speed']}). Before each `{cn}_step` call "
            f"`{cn}_set_clock(&ctl, t_s)` with the mill's clock of the sample, and hand each head detection over once, "
            f"in that clock: `{cn}_head_event(&ctl, stand, source, in_run, t_s)` (`stand` the number of the stand the "
            f"head flies to, 0 the first; `source` 0 the load cell of the stand before, `t_s` when its detection was "
            f"known; 1 its hot-metal detector, `t_s` the estimated bite there; 2 the schedule's; `in_run` 1 for that "
            f"stand's bite detected during the pass). `bt_fired` counts the pulses started; the pulse is in the "
            f"command returned.")


def readme_text(meta: dict, model, tables, state_bytes: int | None = None) -> str:
    cn = meta["name"]
    CN = cn.upper()
    ekf = meta["estimator"] == "ekf"
    cfg_lines = []
    for k, c in enumerate(meta["configurations"]):
        on = [n for n, f in zip(meta["flag_names"], c["flags"]) if f]
        cfg_lines.append(f"{k}. {', '.join(on) or '(no strip)'}" + (" -- initial" if k == 0 else ""))
    if ekf:
        cond = (f"`{meta['conditions']}`: readings {meta['meas_delay_steps']} sample(s) old (the estimator filters at "
                f"their time and predicts forward), computation delay {meta['comp_delay_steps']} sample(s) "
                + ("(the command returned at sample k is the one for sample k+1, designed into the LQR)."
                   if meta["comp_delay_steps"] else "(the command returned at sample k acts during sample k)."))
        stale = (f"A reading repeated bit for bit on {meta['stale_samples']} samples running (frozen sensor) or "
                 if meta.get("stale_samples") else "A reading ")
        gate = (f"  {stale}outside the innovation "
                "gate (chi-square, 1 dof, on the larger of the predicted innovation variance and the running mean "
                f"square of the accepted innovations) is rejected (`FALLBACK`); a channel rejected on "
                f"{meta.get('gate_reset', 5)} samples running is a real change and accepted.")
    else:
        cond = (f"`{meta['conditions']}`: the readings are the plant state of the sample; the command returned "
                "at sample k acts during sample k.")
        gate = ""
    drive_limit = ("\n\nThe drives' own torque limits: a motor-torque reading short of the current loop's response to "
                   "the torque reference that acted (the automation's torque, the last readings, plus the trim) on "
                   "several samples in a row holds that drive's limit at the reading; the torque trim is clipped so "
                   "that the automation's reference plus the trim stays within it, and the trim's input integral is "
                   "held while the torque does not follow (as the Python design, docs/export.md)."
                   if meta.get("drive_limit") else "")
    y_desc = ("the sensor readings of one sample (a missing reading is passed as NaN: it is left out of "
              "that sample's estimator update and the step returns `FALLBACK`)" if ekf else
              "the full plant state (state feedback; order below)")
    return f"""# `{cn}`: {meta['controller']} for preset `{meta['preset']}`

Exported by vibctl {meta['vibctl']} (`vibctl export --preset {meta['preset']} --controller {meta['controller']}
--conditions {meta['conditions']} --scenario {meta['scenario']}`).
C99, no dynamic memory, libm only: `{cn}.h`, `{cn}.c`.
Compile: `cc -std=c99 -Wall -Wextra -Werror -O1 -c {cn}.c` and link with `-lm`.

- **Sample time**: {meta['dt'] * 1e3:g} ms (`{CN}_DT` s). Call `{cn}_step` once per sample.
- **Conditions**: {cond}
- **Memory**: one `{cn}_state` ({state_bytes or state_bytes_lp64_from_meta(meta)} bytes on an LP64 target:
  estimator, controller states, work arrays); the design tables are `static const` in the object code.
- **Design point**: the trim of the first sample of the `{meta['scenario']}` pass (table below);
  {'an EKF estimates the plant state and one extra load torque per stand from the readings; ' if ekf else ''}
  the LQR gain is scheduled on the strip-presence configuration.

## API

```c
#include "{cn}.h"
static {cn}_state ctl;                       /* static or on the stack: nothing is allocated */
{cn}_init(&ctl);                             /* at the design point; {cn}_reset(&ctl) restarts */
/* every {meta['dt'] * 1e3:g} ms: */
{cn}_set_schedule(&ctl, p);                  /* when the mill tracking's schedule changes ({CN}_NP values) */
int status = {cn}_step(&ctl, y, u);          /* y[{CN}_NY] readings -> u[{CN}_NU] commands */
```

`{cn}_step` returns `{CN}_OK` (0), `{CN}_FALLBACK` (1: command computed but degraded -- a reading
was missing, or the strip configuration has no designed gain and the previous one is kept) or
`{CN}_FAULT` (2: the estimate left its physical bounds and the estimator restarted at the trim
of the configuration the schedule names with the initial covariance, or the command was not
finite and is returned as zeros).{gate}  Counters in the state: `restarts`, `missing_samples`, `fallbacks`, `switches`
(gain switches), `saturated_samples`{', `rejected` (gated readings)' if ekf else ''}, `integrals_held` (samples with a
torque trim's input integral held while its drive's torque did not follow{'' if meta.get('drive_limit') else '; 0: this export has no drive-limit model'}).{drive_limit}{_bite_text(cn, meta)}

The schedule `p` is the strip-presence and set-up information of the pass (what the mill's
tracking and pass schedule know); the controller keeps the last one given and starts from the
design point's.  The gain switches {tables.debounce} samples after the strip-presence flags change.

## Readings `y` ({meta['ny']}): {y_desc}

{_table(meta['y_names'])}

## Commands `u` ({meta['nu']})

Trims added to the basic automation (the speed PI loops stay closed); a trim the design does
not use is 0.

{_table(meta['u_names'])}

## Schedule `p` ({meta['np']}) and the design point

{_table(meta['p_names'], tables.p0)}

Plant state at the design point (the estimator's initial estimate and the controller's reference):

{_table(model.state_names, tables.x0)}

## Gain-scheduled configurations

{chr(10).join(cfg_lines)}
"""


def state_bytes_lp64_from_meta(meta) -> str:
    return str(meta.get("state_bytes_lp64", "see check.json"))


def nmpc_readme_text(meta: dict, model, ctx) -> str:
    """``README.md`` of an exported ``nmpc-drive+ekf``: API (with the split step), signals, timing, QP solver."""
    cn = meta["name"]
    CN = cn.upper()
    nm = meta["nmpc"]
    cfg_lines = []
    for k, c in enumerate(meta["configurations"]):
        on = [n for n, f in zip(meta["flag_names"], c["flags"]) if f]
        cfg_lines.append(f"{k}. {', '.join(on) or '(no strip)'}" + (" -- initial" if k == 0 else ""))
    delay = (f"readings {meta['meas_delay_steps']} sample(s) old (the estimator filters at their time and predicts "
             f"forward), computation delay {meta['comp_delay_steps']} sample(s): the command returned at sample k "
             f"acts during sample k+{meta['comp_delay_steps']}, and the NMPC predicts its state through the commands "
             "already computed and not yet applied" if meta["comp_delay_steps"] else
             "the command returned at sample k acts during sample k")
    u_name = ", ".join(f"`{n}`" for n in nm["u_name"])
    iv = int(nm.get("interval", 1))
    blocking = (f" (move blocking: the input is held over {iv} samples per interval, the plan shifts by one "
                f"interval every {iv} samples)" if iv > 1 else "")
    if nm["qp_solver_c"] == "none":
        qp_text = ("No QP solver behind it: a sample the fast path does not solve within the corrections "
                   "gets the fallback command (the shifted previous plan; the LQR law after "
                   f"{nm['horizon']} such samples in a row) and returns `{CN}_FALLBACK`, so a sample costs at "
                   f"most {nm['max_corrections'] + 1} fast feedbacks and {nm['max_corrections']} Riccati "
                   "sweeps besides the estimator and the preparation.  The Python design with "
                   "`qp_solver=none` does exactly this; `check.json` states which designs the C was "
                   "compared with and the difference to each.")
    elif nm["qp_solver_c"] == "ipm":
        qp_text = ("Only when that fails the QP's interior point: Mehrotra's primal-dual predictor-corrector "
                   "with a Riccati recursion over the horizon per iteration (the QP without its exogenous "
                   f"tooth-line states), at most {nm.get('qp_iter_max', 50)} iterations to a KKT residual of "
                   f"{nm.get('qp_tol', 1e-8):g} (scaled), every iteration in the generated code of the "
                   "Python design's own compiled function; a sample it does not solve gets the fallback "
                   f"command and returns `{CN}_FALLBACK`.  The Python design with `qp_solver=ipm` (the "
                   "default of `nmpc-drive+ekf`) runs the same code; such a sample takes a few hundred microseconds "
                   "(`c_work_us_max` in `check.json`: the slowest step's work alone; `c_step_us_max` and "
                   "`c_step_us_p999` add the interruptions of the machine the check ran on).")
    elif nm["qp_solver_c"] == "condensed":
        qp_text = ("Only when that fails the QP condensed onto the stage controls (the states eliminated by the "
                   "stage dynamics) and solved by CasADi's active-set QP solver `qrqp` (generated C), "
                   "warm-started from the fast path's last guess and repeated cold where that fails, then the "
                   "interior point of `qp_solver=ipm` (generated C) on the same QP where qrqp fails both; a sample "
                   f"none solves gets the fallback command and returns `{CN}_FALLBACK`.  The Python design "
                   "with `qp_solver=condensed` runs the same algorithm; such a sample takes about 1-6 ms here "
                   "(`c_feedback_us_max` in `check.json`), more than the sample time.")
    else:
        qp_text = (f"Only when that fails CasADi's active-set QP solver `{nm['qp_solver_c']}` (generated C) on "
                   f"the full QP.  The Python design uses `{nm['qp_solver_python']}` there; `check.json` states "
                   f"which design the C was compared with and the difference to each.  `{nm['qp_solver_c']}` "
                   "starts from an empty active set: such a sample takes milliseconds (`c_feedback_us_p99` "
                   "in `check.json`), more than the sample time; the step is not real time on those samples.")
    return f"""# `{cn}`: {meta['controller']} for preset `{meta['preset']}`

Exported by vibctl {meta['vibctl']} (`vibctl export --preset {meta['preset']} --controller {meta['controller']}
--conditions {meta['conditions']} --scenario {meta['scenario']}`).
C99, no dynamic memory, libm only: `{cn}.h`, `{cn}.c`.
Compile: `cc -std=c99 -Wall -Wextra -Werror -O1 -c {cn}.c` and link with `-lm` (the flags of the
check; built for the drive's CPU, e.g. `-O3 -march=native` here, the step is faster:
`c_step_us_*_cpu_tuned` in `check.json`).

- **Sample time**: {meta['dt'] * 1e3:g} ms (`{CN}_DT` s). Call `{cn}_step` once per sample, or
  `{cn}_feedback` and, once the command is out, `{cn}_prepare`.
- **Conditions**: `{meta['conditions']}`: {delay}.
- **Controller**: real-time-iteration NMPC of stand {nm['stand']}'s torque trim ({u_name},
  bounds {nm['u_lb'][0]:.6g} .. {nm['u_ub'][0]:.6g} N m), horizon {nm['horizon']} shooting intervals of
  {nm.get('shooting_interval_s', meta['dt']) * 1e3:g} ms{blocking} of the nonlinear drive model (RK4),
  tooth-line internal model at {', '.join(f'{w:.6g}' for w in nm['lines_rad_s']) or 'none'} rad/s,
  terminal weight and fallback gain from the LQR of the same cost at the design point; an EKF
  estimates the plant state and one extra load torque per stand from the readings.  The command
  is clipped every sample to its bounds and to the rate bound over one sample.
- **QP**: every sample first the Riccati solution of the active set guessed from the last plan
  and its KKT check (up to {nm['max_corrections']} active-set corrections, each one more Riccati
  sweep). {qp_text}
- **Memory**: one `{cn}_state` ({meta.get('state_bytes_lp64', 'see check.json')} bytes on an LP64
  target: estimator, plan, prepared QP, work arrays of the generated functions); the design tables
  are `static const` in the object code.
- **Design point**: the trim of the first sample of the `{meta['scenario']}` pass (table below).

## API

```c
#include "{cn}.h"
static {cn}_state ctl;                       /* static: nothing is allocated */
{cn}_init(&ctl);                             /* at the design point; {cn}_reset(&ctl) restarts */
/* every {meta['dt'] * 1e3:g} ms: */
{cn}_set_schedule(&ctl, p);                  /* when the mill tracking's schedule changes ({CN}_NP values) */
int status = {cn}_feedback(&ctl, y, u);      /* y[{CN}_NY] readings -> u[{CN}_NU] commands: send u now */
{cn}_prepare(&ctl);                          /* then the next sample's linearization and QP set-up */
/* or both in one call: status = {cn}_step(&ctl, y, u); */
```

The step returns `{CN}_OK` (0), `{CN}_FALLBACK` (1: a reading was missing or rejected, or the
QP failed and the command is the shifted previous plan's, the LQR law's or the previous
command) or `{CN}_FAULT` (2: the estimate left its physical bounds and the estimator restarted
at the trim of the configuration the schedule names).  The command is always finite and within
the input and rate bounds.  Counters in the state: {', '.join(f'`{c}`' for c in meta['counters'])}.{_bite_text(cn, meta)}

## Readings `y` ({meta['ny']}): the sensor readings of one sample (NaN: missing)

{_table(meta['y_names'])}

## Commands `u` ({meta['nu']})

Trims added to the basic automation (the speed PI loops stay closed); a trim the design does
not use is 0.

{_table(meta['u_names'])}

## Schedule `p` ({meta['np']}) and the design point

{_table(meta['p_names'], ctx.trim.p)}

Plant state at the design point (the estimator's initial estimate):

{_table(model.state_names, ctx.trim.x)}

## Estimator restart points (strip configurations)

{chr(10).join(cfg_lines)}
"""
