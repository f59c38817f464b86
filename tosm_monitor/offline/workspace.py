"""
Workspace stability maps: the TOSM over an arm's discretised workspace (paper section 4).

Positions (eqs. 16-20, corrected): spheres of radius r_k = k L / N_r (k = 1..N_r) about the
arm base, L the arm's total length (the sum of the distances between consecutive joint origins
from the arm base to the tool frame at the zero posture); on each sphere the points

    θ_i = (2i - N_a - 2) π / N_a   (i = 1..N_a, azimuth over [-π, π)),
    φ_j = (2j - 1 - N_b) π / (2 (N_b - 1))   (j = 1..N_b, elevation over [-π/2, π/2]),
    p = r_k (cos θ_i cos φ_j, sin θ_i cos φ_j, sin φ_j).

As printed, eq. (19) writes z = r sin θ_i and eq. (18) indexes φ with i; the consistent form
above uses φ_j, indexed by j.

Orientations (eqs. 21-25): N_p tool z directions from the Saff-Kuijlaars spiral,
h_k = -1 + 2 (k - 1) / (N_p - 1), θ_k = arccos h_k,
β_k = β_{k-1} + 3.6 / sqrt(N_p (1 - h_k²)) (mod 2π), β_1 = β_Np = 0, in the standard
spherical form z_k = (sin θ_k cos β_k, sin θ_k sin β_k, cos θ_k) (eq. 22 as printed mixes β and
θ; the paper's 3.6/N_p step is the spiral's 3.6/sqrt(N_p)); the pose rotations are
R_k = R_z(β_k) R_y(θ_k) (eq. 23), whose z axis is z_k.

ψ at a point (eq. 26) is the minimum of φ over every pose and every inverse-kinematics solution
there.  UR-type arms use closed-form IK (``ik_ur``, up to 8 solutions); any other arm (e.g.
TIAGo++'s 7-DoF arms) uses dense joint-space sampling: random configurations within the joint
limits, each binned to the grid point nearest its tool position (within half a grid cell), ψ the
minimum over the samples of a bin, whatever their orientation.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator

__all__ = ['CASES', 'PAPER_TABLE3', 'WorkspaceGrid', 'WorkspaceMap', 'arm_base_placement',
           'arm_chain', 'arm_length',
           'case_motion', 'map_workspace', 'pose_rotations', 'spiral_directions', 'sweep']

PAPER_RESOLUTION = {'n_r': 20, 'n_a': 31, 'n_b': 31, 'n_p': 40}
PAPER_TABLE3 = {'static': (0.91, 0.69, 0.80, 0.22), 'speed': (0.83, 0.22, 0.56, 0.61),
                'acceleration': (0.89, 0.60, 0.78, 0.29)}
"""Table 3 of the paper: (max, min, mean, max - min) of ψ per case."""
CASES = ('static', 'speed', 'acceleration')
PAPER_SPEED = math.pi / 2           # [rad/s], joints 1-3 (section 5.2)
PAPER_ACCELERATION = -math.pi / 2   # [rad/s²], joints 1-3 (section 5.3)


def case_motion(case: str, n_joints: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return (q̇, q̈) of the moving arm's joints for a case: joints 1-3 move, others 0."""
    dq, ddq = np.zeros(n_joints), np.zeros(n_joints)
    if case == 'speed':
        dq[:3] = PAPER_SPEED
    elif case == 'acceleration':
        ddq[:3] = PAPER_ACCELERATION
    elif case != 'static':
        raise ValueError(f'unknown case {case!r}; cases: {CASES}')
    return dq, ddq


