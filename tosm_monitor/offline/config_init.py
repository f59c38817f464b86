"""
``tosm_config init URDF``: draft a commented robot configuration (YAML) from any URDF.

The drafter reads the URDF and proposes, with a comment on every choice:

* the base frame B: ``base_footprint`` if the URDF has it (on the ground, REP-120), else
  ``base_link``, else the root link (``--base-frame`` overrides);
* the arms: kinematic chains from the platform to an end effector with at least three
  revolute joints, found in the tree of movable joints once the joints that are clearly not
  arm joints (wheels, casters, suspensions, head, sensor mounts, fingers and grippers, mimic
  joints) are set aside; joints shared by several arms (a torso) and a lift at the foot of an
  arm become ``extra_joints``; each arm's end effector is its best-named frame rigidly carried
  by the last arm link (grasping frame, TCP, end-effector, tool, gripper frame, in that order);
* the ground contacts: the wheel, caster and contact links (by name), each with its radius
  from the link's collision geometry (a cylinder or sphere);
* every other movable joint locked, at 0 clamped into its limits, with what it is;
* a reference posture ``home`` (every monitored joint at 0 clamped into its limits), TOM_norm
  from it, and the default thresholds.

The YAML is written as text so the comments survive; the text is checked to parse back to
exactly the data it was written from, and, when nothing had to be left open, to load with
``RobotModel.load`` (the check's results go into the header).  What could not be found is
written as a ``TODO`` comment (and a warning on stderr) with a placeholder that keeps the YAML
valid but that the loader refuses, so a draft with open points cannot be used by mistake.

Pure: numpy, Pinocchio and PyYAML; no ROS import.  Exit code 0 when a draft was written (with
or without TODOs), 2 on an unreadable URDF or a usage error.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import math
from pathlib import Path
import re
import sys
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
from tosm_monitor.core.robot import ConfigError, parse_robot_config, RobotModel, STANDARD_GRAVITY
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.resources import resolve_path
import yaml

__all__ = ['ArmDraft', 'ContactDraft', 'Draft', 'draft_config', 'LockedDraft', 'main',
           'MIN_ARM_REVOLUTE', 'UrdfError', 'UrdfTree']

MIN_ARM_REVOLUTE = 3
"""A chain needs at least this many revolute (or continuous) joints to be proposed as an arm."""

DEFAULT_WARN = 0.3
DEFAULT_CRITICAL = 0.1

_ONE_DOF = ('revolute', 'continuous', 'prismatic')
_MOVABLE = _ONE_DOF + ('floating', 'planar')
_ROTARY = ('revolute', 'continuous')

# Name words (lower-case letter runs of link and joint names) that classify a joint or frame.
_FINGER_WORDS = frozenset({
    'finger', 'fingers', 'fingertip', 'thumb', 'index', 'middle', 'ring', 'little', 'pinky',
    'knuckle', 'gripper', 'hand', 'palm', 'claw', 'jaw', 'phalanx', 'distal', 'proximal'})
_HEAD_WORDS = frozenset({'head', 'neck'})
_LEG_WORDS = frozenset({'leg', 'hip', 'knee', 'ankle', 'foot', 'thigh', 'shin', 'calf'})
_SENSOR_WORDS = frozenset({
    'laser', 'lidar', 'camera', 'cam', 'kinect', 'xtion', 'sensor', 'sonar', 'hokuyo',
    'antenna', 'imu', 'radar'})
_NOT_A_TOOL_WORDS = frozenset({
    'camera', 'cam', 'optical', 'led', 'accelerometer', 'imu', 'safety', 'box', 'collision',
    'mount', 'sensor', 'light'})
_CONTACT_KINDS = ('drive wheel', 'caster wheel', 'contact point')
# Locked joints are written in groups, in this order, each under its comment.
_GROUP_COMMENTS = {
    'suspension': 'suspensions [m]: at rest',
    'wheel carrier': 'joints carrying a wheel (legs, suspensions): at 0',
    'drive wheel': 'drive wheel rotations [rad]: rolling does not move the contact (any value)',
    'caster swivel': ('caster swivels [rad]: 0 = as drawn in the URDF; the caster wheel and '
                      'its contact swing with it: set the trailing direction you drive in'),
    'caster wheel': 'caster wheel rotations [rad]: rolling does not move the contact',
    'contact mount': 'joints carrying a contact point: at 0',
    'torso': 'torso joints that carry no arm [rad or m]',
    'head': 'head [rad]',
    'leg': 'legs [rad or m] (a legged robot is outside this model: give its contact points)',
    'sensor mount': 'sensor mounts [rad]',
    'finger / gripper': ('fingers and grippers [rad or m]: 0 = as drawn in the URDF (open or '
                         "closed only shifts the hand's own mass a little)"),
    'other': 'other joints, not part of an arm found [rad or m]',
}
_FOOTPRINT_NAMES = ('base_footprint',)


class UrdfError(ValueError):
    """A URDF that cannot be read; the message names the file."""


def _words(name: str) -> List[str]:
    """Return the lower-case letter runs of a name: ``arm_left_1_joint`` -> arm, left, joint."""
    return re.findall('[a-z]+', name.lower())


def _float(text: Optional[str], default: Optional[float] = None) -> Optional[float]:
    if text is None:
        return default
    try:
        return float(text)
    except ValueError:
        return default


def _triple(text: Optional[str]) -> np.ndarray:
    if not text:
        return np.zeros(3)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        return np.zeros(3)
    return np.array(values if len(values) == 3 else [0.0, 0.0, 0.0])


@dataclass(frozen=True)
class UrdfJoint:
    """
    One URDF joint.

    Attributes
    ----------
    name, kind, parent, child
        As in the URDF (``kind`` is its ``type``; ``parent`` and ``child`` are link names).
    lower, upper
        Position limits [rad or m], None when the URDF gives none (continuous joints).
    mimic
        (joint, multiplier, offset) of a ``<mimic>`` tag, or None.

    """

    name: str
    kind: str
    parent: str
    child: str
    lower: Optional[float] = None
    upper: Optional[float] = None
    mimic: Optional[Tuple[str, float, float]] = None

    @property
    def movable(self) -> bool:
        """Return True for every joint type but ``fixed``."""
        return self.kind in _MOVABLE

    @property
    def rotary(self) -> bool:
        """Return True for revolute and continuous joints."""
        return self.kind in _ROTARY

    @property
    def unit(self) -> str:
        """Return the unit of the joint position: rad or m."""
        return 'm' if self.kind == 'prismatic' else 'rad'

    def clamp(self, value: float) -> float:
        """Return ``value`` clamped into the joint's limits [rad or m]."""
        if self.kind == 'continuous' or self.lower is None or self.upper is None \
                or self.lower > self.upper:
            return float(value)
        return float(min(max(value, self.lower), self.upper))


@dataclass(frozen=True)
class Primitive:
    """
    A cylinder or sphere of a link's collision or visual geometry.

    Attributes
    ----------
    source
        ``collision`` or ``visual``.
    shape
        ``cylinder`` or ``sphere``.
    radius
        [m].
    xyz, rpy
        The geometry's origin in the link frame [m, rad].

    """

    source: str
    shape: str
    radius: float
    xyz: Tuple[float, float, float]
    rpy: Tuple[float, float, float]


