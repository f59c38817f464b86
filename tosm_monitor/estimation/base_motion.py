"""
Platform motion from wheel odometry and an IMU: a Kalman filter on the base twist.

Model (README R9k).  State, per component c of the twist [v; ω] in the base frame B
(REP-103; Pinocchio's convention: the spatial acceleration is the time derivative of these
components), x_c = [ν, ν̇, ν̈] [m/s, m/s², m/s³ or rad/s, rad/s², rad/s³], driven by white
noise of spectral density S on ν⃛ (``linear_psd``, ``angular_psd``) — the constant-jerk model
of ``kalman`` one order down.  Measurements, each at its own rate:

* odometry twist: ν (all six components; σ ``odom_linear``, ``odom_angular``), never
  differentiated raw;
* IMU gyro: ω_B + b_g = R_BI ω_I (σ ``gyro``), b_g its bias, a fourth state of each angular
  component (prior σ ``gyro_bias_prior``, random walk ``gyro_bias_walk``);
* IMU accelerometer: the specific force f_I at the IMU point p gives the spatial linear
  acceleration of B's origin plus the accelerometer bias b (in B),
  v̇ + b = R_BI f_I + g_B - ω̇ × p - ω × (ω × p) - ω × v
  (σ ``accel``, plus the uncertainty of the estimate's ω̇ × p), with ω, ω̇, v the filter's
  current estimates (after the gyro update).  The bias is a fourth state of each linear
  component (prior σ ``bias_prior``, a random walk of density ``bias_walk``): odometry's
  velocity and the integrated accelerations disagree by exactly it, so it is estimated all
  the time, moving or still.

The IMU's noise is also measured from its samples (``_NoiseFloor``: vibration of its mount)
and used where larger than the datasheet's ``accel`` / ``gyro``.

Gravity in B, g_B = R_BI R_WI^T (0, 0, -|g|), comes from the IMU's orientation through a
complementary filter: between samples it turns with the gyro's rate (ġ_B = -ω × g_B, ω the
gyro's less its bias: no lag when the robot turns on a slope), and the orientation pulls it
back with the time constant
``gravity_time_constant`` (its noise averages out; until its weight exceeds 1/n, gravity is the
mean of the n orientations so far, not the first alone).

Between measurements the state is predicted: the estimate at a joint state's stamp is
F(t - t_e) x_e from the latest measurement t_e (the jerk carried for at most the mean interval
between measurements), so odometry at 10 Hz and an IMU at 30 Hz still give a platform state
for every joint state.  The three linear components share their covariance and gains, as do
the two tilt rates; yaw has its own.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import NamedTuple, Optional, Tuple

import numpy as np

__all__ = ['PlatformEstimator', 'PlatformNoise', 'SamplePeriod']

READY_SIGMA = 1.0       # [m/s², rad/s²] σ of ν̇ below which the priors no longer rule it


@dataclass(frozen=True)
class PlatformNoise:
    """
    Noise and tuning of the platform filter (see the module docstring for each term).

    Attributes
    ----------
    odom_linear, odom_angular
        σ of the odometry twist [m/s, rad/s].
    accel, gyro
        σ of one IMU sample: specific force [m/s²], angular velocity [rad/s].
    linear_psd, angular_psd, tilt_psd
        Process noise on the jerk's rate [m²/s⁷, rad²/s⁷] of the linear components, the yaw
        rate ω_z and the tilt rates ω_x, ω_y.  A robot on its wheels cannot roll or pitch
        until it tips (or its suspension gives), so tilt is modelled much stiffer than yaw:
        gyro noise on ω_x, ω_y would otherwise read as angular accelerations about the
        tip-over axes, where the robot's inertia is largest.
    gravity_time_constant
        Low-pass of the gravity direction [s].
    bias_prior
        σ of the accelerometer bias before any sample [m/s²].
    bias_walk
        Spectral density of the bias's random walk [m²/s⁵].
    gyro_bias_prior, gyro_bias_walk
        The same of the gyro's bias [rad/s, rad²/s³]: odometry's angular velocity and the
        gyro's disagree by it (a MEMS gyro's turn-on bias is ~0.01-0.05 rad/s; without
        it, the odometry and the gyro pulling the rates apart would read as angular
        acceleration at each odometry sample).
    imu_noise_window
        Samples over which the IMU's noise is matched to its innovations [-]: the variance
        used is the datasheet's (``accel``, ``gyro``) or what the innovations show beyond
        the filter's own uncertainty, whichever is larger (vibration, a loose mount); 0
        uses the datasheet's alone.

    """

    odom_linear: float = 0.01
    odom_angular: float = 0.01
    accel: float = 0.02
    gyro: float = 0.002
    linear_psd: float = 1e4
    angular_psd: float = 3e2
    tilt_psd: float = 10.0
    gravity_time_constant: float = 0.5
    bias_prior: float = 0.1
    bias_walk: float = 1e-6
    gyro_bias_prior: float = 0.05
    gyro_bias_walk: float = 1e-8
    imu_noise_window: int = 100


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return a × b of two 3-vectors (np.cross costs ~10-30 µs a call on 3-vectors)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _rotate(vector: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate ``vector`` by the rotation vector ``angle`` [rad] (Rodrigues)."""
    theta = math.sqrt(float(angle @ angle))
    if theta < 1e-12:
        return vector + _cross(angle, vector)
    axis = angle / theta
    return (vector * math.cos(theta) + _cross(axis, vector) * math.sin(theta)
            + axis * float(axis @ vector) * (1.0 - math.cos(theta)))


