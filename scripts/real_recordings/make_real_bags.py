#!/usr/bin/env python3
"""
Real wheel odometry + IMU of public recordings, with the reference robot's still arms.

Issue 10: "run real recorded wheel odometry and IMU of a real robot ... with still arms
attached".  The recordings are robot_localization's test bags (ROS 1, BSD-3-Clause,
github.com/cra-ros-pkg/robot_localization, test/):

  husky  test1.bag  Clearpath Husky driven around a parking lot (2015-05-21, recorded by
         the maintainer, Tom Moore): /husky_velocity_controller/odom 10 Hz (child
         base_link), /imu/data 30 Hz, Microstrain 3DM-GX2 in frame imu_link, mounted
         rotated (+90 deg about x, then -90 deg about z), orientation given (REP-145).
         Mount, from the repository's test/test_ekf_localization_node_bag1.test:
         static_transform_publisher 0 -0.3 0.52 -pi/2 0 pi/2 base_link imu_link.
  jackal test2.bag  Clearpath Jackal: /jackal_velocity_controller/odom 50 Hz (child
         base_link), /imu/data 50 Hz in base_link.  Provenance not stated in the
         repository; stamps start at 47.58 s and are exactly periodic (see the report).

The odometry and IMU messages are copied field by field (ROS 1 -> ROS 2 Jazzy types, the
ROS 1 header's seq dropped; stamps, frame ids and values unchanged; log time = the ROS 1
bag's receive time).  Added: sensor_msgs/JointState on /joint_states at 500 Hz for the 12
monitored joints of reference_dual_arm in its posture `home`, constant positions, zero
velocities, stamps on an exact 2 ms grid over the span of the recording's header stamps.

Frames: both odometries have child_frame_id base_link = reference_dual_arm's base frame, so
odom_child_frame needs no change.  The Husky IMU frame imu_link is not in the reference
URDF, and tosm_monitor takes the IMU's placement (R_BI, p_BI) from the robot model, so this
script also writes a derived robot (robot/reference_dual_arm_husky_imu.{urdf,yaml}): the
reference URDF + a fixed frame imu_link on base_link with the Husky's mount rotation, at
(0, -0.3, 0.52 + 0.13228) m (the Husky's base_link is 0.13228 m above the ground, the
reference robot's is on the ground).  Nothing else of the robot changes.

    python make_real_bags.py --husky test1.bag --jackal test2.bag --output OUT
then (see run_replays.sh and README.md here)
    tosm_replay OUT/husky_still_arms --robot OUT/robot/reference_dual_arm_husky_imu.yaml
        --odom-topic /husky_velocity_controller/odom -p use_imu:=true -p imu_topic:=/imu/data
"""

from __future__ import annotations

import argparse
import hashlib
import math
from pathlib import Path
import shutil
from typing import Dict, List, Tuple

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
import yaml

TS = get_typestore(Stores.ROS2_JAZZY)
ROOT = Path(__file__).resolve().parents[2]          # the repository
REFERENCE_YAML = ROOT / 'config' / 'robots' / 'reference_dual_arm.yaml'

JOINT_RATE = 500.0                      # [Hz]
HUSKY_BASE_LINK_HEIGHT = 0.13228        # [m] husky_description: wheel radius - vertical offset
HUSKY_IMU_MOUNT = ((0.0, -0.3, 0.52 + HUSKY_BASE_LINK_HEIGHT), (math.pi / 2, 0.0, -math.pi / 2))

RECORDINGS = {
    # name: (odometry topic, IMU topic)
    'husky': ('/husky_velocity_controller/odom', '/imu/data'),
    'jackal': ('/jackal_velocity_controller/odom', '/imu/data'),
}


def sha256(path: Path) -> str:
    """Return the file's SHA-256 digest (hex)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def home_posture(config: dict) -> Tuple[List[str], List[float]]:
    """Return the monitored joints (arms in order) and their values in posture `home`."""
    robot = config['robot']
    names = [j for arm in robot['arms'] for j in arm['joints']]
    names += list(robot.get('extra_joints', []))
    home = robot['reference_postures']['home']
    return names, [float(home.get(n, 0.0)) for n in names]


def write_robot(output: Path) -> Path:
    """Write the reference robot + a fixed frame imu_link where the Husky's IMU was."""
    folder = output / 'robot'
    folder.mkdir(parents=True, exist_ok=True)
    config = yaml.safe_load(REFERENCE_YAML.read_text())
    urdf = (REFERENCE_YAML.parent / config['robot']['urdf']).read_text()
    (xyz, rpy) = HUSKY_IMU_MOUNT
    frame = ('  <link name="imu_link" />\n'
             '  <joint name="imu_joint" type="fixed">\n'
             '    <parent link="base_link" />\n'
             '    <child link="imu_link" />\n'
             f'    <origin xyz="{xyz[0]!r} {xyz[1]!r} {xyz[2]!r}"'
             f' rpy="{rpy[0]!r} {rpy[1]!r} {rpy[2]!r}" />\n'
             '  </joint>\n')
    assert urdf.rstrip().endswith('</robot>')
    urdf = urdf.rstrip()[:-len('</robot>')] + frame + '</robot>\n'
    (folder / 'reference_dual_arm_husky_imu.urdf').write_text(urdf)
    config['robot']['urdf'] = 'reference_dual_arm_husky_imu.urdf'
    header = ('# Derived by make_real_bags.py: config/robots/reference_dual_arm.yaml, its URDF\n'
              '# + a fixed frame imu_link (the Husky IMU mount of robot_localization\n'
              '# test1.bag).\n')
    path = folder / 'reference_dual_arm_husky_imu.yaml'
    path.write_text(header + yaml.safe_dump(config, sort_keys=False))
    return path


