"""
The governor in closed loop with MuJoCo (issue 13, item 4; README R14).

The robot rides a plate (``MujocoTwin(moving_ground=True)``) whose speed is the base's: every
10 ms the command passes through the governor, whose output is the plate's velocity for the
next 10 ms (its acceleration held, as a drive would).  The governor judges MuJoCo's own state
(ideal sensing: the core's evaluation of the simulated state).  The scenario is the tip run
of ``accuracy_scenarios``: drive, then "stop now" — the command drops to zero, and the drive's
kinematic deceleration limit (``max_decel``) is above the robot's tip-over deceleration:

* ungoverned (the kinematic limits alone) a wheel lifts more than 1 cm: it tips;
* governed, no contact lifts more than 1 mm, and the stop takes at most 10 % longer than the
  fastest admissible one (braking at the limit at every speed, from the state at the
  command's drop).

And driving at 1.2 m/s while TIAGo++ reaches out with its payloads, the speed cap
(``stopping_time``) lowers the speed, the wheels staying down.
"""

from __future__ import annotations

import math
from typing import Optional

from accuracy_scenarios import load_robot, TIMESTEP, TIP_MOTIONS, TWIN_OPTIONS
import mujoco
from mujoco_sim import MujocoTwin
import numpy as np
import pytest

from tosm_monitor.core.acceleration_limits import AccelerationLimits
from tosm_monitor.governor import GovernorSettings, VelocityGovernor
from tosm_monitor.monitor import PreparedState

PERIOD = 0.01           # [s] command period (100 Hz)
REACH_START, REACH_TIME = 1.0, 1.5    # [s] the arms reach out while driving,
REACH_FRACTION = 0.6                  # this far towards ``reach_out`` (all of it with the
#                                       payloads, fast, tips TIAGo++ whatever the base does)
BRAKE_AT = 1.6          # [s] the command drops to zero
DURATION = 3.2          # [s]


class ClosedLoop:
    """Plate references from the governed (or only kinematically limited) commands."""

    def __init__(self, name: str, governed: bool, stopping_time: float = math.inf,
                 reach: Optional[str] = None, speed: Optional[float] = None):
        self.robot, self.evaluator = load_robot(name)
        posture, drive, brake = TIP_MOTIONS[name]
        self.speed = 0.9 * drive if speed is None else speed   # the tip scenario's cruise
        self.settings = GovernorSettings(
            max_velocity=(3.0, 0.0, 3.0), min_velocity=(-3.0, 0.0, -3.0),
            max_accel=(drive, 0.0, 3.0), max_decel=(-brake, 0.0, -3.0),
            stopping_time=stopping_time)
        self.brake_at = BRAKE_AT if reach is None else math.inf
        self.reach = None
        if reach is not None:         # REACH_FRACTION of the way from the posture to reach
            start = self.robot.posture(posture)
            self.reach = start + REACH_FRACTION * (self.robot.posture(reach) - start)
        self.limits = AccelerationLimits(self.evaluator)
        self.governor = VelocityGovernor(self.limits, self.settings)
        self.governed = governed
        self.q0 = self.robot.posture(posture)
        self.twin = MujocoTwin(self.robot, timestep=TIMESTEP, moving_ground=True,
                               **TWIN_OPTIONS)
        self.twin.reset(self.q0)
        self.x = self.v = self.a = 0.0
        self.next_update = 0.0
        self.heights, self.velocities, self.modes = [], [], []
        self.brake_state = None

    def command(self, t: float) -> float:
        return self.speed if t < self.brake_at else 0.0

    def joints(self, t: float):
        """Still arms, or a minimum-jerk reach from REACH_START over REACH_TIME."""
        if self.reach is None:
            return self.q0, np.zeros_like(self.q0), np.zeros_like(self.q0)
        s = min(max((t - REACH_START) / REACH_TIME, 0.0), 1.0)
        delta = self.reach - self.q0
        shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
        rate = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / REACH_TIME
        curve = (60 * s - 180 * s ** 2 + 120 * s ** 3) / REACH_TIME ** 2
        return self.q0 + shape * delta, rate * delta, curve * delta

    def _state(self):
        mujoco.mj_forward(self.twin.model, self.twin.data)
        q, dq, ddq, twist, accel, gravity = self.twin.sample()[1:7]
        state = PreparedState(0.0, q, dq, ddq, twist, accel, gravity, 0.0, 0.0)
        return state, self.evaluator.evaluate(q, dq, ddq, twist, accel, gravity)

    def __call__(self, t: float):
        if t >= self.next_update - 1e-12:
            self.next_update += PERIOD
            state, result = self._state()
            self.heights.append(float(self.twin.contact_heights().max()))
            current = np.array([self.v, 0.0, 0.0])
            command = np.array([self.command(t), 0.0, 0.0])
            if self.governed:
                step = self.governor.step(command, current, PERIOD, state, result,
                                          self.robot.config.critical_threshold, t)
                output, mode = step.velocity, step.mode
            else:
                output, mode = self.governor.kinematic(command, current, PERIOD), 'kinematic'
            if self.brake_state is None and t >= self.brake_at:
                self.brake_state = (state, self.v)
            self.a = (output[0] - self.v) / PERIOD
            self.velocities.append((t, self.v))
            self.modes.append(mode)
        x, v, a = self.x, self.v, self.a
        self.x = x + v * TIMESTEP + 0.5 * a * TIMESTEP ** 2
        self.v = v + a * TIMESTEP
        if abs(self.v) < 1e-12:
            self.v = 0.0
        return np.array([x, 0.0, 0.0]), np.array([v, 0.0, 0.0]), np.array([a, 0.0, 0.0])

    def run(self) -> 'ClosedLoop':
        self.twin.run(self.joints, DURATION, every=10 ** 6, ground=self)
        return self

    def fastest_stop(self, phi_min: float, dt: float = 1e-3) -> float:
        """Return the fastest admissible stop from the state at the drop [s] (R13)."""
        state, speed = self.brake_state
        scale, elapsed = 1.0, 0.0
        w = np.array([speed, 0.0, 0.0])
        while scale > 1e-3:
            twist = np.array(state.twist)
            twist[[0, 1, 5]] = scale * w
            admissible = self.limits.admissible_set(state.q, state.dq, state.ddq, twist,
                                                    state.accel, state.gravity, phi_min)
            scale -= min(scale, min(admissible.limit(-w), -self.settings.max_decel[0] / speed)
                         * dt)
            elapsed += dt
        return elapsed


