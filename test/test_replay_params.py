"""
The replay's parameters are the node's: one table, one validation, every setting stated.

``tosm_replay -p`` and ``--params-file`` values go through ``parameters.parameter_table`` and
``validate_parameters``: unknown names, wrong types and values out of range are refused before
any bag is read (exit 2, naming the parameter, the value and what is allowed); string
parameters take ``*`` as text.  Every summary states the settings its numbers depend on, an
auto-detected robot says what it assumed, and a joint that the config locks but the data move
is reported.
"""

from __future__ import annotations

from contextlib import redirect_stderr, redirect_stdout
import io
import json
from pathlib import Path
import re
from typing import Any, NamedTuple

from bag_helpers import (assert_summaries_equivalent, assert_timeseries_equivalent, BAGS, ROOT,
                         synthetic_records, write_bag)
import numpy as np
import pytest
from tosm_monitor.core.robot import load_robot_config
from tosm_monitor.monitor import StabilityMonitor
from tosm_monitor.offline import replay
from tosm_monitor.ros.parameters import (load_params_file, parameter_table, ParameterValueError,
                                         params_files, parse_override, QOS_OVERRIDES,
                                         section_applies, unused_params_files, validate_parameters)
import yaml

TIAGO_BAG = BAGS / 'tiago_reach_brake'          # the torso rises to 0.35 m in it
REFERENCE_BAG = BAGS / 'reference_joint_speed'
NOWHERE = Path('/nonexistent/never_read.mcap')   # a bag path that must not be reached


class Run(NamedTuple):
    code: int
    out: str
    err: str
    output: Path


def run_replay(output: Path, *args: Any) -> Run:
    """Run ``tosm_replay ARGS --output OUTPUT --quiet --no-plot`` in-process."""
    out, err = io.StringIO(), io.StringIO()
    argv = [str(a) for a in args] + ['--output', str(output), '--quiet', '--no-plot']
    with redirect_stdout(out), redirect_stderr(err):
        code = replay.main(argv)
    return Run(code, out.getvalue(), err.getvalue(), output)


def summary(run: Run, bag: str) -> dict:
    with open(run.output / bag / 'summary.json') as stream:
        return json.load(stream)


# -- refused before any bag is read -----------------------------------------------------------

@pytest.mark.parametrize('override, named, allowed', [
    ('cutof_hz:=5.0', 'cutof_hz', "unknown parameter (in -p); did you mean 'cutoff_hz'?"),
    ('payload.arm.mass:=1.0', 'payload.arm.mass', "arms with a payload: ['left', 'right']"),
    ('platform_inertia:=maybe', 'platform_inertia', 'expected a bool, got a string'),
    ('cutoff_hz:=5000.0', 'cutoff_hz', 'out of range: allowed a double in [0.1, 1000]'),
    ('cutoff_hz:=0.0', 'cutoff_hz', 'out of range: allowed a double in [0.1, 1000]'),
    ('cutoff_hz:=25', 'cutoff_hz', 'expected a double in [0.1, 1000], got an integer (write '
     '25.0'),
    ('max_gap:=.nan', 'max_gap', 'expected a finite value'),
    ('joint_state_topics:=joint_states', 'joint_state_topics',
     'expected a string array, got a string'),
    ('payload.left.com:=[0.0, 0.0]', 'payload.left.com', 'needs 3 finite values [m]'),
    ('payload.left.mass:=-1.0', 'payload.left.mass', 'out of range'),
    ('warn_threshold:=0.05', 'warn_threshold', 'must be above critical_threshold (0.1)'),
    ('hysteresis:=[1', 'hysteresis', 'not a YAML value'),
    ('estimator:=kalmann', 'estimator', "must be one of ['kalman', 'lowpass']"),
    ('kalman.joint_clock:=ntp', 'kalman.joint_clock', "must be one of ['estimated', 'stamps']"),
    ('kalman.joint_resolution:=0.0', 'kalman.joint_resolution', 'out of range'),
])
def test_bad_override_is_refused_before_any_bag(tmp_path, override, named, allowed):
    run = run_replay(tmp_path, NOWHERE, '-p', override)
    assert run.code == replay.EXIT_ERROR
    assert run.out == ''                           # nothing was scored, not even tried
    assert run.err.startswith(f'tosm_replay: configuration error: parameter {named} = ')
    assert allowed in run.err
    assert len(run.err.strip().splitlines()) == 1
    assert not (tmp_path / 'index.json').exists()


