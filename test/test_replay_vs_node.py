"""
The replay tool's numbers against the running node's, over real DDS, sample by sample.

``python -m tosm_monitor.ros.node`` runs as a subprocess with the bundled parameter file;
``BagPlayer`` plays ``bags/reference_reach_brake`` into it at rate 1 with the recorded
stamps, and a probe node records the node's stamped outputs (reliable, deep queues, raw
CDR, deserialised afterwards).  ``tosm_replay`` scores the same bag with the same parameter
file; both must give the same stamps, margins (float64 through CDR), critical axes, ZMPs
and alarm transitions.  All waits are bounded and the node is stopped in ``finally``.
The node's inputs are made reliable with deep queues (its ``qos_overrides`` parameters), so
that a loaded machine delays messages but does not lose them.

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
from tosm_monitor.alarms import AlarmMonitor
from tosm_monitor.conversions import joint_state_sample, odometry_sample, stamp_to_seconds
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.estimation import Differentiator
from tosm_monitor.monitor import StabilityMonitor
from tosm_monitor.offline import replay
from tosm_monitor.offline.player import BagPlayer
from tosm_monitor.ros.parameters import load_params_file, monitor_settings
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
INPUT_DEPTH = 10000                  # messages: the whole bag (3000)
CYCLE = ('margin', 'axis_margins', 'tip_over_moments', 'critical_axis', 'zmp')


@dataclass
class Recorded:
    """What the probe received from the node (deserialised), and the node's log."""

    messages: Dict[str, list] = field(default_factory=dict)
    published: int = 0
    log: str = ''
    input_qos: Dict[str, tuple] = field(default_factory=dict)
    early: int = 0


