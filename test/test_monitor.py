"""
The monitoring pipeline without ROS: merging, freshness, rejection, warm-up and recovery.

Expected margins come from ``StabilityEvaluator.evaluate`` on a state built here: the joint
and platform motion estimates are reproduced with separate ``JointMotionEstimator`` and
``Differentiator`` instances fed the same samples (in integer nanoseconds, as the monitor
does), so the results agree to rounding (1e-12; equal bits today).
Stamps are multiples of 1/512 s and the timeouts binary fractions where a boundary is tested.
"""

from types import SimpleNamespace

import numpy as np
import pytest
from tosm_monitor.alarms import AlarmLevel, AlarmTransition
from tosm_monitor.conversions import ImuSample, InputRejected, joint_state_sample
from tosm_monitor.conversions import JointStateSample, odometry_sample, OdometrySample
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.estimation import Differentiator, JointMotionEstimator
from tosm_monitor.monitor import MonitorSettings, StabilityMonitor
from tosm_monitor.resources import robot_config_path

DT = 1.0 / 512.0
NS = 1e-9           # the monitor's filters run on integer-nanosecond stamps
TWIST = np.array([0.4, -0.1, 0.0, 0.0, 0.0, 0.3])


@pytest.fixture(scope='module')
def evaluator():
    return StabilityEvaluator(RobotModel.load(robot_config_path('reference_dual_arm')))


@pytest.fixture(scope='module')
def tiago():
    return StabilityEvaluator(RobotModel.load(robot_config_path('tiago_dual')))


def _names(evaluator):
    return tuple(evaluator.robot.joint_names)


def _arms(evaluator):
    names = _names(evaluator)
    left = tuple(n for n in names if n.startswith('left_'))
    right = tuple(n for n in names if n.startswith('right_'))
    assert len(left) == len(right) == 6 and left + right == names
    return left, right


def _posture(evaluator, t):
    """Return a smooth joint trajectory around the home posture at time ``t``."""
    home = evaluator.robot.posture('home')
    k = np.arange(len(home))
    return home + 0.3 * np.sin(2.0 * np.pi * (0.5 + 0.1 * k) * t + k)


def _twist(t):
    return TWIST * (1.0 + 0.5 * np.sin(2.0 * np.pi * t))


def _ns(t):
    """Return the stamp [ns] the monitor uses for a sample made with float stamp ``t``."""
    return round(t * 1e9)


def _joints(t, names, positions, velocities=None):
    return JointStateSample(t, tuple(names), np.array(positions, dtype=float),
                            None if velocities is None else np.array(velocities, dtype=float))


def _odom(t, twist=TWIST, child='base_link'):
    return OdometrySample(t, child, np.array(twist, dtype=float))


def _monitor(evaluator, **changes):
    # The low-pass estimator: its numbers are known in closed form (see node_helpers.FAST).
    settings = {'odom_child_frame': evaluator.robot.config.base_frame, 'estimator': 'lowpass'}
    settings.update(changes)
    return StabilityMonitor(evaluator, MonitorSettings(**settings))


