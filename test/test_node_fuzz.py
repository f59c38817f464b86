"""
Fuzz a live ``TosmMonitorNode`` with malformed JointState and Odometry messages.

Hypothesis builds sequences of steps: runs of good messages along a constant-velocity
trajectory, messages with one defect each (NaN/inf, mismatched lengths, duplicate, unknown or
no names, stamps not after the previous one, wrong odometry child frame), messages with
several random defects at once, and accepted-but-unusual ones (a subset of the joints, the
joints in another order, garbage in fields the node does not read).  Each message is fed to
one live node, most by calling its subscription callbacks, more than 1,000 over DDS, and
checked against an oracle written from the documented rules (README, "Fail closed"):

* the node never raises, and stays responsive over DDS;
* every message moves exactly one counter by one: ``accepted``, or ``rejected <reason>`` with
  the reason of its defect (one of them, for several) — and ``/diagnostics`` reports the same
  totals as the oracle;
* a rejected message changes nothing and produces no margin;
* an accepted message produces a margin exactly when every joint is fresh and warmed up and
  odometry is fresh and warmed up, equal (1e-9) to ``StabilityEvaluator.evaluate`` on the
  message state: q from the positions, q̇ the measured velocities and, the velocity and twist
  being constant, q̈ and the platform acceleration zero;
* after each sequence a few good messages bring the margin back.

Stamps going back are rejected unless ``TIME_RESET_SAMPLES`` in a row restart the source
(time went back); the fuzzer provokes that too.  The tests at the end replay inputs that once
wedged the node.
"""

from collections import Counter, OrderedDict
import itertools
import math
import os
from pathlib import Path
import time
from typing import Optional, Tuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from hypothesis import given, HealthCheck, settings, strategies as st
from nav_msgs.msg import Odometry
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from tosm_monitor.conversions import MAX_RATE
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.monitor import MonitorSettings, StabilityMonitor, TIME_RESET_SAMPLES
from tosm_monitor.resources import robot_config_path
from tosm_monitor.ros.node import TosmMonitorNode
from tosm_monitor.ros.outputs import seconds_to_stamp

ROBOT = RobotModel.load(robot_config_path('reference_dual_arm'))
NAMES = tuple(ROBOT.joint_names)
N = len(NAMES)
BASE_FRAME = ROBOT.config.base_frame
PARAMS = str(Path(__file__).resolve().parents[1] / 'config' / 'params'
             / 'reference_dual_arm.yaml')
JOINT_TOPIC, ODOM_TOPIC = 'joint_states', 'odom'
DT = 0.002                # joint-state period [s]
ODOM_PERIOD = 0.01        # odometry period inside good runs [s]
DIRECT_EXAMPLES, DDS_EXAMPLES = 220, 30
MIN_MALFORMED, MIN_DDS_MESSAGES = 10_000, 1_000
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE)

# -- strategies ------------------------------------------------------------------------------

NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
ANY_FLOAT = st.one_of(NON_FINITE, st.floats(-10.0, 10.0), st.floats())
TEXT = st.text(st.characters(exclude_categories=('Cs', 'Cc')), min_size=1, max_size=12)
UNKNOWN_NAME = TEXT.filter(lambda s: s not in NAMES)
WRONG_FRAME = TEXT.filter(lambda s: s != BASE_FRAME)
SUBSET = st.lists(st.integers(0, N - 1), min_size=1, max_size=N - 1, unique=True)
JOINTS = st.one_of(st.just(list(range(N))), SUBSET)
OLD_STAMP = st.one_of(st.just(('same', 0.0)), st.just(('zero', 0.0)),
                      st.tuples(st.just('earlier'), st.floats(1e-6, 5.0)))


@st.composite
def _wrong_length(draw, velocity: bool):
    joints = draw(JOINTS)
    bad = [len(joints)] + ([0] if velocity else [])
    return joints, draw(st.integers(0, N + 3).filter(lambda k: k not in bad))


@st.composite
def _duplicate(draw):
    joints = draw(JOINTS)
    extra = draw(st.sampled_from(joints))
    where = draw(st.integers(0, len(joints)))
    return joints[:where] + [extra] + joints[where:]


@st.composite
def _non_finite(draw):
    joints = draw(JOINTS)
    field = draw(st.sampled_from(['position', 'velocity']))
    bad = draw(st.lists(st.tuples(st.integers(0, len(joints) - 1), NON_FINITE), min_size=1,
                        max_size=3))
    return joints, field, bad


@st.composite
def _unknown(draw):
    joints = draw(JOINTS)
    where = draw(st.integers(0, len(joints)))
    replace = draw(st.booleans()) and where < len(joints)
    return joints, where, replace, draw(UNKNOWN_NAME)


