"""
Messages to arrays, by field name only.

rclpy messages and rosbags' deserialised objects have the same field names, so both go
through these functions; nothing here imports ROS.  Each function validates what it reads
and raises ``InputRejected`` with a short reason code and a message naming the problem.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional, Tuple

import numpy as np

__all__ = ['InputRejected', 'JointStateSample', 'OdometrySample', 'ImuSample',
           'stamp_to_nanoseconds', 'stamp_to_seconds', 'joint_state_sample',
           'odometry_sample', 'imu_sample', 'unit_quaternion']


class InputRejected(ValueError):
    """
    A message that cannot be used.

    Attributes
    ----------
    reason
        Short machine-readable code, e.g. ``non_finite`` or ``length_mismatch``.

    """

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


# NamedTuples, not dataclasses: one of each is made per message, and a NamedTuple is made
# several times faster than a frozen dataclass.
class JointStateSample(NamedTuple):
    """
    A sensor_msgs/JointState as arrays.

    Stamp [s], names, positions, velocities (None when the message has none), and the exact
    stamp [ns] (None when not from a message).
    """

    stamp: float
    names: Tuple[str, ...]
    positions: np.ndarray
    velocities: Optional[np.ndarray]
    stamp_ns: Optional[int] = None


class OdometrySample(NamedTuple):
    """A nav_msgs/Odometry's twist: stamp [s], child frame, [v; ω] [m/s, rad/s], stamp [ns]."""

    stamp: float
    child_frame_id: str
    twist: np.ndarray
    stamp_ns: Optional[int] = None


class ImuSample(NamedTuple):
    """
    A sensor_msgs/Imu.

    Stamp [s], frame, orientation (x, y, z, w) or None, linear acceleration [m/s²], stamp
    [ns], angular velocity [rad/s] or None.
    """

    stamp: float
    frame_id: str
    orientation: Optional[np.ndarray]
    linear_acceleration: np.ndarray
    stamp_ns: Optional[int] = None
    angular_velocity: Optional[np.ndarray] = None


def unit_quaternion(orientation: np.ndarray) -> Optional[np.ndarray]:
    """
    Return the quaternion (x, y, z, w) normalised, or None if it is no rotation.

    None when its norm is not finite or below 1e-6 (``imu_sample`` rejects it then).
    """
    norm = float(np.linalg.norm(orientation))
    if not math.isfinite(norm) or norm < 1e-6:
        return None
    return orientation / norm


def stamp_to_seconds(stamp: Any) -> float:
    """Return a builtin_interfaces/Time as seconds [s]."""
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_to_nanoseconds(stamp: Any) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds [ns]."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


_FLOAT64 = np.dtype(float)
MAX_RATE = 1e3
"""[rad/s, m/s] A joint velocity, twist component or gyro rate beyond this is no robot's
(``implausible``): finite, but its differences would overflow the estimators."""
MAX_ACCELERATION = 1e4
"""[m/s²] The same of an accelerometer (1000 g; shocks of a dropped IMU reach ~100 g)."""


def _bounded(values: np.ndarray, bound: float, what: str) -> None:
    """Raise ``implausible`` if a finite value of ``values`` exceeds ``bound`` in size."""
    if len(values) and float(np.abs(values).max()) > bound:
        raise InputRejected('implausible', f'{what} {values.tolist()} exceeds ±{bound:g}')


def _floats(values: Any) -> np.ndarray:
    if type(values) is np.ndarray and values.dtype == _FLOAT64 and values.ndim == 1:
        return values                  # rosbags' arrays: as they are (half the time)
    return np.asarray(values, dtype=float).reshape(-1)


def _all_finite(values: np.ndarray) -> bool:
    """Return True if no value is NaN or inf."""
    # A finite sum proves every term finite (inf or NaN would propagate); only when it is
    # not (or the sum overflowed) is the exact check needed.  Several times faster on a
    # JointState's few values than np.isfinite(values).all().
    return math.isfinite(sum(values.tolist())) or bool(np.isfinite(values).all())


