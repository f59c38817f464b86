"""
Robot configuration: validation at load time and the Pinocchio model built from it.

A small synthetic robot (point masses, URDF written to a temporary folder) stands in for a
real one, so every expected number is simple enough to compute by hand here.
"""

import copy
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from tosm_monitor.core.robot import ConfigError, load_robot_config, parse_robot_config, Payload
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
import yaml

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
G = 9.80665

# Rectangle of ground contacts, counter-clockwise from the front-left one [m].
CONTACTS = [[0.5, 0.4, 0.0], [-0.4, 0.4, 0.0], [-0.4, -0.4, 0.0], [0.5, -0.4, 0.0]]


def _inertial(mass, com=(0.0, 0.0, 0.0), inertia=(0.0, 0.0, 0.0)):
    xyz = ' '.join(str(c) for c in com)
    ixx, iyy, izz = inertia
    return (f'<inertial><mass value="{mass}"/><origin xyz="{xyz}" rpy="0 0 0"/>'
            f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>'
            '</inertial>')


def _link(name, *inertial):
    return f'<link name="{name}">{_inertial(*inertial) if inertial else ""}</link>'


def _joint(name, kind, parent, child, xyz, rpy=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)):
    xyz = ' '.join(str(c) for c in xyz)
    rpy = ' '.join(str(c) for c in rpy)
    axis = ' '.join(str(c) for c in axis)
    limit = ('' if kind == 'fixed' else
             '<limit lower="-10" upper="10" effort="100" velocity="10"/>')
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{child}"/><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<axis xyz="{axis}"/>{limit}</joint>')


def pm_urdf(base_mass=40.0, left_masses=(3.0, 2.0), footprint=None):
    """
    Return the URDF of the point-mass test robot.

    Platform ``base_link`` (mass ``base_mass`` at (0.05, 0, 0.2)) with a prismatic mast
    (x, 5 kg) and a revolute flap (z, 1 kg at 0.1 m) to lock, a left arm ``l1`` (revolute z)
    and ``l2`` (revolute y) with point masses, a right arm ``r1`` (prismatic z, 4 kg), four
    wheel links 0.05 m above the contact rectangle, and optionally a ``base_footprint`` frame
    at the placement ``footprint`` = (xyz, rpy) in ``base_link``.
    """
    m1, m2 = left_masses
    parts = [
        _link('base_link', base_mass, (0.05, 0.0, 0.2), (1.0, 1.2, 0.8)),
        _link('mast_link', 5.0), _joint('mast_joint', 'prismatic', 'base_link', 'mast_link',
                                        (-0.1, 0.0, 0.3), axis=(1.0, 0.0, 0.0)),
        _link('flap_link', 1.0, (0.1, 0.0, 0.0)),
        _joint('flap_joint', 'revolute', 'base_link', 'flap_link', (-0.2, 0.0, 0.1)),
        _link('l1_link', m1, (0.4, 0.0, 0.1)),
        _joint('l1', 'revolute', 'base_link', 'l1_link', (0.1, 0.25, 0.5)),
        _link('l2_link', m2, (0.3, 0.0, 0.0)),
        _joint('l2', 'revolute', 'l1_link', 'l2_link', (0.4, 0.0, 0.1), axis=(0.0, 1.0, 0.0)),
        _link('l_ee'), _joint('l_ee_joint', 'fixed', 'l2_link', 'l_ee', (0.3, 0.0, 0.0)),
        _link('r1_link', 4.0, (0.0, 0.0, 0.2)),
        _joint('r1', 'prismatic', 'base_link', 'r1_link', (0.1, -0.25, 0.5)),
        _link('r_ee'), _joint('r_ee_joint', 'fixed', 'r1_link', 'r_ee', (0.0, 0.0, 0.2)),
    ]
    for k, point in enumerate(CONTACTS):
        parts += [_link(f'wheel_{k}'), _joint(f'wheel_{k}_joint', 'fixed', 'base_link',
                                              f'wheel_{k}', point[:2] + [0.05])]
    if footprint is not None:
        parts += [_link('base_footprint'), _joint('footprint_joint', 'fixed', 'base_link',
                                                  'base_footprint', *footprint)]
    return '<?xml version="1.0"?><robot name="pm">' + ''.join(parts) + '</robot>'


