"""Signal analysis for torsional-vibration measurements of rolling-mill drives.

Pure, vectorised functions built on :mod:`numpy` and :mod:`scipy.signal`:

* spectra and time-frequency maps: :func:`welch_psd`, :func:`spectrogram`,
  :func:`pseudo_wigner_ville`;
* filtering: :func:`trend`, :func:`oscillation_rms`, :func:`bandpass`;
* modal quantities: :func:`dominant_frequency`, the damping estimators
  :func:`log_decrement`, :func:`hilbert_damping`, :func:`half_power_damping`,
  :func:`half_power_damping_from_signal` and the front end
  :func:`estimate_damping`, and the modal fit :func:`matrix_pencil_modes` /
  :func:`free_decay_damping` for decays too short for an envelope;
* drive-train / strip figures: :func:`torque_amplification_factor`,
  :func:`chatter_mark_spacing`.

Units are SI throughout: time in s, frequency in Hz, sample rate ``fs`` in Hz,
speed in m/s, length in m. Power spectral densities are in ``x``-units**2/Hz.

Every function validates its input and raises :class:`ValueError` with a
one-line message that starts with the offending parameter name and states the
valid range.
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np
from scipy import optimize as _optimize
from scipy import signal as _sig

__all__ = [
    "DampingEstimate",
    "MIN_DECAY_CYCLES",
    "welch_psd",
    "spectrogram",
    "pseudo_wigner_ville",
    "trend",
    "oscillation_rms",
    "bandpass",
    "dominant_frequency",
    "log_decrement",
    "hilbert_damping",
    "half_power_damping",
    "half_power_damping_from_signal",
    "estimate_damping",
    "matrix_pencil_modes",
    "free_decay_damping",
    "torque_amplification_factor",
    "chatter_mark_spacing",
]

#: Fewest samples any signal may have.
_MIN_SAMPLES = 8

#: A free decay must show at least this many oscillation cycles (i.e.
#: ``2 * MIN_DECAY_CYCLES + 1`` alternating extrema) above the noise floor.
MIN_DECAY_CYCLES = 2.0

#: Noise floor = this factor times the RMS of the record's final 10 %.
_FLOOR_FACTOR = 3.0

#: Numerical floor relative to the largest extremum (noise-free records).
_REL_FLOOR = 1e-6

#: Order of the Butterworth band-pass used by the damping estimators.
_DAMPING_BAND_ORDER = 4


# --------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------
def _as_signal(x, name="x", min_len=_MIN_SAMPLES):
    """Return ``x`` as a finite 1-D float array with at least ``min_len`` samples."""
    try:
        a = np.asarray(x)
        if np.iscomplexobj(a):
            raise TypeError
        a = a.astype(float, copy=False)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D array of real numbers") from None
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D (got {a.ndim} dimensions)")
    if a.size == 0:
        raise ValueError(f"{name} must not be empty (need >= {min_len} samples)")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise ValueError(f"{name} must contain only finite values ({bad} NaN/inf found)")
    if a.size < min_len:
        raise ValueError(f"{name} is too short: {a.size} samples, need >= {min_len}")
    return a


def _real_scalar(value):
    """`value` as a float if it is a real scalar (Python/numpy number or 0-d array), else None."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, Real):
        return float(value)
    if isinstance(value, np.ndarray) and value.ndim == 0 and np.isrealobj(value) and value.dtype != bool:
        return float(value)
    return None


def _as_fs(fs):
    v = _real_scalar(fs)
    if v is None or not np.isfinite(v) or v <= 0:
        raise ValueError(f"fs must be a finite sample rate > 0 Hz, got {fs!r}")
    return v


def _as_positive(value, name, unit):
    v = _real_scalar(value)
    if v is None or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value!r}")
    return v


def _as_int(value, name, lo, hi=None):
    hi_txt = "inf" if hi is None else str(hi)
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi_txt}], got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi_txt}], got {value}")
    return value


def _as_band(band, fs, name="f_band"):
    """Validate ``(f_lo, f_hi)`` with ``0 < f_lo < f_hi < fs/2``."""
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (f_lo, f_hi) in Hz with 0 < f_lo < f_hi < fs/2") from None
    return _check_band(lo, hi, fs, name)


def _check_band(lo, hi, fs, name):
    nyq = 0.5 * fs
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi < nyq):
        raise ValueError(
            f"{name} must satisfy 0 < f_lo < f_hi < fs/2 = {nyq:g} Hz, got ({lo:g}, {hi:g})"
        )
    return lo, hi


# --------------------------------------------------------------------------
# filtering helpers
# --------------------------------------------------------------------------
def _zero_phase(sos, x, slowest_hz, fs):
    """Forward-backward SOS filter with odd padding sized to the filter's memory.

    The pad covers about three periods of the slowest corner frequency (the
    default of scipy is only a few samples, far too short for a low corner)
    but never more than ``len(x) - 1`` samples, so short records work too.
    """
    n = x.size
    default = 3 * (2 * sos.shape[0] + 1)
    padlen = max(default, int(np.ceil(3.0 * fs / slowest_hz)))
    padlen = min(padlen, n - 1)
    return _sig.sosfiltfilt(sos, x, padtype="odd", padlen=padlen)


def _band_sos(fs, f_lo, f_hi, order):
    return _sig.butter(order, [f_lo, f_hi], btype="bandpass", fs=fs, output="sos")


