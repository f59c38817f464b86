"""
TOM criterion against hand-computed physics.

Small robots made of point masses (URDF strings written to a temporary folder) have tip-over
moments that are written out here by hand: weight times distance of each mass to each edge,
d'Alembert forces of platform and joint accelerations, centripetal and tangential forces,
tilted gravity, a spinning rotor's reaction moment.  The real robots of ``config/robots`` are
checked for internal consistency (RNEA, module-by-module and centroidal wrenches), exact
symmetries, batch evaluation and the normalisation.

Contact rectangle of the point-mass robots, counter-clockwise from the front-left corner::

    axis 0: left edge  y = 0.4,  a = -x      axis 2: right edge y = -0.4, a = +x
    axis 1: back edge  x = -0.4, a = -y      axis 3: front edge x = 0.5,  a = +y
"""

import copy
import math
from pathlib import Path

from hypothesis import given, settings, strategies as st
import numpy as np
import pinocchio as pin
import pytest
from tosm_monitor.core.robot import load_robot_config, parse_robot_config, Payload, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
import yaml

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
G = 9.80665
GRAVITY = np.array([0.0, 0.0, -G])
SETTINGS = settings(max_examples=30, deadline=None)

CONTACTS = [[0.5, 0.4, 0.0], [-0.4, 0.4, 0.0], [-0.4, -0.4, 0.0], [0.5, -0.4, 0.0]]
# (point on the axis, unit axis) of the rectangle's four edges, by hand.
EDGES = [((0.5, 0.4, 0.0), (-1.0, 0.0, 0.0)), ((-0.4, 0.4, 0.0), (0.0, -1.0, 0.0)),
         ((-0.4, -0.4, 0.0), (1.0, 0.0, 0.0)), ((0.5, -0.4, 0.0), (0.0, 1.0, 0.0))]
LEFT, BACK, RIGHT, FRONT = range(4)


def distances(x):
    """Return the distances [m] of a point's ground projection to the left/back/right/front."""
    return np.array([0.4 - x[1], x[0] + 0.4, x[1] + 0.4, 0.5 - x[0]])


# -- URDF and config builders ----------------------------------------------------------------


