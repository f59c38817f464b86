"""
The monitoring pipeline: timed samples in, margins and alarm transitions out.

Pure Python (numpy + the core); the online node and the replay tool both feed it, so they
give the same numbers on the same data.  Inputs are the arrays of ``conversions``; every
sample is either accepted or rejected with a reason that is counted per source, and a state
is evaluated only when every input it needs is present, fresh and finite.  Otherwise
``problem`` says why and no margin is produced (fail closed).

Timing: all logic uses the messages' stamps.  A joint value is stale when it is older than
``joint_timeout`` relative to the newest joint sample; odometry is stale when its stamp is
more than ``odom_timeout`` away from that sample's.  Samples from one source must have
strictly increasing stamps; after ``TIME_RESET_SAMPLES`` consecutive samples of one source
that are not, time is taken to have jumped back for good (a simulation reset, a looped bag):
that source starts afresh (its filters warm up again) and ``InputStats.time_resets`` counts it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import math
from typing import Dict, Optional, Tuple

import numpy as np
from tosm_monitor.alarms import AlarmLevel, AlarmMonitor, AlarmTransition
from tosm_monitor.conversions import (ImuSample, InputRejected, JointStateSample,
                                      OdometrySample)
from tosm_monitor.estimation import Differentiator, JointMotionEstimator, LowPass
from tosm_monitor.stability import StabilityEvaluator, StabilityResult

__all__ = ['MonitorOutput', 'MonitorSettings', 'PreparedState', 'StabilityMonitor',
           'TIME_RESET_SAMPLES']

TIME_RESET_SAMPLES = 10


@dataclass
class MonitorSettings:
    """
    Estimator, freshness and alarm settings.

    Attributes
    ----------
    cutoff_hz
        Low-pass cut-off of the q̇, q̈ and platform-acceleration estimates [Hz].
    joint_timeout
        Largest age of a joint value relative to the newest joint sample [s].
    odom_timeout
        Largest |stamp difference| between odometry and the joint sample [s].
    max_gap
        A longer interval between two samples of one source restarts its filters [s].
    require_odometry
        If False the platform is taken at rest when no odometry is configured.
    odom_child_frame
        Required Odometry child_frame_id ('' accepts any).
    use_imu
        Use sensor_msgs/Imu samples: their orientation gives the gravity direction in the
        base frame (ground inclination) and their linear acceleration replaces the
        odometry-derived linear platform acceleration.
    imu_timeout
        Largest |stamp difference| between the IMU sample and the joint sample [s].
    imu_frame
        Frame of the IMU in the robot model ('' = the message's header.frame_id).
    warn, critical, hysteresis, min_dwell
        Alarm settings (see ``alarms``) [-, -, -, s].

    """

    cutoff_hz: float = 25.0
    joint_timeout: float = 0.1
    odom_timeout: float = 0.2
    max_gap: float = 0.1
    require_odometry: bool = True
    odom_child_frame: str = ''
    use_imu: bool = False
    imu_timeout: float = 0.1
    imu_frame: str = ''
    warn: float = 0.3
    critical: float = 0.1
    hysteresis: float = 0.02
    min_dwell: float = 0.5


@dataclass(frozen=True)
class MonitorOutput:
    """
    One evaluated state.

    Attributes
    ----------
    stamp
        Stamp of the joint sample it describes [s].
    result
        The core's result.
    level
        Alarm level after this sample.
    transition
        The alarm transition this sample caused, or None.
    joint_age
        Age of the oldest joint value used [s].
    odom_age
        Joint stamp minus odometry stamp [s] (0 without odometry).
    q
        The joint positions evaluated [rad or m].
    stamp_ns
        The joint sample's exact stamp [ns], when it came from a message.

    """

    stamp: float
    result: StabilityResult
    level: AlarmLevel
    transition: Optional[AlarmTransition]
    joint_age: float
    odom_age: float
    q: np.ndarray
    stamp_ns: Optional[int] = None


@dataclass(frozen=True)
class PreparedState:
    """
    One state ready for the core.

    Stamp [s], joint q, q̇, q̈, platform twist and acceleration (None: at rest), gravity
    (None: the robot's default), joint and odometry ages [s], the exact stamp [ns] if known.
    """

    stamp: float
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    twist: Optional[np.ndarray]
    accel: Optional[np.ndarray]
    gravity: Optional[np.ndarray]
    joint_age: float
    odom_age: float
    stamp_ns: Optional[int] = None


@dataclass
class _Source:
    names: Tuple[str, ...]
    message_index: np.ndarray      # position in the message of each monitored joint it has
    state_index: np.ndarray        # their index in the state vector
    estimator: JointMotionEstimator
    last_stamp: Optional[float] = None


@dataclass
class InputStats:
    """Per-source counters: accepted, rejections by reason, last stamp [s], time resets."""

    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    last_stamp: Optional[float] = None
    last_reason: str = ''
    time_resets: int = 0
    backwards_run: int = 0


class StabilityMonitor:
    """
    Turn JointState / Odometry samples into margins and alarm transitions.

    Parameters
    ----------
    evaluator
        The stability core for the robot.
    settings
        Estimator, freshness and alarm settings.

    """

    def __init__(self, evaluator: StabilityEvaluator, settings: MonitorSettings):
        self.evaluator = evaluator
        self.robot = evaluator.robot
        self.settings = settings
        n = self.robot.n_joints
        self._index = {name: k for k, name in enumerate(self.robot.joint_names)}
        self._known = set(self.robot.urdf_joint_names)
        self._q = np.zeros(n)
        self._dq = np.zeros(n)
        self._ddq = np.zeros(n)
        self._joint_stamp = np.full(n, -np.inf)
        self._sources: Dict[str, _Source] = {}
        self._odom_diff = Differentiator(6, settings.cutoff_hz)
        self._odom: Optional[OdometrySample] = None
        self._odom_accel: Optional[np.ndarray] = None
        self.alarm = AlarmMonitor(settings.warn, settings.critical, settings.hysteresis,
                                  settings.min_dwell)
        self.stats: Dict[str, InputStats] = {}
        self.problem: Optional[str] = 'no joint state received yet'
        self.last_output: Optional[MonitorOutput] = None
        self.first_stamp: float = float('nan')
        self._last_rejection: Optional[str] = None
        self._rejections = self._rejections_at_output = 0
        self._imu_filter = LowPass(settings.cutoff_hz)
        self._imu_stamp: Optional[float] = None
        self._imu_gravity: Optional[np.ndarray] = None
        self._imu_accel: Optional[np.ndarray] = None
        self._imu_frames: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
        self._imu_frame_name = ''

    @property
    def joint_positions(self) -> np.ndarray:
        """Return the latest monitored joint positions [rad or m] (a copy)."""
        return self._q.copy()

    # -- inputs --------------------------------------------------------------------------------

    def _reject(self, source: str, error: InputRejected) -> None:
        stats = self.stats.setdefault(source, InputStats())
        stats.rejected[error.reason] += 1
        stats.last_reason = str(error)
        self._last_rejection = f'{source}: {error}'
        self._rejections += 1

    @property
    def recent_rejection(self) -> Optional[str]:
        """Return the last rejected input if it came after the last margin, else None."""
        return self._last_rejection if self._rejections > self._rejections_at_output else None

    def _accept(self, source: str, stamp: float) -> None:
        stats = self.stats.setdefault(source, InputStats())
        stats.accepted += 1
        stats.last_stamp = stamp
        stats.backwards_run = 0

    def _out_of_order(self, source: str, what: str, stamp: float, last: float) -> None:
        """Raise InputRejected, unless time has gone back for good (then return)."""
        stats = self.stats.setdefault(source, InputStats())
        stats.backwards_run += 1
        if stats.backwards_run < TIME_RESET_SAMPLES:
            raise InputRejected('out_of_order', f'{what} stamp {stamp:.6f} not after '
                                f'{last:.6f}')
        stats.time_resets += 1
        stats.backwards_run = 0

    def reject(self, source: str, error: InputRejected) -> None:
        """Count a message that failed conversion (see ``conversions``)."""
        self._reject(source, error)

    def odometry(self, sample: OdometrySample, source: str = 'odom') -> None:
        """
        Feed one odometry sample.

        Rejected (and counted): a child frame other than the configured one, a stamp not after
        the previous one.
        """
        expected = self.settings.odom_child_frame
        try:
            if expected and sample.child_frame_id != expected:
                raise InputRejected('wrong_frame', f'Odometry child_frame_id '
                                    f'{sample.child_frame_id!r} is not {expected!r} '
                                    "(odom_child_frame: '*' accepts any)")
            if self._odom is not None and not sample.stamp > self._odom.stamp:
                self._out_of_order(source, 'Odometry', sample.stamp, self._odom.stamp)
                self._odom = None                      # time went back: start afresh
                self._odom_diff.reset()
            if self._odom is not None:
                if sample.stamp - self._odom.stamp > self.settings.max_gap:
                    self._odom_diff.reset()
                    self._odom_accel = None
        except InputRejected as error:
            self._reject(source, error)
            return
        self._odom_accel = self._odom_diff.update(sample.stamp, sample.twist)
        if self._odom_accel is not None and not np.isfinite(self._odom_accel).all():
            self._odom_diff.reset()                # overflowed: restart the filter
            self._odom_accel = None
        self._odom = sample
        self._accept(source, sample.stamp)

    def _imu_placement(self, frame: str) -> Tuple[np.ndarray, np.ndarray]:
        """Return (R_BI, p_BI) of an IMU frame rigidly attached to the platform."""
        if frame not in self._imu_frames:
            model = self.robot.model
            if not frame or not model.existFrame(frame):
                raise InputRejected('unknown_frame', f'Imu frame {frame!r} is not in the robot '
                                    'model')
            placed = model.frames[model.getFrameId(frame)]
            if placed.parentJoint != 1:
                raise InputRejected('unknown_frame', f'Imu frame {frame!r} is not rigidly '
                                    'attached to the platform')
            self._imu_frames[frame] = (np.array(placed.placement.rotation),
                                       np.array(placed.placement.translation))
        return self._imu_frames[frame]

    def imu(self, sample: ImuSample, source: str = 'imu') -> None:
        """
        Feed one IMU sample (used only with ``settings.use_imu``).

        With orientation q_WI (REP-145: relative to a z-up, gravity-aligned frame), the
        gravity in the base frame is g_B = R_BI R_WI^T (0, 0, -|g|); the measured specific
        force f_I gives the IMU point's acceleration a_B = R_BI f_I + g_B, low-passed.
        Rejected: unknown frame, stamp not after the previous one.
        """
        try:
            frame = self.settings.imu_frame or sample.frame_id
            rotation, _ = self._imu_placement(frame)
            if self._imu_stamp is not None and not sample.stamp > self._imu_stamp:
                self._out_of_order(source, 'Imu', sample.stamp, self._imu_stamp)
                self._imu_stamp = None                 # time went back: start afresh
                self._imu_filter.reset()
        except InputRejected as error:
            self._reject(source, error)
            return
        g = float(np.linalg.norm(self.evaluator.default_gravity))
        if sample.orientation is not None:
            x, y, z, w = sample.orientation
            # Third row of R_WI = the world z axis in IMU coordinates.
            world_z = np.array([2 * (x * z - w * y), 2 * (y * z + w * x),
                                1 - 2 * (x * x + y * y)])
            gravity = rotation @ (-g * world_z)
        else:
            gravity = self.evaluator.default_gravity
        if self._imu_stamp is not None and sample.stamp - self._imu_stamp > self.settings.max_gap:
            self._imu_filter.reset()
        self._imu_accel = self._imu_filter.update(
            sample.stamp, rotation @ sample.linear_acceleration + gravity)
        self._imu_gravity = np.array(gravity)
        self._imu_stamp = sample.stamp
        self._imu_frame_name = frame
        self._accept(source, sample.stamp)

    def _source_for(self, source: str, sample: JointStateSample) -> _Source:
        current = self._sources.get(source)
        if current is not None and current.names == sample.names:
            return current
        unknown = [name for name in sample.names if name not in self._known]
        if unknown:
            raise InputRejected('unknown_joint', f'JointState names joints that are not in '
                                f'the robot model: {unknown}')
        pairs = [(k, self._index[name]) for k, name in enumerate(sample.names)
                 if name in self._index]
        if not pairs:
            raise InputRejected('no_monitored_joints', 'JointState has none of the monitored '
                                'joints')
        message_index, state_index = (np.array(column, dtype=int) for column in zip(*pairs))
        created = _Source(sample.names, message_index, state_index,
                          JointMotionEstimator(len(pairs), self.settings.cutoff_hz,
                                               self.settings.max_gap),
                          current.last_stamp if current else None)
        self._sources[source] = created
        return created

    def joint_state(self, sample: JointStateSample, source: str = 'joint_states'
                    ) -> Optional[MonitorOutput]:
        """
        Feed one joint-state sample; return the evaluated state when one can be given.

        Returns None, with ``problem`` set, while joints are missing or stale, the filters
        warm up, odometry is missing or stale; also when the sample is rejected (counted in
        ``stats``: unknown joints, no monitored joint, stamp not after the previous one).
        """
        prepared = self.prepare(sample, source)
        if prepared is None:
            return None
        try:
            result = self.evaluator.evaluate(prepared.q, prepared.dq, prepared.ddq,
                                             prepared.twist, prepared.accel, prepared.gravity)
        except ValueError as error:
            self.problem = f'no margin: {error}'
            return None
        return self.finish(prepared, result)

    def prepare(self, sample: JointStateSample, source: str = 'joint_states'
                ) -> Optional[PreparedState]:
        """
        Do everything ``joint_state`` does up to the core's evaluation; return its input.

        The replay tool collects these and evaluates them in one batch, then calls
        ``finish`` on each in order: the same numbers as ``joint_state``.
        """
        try:
            src = self._source_for(source, sample)
            if src.last_stamp is not None and not sample.stamp > src.last_stamp:
                self._out_of_order(source, 'JointState', sample.stamp, src.last_stamp)
                src.estimator.reset()                 # time went back: start afresh
                src.last_stamp = None
                self._joint_stamp[src.state_index] = -np.inf
        except InputRejected as error:
            self._reject(source, error)
            return None
        self._accept(source, sample.stamp)
        if math.isnan(self.first_stamp):
            self.first_stamp = sample.stamp        # the first accepted joint sample [s]
        src.last_stamp = sample.stamp
        q = sample.positions[src.message_index]
        dq = None if sample.velocities is None else sample.velocities[src.message_index]
        motion = src.estimator.update(sample.stamp, q, dq)
        self._q[src.state_index] = q
        if motion is None:
            self._joint_stamp[src.state_index] = -np.inf
            self.problem = f'joint filters of {source!r} warming up'
            return None
        self._dq[src.state_index], self._ddq[src.state_index] = motion
        self._joint_stamp[src.state_index] = sample.stamp
        return self._prepare_state(sample.stamp, sample.stamp_ns)

    def finish(self, prepared: PreparedState, result: StabilityResult
               ) -> Optional[MonitorOutput]:
        """Run the alarm on an evaluated state and record it (see ``prepare``)."""
        if not bool(result.valid):
            self.problem = 'no margin: non-finite state'
            return None
        transition = self.alarm.update(prepared.stamp, float(result.margin))
        self.problem = None
        self._rejections_at_output = self._rejections
        output = MonitorOutput(prepared.stamp, result, self.alarm.level, transition,
                               prepared.joint_age, prepared.odom_age, prepared.q,
                               prepared.stamp_ns)
        self.last_output = output
        return output

    # -- evaluation ----------------------------------------------------------------------------

    def _prepare_state(self, stamp: float, stamp_ns: Optional[int] = None
                       ) -> Optional[PreparedState]:
        settings = self.settings
        oldest = float(self._joint_stamp.min())
        if stamp - oldest > settings.joint_timeout:
            names = [self.robot.joint_names[k] for k in
                     np.flatnonzero(stamp - self._joint_stamp > settings.joint_timeout)]
            never = not np.isfinite(oldest)
            self.problem = (f"{'missing' if never else 'stale'} joints: {names[:6]}"
                            f"{' …' if len(names) > 6 else ''}")
            return None
        twist = accel = None
        odom_age = 0.0
        if self._odom is not None or settings.require_odometry:
            if self._odom is None:
                self.problem = 'no odometry received yet'
                return None
            odom_age = stamp - self._odom.stamp
            if abs(odom_age) > settings.odom_timeout:
                self.problem = (f'odometry stale: {odom_age:.3f} s from the joint state '
                                f'(timeout {settings.odom_timeout:.3f} s)')
                return None
            if self._odom_accel is None:
                self.problem = 'odometry filter warming up'
                return None
            twist, accel = self._odom.twist, self._odom_accel
        gravity = None
        if settings.use_imu:
            if self._imu_stamp is None:
                self.problem = 'no IMU sample received yet'
                return None
            if abs(stamp - self._imu_stamp) > settings.imu_timeout:
                self.problem = (f'IMU stale: {stamp - self._imu_stamp:.3f} s from the joint '
                                f'state (timeout {settings.imu_timeout:.3f} s)')
                return None
            gravity = self._imu_gravity
            accel = self._imu_platform_accel(twist, accel)
        return PreparedState(stamp, self._q.copy(), self._dq.copy(), self._ddq.copy(), twist,
                             accel, gravity, stamp - oldest, odom_age, stamp_ns)

    def _imu_platform_accel(self, twist: Optional[np.ndarray],
                            accel: Optional[np.ndarray]) -> np.ndarray:
        """
        Return the platform acceleration with its linear part from the IMU.

        a_O = a_IMU - α × r - ω × (ω × r) moves the IMU point's acceleration to the base
        origin (r = IMU position in B; ω, α from odometry, 0 without), and Pinocchio's
        spatial acceleration is a_O - ω × v.
        """
        twist = np.zeros(6) if twist is None else twist
        out = np.zeros(6) if accel is None else np.array(accel, dtype=float)
        _, r = self._imu_placement(self._imu_frame_name)
        v, omega, alpha = twist[:3], twist[3:], out[3:]
        origin = self._imu_accel - np.cross(alpha, r) - np.cross(omega, np.cross(omega, r))
        out[:3] = origin - np.cross(omega, v)
        return out
