"""Input checks shared by the signal-analysis functions (:mod:`vibctl.analysis.signals`).

The functions of :mod:`~vibctl.analysis.spectra`, :mod:`~vibctl.analysis.signal_filters`,
:mod:`~vibctl.analysis.decay_damping`, :mod:`~vibctl.analysis.half_power`,
:mod:`~vibctl.analysis.matrix_pencil` and :mod:`~vibctl.analysis.drive_figures` check their
arguments with these before any work: a record becomes a finite 1-D float array of at least
:data:`MIN_SAMPLES` samples, a sample rate a finite ``fs > 0`` in Hz, a band a pair
``0 < f_lo < f_hi < fs/2`` in Hz.  Bad input raises :class:`ValueError` with one line that starts
with the offending parameter's name and states its valid range.
"""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np

__all__ = ["MIN_SAMPLES", "as_signal", "real_scalar", "as_fs", "as_positive", "as_int", "as_band", "check_band"]

#: Fewest samples any signal may have.
MIN_SAMPLES = 8


def as_signal(x, name="x", min_len=MIN_SAMPLES):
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


def real_scalar(value):
    """`value` as a float if it is a real scalar (Python/numpy number or 0-d array), else None."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, Real):
        return float(value)
    if isinstance(value, np.ndarray) and value.ndim == 0 and np.isrealobj(value) and value.dtype != bool:
        return float(value)
    return None


def as_fs(fs):
    """The sample rate ``fs`` as a float, finite and > 0 Hz."""
    v = real_scalar(fs)
    if v is None or not np.isfinite(v) or v <= 0:
        raise ValueError(f"fs must be a finite sample rate > 0 Hz, got {fs!r}")
    return v


def as_positive(value, name, unit):
    """``value`` as a float, finite and > 0 (in ``unit``, named ``name`` in the message)."""
    v = real_scalar(value)
    if v is None or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value!r}")
    return v


def as_int(value, name, lo, hi=None):
    """``value`` as an int in ``[lo, hi]`` (``hi`` None: no upper bound); bool is refused."""
    hi_txt = "inf" if hi is None else str(hi)
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi_txt}], got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi_txt}], got {value}")
    return value


def as_band(band, fs, name="f_band"):
    """Validate ``(f_lo, f_hi)`` with ``0 < f_lo < f_hi < fs/2``."""
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (f_lo, f_hi) in Hz with 0 < f_lo < f_hi < fs/2") from None
    return check_band(lo, hi, fs, name)


def check_band(lo, hi, fs, name):
    """The band edges ``(lo, hi)`` in Hz if ``0 < lo < hi < fs/2``."""
    nyq = 0.5 * fs
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi < nyq):
        raise ValueError(
            f"{name} must satisfy 0 < f_lo < f_hi < fs/2 = {nyq:g} Hz, got ({lo:g}, {hi:g})"
        )
    return lo, hi
