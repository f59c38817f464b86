"""
Shared pieces of the rclpy tests: a private context with the node and a probe node.

``Harness`` runs a ``TosmMonitorNode`` and a probe node (publishers of the inputs, recording
subscribers of every output) on one ``SingleThreadedExecutor`` spun by the test thread, in a
fresh ``Context``.  Inputs are sent in lock-step: ``send`` publishes a message and spins until
the node has counted it (accepted or rejected), so the tests know exactly what the node saw.
All waits are bounded.
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
from pathlib import Path
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64, Float64MultiArray
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.resources import robot_config_path
from tosm_monitor.ros.node import TosmMonitorNode
from tosm_monitor.ros.outputs import ALARM_NAME, DIAGNOSTIC_NAME
from visualization_msgs.msg import Marker, MarkerArray

ROBOT = 'reference_dual_arm'
NODE = '/tosm_monitor'
STEP_NS = 10_000_000                      # input period in stamp time: 10 ms
BASE_NS = 100 * 1_000_000_000            # stamps start at t = 100 s
TWIST = (0.3, 0.0, 0.0, 0.0, 0.0, 0.4)   # constant platform twist: zero acceleration

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
RECORD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                    reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

# Fast periods so that staleness shows within a fraction of a second; no periodic log lines.
FAST = {'diagnostics_period': 0.05, 'stale_timeout': 0.3, 'markers_period': 0.05,
        'log_period': 0.0, 'estimator': 'lowpass'}
# The pipeline tests use the low-pass estimator: measured velocities pass through unchanged and
# constant ones give q̈ = 0 exactly, so every margin is known in closed form.  The Kalman
# estimator (the default) is tested over DDS in test_node_prediction.py, its numbers in
# test_monitor_deferred.py and test_estimation_accuracy.py.


@functools.lru_cache(maxsize=None)
def core(robot: str = ROBOT) -> StabilityEvaluator:
    """Return a reference evaluator with the robot's configured payloads (do not mutate)."""
    return StabilityEvaluator(RobotModel.load(robot_config_path(robot)))


def readme_topic_table() -> Dict[str, Tuple[str, str]]:
    """Return {topic as written (``~/margin``): (type, QoS)} of the README's node topic table."""
    text = (Path(__file__).resolve().parent.parent / 'README.md').read_text()
    table = text[text.index('| topic | type | QoS | |'):]
    found = {}
    for row in table.split('\n')[2:]:
        if not row.startswith('|'):
            break
        cells = [c.strip() for c in row.strip('|').split('|')]
        found[cells[0].split('`')[1]] = (cells[1], cells[2])
    return found


def joint_names(robot: str = ROBOT) -> Tuple[str, ...]:
    """Return the monitored joints in state order."""
    return tuple(core(robot).robot.joint_names)


def stamp(ns: int) -> Time:
    """Return a builtin_interfaces/Time for ``ns`` nanoseconds."""
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def tick(k: int) -> int:
    """Return the stamp of input tick ``k`` [ns]."""
    return BASE_NS + k * STEP_NS


def key(time_msg: Time) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return time_msg.sec * 1_000_000_000 + time_msg.nanosec


def joint_state(ns: int, names: Sequence[str], positions: Sequence[float],
                velocities: Optional[Sequence[float]] = None) -> JointState:
    """Return a JointState stamped ``ns``; zero measured velocities unless given."""
    msg = JointState()
    msg.header.stamp = stamp(ns)
    msg.name = list(names)
    msg.position = [float(v) for v in positions]
    if velocities is None:
        velocities = np.zeros(len(names))
    msg.velocity = [float(v) for v in velocities]
    return msg


def odometry(ns: int, twist: Sequence[float] = TWIST, child: str = 'base_link') -> Odometry:
    """Return an Odometry stamped ``ns`` with the twist [v; ω] in ``child``."""
    msg = Odometry()
    msg.header.stamp = stamp(ns)
    msg.header.frame_id = 'odom'
    msg.child_frame_id = child
    linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
    linear.x, linear.y, linear.z, angular.x, angular.y, angular.z = (float(v) for v in twist)
    return msg


