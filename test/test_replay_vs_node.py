"""
The replay tool's numbers against the running node's, over real DDS, sample by sample.

``python -m tosm_monitor.node`` runs as a subprocess with the bundled parameter file;
``BagPlayer`` plays ``bags/reference_reach_brake`` into it at rate 1 with the recorded
stamps, and a probe node records the node's stamped outputs (reliable, deep queues, raw
CDR, deserialised afterwards).  ``tosm_replay`` scores the same bag with the same parameter
file; both must give the same stamps, margins (float64 through CDR), critical axes, ZMPs
and alarm transitions.  All waits are bounded and the node is stopped in ``finally``.

Input order: the bag records each Odometry with the log time of the JointState of the same
stamp, right after it, and two DDS topics do not keep their relative order; the node then
sometimes takes the odometry first, which changes that sample's φ (by up to 0.08 in this
bag).  So the bag played is a copy whose Odometry log times are 2.5 ms (half a joint period)
later: the same messages and stamps in the same order, which the replay scores exactly as
the original (checked).  When the node still falls a few messages behind (a loaded machine),
its executor can take an Odometry before queued JointStates.  Such samples are identified:
each must equal the core's evaluation of its joint state with a neighbouring odometry state,
in a non-decreasing order, and every other sample must equal the replay to 1e-12.
"""

from contextlib import redirect_stdout
from dataclasses import dataclass, field
import io
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Dict, List, Optional
import warnings

from bag_helpers import assert_timeseries_equivalent, BAGS, JOINT_STATE, read_timeseries
from bag_helpers import Record, robot_model, ROOT, TYPESTORE, write_bag
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from std_msgs.msg import Float64, Float64MultiArray
from tosm_monitor import replay
from tosm_monitor.alarms import AlarmMonitor
from tosm_monitor.conversions import joint_state_sample, odometry_sample, stamp_to_seconds
from tosm_monitor.estimation import Differentiator
from tosm_monitor.monitor import StabilityMonitor
from tosm_monitor.parameters import load_params_file, monitor_settings
from tosm_monitor.player import BagPlayer
from tosm_monitor.stability import StabilityEvaluator
from visualization_msgs.msg import Marker

BAG = BAGS / 'reference_reach_brake'
PARAMS = ROOT / 'config' / 'params' / 'reference_dual_arm.yaml'
# The low-pass estimator: the states are rebuilt below with its own filters, odometry by
# odometry (the Kalman estimator's node = replay is test_monitor_deferred.py's).
ESTIMATOR = 'estimator:=lowpass'
RATE = 1.0
# A namespace of this process's own: another session's nodes on the same domain stay apart.
NAMESPACE = f'/replay_vs_node_{os.getpid()}'
NODE = f'{NAMESPACE}/tosm_monitor'
REMAPS = [f'/joint_states:={NAMESPACE}/joint_states', f'/odom:={NAMESPACE}/odom',
          f'/diagnostics:={NAMESPACE}/diagnostics']
RECORD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                    reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
TOPICS = {'margin': Float64, 'axis_margins': Float64MultiArray,
          'tip_over_moments': Float64MultiArray, 'critical_axis': Marker,
          'zmp': PointStamped, 'alarm': DiagnosticArray, 'diagnostics': DiagnosticArray}
ODOM_DELAY_NS = 2_500_000
CYCLE = ('margin', 'axis_margins', 'tip_over_moments', 'critical_axis', 'zmp')


@dataclass
class Recorded:
    """What the probe received from the node (deserialised), and the node's log."""

    messages: Dict[str, list] = field(default_factory=dict)
    published: int = 0
    log: str = ''


def _wait(condition, timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period)
    return True


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5.0)


def _replay(bag: Path, output: Path) -> Path:
    """Score a bag with the node's parameter file; return its timeseries.csv."""
    with redirect_stdout(io.StringIO()):
        code = replay.main([str(bag), '--params-file', str(PARAMS), '-p', ESTIMATOR,
                            '--output', str(output),
                            '--no-plot', '--quiet'])
    assert code == replay.EXIT_FAIL_LEVEL
    return output / bag.name / 'timeseries.csv'


@pytest.fixture(scope='module')
def replayed_csv(tmp_path_factory):
    """Return the replay's timeseries.csv of the bundled bag."""
    return _replay(BAG, tmp_path_factory.mktemp('replay'))


@pytest.fixture(scope='module')
def replayed(replayed_csv):
    """Return the replay's timeseries of the bundled bag, by column."""
    return read_timeseries(replayed_csv)


@pytest.fixture(scope='module')
def played_bag(tmp_path_factory):
    """Return the copy of the bag with the Odometry log times ODOM_DELAY_NS later."""
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        records = [Record(c.topic, t + (ODOM_DELAY_NS if c.topic == '/odom' else 0),
                          bytes(d)) for c, t, d in reader.messages()]
    records.sort(key=lambda r: r.log_ns)
    return write_bag(tmp_path_factory.mktemp('played') / BAG.name, records, topics)


