"""
``cdr_bulk`` gives what rosbags gives, on every kind of JointState, Odometry and Imu.

Decoded messages and their samples are compared with rosbags' deserialisation and the
conversions one by one; the replay's outputs with either path, byte for byte.
"""

import dataclasses
import math

import bag_helpers
from bag_helpers import BAGS, imu, joint_state, odometry, Record, TYPESTORE, write_bag
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from tosm_monitor.conversions import imu_sample, InputRejected, joint_state_sample, odometry_sample
from tosm_monitor.offline.cdr_bulk import (decode_joint_states, imu_samples, joint_state_samples,
                                           odometry_samples)

JOINT_STATE = 'sensor_msgs/msg/JointState'
ODOMETRY = 'nav_msgs/msg/Odometry'
IMU = 'sensor_msgs/msg/Imu'


def _assert_same(decoded, raw):
    expected = TYPESTORE.deserialize_cdr(raw, JOINT_STATE)
    assert decoded is not None
    assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (
        expected.header.stamp.sec, expected.header.stamp.nanosec)
    assert decoded.header.frame_id == expected.header.frame_id
    assert list(decoded.name) == list(expected.name)
    for field in ('position', 'velocity', 'effort'):
        got, want = getattr(decoded, field), getattr(expected, field)
        assert got.dtype == np.float64 and got.ndim == 1 and got.flags['C_CONTIGUOUS']
        np.testing.assert_array_equal(got, want)          # the same bytes: exactly


def _raw_messages(bag: str, msgtype: str) -> list:
    """Return the CDR bytes of every message of type ``msgtype`` in a bundled bag."""
    with AnyReader([BAGS / bag], default_typestore=TYPESTORE) as reader:
        chosen = [c for c in reader.connections if c.msgtype == msgtype]
        return [bytes(data) for _, _, data in reader.messages(connections=chosen)]


@pytest.mark.parametrize('bag', sorted(p.name for p in BAGS.iterdir() if p.is_dir()))
def test_every_joint_state_of_the_bundled_bags(bag):
    raws = _raw_messages(bag, JOINT_STATE)
    assert len(raws) > 200
    for decoded, raw in zip(decode_joint_states(raws), raws):
        _assert_same(decoded, raw)


def test_mixed_layouts_in_one_batch():
    """Per-arm publishers, names of odd lengths, no velocities, efforts, frames, NaN."""
    rng = np.random.default_rng(3)
    raws = []
    for k in range(300):
        kind = k % 6
        names = [['a'], ['left_j1', 'left_j2'], ['r' * 7, 'xy', 'z' * 13]][kind % 3]
        n = len(names)
        velocities = [] if kind == 1 else rng.normal(size=n).tolist()
        positions = rng.normal(size=n).tolist()
        if k == 17:
            positions[0] = math.nan
        raw = joint_state(1_700_000_000 * 10 ** 9 + k * 1_234_567, names, positions,
                          velocities)
        if kind == 4:          # with efforts and a frame: rebuilt by the typestore
            msg = TYPESTORE.deserialize_cdr(raw, JOINT_STATE)
            msg.effort = rng.normal(size=n)
            msg.header.frame_id = 'base_link' if k % 12 else 'b'
            raw = bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))
        raws.append(raw)
    decoded = decode_joint_states(raws)
    for one, raw in zip(decoded, raws):
        _assert_same(one, raw)
    # a velocity and an effort array of swapped lengths: two layouts
    msg = TYPESTORE.deserialize_cdr(raws[0], JOINT_STATE)
    msg.velocity, msg.effort = np.array([1.0]), np.zeros(0)
    first = bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))
    msg.velocity, msg.effort = np.zeros(0), np.array([2.0])
    second = bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))
    for one, raw in zip(decode_joint_states([first, second]), [first, second]):
        _assert_same(one, raw)


def test_what_does_not_parse_is_left_to_rosbags():
    good = bytes(joint_state(10 ** 18, ['a', 'b'], [1.0, 2.0], [0.0, 0.0]))
    big_endian = b'\x00\x00' + good[2:]
    cut = good[:-3]
    garbage = good[:12] + b'\xff\xff\xff\x7f' + good[16:]
    assert decode_joint_states([big_endian, cut, garbage, b'', good])[:4] == [None] * 4
    _assert_same(decode_joint_states([good])[0], good)


