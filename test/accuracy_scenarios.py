"""
Truth runs and scoring for the state estimator: MuJoCo says what the margin really was.

A *truth run* is a MuJoCo simulation (``mujoco_sim.MujocoTwin``, recorded at every 0.5 ms
step) of a bundled robot with its payloads, an IMU on a platform frame and, for the slope, a
tilted gravity.  Its truth is MuJoCo's, never the core's: TOM_i = Σ_k N_k d_ik from the contact
forces at every step, the time a contact sphere is 1 cm above the ground (a wheel lifts),
the time the truth's TOM_min reaches 0.  The scenarios (``SCENARIOS``; each a few seconds,
deterministic):

* ``arms``: both arms swung fast (about 1-3 rad/s on joints 1-3) with their payloads, on
  fixed ground;
* ``base``: the robot rides a plate servoed like a unicycle (speed along its heading, and
  yaw, so odometry and IMU see exactly what a differential drive would give): accelerate,
  turn while driving, brake, on flat ground;
* ``tip``: drive, then brake harder and harder (the deceleration ramps over 0.5 s to
  1.24-1.28 × the tip-over deceleration, and stays) until a wheel lifts 1 cm; the run stops
  0.15 s after that;
* ``slope``: on an 8° incline (gravity tilted; the ground stays the plane z = 0): drive up,
  brake, turn in place by 90°, reach out with the arms.

``score(robot, scenario, sensors, settings)`` turns a truth run into sensor streams
(``sensor_models``), feeds them in time order to a ``StabilityMonitor`` (online mode, as the
node) and compares every output with the truth at the output's true (un-jittered) sample
time; see ``metrics`` for what is measured.

IMU frames: TIAGo++ has its own ``base_imu_link`` (rotated -90° about z, 0.10 m ahead of and
0.21 m above ``base_footprint``).  The reference robot has no IMU link; its IMU is put on
``left_base_link``, the left arm's mount frame on the torso top, (0, 0.399, 1.278) m from the
base origin: a frame the monitor knows, rigidly on the platform, with a lever arm in y and z.
The monitor places an IMU only at a frame of its Pinocchio model that hangs on the
platform's free-flyer (``StabilityMonitor._imu_placement``), not at an arbitrary point.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
import functools
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

from mujoco_sim import contact_distances, MujocoTwin, Recording
import numpy as np
from sensor_models import make_streams, sensor_model, SensorModel, Streams

from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.core.robot import load_robot_config, RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.monitor import MonitorSettings, StabilityMonitor

__all__ = ['IMU_FRAMES', 'ROBOTS', 'SCENARIOS', 'Gridded', 'MonitorRun', 'Profile', 'TruthRun',
           'check_targets', 'error_figures', 'estimator_field', 'estimator_name',
           'load_robot', 'metrics',
           'monitor_settings', 'run_monitor', 'score', 'truth_run', 'unicycle_ground']

CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config' / 'robots'
ROBOTS = ('reference_dual_arm', 'tiago_dual')
SCENARIOS = ('arms', 'base', 'tip', 'slope')
IMU_FRAMES = {'reference_dual_arm': 'left_base_link', 'tiago_dual': 'base_imu_link'}
PAYLOADS = {'reference_dual_arm': 5.0, 'tiago_dual': 2.0}    # [kg] per arm
PAYLOAD_COM = (0.0, 0.0, 0.05)      # [m] in the end-effector frame
TIMESTEP = 5e-4                     # [s] MuJoCo step: divides 1, 2, 5, 20, 100 ms exactly
SETTLE = 0.3                        # [s] before the recording
SLOPE_DEG = 8.0                     # incline of the slope scenario [deg], uphill = world +x
LIFT_HEIGHT = 0.01                  # [m] a contact this far above the ground: a wheel lifted
LIFT_FORCE = 1e-3                   # [N] a contact carrying less has lost contact
FLAT_TILT = 1e-3                    # [rad] base tilt beyond which Σ N·d is not the truth
STOP_AFTER_LIFT = 0.15              # [s] the tip run goes on this long after the lift
WARMUP = 0.25                       # [s] from the first joint state: not counted in coverage
PREDICTION_HORIZON = 0.2            # [s] when the monitor's outputs do not say theirs
ESTIMATOR_FIELD = 'estimator'       # MonitorSettings field that selects the estimator
# Contacts soft near zero penetration (MuJoCo's solimp): with the twin's default impedance a
# contact carrying little load chatters, dropping out for single 0.5 ms steps, by up to 2 %
# of TOM_norm (the reference robot's diamond) and 8-25 % just before a tip, which no sampled
# estimator could follow and no tyre has.  With these, the chatter is below 1e-4 of TOM_norm
# (99th percentile), the core on MuJoCo's exact state still matches Σ N·d within 3e-4 of
# TOM_norm and the base tilts by < 1e-3 rad (penetrations ~50 µm).
CONTACT_SOLIMP = (0.05, 0.99, 0.0001, 0.5, 2.0)
TWIN_OPTIONS: Dict[str, object] = {'solimp': CONTACT_SOLIMP}   # MujocoTwin options

Triple = Tuple[np.ndarray, np.ndarray, np.ndarray]


# -- trajectories ----------------------------------------------------------------------------

def _quintic(s: np.ndarray) -> Triple:
    """Return the quintic 0 -> 1 step S(s) on [0, 1] and its first two derivatives."""
    s = np.clip(s, 0.0, 1.0)
    return (s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2,
            60 * s - 180 * s * s + 120 * s ** 3)


def _quintic_integrals(s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Return ∫_0^s S and ∫_0^s ∫ S of the quintic step (0 before, linear in S past s = 1)."""
    c = np.clip(s, 0.0, 1.0)
    past = np.maximum(s - 1.0, 0.0)
    return (2.5 * c ** 4 - 3 * c ** 5 + c ** 6 + past,
            0.5 * c ** 5 - 0.5 * c ** 6 + c ** 7 / 7.0 + 0.5 * past + 0.5 * past * past)


