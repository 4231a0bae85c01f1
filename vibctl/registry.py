"""Controller names (see docs/contract.md) and settings to controller and estimator objects.

``none``, ``pi``, ``lqr-drive``, ``lqr-tension``, ``lqr-combined``, ``nmpc-drive``,
``nmpc-tension``; a state-feedback design with ``+ekf`` appended runs as output
feedback on the EKF's estimate (e.g. ``lqr-drive+ekf``).

Settings follow the name as ``NAME:KEY=VALUE,...`` (the same string on the command
line and in the API): a key is a keyword of the controller class (see its
docstring), ``weights.FIELD`` / ``limits.FIELD`` for the structured ones and
``ekf.FIELD`` (an :class:`~vibctl.estimation.ekf.EKFTuning` field) for the estimator of a
``+ekf`` variant.  Values are numbers, ``true``/``false`` (or ``1``/``0``), ``none``,
words, or ``;``-separated lists (``stands=F2;F3``).

>>> c, e = make_controller("lqr-drive+ekf:q=0.3,feedforward=0")
>>> c.q, c.feedforward, c.name
(0.3, False, 'lqr-drive+ekf:q=0.3,feedforward=0')
"""
from __future__ import annotations

import dataclasses
import inspect
import re
import importlib

from vibctl.plant.params import ParameterError

__all__ = ["CONTROLLER_NAMES", "make_controller", "controller_names", "parse_controller_spec",
           "controller_settings", "controller_class", "split_controller_list"]

_BASE = ("none", "pi", "lqr-drive", "lqr-tension", "lqr-combined", "nmpc-drive", "nmpc-tension")
CONTROLLER_NAMES = _BASE + tuple(f"{n}+ekf" for n in _BASE if n not in ("none", "pi"))


def controller_names() -> tuple[str, ...]:
    """Every valid controller name (without settings)."""
    return CONTROLLER_NAMES