def _imu_bag(folder):
    """Return a bag of the reference robot with a 200 Hz IMU that shakes (use_imu)."""
    model = bag_helpers.robot_model()
    names, home = tuple(model.joint_names), model.posture('home')
    rng = np.random.default_rng(2)
    records = []
    for k in range(400):
        ns = 100 * 10 ** 9 + k * 5_000_000
        records.append(Record('/joint_states', ns, joint_state(
            ns, names, home + 0.01 * k * 0.005, np.full(len(names), 0.01))))
        if k % 4 == 0:
            records.append(Record('/odom', ns, odometry(ns, (0.1 * np.sin(k / 50), 0, 0, 0, 0,
                                                             0.05))))
        force = 0.05 * rng.normal(size=3) + (0.0, 0.0, 9.81)
        records.append(Record('/imu', ns + 1_000_000, imu(ns + 1_000_000, force)))
    return write_bag(folder / 'imu_bag', records, {'/joint_states': JOINT_STATE,
                                                   '/odom': ODOMETRY, '/imu': IMU})


@pytest.mark.parametrize('bag', ['reference_reach_brake', 'tiago_tip_over', 'imu_bag'])
def test_the_replay_scores_alike_with_either_decoder(tmp_path, monkeypatch, bag):
    """
    The time series with the bulk decoders is the rosbags path's, byte for byte.

    Both runs compute on this machine from the same inputs: equal bytes prove the decoded
    inputs equal (across CPUs only the tolerances of ``bag_helpers`` hold).
    """
    from tosm_monitor.offline import replay

    path = _imu_bag(tmp_path) if bag == 'imu_bag' else BAGS / bag
    parameters = ({'use_imu': True, 'imu_topic': '/imu'} if bag == 'imu_bag' else {})
    robot = 'reference_dual_arm' if bag == 'imu_bag' else 'auto'
    config = replay.ReplayConfig(robot=robot, parameters=parameters,
                                 output=tmp_path / 'bulk', plot=False)
    bulk = replay.score_bag(path, config)
    assert bulk['samples_evaluated'] > 100

    def one_by_one(messages, decoders):
        for message in messages:
            yield message.topic, message.msgtype, message.log_time, message.data, None, None
    monkeypatch.setattr(replay, '_decoded', one_by_one)
    replay.score_bag(path, dataclasses.replace(config, output=tmp_path / 'rosbags'))
    assert (tmp_path / 'bulk' / bag / 'timeseries.csv').read_bytes() == \
        (tmp_path / 'rosbags' / bag / 'timeseries.csv').read_bytes()


def _converted(msg):
    try:
        return joint_state_sample(msg)
    except InputRejected as error:
        return error


def test_samples_in_bulk_are_the_conversions_of_rosbags_messages():
    """Good samples, and every rejection with its reason and text, as one by one."""
    rng = np.random.default_rng(5)
    raws = []
    for k in range(400):
        kind = k % 8
        names = [['a', 'b'], ['l1', 'l2', 'l3'], ['a', 'a'], ['x']][kind % 4]
        n = len(names)
        positions = rng.normal(size=n).tolist()
        velocities = [] if kind == 5 else rng.normal(size=n).tolist()
        if k % 37 == 0:
            positions[-1] = math.inf
        if k % 41 == 0 and velocities:
            velocities[0] = 2e3                        # beyond conversions.MAX_RATE
        if k % 43 == 0 and velocities:
            velocities[0] = math.nan
        if kind == 7:                                  # a position short of the names
            positions = positions[:-1] or []
        raws.append(bytes(joint_state(1_700_000_000 * 10 ** 9 + k * 999_999, names,
                                      positions, velocities)))
    samples = joint_state_samples(raws)
    reasons = set()
    for pair, raw in zip(samples, raws):
        want = _converted(TYPESTORE.deserialize_cdr(raw, JOINT_STATE))
        msg, got = pair
        assert type(got) is type(want)
        if isinstance(want, InputRejected):
            assert (got.reason, str(got)) == (want.reason, str(want))
            assert msg is not None and msg.header.stamp.sec == 1_700_000_000
            reasons.add(want.reason)
            continue
        assert msg is None
        assert (got.stamp, got.stamp_ns, got.names) == (want.stamp, want.stamp_ns, want.names)
        np.testing.assert_array_equal(got.positions, want.positions)
        assert (got.velocities is None) == (want.velocities is None)
        if want.velocities is not None:
            np.testing.assert_array_equal(got.velocities, want.velocities)
    assert reasons == {'non_finite', 'implausible', 'duplicate_joint', 'length_mismatch'}
    assert joint_state_samples([b'\x00\x00' + raws[0][2:]]) == [None]


