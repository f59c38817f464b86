#!/usr/bin/env python3
"""
Write the sample bags in ``bags/`` deterministically (rosbag2, MCAP storage).

Each scenario is a kinematic trajectory of the monitored joints and of the platform,
sampled like a real robot's drivers: sensor_msgs/JointState with positions and velocities
on ``/joint_states`` and nav_msgs/Odometry (twist in the child frame) on ``/odom``.  See
``bags/README.md`` for what each bag shows.

Run ``python scripts/make_sample_bags.py`` to rewrite every bag; ``--only NAME`` for one.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import math
from pathlib import Path
import shutil
import sys
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tosm_monitor.core.robot import RobotModel  # noqa: E402
from tosm_monitor.resources import robot_config_path  # noqa: E402

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
START = 1_700_000_000.0      # [s] bag start time (a fixed epoch, so the bags are reproducible)


def smoothstep(t: np.ndarray, t0: float, t1: float) -> Tuple[np.ndarray, np.ndarray]:
    """Return the quintic 0 -> 1 transition over [t0, t1] and its time derivative [1/s]."""
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    value = s ** 3 * (10 - 15 * s + 6 * s * s)
    rate = 30 * s ** 2 * (1 - s) ** 2 / (t1 - t0)
    return value, rate


@dataclass
class Scenario:
    """A trajectory: joint positions and velocities, platform twist, as functions of time."""

    name: str
    robot: str
    duration: float                     # [s]
    joint_rate: float                   # [Hz]
    odom_rate: float                    # [Hz]
    joints: Callable[[RobotModel, np.ndarray], Tuple[np.ndarray, np.ndarray]]
    twist: Callable[[np.ndarray], np.ndarray]
    description: str


def _move(robot: RobotModel, t: np.ndarray, waypoints: Sequence[Tuple[float, float, str]]
          ) -> Tuple[np.ndarray, np.ndarray]:
    """Blend between reference postures: (start [s], end [s], posture) segments."""
    q = np.repeat(robot.posture(waypoints[0][2])[None, :], len(t), axis=0)
    dq = np.zeros_like(q)
    current = robot.posture(waypoints[0][2])
    for t0, t1, posture in waypoints[1:]:
        target = robot.posture(posture)
        s, ds = smoothstep(t, t0, t1)
        q += np.outer(s, target - current)
        dq += np.outer(ds, target - current)
        current = target
    return q, dq


def _reference_joints(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    q, dq = _move(robot, t, [(0, 0, 'home'), (1.0, 3.0, 'zero'), (9.0, 11.0, 'home')])
    # 5.5 s - 9 s: joints 1-3 of both arms swing, up to π/2 rad/s.
    window, dwindow = smoothstep(t, 5.5, 6.5)
    closing, dclosing = smoothstep(t, 8.0, 9.0)
    envelope, denvelope = window * (1 - closing), dwindow * (1 - closing) - window * dclosing
    omega, amplitude = 2.0, math.pi / 4
    swing = amplitude * np.sin(omega * (t - 6.0))
    dswing = amplitude * omega * np.cos(omega * (t - 6.0))
    for arm in robot.config.arms:
        for joint in arm.joints[:3]:
            k = robot.joint_names.index(joint)
            q[:, k] += envelope * swing
            dq[:, k] += envelope * dswing + denvelope * swing
    return q, dq


def _reference_twist(t: np.ndarray) -> np.ndarray:
    """Drive forward to 2 m/s (3 s - 5 s) and brake hard to rest (5.0 s - 5.6 s)."""
    up, _ = smoothstep(t, 3.0, 5.0)
    down, _ = smoothstep(t, 5.0, 5.6)
    twist = np.zeros((len(t), 6))
    twist[:, 0] = 2.0 * up * (1 - down)
    return twist


def _drive_brake(speed: float, t_up: Tuple[float, float], t_down: Tuple[float, float]
                 ) -> Callable[[np.ndarray], np.ndarray]:
    """Return a twist profile: smooth ramp to ``speed`` [m/s] over t_up, back to 0 over t_down."""
    def twist(t: np.ndarray) -> np.ndarray:
        up, _ = smoothstep(t, *t_up)
        down, _ = smoothstep(t, *t_down)
        out = np.zeros((len(t), 6))
        out[:, 0] = speed * up * (1 - down)
        return out
    return twist


def _at_rest(t: np.ndarray) -> np.ndarray:
    return np.zeros((len(t), 6))


def _first_joints(robot: RobotModel, arm: int, count: int = 3) -> List[int]:
    return [robot.joint_names.index(j) for j in robot.config.arms[arm].joints[:count]]


def _ramped(t: np.ndarray, t0: float, t1: float, ramp: float) -> Tuple[np.ndarray, np.ndarray]:
    """Return a smooth 0 -> 1 -> 0 envelope on [t0, t1] and its derivative [1/s]."""
    up, dup = smoothstep(t, t0, t0 + ramp)
    down, ddown = smoothstep(t, t1 - ramp, t1)
    return up * (1 - down), dup * (1 - down) - up * ddown


def _table2(robot: RobotModel, configuration: float) -> np.ndarray:
    """Return home with the left arm in a Table 2 configuration [c, c, c, 0, 0, 0] [rad]."""
    q = robot.posture('home')
    for k in _first_joints(robot, 0):
        q[k] = configuration
    for k in _first_joints(robot, 0, 6)[3:]:
        q[k] = 0.0
    return q


def _static_reach(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Left arm from home to Table 2 configuration 1 (1-4 s), then held still."""
    home, reach = robot.posture('home'), _table2(robot, math.pi / 2)
    s, ds = smoothstep(t, 1.0, 4.0)
    return home + np.outer(s, reach - home), np.outer(ds, reach - home)