def _inertial(mass, com=(0.0, 0.0, 0.0), inertia=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
    xyz = ' '.join(str(c) for c in com)
    ixx, iyy, izz, ixy, ixz, iyz = (tuple(inertia) + (0.0, 0.0, 0.0))[:6]
    return (f'<inertial><mass value="{mass}"/><origin xyz="{xyz}" rpy="0 0 0"/>'
            f'<inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" '
            f'izz="{izz}"/></inertial>')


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


def _urdf(name, parts):
    return f'<?xml version="1.0"?><robot name="{name}">' + ''.join(parts) + '</robot>'


# Point-mass robot: platform, locked mast (prismatic x) and flap (revolute z), left arm
# l1 (revolute z) + l2 (revolute y), right arm r1 (prismatic z).
BASE = (40.0, np.array([0.05, 0.0, 0.2]), np.diag([1.0, 1.2, 0.8]))
MAST_MASS, MAST_AT = 5.0, np.array([-0.1, 0.0, 0.3])       # + lock value along x
FLAP_MASS, FLAP_AT = 1.0, np.array([-0.1, 0.0, 0.1])       # flap at its 0 lock
P1, U1, M1 = np.array([0.1, 0.25, 0.5]), np.array([0.4, 0.0, 0.1]), 3.0
U2, M2 = np.array([0.3, 0.0, 0.0]), 2.0
P3, U3, M3 = np.array([0.1, -0.25, 0.5]), np.array([0.0, 0.0, 0.2]), 4.0
MAST_LOCK = 0.1


def pm_urdf(l1_kind='revolute'):
    """Return the point-mass robot's URDF (``l1_kind``: revolute or continuous)."""
    mass, com, inertia = BASE
    return _urdf('pm', [
        _link('base_link', mass, com, np.diag(inertia)),
        _link('mast_link', MAST_MASS),
        _joint('mast_joint', 'prismatic', 'base_link', 'mast_link', MAST_AT,
               axis=(1.0, 0.0, 0.0)),
        _link('flap_link', FLAP_MASS, (0.1, 0.0, 0.0)),
        _joint('flap_joint', 'revolute', 'base_link', 'flap_link', (-0.2, 0.0, 0.1)),
        _link('l1_link', M1, U1), _joint('l1', l1_kind, 'base_link', 'l1_link', P1),
        _link('l2_link', M2, U2),
        _joint('l2', 'revolute', 'l1_link', 'l2_link', U1, axis=(0.0, 1.0, 0.0)),
        _link('l_ee'), _joint('l_ee_joint', 'fixed', 'l2_link', 'l_ee', U2),
        _link('r1_link', M3, U3), _joint('r1', 'prismatic', 'base_link', 'r1_link', P3),
        _link('r_ee'), _joint('r_ee_joint', 'fixed', 'r1_link', 'r_ee', U3),
    ])


def pm_config(**changes):
    """Return the point-mass robot's config mapping (top-level fields replaced by changes)."""
    config = {
        'name': 'pm', 'urdf': 'pm.urdf', 'base_frame': 'base_link',
        'arms': [{'name': 'left', 'end_effector': 'l_ee', 'joints': ['l1', 'l2'],
                  'payload': {'mass': 1.5, 'com': [0.0, 0.0, 0.0]}},
                 {'name': 'right', 'end_effector': 'r_ee', 'joints': ['r1']}],
        'locked_joints': {'mast_joint': MAST_LOCK},
        'contacts': {'points': copy.deepcopy(CONTACTS)},
        'reference_postures': {'home': {'l2': 0.3}},
        'tom_norm': {'reference_posture': 'home'},
    }
    config.update(changes)
    return {'robot': config}


def build(folder, urdf, config, platform_inertia=None):
    """Write a URDF and its config to ``folder``; return the robot and its evaluator."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f'{config["robot"]["name"]}.urdf').write_text(urdf)
    path = folder / f'{config["robot"]["name"]}.yaml'
    path.write_text(yaml.safe_dump(config))
    robot = RobotModel.from_config(load_robot_config(path))
    return robot, StabilityEvaluator(robot, platform_inertia)


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
    """Return a module-wide temporary folder."""
    return tmp_path_factory.mktemp('robots')


@pytest.fixture(scope='module')
def pm(folder):
    """Return the point-mass robot and its evaluator (do not change its payloads)."""
    return build(folder / 'pm', pm_urdf(), pm_config())


# -- hand kinematics and Newton-Euler ---------------------------------------------------------


def rot_z(angle):
    """Return the rotation matrix about z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle):
    """Return the rotation matrix about y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pm_masses(q, dq=(0.0, 0.0, 0.0), ddq=(0.0, 0.0, 0.0), payload=(1.5, (0.0, 0.0, 0.0))):
    """
    Return the point masses of the point-mass robot as (m, r, dr/dt, d²r/dt²) in B.

    Velocities and accelerations are relative to the platform (rigid-body chain rules
    written out by hand); the platform's point masses come first, at rest.
    """
    q1, q2, q3 = q
    dq1, dq2, dq3 = dq
    ddq1, ddq2, ddq3 = ddq
    zero = np.zeros(3)
    z = np.array([0.0, 0.0, 1.0])
    masses = [(BASE[0], BASE[1], zero, zero),
              (MAST_MASS, MAST_AT + [MAST_LOCK, 0.0, 0.0], zero, zero),
              (FLAP_MASS, FLAP_AT, zero, zero)]
    r1_rot = rot_z(q1)
    w1, al1 = dq1 * z, ddq1 * z
    arm1 = r1_rot @ U1
    r1 = P1 + arm1
    v1 = np.cross(w1, arm1)
    a1 = np.cross(al1, arm1) + np.cross(w1, np.cross(w1, arm1))
    masses.append((M1, r1, v1, a1))
    r2_rot = r1_rot @ rot_y(q2)
    axis2 = r1_rot @ [0.0, 1.0, 0.0]
    w2 = w1 + dq2 * axis2
    al2 = al1 + ddq2 * axis2 + np.cross(w1, dq2 * axis2)
    for mass, local in ((M2, U2), (payload[0], U2 + np.asarray(payload[1]))):
        arm = r2_rot @ local
        masses.append((mass, r1 + arm, v1 + np.cross(w2, arm),
                       a1 + np.cross(al2, arm) + np.cross(w2, np.cross(w2, arm))))
    masses.append((M3, P3 + U3 + [0.0, 0.0, q3], dq3 * z, ddq3 * z))
    return masses


def hand_wrench(masses, twist=None, accel=None, gravity=GRAVITY, inertias=()):
    """
    Return the ground wrench [f; n_O] on a robot of point masses, by Newton-Euler.

    A point at r (relative velocity u, acceleration b) on a platform with twist [v; ω] and
    acceleration [a; α] (a the derivative of v's components in B) has the inertial
    acceleration a + ω × v + α × r + ω × (ω × r) + 2 ω × u + b.  ``inertias`` are rotational
    inertias (about their own centres of mass) rigidly attached to the platform.
    """
    twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=float)
    accel = np.zeros(6) if accel is None else np.asarray(accel, dtype=float)
    v, w = twist[:3], twist[3:]
    a_origin, alpha = accel[:3] + np.cross(w, v), accel[3:]
    force, moment = np.zeros(3), np.zeros(3)
    for mass, r, u, b in masses:
        acc = a_origin + np.cross(alpha, r) + np.cross(w, np.cross(w, r)) \
            + 2.0 * np.cross(w, u) + b
        f = mass * (acc - gravity)
        force += f
        moment += np.cross(r, f)
    for inertia in inertias:
        moment += inertia @ alpha + np.cross(w, inertia @ w)
    return np.concatenate([force, moment])


def hand_tom(wrench):
    """Return the moment of the ground wrench about each rectangle edge, a_i·(n_O - p_i × f)."""
    return np.array([np.dot(a, wrench[3:] - np.cross(p, wrench[:3])) for p, a in EDGES])


def weight_tom(masses, g=G):
    """Return TOM_i = g sum_k m_k d_i(r_k) (a robot at rest on flat ground)."""
    return sum(g * m * distances(r) for m, r, _, _ in masses)


def com_of(masses):
    """Return the total mass and centre of mass."""
    total = sum(m for m, _, _, _ in masses)
    return total, sum(m * r for m, r, _, _ in masses) / total


joint_values = st.tuples(st.floats(-3.2, 3.2), st.floats(-3.2, 3.2), st.floats(-0.3, 0.3))
joint_rates = st.tuples(*(st.floats(-3.0, 3.0) for _ in range(3)))
screws = st.tuples(*(st.floats(-1.5, 1.5) for _ in range(6)))


# -- the point-mass robot, by hand -----------------------------------------------------------


def test_point_mass_robot_polygon(pm):
    """Number the rectangle's axes left, back, right, front as in the hand formulas."""
    robot, _ = pm
    for i, (point, axis) in enumerate(EDGES):
        np.testing.assert_allclose(robot.polygon.vertices[i], point)
        np.testing.assert_allclose(robot.polygon.axes[i], axis, atol=1e-15)
    mass, com = com_of(pm_masses((0.0, 0.0, 0.0)))
    assert robot.total_mass == pytest.approx(mass)
    platform = robot.model.inertias[1]
    assert platform.mass == pytest.approx(BASE[0] + MAST_MASS + FLAP_MASS)


@SETTINGS
@given(joint_values)
def test_rest_tom_is_weight_times_distance(pm, q):
    """At rest TOM_i = g sum_k m_k d_i(r_k); the ZMP is the CoM's ground projection."""
    _, ev = pm
    masses = pm_masses(q)
    result = ev.evaluate(np.array(q))
    expected = weight_tom(masses)
    np.testing.assert_allclose(result.tom, expected, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(result.margins, expected / ev.tom_norm, rtol=1e-10, atol=1e-12)
    # The critical axis by its value: symmetric postures (q_1 = 0) tie two axes exactly.
    assert expected[result.critical_axis] == pytest.approx(expected.min(), rel=1e-10, abs=1e-9)
    assert result.margin == pytest.approx(expected.min() / ev.tom_norm, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(result.critical_edge, ev.polygon.edge(result.critical_axis))
    mass, com = com_of(masses)
    np.testing.assert_allclose(result.contact_wrench[:3], [0.0, 0.0, mass * G], atol=1e-9)
    np.testing.assert_allclose(result.zmp, [com[0], com[1], 0.0], atol=1e-12)
    if expected.min() > 0.0:
        assert result.zmp_distance == pytest.approx(distances(com).min(), abs=1e-12)
    else:
        assert result.zmp_distance == pytest.approx(ev.polygon.signed_distance(
            np.array([com[0], com[1], 0.0])), abs=1e-12)
        assert result.zmp_distance <= 0.0


def test_tom_norm_of_point_mass_robot_by_hand(pm):
    """Normalise by the minimum rest TOM in the home posture (l2 = 0.3), payload excluded."""
    robot, ev = pm
    masses = pm_masses((0.0, 0.3, 0.0), payload=(0.0, (0.0, 0.0, 0.0)))
    assert ev.tom_norm == pytest.approx(weight_tom(masses).min(), rel=1e-12)
    assert robot.payloads['left'] == Payload(1.5, (0.0, 0.0, 0.0))


@SETTINGS
@given(joint_values, st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.floats(-4.0, 4.0))
def test_platform_linear_acceleration(pm, q, ax, ay, az):
    """
    Add the d'Alembert force -M a at the CoM height h to the weight.

    Accelerating forward (a_x > 0) loads the rear contacts: TOM_front grows by M a_x h and
    TOM_back drops by as much; braking (a_x < 0) lowers the front margin.  Sideways likewise;
    a vertical acceleration scales every TOM by (g + a_z) / g.
    """
    _, ev = pm
    masses = pm_masses(q)
    mass, com = com_of(masses)
    height = com[2]
    result = ev.evaluate(np.array(q), accel=[ax, ay, az, 0.0, 0.0, 0.0])
    rest = weight_tom(masses, G + az)
    expected = rest + mass * height * np.array([ay, -ax, -ay, ax])
    np.testing.assert_allclose(result.tom, expected, rtol=1e-10, atol=1e-9)
    zmp = com[:2] - np.array([ax, ay]) * height / (G + az)
    np.testing.assert_allclose(result.zmp, [zmp[0], zmp[1], 0.0], atol=1e-12)


def test_braking_tips_over_the_front_axis(pm):
    """Brake hard enough and the front axis becomes critical with a negative margin."""
    _, ev = pm
    q = np.zeros(3)
    masses = pm_masses(q)
    mass, com = com_of(masses)
    # TOM_front = M (g d_front(c) + a_x h) = 0 at a_x = -g d_front / h
    ax_tip = -G * distances(com)[FRONT] / com[2]
    assert ev.evaluate(q, accel=[0.9 * ax_tip, 0, 0, 0, 0, 0]).tom[FRONT] > 0.0
    result = ev.evaluate(q, accel=[1.1 * ax_tip, 0, 0, 0, 0, 0])
    assert result.critical_axis == FRONT
    assert result.margin < 0.0
    assert result.zmp[0] > 0.5 and result.zmp_distance < 0.0
    assert result.zmp_distance == pytest.approx(0.5 - result.zmp[0], abs=1e-12)


@pytest.mark.parametrize('speed', [0.5, -2.0, 3.0])
def test_centripetal_force_of_spinning_arm(pm, speed):
    """
    Spin the left arm (pointing left, q1 = 90°) at ω: its masses pull outward m ω² ρ.

    The d'Alembert force m ω² ρ at the mass height h acts along +y: TOM_left drops by
    ω² sum m ρ h and TOM_right rises by as much; front and back do not change.
    """
    _, ev = pm
    q = np.array([math.pi / 2, 0.0, 0.0])
    dq = np.array([speed, 0.0, 0.0])
    rest = ev.evaluate(q).tom
    result = ev.evaluate(q, dq)
    # radii from the l1 axis and heights above ground: mass 1, mass 2, payload (1.5 kg)
    moment = speed ** 2 * (M1 * 0.4 * 0.6 + M2 * 0.7 * 0.6 + 1.5 * 0.7 * 0.6)
    np.testing.assert_allclose(result.tom - rest, [-moment, 0.0, moment, 0.0], atol=1e-9)


@pytest.mark.parametrize('acceleration', [1.0, -4.0])
def test_tangential_force_of_accelerating_arm(pm, acceleration):
    """
    Accelerate the left arm (pointing forward, q1 = 0) at α about z.

    Its masses accelerate sideways at α ρ: the ground pushes them along +y at height h, so
    TOM_left changes by +α sum m ρ h and TOM_right by the opposite; front/back unchanged.
    """
    _, ev = pm
    q = np.zeros(3)
    ddq = np.array([acceleration, 0.0, 0.0])
    rest = ev.evaluate(q).tom
    result = ev.evaluate(q, ddq=ddq)
    moment = acceleration * (M1 * 0.4 * 0.6 + M2 * 0.7 * 0.6 + 1.5 * 0.7 * 0.6)
    np.testing.assert_allclose(result.tom - rest, [moment, 0.0, -moment, 0.0], atol=1e-9)


def test_vertical_accelerations_of_elbow_and_lift(pm):
    """
    Accelerate the elbow l2 (about y) and the prismatic lift r1 (along z).

    At q = 0 the elbow's masses (0.3 m out along x) accelerate downwards at 0.3 β: their
    weight is lightened to m (g - 0.3 β).  The lift's 4 kg weighs m (g + c).
    """
    _, ev = pm
    q = np.zeros(3)
    beta, lift = 2.5, -3.0
    rest = ev.evaluate(q).tom
    result = ev.evaluate(q, ddq=[0.0, beta, lift])
    elbow = (M2 + 1.5) * -0.3 * beta * distances(P1 + U1 + U2)
    lifted = M3 * lift * distances(P3 + U3)
    np.testing.assert_allclose(result.tom - rest, elbow + lifted, atol=1e-9)


@pytest.mark.parametrize('slope', [0.1, -0.25, 0.4])
def test_tilted_gravity(pm, slope):
    """
    Give gravity g (sin β, 0, -cos β) (the robot facing down a slope of β).

    TOM_front = g sum m (cos β d_front - sin β h), TOM_back = g sum m (cos β d_back +
    sin β h), sides scale by cos β; the ZMP moves forward to x_c + h tan β.
    """
    _, ev = pm
    q = np.array([0.4, -0.7, 0.1])
    masses = pm_masses(q)
    mass, com = com_of(masses)
    gravity = G * np.array([math.sin(slope), 0.0, -math.cos(slope)])
    result = ev.evaluate(q, gravity=gravity)
    level = weight_tom(masses)
    tilt = G * math.sin(slope) * mass * com[2]
    expected = math.cos(slope) * level + np.array([0.0, tilt, 0.0, -tilt])
    np.testing.assert_allclose(result.tom, expected, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(result.zmp, [com[0] + com[2] * math.tan(slope), com[1], 0.0],
                               atol=1e-12)


@SETTINGS
@given(joint_values, joint_rates, joint_rates, screws, screws,
       st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-11.0, -7.0)))
def test_random_state_matches_hand_newton_euler(pm, q, dq, ddq, twist, accel, gravity):
    """Match RNEA with point-mass Newton-Euler in any state, platform motion included."""
    _, ev = pm
    masses = pm_masses(q, dq, ddq)
    expected_wrench = hand_wrench(masses, twist, accel, np.array(gravity), [BASE[2]])
    result = ev.evaluate(np.array(q), dq, ddq, twist, accel, gravity)
    scale = 1.0 + np.abs(expected_wrench).max()
    np.testing.assert_allclose(result.contact_wrench, expected_wrench, rtol=1e-10,
                               atol=1e-10 * scale)
    np.testing.assert_allclose(result.tom, hand_tom(expected_wrench), rtol=1e-10,
                               atol=1e-10 * scale)


@SETTINGS
@given(joint_values, joint_rates, joint_rates, screws, screws,
       st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-11.0, -7.0)))
