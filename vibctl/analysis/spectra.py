"""Spectra and time-frequency maps of a record, and the frequency of its largest peak.

:func:`welch_psd` (one-sided Welch PSD), :func:`spectrogram` (short-time PSD) and
:func:`pseudo_wigner_ville` (smoothed pseudo Wigner-Ville distribution of the analytic signal);
:func:`dominant_frequency` reads the largest Welch peak in a band with the log-parabola vertex of
:func:`parabolic_offset`, which :mod:`vibctl.analysis.half_power` uses for its peak too.
Densities are in ``x``-units**2/Hz.  Inputs are checked by :mod:`vibctl.analysis.signal_checks`; the
names are gathered in :mod:`vibctl.analysis.signals`.
"""

from __future__ import annotations

import numpy as np
from scipy import signal as _sig

from vibctl.analysis.signal_checks import MIN_SAMPLES, as_fs, as_int, as_positive, as_signal, real_scalar

__all__ = ["welch_psd", "spectrogram", "pseudo_wigner_ville", "dominant_frequency", "parabolic_offset"]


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
    fs = as_fs(fs)
    x = as_signal(x)
    n = x.size
    if nperseg is None:
        nperseg = _default_nperseg(n, fs)
    else:
        nperseg = as_int(nperseg, "nperseg", MIN_SAMPLES, n)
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
    fs = as_fs(fs)
    x = as_signal(x)
    window_s = as_positive(window_s, "window_s", "s")
    nperseg = int(round(window_s * fs))
    if not MIN_SAMPLES <= nperseg <= x.size:
        raise ValueError(
            f"window_s must be in [{MIN_SAMPLES / fs:g}, {x.size / fs:g}] s "
            f"(8 samples .. record length), got {window_s:g}"
        )
    ov = real_scalar(overlap)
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
    fs = as_fs(fs)
    x = as_signal(x)
    n = x.size
    n_freq = as_int(n_freq, "n_freq", 8, 65536)
    m_max = (n_freq - 1) // 2
    if freq_window_s is None:
        half_lag = m_max
    else:
        freq_window_s = as_positive(freq_window_s, "freq_window_s", "s")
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
        time_window_s = as_positive(time_window_s, "time_window_s", "s")
        half_t = int(round(time_window_s * fs / 2.0))
        if not 1 <= half_t <= p_max:
            raise ValueError(
                f"time_window_s must be in [{2 / fs:g}, {2 * p_max / fs:g}] s for this "
                f"record, got {time_window_s:g}"
            )
    decimate = as_int(decimate, "decimate", 1, n)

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


def parabolic_offset(a, b, c):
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
    fs = as_fs(fs)
    x = as_signal(x)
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
        off, _ = parabolic_offset(*np.log(p[k - 1:k + 2]))
    else:
        off = 0.0
    return float(f[k] + off * (f[1] - f[0]))
