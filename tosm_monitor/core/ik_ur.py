"""
Closed-form inverse kinematics of UR-type 6R arms, vectorised over many tool poses.

Pure numpy; Pinocchio is used once, at construction, to read the arm's geometry.

Frames and conventions
----------------------
Poses are those of the *tool frame* (e.g. ``left_tool0``, the UR flange frame) expressed in
the *arm base frame* (e.g. ``left_base_link``, whose z axis is joint 1's axis), both given by
name.  The base frame must be rigidly attached to the body that carries joint 1, and the
tool frame to the body moved by joint 6, so this relative pose depends on the six arm joint
angles only.  Joint angles are those of the model [rad]: zero is the model's zero (for the
classic ``ur_description`` URDF the UR controller's zero), positive about the URDF joint
axes.  Note that the classic URDF's ``base_link`` is rotated by π about z relative to the UR
controller's DH ``base`` frame: a pose reported by the controller has x and y negated.

Method
------
The geometry is read at the zero configuration as a product of exponentials,
T(q) = exp(ξ_1 q_1) ··· exp(ξ_6 q_6) M, with the unit axes w_k through points p_k, in a
frame K with origin on axis 1, z = w_1 and x = w_2.  The arm is UR-type when w_1 ⟂ w_2,
axes 2, 3 and 4 are parallel (w_3, w_4 = ±w_2), w_5 ⟂ w_4, and axis 6 is perpendicular to
axis 5 and meets it at the wrist point c_56; axes 1-2 and 4-5 need not meet.  Following
Hawkins (2013), with G = T M⁻¹:

1. θ_1: the wrist point P_5 = G c_56 keeps its coordinate d_4 along the rotated axis
   n = R_z(θ_1) w_2 (joints 2-6 do not change it): n·P_5 = d_4, two solutions (shoulder).
2. θ_5: the tool axis W = R_G w_6 satisfies n·W = w_2·R(w_5, θ_5) w_6 = cos(θ_5 - β), two
   solutions (wrist); |sin(θ_5 - β)| = |n × W| = 0 is the wrist singularity (axis 6
   parallel to axes 2-4, θ_6 and θ_2 + θ_3 + θ_4 are then not separable).
3. θ_6: R(w_6, θ_6) R_Gᵀ n = R(w_5, -θ_5) w_2 (Paden-Kahan subproblem 1).
4. θ_2 + θ_3 + θ_4 from R_z(-θ_1) R_G R(w_6, -θ_6) R(w_5, -θ_5), a rotation about w_2, and
   the point c_4 of axis 4 nearest c_56 at P_4 = P_5 + R_G R(w_6, -θ_6) R(w_5, -θ_5)
   (c_4 - c_56); then the planar 2R chain θ_2, θ_3 reaching R_z(-θ_1) P_4 in the plane
   ⟂ w_2, two solutions (elbow), and θ_4 by difference.

Solutions are indexed 4 i_1 + 2 i_5 + i_3 where i_k = 0 takes the + sign of the arccosine
in θ_k's equation and i_k = 1 the - sign; which of them is "shoulder left", "wrist up" or
"elbow up" depends on the configuration.  Each returned angle is the representative closest
to zero within the joint limits (for limits of ±2π another equivalent angle θ ∓ 2π exists
and is not listed).
"""

from __future__ import annotations

import math
from typing import Any, Dict, Sequence, Tuple

import numpy as np
import pinocchio as pin

__all__ = ['URKinematics', 'wrap_angle']

_STRUCTURE_TOL = 1e-9     # [rad], [m] tolerance of the UR-type structure checks
_MIN_LINK = 1e-6          # [m] shortest a_2, a_3 (distance between parallel axes)
_TINY = 1e-12             # [m] distances below this count as zero (singular, undefined)
_CHUNK = 32768            # poses per vectorised block (bounds the temporaries' memory)
_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: Any) -> np.ndarray:
    """
    Return angles wrapped into [-π, π].

    Parameters
    ----------
    angle
        Angles [rad], any shape.

    Returns
    -------
    np.ndarray
        ``angle`` - 2πk in [-π, π] [rad], k the nearest integer to ``angle`` / 2π.

    """
    angle = np.asarray(angle, dtype=float)
    return angle - _TWO_PI * np.rint(angle / _TWO_PI)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _plus_minus(base: float, cos: np.ndarray, sin: np.ndarray) -> Tuple[np.ndarray, ...]:
    """Return cos and sin of [base + h, base - h] (stacked last) from those of h (...)."""
    cb, sb = math.cos(base), math.sin(base)
    return (np.stack([cb * cos - sb * sin, cb * cos + sb * sin], axis=-1),
            np.stack([sb * cos + cb * sin, sb * cos - cb * sin], axis=-1))


