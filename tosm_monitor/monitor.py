"""
The monitoring pipeline: timed samples in, margins and alarm transitions out.

Pure Python (numpy + the core); the online node and the replay tool both feed it, so they
give the same numbers on the same data.  Inputs are the arrays of ``conversions``; every
sample is either accepted or rejected with a reason that is counted per source, and a state
is evaluated only when every input it needs is present, fresh and finite.  Otherwise
``problem`` says why and no margin is produced (fail closed).

Timing: all logic uses the messages' stamps; filter intervals, the ``max_gap`` rule and stamp
order use them in exact integer nanoseconds.  A joint value is stale
when its stamp is more than ``joint_timeout`` away from the newest joint sample's (older, or
ahead after time went back); odometry and IMU are stale when their stamps are more than
``odom_timeout`` / ``imu_timeout`` away from that sample's.  Samples from one source must have
strictly increasing stamps; after ``TIME_RESET_SAMPLES`` consecutive samples of one source
that are not, time is taken to have jumped back for good (a simulation reset, a looped bag):
that source starts afresh (its filters warm up again) and ``InputStats.time_resets`` counts it.
"""

from __future__ import annotations

from array import array
from bisect import bisect_left, bisect_right
from collections import Counter, deque, OrderedDict
from dataclasses import dataclass, field
import math
from typing import Deque, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.alarms import AlarmLevel, AlarmMonitor, AlarmTransition
from tosm_monitor.conversions import ImuSample, InputRejected, JointStateSample, OdometrySample
from tosm_monitor.core.prediction import extrapolate, time_to_critical as _time_to_critical
from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult
from tosm_monitor.estimation import (Differentiator, JointMotionEstimator, JointNoise,
                                     KalmanJointEstimator, LowPass, RowBuffer)
from tosm_monitor.estimation import imm_kernels
from tosm_monitor.estimation.base_motion import (PlatformEstimator, PlatformNoise, SamplePeriod,
                                                 VIBRATION_FACTOR)

__all__ = ['DeferredOverflow', 'LockedMotion', 'MonitorOutput', 'MonitorSettings',
           'PreparedBatch',
           'PreparedState', 'ScoredSeries', 'StabilityMonitor', 'TIME_RESET_SAMPLES',
           'series_from_outputs']

TIME_RESET_SAMPLES = 10
SMOOTHER_LOOKAHEAD = 20.0
"""[s] Deferred smoother: the states of the newest this-long of the joint samples wait for the
next ``resolve``, whose backward pass starts that much later.  The RTS gains contract what a
state has not yet seen (per second: by ~e⁻⁶⁰ for the joints at 500 Hz, by ~4.5× for the
platform's cruising model with an IMU, measured), so each state equals the whole-recording
smoother's to ~1e-13, and the memory is bounded by the lookahead and the chunk.  The time is
the joint samples' progress (``_smoother_cut``), not their stamps."""


_NS = 1e-9      # the filters' time unit: integer nanoseconds, whose differences are exact


def _nanoseconds(stamp: float, stamp_ns: Optional[int]) -> int:
    """Return a sample's exact stamp [ns] (from its float stamp if it was made without)."""
    return stamp_ns if stamp_ns is not None else round(stamp * 1e9)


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
    locked_joint_tolerance
        A joint that the model locks but a JointState reports is reported when its deviation
        from the lock value could change a tip-over moment by more than this fraction of
        TOM_norm [-] (``LockedMotion``; the bound is ``LockedJoint.sensitivity``).
    joint_limit_tolerance, prismatic_limit_tolerance
        A JointState position beyond its joint's URDF limits by more than this [rad, m] is
        rejected (``limit_exceeded``): a fault (an overflow, degrees sent as radians), not a
        pose.  Half a turn by default: URDF limits are not always the robot's (the bundled
        TIAGo++'s home posture is 0.16 rad beyond its URDF's ``arm_*_2_joint`` limit).
    estimator
        'kalman' (``estimation.kalman``) or 'lowpass' (``estimation.lowpass``, R9).
    joint_resolution, prismatic_resolution
        Encoder resolution of revolute [rad] and prismatic [m] joints (Kalman filter).
    joint_velocity_noise, prismatic_velocity_noise
        σ of measured joint velocities [rad/s, m/s] (Kalman filter).
    joint_snap_psd, prismatic_snap_psd
        Process noise: spectral density of the snap [rad²/s⁷, m²/s⁷] (Kalman filter).
    joint_clock
        'estimated' (the publisher's sampling clock behind jittered stamps) or 'stamps'.
    clock_gain
        Gain of the sampling-clock tracker [-].
    kalman_warmup
        Time from a filter's first sample to its first estimate [s].
    joint_noise_window
        Residuals over which the joints' position noise is measured (``kalman.PositionNoise``;
        the filter weighs the positions by it, never above the configured; 0: never).
    platform
        Noise and tuning of the platform filter (Kalman estimator; ``PlatformNoise``).
    prediction_horizon
        Kalman estimator: the horizon of the predicted margin [s] (0: none; R9p).
    smoother
        Deferred mode, Kalman estimator: the Rauch-Tung-Striebel smoother instead of the
        filter (non-causal: post-analysis only, not what the node computes; each
        ``resolve`` but the final one holds back the newest ``SMOOTHER_LOOKAHEAD``).
    rate_timeouts
        Kalman estimator: odometry and IMU are judged against their own rates — stale when
        older than max(timeout, this many of their periods); a gap over max(max_gap, this
        many periods) restarts the platform filter [-].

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
    locked_joint_tolerance: float = 0.005
    joint_limit_tolerance: float = math.pi
    prismatic_limit_tolerance: float = 0.1
    estimator: str = 'kalman'
    joint_resolution: float = 2.0 * math.pi / 2 ** 19
    prismatic_resolution: float = 1e-6
    joint_velocity_noise: float = 0.01
    prismatic_velocity_noise: float = 0.001
    joint_snap_psd: float = 1e4
    prismatic_snap_psd: float = 1e2
    joint_clock: str = 'estimated'
    clock_gain: float = 0.02
    kalman_warmup: float = 0.0
    joint_noise_window: int = 32
    platform: PlatformNoise = field(default_factory=PlatformNoise)
    rate_timeouts: float = 2.5
    prediction_horizon: float = 0.2
    smoother: bool = False

    def joint_noise(self, prismatic: bool) -> JointNoise:
        """Return the Kalman filter's noise model of a revolute or prismatic joint."""
        if prismatic:
            return JointNoise(self.prismatic_resolution, self.prismatic_velocity_noise,
                              self.prismatic_snap_psd)
        return JointNoise(self.joint_resolution, self.joint_velocity_noise, self.joint_snap_psd)

    @property
    def platform_backend(self) -> str:
        """Return the arithmetic of the Kalman platform filter (``imm_kernels.choose``)."""
        return imm_kernels.choose(self.use_imu)


@dataclass
class LockedMotion:
    """
    A joint the model holds locked that the data move: the model's assumption is wrong.

    Attributes
    ----------
    joint
        Joint name.
    lock_value
        The value the model holds it at [rad or m].
    tolerance
        The deviation allowed before it is reported [rad or m]: ``locked_joint_tolerance``
        × TOM_norm / its sensitivity.
    max_deviation
        Largest |recorded − lock value| seen [rad or m] (angles wrapped to [-π, π)).
    samples
        Joint states in which it was beyond the tolerance.
    first_stamp, last_stamp
        Stamps of the first and last such joint state [s].
    last_deviation
        The latest such deviation, signed [rad or m].
    moment_bound
        max_deviation × sensitivity: how much a TOM_i could be off [N·m] (static bound).
    unit
        'rad' or 'm'.
    current
        The latest joint state that reported it had it beyond the tolerance.

    """

    joint: str
    lock_value: float
    tolerance: float
    unit: str = 'rad'
    max_deviation: float = 0.0
    samples: int = 0
    first_stamp: float = float('nan')
    last_stamp: float = float('nan')
    last_deviation: float = 0.0
    moment_bound: float = 0.0
    current: bool = True


@dataclass(frozen=True)
class _LockedLayout:
    """Where the reported locked joints of one joint set are, and their limits."""

    message_index: np.ndarray
    values: np.ndarray
    angular: np.ndarray
    tolerance: np.ndarray
    sensitivity: np.ndarray
    names: Tuple[str, ...]