class UrdfTree:
    """
    The link/joint tree of a URDF, read with ``xml.etree``.

    Hand-written parsing (instead of Pinocchio's model) because the drafter needs what a
    ``pinocchio.Model`` does not keep: the links' collision and visual geometry, the joint
    types (continuous vs revolute), limits as written, ``<mimic>`` tags and the fixed joints
    as a tree; and instead of ``pinocchio.buildGeomFromUrdf`` because that loads every mesh
    (it needs the mesh packages and fails when one is missing) although only the radii of
    cylinders and spheres are wanted.  The URDF tree format is small and fixed, so reading it
    directly is the simpler and more robust path; Pinocchio still parses the same file for the
    kinematics and the final check.

    Raises
    ------
    UrdfError
        An unreadable file, invalid XML, no ``<robot>`` element, or a tree that is not one
        tree (a link with two parents, none or several root links, unknown links).

    """

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            root = ET.parse(self.path).getroot()
        except (OSError, ET.ParseError) as error:
            raise UrdfError(f'cannot read URDF {self.path}: {error}') from None
        if root.tag != 'robot':
            hint = ' (a xacro file? run xacro first)' if 'xacro' in root.tag else ''
            raise UrdfError(f'cannot read URDF {self.path}: root element is <{root.tag}>, '
                            f'not <robot>{hint}')
        self.name = root.get('name') or self.path.stem
        self.links: Dict[str, List[Primitive]] = {}
        self.link_has_collision: Dict[str, bool] = {}
        for link in root.findall('link'):
            name = link.get('name')
            if not name:
                raise UrdfError(f'cannot read URDF {self.path}: a <link> without a name')
            self.links[name] = self._primitives(link)
            self.link_has_collision[name] = link.find('collision') is not None
        self.joints: Dict[str, UrdfJoint] = {}
        for joint in root.findall('joint'):
            self.joints[joint.get('name', '')] = self._joint(joint)
        self.parent_joint: Dict[str, UrdfJoint] = {}
        self.child_joints: Dict[str, List[UrdfJoint]] = {name: [] for name in self.links}
        for joint in self.joints.values():
            for link in (joint.parent, joint.child):
                if link not in self.links:
                    raise UrdfError(f'cannot read URDF {self.path}: joint {joint.name!r} '
                                    f'names an unknown link {link!r}')
            if joint.child in self.parent_joint:
                raise UrdfError(f'cannot read URDF {self.path}: link {joint.child!r} has two '
                                'parent joints')
            self.parent_joint[joint.child] = joint
            self.child_joints[joint.parent].append(joint)
        roots = [name for name in self.links if name not in self.parent_joint]
        if len(roots) != 1:
            raise UrdfError(f'cannot read URDF {self.path}: expected one root link, '
                            f'found {roots or "none"}')
        self.root = roots[0]
        self.depth: Dict[str, int] = {}
        order: List[UrdfJoint] = []
        stack = [(self.root, 0)]
        while stack:
            link, depth = stack.pop()
            self.depth[link] = depth
            for joint in reversed(self.child_joints[link]):
                stack.append((joint.child, depth + 1))
            if link in self.parent_joint:
                order.append(self.parent_joint[link])
        if len(self.depth) != len(self.links):
            raise UrdfError(f'cannot read URDF {self.path}: not a tree (a cycle of joints)')
        self.joint_order: Tuple[UrdfJoint, ...] = tuple(order)   # depth first, as written

    def _joint(self, element: ET.Element) -> UrdfJoint:
        name = element.get('name')
        parent = element.find('parent')
        child = element.find('child')
        if not name or parent is None or child is None:
            raise UrdfError(f'cannot read URDF {self.path}: a <joint> without name, parent or '
                            'child')
        kind = element.get('type', '')
        if kind not in _MOVABLE + ('fixed',):
            raise UrdfError(f'cannot read URDF {self.path}: joint {name!r} has unknown type '
                            f'{kind!r}')
        lower = upper = None
        limit = element.find('limit')
        if kind in ('revolute', 'prismatic'):   # URDF: lower and upper default to 0
            lower = _float(limit.get('lower') if limit is not None else None, 0.0)
            upper = _float(limit.get('upper') if limit is not None else None, 0.0)
        mimic = None
        mimic_tag = element.find('mimic')
        if mimic_tag is not None and mimic_tag.get('joint'):
            mimic = (mimic_tag.get('joint'), _float(mimic_tag.get('multiplier'), 1.0),
                     _float(mimic_tag.get('offset'), 0.0))
        return UrdfJoint(name, kind, parent.get('link', ''), child.get('link', ''), lower,
                         upper, mimic)

    @staticmethod
    def _primitives(link: ET.Element) -> List[Primitive]:
        found = []
        for source in ('collision', 'visual'):
            for element in link.findall(source):
                geometry = element.find('geometry')
                if geometry is None:
                    continue
                origin = element.find('origin')
                xyz = _triple(origin.get('xyz') if origin is not None else None)
                rpy = _triple(origin.get('rpy') if origin is not None else None)
                for shape in geometry:
                    radius = _float(shape.get('radius'))
                    if shape.tag in ('cylinder', 'sphere') and radius is not None \
                            and math.isfinite(radius) and radius > 0.0:
                        found.append(Primitive(source, shape.tag, radius, tuple(xyz),
                                               tuple(rpy)))
        return found

    def ancestors(self, link: str) -> List[UrdfJoint]:
        """Return the joints from ``link`` up to the root, nearest first."""
        chain = []
        while link in self.parent_joint:
            joint = self.parent_joint[link]
            chain.append(joint)
            link = joint.parent
        return chain

    def descendants(self, link: str, fixed_only: bool = False) -> List[str]:
        """Return the links below ``link`` (depth first), optionally through fixed joints only."""
        found = []
        stack = [link]
        while stack:
            current = stack.pop()
            for joint in reversed(self.child_joints[current]):
                if fixed_only and joint.kind != 'fixed':
                    continue
                found.append(joint.child)
                stack.append(joint.child)
        return found


@dataclass
class ContactDraft:
    """
    A proposed ground contact: a ``contacts.links`` entry.

    Attributes
    ----------
    link
        The link whose origin minus ``radius`` along base z is the contact.
    kind
        ``drive wheel``, ``caster wheel`` or ``contact point``.
    radius
        [m], or None when it could not be found (a TODO).
    source
        Where the radius comes from, for the comment.
    centre
        (3,) link origin in the base frame at the locked posture [m].
    todo
        What the user must check or supply, or None.
    remarks
        Further remarks for the comment.
    hint
        A suggestion for a missing radius, or ''.

    """

    link: str
    kind: str
    radius: Optional[float]
    source: str
    centre: np.ndarray
    todo: Optional[str] = None
    remarks: List[str] = field(default_factory=list)
    hint: str = ''

    @property
    def point(self) -> Optional[np.ndarray]:
        """Return the contact point in the base frame [m], or None without a radius."""
        if self.radius is None:
            return None
        return self.centre - np.array([0.0, 0.0, self.radius])


