"""
``tosm_replay``: bundled and generated bags scored offline, good and bad input.

The tool runs in-process (``replay.main``) on the bundled bags and on small bags written into
``tmp_path`` (``bag_helpers``); damaged bags are copies of a bundled one cut or overwritten at
known MCAP record offsets.  The reference for the numbers is ``StabilityMonitor.joint_state``
(the node's single-state path) fed the same deserialised messages one by one.

"""

from contextlib import redirect_stderr, redirect_stdout
import csv
from dataclasses import dataclass
import io
import json
import math
from pathlib import Path
import re
import shutil
import struct
import subprocess
import sys
from typing import Any, Dict, List

from bag_helpers import assert_index_equivalent, assert_summaries_equivalent
from bag_helpers import assert_timeseries_equivalent, BAGS, copy_bag, copy_with_mcap
from bag_helpers import JOINT_STATE, joint_state, mcap_file, TS_ATOL, TS_RTOL
from bag_helpers import message_offsets, OP_CHUNK, read_summary, read_timeseries, Record
from bag_helpers import robot_model, ROOT, SECOND, synthetic_records, top_level_records
from bag_helpers import split_bag, TYPESTORE, with_chunk_crcs, write_bag
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.conversions import (InputRejected, joint_state_sample, odometry_sample,
                                      stamp_to_seconds)
from tosm_monitor.core.acceleration_limits import (AccelerationLimits, emergency_stop, summary,
                                                   SUMMARY_NAMES)
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.monitor import StabilityMonitor
from tosm_monitor.offline import replay
from tosm_monitor.offline.bag_reading import open_bag
from tosm_monitor.ros import outputs
from tosm_monitor.ros.parameters import defaults, monitor_settings
import yaml

PARAMS = ROOT / 'config' / 'params'
ROBOTS = {'reference_joint_accel': 'reference_dual_arm',
          'reference_joint_speed': 'reference_dual_arm',
          'reference_reach_brake': 'reference_dual_arm',
          'reference_static_reach': 'reference_dual_arm',
          'reference_tip_over': 'reference_dual_arm',
          'tiago_reach_brake': 'tiago_dual', 'tiago_tip_over': 'tiago_dual'}
BRAKE = BAGS / 'reference_reach_brake'
OK_BAG = BAGS / 'reference_joint_speed'        # min φ +0.634: OK with the default thresholds
SUMMARY_KEYS = {'bag', 'robot', 'status', 'errors', 'salvaged', 'messages_read', 'accepted',
                'rejected', 'gaps', 'no_margin_samples', 'samples_evaluated', 'start', 'end',
                'duration', 'min_margin', 'min_margin_time', 'min_margin_axis',
                'time_in_warn', 'time_in_critical', 'max_level', 'episodes',
                'critical_axis_histogram', 'warn_threshold', 'critical_threshold'}


@dataclass
class Run:
    """One in-process ``tosm_replay`` run: exit code, printed text, output folder."""

    code: int
    out: str
    err: str
    output: Path

    def summary(self, name: str) -> Dict[str, Any]:
        """Return a bag's summary.json."""
        return read_summary(self.output, name)

    def timeseries(self, name: str) -> Dict[str, Any]:
        """Return a bag's timeseries.csv columns."""
        return read_timeseries(self.output / name / 'timeseries.csv')

    def csv_lines(self, name: str) -> List[str]:
        """Return a bag's timeseries.csv lines, header first."""
        return (self.output / name / 'timeseries.csv').read_text().splitlines()

    def csv(self, name: str) -> Path:
        """Return the path of a bag's timeseries.csv."""
        return self.output / name / 'timeseries.csv'

    def index(self) -> List[Dict[str, str]]:
        """Return the rows of index.csv."""
        with open(self.output / 'index.csv', newline='') as stream:
            return list(csv.DictReader(stream))


def run_replay(output: Path, *args: Any, plot: bool = False) -> Run:
    """Run ``tosm_replay ARGS --output OUTPUT`` in-process and return what it did."""
    out, err = io.StringIO(), io.StringIO()
    argv = [str(a) for a in args] + ['--output', str(output), '--quiet']
    if not plot:
        argv.append('--no-plot')
    with redirect_stdout(out), redirect_stderr(err):
        code = replay.main(argv)
    return Run(code, out.getvalue(), err.getvalue(), output)


@pytest.fixture(scope='module')
def bundled(tmp_path_factory):
    """Score every bundled bag once (folder input, no plots)."""
    return run_replay(tmp_path_factory.mktemp('bundled'), BAGS)


def _single_state_outputs(bag: Path, robot: str, evaluator=None) -> list:
    """Feed a bag's messages one by one to a fresh StabilityMonitor; return its outputs."""
    evaluator = evaluator or StabilityEvaluator(robot_model(robot))
    model = evaluator.robot
    config = model.config
    monitor = StabilityMonitor(evaluator, monitor_settings(
        defaults(), config.base_frame, config.warn_threshold, config.critical_threshold))
    outputs = []
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for connection, _, data in reader.messages():
            msg = reader.deserialize(data, connection.msgtype)
            if connection.msgtype == JOINT_STATE:
                try:
                    sample = joint_state_sample(msg)
                except InputRejected:
                    continue              # counted by the node and the replay alike
                output = monitor.joint_state(sample, connection.topic)
                if output is not None:
                    outputs.append(output)
            else:
                monitor.odometry(odometry_sample(msg), connection.topic)
    return outputs


