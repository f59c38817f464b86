"""
``tosm_replay``: score recorded bags offline with exactly the online node's computation.

Every bag is read (``bag_reading``), its JointState / Odometry / Imu messages go through the
same conversions, estimator, core and alarm logic as in ``tosm_monitor_node`` (the shared
``StabilityMonitor``; the core runs batched, which gives the same numbers), with the same
parameters (``--params-file`` takes the node's file).  Per bag, into ``OUTPUT/<bag>/``:
``timeseries.csv``, ``summary.json``, ``plot.png`` and, with ``--write-bag``, ``scored/`` (a
copy of the bag with the node's output topics added).  Over all bags: ``index.csv``,
``index.json`` and the fleet dataset ``OUTPUT/fleet/`` (``fleet``: the time series, alarm
episodes and summaries in Parquet, partitioned by robot, day and bag).  Bags are scored in a
process pool (``--jobs``) or one per Dask task (``--engine dask``, ``--scheduler``).

Exit code: 0 every bag stayed above the fail level; 1 some bag reached it (``--fail-on``,
default CRITICAL); 2 an input or configuration error (a bag that cannot be read, is damaged,
lacks the configured topics, gives margins for less than ``--min-coverage`` of its joint
states or time, or none at all) — 2 wins over 1.
"""

from __future__ import annotations

import argparse
from array import array
from bisect import bisect_right
from concurrent.futures import ProcessPoolExecutor
import csv
import dataclasses
from dataclasses import dataclass, field
import glob
from itertools import islice
import json
import os
from pathlib import Path
import shutil
import sys
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.alarms import AlarmLevel, AlarmMonitor
from tosm_monitor.conversions import (imu_sample, ImuSample, InputRejected, joint_state_sample,
                                      JointStateSample, odometry_sample, OdometrySample)
from tosm_monitor.core.acceleration_limits import AccelerationLimits, summary_batch, SUMMARY_NAMES
from tosm_monitor.core.robot import ConfigError, load_robot_config, Payload, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.estimation import imm_kernels
from tosm_monitor.monitor import (DeferredOverflow, MonitorOutput, MonitorSettings, ScoredSeries,
                                  series_from_outputs, SMOOTHER_LOOKAHEAD, StabilityMonitor)
from tosm_monitor.offline import fleet
from tosm_monitor.offline.bag_reading import absolute_topic, BagMessages, open_bag, RawMessage
from tosm_monitor.offline.cdr_bulk import imu_samples, joint_state_samples, odometry_samples
from tosm_monitor.offline.coverage import CoverageRecorder, shortfall
from tosm_monitor.offline.series_digest import SeriesDigest
from tosm_monitor.resources import PACKAGE_NAME, package_share, robot_config_path
from tosm_monitor.ros.parameters import (defaults, load_params_file, monitor_settings,
                                         parameter_table, ParameterValueError, parse_override,
                                         validate_parameters)

__all__ = ['ReplayConfig', 'find_bags', 'main', 'score_bag']

FAIL_LEVELS = {'WARN': AlarmLevel.WARN, 'CRITICAL': AlarmLevel.CRITICAL, 'never': None}
EXIT_OK, EXIT_FAIL_LEVEL, EXIT_ERROR = 0, 1, 2


@dataclass
class ReplayConfig:
    """
    What to score and how: robot, node parameters, topics, outputs.

    ``parameters`` are node parameters (defaults + ``--params-file`` + overrides); the topic
    names default to the node's (relative names resolve in the root namespace, as the node's).
    """

    robot: str = 'auto'
    parameters: Dict[str, Any] = field(default_factory=dict)
    output: Path = Path('out/replay')
    fail_on: str = 'CRITICAL'
    write_bag: bool = False
    plot: bool = True
    timeseries: bool = True
    csv: bool = True                # timeseries.csv beside the Parquet partition
    progress: bool = False
    params_file: Optional[str] = None
    smoother: bool = False
    limits: bool = False
    min_coverage: float = 0.95

    def topic(self, name: str) -> str:
        """Return a parameter's topic name made absolute ('' stays '')."""
        value = str(self.parameters.get(name, defaults().get(name, '')))
        return absolute_topic(value) if value else value

    @property
    def joint_topics(self) -> List[str]:
        """Return the JointState topics, absolute."""
        topics = self.parameters.get('joint_state_topics', defaults()['joint_state_topics'])
        return [absolute_topic(t) for t in topics]


_JOINT_STATE = 'sensor_msgs/msg/JointState'
_ODOMETRY = 'nav_msgs/msg/Odometry'
_IMU = 'sensor_msgs/msg/Imu'


BARE_SUFFIXES = ('.mcap', '.db3')      # storage files read without a bag folder


def bag_name(path: Path) -> str:
    """Return the name a bag's outputs are filed under (the folder or file stem)."""
    return path.stem if path.suffix in BARE_SUFFIXES else path.name


def find_bags(inputs: Sequence[str]) -> List[Path]:
    """
    Expand paths, folders and globs into bags: rosbag2 folders, bare ``.mcap`` and ``.db3``.

    A folder with ``metadata.yaml`` is one bag; another folder is searched for bags (and for
    storage files outside any bag folder).
    """
    found: List[Path] = []
    for item in inputs:
        matches = [Path(p) for p in sorted(glob.glob(item))] or [Path(item)]
        for path in matches:
            if path.is_dir() and not (path / 'metadata.yaml').exists():
                inner = sorted({p.parent for p in path.rglob('metadata.yaml')})
                inner += sorted(p for suffix in BARE_SUFFIXES for p in path.rglob(f'*{suffix}')
                                if not (p.parent / 'metadata.yaml').exists())
                found.extend(inner if inner else [path])
            else:
                found.append(path)
    unique: List[Path] = []
    for path in found:
        if path not in unique:
            unique.append(path)
    return unique


class _Progress:
    """A progress bar on stderr, redrawn at most every 0.2 s."""

    def __init__(self, enabled: bool, label: str, total: Optional[int]):
        self.enabled, self.label, self.total = enabled, label, total
        self._last = 0.0

    def show(self, count: int) -> None:
        """Show ``count`` messages done."""
        if self.enabled and time.monotonic() - self._last > 0.2:
            self._last = time.monotonic()
            if self.total:
                done = min(count / self.total, 1.0)
                bar = '#' * int(30 * done)
                sys.stderr.write(f'\r{self.label}: [{bar:<30}] {100 * done:3.0f}%')
            else:
                sys.stderr.write(f'\r{self.label}: {count} messages')
            sys.stderr.flush()

    def close(self) -> None:
        """Clear the bar."""
        if self.enabled:
            sys.stderr.write('\r' + ' ' * 60 + '\r')


def _header_ns(msg: Any) -> Optional[int]:
    """Return a message's header stamp [ns], or None if it has none that reads."""
    try:
        stamp = msg.header.stamp
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError):
        return None


_BLOCK = 2048          # messages read ahead, their JointStates decoded together


def _decoders(config: ReplayConfig) -> Dict[Tuple[str, str], Callable]:
    """Return the bulk decoder (``cdr_bulk``) of each (topic, type) the replay converts."""
    decoders = {(topic, _JOINT_STATE): joint_state_samples for topic in config.joint_topics}
    if config.topic('odom_topic'):
        decoders[(config.topic('odom_topic'), _ODOMETRY)] = odometry_samples
    if config.topic('imu_topic'):
        decoders[(config.topic('imu_topic'), _IMU)] = imu_samples
    return decoders


