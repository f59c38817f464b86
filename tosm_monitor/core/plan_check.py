"""
The plan check: the margins a planned arm trajectory will have, before it runs (R15).

Pure numpy + Pinocchio, no ROS.  A trajectory (trajectory_msgs/JointTrajectory's content:
joint names, points with ``time_from_start``, positions and, optionally, velocities and
accelerations) is resampled every ``dt`` as a piecewise quintic in time through its points:
positions, velocities and accelerations match the points where the plan gives them; where it
does not, velocities are central differences of the positions (zero at the ends, a plan
starts and ends at rest) and accelerations central differences of the velocities.  Joints
the plan does not name hold their current positions, at rest.  Every sample is evaluated by
the core with the platform's current twist, acceleration and gravity (held over the plan)
and the payloads of the evaluator.

Hand-written (numpy has no spline, and SciPy is not a dependency): one 3 × 3 solve per
segment shape, vectorised over segments and joints.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult

__all__ = ['PLAN_NAMES', 'PLAN_TOPICS', 'PlannedMargin', 'check_plan', 'sample_plan',
           'trajectory_arrays']

PLAN_TOPICS = 'plan_topics'
"""The node's parameter naming the JointTrajectory topics it checks."""
PLAN_NAMES = ('margin', 'time', 'critical_axis', 'critical_time', 'duration', 'samples')
"""Names of ``~/planned_margin``'s values: min φ [-], its time from now [s], its axis
(1-based), the first time at or below the critical threshold from now [s] (NaN: none), the
plan's length [s], the samples evaluated."""

_QUINTIC = np.linalg.inv(np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]]))


@dataclass(frozen=True)
class PlannedMargin:
    """
    The margins of a planned trajectory.

    Attributes
    ----------
    times
        (N,) sample times from the trajectory's start (``time_from_start``) [s]; the way
        from the current state to the first point is the controller's, not judged.
    result
        The core's batch result at those samples.
    margin
        min φ over the plan [-].
    time
        When it occurs (``time_from_start``) [s].
    axis
        Its critical axis (0-based).
    critical_time
        The first sample time with φ <= ``critical`` [s], or NaN.
    duration
        The last point's ``time_from_start`` [s].

    """

    times: np.ndarray
    result: StabilityResult
    margin: float
    time: float
    axis: int
    critical_time: float
    duration: float


