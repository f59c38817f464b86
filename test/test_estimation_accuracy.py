"""
The instrument that measures the state estimator against MuJoCo, checked itself.

``accuracy_scenarios`` simulates each robot in MuJoCo (arms fast, base driving/turning/
braking, braking until a wheel lifts, an 8° slope) and takes the truth from the contact
forces; ``sensor_models`` turns a run into JointState / Odometry / Imu streams; ``score``
feeds them to the monitor and compares.  These tests check the instrument, not the
estimator:

* the truth and the frames are consistent: the core fed MuJoCo's exact q, q̇, q̈, twist,
  acceleration and gravity matches Σ N_k d_ik within 1e-3 of TOM_norm at every step, and so
  it does when the platform acceleration and the gravity come from MuJoCo's own IMU sensors
  (specific force moved to the base origin with the lever-arm terms, orientation relative
  to the gravity-aligned frame); the IMU site is where the monitor's model has the frame;
* the scenarios do what they say (fast arms, driving, turning, braking, an 8° incline seen
  by the IMU, a wheel that really lifts);
* the sensor models have the stated statistics (quantisation, noise σ, bias, jitter, rates);
* the metrics are right on an oracle "estimator" (the truth itself, delayed or not);
* today's estimator, on the noise-free arm scenario, stays within a loose bound (a record
  of the baseline, not a target).

The targets of the new estimator are not asserted here: ``test_estimator_accuracy.py``
holds the default estimator to loose bounds of them with ``accuracy_scenarios.score`` (see
``bench/accuracy.py`` for the whole table).
"""

from dataclasses import replace
import math
from types import SimpleNamespace

import accuracy_scenarios as scenarios
from accuracy_scenarios import (check_targets, estimator_field, FLAT_TILT, LIFT_HEIGHT,
                                load_robot, metrics, monitor_settings, MonitorRun, ROBOTS,
                                SCENARIOS, score, SLOPE_DEG, STOP_AFTER_LIFT, truth_run)
import mujoco
from mujoco_sim import MujocoTwin, Samples
import numpy as np
import pytest
from sensor_models import make_streams, quaternion_to_matrix, REVOLUTE_BITS, sensor_model

from tosm_monitor.alarms import AlarmLevel, AlarmMonitor
from tosm_monitor.monitor import StabilityMonitor

EXACT_TOLERANCE = 1e-3      # core on MuJoCo's exact state vs Σ N·d [× TOM_norm]
RUNS = [(robot, scenario) for robot in ROBOTS for scenario in SCENARIOS]


def compared_rows(run):
    """Return which rows are in the truth's comparison window (before zero, lift, tilt)."""
    return run.recording.time < run.valid_until


def imu_base_motion(run):
    """
    Return (linear platform acceleration, gravity) in the base frame from the IMU sensors.

    g_B = R_BI R_GI^T (0, 0, -|g|) from the orientation relative to the gravity-aligned frame
    G; the IMU point's acceleration a_I = R_BI f_I + g_B; the base origin's a_O = a_I -
    α × r - ω × (ω × r) (ω, α exact); Pinocchio's linear acceleration a_O - ω × v.
    """
    rec = run.recording
    in_gravity_frame = run.gravity_frame.T @ quaternion_to_matrix(rec.imu_quat)
    g = np.linalg.norm(run.gravity_world)
    gravity = np.einsum('ij,nkj,k->ni', run.imu_rotation, in_gravity_frame,
                        np.array([0.0, 0.0, -g]))
    point = rec.imu_accel @ run.imu_rotation.T + gravity
    r = run.imu_position
    v, omega, alpha = rec.twist[:, :3], rec.twist[:, 3:], rec.accel[:, 3:]
    origin = point - np.cross(alpha, r) - np.cross(omega, np.cross(omega, r))
    return origin - np.cross(omega, v), gravity