def _decoded(messages: Iterable[RawMessage], decoders: Dict[Tuple[str, str], Callable]
             ) -> Iterator[Tuple[str, str, int, bytes, Any, Any]]:
    """
    Yield each message with its JointState, Odometry or Imu decoded in bulk (``cdr_bulk``).

    (topic, type, log time, bytes, message, sample): for a message of a (topic, type) in
    ``decoders`` that its decoder reads, the decoded message (None for a JointState whose
    sample is good) and its sample or rejection (``cdr_bulk.joint_state_samples``,
    ``odometry_samples``, ``imu_samples``); else None and None, for rosbags to deserialise.
    Messages are read ``_BLOCK`` at a time, in their order.
    """
    messages = iter(messages)
    while True:
        block = list(islice(messages, _BLOCK))
        if not block:
            return
        decoded: List[Any] = [(None, None)] * len(block)
        chosen: Dict[Callable, List[int]] = {}
        for k, m in enumerate(block):
            decoder = decoders.get((m.topic, m.msgtype))
            if decoder is not None:
                chosen.setdefault(decoder, []).append(k)
        for decoder, rows in chosen.items():
            for k, pair in zip(rows, decoder([block[k].data for k in rows])):
                if pair is not None:
                    decoded[k] = pair
        for message, (msg, sample) in zip(block, decoded):
            yield message.topic, message.msgtype, message.log_time, message.data, msg, sample


_CHUNK = 16384          # joint states read between two scorings (the replay's memory bound)
_RUN_SPLIT = 16         # a run refused whole is tried in halves down to this many samples


def _read(bag: BagMessages, config: ReplayConfig, monitor: StabilityMonitor,
          report: Dict[str, Any], progress: _Progress, joints: CoverageRecorder,
          score: Callable[[List[MonitorOutput], bool], None], chunk: int = _CHUNK,
          marks: Optional[array] = None) -> None:
    """
    Feed the bag's messages to the monitor; add every joint state read to ``joints``.

    ``score`` is called every ``chunk`` joint states read and at the end
    (its second argument True), with the online monitor's outputs since its last call (the
    deferred monitor records its states instead: ``score`` resolves them).  A chunk never
    ends between two joint states stamped alike (per-arm publishers): each output is logged
    when the last of its stamp's inputs was (``CoverageRecorder.log_times``).  ``marks``
    gets, per joint state read, the monitor's joint samples recorded by then (the smoother
    gives the states of the samples up to a point: ``_Scored.add``).
    """
    joint_topics = set(config.joint_topics)
    odom, imu = config.topic('odom_topic'), config.topic('imu_topic')
    use_imu = bool(config.parameters.get('use_imu', False))
    wanted = [t for t in config.joint_topics + [odom] + ([imu] if use_imu else []) if t]
    outputs: List[MonitorOutput] = []
    problems: Dict[str, int] = {}
    read: Dict[str, int] = dict.fromkeys(wanted, 0)
    gaps: List[Dict[str, float]] = []
    last_joint: Optional[float] = None
    max_gap = float(config.parameters.get('max_gap', defaults()['max_gap']))
    deserialize = bag.deserialize
    feed = monitor.record_joint_state if monitor.deferred else monitor.joint_state
    joint_count, due, last_ns = 0, False, None
    # Good joint samples of one topic in a row (joint count, log time, sample), fed at once
    # (``StabilityMonitor.record_joint_run``) when the next message is another topic's.  A
    # platform message between them (odometry, IMU) is fed at once and the run goes on, with
    # the platform's part of each state taken before it (``platform_parts``; Kalman): per
    # run, not per IMU sample (with a 200 Hz IMU the runs were 4× as many, and shorter).
    run: List[Tuple[int, int, JointStateSample]] = []
    parts: List[tuple] = []          # the platform's part of run[:len(parts)] (a mixed run)
    run_topic = ''
    spans = monitor.platform_parts([]) is not None and marks is None
    platform_types = (OdometrySample, ImuSample)
    crossed = False                  # a chunk's end falls in the run (it ends it there)

    def marked(stamp_ns: Optional[int], log_ns: int, cause: str = '') -> None:
        joints.add(stamp_ns, log_ns, cause)
        marks.append(monitor.samples_recorded)
    add = joints.add if marks is None else marked

    def gap_rule(stamp: float) -> None:
        nonlocal last_joint
        if last_joint is None:
            last_joint = stamp
        elif stamp > last_joint:
            if stamp - last_joint > max_gap:
                gaps.append({'start': last_joint, 'duration': stamp - last_joint})
            last_joint = stamp

    def one(topic: str, log_time: int, sample: JointStateSample,
            part: Optional[tuple] = None) -> None:
        """Feed one good joint sample; add it to the coverage with its cause."""
        rejections = monitor.rejection_count
        state = feed(sample, topic) if part is None else feed(sample, topic, part)
        gap_rule(sample.stamp)
        cause = ''
        if not state:
            if monitor.rejection_count != rejections:
                cause = f'rejected: {monitor.last_rejection_reason}'
            elif monitor.problem:
                cause = monitor.problem.split(':')[0]
                problems[cause] = problems.get(cause, 0) + 1
            else:
                cause = 'no margin'
        elif state is not True:
            outputs.append(state)
        add(sample.stamp_ns if sample.stamp_ns is not None
            else round(sample.stamp * 1e9), log_time, cause)

    def feed_run(topic: str, part: List[Tuple[int, int, JointStateSample]],
                 platform: Optional[List[tuple]]) -> None:
        before = monitor.samples_recorded
        if len(part) > 1 and monitor.record_joint_run([p[2] for p in part], topic, platform):
            for *_, sample in part:
                gap_rule(sample.stamp)
            joints.add_recorded([p[2].stamp_ns for p in part], [p[1] for p in part])
            if marks is not None:          # ``marked``'s, per sample: one more each
                marks.extend(range(before + 1, before + len(part) + 1))
            return
        if len(part) > _RUN_SPLIT:     # refused (a sample gives no state): halves, in order
            half = len(part) // 2
            feed_run(topic, part[:half], None if platform is None else platform[:half])
            feed_run(topic, part[half:], None if platform is None else platform[half:])
            return
        for k, (_, log_time, sample) in enumerate(part):
            one(topic, log_time, sample, None if platform is None else platform[k])

    def chunk_ends(stamp_ns: Optional[int], before: Callable[[], None] = lambda: None
                   ) -> bool:
        """
        Score the chunk before a joint sample if one is due and its stamp is new (above).

        ``before`` runs first when it does (feeds the chunk's samples still held).
        """
        nonlocal due, last_ns, outputs
        ends = due and stamp_ns != last_ns
        if ends:
            before()
            score(outputs, False)
            outputs, due = [], False
        last_ns = stamp_ns
        return ends

    def flush() -> None:
        """Feed the run of good joint samples, scoring where a chunk ends."""
        nonlocal due, crossed
        mixed = bool(parts)
        if mixed:                      # the samples since the run's last platform message
            parts.extend(monitor.platform_parts([r[2] for r in run[len(parts):]]))
        begin = 0
        for k, (count, _, sample) in enumerate(run):
            due = due or not count % chunk
            if chunk_ends(sample.stamp_ns, lambda: feed_run(
                    run_topic, run[begin:k], parts[begin:k] if mixed else None)):
                begin = k
        feed_run(run_topic, run[begin:], parts[begin:] if mixed else None)
        run.clear()
        parts.clear()
        crossed = False

    for count, (topic, msgtype, log_time, data, msg, sample) in enumerate(
            _decoded(bag.messages(wanted), _decoders(config)), 1):
        if not count & 1023:
            progress.show(count)
        read[topic] += 1
        is_joint = topic in joint_topics
        if is_joint:
            joint_count += 1
            if msg is None and type(sample) is JointStateSample:
                if run and topic != run_topic:
                    flush()
                run.append((joint_count, log_time, sample))
                run_topic = topic
                crossed = crossed or not joint_count % chunk
                continue
        if (run and spans and not is_joint and type(sample) in platform_types
                and not (due or crossed) and (topic == odom or topic == imu)):
            # a good platform message inside a run: the states so far take the platform as
            # it is, then the run goes on (a chunk's end ends it: flushed as before)
            parts.extend(monitor.platform_parts([r[2] for r in run[len(parts):]]))
            if topic == odom:
                monitor.odometry(sample, topic)
            else:
                monitor.imu(sample, topic)
            continue
        if run:
            flush()
        if is_joint:
            due = due or not joint_count % chunk
        if msg is None and sample is None:
            try:
                msg = deserialize(data, msgtype)
            except Exception as error:  # a corrupt message inside an intact bag: count it
                monitor.reject(topic, InputRejected('undecodable', f'{error}'))
                if is_joint:
                    add(None, log_time, 'rejected: undecodable')
                continue
        try:
            if is_joint:
                if sample is None:
                    sample = joint_state_sample(msg)
                elif type(sample) is InputRejected:
                    raise sample
                chunk_ends(sample.stamp_ns)
                one(topic, log_time, sample)
            elif type(sample) is InputRejected:
                raise sample
            elif topic == odom:
                monitor.odometry(sample or odometry_sample(msg), topic)
            elif topic == imu:
                monitor.imu(sample or imu_sample(msg), topic)
        except InputRejected as error:
            monitor.reject(topic, error)
            if is_joint:
                add(_header_ns(msg), log_time, f'rejected: {error.reason}')
    if run:
        flush()
    score(outputs, True)
    report['messages_read'] = read
    report['gaps'] = gaps
    report['no_margin_samples'] = problems


