"""
Small bags for the replay tests, written into a test's tmp_path with rosbags.

Messages are built and serialised with the rosbags Jazzy typestore, as in
``scripts/make_sample_bags.py``; a bag is a list of ``Record`` (topic, log time, CDR bytes).
Also: copying a bag into another storage, cutting and corrupting MCAP files at known record
offsets, and reading a replay's ``timeseries.csv``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
import json
from pathlib import Path
import shutil
import struct
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from tosm_monitor.check import robot_config_path
from tosm_monitor.robot import RobotModel

ROOT = Path(__file__).resolve().parent.parent
BAGS = ROOT / 'bags'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = 'sensor_msgs/msg/JointState'
ODOMETRY = 'nav_msgs/msg/Odometry'
DEFAULT_TOPICS = {'/joint_states': JOINT_STATE, '/odom': ODOMETRY}
SECOND = 1_000_000_000
OP_MESSAGE, OP_CHUNK = 0x05, 0x06


@dataclass(frozen=True)
class Record:
    """One message to write: topic, log time [ns] and CDR bytes."""

    topic: str
    log_ns: int
    data: bytes


def _time(ns: int):
    return TYPESTORE.types['builtin_interfaces/msg/Time'](sec=ns // SECOND,
                                                          nanosec=ns % SECOND)


def _header(ns: int, frame: str = ''):
    return TYPESTORE.types['std_msgs/msg/Header'](stamp=_time(ns), frame_id=frame)


def joint_state(ns: int, names: Sequence[str], positions: Sequence[float],
                velocities: Optional[Sequence[float]] = None) -> bytes:
    """
    Return a serialised sensor_msgs/JointState stamped ``ns``.

    Parameters
    ----------
    ns
        Header stamp [ns].
    names, positions
        Joint names and positions [rad or m].
    velocities
        Measured velocities, or None for an empty velocity array.

    """
    msg = TYPESTORE.types[JOINT_STATE](
        header=_header(ns), name=list(names), position=np.asarray(positions, dtype=float),
        velocity=np.zeros(0) if velocities is None else np.asarray(velocities, dtype=float),
        effort=np.zeros(0))
    return TYPESTORE.serialize_cdr(msg, JOINT_STATE)


def odometry(ns: int, twist: Sequence[float] = (0.0,) * 6, child: str = 'base_link') -> bytes:
    """Return a serialised nav_msgs/Odometry stamped ``ns`` with twist [v; ω] in ``child``."""
    types = TYPESTORE.types

    def geometry(name: str, **fields: Any):
        return types[f'geometry_msgs/msg/{name}'](**fields)

    vx, vy, vz, wx, wy, wz = (float(v) for v in twist)
    msg = types[ODOMETRY](
        header=_header(ns, 'odom'), child_frame_id=child,
        pose=geometry('PoseWithCovariance', pose=geometry(
            'Pose', position=geometry('Point', x=0.0, y=0.0, z=0.0),
            orientation=geometry('Quaternion', x=0.0, y=0.0, z=0.0, w=1.0)),
            covariance=np.zeros(36)),
        twist=geometry('TwistWithCovariance', twist=geometry(
            'Twist', linear=geometry('Vector3', x=vx, y=vy, z=vz),
            angular=geometry('Vector3', x=wx, y=wy, z=wz)), covariance=np.zeros(36)))
    return TYPESTORE.serialize_cdr(msg, ODOMETRY)


def robot_model(robot: str = 'reference_dual_arm') -> RobotModel:
    """Return a freshly loaded bundled robot model."""
    return RobotModel.load(robot_config_path(robot))


def synthetic_records(count: int = 200, period_ns: int = 10_000_000,
                      start_ns: int = 100 * SECOND, odom_every: int = 2,
                      robot: str = 'reference_dual_arm',
                      stamp_of: Optional[Callable[[int, int], int]] = None,
                      names: Optional[Sequence[str]] = None,
                      speed: float = 0.2) -> List[Record]:
    """
    Return a simple recording: joints moving slowly from home, platform at rest.

    Parameters
    ----------
    count
        Number of JointState messages.
    period_ns
        Their log-time period [ns].
    start_ns
        Log time of the first one [ns].
    odom_every
        An Odometry message every this many joint ticks, with the same stamp (0: none).
    robot
        Bundled robot whose monitored joints move.
    stamp_of
        ``(k, log_ns) -> header stamp [ns]`` of joint tick ``k`` (default: the log time).
    names
        JointState names (default: the robot's monitored joints); joints beyond the
        robot's get position 0.
    speed
        Constant velocity of every monitored joint [rad/s or m/s].

    """
    model = robot_model(robot)
    monitored = list(model.joint_names)
    names = list(monitored if names is None else names)
    home = model.posture('home')
    records = []
    for k in range(count):
        log_ns = start_ns + k * period_ns
        t = k * period_ns * 1e-9
        q = [home[monitored.index(n)] + speed * t if n in monitored else 0.0 for n in names]
        dq = [speed if n in monitored else 0.0 for n in names]
        stamp = log_ns if stamp_of is None else stamp_of(k, log_ns)
        records.append(Record('/joint_states', log_ns, joint_state(stamp, names, q, dq)))
        if odom_every and k % odom_every == 0:
            records.append(Record('/odom', log_ns, odometry(stamp)))
    return records


def write_bag(path: Path, records: Sequence[Record],
              topics: Optional[Dict[str, str]] = None, storage: str = 'mcap') -> Path:
    """
    Write a rosbag2 bag folder (replacing it); return its path.

    ``topics`` (topic -> type) are the connections, written even without messages; by
    default /joint_states and /odom.  ``storage`` is 'mcap' or 'sqlite3'.
    """
    topics = dict(DEFAULT_TOPICS if topics is None else topics)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    if path.exists():
        shutil.rmtree(path)
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {topic: writer.add_connection(topic, msgtype, typestore=TYPESTORE)
                       for topic, msgtype in topics.items()}
        for record in records:
            writer.write(connections[record.topic], record.log_ns, record.data)
    return path


def copy_bag(source: Path, target: Path, storage: str = 'mcap') -> Path:
    """Copy every message of a bag into a new bag with the given storage; return it."""
    with AnyReader([source], default_typestore=TYPESTORE) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        records = [Record(c.topic, timestamp, bytes(data))
                   for c, timestamp, data in reader.messages()]
    return write_bag(target, records, topics, storage)


def mcap_file(bag: Path) -> Path:
    """Return the single .mcap file of a bag folder."""
    files = sorted(bag.glob('*.mcap'))
    assert len(files) == 1, files
    return files[0]


def top_level_records(data: bytes) -> Iterator[Tuple[int, int, int]]:
    """Yield (opcode, offset, content length) of an MCAP file's top-level records."""
    offset = 8
    while offset + 9 <= len(data) - 8:
        opcode, length = struct.unpack('<BQ', data[offset:offset + 9])
        yield opcode, offset, length
        offset += 9 + length


def message_offsets(data: bytes) -> List[int]:
    """Return the file offsets of every Message record inside the (uncompressed) chunks."""
    found = []
    for opcode, offset, _ in top_level_records(data):
        if opcode != OP_CHUNK:
            continue
        content = offset + 9 + 8 + 8 + 8 + 4                   # after times, size and crc
        (name_length,) = struct.unpack('<I', data[content:content + 4])
        compression = data[content + 4:content + 4 + name_length]
        assert compression == b'', f'chunk compressed with {compression!r}'
        start = content + 4 + name_length + 8
        (size,) = struct.unpack('<Q', data[start - 8:start])
        inner = start
        while inner < start + size:
            opcode, length = struct.unpack('<BQ', data[inner:inner + 9])
            if opcode == OP_MESSAGE:
                found.append(inner)
            inner += 9 + length
    return found


def copy_with_mcap(source: Path, target: Path, data: bytes) -> Path:
    """Copy a bag folder, replacing its .mcap file's content by ``data``; return it."""
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(source, target)
    mcap_file(target).write_bytes(data)
    return target


def read_timeseries(path: Path) -> Dict[str, Any]:
    """
    Read a replay's timeseries.csv.

    Returns
    -------
    dict
        Column name -> numpy array (float, or str for ``alarm`` and ``time_text``, the time
        column as written).

    """
    with open(path, newline='') as stream:
        rows = list(csv.reader(stream))
    header, body = rows[0], rows[1:]
    columns: Dict[str, Any] = {}
    for k, name in enumerate(header):
        values = [row[k] for row in body]
        if name == 'alarm':
            columns[name] = np.array(values, dtype=str)
        else:
            columns[name] = np.array([float(v) for v in values])
    columns['time_text'] = np.array([row[0] for row in body], dtype=str)
    return columns


def read_summary(output: Path, name: str) -> Dict[str, Any]:
    """Return ``output/<name>/summary.json``."""
    with open(output / name / 'summary.json') as stream:
        return json.load(stream)
