"""
``tosm_player``: publish a bag's JointState and Odometry topics with their original timing.

A small stand-in for ``ros2 bag play`` (not on PyPI).  Reads rosbag2 bags (MCAP or sqlite3)
and bare ``.mcap`` files with rosbags, and publishes each message at its recorded time
divided by ``--rate``, optionally looping.  Messages are deserialised with the bag's own
definitions, their header stamps shifted by a constant so that they are near the current time
and keep increasing across loops (``--keep-stamps`` leaves them as recorded), serialised
again and published as raw CDR: the subscriber receives exactly the recorded content.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time
from typing import Dict, List, Optional, Sequence

from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores
from tosm_monitor.offline.bag_reading import absolute_topic
from tosm_monitor.ros import ros_context

__all__ = ['BagPlayer', 'main']

PLAYED_TYPES = {'sensor_msgs/msg/JointState': ('sensor_msgs.msg', 'JointState'),
                'nav_msgs/msg/Odometry': ('nav_msgs.msg', 'Odometry'),
                'sensor_msgs/msg/Imu': ('sensor_msgs.msg', 'Imu')}
DEPTH = 100


def _message_class(msgtype: str):
    module, name = PLAYED_TYPES[msgtype]
    return getattr(__import__(module, fromlist=[name]), name)


class BagPlayer(Node):
    """
    Publish the JointState / Odometry / Imu topics of bags.

    Parameters
    ----------
    paths
        Bag folders or ``.mcap`` files.
    rate
        Playback speed factor (2 = twice as fast).
    topics
        Topics to play (default: every JointState, Odometry and Imu topic).
    keep_stamps
        Publish the recorded header stamps (default: shifted to now).
    depth
        History depth of the reliable publishers [messages]: how far a subscriber may fall
        behind before it loses messages.

    """

    def __init__(self, paths: Sequence[Path], rate: float = 1.0,
                 topics: Optional[Sequence[str]] = None, keep_stamps: bool = False,
                 depth: int = DEPTH):
        if not rate > 0.0:
            raise ValueError(f'rate must be > 0, got {rate}')
        if depth < 1:
            raise ValueError(f'depth must be >= 1, got {depth}')
        super().__init__('tosm_player')
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.rate = rate
        self.keep_stamps = keep_stamps
        self._reader = AnyReader([Path(p) for p in paths],
                                 default_typestore=get_typestore(Stores.ROS2_JAZZY))
        self._reader.open()
        chosen = {absolute_topic(t) for t in topics or ()}
        self.connections = [c for c in self._reader.connections if c.msgtype in PLAYED_TYPES
                            and (not chosen or absolute_topic(c.topic) in chosen)]
        if not self.connections:
            raise ValueError(f'no JointState / Odometry / Imu topics to play in {list(paths)}')
        self._topic_publishers: Dict[str, object] = {}
        for connection in self.connections:
            if connection.topic not in self._topic_publishers:
                self._topic_publishers[connection.topic] = self.create_publisher(
                    _message_class(connection.msgtype), connection.topic, qos)
        self.start_ns = self._reader.start_time
        self.duration_ns = max(1, self._reader.end_time - self._reader.start_time)
        self.published = 0

    def close(self) -> None:
        """Close the bags."""
        self._reader.close()

    def play_once(self, loop_index: int = 0, wait_for_subscribers: float = 2.0) -> int:
        """
        Publish every message once, in recorded order and timing; return how many.

        Waits up to ``wait_for_subscribers`` [s] for every publisher to be matched first.
        """
        deadline = time.monotonic() + wait_for_subscribers
        while time.monotonic() < deadline and any(
                p.get_subscription_count() == 0 for p in self._topic_publishers.values()):
            time.sleep(0.05)
        wall_start = time.monotonic()
        # Shift stamps by a whole number of nanoseconds: now, plus one bag length per loop.
        shift_ns = 0 if self.keep_stamps else (
            self.get_clock().now().nanoseconds - self.start_ns)
        count = 0
        for connection, timestamp, raw in self._reader.messages(connections=self.connections):
            due = wall_start + (timestamp - self.start_ns) * 1e-9 / self.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if shift_ns:
                msg = self._reader.deserialize(raw, connection.msgtype)
                stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                stamp_ns += shift_ns
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
                raw = self._reader.typestore.serialize_cdr(msg, connection.msgtype)
            self._topic_publishers[connection.topic].publish(bytes(raw))
            count += 1
        self.published += count
        return count


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(prog='tosm_player', description=__doc__.strip()
                                     .splitlines()[0].split(': ', 1)[1])
    parser.add_argument('bags', nargs='+', type=Path, help='bag folders or .mcap files')
    parser.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1)')
    parser.add_argument('--loop', action='store_true', help='play again and again')
    parser.add_argument('--topics', nargs='*', help='topics to play (default: all supported)')
    parser.add_argument('--keep-stamps', action='store_true',
                        help='publish the recorded header stamps unchanged')
    parser.add_argument('--qos-depth', type=int, default=DEPTH,
                        help='history depth of the reliable publishers (default %(default)s)')
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Play the bags; return the exit code (2: unreadable bag or nothing to play)."""
    args, ros_args = build_parser().parse_known_args(argv)
    ros_context.init(ros_args)      # no executor spins here: either signal interrupts playing
    player = None
    code = 0
    try:
        player = BagPlayer(args.bags, args.rate, args.topics, args.keep_stamps,
                           args.qos_depth)
        topics = sorted({c.topic for c in player.connections})
        player.get_logger().info(f'playing {[str(b) for b in args.bags]} '
                                 f'({player.duration_ns * 1e-9:.1f} s, topics {topics}) '
                                 f'at {args.rate:g}x{", looping" if args.loop else ""}')
        loop = 0
        while True:
            count = player.play_once(loop)
            player.get_logger().info(f'played {count} messages')
            loop += 1
            if not args.loop:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as error:  # unreadable bag: a clear message, not a traceback
        print(f'tosm_player: error: {error}', file=sys.stderr)
        code = 2
    finally:
        if player is not None:
            player.close()
            player.destroy_node()
        ros_context.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