def _wait(condition, timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(period)
    return True


def _wait_while_growing(condition, size, idle: float, timeout: float) -> bool:
    """Wait until ``condition()``, or ``size()`` stopped growing for ``idle`` [s]."""
    deadline = time.monotonic() + timeout
    last, since = size(), time.monotonic()
    while not condition():
        now = time.monotonic()
        if size() != last:
            last, since = size(), now
        if now > deadline or now - since > idle:
            return False
        time.sleep(0.05)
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


def _reliable_inputs_yaml() -> str:
    """
    Return a params file: reliable inputs and output queues of INPUT_DEPTH messages.

    The node's default inputs are best effort with a queue of 100 (0.2 s of joint states),
    its outputs keep 10: on a loaded machine the node or the probe can fall further behind
    and lose messages, which would make this comparison fail for a reason that is not the
    computation.  The override is the ROS 2 one (``qos_overrides.<topic>.subscription.*``,
    ``publisher.*``), which the node supports for users too.
    """
    lines = ['/**:', '  ros__parameters:', '    qos_overrides:']
    for topic in ('joint_states', 'odom'):
        lines += [f'      {NAMESPACE}/{topic}:', '        subscription:',
                  '          reliability: reliable', f'          depth: {INPUT_DEPTH}']
    for topic in [f'{NODE}/{name}' for name in CYCLE + ('alarm',)] + [REMAPS[2].split(':=')[1]]:
        lines += [f'      {topic}:', '        publisher:', f'          depth: {INPUT_DEPTH}']
    return '\n'.join(lines) + '\n'


@pytest.fixture(scope='module')
def node_run(tmp_path_factory, replayed, played_bag):
    """Play the bag into the node subprocess; return what the node published."""
    folder = tmp_path_factory.mktemp('node')
    log_path = folder / 'node.log'
    qos_file = folder / 'reliable_inputs.yaml'
    qos_file.write_text(_reliable_inputs_yaml())
    expected = len(replayed['time'])
    raw: Dict[str, List[bytes]] = {name: [] for name in TOPICS}
    recorded = Recorded()
    with open(log_path, 'w') as log:
        process = subprocess.Popen(
            [sys.executable, '-m', 'tosm_monitor.ros.node', '--ros-args', '--params-file',
             str(PARAMS), '--params-file', str(qos_file), '-p', 'log_period:=0.0',
             '-p', 'markers_period:=0.0', '-p', ESTIMATOR,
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
        player = BagPlayer([played_bag], rate=RATE, keep_stamps=True, depth=INPUT_DEPTH)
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
        for topic in ('joint_states', 'odom'):
            recorded.input_qos[topic] = tuple(
                (info.qos_profile.reliability, info.qos_profile.depth)
                for info in probe.get_subscriptions_info_by_topic(f'{NAMESPACE}/{topic}')
                if info.node_name == 'tosm_monitor')
        recorded.published = player.play_once(wait_for_subscribers=10.0)
        assert recorded.published == 3000

        def complete():
            return all(len(raw[name]) >= expected for name in CYCLE)

        # A loaded machine delays the node (nothing is lost): wait while its outputs grow.
        _wait_while_growing(complete, lambda: len(raw['margin']), idle=5.0, timeout=180.0)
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
    first = replayed['time_text'][0]
    recorded.early = sum(1 for m in recorded.messages['critical_axis'] if _stamp_text(m) < first)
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
    bag order), ``odometry[m]`` (twist, acceleration or None) after odometry message m,
    ``odom_stamps[m]`` its stamp [s].
    """

    prepared: list
    odom_index: List[int]
    odometry: List[tuple]
    odom_stamps: List[float]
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
    prepared, odom_index, odometry, odom_stamps = [], [], [], []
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
                odom_stamps.append(sample.stamp)
    assert [f'{p.stamp:.9f}' for p in prepared] == list(replayed['time_text'])
    for state, m in zip(prepared, odom_index):
        np.testing.assert_array_equal(state.twist, odometry[m][0])        # a copy
        np.testing.assert_allclose(state.accel, odometry[m][1], rtol=1e-12, atol=1e-12)
    return Reference(prepared, odom_index, odometry, odom_stamps, evaluator, settings)


def _node_arrays(node_run, replayed) -> Dict[str, np.ndarray]:
    """
    Return the node's cycle outputs by replay row; ``present``: the node gave that row.

    The rows the node did not give (see ``test_node_outputs_every_replay_sample_and_no_other``)
    hold NaN (axis: 0); the node's samples before the replay's first are left out.
    """
    messages = {name: node_run.messages[name][node_run.early:] for name in CYCLE}
    rows = {text: k for k, text in enumerate(replayed['time_text'])}
    index = np.array([rows[_stamp_text(m)] for m in messages['critical_axis']], dtype=int)
    n = len(rows)
    present = np.zeros(n, dtype=bool)
    present[index] = True

    def by_row(values, shape=()):
        array = np.full((n,) + shape, np.nan)
        array[index] = values
        return array
    axis = np.zeros(n, dtype=int)
    axis[index] = [int(m.text.split()[1].rstrip(':')) - 1 for m in messages['critical_axis']]
    return {'present': present, 'axis': axis,
            'margin': by_row([m.data for m in messages['margin']]),
            'margins': by_row([list(m.data) for m in messages['axis_margins']], (4,)),
            'tom': by_row([list(m.data) for m in messages['tip_over_moments']], (4,)),
            'zmp': by_row([[m.point.x, m.point.y, m.point.z] for m in messages['zmp']], (3,))}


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

    ``present[k]``: the node gave replay row k; ``same[k]``: and its sample equals the core's
    evaluation with the replay's odometry; ``chosen[k]``: an odometry message (bag order)
    that explains it, non-decreasing in k, or None if none does (or the row is missing).
    """

    present: np.ndarray
    same: np.ndarray
    chosen: List[Optional[int]]


def _fitting_odometry(node, reference, samples, window) -> Dict[int, List[int]]:
    """Return, per node sample k, the odometry states within ``window`` that explain it."""
    rows, owners, odoms = [], [], []
    for k in samples:
        m0 = reference.odom_index[k]
        for m in range(max(0, m0 + window[0]), min(len(reference.odometry), m0 + window[1])):
            if reference.odometry[m][1] is not None:
                rows.append(reference.prepared[k])
                owners.append(k)
                odoms.append(m)
    fits: Dict[int, List[int]] = {k: [] for k in samples}
    if not rows:
        return fits
    result = reference.evaluator.evaluate_batch(
        np.array([s.q for s in rows]), np.array([s.dq for s in rows]),
        np.array([s.ddq for s in rows]),
        np.array([reference.odometry[m][0] for m in odoms]),
        np.array([reference.odometry[m][1] for m in odoms]))
    for k, m, match in zip(owners, odoms, _matches(node, np.array(owners), result)):
        if match:
            fits[k].append(m)
    return fits


@pytest.fixture(scope='module')
def node_order(node_run, reference, replayed):
    """
    Match every node sample with the odometry states around the replay's.

    First among -2 .. +4 odometry messages; a sample that none of these explains, among the
    next 200 (2 s): a node that fell far behind takes one queued message of each input in
    turn, and its odometry (a quarter of the joint states' rate) runs ahead.  The replay's
    own odometry is preferred, else the smallest match not before the previous sample's
    choice.
    """
    node = _node_arrays(node_run, replayed)
    present = node['present']
    n = len(reference.prepared)
    assert len(present) == n
    fits = _fitting_odometry(node, reference, np.flatnonzero(present), (-2, 5))
    far = _fitting_odometry(node, reference, [k for k in fits if not fits[k]], (5, 205))
    same = np.zeros(n, dtype=bool)
    chosen: List[Optional[int]] = []
    previous = -1
    for k, m0 in enumerate(reference.odom_index):
        if not present[k]:
            chosen.append(None)
            continue
        same[k] = m0 in fits[k]
        allowed = [m for m in sorted(fits[k] or far.get(k, [])) if m >= previous]
        pick = m0 if m0 in allowed else (allowed[0] if allowed else None)
        chosen.append(pick)
        previous = previous if pick is None else pick
    return NodeOrder(present, same, chosen)


def test_played_copy_keeps_the_bag_order(played_bag):
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        original = [(c.topic, bytes(d)) for c, _, d in reader.messages()]
    with AnyReader([played_bag], default_typestore=TYPESTORE) as reader:
        played = [(c.topic, bytes(d)) for c, _, d in reader.messages()]
    assert played == original


def _missing_rows_explained(node_run, replayed, node_order, reference) -> List[int]:
    """
    Return the replay rows the node did not give although its odometry was fresh enough.

    A node that fell behind takes one queued message of each input in turn, so that its
    odometry runs ahead of (or behind) the joint state it evaluates; beyond ``odom_timeout``
    it rightly gives no margin.  The odometry it had for a missing row lies between the ones
    that explain the nearest rows it gave before and after (stamps increase); all of these
    are searched within ±2 s (at rest, many odometry states give the same values).  A
    missing row is explained if one odometry state in that range is more than
    ``odom_timeout`` from its stamp.
    """
    node = _node_arrays(node_run, replayed)
    present = np.flatnonzero(node_order.present)
    missing = np.flatnonzero(~node_order.present)
    before = present[np.maximum(np.searchsorted(present, missing) - 1, 0)]
    after = present[np.minimum(np.searchsorted(present, missing), len(present) - 1)]
    fits = _fitting_odometry(node, reference, sorted(set(before) | set(after)), (-200, 201))
    stamps = np.array(reference.odom_stamps)
    unexplained = []
    for k, p, q in zip(missing, before, after):
        low, high = min(fits[p] + fits[q], default=0), max(fits[p] + fits[q], default=-1)
        ages = np.abs(reference.prepared[k].stamp - stamps[low:high + 1])
        if not (ages > reference.settings.odom_timeout).any():
            unexplained.append(int(k))
    return unexplained


def test_node_outputs_every_replay_sample_and_no_other(node_run, replayed, reference,
                                                       node_order):
    """
    Check that the node gives a margin for the replay's joint states, and for no other.

    Unless it fell behind (a loaded machine; nothing is lost, see the QoS overrides):
    - at the start: the replay's first margin is the first joint state after the second
      odometry (the first acceleration).  The node may take that odometry before the joint
      states queued ahead of it, and give the last of these (at most one odometry period:
      4 joint states) a margin too;
    - a joint state evaluated with an odometry more than ``odom_timeout`` away gets none
      (``_missing_rows_explained``).
    """
    messages = node_run.messages
    early = node_run.early
    if early:
        warnings.warn(f'the node fell behind at the start: {early} margin(s) before the '
                      "replay's first")
    assert early <= 4
    counts = {name: len(messages[name]) - early for name in CYCLE}
    stamps = list(replayed['time_text'])
    got = [_stamp_text(m) for m in messages['critical_axis']][early:]
    assert len(set(counts.values())) == 1, counts
    assert set(got) <= set(stamps) and got == sorted(got), (
        _input_counts(node_run), sorted(set(got) - set(stamps))[:10], node_run.log[-2000:])
    assert [_stamp_text(m) for m in messages['zmp']][early:] == got
    missing = int((~node_order.present).sum())
    if missing:
        warnings.warn(f'the node fell behind: no margin for {missing} of {len(stamps)} joint '
                      'states, their odometry more than odom_timeout away (each checked)')
    # Every sample is checked on its own; the bounds only catch a degenerate run.
    assert missing < 0.5 * len(stamps), (missing, node_run.log[-2000:])
    assert _missing_rows_explained(node_run, replayed, node_order, reference) == []
    # The node echoes the input stamps exactly (integer nanoseconds).
    with AnyReader([BAG], default_typestore=TYPESTORE) as reader:
        joints = [c for c in reader.connections if c.msgtype == JOINT_STATE]
        inputs = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in (
            reader.deserialize(d, c.msgtype) for c, _, d in reader.messages(connections=joints))}
    for name in ('critical_axis', 'zmp'):
        assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in messages[name]} <= inputs
    assert {m.header.frame_id for m in messages['critical_axis']} == {'base_link'}
    assert 'Traceback' not in node_run.log


