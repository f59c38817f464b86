"""
``tosm_config init``: robot configurations drafted from URDFs.

The drafts of the bundled robots' URDFs must reproduce the bundled configurations (arms,
monitored joints, support polygon, tip-over moments); PR2's caster wheels, which have no
collision geometry, must be flagged and the draft must load once their radius is filled in;
TIAGo (one arm) and TIAGo Pro (four wheels) from example-robot-data must load as drafted; a
small synthetic URDF covers the rules one by one; unreadable URDFs exit with code 2.
"""

from pathlib import Path
import re

import numpy as np
import pinocchio as pin
import pytest
from tosm_monitor.core.robot import ConfigError, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline import check
from tosm_monitor.offline.config_init import draft_config, main
from tosm_monitor.offline.plots import support_polygon_view
from tosm_monitor.resources import resolve_path
import yaml

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
ERD = 'package://example-robot-data/robots/'
REFERENCE = str(ROBOTS / 'reference_dual_arm.urdf')
TIAGO_DUAL = ERD + 'tiago_description/robots/tiago_dual.urdf'
TIAGO = ERD + 'tiago_description/robots/tiago.urdf'
TIAGO_PRO = ERD + 'tiago_pro_description/robots/tiago_pro.urdf'
PR2 = ERD + 'pr2_description/urdf/pr2.urdf'
PR2_WHEELS = [f'{corner}_caster_{side}_wheel_link' for corner in ('fl', 'fr', 'bl', 'br')
              for side in ('l', 'r')]


def _init(tmp_path, capsys, urdf, *options, name='draft.yaml'):
    """Run ``tosm_config init``; return (exit code, output path, stdout, stderr)."""
    output = tmp_path / name
    code = main(['init', urdf, '--output', str(output), *options])
    captured = capsys.readouterr()
    return code, output, captured.out, captured.err


def _movable_joints(urdf):
    model = pin.buildModelFromUrdf(str(resolve_path(urdf)))
    return set(model.names[1:])


def _comment(text, key):
    """Return the comment of a YAML key: at the end of its line or on the line above."""
    lines = text.splitlines()
    k = next(k for k, line in enumerate(lines) if line.strip().startswith(f'{key}:'))
    return (lines[k].partition('#')[2] or lines[k - 1].strip().lstrip('#')).strip()


def _vertices(robot):
    return np.asarray(robot.polygon.vertices)


# -- the bundled robots ----------------------------------------------------------------------


def test_reference_robot_draft_matches_bundled_config(tmp_path, capsys):
    code, output, out, err = _init(tmp_path, capsys, REFERENCE)
    assert code == 0 and err == ''
    text = output.read_text()
    assert 'Not found (TODO): nothing.' in text and 'TODO' not in text.replace(
        'Not found (TODO): nothing.', '')
    data = yaml.safe_load(text)['robot']
    assert data['base_frame'] == 'base_link'
    draft = RobotModel.load(output)
    bundled = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    assert [(a.name, a.mount_joint, a.end_effector, a.joints) for a in draft.config.arms] == \
        [(a.name, a.mount_joint, a.end_effector, a.joints) for a in bundled.config.arms]
    assert draft.joint_names == bundled.joint_names
    np.testing.assert_allclose(_vertices(draft), _vertices(bundled), atol=1e-6)
    assert 'arms' in out and 'contacts    4' in out and 'TODO        none' in out


