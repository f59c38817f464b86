"""
``tosm_monitor_node``: the tip-over stability margin every control cycle.

Subscribes to the robot's sensor_msgs/JointState topics (merged by joint name) and
nav_msgs/Odometry, runs the shared ``StabilityMonitor`` (estimator, core, alarms) on every
joint state and publishes, stamped with the joint state's time (see ``outputs`` for the
message choices):

``~/state`` (all of one cycle in one message), ``~/margin``, ``~/axis_margins``,
``~/tip_over_moments``, ``~/critical_axis``, ``~/zmp``, ``~/predicted_margin``,
``~/time_to_critical``, ``~/alarm`` (latched, on change), ``~/markers`` (at
``markers_period``) and ``/diagnostics`` (at ``diagnostics_period``).

Lazy outputs: the per-cycle outputs and ``~/markers`` are built and published only
while they have at least one subscriber (over DDS, or a client of the ``--foxglove`` live
view, which ``foxglove_view`` serves), like image_transport's lazy publishers.  Each cycle
asks every per-cycle publisher for its count (``Publisher.get_subscription_count``, a
counter the middleware keeps: ~0.7 µs), so there is no cache to refresh and no delay: a
subscriber receives from the first cycle after the middleware has matched it, and one that
leaves stops costing at once; ``~/markers`` asks at each of its ticks.  (A count cached
and refreshed by a timer would cost about the same, as a timer adds 2-4 µs to every
executor cycle, and would delay a new subscriber; matched-event callbacks would add ~4 µs
per publisher to every executor cycle: ``bench/latency.py --executor-overhead``.)  Nothing
else changes: the evaluation, the alarm and ``/diagnostics`` run for every input whoever
listens, ``~/alarm`` (latched) and ``/diagnostics`` are always published, and a subscribed
output carries exactly the values it would carry with all subscribed.

Inputs are subscribed best-effort (which matches reliable and best-effort publishers);
outputs are reliable.  All logic runs on message stamps and the node clock, so
``use_sim_time`` works.  No subscription or publisher has a QoS-event handler: each would
be one more wait-set entry in every executor cycle; a subscriber with incompatible QoS is
still reported on its own side.
"""

from __future__ import annotations

import argparse
import copy
import gc
import math
from pathlib import Path
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Set, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64, Float64MultiArray, Header
from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.conversions import (imu_sample, InputRejected, joint_state_sample,
                                      odometry_sample, stamp_to_seconds)
from tosm_monitor.core.acceleration_limits import (AccelerationLimits, AdmissibleSet,
                                                   emergency_stop, summary, SUMMARY_NAMES)
from tosm_monitor.core.plan_check import check_plan, PLAN_NAMES, PLAN_TOPICS, trajectory_arrays
from tosm_monitor.core.robot import ConfigError, Payload, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.estimation import imm_kernels
from tosm_monitor.governor import GOVERNOR_PARAMETERS
from tosm_monitor.monitor import MonitorOutput, StabilityMonitor
from tosm_monitor.resources import robot_config_path
from tosm_monitor.ros import outputs, ros_context
from tosm_monitor.ros.parameters import (check_together, monitor_settings, parameter_table,
                                         ParameterValueError, QOS_OVERRIDES, ROBOT_CONFIG,
                                         unused_params_files, validate_parameters)
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

__all__ = ['ParameterError', 'TosmMonitorLifecycleNode', 'TosmMonitorNode', 'main',
           'main_lifecycle', 'run_nodes']

INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.BEST_EFFORT)
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
LIVE_PARAMETERS = ('warn_threshold', 'critical_threshold', 'hysteresis', 'min_dwell')


def _descriptor(description: str, read_only: bool = False, low: Optional[float] = None,
                high: Optional[float] = None, integer: bool = False) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None and integer:
        descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high))]
    elif low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


class ParameterError(ValueError):
    """Start-up parameters that fail validation."""


