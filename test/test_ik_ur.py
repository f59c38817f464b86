"""
Closed-form UR inverse kinematics (tosm_monitor.core.ik_ur) against Pinocchio forward kinematics.

Poses are tool0 in the arm base frame (``left_base_link`` / ``right_base_link``) of the
reference robot, whose Pinocchio model has the platform free-flyer at the identity here.
"""

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from tosm_monitor.core.ik_ur import URKinematics, wrap_angle
from tosm_monitor.core.robot import RobotModel

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
ARMS = ('left', 'right')
POSITION_TOL = 1e-9     # [m]
ROTATION_TOL = 1e-9     # Frobenius norm of the rotation matrix difference (≈ √2 · angle [rad])
N_RANDOM = 3000


@pytest.fixture(scope='module')
def robot():
    return RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')


@pytest.fixture(scope='module')
def kinematics(robot):
    return {arm: URKinematics.from_robot(robot, arm) for arm in ARMS}


def _arm_joints(arm):
    return [f'{arm}_{name}_joint' for name in ('shoulder_pan', 'shoulder_lift', 'elbow',
                                               'wrist_1', 'wrist_2', 'wrist_3')]


def _pinocchio_poses(robot, arm, q):
    """Return tool0 in the arm base frame by Pinocchio for arm joint angles q (n, 6)."""
    model = robot.model
    data = model.createData()
    offset = 6 * ARMS.index(arm)
    monitored = np.zeros((len(q), robot.n_joints))
    monitored[:, offset:offset + 6] = q
    base = model.getFrameId(f'{arm}_base_link')
    tool = model.getFrameId(f'{arm}_tool0')
    poses = np.empty((len(q), 4, 4))
    for k, q_full in enumerate(robot.configurations(monitored)):
        pin.framesForwardKinematics(model, data, q_full)
        poses[k] = (data.oMf[base].actInv(data.oMf[tool])).homogeneous
    return poses


def _pose_errors(poses, targets):
    """Return the position [m] and rotation (Frobenius) errors of poses (..., 4, 4)."""
    position = np.linalg.norm(poses[..., :3, 3] - targets[..., :3, 3], axis=-1)
    rotation = np.linalg.norm(poses[..., :3, :3] - targets[..., :3, :3], axis=(-2, -1))
    return position, rotation


def _random_q(kin, n, seed):
    return np.random.default_rng(seed).uniform(kin.lower, kin.upper, size=(n, 6))


def test_parameters_and_frames(kinematics):
    kin = kinematics['left']
    assert kin.base_frame == 'left_base_link'
    assert kin.tool_frame == 'left_tool0'
    assert kin.joint_names == tuple(_arm_joints('left'))
    expected = {'d1': 0.089159, 'a1': 0.0, 'a2': 0.425, 'a3': 0.39225, 'd4': 0.10915,
                'a4': 0.0, 'd5': 0.09465, 'd6': 0.0823}    # UR5 [m]
    for arm in ARMS:
        params = kinematics[arm].params
        for name, value in expected.items():
            assert params[name] == pytest.approx(value, abs=1e-12), (arm, name)
    # the reference robot's limits: ±2π on every joint (scripts/make_reference_robot.py)
    np.testing.assert_allclose(kin.lower, [-2 * math.pi] * 6, atol=1e-9)
    np.testing.assert_allclose(kin.upper, -kin.lower)


@pytest.mark.parametrize('arm', ARMS)
def test_forward_matches_pinocchio(robot, kinematics, arm):
    kin = kinematics[arm]
    q = _random_q(kin, 300, seed=1)
    q[0] = 0.0
    expected = _pinocchio_poses(robot, arm, q)
    position, rotation = _pose_errors(kin.forward(q), expected)
    assert position.max() < 1e-12
    assert rotation.max() < 1e-12
    assert kin.forward(q[5]).shape == (4, 4)
    assert kin.forward(q.reshape(3, 100, 6)).shape == (3, 100, 4, 4)


