"""
Sensor models: a MuJoCo truth run seen through joint encoders, wheel odometry and an IMU.

``make_streams(run, model, seed)`` turns a ``accuracy_scenarios.TruthRun`` into the sample
streams the monitor takes (``tosm_monitor.conversions``' JointStateSample, OdometrySample and
ImuSample), seeded with a numpy Generator per sensor (changing one sensor's settings leaves
the others' noise as it was).

Timing is exact: the truth is recorded at every 0.5 ms MuJoCo step, and each sensor samples
at the step nearest to each tick of its own clock k / rate — exactly on a tick for every rate
whose period is a multiple of 0.5 ms (1 kHz, 500 Hz, 200 Hz, 50 Hz, 10 Hz); a 30 Hz clock
falls within ±0.25 ms of its nominal ticks (the step times are then the true sample times).
Stamps: an epoch (``epoch_ns``, 1.7e9 s) plus the true sample time, plus for the joint
encoders a uniform jitter of ±``joint_jitter`` (the value is still the one at the true
time: the stamp is wrong, not the value), as integer ``stamp_ns`` and float ``stamp``
(sec + nanosec · 1e-9, as ``conversions`` makes them).

Models (``SENSOR_MODELS``, ``sensor_model(name, **changes)``):

* ``noise_free``: exact values (positions, measured velocities, twist, specific force,
  angular velocity, orientation) at 500 Hz joints, 50 Hz odometry, 200 Hz IMU;
* ``realistic``: encoders of 19 bits per revolution (positions rounded to multiples of
  2π / 2^19 rad; prismatic joints to 1 µm), joint velocity noise σ = 0.01 rad/s (prismatic
  0.001 m/s), joint stamps jittered by ±0.1 ms (uniform); odometry twist noise σ = 0.005 m/s
  and 0.005 rad/s on the planar components (v_x, v_y, ω_z; the others are reported 0, as a
  wheel odometry does); IMU accelerometer noise σ = 0.02 m/s² plus a constant bias per axis
  of magnitude uniform in [0.02, 0.05] m/s² with a random sign, gyro σ = 0.002 rad/s,
  orientation noise a rotation by a random vector of σ = 0.2° per axis (IMU frame);
* ``realistic_no_velocity``: the same, JointState without velocities;
* ``slow``: ``realistic`` at 1 kHz joints, 10 Hz odometry, 30 Hz IMU.

The IMU orientation follows REP-145: the IMU frame relative to a gravity-aligned frame (z
against gravity; on the slope that is not MuJoCo's world z); the specific force is MuJoCo's
accelerometer (+|g| up at rest).  ``ImuSample`` has no angular velocity field (yet): the
measured angular velocities are in ``Streams.imu_angular_velocity`` and go into the samples
only if ``ImuSample`` has an ``angular_velocity`` field.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from typing import Dict, List, Optional, Tuple

import numpy as np

from tosm_monitor.conversions import ImuSample, JointStateSample, OdometrySample

__all__ = ['SENSOR_MODELS', 'SensorModel', 'Streams', 'make_streams', 'matrix_to_quaternion',
           'quaternion_to_matrix', 'rotation_vector_to_matrix', 'sensor_model']

REVOLUTE_BITS = 19
PRISMATIC_RESOLUTION = 1e-6     # [m] (a linear encoder of 1 µm)
EPOCH_NS = 1_700_000_000 * 1_000_000_000
IMU_HAS_ANGULAR_VELOCITY = 'angular_velocity' in ImuSample._fields


@dataclass(frozen=True)
class SensorModel:
    """
    Rates, resolution, noise and timing of the robot's sensors.

    Attributes
    ----------
    name
        Label.
    joint_rate, odom_rate, imu_rate
        Sample rates [Hz].
    velocities
        JointState carries velocities.
    revolute_bits
        Encoder resolution: positions rounded to 2π / 2^bits [rad] (None: exact).
    prismatic_resolution
        The same for prismatic joints [m] (None: exact).
    velocity_sigma, prismatic_velocity_sigma
        σ of the joint velocity noise [rad/s, m/s].
    joint_jitter
        Joint stamps: true time + uniform(-jitter, +jitter) [s].
    odom_jitter, imu_jitter
        The same for odometry and IMU stamps [s].
    odom_linear_sigma, odom_angular_sigma
        σ of the odometry twist noise [m/s, rad/s].
    odom_planar
        Odometry reports v_x, v_y, ω_z only (v_z, ω_x, ω_y = 0), as wheel odometry does.
    accel_sigma
        σ of the accelerometer noise [m/s²].
    accel_bias
        (lowest, highest) magnitude of the constant accelerometer bias per axis, each with a
        random sign [m/s²].
    gyro_sigma
        σ of the gyro noise [rad/s].
    orientation_sigma_deg
        σ per axis of the random rotation added to the orientation [deg].
    epoch_ns
        Stamp of the run's time 0 [ns].

    """

    name: str = 'custom'
    joint_rate: float = 500.0
    odom_rate: float = 50.0
    imu_rate: float = 200.0
    velocities: bool = True
    revolute_bits: Optional[int] = None
    prismatic_resolution: Optional[float] = None
    velocity_sigma: float = 0.0
    prismatic_velocity_sigma: float = 0.0
    joint_jitter: float = 0.0
    odom_jitter: float = 0.0
    imu_jitter: float = 0.0
    odom_linear_sigma: float = 0.0
    odom_angular_sigma: float = 0.0
    odom_planar: bool = True
    accel_sigma: float = 0.0
    accel_bias: Tuple[float, float] = (0.0, 0.0)
    gyro_sigma: float = 0.0
    orientation_sigma_deg: float = 0.0
    epoch_ns: int = EPOCH_NS

    @property
    def noise_free(self) -> bool:
        """Return True if the model adds no noise, rounding or jitter."""
        return (self.revolute_bits is None and self.prismatic_resolution is None
                and not any((self.velocity_sigma, self.prismatic_velocity_sigma,
                             self.joint_jitter, self.odom_jitter, self.imu_jitter,
                             self.odom_linear_sigma, self.odom_angular_sigma, self.accel_sigma,
                             self.accel_bias[1], self.gyro_sigma,
                             self.orientation_sigma_deg)))


_REALISTIC = SensorModel(
    'realistic', revolute_bits=REVOLUTE_BITS, prismatic_resolution=PRISMATIC_RESOLUTION,
    velocity_sigma=0.01, prismatic_velocity_sigma=0.001, joint_jitter=1e-4,
    odom_linear_sigma=0.005, odom_angular_sigma=0.005, accel_sigma=0.02,
    accel_bias=(0.02, 0.05), gyro_sigma=0.002, orientation_sigma_deg=0.2)

SENSOR_MODELS: Dict[str, SensorModel] = {
    'noise_free': SensorModel('noise_free'),
    'realistic': _REALISTIC,
    'realistic_no_velocity': replace(_REALISTIC, name='realistic_no_velocity',
                                     velocities=False),
    'slow': replace(_REALISTIC, name='slow', joint_rate=1000.0, odom_rate=10.0,
                    imu_rate=30.0),
}


def sensor_model(name: str, **changes) -> SensorModel:
    """Return the named model (``SENSOR_MODELS``), with ``changes`` to its fields."""
    if name not in SENSOR_MODELS:
        raise ValueError(f'unknown sensor model {name!r}; one of {list(SENSOR_MODELS)}')
    model = SENSOR_MODELS[name]
    return replace(model, **changes) if changes else model


# -- rotations -------------------------------------------------------------------------------

def quaternion_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """Return the (N, 3, 3) rotations of (N, 4) unit quaternions (w, x, y, z)."""
    q = np.asarray(wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Return (N, 4) unit quaternions (x, y, z, w), w >= 0, of (N, 3, 3) rotations."""
    r = np.asarray(rotation, dtype=float).reshape(-1, 3, 3)
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    candidates = np.stack([  # 4 |q_k|² for k = w, x, y, z
        1 + trace, 1 + 2 * r[:, 0, 0] - trace, 1 + 2 * r[:, 1, 1] - trace,
        1 + 2 * r[:, 2, 2] - trace], axis=1)
    best = candidates.argmax(axis=1)
    out = np.empty((len(r), 4))      # (w, x, y, z)
    for k in range(4):
        rows = best == k
        if not rows.any():
            continue
        m = r[rows]
        s = 2.0 * np.sqrt(candidates[rows, k])       # 4 |q_k|
        if k == 0:
            q = [s / 4, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                 (m[:, 1, 0] - m[:, 0, 1]) / s]
        elif k == 1:
            q = [(m[:, 2, 1] - m[:, 1, 2]) / s, s / 4, (m[:, 0, 1] + m[:, 1, 0]) / s,
                 (m[:, 0, 2] + m[:, 2, 0]) / s]
        elif k == 2:
            q = [(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, s / 4,
                 (m[:, 1, 2] + m[:, 2, 1]) / s]
        else:
            q = [(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                 (m[:, 1, 2] + m[:, 2, 1]) / s, s / 4]
        out[rows] = np.stack(q, axis=1)
    out[out[:, 0] < 0] *= -1.0
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out[:, [1, 2, 3, 0]]


def rotation_vector_to_matrix(vectors: np.ndarray) -> np.ndarray:
    """Return the (N, 3, 3) rotations exp([v]×) of (N, 3) rotation vectors [rad]."""
    v = np.asarray(vectors, dtype=float).reshape(-1, 3)
    angle = np.linalg.norm(v, axis=1)
    safe = np.where(angle > 0.0, angle, 1.0)
    axis = v / safe[:, None]
    k = np.zeros((len(v), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * k + (1.0 - cos) * (k @ k)


# -- streams ---------------------------------------------------------------------------------

@dataclass
class Streams:
    """
    The sample streams of one truth run through one sensor model.

    Attributes
    ----------
    model
        The sensor model.
    joint_states, odometry, imu
        The samples, in time order.
    joint_rows, odom_rows, imu_rows
        The truth run's row (MuJoCo step) each sample was taken at.
    joint_time
        True sample time of each joint state [s] (the stamps may be jittered).
    imu_angular_velocity
        (M, 3) measured angular velocity of each IMU sample, IMU frame [rad/s].
    imu_bias
        (3,) the accelerometer's constant bias [m/s²].
    quantum
        (n,) position resolution per joint [rad or m] (0: exact).
    joint_jitter_ns
        Stamp minus true time of each joint state [ns].

    """

    model: SensorModel
    joint_states: List[JointStateSample]
    joint_rows: np.ndarray
    joint_time: np.ndarray
    odometry: List[OdometrySample]
    odom_rows: np.ndarray
    imu: List[ImuSample]
    imu_rows: np.ndarray
    imu_angular_velocity: np.ndarray
    imu_bias: np.ndarray
    quantum: np.ndarray
    joint_jitter_ns: np.ndarray
    _events: Optional[list] = field(default=None, repr=False)

    def events(self) -> List[Tuple[str, int, object]]:
        """
        Return every sample as (kind, index in its stream, sample) in true time order.

        kind is 'odom', 'imu' or 'joint'; at equal true times odometry comes first, then the
        IMU, then the joint state (so a joint state is evaluated with the newest data).
        """
        if self._events is None:
            merged = ([(int(r), 0, 'odom', k, s) for k, (r, s)
                       in enumerate(zip(self.odom_rows, self.odometry))]
                      + [(int(r), 1, 'imu', k, s) for k, (r, s)
                         in enumerate(zip(self.imu_rows, self.imu))]
                      + [(int(r), 2, 'joint', k, s) for k, (r, s)
                         in enumerate(zip(self.joint_rows, self.joint_states))])
            merged.sort(key=lambda event: (event[0], event[1]))
            self._events = [(kind, k, sample) for _, _, kind, k, sample in merged]
        return self._events


def sample_rows(rate: float, count: int, timestep: float) -> np.ndarray:
    """Return the steps nearest to the ticks k / rate of a clock, within ``count`` steps."""
    ticks = np.arange(int(math.floor((count - 1) * timestep * rate + 1e-9)) + 1)
    rows = np.round(ticks / (rate * timestep)).astype(np.int64)
    rows = rows[rows < count]
    assert np.all(np.diff(rows) > 0), 'sensor clock faster than the MuJoCo step'
    return rows


def _stamps(epoch_ns: int, true_ns: np.ndarray, jitter: float, rng: np.random.Generator
            ) -> Tuple[np.ndarray, List[int], List[float]]:
    offsets = (np.round(rng.uniform(-jitter, jitter, len(true_ns)) * 1e9).astype(np.int64)
               if jitter > 0.0 else np.zeros(len(true_ns), dtype=np.int64))
    stamps_ns = [epoch_ns + int(t) + int(o) for t, o in zip(true_ns, offsets)]
    stamps = [ns // 1_000_000_000 + (ns % 1_000_000_000) * 1e-9 for ns in stamps_ns]
    return offsets, stamps_ns, stamps


def make_streams(run, model: SensorModel, seed: int = 0) -> Streams:
    """
    Return the streams of ``run`` (an ``accuracy_scenarios.TruthRun``) seen by ``model``.

    ``seed`` seeds one numpy Generator per sensor (joints, odometry, IMU):
    ``np.random.default_rng([seed, k])``.
    """
    rec = run.recording
    count, dt = len(rec.time), rec.timestep
    joints_rng, odom_rng, imu_rng = (np.random.default_rng([seed, k]) for k in range(3))

    # Joint states
    rows = sample_rows(model.joint_rate, count, dt)
    prismatic = np.asarray(run.prismatic, dtype=bool)
    quantum = np.where(prismatic, model.prismatic_resolution or 0.0,
                       0.0 if model.revolute_bits is None
                       else 2.0 * math.pi / 2 ** model.revolute_bits)
    q = rec.q[rows].copy()
    rounded = quantum > 0.0
    if rounded.any():
        q[:, rounded] = np.round(q[:, rounded] / quantum[rounded]) * quantum[rounded]
    dq = None
    if model.velocities:
        sigma = np.where(prismatic, model.prismatic_velocity_sigma, model.velocity_sigma)
        dq = rec.dq[rows] + joints_rng.standard_normal(q.shape) * sigma
    jitter_ns, stamps_ns, stamps = _stamps(model.epoch_ns, run.time_ns[rows],
                                           model.joint_jitter, joints_rng)
    names = tuple(run.joint_names)
    joint_states = [JointStateSample(stamps[k], names, q[k], None if dq is None else dq[k],
                                     stamps_ns[k]) for k in range(len(rows))]

    # Odometry: the base twist in the base frame (child frame = base frame)
    odom_rows = sample_rows(model.odom_rate, count, dt)
    twist = rec.twist[odom_rows].copy()
    if model.odom_planar:
        twist[:, [2, 3, 4]] = 0.0
    linear = [0, 1] if model.odom_planar else [0, 1, 2]
    angular = [5] if model.odom_planar else [3, 4, 5]
    twist[:, linear] += odom_rng.standard_normal((len(odom_rows), len(linear))) \
        * model.odom_linear_sigma
    twist[:, angular] += odom_rng.standard_normal((len(odom_rows), len(angular))) \
        * model.odom_angular_sigma
    _, odom_ns, odom_stamps = _stamps(model.epoch_ns, run.time_ns[odom_rows],
                                      model.odom_jitter, odom_rng)
    odometry = [OdometrySample(odom_stamps[k], run.base_frame, twist[k], odom_ns[k])
                for k in range(len(odom_rows))]

    # IMU: orientation relative to the gravity-aligned frame, specific force, angular velocity
    imu_rows = sample_rows(model.imu_rate, count, dt)
    low, high = model.accel_bias
    bias = (imu_rng.uniform(low, high, 3) * imu_rng.choice([-1.0, 1.0], 3) if high > 0.0
            else np.zeros(3))
    in_gravity_frame = run.gravity_frame.T @ quaternion_to_matrix(rec.imu_quat[imu_rows])
    sigma = math.radians(model.orientation_sigma_deg)
    if sigma > 0.0:
        in_gravity_frame = in_gravity_frame @ rotation_vector_to_matrix(
            imu_rng.standard_normal((len(imu_rows), 3)) * sigma)
    orientation = matrix_to_quaternion(in_gravity_frame)
    accel = (rec.imu_accel[imu_rows] + bias
             + imu_rng.standard_normal((len(imu_rows), 3)) * model.accel_sigma)
    gyro = rec.imu_gyro[imu_rows] + imu_rng.standard_normal((len(imu_rows), 3)) \
        * model.gyro_sigma
    _, imu_ns, imu_stamps = _stamps(model.epoch_ns, run.time_ns[imu_rows], model.imu_jitter,
                                    imu_rng)
    extra = ({'angular_velocity': None} if IMU_HAS_ANGULAR_VELOCITY else {})
    imu = []
    for k in range(len(imu_rows)):
        if extra:
            extra['angular_velocity'] = gyro[k]
        imu.append(ImuSample(imu_stamps[k], run.imu_frame, orientation[k], accel[k],
                             imu_ns[k], **extra))
    return Streams(model, joint_states, rows, rec.time[rows], odometry, odom_rows, imu,
                   imu_rows, gyro, bias, quantum, jitter_ns)
