"""
The admissible planar base accelerations (README R13) against the full core and MuJoCo.

- exactness: the affine model equals the core's φ_i at random accelerations, on random
  moving states of both robots, with and without the platform's inertia;
- brute force: bisection on the full core along random directions gives the same limits,
  and the braking rate is the largest constant rate whose sampled states all stay admissible;
- analytic: a robot at rest with still joints is one rigid body: a_max = g d / h per axis;
- symmetry: the reference robot turned by π (arms swapped) has the turned limits;
- MuJoCo: a plate accelerating under the robot exactly at the limit gives contact forces
  whose Σ N_k d_ik / TOM_norm equals φ_min (an independent engine).
"""

import math
from pathlib import Path

from mujoco_sim import contact_distances, MujocoTwin
import numpy as np
import pytest

from tosm_monitor.core.acceleration_limits import (AccelerationLimits, emergency_stop, PLANAR,
                                                   summary, summary_batch)
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator

CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config' / 'robots'
ROBOTS = ('reference_dual_arm', 'tiago_dual')


def _load(name: str, payload: float = 2.0, platform_inertia=None):
    robot = RobotModel.load(CONFIG_DIR / f'{name}.yaml')
    evaluator = StabilityEvaluator(robot, platform_inertia)
    for arm in robot.payloads:
        evaluator.set_payload(arm, payload, (0.0, 0.0, 0.05))
    return robot, evaluator, AccelerationLimits(evaluator)


def _random_state(robot, rng):
    n = robot.n_joints
    q = robot.posture('home') + rng.uniform(-0.5, 0.5, n)
    for k, joint in enumerate(robot.joint_names):
        if joint == 'torso_lift_joint':
            q[k] = rng.uniform(0.05, 0.3)
    twist = np.concatenate([rng.uniform(-1.0, 1.0, 2), rng.normal(0.0, 0.01, 3),
                            rng.uniform(-0.5, 0.5, 1)])
    accel = np.concatenate([rng.normal(0.0, 0.5, 3), rng.normal(0.0, 0.05, 2),
                            rng.normal(0.0, 0.3, 1)])
    return q, rng.normal(0.0, 0.5, n), rng.normal(0.0, 1.0, n), twist, accel


def _with_planar(accel, u):
    accel = np.array(accel, dtype=float)
    accel[list(PLANAR)] = u
    return accel


@pytest.mark.parametrize('platform_inertia', [True, False])
@pytest.mark.parametrize('name', ROBOTS)
def test_margins_are_affine_in_the_planar_acceleration_exactly(name, platform_inertia):
    robot, evaluator, limits = _load(name, platform_inertia=platform_inertia)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, dq, ddq, twist, accel = _random_state(robot, rng)
        admissible = limits.admissible_set(q, dq, ddq, twist, accel, phi_min=0.2)
        np.testing.assert_array_equal(admissible.current, accel[list(PLANAR)])
        own = evaluator.evaluate(q, dq, ddq, twist, accel).margins
        np.testing.assert_allclose(admissible.margins(admissible.current), own, atol=1e-12)
        for u in rng.normal(0.0, 3.0, (4, 3)):
            truth = evaluator.evaluate(q, dq, ddq, twist, _with_planar(accel, u)).margins
            np.testing.assert_allclose(admissible.margins(u), truth, atol=1e-12)
            assert admissible.contains(u) == bool(np.all(truth >= 0.2))
        shortcut = limits.from_result(q, evaluator.evaluate(q, dq, ddq, twist, accel), accel,
                                      phi_min=0.2)
        np.testing.assert_allclose(shortcut.margins0, admissible.margins0, atol=1e-12)
        np.testing.assert_allclose(shortcut.gains, admissible.gains, atol=1e-15)
        a, b = admissible.halfspaces()
        np.testing.assert_allclose(a @ admissible.current <= b,
                                   admissible.margins(admissible.current) >= 0.2)


def _bisect_limit(evaluator, state, direction, phi_min, high=200.0):
    """Largest s in [0, high] with φ(s · direction) >= φ_min, by bisection on the core."""
    q, dq, ddq, twist, accel = state

    def ok(s):
        return evaluator.evaluate(q, dq, ddq, twist,
                                  _with_planar(accel, s * direction)).margin >= phi_min
    if not ok(0.0):
        return 0.0
    if ok(high):
        return math.inf
    low = 0.0
    for _ in range(60):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if ok(middle) else (low, middle)
    return low