def test_recording_converts_as_sample_does():
    """``MujocoTwin.record``'s vectorised conversion equals ``MujocoTwin.sample``."""
    robot, _ = load_robot('tiago_dual')
    twin = MujocoTwin(robot, moving_ground=True, imu_frame='base_imu_link',
                      solimp=scenarios.CONTACT_SOLIMP)
    q0 = robot.posture('home')
    twin.reset(q0)
    plate = scenarios.unicycle_ground(scenarios.Profile(0.0).pulse(0.0, 0.2, 0.05, 2.0),
                                      scenarios.Profile(0.0).move(0.0, 0.2, 0.3), 0.2,
                                      twin.model.opt.timestep)
    joints = scenarios.Gridded.of(scenarios.Profile(q0).move(0.0, 0.2, 0.3), 0.2,
                                  twin.model.opt.timestep)
    twin.record(joints, 0.1, settle=0.2, ground=plate)
    mujoco.mj_forward(twin.model, twin.data)
    row = twin.sample_recorded()
    for name, value in zip(Samples.__dataclass_fields__, twin.sample()):
        assert np.allclose(getattr(row, name)[0], value, rtol=0.0, atol=1e-12), name
    assert np.any(row.normal_forces > 0.0) and np.any(row.twist != 0.0)


@pytest.mark.parametrize('robot,scenario', RUNS)
def test_truth_is_consistent_with_the_core_and_the_imu(robot, scenario):
    """Exact MuJoCo states, and the IMU's view of them, give MuJoCo's own TOM_i."""
    run = truth_run(robot, scenario)
    rec = run.recording
    rows = compared_rows(run)
    robot_model, evaluator = load_robot(robot)
    # The IMU site is the monitor's frame of that name.
    frame = robot_model.model.frames[robot_model.model.getFrameId(run.imu_frame)]
    assert frame.parentJoint == 1, 'the IMU frame must hang on the platform'
    assert np.abs(np.array(frame.placement.rotation) - run.imu_rotation).max() < 1e-9
    assert np.abs(np.array(frame.placement.translation) - run.imu_position).max() < 1e-9
    assert np.linalg.norm(run.imu_position) > 0.2, 'a lever arm, so that its terms matter'

    exact = evaluator.evaluate_batch(rec.q[rows], rec.dq[rows], rec.ddq[rows],
                                     rec.twist[rows], rec.accel[rows], rec.gravity[rows])
    error = np.abs(exact.tom - run.tom[rows]).max(axis=1) / run.tom_norm
    accel, gravity = imu_base_motion(run)
    assert np.abs(accel - rec.accel[:, :3]).max() < 1e-6          # [m/s²]
    assert np.abs(gravity - rec.gravity).max() < 1e-9
    gyro = rec.imu_gyro @ run.imu_rotation.T
    assert np.abs(gyro - rec.twist[:, 3:]).max() < 1e-9
    through_imu = evaluator.evaluate_batch(
        rec.q[rows], rec.dq[rows], rec.ddq[rows], rec.twist[rows],
        np.column_stack([accel, rec.accel[:, 3:]])[rows], gravity[rows])
    imu_error = np.abs(through_imu.tom - run.tom[rows]).max(axis=1) / run.tom_norm
    # No contact chatter (a contact dropping out for single steps): the truth is smooth
    # from step to step (second differences), as a physical one is.
    tom = run.tom[rows] / run.tom_norm
    chatter = np.abs(tom[1:-1] - 0.5 * (tom[:-2] + tom[2:])).max(axis=1)
    print(f'\n{robot} {scenario}: {rows.sum()} steps, |TOM_core - ΣN·d| <= {error.max():.1e} '
          f'TOM_norm (via the IMU {imu_error.max():.1e}); step-to-step chatter p99 '
          f'{np.percentile(chatter, 99):.1e}, max {chatter.max():.1e}; truth φ in '
          f'[{run.margin[rows].min():+.3f}, {run.margin[rows].max():+.3f}]; '
          f'tilt <= {rec.tilt[rows].max():.1e} rad')
    assert error.max() <= EXACT_TOLERANCE
    assert imu_error.max() <= EXACT_TOLERANCE
    assert np.percentile(chatter, 99) <= 1e-4
    assert chatter.max() <= 0.01
    assert rec.tilt[rows].max() <= FLAT_TILT
    if scenario != 'tip':     # the whole run is compared: no zero, no lift, flat throughout
        assert run.valid_until == math.inf
        assert run.margin.min() > run.critical, 'it should not come near tipping over'


