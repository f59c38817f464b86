"""
``tosm_workspace``: TOSM maps over an arm's workspace, the paper's Table 3 and Figs. 6-10.

For each case (static, speed: joints 1-3 at π/2 rad/s, acceleration: joints 1-3 at
-π/2 rad/s²) it maps ψ over the discretised workspace (``workspace``), in parallel processes
(``--jobs``, default: every core), and writes into ``--output`` (default ``out/workspace``):

* ``map_<case>.npz`` and ``map_<case>.csv``: every grid point, ψ, the reachable-pose count,
  the worst pose and configuration;
* ``fig_<case>.png``: axonometric view coloured by ψ, a section, the X-Y and X-Z planes
  (like the paper's Figs. 6, 8, 10);
* ``sweep_speed.png``, ``sweep_acceleration.png`` and ``sweeps.csv``: φ against the joint
  speed and acceleration of joints 1-3 from -π/2 to π/2 for Table 2's three configurations
  (Figs. 7 and 9);
* ``table3.csv`` and ``summary.json``: Table 3's statistics per case beside the paper's.

The other arm is held in the robot's ``zero`` posture (the paper's initial state) unless
``--hold`` names another reference posture.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
import csv
import json
import math
import os
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from tosm_monitor.core.ik_ur import URKinematics
from tosm_monitor.core.robot import ConfigError, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline.workspace import (arm_base_placement, arm_chain, arm_length, CASES,
                                            map_workspace, PAPER_RESOLUTION, PAPER_TABLE3, sweep,
                                            WorkspaceGrid, WorkspaceMap)
from tosm_monitor.resources import robot_config_path

__all__ = ['main', 'run']

TABLE2 = {1: (math.pi / 2,) * 3, 2: (math.pi / 3,) * 3, 3: (math.pi / 6,) * 3}
"""The paper's Table 2: joints 1-3 of the arm [rad] (joints 4-6 at 0)."""

_WORKER: Dict[str, Any] = {}


