"""
sensor_msgs/JointState, nav_msgs/Odometry and sensor_msgs/Imu decoded in bulk from CDR bytes.

A replay spends most of its reading time deserialising messages one by one.  Messages of one
publisher share one byte layout — the same frame_id, joint names and array lengths put every
field at the same offset — so a batch is grouped by layout, the layout of each group is parsed
once from its first message, and the stamps and numbers of the whole group are strided views
of one (messages, bytes) array.  Written by hand because rosbags, like rclpy, deserialises one
message at a time; the result is what rosbags gives (``test/test_cdr_bulk.py`` compares every
message of every bundled and generated bag).  Odometry and Imu are strings (frames) then a
fixed number of float64s; their checks run per group, and a message that fails one is
converted by the conversions' own function from a light stand-in of it, so rejections are
the conversions' exactly.

CDR here is XCDR1 little endian (the encapsulation ROS 2 writes on x86 and ARM: ``00 01``);
a message in another encapsulation or whose bytes do not parse is left to rosbags (``None``
in the result).
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.conversions import (imu_sample, ImuSample, InputRejected,
                                      joint_state_sample, JointStateSample, MAX_ACCELERATION,
                                      MAX_RATE, odometry_sample, OdometrySample,
                                      unit_quaternion)

__all__ = ['BulkJointState', 'decode_joint_states', 'imu_samples', 'joint_state_samples',
           'odometry_samples']

_LITTLE = b'\x00\x01'                  # CDR_LE encapsulation identifier


class _Stamp:
    __slots__ = ('sec', 'nanosec')

    def __init__(self, sec: int, nanosec: int):
        self.sec, self.nanosec = sec, nanosec


class _Header:
    __slots__ = ('stamp', 'frame_id')

    def __init__(self, stamp: _Stamp, frame_id: str):
        self.stamp, self.frame_id = stamp, frame_id


class BulkJointState:
    """
    A decoded JointState: the attributes of rosbags' message that the conversions read.

    ``position``, ``velocity`` and ``effort`` are float64 rows of the group's arrays [rad,
    rad/s, N·m or m, m/s, N]; ``name`` is shared by the group.
    """

    __slots__ = ('header', 'name', 'position', 'velocity', 'effort')

    def __init__(self, header: _Header, name: List[str], position: np.ndarray,
                 velocity: np.ndarray, effort: np.ndarray):
        self.header, self.name = header, name
        self.position, self.velocity, self.effort = position, velocity, effort


_BODY = 4                              # the encapsulation header's bytes


def _aligned(offset: int, size: int) -> int:
    """Return ``offset`` aligned to ``size`` (CDR aligns from the end of the 4-byte header)."""
    return _BODY + (offset - _BODY + size - 1) // size * size


def _uint32(data: bytes, offset: int) -> Tuple[int, int]:
    offset = _aligned(offset, 4)
    return struct.unpack_from('<I', data, offset)[0], offset + 4


def _string(data: bytes, offset: int) -> Tuple[str, int]:
    length, offset = _uint32(data, offset)
    if length < 1 or offset + length > len(data) or data[offset + length - 1] != 0:
        raise ValueError('not a CDR string')
    return data[offset:offset + length - 1].decode('utf-8'), offset + length


class _Layout:
    """Where one JointState layout's fields are: offsets into the bytes (header included)."""

    def __init__(self, data: bytes):
        self.frame_id, offset = _string(data, _BODY + 8)
        count, offset = _uint32(data, offset)
        if count > len(data):
            raise ValueError('name count beyond the message')
        self.name = []
        for _ in range(count):
            text, offset = _string(data, offset)
            self.name.append(text)
        self.arrays = []          # (start, count) of position, velocity, effort
        self.counts = []          # (offset, count) of the velocity's and effort's counts
        for field in range(3):
            count, offset = _uint32(data, offset)
            if field:
                self.counts.append((offset - 4, count))
            if count:
                offset = _aligned(offset, 8)
            if offset + 8 * count > len(data):
                raise ValueError('array beyond the message')
            self.arrays.append((offset, count))
            offset += 8 * count
        if offset != len(data):
            raise ValueError('bytes after the message')
        self.prefix = data[12:self.arrays[0][0]]     # frame_id, names, position count
        # the counts as their bytes: compared without unpacking them (``fits``)
        self._count_bytes = [(offset, offset + 4, struct.pack('<I', count))
                             for offset, count in self.counts]

    def fits(self, data: bytes) -> bool:
        """Return True if ``data`` (of this layout's length) has this layout."""
        if not data.startswith(self.prefix, 12):
            return False
        for begin, end, count in self._count_bytes:
            if data[begin:end] != count:
                return False
        return True


