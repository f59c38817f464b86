"""The bag player, the live demo (the README's main command) and the sample-bag generator."""

from pathlib import Path
import subprocess
import sys
import threading
import time

from bag_helpers import assert_bags_equivalent, joint_state, odometry, Record, SECOND
from bag_helpers import BAGS, write_bag
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import JointState
from tosm_monitor.offline.player import BagPlayer

ROOT = Path(__file__).resolve().parent.parent
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _write_bag(path: Path, count: int = 40, period: float = 0.01) -> None:
    types = TYPESTORE.types
    header, time_t = types['std_msgs/msg/Header'], types['builtin_interfaces/msg/Time']
    joint_state = types['sensor_msgs/msg/JointState']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/joint_states', joint_state.__msgtype__,
                                           typestore=TYPESTORE)
        for k in range(count):
            stamp_ns = 5_000_000_000 + int(k * period * 1e9)
            msg = joint_state(header=header(stamp=time_t(sec=stamp_ns // 10**9,
                                                         nanosec=stamp_ns % 10**9),
                                            frame_id=''),
                              name=['a', 'b'], position=np.array([k, -k], dtype=float),
                              velocity=np.zeros(0), effort=np.zeros(0))
            writer.write(connection, stamp_ns,
                         TYPESTORE.serialize_cdr(msg, joint_state.__msgtype__))


@pytest.fixture
def ros():
    """Give a fresh rclpy context for one test."""
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.mark.parametrize('keep_stamps', [False, True])
def test_player_publishes_every_message_with_timing(ros, tmp_path, keep_stamps):
    bag = tmp_path / 'bag'
    _write_bag(bag)
    received = []
    listener = Node('listener')
    listener.create_subscription(
        JointState, '/joint_states',
        lambda m: received.append((time.monotonic(), m.header.stamp.sec * 10**9
                                   + m.header.stamp.nanosec, list(m.position))),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor()
    executor.add_node(listener)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    player = BagPlayer([bag], rate=2.0, keep_stamps=keep_stamps)
    try:
        assert player.play_once() == 40
        deadline = time.monotonic() + 5.0
        while len(received) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        player.close()
        player.destroy_node()
        executor.shutdown()
        listener.destroy_node()
    assert [r[2] for r in received] == [[float(k), float(-k)] for k in range(40)]
    stamps = np.array([r[1] for r in received])
    np.testing.assert_array_equal(np.diff(stamps), 10_000_000)   # spacing kept exactly
    if keep_stamps:
        assert stamps[0] == 5_000_000_000
    else:
        assert abs(stamps[0] * 1e-9 - time.time()) < 60.0        # shifted to about now
    span = received[-1][0] - received[0][0]
    # 0.39 s of bag at 2x: paced (not all at once), loosely: receipt times under load bunch up
    assert 0.5 * 0.39 / 2 < span < 0.39 / 2 + 1.0


def test_player_refuses_a_bag_without_playable_topics(ros, tmp_path):
    bag = tmp_path / 'empty'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection('/chatter', 'std_msgs/msg/String', typestore=TYPESTORE)
    with pytest.raises(ValueError, match='no JointState'):
        BagPlayer([bag])


def test_player_publishes_with_the_history_depth_asked_for(ros):
    player = BagPlayer([BAGS / 'reference_reach_brake'], depth=5000)
    try:
        played = {c.topic for c in player.connections}
        depths = {p.topic_name: p.qos_profile.depth for p in player.publishers
                  if p.topic_name in played}
        assert depths == {'/joint_states': 5000, '/odom': 5000}
    finally:
        player.close()
        player.destroy_node()
    with pytest.raises(ValueError, match='depth'):
        BagPlayer([BAGS / 'reference_reach_brake'], depth=0)


def test_demo_shows_margins_and_alarm_transitions():
    # 2x: the node takes 1 kHz of joint states; at 4x (2 kHz) a loaded CI host left it
    # behind the odometry and the brake's alarms unscored (CI, 2026-12-23)
    run = subprocess.run([sys.executable, '-m', 'tosm_monitor.offline.demo', '--rate', '2'],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stdout
    out = run.stdout
    assert 'monitoring reference_dual_arm' in out
    assert 'critical axis' in out and 'φ = ' in out
    assert 'alarm OK -> WARN' in out and 'alarm WARN -> CRITICAL' in out, out
    assert '-> STALE' in out               # the end of the bag is reported, not hidden
    assert 'Traceback' not in out


def test_sample_bags_are_reproducible(tmp_path):
    """
    Regenerate every sample bag: the same bags, message by message.

    Not byte for byte: the trajectories go through numpy's sin, cos and pow, whose last bits
    differ between CPUs (SIMD dispatch), so float fields agree within bag_helpers' BAG_RTOL /
    BAG_ATOL (1e-12); files, metadata, topics, types, counts, log times, stamps, names and
    every other non-float field exactly.
    """
    subprocess.run([sys.executable, str(ROOT / 'scripts' / 'make_sample_bags.py'), '--output',
                    str(tmp_path)], check=True, stdout=subprocess.PIPE, timeout=300)
    names = sorted(bag.name for bag in (ROOT / 'bags').iterdir() if bag.is_dir())
    assert sorted(bag.name for bag in tmp_path.iterdir()) == names
    for name in names:
        assert assert_bags_equivalent(ROOT / 'bags' / name, tmp_path / name) > 0, name


def test_bag_comparison_is_exact_but_for_float_rounding(tmp_path):
    """The regeneration check passes last-bit float noise and nothing else."""
    def bag(folder, stamp=SECOND, position=1.0, joint='b', velocity=0.5):
        return write_bag(tmp_path / folder / 'bag', [
            Record('/joint_states', SECOND, joint_state(stamp, ['a', joint], [0.0, position],
                                                        [velocity, 0.0])),
            Record('/odom', SECOND, odometry(SECOND, (velocity, 0, 0, 0, 0, 0)))])

    reference = bag('reference')
    assert assert_bags_equivalent(reference, bag('ulp', position=np.nextafter(1.0, 2.0),
                                                 velocity=0.5 + 1e-16)) == 2
    for changed in (bag('value', position=1.0 + 1e-9), bag('velocity', velocity=0.5001),
                    bag('stamp', stamp=SECOND + 1), bag('name', joint='c')):
        with pytest.raises(AssertionError):
            assert_bags_equivalent(reference, changed)
