"""Two figures of a drive train and its strip: the torque amplification factor of a shaft-torque
history, and the spacing of chatter marks on the strip.

Plain arithmetic with the input checks of the other signal functions (one-line
:class:`ValueError`); the names are gathered in :mod:`vibctl.analysis.signals`.
"""

from __future__ import annotations

import numpy as np

from vibctl.analysis.signal_checks import real_scalar

__all__ = ["torque_amplification_factor", "chatter_mark_spacing"]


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
    steady = real_scalar(steady_torque)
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