class _Scored:
    """
    Where the replay puts each scored chunk: digest, coverage, time series, scored bag.

    Nothing of a chunk is kept once it is added: the summary and plot come from the digest
    and the coverage, the rows go to the files (``--limits`` adds its columns per chunk,
    ``--write-bag`` writes each chunk's outputs).
    """

    def __init__(self, config: ReplayConfig, path: Path, out: Path,
                 evaluator: StabilityEvaluator, settings: MonitorSettings,
                 report: Dict[str, Any]):
        self.config, self.path, self.out = config, path, out
        self.evaluator, self.settings, self.report = evaluator, settings, report
        self.n_axes = evaluator.polygon.n_axes
        self.digest = SeriesDigest(settings.critical, settings.max_gap, self.n_axes)
        self.joints = CoverageRecorder(settings.max_gap)
        self.invalid = 0                         # states the core found not finite
        self.marks = array('q')                  # the smoother's: see ``add``
        self.timeseries = (_TimeseriesFiles(out, self.n_axes, config.csv) if config.timeseries
                           else None)
        self.scored_bag = None                   # ScoredBagWriter, from the first margin
        self.scored_bag_failed = False

    def add(self, series: ScoredSeries, samples: Optional[int] = None) -> None:
        """
        Take the next chunk of the series.

        ``samples``: it holds the states of the monitor's joint samples before this count
        only (the smoother's), so only the joint states read up to them are settled
        (``marks``: per joint state read, the samples recorded by then).
        """
        stamps_ns = _stamps_ns(series)
        rows = None
        if samples is not None:
            rows = bisect_right(self.marks, samples)
            del self.marks[:rows]
        log_ns = self.joints.settle(stamps_ns, rows)
        if not len(series):
            return
        if self.config.limits:
            _add_limits(series, self.config, self.evaluator, self.settings, self.report)
        self.digest.add(series)
        if self.timeseries is not None:
            self.timeseries.add(series, stamps_ns)
        if self.config.write_bag and not self.scored_bag_failed:
            self._write_bag(series, log_ns)

    def _write_bag(self, series: ScoredSeries, log_ns: np.ndarray) -> None:
        """Add a chunk's outputs to the scored copy; on a failure, name it, remove the copy."""
        from tosm_monitor.offline.scored_bag import ScoredBagWriter
        try:
            if self.scored_bag is None:
                p = self.config.parameters
                self.scored_bag = ScoredBagWriter(
                    self.path, self.out / 'scored', self.evaluator, self.settings,
                    float(p.get('markers_period', 0.1)), float(p.get('diagnostics_period', 1.0)),
                    float(p.get('stale_timeout', 0.5)))
            self.scored_bag.add(series, log_ns)
        except Exception as error:  # noqa: BLE001 (the scores stand; the copy goes)
            self._drop_bag(error)

    def _drop_bag(self, error: Optional[Exception]) -> None:
        if self.scored_bag is not None:
            self.scored_bag.abort()
            self.scored_bag = None
        shutil.rmtree(self.out / 'scored', ignore_errors=True)
        if error is not None:
            self.scored_bag_failed = True
            self.report['errors'].append(f'{self.path}: scored bag not written: '
                                         f'{type(error).__name__}: {error}')

    def finish(self) -> List[str]:
        """Place the files written; return them (relative to the bag's folder)."""
        written = self.timeseries.finish(self.report) if self.timeseries is not None else []
        if self.scored_bag is not None:
            try:
                self.report['warnings'] += self.scored_bag.close()
                written.append('scored/')
            except Exception as error:  # noqa: BLE001 (as in _write_bag)
                self.scored_bag = None
                self._drop_bag(error)
        return written

    def discard(self) -> None:
        """Forget everything written (the bag is scored again, or gave no margin)."""
        if self.timeseries is not None:
            self.timeseries.discard()
        if self.scored_bag is not None:
            self._drop_bag(None)


def _evaluate(bag: BagMessages, path: Path, config: ReplayConfig,
              evaluator: StabilityEvaluator, settings: MonitorSettings,
              report: Dict[str, Any], progress: _Progress, out: Path
              ) -> Tuple[StabilityMonitor, _Scored]:
    """
    Score the bag's states; return the monitor (for its statistics) and the scored chunks.

    Deferred first: every filter and the core run over each chunk of the bag at once (the
    filters carry on from chunk to chunk; the smoother, non-causal, holds the last
    ``SMOOTHER_LOOKAHEAD`` of each chunk back for the next).  If a filter overflowed (finite
    inputs whose differences are not), the bag is read again with the online monitor, which
    restarts that filter exactly where the node would.
    """
    monitor = StabilityMonitor(evaluator, settings, deferred=True)
    scored = _Scored(config, path, out, evaluator, settings, report)

    def score_deferred(_: List[MonitorOutput], final: bool) -> None:
        batch = monitor.resolve(final)
        series = monitor.score_batch(batch)
        scored.invalid += len(batch) - len(series)
        scored.add(series, monitor.samples_resolved if settings.smoother else None)

    try:
        try:
            _read(bag, config, monitor, report, progress, scored.joints, score_deferred,
                  _CHUNK, scored.marks if settings.smoother else None)
        except DeferredOverflow:
            scored.discard()
            bag.close()
            bag = open_bag(path)
            if settings.smoother:
                report['warnings'].append('a filter overflowed (finite inputs whose estimates '
                                          'are not): scored without the smoother, as the node '
                                          'would')
                settings = dataclasses.replace(settings, smoother=False)
            monitor = StabilityMonitor(evaluator, settings)
            scored = _Scored(config, path, out, evaluator, settings, report)
            n_joints = evaluator.robot.n_joints

            def score_online(outputs: List[MonitorOutput], final: bool) -> None:
                scored.add(series_from_outputs(outputs, n_joints, scored.n_axes))

            _read(bag, config, monitor, report, _Progress(False, '', None), scored.joints,
                  score_online, _CHUNK)
    except BaseException:
        scored.discard()          # a bag that fails part-way leaves no partial files
        raise
    finally:
        bag.close()
    if scored.invalid:          # what the online monitor reports for each of them
        problems = report['no_margin_samples']
        problems['no margin'] = problems.get('no margin', 0) + scored.invalid
    return monitor, scored


_MODELS: Dict[str, tuple] = {}   # robot name -> (RobotModel, StabilityEvaluator), per process


def bundled_robots() -> List[str]:
    """Return the names of the robot configs shipped in config/robots/."""
    folder = package_share(PACKAGE_NAME, 'config/robots')
    return sorted(p.stem for p in folder.glob('*.yaml')) if folder else []


def detect_robot(bag: BagMessages, joint_topics: Sequence[str], settle: int = 200,
                 limit: int = 20000) -> str:
    """
    Return the bundled robot whose monitored joints the bag's JointStates name.

    JointStates are read until ``settle`` of them in a row name no new joint (per-arm
    publishers, a gripper's slow topic: the first ones need not name every joint), at most
    ``limit``.

    Raises
    ------
    ValueError
        If no bundled robot matches; the message lists the joints seen.

    """
    names: set = set()
    unchanged = 0
    for k, message in enumerate(bag.messages(list(joint_topics))):
        before = len(names)
        try:
            names.update(bag.deserialize(message.data, message.msgtype).name)
        except Exception:  # an undecodable message says nothing about the robot
            pass
        unchanged = unchanged + 1 if len(names) == before else 0
        if unchanged >= settle or k + 1 >= limit:
            break
    matches = []
    for robot in bundled_robots():
        monitored = load_robot_config(robot_config_path(robot)).monitored_joints
        if set(monitored) <= names:
            matches.append((len(monitored), robot))
    if not matches:
        shown = sorted(names)[:8]
        raise ValueError(f'no bundled robot ({", ".join(bundled_robots())}) has the joints '
                         f'of this bag ({shown}{" …" if len(names) > 8 else ""}); give --robot')
    return max(matches)[1]


