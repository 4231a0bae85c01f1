"""Assertions for regression tests of a damping design (pytest or any test runner).

A control engineer pins a design with two kinds of checks:

* :func:`assert_damping`: the damping ratio of a stand's torsional mode in the **linear** closed
  loop (the 5-60 Hz mode with the largest participation of the stand's twist, docs/targets.md)
  is at least ``zeta_min``;
* :func:`assert_damping_grid`: the same on each of many plants (model mismatch: the design made
  once on the nominal model), batched (:func:`vibctl.analysis.closed_loop.damping_grid`);
* :func:`assert_reduction`: on the **nonlinear** plant, the stand's shaft-torque oscillation RMS
  in a window of a scenario is at most ``max_ratio`` times the baseline controller's on the same
  plant, same conditions, same seed; with ``max_trim_noise_Nm`` also the controller's torque-trim
  command above 30 Hz (``torque_trim_hf_rms_Nm`` of ``metrics.json``) is within that bound on
  every stand it drives (the drives' budget is 50 kN m, ``TRIM_NOISE_BUDGET_NM``).

A failure raises :class:`AssertionError` whose message gives the measured number, the limit,
the case and the ``vibctl`` command that reproduces it.  On success the measured figures are
returned, so a test can log them.

Examples
--------
>>> from vibctl.testing import assert_damping
>>> zeta = assert_damping("csp-f3", "lqr-drive", 0.5)
>>> bool(zeta >= 0.5)
True
"""
from __future__ import annotations

import math
import numbers
import shlex

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.registry import make_controller
from vibctl.controllers.lqr import LQRController
from vibctl.plant.model import build_model, MillModel
from vibctl.plant.params import apply_overrides
from vibctl.plant.presets import load_preset
from vibctl.loop.contracts import Context
from vibctl.plant.linearize import linearize, modes
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.trim import trim
from vibctl.analysis.metrics import compute_metrics, TRIM_NOISE_BUDGET_NM
from vibctl.loop.simulate import simulate
from vibctl.analysis.closed_loop import linearize_document, damping_grid
from vibctl.controllers.lqr import closed_loop_modes

__all__ = ["assert_damping", "assert_damping_grid", "assert_reduction", "TORSIONAL_BAND_HZ", "TRIM_NOISE_BUDGET_NM"]

TORSIONAL_BAND_HZ = (5.0, 60.0)


def _sets(items: dict | None, flag: str) -> str:
    return "".join(f" {flag} {shlex.quote(f'{k}={v}')}" for k, v in (items or {}).items())


def _controller(controller):
    """(controller, estimator, name) from a name / ``NAME:KEY=VALUE`` spec, an object, or a pair."""
    if isinstance(controller, str):
        c, e = make_controller(controller)
        return c, e, controller
    if isinstance(controller, tuple) and len(controller) == 2:
        c, e = controller
        return c, e, getattr(c, "name", type(c).__name__)
    if callable(controller) and hasattr(controller, "reset"):
        return controller, None, getattr(controller, "name", type(controller).__name__)
    raise TypeError(f"controller={controller!r}: expected a name (e.g. 'lqr-drive' or 'lqr-drive:q=0.3'), "
                    "a controller object or a (controller, estimator) pair")


def _model_and_preset(preset_or_model, overrides):
    if isinstance(preset_or_model, MillModel):
        mill = apply_overrides(preset_or_model.mill, overrides) if overrides else preset_or_model.mill
        return (build_model(mill) if overrides else preset_or_model), preset_or_model.mill.name
    if isinstance(preset_or_model, str):
        return build_model(load_preset(preset_or_model, overrides or None)), preset_or_model
    raise TypeError(f"preset_or_model={preset_or_model!r}: expected a preset name or a MillModel")


