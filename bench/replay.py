#!/usr/bin/env python3
"""
Benchmark the replay tool against reading and deserialising the same bag with rosbags alone.

Writes a 60 s dual-arm bag (reference robot, JointState at 500 Hz, odometry at 50 Hz) into a
temporary folder, then measures, in the same run:

* the baseline: rosbags ``AnyReader`` reading and deserialising every message of the bag;
* scoring: ``score_bag`` without the time series (reading, conversion, estimator, core,
  alarms, the summary JSON) — the figure the targets apply to;
* ``score_bag`` with the time series too (``timeseries.csv``, floats exact, and the
  Parquet partition), and with the Parquet alone (``--no-csv``);
* ``score_bag`` with ``--smoother`` (the RTS smoother, post-analysis), without the time
  series: what it costs over the filter;
* batches of copies of the bag with ``--jobs 1`` and ``--jobs 2`` (with the time series);
* where the time of one ``--no-csv`` run goes, stage by stage (``stage_times``);
* with ``--imu HZ`` (default 200; 0: not), the same bag with sensor_msgs/Imu at that rate
  (level, in the base frame, the surge's specific force with σ 0.02 m/s² and a 0.002 rad/s
  gyro's noise, seeded) scored with ``use_imu`` on: what the IMU costs (the platform filter's
  update at each sample), per state, and with ``--against`` against that commit too.

Prints a table, then as its last line one JSON object with the same figures.
With ``--against COMMIT``, also the replay of that commit of this repository (a temporary git
worktree), against this checkout's, alternately in fresh processes.

Usage: ``python bench/replay.py [--seconds 60] [--rate 500] [--copies 4] [--repeats 3]
[--imu 200] [--against COMMIT]``.
"""

import argparse
import json
import math
import os
from pathlib import Path
import shutil
import statistics
import sys
import tempfile
import time
from typing import Optional

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'scripts'))
sys.path.insert(0, str(ROOT / 'test'))

from commit_tree import run_with, worktree  # noqa: E402, I100  (bench/ on sys.path)
from bag_helpers import imu, Record, write_bag  # noqa: E402, I100  (test/ on sys.path)
from make_sample_bags import Scenario, write_bag as write_sample_bag  # noqa: E402, I100
from tosm_monitor.core.robot import load_robot_config  # noqa: E402
from tosm_monitor.monitor import StabilityMonitor  # noqa: E402
from tosm_monitor.offline import replay as replay_module  # noqa: E402
from tosm_monitor.offline.bag_reading import open_bag  # noqa: E402
from tosm_monitor.offline.replay import main as replay_main, ReplayConfig, score_bag  # noqa: E402
from tosm_monitor.resources import robot_config_path  # noqa: E402

TARGET_REALTIME = 50.0          # x real time, one core
TARGET_REALTIME_BULK = 200.0    # issue 12: end to end with the time series, one core
TARGET_OVER_READ = 2.0          # scoring time / read-and-deserialise time
TARGET_KALMAN_OVER_LOWPASS = 1.5  # issue 10: the Kalman replay's cost per state


def swinging_arms(robot, t):
    """Both arms' joints 1-3 swinging (0.5 Hz, ±0.6 rad) around the home posture."""
    q = np.repeat(robot.posture('home')[None, :], len(t), axis=0)
    dq = np.zeros_like(q)
    for arm in robot.config.arms:
        for k, joint in enumerate(arm.joints[:3]):
            i = robot.joint_names.index(joint)
            w = 2 * math.pi * (0.5 + 0.1 * k)
            q[:, i] += 0.6 * np.sin(w * t)
            dq[:, i] = 0.6 * w * np.cos(w * t)
    return q, dq


def surging_base(t):
    out = np.zeros((len(t), 6))
    out[:, 0] = 0.8 * np.sin(2 * math.pi * 0.1 * t)
    return out