@pytest.mark.parametrize('name', ROBOTS)
def test_limits_equal_bisection_on_the_full_core(name):
    robot, evaluator, limits = _load(name)
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(4):
        state = _random_state(robot, rng)
        for phi_min in (0.0, 0.3):
            admissible = limits.admissible_set(*state, phi_min=phi_min)
            for angle in np.linspace(0.0, 2.0 * np.pi, 7)[:-1]:
                direction = np.array([math.cos(angle), math.sin(angle), rng.normal(0.0, 0.5)])
                expected = _bisect_limit(evaluator, state, direction, phi_min)
                got = admissible.limit(direction)
                if math.isinf(expected):
                    assert math.isinf(got)
                else:
                    assert got == pytest.approx(expected, rel=1e-9, abs=1e-9)
                    checked += expected > 0.0
    assert checked >= 30, 'too few bounded, non-zero limits: the states are too tame'


def test_a_state_below_the_threshold_admits_no_acceleration_toward_it():
    robot, evaluator, limits = _load('reference_dual_arm')
    q = robot.posture('home')
    at_rest = limits.admissible_set(q, phi_min=0.0)
    too_high = float(at_rest.margins0.min()) + 0.1         # above the margin at rest
    admissible = limits.admissible_set(q, phi_min=too_high)
    assert not admissible.contains(np.zeros(3))
    critical = int(np.argmin(admissible.margins0))
    toward = -admissible.gains[critical]                      # lowers the critical φ_i
    assert admissible.limit(toward) == 0.0
    interval = admissible.interval(-toward)                   # raises it: needs at least some
    assert interval.empty or interval.low > 0.0


@pytest.mark.parametrize('name', ROBOTS)
def test_at_rest_the_limit_is_g_d_over_h_of_the_rigid_robot(name):
    """Still joints, base at rest: one rigid body, φ_i = 0 at a = g d_i / h along n_i."""
    robot, evaluator, limits = _load(name)
    q = robot.posture('home')
    centre = evaluator.center_of_mass(q)
    admissible = limits.admissible_set(q, phi_min=0.0)
    polygon = robot.polygon
    gravity = np.linalg.norm(evaluator.default_gravity)
    for i in range(polygon.n_axes):
        start = polygon.vertices[i]
        inward = polygon.inward[i]
        distance = float((centre - start) @ inward)             # d_i: com to axis, in plane
        height = float((centre - start) @ polygon.normal)        # h: com above the ground
        direction = np.concatenate([inward[:2], [0.0]])     # braking along n_i tips about i
        limit_i = admissible.interval(direction)
        expected = gravity * distance / height
        # The limit along n_i is set by axis i (or an even closer one): never above g d/h,
        # and φ_i is exactly 0 there.
        assert limit_i.high <= expected * (1.0 + 1e-9)
        margin_i = admissible.margins(expected * direction)[i]
        assert margin_i == pytest.approx(0.0, abs=1e-9)


def test_half_turned_reference_robot_has_the_half_turned_limits():
    """
    Swap the arms and add π to each joint 1: the robot turns by π about z (README R1).

    Its admissible set is the image of the original's under (a_x, a_y, α_z) ->
    (-a_x, -a_y, α_z), along every direction, braking included.
    """
    robot, evaluator, limits = _load('reference_dual_arm', payload=0.0)
    rng = np.random.default_rng(2)
    q, dq, ddq, twist, accel = _random_state(robot, rng)

    def turn_joints(v, offset=0.0):
        turned = np.concatenate([v[6:], v[:6]])
        turned[[0, 6]] += offset
        return turned
    half_turn = np.array([-1.0, -1.0, 1.0, -1.0, -1.0, 1.0])
    state = (q, dq, ddq, twist, accel)
    turned = (turn_joints(q, math.pi), turn_joints(dq), turn_joints(ddq), half_turn * twist,
              half_turn * accel)
    original = limits.admissible_set(*state, phi_min=0.25)
    image = limits.admissible_set(*turned, phi_min=0.25)
    for angle in np.linspace(0.0, 2.0 * np.pi, 9)[:-1]:
        direction = np.array([math.cos(angle), math.sin(angle), 0.3])
        assert image.limit(direction * [-1.0, -1.0, 1.0]) == pytest.approx(
            original.limit(direction), rel=1e-9)
    assert limits.braking(*turned, phi_min=0.25).rate == pytest.approx(
        limits.braking(*state, phi_min=0.25).rate, rel=1e-9)