def test_bad_override_for_a_given_robot_names_its_arms(tmp_path):
    run = run_replay(tmp_path, NOWHERE, '--robot', 'tiago_dual', '-p', 'payload.torso.mass:=1.0')
    assert run.code == replay.EXIT_ERROR
    assert "arms with a payload: ['left', 'right']" in run.err


def test_bad_params_file_is_refused_naming_the_file(tmp_path):
    source = yaml.safe_load(open(ROOT / 'config' / 'params' / 'tiago_dual.yaml'))
    source['/**']['ros__parameters']['cutof_hz'] = 5.0
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump(source))
    run = run_replay(tmp_path / 'out', NOWHERE, '--params-file', path)
    assert run.code == replay.EXIT_ERROR
    assert f'cutof_hz = 5.0: unknown parameter (in {path})' in run.err
    source['/**']['ros__parameters'].pop('cutof_hz')
    source['/**']['ros__parameters']['cutoff_hz'] = 25    # the node refuses it too
    path.write_text(yaml.safe_dump(source))
    run = run_replay(tmp_path / 'out', NOWHERE, '--params-file', path)
    assert run.code == replay.EXIT_ERROR
    assert 'cutoff_hz = 25: expected a double in [0.1, 1000], got an integer' in run.err
    assert str(path) in run.err


def test_bundled_params_files_validate():
    for path in sorted((ROOT / 'config' / 'params').glob('*.yaml')):
        values = replay.load_params_file(path)
        config = load_robot_config(replay.robot_config_path(values['robot_config']))
        assert validate_parameters(values, parameter_table(config), str(path)) == values


def test_the_replay_accepts_and_ignores_the_nodes_qos_overrides():
    table = parameter_table(load_robot_config(replay.robot_config_path('tiago_dual')))
    values = {'warn_threshold': 0.4,
              'qos_overrides./joint_states.subscription.reliability': 'reliable'}
    assert validate_parameters(values, table) == {'warn_threshold': 0.4}


def test_the_node_and_the_replay_share_one_table():
    """The node declares exactly the table the replay checks, with its defaults."""
    import rclpy
    from rclpy.context import Context
    from tosm_monitor.ros.node import TosmMonitorNode

    config = load_robot_config(replay.robot_config_path('tiago_dual'))
    table = parameter_table(config)
    assert table['payload.left.mass'].default == config.arms[0].payload.mass
    assert table['warn_threshold'].default == config.warn_threshold
    context = Context()
    rclpy.init(args=[], context=context)
    try:
        node = TosmMonitorNode(context=context, parameter_overrides=[
            rclpy.parameter.Parameter('robot_config', value='tiago_dual')])
        try:
            declared = {p.name: p.value for p in
                        node.get_parameters(node.list_parameters([], 0).names)}
            descriptors = {name: node.describe_parameter(name) for name in table}
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    qos = {name for name in declared if name.startswith(QOS_OVERRIDES)}
    assert (set(declared) - {'use_sim_time', 'start_type_description_service', 'plan_topics'}
            - qos == set(table))
    assert 'qos_overrides./joint_states.subscription.reliability' in qos
    assert declared['robot_config'] == 'tiago_dual'
    for name, spec in table.items():
        if name != 'robot_config':
            assert declared[name] == spec.default, name
        assert descriptors[name].read_only == spec.read_only, name
        if spec.limits is not None:
            (low_high,) = (descriptors[name].integer_range if spec.type_name == 'integer'
                           else descriptors[name].floating_point_range)
            assert (low_high.from_value, low_high.to_value) == spec.limits, name


