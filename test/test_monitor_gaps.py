"""Gaps of the platform's inputs with the Kalman estimator: no stale or runaway estimate."""

import numpy as np
import pytest
from tosm_monitor.conversions import ImuSample, JointStateSample, OdometrySample
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.estimation.base_motion import SamplePeriod
from tosm_monitor.monitor import MonitorSettings, StabilityMonitor
from tosm_monitor.resources import robot_config_path

TWIST = np.array([0.4, -0.1, 0.0, 0.0, 0.0, 0.3])   # a steady turn [m/s, rad/s]
DT = 0.005                                           # joint states and IMU at 200 Hz [s]


@pytest.fixture(scope='module')
def evaluator():
    return StabilityEvaluator(RobotModel.load(robot_config_path('reference_dual_arm')))


class _Drive:
    """A Kalman monitor beside a robot in a steady turn: odometry 50 Hz, IMU and joints 200 Hz."""

    def __init__(self, evaluator, use_imu=True):
        self.base = evaluator.robot.config.base_frame
        self.monitor = StabilityMonitor(evaluator, MonitorSettings(
            odom_child_frame=self.base, use_imu=use_imu, estimator='kalman'))
        self.names = tuple(evaluator.robot.joint_names)
        self.q = evaluator.robot.posture('home')
        # the specific force of a point at the base origin in the turn: ω × v - g
        self.force = np.cross(TWIST[3:], TWIST[:3]) - evaluator.default_gravity

    def step(self, t, odom=True, imu=True, force=None):
        """Feed the inputs of stamp ``t`` [s]; return the joint state's output (or None)."""
        monitor = self.monitor
        if odom:
            monitor.odometry(OdometrySample(t, self.base, TWIST.copy()))
        if imu:
            monitor.imu(ImuSample(t, self.base, np.array([0.0, 0.0, 0.0, 1.0]),
                                  self.force if force is None else force, None, TWIST[3:].copy()))
        return monitor.joint_state(JointStateSample(t, self.names, self.q, None))


def test_a_gap_of_both_platform_inputs_restarts_the_filter_at_the_imus_return(evaluator):
    # Odometry and IMU silent for 130 s, the IMU back first: the filter predicted over the
    # gap and the IMU alone carried the velocity (without odometry's measurement of it): its
    # estimate grew to ~1e4 over five IMU samples before it overflowed (a second reader's
    # fuzzing).  Odometry's gap rule restarts the filter at the IMU's return instead.
    drive = _Drive(evaluator)
    for k in range(400):
        assert drive.step(1.0 + k * DT, odom=k % 4 == 0) is not None or k < 40
    platform = drive.monitor._platform
    back = 1.0 + 400 * DT + 130.0
    for k in range(24):
        output = drive.step(back + k * DT, odom=k >= 6 and k % 4 == 2)
        if platform.started:
            assert np.abs(platform.state_at(platform._ns)[0] - TWIST).max() < 0.05, k
        if k < 10:                                    # before odometry's second sample
            assert output is None, k
    assert output is not None                         # after its warm-up: margins
    np.testing.assert_allclose(platform.state_at(platform._ns)[0], TWIST, atol=1e-3)


def test_a_gap_does_not_stretch_the_odometry_timeout(evaluator):
    # The sample period scaled the odometry's timeout as its running mean: half a second
    # after a 130 s gap the timeout was 4.8 s, and a margin came from odometry 4.8 s old.
    drive = _Drive(evaluator, use_imu=False)
    for k in range(400):
        drive.step(1.0 + k * DT, odom=k % 4 == 0, imu=False)
    back = 1.0 + 400 * DT + 130.0
    last_odom = back + 96 * DT
    margins = [t for t in back + DT * np.arange(400)
               if drive.step(t, odom=t <= last_odom + 1e-9 and round((t - back) / DT) % 4 == 0,
                             imu=False) is not None]
    assert margins and margins[-1] - last_odom <= 0.2 + 1e-9        # odom_timeout
    assert drive.monitor.problem.startswith('odometry stale')