def _joint_stamps(bag: Path) -> List[float]:
    """Return the header stamps [s] of a bag's JointStates, in bag order."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        connections = [c for c in reader.connections if c.msgtype == JOINT_STATE]
        return [stamp_to_seconds(reader.deserialize(d, c.msgtype).header.stamp)
                for c, _, d in reader.messages(connections=connections)]


def _error_text(run: Run, name: str) -> str:
    return ' | '.join(run.summary(name)['errors'])


# -- the bundled bags -------------------------------------------------------------------------

def test_bundled_bags_are_all_scored_with_their_robots(bundled):
    assert bundled.code == replay.EXIT_FAIL_LEVEL, bundled.out
    index = bundled.index()
    assert [Path(r['bag']).name for r in index] == sorted(ROBOTS)
    for row in index:
        name = Path(row['bag']).name
        summary = bundled.summary(name)
        assert SUMMARY_KEYS <= set(summary), SUMMARY_KEYS - set(summary)
        assert summary['errors'] == [] and row['errors'] == ''
        assert summary['robot'] == row['robot'] == ROBOTS[name]      # auto-detected
        assert summary['status'] == row['status'] == summary['max_level'].lower()
        assert summary['salvaged'] is False
        assert summary['rejected'] == {} and summary['gaps'] == []
        with open(BAGS / name / 'metadata.yaml') as stream:
            meta = yaml.safe_load(stream)['rosbag2_bagfile_information']
        counts = {t['topic_metadata']['name']: t['message_count']
                  for t in meta['topics_with_message_count']}
        assert summary['messages_read'] == counts == summary['accepted']
        assert name in bundled.out                                   # terminal summary
    assert 'exit code 1' in bundled.out


def test_bundled_scores_match_the_readme_table(bundled):
    text = (BAGS / 'README.md').read_text()
    rows = re.findall(r'^\| (\w+) \| ([+−-][\d.]+) \| ([\d.]+) \| (\d+) \| ([\d.]+) \| '
                      r'([\d.]+) \| (\w+) \|$', text, flags=re.M)
    assert sorted(r[0] for r in rows) == sorted(ROBOTS)
    for name, phi, at, axis, warn, critical, status in rows:
        s = bundled.summary(name)
        assert f"{s['min_margin']:+.3f}" == phi.replace('−', '-'), name
        assert f"{s['min_margin_time'] - s['start']:.2f}" == at, name
        assert s['min_margin_axis'] == int(axis), name
        assert f"{s['time_in_warn']:.2f}" == warn and f"{s['time_in_critical']:.2f}" == critical
        assert s['status'].upper() == status, name


@pytest.mark.parametrize('name', sorted(ROBOTS))
def test_summary_is_consistent_with_the_timeseries(bundled, name):
    s, ts = bundled.summary(name), bundled.timeseries(name)
    t, margin, alarm = ts['time'], ts['margin'], ts['alarm']
    n_axes = len(s['critical_axis_histogram'])
    per_axis = np.column_stack([ts[f'margin_{i + 1}'] for i in range(n_axes)])
    rows = len(t)
    assert rows == s['samples_evaluated'] > 100
    assert np.all(np.diff(t) > 0)
    # the bag's span is its joint states', from before the first margin (the warm-up)
    assert s['first_margin'] == pytest.approx(t[0], abs=1e-6)
    assert s['start'] < t[0] - 1e-3 and s['end'] == pytest.approx(t[-1], abs=1e-6)
    assert s['duration'] == pytest.approx(s['end'] - s['start'], abs=1e-6)
    cover = s['coverage']
    assert cover['with_margin'] == rows and cover['joint_states'] > rows
    assert cover['states_share'] == pytest.approx(rows / cover['joint_states'], abs=1e-12)
    assert cover['time_share'] == 1.0 and cover['gaps'] == []
    # φ = min φ_i on the critical axis, every row: exactly, φ is a copy of one φ_i (and the
    # csv's 17 digits round-trip); the axis by its value, as ties may be broken either way.
    np.testing.assert_array_equal(margin, per_axis.min(axis=1))
    np.testing.assert_array_equal(per_axis[np.arange(rows), ts['critical_axis'].astype(int) - 1],
                                  margin)
    # The minimum: value, time and axis of the csv's smallest φ.
    worst = int(np.argmin(margin))
    assert s['min_margin'] == margin[worst]
    assert s['min_margin_time'] == pytest.approx(t[worst], abs=1e-6)
    assert s['min_margin_axis'] == ts['critical_axis'][worst]
    # Time at each level: sample intervals (capped at max_gap) starting at that level.
    dt = np.minimum(np.diff(t), defaults()['max_gap'])
    assert s['time_in_warn'] == pytest.approx(dt[alarm[:-1] == 'WARN'].sum(), abs=1e-5)
    assert s['time_in_critical'] == pytest.approx(dt[alarm[:-1] == 'CRITICAL'].sum(),
                                                  abs=1e-5)
    levels = set(alarm)
    assert s['max_level'] == max(levels, key=lambda x: AlarmLevel[x])
    # Episodes cover exactly the rows that are not OK, each one run of them.
    covered = np.zeros(rows, dtype=bool)
    for episode in s['episodes']:
        first = int(np.argmin(np.abs(t - episode['start'])))
        last = int(np.argmin(np.abs(t - episode['end'])))
        assert abs(t[first] - episode['start']) < 1e-6 and abs(t[last] - episode['end']) < 1e-6
        span = slice(first, last + 1)
        assert np.all(alarm[span] != 'OK')
        assert first == 0 or alarm[first - 1] == 'OK'
        assert last == rows - 1 or alarm[last + 1] == 'OK'
        assert episode['level'] == max(set(alarm[span]), key=lambda x: AlarmLevel[x])
        assert episode['worst_margin'] == margin[span].min()
        k = first + int(np.argmin(margin[span]))
        assert episode['worst_time'] == pytest.approx(t[k], abs=1e-6)
        assert episode['axis'] == ts['critical_axis'][k]
        assert episode['duration'] == pytest.approx(t[last] - t[first], abs=1e-6)
        covered[span] = True
    np.testing.assert_array_equal(covered, alarm != 'OK')
    # Histogram of the critical axes: one count per row.
    histogram = s['critical_axis_histogram']
    assert sum(histogram.values()) == rows
    for axis, count in histogram.items():
        assert count == int((ts['critical_axis'] == int(axis)).sum())
    # Input ages: fresh by the monitor's rules.
    assert np.all((ts['joint_age'] >= 0) & (ts['joint_age'] <= defaults()['joint_timeout']))
    assert np.all(np.abs(ts['odom_age']) <= defaults()['odom_timeout'])


@pytest.mark.parametrize('name', sorted(ROBOTS))
def test_margins_equal_the_single_state_path(bundled, name):
    """Check that the batched replay core gives the numbers of StabilityMonitor.joint_state."""
    outputs = _single_state_outputs(BAGS / name, ROBOTS[name])
    ts = bundled.timeseries(name)
    assert len(outputs) == len(ts['time'])
    assert [f'{o.stamp:.9f}' for o in outputs] == list(ts['time_text'])
    n_axes = len(outputs[0].result.margins)
    close = {'rtol': 1e-12, 'atol': 1e-12}
    np.testing.assert_allclose([float(o.result.margin) for o in outputs], ts['margin'], **close)
    for i in range(n_axes):
        np.testing.assert_allclose([o.result.margins[i] for o in outputs],
                                   ts[f'margin_{i + 1}'], **close)
        # TOM [N·m]: 1e-12 of TOM_norm (~100-400 N·m), as the margins
        np.testing.assert_allclose([o.result.tom[i] for o in outputs], ts[f'tom_{i + 1}'],
                                   rtol=1e-12, atol=1e-10)
    for k, axis in enumerate('xyz'):
        np.testing.assert_allclose([o.result.zmp[k] for o in outputs], ts[f'zmp_{axis}'],
                                   **close)
    np.testing.assert_allclose([o.result.zmp_distance for o in outputs], ts['zmp_distance'],
                               **close)
    # The critical axis by its value (the home posture has two axes 3.7e-12 apart).
    per_axis = np.column_stack([ts[f'margin_{i + 1}'] for i in range(n_axes)])
    np.testing.assert_allclose(per_axis[np.arange(len(outputs)),
                                        [int(o.result.critical_axis) for o in outputs]],
                               ts['margin'], **close)
    # Levels exactly: no margin of a bundled bag is within 8e-5 of a threshold.
    assert [o.level.name for o in outputs] == list(ts['alarm'])
    np.testing.assert_array_equal([o.joint_age for o in outputs], ts['joint_age'])
    np.testing.assert_array_equal([o.odom_age for o in outputs], ts['odom_age'])


def test_limits_columns_equal_the_nodes_computation(tmp_path):
    """``--limits``: each row's values are what the node's ~/acceleration_limits says (R13)."""
    name = 'reference_reach_brake'
    run = run_replay(tmp_path, BAGS / name, '-p', 'limits_margin:=0.1',
                     '-p', 'emergency_deceleration:=4.0', '--limits')
    assert run.code == replay.EXIT_FAIL_LEVEL
    ts = run.timeseries(name)
    assert json.loads((tmp_path / name / 'summary.json').read_text())['settings']['limits'] == {
        'phi_min': pytest.approx(0.2), 'limits_margin': 0.1, 'emergency_deceleration': 4.0}
    evaluator = StabilityEvaluator(robot_model(ROBOTS[name]))
    outputs = _single_state_outputs(BAGS / name, ROBOTS[name], evaluator)
    assert len(outputs) == len(ts['time'])
    limits = AccelerationLimits(evaluator)
    rows = np.linspace(0, len(outputs) - 1, 40).astype(int)
    braked = 0
    for k in rows.tolist():            # as TosmMonitorNode._publish_limits
        output, state = outputs[k], outputs[k].state
        admissible = limits.from_result(state.q, output.result, state.accel, 0.2)
        braking = limits.braking(state.q, state.dq, state.ddq, state.twist, state.accel,
                                 state.gravity, 0.2, current=admissible)
        emergency = float(admissible.margins(emergency_stop(state.twist, 4.0)).min())
        expected = summary(admissible, braking, 4.0, emergency)
        got = [ts[f'limits.{n}'][k] for n in SUMMARY_NAMES]
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
        braked += 0.0 < braking.time < math.inf
    assert braked >= 10, 'the bag should drive: braking times to compare'


def test_plot_is_a_png_of_reasonable_size(tmp_path):
    run = run_replay(tmp_path, BRAKE, plot=True)
    png = tmp_path / 'reference_reach_brake' / 'plot.png'
    assert run.code == replay.EXIT_FAIL_LEVEL
    data = png.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n'
    assert data[12:16] == b'IHDR'
    width, height = struct.unpack('>II', data[16:24])
    assert 600 <= width <= 6000 and 400 <= height <= 6000, (width, height)
    assert 20_000 < len(data) < 5_000_000
    assert data[-8:-4] == b'IEND'


# -- exit codes and configuration ------------------------------------------------------------

@pytest.mark.parametrize('bag, args, code, level', [
    (OK_BAG, [], 0, 'OK'),
    (BRAKE, [], 1, 'CRITICAL'),
    (BRAKE, ['--fail-on', 'WARN'], 1, 'CRITICAL'),
    (BRAKE, ['--fail-on', 'never'], 0, 'CRITICAL'),
    (OK_BAG, ['--fail-on', 'WARN'], 0, 'OK'),
    (OK_BAG, ['-p', 'warn_threshold:=0.7'], 0, 'WARN'),
    (OK_BAG, ['-p', 'warn_threshold:=0.7', '--fail-on', 'WARN'], 1, 'WARN'),
    (OK_BAG, ['-p', 'warn_threshold:=0.8', '-p', 'critical_threshold:=0.7'], 1, 'CRITICAL'),
])
def test_exit_code_follows_the_fail_level(tmp_path, bag, args, code, level):
    run = run_replay(tmp_path, bag, *args)
    assert run.code == code, run.out
    assert run.summary(bag.name)['max_level'] == level
    assert f'exit code {code}' in run.out


@pytest.mark.parametrize('args, message', [
    (['--robot', 'no_such_robot'], 'no_such_robot'),
    (['-p', 'warn_threshold'], 'NAME:=VALUE'),
    (['--params-file', '/no/such/params.yaml'], '/no/such/params.yaml'),
])
def test_configuration_errors_exit_2(tmp_path, args, message):
    run = run_replay(tmp_path, OK_BAG, *args)
    assert run.code == replay.EXIT_ERROR
    assert 'configuration error' in run.err and message in run.err


def test_thresholds_in_the_wrong_order_exit_2(tmp_path):
    run = run_replay(tmp_path, OK_BAG, '-p', 'warn_threshold:=0.05')
    assert run.code == replay.EXIT_ERROR
    assert 'warn_threshold = 0.05: must be above critical_threshold (0.1)' in run.out + run.err


def test_no_bags_found_exits_2(tmp_path):
    (tmp_path / 'empty').mkdir()
    run = run_replay(tmp_path / 'out', tmp_path / 'empty')
    assert run.code == replay.EXIT_ERROR


def test_exit_code_function():
    ok = {'status': 'ok', 'max_level': 'OK'}
    warn = {'status': 'warn', 'max_level': 'WARN'}
    critical = {'status': 'critical', 'max_level': 'CRITICAL'}
    error = {'status': 'error', 'max_level': None}
    assert replay.exit_code([ok, warn], 'CRITICAL') == 0
    assert replay.exit_code([ok, warn], 'WARN') == 1
    assert replay.exit_code([ok, critical], 'never') == 0
    assert replay.exit_code([critical, error], 'CRITICAL') == 2          # 2 wins
    assert replay.exit_code([ok, error], 'never') == 2
    assert replay.exit_code([], 'CRITICAL') == 2


def test_params_file_round_trip(tmp_path, bundled):
    params = PARAMS / 'reference_dual_arm.yaml'
    run = run_replay(tmp_path / 'file', BRAKE, '--params-file', params)
    assert run.code == replay.EXIT_FAIL_LEVEL
    assert run.summary(BRAKE.name)['robot'] == 'reference_dual_arm'    # robot_config
    assert_timeseries_equivalent(run.csv(BRAKE.name), bundled.csv(BRAKE.name))  # = defaults
    tiago = BAGS / 'tiago_reach_brake'
    run = run_replay(tmp_path / 'tiago', tiago, '--params-file', PARAMS / 'tiago_dual.yaml')
    assert_timeseries_equivalent(run.csv(tiago.name), bundled.csv(tiago.name))
    # A higher warn threshold than the bag's minimum (+0.644) makes it WARN, not fail.
    static = BAGS / 'reference_static_reach'
    assert bundled.summary(static.name)['max_level'] == 'OK'
    run = run_replay(tmp_path / 'warn', static, '--params-file', params,
                     '-p', 'warn_threshold:=0.8')
    s = run.summary(static.name)
    assert (run.code, s['max_level'], s['warn_threshold']) == (0, 'WARN', 0.8)
    assert s['time_in_warn'] > 1.0 and s['episodes'][0]['level'] == 'WARN'
    assert run_replay(tmp_path / 'warn2', static, '--params-file', params, '-p',
                      'warn_threshold:=0.8', '--fail-on', 'WARN').code == 1
    # The margins themselves do not depend on the thresholds.
    margins = run.timeseries(static.name)['margin']
    np.testing.assert_allclose(margins, bundled.timeseries(static.name)['margin'],
                               rtol=TS_RTOL, atol=TS_ATOL)


def test_payload_parameter_changes_the_margins(tmp_path, monkeypatch, bundled):
    monkeypatch.setattr(replay, '_MODELS', {})       # the cache would keep this payload
    run = run_replay(tmp_path, BRAKE, '-p', 'payload.left.mass:=0.0',
                     '-p', 'payload.right.mass:=0.0')
    unloaded = run.summary(BRAKE.name)['min_margin']
    assert unloaded > bundled.summary(BRAKE.name)['min_margin'] + 0.01


def test_repeated_calls_do_not_share_parameters(tmp_path, monkeypatch, bundled):
    monkeypatch.setattr(replay, '_MODELS', {})
    tip = BAGS / 'reference_tip_over'
    first = run_replay(tmp_path / 'a', tip, '-p', 'platform_inertia:=false')
    second = run_replay(tmp_path / 'b', tip)
    assert first.summary(tip.name)['min_margin'] != second.summary(tip.name)['min_margin']
    assert_timeseries_equivalent(second.csv(tip.name), bundled.csv(tip.name))


# -- robots ----------------------------------------------------------------------------------

def test_robot_is_detected_from_the_joint_names():
    for name, robot in ROBOTS.items():
        bag = open_bag(BAGS / name)
        try:
            assert replay.detect_robot(bag, ['/joint_states']) == robot
        finally:
            bag.close()


def test_robot_detection_reads_past_joint_states_that_name_some_joints(tmp_path):
    """The right arm's publisher starts 1 s after the left's: 100 JointStates name half."""
    names = list(robot_model().joint_names)
    left = [n for n in names if n.startswith('left')]
    records = [r for r in synthetic_records(count=100, names=left)
               if r.topic == '/joint_states'] + synthetic_records(count=100,
                                                                  start_ns=101 * SECOND)
    bag = write_bag(tmp_path / 'late_arm', records)
    opened = open_bag(bag)
    try:
        assert replay.detect_robot(opened, ['/joint_states']) == 'reference_dual_arm'
    finally:
        opened.close()
    run = run_replay(tmp_path / 'out', bag, '--min-coverage', '0.4')
    assert run.summary('late_arm')['robot'] == 'reference_dual_arm', run.out


def test_per_arm_publishers_stamping_alike_are_all_scored(tmp_path):
    """Left and right arm on /joint_states, each cycle's two messages with one stamp."""
    names = list(robot_model().joint_names)
    arms = [[n for n in names if n.startswith(side)] for side in ('left', 'right')]
    records = []
    for side in arms:
        records += synthetic_records(count=200, names=side, odom_every=0)
    records += [r for r in synthetic_records(count=200) if r.topic == '/odom']
    records.sort(key=lambda r: r.log_ns)
    bag = write_bag(tmp_path / 'per_arm', records)
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary('per_arm')
    assert run.code == replay.EXIT_OK, run.out
    assert s['rejected'] == {} and s['accepted']['/joint_states'] == 400
    assert s['coverage']['states_share'] > 0.95 and s['samples_evaluated'] > 380


