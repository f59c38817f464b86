"""``cdr_bulk.decode_joint_states`` gives what rosbags gives, on every kind of JointState."""

import math

from bag_helpers import BAGS, joint_state, TYPESTORE
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from tosm_monitor.cdr_bulk import decode_joint_states, joint_state_samples
from tosm_monitor.conversions import InputRejected, joint_state_sample

JOINT_STATE = 'sensor_msgs/msg/JointState'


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


@pytest.mark.parametrize('bag', sorted(p.name for p in BAGS.iterdir() if p.is_dir()))
def test_every_joint_state_of_the_bundled_bags(bag):
    with AnyReader([BAGS / bag], default_typestore=TYPESTORE) as reader:
        chosen = [c for c in reader.connections if c.msgtype == JOINT_STATE]
        raws = [bytes(data) for _, _, data in reader.messages(connections=chosen)]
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


@pytest.mark.parametrize('bag', ['reference_reach_brake', 'tiago_tip_over'])
def test_the_replay_scores_alike_with_either_decoder(tmp_path, monkeypatch, bag):
    """
    The time series with the bulk decoder is the rosbags path's, byte for byte.

    Both runs compute on this machine from the same inputs: equal bytes prove the decoded
    inputs equal (across CPUs only the tolerances of ``bag_helpers`` hold).
    """
    from tosm_monitor import replay

    config = replay.ReplayConfig(output=tmp_path / 'bulk', plot=False)
    replay.score_bag(BAGS / bag, config)

    def one_by_one(messages, joint_topics):
        for message in messages:
            yield message.topic, message.msgtype, message.log_time, message.data, None, None
    monkeypatch.setattr(replay, '_decoded', one_by_one)
    replay.score_bag(BAGS / bag, replay.ReplayConfig(output=tmp_path / 'rosbags', plot=False))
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
