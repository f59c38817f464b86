"""
A copy of a bag with the online node's output topics added, for RViz or Foxglove.

The computed messages are built by ``outputs`` (the node's own builders) and serialised by
rclpy, so they are byte for byte what the node would publish, under the node's topic names.
``~/state`` is the exception (``_state_cdr``).
"""

from __future__ import annotations

from pathlib import Path
import shutil

import numpy as np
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
          'markers': 'visualization_msgs/msg/MarkerArray'}


def _state_cdr(state, typestore) -> bytes:
    """
    Serialise a ``~/state`` JointState with rosbags rather than rclpy.

    rclpy's ``serialize_message`` returns rmw_fastrtps' *estimated* size, which reserves
    alignment for every empty float64 sequence (``velocity``, ``effort``: 4-8 bytes each) and
    leaves those bytes uninitialised at the end; rosbags (and other strict readers) then
    refuse the message ("CDR message size mismatch").  On the wire the node's messages have
    their exact size; rosbags writes that exact size.
    """
    t = typestore.types
    header = t['std_msgs/msg/Header'](
        stamp=t['builtin_interfaces/msg/Time'](sec=state.header.stamp.sec,
                                               nanosec=state.header.stamp.nanosec),
        frame_id=state.header.frame_id)
    empty = np.empty(0)
    message = t['sensor_msgs/msg/JointState'](
        header=header, name=list(state.name), position=np.array(state.position),
        velocity=empty, effort=empty)
    return typestore.serialize_cdr(message, 'sensor_msgs/msg/JointState')


def write_scored_bag(source: Path, target: Path, series: ScoredSeries,
                     evaluator: StabilityEvaluator, settings: MonitorSettings,
                     markers_period: float = 0.1) -> None:
    """
    Write ``target`` (rosbag2, MCAP): every message of ``source`` plus the node's outputs.

    ``~/markers`` is written every ``markers_period`` [s] of stamps (0: never), ``~/alarm`` on
    each change of level, the other topics for every evaluated state.
    """
    bag = open_bag(source)
    if target.exists():
        shutil.rmtree(target)
    frame = evaluator.robot.config.base_frame
    messages = outputs.CycleMessages(frame, evaluator.polygon.n_axes)
    try:
        with Writer(target, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            original = {topic: writer.add_connection(topic, msgtype, typestore=bag.typestore)
                        for topic, msgtype in bag.topics.items()}
            for message in bag.messages(list(bag.topics)):
                writer.write(original[message.topic], message.log_time, message.data)
            jazzy = get_typestore(Stores.ROS2_JAZZY)
            added = {name: writer.add_connection(f'/{NODE_NAME}/{name}', msgtype,
                                                 typestore=jazzy)
                     for name, msgtype in _TYPES.items()}
            level = None
            next_markers = None
            for k in range(len(series)):
                output = series.output(k)
                time_ns = (output.stamp_ns if output.stamp_ns is not None
                           else round(output.stamp * 1e9))
                stamp = outputs.Time(sec=time_ns // 1_000_000_000,
                                     nanosec=time_ns % 1_000_000_000)
                messages.fill(output.result, stamp)
                messages.fill_state(output.result, output.level,
                                    (settings.warn, settings.critical), k + 1, stamp,
                                    output.prediction)
                writer.write(added['state'], time_ns, _state_cdr(messages.state, jazzy))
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
    finally:
        bag.close()