def assert_damping(preset_or_model, controller, zeta_min: float, *, stand: str = "F3", overrides=None,
                   conditions: str = "ideal", dt: float = 1e-3) -> float:
    """Assert that ``stand``'s torsional mode has damping ratio >= ``zeta_min`` in the linear closed loop.

    Parameters
    ----------
    preset_or_model : preset name (or path) or a :class:`~vibctl.plant.model.MillModel`.
    controller : ``none``, ``pi``, an LQR name (``lqr-drive``, ``lqr-tension``, ``lqr-combined``, with
        ``+ekf`` and ``NAME:KEY=VALUE`` settings), an LQR controller object, or ``(controller, estimator)``.
    zeta_min : the required damping ratio, in (0, 1).
    stand : the stand whose torsional mode is checked.
    overrides : dict ``NAME -> value`` applied to the model (as ``--set``).
    conditions : ``"ideal"`` or ``"field"``. A spec string is analysed as ``vibctl linearize
        --controller SPEC --conditions C`` does (:func:`vibctl.analysis.closed_loop.linearize_document`): an
        ``lqr-*+ekf`` design as its output-feedback loop (estimator, feedforward and, under
        ``field``, one sample each of measurement and computation delay), and the torsional mode
        is the one that document marks. A controller object is analysed as its state-feedback
        loop (:func:`vibctl.controllers.lqr.closed_loop_modes`), under ``ideal`` only.
    dt : controller sample time (s) of the discrete closed loop.

    Returns
    -------
    float
        The damping ratio found.

    Raises
    ------
    AssertionError : the damping ratio is below ``zeta_min`` (message: measured value, limit,
        frequency, case and the ``vibctl linearize`` command).

    Examples
    --------
    >>> assert_damping("csp-f3", "pi", 0.5)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    AssertionError: F3 torsional mode: zeta = 0.0... < zeta_min = 0.5 ...
    """
    if not (isinstance(zeta_min, (int, float)) and 0 < zeta_min < 1):
        raise ParameterError(f"zeta_min={zeta_min!r} out of range; valid (0, 1)")
    if conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={conditions!r}; valid: ideal, field")
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise TypeError(f"dt={dt!r} must be a number (float, s) in [1e-4, 0.05], not {type(dt).__name__}")
    if not (math.isfinite(dt) and 1e-4 <= dt <= 0.05):
        raise ParameterError(f"dt={dt!r} s out of range; valid [1e-4, 0.05] s")
    model, preset = _model_and_preset(preset_or_model, overrides)
    if stand not in model.stands:
        raise ParameterError(f"stand={stand!r}; valid: {', '.join(model.stands)}")
    if isinstance(controller, str):
        name = controller
        doc = linearize_document(model, "steady", controller, dt, conditions=conditions)
        tors = [m for m in doc["modes"] if m.get("torsional") and m["stand"] == stand]
        if not tors:
            raise AssertionError(f"{stand}: no torsional mode in the closed loop of {controller}")
        zeta, freq = float(tors[0]["zeta"]), float(tors[0]["freq_hz"])
    else:
        if conditions != "ideal":
            raise ParameterError("assert_damping: a controller object is analysed under conditions='ideal' "
                                 "only; give its spec string (e.g. 'lqr-drive+ekf:q=0.5') for 'field'")
        zeta, freq, name = _object_damping(model, controller, stand, dt)
    if not zeta >= zeta_min:
        cond = f" --conditions {conditions}" if conditions != "ideal" else ""
        cmd = (f"vibctl linearize --preset {shlex.quote(preset)} --controller {shlex.quote(name)}"
               f"{cond}{_sets(overrides, '--set')} --json")
        raise AssertionError(
            f"{stand} torsional mode: zeta = {zeta:.4f} < zeta_min = {zeta_min:g} "
            f"({freq:.2f} Hz; preset {preset}, controller {name}, overrides {dict(overrides or {})}, "
            f"conditions {conditions}); reproduce: {cmd}")
    return zeta