def test_tom_is_normal_force_times_zmp_distance(pm, q, dq, ddq, twist, accel, gravity):
    """TOM_i = (ν·f) d_i(ZMP); the ZMP lies on the ground with no in-plane moment about it."""
    _, ev = pm
    result = ev.evaluate(np.array(q), dq, ddq, twist, accel, gravity)
    force, moment = result.contact_wrench[:3], result.contact_wrench[3:]
    if force[2] <= 1e-6:
        assert np.all(np.isnan(result.zmp)) and math.isnan(result.zmp_distance)
        return
    zmp = result.zmp
    assert zmp[2] == pytest.approx(0.0, abs=1e-12)
    about_zmp = moment - np.cross(zmp, force)
    np.testing.assert_allclose(about_zmp[:2], 0.0, atol=1e-9 * (1.0 + np.abs(moment).max()))
    np.testing.assert_allclose(result.tom, force[2] * distances(zmp), rtol=1e-9,
                               atol=1e-9 * (1.0 + np.abs(result.tom).max()))
    inside = distances(zmp).min()
    if inside >= 0.0:
        assert result.zmp_distance == pytest.approx(inside, abs=1e-12)
    else:
        gap = np.maximum([zmp[0] - 0.5, -0.4 - zmp[0]], 0.0).max(), \
            np.maximum([zmp[1] - 0.4, -0.4 - zmp[1]], 0.0).max()
        assert result.zmp_distance == pytest.approx(-math.hypot(*gap), abs=1e-12)
    assert np.sign(result.margin) == np.sign(result.zmp_distance) \
        or max(abs(result.margin), abs(result.zmp_distance)) <= 1e-12   # 0 within rounding