def pm_config(urdf='pm.urdf'):
    """Return a valid configuration mapping for the point-mass robot."""
    return {'robot': {
        'name': 'pm',
        'urdf': urdf,
        'base_frame': 'base_link',
        'arms': [
            {'name': 'left', 'mount_joint': 'l1', 'end_effector': 'l_ee', 'joints': ['l1', 'l2'],
             'payload': {'mass': 1.5, 'com': [0.0, 0.0, 0.0]}},
            {'name': 'right', 'end_effector': 'r_ee', 'joints': ['r1']},
        ],
        'locked_joints': {'mast_joint': 0.1},
        'contacts': {'points': copy.deepcopy(CONTACTS)},
        'reference_postures': {'home': {'l2': 0.3}, 'far': {'l1': math.pi / 2}},
        'tom_norm': {'reference_posture': 'home'},
        'thresholds': {'warn': 0.3, 'critical': 0.1},
        'gravity': [0.0, 0.0, -G],
    }}


@pytest.fixture
def robot_dir(tmp_path):
    """Write the point-mass URDF to a temporary folder and return the folder."""
    (tmp_path / 'pm.urdf').write_text(pm_urdf())
    return tmp_path


def _load(folder, config, urdf=None):
    """Write ``config`` (and optionally a URDF) to ``folder``; load it and its evaluator."""
    if urdf is not None:
        (folder / 'pm.urdf').write_text(urdf)
    path = folder / 'robot.yaml'
    path.write_text(yaml.safe_dump(config))
    robot = RobotModel.load(path)
    return robot, StabilityEvaluator(robot)


def _distances(x):
    """Distance of a point to the left, back, right and front edges of the rectangle [m]."""
    return np.array([0.4 - x[1], x[0] + 0.4, x[1] + 0.4, 0.5 - x[0]])


# -- refused configurations ------------------------------------------------------------------


def _edit(path, value=None, delete=False):
    """Return an edit of the config at ``path`` (a tuple of keys/indices below ``robot``)."""
    def apply(config):
        node = config['robot']
        for key in path[:-1]:
            node = node[key]
        if delete:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return apply


def _edits(*edits):
    def apply(config):
        for edit in edits:
            edit(config)
    return apply


