"""
The online node over real rclpy and DDS: in-process and as a separate process.

In-process tests run ``TosmMonitorNode`` and a probe node on one executor in a fresh context
(``node_helpers.Harness``); inputs are sent in lock-step, so each test knows exactly which
messages the node processed.  Joint states carry measured velocities that are constant and
the platform twist is constant, so q̈ and the platform acceleration are exactly zero and the
expected margins are ``StabilityEvaluator.evaluate`` on the message state, whatever the
timing.  The cross-process tests start ``python -m tosm_monitor.ros.node`` (and the console
script) with the bundled parameter files.
"""

import contextlib
import math
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_helpers import BEST_EFFORT, core, expected_result, Harness, imu, joint_names
from node_helpers import joint_state, key, LATCHED, odometry, Probe, RECORD, RELIABLE, stamp
from node_helpers import readme_topic_table, tick
import numpy as np
import pytest
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray
from tosm_monitor.core.robot import Payload, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.resources import robot_config_path
from tosm_monitor.ros import outputs
from visualization_msgs.msg import Marker, MarkerArray
import yaml

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ROOT / 'config' / 'params'
OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)
NAMES = joint_names()
LEFT, RIGHT = NAMES[:6], NAMES[6:]
HOME = core().robot.posture('home')
DQ = np.linspace(-0.3, 0.3, len(NAMES))           # constant measured joint velocities


def _marker_axis(marker: Marker) -> int:
    """Return the critical axis (0-based) a ~/critical_axis marker names in its text."""
    assert marker.id == 0                 # one id: RViz replaces it, never leaves it behind
    return int(marker.text.split()[1].rstrip(':')) - 1


@pytest.fixture
def harness():
    """Return a factory of harnesses; every one made is closed after the test."""
    made = []

    def make(overrides=None, qos=RELIABLE):
        made.append(Harness(overrides, qos))
        return made[-1]

    yield make
    for h in made:
        h.close()


def _lift_posture(s):
    """Return home with both shoulders lifted from upright (s = 0) to forward (s = 1)."""
    q = HOME.copy()
    for name in ('left_shoulder_lift_joint', 'right_shoulder_lift_joint'):
        q[NAMES.index(name)] = -math.pi / 2.0 * (1.0 - s)
    return q


def _posture_for(margin):
    """Return a posture whose margin (zero q̇, the probe's twist) is ``margin``, by bisection."""
    lo, hi = 0.0, 1.0                     # φ falls from 1.09 to 0.72 along this family
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(expected_result(_lift_posture(mid)).margin) > margin:
            lo = mid
        else:
            hi = mid
    q = _lift_posture(0.5 * (lo + hi))
    assert float(expected_result(q).margin) == pytest.approx(margin, abs=1e-9)
    return q


def _assert_outputs_match(h, states, evaluator=None):
    """Check every received output cycle against the core on the state of its stamp."""
    n = len(h.zmp)
    assert n == len(h.margins) == len(h.axis_margins) == len(h.moments) == len(h.critical)
    for i in range(n):
        ns = key(h.zmp[i].header.stamp)
        q, dq = states[ns]
        result = expected_result(q, dq, evaluator=evaluator)
        assert h.margins[i] == pytest.approx(float(result.margin), rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(h.axis_margins[i], result.margins, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(h.moments[i], result.tom, rtol=1e-12, atol=1e-9)
        marker = h.critical[i]
        assert key(marker.header.stamp) == ns and marker.header.frame_id == 'base_link'
        # The critical axis by its value (HOME has two axes within 4e-12 of each other).
        axis = _marker_axis(marker)
        assert result.margins[axis] == pytest.approx(float(result.margin), abs=1e-12)
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in marker.points],
                                   (evaluator or core()).polygon.edge(axis), rtol=0,
                                   atol=1e-12)
        point = h.zmp[i].point
        np.testing.assert_allclose([point.x, point.y, point.z], result.zmp, rtol=1e-12,
                                   atol=1e-12)
        assert h.zmp[i].header.frame_id == 'base_link'


# -- margins, QoS ----------------------------------------------------------------------------


@pytest.mark.parametrize('qos', [RELIABLE, BEST_EFFORT], ids=['reliable', 'best_effort'])
@pytest.mark.parametrize('split', [False, True], ids=['one_topic', 'one_topic_per_arm'])
def test_margins_match_core(harness, qos, split):
    topics = ['left/joint_states', 'right/joint_states'] if split else ['joint_states']
    h = harness({'joint_state_topics': topics}, qos)
    rng = np.random.default_rng(11)
    states = {}
    q = HOME.copy()
    produced = 0
    for k in range(20):
        target = HOME + rng.uniform(-0.6, 0.6, len(NAMES))
        h.send('odom', odometry(tick(k)))
        if not split:
            q = target
            states[tick(k)] = (q.copy(), DQ)
            produced += h.send_joints(joint_state(tick(k), NAMES, q, DQ))
            continue
        for topic, part, offset in (('right/joint_states', slice(6, 12), 0),
                                    ('left/joint_states', slice(0, 6), 5_000_000)):
            ns = tick(k) + offset
            q[part] = target[part]
            states[ns] = (q.copy(), DQ)
            produced += h.send_joints(joint_state(ns, NAMES[part], q[part], DQ[part]), topic)
    # Warm-up: the first sample of each source, and (split) the right arm's second one,
    # which still lacks warmed-up left joints.
    assert produced == (40 - 3 if split else 20 - 1)
    assert len(h.zmp) == produced
    _assert_outputs_match(h, states)
    assert h.node.monitor.stats[topics[0]].rejected == {}


def test_output_qos(harness):
    h = harness()

    def endpoints(info, topic):
        found = [e for e in info(topic) if e.node_name == 'tosm_monitor']
        assert found, topic
        return found

    pubs = h.probe.get_publishers_info_by_topic
    for topic in ('state', 'margin', 'axis_margins', 'tip_over_moments', 'critical_axis',
                  'zmp', 'markers', 'alarm'):
        for endpoint in endpoints(pubs, f'/tosm_monitor/{topic}'):
            assert endpoint.qos_profile.reliability == ReliabilityPolicy.RELIABLE, topic
    for endpoint in endpoints(pubs, '/tosm_monitor/alarm'):
        assert endpoint.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    for endpoint in endpoints(pubs, '/diagnostics'):
        assert endpoint.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    # Best-effort inputs match reliable and best-effort publishers alike.
    for topic in ('/joint_states', '/odom'):
        for endpoint in endpoints(h.probe.get_subscriptions_info_by_topic, topic):
            assert endpoint.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT, topic


# -- alarms ----------------------------------------------------------------------------------


