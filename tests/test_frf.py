"""The measured frequency response (H1 with coherence) of identification experiments, the linearized
model's beside it and the torsional resonance read from both."""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.identification import design_experiment
from vibctl.identification.frf import (excitation_lines_Hz, measured_frf, model_frf, remove_lines, resonance,
                                       torsional_mode_of)
from vibctl.loop.simulate import simulate
from vibctl.plant.params import ParameterError
from vibctl.records import Record, simulated_record
from vibctl.registry import make_controller

A_NM = 9e4  # 4.9 % of F3's trim motor torque (1.83 MN m), 4.5 % of its rated torque T_M0 = 2 MN m
OUTPUTS = ("F3.shaft_torque", "F3.omega_M")


@pytest.fixture(scope="module")
def mode(mill_model):
    return torsional_mode_of(mill_model, "F3")  # 20.01 Hz, zeta 0.070 (the speed loops closed)


@pytest.fixture(scope="module", params=["prbs", "multisine"])
def measured(request, mill_model):
    """A 2 s experiment on F3 (10-40 Hz around the 20 Hz mode) run with pi under field conditions, steady
    rolling with the spindle-tooth and tension excitation on, and its H1 FRF from the record."""
    exp = design_experiment(mill_model, "F3", signal=request.param, amplitude_Nm=A_NM, band_Hz=(10, 40),
                            duration_s=2.0)
    sc = exp.scenario()
    rec = simulated_record(simulate(mill_model, sc, make_controller("pi")[0], conditions="field"))
    frf = measured_frf(rec, "F3.torque_trim", OUTPUTS, t_span=(sc.injection.t_start, sc.injection.t_end),
                       lines_Hz=excitation_lines_Hz(mill_model))
    return request.param, rec, frf


def _half_power_band(frf, mode):
    return (frf.f_Hz >= mode.freq_hz * (1 - mode.zeta)) & (frf.f_Hz <= mode.freq_hz * (1 + mode.zeta))


def test_h1_of_a_known_filter():
    """H1 of a known FIR filter ``y[k] = u[k] + 0.5 u[k-1]`` with white output noise: unbiased, the coherence
    that of the signal-to-noise ratio.  Over 10-200 Hz (coherence 0.95-0.98) the per-bin error is ~3 %
    (the relative standard deviation of H1 over the ~30 independent averages of 59 segments with 75 %
    overlap); its mean over the ~190 independent bins is 0.2 %, the bound 1 % is five of those."""
    rng = np.random.default_rng(5)
    t = 1e-3 * np.arange(8000)
    u = rng.standard_normal(t.size)
    y = np.convolve(u, [1.0, 0.5], mode="full")[:t.size] + 0.2 * rng.standard_normal(t.size)
    frf = measured_frf(Record(t, {"F3.torque_trim": u, "F3.omega_M": y}, dt=1e-3), outputs="F3.omega_M",
                       band_Hz=(10, 200), nperseg=512)
    h_true = 1.0 + 0.5 * np.exp(-2j * np.pi * frf.f_Hz * 1e-3)
    assert abs(np.mean(frf.H["F3.omega_M"] / h_true) - 1) < 0.01
    coh_true = np.abs(h_true) ** 2 / (np.abs(h_true) ** 2 + 0.04)
    assert abs(np.mean(frf.coherence["F3.omega_M"] - coh_true)) < 0.01
    assert frf.units["F3.omega_M"] == "(rad/s)/(N m)" and frf.segments == 59
    assert frf.resolution_Hz == pytest.approx(1000 / 512)


def test_coherence_around_the_mode(measured, mode):
    """Around the torsional mode (its half-power band, 18.6-21.4 Hz) the motor speed's coherence is over 0.8 at
    every bin (measured 0.96-0.99) and the strain gauge's over 0.75 on average (0.81 multisine, 0.85 PRBS).
    The gauge is below the 0.8 of the encoder: the response to the input before a 1 s segment leaks into it on
    a mode that decays in 0.11 s, and that caps its coherence near 0.85 with or without the gauge noise
    (8 runs, seeds 0-3 of both signals: 0.75-0.85)."""
    sig, _, frf = measured
    hp = _half_power_band(frf, mode)
    assert hp.sum() >= 8
    assert frf.coherence["F3.omega_M"][hp].min() > 0.8, sig
    assert frf.coherence["F3.shaft_torque"][hp].mean() > 0.75, sig


def test_tooth_lines_removed(measured, mill_model, mode):
    """Without removing the spindle-tooth lines (17.80, 20.17 Hz: 40 and 69 kN m of shaft torque in steady
    rolling, more than the injection's response) the coherence around the mode is at most 0.7 of what it is with
    them removed: the removal is what makes the mode readable in steady rolling."""
    sig, rec, frf = measured
    raw = measured_frf(rec, "F3.torque_trim", OUTPUTS, t_span=(0.2, 2.2))
    hp = _half_power_band(raw, mode)
    for o in OUTPUTS:  # measured: shaft 0.27 -> 0.85 (PRBS), motor speed 0.34 / 0.53 -> 0.98 / 0.99
        assert raw.coherence[o][hp].mean() < 0.7 * frf.coherence[o][hp].mean(), (sig, o)