def _configured(config: ReplayConfig, robot_name: Optional[str] = None) -> tuple:
    """
    Return (robot, evaluator, settings) for the configured (or detected) robot.

    Raises
    ------
    ConfigError
        The robot configuration cannot be used.
    ParameterValueError
        A parameter does not fit this robot (e.g. the payload of an arm it does not have).

    """
    name = robot_name or config.robot
    p = dict(defaults())
    p.update(config.parameters)
    key = (name, p.get('platform_inertia'))
    if key not in _MODELS:
        robot = RobotModel.load(robot_config_path(name))
        _MODELS[key] = (robot, StabilityEvaluator(robot,
                                                  platform_inertia=p.get('platform_inertia')))
    robot, evaluator = _MODELS[key]
    validate_parameters(config.parameters, parameter_table(robot.config))
    for group in robot.config.arms:        # payloads: parameters, else the robot config's
        if group.end_effector is not None:
            mass = p.get(f'payload.{group.name}.mass', group.payload.mass)
            com = p.get(f'payload.{group.name}.com', group.payload.com)
            robot.set_payload(group.name, Payload(float(mass), tuple(float(c) for c in com)))
    settings = monitor_settings(p, robot.config.base_frame, robot.config.warn_threshold,
                                robot.config.critical_threshold)
    if config.smoother:
        settings = dataclasses.replace(settings, smoother=True)
    return robot, evaluator, settings


def score_bag(path: Path, config: ReplayConfig, name: Optional[str] = None
              ) -> Dict[str, Any]:
    """
    Score one bag; write its outputs; return its summary (also written as summary.json).

    Never raises for a bad bag: the summary's ``status`` is ``error`` with the cause in
    ``errors``.  Raises ConfigError for a bad robot configuration.  ``name`` is the output
    sub-folder (default: the bag's name).
    """
    name = name or bag_name(path)
    out = config.output / name
    report: Dict[str, Any] = {'bag': str(path), 'robot': config.robot, 'errors': [],
                              'warnings': [], 'status': 'error'}
    started = time.perf_counter()
    try:
        bag = open_bag(path)
    except ValueError as error:
        report['errors'].append(f'{path}: {error}' if str(path) not in str(error)
                                else str(error))
        return _finish_report(report, out)
    report['salvaged'] = bag.salvaged
    report['skipped_topics'] = dict(bag.skipped)
    events = sorted(t for t in bag.skipped if t in bag.service_events)
    unparsed = sorted(t for t in bag.skipped if t not in events)
    if events:
        report['warnings'].append(
            f'{sum(bag.skipped[t] for t in events)} service-event messages on {len(events)} '
            f'topic(s) not read (not tip-over data; their .srv definitions are not messages '
            f'rosbags can parse): {events}')
    if unparsed:
        report['warnings'].append(
            f'{sum(bag.skipped[t] for t in unparsed)} messages on {len(unparsed)} topic(s) '
            f'not read: rosbags cannot parse their recorded definitions: {unparsed}')
    wanted = config.joint_topics + [config.topic('odom_topic')]
    missing = [t for t in wanted if t and t not in bag.topics]
    if missing:
        report['errors'].append(f'{path}: configured topics missing: {missing}; the bag has '
                                f'{sorted(bag.topics)}')
    use_imu = bool(config.parameters.get('use_imu', defaults()['use_imu']))
    expected = {**{t: _JOINT_STATE for t in config.joint_topics},
                config.topic('odom_topic'): _ODOMETRY,
                **({config.topic('imu_topic'): _IMU} if use_imu else {})}
    wrong = {t: bag.topics[t] for t, kind in expected.items()
             if t and t in bag.topics and bag.topics[t] != kind}
    if wrong:
        report['errors'].append(
            f'{path}: configured topics of the wrong type: ' + ', '.join(
                f'{t} is {kind}, not {expected[t]}' for t, kind in sorted(wrong.items())))
        bag.close()
        return _finish_report(report, out)
    if not any(t in bag.topics for t in config.joint_topics):
        if bag.stopped:
            report['errors'].append(f'{path}: damaged: {bag.stopped}')
        bag.close()
        return _finish_report(report, out)
    counts = [bag.counts.get(t) for t in config.joint_topics if t in bag.topics]
    if config.robot == 'auto' and all(c == 0 for c in counts):
        report['messages_read'] = {t: 0 for t in wanted if t in bag.topics}
        report['errors'].append(f'{path}: no margin could be computed: no joint state '
                                f'(sensor_msgs/JointState) messages on {config.joint_topics}')
        bag.close()
        return _finish_report(report, out)
    try:
        robot_name = (detect_robot(bag, config.joint_topics) if config.robot == 'auto'
                      else config.robot)
    except ValueError as error:
        if bag.stopped:
            report['errors'].append(f'{path}: damaged: {bag.stopped}')
        report['errors'].append(f'{path}: {error}')
        bag.close()
        return _finish_report(report, out)
    try:
        robot, evaluator, settings = _configured(config, robot_name)
    except ParameterValueError as error:      # a parameter that the detected robot lacks
        report['errors'].append(f'{path}: robot {robot_name!r} detected: {error}')
        bag.close()
        return _finish_report(report, out)
    report['robot'] = robot.config.name
    report['settings'] = _settings_report(config, robot, evaluator, settings)
    if config.robot == 'auto':
        report['warnings'].append(_auto_warning(report['settings']))
    total = sum(bag.counts.get(t) or 0 for t in wanted) or None
    progress = _Progress(config.progress, name, total)
    try:
        monitor, scored = _evaluate(bag, path, config, evaluator, settings, report, progress,
                                    out)
    finally:
        progress.close()
    digest, joints = scored.digest, scored.joints
    if bag.stopped:
        report['errors'].append(f'{path}: damaged: {bag.stopped}')
    report['lost_spans'] = [{'start': start * 1e-9, 'end': end * 1e-9, 'clock': 'log time'}
                            for start, end in bag.lost]
    for topic, read in report['messages_read'].items():
        announced = bag.counts.get(topic)
        if announced is not None and read < announced and not bag.stopped:
            report['errors'].append(f'{path}: damaged: {announced - read} of the {announced} '
                                    f'messages the index announces on {topic} could not be '
                                    'read')
    undecodable = {topic: stats.rejected['undecodable'] for topic, stats
                   in monitor.stats.items() if stats.rejected.get('undecodable')}
    if undecodable:
        report['errors'].append(f'{path}: damaged: undecodable messages {undecodable}')
    report['locked_joints_moved'] = {
        joint: {'lock_value': m.lock_value, 'unit': m.unit, 'tolerance': m.tolerance,
                'max_deviation': m.max_deviation, 'moment_bound': m.moment_bound,
                'moment_bound_of_tom_norm': m.moment_bound / evaluator.tom_norm,
                'samples': m.samples, 'first_time': m.first_stamp, 'last_time': m.last_stamp}
        for joint, m in sorted(monitor.locked_motion.items())}
    for joint, m in sorted(monitor.locked_motion.items()):
        report['warnings'].append(
            f'{joint} is locked at {m.lock_value:g} {m.unit} by '
            f'{Path(robot.config.source).name} but the data move it up to '
            f'{m.max_deviation:.3g} {m.unit} from there ({m.samples} joint states beyond the '
            f'tolerance {m.tolerance:.3g} {m.unit}): the margins assume it locked and may be '
            f'off by up to {m.moment_bound:.3g} N·m '
            f'({100 * m.moment_bound / evaluator.tom_norm:.1f}% of TOM_norm); monitor it '
            '(arms or extra_joints) or lock it at its real value')
    imu_noise = monitor.imu_noise()
    report['imu_noise'] = imu_noise
    report['joint_noise'] = monitor.joint_noise()    # the σ_q the joint filters weigh by
    if imu_noise is not None and imu_noise['vibration']:
        measured = ', '.join(
            f"{what} σ {imu_noise[f'{key}_sigma']:.3g} {unit} (configured "
            f"{imu_noise[f'{key}_configured']:g})" for key, what, unit in
            (('accel', 'accelerometer', 'm/s²'), ('gyro', 'gyro', 'rad/s'))
            if imu_noise[f'{key}_sigma'] is not None)
        report['warnings'].append(
            f'the IMU is noisier than configured: {measured}, from the second differences of '
            'its samples, i.e. the mount vibrates; the filter weighs the IMU by the measured '
            'noise, the part beyond the configured as heavy-tailed (jolts weighed down, '
            'kalman.imu_outlier_dof); if the margins still follow accelerations the platform '
            'may not have, lower kalman.platform_linear_psd and kalman.platform_tilt_psd, or '
            'use_imu:=false (README R9k, tuning)')
    report['velocities_unused'] = monitor.velocities_unused
    if monitor.velocities_unused:
        report['warnings'].append(
            f'{monitor.velocities_unused} measured joint velocities were not used: more than 6 '
            'σ from what the positions say (JointState.velocity inconsistent with '
            'JointState.position, e.g. zeros while moving); the estimate follows the positions')
    report['rejected'] = {topic: dict(stats.rejected) for topic, stats
                          in sorted(monitor.stats.items()) if stats.rejected}
    report['accepted'] = {topic: stats.accepted for topic, stats
                          in sorted(monitor.stats.items())}
    if not len(digest):
        report['errors'].append(f'{path}: no margin could be computed ('
                                f'{_why_no_margin(report, monitor)})')
    report['warn_threshold'], report['critical_threshold'] = settings.warn, settings.critical
    report['samples_evaluated'] = len(digest)
    report['tom_norm'] = evaluator.tom_norm
    report.update(digest.summary())
    coverage = joints.result()
    coverage['min_coverage'] = config.min_coverage
    report['coverage'] = coverage
    report['coverage_states'] = coverage['states_share']
    report['coverage_time'] = coverage['time_share']
    if len(digest):          # the bag's span, not from its first margin
        report.update({'first_margin': report['start'], 'start': coverage['start'],
                       'end': coverage['end'], 'duration': coverage['span']})
        short = shortfall(coverage, config.min_coverage)
        if short:
            report['errors'].append(f'{path}: {short}')
    report['seconds_to_score'] = time.perf_counter() - started
    if not len(digest):
        scored.discard()
    else:
        config.output.mkdir(parents=True, exist_ok=True)
        out.mkdir(parents=True, exist_ok=True)
        written = report.setdefault('outputs', [])
        written += scored.finish()
        if config.plot:
            from tosm_monitor.offline.plots import plot_replay
            plot_replay(out / 'plot.png', digest.plot_data(), report, evaluator)
            written.append('plot.png')
    return _finish_report(report, out)


