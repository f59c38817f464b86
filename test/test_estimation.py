"""
Velocity and acceleration estimates: delay and gain on a sinusoid, irregular sampling, gaps.

The delay of a difference + first-order low-pass stage is measured by fitting the estimate
over whole periods of a slow sinusoid (0.5 Hz, far below every cut-off used) to a cosine
and a sine; the phase lag divided by ω is the delay.  Two references are used:

* the discrete filter's own low-frequency delay: the backward difference lags by Δt/2 and
  y_k = y_{k-1} + α (u_k - y_{k-1}), α = 1 - exp(-x), x = 2π f_c Δt, by Δt / (exp(x) - 1)
  (≈ τ - Δt/2 for small x), i.e. Δt/2 + Δt / expm1(x) per stage;
* ``estimation.filter_delay``, the documented Δt/2 + τ per stage.
"""

import math

import numpy as np
import pytest
from tosm_monitor.estimation import Differentiator, filter_delay, JointMotionEstimator
from tosm_monitor.estimation import LowPass

SIGNAL_HZ = 0.5
OMEGA = 2.0 * math.pi * SIGNAL_HZ
CASES = [(25.0, 0.002), (25.0, 0.01), (10.0, 0.001), (50.0, 0.004)]   # (f_c [Hz], Δt [s])


def _discrete_delay(cutoff_hz, dt, stages):
    return stages * (dt / 2.0 + dt / math.expm1(2.0 * math.pi * cutoff_hz * dt))


def _sinusoid_response(cutoff_hz, times, stages):
    """
    Return (delay [s], gain [-], worst relative error [-]) of stage 1 or 2 on sin(ωt).

    The worst error compares the estimate with the ideal derivative delayed by the fitted
    delay and scaled by the fitted gain, so it measures the distortion left over.
    """
    estimator = JointMotionEstimator(1, cutoff_hz, max_gap=1.0)
    kept_t, kept_y = [], []
    for t in times:
        out = estimator.update(t, np.array([math.sin(OMEGA * t)]))
        if out is not None and t >= 2.0:              # transients long gone (τ ≤ 16 ms)
            kept_t.append(t)
            kept_y.append(out[stages - 1][0])
    t = np.array(kept_t)
    y = np.array(kept_y)
    basis = np.stack([np.cos(OMEGA * t), np.sin(OMEGA * t)], axis=1)
    a, b = np.linalg.lstsq(basis, y, rcond=None)[0]
    if stages == 1:       # ω cos(ω(t - d)) = ω cos(ωd) cos(ωt) + ω sin(ωd) sin(ωt)
        lag, scale = math.atan2(b, a), OMEGA
    else:                 # -ω² sin(ω(t - d)) = ω² sin(ωd) cos(ωt) - ω² cos(ωd) sin(ωt)
        lag, scale = math.atan2(a, -b), OMEGA ** 2
    delay = lag / OMEGA
    gain = math.hypot(a, b) / scale
    ideal = (np.cos(OMEGA * (t - delay)) if stages == 1
             else -np.sin(OMEGA * (t - delay))) * scale * gain
    return delay, gain, float(np.max(np.abs(y - ideal)) / scale)


def _regular_times(dt, duration=12.0):
    return np.arange(round(duration / dt) + 1) * dt


@pytest.mark.parametrize('stages', [1, 2])
@pytest.mark.parametrize('cutoff_hz, dt', CASES)
def test_delay_and_gain_on_a_sinusoid(cutoff_hz, dt, stages):
    delay, gain, error = _sinusoid_response(cutoff_hz, _regular_times(dt), stages)
    assert delay == pytest.approx(_discrete_delay(cutoff_hz, dt, stages), rel=0.005)
    # First-order low-pass gain at ω << ω_c: 1 - (ω τ)²/2 per stage (≤ 0.13 % here).
    assert gain == pytest.approx(1.0, abs=0.003 * stages)
    assert error < 1e-3


@pytest.mark.parametrize('stages', [1, 2])
@pytest.mark.parametrize('cutoff_hz, dt', [(25.0, 0.002), (25.0, 0.01)])
def test_delay_matches_filter_delay(cutoff_hz, dt, stages):
    delay, _, _ = _sinusoid_response(cutoff_hz, _regular_times(dt), stages)
    assert delay == pytest.approx(filter_delay(cutoff_hz, dt, stages), rel=0.02)