def test_tiago_dual_draft_matches_bundled_config(tmp_path, capsys):
    code, output, out, err = _init(tmp_path, capsys, TIAGO_DUAL)
    assert code == 0 and err == ''
    draft = RobotModel.load(output)
    bundled = RobotModel.load(ROBOTS / 'tiago_dual.yaml')
    # Same arms, mount joints and monitored joints (torso as an extra joint).
    assert [(a.name, a.mount_joint, a.joints) for a in draft.config.arms] == \
        [(a.name, a.mount_joint, a.joints) for a in bundled.config.arms]
    assert draft.config.extra_joints == bundled.config.extra_joints == ('torso_lift_joint',)
    assert draft.joint_names == bundled.joint_names
    # The payload frame is the grasping frame, where a held object has its centre of mass.
    assert [a.end_effector for a in draft.config.arms] == \
        ['hand_left_grasping_frame', 'hand_right_grasping_frame']
    # Same contact links and radii, same hexagon (vertex order included).
    assert sorted(draft.config.contact_links) == sorted(bundled.config.contact_links)
    np.testing.assert_allclose(_vertices(draft), _vertices(bundled), atol=1e-6)
    assert draft.polygon.n_axes == 6
    # Same locked posture: same mass and the same tip-over moments in every posture.
    assert draft.total_mass == pytest.approx(bundled.total_mass, abs=1e-9)
    ev_draft, ev_bundled = StabilityEvaluator(draft), StabilityEvaluator(bundled)
    for posture in bundled.config.reference_postures:
        q = bundled.posture(posture)
        np.testing.assert_allclose(ev_draft.evaluate(q).tom, ev_bundled.evaluate(q).tom,
                                   rtol=1e-9, atol=1e-9)
    # Every movable joint is either monitored or locked, with a comment saying what it is.
    locked = draft.config.locked_joints
    assert set(locked) | set(draft.joint_names) == _movable_joints(TIAGO_DUAL)
    assert not set(locked) & set(draft.joint_names)
    text = output.read_text()
    for joint, what in [('wheel_left_joint', 'drive wheel'), ('caster_back_left_1_joint',
                                                              'caster swivel'),
                        ('suspension_left_joint', 'suspension'), ('head_2_joint', 'head'),
                        ('hand_left_index_flex_1_joint', 'finger')]:
        assert re.match(rf'\[(rad|m)\] {what}', _comment(text, joint)), joint
    assert 'TOM_norm [N·m] normalises the margins' in text
    assert 'carries left and right' in text


def test_tosm_check_runs_on_a_draft(tmp_path, capsys):
    code, output, _, _ = _init(tmp_path, capsys, TIAGO_DUAL)
    assert code == 0
    assert check.main(['--robot', str(output)]) == 0
    out = capsys.readouterr().out
    assert 'tiago_dual: 15 monitored joints' in out and 'home, at rest' in out


def test_draft_text_is_exactly_its_data(tmp_path):
    draft, warnings = draft_config(TIAGO_DUAL, output_dir=tmp_path)
    assert warnings == [] and draft.todos == []
    assert yaml.safe_load(draft.text()) == draft.data()
    assert draft.tom_norm is not None and draft.tom_norm > 0.0
    assert 'loads with RobotModel.load' in draft.text()
    assert all(len(line) <= 99 for line in draft.header())


# -- other robots of example-robot-data ------------------------------------------------------


