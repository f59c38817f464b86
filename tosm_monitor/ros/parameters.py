"""
The monitor's settings as ROS parameters: one table for the node and the replay tool.

``parameter_table`` lists every parameter of a robot (the fixed ones below, the thresholds,
``platform_inertia`` and the payloads of its arms) with its type, default, description, range
and read-only flag.  The node declares each entry with a descriptor; the replay tool checks
``--params-file`` and ``-p`` values against the same table with ``validate_parameters``
(names, types and ranges as rclpy checks them at declaration, then the checks that need
several values, ``check_together``, which the node runs on every update too), so both run
with identical, identically validated settings.  Pure Python: no ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass
import difflib
import math
from pathlib import Path
import re
from typing import (Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple,
                    Union)

from tosm_monitor.estimation.base_motion import PlatformNoise
from tosm_monitor.monitor import MonitorSettings
import yaml

__all__ = ['NODE_NAME', 'ParameterSpec', 'ParameterValueError', 'PARAMETERS', 'ROBOT_CONFIG',
           'check_together', 'defaults', 'load_params_file', 'monitor_settings',
           'parameter_table', 'params_files', 'parse_override', 'section_applies',
           'unused_params_files', 'validate_parameters']

NODE_NAME = 'tosm_monitor'


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: default, description, read-only flag and float range."""

    default: Any
    description: str
    read_only: bool = True
    limits: Optional[Tuple[float, float]] = None

    @property
    def type_name(self) -> str:
        """Return the ROS parameter type its default gives (rclpy's static typing)."""
        return _type_name(self.default)


class ParameterValueError(ValueError):
    """A parameter value that the node would refuse; the message names it and what is allowed."""

    def __init__(self, name: str, value: Any, allowed: str):
        super().__init__(f'parameter {name} = {value!r}: {allowed}')
        self.name, self.value, self.allowed = name, value, allowed


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, (list, tuple)):
        kinds = {_type_name(v) for v in value}
        if len(kinds) == 1 and kinds <= {'bool', 'integer', 'double', 'string'}:
            return f'{kinds.pop()}_array'
        return 'mixed list' if value else 'empty list'
    return type(value).__name__


