"""
The platform filter on IMU data a real robot gives: white noise, vibration, a gyro bias.

A base driving straight at a constant 0.5 m/s on level ground, odometry at 50 Hz (σ 0.01), an
IMU at 200 Hz in the base frame: its true specific force is gravity's reaction alone, so
every estimated acceleration is error.
"""

import math

import numpy as np
import pytest
from tosm_monitor.estimation.base_motion import PlatformEstimator, PlatformNoise

G = np.array([0.0, 0.0, -9.81])
EYE = np.eye(3)
ORIGIN = np.zeros(3)


def _drive(seconds: float, accel_noise: float, vibration: float = 0.0, gyro_bias=(0, 0, 0),
           seed: int = 0, noise: PlatformNoise = PlatformNoise()):
    """Return the estimator and its accelerations at every IMU sample after 1 s."""
    rng = np.random.default_rng(seed)
    estimator = PlatformEstimator(noise, G)
    accels = []
    for k in range(int(seconds * 200)):
        ns = 10 ** 9 + k * 5_000_000
        t = k * 0.005
        if k % 4 == 0:
            twist = np.array([0.5, 0, 0, 0, 0, 0]) + 0.01 * rng.normal(size=6)
            estimator.odometry(ns, twist)
        shake = vibration * np.array([math.sin(2 * math.pi * 37.0 * t),
                                      math.sin(2 * math.pi * 23.0 * t + 1.0), 0.0])
        force = -G + shake + accel_noise * rng.normal(size=3)
        gyro = np.array(gyro_bias, dtype=float) + 0.002 * rng.normal(size=3)
        estimator.imu(ns, EYE, ORIGIN, G, gyro, force)
        if t >= 1.0 and estimator.ready:
            accels.append(estimator.state_at(ns)[1])
    return estimator, np.array(accels)


def test_white_noise_is_measured_as_configured():
    estimator, accels = _drive(6.0, 0.02)
    accel_sigma, gyro_sigma = estimator.measured_noise()
    assert accel_sigma == pytest.approx(0.02, rel=0.2)
    assert gyro_sigma == pytest.approx(0.002, rel=0.3)
    assert np.abs(accels[:, :2]).max() < 0.1


def test_vibration_is_measured_and_weighed_by_it():
    shaken, accels = _drive(6.0, 0.02, vibration=1.0)
    accel_sigma, _ = shaken.measured_noise()
    # 1 m/s² at 23 and 37 Hz in x and y: the second differences see ~0.2 m/s² of it (they
    # pass fast changes, and it is averaged with the quiet z)
    assert accel_sigma > 7 * 0.02
    _, told = _drive(6.0, 0.02, vibration=1.0, noise=PlatformNoise(imu_noise_window=0))
    # weighed by the measured noise, less of the vibration reaches the estimate
    rms = float(np.sqrt((accels[:, :2] ** 2).mean()))
    rms_told = float(np.sqrt((told[:, :2] ** 2).mean()))
    assert rms < 0.7 * rms_told


def test_a_gyro_bias_is_estimated_not_read_as_rotation():
    bias = np.array([0.03, -0.02, 0.01])
    estimator, _ = _drive(10.0, 0.02, gyro_bias=bias)
    np.testing.assert_allclose(estimator.gyro_bias, bias, atol=0.005)
    twist = estimator.state_at(estimator._ns)[0]
    assert np.abs(twist[3:]).max() < 0.005                 # odometry's rates, not the bias
    unestimated, _ = _drive(10.0, 0.02, gyro_bias=bias,
                            noise=PlatformNoise(gyro_bias_prior=1e-6))
    assert np.abs(unestimated.state_at(unestimated._ns)[0][3:]).max() > 0.015
