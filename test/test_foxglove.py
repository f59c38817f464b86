"""
Foxglove: the installed layout, against the scored bag; and the node's live view.

The layout file is what ``scripts/make_foxglove_layout.py`` writes.  Every topic it names is
in the scored bag of ``tosm_replay --write-bag`` with a type its panel draws, and every
message path it plots resolves, on the bag's messages, to the value it says (``~/state``'s
``position[k]`` is the value named ``margin``, ``warn_threshold`` ...).  The live view
(``tosm_monitor_node --foxglove PORT``, in its own process) is read by a plain WebSocket
client speaking the Foxglove protocol: it advertises the node's topics with their ROS 2
schemas, and the CDR messages it sends decode to the core's margins.
"""

from __future__ import annotations

import json
from pathlib import Path
import re
import socket
import sys
import time

from bag_helpers import BAGS, TYPESTORE
from node_helpers import expected_result, joint_names, joint_state, odometry, tick
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from test_node import _launch, _process_and_probe, PARAMS
from test_replay import run_replay
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.resources import robot_config_path
from tosm_monitor.ros import outputs
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = ROOT / 'config' / 'foxglove' / 'tosm_monitor.json'
sys.path.insert(0, str(ROOT / 'scripts'))
from make_foxglove_layout import layout_text  # noqa: E402, I100, I202

# What each panel type can draw (message types of its topics).
DRAWS = {'ThreeDee': {'visualization_msgs/msg/Marker', 'visualization_msgs/msg/MarkerArray'},
         'DiagnosticsSummary': {'diagnostic_msgs/msg/DiagnosticArray'}}


def _panels(node):
    """Yield every panel of a layout's content tree."""
    if node.get('type') == 'panel':
        yield node
    for item in node.get('items', []):
        yield from _panels(item['content'])


def _resolve(message, path: str):
    """Return the value a Foxglove message path (``.a[0].b``) names in ``message``."""
    value = message
    for field, index in re.findall(r'\.(\w+)(?:\[(\d+)\])?', path):
        value = getattr(value, field)
        if index:
            value = value[int(index)]
    return value


def test_the_layout_file_is_what_the_script_writes():
    assert LAYOUT.read_text() == layout_text()


@pytest.fixture(scope='module')
def scored(tmp_path_factory):
    """Topic -> (type, first messages) of the scored sample bag."""
    out = tmp_path_factory.mktemp('scored')
    bag = BAGS / 'reference_reach_brake'
    run_replay(out, bag, '--write-bag')
    found = {}
    with AnyReader([out / bag.name / 'scored'], default_typestore=TYPESTORE) as reader:
        for connection, _, data in reader.messages():
            entry = found.setdefault(connection.topic, (connection.msgtype, []))
            if len(entry[1]) < 50:
                entry[1].append(reader.deserialize(data, connection.msgtype))
    return found


def test_every_topic_and_path_of_the_layout_is_in_the_scored_bag(scored):
    layout = json.loads(LAYOUT.read_text())
    panels = {p['panelType']: p for p in _panels(layout['content'])}
    assert set(panels) == {'ThreeDee', 'Plot', 'Indicator', 'DiagnosticsSummary'}
    # the 3D scene and the diagnostics panel: their topics, of types they draw
    topics = dict.fromkeys(panels['ThreeDee']['config']['topics'], 'ThreeDee')
    topics[panels['DiagnosticsSummary']['config']['topicToRender']] = 'DiagnosticsSummary'
    assert set(topics) == {'/tosm_monitor/markers', '/tosm_monitor/critical_axis',
                           '/diagnostics'}
    for topic, panel in topics.items():
        assert topic in scored, topic
        assert scored[topic][0] in DRAWS[panel], topic
    assert panels['ThreeDee']['config']['followTf'] == 'base_link'
    # the plotted and indicated paths resolve on the bag's messages, to what they say
    paths = [(s['label'], s['value']) for s in panels['Plot']['config']['paths']]
    paths.append(('alarm', panels['Indicator']['config']['path']))
    names = {'φ': 'margin', 'φ(h) predicted': 'predicted.margin', 'warn': 'warn_threshold',
             'critical': 'critical_threshold'}
    for label, path in paths:
        topic = next(t for t in sorted(scored, key=len, reverse=True) if path.startswith(t))
        _, messages = scored[topic]
        values = [_resolve(m, path[len(topic):]) for m in messages]
        assert all(isinstance(v, (int, float)) for v in values), path
        if label in names:
            assert topic == '/tosm_monitor/state'
            k = int(re.search(r'position\[(\d+)\]', path).group(1))
            assert all(m.name[k] == names[label] for m in messages), path
        else:
            assert topic == '/tosm_monitor/alarm' and set(values) <= {0, 1, 2, 3}
    levels = {r['rawValue']: r['label'] for r in panels['Indicator']['config']['rules']}
    assert [levels[v] for v in '0123'] == ['OK', 'WARN', 'CRITICAL', 'STALE (no fresh margin)']
    # the plot's thresholds are the bag's
    state = scored['/tosm_monitor/state'][1][0]
    values = dict(zip(state.name, state.position))
    assert (values['warn_threshold'], values['critical_threshold']) == (0.3, 0.1)