def with_imu(bag: Path, target: Path, rate: float, frame: str) -> Path:
    """
    Write ``bag`` with sensor_msgs/Imu at ``rate`` [Hz] added as ``/imu``; return its path.

    Level (orientation identity), in ``frame``; the specific force of ``surging_base``'s surge
    plus gravity, σ 0.02 m/s², the gyro 0 with σ 0.002 rad/s (seeded): a typical MEMS IMU on
    a platform that drives back and forth.
    """
    rng = np.random.default_rng(0)
    with Reader(bag) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        records = [Record(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    start, end = min(r.log_ns for r in records), max(r.log_ns for r in records)
    period = round(1e9 / rate)
    for ns in range(start + period // 2, end, period):
        t = (ns - start) * 1e-9
        force = np.array([0.8 * 2 * math.pi * 0.1 * math.cos(2 * math.pi * 0.1 * t), 0.0,
                          9.81]) + rng.normal(0.0, 0.02, 3)
        records.append(Record('/imu', ns, imu(ns, force, frame, rng.normal(0.0, 0.002, 3))))
    records.sort(key=lambda r: r.log_ns)
    return write_bag(target, records, {**topics, '/imu': 'sensor_msgs/msg/Imu'})


def median_time(function, repeats: int) -> float:
    """Return the median wall time of ``function()`` over ``repeats`` runs [s]."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def paired_minima(first, second, repeats: int) -> tuple:
    """
    Return the least wall times of ``first()`` and ``second()`` run alternately [s].

    For a ratio of two costs on a shared, noisy host: alternating exposes both to the same
    load, and the least of several runs is the one the load disturbed least.
    """
    times = ([], [])
    for _ in range(repeats):
        for function, samples in zip((first, second), times):
            start = time.perf_counter()
            function()
            samples.append(time.perf_counter() - start)
    return min(times[0]), min(times[1])


def read_and_deserialise(path: Path) -> int:
    """Read and deserialise every message of the bag with rosbags; return the count."""
    count = 0
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            count += 1
    return count


def stage_times(bag: Path, config: ReplayConfig) -> dict:
    """
    Return where one ``score_bag`` run's time goes [s], per stage.

    ``read_raw``: rosbags reading the raw messages; ``decode``: the bulk decoding and
    conversion on top (``cdr_bulk``, through the replay's ``_decoded``), both measured by
    reading the bag alone; ``resolve`` (the filters over each chunk), ``core`` (the core and
    the alarms over each chunk) and ``outputs`` (coverage, summary digest, time series files)
    timed inside the run by wrapping those methods; ``bookkeeping``: the rest of the run, the
    per-message work (acceptance, stamp order, sampling clock, gain schedule, freshness,
    odometry).  The vectorised stages' sum bounds what any per-message speed-up can reach.
    """
    opened = open_bag(bag)
    start = time.perf_counter()
    for _ in opened.messages(list(opened.topics)):
        pass
    raw = time.perf_counter() - start
    opened.close()
    opened = open_bag(bag)
    start = time.perf_counter()
    for _ in replay_module._decoded(opened.messages(list(opened.topics)),
                                    replay_module._decoders(config)):
        pass
    decoded = time.perf_counter() - start
    opened.close()
    spent = {'resolve': 0.0, 'core': 0.0, 'outputs': 0.0}
    wrapped = [(StabilityMonitor, 'resolve', 'resolve'), (StabilityMonitor, 'score_batch', 'core'),
               (replay_module._Scored, 'add', 'outputs')]
    originals = [getattr(owner, name) for owner, name, _ in wrapped]

    def timed(function, stage):
        def run(*args, **kwargs):
            begin = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[stage] += time.perf_counter() - begin
        return run
    for (owner, name, stage), function in zip(wrapped, originals):
        setattr(owner, name, timed(function, stage))
    try:
        start = time.perf_counter()
        score_bag(bag, config)
        total = time.perf_counter() - start
    finally:
        for (owner, name, _), function in zip(wrapped, originals):
            setattr(owner, name, function)
    stages = {'read_raw': raw, 'decode': decoded - raw, **spent}
    stages['bookkeeping'] = total - decoded - sum(spent.values())
    stages['total'] = total
    return stages


_TIME_SCORING = """
import sys, time
from pathlib import Path
try:
    from tosm_monitor.offline.replay import ReplayConfig, score_bag
except ImportError:     # a commit before the package's layer folders (2026-12-24)
    from tosm_monitor.replay import ReplayConfig, score_bag
imu = {'use_imu': True, 'imu_topic': '/imu'} if sys.argv[3] == 'imu' else {}
config = ReplayConfig(robot='reference_dual_arm', output=Path(sys.argv[2]), plot=False,
                      timeseries=sys.argv[3] == 'timeseries', parameters=imu)
score_bag(Path(sys.argv[1]), config)
start = time.perf_counter()
score_bag(Path(sys.argv[1]), config)
print(time.perf_counter() - start)
import tosm_monitor
print(tosm_monitor.__file__)
"""


def against_commit(commit: str, bag: Path, work: Path, repeats: int,
                   imu_bag: Optional[Path] = None) -> dict:
    """
    Return the least scoring times [s] of this checkout and of ``commit``, run alternately.

    Each run is a fresh process with ``tosm_monitor`` from this checkout or from a temporary
    git worktree of ``commit`` (its defaults, whatever they were: issue 10's 1.5x is per state
    against the replay of its day), scoring the bag without and with the time series, and
    ``imu_bag`` (if given) with ``use_imu`` on; the same ``ReplayConfig`` fields and node
    parameters, which every version has.
    """
    times: dict = {}
    modes = [('none', bag), ('timeseries', bag)] + ([('imu', imu_bag)] if imu_bag else [])
    with worktree(commit, work / f'commit_{commit}') as tree:
        for _ in range(repeats):
            for label, source in (('this', ROOT), (commit, tree)):
                for mode, path in modes:
                    out = run_with(source, _TIME_SCORING,
                                   [path, work / f'out_{label}', mode], work)
                    key = (label, mode)
                    times[key] = min(times.get(key, math.inf), float(out[-2]))
    result = {'commit': commit, 'this_s': times[('this', 'none')],
              'commit_s': times[(commit, 'none')],
              'this_timeseries_s': times[('this', 'timeseries')],
              'commit_timeseries_s': times[(commit, 'timeseries')],
              'ratio': times[('this', 'none')] / times[(commit, 'none')],
              'ratio_timeseries': times[('this', 'timeseries')]
              / times[(commit, 'timeseries')]}
    if imu_bag:
        result.update({'this_imu_s': times[('this', 'imu')],
                       'commit_imu_s': times[(commit, 'imu')],
                       'ratio_imu': times[('this', 'imu')] / times[(commit, 'imu')]})
    return result


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark tosm_replay.')
    parser.add_argument('--seconds', type=float, default=60.0, help='bag length [s]')
    parser.add_argument('--rate', type=float, default=500.0, help='JointState rate [Hz]')
    parser.add_argument('--copies', type=int, default=4, help='bags in the --jobs batches')
    parser.add_argument('--repeats', type=int, default=3, help='runs per figure (median)')
    parser.add_argument('--against', default=None, metavar='COMMIT',
                        help='also time the replay of a git commit of this repository (e.g. '
                        "764ce2e, the replay of issue 10's day) against this checkout's, "
                        'alternately in fresh processes')
    parser.add_argument('--imu', type=float, default=200.0, metavar='HZ',
                        help='also score the bag with an IMU at this rate, use_imu on (0: not)')
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='tosm_bench_replay_'))
    try:
        scenario = Scenario('bench_dual_arm', 'reference_dual_arm', args.seconds, args.rate,
                            50.0, swinging_arms, surging_base, 'benchmark')
        bag = write_sample_bag(scenario, work)
        size_mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
        messages = read_and_deserialise(bag)
        states = int(round(args.seconds * args.rate))
        read_s = median_time(lambda: read_and_deserialise(bag), args.repeats)
        config = ReplayConfig(robot='reference_dual_arm', output=work / 'out', plot=False,
                              timeseries=False)
        reports = []
        score_s = median_time(lambda: reports.append(score_bag(bag, config)), args.repeats)
        scored = reports[-1]['samples_evaluated']
        # The earlier default estimator, in the same run: what the Kalman filters cost.
        lowpass = ReplayConfig(robot='reference_dual_arm', output=work / 'out_lowpass',
                               plot=False, timeseries=False,
                               parameters={'estimator': 'lowpass'})
        lowpass_s = median_time(lambda: score_bag(bag, lowpass), args.repeats)
        paired = paired_minima(lambda: score_bag(bag, config), lambda: score_bag(bag, lowpass),
                               max(args.repeats, 5))
        smoother = ReplayConfig(robot='reference_dual_arm', output=work / 'out_smoother',
                                plot=False, timeseries=False, smoother=True)
        smoother_s = median_time(lambda: score_bag(bag, smoother), args.repeats)
        config.timeseries = True
        csv_s = median_time(lambda: score_bag(bag, config), args.repeats)
        config.csv = False           # --no-csv: the time series in Parquet alone
        parquet_s = median_time(lambda: score_bag(bag, config), args.repeats)
        stages = min((stage_times(bag, config) for _ in range(args.repeats)),
                     key=lambda st: st['total'])            # the least disturbed run
        imu_bag, imu_s = None, None
        if args.imu > 0:
            imu_bag = with_imu(bag, work / 'bench_dual_arm_imu', args.imu, load_robot_config(
                robot_config_path('reference_dual_arm')).base_frame)
            with_imu_config = ReplayConfig(robot='reference_dual_arm', output=work / 'out_imu',
                                           plot=False, timeseries=False,
                                           parameters={'use_imu': True, 'imu_topic': '/imu'})
            imu_s = median_time(lambda: score_bag(imu_bag, with_imu_config), args.repeats)
        batch = work / 'batch'
        batch.mkdir()
        for k in range(args.copies):
            shutil.copytree(bag, batch / f'copy_{k}')
        batch_s = {}
        for jobs in (1, 2):
            argv = [str(batch), '--robot', 'reference_dual_arm', '--no-plot', '--quiet',
                    '--output', str(work / f'out_jobs{jobs}'), '--jobs', str(jobs),
                    '--fail-on', 'never']
            with open(os.devnull, 'w') as devnull:
                stdout = sys.stdout
                sys.stdout = devnull
                try:
                    batch_s[jobs] = median_time(lambda: replay_main(argv), args.repeats)
                finally:
                    sys.stdout = stdout
        figures = {
            'bag_seconds': args.seconds, 'joint_rate_hz': args.rate, 'messages': messages,
            'bag_mb': size_mb, 'states_scored': scored,
            'read_deserialise_s': read_s,
            'read_deserialise_msgs_per_s': messages / read_s,
            'score_s': score_s, 'score_states_per_s': states / score_s,
            'score_realtime_factor': args.seconds / score_s,
            'score_over_read': score_s / read_s,
            'score_lowpass_s': lowpass_s, 'kalman_over_lowpass': score_s / lowpass_s,
            'paired_min_kalman_s': paired[0], 'paired_min_lowpass_s': paired[1],
            'kalman_over_lowpass_paired': paired[0] / paired[1],
            'score_smoother_s': smoother_s, 'smoother_over_filter': smoother_s / score_s,
            'score_csv_s': csv_s, 'score_csv_realtime_factor': args.seconds / csv_s,
            'score_csv_over_read': csv_s / read_s,
            'score_parquet_s': parquet_s,
            'score_parquet_realtime_factor': args.seconds / parquet_s,
            'batch_copies': args.copies,
            'batch_jobs1_s': batch_s[1], 'batch_jobs2_s': batch_s[2],
            'batch_jobs1_realtime_factor': args.copies * args.seconds / batch_s[1],
            'batch_jobs2_realtime_factor': args.copies * args.seconds / batch_s[2],
            'jobs2_speedup': batch_s[1] / batch_s[2],
            'stages_s': stages,
            'imu_hz': args.imu, 'score_imu_s': imu_s,
            'imu_over_score': imu_s / score_s if imu_s else None,
            'against': (against_commit(args.against, bag, work, args.repeats, imu_bag)
                        if args.against else None),
            'vectorised_floor_realtime_factor': args.seconds / (
                stages['total'] - stages['bookkeeping']),
        }
        targets = {  # real time: end to end, time series included; cost: the scoring
            'realtime_factor_ge_50': figures['score_csv_realtime_factor'] >= TARGET_REALTIME,
            # issue 12: the time series in Parquet, the CSV optional
            'realtime_factor_ge_200':
                figures['score_parquet_realtime_factor'] >= TARGET_REALTIME_BULK,
            'score_over_read_le_2': figures['score_over_read'] <= TARGET_OVER_READ,
            'kalman_over_lowpass_le_1_5':
                figures['kalman_over_lowpass_paired'] <= TARGET_KALMAN_OVER_LOWPASS}
        print(f'tosm_replay vs rosbags read+deserialise: {args.seconds:g} s bag, '
              f'{args.rate:g} Hz JointState + 50 Hz odometry, {messages} messages, '
              f'{size_mb:.1f} MB; median of {args.repeats} runs')
        rows = [
            ('rosbags read + deserialise (baseline)', read_s, messages / read_s, 'msg/s',
             args.seconds / read_s),
            ('scoring (one core)', score_s, states / score_s, 'states/s',
             args.seconds / score_s),
            ('scoring, low-pass estimator (one core)', lowpass_s, states / lowpass_s,
             'states/s', args.seconds / lowpass_s),
            ('scoring, --smoother (one core)', smoother_s, states / smoother_s, 'states/s',
             args.seconds / smoother_s),
            ('scoring + timeseries.csv (one core)', csv_s, states / csv_s, 'states/s',
             args.seconds / csv_s),
            ('scoring + Parquet only, --no-csv', parquet_s, states / parquet_s, 'states/s',
             args.seconds / parquet_s),
        ] + ([(f'scoring, IMU at {args.imu:g} Hz, use_imu', imu_s, states / imu_s, 'states/s',
               args.seconds / imu_s)] if imu_s else []) + [
            (f'{args.copies} bags, --jobs 1', batch_s[1], args.copies * states / batch_s[1],
             'states/s', args.copies * args.seconds / batch_s[1]),
            (f'{args.copies} bags, --jobs 2', batch_s[2], args.copies * states / batch_s[2],
             'states/s', args.copies * args.seconds / batch_s[2]),
        ]
        print(f"{'':<40}{'time [s]':>10}{'throughput':>14}{'':>10}{'x real time':>13}")
        for label, seconds, rate, unit, realtime in rows:
            print(f'{label:<40}{seconds:>10.3f}{rate:>14.0f}{unit:>10}{realtime:>13.1f}')
        print(f"scoring / baseline = {figures['score_over_read']:.2f} "
              f"({figures['score_csv_over_read']:.2f} with the CSV); "
              f"--jobs 2 speed-up = {figures['jobs2_speedup']:.2f}; Kalman / low-pass "
              f"estimator = {figures['kalman_over_lowpass']:.2f} (medians), "
              f"{figures['kalman_over_lowpass_paired']:.2f} (alternating runs, least of "
              f'{max(args.repeats, 5)} each); --smoother / filter = '
              f"{figures['smoother_over_filter']:.2f}")
        print(f'where the time goes (--no-csv run, least of {args.repeats}): '
              + ', '.join(f'{name} {stages[name]:.3f} s' for name in
                          ('read_raw', 'decode', 'bookkeeping', 'resolve', 'core', 'outputs'))
              + '; without any bookkeeping: '
              f"{figures['vectorised_floor_realtime_factor']:.0f}x real time")
        other = figures['against']
        if other:
            print(f"this checkout against {other['commit']} (fresh processes, alternately, "
                  f"least of {args.repeats}): {other['this_s']:.3f} s / {other['commit_s']:.3f}"
                  f" s = {other['ratio']:.2f} per state; with the time series "
                  f"{other['this_timeseries_s']:.3f} s / {other['commit_timeseries_s']:.3f} s "
                  f"= {other['ratio_timeseries']:.2f}")
            targets['over_commit_le_1_5'] = max(other['ratio'], other['ratio_timeseries']) \
                <= TARGET_KALMAN_OVER_LOWPASS
            if 'ratio_imu' in other:
                print(f"with the IMU at {args.imu:g} Hz: {other['this_imu_s']:.3f} s / "
                      f"{other['commit_imu_s']:.3f} s = {other['ratio_imu']:.2f} per state")
                targets['over_commit_imu_le_1_5'] = \
                    other['ratio_imu'] <= TARGET_KALMAN_OVER_LOWPASS
        for name, met in targets.items():
            print(f"target {name}: {'met' if met else 'NOT met'}")
        print(json.dumps({'benchmark': 'replay', **figures, 'targets': targets}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
