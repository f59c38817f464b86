"""
Robot configuration (YAML) and the Pinocchio model built from it.

One YAML file per robot names the URDF, the base frame, the arm groups, the ground contacts,
payloads, locked joints, the TOM normalisation and alarm thresholds; see ``config/robots/``
and the README for the schema.  ``load_robot_config`` validates the file and
``RobotModel.from_config`` turns it into a Pinocchio model:

* the URDF root link gets a free-flyer joint (the platform, module 0 of the paper);
* every movable joint that is not monitored is locked at its configured value
  (``pinocchio.buildReducedModel`` merges the locked links into their parents);
* the model is re-rooted so that the free-flyer frame *is* the configured base frame, so the
  platform twist, accelerations, gravity, contact points and wrenches are all in that frame;
* each end effector's payload is added as a point mass to the link that carries it.

Conventions: REP-103 (x forward, y left, z up), SI units, angles in [rad].
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np
import pinocchio as pin
from tosm_monitor.core.polygon import SupportPolygon
from tosm_monitor.resources import resolve_path
import yaml

__all__ = ['ArmGroup', 'ConfigError', 'LockedJoint', 'Payload', 'RobotConfig', 'RobotModel',
           'load_robot_config', 'STANDARD_GRAVITY']

STANDARD_GRAVITY = 9.80665   # [m/s²]
UNBOUNDED_POSITION = 1e6
"""[rad or m] Bound of a joint without URDF limits (continuous): beyond, a float64 angle keeps
less than 1e-10 rad of its fraction of a turn, and a value is a fault, not a position."""
LOCKED_REFERENCE_ACCELERATION = 3.0
"""Horizontal platform acceleration [m/s²] (hard braking, as ``tosm_check``'s braking case)
at which a locked joint's motion along gravity is judged (``LockedJoint.sensitivity``)."""


class ConfigError(ValueError):
    """A robot configuration that cannot be used; the message names the field and value."""

    def __init__(self, source: str, field_name: str, value: Any, reason: str):
        super().__init__(f'{source}: {field_name} = {value!r}: {reason}')
        self.field_name = field_name
        self.value = value
        self.reason = reason


@dataclass(frozen=True)
class Payload:
    """
    A load carried by an end effector.

    Attributes
    ----------
    mass
        [kg], >= 0.
    com
        (3,) centre of mass of the load in the end-effector frame [m].

    """

    mass: float = 0.0
    com: Tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LockedJoint:
    """
    A movable URDF joint that the model holds fixed.

    Attributes
    ----------
    name
        Joint name.
    value
        Lock value [rad or m] (``locked_joints`` of the config, else 0).
    angular
        Revolute or continuous: deviations are angles, wrapped to [-π, π).
    sensitivity
        Bound on how fast a tip-over moment changes with the joint near its lock value
        [N·m per rad or m] (static moment of the links it carries, displacement of the
        contacts it carries); 0 when moving it cannot change any margin (a wheel turning on
        its axle).

    """

    name: str
    value: float
    angular: bool
    sensitivity: float


@dataclass(frozen=True)
class ArmGroup:
    """
    One arm (or other module) mounted on the platform.

    Attributes
    ----------
    name
        Group name, e.g. ``left``.
    mount_joint
        Joint 1 of the arm: the wrench transmitted through it is the arm's action on its
        parent body.
    end_effector
        Frame carrying the payload, or None.
    joints
        Monitored joints of the group, joint 1 first.
    payload
        Default payload at the end effector.

    """

    name: str
    mount_joint: str
    end_effector: Optional[str]
    joints: Tuple[str, ...]
    payload: Payload = Payload()


@dataclass(frozen=True)
class RobotConfig:
    """A validated robot configuration (see ``load_robot_config``)."""

    name: str
    source: str
    urdf_path: Path
    base_frame: str
    arms: Tuple[ArmGroup, ...]
    extra_joints: Tuple[str, ...]
    locked_joints: Mapping[str, float]
    contact_points: Optional[np.ndarray]
    contact_links: Tuple[Tuple[str, float], ...]
    tom_norm: Union[float, str]
    reference_postures: Mapping[str, Mapping[str, float]]
    warn_threshold: float
    critical_threshold: float
    gravity: np.ndarray
    platform_inertia: bool = True
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False)

    @property
    def monitored_joints(self) -> Tuple[str, ...]:
        """Return all monitored joints: arm joints in group order, then the extra joints."""
        names: List[str] = []
        for arm in self.arms:
            names.extend(arm.joints)
        names.extend(self.extra_joints)
        return tuple(names)


