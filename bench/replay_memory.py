#!/usr/bin/env python3
"""
Benchmark the replay's peak memory against bag length (issue 12: bounded memory).

Writes dual-arm bags (reference robot, JointState at 500 Hz, odometry at 50 Hz) of each
``--minutes`` length into a temporary folder, then, each in a fresh process, measures the
peak resident set size of:

* the baseline: rosbags ``AnyReader`` reading and deserialising every message of the bag;
* ``tosm_replay`` on the bag with its default outputs (time series CSV and Parquet, summary,
  plot);
* with ``--smoother`` also ``tosm_replay --smoother`` (the RTS smoother, which holds back
  ``SMOOTHER_LOOKAHEAD`` of states per chunk), default outputs too.

Prints a table, then as its last line one JSON object with the same figures.  The target: a
peak of at most 500 MB whatever the length (the growth per minute of bag says whether it holds
for longer ones).
Usage: ``python bench/replay_memory.py [--minutes 1 10] [--smoother]``.
"""

import argparse
import json
import math
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'scripts'))
sys.path.insert(0, str(ROOT / 'bench'))

from make_sample_bags import Scenario, write_bag  # noqa: E402, I100  (scripts/ on sys.path)
from replay import surging_base, swinging_arms  # noqa: E402  (bench/replay.py)

TARGET_PEAK_MB = 500.0

# Each measured run: a fresh interpreter that reports its own peak RSS: VmHWM [kB] of
# /proc/self/status (ru_maxrss would count the forking parent's size: Linux keeps it on exec).
_PEAK = """
def peak_kb():
    with open('/proc/self/status') as status:
        return next(int(line.split()[1]) for line in status if line.startswith('VmHWM'))
"""
# The loop of bench/replay.py's read_and_deserialise, written out: importing that module
# would load tosm_monitor (Pinocchio, ...) into the baseline's memory.
_BASELINE = _PEAK + """
import sys
from pathlib import Path
from rosbags.highlevel import AnyReader
with AnyReader([Path(sys.argv[1])]) as reader:
    for connection, _, raw in reader.messages():
        reader.deserialize(raw, connection.msgtype)
print(peak_kb())
"""
_REPLAY = _PEAK + """
import contextlib, io, sys
from tosm_monitor.offline.replay import main
with contextlib.redirect_stdout(io.StringIO()):
    main([sys.argv[1], '--robot', 'reference_dual_arm', '--output', sys.argv[2], '--quiet',
          '--fail-on', 'never'] + sys.argv[3:])
print(peak_kb())
"""


def peak(code: str, *args: str) -> tuple:
    """Run ``code`` in a fresh interpreter; return (its peak RSS [MB], wall time [s])."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, '-c', code, *args], check=True,
                          capture_output=True, text=True)
    return int(done.stdout.split()[-1]) / 1024.0, time.perf_counter() - start


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='Benchmark the replay peak memory.')
    parser.add_argument('--minutes', type=float, nargs='+', default=[1.0, 10.0],
                        help='bag lengths [min]')
    parser.add_argument('--smoother', action='store_true',
                        help='also measure tosm_replay --smoother')
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='tosm_bench_memory_'))
    rows = []
    try:
        for minutes in args.minutes:
            seconds = 60.0 * minutes
            scenario = Scenario(f'memory_{minutes:g}min', 'reference_dual_arm', seconds, 500.0,
                                50.0, swinging_arms, surging_base, 'benchmark')
            bag = write_bag(scenario, work)
            messages = int(round(seconds * 550))
            base_mb, base_s = peak(_BASELINE, str(bag))
            replay_mb, replay_s = peak(_REPLAY, str(bag), str(work / 'out'))
            smoother_mb = smoother_s = math.nan
            if args.smoother:
                smoother_mb, smoother_s = peak(_REPLAY, str(bag), str(work / 'out_smoother'),
                                               '--smoother')
            shutil.rmtree(bag)
            rows.append({'minutes': minutes, 'messages': messages,
                         'baseline_peak_mb': base_mb, 'baseline_s': base_s,
                         'replay_peak_mb': replay_mb, 'replay_s': replay_s,
                         'replay_realtime_factor': seconds / replay_s,
                         'smoother_peak_mb': smoother_mb, 'smoother_s': smoother_s})
        print('tosm_replay peak RSS vs rosbags read + deserialise, dual-arm bags '
              '(500 Hz JointState + 50 Hz odometry), each run in a fresh process')
        print(f"{'bag':>10}{'messages':>10}{'baseline MB':>13}{'replay MB':>11}"
              f"{'replay s':>10}{'x real time':>13}{'smoother MB':>13}{'smoother s':>12}")
        for r in rows:
            print(f"{r['minutes']:>8g} m{r['messages']:>10}{r['baseline_peak_mb']:>13.0f}"
                  f"{r['replay_peak_mb']:>11.0f}{r['replay_s']:>10.1f}"
                  f"{r['replay_realtime_factor']:>13.1f}{r['smoother_peak_mb']:>13.0f}"
                  f"{r['smoother_s']:>12.1f}")
        growth = smoother_growth = math.nan
        if len(rows) > 1:
            span = rows[-1]['minutes'] - rows[0]['minutes']
            growth = (rows[-1]['replay_peak_mb'] - rows[0]['replay_peak_mb']) / span
            smoother_growth = (rows[-1]['smoother_peak_mb'] - rows[0]['smoother_peak_mb']) / span
            print(f'replay peak growth: {growth:+.2f} MB per minute of bag'
                  + (f'; --smoother: {smoother_growth:+.2f}' if args.smoother else ''))
        met = all(r['replay_peak_mb'] <= TARGET_PEAK_MB for r in rows)
        print(f"target peak_le_500_mb: {'met' if met else 'NOT met'}")
        targets = {'peak_le_500_mb': met}
        if args.smoother:
            targets['smoother_peak_le_500_mb'] = all(r['smoother_peak_mb'] <= TARGET_PEAK_MB
                                                     for r in rows)
            print('target smoother_peak_le_500_mb: '
                  f"{'met' if targets['smoother_peak_le_500_mb'] else 'NOT met'}")

        def measured(value):           # JSON has no NaN: not measured is null
            return None if isinstance(value, float) and math.isnan(value) else value
        bags = [{key: measured(value) for key, value in r.items()} for r in rows]
        print(json.dumps({'benchmark': 'replay_memory', 'bags': bags,
                          'growth_mb_per_minute': measured(growth),
                          'smoother_growth_mb_per_minute': measured(smoother_growth),
                          'targets': targets}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
