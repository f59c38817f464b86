"""The platform filter's IMM arithmetic, each backend, against the textbook equations."""

import os
import subprocess
import sys

import numpy as np
import pytest

from tosm_monitor.estimation import imm_kernels
from tosm_monitor.estimation.base_motion import (_accelerometer_h, _GYRO_H, PlatformEstimator,
                                                 PlatformNoise)

N = 24          # six twist components, rows ν, ν̇, ν̈, bias
BACKENDS = ['numba', 'numpy'] if imm_kernels.numba_available() else ['numpy']


@pytest.fixture(params=BACKENDS)
def kernels(request) -> imm_kernels.Backend:
    """Each backend available here (numba's with numba installed, numpy's always)."""
    return imm_kernels.backend(request.param)


def test_the_compiled_backend_fuses_the_imu_and_numpy_odometry_alone():
    assert imm_kernels.choose(False) == 'numpy'
    assert imm_kernels.choose(True) == ('numba' if imm_kernels.numba_available() else 'numpy')
    with pytest.raises(ValueError, match='unknown IMM backend'):
        imm_kernels.backend('fortran')


def _models(rng, m: int, n: int = N):
    """Return random states (m, n), SPD covariances (m, n, n) and probabilities (m,)."""
    a = rng.standard_normal((m, n, n))
    ps = a @ np.swapaxes(a, 1, 2) / n + 0.1 * np.eye(n)
    mu = rng.uniform(0.1, 1.0, m)
    return rng.standard_normal((m, n)), ps, mu / mu.sum()


