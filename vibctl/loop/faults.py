"""Injected faults: sensor faults on the readings, actuator faults on the drives.

A fault is written ``KIND:SIGNAL@T0[+DURATION][=VALUE]`` with times in s on the
scenario clock (the ``t`` column of a run) and ``SIGNAL`` a measurement name
(``F3.omega_M``, ``F3.motor_torque``, ``F2-F3.tension``, ``F2-F3.looper_angle``) or,
for actuator faults, a stand name:

========================  =====================================================  ========
kind                      what happens from T0 (for DURATION s, default: to the   VALUE
                          end of the run)
========================  =====================================================  ========
``spike``                 one sample (the first at or after T0) reads VALUE       required
                          added to the truth (no DURATION)
``dropout``               the reading is missing: NaN is delivered                none
``stuck``                 the last reading before T0 is repeated                  none
``bias``                  VALUE is added to the reading                           required
``gain``                  the reading is multiplied by VALUE                      required
``torque_limit``          the stand's motor torque limit is scaled by VALUE       required
``lag``                   the stand's current-loop time constant is scaled by     required
                          VALUE
``break``                 the strip parts in gap SIGNAL (a gap name, ``F3-F4``):  none
                          its tension is gone for the rest of the run (no
                          DURATION)
========================  =====================================================  ========

Sensor faults act on the readings as delivered to the estimator and the controllers
(after the measurement delay); actuator faults change the plant (the design model is
untouched).  A strip break changes the plant's schedule: from T0 on the gap's
``present`` entry is 0 (the span's tension relaxes to zero, the stands on both sides
lose that tension at once) and so is its looper's tension feedforward under ideal
conditions (under field conditions the looper drive switches it on the detected
schedule, :mod:`vibctl.loop.conditions`); both stands keep rolling their pieces
(their ``load`` stays).  The plant omits what follows a real break: no cobble, no
loss of the pieces' mass flow, the looper arm parked where it was (a gap without
strip holds its looper still).  The gap must hold strip at T0.

Examples
--------
>>> f = parse_fault("spike:F3.omega_M@5.0=1000")
>>> f.kind, f.signal, f.t0, f.value
('spike', 'F3.omega_M', 5.0, 1000.0)
>>> parse_fault("dropout:F3.motor_torque@5.0+0.1").duration
0.1
>>> parse_fault("break:F3-F4@5.3").strip_break
True
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from vibctl.plant.model import tear_strengths
from vibctl.plant.params import ParameterError

__all__ = ["Fault", "FAULT_KINDS", "SENSOR_FAULTS", "COMPILED_SENSOR_FAULTS", "ACTUATOR_FAULTS", "STRIP_FAULTS",
           "parse_fault", "parse_faults",
           "FaultInjector", "part_strip", "StripTear"]

SENSOR_FAULTS = ("spike", "dropout", "stuck", "bias", "gain")
ACTUATOR_FAULTS = ("torque_limit", "lag")
COMPILED_SENSOR_FAULTS = SENSOR_FAULTS  # the sensor faults the compiled loop follows (all)
STRIP_FAULTS = ("break",)
FAULT_KINDS = SENSOR_FAULTS + ACTUATOR_FAULTS + STRIP_FAULTS
_NEEDS_VALUE = ("spike", "bias", "gain", "torque_limit", "lag")
_ACTUATOR_PARAM = {"torque_limit": "T_M_max", "lag": "tau_T"}
_SCALE_RANGE = {"torque_limit": (1e-3, 10.0), "lag": (0.01, 100.0)}
_FORM = "KIND:SIGNAL@T0[+DURATION][=VALUE]"
_RE = re.compile(r"^(?P<kind>[a-z_]+):(?P<sig>[^@]+)@(?P<t0>[^+=]+)(\+(?P<dur>[^=]+))?(=(?P<val>.+))?$")


@dataclass(frozen=True)
class Fault:
    """One injected fault (see the module docstring for the kinds).

    Parameters
    ----------
    kind : one of :data:`FAULT_KINDS`.
    signal : measurement name (sensor faults), stand name (actuator faults) or gap name (``break``).
    t0 : start, s on the scenario clock.
    duration : s, or None (to the end of the run; a ``spike`` has none).
    value : the fault's value (offset, gain or scale), or None where the kind takes none.
    """

    kind: str
    signal: str
    t0: float
    duration: float | None = None
    value: float | None = None
    given: str | None = field(default=None, compare=False, repr=False)  # the spec string as written

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ParameterError(f"fault kind {self.kind!r} unknown; valid: {', '.join(FAULT_KINDS)}")
        if not math.isfinite(self.t0):
            raise ParameterError(f"fault {self.spec}: time T0={self.t0!r} must be finite (s)")
        if self.duration is not None:
            if self.kind == "spike":
                raise ParameterError(f"fault {self.spec}: a spike lasts one sample, no +DURATION ({_FORM})")
            if self.kind == "break":
                raise ParameterError(f"fault {self.spec}: a broken strip stays broken, no +DURATION "
                                     "(break:GAP@T0, e.g. break:F3-F4@5.3)")
            if not (math.isfinite(self.duration) and self.duration > 0):
                raise ParameterError(f"fault {self.spec}: DURATION must be > 0 s")
        if self.kind in _NEEDS_VALUE:
            if self.value is None or not math.isfinite(self.value):
                raise ParameterError(f"fault {self.spec}: {self.kind} needs a finite =VALUE ({_FORM})")
        elif self.value is not None:
            raise ParameterError(f"fault {self.spec}: {self.kind} takes no =VALUE ({_FORM})")
        if self.kind in _SCALE_RANGE:
            lo, hi = _SCALE_RANGE[self.kind]
            if not lo <= self.value <= hi:
                raise ParameterError(f"fault {self.spec}: scale {self.value!r} out of range; valid [{lo}, {hi}]")

    @property
    def spec(self) -> str:
        """The fault as a ``KIND:SIGNAL@T0[+DURATION][=VALUE]`` string."""
        s = f"{self.kind}:{self.signal}@{self.t0:g}"
        if self.duration is not None:
            s += f"+{self.duration:g}"
        if self.value is not None:
            s += f"={self.value:g}"
        return s

    def __str__(self) -> str:
        return self.given or self.spec

    @property
    def actuator(self) -> bool:
        return self.kind in ACTUATOR_FAULTS

    @property
    def strip_break(self) -> bool:
        """Whether the fault parts the strip of a gap (``break``)."""
        return self.kind in STRIP_FAULTS

    def active(self, t: float, dt: float) -> bool:
        """Whether the fault acts at sample time ``t`` (s) of a run sampled at ``dt``."""
        eps = 1e-9 * max(1.0, abs(self.t0))
        if t < self.t0 - eps:
            return False
        if self.kind == "spike":
            return t < self.t0 + dt - eps
        return self.duration is None or t < self.t0 + self.duration - eps

    def plant_override(self, mill) -> dict:
        """The plant parameter change of an actuator fault, ``{"STAND.NAME": value}``."""
        par = _ACTUATOR_PARAM[self.kind]
        return {f"{self.signal}.{par}": getattr(mill.stand(self.signal), par) * self.value}


def parse_fault(spec) -> Fault:
    """Parse one fault ``KIND:SIGNAL@T0[+DURATION][=VALUE]`` (a :class:`Fault` passes through).

    Raises
    ------
    ParameterError : one line naming the spec and the valid form.
    """
    if isinstance(spec, Fault):
        return spec
    if not isinstance(spec, str):
        raise ParameterError(f"fault {spec!r} must be a string {_FORM} or a Fault")
    m = _RE.match(spec.strip())
    if m is None:
        raise ParameterError(f"fault {spec!r}: expected {_FORM}, e.g. spike:F3.omega_M@5.0=1000")
    kind = m["kind"]
    if kind not in FAULT_KINDS:
        raise ParameterError(f"fault {spec!r}: kind {kind!r} unknown; valid: {', '.join(FAULT_KINDS)}")

    def num(text, what):
        if text is None:
            return None
        try:
            return float(text)
        except ValueError:
            raise ParameterError(f"fault {spec!r}: {what} {text!r} is not a number") from None

    return Fault(kind, m["sig"].strip(), num(m["t0"], "T0"), num(m["dur"], "DURATION"), num(m["val"], "VALUE"),
                 given=spec.strip())


def parse_faults(specs) -> tuple[Fault, ...]:
    """Parse a sequence of fault specs (strings or :class:`Fault`)."""
    if specs is None:
        return ()
    if isinstance(specs, (str, Fault)):
        specs = (specs,)
    return tuple(parse_fault(s) for s in specs)


class FaultInjector:
    """The faults of one run, checked against the plant and the run's time span.

    Parameters
    ----------
    faults : parsed :class:`Fault` objects.
    model : the plant (:class:`~vibctl.plant.model.MillModel`).
    y_names : the names of the readings.
    t : the run's sample times (s, scenario clock).

    Attributes
    ----------
    breaks : the ``break`` faults, in order of their time.

    Raises
    ------
    ParameterError : an unknown signal, stand or gap, or a fault time outside the run.
    """

    def __init__(self, faults, model, y_names, t):
        self.faults = tuple(faults)
        self.dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
        t_a, t_b = float(t[0]), float(t[-1])
        self.sensor, self.actuator, self.breaks = [], [], []
        gaps = tuple(g.name for g in model.mill.gaps)
        for f in self.faults:
            if not (t_a <= f.t0 <= t_b):
                raise ParameterError(f"fault {f.spec}: T0={f.t0:g} s is outside the run [{t_a:g}, {t_b:g}] s "
                                     "(times are on the scenario clock)")
            if f.strip_break:
                if f.signal not in gaps:
                    raise ParameterError(f"fault {f.spec}: break acts on a gap; valid: {', '.join(gaps) or 'none'}")
                if not f.t0 > t_a:
                    raise ParameterError(f"fault {f.spec}: T0={f.t0:g} s is the run's first sample (the run is "
                                         f"trimmed there); valid ({t_a:g}, {t_b:g}] s")
                self.breaks.append(f)
            elif f.actuator:
                if f.signal not in model.stands:
                    raise ParameterError(f"fault {f.spec}: {f.kind} acts on a stand; valid: {', '.join(model.stands)}")
                self.actuator.append(f)
            else:
                if f.signal not in y_names:
                    raise ParameterError(f"fault {f.spec}: unknown measurement {f.signal!r}; valid: {', '.join(y_names)}")
                self.sensor.append((f, list(y_names).index(f.signal)))
        self._held = {}

    def break_strip(self, model, P: np.ndarray, t: np.ndarray) -> None:
        """The strip breaks in the plant's schedule ``P`` (``(np, len(t))``, changed in place).

        From the first sample at or after a break's T0 on, its gap's ``present`` and
        ``looper_ff`` entries are 0.

        Raises
        ------
        ParameterError : the gap holds no strip at T0 (one line naming the fault).
        """
        t = np.asarray(t, dtype=float)
        for f in sorted(self.breaks, key=lambda f: f.t0):
            eps = 1e-9 * max(1.0, abs(f.t0))
            k = int(np.searchsorted(t, f.t0 - eps))
            i_p = model.schedule_index(f"{f.signal}.present")
            if P[i_p, k] < 0.5:
                raise ParameterError(f"fault {f.spec}: gap {f.signal} holds no strip at T0={f.t0:g} s "
                                     "(a break needs strip in the gap: both stands rolling it)")
            part_strip(model, P, f.signal, k)

    def apply(self, y: np.ndarray, t: float) -> np.ndarray:
        """The readings ``y`` at sample time ``t`` with the active sensor faults applied (a copy)."""
        if not self.sensor:
            return y
        y = np.array(y, dtype=float)
        for j, (f, i) in enumerate(self.sensor):
            if not f.active(t, self.dt):
                if f.kind == "stuck":
                    self._held[j] = y[i]  # the last reading before the encoder sticks
                continue
            if f.kind == "spike" or f.kind == "bias":
                y[i] += f.value
            elif f.kind == "gain":
                y[i] *= f.value
            elif f.kind == "dropout":
                y[i] = np.nan
            elif f.kind == "stuck":
                y[i] = self._held.get(j, y[i])
                self._held[j] = y[i]
        return y

    def compiled_reason(self) -> str | None:
        """Why the compiled loop (:mod:`vibctl.loop.compiled`) cannot follow these faults, or None: every
        sensor fault is :meth:`apply_compiled`, the actuator faults a change of the plant between samples."""
        other = [str(f) for f, _ in self.sensor if f.kind not in COMPILED_SENSOR_FAULTS]
        return f"the fault {other[0]} runs on the per-sample loop" if other else None

    def sensor_active(self, t: np.ndarray) -> np.ndarray:
        """Per sensor fault (in order) and sample time ``t`` (s), 1.0 where it acts, ``(n_faults, len(t))``."""
        return np.array([[float(f.active(float(tk), self.dt)) for tk in t] for f, _ in self.sensor]).reshape(
            len(self.sensor), len(t))

    @property
    def compiled_state_size(self) -> int:
        """The entries of :meth:`apply_compiled`'s state: per ``stuck`` fault the reading held and whether
        one was taken."""
        return 2 * sum(f.kind == "stuck" for f, _ in self.sensor)

    def apply_compiled(self, y, active, held):
        """:meth:`apply` as CasADi: the readings ``y`` (an SX or MX vector) with the faults whose entry of
        ``active`` (:meth:`sensor_active` of the sample) is 1 applied, in order; ``held`` the state of the
        ``stuck`` faults (:attr:`compiled_state_size`, zeros before the first sample).  Returns the
        readings and the next state."""
        import casadi as ca  # deferred: the per-sample faults do not need CasADi

        y = ca.vertcat(*[y[i] for i in range(y.size1())])
        held_n, m = [], 0
        for j, (f, i) in enumerate(self.sensor):
            if f.kind == "stuck":  # the last reading before it sticks, repeated (none taken: the reading)
                value, has = held[m], held[m + 1]
                y[i] = ca.if_else(active[j] * has, value, y[i])
                held_n += [y[i], ca.SX(1) if isinstance(y, ca.SX) else ca.MX(1)]
                m += 2
                continue
            if f.kind in ("spike", "bias"):
                v = y[i] + f.value
            elif f.kind == "gain":
                v = y[i] * f.value
            elif f.kind == "dropout":
                v = ca.DM(np.nan)
            else:  # pragma: no cover - every sensor kind is handled above
                raise ValueError(f"fault {f} is not compiled")
            y[i] = ca.if_else(active[j], v, y[i])
        return y, (ca.vertcat(*held_n) if held_n else held)

    def actuator_overrides(self, mill, t: float) -> tuple:
        """Plant parameter changes of the actuator faults active at ``t``, as a hashable tuple."""
        ov = {}
        for f in self.actuator:
            if f.active(t, self.dt):
                (k, v), = f.plant_override(mill).items()
                ov[k] = ov[k] * f.value if k in ov else v  # two faults on one parameter: scales multiply
        return tuple(sorted(ov.items()))


def part_strip(model, P: np.ndarray, gap: str, k: int) -> None:
    """The strip of ``gap`` parts at sample ``k``: from ``k`` on its ``present`` and ``looper_ff``
    entries of the plant's schedule ``P`` (``(np, N + 1)``, changed in place) are 0 (a ``break``
    fault and a tear alike)."""
    P[model.schedule_index(f"{gap}.present"), k:] = 0.0
    P[model.schedule_index(f"{gap}.looper_ff"), k:] = 0.0


class StripTear:
    """The strip tearing by itself: a span whose true tension exceeds its strength parts.

    Every sample the simulator compares each gap's tension state (Pa) with its tear strength
    (:func:`vibctl.plant.model.tear_strengths`, ``G.sigma_tear``); at the first sample ``k`` where
    a gap holding strip (``present`` >= 0.5) is above it, the strip parts there exactly as under
    the fault ``break:G@t_k`` (:func:`part_strip`), and the tear is recorded.

    Parameters
    ----------
    model : the plant (:class:`~vibctl.plant.model.MillModel`).
    t : the run's sample times (s).

    Attributes
    ----------
    tears : ``(gap, k, sigma_Pa, sigma_tear_Pa)`` per tear, in order.
    """

    def __init__(self, model, t):
        self.model, self.t = model, np.asarray(t, dtype=float)
        self.strength = tear_strengths(model)
        gaps = tuple(g.name for g in model.mill.gaps)
        self.active = np.isfinite(self.strength)
        self._gaps = [g for g, a in zip(gaps, self.active) if a]
        self._i_x = np.array([model.index(f"{g}.tension") for g in self._gaps], dtype=int)
        self._i_p = np.array([model.schedule_index(f"{g}.present") for g in self._gaps], dtype=int)
        self._s = self.strength[self.active]
        self.tears = []

    @property
    def any(self) -> bool:
        """Whether any gap can tear."""
        return bool(self._gaps)

    def first(self, X: np.ndarray, P: np.ndarray, k_a: int, k_b: int):
        """The first sample ``k`` in ``[k_a, k_b)`` where a gap holding strip is above its strength,
        and the gap's index among the tearing gaps, or None."""
        if not self._gaps or k_b <= k_a:
            return None
        over = (X[self._i_x, k_a:k_b] > self._s[:, None]) & (P[self._i_p, k_a:k_b] >= 0.5)
        hit = np.flatnonzero(over.any(axis=0))
        if not hit.size:
            return None
        k = k_a + int(hit[0])
        return k, int(np.flatnonzero(over[:, hit[0]])[0])

    def check(self, X: np.ndarray, P: np.ndarray, k_a: int, k_b: int | None = None):
        """Tear the strip of every gap above its strength at the first such sample in ``[k_a, k_b)``
        (default: ``k_a`` only) from that sample on (``P`` changed in place); returns the sample or None."""
        hit = self.first(X, P, k_a, k_a + 1 if k_b is None else k_b)
        if hit is None:
            return None
        k = hit[0]
        for j, g in enumerate(self._gaps):
            if X[self._i_x[j], k] > self._s[j] and P[self._i_p[j], k] >= 0.5:
                part_strip(self.model, P, g, k)
                self.tears.append((g, k, float(X[self._i_x[j], k]), float(self._s[j])))
        return k