@dataclass(frozen=True)
class Prediction:
    """
    The margin ``horizon`` ahead (README R9p).

    Attributes
    ----------
    horizon
        [s].
    result
        The core's result for the extrapolated state.
    time_to_critical
        Time until φ reaches the critical threshold [s] (inf: not approaching it).

    """

    horizon: float
    result: StabilityResult
    time_to_critical: float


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
    prediction
        The predicted margin (Kalman estimator), or None.
    state
        The state evaluated (online monitor), or None (a replay's series).

    """

    stamp: float
    result: StabilityResult
    level: AlarmLevel
    transition: Optional[AlarmTransition]
    joint_age: float
    odom_age: float
    q: np.ndarray
    stamp_ns: Optional[int] = None
    prediction: Optional[Prediction] = None
    state: Optional['PreparedState'] = None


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
    dddq: Optional[np.ndarray] = None     # joint jerks (Kalman) [rad/s³ or m/s³]
    jerk: Optional[np.ndarray] = None     # platform jerk (Kalman), (6,)


@dataclass
class _JointFilter:
    """The estimator of one joint set on one topic, and where its joints go."""

    names: Tuple[str, ...]
    measured: bool                  # velocities measured (JointState.velocity) or estimated
    message_index: Optional[np.ndarray]   # monitored joints' places in the message (None: all)
    state_index: np.ndarray        # their index in the state vector
    estimator: 'JointMotionEstimator | KalmanJointEstimator'
    covers_all: bool               # it has every monitored joint
    last_ns: Optional[int] = None  # its last sample [ns], for the gap rule
    rows: List[int] = field(default_factory=list)   # deferred: sample id of each row
    locked: Optional[_LockedLayout] = None   # locked joints the messages report
    gated: int = 0                 # its estimator's velocity rejections already counted
    # its joints' limits less the tolerance [rad or m], as lists (``_within``)
    limits: Tuple[List[float], List[float]] = ([], [])


@dataclass
class _Topic:
    """One JointState topic: its stamp order and its filters, newest used last."""

    last_stamp: Optional[float] = None
    last_ns: Optional[int] = None
    filters: 'OrderedDict[Tuple[Tuple[str, ...], bool], _JointFilter]' = field(
        default_factory=OrderedDict)
    last_filter: Optional[_JointFilter] = None      # the most recently used one


def _within(q: List[float], low: List[float], high: List[float]) -> bool:
    """
    Return True if every q_i is within [low_i, high_i] (NaN compares False, as in numpy).

    On Python floats: for a joint set's few values ~3× cheaper than numpy's comparisons
    (the conversions have rejected non-finite positions before).
    """
    for value, lower, upper in zip(q, low, high):
        if value < lower or value > upper:
            return False
    return True


def _first_at(topic: _Topic, names: Tuple[str, ...], measured: bool, ns: int) -> bool:
    """
    Return True if a joint set's sample at ``ns`` is its first there (stamp order allows it).

    Per-arm publishers on one topic may stamp their messages of one cycle alike (one clock
    read per control cycle): equal stamps are in order across joint sets, each of which must
    still move forward (with velocities or without: one joint set).
    """
    for key in ((names, measured), (names, not measured)):
        existing = topic.filters.get(key)
        if existing is not None and existing.last_ns is not None and existing.last_ns >= ns:
            return False
    return True


@dataclass
class PreparedBatch:
    """
    The deferred states (see ``StabilityMonitor.resolve``), as (N, ·) arrays.

    Stamps [s] and [ns] (None entries when not from messages), q, q̇, q̈, platform twist and
    acceleration (zeros without odometry), gravity (None: the robot's default), joint and
    odometry ages [s].
    """

    stamp: np.ndarray
    stamp_ns: List[Optional[int]]
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    twist: np.ndarray
    accel: np.ndarray
    gravity: Optional[np.ndarray]
    joint_age: np.ndarray
    odom_age: np.ndarray
    dddq: Optional[np.ndarray] = None    # Kalman: joint and platform jerks
    jerk: Optional[np.ndarray] = None

    def __len__(self) -> int:
        """Return the number of states."""
        return len(self.stamp)

    def select(self, rows: np.ndarray) -> 'PreparedBatch':
        """Return the states ``rows`` (indices) as a batch."""
        def pick(array):
            return None if array is None or array.ndim < 2 else array[rows]
        gravity = self.gravity
        if gravity is not None and gravity.ndim == 2:
            gravity = gravity[rows]
        return PreparedBatch(self.stamp[rows], [self.stamp_ns[k] for k in rows.tolist()],
                             self.q[rows], self.dq[rows], self.ddq[rows], self.twist[rows],
                             self.accel[rows], gravity, self.joint_age[rows],
                             self.odom_age[rows], pick(self.dddq), pick(self.jerk))


@dataclass
class ScoredSeries:
    """
    The evaluated states of a whole recording, as arrays (the replay tool's output).

    Attributes
    ----------
    stamp, stamp_ns
        (M,) joint-sample stamps [s] and exact stamps [ns] (None where unknown).
    result
        The core's batch result, M rows.
    level
        (M,) alarm level after each state (``AlarmLevel`` values).
    transitions
        Every alarm transition, in order.
    joint_age, odom_age
        (M,) as ``MonitorOutput`` [s].
    q
        (M, n) joint positions evaluated [rad or m].
    predicted
        The core's result for the predicted states (Kalman estimator), or None.
    time_to_critical
        (M,) [s], or None.
    horizon
        Prediction horizon [s] (0: none).
    states
        The evaluated states, M rows (deferred mode), or None.
    limits
        (M, K) the acceleration limits (``acceleration_limits.summary_batch``) when the
        replay was asked for them (``--limits``), or None.

    """

    stamp: np.ndarray
    stamp_ns: List[Optional[int]]
    result: StabilityResult
    level: np.ndarray
    transitions: List[AlarmTransition]
    joint_age: np.ndarray
    odom_age: np.ndarray
    q: np.ndarray
    predicted: Optional[StabilityResult] = None
    time_to_critical: Optional[np.ndarray] = None
    horizon: float = 0.0
    states: Optional['PreparedBatch'] = None
    limits: Optional[np.ndarray] = None

    def __len__(self) -> int:
        """Return the number of evaluated states."""
        return len(self.stamp)

    def output(self, k: int) -> MonitorOutput:
        """Return state ``k`` as the online monitor's ``MonitorOutput`` (no transition)."""
        prediction = None
        if self.predicted is not None:
            prediction = Prediction(self.horizon, self.predicted.row(k),
                                    float(self.time_to_critical[k]))
        return MonitorOutput(float(self.stamp[k]), self.result.row(k),
                             AlarmLevel(int(self.level[k])), None,
                             float(self.joint_age[k]), float(self.odom_age[k]), self.q[k],
                             self.stamp_ns[k], prediction)


def series_from_outputs(outputs: List[MonitorOutput], n_joints: int, n_axes: int
                        ) -> ScoredSeries:
    """Stack online outputs (``StabilityMonitor.joint_state``) into a ``ScoredSeries``."""
    def stacked(results: List[StabilityResult]) -> StabilityResult:
        def column(name: str, shape: Tuple[int, ...]) -> np.ndarray:
            values = [getattr(r, name) for r in results]
            return np.array(values).reshape((len(values),) + shape)

        return StabilityResult(
            column('tom', (n_axes,)), column('margins', (n_axes,)), column('margin', ()),
            column('critical_axis', ()).astype(int), column('critical_edge', (2, 3)),
            column('contact_wrench', (6,)), column('zmp', (3,)), column('zmp_distance', ()),
            column('valid', ()).astype(bool))

    result = stacked([o.result for o in outputs])
    predicted = time_left = None
    horizon = 0.0
    if outputs and all(o.prediction is not None for o in outputs):
        predicted = stacked([o.prediction.result for o in outputs])
        time_left = np.array([o.prediction.time_to_critical for o in outputs], dtype=float)
        horizon = outputs[0].prediction.horizon
    return ScoredSeries(np.array([o.stamp for o in outputs], dtype=float),
                        [o.stamp_ns for o in outputs], result,
                        np.array([int(o.level) for o in outputs], dtype=np.int64),
                        [o.transition for o in outputs if o.transition is not None],
                        np.array([o.joint_age for o in outputs], dtype=float),
                        np.array([o.odom_age for o in outputs], dtype=float),
                        np.array([o.q for o in outputs], dtype=float).reshape(-1, n_joints),
                        predicted, time_left, horizon, _stacked_states(outputs, n_joints))


def _stacked_states(outputs: List[MonitorOutput], n_joints: int) -> Optional[PreparedBatch]:
    """Return the outputs' states as a batch (None unless every one has its state)."""
    states = [o.state for o in outputs]
    if not states or any(s is None for s in states):
        return None
    gravities = [s.gravity for s in states]
    if all(g is None for g in gravities):
        gravity = None
    elif any(g is None for g in gravities):
        return None                        # mixed: no batch gravity says it
    else:
        gravity = np.array(gravities, dtype=float)

    def rows(name: str, width: int) -> np.ndarray:
        return np.array([np.zeros(width) if getattr(s, name) is None else getattr(s, name)
                         for s in states], dtype=float).reshape(-1, width)
    return PreparedBatch(np.array([s.stamp for s in states], dtype=float),
                         [s.stamp_ns for s in states], rows('q', n_joints),
                         rows('dq', n_joints), rows('ddq', n_joints), rows('twist', 6),
                         rows('accel', 6), gravity,
                         np.array([s.joint_age for s in states], dtype=float),
                         np.array([s.odom_age for s in states], dtype=float))


class DeferredOverflow(ArithmeticError):
    """
    A deferred filter gave a non-finite estimate: replay the recording with ``deferred=False``.

    Finite inputs whose differences overflow (e.g. velocities of ±1e308): the online mode
    restarts the filter where that happens, which the one-pass scan cannot reproduce.
    """


@dataclass
class InputStats:
    """Per-source counters: accepted, rejections by reason, last stamp [s], time resets."""

    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    last_stamp: Optional[float] = None
    last_reason: str = ''
    time_resets: int = 0
    backwards_run: int = 0
    velocities_unused: int = 0     # measured joint velocities the Kalman filter did not use


_SNAPSHOT = PlatformEstimator.SNAPSHOT_SIZE
IMU_VIBRATION_FACTOR = VIBRATION_FACTOR   # measured IMU σ over the configured one: vibration
ODOMETRY_LOST = 10            # odometry silent this many timeouts: the IMU restarts the filter
PLATFORM_HISTORY = 1024        # platform measurements kept (~4 s of 50 Hz odometry + 200 Hz IMU)


@dataclass
class _Resolved:
    """
    What ``StabilityMonitor.resolve`` carries from one call to the next (deferred mode).

    Rows are numbered from the first ever recorded; each field names the first row of its
    kind that the next call resolves (platform: the first snapshot still kept).
    """

    joints: np.ndarray          # (4, n): q, q̇, q̈, q⃛ of each joint's latest sample resolved
    calls: int = 0
    sample: int = 0             # joint samples
    platform: int = 0           # Kalman platform filter snapshots
    odom: int = 0               # low-pass odometry rows
    odometry: Tuple[np.ndarray, np.ndarray] = field(      # its last (twist, rate)
        default_factory=lambda: (np.zeros(6), np.zeros(6)))
    imu: int = 0                # low-pass IMU rows
    imu_output: np.ndarray = field(default_factory=lambda: np.zeros(3))    # its last row
    imu_listed: int = 0         # the row of the monitor's first IMU gravity and position


class _PlatformEntry(NamedTuple):
    """The platform filter after one measurement (Kalman), for the joint states before the next."""

    ns: int                            # the measurement's stamp [ns]
    odom_stamp: Optional[float]        # the latest odometry's stamp then [s]
    ready: bool                        # the filter was warmed up
    imu_stamp: Optional[float]         # the latest IMU sample's stamp then [s]
    gravity: Optional[np.ndarray]      # the gravity in B then [m/s²]
    state: object                      # deferred: its row; online: ``saved()``


class StabilityMonitor:
    """
    Turn JointState / Odometry samples into margins and alarm transitions.

    Two modes run the same bookkeeping (acceptance, stamp order, restarts, freshness).
    Online (``deferred=False``): ``joint_state`` returns each margin as its sample arrives.
    Deferred (the replay tool): ``record_joint_state`` only records each state that would
    be evaluated; ``resolve`` then runs every filter over the whole recording at once and
    ``finish_batch`` runs the alarm over the core's batch result.

    Joint filters: one per (topic, set and order of names, measured velocities or not), so
    two publishers with different joints on one topic keep their own filters (at most
    ``FILTERS_PER_TOPIC``, least recently used dropped).  Stamp order is per topic.

    Parameters
    ----------
    evaluator
        The stability core for the robot.
    settings
        Estimator, freshness and alarm settings.
    deferred
        Record states for ``resolve`` instead of evaluating them one by one.

    """

    FILTERS_PER_TOPIC = 8

    def __init__(self, evaluator: StabilityEvaluator, settings: MonitorSettings,
                 deferred: bool = False):
        self.evaluator = evaluator
        self.robot = evaluator.robot
        self.settings = settings
        self.deferred = deferred
        n = self.robot.n_joints
        self._index = {name: k for k, name in enumerate(self.robot.joint_names)}
        lower, upper = self.robot.position_limits
        tolerance = np.where(self.robot.prismatic, settings.prismatic_limit_tolerance,
                             settings.joint_limit_tolerance)
        self._q_low, self._q_high = lower - tolerance, upper + tolerance
        self._known = set(self.robot.urdf_joint_names)
        allowed = settings.locked_joint_tolerance * evaluator.tom_norm     # [N·m]
        self._lockable = {joint.name: (joint, allowed / joint.sensitivity)
                          for joint in self.robot.locked_joints if joint.sensitivity > 0.0}
        self.locked_motion: Dict[str, LockedMotion] = {}
        self.velocities_unused = 0      # measured velocities not used (Kalman; all sources)
        self._layouts: Dict[Tuple[str, ...], Tuple[np.ndarray, np.ndarray]] = {}
        self._q = np.zeros(n)
        self._dq = np.zeros(n)
        self._ddq = np.zeros(n)
        self._dddq = np.zeros(n)
        self._joint_stamp = np.full(n, -np.inf)
        self._all_fresh = False       # the last joint sample set every joint's stamp
        self._topics: Dict[str, _Topic] = {}
        self._max_gap_ns = round(settings.max_gap * 1e9)
        self._odom_diff = Differentiator(6, settings.cutoff_hz, _NS)
        self._odom: Optional[OdometrySample] = None
        self._odom_ns = 0
        self._odom_accel: Optional[np.ndarray] = None
        self._odom_ready = False
        self.alarm = AlarmMonitor(settings.warn, settings.critical, settings.hysteresis,
                                  settings.min_dwell)
        self.stats: Dict[str, InputStats] = {}
        self.problem: Optional[str] = 'no joint state received yet'
        self.last_output: Optional[MonitorOutput] = None
        self.first_stamp: float = float('nan')
        self._last_rejection: Optional[str] = None
        self.last_rejection_reason = ''     # the InputRejected.reason of the last rejection
        self._rejections = self._rejections_at_output = 0
        self._imu_filter = LowPass(settings.cutoff_hz, _NS)
        self._imu_stamp: Optional[float] = None
        self._imu_ns = 0
        self._imu_gravity: Optional[np.ndarray] = None
        self._imu_accel: Optional[np.ndarray] = None
        self._imu_frames: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
        self._gravity_norm = float(np.linalg.norm(evaluator.default_gravity))   # |g| [m/s²]
        self._platform: Optional[PlatformEstimator] = None
        if settings.estimator == 'kalman':
            self._platform = PlatformEstimator(settings.platform, evaluator.default_gravity,
                                               settings.kalman_warmup,
                                               settings.platform_backend)
        self._periods = {'odom': SamplePeriod(), 'imu': SamplePeriod()}
        self._platform_rows = RowBuffer(   # deferred: the filter after each sample
            _SNAPSHOT + (PlatformEstimator.COVARIANCE_SIZE if settings.smoother else 0))
        self._platform_jerk = np.zeros(6)
        # Kalman: the platform filter after each of its latest measurements, by stamp
        self._platform_log: Deque[_PlatformEntry] = deque(maxlen=PLATFORM_HISTORY)
        # Deferred mode: every joint filter made, the joint-sample count, the current
        # owner (sample id) of each joint's value, and per recorded state its columns.
        self._filters_made: List[_JointFilter] = []
        self._samples = 0
        self._owner = np.zeros(n, dtype=np.int64)
        self._odom_row = self._imu_row = self._entry_row = -1
        self._odom_rows = 0
        self._imu_gravities: List[np.ndarray] = []
        self._imu_positions: List[np.ndarray] = []
        self._imu_position = np.zeros(3)
        # (stamp, stamp_ns, odom row, IMU row, joint age, odometry age) per state
        self._states: List[tuple] = []
        self._owners = RowBuffer(n, np.int64)
        # Deferred smoother: the progress [ns] at each joint sample and the sample of each
        # state not yet resolved (``_smoother_cut``)
        self._smoothing = deferred and settings.smoother and settings.estimator == 'kalman'
        self._progress = 0
        self._progress_ns: Optional[int] = None      # the stamp of the latest joint sample
        self._sample_progress = array('q')
        self._state_samples = array('q')
        self._recorded_last = False      # the last joint sample gave a state
        self._resolved = _Resolved(np.zeros((4, n)))   # what resolve() carries on

    @property
    def samples_recorded(self) -> int:
        """Return how many joint samples the deferred monitor has recorded."""
        return self._samples

    @property
    def samples_resolved(self) -> int:
        """Return how many of them ``resolve`` has given (the smoother holds the newest)."""
        return self._resolved.sample

    @property
    def joint_positions(self) -> np.ndarray:
        """Return the latest monitored joint positions [rad or m] (a copy; online mode)."""
        return self._q.copy()

    # -- inputs --------------------------------------------------------------------------------

    def _reject(self, source: str, error: InputRejected) -> None:
        stats = self.stats.setdefault(source, InputStats())
        stats.rejected[error.reason] += 1
        stats.last_reason = str(error)
        self._last_rejection = f'{source}: {error}'
        self.last_rejection_reason = error.reason
        self._rejections += 1

    @property
    def rejection_count(self) -> int:
        """Return how many inputs have been rejected so far."""
        return self._rejections

    @property
    def recent_rejection(self) -> Optional[str]:
        """Return the last rejected input if it came after the last margin, else None."""
        return self._last_rejection if self._rejections > self._rejections_at_output else None

    def _accept(self, source: str, stamp: float) -> None:
        stats = self.stats.get(source)
        if stats is None:
            stats = self.stats[source] = InputStats()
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

    def imu_noise(self) -> Optional[Dict[str, float]]:
        """
        Return the IMU's noise as its samples show it, beside the configured (Kalman; or None).

        σ of the accelerometer [m/s²] and gyro [rad/s] from their second differences (what
        the filter weighs the IMU by, down to 1% of the configured σ); ``vibration`` is True
        when either exceeds ``IMU_VIBRATION_FACTOR`` times its configured σ: the mount
        vibrates, and the margins follow what the IMU measures (see README R9k, tuning).
        """
        if self._platform is None:
            return None
        accel, gyro = self._platform.measured_noise()
        if accel is None and gyro is None:
            return None
        noise = self.settings.platform
        report = {'accel_sigma': accel, 'accel_configured': noise.accel,
                  'gyro_sigma': gyro, 'gyro_configured': noise.gyro}
        report['vibration'] = bool(
            (accel is not None and accel > IMU_VIBRATION_FACTOR * noise.accel)
            or (gyro is not None and gyro > IMU_VIBRATION_FACTOR * noise.gyro))
        return report

    def joint_noise(self) -> Optional[Dict[str, Dict[str, Optional[float]]]]:
        """
        Return the joints' position noise as their positions show it (Kalman; or None).

        Per class present ('revolute', 'prismatic'): the configured σ_q, the largest measured
        bound over the joint filters (None before one was measured) and the largest σ_q the
        filters weigh the positions by [rad or m] (``kalman.PositionNoise``).
        """
        if self.settings.estimator != 'kalman' or not self.settings.joint_noise_window:
            return None
        report: Dict[str, Dict[str, Optional[float]]] = {}
        for topic in self._topics.values():
            for joint_filter in topic.filters.values():
                estimator = joint_filter.estimator
                noise = estimator.position_noise
                for c, columns in enumerate(estimator.classes):
                    joint = joint_filter.state_index[columns[0]]
                    kind = 'prismatic' if self.robot.prismatic[joint] else 'revolute'
                    entry = report.setdefault(kind, {
                        'configured': noise.configured[c], 'measured': None, 'used': 0.0})
                    if noise.measured[c] is not None:
                        entry['measured'] = max(entry['measured'] or 0.0, noise.measured[c])
                    entry['used'] = max(entry['used'], noise.used(c))
        return report or None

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
        ns = _nanoseconds(sample.stamp, sample.stamp_ns)
        try:
            if expected and sample.child_frame_id != expected:
                raise InputRejected('wrong_frame', f'Odometry child_frame_id '
                                    f'{sample.child_frame_id!r} is not {expected!r} '
                                    "(odom_child_frame: '*' accepts any)")
            if self._odom is not None and not ns > self._odom_ns:
                self._out_of_order(source, 'Odometry', sample.stamp, self._odom.stamp)
                self._odom = None                      # time went back: start afresh
                self._odom_diff.reset()
                self._odom_ready = False
                if self._platform is not None:
                    self._reset_platform()
        except InputRejected as error:
            self._reject(source, error)
            return
        if self._platform is not None:
            self._platform_odometry(sample, ns)
            self._odom, self._odom_ns = sample, ns
            self._log_platform(ns)
            self._accept(source, sample.stamp)
            return
        if self._odom is not None and ns - self._odom_ns > self._max_gap_ns:
            self._odom_diff.reset()
        if self.deferred:
            self._odom_ready = self._odom_diff.record(ns, sample.twist)
            self._odom_row = self._odom_rows
            self._odom_rows += 1
        else:
            self._odom_accel = self._odom_diff.update(ns, sample.twist)
            if self._odom_accel is not None and not np.isfinite(self._odom_accel).all():
                self._odom_diff.reset()                # overflowed: restart the filter
                self._odom_accel = None
            self._odom_ready = self._odom_accel is not None
        self._odom, self._odom_ns = sample, ns
        self._accept(source, sample.stamp)

    def _gap_ns(self, kind: str) -> float:
        """Return the gap rule of ``kind`` [ns]: max(``max_gap``, ``rate_timeouts`` periods)."""
        return max(self._max_gap_ns, self.settings.rate_timeouts * self._periods[kind].rate * 1e9)

    def _platform_gap(self, kind: str, ns: int, last_ns: int) -> bool:
        """Return True if ``ns`` follows ``last_ns`` by more than the gap rule for ``kind``."""
        return ns - last_ns > self._gap_ns(kind)

    def _platform_odometry(self, sample: OdometrySample, ns: int) -> None:
        """Kalman estimator: measure the odometry twist (see ``odometry``)."""
        platform = self._platform
        self._periods['odom'].update(ns)
        if self._odom is not None and self._platform_gap('odom', ns, self._odom_ns):
            self._reset_platform()
        platform.odometry(ns, sample.twist)
        if not platform.finite:
            self._reset_platform()                    # overflowed: restart the filter
        self._odom_ready = platform.ready
        self._snapshot()

    def _platform_imu(self, sample: ImuSample, ns: int, rotation: np.ndarray,
                      position: np.ndarray, gravity: np.ndarray) -> None:
        """
        Kalman estimator: measure one IMU sample (see ``imu``).

        Gaps: odometry silent for ``ODOMETRY_LOST`` times both its gap rule and its timeout
        restarts the filter (its return would, no margin uses the filter until then, and the
        IMU alone would carry the velocity over the gap: after a 130 s gap of both inputs the
        estimate grew by squares over the IMU's first samples; not at once beyond them: the
        IMU's stamps may lead odometry's by its latency, and a 10 Hz odometry 160 ms late then
        restarted the filter every cycle); an IMU silent beyond its own gap rule starts its
        measured noise's second differences afresh.
        """
        platform = self._platform
        self._periods['imu'].update(ns)
        silent = ns - self._odom_ns      # at least ODOMETRY_LOST × max_gap before the rest
        if (platform.started and silent > ODOMETRY_LOST * self._max_gap_ns
                and silent > ODOMETRY_LOST * max(self._gap_ns('odom'), self._timeout(
                    'odom', self.settings.odom_timeout) * 1e9)):
            self._reset_platform()
            self._odom_ready = False
        elif (self._imu_stamp is not None and ns - self._imu_ns > self._max_gap_ns
              and self._platform_gap('imu', ns, self._imu_ns)):     # (the rule >= max_gap)
            platform.imu_gap()
        platform.imu(ns, rotation, position, None if sample.orientation is None else gravity,
                     sample.angular_velocity, sample.linear_acceleration)
        if not platform.finite:
            self._reset_platform()
            self._odom_ready = False
        self._snapshot()
        self._imu_gravity = platform.gravity if platform.gravity is not None else gravity
        self._imu_position = position
        self._imu_stamp, self._imu_ns = sample.stamp, ns
        self._log_platform(ns)

    def _snapshot(self) -> None:
        """Deferred mode: keep the platform filter's state after a sample for ``resolve``."""
        if self.deferred:
            row = self._platform_rows.append(self._platform.snapshot(self.settings.smoother))
            self._odom_row = self._imu_row = row + self._resolved.platform

    def _reset_platform(self) -> None:
        """Restart the platform filter; its history goes with it."""
        self._platform.reset()
        self._platform_log.clear()

    def _log_platform(self, ns: int) -> None:
        """Kalman: remember the platform filter after a measurement stamped ``ns``."""
        self._platform_log.append(_PlatformEntry(
            ns, self._odom.stamp if self._odom is not None else None, self._odom_ready,
            self._imu_stamp, self._imu_gravity,
            self._odom_row if self.deferred else self._platform.saved()))

    def _platform_entry(self, ns: int) -> Optional['_PlatformEntry']:
        """
        Return the platform filter as it was at ``ns``: after its latest measurement up to it.

        None when the filter's latest measurement is at or before ``ns`` (the filter as it is
        now is that state) or none of its history is.  A node that falls behind takes the
        queued messages of each input in turn, so its odometry and IMU run ahead of the
        joint states it has yet to evaluate; each joint state is still evaluated with the
        platform's state at its own stamp, from the measurements up to that stamp, as the
        replay, reading a bag in time order, does.
        """
        log = self._platform_log
        if not log or log[-1].ns <= ns:
            return None
        for entry in reversed(log):
            if entry.ns <= ns:
                return entry
        return None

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
        Rejected: unknown frame, stamp not after the previous one.  Without ``use_imu`` the
        sample is ignored: the Kalman platform filter would otherwise fuse it.
        """
        if not self.settings.use_imu:
            return
        ns = _nanoseconds(sample.stamp, sample.stamp_ns)
        try:
            frame = self.settings.imu_frame or sample.frame_id
            rotation, position = self._imu_placement(frame)
            if self._imu_stamp is not None and not ns > self._imu_ns:
                self._out_of_order(source, 'Imu', sample.stamp, self._imu_stamp)
                self._imu_stamp = None                 # time went back: start afresh
                self._imu_filter.reset()
                if self._platform is not None:
                    self._reset_platform()
                    self._odom_ready = False
        except InputRejected as error:
            self._reject(source, error)
            return
        if sample.orientation is not None:
            g = self._gravity_norm
            x, y, z, w = sample.orientation
            # Third row of R_WI = the world z axis in IMU coordinates.
            world_z = np.array([2 * (x * z - w * y), 2 * (y * z + w * x),
                                1 - 2 * (x * x + y * y)])
            gravity = rotation @ (-g * world_z)
        else:
            gravity = self.evaluator.default_gravity
        if self._platform is not None:
            self._platform_imu(sample, ns, rotation, position, gravity)
            self._accept(source, sample.stamp)
            return
        if self._imu_stamp is not None and ns - self._imu_ns > self._max_gap_ns:
            self._imu_filter.reset()
        measured = rotation @ sample.linear_acceleration + gravity
        if self.deferred:
            self._imu_row = self._imu_filter.record(ns, measured)
            self._imu_gravities.append(np.array(gravity))
            self._imu_positions.append(position)
        else:
            self._imu_accel = self._imu_filter.update(ns, measured)
            if not np.isfinite(self._imu_accel).all():
                self._imu_filter.reset()               # overflowed: restart the filter
                self._imu_accel = None
        self._imu_gravity = np.array(gravity)
        self._imu_position = position
        self._imu_stamp, self._imu_ns = sample.stamp, ns
        self._accept(source, sample.stamp)

    def _layout(self, names: Tuple[str, ...]) -> Tuple[np.ndarray, np.ndarray]:
        """Return (message index, state index) of the monitored joints among ``names``."""
        layout = self._layouts.get(names)
        if layout is not None:
            return layout
        unknown = [name for name in names if name not in self._known]
        if unknown:
            raise InputRejected('unknown_joint', f'JointState names joints that are not in '
                                f'the robot model: {unknown}')
        pairs = [(k, self._index[name]) for k, name in enumerate(names) if name in self._index]
        if not pairs:
            raise InputRejected('no_monitored_joints', 'JointState has none of the monitored '
                                'joints')
        layout = tuple(np.array(column, dtype=int) for column in zip(*pairs))
        if len(self._layouts) >= 64:       # bounded: a fuzzer may send any names
            self._layouts.clear()
        self._layouts[names] = layout
        return layout

    def _placement(self, names: Tuple[str, ...]) -> Tuple[Optional[np.ndarray], np.ndarray]:
        """Return ``_layout``'s (message index, or None for all in order; state index)."""
        message_index, state_index = self._layout(names)
        if np.array_equal(message_index, np.arange(len(names))):
            message_index = None             # every joint of the message, in order
        return message_index, state_index

    def _filter_for(self, topic: _Topic, names: Tuple[str, ...], measured: bool
                    ) -> _JointFilter:
        key = (names, measured)
        found = topic.filters.get(key)
        if found is not None:
            topic.filters.move_to_end(key)
            return found
        message_index, state_index = self._placement(names)
        # The gap rule is applied by _joint_sample, on exact stamps.
        created = _JointFilter(names, measured, message_index, state_index,
                               self._joint_estimator(state_index),
                               len(state_index) == self.robot.n_joints,
                               locked=self._locked_layout(names),
                               limits=self._limits(state_index))
        other = topic.filters.get((names, not measured))
        if other is not None and hasattr(created.estimator, 'adopt_clock'):
            created.estimator.adopt_clock(other.estimator)   # the stream's stamps, learned
        topic.filters[key] = created
        if len(topic.filters) > self.FILTERS_PER_TOPIC:
            topic.filters.popitem(last=False)
        if self.deferred:
            self._filters_made.append(created)
        return created

    def _joint_estimator(self, state_index: np.ndarray):
        """Return a new joint estimator for the monitored joints ``state_index``."""
        settings = self.settings
        if settings.estimator == 'kalman':
            noises = [settings.joint_noise(bool(p)) for p in self.robot.prismatic[state_index]]
            return KalmanJointEstimator(noises, math.inf, _NS, settings.joint_clock,
                                        settings.clock_gain, settings.kalman_warmup,
                                        settings.joint_noise_window)
        return JointMotionEstimator(len(state_index), settings.cutoff_hz, math.inf, _NS)

    def _locked_layout(self, names: Tuple[str, ...]) -> Optional[_LockedLayout]:
        """Return where the locked joints whose motion matters are among ``names``."""
        found = [(k, self._lockable[name]) for k, name in enumerate(names)
                 if name in self._lockable]
        if not found:
            return None
        joints = [joint for _, (joint, _) in found]
        return _LockedLayout(np.array([k for k, _ in found], dtype=int),
                             np.array([j.value for j in joints]),
                             np.array([j.angular for j in joints]),
                             np.array([tolerance for _, (_, tolerance) in found]),
                             np.array([j.sensitivity for j in joints]),
                             tuple(j.name for j in joints))

    def _check_locked(self, layout: _LockedLayout, positions: np.ndarray, stamp: float) -> None:
        """Record locked joints reported beyond their tolerance (``locked_motion``)."""
        deviation = positions[layout.message_index] - layout.values
        deviation = np.where(layout.angular, (deviation + math.pi) % (2 * math.pi) - math.pi,
                             deviation)
        beyond = np.abs(deviation) > layout.tolerance
        if self.locked_motion:
            for name in layout.names:
                record = self.locked_motion.get(name)
                if record is not None:
                    record.current = False
        if not beyond.any():
            return
        for k in np.flatnonzero(beyond).tolist():
            name = layout.names[k]
            record = self.locked_motion.get(name)
            if record is None:
                record = self.locked_motion[name] = LockedMotion(
                    name, float(layout.values[k]), float(layout.tolerance[k]),
                    'rad' if layout.angular[k] else 'm', first_stamp=stamp)
            size = abs(float(deviation[k]))
            if size > record.max_deviation:
                record.max_deviation = size
                record.moment_bound = size * float(layout.sensitivity[k])
            record.samples += 1
            record.current = True
            record.last_stamp, record.last_deviation = stamp, float(deviation[k])

    def joint_state(self, sample: JointStateSample, source: str = 'joint_states',
                    predict: bool = True) -> Optional[MonitorOutput]:
        """
        Feed one joint-state sample; return the evaluated state when one can be given.

        ``predict``: also the predicted margin (Kalman estimator; the node asks for it only
        while its outputs have subscribers).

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
            prediction = self.predict(prepared, result) if predict else None
        except ValueError as error:
            self.problem = f'no margin: {error}'
            return None
        return self.finish(prepared, result, prediction)

    def predict(self, prepared: PreparedState, result: StabilityResult
                ) -> Optional[Prediction]:
        """Return the predicted margin of a prepared state (None without jerks; R9p)."""
        horizon = self.settings.prediction_horizon
        if prepared.dddq is None or not horizon > 0.0 or not bool(result.valid):
            return None
        zeros = np.zeros(6)
        twist = zeros if prepared.twist is None else prepared.twist
        accel = zeros if prepared.accel is None else prepared.accel
        ahead = extrapolate(horizon, prepared.q, prepared.dq, prepared.ddq, prepared.dddq,
                            twist, accel, zeros if prepared.jerk is None else prepared.jerk)
        predicted = self.evaluator.evaluate(*ahead, prepared.gravity)
        return Prediction(horizon, predicted, _time_to_critical(
            float(result.margin), float(predicted.margin), horizon, self.alarm.critical))

    def prepare(self, sample: JointStateSample, source: str = 'joint_states'
                ) -> Optional[PreparedState]:
        """
        Do everything ``joint_state`` does up to the core's evaluation; return its input.

        ``finish`` then runs the alarm on the core's result.
        """
        if self.deferred:
            raise RuntimeError('prepare() needs deferred=False; use record_joint_state()')
        if not self._joint_sample(sample, source):
            return None
        inputs = self._state_inputs(sample.stamp, _nanoseconds(sample.stamp, sample.stamp_ns))
        if inputs is None:
            return None
        joint_age, odom_age, twist, accel, gravity = inputs
        jerks = (self._dddq.copy(), self._platform_jerk) if self._platform is not None \
            else (None, None)
        return PreparedState(sample.stamp, self._q.copy(), self._dq.copy(), self._ddq.copy(),
                             twist, accel, gravity, joint_age,
                             0.0 if odom_age is None else odom_age, sample.stamp_ns, *jerks)

    def record_joint_state(self, sample: JointStateSample,
                           source: str = 'joint_states', part: Optional[tuple] = None
                           ) -> bool:
        """
        Deferred mode: feed one joint-state sample; return True if it gives a state.

        Everything but the numbers is as ``prepare``: the same acceptance, ``problem`` and
        ``stats``.  ``resolve`` computes the recorded states.  ``part``: the platform's part
        of its state from ``platform_parts`` (taken when the sample came, before platform
        messages fed since).
        """
        if not self.deferred:
            raise RuntimeError('record_joint_state() needs deferred=True')
        rejections = self._rejections
        if not self._joint_sample(sample, source):
            if self._rejections == rejections:     # accepted, no state (rejected: no change)
                self._recorded_last = False
            return False
        inputs = self._state_inputs(sample.stamp, _nanoseconds(sample.stamp, sample.stamp_ns),
                                    part)
        if inputs is None:
            self._recorded_last = False
            return False
        self._recorded_last = True
        if self._smoothing:
            self._state_samples.append(self._samples - 1)
        joint_age, odom_age, _, _, gravity = inputs
        self.problem = None        # unless the core finds the state not finite (finish_batch)
        self._owners.append(self._owner)
        odom_row, imu_row = self._odom_row, self._imu_row
        if self._platform is not None:         # the platform as at the stamp (one row)
            odom_row = imu_row = self._entry_row
        self._states.append((sample.stamp, sample.stamp_ns,
                             -1 if odom_age is None else odom_row,
                             -1 if gravity is None else imu_row, joint_age,
                             0.0 if odom_age is None else odom_age))
        return True

    def record_joint_run(self, samples: Sequence[JointStateSample],
                         source: str = 'joint_states', parts: Optional[List[tuple]] = None
                         ) -> bool:
        """
        Deferred mode: feed consecutive samples of one topic at once, if each gives a state.

        The samples must follow each other on ``source`` with no other joint state between
        them, and no platform message unless ``parts`` is given: then each sample's
        platform part as ``platform_parts`` took it when the sample came (platform messages
        fed between the samples, in their order).  Returns True having recorded them all,
        exactly as ``record_joint_state`` one by one would (each accepted, each giving a
        state, nothing rejected); False having changed nothing, when that is not certain
        beforehand (a new joint set, stamps out of order or after a gap, a position beyond
        its limits, a stale or missing input, a filter warming up, locked joints reported):
        then feed them one by one (with their ``parts``).  Checked for the run at once and
        recorded at once, instead of ~20 µs per sample; with the smoother, each sample's
        progress and state counted as ``record_joint_state`` counts them.
        """
        topic = self._topics.get(source)
        joint_filter = topic.last_filter if topic is not None else None
        if (not samples or not self.deferred or joint_filter is None
                or not joint_filter.covers_all or joint_filter.locked is not None
                or joint_filter.last_ns is None or topic.last_ns is None
                or not hasattr(joint_filter.estimator, 'record_run')):
            return False
        names, measured = joint_filter.names, joint_filter.measured
        for sample in samples:
            if (sample.stamp_ns is None or (sample.velocities is not None) != measured
                    or sample.names != names):
                return False
        if parts is not None and (len(parts) != len(samples)
                                  or any(part[0] is not None for part in parts)):
            return False                   # a state not given: one by one, with its problem
        ns = [sample.stamp_ns for sample in samples]
        if ns[0] <= topic.last_ns:
            return False
        last, max_gap = joint_filter.last_ns, self._max_gap_ns
        for stamp_ns in ns:
            if not 0 < stamp_ns - last <= max_gap:
                return False
            last = stamp_ns
        index = joint_filter.message_index
        q = np.array([sample.positions for sample in samples])
        dq = np.array([sample.velocities for sample in samples]) if measured else None
        if index is not None:
            q = q[:, index]
            dq = dq[:, index] if measured else None
        low, high = joint_filter.limits
        if ((q < low) | (q > high)).any():        # ``_within``'s rule, for all rows at once
            return False
        estimator = joint_filter.estimator
        if not estimator.continues(ns, measured):
            return False
        stamps = [sample.stamp for sample in samples]
        if parts is None:
            odom_age = self._run_ages(stamps, ns)
            if odom_age is False:
                return False
        else:
            odom_age = [part[1] for part in parts]
            if all(age is None for age in odom_age):
                odom_age = None            # no odometry used (none yet, none required)
            elif any(age is None for age in odom_age):
                return False               # the first odometry sample came in the run
        # Accepted, each giving a state: what _joint_sample and record_joint_state do.
        n, first = len(samples), self._samples
        stats = self.stats.get(source)
        if stats is None:
            stats = self.stats[source] = InputStats()
        stats.accepted += n
        stats.last_stamp = stamps[-1]
        stats.backwards_run = 0
        if self.first_stamp != self.first_stamp:
            self.first_stamp = stamps[0]
        topic.last_stamp, topic.last_ns = stamps[-1], ns[-1]
        joint_filter.last_ns = ns[-1]
        estimator.record_run(ns, q, dq)
        if self._smoothing:                # ``_joint_sample``'s and ``record_joint_state``'s
            for stamp_ns in ns:
                self._advance_progress(stamp_ns)
            self._state_samples.extend(range(first, first + n))
        joint_filter.rows.extend(range(first, first + n))
        owners = np.repeat(self._owner[None], n, axis=0)
        state_index = joint_filter.state_index
        owners[:, state_index] = np.arange(first, first + n)[:, None]
        self._owners.extend(owners)
        self._owner[state_index] = first + n - 1
        self._samples = first + n
        self._joint_stamp[state_index] = stamps[-1]
        self._all_fresh = True
        self._recorded_last = True
        self.problem = None
        ages = [0.0] * n if odom_age is None else odom_age
        if parts is not None:              # the platform as each sample found it
            rows = [part[3] for part in parts]
            self._entry_row = rows[-1]
            odom_rows = [-1] * n if odom_age is None else rows
            imu_rows = [-1 if part[2] is None else part[3] for part in parts]
            self._states.extend(zip(stamps, ns, odom_rows, imu_rows, [0.0] * n, ages))
            return True
        row = self._odom_row
        if self._platform is not None:
            self._entry_row = row
        odom_row = -1 if odom_age is None else row
        gravity = self._imu_gravity if self.settings.use_imu else None
        imu_row = -1 if gravity is None else (row if self._platform is not None
                                              else self._imu_row)
        self._states.extend(zip(stamps, ns, [odom_row] * n, [imu_row] * n, [0.0] * n, ages))
        return True

    def _run_ages(self, stamps: List[float], ns: List[int]):
        """
        Return the odometry age of each of a run's states [s] (None: no odometry used).

        False if a state would not be evaluated (``_state_inputs``'s rules, but for the
        joints' own freshness: the run's joint set has every joint, each sample fresh).
        """
        settings = self.settings
        if self._platform is not None:
            log = self._platform_log
            if log and log[-1].ns > ns[0]:
                return False           # the platform as at earlier stamps: one by one
        odom_age = None
        if self._odom is not None or settings.require_odometry:
            if self._odom is None or not self._odom_ready:
                return False
            odom_stamp = self._odom.stamp
            odom_age = [stamp - odom_stamp for stamp in stamps]
            timeout = self._timeout('odom', settings.odom_timeout)
            if max(odom_age) > timeout or -min(odom_age) > timeout:
                return False
        if settings.use_imu:
            if self._imu_stamp is None:
                return False
            timeout = self._timeout('imu', settings.imu_timeout)
            if (max(stamps) - self._imu_stamp > timeout
                    or self._imu_stamp - min(stamps) > timeout):
                return False
        return odom_age

    def _limits(self, state_index: np.ndarray) -> Tuple[List[float], List[float]]:
        """Return the joints' limits less the tolerance [rad or m], as lists (``_within``)."""
        return self._q_low[state_index].tolist(), self._q_high[state_index].tolist()

    def _beyond_limits(self, state_index: np.ndarray, q: np.ndarray) -> InputRejected:
        """Return the rejection of positions beyond their limits (the worst joint named)."""
        excess = np.maximum(self._q_low[state_index] - q, q - self._q_high[state_index])
        k = int(np.argmax(excess))
        joint = int(state_index[k])
        lower, upper = (limit[joint] for limit in self.robot.position_limits)
        return InputRejected('limit_exceeded', f'JointState position of '
                             f'{self.robot.joint_names[joint]} = {q[k]:.6g} is beyond its URDF '
                             f'limits [{lower:.6g}, {upper:.6g}] by more than '
                             f'{lower - self._q_low[joint]:g}')

    def _joint_sample(self, sample: JointStateSample, source: str) -> bool:
        """Accept (True) or reject (False, counted) a joint sample and run its filter."""
        topic = self._topics.get(source)
        if topic is None:
            topic = self._topics[source] = _Topic()
        names = sample.names
        measured = sample.velocities is not None
        joint_filter = topic.last_filter
        stamp = sample.stamp
        ns = _nanoseconds(stamp, sample.stamp_ns)
        try:
            if (joint_filter is None or joint_filter.measured != measured
                    or joint_filter.names != names):
                self._layout(names)               # rejects unknown or unmonitored names
                joint_filter = None
            if topic.last_ns is not None and not ns > topic.last_ns and not (
                    ns == topic.last_ns and _first_at(topic, names, measured, ns)):
                self._out_of_order(source, 'JointState', stamp, topic.last_stamp)
                for dropped in topic.filters.values():     # time went back: start afresh
                    self._joint_stamp[dropped.state_index] = -np.inf
                topic.filters.clear()
                joint_filter = topic.last_filter = None
        except InputRejected as error:
            self._reject(source, error)
            return False
        # The limits are checked before a filter is made or moved up: a rejected sample
        # changes no filter (nor which ones the topic keeps).
        placed = joint_filter or topic.filters.get((names, measured))
        if placed is None:
            message_index, state_index = self._placement(names)
            limits = self._limits(state_index)
        else:
            message_index, state_index, limits = (placed.message_index, placed.state_index,
                                                  placed.limits)
        q = sample.positions if message_index is None else sample.positions[message_index]
        if not _within(q.tolist(), *limits):
            self._reject(source, self._beyond_limits(state_index, q))
            return False
        if joint_filter is None:
            joint_filter = topic.last_filter = self._filter_for(topic, names, measured)
        stats = self.stats.get(source)            # self._accept(), inlined: once per message
        if stats is None:
            stats = self.stats[source] = InputStats()
        stats.accepted += 1
        stats.last_stamp = stamp
        stats.backwards_run = 0
        if self.first_stamp != self.first_stamp:
            self.first_stamp = stamp               # the first accepted joint sample [s]
        topic.last_stamp, topic.last_ns = stamp, ns
        if joint_filter.locked is not None:
            self._check_locked(joint_filter.locked, sample.positions, stamp)
        index = joint_filter.state_index
        dq = sample.velocities
        if measured and message_index is not None:
            dq = dq[message_index]
        if joint_filter.last_ns is not None and ns - joint_filter.last_ns > self._max_gap_ns:
            joint_filter.estimator.reset()              # a gap over max_gap, exact in ns
        joint_filter.last_ns = ns
        if self.deferred:
            ready = joint_filter.estimator.record(ns, q, dq)
            joint_filter.rows.append(self._samples)
            if self._smoothing:
                self._advance_progress(ns)
            self._owner[index] = self._samples
            self._samples += 1
        else:
            self._q[index] = q
            motion = joint_filter.estimator.update(ns, q, dq)
            ready = motion is not None
            if measured and self._platform is not None:
                gated = joint_filter.estimator.velocity_rejections
                if gated != joint_filter.gated:    # velocities that contradict positions
                    stats.velocities_unused += gated - joint_filter.gated
                    self.velocities_unused += gated - joint_filter.gated
                    joint_filter.gated = gated
            if ready:
                self._dq[index], self._ddq[index] = motion
                if self._platform is not None:
                    self._dddq[index] = joint_filter.estimator.jerk
        if not ready:
            self._joint_stamp[index] = -np.inf
            self.problem = f'joint filters of {source!r} warming up'
            return False
        self._joint_stamp[index] = stamp
        self._all_fresh = joint_filter.covers_all    # then the oldest joint value is this one
        return True

    def finish(self, prepared: PreparedState, result: StabilityResult,
               prediction: Optional[Prediction] = None) -> Optional[MonitorOutput]:
        """Run the alarm on an evaluated state and record it (see ``prepare``)."""
        if not bool(result.valid):
            self.problem = 'no margin: non-finite state'
            return None
        transition = self.alarm.update(prepared.stamp, float(result.margin))
        self.problem = None
        self._rejections_at_output = self._rejections
        output = MonitorOutput(prepared.stamp, result, self.alarm.level, transition,
                               prepared.joint_age, prepared.odom_age, prepared.q,
                               prepared.stamp_ns, prediction, prepared)
        self.last_output = output
        return output

    # -- evaluation ----------------------------------------------------------------------------

    def _state_inputs(self, stamp: float, ns: int, part: Optional[tuple] = None
                      ) -> Optional[tuple]:
        """
        Check freshness; return (joint age, odometry age, twist, accel, gravity) or None.

        None, with ``problem`` set, when a joint or the odometry or IMU is missing, stale or
        warming up.  Odometry age is None without odometry; in deferred mode twist, accel and
        gravity are None (``resolve`` fills them in) except that gravity is not None when
        the IMU is used.  ``part``: the platform's part as ``platform_parts`` gave it when
        the sample came (deferred, Kalman), instead of the platform as it is now.
        """
        settings = self.settings
        if self._all_fresh:
            oldest = newest = stamp
        else:       # min() and max() of a list: faster than ndarray's on a few values
            stamps = self._joint_stamp.tolist()
            oldest, newest = min(stamps), max(stamps)
        # Stale: older than the timeout, or stamped that far ahead (time went back).
        if stamp - oldest > settings.joint_timeout or newest - stamp > settings.joint_timeout:
            names = [self.robot.joint_names[k] for k in
                     np.flatnonzero(abs(stamp - self._joint_stamp) > settings.joint_timeout)]
            never = not np.isfinite(oldest)
            self.problem = (f"{'missing' if never else 'stale'} joints: {names[:6]}"
                            f"{' …' if len(names) > 6 else ''}")
            return None
        problem, odom_age, gravity, row, entry = (self._platform_part(stamp, ns) if part is None
                                                  else part)
        if problem is not None:
            self.problem = problem
            return None
        if self.deferred:
            if self._platform is not None:
                self._entry_row = row
            return stamp - oldest, odom_age, None, None, gravity
        twist = accel = None
        if odom_age is not None and self._platform is None:   # Kalman: the filter's, below
            twist, accel = self._odom.twist, self._odom_accel
        if settings.use_imu and self._platform is None:
            if self._imu_accel is None:
                self.problem = 'IMU filter restarting (its output overflowed)'
                return None
            accel = _imu_platform_accel(np.zeros(6) if twist is None else twist,
                                        np.zeros(6) if accel is None else accel,
                                        self._imu_accel, self._imu_position)
        if self._platform is not None:
            if entry is not None and entry.ready:
                twist, accel, self._platform_jerk = entry.state.at(ns)
            elif entry is None and self._platform.ready:
                twist, accel, self._platform_jerk = self._platform.state_at(ns)
            else:
                twist = accel = self._platform_jerk = np.zeros(6)
        return stamp - oldest, odom_age, twist, accel, gravity

    def _platform_part(self, stamp: float, ns: int) -> tuple:
        """
        Return the platform's part of ``_state_inputs`` for a joint state now.

        (problem or None, odometry age [s] or None, gravity or None (None: no IMU used), the
        platform snapshot row of the state (deferred, Kalman), the platform filter's entry
        at ``stamp`` or None (Kalman: ``_platform_entry``)): the odometry's and the IMU's
        rules, missing, stale or warming up, for every estimator and mode.
        """
        return self._platform_run((stamp,), (ns,))[0]

    def _platform_run(self, stamps: Sequence[float], ns: Sequence[int]) -> List[tuple]:
        """``_platform_part`` of each of joint states stamped ``stamps`` [s], ``ns``, now."""
        settings = self.settings
        log = self._platform_log if self._platform is not None else None
        latest = log[-1].ns if log else None
        now = (self._odom.stamp if self._odom is not None else None, self._odom_ready,
               self._imu_stamp, self._imu_gravity, self._odom_row)
        with_odometry = self._odom is not None or settings.require_odometry
        odom_timeout = self._timeout('odom', settings.odom_timeout) if with_odometry else 0.0
        imu_timeout = self._timeout('imu', settings.imu_timeout) if settings.use_imu else 0.0
        parts = []
        for stamp, stamp_ns in zip(stamps, ns):
            entry = self._platform_entry(stamp_ns) if latest is not None and latest > stamp_ns \
                else None
            if entry is None:
                odom_stamp, odom_ready, imu_stamp, imu_gravity, row = now
            else:
                odom_stamp, odom_ready, imu_stamp, imu_gravity, row = (
                    entry.odom_stamp, entry.ready, entry.imu_stamp, entry.gravity, entry.state)
            parts.append(self._platform_rules(stamp, odom_stamp, odom_ready, imu_stamp,
                                              imu_gravity, row, entry, with_odometry,
                                              odom_timeout, imu_timeout))
        return parts

    def _platform_rules(self, stamp: float, odom_stamp: Optional[float], odom_ready: bool,
                        imu_stamp: Optional[float], imu_gravity: Optional[np.ndarray], row: int,
                        entry: Optional['_PlatformEntry'], with_odometry: bool,
                        odom_timeout: float, imu_timeout: float) -> tuple:
        """``_platform_part`` of a joint state at ``stamp`` [s] from the platform then."""
        odom_age = gravity = None
        if with_odometry:
            if odom_stamp is None:
                return 'no odometry received yet', None, None, row, entry
            odom_age = stamp - odom_stamp
            if abs(odom_age) > odom_timeout:
                return (f'odometry stale: {odom_age:.3f} s from the joint state '
                        f'(timeout {odom_timeout:.3f} s)', None, None, row, entry)
            if not odom_ready:
                return 'odometry filter warming up', None, None, row, entry
        if self.settings.use_imu:
            if imu_stamp is None:
                return 'no IMU sample received yet', None, None, row, entry
            if abs(stamp - imu_stamp) > imu_timeout:
                return (f'IMU stale: {stamp - imu_stamp:.3f} s from the joint state '
                        f'(timeout {imu_timeout:.3f} s)', None, None, row, entry)
            gravity = imu_gravity
        return None, odom_age, gravity, row, entry

    def platform_parts(self, samples: Sequence[JointStateSample]) -> Optional[List[tuple]]:
        """
        Deferred, Kalman: the platform's part of each sample's state, as the platform is now.

        For a run of joint samples (``record_joint_run``) that platform messages will
        follow before the run is recorded: taken before each of them, for the samples since
        the one before, the run's states are those of feeding every message in its order.
        None where runs do not span platform messages (online, or no Kalman platform filter).
        """
        if not self.deferred or self._platform is None:
            return None
        return self._platform_run([sample.stamp for sample in samples],
                                  [_nanoseconds(sample.stamp, sample.stamp_ns)
                                   for sample in samples])

    def _timeout(self, kind: str, seconds: float) -> float:
        """Return the staleness limit of an input [s]: its own rate counts (Kalman)."""
        if self._platform is None:
            return seconds
        return max(seconds, self.settings.rate_timeouts * self._periods[kind].rate)

    def resolve(self, final: bool = True) -> PreparedBatch:
        """
        Deferred mode: compute the inputs of the states recorded since the last call.

        One call after the whole recording, or one every so many states (the replay bounds
        its memory so): each call frees what it resolves and every filter carries on from
        where the last call left it, so the states are the same to rounding however the
        calls cut the recording (``finish_batch`` carries the alarm on).  The smoother
        (non-causal), unless ``final``, gives only the states older than the newest joint
        sample by ``SMOOTHER_LOOKAHEAD``; the others come with a later call (the one after
        the recording's end with ``final``).

        Raises
        ------
        DeferredOverflow
            If a filter overflowed (finite inputs whose differences are not): the online
            mode restarts that filter there, so the recording must be replayed with
            ``deferred=False`` to give the same numbers.

        """
        done = self._resolved
        done.calls += 1
        samples, count = self._samples, len(self._states)
        if self._smoothing:
            samples, count = self._smoother_cut(final)
        states, self._states = self._states[:count], self._states[count:]
        n = self.robot.n_joints
        (stamps, stamps_ns, odom_rows, imu_rows, joint_ages,
         odom_ages) = zip(*states) if count else ((),) * 6
        first_sample = done.sample
        values = self._joint_values(samples)
        # Each joint's value at each state: the row of its sample, or (-1) the carried one.
        owner = self._owners.take(count) - first_sample
        owner[owner < 0] = -1
        columns = np.arange(n)
        q, dq, ddq, dddq = (value[owner, columns] for value in values)
        odom_row = np.array(odom_rows, dtype=np.int64)
        stamp, joint_age = np.array(stamps, dtype=float), np.array(joint_ages, dtype=float)
        odom_age = np.array(odom_ages, dtype=float)
        if self._platform is not None:
            twist, accel, jerk, gravity = self._platform_batch(odom_row, np.array(
                stamps_ns, dtype=np.int64))
            return PreparedBatch(stamp, list(stamps_ns), q, dq, ddq, twist, accel, gravity,
                                 joint_age, odom_age, dddq, jerk)
        twist, accel = self._odometry_batch(odom_row)
        gravity = None
        if self.settings.use_imu:
            gravity, accel = self._imu_batch(np.array(imu_rows, dtype=np.int64), twist, accel)
        return PreparedBatch(stamp, list(stamps_ns), q, dq, ddq, twist, accel, gravity,
                             joint_age, odom_age)

    def _advance_progress(self, ns: int) -> None:
        """
        Deferred smoother: count a joint sample stamped ``ns`` into the samples' progress.

        The progress grows by each sample's step from the one before it (any topic), that
        step taken as 0 when the stamps go back and as at most ``max_gap`` when they leap
        ahead: filters restart there, and a stamp glitched ahead must not release the states
        held (nor stamps that loop, a simulation's, hold them for ever).
        """
        if self._progress_ns is not None:
            self._progress += min(max(ns - self._progress_ns, 0), self._max_gap_ns)
        self._progress_ns = ns
        self._sample_progress.append(self._progress)

    def _smoother_cut(self, final: bool) -> Tuple[int, int]:
        """
        Deferred smoother: return (samples, states) that ``resolve`` gives now.

        The joint samples up to the last one ``SMOOTHER_LOOKAHEAD`` of progress
        (``_advance_progress``) before the newest (all if ``final``), and the states of
        those samples; both counted from the first ever recorded and from the states held,
        and forgotten here.
        """
        done = self._resolved
        pending = len(self._sample_progress)
        given = pending
        if not final and pending:
            cutoff = self._sample_progress[-1] - round(SMOOTHER_LOOKAHEAD * 1e9)
            given = bisect_right(self._sample_progress, cutoff)
        samples = done.sample + given
        count = len(self._states)
        if given < pending:
            count = bisect_left(self._state_samples, samples)
        del self._sample_progress[:given], self._state_samples[:count]
        return samples, count

    def _joint_values(self, samples: int) -> np.ndarray:
        """
        Deferred: run the joint filters over their samples since the last ``resolve``.

        Returns (4, rows + 1, n): q, q̇, q̈, q⃛ (zeros without the Kalman filter) of each
        sample since then and before ``samples`` (counted from the first ever recorded; the
        smoother holds the others), in the columns of its joints; the last row holds each
        joint's value carried from the previous call.
        """
        done, n = self._resolved, self.robot.n_joints
        first = done.sample
        rows = samples - first
        values = np.zeros((4, rows + 1, n))
        values[:, rows] = done.joints
        live = {id(f) for topic in self._topics.values() for f in topic.filters.values()}
        kept = []
        latest = np.full(n, -1, dtype=np.int64)        # each joint's latest sample given
        for joint_filter in self._filters_made:
            estimator = joint_filter.estimator
            given = bisect_left(joint_filter.rows, samples)
            if given:
                if isinstance(estimator, KalmanJointEstimator):
                    before = estimator.velocity_rejections
                    q, dq, ddq, ready = estimator.recorded(
                        self.settings.smoother, given if self._smoothing else None)
                    self.velocities_unused += estimator.velocity_rejections - before
                    jerk = estimator.recorded_jerk
                else:
                    (q, dq, ddq, ready), jerk = estimator.recorded(), 0.0
                if not (np.isfinite(dq[ready]).all() and np.isfinite(ddq[ready]).all()):
                    raise DeferredOverflow('a joint filter overflowed')
                rows_given = np.array(joint_filter.rows[:given]) - first
                at = rows_given[:, None], joint_filter.state_index
                values[0][at], values[1][at], values[2][at], values[3][at] = q, dq, ddq, jerk
                index = joint_filter.state_index
                latest[index] = np.maximum(latest[index], rows_given[-1])
                del joint_filter.rows[:given]
            if id(joint_filter) in live or joint_filter.rows:   # dropped: no more samples
                kept.append(joint_filter)
        self._filters_made = kept
        sampled = np.flatnonzero(latest >= 0)
        done.joints[:, sampled] = values[:, latest[sampled], sampled]
        done.sample = samples
        return values

    def _odometry_batch(self, rows: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Deferred, low-pass: (twist, rate) (N, 6) at each state's odometry row (-1: none)."""
        done = self._resolved
        twists, accels, ready = self._odom_diff.recorded()   # rows done.odom on
        used = rows >= 0
        if used.any() and not np.isfinite(accels[ready]).all():
            raise DeferredOverflow('the odometry filter overflowed')
        twist, accel = np.zeros((len(rows), 6)), np.zeros((len(rows), 6))
        if used.any():          # the row before done.odom (carried) first
            at = rows[used] - done.odom + 1
            twist[used] = np.concatenate([done.odometry[0][None], twists])[at]
            accel[used] = np.concatenate([done.odometry[1][None], accels])[at]
        if len(twists):
            done.odometry = (twists[-1].copy(), accels[-1].copy())
        done.odom += len(twists)
        return twist, accel

    def _imu_batch(self, rows: np.ndarray, twist: np.ndarray, accel: np.ndarray
                   ) -> Tuple[Optional[np.ndarray], np.ndarray]:
        """Deferred, low-pass: the gravity (N, 3) and the acceleration with the IMU's part."""
        done = self._resolved
        filtered = self._imu_filter.recorded().reshape(-1, 3)    # rows done.imu on
        gravity = None
        if len(rows):
            if not np.isfinite(filtered).all():
                raise DeferredOverflow('the IMU filter overflowed')
            listed = rows - done.imu_listed
            gravity = np.array(self._imu_gravities)[listed]
            positions = np.array(self._imu_positions)[listed]
            outputs = np.concatenate([done.imu_output[None], filtered])[rows - done.imu + 1]
            accel = _imu_platform_accel(twist, accel, outputs, positions)
        if len(filtered):
            done.imu_output = filtered[-1].copy()
        done.imu += len(filtered)
        if len(self._imu_gravities) > 1:     # the latest one may serve the next states
            done.imu_listed += len(self._imu_gravities) - 1
            del self._imu_gravities[:-1], self._imu_positions[:-1]
        return gravity, accel

    def _platform_batch(self, rows: np.ndarray, stamps_ns: np.ndarray) -> tuple:
        """Deferred, Kalman: twist, rate, jerk (N, 6) and gravity (N, 3) or None per state."""
        count = len(rows)
        twist, accel, jerk = np.zeros((count, 6)), np.zeros((count, 6)), np.zeros((count, 6))
        gravity = None
        snapshots = self._platform_rows.array()
        used = rows >= 0
        local = rows - self._resolved.platform
        if used.any():
            at = stamps_ns[used] - self._platform.origin
            twist[used], accel[used], jerk[used], g = (
                PlatformEstimator.smoothed_batch(snapshots, local[used], at)
                if self.settings.smoother else PlatformEstimator.batch_state(
                    snapshots[local[used]], at))
            if not (np.isfinite(twist[used]).all() and np.isfinite(accel[used]).all()):
                raise DeferredOverflow('the platform filter overflowed')
            if self.settings.use_imu:
                gravity = np.tile(self.evaluator.default_gravity, (count, 1))
                gravity[used] = g
        self._release_snapshots()
        return twist, accel, jerk, gravity

    def _release_snapshots(self) -> None:
        """Free the platform snapshots that no later state can use (Kalman, deferred)."""
        done = self._resolved
        wanted = [entry.state for entry in self._platform_log] + [self._odom_row]
        if self._states:                # the smoother's held states
            wanted.append(min((state[2] for state in self._states if state[2] >= 0),
                              default=-1))
        keep = min((row for row in wanted if row >= 0), default=-1)
        total = done.platform + self._platform_rows.size
        keep = total if keep < 0 else keep
        if keep > done.platform:
            self._platform_rows.drop(keep - done.platform)
            done.platform = keep

    def score_batch(self, batch: PreparedBatch) -> ScoredSeries:
        """Deferred mode: evaluate the states (and their predictions), run the alarm."""
        evaluate = self.evaluator.evaluate_batch
        result = evaluate(batch.q, batch.dq, batch.ddq, batch.twist, batch.accel, batch.gravity)
        predicted = None
        horizon = self.settings.prediction_horizon
        if batch.dddq is not None and horizon > 0.0:
            predicted = evaluate(*extrapolate(horizon, batch.q, batch.dq, batch.ddq, batch.dddq,
                                              batch.twist, batch.accel, batch.jerk),
                                 batch.gravity)
        return self.finish_batch(batch, result, predicted)

    def finish_batch(self, batch: PreparedBatch, result: StabilityResult,
                     predicted: Optional[StabilityResult] = None) -> ScoredSeries:
        """Deferred mode: run the alarm over the evaluated states, in order."""
        valid = np.asarray(result.valid, dtype=bool)
        keep = np.flatnonzero(valid)
        levels, transitions = self.alarm.run(batch.stamp[keep].tolist(),
                                             np.asarray(result.margin, dtype=float)[keep])
        if self._recorded_last and not self._states and len(valid) and not valid[-1]:
            self.problem = 'no margin: non-finite state'    # as the online monitor ends
        horizon, time_left = self.settings.prediction_horizon, None
        if predicted is not None:
            predicted = predicted.select(keep)
            time_left = _time_to_critical(result.margin[keep], predicted.margin, horizon,
                                          self.alarm.critical)
        return ScoredSeries(batch.stamp[keep], [batch.stamp_ns[k] for k in keep.tolist()],
                            result.select(keep), np.array(levels, dtype=np.int64), transitions,
                            batch.joint_age[keep], batch.odom_age[keep], batch.q[keep],
                            predicted, time_left, horizon if predicted is not None else 0.0,
                            batch.select(keep))


def _imu_platform_accel(twist: np.ndarray, accel: np.ndarray, imu_accel: np.ndarray,
                        imu_position: np.ndarray) -> np.ndarray:
    """
    Return the platform acceleration with its linear part from the IMU, (6,) or (N, 6).

    a_O = a_IMU - α × r - ω × (ω × r) moves the IMU point's acceleration to the base origin
    (r = IMU position in B; ω, α from odometry, 0 without), and Pinocchio's spatial
    acceleration is a_O - ω × v.
    """
    out = np.array(accel, dtype=float)
    v, omega, alpha = twist[..., :3], twist[..., 3:], out[..., 3:]
    origin = (imu_accel - np.cross(alpha, imu_position)
              - np.cross(omega, np.cross(omega, imu_position)))
    out[..., :3] = origin - np.cross(omega, v)
    return out
