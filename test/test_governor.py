"""
The velocity governor's core (README R14) against the full core, in kinematic closed loop.

Every output's acceleration (its change over the step) is checked with the full core: φ at
that acceleration stays >= φ_min, and the tip-over limit is tight (1 % more would drop below
it).  A governed stop from speed takes no longer than 10 % over the exact admissible
braking's time; with the arms reaching out the governor lowers the speed; stale data make
it ramp to a stop, or hold the last limits for ``hold_time``.
"""

from dataclasses import replace
import math
from pathlib import Path

import numpy as np
import pytest

from tosm_monitor.core.acceleration_limits import AccelerationLimits
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.governor import GovernorSettings, NAV2_FLOOR, nav2_limits, VelocityGovernor
from tosm_monitor.monitor import PreparedState

CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config' / 'robots'
CRITICAL = 0.1
DT = 0.01                                     # 100 Hz commands
FREE = {'max_velocity': (3.0, 1.0, 3.0), 'min_velocity': (-3.0, -1.0, -3.0),
        'max_accel': (50.0, 50.0, 50.0), 'max_decel': (-50.0, -50.0, -50.0)}


@pytest.fixture(scope='module')
def tiago():
    robot = RobotModel.load(CONFIG_DIR / 'tiago_dual.yaml')
    evaluator = StabilityEvaluator(robot)
    for arm in robot.payloads:
        evaluator.set_payload(arm, 2.0, (0.0, 0.0, 0.05))
    return robot, evaluator, AccelerationLimits(evaluator)


def _state(robot, evaluator, posture, velocity, accel=None):
    """Return a still-arm state driving at ``velocity`` (v_x, v_y, ω_z), and its result."""
    q = robot.posture(posture)
    n = len(q)
    twist = np.array([velocity[0], velocity[1], 0.0, 0.0, 0.0, velocity[2]])
    accel = np.zeros(6) if accel is None else np.asarray(accel, dtype=float)
    state = PreparedState(0.0, q, np.zeros(n), np.zeros(n), twist, accel, None, 0.0, 0.0)
    return state, evaluator.evaluate(q, state.dq, state.ddq, twist, accel)


def _margin_at(evaluator, state, velocity, acceleration):
    twist = np.array(state.twist)
    twist[[0, 1, 5]] = velocity
    accel = np.array(state.accel)
    accel[[0, 1, 5]] = acceleration
    return float(evaluator.evaluate(state.q, state.dq, state.ddq, twist, accel).margin)


def test_a_gentle_command_passes_unchanged(tiago):
    robot, evaluator, limits = tiago
    governor = VelocityGovernor(limits, GovernorSettings(**FREE))
    state, result = _state(robot, evaluator, 'home', (0.5, 0.0, 0.0))
    step = governor.step([0.51, 0.0, 0.0], [0.5, 0.0, 0.0], DT, state, result, CRITICAL, 0.0)
    np.testing.assert_allclose(step.velocity, [0.51, 0.0, 0.0], atol=1e-12)
    assert (step.mode, step.accel_fraction, step.speed_scale) == ('free', 1.0, 1.0)


def test_kinematic_limits_are_nav2s(tiago):
    robot, evaluator, limits = tiago
    settings = GovernorSettings(max_velocity=(1.0, 0.0, 1.0), min_velocity=(-1.0, 0.0, -1.0),
                                max_accel=(1.0, 0.0, 2.0), max_decel=(-2.0, 0.0, -4.0),
                                stopping_time=math.inf)
    governor = VelocityGovernor(limits, settings)
    state, result = _state(robot, evaluator, 'home', (0.0, 0.0, 0.0))
    step = governor.step([5.0, 0.0, 0.5], [0.0, 0.0, 0.0], DT, state, result, CRITICAL, 0.0)
    # clamped to 1 m/s, then the change scaled so that x speeds up at 1 m/s² (direction kept)
    np.testing.assert_allclose(step.velocity, [0.01, 0.0, 0.005], atol=1e-12)
    assert step.mode == 'kinematic'
    slowing = governor.kinematic(np.array([0.0, 0.0, 0.0]), np.array([0.8, 0.0, 0.0]), DT)
    np.testing.assert_allclose(slowing, [0.78, 0.0, 0.0], atol=1e-12)     # max_decel 2 m/s²
    # scale_velocities: false (nav2's default): each axis limited on its own
    apart = VelocityGovernor(limits, replace(settings, scale_velocities=False))
    np.testing.assert_allclose(apart.kinematic(np.array([5.0, 0.0, 0.5]), np.zeros(3), DT),
                               [0.01, 0.0, 0.02], atol=1e-12)             # θ at 2 rad/s²


