"""The frequency response of a record, measured (H1 with coherence), and the linearized model's beside it.

:func:`measured_frf` reads the non-parametric frequency response from an injected input channel of
a :class:`~vibctl.records.io.Record` (``F3.torque_trim``, the command sent) to measured channels
(``F3.shaft_torque`` from the strain gauge, ``F3.omega_M`` from the encoder, ...): the H1
estimator ``H = S_uy / S_uu`` and the coherence ``|S_uy|^2 / (S_uu S_yy)`` from Welch's averaged
cross and auto spectra (Hann segments, 75 % overlap, each segment's mean removed).  H1 is
unbiased by noise on the outputs (sensor noise, the mill's own excitation), which the coherence
measures; the input is the command the drive sent, known without noise.

:func:`model_frf` gives the linearized model's response at the same frequencies: the trim of
steady rolling, the stands' speed loops closed (the basic automation, as a run with ``pi`` or any
controller built on it has them), the readings' delay of the conditions and the zero-order hold of
the command.  :func:`resonance` reads a torsional resonance from either: the frequency and damping
of a second-order fit to the response around the peak of ``|H|`` (weighted by the coherence), and
the half-power bandwidth.

>>> import numpy as np
>>> from vibctl.records import Record
>>> rng = np.random.default_rng(0); t = 1e-3 * np.arange(4000); u = rng.standard_normal(t.size)
>>> y = np.convolve(u, [0.5, 0.25], mode="full")[:t.size]         # H(z) = 0.5 + 0.25 z^-1
>>> frf = measured_frf(Record(t, {"F3.torque_trim": u, "F3.omega_M": y}, dt=1e-3), outputs=("F3.omega_M",))
>>> bool(abs(np.abs(frf.H["F3.omega_M"]).max() - 0.75) < 0.01), bool(frf.coherence["F3.omega_M"].min() > 0.99)
(True, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

import numpy as np
import scipy.signal

from vibctl.loop.scenarios import get_scenario
from vibctl.loop.sensors import measurement_names, sensor_model
from vibctl.plant.linearize import linearize, torsional_mode
from vibctl.plant.model import MillModel, build_model
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.plant.trim import trim
from vibctl.records.io import Record

__all__ = ["FRF", "Resonance", "measured_frf", "model_frf", "resonance", "signal_unit", "MIN_SEGMENTS",
           "PEAK_BAND", "DEFAULT_OUTPUTS", "torsional_mode_of",
           "excitation_lines_Hz", "remove_lines"]

DEFAULT_OUTPUTS = ("shaft_torque", "omega_M")  # of the excited stand
MIN_SEGMENTS = 3  # Welch segments (50 % overlap) at least: coherence from fewer is not an estimate
OVERLAP = 0.75  # of a Welch segment
NFFT_FACTOR = 4  # each segment zero-padded to this many times its length: a finer grid to read a peak on
PEAK_BAND = 0.25  # the second-order fit uses the bins within +-25 % of the peak's frequency
_UNITS = {"shaft_torque": "N m", "motor_torque": "N m", "torque_trim": "N m", "automation_torque": "N m",
          "looper_torque": "N m", "load_torque": "N m", "omega_M": "rad/s", "omega_L": "rad/s",
          "speed_trim": "rad/s", "twist": "rad", "looper_angle": "rad", "tension": "Pa", "tension_force": "N",
          "rolling_force": "N"}


def signal_unit(name: str) -> str:
    """The SI unit of a signal name (``F3.omega_M`` -> ``rad/s``; ``""`` if not known)."""
    return _UNITS.get(name.rpartition(".")[2], "")


@dataclass(frozen=True, eq=False)
class FRF:
    """A frequency response from one input to several outputs.

    Attributes
    ----------
    f_Hz : frequencies, Hz (read-only).
    H : output name -> complex response per frequency, in the output's unit per the input's.
    coherence : output name -> coherence per frequency in [0, 1] (a model's: empty).
    input : the input channel.
    units : output name -> the unit of ``H`` (``"(rad/s)/(N m)"``).
    source : what it was read from (a record's file, ``"model"``).
    resolution_Hz : the frequency resolution of the segments, Hz (a model's: 0).
    segments : Welch segments averaged (a model's: 0).
    """

    f_Hz: np.ndarray
    H: Mapping[str, np.ndarray]
    coherence: Mapping[str, np.ndarray]
    input: str
    units: Mapping[str, str]
    source: str = ""
    resolution_Hz: float = 0.0
    segments: int = 0

    def __post_init__(self):
        f = np.array(self.f_Hz, dtype=float)
        f.setflags(write=False)
        object.__setattr__(self, "f_Hz", f)
        for nm, dtype in (("H", complex), ("coherence", float)):
            d = {}
            for k, v in dict(getattr(self, nm)).items():
                a = np.array(v, dtype=dtype)
                a.setflags(write=False)
                d[str(k)] = a
            object.__setattr__(self, nm, MappingProxyType(d))
        object.__setattr__(self, "units", MappingProxyType(dict(self.units)))

    @property
    def outputs(self) -> tuple[str, ...]:
        """The output names."""
        return tuple(self.H)

    def magnitude(self, output: str) -> np.ndarray:
        """``|H|`` of ``output``."""
        return np.abs(self.H[output])

    def document(self) -> dict:
        """A JSON-ready dict: ``f_Hz``, per output ``magnitude``, ``phase_deg``, ``coherence``, ``unit``."""
        return {"input": self.input, "source": self.source, "resolution_Hz": self.resolution_Hz,
                "segments": self.segments, "f_Hz": self.f_Hz.tolist(),
                "outputs": {k: {"unit": self.units[k], "magnitude": np.abs(h).tolist(),
                                "phase_deg": np.degrees(np.angle(h)).tolist(),
                                "coherence": self.coherence[k].tolist() if k in self.coherence else None}
                            for k, h in self.H.items()}}


@dataclass(frozen=True)
class Resonance:
    """A resonance read from a frequency response.

    Attributes
    ----------
    freq_Hz : the natural frequency of the fitted pole pair, ``|lambda| / 2 pi``, Hz (as
        :class:`vibctl.plant.linearize.Mode`'s ``freq_hz``).
    zeta : its damping ratio.
    peak_Hz : the frequency of the peak of ``|H|`` that placed the fit (parabola through the three
        bins around it), Hz.
    peak_output : the output whose peak it is.
    zeta_half_power : ``(f2 - f1) / (2 peak_Hz)`` from the half-power points of that peak (None where
        they are not both inside the usable bins).
    outputs : the outputs the fit used.
    bins : bins used, summed over the outputs.
    method : ``"common-denominator fit"``.
    """

    freq_Hz: float
    zeta: float
    peak_Hz: float
    peak_output: str
    zeta_half_power: float | None
    outputs: tuple
    bins: int
    method: str = "common-denominator fit"


def _default_outputs(input_name: str) -> tuple[str, ...]:
    stand = input_name.partition(".")[0]
    return tuple(f"{stand}.{s}" for s in DEFAULT_OUTPUTS)


def _band(band_Hz, nyq: float, what: str = "band_Hz"):
    if band_Hz is None:
        return 0.0, nyq
    try:
        lo, hi = (float(b) for b in band_Hz)
    except (TypeError, ValueError):
        raise ParameterError(f"{what}={band_Hz!r} must be (lo, hi) in Hz with 0 <= lo < hi <= {nyq:g} Hz") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi <= nyq):
        raise ParameterError(f"{what}=({lo:g}, {hi:g}) out of range; valid 0 <= lo < hi <= {nyq:g} Hz "
                             "(the Nyquist frequency)")
    return lo, hi


def excitation_lines_Hz(model: MillModel, nyquist_Hz: float | None = None) -> tuple[float, ...]:
    """The frequencies of the mill's own periodic excitation in steady rolling, Hz (sorted).

    Per stand with the term on (:mod:`vibctl.plant.model`): the spindle-tooth modulation of the
    rolling force ``kappa cos(w_r t) cos(z_a w_r t)``, lines at ``(z_a -+ 1) w_r / 2 pi`` (``w_r`` the
    roll's set speed); the back and front tension ripples at ``omega_TB / 2 pi``, ``omega_TF / 2 pi``;
    the motor-torque ripple at ``omega_m / 2 pi``.  A measured record's are the mill's own: the tooth
    count and roll speed give the spindle's, the drive's the motor's.

    Examples
    --------
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.presets import load_preset
    >>> [round(f, 2) for f in excitation_lines_Hz(build_model(load_preset("csp-f2-f4")))]
    [14.0, 17.8, 20.17, 76.0, 300.0]
    """
    lines = set()
    for s in model.mill.stands:
        w_r = model.nominal_schedule[model.schedule_index(f"{s.name}.omega_ref")] / s.gear_ratio
        if s.kappa:
            lines |= {float((s.z_a - 1) * w_r / (2 * np.pi)), float((s.z_a + 1) * w_r / (2 * np.pi))}
        if s.zeta_B:
            lines.add(float(s.omega_TB / (2 * np.pi)))
        if s.zeta_F:
            lines.add(float(s.omega_TF / (2 * np.pi)))
        if s.xi:
            lines.add(float(s.omega_m / (2 * np.pi)))
    return tuple(sorted(f for f in lines if f > 0 and (nyquist_Hz is None or f < nyquist_Hz)))


def remove_lines(t: np.ndarray, x: np.ndarray, lines_Hz) -> np.ndarray:
    """``x`` less its least-squares fit of a sine and a cosine at each frequency of ``lines_Hz`` (Hz) over the
    samples ``t`` (s): a periodic disturbance of known frequencies removed (its mean kept)."""
    lines = np.asarray(tuple(lines_Hz), float)
    if lines.size == 0:
        return x
    tc = t - t.mean()
    w = 2 * np.pi * lines
    M = np.column_stack([np.ones_like(tc), np.cos(np.outer(tc, w)), np.sin(np.outer(tc, w))])
    c, *_ = np.linalg.lstsq(M, x, rcond=None)
    return x - M[:, 1:] @ c[1:]


def measured_frf(record: Record, input: str = "F3.torque_trim", outputs=None, band_Hz=None,
                 nperseg: int | None = None, t_span=None, lines_Hz=(), overlap: float = OVERLAP) -> FRF:
    """The H1 frequency response with coherence from ``input`` to ``outputs`` of ``record``.

    Parameters
    ----------
    record : a :class:`~vibctl.records.io.Record` (measured, or from
        :func:`vibctl.records.simulated_record`).
    input : the injected channel (default ``F3.torque_trim``, N m).
    outputs : the measured channels (default the input's stand's ``S.shaft_torque`` and ``S.omega_M``).
    band_Hz : ``(lo, hi)``: keep the frequencies in the band (default all, 0 to Nyquist).
    nperseg : samples per Welch segment, at least 16 and at most half the span's samples
        (:data:`MIN_SEGMENTS` segments at the default overlap); default half the span's samples
        (5 segments with 75 % overlap; 1 s, a 1 Hz resolution, for 2 s at 1 kHz).  A lightly damped
        mode needs segments long against its decay time ``1 / (zeta w_n)`` (0.11 s for F3's): the
        response to the input before a segment leaks into it and lowers the coherence around the
        peak (a resolution of 2 Hz against F3's 2.8 Hz half-power bandwidth: 0.6-0.7 where 1 Hz gives
        0.8-0.9).  Each segment is zero-padded to ``4 nperseg`` for a finer grid; the resolution stays
        ``1 / (nperseg dt)``.
    overlap : the segments' overlap, a fraction in [0, 0.9] (default 0.75: Hann segments overlapping
        by three quarters average nearly as independent ones).
    t_span : ``(t0, t1)`` in s on the record's clock: the samples analysed (default all).
    lines_Hz : frequencies of a periodic disturbance (the mill's own excitation:
        :func:`excitation_lines_Hz`), Hz: a sine and a cosine at each are fitted to every channel
        over the span and removed before the spectra (:func:`remove_lines`), so that the
        disturbance's lines do not swamp the bins around them.  Each line removes two of the span's
        samples' degrees of freedom from the injection too: a bias of order ``2 / samples`` at
        the bins next to it.

    Returns
    -------
    FRF

    Raises
    ------
    ParameterError : a channel missing or with missing values in the span, an input without
        excitation (constant), a span or ``nperseg`` out of range, a bad band.
    """
    if not isinstance(record, Record):
        raise TypeError(f"record must be a vibctl.records.Record, got {type(record).__name__}")
    src = record.source or "the record"
    outputs = _default_outputs(input) if outputs is None else (outputs,) if isinstance(outputs, str) else tuple(outputs)
    if not outputs:
        raise ParameterError("outputs is empty; name at least one measured channel, e.g. F3.shaft_torque")
    for name in (input, *outputs):
        if name not in record.signals:
            raise ParameterError(f"{src}: no channel {name!r}; have {', '.join(record.names)}")
    t = record.t
    if t_span is None:
        sel = np.ones(t.size, bool)
    else:
        try:
            t0, t1 = (float(v) for v in t_span)
        except (TypeError, ValueError):
            raise ParameterError(f"t_span={t_span!r} must be (t0, t1) in s") from None
        if not t0 < t1:
            raise ParameterError(f"t_span=({t0:g}, {t1:g}) s must have t0 < t1 inside {t[0]:g} .. {t[-1]:g} s")
        sel = (t >= t0) & (t <= t1)
    n = int(sel.sum())
    if n < 3 * 16:
        raise ParameterError(f"{src}: {n} samples in the span; the frequency response needs at least 48 "
                             f"(3 segments of 16)")
    if isinstance(overlap, bool) or not isinstance(overlap, (int, float)) or not 0 <= overlap <= 0.9:
        raise ParameterError(f"overlap={overlap!r} out of range; valid [0, 0.9] (a fraction of a segment)")
    if nperseg is None:
        nperseg = n // 2
    n_max = int(min(n, (n / (1 + (MIN_SEGMENTS - 1) * (1 - overlap)))))
    if isinstance(nperseg, bool) or not isinstance(nperseg, (int, np.integer)) or not 16 <= nperseg <= n_max:
        raise ParameterError(f"nperseg={nperseg!r} out of range; valid integer [16, {n_max}] samples "
                             f"(at least {MIN_SEGMENTS} segments of {overlap:.0%} overlap in the span's {n})")
    nperseg = int(nperseg)
    noverlap = int(round(overlap * nperseg))
    u = np.asarray(record[input], float)[sel]
    ys = {k: np.asarray(record[k], float)[sel] for k in outputs}
    for k, v in {input: u, **ys}.items():
        if not np.all(np.isfinite(v)):
            raise ParameterError(f"{src}: channel {k} has {int(np.sum(~np.isfinite(v)))} missing values in the span; "
                                 "choose a span without them (t_span)")
    lines = tuple(float(f) for f in lines_Hz)
    if any(not (math.isfinite(f) and 0 < f < 0.5 / record.dt) for f in lines):
        raise ParameterError(f"lines_Hz={lines_Hz!r}: each line must be a frequency in (0, {0.5 / record.dt:g}) Hz")
    if lines:
        ts = record.t[sel]
        u = remove_lines(ts, u, lines)
        ys = {k: remove_lines(ts, v, lines) for k, v in ys.items()}
    if np.ptp(u) == 0:
        raise ParameterError(f"{src}: the input {input} is constant in the span: no excitation to read a frequency "
                             "response from (play an identification experiment: vibctl experiment)")
    fs = 1.0 / record.dt
    kw = dict(fs=fs, window="hann", nperseg=nperseg, noverlap=noverlap, nfft=NFFT_FACTOR * nperseg,
              detrend="constant")
    f, Puu = scipy.signal.welch(u, **kw)
    lo, hi = _band(band_Hz, fs / 2)
    keep = (f >= lo) & (f <= hi) & (f > 0) & (Puu > 0)  # not the mean, which each segment lost
    H, coh = {}, {}
    for k, y in ys.items():
        _, Puy = scipy.signal.csd(u, y, **kw)
        _, Pyy = scipy.signal.welch(y, **kw)
        H[k] = (Puy / np.where(Puu > 0, Puu, 1.0))[keep]
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.abs(Puy) ** 2 / (Puu * Pyy)
        coh[k] = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0)[keep]
    segs = 1 + (n - nperseg) // (nperseg - noverlap)
    units = {k: f"({signal_unit(k)})/({signal_unit(input)})" for k in outputs}
    return FRF(f_Hz=f[keep], H=H, coherence=coh, input=input, units=units, source=record.source,
               resolution_Hz=fs / nperseg, segments=int(segs))


def model_frf(model: MillModel, input: str = "F3.torque_trim", outputs=None, f_Hz=None, conditions: str = "field",
              dt: float = 1e-3, sensors=None, scenario="steady", plant_overrides=None) -> FRF:
    """The linearized model's frequency response at trim, as a record of a run would show it.

    The trim is the scenario's first sample (default steady rolling) with the stands' speed loops
    closed (the basic automation of a ``pi`` run, and of every controller built on it); the model is
    the continuous linearization (:func:`vibctl.plant.linearize.linearize`), its response
    ``C (j w - A)^-1 B + D`` times the zero-order hold of the command over the sample
    ``(1 - exp(-j w dt)) / (j w dt)`` and, for a reading the sensors delay (``S.omega_M``,
    ``S.motor_torque``, gap tensions and looper angles under field conditions: the sensor model's
    ``delay_steps``), ``exp(-j w delay_steps dt)``.  The strain gauge ``S.shaft_torque`` is
    undelayed.  Under field conditions the basic automation runs discretely on delayed readings; the
    continuous speed loop stands for it (its bandwidth is far below the torsional mode).

    Parameters
    ----------
    model : the model (:func:`vibctl.plant.model.build_model`).
    input : a model input (default ``F3.torque_trim``).
    outputs : model output names (default the input's stand's ``S.shaft_torque`` and ``S.omega_M``).
    f_Hz : frequencies, Hz (e.g. a measured :class:`FRF`'s ``f_Hz``; default 0.5 to 100 Hz by 0.5 Hz).
    conditions : ``"field"`` or ``"ideal"`` (the readings' delay).
    dt : the sample time of the command, s.
    sensors : as for :func:`vibctl.loop.simulate.simulate` (the delay), default the conditions'.
    scenario : the scenario whose first sample is the trim.
    plant_overrides : parameter changes ``NAME -> value`` (a plant the record came from, for
        comparison; the model itself is unchanged).

    Returns
    -------
    FRF
        ``coherence`` empty, ``source`` ``"model"``.
    """
    if plant_overrides:
        model = build_model(apply_overrides(model.mill, plant_overrides))
    if input not in model.input_names:
        raise ParameterError(f"input={input!r} unknown; valid: {', '.join(model.input_names)}")
    outputs = _default_outputs(input) if outputs is None else (outputs,) if isinstance(outputs, str) else tuple(outputs)
    for k in outputs:
        if k not in model.output_names:
            raise ParameterError(f"output {k!r} unknown; valid: {', '.join(model.output_names)}")
    f = np.arange(1, 201) * 0.5 if f_Hz is None else np.asarray(f_Hz, float).ravel()
    if not np.all(np.isfinite(f)) or np.any(f < 0):
        raise ParameterError("f_Hz must be finite frequencies >= 0 Hz")
    sm = sensor_model(conditions, sensors)
    sc = get_scenario(scenario)
    p = sc.initial_schedule(model)
    p[model.schedule_index("speed_loop")] = 1.0
    lin = linearize(model, trim(model, p))
    j = model.input_index(input)
    rows = [lin.output_names.index(k) for k in outputs]
    w = 2 * np.pi * f
    s = 1j * w
    n = lin.A.shape[0]
    G = np.empty((len(rows), f.size), complex)
    for i, sk in enumerate(s):
        x = np.linalg.solve(sk * np.eye(n) - lin.A, lin.B[:, j])
        G[:, i] = lin.C[rows] @ x + lin.D[rows, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        zoh = np.where(w > 0, (1 - np.exp(-s * dt)) / (s * dt), 1.0)
    delayed = set(measurement_names(model))
    H = {}
    for i, k in enumerate(outputs):
        d = sm.delay_steps * dt if k in delayed else 0.0
        H[k] = G[i] * zoh * np.exp(-s * d)
    units = {k: f"({signal_unit(k)})/({signal_unit(input)})" for k in outputs}
    return FRF(f_Hz=f, H=H, coherence={}, input=input, units=units, source="model")


def resonance(frf: FRF, outputs=None, band_Hz=(5.0, 60.0), min_coherence: float = 0.5,
              numerator_degree: int = 2) -> Resonance:
    """The torsional resonance in ``frf``: the frequency and damping of its lightly damped pole pair.

    1. The peak: per output, the most prominent local maximum of ``log |H|`` in ``band_Hz`` over the
       bins whose coherence is at least ``min_coherence`` (all bins of a model's response); the
       output with the most prominent one places the fit (from a torque trim: the shaft torque's
       resonance) and, unless ``outputs`` names several, is the one fitted.  Its frequency is refined by a parabola through the bins around it, and its
       half-power bandwidth gives ``zeta_half_power``.
    2. The fit: over the bins within ``+-PEAK_BAND`` of the peak, one denominator
       ``s^2 + a1 s + a0`` common to every output (the mode is one pole pair, whatever is measured)
       and a numerator ``b2 s^2 + b1 s + b0`` per output (the mode's zeros; of ``numerator_degree``,
       a higher one takes the slowly varying rest too: the speed loop, the readings' delay), fitted by weighted linear least squares
       on ``H D(s) - N(s)`` (Levy's form, re-weighted three times by the last ``1 / |D|``:
       Sanathanan-Koerner), each bin weighted by ``sqrt(coh / (1 - coh)) / |H|``, the inverse of
       the H1 estimate's standard deviation.  ``freq_Hz = sqrt(a0) / 2 pi``,
       ``zeta = a1 / (2 sqrt(a0))``.

    A speed's response to a torque (``(rad/s)/(N m)``: ``S.omega_M`` from ``S.torque_trim``) falls as
    ``1 / (J s)``; it enters as ``s H``, the acceleration's.  On the motor speed of a heavy motor the
    mode is a weak anti-resonance and resonance pair; the common denominator lets its high
    coherence sharpen the pole the shaft torque's peak places.

    Parameters
    ----------
    frf : a measured or a model :class:`FRF`.
    outputs : the outputs fitted with one denominator (default: the output with the most prominent
        peak alone).
    band_Hz : where to look for the peak, Hz.
    min_coherence : bins below it are left out, in [0, 1).
    numerator_degree : the numerators' degree, 2 to 4 (default 2: a second-order response per output;
        3 for the motor speed, whose weak pair sits on the speed loop's and the delay's phase).

    Returns
    -------
    Resonance

    Raises
    ------
    ParameterError : an unknown output, too few usable bins, no peak inside the band, a fit with no
        lightly damped pole pair.
    """
    peak_only = outputs is None
    outputs = frf.outputs if outputs is None else (outputs,) if isinstance(outputs, str) else tuple(outputs)
    for o in outputs:
        if o not in frf.H:
            raise ParameterError(f"output {o!r} not in the frequency response; have {', '.join(frf.outputs)}")
    if not outputs:
        raise ParameterError("outputs is empty")
    if isinstance(min_coherence, bool) or not isinstance(min_coherence, (int, float)) or not 0 <= min_coherence < 1:
        raise ParameterError(f"min_coherence={min_coherence!r} out of range; valid [0, 1)")
    if numerator_degree not in (2, 3, 4):
        raise ParameterError(f"numerator_degree={numerator_degree!r} out of range; valid 2, 3 or 4")
    f = frf.f_Hz
    lo, hi = _band(band_Hz, float(f.max()) if f.size else 0.0)
    data, best = {}, None
    for o in outputs:
        q = 1 if frf.units.get(o, "").startswith("(rad/s)/(N m)") else 0  # a speed per torque: s H
        h = frf.H[o] * (2j * np.pi * f) ** q
        coh = frf.coherence.get(o)
        good = np.isfinite(h) & (f > 0) & (np.abs(h) > 0)
        if coh is not None:
            good &= coh >= min_coherence
        data[o] = (h, coh, good)
        idx = np.flatnonzero(good & (f >= lo) & (f <= hi))
        if idx.size < 5:
            continue
        pk, props = scipy.signal.find_peaks(np.log(np.abs(h[idx])), prominence=0.0)
        if pk.size:
            j = int(np.argmax(props["prominences"]))
            if best is None or props["prominences"][j] > best[0]:
                best = (props["prominences"][j], o, idx[pk[j]])
    if best is None:
        raise ParameterError(f"no output of {', '.join(outputs)} has a peak of |H| inside {lo:g}-{hi:g} Hz over "
                             f"at least 5 bins with coherence >= {min_coherence:g}: no resonance read")
    _, peak_out, k = best
    h, _, good = data[peak_out]
    mag = np.abs(h)
    peak = _parabola_peak(f, mag, k)
    zeta_hp = _half_power(f, mag, k, good)
    window = np.abs(f - peak) <= PEAK_BAND * peak
    if peak_only:
        outputs = (peak_out,)
    nb = numerator_degree
    used = [(o, np.flatnonzero(window & data[o][2])) for o in outputs]
    used = [(o, i) for o, i in used if i.size >= nb + 2]
    n_bins = sum(i.size for _, i in used)
    if n_bins < 2 + len(used) * (nb + 1) + 3:
        raise ParameterError(f"{n_bins} usable bins within +-{PEAK_BAND:.0%} of the peak at {peak:.3g} Hz "
                             f"({peak_out}); too few for the fit")
    ncol = 2 + len(used) * (nb + 1)
    dens = {o: np.ones(i.size, complex) for o, i in used}
    a1 = a0 = float("nan")
    for _ in range(4):
        rows, rhs = [], []
        for j, (o, i) in enumerate(used):
            hh, coh, _ = data[o]
            hh = hh[i]
            s_ = 2j * np.pi * f[i]
            if coh is None:
                w = 1.0 / np.abs(hh)
            else:
                c = np.clip(coh[i], 0.0, 1 - 1e-9)
                w = np.sqrt(c / (1 - c)) / np.abs(hh)
            w = w / np.abs(dens[o])
            M = np.zeros((i.size, ncol), complex)
            M[:, 0], M[:, 1] = hh * s_, hh
            for d in range(nb + 1):
                M[:, 2 + j * (nb + 1) + d] = -s_ ** d
            rows.append(M * w[:, None])
            rhs.append(-hh * s_ ** 2 * w)
        M, r = np.vstack(rows), np.concatenate(rhs)
        scale = np.abs(M).max(axis=0)
        scale[scale == 0] = 1.0
        sol, *_ = np.linalg.lstsq(np.vstack([(M / scale).real, (M / scale).imag]), np.concatenate([r.real, r.imag]),
                                  rcond=None)
        sol = sol / scale
        a1, a0 = float(sol[0]), float(sol[1])
        dens = {o: (2j * np.pi * f[i]) ** 2 + a1 * 2j * np.pi * f[i] + a0 for o, i in used}
    if not (a0 > 0 and 0 < a1 < 2 * math.sqrt(a0)):
        raise ParameterError(f"the fit around {peak:.3g} Hz ({peak_out}) has no lightly damped pole pair "
                             f"(a1={a1:.3g}, a0={a0:.3g}): no resonance read")
    wn = math.sqrt(a0)
    return Resonance(freq_Hz=wn / (2 * math.pi), zeta=a1 / (2 * wn), peak_Hz=float(peak), peak_output=peak_out,
                     zeta_half_power=zeta_hp, outputs=tuple(o for o, _ in used), bins=int(n_bins))


def _parabola_peak(f: np.ndarray, mag: np.ndarray, k: int) -> float:
    """The vertex of the parabola through the bins ``k - 1, k, k + 1`` of ``|H|`` (uniform grid)."""
    a, b, c = mag[k - 1], mag[k], mag[k + 1]
    den = a - 2 * b + c
    off = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0
    return float(f[k] + off * (f[k + 1] - f[k]))


def _half_power(f: np.ndarray, mag: np.ndarray, k: int, good: np.ndarray) -> float | None:
    """``(f2 - f1) / (2 f_peak)`` from the half-power crossings around bin ``k`` (linear interpolation)."""
    level = mag[k] / math.sqrt(2)
    i = k
    while i > 0 and mag[i] > level:
        i -= 1
    j = k
    while j < f.size - 1 and mag[j] > level:
        j += 1
    if mag[i] > level or mag[j] > level or not good[i:j + 1].all():
        return None
    f1 = f[i] + (level - mag[i]) / (mag[i + 1] - mag[i]) * (f[i + 1] - f[i])
    f2 = f[j - 1] + (level - mag[j - 1]) / (mag[j] - mag[j - 1]) * (f[j] - f[j - 1])
    return float((f2 - f1) / (2 * f[k]))


def torsional_mode_of(model: MillModel, stand: str, scenario="steady"):
    """The linearized model's torsional mode of ``stand`` at the trim of :func:`model_frf` (speed loops closed):
    :func:`vibctl.plant.linearize.torsional_mode`."""
    p = get_scenario(scenario).initial_schedule(model)
    p[model.schedule_index("speed_loop")] = 1.0
    return torsional_mode(linearize(model, trim(model, p)), stand)