def _line_distance(p: np.ndarray, u: np.ndarray, q: np.ndarray, v: np.ndarray) -> float:
    """Return the distance between the lines p + s u and q + t v (unit u, v) [m]."""
    normal = np.cross(u, v)
    norm = np.linalg.norm(normal)
    if norm < _STRUCTURE_TOL:
        return float(np.linalg.norm(np.cross(q - p, u)))
    return float(abs((q - p) @ normal) / norm)


def _foot(p: np.ndarray, u: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return the point of line p + s u nearest to line q + t v (unit u, v; p if parallel)."""
    b = u @ v
    den = 1.0 - b * b
    if den < _STRUCTURE_TOL:
        return p.copy()
    r = q - p
    s = (r @ u - b * (r @ v)) / den
    return p + s * u


class URKinematics:
    """
    Closed-form inverse and forward kinematics of one UR-type arm of a Pinocchio model.

    Parameters
    ----------
    model
        Pinocchio model containing the arm (a free-flyer or other joints elsewhere are fine).
    joint_names
        The arm's six revolute joints, base to tool; each the child of the previous one.
    base_frame
        Frame the poses are expressed in, rigidly attached to joint 1's parent body.
    tool_frame
        Frame whose pose is solved for, rigidly attached to joint 6's body.
    tol
        Tolerance on the cosines of the closed form: a target needing |cos| ≤ 1 + ``tol`` is
        reached (the cosine clipped to ±1; the pose error is then of order ``tol`` · 0.2 m).
    singular_tol
        Solutions whose axis 6 is this close to parallel to axes 2-4 (the sine of the angle
        between them, |sin θ_5| for a UR) are invalid: at this wrist singularity only a
        combination of θ_6 and θ_2 + θ_3 + θ_4 is determined.

    Attributes
    ----------
    joint_names
        The six joint names.
    lower, upper
        (6,) joint limits of the model [rad]; ±inf for continuous joints.
    params
        DH-equivalent parameters [m]: d1 (height of the axis 1-2 common normal above the
        base origin along w_1), a1 (axis 1-2 distance, 0 for UR), a2, a3 (distances between
        axes 2-3 and 3-4), d4 (signed offset of the wrist point from axis 1 along w_2),
        a4 (axis 4-5 distance, 0 for UR), d5 (wrist point to axis 4), d6 (signed tool
        origin offset from the wrist point along w_6).  UR's DH table lists a2, a3 < 0.

    Raises
    ------
    ValueError
        Unknown joints or frames, not six revolute joints in a chain, frames not attached
        as required, or a geometry that is not UR-type.

    """

    def __init__(self, model: pin.Model, joint_names: Sequence[str], base_frame: str,
                 tool_frame: str, tol: float = 1e-9, singular_tol: float = 1e-9):
        self.joint_names: Tuple[str, ...] = tuple(joint_names)
        self.tol = float(tol)
        self.singular_tol = float(singular_tol)
        if len(self.joint_names) != 6:
            raise ValueError(f'a UR-type arm has 6 joints, got {len(self.joint_names)}')
        ids = []
        for name in self.joint_names:
            if not model.existJointName(name):
                raise ValueError(f'no joint {name!r} in the model')
            ids.append(model.getJointId(name))
        for k in range(1, 6):
            if model.parents[ids[k]] != ids[k - 1]:
                raise ValueError(f'joint {self.joint_names[k]!r} is not the child of '
                                 f'{self.joint_names[k - 1]!r}')
        for name, kind in ((base_frame, 'base'), (tool_frame, 'tool')):
            if not model.existFrame(name):
                raise ValueError(f'no {kind} frame {name!r} in the model')
        base = model.frames[model.getFrameId(base_frame)]
        tool = model.frames[model.getFrameId(tool_frame)]
        if base.parentJoint != model.parents[ids[0]]:
            raise ValueError(f'base frame {base_frame!r} is not rigidly attached to the parent '
                             f'body of {self.joint_names[0]!r}')
        if tool.parentJoint != ids[5]:
            raise ValueError(f'tool frame {tool_frame!r} is not rigidly attached to the body '
                             f'of {self.joint_names[5]!r}')
        self.base_frame = base_frame
        self.tool_frame = tool_frame

        q0 = pin.neutral(model)
        data = model.createData()
        pin.computeJointJacobians(model, data, q0)
        pin.updateFramePlacements(model, data)
        base_inv = data.oMf[model.getFrameId(base_frame)].inverse()
        self.lower = np.full(6, -np.inf)
        self.upper = np.full(6, np.inf)
        local_axes, points, axes = [], [], []
        for k, joint_id in enumerate(ids):
            joint = model.joints[joint_id]
            name = self.joint_names[k]
            if joint.nv != 1:
                raise ValueError(f'joint {name!r} has {joint.nv} degrees of freedom, not 1')
            motion = pin.getJointJacobian(model, data, joint_id, pin.LOCAL)[:, joint.idx_v]
            if np.linalg.norm(motion[:3]) > _STRUCTURE_TOL or \
                    abs(np.linalg.norm(motion[3:]) - 1.0) > _STRUCTURE_TOL:
                raise ValueError(f'joint {name!r} is not a revolute joint')
            if joint.nq == 1:
                self.lower[k] = model.lowerPositionLimit[joint.idx_q]
                self.upper[k] = model.upperPositionLimit[joint.idx_q]
            local_axes.append(motion[3:] / np.linalg.norm(motion[3:]))
            placement = base_inv * data.oMi[joint_id]
            points.append(placement.translation.copy())
            axes.append(placement.rotation @ local_axes[-1])
        tool_zero = base_inv * data.oMf[model.getFrameId(tool_frame)]
        # Joints whose limits do not contain [-π, π] need the wrapping of _into_limits.
        self._check_limits = (self.lower > -math.pi) | (self.upper < math.pi)
        self._setup_forward(model, ids, base.placement, tool.placement, local_axes)
        self._setup_inverse(np.array(points), np.array(axes), tool_zero)

    @classmethod
    def from_robot(cls, robot: Any, arm: str, **kwargs: Any) -> 'URKinematics':
        """
        Return the kinematics of an arm group of a ``tosm_monitor.core.robot.RobotModel``.

        The base frame is the link carrying the arm's mount joint (``left_base_link`` for the
        reference robot's left arm), the tool frame the arm's end effector.
        """
        group = {group.name: group for group in robot.config.arms}.get(arm)
        if group is None or group.end_effector is None:
            raise ValueError(f'no arm {arm!r} with an end effector')
        model = robot.model
        joint_frame = model.frames[model.getFrameId(group.joints[0], pin.JOINT)]
        base = model.frames[joint_frame.parentFrame].name
        return cls(model, group.joints, base, group.end_effector, **kwargs)

    # ------------------------------------------------------------------ construction

    def _setup_forward(self, model: pin.Model, ids: Sequence[int], base: pin.SE3,
                       tool: pin.SE3, local_axes: Sequence[np.ndarray]) -> None:
        start = base.inverse()
        self._fk_start = (start.rotation.copy(), start.translation.copy())
        self._fk_joints = []
        for joint_id, axis in zip(ids, local_axes):
            placement = model.jointPlacements[joint_id]
            rot = placement.rotation.copy()
            skew = _skew(axis)
            self._fk_joints.append((placement.translation.copy(), rot, rot @ skew,
                                    rot @ skew @ skew))
        self._fk_tool = (tool.rotation.copy(), tool.translation.copy())

    def _setup_inverse(self, points: np.ndarray, axes: np.ndarray, tool_zero: pin.SE3) -> None:
        w = axes
        tol = _STRUCTURE_TOL
        if abs(w[0] @ w[1]) > tol:
            raise ValueError('not UR-type: joint 2 axis is not perpendicular to joint 1 axis')
        for k in (2, 3):
            if np.linalg.norm(np.cross(w[k], w[1])) > tol:
                raise ValueError(f'not UR-type: joint {k + 1} axis is not parallel to joint 2 '
                                 'axis')
        if abs(w[4] @ w[1]) > tol:
            raise ValueError('not UR-type: joint 5 axis is not perpendicular to joints 2-4')
        if abs(w[5] @ w[4]) > tol:
            raise ValueError('not UR-type: joint 6 axis is not perpendicular to joint 5 axis')
        if _line_distance(points[4], w[4], points[5], w[5]) > tol:
            raise ValueError('not UR-type: joint 5 and joint 6 axes do not intersect')
        a2 = _line_distance(points[1], w[1], points[2], w[2])
        a3 = _line_distance(points[2], w[2], points[3], w[3])
        if a2 < _MIN_LINK or a3 < _MIN_LINK:
            raise ValueError(f'not UR-type: degenerate arm (a2 = {a2:.3g} m, a3 = {a3:.3g} m)')

        # Frame K: origin o1 on axis 1 (foot of its common normal with axis 2), z = w1, x = w2.
        o1 = _foot(points[0], w[0], points[1], w[1])
        x_axis = w[1]
        z_axis = w[0]
        rot_kb = np.array([x_axis, np.cross(z_axis, x_axis), z_axis])

        def to_k(point: np.ndarray) -> np.ndarray:
            return rot_kb @ (point - o1)

        c56_b = _foot(points[4], w[4], points[5], w[5])
        c4_b = points[3] + ((c56_b - points[3]) @ w[3]) * w[3]
        tool_origin = tool_zero.translation
        self.params: Dict[str, float] = {
            'd1': float(w[0] @ o1),
            'a1': _line_distance(points[0], w[0], points[1], w[1]),
            'a2': a2,
            'a3': a3,
            'd4': float(w[1] @ (c56_b - o1)),
            'a4': _line_distance(points[3], w[3], points[4], w[4]),
            'd5': float(np.linalg.norm(c56_b - c4_b)),
            'd6': float(w[5] @ (tool_origin - c56_b)),
        }
        # G = A T C maps a target T (tool in base) to exp(ξ1 q1)···exp(ξ6 q6) in K.
        self._rot_a = rot_kb
        self._trans_a = -rot_kb @ o1
        c_inv = tool_zero.inverse() * pin.SE3(rot_kb.T, o1)
        c56 = to_k(c56_b)
        self._d4 = float(c56[0])
        w5 = rot_kb @ w[4]
        w6 = rot_kb @ w[5]
        self._beta5 = math.atan2(float(np.cross(w5, w6)[0]), float(w6[0]))
        # Wrist basis (e1, e2, w6) of K: the coordinates of R(w5, -θ5) x for a constant x are
        # kc cos θ5 + ks sin θ5 + k0, and R(w6, -θ6) is a plane rotation of (e1, e2).
        e1 = np.cross(w6, np.eye(3)[np.argmin(np.abs(w6))])
        e1 /= np.linalg.norm(e1)
        basis = np.array([e1, np.cross(w6, e1), w6])

        def wrist_coefficients(vec: np.ndarray) -> np.ndarray:
            along = (w5 @ vec) * (basis @ w5)
            return np.stack([basis @ vec - along, -(basis @ np.cross(w5, vec)), along], axis=1)

        self._coef_x = wrist_coefficients(np.array([1.0, 0.0, 0.0]))
        self._coef_z = wrist_coefficients(np.array([0.0, 0.0, 1.0]))
        self._coef_d = wrist_coefficients(rot_kb @ (c4_b - c56_b))
        # Columns of G needed: G e1, G e2, G w6 (directions) and the wrist point P5 = G c56.
        self._cols = c_inv.rotation @ np.stack([e1, basis[1], w6, c56], axis=1)
        self._cols[:, 3] += c_inv.translation
        p2 = to_k(points[1])[1:]
        p3 = to_k(points[2])[1:]
        c4 = to_k(c4_b)[1:]
        self._p2 = p2
        self._a = p3 - p2
        self._u3 = c4 - p3
        self._s3 = float(np.sign(w[2] @ w[1]))
        self._s4 = float(np.sign(w[3] @ w[1]))

    # ------------------------------------------------------------------ kinematics

    def forward(self, q: Any) -> np.ndarray:
        """
        Return the tool pose in the base frame for joint angles ``q`` (vectorised).

        Parameters
        ----------
        q
            (..., 6) joint angles [rad].

        Returns
        -------
        np.ndarray
            (..., 4, 4) homogeneous tool poses in the base frame [m].

        """
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (6,):
            raise ValueError(f'q must have shape (..., 6), got {q.shape}')
        shape = q.shape[:-1]
        q = q.reshape(-1, 6)
        rot = np.broadcast_to(self._fk_start[0], (len(q), 3, 3))
        trans = np.broadcast_to(self._fk_start[1], (len(q), 3))
        for k, (offset, r0, r1, r2) in enumerate(self._fk_joints):
            trans = trans + rot @ offset
            cos = np.cos(q[:, k])[:, None, None]
            sin = np.sin(q[:, k])[:, None, None]
            rot = rot @ (r0 + sin * r1 + (1.0 - cos) * r2)
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3] = rot @ self._fk_tool[0]
        out[:, :3, 3] = trans + rot @ self._fk_tool[1]
        out[:, 3, 3] = 1.0
        return out.reshape(shape + (4, 4))

    def solve(self, poses: Any, limits: bool = True) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return all closed-form inverse kinematics solutions of tool poses (vectorised).

        Parameters
        ----------
        poses
            (..., 4, 4) homogeneous tool poses in the base frame [m]; the rotation part must
            be orthonormal.
        limits
            If True, wrap each angle into the joint limits (the equivalent angle closest to
            zero) and mark solutions outside them invalid; otherwise angles are in [-π, π].

        Returns
        -------
        q : np.ndarray
            (..., 8, 6) joint angles [rad], solution 4 i_1 + 2 i_5 + i_3 (see the module
            docstring); NaN where invalid.
        valid : np.ndarray
            (..., 8) True for a solution that exists: the pose is reachable by it, not at a
            wrist or shoulder singularity, and within the joint limits.

        """
        poses = np.asarray(poses, dtype=float)
        if poses.shape[-2:] != (4, 4):
            raise ValueError(f'poses must have shape (..., 4, 4), got {poses.shape}')
        shape = poses.shape[:-2]
        flat = poses.reshape(-1, 4, 4)
        q = np.empty((len(flat), 2, 2, 2, 6))
        valid = np.empty((len(flat), 2, 2, 2), dtype=bool)
        with np.errstate(all='ignore'):   # non-finite or unreachable poses: masked below
            for start in range(0, len(flat), _CHUNK):
                block = slice(start, start + _CHUNK)
                self._solve_block(flat[block], limits, q[block], valid[block])
        return q.reshape(shape + (8, 6)), valid.reshape(shape + (8,))

    def _solve_block(self, poses: np.ndarray, limits: bool, q: np.ndarray,
                     valid: np.ndarray) -> None:
        """Solve ``poses`` (n, 4, 4) into ``q`` (n, 2, 2, 2, 6) and ``valid`` (n, 2, 2, 2)."""
        one = 1.0 + self.tol
        cols = poses[:, :3, :3] @ self._cols
        cols[:, :, 3] += poses[:, :3, 3]
        cols = self._rot_a @ cols
        g1, g2, tool_z, p5 = (cols[:, :, k] for k in range(4))
        p5 = p5 + self._trans_a
        # θ1: n(θ1)·P5 = d4, n = (cos θ1, sin θ1, 0).                            (n, 2)
        radius = np.hypot(p5[:, 0], p5[:, 1])
        cos1 = self._d4 / radius
        ok1 = (radius > _TINY) & (np.abs(cos1) <= one) & np.isfinite(poses).all(axis=(1, 2))
        half1 = np.arccos(np.clip(cos1, -1.0, 1.0))
        q1 = np.arctan2(p5[:, 1], p5[:, 0])[:, None] + np.stack([half1, -half1], axis=-1)
        c1, s1 = np.cos(q1), np.sin(q1)

        # θ5: n·W = cos(θ5 - β), |n × W| = |sin(θ5 - β)|.                       (n, 2, 2)
        w_x, w_y, w_z = tool_z[:, None, 0], tool_z[:, None, 1], tool_z[:, None, 2]
        cos5 = c1 * w_x + s1 * w_y
        sin5 = np.hypot(w_z, c1 * w_y - s1 * w_x)
        ok5 = np.repeat((sin5 >= self.singular_tol)[..., None], 2, axis=-1)
        half5 = np.arctan2(sin5, cos5)
        q5 = self._beta5 + np.stack([half5, -half5], axis=-1)
        norm5 = np.hypot(sin5, cos5)
        c5, s5 = _plus_minus(self._beta5, cos5 / norm5, sin5 / norm5)

        def wrist(coef: np.ndarray) -> Tuple[np.ndarray, ...]:
            return tuple(coef[i, 0] * c5 + coef[i, 1] * s5 + coef[i, 2] for i in range(3))

        # θ6: R(w6, θ6) v = u, v = R_Gᵀ n, u = R(w5, -θ5) w2, in the basis (e1, e2).
        u_1, u_2, _ = wrist(self._coef_x)
        v_1 = c1 * g1[:, None, 0] + s1 * g1[:, None, 1]
        v_2 = c1 * g2[:, None, 0] + s1 * g2[:, None, 1]
        v_1, v_2 = v_1[..., None], v_2[..., None]
        cross6 = v_1 * u_2 - v_2 * u_1
        dot6 = v_1 * u_1 + v_2 * u_2
        q6 = np.arctan2(cross6, dot6)
        norm6 = np.hypot(cross6, dot6)
        c6, s6 = dot6 / norm6, cross6 / norm6

        # R_G R(w6, -θ6) R(w5, -θ5) x = R_z(θ1) R_x(θ2 + θ3 + θ4) x.
        def back(coef: np.ndarray) -> Tuple[np.ndarray, ...]:
            y_1, y_2, y_3 = wrist(coef)
            z_1 = c6 * y_1 + s6 * y_2
            z_2 = c6 * y_2 - s6 * y_1
            return tuple(g1[:, None, None, i] * z_1 + g2[:, None, None, i] * z_2
                         + tool_z[:, None, None, i] * y_3 for i in range(3))

        c1b, s1b = c1[..., None], s1[..., None]
        f_x, f_y, f_z = back(self._coef_z)
        q234 = np.arctan2(s1b * f_x - c1b * f_y, f_z)
        d_x, d_y, d_z = back(self._coef_d)
        t_y = c1b * (p5[:, None, None, 1] + d_y) - s1b * (p5[:, None, None, 0] + d_x) \
            - self._p2[0]
        t_z = p5[:, None, None, 2] + d_z - self._p2[1]

        # Planar 2R: |a + Rot(φ3) u3| = |t|, then φ2 rotates a + Rot(φ3) u3 onto t.
        a, u3 = self._a, self._u3
        dist2 = t_y * t_y + t_z * t_z
        cos3 = (0.5 * (dist2 - a @ a - u3 @ u3)) / (math.sqrt(a @ a) * math.sqrt(u3 @ u3))
        ok3 = (dist2 > _TINY * _TINY) & (np.abs(cos3) <= one)
        alpha = math.atan2(a[0] * u3[1] - a[1] * u3[0], a @ u3)
        cos3 = np.clip(cos3, -1.0, 1.0)
        sin3 = np.sqrt(1.0 - cos3 * cos3)
        half3 = np.arctan2(sin3, cos3)       # consistent with (cos3, sin3) to rounding
        phi3 = -alpha + np.stack([half3, -half3], axis=-1)
        c3, s3 = _plus_minus(-alpha, cos3, sin3)
        x_y = a[0] + c3 * u3[0] - s3 * u3[1]
        x_z = a[1] + s3 * u3[0] + c3 * u3[1]
        t_y, t_z = t_y[..., None], t_z[..., None]
        phi2 = np.arctan2(x_y * t_z - x_z * t_y, x_y * t_y + x_z * t_z)
        phi4 = q234[..., None] - phi2 - phi3

        q[..., 0] = wrap_angle(q1)[:, :, None, None]
        q[..., 1] = phi2
        q[..., 2] = self._s3 * wrap_angle(phi3)
        q[..., 3] = self._s4 * wrap_angle(phi4)
        q[..., 4] = wrap_angle(q5)[..., None]
        q[..., 5] = wrap_angle(q6)[..., None]
        valid[...] = (ok1[:, None, None] & ok5 & ok3)[..., None]
        if limits:
            for k in np.flatnonzero(self._check_limits):
                q[..., k], inside = self._into_limits(q[..., k], k)
                valid &= inside
        q[~valid] = np.nan

    def _into_limits(self, q: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray]:
        """Return q + 2πj closest to zero within joint k's limits, and where such a j exists."""
        slack = 1e-12
        lower, upper = self.lower[k], self.upper[k]
        with np.errstate(invalid='ignore'):
            j_low = np.ceil((lower - slack - q) / _TWO_PI)
            j_high = np.floor((upper + slack - q) / _TWO_PI)
            turns = np.clip(0.0, j_low, j_high)
            wrapped = np.clip(q + _TWO_PI * turns, lower, upper)
        return wrapped, j_low <= j_high