def _vector(source: str, name: str, value: Any, size: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(source, name, value, f'expected a list of {size} numbers') from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ConfigError(source, name, value, f'expected a list of {size} finite numbers')
    return array


def _number(source: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(source, name, value, 'expected a finite number')
    return float(value)


def _string(source: str, name: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(source, name, value, 'expected a non-empty string')
    return value


def _mapping(source: str, name: str, value: Any) -> Mapping[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(source, name, value, 'expected a mapping')
    return value


def _payload(source: str, name: str, value: Any) -> Payload:
    value = _mapping(source, name, value)
    mass = _number(source, f'{name}.mass', value.get('mass', 0.0))
    if mass < 0.0:
        raise ConfigError(source, f'{name}.mass', mass, 'mass must be >= 0 [kg]')
    com = _vector(source, f'{name}.com', value.get('com', [0.0, 0.0, 0.0]), 3)
    return Payload(mass, tuple(float(c) for c in com))


_TOM_NORM_HELP = (
    'missing: the margins are TOM_i / TOM_norm, so give either a number [N·m] '
    '(tom_norm: 400.0) or a reference posture whose smallest TOM at rest, without payload, '
    'becomes TOM_norm (tom_norm: {reference_posture: home} with reference_postures: {home: '
    '{joint: value, …}}); choose the posture you call nominal (arms tucked, as the robot '
    'drives): φ = 1 there, and φ < 1 means less margin than that')


def parse_robot_config(data: Any, source: str = '<config>',
                       base_dir: Optional[Path] = None) -> RobotConfig:
    """
    Validate a robot configuration given as a parsed YAML mapping.

    Parameters
    ----------
    data
        The mapping (the ``robot:`` key of the file, or the whole file).
    source
        Name used in error messages (the file path).
    base_dir
        Folder that relative URDF paths are resolved against.

    Raises
    ------
    ConfigError
        The first invalid field, named with its value.

    """
    if isinstance(data, Mapping) and 'robot' in data:
        extra = sorted(str(key) for key in data if key != 'robot')
        if extra:
            raise ConfigError(source, extra[0], data[extra[0]],
                              'unknown top-level field; everything goes under robot:')
        data = data['robot']
    data = _mapping(source, 'robot', data)
    known = {'name', 'urdf', 'base_frame', 'arms', 'extra_joints', 'locked_joints', 'contacts',
             'tom_norm', 'reference_postures', 'thresholds', 'gravity', 'platform_inertia'}
    for key in data:
        if key not in known:
            raise ConfigError(source, str(key), data[key],
                              f'unknown field; known: {sorted(known)}')
    name = _string(source, 'name', data.get('name'))
    urdf_field = _string(source, 'urdf', data.get('urdf'))
    try:
        urdf_path = resolve_path(urdf_field, base_dir)
    except FileNotFoundError as error:
        raise ConfigError(source, 'urdf', urdf_field, str(error)) from None
    base_frame = _string(source, 'base_frame', data.get('base_frame'))

    arms_field = data.get('arms')
    if not isinstance(arms_field, list) or not arms_field:
        raise ConfigError(source, 'arms', arms_field, 'expected a non-empty list of arm groups')
    arms = []
    for k, arm in enumerate(arms_field):
        prefix = f'arms[{k}]'
        arm = _mapping(source, prefix, arm)
        joints = arm.get('joints')
        if not isinstance(joints, list) or not joints:
            raise ConfigError(source, f'{prefix}.joints', joints, 'expected a list of joints')
        joints = tuple(_string(source, f'{prefix}.joints', j) for j in joints)
        mount = _string(source, f'{prefix}.mount_joint', arm.get('mount_joint', joints[0]))
        if mount != joints[0]:
            raise ConfigError(source, f'{prefix}.mount_joint', mount,
                              f'must be joint 1, the first of joints ({joints[0]!r})')
        end_effector = arm.get('end_effector')
        if end_effector is not None:
            end_effector = _string(source, f'{prefix}.end_effector', end_effector)
        arms.append(ArmGroup(_string(source, f'{prefix}.name', arm.get('name')), mount,
                             end_effector, joints,
                             _payload(source, f'{prefix}.payload', arm.get('payload'))))
    group_names = [arm.name for arm in arms]
    if len(set(group_names)) != len(group_names):
        raise ConfigError(source, 'arms', group_names, 'arm names must be unique')
    extra = data.get('extra_joints') or []
    if not isinstance(extra, list):
        raise ConfigError(source, 'extra_joints', extra, 'expected a list of joint names')
    extra = tuple(_string(source, 'extra_joints', j) for j in extra)
    monitored = [j for arm in arms for j in arm.joints] + list(extra)
    duplicates = sorted({j for j in monitored if monitored.count(j) > 1})
    if duplicates:
        raise ConfigError(source, 'arms/extra_joints', duplicates, 'joint listed twice')
    locked = {str(k): _number(source, f'locked_joints.{k}', v)
              for k, v in _mapping(source, 'locked_joints', data.get('locked_joints')).items()}
    for joint in locked:
        if joint in monitored:
            raise ConfigError(source, f'locked_joints.{joint}', locked[joint],
                              'a monitored joint cannot be locked')

    contacts = _mapping(source, 'contacts', data.get('contacts'))
    points = None
    links: Tuple[Tuple[str, float], ...] = ()
    if ('points' in contacts) == ('links' in contacts):
        raise ConfigError(source, 'contacts', dict(contacts),
                          'give exactly one of contacts.points or contacts.links')
    if 'points' in contacts:
        raw_points = contacts['points']
        if not isinstance(raw_points, list):
            raise ConfigError(source, 'contacts.points', raw_points,
                              'expected a list of [x, y, z]')
        points = np.array([_vector(source, f'contacts.points[{k}]', p, 3)
                           for k, p in enumerate(raw_points)]).reshape(-1, 3)
        try:
            SupportPolygon.from_points(points)
        except ValueError as error:
            raise ConfigError(source, 'contacts.points', raw_points, str(error)) from None
    else:
        raw_links = contacts['links']
        if not isinstance(raw_links, list) or len(raw_links) < 3:
            raise ConfigError(source, 'contacts.links', raw_links,
                              'expected at least three {link, radius} entries')
        parsed = []
        for k, entry in enumerate(raw_links):
            entry = _mapping(source, f'contacts.links[{k}]', entry)
            radius = _number(source, f'contacts.links[{k}].radius', entry.get('radius', 0.0))
            if radius < 0.0:
                raise ConfigError(source, f'contacts.links[{k}].radius', radius,
                                  'must be >= 0 [m]')
            parsed.append((_string(source, f'contacts.links[{k}].link', entry.get('link')),
                           radius))
        links = tuple(parsed)

    postures = {}
    for posture, values in _mapping(source, 'reference_postures',
                                    data.get('reference_postures')).items():
        values = _mapping(source, f'reference_postures.{posture}', values)
        postures[str(posture)] = {str(j): _number(source, f'reference_postures.{posture}.{j}', v)
                                  for j, v in values.items()}
        for joint in postures[str(posture)]:
            if joint not in monitored:
                raise ConfigError(source, f'reference_postures.{posture}.{joint}',
                                  values[joint], 'not a monitored joint')

    if 'tom_norm' not in data and not postures:
        raise ConfigError(source, 'tom_norm', None, _TOM_NORM_HELP)
    norm_field = data.get('tom_norm', {'reference_posture': next(iter(postures), None)})
    if isinstance(norm_field, Mapping):
        posture = norm_field.get('reference_posture')
        if posture not in postures:
            known = (f'one of reference_postures {sorted(postures)}' if postures
                     else 'a posture under reference_postures (there is none)')
            raise ConfigError(source, 'tom_norm.reference_posture', posture,
                              f'must name {known}; or give tom_norm as a number [N·m]')
        tom_norm: Union[float, str] = str(posture)
    else:
        tom_norm = _number(source, 'tom_norm', norm_field)
        if tom_norm <= 0.0:
            raise ConfigError(source, 'tom_norm', tom_norm, 'must be > 0 [N·m]')

    thresholds = _mapping(source, 'thresholds', data.get('thresholds'))
    warn = _number(source, 'thresholds.warn', thresholds.get('warn', 0.3))
    critical = _number(source, 'thresholds.critical', thresholds.get('critical', 0.1))
    if not warn > critical:
        raise ConfigError(source, 'thresholds.warn', warn,
                          f'must be above thresholds.critical ({critical})')
    gravity = _vector(source, 'gravity', data.get('gravity', [0.0, 0.0, -STANDARD_GRAVITY]), 3)
    if np.linalg.norm(gravity) < 1.0:
        raise ConfigError(source, 'gravity', gravity.tolist(), 'magnitude below 1 m/s²')
    platform_inertia = data.get('platform_inertia', True)
    if not isinstance(platform_inertia, bool):
        raise ConfigError(source, 'platform_inertia', platform_inertia, 'expected true or false')
    return RobotConfig(name, source, urdf_path, base_frame, tuple(arms), extra, locked, points,
                       links, tom_norm, postures, warn, critical, gravity, platform_inertia,
                       dict(data))


def load_robot_config(path: Union[str, Path]) -> RobotConfig:
    """
    Load and validate a robot configuration file.

    Parameters
    ----------
    path
        A YAML file, or ``package://tosm_monitor/config/robots/<robot>.yaml``.

    Raises
    ------
    ConfigError
        Missing or unparsable file, or the first invalid field.

    """
    text_path = str(path)
    try:
        file_path = resolve_path(text_path)
    except FileNotFoundError as error:
        raise ConfigError('robot config', 'file', text_path, str(error)) from None
    try:
        with open(file_path) as stream:
            data = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError) as error:
        raise ConfigError(str(file_path), 'file', text_path, f'cannot parse: {error}') from None
    return parse_robot_config(data, str(file_path), file_path.parent)


def _joint_field(config: RobotConfig, joint: str) -> str:
    """Name the config field that lists a monitored joint, for error messages."""
    for k, arm in enumerate(config.arms):
        if joint in arm.joints:
            return f'arms[{k}].joints'
    return 'extra_joints'


def _set_joint_value(model: pin.Model, q: np.ndarray, joint_id: int, value: float) -> None:
    joint = model.joints[joint_id]
    if joint.nq == 1:
        q[joint.idx_q] = value
    elif joint.nq == 2 and joint.nv == 1:   # continuous joint: (cos, sin)
        q[joint.idx_q:joint.idx_q + 2] = (math.cos(value), math.sin(value))
    else:
        raise ValueError(f'joint {model.names[joint_id]!r} has nq={joint.nq}, nv={joint.nv}')


class RobotModel:
    """
    The Pinocchio model of a configured robot, with its support polygon and payloads.

    Attributes
    ----------
    config
        The configuration it was built from.
    model
        Pinocchio model: joint 1 is the platform's free-flyer, whose frame is the base frame;
        the other joints are the monitored joints.
    joint_names
        Monitored joint names in state-vector order (``config.monitored_joints``).
    polygon
        Support polygon in the base frame.
    prismatic
        (n,) True for each monitored joint that is prismatic (its unit is m, not rad).
    mount_joint_ids
        Pinocchio joint id of each arm group's mount joint (joint 1).
    platform_children
        Ids of the joints whose parent is the platform: the modules whose reaction wrenches,
        with the platform's own gravity (and inertia), make up the platform's load.
    urdf_joint_names
        Every movable joint of the URDF, monitored or locked.
    locked_joints
        Every movable joint the model holds fixed, with its value and whether recorded
        motion of it is reported (``LockedJoint``).

    """

    def __init__(self, config: RobotConfig, model: pin.Model, polygon: SupportPolygon,
                 urdf_joint_names: Tuple[str, ...] = (),
                 locked_joints: Tuple[LockedJoint, ...] = ()):
        self.config = config
        self.urdf_joint_names = tuple(urdf_joint_names) or tuple(model.names[2:])
        self.locked_joints = tuple(locked_joints)
        self.model = model
        self.polygon = polygon
        self.joint_names: Tuple[str, ...] = config.monitored_joints
        ids = [model.getJointId(name) for name in self.joint_names]
        self._q_index = np.array([model.joints[j].idx_q for j in ids], dtype=int)
        self._v_index = np.array([model.joints[j].idx_v for j in ids], dtype=int)
        self._continuous = np.array([model.joints[j].nq == 2 for j in ids], dtype=bool)
        self.prismatic = np.array([model.joints[j].shortname().startswith(
            ('JointModelP', 'JointModelPrismatic')) for j in ids], dtype=bool)
        lower = model.lowerPositionLimit[self._q_index].astype(float)
        upper = model.upperPositionLimit[self._q_index].astype(float)
        # a continuous joint has no limit; a URDF without one (lower >= upper) states none
        unbounded = self._continuous | ~(lower < upper)
        self.position_limits = (np.where(unbounded, -UNBOUNDED_POSITION, lower),
                                np.where(unbounded, UNBOUNDED_POSITION, upper))
        """(lower, upper) of each monitored joint from the URDF [rad or m]."""
        self.q_neutral = pin.neutral(model)
        self.mount_joint_ids = {arm.name: model.getJointId(arm.mount_joint)
                                for arm in config.arms}
        self.platform_children = tuple(j for j in range(2, model.njoints)
                                       if model.parents[j] == 1)
        self._base_inertias = [pin.Inertia(inertia) for inertia in model.inertias]
        self._payloads: Dict[str, Payload] = {}
        self._payload_frames: Dict[str, int] = {}
        for arm in config.arms:
            if arm.end_effector is not None:
                self._payload_frames[arm.name] = model.getFrameId(arm.end_effector)
                self.set_payload(arm.name, arm.payload)

    @property
    def n_joints(self) -> int:
        """Return the number of monitored joints."""
        return len(self.joint_names)

    @property
    def payloads(self) -> Dict[str, Payload]:
        """Return the current payload of each arm group that has an end effector."""
        return dict(self._payloads)

    @property
    def total_mass(self) -> float:
        """Return the mass of the whole robot including payloads [kg]."""
        return float(sum(inertia.mass for inertia in self.model.inertias))

    def set_payload(self, arm: str, payload: Payload) -> None:
        """
        Set the payload of an arm's end effector.

        Raises
        ------
        KeyError
            Unknown arm, or an arm without end effector.
        ValueError
            Negative or non-finite mass, non-finite centre of mass.

        """
        if arm not in self._payload_frames:
            raise KeyError(f'arm {arm!r} has no end effector; arms with one: '
                           f'{sorted(self._payload_frames)}')
        if not (math.isfinite(payload.mass) and payload.mass >= 0.0) or not all(
                math.isfinite(c) for c in payload.com):
            raise ValueError(f'invalid payload for {arm!r}: {payload}')
        self._payloads[arm] = payload
        frame = self.model.frames[self._payload_frames[arm]]
        joint = frame.parentJoint
        inertia = pin.Inertia(self._base_inertias[joint])
        for name, load in self._payloads.items():
            load_frame = self.model.frames[self._payload_frames[name]]
            if load_frame.parentJoint == joint and load.mass > 0.0:
                point = pin.Inertia(load.mass, np.asarray(load.com, dtype=float),
                                    np.zeros((3, 3)))
                inertia = inertia + load_frame.placement.act(point)
        self.model.inertias[joint] = inertia

    def configuration(self, q: np.ndarray) -> np.ndarray:
        """
        Full Pinocchio configuration for monitored joint positions ``q`` [rad or m].

        The free-flyer is at the identity: the world frame coincides with the base frame at
        the instant evaluated.
        """
        q_full = self.q_neutral.copy()
        if self._continuous.any():
            q = np.asarray(q, dtype=float)
            plain = ~self._continuous
            q_full[self._q_index[plain]] = q[plain]
            q_full[self._q_index[self._continuous]] = np.cos(q[self._continuous])
            q_full[self._q_index[self._continuous] + 1] = np.sin(q[self._continuous])
        else:
            q_full[self._q_index] = q
        return q_full

    def configurations(self, q: np.ndarray) -> np.ndarray:
        """Batch version of ``configuration``: (N, n) -> (N, model.nq)."""
        q = np.asarray(q, dtype=float)
        q_full = np.repeat(self.q_neutral[None, :], len(q), axis=0)
        plain = ~self._continuous
        q_full[:, self._q_index[plain]] = q[:, plain]
        if self._continuous.any():
            q_full[:, self._q_index[self._continuous]] = np.cos(q[:, self._continuous])
            q_full[:, self._q_index[self._continuous] + 1] = np.sin(q[:, self._continuous])
        return q_full

    @property
    def v_index(self) -> np.ndarray:
        """Return the index of each monitored joint in Pinocchio's velocity vector."""
        return self._v_index

    @property
    def q_index(self) -> np.ndarray:
        """Return the index of each monitored joint in Pinocchio's configuration vector."""
        return self._q_index

    @property
    def plain_joints(self) -> bool:
        """Return True if every monitored joint has one configuration coordinate."""
        return not self._continuous.any()

    def posture(self, name: str) -> np.ndarray:
        """Return the joint positions of the named reference posture; unlisted joints at 0."""
        values = self.config.reference_postures[name]
        return np.array([values.get(joint, 0.0) for joint in self.joint_names])

    @classmethod
    def from_config(cls, config: RobotConfig) -> 'RobotModel':
        """
        Build the model.

        Raises
        ------
        ConfigError
            Unknown joints or frames, a monitored joint that is not a 1-DoF joint, an arm
            whose joints are not a chain below its mount joint, a base frame or contact link
            that is not rigidly attached to the platform, an invalid support polygon.

        """
        source = config.source
        try:
            full = pin.buildModelFromUrdf(str(config.urdf_path), pin.JointModelFreeFlyer())
        except (RuntimeError, ValueError) as error:
            raise ConfigError(source, 'urdf', str(config.urdf_path), f'cannot parse: {error}') \
                from None
        movable = [full.names[j] for j in range(2, full.njoints)]
        for joint in config.monitored_joints:
            where = _joint_field(config, joint)
            if joint not in movable:
                raise ConfigError(source, where, joint,
                                  f'no such movable joint in {config.urdf_path.name}')
            if full.joints[full.getJointId(joint)].nv != 1:
                raise ConfigError(source, where, joint, 'monitored joints must be 1-DoF')
        for joint in config.locked_joints:
            if joint not in movable:
                raise ConfigError(source, f'locked_joints.{joint}', config.locked_joints[joint],
                                  f'no such movable joint in {config.urdf_path.name}')
        q_ref = pin.neutral(full)
        lock_ids = []
        for joint in movable:
            if joint in config.monitored_joints:
                continue
            joint_id = full.getJointId(joint)
            try:
                _set_joint_value(full, q_ref, joint_id, config.locked_joints.get(joint, 0.0))
            except ValueError as error:
                raise ConfigError(source, 'locked_joints', joint, str(error)) from None
            lock_ids.append(joint_id)
        locked = _locked_joints(_with_payloads(full, config), q_ref, lock_ids,
                                [link for link, _ in config.contact_links], config.base_frame,
                                config.gravity)
        model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full

        for k, arm in enumerate(config.arms):
            mount = model.getJointId(arm.mount_joint)
            for joint in arm.joints[1:]:
                ancestor = model.getJointId(joint)
                while ancestor not in (0, mount):
                    ancestor = model.parents[ancestor]
                if ancestor != mount:
                    raise ConfigError(source, f'arms[{k}].joints', joint,
                                      f'not below the mount joint {arm.mount_joint!r}')
            if arm.end_effector is not None:
                if not model.existFrame(arm.end_effector):
                    raise ConfigError(source, f'arms[{k}].end_effector', arm.end_effector,
                                      f'no such frame in {config.urdf_path.name}')
                carrier = model.frames[model.getFrameId(arm.end_effector)].parentJoint
                while carrier not in (0, 1, mount):
                    carrier = model.parents[carrier]
                if carrier != mount:
                    raise ConfigError(source, f'arms[{k}].end_effector', arm.end_effector,
                                      f'not carried by the arm below {arm.mount_joint!r}')

        if not model.existFrame(config.base_frame):
            raise ConfigError(source, 'base_frame', config.base_frame,
                              f'no such frame in {config.urdf_path.name}')
        base = model.frames[model.getFrameId(config.base_frame)]
        if base.parentJoint != 1:
            raise ConfigError(source, 'base_frame', config.base_frame,
                              'not rigidly attached to the platform '
                              '(moves with a monitored joint)')
        _reroot(model, base.placement)

        if config.contact_points is not None:
            points = config.contact_points
        else:
            data = model.createData()
            pin.framesForwardKinematics(model, data, pin.neutral(model))
            points = []
            for link, radius in config.contact_links:
                if not model.existFrame(link):
                    raise ConfigError(source, 'contacts.links', link,
                                      f'no such frame in {config.urdf_path.name}')
                frame_id = model.getFrameId(link)
                if model.frames[frame_id].parentJoint != 1:
                    raise ConfigError(source, 'contacts.links', link,
                                      'not rigidly attached to the platform: lock its joints')
                points.append(data.oMf[frame_id].translation - np.array([0.0, 0.0, radius]))
            points = np.array(points)
        try:
            polygon = SupportPolygon.from_points(points)
        except ValueError as error:
            raise ConfigError(source, 'contacts', np.round(points, 4).tolist(), str(error)) \
                from None
        model.gravity = pin.Motion.Zero()   # gravity enters as a base acceleration, per state
        return cls(config, model, polygon, tuple(movable), locked)

    @classmethod
    def load(cls, path: Union[str, Path]) -> 'RobotModel':
        """Load a robot configuration file and build its model."""
        return cls.from_config(load_robot_config(path))


def _with_payloads(full: pin.Model, config: RobotConfig) -> pin.Model:
    """Return a copy of the URDF model carrying the configured payloads as point masses."""
    loaded = pin.Model(full)
    for arm in config.arms:
        if arm.end_effector is None or arm.payload.mass <= 0.0 or not loaded.existFrame(
                arm.end_effector):
            continue            # (a missing frame is reported when the model is checked)
        frame = loaded.frames[loaded.getFrameId(arm.end_effector)]
        point = pin.Inertia(arm.payload.mass, np.asarray(arm.payload.com, dtype=float),
                            np.zeros((3, 3)))
        loaded.inertias[frame.parentJoint] = (loaded.inertias[frame.parentJoint]
                                              + frame.placement.act(point))
    return loaded


def _locked_joints(full: pin.Model, q_ref: np.ndarray, lock_ids: List[int],
                   contact_links: List[str], base_frame: str, gravity: np.ndarray
                   ) -> Tuple[LockedJoint, ...]:
    """
    Describe the locked joints and how much moving each could change a tip-over moment.

    Each joint is moved by a small step δ from its lock value.  Its sensitivity [N·m per rad
    or m] bounds how fast a TOM_i changes with it: the links it carries change their static
    moment by |g| |Δ(m c)_⊥| (across gravity) and, under a horizontal acceleration of
    ``LOCKED_REFERENCE_ACCELERATION``, their inertial moment by a |Δ(m c)_∥| (along gravity);
    a contact it carries shifts under the robot's weight across gravity and under the
    friction of that acceleration along it.  Statics and that one acceleration only, at the
    lock posture with the monitored joints at 0 and the configured payloads; a wheel turning
    on its axle or a massless frame has sensitivity 0.
    """
    data = full.createData()
    contacts = [full.getFrameId(link) for link in contact_links if full.existFrame(link)]
    g = float(np.linalg.norm(gravity))
    weight = g * sum(inertia.mass for inertia in full.inertias)
    pin.framesForwardKinematics(full, data, q_ref)
    rotation = (data.oMf[full.getFrameId(base_frame)].rotation if full.existFrame(base_frame)
                else np.eye(3))
    down = rotation @ (gravity / g)          # gravity direction in the URDF root frame
    across = np.eye(3) - np.outer(down, down)
    step = 1e-3

    def moment_and_contacts(q: np.ndarray, subtree: List[int]) -> Tuple[np.ndarray, np.ndarray]:
        pin.forwardKinematics(full, data, q)
        pin.updateFramePlacements(full, data)
        moment = sum((full.inertias[k].mass * data.oMi[k].act(full.inertias[k].lever)
                      for k in subtree), np.zeros(3))
        points = np.array([data.oMf[f].translation for f in contacts
                           if full.frames[f].parentJoint in subtree]).reshape(-1, 3)
        return moment, points

    result = []
    for joint_id in lock_ids:
        joint = full.joints[joint_id]
        if joint.nv != 1:
            continue                     # only 1-DoF joints can be reported by JointState
        angular = not joint.shortname().startswith(('JointModelP', 'JointModelPrismatic'))
        value = float(np.arctan2(q_ref[joint.idx_q + 1], q_ref[joint.idx_q])
                      if joint.nq == 2 else q_ref[joint.idx_q])
        subtree = list(full.subtrees[joint_id])
        moved = q_ref.copy()
        _set_joint_value(full, moved, joint_id, value + step)
        moment0, points0 = moment_and_contacts(q_ref, subtree)
        moment1, points1 = moment_and_contacts(moved, subtree)
        change = moment1 - moment0
        sensitivity = (g * float(np.linalg.norm(across @ change))
                       + LOCKED_REFERENCE_ACCELERATION * abs(float(down @ change))) / step
        if len(points0):
            shift = points1 - points0
            sensitivity += max(
                weight * float(np.linalg.norm(shift @ across, axis=1).max()),
                weight / g * LOCKED_REFERENCE_ACCELERATION * float(np.abs(shift @ down).max())
            ) / step
        result.append(LockedJoint(full.names[joint_id], value, angular,
                                  sensitivity if sensitivity > 1e-6 else 0.0))
    return tuple(result)


def _reroot(model: pin.Model, base_in_root: pin.SE3) -> None:
    """Make the free-flyer frame coincide with the base frame (placement in the root body)."""
    if base_in_root.isIdentity():
        return
    root_in_base = base_in_root.inverse()
    for j in range(2, model.njoints):
        if model.parents[j] == 1:
            model.jointPlacements[j] = root_in_base * model.jointPlacements[j]
    model.inertias[1] = root_in_base.act(model.inertias[1])
    for k in range(len(model.frames)):
        if model.frames[k].parentJoint == 1:
            model.frames[k].placement = root_in_base * model.frames[k].placement
