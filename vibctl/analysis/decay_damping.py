"""Damping ratio of a free decay in the time domain: the log decrement of its peaks, the Hilbert
envelope fit, and the front end that picks the credible one.

The record is band-passed (optionally, :func:`vibctl.analysis.signal_filters.band_sos` through
:func:`~vibctl.analysis.signal_filters.zero_phase`); the decay is the run of alternating extrema from
the largest one down to the noise floor (3x the RMS of the record's last 10 %), each refined by a
least-squares parabola.  :func:`log_decrement` fits the peaks' logarithm, :func:`hilbert_damping`
the analytic signal's envelope and phase with the end-effect correction, :func:`estimate_damping`
returns the Hilbert fit when it is credible and the log decrement otherwise, as a
:class:`DampingEstimate` (which :func:`vibctl.analysis.matrix_pencil.free_decay_damping` returns
too).  A record without a decay of :data:`MIN_DECAY_CYCLES` cycles is refused (``None`` from the
front end).  Inputs are checked by :mod:`vibctl.analysis.signal_checks`; the names are gathered in
:mod:`vibctl.analysis.signals`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize as _optimize
from scipy import signal as _sig

from vibctl.analysis.signal_checks import MIN_SAMPLES, as_band, as_fs, as_signal
from vibctl.analysis.signal_filters import band_sos, zero_phase

__all__ = ["DampingEstimate", "MIN_DECAY_CYCLES", "log_decrement", "hilbert_damping", "estimate_damping"]

#: A free decay must show at least this many oscillation cycles (i.e.
#: ``2 * MIN_DECAY_CYCLES + 1`` alternating extrema) above the noise floor.
MIN_DECAY_CYCLES = 2.0

#: Noise floor = this factor times the RMS of the record's final 10 %.
_FLOOR_FACTOR = 3.0

#: Numerical floor relative to the largest extremum (noise-free records).
_REL_FLOOR = 1e-6

#: Order of the Butterworth band-pass used by the damping estimators.
_DAMPING_BAND_ORDER = 4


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
    fs = as_fs(fs)
    x = as_signal(x)
    if f_band is None:
        return fs, x, x, None, 0.0
    lo, hi = as_band(f_band, fs)
    sos = band_sos(fs, lo, hi, _DAMPING_BAND_ORDER)
    _, poles, _ = _sig.sos2zpk(sos)
    slowest = float(np.min(-np.log(np.abs(poles)))) * fs     # 1/s
    settle_s = 3.0 / slowest

    def filt(v):
        return zero_phase(sos, v, lo, fs)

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
    tail = y[-max(n // 10, MIN_SAMPLES):]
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
    settled = float(np.mean(x[-max(n // 10, MIN_SAMPLES):]))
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