@dataclass(frozen=True)
class WorkspaceGrid:
    """
    The discretised positions (eqs. 16-20) in the arm base frame.

    Attributes
    ----------
    points
        (N_r N_a N_b, 3) positions [m], ordered k (radius), i (azimuth), j (elevation).
    index
        (N, 3) the (k, i, j) of each point, 1-based as in the paper.
    length
        L [m].

    """

    points: np.ndarray
    index: np.ndarray
    length: float
    n_r: int
    n_a: int
    n_b: int

    @classmethod
    def build(cls, length: float, n_r: int = 20, n_a: int = 31, n_b: int = 31
              ) -> 'WorkspaceGrid':
        """Build the grid for an arm of length ``length`` [m]."""
        k = np.arange(1, n_r + 1)
        i = np.arange(1, n_a + 1)
        j = np.arange(1, n_b + 1)
        radius = k * length / n_r
        theta = (2 * i - n_a - 2) * math.pi / n_a
        phi = (2 * j - 1 - n_b) * math.pi / (2 * (n_b - 1))
        kk, ii, jj = np.meshgrid(k, i, j, indexing='ij')
        r, t, p = np.meshgrid(radius, theta, phi, indexing='ij')
        points = np.stack([r * np.cos(t) * np.cos(p), r * np.sin(t) * np.cos(p),
                           r * np.sin(p)], axis=-1).reshape(-1, 3)
        index = np.stack([kk, ii, jj], axis=-1).reshape(-1, 3)
        return cls(points, index, float(length), n_r, n_a, n_b)

    def nearest(self, positions: np.ndarray) -> np.ndarray:
        """
        Return the grid point index nearest each position, or -1 beyond half a cell.

        Used by the sampling method: a position is binned to the point whose radius, azimuth
        and elevation are each the nearest grid values, if it lies within half a grid step of
        them.
        """
        x, y, z = positions[:, 0], positions[:, 1], positions[:, 2]
        r = np.linalg.norm(positions, axis=1)
        k = np.rint(r * self.n_r / self.length).astype(int)
        theta = np.arctan2(y, x)
        i = np.rint((theta * self.n_a / math.pi + self.n_a + 2) / 2).astype(int)
        i = np.where(i > self.n_a, i - self.n_a, i)           # θ wraps around
        phi = np.arcsin(np.clip(z / np.where(r > 0, r, 1.0), -1.0, 1.0))
        j = np.rint((phi * 2 * (self.n_b - 1) / math.pi + 1 + self.n_b) / 2).astype(int)
        ok = (k >= 1) & (k <= self.n_r) & (i >= 1) & (i <= self.n_a) & (j >= 1) & \
            (j <= self.n_b)
        flat = ((k - 1) * self.n_a + (i - 1)) * self.n_b + (j - 1)
        return np.where(ok, flat, -1)


