"""Immutable, validated parameter objects (SI units throughout).

The canonical names are those of the published model (docs/model.md): a stand is described by
:class:`StandParams` (``J_M J_L C_M C_L K C gamma R mu_a mu_b mu_c T_M0 xi omega_m
P0 kappa z_a omega_r T_B0 T_F0 zeta_B zeta_F omega_TB omega_TF`` plus its drive,
basic automation and pass data), an inter-stand strip span by :class:`GapParams`
(with an optional :class:`LooperParams`), and a whole line by :class:`MillParams`.

Every field is checked on construction against :data:`PARAMETER_SPEC` (finite,
inside its physical range); the objects are frozen, so a changed value means a new
object, made with :func:`apply_overrides`.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

__all__ = [
    "ParameterError",
    "StandParams",
    "LooperParams",
    "GapParams",
    "MillParams",
    "PARAMETER_SPEC",
    "LOOPER_PARAMS",
    "apply_overrides",
    "parse_overrides",
    "read_document",
]


class ParameterError(ValueError):
    """A parameter value or name is invalid; the message names it and the valid range."""


def read_document(path, what: str) -> dict:
    """The object in a JSON or TOML (by suffix ``.toml``) file ``path``.

    ``what`` names the file in errors (``"preset file"``, ``"scenario file"``): an unreadable
    file, invalid JSON/TOML or a document that is not an object raise a one-line
    :class:`ParameterError` naming the file.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ParameterError(f"{what} {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise ParameterError(f"{what} {p}: not UTF-8 text (byte 0x{raw[e.start]:02x} at line {line}, offset "
                             f"{e.start}); save the file as UTF-8") from None
    toml = p.suffix.lower() == ".toml"
    kind = "TOML" if toml else "JSON"
    try:
        if toml:
            d = tomllib.loads(text)
        else:
            d = json.loads(text)
    except RecursionError:
        raise ParameterError(f"{what} {p}: not valid {kind}: nested too deeply (a preset or scenario needs a "
                             "few levels)") from None
    except ValueError as e:
        raise ParameterError(f"{what} {p}: not valid {kind}: {e}") from None
    return d


# name: (lower bound, upper bound, unit, meaning).  Bounds are inclusive; None = unbounded.
PARAMETER_SPEC: dict[str, tuple[float | None, float | None, str, str]] = {
    # --- stand drive (published two-inertia model) ---
    "J_M": (1e-3, 1e7, "kg m^2", "motor-side inertia (referred to the spindle)"),
    "J_L": (1e-3, 1e7, "kg m^2", "roll-side (load) inertia"),
    "C_M": (0.0, 1e9, "N m s/rad", "motor viscous damping"),
    "C_L": (0.0, 1e9, "N m s/rad", "roll viscous damping"),
    "K": (1.0, 1e12, "N m/rad", "spindle torsional stiffness (small-twist)"),
    "C": (0.0, 1e9, "N m s/rad", "spindle damping coefficient"),
    "gamma": (-1e3, 1e3, "s^2/rad^2", "Van der Pol damping coefficient"),
    "R": (0.05, 2.0, "m", "work-roll radius"),
    "mu_a": (0.0, 10.0, "-", "friction law coefficient a in mu = a exp(-b R w_L + c)"),
    "mu_b": (0.0, 10.0, "s/m", "friction law coefficient b"),
    "mu_c": (-10.0, 10.0, "-", "friction law coefficient c"),
    "T_M0": (0.0, 1e9, "N m", "rated / open-loop motor torque"),
    "xi": (0.0, 0.5, "-", "relative motor-torque ripple amplitude"),
    "omega_m": (0.0, 1e5, "rad/s", "motor-torque ripple angular frequency"),
    "P0": (0.0, 1e9, "N", "pinned steady rolling force (None: from the rolling-force model)"),
    "kappa": (0.0, 0.5, "-", "relative rolling-force modulation by spindle teeth"),
    "z_a": (0.0, 200.0, "-", "spindle tooth number of the force modulation"),
    "omega_r": (0.01, 200.0, "rad/s", "roll angular speed set point (also the tooth excitation's rotation)"),
    "T_B0": (0.0, 1e8, "N", "back tension force (boundary stand side only in a mill)"),
    "T_F0": (0.0, 1e8, "N", "front tension force (boundary stand side only in a mill)"),
    "sigma_B0": (0.0, 1e9, "Pa", "back tension stress at the line's entry (replaces T_B0 when given)"),
    "sigma_F0": (0.0, 1e9, "Pa", "front tension stress at the line's exit (replaces T_F0 when given)"),
    "zeta_B": (0.0, 0.5, "-", "relative back-tension ripple amplitude"),
    "zeta_F": (0.0, 0.5, "-", "relative front-tension ripple amplitude"),
    "omega_TB": (0.0, 1e5, "rad/s", "back-tension ripple angular frequency"),
    "omega_TF": (0.0, 1e5, "rad/s", "front-tension ripple angular frequency"),
    # --- actuator and basic automation ---
    "tau_T": (1e-4, 0.1, "s", "torque (current) loop time constant"),
    "T_M_max": (1.0, 1e9, "N m", "motor torque limit (symmetric)"),
    "dT_M_max": (1.0, 1e12, "N m/s", "motor torque rate limit"),
    "Kp": (0.0, 1e9, "N m s/rad", "speed PI proportional gain (None: 8 rad/s x rigid inertia)"),
    "Ki": (0.0, 1e10, "N m/rad", "speed PI integral gain (None: 2 rad/s x Kp)"),
    "gear_ratio": (0.01, 100.0, "-", "motor-to-spindle gear ratio (inertias given referred to the spindle)"),
    # --- pass (rolling-force model) ---
    "B": (0.1, 5.0, "m", "strip width"),
    "H": (1e-4, 0.5, "m", "entry thickness"),
    "h": (1e-4, 0.5, "m", "exit thickness"),
    "T_entry_C": (500.0, 1400.0, "degC", "strip entry temperature"),
    "E_R": (1e10, 1e12, "Pa", "work-roll Young's modulus (Hitchcock flattening)"),
    "nu_R": (0.0, 0.49, "-", "work-roll Poisson ratio"),
    "mu_s": (0.01, 1.0, "-", "Coulomb friction in the neutral-point (forward slip) model"),
    "slip_gain": (0.0, 100.0, "-", "multiplier on the tension sensitivity of forward slip"),
    "force_scale": (0.05, 5.0, "-", "multiplier on the modelled rolling force (operating envelope)"),
    "force_adapt": (0.2, 5.0, "-", "set-up model force adaptation coefficient (measured / formula force)"),
    "backlash_rad": (0.0, 0.05, "rad", "total spindle clearance (dead zone in the twist; 0: no backlash)"),
    "J_S": (0.0, 1e7, "kg m^2", "intermediate (pinion / gear) inertia of a three-inertia drive train (0: two inertias)"),
    "K_S": (0.0, 1e12, "N m/rad", "motor-side shaft stiffness, motor to intermediate inertia (with J_S > 0)"),
    "C_S": (0.0, 1e9, "N m s/rad", "motor-side shaft damping, motor to intermediate inertia (with J_S > 0)"),
    "torque_loop_hz": (0.0, 5000.0, "Hz", "natural frequency of a second-order torque loop (0: first-order lag tau_T)"),
    "torque_loop_zeta": (0.05, 2.0, "-", "damping ratio of the second-order torque loop"),
    # --- gap ---
    "L": (0.5, 50.0, "m", "inter-stand distance"),
    "E_s": (1e8, 3e11, "Pa", "effective strip modulus in the span"),
    "sigma_ref": (0.0, 1e9, "Pa", "tension stress set point"),
    "sigma_tear": (0.0, 1e10, "Pa", "tension stress at which the span's strip tears (0 or inf: never)"),
    # --- looper (Choi et al. 2007 geometry) ---
    "R1": (0.05, 5.0, "m", "looper arm length"),
    "R2": (0.0, 1.0, "m", "looper roll radius"),
    "a": (0.05, 20.0, "m", "looper pivot distance from the upstream stand"),
    "H_p": (0.0, 5.0, "m", "looper pivot depth below the pass line"),
    "theta_ref": (0.0, 1.5, "rad", "looper angle set point"),
    "J_lp": (1.0, 1e6, "kg m^2", "looper inertia incl. reflected motor"),
    "D_lp": (0.0, 1e8, "N m s/rad", "looper viscous damping"),
    "m_rG": (0.0, 1e6, "kg m", "looper arm mass times centre-of-gravity radius"),
    "K_p_theta": (0.0, 1e3, "m/(s rad)", "looper angle PI: proportional gain (strip speed trim per rad)"),
    "K_i_theta": (0.0, 1e4, "m/(s^2 rad)", "looper angle PI: integral gain"),
    "T_lp_max": (1.0, 1e8, "N m", "looper torque limit"),
    "rho_strip": (1000.0, 20000.0, "kg/m^3", "strip density"),
}

_STAND_PARAMS = (
    "J_M J_L C_M C_L K C gamma R mu_a mu_b mu_c T_M0 xi omega_m P0 kappa z_a omega_r T_B0 T_F0 "
    "zeta_B zeta_F omega_TB omega_TF sigma_B0 sigma_F0 tau_T T_M_max dT_M_max Kp Ki gear_ratio "
    "B H h T_entry_C E_R nu_R mu_s slip_gain force_scale force_adapt backlash_rad J_S K_S C_S torque_loop_hz "
    "torque_loop_zeta"
).split()
_OPTIONAL = ("P0", "omega_r", "sigma_B0", "sigma_F0", "Kp", "Ki", "sigma_tear")
_STAND_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_RESERVED_STAND_NAMES = ("pivot", "entry", "exit")  # the scenarios' relative stand references

# Speed-PI tuning rule of the basic automation: crossover SPEED_PI_CROSSOVER on the rigid
# drive inertia, PI zero at SPEED_PI_ZERO (a quarter of the crossover).
SPEED_PI_CROSSOVER = 8.0  # rad/s
SPEED_PI_ZERO = 2.0  # rad/s
TWO_MASS_K_MIN = 1.0  # N m/rad: smallest motor-side stiffness of a three-inertia drive train (as K's)
TORQUE_LOOP_HZ_MIN = 5.0  # Hz: slowest second-order torque loop (a drive's current loop is far faster)


def _number(v):
    """``v`` as a float; a symbolic value (the CasADi symbols of
    :func:`vibctl.plant.model.parametric_model`) is returned as it is."""
    return float(v) if isinstance(v, numbers.Real) else v


def _check(owner: str, name: str, value, optional: bool = False) -> None:
    if value is None and optional:
        return
    lo, hi, unit, _ = PARAMETER_SPEC[name]
    rng = f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}] {unit}"
    if isinstance(value, (str, bytes, bool)):  # "1e7" would pass float() here and fail later in numpy
        raise TypeError(f"{owner}{name}={value!r} must be a number (float) in {rng}, not {type(value).__name__}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{owner}{name}={value!r} is not a number; valid range {rng}") from None
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ParameterError(f"{owner}{name}={value!r} is out of range; valid range {rng}")