@st.composite
def _chaos_joint(draw):
    names = draw(st.lists(st.one_of(st.sampled_from(NAMES), UNKNOWN_NAME), max_size=N + 2))
    positions = draw(st.lists(ANY_FLOAT, max_size=N + 2))
    velocities = draw(st.lists(ANY_FLOAT, max_size=N + 2))
    return names, positions, velocities


GOOD_JOINT_STEP = st.one_of(
    st.tuples(st.just('good'), st.integers(1, 6)),
    st.tuples(st.just('permuted'), st.permutations(range(N))),
    st.tuples(st.just('subset'), SUBSET),
    st.tuples(st.just('ignored_fields'), st.lists(ANY_FLOAT, max_size=N + 2), TEXT),
    st.tuples(st.just('pause'), st.floats(0.005, 0.35)),     # gaps: restarts, stale inputs
    # The publisher's clock jumps back (a simulation reset): a run of joint states from an
    # earlier time; the TIME_RESET_SAMPLES-th restarts the source.
    st.tuples(st.just('clock_back'), st.integers(1, TIME_RESET_SAMPLES + 2),
              st.floats(0.05, 5.0)),
)
BAD_JOINT_STEP = st.one_of(
    st.tuples(st.just('empty'), st.integers(0, 3), st.integers(0, 3)),
    st.tuples(st.just('position_length'), _wrong_length(False)),
    st.tuples(st.just('velocity_length'), _wrong_length(True)),
    st.tuples(st.just('duplicate_joint'), _duplicate()),
    st.tuples(st.just('non_finite'), _non_finite()),
    st.tuples(st.just('unknown_joint'), _unknown()),
    # Any names: stamp order is per topic, whatever the joint set.
    st.tuples(st.just('out_of_order'), st.tuples(JOINTS, OLD_STAMP)),
    st.tuples(st.just('chaos'), _chaos_joint()),
)
ODOM_STEP = st.one_of(
    st.tuples(st.just('odom_good')),
    st.tuples(st.just('odom_empty_frame')),
    st.tuples(st.just('odom_ignored_fields'), NON_FINITE),
    st.tuples(st.just('odom_non_finite'),
              st.lists(st.tuples(st.integers(0, 5), NON_FINITE), min_size=1, max_size=3)),
    st.tuples(st.just('odom_wrong_frame'), WRONG_FRAME),
    st.tuples(st.just('odom_out_of_order'), OLD_STAMP),
    st.tuples(st.just('odom_chaos'), st.lists(ANY_FLOAT, min_size=6, max_size=6),
              st.one_of(st.just(BASE_FRAME), st.just(''), TEXT)),
)
TRAJECTORY = st.tuples(
    st.lists(st.floats(-3.0, 3.0), min_size=N, max_size=N),
    st.lists(st.floats(-2.0, 2.0), min_size=N, max_size=N),
    st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
SEQUENCE = st.tuples(TRAJECTORY, st.lists(
    st.one_of(GOOD_JOINT_STEP, BAD_JOINT_STEP, BAD_JOINT_STEP, ODOM_STEP), min_size=40,
    max_size=80))
# Reasons a step is built to provoke (messages with several defects may name another).
INTENDED = {'empty': 'empty', 'position_length': 'length_mismatch',
            'velocity_length': 'length_mismatch', 'duplicate_joint': 'duplicate_joint',
            'non_finite': 'non_finite', 'unknown_joint': 'unknown_joint',
            'out_of_order': 'out_of_order', 'odom_non_finite': 'non_finite',
            'odom_wrong_frame': 'wrong_frame', 'odom_out_of_order': 'out_of_order',
            'odom_empty_frame': 'wrong_frame'}


# -- the oracle ------------------------------------------------------------------------------

def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _beyond(stamp: float, last: float, gap: float) -> bool:
    """
    Return True if ``stamp`` follows ``last`` by more than ``gap``, in exact nanoseconds.

    As the node's gap rule: two stamps exactly ``max_gap`` apart are not a gap, which float
    seconds at epoch scale (1001.106 - 1001.006 = 0.1000000000000227) would call one.
    """
    return round(stamp * 1e9) - round(last * 1e9) > round(gap * 1e9)


class Oracle:
    """
    Expected node behaviour, from the documented rules only (all stamps are message stamps).

    Joint states: a filter per set and order of names on the topic (the least recently used
    dropped beyond ``FILTERS_PER_TOPIC``), restarting after a gap over ``max_gap`` since its
    own last sample; it needs two samples with measured velocities.  Odometry: a filter that
    needs two samples, restarting after a gap.  Freshness: ``joint_timeout`` between the
    oldest joint value and the newest sample, ``odom_timeout`` to the odometry.  A stamp not
    after its topic's last is rejected, unless it is the ``TIME_RESET_SAMPLES``-th such in a
    row: time went back, the topic's filters start afresh from it.
    """

    def __init__(self, joint_timeout: float, odom_timeout: float, max_gap: float):
        self.joint_timeout, self.odom_timeout, self.max_gap = (joint_timeout, odom_timeout,
                                                               max_gap)
        self.evaluator = StabilityEvaluator(RobotModel.load(robot_config_path(
            'reference_dual_arm')))
        self.accepted = Counter()
        self.rejected = {JOINT_TOPIC: Counter(), ODOM_TOPIC: Counter()}
        self.time_resets = Counter()
        self.backwards = Counter()          # stamps not after the last, since an acceptance
        self.names = None                   # names of the last accepted joint state
        # names -> [samples since the filter (re)started, its last stamp, its velocities]
        self.filters: 'OrderedDict[tuple, list]' = OrderedDict()
        self.joint_last = None              # last accepted joint stamp [s]
        self.q, self.dq = np.zeros(N), np.zeros(N)
        self.fresh = np.full(N, -np.inf)    # stamp of each joint's usable value [s]
        self.odom_last = None
        self.odom_count = 0
        self.twist = np.zeros(6)

    def _stamp_order(self, topic: str, stamp: float, last, names=None) -> Tuple[set, bool]:
        """
        Return (reasons, time reset) for a stamp against its source's last.

        ``names``: a JointState's joint set; at the last stamp, one that has no sample there
        yet is in order (per-arm publishers stamping one cycle alike).
        """
        if last is None or stamp > last:
            return set(), False
        if names is not None and stamp == last:
            existing = self.filters.get(names)
            if existing is None or existing[1] < stamp:
                return set(), False
        self.backwards[topic] += 1
        if self.backwards[topic] < TIME_RESET_SAMPLES:
            return {'out_of_order'}, False
        self.time_resets[topic] += 1
        return set(), True

    def joint(self, msg: JointState) -> Tuple[set, Optional[float], bool]:
        """
        Expect the node's handling of ``msg`` and apply it to the model.

        Returns every documented defect (empty: accepted), the expected margin (None: no
        margin), and whether the message restarts its source (time went back).
        """
        reasons = self.joint_defects(msg)
        if reasons:
            return reasons, None, False
        reasons, reset = self._stamp_order(JOINT_TOPIC, _seconds(msg.header.stamp),
                                           self.joint_last, tuple(msg.name))
        if reasons:
            return reasons, None, False
        if self.beyond_limits(msg):          # judged after the stamp order, as the node does
            if reset:                        # time went back all the same
                self.backwards[JOINT_TOPIC] = 0
                for dropped in self.filters:
                    self.fresh[[NAMES.index(name) for name in dropped]] = -np.inf
                self.filters.clear()
            return {'limit_exceeded'}, None, reset
        return reasons, self._accept_joint(msg, _seconds(msg.header.stamp), reset), reset

    def beyond_limits(self, msg: JointState) -> bool:
        """Return True if a monitored position is beyond its URDF limits and the tolerance."""
        lower, upper = self.evaluator.robot.position_limits
        tolerance = MonitorSettings().joint_limit_tolerance      # the node's default
        for name, value in zip(msg.name, msg.position):
            k = NAMES.index(name)
            if not lower[k] - tolerance <= value <= upper[k] + tolerance:
                return True
        return False

    @staticmethod
    def joint_defects(msg: JointState) -> set:
        """Return the defects of ``msg`` that do not depend on earlier messages."""
        names, reasons = tuple(msg.name), set()
        positions, velocities = list(msg.position), list(msg.velocity)
        if not names:
            reasons.add('empty')
        if len(positions) != len(names) or len(velocities) not in (0, len(names)):
            reasons.add('length_mismatch')
        if len(set(names)) != len(names):
            reasons.add('duplicate_joint')
        if not all(math.isfinite(v) for v in positions + velocities):
            reasons.add('non_finite')
        elif any(abs(v) > MAX_RATE for v in velocities):
            reasons.add('implausible')
        if any(name not in NAMES for name in names):
            reasons.add('unknown_joint')
        if names and not any(name in NAMES for name in names):
            reasons.add('no_monitored_joints')
        return reasons

    def _accept_joint(self, msg: JointState, stamp: float, reset: bool) -> Optional[float]:
        names = tuple(msg.name)
        index = [NAMES.index(name) for name in names]
        if reset:
            for dropped in self.filters:
                self.fresh[[NAMES.index(name) for name in dropped]] = -np.inf
            self.filters.clear()
        joint_filter = self.filters.get(names)
        if joint_filter is None:
            joint_filter = self.filters[names] = [0, stamp, None]
            if len(self.filters) > StabilityMonitor.FILTERS_PER_TOPIC:
                self.filters.popitem(last=False)
        else:
            self.filters.move_to_end(names)
            if _beyond(stamp, joint_filter[1], self.max_gap):
                joint_filter[0] = 0
        joint_filter[0] += 1
        joint_filter[1] = stamp
        self.names = names
        self.joint_last = stamp
        self.backwards[JOINT_TOPIC] = 0
        self.accepted[JOINT_TOPIC] += 1
        self.q[index] = msg.position
        velocity = np.array(msg.velocity)
        assert len(velocity) == len(names), 'the oracle needs measured velocities'
        assert joint_filter[0] == 1 or np.array_equal(velocity, joint_filter[2]), \
            'the oracle assumes q̈ = 0: constant velocities while a filter runs'
        joint_filter[2] = velocity
        if joint_filter[0] < 2:
            self.fresh[index] = -np.inf
            return None
        self.dq[index] = velocity
        self.fresh[index] = stamp
        if stamp - self.fresh.min() > self.joint_timeout:
            return None
        if self.odom_last is None or abs(stamp - self.odom_last) > self.odom_timeout:
            return None
        if self.odom_count < 2:
            return None
        return float(self.evaluator.evaluate(self.q, self.dq, np.zeros(N), self.twist,
                                             np.zeros(6)).margin)

    @staticmethod
    def odom_defects(msg: Odometry) -> set:
        """Return the defects of ``msg`` that do not depend on earlier messages."""
        reasons = set()
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        twist = (lin.x, lin.y, lin.z, ang.x, ang.y, ang.z)
        if not all(math.isfinite(v) for v in twist):
            reasons.add('non_finite')
        elif any(abs(v) > MAX_RATE for v in twist):
            reasons.add('implausible')
        if msg.child_frame_id != BASE_FRAME:
            reasons.add('wrong_frame')
        return reasons

    def odom(self, msg: Odometry) -> Tuple[set, None, bool]:
        """Expect the node's handling of ``msg`` and apply it (as ``joint``)."""
        reasons = self.odom_defects(msg)
        if reasons:
            return reasons, None, False
        linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
        twist = np.array([linear.x, linear.y, linear.z, angular.x, angular.y, angular.z])
        stamp = _seconds(msg.header.stamp)
        reasons, reset = self._stamp_order(ODOM_TOPIC, stamp, self.odom_last)
        if reasons:
            return reasons, None, False
        if reset or (self.odom_last is not None and _beyond(stamp, self.odom_last, self.max_gap)):
            self.odom_count = 0
        self.odom_count += 1
        assert self.odom_count == 1 or np.array_equal(twist, self.twist), \
            'the oracle assumes a zero platform acceleration: constant twist'
        self.odom_last, self.twist = stamp, twist
        self.backwards[ODOM_TOPIC] = 0
        self.accepted[ODOM_TOPIC] += 1
        return reasons, None, reset


# -- the live node ---------------------------------------------------------------------------

class Harness:
    """
    One live node, a tester node (publishers, output subscriptions) and the oracle.

    Everything is spun from the test thread, so direct callback calls and DDS deliveries
    never run concurrently.
    """

    def __init__(self, name: str):
        # A namespace (and /diagnostics remapped into it) of this process's own: other
        # sessions on the same ROS domain cannot reach these topics.
        namespace = f'/tosm_fuzz_{os.getpid()}_{name}'
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = TosmMonitorNode(context=self.context, namespace=namespace, cli_args=[
            '--ros-args', '--params-file', PARAMS, '-p', 'log_period:=0.0',
            '-p', 'markers_period:=0.0', '-p', 'diagnostics_period:=0.05',
            # the oracle's rules are the low-pass estimator's (fixed odometry timeout; the
            # Kalman estimator judges odometry against its own rate)
            '-p', 'estimator:=lowpass',
            '-r', f'/diagnostics:={namespace}/diagnostics'])
        self.outputs = []                   # (margin, stamp) of every _publish call
        publish = self.node._publish

        def record(output, stamp):
            self.outputs.append((float(output.result.margin), _seconds(stamp)))
            publish(output, stamp)

        self.node._publish = record
        self.tester = rclpy.create_node('tosm_fuzz_tester', context=self.context,
                                        namespace=namespace)
        self.pub_joint = self.tester.create_publisher(JointState, JOINT_TOPIC, RELIABLE)
        self.pub_odom = self.tester.create_publisher(Odometry, ODOM_TOPIC, RELIABLE)
        self.margins, self.zmp_stamps, self.diagnostics = [], [], []
        self.tester.create_subscription(Float64, f'{namespace}/tosm_monitor/margin',
                                        lambda m: self.margins.append(m.data), RELIABLE)
        self.tester.create_subscription(
            PointStamped, f'{namespace}/tosm_monitor/zmp',
            lambda m: self.zmp_stamps.append(_seconds(m.header.stamp)), RELIABLE)
        self.tester.create_subscription(DiagnosticArray, f'{namespace}/diagnostics',
                                        self.diagnostics.append, RELIABLE)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.tester)
        self.oracle = Oracle(*(self.node.get_parameter(name).value for name in (
            'joint_timeout', 'odom_timeout', 'max_gap')))
        self.clock = 1000.0
        self.odom_sent = -math.inf
        self.count = Counter()              # messages by step kind
        self.delivered = Counter()          # 'direct' / 'dds'
        self.malformed = Counter()          # of those: rejected, or garbage in unread fields
        self.dds = False
        self.expected_dds_margins = []

    def close(self) -> None:
        """Destroy the nodes and the context."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.tester.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def spin_until(self, condition, timeout: float = 5.0) -> bool:
        """Spin both nodes until ``condition()`` holds; return whether it did in time."""
        end = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > end:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def drain(self, quiet: float = 0.5) -> None:
        """Spin until no output has arrived for ``quiet`` seconds."""
        while True:
            seen = len(self.margins) + len(self.zmp_stamps)
            self.spin_until(lambda: len(self.margins) + len(self.zmp_stamps) > seen,
                            timeout=quiet)
            if len(self.margins) + len(self.zmp_stamps) == seen:
                return

    def wait_for_graph(self) -> None:
        """Wait until the tester and the node see each other's endpoints."""
        subs = {s.topic_name: s for s in self.node.subscriptions}
        assert self.spin_until(lambda: (
            self.pub_joint.get_subscription_count() >= 1
            and self.pub_odom.get_subscription_count() >= 1
            and subs[self.pub_joint.topic_name].get_publisher_count() >= 1
            and subs[self.pub_odom.topic_name].get_publisher_count() >= 1
            and self.node._pub_margin.get_subscription_count() >= 1
            and self.node._pub_zmp.get_subscription_count() >= 1), timeout=20.0)

    def _handled(self, topic: str) -> int:
        stats = self.node.monitor.stats.get(topic)
        return 0 if stats is None else stats.accepted + sum(stats.rejected.values())

    def _snapshot(self, topic: str):
        stats = self.node.monitor.stats.get(topic)
        if stats is None:
            return 0, Counter()
        return stats.accepted, Counter(stats.rejected)

    def deliver(self, msg, kind: str) -> None:
        """Feed one message to the node and check the outcome against the oracle."""
        joint = isinstance(msg, JointState)
        topic = JOINT_TOPIC if joint else ODOM_TOPIC
        if kind.endswith('chaos') and not (Oracle.joint_defects(msg) if joint
                                           else Oracle.odom_defects(msg)):
            return                            # random but valid: no defect to test
        reasons, expected, reset = (self.oracle.joint(msg) if joint else self.oracle.odom(msg))
        if kind in INTENDED:
            assert INTENDED[kind] in reasons or (reset and INTENDED[kind] == 'out_of_order'), \
                f'{kind} built without its defect: {msg}'
        self.count['time_reset' if reset else kind] += 1
        if reasons or 'ignored_fields' in kind:
            self.malformed['dds' if self.dds else 'direct'] += 1
        accepted, rejected = self._snapshot(topic)
        published = len(self.outputs)
        if self.dds:
            handled = self._handled(topic)
            (self.pub_joint if joint else self.pub_odom).publish(msg)
            assert self.spin_until(lambda: self._handled(topic) > handled), \
                f'{topic}: message not delivered within 5 s'
            self.delivered['dds'] += 1
        elif joint:
            self.node._on_joint_state(msg, JOINT_TOPIC)
            self.delivered['direct'] += 1
        else:
            self.node._on_odometry(msg)
            self.delivered['direct'] += 1
        now_accepted, now_rejected = self._snapshot(topic)
        delta = now_rejected - rejected
        if reasons:
            assert now_accepted == accepted, f'{kind}: accepted despite {reasons}: {msg}'
            assert sum(delta.values()) == 1 and len(delta) == 1, f'{kind}: counted {delta}'
            (reason,) = delta
            assert reason in reasons, f'{kind}: rejected as {reason}, expected {reasons}'
            self.oracle.rejected[topic][reason] += 1
        else:
            assert now_accepted == accepted + 1 and not delta, \
                f'{kind}: not accepted (rejected {dict(delta)}): {msg}'
        assert self.node.monitor.stats[topic].time_resets == self.oracle.time_resets[topic]
        new = self.outputs[published:]
        if expected is None:
            assert not new, f'{kind}: margin {new} published, none expected ({reasons})'
        else:
            assert len(new) == 1, f'{kind}: no margin ({self.node.monitor.problem})'
            margin, stamp = new[0]
            assert margin == pytest.approx(expected, abs=1e-9), kind
            assert stamp == _seconds(msg.header.stamp)
            if self.dds:
                self.expected_dds_margins.append((expected, stamp))

    # -- message builders ------------------------------------------------------------------

    def joint_msg(self, joints, stamp: float, trajectory, positions=None, velocities=None):
        """Return a JointState for ``joints`` (indices or names) on the trajectory."""
        q0, v = trajectory
        names = [NAMES[j] if isinstance(j, int) else j for j in joints]
        index = [j if isinstance(j, int) else 0 for j in joints]
        msg = JointState()
        msg.header.stamp = seconds_to_stamp(stamp)
        msg.header.frame_id = ''
        msg.name = names
        t = stamp - self.start
        msg.position = (positions if positions is not None
                        else [q0[j] + v[j] * t for j in index])
        msg.velocity = velocities if velocities is not None else [v[j] for j in index]
        return msg

    def odom_msg(self, stamp: float, twist, frame: str = BASE_FRAME) -> Odometry:
        """Return an Odometry message with ``twist`` [v; ω] in ``frame``."""
        msg = Odometry()
        msg.header.stamp = seconds_to_stamp(stamp)
        msg.header.frame_id = 'odom'
        msg.child_frame_id = frame
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = (float(c) for c in twist)
        return msg

    def _old(self, last, mode) -> float:
        kind, delta = mode
        if last is None or kind == 'zero':
            return 0.0
        return last if kind == 'same' else max(last - delta, 0.0)

    def run(self, sequence) -> None:
        """Play one hypothesis sequence, then the recovery tail."""
        (q0, v, twist), steps = sequence
        self.clock += 1.0                    # restart every filter: a known state
        self.start = self.clock
        trajectory = (q0, v)
        self.twist = twist
        for step in steps:
            self.step(step, trajectory)
        for step in [('odom_good',), ('good', 1), ('odom_good',), ('good', 6)]:
            self.step(step, trajectory)
        assert self.outputs and self.outputs[-1][1] == self.oracle.joint_last, \
            f'no margin after the good tail: {self.node.monitor.problem}'

    def tick(self) -> float:
        """Advance the clock by one period and return it."""
        self.clock += DT
        return self.clock

    def step(self, step, trajectory) -> None:
        """Build and deliver the message(s) of one step."""
        kind, args = step[0], step[1:]
        full = list(range(N))
        if kind == 'pause':
            self.clock += args[0]
            return
        if kind == 'clock_back':
            if self.oracle.joint_last is None:
                return
            count, back = args
            joints = [NAMES.index(name) for name in self.oracle.names]
            base = self.oracle.joint_last - back
            for k in range(count):
                self.deliver(self.joint_msg(joints, max(base + k * DT, 0.0), trajectory),
                             'clock_back')
            return
        if kind == 'good':
            for _ in range(args[0]):
                stamp = self.tick()
                if stamp - self.odom_sent >= ODOM_PERIOD:
                    self.odom_sent = stamp
                    self.deliver(self.odom_msg(stamp, self.twist), 'odom_good')
                self.deliver(self.joint_msg(full, stamp, trajectory), 'good')
            return
        if kind.startswith('odom'):
            stamp = self.tick()
            if kind == 'odom_good':
                self.odom_sent = stamp
                msg = self.odom_msg(stamp, self.twist)
            elif kind == 'odom_empty_frame':
                msg = self.odom_msg(stamp, self.twist, '')
            elif kind == 'odom_ignored_fields':
                msg = self.odom_msg(stamp, self.twist)
                msg.pose.pose.position.x = args[0]
                msg.pose.covariance = [args[0]] * 36
                msg.twist.covariance = [args[0]] * 36
            elif kind == 'odom_non_finite':
                values = list(self.twist)
                for k, value in args[0]:
                    values[k] = value
                msg = self.odom_msg(stamp, values)
            elif kind == 'odom_wrong_frame':
                msg = self.odom_msg(stamp, self.twist, args[0])
            elif kind == 'odom_out_of_order':
                if self.oracle.odom_last is None:
                    return                   # nothing to be out of order with yet
                msg = self.odom_msg(self._old(self.oracle.odom_last, args[0]), self.twist)
            else:                            # odom_chaos
                msg = self.odom_msg(stamp, args[0], args[1])
            self.deliver(msg, kind)
            return
        stamp = self.tick()
        if kind == 'permuted':
            msg = self.joint_msg(list(args[0]), stamp, trajectory)
        elif kind == 'subset':
            msg = self.joint_msg(args[0], stamp, trajectory)
        elif kind == 'ignored_fields':
            msg = self.joint_msg(full, stamp, trajectory)
            msg.effort, msg.header.frame_id = args[0], args[1]
        elif kind == 'empty':
            msg = self.joint_msg([], stamp, trajectory, [0.0] * args[0], [0.0] * args[1])
        elif kind in ('position_length', 'velocity_length'):
            joints, length = args[0]
            msg = self.joint_msg(joints, stamp, trajectory)
            values = [0.5] * length
            if kind == 'position_length':
                msg.position = values
            else:
                msg.velocity = values
        elif kind == 'duplicate_joint':
            msg = self.joint_msg(args[0], stamp, trajectory)
        elif kind == 'non_finite':
            joints, field, bad = args[0]
            msg = self.joint_msg(joints, stamp, trajectory)
            values = list(getattr(msg, field))
            for k, value in bad:
                values[k] = value
            setattr(msg, field, values)
        elif kind == 'unknown_joint':
            joints, where, replace, name = args[0]
            joints = joints[:where] + [name] + joints[where + 1 if replace else where:]
            msg = self.joint_msg(joints, stamp, trajectory)
        elif kind == 'out_of_order':
            if self.oracle.joint_last is None:
                return
            joints, mode = args[0]
            if mode[0] == 'same' and self.oracle.names is not None:
                # at the same stamp only a joint set that has it already is out of order;
                # by index, so that the message is on the trajectory (names would give every
                # joint the first one's position and velocity)
                held = self.oracle.filters.get(self.oracle.names)
                if held is None or held[1] < self.oracle.joint_last:
                    return              # its filter went with a time reset: nothing to test
                joints = [NAMES.index(name) for name in self.oracle.names]
            msg = self.joint_msg(joints, self._old(self.oracle.joint_last, mode), trajectory)
        else:                                # chaos: random names and arrays
            names, positions, velocities = args[0]
            msg = self.joint_msg(names, stamp, trajectory, positions, velocities)
        self.deliver(msg, kind)

    def check_diagnostics(self) -> None:
        """Check that the next /diagnostics reports the oracle's counters."""
        since = self.node.get_clock().now().nanoseconds * 1e-9
        assert self.spin_until(lambda: self.diagnostics and _seconds(
            self.diagnostics[-1].header.stamp) >= since), 'no /diagnostics'
        values = {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}
        for topic in (JOINT_TOPIC, ODOM_TOPIC):
            assert int(values[f'{topic}: accepted']) == self.oracle.accepted[topic]
            reported = {key.split(' rejected ', 1)[1]: int(value)
                        for key, value in values.items()
                        if key.startswith(f'{topic}: rejected ')}
            assert reported == dict(self.oracle.rejected[topic]), topic
            assert 'internal_error' not in reported