def assert_damping_grid(preset_or_model, controller: str, zeta_min: float, plants, *, stand: str = "F3",
                        overrides=None, conditions: str = "ideal", dt: float = 1e-3, threads: int = 1):
    """Assert that ``stand``'s torsional mode has damping ratio >= ``zeta_min`` in the linear closed loop
    of one design on every plant of a grid, and that every such loop is stable.

    The design (controller and estimator) is made once on the nominal model, as commissioned; each
    plant differs from it by the values of ``plants`` (model mismatch); the loops are those of
    :func:`assert_damping` with the plant's matrices, computed batched
    (:func:`vibctl.analysis.closed_loop.damping_grid`: 10^4 plants in seconds).

    Parameters
    ----------
    preset_or_model : preset name (or path) or a :class:`~vibctl.plant.model.MillModel` (the design model).
    controller : spec string: ``none``, ``pi``, ``lqr-drive``, ``lqr-tension``, ``lqr-combined``, with
        ``+ekf`` and ``NAME:KEY=VALUE`` settings.
    zeta_min : the required damping ratio, in (0, 1).
    plants : mapping ``NAME -> values``: the plants' absolute values of ``--set`` names (``F3.K``,
        ``F3.J_L``, ``F3.C``, ``F2-F3.E_s``, ``F3.mu_b``, ...), one per plant.
    stand : the stand whose torsional mode is checked.
    overrides : dict ``NAME -> value`` applied to the design model and every plant (as ``--set``).
    conditions : ``"ideal"`` or ``"field"`` (the output-feedback loop's delays).
    dt : controller sample time (s).
    threads : threads of the batched computation.

    Returns
    -------
    vibctl.analysis.closed_loop.DampingGrid
        Every plant's damping ratio and frequency.

    Raises
    ------
    AssertionError : a plant's damping ratio is below ``zeta_min``, its loop unstable, or it has no
        trim or no torsional mode (message: how many of the plants, the worst one's values, its
        damping and frequency, and the ``vibctl sweep --linear`` command that reproduces it).

    Examples
    --------
    >>> g = assert_damping_grid("csp-f3", "lqr-drive", 0.3, {"F3.K": [1.0e7, 1.1e7, 1.2e7]})
    >>> len(g.zeta)
    3
    """
    if not (isinstance(zeta_min, (int, float)) and not isinstance(zeta_min, bool) and 0 < zeta_min < 1):
        raise ParameterError(f"zeta_min={zeta_min!r} out of range; valid (0, 1)")
    if not isinstance(controller, str):
        raise TypeError(f"controller={controller!r}: assert_damping_grid takes a spec string, e.g. 'lqr-drive+ekf'")
    model, preset = _model_and_preset(preset_or_model, overrides)
    g = damping_grid(model, controller, plants, stand=stand, conditions=conditions, dt=dt, threads=threads)
    status = np.array(g.status)
    bad = (status != "ok") | ~g.stable | ~(np.nan_to_num(g.zeta, nan=-1.0) >= zeta_min)
    if not bad.any():
        return g
    # the worst plant: no trim / no mode first, then unstable, then the smallest damping ratio
    rank = np.where(status != "ok", -3.0, np.where(~g.stable, -2.0, np.nan_to_num(g.zeta, nan=-1.0)))
    w = int(np.argmin(rank))
    vals = dict(zip(g.names, (float(v) for v in g.values[w])))
    what = (g.error[w] if status[w] != "ok" else
            f"unstable loop (growth {g.growth_per_s[w]:.4g} 1/s; zeta {g.zeta[w]:.4f})" if not g.stable[w]
            else f"zeta = {g.zeta[w]:.4f} < zeta_min = {zeta_min:g} ({g.freq_hz[w]:.2f} Hz)")
    cond = f" --conditions {conditions}" if conditions != "ideal" else ""
    cmd = (f"vibctl sweep --linear --preset {shlex.quote(preset)} --scenario steady --controllers "
           f"{shlex.quote(controller)}{cond}{_sets(overrides, '--set')}"
           + "".join(f" --plant-set {shlex.quote(f'{k}={v!r}')}" for k, v in vals.items())
           + (f" --dt {dt:g}" if dt != 1e-3 else "") + " --out out/worst-plant")
    raise AssertionError(
        f"{stand} torsional mode on {int(bad.sum())} of {bad.size} plants below zeta_min = {zeta_min:g} or "
        f"unstable (smallest zeta {np.nanmin(g.zeta) if np.isfinite(g.zeta).any() else float('nan'):.4f}); worst "
        f"plant {vals}: {what}; preset {preset}, controller {controller}, overrides {dict(overrides or {})}, "
        f"conditions {conditions}; reproduce: {cmd}")


