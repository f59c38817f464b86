"""
``~/state``: one stamped message per cycle with everything of that cycle (issue 11, item 2).

In-process (``node_helpers.Harness``), every value of every ``~/state`` is checked against
the core on the state of its stamp and against the separate topics of the same cycle; with
the Kalman estimator the predicted values equal ``~/predicted_margin`` and
``~/time_to_critical`` of that cycle, with the low-pass estimator they are NaN.  Over DDS, in
separate processes, a consumer that keeps only the newest message (depth 1, spun late) still
gets every value of a cycle together, and the ``sequence`` value tells it how many cycles it
missed: the two things a consumer pairing separate topics could not do.
"""

from __future__ import annotations

import math
import sys
import time

from node_helpers import core, expected_result, Harness, joint_names, joint_state, key
from node_helpers import odometry, tick
import numpy as np
import pytest
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from test_node import _process_and_probe, PARAMS
from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.ros import outputs

NAMES = joint_names()
HOME = core().robot.posture('home')
N_AXES = core().polygon.n_axes
SCALARS = len(outputs.STATE_SCALARS)
NODE = '/tosm_monitor'


def _values(msg: JointState) -> dict:
    return dict(zip(msg.name, msg.position))


def _assert_state_is_the_core(msg: JointState, q, dq, evaluator=None) -> None:
    """Every value of one ``~/state`` against the core on the state it names by its stamp."""
    evaluator = evaluator or core()
    result = expected_result(q, dq, evaluator=evaluator)
    assert msg.header.frame_id == 'base_link'
    assert list(msg.name) == outputs.state_names(N_AXES)
    assert len(msg.position) == SCALARS + 3 * N_AXES
    assert len(msg.velocity) == 0 and len(msg.effort) == 0
    v = _values(msg)
    position = np.asarray(msg.position)
    assert v['margin'] == pytest.approx(float(result.margin), rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(position[SCALARS:SCALARS + N_AXES], result.margins, rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(position[SCALARS + N_AXES:SCALARS + 2 * N_AXES], result.tom,
                               rtol=1e-12, atol=1e-9)
    # the critical axis by its value (two axes can be within 1e-12 of each other)
    axis = int(v['critical_axis'])
    assert axis == v['critical_axis'] and 1 <= axis <= N_AXES
    assert v[f'axis_{axis}.margin'] == v['margin']
    start, end = evaluator.polygon.edge(axis - 1)
    np.testing.assert_allclose([v['critical_axis.start_x'], v['critical_axis.start_y'],
                                v['critical_axis.end_x'], v['critical_axis.end_y']],
                               [start[0], start[1], end[0], end[1]], rtol=0, atol=1e-12)
    np.testing.assert_allclose([v['zmp.x'], v['zmp.y'], v['zmp.z'], v['zmp.distance']],
                               [*result.zmp, float(result.zmp_distance)], rtol=1e-12,
                               atol=1e-12)
    assert v['alarm_level'] in (0.0, 1.0, 2.0)


def test_state_layout_names_every_value():
    names = outputs.state_names(4)
    assert names[:SCALARS] == list(outputs.STATE_SCALARS)
    assert names[SCALARS:SCALARS + 4] == [f'axis_{i}.margin' for i in range(1, 5)]
    assert names[SCALARS + 4:SCALARS + 8] == [f'axis_{i}.tip_over_moment' for i in range(1, 5)]
    assert names[SCALARS + 8:] == [f'axis_{i}.predicted_margin' for i in range(1, 5)]
    assert len(set(names)) == len(names)


def test_state_bytes_decode_alike_in_rclpy_and_rosbags():
    """The pre-serialised ~/state: exact CDR, the filled stamp and values, nothing else."""
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import get_typestore, Stores
    messages = outputs.CycleMessages('base_link', N_AXES)
    result = expected_result(HOME + 0.1, np.full(len(NAMES), 0.2))
    stamp = outputs.Time(sec=1_700_000_123, nanosec=987_654_321)
    messages.fill_state(result, AlarmLevel.WARN, (0.3, 0.1), 42, stamp)
    data = messages.state
    via_rclpy = deserialize_message(data, JointState)
    via_rosbags = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(
        data, 'sensor_msgs/msg/JointState')            # strict: refuses stray bytes
    for msg in (via_rclpy, via_rosbags):
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_123, 987_654_321)
        assert msg.header.frame_id == 'base_link'
        assert list(msg.name) == outputs.state_names(N_AXES)
        assert len(msg.velocity) == len(msg.effort) == 0
        v = dict(zip(msg.name, msg.position))
        assert (v['sequence'], v['alarm_level'], v['warn_threshold']) == (42, 1, 0.3)
        assert v['margin'] == float(result.margin)
        np.testing.assert_array_equal(msg.position[SCALARS:SCALARS + N_AXES], result.margins)
        assert math.isnan(v['predicted.margin'])


def test_state_carries_the_whole_cycle_low_pass():
    h = Harness()                       # FAST: the low-pass estimator, no prediction
    try:
        states = h.record(JointState, 'state')
        rng = np.random.default_rng(3)
        sent = {}
        dq = np.linspace(-0.3, 0.3, len(NAMES))
        for k in range(15):
            q = HOME + rng.uniform(-0.5, 0.5, len(NAMES))
            sent[tick(k)] = q
            h.send_state(k, q, dq)
        assert h.spin_until(lambda: len(states) == len(h.zmp))
        thresholds = (h.node.monitor.alarm.warn, h.node.monitor.alarm.critical)
    finally:
        h.close()
    assert len(states) == 14                        # the first joint state warms the filter
    for i, msg in enumerate(states):
        ns = key(msg.header.stamp)
        _assert_state_is_the_core(msg, sent[ns], dq)
        # the same cycle as the separate topics: same stamp, same values
        assert key(h.zmp[i].header.stamp) == ns
        v = _values(msg)
        assert v['margin'] == h.margins[i]
        assert list(msg.position[SCALARS:SCALARS + N_AXES]) == h.axis_margins[i]
        assert v['sequence'] == i + 1                  # counted from the first margin
        assert v['alarm_level'] == int(AlarmLevel.OK)
        assert (v['warn_threshold'], v['critical_threshold']) == thresholds
        predicted = [v['predicted.horizon'], v['predicted.margin'],
                     v['predicted.time_to_critical']]
        assert all(math.isnan(x) for x in predicted)  # the low-pass estimator predicts nothing
        assert np.isnan(msg.position[SCALARS + 2 * N_AXES:]).all()


def test_state_carries_the_prediction_of_its_cycle():
    h = Harness({'estimator': 'kalman', 'prediction_horizon': 0.3})
    try:
        states = h.record(JointState, 'state')
        predicted = h.record(Float64MultiArray, 'predicted_margin', lambda m: list(m.data))
        time_left = h.record(Float64, 'time_to_critical', lambda m: m.data)
        for k in range(30):
            t = k * 0.01
            phase = 2.0 * math.pi * 0.5 * t + np.arange(len(NAMES))
            h.send('odom', odometry(tick(k)))
            h.send_joints(joint_state(tick(k), NAMES, HOME + 0.4 * np.sin(phase),
                                      0.4 * math.pi * np.cos(phase)))
        assert h.spin_until(lambda: len(states) == len(predicted) == len(time_left)
                            == len(h.zmp))
    finally:
        h.close()
    assert len(states) >= 20
    for msg, prediction, seconds in zip(states, predicted, time_left):
        v = _values(msg)
        assert v['predicted.horizon'] == 0.3
        assert v['predicted.margin'] == prediction[0]
        assert list(msg.position[SCALARS + 2 * N_AXES:]) == prediction[1:]
        assert v['predicted.time_to_critical'] == seconds or (
            math.isinf(seconds) and math.isinf(v['predicted.time_to_critical']))


def test_a_consumer_gets_each_cycle_whole_and_counts_what_it_missed(tmp_path):
    """
    Issue 11.2 over DDS: a consumer keeping only the newest ``~/state`` (depth 1, spun late).

    Every message it gets is one whole cycle (all values the core's for its stamp), and the
    jumps of ``sequence`` add up to the cycles it missed.
    """
    with _process_and_probe([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                             '--params-file', str(PARAMS / 'reference_dual_arm.yaml'),
                             '-p', 'estimator:=lowpass'], tmp_path, 'state',
                            connect=False) as (_, probe):
        newest = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                            reliability=ReliabilityPolicy.RELIABLE)
        states = []
        probe.probe.create_subscription(JointState, f'{NODE}/state', states.append, newest)
        probe.wait_connected(timeout=30.0)
        rng = np.random.default_rng(7)
        sent = {}
        dq = np.linspace(-0.3, 0.3, len(NAMES))
        k = 0
        while not probe.zmp:                        # until margins flow
            assert k < 300, 'no margin'
            probe.publishers['odom'].publish(odometry(tick(k)))
            probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, HOME, dq))
            sent[tick(k)] = HOME
            probe.spin_for(0.01)
            k += 1
        probe.spin_for(0.3)
        first = len(states)
        for j in range(k, k + 200):
            q = HOME + rng.uniform(-0.5, 0.5, len(NAMES))
            sent[tick(j)] = q
            probe.publishers['odom'].publish(odometry(tick(j)))
            probe.publishers['joint_states'].publish(joint_state(tick(j), NAMES, q, dq))
            time.sleep(0.005)                       # 200 Hz: the node keeps up
            if j % 50 == 0:
                probe.spin_for(0.005)               # the consumer looks only now and then
        last_tick = tick(k + 199)
        assert probe.spin_until(lambda: states and key(states[-1].header.stamp) == last_tick
                                and key(probe.zmp[-1].header.stamp) == last_tick, 20.0)
    got = states[first:]
    assert len(got) >= 2
    for msg in got:
        _assert_state_is_the_core(msg, sent[key(msg.header.stamp)], dq)
    # the node evaluated every input (probe.zmp is a deep, reliable recorder): the jumps of
    # ``sequence`` between two received states are the cycles between their stamps
    evaluated = probe.zmp_stamps()
    for before, after in zip(got, got[1:]):
        jump = _values(after)['sequence'] - _values(before)['sequence']
        between = evaluated.index(key(after.header.stamp)) - evaluated.index(
            key(before.header.stamp))
        assert jump == between >= 1
    assert _values(got[-1])['sequence'] - _values(got[0])['sequence'] > len(got) - 1  # missed
