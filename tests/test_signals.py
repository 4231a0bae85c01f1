"""Tests for vibctl.analysis.signals.

Every numerical assertion compares against an answer obtained independently
of the code under test (closed-form results, scipy simulations of a linear
second-order system, or signal parameters chosen by construction), with the
tolerance justified next to it.
"""

import dataclasses
import time

import numpy as np
import pytest
from scipy import signal

from vibctl.analysis import decay_damping
from vibctl.analysis import signals as S

FS = 1000.0          # Hz, sample rate used throughout
FN = 17.3            # Hz, natural frequency of the test mode
ZETAS = [0.02, 0.05, 0.1, 0.3, 0.5]


# --------------------------------------------------------------------------
# reference second-order system  x'' + 2 zeta wn x' + wn^2 x = wn^2 u
# --------------------------------------------------------------------------
def _t(duration=2.0):
    return np.arange(0.0, duration, 1.0 / FS)


def free_decay(zeta, kind, duration=2.0, fn=FN):
    """Exact free response simulated by scipy: impulse response or x(0)=1, v(0)=0."""
    t = _t(duration)
    wn = 2 * np.pi * fn
    if kind == "impulse":
        _, y = signal.impulse(signal.lti([wn**2], [1, 2 * zeta * wn, wn**2]), T=t)
        return y / np.max(np.abs(y))
    a = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    ss = signal.StateSpace(a, np.zeros((2, 1)), np.array([[1.0, 0.0]]), 0.0)
    _, y, _ = signal.lsim(ss, U=np.zeros_like(t), T=t, X0=[1.0, 0.0])
    return y


def test_reference_simulation_matches_closed_form():
    # Guards the reference itself: scipy's simulation vs the textbook solution
    # x = e^{-zeta wn t}(cos wd t + zeta wn / wd sin wd t); both are exact, so
    # only rounding (~1e-14) separates them.
    t = _t()
    for zeta in (0.02, 0.5):
        wn = 2 * np.pi * FN
        wd = wn * np.sqrt(1 - zeta**2)
        ref = np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))
        assert np.max(np.abs(free_decay(zeta, "initial") - ref)) < 1e-10


def zeta_tol(zeta):
    # Brief: 10 % relative, or 0.01 absolute for small zeta (whichever is larger).
    return max(0.1 * zeta, 0.01) if zeta < 0.1 else 0.1 * zeta


# --------------------------------------------------------------------------
# welch_psd
# --------------------------------------------------------------------------
def test_welch_sine_power_and_peak():
    t = _t(8.0)
    amp = 2.0
    f, p = S.welch_psd(amp * np.sin(2 * np.pi * 50.0 * t) + 7.0, FS)
    df = f[1] - f[0]
    # 8 s record -> 2 s segments -> 0.5 Hz resolution by design of the default.
    assert df == pytest.approx(0.5)
    # 50 Hz lies on a bin, so the maximum is exactly there.
    assert f[np.argmax(p)] == pytest.approx(50.0)
    # Parseval: integral of the PSD = mean square of the mean-removed sine,
    # A^2/2. 50 Hz is an integer number of cycles per segment, so the Hann
    # window loses nothing; 1 % covers leakage into the DC bin.
    assert np.sum(p) * df == pytest.approx(amp**2 / 2, rel=0.01)
    # The offset of 7 was removed: no DC peak.
    assert p[0] < 1e-6 * p.max()


def test_welch_white_noise_level():
    sigma = 0.3
    x = np.random.default_rng(1).normal(0.0, sigma, int(60 * FS))
    f, p = S.welch_psd(x, FS)
    # One-sided density of white noise is 2 sigma^2 / fs. Averaged over ~59
    # segments and ~1000 bins the estimate scatters by ~0.5 %; 3 % is > 5 sigma.
    assert np.mean(p[1:-1]) == pytest.approx(2 * sigma**2 / FS, rel=0.03)


