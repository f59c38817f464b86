"""
``tosm_demo``: the online monitor on a bundled sample bag, live in the terminal.

Starts ``tosm_monitor_node`` (with ``config/params/<robot>.yaml``) as its own process, plays
``bags/<bag>`` into it with ``tosm_player`` and shows the node's output: the margin and
critical axis every ``log_period`` and every alarm transition as it happens.  DDS discovery
is kept on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless set otherwise.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import List, Optional

from rosbags.highlevel import AnyReader
from tosm_monitor.resources import PACKAGE_NAME, package_share

__all__ = ['main']


def _share_file(relative: str) -> str:
    found = package_share(PACKAGE_NAME, relative)
    if found is None:
        raise FileNotFoundError(f'{relative} not found in the {PACKAGE_NAME} share folder')
    return str(found)


def _bag_seconds(bag: str) -> float:
    """Return a bag's recorded length [s] (rosbags reads its metadata)."""
    with AnyReader([Path(bag)]) as reader:
        return reader.duration * 1e-9


def main(argv: Optional[List[str]] = None) -> int:
    """Run the demo; return the node's exit code."""
    parser = argparse.ArgumentParser(prog='tosm_demo', description=__doc__.strip()
                                     .splitlines()[0].split(': ', 1)[1])
    parser.add_argument('--bag', default='reference_reach_brake', help='sample bag name')
    parser.add_argument('--robot', default='reference_dual_arm', help='robot params file')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    parser.add_argument('--log-period', type=float, default=0.5, help='margin log period [s]')
    args = parser.parse_args(argv)
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('RCUTILS_CONSOLE_OUTPUT_FORMAT', '[{severity}] [{name}]: {message}')
    env.setdefault('PYTHONUNBUFFERED', '1')
    try:
        params = _share_file(f'config/params/{args.robot}.yaml')
        bag = _share_file(f'bags/{args.bag}')
    except FileNotFoundError as error:
        print(f'tosm_demo: error: {error}', file=sys.stderr)
        return 2
    extra = []
    if args.rate > 1.0:
        # Played faster than real time, the bag's stamps run ahead of the node clock by
        # (1 - 1/rate) of the time played; the node would reject them (max_stamp_ahead).
        ahead = _bag_seconds(bag) * (1.0 - 1.0 / args.rate) + 1.0
        extra = ['-p', f'max_stamp_ahead:={ahead:.1f}']
        print(f'tosm_demo: playing at {args.rate:g}x: max_stamp_ahead raised to {ahead:.1f} s',
              flush=True)
    node = subprocess.Popen(
        [sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args', '--params-file', params,
         '-p', f'log_period:={args.log_period}'] + extra, env=env)
    try:
        time.sleep(1.0)            # let the node load the model and subscribe
        if node.poll() is not None:
            return node.returncode
        player = subprocess.run(
            [sys.executable, '-m', 'tosm_monitor.offline.player', bag, '--rate', str(args.rate),
             '--ros-args', '--log-level', 'warn'], env=env)
        time.sleep(2.0)            # the node reports the end of data as STALE
        if player.returncode != 0:
            return player.returncode
    except KeyboardInterrupt:
        pass
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
            try:
                node.wait(timeout=10)
            except subprocess.TimeoutExpired:
                node.kill()
    return 0 if node.returncode in (0, -signal.SIGINT) else node.returncode


if __name__ == '__main__':
    sys.exit(main())
