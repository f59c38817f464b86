#!/usr/bin/env python3
"""
Benchmark the stability core against a bare ``pinocchio.rnea`` call on the same model.

For each bundled robot: the time of one bare RNEA call (the baseline, measured in the same
run on the same free-flyer model and state), one full ``StabilityEvaluator.evaluate`` (TOM_i,
TOSM, critical axis, contact wrench, ZMP) one state at a time, and ``evaluate_batch`` per
state.  Times are the median over repeats of the per-call mean [µs].  Prints a table, then,
as its last line, one JSON object with the same figures.

Usage: ``python bench/core.py [--states N] [--repeats R]``.
"""

import argparse
import json
import platform
import statistics
import time

import numpy as np
import pinocchio as pin
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.resources import robot_config_path

ROBOTS = ('reference_dual_arm', 'tiago_dual')
TARGET_SINGLE_US = 20.0      # reference robot, one state at a time
TARGET_BATCH_RATIO = 3.0     # reference robot, batch time per state / bare RNEA


def random_states(robot: RobotModel, count: int, seed: int = 0):
    """Return random joint and platform states within the joint limits."""
    rng = np.random.default_rng(seed)
    model = robot.model
    index = [model.joints[model.getJointId(j)].idx_q for j in robot.joint_names]
    lower = np.maximum(model.lowerPositionLimit[index], -np.pi)
    upper = np.minimum(model.upperPositionLimit[index], np.pi)
    n = robot.n_joints
    return {'q': rng.uniform(lower, upper, (count, n)),
            'dq': rng.uniform(-2.0, 2.0, (count, n)),
            'ddq': rng.uniform(-5.0, 5.0, (count, n)),
            'twist': rng.uniform(-1.0, 1.0, (count, 6)),
            'accel': rng.uniform(-3.0, 3.0, (count, 6))}


def per_call_us(function, calls: int, repeats: int) -> float:
    """Return the median over ``repeats`` of the mean time per call of ``function(k)`` [µs]."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for k in range(calls):
            function(k)
        samples.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(samples)


def bench_robot(name: str, states: int, repeats: int) -> dict:
    """Time the baseline and the core for one robot."""
    robot = RobotModel.load(robot_config_path(name))
    evaluator = StabilityEvaluator(robot)
    s = random_states(robot, states)
    model, data = robot.model, robot.model.createData()
    q_full = robot.configurations(s['q'])
    v = np.zeros((states, model.nv))
    a = np.zeros((states, model.nv))
    v[:, :6], a[:, :6] = s['twist'], s['accel']
    v[:, robot.v_index], a[:, robot.v_index] = s['dq'], s['ddq']
    rnea = pin.rnea

    def bare(k):
        rnea(model, data, q_full[k], v[k], a[k])

    def single(k):
        evaluator.evaluate(s['q'][k], s['dq'][k], s['ddq'][k], s['twist'][k], s['accel'][k])

    rnea_us = per_call_us(bare, states, repeats)
    single_us = per_call_us(single, states, repeats)
    batch_samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        evaluator.evaluate_batch(**s)
        batch_samples.append((time.perf_counter() - start) / states * 1e6)
    batch_us = statistics.median(batch_samples)
    return {'robot': name, 'dof': robot.n_joints, 'nv': model.nv,
            'axes': robot.polygon.n_axes, 'rnea_us': rnea_us, 'single_us': single_us,
            'batch_us_per_state': batch_us, 'single_over_rnea': single_us / rnea_us,
            'batch_over_rnea': batch_us / rnea_us}


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark the stability core.')
    parser.add_argument('--states', type=int, default=5000, help='states per run')
    parser.add_argument('--repeats', type=int, default=5, help='runs per figure (median)')
    args = parser.parse_args()
    rows = [bench_robot(name, args.states, args.repeats) for name in ROBOTS]
    header = (f"{'robot':<20}{'dof':>4}{'axes':>5}{'rnea [µs]':>11}{'single [µs]':>13}"
              f"{'batch [µs/state]':>18}{'single/rnea':>13}{'batch/rnea':>12}")
    print(f'stability core vs bare pinocchio.rnea (pin {pin.__version__}, '
          f'python {platform.python_version()}, {args.states} states x {args.repeats} runs)')
    print(header)
    print('-' * len(header))
    for r in rows:
        print(f"{r['robot']:<20}{r['dof']:>4}{r['axes']:>5}{r['rnea_us']:>11.2f}"
              f"{r['single_us']:>13.2f}{r['batch_us_per_state']:>18.2f}"
              f"{r['single_over_rnea']:>13.2f}{r['batch_over_rnea']:>12.2f}")
    reference = rows[0]
    targets = {
        'reference_single_us_le_20': reference['single_us'] <= TARGET_SINGLE_US,
        'reference_batch_over_rnea_le_3': reference['batch_over_rnea'] <= TARGET_BATCH_RATIO,
    }
    for name, met in targets.items():
        print(f"target {name}: {'met' if met else 'NOT met'}")
    print(json.dumps({'benchmark': 'core', 'states': args.states, 'repeats': args.repeats,
                      'pin_version': pin.__version__, 'results': rows, 'targets': targets}))


if __name__ == '__main__':
    main()