PARAMETERS: Dict[str, ParameterSpec] = {
    'joint_state_topics': ParameterSpec(
        ['joint_states'], 'sensor_msgs/JointState topics, merged by joint name'),
    'odom_topic': ParameterSpec('odom', "nav_msgs/Odometry topic; '' = platform at rest"),
    'odom_child_frame': ParameterSpec(
        '', "required Odometry child_frame_id: '' = the robot's base frame, '*' = any"),
    'use_imu': ParameterSpec(False, 'use sensor_msgs/Imu: orientation for the gravity '
                             'direction, linear acceleration for the platform'),
    'imu_topic': ParameterSpec('imu', 'sensor_msgs/Imu topic'),
    'imu_frame': ParameterSpec('', "IMU frame in the robot model; '' = the message's frame_id"),
    'imu_timeout': ParameterSpec(0.1, 'largest stamp difference between IMU and joint state '
                                 '[s]', True, (0.001, 10.0)),
    'cutoff_hz': ParameterSpec(25.0, 'low-pass cut-off of the velocity/acceleration '
                               'estimates [Hz]', True, (0.1, 1000.0)),
    'joint_timeout': ParameterSpec(0.1, 'largest age of a joint value vs the newest joint '
                                   'state [s]', True, (0.001, 10.0)),
    'odom_timeout': ParameterSpec(0.2, 'largest stamp difference between odometry and joint '
                                  'state [s]', True, (0.001, 10.0)),
    'max_gap': ParameterSpec(0.1, 'a longer gap between two samples restarts the filters [s]',
                             True, (0.001, 10.0)),
    'stale_timeout': ParameterSpec(0.5, 'no margin for this long makes the alarm and '
                                   'diagnostics STALE [s]', True, (0.001, 60.0)),
    'diagnostics_period': ParameterSpec(1.0, 'period of /diagnostics [s]', True, (0.01, 60.0)),
    'markers_period': ParameterSpec(0.1, 'period of ~/markers [s], 0 = off', True,
                                    (0.0, 60.0)),
    'log_period': ParameterSpec(1.0, 'period of the margin log line [s], 0 = off', True,
                                (0.0, 3600.0)),
    'hysteresis': ParameterSpec(0.02, 'φ must clear a threshold by this to leave its level '
                                '[-]', False, (0.0, 1.0)),
    'min_dwell': ParameterSpec(0.5, 'the calmer level must hold this long before '
                               'de-escalating [s]', False, (0.0, 60.0)),
    'estimator': ParameterSpec(
        'kalman', "joint and platform estimator: 'kalman' (README R9k) or 'lowpass' (R9)"),
    'prediction_horizon': ParameterSpec(
        0.2, 'horizon of ~/predicted_margin, ~/time_to_critical and the predicted values of '
        '~/state [s] (Kalman estimator; 0 = off)', True, (0.0, 5.0)),
    'kalman.joint_resolution': ParameterSpec(
        2.0 * math.pi / 2 ** 19, 'encoder resolution of revolute joints [rad] (19 bits per '
        'revolution); position noise = resolution / √12', True, (1e-9, 0.1)),
    'kalman.prismatic_resolution': ParameterSpec(
        1e-6, 'encoder resolution of prismatic joints [m]', True, (1e-9, 0.1)),
    'kalman.joint_velocity_noise': ParameterSpec(
        0.01, 'σ of measured joint velocities [rad/s]', True, (1e-9, 100.0)),
    'kalman.prismatic_velocity_noise': ParameterSpec(
        0.001, 'σ of measured prismatic joint velocities [m/s]', True, (1e-9, 100.0)),
    'kalman.joint_snap_psd': ParameterSpec(
        1e4, "process noise: spectral density of the joints' snap [rad²/s⁷]", True,
        (1e-9, 1e15)),
    'kalman.prismatic_snap_psd': ParameterSpec(
        1e2, 'process noise of prismatic joints [m²/s⁷]', True, (1e-9, 1e15)),
    'kalman.joint_clock': ParameterSpec(
        'estimated', "joint sample times: 'estimated' (a regular clock behind jittered "
        "stamps, when the stamps look like one) or 'stamps'"),
    'kalman.clock_gain': ParameterSpec(
        0.02, 'gain of the sampling-clock tracker [-]', True, (1e-4, 1.0)),
    'kalman.warmup': ParameterSpec(
        0.0, "time from a filter's first sample to its first estimate, at least [s] (the "
        'estimate also waits until the sigma of its joint accelerations is within 2x its '
        'steady value: ~12 samples of 19-bit positions at 500 Hz)', True,
        (0.0, 10.0)),
    'kalman.joint_noise_window': ParameterSpec(
        32, 'residuals per joint (of the joints in motion; one every 32 samples once measured) '
        "over which the joints' position noise is measured from their third differences (an "
        'encoder finer than configured, or exact simulated positions): the filter weighs the '
        'positions by it, down to 1/64 of the configured and never above it; the bound holds '
        'for white noise, as of an encoder (0 = the configured noise only, e.g. for a driver '
        'that low-passes its positions) [-]', True, (0, 100000)),
    'kalman.odom_linear_noise': ParameterSpec(
        0.01, 'σ of the odometry linear velocity [m/s]', True, (1e-9, 100.0)),
    'kalman.odom_angular_noise': ParameterSpec(
        0.01, 'σ of the odometry angular velocity [rad/s]', True, (1e-9, 100.0)),
    'kalman.imu_accel_noise': ParameterSpec(
        0.02, 'σ of one IMU specific-force sample [m/s²]', True, (1e-9, 100.0)),
    'kalman.imu_gyro_noise': ParameterSpec(
        0.002, 'σ of one IMU angular-velocity sample [rad/s]', True, (1e-9, 100.0)),
    'kalman.platform_linear_psd': ParameterSpec(
        1e3, "process noise of the platform's linear jerk rate while it manoeuvres, with an IMU "
        '[m²/s⁷]',
        True, (1e-9, 1e15)),
    'kalman.platform_linear_psd_without_imu': ParameterSpec(
        1e4, "process noise of the platform's linear jerk rate while no IMU is fused (odometry "
        'alone): from 10-50 Hz velocities the filter needs more of it to follow a braking '
        'onset [m²/s⁷]', True, (1e-9, 1e15)),
    'kalman.platform_angular_psd': ParameterSpec(
        3e3, "process noise of the platform's yaw jerk rate while it manoeuvres [rad²/s⁷]",
        True, (1e-9, 1e15)),
    'kalman.platform_tilt_psd': ParameterSpec(
        10.0, "process noise of the platform's roll and pitch jerk rates while it manoeuvres "
        '[rad²/s⁷]: a robot on its wheels does not roll or pitch until it tips', True,
        (1e-9, 1e15)),
    'kalman.platform_quiet_ratio': ParameterSpec(
        1e-3, "the platform's process noise while it cruises, as a fraction of the "
        'manoeuvring one: with an IMU the filter mixes both models by how well each predicts '
        '(IMM) [-]',
        True, (1e-9, 1.0)),
    'kalman.platform_quiet_time': ParameterSpec(
        2.0, 'mean time the platform cruises between manoeuvres (model switching rate) [s]',
        True, (1e-3, 1e6)),
    'kalman.platform_manoeuvre_time': ParameterSpec(
        0.5, 'mean time a manoeuvre of the platform lasts (model switching rate) [s]', True,
        (1e-3, 1e6)),
    'kalman.gravity_time_constant': ParameterSpec(
        0.5, 'low-pass of the gravity direction from the IMU orientation [s]', True,
        (1e-3, 100.0)),
    'kalman.imu_bias_prior': ParameterSpec(
        0.1, 'σ of the accelerometer bias before it is estimated [m/s²]', True, (1e-6, 100.0)),
    'kalman.imu_bias_walk': ParameterSpec(
        1e-6, 'spectral density of the accelerometer bias drift [m²/s⁵]', True, (0.0, 1.0)),
    'kalman.imu_gyro_bias_prior': ParameterSpec(
        0.05, 'σ of the gyro bias before it is estimated [rad/s]', True, (1e-6, 10.0)),
    'kalman.imu_gyro_bias_walk': ParameterSpec(
        1e-8, 'spectral density of the gyro bias drift [rad²/s³]', True, (0.0, 1.0)),
    'kalman.imu_noise_window': ParameterSpec(
        100, "IMU samples over which the IMU's noise is measured from its second differences "
        '(vibration, or a sensor better than its datasheet): the filter weighs the IMU by '
        'it, down to 1% of the datasheet σ; 0 = the datasheet σ only [-]', True,
        (0, 100000)),
    'kalman.imu_outlier_dof': ParameterSpec(
        4.0, "degrees of freedom ν of the IMU's Student-t noise: a sample far from the "
        'prediction (a jolt of the mount) is weighed down by as much as it is off instead of '
        'followed; 0 = Gaussian noise [-]', True, (0.0, 1e6)),
    'kalman.rate_timeouts': ParameterSpec(
        2.5, 'odometry and IMU are stale after max(timeout, this many of their periods); a '
        'gap over max(max_gap, this many periods) restarts the platform filter [-]', True,
        (1.0, 100.0)),
    'limits_margin': ParameterSpec(
        0.05, 'node: ~/acceleration_limits keeps every φ_i >= critical_threshold + this '
        '(R13) [-]', True, (-10.0, 10.0)),
    'emergency_deceleration': ParameterSpec(
        2.0, "node: the base's emergency-stop deceleration, for ~/emergency_stop_margin "
        '(R13) [m/s²]', True, (0.0, 1e3)),
    'max_stamp_ahead': ParameterSpec(
        1.0, 'node: an input stamped more than this after the node clock is rejected '
        '(future_stamp) [s]', True, (0.0, 1e9)),
    'joint_limit_tolerance': ParameterSpec(
        math.pi, 'a JointState position beyond its URDF limits by more than this is rejected '
        '(limit_exceeded: an overflow, degrees sent as radians) [rad]', True, (0.0, 1e3)),
    'prismatic_limit_tolerance': ParameterSpec(
        0.1, 'the same for a prismatic joint [m]', True, (0.0, 1e3)),
    'locked_joint_tolerance': ParameterSpec(
        0.005, 'a joint the robot config locks but JointStates move is reported (diagnostics '
        'WARN, replay summary) when its deviation could change a tip-over moment by more than '
        'this fraction of TOM_norm [-]', True, (1e-6, 10.0)),
}
"""Parameters beside ``robot_config``, the thresholds (defaults from the robot config),
``platform_inertia`` (default from the robot config) and the payloads (one pair per arm)."""