# --------------------------------------------------------------------------
# spectra
# --------------------------------------------------------------------------
def _default_nperseg(n, fs):
    """Segment of 2 s (0.5 Hz) for long records, 1 s (1 Hz) for shorter ones."""
    seg = int(np.clip(n // 4, round(fs), round(2.0 * fs)))
    seg = max(seg, min(n, 16))
    return min(seg, n)


def welch_psd(x, fs, nperseg=None):
    """One-sided Welch power spectral density of the mean-removed signal.

    Hann window, 50 % overlap, per-segment constant detrend, density scaling.

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8 samples, finite.
    fs : float
        Sample rate in Hz, > 0.
    nperseg : int, optional
        Segment length in samples, 8 <= nperseg <= n. Default: ``clip(n // 4,
        fs, 2 fs)`` capped at ``n``, i.e. 2 s segments (0.5 Hz resolution)
        when the record is at least 8 s long, 1 s segments (1 Hz) for
        records of 1-4 s and the whole record when it is shorter than 1 s.

    Returns
    -------
    f_hz : ndarray, shape (nperseg // 2 + 1,)
        Frequencies 0 ... fs/2 in Hz.
    psd : ndarray, same shape as `f_hz`
        PSD in x-units**2/Hz; ``sum(psd) * df`` is about the variance of `x`.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 8, 1 / fs)
    >>> f, p = welch_psd(np.sin(2 * np.pi * 50 * t), fs)
    >>> float(f[1] - f[0]), float(f[np.argmax(p)])
    (0.5, 50.0)
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    n = x.size
    if nperseg is None:
        nperseg = _default_nperseg(n, fs)
    else:
        nperseg = _as_int(nperseg, "nperseg", _MIN_SAMPLES, n)
    f, p = _sig.welch(x - x.mean(), fs=fs, window="hann", nperseg=nperseg,
                      noverlap=nperseg // 2, detrend="constant",
                      return_onesided=True, scaling="density")
    return f, p


def spectrogram(x, fs, window_s=0.25, overlap=0.9):
    """Power spectrogram (short-time PSD) with a Hann window.

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, finite, at least one window long.
    fs : float
        Sample rate in Hz, > 0.
    window_s : float, default 0.25
        Window length in s; ``round(window_s * fs)`` must lie in [8, n]
        samples. Frequency resolution is ``1 / window_s`` Hz.
    overlap : float, default 0.9
        Fraction of the window shared by consecutive segments, 0 <= overlap < 1.

    Returns
    -------
    t_s : ndarray, shape (n_t,)
        Segment centre times in s (time 0 is the first sample).
    f_hz : ndarray, shape (n_f,)
        Frequencies 0 ... fs/2 in Hz.
    S : ndarray, shape (n_t, n_f)
        PSD of each segment in x-units**2/Hz (rows are times).

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 2, 1 / fs)
    >>> ts, f, S = spectrogram(np.sin(2 * np.pi * 40 * t), fs, window_s=0.25)
    >>> S.shape == (ts.size, f.size), float(f[np.argmax(S.mean(axis=0))])
    (True, 40.0)
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    window_s = _as_positive(window_s, "window_s", "s")
    nperseg = int(round(window_s * fs))
    if not _MIN_SAMPLES <= nperseg <= x.size:
        raise ValueError(
            f"window_s must be in [{_MIN_SAMPLES / fs:g}, {x.size / fs:g}] s "
            f"(8 samples .. record length), got {window_s:g}"
        )
    ov = _real_scalar(overlap)
    if ov is None or not 0.0 <= ov < 1.0:
        raise ValueError(f"overlap must be a fraction in [0, 1), got {overlap!r}")
    noverlap = min(int(round(ov * nperseg)), nperseg - 1)
    f, t, S = _sig.spectrogram(x - x.mean(), fs=fs, window="hann", nperseg=nperseg,
                               noverlap=noverlap, detrend="constant",
                               scaling="density", mode="psd")
    return t, f, S.T


def _hann_taper(half):
    """Symmetric Hann taper on ``-half .. half`` with value 1 at the centre, > 0 at the ends."""
    k = np.arange(-half, half + 1)
    return 0.5 * (1.0 + np.cos(np.pi * k / (half + 1)))


def pseudo_wigner_ville(x, fs, n_freq=256, time_window_s=None, freq_window_s=None, decimate=1):
    """Smoothed pseudo Wigner-Ville distribution of the analytic signal.

    ``W[n, k] = (2/fs) * sum_p g[p] sum_m h[m] z[n+p+m] z*[n+p-m] exp(-2j pi k m / n_freq)``
    with ``z = hilbert(x - mean(x))``, a Hann lag window ``h`` (frequency
    smoothing) and an optional normalised Hann time window ``g``. Because
    the lag enters twice, bin ``k`` is at ``k * fs / (2 n_freq)`` Hz, so the
    ``n_freq`` bins span 0 ... fs/2 (the analytic signal has no negative
    frequencies, hence no aliasing). The scaling makes the frequency
    marginal ``sum_k W[n, k] * df`` equal the (time-smoothed) instantaneous
    power ``|z(t)|**2`` (``A**2`` for a sinusoid of amplitude A).

    Vectorised over time (blocks of samples, FFT along the lag axis); a
    2 s record at 1 kHz takes a few tens of milliseconds.

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    n_freq : int, default 256
        Number of frequency bins (FFT length over lags), 8 ... 65536.
        Bin width is ``fs / (2 n_freq)`` Hz.
    time_window_s : float, optional
        Length in s of the time-smoothing window (``2P+1`` samples with
        ``P = round(time_window_s * fs / 2)``, 1 <= P <= (n-1)//2). None: no
        time smoothing (pseudo WVD).
    freq_window_s : float, optional
        Length in s of the lag window (``2M+1`` samples, ``M =
        round(freq_window_s * fs / 2)``, 1 <= M <= (n_freq-1)//2). Longer
        means sharper in frequency and more cross-terms in time. Default:
        the longest allowed, ``M = (n_freq - 1) // 2``.
    decimate : int, default 1
        Keep every `decimate`-th time sample of the output, 1 <= decimate <= n.

    Returns
    -------
    t_s : ndarray, shape (n_t,)
        Times in s (``arange(0, n, decimate) / fs``).
    f_hz : ndarray, shape (n_freq,)
        Frequencies ``arange(n_freq) * fs / (2 n_freq)`` in Hz.
    W : ndarray, shape (n_t, n_freq)
        Real distribution in x-units**2/Hz (rows are times). It can be
        negative locally (interference terms).

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 1, 1 / fs)
    >>> ts, f, W = pseudo_wigner_ville(np.cos(2 * np.pi * 125 * t), fs, n_freq=128)
    >>> float(f[1] - f[0]), float(f[np.argmax(W[500])])
    (3.90625, 125.0)
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    n = x.size
    n_freq = _as_int(n_freq, "n_freq", 8, 65536)
    m_max = (n_freq - 1) // 2
    if freq_window_s is None:
        half_lag = m_max
    else:
        freq_window_s = _as_positive(freq_window_s, "freq_window_s", "s")
        half_lag = int(round(freq_window_s * fs / 2.0))
        if not 1 <= half_lag <= m_max:
            raise ValueError(
                f"freq_window_s must be in [{2 / fs:g}, {2 * m_max / fs:g}] s for "
                f"fs={fs:g} Hz and n_freq={n_freq}, got {freq_window_s:g}"
            )
    p_max = (n - 1) // 2
    if time_window_s is None:
        half_t = 0
    else:
        time_window_s = _as_positive(time_window_s, "time_window_s", "s")
        half_t = int(round(time_window_s * fs / 2.0))
        if not 1 <= half_t <= p_max:
            raise ValueError(
                f"time_window_s must be in [{2 / fs:g}, {2 * p_max / fs:g}] s for this "
                f"record, got {time_window_s:g}"
            )
    decimate = _as_int(decimate, "decimate", 1, n)

    z = _sig.hilbert(x - x.mean())
    pad = half_lag + half_t
    zp = np.pad(z, pad)
    lags = np.arange(-half_lag, half_lag + 1)
    h = _hann_taper(half_lag)
    cols = lags % n_freq                      # lag m -> FFT bin position (no overlap: 2M+1 <= n_freq)
    g = _hann_taper(half_t)
    g /= g.sum()

    n_out = np.arange(0, n, decimate)
    W = np.empty((n_out.size, n_freq))
    # Block size keeps the (rows x lags) kernel at about 2**20 complex values.
    block = max(1, int(2 ** 20 // ((lags.size) * decimate + 1)))
    buf = np.zeros((min(block, n_out.size), n_freq), dtype=complex)
    for b0 in range(0, n_out.size, block):
        nn = n_out[b0:b0 + block]
        if half_t == 0:
            idx = nn[:, None] + pad
            kern = zp[idx + lags] * np.conj(zp[idx - lags])
        else:
            rows = np.arange(nn[0] - half_t, nn[-1] + half_t + 1)
            idx = rows[:, None] + pad
            full = zp[idx + lags] * np.conj(zp[idx - lags])
            smooth = _sig.fftconvolve(full, g[:, None], mode="valid", axes=0)
            kern = smooth[nn - nn[0]]
        out = buf[: nn.size]
        out[:] = 0.0
        out[:, cols] = kern * h
        W[b0:b0 + nn.size] = np.fft.fft(out, axis=1).real
    W *= 2.0 / fs
    f_hz = np.arange(n_freq) * fs / (2.0 * n_freq)
    return n_out / fs, f_hz, W


# --------------------------------------------------------------------------
# filters
# --------------------------------------------------------------------------
def trend(x, fs, cutoff_hz=5.0):
    """Slow trend of a signal: zero-phase 2nd-order Butterworth low-pass.

    The filter runs forward and backward (``sosfiltfilt``), so the magnitude
    response is squared (-6 dB at `cutoff_hz`) and there is no phase lag.
    The least-squares line through the record is removed before filtering
    and added back (the filter passes lines unchanged), and the rest is
    padded by point reflection over about three cutoff periods, limited to
    the record length, so ramps stay exact even in records shorter than the
    filter's memory.

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    cutoff_hz : float, default 5.0
        Corner frequency in Hz, 0 < cutoff_hz < fs/2.

    Returns
    -------
    ndarray, shape (n,)
        The low-passed signal.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 2, 1 / fs)
    >>> ramp = 3.0 * t
    >>> y = trend(ramp + np.sin(2 * np.pi * 40 * t), fs)
    >>> bool(np.max(np.abs(y - ramp)[200:-200]) < 0.01)
    True
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    cutoff_hz = _as_positive(cutoff_hz, "cutoff_hz", "Hz")
    if cutoff_hz >= 0.5 * fs:
        raise ValueError(f"cutoff_hz must be in (0, fs/2) = (0, {0.5 * fs:g}) Hz, got {cutoff_hz:g}")
    sos = _sig.butter(2, cutoff_hz, btype="lowpass", fs=fs, output="sos")
    # The low-pass passes straight lines unchanged, so filter only the
    # deviation from the least-squares line: records shorter than the
    # filter's memory (a few / cutoff_hz) then keep their ramp exactly.
    k = np.arange(x.size, dtype=float)
    slope, offset = np.polyfit(k, x, 1)
    line = offset + slope * k
    return line + _zero_phase(sos, x - line, cutoff_hz, fs)