def test_alarm_hysteresis_and_dwell(harness):
    h = harness({'warn_threshold': 0.9, 'critical_threshold': 0.8, 'hysteresis': 0.02,
                 'min_dwell': 0.205})
    postures = {m: _posture_for(m) for m in (1.0, 0.95, 0.91, 0.85, 0.75)}
    plan = ([1.0] * 5 + [0.85] + [0.91] * 25 + [0.95] * 10 + [0.91] + [0.95] * 30 + [0.75]
            + [0.95 if j % 2 == 0 else 0.85 for j in range(30)] + [0.95] * 30)
    # (level, tick): OK at the first margin; WARN at once; the 0.91 band (w < φ <= w + h)
    # holds WARN; calm runs shorter than the dwell do nothing; 21 ticks (0.21 s >= 0.205 s)
    # of calm de-escalate; CRITICAL at once; a window mixing OK- and WARN-calm samples drops
    # to WARN only; then OK after another full dwell.
    expected = [('OK', 1), ('WARN', 5), ('OK', 63), ('CRITICAL', 72), ('WARN', 94),
                ('OK', 124)]
    transition_ticks = {k: level for level, k in expected}
    start = len(h.alarms)
    for k, margin in enumerate(plan):
        assert h.send_state(k, postures[margin]) == (k > 0)
        if k in transition_ticks:        # the latched alarm keeps only the last message
            h.wait_status('alarm', lambda s, k=k: s.stamp == tick(k), after=start)
    alarms = h.alarms[start:]
    assert [(s.values['alarm'], s.stamp) for s in alarms] == [
        (level, tick(k)) for level, k in expected]
    for status, (level, k) in zip(alarms, expected):
        margin = float(expected_result(postures[plan[k]]).margin)
        assert status.level == {'OK': OK, 'WARN': WARN, 'CRITICAL': ERROR}[level]
        assert status.values['margin'] == f'{margin:.6f}'
        assert status.values['critical_axis'] == '1'
        assert status.message == f'{level}: φ = {margin:+.3f} on axis 1'


def test_latched_alarm_reaches_a_late_subscriber(harness):
    # stale_timeout well above the late subscriber's matching time: with FAST's 0.3 s the
    # alarm could go STALE while it connects, and it then got two messages (CI, once).
    h = harness({'warn_threshold': 1.2, 'critical_threshold': 0.5, 'stale_timeout': 5.0})

    def late_subscriber():
        received = []
        h.probe.create_subscription(DiagnosticArray, '/tosm_monitor/alarm',
                                    lambda m: received.append(m), LATCHED)
        assert h.spin_until(lambda: received, 10.0)
        h.spin_for(0.2)                  # only the last alarm is kept (depth 1)
        assert len(received) == 1
        return received[0]

    first = late_subscriber()
    assert first.status[0].level == STALE
    assert first.status[0].message == 'starting: no joint state received yet'
    for k in range(3):
        h.send_state(k, HOME)
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'WARN')
    late = late_subscriber()
    assert late.status[0].level == WARN
    assert key(late.header.stamp) == tick(1)
    assert {kv.key: kv.value for kv in late.status[0].values}['alarm'] == 'WARN'


def test_live_thresholds(harness):
    h = harness({'min_dwell': 0.5})
    margin = float(expected_result(HOME).margin)
    assert 1.0 < margin < 1.1
    for k in range(3):
        h.send_state(k, HOME)
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'OK')
    result = h.node.set_parameters_atomically([Parameter('warn_threshold', value=1.2),
                                               Parameter('critical_threshold', value=1.1)])
    assert result.successful
    h.send_state(3, HOME)
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'CRITICAL' and s.stamp == tick(3))
    # warn below the current critical is refused as a whole, the alarm keeps its thresholds
    (refused,) = h.node.set_parameters([Parameter('warn_threshold', value=0.5)])
    assert not refused.successful
    assert refused.reason == ('parameter warn_threshold = 0.5: must be above critical_threshold '
                              '(1.1)')
    assert (h.node.monitor.alarm.warn, h.node.monitor.alarm.critical) == (1.2, 1.1)
    # in the right order one at a time, then the dwell, all live
    for name, value in (('critical_threshold', 0.3), ('warn_threshold', 0.5),
                        ('min_dwell', 0.0), ('hysteresis', 0.05)):
        (done,) = h.node.set_parameters([Parameter(name, value=value)])
        assert done.successful, done.reason
    alarm = h.node.monitor.alarm
    assert (alarm.warn, alarm.critical, alarm.min_dwell, alarm.hysteresis) == (
        0.5, 0.3, 0.0, 0.05)
    h.send_state(4, HOME)
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'OK' and s.stamp == tick(4))


# -- lazy outputs -------------------------------------------------------------------------------

CYCLE_OUTPUTS = ('state', 'margin', 'axis_margins', 'tip_over_moments', 'critical_axis',
                 'zmp')
PREDICTION_OUTPUTS = ('predicted_margin', 'time_to_critical')      # Kalman estimator only


def _record_calls(monkeypatch, owner, name, extract=lambda first: None):
    """Wrap ``owner.name`` to record ``extract(first argument)`` per call; return the record."""
    calls = []
    original = getattr(owner, name)

    def recorded(*args, **kwargs):
        calls.append(extract(args[0]))   # at call time: the node reuses its messages
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, recorded)
    return calls


def test_lazy_outputs(harness, monkeypatch):
    """
    Unsubscribed per-cycle outputs are neither built nor published; a new one starts at once.

    Only ``~/margin`` and ``~/zmp`` keep their subscribers; ``~/alarm`` and ``/diagnostics``
    lose theirs and are still published.  Then ``~/axis_margins``, ``~/critical_axis`` and
    ``~/markers`` get a subscriber: they are published from the first cycle after the node
    has matched it, and stop again when it leaves.  ``~/margin`` carries the core's margin
    throughout, exactly what the node computed.
    """
    h = harness()
    node, probe = h.node, h.probe
    by_topic = {s.topic_name: s for s in h.subscriptions + [h.marker_subscription]}
    for name in ('axis_margins', 'tip_over_moments', 'critical_axis', 'markers', 'alarm'):
        probe.destroy_subscription(by_topic[f'/tosm_monitor/{name}'])
    probe.destroy_subscription(by_topic['/diagnostics'])
    publishers = {p.topic_name.rsplit('/', 1)[-1]: p for p in node.publishers}
    unsubscribed = ('axis_margins', 'tip_over_moments', 'critical_axis', 'markers', 'alarm',
                    'diagnostics')
    assert h.spin_until(lambda: all(publishers[name].get_subscription_count() == 0
                                    for name in unsubscribed))
    assert node.subscribed_outputs() == {name: name in ('margin', 'zmp')
                                         for name in CYCLE_OUTPUTS + PREDICTION_OUTPUTS}
    published = {name: _record_calls(monkeypatch, publishers[name], 'publish')
                 for name in CYCLE_OUTPUTS if name != 'margin'}
    published.update({name: _record_calls(monkeypatch, publishers[name], 'publish')
                      for name in ('markers', 'alarm', 'diagnostics')})
    published['margin'] = _record_calls(monkeypatch, publishers['margin'], 'publish',
                                        lambda msg: msg.data)
    built = {name: _record_calls(monkeypatch, node._messages, f'fill_{name}')
             for name in CYCLE_OUTPUTS}
    built['markers'] = _record_calls(monkeypatch, outputs, 'markers')
    rng = np.random.default_rng(5)
    states = {}

    def send(k):
        """Send tick ``k``; return whether it gave a margin (then wait for its ZMP)."""
        q = HOME + rng.uniform(-0.3, 0.3, len(NAMES))
        states[tick(k)] = (q, DQ)
        last = node.monitor.last_output
        h.send('odom', odometry(tick(k)))
        h.send('joint_states', joint_state(tick(k), NAMES, q, DQ))
        if node.monitor.last_output is last:
            return False
        assert h.spin_until(lambda: tick(k) in h.zmp_stamps()), f'no ZMP for tick {k}'
        return True

    # Phase 1: ~/margin and ~/zmp subscribed only.
    produced = sum(send(k) for k in range(10))
    assert produced == 9
    h.spin_for(0.15)                     # markers and diagnostics ticks, data still fresh
    assert [len(published[name]) for name in CYCLE_OUTPUTS] == [0, 9, 0, 0, 0, 9]
    assert [len(built[name]) for name in CYCLE_OUTPUTS] == [0, 9, 0, 0, 0, 9]
    assert published['markers'] == [] and built['markers'] == []
    # Unconditional: the alarm's change at the first margin, diagnostics every period.
    assert len(published['alarm']) >= 1 and len(published['diagnostics']) >= 2
    assert all(publishers[name].get_subscription_count() == 0 for name in unsubscribed)

    # Phase 2: new subscribers; from the first cycle after the node matched them.
    late_axis, late_critical, late_markers = [], [], []
    late = [probe.create_subscription(Float64MultiArray, '/tosm_monitor/axis_margins',
                                      lambda m: late_axis.append(list(m.data)), RECORD),
            probe.create_subscription(Marker, '/tosm_monitor/critical_axis',
                                      late_critical.append, RECORD),
            probe.create_subscription(MarkerArray, '/tosm_monitor/markers',
                                      late_markers.append, RECORD)]
    assert h.spin_until(lambda: all(publishers[name].get_subscription_count() > 0
                                    for name in ('axis_margins', 'critical_axis', 'markers')))
    assert node.subscribed_outputs() == {
        name: name in CYCLE_OUTPUTS and name not in ('state', 'tip_over_moments')
        for name in CYCLE_OUTPUTS + PREDICTION_OUTPUTS}
    first = 10
    for k in range(first, first + 10):
        assert send(k)
    assert h.spin_until(lambda: len(late_axis) == 10 and len(late_critical) == 10
                        and late_markers)
    assert [key(m.header.stamp) for m in late_critical] == [tick(k) for k in
                                                            range(first, first + 10)]
    for axis_margins, marker in zip(late_axis, late_critical):
        result = expected_result(*states[key(marker.header.stamp)])
        np.testing.assert_allclose(axis_margins, result.margins, rtol=1e-12, atol=1e-12)
        # the critical axis by its value (HOME: two axes within 4e-12)
        axis = _marker_axis(marker)
        assert result.margins[axis] == pytest.approx(float(result.margin), abs=1e-12)
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in marker.points],
                                   core().polygon.edge(axis), rtol=0, atol=1e-12)
    for name in ('state', 'tip_over_moments'):
        assert published[name] == [] and built[name] == []

    # Phase 3: they leave; the node stops building them with the next cycle.
    for subscription in late:
        probe.destroy_subscription(subscription)
    assert h.spin_until(lambda: all(publishers[name].get_subscription_count() == 0
                                    for name in ('axis_margins', 'critical_axis', 'markers')))
    counts = {name: len(calls) for name, calls in published.items()}
    for k in range(first + 10, first + 15):
        assert send(k)
    h.spin_for(0.15)
    for name in ('state', 'axis_margins', 'tip_over_moments', 'critical_axis', 'markers'):
        assert len(published[name]) == counts[name], name
    assert len(published['diagnostics']) > counts['diagnostics']

    # ~/margin throughout: every cycle, the core's value, bit for bit what was published.
    assert len(h.margins) == len(h.zmp) == len(published['margin']) == 9 + 10 + 5
    assert h.margins == published['margin']
    for margin, zmp in zip(h.margins, h.zmp):
        result = expected_result(*states[key(zmp.header.stamp)])
        assert margin == pytest.approx(float(result.margin), rel=1e-12, abs=1e-12)