def _transition(t: float, n: int = N) -> np.ndarray:
    """Return F(t): per component ν += t ν̇ + t²/2 ν̈, ν̇ += t ν̈; the bias stays."""
    block = np.eye(4)
    block[0, 1] = block[1, 2] = t
    block[0, 2] = t * t / 2.0
    return np.kron(np.eye(n // 4), block)


def _gaussian_update(x, p, h, z, r):
    """Return the Kalman update (x, P) and the log-likelihood of one model (dense numpy)."""
    s = h @ p @ h.T + np.diag(r)
    k = p @ h.T @ np.linalg.inv(s)
    e = z - h @ x
    log_like = -0.5 * (e @ np.linalg.solve(s, e) + np.linalg.slogdet(s)[1])
    return x + k @ e, p - k @ h @ p, log_like


@pytest.mark.parametrize('m', [1, 8])
def test_predict_is_mixing_then_f_p_ft_plus_q(kernels, m):
    rng = np.random.default_rng(m)
    xs, ps, mu = _models(rng, m)
    switching = rng.uniform(0.05, 1.0, (m, m))
    switching /= switching.sum(axis=1, keepdims=True)
    q = _models(rng, m)[1] * 1e-3
    t = 0.013
    got_x, got_p, got_mu = kernels.predict(xs, ps, mu, switching, t, q)
    if m > 1:
        c = mu @ switching
        w = mu[:, None] * switching / c                   # w[i, j]
        mixed = w.T @ xs
        start = np.array([sum(w[i, j] * (ps[i] + np.outer(xs[i] - mixed[j], xs[i] - mixed[j]))
                              for i in range(m)) for j in range(m)])
    else:
        c, mixed, start = mu, xs, ps
    f = _transition(t)
    np.testing.assert_allclose(got_mu, c, rtol=1e-12)
    np.testing.assert_allclose(got_x, mixed @ f.T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_p, f @ start @ f.T + q, rtol=1e-10, atol=1e-12)
    assert got_x is not xs and got_p is not ps          # the inputs are left as they are
    np.testing.assert_array_equal(kernels.predict(xs, ps, mu, switching, t, q)[1], got_p)


@pytest.mark.parametrize('h', [_GYRO_H, _accelerometer_h(np.array([0.1, 0.4, 1.2])),
                               np.random.default_rng(5).standard_normal((6, N))],
                         ids=['gyro', 'accelerometer', 'dense 6 x 24'])
def test_update_is_the_kalman_update_and_the_likelihood_weighs_the_models(kernels, h):
    rng = np.random.default_rng(len(h))
    xs, ps, mu = _models(rng, 8)
    z = rng.standard_normal(len(h))
    r = rng.uniform(0.01, 0.1, len(h))
    got_x, got_p, got_mu = kernels.update(xs, ps, mu, h, z, r, r, 0.0, 3, True)
    expected = [_gaussian_update(xs[m], ps[m], h, z, r) for m in range(8)]
    for m, (x, p, _) in enumerate(expected):
        np.testing.assert_allclose(got_x[m], x, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(got_p[m], p, rtol=1e-9, atol=1e-11)
        np.testing.assert_array_equal(got_p[m], got_p[m].T)   # symmetrised
    like = np.array([e[2] for e in expected])
    weighted = mu * np.exp(like - like.max())
    np.testing.assert_allclose(got_mu, weighted / weighted.sum(), rtol=1e-10)
    kept = kernels.update(xs, ps, mu, h, z, r, r, 0.0, 3, False)[2]
    np.testing.assert_array_equal(kept, mu)                  # weigh=False: μ stays
    assert not np.shares_memory(got_x, xs) and not np.shares_memory(got_p, ps)


def test_the_pinned_blocks_are_the_full_filter_of_unit_rows_while_independent():
    """
    The pinned filter's blocks are numpy's ``predict`` and ``update`` on the whole matrices.

    ``pinned_predict`` and ``pinned_update`` (odometry alone) run block by block.

    A covariance of six independent blocks measured at one row of each block (ν or ν̇), as
    odometry alone keeps it, over steps of several intervals: the same state and covariance (to
    rounding: each of the full products' sums has one nonzero term per block), the textbook
    update, and P stays block-diagonal.  An S not positive or a P not finite: None, for the
    general update to answer (which makes the state not finite: the filter restarts).
    """
    rng = np.random.default_rng(4)
    general = imm_kernels.backend('numpy')
    blocks = np.array([a @ a.T + 0.1 * np.eye(4) for a in rng.standard_normal((6, 4, 4))])
    noise = np.array([a @ a.T * 1e-3 for a in rng.standard_normal((6, 4, 4))])
    q = np.zeros((N, N))
    for c in range(6):
        q[4 * c:4 * c + 4, 4 * c:4 * c + 4] = noise[c]
    xb = rng.standard_normal((6, 4))
    x, p = xb.reshape(1, N), _full(blocks)[None]
    for t, row in ((0.02, 0), (0.013, 1), (0.1, 0)):
        h = np.eye(N)[4 * np.arange(6) + row]
        xb, blocks = imm_kernels.pinned_predict(xb, blocks, t, noise)
        x, p, _ = general.predict(x, p, np.ones(1), np.eye(1), t, q[None])
        np.testing.assert_allclose(xb.reshape(1, N), x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(_full(blocks)[None], p, rtol=1e-13, atol=1e-13)
        z, r = rng.standard_normal(6), rng.uniform(1e-4, 1e-2, 6)
        x_expected, p_expected, _ = _gaussian_update(x[0], p[0], h, z, r)
        xb, blocks = imm_kernels.pinned_update(xb, blocks, row, z, r)
        x, p, _ = general.update(x, p, np.ones(1), h, z, r, r, 0.0, 3, False)
        np.testing.assert_allclose(xb.reshape(1, N), x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(_full(blocks)[None], p, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(xb.ravel(), x_expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(_full(blocks), p_expected, rtol=1e-9, atol=1e-12)
    z, r = rng.standard_normal(6), rng.uniform(1e-4, 1e-2, 6)
    broken = blocks.copy()
    broken[2, 0, 0] = -1.0                                    # a negative variance
    assert imm_kernels.pinned_update(xb, broken, 0, z, r) is None
    overflowed = blocks.copy()
    overflowed[0, 3, 3] = np.inf          # a row not measured: ``update``'s state is NaN
    assert not np.isfinite(general.update(
        x, _full(overflowed)[None], np.ones(1), h, z, r, r, 0.0, 3, False)[0]).all()
    assert imm_kernels.pinned_update(xb, overflowed, 0, z, r) is None


def _full(blocks: np.ndarray) -> np.ndarray:
    """Return the block-diagonal (24, 24) matrix of six blocks (6, 4, 4)."""
    p = np.zeros((N, N))
    for c, block in enumerate(blocks):
        p[4 * c:4 * c + 4, 4 * c:4 * c + 4] = block
    return p


def test_robust_variance_follows_small_innovations_and_discounts_jolts(kernels):
    gaussian, excess, a = 1e-4, 9e-4, 2e-4
    # excess 0: Gaussian; dof large: λ -> 1 (the plain variance)
    assert kernels.robust_variance(1.0, a, gaussian, 0.0, 4.0, 3) == pytest.approx(gaussian)
    assert kernels.robust_variance(1e-4, a, gaussian, excess, 1e9, 3) == pytest.approx(
        gaussian + excess, rel=1e-6)
    agreeing = kernels.robust_variance(0.0, a, gaussian, excess, 4.0, 3)
    assert gaussian + excess / ((4.0 + 1.0) / 4.0) <= agreeing <= gaussian + excess
    far = [kernels.robust_variance(e2, a, gaussian, excess, 4.0, 3)
           for e2 in (1e-2, 1e-1, 1.0)]
    assert far[0] < far[1] < far[2]                         # weighed down as far as it is off
    assert far[2] > 100 * (gaussian + excess)
    # in the update: a channel beyond its Gaussian part is weighed by the robust variance
    rng = np.random.default_rng(3)
    xs, ps, mu = _models(rng, 2)
    ps *= 1e-4                     # a prediction as certain as the sensor
    h, z = _GYRO_H, xs[:, 20].mean() + np.array([0.0, 0.0, 1.0])
    r, g = np.full(3, gaussian + excess), np.full(3, gaussian)
    robust = kernels.update(xs, ps, mu, h, z, r, g, 4.0, 3, True)
    plain = kernels.update(xs, ps, mu, h, z, r, g, 0.0, 3, True)
    moved = [np.abs(out[0] - xs)[:, 20].max() for out in (robust, plain)]
    assert moved[0] < 0.1 * moved[1]                         # the jolt is not followed


def test_imu_update_is_the_gyro_then_the_accelerometer_at_the_updated_rates(kernels):
    rng = np.random.default_rng(11)
    xs, ps, mu = _models(rng, 8)
    position = np.array([0.0, 0.4, 1.2])
    accel_h = _accelerometer_h(position)
    gyro, specific = rng.standard_normal(3), rng.standard_normal(3) + [0.0, 0.0, 9.81]
    gyro_r, accel_r = np.full(3, 4e-6), np.full(3, 4e-4)
    got = kernels.imu_update(xs, ps, mu, _GYRO_H, gyro, gyro_r, gyro_r, 0.0, accel_h,
                             specific, position, accel_r, accel_r, 0.0, 3, True)
    after = kernels.update(xs, ps, mu, _GYRO_H, gyro, gyro_r, gyro_r, 0.0, 3, True)
    combined = (after[2] @ after[0]).reshape(6, 4)[:, 0]
    v, w = combined[:3], combined[3:]
    z = specific - np.cross(w, np.cross(w, position)) - np.cross(w, v)
    expected = kernels.update(*after, accel_h, z, accel_r, accel_r, 0.0, 3, True)
    for g, e in zip(got, expected):
        np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-14)
    # without a gyro: the accelerometer alone, at the prior's rates
    alone = kernels.imu_update(xs, ps, mu, _GYRO_H[:0], np.zeros(0), np.zeros(0),
                               np.zeros(0), 0.0, accel_h, specific, position, accel_r,
                               accel_r, 0.0, 3, True)
    combined = (mu @ xs).reshape(6, 4)[:, 0]
    v, w = combined[:3], combined[3:]
    z = specific - np.cross(w, np.cross(w, position)) - np.cross(w, v)
    expected = kernels.update(xs, ps, mu, accel_h, z, accel_r, accel_r, 0.0, 3, True)
    for g, e in zip(alone, expected):
        np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-14)


def test_imu_step_is_predict_then_imu_update(kernels):
    rng = np.random.default_rng(12)
    xs, ps, mu = _models(rng, 8)
    switching = rng.uniform(0.05, 1.0, (8, 8))
    switching /= switching.sum(axis=1, keepdims=True)
    q = np.stack([_transition(0.005) @ np.diag(rng.uniform(0.0, 1e-3, N))
                  @ _transition(0.005).T for _ in range(8)])
    position = np.array([0.0, 0.4, 1.2])
    gyro, specific = rng.standard_normal(3), rng.standard_normal(3) + [0.0, 0.0, 9.81]
    gyro_r, accel_r = np.full(3, 4e-6), np.full(3, 4e-4)
    imu = (_GYRO_H, gyro, gyro_r, gyro_r, 4.0, _accelerometer_h(position), specific, position,
           accel_r, accel_r / 2.0, 4.0, 3, True)
    got = kernels.imu_step(xs, ps, mu, switching, 0.005, q, *imu)
    prior = kernels.predict(xs, ps, mu, switching, 0.005, q)
    expected = prior + kernels.imu_update(*prior, *imu)
    assert len(got) == 6
    for g, e in zip(got, expected):            # the same loops in the same order
        np.testing.assert_allclose(g, e, rtol=1e-13, atol=1e-15)


def _noise_state(channels_groups=(0, 0, 1)):
    """Return a measured noise's state (last, counts, level) and its sheet and groups."""
    sheet = np.array([[4e-6, 4e-6, 9e-6], [4e-10, 4e-10, 9e-10], [3.6e-5, 3.6e-5, 8.1e-5]])
    return (np.zeros((2, 3)), np.zeros(2, dtype=np.int64), np.zeros(3), sheet,
            np.array(channels_groups, dtype=np.int64))


def test_measured_variance_is_the_mean_squared_second_difference(kernels):
    rng = np.random.default_rng(21)
    samples = rng.standard_normal((14, 3)) * [0.01, 0.02, 0.03]
    last, counts, level, sheet, groups = _noise_state()
    window, expected_level, got = 5, None, []
    for k, sample in enumerate(samples):
        got.append(kernels.measured_variance(sample, last, counts, level, sheet, groups,
                                             window))
        if k >= 2:                # per group: the mean squared second difference / 6
            d2 = (samples[k] - 2 * samples[k - 1] + samples[k - 2]) ** 2
            shown = np.array([d2[:2].mean(), d2[2]]) / 6.0
            n = min(k - 1, window)
            expected_level = shown if expected_level is None else (
                expected_level + (shown - expected_level) / n)
            np.testing.assert_allclose(level[:2], expected_level, rtol=1e-13)
            np.testing.assert_allclose(got[-1], np.maximum(expected_level[groups], sheet[1]),
                                       rtol=1e-13)
        else:                     # fewer than three samples: the datasheet's
            np.testing.assert_array_equal(got[-1], sheet[0])
    assert counts.tolist() == [2, 12]
    counts[0] = 0                 # a gap: the second differences start afresh, the level stays
    before = level.copy()
    for sample in (samples[0], samples[5]):
        np.testing.assert_allclose(kernels.measured_variance(
            sample, last, counts, level, sheet, groups, window),
            np.maximum(before[groups], sheet[1]), rtol=1e-13)
    np.testing.assert_array_equal(level, before)
    quiet = np.zeros(3)           # a sensor better than its datasheet: down to the floor
    for _ in range(200):
        floor = kernels.measured_variance(quiet, last, counts, level, sheet, groups, window)
    np.testing.assert_allclose(floor, sheet[1], rtol=1e-12)
    np.testing.assert_array_equal(kernels.measured_variance(
        samples[0], *_noise_state()[:3], sheet, groups, 0), sheet[0])     # window 0: never
    last, counts, level = _noise_state()[:3]
    for sample in (samples[0], samples[1], np.full(3, np.nan), samples[2]):
        nan = kernels.measured_variance(sample, last, counts, level, sheet, groups, window)
    assert np.isnan(nan).all()    # a NaN level stays NaN (not the floor)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_gravity_turns_at_the_rate_less_the_gyro_bias_then_blends(kernels):
    rng = np.random.default_rng(22)
    xs, _, mu = _models(rng, 8)
    combined = (mu @ xs).reshape(6, 4)
    g = np.array([0.0, 1.7, -9.66])
    rotation = _rotation_z(0.3)
    gyro, dt = np.array([0.2, -0.1, 0.5]), 0.01
    rate = rotation @ gyro - combined[3:, 3]               # the gyro less its bias, in B

    def turned(rate):             # g fixed in the world: in B it turns at -ω
        angle = -rate * dt
        theta = np.linalg.norm(angle)
        k = np.array([[0, -angle[2], angle[1]], [angle[2], 0, -angle[0]],
                      [-angle[1], angle[0], 0]]) / theta
        return (np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k) @ g
    observed = np.array([0.1, 1.6, -9.67])
    got = kernels.gravity(g, observed, 0.0, dt, rotation, gyro, True, xs, mu)
    np.testing.assert_allclose(got, turned(rate), rtol=1e-12)
    np.testing.assert_allclose(kernels.gravity(g, observed, 0.25, dt, rotation, gyro, True, xs,
                                               mu), 0.75 * turned(rate) + 0.25 * observed,
                               rtol=1e-12)
    np.testing.assert_allclose(kernels.gravity(g, observed, 0.0, dt, rotation, gyro, False,
                                               xs, mu), turned(combined[3:, 0]), rtol=1e-12)
    still = np.zeros_like(xs)     # no rotation: as it was
    np.testing.assert_array_equal(kernels.gravity(g, observed, 0.0, dt, rotation, gyro * 0,
                                                  True, still, mu), g)


def test_switching_is_each_mode_groups_markov_chain_and_q_its_powers_of_t(kernels):
    rates, t = np.array([0.5, 2.0]), 0.013
    settled = 1.0 - np.exp(-t * rates.sum())
    group = np.array([[1.0 - 0.2 * settled, 0.2 * settled], [0.8 * settled, 1 - 0.8 * settled]])
    switching = kernels.switching(t, rates, 8)
    np.testing.assert_allclose(switching, np.kron(np.kron(group, group), group), rtol=1e-13)
    np.testing.assert_allclose(switching.sum(axis=1), 1.0, rtol=1e-14)
    rng = np.random.default_rng(24)
    factor = rng.uniform(0.0, 1.0, (8, N, N))
    power = rng.integers(0, 6, (N, N))
    np.testing.assert_allclose(kernels.process_noise(t, factor, power), factor * t ** power,
                               rtol=1e-14)


@pytest.mark.parametrize('has_gyro', [True, False])
def test_imu_sample_is_gravity_and_measured_noise_then_imu_step(kernels, has_gyro):
    rng = np.random.default_rng(23)
    xs, ps, mu = _models(rng, 8)
    rates, t = np.array([0.5, 2.0]), 0.005
    factor = rng.uniform(0.0, 1e-3, (8, N, N))
    power = rng.integers(0, 6, (N, N))
    q = kernels.process_noise(t, factor, power)
    q = (q + np.swapaxes(q, 1, 2)) / 2.0
    factor = q / t ** power                   # Q(t) symmetric
    position, rotation = np.array([0.0, 0.4, 1.2]), _rotation_z(0.4)
    gravity, observed = np.array([0.0, 0.1, -9.81]), np.array([0.05, 0.12, -9.8])
    gyro, force = rng.standard_normal(3), rng.standard_normal(3) + [0.0, 0.0, 9.81]
    gyro_h = _GYRO_H if has_gyro else _GYRO_H[:0]
    accel_sheet = np.array([[4e-4] * 3, [4e-8] * 3, [3.6e-3] * 3])
    sheet = np.stack([accel_sheet, _noise_state()[3]])
    groups = np.array([[0, 0, 0], [0, 0, 1]], dtype=np.int64)
    last = rng.standard_normal((2, 2, 3)) * 0.01
    counts = np.array([[2, 9], [2, 9]], dtype=np.int64)     # settled (known = 8)
    level = np.abs(rng.standard_normal((2, 3))) * 1e-4
    state = (last.copy(), counts.copy(), level.copy())
    got = kernels.imu_sample(xs, ps, mu, t, rates, factor, power, gravity, observed, 0.1,
                             0.005, rotation, position, gyro, has_gyro, force, gyro_h,
                             _accelerometer_h(position), *state, sheet, groups, 20, 8, 4.0, 3)
    g = kernels.gravity(gravity, observed, 0.1, 0.005, rotation, gyro, has_gyro, xs, mu)
    accel_r = kernels.measured_variance(rotation @ force, last[0], counts[0], level[0],
                                        sheet[0], groups[0], 20)
    gyro_r = (kernels.measured_variance(rotation @ gyro, last[1], counts[1], level[1],
                                        sheet[1], groups[1], 20) if has_gyro else np.zeros(0))
    expected = kernels.imu_step(xs, ps, mu, kernels.switching(t, rates, 8), t,
                                kernels.process_noise(t, factor, power), gyro_h,
                                rotation @ gyro, gyro_r, sheet[1, 2], 4.0 if has_gyro else 0.0,
                                _accelerometer_h(position), rotation @ force + g, position,
                                accel_r, sheet[0, 2], 4.0, 3, True)
    assert len(got) == 7
    for a, b in zip(got, expected + (g,)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    for a, b in zip(state, (last, counts, level)):          # the noise's state moved alike
        np.testing.assert_allclose(a, b, rtol=1e-13)
    if not has_gyro:
        np.testing.assert_array_equal(state[0][1], last[1])   # the gyro's untouched
    got = kernels.imu_sample(xs, ps, mu, t, rates, factor, power, gravity, observed, -1.0,
                             0.005, rotation, position, gyro, has_gyro, force, gyro_h,
                             _accelerometer_h(position), *state, sheet, groups, 20, 8, 4.0, 3)
    np.testing.assert_array_equal(got[6], gravity)           # blend < 0: gravity as it was


def _platform_run(backend: str, samples: int = 600) -> np.ndarray:
    """Return the platform filter's estimates (n, 4, 6) along a drive, turn and a jolt."""
    rng = np.random.default_rng(0)
    estimator = PlatformEstimator(PlatformNoise(imu_noise_window=20), np.array([0, 0, -9.81]),
                                  backend=backend)
    position = np.array([0.0, 0.4, 1.2])
    out = []
    for k in range(samples):
        t = k * 0.005
        surge, yaw = np.clip(t - 0.5, 0.0, 1.0), 0.5 * np.sin(2.0 * t)
        ns = 10 ** 9 + k * 5_000_000
        if k % 4 == 0:
            estimator.odometry(ns, np.array([surge, 0, 0, 0, 0, yaw])
                               + 0.005 * rng.standard_normal(6))
        force = np.array([float(0.5 < t < 1.5), 0.0, 9.81]) + 0.02 * rng.standard_normal(3)
        if k == 300:
            force[0] += 5.0                                  # a jolt of the mount
        estimator.imu(ns, np.eye(3), position, np.array([0, 0, -9.81]),
                      np.array([0, 0, yaw]) + 0.002 * rng.standard_normal(3), force)
        out.append(np.array(estimator.saved().x))
    return np.array(out)


def test_the_backends_give_the_same_platform_estimates():
    if 'numba' not in BACKENDS:
        pytest.skip('numba is not installed: one backend only')
    compiled, plain = _platform_run('numba'), _platform_run('numpy')
    assert np.abs(compiled[:, 1]).max() > 0.5                # it did accelerate
    np.testing.assert_allclose(plain, compiled, rtol=1e-8, atol=1e-9)


def test_a_filter_fed_any_array_layout_compiles_nothing_after_the_warm_up():
    # pinocchio's rotations are F-ordered, a caller may pass lists or integers: a compile at
    # a sample would stall the node's callback for seconds
    if 'numba' not in BACKENDS:
        pytest.skip('numba is not installed')
    imm_kernels.backend('numba')
    signatures = {name: len(getattr(imm_kernels, name).signatures)
                  for name in imm_kernels._LOOPS}
    estimator = PlatformEstimator(PlatformNoise(), np.array([0, 0, -9.81]), backend='numba')
    rotation = np.asfortranarray(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    estimator.imu(10 ** 9, rotation, [0, 0.4, 1.2], [0, 0, -10], [0, 0, 0], [0, 0, 10])
    for k in range(1, 40):
        ns = 10 ** 9 + k * 5_000_000 + (7 if k % 3 else 0)
        if k % 4 == 1:
            estimator.odometry(ns, np.zeros(6))
        gravity = None if k % 5 == 0 else np.array([0, 0, -10])            # integers
        gyro = None if k % 7 == 0 else [0.0, 0.0, 0.1]
        estimator.imu(ns - (2_000_000 if k == 9 else 0), rotation, np.array([0.0, 0.4, 1.2]),
                      gravity, gyro, np.array([0.1, 0.0, 9.8], dtype=np.float32))
    assert estimator.finite and not estimator._state.pinned      # the fast path ran
    assert {name: len(getattr(imm_kernels, name).signatures)
            for name in imm_kernels._LOOPS} == signatures


def _imports_numba(code: str, **env: str) -> bool:
    """Return whether a fresh interpreter running ``code`` has imported numba."""
    script = code + '\nimport sys\nprint("numba" in sys.modules)'
    out = subprocess.run([sys.executable, '-c', script], env={**os.environ, **env},
                         capture_output=True, text=True, check=True)
    return out.stdout.split()[-1] == 'True'


def test_numba_is_imported_only_by_a_filter_that_fuses_an_imu():
    odometry_only = ('import numpy as np\n'
                     'import tosm_monitor.monitor, tosm_monitor.offline.replay\n'
                     'from tosm_monitor.estimation.base_motion import PlatformEstimator, '
                     'PlatformNoise\n'
                     'from tosm_monitor.estimation import imm_kernels\n'
                     'PlatformEstimator(PlatformNoise(), np.zeros(3), '
                     'backend=imm_kernels.choose(False))')
    assert not _imports_numba(odometry_only)         # its ~100 MB not paid without an IMU
    with_imu = odometry_only.replace('choose(False)', 'choose(True)')
    assert not _imports_numba(with_imu, TOSM_MONITOR_IMM='numpy')
    if 'numba' in BACKENDS:
        assert _imports_numba(with_imu)


def test_a_model_ruled_out_stays_out_and_the_others_are_weighed(kernels):
    # μ = 0 for the model that fits best, by more than exp's range: μ_m L_m / Σ μ L is the
    # possible models' own weighing (scaled by the best of them, not by the impossible one)
    rng = np.random.default_rng(5)
    xs, ps, mu = _models(rng, 4)
    h, r = np.eye(N)[[0, 4, 8]], np.full(3, 1e-6)     # the linear velocity
    z = xs[0] @ h.T                                    # model 0 fits exactly; the others far
    xs[1:, [0, 4, 8]] += 100.0
    mu = np.array([0.0, 0.5, 0.3, 0.2])
    with np.errstate(divide='raise', over='raise', invalid='raise'):    # underflow is 0
        got = kernels.update(xs, ps, mu, h, z, r, r, 0.0, 3, True)[2]
    like = np.array([_gaussian_update(xs[m], ps[m], h, z, r)[2] for m in range(4)])
    assert like[0] - like[1:].max() > 800.0            # beyond exp's range
    weighted = mu[1:] * np.exp(like[1:] - like[1:].max())
    np.testing.assert_allclose(got, np.concatenate([[0.0], weighted / weighted.sum()]),
                               rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize('coupled', [False, True])
def test_an_s_not_positive_definite_leaves_that_model_not_finite(kernels, coupled):
    # P has lost positive definiteness (no Joseph form; a second reader's harsh fuzzing):
    # numba's Cholesky factor of S gives NaN, and numpy's backend the same (it gave a finite
    # update of no meaning, or LinAlgError out of the filter where S was singular): the
    # filter is not finite and the monitor restarts it.  Model 0 broken, model 1 fine.
    rng = np.random.default_rng(7)
    xs, ps, mu = _models(rng, 2)
    h = np.eye(N)[[0, 4, 8]]                   # v_x, v_y, v_z
    if coupled:                                # S not diagonal: numpy's dense path
        h[0, 4] = 1.0
    indefinite = ps.copy()                     # cov(v_x, v_y) beyond both variances
    indefinite[0, 0, 4] = indefinite[0, 4, 0] = 5.0 * max(ps[0, 0, 0], ps[0, 4, 4])
    singular = ps.copy()                       # S = 0: nothing measured has a variance
    singular[0, :, [0, 4, 8]] = singular[0, [0, 4, 8], :] = 0.0
    for p, r in ((indefinite, np.full(3, 1e-4)), (singular, np.zeros(3))):
        with np.errstate(all='ignore'):
            x = kernels.update(xs, p, mu, h, np.ones(3), r, r, 0.0, 3, False)[0]
        assert not np.isfinite(x[0]).all() and np.isfinite(x[1]).all()


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_gyro_spike_that_rules_models_out_leaves_the_filter_finite(backend):
    # a 3 rad/s yaw-rate spike at rest with Gaussian IMU noise (no measured noise, so no
    # Student-t): the gyro's update leaves one model possible (the others' probabilities
    # underflow to 0), and the accelerometer's likelihoods favour one of those by more than
    # exp's range.  Found by a second reader's fuzzing: numba's default error model raised
    # ZeroDivisionError out of the filter; weighed by the best model of them all, 0 · inf made
    # every probability NaN and the monitor restarted the filter.
    estimator = PlatformEstimator(PlatformNoise(imu_noise_window=0), np.array([0, 0, -9.81]),
                                  backend=backend)
    with np.errstate(all='ignore'):
        for k in range(21):
            ns = 10 ** 9 + k * 5_000_000
            if k % 4 == 0:
                estimator.odometry(ns, np.zeros(6))
            estimator.imu(ns, np.eye(3), np.array([0.3, 0.1, 0.2]), np.array([0, 0, -9.81]),
                          np.array([0.0, 0.0, 3.0 if k == 20 else 0.0]), np.array([0, 0, 9.81]))
            assert estimator.finite, k
    mu = estimator._state.mu
    assert mu.sum() == pytest.approx(1.0) and (mu >= 0.0).all()
