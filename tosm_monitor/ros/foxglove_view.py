"""
Foxglove: the layout of the monitor's outputs, and a live view of them without ROS.

``layout`` builds the Foxglove layout installed as ``config/foxglove/tosm_monitor.json``
(``scripts/make_foxglove_layout.py`` writes it) with the Foxglove SDK's typed layout
builders, which follow the app's own panel schemas: a 3D panel with ``~/markers`` and
``~/critical_axis`` in the base frame, a plot of φ (``~/state``) with its warn and critical
thresholds and the predicted φ(h), an indicator of ``~/alarm`` (OK / WARN / CRITICAL / STALE)
and the ``/diagnostics`` summary.  The same topics and types are in the node's output and in
the scored bag of ``tosm_replay --write-bag``, so the layout serves both.

``LiveView`` serves the node's outputs over the Foxglove WebSocket protocol (the SDK's
server): one channel per output topic, the node's topic name, CDR-encoded with the ROS 2
message definition as its schema, so the Foxglove app decodes them as from a ROS 2 bag and the
layout applies unchanged.  A message is serialised only while a client subscribes to its
channel.  ``foxglove-sdk`` is imported only here, only when a view or a layout is asked for.
"""

from __future__ import annotations

from typing import Dict, Optional

from rclpy.serialization import serialize_message
from tosm_monitor.ros import outputs

__all__ = ['LiveView', 'OUTPUT_TYPES', 'layout']

# The node's outputs a live view serves (relative to the node), and their types.
OUTPUT_TYPES = {'state': 'sensor_msgs/msg/JointState', 'margin': 'std_msgs/msg/Float64',
                'axis_margins': 'std_msgs/msg/Float64MultiArray',
                'tip_over_moments': 'std_msgs/msg/Float64MultiArray',
                'critical_axis': 'visualization_msgs/msg/Marker',
                'zmp': 'geometry_msgs/msg/PointStamped',
                'predicted_margin': 'std_msgs/msg/Float64MultiArray',
                'time_to_critical': 'std_msgs/msg/Float64',
                'alarm': 'diagnostic_msgs/msg/DiagnosticArray',
                'markers': 'visualization_msgs/msg/MarkerArray',
                '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}

_STATE_INDEX = {name: k for k, name in enumerate(outputs.STATE_SCALARS)}
_LEVEL_COLOURS = (('0', '#2ca02c', 'OK'), ('1', '#ffbf00', 'WARN'), ('2', '#d62728', 'CRITICAL'),
                  ('3', '#7f7f7f', 'STALE (no fresh margin)'))


def layout(node: str = '/tosm_monitor', frame: str = 'base_link'):
    """
    Return the Foxglove layout of the monitor's outputs.

    Parameters
    ----------
    node
        Fully qualified name of the monitor node (its outputs are ``node/...``).
    frame
        The robot's base frame, which the 3D panel follows.

    Returns
    -------
    foxglove.layouts.Layout
        Its ``to_json()`` is the layout file that the Foxglove app imports.

    """
    import foxglove.layouts as fl

    def state(name: str) -> str:
        return f'{node}/state.position[{_STATE_INDEX[name]}]'

    def series(name: str, label: str, colour: str, style: str = 'solid'):
        return fl.PlotSeries(value=state(name), label=label, color=colour, line_style=style,
                             timestamp_method='headerStamp')

    scene = fl.ThreeDeePanel(
        title='support polygon, critical axis, CoM and ZMP',
        config=fl.ThreeDeeConfig(
            follow_tf=frame,
            topics={f'{node}/markers': fl.BaseRendererRosMarkerTopicSettings(visible=True),
                    f'{node}/critical_axis': fl.BaseRendererRosMarkerTopicSettings(
                        visible=True)}))
    plot = fl.PlotPanel(
        title='tip-over stability margin φ',
        config=fl.PlotConfig(
            paths=[series('margin', 'φ', '#1f77b4'),
                   series('predicted.margin', 'φ(h) predicted', '#9467bd', 'dotted'),
                   series('warn_threshold', 'warn', '#ffbf00', 'dashed'),
                   series('critical_threshold', 'critical', '#d62728', 'dashed')],
            show_legend=True, y_axis_label='φ', is_synced=True))
    alarm = fl.IndicatorPanel(
        title='alarm',
        config=fl.IndicatorConfig(
            path=f'{node}/alarm.status[0].level', style='background',
            rules=[fl.IndicatorRule(operator='=', raw_value=value, color=colour, label=label)
                   for value, colour, label in _LEVEL_COLOURS],
            fallback_color='#7f7f7f', fallback_label='no alarm received'))
    diagnostics = fl.DiagnosticsSummaryPanel(
        title='diagnostics', config=fl.DiagnosticsSummaryConfig(topic_to_render='/diagnostics'))
    return fl.Layout(content=fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=3, content=scene),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(proportion=3, content=plot),
            fl.SplitItem(proportion=1, content=alarm),
            fl.SplitItem(proportion=2, content=diagnostics)]))]))


class LiveView:
    """
    The node's outputs over the Foxglove WebSocket protocol.

    Parameters
    ----------
    topics
        Output name (``OUTPUT_TYPES``' keys) to its fully qualified topic name.
    port
        TCP port (0: any free port, see ``port``).
    host
        Address to listen on.
    name
        Server name shown in the Foxglove app.

    """

    def __init__(self, topics: Dict[str, str], port: int = 8765, host: str = '0.0.0.0',
                 name: str = 'tosm_monitor'):
        import foxglove
        typestore = outputs._jazzy()
        self._context = foxglove.Context()
        self._channels = {}
        for output, topic in topics.items():
            msgtype = OUTPUT_TYPES[output]
            definition, _ = typestore.generate_msgdef(msgtype, ros_version=2)
            schema = foxglove.Schema(name=msgtype, encoding='ros2msg',
                                     data=definition.encode())
            self._channels[output] = foxglove.Channel(
                topic, schema=schema, message_encoding='cdr', context=self._context)
        self._server = foxglove.start_server(name=name, host=host, port=port,
                                             context=self._context)

    @property
    def port(self) -> int:
        """Return the TCP port the server listens on."""
        return self._server.port

    def wants(self, output: str) -> bool:
        """Return whether a client subscribes to ``output`` now."""
        channel = self._channels.get(output)
        return channel is not None and channel.has_sinks()

    def predicts(self) -> bool:
        """Return whether a client subscribes to an output that carries the prediction."""
        return any(self.wants(name) for name in ('state', 'predicted_margin',
                                                 'time_to_critical'))

    def log(self, output: str, message, time_ns: int, cdr: Optional[bytes] = None) -> None:
        """
        Send ``message`` (an rclpy message) on ``output``'s channel, if a client subscribes.

        ``cdr`` gives its serialisation when the caller has it (``~/state``:
        ``outputs.CycleMessages.state``); otherwise rclpy serialises it.  ``time_ns`` is its
        log time.
        """
        channel = self._channels.get(output)
        if channel is None or not channel.has_sinks():
            return
        channel.log(bytes(cdr if cdr is not None else serialize_message(message)),
                    log_time=time_ns)

    def close(self) -> None:
        """Stop the server."""
        self._server.stop()
