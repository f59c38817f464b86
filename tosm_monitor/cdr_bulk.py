"""
sensor_msgs/JointState decoded in bulk from its CDR bytes, with numpy.

A replay spends most of its reading time deserialising JointStates one by one.  Messages of
one publisher share one byte layout — the same frame_id, joint names and array lengths put
every field at the same offset — so a batch is grouped by layout, the layout of each group is
parsed once from its first message, and the stamps, positions, velocities and efforts of the
whole group are strided views of one (messages, bytes) array.  Written by hand because
rosbags, like rclpy, deserialises one message at a time; the result is what rosbags gives
(``test/test_cdr_bulk.py`` compares every JointState of every bundled and generated bag).

CDR here is XCDR1 little endian (the encapsulation ROS 2 writes on x86 and ARM: ``00 01``);
a message in another encapsulation or whose bytes do not parse is left to rosbags (``None``
in the result).
"""

from __future__ import annotations

import struct
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.conversions import (InputRejected, joint_state_sample, JointStateSample,
                                      MAX_RATE)

__all__ = ['BulkJointState', 'decode_joint_states', 'joint_state_samples']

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


class _Layout:
    """Where one layout's fields are: offsets into the message bytes (header included)."""

    def __init__(self, data: bytes):
        body = 4                                     # after the encapsulation header

        def aligned(offset: int, size: int) -> int:
            return body + (offset - body + size - 1) // size * size

        def uint32(offset: int) -> Tuple[int, int]:
            offset = aligned(offset, 4)
            return struct.unpack_from('<I', data, offset)[0], offset + 4

        def string(offset: int) -> Tuple[str, int]:
            length, offset = uint32(offset)
            if length < 1 or offset + length > len(data) or data[offset + length - 1] != 0:
                raise ValueError('not a CDR string')
            return data[offset:offset + length - 1].decode('utf-8'), offset + length

        self.frame_id, offset = string(body + 8)
        count, offset = uint32(offset)
        if count > len(data):
            raise ValueError('name count beyond the message')
        self.name = []
        for _ in range(count):
            text, offset = string(offset)
            self.name.append(text)
        self.arrays = []          # (start, count) of position, velocity, effort
        self.counts = []          # (offset, count) of the velocity's and effort's counts
        for field in range(3):
            count, offset = uint32(offset)
            if field:
                self.counts.append((offset - 4, count))
            if count:
                offset = aligned(offset, 8)
            if offset + 8 * count > len(data):
                raise ValueError('array beyond the message')
            self.arrays.append((offset, count))
            offset += 8 * count
        if offset != len(data):
            raise ValueError('bytes after the message')
        self.prefix = data[12:self.arrays[0][0]]     # frame_id, names, position count

    def fits(self, data: bytes) -> bool:
        """Return True if ``data`` (of this layout's length) has this layout."""
        return data.startswith(self.prefix, 12) and all(
            struct.unpack_from('<I', data, offset)[0] == count for offset, count in self.counts)


def _groups(raws: Sequence[bytes]) -> list:
    """Return (layout, message indices, secs, nanosecs, [position, velocity, effort] arrays)."""
    groups: Dict[int, Tuple[_Layout, List[int]]] = {}      # id(layout) -> its messages
    layouts: Dict[int, List[_Layout]] = {}                  # message length -> layouts
    for k, raw in enumerate(raws):
        if len(raw) < 16 or raw[:2] != _LITTLE:
            continue
        data = bytes(raw)
        layout = next((known for known in layouts.get(len(data), ()) if known.fits(data)),
                      None)
        if layout is None:
            try:
                layout = _Layout(data)
            except (ValueError, struct.error, UnicodeDecodeError):
                continue
            layouts.setdefault(len(data), []).append(layout)
        groups.setdefault(id(layout), (layout, []))[1].append(k)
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
            msg = BulkJointState(_Header(_Stamp(sec, nanosec), frame_id), name,
                                 positions[row], velocities[row], efforts[row])
            try:
                out[k] = (msg, joint_state_sample(msg))
            except InputRejected as error:
                out[k] = (msg, error)
    return out
