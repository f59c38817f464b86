"""The ``tosm_check`` command and the core benchmark's output contract."""

import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from tosm_monitor.core.acceleration_limits import AccelerationLimits
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline.check import main, standard_cases
from tosm_monitor.resources import robot_config_path

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize('robot', ['reference_dual_arm', 'tiago_dual'])
def test_json_output_matches_core(robot, capsys):
    assert main(['--robot', robot, '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    model = RobotModel.load(robot_config_path(robot))
    evaluator = StabilityEvaluator(model)
    cases = standard_cases(model)
    assert [c['case'] for c in report['cases']] == [name for name, _ in cases]
    assert report['tom_norm'] == pytest.approx(evaluator.tom_norm, rel=1e-12)
    for printed, (_, state) in zip(report['cases'], cases):
        result = evaluator.evaluate(**state)
        np.testing.assert_allclose(printed['tom'], result.tom, rtol=1e-12, atol=1e-9)
        # The printed critical axis by its value ('home': two axes within 4e-12).
        assert result.margins[printed['critical_axis'] - 1] == pytest.approx(
            float(result.margin), abs=1e-12)
        assert printed['margin'] == pytest.approx(float(result.margin), abs=1e-12)


def test_table_output(capsys):
    assert main(['--posture', 'home']) == 0
    out = capsys.readouterr().out
    assert 'reference_dual_arm' in out and 'TOM_norm' in out
    assert out.count('critical axis') == 4          # four cases of one posture
    assert out.count('← critical') == 4


@pytest.mark.parametrize('args', [['--robot', 'no_such_robot'], ['--posture', 'nowhere']])
def test_errors_exit_2(args, capsys):
    assert main(args) == 2
    assert 'error' in capsys.readouterr().err


def test_limits_are_the_cores_admissible_accelerations(capsys, tmp_path):
    """``--limits``: every printed limit is AccelerationLimits' (R13); the figure is drawn."""
    figure = tmp_path / 'limits.png'
    assert main(['--robot', 'tiago_dual', '--json', '--limits', '0.2',
                 '--plot-limits', str(figure)]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    model = RobotModel.load(robot_config_path('tiago_dual'))
    limits = AccelerationLimits(StabilityEvaluator(model))
    for printed, (name, state) in zip(report['cases'], standard_cases(model)):
        admissible = limits.admissible_set(phi_min=0.2, **state)
        values = printed['limits']
        assert values['phi_min'] == 0.2
        assert values['accel.forward'] == pytest.approx(admissible.limit([1.0, 0.0, 0.0]))
        assert values['decel.forward'] == pytest.approx(admissible.limit([-1.0, 0.0, 0.0]))
        assert values['yaw.cw'] == pytest.approx(admissible.limit([0.0, 0.0, -1.0]))
        if 'braking' in name:
            braking = limits.braking(phi_min=0.2, **state)
            assert values['braking.time'] == pytest.approx(braking.time)
            assert values['admissible'] == float(admissible.contains(admissible.current))
    assert figure.stat().st_size > 10_000 and 'wrote' in captured.err
    assert main(['--posture', 'home', '--limits', '0.2']) == 0
    assert capsys.readouterr().out.count('admissible (φ_i ≥ 0.2)') == 4
    assert main(['--plot-limits', str(figure)]) == 2


def test_paper_form_only_changes_platform_motion_cases(capsys):
    assert main(['--json', '--posture', 'zero']) == 0
    full = json.loads(capsys.readouterr().out)['cases']
    assert main(['--json', '--posture', 'zero', '--paper-form']) == 0
    paper = json.loads(capsys.readouterr().out)['cases']
    for a, b in zip(full, paper):
        if 'braking' in a['case']:
            assert a['margin'] < b['margin']        # the platform's inertia tips it forward
        else:
            assert a['margin'] == pytest.approx(b['margin'], abs=1e-12)


def test_bench_prints_table_then_json():
    run = subprocess.run([sys.executable, str(ROOT / 'bench' / 'core.py'), '--states', '40',
                          '--repeats', '1'], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, timeout=300, check=True)
    lines = run.stdout.strip().splitlines()
    assert 'single [µs]' in run.stdout
    figures = json.loads(lines[-1])
    assert [r['robot'] for r in figures['results']] == ['reference_dual_arm', 'tiago_dual']
    for row in figures['results']:
        assert row['rnea_us'] > 0 and row['single_over_rnea'] > 0


def test_trajectory_files_are_checked_like_the_node(capsys, tmp_path):
    """``--trajectory``: YAML, CSV and a bag give check_plan's margins; exit 1 on critical."""
    import yaml
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    from tosm_monitor.core.plan_check import check_plan

    model = RobotModel.load(robot_config_path('tiago_dual'))
    evaluator = StabilityEvaluator(model)
    home, out = model.posture('home'), model.posture('reach_out')
    arm = [n for n in model.joint_names if n.startswith('arm_left')]
    columns = [model.joint_names.index(n) for n in arm]
    slow = check_plan(evaluator, arm, [0.0, 3.0], [home[columns], out[columns]],
                      current_q=home, critical=model.config.critical_threshold)
    plan = {'joint_names': arm, 'points': [
        {'time_from_start': 0.0, 'positions': home[columns].tolist()},
        {'time_from_start': 3.0, 'positions': out[columns].tolist()}]}
    (tmp_path / 'plan.yaml').write_text(yaml.safe_dump(plan))
    rows = ['time,' + ','.join(arm), '0.0,' + ','.join(map(repr, home[columns].tolist())),
            '3.0,' + ','.join(map(repr, out[columns].tolist()))]
    (tmp_path / 'plan.csv').write_text('\n'.join(rows) + '\n')
    typestore = get_typestore(Stores.ROS2_JAZZY)
    Trajectory = typestore.types['trajectory_msgs/msg/JointTrajectory']
    Point = typestore.types['trajectory_msgs/msg/JointTrajectoryPoint']
    Header = typestore.types['std_msgs/msg/Header']
    Time = typestore.types['builtin_interfaces/msg/Time']
    Duration = typestore.types['builtin_interfaces/msg/Duration']
    empty = np.zeros(0)
    msg = Trajectory(Header(Time(0, 0), ''), arm, [
        Point(home[columns], empty, empty, empty, Duration(0, 0)),
        Point(out[columns], empty, empty, empty, Duration(3, 0))])
    with Writer(tmp_path / 'bag', version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/arm_left_controller/joint_trajectory',
                                           'trajectory_msgs/msg/JointTrajectory',
                                           typestore=typestore)
        writer.write(connection, 1, typestore.serialize_cdr(msg, connection.msgtype))
    for name in ('plan.yaml', 'plan.csv', 'bag'):
        assert main(['--robot', 'tiago_dual', '--posture', 'home', '--json',
                     '--trajectory', str(tmp_path / name)]) == 0
        (printed,) = json.loads(capsys.readouterr().out)['plans']
        assert printed['margin'] == pytest.approx(slow.margin, abs=1e-12), name
        assert printed['critical_time'] is None and printed['duration'] == 3.0
    last = dict(plan['points'][1], time_from_start=0.3)
    fast = dict(plan, points=[dict(plan['points'][0]), last])
    (tmp_path / 'fast.yaml').write_text(yaml.safe_dump(fast))
    assert main(['--robot', 'tiago_dual', '--posture', 'home', '--payload', '2',
                 '--trajectory', str(tmp_path / 'fast.yaml')]) == 1
    assert 'reaches critical at' in capsys.readouterr().out
    (tmp_path / 'bad.yaml').write_text('just: text\n')
    assert main(['--trajectory', str(tmp_path / 'bad.yaml')]) == 2