BAD_CONFIGS = {
    'two contact points': (
        _edit(('contacts', 'points'), [[0.5, 0.4, 0.0], [-0.4, 0.4, 0.0]]),
        'contacts.points', [[0.5, 0.4, 0.0], [-0.4, 0.4, 0.0]]),
    'collinear contacts': (
        _edit(('contacts', 'points'), [[0.0, 0.0, 0.0], [0.3, 0.3, 0.0], [0.6, 0.6, 0.0]]),
        'contacts.points', [[0.0, 0.0, 0.0], [0.3, 0.3, 0.0], [0.6, 0.6, 0.0]]),
    'non-coplanar contacts': (
        _edit(('contacts', 'points', 3), [0.5, -0.4, 0.05]),
        'contacts.points', [0.5, -0.4, 0.05]),
    'contact point not 3-D': (
        _edit(('contacts', 'points', 1), [0.5, 0.4]), 'contacts.points[1]', [0.5, 0.4]),
    'unknown arm joint': (
        _edit(('arms', 0, 'joints'), ['l1', 'l2', 'l9']), 'arms[0].joints', 'l9'),
    'fixed joint as arm joint': (
        _edit(('arms', 0, 'joints'), ['l1', 'l2', 'l_ee_joint']), 'arms[0].joints', 'l_ee_joint'),
    'unknown locked joint': (
        _edit(('locked_joints', 'lid_joint'), 0.2), 'locked_joints.lid_joint', 0.2),
    'monitored joint locked': (
        _edit(('locked_joints', 'l2'), 0.2), 'locked_joints.l2', 0.2),
    'unknown posture joint': (
        _edit(('reference_postures', 'home', 'elbow'), 0.7), 'reference_postures.home.elbow',
        0.7),
    'unknown end effector': (
        _edit(('arms', 0, 'end_effector'), 'l_gripper'), 'arms[0].end_effector',
        'l_gripper'),
    'end effector of the other arm': (
        _edit(('arms', 0, 'end_effector'), 'r_ee'), 'arms[0].end_effector', 'r_ee'),
    'unknown base frame': (
        _edit(('base_frame',), 'base_footprint'), 'base_frame', 'base_footprint'),
    'base frame on an arm': (
        _edit(('base_frame',), 'l2_link'), 'base_frame', 'l2_link'),
    'negative payload': (
        _edit(('arms', 1, 'payload'), {'mass': -2.0}), 'arms[1].payload.mass', -2.0),
    'payload com not 3-D': (
        _edit(('arms', 0, 'payload', 'com'), [0.0, 0.1]), 'arms[0].payload.com', [0.0, 0.1]),
    'negative contact radius': (
        _edit(('contacts',), {'links': [{'link': 'wheel_0', 'radius': 0.05},
                                        {'link': 'wheel_1', 'radius': -0.05},
                                        {'link': 'wheel_2', 'radius': 0.05}]}),
        'contacts.links[1].radius', -0.05),
    'unknown contact link': (
        _edit(('contacts',), {'links': [{'link': 'wheel_0'}, {'link': 'wheel_1'},
                                        {'link': 'wheel_9'}]}), 'contacts.links', 'wheel_9'),
    'contact link on an arm': (
        _edit(('contacts',), {'links': [{'link': 'wheel_0'}, {'link': 'wheel_1'},
                                        {'link': 'l2_link'}]}), 'contacts.links', 'l2_link'),
    'points and links': (
        _edit(('contacts', 'links'), [{'link': 'wheel_0'}]), 'contacts', 'points'),
    'missing urdf': (_edit(('urdf',), 'missing.urdf'), 'urdf', 'missing.urdf'),
    'no urdf': (_edit(('urdf',), delete=True), 'urdf', None),
    'unknown key': (_edit(('contact',), {'points': CONTACTS}), 'contact', 'points'),
    'warn below critical': (
        _edit(('thresholds',), {'warn': 0.1, 'critical': 0.2}), 'thresholds.warn', 0.1),
    'warn equal to critical': (
        _edit(('thresholds',), {'warn': 0.2, 'critical': 0.2}), 'thresholds.warn', 0.2),
    'mount joint not first': (
        _edit(('arms', 0, 'mount_joint'), 'l2'), 'arms[0].mount_joint', 'l2'),
    'joint in two arms': (
        _edit(('arms', 1, 'joints'), ['r1', 'l2']), 'arms/extra_joints', ['l2']),
    'joint twice in one arm': (
        _edit(('arms', 0, 'joints'), ['l1', 'l2', 'l2']), 'arms/extra_joints', ['l2']),
    'arm joint not below its mount': (
        _edits(_edit(('arms', 0, 'joints'), ['l1', 'r1']), _edit(('arms', 1, 'joints'), ['l2']),
               _edit(('arms', 1, 'end_effector'), 'l_ee')), 'arms[0].joints', 'r1'),
    'duplicated arm name': (_edit(('arms', 1, 'name'), 'left'), 'arms', ['left', 'left']),
    'zero tom_norm': (_edit(('tom_norm',), 0.0), 'tom_norm', 0.0),
    'negative tom_norm': (_edit(('tom_norm',), -12.5), 'tom_norm', -12.5),
    'tom_norm posture unknown': (
        _edit(('tom_norm',), {'reference_posture': 'sleep'}), 'tom_norm.reference_posture',
        'sleep'),
    'weak gravity': (_edit(('gravity',), [0.0, 0.0, -0.5]), 'gravity', [0.0, 0.0, -0.5]),
    'platform_inertia not bool': (
        _edit(('platform_inertia',), 'yes'), 'platform_inertia', 'yes'),
}


@pytest.mark.parametrize('case', sorted(BAD_CONFIGS))
def test_bad_config_is_refused_naming_field_and_value(robot_dir, case):
    """Refuse each bad configuration at load time, naming the field and the value."""
    edit, field, value = BAD_CONFIGS[case]
    config = pm_config()
    edit(config)
    with pytest.raises(ConfigError) as info:
        _load(robot_dir, config)
    message = str(info.value)
    assert info.value.field_name == field, message
    assert f': {field} = ' in message, message
    value_text = repr(value)
    if isinstance(value, list) and value and isinstance(value[0], float):
        value_text = repr(value)[1:-1]          # a point inside the list of points
    assert value_text in message, message
    assert str(robot_dir / 'robot.yaml') in message, message


