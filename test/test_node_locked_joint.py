"""
The node says when the data move a joint that the robot config locks (over real DDS).

A reference robot whose left elbow is left out of the monitored joints (locked at 0.3 rad):
JointStates that report it at its lock value change nothing; reported 0.5 rad away, the
stability alarm is untouched (the margin is computed as configured) but ``/diagnostics`` goes
WARN naming the joint and its deviation, and OK again once the joint is back.
"""

from __future__ import annotations

from pathlib import Path

from node_helpers import Harness, joint_names, joint_state, odometry, tick
import pytest
from tosm_monitor.core.robot import load_robot_config
from tosm_monitor.resources import robot_config_path
import yaml

LOCKED = 'left_elbow_joint'
LOCK_VALUE = 0.3


@pytest.fixture
def config(tmp_path) -> Path:
    source = load_robot_config(robot_config_path('reference_dual_arm'))
    data = yaml.safe_load(Path(source.source).read_text())
    robot = data['robot']
    robot['urdf'] = str(source.urdf_path)
    robot['arms'][0]['joints'].remove(LOCKED)
    robot['locked_joints'] = {LOCKED: LOCK_VALUE}
    for posture in robot['reference_postures'].values():
        posture.pop(LOCKED, None)
    path = tmp_path / 'reference_wrist_locked.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def test_locked_joint_moved_is_a_diagnostics_warn(config):
    h = Harness({'robot_config': str(config)})
    try:
        monitored = list(h.node.robot.joint_names)
        assert LOCKED not in monitored
        names = monitored + [LOCKED]
        q = [0.0] * len(monitored)

        def send(k: int, wrist: float) -> bool:
            h.send('odom', odometry(tick(k)))
            return h.send_joints(joint_state(tick(k), names, q + [wrist]))

        for k in range(5):                       # at the lock value: nothing to report
            send(k, LOCK_VALUE + 1e-4)
        ok = h.wait_status('diagnostics', lambda s: s.level == b'\x00', after=len(h.diagnostics))
        assert LOCKED not in ok.message
        assert h.node.monitor.locked_motion == {}
        margin = float(h.node.monitor.last_output.result.margin)

        for k in range(5, 10):                   # 0.5 rad away from it
            assert send(k, LOCK_VALUE + 0.5)
        # the WARN that has counted all five: one built by a diagnostics tick that ran
        # between two of the five sends can still arrive after the last (in-process executor)
        beyond = f'locked joint {LOCKED}: joint states beyond'
        warn = h.wait_status('diagnostics', lambda s: s.level == b'\x01'
                             and int(s.values.get(beyond, 0)) >= 5, after=len(h.diagnostics))
        assert f'locked joint {LOCKED} is +0.5 rad from its lock value 0.3' in warn.message
        assert 'reference_wrist_locked.yaml' in warn.message
        assert float(warn.values[f'locked joint {LOCKED}: deviation [rad]']) == \
            pytest.approx(0.5, abs=1e-3)
        assert int(warn.values[beyond]) == 5
        # the margin is still computed with the joint where the config locks it
        assert float(h.node.monitor.last_output.result.margin) == pytest.approx(margin,
                                                                                abs=1e-9)
        assert h.node.monitor.last_output.level.name == 'OK'

        for k in range(10, 15):                  # back: OK again, the record is kept
            send(k, LOCK_VALUE)
        back = h.wait_status('diagnostics', lambda s: s.level == b'\x00',
                             after=len(h.diagnostics))
        assert float(back.values[f'locked joint {LOCKED}: max deviation [rad]']) == \
            pytest.approx(0.5, abs=1e-3)
        assert joint_names()                     # the bundled robot is untouched
    finally:
        h.close()