# -- stale, bad input, recovery ----------------------------------------------------------------


def _good_start(h, count=5):
    for k in range(count):
        h.send_state(k, HOME, DQ)
    h.wait_status('diagnostics', lambda s: s.level == OK)
    return count


def test_stale_and_recovery(harness):
    h = harness()
    k = _good_start(h)
    last_output = h.node.monitor.last_output
    a0, d0 = len(h.alarms), len(h.diagnostics)
    stale = h.wait_status('alarm', lambda s: s.level == STALE, after=a0)
    age = float(re.match(r'no margin for ([0-9.]+) s: no new joint state$',
                         stale.message).group(1))
    assert 0.3 - 0.005 <= age < 0.3 + 0.05 + 2.0   # stale_timeout + a diagnostics period (age
    # printed with 2 decimals: 0.3001 s reads 0.30)
    diag = h.wait_status('diagnostics', lambda s: s.level == STALE, after=d0)
    assert diag.message.startswith('no margin for ')
    assert diag.message.endswith(' s: no new joint state')
    assert h.node.monitor.last_output is last_output
    n_markers = len(h.markers)
    h.spin_for(0.2)                               # no markers while stale
    assert len(h.markers) == n_markers
    # Back after 1 s of stamp time: filters restart, then margins and OK again.
    k += 100
    produced = [h.send_state(k + j, HOME, DQ) for j in range(3)]
    assert produced == [False, True, True]
    h.wait_status('diagnostics', lambda s: s.level == OK, after=len(h.diagnostics))
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'OK' and s.stamp == tick(k + 1),
                  after=a0)
    _assert_outputs_match(h, {tick(j): (HOME, DQ) for j in list(range(5)) + [k + 1, k + 2]})


def _bad(kind, k, j, last_good):
    """Return the messages [(topic, msg)] of bad tick ``k`` (``j``-th of the bad phase)."""
    q, dq = HOME.copy(), DQ.copy()
    odom = [('odom', odometry(tick(k)))]
    if kind == 'nan_position':
        q[2] = math.nan
    elif kind == 'inf_velocity':
        dq[9] = math.inf
    elif kind == 'unknown_joint':
        return odom + [('joint_states', joint_state(
            tick(k), NAMES + ('gripper_joint',), list(q) + [0.0], list(dq) + [0.0]))]
    elif kind == 'missing_joints':
        return odom + [('joint_states', joint_state(tick(k), LEFT, q[:6], dq[:6]))]
    elif kind == 'length_mismatch':
        msg = joint_state(tick(k), NAMES, q, dq)
        msg.position = msg.position[:-1]
        return odom + [('joint_states', msg)]
    elif kind == 'old_stamp':
        return odom + [('joint_states', joint_state(last_good - (j + 1) * 1_000, NAMES, q,
                                                    dq))]
    elif kind == 'odom_silent':
        odom = []
    elif kind == 'odom_nan':
        odom = [('odom', odometry(tick(k), (0.3, math.nan, 0.0, 0.0, 0.0, 0.4)))]
    elif kind == 'odom_wrong_frame':
        odom = [('odom', odometry(tick(k), child='odom'))]
    return odom + [('joint_states', joint_state(tick(k), NAMES, q, dq))]


# kind: (the text the diagnostics must contain, the rejection counter that must be there)
BAD_INPUTS = {
    'nan_position': ("JointState position of 'left_elbow_joint' is nan",
                     'joint_states: rejected non_finite'),
    'inf_velocity': ("JointState velocity of 'right_wrist_1_joint' is inf",
                     'joint_states: rejected non_finite'),
    'unknown_joint': ("not in the robot model: ['gripper_joint']",
                      'joint_states: rejected unknown_joint'),
    'missing_joints': (f'stale joints: {list(RIGHT)}', None),
    'length_mismatch': ('JointState has 12 names but 11 positions',
                        'joint_states: rejected length_mismatch'),
    # Ever older stamps: rejected; every 10th restarts the source (a time reset), but no
    # margin comes back until the stamps increase again.
    'old_stamp': ('JointState stamp 100.0',
                  'joint_states: rejected out_of_order'),
    'odom_silent': ('odometry stale: ', None),
    'odom_nan': ('Odometry twist is not finite', 'odom: rejected non_finite'),
    'odom_wrong_frame': ("Odometry child_frame_id 'odom' is not 'base_link'",
                         'odom: rejected wrong_frame'),
}