def test_the_imus_noise_is_not_measured_across_its_gap(evaluator):
    # Odometry goes on while the IMU is silent for 1 s; its specific force after the gap
    # differs from before by 1 m/s² (the robot accelerates): one second difference across
    # the gap read that step as noise, and the measured σ of the accelerometer tripled.
    drive = _Drive(evaluator)
    for k in range(400):
        drive.step(1.0 + k * DT, odom=k % 4 == 0)
    before = drive.monitor._platform.measured_noise()[0]
    stepped = drive.force + np.array([1.0, 0.0, 0.0])
    for k in range(400, 640):
        drive.step(1.0 + k * DT, odom=k % 4 == 0, imu=k >= 600, force=stepped)
    after = drive.monitor._platform.measured_noise()[0]
    assert after <= before * 1.5 + 1e-9, (before, after)


def test_the_sample_period_is_the_streams_rate_not_its_gaps():
    period = SamplePeriod()
    ns = 0
    for interval in [0.02] * 30 + [130.0] + [0.02] * 5:
        ns += round(interval * 1e9)
        period.update(ns)
    assert period.period == pytest.approx(0.02)            # one gap is not the rate
    for _ in range(SamplePeriod.WINDOW // 2 + 1):           # a slower rate: within 11 samples
        ns += 100_000_000
        period.update(ns)
    assert period.period == pytest.approx(0.1)


def _feed(monitor, base, names, q, events, epoch):
    """Feed (arrival [ns], kind, stamp [ns]) in order; return the outputs after 1 s."""
    outputs = []
    for _, kind, ns in sorted(events):
        stamp, t = ns * 1e-9, (ns - epoch) * 1e-9
        if kind == 'odom':
            monitor.odometry(OdometrySample(stamp, base, TWIST.copy(), ns))
        elif kind == 'imu':
            monitor.imu(ImuSample(stamp, base, np.array([0.0, 0.0, 0.0, 1.0]),
                                  np.array([0.0, 0.0, 9.81]), ns))
        else:
            output = monitor.joint_state(JointStateSample(stamp, names, q, None, ns))
            if t > 1.0:
                outputs.append((t, output, monitor.problem))
    return outputs


def test_late_odometry_stamps_do_not_restart_the_filter_every_cycle(evaluator):
    # 10 Hz odometry whose stamps lag 160 ms (its latency), IMU and joints current: at each
    # cycle some IMU sample came 0.25 s after the latest odometry stamp, its gap rule and
    # timeout; restarting the filter there (a second reader's finding) left no margin at all.
    epoch = 1_700_000_000 * 10 ** 9
    events = [(epoch + k * 100_000_000 + 160_000_000, 'odom', epoch + k * 100_000_000)
              for k in range(30)]
    events += [(epoch + k * 5_000_000 + 1, 'imu', epoch + k * 5_000_000 + 1) for k in range(600)]
    events += [(epoch + k * 2_000_000 + 2, 'js', epoch + k * 2_000_000 + 2) for k in range(1500)]
    drive = _Drive(evaluator)
    outputs = _feed(drive.monitor, drive.base, drive.names, drive.q, events, epoch)
    given = sum(output is not None for _, output, _ in outputs)
    assert given > 0.85 * len(outputs)              # stale odometry (> 0.25 s) only
    assert all(problem.startswith('odometry stale') for _, output, problem in outputs
               if output is None)


def test_an_imu_gap_among_its_first_intervals_does_not_stretch_its_timeout(evaluator):
    # Two IMU samples 5 ms apart, one 5 s later: the median of two intervals was 2.5 s and the
    # IMU fresh for 6.25 s (a second reader's finding); the rate rule waits for two intervals
    # and takes the shortest of the first ones.
    epoch = 1_700_000_000 * 10 ** 9
    events = [(epoch + k * 20_000_000, 'odom', epoch + k * 20_000_000) for k in range(400)]
    events += [(epoch + ms * 1_000_000, 'imu', epoch + ms * 1_000_000) for ms in (0, 5, 5000)]
    events += [(epoch + k * 2_000_000 + 1, 'js', epoch + k * 2_000_000 + 1) for k in range(4000)]
    drive = _Drive(evaluator)
    outputs = _feed(drive.monitor, drive.base, drive.names, drive.q, events, epoch)
    imu_times = [0.0, 0.005, 5.0]
    for t, output, _ in outputs:
        if output is not None:
            age = min(t - s for s in imu_times if s <= t + 1e-9)
            assert age <= 0.1 + 1e-9, t                  # imu_timeout
    assert any(output is not None for _, output, _ in outputs)   # just after the third
