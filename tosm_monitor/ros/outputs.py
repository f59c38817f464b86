"""
Output messages of the monitor: margins, critical axis, ZMP, alarm, diagnostics, markers.

ROS message builders (std_msgs, geometry_msgs, diagnostic_msgs, visualization_msgs); the
node publishes them and the replay tool serialises the same messages into bags.

Message choices:

* ``~/margin`` std_msgs/Float64: φ.
* ``~/axis_margins`` and ``~/tip_over_moments`` std_msgs/Float64MultiArray: φ_i and TOM_i
  [N·m], one dimension labelled ``axis`` of size n, axes in the order of the robot's support
  polygon (counter-clockwise, axis 1 = index 0).
* ``~/critical_axis`` visualization_msgs/Marker: stamped with the input time in the base
  frame; ``id`` = the critical axis index (0-based), ``points`` = its endpoints p_i, p_{i+1},
  ``text`` = a readable label.  A LINE_STRIP, so RViz draws it as is.
* ``~/zmp`` geometry_msgs/PointStamped: the ZMP in the base frame (NaN when undefined).
* ``~/state`` sensor_msgs/JointState used as a stamped list of named float64 values: the
  whole cycle in one message (``state_names`` gives the layout; README "One state per
  cycle" says why a standard type).
* ``~/alarm`` diagnostic_msgs/DiagnosticArray with one status: level OK / WARN / ERROR
  (= CRITICAL) / STALE (no fresh margin), message, and values ``alarm`` (OK, WARN, CRITICAL,
  STALE), ``margin``, ``critical_axis``.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Iterable, List, Optional, Sequence, Tuple

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped
import numpy as np
from std_msgs.msg import ColorRGBA, Float64, Float64MultiArray, Header, MultiArrayDimension
from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.core.acceleration_limits import AdmissibleSet
from tosm_monitor.core.polygon import SupportPolygon
from tosm_monitor.core.stability import StabilityResult
from visualization_msgs.msg import Marker, MarkerArray

__all__ = ['ALARM_NAME', 'ALARM_TASK', 'DIAGNOSTIC_NAME', 'DIAGNOSTIC_TASK', 'CycleMessages',
           'Time', 'alarm_message', 'axis_array', 'critical_axis_marker', 'diagnostic_array',
           'STATE_SCALARS', 'hardware_id', 'margin_status', 'margin_values', 'markers',
           'nanoseconds_to_stamp', 'seconds_to_stamp', 'state_names',
           'status_name']

ALARM_TASK = 'tip-over alarm'
DIAGNOSTIC_TASK = 'tip-over stability'
ALARM_NAME = f'tosm_monitor: {ALARM_TASK}'            # the names of /tosm_monitor's statuses
DIAGNOSTIC_NAME = f'tosm_monitor: {DIAGNOSTIC_TASK}'


def status_name(node: str, task: str) -> str:
    """
    Return a status name ``node: task`` (diagnostic_updater's), node = its qualified name.

    ``node`` is the fully qualified node name (``/robot1/tosm_monitor`` gives
    ``robot1/tosm_monitor: tip-over stability``): two monitors in two namespaces publish to
    one ``/diagnostics`` and must be told apart.
    """
    return f'{node.lstrip("/")}: {task}'


def hardware_id(robot: str, namespace: str) -> str:
    """Return the statuses' hardware id: the robot's name, under its namespace if any."""
    prefix = namespace.strip('/')
    return f'{prefix}/{robot}' if prefix else robot


_STAMP = struct.Struct('<iI')             # builtin_interfaces/Time in little-endian CDR
# ~/state: the scalars first, in this order, then three blocks of n per-axis values.
STATE_SCALARS = ('sequence', 'margin', 'alarm_level', 'warn_threshold', 'critical_threshold',
                 'critical_axis',
                 'critical_axis.start_x', 'critical_axis.start_y',
                 'critical_axis.end_x', 'critical_axis.end_y',
                 'zmp.x', 'zmp.y', 'zmp.z', 'zmp.distance',
                 'predicted.horizon', 'predicted.margin', 'predicted.time_to_critical')
STATE_AXIS_BLOCKS = ('margin', 'tip_over_moment', 'predicted_margin')


def _state_template(frame_id: str, names: List[str]) -> Tuple[bytearray, int]:
    """
    Return ``~/state``'s CDR bytes with NaN values, and the offset of its first value.

    The names and the frame never change, so the node serialises the message once (with
    rosbags: the exact size) and then writes only the stamp (bytes 4-11, after the CDR
    encapsulation header) and the float64 values (``position``, followed only by the empty
    ``velocity`` and ``effort``: two 4-byte counts) into these bytes, which rclpy publishes
    as they are.  rclpy would convert every name of every message (~31 µs with 29 names)
    and, serialising, return rmw_fastrtps' *estimated* size, with uninitialised bytes after
    the empty float64 sequences that strict readers (rosbags) refuse.
    """
    t = _jazzy().types
    header = t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](sec=0, nanosec=0),
                                      frame_id=frame_id)
    empty = np.empty(0)
    message = t['sensor_msgs/msg/JointState'](
        header=header, name=list(names), position=np.full(len(names), np.nan),
        velocity=empty, effort=empty)
    data = bytearray(_jazzy().serialize_cdr(message, 'sensor_msgs/msg/JointState',
                                            little_endian=True))
    if data[:2] != b'\x00\x01':                     # CDR, little endian: what is written
        raise RuntimeError('~/state template: not little-endian CDR')
    return data, len(data) - 8 - 8 * len(names)


@functools.lru_cache(maxsize=1)
def _jazzy():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def state_names(n_axes: int) -> List[str]:
    """
    Return the names of ``~/state``'s values, in the order of ``position``.

    The scalars of ``STATE_SCALARS`` (indices 0-16), then ``axis_i.margin`` for i = 1..n,
    ``axis_i.tip_over_moment`` [N·m] and ``axis_i.predicted_margin``: the per-axis block b
    (0, 1, 2) starts at index 17 + b·n, axes in polygon order.
    """
    return list(STATE_SCALARS) + [f'axis_{i}.{block}' for block in STATE_AXIS_BLOCKS
                                  for i in range(1, n_axes + 1)]


_LEVEL_BYTES = {AlarmLevel.OK: DiagnosticStatus.OK, AlarmLevel.WARN: DiagnosticStatus.WARN,
                AlarmLevel.CRITICAL: DiagnosticStatus.ERROR}


def seconds_to_stamp(seconds: float) -> Time:
    """Return a builtin_interfaces/Time for a time in seconds."""
    sec = math.floor(seconds)
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=int(sec), nanosec=nanosec)


def nanoseconds_to_stamp(nanoseconds: int) -> Time:
    """Return a builtin_interfaces/Time for a time in integer nanoseconds (exact)."""
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def axis_array(values: Sequence[float]) -> Float64MultiArray:
    """Return per-axis values as a Float64MultiArray with one dimension labelled ``axis``."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='axis', size=len(values), stride=len(values))]
    msg.data = [float(v) for v in values]
    return msg


def _point(p: Iterable[float]) -> Point:
    x, y, z = (float(c) for c in p)
    return Point(x=x, y=y, z=z)


def critical_axis_marker(result: StabilityResult, header: Header) -> Marker:
    """
    Return the critical axis as a LINE_STRIP marker.

    Always ``id`` 0, so that RViz and Foxglove replace it each cycle (an id per axis would
    leave old axes drawn); the axis (1-based) and φ are in ``text``.
    """
    i = int(result.critical_axis)
    marker = critical_axis_marker_template(header)
    marker.points = [_point(p) for p in result.critical_edge]
    marker.text = f'axis {i + 1}: φ = {float(result.margin):+.3f}'
    return marker


class CycleMessages:
    """
    The per-cycle messages, allocated once and refilled for each evaluated state.

    Building rclpy messages costs tens of µs each; ``publish`` serialises immediately, so
    refilling the same objects is safe.  ``fill`` writes all five; the node fills only the
    messages of outputs that have subscribers, one ``fill_*`` method each.  The per-axis
    arrays are preallocated ``array.array('d')`` objects written in place through numpy
    views, and the marker keeps its two endpoint objects: no per-cycle list or array is
    built, and the values are bit for bit those of the result.

    Parameters
    ----------
    frame_id
        Frame of the stamped messages (the base frame).
    n_axes
        Number of tip-over axes (the length of the per-axis arrays).

    """

    def __init__(self, frame_id: str, n_axes: int):
        self.margin = Float64()
        self.axis_margins = axis_array([0.0] * n_axes)
        self.tip_over_moments = axis_array([0.0] * n_axes)
        self._axis_margins = np.frombuffer(self.axis_margins.data, dtype=np.float64)
        self._tip_over_moments = np.frombuffer(self.tip_over_moments.data, dtype=np.float64)
        header = Header(frame_id=frame_id)
        self.critical_axis = critical_axis_marker_template(header)
        self._ends = (Point(), Point())
        self.critical_axis.points = list(self._ends)
        self.zmp = PointStamped(header=Header(frame_id=frame_id))
        self.predicted_margin = Float64MultiArray()
        self.predicted_margin.layout.dim = [MultiArrayDimension(
            label='min_then_axis', size=n_axes + 1, stride=n_axes + 1)]
        self.predicted_margin.data = [0.0] * (n_axes + 1)
        self._predicted = np.frombuffer(self.predicted_margin.data, dtype=np.float64)
        self.time_to_critical = Float64()
        self._state_cdr, offset = _state_template(frame_id, state_names(n_axes))
        self._state = np.frombuffer(self._state_cdr, dtype='<f8',
                                    count=len(STATE_SCALARS) + 3 * n_axes, offset=offset)
        self._n_axes = n_axes

    @property
    def state(self) -> bytes:
        """``~/state`` as serialised CDR (sensor_msgs/JointState), for publish or a bag."""
        return bytes(self._state_cdr)

    def fill_state(self, result: StabilityResult, level: AlarmLevel,
                   thresholds: Tuple[float, float], sequence: int, stamp: Time,
                   prediction=None) -> None:
        """
        Write one cycle into ``state`` (layout: ``state_names``), stamped ``stamp``.

        Parameters
        ----------
        result
            The core's result.
        level
            Alarm level after this cycle (``alarm_level`` 0 OK, 1 WARN, 2 CRITICAL).
        thresholds
            The alarm's (warn, critical) thresholds of this cycle (live parameters).
        sequence
            Number of this cycle, counted from 1 for every evaluated joint state whether
            published or not: a gap tells a consumer that it lost messages.
        stamp
            The joint state's stamp.
        prediction
            A ``monitor.Prediction`` (Kalman estimator), or None: the ``predicted.*`` and
            ``axis_i.predicted_margin`` values are then NaN.

        """
        values = self._state
        n = self._n_axes
        (start_x, start_y, _), (end_x, end_y, _) = result.critical_edge.tolist()
        zmp_x, zmp_y, zmp_z = result.zmp.tolist()
        values[:14] = (sequence, result.margin, int(level), thresholds[0], thresholds[1],
                       int(result.critical_axis) + 1, start_x, start_y, end_x, end_y,
                       zmp_x, zmp_y, zmp_z, result.zmp_distance)
        base = len(STATE_SCALARS)
        values[base:base + n] = result.margins
        values[base + n:base + 2 * n] = result.tom
        if prediction is None:
            values[14:17] = math.nan
            values[base + 2 * n:] = math.nan
        else:
            values[14:17] = (prediction.horizon, prediction.result.margin,
                             prediction.time_to_critical)
            values[base + 2 * n:] = prediction.result.margins
        _STAMP.pack_into(self._state_cdr, 4, stamp.sec, stamp.nanosec)

    def fill_prediction(self, prediction) -> None:
        """
        Write a ``monitor.Prediction`` into ``predicted_margin`` and ``time_to_critical``.

        ``predicted_margin.data`` = [φ(h), φ_1(h), …, φ_n(h)]; ``time_to_critical`` [s], inf
        when φ is not falling.
        """
        self._predicted[0] = prediction.result.margin
        self._predicted[1:] = prediction.result.margins
        self.time_to_critical.data = float(prediction.time_to_critical)

    def fill(self, result: StabilityResult, stamp: Time) -> None:
        """Write one result into all the messages, stamped ``stamp``."""
        self.fill_margin(result)
        self.fill_axis_margins(result)
        self.fill_tip_over_moments(result)
        self.fill_critical_axis(result, stamp)
        self.fill_zmp(result, stamp)

    def fill_margin(self, result: StabilityResult) -> None:
        """Write φ into ``margin``."""
        self.margin.data = float(result.margin)

    def fill_axis_margins(self, result: StabilityResult) -> None:
        """Write φ_i into ``axis_margins``."""
        self._axis_margins[:] = result.margins

    def fill_tip_over_moments(self, result: StabilityResult) -> None:
        """Write TOM_i into ``tip_over_moments``."""
        self._tip_over_moments[:] = result.tom

    def fill_critical_axis(self, result: StabilityResult, stamp: Time) -> None:
        """Write the critical axis (endpoints, label; one id) into ``critical_axis``."""
        i = int(result.critical_axis)
        marker = self.critical_axis
        marker.header.stamp = stamp
        for point, end in zip(self._ends, result.critical_edge.tolist()):
            point.x, point.y, point.z = end
        marker.text = f'axis {i + 1}: φ = {float(result.margin):+.3f}'

    def fill_zmp(self, result: StabilityResult, stamp: Time) -> None:
        """Write the ZMP into ``zmp``."""
        self.zmp.header.stamp = stamp
        self.zmp.point.x, self.zmp.point.y, self.zmp.point.z = result.zmp.tolist()


def critical_axis_marker_template(header: Header) -> Marker:
    """Return the fixed part of the critical-axis marker."""
    marker = Marker(header=header, ns='critical_axis', type=Marker.LINE_STRIP,
                    action=Marker.ADD)
    marker.scale.x = 0.03
    marker.color = ColorRGBA(r=1.0, g=0.0, b=1.0, a=1.0)
    marker.pose.orientation.w = 1.0
    return marker


def _values(pairs: Iterable[Tuple[str, object]]) -> List[KeyValue]:
    return [KeyValue(key=str(k), value=str(v)) for k, v in pairs]


def alarm_message(stamp: Time, level: Optional[AlarmLevel], margin: float, axis: int,
                  text: str, hardware_id: str, name: str = ALARM_NAME) -> DiagnosticArray:
    """
    Return the alarm state (``level`` None = STALE: no fresh margin).

    The status level is OK, WARN, ERROR for CRITICAL, or STALE.
    """
    status = DiagnosticStatus(
        level=DiagnosticStatus.STALE if level is None else _LEVEL_BYTES[level],
        name=name, message=text, hardware_id=hardware_id)
    status.values = _values([('alarm', 'STALE' if level is None else level.name),
                             ('margin', f'{margin:.6f}'), ('critical_axis', axis + 1)])
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


def margin_values(level: AlarmLevel, margin: float, axis: int, stamp: float
                  ) -> List[Tuple[str, object]]:
    """Return the /diagnostics summary values of a margin (``axis`` 0-based; stamp [s])."""
    return [('margin', f'{margin:.4f}'), ('critical_axis', axis + 1), ('alarm', level.name),
            ('stamp', f'{stamp:.6f}')]


def margin_status(level: AlarmLevel, margin: float, axis: int) -> Tuple[bytes, str]:
    """
    Return the /diagnostics level and message of a fresh margin.

    OK: ``φ = +0.512``; WARN / ERROR (= CRITICAL): ``WARN: φ = +0.213 on axis 3`` (``axis``
    0-based, printed 1-based).
    """
    if level is AlarmLevel.OK:
        return DiagnosticStatus.OK, f'φ = {margin:+.3f}'
    return _LEVEL_BYTES[level], f'{level.name}: φ = {margin:+.3f} on axis {axis + 1}'


def diagnostic_array(stamp: Time, level: bytes, message: str, hardware_id: str,
                     values: Iterable[Tuple[str, object]], name: str = DIAGNOSTIC_NAME
                     ) -> DiagnosticArray:
    """Return the node's /diagnostics message with one status."""
    status = DiagnosticStatus(level=level, name=name, message=message,
                              hardware_id=hardware_id)
    status.values = _values(values)
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


def _margin_colour(margin: float, warn: float, critical: float) -> ColorRGBA:
    """Green above warn, yellow to red between warn and critical, red below."""
    if not math.isfinite(margin) or margin <= critical:
        return ColorRGBA(r=1.0, g=0.0, b=0.0, a=1.0)
    if margin >= warn:
        return ColorRGBA(r=0.0, g=0.8, b=0.0, a=1.0)
    s = (margin - critical) / (warn - critical)
    return ColorRGBA(r=1.0, g=float(s), b=0.0, a=1.0)


ACCELERATION_SCALE = 0.05
"""[m per m/s²] of the admissible-acceleration markers (1 m/s² is drawn 5 cm long)."""
ACCELERATION_BOUND = 20.0
"""[m/s²] an unbounded admissible set is drawn clipped to this."""


def admissible_markers(admissible: AdmissibleSet, origin: np.ndarray, header: Header
                       ) -> List[Marker]:
    """
    Return markers of the admissible planar accelerations (R13) at ``origin`` (B) [m].

    The section at α_z = 0 of the set (a closed line on the ground, ACCELERATION_SCALE m per
    m/s², clipped to ACCELERATION_BOUND) and the current (a_x, a_y) as an arrow from its
    centre: green inside, red outside; namespace ``admissible_accelerations``.
    """
    outline = Marker(header=header, ns='admissible_accelerations', id=0,
                     type=Marker.LINE_STRIP, action=Marker.ADD)
    outline.pose.orientation.w = 1.0
    outline.scale.x = 0.01
    outline.color = ColorRGBA(r=0.2, g=0.6, b=1.0, a=1.0)
    vertices = admissible.section(bound=ACCELERATION_BOUND)
    if len(vertices):
        ring = np.vstack([vertices, vertices[:1]]) * ACCELERATION_SCALE
        outline.points = [_point((origin[0] + x, origin[1] + y, origin[2])) for x, y in ring]
    else:
        outline.action = Marker.DELETE          # no admissible acceleration at all
    arrow = Marker(header=header, ns='admissible_accelerations', id=1, type=Marker.ARROW,
                   action=Marker.ADD)
    arrow.pose.orientation.w = 1.0
    arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.015, 0.03, 0.04    # shaft, head, length
    inside = admissible.contains(admissible.current)
    arrow.color = (ColorRGBA(r=0.1, g=0.8, b=0.1, a=1.0) if inside
                   else ColorRGBA(r=1.0, g=0.0, b=0.0, a=1.0))
    tip = origin + ACCELERATION_SCALE * np.array([admissible.current[0],
                                                  admissible.current[1], 0.0])
    arrow.points = [_point(origin), _point(tip)]
    return [outline, arrow]


def markers(result: StabilityResult, polygon: SupportPolygon, com: np.ndarray,
            header: Header, warn: float, critical: float,
            admissible: Optional[AdmissibleSet] = None) -> MarkerArray:
    """
    Return the RViz markers.

    The support polygon's edges coloured by their margins, the critical axis highlighted,
    the CoM and the ZMP projected on the ground (spheres), a text with φ, and the
    admissible planar accelerations with the current one (``admissible_markers``, on the
    ground below the CoM) when ``admissible`` is given.
    """
    out = []
    edges = Marker(header=header, ns='support_polygon', id=0, type=Marker.LINE_LIST,
                   action=Marker.ADD)
    edges.pose.orientation.w = 1.0
    edges.scale.x = 0.015
    for i in range(polygon.n_axes):
        start, end = polygon.edge(i)
        colour = _margin_colour(float(result.margins[i]), warn, critical)
        edges.points.extend([_point(start), _point(end)])
        edges.colors.extend([colour, colour])
    out.append(edges)
    critical_marker = critical_axis_marker(result, header)
    critical_marker.id = 0
    out.append(critical_marker)
    ground = polygon.vertices[0] @ polygon.normal
    com_ground = com - (com @ polygon.normal - ground) * polygon.normal
    for ns, point, colour in (('com', com_ground, ColorRGBA(r=0.1, g=0.3, b=1.0, a=1.0)),
                              ('zmp', result.zmp, ColorRGBA(r=1.0, g=0.5, b=0.0, a=1.0))):
        sphere = Marker(header=header, ns=ns, id=0, type=Marker.SPHERE, action=Marker.ADD)
        if np.isfinite(point).all():
            sphere.pose.position = _point(point)
        else:
            sphere.action = Marker.DELETE
        sphere.pose.orientation.w = 1.0
        sphere.scale.x = sphere.scale.y = sphere.scale.z = 0.05
        sphere.color = colour
        out.append(sphere)
    text = Marker(header=header, ns='margin', id=0, type=Marker.TEXT_VIEW_FACING,
                  action=Marker.ADD)
    text.pose.position = _point(com_ground + 0.3 * polygon.normal)
    text.pose.orientation.w = 1.0
    text.scale.z = 0.08
    text.color = _margin_colour(float(result.margin), warn, critical)
    text.text = f'φ = {float(result.margin):+.3f}, axis {int(result.critical_axis) + 1}'
    out.append(text)
    if admissible is not None:
        out.extend(admissible_markers(admissible, com_ground, header))
    return MarkerArray(markers=out)