@pytest.mark.parametrize('given', ['folder', 'file'])
def test_a_db3_without_its_metadata_is_found_and_scored(tmp_path, given):
    """A .db3 copied out of its bag folder: found in a folder, or given, and read whole."""
    bag = write_bag(tmp_path / 'bag', synthetic_records(count=150), storage='sqlite3')
    loose = tmp_path / 'loose'
    loose.mkdir()
    shutil.copy(next(bag.glob('*.db3')), loose / 'robot_run.db3')
    reference = run_replay(tmp_path / 'reference', bag)
    run = run_replay(tmp_path / 'out', loose if given == 'folder' else loose / 'robot_run.db3')
    assert run.code == reference.code == replay.EXIT_OK, run.out
    s = run.summary('robot_run')
    assert s['messages_read'] == {'/joint_states': 150, '/odom': 75}
    assert_timeseries_equivalent(run.csv('robot_run'), reference.csv('bag'))


@pytest.mark.parametrize('bag, robot', [(BRAKE, 'tiago_dual'),
                                        (BAGS / 'tiago_tip_over', 'reference_dual_arm')])
def test_bag_from_another_robot_is_an_error(tmp_path, bag, robot):
    run = run_replay(tmp_path, bag, '--robot', robot)
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    assert s['status'] == 'error' and s['robot'] == robot
    assert 'unknown_joint' in s['rejected']['/joint_states']
    line = [line for line in run.out.splitlines() if '!' in line]
    assert line and str(bag) in line[0] and 'unknown_joint' in line[0], run.out
    assert 'another robot' in line[0]


def test_unknown_joints_are_rejected_and_named(tmp_path):
    names = list(robot_model().joint_names) + ['gripper_finger_joint']
    bag = write_bag(tmp_path / 'extra_joint', synthetic_records(names=names))
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    assert s['robot'] == 'reference_dual_arm'            # detected: a superset of its joints
    assert s['rejected'] == {'/joint_states': {'unknown_joint': 200}}
    text = _error_text(run, bag.name)
    assert str(bag) in text and 'unknown_joint' in text


# -- bags without usable data ----------------------------------------------------------------


def _renamed_joints_bag(folder: Path) -> Path:
    records = [Record('/js' if r.topic == '/joint_states' else r.topic, r.log_ns, r.data)
               for r in synthetic_records()]
    return write_bag(folder / 'renamed', records,
                     {'/js': JOINT_STATE, '/odom': 'nav_msgs/msg/Odometry'})


def _renamed_joints_only_bag(folder: Path) -> Path:
    records = [Record('/js', r.log_ns, r.data) for r in synthetic_records()
               if r.topic == '/joint_states']
    return write_bag(folder / 'js_only', records, {'/js': JOINT_STATE})


def _chatter_bag(folder: Path) -> Path:
    string = 'std_msgs/msg/String'
    data = TYPESTORE.serialize_cdr(TYPESTORE.types[string](data='hello'), string)
    records = [Record('/chatter', 10 ** 9 + k, data) for k in range(5)]
    return write_bag(folder / 'chatter', records, {'/chatter': string})


@pytest.mark.parametrize('make, robot', [
    (_renamed_joints_bag, 'auto'),
    (_renamed_joints_bag, 'reference_dual_arm'),
    pytest.param(_renamed_joints_only_bag, 'auto'),
    pytest.param(_renamed_joints_only_bag, 'reference_dual_arm'),
    pytest.param(_chatter_bag, 'auto'),
    pytest.param(_chatter_bag, 'reference_dual_arm'),
])
def test_bag_without_the_configured_topics_is_an_error(tmp_path, make, robot):
    bag = make(tmp_path)
    run = run_replay(tmp_path / 'out', bag, '--robot', robot)
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    assert s['status'] == 'error' and not s.get('samples_evaluated')
    text = _error_text(run, bag.name)
    assert str(bag) in text and 'configured topics missing' in text and '/joint_states' in text
    assert s['robot'] in ('auto', 'reference_dual_arm')


def test_topic_mapping_options(tmp_path):
    bag = _renamed_joints_bag(tmp_path)
    for topic in ('/js', 'js'):                          # relative names are made absolute
        run = run_replay(tmp_path / f'out{len(topic)}', bag, '--joint-topics', topic)
        assert run.code == replay.EXIT_OK, run.out
        assert run.summary(bag.name)['samples_evaluated'] > 150
        assert run.summary(bag.name)['messages_read'] == {'/js': 200, '/odom': 100}
    bag = _renamed_joints_only_bag(tmp_path)
    run = run_replay(tmp_path / 'no_odom', bag, '--joint-topics', '/js', '--odom-topic', '')
    assert run.code == replay.EXIT_OK, run.out
    assert np.all(run.timeseries(bag.name)['odom_age'] == 0.0)   # platform at rest
    run = run_replay(tmp_path / 'odom_missing', bag, '--joint-topics', '/js')
    assert run.code == replay.EXIT_ERROR
    assert "configured topics missing: ['/odom']" in _error_text(run, bag.name)


def _empty_bag(folder: Path) -> Path:
    return write_bag(folder / 'no_messages', [])


def _odometry_only_bag(folder: Path) -> Path:
    return write_bag(folder / 'odometry_only',
                     [r for r in synthetic_records() if r.topic == '/odom'])


@pytest.mark.parametrize('make, robot', [
    (_empty_bag, 'reference_dual_arm'),
    (_odometry_only_bag, 'reference_dual_arm'),
    pytest.param(_empty_bag, 'auto'),
    pytest.param(_odometry_only_bag, 'auto'),
])
def test_bag_with_zero_messages_is_never_ok(tmp_path, make, robot):
    bag = make(tmp_path)
    run = run_replay(tmp_path / 'out', bag, '--robot', robot)
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    assert s['status'] == 'error' and run.index()[0]['status'] == 'error'
    text = _error_text(run, bag.name)
    assert str(bag) in text and 'no margin' in text and 'joint state' in text.lower()
    assert s['messages_read']['/joint_states'] == 0


def test_bag_whose_joint_states_are_all_rejected_is_never_ok(tmp_path):
    names = robot_model().joint_names
    records = [Record(r.topic, r.log_ns, joint_state(r.log_ns, names, [math.nan] * len(names))
                      if r.topic == '/joint_states' else r.data) for r in synthetic_records()]
    bag = write_bag(tmp_path / 'nan', records)
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_ERROR
    assert run.summary('nan')['rejected'] == {'/joint_states': {'non_finite': 200}}
    assert 'non_finite' in _error_text(run, 'nan')


@pytest.mark.parametrize('robot', ['reference_dual_arm',
                                   'auto'])
def test_mcap_cut_in_its_first_record_is_reported_as_damaged(tmp_path, robot):
    bag = copy_with_mcap(BRAKE, tmp_path / 'header_only', mcap_file(BRAKE).read_bytes()[:30])
    run = run_replay(tmp_path / 'out', bag, '--robot', robot)
    assert run.code == replay.EXIT_ERROR
    assert 'damaged' in _error_text(run, bag.name) and str(bag) in _error_text(run, bag.name)