def test_welch_short_record_resolution():
    f, _ = S.welch_psd(np.random.default_rng(0).standard_normal(2000), FS)
    assert f[1] - f[0] == pytest.approx(1.0)        # 2 s record -> 1 s segments
    f, _ = S.welch_psd(np.random.default_rng(0).standard_normal(2000), FS, nperseg=500)
    assert f[1] - f[0] == pytest.approx(2.0)        # fs / nperseg


# --------------------------------------------------------------------------
# spectrogram
# --------------------------------------------------------------------------
def test_spectrogram_tracks_frequency_step():
    t = _t(2.0)
    x = np.where(t < 1.0, np.sin(2 * np.pi * 32 * t), np.sin(2 * np.pi * 80 * t))
    ts, f, sxx = S.spectrogram(x, FS, window_s=0.25, overlap=0.9)
    assert sxx.shape == (ts.size, f.size)
    assert f[1] - f[0] == pytest.approx(4.0)           # 1 / window_s
    ridge = f[np.argmax(sxx, axis=1)]
    # Segments entirely before/after the switch (centre more than half a
    # window away) must peak at the tone: both tones sit on 4 Hz bins.
    assert np.all(ridge[ts < 1.0 - 0.125] == 32.0)
    assert np.all(ridge[ts > 1.0 + 0.125] == 80.0)
    # Per-segment Parseval for unit sine: 1/2 (whole periods in each window
    # -> no leakage loss; 2 % covers the DC bin share).
    before = ts < 0.8
    assert np.mean(np.sum(sxx[before], axis=1) * (f[1] - f[0])) == pytest.approx(0.5, rel=0.02)


# --------------------------------------------------------------------------
# pseudo Wigner-Ville
# --------------------------------------------------------------------------
def _chirp():
    t = _t(2.0)
    f0, rate = 50.0, 100.0             # instantaneous frequency 50 + 100 t Hz
    return t, np.cos(2 * np.pi * (f0 * t + 0.5 * rate * t**2)), f0 + rate * t


@pytest.mark.parametrize("kw", [{}, {"time_window_s": 0.05, "freq_window_s": 0.2}])
def test_wvd_chirp_ridge_follows_instantaneous_frequency(kw):
    _, x, inst_f = _chirp()
    ts, f, w = S.pseudo_wigner_ville(x, FS, n_freq=256, **kw)
    df = f[1] - f[0]
    assert df == pytest.approx(FS / (2 * 256))       # lag factor 2: bins span 0..fs/2
    ridge = f[np.argmax(w, axis=1)]
    # For a linear chirp the WVD is concentrated on the instantaneous
    # frequency exactly, so the arg-max bin is within one bin of it. Edges
    # (0.1 s) are excluded: there the analytic signal has end effects.
    inner = (ts > 0.1) & (ts < 1.9)
    assert np.max(np.abs(ridge[inner] - inst_f[inner])) <= df


def test_wvd_tone_ridge_and_marginal():
    t = _t(2.0)
    amp, f_tone = 1.5, 123.4
    ts, f, w = S.pseudo_wigner_ville(amp * np.cos(2 * np.pi * f_tone * t + 0.3), FS, decimate=10)
    df = f[1] - f[0]
    inner = (ts > 0.2) & (ts < 1.8)
    ridge = f[np.argmax(w[inner], axis=1)]
    assert np.all(np.abs(ridge - f_tone) <= df / 2)      # nearest bin to the tone
    # Frequency marginal = |analytic signal|^2 = A^2 (scaling in the docstring).
    # 1 % covers the lag-window leakage beyond 0..fs/2 and Hilbert edge ripple.
    marginal = np.sum(w[inner], axis=1) * df
    np.testing.assert_allclose(marginal, amp**2, rtol=0.01)


def test_wvd_decimate_and_axes_consistent():
    _, x, _ = _chirp()
    ts1, f1, w1 = S.pseudo_wigner_ville(x, FS, n_freq=128, time_window_s=0.03)
    ts4, f4, w4 = S.pseudo_wigner_ville(x, FS, n_freq=128, time_window_s=0.03, decimate=4)
    # decimation only drops output rows; the kept ones are identical up to
    # FFT rounding (different block sizes)
    np.testing.assert_allclose(ts4, ts1[::4])
    np.testing.assert_allclose(w4, w1[::4], atol=1e-9 * np.abs(w1).max())
    assert f1[0] == 0.0 and f1[-1] == pytest.approx(FS / 2 - FS / 256)
    np.testing.assert_array_equal(f1, f4)