def oscillation_rms(x, fs, cutoff_hz=5.0):
    """RMS of the oscillating part ``x - trend(x, fs, cutoff_hz)``.

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    cutoff_hz : float, default 5.0
        Trend corner frequency in Hz, 0 < cutoff_hz < fs/2.

    Returns
    -------
    float
        RMS in x-units (``A / sqrt(2)`` for a sinusoid of amplitude A well
        above `cutoff_hz`).

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 2, 1 / fs)
    >>> r = oscillation_rms(10 + 2 * t + np.sin(2 * np.pi * 30 * t), fs)
    >>> bool(abs(r - 1 / np.sqrt(2)) < 0.01)
    True
    """
    x = _as_signal(x)
    resid = x - trend(x, fs, cutoff_hz)
    return float(np.sqrt(np.mean(resid * resid)))


def bandpass(x, fs, f_lo, f_hi, order=4):
    """Zero-phase Butterworth band-pass (second-order sections, forward-backward).

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_lo, f_hi : float
        Band edges in Hz, 0 < f_lo < f_hi < fs/2.
    order : int, default 4
        Butterworth order of the analogue prototype, 1 ... 12. The
        forward-backward pass doubles the attenuation in dB.

    Returns
    -------
    ndarray, shape (n,)
        The filtered signal.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 2, 1 / fs)
    >>> y = bandpass(np.sin(2 * np.pi * 2 * t) + np.sin(2 * np.pi * 50 * t), fs, 20, 80)
    >>> bool(abs(np.std(y[300:-300]) - 1 / np.sqrt(2)) < 0.01)
    True
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    try:
        lo, hi = float(f_lo), float(f_hi)
    except (TypeError, ValueError):
        raise ValueError("f_lo and f_hi must be numbers in Hz with 0 < f_lo < f_hi < fs/2") from None
    _check_band(lo, hi, fs, "f_lo/f_hi")
    order = _as_int(order, "order", 1, 12)
    return _zero_phase(_band_sos(fs, lo, hi, order), x, lo, fs)


# --------------------------------------------------------------------------
# frequency
# --------------------------------------------------------------------------
def _parabolic_offset(a, b, c):
    """Vertex offset (in bins, within [-0.5, 0.5]) and value of the parabola through (-1,a), (0,b), (1,c)."""
    den = a - 2.0 * b + c
    if den >= 0.0 or not np.isfinite(den):
        return 0.0, b
    p = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    return p, b - 0.25 * (a - c) * p


def dominant_frequency(x, fs, f_min=5.0, f_max=None):
    """Frequency of the largest Welch-PSD peak in a band, interpolated.

    The peak bin of :func:`welch_psd` inside ``[f_min, f_max]`` is refined by
    fitting a parabola through the log-PSD of the peak bin and its two
    neighbours (sub-bin accuracy, a few hundredths of a bin for a Hann window).

    Parameters
    ----------
    x : array_like, shape (n,)
        Real signal, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_min : float, default 5.0
        Lower band edge in Hz, 0 <= f_min < f_max.
    f_max : float, optional
        Upper band edge in Hz, f_min < f_max <= fs/2. Default fs/2.

    Returns
    -------
    float
        Frequency in Hz.

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(0, 4, 1 / fs)
    >>> round(dominant_frequency(np.sin(2 * np.pi * 17.3 * t), fs), 1)
    17.3
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    nyq = 0.5 * fs
    f_max = nyq if f_max is None else f_max
    try:
        lo, hi = float(f_min), float(f_max)
    except (TypeError, ValueError):
        raise ValueError("f_min/f_max must be numbers in Hz with 0 <= f_min < f_max <= fs/2") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi <= nyq):
        raise ValueError(
            f"f_min/f_max must satisfy 0 <= f_min < f_max <= fs/2 = {nyq:g} Hz, got ({lo:g}, {hi:g})"
        )
    f, p = welch_psd(x, fs)
    inband = np.flatnonzero((f >= lo) & (f <= hi))
    if inband.size == 0:
        raise ValueError(
            f"f_min/f_max: band ({lo:g}, {hi:g}) Hz contains no PSD bin (bin width {f[1] - f[0]:g} Hz)"
        )
    k = int(inband[np.argmax(p[inband])])
    if p[k] <= 0.0:
        raise ValueError("x has no power in the band f_min..f_max (constant signal?)")
    if 0 < k < f.size - 1 and p[k - 1] > 0.0 and p[k + 1] > 0.0:
        off, _ = _parabolic_offset(*np.log(p[k - 1:k + 2]))
    else:
        off = 0.0
    return float(f[k] + off * (f[1] - f[0]))


# --------------------------------------------------------------------------
# damping
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class DampingEstimate:
    """Result of :func:`estimate_damping`.

    Attributes
    ----------
    zeta : float
        Damping ratio (dimensionless, 0 < zeta < 1).
    freq_hz : float
        Undamped natural frequency of the mode in Hz.
    method : str
        ``"hilbert"`` or ``"log_decrement"``.
    """

    zeta: float
    freq_hz: float
    method: str

    @property
    def damped_freq_hz(self) -> float:
        """Damped (observed) frequency ``freq_hz * sqrt(1 - zeta**2)`` in Hz."""
        return self.freq_hz * float(np.sqrt(1.0 - self.zeta ** 2))