@pytest.mark.parametrize('kind', sorted(BAD_INPUTS))
def test_bad_input_fails_closed_and_recovers(harness, kind):
    cause, counter = BAD_INPUTS[kind]
    h = harness()
    k = _good_start(h)
    last_good = tick(k - 1)
    last_output = h.node.monitor.last_output
    n_outputs, a0, d0 = len(h.zmp), len(h.alarms), len(h.diagnostics)
    # Bad phase, 0.5 s of stamp time after the good data: until the diagnostics say why.
    k += 50
    bad_stamps = set()
    found = None
    deadline = time.monotonic() + 15.0
    j = 0
    while found is None and time.monotonic() < deadline:
        for topic, msg in _bad(kind, k, j, last_good):
            h.send(topic, msg)
            if topic == 'joint_states':
                bad_stamps.add(key(msg.header.stamp))
        k, j = k + 1, j + 1
        h.spin_for(0.01)
        found = next((s for s in h.diagnostics[d0:]
                      if s.level == STALE and cause in s.text()), None)
    assert found is not None, (
        f'no STALE diagnostics naming {cause!r}; last: '
        f'{h.diagnostics[-1].text() if h.diagnostics else None}')
    if counter is not None:
        assert int(found.values[counter]) > 0
    assert h.wait_status('alarm', lambda s: s.level == STALE, after=a0)
    # Fail closed: no margin came from the bad phase.
    assert h.node.monitor.last_output is last_output
    assert len(h.zmp) == n_outputs
    # Good data again: margins and OK by themselves.
    k += 50
    produced = [h.send_state(k + i, HOME, DQ) for i in range(3)]
    assert produced == [False, True, True]
    h.wait_status('diagnostics', lambda s: s.level == OK, after=len(h.diagnostics))
    h.wait_status('alarm', lambda s: s.values['alarm'] == 'OK' and s.stamp == tick(k + 1),
                  after=a0)
    assert not bad_stamps & set(h.zmp_stamps())
    _assert_outputs_match(h, {tick(i): (HOME, DQ) for i in list(range(5)) + [k + 1, k + 2]})
    assert h.node.monitor.problem is None


def test_stale_message_names_the_rejection(harness):
    h = harness()
    k = _good_start(h)
    d0 = len(h.diagnostics)
    found = None
    deadline = time.monotonic() + 10.0
    while found is None and time.monotonic() < deadline:
        for topic, msg in _bad('nan_position', k, 0, 0):
            h.send(topic, msg)
        k += 1
        h.spin_for(0.01)
        found = next((s for s in h.diagnostics[d0:] if s.level == STALE), None)
    assert found is not None
    assert "'left_elbow_joint' is nan" in found.message


@pytest.mark.parametrize('inputs, message', [
    ('none', 'no margin yet: no joint state received yet'),
    ('joints_only', 'no margin yet: no odometry received yet'),
    ('left_arm_only', f'no margin yet: missing joints: {list(RIGHT)}'),
])
def test_startup_without_usable_input(harness, inputs, message):
    h = harness()
    for k in range(4):
        if inputs != 'none':
            if inputs == 'left_arm_only':
                h.send('odom', odometry(tick(k)))
            names = LEFT if inputs == 'left_arm_only' else NAMES
            h.send('joint_states', joint_state(tick(k), names, HOME[:len(names)]))
    d0 = len(h.diagnostics)
    diag = h.wait_status('diagnostics', lambda s: True, after=d0)
    assert diag.level == STALE and diag.message == message
    assert [a.message for a in h.alarms] == ['starting: no joint state received yet']
    assert h.node.monitor.last_output is None
    h.spin_for(0.1)
    assert h.zmp == [] and h.margins == []


def test_imu_input(harness):
    h = harness({'use_imu': True})
    still = (0.0,) * 6
    for k in range(3):
        h.send('odom', odometry(tick(k), still))
        assert not h.send_joints(joint_state(tick(k), NAMES, HOME, DQ))
    diag = h.wait_status('diagnostics', lambda s: True, after=len(h.diagnostics))
    assert diag.level == STALE
    assert diag.message == 'no margin yet: no IMU sample received yet'
    g = float(np.linalg.norm(core().default_gravity))
    states = {}
    for k in range(3, 6):                        # level and at rest: the specific force is +g
        h.send('imu', imu(tick(k), (0.0, 0.0, g)))
        h.send('odom', odometry(tick(k), still))
        states[tick(k)] = (HOME, DQ)
        assert h.send_joints(joint_state(tick(k), NAMES, HOME, DQ))
    for i, ns in enumerate(h.zmp_stamps()):
        result = expected_result(HOME, DQ, twist=still)
        assert ns in states
        assert h.margins[i] == pytest.approx(float(result.margin), rel=1e-12, abs=1e-12)
    h.send('imu', imu(tick(6), (0.0, 0.0, g), frame='camera_link'))
    assert h.node.monitor.stats['imu'].rejected == {'unknown_frame': 1}


def test_imu_vibration_is_measured_and_reported(harness):
    """Kalman: an IMU noisier than configured (a vibrating mount) is measured, WARN."""
    h = harness({'use_imu': True, 'estimator': 'kalman'})
    g = float(np.linalg.norm(core().default_gravity))
    still = (0.0,) * 6
    rng = np.random.default_rng(0)
    for k in range(80):
        shake = 0.2 * rng.normal(size=2)                 # 10× the configured 0.02 m/s²
        h.send('odom', odometry(tick(k), still))
        h.send('imu', imu(tick(k), (shake[0], shake[1], g)))
        h.send_joints(joint_state(tick(k), NAMES, HOME, DQ))
    key = 'IMU accelerometer noise measured [m/s²]'
    diag = h.wait_status('diagnostics', lambda s: key in s.values, after=len(h.diagnostics))
    measured = float(diag.values[key].split()[0])
    assert 0.1 < measured < 0.3                          # 0.2 in x and y, 0 in z: ~0.16
    assert '(configured 0.02)' in diag.values[key]
    assert diag.level == WARN and 'IMU noisier than configured' in diag.message


def test_the_joints_measured_position_noise_is_reported(harness):
    """Kalman: exact positions (finer than the configured encoder) are measured and said."""
    h = harness({'estimator': 'kalman', 'kalman.joint_noise_window': 8})
    still = (0.0,) * 6
    omega = 0.5 + 0.05 * np.arange(len(NAMES))     # slow: q⃛ T³ far below an encoder step
    for k in range(120):
        t = k * 0.01
        h.send('odom', odometry(tick(k), still))
        h.send_joints(joint_state(tick(k), NAMES, HOME + 0.1 * np.sin(omega * t),
                                  0.1 * omega * np.cos(omega * t)))
    key = 'revolute joint position noise used [rad]'
    diag = h.wait_status('diagnostics', lambda s: key in s.values and 'not yet' not in
                         s.values[key], after=len(h.diagnostics))
    used, measured = (float(word.strip(',')) for word in diag.values[key].split()[0:3:2])
    configured = 2 * math.pi / 2 ** 19 / math.sqrt(12.0)
    assert f'configured {configured:.3g})' in diag.values[key]
    assert measured < 0.1 * configured and used < configured / 8
    assert used >= 2.0 / math.sqrt(2.0) * measured


