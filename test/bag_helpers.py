"""
Small bags for the replay tests, written into a test's tmp_path with rosbags.

Messages are built and serialised with the rosbags Jazzy typestore, as in
``scripts/make_sample_bags.py``; a bag is a list of ``Record`` (topic, log time, CDR bytes).
Also: copying a bag into another storage, cutting and corrupting MCAP files at known record
offsets, reading a replay's ``timeseries.csv``, and comparing two bags message by message
(``assert_bags_equivalent``: floats within a tolerance, everything else exactly).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, fields, is_dataclass
from itertools import zip_longest
import json
import math
from pathlib import Path
import shutil
import struct
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple
import zlib

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.resources import robot_config_path
import yaml

ROOT = Path(__file__).resolve().parent.parent
BAGS = ROOT / 'bags'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = 'sensor_msgs/msg/JointState'
ODOMETRY = 'nav_msgs/msg/Odometry'
DEFAULT_TOPICS = {'/joint_states': JOINT_STATE, '/odom': ODOMETRY}
SECOND = 1_000_000_000
OP_MESSAGE, OP_CHUNK = 0x05, 0x06
# Floating-point fields of two bags agree when |actual - expected| <= BAG_ATOL +
# BAG_RTOL |expected|.  The sample bags' floats (joint angles <= ~π rad, speeds <= a few
# rad/s or m/s, odometry positions <= ~10 m) are a few operations away from sin, cos, pow and
# a cumulative sum over <= 1200 samples, whose last bits differ between CPUs (numpy's SIMD
# paths, e.g. SVML on AVX-512); measured: <= 9e-16 absolute (1.7e-11 relative on values near
# 0).  A cumulative sum of n ulp-level errors stays below n * 2e-16 * |x| ~ 3e-12 at worst,
# so 1e-12 + 1e-12 |x| leaves a margin for that, and any real change (>= 1e-9) still fails.
BAG_RTOL = 1e-12
BAG_ATOL = 1e-12
# Two replays of the same data (another storage, a salvaged part, --jobs, output options, the
# online path): φ, φ_i [-] and the ZMP [m] within TS_ATOL + TS_RTOL |x|, TOM_i [N·m] within
# TS_TOM_ATOL + TS_RTOL |x|.  The same arithmetic on either side gives equal bits today; where
# the order of operations differs (the prefix scan against the step-by-step filters, batches
# of other sizes, whose BLAS kernels may differ by CPU) φ differs by ~1e-15, and the filters'
# 1/Δt² amplification of last-bit differences in q keeps it below ~1e-13.  A real change of the
# computation moves φ by >= 1e-9.
TS_RTOL = 1e-12
TS_ATOL = 1e-12
TS_TOM_ATOL = 1e-9
# The prediction (Kalman estimator): φ at the horizon extrapolates the estimated jerk, so
# last-bit differences grow more; within 1e-10, as online against deferred
# (test_monitor_deferred).  The time to critical divides by the margin's fall over the horizon
# and is ill-conditioned where that fall is tiny (values up to 1e13 s): where the expected one
# is below TS_T_CRITICAL_NEAR (a fall of > ~5e-3 over 0.2 s) within 1e-6 relative, beyond
# both above half of it (or infinite).
TS_PREDICTED_ATOL = 1e-10
TS_T_CRITICAL_NEAR = 60.0
TS_T_CRITICAL_RTOL = 1e-6
# summary.json / index.csv floats: margins within 1e-12; times are epoch stamps (~1.7e9 s),
# for which 1e-13 relative is 0.2 ms, less than any sample interval.
SUMMARY_RTOL = 1e-13
SUMMARY_ATOL = 1e-12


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


def imu(ns: int, specific_force: Sequence[float], frame: str = 'base_link',
        rate: Sequence[float] = (0.0, 0.0, 0.0)) -> bytes:
    """Return a serialised sensor_msgs/Imu stamped ``ns``: level, the force and gyro ``rate``."""
    types = TYPESTORE.types
    vector = types['geometry_msgs/msg/Vector3']
    fx, fy, fz = (float(v) for v in specific_force)
    wx, wy, wz = (float(v) for v in rate)
    msg = types['sensor_msgs/msg/Imu'](
        header=_header(ns, frame),
        orientation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=vector(x=wx, y=wy, z=wz),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=vector(x=fx, y=fy, z=fz),
        linear_acceleration_covariance=np.zeros(9))
    return TYPESTORE.serialize_cdr(msg, 'sensor_msgs/msg/Imu')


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


def with_chunk_crcs(data: bytes) -> Tuple[bytes, List[Tuple[int, int, int]]]:
    """
    Return an MCAP file's bytes with each uncompressed chunk's CRC filled in, and its chunks.

    rosbags' writer leaves the CRCs 0 (not checked); rosbag2's recorder writes them.  The
    chunks are (file offset, first and last log time [ns]).
    """
    out = bytearray(data)
    chunks = []
    for opcode, offset, _ in top_level_records(data):
        if opcode != OP_CHUNK:
            continue
        content = offset + 9
        first, last = struct.unpack('<QQ', data[content:content + 16])
        (name_length,) = struct.unpack('<I', data[content + 28:content + 32])
        start = content + 32 + name_length + 8
        (size,) = struct.unpack('<Q', data[start - 8:start])
        out[content + 24:content + 28] = struct.pack('<I', zlib.crc32(data[start:start + size]))
        chunks.append((offset, first, last))
    return bytes(out), chunks


def split_bag(folder: Path, records: Sequence[Record], parts: int = 3) -> Path:
    """
    Write ``records`` as a split rosbag2 bag: ``parts`` MCAP files listed in metadata.yaml.

    Each file holds the next share of the records in log-time order (as a recorder's
    ``--max-bag-duration`` splits them); returns the folder.
    """
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    infos, names = [], []
    for k in range(parts):
        share = records[k * len(records) // parts:(k + 1) * len(records) // parts]
        part = write_bag(folder.parent / f'{folder.name}.part{k}', share)
        names.append(f'{folder.name}_{k}.mcap')
        shutil.copy(mcap_file(part), folder / names[-1])
        infos.append(yaml.safe_load((part / 'metadata.yaml').read_text())
                     ['rosbag2_bagfile_information'])
        shutil.rmtree(part)
    info = infos[0]
    info['relative_file_paths'] = names
    info['files'] = [dict(i['files'][0], path=name) for i, name in zip(infos, names)]
    info['message_count'] = sum(i['message_count'] for i in infos)
    for topic in info['topics_with_message_count']:
        name = topic['topic_metadata']['name']
        topic['message_count'] = sum(t['message_count'] for i in infos
                                     for t in i['topics_with_message_count']
                                     if t['topic_metadata']['name'] == name)
    end = infos[-1]['starting_time']['nanoseconds_since_epoch'] + \
        infos[-1]['duration']['nanoseconds']
    info['duration']['nanoseconds'] = end - info['starting_time']['nanoseconds_since_epoch']
    (folder / 'metadata.yaml').write_text(
        yaml.safe_dump({'rosbag2_bagfile_information': info}))
    return folder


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


def assert_timeseries_equivalent(actual: Path, expected: Path,
                                 rows: Optional[Sequence[int]] = None,
                                 prefix: bool = False) -> None:
    """
    Assert that the replay time series ``actual`` holds the rows of ``expected``.

    ``rows``: the indices of the rows of ``expected`` that ``actual`` must hold, in order;
    ``prefix``: its first rows, as many as ``actual`` has; default: all of them.  Compared
    exactly: the header, the time column as written (stamps), the alarm levels and the input
    ages (differences of integer-nanosecond stamps); within TS_RTOL / TS_ATOL (TOM_i:
    TS_TOM_ATOL, predicted margins: TS_PREDICTED_ATOL, time to critical: see
    TS_T_CRITICAL_NEAR): every other column; the critical axis by its value, since a tie
    between two axes may be broken either way: the axis ``actual`` names must be a minimal
    axis of the ``expected`` row.
    """
    got, want = read_timeseries(actual), read_timeseries(expected)
    with open(actual) as a, open(expected) as b:
        header = a.readline().strip().split(',')
        assert header == b.readline().strip().split(','), (actual, expected)
    count = len(got['time_text'])
    if prefix:
        assert count <= len(want['time_text'])
        rows = range(count)
    index = np.arange(len(want['time_text'])) if rows is None else np.asarray(rows, dtype=int)
    assert count == len(index), (count, len(index))
    want = {name: column[index] for name, column in want.items()}
    for name in ('time_text', 'alarm', 'joint_age', 'odom_age'):
        if name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    for name in header:
        if name in ('time', 'alarm', 'critical_axis', 'joint_age', 'odom_age'):
            continue
        if name == 'time_to_critical':
            near = want[name] < TS_T_CRITICAL_NEAR
            np.testing.assert_allclose(got[name][near], want[name][near],
                                       rtol=TS_T_CRITICAL_RTOL, err_msg=name)
            assert np.all(got[name][~near] > TS_T_CRITICAL_NEAR / 2), name
            continue
        rtol, atol = TS_RTOL, TS_TOM_ATOL if name.startswith('tom_') else TS_ATOL
        if name.startswith('predicted_margin'):
            rtol, atol = 0.0, TS_PREDICTED_ATOL
        np.testing.assert_allclose(got[name], want[name], rtol=rtol, atol=atol,
                                   equal_nan=True, err_msg=name)
    if 'critical_axis' in header:
        axes = [name for name in header if name.startswith('margin_')]
        margins = np.column_stack([want[name] for name in axes])
        chosen = got['critical_axis'].astype(int)
        assert np.all((chosen >= 1) & (chosen <= len(axes))), chosen
        np.testing.assert_allclose(margins[np.arange(count), chosen - 1], want['margin'],
                                   rtol=TS_RTOL, atol=TS_ATOL, err_msg='critical_axis')


def assert_summaries_equivalent(actual: Dict[str, Any], expected: Dict[str, Any],
                                ignore: Sequence[str] = ('seconds_to_score',)) -> None:
    """
    Assert that two replay summaries (summary.json) of the same data agree.

    Floats within SUMMARY_RTOL / SUMMARY_ATOL (the prediction's: TS_PREDICTED_ATOL),
    everything else (counts, levels, axis numbers, the critical-axis histogram, texts)
    exactly; keys in ``ignore`` (timings) are left out.
    The axis numbers and the histogram can be exact because the summary's axes are decided by
    gaps between margins of >= 3.7e-12 in the bundled bags (the smallest: two axes of the home
    posture), far above the ~1e-15 by which two replays of one bag differ.
    """
    def kept(summary: Dict[str, Any]) -> Dict[str, Any]:
        return {k: v for k, v in summary.items() if k not in ignore and k != 'prediction'}

    problems = list(value_differences(kept(expected), kept(actual), 'summary', SUMMARY_RTOL,
                                      SUMMARY_ATOL))
    # the prediction's margins (and times): TS_PREDICTED_ATOL, as in the time series
    problems += value_differences(expected.get('prediction'), actual.get('prediction'),
                                  'summary.prediction', SUMMARY_RTOL, TS_PREDICTED_ATOL)
    assert not problems, '\n'.join(problems[:10])


def assert_index_equivalent(actual: Path, expected: Path) -> None:
    """Assert that two index.csv files agree: numbers as in a summary, text exactly."""
    def rows(path: Path) -> List[Dict[str, Any]]:
        def value(text: str) -> Any:
            try:
                return float(text)
            except ValueError:
                return text

        with open(path, newline='') as stream:
            return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(stream)]

    problems = list(value_differences(rows(expected), rows(actual), 'index', SUMMARY_RTOL,
                                      SUMMARY_ATOL))
    assert not problems, '\n'.join(problems[:10])


def read_summary(output: Path, name: str) -> Dict[str, Any]:
    """Return ``output/<name>/summary.json``."""
    with open(output / name / 'summary.json') as stream:
        return json.load(stream)


def _close(expected: float, actual: float, rtol: float, atol: float) -> bool:
    if math.isnan(expected) or math.isnan(actual):
        return math.isnan(expected) and math.isnan(actual)
    if not (math.isfinite(expected) and math.isfinite(actual)):
        return expected == actual
    return abs(actual - expected) <= atol + rtol * abs(expected)


def value_differences(expected: Any, actual: Any, where: str = '', rtol: float = BAG_RTOL,
                      atol: float = BAG_ATOL) -> Iterator[str]:
    """
    Yield a description of every difference between two deserialised message values.

    Floating-point values (Python floats, float arrays) must agree within ``atol + rtol
    |expected|`` (NaN only with NaN, inf only with the same inf); everything else — message
    types, array shapes and dtypes, lengths, dict keys, integers (stamps, counts), booleans,
    strings (names, frame ids), bytes — exactly.
    """
    if is_dataclass(expected) and not isinstance(expected, type):
        if type(actual) is not type(expected):
            yield f'{where}: type {type(actual).__name__} != {type(expected).__name__}'
            return
        for field in fields(expected):
            name = field.name
            yield from value_differences(getattr(expected, name), getattr(actual, name),
                                         f'{where}.{name}', rtol, atol)
    elif isinstance(expected, np.ndarray):
        if not isinstance(actual, np.ndarray) or actual.dtype != expected.dtype \
                or actual.shape != expected.shape:
            yield (f'{where}: {getattr(actual, "dtype", type(actual))}'
                   f'{getattr(actual, "shape", "")} != {expected.dtype}{expected.shape}')
        elif expected.dtype.kind in 'fc':
            close = np.isclose(actual, expected, rtol=rtol, atol=atol, equal_nan=True)
            for index in np.argwhere(~close)[:3]:
                k = tuple(index)
                yield f'{where}{list(k)}: {actual[k]!r} != {expected[k]!r}'
        elif not np.array_equal(actual, expected):
            k = tuple(np.argwhere(actual != expected)[0])
            yield f'{where}{list(k)}: {actual[k]!r} != {expected[k]!r}'
    elif isinstance(expected, dict):
        if not isinstance(actual, dict) or sorted(actual) != sorted(expected):
            yield f'{where}: keys {sorted(actual) if isinstance(actual, dict) else actual!r}' \
                f' != {sorted(expected)}'
            return
        for key in expected:
            yield from value_differences(expected[key], actual[key], f'{where}[{key!r}]', rtol,
                                         atol)
    elif isinstance(expected, (list, tuple)):
        if type(actual) is not type(expected) or len(actual) != len(expected):
            yield f'{where}: {actual!r} != {expected!r}'
            return
        for k, (e, a) in enumerate(zip(expected, actual)):
            yield from value_differences(e, a, f'{where}[{k}]', rtol, atol)
    elif isinstance(expected, (float, np.floating)):
        if not isinstance(actual, (float, np.floating)) \
                or not _close(float(expected), float(actual), rtol, atol):
            yield f'{where}: {actual!r} != {expected!r}'
    elif type(actual) is not type(expected) or actual != expected:
        yield f'{where}: {actual!r} != {expected!r}'


def assert_bags_equivalent(expected: Path, actual: Path, rtol: float = BAG_RTOL,
                           atol: float = BAG_ATOL) -> int:
    """
    Assert that two rosbag2 bag folders hold the same recording; return the message count.

    Compared exactly: the folders' file names, metadata.yaml (counts, times, topics, QoS,
    type hashes), every connection (topic, type, message definition, hash, count,
    serialisation format, QoS) and, message by message in storage order, the topic and log
    time and every non-float field.  Float fields of the deserialised messages agree within
    ``atol + rtol |expected|`` (``BAG_ATOL``, ``BAG_RTOL``): computed floats differ in the
    last bits between CPUs, so a byte compare of the files would not be portable.
    """
    expected, actual = Path(expected), Path(actual)
    names = sorted(p.name for p in actual.iterdir())
    assert names == sorted(p.name for p in expected.iterdir()), (expected.name, names)
    with open(expected / 'metadata.yaml') as a, open(actual / 'metadata.yaml') as b:
        assert yaml.safe_load(b) == yaml.safe_load(a), f'{expected.name}: metadata.yaml'
    problems: List[str] = []
    count = 0
    with Reader(expected) as want, Reader(actual) as got:

        def description(connection: Any) -> Tuple[Any, ...]:
            return (connection.id, connection.topic, connection.msgtype, connection.msgdef,
                    connection.digest, connection.msgcount, connection.ext)

        assert [description(c) for c in got.connections] == \
            [description(c) for c in want.connections], f'{expected.name}: connections'
        assert got.message_count == want.message_count
        missing = object()
        pairs = zip_longest(want.messages(), got.messages(), fillvalue=missing)
        for count, (wanted, found) in enumerate(pairs, 1):
            assert wanted is not missing and found is not missing, \
                f'{expected.name}: message counts differ at message {count}'
            (c_want, t_want, raw_want), (c_got, t_got, raw_got) = wanted, found
            where = f'{expected.name} message {count} ({c_want.topic} at {t_want} ns)'
            if (c_got.id, c_got.topic, t_got) != (c_want.id, c_want.topic, t_want):
                problems.append(f'{where}: found {c_got.topic} at {t_got} ns')
            else:
                problems.extend(value_differences(
                    TYPESTORE.deserialize_cdr(raw_want, c_want.msgtype),
                    TYPESTORE.deserialize_cdr(raw_got, c_got.msgtype), where, rtol, atol))
            if len(problems) >= 10:
                break
    assert not problems, '\n'.join(problems)
    return count