def test_tip_over_limit_is_exact_and_tight(tiago):
    """A hard stop command with the arms out: the output brakes exactly at φ_min."""
    robot, evaluator, limits = tiago
    settings = GovernorSettings(stopping_time=math.inf, **FREE)
    governor = VelocityGovernor(limits, settings)
    for posture in ('home', 'reach_out'):
        state, result = _state(robot, evaluator, posture, (1.0, 0.0, 0.3))
        current = np.array([1.0, 0.0, 0.3])
        step = governor.step([0.0, 0.0, 0.0], current, DT, state, result, CRITICAL, 0.0)
        assert step.mode == 'tip_over' and 0.0 < step.accel_fraction < 1.0
        acceleration = (step.velocity - current) / DT
        phi_min = CRITICAL + settings.margin
        assert _margin_at(evaluator, state, current, acceleration) == pytest.approx(
            phi_min, abs=1e-9)
        assert _margin_at(evaluator, state, current, 1.01 * acceleration) < phi_min
        # the direction of the change is the command's: v and ω brake together
        np.testing.assert_allclose(np.cross(step.velocity - current, -current), 0.0,
                                   atol=1e-12)


def _drive(governor, evaluator, state, command, current, steps):
    """Open loop: feed the output back as the current velocity; check every step's φ."""
    velocities = [np.array(current, dtype=float)]
    phi_min = CRITICAL + governor.settings.margin
    worst = math.inf
    for k in range(steps):
        w = velocities[-1]
        twist = np.array(state.twist)
        twist[[0, 1, 5]] = w
        moving = state.__class__(state.stamp, state.q, state.dq, state.ddq, twist,
                                 np.zeros(6), state.gravity, 0.0, 0.0)
        result = evaluator.evaluate(moving.q, moving.dq, moving.ddq, twist, np.zeros(6))
        step = governor.step(command, w, DT, moving, result, CRITICAL, k * DT)
        worst = min(worst, _margin_at(evaluator, moving, w, (step.velocity - w) / DT))
        velocities.append(step.velocity)
    assert worst >= phi_min - 1e-9
    return np.array(velocities)


def _fastest_stop(limits, state, start, phi_min, dt=1e-3):
    """
    Return the time of the fastest admissible stop, curvature kept [s], integrated finely.

    The twist λ w falls at the largest admissible rate at each λ: dλ/dt = -s_max(λ), s_max
    the admissible scaling of -w at the twist λ w (R13).
    """
    scale, elapsed = 1.0, 0.0
    w = np.asarray(start, dtype=float)
    while scale > 1e-3:
        twist = np.array(state.twist)
        twist[[0, 1, 5]] = scale * w
        admissible = limits.admissible_set(state.q, state.dq, state.ddq, twist, state.accel,
                                           phi_min=phi_min)
        scale -= min(scale, admissible.limit(-w) * dt)
        elapsed += dt
    return elapsed


