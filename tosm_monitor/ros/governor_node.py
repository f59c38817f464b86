"""
tosm_governor_node: the monitor and the velocity governor in one process (README R14).

``cmd_vel`` (geometry_msgs/Twist, or TwistStamped with ``stamped``) in, ``cmd_vel_governed``
out: each command is governed (``governor.VelocityGovernor``) against the monitor node's
latest state in the same process, without a topic hop, and published at once.  A watchdog
timer at ``smoothing_frequency`` keeps publishing while the output must still change without
a new command: the fail-safe ramp when the monitor's data are stale, and after
``velocity_timeout`` without a command a governed ramp to zero (then one zero command and
silence, as nav2_velocity_smoother).  ``enabled: false`` passes commands through unchanged.
``/diagnostics``: one status, ``<node>: governor``, OK while commands pass, WARN while the
tip-over limits or the speed cap act or the governor is disabled, ERROR in the fail-safe.

Parameters follow nav2_velocity_smoother where they mean the same: ``max_velocity``,
``min_velocity``, ``max_accel``, ``max_decel`` as [x, y, θ], ``feedback`` (OPEN_LOOP: the
current velocity is the last output; CLOSED_LOOP: the monitor's odometry twist),
``velocity_timeout``, ``smoothing_frequency``, and ``stamped`` for
nav2's ``enable_stamped_cmd_vel``.  The other way round, for a robot that already has a
nav2 smoother: with ``nav2_smoother`` set, every ``nav2_period`` the admissible limits
(``governor.nav2_limits``) are set as that node's ``max_accel`` / ``max_decel`` through its
parameter service.
"""

from __future__ import annotations

import time
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped
import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from tosm_monitor.core.acceleration_limits import PLANAR
from tosm_monitor.governor import (GOVERNOR_PARAMETERS, GovernorSettings, GovernorStep,
                                   nav2_limits, VelocityGovernor)
from tosm_monitor.ros.node import ParameterError, run_nodes, TosmMonitorNode

__all__ = ['TosmGovernor', 'main']

COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE)
FEEDBACK = ('OPEN_LOOP', 'CLOSED_LOOP')
LEVELS = {'free': DiagnosticStatus.OK, 'kinematic': DiagnosticStatus.OK,
          'tip_over': DiagnosticStatus.WARN, 'speed_cap': DiagnosticStatus.WARN,
          'hold': DiagnosticStatus.WARN, 'braking': DiagnosticStatus.WARN,
          'failsafe_stop': DiagnosticStatus.ERROR, 'disabled': DiagnosticStatus.WARN,
          'idle': DiagnosticStatus.OK}