def test_pr2_flags_the_caster_wheel_radii(tmp_path, capsys):
    code, output, out, err = _init(tmp_path, capsys, PR2)
    assert code == 0
    text = output.read_text()
    data = yaml.safe_load(text)['robot']           # syntactically valid
    links = data['contacts']['links']
    assert [c['link'] for c in links] == PR2_WHEELS
    assert all(c['radius'] is None for c in links)
    # Flagged: a warning per wheel on stderr, TODO comments in the YAML and the summary.
    warnings = [line for line in err.splitlines() if line.startswith('tosm_config: warning:')]
    assert len(warnings) == 8
    for wheel in PR2_WHEELS:
        assert any(wheel in line and 'radius' in line for line in warnings)
        assert re.search(rf'- {{link: {wheel}, radius: null}} +# TODO radius \[m\]', text)
    assert 'Not found (TODO):' in text and 'TODO        1' in out
    # The hint: the wheel centre's height above base_footprint.
    assert 'the radius is 0.0792 m' in text
    # Refused as it is, naming the field.
    with pytest.raises(ConfigError, match=r'contacts\.links\[0\]\.radius'):
        RobotModel.load(output)
    # The arms, the torso and the locked joints were found.
    assert [(a['name'], len(a['joints'])) for a in data['arms']] == [('left', 7), ('right', 7)]
    assert [a['end_effector'] for a in data['arms']] == ['l_gripper_tool_frame',
                                                         'r_gripper_tool_frame']
    assert data['extra_joints'] == ['torso_lift_joint']
    assert set(data['locked_joints']) == _movable_joints(PR2) - {
        j for a in data['arms'] for j in a['joints']} - {'torso_lift_joint'}
    assert 'laser_tilt_mount_joint: 0.0' in text and 'mimics r_gripper_l_finger_joint' in text

    # Filled in (PR2's caster wheels: about 0.079 m), it loads and gives a rectangle around
    # the robot's centre of mass, and tosm_check runs on it.
    output.write_text(text.replace('radius: null', 'radius: 0.079'))
    robot = RobotModel.load(output)
    vertices = _vertices(robot)
    assert robot.polygon.n_axes == 4
    np.testing.assert_allclose(np.abs(vertices[:, :2]), [[0.2246, 0.2736]] * 4, atol=1e-4)
    np.testing.assert_allclose(vertices[:, 2], 0.0002, atol=1e-6)
    evaluator = StabilityEvaluator(robot)
    result = evaluator.evaluate(robot.posture('home'))
    assert np.all(result.tom > 0.0) and result.margin == pytest.approx(1.0)
    assert check.main(['--robot', str(output)]) == 0
    # The four inner wheels lie on the side edges: not axis endpoints, drawn as dropped.
    view = support_polygon_view(robot, evaluator, 'home')
    assert sorted(d.index for d in view.dropped) == [1, 2, 5, 6]
    assert all(d.on_axis is not None for d in view.dropped)
    picture = tmp_path / 'pr2_axes.png'
    assert check.main(['--robot', str(output), '--plot', str(picture)]) == 0
    assert picture.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('urdf, arms, extra, n_contacts, n_axes', [
    (TIAGO, [('arm', 'hand_grasping_frame')], ['torso_lift_joint'], 6, 6),
    (TIAGO_PRO, [('left', 'arm_left_tool_link'), ('right', 'arm_right_tool_link')],
     ['torso_lift_joint'], 4, 4),
])
def test_other_mobile_manipulators_load_as_drafted(tmp_path, capsys, urdf, arms, extra,
                                                   n_contacts, n_axes):
    code, output, out, err = _init(tmp_path, capsys, urdf)
    assert code == 0 and err == '' and 'TODO        none' in out
    robot = RobotModel.load(output)
    assert [(a.name, a.end_effector) for a in robot.config.arms] == arms
    assert all(len(a.joints) == 7 for a in robot.config.arms)
    assert list(robot.config.extra_joints) == extra
    assert len(robot.config.contact_links) == n_contacts
    assert robot.polygon.n_axes == n_axes
    np.testing.assert_allclose(robot.polygon.contacts[:, 2], 0.0, atol=1e-6)
    assert set(robot.config.locked_joints) | set(robot.joint_names) == _movable_joints(urdf)
    assert check.main(['--robot', str(output)]) == 0


# -- the rules, on a synthetic robot ---------------------------------------------------------


def _inertial(mass, com=(0.0, 0.0, 0.0)):
    return (f'<inertial><mass value="{mass}"/><origin xyz="{" ".join(map(str, com))}"/>'
            '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>')


def _link(name, mass=None, geometry='', com=(0.0, 0.0, 0.0)):
    return f'<link name="{name}">{_inertial(mass, com) if mass else ""}{geometry}</link>'


def _joint(name, kind, parent, child, xyz=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0),
           limits=(-3.0, 3.0)):
    limit = (f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="10" velocity="1"/>'
             if kind in ('revolute', 'prismatic') else '')
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{child}"/><origin xyz="{" ".join(map(str, xyz))}" rpy="0 0 0"/>'
            f'<axis xyz="{" ".join(map(str, axis))}"/>{limit}</joint>')