@pytest.mark.parametrize('posture', ['home', 'reach_out'])
def test_a_governed_stop_is_within_ten_percent_of_the_exact_limit(tiago, posture):
    """
    Command a stop from 1.2 m/s while turning: the governed stop against the fastest one.

    The fastest admissible stop brakes at the limit at every speed (``_fastest_stop``); a
    constant rate admissible at every speed (``AccelerationLimits.braking``) is slower when
    the limit grows as the robot slows (turning: centrifugal terms).
    """
    robot, evaluator, limits = tiago
    governor = VelocityGovernor(limits, GovernorSettings(stopping_time=math.inf, **FREE))
    start = (1.2, 0.0, 0.2)
    phi_min = CRITICAL + governor.settings.margin
    state, _ = _state(robot, evaluator, posture, start)
    fastest = _fastest_stop(limits, state, start, phi_min)
    constant = limits.braking(state.q, state.dq, state.ddq, state.twist, state.accel,
                              phi_min=phi_min).time
    velocities = _drive(governor, evaluator, state, [0.0, 0.0, 0.0], start, 400)
    stopped = np.flatnonzero(np.linalg.norm(velocities, axis=1) < 1e-3 * np.linalg.norm(start))
    assert len(stopped), 'the governed robot should stop'
    governed = stopped[0] * DT
    print(f'\n{posture}: fastest admissible stop {fastest:.3f} s, governed {governed:.3f} s, '
          f'constant rate {constant:.3f} s')
    assert fastest <= constant + 2e-3                 # two of its 1 ms steps
    assert 0.95 * fastest <= governed <= 1.1 * fastest


def test_the_speed_is_lower_with_the_arms_out(tiago):
    robot, evaluator, limits = tiago
    settings = GovernorSettings(stopping_time=0.5, **FREE)
    speeds = {}
    for posture in ('home', 'reach_out'):
        governor = VelocityGovernor(limits, settings)
        state, _ = _state(robot, evaluator, posture, (0.0, 0.0, 0.0))
        velocities = _drive(governor, evaluator, state, [3.0, 0.0, 0.0], [0.0, 0.0, 0.0], 300)
        speeds[posture] = float(velocities[-1, 0])
        final, _ = _state(robot, evaluator, posture, velocities[-1])
        braking = limits.braking(final.q, final.dq, final.ddq, final.twist, final.accel,
                                 phi_min=CRITICAL + settings.margin)
        assert braking.time <= settings.stopping_time * (1.0 + 1e-6)
        assert braking.time >= 0.9 * settings.stopping_time      # capped, not far below
    print(f'\nspeed cap: home {speeds["home"]:.3f} m/s, reach_out {speeds["reach_out"]:.3f}')
    assert speeds['reach_out'] < 0.9 * speeds['home'] < 2.7


def test_stale_data_ramp_to_a_stop_or_hold_the_last_limits(tiago):
    robot, evaluator, limits = tiago
    state, result = _state(robot, evaluator, 'home', (1.0, 0.0, 0.0))
    current = np.array([1.0, 0.0, 0.0])
    stop = VelocityGovernor(limits, GovernorSettings(failsafe_deceleration=2.0, **FREE))
    step = stop.step([1.0, 0.0, 0.0], current, DT, None, None, CRITICAL, 0.0)
    np.testing.assert_allclose(step.velocity, [0.98, 0.0, 0.0], atol=1e-12)
    assert step.mode == 'failsafe_stop'
    hold = VelocityGovernor(limits, GovernorSettings(failsafe='hold', hold_time=0.5,
                                                     stopping_time=math.inf, **FREE))
    fresh = hold.step([0.0, 0.0, 0.0], current, DT, state, result, CRITICAL, 0.0)
    held = hold.step([0.0, 0.0, 0.0], current, DT, state, result, CRITICAL, 0.1, stale=True)
    assert held.mode == 'hold'
    np.testing.assert_allclose(held.velocity, fresh.velocity, atol=1e-12)
    late = hold.step([0.0, 0.0, 0.0], current, DT, state, result, CRITICAL, 0.7, stale=True)
    assert late.mode == 'failsafe_stop'


def test_below_phi_min_at_rest_acceleration_it_brakes(tiago):
    robot, evaluator, limits = tiago
    governor = VelocityGovernor(limits, GovernorSettings(margin=5.0, **FREE))   # φ_min 5.1
    state, result = _state(robot, evaluator, 'home', (0.5, 0.0, 0.0))
    step = governor.step([1.0, 0.0, 0.0], [0.5, 0.0, 0.0], DT, state, result, CRITICAL, 0.0)
    assert step.mode == 'braking' and step.velocity[0] < 0.5


@pytest.mark.parametrize('bad, message', [
    ({'failsafe': 'panic'}, 'failsafe'), ({'max_accel': (1.0, 1.0)}, '3 values'),
    ({'max_decel': (1.0, 0.0, 0.0)}, 'max_decel'), ({'stopping_time': 0.0}, 'stopping_time')])