@pytest.mark.parametrize('name', ROBOTS)
def test_braking_rate_is_the_largest_constant_rate_that_stays_admissible(name):
    """Brute force: the core on a fine grid of the stop's twists, at the rate and 0.1 % more."""
    robot, evaluator, limits = _load(name)
    rng = np.random.default_rng(11)
    for _ in range(3):
        q, dq, ddq, twist, accel = _random_state(robot, rng)
        phi_min = 0.2
        braking = limits.braking(q, dq, ddq, twist, accel, phi_min=phi_min)
        planar = twist[list(PLANAR)]
        assert braking.rate > 0.0 and math.isfinite(braking.rate)
        scales = np.linspace(0.0, 1.0, 401)

        def worst(rate):
            braked = _with_planar(accel, -rate * planar)
            return evaluator.evaluate_batch(
                np.tile(q, (len(scales), 1)), np.tile(dq, (len(scales), 1)),
                np.tile(ddq, (len(scales), 1)), scales[:, None] * twist,
                np.tile(braked, (len(scales), 1))).margin.min()
        assert worst(braking.rate) == pytest.approx(phi_min, abs=1e-6)
        assert worst(braking.rate) >= phi_min - 1e-9
        assert worst(braking.rate * 1.001) < phi_min
        speed = math.hypot(*planar[:2])
        assert braking.time == pytest.approx(1.0 / braking.rate)
        assert braking.deceleration == pytest.approx(braking.rate * speed)
        assert braking.distance == pytest.approx(speed ** 2 / (2.0 * braking.deceleration))


def test_margins_are_quadratic_in_the_twist_scale_exactly():
    robot, evaluator, limits = _load('tiago_dual')
    rng = np.random.default_rng(12)
    q, dq, ddq, twist, accel = _random_state(robot, rng)
    c = limits.twist_quadratic(q, dq, ddq, twist, accel)
    for scale in (-2.0, 0.3, 0.77, 1.5):
        truth = evaluator.evaluate(q, dq, ddq, scale * twist, _with_planar(accel, 0.0)).margins
        np.testing.assert_allclose(c[0] + c[1] * scale + c[2] * scale ** 2, truth, atol=1e-11)


def test_standing_still_needs_no_braking_and_an_emergency_stop_changes_nothing():
    robot, evaluator, limits = _load('reference_dual_arm')
    q = robot.posture('home')
    braking = limits.braking(q, phi_min=0.2)
    assert (braking.time, braking.distance) == (0.0, 0.0)
    np.testing.assert_allclose(limits.emergency_stop_margins(q, deceleration=5.0),
                               evaluator.evaluate(q).margins, atol=1e-12)


def test_emergency_stop_margins_equal_the_core_braking_at_that_deceleration():
    robot, evaluator, limits = _load('tiago_dual')
    q = robot.posture('home')
    twist = np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.4])
    margins = limits.emergency_stop_margins(q, twist=twist, deceleration=3.0)
    accel = np.array([-3.0, 0.0, 0.0, 0.0, 0.0, -3.0 / 1.2 * 0.4])
    np.testing.assert_allclose(margins, evaluator.evaluate(q, twist=twist, accel=accel).margins,
                               atol=1e-12)


def test_section_is_the_admissible_polygon():
    robot, evaluator, limits = _load('tiago_dual')
    admissible = limits.admissible_set(robot.posture('home'), phi_min=0.2)
    vertices = admissible.section()
    assert len(vertices) >= 3
    for vertex in vertices:                  # on the boundary: admissible, one φ_i = φ_min
        margins = admissible.margins([vertex[0], vertex[1], 0.0])
        assert margins.min() == pytest.approx(0.2, abs=1e-9)
    edge = np.roll(vertices, -1, axis=0) - vertices
    following = np.roll(edge, -1, axis=0)
    cross = edge[:, 0] * following[:, 1] - edge[:, 1] * following[:, 0]
    assert np.all(cross > 0.0), 'convex, counter-clockwise'
    centre = vertices.mean(axis=0)
    assert admissible.contains([centre[0], centre[1], 0.0])