@dataclass
class ArmDraft:
    """
    A proposed arm group.

    Attributes
    ----------
    name
        Group name (``left``, ``right``, ``arm``, ...).
    joints
        Monitored joints, joint 1 (the mount joint) first.
    end_effector
        Payload frame.
    end_effector_reason
        Why that frame, for the comment.
    mounted_on
        The link carrying joint 1.

    """

    name: str
    joints: Tuple[str, ...]
    end_effector: str
    end_effector_reason: str
    mounted_on: str


@dataclass
class LockedDraft:
    """
    A locked joint.

    Attributes
    ----------
    joint
        Joint name.
    value
        Locked position [rad or m].
    unit
        ``rad`` or ``m``.
    category
        Short class name (``drive wheel``, ``caster swivel``, ``finger / gripper``, ...).
    what
        The comment: what the joint is and why this value.

    """

    joint: str
    value: float
    unit: str
    category: str
    what: str


@dataclass
class Draft:
    """
    Everything the drafter found for one URDF, and the commented YAML made from it.

    ``data()`` is the configuration as a mapping; ``text()`` the commented YAML, which parses
    back to exactly ``data()``.  ``todos`` lists what the user must still supply (empty when
    the draft loads as it is); ``check`` the result of loading the draft, when it was tried.
    """

    name: str
    urdf_field: str
    urdf_path: Path
    base_frame: str
    base_reason: str
    arms: List[ArmDraft]
    extra_joints: List[Tuple[str, str]]
    locked: List[LockedDraft]
    contacts: List[ContactDraft]
    home: Dict[str, float]
    todos: List[str] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    check: Optional[str] = None
    tom_norm: Optional[float] = None
    mass: Optional[float] = None

    # -- data ---------------------------------------------------------------------------------

    def data(self) -> Dict[str, Any]:
        """Return the configuration as the mapping that ``text()`` encodes (``robot:`` key)."""
        robot: Dict[str, Any] = {
            'name': self.name, 'urdf': self.urdf_field, 'base_frame': self.base_frame,
            'arms': [{'name': arm.name, 'mount_joint': arm.joints[0],
                      'end_effector': arm.end_effector, 'joints': list(arm.joints),
                      'payload': {'mass': 0.0, 'com': [0.0, 0.0, 0.0]}} for arm in self.arms]}
        if self.extra_joints:
            robot['extra_joints'] = [joint for joint, _ in self.extra_joints]
        if self.locked:
            robot['locked_joints'] = {lock.joint: _clean(lock.value) for lock in self.locked}
        if self.contacts:
            robot['contacts'] = {'links': [
                {'link': c.link, 'radius': None if c.radius is None else _clean(c.radius)}
                for c in self.contacts]}
        else:
            robot['contacts'] = {'points': []}
        robot['reference_postures'] = {'home': {j: _clean(v) for j, v in self.home.items()}}
        robot['tom_norm'] = {'reference_posture': 'home'}
        robot['thresholds'] = {'warn': DEFAULT_WARN, 'critical': DEFAULT_CRITICAL}
        robot['gravity'] = [0.0, 0.0, -STANDARD_GRAVITY]
        robot['platform_inertia'] = True
        return {'robot': robot}

    # -- text ---------------------------------------------------------------------------------

    def header(self) -> List[str]:
        """Return the header comment: what was found, what was not (TODOs), notes."""
        wrap = _Wrapper()
        wrap.line(f'Robot configuration for tosm_monitor, drafted by `tosm_config init` from '
                  f'{self.urdf_path.name} (robot {self.name!r}).  Review every line: the '
                  'drafter guesses from names and geometry.  Schema: README.md, "Robot '
                  'configuration".')
        wrap.blank()
        wrap.line('Found:')
        wrap.item(f'base frame {self.base_frame}: {self.base_reason}', bullet='  ')
        if self.arms:
            for arm in self.arms:
                wrap.item(f'arm {arm.name!r}: {len(arm.joints)} joints {arm.joints[0]} .. '
                          f'{arm.joints[-1]}, mounted on {arm.mounted_on}; end effector '
                          f'{arm.end_effector} ({arm.end_effector_reason})', bullet='  ')
        else:
            wrap.item('arms: none', bullet='  ')
        if self.extra_joints:
            wrap.item('extra joints: ' + ', '.join(f'{j} ({why})' for j, why in
                                                   self.extra_joints), bullet='  ')
        wrap.item(f'contacts: {_contact_summary(self.contacts)}', bullet='  ')
        wrap.item(f'locked joints: {_locked_summary(self.locked)}', bullet='  ')
        if self.check is not None:
            wrap.item(f'check: {self.check}', bullet='  ')
        wrap.line('Not found (TODO):' if self.todos else 'Not found (TODO): nothing.')
        for todo in self.todos:
            wrap.item(f'TODO {todo}', bullet='  ')
        if self.notes:
            wrap.line('Notes:')
            for note in self.notes:
                wrap.item(note, bullet='  ')
        return wrap.lines

    def text(self) -> str:
        """Return the commented YAML."""
        out = _Writer()
        for line in self.header():
            out.raw(line)
        out.line(0, 'robot:')
        out.line(1, f'name: {_scalar(self.name)}')
        out.line(1, f'urdf: {_scalar(self.urdf_field)}',
                 'relative to this file, absolute, or package://')
        out.line(1, f'base_frame: {_scalar(self.base_frame)}',
                 'frame B (x forward, y left, z up): everything is expressed in it')
        self._arms_text(out)
        if self.extra_joints:
            out.comment(1, 'Monitored joints outside the arms (their speed and acceleration '
                           "count like the arms').")
            out.line(1, 'extra_joints:')
            for joint, why in self.extra_joints:
                out.line(2, f'- {_scalar(joint)}', why)
        self._locked_text(out)
        self._contacts_text(out)
        self._postures_text(out)
        out.comment(1, 'Alarms of the online node: φ below warn -> WARN, below critical -> '
                       'CRITICAL (φ = 1: as stable as at rest in the TOM_norm posture; '
                       'φ <= 0: tipping).')
        out.line(1, f'thresholds: {{warn: {DEFAULT_WARN}, critical: {DEFAULT_CRITICAL}}}')
        out.line(1, f'gravity: [0.0, 0.0, {-STANDARD_GRAVITY}]',
                 'base frame [m/s²]: flat, level ground')
        out.line(1, 'platform_inertia: true', "platform's own inertia (false: paper's form)")
        return out.text()

    def _arms_text(self, out: '_Writer') -> None:
        if not self.arms:
            out.line(1, 'arms: []', 'TODO: list the arms (name, mount_joint, end_effector, '
                                    'joints)')
            return
        out.comment(1, 'Arms: joint 1 (mount_joint) first; the payload [kg] sits at the end '
                       'effector, its centre of mass com [m] in that frame.')
        out.line(1, 'arms:')
        for arm in self.arms:
            count = len(arm.joints)
            out.comment(2, f'{arm.name}: {count} joints from {arm.joints[0]} to '
                           f'{arm.joints[-1]}, mounted on {arm.mounted_on}')
            out.line(2, f'- name: {_scalar(arm.name)}')
            out.line(3, f'mount_joint: {_scalar(arm.joints[0])}')
            out.comment(3, f'{arm.end_effector_reason}')
            out.line(3, f'end_effector: {_scalar(arm.end_effector)}')
            out.line(3, 'joints:')
            for joint in arm.joints:
                out.line(4, f'- {_scalar(joint)}')
            out.line(3, 'payload: {mass: 0.0, com: [0.0, 0.0, 0.0]}',
                     'no load by default: set what it carries [kg], [m]')

    def _locked_text(self, out: '_Writer') -> None:
        if not self.locked:
            return
        out.comment(1, 'Every movable joint that is not monitored is locked [rad or m], at 0 '
                       'clamped into its limits (unlisted ones would lock at 0).')
        out.line(1, 'locked_joints:')
        for category, comment in _GROUP_COMMENTS.items():
            group = [lock for lock in self.locked if lock.category == category]
            if not group:
                continue
            out.comment(2, comment[0].upper() + comment[1:])
            for lock in group:
                out.line(2, f'{_scalar(lock.joint)}: {_number(lock.value)}',
                         f'[{lock.unit}] {lock.what}')

    def _contacts_text(self, out: '_Writer') -> None:
        if not self.contacts:
            out.comment(1, 'TODO: no wheel, caster or contact link found: give the contact '
                           'points [[x, y, z], ...] in the base frame [m] (or contacts.links).')
            out.line(1, 'contacts:')
            out.line(2, 'points: []', 'TODO')
            return
        out.comment(1, 'Ground contacts: contact = link origin - radius along base z (at the '
                       'locked posture); the support polygon is their convex hull.')
        out.line(1, 'contacts:')
        out.line(2, 'links:')
        for contact in self.contacts:
            if contact.point is not None:
                out.comment(3, f'{contact.kind}: {contact.source}; contact '
                               f'{_xyz(contact.point)} m')
            else:
                out.comment(3, f'{contact.kind}: {contact.source}; link origin '
                               f'{_xyz(contact.centre)} m')
            for note in contact.remarks:
                out.comment(3, note)
            if contact.radius is None:
                # null, not a 0.0 placeholder: the file stays valid YAML but RobotModel.load
                # refuses it, naming this field, until the radius is given.  A 0.0 would load
                # and silently put the contact at the axle (it shifts the polygon's plane and
                # every lever arm of the horizontal forces); leaving the wheel out would
                # silently shrink the polygon.
                out.comment(3, f'TODO radius [m]: {contact.hint or "not in the URDF"}')
                out.line(3, f'- {{link: {_scalar(contact.link)}, radius: null}}',
                         'TODO radius [m]')
            else:
                if contact.todo is not None:
                    out.comment(3, f'TODO {contact.todo}')
                out.line(3, f'- {{link: {_scalar(contact.link)}, radius: '
                            f'{_number(contact.radius)}}}', '[m]')

    def _postures_text(self, out: '_Writer') -> None:
        out.comment(1, 'Reference postures {name: {joint: value}} [rad or m]; unlisted '
                       'monitored joints at 0.')
        out.line(1, 'reference_postures:')
        out.comment(2, 'home: every monitored joint at 0 (clamped into its limits).  Replace '
                       'it with the posture you call nominal (e.g. arms tucked for driving).')
        if not self.home:
            out.line(2, 'home: {}')
        else:
            out.line(2, 'home:')
            for joint, value in self.home.items():
                out.line(3, f'{_scalar(joint)}: {_number(value)}')
        out.comment(1, 'TOM_norm [N·m] normalises the margins, φ_i = TOM_i / TOM_norm: with a '
                       'posture, it is the smallest tip-over moment at rest in that posture '
                       '(no payload, nominal gravity), so φ = 1 there and φ says "this '
                       'fraction of the nominal margin is left".  Pick the posture you call '
                       'nominal; or give a number [N·m] to compare robots on one scale.')
        out.line(1, 'tom_norm: {reference_posture: home}')


