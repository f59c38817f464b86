"""
Workspace stability maps (``workspace``, ``workspace_cli``) on small grids.

Everything is recomputed here by independent means where it can be: the grid from eqs. (16-20)
as corrected, the spiral from eq. (21), ψ from single-state evaluations of every IK solution
(or every sample), the arm base frame from forward kinematics at the hold posture, and the
symmetry of the reference robot from its geometry.  IK pose reproduction itself is covered in
test_ik_ur.py.
"""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline import workspace
from tosm_monitor.offline import workspace_cli
from tosm_monitor.offline.workspace import (arm_base_placement, arm_length, case_motion, CASES,
                                            map_workspace, pose_rotations, spiral_directions,
                                            sweep, WorkspaceGrid)

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ROOT / 'config' / 'robots'
TABLE2 = workspace_cli.TABLE2
GRID = (5, 7, 7)            # n_r, n_a, n_b of the IK maps
N_P = 8
RUN_RESOLUTION = {'n_r': 6, 'n_a': 9, 'n_b': 9, 'n_p': 12}
SAMPLES = 20000
S = np.diag([-1.0, -1.0, 1.0])      # R_z(π): the reference robot's half-turn symmetry
SWEEP = np.linspace(-math.pi / 2, math.pi / 2, 61)      # symmetric about 0: SWEEP[::-1] = -SWEEP
PSI_TOL = 1e-9
POSE_TOL = 1e-9


# -- fixtures and helpers ------------------------------------------------------------------------

@pytest.fixture(scope='module')
def ref():
    return RobotModel.load(ROBOTS / 'reference_dual_arm.yaml')


@pytest.fixture(scope='module')
def ref_ev(ref):
    return StabilityEvaluator(ref)


@pytest.fixture(scope='module')
def tiago():
    return RobotModel.load(ROBOTS / 'tiago_dual.yaml')


@pytest.fixture(scope='module')
def tiago_ev(tiago):
    return StabilityEvaluator(tiago)


@pytest.fixture(scope='module')
def solvers(ref):
    return {arm: workspace_cli._make_solver(ref, arm) for arm in ('left', 'right')}


@pytest.fixture(scope='module')
def grid(ref):
    return WorkspaceGrid.build(arm_length(ref, 'left'), *GRID)


@pytest.fixture(scope='module')
def left_maps(ref, ref_ev, solvers, grid):
    hold = ref.posture('zero')
    return {case: map_workspace(ref, ref_ev, 'left', case, hold, grid, solvers['left'], N_P)
            for case in CASES}


@pytest.fixture(scope='module')
def run_output(tmp_path_factory):
    out = tmp_path_factory.mktemp('workspace')
    summary = workspace_cli.run(output=out, resolution=RUN_RESOLUTION, jobs=1, figures=False)
    return out, summary


def _arm_index(robot, arm):
    """Return the state-vector index of an arm's joints, from the robot config."""
    group = next(a for a in robot.config.arms if a.name == arm)
    return np.array([robot.joint_names.index(j) for j in group.joints])


def _motion(robot, arm, case):
    """Return the whole robot's (q̇, q̈) of a case: joints 1-3 of the arm at ±π/2 (sec. 5)."""
    dq, ddq = np.zeros(robot.n_joints), np.zeros(robot.n_joints)
    first3 = _arm_index(robot, arm)[:3]
    if case == 'speed':
        dq[first3] = math.pi / 2
    elif case == 'acceleration':
        ddq[first3] = -math.pi / 2
    return dq, ddq


def _frames(robot, arm):
    group = next(a for a in robot.config.arms if a.name == arm)
    model = robot.model
    return model.getJointId(group.joints[0]), model.getFrameId(group.end_effector)


def _arm_base(robot, arm, hold):
    """Return joint 1's frame at q_1 = 0 with the rest of the robot at ``hold`` (FK)."""
    model = robot.model
    data = model.createData()
    joint1, _ = _frames(robot, arm)
    q = np.array(hold, dtype=float)
    q[_arm_index(robot, arm)[0]] = 0.0
    pin.forwardKinematics(model, data, robot.configuration(q))
    return pin.SE3(data.oMi[joint1])


def _tool_poses(robot, arm, hold, q_arm):
    """Return the tool poses (M, 4, 4) in the arm base frame for arm configurations (M, n)."""
    model = robot.model
    data = model.createData()
    base_inverse = _arm_base(robot, arm, hold).inverse()
    _, tool = _frames(robot, arm)
    index = _arm_index(robot, arm)
    poses = np.empty((len(q_arm), 4, 4))
    for m, q_a in enumerate(q_arm):
        q = np.array(hold, dtype=float)
        q[index] = q_a
        pin.framesForwardKinematics(model, data, robot.configuration(q))
        poses[m] = (base_inverse * data.oMf[tool]).homogeneous
    return poses


def _phi(evaluator, robot, arm, hold, q_arm, dq, ddq):
    """Return φ of one arm configuration by the single-state path, the rest at ``hold``."""
    q = np.array(hold, dtype=float)
    q[_arm_index(robot, arm)] = q_arm
    return evaluator.evaluate(q, dq, ddq).margin


