"""The specification of a study: its grid axes (:class:`Vary`), Monte Carlo factors (:class:`Draw`),
parameters drawn together (:class:`JointDraw`, :func:`load_draw_from`), the parsers of ``--vary`` and
``--draw`` (:func:`parse_vary`, :func:`parse_draw`) and :class:`StudySpec`, what a study sweeps.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from vibctl.loop.sensors import SensorModel
from vibctl.plant.params import ParameterError

__all__ = ["Vary", "Draw", "JointDraw", "load_draw_from", "parse_vary", "parse_draw", "StudySpec", "SENSOR_PREFIX",
           "MAX_CASES"]

SENSOR_PREFIX = "sensor."  # a --draw of a sensor-model field: the drawn value itself (not a factor), e.g. a gain error
# at most this many cases in a study, checked before the grid is built: at about a second per case
# on a few workers 10^5 cases are a day of computing and a results table of 10^5 rows; a larger
# study is better split into several (or given coarser axes)
MAX_CASES = 100_000


@dataclass(frozen=True)
class Vary:
    """A grid axis: ``n`` factors from ``lo`` to ``hi`` (ends included) multiplying ``name``'s value.

    Examples
    --------
    >>> parse_vary("F3.K=0.85:1.15:3").factors
    (0.85, 1.0, 1.15)
    """

    name: str
    lo: float
    hi: float
    n: int
    design: bool = False  # vary the design model too (operating-point sweep)

    @property
    def factors(self) -> tuple[float, ...]:
        return tuple(float(round(v, 12)) for v in np.linspace(self.lo, self.hi, self.n))


@dataclass(frozen=True)
class Draw:
    """A Monte Carlo factor: ``normal`` (``a`` mean, ``b`` standard deviation), ``uniform`` (``a``..``b``) or
    ``loguniform`` (``a``..``b``, its logarithm uniform: as likely x0.5 as x2 for ``0.5:2``).

    Examples
    --------
    >>> parse_draw("F3.J_L=uniform:0.9:1.1").dist
    'uniform'
    """

    name: str
    dist: str
    a: float
    b: float

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.dist == "normal":
            return rng.normal(self.a, self.b, n)
        if self.dist == "loguniform":
            return np.exp(rng.uniform(math.log(self.a), math.log(self.b), n))
        return rng.uniform(self.a, self.b, n)


@dataclass(frozen=True)
class JointDraw:
    """Monte Carlo values of several parameters drawn together: their logarithms normal with mean
    ``mean_log`` and covariance ``cov_log`` (the estimate of an identification, ``vibctl identify``'s
    ``identification.json``: :func:`load_draw_from`)."""

    names: tuple
    mean_log: tuple
    cov_log: tuple  # rows
    source: str = ""

    def sample_values(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws of the values (not factors), shape ``(n, len(names))``."""
        return np.exp(rng.multivariate_normal(np.array(self.mean_log, float), np.array(self.cov_log, float), size=n,
                                              method="eigh"))


def load_draw_from(path) -> JointDraw:
    """The determined parameters of an ``identification.json`` (``vibctl identify``) as a :class:`JointDraw`:
    their estimates and the covariance of their logarithms (``--draw-from FILE``).  A parameter the
    records did not determine is left out (it stays at the preset's value)."""
    p = Path(path)
    if p.is_dir():
        p = p / "identification.json"
    try:
        doc = json.loads(p.read_text())
        params, cov = doc["parameters"], doc["covariance_log"]
        order = list(cov["names"])
        names = [n for n in order if params[n]["determined"]]
        idx = [order.index(n) for n in names]
        mean = tuple(math.log(float(params[n]["estimate"])) for n in names)
        C = np.array(cov["matrix"], float)[np.ix_(idx, idx)]
    except OSError as e:
        raise ParameterError(f"--draw-from {path}: {e.strerror or e}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ParameterError(f"--draw-from {path}: not an identification.json of vibctl identify ({e})") from None
    if not names:
        raise ParameterError(f"--draw-from {path}: no parameter the records determined; nothing to draw")
    if not (np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(C) > -1e-12 * max(1.0, float(np.abs(C).max())))):
        raise ParameterError(f"--draw-from {path}: the covariance of {', '.join(names)} is not a covariance")
    return JointDraw(tuple(names), mean, tuple(tuple(r) for r in C.tolist()), str(p))


def _split_spec(text: str, flag: str) -> tuple[str, str]:
    if not isinstance(text, str) or "=" not in text:
        raise ParameterError(f"{flag} {text!r}: expected NAME=SPEC, e.g. F3.K=0.85:1.15:3")
    name, spec = (s.strip() for s in text.split("=", 1))
    if not name:
        raise ParameterError(f"{flag} {text!r}: empty parameter name")
    return name, spec