def _clean(value: float) -> float:
    """Return ``value`` as a plain float without a negative zero."""
    value = float(value)
    return 0.0 if value == 0.0 else value


def _number(value: float) -> str:
    """Format a float for YAML so that it reads back as the same float."""
    return repr(_clean(value))


_PLAIN = re.compile(r'[A-Za-z_][A-Za-z0-9_.\-/:]*[A-Za-z0-9_.\-/]\Z|[A-Za-z_]\Z')
_YAML_WORDS = frozenset({'y', 'n', 'yes', 'no', 'on', 'off', 'true', 'false', 'null', '~'})


def _scalar(text: str) -> str:
    """Quote a name for YAML unless it is a safe plain scalar."""
    if _PLAIN.match(text) and text.lower() not in _YAML_WORDS:
        return text
    return "'" + text.replace("'", "''") + "'"


def _xyz(point: Iterable[float]) -> str:
    return '(' + ', '.join(f'{c:+.4f}' for c in point) + ')'


def _contact_summary(contacts: Sequence[ContactDraft]) -> str:
    if not contacts:
        return 'none'
    counts = []
    for kind in _CONTACT_KINDS:
        count = sum(1 for c in contacts if c.kind == kind)
        if count:
            counts.append(f'{count} {kind}{"s" if count > 1 else ""}')
    radii = sorted({c.radius for c in contacts if c.radius is not None})
    missing = sum(1 for c in contacts if c.radius is None)
    text = f'{len(contacts)} ({", ".join(counts)})'
    if radii:
        text += '; radii ' + ', '.join(f'{r:g}' for r in radii) + ' m'
    if missing:
        text += f'; {missing} radi{"i" if missing > 1 else "us"} missing'
    return text


def _locked_summary(locked: Sequence[LockedDraft]) -> str:
    if not locked:
        return 'none'
    counts = {category: sum(1 for lock in locked if lock.category == category)
              for category in _GROUP_COMMENTS}
    counts = {category: count for category, count in counts.items() if count}
    return f'{len(locked)} (' + ', '.join(f'{n} {c}' for c, n in counts.items()) + ')'


class _Wrapper:
    """Comment lines wrapped at 99 columns."""

    WIDTH = 99

    def __init__(self):
        self.lines: List[str] = []

    def blank(self) -> None:
        self.lines.append('#')

    def line(self, text: str) -> None:
        self.item(text, bullet='')

    def item(self, text: str, bullet: str = '  ') -> None:
        prefix = '# ' + bullet
        indent = '# ' + ' ' * len(bullet) + ('  ' if bullet else '')
        current = prefix
        for word in text.split():
            if len(current) + len(word) + 1 > self.WIDTH and current.strip() not in ('#', ''):
                self.lines.append(current.rstrip())
                current = indent
            current += word + ' '
        self.lines.append(current.rstrip())


