"""Damping ratio from the half-power (-3 dB) bandwidth of a spectral peak.

:func:`half_power_damping` inverts the exact half-power relation of a receptance-type peak given a
PSD; :func:`half_power_damping_from_signal` takes it from the :func:`~vibctl.analysis.spectra.welch_psd`
of a randomly excited response record.  The peak's vertex is
:func:`~vibctl.analysis.spectra.parabolic_offset`'s.  Inputs are checked by
:mod:`vibctl.analysis.signal_checks`; the names are gathered in :mod:`vibctl.analysis.signals`.
"""

from __future__ import annotations

import numpy as np

from vibctl.analysis.signal_checks import as_band, as_fs, as_signal
from vibctl.analysis.spectra import parabolic_offset, welch_psd

__all__ = ["half_power_damping", "half_power_damping_from_signal"]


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
    f = as_signal(f_hz, "f_hz", 5)
    p = as_signal(psd, "psd", 5)
    if f.size != p.size:
        raise ValueError(f"psd must have the same length as f_hz ({f.size}), got {p.size}")
    if np.any(np.diff(f) <= 0) or f[0] < 0:
        raise ValueError("f_hz must be strictly increasing and >= 0 Hz")
    if np.any(p < 0) or not np.any(p > 0):
        raise ValueError("psd must be >= 0 with at least one positive value")
    k = int(np.argmax(p))
    if 0 < k < f.size - 1 and p[k - 1] > 0 and p[k + 1] > 0:
        off, logpk = parabolic_offset(*np.log(p[k - 1:k + 2]))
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
    fs = as_fs(fs)
    f, p = welch_psd(x, fs, nperseg)
    if f_band is None:
        sel = f > 0
    else:
        lo, hi = as_band(f_band, fs)
        sel = (f >= lo) & (f <= hi)
    if np.count_nonzero(sel) < 5:
        raise ValueError("f_band must contain at least 5 PSD bins; widen it or use a longer nperseg")
    return half_power_damping(f[sel], p[sel])