def _transition(t: float) -> np.ndarray:
    return np.array([[1.0, t, t * t / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]])


# Q_ij = S t^(5-i-j) / ((5-i-j) (2-i)! (2-j)!): the exponents and the constant factors.
_Q_POWER = np.array([[5 - i - j for j in range(3)] for i in range(3)], dtype=float)
_Q_FACTOR = 1.0 / np.array([[(5 - i - j) * math.factorial(2 - i) * math.factorial(2 - j)
                             for j in range(3)] for i in range(3)])


def _process_noise(t: float, psd: float) -> np.ndarray:
    return (psd * _Q_FACTOR) * t ** _Q_POWER


# The twist's components in three groups that share a covariance: linear (v_x, v_y, v_z),
# tilt (ω_x, ω_y), yaw (ω_z).
_GROUP_OF = np.array([0, 0, 0, 1, 1, 2])
_LINEAR = 0


class _Groups:
    """
    The filter's state and covariances, all components at once.

    State ``x`` (4, 6): rows ν, ν̇, ν̈ and the bias of the sensor that measures the
    component (the accelerometer's for v, the gyro's for ω), columns the twist's components
    [v; ω].  Covariance ``p`` (3, 4, 4), one per group of ``_GROUP_OF``, so one batched
    product serves every group (written for speed: the three groups were three filters,
    ~3× the numpy calls).
    """

    def __init__(self, noise: 'PlatformNoise'):
        self.psd = np.array([noise.linear_psd, noise.tilt_psd, noise.angular_psd])
        # the bias of each group's sensor: accelerometer (linear), gyro (tilt, yaw)
        self.bias_prior = np.array([noise.bias_prior] + [noise.gyro_bias_prior] * 2)
        # Q(t) = factor · t^power per group; the biases' random walk: walk · t
        self._q_factor = np.zeros((3, 4, 4))
        self._q_factor[:, :3, :3] = self.psd[:, None, None] * _Q_FACTOR
        self._q_factor[:, 3, 3] = [noise.bias_walk] + [noise.gyro_bias_walk] * 2
        self._q_power = np.zeros((3, 4, 4))
        self._q_power[:, :3, :3] = _Q_POWER
        self._q_power[:, 3, 3] = 1.0
        self.x = np.zeros((4, 6))
        self.p = self._p0(np.array([1e2, 1e2, 1e2]))
        self.prior = self.p               # the covariances before the latest sample's update
        self.started = False

    def _p0(self, sigma: np.ndarray) -> np.ndarray:
        p = np.zeros((3, 4, 4))
        p[:, 0, 0] = sigma * sigma
        p[:, 1, 1], p[:, 2, 2] = 1e4, 1e6
        p[:, 3, 3] = self.bias_prior ** 2
        return p

    def predict(self, t: float) -> None:
        if t > 0.0:
            half = t * t / 2.0               # F: constant jerk; the bias stays
            f = np.array([[1.0, t, half, 0.0], [0.0, 1.0, t, 0.0], [0.0, 0.0, 1.0, 0.0],
                          [0.0, 0.0, 0.0, 1.0]])
            self.x = f @ self.x
            self.p = f @ self.p @ f.T + self._q_factor * t ** self._q_power
        self.prior = self.p

    def update(self, kind: '_Measurement', z: np.ndarray,
               variance: Optional[np.ndarray] = None) -> None:
        """
        Measure ``z``: the sum of the state rows ``kind.rows`` of ``kind``'s components.

        ``variance``: the noise per group if not ``kind.variance``.
        """
        if not self.started:               # the first odometry sample sets ν
            if kind.rows == (0,) and kind.first == 0 and kind.last == 3:
                self.x = np.zeros((4, 6))
                self.x[0] = z
                self.p = self._p0(np.sqrt(kind.variance))
                self.started = True
            return
        p = self.p[kind.first:kind.last]
        x = self.x[:, kind.columns]
        if len(kind.rows) == 1:                         # h = e_r: P h, h·x without products
            r = kind.rows[0]
            ph, hx = p[:, :, r], x[r]
            s = ph[:, r]
        else:
            ph, hx = p[:, :, kind.rows].sum(axis=2), x[kind.rows, :].sum(axis=0)
            s = ph[:, kind.rows].sum(axis=1)
        if variance is None:
            variance = kind.variance
        gain = ph / (s + variance)[:, None]              # (groups, 4)
        x = x + gain[kind.groups].T * (z - hx)
        p = p - gain[:, :, None] * ph[:, None, :]        # (I - K h) P, kept symmetric
        p = 0.5 * (p + p.transpose(0, 2, 1))
        if kind.first == 0 and kind.last == 3:
            self.x, self.p = x, p
        else:
            self.x = self.x.copy()
            self.x[:, kind.columns] = x
            self.p = self.p.copy()
            self.p[kind.first:kind.last] = p