class Profile:
    """
    A smooth vector-valued motion x(t) with its exact first and second derivatives.

    Built from terms: ``move`` (a quintic S-curve of the position), ``accelerate`` (the
    acceleration changes smoothly by a given amount and stays), ``pulse`` (an acceleration
    that ramps up, holds and ramps down), ``cosine`` (A (1 - cos 2πf(t - t0)) from t0) and
    ``swing`` (A (1 - cos φ(t)) whose frequency φ̇ / 2π rises smoothly (quintic) from 0 to f
    over ``ramp``: it starts at rest with continuous acceleration).
    ``profile.sample(times)`` returns (x, ẋ, ẍ) as (T, size) arrays; ``profile(t)`` one row.
    """

    def __init__(self, start: Union[float, Sequence[float]]):
        self.start = np.atleast_1d(np.asarray(start, dtype=float)).copy()
        self.terms: List[tuple] = []

    def _vector(self, value) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), self.start.shape).copy()

    def move(self, t0: float, t1: float, delta) -> 'Profile':
        """Move by ``delta`` from t0 to t1 on a quintic S-curve (at rest at both ends)."""
        self.terms.append(('move', t0, t1 - t0, self._vector(delta)))
        return self

    def accelerate(self, t0: float, ramp: float, change) -> 'Profile':
        """Change the acceleration by ``change`` over [t0, t0 + ramp] (quintic), then hold."""
        self.terms.append(('ramp', t0, ramp, self._vector(change)))
        return self

    def pulse(self, t0: float, t1: float, ramp: float, peak) -> 'Profile':
        """Accelerate at ``peak`` on [t0, t1] with quintic ramps: Δẋ = peak (t1 - t0 - ramp)."""
        return self.accelerate(t0, ramp, peak).accelerate(t1 - ramp, ramp, -self._vector(peak))

    def cosine(self, t0: float, amplitude, frequency) -> 'Profile':
        """Add A (1 - cos 2πf (t - t0)) for t >= t0 (starts at rest)."""
        self.terms.append(('cosine', t0, self._vector(frequency), self._vector(amplitude)))
        return self

    def swing(self, t0: float, ramp: float, amplitude, frequency) -> 'Profile':
        """Add A (1 - cos φ), φ̇ = 2πf S((t - t0) / ramp) (S the quintic step 0 -> 1)."""
        self.terms.append(('swing', t0, (ramp, self._vector(frequency)),
                           self._vector(amplitude)))
        return self

    def sample(self, times: np.ndarray) -> Triple:
        """Return (x, ẋ, ẍ) at ``times`` [s], each (T, size)."""
        t = np.asarray(times, dtype=float)[:, None]
        x = np.repeat(self.start[None, :], len(t), axis=0)
        v, a = np.zeros_like(x), np.zeros_like(x)
        for kind, t0, scale, amount in self.terms:
            if kind == 'move':
                s, ds, dds = _quintic((t - t0) / scale)
                x += amount * s
                v += amount * ds / scale
                a += amount * dds / (scale * scale)
            elif kind == 'ramp':
                s = (t - t0) / scale
                once, twice = _quintic_integrals(s)
                a += amount * _quintic(s)[0]
                v += amount * scale * once
                x += amount * scale * scale * twice
            elif kind == 'swing':
                ramp, frequency = scale
                omega = 2.0 * math.pi * frequency
                s = (t - t0) / ramp
                step, dstep, _ = _quintic(s)
                phase = omega * ramp * _quintic_integrals(s)[0]
                rate, rate_dot = omega * step, omega * dstep / ramp
                sin, cos = np.sin(phase), np.cos(phase)
                x += amount * (1.0 - cos)
                v += amount * sin * rate
                a += amount * (cos * rate * rate + sin * rate_dot)
            else:
                omega = 2.0 * math.pi * scale
                phase = omega * np.maximum(t - t0, 0.0)
                x += amount * (1.0 - np.cos(phase))
                v += amount * omega * np.sin(phase)
                a += amount * omega * omega * np.cos(phase)
        return x, v, a

    def __call__(self, t: float) -> Triple:
        """Return (x, ẋ, ẍ) at time ``t`` [s]."""
        x, v, a = self.sample(np.array([t]))
        return x[0], v[0], a[0]