@pytest.mark.parametrize('robot', ROBOTS)
def test_scenarios_do_what_they_say(robot):
    """Fast arms, a base that drives, turns and brakes, a slope of 8° seen by the IMU."""
    arms = truth_run(robot, 'arms').recording
    first_joints = [arms.dq[:, k] for k in range(arms.dq.shape[1])]
    assert sorted(np.abs(first_joints).max(axis=1))[-4] > 1.0, 'arms should move fast'
    assert np.abs(arms.twist).max() < 0.01, 'the base stands still'

    base = truth_run(robot, 'base').recording
    assert base.twist[:, 0].max() > 0.8, 'drives'
    assert np.abs(base.twist[:, 5]).max() > 0.5, 'turns'
    assert base.accel[:, 0].min() < -1.8, 'brakes'
    assert np.abs(base.accel[:, 1] + base.twist[:, 5] * base.twist[:, 0]).max() > 0.5, \
        'a centripetal acceleration'
    assert np.abs(base.twist[:, 1]).max() < 0.01, 'a differential drive: no sideways speed'
    assert np.abs(base.twist[-1]).max() < 0.01, 'and stops'

    slope = truth_run(robot, 'slope')
    rec = slope.recording
    g = np.linalg.norm(slope.gravity_world)
    incline = np.degrees(np.arccos(-rec.gravity[:, 2] / g))
    assert np.abs(incline - SLOPE_DEG).max() < 0.01, 'the robot stands on the 8° incline'
    heading = np.arctan2(rec.rotation[:, 1, 0], rec.rotation[:, 0, 0])
    assert abs(heading[-1] - math.pi / 2) < 0.05, 'turned by 90°'
    assert rec.twist[:, 0].max() > 0.4, 'drove up'
    # The IMU sees the slope: through the monitor (noise-free IMU), gravity in B is MuJoCo's.
    streams = make_streams(slope, sensor_model('noise_free'))
    monitor = StabilityMonitor(load_robot(robot)[1], monitor_settings(robot, 'lowpass'))
    seen = []                # (the low-pass estimator holds the IMU's latest gravity as is)
    for kind, index, sample in streams.events():
        if kind == 'joint':
            prepared = monitor.prepare(sample)
            if prepared is not None:
                seen.append((streams.joint_rows[index], prepared.gravity))
        elif kind == 'odom':
            monitor.odometry(sample)
        else:
            monitor.imu(sample)
    assert len(seen) > 0.9 * len(streams.joint_states)
    rows, gravity = (np.array(column) for column in zip(*seen))
    # the monitor holds the IMU's latest gravity: compare with the truth at that IMU sample
    imu_rows = streams.imu_rows[np.searchsorted(streams.imu_rows, rows, side='right') - 1]
    assert np.abs(gravity - rec.gravity[imu_rows]).max() < 1e-9
    angle = np.degrees(np.arccos(-gravity[:, 2] / g))
    assert np.abs(angle - SLOPE_DEG).max() < 0.01


@pytest.mark.parametrize('robot', ROBOTS)
def test_tip_scenario_really_lifts_a_wheel(robot):
    """Braking harder and harder: the truth reaches 0, then a wheel lifts 1 cm; run ends."""
    run = truth_run(robot, 'tip')
    rec = run.recording
    assert run.t_zero is not None and run.t_lift is not None, 'MuJoCo never lifted a wheel'
    assert run.margin[0] > 0.5, 'it starts well inside the stable region'
    assert 0.1 < run.t_lift - run.t_zero < 0.6
    at_zero = int(np.searchsorted(rec.time, run.t_zero))
    assert rec.tilt[at_zero] < FLAT_TILT, 'still flat when the truth reaches 0'
    assert rec.heights[-1].max() > LIFT_HEIGHT
    assert run.duration == pytest.approx(run.t_lift + STOP_AFTER_LIFT, abs=2e-3)
    lifted = rec.heights[-1] > LIFT_HEIGHT / 2
    distances = scenarios.contact_distances(load_robot(robot)[0])
    axis = int(np.argmin(run.tom[at_zero]))
    assert np.all(distances[lifted, axis] > 0.0), 'the lifted contacts are off the axis'
    assert rec.accel[at_zero, 0] < -3.0, 'tipped by braking'