def _constant_speed(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Left joints 1-3 from Table 2 configuration 2 at +π/2 rad/s (ramped in/out in 0.5 s)."""
    q = np.repeat(_table2(robot, math.pi / 3)[None, :], len(t), axis=0)
    dq = np.zeros_like(q)
    envelope, _ = _ramped(t, 1.0, 5.0, 0.5)
    speed = math.pi / 2 * envelope
    angle = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(t))])
    for k in _first_joints(robot, 0):
        q[:, k] += angle
        dq[:, k] = speed
    return q, dq


def _constant_acceleration(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Left joints 1-3 from rest in Table 2 configuration 3: -π/2 rad/s² for 1 s, then back."""
    q = np.repeat(_table2(robot, math.pi / 6)[None, :], len(t), axis=0)
    dq = np.zeros_like(q)
    alpha = -math.pi / 2
    speeding = np.clip(t - 1.0, 0.0, 1.0)          # 1-2 s: accelerate at alpha
    braking = np.clip(t - 2.0, 0.0, 1.0)           # 2-3 s: decelerate at -alpha to rest
    angle = 0.5 * alpha * speeding ** 2 + alpha * braking - 0.5 * alpha * braking ** 2
    speed = alpha * speeding - alpha * braking
    for k in _first_joints(robot, 0):
        q[:, k] += angle
        dq[:, k] = speed
    return q, dq


def _arms_forward(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    return _move(robot, t, [(0, 0, 'home'), (0.5, 2.0, 'zero')])


def _tiago_reach(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    return _move(robot, t, [(0, 0, 'home'), (0.5, 2.5, 'reach_out')])


def _tiago_fling(robot: RobotModel, t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Both arms flung from home to reach_out in 0.8 s (about twice the rated joint speed)."""
    return _move(robot, t, [(0, 0, 'home'), (1.0, 1.8, 'reach_out')])


SCENARIOS: Dict[str, Scenario] = {
    'reference_reach_brake': Scenario(
        'reference_reach_brake', 'reference_dual_arm', 12.0, 200.0, 50.0,
        _reference_joints, _reference_twist,
        'arms reach forward (1-3 s), the platform drives to 2 m/s (3-5 s) and brakes hard to '
        'rest in 0.6 s (CRITICAL), joints 1-3 swing at up to π/2 rad/s (5.5-9 s, WARN), '
        'arms return home (9-11 s)'),
    'reference_static_reach': Scenario(
        'reference_static_reach', 'reference_dual_arm', 8.0, 100.0, 50.0,
        _static_reach, _at_rest,
        "paper's static case: the left arm moves slowly to Table 2 configuration 1 "
        '[π/2, π/2, π/2, 0, 0, 0] (1-4 s) and holds it; the right arm stays home'),
    'reference_joint_speed': Scenario(
        'reference_joint_speed', 'reference_dual_arm', 6.0, 100.0, 50.0,
        _constant_speed, _at_rest,
        "paper's speed case: from Table 2 configuration 2, left joints 1-3 turn at "
        '+π/2 rad/s (1-5 s, ramped in and out over 0.5 s)'),
    'reference_joint_accel': Scenario(
        'reference_joint_accel', 'reference_dual_arm', 5.0, 100.0, 50.0,
        _constant_acceleration, _at_rest,
        "paper's acceleration case: from rest in Table 2 configuration 3, left joints 1-3 "
        'accelerate at -π/2 rad/s² for 1 s (1-2 s), then decelerate to rest (2-3 s)'),
    'reference_tip_over': Scenario(
        'reference_tip_over', 'reference_dual_arm', 4.0, 100.0, 100.0,
        _arms_forward, _drive_brake(3.0, (0.5, 2.5), (3.0, 3.25)),
        'arms stretched forward, the platform drives to 3 m/s and crashes to rest in 0.25 s '
        '(peak -22 m/s²): φ < 0 over the front axis, the robot tips over'),
    'tiago_reach_brake': Scenario(
        'tiago_reach_brake', 'tiago_dual', 8.0, 100.0, 50.0,
        _tiago_reach, _drive_brake(1.0, (3.0, 5.0), (5.5, 6.5)),
        'TIAGo++: torso up and both arms out (0.5-2.5 s), drives to 1 m/s (3-5 s) and brakes '
        'to rest in 1 s'),
    'tiago_tip_over': Scenario(
        'tiago_tip_over', 'tiago_dual', 2.5, 100.0, 50.0,
        _tiago_fling, _at_rest,
        'TIAGo++ flings both arms from home to reach_out in 0.8 s: φ < 0, it tips (the '
        'MuJoCo cross-check shows the same motion really tipping the robot)'),
}


def _stamp(seconds: float):
    sec = math.floor(seconds)
    return TYPESTORE.types['builtin_interfaces/msg/Time'](
        sec=int(sec), nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def write_bag(scenario: Scenario, folder: Path) -> Path:
    """Write one scenario's bag into ``folder/<name>`` (replacing it); return its path."""
    robot = RobotModel.load(robot_config_path(scenario.robot))
    types = TYPESTORE.types
    header_t, joint_state_t = types['std_msgs/msg/Header'], types['sensor_msgs/msg/JointState']
    odom_t = types['nav_msgs/msg/Odometry']
    geometry = {name: types[f'geometry_msgs/msg/{name}'] for name in
                ('Pose', 'PoseWithCovariance', 'Twist', 'TwistWithCovariance', 'Vector3',
                 'Point', 'Quaternion')}
    t_joint = np.arange(0.0, scenario.duration, 1.0 / scenario.joint_rate)
    t_odom = np.arange(0.0, scenario.duration, 1.0 / scenario.odom_rate)
    q, dq = scenario.joints(robot, t_joint)
    twist = scenario.twist(t_odom)
    position_x = np.concatenate([[0.0], np.cumsum(twist[1:, 0] * np.diff(t_odom))])
    events: List[Tuple[float, str, bytes]] = []
    names = list(robot.joint_names)
    for k, t in enumerate(t_joint):
        msg = joint_state_t(header=header_t(stamp=_stamp(START + t), frame_id=''), name=names,
                            position=q[k].copy(), velocity=dq[k].copy(),
                            effort=np.zeros(0))
        events.append((t, '/joint_states',
                       TYPESTORE.serialize_cdr(msg, joint_state_t.__msgtype__)))
    covariance = np.zeros(36)
    for k, t in enumerate(t_odom):
        v = geometry['Vector3']
        msg = odom_t(
            header=header_t(stamp=_stamp(START + t), frame_id='odom'),
            child_frame_id=robot.config.base_frame,
            pose=geometry['PoseWithCovariance'](
                pose=geometry['Pose'](position=geometry['Point'](x=position_x[k], y=0.0, z=0.0),
                                      orientation=geometry['Quaternion'](x=0.0, y=0.0, z=0.0,
                                                                         w=1.0)),
                covariance=covariance),
            twist=geometry['TwistWithCovariance'](
                twist=geometry['Twist'](linear=v(x=twist[k, 0], y=twist[k, 1], z=twist[k, 2]),
                                        angular=v(x=twist[k, 3], y=twist[k, 4],
                                                  z=twist[k, 5])),
                covariance=covariance))
        events.append((t, '/odom', TYPESTORE.serialize_cdr(msg, odom_t.__msgtype__)))
    events.sort(key=lambda e: (e[0], e[1]))
    path = folder / scenario.name
    if path.exists():
        shutil.rmtree(path)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {
            '/joint_states': writer.add_connection('/joint_states', joint_state_t.__msgtype__,
                                                   typestore=TYPESTORE),
            '/odom': writer.add_connection('/odom', odom_t.__msgtype__, typestore=TYPESTORE)}
        for t, topic, data in events:
            writer.write(connections[topic], int(round((START + t) * 1e9)), data)
    return path


def main() -> None:
    """Write the bags."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--only', choices=sorted(SCENARIOS), help='write only this scenario')
    parser.add_argument('--output', type=Path, default=ROOT / 'bags', help='folder')
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    for name in [args.only] if args.only else sorted(SCENARIOS):
        path = write_bag(SCENARIOS[name], args.output)
        size = sum(f.stat().st_size for f in path.iterdir())
        print(f'wrote {path} ({size / 1e6:.2f} MB)')


if __name__ == '__main__':
    main()