class Gridded:
    """
    References on the MuJoCo step grid: ``reference(t)`` returns row round(t / dt).

    ``MujocoTwin.record`` asks at exact step times; precomputing saves the per-step Python.
    """

    def __init__(self, x: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float):
        self.x, self.v, self.a, self.dt = x, v, a, dt

    @classmethod
    def of(cls, profile: Profile, duration: float, dt: float) -> 'Gridded':
        """Return ``profile`` sampled at 0, dt, ..., duration (+ one step)."""
        times = np.arange(int(round(duration / dt)) + 2) * dt
        return cls(*profile.sample(times), dt)

    def __call__(self, t: float) -> Triple:
        """Return (x, ẋ, ẍ) at the step nearest ``t``."""
        k = min(max(int(round(t / self.dt)), 0), len(self.x) - 1)
        return self.x[k], self.v[k], self.a[k]


def unicycle_ground(distance: Profile, heading: Profile, duration: float, dt: float
                    ) -> Gridded:
    """
    Return plate references (x, y, yaw) that carry a robot at the origin like a unicycle.

    The robot moves like a differential drive: at the speed ``distance``' ẋ along its
    heading ``heading``.  Speed and heading are exact; the path x, y is integrated on the
    step grid with Simpson's rule (error ~1e-12 m).
    """
    count = int(round(duration / dt)) + 2
    half = np.arange(2 * count - 1) * (dt / 2)          # steps and midpoints
    _, speed, accel = (c[:, 0] for c in distance.sample(half))
    psi, rate, rate_dot = (c[:, 0] for c in heading.sample(half))
    cos, sin = np.cos(psi), np.sin(psi)
    velocity = np.stack([speed * cos, speed * sin], axis=1)
    increments = dt / 6.0 * (velocity[0:-1:2] + 4.0 * velocity[1::2] + velocity[2::2])
    path = np.vstack([np.zeros((1, 2)), np.cumsum(increments, axis=0)])
    steps = slice(0, None, 2)
    x = np.column_stack([path, psi[steps]])
    v = np.column_stack([velocity[steps], rate[steps]])
    a = np.column_stack([(accel * cos - speed * rate * sin)[steps],
                         (accel * sin + speed * rate * cos)[steps], rate_dot[steps]])
    return Gridded(x, v, a, dt)


# -- truth runs ------------------------------------------------------------------------------

def load_robot(name: str) -> Tuple[RobotModel, StabilityEvaluator]:
    """Return a fresh robot model and evaluator with the scenarios' payloads on every arm."""
    robot = RobotModel.load(CONFIG_DIR / f'{name}.yaml')
    evaluator = StabilityEvaluator(robot)
    for arm in robot.payloads:
        evaluator.set_payload(arm, PAYLOADS[name], PAYLOAD_COM)
    return robot, evaluator


def rotation_y(angle: float) -> np.ndarray:
    """Return the rotation by ``angle`` [rad] about y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class TruthRun:
    """
    A recorded MuJoCo run and what it says really happened.

    Attributes
    ----------
    robot, scenario, description
        Names and a sentence.
    recording
        MuJoCo's state at every step (``mujoco_sim.Recording``), time from 0 [s].
    time_ns
        (N,) exact step times [ns] (k · 500,000).
    tom
        (N, n) the truth: TOM_i = Σ_k N_k d_ik from MuJoCo's normal contact forces [N·m].
    tom_norm, warn, critical
        The robot's TOM_norm [N·m] (without payload, as the monitor's) and alarm thresholds.
    t_zero
        First time the truth's TOM_min <= 0 [s], or None.
    t_lift
        First time a contact sphere is ``LIFT_HEIGHT`` above the ground [s], or None.
    t_contact_loss
        First time a contact carries <= ``LIFT_FORCE`` [s], or None (for information: a
        contact of a statically indeterminate polygon may unload while the robot stays flat).
    t_tilt
        First time the base is tilted more than ``FLAT_TILT`` from the ground plane [s], or
        None: beyond, Σ N_k d_ik is no longer the moment about the axes.
    imu_frame
        Frame (body) of the IMU; ``imu_rotation``, ``imu_position`` its placement in the base
        frame from MuJoCo's kinematics (R_BI, p_BI).
    gravity_frame
        R_WG: the gravity-aligned frame G (z against gravity) in MuJoCo's world (identity on
        flat ground); REP-145 orientations are given relative to G.
    gravity_world
        MuJoCo's gravity [m/s²].
    slope_deg
        Incline [deg].
    payload
        Payload per arm [kg] (at ``PAYLOAD_COM`` in each end-effector frame).
    base_frame
        The base frame's name (the odometry's child frame).
    joint_names, prismatic
        The monitored joints (``robot.joint_names``) and which of them are prismatic.

    """

    robot: str
    scenario: str
    description: str
    recording: Recording
    time_ns: np.ndarray
    tom: np.ndarray
    tom_norm: float
    warn: float
    critical: float
    t_zero: Optional[float]
    t_lift: Optional[float]
    t_contact_loss: Optional[float]
    t_tilt: Optional[float]
    imu_frame: str
    imu_rotation: np.ndarray
    imu_position: np.ndarray
    gravity_frame: np.ndarray
    gravity_world: np.ndarray
    slope_deg: float
    payload: float
    base_frame: str
    joint_names: Tuple[str, ...]
    prismatic: np.ndarray

    @property
    def margin(self) -> np.ndarray:
        """Return the truth's φ = TOM_min / TOM_norm per step."""
        return self.tom.min(axis=1) / self.tom_norm

    @property
    def valid_until(self) -> float:
        """Return the end of the truth's comparison window [s]: zero, lift or tilt."""
        ends = [t for t in (self.t_zero, self.t_lift, self.t_tilt) if t is not None]
        return min(ends) if ends else math.inf

    @property
    def duration(self) -> float:
        """Return the recorded time [s]."""
        return float(self.recording.time[-1] + self.recording.timestep)