class TosmMonitorNode(Node):
    """
    The online monitor (see the module docstring).

    Raises
    ------
    ConfigError
        At construction, if the robot configuration cannot be used.
    ParameterError, rclpy.exceptions.ParameterException
        At construction, for invalid or out-of-range parameters.

    """

    MANAGED = False      # TosmMonitorLifecycleNode: configure / activate on request

    def __init__(self, foxglove: Optional[Tuple[str, int]] = None, **kwargs: Any):
        super().__init__('tosm_monitor', **kwargs)
        self._options = kwargs
        self._foxglove = foxglove                # (host, port) of the live view, or None
        self._live = None
        self.robot: Optional[RobotModel] = None
        self._entities: List[Any] = []          # publishers, subscriptions, timers (activate)
        self._callbacks_added = False
        self._pub_alarm = None
        if not self.MANAGED:
            self._configure()
            self._activate()

    def _configure(self) -> None:
        """
        Declare the parameters, load and validate the robot model, build the monitor.

        Raises
        ------
        ConfigError
            If the robot configuration cannot be used.
        ParameterError, rclpy.exceptions.ParameterException
            For invalid or out-of-range parameters.

        """
        if self.has_parameter('robot_config'):      # configured before (lifecycle cleanup)
            robot_name = self.get_parameter('robot_config').value
        else:
            robot_name = self.declare_parameter(
                'robot_config', ROBOT_CONFIG.default,
                _descriptor(ROBOT_CONFIG.description, read_only=True)).value
            self._say_what_applies(robot_name, self._options)
        robot = RobotModel.load(robot_config_path(robot_name))
        config = robot.config
        self._declare_parameters(config)
        self._say_unused_parameters(config)
        p = self._params()
        checked = self._validate_parameters(self.get_parameters(list(p)))
        if not checked.successful:   # values from --params-file / -p get the live-update checks
            raise ParameterError(f'invalid parameters: {checked.reason}')
        if not all(isinstance(t, str) for t in p[PLAN_TOPICS]):   # dynamically typed
            raise ParameterError(f'{PLAN_TOPICS} must be a list of topic names, got '
                                 f'{p[PLAN_TOPICS]!r}')
        self.robot = robot
        self.evaluator = StabilityEvaluator(self.robot, platform_inertia=p['platform_inertia'])
        settings = monitor_settings(p, config.base_frame, config.warn_threshold,
                                    config.critical_threshold)
        self.monitor = StabilityMonitor(self.evaluator, settings)
        self._limits = AccelerationLimits(self.evaluator)
        self._limits_margin = p['limits_margin']
        self._emergency_deceleration = p['emergency_deceleration']
        for arm in self.robot.payloads:
            self._apply_payload(arm)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._callbacks_added = True
        node = self.get_fully_qualified_name()
        self._alarm_name = outputs.status_name(node, outputs.ALARM_TASK)
        self._diagnostic_name = outputs.status_name(node, outputs.DIAGNOSTIC_TASK)
        self._hardware_id = outputs.hardware_id(config.name, self.get_namespace())
        self._header = Header(frame_id=config.base_frame)
        self._messages = outputs.CycleMessages(config.base_frame, self.robot.polygon.n_axes)
        self._sequence = 0
        self._locked_logged: Set[str] = set()
        # ~/alarm lives from configure to cleanup: latched, it tells a late subscriber that an
        # inactive (lifecycle) monitor is STALE, and why, rather than nothing.
        self._pub_alarm = self.create_publisher(
            DiagnosticArray, '~/alarm', copy.copy(LATCHED_QOS),
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False),
            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self._published_alarm: Optional[object] = ()   # () = nothing published yet
        self._alarm_message = None
        self.get_logger().info(
            f'monitoring {config.name} ({self.robot.n_joints} joints, '
            f'{self.robot.polygon.n_axes} tip-over axes, TOM_norm '
            f'{self.evaluator.tom_norm:.1f} N·m) from {p["joint_state_topics"]} and '
            f'{p["odom_topic"] or "no odometry (platform at rest)"}'
            + ('; platform filter arithmetic: '
               + imm_kernels.describe(settings.platform_backend)
               if settings.estimator == 'kalman' else ''))

    def _activate(self) -> None:
        """Create the publishers, subscriptions and timers; publish the start-up alarm."""
        p = self._params()
        # No publisher has rclpy's default QoS-event handlers: each one is added to every
        # wait set, and at 1 kHz they cost a third of the node's CPU (bench/latency.py).
        quiet = {'event_callbacks': PublisherEventCallbacks(use_default_callbacks=False)}

        def publisher(msg_type, topic, qos=OUTPUT_QOS):
            # qos_overrides.<topic>.publisher.{history,depth,reliability}: e.g. a deeper
            # queue for a recorder on a loaded machine.
            self._entities.append(self.create_publisher(
                msg_type, topic, copy.copy(qos), **quiet,
                qos_overriding_options=QoSOverridingOptions.with_default_policies()))
            return self._entities[-1]
        self._pub_state = publisher(JointState, '~/state')
        self._pub_margin = publisher(Float64, '~/margin')
        self._pub_axis_margins = publisher(Float64MultiArray, '~/axis_margins')
        self._pub_moments = publisher(Float64MultiArray, '~/tip_over_moments')
        self._pub_critical = publisher(Marker, '~/critical_axis')
        self._pub_zmp = publisher(outputs.PointStamped, '~/zmp')
        self._pub_limits = publisher(JointState, '~/acceleration_limits')
        self._pub_emergency = publisher(Float64, '~/emergency_stop_margin')
        self._pub_planned = publisher(JointState, '~/planned_margin')
        self._limits_message = JointState(header=Header(frame_id=self._header.frame_id),
                                          name=list(SUMMARY_NAMES))
        self._pub_predicted = publisher(Float64MultiArray, '~/predicted_margin')
        self._pub_time_to_critical = publisher(Float64, '~/time_to_critical')
        self._pub_markers = publisher(MarkerArray, '~/markers')
        self._pub_diagnostics = publisher(DiagnosticArray, '/diagnostics')
        self._cycle_publishers = {'state': self._pub_state, 'margin': self._pub_margin,
                                  'axis_margins': self._pub_axis_margins,
                                  'tip_over_moments': self._pub_moments,
                                  'critical_axis': self._pub_critical, 'zmp': self._pub_zmp,
                                  'predicted_margin': self._pub_predicted,
                                  'time_to_critical': self._pub_time_to_critical}
        self._odom_topic, self._imu_topic = p['odom_topic'], p['imu_topic']
        self._max_ahead = p['max_stamp_ahead']
        self._last_output_receipt: Optional[float] = None
        self._receipts: Dict[str, List[float]] = {}
        self._compute_us: List[float] = []
        # Best-effort, volatile inputs match any publisher: no QoS event to report.  A user
        # may still ask for reliable inputs or a deeper queue, the ROS 2 way: the read-only
        # parameters qos_overrides.<topic>.subscription.{history,depth,reliability}.
        inputs = SubscriptionEventCallbacks(use_default_callbacks=False)

        def subscribe(msg_type, topic, callback):
            self._entities.append(self.create_subscription(
                msg_type, topic, callback, copy.copy(INPUT_QOS), event_callbacks=inputs,
                qos_overriding_options=QoSOverridingOptions.with_default_policies()))
        for topic in p['joint_state_topics']:
            subscribe(JointState, topic, lambda msg, t=topic: self._on_joint_state(msg, t))
        if p['odom_topic']:
            subscribe(Odometry, p['odom_topic'], self._on_odometry)
        if p['use_imu']:
            subscribe(Imu, p['imu_topic'], self._on_imu)
        for topic in p[PLAN_TOPICS]:      # plans: reliable, as a controller's command topic
            self._entities.append(self.create_subscription(
                JointTrajectory, topic, lambda msg, t=topic: self._on_plan(msg, t),
                copy.copy(OUTPUT_QOS), event_callbacks=inputs))

        def timer(period, callback):
            self._entities.append(self.create_timer(period, callback))
            return self._entities[-1]
        timer(p['diagnostics_period'], self._on_diagnostics_timer)
        # STALE exactly stale_timeout after the last margin, whatever the diagnostics period:
        # each margin restarts this timer; it fires only when none came for that long.
        self._stale_timer = timer(p['stale_timeout'], self._on_stale_timer)
        self._stale_timer.cancel()
        if p['markers_period'] > 0.0:
            timer(p['markers_period'], self._on_markers_timer)
        if p['log_period'] > 0.0:
            timer(p['log_period'], self._on_log_timer)
        if self._foxglove is not None:
            self._start_live_view(*self._foxglove)
        self._publish_alarm(None, 'starting: ' + str(self.monitor.problem))

    def _start_live_view(self, host: str, port: int) -> None:
        """Serve the outputs over the Foxglove WebSocket protocol (``foxglove_view``)."""
        try:
            from tosm_monitor.ros.foxglove_view import LiveView, OUTPUT_TYPES
            topics = {name: (name if name.startswith('/') else
                             self.resolve_topic_name(f'~/{name}')) for name in OUTPUT_TYPES}
            self._live = LiveView(topics, port, host, self.get_fully_qualified_name())
        except Exception as error:     # foxglove-sdk missing, port taken, bad address
            raise ParameterError(f'--foxglove: cannot serve on {host}:{port}: {error}') from None
        self.get_logger().info(
            f'Foxglove live view on ws://{host}:{self._live.port} (open it in the Foxglove '
            'app; layout: share/tosm_monitor/config/foxglove/tosm_monitor.json)')

    def _deactivate(self, reason: str) -> None:
        """Publish a STALE alarm naming ``reason``; destroy what ``_activate`` created."""
        if self._pub_alarm is not None and self.context.ok() and (
                self._entities or self._published_alarm is not None):
            self._publish_alarm(None, reason)
        for entity in reversed(self._entities):
            if isinstance(entity, Timer):
                self.destroy_timer(entity)
            elif isinstance(entity, Subscription):
                self.destroy_subscription(entity)
            else:
                self.destroy_publisher(entity)
        self._entities = []
        self._stop_live_view()

    def _stop_live_view(self) -> None:
        if self._live is not None:
            self._live.close()
            self._live = None

    def destroy_node(self) -> None:
        """Stop the live view, if any, then destroy the node."""
        self._stop_live_view()
        super().destroy_node()

    def _cleanup(self) -> None:
        """Release the model and the monitor (the parameters stay declared)."""
        if self._callbacks_added:
            self.remove_on_set_parameters_callback(self._validate_parameters)
            self.remove_post_set_parameters_callback(self._apply_parameters)
            self._callbacks_added = False
        if self._pub_alarm is not None:
            self.destroy_publisher(self._pub_alarm)
            self._pub_alarm = None
        self.robot = self.evaluator = self.monitor = self._limits = None

    # -- parameters ----------------------------------------------------------------------------

    def _say_what_applies(self, robot_name: str, options: Dict[str, Any]) -> None:
        """
        Warn of params files with nothing for this node, and of the default robot.

        rcl applies a params file's sections by the node's fully qualified name and skips the
        others in silence: a file keyed ``tosm_monitor:`` under ``-r __ns:=/robot1`` would
        leave this node on the default robot and thresholds.
        """
        node = self.get_fully_qualified_name()
        argv = list(options.get('cli_args') or [])
        if options.get('use_global_arguments', True):
            argv = list(sys.argv) + argv
        logger = self.get_logger()
        for path, sections in unused_params_files(argv, node):
            logger.warning(f'params file {path}: none of its sections {sections} applies to '
                           f"{node}, so none of its values is used; key them '/**:' (any "
                           f"namespace and node name) or '{node}:'")
        # rclpy has no public view of the start-up overrides (params files and -p)
        if 'robot_config' not in getattr(self, '_parameter_overrides', {'robot_config': 0}):
            logger.warning(f'robot_config is not set for {node}: monitoring the default robot '
                           f"{robot_name!r} (set robot_config in a params file keyed '/**:', "
                           'or -p robot_config:=NAME)')

    def _say_unused_parameters(self, config) -> None:
        """
        Warn of start-up values (params files, ``-p``) for parameters this node does not have.

        rclpy drops them in silence.  The replay refuses them (``validate_parameters``, whose
        message, with its "did you mean", is used here); the node only warns, since a params
        file keyed ``/**`` may carry other nodes' parameters too.
        """
        overrides = getattr(self, '_parameter_overrides', {})   # no public view in rclpy
        unused = {name: override.value for name, override in overrides.items()
                  if not self.has_parameter(name) and not name.startswith(QOS_OVERRIDES)
                  and name not in GOVERNOR_PARAMETERS}     # tosm_governor's, beside it
        for name, value in sorted(unused.items()):
            try:
                validate_parameters({name: value}, parameter_table(config))
            except ParameterValueError as error:
                self.get_logger().warning(f'not used by {config.name}: {error}'.split(
                    '; known: ')[0])

    def _declare_parameters(self, config) -> None:
        """Declare every entry of the robot's parameter table (shared with the replay)."""
        if not self.has_parameter(PLAN_TOPICS):
            # Node only (the replay has no plans).  Dynamically typed: rclpy types an empty
            # list default BYTE_ARRAY and would then refuse the file's list of topic names.
            self.declare_parameter(PLAN_TOPICS, [], ParameterDescriptor(
                description='JointTrajectory topics of the arm controllers whose plans are '
                            'checked before they run (R15); none by default',
                read_only=True, dynamic_typing=True))
        for name, spec in parameter_table(config).items():
            if name == 'robot_config' or self.has_parameter(name):
                continue          # declared first (it names the robot), or configured before
            low, high = spec.limits or (None, None)
            self.declare_parameter(name, spec.default,
                                   _descriptor(spec.description, spec.read_only, low, high,
                                               spec.type_name == 'integer'))

    def _params(self) -> Dict[str, Any]:
        names = self.list_parameters([], 0).names
        return {p.name: p.value for p in self.get_parameters(names)}

    def _validate_parameters(self, parameters: List[Parameter]) -> SetParametersResult:
        """Validate the changed parameters together with the current ones."""
        values = self._params()
        values.update({p.name: p.value for p in parameters})
        try:
            check_together(values)
        except ParameterValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: List[Parameter]) -> None:
        names = {p.name for p in parameters}
        if names & set(LIVE_PARAMETERS):
            v = self._params()
            self.monitor.alarm.configure(v['warn_threshold'], v['critical_threshold'],
                                         v['hysteresis'], v['min_dwell'])
            self.get_logger().info(
                f"alarm thresholds: warn {v['warn_threshold']}, critical "
                f"{v['critical_threshold']}, hysteresis {v['hysteresis']}, dwell "
                f"{v['min_dwell']} s")
        for arm in self.robot.payloads:
            if f'payload.{arm}.mass' in names or f'payload.{arm}.com' in names:
                self._apply_payload(arm)

    def _apply_payload(self, arm: str) -> None:
        mass = float(self.get_parameter(f'payload.{arm}.mass').value)
        com = tuple(float(c) for c in self.get_parameter(f'payload.{arm}.com').value)
        self.robot.set_payload(arm, Payload(mass, com))
        self.get_logger().info(f'payload {arm}: {mass:g} kg at {com} m')

    # -- inputs --------------------------------------------------------------------------------

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _received(self, topic: str) -> float:
        """Record a receipt on ``topic`` for its rate and age; return the node time [s]."""
        now = self._now()
        times = self._receipts.setdefault(topic, [])
        times.append(now)
        if len(times) > 2000:
            del times[:1000]
        return now

    def _guarded(self, topic: str, feed: Callable[[], Optional[MonitorOutput]]
                 ) -> Optional[MonitorOutput]:
        """Run ``feed``; count a rejected message, and survive (and count) anything else."""
        try:
            return feed()
        except Exception as error:  # a monitor must outlive any single message
            self._reject(topic, error)
        return None

    def _reject(self, topic: str, error: Exception) -> None:
        """Count ``error`` as a rejection of ``topic``: its reason, or ``internal_error``."""
        if isinstance(error, InputRejected):
            self.monitor.reject(topic, error)
            return
        if not self.context.ok():
            return                   # shutting down: rcl calls fail, the message does not
        self.monitor.reject(topic, InputRejected('internal_error', repr(error)))
        self.get_logger().error(f'{topic}: message not processed: {error!r}',
                                throttle_duration_sec=1.0)

    def _ahead(self, topic: str, stamp, received: float) -> bool:
        """
        Reject (and count) a message stamped more than ``max_stamp_ahead`` after the node clock.

        Accepted, such a stamp would set its topic's order, and every good message after it
        would be rejected as out of order until time caught up.  Not judged while the clock
        has not started (simulated time before the first /clock message).
        """
        ahead = stamp.sec + stamp.nanosec * 1e-9 - received
        if ahead <= self._max_ahead or received <= 0.0:
            return False
        self.monitor.reject(topic, InputRejected(
            'future_stamp', f'stamp {ahead:.3f} s after the node clock (max_stamp_ahead '
            f'{self._max_ahead:g} s)'))
        return True

    def _on_joint_state(self, msg: JointState, topic: str) -> None:
        received = self._received(topic)
        if self._ahead(topic, msg.header.stamp, received):
            return
        start = time.perf_counter()
        try:        # _guarded inline, without a closure per input
            # The prediction is lazy too: only while ~/predicted_margin, ~/time_to_critical or
            # ~/state has a subscriber, here or in the live view (the alarm does not use it).
            predict = (self._pub_predicted.get_subscription_count() > 0
                       or self._pub_time_to_critical.get_subscription_count() > 0
                       or self._pub_state.get_subscription_count() > 0
                       or (self._live is not None and self._live.predicts()))
            output = self.monitor.joint_state(joint_state_sample(msg), topic, predict)
        except Exception as error:  # a monitor must outlive any single message
            self._reject(topic, error)
            return
        if output is not None:
            self._compute_us.append((time.perf_counter() - start) * 1e6)
            self._last_output_receipt = received
            self._stale_timer.reset()
            self._publish(output, msg.header.stamp)

    def _on_odometry(self, msg: Odometry) -> None:
        if self._ahead(self._odom_topic, msg.header.stamp, self._received(self._odom_topic)):
            return
        self._guarded(self._odom_topic,
                      lambda: self.monitor.odometry(odometry_sample(msg), self._odom_topic))

    def _on_imu(self, msg: Imu) -> None:
        if self._ahead(self._imu_topic, msg.header.stamp, self._received(self._imu_topic)):
            return
        self._guarded(self._imu_topic,
                      lambda: self.monitor.imu(imu_sample(msg), self._imu_topic))

    # -- outputs -------------------------------------------------------------------------------

    def subscribed_outputs(self) -> Dict[str, bool]:
        """
        Return which per-cycle outputs the next cycle builds and publishes.

        Returns
        -------
        dict
            Output name (``state``, ``margin``, ``axis_margins``, ``tip_over_moments``,
            ``critical_axis``, ``zmp``, ``predicted_margin``, ``time_to_critical``) to
            whether it has a subscriber now (lazy outputs, see the module docstring).

        """
        return {name: publisher.get_subscription_count() > 0
                for name, publisher in self._cycle_publishers.items()}

    def _publish(self, output: MonitorOutput, stamp) -> None:
        """
        Publish one evaluated state: the per-cycle outputs with subscribers, then the alarm.

        Parameters
        ----------
        output
            The monitor's output for the joint state.
        stamp
            builtin_interfaces/Time of the joint state: the stamp of the outputs.

        """
        result = output.result
        messages = self._messages
        self._sequence += 1         # every cycle, published or not: a gap = a lost message
        if self._pub_state.get_subscription_count():    # first: the controller's message
            alarm = self.monitor.alarm
            messages.fill_state(result, output.level, (alarm.warn, alarm.critical),
                                self._sequence, stamp, output.prediction)
            self._pub_state.publish(messages.state)
        # Lazy outputs, in the fixed order margin ... zmp (bench/latency.py relies on it).
        if self._pub_margin.get_subscription_count():
            messages.fill_margin(result)
            self._pub_margin.publish(messages.margin)
        if self._pub_axis_margins.get_subscription_count():
            messages.fill_axis_margins(result)
            self._pub_axis_margins.publish(messages.axis_margins)
        if self._pub_moments.get_subscription_count():
            messages.fill_tip_over_moments(result)
            self._pub_moments.publish(messages.tip_over_moments)
        if self._pub_critical.get_subscription_count():
            messages.fill_critical_axis(result, stamp)
            self._pub_critical.publish(messages.critical_axis)
        if self._pub_zmp.get_subscription_count():
            messages.fill_zmp(result, stamp)
            self._pub_zmp.publish(messages.zmp)
        limits = self._pub_limits.get_subscription_count()
        if (limits or self._pub_emergency.get_subscription_count()) and output.state is not None:
            self._publish_limits(output, stamp, bool(limits))
        prediction = output.prediction
        if prediction is not None:      # Kalman estimator only
            predicted = self._pub_predicted.get_subscription_count()
            time_left = self._pub_time_to_critical.get_subscription_count()
            if predicted or time_left:
                messages.fill_prediction(prediction)
            if predicted:
                self._pub_predicted.publish(messages.predicted_margin)
            if time_left:
                self._pub_time_to_critical.publish(messages.time_to_critical)
        if self._live is not None:
            self._live_guarded(self._log_live, output, stamp)
        if output.transition is not None:
            self._log_transition(output)
        if output.level != self._published_alarm:
            self._publish_alarm(output.level, f'{output.level.name}: φ = '
                                f'{float(result.margin):+.3f} on axis '
                                f'{int(result.critical_axis) + 1}', stamp)

    def _on_plan(self, msg: JointTrajectory, topic: str) -> None:
        """Check a planned arm trajectory before it runs (R15): ~/planned_margin, a log."""
        last = self.monitor.last_output
        if last is None or last.state is None or not self._fresh():
            self.get_logger().warning(f'plan on {topic} not checked: no fresh state of the '
                                      'robot', throttle_duration_sec=5.0)
            return
        try:
            plan = check_plan(self.evaluator, *trajectory_arrays(msg), current_q=last.q,
                              twist=last.state.twist, accel=last.state.accel,
                              gravity=last.state.gravity, critical=self.monitor.alarm.critical)
        except (ValueError, IndexError) as error:
            self._reject(topic, InputRejected('bad_plan', f'JointTrajectory: {error}'))
            return
        now = self.get_clock().now()
        start = msg.header.stamp
        stamped = bool(start.sec or start.nanosec)      # a zero stamp: "start now"
        # the plan's start from now [s]
        ahead = stamp_to_seconds(start) - now.nanoseconds * 1e-9 if stamped else 0.0
        message = JointState(name=list(PLAN_NAMES),
                             position=[plan.margin, plan.time + ahead, float(plan.axis + 1),
                                       plan.critical_time + ahead, plan.duration,
                                       float(len(plan.times))])
        message.header.stamp = start if stamped else now.to_msg()
        message.header.frame_id = self._header.frame_id
        self._pub_planned.publish(message)
        if not math.isnan(plan.critical_time):
            self.get_logger().warning(
                f'plan on {topic} reaches CRITICAL in {plan.critical_time + ahead:.2f} s on '
                f'axis {plan.axis + 1} (min φ {plan.margin:+.3f} at '
                f'{plan.time + ahead:.2f} s)')
        elif plan.margin <= self.monitor.alarm.warn:
            self.get_logger().info(f'plan on {topic} reaches WARN: min φ {plan.margin:+.3f} in '
                                   f'{plan.time + ahead:.2f} s on axis {plan.axis + 1}')

    def _admissible(self, output: MonitorOutput) -> AdmissibleSet:
        """Return an output's admissible set at φ_min = critical + ``limits_margin`` (R13)."""
        return self._limits.from_result(output.q, output.result, output.state.accel,
                                        self.monitor.alarm.critical + self._limits_margin)

    def _publish_limits(self, output: MonitorOutput, stamp, limits: bool) -> None:
        """Publish ~/emergency_stop_margin and, if ``limits``, ~/acceleration_limits (R13)."""
        state = output.state
        admissible = self._admissible(output)
        phi_min = admissible.phi_min
        emergency = float(admissible.margins(
            emergency_stop(state.twist, self._emergency_deceleration)).min())
        if self._pub_emergency.get_subscription_count():
            self._pub_emergency.publish(Float64(data=emergency))
        if limits:
            braking = self._limits.braking(state.q, state.dq, state.ddq, state.twist,
                                           state.accel, state.gravity, phi_min,
                                           current=admissible)
            message = self._limits_message
            message.header.stamp = stamp
            message.position = summary(admissible, braking, self._emergency_deceleration,
                                       emergency)
            self._pub_limits.publish(message)

    def _log_live(self, output: MonitorOutput, stamp) -> None:
        """Send the per-cycle outputs that a Foxglove client subscribes to (``--foxglove``)."""
        live, messages, result = self._live, self._messages, output.result
        time_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        if live.wants('state'):
            alarm = self.monitor.alarm
            messages.fill_state(result, output.level, (alarm.warn, alarm.critical),
                                self._sequence, stamp, output.prediction)
            live.log('state', None, time_ns, messages.state)
        for name, fill in (('margin', messages.fill_margin),
                           ('axis_margins', messages.fill_axis_margins),
                           ('tip_over_moments', messages.fill_tip_over_moments)):
            if live.wants(name):
                fill(result)
                live.log(name, getattr(messages, name), time_ns)
        for name, fill in (('critical_axis', messages.fill_critical_axis),
                           ('zmp', messages.fill_zmp)):
            if live.wants(name):
                fill(result, stamp)
                live.log(name, getattr(messages, name), time_ns)
        if output.prediction is not None and (live.wants('predicted_margin')
                                              or live.wants('time_to_critical')):
            messages.fill_prediction(output.prediction)
            live.log('predicted_margin', messages.predicted_margin, time_ns)
            live.log('time_to_critical', messages.time_to_critical, time_ns)

    def _log_transition(self, output: MonitorOutput) -> None:
        if not self.context.ok():
            return        # shutting down: rcl fails every log line ("context is invalid")
        tr = output.transition
        text = (f'alarm {tr.previous.name} -> {tr.level.name} at t = '
                f'{tr.time - self.monitor.first_stamp:+.3f} s: '
                f'φ = {tr.margin:+.3f}, critical axis {int(output.result.critical_axis) + 1}')
        # rclpy loggers refuse a different severity from one call site: one call per level.
        if tr.level is AlarmLevel.CRITICAL:
            self.get_logger().error(text)
        elif tr.level is AlarmLevel.WARN:
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    def _publish_alarm(self, level: Optional[AlarmLevel], text: str, stamp=None) -> None:
        last = self.monitor.last_output
        margin = float(last.result.margin) if last else float('nan')
        axis = int(last.result.critical_axis) if last else -1
        if level is None and isinstance(self._published_alarm, AlarmLevel):
            self.get_logger().warning(f'alarm {self._published_alarm.name} -> STALE: {text}')
        self._published_alarm = level
        self._alarm_message = outputs.alarm_message(
            stamp if stamp is not None else self.get_clock().now().to_msg(), level, margin,
            axis, text, self._hardware_id, self._alarm_name)
        self._pub_alarm.publish(self._alarm_message)
        self._log_live_now('alarm', self._alarm_message)

    def _log_live_now(self, name: str, message, time_ns: Optional[int] = None) -> None:
        """Send ``message`` to a Foxglove client of ``name`` (default log time: now)."""
        if self._live is not None:
            self._live_guarded(self._live.log, name, message, self.get_clock().now().nanoseconds
                               if time_ns is None else time_ns)

    def _live_guarded(self, send: Callable[..., None], *args: Any) -> None:
        """Run ``send(*args)`` for the live view; log, never raise: it must not stop the node."""
        try:
            send(*args)
        except Exception as error:  # a side view must never stop the monitor
            self.get_logger().error(f'Foxglove live view: {error!r}', throttle_duration_sec=5.0)

    @property
    def acceleration_limits(self) -> AccelerationLimits:
        """Return the admissible-acceleration calculator of the monitored robot (R13)."""
        return self._limits

    @property
    def base_frame(self) -> str:
        """Return the robot's base frame (the frame of every stamped output)."""
        return self._header.frame_id

    @property
    def hardware_id(self) -> str:
        """Return the hardware id of this monitor's /diagnostics statuses."""
        return self._hardware_id

    def is_fresh(self) -> bool:
        """Return True while the latest margin is younger than ``stale_timeout``."""
        return self._fresh()

    def _fresh(self) -> bool:
        stale_timeout = self.get_parameter('stale_timeout').value
        return (self._last_output_receipt is not None
                and self._now() - self._last_output_receipt < stale_timeout)

    def _on_stale_timer(self) -> None:
        """No margin for ``stale_timeout``: the alarm goes STALE, naming the cause."""
        if not self.context.ok():
            return        # shutting down: rcl fails every log line ("context is invalid")
        self._stale_timer.cancel()        # until the next margin restarts it
        if self._published_alarm is not None:
            self._publish_alarm(None, self._stale_reason(self._now()))

    def _on_diagnostics_timer(self) -> None:
        if not self.context.ok():
            return        # shutting down: rcl fails every log line ("context is invalid")
        now = self._now()
        fresh = self._fresh()
        if not fresh and self._published_alarm is not None:
            self._publish_alarm(None, self._stale_reason(now))
        values = []
        last = self.monitor.last_output
        if last is not None:
            values += outputs.margin_values(last.level, float(last.result.margin),
                                            int(last.result.critical_axis), last.stamp)
        for topic, stats in sorted(self.monitor.stats.items()):
            times = self._receipts.get(topic, [])
            recent = [t for t in times if now - t <= 1.0]
            age = now - times[-1] if times else float('inf')
            values += [(f'{topic}: age [s]', f'{age:.3f}'),
                       (f'{topic}: rate [Hz]', len(recent)),
                       (f'{topic}: accepted', stats.accepted)]
            for reason, count in sorted(stats.rejected.items()):
                values.append((f'{topic}: rejected {reason}', count))
            if stats.time_resets:
                values.append((f'{topic}: time resets', stats.time_resets))
            if stats.velocities_unused:
                values.append((f'{topic}: velocities not used (contradict the positions)',
                               stats.velocities_unused))
            if stats.last_reason:
                values.append((f'{topic}: last rejection', stats.last_reason))
        imu_noise = self.monitor.imu_noise()
        if imu_noise is not None:
            for key, label, unit in (('accel', 'accelerometer', 'm/s²'),
                                     ('gyro', 'gyro', 'rad/s')):
                if imu_noise[f'{key}_sigma'] is not None:
                    values.append((f'IMU {label} noise measured [{unit}]',
                                   f"{imu_noise[f'{key}_sigma']:.4g} (configured "
                                   f"{imu_noise[f'{key}_configured']:g})"))
        for kind, noise in (self.monitor.joint_noise() or {}).items():
            measured = 'not yet' if noise['measured'] is None else f"{noise['measured']:.3g}"
            unit = 'm' if kind == 'prismatic' else 'rad'
            values.append((f'{kind} joint position noise used [{unit}]',
                           f"{noise['used']:.3g} (measured {measured}, configured "
                           f"{noise['configured']:.3g})"))
        if self._compute_us:
            values += [('compute mean [µs]', f'{np.mean(self._compute_us):.1f}'),
                       ('compute max [µs]', f'{np.max(self._compute_us):.1f}')]
            self._compute_us.clear()
        if not fresh:
            level, message = DiagnosticStatus.STALE, self._stale_reason(now)
        else:
            level, message = outputs.margin_status(last.level, float(last.result.margin),
                                                   int(last.result.critical_axis))
        level, message = self._locked_joint_report(level, message, values)
        if imu_noise is not None and imu_noise['vibration'] and level == DiagnosticStatus.OK:
            level = DiagnosticStatus.WARN
            message += (' (IMU noisier than configured: vibration? see '
                        "'IMU ... noise measured')")
        rejected_recently = [f'{topic}: {stats.last_reason}' for topic, stats in
                             sorted(self.monitor.stats.items()) if stats.last_reason]
        if rejected_recently and level == DiagnosticStatus.OK:
            message += f' (inputs rejected: {rejected_recently[-1]})'
        for stats in self.monitor.stats.values():
            stats.last_reason = ''
        diagnostics = outputs.diagnostic_array(
            self.get_clock().now().to_msg(), level, message, self._hardware_id, values,
            self._diagnostic_name)
        self._pub_diagnostics.publish(diagnostics)
        self._log_live_now('/diagnostics', diagnostics)
        if self._alarm_message is not None:      # the WebSocket protocol has no latching:
            self._log_live_now('alarm', self._alarm_message)   # a late client gets it here

    def _locked_joint_report(self, level: bytes, message: str, values: list
                             ) -> Tuple[bytes, str]:
        """Add locked joints that the data move: a WARN at least while one is off now."""
        moved = self.monitor.locked_motion
        if not moved:
            return level, message
        source = Path(self.robot.config.source).name
        for joint, m in sorted(moved.items()):
            values += [(f'locked joint {joint}: deviation [{m.unit}]', f'{m.last_deviation:+.4g}'),
                       (f'locked joint {joint}: max deviation [{m.unit}]',
                        f'{m.max_deviation:.4g}'),
                       (f'locked joint {joint}: tolerance [{m.unit}]', f'{m.tolerance:.4g}'),
                       (f'locked joint {joint}: joint states beyond', m.samples)]
            if joint not in self._locked_logged:
                self._locked_logged.add(joint)
                self.get_logger().warning(
                    f'{joint} is locked at {m.lock_value:g} {m.unit} by {source}, but joint '
                    f'states move it {m.last_deviation:+.3g} {m.unit} from there (tolerance '
                    f'{m.tolerance:.3g} {m.unit}): the margins assume it locked; monitor it or '
                    'lock it at its real value')
        current = [m for m in moved.values() if m.current]
        if not current:
            return level, message
        worst = max(current, key=lambda m: m.moment_bound)
        more = f' (+{len(current) - 1} more)' if len(current) > 1 else ''
        text = (f'locked joint {worst.joint} is {worst.last_deviation:+.3g} {worst.unit} from '
                f'its lock value {worst.lock_value:g} in {source}{more}: margins may be off by '
                f'up to {worst.moment_bound:.2g} N·m')
        if level == DiagnosticStatus.OK:
            return DiagnosticStatus.WARN, f'{text}; {message}'
        return level, f'{message}; {text}'

    def _stale_reason(self, now: float) -> str:
        problem = self.monitor.problem or 'no new joint state'
        rejected = self.monitor.recent_rejection
        if rejected:
            problem = (f'last rejected input: {rejected}' if self.monitor.problem is None
                       else f'{problem}; last rejected input: {rejected}')
        if self._last_output_receipt is None:
            return f'no margin yet: {problem}'
        return f'no margin for {now - self._last_output_receipt:.2f} s: {problem}'

    def _on_markers_timer(self) -> None:
        if not self.context.ok():
            return        # shutting down: rcl fails every log line ("context is invalid")
        last = self.monitor.last_output
        live = self._live is not None and self._live.wants('markers')
        if (last is None or not self._fresh()
                or not (live or self._pub_markers.get_subscription_count())):
            return            # lazy: nobody to draw for, or nothing fresh to draw
        header = Header(stamp=outputs.seconds_to_stamp(last.stamp),
                        frame_id=self._header.frame_id)
        v = self._params()
        com = self.evaluator.center_of_mass(last.q)
        admissible = None if last.state is None else self._admissible(last)
        markers = outputs.markers(last.result, self.robot.polygon, com, header,
                                  v['warn_threshold'], v['critical_threshold'], admissible)
        self._pub_markers.publish(markers)
        if live:
            self._log_live_now('markers', markers, last.stamp_ns or round(last.stamp * 1e9))

    def _on_log_timer(self) -> None:
        if not self.context.ok():
            return        # shutting down: rcl fails every log line ("context is invalid")
        last = self.monitor.last_output
        if last is None or not self._fresh():
            self.get_logger().info(f'no margin: {self._stale_reason(self._now())}')
            return
        start, end = last.result.critical_edge
        self.get_logger().info(
            f'φ = {float(last.result.margin):+.3f} [{last.level.name}], critical axis '
            f'{int(last.result.critical_axis) + 1} ({start[0]:+.2f}, {start[1]:+.2f}) → '
            f'({end[0]:+.2f}, {end[1]:+.2f}) m, ZMP margin {last.result.zmp_distance:+.3f} m')


