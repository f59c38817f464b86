"""
tosm_governor_node (README R14): cmd_vel in, cmd_vel_governed out, beside the monitor.

In-process (``node_helpers.Harness`` plus the governor on its executor): a gentle command
passes; a hard stop from speed is limited to the admissible deceleration (checked with the
core); disabled, commands pass unchanged; with the monitor stale the watchdog ramps the
output to zero at the fail-safe rate, ERROR on /diagnostics.  As its own process, the
executable governs TwistStamped commands and exits cleanly on Ctrl-C.
"""

from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Twist, TwistStamped
from node_helpers import core, Harness, joint_names, odometry, RECORD, tick

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from test_node import _process_and_probe, _stream, PARAMS
from tosm_monitor.governor import nav2_limits
from tosm_monitor.ros.governor_node import TosmGovernor

NAMES = joint_names()
HOME = core().robot.posture('home')
FREE = {'max_velocity': [3.0, 1.0, 3.0], 'min_velocity': [-3.0, -1.0, -3.0],
        'max_accel': [50.0, 50.0, 50.0], 'max_decel': [-50.0, -50.0, -50.0],
        'stopping_time': 100.0}


class GovernorHarness(Harness):
    """The monitor harness with the governor node beside it and a cmd_vel probe."""

    def __init__(self, governor: dict, monitor: dict = None):
        super().__init__(monitor)
        self.governor = TosmGovernor(self.node, context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in governor.items()])
        self.executor.add_node(self.governor)
        self.outputs, self.statuses = [], []
        self.command = self.probe.create_publisher(Twist, 'cmd_vel', RECORD)
        self.probe.create_subscription(Twist, 'cmd_vel_governed', self.outputs.append, RECORD)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self._on_status, RECORD)
        assert self.spin_until(lambda: self.command.get_subscription_count() > 0
                               and self.governor._pub.get_subscription_count() > 0)

    def _on_status(self, msg: DiagnosticArray) -> None:
        self.statuses += [s for s in msg.status if s.name.endswith(': governor')]

    def drive(self, k0: int, count: int, twist) -> None:
        """Send ``count`` states (home, still arms) with odometry ``twist``, from tick ``k0``."""
        for k in range(k0, k0 + count):
            self.send('odom', odometry(tick(k), twist))
            self.send_state(k, HOME, np.zeros(len(NAMES)), twist=twist, odom=False)
        self.ticks = k0 + count           # the next tick index

    def order(self, x: float, yaw: float = 0.0) -> Twist:
        """Publish one command; return the output it gave."""
        count = len(self.outputs)
        msg = Twist()
        msg.linear.x, msg.angular.z = float(x), float(yaw)
        self.command.publish(msg)
        assert self.spin_until(lambda: len(self.outputs) > count)
        return self.outputs[count]

    def ramp_to(self, speed: float, twist, k0: int, seconds: float = 5.0) -> Twist:
        """
        Order ``speed`` until the output reaches it (or ``seconds`` pass); return the output.

        The governor's ramp is an acceleration over wall time, so how many commands reach a
        speed depends on how fast the host sends them: ordered until reached, not N times.
        The monitor is kept fresh (a state with odometry ``twist`` every 5 commands).
        """
        deadline = time.monotonic() + seconds
        out, i = None, 0
        while out is None or (abs(out.linear.x - speed) > 1e-9
                              and time.monotonic() < deadline):
            if i % 5 == 0:
                self.drive(k0 + i // 5, 1, twist)
            out = self.order(speed)
            i += 1
        return out

    def close(self) -> None:
        """Destroy the governor, then the harness."""
        self.governor.destroy_node()
        super().close()


def test_gentle_commands_pass_and_a_hard_stop_is_limited():
    h = GovernorHarness(dict(FREE, diagnostics_period=0.05))
    try:
        h.drive(0, 5, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        out = h.order(0.05)                          # from rest (open loop): a small change
        assert (out.linear.x, out.angular.z) == pytest.approx((0.05, 0.0), abs=1e-12)
        out = h.ramp_to(1.0, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0), 5)   # up to 1 m/s, fresh
        assert out.linear.x == pytest.approx(1.0, abs=1e-9)
        h.drive(h.ticks, 5, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        before = out.linear.x
        out = h.order(0.0)                           # stop at once: limited
        assert 0.0 < out.linear.x < before
        assert h.governor._last_step.mode == 'tip_over'
        assert h.spin_until(lambda: any(s.level == DiagnosticStatus.WARN for s in h.statuses))
    finally:
        h.close()


def test_disabled_passes_commands_through():
    h = GovernorHarness(dict(FREE, enabled=False))
    try:
        h.drive(0, 5, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        out = h.order(2.5, 1.0)
        assert (out.linear.x, out.angular.z) == (2.5, 1.0)
        assert h.governor._mode == 'disabled'
    finally:
        h.close()


def test_stale_monitor_ramps_to_a_stop():
    h = GovernorHarness(dict(FREE, failsafe_deceleration=2.0, diagnostics_period=0.05,
                             velocity_timeout=10.0))
    try:
        h.drive(0, 5, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        h.ramp_to(0.4, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 5)
        assert h.outputs[-1].linear.x == pytest.approx(0.4, abs=1e-9)
        count = len(h.outputs)
        # no more joint states: after stale_timeout (0.3 s) the watchdog ramps down
        assert h.spin_until(lambda: len(h.outputs) > count and h.outputs[-1].linear.x == 0.0,
                            timeout=5.0)
        ramp = [o.linear.x for o in h.outputs[count:]]
        assert all(b <= a for a, b in zip(ramp, ramp[1:]))
        assert h.spin_until(lambda: any(s.level == DiagnosticStatus.ERROR
                                        and 'fail-safe' in s.message for s in h.statuses))
    finally:
        h.close()


def test_the_admissible_limits_are_pushed_into_a_nav2_smoother():
    h = GovernorHarness(dict(FREE, nav2_smoother='/velocity_smoother', nav2_period=0.05))
    smoother = rclpy.create_node('velocity_smoother', context=h.context)
    try:
        smoother.declare_parameter('max_accel', [2.5, 0.0, 3.2])
        smoother.declare_parameter('max_decel', [-2.5, 0.0, -3.2])
        h.executor.add_node(smoother)
        h.drive(0, 5, (0.5, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert h.spin_until(lambda: h.governor.nav2_pushed is not None)
        last = h.node.monitor.last_output
        expected = nav2_limits(h.governor.governor.admissible(
            last.state, last.result, h.node.monitor.alarm.critical), h.governor._settings)
        pushed = (list(smoother.get_parameter('max_accel').value),
                  list(smoother.get_parameter('max_decel').value))
    finally:
        smoother.destroy_node()
        h.close()
    np.testing.assert_allclose(pushed[0], expected[0], rtol=1e-9)
    np.testing.assert_allclose(pushed[1], expected[1], rtol=1e-9)
    assert all(a > 0.0 for a in pushed[0]) and all(d < 0.0 for d in pushed[1])
    assert pushed[0][0] < 50.0, 'the tip-over limit, not the kinematic one'


def test_invalid_parameters_are_refused():
    h = Harness()
    try:
        with pytest.raises(ValueError, match='max_decel'):
            TosmGovernor(h.node, context=h.context,
                         parameter_overrides=[Parameter('max_decel', value=[1.0, 0.0, 0.0])])
    finally:
        h.close()


def test_the_executable_governs_stamped_commands(tmp_path):
    command = [sys.executable, '-m', 'tosm_monitor.ros.governor_node', '--ros-args',
               '--params-file', str(PARAMS / 'reference_dual_arm.yaml'),
               '-p', 'stamped:=true']
    with _process_and_probe(command, tmp_path, 'governor') as (_, probe):
        outputs = []
        publisher = probe.probe.create_publisher(TwistStamped, 'cmd_vel', RECORD)
        probe.probe.create_subscription(TwistStamped, 'cmd_vel_governed', outputs.append,
                                        RECORD)
        assert probe.spin_until(lambda: publisher.get_subscription_count() > 0, 20.0)
        _stream(probe, [tick(k) for k in range(30)])
        assert probe.spin_until(lambda: probe.zmp, 10.0), 'the monitor gives margins'
        msg = TwistStamped()
        msg.twist.linear.x = 0.02
        publisher.publish(msg)
        assert probe.spin_until(lambda: outputs, 10.0)
    assert outputs[0].twist.linear.x == pytest.approx(0.02, abs=1e-12)
    assert outputs[0].header.frame_id == 'base_link'