def _first(times: np.ndarray, flags: np.ndarray) -> Optional[float]:
    hits = np.flatnonzero(flags)
    return float(times[hits[0]]) if len(hits) else None


def _simulate(name: str, scenario: str, description: str, joints: Profile, duration: float,
              ground: Optional[Gridded] = None, slope_deg: float = 0.0,
              stop_after_lift: Optional[float] = None) -> TruthRun:
    robot, evaluator = load_robot(name)
    gravity_frame = rotation_y(math.radians(slope_deg))
    gravity = gravity_frame @ np.asarray(robot.config.gravity, dtype=float)
    twin = MujocoTwin(robot, timestep=TIMESTEP, moving_ground=ground is not None,
                      gravity=gravity, imu_frame=IMU_FRAMES[name], **TWIN_OPTIONS)
    twin.reset(joints(0.0)[0])
    after = {'steps': None}

    def lifted(heights: np.ndarray) -> bool:
        """Return True ``stop_after_lift`` after a contact first is LIFT_HEIGHT up."""
        if after['steps'] is None:
            if heights.max() >= LIFT_HEIGHT:
                after['steps'] = int(round(stop_after_lift / TIMESTEP))
            return False
        after['steps'] -= 1
        return after['steps'] <= 0

    recording = twin.record(Gridded.of(joints, duration, TIMESTEP), duration, settle=SETTLE,
                            ground=ground,
                            stop=None if stop_after_lift is None else lifted)
    imu_rotation, imu_position = twin.imu_placement()
    tom = recording.normal_forces @ contact_distances(robot)
    time = recording.time
    config = robot.config
    return TruthRun(
        name, scenario, description, recording,
        np.arange(len(time), dtype=np.int64) * round(TIMESTEP * 1e9), tom,
        evaluator.tom_norm, config.warn_threshold, config.critical_threshold,
        _first(time, tom.min(axis=1) <= 0.0),
        _first(time, recording.heights.max(axis=1) >= LIFT_HEIGHT),
        _first(time, recording.normal_forces.min(axis=1) <= LIFT_FORCE),
        _first(time, recording.tilt > FLAT_TILT),
        IMU_FRAMES[name], imu_rotation, imu_position, gravity_frame, gravity, slope_deg,
        PAYLOADS[name], config.base_frame, tuple(robot.joint_names), prismatic_joints(robot))


def prismatic_joints(robot: RobotModel) -> np.ndarray:
    """Return which monitored joints are prismatic (Pinocchio's joint model), (n,) bool."""
    model = robot.model
    return np.array([model.joints[model.getJointId(name)].shortname().startswith('JointModelP')
                     for name in robot.joint_names], dtype=bool)


# Fast arm motions q0 + A (1 - cos φ(t)), the frequency rising to f over 0.8 s (amplitudes
# [rad, m] and frequencies f [Hz] in robot.joint_names order, as in test_mujoco_validation).
ARM_MOTIONS = {
    'reference_dual_arm': ('zero', [0.86, 0.43, 0.58, 0.72, 0.72, 0.86] * 2,
                           [0.45, 0.5, 0.6, 0.8, 0.7, 0.9, 0.5, 0.45, 0.55, 0.85, 0.75, 0.6]),
    'tiago_dual': ('home', [0.6, 0.48, 0.6, 0.6, 0.6, 0.6, 0.6] * 2 + [0.09],
                   [0.45, 0.5, 0.6, 0.8, 0.55, 0.9, 0.75, 0.5, 0.45, 0.55, 0.85, 0.75, 0.6,
                    0.7, 0.5]),
}
# Base scenario: (peak acceleration [m/s²], turn [rad]); the speed is 0.75 s × the peak.
BASE_MOTIONS = {'reference_dual_arm': (2.0, 0.8), 'tiago_dual': (1.2, 0.6)}
# Tip scenario: (posture, drive acceleration [m/s²], final deceleration [m/s²]).  The
# tip-over deceleration of the core at rest is 5.66 m/s² (reference, zero, 5 kg) and
# 3.90 m/s² (TIAGo++, home, 2 kg).
TIP_MOTIONS = {'reference_dual_arm': ('zero', 2.5, 7.0), 'tiago_dual': ('home', 1.5, 5.0)}
# Slope scenario: (uphill acceleration [m/s²], reach posture, fraction of the way to it).
SLOPE_MOTIONS = {'reference_dual_arm': (1.5, 'zero', 0.7),
                 'tiago_dual': (0.8, 'reach_out', 0.5)}


