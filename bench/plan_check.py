#!/usr/bin/env python3
"""
Benchmark the plan check (README R15) against evaluating its samples one by one, same run.

For each robot and plan: one arm's joints moving through K points (positions only: the
check estimates velocities and accelerations) over D seconds from the ``home`` posture
towards ``reach_out`` (the reference robot: ``zero``) and back, as a JointTrajectory's
fields (``trajectory_arrays`` on a message-like object, as the node and ``tosm_check
--trajectory`` read it); the platform driving at 0.5 m/s.  Timed: ``trajectory_arrays``
+ ``check_plan`` (the node's work per plan received), against the baseline of the same
samples evaluated one ``evaluate`` call each (the core's single-state path, measured in the
same run).  Median of 7 runs per row.
Prints a table, then one JSON line.
Usage: ``python bench/plan_check.py [--repeats 7]``.
"""

import argparse
import json
import platform
import sys
import time
from types import SimpleNamespace

import numpy as np
from tosm_monitor.core.plan_check import check_plan, sample_plan, trajectory_arrays
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.resources import robot_config_path

PLANS = ((2.0, 5), (5.0, 20), (10.0, 50))     # (duration [s], points)
ROBOTS = ('reference_dual_arm', 'tiago_dual')
TWIST = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])


def _message(robot: RobotModel, duration: float, points: int) -> SimpleNamespace:
    """Return a JointTrajectory-like message of the first arm's joints (positions only)."""
    names = [n for n in robot.config.arms[0].joints if n in robot.joint_names]
    columns = [robot.joint_names.index(n) for n in names]
    postures = robot.config.reference_postures
    home = robot.posture('home')
    out = robot.posture('reach_out' if 'reach_out' in postures else 'zero')
    times = np.linspace(duration / points, duration, points)
    s = np.sin(np.pi * times / duration) ** 2                       # out and back
    positions = home[columns] + s[:, None] * (out - home)[columns]

    def point(t: float, q: np.ndarray) -> SimpleNamespace:
        whole = int(t)
        return SimpleNamespace(time_from_start=SimpleNamespace(
            sec=whole, nanosec=int(round((t - whole) * 1e9))), positions=list(q),
            velocities=[], accelerations=[])
    return SimpleNamespace(joint_names=names,
                           points=[point(t, q) for t, q in zip(times, positions)])


def _median_time(function, repeats: int) -> float:
    function()                                                       # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--repeats', type=int, default=7, help='runs per row (median)')
    args = parser.parse_args(argv)
    rows = []
    for name in ROBOTS:
        robot = RobotModel.load(robot_config_path(name))
        evaluator = StabilityEvaluator(robot)
        current = robot.posture('home')
        for duration, points in PLANS:
            msg = _message(robot, duration, points)

            def checked():
                return check_plan(evaluator, *trajectory_arrays(msg), current_q=current,
                                  twist=TWIST, critical=0.1)
            plan = checked()
            names, times, positions, _, _ = trajectory_arrays(msg)
            _, q_plan, dq_plan, ddq_plan = sample_plan(times, positions)
            columns = [robot.joint_names.index(n) for n in names]
            q = np.tile(current, (len(q_plan), 1))
            dq, ddq = np.zeros_like(q), np.zeros_like(q)
            q[:, columns], dq[:, columns], ddq[:, columns] = q_plan, dq_plan, ddq_plan

            def one_by_one():
                return [evaluator.evaluate(q[k], dq[k], ddq[k], TWIST) for k in range(len(q))]
            singles = one_by_one()
            # the same numbers both ways (the benchmark compares like with like)
            assert np.allclose([float(r.margin) for r in singles], plan.result.margin,
                               rtol=0.0, atol=1e-9)
            check_s = _median_time(checked, args.repeats)
            single_s = _median_time(one_by_one, args.repeats)
            samples = len(plan.times)
            rows.append({'robot': name, 'duration_s': duration, 'points': points,
                         'joints': len(names), 'samples': samples,
                         'check_ms': 1e3 * check_s, 'per_sample_us': 1e6 * check_s / samples,
                         'one_by_one_ms': 1e3 * single_s,
                         'speedup': single_s / check_s, 'min_margin': plan.margin})
    print(f"{'robot':<20}{'plan':>10}{'samples':>9}{'check [ms]':>12}{'per sample [µs]':>17}"
          f"{'one by one [ms]':>17}{'speed-up':>10}")
    for row in rows:
        plan = f"{row['duration_s']:.0f} s/{row['points']}"
        print(f"{row['robot']:<20}{plan:>10}{row['samples']:>9}{row['check_ms']:>12.2f}"
              f"{row['per_sample_us']:>17.1f}{row['one_by_one_ms']:>17.2f}"
              f"{row['speedup']:>10.1f}")
    print(json.dumps({'bench': 'plan_check', 'python': platform.python_version(),
                      'repeats': args.repeats, 'rows': rows,
                      'worst_check_ms': max(r['check_ms'] for r in rows)}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