def _assert_same_result(output, expected):
    # The same computation on the same samples: within 1e-12 (TOM_i: 1e-12 relative, ~400 N·m),
    # not bit for bit, so that the test does not depend on the order of the operations; the
    # critical axis by its value (the home posture has two axes within 4e-12).
    np.testing.assert_allclose(output.result.tom, expected.tom, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(output.result.margins, expected.margins, rtol=0, atol=1e-12)
    assert float(output.result.margin) == pytest.approx(float(expected.margin), abs=1e-12)
    assert expected.margins[int(output.result.critical_axis)] == pytest.approx(
        float(expected.margin), abs=1e-12)
    np.testing.assert_allclose(output.result.zmp, expected.zmp, rtol=0, atol=1e-12)


def _stream(monitor, evaluator, start, count, with_odom=True):
    """Feed ``count`` complete positions-only samples from ``start``; return the outputs."""
    names = _names(evaluator)
    outputs = []
    for k in range(count):
        t = start + k * DT
        if with_odom:
            monitor.odometry(_odom(t))
        outputs.append(monitor.joint_state(_joints(t, names, _posture(evaluator, t))))
    return outputs


# -- margins equal the core -----------------------------------------------------------------


def test_single_source_margins_equal_core(evaluator):
    monitor = _monitor(evaluator)
    names = _names(evaluator)
    joints = JointMotionEstimator(len(names), 25.0, 0.1, NS)
    platform = Differentiator(6, 25.0, NS)
    accel = None
    checked = 0
    for k in range(150):
        t = 10.0 + k * DT
        if k % 4 == 0:                            # odometry at a quarter of the joint rate
            twist = _twist(t)
            monitor.odometry(_odom(t, twist))
            odom_t, accel = t, platform.update(_ns(t), twist)
        q = _posture(evaluator, t)
        motion = joints.update(_ns(t), q)
        output = monitor.joint_state(_joints(t, names, q))
        if motion is None or accel is None:
            assert output is None
            continue
        assert output is not None, monitor.problem
        assert monitor.problem is None
        expected = evaluator.evaluate(q, motion[0], motion[1], twist, accel)
        _assert_same_result(output, expected)
        assert output.stamp == t
        assert output.joint_age == 0.0
        assert output.odom_age == t - odom_t
        assert output.level is monitor.alarm.level
        checked += 1
    assert checked == 150 - 4                     # warm-up: 3 joint and 2 odometry samples
    assert monitor.stats['joint_states'].accepted == 150
    assert monitor.stats['odom'].accepted == 38
    assert monitor.first_stamp == 10.0


def test_measured_velocities_are_used(evaluator):
    monitor = _monitor(evaluator)
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    dq = np.linspace(-0.5, 0.5, len(names))
    outputs = []
    for k in range(3):
        t = 1.0 + k * DT
        monitor.odometry(_odom(t))
        outputs.append(monitor.joint_state(_joints(t, names, q, dq)))
    assert outputs[0] is None                     # q̈ needs two velocity samples
    expected = evaluator.evaluate(q, dq, np.zeros(len(names)), TWIST, np.zeros(6))
    _assert_same_result(outputs[1], expected)
    _assert_same_result(outputs[2], expected)


def test_two_sources_each_with_one_arm_are_merged(evaluator):
    monitor = _monitor(evaluator)
    left, right = _arms(evaluator)
    n_left = len(left)
    estimators = {'left': JointMotionEstimator(6, 25.0, 0.1, NS),
                  'right': JointMotionEstimator(6, 25.0, 0.1, NS)}
    q = np.zeros(12)
    dq = np.full(12, np.nan)
    ddq = np.full(12, np.nan)
    warm = {'left': False, 'right': False}
    checked = 0
    for k in range(120):
        t = 5.0 + k * DT
        monitor.odometry(_odom(t))
        # Left at every tick, right at every other one and half a tick later.
        for source, names, part, t_sample in (
                ('left', left, slice(0, n_left), t),
                ('right', right, slice(n_left, 12), t + DT / 2)):
            if source == 'right' and k % 2:
                continue
            full = _posture(evaluator, t_sample)
            q_part = full[part][::-1]             # each message lists its joints backwards
            output = monitor.joint_state(_joints(t_sample, names[::-1], q_part), source)
            motion = estimators[source].update(_ns(t_sample), q_part[::-1])
            q[part] = full[part]
            if motion is not None:
                warm[source] = True
                dq[part], ddq[part] = motion
            if not all(warm.values()):
                assert output is None
                continue
            assert output is not None, monitor.problem
            expected = evaluator.evaluate(q, dq, ddq, TWIST, np.zeros(6))
            _assert_same_result(output, expected)
            checked += 1
    assert checked > 150
    assert monitor.stats['left'].accepted == 120
    assert monitor.stats['right'].accepted == 60
    np.testing.assert_array_equal(monitor.joint_positions, q)


@pytest.mark.parametrize('deferred', [False, True])
def test_per_arm_messages_with_one_stamp_on_one_topic_are_all_used(evaluator, deferred):
    # Two per-arm publishers on /joint_states stamping each cycle's messages alike: every
    # message is accepted (equal stamps across joint sets are in order), a repeat of one arm
    # at the same stamp is not, and the margins are those of the merged state.
    left, right = _arms(evaluator)
    monitor = StabilityMonitor(evaluator, MonitorSettings(
        odom_child_frame=evaluator.robot.config.base_frame, estimator='lowpass'),
        deferred=deferred)
    feed = monitor.record_joint_state if deferred else monitor.joint_state
    given = 0
    for k in range(60):
        t = 5.0 + k * DT
        monitor.odometry(_odom(t)._replace(stamp_ns=_ns(t)))
        full = _posture(evaluator, t)
        for names, part in ((left, slice(0, 6)), (right, slice(6, 12))):
            given += bool(feed(_joints(t, names, full[part])._replace(stamp_ns=_ns(t))))
    assert monitor.stats['joint_states'].accepted == 120
    assert not monitor.stats['joint_states'].rejected
    assert given >= 110
    feed(_joints(t, right, full[6:12])._replace(stamp_ns=_ns(t)))       # the same again
    assert monitor.stats['joint_states'].rejected == {'out_of_order': 1}


def test_joint_order_and_extra_known_joints_do_not_matter(tiago):
    names = _names(tiago)
    q = tiago.robot.posture(next(iter(tiago.robot.config.reference_postures)))
    extra = ('head_1_joint', 'wheel_left_joint', 'hand_left_thumb_joint')   # known, locked
    plain = _monitor(tiago, odom_child_frame='')
    shuffled = _monitor(tiago, odom_child_frame='')
    order = np.random.default_rng(0).permutation(len(names))
    for k in range(4):
        t = 2.0 + k * DT
        for monitor in (plain, shuffled):
            monitor.odometry(_odom(t))
        a = plain.joint_state(_joints(t, names, q))
        b = shuffled.joint_state(_joints(t, extra + tuple(names[i] for i in order),
                                         np.concatenate([[9.0, 9.0, 9.0], q[order]])))
    assert a is not None and b is not None
    _assert_same_result(b, a.result)
    assert shuffled.stats['joint_states'].rejected == {}


# -- missing, stale, rejected joints --------------------------------------------------------


def test_missing_joints_give_no_margin(evaluator):
    monitor = _monitor(evaluator)
    left, right = _arms(evaluator)
    for k in range(5):
        t = k * DT
        monitor.odometry(_odom(t))
        assert monitor.joint_state(_joints(t, left, np.zeros(6)), 'left') is None
    assert monitor.problem == f'missing joints: {list(right)}'
    assert monitor.last_output is None


def test_missing_joints_message_is_shortened(tiago):
    monitor = _monitor(tiago, odom_child_frame='')
    names = _names(tiago)
    left = [n for n in names if n.startswith('arm_left_')]
    missing = [n for n in names if n not in left]
    assert len(missing) > 6
    for k in range(4):
        monitor.odometry(_odom(k * DT))
        monitor.joint_state(_joints(k * DT, left, np.zeros(len(left))))
    assert monitor.problem == f'missing joints: {missing[:6]} …'


def test_stale_joints_boundary_and_recovery(evaluator):
    timeout = 64 * DT                             # 0.125 s, exact
    monitor = _monitor(evaluator, joint_timeout=timeout, max_gap=0.5)
    left, right = _arms(evaluator)
    q = evaluator.robot.posture('home')
    last_right = None
    outcome = {}
    for k in range(200):
        t = k * DT
        monitor.odometry(_odom(t))
        if k < 20 or k >= 150:                    # right arm silent for 130 ticks
            monitor.joint_state(_joints(t, right, q[6:]), 'right')
            last_right = t if k < 20 else last_right
        output = monitor.joint_state(_joints(t, left, q[:6]), 'left')
        outcome[k] = (output, monitor.problem)
    # Still fresh exactly at the timeout, stale one tick later.
    assert outcome[19 + 64][0] is not None
    assert outcome[19 + 65] == (None, f'stale joints: {list(right)}')
    assert all(outcome[k][0] is None for k in range(19 + 65, 150))
    # The right arm comes back within max_gap of the filters: margins at once.
    assert outcome[150][0] is not None
    assert outcome[150][0].joint_age == 0.0
    assert outcome[19 + 64][0].joint_age == timeout
    assert last_right == 19 * DT


def test_stale_source_restarts_its_filters_after_a_gap(evaluator):
    monitor = _monitor(evaluator)                 # max_gap 0.1 s
    left, right = _arms(evaluator)
    q = evaluator.robot.posture('home')
    results = []
    for k in list(range(10)) + list(range(200, 210)):
        t = k * DT
        monitor.odometry(_odom(t))
        if k < 10 or k >= 200:
            monitor.joint_state(_joints(t, right, q[6:]), 'right')
        results.append((k, monitor.joint_state(_joints(t, left, q[:6]), 'left'),
                        monitor.problem))
    by_k = {k: (out, problem) for k, out, problem in results}
    assert by_k[9][0] is not None
    # After the gap both arms warm up again (three samples each) before any margin.
    assert by_k[200] == (None, "joint filters of 'left' warming up")
    assert by_k[201][0] is None
    assert by_k[202][0] is not None


def test_unknown_joint_is_rejected_and_changes_nothing(evaluator):
    reference, monitor = _monitor(evaluator), _monitor(evaluator)
    names = _names(evaluator)
    reference_out = _stream(reference, evaluator, 1.0, 6)
    tested_out = _stream(monitor, evaluator, 1.0, 5)
    before = (monitor.problem, monitor.last_output, monitor.stats['joint_states'].accepted)
    t_bad = 1.0 + 4.5 * DT
    bad = _joints(t_bad, names + ('mystery_joint',), np.zeros(13))
    assert monitor.joint_state(bad) is None
    stats = monitor.stats['joint_states']
    assert stats.rejected == {'unknown_joint': 1}
    assert "['mystery_joint']" in stats.last_reason
    assert (monitor.problem, monitor.last_output, stats.accepted) == before
    # The stream goes on as if the bad sample never came.
    tested_out += _stream(monitor, evaluator, 1.0 + 5 * DT, 1)
    _assert_same_result(tested_out[-1], reference_out[-1].result)


def test_no_monitored_joint_is_rejected(tiago):
    monitor = _monitor(tiago)
    sample = _joints(0.0, ('head_1_joint', 'head_2_joint'), [0.1, 0.2])
    assert monitor.joint_state(sample) is None
    assert monitor.stats['joint_states'].rejected == {'no_monitored_joints': 1}
    assert monitor.stats['joint_states'].accepted == 0
    assert monitor.problem == 'no joint state received yet'


@pytest.mark.parametrize('offset', [0.0, -0.5 * DT, -100.0])
def test_out_of_order_joint_state_is_rejected(evaluator, offset):
    reference, monitor = _monitor(evaluator), _monitor(evaluator)
    names = _names(evaluator)
    reference_out = _stream(reference, evaluator, 1.0, 6)
    _stream(monitor, evaluator, 1.0, 5)
    last = 1.0 + 4 * DT
    assert monitor.joint_state(_joints(last + offset, names, np.zeros(12))) is None
    stats = monitor.stats['joint_states']
    assert stats.rejected == {'out_of_order': 1}
    assert 'not after' in stats.last_reason
    out = _stream(monitor, evaluator, 1.0 + 5 * DT, 1)[0]
    _assert_same_result(out, reference_out[-1].result)


def test_stamps_are_ordered_per_source(evaluator):
    monitor = _monitor(evaluator, joint_timeout=1.0)
    left, right = _arms(evaluator)
    q = evaluator.robot.posture('home')
    for k in range(4):
        monitor.odometry(_odom(1.0 + k * DT))
        monitor.joint_state(_joints(1.0 + k * DT, left, q[:6]), 'left')
        monitor.joint_state(_joints(0.5 + k * DT, right, q[6:]), 'right')   # older, own order
    assert monitor.stats['left'].rejected == {}
    assert monitor.stats['right'].rejected == {}
    assert monitor.last_output is not None


def test_unevaluable_state_gives_no_margin(evaluator):
    monitor = _monitor(evaluator)
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    huge = np.full(12, 1e200)                     # finite, but the dynamics overflow
    for k in range(3):
        monitor.odometry(_odom(k * DT))
        output = monitor.joint_state(_joints(k * DT, names, q, huge))
    assert output is None
    assert monitor.problem == 'no margin: non-finite state'
    assert monitor.alarm.level is AlarmLevel.OK


# -- odometry --------------------------------------------------------------------------------


def test_odometry_missing(evaluator):
    monitor = _monitor(evaluator)
    outputs = _stream(monitor, evaluator, 0.0, 5, with_odom=False)
    assert outputs == [None] * 5
    assert monitor.problem == 'no odometry received yet'


def test_odometry_warm_up(evaluator):
    monitor = _monitor(evaluator)
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    monitor.odometry(_odom(0.0))
    for k in range(4):
        assert monitor.joint_state(_joints(k * DT, names, q)) is None
    assert monitor.problem == 'odometry filter warming up'
    monitor.odometry(_odom(4 * DT))
    assert monitor.joint_state(_joints(4 * DT, names, q)) is not None


@pytest.mark.parametrize('lag_ticks, stale', [(128, False), (129, True), (-128, False),
                                              (-129, True)])
def test_odometry_stale_boundary(evaluator, lag_ticks, stale):
    monitor = _monitor(evaluator, odom_timeout=128 * DT, max_gap=1.0)   # 0.25 s, exact
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    t_joint = 10.0
    t_odom = t_joint - lag_ticks * DT
    monitor.odometry(_odom(t_odom - DT))
    monitor.odometry(_odom(t_odom))
    for k in (2, 1, 0):                           # the third sample ends the warm-up
        output = monitor.joint_state(_joints(t_joint - k * DT, names, q))
    if stale:
        assert output is None
        assert monitor.problem == (f'odometry stale: {lag_ticks * DT:.3f} s from the '
                                   'joint state (timeout 0.250 s)')
    else:
        assert output is not None, monitor.problem
        assert output.odom_age == lag_ticks * DT


def test_odometry_stops_while_joints_go_on(evaluator):
    monitor = _monitor(evaluator)                 # odom_timeout 0.2 s
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    outputs = []
    for k in range(200):
        t = k * 0.005
        if k < 50:
            monitor.odometry(_odom(t))
        outputs.append(monitor.joint_state(_joints(t, names, q)))
    assert outputs[49 + 40] is not None           # 0.200 s old: still accepted
    assert all(out is None for out in outputs[49 + 42:])
    assert monitor.problem.startswith('odometry stale: 0.75')


def test_odometry_wrong_child_frame_is_rejected(evaluator):
    monitor = _monitor(evaluator)
    for k in range(3):
        monitor.odometry(_odom(k * DT, child='odom'))
    stats = monitor.stats['odom']
    assert stats.rejected == {'wrong_frame': 3} and stats.accepted == 0
    assert stats.last_reason == ("Odometry child_frame_id 'odom' is not 'base_link' "
                                 "(odom_child_frame: '*' accepts any)")
    _stream(monitor, evaluator, 0.0, 4, with_odom=False)
    assert monitor.problem == 'no odometry received yet'


def test_any_child_frame_when_none_required(evaluator):
    monitor = _monitor(evaluator, odom_child_frame='')
    outputs = []
    names = _names(evaluator)
    for k in range(4):
        monitor.odometry(_odom(k * DT, child='whatever'))
        outputs.append(monitor.joint_state(_joints(k * DT, names, np.zeros(12))))
    assert outputs[-1] is not None
    assert monitor.stats['odom'].rejected == {}


def test_odometry_out_of_order_is_rejected(evaluator):
    monitor = _monitor(evaluator)
    monitor.odometry(_odom(1.0))
    monitor.odometry(_odom(1.0))
    monitor.odometry(_odom(0.5))
    assert monitor.stats['odom'].rejected == {'out_of_order': 2}
    assert monitor.stats['odom'].accepted == 1


def test_odometry_gap_restarts_its_filter(evaluator):
    monitor = _monitor(evaluator)                 # max_gap 0.1 s, odom_timeout 0.2 s
    names = _names(evaluator)
    q = evaluator.robot.posture('home')
    restart = 64                                  # odometry silent for 0.119 s
    for k in range(restart + 2):
        t = k * DT
        if k < 4 or k >= restart:
            twist = _twist(t) if k < 4 else 2.0 * TWIST   # a twist jump across the gap
            monitor.odometry(_odom(t, twist))
        output = monitor.joint_state(_joints(t, names, q))
        if k == 3:
            assert output is not None
        if k == restart:
            assert output is None
            assert monitor.problem == 'odometry filter warming up'
    # The acceleration is the fresh slope after the gap (zero), not a spike across it.
    expected = evaluator.evaluate(q, np.zeros(12), np.zeros(12), 2.0 * TWIST, np.zeros(6))
    _assert_same_result(output, expected)


def test_without_required_odometry_the_platform_is_at_rest(evaluator):
    monitor = _monitor(evaluator, require_odometry=False)
    names = _names(evaluator)
    q = evaluator.robot.posture('zero')
    outputs = [monitor.joint_state(_joints(k * DT, names, q)) for k in range(3)]
    assert outputs[:2] == [None, None]
    _assert_same_result(outputs[2], evaluator.evaluate(q))
    assert outputs[2].odom_age == 0.0
    # Odometry that does arrive is used, and its staleness then matters again.
    monitor.odometry(_odom(3 * DT))
    monitor.odometry(_odom(4 * DT))
    moving = monitor.joint_state(_joints(4 * DT, names, q))
    _assert_same_result(moving, evaluator.evaluate(q, np.zeros(12), np.zeros(12), TWIST,
                                                   np.zeros(6)))
    for k in range(1, 22):
        output = monitor.joint_state(_joints(4 * DT + k * 0.01, names, q))
    assert output is None
    assert monitor.problem.startswith('odometry stale: 0.210 s')


# -- warm-up, recovery, alarms ----------------------------------------------------------------


def test_warm_up_problem_names_the_source(evaluator):
    monitor = _monitor(evaluator)
    assert monitor.problem == 'no joint state received yet'
    monitor.odometry(_odom(0.0))
    monitor.odometry(_odom(DT))
    names = _names(evaluator)
    assert monitor.joint_state(_joints(0.0, names, np.zeros(12)), 'arm') is None
    assert monitor.problem == "joint filters of 'arm' warming up"
    assert monitor.joint_state(_joints(DT, names, np.zeros(12)), 'arm') is None
    assert monitor.problem == "joint filters of 'arm' warming up"
    assert monitor.joint_state(_joints(2 * DT, names, np.zeros(12)), 'arm') is not None
    assert monitor.problem is None


def _message(t, names, positions, velocities=()):
    sec = int(t // 1)
    stamp = SimpleNamespace(sec=sec, nanosec=int(round((t - sec) * 1e9)))
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp), name=list(names),
                           position=list(positions), velocity=list(velocities))


