"""
The monitor's settings as ROS parameters: one table for the node and the replay tool.

The node declares each entry (with its description, range and read-only flag); the replay tool
reads the same defaults and the same ``--params-file`` YAML, so both run with identical
settings.  Pure Python: no ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

from tosm_monitor.monitor import MonitorSettings
import yaml

__all__ = ['NODE_NAME', 'ParameterSpec', 'PARAMETERS', 'defaults', 'load_params_file',
           'monitor_settings']

NODE_NAME = 'tosm_monitor'


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: default, description, read-only flag and float range."""

    default: Any
    description: str
    read_only: bool = True
    limits: Optional[Tuple[float, float]] = None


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
}
"""Parameters beside ``robot_config``, the thresholds (defaults from the robot config),
``platform_inertia`` (default from the robot config) and the payloads (one pair per arm)."""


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


def load_params_file(path: Union[str, Path], node_name: str = NODE_NAME) -> Dict[str, Any]:
    """
    Read a ROS 2 parameters YAML (``node: ros__parameters: …``, ``/**`` wildcard too).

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
    for key in ('/**', node_name, f'/{node_name}'):
        section = data.get(key)
        if isinstance(section, Mapping) and isinstance(section.get('ros__parameters'), Mapping):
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
        hysteresis=float(v['hysteresis']), min_dwell=float(v['min_dwell']))