def _wheel_geometry(radius, mesh=False, upright=False):
    shape = ('<mesh filename="wheel.stl"/>' if mesh
             else f'<cylinder radius="{radius}" length="0.04"/>')
    rpy = '0 0 0' if upright else '1.5707963267948966 0 0'
    return f'<collision><origin xyz="0 0 0" rpy="{rpy}"/><geometry>{shape}</geometry>' \
           '</collision>'


def synthetic_urdf(mesh_wheels=False, upright_wheels=False, base_com=(0.12, 0.0, 0.2)):
    """
    Return a small mobile manipulator's URDF.

    ``base_link`` on the ground; a lift (prismatic) carrying a 4-DoF arm ending in a fixed
    ``ee_link`` and an unnamed 2-DoF pan-tilt (``pt_1``, ``pt_2``); a flap whose limits
    exclude 0; two drive wheels (collision cylinders, r = 0.1 m, or meshes) at y = ±0.25 m
    and a front caster (swivel + wheel whose sphere is only in the visual geometry,
    r = 0.03 m, trailing 0.02 m behind the swivel).  The contacts are on base_link's plane.
    ``upright_wheels`` turns the wheel cylinders' axes vertical; ``base_com`` is the centre of
    mass of the 30 kg platform [m].
    """
    parts = [
        _link('base_link', 30.0, com=base_com),
        _link('lift_link', 2.0), _joint('lift_joint', 'prismatic', 'base_link', 'lift_link',
                                        (0.0, 0.0, 0.4), limits=(0.0, 0.3)),
        _link('flap_link', 0.5), _joint('flap_joint', 'revolute', 'base_link', 'flap_link',
                                        (-0.2, 0.0, 0.2), limits=(0.2, 0.5)),
        _link('pt_1_link', 0.3), _joint('pt_1', 'revolute', 'lift_link', 'pt_1_link',
                                        (0.0, 0.0, 0.3)),
        _link('pt_2_link', 0.3), _joint('pt_2', 'revolute', 'pt_1_link', 'pt_2_link',
                                        axis=(0.0, 1.0, 0.0)),
    ]
    parent = 'lift_link'
    for k in range(1, 5):
        parts += [_link(f'a{k}_link', 1.0),
                  _joint(f'a{k}_joint', 'revolute', parent, f'a{k}_link',
                         (0.1, 0.0, 0.0) if k > 1 else (0.1, 0.0, 0.1),
                         axis=(0.0, 0.0, 1.0) if k % 2 else (0.0, 1.0, 0.0))]
        parent = f'a{k}_link'
    parts += [_link('flange'), _joint('flange_joint', 'fixed', 'a4_link', 'flange', (0.05, 0, 0)),
              _link('ee_link'), _joint('ee_fixed', 'fixed', 'flange', 'ee_link', (0.1, 0, 0))]
    for side, y in (('left', 0.25), ('right', -0.25)):
        parts += [_link(f'wheel_{side}_link', 1.0,
                        _wheel_geometry(0.1, mesh=mesh_wheels, upright=upright_wheels)),
                  _joint(f'wheel_{side}_joint', 'continuous', 'base_link',
                         f'wheel_{side}_link', (0.0, y, 0.1), axis=(0.0, 1.0, 0.0))]
    parts += [_link('caster_link', 0.1),
              _joint('caster_swivel_joint', 'continuous', 'base_link', 'caster_link',
                     (0.3, 0.0, 0.06)),
              _link('caster_wheel_link', 0.1,
                    '<visual><geometry><sphere radius="0.03"/></geometry></visual>'),
              _joint('caster_wheel_joint', 'continuous', 'caster_link', 'caster_wheel_link',
                     (-0.02, 0.0, -0.03), axis=(0.0, 1.0, 0.0))]
    return '<?xml version="1.0"?><robot name="synth">' + ''.join(parts) + '</robot>'