def _num(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ParameterError(f"{what}={text!r} is not a number") from None
    if not math.isfinite(v):
        raise ParameterError(f"{what}={text!r} must be finite")
    return v


def parse_vary(text: str, design: bool = False) -> Vary:
    """Parse ``NAME=LO:HI:N`` (``--vary``; ``design=True`` for ``--vary-design``)."""
    flag = "--vary-design" if design else "--vary"
    name, spec = _split_spec(text, flag)
    parts = spec.split(":")
    if len(parts) != 3:
        raise ParameterError(f"{flag} {text!r}: expected NAME=LO:HI:N (factors LO to HI, N points)")
    lo, hi = _num(parts[0], f"{flag} {name} LO"), _num(parts[1], f"{flag} {name} HI")
    try:
        n = int(parts[2])
    except ValueError:
        raise ParameterError(f"{flag} {name}: N={parts[2]!r} must be an integer >= 1") from None
    if n < 1:
        raise ParameterError(f"{flag} {name}: N={n} gives an empty grid; valid N >= 1")
    if n > MAX_CASES:
        raise ParameterError(f"{flag} {name}: N={n} points; valid N <= {MAX_CASES} (a study has at most "
                             f"{MAX_CASES} cases: split it or use coarser axes)")
    if n == 1 and lo != hi:
        raise ParameterError(f"{flag} {name}: N=1 needs LO == HI (got {lo:g}:{hi:g})")
    if n > 1 and lo == hi:
        raise ParameterError(f"{flag} {name}: LO == HI with N={n} repeats one point; use N=1")
    return Vary(name, lo, hi, n, design)


def parse_draw(text: str) -> Draw:
    """Parse ``NAME=normal:MEAN:SD``, ``NAME=uniform:LO:HI`` or ``NAME=loguniform:LO:HI`` (``--draw``);
    ``NAME`` a plant parameter (the draw a factor on its value) or ``sensor.FIELD`` (the drawn value is
    that :class:`~vibctl.loop.sensors.SensorModel` field, e.g. ``sensor.torque_gain_error=uniform:-0.05:0.05``)."""
    name, spec = _split_spec(text, "--draw")
    parts = spec.split(":")
    dists = ("normal", "uniform", "loguniform")
    if len(parts) != 3 or parts[0] not in dists:
        raise ParameterError(f"--draw {text!r}: unknown distribution; valid normal:MEAN:SD, uniform:LO:HI, "
                             "loguniform:LO:HI")
    a, b = _num(parts[1], f"--draw {name} {parts[0]}"), _num(parts[2], f"--draw {name} {parts[0]}")
    if parts[0] == "normal" and b < 0:
        raise ParameterError(f"--draw {name}: SD={b:g} must be >= 0")
    if parts[0] in ("uniform", "loguniform") and not a < b:
        raise ParameterError(f"--draw {name}: {parts[0]} LO={a:g} must be < HI={b:g}")
    if parts[0] == "loguniform" and not a > 0:
        raise ParameterError(f"--draw {name}: loguniform LO={a:g} must be > 0")
    if name.startswith(SENSOR_PREFIX):
        fields = [f.name for f in dataclasses.fields(SensorModel) if f.type in ("float", float)]
        if name[len(SENSOR_PREFIX):] not in fields:
            raise ParameterError(f"--draw {name}: unknown sensor field; valid {', '.join(SENSOR_PREFIX + f for f in fields)}")
    return Draw(name, parts[0], a, b)


@dataclass(frozen=True)
class StudySpec:
    """What to sweep (see :func:`~vibctl.studies.cases.build_cases`)."""

    preset: str
    scenario: object  # name, Scenario, or a sequence of them
    controllers: Sequence[str]
    vary: Sequence[Vary] = ()
    draws: Sequence[Draw] = ()
    n_draws: int = 0
    seed: int = 0
    draw_from: JointDraw | None = None  # parameters drawn together (an identification's estimate)
    conditions: str = "ideal"
    overrides: Mapping = field(default_factory=dict)
    plant_overrides: Mapping = field(default_factory=dict)
    faults: Sequence[str] = ()
    fault_sets: Sequence[Sequence[str]] | None = None  # alternatives crossed with the grid (campaigns)
    sensors: Mapping = field(default_factory=dict)
    duration: float | None = None
    dt: float = 1e-3
    loop: str = "auto"  # the sample loop of every case (``simulate``'s ``loop``: auto, per_sample, compiled)