class _FixedLayout:
    """
    A layout of ``strings`` strings after the stamp, then ``doubles`` float64s (aligned).

    ``strings`` holds the texts (frame ids); ``arrays`` the one float block, as ``_Layout``'s.
    """

    def __init__(self, data: bytes, strings: int, doubles: int):
        offset = _BODY + 8
        self.strings = []
        for _ in range(strings):
            text, offset = _string(data, offset)
            self.strings.append(text)
        start = _aligned(offset, 8)
        if start + 8 * doubles != len(data):
            raise ValueError('not the fixed layout')
        self.arrays = [(start, doubles)]
        self.prefix = data[12:start]

    def fits(self, data: bytes) -> bool:
        """Return True if ``data`` (of this layout's length) has this layout."""
        return data.startswith(self.prefix, 12)


def _groups(raws: Sequence[bytes], parse: Callable[[bytes], Any] = _Layout) -> list:
    """
    Return (layout, message indices, secs, nanosecs, float arrays) per layout of ``raws``.

    ``parse`` makes a layout from one message's bytes (ValueError if they have none); the
    arrays are those of the layout's ``arrays`` (JointState: position, velocity, effort).
    """
    groups: Dict[int, Tuple[_Layout, List[int]]] = {}      # id(layout) -> its messages
    layouts: Dict[int, List[_Layout]] = {}                  # message length -> layouts
    for k, raw in enumerate(raws):
        if len(raw) < 16 or raw[:2] != _LITTLE:
            continue
        data = bytes(raw)
        layout = None
        for known in layouts.get(len(data), ()):
            if known.fits(data):
                layout = known
                break
        if layout is None:
            try:
                layout = parse(data)
            except (ValueError, struct.error, UnicodeDecodeError):
                continue
            layouts.setdefault(len(data), []).append(layout)
        group = groups.get(id(layout))
        if group is None:
            groups[id(layout)] = (layout, [k])
        else:
            group[1].append(k)
    decoded = []
    for layout, members in groups.values():
        block = np.frombuffer(b''.join(bytes(raws[k]) for k in members),
                              dtype=np.uint8).reshape(len(members), -1)
        secs = block[:, 4:8].copy().view('<i4').ravel().tolist()
        nanosecs = block[:, 8:12].copy().view('<u4').ravel().tolist()
        arrays = [block[:, start:start + 8 * count].copy().view('<f8') if count
                  else np.zeros((len(members), 0)) for start, count in layout.arrays]
        decoded.append((layout, members, secs, nanosecs, arrays))
    return decoded


def decode_joint_states(raws: Sequence[bytes]) -> List[Optional[BulkJointState]]:
    """
    Decode JointState CDR byte strings; None where rosbags must (see the module docstring).

    Parameters
    ----------
    raws
        Serialised sensor_msgs/msg/JointState messages (CDR with its 4-byte header).

    """
    out: List[Optional[BulkJointState]] = [None] * len(raws)
    for layout, members, secs, nanosecs, arrays in _groups(raws):
        frame_id, name = layout.frame_id, layout.name
        for row, k in enumerate(members):
            out[k] = BulkJointState(_Header(_Stamp(secs[row], nanosecs[row]), frame_id), name,
                                    arrays[0][row], arrays[1][row], arrays[2][row])
    return out


def _one_by_one(convert: Callable[[Any], Any], msg: Any) -> Tuple[Any, Any]:
    """Return (``msg``, its conversion or the ``InputRejected`` the conversion raises)."""
    try:
        return msg, convert(msg)
    except InputRejected as error:
        return msg, error


def joint_state_samples(raws: Sequence[bytes]) -> List[Optional[Tuple[Any, Any]]]:
    """
    Decode JointStates straight to ``conversions.joint_state_sample``'s result, in bulk.

    Returns, per message, (the decoded message, its ``JointStateSample``) — the message is
    None when the sample passed every check — or (the message, the ``InputRejected`` that
    ``joint_state_sample`` raises for it), or None where rosbags must decode it.  The checks
    of ``joint_state_sample`` run once per layout (names, lengths, duplicates) and once per
    group on all its values (finite, velocity bound); a message that fails one is converted
    by ``joint_state_sample`` itself, for its exact rejection.
    """
    out: List[Optional[Tuple[Any, Any]]] = [None] * len(raws)
    for layout, members, secs, nanosecs, arrays in _groups(raws):
        frame_id, name = layout.frame_id, layout.name
        names = tuple(name)
        positions, velocities, efforts = arrays
        n = len(names)
        layout_ok = (n > 0 and positions.shape[1] == n and velocities.shape[1] in (0, n)
                     and len(set(names)) == n)
        good = np.isfinite(positions).all(axis=1) & np.isfinite(velocities).all(axis=1)
        if velocities.shape[1]:
            good &= ~(np.abs(velocities) > MAX_RATE).any(axis=1)
        good = good.tolist()
        measured = velocities.shape[1] > 0
        for row, k in enumerate(members):
            sec, nanosec = secs[row], nanosecs[row]
            if layout_ok and good[row]:
                out[k] = (None, JointStateSample(sec + nanosec * 1e-9, names, positions[row],
                                                 velocities[row] if measured else None,
                                                 sec * 1_000_000_000 + nanosec))
                continue
            out[k] = _one_by_one(joint_state_sample, BulkJointState(
                _Header(_Stamp(sec, nanosec), frame_id), name, positions[row],
                velocities[row], efforts[row]))
    return out