# -- the sign of the moment term -------------------------------------------------------------

ROTOR_J = 0.5            # rotor inertia about its spin axis y [kg·m²]


def rotor_urdf():
    """Return a 20 kg platform carrying a 2 kg rotor spinning about y, CoM on its axis."""
    return _urdf('rotor', [
        _link('base_link', 20.0, (0.0, 0.0, 0.15), (0.6, 0.6, 0.9)),
        _link('rotor_link', 2.0, (0.0, 0.0, 0.0), (0.3, ROTOR_J, 0.3)),
        _joint('spin', 'revolute', 'base_link', 'rotor_link', (0.0, 0.0, 0.6),
               axis=(0.0, 1.0, 0.0)),
    ])


@pytest.fixture(scope='module')
def rotor(folder):
    """Return the rotor robot and its evaluator."""
    config = {'robot': {'name': 'rotor', 'urdf': 'rotor.urdf', 'base_frame': 'base_link',
                        'arms': [{'name': 'rotor', 'joints': ['spin']}],
                        'contacts': {'points': CONTACTS}, 'tom_norm': 100.0}}
    return build(folder / 'rotor', rotor_urdf(), config)


def test_pure_moment_outward_lowers_the_margin(pm):
    """Lower TOM_i by τ when a pure moment τ a_i (tipping outward over axis i) is added."""
    _, ev = pm
    rest = ev.evaluate(np.zeros(3))
    for i, (_, axis) in enumerate(EDGES):
        tau = 7.0
        # the ground must resist the moment: it supplies -τ a_i more about every point
        wrench = rest.contact_wrench + np.concatenate([np.zeros(3), -tau * np.array(axis)])
        pushed = ev.from_wrench(wrench)
        expected = rest.tom - tau * np.array([np.dot(axis, a) for _, a in EDGES])
        np.testing.assert_allclose(pushed.tom, expected, atol=1e-9)
        assert pushed.tom[i] == pytest.approx(rest.tom[i] - tau)
        assert pushed.margins[i] < rest.margins[i]


@pytest.mark.parametrize('acceleration', [-4.0, 3.0])
def test_rotor_reaction_moment(rotor, acceleration):
    """
    Spin up the rotor at α about y: the platform feels -J α y, the ground supplies +J α y.

    For α < 0 the reaction pitches the platform forward: TOM_front drops by J |α| and
    TOM_back rises by as much; the sides do not change (no force, CoM on the axis).
    """
    _, ev = rotor
    rest = ev.evaluate([0.0])
    result = ev.evaluate([0.0], ddq=[acceleration])
    change = ROTOR_J * acceleration
    np.testing.assert_allclose(result.tom - rest.tom, [0.0, -change, 0.0, change], atol=1e-12)
    np.testing.assert_allclose(rest.tom, weight_tom([(20.0, np.zeros(3), 0, 0),
                                                     (2.0, np.zeros(3), 0, 0)]), rtol=1e-12)
    # the rotor's wrench on the platform, about its mount (0, 0, 0.6): weight, -J α y
    wrench = ev.mount_wrenches([0.0], ddq=[acceleration])['rotor']
    mount = np.array([0.0, 0.0, 0.6])
    np.testing.assert_allclose(wrench[:3], [0.0, 0.0, -2.0 * G], atol=1e-12)
    np.testing.assert_allclose(wrench[3:] - np.cross(mount, wrench[:3]),
                               [0.0, -change, 0.0], atol=1e-12)


def test_rotor_gyroscopic_moment(rotor):
    """
    Yaw the platform at Ω while the rotor spins at ω: the ground supplies -J ω Ω x.

    The rotor's angular momentum J ω y turns with the platform; the left axis (a = -x)
    gains J ω Ω, the right axis loses as much.
    """
    _, ev = rotor
    spin, yaw = 30.0, 0.8
    rest = ev.evaluate([0.0]).tom
    result = ev.evaluate([0.0], dq=[spin], twist=[0.0, 0.0, 0.0, 0.0, 0.0, yaw])
    gyro = ROTOR_J * spin * yaw
    np.testing.assert_allclose(result.tom - rest, [gyro, 0.0, -gyro, 0.0], atol=1e-9)


def _mount_points(ev, robot, q):
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, robot.configuration(q))
    return {arm: data.oMi[j].translation.copy() for arm, j in robot.mount_joint_ids.items()}