class _Writer:
    """YAML lines with two-space indentation and aligned end-of-line comments."""

    COLUMN = 44
    WIDTH = 99

    def __init__(self):
        self.lines: List[str] = []

    def raw(self, line: str) -> None:
        self.lines.append(line)

    def line(self, level: int, text: str, comment: Optional[str] = None) -> None:
        line = '  ' * level + text
        if comment:
            pad = max(self.COLUMN - len(line), 2)
            if len(line) + pad + len(comment) + 2 > self.WIDTH:
                pad = 2
            if len(line) + pad + len(comment) + 2 > self.WIDTH:
                self.comment(level, comment)
                self.lines.append(line)
                return
            line += ' ' * pad + '# ' + comment
        self.lines.append(line)

    def comment(self, level: int, text: str) -> None:
        wrap = _Wrapper()
        wrap.WIDTH = self.WIDTH - 2 * level
        wrap.line(text)
        self.lines.extend('  ' * level + line for line in wrap.lines)

    def text(self) -> str:
        return '\n'.join(self.lines) + '\n'


# -- the drafter ----------------------------------------------------------------------------------


def _is_contact_name(name: str) -> bool:
    lower = name.lower()
    return 'wheel' in lower or 'caster' in lower or 'castor' in lower or 'contact' in lower


def _name_class(joint: UrdfJoint) -> Optional[str]:
    """Classify a joint by its own and its child link's name: finger, head, sensor or None."""
    words = set(_words(joint.name)) | set(_words(joint.child))
    if words & _FINGER_WORDS:
        return 'finger / gripper'
    if words & _HEAD_WORDS:
        return 'head'
    if words & _LEG_WORDS:
        return 'leg'
    if words & _SENSOR_WORDS:
        return 'sensor mount'
    return None


def _side(names: Iterable[str]) -> Optional[str]:
    for name in names:
        words = _words(name)
        if 'left' in words or (words and words[0] == 'l'):
            return 'left'
        if 'right' in words or (words and words[0] == 'r'):
            return 'right'
    return None


def _end_effector_rank(name: str) -> Optional[Tuple[int, str]]:
    """Rank a frame name as an end effector (lower is better), or None if it is none."""
    lower = name.lower()
    words = set(_words(name))
    if words & _NOT_A_TOOL_WORDS:
        return None
    if 'grasp' in lower:
        return 0, ('grasping frame: an object held in the hand has its centre of mass here, '
                   'so payload com = 0')
    if 'tcp' in words or 'tool_center' in lower or 'tool_centre' in lower \
            or 'tool_frame' in lower:
        return 1, ('tool centre point: a held object has its centre of mass near it '
                   '(payload com about 0)')
    if words & {'ee', 'eef'} or 'end_effector' in lower or 'endeffector' in lower:
        return 2, ("end-effector frame: put the payload com at the held object's centre of "
                   'mass')
    if 'tool' in lower:
        return 3, ("tool frame (no grasping frame or TCP found): the held object's centre of "
                   'mass is usually beyond it: set payload com')
    if words & {'gripper', 'hand'}:
        return 4, ('gripper frame (no grasping, TCP or tool frame found): set payload com to '
                   "the held object's centre of mass")
    return None


def _pick_end_effector(tree: UrdfTree, last_joint: UrdfJoint) -> Tuple[str, str]:
    """Return (frame, reason) for the arm ending at ``last_joint``."""
    flange = last_joint.child
    best: Optional[Tuple[int, int, int, str, str]] = None
    for order, link in enumerate([flange] + tree.descendants(flange, fixed_only=True)):
        rank = _end_effector_rank(link)
        if rank is None:
            continue
        key = (rank[0], -tree.depth[link], order, link, rank[1])
        if best is None or key < best:
            best = key
    if best is None:
        return flange, ('no grasping, TCP, tool or gripper frame found: the last arm link; '
                        "set payload com to the held object's centre of mass")
    return best[3], best[4]


def _base_frame(tree: UrdfTree, requested: Optional[str]) -> Tuple[str, str]:
    if requested is not None:
        if requested not in tree.links:
            close = sorted(name for name in tree.links if 'base' in name.lower())[:6]
            raise UrdfError(f'--base-frame {requested!r}: no such link in {tree.path} '
                            f'(links with "base": {close})')
        return requested, 'given with --base-frame'
    for name in _FOOTPRINT_NAMES:
        if name in tree.links:
            return name, 'the footprint frame, on the ground under the robot (REP-120)'
    if 'base_link' in tree.links:
        return 'base_link', 'no base_footprint frame in the URDF'
    return tree.root, 'the URDF root link (no base_footprint or base_link frame)'