class _Fields:
    """A message stand-in: the fields given, as attributes (what the conversions read)."""

    def __init__(self, **fields: Any):
        self.__dict__.update(fields)


def _vector(values: Sequence[float], names: str = 'xyz') -> _Fields:
    return _Fields(**dict(zip(names, values)))


_ODOMETRY_DOUBLES = 3 + 4 + 36 + 6 + 36   # pose (position, orientation, covariance), twist
_IMU_DOUBLES = 4 + 9 + 3 + 9 + 3 + 9      # orientation, rate, acceleration, covariances


def _fixed_groups(raws: Sequence[bytes], strings: int, doubles: int) -> list:
    return _groups(raws, lambda data: _FixedLayout(data, strings, doubles))


def _bounded_rows(values: np.ndarray, bound: float) -> np.ndarray:
    """Return, per row, True if every value is finite and within ±``bound``."""
    return np.isfinite(values).all(axis=1) & (np.abs(values) <= bound).all(axis=1)


def _odometry(frames: list, sec: int, nanosec: int, row: list) -> _Fields:
    header = _Fields(stamp=_Stamp(sec, nanosec), frame_id=frames[0])
    twist = _Fields(linear=_vector(row[43:46]), angular=_vector(row[46:49]))
    return _Fields(header=header, child_frame_id=frames[1], twist=_Fields(twist=twist))


def _imu(frames: list, sec: int, nanosec: int, row: list) -> _Fields:
    return _Fields(header=_Fields(stamp=_Stamp(sec, nanosec), frame_id=frames[0]),
                   orientation=_vector(row[0:4], 'xyzw'), orientation_covariance=row[4:13],
                   angular_velocity=_vector(row[13:16]),
                   angular_velocity_covariance=row[16:25],
                   linear_acceleration=_vector(row[25:28]),
                   linear_acceleration_covariance=row[28:37])


def odometry_samples(raws: Sequence[bytes]) -> List[Optional[Tuple[Any, Any]]]:
    """
    Decode nav_msgs/Odometry messages to ``conversions.odometry_sample``'s results, in bulk.

    Per message (None, its ``OdometrySample``) — or, for a twist that the conversion rejects,
    (a stand-in with the header, child frame and twist, the ``InputRejected`` it raises) —
    or None where rosbags must decode it.  The twist's checks run once per group.
    """
    out: List[Optional[Tuple[Any, Any]]] = [None] * len(raws)
    for layout, members, secs, nanosecs, (values,) in _fixed_groups(raws, 2,
                                                                    _ODOMETRY_DOUBLES):
        twists = values[:, 43:49].copy()
        good = _bounded_rows(twists, MAX_RATE).tolist()
        child = layout.strings[1]
        for row, (k, sec, nanosec) in enumerate(zip(members, secs, nanosecs)):
            if good[row]:
                out[k] = (None, OdometrySample(sec + nanosec * 1e-9, child, twists[row],
                                               sec * 1_000_000_000 + nanosec))
            else:
                out[k] = _one_by_one(odometry_sample, _odometry(
                    layout.strings, sec, nanosec, values[row].tolist()))
    return out


def imu_samples(raws: Sequence[bytes]) -> List[Optional[Tuple[Any, Any]]]:
    """
    Decode sensor_msgs/Imu messages to ``conversions.imu_sample``'s results, in bulk.

    Per message (None, its ``ImuSample``) — or, for one the conversion rejects, (a stand-in
    with every field, the ``InputRejected`` it raises) — or None where rosbags must decode
    it.  The checks of the acceleration and rate run once per group; each orientation is
    normalised by the conversion's own ``unit_quaternion`` (so the same to the last bit).
    """
    out: List[Optional[Tuple[Any, Any]]] = [None] * len(raws)
    for layout, members, secs, nanosecs, (values,) in _fixed_groups(raws, 1, _IMU_DOUBLES):
        values = values.copy()
        oriented = (values[:, 4] != -1.0).tolist()      # REP-145: -1 marks a field unused
        rated = values[:, 16] != -1.0
        good = _bounded_rows(values[:, 25:28], MAX_ACCELERATION) & (
            ~rated | _bounded_rows(values[:, 13:16], MAX_RATE))
        good, rated = good.tolist(), rated.tolist()
        frame = layout.strings[0]
        for row, (k, sec, nanosec) in enumerate(zip(members, secs, nanosecs)):
            numbers = values[row]
            orientation = None
            if good[row] and oriented[row]:           # a fresh array, as the conversion's
                orientation = unit_quaternion(numbers[0:4])
                good[row] = orientation is not None
            if good[row]:
                out[k] = (None, ImuSample(sec + nanosec * 1e-9, frame, orientation,
                                          numbers[25:28], sec * 1_000_000_000 + nanosec,
                                          numbers[13:16] if rated[row] else None))
            else:
                out[k] = _one_by_one(imu_sample, _imu(layout.strings, sec, nanosec,
                                                      numbers.tolist()))
    return out