def test_wvd_speed():
    _, x, _ = _chirp()
    S.pseudo_wigner_ville(x, FS, time_window_s=0.05)          # warm-up
    t0 = time.perf_counter()
    S.pseudo_wigner_ville(x, FS, time_window_s=0.05)
    # Brief: a 2 s record at 1 kHz "well under a second"; it takes ~0.05 s,
    # so 1 s leaves a 20x margin for slow CI machines.
    assert time.perf_counter() - t0 < 1.0


# --------------------------------------------------------------------------
# trend / oscillation_rms / bandpass
# --------------------------------------------------------------------------
def test_oscillation_rms_of_ramp_plus_sine():
    t = _t(2.0)
    amp = 2.0
    x = 5.0 + 20.0 * t + amp * np.sin(2 * np.pi * 23.0 * t)
    # The oscillation's RMS is A / sqrt(2). The trend filter leaks
    # |H|^2 = 1/(1+(23/5)^4) = 0.2 % of the sine and the ends add a little
    # transient; the required 2 % bound is generous.
    assert S.oscillation_rms(x, FS) == pytest.approx(amp / np.sqrt(2), rel=0.02)
    # The trend itself is the ramp (away from the ends, where the 0.2 %
    # leakage of the 2-unit sine is ~0.005).
    tr = S.trend(x, FS)
    assert np.max(np.abs(tr - (5.0 + 20.0 * t))[200:-200]) < 0.01


def test_trend_short_record_keeps_ramp():
    # 10 samples are far shorter than the filter memory (~0.2 s = 200
    # samples); a straight line must still come out unchanged.
    ramp = 3.0 + 0.5 * np.arange(10.0)
    np.testing.assert_allclose(S.trend(ramp, FS), ramp, atol=1e-9)


def test_bandpass_keeps_inband_tone_with_zero_phase():
    t = _t(2.0)
    inband = np.sin(2 * np.pi * 50.0 * t + 0.4)
    y = S.bandpass(np.sin(2 * np.pi * 2.0 * t) + inband, FS, 20.0, 80.0)
    # Zero phase and unit gain at the geometric band centre (40 Hz; at 50 Hz
    # the squared response is 1 - 1e-4): the output equals the in-band tone
    # sample by sample. The 2 Hz tone is attenuated by ~90 dB per pass, so 1 %
    # of the amplitude bounds the interior error; the ends carry transients.
    assert np.max(np.abs(y - inband)[300:-300]) < 0.01


# --------------------------------------------------------------------------
# dominant_frequency
# --------------------------------------------------------------------------
def test_dominant_frequency_tone_in_noise():
    rng = np.random.default_rng(3)
    t = _t(4.0)
    for phase in np.linspace(0.0, 3.0, 5):
        x = np.sin(2 * np.pi * 17.3 * t + phase) + 0.5 * rng.standard_normal(t.size)
        # Brief: within 0.2 Hz. 1 Hz bins; log-parabola interpolation on a Hann
        # window is biased by < 0.05 Hz, noise at SNR ~ 30 dB per bin adds less.
        assert S.dominant_frequency(x, FS) == pytest.approx(17.3, abs=0.2)


def test_dominant_frequency_respects_band():
    t = _t(4.0)
    x = 3.0 * np.sin(2 * np.pi * 10.0 * t) + np.sin(2 * np.pi * 41.2 * t)
    assert S.dominant_frequency(x, FS) == pytest.approx(10.0, abs=0.2)
    assert S.dominant_frequency(x, FS, f_min=20.0, f_max=100.0) == pytest.approx(41.2, abs=0.2)