def joint_state_sample(msg: Any) -> JointStateSample:
    """
    Read a sensor_msgs/JointState.

    Raises
    ------
    InputRejected
        ``length_mismatch`` (position or velocity length differs from name's),
        ``duplicate_joint``, ``non_finite`` (NaN or inf in a position or velocity),
        ``empty``, ``implausible`` (a velocity beyond ``MAX_RATE``).

    """
    names = tuple(msg.name)
    positions = _floats(msg.position)
    velocities = _floats(msg.velocity)
    if not names:
        raise InputRejected('empty', 'JointState has no joints')
    if len(positions) != len(names):
        raise InputRejected('length_mismatch', f'JointState has {len(names)} names but '
                            f'{len(positions)} positions')
    if len(velocities) not in (0, len(names)):
        raise InputRejected('length_mismatch', f'JointState has {len(names)} names but '
                            f'{len(velocities)} velocities')
    if len(set(names)) != len(names):
        raise InputRejected('duplicate_joint', f'JointState names a joint twice: {names}')
    # One finite sum proves every value finite (see _all_finite); else find the culprit.
    if not math.isfinite(sum(positions.tolist()) + sum(velocities.tolist())):
        for label, values in (('position', positions), ('velocity', velocities)):
            if not _all_finite(values):
                bad = ~np.isfinite(values)
                joint = names[int(np.argmax(bad))]
                raise InputRejected('non_finite', f'JointState {label} of {joint!r} is '
                                    f'{values[bad][0]}')
    _bounded(velocities, MAX_RATE, 'JointState velocity')
    stamp = msg.header.stamp
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)     # stamp_to_*, inlined: per message
    return JointStateSample(sec + nanosec * 1e-9, names, positions,
                            velocities if len(velocities) else None,
                            sec * 1_000_000_000 + nanosec)


def odometry_sample(msg: Any) -> OdometrySample:
    """
    Read the twist of a nav_msgs/Odometry (expressed in its child frame).

    Raises
    ------
    InputRejected
        ``non_finite`` if a twist component is NaN or inf, ``implausible`` beyond
        ``MAX_RATE``.

    """
    linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
    twist = np.array([linear.x, linear.y, linear.z, angular.x, angular.y, angular.z],
                     dtype=float)
    if not np.isfinite(twist).all():
        raise InputRejected('non_finite', f'Odometry twist is not finite: {twist.tolist()}')
    _bounded(twist, MAX_RATE, 'Odometry twist')
    stamp = msg.header.stamp
    return OdometrySample(stamp_to_seconds(stamp), str(msg.child_frame_id), twist,
                          stamp_to_nanoseconds(stamp))


def imu_sample(msg: Any) -> ImuSample:
    """
    Read a sensor_msgs/Imu.

    The orientation or the angular velocity is None when its covariance[0] is -1 (REP-145).

    Raises
    ------
    InputRejected
        ``non_finite`` if the acceleration or a used orientation or rate is NaN or inf,
        ``implausible`` beyond ``MAX_ACCELERATION`` or ``MAX_RATE``.

    """
    acc = msg.linear_acceleration
    accel = np.array([acc.x, acc.y, acc.z], dtype=float)
    if not np.isfinite(accel).all():
        raise InputRejected('non_finite', f'Imu acceleration is not finite: {accel.tolist()}')
    _bounded(accel, MAX_ACCELERATION, 'Imu acceleration')
    orientation = None
    if float(msg.orientation_covariance[0]) != -1.0:
        o = msg.orientation
        given = np.array([o.x, o.y, o.z, o.w], dtype=float)
        orientation = unit_quaternion(given)
        if orientation is None:
            raise InputRejected('non_finite', f'Imu orientation is not a rotation: '
                                f'{given.tolist()}')
    rate = None
    if float(msg.angular_velocity_covariance[0]) != -1.0:
        w = msg.angular_velocity
        rate = np.array([w.x, w.y, w.z], dtype=float)
        if not np.isfinite(rate).all():
            raise InputRejected('non_finite', f'Imu angular velocity is not finite: '
                                f'{rate.tolist()}')
        _bounded(rate, MAX_RATE, 'Imu angular velocity')
    stamp = msg.header.stamp
    return ImuSample(stamp_to_seconds(stamp), str(msg.header.frame_id), orientation, accel,
                     stamp_to_nanoseconds(stamp), rate)
