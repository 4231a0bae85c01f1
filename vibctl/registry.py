"""Controller names (see docs/contract.md) and settings to controller and estimator objects.

``none``, ``pi``, ``lqr-drive``, ``lqr-tension``, ``lqr-combined``, ``nmpc-drive``,
``nmpc-tension``; a state-feedback design with ``+ekf`` appended runs as output
feedback on the EKF's estimate (e.g. ``lqr-drive+ekf``).

Settings follow the name as ``NAME:KEY=VALUE,...`` (the same string on the command
line and in the API): a key is a keyword of the controller class (see its
docstring; for the NMPC a field of its settings groups, by its flat name),
``weights.FIELD`` / ``limits.FIELD`` for the structured ones and ``ekf.FIELD`` (an
:class:`~vibctl.estimation.ekf.EKFTuning` field) for the estimator of a ``+ekf``
variant.  Values are numbers, ``true``/``false`` (or ``1``/``0``), ``none``,
words, or ``;``-separated lists (``stands=F2;F3``).

>>> c, e = make_controller("lqr-drive+ekf:q=0.3,feedforward=0")
>>> c.q, c.feedforward, c.name
(0.3, False, 'lqr-drive+ekf:q=0.3,feedforward=0')
"""
from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from dataclasses import dataclass, field
from typing import Mapping

from vibctl.plant.params import ParameterError

__all__ = ["CONTROLLER_NAMES", "CONTROLLERS", "ControllerEntry", "EXPORTABLE", "make_controller", "controller_names",
           "parse_controller_spec", "controller_settings", "controller_class", "split_controller_list"]

# The +ekf defaults below were chosen on measured closed loops; how, and what the alternatives
# gave, is in docs/controllers.md ("How the shipped tunings were chosen").
EKF_LOAD_RW_GAIN = 5.0
LQG_LOAD_RW_GAIN = 2.5
NMPC_LOAD_RW_GAIN = 2.25
LQR_EKF_OPTIONS = {"q": 2.0, "feedforward_lead": 10, "input_filter_hz": 20.0}
# lqr-drive+ekf also weights the gaps' tensions (LQRWeights.tension 1, as lqr-combined): it holds the
# F3-F4 tension of a soft strip through the tail-out (docs/output-feedback.md, "A soft strip")
LQR_DRIVE_EKF_OPTIONS = {**LQR_EKF_OPTIONS, "weights": {"tension": 1.0}}
# lqr-combined+ekf's own options (docs/output-feedback.md, "A stiff strip"): the tensions weighted 3x
# lqr-drive's and the looper torques 4x as costly: a looper's pull on its gap's tension grows with
# the strip's modulus, and on a stiff F3-F4 strip (E_s x1.4-1.5 of the box) the loopers designed on
# the nominal strip took F3's damping; the design before it is
# `lqr-combined+ekf:weights.tension=1,weights.looper_input=1`
LQR_COMBINED_EKF_OPTIONS = {**LQR_EKF_OPTIONS, "weights": {"tension": 3.0, "looper_input": 4.0}}
# the estimator of lqr-drive+ekf and lqr-combined+ekf (docs/output-feedback.md, "Robust over the
# box" and "A soft strip"): input-side process noise on the motor torque (loop-transfer recovery at
# the torque inputs), a motor-torque reading trusted 100x less than its white noise (a reading-gain
# error of a few per cent is read as no load) and tension process noise for the strip modulus
# (E_s x0.5-1.5 of the box: the tension follows its reading, not the nominal strip's model); while a
# stand has no front strip (the head before F4) its torque reading trusted 4x its noise: without the
# front tension the reading is what sees the stand's torsion (docs/output-feedback.md, "Before the
# head reaches the next stand")
LQG_EKF_TUNING = {"load_rw_gain": LQG_LOAD_RW_GAIN, "actuator": 0.065, "torque_reading_scale": 100.0,
                  "tension": 4e-3, "torque_reading_scale_no_front": 4.0}