def test_unstable_reference_posture_is_refused_by_the_evaluator(tmp_path):
    """Refuse a TOM_norm posture that tips the robot over, when building the evaluator."""
    (tmp_path / 'pm.urdf').write_text(pm_urdf(left_masses=(30.0, 40.0)))
    config = pm_config()
    config['robot']['tom_norm'] = {'reference_posture': 'far'}
    path = tmp_path / 'robot.yaml'
    path.write_text(yaml.safe_dump(config))
    robot = RobotModel.load(path)            # the model itself is fine
    with pytest.raises(ConfigError) as info:
        StabilityEvaluator(robot)
    assert info.value.field_name == 'tom_norm.reference_posture'
    assert "tom_norm.reference_posture = 'far'" in str(info.value)
    assert 'not statically stable' in str(info.value)
    # by hand: the arm points left (+y), its masses outside the left edge y = 0.4
    masses = [(40.0, (0.05, 0.0)), (5.0, (0.0, 0.0)), (1.0, (-0.1, 0.0)),
              (30.0, (0.1, 0.65)), (40.0, (0.1, 0.95)), (4.0, (0.1, -0.25))]
    assert sum(m * G * (0.4 - y) for m, (_, y) in masses) < 0.0
    # with the light arm the same posture is stable and accepted
    (tmp_path / 'pm.urdf').write_text(pm_urdf())
    assert StabilityEvaluator(RobotModel.load(path)).tom_norm > 0.0


def test_unparsable_and_missing_files(tmp_path):
    """Refuse an unparsable YAML file and a missing file, naming the file."""
    broken = tmp_path / 'broken.yaml'
    broken.write_text('robot: {name: pm, arms: [unclosed\n')
    with pytest.raises(ConfigError) as info:
        load_robot_config(broken)
    assert info.value.field_name == 'file'
    assert f'file = {str(broken)!r}' in str(info.value)
    assert 'cannot parse' in str(info.value)
    missing = tmp_path / 'nothing.yaml'
    with pytest.raises(ConfigError) as info:
        load_robot_config(missing)
    assert info.value.field_name == 'file'
    assert str(missing) in str(info.value)
    with pytest.raises(ConfigError) as info:
        parse_robot_config(['not', 'a', 'mapping'], 'list.yaml', tmp_path)
    assert info.value.field_name == 'robot'


def test_unknown_key_next_to_robot_is_refused(robot_dir):
    """Refuse an unknown key at the top of the file, beside ``robot:`` (e.g. a typo)."""
    config = pm_config()
    config['robto_name'] = 'pm2'
    with pytest.raises(ConfigError) as info:
        parse_robot_config(config, 'robot.yaml', robot_dir)
    assert 'robto_name' in str(info.value)


def test_errors_are_value_errors_with_field_attributes(robot_dir):
    """Make ConfigError a ValueError carrying the field, the value and the reason."""
    config = pm_config()
    config['robot']['tom_norm'] = -1.0
    with pytest.raises(ValueError) as info:
        parse_robot_config(config, 'robot.yaml', robot_dir)
    error = info.value
    assert isinstance(error, ConfigError)
    assert (error.field_name, error.value) == ('tom_norm', -1.0)
    assert str(error) == f'robot.yaml: tom_norm = -1.0: {error.reason}'


# -- accepted configurations -----------------------------------------------------------------


def test_valid_config_and_model(robot_dir):
    """Build the model: free-flyer platform, locked joints merged, monitored joints in order."""
    robot, evaluator = _load(robot_dir, pm_config())
    assert robot.joint_names == ('l1', 'l2', 'r1')
    assert robot.model.nq == 7 + 3 and robot.model.nv == 6 + 3
    assert robot.model.names[1] != 'mast_joint'
    assert not robot.model.existJointName('mast_joint')
    assert robot.mount_joint_ids == {'left': robot.model.getJointId('l1'),
                                     'right': robot.model.getJointId('r1')}
    assert robot.payloads == {'left': Payload(1.5, (0.0, 0.0, 0.0)), 'right': Payload()}
    assert robot.total_mass == pytest.approx(40.0 + 5.0 + 1.0 + 3.0 + 2.0 + 4.0 + 1.5)
    assert evaluator.platform_inertia is True
    np.testing.assert_allclose(robot.polygon.vertices, CONTACTS)