def _arms(name: str) -> TruthRun:
    robot, _ = load_robot(name)
    posture, amplitude, frequency = ARM_MOTIONS[name]
    joints = Profile(robot.posture(posture)).swing(0.2, 0.8, amplitude, frequency)
    return _simulate(name, 'arms', 'arms swung fast with payloads, fixed ground', joints, 3.0)


def _base(name: str) -> TruthRun:
    robot, _ = load_robot(name)
    peak, turn = BASE_MOTIONS[name]
    speed = 0.75 * peak
    distance = Profile(0.0).pulse(0.3, 1.3, 0.25, peak).pulse(3.0, 3.65, 0.2, -speed / 0.45)
    heading = Profile(0.0).move(1.5, 2.7, turn)
    duration = 4.0
    return _simulate(name, 'base', f'drive to {speed:.2f} m/s, turn {turn:.1f} rad while '
                     f'driving, brake at {speed / 0.45:.1f} m/s²',
                     Profile(robot.posture('home')), duration,
                     unicycle_ground(distance, heading, duration, TIMESTEP))


def _tip(name: str) -> TruthRun:
    robot, _ = load_robot(name)
    posture, drive, brake = TIP_MOTIONS[name]
    distance = Profile(0.0).pulse(0.3, 1.5, 0.3, drive).accelerate(1.7, 0.5, -brake)
    duration = 3.5
    return _simulate(name, 'tip', f'drive to {0.9 * drive:.2f} m/s, then brake ramping to '
                     f'{brake:.1f} m/s² in 0.5 s until a wheel lifts',
                     Profile(robot.posture(posture)), duration,
                     unicycle_ground(distance, Profile(0.0), duration, TIMESTEP),
                     stop_after_lift=STOP_AFTER_LIFT)


def _slope(name: str) -> TruthRun:
    robot, _ = load_robot(name)
    uphill, reach, fraction = SLOPE_MOTIONS[name]
    speed = 0.6 * uphill
    distance = Profile(0.0).pulse(0.2, 1.0, 0.2, uphill).pulse(1.2, 1.75, 0.2, -speed / 0.35)
    heading = Profile(0.0).move(1.8, 3.3, math.pi / 2)
    home = robot.posture('home')
    joints = Profile(home).move(3.4, 4.6, fraction * (robot.posture(reach) - home))
    duration = 4.8
    return _simulate(name, 'slope', f'{SLOPE_DEG:.0f}° slope: drive up to {speed:.2f} m/s, '
                     'brake, turn 90° in place, reach out', joints, duration,
                     unicycle_ground(distance, heading, duration, TIMESTEP),
                     slope_deg=SLOPE_DEG)


_FACTORIES = {'arms': _arms, 'base': _base, 'tip': _tip, 'slope': _slope}


@functools.lru_cache(maxsize=None)
def truth_run(robot: str, scenario: str) -> TruthRun:
    """Return the (cached, deterministic) truth run of ``scenario`` for ``robot``."""
    if robot not in ROBOTS:
        raise ValueError(f'unknown robot {robot!r}; one of {ROBOTS}')
    if scenario not in _FACTORIES:
        raise ValueError(f'unknown scenario {scenario!r}; one of {SCENARIOS}')
    return _FACTORIES[scenario](robot)


# -- monitor and scoring ---------------------------------------------------------------------

def estimator_field() -> bool:
    """Return True if ``MonitorSettings`` can select an estimator (its ``estimator`` field)."""
    return ESTIMATOR_FIELD in {f.name for f in fields(MonitorSettings)}


def monitor_settings(robot: str, estimator: Optional[str] = None, use_imu: bool = True,
                     **changes) -> Optional[MonitorSettings]:
    """
    Return the node's default settings for ``robot`` as the scenarios need them.

    The robot config's thresholds, odometry child frame = the base frame, the IMU used (its
    frame from each message's frame_id) unless ``use_imu`` is False; ``changes`` are other
    ``MonitorSettings`` fields.  ``estimator`` is set only if ``MonitorSettings`` has an
    ``estimator`` field; if it has none, None is returned for any estimator given (the
    caller reports n/a).
    """
    config = load_robot_config(CONFIG_DIR / f'{robot}.yaml')
    settings = MonitorSettings(odom_child_frame=config.base_frame, use_imu=use_imu,
                               warn=config.warn_threshold, critical=config.critical_threshold)
    if changes:
        settings = replace(settings, **changes)
    if estimator is not None:
        if not estimator_field():
            return None
        settings = replace(settings, **{ESTIMATOR_FIELD: estimator})
    return settings


def estimator_name(settings: MonitorSettings) -> str:
    """Return the estimator the settings select ('default' if they cannot select one)."""
    return str(getattr(settings, ESTIMATOR_FIELD, 'default'))