class TosmGovernor(Node):
    """
    The velocity governor beside a monitor node of the same process.

    Parameters
    ----------
    monitor
        The monitor node whose latest state (``monitor.last_output``) is judged.
    **kwargs
        For rclpy's Node (``parameter_overrides``, ``context``...).

    """

    def __init__(self, monitor: TosmMonitorNode, **kwargs):
        super().__init__('tosm_governor', **kwargs)
        self.monitor_node = monitor
        for name, (default, description, read_only) in GOVERNOR_PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=read_only))
        try:
            self._settings = self._read_settings()
        except (ValueError, TypeError) as error:
            raise ParameterError(f'invalid governor parameters: {error}') from None
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(lambda _: self._apply())
        self.governor = VelocityGovernor(monitor.acceleration_limits, self._settings)
        self._cache_parameters()
        self._stamped = self.get_parameter('stamped').value
        kind = TwistStamped if self._stamped else Twist
        self._pub = self.create_publisher(kind, 'cmd_vel_governed', COMMAND_QOS)
        self.create_subscription(kind, 'cmd_vel', self._on_command, COMMAND_QOS)
        self._pub_diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._output = np.zeros(3)
        self._command: Optional[np.ndarray] = None
        self._command_time: Optional[float] = None
        self._last_step_time: Optional[float] = None
        self._last_step: Optional[GovernorStep] = None
        self._mode = 'idle'
        self._timed_out = True
        self._latency_us: List[float] = []
        frequency = self.get_parameter('smoothing_frequency').value
        self.create_timer(1.0 / frequency, self._on_watchdog)
        self.create_timer(self.get_parameter('diagnostics_period').value, self._on_diagnostics)
        smoother = self.get_parameter('nav2_smoother').value
        self._nav2 = None
        self._nav2_pending = None
        self.nav2_pushed: Optional[tuple] = None
        if smoother:
            self._nav2 = self.create_client(SetParameters,
                                            f'{smoother.rstrip("/")}/set_parameters')
            self.create_timer(self.get_parameter('nav2_period').value, self._on_nav2)
        self._status_name = f'{self.get_fully_qualified_name().lstrip("/")}: governor'

    # -- parameters ----------------------------------------------------------------------------

    def _read_settings(self, changes: Optional[List[Parameter]] = None) -> GovernorSettings:
        values = {name: self.get_parameter(name).value for name in GOVERNOR_PARAMETERS}
        values.update({p.name: p.value for p in changes or []})
        if values['feedback'] not in FEEDBACK:
            raise ValueError(f'feedback must be one of {FEEDBACK}, got {values["feedback"]!r}')
        for name in ('velocity_timeout', 'smoothing_frequency', 'diagnostics_period'):
            if not values[name] > 0.0:
                raise ValueError(f'{name} must be > 0, got {values[name]}')
        return GovernorSettings(
            margin=float(values['margin']), stopping_time=float(values['stopping_time']),
            max_velocity=tuple(values['max_velocity']),
            min_velocity=tuple(values['min_velocity']), max_accel=tuple(values['max_accel']),
            max_decel=tuple(values['max_decel']), failsafe=values['failsafe'],
            failsafe_deceleration=float(values['failsafe_deceleration']),
            hold_time=float(values['hold_time']),
            scale_velocities=bool(values['scale_velocities']))

    def _validate(self, changes: List[Parameter]) -> SetParametersResult:
        try:
            self._read_settings(changes)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply(self) -> None:
        self._settings = self._read_settings()
        self.governor.settings = self._settings
        self._cache_parameters()

    def _cache_parameters(self) -> None:
        """Keep the per-command parameters as attributes (get_parameter costs µs a call)."""
        value = self.get_parameter
        self._enabled = value('enabled').value
        self._closed_loop = value('feedback').value == 'CLOSED_LOOP'
        self._period = 1.0 / value('smoothing_frequency').value
        self._velocity_timeout = value('velocity_timeout').value

    # -- commands ------------------------------------------------------------------------------

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_command(self, msg) -> None:
        start = time.perf_counter()
        twist = msg.twist if self._stamped else msg
        self._command = np.array([twist.linear.x, twist.linear.y, twist.angular.z])
        if not np.isfinite(self._command).all():
            self._command = None
            self.get_logger().warning('non-finite cmd_vel ignored', throttle_duration_sec=5.0)
            return
        self._command_time = self._now()
        self._timed_out = False
        self._publish(self._governed(self._command, self._command_time))
        self._latency_us.append((time.perf_counter() - start) * 1e6)
        if len(self._latency_us) > 2000:
            del self._latency_us[:1000]

    def _on_watchdog(self) -> None:
        """Keep ramping when the output must change without a new command."""
        if self._timed_out or self._command_time is None:
            return
        now = self._now()
        if now - self._command_time > self._velocity_timeout:
            output = self._governed(np.zeros(3), now)
            if not np.any(output != 0.0):
                self._timed_out = True          # one zero command, then silence (nav2)
            self._publish(output)
        elif not self.monitor_node.is_fresh() and self._enabled:
            self._publish(self._governed(self._command, now))      # the fail-safe ramp

    def _governed(self, command: np.ndarray, now: float) -> np.ndarray:
        """Return the output velocity for ``command`` at time ``now`` [s]."""
        if not self._enabled:
            self._mode, self._last_step_time = 'disabled', now
            return command.copy()
        period = self._period
        dt = period if self._last_step_time is None else min(
            max(now - self._last_step_time, 1e-4), 2.0 * period)
        self._last_step_time = now
        monitor = self.monitor_node.monitor
        last = monitor.last_output
        current = self._output
        if self._closed_loop and last is not None \
                and last.state is not None and last.state.twist is not None:
            current = np.asarray(last.state.twist, dtype=float)[list(PLANAR)]
        step = self.governor.step(
            command, current, dt, None if last is None else last.state,
            None if last is None else last.result, monitor.alarm.critical, now,
            stale=not self.monitor_node.is_fresh())
        self._last_step, self._mode = step, step.mode
        return step.velocity

    def _publish(self, velocity: np.ndarray) -> None:
        self._output = np.asarray(velocity, dtype=float)
        twist = Twist()
        twist.linear.x, twist.linear.y, twist.angular.z = (float(v) for v in self._output)
        if self._stamped:
            msg = TwistStamped(twist=twist)
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = self.monitor_node.base_frame
            self._pub.publish(msg)
        else:
            self._pub.publish(twist)

    # -- nav2 -----------------------------------------------------------------------------------

    def _on_nav2(self) -> None:
        """Push the admissible limits into nav2's velocity_smoother (``nav2_smoother``)."""
        last = self.monitor_node.monitor.last_output
        if (last is None or last.state is None or not self.monitor_node.is_fresh()
                or not self._nav2.service_is_ready()
                or (self._nav2_pending is not None and not self._nav2_pending.done())):
            return          # stale: nav2's last limits stand (the governor itself fails safe)
        admissible = self.governor.admissible(last.state, last.result,
                                              self.monitor_node.monitor.alarm.critical)
        accel, decel = nav2_limits(admissible, self._settings)
        request = SetParameters.Request(parameters=[
            Parameter('max_accel', Parameter.Type.DOUBLE_ARRAY, accel).to_parameter_msg(),
            Parameter('max_decel', Parameter.Type.DOUBLE_ARRAY, decel).to_parameter_msg()])
        self._nav2_pending = self._nav2.call_async(request)
        self._nav2_pending.add_done_callback(lambda f: self._nav2_done(f, (accel, decel)))

    def _nav2_done(self, future, limits: tuple) -> None:
        response = future.result()
        refused = [r.reason for r in (response.results if response else []) if not r.successful]
        if response is None or refused:
            self.get_logger().warning(f'nav2 velocity_smoother refused the limits {limits}: '
                                      f'{refused}', throttle_duration_sec=10.0)
            return
        self.nav2_pushed = limits

    # -- diagnostics ---------------------------------------------------------------------------

    def _on_diagnostics(self) -> None:
        if not self.context.ok():
            return
        step = self._last_step
        mode = self._mode
        level = LEVELS[mode]
        critical = self.monitor_node.monitor.alarm.critical
        values = {'mode': mode, 'enabled': str(self.get_parameter('enabled').value).lower(),
                  'phi_min': f'{critical + self._settings.margin:g}',
                  'feedback': self.get_parameter('feedback').value,
                  'output': ', '.join(f'{v:+.3f}' for v in self._output)}
        if step is not None:
            values['accel_fraction'] = f'{step.accel_fraction:.3f}'
            values['speed_scale'] = f'{step.speed_scale:.3f}'
        if self._latency_us:
            values['latency p99 [us]'] = f'{np.percentile(self._latency_us, 99):.0f}'
        if self._nav2 is not None:
            values['nav2 limits'] = ('none pushed yet' if self.nav2_pushed is None else
                                     f'max_accel {self.nav2_pushed[0]}, '
                                     f'max_decel {self.nav2_pushed[1]}')
        messages = {'free': 'commands pass', 'kinematic': 'kinematic limits',
                    'tip_over': 'tip-over limit on the acceleration',
                    'speed_cap': 'speed capped: stop within stopping_time',
                    'hold': 'monitor stale: holding the last limits',
                    'braking': 'below φ_min at zero acceleration: braking',
                    'failsafe_stop': 'monitor stale: fail-safe stop',
                    'disabled': 'disabled: passthrough', 'idle': 'no command yet'}
        status = DiagnosticStatus(level=level, name=self._status_name, message=messages[mode],
                                  hardware_id=self.monitor_node.hardware_id,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._pub_diagnostics.publish(array)


def main(args: Optional[List[str]] = None) -> int:
    """Run the monitor and the governor in one process; return the exit code."""
    return run_nodes(TosmMonitorNode, args, 'tosm_governor_node',
                     extra=lambda monitor: [TosmGovernor(monitor, context=monitor.context)])


if __name__ == '__main__':
    import sys
    sys.exit(main())
