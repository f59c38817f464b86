"""
The node's plan check (README R15): ``plan_topics`` in, ``~/planned_margin`` and a log out.

In-process (``node_helpers.Harness``): a planned reach of the left arm while the base drives
is checked on arrival; the message's values equal ``plan_check.check_plan`` on the monitor's
latest state; a plan naming a joint the robot does not monitor is rejected and counted.
"""

from __future__ import annotations

import math

from builtin_interfaces.msg import Duration
from node_helpers import core, Harness, joint_names, RECORD
import numpy as np
import pytest
from sensor_msgs.msg import JointState
from tosm_monitor.core.plan_check import check_plan, PLAN_NAMES, trajectory_arrays
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

NAMES = joint_names()
HOME = core().robot.posture('home')
NODE = '/tosm_monitor'
TOPIC = '/arm_left_controller/joint_trajectory'


def _plan(names, targets, seconds):
    msg = JointTrajectory(joint_names=list(names))
    for target, t in zip(targets, seconds):
        msg.points.append(JointTrajectoryPoint(
            positions=[float(v) for v in target],
            time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9)))))
    return msg


def test_a_plan_is_checked_before_it_runs():
    h = Harness({'plan_topics': [TOPIC]})
    try:
        planned = h.record(JointState, 'planned_margin')
        publisher = h.probe.create_publisher(JointTrajectory, TOPIC, RECORD)
        assert h.spin_until(lambda: publisher.get_subscription_count() > 0)
        for k in range(5):
            h.send_state(k, HOME, np.zeros(len(NAMES)))
        assert h.spin_until(lambda: len(h.zmp) >= 4)
        robot = h.node.robot
        arm = [n for n in robot.joint_names if n.startswith('left_')][:6]
        columns = [robot.joint_names.index(n) for n in arm]
        reach = HOME.copy()
        reach[columns] += 1.2
        plan = _plan(arm, [HOME[columns], reach[columns]], [0.0, 0.6])
        publisher.publish(plan)
        bad = _plan(['no_such_joint'], [[0.0]], [0.5])
        assert h.spin_until(lambda: planned)
        last = h.node.monitor.last_output
        expected = check_plan(h.node.evaluator, *trajectory_arrays(plan), current_q=last.q,
                              twist=last.state.twist, accel=last.state.accel,
                              gravity=last.state.gravity, critical=h.node.monitor.alarm.critical)
        rejected = h.node.monitor.rejection_count
        publisher.publish(bad)
        assert h.spin_until(lambda: h.node.monitor.rejection_count > rejected)
    finally:
        h.close()
    values = dict(zip(planned[0].name, planned[0].position))
    assert list(planned[0].name) == list(PLAN_NAMES)
    assert values['margin'] == pytest.approx(expected.margin, abs=1e-12)
    assert values['time'] == pytest.approx(expected.time)               # the plan starts now
    assert values['critical_axis'] == expected.axis + 1
    assert values['duration'] == pytest.approx(0.6)
    assert values['samples'] == len(expected.times)
    assert math.isnan(values['critical_time']) == math.isnan(expected.critical_time)
    assert values['margin'] < float(core().evaluate(HOME).margin)       # the reach costs