def test_use_sim_time(harness):
    """Staleness and every output stamp follow /clock, not the wall clock."""
    h = harness({'use_sim_time': True})
    clock = h.probe.create_publisher(Clock, '/clock', 10)
    assert h.spin_until(lambda: clock.get_subscription_count() > 0)
    t0 = 1000 * 1_000_000_000

    def set_clock(ns):
        for _ in range(3):
            clock.publish(Clock(clock=stamp(ns)))
            if h.spin_until(lambda: h.node.get_clock().now().nanoseconds == ns, 3.0):
                return
        raise AssertionError('the node clock did not follow /clock')

    set_clock(t0)
    for k in range(5):
        h.send_state(k, HOME, DQ)
    d0 = len(h.diagnostics)
    set_clock(t0 + 100_000_000)
    ok = h.wait_status('diagnostics', lambda s: s.stamp == t0 + 100_000_000, after=d0)
    assert ok.level == OK
    # Wall time passes (well over stale_timeout = 0.3 s), sim time does not: nothing goes stale.
    a0, d1 = len(h.alarms), len(h.diagnostics)
    h.spin_for(0.8)
    assert all(s.level != STALE for s in h.alarms[a0:] + h.diagnostics[d1:])
    set_clock(t0 + 200_000_000)
    ok = h.wait_status('diagnostics', lambda s: s.stamp == t0 + 200_000_000, after=d1)
    assert ok.level == OK
    assert all(s.level != STALE for s in h.alarms[a0:])
    # 0.5 s of sim time without joint states (the last came at sim 1000.0): STALE.
    set_clock(t0 + 500_000_000)
    diag = h.wait_status('diagnostics', lambda s: s.stamp == t0 + 500_000_000, after=d1)
    assert diag.level == STALE
    assert diag.message == 'no margin for 0.50 s: no new joint state'
    alarm = h.wait_status('alarm', lambda s: s.level == STALE, after=a0)
    assert alarm.stamp == t0 + 500_000_000
    assert alarm.message == 'no margin for 0.50 s: no new joint state'
    # Recovery at a later sim time.
    set_clock(t0 + 600_000_000)
    for j in range(3):
        h.send_state(200 + j, HOME, DQ)
    set_clock(t0 + 700_000_000)
    diag = h.wait_status('diagnostics', lambda s: s.stamp == t0 + 700_000_000, after=d1)
    assert diag.level == OK
    assert diag.values['joint_states: age [s]'] == '0.100'


# -- parameters -------------------------------------------------------------------------------


@pytest.mark.parametrize('changes, atomic, reason', [
    ({'warn_threshold': 0.05}, False,
     'warn_threshold = 0.05: must be above critical_threshold (0.1)'),
    ({'critical_threshold': 0.3}, False,
     'warn_threshold = 0.3: must be above critical_threshold (0.3)'),
    ({'critical_threshold': 0.5}, False, 'must be above critical_threshold'),
    ({'warn_threshold': 0.05, 'critical_threshold': 0.2}, True, 'must be above'),
    ({'warn_threshold': 0.05, 'critical_threshold': 0.01}, True, None),
    ({'critical_threshold': 0.2, 'warn_threshold': 0.25}, False, None),
    ({'hysteresis': -0.01}, False, 'out of range'),
    ({'min_dwell': -1.0}, False, 'out of range'),
    ({'warn_threshold': 20.0}, False, 'out of range'),
    ({'warn_threshold': 'high'}, False, 'Wrong parameter type'),
    ({'payload.left.mass': -1.0}, False, 'out of range'),
    ({'payload.left.mass': math.nan}, False, 'out of range'),
    ({'payload.left.com': [0.0, 0.0]}, False,
     'payload.left.com = [0.0, 0.0]: needs 3 finite values [m]'),
    ({'payload.left.com': [0.0, math.inf, 0.0]}, False, 'needs 3 finite values'),
    ({'payload.right.mass': 3.0}, False, None),
    ({'payload.left.com': [0.0, 0.0, 0.1]}, False, None),
])
def test_parameter_validation(harness, changes, atomic, reason):
    h = harness()
    node = h.node
    before = {p.name: p.value for p in node.get_parameters(list(changes))}
    params = [Parameter(name, value=value) for name, value in changes.items()]
    if atomic:
        results = [node.set_parameters_atomically(params)]
    else:
        results = node.set_parameters(params)
    after = {p.name: p.value for p in node.get_parameters(list(changes))}
    if reason is None:
        assert all(r.successful for r in results), [r.reason for r in results]
        for name, value in changes.items():
            got = list(after[name]) if isinstance(value, list) else after[name]
            assert got == value, name
    else:
        assert not results[-1].successful
        assert reason in results[-1].reason
        for name in changes:                      # nothing of a refused change is applied
            assert np.array_equal(np.asarray(after[name], dtype=object),
                                  np.asarray(before[name], dtype=object)), name
    # The monitor uses exactly what the parameters say.
    v = {p.name: p.value for p in node.get_parameters(
        ['warn_threshold', 'critical_threshold', 'hysteresis', 'min_dwell'])}
    alarm = node.monitor.alarm
    assert (alarm.warn, alarm.critical, alarm.hysteresis, alarm.min_dwell) == (
        v['warn_threshold'], v['critical_threshold'], v['hysteresis'], v['min_dwell'])
    payloads = node.robot.payloads
    for arm in ('left', 'right'):
        assert payloads[arm].mass == node.get_parameter(f'payload.{arm}.mass').value
        assert list(payloads[arm].com) == list(node.get_parameter(f'payload.{arm}.com').value)


READ_ONLY = {'robot_config': 'tiago_dual', 'joint_state_topics': ['other'],
             'odom_topic': 'other', 'odom_child_frame': 'other', 'platform_inertia': False,
             'cutoff_hz': 10.0, 'joint_timeout': 0.5, 'odom_timeout': 0.5, 'max_gap': 0.5,
             'stale_timeout': 2.0, 'diagnostics_period': 2.0, 'markers_period': 2.0,
             'log_period': 2.0, 'use_imu': True, 'imu_topic': 'other', 'imu_frame': 'other',
             'imu_timeout': 0.5}


def test_robot_model_parameters_are_read_only(harness):
    h = harness()
    before = {p.name: p.value for p in h.node.get_parameters(list(READ_ONLY))}
    for name, value in READ_ONLY.items():
        (result,) = h.node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, name
        assert 'read-only' in result.reason, name
    after = {p.name: p.value for p in h.node.get_parameters(list(READ_ONLY))}
    assert after == before
    assert h.node.monitor.settings.joint_timeout == before['joint_timeout']


def _evaluator(payloads):
    model = RobotModel.load(robot_config_path('reference_dual_arm'))
    for arm, (mass, com) in payloads.items():
        model.set_payload(arm, Payload(mass, com))
    return StabilityEvaluator(model)


def test_payload_is_live(harness):
    h = harness()
    q = _lift_posture(1.0)                        # arms forward: the payload matters
    states = {}
    for k in range(3):
        states[tick(k)] = (q, DQ)
        h.send_state(k, q, DQ)
    _assert_outputs_match(h, states)
    assert h.node.set_parameters_atomically([
        Parameter('payload.left.mass', value=12.0),
        Parameter('payload.left.com', value=[0.05, 0.0, 0.02])]).successful
    heavy = _evaluator({'left': (12.0, (0.05, 0.0, 0.02)), 'right': (5.0, (0.0, 0.0, 0.0))})
    n = len(h.margins)
    for k in range(3, 6):
        assert h.send_state(k, q, DQ)
    result = expected_result(q, DQ, evaluator=heavy)
    assert h.margins[n:] == pytest.approx([float(result.margin)] * 3, rel=1e-12)
    assert float(result.margin) < h.margins[n - 1] - 0.05   # heavier in front: less margin


# -- stand-alone process ------------------------------------------------------------------


def _flatten(prefix, tree):
    for name, value in tree.items():
        if isinstance(value, dict):
            yield from _flatten(f'{prefix}{name}.', value)
        else:
            yield f'{prefix}{name}', value


def _file_parameters(path):
    with open(path) as stream:
        return dict(_flatten('', yaml.safe_load(stream)['/**']['ros__parameters']))