def test_string_parameters_take_star_as_text():
    table = parameter_table(None, ['left'])
    assert parse_override('odom_child_frame:=*', table) == ('odom_child_frame', '*')
    assert parse_override("odom_child_frame:='*'", table) == ('odom_child_frame', '*')
    assert parse_override('imu_frame:=base_imu_link', table) == ('imu_frame', 'base_imu_link')
    assert parse_override('cutoff_hz:=12.5', table) == ('cutoff_hz', 12.5)
    assert parse_override('joint_state_topics:=[a, b]', table) == (
        'joint_state_topics', ['a', 'b'])
    with pytest.raises(ParameterValueError, match='expected NAME:=VALUE'):
        parse_override('cutoff_hz=12.5', table)


def test_star_child_frame_scores_a_bag(tmp_path):
    run = run_replay(tmp_path, REFERENCE_BAG, '-p', 'odom_child_frame:=*')
    assert run.code == replay.EXIT_OK, run.err
    report = summary(run, 'reference_joint_speed')
    assert report['settings']['estimator']['odom_child_frame'] == '*'
    assert report['samples_evaluated'] > 0


# -- --paper-form -----------------------------------------------------------------------------

def test_paper_form_is_platform_inertia_false(tmp_path):
    default = run_replay(tmp_path / 'default', BAGS / 'reference_reach_brake')
    paper = run_replay(tmp_path / 'paper', BAGS / 'reference_reach_brake', '--paper-form')
    flag = run_replay(tmp_path / 'flag', BAGS / 'reference_reach_brake', '-p',
                      'platform_inertia:=false')
    reports = [summary(r, 'reference_reach_brake') for r in (default, paper, flag)]
    assert [r['settings']['platform_inertia'] for r in reports] == [True, False, False]
    assert reports[1]['min_margin'] == pytest.approx(reports[2]['min_margin'], abs=1e-12)
    # hard braking: the platform's own inertia matters (README R6)
    assert abs(reports[0]['min_margin'] - reports[1]['min_margin']) > 0.01
    assert '= robot' in paper.out and 'platform_inertia false' in paper.out
    contradiction = run_replay(tmp_path / 'x', NOWHERE, '--paper-form', '-p',
                               'platform_inertia:=true')
    assert contradiction.code == replay.EXIT_ERROR
    assert 'contradicts --paper-form' in contradiction.err


# -- nothing assumed in silence ---------------------------------------------------------------

def test_every_summary_states_its_settings(tmp_path):
    run = run_replay(tmp_path, TIAGO_BAG, '--robot', 'tiago_dual', '-p',
                     'payload.left.mass:=2.0', '-p', 'cutoff_hz:=12.0', '-p',
                     'estimator:=lowpass')
    report = summary(run, 'tiago_reach_brake')
    settings = report['settings']
    assert settings['robot_config'].endswith('config/robots/tiago_dual.yaml')
    assert settings['robot_from'] == '--robot'
    assert settings['payloads']['left'] == {'mass': 2.0, 'com': [0.0, 0.0, 0.0],
                                            'frame': 'hand_left_grasping_frame',
                                            'from': 'parameter'}
    assert settings['payloads']['right']['mass'] == 0.0
    assert settings['payloads']['right']['from'] == 'robot config'
    assert (settings['warn_threshold'], settings['critical_threshold']) == (0.3, 0.1)
    assert settings['platform_inertia'] is True
    assert settings['estimator']['cutoff_hz'] == 12.0
    assert settings['estimator']['max_gap'] == 0.1
    assert 'cutoff_hz' not in settings['defaults_used'] and 'max_gap' in settings['defaults_used']
    assert settings['estimator']['estimator'] == 'lowpass' and settings['smoother'] is False
    lines = run.out.splitlines()
    at = lines.index('settings of tiago_reach_brake:')
    robot_line, numbers_line = lines[at + 1:at + 3]
    assert robot_line.startswith('    = robot ') and 'tiago_dual.yaml (--robot)' in robot_line
    assert 'left 2 kg at hand_left_grasping_frame' in robot_line
    assert numbers_line.startswith('    = warn 0.3, critical 0.1; platform_inertia true')
    assert 'low-pass 12 Hz' in numbers_line
    assert not report['warnings']                  # robot given, nothing moved while locked