class _NoDecay(ValueError):
    """Raised when a record contains no usable free decay."""


def _damping_input(x, fs, f_band):
    """Validate and optionally band-pass.

    Returns ``(fs, x, y, filt, settle_s)``: the raw record, the filtered one,
    the filter function (None without `f_band`) and the filter's settling
    time (three time constants of its slowest pole, 0 without `f_band`).
    """
    fs = _as_fs(fs)
    x = _as_signal(x)
    if f_band is None:
        return fs, x, x, None, 0.0
    lo, hi = _as_band(f_band, fs)
    sos = _band_sos(fs, lo, hi, _DAMPING_BAND_ORDER)
    _, poles, _ = _sig.sos2zpk(sos)
    slowest = float(np.min(-np.log(np.abs(poles)))) * fs     # 1/s
    settle_s = 3.0 / slowest

    def filt(v):
        return _zero_phase(sos, v, lo, fs)

    y = filt(x)
    if np.max(np.abs(y)) <= 1e-12 * np.max(np.abs(x)):
        y = np.zeros_like(y)                 # nothing in band but rounding noise
    return fs, x, y, filt, settle_s


def _refined_extrema(y, idx, half_period):
    """Least-squares parabola refinement of the extrema of `y` at sample indices `idx`.

    Each extremum is fitted over +-1/8 of the period (`half_period` in
    samples; at least 3 samples), which averages the noise on a flat crest
    instead of picking its largest sample (that would inflate small peaks).
    All crests of a damped sinusoid share one shape, so the common model
    error cancels in amplitude ratios. Returns (fractional positions in
    samples, |amplitudes|).
    """
    n = y.size
    h = max(1, int(round(half_period / 4.0)))
    offs = np.arange(-h, h + 1)
    inner = (idx - h >= 0) & (idx + h <= n - 1)
    pos = idx.astype(float)
    amp = np.abs(y[idx])
    i = idx[inner]
    if i.size:
        sgn = np.sign(y[i])[:, None]
        win = y[i[:, None] + offs] * sgn                          # crests made positive
        V = np.column_stack([offs ** 2, offs, np.ones_like(offs)]).astype(float)
        qa, qb, qc = np.linalg.lstsq(V, win.T, rcond=None)[0]
        ok = qa < 0.0
        p = np.zeros_like(qa)
        p[ok] = np.clip(-qb[ok] / (2.0 * qa[ok]), -h, h)
        pos[inner] = i + p
        amp[inner] = np.where(ok, qa * p ** 2 + qb * p + qc, amp[inner])
    return pos, amp