def spiral_directions(n_p: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Return the Saff-Kuijlaars spiral (eq. 21): θ_k, β_k [rad] and unit vectors (N_p, 3).

    The standard step 3.6 / sqrt(N_p (1 - h_k²)) is used (see the module docstring).
    """
    k = np.arange(1, n_p + 1)
    h = -1.0 + 2.0 * (k - 1) / (n_p - 1)
    theta = np.arccos(h)
    beta = np.zeros(n_p)
    for m in range(1, n_p - 1):
        beta[m] = (beta[m - 1] + 3.6 / math.sqrt(n_p * (1.0 - h[m] ** 2))) % (2 * math.pi)
    directions = np.stack([np.sin(theta) * np.cos(beta), np.sin(theta) * np.sin(beta),
                           np.cos(theta)], axis=1)
    return theta, beta, directions


def pose_rotations(n_p: int) -> np.ndarray:
    """Return the (N_p, 3, 3) rotations R_k = R_z(β_k) R_y(θ_k) of eq. (23)."""
    theta, beta, _ = spiral_directions(n_p)
    cb, sb, ct, st = np.cos(beta), np.sin(beta), np.cos(theta), np.sin(theta)
    zero = np.zeros(n_p)
    return np.stack([np.stack([cb * ct, -sb, cb * st], axis=1),
                     np.stack([sb * ct, cb, sb * st], axis=1),
                     np.stack([-st, zero, ct], axis=1)], axis=1)


def arm_chain(robot: RobotModel, arm: str) -> Tuple[int, List[int], int]:
    """Return (arm base placement joint parent, the arm's joint ids, end-effector frame id)."""
    group = next((a for a in robot.config.arms if a.name == arm), None)
    if group is None:
        raise ValueError(f'no arm {arm!r}; arms: {[a.name for a in robot.config.arms]}')
    if group.end_effector is None:
        raise ValueError(f'arm {arm!r} has no end effector')
    model = robot.model
    joints = [model.getJointId(j) for j in group.joints]
    return model.parents[joints[0]], joints, model.getFrameId(group.end_effector)


def arm_base_placement(robot: RobotModel, arm: str, q: Optional[np.ndarray] = None
                       ) -> pin.SE3:
    """
    Return the arm base frame in the base frame, with the robot at ``q`` (default: zero).

    The arm base frame is joint 1's frame at q_1 = 0 (its z axis is joint 1's axis for the
    UR arms); for an arm mounted on a moving body (TIAGo++'s torso) it moves with that body,
    so pass the posture the rest of the robot is held in.
    """
    model = robot.model
    data = model.createData()
    pin.forwardKinematics(model, data, robot.q_neutral if q is None else
                          robot.configuration(q))
    parent, joints, _ = arm_chain(robot, arm)
    return data.oMi[parent] * model.jointPlacements[joints[0]]


def arm_length(robot: RobotModel, arm: str) -> float:
    """Return L: the summed distances between joint origins from joint 1 to the tool [m]."""
    model = robot.model
    _, joints, frame = arm_chain(robot, arm)
    length = sum(float(np.linalg.norm(model.jointPlacements[j].translation))
                 for j in joints[1:])
    return length + float(np.linalg.norm(model.frames[frame].placement.translation))


@dataclass
class WorkspaceMap:
    """
    ψ over the grid for one case.

    Attributes
    ----------
    grid
        The positions.
    psi
        (N,) ψ at each point (NaN where no pose is reachable) [-].
    reachable
        (N,) number of poses (IK) or samples (sampling) that reach each point.
    worst_pose
        (N,) index of the pose (IK) or sample giving ψ, -1 if unreachable.
    worst_q
        (N, n) arm joint positions giving ψ [rad] (NaN if unreachable).
    evaluations
        Number of states the core evaluated (IK solutions, or samples).

    """

    case: str
    method: str
    grid: WorkspaceGrid
    psi: np.ndarray
    reachable: np.ndarray
    worst_pose: np.ndarray
    worst_q: np.ndarray
    evaluations: int = 0

    def statistics(self) -> Dict[str, float]:
        """Return Table 3's statistics over the reachable points: max, min, mean, max-min."""
        psi = self.psi[np.isfinite(self.psi)]
        if not len(psi):
            return {'max': float('nan'), 'min': float('nan'), 'mean': float('nan'),
                    'range': float('nan'), 'points': 0}
        return {'max': float(psi.max()), 'min': float(psi.min()), 'mean': float(psi.mean()),
                'range': float(psi.max() - psi.min()), 'points': int(len(psi))}


def _evaluate_arm_states(evaluator: StabilityEvaluator, arm_index: np.ndarray,
                         hold: np.ndarray, q_arm: np.ndarray, dq_arm: np.ndarray,
                         ddq_arm: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Return φ for arm configurations (M, n) with the rest of the robot at ``hold``."""
    margins = np.empty(len(q_arm))
    n = len(hold)
    for start in range(0, len(q_arm), chunk):
        part = slice(start, start + chunk)
        count = len(q_arm[part])
        q = np.repeat(hold[None, :], count, axis=0)
        q[:, arm_index] = q_arm[part]
        dq, ddq = np.zeros((count, n)), np.zeros((count, n))
        dq[:, arm_index] = dq_arm
        ddq[:, arm_index] = ddq_arm
        margins[part] = evaluator.evaluate_batch(q, dq, ddq).margin
    return margins


def map_workspace(robot: RobotModel, evaluator: StabilityEvaluator, arm: str, case: str,
                  hold: np.ndarray, grid: WorkspaceGrid,
                  solver: Optional[Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]],
                  n_p: int = 40, samples: int = 200_000, seed: int = 0,
                  progress: Optional[Callable[[float], None]] = None,
                  rotations: Optional[np.ndarray] = None) -> WorkspaceMap:
    """
    Compute ψ over the grid for one case (one process; see ``tosm_monitor.offline.workspace_cli``).

    Parameters
    ----------
    robot, evaluator
        The robot and its core (payloads as set there).
    arm
        Name of the mapped arm group.
    case
        'static', 'speed' or 'acceleration' (``case_motion``).
    hold
        Monitored joint positions of the whole robot; the mapped arm's entries are replaced,
        the others (the other arm, a torso) are held there [rad or m].
    grid
        The positions (a slice of a grid is fine for the IK method).
    solver
        IK: (M, 4, 4) tool poses in the arm base frame -> (q (M, S, n), valid (M, S)); None
        selects the sampling method.
    n_p
        Orientations per point (IK method).
    samples, seed
        Number of random configurations of the sampling method, and its random seed.
    progress
        Called with the fraction done.
    rotations
        (N_p, 3, 3) tool orientations instead of the spiral's (IK method).

    """
    _, joints, frame = arm_chain(robot, arm)
    names = [robot.model.names[j] for j in joints]
    arm_index = np.array([robot.joint_names.index(n) for n in names])
    dq_arm, ddq_arm = case_motion(case, len(arm_index))
    n_points = len(grid.points)
    psi = np.full(n_points, np.nan)
    reachable = np.zeros(n_points, dtype=int)
    worst_pose = np.full(n_points, -1)
    worst_q = np.full((n_points, len(arm_index)), np.nan)
    evaluations = 0
    if solver is not None:
        rotations = pose_rotations(n_p) if rotations is None else np.asarray(rotations)
        n_p = len(rotations)
        block = max(1, 4000 // n_p)
        for start in range(0, n_points, block):
            points = grid.points[start:start + block]
            poses = np.zeros((len(points), n_p, 4, 4))
            poses[:, :, :3, :3] = rotations[None]
            poses[:, :, :3, 3] = points[:, None, :]
            poses[:, :, 3, 3] = 1.0
            q, valid = solver(poses.reshape(-1, 4, 4))
            solutions = q.shape[1]
            q = q.reshape(len(points), n_p, solutions, -1)
            valid = valid.reshape(len(points), n_p, solutions)
            phi = np.full(valid.shape, np.inf)
            evaluations += int(valid.sum())
            if valid.any():
                phi[valid] = _evaluate_arm_states(evaluator, arm_index, hold, q[valid],
                                                  dq_arm, ddq_arm)
            flat = phi.reshape(len(points), -1)
            best = flat.argmin(axis=1)
            value = flat[np.arange(len(points)), best]
            hit = np.isfinite(value)
            rows = start + np.flatnonzero(hit)
            psi[rows] = value[hit]
            worst_pose[rows] = best[hit] // solutions
            worst_q[rows] = q.reshape(len(points), n_p * solutions, -1)[hit, best[hit]]
            reachable[start:start + len(points)] = valid.any(axis=2).sum(axis=1)
            if progress is not None:
                progress(min(1.0, (start + len(points)) / n_points))
        return WorkspaceMap(case, 'closed-form IK', grid, psi, reachable, worst_pose, worst_q,
                            evaluations)
    # Sampling method: random configurations, binned by their tool position.
    model = robot.model
    lower = model.lowerPositionLimit[[model.joints[j].idx_q for j in joints]]
    upper = model.upperPositionLimit[[model.joints[j].idx_q for j in joints]]
    # One turn at most: a wider range repeats configurations (limits of ±2π, continuous).
    lower = np.maximum(lower, -math.pi)
    upper = np.minimum(upper, lower + 2 * math.pi)
    rng = np.random.default_rng(seed)
    q_arm = rng.uniform(lower, upper, (samples, len(joints)))
    base_inverse = arm_base_placement(robot, arm, hold).inverse()
    data = model.createData()
    q_full = robot.configurations(np.repeat(hold[None, :], samples, axis=0))
    q_full[:, [model.joints[j].idx_q for j in joints]] = q_arm
    positions = np.empty((samples, 3))
    for s in range(samples):
        pin.framesForwardKinematics(model, data, q_full[s])
        positions[s] = base_inverse.act(data.oMf[frame].translation)
        if progress is not None and s % 20000 == 0:
            progress(0.5 * s / samples)
    bins = grid.nearest(positions)
    phi = _evaluate_arm_states(evaluator, arm_index, hold, q_arm, dq_arm, ddq_arm)
    order = np.lexsort((phi, bins))
    bins_sorted = bins[order]
    first = np.flatnonzero(np.r_[True, bins_sorted[1:] != bins_sorted[:-1]])
    for f, count in zip(first, np.diff(np.r_[first, len(order)])):
        b = bins_sorted[f]
        if b < 0:
            continue
        s = order[f]
        psi[b], worst_pose[b], worst_q[b], reachable[b] = phi[s], s, q_arm[s], count
    if progress is not None:
        progress(1.0)
    return WorkspaceMap(case, f'joint-space sampling ({samples} configurations)', grid, psi,
                        reachable, worst_pose, worst_q, samples)


def sweep(evaluator: StabilityEvaluator, arm_index: np.ndarray, hold: np.ndarray,
          configuration: Sequence[float], values: np.ndarray, kind: str) -> np.ndarray:
    """
    Return φ against a joint speed or acceleration of joints 1-3 (Figs. 7 and 9).

    Parameters
    ----------
    evaluator
        The core.
    arm_index
        Index of the arm's joints in the state vector.
    hold
        Monitored joint positions of the whole robot [rad or m].
    configuration
        The arm's joint positions (Table 2) [rad].
    values
        Speeds [rad/s] or accelerations [rad/s²] given to joints 1-3 together.
    kind
        'speed' or 'acceleration'.

    """
    count = len(values)
    q_arm = np.repeat(np.asarray(configuration, dtype=float)[None, :], count, axis=0)
    motion = np.zeros((count, len(arm_index)))
    motion[:, :3] = np.asarray(values)[:, None]
    n = len(hold)
    q = np.repeat(hold[None, :], count, axis=0)
    q[:, arm_index] = q_arm
    dq, ddq = np.zeros((count, n)), np.zeros((count, n))
    if kind == 'speed':
        dq[:, arm_index] = motion
    elif kind == 'acceleration':
        ddq[:, arm_index] = motion
    else:
        raise ValueError(f'kind must be speed or acceleration, got {kind!r}')
    return evaluator.evaluate_batch(q, dq, ddq).margin