def test_auto_detected_robot_warns_with_its_assumptions(tmp_path):
    run = run_replay(tmp_path, TIAGO_BAG)
    report = summary(run, 'tiago_reach_brake')
    assert report['settings']['robot_from'] == 'auto-detected from the joint names'
    (warning,) = report['warnings']
    assert warning.startswith('robot auto-detected as tiago_dual')
    assert 'payload left 0 kg at hand_left_grasping_frame, right 0 kg' in warning
    warned = [line for line in run.out.splitlines() if line.startswith('    ! warning:')]
    assert len(warned) == 1 and 'auto-detected as tiago_dual' in warned[0]


def test_bundled_tiago_payload_is_at_the_grasping_frame():
    config = load_robot_config(replay.robot_config_path('tiago_dual'))
    assert [arm.end_effector for arm in config.arms] == ['hand_left_grasping_frame',
                                                         'hand_right_grasping_frame']
    text = (ROOT / 'config' / 'robots' / 'tiago_dual.yaml').read_text()
    assert 'where an object held in the hand has its centre of' in text


def _tiago_without_torso(tmp_path: Path) -> Path:
    """TIAGo++ config whose torso is left out of the monitored joints (locked at 0 m)."""
    data = yaml.safe_load((ROOT / 'config' / 'robots' / 'tiago_dual.yaml').read_text())
    robot = data['robot']
    robot['urdf'] = str(load_robot_config(replay.robot_config_path('tiago_dual')).urdf_path)
    robot['extra_joints'] = []
    for posture in robot['reference_postures'].values():
        posture.pop('torso_lift_joint', None)
    path = tmp_path / 'tiago_no_torso.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_locked_joint_that_moves_is_reported(tmp_path):
    config = _tiago_without_torso(tmp_path)
    run = run_replay(tmp_path / 'out', TIAGO_BAG, '--robot', config)
    report = summary(run, 'tiago_reach_brake')
    moved = report['locked_joints_moved']
    assert list(moved) == ['torso_lift_joint']
    torso = moved['torso_lift_joint']
    assert torso['lock_value'] == 0.0 and torso['unit'] == 'm'
    assert torso['max_deviation'] == pytest.approx(0.35, abs=1e-9)   # the bag's highest torso
    assert 0.0 < torso['tolerance'] < 0.05
    assert torso['samples'] > 0
    assert torso['moment_bound_of_tom_norm'] > 0.05
    warned = [line for line in run.out.splitlines() if 'torso_lift_joint is locked' in line]
    assert len(warned) == 1 and warned[0].startswith('    ! warning:')
    assert re.search(r'up to 0\.35 m from there', warned[0])
    # the bundled config monitors the torso: nothing is reported
    run = run_replay(tmp_path / 'bundled', TIAGO_BAG, '--robot', 'tiago_dual')
    assert summary(run, 'tiago_reach_brake')['locked_joints_moved'] == {}


def test_wheels_turning_are_not_reported():
    """Joints whose motion cannot change a margin (wheels on their axles) have sensitivity 0."""
    model = replay.RobotModel.load(replay.robot_config_path('tiago_dual'))
    sensitivity = {joint.name: joint.sensitivity for joint in model.locked_joints}
    assert sensitivity['wheel_left_joint'] == 0.0 and sensitivity['wheel_right_joint'] == 0.0
    assert sensitivity['caster_front_left_2_joint'] == 0.0          # the caster wheel
    assert sensitivity['caster_front_left_1_joint'] > 1.0           # swivel moves a contact
    assert sensitivity['head_1_joint'] > 0.0
    assert all(np.isfinite(list(sensitivity.values())))