@dataclass(frozen=True)
class StandParams:
    """One stand: two-inertia drive, actuator, speed loop and pass data (SI units).

    ``omega_r`` is the roll speed set point in rad/s; ``None`` means "derived
    from the pivot stand by mass flow" (mill presets).  ``P0`` is ``None`` unless
    the steady rolling force is pinned to a constant.  ``Kp``/``Ki`` are ``None``
    unless pinned: the speed PI then follows the inertias by the tuning rule
    (:meth:`speed_pi_gains`).  A boundary tension is given either as a force
    (``T_B0``/``T_F0``, N, the published one-stand data) or as a stress
    (``sigma_B0``/``sigma_F0``, Pa, the mill presets), never both: a stress stays
    what it is when the width ``B`` or a thickness changes.  ``force_adapt`` is the
    set-up model's force adaptation coefficient: the rolling force is
    ``force_adapt`` times the formula's (the raw force).  ``backlash_rad`` is the
    total clearance of the spindle's tooth couplings: the spring and damper act
    only on the twist beyond it (0, the default: no backlash, the published model).
    ``J_S > 0`` makes the drive train three inertias (motor, intermediate ``J_S``, roll): the
    motor-side shaft ``K_S``, ``C_S`` joins motor and intermediate inertia, the spindle ``K``,
    ``C`` (with its clearance) intermediate inertia and roll; ``J_S = 0`` (default) is the
    published two-inertia train.  ``torque_loop_hz > 0`` makes the torque loop a second-order
    lag (natural frequency ``torque_loop_hz``, damping ``torque_loop_zeta``) in place of the
    first-order lag ``tau_T`` (``torque_loop_hz = 0``, default).  See docs/model.md.

    Examples
    --------
    >>> s = StandParams("F3", J_L=1100.0)
    >>> s.speed_pi_gains()   # (J_M + J_L) 8 rad/s, then x 2 rad/s
    (104800.0, 209600.0)
    """

    name: str
    J_M: float = 1.2e4
    J_L: float = 1000.0
    C_M: float = 1e4
    C_L: float = 1.5e4
    K: float = 1.1e7
    C: float = 1.2e4
    gamma: float = 0.0
    R: float = 0.385
    mu_a: float = 0.1
    mu_b: float = 0.02
    mu_c: float = 0.5
    T_M0: float = 2e6
    xi: float = 0.0
    omega_m: float = 0.0
    P0: float | None = None
    kappa: float = 0.0
    z_a: float = 22.0
    omega_r: float | None = 2 * math.pi * 0.8
    T_B0: float = 0.0
    T_F0: float = 0.0
    sigma_B0: float | None = None
    sigma_F0: float | None = None
    zeta_B: float = 0.0
    zeta_F: float = 0.0
    omega_TB: float = 2 * math.pi * 14
    omega_TF: float = 2 * math.pi * 76
    tau_T: float = 0.003
    T_M_max: float = 4e6
    dT_M_max: float = 4e8
    Kp: float | None = None
    Ki: float | None = None
    gear_ratio: float = 1.0
    B: float = 1.14254
    H: float = 10.546e-3
    h: float = 5.265e-3
    T_entry_C: float = 971.53
    E_R: float = 2.1e11
    nu_R: float = 0.3
    mu_s: float = 0.3
    slip_gain: float = 1.0
    force_scale: float = 1.0
    force_adapt: float = 1.0
    backlash_rad: float = 0.0
    J_S: float = 0.0
    K_S: float = 0.0
    C_S: float = 0.0
    torque_loop_hz: float = 0.0
    torque_loop_zeta: float = 0.7

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ParameterError(f"stand name {self.name!r} must be a non-empty string")
        if not _STAND_NAME.fullmatch(self.name) or self.name.lower() in _RESERVED_STAND_NAMES:
            # "." separates STAND.NAME and "-" joins a gap's stands (F2-F3): neither may be in a name
            raise ParameterError(f"stand name {self.name!r}: valid names are a letter followed by letters, digits "
                                 f"or _ (e.g. F3), not {', '.join(_RESERVED_STAND_NAMES)}")
        owner = f"{self.name}."
        for n in _STAND_PARAMS:
            _check(owner, n, getattr(self, n), optional=n in _OPTIONAL)
        if not self.h < self.H:
            raise ParameterError(f"{owner}h={self.h:g} m must be smaller than {owner}H={self.H:g} m (exit < entry)")
        if isinstance(self.J_S, numbers.Real) and self.J_S > 0 and isinstance(self.K_S, numbers.Real) \
                and not self.K_S >= TWO_MASS_K_MIN:
            raise ParameterError(f"{owner}K_S={self.K_S!r} with {owner}J_S={self.J_S:g} kg m^2: a three-inertia drive "
                                 f"train needs a motor-side stiffness; valid range [{TWO_MASS_K_MIN:g}, 1e12] N m/rad")
        if isinstance(self.torque_loop_hz, numbers.Real) and 0 < self.torque_loop_hz < TORQUE_LOOP_HZ_MIN:
            raise ParameterError(f"{owner}torque_loop_hz={self.torque_loop_hz!r} is out of range; valid 0 (first-order "
                                 f"lag tau_T) or [{TORQUE_LOOP_HZ_MIN:g}, 5000] Hz")
        for stress, force in (("sigma_B0", "T_B0"), ("sigma_F0", "T_F0")):
            if getattr(self, stress) is not None and getattr(self, force) != 0:
                raise ParameterError(
                    f"{owner}{stress} and {owner}{force} both given; valid: one of them (stress in Pa or force in N)"
                )

    def speed_pi_gains(self) -> tuple[float, float]:
        """Speed-PI gains ``(Kp, Ki)``: the pinned values, else the tuning rule.

        Rule: crossover 8 rad/s on the rigid drive inertia ``J_M + (J_S + J_L) / n^2``
        (``Kp = 8 (J_M + (J_S + J_L)/n^2)``; ``J_S`` the intermediate inertia of a three-inertia
        drive train, on the spindle side of the gear, 0 by default), PI zero at 2 rad/s (``Ki = 2 Kp``).
        """
        kp = self.Kp if self.Kp is not None else SPEED_PI_CROSSOVER * (self.J_M + self.J_S / self.gear_ratio**2
                                                                        + self.J_L / self.gear_ratio**2)
        ki = self.Ki if self.Ki is not None else SPEED_PI_ZERO * kp
        return _number(kp), _number(ki)

    @property
    def sigma_b0(self) -> float:
        """Boundary back tension stress (Pa): ``sigma_B0``, else ``T_B0 / (B H)``."""
        return self.sigma_B0 if self.sigma_B0 is not None else self.T_B0 / (self.B * self.H)

    @property
    def sigma_f0(self) -> float:
        """Boundary front tension stress (Pa): ``sigma_F0``, else ``T_F0 / (B h)``."""
        return self.sigma_F0 if self.sigma_F0 is not None else self.T_F0 / (self.B * self.h)