def test_sensor_models_have_the_stated_statistics():
    """Resolution, noise σ, bias, jitter, rates, frames, seeds (TIAGo++ slope run)."""
    run = truth_run('tiago_dual', 'slope')
    rec = run.recording
    exact = make_streams(run, sensor_model('noise_free'))
    # noise-free: exact values at the true times, regular clocks
    q = np.array([s.positions for s in exact.joint_states])
    assert np.array_equal(q, rec.q[exact.joint_rows])
    assert np.array_equal(np.array([s.velocities for s in exact.joint_states]),
                          rec.dq[exact.joint_rows])
    stamps = np.array([s.stamp_ns for s in exact.joint_states])
    assert np.array_equal(stamps - exact.model.epoch_ns, run.time_ns[exact.joint_rows])
    assert np.all(np.diff(stamps) == 2_000_000)
    assert np.all(np.diff([s.stamp_ns for s in exact.odometry]) == 20_000_000)
    assert np.all(np.diff([s.stamp_ns for s in exact.imu]) == 5_000_000)
    twist = np.array([s.twist for s in exact.odometry])
    planar = rec.twist[exact.odom_rows][:, [0, 1, 5]]
    assert np.array_equal(twist[:, [0, 1, 5]], planar)
    assert not twist[:, [2, 3, 4]].any()
    assert {s.child_frame_id for s in exact.odometry} == {run.base_frame}
    assert {s.frame_id for s in exact.imu} == {run.imu_frame}
    orientation = np.array([s.orientation for s in exact.imu])
    back = quaternion_to_matrix(orientation[:, [3, 0, 1, 2]])
    expected = run.gravity_frame.T @ quaternion_to_matrix(rec.imu_quat[exact.imu_rows])
    assert np.abs(back - expected).max() < 1e-12
    assert np.array_equal(np.array([s.linear_acceleration for s in exact.imu]),
                          rec.imu_accel[exact.imu_rows])
    assert np.array_equal(exact.imu_angular_velocity, rec.imu_gyro[exact.imu_rows])

    # realistic, pooled over seeds
    model = sensor_model('realistic')
    seeds = [make_streams(run, model, seed) for seed in range(4)]
    again = make_streams(run, model, 0)
    assert all(np.array_equal(a.positions, b.positions) and a.stamp_ns == b.stamp_ns
               for a, b in zip(seeds[0].joint_states, again.joint_states)), 'seeded'
    assert not np.array_equal(seeds[0].imu_bias, seeds[1].imu_bias)
    prismatic = np.asarray(run.prismatic)
    assert prismatic.sum() == 1, 'TIAGo++ has one prismatic joint (the torso)'
    step = 2 * math.pi / 2 ** REVOLUTE_BITS
    assert np.allclose(seeds[0].quantum, np.where(prismatic, 1e-6, step), rtol=0, atol=0)
    velocity_residuals, jitter, odom, accel, gyro, tilt = [], [], [], [], [], []
    for streams in seeds:
        rows = streams.joint_rows
        q = np.array([s.positions for s in streams.joint_states])
        units = q / streams.quantum
        assert np.abs(units - np.round(units)).max() < 1e-6, 'positions on the encoder grid'
        assert np.all(np.abs(q - rec.q[rows]) <= streams.quantum / 2 * (1 + 1e-9))
        dq = np.array([s.velocities for s in streams.joint_states]) - rec.dq[rows]
        velocity_residuals.append(dq / np.where(prismatic, 0.001, 0.01))
        ns = np.array([s.stamp_ns for s in streams.joint_states])
        assert np.all(np.diff(ns) > 0)
        jitter.append(ns - model.epoch_ns - run.time_ns[rows])
        floats = np.array([s.stamp for s in streams.joint_states])
        assert np.abs(floats - ns * 1e-9).max() < 1e-6
        twist = np.array([s.twist for s in streams.odometry]) - rec.twist[streams.odom_rows]
        assert not np.array([s.twist for s in streams.odometry])[:, [2, 3, 4]].any()
        odom.append(twist[:, [0, 1, 5]] / 0.005)
        measured = np.array([s.linear_acceleration for s in streams.imu])
        residual = measured - rec.imu_accel[streams.imu_rows]
        bias = streams.imu_bias
        assert np.all((np.abs(bias) >= 0.02) & (np.abs(bias) <= 0.05))
        mean = residual.mean(axis=0)
        assert np.all(np.abs(mean - bias) < 4 * 0.02 / math.sqrt(len(residual)))
        accel.append((residual - mean) / 0.02)
        gyro.append((streams.imu_angular_velocity - rec.imu_gyro[streams.imu_rows]) / 0.002)
        noisy = quaternion_to_matrix(np.array([s.orientation for s in streams.imu])
                                     [:, [3, 0, 1, 2]])
        truth = run.gravity_frame.T @ quaternion_to_matrix(rec.imu_quat[streams.imu_rows])
        delta = np.einsum('nji,njk->nik', truth, noisy)          # R_trueᵀ R_noisy
        vector = 0.5 * np.stack([delta[:, 2, 1] - delta[:, 1, 2], delta[:, 0, 2]
                                 - delta[:, 2, 0], delta[:, 1, 0] - delta[:, 0, 1]], axis=1)
        tilt.append(np.degrees(vector) / 0.2)
    # velocity, odometry, accelerometer, gyro and orientation noise: σ within 3-5 %
    for label, values, tolerance in (('velocity', velocity_residuals, 0.03),
                                     ('odometry', odom, 0.05), ('accelerometer', accel, 0.05),
                                     ('gyro', gyro, 0.05), ('orientation', tilt, 0.05)):
        pooled = np.concatenate(values).ravel()
        sigma = float(np.std(pooled))
        print(f'{label}: σ = {sigma:.4f} × stated over {len(pooled)} samples')
        assert abs(sigma - 1.0) < tolerance, label
        assert abs(pooled.mean()) < 4.0 / math.sqrt(len(pooled)), label
    offsets = np.concatenate(jitter) * 1e-9
    assert np.abs(offsets).max() <= 1e-4
    assert np.std(offsets) == pytest.approx(1e-4 / math.sqrt(3), rel=0.05)   # uniform ±0.1 ms
    assert make_streams(run, sensor_model('realistic_no_velocity')).joint_states[0] \
        .velocities is None

    # rates: the slow model
    slow = make_streams(run, sensor_model('slow'))
    assert np.all(np.diff(run.time_ns[slow.joint_rows]) == 1_000_000)
    assert np.all(np.diff([s.stamp_ns for s in slow.odometry]) == 100_000_000)
    imu_true = run.time_ns[slow.imu_rows] * 1e-9
    nominal = np.arange(len(imu_true)) / 30.0
    assert np.abs(imu_true - nominal).max() <= 0.25e-3 + 1e-12
    assert len(imu_true) == int(rec.time[-1] * 30) + 1