def _settings_report(config: ReplayConfig, robot: RobotModel, evaluator: StabilityEvaluator,
                     settings: MonitorSettings) -> Dict[str, Any]:
    """Return every setting that changes the results, and where each came from."""
    given = set(config.parameters)
    frames = {arm.name: arm.end_effector for arm in robot.config.arms}
    payloads = {arm: {'mass': load.mass, 'com': list(load.com), 'frame': frames[arm],
                      'from': 'parameter' if f'payload.{arm}.mass' in given
                      else 'robot config'}
                for arm, load in robot.payloads.items()}
    names = ['estimator', 'cutoff_hz', 'max_gap', 'joint_timeout', 'odom_timeout', 'use_imu',
             'imu_timeout', 'odom_topic', 'odom_child_frame', 'joint_state_topics',
             'locked_joint_tolerance', 'joint_limit_tolerance', 'prismatic_limit_tolerance']
    if settings.estimator == 'kalman':
        names = [n for n in names if n != 'cutoff_hz'] + ['prediction_horizon'] + sorted(
            n for n in defaults() if n.startswith('kalman.'))
    estimator = {name: config.parameters.get(name, defaults()[name]) for name in names}
    if settings.estimator == 'kalman':    # the platform filter's arithmetic (rounding only)
        estimator['imm_backend'] = imm_kernels.describe(settings.platform_backend)
    return {
        'robot': robot.config.name, 'robot_config': robot.config.source,
        'robot_from': ('auto-detected from the joint names' if config.robot == 'auto'
                       else 'parameter robot_config' if config.robot ==
                       config.parameters.get('robot_config') else '--robot'),
        'params_file': config.params_file,
        'payloads': payloads,
        'warn_threshold': settings.warn, 'critical_threshold': settings.critical,
        'hysteresis': settings.hysteresis, 'min_dwell': settings.min_dwell,
        'platform_inertia': bool(evaluator.platform_inertia),
        'tom_norm': evaluator.tom_norm, 'estimator': estimator,
        'smoother': settings.smoother,
        **({'smoother_lookahead_s': SMOOTHER_LOOKAHEAD} if settings.smoother else {}),
        'defaults_used': sorted(n for n in defaults() if n not in given)}


def _payload_text(payloads: Dict[str, Dict[str, Any]]) -> str:
    return ', '.join(f"{arm} {p['mass']:g} kg at {p['frame']}" for arm, p in payloads.items())


_AUTO = 'robot auto-detected as '


def _auto_warning(settings: Dict[str, Any]) -> str:
    return (f"{_AUTO}{settings['robot']} from the joint names: its config's "
            f"assumptions apply (payload {_payload_text(settings['payloads']) or 'none'}, "
            f"warn {settings['warn_threshold']:g} / critical "
            f"{settings['critical_threshold']:g}); give --robot and -p "
            'payload.<arm>.mass:=KG if the robot carried a load')


def _settings_lines(settings: Dict[str, Any]) -> List[str]:
    """Return the settings a bag was scored with, as two terminal lines."""
    est = settings['estimator']
    imu = 'IMU on' if est['use_imu'] else 'IMU off'
    odom = f"odometry {est['odom_topic']}" if est['odom_topic'] else \
        'no odometry (platform at rest)'
    path = Path(settings['robot_config'])
    try:
        path = path.relative_to(Path.cwd())
    except ValueError:
        pass
    params = f", params {settings['params_file']}" if settings.get('params_file') else ''
    return [f"robot {path} ({settings['robot_from']}{params}); payload "
            f"{_payload_text(settings['payloads']) or 'none'}",
            f"warn {settings['warn_threshold']:g}, critical {settings['critical_threshold']:g}; "
            f"platform_inertia {str(settings['platform_inertia']).lower()}; TOM_norm "
            f"{settings['tom_norm']:.1f} N·m; {_estimator_text(est, settings.get('smoother'))}"
            ', max_gap '
            f"{est['max_gap']:g} s; {odom}, {imu}"] + _limits_text(settings.get('limits'))


def _limits_text(limits: Optional[Dict[str, Any]]) -> List[str]:
    if not limits:
        return []
    return [f"limits (R13): φ_min {limits['phi_min']:g} = critical + limits_margin "
            f"{limits['limits_margin']:g}; emergency_deceleration "
            f"{limits['emergency_deceleration']:g} m/s²"]


def _estimator_text(est: Dict[str, Any], smoother: bool = False) -> str:
    if est['estimator'] != 'kalman':
        return f"low-pass {est['cutoff_hz']:g} Hz"
    if smoother:
        return "Kalman with RTS smoother (post-analysis, not the node's computation)"
    return (f"Kalman (joint clock {est['kalman.joint_clock']}, prediction "
            f"{est['prediction_horizon']:g} s)")


