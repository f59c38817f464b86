"""
A copy of a bag with the online node's output topics added, for RViz or Foxglove.

The computed messages are built by ``outputs`` (the node's own builders) and serialised by
rclpy, so they are byte for byte what the node would publish, under the node's topic names.
``~/state`` is serialised once and refilled in place (``outputs.CycleMessages.state``).
"""

from __future__ import annotations

from pathlib import Path
import shutil
from typing import List, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Header
from tosm_monitor import outputs
from tosm_monitor.bag_reading import open_bag
from tosm_monitor.monitor import MonitorSettings, ScoredSeries
from tosm_monitor.parameters import NODE_NAME
from tosm_monitor.stability import StabilityEvaluator

__all__ = ['write_scored_bag']

_TYPES = {'state': 'sensor_msgs/msg/JointState', 'margin': 'std_msgs/msg/Float64',
          'axis_margins': 'std_msgs/msg/Float64MultiArray',
          'tip_over_moments': 'std_msgs/msg/Float64MultiArray',
          'critical_axis': 'visualization_msgs/msg/Marker',
          'zmp': 'geometry_msgs/msg/PointStamped',
          'alarm': 'diagnostic_msgs/msg/DiagnosticArray',
          'diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
          'markers': 'visualization_msgs/msg/MarkerArray'}


def write_scored_bag(source: Path, target: Path, series: ScoredSeries,
                     evaluator: StabilityEvaluator, settings: MonitorSettings,
                     markers_period: float = 0.1, diagnostics_period: float = 1.0,
                     stale_timeout: float = 0.5, log_ns: Optional[Sequence[int]] = None
                     ) -> List[str]:
    """
    Write ``target`` (rosbag2, MCAP): every message of ``source`` plus the node's outputs.

    ``~/markers`` is written every ``markers_period`` [s] of stamps (0: never), ``~/alarm`` on
    each change of level, ``/diagnostics`` every ``diagnostics_period`` [s] (the node's status
    name, level and message, with its summary values; STALE ``stale_timeout`` after the last
    margin before a gap in the data), the other topics for every evaluated state.

    Each output is logged when its input was (``log_ns``, per state [ns]: the joint state's
    log time), as a node beside the recorder publishes it, never before its input; its header
    keeps the input's stamp.  Without ``log_ns`` the stamps are the log times.

    Returns
    -------
    list of str
        Warnings: the recorded outputs of a node that the copy holds the replay's of.

    """
    bag = open_bag(source)
    if target.exists():
        shutil.rmtree(target)
    frame = evaluator.robot.config.base_frame
    robot = evaluator.robot.config.name
    diagnostic_name = outputs.status_name(f'/{NODE_NAME}', outputs.DIAGNOSTIC_TASK)
    messages = outputs.CycleMessages(frame, evaluator.polygon.n_axes)
    try:
        with Writer(target, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            names = {name: '/diagnostics' if name == 'diagnostics' else f'/{NODE_NAME}/{name}'
                     for name in _TYPES}
            # A bag recorded beside the node holds its outputs: the scored copy has the
            # replay's instead (not both on one topic); /diagnostics is shared by every node,
            # so the replay's statuses join the recorded ones on its connection.
            replaced = sorted(topic for topic in bag.topics
                              if topic in names.values() and topic != '/diagnostics')
            copied = [topic for topic in bag.topics if topic not in replaced]
            original = {topic: writer.add_connection(
                topic, bag.topics[topic], typestore=bag.typestore,
                offered_qos_profiles=bag.qos.get(topic, [])) for topic in copied}
            for message in bag.messages(copied):
                writer.write(original[message.topic], message.log_time, message.data)
            jazzy = get_typestore(Stores.ROS2_JAZZY)
            added = {name: original[topic] if topic in original and bag.topics[topic]
                     == _TYPES[name] else writer.add_connection(topic, _TYPES[name],
                                                                typestore=jazzy)
                     for name, topic in names.items()}
            level = None
            next_markers = next_diagnostics = None
            previous_ns = previous_log = None
            stale_ns = round(stale_timeout * 1e9)
            for k in range(len(series)):
                output = series.output(k)
                stamp_ns = (output.stamp_ns if output.stamp_ns is not None
                            else round(output.stamp * 1e9))
                time_ns = stamp_ns if log_ns is None else int(log_ns[k])
                stamp = outputs.nanoseconds_to_stamp(stamp_ns)
                messages.fill(output.result, stamp)
                messages.fill_state(output.result, output.level,
                                    (settings.warn, settings.critical), k + 1, stamp,
                                    output.prediction)
                writer.write(added['state'], time_ns, messages.state)
                for name, msg in (('margin', messages.margin),
                                  ('axis_margins', messages.axis_margins),
                                  ('tip_over_moments', messages.tip_over_moments),
                                  ('critical_axis', messages.critical_axis),
                                  ('zmp', messages.zmp)):
                    writer.write(added[name], time_ns, serialize_message(msg))
                if output.level != level:
                    level = output.level
                    alarm = outputs.alarm_message(
                        stamp, level, float(output.result.margin),
                        int(output.result.critical_axis),
                        f'{level.name}: φ = {float(output.result.margin):+.3f}',
                        evaluator.robot.config.name)
                    writer.write(added['alarm'], time_ns, serialize_message(alarm))
                if markers_period > 0 and (next_markers is None or output.stamp >= next_markers):
                    next_markers = output.stamp + markers_period
                    header = Header(stamp=stamp, frame_id=frame)
                    markers = outputs.markers(output.result, evaluator.polygon,
                                              evaluator.center_of_mass(output.q), header,
                                              settings.warn, settings.critical)
                    writer.write(added['markers'], time_ns, serialize_message(markers))
                if previous_ns is not None and stamp_ns - previous_ns > stale_ns:
                    gap = (stamp_ns - previous_ns) * 1e-9
                    stale_at = previous_ns + stale_ns             # the node went STALE here
                    writer.write(added['diagnostics'], previous_log + stale_ns,
                                 serialize_message(outputs.diagnostic_array(
                                     outputs.nanoseconds_to_stamp(stale_at),
                                     DiagnosticStatus.STALE,
                                     f'no margin for {gap:.2f} s: a gap in the data', robot,
                                     [], diagnostic_name)))
                    next_diagnostics = None
                previous_ns, previous_log = stamp_ns, time_ns
                if diagnostics_period > 0 and (next_diagnostics is None
                                               or output.stamp >= next_diagnostics):
                    next_diagnostics = output.stamp + diagnostics_period
                    margin, axis = float(output.result.margin), int(output.result.critical_axis)
                    status, text = outputs.margin_status(output.level, margin, axis)
                    writer.write(added['diagnostics'], time_ns, serialize_message(
                        outputs.diagnostic_array(
                            stamp, status, text, robot,
                            outputs.margin_values(output.level, margin, axis, output.stamp)
                            + [('source', 'tosm_replay: the per-input statistics are the '
                                "node's only")], diagnostic_name)))
    finally:
        bag.close()
    return [f'scored bag: the recorded {", ".join(replaced)} replaced by the replay\'s'] \
        if replaced else []