@pytest.mark.parametrize('positions, velocities, reason', [
    ([np.nan] + [0.0] * 11, (), 'non_finite'),
    ([0.0] * 12, [0.0] * 5 + [np.inf] + [0.0] * 6, 'non_finite'),
    ([0.0] * 11, (), 'length_mismatch'),
    ([0.0] * 12, [0.0] * 11, 'length_mismatch'),
])
def test_recovery_after_rejected_messages(evaluator, positions, velocities, reason):
    """Feed messages through ``conversions`` as the node does: bad ones change nothing."""
    reference, monitor = _monitor(evaluator), _monitor(evaluator)
    names = _names(evaluator)

    def feed(target, msg):
        try:
            return target.joint_state(joint_state_sample(msg))
        except InputRejected as error:
            target.reject('joint_states', error)
            return None

    for k in range(14):
        t = 3.0 + k * DT
        odom = SimpleNamespace(
            header=_message(t, (), ()).header, child_frame_id='base_link',
            twist=SimpleNamespace(twist=SimpleNamespace(
                linear=SimpleNamespace(x=0.4, y=-0.1, z=0.0),
                angular=SimpleNamespace(x=0.0, y=0.0, z=0.3))))
        for target in (reference, monitor):
            target.odometry(odometry_sample(odom))
        good = _message(t, names, _posture(evaluator, t))
        if 4 <= k < 8:                            # four bad messages; the reference: nothing
            assert feed(monitor, _message(t, names, positions, velocities)) is None
            continue
        expected, got = feed(reference, good), feed(monitor, good)
        if k < 2:                                 # warm-up
            assert expected is None and got is None
            continue
        # Margins right after the hole: the filters bridged it (< max_gap) as in the
        # reference, which never saw the bad messages.
        assert got is not None, monitor.problem
        _assert_same_result(got, expected.result)
    stats = monitor.stats['joint_states']
    assert stats.rejected == {reason: 4}
    assert stats.accepted == 10
    assert monitor.problem is None