class _Measurement(NamedTuple):
    """
    What one kind of measurement sees.

    h = Σ e_r over ``rows`` of the state, for the twist components ``columns`` (whole groups
    ``first`` to ``last`` - 1; ``groups`` each column's group from ``first``), noise
    ``variance`` per group [(m/s)², (m/s²)² or (rad/s)²].
    """

    rows: Tuple[int, ...]
    columns: slice
    first: int
    last: int
    groups: np.ndarray
    variance: np.ndarray
    starts: np.ndarray        # each group's first column
    counts: np.ndarray        # and its number of columns

    @classmethod
    def of(cls, rows: Tuple[int, ...], columns: slice, sigma: Tuple[float, ...]
           ) -> '_Measurement':
        groups = _GROUP_OF[columns] - _GROUP_OF[columns][0]
        first, last = int(_GROUP_OF[columns][0]), int(_GROUP_OF[columns][-1]) + 1
        starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
        counts = np.diff(np.r_[starts, len(groups)]).astype(float)
        return cls(rows, columns, first, last, groups,
                   np.array(sigma, dtype=float)[first:last] ** 2, starts, counts)


class _NoiseFloor:
    """
    The noise of a sensor as its samples show it: from their second differences.

    A rigid body's acceleration and rate change smoothly from one IMU sample to the next,
    so the second difference u_k - 2 u_{k-1} + u_{k-2} of a measured vector is its noise
    (variance 6 σ² for white noise) plus vibration of the mount: whatever changes faster
    than the platform can.  Its exponential mean over ``window`` samples, / 6, per group of
    the measurement (``kind``), is the variance used when larger than the datasheet's.
    Independent of the filter's estimate, so the filter cannot explain vibration away by
    following it.
    """

    def __init__(self, kind: _Measurement, window: int):
        self.kind = kind
        self.window = max(int(window), 0)
        self.level: Optional[np.ndarray] = None       # mean squared 2nd difference / 6
        self.reset()

    def reset(self) -> None:
        """Forget the latest samples (after a gap); the level learned stays."""
        self._last: list = []

    def variance(self, sample: np.ndarray) -> np.ndarray:
        """Add a sample (in B); return the variance per group to use with it."""
        kind = self.kind
        if not self.window:
            return kind.variance
        last = self._last
        if len(last) == 2:
            d2 = sample - 2.0 * last[1] + last[0]
            shown = np.add.reduceat(d2 * d2, kind.starts) / (6.0 * kind.counts)
            self.level = shown if self.level is None else (
                self.level + (shown - self.level) / self.window)
            last.pop(0)
        last.append(sample)
        if self.level is None:
            return kind.variance
        return np.maximum(kind.variance, self.level)