def test_synthetic_robot_rules(tmp_path, capsys):
    (tmp_path / 'synth.urdf').write_text(synthetic_urdf())
    code, output, out, err = _init(tmp_path, capsys, str(tmp_path / 'synth.urdf'))
    assert code == 0 and err == ''
    text = output.read_text()
    data = yaml.safe_load(text)['robot']
    assert data['name'] == 'synth' and data['base_frame'] == 'base_link'
    assert data['urdf'] == 'synth.urdf'          # below the YAML's folder: relative
    # One arm: a1..a4 (the lift at its foot is an extra joint), end effector by name.
    assert data['arms'] == [{'name': 'arm', 'mount_joint': 'a1_joint', 'end_effector': 'ee_link',
                             'joints': ['a1_joint', 'a2_joint', 'a3_joint', 'a4_joint'],
                             'payload': {'mass': 0.0, 'com': [0.0, 0.0, 0.0]}}]
    assert data['extra_joints'] == ['lift_joint']
    # The unnamed pan-tilt beside the arm is a short branch; the flap is clamped into its
    # limits; wheels and the caster swivel are locked.
    assert data['locked_joints'] == {
        'wheel_left_joint': 0.0, 'wheel_right_joint': 0.0, 'caster_swivel_joint': 0.0,
        'caster_wheel_joint': 0.0, 'flap_joint': 0.2, 'pt_1': 0.0, 'pt_2': 0.0}
    assert '0 outside [0.2, 0.5]: clamped' in _comment(text, 'flap_joint')
    assert 'side branch with < 3 revolute joints' in _comment(text, 'pt_1')
    # Contacts: drive wheels first (radius of the collision cylinder), the caster from its
    # visual sphere (noted); home at 0 clamped into the limits.
    assert data['contacts']['links'] == [
        {'link': 'wheel_left_link', 'radius': 0.1}, {'link': 'wheel_right_link', 'radius': 0.1},
        {'link': 'caster_wheel_link', 'radius': 0.03}]
    assert 'radius from the visual geometry' in text
    assert data['reference_postures'] == {'home': {
        'a1_joint': 0.0, 'a2_joint': 0.0, 'a3_joint': 0.0, 'a4_joint': 0.0, 'lift_joint': 0.0}}
    robot = RobotModel.load(output)
    np.testing.assert_allclose(robot.polygon.vertices,
                               [[0.0, 0.25, 0.0], [0.0, -0.25, 0.0], [0.28, 0.0, 0.0]],
                               atol=1e-12)
    assert check.main(['--robot', str(output)]) == 0


def test_mesh_wheels_and_missing_contacts_are_todos(tmp_path, capsys):
    (tmp_path / 'synth.urdf').write_text(synthetic_urdf(mesh_wheels=True))
    code, output, out, err = _init(tmp_path, capsys, str(tmp_path / 'synth.urdf'))
    assert code == 0
    assert err.count('tosm_config: warning:') == 2 and 'collision geometry is a mesh' in err
    links = yaml.safe_load(output.read_text())['robot']['contacts']['links']
    assert [c['radius'] for c in links] == [None, None, 0.03]
    with pytest.raises(ConfigError, match='radius'):
        RobotModel.load(output)

    # No wheel, caster or contact link at all: an empty, flagged points list.
    urdf = re.sub(r'(wheel|caster)', 'part', synthetic_urdf())
    (tmp_path / 'bare.urdf').write_text(urdf)
    code, output, out, err = _init(tmp_path, capsys, str(tmp_path / 'bare.urdf'),
                                   name='bare.yaml')
    assert code == 0 and 'only 0 wheel/caster/contact links found' in err
    text = output.read_text()
    assert yaml.safe_load(text)['robot']['contacts'] == {'points': []}
    assert 'points: []' in text and '# TODO' in text
    with pytest.raises(ConfigError, match='contacts'):
        RobotModel.load(output)