def test_kalman_settings_are_stated(tmp_path):
    """The default estimator: every noise and tuning value in the summary and the terminal."""
    run = run_replay(tmp_path, TIAGO_BAG, '--robot', 'tiago_dual', '-p',
                     'kalman.imu_accel_noise:=0.05')
    settings = summary(run, 'tiago_reach_brake')['settings']
    estimator = settings['estimator']
    assert estimator['estimator'] == 'kalman' and 'cutoff_hz' not in estimator
    assert estimator['kalman.imu_accel_noise'] == 0.05
    assert estimator['kalman.joint_resolution'] == pytest.approx(2 * np.pi / 2 ** 19)
    assert estimator['prediction_horizon'] == 0.2
    assert 'kalman.imu_accel_noise' not in settings['defaults_used']
    assert 'kalman.joint_snap_psd' in settings['defaults_used']
    assert 'Kalman (joint clock estimated, prediction 0.2 s)' in run.out
    smoothed = run_replay(tmp_path / 'smoothed', TIAGO_BAG, '--robot', 'tiago_dual', '--smoother')
    assert summary(smoothed, 'tiago_reach_brake')['settings']['smoother'] is True
    assert "RTS smoother (post-analysis, not the node's computation)" in smoothed.out
    refused = run_replay(tmp_path / 'x', NOWHERE, '--smoother', '-p', 'estimator:=lowpass')
    assert refused.code == replay.EXIT_ERROR and 'needs the Kalman estimator' in refused.err


def test_the_smoother_streams_a_long_bag(tmp_path, monkeypatch):
    """
    --smoother in bounded memory: each chunk gives its states but the last lookahead's.

    A 40 s bag cut every 400 joint states (SMOOTHER_LOOKAHEAD, 20 s, held back from each)
    gives the summary, coverage and time series of one pass over the whole bag.
    """
    bag = write_bag(tmp_path / 'long', synthetic_records(count=4000, speed=0.05))
    given = []
    resolve = StabilityMonitor.resolve

    def counted(self, final=True):
        batch = resolve(self, final)
        given.append(len(batch))
        return batch
    monkeypatch.setattr(StabilityMonitor, 'resolve', counted)
    runs, calls = {}, {}
    for chunk in (10 ** 9, 400):
        monkeypatch.setattr(replay, '_CHUNK', chunk)
        given.clear()
        runs[chunk] = run_replay(tmp_path / f'out_{chunk}', bag, '--robot', 'reference_dual_arm',
                                 '--smoother')
        calls[chunk] = list(given)
    whole, cut = runs[10 ** 9], runs[400]
    assert calls[10 ** 9] == [summary(whole, 'long')['samples_evaluated']] and whole.code == 0
    assert len(calls[400]) == 11 and calls[400][0] == 0 and max(calls[400][:-1]) <= 400
    assert sum(calls[400][:-1]) >= 1200                      # given before the end
    assert calls[400][-1] <= 400 + 20 * 100 + 1               # the last chunk and lookahead
    assert cut.code == whole.code
    assert summary(cut, 'long')['coverage'] == summary(whole, 'long')['coverage']
    assert_summaries_equivalent(summary(cut, 'long'), summary(whole, 'long'))
    assert_timeseries_equivalent(cut.output / 'long' / 'timeseries.csv',
                                 whole.output / 'long' / 'timeseries.csv')


def test_a_vibrating_imu_is_reported(tmp_path):
    """The IMU's noise as its samples show it, in the summary; a warning beyond 3× configured."""
    import bag_helpers as bags
    names = tuple(bags.robot_model().joint_names)
    home = bags.robot_model().posture('home')
    rng = np.random.default_rng(0)
    records = []
    for k in range(300):
        ns = 100 * 10 ** 9 + k * 5_000_000
        records.append(bags.Record('/joint_states', ns, bags.joint_state(
            ns, names, home, np.zeros(len(names)))))
        if k % 2 == 0:
            records.append(bags.Record('/odom', ns, bags.odometry(ns)))
        shake = 0.2 * rng.normal(size=2)                   # 10× the configured 0.02 m/s²
        records.append(bags.Record('/imu', ns, bags.imu(ns, (shake[0], shake[1], 9.81))))
    bag = bags.write_bag(tmp_path / 'shaking', records, {
        '/joint_states': bags.JOINT_STATE, '/odom': bags.ODOMETRY, '/imu': 'sensor_msgs/msg/Imu'})
    run = run_replay(tmp_path / 'out', bag, '--robot', 'reference_dual_arm', '-p',
                     'use_imu:=true', '-p', 'imu_topic:=/imu', '--no-plot')
    s = summary(run, 'shaking')
    noise = s['imu_noise']
    assert 0.1 < noise['accel_sigma'] < 0.3 and noise['accel_configured'] == 0.02
    assert noise['vibration'] is True
    assert any('IMU is noisier than configured' in w for w in s['warnings'])
    assert 'IMU is noisier than configured' in run.out + run.err
    quiet = run_replay(tmp_path / 'out_lowpass', bag, '--robot', 'reference_dual_arm', '-p',
                       'use_imu:=true', '-p', 'imu_topic:=/imu', '-p', 'estimator:=lowpass',
                       '--no-plot')
    assert summary(quiet, 'shaking')['imu_noise'] is None     # the low-pass filter has none