def _ramp(peak: float, ramp: float):
    """Return t -> (x, v, a) of the plate: a rises as a cosine to ``peak`` over ``ramp`` [s]."""
    k = math.pi / ramp
    v_end = 0.5 * peak * ramp
    x_end = 0.5 * peak * (0.5 * ramp ** 2 - (1.0 - math.cos(math.pi)) / k ** 2)

    def trajectory(t):
        if t < ramp:
            a = 0.5 * peak * (1.0 - math.cos(k * t))
            v = 0.5 * peak * (t - math.sin(k * t) / k)
            x = 0.5 * peak * (0.5 * t * t - (1.0 - math.cos(k * t)) / k ** 2)
        else:
            dt = t - ramp
            a, v, x = peak, v_end + peak * dt, x_end + v_end * dt + 0.5 * peak * dt * dt
        return (np.array([x, 0.0, 0.0]), np.array([v, 0.0, 0.0]), np.array([a, 0.0, 0.0]))
    return trajectory


@pytest.mark.parametrize('name, posture, direction', [
    ('reference_dual_arm', 'home', (1.0, 0.0)),
    ('tiago_dual', 'home', (-1.0, 0.0))])
def test_mujoco_accelerating_at_the_limit_gives_phi_min(name, posture, direction):
    """The plate under the robot accelerates at the admissible limit: MuJoCo's φ = φ_min."""
    phi_min = 0.3
    robot, evaluator, limits = _load(name)
    q0 = robot.posture(posture)
    admissible = limits.admissible_set(q0, phi_min=phi_min)
    sign = direction[0]
    peak = admissible.limit([sign, 0.0, 0.0])
    assert 0.5 < peak < 10.0
    twin = MujocoTwin(robot, moving_ground=True)
    twin.reset(q0, (0.0, 0.0))
    still = (q0, np.zeros_like(q0), np.zeros_like(q0))
    ramp = _ramp(sign * peak, 0.3)
    samples = twin.run(lambda t: still, 0.8, every=4, ground=ramp)
    steady = samples.time - samples.time[0] > 0.55
    truth = (samples.normal_forces @ contact_distances(robot)) / evaluator.tom_norm
    core = evaluator.evaluate_batch(samples.q, samples.dq, samples.ddq, samples.twist,
                                    samples.accel, samples.gravity)
    measured = samples.accel[steady, 0]
    print(f'\n{name}: limit {sign * peak:+.3f} m/s², MuJoCo base a_x {measured.mean():+.3f}, '
          f'min φ truth {truth[steady].min(axis=1).mean():.4f}, core '
          f'{core.margin[steady].mean():.4f}, φ_min {phi_min}')
    assert measured == pytest.approx(sign * peak, abs=0.02 * peak)
    assert samples.tilt.max() < 1e-3, 'the robot rocked'
    np.testing.assert_allclose(truth[steady].min(axis=1), phi_min, atol=0.005)


def test_batch_summary_equals_the_single_state_one():
    """The replay's vectorised summary (``summary_batch``) is the node's, state by state."""
    robot, evaluator, limits = _load('tiago_dual')
    rng = np.random.default_rng(8)
    states = [_random_state(robot, rng) for _ in range(6)]
    states.append((robot.posture('home'), np.zeros(robot.n_joints), np.zeros(robot.n_joints),
                   np.zeros(6), np.zeros(6)))                   # at rest: no braking
    q, dq, ddq, twist, accel = (np.array(column) for column in zip(*states))
    margins = evaluator.evaluate_batch(q, dq, ddq, twist, accel).margins
    batch = summary_batch(limits, q, dq, ddq, twist, accel, None, margins, 0.25, 2.5)
    for k, state in enumerate(states):
        admissible = limits.admissible_set(*state, phi_min=0.25)
        braking = limits.braking(*state, phi_min=0.25)
        emergency = float(admissible.margins(emergency_stop(state[3], 2.5)).min())
        expected = summary(admissible, braking, 2.5, emergency)
        np.testing.assert_allclose(batch[k], expected, rtol=1e-9, atol=1e-12)