# Output feedback.  The drive-side LQR's output-feedback design (lqr-drive+ekf, lqr-combined+ekf)
# is chosen on its linear closed loop with the estimator and both delays in it by
# vibctl.controllers.lqg_design.tune_output_feedback (csp-f2-f4; performance after tail-out, noise
# in steady; every 5-60 Hz mode with F3 twist participation >= 5 % at zeta >= 0.5 in both
# configurations; benchmarks/bench_field_design.py --tune): LQR weights x2, a 26 Hz input
# filter designed into the LQR (with the computation delay its state is the applied command),
# the EKF's load random walk at 1x the expected load rate, the tooth-line feedforward advanced
# 11 samples (+ the loop's delays).  Predicted: tooth-line ratio to pi 0.117, trim noise
# 38.8 kN m, smallest F3 zeta 0.556; simulated (field, seed 0): 0.144 of pi, 38.8 kN m.
# Weights x1-1.5 leave a 24-26 Hz mode sharing F3's twist at zeta 0.41-0.47; load random-walk
# gain 1.5 at x2 predicts 47 kN m.  The ideal-conditions tuning (50 Hz, gain 5, lead 8) gives
# 144 kN m of trim noise under field conditions.  Other +ekf designs keep gain 5.
EKF_LOAD_RW_GAIN = 5.0
LQG_LOAD_RW_GAIN = 1.0
LQR_EKF_OPTIONS = {"q": 2.0, "feedforward_lead": 11, "input_filter_hz": 26.0}
# nmpc-drive on the EKF's estimate: a costlier input rate than the state-feedback default (the
# estimate's noise would otherwise drive the trim bang-bang between its bounds), but not too
# costly: at scale 7e3 N m the slow trim let the speed-tension mode of a plant whose strip
# modulus differs from the design's (both gaps' E_s x0.5 / x1.5) settle into a limit cycle that
# slackened the strip (0.935 / 0.445 of pi, strip_slack); scale 1e5 gives 0.171 / 0.444, ok
# (2e4: 0.463 slack / 0.437; 5e4: 0.320 slack / 0.452; 2e5: 0.164 / 0.465), but on E_s x0.5 the
# F3-F4 tension oscillation still grows after the event at 1e5 (half peak-to-peak 0.24 -> 0.94e7 Pa
# over 1 s; with the native EKF's rounding the strip goes slack at 5.73 s); at 1.25e5 it levels off
# (0.68 -> 0.41e7 Pa): 0.165 / 0.438, ok (1.5e5: 0.167 / 0.456, but HPIPM on 7-10 samples of the
# nominal run, one of which the C export's qrqp solves differently).  A lighter
# twist-rate weight; the tooth-line states of the disturbance model advanced by 10 samples
# against the lag of the EKF's random-walk load-torque estimate; the neighbouring tensions
# predicted with a soft floor at 30 % of their set points (without it, at 1e5: x1.5 goes slack
# at 0.347, x0.5 0.153 ok).
# Measured under field conditions, csp-f2-f4 tail-out, F3 after the event / pi on the same plant,
# seed 0: 0.054 on the design plant (0.052 at 1e5, 0.047 at 7e3; benchmarks/bench_nmpc_field.py,
# with the mismatched plants: all ok, at most 0.085 outside the E_s cases).
# Up to 10 active-set corrections of the fast path: at 1e5 on the nominal tail-out run no sample
# needed more than 6 (0: 56 %, 1: 29 %, 2: 10 %, 3-6: 5 %; with 3, 17 samples went to HPIPM's
# interior point, 2.5-3.5 ms here); at 1.25e5, 2-13 of 2000 samples need HPIPM on the nominal and
# the F3 mismatched plants.
# Real time: horizon 15 at 1 ms (15 ms of prediction; the LQR terminal cost of the same stage cost
# carries the tail).  Field, csp-f2-f4 tail-out, seed 0, 3 runs at load average 0.9: full step (EKF
# + controller) median 0.18 ms, p99 0.42 ms, 1 sample per run over 1 ms, the one HPIPM solves
# (horizon 30: 0.27 / 0.57 ms, 3-4); F3 after the event 0.053 of pi (horizon 30: 0.054; seeds 0-4
# 0.047-0.053); the mismatch matrix of benchmarks/bench_nmpc_field.py all ok, at most 0.405 (E_s
# x1.5; x0.5: 0.167; with HPIPM on the reduced QP below: 0.394 / 0.176).  Horizons 12 / 20 gave the same ratios within 0.01 (12: 0.16 ms
# but 5 samples to HPIPM, 20: 0.22 ms).  Move blocking (interval 2, horizon 15 or 20; interval 3,
# horizon 10: the same 30 ms or more of prediction at 0.14-0.20 ms) slackens the strip on the
# E_s x0.5 plant (0.32-0.42 of pi, strip_slack; input-rate scales 1e5-3.5e5 at interval 2 no better).
# Behind the fast path HPIPM (qp_solver default): the condensed QP (qp_solver="condensed", qrqp on
# the 45 inputs and slacks; the algorithm the C export can generate) took 1.3-12.6 ms per such
# sample against HPIPM's 1.5-2.2 ms (seeds 0-4, load average 1-1.5) and left 1-4 samples per run
# unsolved on the E_s x1.5 plant (benchmarks/bench_qp_behind_fast_path.py).  HPIPM runs on the QP
# without the tooth-line states (9 states instead of 13) in speed_abs at tol 1e-8 with mu0 1e3:
# 6-17 iterations instead of 13-27 at speed / 1e-6, such a sample's feedback median 0.62-0.97 ms
# instead of 1.56-1.82 ms (seeds 0-4, nominal and E_s x1.5, load average 0.4-0.6); the first input
# 0.04 N m from HPIPM's at 1e-10 on the E_s x1.5 run's QPs (speed / 1e-6: 3e-4 N m).
# Behind the fast path now the interior point of vibctl.controllers.nmpc.ipm (qp_solver="ipm"):
# HPIPM's algorithm on the same reduced QP, every iteration in one compiled function, so the C
# export generates the design as named.  On the 300 QPs the fast path handed on in 15 field runs
# (seeds 0-4; nominal, E_s x0.5 / x1.5) 8-9 iterations median, at most 13, 120-136 us against
# HPIPM's 317-488 us (one QP it did not solve); no step over 1 ms in 10 closed-loop runs (HPIPM:
# 0-5 per run); benchmarks/bench_qp_behind_fast_path.py.  HPIPM stays selectable
# (qp_solver=hpipm, its settings below).
NMPC_EKF_OPTIONS = {"weights": {"input_rate": (1.0, 1.25e5), "twist_rate": (1.0, 0.01)}, "line_lead": 10.0,
                    "tension_floor": 0.3, "qp_solver": "ipm", "qp_tol": 1e-8, "hpipm_mode": "speed_abs",
                    "hpipm_mu0": 1e3, "qp_corrections": 10, "horizon": 15}