def imu(ns: int, acceleration: Sequence[float], frame: str = 'base_link') -> Imu:
    """Return an Imu stamped ``ns``: level orientation, specific force ``acceleration``."""
    msg = Imu()
    msg.header.stamp = stamp(ns)
    msg.header.frame_id = frame
    msg.orientation.w = 1.0
    a = msg.linear_acceleration
    a.x, a.y, a.z = (float(v) for v in acceleration)
    return msg


def expected_result(q: Sequence[float], dq: Optional[Sequence[float]] = None,
                    twist: Sequence[float] = TWIST,
                    evaluator: Optional[StabilityEvaluator] = None):
    """Return the core's result for a state with constant velocities (q̈ = 0, a = 0)."""
    evaluator = evaluator or core()
    n = len(q)
    return evaluator.evaluate(np.asarray(q, dtype=float),
                              np.zeros(n) if dq is None else np.asarray(dq, dtype=float),
                              np.zeros(n), np.asarray(twist, dtype=float), np.zeros(6))


@dataclass
class Status:
    """A received DiagnosticStatus with its header stamp and the local receipt time."""

    stamp: int
    level: bytes
    message: str
    values: Dict[str, str]
    received: float

    def text(self) -> str:
        """Return the message and every value as one string (to look for a cause)."""
        return ' | '.join([self.message] + [f'{k}: {v}' for k, v in self.values.items()])


def _status(msg: DiagnosticArray, name: str) -> Optional[Status]:
    for status in msg.status:
        if status.name == name:
            return Status(key(msg.header.stamp), status.level, status.message,
                          {kv.key: kv.value for kv in status.values}, time.monotonic())
    return None


def level_name(level: bytes) -> str:
    """Return OK / WARN / ERROR / STALE for a DiagnosticStatus level."""
    return {DiagnosticStatus.OK: 'OK', DiagnosticStatus.WARN: 'WARN',
            DiagnosticStatus.ERROR: 'ERROR', DiagnosticStatus.STALE: 'STALE'}[level]


