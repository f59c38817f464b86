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
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.monitor import MonitorSettings, ScoredSeries
from tosm_monitor.offline.bag_reading import open_bag
from tosm_monitor.ros import outputs
from tosm_monitor.ros.parameters import NODE_NAME

__all__ = ['ScoredBagWriter']

_TYPES = {'state': 'sensor_msgs/msg/JointState', 'margin': 'std_msgs/msg/Float64',
          'axis_margins': 'std_msgs/msg/Float64MultiArray',
          'tip_over_moments': 'std_msgs/msg/Float64MultiArray',
          'critical_axis': 'visualization_msgs/msg/Marker',
          'zmp': 'geometry_msgs/msg/PointStamped',
          'alarm': 'diagnostic_msgs/msg/DiagnosticArray',
          'diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
          'markers': 'visualization_msgs/msg/MarkerArray'}


class ScoredBagWriter:
    """
    Write ``target`` (rosbag2, MCAP): every message of ``source`` plus the node's outputs.

    The copy of ``source`` is written when the writer is made; ``add`` then writes the
    outputs of each chunk of scored states, in order (MCAP readers order messages by log
    time), ``close`` finishes the bag.  ``~/markers`` is written every ``markers_period`` [s]
    of stamps (0: never), ``~/alarm`` on each change of level, ``/diagnostics`` every
    ``diagnostics_period`` [s] (the node's status name, level and message, with its summary
    values; STALE ``stale_timeout`` after the last margin before a gap in the data), the
    other topics for every evaluated state.

    Each output is logged when its input was (``log_ns``, per state [ns]: the joint state's
    log time), as a node beside the recorder publishes it, never before its input; its header
    keeps the input's stamp.  Without ``log_ns`` the stamps are the log times.
    """

    def __init__(self, source: Path, target: Path, evaluator: StabilityEvaluator,
                 settings: MonitorSettings, markers_period: float = 0.1,
                 diagnostics_period: float = 1.0, stale_timeout: float = 0.5):
        self.evaluator, self.settings = evaluator, settings
        self.markers_period, self.diagnostics_period = markers_period, diagnostics_period
        self._stale_ns = round(stale_timeout * 1e9)
        self._frame = evaluator.robot.config.base_frame
        self._robot = evaluator.robot.config.name
        self._diagnostic_name = outputs.status_name(f'/{NODE_NAME}', outputs.DIAGNOSTIC_TASK)
        self._messages = outputs.CycleMessages(self._frame, evaluator.polygon.n_axes)
        self._level = self._next_markers = self._next_diagnostics = None
        self._previous_ns = self._previous_log = None
        self._count = 0
        if target.exists():
            shutil.rmtree(target)
        bag = open_bag(source)
        self._writer = Writer(target, version=9, storage_plugin=StoragePlugin.MCAP)
        try:
            self._writer.open()
            names = {name: '/diagnostics' if name == 'diagnostics' else f'/{NODE_NAME}/{name}'
                     for name in _TYPES}
            # A bag recorded beside the node holds its outputs: the scored copy has the
            # replay's instead (not both on one topic); /diagnostics is shared by every node,
            # so the replay's statuses join the recorded ones on its connection.
            self.replaced = sorted(topic for topic in bag.topics
                                   if topic in names.values() and topic != '/diagnostics')
            copied = [topic for topic in bag.topics if topic not in self.replaced]
            writer = self._writer
            original = {topic: writer.add_connection(
                topic, bag.topics[topic], typestore=bag.typestore,
                offered_qos_profiles=bag.qos.get(topic, [])) for topic in copied}
            for message in bag.messages(copied):
                writer.write(original[message.topic], message.log_time, message.data)
            jazzy = get_typestore(Stores.ROS2_JAZZY)
            self._added = {name: original[topic] if topic in original and bag.topics[topic]
                           == _TYPES[name] else writer.add_connection(topic, _TYPES[name],
                                                                      typestore=jazzy)
                           for name, topic in names.items()}
        except BaseException:
            self._writer.close()
            raise
        finally:
            bag.close()

    def add(self, series: ScoredSeries, log_ns: Optional[Sequence[int]] = None) -> None:
        """Write the outputs of the next chunk of scored states (``log_ns``: see above)."""
        settings, evaluator, messages = self.settings, self.evaluator, self._messages
        added, writer = self._added, self._writer
        for k in range(len(series)):
            output = series.output(k)
            self._count += 1
            stamp_ns = (output.stamp_ns if output.stamp_ns is not None
                        else round(output.stamp * 1e9))
            time_ns = stamp_ns if log_ns is None else int(log_ns[k])
            stamp = outputs.nanoseconds_to_stamp(stamp_ns)
            messages.fill(output.result, stamp)
            messages.fill_state(output.result, output.level,
                                (settings.warn, settings.critical), self._count, stamp,
                                output.prediction)
            writer.write(added['state'], time_ns, messages.state)
            for name, msg in (('margin', messages.margin),
                              ('axis_margins', messages.axis_margins),
                              ('tip_over_moments', messages.tip_over_moments),
                              ('critical_axis', messages.critical_axis),
                              ('zmp', messages.zmp)):
                writer.write(added[name], time_ns, serialize_message(msg))
            if output.level != self._level:
                self._level = output.level
                alarm = outputs.alarm_message(
                    stamp, output.level, float(output.result.margin),
                    int(output.result.critical_axis),
                    f'{output.level.name}: φ = {float(output.result.margin):+.3f}',
                    self._robot)
                writer.write(added['alarm'], time_ns, serialize_message(alarm))
            if self.markers_period > 0 and (self._next_markers is None
                                            or output.stamp >= self._next_markers):
                self._next_markers = output.stamp + self.markers_period
                header = Header(stamp=stamp, frame_id=self._frame)
                markers = outputs.markers(output.result, evaluator.polygon,
                                          evaluator.center_of_mass(output.q), header,
                                          settings.warn, settings.critical)
                writer.write(added['markers'], time_ns, serialize_message(markers))
            self._stale(stamp_ns)
            self._previous_ns, self._previous_log = stamp_ns, time_ns
            self._diagnostics(output, stamp, time_ns)

    def _stale(self, stamp_ns: int) -> None:
        """Write the STALE status the node gave in a gap before the state at ``stamp_ns``."""
        previous = self._previous_ns
        if previous is None or stamp_ns - previous <= self._stale_ns:
            return
        gap = (stamp_ns - previous) * 1e-9
        stale_at = previous + self._stale_ns                 # the node went STALE here
        self._writer.write(self._added['diagnostics'], self._previous_log + self._stale_ns,
                           serialize_message(outputs.diagnostic_array(
                               outputs.nanoseconds_to_stamp(stale_at),
                               DiagnosticStatus.STALE,
                               f'no margin for {gap:.2f} s: a gap in the data', self._robot,
                               [], self._diagnostic_name)))
        self._next_diagnostics = None

    def _diagnostics(self, output, stamp, time_ns: int) -> None:
        """Write the periodic status (every ``diagnostics_period`` of stamps)."""
        if not self.diagnostics_period > 0 or (self._next_diagnostics is not None
                                               and output.stamp < self._next_diagnostics):
            return
        self._next_diagnostics = output.stamp + self.diagnostics_period
        margin, axis = float(output.result.margin), int(output.result.critical_axis)
        status, text = outputs.margin_status(output.level, margin, axis)
        self._writer.write(self._added['diagnostics'], time_ns, serialize_message(
            outputs.diagnostic_array(
                stamp, status, text, self._robot,
                outputs.margin_values(output.level, margin, axis, output.stamp)
                + [('source', "tosm_replay: the per-input statistics are the node's only")],
                self._diagnostic_name)))

    def close(self) -> List[str]:
        """Finish the bag; return warnings (the recorded node outputs that were replaced)."""
        self._writer.close()
        return [f'scored bag: the recorded {", ".join(self.replaced)} replaced by the '
                "replay's"] if self.replaced else []

    def abort(self) -> None:
        """Close the writer after a failure (the caller removes the target)."""
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 (the bag is removed anyway)
            pass