# nmpc-tension on the EKF's estimate, in real time under field conditions: the speed and looper
# integrals held over the horizon (they move by the integral of small errors in 12 ms: at most
# 5.5e-4 of any state's motion on the tail-out run's states; the equilibrium stays the whole
# mill's), 3 samples per shooting interval and 4 intervals (12 ms of prediction, the QP a fifth of
# horizon 10's at 1 ms: 22 augmented states instead of 27), the split preparation kept through the
# samples of a load ramp (re-prepared at changes above 5 %).  Measured under field conditions,
# csp-f2-f4 tail-out, seed 0: 0.814 of pi (registry defaults before: 0.844, horizon 10 at 1 ms on
# the 23-state model), controller median 0.25 ms / p99 0.68 ms (before 1.30 / 5.99 ms; 3 runs, load
# average 2-3); benchmarks/bench_nmpc_field.py has the mismatch matrix (all ok, at most 0.953).
NMPC_TENSION_EKF_OPTIONS = {"hold": ("speed_int", "looper_int"), "interval": 3, "horizon": 4, "reprepare_tol": 0.05}


def _ekf_gain(base: str) -> float:
    """Default EKF load random-walk gain of ``base+ekf``."""
    return LQG_LOAD_RW_GAIN if base in ("lqr-drive", "lqr-combined") else EKF_LOAD_RW_GAIN


_CLASSES = {"none": ("baseline", "NoControl"), "pi": ("baseline", "SpeedPI"), "lqr-drive": ("lqr", "LQRDrive"),
            "lqr-tension": ("lqr", "LQRTension"), "lqr-combined": ("lqr", "LQRCombined"),
            "nmpc-drive": ("nmpc", "NMPCDrive"), "nmpc-tension": ("nmpc", "NMPCTension")}
_SEQUENCE_KEYS = {"stands", "lines", "inputs", "hold"}  # always lists, even with one item


def controller_class(name: str):
    """The class behind base name ``name`` (``"lqr-drive"`` -> :class:`~vibctl.controllers.lqr.LQRDrive`)."""
    mod, cls = _CLASSES[name]
    return getattr(importlib.import_module(f".controllers.{mod}", __package__), cls)


def _keywords(cls) -> dict[str, object]:
    """Constructor keywords of ``cls`` and of the bases it forwards ``**kw`` to, with their defaults."""
    out: dict[str, object] = {}
    for c in cls.__mro__:
        init = c.__dict__.get("__init__")
        if init is None:
            continue
        sig = inspect.signature(init)
        forwards = False
        for p in list(sig.parameters.values())[1:]:
            if p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
                forwards = True
                continue
            out.setdefault(p.name, p.default)
        if not forwards:
            break
    return out


def _nested(base: str) -> dict[str, tuple[str, ...]]:
    """Structured settings: ``PARENT -> valid FIELD names`` (``weights.shaft_torque``)."""
    if base.startswith("lqr-"):
        from vibctl.controllers import lqr

        lim = [p for p in inspect.signature(lqr.input_limits).parameters if p not in ("model", "tr", "inputs")]
        return {"weights": tuple(f.name for f in dataclasses.fields(lqr.LQRWeights)), "limits": tuple(lim)}
    if base.startswith("nmpc-"):
        from vibctl.controllers import nmpc

        w = nmpc.DRIVE_WEIGHTS if base == "nmpc-drive" else nmpc.TENSION_WEIGHTS
        return {"weights": tuple(w)}
    return {}