def equation_11(ev, robot, q, dq, ddq, moment_sign):
    """
    Return eq. (11) from the platform's weight and the arms' mount wrenches.

    TOM_i = (f_g × l_i)·a_i + sum_arms [(f_M × d_i)·a_i + s m_M·a_i], with l_i and d_i the
    levers from a point p_i of the axis to the platform CoM and to the mount, m_M the arm's
    moment on the platform about its mount; s = +1 as printed, s = -1 corrected.
    """
    platform = robot.model.inertias[1]
    weight = platform.mass * ev.default_gravity
    mounts = _mount_points(ev, robot, q)
    wrenches = ev.mount_wrenches(q, dq, ddq)
    tom = []
    for p, a in zip(robot.polygon.vertices, robot.polygon.axes):
        value = np.cross(weight, platform.lever - p) @ a
        for arm, wrench in wrenches.items():
            force = wrench[:3]
            moment = wrench[3:] - np.cross(mounts[arm], force)    # about the mount
            value += np.cross(force, mounts[arm] - p) @ a + moment_sign * (moment @ a)
        tom.append(value)
    return np.array(tom)


def test_printed_equation_11_sign_disagrees_with_newton_euler(rotor):
    """Match eq. (11) with -m_M·a (corrected), not with +m_M·a (printed), on the rotor."""
    robot, ev = rotor
    q, dq, ddq = np.array([0.3]), np.array([2.0]), np.array([-4.0])
    tom = ev.evaluate(q, dq, ddq).tom
    corrected = equation_11(ev, robot, q, dq, ddq, -1.0)
    printed = equation_11(ev, robot, q, dq, ddq, +1.0)
    np.testing.assert_allclose(corrected, tom, atol=1e-10)
    # the printed sign is off by 2 m_M·a_i = 2 J α (front) on this robot
    np.testing.assert_allclose(printed - tom, [0.0, -2 * ROTOR_J * 4.0, 0.0, 2 * ROTOR_J * 4.0],
                               atol=1e-10)


def test_printed_equation_11_on_reference_robot():
    """Match eq. (11) with -m_M·a on the reference robot in random arm motions."""
    robot = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    ev = StabilityEvaluator(robot)
    rng = np.random.default_rng(11)
    worst_printed = 0.0
    for _ in range(20):
        q, dq, ddq = rng.uniform(-3.0, 3.0, (3, robot.n_joints))
        tom = ev.evaluate(q, dq, ddq).tom
        corrected = equation_11(ev, robot, q, dq, ddq, -1.0)
        printed = equation_11(ev, robot, q, dq, ddq, +1.0)
        np.testing.assert_allclose(corrected, tom, rtol=1e-10, atol=1e-9)
        moments = sum(w[3:] - np.cross(_mount_points(ev, robot, q)[arm], w[:3])
                      for arm, w in ev.mount_wrenches(q, dq, ddq).items())
        np.testing.assert_allclose(printed - tom, 2.0 * robot.polygon.axes @ moments,
                                   rtol=1e-9, atol=1e-9)
        worst_printed = max(worst_printed, np.abs(printed - tom).max())
    assert worst_printed > 10.0          # [N·m]: the printed sign is not a small error


# -- paper mode (platform_inertia=False) ------------------------------------------------------


@pytest.fixture(scope='module')
def pm_paper(pm):
    """Return an evaluator without the platform's own inertia on the same robot."""
    robot, _ = pm
    return StabilityEvaluator(robot, platform_inertia=False)


def _same_result(a, b, rtol=1e-12, atol=1e-12):
    for name in ('tom', 'margins', 'margin', 'critical_edge', 'contact_wrench', 'zmp',
                 'zmp_distance'):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=rtol, atol=atol,
                                   equal_nan=True, err_msg=name)
    np.testing.assert_array_equal(a.valid, b.valid)
    # The critical axis by its value (a tie, e.g. of a symmetric state, may go either way):
    # each result's axis is a minimal axis of the other's margins.
    for x, y in ((a, b), (b, a)):
        axis, valid = np.atleast_1d(x.critical_axis), np.atleast_1d(x.valid)
        np.testing.assert_array_equal(axis < 0, ~valid)
        chosen = np.take_along_axis(np.atleast_2d(y.margins), np.maximum(axis, 0)[:, None], 1)
        np.testing.assert_allclose(chosen[valid, 0], np.atleast_1d(y.margin)[valid],
                                   rtol=rtol, atol=atol, err_msg='critical_axis')


@SETTINGS
@given(joint_values, joint_rates, joint_rates,
       st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-11.0, -7.0)))
def test_paper_mode_equals_full_mode_without_platform_motion(pm, pm_paper, q, dq, ddq,
                                                             gravity):
    """Give the same results with and without platform inertia when the platform is still."""
    _, ev = pm
    _same_result(pm_paper.evaluate(np.array(q), dq, ddq, gravity=gravity),
                 ev.evaluate(np.array(q), dq, ddq, gravity=gravity), rtol=1e-12, atol=1e-9)


@SETTINGS
@given(joint_values, joint_rates, joint_rates, screws, screws)
def test_paper_mode_drops_exactly_the_platform_dalembert_wrench(pm, pm_paper, q, dq, ddq,
                                                                twist, accel):
    """
    Differ from full mode by the platform body's own inertial wrench only.

    The platform body is the base link with the locked mast and flap merged in: 46 kg at
    their common CoM, the base's rotational inertia (point masses add only through their
    positions).  Its wrench m a_c, c × m a_c + I α + ω × I ω is computed by hand.
    """
    _, ev = pm
    platform = [(BASE[0], BASE[1], np.zeros(3), np.zeros(3)),
                (MAST_MASS, MAST_AT + [MAST_LOCK, 0.0, 0.0], np.zeros(3), np.zeros(3)),
                (FLAP_MASS, FLAP_AT, np.zeros(3), np.zeros(3))]
    own = hand_wrench(platform, twist, accel, np.zeros(3), [BASE[2]])
    full = ev.evaluate(np.array(q), dq, ddq, twist, accel)
    paper = pm_paper.evaluate(np.array(q), dq, ddq, twist, accel)
    scale = 1.0 + np.abs(own).max()
    np.testing.assert_allclose(full.contact_wrench - paper.contact_wrench, own,
                               atol=1e-10 * scale)
    np.testing.assert_allclose(full.tom - paper.tom, hand_tom(own), atol=1e-10 * scale)
    batch = pm_paper.evaluate_batch(np.array([q]), np.array([dq]), np.array([ddq]),
                                    np.array([twist]), np.array([accel]))
    np.testing.assert_allclose(batch.tom[0], paper.tom, rtol=1e-12, atol=1e-9)
    modular = pm_paper.contact_wrench_modular(np.array(q), dq, ddq, twist, accel)
    np.testing.assert_allclose(modular, paper.contact_wrench, rtol=1e-12, atol=1e-9)