def _settings_groups(reports: List[Dict[str, Any]]) -> List[str]:
    """Return the settings of the scored bags, once per distinct set, with its warnings."""
    groups: Dict[str, List[Dict[str, Any]]] = {}
    for r in reports:
        if r.get('settings'):
            groups.setdefault(json.dumps(r['settings'], sort_keys=True, default=float),
                              []).append(r)
    lines = []
    for members in groups.values():
        names = [Path(r['bag']).name for r in members]
        shown = ', '.join(names[:3]) + (f', … ({len(names)} bags)' if len(names) > 3 else '')
        lines.append(f'settings of {shown}:')
        lines += [f'    = {line}' for line in _settings_lines(members[0]['settings'])]
        auto = [w for w in members[0].get('warnings', []) if w.startswith(_AUTO)]
        lines += [f'    ! warning: {w}' for w in auto]
    return lines


def _why_no_margin(report: Dict[str, Any], monitor: StabilityMonitor) -> str:
    reasons = [f'{topic}: {reason} x{count}' for topic, counts in report['rejected'].items()
               for reason, count in counts.items()]
    if reasons:
        hint = ''
        if any('unknown_joint' in counts for counts in report['rejected'].values()):
            hint = f'; is the bag from another robot than {report["robot"]!r}?'
        return 'rejected: ' + ', '.join(reasons) + hint
    if monitor.problem:
        return monitor.problem
    return 'no JointState on the configured topics'


def _stamps_ns(series: ScoredSeries) -> np.ndarray:
    """Return the series' stamps [ns] (exact where known)."""
    return np.array([ns if ns is not None else round(t * 1e9)
                     for t, ns in zip(series.stamp.tolist(), series.stamp_ns)], dtype=np.int64)


def _first_at_or_below(stamps: np.ndarray, values: np.ndarray, level: float
                       ) -> Optional[float]:
    """Return the first stamp whose value is at or below ``level`` [s], or None."""
    found = np.flatnonzero(values <= level)
    return float(stamps[found[0]]) if len(found) else None


def _finish_report(report: Dict[str, Any], out: Path) -> Dict[str, Any]:
    if not report['errors']:
        report['status'] = (report.get('max_level') or 'error').lower()
    out.mkdir(parents=True, exist_ok=True)
    if fleet.available():
        try:
            fleet.write_bag_tables(out.parent / fleet.FLEET_FOLDER, report, out.name)
        except OSError as error:      # the summary still says what was scored
            report['errors'].append(f"{report['bag']}: fleet dataset not written: {error}")
            report['status'] = 'error'
    with open(out / 'summary.json', 'w') as stream:
        json.dump(report, stream, indent=1, default=float)
    return report


def _add_limits(series: ScoredSeries, config: ReplayConfig, evaluator: StabilityEvaluator,
                settings: MonitorSettings, report: Dict[str, Any]) -> None:
    """Compute the node's ~/acceleration_limits values of every state (``--limits``)."""
    p = dict(defaults())
    p.update(config.parameters)
    phi_min = settings.critical + float(p['limits_margin'])
    deceleration = float(p['emergency_deceleration'])
    report['settings']['limits'] = {'phi_min': phi_min, 'limits_margin': p['limits_margin'],
                                    'emergency_deceleration': deceleration}
    states = series.states
    if states is None:
        warning = '--limits: the states were not kept; limits columns left empty (NaN)'
        if warning not in report['warnings']:
            report['warnings'].append(warning)
        series.limits = np.full((len(series), len(SUMMARY_NAMES)), np.nan)
        return
    series.limits = summary_batch(AccelerationLimits(evaluator), states.q, states.dq,
                                  states.ddq, states.twist, states.accel, states.gravity,
                                  series.result.margins, phi_min, deceleration)


class _CsvRows:
    """
    ``timeseries.csv``, written chunk by chunk: time, φ, critical axis, alarm, then floats.

    With pyarrow, by its C++ CSV writer (~3x faster than Python's formatting on a chunk of
    the time series; its floats are the shortest that read back exactly), else by one format
    string per row fed column lists (several times faster than csv.writer; %.17g, also read
    back exactly).  Either way every float parses to the value computed.
    """

    def __init__(self, path: Path, columns: Sequence[str]):
        self.columns = list(columns)
        self._file = open(path, 'wb')
        self._file.write((','.join(self.columns) + '\n').encode())
        self._writer = None

    def write(self, times: List[str], numbers: np.ndarray, axes: List[int],
              levels: List[str], table=None) -> None:
        """
        Append rows: stamps as text, the float columns (φ first), axes, alarm levels.

        ``table``: the same rows as ``fleet.timeseries_table`` (the Parquet's), written by
        pyarrow with the stamps' text for its time; None: by Python's formatting.
        """
        if numbers.shape[1] != len(self.columns) - 3:   # other columns than the header's
            raise ValueError(f'timeseries.csv: {numbers.shape[1]} float columns for '
                             f'{len(self.columns) - 3} in its header')
        if table is not None:
            import pyarrow
            import pyarrow.csv
            table = table.set_column(0, self.columns[0], pyarrow.array(times, pyarrow.string()))
            if self._writer is None:
                self._writer = pyarrow.csv.CSVWriter(
                    self._file, table.schema, write_options=pyarrow.csv.WriteOptions(
                        include_header=False, quoting_style='none'))
            self._writer.write_table(table)
            return
        row = ('%s,%.17g,%d,%s,' + ','.join(['%.17g'] * (numbers.shape[1] - 1)) + '\n')
        values = [times, numbers[:, 0].tolist(), axes, levels] + [
            column.tolist() for column in numbers[:, 1:].T]
        self._file.write(''.join(map(row.__mod__, zip(*values))).encode())

    def close(self) -> None:
        """Flush and close the file."""
        try:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
        finally:
            self._file.close()


class _TimeseriesFiles:
    """
    The time series files, written chunk by chunk.

    ``timeseries.csv`` (unless ``csv`` is False) and, with pyarrow, the bag's partition of the
    fleet dataset; both are written beside the summary and placed by ``finish``.
    """

    def __init__(self, out: Path, n_axes: int, csv: bool = True):
        self.out, self.n_axes, self.csv = out, n_axes, csv
        self.partial = out / '.timeseries.csv.partial'
        self._csv = None
        self._parquet: Optional[fleet.TimeseriesWriter] = None
        self._started = False

    def _table(self, series: ScoredSeries) -> Tuple[List[str], np.ndarray]:
        """Return a chunk's columns and its float columns (from φ on) as one array."""
        n, result = self.n_axes, series.result
        columns = (['time', 'margin', 'critical_axis', 'alarm']
                   + [f'margin_{i + 1}' for i in range(n)] + [f'tom_{i + 1}' for i in range(n)]
                   + ['zmp_x', 'zmp_y', 'zmp_z', 'zmp_distance', 'joint_age', 'odom_age'])
        blocks = [result.margin, result.margins, result.tom, result.zmp, result.zmp_distance,
                  series.joint_age, series.odom_age]
        if series.predicted is not None:     # Kalman estimator: the predicted margin (R9p)
            columns += (['predicted_margin'] + [f'predicted_margin_{i + 1}' for i in range(n)]
                        + ['time_to_critical'])
            blocks += [series.predicted.margin, series.predicted.margins,
                       series.time_to_critical]
        if series.limits is not None:        # --limits: the node's ~/acceleration_limits (R13)
            columns += [f'limits.{name}' for name in SUMMARY_NAMES]
            blocks.append(series.limits)
        return columns, np.column_stack(blocks)

    def add(self, series: ScoredSeries, stamps_ns: np.ndarray) -> None:
        """Append the rows of a chunk (``stamps_ns``: its stamps [ns], ``_stamps_ns``)."""
        columns, numbers = self._table(series)
        axes = (series.result.critical_axis + 1).tolist()
        names = {int(level): level.name for level in AlarmLevel}
        levels = [names[level] for level in series.level.tolist()]
        if not self._started:
            self._started = True
            self.out.mkdir(parents=True, exist_ok=True)
            if self.csv:
                self._csv = _CsvRows(self.partial, columns)
            if fleet.available():
                self._parquet = fleet.TimeseriesWriter(self.out, columns)
        # the rows as a pyarrow table once, for the Parquet and the CSV (pyarrow installed)
        table = (fleet.timeseries_table(stamps_ns, columns, numbers, axes, levels)
                 if self._parquet is not None else None)
        if self._parquet is not None:
            self._parquet.add(table)
        if self._csv is None:
            return
        # The exact input stamps (float seconds lose ~100 ns at epoch scale).
        times = [f'{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}' if ns is not None
                 else f'{t:.9f}' for t, ns in zip(series.stamp.tolist(), series.stamp_ns)]
        self._csv.write(times, numbers, axes, levels, table)

    def finish(self, report: Dict[str, Any]) -> List[str]:
        """Place the files; return the outputs written (relative to the bag's folder)."""
        written = []
        if self._csv is not None:
            self._csv.close()
            self.partial.replace(self.out / 'timeseries.csv')
            self._csv = None
            written.append('timeseries.csv')
        if self._parquet is not None:
            self._parquet.finish(self.out.parent / fleet.FLEET_FOLDER, report, self.out.name)
            self._parquet = None
            written.append(fleet.TIMESERIES_OUTPUT)
        return written

    def discard(self) -> None:
        """Remove what was written."""
        if self._csv is not None:
            self._csv.close()
            self._csv = None
        self.partial.unlink(missing_ok=True)
        if self._parquet is not None:
            self._parquet.discard()
            self._parquet = None


