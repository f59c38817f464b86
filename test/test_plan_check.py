"""
The plan check (README R15): a planned trajectory's margins before it runs.

The resampled quintic passes through every point with the plan's positions, velocities and
accelerations (and central differences where the plan has none); its samples equal the
core's evaluation of the same states; a reach that the core says goes CRITICAL is flagged at
the first such sample; joints the plan does not name hold the current posture.
"""

import math

from accuracy_scenarios import load_robot
import numpy as np
import pytest

from tosm_monitor.core.plan_check import check_plan, sample_plan


@pytest.fixture(scope='module')
def tiago():
    """TIAGo++ with 2 kg per arm (the accuracy scenarios' robot)."""
    return load_robot('tiago_dual')


def test_the_quintic_passes_through_the_points_with_their_derivatives():
    rng = np.random.default_rng(1)
    times = np.array([0.0, 0.4, 0.9, 1.5])
    p, v, a = (rng.normal(size=(4, 3)) for _ in range(3))
    t, q, dq, ddq = sample_plan(times, p, v, a, dt=0.01)
    at = np.searchsorted(t, times)
    np.testing.assert_allclose(t[at], times)
    np.testing.assert_allclose(q[at], p, atol=1e-12)
    np.testing.assert_allclose(dq[at], v, atol=1e-9)
    np.testing.assert_allclose(ddq[at], a, atol=1e-8)
    assert np.all(np.diff(t) <= 0.01 + 1e-12)
    # velocity and acceleration are the position's derivatives (fine grid, away from knots)
    t, q, dq, ddq = sample_plan(times, p, v, a, dt=1e-4)
    near = np.abs(t[:, None] - times[None, :]).min(axis=1) < 5e-4
    np.testing.assert_allclose(np.gradient(q, t, axis=0)[~near], dq[~near], atol=1e-5)
    np.testing.assert_allclose(np.gradient(dq, t, axis=0)[~near], ddq[~near], atol=1e-3)


def test_missing_derivatives_are_central_differences_at_rest_at_the_ends():
    times = [0.0, 1.0, 2.0]
    positions = [[0.0], [1.0], [3.0]]
    t, q, dq, ddq = sample_plan(times, positions, dt=0.1)
    at = np.searchsorted(t, times)
    np.testing.assert_allclose(dq[at, 0], [0.0, 1.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(ddq[at, 0], [0.0, 0.0, 0.0], atol=1e-12)   # (0 - 0) / 2


@pytest.mark.parametrize('bad', [
    {'times': [0.0, 0.0], 'positions': [[0.0], [1.0]]},
    {'times': [0.0], 'positions': [[math.nan]]},
    {'times': [0.0, 1.0], 'positions': [[0.0], [1.0]], 'velocities': [[0.0, 1.0]]}])
def test_malformed_plans_are_refused(bad):
    with pytest.raises(ValueError):
        sample_plan(**bad)


def test_samples_are_the_cores_and_a_critical_reach_is_flagged(tiago):
    robot, evaluator = tiago
    home, out = robot.posture('home'), robot.posture('reach_out')
    arm = [name for name in robot.joint_names if name.startswith('arm_left')]
    columns = [robot.joint_names.index(name) for name in arm]
    twist = np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    accel = np.array([-2.0, 0.0, 0.0, 0.0, 0.0, 0.0])       # braking while the arm reaches
    plan = check_plan(evaluator, arm, [0.0, 1.0], [home[columns], out[columns]],
                      current_q=home, twist=twist, accel=accel, critical=0.3)
    # every sample as the core evaluates it (the other arm and the torso hold home)
    t, q_arm, dq_arm, ddq_arm = sample_plan([0.0, 1.0], [home[columns], out[columns]])
    q = np.tile(home, (len(t), 1))
    dq, ddq = np.zeros_like(q), np.zeros_like(q)
    q[:, columns], dq[:, columns], ddq[:, columns] = q_arm, dq_arm, ddq_arm
    truth = evaluator.evaluate_batch(q, dq, ddq, np.tile(twist, (len(t), 1)),
                                     np.tile(accel, (len(t), 1)))
    np.testing.assert_allclose(plan.result.margin, truth.margin, atol=1e-12)
    assert plan.margin == pytest.approx(truth.margin.min())
    assert plan.time == pytest.approx(t[np.argmin(truth.margin)])
    assert truth.margins[np.argmin(truth.margin), plan.axis] == pytest.approx(plan.margin)
    first = np.flatnonzero(truth.margin <= 0.3)
    assert len(first), 'the scenario should reach 0.3'
    assert plan.critical_time == pytest.approx(t[first[0]])
    assert plan.duration == 1.0
    # the same reach, slower and with the base at rest, does not reach it
    calm = check_plan(evaluator, arm, [0.0, 3.0], [home[columns], out[columns]],
                      current_q=home, critical=0.3)
    assert math.isnan(calm.critical_time) and calm.margin > plan.margin + 0.2


def test_a_plan_for_unmonitored_joints_is_refused(tiago):
    _, evaluator = tiago
    with pytest.raises(ValueError, match='does not monitor'):
        check_plan(evaluator, ['wheel_left_joint'], [0.0], [[0.0]])