ROBOT_CONFIG = ParameterSpec('reference_dual_arm', 'bundled robot name or robot YAML path')
ROS_PARAMETERS = {'use_sim_time': ParameterSpec(False, "ROS's own: the node clock follows "
                                                '/clock (the replay uses message stamps)')}
"""Parameters every rclpy node has; accepted in files, not used by the replay."""
QOS_OVERRIDES = 'qos_overrides.'
"""Prefix of the node's QoS override parameters (rclpy's); accepted, not used by the replay."""


def parameter_table(config: Any = None, arms: Optional[Iterable[str]] = None
                    ) -> Dict[str, ParameterSpec]:
    """
    Return every parameter of the node for a robot, with its default and limits.

    Parameters
    ----------
    config
        The robot's ``RobotConfig``: thresholds, ``platform_inertia`` and payload defaults
        come from it.  None: generic defaults, the payloads of ``arms``.
    arms
        Arm names to list payload parameters for when ``config`` is None (a replay whose
        robot is detected per bag).

    """
    table: Dict[str, ParameterSpec] = {'robot_config': ROBOT_CONFIG}
    table.update(PARAMETERS)
    warn = config.warn_threshold if config is not None else 0.3
    critical = config.critical_threshold if config is not None else 0.1
    inertia = config.platform_inertia if config is not None else True
    table['platform_inertia'] = ParameterSpec(
        bool(inertia), "include the platform's own inertia (false: the paper's exact form)")
    table['warn_threshold'] = ParameterSpec(float(warn), 'WARN when φ <= this [-]', False,
                                            (-10.0, 10.0))
    table['critical_threshold'] = ParameterSpec(
        float(critical), 'CRITICAL when φ <= this [-]; below warn_threshold', False,
        (-10.0, 10.0))
    if config is not None:
        payloads = [(arm.name, arm.payload) for arm in config.arms
                    if arm.end_effector is not None]
    else:
        payloads = [(name, None) for name in (arms or ())]
    for arm, payload in payloads:
        mass = float(payload.mass) if payload is not None else 0.0
        com = [float(c) for c in payload.com] if payload is not None else [0.0, 0.0, 0.0]
        table[f'payload.{arm}.mass'] = ParameterSpec(
            mass, f'payload at the {arm} end effector [kg]', False, (0.0, 1000.0))
        table[f'payload.{arm}.com'] = ParameterSpec(
            com, f'payload centre of mass in the {arm} end-effector frame [m], 3 values', False)
    return table