def output_names(bags: Sequence[Path]) -> List[str]:
    """Return each bag's output folder name: its name, prefixed by parents where two clash."""
    names = [bag_name(b) for b in bags]
    depth = 1
    while len(set(names)) < len(names) and depth < 8:
        clashing = {n for n in names if names.count(n) > 1}
        names = ['_'.join([p.name for p in list(b.parents)[:depth][::-1]] + [bag_name(b)])
                 if n in clashing else n for b, n in zip(bags, names)]
        depth += 1
    return names


def _score_safely(args: tuple) -> Dict[str, Any]:
    path, config, name = args
    try:
        return score_bag(path, config, name)
    except ConfigError:
        raise
    except Exception as error:  # one bag's failure must not stop the batch
        report = {'bag': str(path), 'status': 'error', 'errors': [f'{path}: {error!r}']}
        return _finish_report(report, config.output / name)


def exit_code(reports: Iterable[Dict[str, Any]], fail_on: str) -> int:
    """Return 2 if any bag had an error, else 1 if any reached the fail level, else 0."""
    reports = list(reports)
    if not reports or any(r['status'] == 'error' for r in reports):
        return EXIT_ERROR
    level = FAIL_LEVELS[fail_on]
    if level is not None and any(
            AlarmLevel[r['max_level']] >= level for r in reports if r.get('max_level')):
        return EXIT_FAIL_LEVEL
    return EXIT_OK


def _terminal_summary(reports: List[Dict[str, Any]], config: ReplayConfig) -> str:
    width = max([26] + [len(Path(r['bag']).name) + 1 for r in reports])   # names whole
    lines = [f"{'bag':<{width}}{'robot':<20}{'length':>8}{'margins':>9}{'cover':>7}{'min φ':>8}"
             f"{'at [s]':>8}{'axis':>5}{'WARN [s]':>9}{'CRIT [s]':>9}  status"]
    for r in reports:
        name = f"{Path(r['bag']).name:<{width}}{str(r.get('robot', ''))[:19]:<20}"
        if r.get('samples_evaluated'):
            cover = r.get('coverage') or {}
            share = 100 * min(cover.get('states_share', 1.0), cover.get('time_share', 1.0))
            lines.append(
                f"{name}{r['duration']:>7.1f}s{r['samples_evaluated']:>9}{share:>6.1f}%"
                f"{r['min_margin']:>+8.3f}{r['min_margin_time'] - r['start']:>8.2f}"
                f"{r['min_margin_axis']:>5}{r['time_in_warn']:>9.2f}"
                f"{r['time_in_critical']:>9.2f}  {r['status'].upper()}")
        else:
            dash = '-'
            lines.append(f'{name}{dash:>8}{0:>9}{dash:>7}{dash:>8}{dash:>8}{dash:>5}'
                         f'{dash:>9}{dash:>9}  ERROR')
        for warning in r.get('warnings', []):
            if not warning.startswith(_AUTO):        # said once per settings group below
                lines.append(f'    ! warning: {warning}')
        for error in r.get('errors', []):
            lines.append(f'    ! {error}')
        for topic, reasons in sorted(r.get('rejected', {}).items()):
            listed = ', '.join(f'{reason} x{count}' for reason, count in sorted(reasons.items()))
            lines.append(f'    ~ {topic}: rejected {listed}')
        if r.get('gaps'):
            longest = max(g['duration'] for g in r['gaps'])
            lines.append(f"    ~ {len(r['gaps'])} time gap(s) in the joint states, longest "
                         f'{longest:.3f} s')
        lines += _coverage_lines(r.get('coverage'), r.get('start'))
        lines += _joint_noise_lines(r.get('joint_noise'))
    lines += _settings_groups(reports)
    per_bag = ['summary.json']            # and what some bag really has: not every bag scores
    for r in reports:
        per_bag += [name for name in r.get('outputs', [])
                    if name not in per_bag and not name.startswith('..')]
    dataset = f', {fleet.FLEET_FOLDER}/ (Parquet dataset)' if fleet.available() else ''
    lines.append(f"outputs in {config.output}/ (per bag: {', '.join(per_bag)}); index.csv, "
                 f'index.json{dataset}')
    return '\n'.join(lines)


def _joint_noise_lines(noise: Optional[Dict[str, Dict[str, Any]]]) -> List[str]:
    """Return a line per joint class whose positions were weighed finer than configured."""
    lines = []
    for kind, n in sorted((noise or {}).items()):
        if n['measured'] is not None and n['used'] < n['configured']:
            unit = 'm' if kind == 'prismatic' else 'rad'
            lines.append(f"    ~ {kind} joint positions weighed as σ_q {n['used']:.2g} {unit}: "
                         f"measured ≤ {n['measured']:.2g}, configured {n['configured']:.2g} "
                         '(kalman.joint_noise_window)')
    return lines


def _coverage_lines(coverage: Optional[Dict[str, Any]], start: Optional[float]) -> List[str]:
    """Return the terminal lines of a bag's gaps without a margin (none if it has none)."""
    if not coverage or not coverage['gaps'] or start is None:
        return []
    gaps = coverage['gaps']
    causes: Dict[str, float] = {}
    for gap in gaps:
        causes[gap['cause']] = causes.get(gap['cause'], 0.0) + gap['duration']
    longest = max(gaps, key=lambda g: g['duration'])
    listed = '; '.join(f'{cause}: {seconds:.2f} s' for cause, seconds
                       in sorted(causes.items(), key=lambda item: -item[1]))
    return [f"    ~ coverage: margins for {100 * coverage['states_share']:.1f}% of the "
            f"{coverage['joint_states']} joint states, {100 * coverage['time_share']:.1f}% of "
            f'the time; {len(gaps)} gap(s) without a margin ({listed}), longest '
            f"{longest['duration']:.2f} s at {longest['start'] - start:.2f} s"]


