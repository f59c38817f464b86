"""
``tosm_check``: print the per-axis TOM, TOSM and critical axis of a robot in a few states.

The states are every reference posture of the robot config, at rest, and each posture under
three motions: the paper's speed case (joints 1-3 of every arm at +π/2 rad/s), its
acceleration case (joints 1-3 at -π/2 rad/s²) and a hard platform braking
(-3 m/s² along x while driving forward at 1 m/s).  ``--plot [FILE.png]`` also draws the support
polygon seen from above with its numbered tip-over axes, the projected centre of mass and the
ZMPs (default file ``<robot>_axes.png``).  ``--limits PHI_MIN`` adds each state's admissible
planar base accelerations (README R13): the largest along ±x, ±y, ±yaw and, moving, the stop
with its curvature kept; ``--plot-limits FILE.png`` draws the admissible sets of the braking
states with their accelerations.  Exit code 0, or 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.core.acceleration_limits import AccelerationLimits, summary, SUMMARY_NAMES
from tosm_monitor.core.robot import ConfigError, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult
from tosm_monitor.resources import robot_config_path

__all__ = ['main', 'plot_posture', 'standard_cases']

PAPER_SPEED = math.pi / 2          # [rad/s], paper section 5.2
PAPER_ACCELERATION = -math.pi / 2  # [rad/s²], paper section 5.3
BRAKING = -3.0                     # [m/s²]
DRIVING_SPEED = 1.0                # [m/s]


def _first_joints(robot: RobotModel, count: int = 3) -> np.ndarray:
    """Return a mask of joints 1..count of every arm, in state order."""
    mask = np.zeros(robot.n_joints, dtype=bool)
    for arm in robot.config.arms:
        for joint in arm.joints[:count]:
            mask[robot.joint_names.index(joint)] = True
    return mask


def standard_cases(robot: RobotModel, postures: Optional[Sequence[str]] = None
                   ) -> List[Tuple[str, Dict[str, np.ndarray]]]:
    """
    Build the named states that ``tosm_check`` reports.

    Returns
    -------
    list
        (case name, keyword arguments of ``StabilityEvaluator.evaluate``) pairs.

    """
    names = list(postures) if postures else list(robot.config.reference_postures)
    first = _first_joints(robot)
    cases = []
    for name in names:
        q = robot.posture(name)
        cases.append((f'{name}, at rest', {'q': q}))
        cases.append((f'{name}, joints 1-3 at +π/2 rad/s',
                      {'q': q, 'dq': np.where(first, PAPER_SPEED, 0.0)}))
        cases.append((f'{name}, joints 1-3 at -π/2 rad/s²',
                      {'q': q, 'ddq': np.where(first, PAPER_ACCELERATION, 0.0)}))
        cases.append((f'{name}, braking {BRAKING:+.0f} m/s² at {DRIVING_SPEED:.0f} m/s',
                      {'q': q, 'twist': np.array([DRIVING_SPEED, 0, 0, 0, 0, 0.0]),
                       'accel': np.array([BRAKING, 0, 0, 0, 0, 0.0])}))
    return cases


def plot_posture(robot: RobotModel, requested: Optional[Sequence[str]] = None
                 ) -> Optional[str]:
    """
    Return the posture ``--plot`` draws.

    The first ``--posture`` given, else the TOM_norm reference posture, else the first
    reference posture, else None (every monitored joint at 0).
    """
    if requested:
        return requested[0]
    if isinstance(robot.config.tom_norm, str):
        return robot.config.tom_norm
    return next(iter(robot.config.reference_postures), None)


def _point(p: Iterable[float]) -> str:
    x, y = list(p)[:2]
    return f'({x:+.3f}, {y:+.3f})'


def format_result(case: str, evaluator: StabilityEvaluator, result: StabilityResult) -> str:
    """Format one state's result as a small table (TOM [N·m], φ per axis)."""
    polygon = evaluator.polygon
    lines = [case]
    lines.append('  axis  from → to (x, y) [m]                TOM [N·m]        φ')
    for i in range(polygon.n_axes):
        start, end = polygon.edge(i)
        mark = '  ← critical' if i == result.critical_axis else ''
        lines.append(f'  {i + 1:>4}  {_point(start)} → {_point(end)}  '
                     f'{result.tom[i]:>11.1f}  {result.margins[i]:>+7.3f}{mark}')
    state = 'stable' if result.margin > 0.0 else 'MAY TIP'
    zmp = (f'ZMP {_point(result.zmp)} m, {result.zmp_distance:+.3f} m from the edge'
           if np.isfinite(result.zmp_distance) else 'ZMP undefined (no normal force)')
    lines.append(f'  φ = {result.margin:+.3f} ({state}), '
                 f'critical axis {result.critical_axis + 1}; {zmp}')
    return '\n'.join(lines)