@pytest.mark.parametrize('stages', [1, 2])
def test_irregular_sampling_keeps_delay_and_gain(stages):
    rng = np.random.default_rng(7)
    steps = rng.uniform(0.001, 0.003, size=7000)      # mean 2 ms, ±50 % jitter
    times = np.concatenate([[0.0], np.cumsum(steps)])
    times = times[times <= 12.0]
    delay, gain, error = _sinusoid_response(25.0, times, stages)
    assert delay == pytest.approx(_discrete_delay(25.0, 0.002, stages), rel=0.01)
    assert gain == pytest.approx(1.0, abs=0.003 * stages)
    assert error < (2e-3 if stages == 1 else 6e-3)   # jitter noise, doubled by q̈'s 2nd stage


def test_low_pass_is_exact_for_irregular_intervals():
    """A unit step of slope gives 1 - exp(-ω_c (t - t_1)) at every sample, whatever Δt."""
    cutoff_hz = 25.0
    rng = np.random.default_rng(3)
    times = np.concatenate([[0.0, 0.002], 0.002 + np.cumsum(rng.uniform(1e-4, 0.02, 60))])
    diff = Differentiator(1, cutoff_hz)
    assert diff.update(times[0], [0.0]) is None
    assert diff.update(times[1], [0.0])[0] == 0.0
    for t in times[2:]:
        value = diff.update(t, [t - times[1]])[0]     # slope 1 from t_1 on
        expected = -math.expm1(-2.0 * math.pi * cutoff_hz * (t - times[1]))
        assert value == pytest.approx(expected, abs=1e-12)


def test_ramp_gives_exact_velocity_and_zero_acceleration_at_irregular_times():
    rng = np.random.default_rng(5)
    times = np.cumsum(rng.uniform(0.0005, 0.02, 200))
    velocity = np.array([0.7, -1.3, 0.0])
    estimator = JointMotionEstimator(3, 25.0, max_gap=0.05)
    outputs = [estimator.update(t, np.array([0.1, 2.0, -0.5]) + velocity * t) for t in times]
    assert outputs[0] is None and outputs[1] is None
    for dq, ddq in outputs[2:]:
        np.testing.assert_allclose(dq, velocity, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ddq, 0.0, rtol=0, atol=1e-6)


def test_first_estimate_has_no_start_up_transient():
    diff = Differentiator(2, 25.0)
    diff.update(0.0, [1.0, 2.0])
    np.testing.assert_allclose(diff.update(0.01, [1.03, 1.98]), [3.0, -2.0], rtol=1e-12)


def test_warm_up_needs_three_positions_or_two_velocities():
    positions_only = JointMotionEstimator(2, 25.0)
    assert positions_only.update(0.0, np.zeros(2)) is None
    assert positions_only.update(0.002, np.zeros(2)) is None
    assert positions_only.update(0.004, np.zeros(2)) is not None
    measured = JointMotionEstimator(2, 25.0)
    assert measured.update(0.0, np.zeros(2), np.array([0.5, -0.5])) is None
    dq, ddq = measured.update(0.002, np.zeros(2), np.array([0.5, -0.5]))
    np.testing.assert_array_equal(dq, [0.5, -0.5])     # measured velocities, unfiltered
    np.testing.assert_array_equal(ddq, [0.0, 0.0])


def test_measured_velocities_are_differentiated_for_acceleration():
    estimator = JointMotionEstimator(1, 25.0)
    estimator.update(0.0, np.zeros(1), np.array([0.0]))
    _, ddq = estimator.update(0.01, np.zeros(1), np.array([0.02]))
    assert ddq[0] == pytest.approx(2.0, rel=1e-12)     # the first slope, unfiltered


def test_gap_restarts_the_filters():
    dt = 1.0 / 512.0
    max_gap = 64.0 / 512.0                             # exact: comparisons are exact
    estimator = JointMotionEstimator(1, 25.0, max_gap=max_gap)
    t = 0.0
    for k in range(20):
        t = k * dt
        last = estimator.update(t, np.array([3.0 * t]))
    assert last[0][0] == pytest.approx(3.0)
    # A gap of exactly max_gap keeps the filters running ...
    t += max_gap
    assert estimator.update(t, np.array([3.0 * t])) is not None
    # ... a longer one restarts them: the position jump across the gap leaves no trace.
    t += max_gap + dt
    assert estimator.update(t, np.array([10.0])) is None
    assert estimator.update(t + dt, np.array([10.0 - dt])) is None
    dq, ddq = estimator.update(t + 2 * dt, np.array([10.0 - 2 * dt]))
    assert dq[0] == pytest.approx(-1.0, rel=1e-9)
    assert ddq[0] == pytest.approx(0.0, abs=1e-6)