#: the parameters of :class:`LooperParams` (field names), each checked on construction
LOOPER_PARAMS = "R1 R2 a H_p theta_ref J_lp D_lp m_rG K_p_theta K_i_theta T_lp_max rho_strip".split()


@dataclass(frozen=True)
class LooperParams:
    """Electric looper between two stands (geometry of Choi, Rossiter & Fleming 2007).

    Pivot at distance ``a`` downstream of the upstream stand and ``H_p`` below the
    pass line, arm ``R1``, roll radius ``R2``.  The basic automation holds tension
    with a torque feedforward and the angle with a PI trimming the upstream stand's
    strip speed.
    """

    R1: float = 0.7
    R2: float = 0.125
    a: float = 1.0
    H_p: float = 0.2
    theta_ref: float = math.radians(22.0)
    J_lp: float = 1500.0
    D_lp: float = 2e3
    m_rG: float = 700.0
    K_p_theta: float = 0.2
    K_i_theta: float = 0.1
    T_lp_max: float = 1e5
    rho_strip: float = 7600.0

    def __post_init__(self):
        for n in LOOPER_PARAMS:
            _check("looper.", n, getattr(self, n))


@dataclass(frozen=True)
class GapParams:
    """Strip span between stands ``upstream`` and ``downstream``.

    ``sigma_tear`` (Pa) is the tension stress at which the span's strip tears (the simulator
    checks the plant's tension against it every sample, :func:`vibctl.plant.model.tear_strengths`):
    None (default) derives it from the downstream stand's deformation resistance at the trim,
    0 or ``inf`` means the strip never tears.
    """

    upstream: str
    downstream: str
    L: float = 5.5
    E_s: float = 1.5e10
    sigma_ref: float = 60e6
    looper: LooperParams | None = field(default_factory=LooperParams)
    sigma_tear: float | None = None

    def __post_init__(self):
        owner = f"{self.name}."
        for n in ("L", "E_s", "sigma_ref"):
            _check(owner, n, getattr(self, n))
        if self.sigma_tear is not None and self.sigma_tear != math.inf:  # inf: the strip never tears
            _check(owner, "sigma_tear", self.sigma_tear)
        if self.looper is not None and self.looper.a + self.looper.R1 >= self.L:
            raise ParameterError(f"{owner}looper a + R1 must be shorter than L={self.L:g} m")

    @property
    def name(self) -> str:
        return f"{self.upstream}-{self.downstream}"