def _write_index(reports: List[Dict[str, Any]], output: Path) -> None:
    output.mkdir(parents=True, exist_ok=True)
    keys = ['bag', 'status', 'robot', 'duration', 'samples_evaluated', 'coverage_states',
            'coverage_time', 'min_margin', 'min_margin_time', 'min_margin_axis', 'time_in_warn',
            'time_in_critical', 'max_level', 'errors']
    with open(output / 'index.csv', 'w', newline='') as stream:
        writer = csv.writer(stream)
        writer.writerow(keys)
        for r in reports:
            # one line per bag: an error's own line breaks (a parser's dump) become spaces
            writer.writerow(['; '.join(' '.join(e.split()) for e in r.get(k, []))
                             if k == 'errors' else r.get(k, '') for k in keys])
    with open(output / 'index.json', 'w') as stream:
        json.dump([{k: r.get(k) for k in keys} for r in reports], stream, indent=1,
                  default=float)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(prog='tosm_replay', description=__doc__.strip()
                                     .splitlines()[0].split(': ', 1)[1])
    parser.add_argument('bags', nargs='+', help='bag folders, .mcap files, folders of bags, '
                        'globs')
    parser.add_argument('--robot', default=None, help='bundled robot name or robot YAML '
                        "(default: the params file's robot_config, else 'auto': the bundled "
                        "robot whose joints the bag's JointStates name)")
    parser.add_argument('--params-file', type=Path, default=None,
                        help="the node's parameters YAML (config/params/<robot>.yaml)")
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='override a node parameter (YAML value; string parameters take '
                        'the text as it is), like --ros-args -p; checked against the '
                        "node's parameter table")
    parser.add_argument('--smoother', action='store_true',
                        help='post-analysis: the Kalman estimator with its Rauch-Tung-Striebel '
                        'smoother (each state from the samples before and after it; not '
                        "causal, so not the node's computation; implies -p estimator:=kalman)")
    parser.add_argument('--limits', action='store_true',
                        help="add the node's ~/acceleration_limits values (README R13) to "
                        'the time series, columns limits.<name> (several core passes per '
                        'state: off by default)')
    parser.add_argument('--paper-form', action='store_true',
                        help="the paper's exact form: without the platform's own inertia "
                        '(= -p platform_inertia:=false)')
    parser.add_argument('--joint-topics', nargs='+', default=None, help='JointState topics')
    parser.add_argument('--odom-topic', default=None, help="Odometry topic ('' = none)")
    parser.add_argument('--output', type=Path, default=Path('out/replay'),
                        help='output folder (default: %(default)s)')
    parser.add_argument('--fail-on', choices=sorted(FAIL_LEVELS), default='CRITICAL',
                        help='alarm level that makes the exit code 1 (default: %(default)s)')
    parser.add_argument('--write-bag', action='store_true',
                        help="also write a copy of each bag with the node's output topics")
    parser.add_argument('--no-plot', action='store_true', help='skip plot.png')
    parser.add_argument('--no-timeseries', action='store_true',
                        help='skip timeseries.csv/.parquet and plot.png (summaries and exit '
                        'code only)')
    parser.add_argument('--no-csv', action='store_true',
                        help='the time series in the Parquet dataset only '
                        '(OUTPUT/fleet/timeseries/..., the same columns and numbers): no '
                        'timeseries.csv, which costs more than the Parquet to write')
    parser.add_argument('--min-coverage', type=float, default=0.95, metavar='SHARE',
                        help='least share (0-1) of the joint states, and of the time they span, '
                        'with a margin; below it the bag is an error, exit code 2 (default: '
                        '%(default)s)')
    parser.add_argument('--jobs', type=int, default=os.cpu_count() or 1,
                        help='bags scored in parallel processes, or local Dask workers '
                        '(default: one per core, %(default)s here)')
    parser.add_argument('--engine', choices=('processes', 'dask'), default='processes',
                        help="'processes': a process pool here; 'dask': one Dask task per "
                        'bag, on a LocalCluster of --jobs workers or on --scheduler '
                        '(default: %(default)s)')
    parser.add_argument('--scheduler', default=None, metavar='tcp://HOST:PORT',
                        help='a running Dask scheduler (implies --engine dask); its workers '
                        'need tosm_monitor installed and the bags and --output at the same '
                        'paths')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    return parser


def _bundled_arms() -> List[str]:
    """Return the arm names of every bundled robot (payload parameters before detection)."""
    arms: set = set()
    for robot in bundled_robots():
        arms.update(arm.name for arm in load_robot_config(robot_config_path(robot)).arms
                    if arm.end_effector is not None)
    return sorted(arms)


def _config_from_args(args: argparse.Namespace) -> ReplayConfig:
    """
    Build the replay's configuration; every parameter is validated as the node would.

    Raises
    ------
    ParameterValueError
        An unknown parameter, a wrong type or a value out of range (``-p`` or the file).
    ConfigError
        A robot configuration that cannot be used.

    """
    generic = parameter_table(None, _bundled_arms())
    from_file: Dict[str, Any] = {}
    if args.params_file is not None:
        from_file = load_params_file(args.params_file)
    overrides = dict(parse_override(item, generic) for item in args.param)
    if args.paper_form:
        if overrides.get('platform_inertia') is True:
            raise ParameterValueError('platform_inertia', True,
                                      'contradicts --paper-form (which sets it false)')
        overrides['platform_inertia'] = False
    if args.smoother:
        if overrides.get('estimator', from_file.get('estimator', 'kalman')) != 'kalman':
            raise ParameterValueError('estimator', overrides.get('estimator', from_file.get(
                'estimator')), '--smoother needs the Kalman estimator')
        overrides['estimator'] = 'kalman'
    if args.joint_topics is not None:
        overrides['joint_state_topics'] = list(args.joint_topics)
    if args.odom_topic is not None:
        overrides['odom_topic'] = args.odom_topic
    robot = args.robot or overrides.get('robot_config') or from_file.get('robot_config') \
        or 'auto'
    table = generic if robot == 'auto' else parameter_table(
        load_robot_config(robot_config_path(str(robot))))
    validate_parameters(from_file, table, str(args.params_file))
    validate_parameters(overrides, table, '-p')
    parameters = dict(from_file)
    parameters.update(overrides)
    validate_parameters(parameters, table)         # file and -p together (warn > critical)
    return ReplayConfig(robot=str(robot), parameters=parameters, output=args.output,
                        fail_on=args.fail_on, write_bag=args.write_bag,
                        plot=not (args.no_plot or args.no_timeseries),
                        timeseries=not args.no_timeseries, csv=not args.no_csv,
                        progress=not args.quiet and sys.stderr.isatty(),
                        params_file=None if args.params_file is None
                        else str(args.params_file), smoother=args.smoother,
                        limits=args.limits, min_coverage=args.min_coverage)


def main(argv: Optional[List[str]] = None) -> int:
    """Score the bags; print the summary; return the exit code."""
    args = build_parser().parse_args(argv)
    if not 0.0 <= args.min_coverage <= 1.0:
        print(f'tosm_replay: configuration error: --min-coverage {args.min_coverage:g} is not '
              'a share between 0 and 1', file=sys.stderr)
        return EXIT_ERROR
    if args.no_csv and not args.no_timeseries and not fleet.available():
        print('tosm_replay: configuration error: --no-csv keeps the time series only in '
              'Parquet, which needs pyarrow (not installed)', file=sys.stderr)
        return EXIT_ERROR
    try:
        config = _config_from_args(args)
        if config.robot != 'auto':
            _, _, settings = _configured(config)    # fail fast on a broken config
        else:
            settings = monitor_settings(config.parameters, '', 0.3, 0.1)
        AlarmMonitor(settings.warn, settings.critical, settings.hysteresis, settings.min_dwell)
    except (ConfigError, ValueError) as error:   # ParameterValueError is a ValueError
        print(f'tosm_replay: configuration error: {error}', file=sys.stderr)
        return EXIT_ERROR
    unmatched = [item for item in args.bags if glob.has_magic(item) and not glob.glob(item)]
    if unmatched:          # a pattern is not a bag: say so, and write nothing
        print(f'tosm_replay: error: no file matches {unmatched}', file=sys.stderr)
        return EXIT_ERROR
    bags = find_bags(args.bags)
    jobs = list(zip(bags, [config] * len(bags), output_names(bags)))
    if (args.engine == 'dask' or args.scheduler) and jobs:
        config.progress = False
        reports = fleet.score_with_dask(_score_safely, jobs, args.scheduler, max(args.jobs, 1))
    elif args.jobs > 1 and len(jobs) > 1:
        config.progress = False
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            reports = list(pool.map(_score_safely, jobs))
    else:
        reports = [_score_safely(job) for job in jobs]
    if not reports:
        print(f'tosm_replay: error: no bags found in {args.bags}', file=sys.stderr)
        return EXIT_ERROR
    _write_index(reports, config.output)
    print(_terminal_summary(reports, config))
    code = exit_code(reports, args.fail_on)
    meaning = {EXIT_OK: 'all bags within thresholds',
               EXIT_FAIL_LEVEL: f'a bag reached {args.fail_on}',
               EXIT_ERROR: 'input errors (see above)'}
    print(f'exit code {code}: {meaning[code]}')
    return code


if __name__ == '__main__':
    sys.exit(main())