@pytest.fixture(scope='module')
def harness():
    live = Harness('live')
    try:
        yield live
    finally:
        live.close()


# The suite's run is derandomised (the same examples every run: a CI gate must not depend on
# the draw); TOSM_FUZZ_RANDOM=1 draws new ones, to explore (pytest --hypothesis-seed=N to
# repeat a draw).
FUZZ = settings(deadline=None, print_blob=True,
                derandomize=not os.environ.get('TOSM_FUZZ_RANDOM'), database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.large_base_example])


@pytest.fixture
def fixed_draw(monkeypatch):
    """
    Make the derandomised draw the same whatever ran before in this process.

    Hypothesis mixes constants from the local modules imported so far into its draws, so a
    fixed seed draws other sequences in the whole suite than alone.  Written against its
    internals (``providers._get_local_constants``); skipped where they differ.
    """
    try:
        from hypothesis.internal.conjecture import providers
        empty = type(providers._local_constants)(
            integers=providers.SortedSet(), floats=providers.SortedSet(
                key=providers.float_to_int), bytes=providers.SortedSet(),
            strings=providers.SortedSet())
        monkeypatch.setattr(providers, '_get_local_constants', lambda: empty)
    except (ImportError, AttributeError, TypeError):
        pass


def test_fuzz_live_node(harness, fixed_draw):
    start = time.monotonic()

    @settings(FUZZ, max_examples=DIRECT_EXAMPLES)
    @given(SEQUENCE)
    def direct(sequence):
        harness.run(sequence)

    @settings(FUZZ, max_examples=DDS_EXAMPLES)
    @given(SEQUENCE)
    def over_dds(sequence):
        harness.run(sequence)

    direct()
    harness.check_diagnostics()
    harness.wait_for_graph()
    harness.drain()                  # the direct phase's outputs still queued in the reader
    harness.margins.clear()
    harness.zmp_stamps.clear()
    harness.dds = True
    over_dds()
    harness.dds = False
    harness.check_diagnostics()
    # The node stayed up and answered over DDS with the margins of the oracle, in order.
    expected = harness.expected_dds_margins
    assert expected
    assert harness.spin_until(lambda: len(harness.zmp_stamps) >= len(expected)
                              and len(harness.margins) >= len(expected))
    harness.drain(0.2)                                # nothing more may come
    np.testing.assert_allclose(harness.margins, [m for m, _ in expected], rtol=0, atol=1e-9)
    np.testing.assert_allclose(harness.zmp_stamps, [s for _, s in expected], rtol=0,
                               atol=1e-9)
    total, bad = sum(harness.delivered.values()), sum(harness.malformed.values())
    print(f'\n{total} messages ({harness.delivered["dds"]} over DDS), {bad} malformed '
          f'({harness.malformed["dds"]} over DDS), {len(harness.outputs)} margins in '
          f'{time.monotonic() - start:.1f} s; by kind: {dict(sorted(harness.count.items()))}')
    assert bad >= MIN_MALFORMED
    assert harness.delivered['dds'] >= MIN_DDS_MESSAGES
    assert all(harness.count[kind] >= 20 for kind in itertools.chain(INTENDED, [
        'chaos', 'odom_chaos', 'subset', 'permuted', 'ignored_fields', 'odom_ignored_fields',
        'clock_back', 'time_reset'])), harness.count