def test_resonance_against_the_linearized_mode(measured, mode):
    """The resonance read from the measured FRF (shaft torque and motor speed, one pole pair) agrees with the
    linearized model's torsional mode within 3 %.  Why 3 % and not finer: the 1 s segments resolve 1 Hz (5 % of
    the mode) and the bins' random error (coherence 0.85 / 0.98: ~16 % / 5 % per bin) over the 2.8 Hz
    half-power band scatters the fitted frequency by 1.4 % rms over 8 runs (seeds 0-3, both signals; largest
    2.7 %); these two runs read -0.84 % (PRBS) and -0.38 % (multisine)."""
    sig, _, frf = measured
    res = resonance(frf, OUTPUTS, numerator_degree=3)
    assert res.peak_output == "F3.shaft_torque"
    assert res.freq_Hz == pytest.approx(mode.freq_hz, rel=0.03), sig
    # the shaft torque's own second-order fit reads the damping: the model's 0.070 within 0.025 (the bins'
    # error over the peak; 8 runs: 0.049-0.085; these two 0.070 and 0.073)
    own = resonance(frf, "F3.shaft_torque")
    assert own.zeta == pytest.approx(mode.zeta, abs=0.025), sig


def test_model_frf_against_measured(measured, mill_model, mode):
    """The linearized model's FRF at the measured frequencies against the measured one in the mode's half-power
    band: the motor speed within 10 % at every bin (its H1 error ~5 % per bin, and the continuous speed loop
    stands for the drive's discrete one on delayed readings), the strain gauge's mean magnitude within 20 %
    (its ~16 % per-bin error averaged over the ~3 independent bins of the band)."""
    sig, _, frf = measured
    mf = model_frf(mill_model, "F3.torque_trim", OUTPUTS, frf.f_Hz, conditions="field")
    hp = _half_power_band(frf, mode)
    r_w = np.abs(frf.H["F3.omega_M"][hp]) / np.abs(mf.H["F3.omega_M"][hp])
    assert np.all(np.abs(r_w - 1) < 0.10), (sig, r_w.min(), r_w.max())
    r_t = np.mean(np.abs(frf.H["F3.shaft_torque"][hp])) / np.mean(np.abs(mf.H["F3.shaft_torque"][hp]))
    assert abs(r_t - 1) < 0.20, (sig, r_t)


def test_resonance_of_the_model_frf(mill_model, mode):
    """On the model's exact FRF the reading is the method's own error: the shaft torque's second-order fit and
    the common-denominator fit with the motor speed land within 0.2 % of the linearized mode (measured -0.12 %
    and -0.11 %: the rest of the loop inside the +-25 % window), the damping within 0.01."""
    f = np.arange(2, 80, 0.25)
    mf = model_frf(mill_model, "F3.torque_trim", OUTPUTS, f)
    for res in (resonance(mf), resonance(mf, OUTPUTS, numerator_degree=3)):
        assert res.freq_Hz == pytest.approx(mode.freq_hz, rel=0.002)
        assert res.zeta == pytest.approx(mode.zeta, abs=0.01)
    assert resonance(mf).peak_output == "F3.shaft_torque"


def test_remove_lines_exact():
    """Sinusoids at the given frequencies (off the record's DFT grid) are removed to rounding, the mean kept;
    a signal at another frequency keeps its energy within 1 % (its projection on two lines over 2 s)."""
    t = 1e-3 * np.arange(2000)
    lines = 2.0 * np.cos(2 * np.pi * 17.8 * t + 0.3) + 0.5 * np.sin(2 * np.pi * 20.17 * t)
    assert np.max(np.abs(remove_lines(t, 3.0 + lines, (17.8, 20.17)) - 3.0)) < 1e-9
    rest = np.sin(2 * np.pi * 31.0 * t)
    y = remove_lines(t, 3.0 + rest + lines, (17.8, 20.17))
    assert np.linalg.norm(y - np.mean(y)) == pytest.approx(np.linalg.norm(rest), rel=0.01)


def test_bad_frf_inputs(measured):
    _, rec, _ = measured
    with pytest.raises(ParameterError, match=r"no channel 'F9.omega_M'"):
        measured_frf(rec, "F3.torque_trim", "F9.omega_M")
    with pytest.raises(ParameterError, match=r"the input F2.torque_trim is constant in the span: no excitation"):
        measured_frf(rec, "F2.torque_trim", "F2.omega_M")
    with pytest.raises(ParameterError, match=r"nperseg=5000 out of range; valid integer \[16, "):
        measured_frf(rec, "F3.torque_trim", "F3.omega_M", nperseg=5000)
    with pytest.raises(ParameterError, match=r"band_Hz=\(50, 40\) out of range"):
        measured_frf(rec, "F3.torque_trim", "F3.omega_M", band_Hz=(50, 40))
    with pytest.raises(ParameterError, match=r"the input F3.torque_trim is constant in the span"):
        measured_frf(rec, "F3.torque_trim", "F3.omega_M", t_span=(0.0, 0.2))  # before the injection pi trims 0
    nan = Record(rec.t, {**rec.signals, "F3.omega_M": np.where(rec.t > 1.0, np.nan, rec["F3.omega_M"])}, dt=rec.dt)
    with pytest.raises(ParameterError, match=r"channel F3.omega_M has \d+ missing values in the span"):
        measured_frf(nan, "F3.torque_trim", "F3.omega_M")