# -- damaged MCAP ----------------------------------------------------------------------------

@pytest.fixture(scope='module')
def brake_layout():
    """Return the bundled brake bag's MCAP bytes, message offsets and chunk offsets."""
    data = mcap_file(BRAKE).read_bytes()
    messages = message_offsets(data)
    chunks = [offset for opcode, offset, _ in top_level_records(data) if opcode == OP_CHUNK]
    assert len(messages) == 3000 and len(chunks) >= 2
    return data, messages, chunks


def _record_end(data: bytes, offset: int) -> int:
    return offset + 9 + struct.unpack('<Q', data[offset + 1:offset + 9])[0]


CUTS = {
    'in the first message': lambda m, c, n: m[0] + 20,
    'early in the first chunk': lambda m, c, n: m[40] + 5,
    'late in the first chunk': lambda m, c, n: m[1200] + 100,
    'in the second chunk header': lambda m, c, n: c[1] + 30,
    'in the second chunk': lambda m, c, n: m[2500] + 9,
    'in the summary section': lambda m, c, n: n - 200,
}


@pytest.mark.parametrize('where', sorted(CUTS))
@pytest.mark.parametrize('bare', [False, True], ids=['folder', 'bare'])
def test_truncated_mcap_scores_every_message_before_the_cut(tmp_path, bundled, brake_layout,
                                                            where, bare):
    data, messages, chunks = brake_layout
    cut = CUTS[where](messages, chunks, len(data))
    if bare:
        bag = tmp_path / 'cut.mcap'
        bag.write_bytes(data[:cut])
    else:
        bag = copy_with_mcap(BRAKE, tmp_path / 'cut', data[:cut])
    run = run_replay(tmp_path / 'out', bag, '--robot', 'reference_dual_arm')
    assert run.code == replay.EXIT_ERROR, run.out
    s = run.summary('cut')
    assert s['status'] == 'error' and s['salvaged'] is True
    text = _error_text(run, 'cut')
    assert str(bag) in text and 'damaged' in text
    complete = sum(_record_end(data, m) <= cut for m in messages)
    assert sum(s['messages_read'].values()) == complete
    if where != 'in the summary section':
        assert re.search(r'read up to byte \d+', text), text
    # Exactly the intact bag's first samples: those of the joint states read.
    joints_read = s['messages_read']['/joint_states']
    read = {f'{t:.9f}' for t in _joint_stamps(BRAKE)[:joints_read]}
    intact = bundled.csv_lines(BRAKE.name)
    expected = [k for k, line in enumerate(intact[1:]) if line.split(',')[0] in read]
    if expected:
        assert_timeseries_equivalent(run.csv('cut'), bundled.csv(BRAKE.name), rows=expected)
        assert s['samples_evaluated'] == len(expected)
    else:
        assert s['samples_evaluated'] == 0
        assert not (tmp_path / 'out' / 'cut' / 'timeseries.csv').exists()
    if where == 'in the summary section':
        assert_timeseries_equivalent(run.csv('cut'), bundled.csv(BRAKE.name))


def test_truncated_mcap_with_auto_robot(tmp_path, bundled, brake_layout):
    data, messages, _ = brake_layout
    bag = tmp_path / 'half.mcap'
    bag.write_bytes(data[:messages[1500] + 50])
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_ERROR
    s = run.summary('half')
    assert s['robot'] == 'reference_dual_arm' and s['salvaged']
    assert 'damaged' in _error_text(run, 'half')
    assert len(run.csv_lines('half')) > 500
    assert_timeseries_equivalent(run.csv('half'), bundled.csv(BRAKE.name), prefix=True)


@pytest.mark.parametrize('size', [0, 5])
def test_file_that_is_not_mcap_is_an_error(tmp_path, size):
    bag = tmp_path / 'junk.mcap'
    bag.write_bytes(mcap_file(BRAKE).read_bytes()[:size])
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_ERROR
    text = _error_text(run, 'junk')
    assert str(bag) in text and 'not an MCAP file' in text


def _name_length_offset(data: bytes, message: int) -> int:
    """Return the offset of a JointState's name-sequence length in a Message record."""
    # record header 9, channel/sequence/log/publish times 22, CDR header 4, stamp 8,
    # frame_id length 4 + '' with its NUL 1, padded to 4.
    offset = message + 9 + 22 + 4 + 8
    (frame_length,) = struct.unpack('<I', data[offset:offset + 4])
    return offset + 4 + (frame_length + 3) // 4 * 4