def _central(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Return derivative estimates at the points: central differences, zero at both ends."""
    out = np.zeros_like(values)
    if len(times) > 2:
        out[1:-1] = (values[2:] - values[:-2]) / (times[2:] - times[:-2])[:, None]
    return out


def sample_plan(times: Sequence[float], positions: Sequence[Sequence[float]],
                velocities: Optional[Sequence[Sequence[float]]] = None,
                accelerations: Optional[Sequence[Sequence[float]]] = None,
                dt: float = 0.02) -> tuple:
    """
    Return a trajectory (K points, J joints) resampled every ``dt`` [s], points included.

    Returns (t (N,), q (N, J), q̇ (N, J), q̈ (N, J)) of the piecewise quintic (module
    docstring).

    Raises
    ------
    ValueError
        Fewer than one point, times not increasing, or shapes that do not match.

    """
    t = np.asarray(times, dtype=float)
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or len(t) != len(p) or len(t) < 1:
        raise ValueError(f'positions must be (points, joints) with one time per point, got '
                         f'{p.shape} and {t.shape}')
    if not (np.isfinite(t).all() and np.isfinite(p).all()):
        raise ValueError('non-finite time or position in the plan')
    if len(t) > 1 and not np.all(np.diff(t) > 0.0):
        raise ValueError('time_from_start must increase from point to point')
    v = _central(p, t) if velocities is None else np.asarray(velocities, dtype=float)
    a = _central(v, t) if accelerations is None else np.asarray(accelerations, dtype=float)
    if v.shape != p.shape or a.shape != p.shape:
        raise ValueError("velocities and accelerations must have the positions' shape")
    if len(t) == 1:
        return t.copy(), p.copy(), v.copy(), a.copy()
    h = np.diff(t)[:, None]                                   # (K-1, 1)
    c0, c1, c2 = p[:-1], h * v[:-1], 0.5 * h * h * a[:-1]
    residual = np.stack([p[1:] - (c0 + c1 + c2), h * v[1:] - (c1 + 2.0 * c2),
                         h * h * a[1:] - 2.0 * c2])          # (3, K-1, J)
    c3, c4, c5 = np.einsum('ij,jkl->ikl', _QUINTIC, residual)
    count = max(2, int(math.ceil((t[-1] - t[0]) / dt - 1e-9)) + 1)   # 0.6 s ≈ 0.600…01 s
    samples = np.union1d(np.linspace(t[0], t[-1], count), t)
    segment = np.clip(np.searchsorted(t, samples, side='right') - 1, 0, len(t) - 2)
    span = h[segment]
    s = ((samples - t[segment]) / span[:, 0])[:, None]
    k = segment
    q = c0[k] + s * (c1[k] + s * (c2[k] + s * (c3[k] + s * (c4[k] + s * c5[k]))))
    dq = (c1[k] + s * (2 * c2[k] + s * (3 * c3[k] + s * (4 * c4[k] + s * 5 * c5[k])))) / span
    ddq = (2 * c2[k] + s * (6 * c3[k] + s * (12 * c4[k] + s * 20 * c5[k]))) / span ** 2
    return samples, q, dq, ddq


def check_plan(evaluator: StabilityEvaluator, joint_names: Sequence[str],
               times: Sequence[float], positions, velocities=None, accelerations=None,
               current_q: Optional[np.ndarray] = None, twist=None, accel=None, gravity=None,
               critical: float = 0.1, dt: float = 0.02) -> PlannedMargin:
    """
    Return the margins of a planned trajectory of some of the monitored joints.

    ``joint_names`` name the trajectory's columns; each must be a monitored joint (others:
    ValueError).  ``current_q`` (monitored order) holds the joints the plan does not name
    (default: every monitored joint at 0); ``twist``, ``accel``, ``gravity`` the platform's
    current motion, held over the plan.
    """
    robot = evaluator.robot
    unknown = [name for name in joint_names if name not in robot.joint_names]
    if unknown:
        raise ValueError(f'the plan moves joints the robot does not monitor: {unknown}')
    samples, q_plan, dq_plan, ddq_plan = sample_plan(times, positions, velocities,
                                                     accelerations, dt)
    columns = [robot.joint_names.index(name) for name in joint_names]
    base = (np.zeros(robot.n_joints) if current_q is None
            else np.asarray(current_q, dtype=float))
    count = len(samples)
    q = np.tile(base, (count, 1))
    dq, ddq = np.zeros_like(q), np.zeros_like(q)
    q[:, columns], dq[:, columns], ddq[:, columns] = q_plan, dq_plan, ddq_plan
    result = evaluator.evaluate_batch(
        q, dq, ddq, None if twist is None else np.tile(twist, (count, 1)),
        None if accel is None else np.tile(accel, (count, 1)), gravity)
    if not np.asarray(result.valid).all():
        raise ValueError('the plan gives a non-finite state')
    worst = int(np.argmin(result.margin))
    below = np.flatnonzero(result.margin <= critical)
    return PlannedMargin(samples, result, float(result.margin[worst]), float(samples[worst]),
                         int(result.critical_axis[worst]),
                         float(samples[below[0]]) if len(below) else math.nan,
                         float(samples[-1]))


def trajectory_arrays(msg) -> tuple:
    """
    Return (joint_names, times, positions, velocities, accelerations) of a JointTrajectory.

    By field name, so rclpy and rosbags messages alike; velocities or accelerations are
    None unless every point has one per joint (the plan check then estimates them).
    """
    names = list(msg.joint_names)
    points = list(msg.points)
    times = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points]
    positions = [list(p.positions) for p in points]

    def complete(field: str):
        rows = [list(getattr(p, field)) for p in points]
        return rows if rows and all(len(r) == len(names) for r in rows) else None
    return names, times, positions, complete('velocities'), complete('accelerations')