def test_forward_of_zero_is_the_stretched_arm(kinematics):
    # Joint zero = UR zero: the arm stretched horizontally along -x of UR's DH 'base' frame,
    # which is +x of base_link (rotated π about z); the flange faces +y.
    pose = kinematics['left'].forward(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3], [0.425 + 0.39225, 0.10915 + 0.0823,
                                             0.089159 - 0.09465], atol=1e-9)
    np.testing.assert_allclose(pose[:3, 2], [0.0, 1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize('arm', ARMS)
def test_round_trip_random_configurations(robot, kinematics, arm):
    kin = kinematics[arm]
    q = _random_q(kin, N_RANDOM, seed=2 + ARMS.index(arm))
    targets = _pinocchio_poses(robot, arm, q)
    solutions, valid = kin.solve(targets)
    assert solutions.shape == (N_RANDOM, 8, 6)
    assert valid.shape == (N_RANDOM, 8)
    assert np.isfinite(solutions[valid]).all()
    assert np.isnan(solutions[~valid]).all()
    assert (solutions[valid] >= np.broadcast_to(kin.lower, solutions.shape)[valid]).all()
    assert (solutions[valid] <= np.broadcast_to(kin.upper, solutions.shape)[valid]).all()

    # Every valid solution reproduces the pose, by the vectorised FK ...
    position, rotation = _pose_errors(kin.forward(np.where(valid[..., None], solutions, 0.0)),
                                      targets[:, None])
    assert position[valid].max() < POSITION_TOL
    assert rotation[valid].max() < ROTATION_TOL
    # ... and by Pinocchio.
    pin_poses = _pinocchio_poses(robot, arm, solutions[valid])
    position, rotation = _pose_errors(pin_poses, np.repeat(targets, 8, axis=0)[valid.ravel()])
    assert position.max() < POSITION_TOL
    assert rotation.max() < ROTATION_TOL

    # The original configuration (wrapped) is among the valid solutions.
    distance = np.abs(wrap_angle(solutions - q[:, None, :])).max(axis=-1)
    assert np.where(valid, distance, np.inf).min(axis=1).max() < 1e-7

    # Generic poses have 8 solutions; the rest are pairs lost to reach, never 1, 3, 5 or 7.
    counts = valid.sum(axis=1)
    assert np.mean(counts == 8) > 0.6
    assert (counts % 2 == 0).all() and (counts >= 2).all()


def test_eight_distinct_solutions_for_a_generic_pose(robot, kinematics):
    kin = kinematics['left']
    q = np.array([[0.3, -1.2, 1.4, -0.6, 0.9, 0.4]])
    solutions, valid = kin.solve(_pinocchio_poses(robot, 'left', q))
    assert valid.all()
    gaps = np.abs(wrap_angle(solutions[0, :, None, :] - solutions[0, None, :, :])).max(axis=-1)
    assert (gaps + np.eye(8) > 1e-3).all()
    # Shoulder branch (bit 2) shares θ1, wrist branch (bit 1) shares θ5 and θ6.
    assert np.ptp(solutions[0, :4, 0]) < 1e-12 and np.ptp(solutions[0, 4:, 0]) < 1e-12
    for start in range(0, 8, 2):
        assert np.ptp(solutions[0, start:start + 2, 4:], axis=0).max() < 1e-12


def test_single_pose_and_batch_shapes(kinematics):
    kin = kinematics['left']
    q = _random_q(kin, 12, seed=3)
    poses = kin.forward(q).reshape(3, 4, 4, 4)
    solutions, valid = kin.solve(poses)
    assert solutions.shape == (3, 4, 8, 6) and valid.shape == (3, 4, 8)
    single, single_valid = kin.solve(poses[1, 2])
    assert single.shape == (8, 6) and single_valid.shape == (8,)
    np.testing.assert_array_equal(single_valid, valid[1, 2])
    np.testing.assert_allclose(single[single_valid], solutions[1, 2][valid[1, 2]])
    with pytest.raises(ValueError):
        kin.solve(np.eye(3))
    with pytest.raises(ValueError):
        kin.forward(np.zeros(5))


def test_unreachable_poses_have_no_solution(kinematics):
    kin = kinematics['left']
    q = _random_q(kin, 200, seed=4)
    poses = kin.forward(q)
    far = poses.copy()
    far[:, :3, 3] *= 5.0 / np.linalg.norm(far[:, :3, 3], axis=-1, keepdims=True)   # 5 m out
    solutions, valid = kin.solve(far)
    assert not valid.any()
    assert np.isnan(solutions).all()
    # A wrist point closer to axis 1 than the shoulder offset d4 is unreachable too.
    inside = np.eye(4)
    inside[:3, 3] = [0.0, 0.0, 0.3]
    inside[:3, :3] = np.diag([1.0, -1.0, -1.0])     # tool z down: wrist point above the tool
    assert not kin.solve(inside)[1].any()


def test_non_finite_poses_have_no_solution(kinematics):
    kin = kinematics['left']
    poses = np.repeat(kin.forward(np.array([0.3, -1.2, 1.4, -0.6, 0.9, 0.4]))[None], 3, axis=0)
    poses[0, 0, 3] = np.nan
    poses[1, 1, 1] = np.inf
    with np.errstate(all='raise'):
        solutions, valid = kin.solve(poses)
    np.testing.assert_array_equal(valid.sum(axis=1), [0, 0, 8])
    assert np.isnan(solutions[:2]).all()


@pytest.mark.parametrize('joint, value', [
    (4, 0.0), (4, math.pi), (4, 1e-12), (4, 1e-6), (4, -1e-4),      # wrist singular / near
    (2, 0.0), (2, 1e-9), (2, 1e-5), (2, math.pi), (2, -math.pi),    # elbow stretched / folded
    (2, math.pi - 1e-9), (1, -math.pi / 2), (3, -math.pi / 2),
])
def test_singular_and_boundary_poses(robot, kinematics, joint, value):
    kin = kinematics['left']
    rng = np.random.default_rng(5)
    q = rng.uniform(-math.pi, math.pi, size=(50, 6))
    q[:, 2] = rng.uniform(-3.0, 3.0, size=50)
    q[:, joint] = value
    targets = _pinocchio_poses(robot, 'left', q)
    with np.errstate(all='raise'):
        solutions, valid = kin.solve(targets)
    assert np.isfinite(solutions[valid]).all()
    assert np.isnan(solutions[~valid]).all()
    position, rotation = _pose_errors(kin.forward(np.where(valid[..., None], solutions, 0.0)),
                                      targets[:, None])
    assert position[valid].max(initial=0.0) < POSITION_TOL
    assert rotation[valid].max(initial=0.0) < ROTATION_TOL
    if joint == 4 and abs(math.sin(value)) < kin.singular_tol:
        # Axis 6 parallel to axes 2-4: that shoulder branch's 4 solutions are a continuum.
        assert (valid.sum(axis=1) <= 4).all()
    else:
        # Away from the wrist singularity the original configuration is found.
        distance = np.abs(wrap_angle(solutions - q[:, None, :])).max(axis=-1)
        assert np.where(valid, distance, np.inf).min(axis=1).max() < 1e-4


def test_joint_limits_wrap_and_exclude(robot, kinematics):
    base = kinematics['left']
    model = pin.Model(robot.model)
    pan = model.joints[model.getJointId('left_shoulder_pan_joint')].idx_q
    elbow = model.joints[model.getJointId('left_elbow_joint')].idx_q
    model.lowerPositionLimit[pan], model.upperPositionLimit[pan] = 0.5, 0.5 + 2 * math.pi
    model.lowerPositionLimit[elbow], model.upperPositionLimit[elbow] = -1.0, 1.0
    limited = URKinematics(model, base.joint_names, 'left_base_link', 'left_tool0')
    poses = base.forward(_random_q(base, 500, seed=6))
    free, free_valid = base.solve(poses)
    solutions, valid = limited.solve(poses)
    assert valid.any() and (free_valid & ~valid).any()
    assert not (valid & ~free_valid).any()
    inside = free_valid & (np.abs(free[..., 2]) <= 1.0)
    np.testing.assert_array_equal(valid, inside)
    assert ((solutions[valid, 0] >= 0.5) & (solutions[valid, 0] <= 0.5 + 2 * math.pi)).all()
    np.testing.assert_allclose(wrap_angle(solutions[valid] - free[valid]), 0.0, atol=1e-12)
    unlimited, unlimited_valid = limited.solve(poses, limits=False)
    np.testing.assert_array_equal(unlimited_valid, free_valid)
    assert (np.abs(unlimited[unlimited_valid]) <= math.pi).all()


def test_plain_urdf_model_gives_the_same_kinematics(kinematics):
    model = pin.buildModelFromUrdf(str(ROBOTS / 'reference_dual_arm.urdf'))
    kin = URKinematics(model, _arm_joints('right'), 'right_base_link', 'right_tool0')
    q = _random_q(kin, 200, seed=7)
    np.testing.assert_allclose(kin.forward(q), kinematics['right'].forward(q), atol=1e-14)
    # The platform frame is rigidly attached to joint 1's parent too: poses in base_link.
    in_platform = URKinematics(model, _arm_joints('right'), 'base_link', 'right_tool0')
    poses = in_platform.forward(q)
    np.testing.assert_allclose(poses[:, :3, 3] - kin.forward(q)[:, :3, 3], [[0.0, -0.399, 1.278]]
                               * len(q), atol=1e-12)
    solutions, valid = in_platform.solve(poses)
    position, rotation = _pose_errors(in_platform.forward(np.where(valid[..., None], solutions,
                                                                   0.0)), poses[:, None])
    assert position[valid].max() < POSITION_TOL and rotation[valid].max() < ROTATION_TOL


def test_non_ur_chains_are_rejected(robot):
    tiago = RobotModel.load(ROBOTS / 'tiago_dual.yaml')
    arm = tiago.config.arms[0]
    with pytest.raises(ValueError, match='6 joints'):
        URKinematics(tiago.model, arm.joints, 'torso_lift_link', arm.end_effector)
    with pytest.raises(ValueError, match='not UR-type'):
        URKinematics(tiago.model, arm.joints[:6], 'torso_lift_link', 'arm_left_6_link')
    with pytest.raises(ValueError, match='6 joints'):
        URKinematics.from_robot(tiago, 'left')

    joints = _arm_joints('left')
    model = robot.model
    with pytest.raises(ValueError, match='not the child'):
        URKinematics(model, joints[1:] + joints[:1], 'left_base_link', 'left_tool0')
    with pytest.raises(ValueError, match='tool frame'):
        URKinematics(model, joints, 'left_base_link', 'left_wrist_2_link')
    with pytest.raises(ValueError, match='base frame'):
        URKinematics(model, joints, 'left_shoulder_link', 'left_tool0')
    with pytest.raises(ValueError, match='no joint'):
        URKinematics(model, joints[:5] + ['nope'], 'left_base_link', 'left_tool0')
    # A UR5 whose elbow axis is tilted by 1 mrad is no longer UR-type.
    tilted = pin.Model(model)
    elbow = tilted.getJointId('left_elbow_joint')
    tilted.jointPlacements[elbow] = tilted.jointPlacements[elbow] * pin.SE3(
        pin.rpy.rpyToMatrix(1e-3, 0.0, 0.0), np.zeros(3))
    with pytest.raises(ValueError, match='joint 3 axis is not parallel'):
        URKinematics(tilted, joints, 'left_base_link', 'left_tool0')