def _launch(command, tmp_path, name):
    out = open(tmp_path / f'{name}.stdout', 'w')
    err = open(tmp_path / f'{name}.stderr', 'w')
    process = subprocess.Popen(command, cwd=ROOT, stdout=out, stderr=err,
                               stdin=subprocess.DEVNULL, env=dict(os.environ))
    out.close()
    err.close()
    return process


def _stop(process, tmp_path, name, sig=signal.SIGINT):
    """Send ``sig``, wait for the exit; return (exit code, stderr text)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        code = process.wait(timeout=20.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return code, (tmp_path / f'{name}.stderr').read_text()


def _call(probe, future, timeout=10.0):
    assert probe.spin_until(future.done, timeout), 'parameter service did not answer'
    return future.result()


def _remote_parameters(probe, client, names):
    response = _call(probe, client.get_parameters(list(names)))
    return {name: parameter_value_to_python(value)
            for name, value in zip(names, response.values)}


def _assert_round_trip(remote, expected):
    for name, value in expected.items():
        got = remote[name]
        if isinstance(value, list):
            assert list(got) == value, name
        else:
            assert got == value and type(got) is type(value), name


def test_stand_alone_node_with_params_file(tmp_path):
    """``python -m tosm_monitor.ros.node --ros-args --params-file``: values, margins, Ctrl-C."""
    params_file = PARAMS / 'reference_dual_arm.yaml'
    command = [sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args', '--params-file',
               str(params_file), '-p', 'payload.left.mass:=2.5',
               '-p', 'estimator:=lowpass']          # margins in closed form (node_helpers.FAST)
    process = _launch(command, tmp_path, 'node')
    probe = None
    try:
        probe = Probe(qos=RELIABLE)
        probe.wait_connected(timeout=30.0)
        client = AsyncParameterClient(probe.probe, 'tosm_monitor')
        assert client.wait_for_services(timeout_sec=20.0)
        expected = _file_parameters(params_file)
        expected['payload.left.mass'] = 2.5        # -p after the file wins
        _assert_round_trip(_remote_parameters(probe, client, list(expected)), expected)
        # Margins over DDS equal the core with the same payloads.
        light = _evaluator({'left': (2.5, (0.0, 0.0, 0.0)), 'right': (5.0, (0.0, 0.0, 0.0))})
        rng = np.random.default_rng(3)
        k = 0
        while not (probe.margins and probe.zmp):   # warm-up until both outputs flow
            assert k < 200, 'no margin from the stand-alone node'
            probe.publishers['odom'].publish(odometry(tick(k)))
            probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, HOME, DQ))
            probe.spin_until(lambda: probe.margins and probe.zmp, 0.1)
            k += 1
        counts = None                              # let the warm-up outputs settle
        while counts != (len(probe.margins), len(probe.zmp)):
            counts = (len(probe.margins), len(probe.zmp))
            probe.spin_for(0.3)

        def exchange(evaluator, count):
            nonlocal k
            checked = 0
            for _ in range(count):
                m0, z0 = len(probe.margins), len(probe.zmp)
                q = HOME + rng.uniform(-0.5, 0.5, len(NAMES))
                probe.publishers['odom'].publish(odometry(tick(k)))
                probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, q, DQ))
                if probe.spin_until(lambda: len(probe.margins) > m0 and len(probe.zmp) > z0,
                                    5.0):
                    assert key(probe.zmp[z0].header.stamp) == tick(k)
                    result = expected_result(q, DQ, evaluator=evaluator)
                    assert probe.margins[m0] == pytest.approx(float(result.margin), rel=1e-12)
                    checked += 1
                k += 1
            return checked

        assert exchange(light, 10) >= 8               # best effort: allow a lost input
        # Live and refused parameter changes through the parameter services.
        refused = _call(probe, client.set_parameters(
            [Parameter('warn_threshold', value=0.05)])).results[0]
        assert not refused.successful and 'must be above critical_threshold' in refused.reason
        read_only = _call(probe, client.set_parameters(
            [Parameter('robot_config', value='tiago_dual')])).results[0]
        assert not read_only.successful and 'read-only' in read_only.reason
        done = _call(probe, client.set_parameters(
            [Parameter('payload.left.mass', value=0.0)])).results[0]
        assert done.successful
        empty = _evaluator({'left': (0.0, (0.0, 0.0, 0.0)), 'right': (5.0, (0.0, 0.0, 0.0))})
        assert exchange(empty, 5) >= 4
    finally:
        if probe is not None:
            probe.close()
        code, stderr = _stop(process, tmp_path, 'node')
    assert code == 0, stderr
    assert 'Traceback' not in stderr
    assert 'monitoring reference_dual_arm' in stderr


def test_console_script_with_params_file(tmp_path):
    """The ``tosm_monitor_node`` console script takes a params file; Ctrl-C exits cleanly."""
    script = Path(sys.executable).with_name('tosm_monitor_node')
    if not script.exists():
        pytest.skip('tosm_monitor_node console script not installed in this environment')
    params_file = PARAMS / 'tiago_dual.yaml'
    process = _launch([str(script), '--ros-args', '--params-file', str(params_file)],
                      tmp_path, 'script')
    probe = None
    try:
        probe = Probe(qos=RELIABLE)
        probe.wait_connected(timeout=30.0)
        client = AsyncParameterClient(probe.probe, 'tosm_monitor')
        assert client.wait_for_services(timeout_sec=20.0)
        expected = _file_parameters(params_file)
        _assert_round_trip(_remote_parameters(probe, client, list(expected)), expected)
        alarm = []
        probe.probe.create_subscription(DiagnosticArray, '/tosm_monitor/alarm',
                                        alarm.append, LATCHED)
        assert probe.spin_until(lambda: alarm, 10.0)
        assert alarm[0].status[0].hardware_id == 'tiago_dual'
    finally:
        if probe is not None:
            probe.close()
        code, stderr = _stop(process, tmp_path, 'script')
    assert code == 0, stderr
    assert 'Traceback' not in stderr


def _broken_thresholds(tmp_path):
    source = ROOT / 'config' / 'robots' / 'reference_dual_arm.yaml'
    data = yaml.safe_load(source.read_text())
    data['robot']['urdf'] = str(source.with_name(data['robot']['urdf']))
    data['robot']['thresholds'] = {'warn': 0.1, 'critical': 0.3}
    path = tmp_path / 'broken.yaml'
    path.write_text(yaml.safe_dump(data))
    return str(path), 'thresholds.warn'


def _unparsable(tmp_path):
    path = tmp_path / 'unparsable.yaml'
    path.write_text('robot: [unclosed\n')
    return str(path), 'cannot parse'


@pytest.mark.parametrize('make', [
    _broken_thresholds, _unparsable,
    lambda tmp_path: ('no_such_robot', "'config/robots/no_such_robot.yaml' not found"),
], ids=['invalid_field', 'unparsable', 'unknown_robot'])
def test_broken_robot_config_exits_with_code_2(tmp_path, make):
    robot_config, detail = make(tmp_path)
    result = subprocess.run(
        [sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args', '-p',
         f'robot_config:={robot_config}'], cwd=ROOT, capture_output=True, text=True,
        timeout=60.0, stdin=subprocess.DEVNULL)
    assert result.returncode == 2, result.stderr
    assert 'Traceback' not in result.stderr
    assert 'tosm_monitor_node: configuration error: ' in result.stderr
    assert detail in result.stderr


@pytest.mark.parametrize('override', ['warn_threshold:=0.05', 'payload.left.com:=[0.0,0.1]'])
def test_invalid_start_up_parameter_exits_with_code_2(override):
    result = subprocess.run(
        [sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args', '-p', override], cwd=ROOT,
        capture_output=True, text=True, timeout=60.0, stdin=subprocess.DEVNULL)
    assert result.returncode == 2
    assert 'Traceback' not in result.stderr


def test_params_file_applies_under_a_namespace_and_another_node_name(tmp_path):
    """
    Issue 11.1: the bundled params files ('/**') apply under any namespace and node name.

    A file keyed by one node name that does not apply, and the default robot it leaves, are
    both named in the log.
    """
    fqn = '/robot1/my_monitor'
    process = _launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                       '--params-file', str(PARAMS / 'tiago_dual.yaml'),
                       '-r', '__ns:=/robot1', '-r', '__node:=my_monitor'], tmp_path, 'ns')
    probe = None
    try:
        probe = Probe(qos=RELIABLE, node=fqn, joint_topics=(), odom_topic='')
        client = AsyncParameterClient(probe.probe, fqn)
        assert client.wait_for_services(timeout_sec=30.0)
        expected = _file_parameters(PARAMS / 'tiago_dual.yaml')
        _assert_round_trip(_remote_parameters(probe, client, list(expected)), expected)
        alarm = []
        probe.probe.create_subscription(DiagnosticArray, f'{fqn}/alarm', alarm.append, LATCHED)
        assert probe.spin_until(lambda: alarm, 10.0)
        assert alarm[0].status[0].hardware_id == 'robot1/tiago_dual'
    finally:
        if probe is not None:
            probe.close()
        code, stderr = _stop(process, tmp_path, 'ns')
    assert code == 0, stderr
    assert 'none of its sections' not in stderr and 'robot_config is not set' not in stderr
    # the same file keyed by the default node name: skipped by rcl under a namespace
    old = tmp_path / 'keyed_by_name.yaml'
    data = yaml.safe_load((PARAMS / 'tiago_dual.yaml').read_text())
    old.write_text(yaml.safe_dump({'tosm_monitor': data['/**']}))
    process = _launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                       '--params-file', str(old), '-r', '__ns:=/robot1'], tmp_path, 'old')
    deadline = time.monotonic() + 30.0
    stderr = ''
    # the node's own 'monitoring <robot> (...)' line, not the warning's 'monitoring the
    # default robot': stopped before it is built, the test would probe start-up signals
    while time.monotonic() < deadline and 'monitoring reference_dual_arm (' not in stderr:
        time.sleep(0.2)
        stderr = (tmp_path / 'old.stderr').read_text()
    code, stderr = _stop(process, tmp_path, 'old')
    assert code == 0, stderr
    assert (f"params file {old}: none of its sections ['tosm_monitor'] applies to "
            '/robot1/tosm_monitor') in stderr
    assert ('robot_config is not set for /robot1/tosm_monitor: monitoring the default robot '
            "'reference_dual_arm'") in stderr


def test_two_monitors_in_two_namespaces_are_told_apart(tmp_path):
    """Issue 11.8: status names and hardware ids carry the node's namespace."""
    processes = [_launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                          '--params-file', str(PARAMS / 'reference_dual_arm.yaml'),
                          '-r', f'__ns:=/{ns}', '-p', 'diagnostics_period:=0.2'],
                         tmp_path, ns) for ns in ('robot1', 'robot2')]
    probe = None
    seen = set()
    try:
        probe = Probe(qos=RELIABLE, joint_topics=(), odom_topic='')
        probe.probe.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda msg: seen.update((s.name, s.hardware_id) for s in msg.status), RECORD)
        for ns in ('robot1', 'robot2'):
            probe.probe.create_subscription(
                DiagnosticArray, f'/{ns}/tosm_monitor/alarm',
                lambda msg: seen.update((s.name, s.hardware_id) for s in msg.status), LATCHED)
        expected = {(f'{ns}/tosm_monitor: {task}', f'{ns}/reference_dual_arm')
                    for ns in ('robot1', 'robot2')
                    for task in ('tip-over stability', 'tip-over alarm')}
        assert probe.spin_until(lambda: expected <= seen, 30.0), seen
    finally:
        if probe is not None:
            probe.close()
        results = [_stop(p, tmp_path, ns) for p, ns in zip(processes, ('robot1', 'robot2'))]
    for code, stderr in results:
        assert code == 0, stderr


