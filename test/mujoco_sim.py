"""
A MuJoCo twin of a configured robot, standing on its contact points, for the TOM validation.

The twin is built from the robot's URDF by MuJoCo's own URDF parser, independently of the
Pinocchio model of ``tosm_monitor``: the URDF is preprocessed (visuals, collisions and the
Gazebo/transmission extensions dropped, the joints the configuration does not monitor made
fixed at their locked value, which must be 0), MuJoCo is told to take the inertials as they are,
and the twin then gets

* a free joint on the URDF root link, which is the configured base frame B;
* flat ground z = 0, either fixed or the top of a heavy plate that is servoed through
  horizontal translations and yaw (a moving platform the robot rides on without slipping);
* one small sphere per ground contact point p_k (base frame), welded to the root body with its
  bottom on p_k: the only geoms that touch the ground;
* each arm's payload as a near-point mass welded to its end-effector link;
* a computed-torque servo (motor actuators) on every monitored joint, tracking a trajectory
  given as a function of time;
* optionally (``imu_frame``) an IMU: MuJoCo's own accelerometer, gyro and frame-orientation
  sensors on a site at the origin of that (platform) body, and (``gravity``) a world gravity
  other than MuJoCo's default, e.g. tilted for a slope while the ground stays the plane z = 0.

``MujocoTwin.sample`` reads MuJoCo's state after ``mj_forward`` and converts it to the
core's conventions (all in B): MuJoCo's free joint has qvel = [v_w; ω_b], the linear velocity
of the body origin in the world frame and the angular velocity in the body frame, and qacc their
time derivatives, so twist = [Rᵀ v_w; ω_b], accel = [Rᵀ a_w - ω_b × Rᵀ v_w; ω̇_b] and
gravity = Rᵀ g_w.  The ground wrench is summed from MuJoCo's contact forces.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from tosm_monitor.core.robot import RobotModel

__all__ = ['MujocoTwin', 'Recording', 'Samples', 'contact_distances', 'mujoco_urdf']

SPHERE_RADIUS = 0.01            # [m] contact spheres
PAYLOAD_INERTIA = 1e-7          # [kg·m²] principal moments of the (near-point) payload bodies
_DROPPED_TAGS = ('visual', 'collision', 'gazebo', 'transmission')
_JOINT_DETAILS = ('axis', 'limit', 'dynamics', 'mimic', 'safety_controller', 'calibration')
PLATE_MASS = 2000.0             # [kg] moving ground plate
PLATE_HALF_SIZE = (5.0, 5.0, 0.05)   # [m]
Trajectory = Callable[[float], Tuple[np.ndarray, np.ndarray, np.ndarray]]


def _full_inertia(model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
    """Fill ``out`` with the dense joint-space inertia M(q) (MuJoCo 4 and 3 signatures)."""
    try:
        mujoco.mj_fullM(model, data, out)
    except TypeError:
        mujoco.mj_fullM(model, out, data.qM)


def _inertia_matrix(element: ET.Element) -> np.ndarray:
    names = ('ixx', 'ixy', 'ixz', 'iyy', 'iyz', 'izz')
    ixx, ixy, ixz, iyy, iyz, izz = (float(element.get(n, '0')) for n in names)
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def mujoco_urdf(robot: RobotModel) -> Tuple[str, Dict[str, float]]:
    """
    Return the robot's URDF preprocessed for MuJoCo's parser, and the inertia changes made.

    Visuals, collisions (TIAGo's are package:// meshes) and Gazebo/transmission extensions
    are dropped; every movable joint that is not monitored becomes fixed, which is exact
    because all locked values are 0 (asserted).  A ``<mujoco><compiler/></mujoco>`` block makes
    MuJoCo use the URDF inertials as they are: no fusion of static bodies, no inertia from
    geoms, no balancing, no mass or inertia bounds.

    Returns
    -------
    str
        The URDF text.
    dict
        Link name -> largest change [kg·m²] of its inertia tensor: a tensor that is not
        positive definite (TIAGo's 1 mg antennas), which MuJoCo rejects, is replaced by its
        diagonal.

    """
    root = ET.parse(robot.config.urdf_path).getroot()
    for parent in list(root.iter()):
        for child in list(parent):
            if child.tag in _DROPPED_TAGS:
                parent.remove(child)
    monitored = set(robot.joint_names)
    for joint in root.findall('joint'):
        name = joint.get('name')
        if joint.get('type') == 'fixed' or name in monitored:
            continue
        locked = robot.config.locked_joints.get(name, 0.0)
        assert locked == 0.0, f'{name} locked at {locked}: only 0 is made exact by type=fixed'
        joint.set('type', 'fixed')
        for child in list(joint):
            if child.tag in _JOINT_DETAILS:
                joint.remove(child)
    changed = {}
    for link in root.findall('link'):
        element = link.find('inertial/inertia')
        if element is None:
            continue
        inertia = _inertia_matrix(element)
        if np.any(inertia != 0.0) and np.linalg.eigvalsh(inertia)[0] <= 0.0:
            for name in ('ixy', 'ixz', 'iyz'):
                element.set(name, '0')
            changed[link.get('name')] = float(np.abs(inertia - np.diag(np.diag(inertia))).max())
    extension = ET.SubElement(root, 'mujoco')
    ET.SubElement(extension, 'compiler', fusestatic='false', discardvisual='false',
                  inertiafromgeom='false', balanceinertia='false', boundmass='0',
                  boundinertia='0', settotalmass='-1', autolimits='true', angle='radian')
    return ET.tostring(root, encoding='unicode'), changed


@dataclass(frozen=True)
class Samples:
    """
    MuJoCo states in the core's conventions, one row per sample (all in the base frame).

    Attributes
    ----------
    time
        (N,) simulation time [s].
    q, dq, ddq
        (N, n) monitored joints in ``robot.joint_names`` order.
    twist, accel, gravity
        (N, 6), (N, 6), (N, 3) base motion and gravity, as ``StabilityEvaluator`` takes them.
    normal_forces
        (N, m) normal force N_k of the ground on each contact sphere, in
        ``robot.polygon.contacts`` order [N] (0 when the contact is gone).
    wrench
        (N, 6) ground wrench [f; n_O] about the base origin from MuJoCo's contact forces
        (normal and friction, at MuJoCo's contact points) [N, N·m].
    rotation
        (N, 3, 3) orientation of the base in the world frame.
    position
        (N, 3) base origin in the world frame [m].

    """

    time: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    gravity: np.ndarray
    normal_forces: np.ndarray
    wrench: np.ndarray
    rotation: np.ndarray
    position: np.ndarray

    def __len__(self) -> int:
        """Return the number of samples."""
        return len(self.time)

    @property
    def tilt(self) -> np.ndarray:
        """Return the (N,) angle between the base z axis and the world vertical [rad]."""
        return np.arccos(np.clip(self.rotation[:, 2, 2], -1.0, 1.0))


def contact_distances(robot: RobotModel) -> np.ndarray:
    """
    Return the (m, n) signed distances d_ik = (p_k - p_i) · n_i of contact k to axis i [m].

    Contacts on axis i have d_ik = 0 (up to rounding, set to exactly 0 below 1e-12 m).
    """
    polygon = robot.polygon
    distances = np.einsum('kni,ni->kn', polygon.contacts[:, None, :] - polygon.vertices[None],
                          polygon.inward)
    distances[np.abs(distances) < 1e-12] = 0.0
    return distances


class MujocoTwin:
    """
    MuJoCo model and simulation of a configured robot standing on its contact points.

    Parameters
    ----------
    robot
        The core's robot model; its current payloads are mirrored as near-point masses.
    timestep
        MuJoCo time step [s].
    friction
        Sliding friction coefficient of the contacts [-] (high: no slipping).
    solref
        Contact (time constant [s], damping ratio [-]): stiff contacts.
    bandwidth
        Natural frequency of the joint servos [Hz].
    moving_ground
        Stand the robot on a plate with two horizontal slide joints and a yaw hinge, driven
        by the ``ground`` trajectory of ``run``, instead of on the fixed world plane.
    gravity
        World gravity [m/s²] (None: MuJoCo's default).  Tilted, it makes the ground plane
        z = 0 a slope.
    imu_frame
        Name of a body rigidly attached to the platform (a URDF link) that carries an IMU:
        a site ``imu`` at its origin with MuJoCo's accelerometer (specific force), gyro and
        frame-orientation sensors (see ``imu_reading``).  None: no IMU.
    solimp
        MuJoCo's contact impedance (dmin, dmax, width, midpoint, power) of the ground and
        the contact spheres (None: MuJoCo's default).  A small dmin over a small width makes
        a contact soft near zero penetration, so that one carrying little load does not
        chatter (drop out for single steps) as the stiff default does.

    """

    def __init__(self, robot: RobotModel, timestep: float = 5e-4, friction: float = 1.5,
                 solref: Tuple[float, float] = (0.002, 1.0), bandwidth: float = 15.0,
                 moving_ground: bool = False, gravity: Optional[Sequence[float]] = None,
                 imu_frame: Optional[str] = None, solimp: Optional[Sequence[float]] = None):
        self.robot = robot
        text, self.inertia_changes = mujoco_urdf(robot)
        spec = mujoco.MjSpec.from_string(text)
        root = spec.worldbody.first_body()
        assert root.name == robot.config.base_frame, \
            f'URDF root {root.name!r} is not the base frame {robot.config.base_frame!r}'
        root.add_freejoint(name='base_free')
        spec.option.timestep = timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.tolerance = 1e-10
        for joint in spec.joints:
            joint.damping = 0.0 * joint.damping        # (MuJoCo 4: polynomial coefficients)
            joint.stiffness = 0.0 * joint.stiffness
            joint.armature = 0.0
            joint.frictionloss = 0.0
            joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE           # no joint limits,
            joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE     # nor URDF effort caps
        friction3 = [friction, 0.0, 0.0]
        ground_geom = {'contype': 0, 'conaffinity': 1, 'condim': 3, 'friction': friction3,
                       'solref': list(solref)}
        self.ground_joints: Tuple[str, ...] = ()
        if moving_ground:
            plate = spec.worldbody.add_body(name='plate', mass=PLATE_MASS,
                                            ipos=[0.0, 0.0, -PLATE_HALF_SIZE[2]],
                                            inertia=[PLATE_MASS * 10.0] * 3,
                                            explicitinertial=True)
            self.ground_joints = ('plate_x', 'plate_y', 'plate_yaw')
            for name, kind, axis in zip(self.ground_joints,
                                        (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE,
                                         mujoco.mjtJoint.mjJNT_HINGE),
                                        ([1, 0, 0], [0, 1, 0], [0, 0, 1])):
                plate.add_joint(name=name, type=kind, axis=axis)
            plate.add_geom(name='ground', type=mujoco.mjtGeom.mjGEOM_BOX,
                           size=list(PLATE_HALF_SIZE), pos=[0.0, 0.0, -PLATE_HALF_SIZE[2]],
                           mass=0.0, **ground_geom)
        else:
            spec.worldbody.add_geom(name='ground', type=mujoco.mjtGeom.mjGEOM_PLANE,
                                    size=[0.0, 0.0, 1.0], **ground_geom)
        self.contact_names = []
        for k, point in enumerate(robot.polygon.contacts):
            name = f'contact_{k}'
            root.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                          size=[SPHERE_RADIUS, 0.0, 0.0],
                          pos=list(point + np.array([0.0, 0.0, SPHERE_RADIUS])),
                          contype=1, conaffinity=0, condim=3, friction=friction3,
                          solref=list(solref), mass=0.0)
            self.contact_names.append(name)
        for arm in robot.config.arms:
            payload = robot.payloads.get(arm.name)
            if payload is None or payload.mass == 0.0:
                continue
            carrier = spec.body(arm.end_effector)
            assert carrier is not None, f'no MuJoCo body {arm.end_effector!r}'
            carrier.add_body(name=f'payload_{arm.name}', pos=list(payload.com),
                             mass=payload.mass, ipos=[0.0, 0.0, 0.0],
                             inertia=[PAYLOAD_INERTIA] * 3, explicitinertial=True)
        for name in robot.joint_names + self.ground_joints:
            actuator = spec.add_actuator(name=name, target=name,
                                         trntype=mujoco.mjtTrn.mjTRN_JOINT)
            actuator.set_to_motor()
        if gravity is not None:
            spec.option.gravity = [float(g) for g in gravity]
        if solimp is not None:
            for name in ['ground'] + self.contact_names:
                spec.geom(name).solimp = [float(v) for v in solimp]
        if imu_frame is not None:
            carrier = spec.body(imu_frame)
            assert carrier is not None, f'no MuJoCo body {imu_frame!r} for the IMU'
            carrier.add_site(name='imu', pos=[0.0, 0.0, 0.0], quat=[1.0, 0.0, 0.0, 0.0])
            for suffix, kind in (('accel', mujoco.mjtSensor.mjSENS_ACCELEROMETER),
                                 ('gyro', mujoco.mjtSensor.mjSENS_GYRO),
                                 ('quat', mujoco.mjtSensor.mjSENS_FRAMEQUAT)):
                spec.add_sensor(name=f'imu_{suffix}', type=kind,
                                objtype=mujoco.mjtObj.mjOBJ_SITE, objname='imu')
        self.imu_frame = imu_frame
        self.spec = spec
        self.model = model = spec.compile()
        self.data = mujoco.MjData(model)
        passive = ('dof_damping', 'dof_dampingpoly', 'dof_armature', 'dof_frictionloss',
                   'jnt_stiffness', 'actuator_armature', 'actuator_damping')
        assert not any(np.any(getattr(model, name, 0.0)) for name in passive), \
            'joint damping, stiffness, friction or armature left in the model'
        self.root_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root.name)
        free = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, 'base_free')
        self.free_qpos = int(model.jnt_qposadr[free])
        self.free_dof = int(model.jnt_dofadr[free])
        assert model.body_dofnum[self.root_id] == 6
        self.qpos_index, self.dof_index = self._joint_indices(robot.joint_names)
        self.ground_qpos, self.ground_dof = self._joint_indices(self.ground_joints)
        assert model.nv == 6 + len(robot.joint_names) + len(self.ground_joints), \
            'MuJoCo has joints the core does not monitor'
        self.servo_dof = np.concatenate([self.dof_index, self.ground_dof]).astype(int)
        self.servo_qpos = np.concatenate([self.qpos_index, self.ground_qpos]).astype(int)
        self.actuator_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
                                      for n in robot.joint_names + self.ground_joints])
        self.geom_contact = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n): k
                             for k, n in enumerate(self.contact_names)}
        self.gravity_world = model.opt.gravity.copy()
        self.omega = 2.0 * np.pi * bandwidth
        self._inertia = np.zeros((model.nv, model.nv))
        self._force = np.zeros(6)
        self.contact_geoms = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
                                       for n in self.contact_names], dtype=int)
        self._geom_to_contact = np.full(model.ngeom, -1, dtype=int)
        self._geom_to_contact[self.contact_geoms] = np.arange(len(self.contact_names))
        self.imu_site = -1
        self._imu_slices: Tuple[slice, ...] = ()
        if imu_frame is not None:
            self.imu_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, 'imu')
            slices = []
            for suffix in ('accel', 'gyro', 'quat'):
                sensor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f'imu_{suffix}')
                start = int(model.sensor_adr[sensor])
                slices.append(slice(start, start + int(model.sensor_dim[sensor])))
            self._imu_slices = tuple(slices)

    def _joint_indices(self, names) -> Tuple[np.ndarray, np.ndarray]:
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
        assert all(i >= 0 for i in ids), f'joints missing in the MuJoCo model: {names}'
        return (np.array(self.model.jnt_qposadr[ids], dtype=int),
                np.array(self.model.jnt_dofadr[ids], dtype=int))

    @property
    def robot_mass(self) -> float:
        """Return the total mass of the robot in the MuJoCo model, payloads included [kg]."""
        return float(self.model.body_subtreemass[self.root_id])

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """
        Return MuJoCo's joint-space inertia at joint positions ``q``, base at the world origin.

        Rows and columns: the free joint [v; ω] (body origin, world = base axes here), then the
        monitored joints in ``robot.joint_names`` order.
        """
        self.reset(q)
        _full_inertia(self.model, self.data, self._inertia)
        index = np.concatenate([np.arange(self.free_dof, self.free_dof + 6), self.dof_index])
        return self._inertia[np.ix_(index, index)].copy()

    def reset(self, q0: np.ndarray, position=(0.0, 0.0)) -> None:
        """
        Put the robot at rest, contact spheres on the ground, joints at ``q0``.

        ``position`` is the (x, y) of the base origin in the world (on the plate) [m].
        """
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        free = self.free_qpos
        data.qpos[free:free + 7] = [position[0], position[1], 0.0, 1.0, 0.0, 0.0, 0.0]
        data.qpos[self.qpos_index] = q0
        mujoco.mj_forward(model, data)

    def _control(self, q_ref, dq_ref, ddq_ref) -> None:
        """Apply computed torques: joint block of M(q) (PD law + feedforward) + bias forces."""
        model, data = self.model, self.data
        _full_inertia(model, data, self._inertia)
        dofs = self.servo_dof
        command = (ddq_ref + self.omega ** 2 * (q_ref - data.qpos[self.servo_qpos])
                   + 2.0 * self.omega * (dq_ref - data.qvel[dofs]))
        data.ctrl[self.actuator_ids] = (self._inertia[np.ix_(dofs, dofs)] @ command
                                        + data.qfrc_bias[dofs])

    def run(self, trajectory: Trajectory, duration: float, every: int = 1,
            settle: float = 0.3, ground: Optional[Trajectory] = None) -> Samples:
        """
        Settle, then servo the joints on ``trajectory`` for ``duration`` [s], sampling the state.

        For ``settle`` [s] the joints hold ``trajectory(0)`` while the contacts settle
        (nothing is sampled); then ``trajectory(t)``, t counted from the end of settling,
        gives the joint references (q, dq, ddq), and a sample is taken every ``every`` steps.
        ``ground(t)`` gives the plate's (x, y, yaw) references likewise (moving ground only;
        the plate rests at 0 while settling).
        """
        model, data = self.model, self.data
        q_hold = trajectory(0.0)[0]
        hold = np.concatenate([q_hold, np.zeros(len(self.ground_joints))])
        rest = np.zeros_like(hold)
        for _ in range(int(round(settle / model.opt.timestep))):
            self._control(hold, rest, rest)
            mujoco.mj_step(model, data)
        start = data.time
        rows = []
        for step in range(int(round(duration / model.opt.timestep))):
            references = trajectory(data.time - start)
            if self.ground_joints:
                plate = ground(data.time - start) if ground is not None else (rest[:3],) * 3
                references = [np.concatenate(pair) for pair in zip(references, plate)]
            self._control(*references)
            if step % every == 0:
                mujoco.mj_forward(model, data)
                rows.append(self.sample())
            mujoco.mj_step(model, data)
        return Samples(*(np.array(column) for column in zip(*rows)))

    def sample(self) -> tuple:
        """
        Return the current state in the core's conventions (``mj_forward`` must have run).

        A tuple in ``Samples`` field order, for one row.
        """
        model, data = self.model, self.data
        rotation = data.xmat[self.root_id].reshape(3, 3).copy()
        origin = data.xpos[self.root_id].copy()
        free = self.free_dof
        v_b = rotation.T @ data.qvel[free:free + 3]
        omega = data.qvel[free + 3:free + 6].copy()
        twist = np.concatenate([v_b, omega])
        accel = np.concatenate([rotation.T @ data.qacc[free:free + 3] - np.cross(omega, v_b),
                                data.qacc[free + 3:free + 6]])
        gravity = rotation.T @ self.gravity_world
        normal = np.zeros(len(self.contact_names))
        wrench = np.zeros(6)
        for index in range(data.ncon):
            contact = data.contact[index]
            if contact.exclude != 0 or contact.efc_address < 0:
                continue
            if contact.geom2 in self.geom_contact:
                k, sign = self.geom_contact[contact.geom2], 1.0
            else:
                k, sign = self.geom_contact[contact.geom1], -1.0
            mujoco.mj_contactForce(model, data, index, self._force)
            normal[k] += self._force[0]
            # The contact frame's rows are (normal, tangents); the force acts on geom2.
            force = rotation.T @ (sign * contact.frame.reshape(3, 3).T @ self._force[:3])
            point = rotation.T @ (contact.pos - origin)
            wrench += np.concatenate([force, np.cross(point, force)])
        return (data.time, data.qpos[self.qpos_index].copy(), data.qvel[self.dof_index].copy(),
                data.qacc[self.dof_index].copy(), twist, accel, gravity, normal, wrench,
                rotation, origin)

    # -- additions for the estimator validation (IMU, slope, every-step recording) ------------

    def imu_reading(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return MuJoCo's IMU sensors (``mj_forward`` must have run; needs ``imu_frame``).

        (specific force [m/s²], angular velocity [rad/s], both in the IMU frame; orientation
        of the IMU frame in the world as a quaternion (w, x, y, z)).  The specific force is
        MuJoCo's accelerometer: the site's acceleration minus gravity (+|g| up at rest).
        """
        assert self.imu_site >= 0, 'the twin has no IMU (imu_frame)'
        accel, gyro, quat = (self.data.sensordata[s].copy() for s in self._imu_slices)
        return accel, gyro, quat

    def imu_placement(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return (R_BI, p_BI): the IMU site in the base frame, from MuJoCo's kinematics."""
        assert self.imu_site >= 0, 'the twin has no IMU (imu_frame)'
        data = self.data
        rotation = data.xmat[self.root_id].reshape(3, 3)
        site = data.site_xmat[self.imu_site].reshape(3, 3)
        return (rotation.T @ site,
                rotation.T @ (data.site_xpos[self.imu_site] - data.xpos[self.root_id]))

    def contact_heights(self) -> np.ndarray:
        """Return the (m,) heights of the contact spheres' lowest points above z = 0 [m]."""
        return self.data.geom_xpos[self.contact_geoms, 2] - SPHERE_RADIUS

    def _raw_row(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple:
        """
        Copy what one recorded row needs from MuJoCo's data, without converting it.

        ``qpos``, ``qvel``: the state the accelerations, forces and sensors in ``data`` belong
        to (``record`` takes them before ``mj_step2`` integrates).  Contacts go into one slot
        per contact sphere: (normal, tangent, tangent) force in the contact frame, the sign
        of that force on the robot, the frame's rows in the world, and the point.
        """
        data = self.data
        m = len(self.contact_names)
        local = np.zeros((m, 3))
        sign = np.zeros(m)
        frames = np.zeros((m, 9))
        points = np.zeros((m, 3))
        count = data.ncon
        if count:
            contact = data.contact
            address = contact.efc_address[:count]
            keep = (contact.exclude[:count] == 0) & (address >= 0)
            geom1, geom2 = contact.geom1[:count], contact.geom2[:count]
            on2 = self._geom_to_contact[geom2] >= 0
            slot = np.where(on2, self._geom_to_contact[geom2], self._geom_to_contact[geom1])
            if not keep.all():
                slot, on2, address = slot[keep], on2[keep], address[keep]
                frame, pos = contact.frame[:count][keep], contact.pos[:count][keep]
            else:
                frame, pos = contact.frame[:count], contact.pos[:count]
            if len(np.unique(slot)) != len(slot) or (slot < 0).any():
                raise AssertionError('one contact per contact sphere expected, and no other')
            force = data.efc_force[address[:, None] + self._force_columns]
            local[slot] = force
            sign[slot] = np.where(on2, 1.0, -1.0)
            frames[slot] = frame
            points[slot] = pos
        return (qpos, qvel, data.qacc[self._record_dofs].copy(),
                data.xmat[self.root_id].copy(), data.xpos[self.root_id].copy(),
                local, sign, frames, points, data.sensordata.copy(),
                data.geom_xpos[self.contact_geoms, 2].copy())

    def _convert(self, times: np.ndarray, raw: list) -> 'Recording':
        """Turn the raw rows of ``record`` into a ``Recording`` (vectorised ``sample``)."""
        (qpos, qvel, qacc, xmat, xpos, local, sign, frames, points, sensors,
         heights) = (np.array(column) for column in zip(*raw))
        count, joints = len(times), len(self.robot.joint_names)
        rotation = xmat.reshape(count, 3, 3)
        free = self.free_dof
        to_base = np.einsum('nji,nj->ni', rotation, qvel[:, free:free + 3])    # Rᵀ v_w
        omega = qvel[:, free + 3:free + 6]
        twist = np.concatenate([to_base, omega], axis=1)
        linear = (np.einsum('nji,nj->ni', rotation, qacc[:, :3]) - np.cross(omega, to_base))
        accel = np.concatenate([linear, qacc[:, 3:6]], axis=1)
        gravity = np.einsum('nji,j->ni', rotation, self.gravity_world)
        normal = local[:, :, 0]
        world = sign[:, :, None] * np.einsum('nki,nkij->nkj', local,
                                             frames.reshape(count, -1, 3, 3))
        force = np.einsum('nji,nkj->nki', rotation, world)
        point = np.einsum('nji,nkj->nki', rotation, points - xpos[:, None, :])
        touching = (frames != 0.0).any(axis=2)[:, :, None]
        point = np.where(touching, point, 0.0)
        wrench = np.concatenate([force.sum(axis=1), np.cross(point, force).sum(axis=1)], axis=1)
        if self.imu_site >= 0:
            accel_imu, gyro, quat = (sensors[:, s] for s in self._imu_slices)
        else:
            accel_imu = gyro = np.full((count, 3), np.nan)
            quat = np.full((count, 4), np.nan)
        return Recording(np.asarray(times, dtype=float), qpos[:, self.qpos_index],
                         qvel[:, self.dof_index], qacc[:, 6:6 + joints], twist, accel,
                         gravity, normal, wrench, rotation, xpos, imu_accel=accel_imu,
                         imu_gyro=gyro, imu_quat=quat, heights=heights - SPHERE_RADIUS,
                         timestep=float(self.model.opt.timestep))

    def sample_recorded(self) -> 'Recording':
        """
        Return the current state as a one-row ``Recording`` (``mj_forward`` must have run).

        The conversion ``record`` uses; a test checks it against ``sample``.
        """
        data = self.data
        self._prepare_record()
        return self._convert(np.array([data.time]),
                             [self._raw_row(data.qpos.copy(), data.qvel.copy())])

    def _prepare_record(self) -> None:
        self._force_columns = np.arange(3)
        self._record_dofs = np.concatenate([np.arange(self.free_dof, self.free_dof + 6),
                                            self.dof_index]).astype(int)
        dofs = self.servo_dof
        self._servo_block = np.ix_(dofs, dofs)

    def _servo(self, q_ref, dq_ref, ddq_ref) -> None:
        """Apply ``_control``'s computed torques, with the index arrays made once."""
        data = self.data
        _full_inertia(self.model, data, self._inertia)
        dofs = self.servo_dof
        command = (ddq_ref + self.omega ** 2 * (q_ref - data.qpos[self.servo_qpos])
                   + 2.0 * self.omega * (dq_ref - data.qvel[dofs]))
        data.ctrl[self.actuator_ids] = (self._inertia[self._servo_block] @ command
                                        + data.qfrc_bias[dofs])

    def record(self, trajectory: Trajectory, duration: float, settle: float = 0.3,
               ground: Optional[Trajectory] = None,
               stop: Optional[Callable[[np.ndarray], bool]] = None) -> 'Recording':
        """
        Settle, then servo the joints on ``trajectory`` and record every time step.

        As ``run`` with ``every=1``, with these differences: the references are asked at
        exact step times t_k = k · timestep (k counted from the end of settling, the
        ``Recording``'s ``time``); each step is ``mj_step1`` (positions, velocities, mass
        matrix), the servo on that fresh state, then ``mj_step2`` (forces, accelerations,
        sensors, integration), and the row is that state with those accelerations, forces
        and sensor readings (one forward pass per step instead of two); rows also carry the
        IMU (with ``imu_frame``) and the contact heights; ``stop(heights)``, given the
        contact heights [m] of each row once recorded, ends the run when it returns True.
        """
        model, data = self.model, self.data
        self._prepare_record()
        dt = float(model.opt.timestep)
        q_hold = trajectory(0.0)[0]
        hold = np.concatenate([q_hold, np.zeros(len(self.ground_joints))])
        rest = np.zeros_like(hold)
        for _ in range(int(round(settle / dt))):
            self._control(hold, rest, rest)
            mujoco.mj_step(model, data)
        start = float(data.time)
        raw, times = [], []
        for step in range(int(round(duration / dt))):
            t = step * dt
            references = trajectory(t)
            if self.ground_joints:
                plate = ground(t) if ground is not None else (rest[:3],) * 3
                references = [np.concatenate(pair) for pair in zip(references, plate)]
            mujoco.mj_step1(model, data)
            qpos, qvel = data.qpos.copy(), data.qvel.copy()
            self._servo(*references)
            mujoco.mj_step2(model, data)
            raw.append(self._raw_row(qpos, qvel))
            times.append(t)
            if stop is not None and stop(raw[-1][-1] - SPHERE_RADIUS):
                break
        recording = self._convert(np.array(times), raw)
        return dataclasses.replace(recording, start=start)


@dataclass(frozen=True)
class Recording(Samples):
    """
    A ``MujocoTwin.record`` run: ``Samples`` at every time step, plus the IMU and heights.

    ``time`` is k · timestep from the end of settling (exact step times).

    Attributes
    ----------
    imu_accel, imu_gyro
        (N, 3) MuJoCo's accelerometer (specific force [m/s²]) and gyro [rad/s], IMU frame
        (NaN without an IMU).
    imu_quat
        (N, 4) the IMU frame's orientation in the world, (w, x, y, z).
    heights
        (N, m) contact spheres' lowest points above the ground plane z = 0 [m].
    timestep
        MuJoCo's time step [s].
    start
        MuJoCo's time at the first row (the end of settling) [s].

    """

    imu_accel: np.ndarray = None
    imu_gyro: np.ndarray = None
    imu_quat: np.ndarray = None
    heights: np.ndarray = None
    timestep: float = 5e-4
    start: float = 0.0