def test_node_inputs_follow_the_qos_overrides(node_run):
    # DDS discovery does not carry the depth: only the reliability is seen from outside.
    assert {topic: [reliability for reliability, _ in infos]
            for topic, infos in node_run.input_qos.items()} == {
        'joint_states': [ReliabilityPolicy.RELIABLE], 'odom': [ReliabilityPolicy.RELIABLE]}


def test_node_received_every_input(node_run):
    counts = _input_counts(node_run)
    assert counts == {'joint_states: accepted': '2400', 'odom: accepted': '600'}


def test_node_margins_equal_the_replay(node_run, replayed, reference, node_order):
    node = _node_arrays(node_run, replayed)
    unexplained = [k for k, m in enumerate(node_order.chosen)
                   if m is None and node_order.present[k]]
    assert not unexplained, (
        f'{len(unexplained)} node samples match no odometry state, first at '
        f"{replayed['time_text'][unexplained[0]]}: node φ {node['margin'][unexplained[0]]}, "
        f"replay φ {replayed['margin'][unexplained[0]]}")
    same = node_order.same
    if not same.all():
        warnings.warn(f'the node fell behind: {int((~same).sum())} of {len(same)} samples '
                      'computed with another odometry than in bag order (each checked)')
    assert same.mean() > 0.25                # each of the others checked on its own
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
    present = node_order.present
    np.testing.assert_array_equal(node['margins'][present].min(axis=1), node['margin'][present])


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
    if node_order.same.all() and not node_run.early:      # and so none missing
        assert _published_transitions(node_run) == changes
        return
    # The node's margins differ on a few samples: its alarms must follow its own margins.
    settings = reference.settings
    monitor = AlarmMonitor(settings.warn, settings.critical, settings.hysteresis,
                           settings.min_dwell)
    axes = node_run.messages['critical_axis']
    stamps = [_stamp_text(m) for m in axes]
    levels = []
    for axis, msg in zip(axes, node_run.messages['margin']):
        monitor.update(stamp_to_seconds(axis.header.stamp), msg.data)
        levels.append(monitor.level.name)
    own = [(stamps[k], levels[k]) for k in range(len(levels))
           if k == 0 or levels[k] != levels[k - 1]]
    assert _published_transitions(node_run) == own
