"""
``tosm_monitor_lifecycle_node``: the monitor as a managed node, over DDS in its own process.

A probe drives the lifecycle services (``~/change_state``, ``~/get_state``) and checks at
every state what the node offers: unconfigured, no parameters of the robot and no topics;
configured (inactive), the robot's parameters but still no input taken and no output;
active, margins equal to the core's; deactivated, a STALE alarm naming the transition and no
margin from the inputs that keep coming; active again, margins again; cleaned up and
configured again, and the shutdown transition. A robot model that cannot be loaded fails
*configure*, and a live-view port that is taken fails *activate*: logged with the cause, the
transition undone, the node alive.
"""

from __future__ import annotations

import socket
import sys

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from node_helpers import expected_result, joint_names, joint_state, key, odometry, Probe
from node_helpers import RELIABLE, tick
import numpy as np
import pytest
from rcl_interfaces.srv import ListParameters
from test_node import _process_and_probe, PARAMS
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.resources import robot_config_path

NODE = '/tosm_monitor'
NAMES = joint_names()
DQ = np.linspace(-0.3, 0.3, len(NAMES))
LIFECYCLE = ['-c', 'import sys; from tosm_monitor.ros.node import main_lifecycle; '
             'sys.exit(main_lifecycle())']


class _Lifecycle:
    """Service clients of the managed node's lifecycle and parameter services."""

    def __init__(self, probe: Probe):
        self.probe = probe
        node = probe.probe
        self.change = node.create_client(ChangeState, f'{NODE}/change_state')
        self.get = node.create_client(GetState, f'{NODE}/get_state')
        self.list = node.create_client(ListParameters, f'{NODE}/list_parameters')
        assert probe.spin_until(lambda: all(c.service_is_ready() for c in
                                            (self.change, self.get, self.list)), 30.0)

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.probe.spin_until(future.done, 20.0), 'no answer'
        return future.result()

    def state(self) -> int:
        return self._call(self.get, GetState.Request()).current_state.id

    def transition(self, transition_id: int) -> bool:
        request = ChangeState.Request()
        request.transition.id = transition_id
        return self._call(self.change, request).success

    def parameters(self):
        return set(self._call(self.list, ListParameters.Request()).result.names)


def _publishers(probe: Probe, topic: str) -> int:
    return len([e for e in probe.probe.get_publishers_info_by_topic(topic)
                if e.node_name == 'tosm_monitor'])


def _subscribers(probe: Probe, topic: str) -> int:
    return len([e for e in probe.probe.get_subscriptions_info_by_topic(topic)
                if e.node_name == 'tosm_monitor'])


def _stream(probe: Probe, ticks, q) -> None:
    for k in ticks:
        probe.publishers['odom'].publish(odometry(tick(k)))
        probe.publishers['joint_states'].publish(joint_state(tick(k), NAMES, q, DQ))
        probe.spin_for(0.01)