def _half_period_samples(y, idx):
    """Amplitude**2-weighted median spacing of alternating extrema, in samples."""
    gaps = np.diff(idx).astype(float)
    w = np.minimum(np.abs(y[idx[:-1]]), np.abs(y[idx[1:]])) ** 2
    order = np.argsort(gaps)
    cw = np.cumsum(w[order])
    return float(gaps[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _alternating_extrema(y, floor, distance):
    """Maxima and minima with prominence > floor, alternating in sign (runs keep the largest)."""
    i_max, _ = _sig.find_peaks(y, prominence=floor, distance=distance)
    i_min, _ = _sig.find_peaks(-y, prominence=floor, distance=distance)
    idx = np.concatenate([i_max, i_min])
    sgn = np.concatenate([np.ones(i_max.size), -np.ones(i_min.size)])
    order = np.argsort(idx)
    idx, sgn = idx[order], sgn[order]
    if idx.size == 0:
        return idx, sgn
    run = np.concatenate([[0], np.cumsum(sgn[1:] != sgn[:-1])])
    mag = np.abs(y[idx])
    best = np.lexsort((-mag, run))           # per run, largest magnitude first
    first = np.concatenate([[True], run[best][1:] != run[best][:-1]])
    keep = np.sort(best[first])
    return idx[keep], sgn[keep]


def _decay_extrema(y, fs):
    """Alternating extrema of a free decay, from the largest one down to the noise floor.

    Returns ``(idx, t_s, amp, sign, floor)``. The noise floor is
    ``_FLOOR_FACTOR`` times the RMS of the last 10 % of the record (at least
    ``_REL_FLOOR`` of the largest extremum). Extrema must have a prominence
    above the floor; runs of same-sign extrema keep the largest one.
    """
    n = y.size
    tail = y[-max(n // 10, _MIN_SAMPLES):]
    peak = float(np.max(np.abs(y)))
    if peak == 0.0:
        raise _NoDecay("x is identically zero: no free decay")
    floor = max(_FLOOR_FACTOR * float(np.std(tail)), _REL_FLOOR * peak)
    need = int(2 * MIN_DECAY_CYCLES) + 1
    idx, sgn = _alternating_extrema(y, floor, None)
    if idx.size < need:
        raise _NoDecay(
            f"x: no free decay found (fewer than {MIN_DECAY_CYCLES:g} cycles above the noise floor)"
        )
    # Second pass: same-sign extrema at least 0.6 periods apart, which
    # removes noise wiggles on flat crests (they would count as half cycles).
    # The half period is the amplitude-weighted median spacing, i.e. that of
    # the strong part of the decay (not of a weak filter-ringing tail).
    half = _half_period_samples(y, idx)
    idx, sgn = _alternating_extrema(y, floor, max(1.0, 1.2 * half))
    if idx.size < need:
        raise _NoDecay(
            f"x: no free decay found (fewer than {MIN_DECAY_CYCLES:g} cycles above the noise floor)"
        )
    t_pos, amp = _refined_extrema(y, idx, _half_period_samples(y, idx))
    start = int(np.argmax(amp))
    below = np.flatnonzero(amp[start:] <= floor)
    stop = start + (int(below[0]) if below.size else amp.size - start)
    sl = slice(start, stop)
    idx, t_pos, amp, sgn = idx[sl], t_pos[sl], amp[sl], sgn[sl]
    if idx.size < need:
        raise _NoDecay(
            f"x: no free decay found (fewer than {MIN_DECAY_CYCLES:g} cycles above the noise floor)"
        )
    return idx, t_pos / fs, amp, sgn, floor


def _wls_line(t, v, w):
    """Weighted least-squares line ``v ~ c + s t``; returns (s, c, weighted R^2)."""
    sw = np.sqrt(w)
    A = np.column_stack([np.ones_like(t), t]) * sw[:, None]
    coef, *_ = np.linalg.lstsq(A, v * sw, rcond=None)
    resid = (v - coef[0] - coef[1] * t) * sw
    vm = np.sum(w * v) / np.sum(w)
    ss_tot = float(np.sum(w * (v - vm) ** 2))
    r2 = 1.0 - float(np.sum(resid ** 2)) / ss_tot if ss_tot > 0 else 0.0
    return float(coef[1]), float(coef[0]), r2


def _zeta_from(sigma, omega_d):
    if not (np.isfinite(sigma) and np.isfinite(omega_d)) or sigma <= 0.0 or omega_d <= 0.0:
        raise _NoDecay("x: the oscillation does not decay (fitted decay rate <= 0)")
    wn = float(np.hypot(sigma, omega_d))
    return sigma / wn, wn / (2.0 * np.pi)


def _decrement_line(t, amp, sgn):
    """Fit log|peak| vs half-cycle index; returns (sigma 1/s, damped period s)."""
    k = np.arange(amp.size, dtype=float)     # half-cycle index
    # log|peak| = c_sign - (delta/2) k ; separate intercepts for maxima and
    # minima absorb a small offset. Weighted least squares with weights
    # (fitted amplitude)**2 ~ inverse variance of log(amp) under additive
    # noise: first an unweighted fit, then reweighted from its prediction
    # (not from the noisy amplitudes themselves, which would bias the slope).
    design = np.column_stack([k, sgn > 0, sgn < 0]).astype(float)
    log_amp = np.log(amp)
    w = np.ones_like(k)
    for _ in range(3):
        sw = np.sqrt(w)[:, None]
        coef, *_ = np.linalg.lstsq(design * sw, log_amp * sw[:, 0], rcond=None)
        pred = design @ coef
        w = np.exp(2.0 * (pred - pred.max()))
    delta = -2.0 * float(coef[0])             # per full cycle
    half_period, _, _ = _wls_line(k, t, w)
    if delta <= 0.0 or half_period <= 0.0:
        raise _NoDecay("x: the oscillation does not decay (log decrement <= 0)")
    t_d = 2.0 * half_period
    return delta / t_d, t_d


def _log_decrement_fit(y, fs, settle_s=0.0):
    """Log decrement from alternating extrema; returns (zeta, f_n_hz).

    With a band-pass (`settle_s` > 0, three time constants of the filter's
    slowest pole) extrema within `settle_s` after the largest one are
    skipped, and decays that are not clearly slower than the filter's own
    ringing are rejected (the decrement would be the filter's).
    """
    idx, t, amp, sgn, _ = _decay_extrema(y, fs)
    sigma, t_d = _decrement_line(t, amp, sgn)
    if settle_s > 0.0:
        ring = 3.0 / settle_s
        keep = t >= t[0] + settle_s
        if sigma > 0.7 * ring or np.count_nonzero(keep) < int(2 * MIN_DECAY_CYCLES) + 1:
            raise _NoDecay(
                f"x: decay too fast for the band-pass (its ringing decays at {ring:.3g} 1/s, "
                f"settling {settle_s:.3g} s): use f_band=None, a lower f_lo, or hilbert_damping"
            )
        sigma, t_d = _decrement_line(t[keep], amp[keep], sgn[keep])
        if sigma > 0.7 * ring:
            raise _NoDecay(
                f"x: decay rate {sigma:.3g} 1/s is comparable with the band-pass ringing "
                f"({ring:.3g} 1/s): use f_band=None, a lower f_lo, or hilbert_damping"
            )
    return _zeta_from(sigma, 2.0 * np.pi / t_d)


def log_decrement(x, fs, f_band=None):
    """Damping ratio of a free decay from the logarithmic decrement of its peaks.

    The alternating maxima and minima from the largest one down to the
    noise floor (3x the RMS of the last 10 % of the record) are used, each
    located by a least-squares parabola over +-1/8 period. ``log|peak|`` is
    fitted by weighted least squares against the half-cycle index (common
    slope, separate intercepts for maxima and minima, weights = fitted
    amplitude**2, i.e. inverse variance under additive noise); the
    decrement per cycle is ``delta = sigma * T_d`` and
    ``zeta = delta / sqrt(4 pi**2 + delta**2)``.

    Parameters
    ----------
    x : array_like, shape (n,)
        Free-decay record (oscillation about zero unless `f_band` is given),
        n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_band : (float, float), optional
        Band-pass the record first (4th-order Butterworth, zero phase), in
        Hz, 0 < f_lo < f_hi < fs/2. The filter rings itself, at a decay rate
        set by `f_lo` (about 10 1/s for f_lo = 5 Hz); peaks within three of
        its time constants after the largest one are skipped, and a decay
        faster than 0.7x the ringing rate is refused (for f_lo = 5 Hz and a
        17 Hz mode: zeta >~ 0.07). :func:`hilbert_damping` models the filter
        and has no such limit.

    Returns
    -------
    float
        Damping ratio zeta.

    Raises
    ------
    ValueError
        Bad input, no decay of at least ``MIN_DECAY_CYCLES`` cycles above the
        noise floor, or (with `f_band`) a decay as fast as the filter ringing.

    Examples
    --------
    >>> import numpy as np
    >>> fs, fn, zeta = 1000.0, 17.3, 0.05
    >>> t = np.arange(0, 2, 1 / fs)
    >>> wn = 2 * np.pi * fn
    >>> x = np.exp(-zeta * wn * t) * np.cos(wn * np.sqrt(1 - zeta**2) * t)
    >>> round(log_decrement(x, fs), 4)
    0.05
    """
    fs, _, y, _, settle_s = _damping_input(x, fs, f_band)
    return float(_log_decrement_fit(y, fs, settle_s)[0])


def _hilbert_fit(x, y, fs, filt, idx, t_ext, n_iter=200):
    """Hilbert envelope / phase fit with end-effect correction.

    `x` is the raw record, `y = filt(x)` (or `x` when `filt` is None), `idx`
    and `t_ext` the decay extrema of `y` from :func:`_decay_extrema`.
    Returns ``(zeta, f_n_hz, r2, rel_resid)``: weighted R**2 of the final
    log-envelope line and the relative energy of the model residual in the
    fitted window.
    """
    n = y.size
    t_d = 2.0 * _half_period_samples(y, idx) / fs           # damped period estimate
    guard = max(1, int(round(0.25 * t_d * fs)))           # exclude the record edges
    i0 = max(int(idx[0]), guard)
    i1 = min(int(idx[-1]), n - 1 - guard)
    if i1 - i0 < int(MIN_DECAY_CYCLES * t_d * fs) // 2:
        raise _NoDecay("x: decay too short for an envelope fit")
    seg = slice(i0, i1 + 1)
    tau_all = (np.arange(n) - i0) / fs
    tau = tau_all[seg]
    post = tau_all >= 0.0
    f = filt if filt is not None else (lambda v: v)
    settled = float(np.mean(x[-max(n // 10, _MIN_SAMPLES):]))
    # Data from the window start on (minus the settled value, so the cut at
    # i0 adds no offset step), through the same filter as the model below.
    y_post = f(np.where(post, x - settled, 0.0))
    energy = float(np.sum(y_post[seg] ** 2))
    if not energy > 0.0:
        raise _NoDecay("x: no oscillation in the fitted window")
    # After a band-pass the cut at i0 leaves filtered offset/drift steps.
    slow = [f(post.astype(float)), f(np.where(post, tau_all, 0.0))] if filt is not None else []

    def line_fit(zs, weight):
        env = np.abs(zs)
        ok = env > 0
        w = weight[ok] / weight[ok].max()
        s, _, r2 = _wls_line(tau[ok], np.log(env[ok]), w)
        wd, _, _ = _wls_line(tau[ok], np.unwrap(np.angle(zs[ok])), w)
        return -s, wd, r2

    def update(sigma, omega_d):
        """One correction step: (sigma, omega_d) -> refitted (sigma, omega_d, r2, rel)."""
        # Free-decay model from i0 on; its basis goes through the same
        # filter as the data, so filter transients are part of the model.
        decay = np.where(post, np.exp(-sigma * np.where(post, tau_all, 0.0)), 0.0)
        fc = f(decay * np.cos(omega_d * tau_all))
        fsn = f(decay * np.sin(omega_d * tau_all))
        basis = np.column_stack([fc, fsn] + slow)
        coef, *_ = np.linalg.lstsq(basis[seg], y_post[seg], rcond=None)
        a, b = coef[0], coef[1]
        # Analytic signal without the end effects of a one-sided transient:
        # ideal model phasor + Hilbert of the residual.
        resid = y_post - basis @ coef
        rel = float(np.sum(resid[seg] ** 2)) / energy
        ideal = (a - 1j * b) * np.exp((-sigma + 1j * omega_d) * tau)
        zc = ideal + _sig.hilbert(resid)[seg]
        # weights |model|**2 ~ inverse variance of log|z| under additive
        # noise (model-based, so noise peaks do not pull the fit)
        s_new, w_new, r2 = line_fit(zc, np.abs(ideal) ** 2)
        return s_new, w_new, r2, rel

    def iterate(sigma, omega_d):
        """Fixed point of `update`; plain steps, then a Newton-type solve if slow."""
        scale = float(np.hypot(sigma, omega_d))
        tol = 1e-8 * scale
        for k in range(n_iter):
            if not (sigma > 0 and omega_d > 0):
                return sigma, omega_d, 0.0, np.inf
            s_new, w_new, r2, rel = update(sigma, omega_d)
            step = abs(s_new - sigma) + abs(w_new - omega_d)
            sigma, omega_d = s_new, w_new
            if step < tol:
                return sigma, omega_d, r2, rel
            if k == 5:
                # slow linear convergence (heavy damping after a band-pass):
                # solve update(p) - p = 0 directly, then verify below
                def residual(v):
                    s_, w_ = v * scale
                    if not (s_ > 0 and w_ > 0):
                        return np.array([1.0, 1.0])
                    return (np.array(update(s_, w_)[:2]) - (s_, w_)) / scale

                sol = _optimize.root(residual, np.array([sigma, omega_d]) / scale,
                                     method="hybr", options={"xtol": 1e-10})
                if sol.success and np.all(sol.x > 0):
                    sigma, omega_d = sol.x * scale
        return sigma, omega_d, 0.0, np.inf                  # not converged

    # Starting points: decrement and spacing of the extrema of the analysed
    # signal and, after a band-pass, of the raw record (the filter's own
    # ringing can dominate the extrema of a heavily damped mode).
    starts = []
    for sig_in in ([y, x - settled] if filt is not None else [y]):
        try:
            z0, f0 = _log_decrement_fit(sig_in, fs)
        except (_NoDecay, np.linalg.LinAlgError):
            continue
        starts.append((z0 * 2.0 * np.pi * f0, 2.0 * np.pi * f0 * np.sqrt(1.0 - z0 ** 2)))
    if not starts:
        raise _NoDecay("x: no free decay found for the envelope fit")
    best = None
    for s0, w0 in starts:
        res = iterate(s0, w0)
        if np.isfinite(res[3]) and (best is None or res[3] < best[3]):
            best = res
    if best is None:
        raise _NoDecay("x: the envelope fit did not converge to a decaying oscillation")
    sigma, omega_d, r2, rel = best
    zeta, fn = _zeta_from(sigma, omega_d)
    return zeta, fn, r2, rel


def hilbert_damping(x, fs, f_band=None):
    """Damping ratio and natural frequency from the Hilbert envelope of a free decay.

    The analytic signal ``z`` of the (optionally band-passed) record is
    fitted between the largest extremum and the last extremum above the
    noise floor (3x the RMS of the last 10 % of the record), keeping a
    quarter period away from the record ends:
    ``log|z| = c - sigma t`` and ``unwrap(angle z) = phi + omega_d t``
    (weighted least squares, weights = model envelope**2, the inverse
    variance of ``log|z|`` under additive noise). Then
    ``zeta = sigma / sqrt(sigma**2 + omega_d**2)``.

    A one-sided decay is not narrow-band, so the plain ``hilbert(y)``
    envelope is biased: a slowly decaying ``1/t`` error from the spectrum
    near 0 Hz and, after a band-pass, the filter's own ringing. For
    zeta >~ 0.2 this dominates after about one cycle. The fit is therefore
    iterated to a fixed point: the fitted decay (from the window start on,
    passed through the same filter as the data, plus filtered offset/drift
    terms when band-passing) is subtracted, and the envelope and phase are
    re-fitted on ``ideal model phasor + hilbert(residual)``. It starts from
    the peak decrement of the analysed signal (and of the raw record when
    band-passing) and keeps the converged solution with the smaller model
    residual. Without `f_band` the record must oscillate about a constant
    level (taken as the mean of its last 10 %).

    Parameters
    ----------
    x : array_like, shape (n,)
        Free-decay record, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_band : (float, float), optional
        Band-pass first (4th-order Butterworth, zero phase), in Hz,
        0 < f_lo < f_hi < fs/2.

    Returns
    -------
    zeta : float
        Damping ratio.
    f_hz : float
        Undamped natural frequency ``sqrt(sigma**2 + omega_d**2) / (2 pi)`` in Hz.

    Raises
    ------
    ValueError
        Bad input, or no decay of at least ``MIN_DECAY_CYCLES`` cycles above
        the noise floor.

    Examples
    --------
    >>> import numpy as np
    >>> fs, fn, zeta = 1000.0, 17.3, 0.3
    >>> t = np.arange(0, 2, 1 / fs)
    >>> wn = 2 * np.pi * fn
    >>> x = np.exp(-zeta * wn * t) * np.sin(wn * np.sqrt(1 - zeta**2) * t)
    >>> z, f = hilbert_damping(x, fs)
    >>> round(z, 3), round(f, 2)
    (0.3, 17.3)
    """
    fs, x, y, filt, settle_s = _damping_input(x, fs, f_band)
    idx, t_ext, _, _, _ = _decay_extrema(y, fs)
    zeta, fn, _, _ = _hilbert_fit(x, y, fs, filt, idx, t_ext)
    return float(zeta), float(fn)


def half_power_damping(f_hz, psd):
    """Damping ratio from the half-power (-3 dB) bandwidth of the dominant PSD peak.

    For a receptance-type peak ``|H|**2 = 1 / ((wn**2 - w**2)**2 + (2 zeta wn w)**2)``
    (displacement or angle response to force/torque, or the spectrum of a
    free decay) the half-power frequencies f1 < f2 satisfy exactly
    ``(f2**2 - f1**2) / (f2**2 + f1**2) = tan(2 asin(zeta))``, which is
    inverted here; for small zeta it reduces to ``zeta = (f2 - f1) / (2 f_n)``.
    When the lower point does not exist (zeta > ~0.38, the peak is less than
    3 dB above the low-frequency plateau) the upper point and the peak
    frequency f_r are used, ``f2**2 / f_r**2 - 1 = tan(2 asin(zeta))``.
    The peak is located by parabolic interpolation of log-PSD, crossings by
    linear interpolation of log-PSD. Resolution matters: the bandwidth
    ``2 zeta f_n`` should span several bins.

    Parameters
    ----------
    f_hz : array_like, shape (m,)
        Strictly increasing frequencies in Hz, m >= 5, finite, >= 0.
    psd : array_like, shape (m,)
        Power spectral density (any units), finite, >= 0, not all zero.

    Returns
    -------
    float
        Damping ratio zeta.

    Raises
    ------
    ValueError
        Bad input, or no -3 dB point on either side of the peak.

    Examples
    --------
    >>> import numpy as np
    >>> f = np.linspace(0.1, 60, 6000)
    >>> fn, zeta = 17.3, 0.05
    >>> h2 = 1 / ((fn**2 - f**2) ** 2 + (2 * zeta * fn * f) ** 2)
    >>> round(half_power_damping(f, h2), 4)
    0.05
    """
    f = _as_signal(f_hz, "f_hz", 5)
    p = _as_signal(psd, "psd", 5)
    if f.size != p.size:
        raise ValueError(f"psd must have the same length as f_hz ({f.size}), got {p.size}")
    if np.any(np.diff(f) <= 0) or f[0] < 0:
        raise ValueError("f_hz must be strictly increasing and >= 0 Hz")
    if np.any(p < 0) or not np.any(p > 0):
        raise ValueError("psd must be >= 0 with at least one positive value")
    k = int(np.argmax(p))
    if 0 < k < f.size - 1 and p[k - 1] > 0 and p[k + 1] > 0:
        off, logpk = _parabolic_offset(*np.log(p[k - 1:k + 2]))
        # non-uniform grids: scale the offset by the spacing on that side
        f_pk = f[k] + off * (f[k + 1] - f[k] if off > 0 else f[k] - f[k - 1])
        p_pk = float(np.exp(logpk))
    else:
        f_pk, p_pk = float(f[k]), float(p[k])
    half = 0.5 * p_pk

    def crossing(step):
        """Half-power crossing on one flank (`step` +1: above the peak, -1: below)."""
        rng = np.arange(k + step, f.size if step > 0 else -1, step)
        below = np.flatnonzero(p[rng] < half)
        if below.size == 0:
            return None
        j = int(rng[below[0]])
        i = j - step                                   # last bin still above half power
        li, lj = np.log(p[i]), np.log(max(p[j], 1e-300))
        frac = (np.log(half) - li) / (lj - li)
        return f[i] + frac * (f[j] - f[i])

    f2 = crossing(+1)
    f1 = crossing(-1)
    if f1 is not None and f2 is not None:
        q = (f2 ** 2 - f1 ** 2) / (f2 ** 2 + f1 ** 2)
    elif f2 is not None:
        q = f2 ** 2 / f_pk ** 2 - 1.0
    elif f1 is not None:
        q = 1.0 - f1 ** 2 / f_pk ** 2
    else:
        raise ValueError(
            f"psd: no -3 dB point on either side of the peak at {f_pk:g} Hz; widen the frequency range"
        )
    if not q > 0:
        raise ValueError(f"psd: degenerate peak at {f_pk:g} Hz (zero half-power bandwidth)")
    return float(np.sin(0.5 * np.arctan(q)))


def half_power_damping_from_signal(x, fs, f_band=None, nperseg=None):
    """Half-power damping of the dominant mode of a (randomly excited) response record.

    Computes :func:`welch_psd` and applies :func:`half_power_damping` to the
    part of the spectrum inside `f_band`. Welch smearing broadens the peak
    by roughly the window's noise bandwidth (1.5 bins for Hann), so the
    half-power bandwidth ``2 zeta f_n`` should cover >~ 5 bins.

    Parameters
    ----------
    x : array_like, shape (n,)
        Response record (displacement/angle/torque-like), n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_band : (float, float), optional
        Frequency range in Hz to search, 0 < f_lo < f_hi < fs/2. Default: the
        whole spectrum except the 0 Hz bin.
    nperseg : int, optional
        Welch segment length (see :func:`welch_psd`).

    Returns
    -------
    float
        Damping ratio zeta.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import signal
    >>> fs, fn, zeta = 1000.0, 17.3, 0.3
    >>> wn = 2 * np.pi * fn
    >>> num, den, _ = signal.cont2discrete(([wn**2], [1, 2 * zeta * wn, wn**2]), 1 / fs)
    >>> u = np.random.default_rng(0).standard_normal(400_000)
    >>> y = signal.lfilter(num.ravel(), den, u)
    >>> z = half_power_damping_from_signal(y, fs, (5, 60), nperseg=2048)
    >>> bool(abs(z / zeta - 1) < 0.15)
    True
    """
    fs = _as_fs(fs)
    f, p = welch_psd(x, fs, nperseg)
    if f_band is None:
        sel = f > 0
    else:
        lo, hi = _as_band(f_band, fs)
        sel = (f >= lo) & (f <= hi)
    if np.count_nonzero(sel) < 5:
        raise ValueError("f_band must contain at least 5 PSD bins; widen it or use a longer nperseg")
    return half_power_damping(f[sel], p[sel])


def estimate_damping(x, fs, f_band=(5.0, 60.0)):
    """Robust damping estimate of the dominant mode in a free-decay record.

    Band-passes the record to `f_band`, finds the decay (largest extremum
    down to the noise floor), and returns the end-effect-corrected Hilbert
    fit (:func:`hilbert_damping`) when it is credible: log-envelope line
    with weighted R**2 >= 0.9, model residual <= 10 % of the signal energy
    in the fitted window, damped frequency inside `f_band`. Otherwise it
    falls back to the log decrement (:func:`log_decrement`, which refuses
    decays as fast as the band-pass's own ringing). The record should be
    dominated by one mode in `f_band`; narrow the band to isolate a mode. Returns ``None`` instead of a NaN when there is
    no decay: fewer than ``MIN_DECAY_CYCLES`` cycles above the noise floor
    (for example a stationary oscillation or pure noise) or a non-positive
    decay rate.

    Parameters
    ----------
    x : array_like, shape (n,)
        Record containing a free decay, n >= 8, finite.
    fs : float
        Sample rate in Hz, > 0.
    f_band : (float, float) or None, default (5, 60)
        Band-pass in Hz, 0 < f_lo < f_hi < fs/2. None: use the raw record.

    Returns
    -------
    DampingEstimate or None
        ``DampingEstimate(zeta, freq_hz, method)`` with the undamped natural
        frequency in Hz, or None when no decay is present.

    Examples
    --------
    >>> import numpy as np
    >>> fs, fn, zeta = 1000.0, 17.3, 0.1
    >>> t = np.arange(0, 2, 1 / fs)
    >>> wn = 2 * np.pi * fn
    >>> est = estimate_damping(np.exp(-zeta * wn * t) * np.cos(wn * np.sqrt(1 - zeta**2) * t), fs)
    >>> est.method, round(est.zeta, 3), round(est.freq_hz, 2)
    ('hilbert', 0.1, 17.3)
    >>> estimate_damping(np.sin(2 * np.pi * fn * t), fs) is None
    True
    """
    fs, x, y, filt, settle_s = _damping_input(x, fs, f_band)
    try:
        idx, t_ext, _, _, _ = _decay_extrema(y, fs)
    except _NoDecay:
        return None
    try:
        zeta, fn, r2, rel = _hilbert_fit(x, y, fs, filt, idx, t_ext)
        in_band = f_band is None or f_band[0] <= fn * np.sqrt(1.0 - zeta ** 2) <= f_band[1]
        if r2 >= 0.9 and rel <= 0.1 and in_band and 0.0 < zeta < 1.0:
            return DampingEstimate(float(zeta), float(fn), "hilbert")
    except (_NoDecay, np.linalg.LinAlgError):
        pass
    try:
        zeta, fn = _log_decrement_fit(y, fs, settle_s)
    except (_NoDecay, np.linalg.LinAlgError):
        return None
    return DampingEstimate(float(zeta), float(fn), "log_decrement")


# --------------------------------------------------------------------------
# drive-train and strip figures
# --------------------------------------------------------------------------
def matrix_pencil_modes(x, fs, tol=1e-5, max_order=40):
    """Modes of a sum of damped exponentials by Hua & Sarkar's matrix pencil.

    Parameters
    ----------
    x : array_like
        Record that is (close to) a sum of damped sinusoids, e.g. a free decay.
    fs : float
        Sample rate in Hz.
    tol : float
        Singular values below ``tol`` times the largest are treated as noise.
    max_order : int
        Largest model order kept.

    Returns
    -------
    freq_hz, zeta, energy : ndarray
        Undamped natural frequency (Hz), damping ratio and the share of the
        record's energy of each identified exponential (conjugate pairs appear
        twice, with half the share each).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(300) / 1000.0
    >>> wn, z = 2 * np.pi * 20.0, 0.6
    >>> x = np.exp(-z * wn * t) * np.cos(wn * np.sqrt(1 - z**2) * t)
    >>> f, zeta, e = matrix_pencil_modes(x, 1000.0)
    >>> k = np.argmax(e)
    >>> round(float(f[k]), 2), round(float(zeta[k]), 3)
    (20.0, 0.6)
    """
    y = _as_signal(x, min_len=12)
    fs = _as_fs(fs)
    n = y.size
    L = n // 3
    Y = np.lib.stride_tricks.sliding_window_view(y, L + 1)
    _, sv, Vh = np.linalg.svd(Y, full_matrices=False)
    M = int(min(max_order, np.sum(sv > tol * sv[0])))
    if M < 1:
        raise ValueError("x has no identifiable exponential (all singular values below tol)")
    V = Vh[:M].conj().T
    z = np.linalg.eigvals(np.linalg.pinv(V[:-1]) @ V[1:])
    # drop roots whose powers over the record under- or overflow (numerically absent modes)
    z = z[(np.abs(z) > 1e-12) & (n * np.log(np.maximum(np.abs(z), 1e-300)) < 600.0)]
    if z.size == 0:
        raise ValueError("x has no identifiable exponential (every root grows beyond range)")
    k = np.arange(n)
    basis = z[None, :] ** k[:, None]
    a = np.linalg.lstsq(basis, y.astype(complex), rcond=None)[0]
    s_ = np.log(z) * fs
    energy = np.sum(np.abs(a[None, :] * basis) ** 2, axis=0)
    wn = np.abs(s_)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(wn > 0, -s_.real / wn, 1.0)
    return wn / (2 * np.pi), zeta, energy / energy.sum()


def free_decay_damping(x, fs, f_band=(5.0, 60.0), min_energy=0.02):
    """Damping of the dominant oscillatory mode of a free decay, by a modal fit.

    Works where an envelope fit cannot: a well-damped response (zeta > 0.3) that
    dies within a cycle or two.  The fit is made on the time derivative of ``x``
    (a step response's derivative is the impulse response, a sum of damped
    exponentials without the step's offset), decimated by 2.

    Parameters
    ----------
    x : array_like
        Free response after an impact (e.g. shaft torque after a load step).
    fs : float
        Sample rate in Hz.
    f_band : (float, float)
        Band of the modes considered, Hz.
    min_energy : float
        Modes with a smaller energy share are ignored.

    Returns
    -------
    DampingEstimate or None
        The mode with the largest energy in the band (``method="matrix-pencil"``),
        or ``None`` if none is found.
    """
    y = _as_signal(x, min_len=24)
    fs = _as_fs(fs)
    lo, hi = _as_band(f_band, fs)
    d = np.diff(y) * fs
    f, z, e = matrix_pencil_modes(d[::2], fs / 2.0)
    keep = (f >= lo) & (f <= hi) & (z > -1.0) & (z < 0.999) & (e >= min_energy)
    if not keep.any():
        return None
    k = np.flatnonzero(keep)[np.argmax(e[keep])]
    return DampingEstimate(zeta=float(z[k]), freq_hz=float(f[k]), method="matrix-pencil")


def torque_amplification_factor(shaft_torque, steady_torque):
    """Torque amplification factor ``TAF = max|T(t)| / |T_steady|``.

    Parameters
    ----------
    shaft_torque : array_like
        Shaft torque time history in N*m (any shape, non-empty, finite).
    steady_torque : float
        Steady-state (rolling) torque in N*m, finite and non-zero.

    Returns
    -------
    float
        TAF (dimensionless, >= 0).

    Examples
    --------
    >>> torque_amplification_factor([100.0, 180.0, -60.0, 120.0], 100.0)
    1.8
    """
    t = np.asarray(shaft_torque, dtype=float)
    if t.size == 0:
        raise ValueError("shaft_torque must not be empty")
    if not np.all(np.isfinite(t)):
        raise ValueError("shaft_torque must contain only finite values")
    steady = _real_scalar(steady_torque)
    if steady is None or not np.isfinite(steady):
        raise ValueError(f"steady_torque must be a finite non-zero number in N*m, got {steady_torque!r}")
    if steady == 0:
        raise ValueError("steady_torque must be non-zero (|T_steady| > 0 N*m), got 0")
    return float(np.max(np.abs(t)) / abs(steady))


def chatter_mark_spacing(strip_speed_m_s, freq_hz):
    """Spacing of chatter marks on the strip, ``v / f`` in m (broadcasts).

    Parameters
    ----------
    strip_speed_m_s : float or array_like
        Strip speed in m/s, finite, > 0.
    freq_hz : float or array_like
        Chatter (vibration) frequency in Hz, finite, > 0.

    Returns
    -------
    float or ndarray
        Mark spacing in m; a float when both inputs are scalars.

    Examples
    --------
    >>> round(chatter_mark_spacing(2.5, 51.0), 4)
    0.049
    >>> chatter_mark_spacing([2.0, 4.0], 100.0)
    array([0.02, 0.04])
    """
    v = np.asarray(strip_speed_m_s, dtype=float)
    f = np.asarray(freq_hz, dtype=float)
    if v.size == 0 or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError("strip_speed_m_s must be finite and > 0 m/s")
    if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise ValueError("freq_hz must be finite and > 0 Hz")
    try:
        out = v / f
    except ValueError:
        raise ValueError(
            f"strip_speed_m_s and freq_hz must broadcast, got shapes {v.shape} and {f.shape}"
        ) from None
    return float(out) if out.ndim == 0 else out