# --------------------------------------------------------------------------
# damping
# --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["impulse", "initial"])
@pytest.mark.parametrize("zeta", ZETAS)
def test_log_decrement_exact_decay(zeta, kind):
    x = free_decay(zeta, kind)
    # Noise-free: the peaks of e^{-sigma t} cos(wd t + phi) are exactly one
    # damped period apart with exact amplitude ratio, so only the local peak
    # interpolation errs (< 0.1 %). The required 10 % is asserted, and 1 % too.
    z = S.log_decrement(x, FS)
    assert abs(z - zeta) <= zeta_tol(zeta)
    assert z == pytest.approx(zeta, rel=0.01)


@pytest.mark.parametrize("kind", ["impulse", "initial"])
@pytest.mark.parametrize("f_band", [None, (5.0, 60.0)])
@pytest.mark.parametrize("zeta", ZETAS)
def test_hilbert_damping_exact_decay(zeta, kind, f_band):
    x = free_decay(zeta, kind)
    z, f = S.hilbert_damping(x, FS, f_band=f_band)
    # Noise-free, the end-effect corrected envelope fit converges to the
    # model's decay rate (observed error < 1e-5); brief's tolerances:
    assert abs(z - zeta) <= zeta_tol(zeta)
    assert f == pytest.approx(FN, rel=0.01)           # natural frequency within 1 %
    assert z == pytest.approx(zeta, rel=0.01)         # and well inside: 1 %


@pytest.mark.parametrize("zeta", [0.02, 0.05, 0.1])
def test_damping_with_noise_and_band(zeta):
    rng = np.random.default_rng(7)
    t = _t(2.0)
    # shaft-torque-like record: offset, slow drift, decaying mode, 1 % noise
    x = 50.0 + 3.0 * t + free_decay(zeta, "initial") + 0.01 * rng.standard_normal(t.size)
    # 1 % noise (SNR 40 dB at the start): Monte-Carlo over 20 seeds gave
    # Hilbert errors < 1.4 % and log-decrement (light damping only) < 7 %,
    # so 10 % relative is asserted (stricter than the required 0.01 absolute).
    z, f = S.hilbert_damping(x, FS, f_band=(5.0, 60.0))
    assert z == pytest.approx(zeta, rel=0.1)
    assert f == pytest.approx(FN, rel=0.01)
    est = S.estimate_damping(x, FS)
    assert est is not None and est.method == "hilbert"
    assert est.zeta == pytest.approx(zeta, rel=0.1)
    if zeta <= 0.05:
        assert S.log_decrement(x, FS, f_band=(5.0, 60.0)) == pytest.approx(zeta, rel=0.1)


def test_log_decrement_refuses_decay_as_fast_as_filter_ringing():
    # With a 5 Hz lower band edge the filter itself rings at ~10 1/s; a
    # zeta=0.3 mode (sigma = 33 1/s) cannot be separated from it by peaks.
    with pytest.raises(ValueError, match="band-pass"):
        S.log_decrement(free_decay(0.3, "initial"), FS, f_band=(5.0, 60.0))


@pytest.mark.parametrize("kind", ["impulse", "initial"])
@pytest.mark.parametrize("zeta", ZETAS)
def test_estimate_damping_exact_decay(zeta, kind):
    est = S.estimate_damping(free_decay(zeta, kind), FS)
    assert isinstance(est, S.DampingEstimate)
    assert est.method == "hilbert"
    assert abs(est.zeta - zeta) <= zeta_tol(zeta)
    assert est.freq_hz == pytest.approx(FN, rel=0.01)
    # the damped frequency is f_n sqrt(1 - zeta^2) by definition
    assert est.damped_freq_hz == pytest.approx(FN * np.sqrt(1 - zeta**2), rel=0.01)


def test_estimate_damping_falls_back_to_log_decrement(monkeypatch):
    def broken(*args, **kwargs):
        raise decay_damping._NoDecay("forced failure")

    monkeypatch.setattr(decay_damping, "_hilbert_fit", broken)
    est = S.estimate_damping(free_decay(0.02, "impulse"), FS)
    assert est.method == "log_decrement"
    assert abs(est.zeta - 0.02) <= zeta_tol(0.02)
    assert est.freq_hz == pytest.approx(FN, rel=0.01)


