"""
The platform filter on IMU data a real robot gives: white noise, vibration, a gyro bias.

A base driving straight at a constant 0.5 m/s on level ground, odometry at 50 Hz (σ 0.01), an
IMU at 200 Hz in the base frame: its true specific force is gravity's reaction alone, so
every estimated acceleration is error.
"""

from dataclasses import replace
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


def test_the_noise_is_measured_from_the_first_samples_on():
    """
    Before ``imu_noise_window`` samples the level is their mean, not the first one's draw.

    A 30 Hz IMU gives 90 samples in 3 s: weighed exponentially from the first, its single
    draw (χ² with 3 degrees of freedom) would still weigh 0.41 of the level.
    """
    errors = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        estimator = PlatformEstimator(PlatformNoise(), G)
        estimator.odometry(10 ** 9, np.zeros(6))
        for k in range(1, 91):
            force = -G + 0.02 * rng.normal(size=3)
            estimator.imu(10 ** 9 + k * 33_333_333, EYE, ORIGIN, G,
                          0.002 * rng.normal(size=3), force)
        accel_sigma, gyro_sigma = estimator.measured_noise()
        errors += [abs(accel_sigma / 0.02 - 1.0), abs(gyro_sigma / 0.002 - 1.0)]
    assert np.median(errors) < 0.06 and max(errors) < 0.25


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