def controller_settings(name: str) -> dict[str, object]:
    """Valid setting keys of controller ``name`` (with or without ``+ekf``) and their defaults.

    Parameters
    ----------
    name : a controller name from :data:`CONTROLLER_NAMES`.

    Returns
    -------
    dict
        ``KEY -> default`` (``weights.FIELD``-style keys for structured settings,
        ``ekf.FIELD`` for the estimator of a ``+ekf`` variant).

    Examples
    --------
    >>> s = controller_settings("lqr-drive+ekf")
    >>> s["q"], s["feedforward_lead"], "weights.shaft_torque" in s, s["ekf.load_rw_gain"]
    (2.0, 11, True, 1.0)
    """
    if name not in CONTROLLER_NAMES:
        raise ParameterError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLER_NAMES)}")
    base, _, est = name.partition("+")
    kw = _keywords(controller_class(base))
    nested = _nested(base)
    out: dict[str, object] = {}
    for k, v in kw.items():
        if k in nested:
            if base.startswith("lqr-") and k == "weights":
                from vibctl.controllers.lqr import LQRWeights

                defaults = dataclasses.asdict(LQRWeights())
            elif k == "limits":
                from vibctl.controllers.lqr import input_limits

                defaults = {p.name: p.default for p in inspect.signature(input_limits).parameters.values()}
            else:
                from vibctl.controllers import nmpc

                defaults = nmpc.DRIVE_WEIGHTS if base == "nmpc-drive" else nmpc.TENSION_WEIGHTS
            for f in nested[k]:
                out[f"{k}.{f}"] = defaults.get(f)
        elif k != "ipopt_options":  # IPOPT's own option table: API only
            out[k] = v
    if est == "ekf":
        if base.startswith("lqr-") and base != "lqr-tension":
            out.update(LQR_EKF_OPTIONS)
        if base == "nmpc-drive":
            for k, v in NMPC_EKF_OPTIONS.items():
                if isinstance(v, dict):
                    out.update({f"{k}.{f}": x for f, x in v.items()})
                else:
                    out[k] = v
        if base == "nmpc-tension":
            out.update(NMPC_TENSION_EKF_OPTIONS)
        from vibctl.estimation.ekf import EKFTuning

        for f in dataclasses.fields(EKFTuning):
            out[f"ekf.{f.name}"] = _ekf_gain(base) if f.name == "load_rw_gain" else f.default
    return out


_NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def _value(text: str, default):
    t = text.strip()
    low = t.lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if not _NUMBER.match(t):
        return t
    v = float(t)
    if isinstance(default, bool) or (isinstance(default, str) and v in (0.0, 1.0)):
        if v not in (0.0, 1.0):
            raise ValueError("expected true/false or 1/0")
        return bool(v)
    if isinstance(default, int) or (default is None and re.fullmatch(r"[+-]?\d+", t)):
        if v != int(v):
            raise ValueError("expected an integer")
        return int(v)
    return v


def parse_controller_spec(spec: str) -> tuple[str, dict[str, object]]:
    """Split ``NAME:KEY=VALUE,...`` into the controller name and its typed settings.

    Parameters
    ----------
    spec : e.g. ``"lqr-drive+ekf:q=0.3,feedforward=0"``.

    Returns
    -------
    (str, dict)
        The name and ``KEY -> value`` (checked against :func:`controller_settings`).

    Raises
    ------
    ParameterError
        Unknown name or key (the message lists the valid ones) or a malformed value.

    Examples
    --------
    >>> parse_controller_spec("nmpc-drive:horizon=20,stand=F3")
    ('nmpc-drive', {'horizon': 20, 'stand': 'F3'})
    """
    if not isinstance(spec, str):
        raise TypeError(f"controller must be a name string such as 'lqr-drive:q=0.3', got {type(spec).__name__}")
    name, _, rest = spec.strip().partition(":")
    name = name.strip()
    valid = controller_settings(name)
    out: dict[str, object] = {}
    for item in (x.strip() for x in rest.split(",")):
        if not item:
            continue
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq:
            raise ParameterError(f"controller {name}: setting {item!r} must be KEY=VALUE")
        if key not in valid:
            raise ParameterError(f"controller {name}: unknown setting {key!r}; valid: {', '.join(valid) or '(none)'}")
        if key in out:
            raise ParameterError(f"controller {name}: setting {key!r} given twice")
        default = valid[key]
        try:
            if key in _SEQUENCE_KEYS:
                v = tuple(_value(x, None) for x in raw.split(";") if x.strip())
            elif ";" in raw:
                v = tuple(_value(x, None) for x in raw.split(";") if x.strip())
            else:
                v = _value(raw, default)
        except ValueError as e:
            raise ParameterError(f"controller {name}: {key}={raw!r}: {e}") from None
        out[key] = v
    return name, out