class _Drafter:
    """One drafting run: the URDF tree, the Pinocchio model and the choices made."""

    def __init__(self, tree: UrdfTree, model: pin.Model, base_frame: Optional[str]):
        self.tree = tree
        self.model = model
        self.base_frame, self.base_reason = _base_frame(tree, base_frame)
        self.todos: List[str] = []
        self.notes: List[str] = []
        self.warnings: List[str] = []
        self.locked_values: Dict[str, float] = {}

    # -- contacts -------------------------------------------------------------------------------

    def contact_links(self) -> List[str]:
        """Wheel, caster and contact links: by name, the lowest of each group (leaves)."""
        tree = self.tree
        found = []
        for link in tree.links:
            if link == self.base_frame or link == tree.root:
                continue
            joint = tree.parent_joint.get(link)
            if not (_is_contact_name(link) or (joint is not None and _is_contact_name(
                    joint.name))):
                continue
            if any(_is_contact_name(child) for child in tree.descendants(link)):
                continue   # a caster fork or swivel link: its wheel below is the contact
            if any(_name_class(j) in ('finger / gripper', 'head', 'sensor mount')
                   for j in tree.ancestors(link)):
                continue   # e.g. a fingertip contact pad, not a ground contact
            found.append(link)
        return found

    def contact_kind(self, link: str) -> str:
        names = [link] + [j.name for j in self.tree.ancestors(link)[:-1]]
        lower = ' '.join(names).lower()
        if 'caster' in lower or 'castor' in lower:
            return 'caster wheel'
        if 'wheel' in lower:
            return 'drive wheel'
        return 'contact point'

    # -- arms -----------------------------------------------------------------------------------

    def find_arms(self, contact_links: Sequence[str]
                  ) -> Tuple[List[ArmDraft], List[Tuple[str, str]], Dict[str, str]]:
        """
        Return the arms, the extra joints (with why) and the set-aside joints (with what).

        Set aside: joints carrying a contact (wheels, caster swivels, suspensions, legs),
        name-classified joints (fingers, grippers, head, sensor mounts), mimic joints,
        floating/planar joints, and everything below any of those.
        """
        tree = self.tree
        aside: Dict[str, str] = {}
        for link in contact_links:
            for joint in tree.ancestors(link):
                if joint.movable and joint.name not in aside:
                    aside[joint.name] = 'contact'
        for joint in tree.joint_order:
            if not joint.movable or joint.name in aside:
                continue
            if joint.kind not in _ONE_DOF:
                aside[joint.name] = joint.kind
            elif joint.mimic is not None:
                aside[joint.name] = 'mimic'
            else:
                name_class = _name_class(joint)
                if name_class is not None:
                    aside[joint.name] = name_class
        for joint in tree.joint_order:   # depth first: parents are decided before children
            if joint.movable and joint.name not in aside:
                above = [j for j in tree.ancestors(joint.parent) if j.name in aside]
                if above:
                    aside[joint.name] = aside[above[0].name]
        candidates = [j for j in tree.joint_order if j.movable and j.name not in aside]
        names = {j.name for j in candidates}
        parent: Dict[str, Optional[str]] = {}
        children: Dict[Optional[str], List[str]] = {None: []}
        for joint in candidates:
            up = next((j.name for j in tree.ancestors(joint.parent) if j.name in names), None)
            parent[joint.name] = up
            children.setdefault(up, []).append(joint.name)
            children.setdefault(joint.name, [])
        depth: Dict[str, int] = {}
        for joint in reversed(candidates):   # children before parents
            own = 1 if tree.joints[joint.name].rotary else 0
            depth[joint.name] = own + max((depth[c] for c in children[joint.name]), default=0)

        # Prune short side branches (a 2-DoF pan-tilt beside the arms, unnamed fingers at a
        # wrist): at a branching, children carrying fewer than MIN_ARM_REVOLUTE revolute
        # joints are not arm joints.
        short: Set[str] = set()

        def keep(kids: List[str]) -> List[str]:
            if len(kids) <= 1:
                return kids
            kept = [k for k in kids if depth[k] >= MIN_ARM_REVOLUTE]
            short.update(k for k in kids if k not in kept)
            return kept

        paths: List[List[str]] = []
        stack = [[k] for k in reversed(keep(children[None]))]
        while stack:
            path = stack.pop()
            kids = keep(children[path[-1]])
            if not kids:
                paths.append(path)
            for kid in reversed(kids):
                stack.append(path + [kid])
        for root in short:
            for link in [tree.joints[root].child] + tree.descendants(tree.joints[root].child):
                joint = tree.parent_joint[link]
                if joint.name in names:
                    aside.setdefault(joint.name, 'side branch with < '
                                                 f'{MIN_ARM_REVOLUTE} revolute joints')

        shared = {j for j in names if sum(1 for p in paths if j in p) > 1}
        arms: List[Tuple[List[str], List[str]]] = []   # (path, own joints)
        extra_why: Dict[str, str] = {}
        for path in paths:
            own = [j for j in path if j not in shared]
            lift = []
            while own and tree.joints[own[0]].kind == 'prismatic':
                lift.append(own.pop(0))
            if sum(1 for j in own if tree.joints[j].rotary) >= MIN_ARM_REVOLUTE:
                arms.append((path, own))
                for joint in lift:
                    extra_why[joint] = 'a lift at the foot of the arm'
            else:
                for joint in lift + own:
                    aside.setdefault(joint, f'a chain of {len(path)} joints, too short for '
                                            'an arm')
        order = {name: k for k, name in enumerate(j.name for j in candidates)}
        pairs = sorted(zip(arms, self._name_arms(arms)), key=lambda pair: (
            {'left': 0, 'right': 1}.get(pair[1].name, 2), order[pair[1].joints[0]]))
        drafts = [arm for _, arm in pairs]
        carried: Dict[str, List[str]] = {}
        for (path, _), arm in pairs:
            for joint in path:
                if joint in shared:
                    carried.setdefault(joint, []).append(arm.name)
        extra: List[Tuple[str, str]] = []
        for joint in candidates:
            if joint.name in carried:
                extra.append((joint.name, 'carries ' + ' and '.join(carried[joint.name])))
            elif joint.name in extra_why:
                extra.append((joint.name, extra_why[joint.name]))
            elif joint.name in shared:
                aside.setdefault(joint.name, 'no arm below')
        monitored = {j for arm in drafts for j in arm.joints} | {j for j, _ in extra}
        for joint in candidates:
            if joint.name not in monitored:
                aside.setdefault(joint.name, 'not part of an arm')
        return drafts, extra, aside

    def _name_arms(self, arms: List[Tuple[List[str], List[str]]]) -> List[ArmDraft]:
        tree = self.tree
        sides = [_side(own) for _, own in arms]
        unique = len(set(sides)) == len(sides) and None not in sides
        drafts = []
        for k, ((_, own), side) in enumerate(zip(arms, sides)):
            if unique:
                name = str(side)
            else:
                name = 'arm' if len(arms) == 1 else f'arm_{k + 1}'
            frame, reason = _pick_end_effector(tree, tree.joints[own[-1]])
            drafts.append(ArmDraft(name, tuple(own), frame, reason, tree.joints[own[0]].parent))
        return drafts

    # -- locking ----------------------------------------------------------------------------------

    def lock(self, aside: Mapping[str, str], contact_links: Sequence[str],
             kinds: Mapping[str, str]) -> List[LockedDraft]:
        tree = self.tree
        locked = []
        values: Dict[str, float] = {}
        for joint in tree.joint_order:
            if joint.name in aside and joint.kind in _ONE_DOF:
                values[joint.name] = joint.clamp(0.0)
        for joint in tree.joint_order:     # mimic joints follow their (locked) master
            if joint.name in values and joint.mimic is not None:
                master, multiplier, offset = joint.mimic
                values[joint.name] = joint.clamp(multiplier * values.get(master, 0.0) + offset)
        rolling = {}
        for link in contact_links:
            for joint in tree.ancestors(link):
                if joint.movable:
                    rolling[joint.name] = link
                    break
        for joint in tree.joint_order:
            if joint.name not in aside:
                continue
            if joint.kind not in _ONE_DOF:
                self.todos.append(f'joint {joint.name} is {joint.kind}: it cannot be locked '
                                  'in this schema; make it fixed in the URDF (the platform '
                                  'is already a free-flyer)')
                continue
            category, what = self._what(joint, aside[joint.name], rolling, kinds)
            value = values[joint.name]
            if joint.mimic is not None:
                what = f'mimics {joint.mimic[0]}'
            elif value != 0.0:
                what += f'; 0 outside [{joint.lower:g}, {joint.upper:g}]: clamped'
            locked.append(LockedDraft(joint.name, value, joint.unit, category, what))
        self.locked_values = values
        return locked

    def _what(self, joint: UrdfJoint, reason: str, rolling: Mapping[str, str],
              kinds: Mapping[str, str]) -> Tuple[str, str]:
        """Return (category, short description) of a locked joint."""
        words = set(_words(joint.name))
        if reason == 'contact':
            if joint.name in rolling:
                link = rolling[joint.name]
                kind = kinds.get(link, 'drive wheel')
                if kind == 'contact point':
                    return 'contact mount', f'carries contact {link}'
                return kind, f'{kind} rotation'
            if 'caster' in joint.name.lower() or 'castor' in joint.name.lower():
                return 'caster swivel', 'caster swivel'
            if 'suspension' in words:
                return 'suspension', 'suspension'
            return 'wheel carrier', 'carries a wheel'
        if reason == 'mimic':
            return (_name_class(joint) or 'other'), 'mimic joint'
        if reason in _GROUP_COMMENTS:
            return reason, reason
        if 'torso' in words:
            return 'torso', f'torso: {reason}'
        return 'other', reason

    # -- kinematics -----------------------------------------------------------------------------

    def placements(self, links: Sequence[str]) -> Dict[str, pin.SE3]:
        """Return the placements of ``links`` in the base frame, at the locked posture."""
        model = self.model
        data = model.createData()
        q = pin.neutral(model)
        for joint_id in range(1, model.njoints):
            joint = model.joints[joint_id]
            value = self.locked_values.get(model.names[joint_id], 0.0)
            if joint.nq == 1:
                q[joint.idx_q] = value
            elif joint.nq == 2 and joint.nv == 1:
                q[joint.idx_q:joint.idx_q + 2] = (math.cos(value), math.sin(value))
        pin.framesForwardKinematics(model, data, q)
        base = data.oMf[model.getFrameId(self.base_frame)]
        return {link: base.actInv(data.oMf[model.getFrameId(link)]) for link in links}

    def contact(self, link: str, kind: str, placement: pin.SE3) -> ContactDraft:
        tree = self.tree
        centre = np.array(placement.translation, dtype=float)
        primitives = tree.links[link]
        chosen = next((p for p in primitives if p.source == 'collision'), None)
        if chosen is None:
            chosen = next((p for p in primitives if p.source == 'visual'), None)
        if chosen is None:
            if kind == 'contact point' and not tree.link_has_collision[link]:
                return ContactDraft(link, kind, 0.0, 'no geometry: the link origin is the '
                                    'contact point', centre)
            what = ('collision geometry is a mesh' if tree.link_has_collision[link]
                    else 'no collision geometry')
            return ContactDraft(link, kind, None, what, centre, todo=what,
                                hint=self._radius_hint(centre))
        source = f'{chosen.source} {chosen.shape}, r = {chosen.radius:g} m'
        draft = ContactDraft(link, kind, chosen.radius, source, centre)
        rotation = placement.rotation @ pin.rpy.rpyToMatrix(*chosen.rpy)
        offset = placement.rotation @ np.array(chosen.xyz)
        if chosen.shape == 'cylinder' and abs(rotation[2, 2]) > 0.1:
            draft.todo = (f'its cylinder axis is not horizontal in {self.base_frame} (z '
                          f'component {rotation[2, 2]:+.2f}): is {chosen.radius:g} m its '
                          'rolling radius?')
        if np.linalg.norm(offset) > 1e-4:
            text = (f'the {chosen.shape} is offset by {_xyz(offset)} m from the link origin, '
                    'which the contact is computed from')
            if np.linalg.norm(offset) > 5e-3:
                draft.todo = text + ': use contacts.points or check'
            else:
                draft.remarks.append(text)
        if chosen.source == 'visual':
            draft.remarks.append('radius from the visual geometry (no collision primitive)')
        return draft

    def _radius_hint(self, centre: np.ndarray) -> str:
        if self.base_frame in _FOOTPRINT_NAMES and centre[2] > 0.0:
            return (f'its origin is {centre[2]:.4f} m above {self.base_frame}: if that frame '
                    f'is on the ground (REP-120) and the origin on the axle, the radius is '
                    f'{centre[2]:.4f} m')
        return ''