# -- single inputs that once wedged the node -------------------------------------------------

@pytest.fixture
def fresh():
    live = Harness('fresh')
    try:
        yield live
    finally:
        live.close()


def _good(live: Harness, seconds: float) -> int:
    """Send ``seconds`` of good joint states (odometry at 100 Hz); return the margin count."""
    before = len(live.outputs)
    trajectory = ([0.1] * N, [0.2] * N)
    for _ in range(round(seconds / DT)):
        stamp = live.tick()
        if stamp - live.odom_sent >= ODOM_PERIOD:
            live.odom_sent = stamp
            live.node._on_odometry(live.odom_msg(stamp, [0.1, 0, 0, 0, 0, 0.2]))
        live.node._on_joint_state(live.joint_msg(list(range(N)), stamp, trajectory),
                                  JOINT_TOPIC)
    return len(live.outputs) - before


def _start(live: Harness) -> None:
    live.start = live.clock
    assert _good(live, 0.1) > 0


def test_rejected_old_message_keeps_the_filters(fresh):
    _start(fresh)
    old = fresh.joint_msg([0, 1, 2], fresh.clock - 1.0, ([0.1] * N, [0.2] * N))
    fresh.node._on_joint_state(old, JOINT_TOPIC)
    assert fresh.node.monitor.stats[JOINT_TOPIC].rejected == {'out_of_order': 1}
    assert _good(fresh, DT) == 1