# the estimator of nmpc-drive+ekf (docs/controllers.md, "nmpc-drive+ekf"): input-side process noise and the
# motor-torque reading trusted 100x less, the loop-transfer recovery at F3's torque input of LQG_EKF_TUNING
# (disk margin 0.15 -> 0.87; it holds the unmodelled drive-train dynamics of docs/model.md), with a cheaper
# input rate (7e4 N m) and load gain 2.25 for the soft strip; the design before it is the setting
# `nmpc-drive+ekf:ekf.actuator=1e-4,ekf.torque_reading_scale=1,ekf.load_rw_gain=3,weights.input_rate=1;6e4`.
# Over the uncertainty box (docs/robustness.md, "box-500"): tension process noise for the strip modulus
# (1e-3 sigma_ref per sample, as LQG_EKF_TUNING's, smaller), a lighter twist-rate weight (scale 0.15 rad/s)
# and the tooth lines advanced 12 samples; the design before it is NMPC_EKF_FORMER
NMPC_EKF_TUNING = {"actuator": 0.02, "torque_reading_scale": 100.0, "tension": 1e-3}
NMPC_EKF_OPTIONS = {"weights": {"input_rate": (1.0, 7.0e4), "twist_rate": (1.0, 0.15)}, "line_lead": 12.0,
                    "tension_floor": 0.3, "qp_solver": "ipm", "qp_tol": 1e-8, "hpipm_mode": "speed_abs",
                    "hpipm_mu0": 1e3, "qp_corrections": 10, "horizon": 15}
NMPC_EKF_FORMER = "nmpc-drive+ekf:ekf.tension=1e-5,weights.twist_rate=1;0.12,line_lead=10"
# lqr-tension+ekf damps through the neighbours' drives (docs/tension-channel.md, "Through the
# neighbouring drives"); `neighbour_torque=0,input_filter_hz=none,ekf.load_rw_gain=5,band=0.1` is the
# loopers-and-speed-trims design shipped before
# through a tail-out it releases the upstream neighbour's torque trim and brakes that drive (the
# tail brake, vibctl.controllers.tail, eased by its speed guard as the drive's measured speed falls
# to 15 % of its set-up speed; `tail_brake=none` leaves both out, `tail_brake=1.2,tail_until=0.45,
# tail_floor=0` is the brake before the guard), and holds the front
# tension within 7 % above its set point (`band`; 10 % before)
LQR_TENSION_EKF_OPTIONS = {"neighbour_torque": True, "input_filter_hz": 80.0, "tail_brake": 1.6, "tail_until": 0.25,
                           "tail_floor": 0.15, "band": 0.07}
LQR_TENSION_LOAD_RW_GAIN = 1.5
# nmpc-tension+ekf damps through the neighbours' drives too, with F3's tooth lines predicted
# (docs/tension-channel.md, "The NMPC through the neighbours"), the tail brake as lqr-tension+ekf's
# (a known torque of its prediction over the horizon);
# the loopers-and-speed-trims design shipped before is NMPC_TENSION_FORMER
NMPC_TENSION_EKF_OPTIONS = {"hold": ("speed_int", "looper_int"), "interval": 3, "horizon": 4, "reprepare_tol": 0.05,
                            "neighbour_torque": True, "tail_brake": 0.8, "tail_until": 0.3, "tail_floor": 0.15,
                            "tooth_lines": True, "line_lead": 11.0, "line_sigma": 100.0,
                            "weights": {"input_rate": (2.5, 0.05), "shaft_torque": (4.0, 5.0e3),
                                        "neighbour_shaft_torque": (1.2, 1.0e3), "neighbour_roll_speed": (2.0, 0.05),
                                        "looper_angle": (0.1, 0.05)}}
NMPC_TENSION_LOAD_RW_GAIN = 1.5
# as LQG_EKF_TUNING: input-side process noise on the motor torque, the torque readings trusted less
NMPC_TENSION_EKF_TUNING = {"actuator": 0.015, "torque_reading_scale": 100.0}
NMPC_TENSION_FORMER = ("nmpc-tension+ekf:neighbour_torque=0,tooth_lines=0,weights.input_rate=1,weights.shaft_torque=1,"
                       "weights.looper_angle=1,ekf.load_rw_gain=5,ekf.actuator=1e-4,ekf.torque_reading_scale=1")


@dataclass(frozen=True)
class ControllerEntry:
    """One controller name of :data:`CONTROLLERS`: its class and its variants.

    ``module`` and ``cls`` name the class (``vibctl.controllers.<module>.<cls>``, imported on
    first use); ``family`` says how the structured settings are read (``"lqr"``:
    ``weights.FIELD`` of :class:`~vibctl.controllers.lqr.LQRWeights` and ``limits.FIELD`` of
    :func:`~vibctl.controllers.lqr.input_limits`; ``"nmpc"``: ``weights.FIELD`` of the module's
    table ``weight_table``); ``ekf`` whether ``NAME+ekf`` exists, with the class keywords
    ``ekf_options`` and the EKF load random-walk gain ``ekf_load_rw_gain`` as its defaults (and
    ``ekf_tuning``, further :class:`~vibctl.estimation.ekf.EKFTuning` fields of its estimator);
    ``export`` the variants the C export writes (``""`` for NAME, ``"+ekf"`` for NAME+ekf); ``bite``
    whether NAME+ekf takes the head-bite feedforward's ``bite.*`` settings
    (:mod:`vibctl.controllers.bite`), ``bite_on`` its default ``bite.on``.
    """

    module: str
    cls: str
    family: str = ""
    weight_table: str = ""
    ekf: bool = False
    ekf_options: Mapping[str, object] = field(default_factory=dict)
    ekf_load_rw_gain: float = EKF_LOAD_RW_GAIN
    export: tuple[str, ...] = ()
    bite: bool = False
    ekf_tuning: Mapping[str, float] = field(default_factory=dict)
    bite_on: bool = False