@dataclass
class MonitorRun:
    """The monitor's outputs on one set of streams: per joint state its output or None."""

    outputs: List[Optional[object]]
    problems: Dict[str, int]
    settings: MonitorSettings


def run_monitor(robot: str, streams: Streams, settings: MonitorSettings) -> MonitorRun:
    """
    Feed the streams in time order to a fresh ``StabilityMonitor`` (online mode, as the node).

    Messages arrive in the order of their true sample times (odometry, then IMU, then joint
    state when equal), without transport delay.  Returns, per joint state, the monitor's
    ``MonitorOutput`` or None, and the problems that stopped an output (counted by text up
    to the first digit).
    """
    _, evaluator = load_robot(robot)
    monitor = StabilityMonitor(evaluator, settings)
    outputs: List[Optional[object]] = [None] * len(streams.joint_states)
    problems: Dict[str, int] = {}
    for kind, index, sample in streams.events():
        if kind == 'joint':
            output = monitor.joint_state(sample)
            outputs[index] = output
            if output is None:
                text = str(monitor.problem)
                key = text[:next((k for k, c in enumerate(text) if c.isdigit()), len(text))]
                problems[key] = problems.get(key, 0) + 1
        elif kind == 'odom':
            monitor.odometry(sample)
        else:
            monitor.imu(sample)
    return MonitorRun(outputs, problems, settings)


def _predicted(output) -> Optional[float]:
    """
    Return an output's predicted margin, or None if the monitor gives none.

    Looked up as ``output.predicted_margin`` or ``output.result.predicted_margin`` (the
    issue's name) or ``output.prediction.result.margin`` (``monitor.Prediction``).
    """
    for holder in (output, getattr(output, 'result', None)):
        value = getattr(holder, 'predicted_margin', None)
        if value is not None:
            return float(value)
    prediction = getattr(output, 'prediction', None)
    result = getattr(prediction, 'result', None)
    if result is not None and getattr(result, 'margin', None) is not None:
        return float(result.margin)
    return None


def _onset_ms(t: np.ndarray, flag: np.ndarray, at: float, missing: str):
    """
    Return when the stretch of ``flag`` in effect at time ``at`` began, minus ``at`` [ms].

    If the last output at or before ``at`` is flagged, its unbroken stretch of flagged
    outputs started that long before (<= 0); else the first flagged output after ``at``
    comes that long after (> 0); ``missing`` if there is none.  An early flag that did not
    last until ``at`` does not count.
    """
    before = np.flatnonzero(t <= at)
    if len(before) and flag[before[-1]]:
        k = before[-1]
        while k > 0 and flag[k - 1]:
            k -= 1
        return 1e3 * (float(t[k]) - at)
    later = np.flatnonzero(flag & (t > at))
    return 1e3 * (float(t[later[0]]) - at) if len(later) else missing


def error_figures(tom: np.ndarray, truth: np.ndarray, tom_norm: float, t: np.ndarray
                  ) -> dict:
    """
    Return the error figures of moments ``tom`` (M, n) [N·m] against ``truth`` at times ``t``.

    ``max_pct``, ``p99_pct``: max and 99th percentile of |TOM_i - truth_i| / ``tom_norm``
    over all axes [%]; ``p99_worst_pct`` the 99th percentile of each state's worst axis;
    ``worst_time`` the worst state's time [s].
    """
    errors = np.abs(tom - truth) / tom_norm
    worst = errors.max(axis=1)
    return {'max_pct': 100.0 * float(errors.max()),
            'p99_pct': 100.0 * float(np.percentile(errors, 99)),
            'p99_worst_pct': 100.0 * float(np.percentile(worst, 99)),
            'worst_time': float(t[int(worst.argmax())])}