def _turn(gyro_sigma: float, noise: PlatformNoise = PlatformNoise(), jerk: float = 20.0,
          start: float = 2.0, seed: int = 0, speed: float = 0.0,
          position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """
    Drive straight at ``speed`` [m/s], then turn at a constant yaw jerk from ``start`` [s].

    The IMU at ``position`` in B (axes as B's): its specific force holds ω̇ × p, ω × (ω × p)
    and ω × v.  Returns rows (t, true α_z, estimated α_z, estimated v̇_x) at every IMU sample
    once the filter is ready; odometry at 50 Hz (σ 0.005), an accelerometer of σ 0.02.
    """
    rng = np.random.default_rng(seed)
    estimator = PlatformEstimator(noise, G)
    px, py, _ = position
    rows = []
    for k in range(int((start + 0.5) * 200)):
        ns = 10 ** 9 + k * 5_000_000
        t = k * 0.005
        s = max(t - start, 0.0)
        rate, alpha = jerk * s * s / 2.0, jerk * s
        if k % 4 == 0:
            estimator.odometry(ns, np.array([speed, 0, 0, 0, 0, rate])
                               + 0.005 * rng.normal(size=6))
        gyro = np.array([0.0, 0.0, rate]) + gyro_sigma * rng.normal(size=3)
        # v = (speed, 0, 0) and ω = (0, 0, rate) in B, v̇ = 0
        force = np.array([-alpha * py - rate * rate * px,
                          alpha * px - rate * rate * py + rate * speed, 0.0])
        estimator.imu(ns, EYE, np.array(position, dtype=float), G, gyro,
                      force - G + 0.02 * rng.normal(size=3))
        if estimator.ready:
            accel = estimator.state_at(ns)[1]
            rows.append((t, alpha, accel[5], accel[0]))
    return np.array(rows)


def _still_and_turning(rows: np.ndarray, start: float = 2.0) -> tuple:
    """Return (rms α_z estimate standing still, max |error| from 50 ms into the turn)."""
    t = rows[:, 0]
    still = rows[(t > 1.0) & (t < start), 2]
    turning = rows[t > start + 0.05]
    return (float(np.sqrt((still ** 2).mean())),
            float(np.abs(turning[:, 2] - turning[:, 1]).max()))


def test_the_cruising_model_quiets_a_still_platform_without_slowing_a_turn():
    # one model with the manoeuvring process noise alone (quiet_ratio 1): the gyro's noise
    # reads as angular acceleration while the base stands still
    still, turning = _still_and_turning(_turn(0.002))
    one_still, one_turning = _still_and_turning(_turn(0.002, PlatformNoise(quiet_ratio=1.0)))
    assert still < 0.5 * one_still                  # measured: 0.024 vs 0.106 rad/s²
    assert turning < 1.2 * one_turning              # measured: 0.21 vs 0.23 rad/s²


def test_an_imu_off_the_yaw_axis_sees_a_turn_through_its_lever_arm():
    """
    The accelerometer 0.4 m off the axis measures v̇ + ω̇ × p: a turn's onset shows in it.

    Estimated jointly (one covariance, the lever arm in the measurement), the yaw
    acceleration is caught sooner than from the gyro alone (the IMU on the axis), and it is
    not read as a linear acceleration.  Over seeds 0-4, in the first 150 ms of the turn:
    max |α_z error| 0.29 against 0.44 rad/s² on the axis (ω̇ × p taken from the estimate,
    as until 2026-12-24: 0.47 both), max |v̇_x| 0.12 m/s² (then 0.20).
    """
    alpha_off, alpha_on, linear = [], [], []
    for seed in range(5):
        for position, errors in (((0.0, 0.4, 0.3), alpha_off), ((0.0, 0.0, 0.3), alpha_on)):
            rows = _turn(0.002, seed=seed, speed=1.0, position=position)
            onset = rows[(rows[:, 0] >= 2.0) & (rows[:, 0] < 2.15)]
            errors.append(np.abs(onset[:, 2] - onset[:, 1]).max())
            if position[1]:
                linear.append(np.abs(onset[:, 3]).max())
    assert np.mean(alpha_off) < 0.85 * np.mean(alpha_on)
    assert np.mean(linear) < 0.16


def _ramp(noise: PlatformNoise, seed: int, position=(0.0, 0.4, 0.3)) -> np.ndarray:
    """
    Drive straight: v̇_x up to 1.5 m/s² over 0.2 s from 1.0 s, back to 0 over 0.15 s from 1.8 s.

    Quintic ramps; no rotation.  The IMU (200 Hz, σ 0.02 m/s² and 0.002 rad/s) at
    ``position`` in B, odometry at 50 Hz (σ 0.005).  Rows (t, true v̇_x, estimated v̇_x,
    estimated α_z) at every IMU sample once the filter is ready.
    """
    def step(s: float) -> float:
        s = min(max(s, 0.0), 1.0)
        return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)

    rng = np.random.default_rng(seed)
    estimator = PlatformEstimator(noise, G)
    rows, speed = [], 0.0
    for k in range(600):
        ns = 10 ** 9 + k * 5_000_000
        t = k * 0.005
        accel = 1.5 * (step((t - 1.0) / 0.2) - step((t - 1.8) / 0.15))
        if k % 4 == 0:
            estimator.odometry(ns, np.array([speed, 0, 0, 0, 0, 0])
                               + 0.005 * rng.normal(size=6))
        estimator.imu(ns, EYE, np.array(position, dtype=float), G,
                      0.002 * rng.normal(size=3),
                      np.array([accel, 0.0, 0.0]) - G + 0.02 * rng.normal(size=3))
        if estimator.ready:
            estimate = estimator.state_at(ns)[1]
            rows.append((t, accel, estimate[0], estimate[5]))
        speed += accel * 0.005
    return np.array(rows)


def test_a_drive_ramp_seen_off_the_yaw_axis_is_not_read_as_yaw_acceleration():
    """
    The accelerometer 0.4 m off the yaw axis measures v̇_x − 0.4 ω̇_z as one sum.

    At a ramp's start and end the model with the yaw manoeuvring took that sum's small
    change when the v_x model was agile enough (linear PSD 1e4, the default until
    2026-12-25) for its broader prediction to lose it: yaw acceleration where there is none,
    v̇_x off by 0.4 times it, until the gyro's rates told them apart.  Over seeds 0-4, max
    |α_z| over the ramps 0.12 against 0.23 rad/s² at 1e4, max |v̇_x error| 0.07 against 0.11
    m/s².
    """
    def figures(noise: PlatformNoise) -> tuple:
        yaw, linear = [], []
        for seed in range(5):
            rows = _ramp(noise, seed)
            ramps = rows[(rows[:, 0] >= 0.95) & (rows[:, 0] < 2.2)]
            yaw.append(np.abs(ramps[:, 3]).max())
            linear.append(np.abs(ramps[:, 2] - ramps[:, 1]).max())
        return float(np.mean(yaw)), float(np.mean(linear))

    yaw, linear = figures(PlatformNoise())
    agile_yaw, agile_linear = figures(PlatformNoise(linear_psd=1e4))
    assert yaw < 0.16 and yaw < 0.7 * agile_yaw
    assert linear < 0.09 and linear < 0.8 * agile_linear


