#!/usr/bin/env python3
"""
Benchmark the state estimator's accuracy against MuJoCo's contact forces (the truth).

For each robot × scenario × sensor model: the MuJoCo truth run (``test/accuracy_scenarios``:
arms fast with payloads; base accelerating, turning and braking; braking until a wheel
lifts; an 8° slope), seen through a sensor model (``test/sensor_models``: noise-free;
realistic with joint velocities; realistic without; realistic at slow rates — 1 kHz joints,
10 Hz odometry, 30 Hz IMU), fed in time order to the online ``StabilityMonitor`` with the
present estimator (the baseline, measured in the same run) and with another one when
``MonitorSettings`` can select it.  Per row: max and p99 of |TOM_i - truth_i| / TOM_norm
(all axes, every output before the truth reaches 0 or a wheel lifts), coverage (outputs /
joint states after warm-up), when φ <= 0 began relative to the truth's zero, time CRITICAL
while the truth's φ is above WARN, how long before a wheel lifts 1 cm the alarm was
CRITICAL, and the predicted margin's lead and false alarms (only if the monitor gives
one).  Then, per estimator, which of
the issue's targets it meets, and as its last line one JSON object with every figure.

Usage: ``python bench/accuracy.py [--robot NAME] [--scenario NAME] [--sensors NAME]
[--estimator kalman] [--baseline lowpass] [--no-imu] [--seed N] [--quick]``.
"""

import argparse
import json
import math
from pathlib import Path
import platform
import sys
import time

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'test'))

import accuracy_scenarios as scenarios  # noqa: E402, I100  (test/ on sys.path)
import mujoco  # noqa: E402, I100
from sensor_models import SENSOR_MODELS  # noqa: E402, I100

QUICK_SENSORS = ('noise_free', 'realistic')


def _cell(value, digits: int = 2, width: int = 9) -> str:
    """Format a figure: a number, 'n/a' (None) or a word ('never', 'missed')."""
    if value is None:
        text = 'n/a'
    elif isinstance(value, str):
        text = value
    elif isinstance(value, float) and math.isinf(value):
        text = 'inf'
    else:
        text = f'{value:.{digits}f}'
    return f'{text:>{width}}'


def _na_row(robot: str, scenario: str, sensors: str, estimator: str, reason: str) -> dict:
    return {'robot': robot, 'scenario': scenario, 'sensors': sensors, 'estimator': estimator,
            'available': False, 'reason': reason, 'max_pct': None, 'p99_pct': None,
            'coverage_pct': None, 'phi_zero_ms': None, 'false_critical_s': None,
            'tip_flagged_ms': None, 'predicted_lead_ms': None, 'predicted_false_s': None,
            'bound_max_pct': None, 'bound_p99_pct': None}


def score_row(robot: str, scenario: str, sensors: str, estimator: str, baseline: bool,
              use_imu: bool, seed: int) -> dict:
    """Score one estimator on one run and sensor model; a row of the table."""
    if baseline and not scenarios.estimator_field():
        settings = scenarios.monitor_settings(robot, use_imu=use_imu)   # the only estimator
    else:
        settings = scenarios.monitor_settings(robot, estimator=estimator, use_imu=use_imu)
    if settings is None:
        return _na_row(robot, scenario, sensors, estimator,
                       "MonitorSettings has no 'estimator' field")
    try:
        row = scenarios.score(robot, scenario, sensors, settings, seed)
    except Exception as error:            # an estimator that does not run is a result too
        return _na_row(robot, scenario, sensors, estimator, f'{type(error).__name__}: {error}')
    row['estimator'] = estimator
    row['available'] = True
    row['targets'] = scenarios.check_targets(row)
    return row