class TosmMonitorLifecycleNode(TosmMonitorNode, LifecycleNode):
    """
    The monitor as a managed (lifecycle) node: ``tosm_monitor_lifecycle_node``.

    Starts unconfigured, with only the lifecycle services.  *configure* declares the
    parameters and loads and validates the robot model (a bad model or parameter fails the
    transition, logged with its cause, and the node stays unconfigured); *activate* creates
    the publishers, subscriptions and timers and publishes the start-up alarm; *deactivate*
    publishes a STALE alarm naming the transition and destroys them, so an inactive monitor
    neither takes input nor leaves a fresh-looking margin behind; *cleanup* releases the
    model.  The parameters stay declared across cleanup, and the read-only ones (the robot
    among them) keep their values: to monitor another robot, start another node.
    """

    MANAGED = True

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and validate the robot model and parameters; build the monitor."""
        try:
            self._configure()
        except Exception as error:   # rclpy would turn it into ERROR without a word
            self.get_logger().error(f'configure failed: {error}')
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the inputs and publish the outputs."""
        try:
            self._activate()
        except Exception as error:   # e.g. the --foxglove port is taken: undo, stay inactive
            self.get_logger().error(f'activate failed: {error}')
            self._deactivate(f'inactive: activation failed: {error}')
            return TransitionCallbackReturn.FAILURE
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop: a STALE alarm, then no subscriptions, publishers or timers."""
        self._deactivate('inactive: the node was deactivated (lifecycle)')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the model and the monitor."""
        self._cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Undo whatever the node's state holds."""
        self._deactivate('shutting down (lifecycle)')
        self._cleanup()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Log a transition that raised, undo everything, go back to unconfigured."""
        self.get_logger().error(f'lifecycle error in {state.label}: undoing everything')
        self._deactivate('error (lifecycle): the node was reset')
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS


def build_parser(program: str) -> argparse.ArgumentParser:
    """Return the parser of the node's own options (everything else goes to ROS)."""
    parser = argparse.ArgumentParser(
        prog=program, description='Tip-over stability monitor (ROS 2 node). ROS arguments '
        'follow --ros-args: --params-file FILE, -p NAME:=VALUE, -r __ns:=/robot1.')
    parser.add_argument('--foxglove', nargs='?', type=int, const=8765, default=None,
                        metavar='PORT', help='also serve the outputs live over the Foxglove '
                        'WebSocket protocol on PORT (default 8765; 0: any free port), for a '
                        'Foxglove app without ROS')
    parser.add_argument('--foxglove-host', default='0.0.0.0', metavar='HOST',
                        help='address the live view listens on (default 0.0.0.0: every '
                        'interface, as foxglove_bridge; 127.0.0.1: this machine only)')
    return parser