def _readme_qos():
    """Return {topic: (reliability, durability, depth)} from the README's node topic table."""
    found = {}
    for topic, (_, qos) in readme_topic_table().items():
        reliability, durability, depth = (part.strip() for part in qos.split(','))
        found[topic] = (reliability, durability, int(depth.split()[1]))
    return found


def test_readme_states_the_qos_of_every_topic(harness):
    """Issue 11.9: the README's QoS column is what the node's endpoints offer."""
    h = harness({'use_imu': True})
    reliabilities = {ReliabilityPolicy.RELIABLE: 'reliable',
                     ReliabilityPolicy.BEST_EFFORT: 'best effort'}
    durabilities = {DurabilityPolicy.VOLATILE: 'volatile',
                    DurabilityPolicy.TRANSIENT_LOCAL: 'transient local'}
    documented = _readme_qos()
    endpoints = {e.topic_name: e for e in h.node.publishers} | {
        e.topic_name: e for e in h.node.subscriptions}
    assert len(documented) == 17
    named = set()
    for topic, (reliability, durability, depth) in documented.items():
        full = (topic.replace('~', '/tosm_monitor') if topic.startswith('~')
                else '/' + topic.lstrip('/'))
        named.add(full)
        qos = endpoints[full].qos_profile
        assert (reliabilities[qos.reliability], durabilities[qos.durability], qos.depth) == \
            (reliability, durability, depth), topic
    # and every topic of the node is in the table (rclpy's own aside)
    assert set(endpoints) - named <= {'/rosout', '/parameter_events'}


def test_stale_exactly_stale_timeout_after_the_last_margin(tmp_path):
    """
    Issue 11.6: the alarm goes STALE stale_timeout after the last margin.

    With /diagnostics every 5 s: a 0.2 s gap stays fresh, a 0.8 s outage between two ticks
    and the inputs' end both give STALE 0.5 s after the last margin.
    """
    with _node_and_probe(tmp_path, 'stale', 'stale_timeout:=0.5', 'diagnostics_period:=5.0',
                         'estimator:=lowpass') as probe:
        k = 0

        def feed(seconds):
            """Stream good inputs for about ``seconds``; return when the last was sent."""
            nonlocal k
            count = int(round(seconds / 0.01))
            _stream(probe, [tick(j) for j in range(k, k + count)])
            k += count
            return time.monotonic()

        def states(since):
            return [(s.received, s.values['alarm']) for s in probe.alarms if s.received > since]

        feed(1.0)
        assert probe.spin_until(lambda: probe.alarms and probe.alarms[-1].values['alarm'] == 'OK',
                                10.0)
        start = time.monotonic()
        feed(0.5)
        probe.spin_for(0.2)                                   # a 0.2 s gap
        feed(0.5)
        assert all(level == 'OK' for _, level in states(start)), states(start)
        for _ in range(2):                                    # an outage, then the end
            last = feed(0.3)
            assert probe.spin_until(lambda: any(level == 'STALE' for _, level in states(last)),
                                    3.0), 'no STALE'
            went = next(t for t, level in states(last) if level == 'STALE') - last
            assert 0.35 < went < 0.9, went                    # 0.5 s, not the 5 s tick
            probe.spin_for(0.8 - went)


