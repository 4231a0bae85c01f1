"""The cases of a study: :class:`Case`, one closed-loop run keyed by a hash of its inputs and of the
code (:func:`code_fingerprint`), the command that reproduces it (:func:`case_command`), the parameters
a name addresses and their scaled values (:func:`parameter_owners`, :func:`scaled_overrides`), and
:func:`build_cases`: a specification's full factorial, every value checked before any case runs.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import casadi
import numpy as np

from vibctl import __version__
from vibctl.loop.compiled import LOOPS
from vibctl.loop.faults import parse_faults
from vibctl.loop.scenarios import Scenario, get_scenario
from vibctl.loop.sensors import sensor_model
from vibctl.plant.params import LOOPER_PARAMS, ParameterError, apply_overrides, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.studies.spec import MAX_CASES, SENSOR_PREFIX, StudySpec

__all__ = ["Case", "code_fingerprint", "case_command", "parameter_owners", "scaled_overrides", "build_cases"]

def _items(d) -> tuple:
    return tuple(sorted((str(k), v) for k, v in dict(d or {}).items()))


@dataclass(frozen=True)
class Case:
    """One closed-loop run, fully described by its inputs (a pure function of them).

    ``factors`` and ``values`` label the case (the varied parameters' factors and absolute values)
    and are not part of its identity; every other field is.
    """

    preset: str
    scenario: object  # a scenario name, or a Scenario object (API only: no CLI command reproduces it)
    controller: str
    conditions: str = "ideal"
    overrides: tuple = ()  # design model: ((NAME, VALUE), ...)
    plant_overrides: tuple = ()  # plant only (model mismatch)
    faults: tuple = ()
    sensors: tuple = ()
    seed: int = 0
    duration: float | None = None
    dt: float = 1e-3
    loop: str = "auto"  # the sample loop (``simulate``'s ``loop``); part of the identity only where not "auto"
    factors: tuple = field(default=(), compare=False)
    values: tuple = field(default=(), compare=False)

    def identity(self) -> dict:
        d = {k: getattr(self, k) for k in ("preset", "scenario", "controller", "conditions", "overrides",
                                          "plant_overrides", "faults", "sensors", "seed", "duration", "dt")}
        d["overrides"] = [list(p) for p in self.overrides]
        d["plant_overrides"] = [list(p) for p in self.plant_overrides]
        d["sensors"] = [list(p) for p in self.sensors]
        d["faults"] = list(self.faults)
        if self.loop != "auto":  # the default loop keeps the keys of the cases stored before the option
            d["loop"] = self.loop
        if not isinstance(self.scenario, str):
            d["scenario"] = {"class": type(self.scenario).__qualname__, "repr": repr(self.scenario)}
        return d

    @property
    def scenario_name(self) -> str:
        return self.scenario if isinstance(self.scenario, str) else self.scenario.name

    @property
    def key(self) -> str:
        """Hash of the inputs, of the code that computes them (:func:`code_fingerprint`) and of a
        preset file's content: a stored result is reused only for the same inputs and code.  Computed
        once per case object (a study reads it several times per case)."""
        k = self.__dict__.get("_key")
        if k is None:
            ident = self.identity()
            ident["code"] = code_fingerprint()
            if os.path.isfile(self.preset):
                ident["preset_sha1"] = hashlib.sha1(Path(self.preset).read_bytes()).hexdigest()
            k = hashlib.sha1(json.dumps(ident, sort_keys=True, default=repr).encode()).hexdigest()[:20]
            object.__setattr__(self, "_key", k)  # a cache, not a field: equality and the hash stay the fields'
        return k

    @property
    def plant_key(self) -> str:
        """Hash of everything but the controller: rows with equal ``plant_key`` share one plant."""
        ident = self.identity()
        ident.pop("controller")
        return hashlib.sha1(json.dumps(ident, sort_keys=True, default=repr).encode()).hexdigest()[:20]


_FINGERPRINT: list = []


def code_fingerprint() -> str:
    """Hash of the vibctl version, its Python sources and shipped presets, the CasADi version.

    The reports package is left out (it does not change a case's numbers). Computed once per process.
    """
    if not _FINGERPRINT:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha1(f"{__version__} {casadi.__version__}".encode())
        for p in sorted([*root.rglob("*.py"), *root.rglob("presets/*.json"), *root.rglob("presets/*.toml")]):
            if p.relative_to(root).parts[0] != "reports" and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
        _FINGERPRINT.append(h.hexdigest()[:16])
    return _FINGERPRINT[0]


def case_command(case: Case, out: str | None = None) -> str:
    """The ``vibctl simulate`` command that reproduces ``case``."""
    q = shlex.quote
    parts = ["vibctl simulate", f"--preset {q(case.preset)}", f"--scenario {q(case.scenario_name)}",
             f"--controller {q(case.controller)}"]
    if case.conditions != "ideal":
        parts.append(f"--conditions {q(case.conditions)}")
    # floats as repr: the shortest text that reads back as the same number, so a drawn case reruns exactly
    parts += [f"--set {q(f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}')}" for k, v in case.overrides]
    parts += [f"--plant-set {q(f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}')}"
              for k, v in case.plant_overrides]
    parts += [f"--fault {q(f)}" for f in case.faults]
    parts += [f"--sensor {q(f'{k}={v}')}" for k, v in case.sensors]
    if case.duration is not None:
        parts.append(f"--duration {case.duration:g}")
    if case.dt != 1e-3:
        parts.append(f"--dt {case.dt:g}")
    if case.loop != "auto":
        parts.append(f"--loop {q(case.loop)}")
    parts.append(f"--seed {case.seed}")
    parts.append(f"--out {q(out or 'out/case-' + case.key[:10])}")
    if not isinstance(case.scenario, str):
        parts.append("# scenario object defined in Python: run it with vibctl.studies.sweep.run_case")
    return " ".join(parts)


def parameter_owners(mill, name: str) -> list[tuple[str, float | None]]:
    """The fully qualified parameters ``name`` addresses in ``mill`` and their values."""
    stand_keys = set(f.name for f in dataclasses.fields(mill.stands[0])) - {"name"}
    gap_keys = {"L", "E_s", "sigma_ref"}
    loop_keys = set(LOOPER_PARAMS)

    def gap_value(g, key):
        if key in gap_keys:
            return getattr(g, key)
        return None if g.looper is None else getattr(g.looper, key)

    parts = name.split(".")
    if len(parts) == 1:
        if name in stand_keys:
            return [(f"{s.name}.{name}", getattr(s, name)) for s in mill.stands]
        if name in gap_keys or name in loop_keys:
            return [(f"{g.name}.{name}", gap_value(g, name)) for g in mill.gaps
                    if name in gap_keys or g.looper is not None]
        return []
    owner, key = parts[0], parts[-1]
    for s in mill.stands:
        if s.name == owner and len(parts) == 2 and key in stand_keys:
            return [(name, getattr(s, key))]
    for g in mill.gaps:
        if g.name == owner and (key in gap_keys or key in loop_keys):
            return [(f"{owner}.{key}", gap_value(g, key))]
    return []


def scaled_overrides(mill, name: str, factor: float, flag: str) -> tuple[dict, float]:
    """Overrides that multiply ``name``'s value(s) by ``factor``; and the (common) absolute value."""
    owners = parameter_owners(mill, name)
    if not owners:
        apply_overrides(mill, {name: 1.0})  # raises the parameter module's error naming valid names
        raise ParameterError(f"{flag} {name}: unknown parameter in preset {mill.name}")
    for full, v in owners:
        if v is None or not isinstance(v, (int, float)):
            raise ParameterError(f"{flag} {name}: {full} has no numeric value in preset {mill.name} "
                                 "(derived from the model); set it with --set first")
        if v == 0:
            raise ParameterError(f"{flag} {name}: {full} is 0 in preset {mill.name}; a factor cannot vary it")
    ov = {full: float(v) * factor for full, v in owners}
    vals = {round(v, 12) for v in ov.values()}
    return ov, (next(iter(ov.values())) if len(vals) == 1 else float("nan"))


def _fault_spec(f) -> str:
    return str(getattr(f, "spec", f))


def build_cases(spec: StudySpec) -> list[Case]:
    """The full factorial of the grid axes (x Monte Carlo draws x fault sets x scenarios), crossed with
    the controllers. Every case's parameter values are checked against their ranges here, before
    any case runs.

    Parameters
    ----------
    spec : StudySpec

    Returns
    -------
    list of Case

    Examples
    --------
    >>> from vibctl.studies.spec import parse_vary
    >>> cs = build_cases(StudySpec("csp-f3", "impact", ["pi", "lqr-drive"], vary=[parse_vary("K=0.9:1.1:2")]))
    >>> len(cs), cs[0].plant_overrides, cs[-1].factors
    (4, (('F3.K', 9900000.0),), (('K', 1.1),))
    """
    controllers = [c.strip() for c in spec.controllers if c and c.strip()]
    if not controllers:
        raise ParameterError("controllers: at least one controller name is needed")
    if len(set(controllers)) != len(controllers):
        raise ParameterError(f"controllers: duplicate names in {','.join(controllers)}")
    for c in controllers:
        ctrl, est = make_controller(c)  # validates name and settings before any case runs
        dt_max = min(getattr(ctrl, "DT_MAX", 0.05), getattr(est, "DT_MAX", 0.05))
        if isinstance(spec.dt, (int, float)) and not isinstance(spec.dt, bool) and 1e-4 <= spec.dt <= 0.05 \
                and spec.dt > dt_max:  # the sample time each design supports (docs/controllers.md)
            raise ParameterError(f"controller {c} supports dt in [1e-4, {dt_max:g}] s; got --dt {spec.dt:g}")
    scenarios = [spec.scenario] if isinstance(spec.scenario, (str, Scenario)) else list(spec.scenario)
    if not scenarios:
        raise ParameterError("scenario: at least one scenario is needed")
    for s in scenarios:
        if isinstance(s, str):
            get_scenario(s)
    if spec.conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={spec.conditions!r}; valid: ideal, field")
    if spec.loop not in LOOPS:
        raise ParameterError(f"--loop {spec.loop!r}: unknown; valid {', '.join(LOOPS)}")
    sensor_model(spec.conditions, dict(spec.sensors or {}) or None)
    all_faults = [_fault_spec(f) for f in list(spec.faults) + [f for fs in (spec.fault_sets or ()) for f in fs]]
    for sc in scenarios:
        t = (get_scenario(sc) if isinstance(sc, str) else sc).times(spec.dt, spec.duration)
        (get_scenario(sc) if isinstance(sc, str) else sc).check_span(spec.dt, spec.duration)  # before any case
        for f in parse_faults(all_faults):
            if not t[0] <= f.t0 <= t[-1]:
                raise ParameterError(f"fault {f.spec}: T0={f.t0:g} s is outside the run [{t[0]:g}, {t[-1]:g}] s "
                                     f"of scenario {sc} (times are on the scenario clock)")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, (int, np.integer)) or not 0 <= spec.seed < 2**63:
        raise ParameterError(f"seed={spec.seed!r} must be an integer in [0, 2**63)")
    drawn = bool(spec.draws) or spec.draw_from is not None
    if drawn and (not isinstance(spec.n_draws, int) or spec.n_draws < 1):
        raise ParameterError(f"draws={spec.n_draws!r}: --draw and --draw-from need --draws N with N >= 1")
    if spec.n_draws and not drawn:
        raise ParameterError("--draws N needs at least one --draw NAME=DIST or --draw-from FILE")
    names = [v.name for v in spec.vary] + [d.name for d in spec.draws] + \
        list(spec.draw_from.names if spec.draw_from is not None else ())
    if len(set(names)) != len(names):
        raise ParameterError(f"a parameter is varied twice: {', '.join(names)}")
    n_cases = math.prod(v.n for v in spec.vary) * max(int(spec.n_draws or 0), 1) * len(controllers) \
        * len(scenarios) * (1 if spec.fault_sets is None else len(spec.fault_sets))
    if n_cases > MAX_CASES:
        sizes = " x ".join([*(f"{v.name} {v.n}" for v in spec.vary), *([f"draws {spec.n_draws}"] if drawn else []),
                            f"controllers {len(controllers)}", f"scenarios {len(scenarios)}"])
        raise ParameterError(f"the study has {n_cases} cases ({sizes}); valid at most {MAX_CASES} (at about a "
                             "second per case: split it or use coarser axes and fewer --draws)")

    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    design = load_preset(spec.preset, sets)
    plant_sets = dict(spec.plant_overrides or {})
    plant = apply_overrides(design, plant_sets) if plant_sets else design

    # points: list of (labels, design overrides, plant overrides)
    axes = []
    for v in spec.vary:
        pts = []
        for f in v.factors:
            flag = "--vary-design" if v.design else "--vary"
            ov, val = scaled_overrides(design if v.design else plant, v.name, f, flag)
            pts.append((v.name, f, val, v.design, ov))
        axes.append(pts)
    if drawn:
        rng = np.random.default_rng(spec.seed)
        samples = {d.name: d.sample(rng, spec.n_draws) for d in spec.draws}
        if spec.draw_from is not None:  # values drawn together, as factors on the plant's
            V = spec.draw_from.sample_values(rng, spec.n_draws)
            for j, n in enumerate(spec.draw_from.names):
                samples[n] = V[:, j] / scaled_overrides(plant, n, 1.0, "--draw-from")[1]
        pts = []
        for i in range(spec.n_draws):
            pts.append([(n, float(round(samples[n][i], 12)), None) for n in samples])
        draw_points = pts
    else:
        draw_points = [[]]
    base_faults = tuple(_fault_spec(f) for f in spec.faults)
    fault_sets = [base_faults] if spec.fault_sets is None else [base_faults + tuple(_fault_spec(f) for f in fs)
                                                                for fs in spec.fault_sets]
    cases = []
    seen = set()
    for combo in itertools.product(*axes) if axes else [()]:
        for dp in draw_points:
            d_ov, p_ov, factors, values = dict(sets), dict(plant_sets), [], []
            for name, f, val, is_design, ov in combo:
                (d_ov if is_design else p_ov).update(ov)
                factors.append((name, f))
                values.append((name, val))
            sens = dict(spec.sensors or {})
            for name, f, d in dp:
                if name.startswith(SENSOR_PREFIX):  # a sensor-model field: the drawn value is the setting
                    sens[name[len(SENSOR_PREFIX):]] = f
                    factors.append((name, f))
                    values.append((name, f))
                    continue
                ov, val = scaled_overrides(plant, name, f, "--draw")
                p_ov.update(ov)
                factors.append((name, f))
                values.append((name, val))
            # range check of every value now, before any case runs
            try:
                d_mill = load_preset(spec.preset, d_ov) if d_ov != sets else design
                apply_overrides(d_mill, p_ov)
                sensor_model(spec.conditions, sens or None)
            except ParameterError as e:
                lab = ", ".join(f"{n}={f:g}" for n, f in factors)
                raise ParameterError(f"case {lab}: {e}") from None
            for sc in scenarios:
                for fs in fault_sets:
                    for c in controllers:
                        case = Case(preset=spec.preset, scenario=sc, controller=c, conditions=spec.conditions,
                                    overrides=_items(d_ov), plant_overrides=_items(p_ov), faults=fs,
                                    sensors=_items(sens), seed=int(spec.seed), duration=spec.duration,
                                    dt=float(spec.dt), loop=spec.loop, factors=tuple(factors), values=tuple(values))
                        if case.key not in seen:
                            seen.add(case.key)
                            cases.append(case)
    return cases