def test_paper_mode_from_config(folder):
    """Take the default mode from the config's platform_inertia field."""
    robot, ev = build(folder / 'pm_paper', pm_urdf(), pm_config(platform_inertia=False))
    assert ev.platform_inertia is False
    assert StabilityEvaluator(robot, platform_inertia=True).platform_inertia is True


# -- real robots: modular, whole body and centroidal wrenches ----------------------------------


def _random_state(rng, robot):
    n = robot.n_joints
    return {'q': rng.uniform(-math.pi, math.pi, n), 'dq': rng.uniform(-2.0, 2.0, n),
            'ddq': rng.uniform(-5.0, 5.0, n), 'twist': rng.uniform(-1.0, 1.0, 6),
            'accel': rng.uniform(-3.0, 3.0, 6),
            'gravity': np.array([0.0, 0.0, -G]) + rng.uniform(-3.0, 3.0, 3)}


@pytest.mark.parametrize('name', ['reference_dual_arm', 'tiago_dual'])
def test_modular_whole_body_and_centroidal_agree(name):
    """Agree within 1e-9 relative on the ground wrench and TOM over 200 random states."""
    robot = RobotModel.load(ROBOTS / f'{name}.yaml')
    ev = StabilityEvaluator(robot)
    paper = StabilityEvaluator(robot, platform_inertia=False)
    rng = np.random.default_rng(2021)
    for k in range(200):
        if k % 20 == 0:
            for arm in robot.payloads:
                ev.set_payload(arm, rng.uniform(0.0, 5.0), rng.uniform(-0.1, 0.1, 3))
        state = _random_state(rng, robot)
        whole = ev.contact_wrench(**state)
        scale = np.abs(whole).max()
        for other in (ev.contact_wrench_modular(**state), ev.contact_wrench_centroidal(**state)):
            np.testing.assert_allclose(other, whole, rtol=1e-9, atol=1e-9 * scale)
            np.testing.assert_allclose(ev.from_wrench(other).tom, ev.from_wrench(whole).tom,
                                       rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(paper.contact_wrench_modular(**state),
                                   paper.contact_wrench(**state), rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(ev.evaluate(**state).tom, whole @ robot.polygon.plucker.T,
                                   rtol=1e-12, atol=1e-12 * scale)


# -- symmetries ------------------------------------------------------------------------------

MIRROR = np.diag([1.0, -1.0, 1.0])
PENTAGON = [[0.6, 0.0, 0.0], [0.3, 0.4, 0.0], [-0.4, 0.35, 0.0], [-0.4, -0.35, 0.0],
            [0.3, -0.4, 0.0]]


def _mirrored_parts(side):
    """Return one arm's links and joints; the right arm is the left one mirrored in y = 0."""
    s = 1.0 if side == 'left' else -1.0

    def xyz(x, y, z):
        return (x, s * y, z)

    def rpy(roll, pitch, yaw):               # M R M for R = Rz(yaw) Ry(pitch) Rx(roll)
        return (s * roll, pitch, s * yaw)

    def inertia(ixx, iyy, izz, ixy, ixz, iyz):   # M I M
        return (ixx, iyy, izz, s * ixy, ixz, s * iyz)

    p = side
    return [
        _link(f'{p}_l1', 3.0, xyz(0.2, 0.05, 0.1),
              inertia(0.01, 0.02, 0.015, 0.002, 0.001, -0.003)),
        _joint(f'{p}_j1', 'revolute', 'base_link', f'{p}_l1', xyz(0.15, 0.3, 0.6),
               rpy(0.0, 0.0, 0.3)),
        _link(f'{p}_l2', 2.0, xyz(0.25, 0.02, -0.05),
              inertia(0.02, 0.01, 0.02, -0.001, 0.002, 0.001)),
        _joint(f'{p}_j2', 'revolute', f'{p}_l1', f'{p}_l2', xyz(0.3, 0.05, 0.0),
               rpy(0.3, 0.1, 0.2), axis=(0.0, 1.0, 0.0)),
        _link(f'{p}_l3', 1.0, xyz(0.05, -0.01, 0.0),
              inertia(0.003, 0.004, 0.005, 0.0005, 0.0, 0.0002)),
        _joint(f'{p}_j3', 'prismatic', f'{p}_l2', f'{p}_l3', xyz(0.25, 0.02, 0.0),
               axis=(1.0, 0.0, 0.0)),
        _link(f'{p}_ee'),
        _joint(f'{p}_ee_joint', 'fixed', f'{p}_l3', f'{p}_ee', xyz(0.1, 0.0, 0.0),
               rpy(0.2, 0.0, 0.1)),
    ]


@pytest.fixture(scope='module')
def mirror(folder):
    """Return a dual-arm robot exactly symmetric about its x-z plane, on a symmetric pentagon."""
    urdf = _urdf('mirror', [_link('base_link', 30.0, (0.02, 0.0, 0.25),
                                  (0.9, 1.1, 0.7, 0.0, 0.05, 0.0))]
                 + _mirrored_parts('left') + _mirrored_parts('right'))
    arms = [{'name': side, 'end_effector': f'{side}_ee',
             'joints': [f'{side}_j1', f'{side}_j2', f'{side}_j3']} for side in ('left', 'right')]
    config = {'robot': {'name': 'mirror', 'urdf': 'mirror.urdf', 'base_frame': 'base_link',
                        'arms': arms, 'contacts': {'points': PENTAGON}, 'tom_norm': 150.0}}
    return build(folder / 'mirror', urdf, config)


def _edge_map(polygon, transform, reverses):
    """
    Return j(i): the edge of the polygon that transform maps edge i onto.

    ``reverses``: the transform is a reflection, so it reverses the edges' direction.
    """
    n = polygon.n_axes
    mapping = []
    for i in range(n):
        start, end = transform @ polygon.vertices[i], transform @ polygon.vertices[(i + 1) % n]
        if reverses:
            start, end = end, start
        found = [j for j in range(n) if np.allclose(polygon.vertices[j], start)
                 and np.allclose(polygon.vertices[(j + 1) % n], end)]
        assert len(found) == 1, 'the polygon is not symmetric under the transform'
        mapping.append(found[0])
    return np.array(mapping)


@SETTINGS
@given(st.data())
def test_mirror_symmetric_postures_give_mirrored_margins(mirror, data):
    """Mirror the state in the x-z plane: per-axis TOM permute as the mirrored edges do."""
    robot, ev = mirror
    values = st.floats(-2.0, 2.0)
    left, right = (np.array(data.draw(st.tuples(values, values, values))) for _ in range(2))
    rates = [np.array(data.draw(st.tuples(*(values,) * 6))) for _ in range(2)]
    twist, accel = (np.array(data.draw(st.tuples(*(values,) * 6))) for _ in range(2))
    gravity = np.array([data.draw(st.floats(-2.0, 2.0)), data.draw(st.floats(-2.0, 2.0)), -G])
    masses = (data.draw(st.floats(0.0, 3.0)), data.draw(st.floats(0.0, 3.0)))
    coms = [np.array(data.draw(st.tuples(*(st.floats(-0.1, 0.1),) * 3))) for _ in range(2)]

    def flip(v6):                           # the mirror image of joint vectors: j1 reverses
        sign = np.array([-1.0, 1.0, 1.0])
        return np.concatenate([sign * v6[3:], sign * v6[:3]])

    def mirror_screw(v):
        linear, angular = MIRROR @ v[:3], -MIRROR @ v[3:]
        return np.concatenate([linear, angular])

    q = np.concatenate([left, right])
    ev.set_payload('left', masses[0], coms[0])
    ev.set_payload('right', masses[1], coms[1])
    result = ev.evaluate(q, rates[0], rates[1], twist, accel, gravity)
    # a payload at c in one end-effector frame mirrors to M c in the other one
    ev.set_payload('left', masses[1], MIRROR @ coms[1])
    ev.set_payload('right', masses[0], MIRROR @ coms[0])
    mirrored = ev.evaluate(flip(q), flip(rates[0]), flip(rates[1]), mirror_screw(twist),
                           mirror_screw(accel), MIRROR @ gravity)
    mapping = _edge_map(robot.polygon, MIRROR, reverses=True)
    scale = 1.0 + np.abs(result.tom).max()
    np.testing.assert_allclose(mirrored.tom[mapping], result.tom, rtol=1e-10,
                               atol=1e-10 * scale)
    np.testing.assert_allclose(mirrored.contact_wrench, mirror_screw(result.contact_wrench),
                               rtol=1e-10, atol=1e-10 * scale)
    assert mirrored.margin == pytest.approx(result.margin, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(mirrored.zmp, MIRROR @ result.zmp, atol=1e-9, equal_nan=True)


def test_mirror_edge_map_from_geometry(mirror):
    """Map the pentagon's edges onto themselves as the mirror image says (not hard-coded)."""
    robot, _ = mirror
    mapping = _edge_map(robot.polygon, MIRROR, reverses=True)
    assert sorted(mapping) == list(range(5))
    assert list(mapping) != list(range(5))
    for i, j in enumerate(mapping):
        assert np.allclose(robot.polygon.inward[j], MIRROR @ robot.polygon.inward[i])


def test_reference_robot_half_turn_symmetry():
    """
    Swap the arms and add π to each joint 1: the robot turns by π about z.

    The arm bases are upright at (0, ±0.399, 1.278) and the contact diamond maps onto
    itself, so the per-axis TOM permute as the diamond's edges do under the half turn
    (p_i -> p_{i+2}), with twist, acceleration and gravity rotated (x, y -> -x, -y).
    """
    robot = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    ev = StabilityEvaluator(robot)
    half_turn = np.diag([-1.0, -1.0, 1.0])
    mapping = _edge_map(robot.polygon, half_turn, reverses=False)
    np.testing.assert_array_equal(mapping, [2, 3, 0, 1])
    assert robot.joint_names[0] == 'left_shoulder_pan_joint'
    assert robot.joint_names[6] == 'right_shoulder_pan_joint'

    def turn_joints(v, offset=0.0):
        turned = np.concatenate([v[6:], v[:6]])
        turned[[0, 6]] += offset
        return turned

    def turn_screw(v):
        return np.concatenate([half_turn @ v[:3], half_turn @ v[3:]])

    rng = np.random.default_rng(5)
    for _ in range(40):
        state = _random_state(rng, robot)
        payloads = rng.uniform(0.0, 5.0, 2), rng.uniform(-0.1, 0.1, (2, 3))
        ev.set_payload('left', payloads[0][0], payloads[1][0])
        ev.set_payload('right', payloads[0][1], payloads[1][1])
        result = ev.evaluate(**state)
        ev.set_payload('left', payloads[0][1], payloads[1][1])
        ev.set_payload('right', payloads[0][0], payloads[1][0])
        turned = ev.evaluate(turn_joints(state['q'], math.pi), turn_joints(state['dq']),
                             turn_joints(state['ddq']), turn_screw(state['twist']),
                             turn_screw(state['accel']), half_turn @ state['gravity'])
        scale = 1.0 + np.abs(result.tom).max()
        np.testing.assert_allclose(turned.tom[mapping], result.tom, rtol=1e-10,
                                   atol=1e-10 * scale)
        np.testing.assert_allclose(turned.contact_wrench, turn_screw(result.contact_wrench),
                                   rtol=1e-10, atol=1e-10 * scale)
        # the turned critical axis by its value: the image of a minimal axis
        original = list(mapping).index(turned.critical_axis)
        assert result.margins[original] == pytest.approx(result.margin, rel=1e-10, abs=1e-12)
        np.testing.assert_allclose(turned.zmp, half_turn @ result.zmp, atol=1e-9,
                                   equal_nan=True)


# -- batch evaluation ------------------------------------------------------------------------


def _batch_states(rng, robot, count):
    n = robot.n_joints
    states = {'q': rng.uniform(-math.pi, math.pi, (count, n)),
              'dq': rng.uniform(-2.0, 2.0, (count, n)),
              'ddq': rng.uniform(-8.0, 8.0, (count, n)),
              'twist': rng.uniform(-1.0, 1.0, (count, 6)),
              'accel': rng.uniform(-6.0, 6.0, (count, 6)),
              'gravity': np.array([0.0, 0.0, -G]) + rng.uniform(-3.0, 3.0, (count, 3))}
    states['gravity'][1] = [0.0, 0.0, G]               # pulled off the ground: no ZMP
    states['accel'][4] = [-40.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # tipping: ZMP outside
    return states


def _row(result, k):
    return {name: np.asarray(getattr(result, name))[k] for name in (
        'tom', 'margins', 'margin', 'critical_axis', 'critical_edge', 'contact_wrench', 'zmp',
        'zmp_distance', 'valid')}


@pytest.mark.parametrize('name', ['pm', 'reference_dual_arm'])
def test_batch_equals_single(pm, name):
    """Give row by row the single-state results, invalid rows NaN without touching others."""
    if name == 'pm':
        robot, ev = pm
    else:
        robot = RobotModel.load(ROBOTS / f'{name}.yaml')
        ev = StabilityEvaluator(robot)
    rng = np.random.default_rng(3)
    count = 16
    states = _batch_states(rng, robot, count)
    states['q'][2, 0] = np.nan
    states['dq'][6, -1] = np.nan
    states['ddq'][9, 1] = np.inf
    states['twist'][11, 4] = np.nan
    states['gravity'][13, 0] = np.nan
    invalid = {2, 6, 9, 11, 13}
    batch = ev.evaluate_batch(**states)
    assert batch.tom.shape == (count, robot.polygon.n_axes)
    assert batch.critical_edge.shape == (count, 2, 3)
    np.testing.assert_array_equal(batch.valid, [k not in invalid for k in range(count)])
    for k in range(count):
        single_state = {key: value[k] for key, value in states.items()}
        row = _row(batch, k)
        if k in invalid:
            with pytest.raises(ValueError):
                ev.evaluate(**single_state)
            assert row['critical_axis'] == -1
            for field in ('tom', 'margins', 'margin', 'critical_edge', 'contact_wrench', 'zmp',
                          'zmp_distance'):
                assert np.all(np.isnan(row[field])), field
            continue
        single = ev.evaluate(**single_state)
        for field, value in row.items():
            np.testing.assert_allclose(value, np.asarray(getattr(single, field)), rtol=1e-12,
                                       atol=1e-9, equal_nan=True, err_msg=f'{field} row {k}')
    assert np.all(np.isnan(batch.zmp[1])) and batch.valid[1]
    assert batch.zmp_distance[4] < 0.0 and batch.margin[4] < 0.0
    # a (3,) gravity is shared by all rows, and rows do not depend on their neighbours
    shared = {key: value[[0, 3]] for key, value in states.items() if key != 'gravity'}
    both = ev.evaluate_batch(**shared, gravity=states['gravity'][0])
    alone = ev.evaluate_batch(**{k: v[:1] for k, v in shared.items()},
                              gravity=states['gravity'][0])
    np.testing.assert_allclose(both.tom[0], alone.tom[0], rtol=1e-14)
    np.testing.assert_allclose(both.tom[0], batch.tom[0], rtol=1e-12, atol=1e-9)


def test_batch_without_optional_arguments(pm):
    """Treat missing rates, twist and acceleration as zero and gravity as the default."""
    robot, ev = pm
    q = np.random.default_rng(1).uniform(-1.0, 1.0, (5, robot.n_joints))
    batch = ev.evaluate_batch(q)
    for k in range(5):
        np.testing.assert_allclose(batch.tom[k], ev.evaluate(q[k]).tom, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(batch.tom[k], weight_tom(pm_masses(q[k])), rtol=1e-10)


def test_evaluate_refuses_non_finite_state(pm):
    """Raise ValueError for a NaN or infinite state, instead of returning a NaN margin."""
    _, ev = pm
    for kwargs in ({'q': [np.nan, 0.0, 0.0]}, {'q': np.zeros(3), 'dq': [0.0, np.inf, 0.0]},
                   {'q': np.zeros(3), 'twist': [0, 0, 0, np.nan, 0, 0]},
                   {'q': np.zeros(3), 'gravity': [0.0, np.nan, -G]}):
        with pytest.raises(ValueError):
            ev.evaluate(**kwargs)
    assert ev.evaluate(np.zeros(3)).valid


# -- normalisation ---------------------------------------------------------------------------


def test_tom_norm_from_reference_posture_excludes_payloads():
    """Take TOM_norm as the min rest TOM in 'home' without payload, then restore payloads."""
    robot = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    payloads = robot.payloads
    assert payloads['left'].mass == 5.0 and payloads['right'].mass == 5.0
    ev = StabilityEvaluator(robot)
    assert robot.payloads == payloads
    empty = RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')
    for arm in ('left', 'right'):
        empty.set_payload(arm, Payload())
    check = StabilityEvaluator(empty)
    home = robot.posture('home')
    assert ev.tom_norm == pytest.approx(check.evaluate(home).tom.min(), rel=1e-12)
    assert ev.tom_norm < ev.evaluate(home).tom.min()     # the payloads are back
    result = ev.evaluate(home)
    np.testing.assert_allclose(result.margins, result.tom / ev.tom_norm, rtol=1e-12)


def test_explicit_tom_norm_is_used_as_given():
    """Use a numeric tom_norm as given, whatever the postures."""
    data = yaml.safe_load((ROBOTS / 'reference_dual_arm.yaml').read_text())
    data['robot']['tom_norm'] = 250.0
    robot = RobotModel.from_config(parse_robot_config(data, 'explicit.yaml', ROBOTS))
    ev = StabilityEvaluator(robot)
    assert ev.tom_norm == 250.0
    result = ev.evaluate(robot.posture('zero'))
    np.testing.assert_allclose(result.margins, result.tom / 250.0, rtol=1e-15)
    assert result.margin == pytest.approx(result.tom.min() / 250.0, rel=1e-15)


def test_continuous_joint_equals_revolute(folder, pm):
    """Give the same results for a continuous l1 (cos, sin coordinates) as for a revolute one."""
    robot, ev = pm
    continuous, ev_c = build(folder / 'pm_continuous', pm_urdf('continuous'), pm_config())
    assert continuous.model.nq == robot.model.nq + 1
    rng = np.random.default_rng(8)
    states = _batch_states(rng, robot, 8)
    batch, batch_c = ev.evaluate_batch(**states), ev_c.evaluate_batch(**states)
    _same_result(batch_c, batch, rtol=1e-12, atol=1e-9)
    for k in range(8):
        state = {key: value[k] for key, value in states.items()}
        _same_result(ev_c.evaluate(**state), ev.evaluate(**state), rtol=1e-12, atol=1e-9)


def test_results_do_not_change_with_later_evaluations(pm):
    """Keep a result's wrench, TOM and ZMP when the evaluator is used again."""
    _, ev = pm
    first = ev.evaluate(np.zeros(3))
    kept = {name: np.copy(getattr(first, name)) for name in ('tom', 'contact_wrench', 'zmp')}
    wrench = ev.contact_wrench(np.zeros(3))
    kept_wrench = wrench.copy()
    ev.evaluate(np.ones(3), np.ones(3), np.ones(3), accel=np.ones(6))
    ev.contact_wrench_centroidal(-np.ones(3), np.ones(3))
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(first, name), value, err_msg=name)
    np.testing.assert_array_equal(wrench, kept_wrench)


def test_writing_to_a_result_does_not_corrupt_the_evaluator(pm):
    """Keep the evaluator's edges intact when a caller edits a returned critical edge."""
    _, ev = pm
    result = ev.evaluate(np.zeros(3))
    edge = ev.polygon.edge(result.critical_axis)
    try:
        result.critical_edge[:, 2] += 1.0       # e.g. lifting the edge for a marker
    except ValueError:
        pass                                     # read-only is fine too
    np.testing.assert_array_equal(ev.evaluate(np.zeros(3)).critical_edge, edge)