def _object_damping(model, controller, stand, dt):
    """(zeta, freq_hz, name) of ``stand``'s torsional mode for a controller object (state feedback)."""
    ctrl, _, name = _controller(controller)
    tr = trim(model, get_scenario("steady").initial_schedule(model))
    if not isinstance(ctrl, LQRController):
        if getattr(ctrl, "name", "") in ("none", "pi"):
            if not ctrl.speed_loop:
                p = tr.p.copy()
                p[model.schedule_index("speed_loop")] = 0.0
                tr = trim(model, p)
            ms = modes(linearize(model, tr).A, model.state_names, *TORSIONAL_BAND_HZ, stands=model.stands)
        else:
            raise ParameterError(f"controller {name}: no linear closed loop to analyse; assert_damping takes "
                                 "none, pi and the LQR designs")
    else:
        ctrl.reset(Context(model=model, trim=tr, dt=dt))
        ms = closed_loop_modes(ctrl, model, tr, dt, band_hz=TORSIONAL_BAND_HZ)
    ms = [m for m in ms if not m.stand.startswith("ctrl")]
    if not ms:
        raise AssertionError(f"{stand}: no oscillatory mode in {TORSIONAL_BAND_HZ} Hz")
    m = max(ms, key=lambda m: m.twist_participation.get(stand, 0.0))
    return float(m.zeta), float(m.freq_hz), name