def _stamp(ns: int):
    return TS.types['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(h):
    return TS.types['std_msgs/msg/Header'](stamp=TS.types['builtin_interfaces/msg/Time'](
        sec=h.stamp.sec, nanosec=h.stamp.nanosec), frame_id=h.frame_id)


def _vec(v):
    return TS.types['geometry_msgs/msg/Vector3'](x=v.x, y=v.y, z=v.z)


def _quat(q):
    return TS.types['geometry_msgs/msg/Quaternion'](x=q.x, y=q.y, z=q.z, w=q.w)


def odometry(m):
    g = TS.types
    pose = g['geometry_msgs/msg/Pose'](
        position=g['geometry_msgs/msg/Point'](x=m.pose.pose.position.x, y=m.pose.pose.position.y,
                                              z=m.pose.pose.position.z),
        orientation=_quat(m.pose.pose.orientation))
    twist = g['geometry_msgs/msg/Twist'](linear=_vec(m.twist.twist.linear),
                                         angular=_vec(m.twist.twist.angular))
    return g['nav_msgs/msg/Odometry'](
        header=_header(m.header), child_frame_id=m.child_frame_id,
        pose=g['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=m.pose.covariance),
        twist=g['geometry_msgs/msg/TwistWithCovariance'](twist=twist,
                                                         covariance=m.twist.covariance))


def imu(m):
    return TS.types['sensor_msgs/msg/Imu'](
        header=_header(m.header), orientation=_quat(m.orientation),
        orientation_covariance=m.orientation_covariance,
        angular_velocity=_vec(m.angular_velocity),
        angular_velocity_covariance=m.angular_velocity_covariance,
        linear_acceleration=_vec(m.linear_acceleration),
        linear_acceleration_covariance=m.linear_acceleration_covariance)


def convert(source: Path, name: str, output: Path, names: List[str], positions: List[float],
            keep_early_imu: bool = False) -> Dict[str, object]:
    odom_topic, imu_topic = RECORDINGS[name]
    events = []                       # (log time ns, topic, serialized)
    stamps = []
    with AnyReader([source]) as reader:
        wanted = [c for c in reader.connections if c.topic in (odom_topic, imu_topic)]
        for conn, t, raw in reader.messages(connections=wanted):
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == odom_topic:
                out, msgtype = odometry(m), 'nav_msgs/msg/Odometry'
            else:
                out, msgtype = imu(m), 'sensor_msgs/msg/Imu'
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            events.append((t, conn.topic, TS.serialize_cdr(out, msgtype)))
    period = int(round(1e9 / JOINT_RATE))
    first = -(-min(stamps) // period) * period            # first grid point at/after the data
    last = max(stamps)
    js_t = TS.types['sensor_msgs/msg/JointState']
    count = 0
    for ns in range(first, last + 1, period):
        msg = js_t(header=TS.types['std_msgs/msg/Header'](stamp=_stamp(ns), frame_id=''),
                   name=names, position=np.array(positions, dtype=np.float64),
                   velocity=np.zeros(len(names)), effort=np.zeros(0))
        events.append((ns, '/joint_states', TS.serialize_cdr(msg, js_t.__msgtype__)))
        count += 1
    events.sort(key=lambda e: (e[0], e[1]))
    if not keep_early_imu:
        # tosm_replay (Kalman estimator, use_imu) fails on an IMU message read before the
        # first odometry message (TypeError in PlatformEstimator.snapshot: origin is None).
        first_odom = next(k for k, e in enumerate(events) if e[1] == odom_topic)
        dropped = sum(1 for e in events[:first_odom] if e[1] == imu_topic)
        events = [e for k, e in enumerate(events) if k >= first_odom or e[1] != imu_topic]
    else:
        dropped = 0
    path = output / f'{name}_still_arms'
    if path.exists():
        shutil.rmtree(path)
    types = {odom_topic: 'nav_msgs/msg/Odometry', imu_topic: 'sensor_msgs/msg/Imu',
             '/joint_states': js_t.__msgtype__}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=TS)
                 for topic, msgtype in types.items()}
        for t, topic, data in events:
            writer.write(conns[topic], t, data)
    return {'bag': str(path), 'joint_states': count, 'span_s': (last - first) / 1e9,
            'size_MB': sum(f.stat().st_size for f in path.iterdir()) / 1e6,
            'imu_dropped': dropped}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    for name in RECORDINGS:
        parser.add_argument(f'--{name}', type=Path, help=f'{name} ROS 1 bag')
    parser.add_argument('--output', type=Path, default=Path('out/real_recordings'))
    parser.add_argument('--keep-early-imu', action='store_true',
                        help='keep IMU messages logged before the first odometry message '
                        '(makes tosm_replay -p use_imu:=true fail with the Kalman estimator)')
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    robot = write_robot(args.output)
    print(f'wrote {robot}')
    names, positions = home_posture(yaml.safe_load(REFERENCE_YAML.read_text()))
    for name in RECORDINGS:
        source = getattr(args, name)
        if source is None:
            continue
        info = convert(source, name, args.output, names, positions, args.keep_early_imu)
        print(f"{name}: {source} (sha256 {sha256(source)[:16]}…) -> {info['bag']}: "
              f"{info['joint_states']} joint states over {info['span_s']:.1f} s, "
              f"{info['size_MB']:.1f} MB; {info['imu_dropped']} IMU messages before the first "
              'odometry dropped')


if __name__ == '__main__':
    main()
