"""
``~/acceleration_limits`` and ``~/emergency_stop_margin`` (issue 13, item 2; README R13).

In-process (``node_helpers.Harness``): every value of every message against the core's
``AccelerationLimits`` on the state of its stamp, with the node's φ_min (the critical
threshold plus ``limits_margin``) and ``emergency_deceleration``, both stated in the message;
the admissible set and the current acceleration in ``~/markers``.
"""

from __future__ import annotations

import math

from node_helpers import core, Harness, joint_names, key, tick, TWIST
import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Header
from tosm_monitor.core.acceleration_limits import (AccelerationLimits, emergency_stop, summary,
                                                   SUMMARY_NAMES)
from tosm_monitor.ros import outputs
from visualization_msgs.msg import Marker

NAMES = joint_names()
HOME = core().robot.posture('home')
NODE = '/tosm_monitor'


def test_limits_and_emergency_stop_margin_are_the_cores():
    h = Harness({'limits_margin': 0.1, 'emergency_deceleration': 3.0})
    try:
        limits = h.record(JointState, 'acceleration_limits')
        emergency = h.record(Float64, 'emergency_stop_margin', lambda m: m.data)
        rng = np.random.default_rng(4)
        sent = {}
        dq = np.linspace(-0.3, 0.3, len(NAMES))
        for k in range(12):
            q = HOME + rng.uniform(-0.5, 0.5, len(NAMES))
            sent[tick(k)] = q
            h.send_state(k, q, dq)
        assert h.spin_until(lambda: len(limits) == len(emergency) == len(h.zmp))
        critical = h.node.monitor.alarm.critical
    finally:
        h.close()
    assert len(limits) == 11                  # the first joint state warms the filter
    evaluator = core()
    calculator = AccelerationLimits(evaluator)
    twist = np.asarray(TWIST, dtype=float)
    assert np.hypot(*twist[:2]) > 0.0, 'the base should move: braking and e-stop matter'
    for msg, margin in zip(limits, emergency):
        assert list(msg.name) == list(SUMMARY_NAMES)
        assert msg.header.frame_id == 'base_link'
        q = sent[key(msg.header.stamp)]
        phi_min = critical + 0.1
        state = (q, dq, np.zeros(len(q)), twist, np.zeros(6))
        admissible = calculator.admissible_set(*state, phi_min=phi_min)
        braking = calculator.braking(*state, phi_min=phi_min)
        expected_margin = float(admissible.margins(emergency_stop(twist, 3.0)).min())
        expected = summary(admissible, braking, 3.0, expected_margin)
        values = dict(zip(msg.name, msg.position))
        assert values['phi_min'] == pytest.approx(phi_min, abs=1e-15)
        assert values['emergency.deceleration'] == 3.0
        assert margin == pytest.approx(expected_margin, abs=1e-12)
        for name, got, want in zip(SUMMARY_NAMES, msg.position, expected):
            if math.isinf(want):
                assert got == want, name
            else:
                assert got == pytest.approx(want, rel=1e-9, abs=1e-12), name
        # the emergency stop at 3 m/s² is the core's φ braking at 3 m/s², curvature kept
        accel = np.zeros(6)
        accel[[0, 1, 5]] = emergency_stop(twist, 3.0)
        assert margin == pytest.approx(
            float(evaluator.evaluate(q, dq, np.zeros(len(q)), twist, accel).margin), abs=1e-12)


def test_admissible_markers_draw_the_section_and_the_current_acceleration():
    evaluator = core()
    calculator = AccelerationLimits(evaluator)
    origin = np.array([0.1, -0.2, 0.0])
    for accel, inside in ((np.zeros(6), True), (np.array([30.0, 0, 0, 0, 0, 0]), False)):
        admissible = calculator.admissible_set(HOME, accel=accel, phi_min=0.2)
        outline, arrow = outputs.admissible_markers(admissible, origin, Header(frame_id='b'))
        ring = np.array([[p.x, p.y, p.z] for p in outline.points])
        vertices = admissible.section(bound=outputs.ACCELERATION_BOUND)
        np.testing.assert_allclose(ring[:-1, :2], origin[:2] + outputs.ACCELERATION_SCALE
                                   * vertices, atol=1e-12)
        np.testing.assert_array_equal(ring[0], ring[-1])                    # closed
        assert (ring[:, 2] == origin[2]).all()
        tip = arrow.points[1]
        assert (tip.x, tip.y) == pytest.approx(tuple(origin[:2] + outputs.ACCELERATION_SCALE
                                                     * accel[:2]))
        assert (arrow.color.g > arrow.color.r) == inside == admissible.contains(accel[[0, 1, 5]])


def test_node_markers_include_the_admissible_accelerations():
    h = Harness()
    try:
        dq = np.zeros(len(NAMES))
        for k in range(6):
            h.send_state(k, HOME, dq)
        assert h.spin_until(lambda: any(
            m.ns == 'admissible_accelerations' for array in h.markers for m in array.markers))
    finally:
        h.close()
    drawn = [m for m in h.markers[-1].markers if m.ns == 'admissible_accelerations']
    assert [(m.id, m.type) for m in drawn] == [(0, Marker.LINE_STRIP), (1, Marker.ARROW)]
    assert len(drawn[0].points) >= 4 and drawn[0].action == Marker.ADD