CONTROLLERS: dict[str, ControllerEntry] = {
    "none": ControllerEntry("baseline", "NoControl"),
    "pi": ControllerEntry("baseline", "SpeedPI"),
    "lqr-drive": ControllerEntry("lqr", "LQRDrive", "lqr", ekf=True, ekf_options=LQR_DRIVE_EKF_OPTIONS,
                                 ekf_load_rw_gain=LQG_LOAD_RW_GAIN, export=("", "+ekf"), ekf_tuning=LQG_EKF_TUNING,
                                 bite=True, bite_on=True),
    "lqr-tension": ControllerEntry("lqr", "LQRTension", "lqr", ekf=True, ekf_options=LQR_TENSION_EKF_OPTIONS,
                                   ekf_load_rw_gain=LQR_TENSION_LOAD_RW_GAIN, export=("", "+ekf")),
    "lqr-combined": ControllerEntry("lqr", "LQRCombined", "lqr", ekf=True, ekf_options=LQR_COMBINED_EKF_OPTIONS,
                                    ekf_load_rw_gain=LQG_LOAD_RW_GAIN, ekf_tuning=LQG_EKF_TUNING, bite=True,
                                    bite_on=True),
    "nmpc-drive": ControllerEntry("nmpc", "NMPCDrive", "nmpc", "DRIVE_WEIGHTS", ekf=True,
                                  ekf_options=NMPC_EKF_OPTIONS, ekf_load_rw_gain=NMPC_LOAD_RW_GAIN,
                                  ekf_tuning=NMPC_EKF_TUNING, export=("+ekf",), bite=True, bite_on=True),
    "nmpc-tension": ControllerEntry("nmpc", "NMPCTension", "nmpc", "TENSION_WEIGHTS", ekf=True,
                                    ekf_options=NMPC_TENSION_EKF_OPTIONS, ekf_load_rw_gain=NMPC_TENSION_LOAD_RW_GAIN,
                                    ekf_tuning=NMPC_TENSION_EKF_TUNING),
}

_BASE = tuple(CONTROLLERS)
CONTROLLER_NAMES = _BASE + tuple(f"{n}+ekf" for n, e in CONTROLLERS.items() if e.ekf)
EXPORTABLE = (tuple(n for n, e in CONTROLLERS.items() if "" in e.export)
              + tuple(f"{n}+ekf" for n, e in CONTROLLERS.items() if "+ekf" in e.export))
_SEQUENCE_KEYS = {"stands", "lines", "inputs", "hold"}  # always lists, even with one item


def controller_names() -> tuple[str, ...]:
    """Every valid controller name (without settings)."""
    return CONTROLLER_NAMES


def _module(base: str):
    # the controller modules load CasADi: imported on first use, so that the names alone
    # (CLI --help, `vibctl controllers`) stay light
    return importlib.import_module(f".controllers.{CONTROLLERS[base].module}", __package__)


def _ekf_gain(base: str) -> float:
    """Default EKF load random-walk gain of ``base+ekf``."""
    return CONTROLLERS[base].ekf_load_rw_gain


def _ekf_defaults(base: str) -> dict:
    """The :class:`~vibctl.estimation.ekf.EKFTuning` fields ``base+ekf`` sets (the rest: the class's)."""
    return {"load_rw_gain": _ekf_gain(base), **CONTROLLERS[base].ekf_tuning}


def controller_class(name: str):
    """The class behind base name ``name`` (``"lqr-drive"`` -> :class:`~vibctl.controllers.lqr.LQRDrive`)."""
    return getattr(_module(name), CONTROLLERS[name].cls)


def _keywords(cls, expand: bool = True) -> dict[str, object]:
    """Constructor keywords of ``cls`` and of the bases it forwards ``**kw`` to, with their defaults
    (a settings group's, a keyword of ``cls.settings_groups``, as its fields' unless not ``expand``)."""
    groups = getattr(cls, "settings_groups", {}) if expand else {}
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
            if p.name in groups and dataclasses.is_dataclass(p.default):
                for f in dataclasses.fields(p.default):
                    out.setdefault(f.name, getattr(p.default, f.name))
            else:
                out.setdefault(p.name, p.default)
        if not forwards:
            break
    return out