@contextlib.contextmanager
def _process_and_probe(command, tmp_path, name: str, connect: bool = True):
    """
    Run ``command`` (a node) as its own process, with a probe in this one.

    Yields (process, probe), the probe connected to the node's topics if ``connect``;
    afterwards the node must exit with code 0 on Ctrl-C, without a traceback or a
    RuntimeWarning (numpy's, from an overflow).  Its stderr is ``tmp_path/<name>.stderr``.
    """
    process = _launch(command, tmp_path, name)
    probe = None
    try:
        probe = Probe(qos=RELIABLE)
        if connect:
            probe.wait_connected(timeout=30.0)
        yield process, probe
    finally:
        if probe is not None:
            probe.close()
        code, stderr = _stop(process, tmp_path, name)
    assert code == 0, stderr
    assert 'Traceback' not in stderr and 'RuntimeWarning' not in stderr, stderr


@contextlib.contextmanager
def _node_and_probe(tmp_path, name: str, *parameters: str):
    """Run the node (reference params file plus ``-p`` ``parameters``); yield a probe."""
    overrides = [item for p in parameters for item in ('-p', p)]
    with _process_and_probe([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                             '--params-file', str(PARAMS / 'reference_dual_arm.yaml'),
                             *overrides], tmp_path, name) as (_, probe):
        yield probe


def _stream(probe, stamps, joint_states=None, odometries=None) -> None:
    """Publish odometry and a joint state at each stamp, 10 ms apart (home, DQ unless given)."""
    for k, ns in enumerate(stamps):
        probe.publishers['odom'].publish((odometries or {}).get(ns, odometry(ns)))
        probe.publishers['joint_states'].publish(
            (joint_states or {}).get(ns, joint_state(ns, NAMES, HOME, DQ)))
        probe.spin_for(0.01)


def _warm_up(probe, stamp) -> int:
    """Publish good inputs at ``stamp(k)`` until margins flow; return the next k."""
    k = 0
    while not probe.zmp:
        assert k < 300, 'no margin'
        _stream(probe, [stamp(k)])
        k += 1
    return k


def _assert_kept(probe, good) -> None:
    """Every one of the ``good`` stamps gets its margin."""
    assert probe.spin_until(lambda: set(good) <= set(probe.zmp_stamps()), 10.0), \
        'good inputs after the bad ones were lost'


def test_positions_beyond_the_urdf_limits_are_rejected_and_counted(tmp_path):
    """Issue 11.4: 1e308 rad, and 100 rad on a ±2π joint: rejected, counted, nothing lost."""
    with _node_and_probe(tmp_path, 'limits', 'estimator:=lowpass',
                         'diagnostics_period:=0.2') as probe:
        k = _warm_up(probe, tick)
        wild, elbow = HOME.copy(), HOME.copy()
        wild[0] = 1e308
        elbow[NAMES.index('left_elbow_joint')] = 100.0              # limits ±2π
        bad = {tick(k): joint_state(tick(k), NAMES, wild, DQ),
               tick(k + 1): joint_state(tick(k + 1), NAMES, elbow, DQ)}
        good = [tick(j) for j in range(k + 2, k + 22)]
        _stream(probe, list(bad) + good, joint_states=bad)
        _assert_kept(probe, good)
        assert not set(probe.zmp_stamps()) & set(bad)                # no margin from them
        status = probe.wait_status(
            'diagnostics', lambda s: s.values.get('joint_states: rejected limit_exceeded') == '2')
        assert 'beyond its URDF limits' in status.text()


def test_a_message_stamped_far_ahead_is_rejected_not_the_good_ones_after_it(tmp_path):
    """Issue 11.5: a stamp 1000 s after the node clock is counted; the next ones all score."""
    with _node_and_probe(tmp_path, 'ahead', 'estimator:=lowpass',
                         'diagnostics_period:=0.2') as probe:
        base = time.time_ns()                       # the node's clock: system time

        def stamp(k):
            return base + k * 10_000_000
        k = _warm_up(probe, stamp)
        ahead = stamp(k) + 1000 * 10 ** 9
        probe.publishers['joint_states'].publish(joint_state(ahead, NAMES, HOME, DQ))
        good = [stamp(j) for j in range(k + 1, k + 21)]
        _stream(probe, good)
        _assert_kept(probe, good)
        assert ahead not in probe.zmp_stamps()
        status = probe.wait_status(
            'diagnostics', lambda s: s.values.get('joint_states: rejected future_stamp') == '1')
        assert 'after the node clock' in status.text()
        assert status.values.get('joint_states: rejected out_of_order') is None


def test_overflowing_inputs_are_counted_and_lose_no_good_input(tmp_path):
    """Issue 11.7: a 1e308 velocity and a 1e308 twist are rejected, counted, not warned of."""
    with _node_and_probe(tmp_path, 'overflow', 'diagnostics_period:=0.2') as probe:
        k = _warm_up(probe, tick)
        huge = np.full(len(NAMES), 1e308)
        good = [tick(j) for j in range(k + 1, k + 21)]
        _stream(probe, [tick(k)] + good,
                joint_states={tick(k): joint_state(tick(k), NAMES, HOME, huge)},
                odometries={tick(k): odometry(tick(k), [1e308, 0, 0, 0, 0, 0])})
        _assert_kept(probe, good)
        probe.wait_status('diagnostics', lambda s: (
            s.values.get('joint_states: rejected implausible') == '1'
            and s.values.get('odom: rejected implausible') == '1'))


def test_sigterm_under_load_exits_cleanly(tmp_path):
    """Issue 11.3: SIGTERM while 1 kHz inputs flow and outputs are subscribed: exit 0, quiet."""
    for trial in range(6):
        process = _launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                           '--params-file', str(PARAMS / 'reference_dual_arm.yaml')],
                          tmp_path, f'term{trial}')
        probe = None
        try:
            probe = Probe(qos=RELIABLE)
            probe.wait_connected(timeout=30.0)
            end = time.monotonic() + 1.0 + 0.1 * trial      # stop at different phases
            k = 0
            while time.monotonic() < end:
                probe.publishers['odom'].publish(odometry(tick(k)))
                probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, HOME, DQ))
                k += 1
                probe.spin_for(0.001)
            process.send_signal(signal.SIGTERM)             # while the inputs still flow
            stop = time.monotonic() + 0.3
            while time.monotonic() < stop:
                probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, HOME, DQ))
                k += 1
                probe.spin_for(0.001)
        finally:
            if probe is not None:
                probe.close()
            code, stderr = _stop(process, tmp_path, f'term{trial}', signal.SIGTERM)
        assert code == 0, (trial, stderr)
        assert 'Traceback' not in stderr and 'Failed to publish' not in stderr, (trial, stderr)


def test_start_up_values_for_parameters_the_robot_lacks_are_named(tmp_path):
    """Issue 11.1: rclpy drops values for undeclared parameters; the node says which."""
    process = _launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args',
                       '--params-file', str(PARAMS / 'reference_dual_arm.yaml'),
                       '-p', 'cutof_hz:=5.0', '-p', 'payload.torso.mass:=1.0'], tmp_path, 'unused')
    deadline = time.monotonic() + 30.0
    stderr = ''
    while time.monotonic() < deadline and 'monitoring' not in stderr:
        time.sleep(0.2)
        stderr = (tmp_path / 'unused.stderr').read_text()
    code, stderr = _stop(process, tmp_path, 'unused')
    assert code == 0, stderr
    assert ('not used by reference_dual_arm: parameter cutof_hz = 5.0: unknown parameter; '
            "did you mean 'cutoff_hz'?") in stderr
    assert ('not used by reference_dual_arm: parameter payload.torso.mass = 1.0: unknown '
            "parameter; did you mean 'payload.left.mass'?; arms with a payload: "
            "['left', 'right']") in stderr