class Probe:
    """
    A test node in its own context: input publishers and recording output subscribers.

    Parameters
    ----------
    qos
        QoS of the input publishers.
    joint_topics, odom_topic, imu_topic
        Input topics to publish on ('' = none).
    node
        Name of the monitor node whose outputs are recorded.

    """

    def __init__(self, qos: QoSProfile = RELIABLE, joint_topics: Sequence[str] = ('joint_states',),
                 odom_topic: str = 'odom', node: str = NODE, context: Optional[Context] = None,
                 imu_topic: str = ''):
        self.own_context = context is None
        self.context = Context() if context is None else context
        if self.own_context:
            rclpy.init(args=[], context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.probe = rclpy.create_node('tosm_test_probe', context=self.context)
        self.executor.add_node(self.probe)
        self.publishers = {topic: self.probe.create_publisher(JointState, topic, qos)
                           for topic in joint_topics}
        if odom_topic:
            self.publishers[odom_topic] = self.probe.create_publisher(Odometry, odom_topic, qos)
        if imu_topic:
            self.publishers[imu_topic] = self.probe.create_publisher(Imu, imu_topic, qos)
        self.margins: List[float] = []
        self.axis_margins: List[List[float]] = []
        self.moments: List[List[float]] = []
        self.critical: List[Marker] = []
        self.zmp: List[PointStamped] = []
        self.markers: List[MarkerArray] = []
        self.alarms: List[Status] = []
        self.diagnostics: List[Status] = []
        sub = self.probe.create_subscription
        self.subscriptions = [
            sub(Float64, f'{node}/margin', lambda m: self.margins.append(m.data), RECORD),
            sub(Float64MultiArray, f'{node}/axis_margins',
                lambda m: self.axis_margins.append(list(m.data)), RECORD),
            sub(Float64MultiArray, f'{node}/tip_over_moments',
                lambda m: self.moments.append(list(m.data)), RECORD),
            sub(Marker, f'{node}/critical_axis', self.critical.append, RECORD),
            sub(PointStamped, f'{node}/zmp', self.zmp.append, RECORD),
            sub(DiagnosticArray, f'{node}/alarm', self._on_alarm, LATCHED),
            sub(DiagnosticArray, '/diagnostics', self._on_diagnostics, RECORD),
        ]
        self.marker_subscription = sub(MarkerArray, f'{node}/markers', self.markers.append,
                                       RECORD)

    def _on_alarm(self, msg: DiagnosticArray) -> None:
        status = _status(msg, ALARM_NAME)
        if status is not None:
            self.alarms.append(status)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        status = _status(msg, DIAGNOSTIC_NAME)
        if status is not None:
            self.diagnostics.append(status)

    # -- spinning --------------------------------------------------------------------------

    def spin_until(self, condition: Callable[[], bool], timeout: float = 10.0) -> bool:
        """Spin until ``condition()`` holds; return False after ``timeout`` [s] of wall time."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def spin_for(self, duration: float) -> None:
        """Spin for ``duration`` [s] of wall time (for checks that something does NOT come)."""
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)

    def wait_connected(self, timeout: float = 20.0) -> None:
        """Wait until every input has a subscriber and every output a publisher."""
        subs = self.subscriptions + [self.marker_subscription]
        assert self.spin_until(
            lambda: all(p.get_subscription_count() > 0 for p in self.publishers.values())
            and all(s.get_publisher_count() > 0 for s in subs), timeout), \
            'the monitor node and the probe did not discover each other'

    def zmp_stamps(self) -> List[int]:
        """Return the stamps of the received ZMP messages [ns], in order."""
        return [key(m.header.stamp) for m in self.zmp]

    def wait_output(self, ns: int, timeout: float = 10.0) -> None:
        """Wait until the whole output cycle of the joint state stamped ``ns`` arrived."""
        def complete():
            n = len(self.zmp)
            return (n > 0 and key(self.zmp[-1].header.stamp) >= ns and len(self.margins) == n
                    and len(self.axis_margins) == n and len(self.moments) == n
                    and len(self.critical) == n)
        assert self.spin_until(complete, timeout), f'no complete output cycle for stamp {ns}'
        assert ns in self.zmp_stamps()

    def wait_status(self, kind: str, condition: Callable[[Status], bool], after: int = 0,
                    timeout: float = 10.0) -> Status:
        """Wait for a matching 'diagnostics' or 'alarm' status received from index ``after``."""
        records = self.diagnostics if kind == 'diagnostics' else self.alarms
        found: List[Status] = []

        def check():
            found[:] = [s for s in records[after:] if condition(s)]
            return bool(found)

        assert self.spin_until(check, timeout), (
            f'no {kind} status as expected within {timeout} s; last: '
            f'{records[-1].text() if records else None!r}')
        return found[0]

    def close(self) -> None:
        """Destroy the probe and, if it owns it, shut its context down."""
        self.executor.shutdown(timeout_sec=1.0)
        self.probe.destroy_node()
        if self.own_context:
            rclpy.try_shutdown(context=self.context)


class Harness(Probe):
    """
    The monitor node in-process with a probe, on one executor in a fresh context.

    Parameters
    ----------
    overrides
        Node parameters on top of ``FAST``.
    qos
        QoS of the probe's input publishers.

    """

    def __init__(self, overrides: Optional[dict] = None, qos: QoSProfile = RELIABLE):
        params = dict(FAST)
        params.update(overrides or {})
        self.params = params
        topics = params.get('joint_state_topics', ['joint_states'])
        odom_topic = params.get('odom_topic', 'odom')
        imu_topic = params.get('imu_topic', 'imu') if params.get('use_imu') else ''
        context = Context()
        rclpy.init(args=[], context=context)
        self.node: Optional[TosmMonitorNode] = None
        try:
            self.node = TosmMonitorNode(
                context=context,
                parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
            super().__init__(qos, topics, odom_topic, NODE, context, imu_topic)
            self.executor.add_node(self.node)
        except BaseException:
            if self.node is not None:
                self.node.destroy_node()
            rclpy.try_shutdown(context=context)
            raise
        self.wait_connected()
        self.wait_matched_by_node()
        # The latched start-up alarm, so that later alarms can be told apart from it.
        assert self.spin_until(lambda: self.alarms, 10.0), 'no start-up alarm'

    def wait_matched_by_node(self, timeout: float = 20.0) -> None:
        """
        Wait until the node's publishers count every probe subscription.

        The per-cycle outputs are lazy: the node publishes one only while its publisher
        counts a subscriber, which the middleware may report a little later than the probe
        sees the publisher.
        """
        publishers = {p.topic_name: p for p in self.node.publishers}
        subs = self.subscriptions + [self.marker_subscription]
        assert self.spin_until(
            lambda: all(publishers[s.topic_name].get_subscription_count() > 0 for s in subs),
            timeout), 'the monitor node did not match the probe subscriptions'

    def record(self, msg_type, name: str, convert: Optional[Callable] = None,
               timeout: float = 20.0) -> list:
        """
        Subscribe to the node's output ``~/<name>``; return the list its messages go to.

        Each message as it is, or ``convert(message)``.  Waits until the node's publisher
        counts the subscription (lazy outputs: see ``wait_matched_by_node``).
        """
        received: list = []
        topic = f'{NODE}/{name}'
        self.probe.create_subscription(
            msg_type, topic, received.append if convert is None
            else (lambda msg: received.append(convert(msg))), RECORD)
        publisher = next(p for p in self.node.publishers if p.topic_name == topic)
        assert self.spin_until(lambda: publisher.get_subscription_count() > 0, timeout), \
            f'the monitor node did not match the probe subscription to {topic}'
        return received

    def processed(self, topic: str) -> int:
        """Return how many messages of ``topic`` the node has counted."""
        stats = self.node.monitor.stats.get(topic)
        return 0 if stats is None else stats.accepted + sum(stats.rejected.values())

    def send(self, topic: str, msg) -> None:
        """Publish ``msg`` on ``topic`` and spin until the node has processed it."""
        before = self.processed(topic)
        for _ in range(3):           # best-effort delivery: resend if it was lost
            self.publishers[topic].publish(msg)
            if self.spin_until(lambda: self.processed(topic) > before, 3.0):
                return
        raise AssertionError(f'{topic}: message not processed by the node')

    def send_joints(self, msg: JointState, topic: str = 'joint_states') -> bool:
        """Send a joint state; if it produced a margin, wait for its outputs; return that."""
        last = self.node.monitor.last_output
        self.send(topic, msg)
        output = self.node.monitor.last_output
        if output is None or output is last:
            return False
        self.wait_output(key(msg.header.stamp))
        return True

    def send_state(self, k: int, q: Sequence[float], dq: Optional[Sequence[float]] = None,
                   twist: Sequence[float] = TWIST, odom: bool = True) -> bool:
        """Send odometry then the full joint state for tick ``k``; return if a margin came."""
        if odom:
            self.send('odom', odometry(tick(k), twist))
        return self.send_joints(joint_state(tick(k), joint_names(), q, dq))

    def close(self) -> None:
        """Destroy both nodes and shut the context down."""
        self.executor.shutdown(timeout_sec=1.0)
        if self.node is not None:
            self.node.destroy_node()
        self.probe.destroy_node()
        rclpy.try_shutdown(context=self.context)