def _braking_on_odometry(noise: PlatformNoise, imu_from: float = None) -> np.ndarray:
    """
    50 Hz odometry of a brake: from 1 m/s, -2 m/s² reached over 0.2 s (quintic) from 1.0 s.

    With ``imu_from`` [s] a 200 Hz IMU (level, at B's origin) joins from then on.  Rows (t,
    true v̇_x, estimated v̇_x) at every odometry sample once the filter is ready.
    """
    def accel(t: float) -> float:
        s = min(max((t - 1.0) / 0.2, 0.0), 1.0)
        return -2.0 * s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)

    estimator = PlatformEstimator(noise, G)
    rows, speed = [], 1.0
    for k in range(400):                   # 2 s at 200 Hz, odometry every 4th step
        ns = 10 ** 9 + k * 5_000_000
        t = k * 0.005
        if imu_from is not None and t >= imu_from:
            estimator.imu(ns, EYE, ORIGIN, G, np.zeros(3), np.array([accel(t), 0, 0]) - G)
        if k % 4 == 0:
            estimator.odometry(ns, np.array([speed, 0, 0, 0, 0, 0]))
            if estimator.ready:
                rows.append((t, accel(t), estimator.state_at(ns)[1][0]))
        speed += accel(t) * 0.005
    return np.array(rows)


def test_odometry_alone_weighs_the_platform_by_its_own_linear_psd():
    """
    Without an IMU the one model's linear PSD is ``linear_psd_without_imu`` (1e4).

    From 50 Hz velocities alone, 1e3 (the IMU's models' PSD) lags a braking onset more:
    measured, max |v̇_x error| 0.45 against 0.25 m/s².  Once the IMU joins, its models'
    (the start they take from the odometry's model differs by its covariance: 3e-4 m/s²).
    """
    alone = _braking_on_odometry(PlatformNoise())
    same = _braking_on_odometry(PlatformNoise(linear_psd=1e4, linear_psd_without_imu=1e4))
    lower = _braking_on_odometry(PlatformNoise(linear_psd_without_imu=1e3))
    np.testing.assert_allclose(alone, same, rtol=1e-12, atol=1e-12)
    error = np.abs(alone[:, 2] - alone[:, 1]).max()
    assert error < 0.7 * np.abs(lower[:, 2] - lower[:, 1]).max()
    # from the IMU's first sample on, the models' PSDs: without_imu no longer matters there
    late = [_braking_on_odometry(PlatformNoise(linear_psd_without_imu=psd), imu_from=0.5)
            for psd in (1e4, 1e3)]
    assert not np.allclose(late[0][:, 2], late[1][:, 2], rtol=0, atol=1e-9)
    after = late[0][:, 0] > 0.6
    np.testing.assert_allclose(late[0][after, 2], late[1][after, 2], rtol=0, atol=1e-3)