def test_live_view_serves_the_outputs_over_the_foxglove_protocol(tmp_path):
    names = joint_names()
    home = RobotModel.load(robot_config_path('reference_dual_arm')).posture('home')
    dq = np.linspace(-0.3, 0.3, len(names))
    with _process_and_probe([sys.executable, '-m', 'tosm_monitor.ros.node', '--foxglove', '0',
                             '--foxglove-host', '127.0.0.1', '--ros-args', '--params-file',
                             str(PARAMS / 'reference_dual_arm.yaml'), '-p', 'estimator:=lowpass',
                             '-p', 'diagnostics_period:=0.2'], tmp_path, 'live') as (_, probe):
        deadline = time.monotonic() + 20.0
        found = None
        while found is None:                 # port 0: the one the server took, from its log
            assert time.monotonic() < deadline, 'no live view'
            found = re.search(r'Foxglove live view on ws://127\.0\.0\.1:(\d+)',
                              (tmp_path / 'live.stderr').read_text())
            time.sleep(0.1)
        port = int(found.group(1))
        with connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'],
                     open_timeout=10) as client:
            channels = {}
            while not {'/tosm_monitor/state', '/tosm_monitor/alarm',
                       '/diagnostics'} <= set(channels):
                message = json.loads(client.recv(timeout=10))
                if message['op'] == 'advertise':
                    channels.update({c['topic']: c for c in message['channels']})
            assert set(channels) == {
                '/tosm_monitor/' + name if not name.startswith('/') else name
                for name in ('state', 'margin', 'axis_margins', 'tip_over_moments',
                             'critical_axis', 'zmp', 'predicted_margin', 'time_to_critical',
                             'alarm', 'markers', '/diagnostics')}
            wanted = ('/tosm_monitor/state', '/tosm_monitor/alarm', '/diagnostics')
            for topic in wanted:
                channel = channels[topic]
                assert channel['encoding'] == 'cdr'
                assert channel['schemaEncoding'] == 'ros2msg'
                TYPESTORE.generate_msgdef(channel['schemaName'], ros_version=2)
            client.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                {'id': k, 'channelId': channels[t]['id']} for k, t in enumerate(wanted)]}))
            # the subscriptions are taken once a /diagnostics message (every 0.2 s) comes
            while not (isinstance(frame := client.recv(timeout=10), bytes) and frame[0] == 1
                       and int.from_bytes(frame[1:5], 'little') == 2):
                pass
            for k in range(60):
                probe.publishers['odom'].publish(odometry(tick(k)))
                probe.publishers['joint_states'].publish(joint_state(tick(k), names, home, dq))
                probe.spin_for(0.01)
            received = {t: [] for t in wanted}
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and not (
                    len(received[wanted[0]]) >= 50 and received[wanted[1]]
                    and received[wanted[2]]):
                frame = client.recv(timeout=10)
                if isinstance(frame, str) or frame[0] != 1:
                    continue                 # JSON ops, and binary ops other than message data
                subscription = int.from_bytes(frame[1:5], 'little')
                topic = wanted[subscription]
                received[topic].append(TYPESTORE.deserialize_cdr(
                    bytes(frame[13:]), channels[topic]['schemaName']))
    states = received['/tosm_monitor/state']
    assert len(states) >= 50
    margin = float(expected_result(home, dq).margin)
    for state in states:
        assert list(state.name) == outputs.state_names(4)
        assert state.position[1] == pytest.approx(margin, rel=1e-12, abs=1e-12)
    assert received['/tosm_monitor/alarm'][-1].status[0].name == 'tosm_monitor: tip-over alarm'
    assert received['/diagnostics'][-1].status[0].name == 'tosm_monitor: tip-over stability'


def test_a_live_view_that_cannot_listen_is_a_configuration_error(tmp_path):
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        process = _launch([sys.executable, '-m', 'tosm_monitor.ros.node', '--foxglove', str(port),
                           '--foxglove-host', '127.0.0.1', '--ros-args', '--params-file',
                           str(PARAMS / 'reference_dual_arm.yaml')], tmp_path, 'taken')
        code = process.wait(timeout=60)
    stderr = (tmp_path / 'taken.stderr').read_text()
    assert code == 2, stderr
    assert f'--foxglove: cannot serve on 127.0.0.1:{port}' in stderr
    assert 'Traceback' not in stderr
