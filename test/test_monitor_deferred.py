"""
Deferred monitoring (the replay tool) gives the online monitor's numbers on the same samples.

The online ``StabilityMonitor`` evaluates each joint sample as it comes; the deferred one
records states and computes them all at once (filters by prefix scan, batched core).  Random
streams with every irregularity the bookkeeping knows (two topics, a second joint set on one
topic, measured and estimated velocities, jitter, gaps, stamps out of order, time going back
for good, odometry stopping, the IMU) must give the same states, margins to rounding, alarm
levels and transitions, statistics and problems.
"""

import dataclasses
from typing import List, Tuple

import numpy as np
import pytest
from tosm_monitor import monitor as monitor_module
from tosm_monitor.conversions import ImuSample, JointStateSample, OdometrySample
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.monitor import (DeferredOverflow, MonitorSettings, PLATFORM_HISTORY,
                                  ScoredSeries, series_from_outputs, SMOOTHER_LOOKAHEAD,
                                  StabilityMonitor, TIME_RESET_SAMPLES)
from tosm_monitor.resources import robot_config_path

EPOCH_NS = 1_700_000_000 * 1_000_000_000     # epoch-scale stamps, as from a robot


@pytest.fixture(scope='module')
def evaluator():
    return StabilityEvaluator(RobotModel.load(robot_config_path('reference_dual_arm')))