def test_an_interval_seen_before_and_after_the_first_imu_sample_takes_each_its_noise():
    """
    Q(t) is cached by the interval and by whether the one model of odometry alone runs.

    Odometry 2 ms before the first IMU sample and then 2 ms after every fourth: the 2 ms
    interval recurs once the eight models run.  By the interval alone the one model's Q
    (1, 24, 24) was reused for the eight (numpy spreads it over them: v̇ off by 0.11 m/s²;
    the compiled loops read past it).  Equal to a filter that makes every Q afresh.
    """
    def run(afresh: bool) -> np.ndarray:
        rng = np.random.default_rng(0)
        estimator = PlatformEstimator(PlatformNoise(), G)
        rows = []
        for k in range(200):
            ns = 10 ** 9 + k * 5_000_000
            if afresh:
                estimator._state._noises.clear()
            if k == 0:
                estimator.odometry(ns - 2_000_000, np.array([1.0, 0, 0, 0, 0, 0]))
            estimator.imu(ns, EYE, np.array([0.0, 0.4, 0.3]), G, 0.002 * rng.normal(size=3),
                          -G + 0.02 * rng.normal(size=3))
            if k % 4 == 0:
                if afresh:
                    estimator._state._noises.clear()
                estimator.odometry(ns + 2_000_000, np.array([1.0, 0, 0, 0, 0, 0])
                                   + 0.005 * rng.normal(size=6))
                rows.append(estimator.state_at(ns + 2_000_000)[1].copy())
        return np.array(rows)

    np.testing.assert_allclose(run(False), run(True), rtol=0, atol=1e-12)


def test_the_smoother_interpolates_odometry_alone_with_its_own_psd():
    """The snapshots' process noise (the smoother's) is the one model's until the IMU joins."""
    estimator = PlatformEstimator(PlatformNoise(), G)
    for k in range(10):
        estimator.odometry(10 ** 9 + k * 20_000_000, np.array([1.0, 0, 0, 0, 0, 0]))
    psd = estimator.snapshot(True)[132:]
    assert psd[:3] == pytest.approx([1e4] * 3, rel=1e-12)   # linear_psd_without_imu
    estimator.imu(10 ** 9 + 200_000_000, EYE, ORIGIN, G, np.zeros(3), -G)
    estimator.imu(10 ** 9 + 205_000_000, EYE, ORIGIN, G, np.zeros(3), -G)
    assert estimator.snapshot(True)[132:135].max() <= 1e3   # the models' mixture of 1e3, 1


def test_slow_noisy_odometry_warms_the_filter_up():
    """
    10 Hz odometry of σ 0.03 m/s never knows v̇ to 1 m/s² (1.18 settled): ready once settled.

    Before, ``ready`` waited for 1 m/s² alone, and such odometry (the Husky recording's,
    configured as measured) gave no margin at all.  (At odometry's linear PSD of 1e4, its
    default; at 1e3 v̇ settles to 0.67 m/s².)
    """
    estimator = PlatformEstimator(PlatformNoise(odom_linear=0.03, linear_psd_without_imu=1e4),
                                  G)
    rng = np.random.default_rng(0)
    readiness = []
    for k in range(20):
        estimator.odometry(10 ** 9 + k * 100_000_000, np.array([1.0, 0, 0, 0, 0, 0])
                           + 0.03 * rng.normal(size=6) * np.array([1, 1, 1, 0, 0, 0]))
        readiness.append(estimator.ready)
    assert not readiness[0] and readiness[-1] and sum(readiness) >= 15
    assert math.sqrt(float(estimator._state.rate_variance()[0])) > 1.0


def test_a_long_first_odometry_interval_does_not_warm_the_filter_up():
    """
    The start's posterior is the prior itself: a long first interval grows ν̇'s back to it.

    Compared with it, the variance looked settled (kept 90%) at the second sample, σ ~98
    m/s²: the priors still ruled, and the filter said ready.
    """
    estimator = PlatformEstimator(PlatformNoise(), G)
    estimator.odometry(10 ** 9, np.zeros(6))
    estimator.odometry(10 ** 9 + 800_000_000, np.zeros(6))
    assert not estimator.ready
    for k in range(1, 6):                      # then regular 10 Hz samples: ready again
        estimator.odometry(10 ** 9 + 800_000_000 + k * 100_000_000, np.zeros(6))
    assert estimator.ready


