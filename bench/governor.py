#!/usr/bin/env python3
"""
Benchmark the governor's command callback against passthrough, in the same run.

One process, one context: the monitor node (TIAGo++ with 2 kg per arm, the low-pass
estimator) and ``TosmGovernor`` beside it, as ``tosm_governor_node`` runs them.  Before each
command the monitor is fed an odometry and a joint state through its own callbacks (not
timed), then ``TosmGovernor._on_command`` is timed from the Twist in to the Twist published,
at 100 Hz (10 ms apart), in four cases:

* baseline: ``enabled: false``, the same callback passing the command through;
* cruise: a command the limits let through (``free``);
* stop: "stop now" at 1.2 m/s, limited by the admissible deceleration (``tip_over``);
* capped: driving with the arms 60 % of the way to ``reach_out``, the speed cap acting.

The figure the issue's target applies to is the added time: p99 of a case less the
baseline's p99 (target ≤ 1 ms at 100 Hz).  Prints a table, then one JSON line.
Usage: ``python bench/governor.py [--commands 400]``.
"""

import argparse
import json
import sys
import time

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from tosm_monitor.ros.governor_node import TosmGovernor
from tosm_monitor.ros.node import TosmMonitorNode

TARGET_ADDED_P99_US = 1000.0
CASES = ('baseline', 'cruise', 'stop', 'capped')


def _messages(monitor, q: np.ndarray, speed: float):
    """Return an Odometry and a JointState stamped now (the node's clock: fresh, in order)."""
    stamp = monitor.get_clock().now().to_msg()
    odom = Odometry()
    odom.header.stamp = stamp
    odom.child_frame_id = monitor.base_frame
    odom.twist.twist.linear.x = float(speed)
    joints = JointState()
    joints.header.stamp = stamp
    joints.name = list(monitor.robot.joint_names)
    joints.position = [float(v) for v in q]
    joints.velocity = [0.0] * len(q)
    return odom, joints


def _case(monitor, governor, name: str, commands: int) -> list:
    robot = monitor.robot
    home, out = robot.posture('home'), robot.posture('reach_out')
    q = home + 0.6 * (out - home) if name == 'capped' else home
    governor.set_parameters([Parameter('enabled', value=name != 'baseline')])
    order = {'baseline': 0.5, 'cruise': 0.5, 'stop': 0.0, 'capped': 1.5}[name]
    start_speed = {'baseline': 0.5, 'cruise': 0.5, 'stop': 1.2, 'capped': 1.2}[name]
    governor._output = np.array([start_speed, 0.0, 0.0])
    times = []
    msg = Twist()
    for _ in range(commands):
        if name == 'stop':
            governor._output = np.array([start_speed, 0.0, 0.0])    # every command: a stop
        odom, joints = _messages(monitor, q, governor._output[0])
        monitor._on_odometry(odom)
        monitor._on_joint_state(joints, 'joint_states')
        msg.linear.x = order
        start = time.perf_counter()
        governor._on_command(msg)
        times.append((time.perf_counter() - start) * 1e6)
        time.sleep(max(0.0, 0.01 - (time.perf_counter() - start)))
    modes = governor._mode
    return times[commands // 10:], modes          # the first 10 %: warm-up


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--commands', type=int, default=400, help='commands per case')
    args = parser.parse_args(argv)
    context = Context()
    rclpy.init(args=[], context=context)
    try:
        monitor = TosmMonitorNode(context=context, parameter_overrides=[
            Parameter('robot_config', value='tiago_dual'),
            Parameter('estimator', value='lowpass'), Parameter('log_period', value=0.0),
            Parameter('payload.left.mass', value=2.0),
            Parameter('payload.right.mass', value=2.0)])
        governor = TosmGovernor(monitor, context=context, parameter_overrides=[
            Parameter('max_velocity', value=[3.0, 0.0, 3.0]),
            Parameter('min_velocity', value=[-3.0, 0.0, -3.0]),
            Parameter('max_accel', value=[50.0, 0.0, 50.0]),
            Parameter('max_decel', value=[-50.0, 0.0, -50.0]),
            Parameter('stopping_time', value=0.5)])
        # The host's speed, measured in the same run: one core evaluation of the same robot.
        q = monitor.robot.posture('home')
        for _ in range(50):
            monitor.evaluator.evaluate(q)
        start = time.perf_counter()
        for _ in range(2000):
            monitor.evaluator.evaluate(q)
        core_us = (time.perf_counter() - start) / 2000 * 1e6
        results = {}
        for name in CASES:
            times, mode = _case(monitor, governor, name, args.commands)
            results[name] = {'p50_us': float(np.percentile(times, 50)),
                             'p99_us': float(np.percentile(times, 99)),
                             'max_us': float(np.max(times)), 'mode': mode}
        governor.destroy_node()
        monitor.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    base = results['baseline']['p99_us']
    print(f"{'case':<10}{'mode':>12}{'p50 [µs]':>11}{'p99 [µs]':>11}{'max [µs]':>11}"
          f"{'added p99':>11}")
    for name, row in results.items():
        row['added_p99_us'] = row['p99_us'] - base
        print(f"{name:<10}{row['mode']:>12}{row['p50_us']:>11.0f}{row['p99_us']:>11.0f}"
              f"{row['max_us']:>11.0f}{row['added_p99_us']:>11.0f}")
    worst = max(row['added_p99_us'] for row in results.values())
    print(f'added p99 at most {worst:.0f} µs (target ≤ {TARGET_ADDED_P99_US:.0f} µs at 100 Hz); '
          f'one core evaluation here {core_us:.1f} µs (= {worst / core_us:.0f} of them)')
    print(json.dumps({'bench': 'governor', 'commands': args.commands, 'cases': results,
                      'worst_added_p99_us': worst, 'core_evaluation_us': core_us,
                      'target_added_p99_us': TARGET_ADDED_P99_US,
                      'meets_target': worst <= TARGET_ADDED_P99_US}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