def test_played_copy_scores_exactly_as_the_bag(tmp_path, played_bag, replayed_csv):
    assert_timeseries_equivalent(_replay(played_bag, tmp_path), replayed_csv)


@pytest.fixture(scope='module')
def node_run(tmp_path_factory, replayed, played_bag):
    """Play the bag into the node subprocess; return what the node published."""
    log_path = tmp_path_factory.mktemp('node') / 'node.log'
    expected = len(replayed['time'])
    raw: Dict[str, List[bytes]] = {name: [] for name in TOPICS}
    recorded = Recorded()
    with open(log_path, 'w') as log:
        process = subprocess.Popen(
            [sys.executable, '-m', 'tosm_monitor.node', '--ros-args', '--params-file',
             str(PARAMS), '-p', 'log_period:=0.0', '-p', 'markers_period:=0.0', '-p', ESTIMATOR,
             '-r', f'__ns:={NAMESPACE}', '-r', REMAPS[2]],
            stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT), env=dict(os.environ))
    executor = probe = player = spinner = None
    try:
        rclpy.init(args=['--ros-args'] + [a for remap in REMAPS[:2] for a in ('-r', remap)])
        executor = SingleThreadedExecutor()
        probe = rclpy.create_node('tosm_replay_vs_node_probe')
        subscriptions = [
            probe.create_subscription(
                kind, f'{NAMESPACE}/{name}' if name == 'diagnostics' else f'{NODE}/{name}',
                lambda data, n=name: raw[n].append(data),
                LATCHED if name == 'alarm' else RECORD, raw=True)
            for name, kind in TOPICS.items()]
        player = BagPlayer([played_bag], rate=RATE, keep_stamps=True)
        executor.add_node(probe)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()

        def node_ready():
            assert process.poll() is None, 'the node exited:\n' + log_path.read_text()
            return (all(s.get_publisher_count() > 0 for s in subscriptions)
                    and probe.count_subscribers(f'{NAMESPACE}/joint_states') > 0
                    and probe.count_subscribers(f'{NAMESPACE}/odom') > 0)

        assert _wait(node_ready, 30.0), 'node not discovered:\n' + log_path.read_text()
        assert _wait(lambda: raw['alarm'], 10.0), 'no start-up alarm from the node'
        time.sleep(1.0)                      # let every endpoint pair finish matching
        recorded.published = player.play_once(wait_for_subscribers=10.0)
        assert recorded.published == 3000

        def complete():
            return all(len(raw[name]) >= expected for name in CYCLE)

        _wait(complete, 15.0)
        time.sleep(1.5)                      # extra outputs, and diagnostics after the end
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if spinner is not None:
            spinner.join(timeout=5.0)
        if player is not None:
            player.close()
            player.destroy_node()
        if probe is not None:
            probe.destroy_node()
        rclpy.try_shutdown()
        _stop(process)
    recorded.log = log_path.read_text()
    recorded.messages = {name: [deserialize_message(bytes(data), TOPICS[name])
                                for data in raw[name]] for name in TOPICS}
    return recorded


def _input_counts(recorded: Recorded) -> Dict[str, str]:
    """Return the node's last diagnostics values: accepted / rejected per input topic."""
    if not recorded.messages['diagnostics']:
        return {}
    values = recorded.messages['diagnostics'][-1].status[0].values
    return {kv.key: kv.value for kv in values if 'accepted' in kv.key or 'rejected' in kv.key}


def _stamp_text(msg) -> str:
    return f'{stamp_to_seconds(msg.header.stamp):.9f}'


@dataclass
class Reference:
    """
    The bag's states as the monitor prepares them, and every odometry state.

    ``prepared[k]`` is the state of replay row k, ``odom_index[k]`` the odometry it used (in
    bag order), ``odometry[m]`` (twist, acceleration or None) after odometry message m.
    """

    prepared: list
    odom_index: List[int]
    odometry: List[tuple]
    evaluator: StabilityEvaluator
    settings: object