def _nested_defaults(base: str) -> dict[str, dict[str, object]]:
    """Structured settings: ``PARENT -> {FIELD: default}`` (``weights.shaft_torque``)."""
    entry = CONTROLLERS[base]
    if entry.family == "lqr":
        mod = _module(base)
        lim = {p.name: p.default for p in inspect.signature(mod.input_limits).parameters.values()
               if p.name not in ("model", "tr", "inputs")}
        return {"weights": dataclasses.asdict(mod.LQRWeights()), "limits": lim}
    if entry.family == "nmpc":
        return {"weights": dict(getattr(_module(base), entry.weight_table))}
    return {}


def _estimation():
    # loads CasADi: imported on first use, as the controller modules
    return importlib.import_module(".estimation.ekf", __package__)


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
    (2.0, 10, True, 2.5)
    """
    if name not in CONTROLLER_NAMES:
        raise ParameterError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLER_NAMES)}")
    base, _, est = name.partition("+")
    kw = _keywords(controller_class(base))
    nested = _nested_defaults(base)
    out: dict[str, object] = {}
    for k, v in kw.items():
        if k in nested:
            for f, d in nested[k].items():
                out[f"{k}.{f}"] = d
        elif k != "ipopt_options":  # IPOPT's own option table: API only
            out[k] = v
    if est == "ekf":
        for k, v in CONTROLLERS[base].ekf_options.items():
            if isinstance(v, dict):
                out.update({f"{k}.{f}": x for f, x in v.items()})
            else:
                out[k] = v
        own = _ekf_defaults(base)
        for f in dataclasses.fields(_estimation().EKFTuning):
            out[f"ekf.{f.name}"] = own.get(f.name, f.default)
        if CONTROLLERS[base].bite:
            for f in dataclasses.fields(_bite().BiteSettings):
                out[f"bite.{f.name}"] = CONTROLLERS[base].bite_on if f.name == "on" else f.default
    return out


def _bite():
    return importlib.import_module(".controllers.bite", __package__)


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
    entry = CONTROLLERS[base]
    cls = controller_class(base)
    kw: dict[str, object] = {}
    if est == "ekf":
        kw.update({k: (dict(v) if isinstance(v, dict) else v) for k, v in entry.ekf_options.items()})
    groups: dict[str, dict] = {}
    for k, v in settings.items():
        parent, dot, field_ = k.partition(".")
        if dot:
            groups.setdefault(parent, {})[field_] = v
        else:
            kw[k] = v
    ekf = groups.pop("ekf", {})
    bite = groups.pop("bite", {})
    # an lqr +ekf variant's own weights (ekf_options "weights": {FIELD: value}): the defaults of its
    # weights.FIELD settings
    lqr_weights = kw.pop("weights") if entry.family == "lqr" and isinstance(kw.get("weights"), dict) else None
    if lqr_weights is not None and "weights" not in groups:
        kw["weights"] = _module(base).LQRWeights(**lqr_weights)
    for parent, fields in groups.items():
        if parent == "weights" and entry.family == "lqr":
            kw["weights"] = _module(base).LQRWeights(**{**(lqr_weights or {}), **fields})
        elif parent == "weights":
            table = getattr(_module(base), entry.weight_table)
            # one number: the weight at the default scale; two (w;scale): both
            kw["weights"] = {**kw.get("weights", {}),
                             **{f: (v if isinstance(v, tuple) else (float(v), table[f][1])) for f, v in fields.items()}}
        else:
            kw[parent] = fields
    groups = getattr(cls, "settings_groups", {})
    if groups:  # flat settings to their group: horizon=20 -> ocp=OCPSettings(horizon=20) (from the class's default)
        defaults = _keywords(cls, expand=False)
        for key, group in groups.items():
            fields = {f.name: kw.pop(f.name) for f in dataclasses.fields(group) if f.name in kw}
            if fields:
                kw[key] = dataclasses.replace(defaults[key], **fields)
    try:
        ctrl = cls(**kw)
    except TypeError as e:
        raise ParameterError(f"controller {name}: {e}") from None
    estimator = None
    if est == "ekf":
        ekf_mod = _estimation()
        try:
            estimator = ekf_mod.MillEKF(tuning=ekf_mod.EKFTuning(**{**_ekf_defaults(base), **ekf}))
        except TypeError as e:
            raise ParameterError(f"controller {name}: ekf settings: {e}") from None
        if entry.bite:
            bs = _bite().BiteSettings(**{"on": entry.bite_on, **bite})
            if bs.on:  # the head-bite feedforward composed with the design (vibctl.controllers.bite)
                ctrl = _bite().BiteFeedforward(ctrl, bs)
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