def test_settings_are_checked(bad, message):
    with pytest.raises(ValueError, match=message):
        GovernorSettings(**bad)


def test_nav2_limits_are_the_smaller_side_within_the_kinematic_ones(tiago):
    robot, evaluator, limits = tiago
    settings = GovernorSettings(max_accel=(2.0, 0.0, 3.0), max_decel=(-9.0, 0.0, -0.5))
    governor = VelocityGovernor(limits, settings)
    for posture in ('home', 'reach_out'):
        state, result = _state(robot, evaluator, posture, (0.5, 0.0, 0.0))
        admissible = governor.admissible(state, result, CRITICAL)
        accel, decel = nav2_limits(admissible, settings)
        x = min(admissible.limit([1.0, 0.0, 0.0]), admissible.limit([-1.0, 0.0, 0.0]))
        yaw = min(admissible.limit([0.0, 0.0, 1.0]), admissible.limit([0.0, 0.0, -1.0]))
        assert accel[0] == pytest.approx(max(NAV2_FLOOR, min(x, 2.0)))
        assert decel[0] == pytest.approx(-max(NAV2_FLOOR, min(x, 9.0)))
        assert accel[1] == decel[1] * -1 == NAV2_FLOOR        # y: the kinematic 0, floored
        assert accel[2] == pytest.approx(max(NAV2_FLOOR, min(yaw, 3.0)))
        assert decel[2] == pytest.approx(-max(NAV2_FLOOR, min(yaw, 0.5)))


@pytest.mark.parametrize('posture, speed', [('reach_out', 1.5), ('home', 3.0)])
def test_the_speed_cap_is_the_largest_speed_that_stops_in_time(tiago, posture, speed):
    # the cap's λ: a stop from λ c at the admissible rate takes <= stopping_time, from a
    # speed 0.1 % higher it takes longer (the braking with the same quadratics, R13)
    robot, evaluator, limits = tiago
    settings = GovernorSettings(stopping_time=0.5, **FREE)
    governor = VelocityGovernor(limits, settings)
    state, result = _state(robot, evaluator, posture, (0.0, 0.0, 0.0))
    admissible = governor.admissible(state, result, CRITICAL)
    target = np.array([speed, 0.0, 0.0])
    scale = governor._speed_scale(target, state, admissible)
    assert 0.05 < scale < 1.0

    def stop_time(factor: float) -> float:
        twist = np.zeros(6)
        twist[[0, 1, 5]] = factor * target
        return limits.braking(state.q, state.dq, None, twist, None, state.gravity,
                              phi_min=admissible.phi_min, current=admissible).time

    assert stop_time(scale) <= settings.stopping_time * (1.0 + 1e-9)
    assert stop_time(scale * 1.001) > settings.stopping_time


def test_the_stoppable_scale_is_where_a_bisection_on_stop_rate_ends():
    from tosm_monitor.core.acceleration_limits import stop_rate, stoppable_scale
    rng = np.random.default_rng(7)
    capped = 0
    for trial in range(2000):
        n = int(rng.integers(1, 8))
        coefficients = rng.normal(size=(3, n)) * rng.choice([0.01, 0.1, 1.0])
        coefficients[0] = np.abs(coefficients[0]) + 0.2        # φ_i(0) above φ_min (0.2)
        if trial % 3 == 0:
            coefficients[2] = np.abs(coefficients[2])          # convex: interior minima
        rates = rng.normal(size=n) * rng.choice([1e-13, 0.1, 1.0], size=n)
        needed = float(rng.choice([0.5, 2.0, 10.0]))

        def stoppable(scale: float) -> bool:
            return stop_rate(coefficients, scale * rates, 0.2, scale) >= needed
        got = stoppable_scale(coefficients, rates, 0.2, needed)
        if stoppable(1.0):
            assert got == 1.0
            continue
        low, high = 0.0, 1.0
        for _ in range(60):
            middle = 0.5 * (low + high)
            low, high = (middle, high) if stoppable(middle) else (low, middle)
        assert got == pytest.approx(low, abs=1e-9)
        capped += 1
    assert capped > 500