@pytest.mark.parametrize('order', [[3, 2, 1, 0], [2, 0, 3, 1], [1, 3, 0, 2]])
def test_contacts_in_any_order_become_ccw(robot_dir, order):
    """Put clockwise or scrambled contacts counter-clockwise, inward normals to the centroid."""
    config = pm_config()
    config['robot']['contacts']['points'] = [CONTACTS[k] for k in order]
    robot, _ = _load(robot_dir, config)
    polygon = robot.polygon
    first = CONTACTS[order[0]]
    start = CONTACTS.index(first)
    np.testing.assert_allclose(polygon.vertices, [CONTACTS[(start + k) % 4] for k in range(4)])
    centroid = np.mean(CONTACTS, axis=0)
    for i in range(4):
        edge = polygon.vertices[(i + 1) % 4] - polygon.vertices[i]
        assert np.cross(edge, centroid - polygon.vertices[i])[2] > 0.0   # centroid on the left
        assert (centroid - polygon.vertices[i]) @ polygon.inward[i] > 0.0
    np.testing.assert_allclose(polygon.normal, [0.0, 0.0, 1.0])


def test_interior_contacts_are_not_vertices(robot_dir):
    """Keep interior and on-edge contacts out of the tip-over axes."""
    config = pm_config()
    config['robot']['contacts']['points'] = CONTACTS + [[0.0, 0.0, 0.0], [0.05, 0.4, 0.0]]
    robot, _ = _load(robot_dir, config)
    assert robot.polygon.n_axes == 4
    assert sorted(robot.polygon.vertex_indices) == [0, 1, 2, 3]
    assert len(robot.polygon.contacts) == 6


def test_contacts_from_links_and_radius(robot_dir):
    """Put each link contact one radius below the link origin."""
    config = pm_config()
    config['robot']['contacts'] = {'links': [{'link': f'wheel_{k}', 'radius': 0.05}
                                             for k in (2, 0, 3, 1)]}
    robot, _ = _load(robot_dir, config)
    np.testing.assert_allclose(robot.polygon.contacts, [CONTACTS[k] for k in (2, 0, 3, 1)],
                               atol=1e-15)


def test_tiago_contacts_from_links():
    """Derive TIAGo's drive wheels and casters from its links and radii."""
    robot = RobotModel.load(ROBOTS / 'tiago_dual.yaml')
    expected = [[0.0, 0.2022, 0.0], [0.0, -0.2022, 0.0], [0.1535, 0.102, 0.0],
                [0.1535, -0.102, 0.0], [-0.1895, 0.102, 0.0], [-0.1895, -0.102, 0.0]]
    np.testing.assert_allclose(robot.polygon.contacts, expected, atol=1e-9)
    assert robot.polygon.n_axes == 6
    np.testing.assert_array_equal(robot.polygon.vertex_indices, [0, 4, 5, 1, 3, 2])
    np.testing.assert_allclose(robot.polygon.normal, [0.0, 0.0, 1.0])


def test_reference_robot_loads():
    """Load the paper's reference robot with its Table 1 contact diamond."""
    robot = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    np.testing.assert_allclose(robot.polygon.vertices, [[0.604, 0.0, 0.0], [0.0, 0.604, 0.0],
                                                        [-0.604, 0.0, 0.0], [0.0, -0.604, 0.0]])
    assert robot.n_joints == 12
    assert robot.payloads['left'] == Payload(5.0, (0.0, 0.0, 0.0))


def test_set_payload_validation(robot_dir):
    """Refuse negative or non-finite payloads and unknown arms; apply valid ones."""
    robot, evaluator = _load(robot_dir, pm_config())
    with pytest.raises(ValueError):
        robot.set_payload('left', Payload(-0.1))
    with pytest.raises(ValueError):
        robot.set_payload('left', Payload(float('nan')))
    with pytest.raises(ValueError):
        robot.set_payload('left', Payload(1.0, (0.0, float('inf'), 0.0)))
    with pytest.raises(ValueError):
        evaluator.set_payload('right', -3.0)
    with pytest.raises(KeyError):
        robot.set_payload('middle', Payload(1.0))
    with pytest.raises(KeyError):
        evaluator.set_payload('middle', 1.0)
    assert robot.payloads['left'] == Payload(1.5, (0.0, 0.0, 0.0))   # unchanged by refusals
    config = pm_config()
    del config['robot']['arms'][1]['end_effector']
    no_ee, _ = _load(robot_dir, config)
    with pytest.raises(KeyError):
        no_ee.set_payload('right', Payload(1.0))
    # a valid payload: 2 kg at 0.1 m along x of l_ee (at l1 + (0.7, 0, 0.1) when q = 0)
    q = np.zeros(3)
    before = evaluator.evaluate(q).tom
    evaluator.set_payload('left', 3.5, (0.1, 0.0, 0.0))
    assert robot.total_mass == pytest.approx(55.0 + 3.5)
    delta = G * (3.5 * _distances((0.9, 0.25)) - 1.5 * _distances((0.8, 0.25)))
    np.testing.assert_allclose(evaluator.evaluate(q).tom - before, delta, rtol=1e-12)