def _build(name: str, settings: dict):
    base, _, est = name.partition("+")
    cls = controller_class(base)
    kw: dict[str, object] = {}
    if est == "ekf" and base.startswith("lqr-") and base != "lqr-tension":
        kw.update(LQR_EKF_OPTIONS)
    if est == "ekf" and base == "nmpc-drive":
        kw.update({k: (dict(v) if isinstance(v, dict) else v) for k, v in NMPC_EKF_OPTIONS.items()})
    if est == "ekf" and base == "nmpc-tension":
        kw.update(NMPC_TENSION_EKF_OPTIONS)
    groups: dict[str, dict] = {}
    for k, v in settings.items():
        parent, dot, field = k.partition(".")
        if dot:
            groups.setdefault(parent, {})[field] = v
        else:
            kw[k] = v
    ekf = groups.pop("ekf", {})
    for parent, fields in groups.items():
        if parent == "weights" and base.startswith("lqr-"):
            from vibctl.controllers.lqr import LQRWeights

            kw["weights"] = LQRWeights(**fields)
        elif parent == "weights":
            from vibctl.controllers import nmpc

            table = nmpc.DRIVE_WEIGHTS if base == "nmpc-drive" else nmpc.TENSION_WEIGHTS
            # one number: the weight at the default scale; two (w;scale): both
            kw["weights"] = {**kw.get("weights", {}),
                             **{f: (v if isinstance(v, tuple) else (float(v), table[f][1])) for f, v in fields.items()}}
        else:
            kw[parent] = fields
    try:
        ctrl = cls(**kw)
    except TypeError as e:
        raise ParameterError(f"controller {name}: {e}") from None
    estimator = None
    if est == "ekf":
        from vibctl.estimation.ekf import EKFTuning, MillEKF

        try:
            estimator = MillEKF(tuning=EKFTuning(**{"load_rw_gain": _ekf_gain(base), **ekf}))
        except TypeError as e:
            raise ParameterError(f"controller {name}: ekf settings: {e}") from None
    return ctrl, estimator


def make_controller(spec: str):
    """Return ``(controller, estimator_or_None)`` for a controller name with optional settings.

    Parameters
    ----------
    spec : ``NAME`` or ``NAME:KEY=VALUE,...`` (see the module docstring and
        :func:`controller_settings` for the keys).

    Returns
    -------
    (controller, estimator or None)
        ``controller.name`` is the spec as given (so runs with different settings
        stay apart in reports).

    Examples
    --------
    >>> c, e = make_controller("pi")
    >>> c.name, e
    ('pi', None)
    >>> make_controller("lqr-drive:qq=1")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    vibctl.plant.params.ParameterError: controller lqr-drive: unknown setting 'qq'; valid: stands, q, weights.shaft_torque, ...
    """
    name, settings = parse_controller_spec(spec)
    ctrl, estimator = _build(name, settings)
    if settings or estimator is not None:
        ctrl.name = spec.strip()
    return ctrl, estimator


def split_controller_list(text: str) -> list[str]:
    """Split a ``--controllers`` list: an item with ``=`` but no ``:`` continues the previous spec.

    Examples
    --------
    >>> split_controller_list("pi,lqr-drive:q=0.3,weights.input=2,nmpc-drive")
    ['pi', 'lqr-drive:q=0.3,weights.input=2', 'nmpc-drive']
    """
    out: list[str] = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if "=" in item and ":" not in item and out:
            out[-1] += "," + item
        else:
            out.append(item)
    if len(set(out)) != len(out):
        dup = sorted({n for n in out if out.count(n) > 1})
        raise ParameterError(f"--controllers: {', '.join(dup)} given twice (runs are named by their spec)")
    return out