def test_recovery_after_silence(evaluator):
    monitor = _monitor(evaluator)
    first = _stream(monitor, evaluator, 0.0, 5)
    assert first[-1] is not None
    later = _stream(monitor, evaluator, 10.0, 5)  # everything restarts after the gap
    assert later[:2] == [None, None]
    assert all(out is not None for out in later[2:])
    assert monitor.stats['joint_states'].accepted == 10
    assert monitor.stats['joint_states'].rejected == {}


def test_alarm_transitions_follow_the_margin(evaluator):
    q = evaluator.robot.posture('home')
    phi = float(evaluator.evaluate(q, np.zeros(12), np.zeros(12), TWIST, np.zeros(6)).margin)
    monitor = _monitor(evaluator, warn=phi + 0.1, critical=phi - 0.1, min_dwell=0.0)
    names = _names(evaluator)
    outputs = []
    for k in range(4):
        monitor.odometry(_odom(k * DT))
        outputs.append(monitor.joint_state(_joints(k * DT, names, q, np.zeros(12))))
    assert outputs[0] is None
    assert outputs[1].transition.previous is AlarmLevel.OK
    assert outputs[1].transition.level is AlarmLevel.WARN
    assert outputs[1].transition.time == DT
    assert outputs[1].transition.margin == pytest.approx(phi, abs=1e-12)
    assert outputs[2].transition is None and outputs[2].level is AlarmLevel.WARN
    monitor.alarm.configure(phi - 0.2, phi - 0.3, 0.02, 0.0)    # as the node does, live
    monitor.odometry(_odom(4 * DT))
    out = monitor.joint_state(_joints(4 * DT, names, q, np.zeros(12)))
    assert out.transition == AlarmTransition(4 * DT, AlarmLevel.WARN, AlarmLevel.OK,
                                             pytest.approx(phi, abs=1e-12))