def test_the_models_outlive_a_long_gap_between_imu_samples():
    """
    Over a long gap each group's mode settles to the Markov chain's stationary shares.

    A model of probability 0 (here set so) stays possible afterwards: with the switching
    probabilities 1 - e^{-Δt/stay} of each mode on its own, both reached 1 after ~75 s, the
    models swapped their probabilities, and one of 0 was divided by 0 (NaN).
    """
    estimator = PlatformEstimator(PlatformNoise(), G)
    for k in range(400):
        ns = 10 ** 9 + k * 5_000_000
        if k % 4 == 0:
            estimator.odometry(ns, np.zeros(6))
        estimator.imu(ns, EYE, ORIGIN, G, np.zeros(3), -G)
    estimator._state.mu = np.eye(len(estimator._state.mu))[0]     # all cruising, surely
    estimator.imu(10 ** 9 + 120 * 10 ** 9, EYE, ORIGIN, G, np.zeros(3), -G)
    assert estimator.finite and np.isfinite(estimator._state.mu).all()
    estimator.odometry(10 ** 9 + 120 * 10 ** 9 + 20_000_000, np.zeros(6))
    assert np.abs(estimator.state_at(10 ** 9 + 120 * 10 ** 9 + 20_000_000)[1]).max() < 0.1


def test_a_gyro_better_than_its_datasheet_is_weighed_by_its_measured_noise():
    # a simulated (noise-free) gyro: weighed by the datasheet's σ it lags a turn's onset
    _, measured = _still_and_turning(_turn(0.0))
    _, datasheet = _still_and_turning(_turn(0.0, PlatformNoise(imu_noise_window=0)))
    assert measured < 0.25 * datasheet              # measured: 0.001 vs 0.21 rad/s²


def test_without_an_imu_the_manoeuvring_model_runs_alone():
    # odometry alone cannot tell the models apart: the estimate is the manoeuvring model's
    def brake(noise: PlatformNoise) -> np.ndarray:
        estimator = PlatformEstimator(noise, G)
        out = []
        for k in range(150):
            t = k * 0.02
            speed = 1.0 - 0.5 * max(t - 1.0, 0.0) ** 2 if t < 2.0 else 0.5
            estimator.odometry(10 ** 9 + k * 20_000_000, np.array([speed, 0, 0, 0, 0, 0]))
            out.append(estimator.state_at(10 ** 9 + k * 20_000_000)[1])
        return np.array(out)

    np.testing.assert_allclose(brake(PlatformNoise()), brake(PlatformNoise(quiet_ratio=1.0)),
                               rtol=1e-9, atol=1e-9)


def _bursts(noise: PlatformNoise, accel_noise: float = 0.4, seed: int = 1,
            brake_at: float = None, first_jolt: float = 5.0) -> np.ndarray:
    """
    Drive straight at 1 m/s; a 30 Hz IMU on a vibrating mount, 10 Hz odometry.

    The mount adds white noise of σ ``accel_noise`` and, every 2 s from ``first_jolt``
    [s], a jolt: one
    cycle of a 5 Hz oscillation of 3 m/s² in x and y, zero mean (the base's speed does not
    change).  With ``brake_at`` the base brakes from then on, its deceleration ramping to
    4 m/s² in 0.1 s (odometry at 50 Hz then).  Rows (t, true a_x, estimated a_x, a_y) at
    every IMU sample once the filter is ready.
    """
    rng = np.random.default_rng(seed)
    estimator = PlatformEstimator(noise, G)
    period = 1.0 / 30.0
    rows = []
    odom_period = 0.02 if brake_at is not None else 0.1
    next_odom = 0.0
    for k in range(int(14.0 / period)):
        t = k * period
        while next_odom <= t + 1e-12:
            s = 0.0 if brake_at is None else max(next_odom - brake_at, 0.0)
            speed = 1.0 - (20.0 * s * s if s < 0.1 else 0.2 + 4.0 * (s - 0.1))
            estimator.odometry(10 ** 9 + round(next_odom * 1e9),
                               np.array([max(speed, 0.0), 0, 0, 0, 0, 0])
                               + 0.01 * rng.normal(size=6))
            next_odom += odom_period
        ns = 10 ** 9 + round(t * 1e9)
        s = 0.0 if brake_at is None else max(t - brake_at, 0.0)
        true_a = -(40.0 * s if s < 0.1 else 4.0)
        phase = (t - first_jolt) % 2.0
        jolt = (3.0 * math.sin(2 * math.pi * 5.0 * phase) if t >= first_jolt and phase < 0.2
                else 0.0)
        force = -G + np.array([true_a + jolt, jolt, 0.0]) + accel_noise * rng.normal(size=3)
        gyro = 0.002 * rng.normal(size=3)
        estimator.imu(ns, EYE, ORIGIN, G, gyro, force)
        if estimator.ready:
            accel = estimator.state_at(ns)[1]
            rows.append((t, true_a, accel[0], accel[1]))
        if brake_at is not None and t > brake_at + 0.3:
            break
    return np.array(rows)