def test_estimate_damping_returns_none_without_decay():
    rng = np.random.default_rng(11)
    t = _t(2.0)
    stationary = np.sin(2 * np.pi * FN * t)
    assert S.estimate_damping(stationary, FS) is None
    assert S.estimate_damping(stationary + 0.1 * rng.standard_normal(t.size), FS) is None
    assert S.estimate_damping(rng.standard_normal(t.size), FS) is None
    assert S.estimate_damping(np.exp(1.0 * t) * stationary, FS) is None   # growing
    assert S.estimate_damping(np.zeros(t.size), FS) is None
    # the individual estimators raise instead
    with pytest.raises(ValueError, match="x"):
        S.log_decrement(stationary, FS)
    with pytest.raises(ValueError, match="x"):
        S.hilbert_damping(stationary, FS)


def test_damping_estimate_is_frozen():
    est = S.DampingEstimate(0.05, 17.3, "hilbert")
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.zeta = 0.1


@pytest.mark.parametrize("zeta", ZETAS)
def test_half_power_on_analytic_frf(zeta):
    f = np.linspace(0.05, 100.0, 20000)                 # 5 mHz grid
    h2 = 1.0 / ((FN**2 - f**2) ** 2 + (2 * zeta * FN * f) ** 2)
    # The half-power relation used is exact for |H|^2 of a 2nd-order system
    # (for zeta=0.5 via the upper point only); on a 5 mHz grid interpolation
    # errs < 1e-6. Asserted: brief's 15 %, and 0.1 %.
    z = S.half_power_damping(f, h2)
    assert z == pytest.approx(zeta, rel=0.15)
    assert z == pytest.approx(zeta, rel=1e-3)


def test_half_power_small_damping_matches_bandwidth_rule():
    # For small zeta the exact inversion reduces to zeta = df / (2 fn):
    # here df is measured independently from the closed-form half-power points
    # w^2/wn^2 = 1 - 2 zeta^2 -+ 2 zeta sqrt(1 - zeta^2).
    zeta = 0.02
    u = 1 - 2 * zeta**2 + np.array([-1, 1]) * 2 * zeta * np.sqrt(1 - zeta**2)
    f1, f2 = FN * np.sqrt(u)
    f = np.linspace(10.0, 25.0, 30001)
    h2 = 1.0 / ((FN**2 - f**2) ** 2 + (2 * zeta * FN * f) ** 2)
    # the rule of thumb differs from exact by O(zeta^2) = 0.04 %, 0.5 % is ample
    assert S.half_power_damping(f, h2) == pytest.approx((f2 - f1) / (2 * FN), rel=5e-3)


def test_half_power_from_random_response():
    zeta = 0.3
    wn = 2 * np.pi * FN
    num, den, _ = signal.cont2discrete(([wn**2], [1, 2 * zeta * wn, wn**2]), 1 / FS)
    u = np.random.default_rng(0).standard_normal(400_000)
    y = signal.lfilter(num.ravel(), den, u)
    # Welch estimate of a white-noise driven response: 40 Monte-Carlo seeds
    # gave mean error 0.3 %, std 3.3 %, worst 8.5 %; the required 15 % is > 4 sigma.
    z = S.half_power_damping_from_signal(y, FS, f_band=(5.0, 60.0), nperseg=2048)
    assert z == pytest.approx(zeta, rel=0.15)


def test_half_power_without_half_power_point_raises():
    # half-power points of zeta = 0.1 are at 15.6 and 18.8 Hz: outside this grid
    f = np.linspace(16.5, 18.0, 200)
    h2 = 1.0 / ((FN**2 - f**2) ** 2 + (2 * 0.1 * FN * f) ** 2)
    with pytest.raises(ValueError, match="psd"):
        S.half_power_damping(f, h2)