def metrics(run: TruthRun, streams: Streams, monitor: MonitorRun) -> dict:
    """
    Compare the monitor's outputs with the truth; return the figures (times in s or ms).

    * ``max_pct``, ``p99_pct``: max and 99th percentile of |TOM_i - truth_i| / TOM_norm [%]
      over all axes and all outputs whose true time is past ``WARMUP`` and before the
      truth's window ends (TOM_min reaches 0, a contact loses contact or lifts);
      ``p99_worst_pct`` the 99th percentile of each output's worst axis; ``worst_time`` [s];
    * ``coverage_pct``: outputs / joint states after ``WARMUP`` (the whole run) [%];
    * ``phi_zero_ms``: when the estimate's φ <= 0 began, relative to the truth's zero
      (negative: earlier) [ms]: the start of the unbroken stretch of outputs with φ <= 0
      that is in effect at the zero, else the first such output after it (an early dip
      that came back above 0 does not count); None if the truth never reaches 0, 'never'
      if the estimate does not;
    * ``false_critical_s``: time the alarm was CRITICAL while the truth's φ was above the
      WARN threshold (each output counts until the next joint state) [s];
    * ``tip_flagged_ms``: how long before a wheel lifted 1 cm the alarm had been CRITICAL
      without a break (negative: CRITICAL only that long after) [ms]; None without a lift,
      'missed' if never CRITICAL;
    * ``predicted_lead_ms``: how long before the truth's zero the predicted margin had been
      <= 0 without a break (negative: only after) [ms]; None if the monitor has no
      predicted margin or the truth no zero, 'never' if it never reaches 0;
      ``predicted_false_s``: time the predicted margin was <= the critical threshold while
      the truth stayed above WARN from then to the horizon ahead [s] (None without one).
    """
    period = 1.0 / streams.model.joint_rate
    times = streams.joint_time
    truth_tom = run.tom[streams.joint_rows]
    truth_phi = truth_tom.min(axis=1) / run.tom_norm
    kept = [k for k, o in enumerate(monitor.outputs) if o is not None]
    start = times[0] + WARMUP
    after = times >= start
    covered = sum(1 for k in np.flatnonzero(after) if monitor.outputs[k] is not None)
    result: dict = {
        'robot': run.robot, 'scenario': run.scenario, 'sensors': streams.model.name,
        'noise_free': streams.model.noise_free,
        'estimator': estimator_name(monitor.settings),
        'joint_states': int(after.sum()), 'outputs': covered,
        'coverage_pct': 100.0 * covered / max(int(after.sum()), 1),
        'problems': monitor.problems,
        't_zero': run.t_zero, 't_lift': run.t_lift,
        'valid_until': min(run.valid_until, run.duration),
        'phi_min_truth': float(truth_phi[times < run.valid_until].min()),
    }
    if not kept:
        result.update(max_pct=None, p99_pct=None, p99_worst_pct=None, worst_time=None,
                      phi_zero_ms=None, false_critical_s=None, tip_flagged_ms=None,
                      predicted_lead_ms=None, predicted_false_s=None, phi_min_estimate=None)
        return result
    index = np.array(kept)
    t = times[index]
    tom = np.array([monitor.outputs[k].result.tom for k in kept], dtype=float)
    phi = np.array([float(monitor.outputs[k].result.margin) for k in kept])
    level = np.array([int(monitor.outputs[k].level) for k in kept])
    window = (t >= start) & (t < run.valid_until)
    if window.any():
        result.update(error_figures(tom[window], truth_tom[index][window], run.tom_norm,
                                    t[window]))
    else:
        result.update(max_pct=None, p99_pct=None, p99_worst_pct=None, worst_time=None)
    result['phi_min_estimate'] = float(phi[t < run.valid_until].min()) \
        if (t < run.valid_until).any() else None
    # φ <= 0 against the truth's zero: the stretch of φ <= 0 in effect at the zero
    result['phi_zero_ms'] = (None if run.t_zero is None
                             else _onset_ms(t, phi <= 0.0, run.t_zero, 'never'))
    # false CRITICAL: each output holds until the next joint state
    held = np.diff(np.append(t, t[-1] + period))
    critical = level == int(AlarmLevel.CRITICAL)
    result['false_critical_s'] = float(held[critical & (truth_phi[index] > run.warn)].sum())
    result['critical_s'] = float(held[critical].sum())
    # tip flagged before the lift: the CRITICAL stretch in effect at the lift
    onset = None if run.t_lift is None else _onset_ms(t, critical, run.t_lift, 'missed')
    result['tip_flagged_ms'] = -onset if isinstance(onset, float) else onset
    # predicted margin (a future output), only if the monitor has one
    predicted = np.array([np.nan if p is None else p
                          for p in (_predicted(monitor.outputs[k]) for k in kept)])
    result['has_predicted_margin'] = bool(np.isfinite(predicted).any())
    horizons = {getattr(getattr(monitor.outputs[k], 'prediction', None), 'horizon', None)
                for k in kept} - {None}
    horizon = float(min(horizons)) if horizons else PREDICTION_HORIZON
    result['prediction_horizon'] = horizon if horizons else None
    if not result['has_predicted_margin']:
        result['predicted_lead_ms'] = result['predicted_false_s'] = None
    else:
        onset = (None if run.t_zero is None
                 else _onset_ms(t, predicted <= 0.0, run.t_zero, 'never'))
        result['predicted_lead_ms'] = -onset if isinstance(onset, float) else onset
        # false prediction: predicted <= critical while the truth stays above WARN over
        # the horizon (the whole run's truth; past its end, its last value)
        ahead = np.minimum(np.searchsorted(times, t + horizon, side='right'), len(times))
        future_min = np.array([truth_phi[k:max(j, k + 1)].min()
                               for k, j in zip(index, ahead)])
        result['predicted_false_s'] = float(
            held[(predicted <= run.critical) & (future_min > run.warn)].sum())
    return result