def assert_reduction(preset: str, scenario: str, controller, *, max_ratio: float, baseline="pi",
                     window: str = "after", stand: str = "F3", conditions: str = "field", overrides=None,
                     plant_overrides=None, seed: int = 0, duration: float | None = None,
                     require_ok: bool = True, max_trim_noise_Nm: float | None = None) -> dict:
    """Assert that ``controller`` reduces ``stand``'s oscillation to at most ``max_ratio`` x the baseline's.

    Both run on the nonlinear plant through ``scenario`` with the same conditions, plant,
    design model and seed; the metric is ``shaft_torque_osc_rms_Nm`` of ``stand`` in ``window``.

    Parameters
    ----------
    preset : preset name (or path).
    scenario : scenario name.
    controller : a name (``lqr-drive+ekf``, ``NAME:KEY=VALUE`` settings), a controller object, or a
        ``(controller, estimator)`` pair.
    max_ratio : the largest allowed ratio to the baseline, > 0.
    baseline : the baseline controller (same forms), default ``pi``.
    window : metrics window (``after``, ``before``, ``all``, or a phase name).
    stand : the stand whose oscillation is compared.
    conditions : ``"field"`` (default) or ``"ideal"``.
    overrides : design-model overrides (``--set``); plant_overrides : plant only (``--plant-set``).
    seed : sensor-noise seed (the same for both runs).
    duration : run length in s (default: the scenario's).
    require_ok : also fail when a run's status is not ``ok``.
    max_trim_noise_Nm : if given (N m, > 0), also fail when the controller's torque-trim noise
        above 30 Hz (``torque_trim_hf_rms_Nm`` in ``window``, the first 0.5 s of the run not
        counted) exceeds it on any stand whose torque trim the controller commands; the
        drives' budget is :data:`TRIM_NOISE_BUDGET_NM` (50 kN m).  A window too short for the
        filter is a ``ParameterError`` quoting the reason.

    Returns
    -------
    dict
        ``ratio``, ``value_Nm``, ``baseline_Nm``, ``status``, ``baseline_status``; with
        ``max_trim_noise_Nm`` also ``trim_noise_Nm`` (stand -> torque-trim noise, N m, of the
        stands the controller drives).

    Raises
    ------
    AssertionError : ratio above ``max_ratio`` (or a status not ``ok``, or trim noise above
        ``max_trim_noise_Nm``); the message gives the numbers, the case and the two
        ``vibctl simulate`` commands.

    Examples
    --------
    >>> r = assert_reduction("csp-f3", "impact", "lqr-drive", max_ratio=0.6, conditions="ideal",
    ...                      duration=0.8)
    >>> bool(r["ratio"] < 0.6)
    True
    """
    if not (isinstance(max_ratio, (int, float)) and max_ratio > 0):
        raise ParameterError(f"max_ratio={max_ratio!r} must be > 0")
    if max_trim_noise_Nm is not None and not (isinstance(max_trim_noise_Nm, numbers.Real)
                                              and not isinstance(max_trim_noise_Nm, bool)
                                              and math.isfinite(max_trim_noise_Nm) and max_trim_noise_Nm > 0):
        raise ParameterError(f"max_trim_noise_Nm={max_trim_noise_Nm!r} must be a finite number > 0 (N m)")
    sc = get_scenario(scenario)
    model = build_model(load_preset(preset, overrides or None))
    if stand not in model.stands:
        raise ParameterError(f"stand={stand!r}; valid: {', '.join(model.stands)}")
    runs = {}
    for role, spec in (("controller", controller), ("baseline", baseline)):
        c, e, name = _controller(spec)
        r = simulate(model, sc, c, e, duration=duration, seed=seed, conditions=conditions,
                     plant_overrides=dict(plant_overrides or {}), faults=())
        m = compute_metrics(r)
        if window not in m["windows"]:
            raise ParameterError(f"window={window!r} not in scenario {scenario}; valid: {', '.join(m['windows'])}")
        if "absent" in m["windows"][window]:
            raise ParameterError(f"window={window!r} is absent: {m['windows'][window]['absent']}")
        runs[role] = (name, m["status"], m["windows"][window][stand]["shaft_torque_osc_rms_Nm"])
        if role == "controller":
            noise = _trim_noise(r, m["windows"][window], window) if max_trim_noise_Nm is not None else {}
    (cn, cs, cv), (bn, bs, bv) = runs["controller"], runs["baseline"]
    ratio = cv / bv if bv > 0 else float("inf")

    def cmd(name):
        return (f"vibctl simulate --preset {shlex.quote(preset)} --scenario {shlex.quote(scenario)} "
                f"--controller {shlex.quote(name)} --conditions {conditions}{_sets(overrides, '--set')}"
                f"{_sets(plant_overrides, '--plant-set')} --seed {seed}"
                + (f" --duration {duration:g}" if duration is not None else "") + f" --out out/{name.replace(':', '_')}")

    bad_status = require_ok and (cs != "ok" or bs != "ok")
    noisy = {s_: v for s_, v in noise.items() if not v <= max_trim_noise_Nm}
    if noisy:
        raise AssertionError(
            f"torque-trim noise above 30 Hz in window {window!r} exceeds max_trim_noise_Nm = {max_trim_noise_Nm:g} N m: "
            + ", ".join(f"{s_} {v:.4g} N m" for s_, v in noisy.items())
            + f" ({cn}, status {cs}; every driven stand: "
            + ", ".join(f"{s_} {v:.4g}" for s_, v in noise.items())
            + f" N m; oscillation ratio {ratio:.4f}); case: preset {preset}, scenario {scenario}, conditions "
            f"{conditions}, overrides {dict(overrides or {})}, plant_overrides {dict(plant_overrides or {})}, "
            f"seed {seed}; reproduce: {cmd(cn)}")
    if not ratio <= max_ratio or bad_status:
        what = (f"ratio = {ratio:.4f} > max_ratio = {max_ratio:g}" if not ratio <= max_ratio
                else f"status {cs!r} / baseline {bs!r} (ratio {ratio:.4f} <= {max_ratio:g})")
        raise AssertionError(
            f"{stand} shaft-torque oscillation RMS in window {window!r}: {what}: {cn} {cv:.4g} N m "
            f"(status {cs}) vs {bn} {bv:.4g} N m (status {bs}); case: preset {preset}, scenario {scenario}, "
            f"conditions {conditions}, overrides {dict(overrides or {})}, plant_overrides "
            f"{dict(plant_overrides or {})}, seed {seed}; reproduce: {cmd(cn)} ; {cmd(bn)}")
    out = {"ratio": float(ratio), "value_Nm": float(cv), "baseline_Nm": float(bv), "status": cs,
           "baseline_status": bs}
    if max_trim_noise_Nm is not None:
        out["trim_noise_Nm"] = dict(noise)
    return out


def _trim_noise(result, per_stand: dict, window: str) -> dict:
    """``stand -> torque_trim_hf_rms_Nm`` in the window for the stands whose torque trim the run commands."""
    out = {}
    for s in result.model.stands:
        name = f"{s}.torque_trim"
        if name not in result.signals or not np.any(np.asarray(result[name]) != 0.0):
            continue  # the controller does not drive this stand's torque trim
        m = per_stand.get(s, {})
        v = m.get("torque_trim_hf_rms_Nm")
        if v is None:
            raise ParameterError(f"window={window!r}: no torque-trim noise for {s}: "
                                 f"{m.get('hf_rms_absent', 'the window is too short')}")
        out[s] = float(v)
    return out