# -- IMU ---------------------------------------------------------------------------------------


def _imu(t, acceleration, orientation=(0.0, 0.0, 0.0, 1.0), frame='base_link'):
    return ImuSample(t, frame, None if orientation is None else np.array(orientation),
                     np.array(acceleration, dtype=float))


@pytest.mark.parametrize('estimator', ['kalman', 'lowpass'])
def test_imu_samples_are_ignored_without_use_imu(evaluator, estimator):
    # A harness may feed every stream; without use_imu no IMU sample may reach a filter
    # (the Kalman platform filter once fused them, so "without IMU" measured it with one).
    names = _names(evaluator)
    fed, plain = (_monitor(evaluator, estimator=estimator) for _ in range(2))
    for k in range(300):
        t = 1.0 + k * DT
        for monitor in (fed, plain):
            monitor.odometry(_odom(t))
        fed.imu(_imu(t, (3.0, -2.0, 9.81)))                  # far from the odometry's motion
        outputs = [m.joint_state(_joints(t, names, _posture(evaluator, t))) for m in (fed, plain)]
        assert (outputs[0] is None) == (outputs[1] is None)
        if outputs[0] is not None:
            _assert_same_result(outputs[0], outputs[1].result)
    assert outputs[0] is not None


def _roll(theta):
    """Return (quaternion x, y, z, w, rotation matrix) of a roll ``theta`` about x."""
    c, s = np.cos(theta), np.sin(theta)
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return (np.sin(theta / 2), 0.0, 0.0, np.cos(theta / 2)), rotation