# --------------------------------------------------------------------------
# torque amplification, chatter marks
# --------------------------------------------------------------------------
def test_torque_amplification_of_step_loaded_shaft():
    # A 2nd-order shaft hit by a step load overshoots by exp(-pi zeta/sqrt(1-zeta^2))
    # (classic percent overshoot), i.e. TAF = 1 + that. Sampling at 1 kHz can
    # miss the crest by 0.5 ms: at most (wd * 0.5 ms)^2 / 2 = 1.5e-3 of the
    # oscillation amplitude, < 1e-3 of the TAF.
    zeta, t_steady = 0.1, 2.5e5
    wn = 2 * np.pi * FN
    _, y = signal.step(signal.lti([wn**2], [1, 2 * zeta * wn, wn**2]), T=_t(1.0))
    taf = S.torque_amplification_factor(t_steady * y, t_steady)
    assert taf == pytest.approx(1 + np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=1e-3)
    # undamped limit: a suddenly applied load doubles the torque
    _, y0 = signal.step(signal.lti([wn**2], [1, 0.0, wn**2]), T=_t(1.0))
    assert S.torque_amplification_factor(t_steady * y0, -t_steady) == pytest.approx(2.0, rel=1e-3)


def test_torque_amplification_uses_absolute_values():
    assert S.torque_amplification_factor([100.0, -250.0, 180.0], 100.0) == pytest.approx(2.5)


def test_chatter_mark_spacing_published_numbers():
    # 2.5 m/s strip, 51 Hz chatter: 2.5 / 51 = 0.04902 m, i.e. about 0.05 m (2 % off).
    d = S.chatter_mark_spacing(2.5, 51.0)
    assert isinstance(d, float)
    assert d == pytest.approx(2.5 / 51.0, rel=1e-12)
    assert d == pytest.approx(0.05, rel=0.02)
    out = S.chatter_mark_spacing(np.array([[2.0], [4.0]]), np.array([100.0, 200.0]))
    np.testing.assert_allclose(out, [[0.02, 0.01], [0.04, 0.02]])


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------
_X = np.sin(2 * np.pi * 17.3 * _t(1.0))
_F = np.linspace(0.0, 50.0, 101)
_P = 1.0 / (1.0 + (_F - 17.3) ** 2)