def test_doubtful_drafts_are_todos(tmp_path, capsys):
    # Wheel cylinders standing upright: their radius is kept but flagged.
    (tmp_path / 'upright.urdf').write_text(synthetic_urdf(upright_wheels=True))
    code, output, out, err = _init(tmp_path, capsys, str(tmp_path / 'upright.urdf'))
    assert code == 0 and err.count('cylinder axis is not horizontal') == 2
    assert 'TODO contacts: wheel_left_link: its cylinder axis' in output.read_text()
    # The robot would tip over at rest in home: the check fails, which is a TODO too.
    (tmp_path / 'tipping.urdf').write_text(synthetic_urdf(base_com=(-0.3, 0.0, 0.2)))
    code, output, out, err = _init(tmp_path, capsys, str(tmp_path / 'tipping.urdf'),
                                   name='tipping.yaml')
    assert code == 0 and 'the draft does not load yet' in err
    assert 'not statically stable' in err and 'TODO' in output.read_text()
    assert 'check       ' not in out


def test_base_frame_override(tmp_path, capsys):
    code, output, out, _ = _init(tmp_path, capsys, TIAGO_DUAL, '--base-frame', 'base_link')
    assert code == 0
    robot = RobotModel.load(output)
    bundled = RobotModel.load(ROBOTS / 'tiago_dual.yaml')
    assert robot.config.base_frame == 'base_link'
    # base_link is 0.0985 m above base_footprint: the same hexagon, lower by that much.
    np.testing.assert_allclose(_vertices(robot), _vertices(bundled) - [0.0, 0.0, 0.0985],
                               atol=1e-6)
    assert 'base frame is not on the ground' in output.read_text()

    code, _, _, err = _init(tmp_path, capsys, TIAGO_DUAL, '--base-frame', 'nowhere',
                            name='other.yaml')
    assert code == 2 and 'nowhere' in err


# -- command line ------------------------------------------------------------------------------


@pytest.mark.parametrize('make, expected', [
    (lambda d: str(d / 'missing.urdf'), 'missing.urdf'),
    (lambda d: 'package://no_such_package/robot.urdf', 'no_such_package'),
    (lambda d: _write(d / 'broken.urdf', '<robot name="x"><link name="a">'), 'broken.urdf'),
    (lambda d: _write(d / 'arm.urdf.xacro', '<xacro:robot xmlns:xacro="http://www.ros.org/'
                      'wiki/xacro" name="x"/>'), 'arm.urdf.xacro'),
    (lambda d: _write(d / 'two_roots.urdf', '<robot name="x"><link name="a"/><link name="b"/>'
                      '</robot>'), 'two_roots.urdf'),
    (lambda d: str(d), 'is a folder'),
])
def test_unreadable_urdf_exits_2(tmp_path, capsys, make, expected):
    urdf = make(tmp_path)
    code, output, out, err = _init(tmp_path, capsys, urdf)
    assert code == 2 and out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('tosm_config: error: cannot read URDF')
    assert expected in lines[0]
    assert not output.exists()


def _write(path, text):
    path.write_text(text)
    return str(path)


def test_output_options(tmp_path, capsys, monkeypatch):
    # '-' writes the YAML to stdout and the summary to stderr.
    assert main(['init', REFERENCE, '--output', '-', '--name', 'mine']) == 0
    captured = capsys.readouterr()
    assert yaml.safe_load(captured.out)['robot']['name'] == 'mine'
    assert 'tosm_config: drafted -' in captured.err
    # Default output: NAME.yaml in the current folder; never overwritten without --force.
    monkeypatch.chdir(tmp_path)
    assert main(['init', REFERENCE]) == 0
    assert (tmp_path / 'reference_dual_arm.yaml').exists()
    capsys.readouterr()
    assert main(['init', REFERENCE]) == 2
    assert 'exists' in capsys.readouterr().err
    assert main(['init', REFERENCE, '--force']) == 0
    RobotModel.load(tmp_path / 'reference_dual_arm.yaml')