def _make_solver(robot: RobotModel, arm: str):
    """Return a UR closed-form IK solver taking workspace-frame poses, or None for other arms."""
    try:
        kinematics = URKinematics.from_robot(robot, arm)
    except ValueError:      # not a UR-type arm: the sampling method maps it
        return None
    # Poses come in the workspace frame (joint 1's frame); the solver's base is the arm's
    # base link, which carries joint 1.
    model = robot.model
    _, joints, _ = arm_chain(robot, arm)
    joint_frame = model.frames[model.getFrameId(model.names[joints[0]])]
    to_solver = model.frames[joint_frame.parentFrame].placement.inverse() * \
        model.jointPlacements[joints[0]]
    to_solver = to_solver.homogeneous

    def solve(poses: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        return kinematics.solve(to_solver @ poses)

    return solve


def _worker_state(robot_name: str, arm: str, payload: Optional[float]):
    key = (robot_name, arm, payload)
    if _WORKER.get('key') != key:
        robot = RobotModel.load(robot_config_path(robot_name))
        evaluator = StabilityEvaluator(robot)
        if payload is not None:
            for name in robot.payloads:
                evaluator.set_payload(name, payload)
        _WORKER.update(key=key, robot=robot, evaluator=evaluator,
                       solver=_make_solver(robot, arm))
    return _WORKER['robot'], _WORKER['evaluator'], _WORKER['solver']


def _map_slice(args: tuple) -> WorkspaceMap:
    robot_name, arm, payload, case, hold, grid, n_p, samples, seed = args
    robot, evaluator, solver = _worker_state(robot_name, arm, payload)
    return map_workspace(robot, evaluator, arm, case, hold, grid, solver, n_p, samples, seed)


def _merge(maps: List[WorkspaceMap], grid: WorkspaceGrid, sampled: bool) -> WorkspaceMap:
    if not sampled:   # disjoint slices of the grid, in order
        return WorkspaceMap(maps[0].case, maps[0].method, grid,
                            np.concatenate([m.psi for m in maps]),
                            np.concatenate([m.reachable for m in maps]),
                            np.concatenate([m.worst_pose for m in maps]),
                            np.concatenate([m.worst_q for m in maps]),
                            sum(m.evaluations for m in maps))
    psi = np.full(len(grid.points), np.nan)           # the same grid, different samples
    reachable = np.zeros(len(grid.points), dtype=int)
    worst_pose = np.full(len(grid.points), -1)
    worst_q = np.full_like(maps[0].worst_q, np.nan)
    offset = 0
    for m in maps:
        better = np.isfinite(m.psi) & ~(m.psi >= psi)
        psi[better], worst_q[better] = m.psi[better], m.worst_q[better]
        worst_pose[better] = m.worst_pose[better] + offset
        reachable += m.reachable
        offset += m.evaluations            # the sampling method evaluates every sample
    method = f'joint-space sampling ({offset} configurations)'
    return WorkspaceMap(maps[0].case, method, grid, psi, reachable, worst_pose, worst_q,
                        sum(m.evaluations for m in maps))


def _write_map(out: Path, workspace_map: WorkspaceMap, joint_names: List[str]) -> None:
    grid = workspace_map.grid
    np.savez_compressed(out / f'map_{workspace_map.case}.npz', points=grid.points,
                        index=grid.index, psi=workspace_map.psi,
                        reachable=workspace_map.reachable,
                        worst_pose=workspace_map.worst_pose, worst_q=workspace_map.worst_q,
                        joint_names=np.array(joint_names))
    with open(out / f'map_{workspace_map.case}.csv', 'w', newline='') as stream:
        writer = csv.writer(stream)
        writer.writerow(['x', 'y', 'z', 'k', 'i', 'j', 'psi', 'reachable', 'worst_pose']
                        + joint_names)
        for p, index, psi, count, pose, q in zip(
                grid.points, grid.index, workspace_map.psi, workspace_map.reachable,
                workspace_map.worst_pose, workspace_map.worst_q):
            writer.writerow([f'{c:.6f}' for c in p] + list(index)
                            + [f'{psi:.6f}' if np.isfinite(psi) else '', count, pose]
                            + [f'{v:.6f}' if np.isfinite(v) else '' for v in q])


def run(robot_name: str = 'reference_dual_arm', arm: str = 'left',
        cases: Tuple[str, ...] = CASES, output: Path = Path('out/workspace'),
        resolution: Optional[Dict[str, int]] = None, hold_posture: str = 'zero',
        payload: Optional[float] = None, jobs: int = 0, samples: int = 400_000,
        figures: bool = True, progress: bool = False) -> Dict[str, Any]:
    """
    Compute the maps, sweeps and Table 3 for one arm; write the outputs; return the summary.

    Parameters
    ----------
    robot_name, arm
        Bundled robot name (or robot YAML) and the arm group to map.
    cases
        Any of 'static', 'speed', 'acceleration'.
    output
        Folder for the outputs.
    resolution
        ``n_r``, ``n_a``, ``n_b``, ``n_p`` (default: the paper's 20, 31, 31, 40).
    hold_posture
        Reference posture the rest of the robot is held in.
    payload
        Payload at every end effector [kg] (default: the robot config's).
    jobs
        Worker processes (0: one per core).
    samples
        Configurations of the sampling method (arms without closed-form IK).
    figures, progress
        Draw the PNG figures; show a progress bar on stderr.

    """
    res = dict(PAPER_RESOLUTION)
    res.update(resolution or {})
    robot = RobotModel.load(robot_config_path(robot_name))
    evaluator = StabilityEvaluator(robot)
    if payload is not None:
        for name in robot.payloads:
            evaluator.set_payload(name, payload)
    if hold_posture not in robot.config.reference_postures:
        raise ConfigError(robot.config.source, '--hold', hold_posture,
                          f'not one of {sorted(robot.config.reference_postures)}')
    hold = robot.posture(hold_posture)
    _, joints, _ = arm_chain(robot, arm)
    joint_names = [robot.model.names[j] for j in joints]
    arm_index = np.array([robot.joint_names.index(n) for n in joint_names])
    length = arm_length(robot, arm)
    grid = WorkspaceGrid.build(length, res['n_r'], res['n_a'], res['n_b'])
    sampled = _make_solver(robot, arm) is None
    jobs = jobs or os.cpu_count() or 1
    output.mkdir(parents=True, exist_ok=True)
    summary: Dict[str, Any] = {
        'robot': robot.config.name, 'arm': arm, 'arm_length': length,
        'arm_base_in_base_frame': arm_base_placement(robot, arm, hold).homogeneous.tolist(),
        'hold_posture': hold_posture, 'payloads': {k: v.mass for k, v in robot.payloads.items()},
        'resolution': res, 'points': len(grid.points), 'tom_norm': evaluator.tom_norm,
        'method': 'joint-space sampling' if sampled else 'closed-form IK', 'cases': {}}
    for case in cases:
        start = time.perf_counter()
        if sampled:
            per_job = samples // jobs
            tasks = [(robot_name, arm, payload, case, hold, grid, res['n_p'], per_job, seed)
                     for seed in range(jobs)]
        else:
            bounds = np.linspace(0, len(grid.points), 8 * jobs + 1).astype(int)
            tasks = [(robot_name, arm, payload, case, hold,
                      WorkspaceGrid(grid.points[a:b], grid.index[a:b], grid.length, grid.n_r,
                                    grid.n_a, grid.n_b), res['n_p'], samples, 0)
                     for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        maps = []
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for done, part in enumerate(pool.map(_map_slice, tasks), 1):
                maps.append(part)
                if progress:
                    bar = '#' * int(30 * done / len(tasks))
                    sys.stderr.write(f'\r{case:<13} [{bar:<30}] {100 * done // len(tasks):3d}%')
                    sys.stderr.flush()
        if progress:
            sys.stderr.write('\n')
        workspace_map = _merge(maps, grid, sampled)
        seconds = time.perf_counter() - start
        _write_map(output, workspace_map, joint_names)
        stats = workspace_map.statistics()
        stats.update(seconds=seconds, method=workspace_map.method,
                     paper=dict(zip(('max', 'min', 'mean', 'range'), PAPER_TABLE3[case])),
                     poses_reached=int(workspace_map.reachable.sum()),
                     evaluations=workspace_map.evaluations)
        summary['cases'][case] = stats
        if figures:
            from tosm_monitor.offline.plots import plot_workspace
            plot_workspace(output / f'fig_{case}.png', workspace_map, robot.config.name, arm)
    values = np.linspace(-math.pi / 2, math.pi / 2, 61)
    sweeps = {}
    for kind in ('speed', 'acceleration'):
        for number, configuration in TABLE2.items():
            q_arm = np.zeros(len(arm_index))
            q_arm[:3] = configuration
            sweeps[(kind, number)] = sweep(evaluator, arm_index, hold, q_arm, values, kind)
    with open(output / 'sweeps.csv', 'w', newline='') as stream:
        writer = csv.writer(stream)
        writer.writerow(['value'] + [f'{kind}_config{n}' for kind, n in sweeps])
        for k, v in enumerate(values):
            writer.writerow([f'{v:.6f}'] + [f'{s[k]:.6f}' for s in sweeps.values()])
    summary['sweeps'] = {f'{kind}_config{n}': {'min': float(s.min()), 'max': float(s.max()),
                                               'at_zero': float(s[len(values) // 2])}
                         for (kind, n), s in sweeps.items()}
    if figures:
        from tosm_monitor.offline.plots import plot_sweeps
        for kind in ('speed', 'acceleration'):
            plot_sweeps(output / f'sweep_{kind}.png', values,
                        {n: sweeps[(kind, n)] for n in TABLE2}, kind)
    with open(output / 'table3.csv', 'w', newline='') as stream:
        writer = csv.writer(stream)
        writer.writerow(['case', 'max', 'min', 'mean', 'max-min', 'paper max', 'paper min',
                         'paper mean', 'paper max-min', 'points', 'seconds'])
        for case, s in summary['cases'].items():
            writer.writerow([case] + [f'{s[k]:.3f}' for k in ('max', 'min', 'mean', 'range')]
                            + list(PAPER_TABLE3[case]) + [s['points'], f"{s['seconds']:.1f}"])
    with open(output / 'summary.json', 'w') as stream:
        json.dump(summary, stream, indent=1)
    return summary


def format_table3(summary: Dict[str, Any]) -> str:
    """Return Table 3 (this run beside the paper) as text."""
    lines = [f"Table 3 — {summary['robot']}, {summary['arm']} arm "
             f"({summary['method']}, {summary['points']} points, payloads "
             f"{summary['payloads']} kg)",
             f"{'case':<14}{'max':>7}{'min':>7}{'mean':>7}{'max-min':>9}   "
             f"{'paper: max':>11}{'min':>6}{'mean':>6}{'max-min':>9}{'points':>9}{'time':>8}"]
    for case, s in summary['cases'].items():
        p = PAPER_TABLE3[case]
        lines.append(f"{case:<14}{s['max']:>7.2f}{s['min']:>7.2f}{s['mean']:>7.2f}"
                     f"{s['range']:>9.2f}   {p[0]:>11.2f}{p[1]:>6.2f}{p[2]:>6.2f}{p[3]:>9.2f}"
                     f"{s['points']:>9}{s['seconds']:>7.1f}s")
    lines.append('The paper publishes neither its arm parameters nor θ_l: the numbers differ; '
                 'the ordering of the cases and the shapes of the maps are what compare.')
    return '\n'.join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    """Run ``tosm_workspace``; return the exit code (2: configuration error)."""
    parser = argparse.ArgumentParser(prog='tosm_workspace', description=__doc__.strip()
                                     .splitlines()[0].split(': ', 1)[1])
    parser.add_argument('--robot', default='reference_dual_arm')
    parser.add_argument('--arm', default='left')
    parser.add_argument('--cases', nargs='+', choices=CASES, default=list(CASES))
    parser.add_argument('--output', type=Path, default=Path('out/workspace'))
    parser.add_argument('--hold', default='zero', help='reference posture of the rest')
    parser.add_argument('--payload', type=float, default=None, help='[kg] per end effector')
    parser.add_argument('--jobs', type=int, default=0, help='processes (0: one per core)')
    parser.add_argument('--samples', type=int, default=400_000,
                        help='configurations of the sampling method (non-UR arms)')
    for key, value in PAPER_RESOLUTION.items():
        parser.add_argument(f"--{key.replace('_', '-')}", type=int, default=value,
                            help=f'grid resolution {key} (paper: {value})')
    parser.add_argument('--no-figures', action='store_true')
    args = parser.parse_args(argv)
    try:
        summary = run(args.robot, args.arm, tuple(args.cases), args.output,
                      {k: getattr(args, k) for k in PAPER_RESOLUTION}, args.hold, args.payload,
                      args.jobs, args.samples, not args.no_figures, sys.stderr.isatty())
    except (ConfigError, ValueError) as error:
        print(f'tosm_workspace: error: {error}', file=sys.stderr)
        return 2
    print(format_table3(summary))
    print(f'outputs in {args.output}/')
    return 0


if __name__ == '__main__':
    sys.exit(main())
