"""
The node's predicted margin and time to critical (Kalman estimator), over real DDS.

The arms swing with measured velocities; every published ``~/predicted_margin`` is
[φ(h), φ_1(h), …] of the core evaluated at the constant-jerk extrapolation of the monitor's
own estimate (README R9p), ``~/time_to_critical`` the linear extrapolation through φ and φ(h);
with the low-pass estimator neither is published.
"""

from __future__ import annotations

import math

from node_helpers import core, Harness, joint_names, joint_state, odometry, tick
import numpy as np
import pytest
from std_msgs.msg import Float64, Float64MultiArray
from tosm_monitor.core.prediction import extrapolate, time_to_critical

NAMES = joint_names()
HOME = core().robot.posture('home')


def _swing(k: int):
    t = k * 0.01
    phase = 2.0 * math.pi * 0.5 * t + np.arange(len(NAMES))
    return HOME + 0.4 * np.sin(phase), 0.4 * math.pi * np.cos(phase)


def _run(estimator: str):
    h = Harness({'estimator': estimator, 'prediction_horizon': 0.3})
    outputs = []
    try:
        predicted = h.record(Float64MultiArray, 'predicted_margin', lambda m: list(m.data))
        time_left = h.record(Float64, 'time_to_critical', lambda m: m.data)
        for k in range(40):
            q, dq = _swing(k)
            h.send('odom', odometry(tick(k)))
            if h.send_joints(joint_state(tick(k), NAMES, q, dq)):
                outputs.append(h.node.monitor.last_output)
        h.spin_for(0.2)
        return outputs, predicted, time_left
    finally:
        h.close()


def test_predicted_margin_is_published_and_is_the_core_ahead():
    outputs, predicted, time_left = _run('kalman')
    assert len(outputs) >= 20
    assert len(predicted) == len(time_left) == len(outputs)
    evaluator = core()
    for output, message, seconds in zip(outputs, predicted, time_left):
        prediction = output.prediction
        assert prediction is not None and prediction.horizon == 0.3
        np.testing.assert_allclose(message, [prediction.result.margin]
                                   + list(prediction.result.margins), rtol=0, atol=1e-12)
        assert seconds == prediction.time_to_critical or (
            math.isinf(seconds) and math.isinf(prediction.time_to_critical))
        assert seconds == time_to_critical(float(output.result.margin),
                                           float(prediction.result.margin), 0.3, 0.1)
    assert np.isfinite(message).all() and len(message) == evaluator.polygon.n_axes + 1
    # the arms swing: the prediction differs from the present margin
    assert max(abs(m[0] - float(o.result.margin)) for o, m in zip(outputs, predicted)) > 1e-3


def test_prediction_by_hand():
    """extrapolate() is the constant-jerk Taylor step of every state variable."""
    h = 0.25
    q, dq, ddq, dddq = (np.array([0.1, -2.0]), np.array([1.0, 0.5]), np.array([-3.0, 2.0]),
                        np.array([10.0, -4.0]))
    twist, accel, jerk = np.arange(6.0), np.ones(6), np.full(6, -2.0)
    q_h, dq_h, ddq_h, twist_h, accel_h = extrapolate(h, q, dq, ddq, dddq, twist, accel, jerk)
    np.testing.assert_allclose(q_h, q + dq * h + ddq * h ** 2 / 2 + dddq * h ** 3 / 6)
    np.testing.assert_allclose(dq_h, dq + ddq * h + dddq * h ** 2 / 2)
    np.testing.assert_allclose(ddq_h, ddq + dddq * h)
    np.testing.assert_allclose(twist_h, twist + accel * h + jerk * h ** 2 / 2)
    np.testing.assert_allclose(accel_h, accel + jerk * h)
    assert time_to_critical(0.5, 0.3, 0.2, 0.1) == (0.5 - 0.1) / ((0.5 - 0.3) / 0.2)
    assert time_to_critical(0.5, 0.6, 0.2, 0.1) == math.inf     # rising
    assert time_to_critical(0.5, 0.5, 0.2, 0.1) == math.inf     # flat
    assert time_to_critical(0.5, 0.5 - 4e-16, 0.2, 0.1) == math.inf      # rounding: flat
    assert time_to_critical(np.array([0.5]), np.array([0.5 - 4e-16]), 0.2, 0.1)[0] == math.inf
    assert time_to_critical(0.5, 0.5 - 1e-6, 0.2, 0.1) == pytest.approx(0.4 * 0.2 / 1e-6)
    assert time_to_critical(0.05, 0.3, 0.2, 0.1) == 0.0         # already critical
    np.testing.assert_array_equal(time_to_critical(np.array([0.5, 0.05]), np.array([0.3, 0.0]),
                                                   0.2, 0.1), [0.4, 0.0])


def test_no_prediction_with_the_low_pass_estimator():
    outputs, predicted, time_left = _run('lowpass')
    assert len(outputs) >= 20
    assert predicted == [] and time_left == []
    assert all(output.prediction is None for output in outputs)