def test_lifecycle_transitions_create_and_destroy_the_monitor(tmp_path):
    with _process_and_probe([sys.executable, *LIFECYCLE, '--ros-args', '--params-file',
                             str(PARAMS / 'reference_dual_arm.yaml'), '-p', 'estimator:=lowpass',
                             '-p', 'stale_timeout:=0.5'], tmp_path, 'managed',
                            connect=False) as (_, probe):
        life = _Lifecycle(probe)
        home = RobotModel.load(robot_config_path('reference_dual_arm')).posture('home')
        # unconfigured: the lifecycle services only
        assert life.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert 'warn_threshold' not in life.parameters()
        assert _publishers(probe, f'{NODE}/margin') == 0
        assert _subscribers(probe, '/joint_states') == 0

        # configured: the robot's parameters, still nothing taken or published
        assert life.transition(Transition.TRANSITION_CONFIGURE)
        assert life.state() == State.PRIMARY_STATE_INACTIVE
        assert {'warn_threshold', 'payload.left.mass', 'robot_config'} <= life.parameters()
        probe.spin_for(0.3)
        assert _publishers(probe, f'{NODE}/margin') == 0
        assert _subscribers(probe, '/joint_states') == 0

        # active: margins, the core's
        assert life.transition(Transition.TRANSITION_ACTIVATE)
        assert life.state() == State.PRIMARY_STATE_ACTIVE
        probe.wait_connected(timeout=30.0)
        k = 0
        while not probe.zmp:
            assert k < 300, 'no margin'
            _stream(probe, [k], home)
            k += 1
        _stream(probe, range(k, k + 10), home)
        assert probe.spin_until(lambda: key(probe.zmp[-1].header.stamp) == tick(k + 9))
        assert probe.margins[-1] == pytest.approx(float(expected_result(home, DQ).margin),
                                                  rel=1e-12, abs=1e-12)
        probe.wait_status('alarm', lambda s: s.values['alarm'] == 'OK')
        k += 10

        # deactivated: STALE naming the transition, then no input taken, no output
        alarms = len(probe.alarms)
        assert life.transition(Transition.TRANSITION_DEACTIVATE)
        assert life.state() == State.PRIMARY_STATE_INACTIVE
        probe.wait_status('alarm', lambda s: s.values['alarm'] == 'STALE'
                          and 'deactivated' in s.message, after=alarms)
        assert probe.spin_until(lambda: _subscribers(probe, '/joint_states') == 0
                                and _publishers(probe, f'{NODE}/margin') == 0)
        outputs = len(probe.zmp)
        _stream(probe, range(k, k + 20), home)
        probe.spin_for(0.2)
        assert len(probe.zmp) == outputs
        k += 20

        # active again: margins again
        assert life.transition(Transition.TRANSITION_ACTIVATE)
        probe.wait_connected(timeout=30.0)
        start = k
        while not probe.zmp or key(probe.zmp[-1].header.stamp) < tick(start):
            assert k < start + 300, 'no margin after re-activation'
            _stream(probe, [k], home)
            k += 1

        # an inactive node's latched alarm tells a late subscriber why it is STALE
        assert life.transition(Transition.TRANSITION_DEACTIVATE)
        late = Probe(qos=RELIABLE, context=probe.context)
        try:
            late.wait_status('alarm', lambda s: s.values['alarm'] == 'STALE'
                             and 'deactivated' in s.message, timeout=20.0)
        finally:
            late.probe.destroy_node()
        # cleaned up, configured again, then the shutdown transition from the active state
        assert life.transition(Transition.TRANSITION_CLEANUP)
        assert life.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert probe.spin_until(lambda: _publishers(probe, f'{NODE}/alarm') == 0)
        assert life.transition(Transition.TRANSITION_CONFIGURE)
        assert life.transition(Transition.TRANSITION_ACTIVATE)
        assert life.state() == State.PRIMARY_STATE_ACTIVE
        alarms = len(probe.alarms)
        assert life.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert life.state() == State.PRIMARY_STATE_FINALIZED
        assert probe.spin_until(lambda: _subscribers(probe, '/joint_states') == 0
                                and _publishers(probe, f'{NODE}/alarm') == 0)
        assert any('shutting down' in s.message for s in probe.alarms[alarms:])


def test_a_robot_model_that_cannot_be_loaded_fails_configure(tmp_path):
    with _process_and_probe([sys.executable, *LIFECYCLE, '--ros-args', '-p',
                             'robot_config:=no_such_robot'], tmp_path, 'bad',
                            connect=False) as (process, probe):
        life = _Lifecycle(probe)
        assert not life.transition(Transition.TRANSITION_CONFIGURE)
        assert life.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert process.poll() is None                 # alive, still managed
    stderr = (tmp_path / 'bad.stderr').read_text()
    assert 'configure failed: ' in stderr and 'no_such_robot' in stderr


def test_an_activation_that_fails_is_undone(tmp_path):
    """The --foxglove port is taken: activate fails, nothing of it is left, the node lives."""
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        with _process_and_probe([sys.executable, *LIFECYCLE, '--foxglove', str(port),
                                 '--foxglove-host', '127.0.0.1', '--ros-args',
                                 '--params-file', str(PARAMS / 'reference_dual_arm.yaml')],
                                tmp_path, 'port', connect=False) as (process, probe):
            life = _Lifecycle(probe)
            assert life.transition(Transition.TRANSITION_CONFIGURE)
            assert not life.transition(Transition.TRANSITION_ACTIVATE)
            assert life.state() == State.PRIMARY_STATE_INACTIVE
            probe.spin_for(0.5)
            assert _subscribers(probe, '/joint_states') == 0
            assert _publishers(probe, f'{NODE}/margin') == 0
            probe.wait_status('alarm', lambda s: s.values['alarm'] == 'STALE'
                              and 'activation failed' in s.message)
            assert process.poll() is None
    stderr = (tmp_path / 'port.stderr').read_text()
    assert f'activate failed: --foxglove: cannot serve on 127.0.0.1:{port}' in stderr