def _oracle(run, streams, delay=0.0, horizon=None):
    """Return a MonitorRun whose outputs are the truth, ``delay`` [s] late (a fake monitor)."""
    times = streams.joint_time
    shifted = np.clip(np.searchsorted(run.recording.time, times - delay - 1e-9), 0,
                      len(run.tom) - 1)
    settings = monitor_settings(run.robot)
    alarm = AlarmMonitor(settings.warn, settings.critical, settings.hysteresis,
                         settings.min_dwell)
    outputs = []
    for k, row in enumerate(shifted):
        tom = run.tom[row]
        margin = tom.min() / run.tom_norm
        alarm.update(float(times[k]), float(margin))
        extra = {}
        if horizon is not None:
            ahead = min(int(np.searchsorted(run.recording.time, times[k] + horizon)),
                        len(run.tom) - 1)
            extra['predicted_margin'] = run.tom[ahead].min() / run.tom_norm
        outputs.append(SimpleNamespace(result=SimpleNamespace(tom=tom, margin=margin),
                                       level=AlarmLevel(alarm.level), **extra))
    return MonitorRun(outputs, {}, settings)


@pytest.mark.parametrize('robot', ROBOTS)
def test_metrics_of_an_oracle(robot):
    """The truth itself scores 0 error; delayed by 20 ms, its φ <= 0 is 20 ms late."""
    run = truth_run(robot, 'tip')
    streams = make_streams(run, sensor_model('realistic'))
    perfect = metrics(run, streams, _oracle(run, streams))
    period_ms = 1e3 / streams.model.joint_rate
    assert perfect['max_pct'] == 0.0 and perfect['p99_pct'] == 0.0
    assert perfect['coverage_pct'] == 100.0
    assert 0.0 <= perfect['phi_zero_ms'] < period_ms
    assert perfect['false_critical_s'] == 0.0
    times = streams.joint_time
    phi = run.tom[streams.joint_rows].min(axis=1) / run.tom_norm
    critical = float(times[np.flatnonzero(phi <= run.critical)[0]])
    assert perfect['tip_flagged_ms'] == pytest.approx(1e3 * (run.t_lift - critical), abs=1e-6)
    assert perfect['predicted_lead_ms'] is None and not perfect['has_predicted_margin']
    late = metrics(run, streams, _oracle(run, streams, delay=0.02))
    assert late['phi_zero_ms'] == pytest.approx(20.0, abs=period_ms)
    assert late['max_pct'] > 1.0
    ahead = metrics(run, streams, _oracle(run, streams, horizon=0.2))
    assert ahead['predicted_lead_ms'] == pytest.approx(200.0, abs=period_ms)
    assert ahead['predicted_false_s'] == 0.0
    # An early dip that comes back does not count as the onset (nor does a false alarm).
    dipped = _oracle(run, streams)
    for k in range(200, 210):
        dipped.outputs[k] = SimpleNamespace(
            result=SimpleNamespace(tom=dipped.outputs[k].result.tom, margin=-0.5),
            level=AlarmLevel.CRITICAL)
    scored = metrics(run, streams, dipped)
    assert scored['phi_zero_ms'] == perfect['phi_zero_ms']
    assert scored['false_critical_s'] == pytest.approx(10 / streams.model.joint_rate)
    checks = check_targets(perfect)
    assert checks.pop('predicted>=100ms') is False          # the oracle predicts nothing
    assert all(checks.values()), checks
    # A monitor that calls CRITICAL while the truth is far above WARN is charged for it.
    early = _oracle(run, streams)
    early.outputs[200] = replace_level(early.outputs[200], AlarmLevel.CRITICAL)
    assert metrics(run, streams, early)['false_critical_s'] == pytest.approx(
        1.0 / streams.model.joint_rate)