@pytest.mark.parametrize('joint, value, moved', [
    ('mast_joint', 0.25, lambda s: (-0.1 + s, 0.0)),
    ('mast_joint', -0.3, lambda s: (-0.1 + s, 0.0)),
])
def test_locked_prismatic_joint_moves_the_com(robot_dir, joint, value, moved):
    """Lock the prismatic mast at a value: its 5 kg move along x with it."""
    reference = pm_config()
    reference['robot']['locked_joints'] = {joint: 0.0}
    robot_0, ev_0 = _load(robot_dir, reference)
    config = pm_config()
    config['robot']['locked_joints'] = {joint: value}
    robot_s, ev_s = _load(robot_dir, config)
    q = np.array([0.3, -0.2, 0.1])
    com_0 = pin.centerOfMass(robot_0.model, robot_0.model.createData(), robot_0.configuration(q))
    com_s = pin.centerOfMass(robot_s.model, robot_s.model.createData(), robot_s.configuration(q))
    np.testing.assert_allclose(com_s - com_0, [5.0 * value / robot_s.total_mass, 0.0, 0.0],
                               atol=1e-12)
    delta = 5.0 * G * (_distances(moved(value)) - _distances(moved(0.0)))
    np.testing.assert_allclose(ev_s.evaluate(q).tom - ev_0.evaluate(q).tom, delta,
                               rtol=1e-9, atol=1e-9)
    # the lock is part of the platform body: its inertia holds the mast
    platform = robot_s.model.inertias[1]
    assert platform.mass == pytest.approx(40.0 + 5.0 + 1.0)
    np.testing.assert_allclose(platform.lever * platform.mass,
                               [40.0 * 0.05 + 5.0 * (-0.1 + value) + 1.0 * (-0.1), 0.0,
                                40.0 * 0.2 + 5.0 * 0.3 + 1.0 * 0.1], atol=1e-12)


def test_locked_revolute_joint_rotates_its_link(robot_dir):
    """Lock the flap at +90°: its 1 kg moves from (-0.1, 0) to (-0.2, 0.1)."""
    config = pm_config()
    _, ev_0 = _load(robot_dir, config)
    config['robot']['locked_joints']['flap_joint'] = math.pi / 2
    _, ev_s = _load(robot_dir, config)
    q = np.zeros(3)
    delta = 1.0 * G * (_distances((-0.2, 0.1)) - _distances((-0.1, 0.0)))
    np.testing.assert_allclose(ev_s.evaluate(q).tom - ev_0.evaluate(q).tom, delta,
                               rtol=1e-9, atol=1e-9)


def _rpy(roll, pitch, yaw):
    return pin.rpy.rpyToMatrix(roll, pitch, yaw)