def imu_rate_bound(run: TruthRun, streams: Streams) -> dict:
    """
    Return what the IMU's rate costs a perfect IMU predicted as the filter predicts.

    The core fed with MuJoCo's true state at each joint state, except the platform's
    acceleration (linear and angular), known only at the IMU's samples, exactly, and
    extrapolated to the joint state's time along the line through the last two (the
    constant-jerk prediction, with no noise to weigh).  ``bound_max_pct``,
    ``bound_p99_pct``: max and 99th percentile of |TOM_i - truth_i| / TOM_norm [%] over the
    window of ``metrics``.  A reference, not a strict bound: at a manoeuvre's onset no
    causal estimator of that IMU knows the new jerk, but a filter that extrapolates a jerk
    smoothed over many samples does better where the truth's acceleration jitters (contact
    chatter; the noise-free tip runs at 200 Hz).  None without two IMU samples before the
    window.
    """
    rows = np.asarray(streams.joint_rows)
    imu_rows = np.asarray(streams.imu_rows)
    t_joint, t_imu = run.time_ns[rows] * 1e-9, run.time_ns[imu_rows] * 1e-9
    times = streams.joint_time
    window = (times >= times[0] + WARMUP) & (times < run.valid_until)
    last = np.searchsorted(t_imu, t_joint, side='right') - 1
    window &= last >= 1
    if len(imu_rows) < 2 or not window.any():
        return {'bound_max_pct': None, 'bound_p99_pct': None}
    rows, last, t_joint = rows[window], last[window], t_joint[window]
    rec = run.recording
    sampled = rec.accel[imu_rows]
    slope = (sampled[last] - sampled[last - 1]) / (t_imu[last] - t_imu[last - 1])[:, None]
    accel = sampled[last] + slope * (t_joint - t_imu[last])[:, None]
    _, evaluator = load_robot(run.robot)
    result = evaluator.evaluate_batch(rec.q[rows], rec.dq[rows], rec.ddq[rows],
                                      rec.twist[rows], accel, rec.gravity[rows])
    errors = np.abs(np.asarray(result.tom) - run.tom[rows]) / run.tom_norm
    return {'bound_max_pct': 100.0 * float(errors.max()),
            'bound_p99_pct': 100.0 * float(np.percentile(errors, 99))}


def score(robot: str, scenario: str, sensors: Union[str, SensorModel] = 'noise_free',
          settings: Optional[MonitorSettings] = None, seed: int = 0) -> dict:
    """
    Score the monitor with ``settings`` on one truth run seen through one sensor model.

    Parameters
    ----------
    robot
        'reference_dual_arm' or 'tiago_dual'.
    scenario
        'arms', 'base', 'tip' or 'slope' (``SCENARIOS``).
    sensors
        A ``sensor_models.SensorModel`` or the name of one ('noise_free', 'realistic',
        'realistic_no_velocity', 'slow').
    settings
        The monitor's settings (default ``monitor_settings(robot)``: the node's defaults,
        IMU used).  Select an estimator with ``monitor_settings(robot, estimator='kalman')``.
    seed
        Seed of the sensor noise.

    Returns
    -------
    dict
        ``metrics``' figures, ``imu_rate_bound``'s, and ``seed``.

    """
    run = truth_run(robot, scenario)
    model = sensor_model(sensors) if isinstance(sensors, str) else sensors
    streams = make_streams(run, model, seed)
    if settings is None:
        settings = monitor_settings(robot)
    result = metrics(run, streams, run_monitor(robot, streams, settings))
    result.update(imu_rate_bound(run, streams))
    result['seed'] = seed
    return result


# -- targets (the issue's) -------------------------------------------------------------------

NOISE_FREE_TARGETS = {'max_pct': 1.0, 'p99_pct': 0.5}
NOISY_TARGETS = {'max_pct': 3.0, 'p99_pct': 1.5}
LEAD_TARGET_MS = 100.0


def check_targets(result: dict) -> Dict[str, bool]:
    """
    Return the issue's targets that apply to one ``score`` result, each met (True) or not.

    Noise-free sensors (no noise, rounding or jitter, whatever the rates): max <= 1 %, p99 <=
    0.5 % of TOM_norm, a margin for every joint
    state, φ <= 0 no later than the truth's zero.  Noisy sensors (every other model): max
    <= 3 %, p99 <= 1.5 %, a margin for every joint state, no CRITICAL while the truth is
    above WARN, the tip flagged (CRITICAL) >= 100 ms before a wheel lifts 1 cm, the predicted
    margin at zero >= 100 ms before the truth (not met without a predicted margin).
    """
    noise_free = result.get('noise_free', result['sensors'] == 'noise_free')
    limits = NOISE_FREE_TARGETS if noise_free else NOISY_TARGETS
    checks: Dict[str, bool] = {}
    for key, limit in limits.items():
        value = result.get(key)
        checks[f'{key[:-4]}<={limit:g}%'] = value is not None and value <= limit
    checks['coverage=100%'] = result.get('coverage_pct', 0.0) >= 100.0 - 1e-9
    if noise_free:
        if result.get('t_zero') is not None:
            late = result.get('phi_zero_ms')
            checks['phi<=0 not late'] = isinstance(late, float) and late <= 0.0
        return checks
    checks['no false CRITICAL'] = result.get('false_critical_s') == 0.0
    if result.get('t_lift') is not None:
        lead = result.get('tip_flagged_ms')
        checks['tip flagged>=100ms'] = isinstance(lead, float) and lead >= LEAD_TARGET_MS
    if result.get('t_zero') is not None:
        lead = result.get('predicted_lead_ms')
        checks['predicted>=100ms'] = isinstance(lead, float) and lead >= LEAD_TARGET_MS
    return checks
