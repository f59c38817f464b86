#!/usr/bin/env python3
"""
Attribute the estimate's error to its inputs: MuJoCo's true value of one quantity at a time.

For one robot × scenario × sensor model × seed of ``bench/accuracy.py`` (the same truth run,
sensor streams and online ``StabilityMonitor``), takes the inputs of every state the monitor
evaluated — joint q, q̇, q̈; the platform's twist, spatial acceleration and gravity in the base
frame — and the truth's at the same instants, and evaluates the core again (batched) with:

* the estimate as it is (``estimate``: equal to the monitor's own margins, a check);
* the truth put in for one quantity (``true ddq``, ``true linear accel`` …) or a group
  (``all joints true``, ``all platform true``, ``joints and accel true``);
* the truth everywhere but one estimated quantity (``only est ddq`` …): what it alone costs.

Error as in ``bench/accuracy.py``: |TOM_i − truth_i| / TOM_norm over all axes and the states
before the truth's zero (after its warm-up), max and p99 [%], and the time of the worst state
[s] (``accuracy_scenarios.error_figures``, the bench's own).  Prints a table, then as its
last line one JSON object.

Usage: ``python bench/attribution.py [--robot reference_dual_arm] [--scenario slope]
[--sensors realistic] [--seed 0] [--estimator kalman]``.
"""

import argparse
import json
from pathlib import Path
import sys
from typing import Dict, Optional, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'test'))

import accuracy_scenarios as scenarios  # noqa: E402, I100  (test/ on sys.path)
from sensor_models import make_streams, sensor_model, SENSOR_MODELS  # noqa: E402, I100

INPUTS = ('q', 'dq', 'ddq', 'twist', 'accel', 'gravity')
LINEAR, ANGULAR = [0, 1, 2], [3, 4, 5]     # the spatial acceleration's columns


def _inputs(robot: str, scenario: str, sensors: str, seed: int, estimator: str) -> dict:
    """Return the estimated and true inputs of the evaluated states, the truth and times."""
    run = scenarios.truth_run(robot, scenario)
    streams = make_streams(run, sensor_model(sensors), seed)
    settings = scenarios.monitor_settings(robot, estimator=estimator)
    monitor = scenarios.run_monitor(robot, streams, settings)
    times = streams.joint_time
    kept = np.array([k for k, out in enumerate(monitor.outputs) if out is not None])
    t = times[kept]
    counted = (t >= times[0] + scenarios.WARMUP) & (t < run.valid_until)
    kept, t = kept[counted], t[counted]
    rows = np.asarray(streams.joint_rows)[kept]
    _, evaluator = scenarios.load_robot(robot)
    states = [monitor.outputs[k].state for k in kept]
    zeros, gravity = np.zeros(6), evaluator.default_gravity
    estimate = {
        'q': np.array([s.q for s in states]), 'dq': np.array([s.dq for s in states]),
        'ddq': np.array([s.ddq for s in states]),
        'twist': np.array([zeros if s.twist is None else s.twist for s in states]),
        'accel': np.array([zeros if s.accel is None else s.accel for s in states]),
        'gravity': np.array([gravity if s.gravity is None else s.gravity for s in states])}
    record = run.recording
    true = {name: getattr(record, name)[rows] for name in INPUTS}
    monitored = np.array([monitor.outputs[k].result.tom for k in kept])
    return {'t': t, 'estimate': estimate, 'true': true, 'truth': run.tom[rows],
            'tom_norm': run.tom_norm, 'evaluator': evaluator, 'monitored': monitored}


def _mixed(base: dict, other: dict, parts: Dict[str, Optional[Sequence[int]]]) -> dict:
    """Return ``base``'s inputs with ``other``'s for ``parts`` (name: columns, None = all)."""
    inputs = {name: value.copy() for name, value in base.items()}
    for name, columns in parts.items():
        if columns is None:
            inputs[name] = other[name].copy()
        else:
            inputs[name][:, columns] = other[name][:, columns]
    return inputs


def cases(data: dict) -> Dict[str, dict]:
    """Return the inputs of each case, by name (see the module docstring)."""
    est, true = data['estimate'], data['true']
    one = {'q': {'q': None}, 'dq': {'dq': None}, 'ddq': {'ddq': None}, 'twist': {'twist': None},
           'linear accel': {'accel': LINEAR}, 'angular accel': {'accel': ANGULAR},
           'accel (6)': {'accel': None}, 'gravity': {'gravity': None}}
    groups = {'all joints': {'q': None, 'dq': None, 'ddq': None},
              'all platform': {'twist': None, 'accel': None, 'gravity': None},
              'joints and accel': {'q': None, 'dq': None, 'ddq': None, 'accel': None}}
    out = {'estimate': est}
    out.update({f'true {name}': _mixed(est, true, parts) for name, parts in one.items()})
    out.update({f'{name} true': _mixed(est, true, parts) for name, parts in groups.items()})
    out['all true'] = true
    out.update({f'only est {name}': _mixed(true, est, parts) for name, parts in one.items()})
    return out


def errors(data: dict, tom: np.ndarray) -> dict:
    """Return the error figures of moments ``tom`` (``accuracy_scenarios.error_figures``)."""
    return scenarios.error_figures(np.asarray(tom), data['truth'], data['tom_norm'], data['t'])


def main() -> None:
    """Run the attribution and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Attribute the estimate error to its inputs.')
    parser.add_argument('--robot', default='reference_dual_arm',
                        choices=['reference_dual_arm', 'tiago_dual'])
    parser.add_argument('--scenario', default='slope', choices=['arms', 'base', 'tip', 'slope'])
    parser.add_argument('--sensors', default='realistic', choices=sorted(SENSOR_MODELS))
    parser.add_argument('--seed', type=int, default=0, help='sensor noise seed')
    parser.add_argument('--estimator', default='kalman', help='MonitorSettings.estimator')
    args = parser.parse_args()
    data = _inputs(args.robot, args.scenario, args.sensors, args.seed, args.estimator)
    evaluate = data['evaluator'].evaluate_batch
    rows = {name: errors(data, evaluate(*(inputs[key] for key in INPUTS)).tom)
            for name, inputs in cases(data).items()}
    monitored = errors(data, data['monitored'])
    print(f'{args.robot} {args.scenario} {args.sensors}, seed {args.seed}, {args.estimator}: '
          f"{len(data['t'])} states; error in % of TOM_norm; the monitor's own "
          f"{monitored['max_pct']:.2f} / {monitored['p99_pct']:.2f}")
    print(f"{'case':<26}{'max %':>8}{'p99 %':>8}{'worst [s]':>11}")
    for name, row in rows.items():
        print(f"{name:<26}{row['max_pct']:>8.2f}{row['p99_pct']:>8.2f}"
              f"{row['worst_time']:>11.3f}")
    print(json.dumps({'benchmark': 'attribution', 'robot': args.robot,
                      'scenario': args.scenario, 'sensors': args.sensors, 'seed': args.seed,
                      'estimator': args.estimator, 'states': len(data['t']),
                      'monitor': monitored, 'cases': rows}))


if __name__ == '__main__':
    main()