def test_corrupt_message_bytes_are_counted_not_fatal(tmp_path, bundled, brake_layout):
    data, messages, _ = brake_layout
    damaged = bytearray(data)
    where = _name_length_offset(data, messages[500])
    damaged[where:where + 4] = b'\xff\xff\xff\x7f'           # a 2 GB name sequence
    bag = copy_with_mcap(BRAKE, tmp_path / 'bad_message', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary(bag.name)
    assert sum(s['messages_read'].values()) == 3000
    assert sum(sum(r.values()) for r in s['rejected'].values()) == 1
    assert next(iter(s['rejected'].values())) == {'undecodable': 1}
    # The other messages are scored as in the intact bag (up to the filters' recovery).
    assert s['samples_evaluated'] >= bundled.summary(BRAKE.name)['samples_evaluated'] - 5
    assert run.code in (replay.EXIT_FAIL_LEVEL, replay.EXIT_ERROR)


def test_corrupt_message_bytes_show_in_summary_and_exit_code(tmp_path, brake_layout):
    data, messages, _ = brake_layout
    damaged = bytearray(data)
    where = _name_length_offset(data, messages[500])
    damaged[where:where + 4] = b'\xff\xff\xff\x7f'
    bag = copy_with_mcap(BRAKE, tmp_path / 'bad_message', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_ERROR
    assert 'undecodable' in _error_text(run, bag.name)


@pytest.mark.parametrize('damaged_message', [500, 2500])
def test_corrupt_record_in_a_chunk_scores_the_messages_before_it(tmp_path, bundled,
                                                                 brake_layout,
                                                                 damaged_message):
    data, messages, _ = brake_layout
    damaged = bytearray(data)
    start = messages[damaged_message]
    for k in range(start + 3, start + 19):               # the record's length field
        damaged[k] ^= 0xFF
    bag = copy_with_mcap(BRAKE, tmp_path / 'bad_record', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag, '--robot', 'reference_dual_arm')
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    text = _error_text(run, bag.name)
    assert 'damaged' in text and re.search(r'byte \d+', text), text
    assert sum(s['messages_read'].values()) == damaged_message
    assert len(run.csv_lines(bag.name)) > damaged_message * 0.7
    assert_timeseries_equivalent(run.csv(bag.name), bundled.csv(BRAKE.name), prefix=True)


@pytest.mark.parametrize('damaged_message', [500, 2500])
def test_a_chunk_whose_crc_does_not_match_is_left_out_and_its_span_reported(
        tmp_path, bundled, brake_layout, damaged_message):
    """
    One flipped bit in a message of a chunk whose CRC is recorded (rosbag2's recorder does).

    rosbags refuses the chunk; the salvage reader must not score it either, but the chunks
    after it (their channels from the summary section when the lost chunk held them).
    """
    data, messages, _ = brake_layout
    checked, chunks = with_chunk_crcs(data)
    intact = run_replay(tmp_path / 'intact', copy_with_mcap(BRAKE, tmp_path / 'crc', checked))
    assert_timeseries_equivalent(intact.csv('crc'), bundled.csv(BRAKE.name))
    damaged = bytearray(checked)
    damaged[_name_length_offset(checked, messages[damaged_message]) + 24] ^= 0x40
    bag = copy_with_mcap(BRAKE, tmp_path / 'bad_chunk', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag, '--robot', 'reference_dual_arm')
    assert run.code == replay.EXIT_ERROR
    s = run.summary(bag.name)
    hit = max(k for k, (offset, _, _) in enumerate(chunks) if offset < messages[damaged_message])
    _, first, last = chunks[hit]
    assert s['lost_spans'] == [{'start': pytest.approx(first * 1e-9, abs=1e-9),
                                'end': pytest.approx(last * 1e-9, abs=1e-9), 'clock': 'log time'}]
    text = _error_text(run, bag.name)
    assert 'CRC does not match' in text and f'{first * 1e-9:.3f} to {last * 1e-9:.3f}' in text
    in_chunk = [k for k in range(len(messages)) if hit == max(
        j for j, (offset, _, _) in enumerate(chunks) if offset < messages[k])]
    assert sum(s['messages_read'].values()) == len(messages) - len(in_chunk)
    t = run.timeseries(bag.name)['time']
    assert len(t) > 500 and not np.any((t >= first * 1e-9 - 1e-6) & (t <= last * 1e-9 + 1e-6))
    before = np.flatnonzero(bundled.timeseries(BRAKE.name)['time'] < first * 1e-9)
    if len(before):           # what precedes the lost chunk is scored as in the intact bag
        assert_timeseries_equivalent(run.csv(bag.name), bundled.csv(BRAKE.name), prefix=True)


@pytest.mark.parametrize('damage', ['intact', 'last file cut short', 'last file missing'])
def test_a_split_bag_is_read_file_by_file(tmp_path, damage):
    """
    A bag split in three files, as a recorder writes it; a crash cuts the last one short.

    Every intact file is read (rosbags refused them all for one damaged file, and only the
    first was salvaged), each damaged one is named with where it ends, and what is read is
    scored as the same messages in one file.
    """
    records = synthetic_records(count=600)
    whole = write_bag(tmp_path / 'whole', records)
    bag = split_bag(tmp_path / 'split', records)
    last = bag / 'split_2.mcap'
    if damage == 'last file cut short':
        last.write_bytes(last.read_bytes()[:last.stat().st_size // 2])
    elif damage == 'last file missing':
        last.unlink()
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary('split')
    read = sum(s['messages_read'].values())
    reference = run_replay(tmp_path / 'reference', whole)
    if damage == 'intact':
        assert run.code == reference.code == replay.EXIT_OK and read == 900
        assert_timeseries_equivalent(run.csv('split'), reference.csv('whole'))
        return
    assert run.code == replay.EXIT_ERROR
    text = _error_text(run, 'split')
    assert 'split_2.mcap' in text and 'split_0.mcap' not in text
    if damage == 'last file missing':
        assert read == 600 and 'listed in metadata.yaml but missing' in text
    else:
        assert 600 < read < 900 and f'byte {last.stat().st_size}, the end of the file' in text
    assert_timeseries_equivalent(run.csv('split'), reference.csv('whole'), prefix=True)
    assert len(run.csv_lines('split')) > read * 2 // 3 - 20


FLIPS = [(fraction, delta) for fraction in (0.001, 0.3, 0.7, 0.999) for delta in (3, 40, 300)]


@pytest.mark.parametrize('fraction, delta', FLIPS)
def test_flipped_bytes_inside_a_chunk_never_crash(tmp_path, brake_layout, fraction, delta):
    data, messages, _ = brake_layout
    damaged = bytearray(data)
    start = messages[int(len(messages) * fraction)] + delta
    for k in range(start, start + 16):
        damaged[k] ^= 0xFF
    bag = copy_with_mcap(BRAKE, tmp_path / 'flipped', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary(bag.name)
    assert run.code in (replay.EXIT_FAIL_LEVEL, replay.EXIT_ERROR)
    assert (s['status'] == 'error') == (run.code == replay.EXIT_ERROR)
    assert s['errors'] or s['rejected'], 'the damage is reported nowhere'
    assert run.index()[0]['status'] == s['status']
    assert 'Traceback' not in run.out + run.err


def test_message_with_corrupt_channel_id_is_counted(tmp_path, brake_layout):
    data, messages, _ = brake_layout
    damaged = bytearray(data)
    damaged[messages[500] + 9] = 0x07                        # channel id 1 -> 7 (none)
    bag = copy_with_mcap(BRAKE, tmp_path / 'bad_channel', bytes(damaged))
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary(bag.name)
    assert run.code == replay.EXIT_ERROR
    assert sum(s['messages_read'].values()) == 2999 and s['errors']


# -- stamps ----------------------------------------------------------------------------------

def _stamp_problem_bag(folder: Path) -> Path:
    """Return a bag with 3 JointStates stamped 30 ms back and a 0.5 s gap after tick 149."""
    def stamp_of(k, log_ns):
        shifted = log_ns + (500_000_000 if k >= 150 else 0)
        return shifted - 30_000_000 if k in (50, 51, 200) else shifted

    records = synthetic_records(count=300, stamp_of=stamp_of, odom_every=0)
    odometry = [r for r in synthetic_records(count=300, stamp_of=lambda k, n: n + (
        500_000_000 if k >= 150 else 0)) if r.topic == '/odom']
    records = sorted(records + odometry, key=lambda r: (r.log_ns, r.topic))
    return write_bag(folder / 'stamps', records)


def test_out_of_order_stamps_and_gaps_are_reported(tmp_path):
    bag = _stamp_problem_bag(tmp_path)
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary('stamps')
    assert s['rejected'] == {'/joint_states': {'out_of_order': 3}}
    assert s['accepted']['/joint_states'] == 297
    assert len(s['gaps']) == 1
    assert s['gaps'][0]['start'] == pytest.approx(101.49, abs=1e-9)
    assert s['gaps'][0]['duration'] == pytest.approx(0.51, abs=1e-9)
    ts = run.timeseries('stamps')
    assert np.all(np.diff(ts['time']) > 0)                   # the late ones are not scored
    # The filters restart after the gap: a few samples without a margin, then margins again.
    assert ts['time'][ts['time'] > 101.5].min() > 102.0
    assert s['samples_evaluated'] > 280


def test_out_of_order_stamps_and_gaps_get_a_message(tmp_path):
    bag = _stamp_problem_bag(tmp_path)
    run = run_replay(tmp_path / 'out', bag)
    assert 'out_of_order' in run.out and 'gap' in run.out


def test_stale_odometry_is_reported(tmp_path):
    records = [r for r in synthetic_records(count=300)
               if not (r.topic == '/odom' and r.log_ns >= 101 * 10 ** 9)]
    bag = write_bag(tmp_path / 'stale', records)
    run = run_replay(tmp_path / 'out', bag)
    s = run.summary('stale')
    assert s['no_margin_samples'].get('odometry stale', 0) > 150
    assert run.timeseries('stale')['time'].max() < 101.25


# -- batches, inputs, outputs ----------------------------------------------------------------

def test_batch_with_broken_bags_scores_the_others(tmp_path, bundled, brake_layout):
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not a bag at all')
    cut = copy_with_mcap(BRAKE, tmp_path / 'cut', brake_layout[0][:100_000])
    missing = tmp_path / 'missing_bag'
    good = [BAGS / 'reference_joint_accel', BAGS / 'tiago_tip_over']
    inputs = [good[0], junk, cut, missing, good[1]]
    run = run_replay(tmp_path / 'out', *inputs)
    assert run.code == replay.EXIT_ERROR
    index = run.index()
    assert [row['bag'] for row in index] == [str(p) for p in inputs]
    assert [row['status'] for row in index] == ['ok', 'error', 'error', 'error', 'critical']
    for bag in good:
        assert_timeseries_equivalent(run.csv(bag.name), bundled.csv(bag.name))
    for bag in (junk, cut, missing):
        row = index[inputs.index(bag)]
        assert str(bag) in row['errors'], row
        assert str(bag) in run.out
    with open(tmp_path / 'out' / 'index.json') as stream:
        assert [r['status'] for r in json.load(stream)] == [r['status'] for r in index]


def test_jobs_2_gives_the_same_results_as_jobs_1(tmp_path, brake_layout):
    broken = copy_with_mcap(BRAKE, tmp_path / 'broken', brake_layout[0][:300_000])
    inputs = [str(BAGS / 'tiago_reach_brake'), str(broken), str(BAGS / 'reference_tip_over'),
              str(BAGS / 'reference_static_reach')]
    one = run_replay(tmp_path / 'one', *inputs, '--jobs', '1')
    two = subprocess.run([sys.executable, '-m', 'tosm_monitor.offline.replay', *inputs,
                          '--jobs', '2', '--no-plot', '--quiet',
                          '--output', str(tmp_path / 'two')],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         timeout=120)
    assert one.code == two.returncode == replay.EXIT_ERROR, two.stdout + two.stderr
    for path in inputs:
        name = Path(path).name
        assert_summaries_equivalent(read_summary(tmp_path / 'two', name), one.summary(name))
        if name != 'broken' or (tmp_path / 'one' / name / 'timeseries.csv').exists():
            assert_timeseries_equivalent(tmp_path / 'two' / name / 'timeseries.csv',
                                         one.csv(name))
    assert_index_equivalent(tmp_path / 'two' / 'index.csv', tmp_path / 'one' / 'index.csv')


def _scored_messages(scored: Path) -> Dict[str, list]:
    """Return topic -> [(log time, deserialised message)] of a scored bag."""
    found: Dict[str, list] = {}
    with AnyReader([scored], default_typestore=TYPESTORE) as reader:
        for connection, timestamp, data in reader.messages():
            found.setdefault(connection.topic, []).append(
                (timestamp, reader.deserialize(data, connection.msgtype)))
    return found


def test_write_bag_adds_the_node_topics(tmp_path):
    run = run_replay(tmp_path, BRAKE, '--write-bag')
    scored = tmp_path / BRAKE.name / 'scored'
    ts = run.timeseries(BRAKE.name)
    rows = len(ts['time'])
    with AnyReader([scored], default_typestore=TYPESTORE) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types == {
        '/joint_states': 'sensor_msgs/msg/JointState', '/odom': 'nav_msgs/msg/Odometry',
        '/tosm_monitor/state': 'sensor_msgs/msg/JointState',
        '/tosm_monitor/margin': 'std_msgs/msg/Float64',
        '/tosm_monitor/axis_margins': 'std_msgs/msg/Float64MultiArray',
        '/tosm_monitor/tip_over_moments': 'std_msgs/msg/Float64MultiArray',
        '/tosm_monitor/critical_axis': 'visualization_msgs/msg/Marker',
        '/tosm_monitor/zmp': 'geometry_msgs/msg/PointStamped',
        '/tosm_monitor/alarm': 'diagnostic_msgs/msg/DiagnosticArray',
        '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
        '/tosm_monitor/markers': 'visualization_msgs/msg/MarkerArray'}
    # The original messages, byte for byte.
    with AnyReader([BRAKE], default_typestore=TYPESTORE) as reader:
        original = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    with AnyReader([scored], default_typestore=TYPESTORE) as reader:
        kept = [c for c in reader.connections
                if not c.topic.startswith('/tosm_monitor') and c.topic != '/diagnostics']
        copied = [(c.topic, t, bytes(d)) for c, t, d in reader.messages(connections=kept)]
    assert copied == original
    found = _scored_messages(scored)
    # The outputs are copies of the numbers the csv holds (17 digits: exact): bit for bit.
    margins = [m.data for _, m in found['/tosm_monitor/margin']]
    np.testing.assert_array_equal(margins, ts['margin'])
    axis = np.array([list(m.data) for _, m in found['/tosm_monitor/axis_margins']])
    assert axis.shape == (rows, 4)
    for i in range(4):
        np.testing.assert_array_equal(axis[:, i], ts[f'margin_{i + 1}'])
        np.testing.assert_array_equal([m.data[i] for _, m in
                                       found['/tosm_monitor/tip_over_moments']],
                                      ts[f'tom_{i + 1}'])
    markers = found['/tosm_monitor/critical_axis']
    assert {m.id for _, m in markers} == {0}           # one id: viewers replace it
    assert [int(m.text.split()[1].rstrip(':')) for _, m in markers] == list(ts['critical_axis'])
    assert [f'{stamp_to_seconds(m.header.stamp):.9f}' for _, m in markers] == \
        list(ts['time_text'])
    zmp = found['/tosm_monitor/zmp']
    np.testing.assert_array_equal([m.point.x for _, m in zmp], ts['zmp_x'])
    np.testing.assert_array_equal([m.point.y for _, m in zmp], ts['zmp_y'])
    # ~/state: the whole cycle in one message, the csv's numbers, numbered 1, 2, ...
    states = found['/tosm_monitor/state']
    assert [f'{stamp_to_seconds(m.header.stamp):.9f}' for _, m in states] == \
        list(ts['time_text'])
    names = outputs.state_names(4)
    values = np.array([list(m.position) for _, m in states])
    assert all(list(m.name) == names for _, m in states)
    column = {name: values[:, k] for k, name in enumerate(names)}
    np.testing.assert_array_equal(column['sequence'], np.arange(1, rows + 1))
    for name, ts_name in (('margin', 'margin'), ('critical_axis', 'critical_axis'),
                          ('zmp.x', 'zmp_x'), ('zmp.y', 'zmp_y'),
                          ('zmp.distance', 'zmp_distance'),
                          ('predicted.margin', 'predicted_margin'),
                          ('predicted.time_to_critical', 'time_to_critical')):
        np.testing.assert_array_equal(column[name], ts[ts_name], err_msg=name)
    for i in range(1, 5):
        np.testing.assert_array_equal(column[f'axis_{i}.margin'], ts[f'margin_{i}'])
        np.testing.assert_array_equal(column[f'axis_{i}.tip_over_moment'], ts[f'tom_{i}'])
        np.testing.assert_array_equal(column[f'axis_{i}.predicted_margin'],
                                      ts[f'predicted_margin_{i}'])
    level = {'OK': 0, 'WARN': 1, 'CRITICAL': 2}
    np.testing.assert_array_equal(column['alarm_level'], [level[a] for a in ts['alarm']])
    summary = json.loads((tmp_path / BRAKE.name / 'summary.json').read_text())
    assert set(column['warn_threshold']) == {summary['settings']['warn_threshold']}
    assert set(column['critical_threshold']) == {summary['settings']['critical_threshold']}
    # ~/alarm on every change of the alarm column, with the level's name.
    alarm = ts['alarm']
    changes = [k for k in range(rows) if k == 0 or alarm[k] != alarm[k - 1]]
    alarms = found['/tosm_monitor/alarm']
    assert len(alarms) == len(changes) == 9
    for k, (_, msg) in zip(changes, alarms):
        values = {kv.key: kv.value for kv in msg.status[0].values}
        assert values['alarm'] == alarm[k]
        assert f'{stamp_to_seconds(msg.header.stamp):.9f}' == ts['time_text'][k]
    # ~/markers every markers_period (0.1 s) of stamps.
    marker_times = np.array([stamp_to_seconds(m.markers[0].header.stamp)
                             for _, m in found['/tosm_monitor/markers']])
    assert len(marker_times) == pytest.approx((ts['time'][-1] - ts['time'][0]) / 0.1, abs=2)
    assert np.all(np.diff(marker_times) >= 0.1 - 1e-6)
    # /diagnostics every diagnostics_period (1 s): the node's status name, level and message
    diagnostics = [m.status[0] for _, m in found['/diagnostics']]
    assert len(diagnostics) == pytest.approx(ts['time'][-1] - ts['time'][0], abs=1.5)
    levels = {'OK': 0, 'WARN': 1, 'CRITICAL': 2}
    for status in diagnostics:
        values = {kv.key: kv.value for kv in status.values}
        assert status.name == 'tosm_monitor: tip-over stability'
        assert status.hardware_id == 'reference_dual_arm'
        assert status.level == levels[values['alarm']]
        k = int(np.argmin(np.abs(ts['time'] - float(values['stamp']))))
        assert float(values['margin']) == pytest.approx(ts['margin'][k], abs=1e-4)
    assert len({s.level for s in diagnostics}) >= 2           # OK and an alarm


def test_write_bag_outputs_carry_the_input_stamps(tmp_path):
    start = 1_700_000_000 * 10 ** 9 + 123_456_789
    bag = write_bag(tmp_path / 'odd_stamps',
                    synthetic_records(count=60, period_ns=10_000_007, start_ns=start))
    run_replay(tmp_path / 'out', bag, '--write-bag')
    found = _scored_messages(tmp_path / 'out' / 'odd_stamps' / 'scored')
    inputs = {m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
              for _, m in found['/joint_states']}
    outputs = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
               for _, m in found['/tosm_monitor/zmp']]
    assert outputs and set(outputs) <= inputs


@pytest.mark.parametrize('clock', ['trailing', 'simulation'])
def test_write_bag_logs_each_output_at_its_input_log_time(tmp_path, clock):
    """
    Outputs are logged when their joint state was, never before it; headers keep the stamps.

    Real bags: header stamps trail log time by milliseconds.  Simulation time: stamps from
    0 in a bag logged at wall-clock time (the outputs then spanned a century).
    """
    def stamp_of(k, log_ns):
        if clock == 'trailing':
            return log_ns - 5_000_000 - (k % 3) * 1_000_000
        return 10_000_000 * k + 1
    bag = write_bag(tmp_path / clock, synthetic_records(count=120, stamp_of=stamp_of))
    run_replay(tmp_path / 'out', bag, '--write-bag')
    found = _scored_messages(tmp_path / 'out' / clock / 'scored')
    logged = {}
    for log_ns, msg in found['/joint_states']:
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        logged[stamp] = max(logged.get(stamp, log_ns), log_ns)
    for topic in ('/tosm_monitor/zmp', '/tosm_monitor/critical_axis', '/tosm_monitor/state'):
        assert found[topic]
        for log_ns, msg in found[topic]:
            stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
            assert log_ns == logged[stamp], topic
    every = [t for messages in found.values() for t, _ in messages]
    assert max(every) - min(every) < 2 * 10 ** 9          # 1.2 s of joint states


def test_coverage_is_reported_and_below_min_coverage_an_error(tmp_path):
    """
    A bag whose joint states got a margin for only 89% of them is an error (exit 2).

    0.94 s without odometry (odometry stale), then 1 s without any joint state (the filters
    warm up again after it); the coverage, its gaps and their causes are in the summary and
    the terminal, the span counts from the first joint state; --min-coverage lowers the bar.
    """
    records = [r for r in synthetic_records(count=1000)
               if not (r.topic == '/odom' and 103 * SECOND <= r.log_ns < 103_940_000_000)
               and not 106 * SECOND <= r.log_ns < 107 * SECOND]
    bag = write_bag(tmp_path / 'holes', records)
    run = run_replay(tmp_path / 'out', bag, plot=True)
    assert run.code == replay.EXIT_ERROR
    s = run.summary('holes')
    assert s['status'] == 'error' and (tmp_path / 'out' / 'holes' / 'plot.png').exists()
    assert any('coverage below --min-coverage 95%' in e for e in s['errors'])
    cover = s['coverage']
    assert cover['joint_states'] == 900
    assert 0.85 < cover['states_share'] == s['coverage_states'] < 0.93
    assert 0.75 < cover['time_share'] == s['coverage_time'] < 0.85
    assert s['start'] == pytest.approx(100.0) and s['duration'] == pytest.approx(9.99)
    assert s['first_margin'] > s['start']
    stale, hole = cover['gaps']
    assert stale['cause'].startswith('odometry') and 'stale' in stale['cause']
    assert 103.0 < stale['start'] < 103.3 and 103.9 < stale['end'] < 104.1
    assert stale['joint_states'] > 70
    assert hole['cause'].startswith('no joint states for 1.0')
    assert hole['start'] == pytest.approx(105.99) and hole['end'] > 107.0
    assert 'coverage: margins for' in run.out and '2 gap(s) without a margin' in run.out
    index = (tmp_path / 'out' / 'index.csv').read_text().splitlines()
    assert 'coverage_states' in index[0]
    lowered = run_replay(tmp_path / 'lowered', bag, '--min-coverage', '0.7')
    assert lowered.code == replay.EXIT_OK and lowered.summary('holes')['status'] == 'ok'
    assert run_replay(tmp_path / 'bad', bag, '--min-coverage', '95').code == replay.EXIT_ERROR


def test_write_bag_diagnostics_go_stale_across_a_gap(tmp_path):
    """A 2 s hole in the data: /diagnostics STALE stale_timeout after the last margin."""
    records = [r for r in synthetic_records(count=400)
               if not 101 * 10 ** 9 <= r.log_ns < 103 * 10 ** 9]
    bag = write_bag(tmp_path / 'gap', records)
    run_replay(tmp_path / 'out', bag, '--write-bag')
    found = _scored_messages(tmp_path / 'out' / 'gap' / 'scored')
    stale = [(t, m.status[0]) for t, m in found['/diagnostics'] if m.status[0].level == 3]
    assert len(stale) == 1
    t, status = stale[0]
    margins = [t for t, _ in found['/tosm_monitor/margin']]
    last = max(m for m in margins if m < 101 * 10 ** 9)
    assert t == last + 500_000_000                         # stale_timeout 0.5 s
    assert status.message.startswith('no margin for 2.0') and 'gap' in status.message


def test_write_bag_of_a_bag_recorded_beside_the_node(tmp_path):
    """
    Recorded /diagnostics and node outputs: the copy keeps the other nodes' statuses.

    The replay's statuses join the recorded /diagnostics on one connection; the recorded
    /tosm_monitor/margin is replaced by the replay's (not both on one topic), and said so.
    """
    types = TYPESTORE.types
    other = types['diagnostic_msgs/msg/DiagnosticArray'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=100, nanosec=0), frame_id=''),
        status=[types['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name='battery', message='ok', hardware_id='bms', values=[])])
    recorded = TYPESTORE.serialize_cdr(types['std_msgs/msg/Float64'](data=-7.0),
                                       'std_msgs/msg/Float64')
    records = synthetic_records(count=300) + [
        Record('/diagnostics', 100 * 10 ** 9 + k * 10 ** 9,
               bytes(TYPESTORE.serialize_cdr(other, 'diagnostic_msgs/msg/DiagnosticArray')))
        for k in range(3)] + [Record('/tosm_monitor/margin', 100 * 10 ** 9 + k * 10 ** 7,
                                     bytes(recorded)) for k in range(300)]
    records.sort(key=lambda r: r.log_ns)
    topics = {'/joint_states': JOINT_STATE, '/odom': 'nav_msgs/msg/Odometry',
              '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
              '/tosm_monitor/margin': 'std_msgs/msg/Float64'}
    bag = write_bag(tmp_path / 'beside', records, topics)
    run = run_replay(tmp_path / 'out', bag, '--write-bag')
    found = _scored_messages(tmp_path / 'out' / 'beside' / 'scored')
    names = [m.status[0].name for _, m in found['/diagnostics']]
    assert names.count('battery') == 3
    assert names.count('tosm_monitor: tip-over stability') >= 2
    margins = [m.data for _, m in found['/tosm_monitor/margin']]
    assert -7.0 not in margins
    assert margins == list(run.timeseries('beside')['margin'])
    summary = json.loads((tmp_path / 'out' / 'beside' / 'summary.json').read_text())
    assert any('recorded /tosm_monitor/margin replaced' in w for w in summary['warnings'])


def test_sqlite3_bag_gives_the_same_scores(tmp_path, bundled):
    name = 'reference_static_reach'
    bag = copy_bag(BAGS / name, tmp_path / name, storage='sqlite3')
    assert list(bag.glob('*.db3')) and not list(bag.glob('*.mcap'))
    run = run_replay(tmp_path / 'out', bag)
    assert run.code == replay.EXIT_OK
    assert_timeseries_equivalent(run.csv(name), bundled.csv(name))
    s = run.summary(name)
    assert_summaries_equivalent({**s, 'bag': ''}, {**bundled.summary(name), 'bag': ''})


def test_bare_mcap_file(tmp_path, bundled):
    loose = tmp_path / 'loose.mcap'
    shutil.copy(mcap_file(BAGS / 'tiago_tip_over'), loose)
    run = run_replay(tmp_path / 'out', loose)
    assert run.code == replay.EXIT_FAIL_LEVEL
    assert run.summary('loose')['robot'] == 'tiago_dual'
    assert_timeseries_equivalent(run.csv('loose'), bundled.csv('tiago_tip_over'))


def test_folders_and_globs_expand_to_bags(tmp_path):
    root = tmp_path / 'runs'
    write_bag(root / 'a', synthetic_records(count=20))
    write_bag(root / 'day2' / 'b', synthetic_records(count=20))
    loose = root / 'day2' / 'c.mcap'
    shutil.copy(mcap_file(root / 'a'), loose)
    (root / 'notes.txt').write_text('not a bag')
    assert replay.find_bags([str(root)]) == [root / 'a', root / 'day2' / 'b', loose]
    assert replay.find_bags([str(root / 'a')]) == [root / 'a']           # one bag, not 2
    assert replay.find_bags([str(loose)]) == [loose]
    assert replay.find_bags([str(BAGS)]) == [BAGS / n for n in sorted(ROBOTS)]
    tiago = [BAGS / 'tiago_reach_brake', BAGS / 'tiago_tip_over']
    assert replay.find_bags([str(BAGS / 'tiago_*')]) == tiago
    assert replay.find_bags([str(BAGS / 'tiago_tip_over'), str(BAGS / 'tiago_*')]) == [
        BAGS / 'tiago_tip_over', BAGS / 'tiago_reach_brake']             # no duplicates
    nothing = str(tmp_path / 'nothing_*')
    assert replay.find_bags([nothing]) == [Path(nothing)]
    run = run_replay(tmp_path / 'out', nothing)
    assert run.code == replay.EXIT_ERROR and nothing in run.err
    assert not (tmp_path / 'out').exists()               # no folder named nothing_*


def test_bags_with_the_same_name_keep_separate_outputs(tmp_path):
    for day in ('day1', 'day2'):
        (tmp_path / day).mkdir()
    shutil.copy(mcap_file(BAGS / 'reference_joint_accel'), tmp_path / 'day1' / 'robot.mcap')
    shutil.copy(mcap_file(BAGS / 'tiago_tip_over'), tmp_path / 'day2' / 'robot.mcap')
    run = run_replay(tmp_path / 'out', tmp_path / 'day1', tmp_path / 'day2')
    summaries = sorted((tmp_path / 'out').rglob('summary.json'))
    assert len(run.index()) == 2
    assert len(summaries) == 2, summaries


def test_no_timeseries_gives_the_same_summary(tmp_path):
    """--no-timeseries: summaries only (no plot either), and the footer lists only those."""
    full = run_replay(tmp_path / 'full', BRAKE, plot=True)
    bare = run_replay(tmp_path / 'bare', BRAKE, '--no-timeseries', plot=True)
    assert full.code == bare.code == replay.EXIT_FAIL_LEVEL
    assert (tmp_path / 'full' / BRAKE.name / 'timeseries.csv').exists()
    assert not (tmp_path / 'bare' / BRAKE.name / 'timeseries.csv').exists()
    assert not (tmp_path / 'bare' / BRAKE.name / 'plot.png').exists()
    full_summary = full.summary(BRAKE.name)
    written = full_summary.pop('outputs')        # the fleet dataset's partition too
    assert {'timeseries.csv', 'plot.png', '../fleet/timeseries'} <= set(written)
    here = [name for name in written if not name.startswith('..')]
    assert sorted(here + ['summary.json']) == sorted(
        p.name for p in (tmp_path / 'full' / BRAKE.name).iterdir())
    assert f"(per bag: {', '.join(['summary.json'] + here)}); index.csv, index.json, " \
        'fleet/ (Parquet dataset)' in full.out
    assert '(per bag: summary.json); index.csv' in bare.out
    bare_summary = bare.summary(BRAKE.name)
    assert bare_summary.pop('outputs') == []
    assert_summaries_equivalent(bare_summary, full_summary)


def test_overflowing_velocities_are_rejected_as_the_node_rejects_them(tmp_path):
    """
    Finite velocities whose differences would overflow: rejected (``implausible``), counted.

    The replay scores the rest as the node does.  (Before this rejection they overflowed the
    deferred filters and the replay fell back to the online monitor: the fallback is tested
    in ``test_monitor_deferred.test_overflow_is_left_to_the_online_monitor``.)
    """
    records = synthetic_records(count=300)
    names = list(robot_model().joint_names)
    joints = [k for k, r in enumerate(records) if r.topic == '/joint_states']
    for j, k in enumerate(joints[100:104]):
        huge = [1e308 * (-1) ** j] * len(names)
        records[k] = Record('/joint_states', records[k].log_ns,
                            joint_state(records[k].log_ns, names, [0.1] * len(names), huge))
    bag = write_bag(tmp_path / 'overflow', records)
    with np.errstate(over='ignore', invalid='ignore'):
        run = run_replay(tmp_path / 'out', bag)
        outputs = _single_state_outputs(bag, 'reference_dual_arm')
    ts = run.timeseries(bag.name)
    assert run.summary(bag.name)['rejected']['/joint_states'] == {'implausible': 4}
    assert len(outputs) == len(ts['time']) > 250
    assert [f'{o.stamp:.9f}' for o in outputs] == list(ts['time_text'])
    np.testing.assert_allclose([float(o.result.margin) for o in outputs], ts['margin'],
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('given', ['joint_data', '/joint_data'])
def test_topics_recorded_without_a_leading_slash_can_be_selected(tmp_path, given):
    # A recorder that stores relative names ('joint_data', 'odom'): they are the root
    # namespace's topics, selected with or without the slash, and scored as the same bag
    # recorded with absolute names is.
    renamed = {'/joint_states': 'joint_data', '/odom': 'odom'}
    records = synthetic_records()
    relative = write_bag(tmp_path / 'relative', [
        Record(renamed[r.topic], r.log_ns, r.data) for r in records],
        {'joint_data': JOINT_STATE, 'odom': 'nav_msgs/msg/Odometry'})
    absolute = write_bag(tmp_path / 'absolute', [
        Record('/joint_data', r.log_ns, r.data) if r.topic == '/joint_states' else r
        for r in records], {'/joint_data': JOINT_STATE, '/odom': 'nav_msgs/msg/Odometry'})
    runs = [run_replay(tmp_path / f'out_{bag.name}', bag, '--joint-topics', given,
                       '--odom-topic', 'odom') for bag in (relative, absolute)]
    assert [run.code for run in runs] == [0, 0], runs[0].err
    got, want = (read_summary(run.output, bag.name)
                 for run, bag in zip(runs, (relative, absolute)))
    assert got['samples_evaluated'] == want['samples_evaluated'] > 150
    assert got['min_margin'] == pytest.approx(want['min_margin'], abs=1e-12)
    assert got['messages_read'] == {'/joint_data': 200, '/odom': 100}


def _bag_with_extra_topic(path: Path, records, topic: str, msgtype: str, extra_every: int,
                          data: bytes, storage: str = 'mcap', **connection) -> Path:
    """
    Write ``records`` (/joint_states, /odom) plus one more topic; return the bag.

    The extra topic gets ``data`` with every ``extra_every``-th record; ``connection`` goes
    to rosbags' ``add_connection`` (``msgdef`` for a definition the typestore has not, or
    ``offered_qos_profiles``).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    if 'msgdef' not in connection:
        connection['typestore'] = TYPESTORE
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {name: writer.add_connection(name, kind, typestore=TYPESTORE)
                       for name, kind in (('/joint_states', JOINT_STATE),
                                          ('/odom', 'nav_msgs/msg/Odometry'))}
        extra = writer.add_connection(topic, msgtype, **connection)
        for k, record in enumerate(records):
            writer.write(connections[record.topic], record.log_ns, record.data)
            if k % extra_every == 0:
                writer.write(extra, record.log_ns, data)
    return path


SERVICE_EVENT = ('/add_two_ints/_service_event', 'example_interfaces/srv/AddTwoInts_Event',
                 'int64 a\nint64 b\n---\nint64 sum\n')     # as Jazzy's recorder stores one


@pytest.mark.parametrize('storage, topic', [('mcap', SERVICE_EVENT[0]),
                                            ('sqlite3', SERVICE_EVENT[0]),
                                            ('mcap', '/calls_recorded')])
def test_service_events_are_skipped_and_counted_the_data_scored(tmp_path, storage, topic):
    # Jazzy's recorder stores a service event's definition as its .srv text, which rosbags
    # cannot parse: the bag is intact, its service events are left out and counted, and
    # its data are scored as without them (an OK bag stays OK, exit 0).  A service event is
    # known by its name or, on a remapped topic, by its type.
    records = synthetic_records()
    plain = write_bag(tmp_path / 'plain', records, storage=storage)
    _, msgtype, definition = SERVICE_EVENT
    bag = _bag_with_extra_topic(tmp_path / 'with_services', records, topic, msgtype, 40,
                                bytes(4) + bytes(range(60)), storage, msgdef=definition,
                                rihs01='RIHS01_' + '0' * 64)
    runs = [run_replay(tmp_path / f'out_{b.name}', b) for b in (bag, plain)]
    assert [run.code for run in runs] == [0, 0], runs[0].out + runs[0].err
    got, want = read_summary(runs[0].output, bag.name), read_summary(runs[1].output, 'plain')
    assert got['status'] == want['status'] == 'ok' and not got['errors']
    assert got['skipped_topics'] == {topic: len(range(0, len(records), 40))}
    assert any('service-event' in w and topic in w for w in got['warnings'])
    assert not any('cannot parse' in w for w in got['warnings'])
    assert got['samples_evaluated'] == want['samples_evaluated']
    assert got['min_margin'] == pytest.approx(want['min_margin'], abs=1e-12)


def test_a_topic_whose_definition_does_not_parse_is_skipped_and_the_copy_is_written(tmp_path):
    # An intact bag with a custom type whose recorded definition rosbags cannot parse: the
    # rest is scored (exit 0), the topic named in a warning, and --write-bag writes a scored
    # copy that can be read whole (the topic left out of it).
    records = synthetic_records()
    bag = _bag_with_extra_topic(tmp_path / 'custom', records, '/gripper', 'my_msgs/msg/Grip',
                                len(records), bytes(12),
                                msgdef='float64 force\n=== not a definition ===\n',
                                rihs01='RIHS01_' + '0' * 64)
    run = run_replay(tmp_path / 'out', bag, '--write-bag')
    assert run.code == 0, run.out + run.err
    summary = read_summary(run.output, 'custom')
    assert summary['skipped_topics'] == {'/gripper': 1} and not summary['errors']
    assert any('cannot parse' in w and '/gripper' in w for w in summary['warnings'])
    from rosbags.highlevel import AnyReader
    with AnyReader([run.output / 'custom' / 'scored'], default_typestore=TYPESTORE) as reader:
        topics = {c.topic for c in reader.connections}
        assert '/gripper' not in topics and '/tosm_monitor/margin' in topics
        assert sum(1 for _ in reader.messages()) > len(records)


def test_a_scored_bag_that_cannot_be_written_keeps_the_scores(tmp_path, monkeypatch):
    # writing the copy fails half-way: the summary keeps the scores and names the error,
    # the partial copy is removed, the exit code says an output is missing (2)
    import tosm_monitor.offline.scored_bag as scored_bag

    def broken(self, series, log_ns=None):
        raise OSError('disk full')          # after the copy of the bag was written
    monkeypatch.setattr(scored_bag.ScoredBagWriter, 'add', broken)
    bag = write_bag(tmp_path / 'plain', synthetic_records())
    run = run_replay(tmp_path / 'out', bag, '--write-bag')
    assert run.code == 2
    summary = read_summary(run.output, 'plain')
    assert summary['samples_evaluated'] > 150 and 'min_margin' in summary
    assert any('scored bag not written: OSError: disk full' in e for e in summary['errors'])
    assert not (run.output / 'plain' / 'scored').exists()
    assert (run.output / 'plain' / 'timeseries.csv').exists()


def test_the_scored_copy_keeps_the_recorded_qos_profiles(tmp_path):
    # a latched /tf_static recorded transient-local stays so in the scored copy (RViz and
    # ros2 bag play then latch it again)
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    never = QosTime(0, 0)
    latched = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                  QosDurability.TRANSIENT_LOCAL, never, never, QosLiveliness.AUTOMATIC, never,
                  False)
    tf = 'tf2_msgs/msg/TFMessage'
    records = synthetic_records()
    bag = _bag_with_extra_topic(
        tmp_path / 'latched', records, '/tf_static', tf, len(records),
        TYPESTORE.serialize_cdr(TYPESTORE.types[tf](transforms=[]), tf),
        offered_qos_profiles=[latched])
    run = run_replay(tmp_path / 'out', bag, '--write-bag')
    assert run.code == 0, run.out + run.err
    from rosbags.highlevel import AnyReader
    with AnyReader([run.output / 'latched' / 'scored'], default_typestore=TYPESTORE) as reader:
        profiles = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert [p.durability for p in profiles['/tf_static']] == [QosDurability.TRANSIENT_LOCAL]


def test_a_configured_topic_of_the_wrong_type_is_named(tmp_path):
    # --odom-topic pointing at the JointState topic: an error naming the topic and its
    # type, not a raw AttributeError from reading a JointState as an Odometry
    bag = write_bag(tmp_path / 'plain', synthetic_records())
    run = run_replay(tmp_path / 'out', bag, '--odom-topic', '/joint_states')
    assert run.code == replay.EXIT_ERROR
    text = _error_text(run, 'plain')
    assert ('configured topics of the wrong type: /joint_states is '
            'sensor_msgs/msg/JointState, not nav_msgs/msg/Odometry') in text
    assert 'AttributeError' not in text + run.out + run.err


def test_index_csv_has_one_line_per_bag(tmp_path):
    # an error with line breaks in it (a parser's dump, as rosbags gives) stays on its
    # bag's line; index.json keeps the text as it is
    reports = [{'bag': 'a', 'status': 'error', 'errors': ["could not parse:\n'int64 a\n---'",
                                                          'second']},
               {'bag': 'b', 'status': 'ok', 'errors': []}]
    replay._write_index(reports, tmp_path)
    lines = (tmp_path / 'index.csv').read_text().splitlines()
    assert len(lines) == 3
    assert "could not parse: 'int64 a ---'; second" in lines[1]
    assert json.loads((tmp_path / 'index.json').read_text())[0]['errors'] == reports[0]['errors']


def test_long_bag_names_are_printed_whole(tmp_path):
    name = 'rosbag2_2026_12_24-03_00_00_robot_07_kitchen'
    bag = write_bag(tmp_path / name, synthetic_records())
    run = run_replay(tmp_path / 'out', bag)
    row = next(line for line in run.out.splitlines() if line.startswith(name))
    assert row.split()[1] == 'reference_dual_arm'


@pytest.mark.parametrize('chunk', [61, 200])
def test_scoring_in_chunks_gives_the_scores_of_the_whole_bag(tmp_path, monkeypatch, bundled,
                                                             chunk):
    """
    Bounded memory: the replay scores every ``_CHUNK`` joint states and keeps nothing of them.

    Cut into chunks (filters and alarm carried on), every bundled bag gives the summary and
    time series of one chunk (the bundled bags are shorter than the default chunk); the fleet
    partition holds the CSV's rows.
    """
    monkeypatch.setattr(replay, '_CHUNK', chunk)
    run = run_replay(tmp_path / 'out', BAGS, plot=True)
    assert run.code == bundled.code
    assert sum(run.summary(name)['samples_evaluated'] > 2 * chunk for name in ROBOTS) >= 4
    for name in ROBOTS:
        got, want = run.summary(name), bundled.summary(name)
        assert_summaries_equivalent(got, want, ignore=('seconds_to_score', 'outputs'))
        assert_timeseries_equivalent(run.csv(name), bundled.csv(name))
        assert (run.output / name / 'plot.png').stat().st_size > 20_000
        assert not list((run.output / name).glob('.*partial'))
    import pyarrow.parquet as pq
    parts = list((run.output / 'fleet' / 'timeseries').glob('robot=*/day=*/bag=*/*.parquet'))
    assert len(parts) == len(ROBOTS)
    for part in parts:
        name = part.parent.name.split('=', 1)[1]
        rows = pq.read_table(part)
        series = run.timeseries(name)
        np.testing.assert_array_equal(rows.column('margin').to_numpy(), series['margin'])
        assert rows.column('alarm').to_pylist() == list(series['alarm'])


def _scored_records(folder: Path) -> list:
    """Return (topic, log time, bytes) of every message of a scored copy, in log order."""
    with AnyReader([folder], default_typestore=TYPESTORE) as reader:
        return sorted((c.topic, t, bytes(d)) for c, t, d in reader.messages())


def test_the_scored_copy_and_limits_are_written_chunk_by_chunk(tmp_path, monkeypatch):
    """--write-bag and --limits stream too: cut every 97 joint states, the same copy."""
    names = list(robot_model().joint_names)
    arms = [[n for n in names if n.startswith(side)] for side in ('left', 'right')]
    records = []
    for k, side in enumerate(arms):     # per-arm publishers stamping alike: never cut apart
        records += [Record(r.topic, r.log_ns + k * 300_000, r.data)   # the right one later
                    for r in synthetic_records(count=300, names=side, odom_every=0)]
    records += [r for r in synthetic_records(count=300) if r.topic == '/odom']
    records.sort(key=lambda r: (r.log_ns, r.topic))
    per_arm = write_bag(tmp_path / 'per_arm', records)
    runs = {}
    for chunk in (replay._CHUNK, 97):
        monkeypatch.setattr(replay, '_CHUNK', chunk)
        runs[chunk] = run_replay(tmp_path / f'out_{chunk}', BRAKE, per_arm, '--write-bag',
                                 '--limits')
    (whole, cut) = runs.values()
    assert cut.code == whole.code
    for name in ('reference_reach_brake', 'per_arm'):
        assert cut.summary(name)['samples_evaluated'] > 3 * 97
        assert_summaries_equivalent(cut.summary(name), whole.summary(name))
        assert_timeseries_equivalent(cut.csv(name), whole.csv(name))
        assert 'limits.phi' in cut.csv_lines(name)[0] or any(
            h.startswith('limits.') for h in cut.csv_lines(name)[0].split(','))
        got = _scored_records(cut.output / name / 'scored')
        want = _scored_records(whole.output / name / 'scored')
        # the same messages at the same log times; the computed ones agree to rounding
        assert [(topic, t) for topic, t, _ in got] == [(topic, t) for topic, t, _ in want]
        margins = [(g, w) for (topic, _, g), (_, _, w) in zip(got, want)
                   if topic == '/tosm_monitor/margin']
        assert len(margins) == whole.summary(name)['samples_evaluated']
        np.testing.assert_allclose([struct.unpack_from('<d', g, 4)[0] for g, _ in margins],
                                   [struct.unpack_from('<d', w, 4)[0] for _, w in margins],
                                   rtol=0, atol=1e-12)