class SamplePeriod:
    """A stream's sample period: the running mean of its intervals [s] (20 samples)."""

    def __init__(self):
        self.period = 0.0
        self.count = 0
        self._last: Optional[int] = None

    def add(self, interval: float) -> float:
        """Add one interval [s]; return the period [s]."""
        self.count = min(self.count + 1, 20)
        self.period += (interval - self.period) / self.count
        return self.period

    def update(self, ns: int) -> float:
        """Add the interval from the previous stamp to ``ns`` (if after it); return the period."""
        if self._last is not None and ns > self._last:
            self.add((ns - self._last) * 1e-9)
        self._last = ns
        return self.period


class PlatformEstimator:
    """
    The platform's twist, acceleration and jerk in B from odometry and IMU samples.

    Parameters
    ----------
    noise
        Noise and tuning (``PlatformNoise``).
    gravity
        Default gravity in B [m/s²] (without IMU, or before its first orientation).
    warmup
        Time from the first odometry sample to the first estimate [s].

    """

    def __init__(self, noise: PlatformNoise, gravity: np.ndarray, warmup: float = 0.05):
        self.noise = noise
        # h, components and σ per group (linear, tilt, yaw) of each kind of measurement
        self._odom_kind = _Measurement.of((0,), slice(0, 6), (
            noise.odom_linear, noise.odom_angular, noise.odom_angular))
        self._gyro_noise = _NoiseFloor(_Measurement.of((0, 3), slice(3, 6), (
            0.0, noise.gyro, noise.gyro)), noise.imu_noise_window)
        self._accel_noise = _NoiseFloor(_Measurement.of((1, 3), slice(0, 3), (
            noise.accel, 0.0, 0.0)), noise.imu_noise_window)
        self.default_gravity = np.array(gravity, dtype=float)
        self.warmup = float(warmup)
        self.origin: Optional[int] = None     # [ns] the first sample's stamp: snapshot times
        self.reset()

    def reset(self) -> None:
        """Forget everything (the next odometry sample starts afresh)."""
        self._state = _Groups(self.noise)
        self._gyro_noise.reset()
        self._accel_noise.reset()
        self._ns: Optional[int] = None
        self._first_odom: Optional[int] = None
        self._odom_count = 0
        self.gravity: Optional[np.ndarray] = None
        self._gravity_ns = 0
        self._gravity_count = 0           # orientations since the first
        self._snapshots = 0
        self._started_before = False
        self._converged = False
        self._intervals = SamplePeriod()  # between measurements

    @property
    def ready(self) -> bool:
        """
        Return True once odometry has warmed the filter up.

        Two odometry samples, ``warmup`` since the first, and the accelerations known to
        ``READY_SIGMA`` (1 σ of every group's ν̇): a run's first estimates, from a few samples
        and the priors, are not margins.
        """
        if not (self._odom_count >= 2 and self._ns is not None
                and (self._ns - self._first_odom) * 1e-9 >= self.warmup - 1e-12):
            return False
        if self._converged:
            return True
        self._converged = bool((self._state.p[:, 1, 1] <= READY_SIGMA ** 2).all())
        return self._converged

    def _advance(self, ns: int) -> None:
        """Predict to ``ns``; a sample stamped before the latest one is applied there."""
        if self.origin is None:
            self.origin = ns
        if self._ns is not None:
            dt = (ns - self._ns) * 1e-9
            if dt <= 0.0:
                return
            self._state.predict(dt)
            self._intervals.add(dt)
        self._ns = ns

    def odometry(self, ns: int, twist: np.ndarray) -> None:
        """Measure the twist [v; ω] in B [m/s, rad/s] at ``ns`` (after the previous sample)."""
        twist = np.asarray(twist, dtype=float)
        self._advance(ns)
        self._state.update(self._odom_kind, twist)
        if self._first_odom is None:
            self._first_odom = ns
        self._odom_count += 1

    def imu(self, ns: int, rotation: np.ndarray, position: np.ndarray,
            gravity: Optional[np.ndarray], gyro: np.ndarray, specific_force: np.ndarray
            ) -> None:
        """
        Measure one IMU sample at ``ns``.

        Parameters
        ----------
        ns
            The sample's stamp [ns].
        rotation, position
            R_BI and p (the IMU in B) [-, m].
        gravity
            g_B from the sample's orientation [m/s²], or None without orientation.
        gyro, specific_force
            ω_I [rad/s] and f_I [m/s²] in the IMU frame.

        """
        noise = self.noise
        if gravity is not None:
            if self.gravity is None:
                self.gravity = np.array(gravity, dtype=float)
                self._gravity_count = 1
            else:
                dt = max((ns - self._gravity_ns) * 1e-9, 0.0)
                # Gravity is fixed in the world: in B it turns at -ω (the gyro's rotation,
                # no lag); the orientation corrects it slowly (its noise averages out).
                rate = (rotation @ gyro - self._state.x[3, 3:] if gyro is not None
                        else self._state.x[0, 3:])
                turned = _rotate(self.gravity, -rate * dt)
                # at first the mean of the orientations so far, until the time constant's
                # low-pass weighs a sample more (one noisy sample would set gravity for τ)
                self._gravity_count += 1
                blend = max(-math.expm1(-dt / noise.gravity_time_constant),
                            1.0 / self._gravity_count)
                self.gravity = turned + blend * (gravity - turned)
            self._gravity_ns = ns
        g_b = self.gravity if self.gravity is not None else self.default_gravity
        if self._first_odom is None:
            if self.origin is None:
                self.origin = ns
            self._ns = ns if self._ns is None else max(self._ns, ns)
            return                        # no state to measure into before odometry
        self._advance(ns)
        state = self._state
        force = rotation @ specific_force
        accel_variance = self._accel_noise.variance(force)
        if gyro is not None:
            rate = rotation @ gyro
            state.update(self._gyro_noise.kind, rate, self._gyro_noise.variance(rate))
        omega, alpha, v = state.x[0, 3:], state.x[1, 3:], state.x[0, :3]
        measured = (force + g_b - _cross(alpha, position)
                    - _cross(omega, _cross(omega, position)) - _cross(omega, v))
        # α × p is taken from the estimate: its uncertainty adds to the accelerometer's
        # (var (α × p)_i = Σ_j C_ij² var α_j, C = -[p]×; the largest component: the three
        # share one covariance), so an uncertain α (a run's start) is not read as v̇.
        tilt, yaw = float(state.p[1, 1, 1]), float(state.p[2, 1, 1])
        px, py, pz = (position * position).tolist()
        lever = max(pz * tilt + py * yaw, pz * tilt + px * yaw, (px + py) * tilt)
        state.update(self._accel_noise.kind, measured, accel_variance + lever)

    @property
    def bias(self) -> np.ndarray:
        """Return the estimated accelerometer bias in B [m/s²]."""
        return self._state.x[3, :3].copy()

    def measured_noise(self) -> Tuple[Optional[float], Optional[float]]:
        """
        Return σ of the accelerometer and of the gyro as their samples show it (or None).

        [m/s², rad/s]: from the second differences (``_NoiseFloor``), the gyro's the larger
        of tilt and yaw; None before three IMU samples or with ``imu_noise_window`` 0.
        """
        accel, gyro = self._accel_noise.level, self._gyro_noise.level
        return (None if accel is None else math.sqrt(max(float(accel[0]), 0.0)),
                None if gyro is None else math.sqrt(max(float(gyro.max()), 0.0)))

    @property
    def jerk_horizon(self) -> float:
        """Return how long ``state_at`` extrapolates the jerk [s] (inf until measured)."""
        return self._intervals.period if self._intervals.count else math.inf

    @property
    def gyro_bias(self) -> np.ndarray:
        """Return the estimated gyro bias in B [rad/s]."""
        return self._state.x[3, 3:].copy()

    SNAPSHOT_SIZE = 24
    """Floats in a ``snapshot``: time [ns], linear and angular states, gravity, run start,
    the jerk's horizon [s] (``state_at``)."""
    COVARIANCE_SIZE = 54
    """Floats added by ``snapshot(covariances=True)``: P and prior P of the three groups."""

    @property
    def finite(self) -> bool:
        """Return False if the state overflowed (finite inputs, non-finite estimates)."""
        return math.isfinite(float(self._state.x.sum()))

    def snapshot(self, covariances: bool = False) -> np.ndarray:
        """
        Return the filter's state after its latest sample, for ``batch_state``.

        ``covariances``: with the covariances, for ``smoothed_batch``.
        """
        gravity = self.gravity if self.gravity is not None else self.default_gravity
        starts = float(self._snapshots == 0 or not self._started_before)
        state = self._state
        self._started_before = state.started
        self._snapshots += 1
        parts = [[float(self._ns - self.origin)], state.x[:3, :3].ravel(),
                 state.x[:3, 3:].ravel(), gravity, [starts, self.jerk_horizon]]
        if covariances:     # of ν, ν̇, ν̈ (the bias is a near-constant the smoother leaves)
            parts += [state.p[:, :3, :3].ravel(), state.prior[:, :3, :3].ravel()]
        return np.concatenate(parts)

    @staticmethod
    def smoothed_batch(snapshots: np.ndarray, rows: np.ndarray, ns: np.ndarray,
                       noise: PlatformNoise
                       ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Return the Rauch-Tung-Striebel estimates (twist, rate, jerk, gravity) at ``ns``.

        ``snapshots`` are every sample's (with covariances), ``rows[k]`` the latest one
        before query k, ``ns`` [ns] counts from ``origin``.  Each query between samples e and
        e + 1 of one run gets F x_e + C (x̂_{e+1} - x⁻_{e+1}), C = P(t|e) F(t_{e+1} - t)ᵀ
        (P⁻_{e+1})⁻¹; after a run's last sample, the smoothed state predicted.  Not causal:
        for post-analysis only.
        """
        n = len(snapshots)
        times = snapshots[:, 0] * 1e-9
        starts = snapshots[:, 22] > 0.0
        x_all = np.concatenate([snapshots[:, 1:10].reshape(n, 3, 3),
                                snapshots[:, 10:19].reshape(n, 3, 3)], axis=2)   # (n, 3, 6)
        count = len(rows)
        out = np.zeros((3, count, 6))
        t_query = np.asarray(ns, dtype=float) * 1e-9
        for columns, cov, psd in ((slice(0, 3), 24, noise.linear_psd),
                                  (slice(3, 5), 33, noise.tilt_psd),
                                  (slice(5, 6), 42, noise.angular_psd)):
            x = x_all[:, :, columns]
            p = snapshots[:, cov:cov + 9].reshape(n, 3, 3)
            p_prior = snapshots[:, cov + 27:cov + 36].reshape(n, 3, 3)
            smoothed = x.copy()
            for e in range(n - 2, -1, -1):
                if starts[e + 1]:
                    continue
                f = _transition(times[e + 1] - times[e])
                gain = np.linalg.solve(p_prior[e + 1], f @ p[e]).T
                smoothed[e] = x[e] + gain @ (smoothed[e + 1] - f @ x[e])
            for k in range(count):
                e = rows[k]
                dt = t_query[k] - times[e]
                linked = e + 1 < n and not starts[e + 1] and dt > 0.0 \
                    and times[e + 1] > t_query[k]
                if not linked:
                    out[:, k, columns] = _transition(dt) @ smoothed[e]
                    continue
                f = _transition(dt)
                p_t = f @ p[e] @ f.T + _process_noise(dt, psd)
                f_next = _transition(times[e + 1] - t_query[k])
                gain = np.linalg.solve(p_prior[e + 1], f_next @ p_t).T
                predicted = f @ x[e]
                out[:, k, columns] = predicted + gain @ (smoothed[e + 1] - f_next @ predicted)
        return out[0], out[1], out[2], snapshots[rows, 19:22]

    @staticmethod
    def batch_state(snapshots: np.ndarray, ns: np.ndarray
                    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (twist, acceleration, jerk, gravity) at the times ``ns``, each (N, 6).

        Each from its ``snapshot`` row, predicted as ``state_at`` does (gravity (N, 3));
        ``ns`` [ns] counts from ``origin`` (exact in float64 for 104 days).
        """
        dt = (np.asarray(ns, dtype=float) - snapshots[:, 0]) * 1e-9
        h = np.minimum(dt, snapshots[:, 23])
        jerk_term = h * dt - 0.5 * h * h
        held = (dt > snapshots[:, 23])[:, None]
        linear = snapshots[:, 1:10].reshape(-1, 3, 3)
        angular = snapshots[:, 10:19].reshape(-1, 3, 3)
        out = []
        for x in (linear, angular):
            out.append((x[:, 0] + dt[:, None] * x[:, 1] + jerk_term[:, None] * x[:, 2],
                        x[:, 1] + h[:, None] * x[:, 2], np.where(held, 0.0, x[:, 2])))
        (v, a, j), (w, alpha, jerk) = out
        return (np.hstack([v, w]), np.hstack([a, alpha]), np.hstack([j, jerk]),
                snapshots[:, 19:22])

    def state_at(self, ns: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (twist, acceleration, jerk) in B at ``ns``, each (6,).

        Predicted from the latest measurement, without changing the filter: at constant
        jerk for up to ``jerk_horizon`` (the mean interval between the platform's
        measurements), then at constant acceleration.  The jerk is the noisiest state; carried
        on over a gap (a 10 Hz odometry sample late) it would make up accelerations.
        """
        dt = 0.0 if self._ns is None else (ns - self._ns) * 1e-9
        x = self._state.x
        h = min(dt, self.jerk_horizon)
        # F(dt) x written out (the same as the matrix product while dt <= the horizon)
        return (x[0] + dt * x[1] + (h * dt - 0.5 * h * h) * x[2], x[1] + h * x[2],
                x[2].copy() if dt <= self.jerk_horizon else np.zeros(6))