def _a(kind: str) -> str:
    kind = kind.replace('_', ' ')
    return f"{'an' if kind[0] in 'aeiou' else 'a'} {kind}"


def _allowed(spec: ParameterSpec) -> str:
    if spec.limits is not None:
        return f'{_a(spec.type_name)} in [{spec.limits[0]:g}, {spec.limits[1]:g}]'
    return _a(spec.type_name)


def _check_value(name: str, value: Any, spec: ParameterSpec) -> None:
    expected, given = spec.type_name, _type_name(value)
    if expected == 'empty list':
        expected = 'string_array'
    if given != expected and not (expected.endswith('_array') and given == 'empty list'):
        hint = ''
        if expected == 'double' and given == 'integer':
            hint = f' (write {value}.0: ROS parameters are typed, an integer is not a double)'
        elif expected == 'double_array' and given in ('integer_array', 'mixed list'):
            hint = ' (write every element with a decimal point)'
        raise ParameterValueError(name, value,
                                  f'expected {_allowed(spec)}, got {_a(given)}{hint}')
    if expected == 'double' and not math.isfinite(value):
        raise ParameterValueError(name, value, f'expected a finite value: {_allowed(spec)}')
    if spec.limits is not None and not spec.limits[0] <= value <= spec.limits[1]:
        raise ParameterValueError(name, value, f'out of range: allowed {_allowed(spec)}')