def _urdf_field(urdf: str, path: Path, output_dir: Optional[Path]) -> str:
    """Keep ``package://`` URIs; write a path relative to the YAML when the URDF is below it."""
    if urdf.startswith('package://'):
        return urdf
    absolute = path.resolve()
    if output_dir is not None:
        try:
            return absolute.relative_to(Path(output_dir).resolve()).as_posix()
        except ValueError:
            pass
    return str(absolute)


def draft_config(urdf: str, name: Optional[str] = None, base_frame: Optional[str] = None,
                 output_dir: Optional[Path] = None, check: bool = True) -> Tuple[Draft, List[str]]:
    """
    Draft a robot configuration from a URDF.

    Parameters
    ----------
    urdf
        URDF path or ``package://pkg/...`` URI.
    name
        Robot name (default: the URDF's ``<robot name>``).
    base_frame
        Base frame B (default: ``base_footprint``, else ``base_link``, else the root link).
    output_dir
        Folder the YAML will be written to: a URDF below it is written as a relative path,
        and the draft is checked from there.
    check
        Load the draft with ``RobotModel`` when nothing is left open (and report TOM_norm).

    Returns
    -------
    tuple
        The draft and the warnings for stderr (one per TODO).

    Raises
    ------
    UrdfError
        The URDF cannot be found or read (by the XML reader or by Pinocchio), or the base
        frame is no link of it.

    """
    try:
        path = resolve_path(urdf)
    except FileNotFoundError as error:
        raise UrdfError(f'cannot read URDF {urdf}: {error}') from None
    if path.is_dir():
        raise UrdfError(f'cannot read URDF {path}: is a folder')
    tree = UrdfTree(path)
    try:
        model = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as error:
        raise UrdfError(f'cannot read URDF {path}: Pinocchio: {error}') from None
    drafter = _Drafter(tree, model, base_frame)

    contact_links = drafter.contact_links()
    kinds = {link: drafter.contact_kind(link) for link in contact_links}
    arms, extra, aside = drafter.find_arms(contact_links)
    locked = drafter.lock(aside, contact_links, kinds)
    placements = drafter.placements(contact_links)
    contacts = [drafter.contact(link, kinds[link], placements[link]) for link in contact_links]
    contacts.sort(key=lambda c: (_CONTACT_KINDS.index(c.kind), -round(float(c.centre[0]), 3),
                                 -round(float(c.centre[1]), 3)))
    contacts = _unique_contacts(drafter, contacts)
    _ground_checks(drafter, contacts)

    monitored = [j for arm in arms for j in arm.joints] + [j for j, _ in extra]
    home = {j: _clean(tree.joints[j].clamp(0.0)) for j in monitored}
    todos = drafter.todos
    if not arms:
        todos.insert(0, f'arms: no chain of >= {MIN_ARM_REVOLUTE} revolute joints found below '
                        'the platform: list the arm joints')
    warnings = drafter.warnings
    warned: List[str] = []   # TODOs already reported by a warning of their own
    missing: Dict[Tuple[str, str], List[str]] = {}
    for k, contact in enumerate(contacts):
        if contact.todo is None:
            continue
        if contact.radius is None:
            missing.setdefault((contact.todo, contact.hint), []).append(contact.link)
            warnings.append(f'{contact.link}: {contact.todo}: its radius [m] must be given '
                            f'(contacts.links[{k}].radius is null, marked TODO)')
        else:
            warned.append(f'contacts: {contact.link}: {contact.todo}')
            warnings.append(f'{contact.link}: {contact.todo}')
    for (what, hint), links in missing.items():
        warned.append(f'contacts: radius [m] of {", ".join(links)}: {what}, so it must be '
                      f'given (radius: null until then){"; " + hint if hint else ""}')
    todos.extend(warned)
    if len(contacts) < 3:
        found = ', '.join(c.link for c in contacts) or 'none'
        todos.append(f'contacts: only {len(contacts)} wheel/caster/contact links found '
                     f'({found}): give at least three (contacts.points [m] in the base frame, '
                     'or contacts.links)')
    ancestors = {j.name for j in tree.ancestors(drafter.base_frame)}
    moving = sorted(ancestors & set(monitored))
    if moving:
        todos.append(f'base_frame {drafter.base_frame} moves with the monitored joints '
                     f'{moving}: choose a frame on the platform (--base-frame)')
    for arm in arms:
        if not arm.end_effector_reason.startswith(('grasping', 'tool centre', 'end-effector')):
            drafter.notes.append(f'arm {arm.name}: end effector {arm.end_effector} is no '
                                 "grasping frame: a held object's centre of mass lies beyond "
                                 'it, so give payload com [m] in it')

    draft = Draft(name or tree.name, _urdf_field(urdf, path, output_dir), path,
                  drafter.base_frame, drafter.base_reason, arms, extra, locked, contacts,
                  home, todos, drafter.notes)
    if check and not todos:
        _check(draft, output_dir)
    warnings.extend(todo for todo in draft.todos if todo not in warned)
    if yaml.safe_load(draft.text()) != draft.data():   # the comments must not change the data
        raise RuntimeError(f'internal error: the drafted YAML for {path} does not parse back '
                           'to its data')
    return draft, warnings


