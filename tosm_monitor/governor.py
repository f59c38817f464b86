"""
The velocity governor: commanded base velocities kept inside the admissible set (R14).

Pure numpy + Pinocchio, no ROS; ``governor_node`` is its ROS adapter.  Velocities are the
planar twist (v_x, v_y, ω_z) of the base frame [m/s, m/s, rad/s], as in geometry_msgs/Twist.

Each step, from the current velocity w (the last output: open loop; or the odometry: closed
loop) towards the command c over the step dt [s]:

1. the kinematic limits, nav2_velocity_smoother's: c clamped to [min_velocity,
   max_velocity]; the change Δ = c - w scaled by η (its direction kept) so that every axis's
   rate stays within max_accel (speeding up) or max_decel (slowing down or reversing);
2. the tip-over limit (R13): the acceleration Δ/dt (Δ towards the capped target of step 3)
   must lie in the admissible set at φ_min =
   critical threshold + ``margin``: Δ scaled by f = min(1, s_max dt), s_max the largest
   admissible scaling along Δ [1/s].  If no acceleration along Δ is admissible (the state is
   below φ_min at zero acceleration), the base brakes along -w at the smallest admissible
   rate, or at ``failsafe_deceleration`` if none is;
3. the speed cap, applied to the target of step 1 before step 2: the target scaled by the
   largest λ <= 1 (v and ω together, the path kept) from which a stop with its curvature
   kept at the admissible rate (R13) takes no longer than ``stopping_time``, so that the
   robot can always stop without φ dropping below φ_min (judged with the joints' current
   velocities, without the accelerations of the moment).  With its arms out the admissible
   deceleration falls, and so does the speed; step 2 then limits the change towards the
   capped target, so that a falling cap is approached at an admissible deceleration.

The state it judges is the monitor's latest (q, q̇, q̈, gravity, platform acceleration),
with its twist's planar part replaced by the velocity judged.  Without a fresh state
(``stale``) it fails safe: ``stop`` ramps to zero at ``failsafe_deceleration``; ``hold`` keeps
the last admissible set for ``hold_time`` [s], then stops.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from tosm_monitor.core.acceleration_limits import (AccelerationLimits, AdmissibleSet, PLANAR,
                                                   stoppable_scale)
from tosm_monitor.core.stability import StabilityResult
from tosm_monitor.monitor import PreparedState

__all__ = ['GOVERNOR_PARAMETERS', 'GovernorSettings', 'GovernorStep', 'VelocityGovernor',
           'nav2_limits']

FAILSAFE_MODES = ('stop', 'hold')


GOVERNOR_PARAMETERS = {   # name: (default, description, read-only)
    'enabled': (True, 'govern the commands; false passes them through unchanged', False),
    'stamped': (False, 'cmd_vel and cmd_vel_governed are TwistStamped (nav2: '
                'enable_stamped_cmd_vel)', True),
    'feedback': ('OPEN_LOOP', 'OPEN_LOOP: the current velocity is the last output; '
                 "CLOSED_LOOP: the monitor's odometry twist", True),
    'margin': (0.05, "φ_min = the monitor's critical threshold + margin [-]", False),
    'stopping_time': (2.0, 'speed cap: a stop at the admissible deceleration takes at most '
                      'this [s]', False),
    'max_velocity': ([0.5, 0.0, 2.5], '[x, y, θ] upper velocity bounds [m/s, rad/s]', False),
    'min_velocity': ([-0.5, 0.0, -2.5], '[x, y, θ] lower velocity bounds [m/s, rad/s]', False),
    'max_accel': ([2.5, 0.0, 3.2], '[x, y, θ] kinematic acceleration limits [m/s², rad/s²]',
                  False),
    'max_decel': ([-2.5, 0.0, -3.2], '[x, y, θ] kinematic deceleration limits, negative '
                  '[m/s², rad/s²]', False),
    'velocity_timeout': (1.0, 'without a command for this, ramp to zero [s]', False),
    'scale_velocities': (True, 'kinematic limits: scale every axis of a change by the most '
                         "limited axis's factor (the path kept); false limits each axis on "
                         "its own (nav2's default). The tip-over limit and the speed cap "
                         'always scale v and ω together', False),
    'smoothing_frequency': (50.0, 'watchdog rate: fail-safe and timeout ramps [Hz]', True),
    'failsafe': ('stop', "stale monitor: 'stop' ramps to zero at failsafe_deceleration, "
                 "'hold' keeps the last limits for hold_time, then stops", False),
    'failsafe_deceleration': (1.0, 'rate of the fail-safe stop [m/s², rad/s²]', False),
    'hold_time': (0.5, "'hold': how long the last limits are used [s]", False),
    'diagnostics_period': (1.0, 'period of the /diagnostics status [s]', True),
    'nav2_smoother': ('', "a running nav2 velocity_smoother's node name: its max_accel / "
                      "max_decel are set to the admissible limits (within this node's own) "
                      "every nav2_period; '' = off", True),
    'nav2_period': (0.2, 'period of the nav2 parameter push [s]', True),
}
"""The parameters of the node ``tosm_governor`` (``governor_node``), with descriptors."""


@dataclass(frozen=True)
class GovernorSettings:
    """
    The governor's limits (nav2_velocity_smoother's names where they mean the same).

    Attributes
    ----------
    margin
        φ_min = critical threshold + margin [-].
    stopping_time
        The robot must be able to stop within this at the admissible rate [s] (inf: no
        speed cap).
    max_velocity, min_velocity
        (x, y, θ) bounds of the output [m/s, m/s, rad/s]; min negative.
    max_accel, max_decel
        (x, y, θ) kinematic rate limits [m/s², m/s², rad/s²]; max_decel negative.
    failsafe
        'stop' or 'hold' when the monitor's state is stale.
    failsafe_deceleration
        Rate of the fail-safe stop [m/s²] (yaw: the same in rad/s²).
    hold_time
        'hold': how long the last admissible set is used [s].
    scale_velocities
        Kinematic limits: every axis of a change scaled by the most limited one's factor
        (True, the path kept) or each axis limited on its own (False, nav2's default).

    """

    margin: float = 0.05
    stopping_time: float = 2.0
    max_velocity: Tuple[float, float, float] = (0.5, 0.0, 2.5)
    min_velocity: Tuple[float, float, float] = (-0.5, 0.0, -2.5)
    max_accel: Tuple[float, float, float] = (2.5, 0.0, 3.2)
    max_decel: Tuple[float, float, float] = (-2.5, 0.0, -3.2)
    failsafe: str = 'stop'
    failsafe_deceleration: float = 1.0
    hold_time: float = 0.5
    scale_velocities: bool = True

    def __post_init__(self):
        """Check the values (ValueError naming the culprit)."""
        if self.failsafe not in FAILSAFE_MODES:
            raise ValueError(f'failsafe must be one of {FAILSAFE_MODES}, got {self.failsafe!r}')
        for name in ('max_velocity', 'min_velocity', 'max_accel', 'max_decel'):
            if len(getattr(self, name)) != 3:
                raise ValueError(f'{name} must have 3 values (x, y, θ)')
        if any(lo > hi for lo, hi in zip(self.min_velocity, self.max_velocity)):
            raise ValueError('min_velocity must not exceed max_velocity')
        if any(a < 0.0 for a in self.max_accel) or any(d > 0.0 for d in self.max_decel):
            raise ValueError('max_accel must be >= 0 and max_decel <= 0')
        if not (self.stopping_time > 0.0 and self.failsafe_deceleration > 0.0
                and self.hold_time >= 0.0):
            raise ValueError('stopping_time and failsafe_deceleration must be > 0, '
                             'hold_time >= 0')


class GovernorStep(NamedTuple):
    """
    One step's result.

    Attributes
    ----------
    velocity
        (3,) the output (v_x, v_y, ω_z).
    mode
        'free' (the command passes the limits), 'kinematic' (nav2 limits), 'tip_over'
        (the admissible acceleration), 'speed_cap', 'braking' (below φ_min at zero
        acceleration), 'hold', 'failsafe_stop'.
    accel_fraction
        f of step 2 [-] (1: not limited).
    speed_scale
        λ of step 3 [-] (1: not capped).

    """

    velocity: np.ndarray
    mode: str
    accel_fraction: float
    speed_scale: float


class VelocityGovernor:
    """
    Govern base velocity commands (module docstring, README R14).

    Parameters
    ----------
    limits
        The admissible-acceleration calculator of the monitored robot.
    settings
        The limits.

    """

    def __init__(self, limits: AccelerationLimits, settings: GovernorSettings):
        self.limits = limits
        self.settings = settings
        self._held: Optional[Tuple[AdmissibleSet, PreparedState]] = None
        self._held_since: Optional[float] = None

    # -- the steps -----------------------------------------------------------------------------

    def kinematic(self, command: np.ndarray, current: np.ndarray, dt: float) -> np.ndarray:
        """Step 1: the command within nav2's velocity and acceleration limits."""
        s = self.settings
        command = np.clip(command, s.min_velocity, s.max_velocity)
        change = command - current
        factors = [1.0, 1.0, 1.0]
        for axis in range(3):
            if change[axis] == 0.0:
                continue
            speeding_up = abs(command[axis]) > abs(current[axis]) and (
                command[axis] * current[axis] >= 0.0)
            rate = s.max_accel[axis] if speeding_up else -s.max_decel[axis]
            allowed = rate * dt
            if abs(change[axis]) > allowed:
                factors[axis] = allowed / abs(change[axis])
        if s.scale_velocities:
            return current + min(factors) * change
        return current + np.array(factors) * change

    def admissible(self, state: PreparedState, result: StabilityResult, critical: float
                   ) -> AdmissibleSet:
        """Return the admissible set of the monitor's state at φ_min (R13)."""
        return self.limits.from_result(state.q, result, state.accel,
                                       critical + self.settings.margin)

    def step(self, command: Sequence[float], current: Sequence[float], dt: float,
             state: Optional[PreparedState], result: Optional[StabilityResult],
             critical: float, now: float, stale: bool = False) -> GovernorStep:
        """
        Return the output velocity for one step.

        Parameters
        ----------
        command, current
            (3,) commanded and current (v_x, v_y, ω_z) [m/s, m/s, rad/s].
        dt
            The step [s], > 0.
        state, result
            The monitor's latest state and its core result (None: none yet).
        critical
            The critical threshold [-].
        now
            Time [s] (for ``hold``).
        stale
            The monitor's state is stale (fail safe).

        """
        command = np.asarray(command, dtype=float)
        current = np.asarray(current, dtype=float)
        if state is None or result is None or stale:
            return self._failsafe(command, current, dt, now)
        admissible = self.admissible(state, result, critical)
        self._held, self._held_since = (admissible, state), None
        return self._governed(command, current, dt, admissible, state)

    def _governed(self, command: np.ndarray, current: np.ndarray, dt: float,
                  admissible: AdmissibleSet, state: PreparedState,
                  mode_if_free: str = 'free') -> GovernorStep:
        clipped = np.clip(command, self.settings.min_velocity, self.settings.max_velocity)
        target = self.kinematic(command, current, dt)
        # plain floats: numpy's allclose / any cost tens of µs on 3 values
        passes = max(abs(a - b) for a, b in zip(target.tolist(), clipped.tolist())) <= 1e-12
        mode = mode_if_free if passes else 'kinematic'
        # The speed cap on the target, then the admissible acceleration on the change: a
        # cap that falls (arms reaching out) is approached at an admissible deceleration.
        scale = self._speed_scale(target, state, admissible)
        if scale < 1.0:
            target = scale * target
            mode = 'speed_cap'
        change = target - current
        fraction = 1.0
        if any(change.tolist()):
            interval = admissible.interval(change)
            if interval.empty or interval.low * dt > 1.0:
                return self._brake_below(current, dt, admissible)
            fraction = min(1.0, interval.high * dt)
            if interval.low > 0.0:              # at least this much is needed: give it
                fraction = max(fraction, interval.low * dt)
            if fraction < 1.0:
                mode = 'tip_over'
        return GovernorStep(current + fraction * change, mode, fraction, scale)

    def _brake_below(self, current: np.ndarray, dt: float, admissible: AdmissibleSet
                     ) -> GovernorStep:
        """Below φ_min at zero acceleration: brake along -w (curvature kept)."""
        if not any(current.tolist()):
            return GovernorStep(np.zeros(3), 'braking', 0.0, 1.0)
        interval = admissible.interval(-current)
        if interval.empty:
            rate = self._failsafe_rate(current)
        else:
            rate = max(interval.low, min(interval.high, self._failsafe_rate(current)))
        return GovernorStep(current * max(0.0, 1.0 - rate * dt), 'braking', 0.0, 1.0)

    def _failsafe_rate(self, current: np.ndarray) -> float:
        """Scale rate [1/s] of a stop at ``failsafe_deceleration``, curvature kept."""
        speed = math.hypot(current[0], current[1])
        size = speed if speed > 0.0 else abs(current[2])
        return self.settings.failsafe_deceleration / size if size > 0.0 else math.inf

    def _failsafe(self, command: np.ndarray, current: np.ndarray, dt: float, now: float
                  ) -> GovernorStep:
        s = self.settings
        if s.failsafe == 'hold' and self._held is not None:
            if self._held_since is None:
                self._held_since = now
            if now - self._held_since <= s.hold_time:
                admissible, state = self._held
                return self._governed(command, current, dt, admissible, state, 'hold')._replace(
                    mode='hold')
        rate = self._failsafe_rate(current)
        velocity = current * max(0.0, 1.0 - rate * dt) if math.isfinite(rate) else np.zeros(3)
        return GovernorStep(velocity, 'failsafe_stop', 0.0, 1.0)

    def _speed_scale(self, target: np.ndarray, state: PreparedState,
                     admissible: AdmissibleSet) -> float:
        """
        Step 3: the largest λ <= 1 from which a stop at the admissible rate takes <= T.

        The stop from λ c (c the target, planar twist alone) brakes along -c at a rate s
        and passes through the twists μ c, μ from λ to 0: admissible when s (-c) is at
        every μ (``stop_rate`` over [0, λ], φ_i(μ) exact from ``twist_quadratic``).  It is
        judged with the joints' current velocities but without the accelerations of the
        moment (the joints' and the platform's out-of-plane ones): they last milliseconds,
        a stop a good part of a second, and with them the cap would follow every servo
        transient.  The rate falls as λ grows; the largest λ that still stops in time is
        found in closed form on the quadratics (``stoppable_scale``).
        """
        if not math.isfinite(self.settings.stopping_time) or not any(target.tolist()):
            return 1.0
        twist = np.zeros(6)
        twist[list(PLANAR)] = target
        limits = self.limits
        coefficients = limits.twist_quadratic(state.q, state.dq, None, twist, None,
                                              state.gravity)
        rates = admissible.gains @ -target
        needed = 1.0 / self.settings.stopping_time            # [1/s]

        return stoppable_scale(coefficients, rates, admissible.phi_min, needed)


NAV2_FLOOR = 0.01    # [m/s², rad/s²] nav2's smoother refuses a zero max_accel / max_decel


def nav2_limits(admissible: AdmissibleSet, settings: GovernorSettings
                ) -> Tuple[List[float], List[float]]:
    """
    Return nav2 velocity_smoother's (max_accel, max_decel) [x, y, θ] for an admissible set.

    nav2 applies one acceleration and one deceleration per axis whatever the direction of
    travel, so each is the smaller of the admissible limits along +axis and -axis (R13),
    within the governor's own ``max_accel`` / ``max_decel``; at least NAV2_FLOOR (a
    smoother cannot be told "no acceleration at all"; the governor itself can).
    """
    accel, decel = [], []
    for axis in range(3):
        direction = np.zeros(3)
        direction[axis] = 1.0
        both = min(admissible.limit(direction), admissible.limit(-direction))
        accel.append(max(NAV2_FLOOR, min(both, settings.max_accel[axis])))
        decel.append(-max(NAV2_FLOOR, min(both, -settings.max_decel[axis])))
    return accel, decel