def _rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _wrap(angle):
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def _shell_values(psi, index, reducer):
    """Return ``reducer`` of ψ on each shell with a reachable point, innermost first."""
    shells = [psi[index[:, 0] == k] for k in np.unique(index[:, 0])]
    return np.array([reducer(s[np.isfinite(s)]) for s in shells if np.isfinite(s).any()])


# -- 1. the grid (eqs. 16-20) ----------------------------------------------------------------

@pytest.mark.parametrize('n_r, n_a, n_b', [(4, 7, 7), (5, 8, 9), (6, 9, 8)])
def test_grid_points(n_r, n_a, n_b):
    length = 1.3
    grid = WorkspaceGrid.build(length, n_r, n_a, n_b)
    count = n_r * n_a * n_b
    assert grid.points.shape == (count, 3) and grid.index.shape == (count, 3)
    assert (grid.length, grid.n_r, grid.n_a, grid.n_b) == (length, n_r, n_a, n_b)
    expected_index = [(k, i, j) for k in range(1, n_r + 1) for i in range(1, n_a + 1)
                      for j in range(1, n_b + 1)]
    np.testing.assert_array_equal(grid.index, expected_index)
    k, i, j = grid.index.T
    radius = k * length / n_r                                          # eq. (16)
    theta = (2 * i - n_a - 2) * math.pi / n_a                           # eq. (17)
    phi = (2 * j - 1 - n_b) * math.pi / (2 * (n_b - 1))                 # eq. (18), j not i
    expected = radius[:, None] * np.stack([np.cos(theta) * np.cos(phi),
                                           np.sin(theta) * np.cos(phi), np.sin(phi)], axis=1)
    np.testing.assert_allclose(grid.points, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(grid.points, axis=1), radius, rtol=1e-12)
    # Azimuths cover [-π, π) evenly, elevations [-π/2, π/2] end to end.
    azimuths = np.unique(np.round(theta, 12))
    assert len(azimuths) == n_a and azimuths[0] == pytest.approx(-math.pi, abs=1e-12)
    np.testing.assert_allclose(np.diff(azimuths), 2 * math.pi / n_a, atol=1e-11)
    assert azimuths[-1] < math.pi - 1e-9
    elevations = np.unique(np.round(phi, 12))
    assert len(elevations) == n_b
    np.testing.assert_allclose(elevations[[0, -1]], [-math.pi / 2, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(np.diff(elevations), math.pi / (n_b - 1), atol=1e-11)
    # z = r sin φ_j (corrected eq. 19): the pole rings sit at z = ±r on the z axis...
    top, bottom = j == n_b, j == 1
    np.testing.assert_allclose(grid.points[top, 2], radius[top], rtol=1e-12)
    np.testing.assert_allclose(grid.points[bottom, 2], -radius[bottom], rtol=1e-12)
    np.testing.assert_allclose(grid.points[top | bottom, :2], 0.0, atol=1e-12)
    # ... and the azimuth of the other points is θ_i, their elevation φ_j (not z = r sin θ_i).
    side = ~(top | bottom)
    recovered = np.arctan2(grid.points[side, 1], grid.points[side, 0])
    np.testing.assert_allclose(_wrap(recovered - theta[side]), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.arcsin(grid.points[:, 2] / radius), phi, atol=1e-7)
    if n_b % 2:     # an equator ring: z = 0 whatever θ_i
        np.testing.assert_allclose(grid.points[j == (n_b + 1) // 2, 2], 0.0, atol=1e-12)


def test_grid_nearest():
    n_r, n_a, n_b = 5, 8, 9
    grid = WorkspaceGrid.build(1.2, n_r, n_a, n_b)
    flat = np.arange(len(grid.points))
    np.testing.assert_array_equal(grid.nearest(grid.points), flat)

    def point(k, i, j):
        return ((k - 1) * n_a + (i - 1)) * n_b + (j - 1)

    k, i, j = grid.index.T
    unit = grid.points / np.linalg.norm(grid.points, axis=1)[:, None]
    step = grid.length / n_r
    # Half-way between two radii: one of the two neighbours, never -1 (within half a cell
    # of both); just inside / outside half a cell beyond the outer or inner shell.
    inner = k < n_r
    half = grid.nearest(unit[inner] * ((k[inner] + 0.5) * step)[:, None])
    lower, upper = flat[inner], point(k[inner] + 1, i[inner], j[inner])
    assert np.all((half == lower) | (half == upper))
    outer = k == n_r
    np.testing.assert_array_equal(grid.nearest(unit[outer] * (n_r + 0.49) * step), flat[outer])
    assert np.all(grid.nearest(unit[outer] * (n_r + 0.51) * step) == -1)
    first = k == 1
    np.testing.assert_array_equal(grid.nearest(unit[first] * 0.51 * step), flat[first])
    assert np.all(grid.nearest(unit[first] * 0.49 * step) == -1)
    assert grid.nearest(np.zeros((1, 3)))[0] == -1
    # Points within 0.4 of a cell in r, θ and φ of a grid point (away from the poles) bin
    # there, including across the θ = ±π seam.
    rng = np.random.default_rng(0)
    side = (j > 1) & (j < n_b)
    theta = (2 * i[side] - n_a - 2) * math.pi / n_a
    phi = (2 * j[side] - 1 - n_b) * math.pi / (2 * (n_b - 1))
    for _ in range(5):
        d_r, d_t, d_p = rng.uniform(-0.4, 0.4, (3, side.sum()))
        r = (k[side] + d_r) * step
        t = theta + d_t * 2 * math.pi / n_a
        p = phi + d_p * math.pi / (n_b - 1)
        positions = r[:, None] * np.stack([np.cos(t) * np.cos(p), np.sin(t) * np.cos(p),
                                           np.sin(p)], axis=1)
        np.testing.assert_array_equal(grid.nearest(positions), flat[side])
    seam = np.array([[math.cos(math.pi - 0.1), math.sin(math.pi - 0.1), 0.0]]) * 2 * step
    assert grid.index[grid.nearest(seam)[0]].tolist() == [2, 1, (n_b + 1) // 2]


# -- 2. the spiral and the poses (eqs. 21-23) ------------------------------------------------

@pytest.mark.parametrize('n_p', [6, 12, 40])
def test_spiral_directions(n_p):
    theta, beta, directions = spiral_directions(n_p)
    assert theta.shape == beta.shape == (n_p,) and directions.shape == (n_p, 3)
    h = -1.0 + 2.0 * np.arange(n_p) / (n_p - 1)
    np.testing.assert_allclose(theta, np.arccos(h), atol=1e-12)
    np.testing.assert_allclose(directions[:, 2], h, atol=1e-12)     # equal-area bands
    assert beta[0] == 0.0 and beta[-1] == 0.0
    assert np.all((beta >= 0.0) & (beta < 2 * math.pi))
    steps = 3.6 / np.sqrt(n_p * (1.0 - h[1:-1] ** 2))
    np.testing.assert_allclose(_wrap(beta[1:-1] - beta[:-2] - steps), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(directions, np.stack(
        [np.sin(theta) * np.cos(beta), np.sin(theta) * np.sin(beta), np.cos(theta)], axis=1),
        atol=1e-12)
    np.testing.assert_allclose(directions[[0, -1]], [[0, 0, -1], [0, 0, 1]], atol=1e-12)
    # Near-uniform: the mean vanishes; nearest-neighbour distances are the ideal
    # sqrt(4π/N_p) within 25 % away from the poles (the spiral's two pole pairs are closer).
    assert np.linalg.norm(directions.mean(axis=0)) < 0.1
    distance = np.linalg.norm(directions[:, None] - directions[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    nearest = distance.min(axis=1) / math.sqrt(4 * math.pi / n_p)
    assert np.all((nearest > 0.5) & (nearest < 1.25))
    assert np.all((nearest[2:-2] > 0.75) & (nearest[2:-2] < 1.25))


@pytest.mark.parametrize('n_p', [6, 40])
def test_pose_rotations(n_p):
    rotations = pose_rotations(n_p)
    theta, beta, directions = spiral_directions(n_p)
    assert rotations.shape == (n_p, 3, 3)
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (n_p, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    np.testing.assert_allclose(rotations[:, :, 2], directions, atol=1e-12)
    for k in range(n_p):     # R_k = R_z(β_k) R_y(θ_k), eq. (23)
        np.testing.assert_allclose(rotations[k], _rot_z(beta[k]) @ _rot_y(theta[k]),
                                   atol=1e-12)


def test_case_motion():
    for case in CASES:
        dq, ddq = case_motion(case, 6)
        assert dq.tolist() == [math.pi / 2 * (case == 'speed')] * 3 + [0.0] * 3
        assert ddq.tolist() == [-math.pi / 2 * (case == 'acceleration')] * 3 + [0.0] * 3
    with pytest.raises(ValueError):
        case_motion('jerk', 6)


# -- 3. ψ is the minimum it claims -----------------------------------------------------------

def test_arm_frames_and_length(ref, tiago):
    for robot in (ref, tiago):
        for arm in ('left', 'right'):
            hold = np.zeros(robot.n_joints)
            placement = arm_base_placement(robot, arm)
            np.testing.assert_allclose(placement.homogeneous,
                                       _arm_base(robot, arm, hold).homogeneous, atol=1e-12)
    np.testing.assert_allclose(arm_base_placement(ref, 'left').translation,
                               [0.0, 0.399, 1.278 + 0.089159], atol=1e-12)
    # UR5: d1 excluded (joint 1's origin is the workspace origin), then the shoulder offset,
    # upper arm, forearm, wrist links and tool flange.
    ur5 = (math.hypot(0.13585, 0.0) + math.hypot(0.1197, 0.425) + 0.39225 + 0.093 + 0.09465
           + 0.0823)
    assert arm_length(ref, 'left') == pytest.approx(ur5, abs=1e-9)
    assert arm_length(ref, 'right') == pytest.approx(ur5, abs=1e-9)


@pytest.mark.parametrize('case', CASES)
def test_ik_map_psi_is_the_minimum(ref, ref_ev, solvers, grid, left_maps, case):
    """
    Recompute ψ, the reachable count and the worst pose at every grid point.

    Every pose of the spiral at a point goes through the IK one at a time; every valid
    solution must reproduce the pose (FK, arm base from the hold posture) and is evaluated by
    the single-state path with the case's joint motion.
    """
    result = left_maps[case]
    assert result.case == case and result.method == 'closed-form IK'
    hold = ref.posture('zero')
    dq, ddq = _motion(ref, 'left', case)
    rotations = pose_rotations(N_P)
    checked_reachable = checked_unreachable = 0
    for b in range(len(grid.points)):
        phis, reached = np.full(N_P, np.inf), 0
        for k, rotation in enumerate(rotations):
            target = np.eye(4)
            target[:3, :3], target[:3, 3] = rotation, grid.points[b]
            q, valid = solvers['left'](target[None])
            solutions = q[0][valid[0]]
            if not len(solutions):
                continue
            reached += 1
            poses = _tool_poses(ref, 'left', hold, solutions)
            np.testing.assert_allclose(poses, np.broadcast_to(target, poses.shape),
                                       atol=POSE_TOL)
            phis[k] = min(_phi(ref_ev, ref, 'left', hold, s, dq, ddq) for s in solutions)
        assert result.reachable[b] == reached, b
        if not reached:
            checked_unreachable += 1
            assert np.isnan(result.psi[b]) and result.worst_pose[b] == -1, b
            assert np.all(np.isnan(result.worst_q[b])), b
            continue
        checked_reachable += 1
        assert result.psi[b] == pytest.approx(phis.min(), abs=PSI_TOL), b
        worst = result.worst_pose[b]
        assert phis[worst] == pytest.approx(phis.min(), abs=PSI_TOL), b
        assert _phi(ref_ev, ref, 'left', hold, result.worst_q[b], dq, ddq) == pytest.approx(
            result.psi[b], abs=PSI_TOL)
        target = np.eye(4)
        target[:3, :3], target[:3, 3] = rotations[worst], grid.points[b]
        np.testing.assert_allclose(_tool_poses(ref, 'left', hold, result.worst_q[b][None])[0],
                                   target, atol=POSE_TOL)
    assert checked_reachable > 20 and checked_unreachable > 10
    poses = np.repeat(np.eye(4)[None], len(grid.points) * N_P, axis=0)
    poses[:, :3, :3] = np.tile(rotations, (len(grid.points), 1, 1))
    poses[:, :3, 3] = np.repeat(grid.points, N_P, axis=0)
    assert result.evaluations == solvers['left'](poses)[1].sum()     # every valid solution
    # The poles lie on joint 1's axis, which a UR arm cannot reach (its wrist point stays
    # d4 = 0.109 m > d6 = 0.082 m off that axis); the outer shell r = L is out of reach too.
    pole = (grid.index[:, 2] == 1) | (grid.index[:, 2] == GRID[2])
    assert np.all(result.reachable[pole] == 0)
    assert np.all(result.reachable[grid.index[:, 0] == GRID[0]] == 0)
    assert np.all(result.reachable[~pole & (grid.index[:, 0] <= 2)] > 0)


def _tiago_samples(robot, arm, samples, seed):
    """Regenerate the sampling method's configurations (uniform in the limits, within ±π)."""
    model = robot.model
    ids = [model.getJointId(j) for j in next(a for a in robot.config.arms
                                             if a.name == arm).joints]
    lower = np.maximum(model.lowerPositionLimit[[model.joints[j].idx_q for j in ids]], -math.pi)
    upper = np.minimum(model.upperPositionLimit[[model.joints[j].idx_q for j in ids]],
                       lower + 2 * math.pi)
    return np.random.default_rng(seed).uniform(lower, upper, (samples, len(ids)))


def test_sampling_map_psi_is_the_minimum(tiago, tiago_ev):
    """
    Recompute the TIAGo++ sampling map: ψ at a bin is the minimum φ of the samples there.

    The torso is held at 0 (see the next test for a raised torso).
    """
    arm, seed = 'left', 5
    hold = tiago.posture('home')
    hold[tiago.joint_names.index('torso_lift_joint')] = 0.0
    assert workspace_cli._make_solver(tiago, arm) is None       # 7-DoF arm: no closed form
    grid = WorkspaceGrid.build(arm_length(tiago, arm), 4, 7, 7)
    result = map_workspace(tiago, tiago_ev, arm, 'static', hold, grid, None, samples=SAMPLES,
                           seed=seed)
    assert result.method == f'joint-space sampling ({SAMPLES} configurations)'
    assert result.evaluations == SAMPLES
    q_arm = _tiago_samples(tiago, arm, SAMPLES, seed)
    hit = np.flatnonzero(np.isfinite(result.psi))
    np.testing.assert_array_equal(q_arm[result.worst_pose[hit]], result.worst_q[hit])
    bins = grid.nearest(_tool_poses(tiago, arm, hold, q_arm)[:, :3, 3])
    dq = ddq = np.zeros(tiago.n_joints)
    phi = np.array([_phi(tiago_ev, tiago, arm, hold, q, dq, ddq) for q in q_arm])
    counts = np.bincount(bins[bins >= 0], minlength=len(grid.points))
    np.testing.assert_array_equal(result.reachable, counts)
    assert len(hit) > 50 and counts.sum() > 0.99 * SAMPLES
    for b in range(len(grid.points)):
        if counts[b] == 0:
            assert np.isnan(result.psi[b]) and result.worst_pose[b] == -1, b
            continue
        assert result.psi[b] == pytest.approx(phi[bins == b].min(), abs=PSI_TOL), b
        assert bins[result.worst_pose[b]] == b
        assert phi[result.worst_pose[b]] == pytest.approx(result.psi[b], abs=PSI_TOL)


def test_sampling_map_frame_follows_the_torso(tiago, tiago_ev):
    arm = 'left'
    hold = tiago.posture('home')
    assert hold[tiago.joint_names.index('torso_lift_joint')] == 0.15
    grid = WorkspaceGrid.build(arm_length(tiago, arm), 4, 7, 7)
    result = map_workspace(tiago, tiago_ev, arm, 'static', hold, grid, None, samples=5000,
                           seed=1)
    hit = np.flatnonzero(np.isfinite(result.psi))
    positions = _tool_poses(tiago, arm, hold, result.worst_q[hit])[:, :3, 3]
    np.testing.assert_array_equal(grid.nearest(positions), hit)


def test_run_tiago_with_default_hold(tmp_path):
    summary = workspace_cli.run('tiago_dual', cases=('static',), output=tmp_path,
                                resolution={'n_r': 3, 'n_a': 5, 'n_b': 5}, jobs=1,
                                samples=2000, figures=False)
    assert summary['method'] == 'joint-space sampling'


def test_run_sampling_merge(tmp_path, tiago, tiago_ev):
    """Check the parallel sampling run: ψ per bin is the minimum over both workers' maps."""
    resolution, samples, jobs = {'n_r': 3, 'n_a': 5, 'n_b': 5}, 4000, 2
    summary = workspace_cli.run('tiago_dual', cases=('static',), output=tmp_path,
                                resolution=resolution, hold_posture='home', jobs=jobs,
                                samples=samples, figures=False)
    merged = np.load(tmp_path / 'map_static.npz')
    hold = tiago.posture('home')
    grid = WorkspaceGrid.build(arm_length(tiago, 'left'), 3, 5, 5)
    parts = [map_workspace(tiago, tiago_ev, 'left', 'static', hold, grid, None,
                           samples=samples // jobs, seed=seed) for seed in range(jobs)]
    np.testing.assert_allclose(merged['psi'], np.fmin(parts[0].psi, parts[1].psi),
                               atol=PSI_TOL)
    np.testing.assert_array_equal(merged['reachable'], parts[0].reachable + parts[1].reachable)
    hit = np.isfinite(merged['psi'])
    seeds, rows = np.divmod(merged['worst_pose'][hit], samples // jobs)
    regenerated = np.array([_tiago_samples(tiago, 'left', samples // jobs, s)[r]
                            for s, r in zip(seeds, rows)])
    np.testing.assert_array_equal(regenerated, merged['worst_q'][hit])
    stats = summary['cases']['static']
    assert stats['method'] == f'joint-space sampling ({samples} configurations)'
    assert stats['evaluations'] == samples


# -- 4. symmetry ---------------------------------------------------------------------------------

def test_reference_robot_half_turn_symmetry(ref, ref_ev):
    """
    Derive the joint-1 offset mapping the left arm onto the right under R_z(π), and check it.

    The arm bases are upright at (0, ±0.399, 1.278); the two arm chains are identical; the
    contact diamond and the platform's inertia are invariant under R_z(π).  So the right arm
    at q + δ e_1 is the image of the left arm at q, with δ read from the base frames, and φ
    with the arms' roles exchanged is the same (the axes permuted: i -> i + 2).
    """
    model = ref.model
    half_turn = pin.SE3(S, np.zeros(3))
    relative = _arm_base(ref, 'right', np.zeros(12)).inverse() * half_turn * _arm_base(
        ref, 'left', np.zeros(12))
    np.testing.assert_allclose(relative.translation, 0.0, atol=1e-12)
    offset = math.atan2(relative.rotation[1, 0], relative.rotation[0, 0])
    np.testing.assert_allclose(relative.rotation, _rot_z(offset), atol=1e-12)
    assert abs(offset) == pytest.approx(math.pi, abs=1e-12)
    left, right = (_arm_index(ref, arm) for arm in ('left', 'right'))
    for n, (a, b) in enumerate(zip(left, right)):
        ja, jb = (model.getJointId(ref.joint_names[m]) for m in (a, b))
        assert model.joints[ja].shortname() == model.joints[jb].shortname()
        if n:       # joint 1's placement is the mount's, checked above
            np.testing.assert_allclose(model.jointPlacements[ja].homogeneous,
                                       model.jointPlacements[jb].homogeneous, atol=1e-12)
        np.testing.assert_allclose(model.inertias[ja].matrix(), model.inertias[jb].matrix(),
                                   atol=1e-12)
    assert model.joints[model.getJointId(ref.joint_names[left[0]])].shortname() == \
        'JointModelRZ'
    vertices = ref_ev.polygon.vertices
    np.testing.assert_allclose(vertices @ S.T, np.roll(vertices, -2, axis=0), atol=1e-12)
    platform = model.inertias[1]
    np.testing.assert_allclose(S @ platform.lever, platform.lever, atol=1e-12)
    np.testing.assert_allclose(S @ platform.inertia @ S.T, platform.inertia, atol=1e-12)
    # Tool of the right arm at q + δ e_1 = R_z(π) tool of the left arm at q, in the base frame.
    rng = np.random.default_rng(7)
    shift = np.zeros(6)
    shift[0] = offset
    _, tool_left = _frames(ref, 'left')
    _, tool_right = _frames(ref, 'right')
    data = model.createData()
    for _ in range(5):
        q_arm, q_other = rng.uniform(-3.0, 3.0, (2, 6))
        dq, ddq = rng.uniform(-2.0, 2.0, (2, 6))
        state_l, state_r = np.zeros((2, 3, 12))
        state_l[:, left] = [q_arm, dq, ddq]
        state_l[0, right] = q_other
        state_r[:, right] = [q_arm + shift, dq, ddq]
        state_r[0, left] = q_other + shift
        pin.framesForwardKinematics(model, data, ref.configuration(state_l[0]))
        image = (half_turn * data.oMf[tool_left]).homogeneous
        pin.framesForwardKinematics(model, data, ref.configuration(state_r[0]))
        np.testing.assert_allclose(data.oMf[tool_right].homogeneous, image, atol=1e-12)
        result_l, result_r = ref_ev.evaluate(*state_l), ref_ev.evaluate(*state_r)
        assert result_r.margin == pytest.approx(result_l.margin, abs=1e-12)
        np.testing.assert_allclose(result_r.margins, np.roll(result_l.margins, 2), atol=1e-12)


@pytest.mark.parametrize('case', CASES)
def test_left_and_right_maps_are_symmetric(ref, ref_ev, solvers, grid, left_maps, case):
    """
    Map the right arm at R_z(π) p with poses R_z(π) R_k, the left arm held at q_h + π e_1.

    It must equal the left arm's map at p with poses R_k, the right arm held at q_h.
    """
    hold = ref.posture('zero')
    hold_right = hold.copy()
    hold_right[_arm_index(ref, 'left')[0]] += math.pi        # the offset derived above
    mirrored = WorkspaceGrid(grid.points @ S.T, grid.index, grid.length, grid.n_r, grid.n_a,
                             grid.n_b)
    right = map_workspace(ref, ref_ev, 'right', case, hold_right, mirrored, solvers['right'],
                          rotations=S @ pose_rotations(N_P))
    left = left_maps[case]
    np.testing.assert_array_equal(np.isfinite(right.psi), np.isfinite(left.psi))
    np.testing.assert_allclose(right.psi, left.psi, atol=PSI_TOL)
    np.testing.assert_array_equal(right.reachable, left.reachable)
    # The worst pose and configuration, by value: where two poses (or IK solutions) give the
    # same φ to rounding, either map may pick either one (at some points the spiral's two pole
    # orientations, tool z down and up, tie to 4e-16).  Each side's worst configuration,
    # carried to the other arm (joint 1 ∓ π), must reach that side's pose with its ψ.
    rotations = pose_rotations(N_P)
    sides = (('left', hold, grid.points, rotations, left, right, -math.pi),
             ('right', hold_right, mirrored.points, S @ rotations, right, left, math.pi))
    for arm, arm_hold, points, arm_rotations, own, other, shift in sides:
        dq, ddq = _motion(ref, arm, case)
        for b in np.flatnonzero(np.isfinite(left.psi)):
            q_arm = other.worst_q[b].copy()
            q_arm[0] += shift
            target = np.eye(4)
            target[:3, :3], target[:3, 3] = arm_rotations[other.worst_pose[b]], points[b]
            np.testing.assert_allclose(_tool_poses(ref, arm, arm_hold, q_arm[None])[0], target,
                                       atol=POSE_TOL)
            assert _phi(ref_ev, ref, arm, arm_hold, q_arm, dq, ddq) == pytest.approx(
                own.psi[b], abs=PSI_TOL), (arm, b)


def test_speed_sweep_is_even(ref, ref_ev):
    """
    Check Fig. 7's symmetry in ±speed: φ(q, q̇) = φ(q, -q̇) exactly, for any q̇.

    With q̈ = 0 and the platform at rest, RNEA's joint-rate terms are v_i × S_i q̇_i (in the
    accelerations) and v_i ×* I_i v_i (in the forces): products of two velocities, so the
    ground wrench is W_g + Σ_jk Γ_jk(q) q̇_j q̇_k, a quadratic form in q̇ — centrifugal
    (j = k) and Coriolis (j ≠ k) terms alike are even under q̇ -> -q̇.  With joints 1-3 at a
    common speed s every φ_i is φ_i(0) + c_i s².
    """
    arm = _arm_index(ref, 'left')
    hold = ref.posture('zero')
    for configuration in TABLE2.values():
        q_arm = np.zeros(6)
        q_arm[:3] = configuration
        values = sweep(ref_ev, arm, hold, q_arm, SWEEP, 'speed')
        np.testing.assert_allclose(values, values[::-1], atol=1e-12)
        states = np.repeat(hold[None], len(SWEEP), axis=0)
        states[:, arm] = q_arm
        dq = np.zeros_like(states)
        dq[:, arm[:3]] = SWEEP[:, None]
        margins = ref_ev.evaluate_batch(states, dq).margins
        np.testing.assert_allclose(margins.min(axis=1), values, atol=1e-12)
        quadratic = margins[30] + np.outer(SWEEP ** 2, (margins[-1] - margins[30])
                                           / SWEEP[-1] ** 2)
        np.testing.assert_allclose(margins, quadratic, atol=1e-12)
    # Any configuration, any joint speeds of both arms.
    rng = np.random.default_rng(3)
    q = rng.uniform(-3.0, 3.0, (20, 12))
    dq = rng.uniform(-3.0, 3.0, (20, 12))
    np.testing.assert_allclose(ref_ev.evaluate_batch(q, dq).margins,
                               ref_ev.evaluate_batch(q, -dq).margins, atol=1e-12)
    # For our robot φ(0) is the maximum of Fig. 7 for configurations 1 and 3, as the paper
    # says, but the minimum for configuration 2: there the critical axis' c_i is positive
    # (our joint zeros differ from the paper's DH zeros, so Table 2 names other postures).
    curves = {n: sweep(ref_ev, arm, hold, np.r_[c, 0.0, 0.0, 0.0], SWEEP, 'speed')
              for n, c in TABLE2.items()}
    assert curves[1].argmax() == 30 and curves[3].argmax() == 30
    assert curves[2].argmin() == 30


def test_speed_map_is_even(ref, ref_ev, solvers, grid, left_maps, monkeypatch):
    monkeypatch.setattr(workspace, 'PAPER_SPEED', -math.pi / 2)
    reverse = map_workspace(ref, ref_ev, 'left', 'speed', ref.posture('zero'), grid,
                            solvers['left'], N_P)
    np.testing.assert_allclose(reverse.psi, left_maps['speed'].psi, atol=1e-12)


# -- 5. the paper's qualitative findings and the CLI's outputs ------------------------------------

def test_run_outputs(ref, ref_ev, run_output):
    out, summary = run_output
    names = {'table3.csv', 'summary.json', 'sweeps.csv'} | {
        f'map_{case}.{ext}' for case in CASES for ext in ('npz', 'csv')}
    assert {p.name for p in out.iterdir()} == names         # no figures
    assert json.loads((out / 'summary.json').read_text()) == summary
    assert summary['method'] == 'closed-form IK' and summary['arm'] == 'left'
    grid = WorkspaceGrid.build(arm_length(ref, 'left'), RUN_RESOLUTION['n_r'],
                               RUN_RESOLUTION['n_a'], RUN_RESOLUTION['n_b'])
    assert summary['points'] == len(grid.points)
    assert summary['resolution'] == RUN_RESOLUTION
    solver = workspace_cli._make_solver(ref, 'left')
    with open(out / 'table3.csv') as stream:
        table = {row['case']: row for row in csv.DictReader(stream)}
    assert list(table) == list(CASES)
    for case in CASES:
        saved = np.load(out / f'map_{case}.npz')
        np.testing.assert_allclose(saved['points'], grid.points, atol=1e-12)
        np.testing.assert_array_equal(saved['index'], grid.index)
        # The run's 8 slices, merged, equal one map of the whole grid: ψ to rounding (the
        # same evaluations in other batches), the counts exactly, the worst pose by value
        # (a tie may be broken either way): its saved configuration reaches it with ψ.
        direct = map_workspace(ref, ref_ev, 'left', case, ref.posture('zero'), grid, solver,
                               RUN_RESOLUTION['n_p'])
        np.testing.assert_allclose(saved['psi'], direct.psi, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(saved['reachable'], direct.reachable)
        np.testing.assert_array_equal(saved['worst_pose'] < 0, direct.worst_pose < 0)
        dq, ddq = _motion(ref, 'left', case)
        rotations = pose_rotations(RUN_RESOLUTION['n_p'])
        for b in np.flatnonzero(saved['worst_pose'] >= 0):
            target = np.eye(4)
            target[:3, :3], target[:3, 3] = rotations[saved['worst_pose'][b]], grid.points[b]
            np.testing.assert_allclose(_tool_poses(ref, 'left', ref.posture('zero'),
                                                   saved['worst_q'][b][None])[0], target,
                                       atol=POSE_TOL)
            assert _phi(ref_ev, ref, 'left', ref.posture('zero'), saved['worst_q'][b], dq,
                        ddq) == pytest.approx(direct.psi[b], abs=PSI_TOL), (case, b)
        psi = saved['psi'][np.isfinite(saved['psi'])]
        stats = summary['cases'][case]
        assert stats['points'] == len(psi) > 0
        assert stats['poses_reached'] == saved['reachable'].sum()
        assert stats['evaluations'] == direct.evaluations > stats['poses_reached']
        for key, value in (('max', psi.max()), ('min', psi.min()), ('mean', psi.mean()),
                           ('range', psi.max() - psi.min())):
            assert stats[key] == pytest.approx(value, abs=1e-12), (case, key)
            column = {'range': 'max-min'}.get(key, key)
            assert float(table[case][column]) == pytest.approx(value, abs=5e-4)
        assert stats['paper'] == dict(zip(('max', 'min', 'mean', 'range'),
                                          workspace.PAPER_TABLE3[case]))
        with open(out / f'map_{case}.csv') as stream:
            rows = list(csv.DictReader(stream))
        assert len(rows) == len(grid.points)
        psi_csv = np.array([float(r['psi']) if r['psi'] else np.nan for r in rows])
        np.testing.assert_allclose(psi_csv, saved['psi'], atol=1e-6)
        assert [int(r['reachable']) for r in rows] == saved['reachable'].tolist()


def test_run_sweeps(ref, ref_ev, run_output):
    out, summary = run_output
    with open(out / 'sweeps.csv') as stream:
        rows = list(csv.DictReader(stream))
    values = np.array([float(r['value']) for r in rows])
    np.testing.assert_allclose(values, SWEEP, atol=1e-6)
    arm, hold = _arm_index(ref, 'left'), ref.posture('zero')
    for kind in ('speed', 'acceleration'):
        for number, configuration in TABLE2.items():
            name = f'{kind}_config{number}'
            expected = sweep(ref_ev, arm, hold, np.r_[configuration, 0.0, 0.0, 0.0], SWEEP,
                             kind)
            np.testing.assert_allclose([float(r[name]) for r in rows], expected, atol=1e-6)
            assert summary['sweeps'][name] == pytest.approx(
                {'min': expected.min(), 'max': expected.max(), 'at_zero': expected[30]},
                abs=1e-12)


def test_paper_findings(run_output):
    """
    Check section 5's findings on a small grid.

    Table 3: the mean ψ is best static, then acceleration, then speed, and speed spreads ψ
    the most; the robot stays stable (ψ > 0) everywhere.  Figs. 6, 8, 10: ψ is higher near
    the arm base than at full reach.  For our robot the static mean per shell is nearly flat
    (φ is affine in the payload's position while the critical axis stays the same, so a
    shell's average is close to its centre's value): the static finding shows in the shell
    minima, which fall steadily with the radius, and only slightly in the means.
    """
    out, summary = run_output
    cases = summary['cases']
    assert cases['static']['mean'] > cases['acceleration']['mean'] > cases['speed']['mean']
    assert cases['static']['min'] > cases['acceleration']['min'] > cases['speed']['min'] > 0.0
    assert cases['speed']['range'] > cases['acceleration']['range'] > cases['static']['range']
    for case in CASES:
        saved = np.load(out / f'map_{case}.npz')
        minima = _shell_values(saved['psi'], saved['index'], np.min)
        means = _shell_values(saved['psi'], saved['index'], np.mean)
        assert len(minima) >= 3, case
        assert np.all(np.diff(minima) < 0.0), (case, minima)
        assert means[0] > means[-1], (case, means)
        assert means[:len(means) // 2].mean() > means[len(means) // 2:].mean(), (case, means)
        if case != 'static':
            assert np.all(np.diff(means) < 0.0), (case, means)


# -- 6. Fig. 9: the acceleration sweep ---------------------------------------------------------

def test_acceleration_sweep_is_affine(ref, ref_ev):
    """
    Check Fig. 9 against the physics: with q̇ = 0, φ_i is affine in q̈, so φ is concave.

    RNEA with zero velocity gives W = W_g + A(q) q̈: every TOM_i is affine in the common
    acceleration a of joints 1-3, and φ = min_i φ_i is concave piecewise affine.  The paper
    reports configuration 1 symmetric in ±a (worst at both ends) and configurations 2-3
    rising with a; for our robot the critical axis does not change over ±π/2 rad/s² in any
    configuration, so every curve is a straight line: configuration 1 rises with a (worst at
    -π/2), configurations 2 and 3 fall (worst at +π/2) — not the paper's shapes (its
    robot's parameters and joint zeros are not ours), and no curve is symmetric.
    """
    arm, hold = _arm_index(ref, 'left'), ref.posture('zero')
    slopes = {}
    for number, configuration in TABLE2.items():
        q_arm = np.r_[configuration, 0.0, 0.0, 0.0]
        values = sweep(ref_ev, arm, hold, q_arm, SWEEP, 'acceleration')
        states = np.repeat(hold[None], len(SWEEP), axis=0)
        states[:, arm] = q_arm
        ddq = np.zeros_like(states)
        ddq[:, arm[:3]] = SWEEP[:, None]
        result = ref_ev.evaluate_batch(states, None, ddq)
        np.testing.assert_allclose(result.margin, values, atol=1e-12)
        np.testing.assert_allclose(np.diff(result.margins, 2, axis=0), 0.0, atol=1e-12)
        assert np.all(np.diff(values, 2) <= 1e-12)                           # concave
        static = ref_ev.evaluate(states[30]).margin
        assert values[30] == pytest.approx(static, abs=1e-12)
        assert len(np.unique(result.critical_axis)) == 1
        np.testing.assert_allclose(np.diff(values, 2), 0.0, atol=1e-12)      # one line
        slopes[number] = (values[-1] - values[0]) / (SWEEP[-1] - SWEEP[0])
    assert slopes[1] > 0.02 and slopes[2] < -0.02 and slopes[3] < -0.01, slopes