def _unique_contacts(drafter: _Drafter, contacts: List[ContactDraft]) -> List[ContactDraft]:
    """Drop a contact at the point of an earlier one (e.g. a contact frame on a wheel)."""
    kept: List[ContactDraft] = []
    for contact in contacts:
        twin = next((k for k in kept if contact.point is not None and k.point is not None
                     and np.linalg.norm(contact.point - k.point) < 1e-3), None)
        if twin is None:
            kept.append(contact)
        else:
            drafter.notes.append(f'{contact.link} is a contact at the point of {twin.link}: '
                                 'left out')
    return kept


def _ground_checks(drafter: _Drafter, contacts: List[ContactDraft]) -> None:
    """Note where the contacts lie relative to the base frame and each other."""
    points = np.array([c.point for c in contacts if c.point is not None]).reshape(-1, 3)
    if len(points) == 0:
        return
    heights = points[:, 2]
    if heights.max() - heights.min() > 1e-3:
        worst = max((c for c in contacts if c.point is not None),
                    key=lambda c: abs(c.point[2] - float(np.median(heights))))
        drafter.todos.append(f'contacts: not on one level plane (z from {heights.min():+.4f} '
                             f'to {heights.max():+.4f} m in {drafter.base_frame}, e.g. '
                             f'{worst.link}): check the radii and the locked posture')
    elif abs(float(heights.mean())) > 1e-3:
        drafter.notes.append(f'the contacts are at z = {heights.mean():+.4f} m in '
                             f'{drafter.base_frame}: the base frame is not on the ground '
                             '(fine: the polygon lies in the contact plane)')


def _check(draft: Draft, output_dir: Optional[Path]) -> None:
    """Load the draft like ``RobotModel.load`` would; record the result or a TODO."""
    base_dir = Path(output_dir) if output_dir is not None else Path.cwd()
    data = yaml.safe_load(draft.text())
    try:
        config = parse_robot_config(data, f'{draft.name}.yaml (draft)', base_dir)
        robot = RobotModel.from_config(config)
        evaluator = StabilityEvaluator(robot)
    except (ConfigError, ValueError, KeyError) as error:
        draft.todos.append(f'the draft does not load yet: {error}')
        return
    draft.tom_norm = float(evaluator.tom_norm)
    draft.mass = float(robot.total_mass)
    draft.check = (f'loads with RobotModel.load: {robot.total_mass:.1f} kg, '
                   f'{robot.n_joints} monitored joints, support polygon of '
                   f'{robot.polygon.n_axes} tip-over axes, TOM_norm = '
                   f'{evaluator.tom_norm:.1f} N·m at rest in home (φ = 1 there)')


def _summary(draft: Draft, output: str) -> str:
    lines = [f'tosm_config: drafted {output} from {draft.urdf_field}']
    lines.append(f'  robot       {draft.name}, base frame {draft.base_frame}')
    for k, arm in enumerate(draft.arms):
        lines.append(f'  {"arms" if k == 0 else "":<10}  {arm.name}: {len(arm.joints)} joints '
                     f'{arm.joints[0]} .. {arm.joints[-1]}, end effector {arm.end_effector}')
    if not draft.arms:
        lines.append('  arms        none found')
    if draft.extra_joints:
        lines.append('  extra       ' + ', '.join(j for j, _ in draft.extra_joints))
    lines.append(f'  locked      {_locked_summary(draft.locked)}')
    lines.append(f'  contacts    {_contact_summary(draft.contacts)}')
    for contact in draft.contacts:
        where = (f'contact {_xyz(contact.point)} m' if contact.point is not None
                 else f'origin {_xyz(contact.centre)} m, radius missing')
        lines.append(f'              {contact.link} ({contact.kind}): {where}')
    if draft.check:
        lines.append(f'  check       {draft.check}')
    lines.append(f'  TODO        {len(draft.todos) or "none"}')
    for todo in draft.todos:
        lines.append(f'              - {todo}')
    return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='tosm_config', description='Draft tosm_monitor robot configurations.')
    commands = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    init = commands.add_parser(
        'init', help='draft a commented robot YAML from a URDF',
        description='Draft a commented robot YAML (arms, locked joints, contacts, reference '
                    'posture, TOM_norm, thresholds) from a URDF; what cannot be found is '
                    'marked TODO.')
    init.add_argument('urdf', metavar='URDF', help='URDF file or package://pkg/path.urdf')
    init.add_argument('--output', '-o', default=None,
                      help='YAML file to write (default: NAME.yaml here; - for stdout)')
    init.add_argument('--name', default=None,
                      help="robot name (default: the URDF's robot name)")
    init.add_argument('--base-frame', default=None,
                      help='base frame B (default: base_footprint, else base_link, else the '
                           'root link)')
    init.add_argument('--force', action='store_true', help='overwrite an existing output file')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``tosm_config``; return the exit code (0 drafted, 2 unreadable URDF or usage)."""
    args = build_parser().parse_args(argv)
    to_stdout = args.output == '-'
    output = None if to_stdout else Path(args.output) if args.output else None
    try:
        if output is not None and output.exists() and not args.force:
            raise UrdfError(f'{output} exists (use --force to overwrite)')
        output_dir = output.resolve().parent if output is not None else Path.cwd()
        draft, warnings = draft_config(args.urdf, args.name, args.base_frame,
                                       output_dir if output is not None or not to_stdout
                                       else None)
    except UrdfError as error:
        print(f'tosm_config: error: {error}', file=sys.stderr)
        return 2
    if output is None and not to_stdout:
        output = Path(f'{draft.name}.yaml')
        if output.exists() and not args.force:
            print(f'tosm_config: error: {output} exists (use --force to overwrite)',
                  file=sys.stderr)
            return 2
    text = draft.text()
    if to_stdout:
        sys.stdout.write(text)
    else:
        try:
            output.write_text(text, encoding='utf-8')
        except OSError as error:
            print(f'tosm_config: error: cannot write {output}: {error}', file=sys.stderr)
            return 2
    for warning in warnings:
        print(f'tosm_config: warning: {warning}', file=sys.stderr)
    summary = _summary(draft, '-' if to_stdout else str(output))
    print(summary, file=sys.stderr if to_stdout else sys.stdout)
    return 0


if __name__ == '__main__':
    sys.exit(main())