def test_gap_with_measured_velocities_restarts_the_acceleration():
    estimator = JointMotionEstimator(1, 25.0, max_gap=0.1)
    estimator.update(0.0, np.zeros(1), np.array([0.0]))
    estimator.update(0.01, np.zeros(1), np.array([0.0]))
    assert estimator.update(0.2, np.zeros(1), np.array([5.0])) is None   # no 500 rad/s² spike
    _, ddq = estimator.update(0.21, np.zeros(1), np.array([5.0]))
    assert ddq[0] == 0.0


@pytest.mark.parametrize('bad_time', [0.004, 0.003, -1.0])
def test_out_of_order_sample_raises_and_is_ignored(bad_time):
    times = [0.0, 0.002, 0.004, 0.006, 0.008, 0.010]
    reference = JointMotionEstimator(2, 25.0)
    tested = JointMotionEstimator(2, 25.0)
    for k, t in enumerate(times):
        q = np.array([math.sin(10 * t), t * t])
        expected = reference.update(t, q)
        got = tested.update(t, q)
        if expected is None:
            assert got is None
        else:
            # the same samples through the same filters: equal to rounding
            np.testing.assert_allclose(got[0], expected[0], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(got[1], expected[1], rtol=1e-12, atol=1e-12)
        if k == 2:
            with pytest.raises(ValueError, match='not after'):
                tested.update(bad_time, np.array([100.0, 100.0]))


def test_differentiator_rejects_non_increasing_time_without_state_change():
    diff = Differentiator(1, 25.0)
    diff.update(0.0, [0.0])
    diff.update(0.01, [0.01])
    with pytest.raises(ValueError, match='not after'):
        diff.update(0.01, [5.0])
    value = diff.update(0.02, [0.02])
    assert value[0] == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize('cutoff_hz', [0.0, -5.0, math.nan])
def test_cut_off_must_be_positive(cutoff_hz):
    with pytest.raises(ValueError, match='cut-off'):
        Differentiator(1, cutoff_hz)
    with pytest.raises(ValueError, match='cut-off'):
        JointMotionEstimator(1, cutoff_hz)


def test_reset_forgets_all_samples():
    estimator = JointMotionEstimator(1, 25.0)
    for t in (0.0, 0.01, 0.02):
        estimator.update(t, np.array([t]))
    estimator.reset()
    assert estimator.update(0.005, np.array([0.0])) is None     # earlier time accepted
    assert estimator.cutoff_hz == 25.0


# -- LowPass (the IMU acceleration filter) ---------------------------------------------------


def test_low_pass_passes_the_first_sample_and_is_exact_for_irregular_steps():
    cutoff_hz = 25.0
    rng = np.random.default_rng(9)
    times = np.cumsum(rng.uniform(1e-4, 0.02, 50))
    low_pass = LowPass(cutoff_hz)
    np.testing.assert_array_equal(low_pass.update(times[0], [2.0, -1.0]), [2.0, -1.0])
    for t in times[1:]:
        value = low_pass.update(t, [3.0, -1.0])       # a step of +1 on the first component
        decay = math.exp(-2.0 * math.pi * cutoff_hz * (t - times[0]))
        np.testing.assert_allclose(value, [3.0 - decay, -1.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize('cutoff_hz, dt', CASES)
def test_low_pass_delay_on_a_sinusoid(cutoff_hz, dt):
    times = _regular_times(dt)
    low_pass = LowPass(cutoff_hz)
    out = np.array([low_pass.update(t, [math.sin(OMEGA * t)])[0] for t in times])
    keep = times >= 2.0
    t = times[keep]
    basis = np.stack([np.cos(OMEGA * t), np.sin(OMEGA * t)], axis=1)
    a, b = np.linalg.lstsq(basis, out[keep], rcond=None)[0]
    delay = math.atan2(-a, b) / OMEGA           # sin(ω(t - d)) = cos ωd sin ωt - sin ωd cos ωt
    assert delay == pytest.approx(dt / math.expm1(2.0 * math.pi * cutoff_hz * dt), rel=0.005)
    assert math.hypot(a, b) == pytest.approx(1.0, abs=0.003)


def test_low_pass_rejects_bad_times_and_cut_offs():
    low_pass = LowPass(10.0)
    low_pass.update(1.0, [0.0])
    with pytest.raises(ValueError, match='not after'):
        low_pass.update(1.0, [5.0])
    assert low_pass.update(1.5, [0.0])[0] == 0.0
    low_pass.reset()
    assert low_pass.update(0.0, [7.0])[0] == 7.0         # after reset: passes through again
    with pytest.raises(ValueError, match='cut-off'):
        LowPass(0.0)