def _outcome(convert, msg):
    try:
        return convert(msg)
    except InputRejected as error:
        return error


def _assert_same_outcome(pair, want):
    """Assert a bulk (stand-in, result) is the conversion's result of the rosbags message."""
    msg, got = pair
    assert type(got) is type(want)
    if isinstance(want, InputRejected):
        assert (got.reason, str(got)) == (want.reason, str(want))
        assert msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec > 10 ** 18
        return
    assert msg is None
    for name, value in want._asdict().items():
        if isinstance(value, np.ndarray) or value is None:
            assert (getattr(got, name) is None) == (value is None), name
            if value is not None:
                np.testing.assert_array_equal(getattr(got, name), value)
        else:
            assert getattr(got, name) == value, name


@pytest.mark.parametrize('bag', sorted(p.name for p in BAGS.iterdir() if p.is_dir()))
def test_every_odometry_of_the_bundled_bags(bag):
    raws = _raw_messages(bag, ODOMETRY)
    assert len(raws) > 100
    for pair, raw in zip(odometry_samples(raws), raws):
        _assert_same_outcome(pair, odometry_sample(TYPESTORE.deserialize_cdr(raw, ODOMETRY)))


def test_odometry_and_imu_of_every_kind_as_one_by_one():
    """Frames of odd lengths, covariances marking fields unused (-1), every rejection."""
    rng = np.random.default_rng(8)
    odoms, imus = [], []
    for k in range(300):
        ns = 1_700_000_000 * 10 ** 9 + k * 3_333_333
        twist = rng.normal(size=6)
        if k % 29 == 0:
            twist[k % 6] = math.nan
        if k % 31 == 0:
            twist[(k + 1) % 6] = 2e3                   # beyond conversions.MAX_RATE
        odoms.append(bytes(odometry(ns, twist, ['base_link', 'b', 'xyz' * 5][k % 3])))
        msg = TYPESTORE.deserialize_cdr(imu(ns, rng.normal(size=3) + (0, 0, 9.81),
                                            ['imu', 'imu_link_1', 'i'][k % 3]), IMU)
        o = rng.normal(size=4)
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = o
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = \
            rng.normal(size=3)
        msg.orientation_covariance = np.array([-1.0 if k % 5 == 0 else 0.1] + [0.0] * 8)
        msg.angular_velocity_covariance = np.array([-1.0 if k % 7 == 0 else 0.0] + [0.0] * 8)
        if k % 23 == 0:
            msg.linear_acceleration.y = math.inf
        if k % 37 == 0:
            msg.linear_acceleration.x = 2e4                 # beyond MAX_ACCELERATION
        if k % 41 == 0:
            msg.orientation.x = msg.orientation.y = msg.orientation.z = 0.0
            msg.orientation.w = 0.0
        if k % 43 == 0:
            msg.angular_velocity.z = math.nan
        imus.append(bytes(TYPESTORE.serialize_cdr(msg, IMU)))
    reasons = set()
    for decode, convert, raws, kind in ((odometry_samples, odometry_sample, odoms, ODOMETRY),
                                        (imu_samples, imu_sample, imus, IMU)):
        for pair, raw in zip(decode(raws), raws):
            want = _outcome(convert, TYPESTORE.deserialize_cdr(raw, kind))
            _assert_same_outcome(pair, want)
            if isinstance(want, InputRejected):
                reasons.add((kind, want.reason))
    assert reasons == {(ODOMETRY, 'non_finite'), (ODOMETRY, 'implausible'),
                       (IMU, 'non_finite'), (IMU, 'implausible')}
    assert sum(isinstance(pair[1], InputRejected) for pair in imu_samples(imus)) > 20


def test_odometry_and_imu_that_do_not_parse_are_left_to_rosbags():
    good_odom = bytes(odometry(10 ** 18, (1, 0, 0, 0, 0, 0)))
    good_imu = bytes(imu(10 ** 18, (0, 0, 9.81)))
    for decode, good in ((odometry_samples, good_odom), (imu_samples, good_imu)):
        broken = [b'\x00\x00' + good[2:], good[:-8], good + bytes(8),
                  good[:12] + b'\xff\xff\xff\x7f' + good[16:], b'']
        assert decode(broken) == [None] * len(broken)
        assert decode([good])[0] is not None
    assert odometry_samples([good_imu]) == [None]         # another type's bytes