def test_huge_velocity_does_not_wedge(fresh):
    _start(fresh)
    spike = fresh.joint_msg(list(range(N)), fresh.tick(), ([0.1] * N, [0.2] * N))
    spike.velocity = [1e306] * N
    with np.errstate(over='ignore', invalid='ignore'):
        fresh.node._on_joint_state(spike, JOINT_TOPIC)
        assert fresh.node.monitor.stats[JOINT_TOPIC].accepted > 0
        _good(fresh, 1.0)                    # 25 filter time constants at 25 Hz
        assert _good(fresh, 0.1) > 0


@pytest.mark.parametrize('topic', [JOINT_TOPIC, ODOM_TOPIC])
def test_future_stamp_does_not_wedge(fresh, topic):
    # One message a day ahead is accepted; the good ones after it look old until
    # TIME_RESET_SAMPLES of them restart the source (README: "the node recovers by itself").
    _start(fresh)
    future = fresh.clock + 86400.0
    if topic == JOINT_TOPIC:
        fresh.node._on_joint_state(fresh.joint_msg(list(range(N)), future,
                                                   ([0.1] * N, [0.2] * N)), JOINT_TOPIC)
    else:
        fresh.node._on_odometry(fresh.odom_msg(future, [0.1, 0, 0, 0, 0, 0.2]))
    _good(fresh, 2.0)
    assert _good(fresh, 0.1) > 0


def test_two_publishers_on_one_topic(fresh):
    fresh.start = fresh.clock
    left, right = list(range(6)), list(range(6, N))
    trajectory = ([0.1] * N, [0.2] * N)
    before = len(fresh.outputs)
    for _ in range(250):
        stamp = fresh.tick()
        if stamp - fresh.odom_sent >= ODOM_PERIOD:
            fresh.odom_sent = stamp
            fresh.node._on_odometry(fresh.odom_msg(stamp, [0.1, 0, 0, 0, 0, 0.2]))
        fresh.node._on_joint_state(fresh.joint_msg(left, stamp, trajectory), JOINT_TOPIC)
        fresh.node._on_joint_state(fresh.joint_msg(right, stamp + DT / 4, trajectory),
                                   JOINT_TOPIC)
    assert len(fresh.outputs) > before
