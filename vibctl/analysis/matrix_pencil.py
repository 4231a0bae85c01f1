"""Modes of a short record as a sum of damped exponentials (Hua & Sarkar's matrix pencil), and the
damping of a free decay too short for an envelope from them.

:func:`matrix_pencil_modes` gives every identified exponential's frequency, damping ratio and
energy share; :func:`free_decay_damping` fits the time derivative of a free response and returns
the dominant in-band mode as a :class:`~vibctl.analysis.decay_damping.DampingEstimate`
(``method="matrix-pencil"``).  Inputs are checked by :mod:`vibctl.analysis.signal_checks`; the names
are gathered in :mod:`vibctl.analysis.signals`.
"""

from __future__ import annotations

import numpy as np

from vibctl.analysis.decay_damping import DampingEstimate
from vibctl.analysis.signal_checks import as_band, as_fs, as_signal

__all__ = ["matrix_pencil_modes", "free_decay_damping"]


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
    y = as_signal(x, min_len=12)
    fs = as_fs(fs)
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
    y = as_signal(x, min_len=24)
    fs = as_fs(fs)
    lo, hi = as_band(f_band, fs)
    d = np.diff(y) * fs
    f, z, e = matrix_pencil_modes(d[::2], fs / 2.0)
    keep = (f >= lo) & (f <= hi) & (z > -1.0) & (z < 0.999) & (e >= min_energy)
    if not keep.any():
        return None
    k = np.flatnonzero(keep)[np.argmax(e[keep])]
    return DampingEstimate(zeta=float(z[k]), freq_hz=float(f[k]), method="matrix-pencil")