def format_limits(values: Dict[str, float]) -> str:
    """Format a state's admissible accelerations (``case_limits``) as two lines."""
    def text(value: float) -> str:
        return 'unbounded' if math.isinf(value) else f'{value:.2f}'
    lines = [f"  admissible (φ_i ≥ {values['phi_min']:g}): +x {text(values['accel.forward'])}, "
             f"-x {text(values['decel.forward'])}, +y {text(values['accel.left'])}, "
             f"-y {text(values['accel.right'])} m/s²; yaw ± {text(values['yaw.ccw'])} / "
             f"{text(values['yaw.cw'])} rad/s²; now "
             f"{'inside' if values['admissible'] else 'OUTSIDE'}"]
    if values['braking.time'] > 0.0:
        lines.append(f"  stop, curvature kept: {text(values['braking.deceleration'])} m/s², "
                     f"{text(values['braking.time'])} s, {text(values['braking.distance'])} m")
    return '\n'.join(lines)


def _result_json(case: str, result: StabilityResult) -> dict:
    return {'case': case, 'margin': float(result.margin),
            'critical_axis': int(result.critical_axis) + 1,
            'tom': [float(t) for t in result.tom],
            'margins': [float(m) for m in result.margins],
            'zmp': [float(z) for z in result.zmp], 'zmp_distance': float(result.zmp_distance)}


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='tosm_check', description=__doc__.strip().splitlines()[0].split(': ', 1)[1])
    parser.add_argument('--robot', default='reference_dual_arm',
                        help='bundled robot name (reference_dual_arm, tiago_dual) or a robot '
                             'YAML path (default: %(default)s)')
    parser.add_argument('--posture', action='append', default=None,
                        help='reference posture to report (repeatable; default: all)')
    parser.add_argument('--payload', type=float, default=None,
                        help='payload at every end effector [kg] (default: the config)')
    parser.add_argument('--paper-form', action='store_true',
                        help="drop the platform's own inertia (the paper's exact form)")
    parser.add_argument('--json', action='store_true', help='print JSON instead of tables')
    parser.add_argument('--plot', nargs='?', const='', default=None, metavar='FILE.png',
                        help='also draw the support polygon seen from above: numbered tip-over '
                             'axes with φ at rest, contacts, projected centre of mass and the '
                             'ZMPs, in the TOM_norm posture or the first --posture (default '
                             'file: <robot>_axes.png in the current folder)')
    parser.add_argument('--limits', type=float, default=None, metavar='PHI_MIN',
                        help='also print the admissible planar base accelerations that keep '
                             'every φ_i >= PHI_MIN (README R13)')
    parser.add_argument('--trajectory', type=Path, default=None, metavar='FILE',
                        help='check planned trajectories instead (README R15): a YAML like a '
                             'JointTrajectory message, a CSV (time, then one column per joint), '
                             'or a bag (every JointTrajectory in it); base at rest, the other '
                             'joints in the first --posture (default: the TOM_norm posture); '
                             'exit code 1 if a plan reaches the critical threshold')
    parser.add_argument('--plot-limits', default=None, metavar='FILE.png',
                        help='with --limits: draw the admissible sets of the braking states '
                             '(one per posture), with their accelerations')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``tosm_check``; return the exit code."""
    args = build_parser().parse_args(argv)
    try:
        robot = RobotModel.load(robot_config_path(args.robot))
        evaluator = StabilityEvaluator(robot, platform_inertia=False if args.paper_form else None)
        if args.payload is not None:
            for arm in robot.payloads:
                evaluator.set_payload(arm, args.payload)
        unknown = set(args.posture or ()) - set(robot.config.reference_postures)
        if unknown:
            raise ConfigError(robot.config.source, '--posture', sorted(unknown),
                              f'not one of {sorted(robot.config.reference_postures)}')
    except (ConfigError, ValueError, KeyError) as error:
        print(f'tosm_check: error: {error}', file=sys.stderr)
        return 2
    if args.trajectory is not None:
        return _check_trajectories(args, robot, evaluator)
    if args.plot_limits is not None and args.limits is None:
        print('tosm_check: error: --plot-limits needs --limits PHI_MIN', file=sys.stderr)
        return 2
    cases = standard_cases(robot, args.posture)
    results = [(case, evaluator.evaluate(**state)) for case, state in cases]
    limits = ([case_limits(evaluator, state, args.limits) for _, state in cases]
              if args.limits is not None else None)
    if args.json:
        report = [_result_json(c, r) for c, r in results]
        for entry, values in zip(report, limits or ()):
            entry['limits'] = values
        print(json.dumps({'robot': robot.config.name, 'tom_norm': evaluator.tom_norm,
                          'cases': report}, indent=1))
    else:
        _print_tables(robot, evaluator, results, limits)
    code = 0
    if args.plot is not None:
        code = _plot(args, robot, evaluator)
    if code == 0 and args.plot_limits is not None:
        code = _plot_limits(args, robot, evaluator, cases)
    return code


def load_plans(path: Path) -> List[Tuple[str, tuple]]:
    """
    Return the plans in a file as (label, ``plan_check.trajectory_arrays``-like tuple) pairs.

    YAML: ``joint_names`` and ``points`` (each ``time_from_start`` [s], ``positions`` and
    optionally ``velocities``, ``accelerations``), as a JointTrajectory message; CSV: a
    header ``time, <joint>...`` then one row per point (positions); a bag (folder or
    ``.mcap``): every trajectory_msgs/JointTrajectory message, labelled topic and log time.

    Raises
    ------
    ValueError
        If the file cannot be read as any of these.

    """
    path = Path(path)
    if path.suffix.lower() in ('.yaml', '.yml'):
        import yaml
        data = yaml.safe_load(path.read_text())
        try:
            points = data['points']

            def rows(field):
                values = [p.get(field) for p in points]
                return None if any(v is None for v in values) else values
            return [(path.name, (list(data['joint_names']),
                                 [float(p['time_from_start']) for p in points],
                                 rows('positions'), rows('velocities'), rows('accelerations')))]
        except (KeyError, TypeError) as error:
            raise ValueError(f'{path}: not a trajectory YAML (joint_names, points with '
                             f'time_from_start and positions): {error!r}') from None
    if path.suffix.lower() == '.csv':
        import csv
        with open(path, newline='') as stream:
            table = list(csv.reader(stream))
        if len(table) < 2 or table[0][0].strip() != 'time':
            raise ValueError(f'{path}: a CSV plan needs a header "time,<joint>,..." and rows')
        values = np.array([[float(v) for v in row] for row in table[1:]])
        return [(path.name, ([name.strip() for name in table[0][1:]], values[:, 0].tolist(),
                             values[:, 1:].tolist(), None, None))]
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    from tosm_monitor.core.plan_check import trajectory_arrays
    plans = []
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            wanted = [c for c in reader.connections
                      if c.msgtype == 'trajectory_msgs/msg/JointTrajectory']
            for connection, timestamp, data in reader.messages(connections=wanted):
                msg = reader.deserialize(data, connection.msgtype)
                plans.append((f'{connection.topic} at {timestamp * 1e-9:.3f} s',
                              trajectory_arrays(msg)))
    except Exception as error:       # rosbags raises its own types for unreadable bags
        raise ValueError(f'{path}: not a readable bag: {error}') from None
    if not plans:
        raise ValueError(f'{path}: no trajectory_msgs/JointTrajectory message in the bag')
    return plans


def _check_trajectories(args: argparse.Namespace, robot: RobotModel,
                        evaluator: StabilityEvaluator) -> int:
    """``--trajectory``: check each plan of the file; exit 1 if one reaches critical."""
    from tosm_monitor.core.plan_check import check_plan
    posture = plot_posture(robot, args.posture)
    current = robot.posture(posture) if posture is not None else np.zeros(robot.n_joints)
    critical = robot.config.critical_threshold
    try:
        plans = load_plans(args.trajectory)
        checked = [(label, check_plan(evaluator, *plan, current_q=current, critical=critical))
                   for label, plan in plans]
    except (OSError, ValueError) as error:
        print(f'tosm_check: error: {error}', file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({'robot': robot.config.name, 'posture': posture, 'critical': critical,
                          'plans': [{'plan': label, 'margin': p.margin, 'time': p.time,
                                     'critical_axis': p.axis + 1,
                                     'critical_time': (None if math.isnan(p.critical_time)
                                                       else p.critical_time),
                                     'duration': p.duration, 'samples': len(p.times)}
                                    for label, p in checked]}, indent=1))
    else:
        print(f'{robot.config.name}: plans of {args.trajectory}, other joints in '
              f'{posture or "zero"}, base at rest; critical threshold {critical:g}')
        for label, p in checked:
            reach = ('never reaches critical' if math.isnan(p.critical_time)
                     else f'reaches critical at {p.critical_time:.2f} s')
            print(f'  {label}: min φ {p.margin:+.3f} at {p.time:.2f} s on axis {p.axis + 1} '
                  f'({p.duration:.2f} s, {len(p.times)} samples); {reach}')
    return 1 if any(not math.isnan(p.critical_time) for _, p in checked) else 0


def case_limits(evaluator: StabilityEvaluator, state: Dict[str, np.ndarray],
                phi_min: float) -> Dict[str, float]:
    """
    Return a state's admissible-acceleration summary (``acceleration_limits.summary``).

    Named as the node's ``~/acceleration_limits`` (SUMMARY_NAMES), without the e-stop
    values (``tosm_check`` has no emergency deceleration).
    """
    calculator = AccelerationLimits(evaluator)
    admissible = calculator.admissible_set(phi_min=phi_min, **state)
    braking = calculator.braking(phi_min=phi_min, current=admissible, **state)
    values = dict(zip(SUMMARY_NAMES, summary(admissible, braking, 0.0, math.nan)))
    del values['emergency.deceleration'], values['emergency.margin']
    return values


def _plot_limits(args: argparse.Namespace, robot: RobotModel, evaluator: StabilityEvaluator,
                 cases: Sequence[Tuple[str, Dict[str, np.ndarray]]]) -> int:
    """Draw ``--plot-limits``: the admissible set of each posture's braking state."""
    path = Path(args.plot_limits)
    calculator = AccelerationLimits(evaluator)
    sets = [(case.split(',')[0], calculator.admissible_set(phi_min=args.limits, **state))
            for case, state in cases if 'braking' in case]
    payloads = ', '.join(f'{arm} {p.mass:g} kg' for arm, p in robot.payloads.items())
    title = (f'{robot.config.name} ({payloads}): admissible planar base accelerations at '
             f'α_z = 0\nbraking {BRAKING:+.0f} m/s² at {DRIVING_SPEED:.0f} m/s (the arrow), '
             'seen from above')
    try:
        from tosm_monitor.offline.plots import plot_admissible
        plot_admissible(path, title, sets)
    except ImportError as error:
        print(f'tosm_check: error: --plot-limits needs matplotlib ({error})', file=sys.stderr)
        return 2
    except OSError as error:
        print(f'tosm_check: error: --plot-limits: cannot write {path}: {error}',
              file=sys.stderr)
        return 2
    print(f'wrote {path}', file=sys.stderr if args.json else sys.stdout)
    return 0