def test_base_frame_other_than_urdf_root(tmp_path):
    """
    Re-root on ``base_footprint``: same physics as the config written in the root frame.

    The footprint sits 0.35 m below ``base_link``, rotated (roll, pitch, yaw).  Contacts,
    gravity, twist and acceleration are given in each config's own base frame; TOM, margins
    and the ZMP distance must agree, the wrench and ZMP must be the same physical objects.
    """
    xyz, rpy = (0.03, -0.02, -0.35), (0.05, -0.03, 0.4)
    root_m_fp = pin.SE3(_rpy(*rpy), np.array(xyz))      # footprint placement in base_link
    contacts_fp = np.array(CONTACTS) + [0.1, 0.0, 0.0]
    gravity_fp = np.array([0.3, -0.2, -9.7])
    footprint = pm_config()
    footprint['robot']['base_frame'] = 'base_footprint'
    footprint['robot']['contacts']['points'] = contacts_fp.tolist()
    footprint['robot']['gravity'] = gravity_fp.tolist()
    rooted = pm_config()
    rooted['robot']['contacts']['points'] = [root_m_fp.act(p).tolist() for p in contacts_fp]
    rooted['robot']['gravity'] = (root_m_fp.rotation @ gravity_fp).tolist()
    (tmp_path / 'fp').mkdir()
    (tmp_path / 'root').mkdir()
    for name in ('fp', 'root'):
        (tmp_path / name / 'pm.urdf').write_text(pm_urdf(footprint=(xyz, rpy)))
    robot_fp, ev_fp = _load(tmp_path / 'fp', footprint)
    robot_root, ev_root = _load(tmp_path / 'root', rooted)
    assert robot_fp.model.frames[robot_fp.model.getFrameId('base_footprint')].placement \
        .isIdentity(1e-12)
    assert ev_fp.tom_norm == pytest.approx(ev_root.tom_norm, rel=1e-12)
    np.testing.assert_allclose(robot_fp.polygon.normal, [0.0, 0.0, 1.0], atol=1e-12)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q, dq, ddq = rng.uniform(-1.0, 1.0, (3, 3))
        twist_fp, accel_fp = rng.normal(0.0, 0.5, (2, 6))
        gravity = gravity_fp + rng.normal(0.0, 0.5, 3)
        result_fp = ev_fp.evaluate(q, dq, ddq, twist_fp, accel_fp, gravity)
        result_root = ev_root.evaluate(
            q, dq, ddq, root_m_fp.act(pin.Motion(twist_fp)).vector,
            root_m_fp.act(pin.Motion(accel_fp)).vector, root_m_fp.rotation @ gravity)
        np.testing.assert_allclose(result_root.tom, result_fp.tom, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(result_root.margins, result_fp.margins, rtol=1e-9,
                                   atol=1e-12)
        # the critical axis by its value (another frame: ties may be broken either way)
        assert result_fp.margins[result_root.critical_axis] == pytest.approx(
            result_fp.margin, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(result_root.contact_wrench,
                                   root_m_fp.act(pin.Force(result_fp.contact_wrench)).vector,
                                   rtol=1e-9, atol=1e-9)
        if np.isfinite(result_fp.zmp_distance):
            np.testing.assert_allclose(result_root.zmp, root_m_fp.act(result_fp.zmp),
                                       atol=1e-9)
            assert result_root.zmp_distance == pytest.approx(result_fp.zmp_distance, abs=1e-9)


# -- what the messages say and what the locked joints can do ---------------------------------

def test_missing_tom_norm_says_what_to_write(robot_dir):
    """Without tom_norm and without postures the message shows both ways to give it."""
    config = pm_config()
    del config['robot']['tom_norm']
    del config['robot']['reference_postures']
    with pytest.raises(ConfigError) as info:
        _load(robot_dir, config)
    message = str(info.value)
    assert info.value.field_name == 'tom_norm'
    assert 'tom_norm: 400.0' in message
    assert 'tom_norm: {reference_posture: home}' in message
    assert 'reference_postures' in message and 'nominal' in message
    config['robot']['tom_norm'] = {'reference_posture': 'home'}
    with pytest.raises(ConfigError, match='there is none.*or give tom_norm as a number'):
        _load(robot_dir, config)


def test_locked_joint_sensitivity_by_hand(robot_dir):
    """
    The point-mass robot's locks: the mast slides 5 kg along x, the flap swings 1 kg at 0.1 m.

    Sensitivity = |g| × d(m c)/dq across gravity: 5 g N·m per m and 0.1 g N·m per rad.
    """
    robot, _ = _load(robot_dir, pm_config())
    by_name = {joint.name: joint for joint in robot.locked_joints}
    assert set(by_name) == {'mast_joint', 'flap_joint'}
    mast, flap = by_name['mast_joint'], by_name['flap_joint']
    assert (mast.value, mast.angular) == (0.1, False)
    assert (flap.value, flap.angular) == (0.0, True)
    assert mast.sensitivity == pytest.approx(5.0 * G, rel=1e-9)
    assert flap.sensitivity == pytest.approx(0.1 * G, rel=1e-6)   # chord of a 1e-3 rad step