BAD = [
    ("x", S.welch_psd, ([], FS), {}),
    ("x", S.welch_psd, ([1.0, np.nan] * 8, FS), {}),
    ("x", S.welch_psd, ([1.0, 2.0, 3.0], FS), {}),
    ("x", S.welch_psd, (np.ones((4, 4)), FS), {}),
    ("x", S.welch_psd, (np.ones(16) * 1j, FS), {}),
    ("fs", S.welch_psd, (_X, "1000"), {}),
    ("fs", S.welch_psd, (_X, 0.0), {}),
    ("fs", S.welch_psd, (_X, -5.0), {}),
    ("fs", S.welch_psd, (_X, np.inf), {}),
    ("nperseg", S.welch_psd, (_X, FS), {"nperseg": 10**6}),
    ("window_s", S.spectrogram, (_X, FS), {"window_s": 5.0}),
    ("window_s", S.spectrogram, (_X, FS), {"window_s": -1.0}),
    ("overlap", S.spectrogram, (_X, FS), {"overlap": 1.0}),
    ("n_freq", S.pseudo_wigner_ville, (_X, FS), {"n_freq": 4}),
    ("freq_window_s", S.pseudo_wigner_ville, (_X, FS), {"freq_window_s": 1.0}),
    ("time_window_s", S.pseudo_wigner_ville, (_X, FS), {"time_window_s": 5.0}),
    ("decimate", S.pseudo_wigner_ville, (_X, FS), {"decimate": 0}),
    ("x", S.pseudo_wigner_ville, ([np.inf] * 20, FS), {}),
    ("cutoff_hz", S.trend, (_X, FS), {"cutoff_hz": 600.0}),
    ("cutoff_hz", S.oscillation_rms, (_X, FS), {"cutoff_hz": 0.0}),
    ("fs", S.trend, (_X, 0.0), {}),
    ("f_lo/f_hi", S.bandpass, (_X, FS, 60.0, 20.0), {}),
    ("f_lo/f_hi", S.bandpass, (_X, FS, 20.0, 500.0), {}),
    ("f_lo/f_hi", S.bandpass, (_X, FS, 0.0, 50.0), {}),
    ("order", S.bandpass, (_X, FS, 20.0, 60.0), {"order": 0}),
    ("f_min/f_max", S.dominant_frequency, (_X, FS), {"f_min": 50.0, "f_max": 20.0}),
    ("f_min/f_max", S.dominant_frequency, (_X, FS), {"f_max": 900.0}),
    ("f_band", S.log_decrement, (_X, FS), {"f_band": (5.0, 600.0)}),
    ("f_band", S.hilbert_damping, (_X, FS), {"f_band": (-1.0, 60.0)}),
    ("f_band", S.estimate_damping, (_X, FS), {"f_band": (60.0, 5.0)}),
    ("f_band", S.estimate_damping, (_X, FS), {"f_band": 5.0}),
    ("x", S.estimate_damping, ([], FS), {}),
    ("fs", S.log_decrement, (_X, -1.0), {}),
    ("psd", S.half_power_damping, (_F, _P[:-1]), {}),
    ("psd", S.half_power_damping, (_F, -_P), {}),
    ("f_hz", S.half_power_damping, (_F[::-1], _P), {}),
    ("f_hz", S.half_power_damping, ([], []), {}),
    ("f_band", S.half_power_damping_from_signal, (_X, FS), {"f_band": (5.0, 5.5)}),
    ("shaft_torque", S.torque_amplification_factor, ([], 1.0), {}),
    ("shaft_torque", S.torque_amplification_factor, ([1.0, np.nan], 1.0), {}),
    ("steady_torque", S.torque_amplification_factor, ([1.0, 2.0], 0.0), {}),
    ("steady_torque", S.torque_amplification_factor, ([1.0, 2.0], np.nan), {}),
    ("strip_speed_m_s", S.chatter_mark_spacing, (0.0, 51.0), {}),
    ("freq_hz", S.chatter_mark_spacing, (2.5, 0.0), {}),
    ("freq_hz", S.chatter_mark_spacing, (2.5, [51.0, -1.0]), {}),
]


def test_numpy_scalars_are_accepted():
    # fs and other scalars may come as numpy scalars or 0-d arrays
    f1, p1 = S.welch_psd(_X, FS)
    f2, p2 = S.welch_psd(_X, np.float32(FS))
    f3, p3 = S.welch_psd(_X, np.array(FS))
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(p1, p3)


@pytest.mark.parametrize(
    "name, func, args, kwargs", BAD, ids=[f"{b[1].__name__}-{b[0]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_input_raises_value_error_naming_parameter(name, func, args, kwargs):
    with pytest.raises(ValueError) as info:
        func(*args, **kwargs)
    msg = str(info.value)
    assert name in msg
    assert "\n" not in msg                               # one-line message


# --- modal fit of short, well-damped decays (matrix pencil) ------------------------------------


@pytest.mark.parametrize("zeta", [0.05, 0.3, 0.6, 0.8])
def test_free_decay_damping_of_a_step_response(zeta):
    # step response of a 2nd-order system (exact, scipy.signal.step): the modal fit on its
    # derivative recovers zeta and f_n to 1 % (noise-free; the pencil is exact for exponentials
    # up to the RK-free sampling of the analytic solution)
    wn = 2 * np.pi * 21.0
    sys = signal.lti([wn**2], [1, 2 * zeta * wn, wn**2])
    t = np.arange(0, 0.5, 1e-3)
    _, y = signal.step(sys, T=t)
    est = S.free_decay_damping(1.7e6 + 1e5 * y, 1000.0)
    assert est is not None and est.method == "matrix-pencil"
    assert est.zeta == pytest.approx(zeta, rel=0.01)
    assert est.freq_hz == pytest.approx(21.0, rel=0.01)


def test_free_decay_damping_none_without_oscillation():
    t = np.arange(0, 0.5, 1e-3)
    assert S.free_decay_damping(1.0 - np.exp(-t / 0.05), 1000.0) is None  # first order: no mode in band