def test_jolts_of_a_vibrating_mount_are_weighed_down_not_followed():
    # noise beyond the datasheet's is the mount's, Student-t: a jolt is not followed
    robust, gaussian = (_bursts(PlatformNoise(imu_outlier_dof=dof)) for dof in (4.0, 0.0))
    jolts = (robust[:, 0] >= 5.0) & (((robust[:, 0] - 5.0) % 2.0) < 0.4)
    peak = float(np.abs(robust[jolts, 2:]).max())
    peak_gaussian = float(np.abs(gaussian[jolts, 2:]).max())
    assert peak < 0.5 * peak_gaussian                    # measured: 1.56 vs 3.60 m/s²
    assert peak < 2.0


def test_a_jolt_in_the_first_second_is_weighed_down_too():
    # the mount's noise is known after a few samples (their mean), not only after
    # imu_noise_window: a jolt 0.7 s in (21 samples at 30 Hz) is not followed either
    robust, gaussian = (_bursts(PlatformNoise(imu_outlier_dof=dof), first_jolt=0.7)
                        for dof in (4.0, 0.0))
    jolt = (robust[:, 0] >= 0.7) & (robust[:, 0] < 1.1)
    assert jolt.sum() >= 10
    assert np.abs(robust[jolt, 2:]).max() < 0.6 * np.abs(gaussian[jolt, 2:]).max()


def test_odometry_and_imu_stamped_alike_are_smoothed_not_amplified():
    """
    A sample at the latest one's time is applied there, unpredicted: its prior is the state.

    A 30 Hz IMU on a vibrating mount with jolts and 10 Hz odometry stamped alike with every
    third IMU sample (one clock, as on the Husky recording): the prior kept for the second of
    a pair is the state after the first (it was the prior of the first: on the Husky the
    smoother's gains reached ~100 at such pairs and its acceleration tens of m/s², min φ
    -3.33 where the filter's is +0.26), and the smoothed acceleration stays as close to the
    truth (0) as the filter's.
    """
    rng = np.random.default_rng(2)
    estimator = PlatformEstimator(PlatformNoise(), G)
    snapshots, queries = [], []
    for k in range(int(14.0 * 30)):
        t = k / 30.0
        ns = 10 ** 9 + round(t * 1e9)
        phase = (t - 1.0) % 2.0
        jolt = 3.0 * math.sin(2 * math.pi * 5.0 * phase) if t >= 1.0 and phase < 0.2 else 0.0
        force = -G + np.array([jolt, jolt, 0.0]) + 0.4 * rng.normal(size=3)
        estimator.imu(ns, EYE, ORIGIN, G, 0.002 * rng.normal(size=3), force)
        snapshots.append(estimator.snapshot(True))
        if k % 3 == 0:
            estimator.odometry(ns, np.array([1.0, 0, 0, 0, 0, 0]) + 0.01 * rng.normal(size=6))
            snapshots.append(estimator.snapshot(True))
        if t >= 1.0:
            queries.append((len(snapshots) - 1, ns + 10_000_000 - estimator.origin))
    snapshots = np.array(snapshots)
    # the prior kept for the odometry sample is the state after the IMU's of its stamp
    size = PlatformEstimator.SNAPSHOT_SIZE
    alike = np.flatnonzero(np.diff(snapshots[:, 0]) == 0.0)[1:]    # the first one starts it
    assert len(alike) > 100
    np.testing.assert_array_equal(snapshots[alike + 1, size + 54:size + 108],
                                  snapshots[alike, size:size + 54])
    rows, at = (np.array(column) for column in zip(*queries))
    smoothed = PlatformEstimator.smoothed_batch(snapshots, rows, at)[1][:, 0]
    filtered = PlatformEstimator.batch_state(snapshots[rows], at)[1][:, 0]
    assert np.abs(smoothed).max() <= np.abs(filtered).max() < 3.0


