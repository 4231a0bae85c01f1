"""Sensor models: the encoder speed is a differenced count, noise is seeded."""
import numpy as np
import pytest

from vibctl.plant.params import ParameterError
from vibctl.loop.simulate import SensorModel, Sensors


def _readings(model, sensors, x, n=20000, seed=1):
    meas = Sensors(model, sensors, 1e-3, np.random.default_rng(seed))
    return meas.names, np.array([meas(x) for _ in range(n)])


def test_encoder_speed_is_unbiased_with_count_resolution(f3_model):
    from vibctl.plant.trim import trim

    x = trim(f3_model).x
    counts = 2**13  # coarse encoder: resolution q = 2 pi / (counts dt) = 0.77 rad/s
    names, Y = _readings(f3_model, SensorModel(encoder_counts=counts, omega_noise=0.0), x)
    w = Y[:, names.index("F3.omega_M")]
    q = 2 * np.pi / (counts * 1e-3)
    w_true = x[f3_model.index("F3.omega_M")]
    # the counts differenced over one sample: the mean converges to the true speed (error of
    # the mean ~ q / n, not q), and every reading is a whole number of counts per sample
    assert abs(w.mean() - w_true) < 2 * q / w.size + 1e-9
    assert np.allclose(np.round(w / q), w / q, atol=1e-6)
    assert set(np.round(w / q).astype(int)) <= {int(np.floor(w_true / q)), int(np.ceil(w_true / q))}


def test_noise_levels_and_seeding(f3_model):
    from vibctl.plant.trim import trim

    x = trim(f3_model).x
    s = SensorModel(encoder_counts=0, omega_noise=2e-3, torque_noise=1e4)
    names, Y1 = _readings(f3_model, s, x, seed=3)
    _, Y2 = _readings(f3_model, s, x, seed=3)
    assert np.array_equal(Y1, Y2)
    T = Y1[:, names.index("F3.motor_torque")]
    # sample std of 20000 normal draws is within ~1 % of sigma (3 sigma: 3/sqrt(2n) = 1.5 %)
    assert T.std() == pytest.approx(1e4, rel=0.02)
    assert T.mean() == pytest.approx(x[f3_model.index("F3.motor_torque")], abs=4 * 1e4 / np.sqrt(T.size))


def test_torque_gain_error_and_delay(f3_model):
    from vibctl.plant.trim import trim

    x = trim(f3_model).x
    names, Y = _readings(f3_model, SensorModel(torque_noise=0.0, torque_gain_error=0.02, delay_steps=2), x, n=10)
    T = Y[:, names.index("F3.motor_torque")]
    assert T[-1] == pytest.approx(1.02 * x[f3_model.index("F3.motor_torque")])
    with pytest.raises(ParameterError, match="torque_gain_error"):
        SensorModel(torque_gain_error=0.5)
    with pytest.raises(ParameterError, match="delay_steps"):
        SensorModel(delay_steps=-1)
