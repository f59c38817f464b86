#!/usr/bin/env python3
"""
Benchmark the platform filter (``PlatformEstimator``) alone, against a commit's.

Three workloads, each fed to a fresh estimator with the default ``PlatformNoise``:

* ``odometry``: odometry alone at 50 Hz (the node's default, ``use_imu`` off), with the calls
  the monitor makes per sample (``ready``, ``finite``, ``snapshot``, ``saved``);
* ``imu``: a 200 Hz IMU 0.4 m off the yaw axis and 1.2 m up (the reference robot's
  ``left_base_link``), with odometry at 50 Hz between its samples;
* ``imu_jitter``: the same with every stamp jittered by up to ±50 µs (a driver that stamps a
  sample when it reads it): no interval repeats, so nothing the filter makes per interval
  (the models' switching probabilities, Q(t)) comes from a cache.

Each with the arithmetic the monitor gives such a filter (``imm_kernels.choose``: numpy's for
odometry alone, numba's compiled kernels with an IMU when numba is installed).

The baseline is the same workload through the platform filter of ``--against COMMIT``
(default ``cae45da``, the filter before its joint covariance), in a temporary git worktree:
both run in fresh processes, alternately, and each figure is the least per-sample time of its
``--repeats`` runs [µs].  Prints a table, then, as its last line, one JSON object with the
same figures.

Usage: ``python bench/platform_filter.py [--samples 3000] [--repeats 5] [--against COMMIT]``.
"""

import argparse
import json
import math
from pathlib import Path
import platform
import tempfile

from commit_tree import ROOT, run_with, worktree

# Run in a fresh process with PYTHONPATH at the source to time: prints the per-sample µs of
# each workload, then where tosm_monitor came from.
_TIME = r"""
import sys, time
import numpy as np
import tosm_monitor
from tosm_monitor.estimation.base_motion import PlatformEstimator, PlatformNoise
samples = int(sys.argv[1])
# the arithmetic the monitor gives a filter fusing an IMU (this checkout: imm_kernels.choose)
try:
    from tosm_monitor.estimation.imm_kernels import choose
    IMU = {'backend': choose(True)}
except ImportError:                  # a commit before the backends
    IMU = {}
G = np.array([0.0, 0.0, -9.81])
R, P = np.eye(3), np.array([0.0, 0.4, 1.2])
rng = np.random.default_rng(0)
twists = 0.01 * rng.standard_normal((samples, 6))
gyros = 0.002 * rng.standard_normal((samples, 3))
forces = np.array([0.0, 0.0, 9.81]) + 0.02 * rng.standard_normal((samples, 3))
jitters = rng.integers(-50_000, 50_000, samples)        # [ns]


def odometry():
    estimator = PlatformEstimator(PlatformNoise(), G)
    start = time.perf_counter()
    for k in range(samples):
        estimator.odometry(10 ** 9 + k * 20_000_000, twists[k])
        estimator.ready, estimator.finite
        estimator.snapshot(), estimator.saved()
    return (time.perf_counter() - start) / samples


def imu(jitter=False):
    estimator = PlatformEstimator(PlatformNoise(), G, **IMU)
    estimator.odometry(10 ** 9, twists[0])
    start = time.perf_counter()
    for k in range(samples):
        ns = 10 ** 9 + (k + 1) * 5_000_000 + (int(jitters[k]) if jitter else 0)
        if k % 4 == 3:
            estimator.odometry(ns, twists[k])
        estimator.imu(ns, R, P, G, gyros[k], forces[k])
    return (time.perf_counter() - start) / samples


odometry(), imu()                  # warm-up: imports, caches
print(odometry() * 1e6, imu() * 1e6, imu(jitter=True) * 1e6, tosm_monitor.__file__)
"""

WORKLOADS = ('odometry', 'imu', 'imu_jitter')


def time_source(source: Path, samples: int, work: Path) -> dict:
    """Return the per-sample µs of each workload with ``tosm_monitor`` from ``source``."""
    out = run_with(source, _TIME, [samples], work)
    return dict(zip(WORKLOADS, map(float, out[:3])))


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark the platform filter.')
    parser.add_argument('--samples', type=int, default=3000, help='samples per run')
    parser.add_argument('--repeats', type=int, default=5, help='runs per figure (least)')
    parser.add_argument('--against', default='cae45da', metavar='COMMIT',
                        help='the baseline: the platform filter of this git commit '
                        '(default: %(default)s, before its joint covariance)')
    args = parser.parse_args()
    best = {'this': dict.fromkeys(WORKLOADS, math.inf),
            args.against: dict.fromkeys(WORKLOADS, math.inf)}
    with tempfile.TemporaryDirectory(prefix='tosm_bench_platform_') as work, \
            worktree(args.against, Path(work) / 'baseline') as tree:
        for _ in range(args.repeats):
            for label, source in (('this', ROOT), (args.against, tree)):
                times = time_source(source, args.samples, Path(work))
                for name in WORKLOADS:
                    best[label][name] = min(best[label][name], times[name])
    ratios = {name: best['this'][name] / best[args.against][name] for name in WORKLOADS}
    print(f'PlatformEstimator per sample (python {platform.python_version()}, least of '
          f'{args.repeats} runs of {args.samples} samples, fresh processes, alternately)')
    print(f"{'workload':<44}{'this [µs]':>11}{args.against + ' [µs]':>16}{'ratio':>8}")
    labels = {'odometry': "odometry 50 Hz alone (+ the monitor's calls)",
              'imu': 'IMU 200 Hz off the yaw axis (+ odometry)',
              'imu_jitter': 'the same, stamps jittered ±50 µs'}
    for name in WORKLOADS:
        print(f"{labels[name]:<44}{best['this'][name]:>11.1f}"
              f'{best[args.against][name]:>16.1f}{ratios[name]:>8.2f}')
    print(json.dumps({'benchmark': 'platform_filter', 'samples': args.samples,
                      'repeats': args.repeats, 'against': args.against,
                      'this_us': best['this'], 'against_us': best[args.against],
                      'ratio': ratios}))


if __name__ == '__main__':
    main()