def check_together(values: Mapping[str, Any]) -> None:
    """
    Run the checks that involve several values or element counts (node and replay alike).

    Raises
    ------
    ParameterValueError
        ``warn_threshold`` not above ``critical_threshold``; a payload centre of mass that is
        not 3 finite numbers; a negative or non-finite payload mass; a string parameter
        outside its ``CHOICES``.

    """
    for name, allowed in CHOICES.items():
        if name in values and values[name] not in allowed:
            raise ParameterValueError(name, values[name], f'must be one of {list(allowed)}')
    warn, critical = values.get('warn_threshold'), values.get('critical_threshold')
    if warn is not None and critical is not None and not warn > critical:
        raise ParameterValueError('warn_threshold', warn,
                                  f'must be above critical_threshold ({critical})')
    for name, value in values.items():
        if name.startswith('payload.') and name.endswith('.com'):
            com = list(value) if isinstance(value, (list, tuple)) else []
            if len(com) != 3 or not all(
                    isinstance(c, (int, float)) and math.isfinite(c) for c in com):
                raise ParameterValueError(name, value, 'needs 3 finite values [m]')
        if name.startswith('payload.') and name.endswith('.mass') and not (
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
            raise ParameterValueError(name, value, 'must be >= 0 [kg]')


def validate_parameters(values: Mapping[str, Any], table: Mapping[str, ParameterSpec],
                        source: str = '') -> Dict[str, Any]:
    """
    Check parameter values against the table as the node would; return them.

    Parameters
    ----------
    values
        Parameter values by name (from a params file and ``-p`` overrides); the node's
        ``qos_overrides.*`` are left out of the result.
    table
        ``parameter_table`` of the robot.
    source
        Where the values come from, for the message (e.g. the params file).

    Raises
    ------
    ParameterValueError
        An unknown name (with the closest known one), a value of the wrong type, out of its
        range, or failing ``check_together``.

    """
    known = dict(table)
    known.update(ROS_PARAMETERS)
    where = f' (in {source})' if source else ''
    # QoS overrides (any topic name) change how the node talks, not what it computes; the
    # plan topics (node only) what it checks beside the margins.
    values = {name: value for name, value in values.items()
              if not name.startswith(QOS_OVERRIDES) and name != 'plan_topics'}
    for name, value in values.items():
        spec = known.get(name)
        if spec is None:
            close = difflib.get_close_matches(name, list(known), 1, 0.6)
            hint = f'; did you mean {close[0]!r}?' if close else ''
            payloads = sorted({n.split('.')[1] for n in known if n.startswith('payload.')})
            if name.startswith('payload.'):
                hint += f'; arms with a payload: {payloads}'
            raise ParameterValueError(name, value, f'unknown parameter{where}{hint}; known: '
                                      f'{", ".join(sorted(known))}')
        try:
            _check_value(name, value, spec)
        except ParameterValueError as error:
            raise ParameterValueError(name, value, error.allowed + where) from None
    merged = {name: spec.default for name, spec in table.items()}
    merged.update(values)
    check_together(merged)
    return dict(values)


def parse_override(item: str, table: Mapping[str, ParameterSpec]) -> Tuple[str, Any]:
    """
    Parse one ``NAME:=VALUE`` override as ``--ros-args -p`` does (a YAML value).

    A string parameter takes the text as it is (``odom_child_frame:=*`` is the string '*',
    which YAML would read as an alias); quotes around it are removed.

    Raises
    ------
    ParameterValueError
        No ``:=``, or a value that is not YAML.

    """
    name, sep, text = item.partition(':=')
    if not sep or not name:
        raise ParameterValueError(item, item, 'expected NAME:=VALUE')
    spec = table.get(name)
    if spec is not None and spec.type_name == 'string':
        stripped = text.strip()
        if len(stripped) >= 2 and stripped[0] == stripped[-1] and stripped[0] in '\'"':
            stripped = stripped[1:-1]
        return name, stripped
    try:
        return name, yaml.safe_load(text)
    except yaml.YAMLError as error:
        problem = str(error).splitlines()[0]
        raise ParameterValueError(name, text, f'not a YAML value ({problem})') from None


CHOICES = {'estimator': ('kalman', 'lowpass'), 'kalman.joint_clock': ('estimated', 'stamps')}
"""String parameters with a fixed set of values."""


def defaults() -> Dict[str, Any]:
    """Return the default value of every parameter in ``PARAMETERS``."""
    return {name: spec.default for name, spec in PARAMETERS.items()}


def _flatten(values: Mapping[str, Any], prefix: str = '') -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in values.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(_flatten(value, f'{name}.'))
        else:
            out[name] = value
    return out


def section_applies(key: str, node: str) -> bool:
    """
    Return True if a parameters YAML section ``key`` applies to the node ``node``.

    ``node`` is the fully qualified name (``/robot1/tosm_monitor``).  rcl's rules: a key is
    a node's fully qualified name, relative ones from the root (``tosm_monitor`` is
    ``/tosm_monitor``); ``*`` stands for one name or part of one, ``**`` for any number of
    namespaces (``/**`` applies to every node, ``/**/tosm_monitor`` to that name anywhere).
    """
    pattern = ''
    for token in str(key).strip('/').split('/'):
        pattern += ('(/[^/]+)*' if token == '**'
                    else '/' + re.escape(token).replace(r'\*', '[^/]*'))
    return re.fullmatch(pattern or '/', node) is not None


def params_files(argv: Sequence[str]) -> List[str]:
    """Return the ``--params-file`` paths of the ``--ros-args`` sections of a command line."""
    files: List[str] = []
    inside = False
    for k, token in enumerate(argv):
        if token == '--ros-args':
            inside = True
        elif token == '--':
            inside = False
        elif inside and token == '--params-file' and k + 1 < len(argv):
            files.append(argv[k + 1])
    return files


def unused_params_files(argv: Sequence[str], node: str) -> List[Tuple[str, List[str]]]:
    """
    Return (path, its sections) of each params file in ``argv`` with none for ``node``.

    rclpy skips such a file without a word: a file keyed ``tosm_monitor:`` under
    ``-r __ns:=/robot1``, or under another node name.  Files that cannot be read are left
    to rcl, which refuses them at start-up.
    """
    unused = []
    for path in params_files(argv):
        try:
            with open(path) as stream:
                data = yaml.safe_load(stream)
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(data, Mapping) and not any(section_applies(key, node) for key in data):
            unused.append((path, [str(key) for key in data]))
    return unused


def load_params_file(path: Union[str, Path], node_name: str = NODE_NAME) -> Dict[str, Any]:
    """
    Read a ROS 2 parameters YAML: the sections (``key: ros__parameters: …``) for the node.

    Every section that applies to ``/node_name`` by ``section_applies`` (``/**`` too), in
    file order.

    Nested keys are joined with dots (``payload: left: mass`` -> ``payload.left.mass``).

    Raises
    ------
    ValueError
        If the file does not parse or has no parameters for the node.

    """
    try:
        with open(path) as stream:
            data = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f'{path}: cannot read parameters: {error}') from None
    if not isinstance(data, Mapping):
        raise ValueError(f'{path}: not a parameters file')
    found: Dict[str, Any] = {}
    for key, section in data.items():       # in file order, as rcl applies them
        if (section_applies(key, f'/{node_name}') and isinstance(section, Mapping)
                and isinstance(section.get('ros__parameters'), Mapping)):
            found.update(_flatten(section['ros__parameters']))
    if not found:
        raise ValueError(f'{path}: no ros__parameters for {node_name!r} or /**')
    return found