def test_an_imu_within_its_datasheet_is_weighed_as_gaussian():
    # no noise beyond the datasheet's: the Student-t part is empty, the update the Kalman one
    better = PlatformNoise(accel=0.5, gyro=0.005)
    robust = _bursts(better, accel_noise=0.3)
    gaussian = _bursts(replace(better, imu_outlier_dof=0.0), accel_noise=0.3)
    np.testing.assert_allclose(robust, gaussian, rtol=0.0, atol=1e-12)


def test_a_braking_onset_on_a_vibrating_imu_is_followed():
    # a real deceleration: the wheels show it too, and the estimate follows it
    def reached(noise: PlatformNoise) -> float:
        rows = _bursts(noise, brake_at=3.0)
        return float(rows[np.argmax(rows[:, 2] < -2.0), 0]) - 3.0

    robust = reached(PlatformNoise())
    gaussian = reached(PlatformNoise(imu_outlier_dof=0.0))
    # truth: -2 m/s² at 0.05 s; by the third 30 Hz sample (0.1 s), within one sample of the
    # Gaussian filter.  Measured: 0.100 and 0.067 s (at the linear PSD of 1e4, the default
    # until 2026-12-25: both 0.067 s, overshooting -4 m/s² by 0.6)
    assert robust < 0.1 + 1e-9
    assert robust <= gaussian + 0.035


def test_a_run_after_a_reset_is_not_smoothed_into_the_one_before():
    """
    After a reset the snapshot times start again; the run before keeps its own samples.

    (The monitor resets the filter when time went back.)  No query of the run before may be
    interpolated from the later run's samples, which come at the same times.
    """
    rng = np.random.default_rng(0)
    estimator = PlatformEstimator(PlatformNoise(), G)
    snapshots, queries = [], []

    def drive(sign: float) -> None:
        for k in range(1000):
            t = k / 100.0
            ns = 10 ** 9 + round(t * 1e9)
            if k % 2 == 0:
                twist = np.array([sign * 0.25 * (1 - math.cos(2 * t)), 0, 0, 0, 0, 0])
                estimator.odometry(ns, twist + 0.005 * rng.normal(size=6))
                snapshots.append(estimator.snapshot(True))
            force = -G + np.array([sign * 0.5 * math.sin(2 * t), 0, 0]) + 0.05 * rng.normal(
                size=3)
            estimator.imu(ns + 3_000_000, EYE, ORIGIN, G, 0.002 * rng.normal(size=3), force)
            snapshots.append(estimator.snapshot(True))
            if t > 1.0:
                queries.append((len(snapshots) - 1, ns + 5_000_000 - estimator.origin))
    drive(1.0)
    first, asked = len(snapshots), len(queries)
    estimator.reset()                 # StabilityMonitor._reset_platform, after time went back
    drive(-1.0)
    snapshots = np.array(snapshots)
    assert (np.diff(snapshots[:, 0]) < 0).any()
    rows, at = (np.array(column[:asked]) for column in zip(*queries))
    both = PlatformEstimator.smoothed_batch(snapshots, rows, at)[1]
    alone = PlatformEstimator.smoothed_batch(snapshots[:first], rows, at)[1]
    np.testing.assert_allclose(both, alone, rtol=0, atol=1e-12)
