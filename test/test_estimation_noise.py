"""
The Kalman joint filter's position noise as the positions show it (``kalman.PositionNoise``).

The filter weighs positions by the configured encoder resolution unless the positions prove
them finer: exact (simulated) positions, or an encoder of more bits than configured.  Cases
with a known answer: an encoder of the configured resolution, moving, must keep the
configured noise; at rest, or stepping one count per sample, nothing is measured; a finer
encoder is weighed by its own noise (within the factor-2 steps); exact positions go to the
floor.  The node's path (``update``) and the replay's (``record`` + ``recorded``) must agree
through a change of the noise, and the estimate must get better for it.
"""

import math

import numpy as np
import pytest
from tosm_monitor.estimation import JointNoise, KalmanJointEstimator
from tosm_monitor.estimation.kalman import NOISE_STEPS, PositionNoise

STEP = 2.0 * math.pi / 2 ** 19          # the configured encoder: 19 bits [rad]
PERIOD_NS = 2_000_000                   # 500 Hz
JOINTS = 6
OMEGA = 2.0 * math.pi * (0.3 + 0.1 * np.arange(JOINTS))   # q⃛ T³ well below 23 bits


def _positions(samples: int, amplitude: float = 0.1, quantum: float = 0.0,
               seed: int = 0) -> np.ndarray:
    """Return (samples, JOINTS) positions of joints swinging, quantised to ``quantum``."""
    t = np.arange(samples)[:, None] * PERIOD_NS * 1e-9
    rng = np.random.default_rng(seed)
    q = 0.4 + amplitude * np.sin(OMEGA * t + rng.uniform(0, 6, JOINTS))
    return np.round(q / quantum) * quantum if quantum else q


def _measure(positions: np.ndarray, window: int = 32) -> PositionNoise:
    noise = PositionNoise([np.arange(JOINTS)], [STEP / math.sqrt(12.0)], [STEP], window)
    for k, q in enumerate(positions):
        noise.add(k * PERIOD_NS * 1e-9, q)
    return noise


def test_an_encoder_of_the_configured_resolution_keeps_its_noise():
    noise = _measure(_positions(1500, quantum=STEP))
    assert noise.measured[0] == pytest.approx(STEP / math.sqrt(12.0), rel=0.25)
    assert noise.steps == [0] and noise.used(0) == noise.configured[0]


@pytest.mark.parametrize('bits, steps', [(21, 1), (23, 3)])
def test_a_finer_encoder_is_weighed_by_its_own_noise(bits, steps):
    """2 and 4 bits finer: σ 4 and 16 times smaller; used: 2 σ̂ rounded to a factor of 2."""
    quantum = 2.0 * math.pi / 2 ** bits
    noise = _measure(_positions(1500, quantum=quantum))
    assert noise.measured[0] == pytest.approx(quantum / math.sqrt(12.0), rel=0.3)
    assert noise.steps[0] in (steps - 1, steps)        # the largest joint's σ̂: at a boundary
    assert 2.0 / math.sqrt(2.0) * noise.measured[0] <= noise.used(0) <= 4.0 * noise.measured[0]


def test_exact_positions_go_to_the_floor():
    noise = _measure(_positions(500))
    assert noise.measured[0] < 0.01 * STEP / math.sqrt(12.0)     # q⃛ T³ of the slow swing
    assert noise.steps == [NOISE_STEPS]
    assert noise.used(0) == pytest.approx(noise.configured[0] * 2.0 ** -NOISE_STEPS)


def test_a_noisier_joint_of_the_class_raises_it():
    """Five encoders 4 bits finer and one of the configured 19 bits: the class stays at 19."""
    fine = _positions(3000, quantum=2.0 * math.pi / 2 ** 23)
    coarse = _positions(3000, quantum=STEP, seed=1)
    positions = np.column_stack([fine[:, :5], coarse[:, 5]])
    noise = _measure(positions)
    assert noise.measured[0] == pytest.approx(STEP / math.sqrt(12.0), rel=0.3)
    assert noise.steps == [0]
    still = np.column_stack([fine[:, :5], np.full(3000, coarse[0, 5])])   # it never moved
    assert _measure(still).steps[0] >= 2


def test_at_rest_or_stepping_one_count_nothing_is_measured():
    rest = np.tile(np.round(0.4 / STEP) * STEP, (2000, JOINTS))
    creep = rest + np.arange(2000)[:, None] * STEP          # one count per sample, exactly
    for positions in (rest, creep):
        noise = _measure(positions)
        assert noise.measured == [None] and noise.steps == [0]


def test_a_gap_keeps_the_measurement():
    noise = _measure(_positions(500))
    noise.reset()
    assert noise.steps == [NOISE_STEPS]
    # the first three samples of the new run give no residual; nothing changes
    for k, q in enumerate(_positions(3, seed=1)):
        assert not noise.add(10.0 + k * PERIOD_NS * 1e-9, q)


def _estimator(window: int) -> KalmanJointEstimator:
    return KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS, noise_window=window)


def test_node_and_replay_agree_through_a_change_of_the_noise():
    positions = _positions(1200)
    online, deferred = _estimator(32), _estimator(32)
    rows = []
    for k, q in enumerate(positions):
        out = online.update(100_000_000_000 + k * PERIOD_NS, q)
        rows.append(None if out is None else out[1].copy())
        deferred.record(100_000_000_000 + k * PERIOD_NS, q)
    assert online.position_noise.steps == deferred.position_noise.steps == [NOISE_STEPS]
    _, _, ddq, ready = deferred.recorded()
    for k, row in enumerate(rows):
        assert (row is not None) == bool(ready[k])
        if row is not None:
            np.testing.assert_allclose(ddq[k], row, rtol=1e-9, atol=1e-9)


def test_exact_positions_give_better_accelerations_once_measured():
    """After the measurement, q̈ of exact positions is much closer to the truth."""
    positions = _positions(2000)
    t = np.arange(2000)[:, None] * PERIOD_NS * 1e-9
    rng = np.random.default_rng(0)
    truth = -0.1 * OMEGA ** 2 * np.sin(OMEGA * t + rng.uniform(0, 6, JOINTS))
    errors = {}
    for window in (0, 32):
        estimator = _estimator(window)
        worst = 0.0
        for k, q in enumerate(positions):
            out = estimator.update(100_000_000_000 + k * PERIOD_NS, q)
            if out is not None and k >= 500:
                worst = max(worst, float(np.abs(out[1] - truth[k]).max()))
        errors[window] = worst
    assert errors[32] < 0.2 * errors[0]