def test_the_joints_measured_position_noise_is_in_the_summary(tmp_path):
    """Exact positions: measured far below the configured encoder, weighed so; or not at all."""
    import bag_helpers as bags
    model = bags.robot_model()
    names, home = tuple(model.joint_names), model.posture('home')
    omega = 0.5 + 0.05 * np.arange(len(names))
    records = []
    for k in range(600):
        ns = 100 * 10 ** 9 + k * 2_000_000
        t = k * 0.002
        records.append(bags.Record('/joint_states', ns, bags.joint_state(
            ns, names, home + 0.1 * np.sin(omega * t), 0.1 * omega * np.cos(omega * t))))
        if k % 10 == 0:
            records.append(bags.Record('/odom', ns, bags.odometry(ns)))
    bag = bags.write_bag(tmp_path / 'exact', records)
    configured = 2 * np.pi / 2 ** 19 / np.sqrt(12.0)
    run = run_replay(tmp_path / 'out', bag, '--robot', 'reference_dual_arm', '--no-plot')
    noise = summary(run, 'exact')['joint_noise']['revolute']
    assert noise['configured'] == pytest.approx(configured)
    assert noise['measured'] < 0.01 * configured
    assert noise['used'] == pytest.approx(configured / 64)
    assert f'revolute joint positions weighed as σ_q {configured / 64:.2g} rad' in run.out
    told = run_replay(tmp_path / 'told', bag, '--robot', 'reference_dual_arm', '--no-plot',
                      '-p', 'kalman.joint_noise_window:=0')
    s = summary(told, 'exact')
    assert s['joint_noise'] is None and 'weighed as' not in told.out
    assert s['settings']['estimator']['kalman.joint_noise_window'] == 0


@pytest.mark.parametrize('key, node, applies', [
    ('/**', '/robot1/tosm_monitor', True), ('tosm_monitor', '/tosm_monitor', True),
    ('tosm_monitor', '/robot1/tosm_monitor', False),
    ('/**/tosm_monitor', '/a/b/tosm_monitor', True),
    ('/**/tosm_monitor', '/robot1/my_monitor', False), ('/robot1/*', '/robot1/my_monitor', True),
    ('/robot1/*', '/robot2/my_monitor', False), ('/robot1/tosm_*', '/robot1/tosm_monitor', True),
])
def test_params_file_sections_apply_by_rcl_rules(key, node, applies):
    assert section_applies(key, node) is applies


def test_params_files_that_give_the_node_nothing_are_found(tmp_path):
    keyed = tmp_path / 'keyed.yaml'
    keyed.write_text('tosm_monitor:\n  ros__parameters: {cutoff_hz: 5.0}\n')
    wild = tmp_path / 'wild.yaml'
    wild.write_text('/**/tosm_monitor:\n  ros__parameters: {cutoff_hz: 5.0}\n')
    argv = ['node', '--ros-args', '--params-file', str(keyed), '--params-file', str(wild),
            '--', '--params-file', 'not_a_ros_argument.yaml']
    assert params_files(argv) == [str(keyed), str(wild)]
    assert unused_params_files(argv, '/robot1/tosm_monitor') == [(str(keyed), ['tosm_monitor'])]
    assert unused_params_files(argv, '/tosm_monitor') == []
    assert load_params_file(wild) == {'cutoff_hz': 5.0}        # the replay reads it as rcl does