STRAIN_RATE_MODES = ("setpoint", "instantaneous")


@dataclass(frozen=True)
class Grade:
    """A strip grade: the coefficients of its deformation-resistance law and their source.

    Every grade uses the form of the published model's law (docs/model.md)::

        K_d = A exp(-B T) eps^n epsdot^m   [MPa],   T = absolute temperature / 1000 K,

    with ``eps`` the relative reduction ``(H - h) / H`` and ``epsdot`` the mean strain
    rate (1/s).  The table :data:`GRADES` (next to the parameters whose ``strip_grade`` it checks) carries the
    coefficients and their source.

    * ``SPA-H`` (default): the weathering steel of the measured passes (Cu-Cr-Ni-P
      alloyed, "container strip"); coefficients of the published model (docs/model.md),
      the law the published model uses.
    * ``SPHC``: plain low-carbon hot-rolled sheet (JIS G 3131, C <= 0.15 %, here
      0.05 %).  No published fit of this form exists for it; the coefficients are a
      least-squares fit (in log space) of Misaka's mean deformation resistance of
      plain carbon steels, ``sigma = exp(0.126 - 1.75 C + 0.594 C^2 + (2851 + 2968 C
      - 1120 C^2) / T_K) eps_t^0.21 epsdot^0.13`` kgf/mm^2 (Misaka & Yoshimoto, J.
      Japan Soc. Technol. Plasticity 8 (1967) 414-422), times 1.15 for plane strain,
      with ``eps_t = ln(1 / (1 - eps))``, over 900-1050 degC, reductions 0.2-0.6 and
      5-100 1/s (largest deviation 1.4 %).  At the F3 pass SPA-H is 1.35 x harder,
      which is the published finding that the harder SPA-H raises the load markedly.

    Examples
    --------
    >>> round(get_grade("SPA-H").resistance(971.53, 0.5, 44.0) / 1e6, 1)   # MPa
    267.5
    >>> grade_names()
    ('SPA-H', 'SPHC')
    """

    name: str
    A_MPa: float
    B: float
    n: float
    m: float
    description: str
    source: str

    def resistance(self, T_C, eps, eps_dot):
        """Deformation resistance in Pa at entry temperature ``T_C`` (degC)."""
        T = (T_C + 273.15) / 1000.0
        return self.A_MPa * 1e6 * math.exp(-self.B * T) * eps**self.n * eps_dot**self.m