@pytest.mark.parametrize('name', ['reference_dual_arm', 'tiago_dual'])
def test_the_governor_keeps_the_wheels_down_where_the_kinematic_limits_tip(name):
    free = ClosedLoop(name, governed=False).run()
    assert max(free.heights) > 0.01, 'ungoverned, the stop should tip the robot'
    loop = ClosedLoop(name, governed=True).run()
    lift = max(loop.heights)
    times = np.array([t for t, _ in loop.velocities])
    speeds = np.array([v for _, v in loop.velocities])
    stopped = times[(times > BRAKE_AT) & (np.abs(speeds) < 1e-6)]
    assert len(stopped), 'the governed robot should stop'
    governed = stopped[0] - BRAKE_AT
    phi_min = loop.robot.config.critical_threshold + loop.settings.margin
    fastest = loop.fastest_stop(phi_min)
    print(f'\n{name}: ungoverned lift {max(free.heights) * 1e3:.0f} mm; governed lift '
          f'{lift * 1e3:.2f} mm, stop {governed:.3f} s (fastest admissible {fastest:.3f} s), '
          f'modes {sorted(set(loop.modes))}')
    assert 'tip_over' in loop.modes
    assert lift <= 1e-3
    assert governed <= 1.1 * fastest + PERIOD


def test_driving_while_the_arms_reach_out_the_governor_lowers_the_speed():
    """
    TIAGo++ cruises at 1.2 m/s and reaches out with 2 kg: the cap keeps a 0.5 s stop.

    At home its admissible braking (φ_min 0.15) is 3.3 m/s² (cap 1.65 m/s: not limiting),
    60 % of the way to ``reach_out`` 1.6 m/s² (cap 0.79 m/s).
    """
    loop = ClosedLoop('tiago_dual', governed=True, stopping_time=0.5, reach='reach_out',
                      speed=1.2).run()
    times = np.array([t for t, _ in loop.velocities])
    speeds = np.array([v for _, v in loop.velocities])
    before = speeds[(times > 0.8) & (times < REACH_START)].min()
    after = speeds[times > REACH_START + REACH_TIME + 0.3].max()
    print(f'\nspeed before the reach {before:.3f} m/s, after {after:.3f} m/s, lift '
          f'{max(loop.heights) * 1e3:.2f} mm, modes {sorted(set(loop.modes))}')
    assert before == pytest.approx(1.2, abs=1e-6)
    assert after < 0.7 * before and 'speed_cap' in loop.modes
    assert max(loop.heights) <= 1e-3