@pytest.fixture(scope='module')
def reference(replayed):
    """Rebuild the replay's states with the single-state monitor, odometry by odometry."""
    params = load_params_file(PARAMS)
    params['estimator'] = 'lowpass'
    model = robot_model(params['robot_config'])
    evaluator = StabilityEvaluator(model)
    settings = monitor_settings(params, model.config.base_frame, model.config.warn_threshold,
                                model.config.critical_threshold)
    monitor = StabilityMonitor(evaluator, settings)
    differentiator = Differentiator(6, settings.cutoff_hz, time_unit=1e-9)   # as the monitor
    prepared, odom_index, odometry = [], [], []
    last_odom: Optional[float] = None
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        for connection, _, data in reader.messages():
            msg = reader.deserialize(data, connection.msgtype)
            if connection.msgtype == JOINT_STATE:
                state = monitor.prepare(joint_state_sample(msg), connection.topic)
                if state is not None:
                    prepared.append(state)
                    odom_index.append(len(odometry) - 1)
            else:
                sample = odometry_sample(msg)
                assert last_odom is None or sample.stamp - last_odom < settings.max_gap
                last_odom = sample.stamp
                monitor.odometry(sample, connection.topic)
                odometry.append((sample.twist, differentiator.update(sample.stamp_ns,
                                                                     sample.twist)))
    assert [f'{p.stamp:.9f}' for p in prepared] == list(replayed['time_text'])
    for state, m in zip(prepared, odom_index):
        np.testing.assert_array_equal(state.twist, odometry[m][0])        # a copy
        np.testing.assert_allclose(state.accel, odometry[m][1], rtol=1e-12, atol=1e-12)
    return Reference(prepared, odom_index, odometry, evaluator, settings)


def _node_arrays(node_run) -> Dict[str, np.ndarray]:
    messages = node_run.messages
    return {'margin': np.array([m.data for m in messages['margin']]),
            'margins': np.array([list(m.data) for m in messages['axis_margins']]),
            'tom': np.array([list(m.data) for m in messages['tip_over_moments']]),
            'axis': np.array([int(m.text.split()[1].rstrip(':')) - 1
                              for m in messages['critical_axis']]),
            'zmp': np.array([[m.point.x, m.point.y, m.point.z] for m in messages['zmp']])}


def _matches(node: Dict[str, np.ndarray], k, result) -> np.ndarray:
    """Return which rows of a batch result equal the node's sample(s) ``k``."""
    same = np.all(np.abs(result.margins - node['margins'][k]) <= 1e-12, axis=1)
    same &= np.all(np.abs(result.tom - node['tom'][k]) <= 1e-12 * np.abs(result.tom) + 1e-9,
                   axis=1)
    same &= np.abs(result.margin - node['margin'][k]) <= 1e-12
    # the node's critical axis by its value (the home posture: two axes 3.7e-12 apart)
    chosen = np.take_along_axis(result.margins, np.reshape(node['axis'][k], (-1, 1)), 1)[:, 0]
    same &= np.abs(chosen - result.margin) <= 1e-12
    zmp = np.abs(result.zmp - node['zmp'][k]) <= 1e-12
    same &= np.all(zmp | (np.isnan(result.zmp) & np.isnan(node['zmp'][k])), axis=1)
    return same


@dataclass
class NodeOrder:
    """
    The odometry each node sample was computed with.

    ``same[k]``: the node's sample k equals the core's evaluation with the replay's odometry;
    ``chosen[k]``: an odometry message (bag order) that explains it, non-decreasing in k, or
    None if none does.
    """

    same: np.ndarray
    chosen: List[Optional[int]]


@pytest.fixture(scope='module')
def node_order(node_run, reference):
    """
    Match every node sample with the odometry states around the replay's (-2 .. +4).

    The replay's own odometry is preferred, else the smallest match not before the previous
    sample's choice.
    """
    node = _node_arrays(node_run)
    n = len(reference.prepared)
    assert len(node['margin']) == n and node['margins'].shape == (n, 4)
    rows, owners, odoms = [], [], []
    for k, (state, m0) in enumerate(zip(reference.prepared, reference.odom_index)):
        for m in range(max(0, m0 - 2), min(len(reference.odometry), m0 + 5)):
            if reference.odometry[m][1] is not None:
                rows.append(state)
                owners.append(k)
                odoms.append(m)
    result = reference.evaluator.evaluate_batch(
        np.array([s.q for s in rows]), np.array([s.dq for s in rows]),
        np.array([s.ddq for s in rows]),
        np.array([reference.odometry[m][0] for m in odoms]),
        np.array([reference.odometry[m][1] for m in odoms]))
    owners, odoms = np.array(owners), np.array(odoms)
    matching = _matches(node, owners, result)
    same = np.zeros(n, dtype=bool)
    chosen: List[Optional[int]] = []
    previous = -1
    for k, m0 in enumerate(reference.odom_index):
        fits = sorted(int(m) for m in odoms[(owners == k) & matching])
        same[k] = m0 in fits
        allowed = [m for m in fits if m >= previous]
        pick = m0 if m0 in allowed else (allowed[0] if allowed else None)
        chosen.append(pick)
        previous = previous if pick is None else pick
    return NodeOrder(same, chosen)