def _stream(evaluator, seed: int, use_imu: bool = False) -> List[Tuple[str, object]]:
    """Return a random, irregular stream of (topic, sample)."""
    rng = np.random.default_rng(seed)
    names = tuple(evaluator.robot.joint_names)
    left, right = names[:6], names[6:]
    home = evaluator.robot.posture('home')
    base = evaluator.robot.config.base_frame
    stream = []
    ns = EPOCH_NS
    back_at = rng.integers(400, 700)
    for k in range(1200):
        ns += int(rng.choice([2_000_000, 1_900_000, 2_150_000]))
        if k in (300, 301) or rng.random() < 0.004:
            ns += int(rng.uniform(0.12, 0.3) * 1e9)                 # a gap over max_gap
        if k == back_at:
            ns -= 5 * 10**9                                         # time goes back for good
        t = ns * 1e-9
        q = home + 0.4 * np.sin(2 * np.pi * 0.7 * t + np.arange(12))
        dq = 0.4 * 2 * np.pi * 0.7 * np.cos(2 * np.pi * 0.7 * t + np.arange(12))
        if k % 5 == 0 and not 800 < k < 900:                        # odometry stops a while
            twist = np.array([0.5 * np.sin(t), 0.1, 0.0, 0.0, 0.0, 0.3 * np.cos(t)])
            stamp_ns = ns - int(rng.integers(0, 3)) * 1_000_000
            if rng.random() < 0.02:
                stamp_ns -= 50_000_000                              # out of order
            stream.append(('odom', OdometrySample(stamp_ns * 1e-9, base, twist, stamp_ns)))
        if use_imu and k % 2 == 0:
            roll = 0.05 * np.sin(t)
            orientation = np.array([np.sin(roll / 2), 0.0, 0.0, np.cos(roll / 2)])
            accel = np.array([0.2 * np.cos(t), 0.0, 9.81]) + rng.normal(0, 0.05, 3)
            stream.append(('imu', ImuSample(t, base, orientation, accel, ns)))
        stamp_ns = ns - (80_000_000 if rng.random() < 0.01 else 0)   # out of order
        measured = (k // 150) % 2 == 0
        if k % 3 == 0 and 100 < k < 250:      # the second arm also on the first topic
            stream.append(('left', JointStateSample(stamp_ns * 1e-9, right, q[6:],
                                                    dq[6:] if measured else None, stamp_ns)))
            stamp_ns += 100_000
        stream.append(('left', JointStateSample(stamp_ns * 1e-9, left[::-1], q[5::-1],
                                                dq[5::-1] if measured else None, stamp_ns)))
        if k % 2 == 0 or k > 1000:
            stream.append(('right', JointStateSample(stamp_ns * 1e-9, right, q[6:],
                                                     dq[6:] if not measured else None,
                                                     stamp_ns)))
    return stream


def _settings(evaluator, use_imu: bool, estimator: str = 'lowpass') -> MonitorSettings:
    return MonitorSettings(odom_child_frame=evaluator.robot.config.base_frame, warn=0.75,
                           critical=0.6, min_dwell=0.05, use_imu=use_imu, estimator=estimator)


def _feed(monitor: StabilityMonitor, stream, deferred: bool):
    problems, outputs = [], []
    for topic, sample in stream:
        if topic == 'odom':
            monitor.odometry(sample, topic)
        elif topic == 'imu':
            monitor.imu(sample, topic)
        else:
            rejections = monitor.rejection_count
            output = (monitor.record_joint_state if deferred else monitor.joint_state)(
                sample, topic)
            if not output:
                problems.append(monitor.problem if monitor.rejection_count == rejections
                                else 'rejected')
            elif not deferred:
                outputs.append(output)
    return problems, outputs


@pytest.mark.parametrize('estimator', ['lowpass', 'kalman'])
@pytest.mark.parametrize('seed, use_imu', [(1, False), (2, False), (3, True), (4, True)])
def test_deferred_equals_online(evaluator, seed, use_imu, estimator):
    stream = _stream(evaluator, seed, use_imu)
    settings = _settings(evaluator, use_imu, estimator)
    online = StabilityMonitor(evaluator, settings)
    online_problems, outputs = _feed(online, stream, deferred=False)
    expected = series_from_outputs(outputs, evaluator.robot.n_joints, evaluator.polygon.n_axes)
    deferred = StabilityMonitor(evaluator, settings, deferred=True)
    deferred_problems, _ = _feed(deferred, stream, deferred=True)
    batch = deferred.resolve()
    series = deferred.score_batch(batch)

    assert len(series) > 300
    assert deferred_problems == online_problems
    assert deferred.problem == online.problem
    assert len(set(online_problems)) >= 4                      # the stream is irregular
    assert {topic: stats.time_resets for topic, stats in online.stats.items()} == {
        topic: stats.time_resets for topic, stats in deferred.stats.items()}
    assert sum(s.time_resets for s in online.stats.values()) >= 1
    assert all(online.stats[t].rejected == deferred.stats[t].rejected for t in online.stats)
    assert sum(sum(s.rejected.values()) for s in online.stats.values()) >= 5
    assert series.stamp_ns == expected.stamp_ns
    np.testing.assert_array_equal(series.q, expected.q)         # copies of the positions
    np.testing.assert_allclose(series.result.margins, expected.result.margins, rtol=0,
                               atol=1e-11)
    np.testing.assert_allclose(series.result.tom, expected.result.tom, rtol=1e-11,
                               atol=1e-9)
    np.testing.assert_allclose(series.result.zmp, expected.result.zmp, rtol=0, atol=1e-11)
    if estimator == 'kalman':            # the predicted margin (R9p), in both modes
        assert series.horizon == expected.horizon == settings.prediction_horizon
        np.testing.assert_allclose(series.predicted.margins, expected.predicted.margins,
                                   rtol=0, atol=1e-10)
        # t_c divides by the margin's fall over the horizon: compared where it is meaningful
        # (< 60 s, a fall of more than ~1e-3 over 0.2 s); beyond, both are long or infinite.
        near = expected.time_to_critical < 60.0
        assert near.sum() > 20
        np.testing.assert_allclose(series.time_to_critical[near],
                                   expected.time_to_critical[near], rtol=1e-6)
        assert (series.time_to_critical[~near] > 30.0).all()
    else:
        assert series.predicted is None and expected.predicted is None
    # The critical axis by its value: a minimal axis of the online margins (ties go either way).
    chosen = np.take_along_axis(expected.result.margins, series.result.critical_axis[:, None], 1)
    np.testing.assert_allclose(chosen[:, 0], expected.result.margin, rtol=0, atol=1e-11)
    # Levels exactly: they are decided on margins that agree to 1e-11, none that close to a
    # threshold (checked).
    bounds = np.array([settings.warn, settings.critical, settings.warn + settings.hysteresis,
                       settings.critical + settings.hysteresis])
    assert np.nanmin(np.abs(expected.result.margin[:, None] - bounds)) > 1e-9
    np.testing.assert_array_equal(series.level, expected.level)
    assert len(series.transitions) >= 2
    assert [(t.time, t.previous, t.level) for t in series.transitions] == [
        (t.time, t.previous, t.level) for t in expected.transitions]
    np.testing.assert_array_equal(series.joint_age, expected.joint_age)
    np.testing.assert_array_equal(series.odom_age, expected.odom_age)


def test_two_joint_sets_on_one_topic_keep_their_filters(evaluator):
    stream = [(topic, sample) for topic, sample in _stream(evaluator, 5) if topic != 'right']
    for deferred in (False, True):
        monitor = StabilityMonitor(evaluator, _settings(evaluator, False), deferred)
        problems, _ = _feed(monitor, stream[:800], deferred)
        warming = [p for p in problems if 'warming up' in p]
        assert len(warming) < 20, deferred      # the set changes ~50 times


def test_overflow_is_left_to_the_online_monitor(evaluator):
    names = tuple(evaluator.robot.joint_names)
    base = evaluator.robot.config.base_frame
    deferred = StabilityMonitor(evaluator, _settings(evaluator, False), deferred=True)
    for k in range(6):
        t = 1.0 + 0.002 * k
        deferred.odometry(OdometrySample(t, base, np.zeros(6)))
        dq = np.full(12, 1e308 * (-1) ** k)                    # finite, differences are not
        deferred.record_joint_state(JointStateSample(t, names, np.zeros(12), dq))
    with np.errstate(over='ignore', invalid='ignore'), pytest.raises(DeferredOverflow):
        deferred.resolve()


def test_modes_are_not_mixed(evaluator):
    online = StabilityMonitor(evaluator, _settings(evaluator, False))
    sample = JointStateSample(0.0, tuple(evaluator.robot.joint_names), np.zeros(12), None)
    with pytest.raises(RuntimeError):
        online.record_joint_state(sample)
    with pytest.raises(RuntimeError):
        StabilityMonitor(evaluator, _settings(evaluator, False), deferred=True).prepare(sample)
    assert TIME_RESET_SAMPLES > 1


def test_a_last_state_that_is_not_finite_is_the_final_problem(evaluator):
    names = tuple(evaluator.robot.joint_names)
    base = evaluator.robot.config.base_frame
    monitors = (StabilityMonitor(evaluator, _settings(evaluator, False)),
                StabilityMonitor(evaluator, _settings(evaluator, False), deferred=True))
    for k in range(5):
        t = 1.0 + 0.002 * k
        velocity = np.full(12, 1e200 if k == 4 else 0.1)   # finite, the core's sums are not
        for monitor in monitors:
            monitor.odometry(OdometrySample(t, base, np.zeros(6)))
            sample = JointStateSample(t, names, np.zeros(12), velocity)
            if monitor.deferred:
                monitor.record_joint_state(sample)
            else:
                monitor.joint_state(sample)
    online, deferred = monitors
    batch = deferred.resolve()
    with np.errstate(over='ignore', invalid='ignore'):
        series = deferred.finish_batch(batch, evaluator.evaluate_batch(
            batch.q, batch.dq, batch.ddq, batch.twist, batch.accel, batch.gravity))
    assert len(series) == 3 == len(batch) - 1
    assert deferred.problem == online.problem == 'no margin: non-finite state'


# -- regressions found in review ---------------------------------------------------------------


def _both(evaluator, stream, **changes):
    """
    Run ``stream`` through both modes.

    Returns (online problems, online series, deferred problems, deferred series, online
    monitor, deferred monitor).
    """
    settings = _settings(evaluator, changes.pop('use_imu', False))
    for name, value in changes.items():
        setattr(settings, name, value)
    online = StabilityMonitor(evaluator, settings)
    online_problems, outputs = _feed(online, stream, deferred=False)
    deferred = StabilityMonitor(evaluator, settings, deferred=True)
    deferred_problems, _ = _feed(deferred, stream, deferred=True)
    batch = deferred.resolve()
    series = deferred.finish_batch(batch, evaluator.evaluate_batch(
        batch.q, batch.dq, batch.ddq, batch.twist, batch.accel, batch.gravity))
    return (online_problems, series_from_outputs(outputs, evaluator.robot.n_joints,
                                                 evaluator.polygon.n_axes),
            deferred_problems, series, online, deferred)


def _joints_at(evaluator, ns: int, names=None, topic: str = 'joint_states'):
    names = tuple(evaluator.robot.joint_names) if names is None else names
    index = [evaluator.robot.joint_names.index(name) for name in names]
    t = ns * 1e-9
    q = evaluator.robot.posture('home')[index] + 0.1 * np.sin(t)
    return topic, JointStateSample(t, names, q, np.full(len(names), 0.1 * np.cos(t)), ns)


def _odom_at(evaluator, ns: int, yaw_rate: float = 0.3):
    return 'odom', OdometrySample(ns * 1e-9, evaluator.robot.config.base_frame,
                                  np.array([0.3, 0.0, 0.0, 0.0, 0.0, yaw_rate]), ns)


def test_each_state_uses_the_position_of_its_own_imu_frame(evaluator):
    stream = []
    for k in range(60):
        ns = EPOCH_NS + k * 2_000_000
        stream.append(_odom_at(evaluator, ns, 1.5))
        frame = 'base_link' if k < 30 else 'contact_p1_link'
        stream.append(('imu', ImuSample(ns * 1e-9, frame, np.array([0.0, 0.0, 0.0, 1.0]),
                                        np.array([0.1, 0.0, 9.81]), ns)))
        stream.append(_joints_at(evaluator, ns))
    _, expected, _, series, _, _ = _both(evaluator, stream, use_imu=True)
    assert len(series) == len(expected) > 50
    np.testing.assert_allclose(series.result.margin, expected.result.margin, atol=1e-12)


def test_joint_values_stamped_ahead_are_stale(evaluator):
    """One arm's values stamped 1 s ahead are no more usable than values 1 s old."""
    left, right = (tuple(evaluator.robot.joint_names[:6]),
                   tuple(evaluator.robot.joint_names[6:]))
    stream = []
    for k in range(200):
        ns = EPOCH_NS + k * 2_000_000
        stream.append(_odom_at(evaluator, ns))
        stream.append(_joints_at(evaluator, ns, left, 'left'))
        if k < 20:
            stream.append(_joints_at(evaluator, ns + 10**9, right, 'right'))
    problems, expected, deferred_problems, series, _, _ = _both(evaluator, stream)
    assert len(series) == len(expected) == 0
    assert deferred_problems == problems
    assert problems[-1] == f'stale joints: {list(right)}'


@pytest.mark.parametrize('offset_s', [0, 3600, 86400])
def test_numbers_do_not_depend_on_the_first_stamp_seen(evaluator, offset_s):
    """The node starts at its first message, the replay at the bag's: same filter Δt."""
    stream = []
    for k in range(300):
        ns = EPOCH_NS + k * 2_000_000
        if k % 5 == 0:
            stream.append(_odom_at(evaluator, ns))
        stream.append(_joints_at(evaluator, ns))
    reference = _both(evaluator, stream)[3]
    early = [_odom_at(evaluator, EPOCH_NS - offset_s * 10**9 - 10**9)] + stream
    shifted = _both(evaluator, early)[3]
    np.testing.assert_allclose(shifted.result.margin, reference.result.margin, rtol=0,
                               atol=1e-12)


def test_an_interval_of_exactly_max_gap_is_not_a_gap(evaluator):
    stream = []
    for k in range(40):                           # everything at 10 Hz, max_gap 0.1 s
        ns = EPOCH_NS + k * 100_000_000
        stream += [_odom_at(evaluator, ns), _joints_at(evaluator, ns)]
    problems, expected, deferred_problems, series, _, _ = _both(evaluator, stream)
    assert len(series) == len(expected) == 39                # only the first warms up
    assert deferred_problems == problems


def test_a_restart_forgets_an_overflowed_run(evaluator):
    """Positions ±1e308 (velocity -inf, never used), a gap, then a clean run: no fallback."""
    names = tuple(evaluator.robot.joint_names)
    stream = []
    for k, value in enumerate([1e308, -1e308]):
        ns = EPOCH_NS + k * 2_000_000
        stream += [_odom_at(evaluator, ns),
                   ('joint_states', JointStateSample(ns * 1e-9, names, np.full(12, value),
                                                     None, ns))]
    for k in range(20):
        ns = EPOCH_NS + 10**9 + k * 2_000_000
        stream += [_odom_at(evaluator, ns),
                   ('joint_states', JointStateSample(ns * 1e-9, names, np.full(12, 0.1 * k),
                                                     None, ns))]
    with np.errstate(over='ignore', invalid='ignore'):
        problems, expected, deferred_problems, series, _, _ = _both(evaluator, stream)
    assert len(series) == len(expected) == 18
    np.testing.assert_allclose(series.result.margin, expected.result.margin, atol=1e-11)


def test_a_rejection_after_the_last_state_keeps_the_final_problem(evaluator):
    stream = []
    for k in range(5):
        ns = EPOCH_NS + k * 2_000_000
        topic, sample = _joints_at(evaluator, ns)
        if k == 4:
            sample = sample._replace(velocities=np.full(12, 1e200))
        stream += [_odom_at(evaluator, ns), (topic, sample)]
    stream.append(_joints_at(evaluator, EPOCH_NS))                  # out of order
    with np.errstate(over='ignore', invalid='ignore'):
        _, _, _, _, online, deferred = _both(evaluator, stream)
    assert deferred.problem == online.problem == 'no margin: non-finite state'


def test_absurd_imu_values_give_no_margin_in_both_modes(evaluator):
    """Finite IMU accelerations of 1e308: infinite moments are no margin, never an error."""
    stream = []
    for k in range(40):
        ns = EPOCH_NS + k * 2_000_000
        accel = np.array([1e308, 1e308, 9.81]) if k in (20, 21) else np.array([0.1, 0.0, 9.81])
        stream += [_odom_at(evaluator, ns),
                   ('imu', ImuSample(ns * 1e-9, evaluator.robot.config.base_frame,
                                     np.array([0.0, 0.0, 0.0, 1.0]), accel, ns)),
                   _joints_at(evaluator, ns)]
    with np.errstate(over='ignore', invalid='ignore'):
        problems, expected, deferred_problems, series, online, deferred = _both(
            evaluator, stream, use_imu=True)
    assert len(series) == len(expected) >= 20
    # Deferred, a state turns out non-finite only in the core's batch (the replay counts
    # those after it): its per-sample problems are the online ones without them.
    non_finite = 'no margin: non-finite state'
    assert problems.count(non_finite) >= 2
    assert deferred_problems == [p for p in problems if p != non_finite]
    assert online.problem == deferred.problem
    np.testing.assert_array_equal(series.stamp, expected.stamp)
    np.testing.assert_allclose(series.result.margin, expected.result.margin, rtol=1e-11,
                               atol=1e-11)


def test_velocities_that_contradict_the_positions_are_not_used(evaluator):
    """
    Kalman: joints that stand still while JointState.velocity says 0.3 rad/s (a driver's bug).

    The velocities are not used (counted, in both modes alike), and the estimate follows the
    positions: the margin stays the one at rest, no acceleration is made up.
    """
    names = tuple(evaluator.robot.joint_names)
    home = evaluator.robot.posture('home')
    base = evaluator.robot.config.base_frame
    settings = _settings(evaluator, False, 'kalman')
    rest = float(evaluator.evaluate(home).margin)
    counts = []
    for deferred in (False, True):
        monitor = StabilityMonitor(evaluator, settings, deferred)
        margins = []
        for k in range(300):
            ns = EPOCH_NS + k * 2_000_000
            if k % 5 == 0:
                monitor.odometry(OdometrySample(ns * 1e-9, base, np.zeros(6), ns))
            sample = JointStateSample(ns * 1e-9, names, home, np.full(12, 0.3), ns)
            if deferred:
                monitor.record_joint_state(sample)
            else:
                output = monitor.joint_state(sample)
                if output is not None:
                    margins.append(float(output.result.margin))
        if deferred:
            margins = monitor.score_batch(monitor.resolve()).result.margin.tolist()
        counts.append(monitor.velocities_unused)
        assert len(margins) > 250
        assert abs(margins[-1] - rest) < 1e-3 and min(margins[50:]) > rest - 0.05
    assert counts[0] == counts[1] > 250 * 12


@pytest.mark.parametrize('estimator', ['lowpass', 'kalman'])
def test_imu_samples_before_the_first_odometry(evaluator, estimator):
    """Recorders start topics in any order: IMU samples before any odometry (real bags do)."""
    stream = []
    for k in range(60):
        ns = EPOCH_NS + k * 2_000_000
        if k >= 3:
            stream.append(_odom_at(evaluator, ns))
        stream += [('imu', ImuSample(ns * 1e-9, evaluator.robot.config.base_frame,
                                     np.array([0.0, 0.0, 0.0, 1.0]),
                                     np.array([0.1, 0.0, 9.81]), ns)),
                   _joints_at(evaluator, ns)]
    problems, expected, deferred_problems, series, online, deferred = _both(
        evaluator, stream, use_imu=True, estimator=estimator)
    assert deferred_problems == problems
    assert len(series) == len(expected) > 40
    np.testing.assert_allclose(series.result.margin, expected.result.margin, rtol=1e-11,
                               atol=1e-11)


def _scored(monitor: StabilityMonitor, final: bool):
    return monitor.score_batch(monitor.resolve())


def _chunked(monitor: StabilityMonitor, stream, cuts: set, step=_scored) -> List:
    """
    Feed a deferred monitor, resolving and scoring after every message index in ``cuts``.

    ``step(monitor, final)`` gives each part (default: the scored states of ``resolve``).
    """
    parts = []
    for k, (topic, sample) in enumerate(stream):
        if topic == 'odom':
            monitor.odometry(sample, topic)
        elif topic == 'imu':
            monitor.imu(sample, topic)
        else:
            monitor.record_joint_state(sample, topic)
        if k in cuts:
            parts.append(step(monitor, False))
    parts.append(step(monitor, True))
    return parts


@pytest.mark.parametrize('estimator', ['lowpass', 'kalman'])
@pytest.mark.parametrize('seed, use_imu', [(1, False), (3, True), (4, True)])
def test_resolving_in_chunks_gives_the_states_of_one_call(evaluator, seed, use_imu, estimator):
    """The replay resolves every few thousand states (bounded memory): the cuts do not show."""
    stream = _stream(evaluator, seed, use_imu)
    settings = _settings(evaluator, use_imu, estimator)
    whole = StabilityMonitor(evaluator, settings, deferred=True)
    whole_problems, _ = _feed(whole, stream, deferred=True)
    expected = whole.score_batch(whole.resolve())
    rng = np.random.default_rng(seed)
    # Cuts everywhere: after single messages, in gaps, mid-run, between odometry samples.
    cuts = set(rng.choice(len(stream), 40, replace=False).tolist()) | set(range(200, 215))
    chunked = StabilityMonitor(evaluator, settings, deferred=True)
    parts = _chunked(chunked, stream, cuts)

    assert sum(len(p) == 0 for p in parts) >= 1 and sum(len(p) > 0 for p in parts) >= 20
    stamps = [ns for p in parts for ns in p.stamp_ns]
    assert stamps == expected.stamp_ns and len(stamps) > 300
    for name in ('margins', 'tom', 'zmp', 'contact_wrench'):
        np.testing.assert_allclose(np.concatenate([getattr(p.result, name) for p in parts]),
                                   getattr(expected.result, name), rtol=0, atol=1e-12 * (
                                       evaluator.tom_norm if name != 'margins' else 1.0))
    for name in ('q', 'dq', 'ddq', 'twist', 'accel'):
        np.testing.assert_allclose(np.concatenate([getattr(p.states, name) for p in parts]),
                                   getattr(expected.states, name), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.concatenate([p.level for p in parts]), expected.level)
    assert [(t.time, t.previous, t.level) for p in parts for t in p.transitions] == [
        (t.time, t.previous, t.level) for t in expected.transitions]
    if estimator == 'kalman':
        np.testing.assert_allclose(np.concatenate([p.predicted.margins for p in parts]),
                                   expected.predicted.margins, rtol=0, atol=1e-12)
    assert chunked.velocities_unused == whole.velocities_unused
    assert chunked.problem == whole.problem


def _long_stream(evaluator, seconds: float, seed: int = 5, loop: float = 0.0,
                 glitch: int = -1, apart: bool = True, shake: float = 0.02
                 ) -> List[Tuple[str, object]]:
    """
    Return a stream of ``seconds``: per-arm topics at 200 Hz, odometry at 50, IMU at 100 Hz.

    Each input has its own stamps (odometry 0.3 ms, the IMU 0.7 ms after the joints; not
    ``apart``: odometry and IMU stamped alike), and every stamp jitters by ±50 µs; the base
    drives, turns and rolls slightly; the joints swing; the left arm's velocities are
    measured, the right one's not; a 0.3 s gap (every filter restarts) at a third of the way.
    ``loop`` [s]: the stamps start again after so long (a looped simulation); ``glitch``: the
    left arm's message of that tick is stamped an hour ahead; ``shake`` [m/s²]: the
    accelerometer's noise (0.02; more: a vibrating mount).
    """
    rng = np.random.default_rng(seed)
    names = tuple(evaluator.robot.joint_names)
    home = evaluator.robot.posture('home')
    base = evaluator.robot.config.base_frame
    stream = []
    count = int(seconds * 200)

    def stamp(k: int, offset: int) -> int:
        ns = k * 5_000_000 + offset + int(rng.integers(-50_000, 50_000))
        if k >= count // 3:
            ns += 300_000_000
        return EPOCH_NS + (ns % round(loop * 1e9) if loop else ns)

    for k in range(count):
        ns = stamp(k, 0)
        t = ns * 1e-9 - EPOCH_NS * 1e-9
        if k % 4 == 0:
            at = odom_at = stamp(k, 300_000)
            twist = np.array([0.5 * np.sin(0.7 * t), 0.0, 0.0, 0.0, 0.0, 0.3 * np.cos(t)])
            stream.append(('odom', OdometrySample(at * 1e-9, base, twist, at)))
        if k % 2 == 0:
            at = stamp(k, 700_000) if apart or k % 4 else odom_at
            roll = 0.02 * np.sin(t)
            orientation = np.array([np.sin(roll / 2), 0.0, 0.0, np.cos(roll / 2)])
            accel = np.array([0.35 * np.cos(0.7 * t), 0.0, 9.81]) + rng.normal(0, shake, 3)
            stream.append(('imu', ImuSample(at * 1e-9, base, orientation, accel, at)))
        q = home + 0.3 * np.sin(2 * np.pi * 0.4 * t + np.arange(12))
        dq = 0.3 * 2 * np.pi * 0.4 * np.cos(2 * np.pi * 0.4 * t + np.arange(12))
        left = ns + 3600 * 10 ** 9 if k == glitch else ns
        stream.append(('left', JointStateSample(left * 1e-9, names[:6], q[:6], dq[:6], left)))
        stream.append(('right', JointStateSample(ns * 1e-9, names[6:], q[6:], None, ns)))
    return stream


def _resolved_in_chunks(evaluator, settings, stream, every: int, extra=()):
    """
    Feed a smoothing deferred monitor, resolving (not final) every so often.

    Every ``every`` joint states and after each message index in ``extra``; returns the
    monitor, the parts and the states and platform snapshots it held after each call.
    """
    monitor = StabilityMonitor(evaluator, settings, deferred=True)
    held, snapshots = [], []

    def resolved(monitor: StabilityMonitor, final: bool):
        batch = monitor.resolve(final)
        held.append(len(monitor._states))
        snapshots.append(monitor._platform_rows.size)
        return batch
    joints = np.cumsum([topic not in ('odom', 'imu') for topic, _ in stream])
    cuts = set(np.flatnonzero(np.diff(joints // every) > 0) + 1) | set(extra)
    return monitor, _chunked(monitor, stream, cuts, resolved), held, snapshots


def test_the_smoother_resolves_in_chunks_as_in_one_call(evaluator):
    """
    Bounded memory: each resolve but the final one holds back SMOOTHER_LOOKAHEAD of states.

    The states given early, whose backward pass started at their call's newest sample, equal
    those of one call after the whole recording (which saw every later sample) to 1e-9, a
    cut just after a stamp glitched an hour ahead included; the states and platform
    snapshots held stay within the lookahead and a chunk.
    """
    glitch = int(1.3 * SMOOTHER_LOOKAHEAD * 200)
    stream = _long_stream(evaluator, 2.4 * SMOOTHER_LOOKAHEAD, glitch=glitch)
    after_glitch = next(k for k, (topic, sample) in enumerate(stream)
                        if topic == 'left' and sample.stamp_ns > EPOCH_NS + 1800 * 10 ** 9)
    settings = dataclasses.replace(_settings(evaluator, True, 'kalman'), smoother=True)
    whole = StabilityMonitor(evaluator, settings, deferred=True)
    _feed(whole, stream, deferred=True)
    expected = whole.resolve()
    chunked, parts, held, snapshots = _resolved_in_chunks(
        evaluator, settings, stream, 1000, range(after_glitch, after_glitch + 30, 3))
    assert len(expected) > 18_000 and sum(len(p) > 0 for p in parts) >= 8
    assert max(held) <= (SMOOTHER_LOOKAHEAD + 0.01) * 400         # two topics at 200 Hz
    assert max(snapshots) <= (SMOOTHER_LOOKAHEAD + 2.6) * 150 + PLATFORM_HISTORY
    assert chunked.samples_resolved == chunked.samples_recorded == whole.samples_recorded
    assert [ns for p in parts for ns in p.stamp_ns] == expected.stamp_ns
    assert np.abs(expected.gravity[:, 1]).max() > 0.1       # the IMU's (rolling), smoothed too
    for name in ('q', 'dq', 'ddq', 'dddq', 'twist', 'accel', 'jerk', 'gravity', 'odom_age'):
        np.testing.assert_allclose(np.concatenate([getattr(p, name) for p in parts if len(p)]),
                                   getattr(expected, name), rtol=0, atol=1e-9, err_msg=name)
    # Half the lookahead shows (the platform's gains contract ~4.5× per second): the test can
    # tell.
    monitor_module.SMOOTHER_LOOKAHEAD, saved = saved_lookahead = (
        SMOOTHER_LOOKAHEAD / 2, SMOOTHER_LOOKAHEAD)
    try:
        _, short, _, _ = _resolved_in_chunks(evaluator, settings, stream, 1000)
    finally:
        monitor_module.SMOOTHER_LOOKAHEAD = saved_lookahead[1]
    assert np.abs(np.concatenate([p.accel for p in short if len(p)])
                  - expected.accel).max() > 1e-8


def test_a_vibrating_imu_stamped_alike_with_odometry_is_smoothed_as_well(evaluator):
    """
    A sample at the latest one's time is applied there, unpredicted: its prior is the state.

    Odometry and IMU stamped alike (common: one clock, one driver) gave the smoother a prior
    of the sample before, and RTS gains ~100 at every such pair; the smoothed acceleration
    must stay as close to the truth (0.35 cos 0.7t m/s² forward) as the filter's.
    """
    stream = _long_stream(evaluator, 8.0, apart=False, shake=0.5)
    settings = _settings(evaluator, True, 'kalman')
    errors = {}
    for smoother in (False, True):
        monitor = StabilityMonitor(evaluator, dataclasses.replace(settings, smoother=smoother),
                                   deferred=True)
        _feed(monitor, stream, deferred=True)
        batch = monitor.resolve()
        t = batch.stamp - EPOCH_NS * 1e-9
        late = (t > 1.0) & ((t < 2.6) | (t > 3.6))         # warmed up, away from the gap
        errors[smoother] = np.abs(batch.accel[late, 0] - 0.35 * np.cos(0.7 * t[late])).max()
    assert errors[True] <= errors[False] < 0.4, errors


def test_an_overflowing_platform_filter_restarts_in_deferred_mode(evaluator):
    """Finite odometry whose differences overflow restarts the filter; nothing raises."""
    for smoother in (False, True):
        settings = dataclasses.replace(_settings(evaluator, False, 'kalman'), smoother=smoother)
        monitor = StabilityMonitor(evaluator, settings, deferred=True)
        base = evaluator.robot.config.base_frame
        with np.errstate(over='ignore', invalid='ignore'):
            for k in range(3):
                ns = EPOCH_NS + k * 20_000_000
                monitor.odometry(OdometrySample(ns * 1e-9, base, np.full(6, 1e308 * (-1) ** k),
                                                ns))
        assert not monitor._platform.ready


def test_the_smoother_holds_a_bounded_window_when_the_stamps_loop(evaluator):
    """Stamps that start again every 8 s (a looped simulation) still let the states go."""
    stream = _long_stream(evaluator, 2.5 * SMOOTHER_LOOKAHEAD, loop=8.0)
    settings = dataclasses.replace(_settings(evaluator, True, 'kalman'), smoother=True)
    monitor, parts, held, snapshots = _resolved_in_chunks(evaluator, settings, stream, 1000)
    assert sum(len(p) for p in parts[:-1]) > 0.3 * sum(len(p) for p in parts) > 3000
    assert max(held) <= (SMOOTHER_LOOKAHEAD + 0.01) * 400
    assert max(snapshots) <= (SMOOTHER_LOOKAHEAD + 2.6) * 150 + PLATFORM_HISTORY


@pytest.mark.parametrize('deferred', [False, True])
def test_a_sample_beyond_the_limits_changes_no_filter(evaluator, deferred):
    """
    A rejected sample makes no filter and moves none up: a topic's running filters stay.

    Eight joint sets run on one topic (FILTERS_PER_TOPIC); samples of a ninth set, each beyond
    its limits, must not evict the least recently used of them (it would restart, warming
    up, where the node's model says it runs on).
    """
    names = tuple(evaluator.robot.joint_names)
    sets = [names[k:k + 4] for k in range(8)]            # eight overlapping joint sets
    assert len(sets) == StabilityMonitor.FILTERS_PER_TOPIC
    monitor = StabilityMonitor(evaluator, _settings(evaluator, False), deferred)
    ns = EPOCH_NS
    for k in range(40):
        ns += 2_000_000
        for joint_set in sets:
            monitor.odometry(_odom_at(evaluator, ns)[1])
            _, sample = _joints_at(evaluator, ns, joint_set)
            (monitor.record_joint_state if deferred else monitor.joint_state)(sample)
            ns += 1000
    filters = list(monitor._topics['joint_states'].filters.values())
    beyond = JointStateSample(ns * 1e-9, names[8:12], np.full(4, 100.0), np.zeros(4), ns)
    rejected = monitor.rejection_count
    (monitor.record_joint_state if deferred else monitor.joint_state)(beyond)
    assert monitor.rejection_count == rejected + 1
    assert monitor.last_rejection_reason == 'limit_exceeded'
    assert list(monitor._topics['joint_states'].filters.values()) == filters


def _one_topic_stream(evaluator, seed: int, use_imu: bool) -> List[Tuple[str, object]]:
    """
    Return 4 s of one topic of every joint at 500 Hz (jittered), odometry at 50 Hz, IMU at 100.

    With what a run recorded at once must refuse: a gap over ``max_gap``, a sample out of
    order, one beyond its limits, odometry and the IMU that stop (stale), odometry stamped
    ahead of the next joint states, velocities that come and go, the joints' order changing,
    time going back for good (the filters warm up again).
    """
    rng = np.random.default_rng(seed)
    names = tuple(evaluator.robot.joint_names)
    home = evaluator.robot.posture('home')
    base = evaluator.robot.config.base_frame
    stream = []
    ns = EPOCH_NS
    for k in range(2000):
        ns += 2_000_000
        if k == 400:
            ns += 300_000_000                                       # a gap over max_gap
        if k == 1700:
            ns -= 3 * 10**9                                         # time goes back for good
        stamp_ns = ns + int(rng.integers(-100_000, 100_000))
        t = (stamp_ns - EPOCH_NS) * 1e-9
        if k % 10 == 3 and not 1000 < k < 1200:                     # odometry stops a while
            twist = np.array([0.5 * np.sin(t), 0.0, 0.0, 0.0, 0.0, 0.3 * np.cos(t)])
            at = stamp_ns + int(rng.integers(-400_000, 600_000))     # at times ahead
            stream.append(('odom', OdometrySample(at * 1e-9, base, twist, at)))
        if use_imu and k % 5 == 1 and not 1500 < k < 1650:        # the IMU stops a while
            roll = 0.03 * np.sin(t)
            orientation = np.array([np.sin(roll / 2), 0.0, 0.0, np.cos(roll / 2)])
            accel = np.array([0.3 * np.cos(t), 0.0, 9.81]) + rng.normal(0, 0.02, 3)
            stream.append(('imu', ImuSample(t + EPOCH_NS * 1e-9, base, orientation, accel,
                                            stamp_ns - 200_000)))
        q = home + 0.4 * np.sin(2 * np.pi * 0.7 * t + np.arange(12))
        dq = 0.4 * 2 * np.pi * 0.7 * np.cos(2 * np.pi * 0.7 * t + np.arange(12))
        if k == 777:
            q[3] = 100.0                                            # beyond its limits
        if k == 555:
            stamp_ns -= 30_000_000                                  # out of order
        order = slice(None, None, -1) if 600 <= k < 700 else slice(None)
        velocities = None if 1300 <= k < 1450 else dq[order]
        stream.append(('joint_states', JointStateSample(stamp_ns * 1e-9, names[order],
                                                        q[order], velocities, stamp_ns)))
    return stream


@pytest.mark.parametrize('estimator', ['lowpass', 'kalman', 'smoother'])
@pytest.mark.parametrize('seed, use_imu, warmup, span', [
    (11, False, 0.0, False), (12, True, 0.03, False), (13, False, 0.0, True),
    (14, True, 0.03, True)])
def test_a_run_recorded_at_once_equals_one_by_one(evaluator, seed, use_imu, warmup, span,
                                                  estimator, monkeypatch):
    """
    ``record_joint_run`` (the replay's runs of joint states) is ``record_joint_state``.

    Runs of every length, cut at random; a run it cannot take whole changes nothing and is
    fed sample by sample.  ``span``: runs go on across the platform's messages, fed as they
    come, each sample's platform part taken before them (``platform_parts``; Kalman only),
    as the replay does.  'smoother': the Kalman estimator's RTS smoother, resolved in parts
    at the same points of the stream.  The states, numbers, statistics and problems are those
    of feeding every sample alone; the runs taken whole and the ones refused are both many.
    """
    stream = _one_topic_stream(evaluator, seed, use_imu)
    smoother = estimator == 'smoother'
    estimator = 'kalman' if smoother else estimator
    settings = dataclasses.replace(_settings(evaluator, use_imu, estimator),
                                   kalman_warmup=warmup, smoother=smoother)
    single = StabilityMonitor(evaluator, settings, deferred=True)
    # the smoother is resolved in parts, at the same points of the stream for both, each
    # holding back the states of the latest 0.5 s of samples (20 s: none of this stream's)
    cuts = set(range(400, len(stream), 400)) if smoother else set()
    monkeypatch.setattr(monitor_module, 'SMOOTHER_LOOKAHEAD', 0.5)
    single_problems, expected = [], []
    for begin in [0] + sorted(cuts):
        end = min([c for c in cuts if c > begin] + [len(stream)])
        single_problems += _feed(single, stream[begin:end], deferred=True)[0]
        expected.append(single.score_batch(single.resolve(final=end == len(stream))))
    expected_lengths = [len(part) for part in expected]
    expected = _joined(expected)

    rng = np.random.default_rng(seed)
    runs = StabilityMonitor(evaluator, settings, deferred=True)
    problems, taken, refused, pending, parts = [], 0, 0, [], []
    spans = span and runs.platform_parts([]) is not None
    assert spans == (span and estimator == 'kalman')

    def flush():
        nonlocal taken, refused
        mixed = parts if parts else None
        if mixed:
            parts.extend(runs.platform_parts(pending[len(parts):]))
        if len(pending) > 1 and runs.record_joint_run(pending, 'joint_states', mixed):
            taken += 1
        else:
            refused += len(pending) > 1
            for k, sample in enumerate(pending):
                rejections = runs.rejection_count
                if not runs.record_joint_state(sample, 'joint_states',
                                               None if mixed is None else mixed[k]):
                    problems.append(runs.problem if runs.rejection_count == rejections
                                    else 'rejected')
        pending.clear()
        parts.clear()

    series = []
    for k, (topic, sample) in enumerate(stream):
        if k in cuts:
            flush()
            series.append(runs.score_batch(runs.resolve(final=False)))
        if topic != 'joint_states':
            if spans and pending:
                parts.extend(runs.platform_parts(pending[len(parts):]))
            else:
                flush()
            _feed(runs, [(topic, sample)], True)
            continue
        pending.append(sample)
        if rng.random() < (0.03 if spans else 0.15):
            flush()
    flush()
    assert not runs.record_joint_run([], 'joint_states')           # nothing to take
    series.append(runs.score_batch(runs.resolve()))
    assert [len(part) for part in series] == expected_lengths      # each part's states
    series = _joined(series)

    assert problems == single_problems and runs.problem == single.problem
    assert len(set(problems)) >= 4                            # the stream is irregular
    assert runs.stats['joint_states'] == single.stats['joint_states']
    if estimator == 'kalman':
        assert taken > (30 if spans else 100) and refused > (5 if spans else 20), (taken, refused)
    else:
        assert taken == 0                 # the low-pass filters record sample by sample
    assert len(series['stamp_ns']) > 1400 and series['stamp_ns'] == expected['stamp_ns']
    if smoother:            # parts given before the end, each of states of runs taken whole
        assert sum(length > 100 for length in expected_lengths[:-1]) >= 4, expected_lengths
    for name in ('q', 'dq', 'ddq', 'twist', 'accel', 'margins'):
        np.testing.assert_allclose(series[name], expected[name], rtol=1e-12, atol=1e-12)
    for name in ('level', 'joint_age', 'odom_age'):
        np.testing.assert_array_equal(series[name], expected[name])


def _joined(parts: List[ScoredSeries]) -> dict:
    """Return the stamps, states, margins, levels and ages of scored parts, one after another."""
    joined = {'stamp_ns': [ns for part in parts for ns in part.stamp_ns]}
    for name in ('q', 'dq', 'ddq', 'twist', 'accel'):
        joined[name] = np.concatenate([getattr(part.states, name) for part in parts])
    joined['margins'] = np.concatenate([part.result.margins for part in parts])
    for name in ('level', 'joint_age', 'odom_age'):
        joined[name] = np.concatenate([getattr(part, name) for part in parts])
    return joined