GRADES: dict[str, Grade] = {
    "SPA-H": Grade("SPA-H", 5922.5, 2.95, -0.01, 0.15,
                   "weathering steel (Cu-Cr-Ni-P), the measured container-strip passes",
                   "the published model's law (docs/model.md)"),
    "SPHC": Grade("SPHC", 1610.5, 1.928, 0.269, 0.13,
                  "plain low-carbon hot-rolled sheet, C 0.05 %",
                  "fit of Misaka & Yoshimoto (1967) plain-carbon-steel law, C = 0.05 %, x 1.15 plane strain, "
                  "900-1050 degC, eps 0.2-0.6, 5-100 1/s (within 1.4 %)"),
}
DEFAULT_GRADE = "SPA-H"


def grade_names() -> tuple[str, ...]:
    """Names of the strip grades in the table."""
    return tuple(GRADES)


def get_grade(name: str) -> Grade:
    """The grade called ``name``; :class:`~vibctl.plant.params.ParameterError` naming the valid ones otherwise."""
    try:
        return GRADES[name]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown strip grade {name!r}; valid: {', '.join(GRADES)}") from None


@dataclass(frozen=True)
class MillParams:
    """A line of stands coupled by strip spans.

    Parameters
    ----------
    name : preset name.
    stands : stands in rolling order.
    gaps : ``len(stands) - 1`` spans, gap ``i`` between stand ``i`` and ``i+1``.
    pivot : the stand whose ``omega_r`` is the speed set point; the others follow by
        mass flow where their ``omega_r`` is ``None``.
    strain_rate : ``"setpoint"`` (quasi-static, default) or ``"instantaneous"``
        (deformation resistance follows the instantaneous roll speed).
    paper_mode : one stand as published: rolling force frozen at trim, tension
        forces constant (``T_B0``, ``T_F0``), no mass-flow dynamics.
    strip_grade : steel grade of the strip, a name of :data:`GRADES`
        (``"SPA-H"``, the measured passes, or ``"SPHC"``); it selects the
        deformation-resistance law of the rolling-force model.
    """

    name: str
    stands: tuple[StandParams, ...]
    gaps: tuple[GapParams, ...] = ()
    pivot: str = ""
    strain_rate: str = "setpoint"
    paper_mode: bool = False
    strip_grade: str = "SPA-H"
    notes: Mapping[str, str] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self):
        if not self.stands:
            raise ParameterError("a mill needs at least one stand")
        names = [s.name for s in self.stands]
        if len(set(names)) != len(names):
            raise ParameterError(f"stand names must be unique, got {names}")
        if len(self.gaps) != len(self.stands) - 1:
            raise ParameterError(f"{len(self.stands)} stands need {len(self.stands) - 1} gaps, got {len(self.gaps)}")
        for i, g in enumerate(self.gaps):
            if (g.upstream, g.downstream) != (names[i], names[i + 1]):
                raise ParameterError(f"gap {i} must join {names[i]}-{names[i + 1]}, got {g.name}")
            if abs(self.stands[i].h - self.stands[i + 1].H) > 1e-9:
                raise ParameterError(
                    f"{names[i]}.h={self.stands[i].h:g} m must equal {names[i + 1]}.H={self.stands[i + 1].H:g} m"
                )
        if not self.pivot:
            object.__setattr__(self, "pivot", names[0] if len(names) == 1 else names[len(names) // 2])
        if self.pivot not in names:
            raise ParameterError(f"pivot={self.pivot!r} is not a stand; valid: {', '.join(names)}")
        if self.stand(self.pivot).omega_r is None:
            raise ParameterError(f"{self.pivot}.omega_r (pivot stand) must be given")
        if self.strain_rate not in STRAIN_RATE_MODES:
            raise ParameterError(f"strain_rate={self.strain_rate!r}; valid: {', '.join(STRAIN_RATE_MODES)}")
        get_grade(self.strip_grade)
        if self.paper_mode and len(self.stands) != 1:
            raise ParameterError("paper_mode is the one-stand published model: it needs exactly one stand")

    @property
    def stand_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stands)

    @property
    def gap_names(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.gaps)

    def stand(self, name: str) -> StandParams:
        for s in self.stands:
            if s.name == name:
                return s
        raise ParameterError(f"unknown stand {name!r}; valid: {', '.join(self.stand_names)}")

    def gap(self, name: str) -> GapParams:
        for g in self.gaps:
            if g.name == name:
                return g
        raise ParameterError(f"unknown gap {name!r}; valid: {', '.join(self.gap_names) or '(none)'}")


_MILL_OPTIONS = {"strain_rate": str, "pivot": str, "strip_grade": str}
# a boundary tension is a stress or a force: setting one clears the other
_EXCLUSIVE = {"sigma_B0": ("T_B0", 0.0), "T_B0": ("sigma_B0", None),
              "sigma_F0": ("T_F0", 0.0), "T_F0": ("sigma_F0", None)}


def _suggest(name: str, valid) -> str:
    valid = list(valid)
    same = [v for v in valid if v.lower() == name.lower()]
    close = same or difflib.get_close_matches(name, valid, n=3, cutoff=0.6)
    return f" (did you mean {' or '.join(close)}?)" if close else ""


def _coerce(name: str, text):
    if not isinstance(text, str):
        return text
    t = text.strip()
    if t.lower() in ("none", "null", "model"):
        return None
    try:
        return float(t)
    except ValueError:
        raise ParameterError(f"{name}={text!r} is not a number") from None


def parse_overrides(items) -> dict[str, object]:
    """Parse ``["NAME=VALUE", ...]`` (the CLI's ``--set``) into a dict."""
    out: dict[str, object] = {}
    for item in items or ():
        if "=" not in item:
            raise ParameterError(f"--set {item!r}: expected NAME=VALUE, e.g. F3.K=1.1e7")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def apply_overrides(mill: MillParams, overrides: Mapping[str, object]) -> MillParams:
    """Return a new mill with ``overrides`` applied.

    Names are ``NAME`` (every stand and gap that has it), ``STAND.NAME``
    (``F3.K``), ``GAP.NAME`` (``F2-F3.E_s``) or ``GAP.looper.NAME``; the mill
    options ``strain_rate``, ``pivot`` and ``strip_grade`` are set by their bare
    names.  Setting a boundary tension as a stress (``sigma_B0``) clears its force
    (``T_B0``) and vice versa.  A changed ``J_M``/``J_L`` moves the speed-PI gains
    by the tuning rule unless ``Kp``/``Ki`` are pinned (see
    :meth:`StandParams.speed_pi_gains`).  An unknown name is a
    :class:`ParameterError` with close matches suggested.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> m = apply_overrides(load_preset("csp-f3"), {"F3.K": 1.0e7})
    >>> m.stand("F3").K
    10000000.0
    """
    stands = {s.name: s for s in mill.stands}
    gaps = {g.name: g for g in mill.gaps}
    mill_kw: dict[str, object] = {}
    stand_names = set(StandParams.__dataclass_fields__) - {"name"}
    gap_names = {"L", "E_s", "sigma_ref", "sigma_tear"}
    looper_names = set(LOOPER_PARAMS)

    pending: dict[str, dict] = {}  # a stand's changes, made together (J_S needs its K_S)

    def set_stand(sname, key, raw):
        kw = {key: _coerce(f"{sname}.{key}", raw)}
        if key in _EXCLUSIVE and kw[key] is not None:
            other, cleared = _EXCLUSIVE[key]
            kw[other] = cleared
        pending.setdefault(sname, {}).update(kw)

    def set_gap(gname, key, raw):
        g = gaps[gname]
        if key in looper_names:
            if g.looper is None:
                raise ParameterError(f"{gname}.{key}: gap {gname} has no looper")
            try:
                lp = dataclasses.replace(g.looper, **{key: _coerce(f"{gname}.{key}", raw)})
            except ParameterError as e:  # name the gap, not just "looper"
                raise ParameterError(str(e).replace("looper.", f"{gname}.", 1)) from None
            gaps[gname] = dataclasses.replace(g, looper=lp)
        else:
            gaps[gname] = dataclasses.replace(g, **{key: _coerce(f"{gname}.{key}", raw)})

    for full, raw in overrides.items():
        parts = full.split(".")
        if len(parts) == 1:
            key = parts[0]
            if key in _MILL_OPTIONS:
                mill_kw[key] = str(raw)
            elif key in stand_names:
                for sname in stands:
                    set_stand(sname, key, raw)
            elif key in gap_names or key in looper_names:
                if not gaps:
                    raise ParameterError(f"{key}: preset {mill.name} has no strip gaps")
                for gname in gaps:
                    set_gap(gname, key, raw)
            else:
                valid = sorted(stand_names | gap_names | looper_names | set(_MILL_OPTIONS))
                raise ParameterError(f"unknown parameter {key!r}{_suggest(key, valid)}; valid names: {' '.join(valid)}")
        else:
            owner, key = parts[0], parts[-1]
            if owner in stands and len(parts) == 2 and key in stand_names:
                set_stand(owner, key, raw)
            elif owner in gaps and key in (gap_names | looper_names) and len(parts) in (2, 3):
                set_gap(owner, key, raw)
            elif owner not in stands and owner not in gaps:
                raise ParameterError(
                    f"unknown stand or gap {owner!r} in {full!r}{_suggest(owner, [*stands, *gaps])}; "
                    f"valid: {', '.join([*stands, *gaps])}"
                )
            else:
                valid = stand_names if owner in stands else gap_names | looper_names
                raise ParameterError(f"unknown parameter {key!r} in {full!r}{_suggest(key, valid)}; "
                                     f"valid names: {' '.join(sorted(valid))}")
    for sname, kw in pending.items():
        stands[sname] = dataclasses.replace(stands[sname], **kw)
    return dataclasses.replace(mill, stands=tuple(stands.values()), gaps=tuple(gaps.values()), **mill_kw)
