#!/usr/bin/env python3
"""
Benchmark ``tosm_replay --engine dask`` on a fleet of generated bags: one worker against two.

Writes ``--bags`` short dual-arm bags (reference robot, JointState at ``--rate`` Hz of both
arms, 50 Hz odometry; each ``--seconds`` long, in one folder per robot of ``--robots``) into
a temporary folder, then measures, in the same run:

* the process pool of one process (``--jobs 1``, the baseline: what one core does);
* the Dask engine on a LocalCluster of one worker, and of two workers (cluster start-up
  included: what a user waits for);
* the DuckDB queries of the README over the dataset the last run wrote.

Prints a table, then as its last line one JSON object with the same figures.
Usage: ``python bench/fleet.py [--bags 100] [--seconds 10] [--rate 500] [--robots 4]``.
"""

import argparse
import json
import os
from pathlib import Path
import re
import shutil
import sys
import tempfile
import time


ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'scripts'))
sys.path.insert(0, str(ROOT / 'bench'))

from make_sample_bags import Scenario, write_bag  # noqa: E402, I100  (scripts/ on sys.path)
from replay import surging_base, swinging_arms  # noqa: E402, I100  (bench/replay.py)
from tosm_monitor.offline.replay import main as replay_main  # noqa: E402

DAY = 86400.0


def _fleet(folder: Path, bags: int, seconds: float, rate: float, robots: int) -> None:
    """Write the bags: robot r's bags under ``robot_r/``."""
    scenario = Scenario('template', 'reference_dual_arm', seconds, rate, 50.0, swinging_arms,
                        surging_base, 'benchmark')
    template = write_bag(scenario, folder / 'template')
    for k in range(bags):
        target = folder / f'robot_{k % robots}' / f'run_{k:03d}'
        shutil.copytree(template, target)
    shutil.rmtree(template)


def _timed(argv) -> float:
    with open(os.devnull, 'w') as devnull:
        stdout, sys.stdout = sys.stdout, devnull
        try:
            start = time.perf_counter()
            code = replay_main(argv)
            elapsed = time.perf_counter() - start
        finally:
            sys.stdout = stdout
    if code not in (0, 1):
        raise SystemExit(f'tosm_replay {argv}: exit code {code}')
    return elapsed


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark tosm_replay --engine dask.')
    parser.add_argument('--bags', type=int, default=100, help='bags in the fleet')
    parser.add_argument('--seconds', type=float, default=10.0, help='length of each bag [s]')
    parser.add_argument('--rate', type=float, default=500.0, help='JointState rate [Hz]')
    parser.add_argument('--robots', type=int, default=4, help='robots the bags come from')
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='tosm_bench_fleet_'))
    try:
        _fleet(work / 'bags', args.bags, args.seconds, args.rate, args.robots)
        common = [str(work / 'bags'), '--robot', 'reference_dual_arm', '--no-plot',
                  '--quiet', '--fail-on', 'never']
        runs = {
            'process pool, 1 process': ['--jobs', '1'],
            'dask LocalCluster, 1 worker': ['--engine', 'dask', '--jobs', '1'],
            'dask LocalCluster, 2 workers': ['--engine', 'dask', '--jobs', '2'],
        }
        seconds = {}
        for k, (label, extra) in enumerate(runs.items()):    # the last into out/replay
            out = work / 'out' / 'replay' if k == len(runs) - 1 else work / f'out_{k}'
            seconds[label] = _timed(common + extra + ['--output', str(out)])
        import duckdb
        readme = (ROOT / 'README.md').read_text()
        section = readme[readme.index('**Fleet scale**'):]
        queries = re.findall(r'```sql\n(.*?)```', section[:section.index('\n## ')], flags=re.S)
        here = os.getcwd()
        os.chdir(work)                 # the README's queries name out/replay/fleet
        try:
            start = time.perf_counter()
            rows = [len(duckdb.sql(query).fetchall()) for query in queries]
            query_s = time.perf_counter() - start
        finally:
            os.chdir(here)
        base = seconds['process pool, 1 process']
        one, two = seconds['dask LocalCluster, 1 worker'], seconds['dask LocalCluster, 2 workers']
        recorded = args.bags * args.seconds
        figures = {'bags': args.bags, 'bag_seconds': args.seconds, 'joint_rate_hz': args.rate,
                   'robots': args.robots, 'pool_1_s': base, 'dask_1_worker_s': one,
                   'dask_2_workers_s': two, 'dask_1_over_pool_1': one / base,
                   'dask_2_speedup_over_1': one / two,
                   'dask_2_realtime_factor': recorded / two, 'readme_queries_s': query_s,
                   'readme_query_rows': rows}
        print(f'tosm_replay on {args.bags} generated bags of {args.seconds:g} s '
              f'({args.rate:g} Hz JointState, 50 Hz odometry, {args.robots} robots); '
              'wall time, cluster start-up included')
        print(f"{'':<34}{'time [s]':>10}{'bags/s':>10}{'x real time':>13}{'vs baseline':>13}")
        for label, elapsed in seconds.items():
            print(f'{label:<34}{elapsed:>10.2f}{args.bags / elapsed:>10.1f}'
                  f'{recorded / elapsed:>13.1f}{base / elapsed:>12.2f}x')
        print(f'Dask, 2 workers over 1: {one / two:.2f}x faster; the README queries over '
              f'the dataset: {query_s * 1e3:.0f} ms ({rows} rows)')
        print(json.dumps({'benchmark': 'fleet', **figures}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