def _plot(args: argparse.Namespace, robot: RobotModel, evaluator: StabilityEvaluator) -> int:
    """Draw ``--plot``'s figure; print the path written (stderr with ``--json``)."""
    path = Path(args.plot or f'{robot.config.name}_axes.png')
    posture = plot_posture(robot, args.posture)
    cases = standard_cases(robot, [posture]) if posture is not None else []
    try:
        from tosm_monitor.offline.plots import plot_support_polygon
        plot_support_polygon(path, robot, evaluator, posture, cases)
    except ImportError as error:
        print(f'tosm_check: error: --plot needs matplotlib ({error})', file=sys.stderr)
        return 2
    except OSError as error:
        print(f'tosm_check: error: --plot: cannot write {path}: {error}', file=sys.stderr)
        return 2
    print(f'wrote {path}', file=sys.stderr if args.json else sys.stdout)
    return 0


def _print_tables(robot: RobotModel, evaluator: StabilityEvaluator,
                  results: List[Tuple[str, StabilityResult]],
                  limits: Optional[List[Dict[str, float]]] = None) -> None:
    payloads = ', '.join(f'{arm} {p.mass:g} kg' for arm, p in robot.payloads.items())
    print(f'{robot.config.name}: {robot.n_joints} monitored joints, {robot.total_mass:.1f} kg '
          f'with payloads ({payloads}); TOM_norm = {evaluator.tom_norm:.1f} N·m; platform '
          f"inertia {'on' if evaluator.platform_inertia else 'off (paper form)'}")
    print(f'config: {robot.config.source}')
    print('TOM_i > 0 restores; φ_i = TOM_i / TOM_norm; φ = min φ_i; axes counter-clockwise '
          'seen from above.\n')
    for k, (case, result) in enumerate(results):
        print(format_result(case, evaluator, result))
        if limits is not None:
            print(format_limits(limits[k]))
        print()


if __name__ == '__main__':
    sys.exit(main())
