#!/usr/bin/env python3
"""
Benchmark one workspace-map case at the paper's resolution against a bare ``pinocchio.rnea``.

Maps the reference robot's left arm (19,220 points x 40 poses x up to 8 IK solutions) for
the static case with ``tosm_workspace``'s parallel runner (``--jobs``, default 2), and
measures in the same run the time of one bare RNEA call on the same model, so the cost per
evaluated state reads as a multiple of it.  Prints a table, then as its last line one JSON
object with the same figures.  Usage: ``python bench/workspace.py [--case static] [--jobs 2]``.
"""

import argparse
import json
from pathlib import Path
import shutil
import tempfile
import time

import numpy as np
import pinocchio as pin
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.offline.workspace import PAPER_RESOLUTION
from tosm_monitor.offline.workspace_cli import run
from tosm_monitor.resources import robot_config_path

TARGET_SECONDS = 60.0


def bare_rnea_us(robot_name: str, calls: int = 20000) -> float:
    """Return the time of one bare RNEA call on the robot's free-flyer model [µs]."""
    robot = RobotModel.load(robot_config_path(robot_name))
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(0)
    q = robot.configurations(rng.uniform(-1, 1, (calls, robot.n_joints)))
    v = rng.uniform(-1, 1, (calls, model.nv))
    a = rng.uniform(-1, 1, (calls, model.nv))
    rnea = pin.rnea
    start = time.perf_counter()
    for k in range(calls):
        rnea(model, data, q[k], v[k], a[k])
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark tosm_workspace.')
    parser.add_argument('--robot', default='reference_dual_arm')
    parser.add_argument('--case', default='static', choices=('static', 'speed',
                                                             'acceleration'))
    parser.add_argument('--jobs', type=int, default=2)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='tosm_bench_workspace_'))
    try:
        rnea_us = bare_rnea_us(args.robot)
        start = time.perf_counter()
        summary = run(args.robot, 'left', (args.case,), work, dict(PAPER_RESOLUTION), 'zero',
                      None, args.jobs, figures=False)
        total = time.perf_counter() - start
        case = summary['cases'][args.case]
        per_evaluation_us = case['seconds'] / max(case['evaluations'], 1) * 1e6 * args.jobs
        figures = {
            'robot': args.robot, 'case': args.case, 'jobs': args.jobs,
            'resolution': PAPER_RESOLUTION, 'points': summary['points'],
            'poses': summary['points'] * PAPER_RESOLUTION['n_p'],
            'poses_reached': case['poses_reached'], 'evaluations': case['evaluations'],
            'case_seconds': case['seconds'], 'total_seconds_with_sweeps': total,
            'rnea_us': rnea_us, 'per_evaluation_core_us': per_evaluation_us,
            'per_evaluation_over_rnea': per_evaluation_us / rnea_us,
        }
        met = case['seconds'] <= TARGET_SECONDS
        print(f'workspace map, {args.robot} left arm, {args.case} case, paper resolution '
              f"({summary['points']} points x {PAPER_RESOLUTION['n_p']} poses), "
              f'{args.jobs} processes')
        print(f"{'poses':>10}{'reached':>10}{'evaluated':>11}{'case [s]':>10}"
              f"{'core-µs/eval':>14}{'bare RNEA [µs]':>16}{'eval/RNEA':>11}")
        print(f"{figures['poses']:>10}{case['poses_reached']:>10}{case['evaluations']:>11}"
              f"{case['seconds']:>10.1f}{per_evaluation_us:>14.2f}{rnea_us:>16.2f}"
              f"{figures['per_evaluation_over_rnea']:>11.2f}")
        print(f"target case_seconds_le_60: {'met' if met else 'NOT met'}")
        print(json.dumps({'benchmark': 'workspace', **figures,
                          'targets': {'case_seconds_le_60': met}}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