def test_played_copy_keeps_the_bag_order(played_bag):
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        original = [(c.topic, bytes(d)) for c, _, d in reader.messages()]
    with AnyReader([played_bag], default_typestore=TYPESTORE) as reader:
        played = [(c.topic, bytes(d)) for c, _, d in reader.messages()]
    assert played == original


def test_node_outputs_every_replay_sample_and_no_other(node_run, replayed):
    messages = node_run.messages
    counts = {name: len(messages[name]) for name in CYCLE}
    expected = len(replayed['time'])
    stamps = list(replayed['time_text'])
    got = [_stamp_text(m) for m in messages['critical_axis']]
    assert counts == dict.fromkeys(CYCLE, expected), (
        counts, _input_counts(node_run), sorted(set(stamps) - set(got))[:10],
        sorted(set(got) - set(stamps))[:10], node_run.log[-2000:])
    assert got == stamps
    assert [_stamp_text(m) for m in messages['zmp']] == stamps
    # The node echoes the input stamps exactly (integer nanoseconds).
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        joints = [c for c in reader.connections if c.msgtype == JOINT_STATE]
        inputs = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in (
            reader.deserialize(d, c.msgtype) for c, _, d in reader.messages(connections=joints))}
    for name in ('critical_axis', 'zmp'):
        assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in messages[name]} <= inputs
    assert {m.header.frame_id for m in messages['critical_axis']} == {'base_link'}
    assert 'Traceback' not in node_run.log


def test_node_received_every_input(node_run):
    counts = _input_counts(node_run)
    assert counts == {'joint_states: accepted': '2400', 'odom: accepted': '600'}


def test_node_margins_equal_the_replay(node_run, replayed, reference, node_order):
    node = _node_arrays(node_run)
    unexplained = [k for k, m in enumerate(node_order.chosen) if m is None]
    assert not unexplained, (
        f'{len(unexplained)} node samples match no odometry state, first at '
        f"{replayed['time_text'][unexplained[0]]}: node φ {node['margin'][unexplained[0]]}, "
        f"replay φ {replayed['margin'][unexplained[0]]}")
    same = node_order.same
    if not same.all():
        warnings.warn(f'the node fell behind: {int((~same).sum())} of {len(same)} samples '
                      'computed with another odometry than in bag order (each checked)')
    assert same.mean() > 0.95
    close = {'rtol': 0.0, 'atol': 1e-12}
    np.testing.assert_allclose(node['margin'][same], replayed['margin'][same], **close)
    for i in range(4):
        np.testing.assert_allclose(node['margins'][same, i], replayed[f'margin_{i + 1}'][same],
                                   **close)
        np.testing.assert_allclose(node['tom'][same, i], replayed[f'tom_{i + 1}'][same],
                                   rtol=1e-12, atol=1e-9)
    csv_zmp = np.column_stack([replayed['zmp_x'], replayed['zmp_y'], replayed['zmp_z']])
    np.testing.assert_allclose(node['zmp'][same], csv_zmp[same], **close)
    # The node's critical axis by its value (home: two axes 3.7e-12 apart) ...
    per_axis = np.column_stack([replayed[f'margin_{i + 1}'] for i in range(4)])
    np.testing.assert_allclose(per_axis[same][np.arange(same.sum()), node['axis'][same]],
                               replayed['margin'][same], **close)
    # ... and its φ a copy of one of its φ_i, exactly.
    np.testing.assert_array_equal(node['margins'].min(axis=1), node['margin'])


def _published_transitions(node_run) -> List[tuple]:
    published = []
    for msg in node_run.messages['alarm']:
        values = {kv.key: kv.value for kv in msg.status[0].values}
        if values['alarm'] != 'STALE':
            published.append((_stamp_text(msg), values['alarm']))
    return [p for k, p in enumerate(published) if k == 0 or p[1] != published[k - 1][1]]


def test_node_alarm_transitions_equal_the_replay(node_run, replayed, reference, node_order):
    alarm = replayed['alarm']
    changes = [(replayed['time_text'][k], alarm[k]) for k in range(len(alarm))
               if k == 0 or alarm[k] != alarm[k - 1]]
    assert [level for _, level in changes][:4] == ['OK', 'WARN', 'CRITICAL', 'WARN']
    if node_order.same.all():
        assert _published_transitions(node_run) == changes
        return
    # The node's margins differ on a few samples: its alarms must follow its own margins.
    settings = reference.settings
    monitor = AlarmMonitor(settings.warn, settings.critical, settings.hysteresis,
                           settings.min_dwell)
    levels = []
    for state, margin in zip(reference.prepared, _node_arrays(node_run)['margin']):
        monitor.update(state.stamp, float(margin))
        levels.append(monitor.level.name)
    own = [(replayed['time_text'][k], levels[k]) for k in range(len(levels))
           if k == 0 or levels[k] != levels[k - 1]]
    assert _published_transitions(node_run) == own