def _imu_run(evaluator, imu_samples, twist=np.zeros(6), count=4, **settings):
    monitor = _monitor(evaluator, use_imu=True, **settings)
    names = _names(evaluator)
    q = evaluator.robot.posture('zero')
    output = None
    for k in range(count):
        t = k * DT
        monitor.odometry(_odom(t, twist))
        if imu_samples is not None:
            monitor.imu(imu_samples(t))
        output = monitor.joint_state(_joints(t, names, q, np.zeros(12)))
    return monitor, output, q


def test_imu_level_at_rest_equals_no_imu(evaluator):
    g = np.linalg.norm(evaluator.default_gravity)
    _, output, q = _imu_run(evaluator, lambda t: _imu(t, (0.0, 0.0, g)))
    expected = evaluator.evaluate(q, np.zeros(12), np.zeros(12), np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(output.result.margins, expected.margins, rtol=0, atol=1e-12)


@pytest.mark.parametrize('theta', [0.1, -0.2])
def test_imu_orientation_gives_the_gravity_direction(evaluator, theta):
    g = np.linalg.norm(evaluator.default_gravity)
    quaternion, rotation = _roll(theta)
    gravity = rotation.T @ np.array([0.0, 0.0, -g])      # world gravity in base axes
    _, output, q = _imu_run(evaluator, lambda t: _imu(t, -gravity, quaternion))
    expected = evaluator.evaluate(q, np.zeros(12), np.zeros(12), np.zeros(6), np.zeros(6),
                                  gravity)
    level = evaluator.evaluate(q)
    np.testing.assert_allclose(output.result.margins, expected.margins, rtol=0, atol=1e-9)
    assert abs(float(output.result.margin) - float(level.margin)) > 0.01


def test_imu_off_the_base_origin_in_a_steady_turn(evaluator):
    """The IMU's centripetal acceleration is moved to the base origin through its lever."""
    g_vec = evaluator.default_gravity
    frame = evaluator.robot.model.frames[evaluator.robot.model.getFrameId('left_base_link')]
    r = np.array(frame.placement.translation)
    assert np.linalg.norm(r) > 1.0
    v, omega = TWIST[:3], TWIST[3:]
    a_origin = np.cross(omega, v)                           # constant twist in B
    a_imu = a_origin + np.cross(omega, np.cross(omega, r))
    _, output, q = _imu_run(evaluator, lambda t: _imu(t, a_imu - g_vec, frame='left_base_link'),
                            twist=TWIST)
    expected = evaluator.evaluate(q, np.zeros(12), np.zeros(12), TWIST, np.zeros(6))
    np.testing.assert_allclose(output.result.margins, expected.margins, rtol=0, atol=1e-9)


def test_imu_missing(evaluator):
    monitor, output, _ = _imu_run(evaluator, None)
    assert output is None and monitor.problem == 'no IMU sample received yet'


def test_imu_stale_boundary(evaluator):
    g = np.linalg.norm(evaluator.default_gravity)
    monitor = _monitor(evaluator, use_imu=True, imu_timeout=2 * DT)    # exact
    names = _names(evaluator)
    q = evaluator.robot.posture('zero')
    monitor.imu(_imu(0.0, (0.0, 0.0, g)))        # one IMU sample only
    outputs = []
    for k in range(4):
        monitor.odometry(_odom(k * DT, np.zeros(6)))
        outputs.append(monitor.joint_state(_joints(k * DT, names, q, np.zeros(12))))
    assert outputs[0] is None                    # warm-up
    assert outputs[1] is not None and outputs[2] is not None
    assert outputs[3] is None
    assert monitor.problem == (f'IMU stale: {3 * DT:.3f} s from the joint state '
                               f'(timeout {2 * DT:.3f} s)')


def test_imu_frame_must_be_on_the_platform(evaluator):
    g = np.linalg.norm(evaluator.default_gravity)
    monitor = _monitor(evaluator, use_imu=True)
    monitor.imu(_imu(0.0, (0.0, 0.0, g), frame='camera_link'))
    stats = monitor.stats['imu']
    assert stats.rejected == {'unknown_frame': 1}
    assert stats.last_reason == "Imu frame 'camera_link' is not in the robot model"
    monitor.imu(_imu(0.0, (0.0, 0.0, g), frame='left_tool0'))      # moves with the arm
    assert stats.rejected == {'unknown_frame': 2}
    assert 'not rigidly attached to the platform' in stats.last_reason
    monitor.imu(_imu(0.0, (0.0, 0.0, g)))
    monitor.imu(_imu(0.0, (0.0, 0.0, g)))
    assert stats.rejected == {'unknown_frame': 2, 'out_of_order': 1}
    assert stats.accepted == 1
    # A configured imu_frame overrides the message's frame_id.
    fixed = _monitor(evaluator, use_imu=True, imu_frame='base_link')
    fixed.imu(_imu(0.0, (0.0, 0.0, g), frame='camera_link'))
    assert fixed.stats['imu'].accepted == 1


def test_time_going_back_for_good_restarts_the_source(evaluator):
    """After TIME_RESET_SAMPLES consecutive old stamps the source starts afresh."""
    from tosm_monitor.monitor import TIME_RESET_SAMPLES
    monitor = _monitor(evaluator)
    names = evaluator.robot.joint_names
    q = evaluator.robot.posture('home')
    for k in range(10):
        monitor.odometry(_odom(100.0 + k * DT))
        assert (monitor.joint_state(_joints(100.0 + k * DT, names, q)) is None) == (k < 2)
    outputs = []
    for k in range(TIME_RESET_SAMPLES + 5):        # a simulation reset: time starts at 0 again
        monitor.odometry(_odom(k * DT))
        outputs.append(monitor.joint_state(_joints(k * DT, names, q)))
    stats = monitor.stats['joint_states']
    assert stats.rejected['out_of_order'] == TIME_RESET_SAMPLES - 1
    assert stats.time_resets == 1 and monitor.stats['odom'].time_resets == 1
    # Sample TIME_RESET_SAMPLES - 1 starts the new timeline; the filters need 3 samples again.
    assert all(out is None for out in outputs[:TIME_RESET_SAMPLES + 1])
    assert all(out is not None for out in outputs[TIME_RESET_SAMPLES + 1:])


def test_empty_child_frame_is_rejected_when_a_frame_is_required(evaluator):
    monitor = _monitor(evaluator)
    monitor.odometry(_odom(0.0, child=''))
    assert monitor.stats['odom'].rejected == {'wrong_frame': 1}


def _platform_ahead_run(evaluator, lead: float, use_imu: bool, deferred: bool = False):
    """
    Feed 2 s of joint states (512 Hz), odometry (50 Hz) and IMU (200 Hz) to a Kalman monitor.

    Each odometry and IMU sample is fed ``lead`` [s] before the joint state of its stamp:
    a node that fell behind and takes the queued messages of each input in turn.  Returns
    per joint state its output (or, deferred, the scored series).
    """
    names = _names(evaluator)
    monitor = StabilityMonitor(evaluator, MonitorSettings(
        odom_child_frame=evaluator.robot.config.base_frame, estimator='kalman',
        use_imu=use_imu), deferred=deferred)
    g = float(np.linalg.norm(evaluator.default_gravity))
    platform = [(k / 50.0, 'odom') for k in range(100)]
    platform += [(k / 200.0, 'imu') for k in range(400)] if use_imu else []
    platform.sort()
    outputs, fed = [], 0
    for k in range(int(2.0 / DT)):
        t = k * DT
        while fed < len(platform) and platform[fed][0] <= t + lead:
            stamp, kind = platform[fed]
            twist = _twist(stamp)
            if kind == 'odom':
                monitor.odometry(_odom(stamp, twist))
            else:
                rate = 2.0 * np.pi * 0.5 * TWIST[:3] * np.cos(2.0 * np.pi * stamp)   # v̇
                force = rate + np.cross(twist[3:], twist[:3]) + np.array([0.0, 0.0, g])
                monitor.imu(ImuSample(stamp, 'base_link', np.array([0.0, 0.0, 0.0, 1.0]),
                                      force, None, twist[3:].copy()))
            fed += 1
        sample = _joints(t, names, _posture(evaluator, t))._replace(stamp_ns=_ns(t))
        outputs.append(monitor.record_joint_state(sample) if deferred
                       else monitor.joint_state(sample))
    if deferred:
        return monitor.score_batch(monitor.resolve())
    return outputs


@pytest.mark.parametrize('use_imu', [False, True])
def test_platform_inputs_ahead_of_the_joint_states_give_the_margins_at_their_stamps(
        evaluator, use_imu):
    # Odometry and IMU 0.3 s ahead (beyond odom_timeout): each joint state is evaluated with
    # the platform filter as it was at its stamp, from the measurements up to it — the same
    # margins as in stamp order, none lost (the filter's latest state would be 0.3 s off).
    in_order = _platform_ahead_run(evaluator, 0.0, use_imu)
    ahead = _platform_ahead_run(evaluator, 0.3, use_imu)
    given = [k for k, out in enumerate(in_order) if out is not None]
    assert len(given) > 0.95 * len(in_order)
    assert [k for k, out in enumerate(ahead) if out is not None] == given
    for k in given:
        _assert_same_result(ahead[k], in_order[k].result)
        assert ahead[k].odom_age == pytest.approx(in_order[k].odom_age, abs=1e-12)
    # the replay (bag order with the platform's messages logged early) computes the same
    series = _platform_ahead_run(evaluator, 0.3, use_imu, deferred=True)
    np.testing.assert_allclose(series.result.margin, [in_order[k].result.margin for k in given],
                               rtol=0, atol=1e-10)