def main() -> None:
    """Run the benchmark and print the table, the targets and the JSON line."""
    parser = argparse.ArgumentParser(description='Estimator accuracy against MuJoCo.')
    parser.add_argument('--robot', choices=scenarios.ROBOTS, action='append',
                        help='robot (repeatable; default: both)')
    parser.add_argument('--scenario', choices=scenarios.SCENARIOS, action='append',
                        help='scenario (repeatable; default: all)')
    parser.add_argument('--sensors', choices=list(SENSOR_MODELS), action='append',
                        help='sensor model (repeatable; default: all, --quick: '
                        f'{", ".join(QUICK_SENSORS)})')
    parser.add_argument('--estimator', default='kalman',
                        help='the estimator compared with the baseline (MonitorSettings.'
                        "estimator; n/a if that field does not exist); '' for none")
    parser.add_argument('--baseline', default='lowpass',
                        help='the present estimator (used by name when MonitorSettings '
                        'has an estimator field, else the default settings)')
    parser.add_argument('--no-imu', action='store_true',
                        help='do not use the IMU (platform acceleration from odometry, '
                        'flat ground assumed)')
    parser.add_argument('--seed', type=int, default=0, help='sensor noise seed')
    parser.add_argument('--quick', action='store_true',
                        help=f'only the sensor models {", ".join(QUICK_SENSORS)}')
    args = parser.parse_args()
    robots = args.robot or list(scenarios.ROBOTS)
    names = args.scenario or list(scenarios.SCENARIOS)
    sensors = args.sensors or list(QUICK_SENSORS if args.quick else SENSOR_MODELS)
    estimators = [(args.baseline, True)] + ([(args.estimator, False)] if args.estimator
                                            else [])
    use_imu = not args.no_imu

    start = time.perf_counter()
    truth_s = 0.0
    rows = []
    for robot in robots:
        for name in names:
            before = time.perf_counter()
            run = scenarios.truth_run(robot, name)
            truth_s += time.perf_counter() - before
            for model in sensors:
                for estimator, baseline in estimators:
                    row = score_row(robot, name, model, estimator, baseline, use_imu,
                                    args.seed)
                    row['truth'] = {'duration_s': run.duration, 'description': run.description,
                                    't_zero': run.t_zero, 't_lift': run.t_lift,
                                    'phi_min': float(run.margin[run.recording.time
                                                                < run.valid_until].min())}
                    rows.append(row)
    elapsed = time.perf_counter() - start

    print(f'estimator accuracy vs MuJoCo contact forces (mujoco {mujoco.__version__}, '
          f'python {platform.python_version()}; IMU {"used" if use_imu else "not used"}, '
          f'seed {args.seed}; errors in % of TOM_norm)')
    header = (f"{'robot':<19}{'scenario':<9}{'sensors':<22}{'estimator':<10}"
              f"{'max %':>9}{'p99 %':>9}{'cov. %':>9}{'φ≤0 [ms]':>10}{'false':>9}"
              f"{'tip':>9}{'pred.':>9}{'pred.':>11}{'IMU bound':>11}")
    units = (f"{'':<60}{'':>9}{'':>9}{'':>9}{'vs truth':>10}{'CRIT [s]':>9}"
             f"{'[ms]':>9}{'[ms]':>9}{'false [s]':>11}{'max %':>11}")
    print(header)
    print(units)
    print('-' * len(header))
    for row in rows:
        print(f"{row['robot']:<19}{row['scenario']:<9}{row['sensors']:<22}"
              f"{row['estimator']:<10}{_cell(row['max_pct'])}{_cell(row['p99_pct'])}"
              f"{_cell(row['coverage_pct'], 1)}{_cell(row['phi_zero_ms'], 0, 10)}"
              f"{_cell(row['false_critical_s'], 3)}{_cell(row['tip_flagged_ms'], 0)}"
              f"{_cell(row['predicted_lead_ms'], 0)}{_cell(row['predicted_false_s'], 3, 11)}"
              f"{_cell(row.get('bound_max_pct'), 2, 11)}")
    print("φ≤0: start of the estimate's φ <= 0 in effect at the truth's zero, relative to it "
          '(negative: earlier); tip: CRITICAL without a break from that long before a wheel '
          'lifts 1 cm; pred.: predicted margin <= 0 without a break from that long before the '
          "truth's zero; pred. false: predicted margin <= critical while the truth stays above "
          "WARN over the horizon; IMU bound: the error of a perfect IMU at the sensors' rate "
          '(the true platform acceleration at its samples, extrapolated along the line through '
          'the last two; the rest of the state true): what the rate costs at manoeuvre onsets '
          '(a reference, not a strict bound)')
    summary = {}
    for estimator, _ in estimators:
        mine = [r for r in rows if r['estimator'] == estimator]
        if not all(r['available'] for r in mine):
            reasons = sorted({r['reason'] for r in mine if not r['available']})
            summary[estimator] = {'available': False, 'reasons': reasons}
            print(f'targets, {estimator}: n/a ({"; ".join(reasons)})')
            continue
        checks = [(f"{r['robot']}/{r['scenario']}/{r['sensors']}: {name}", met)
                  for r in mine for name, met in r['targets'].items()]
        missed = [label for label, met in checks if not met]
        summary[estimator] = {'available': True, 'checks': len(checks),
                              'met': len(checks) - len(missed), 'not_met': missed}
        print(f'targets, {estimator}: met {len(checks) - len(missed)} of {len(checks)} '
              f'checks')
        for label in missed[:12]:
            print(f'  not met: {label}')
        if len(missed) > 12:
            print(f'  … and {len(missed) - 12} more')
    print(f'{len(rows)} rows in {elapsed:.1f} s (MuJoCo truth runs {truth_s:.1f} s)')
    print(json.dumps({'benchmark': 'accuracy', 'mujoco_version': mujoco.__version__,
                      'use_imu': use_imu, 'seed': args.seed, 'elapsed_s': elapsed,
                      'truth_s': truth_s, 'results': rows, 'targets': summary},
                     default=str))


if __name__ == '__main__':
    main()
