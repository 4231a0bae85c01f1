"""Identification experiments a drive can play: a torque-trim sequence and the scenario that runs it.

:func:`design_experiment` makes an :class:`Experiment`: a PRBS or a Schroeder multisine on one
stand's torque trim (``S.torque_trim``, N m), sampled at the controller's sample time, checked
against the drive's headroom and a twist budget before anything runs.  :meth:`Experiment.scenario`
gives the scenario that plays it on the simulator (steady rolling plus the injection,
:class:`~vibctl.loop.scenarios.Injection`), :meth:`Experiment.write` the folder
``vibctl experiment`` writes (``excitation.csv``, ``experiment.json``) and :func:`load_experiment`
reads it back (docs/identification.md).

>>> exp = design_experiment("csp-f2-f4", "F3", signal="multisine", amplitude_Nm=5e4, band_Hz=(5, 60),
...                         duration_s=2.0)
>>> exp.input, exp.t.size, round(float(abs(exp.trim_Nm).max()))
('F3.torque_trim', 2000, 50000)

The signals:

* ``prbs``: a maximum-length sequence of order ``n`` (period ``2**n - 1`` clock periods) with the
  levels ``+-amplitude_Nm``.  Its clock period is a whole number of samples chosen so that the
  band's top lies at or below the sequence's -3 dB frequency, ``PRBS_3DB / T_clock`` (the power
  spectrum of a PRBS is ``sinc^2(f T_clock)``, half its low-frequency level at ``0.443 / T_clock``);
  the order is the largest whose period fits in the duration (the sequence repeats to fill it).
  Where less than :data:`PRBS_MIN_IN_BAND` of its power falls in the band it is filtered to the band
  (its DFT lines outside the band zeroed) and rescaled to the amplitude;
* ``multisine``: the lines of the FFT grid of the duration (``m / duration_s``) inside the band,
  equal amplitudes and Schroeder phases ``-pi k (k - 1) / K`` (a low crest factor), scaled so that
  the sequence's peak is ``amplitude_Nm``.  It is periodic over the duration.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.signal

from vibctl.io import write_json, write_text
from vibctl.loop.scenarios import Injection, Scenario, get_scenario
from vibctl.plant.linearize import discretize, linearize
from vibctl.plant.model import MillModel, build_model
from vibctl.plant.params import MillParams, ParameterError
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim
from vibctl.records.io import load

__all__ = ["Experiment", "design_experiment", "load_experiment", "SIGNALS", "DEFAULT_DT_S", "HEADROOM_FRACTION",
           "TWIST_BUDGET", "PRBS_3DB", "PRBS_MIN_ORDER", "PRBS_MIN_IN_BAND", "MIN_LINES", "LOW_EDGE_CYCLES",
           "EXCITATION_FILE", "EXPERIMENT_FILE", "FORMAT"]

SIGNALS = ("prbs", "multisine")
DEFAULT_DT_S = 1e-3  # the controller sample time of the simulator and the command line (their default --dt)
HEADROOM_FRACTION = 0.5
"""The amplitude may use this fraction of the drive's headroom ``T_M_max - |T_M trim|``: the other
half is left to the speed loop's reaction to the injection (at the torsional mode the motor torque
swings by about the injection's amplitude again), the roll-gap and motor excitation of steady
rolling and the sensor noise the speed loop feeds back."""
TWIST_BUDGET = 0.25
"""The linearized plant's peak twist change over the sequence may be this fraction of the stand's
steady twist: the spindle's torque then swings by at most +-25 % of its rolling torque (a torque
amplification of 1.25, well below the 1.5-2 of a head bite the spindle is designed for), it never
unloads (no lash impact in the couplings) and the response stays in the range where the
linearization describes the plant, which an identification experiment assumes."""
PRBS_3DB = 0.443  # the -3 dB frequency of sinc^2(f T): 0.443 / T
PRBS_MIN_ORDER = 5  # a period of at least 31 clock periods: a flat spectrum on at least a few lines
PRBS_MIN_IN_BAND = 0.5  # a PRBS with less of its power in the band is filtered to the band
MIN_LINES = 3  # a multisine needs at least this many lines in the band
LOW_EDGE_CYCLES = 4.0
"""The duration must hold this many periods of the band's low edge: the frequency response is read
with Welch segments of at least two such periods, and three of them with 50 % overlap span four."""
EXCITATION_FILE = "excitation.csv"
EXPERIMENT_FILE = "experiment.json"
FORMAT = "vibctl-experiment-1"
_TAIL_S = 0.2  # the twist prediction follows the plant this long after the sequence (its ringing)


@dataclass(frozen=True, eq=False)
class Experiment:
    """An identification experiment: a torque-trim sequence for one stand.

    Attributes
    ----------
    stand : the stand whose torque trim carries the sequence.
    signal : ``"prbs"`` or ``"multisine"``.
    band_Hz : ``(lo, hi)``, the band excited, Hz.
    amplitude_Nm : the sequence's peak ``|trim|``, N m.
    dt : the sample time, s (the controller's).
    t : sample times from 0, s (read-only).
    trim_Nm : the torque trim per sample, N m (read-only).
    preset : the mill's name.
    duration_s : ``t.size * dt``, s.
    seed : the PRBS's register seed (unused by a multisine: its phases are Schroeder's).
    lines_Hz : a multisine's lines, Hz (empty for a PRBS).
    prbs : a PRBS's figures (``order``, ``clock_samples``, ``clock_period_s``, ``period_s``,
        ``in_band_power_fraction``, ``filtered``); empty for a multisine.
    checks : the headroom, rate and twist figures (see :func:`design_experiment`).
    """

    stand: str
    signal: str
    band_Hz: tuple
    amplitude_Nm: float
    dt: float
    t: np.ndarray = field(repr=False)
    trim_Nm: np.ndarray = field(repr=False)
    preset: str = ""
    duration_s: float = 0.0
    seed: int = 0
    lines_Hz: tuple = field(default=(), repr=False)
    prbs: dict = field(default_factory=dict, repr=False)
    checks: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        for nm in ("t", "trim_Nm"):
            a = np.array(getattr(self, nm), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, nm, a)
        object.__setattr__(self, "band_Hz", tuple(float(b) for b in self.band_Hz))
        object.__setattr__(self, "lines_Hz", tuple(float(f) for f in self.lines_Hz))
        object.__setattr__(self, "prbs", dict(self.prbs))
        object.__setattr__(self, "checks", dict(self.checks))

    @property
    def input(self) -> str:
        """The input the sequence is added to: ``S.torque_trim``."""
        return f"{self.stand}.torque_trim"

    def injection(self, t_start: float) -> Injection:
        """The sequence as an :class:`~vibctl.loop.scenarios.Injection` from ``t_start`` (s)."""
        return Injection({self.input: self.trim_Nm}, t_start=t_start, dt=self.dt)

    def scenario(self, base="steady") -> Scenario:
        """The scenario that plays the experiment: ``base`` (default steady rolling) plus the injection.

        The injection starts after the base scenario's settle time (``t_start + settle_s``); the run
        lasts the base scenario's duration or to the end of the sequence, whichever is longer.

        Parameters
        ----------
        base : a scenario name, file or :class:`~vibctl.loop.scenarios.Scenario`.
        """
        sc = get_scenario(base)
        t0 = sc.t_start + sc.settle_s
        dur = max(float(sc.duration), float(sc.settle_s) + self.duration_s)
        desc = (f"{sc.description}, plus a {self.signal} of +-{self.amplitude_Nm:.3g} N m on {self.input} "
                f"({self.band_Hz[0]:g}-{self.band_Hz[1]:g} Hz) from {t0:g} s")
        return dataclasses.replace(sc, name=f"{sc.name}+{self.signal}", description=desc, duration=dur,
                                   injection=self.injection(t0))

    def write_csv(self, path) -> None:
        """The sequence as a record-format CSV file: columns ``t`` (s) and ``S.torque_trim`` (N m), written
        atomically with every digit of the values (read back exactly)."""
        rows = "\n".join(f"{t!r},{v!r}" for t, v in zip(self.t.tolist(), self.trim_Nm.tolist()))
        write_text(Path(path), f"t,{self.input}\n{rows}\n")

    def document(self) -> dict:
        """The settings and figures of ``experiment.json`` (docs/contract.md)."""
        return {"format": FORMAT, "preset": self.preset, "stand": self.stand, "input": self.input,
                "signal": self.signal, "amplitude_Nm": self.amplitude_Nm, "band_Hz": list(self.band_Hz),
                "duration_s": self.duration_s, "dt_s": self.dt, "samples": int(self.t.size), "seed": self.seed,
                "excitation": EXCITATION_FILE, "lines_Hz": list(self.lines_Hz),
                "line_spacing_Hz": 1.0 / self.duration_s if self.signal == "multisine" else None,
                "prbs": dict(self.prbs) or None, "checks": dict(self.checks),
                "rms_Nm": float(np.sqrt(np.mean(self.trim_Nm ** 2))),
                "crest_factor": _crest(self.trim_Nm)}

    def write(self, folder) -> None:
        """Write ``folder/excitation.csv`` and ``folder/experiment.json`` (stage the folder for atomicity)."""
        folder = Path(folder)
        self.write_csv(folder / EXCITATION_FILE)
        write_json(folder / EXPERIMENT_FILE, self.document())


def _crest(x: np.ndarray) -> float:
    rms = float(np.sqrt(np.mean(x ** 2)))
    return float(np.max(np.abs(x)) / rms) if rms > 0 else 0.0


def _model(mill_or_model) -> MillModel:
    if isinstance(mill_or_model, MillModel):
        return mill_or_model
    if isinstance(mill_or_model, MillParams):
        return build_model(mill_or_model)
    if isinstance(mill_or_model, (str, Path)):
        return build_model(load_preset(mill_or_model))
    raise TypeError(f"mill_or_model must be a preset name or file, a MillParams or a MillModel, "
                    f"got {type(mill_or_model).__name__}")


def _finite(name: str, v, unit: str) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise ParameterError(f"{name}={v!r} must be a finite number of {unit}")
    return float(v)


def _band(band_Hz, dt: float) -> tuple[float, float]:
    nyq = 0.5 / dt
    try:
        lo, hi = band_Hz
    except (TypeError, ValueError):
        raise ParameterError(f"band_Hz={band_Hz!r} must be (lo, hi) in Hz with 0 < lo < hi < {nyq:g} Hz "
                             f"(the Nyquist frequency of dt={dt:g} s)") from None
    lo, hi = _finite("band_Hz low edge", lo, "Hz"), _finite("band_Hz high edge", hi, "Hz")
    if not 0 < lo < hi < nyq:
        raise ParameterError(f"band_Hz=({lo:g}, {hi:g}) out of range; valid 0 < lo < hi < {nyq:g} Hz "
                             f"(the Nyquist frequency of dt={dt:g} s)")
    return lo, hi


def _prbs(n_samples: int, dt: float, lo: float, hi: float, seed: int):
    """The PRBS of ``n_samples`` (levels +-1, or filtered to the band) and its figures."""
    k = max(1, int(math.floor(PRBS_3DB / (hi * dt))))
    order = int(math.floor(math.log2(n_samples / k + 1)))
    if order < PRBS_MIN_ORDER:
        need = (2 ** PRBS_MIN_ORDER - 1) * k * dt
        raise ParameterError(f"duration_s={n_samples * dt:g} s holds {n_samples // k} clock periods of "
                             f"{k * dt:g} s (set by the band's top {hi:g} Hz); a PRBS needs at least "
                             f"{2 ** PRBS_MIN_ORDER - 1}: valid duration_s >= {need:g} s or a higher band top")
    rng = np.random.default_rng(seed)
    state = rng.integers(0, 2, order)
    if not state.any():
        state[0] = 1
    seq, _ = scipy.signal.max_len_seq(order, state=state)
    levels = 2.0 * seq.astype(float) - 1.0
    x = np.tile(np.repeat(levels, k), n_samples // (k * levels.size) + 1)[:n_samples]
    f = np.fft.rfftfreq(n_samples, dt)
    X = np.fft.rfft(x)
    w = np.where((f > 0) & (f < 0.5 / dt), 2.0, 1.0)  # one-sided power weights
    p = w * np.abs(X) ** 2
    inside = (f >= lo) & (f <= hi)
    frac = float(p[inside].sum() / p.sum())
    filtered = frac < PRBS_MIN_IN_BAND
    if filtered:
        x = np.fft.irfft(np.where(inside, X, 0.0), n_samples)
        x /= np.max(np.abs(x))
    figures = {"order": order, "clock_samples": k, "clock_period_s": k * dt, "period_s": (2 ** order - 1) * k * dt,
               "f_3dB_Hz": PRBS_3DB / (k * dt), "in_band_power_fraction": frac, "filtered": bool(filtered)}
    return x, figures


def _multisine(n_samples: int, dt: float, lo: float, hi: float):
    T = n_samples * dt
    m = np.arange(int(math.ceil(lo * T - 1e-9)), int(math.floor(hi * T + 1e-9)) + 1)
    m = m[(m >= 1) & (m < n_samples / 2)]
    if m.size < MIN_LINES:
        raise ParameterError(f"band_Hz=({lo:g}, {hi:g}) holds {m.size} line(s) of the {1 / T:g} Hz grid of "
                             f"duration_s={T:g} s; a multisine needs at least {MIN_LINES}: valid a band at least "
                             f"{(MIN_LINES - 1) / T:g} Hz wide or a longer duration")
    K = m.size
    kk = np.arange(1, K + 1)
    phase = -np.pi * kk * (kk - 1) / K
    t = dt * np.arange(n_samples)
    x = np.cos(2 * np.pi * np.outer(m / T, t) + phase[:, None]).sum(axis=0)
    return x / np.max(np.abs(x)), tuple(m / T)


def _linear_response(model: MillModel, stand: str, x: np.ndarray, dt: float, p) -> dict:
    """The linearized plant's peak changes over the sequence ``x`` on ``stand``'s torque trim (and
    :data:`_TAIL_S` after), from the trim at the schedule ``p`` (speed loops as ``p`` has them)."""
    tr = trim(model, p)
    lin = linearize(model, tr)
    Ad, Bd = discretize(lin, dt)
    b = Bd[:, model.input_index(f"{stand}.torque_trim")]
    rows = [lin.output_names.index(f"{stand}.{n}") for n in ("twist", "motor_torque", "shaft_torque")]
    C = lin.C[rows]
    u = np.concatenate([x, np.zeros(int(round(_TAIL_S / dt)))])
    dx = np.zeros(Ad.shape[0])
    peak = np.zeros(len(rows))
    for uk in u:
        dx = Ad @ dx + b * uk
        peak = np.maximum(peak, np.abs(C @ dx))
    return {"tr": tr, "twist_rad": float(peak[0]), "motor_torque_Nm": float(peak[1]),
            "shaft_torque_Nm": float(peak[2])}


def design_experiment(mill_or_model, stand: str, signal: str = "prbs", amplitude_Nm: float = 5e4,
                      band_Hz=(5.0, 60.0), duration_s: float = 2.0, dt: float | None = None,
                      seed: int = 0) -> Experiment:
    """Design an identification experiment on ``stand``'s torque trim, checked before anything runs.

    Parameters
    ----------
    mill_or_model : a preset name or file, a :class:`~vibctl.plant.params.MillParams` or a
        :class:`~vibctl.plant.model.MillModel`.
    stand : the stand excited (its ``S.torque_trim``).
    signal : ``"prbs"`` or ``"multisine"`` (see the module's docstring).
    amplitude_Nm : the sequence's peak ``|trim|``, N m, in ``[0, limit]``: the limit is the smaller
        of :data:`HEADROOM_FRACTION` of the drive's headroom ``T_M_max - |T_M trim|`` and the
        amplitude whose predicted peak twist change is :data:`TWIST_BUDGET` of the steady twist.
        The sequence's steepest step through the current loop (``step / max(tau_T, dt)``) must also
        stay within the drive's torque rate limit ``dT_M_max``.
    band_Hz : ``(lo, hi)``, Hz, with ``0 < lo < hi <`` the Nyquist frequency ``1 / (2 dt)``.
    duration_s : the sequence's length, s, in (0, 600], at least :data:`LOW_EDGE_CYCLES` periods of
        the band's low edge (and, for a PRBS, 31 clock periods; for a multisine, 3 lines in the band).
    dt : the sample time, s, in [1e-4, 0.05] (default :data:`DEFAULT_DT_S`, the controller's).
    seed : a PRBS's register seed, integer >= 0.

    Returns
    -------
    Experiment
        ``checks`` holds ``T_M_max_Nm``, ``trim_motor_torque_Nm``, ``headroom_Nm``,
        ``headroom_fraction``, ``amplitude_limit_headroom_Nm``, ``steady_twist_rad``,
        ``predicted_peak_twist_change_rad``, ``twist_fraction`` (of the steady twist),
        ``twist_budget``, ``amplitude_limit_twist_Nm``, ``predicted_peak_motor_torque_change_Nm``,
        ``predicted_peak_shaft_torque_change_Nm``, ``max_step_Nm``, ``torque_rate_Nm_s``,
        ``dT_M_max_Nm_s``.

    Raises
    ------
    ParameterError : one line naming the parameter and its valid range.
    """
    model = _model(mill_or_model)
    if not isinstance(stand, str) or stand not in model.stands:
        raise ParameterError(f"stand={stand!r} unknown; valid: {', '.join(model.stands)}")
    if signal not in SIGNALS:
        raise ParameterError(f"signal={signal!r} unknown; valid: {', '.join(SIGNALS)}")
    dt = DEFAULT_DT_S if dt is None else _finite("dt", dt, "s")
    if not 1e-4 <= dt <= 0.05:
        raise ParameterError(f"dt={dt:g} s out of range; valid [1e-4, 0.05] s")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2 ** 63:
        raise ParameterError(f"seed={seed!r} must be an integer in [0, 2**63)")
    A = _finite("amplitude_Nm", amplitude_Nm, "N m")
    lo, hi = _band(band_Hz, dt)
    T = _finite("duration_s", duration_s, "s")
    if not 0 < T <= 600:
        raise ParameterError(f"duration_s={T:g} s out of range; valid (0, 600] s")
    if T < LOW_EDGE_CYCLES / lo:
        raise ParameterError(f"duration_s={T:g} s is too short for the band's low edge {lo:g} Hz; valid "
                             f"duration_s >= {LOW_EDGE_CYCLES / lo:g} s ({LOW_EDGE_CYCLES:g} periods of it) or "
                             f"a low edge >= {LOW_EDGE_CYCLES / T:.3g} Hz")
    n = int(round(T / dt))
    st = model.mill.stand(stand)
    p = get_scenario("steady").initial_schedule(model)
    if signal == "prbs":
        x, prbs = _prbs(n, dt, lo, hi, int(seed))
        lines = ()
    else:
        (x, lines), prbs = _multisine(n, dt, lo, hi), {}
    resp = _linear_response(model, stand, x, dt, p)  # per N m of amplitude: linear
    tr = resp["tr"]
    T_trim = abs(float(tr.x[model.index(f"{stand}.motor_torque")]))
    headroom = st.T_M_max - T_trim
    lim_head = HEADROOM_FRACTION * headroom
    twist0 = abs(float(tr.x[model.index(f"{stand}.twist")]))
    lim_twist = TWIST_BUDGET * twist0 / resp["twist_rad"] if resp["twist_rad"] > 0 else math.inf
    step = float(np.max(np.abs(np.diff(x)))) if x.size > 1 else 0.0
    lim_rate = st.dT_M_max * max(st.tau_T, dt) / step if step > 0 else math.inf
    if A < 0 or A > lim_head:
        raise ParameterError(f"amplitude_Nm={A:g} N m out of range; valid [0, {lim_head:.4g}] N m "
                             f"({HEADROOM_FRACTION:g} of {stand}'s headroom: T_M_max {st.T_M_max:.4g} - trim motor "
                             f"torque {T_trim:.4g} N m)")
    if A > lim_twist:
        raise ParameterError(f"amplitude_Nm={A:g} N m: the predicted peak twist change "
                             f"{A * resp['twist_rad']:.3g} rad is {A * resp['twist_rad'] / twist0:.0%} of {stand}'s "
                             f"steady twist {twist0:.3g} rad, over the {TWIST_BUDGET:.0%} budget; valid "
                             f"amplitude_Nm <= {lim_twist:.4g} N m for this signal and band")
    if A > lim_rate:
        raise ParameterError(f"amplitude_Nm={A:g} N m: the sequence's steepest step asks {stand}'s current loop "
                             f"for {A * step / max(st.tau_T, dt):.3g} N m/s, over its rate limit dT_M_max "
                             f"{st.dT_M_max:.3g} N m/s; valid amplitude_Nm <= {lim_rate:.4g} N m")
    checks = {"T_M_max_Nm": st.T_M_max, "trim_motor_torque_Nm": T_trim, "headroom_Nm": headroom,
              "headroom_fraction": HEADROOM_FRACTION, "amplitude_limit_headroom_Nm": lim_head,
              "steady_twist_rad": twist0, "predicted_peak_twist_change_rad": A * resp["twist_rad"],
              "twist_fraction": A * resp["twist_rad"] / twist0 if twist0 > 0 else None,
              "twist_budget": TWIST_BUDGET,
              "amplitude_limit_twist_Nm": lim_twist if math.isfinite(lim_twist) else None,
              "predicted_peak_motor_torque_change_Nm": A * resp["motor_torque_Nm"],
              "predicted_peak_shaft_torque_change_Nm": A * resp["shaft_torque_Nm"],
              "max_step_Nm": A * step, "torque_rate_Nm_s": A * step / max(st.tau_T, dt),
              "amplitude_limit_rate_Nm": lim_rate if math.isfinite(lim_rate) else None,
              "dT_M_max_Nm_s": st.dT_M_max}
    return Experiment(stand=stand, signal=signal, band_Hz=(lo, hi), amplitude_Nm=A, dt=dt, t=dt * np.arange(n),
                      trim_Nm=A * x, preset=model.mill.name, duration_s=n * dt, seed=int(seed), lines_Hz=lines,
                      prbs=prbs, checks=checks)


def load_experiment(folder) -> Experiment:
    """Read the folder ``vibctl experiment`` wrote (``experiment.json``, ``excitation.csv``).

    Raises
    ------
    ParameterError : one line naming the file and what is wrong with it.
    """
    folder = Path(folder)
    jp, cp = folder / EXPERIMENT_FILE, folder / EXCITATION_FILE
    if not folder.is_dir():
        raise ParameterError(f"experiment {folder}: no such folder (write one with vibctl experiment ... --out DIR)")
    for f in (jp, cp):
        if not f.is_file():
            raise ParameterError(f"experiment {folder}: missing {f.name} (write it with vibctl experiment ... --out DIR)")
    try:
        doc = json.loads(jp.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ParameterError(f"experiment {jp}: not a JSON document ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterError(f"experiment {jp}: not an experiment document (format {FORMAT!r} expected)")
    for k in ("stand", "signal", "band_Hz", "amplitude_Nm", "dt_s", "samples"):
        if k not in doc:
            raise ParameterError(f"experiment {jp}: missing field {k!r}")
    stand = doc["stand"]
    if not isinstance(stand, str) or not isinstance(doc.get("dt_s"), (int, float)) or not doc["dt_s"] > 0:
        raise ParameterError(f"experiment {jp}: stand must be a name and dt_s a positive number of s")
    rec = load(cp, require=[f"{stand}.torque_trim"])
    x = np.asarray(rec[f"{stand}.torque_trim"], dtype=float)
    dt = float(doc["dt_s"])
    if x.size != doc["samples"] or not np.all(np.isfinite(x)):
        raise ParameterError(f"experiment {cp}: {x.size} finite samples expected {doc['samples']} (experiment.json)")
    if abs(rec.dt - dt) > 1e-6 * dt:
        raise ParameterError(f"experiment {cp}: sample time {rec.dt:g} s, experiment.json says dt_s={dt:g} s")
    return Experiment(stand=stand, signal=str(doc["signal"]), band_Hz=tuple(doc["band_Hz"]),
                      amplitude_Nm=float(doc["amplitude_Nm"]), dt=dt, t=np.asarray(rec.t) - rec.t[0], trim_Nm=x,
                      preset=str(doc.get("preset", "")), duration_s=x.size * dt, seed=int(doc.get("seed", 0)),
                      lines_Hz=tuple(doc.get("lines_Hz") or ()), prbs=doc.get("prbs") or {},
                      checks=doc.get("checks") or {})