def monitor_settings(values: Mapping[str, Any], base_frame: str, warn: float,
                     critical: float) -> MonitorSettings:
    """
    Build the ``MonitorSettings`` that these parameter values describe.

    Parameters
    ----------
    values
        Parameter values (missing ones take their defaults).
    warn, critical
        The robot config's thresholds: the defaults of ``warn_threshold`` and
        ``critical_threshold``.
    base_frame
        The robot's base frame (what ``odom_child_frame: ''`` means).

    """
    v = defaults()
    v.update(values)
    child = v['odom_child_frame']
    return MonitorSettings(
        cutoff_hz=float(v['cutoff_hz']), joint_timeout=float(v['joint_timeout']),
        odom_timeout=float(v['odom_timeout']), max_gap=float(v['max_gap']),
        require_odometry=bool(v['odom_topic']),
        odom_child_frame=base_frame if child == '' else '' if child == '*' else child,
        use_imu=bool(v['use_imu']), imu_timeout=float(v['imu_timeout']),
        imu_frame=str(v['imu_frame']),
        warn=float(v.get('warn_threshold', warn)),
        critical=float(v.get('critical_threshold', critical)),
        hysteresis=float(v['hysteresis']), min_dwell=float(v['min_dwell']),
        locked_joint_tolerance=float(v['locked_joint_tolerance']),
        joint_limit_tolerance=float(v['joint_limit_tolerance']),
        prismatic_limit_tolerance=float(v['prismatic_limit_tolerance']),
        estimator=str(v['estimator']),
        joint_resolution=float(v['kalman.joint_resolution']),
        prismatic_resolution=float(v['kalman.prismatic_resolution']),
        joint_velocity_noise=float(v['kalman.joint_velocity_noise']),
        prismatic_velocity_noise=float(v['kalman.prismatic_velocity_noise']),
        joint_snap_psd=float(v['kalman.joint_snap_psd']),
        prismatic_snap_psd=float(v['kalman.prismatic_snap_psd']),
        joint_clock=str(v['kalman.joint_clock']), clock_gain=float(v['kalman.clock_gain']),
        kalman_warmup=float(v['kalman.warmup']),
        joint_noise_window=int(v['kalman.joint_noise_window']),
        platform=PlatformNoise(
            odom_linear=float(v['kalman.odom_linear_noise']),
            odom_angular=float(v['kalman.odom_angular_noise']),
            accel=float(v['kalman.imu_accel_noise']), gyro=float(v['kalman.imu_gyro_noise']),
            linear_psd=float(v['kalman.platform_linear_psd']),
            linear_psd_without_imu=float(v['kalman.platform_linear_psd_without_imu']),
            angular_psd=float(v['kalman.platform_angular_psd']),
            tilt_psd=float(v['kalman.platform_tilt_psd']),
            quiet_ratio=float(v['kalman.platform_quiet_ratio']),
            quiet_time=float(v['kalman.platform_quiet_time']),
            manoeuvre_time=float(v['kalman.platform_manoeuvre_time']),
            gravity_time_constant=float(v['kalman.gravity_time_constant']),
            bias_prior=float(v['kalman.imu_bias_prior']),
            bias_walk=float(v['kalman.imu_bias_walk']),
            gyro_bias_prior=float(v['kalman.imu_gyro_bias_prior']),
            gyro_bias_walk=float(v['kalman.imu_gyro_bias_walk']),
            imu_noise_window=int(v['kalman.imu_noise_window']),
            imu_outlier_dof=float(v['kalman.imu_outlier_dof'])),
        rate_timeouts=float(v['kalman.rate_timeouts']),
        prediction_horizon=float(v['prediction_horizon']))
