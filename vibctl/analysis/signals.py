"""Signal analysis for torsional-vibration measurements of rolling-mill drives.

Pure, vectorised functions built on :mod:`numpy` and :mod:`scipy.signal`, one module per kind;
this module gathers their public names (``from vibctl.analysis import signals`` then
``signals.welch_psd``), so a caller need not know which module holds a function:

* spectra and time-frequency maps, :mod:`vibctl.analysis.spectra`: :func:`welch_psd`,
  :func:`spectrogram`, :func:`pseudo_wigner_ville`, and the peak frequency
  :func:`dominant_frequency`;
* filtering, :mod:`vibctl.analysis.signal_filters`: :func:`trend`, :func:`oscillation_rms`,
  :func:`bandpass`;
* damping of a free decay in the time domain, :mod:`vibctl.analysis.decay_damping`:
  :func:`log_decrement`, :func:`hilbert_damping` and the front end :func:`estimate_damping`
  (a :class:`DampingEstimate`; a decay needs :data:`MIN_DECAY_CYCLES` cycles);
* damping from a spectral peak, :mod:`vibctl.analysis.half_power`: :func:`half_power_damping`,
  :func:`half_power_damping_from_signal`;
* the modal fit for decays too short for an envelope, :mod:`vibctl.analysis.matrix_pencil`:
  :func:`matrix_pencil_modes`, :func:`free_decay_damping`;
* drive-train / strip figures, :mod:`vibctl.analysis.drive_figures`:
  :func:`torque_amplification_factor`, :func:`chatter_mark_spacing`.

The input checks they share are :mod:`vibctl.analysis.signal_checks`.

Units are SI throughout: time in s, frequency in Hz, sample rate ``fs`` in Hz,
speed in m/s, length in m. Power spectral densities are in ``x``-units**2/Hz.

Every function validates its input and raises :class:`ValueError` with a
one-line message that starts with the offending parameter name and states the
valid range.
"""

from __future__ import annotations

from vibctl.analysis.decay_damping import (MIN_DECAY_CYCLES, DampingEstimate, estimate_damping, hilbert_damping,
                                           log_decrement)
from vibctl.analysis.drive_figures import chatter_mark_spacing, torque_amplification_factor
from vibctl.analysis.half_power import half_power_damping, half_power_damping_from_signal
from vibctl.analysis.matrix_pencil import free_decay_damping, matrix_pencil_modes
from vibctl.analysis.signal_filters import bandpass, oscillation_rms, trend
from vibctl.analysis.spectra import dominant_frequency, pseudo_wigner_ville, spectrogram, welch_psd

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