def run_nodes(node_class: type, args: Optional[List[str]], program: str,
              extra: Optional[Callable[[Node], List[Node]]] = None) -> int:
    """
    Run ``node_class`` until Ctrl-C or shutdown; return the exit code (2: bad configuration).

    ``extra(node)`` returns more nodes spun in the same executor (the governor).
    """
    argv = list(sys.argv if args is None else args)
    options = build_parser(program).parse_args(remove_ros_args(argv)[1:])
    stop = ros_context.init(argv)
    node = None
    others: List[Node] = []
    code = 0
    try:
        foxglove = (None if options.foxglove is None
                    else (options.foxglove_host, options.foxglove))
        node = node_class(foxglove=foxglove)
        others = extra(node) if extra is not None else []
        gc.freeze()     # what was built so far (the plain node: model, messages) stays
        executor = SingleThreadedExecutor()
        for each in [node] + others:
            executor.add_node(each)
        ros_context.spin(executor, stop)     # until SIGINT / SIGTERM, callbacks finished
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, ParameterError, ParameterException) as error:
        print(f'{program}: configuration error: {error}', file=sys.stderr)
        code = 2
    finally:
        ros_context.ignore_late_signals()    # a second Ctrl-C must not cut the clean-up short
        for each in others:
            each.destroy_node()
        if node is not None:
            node.destroy_node()
        ros_context.try_shutdown()
    return code


def main(args: Optional[List[str]] = None) -> int:
    """Run the node until Ctrl-C or shutdown; return the exit code (2: bad configuration)."""
    return run_nodes(TosmMonitorNode, args, 'tosm_monitor_node')


def main_lifecycle(args: Optional[List[str]] = None) -> int:
    """Run the managed node (``TosmMonitorLifecycleNode``) until Ctrl-C or shutdown."""
    return run_nodes(TosmMonitorLifecycleNode, args, 'tosm_monitor_lifecycle_node')


if __name__ == '__main__':
    sys.exit(main())
