"""
The improved tip-over moment (TOM) criterion: per-axis TOM, TOSM, critical axis and ZMP.

Pure numpy + Pinocchio, no ROS.  Everything is expressed in the base frame B (REP-103,
SI units) at the instant evaluated; the Pinocchio world frame is placed on B at that instant,
so the free-flyer configuration is the identity and its velocity and acceleration are the
platform's.

Derivation (see the README, "The computation", for the full text)
-----------------------------------------------------------------
Let W_c = [f; n_O] be the total wrench that the ground applies to the robot, force f [N] and
moment n_O [N·m] about the origin of B.  Newton-Euler for the whole robot gives
W_c = dh/dt - W_g, with h the robot's momentum and W_g the wrench of gravity.  Pinocchio's
RNEA on the free-flyer model returns exactly W_c as the first six joint torques: the
platform's own gravity and inertial wrench plus, through the backward pass, the wrench
transmitted through each module's mount joint (paper eqs. 4-10, including the platform motion
V_0 and the payloads).

The contact points p_1..p_n are counter-clockwise seen from above; a_i is the unit axis from
p_i to p_{i+1} (eq. 12) and n_i = ν × a_i the in-plane normal pointing into the polygon (ν
the ground normal).  The moment of the ground wrench about axis i,

    TOM_i = a_i · (n_O - p_i × f) = L_i · W_c,   L_i = [p_i × a_i, a_i],

is the restoring moment that the contacts not on axis i must supply: on flat ground it equals
Σ_k N_k d_ik over those contacts (normal force N_k [N] times distance d_ik [m] to the axis;
friction lies in the ground plane and has no moment about an in-plane axis).  Contacts can
only push, so TOM_i ≤ 0 means the robot rotates about axis i: TOM_i > 0 is stable, positive
means restoring.  In the paper's modular notation, with f_g the platform's gravity applied at
its centre of mass (lever l_i from the axis) and (f_M, m_M) the wrench of an arm on the
platform at its mount (lever d_i), this is

    TOM_i = (f_g × l_i)·a_i + Σ_arms [ (f_M × d_i)·a_i - m_M·a_i ]   (+ platform inertia),

i.e. eq. (11) with the sign of the m_M term corrected: as printed, eq. (11) adds m_M·a_i,
which contradicts its own (f_M × d_i)·a_i force term (a pure moment pushing the robot
outward over axis i must lower TOM_i).

TOSM φ_i = TOM_i / TOM_norm (eq. 14), φ = min_i φ_i (eq. 15); the critical axis is the argmin.
The ZMP is the point z of the ground plane about which the ground moment has no in-plane
component; TOM_i = (ν·f) d_i(z) with d_i(z) the signed distance of z to edge i, so φ and the
ZMP margin agree in sign.

Beyond the paper, the platform's own inertial wrench (-I_0 a_0 - v_0 ×* I_0 v_0) is kept by
default; ``platform_inertia=False`` drops it, giving the paper's exact form.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Dict, Optional

import numpy as np
import pinocchio as pin

from tosm_monitor.core.robot import ConfigError, Payload, RobotModel

__all__ = ['StabilityEvaluator', 'StabilityResult', 'motion_cross_force']

_BATCH_CHUNK = 16384     # states per batched RNEA call (bounds the temporary arrays)
_MIN_NORMAL_FORCE = 1e-6   # [N] below this the ZMP is undefined (robot not pressed on ground)


@dataclass(frozen=True)
class StabilityResult:
    """
    Stability of one state, or of N states (leading dimension N on every array).

    Attributes
    ----------
    tom
        (..., n) tip-over moment TOM_i about each axis [N·m]; > 0 restoring.
    margins
        (..., n) φ_i = TOM_i / TOM_norm [-].
    margin
        (...,) φ = min_i φ_i [-].
    critical_axis
        (...,) index i of the axis with the smallest margin (-1 where the state is invalid).
    critical_edge
        (..., 2, 3) endpoints p_i, p_{i+1} of the critical axis in the base frame [m].
    contact_wrench
        (..., 6) net ground wrench on the robot [f; n_O]: force [N], moment about the base
        origin [N·m], base frame.
    zmp
        (..., 3) zero-moment point on the ground plane, base frame [m] (NaN if the ground
        pushes with no normal force).
    zmp_distance
        (...,) signed distance of the ZMP to the support polygon boundary, > 0 inside [m].
    valid
        (...,) False where the state or the result was not finite (all outputs NaN there).

    """

    tom: np.ndarray
    margins: np.ndarray
    margin: np.ndarray
    critical_axis: np.ndarray
    critical_edge: np.ndarray
    contact_wrench: np.ndarray
    zmp: np.ndarray
    zmp_distance: np.ndarray
    valid: np.ndarray

    def row(self, k: int) -> 'StabilityResult':
        """Return state ``k`` of a batch result as a single-state result."""
        return StabilityResult(self.tom[k], self.margins[k], float(self.margin[k]),
                               int(self.critical_axis[k]), self.critical_edge[k],
                               self.contact_wrench[k], self.zmp[k], float(self.zmp_distance[k]),
                               bool(self.valid[k]))

    def select(self, rows: np.ndarray) -> 'StabilityResult':
        """Return the states ``rows`` (indices or a mask) of a batch result as a batch."""
        return StabilityResult(*(getattr(self, name)[rows] for name in _RESULT_FIELDS))


_RESULT_FIELDS = ('tom', 'margins', 'margin', 'critical_axis', 'critical_edge',
                  'contact_wrench', 'zmp', 'zmp_distance', 'valid')


def _skew(x: np.ndarray) -> np.ndarray:
    """Return the matrix [x]x with [x]x y = x × y."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def motion_cross_force(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """
    Spatial cross product v ×* f, Pinocchio ordering (linear first), batched over rows.

    Parameters
    ----------
    v
        (..., 6) twist [v; ω] [m/s, rad/s].
    f
        (..., 6) wrench [f; n] [N, N·m].

    """
    lin, ang = v[..., :3], v[..., 3:]
    force, moment = f[..., :3], f[..., 3:]
    return np.concatenate([np.cross(ang, force), np.cross(ang, moment) + np.cross(lin, force)],
                          axis=-1)


class StabilityEvaluator:
    """
    Evaluate the TOM criterion for a configured robot.

    Parameters
    ----------
    robot
        The robot model (its payloads are read at each evaluation).
    platform_inertia
        Include the platform's own inertial wrench (default: the robot config's setting,
        itself true by default).  False gives the paper's exact form.

    Notes
    -----
    State conventions, all in the base frame B:

    * ``q``, ``dq``, ``ddq``: monitored joint positions [rad or m], velocities [rad/s or m/s]
      and accelerations [rad/s² or m/s²], in ``robot.joint_names`` order;
    * ``twist`` = [v; ω]: velocity of the origin of B and angular velocity of B [m/s, rad/s],
      as in nav_msgs/Odometry's twist (child frame);
    * ``accel`` = d/dt of the twist's components in B [m/s², rad/s²] (Pinocchio's spatial
      acceleration): the classical acceleration of B's origin is accel[:3] + ω × v;
    * ``gravity``: gravity vector in B [m/s²]; (0, 0, -9.80665) on flat ground.

    """

    def __init__(self, robot: RobotModel, platform_inertia: Optional[bool] = None):
        self.robot = robot
        self.model = robot.model
        self.data = self.model.createData()
        self._data_check = self.model.createData()
        self.polygon = robot.polygon
        self.platform_inertia = (robot.config.platform_inertia if platform_inertia is None
                                 else bool(platform_inertia))
        self.default_gravity = np.array(robot.config.gravity, dtype=float)
        self._lines_t = np.ascontiguousarray(self.polygon.plucker.T)   # (6, n)
        self._nv = self.model.nv
        self._v_index = robot.v_index
        self._q_index = robot.q_index
        self._plain_joints = robot.plain_joints
        self._q_buf = robot.q_neutral.copy()
        self._v_buf = np.zeros(self._nv)
        self._a_buf = np.zeros(self._nv)
        self._edges = np.stack([self.polygon.edge(i) for i in range(self.polygon.n_axes)])
        self._edges.setflags(write=False)   # results hand out views of it
        # ZMP as linear maps of the wrench (np.cross costs ~25 µs a call on small arrays):
        # ν·f = W·[ν; 0] and ν × (n_O - p_0 × f) = Z W with Z = [ν]x [-[p_0]x, I].
        normal = self.polygon.normal
        self._zmp_origin = self.polygon.vertices[0]
        self._normal_row = np.concatenate([normal, np.zeros(3)])
        self._zmp_map_t = np.ascontiguousarray(
            (_skew(normal) @ np.hstack([-_skew(self._zmp_origin), np.eye(3)])).T)
        self.tom_norm = self._resolve_tom_norm()
        self._inv_norm = 1.0 / self.tom_norm

    # -- set-up --------------------------------------------------------------------------------

    def _resolve_tom_norm(self) -> float:
        spec = self.robot.config.tom_norm
        if not isinstance(spec, str):
            return float(spec)
        saved = self.robot.payloads
        try:
            for arm in saved:
                self.robot.set_payload(arm, Payload())
            wrench = self.contact_wrench(self.robot.posture(spec))
        finally:
            for arm, payload in saved.items():
                self.robot.set_payload(arm, payload)
        tom_norm = float(np.min(wrench @ self._lines_t))
        if not tom_norm > 0.0:
            raise ConfigError(self.robot.config.source, 'tom_norm.reference_posture', spec,
                              f'robot not statically stable there (min TOM {tom_norm:.3f} N·m)')
        return tom_norm

    def set_payload(self, arm: str, mass: float, com=(0.0, 0.0, 0.0)) -> None:
        """Set an arm's payload: ``mass`` [kg], ``com`` in the end-effector frame [m]."""
        self.robot.set_payload(arm, Payload(float(mass), tuple(float(c) for c in com)))

    # -- state vectors -------------------------------------------------------------------------

    # Reused buffers: RNEA keeps no reference to its inputs, and filling preallocated arrays
    # saves a few µs per state on the single-state path.

    def configuration(self, q) -> np.ndarray:
        """Return Pinocchio's configuration of monitored joints ``q`` (a reused buffer)."""
        return self._configuration(q)

    def _configuration(self, q) -> np.ndarray:
        if self._plain_joints:
            self._q_buf[self._q_index] = q
            return self._q_buf
        return self.robot.configuration(q)

    def _velocity(self, twist, dq) -> np.ndarray:
        v = self._v_buf
        v[:6] = 0.0 if twist is None else twist
        v[self._v_index] = 0.0 if dq is None else dq
        return v

    def _acceleration(self, accel, ddq, gravity) -> np.ndarray:
        """Pinocchio acceleration with gravity folded in: a_0 - g (Pinocchio's own trick)."""
        a = self._a_buf
        a[:6] = 0.0 if accel is None else accel
        a[:3] -= self.default_gravity if gravity is None else gravity
        a[self._v_index] = 0.0 if ddq is None else ddq
        return a

    # -- wrenches ------------------------------------------------------------------------------

    def contact_wrench(self, q, dq=None, ddq=None, twist=None, accel=None,
                       gravity=None) -> np.ndarray:
        """
        Net ground wrench on the robot W_c = [f; n_O] in the base frame [N, N·m].

        One RNEA pass on the free-flyer model: the free-flyer's joint wrench is the platform's
        gravity and inertia plus the reactions of every module mounted on it.
        """
        tau = pin.rnea(self.model, self.data, self._configuration(q),
                       self._velocity(twist, dq), self._acceleration(accel, ddq, gravity))
        wrench = tau[:6]
        if not self.platform_inertia:
            wrench = wrench - self._platform_inertial_wrench(twist, accel)
        return wrench

    def _platform_inertial_wrench(self, twist, accel) -> np.ndarray:
        """I_0 a_0 + v_0 ×* I_0 v_0 [N, N·m], batched over leading dimensions."""
        inertia = self.model.inertias[1].matrix()
        twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=float)
        accel = np.zeros(6) if accel is None else np.asarray(accel, dtype=float)
        return accel @ inertia.T + motion_cross_force(twist, twist @ inertia.T)

    def mount_wrenches(self, q, dq=None, ddq=None, twist=None, accel=None,
                       gravity=None) -> Dict[str, np.ndarray]:
        """
        Wrench of each arm on the body it is mounted on, [f_M; m_M] about the base origin.

        It is the reaction to the wrench -w_1 transmitted through the arm's joint 1 (paper
        eq. 9), from the same RNEA pass, expressed in the base frame [N, N·m].
        """
        self.contact_wrench(q, dq, ddq, twist, accel, gravity)
        return {arm: -self._placement(j).act(self.data.f[j]).vector
                for arm, j in self.robot.mount_joint_ids.items()}

    def _placement(self, joint: int) -> pin.SE3:
        """Placement of a joint in the base frame from the last RNEA pass (it fills liMi only)."""
        placement = self.data.liMi[joint]
        joint = self.model.parents[joint]
        while joint > 1:
            placement = self.data.liMi[joint] * placement
            joint = self.model.parents[joint]
        return placement

    def contact_wrench_modular(self, q, dq=None, ddq=None, twist=None, accel=None,
                               gravity=None) -> np.ndarray:
        """
        W_c assembled module by module, as in the paper's section 5 decomposition.

        The platform's gravity (and, if enabled, inertia) written out by hand, plus the
        reaction of every module mounted on the platform from the RNEA forces at its mount.
        """
        self.contact_wrench(q, dq, ddq, twist, accel, gravity)
        g = self.default_gravity if gravity is None else np.asarray(gravity, dtype=float)
        platform = self.model.inertias[1]
        com = platform.lever
        weight = platform.mass * g
        wrench = -np.concatenate([weight, np.cross(com, weight)])
        if self.platform_inertia:
            wrench = wrench + self._platform_inertial_wrench(twist, accel)
        for j in self.robot.platform_children:
            wrench = wrench + self.data.liMi[j].act(self.data.f[j]).vector
        return wrench

    def contact_wrench_centroidal(self, q, dq=None, ddq=None, twist=None, accel=None,
                                  gravity=None) -> np.ndarray:
        """
        W_c from the whole robot's centroidal momentum rate: dh_G/dt - m g, moved to B.

        An independent whole-body computation (Pinocchio's centroidal momentum time
        variation, no backward force pass); always includes the platform's inertia.
        """
        data = self._data_check
        g = self.default_gravity if gravity is None else np.asarray(gravity, dtype=float)
        a = self._acceleration(accel, ddq, np.zeros(3))
        pin.computeCentroidalMomentumTimeVariation(
            self.model, data, self._configuration(q), self._velocity(twist, dq), a)
        mass = data.mass[0]
        com = data.com[0]
        force = data.dhg.linear - mass * g
        moment = data.dhg.angular + np.cross(com, force)
        return np.concatenate([force, moment])

    def center_of_mass(self, q) -> np.ndarray:
        """Return the whole robot's centre of mass in the base frame, payloads included [m]."""
        return np.array(pin.centerOfMass(self.model, self._data_check, self._configuration(q)))

    # -- evaluation ----------------------------------------------------------------------------

    def evaluate(self, q, dq=None, ddq=None, twist=None, accel=None,
                 gravity=None) -> StabilityResult:
        """
        Evaluate one state (see the class notes for conventions and units).

        Raises
        ------
        ValueError
            If the state is not finite.

        """
        result = self.from_wrench(self.contact_wrench(q, dq, ddq, twist, accel, gravity))
        if not result.valid:
            raise ValueError('non-finite state')
        return result

    def evaluate_batch(self, q, dq=None, ddq=None, twist=None, accel=None,
                       gravity=None) -> StabilityResult:
        """
        Evaluate N states; arguments are (N, ·) arrays (``gravity`` may be (3,)).

        Invalid rows (non-finite inputs) come back with ``valid`` False and NaN outputs.
        """
        q = np.asarray(q, dtype=float)
        count = len(q)
        twist = np.broadcast_to(0.0 if twist is None else twist, (count, 6))
        accel = np.broadcast_to(0.0 if accel is None else accel, (count, 6))
        gravity = np.broadcast_to(self.default_gravity if gravity is None else gravity,
                                  (count, 3))
        wrench = np.empty((count, 6))
        for start in range(0, count, _BATCH_CHUNK):
            rows = slice(start, start + _BATCH_CHUNK)
            wrench[rows] = self._batch_wrench(q[rows], None if dq is None else dq[rows],
                                              None if ddq is None else ddq[rows],
                                              twist[rows], accel[rows], gravity[rows])
        if not self.platform_inertia:
            wrench -= self._platform_inertial_wrench(twist, accel)
        return self.from_wrench(wrench)

    def _batch_wrench(self, q: np.ndarray, dq: Optional[np.ndarray],
                      ddq: Optional[np.ndarray], twist: np.ndarray, accel: np.ndarray,
                      gravity: np.ndarray) -> np.ndarray:
        """Return the ground wrenches W_c of a chunk of states, (N, 6) [N, N·m]."""
        count = len(q)
        q_full = self.robot.configurations(q)
        v = np.zeros((count, self._nv))
        a = np.zeros((count, self._nv))
        v[:, :6] = twist
        a[:, :6] = accel
        a[:, :3] -= gravity
        if dq is not None:
            v[:, self._v_index] = dq
        if ddq is not None:
            a[:, self._v_index] = ddq
        # Pinocchio's batched RNEA on one thread: the same C++ per state as pin.rnea, without
        # a Python call per state.  The pool copies the model, so it is made per call
        # (~0.1 ms): payloads may have changed the model's inertias since the last one.
        pool = pin.ModelPool(self.model, 1)
        return pin.rneaInParallel(1, pool, q_full.T, v.T, a.T)[:6].T

    def from_wrench(self, wrench: np.ndarray) -> StabilityResult:
        """
        Margins, critical axis and ZMP from ground wrenches W_c, (6,) or (N, 6).

        Parameters
        ----------
        wrench
            [f; n_O] in the base frame [N, N·m].

        """
        wrench = np.asarray(wrench, dtype=float)
        if wrench.ndim == 1:
            return self._from_single_wrench(wrench)
        tom = wrench @ self._lines_t
        margins = tom * self._inv_norm
        # A finite wrench can still give infinite moments (huge values): not a margin either.
        valid = np.isfinite(wrench).all(axis=-1) & np.isfinite(margins).all(axis=-1)
        safe = np.where(valid[:, None], margins, np.inf)
        critical = np.argmin(safe, axis=1)
        margin = np.where(valid, safe[np.arange(len(safe)), critical], np.nan)
        critical[~valid] = -1
        edge = np.where(valid[:, None, None], self._edges[critical], np.nan)
        normal_force = wrench @ self._normal_row
        with np.errstate(divide='ignore', invalid='ignore'):
            pressed = normal_force > _MIN_NORMAL_FORCE
            scale = np.where(pressed, 1.0 / np.where(pressed, normal_force, 1.0), np.nan)
            zmp = self._zmp_origin + (wrench @ self._zmp_map_t) * scale[:, None]
            # Inside the polygon the distance to the boundary is min_i d_i = min_i TOM_i / ν·f.
            distance = tom.min(axis=1) * scale
            outside = distance < 0.0
        if outside.any():
            distance[outside] = self.polygon.signed_distance(zmp[outside])
        return StabilityResult(tom, margins, margin, critical, edge, wrench, zmp, distance,
                               valid)

    def _from_single_wrench(self, wrench: np.ndarray) -> StabilityResult:
        """Scalar fast path of ``from_wrench`` (numpy's vector machinery costs µs per call)."""
        tom = wrench @ self._lines_t
        margins = tom * self._inv_norm
        critical = int(margins.argmin())
        margin = float(margins[critical])
        if not (math.isfinite(margin) and np.isfinite(margins).all()
                and np.isfinite(wrench).all()):
            return self._invalid(tom.shape)
        normal_force = float(wrench @ self._normal_row)
        if normal_force > _MIN_NORMAL_FORCE:
            scale = 1.0 / normal_force
            zmp = self._zmp_origin + (wrench @ self._zmp_map_t) * scale
            distance = float(tom[critical]) * scale
            if distance < 0.0:
                distance = float(self.polygon.signed_distance(zmp))
        else:
            zmp = np.full(3, np.nan)
            distance = float('nan')
        return StabilityResult(tom, margins, margin, critical, self._edges[critical], wrench,
                               zmp, distance, True)

    def _invalid(self, shape) -> StabilityResult:
        nan = float('nan')
        return StabilityResult(np.full(shape, nan), np.full(shape, nan), nan, -1,
                               np.full((2, 3), nan), np.full(6, nan), np.full(3, nan), nan,
                               np.bool_(False))