def replace_level(output, level):
    """Return a fake output with another alarm level."""
    return SimpleNamespace(result=output.result, level=level)


def test_estimator_selection_is_optional():
    """Settings carry an estimator name only if MonitorSettings has the field (else n/a)."""
    settings = monitor_settings('tiago_dual', estimator='kalman')
    if estimator_field():
        assert settings.estimator == 'kalman'
        assert replace(settings, estimator='lowpass').estimator == 'lowpass'
    else:
        assert settings is None
    plain = monitor_settings('tiago_dual')
    assert plain.use_imu and plain.odom_child_frame == 'base_footprint'


def baseline_settings(robot):
    """Return the settings of today's estimator (backward differences + low-pass, R9)."""
    if estimator_field():
        return monitor_settings(robot, estimator='lowpass')
    return monitor_settings(robot)


# Today's estimator (R9: backward differences + 25 Hz low-pass), noise-free sensors, arms
# scenario, IMU used; measured 2026-12-17 (a0ed12c): max 1.42 % / p99 1.33 % of TOM_norm
# (reference robot), 0.71 % / 0.64 % (TIAGo++).  A loose record of the baseline, not a
# target (the issue's: max <= 1 %, p99 <= 0.5 %).
BASELINE_NOISE_FREE_ARMS = {'reference_dual_arm': (3.0, 2.0), 'tiago_dual': (1.5, 1.0)}


@pytest.mark.parametrize('robot', ROBOTS)
def test_baseline_estimator_on_noise_free_arms(robot):
    """Baseline record: today's estimator, noise-free sensors, fast arms (loose bound)."""
    result = score(robot, 'arms', 'noise_free', baseline_settings(robot))
    bound_max, bound_p99 = BASELINE_NOISE_FREE_ARMS[robot]
    print(f"\n{robot} arms noise-free, {result['estimator']}: max {result['max_pct']:.2f} %, "
          f"p99 {result['p99_pct']:.2f} % of TOM_norm, coverage {result['coverage_pct']:.1f} %")
    assert result['coverage_pct'] == 100.0
    assert result['max_pct'] < bound_max
    assert result['p99_pct'] < bound_p99
    assert result['false_critical_s'] == 0.0
    # the same run seen through realistic sensors is much worse (what the issue is about)
    noisy = score(robot, 'arms', 'realistic', baseline_settings(robot))
    assert noisy['max_pct'] > 3 * result['max_pct']


def test_score_api():
    """``score`` takes a sensor model by name or as an object, and the settings."""
    model = replace(sensor_model('noise_free'), joint_rate=250.0, name='slow_joints')
    result = score('tiago_dual', 'arms', model, baseline_settings('tiago_dual'))
    assert result['sensors'] == 'slow_joints'
    assert result['joint_states'] == pytest.approx((3.0 - scenarios.WARMUP) * 250.0, abs=2)
    for key in ('max_pct', 'p99_pct', 'p99_worst_pct', 'coverage_pct', 'phi_zero_ms',
                'false_critical_s', 'tip_flagged_ms', 'predicted_lead_ms',
                'predicted_false_s', 'worst_time'):
        assert key in result
    with pytest.raises(ValueError):
        score('tiago_dual', 'no_such_scenario')
    assert set(check_targets(result)) == {'max<=1%', 'p99<=0.5%', 'coverage=100%'}
