"""
Platform motion from wheel odometry and an IMU: a Kalman filter on the base twist.

Model (README R9k).  State, per component c of the twist [v; ω] in the base frame B
(REP-103; Pinocchio's convention: the spatial acceleration is the time derivative of these
components), x_c = [ν, ν̇, ν̈] [m/s, m/s², m/s³ or rad/s, rad/s², rad/s³], driven by white
noise of spectral density S on ν⃛ (``linear_psd``, ``angular_psd``) — the constant-jerk model
of ``kalman`` one order down.  Measurements, each at its own rate:

* odometry twist: ν (all six components; σ ``odom_linear``, ``odom_angular``), never
  differentiated raw;
* IMU gyro: ω_B = R_BI ω_I (σ ``gyro``);
* IMU accelerometer: the specific force f_I at the IMU point p gives the spatial linear
  acceleration of B's origin plus the accelerometer bias b (in B),
  v̇ + b = R_BI f_I + g_B - ω̇ × p - ω × (ω × p) - ω × v
  (σ ``accel``), with ω, ω̇, v the filter's current estimates (after the gyro update).  The
  bias is a fourth state of each linear component (prior σ ``bias_prior``, a random walk of
  density ``bias_walk``): odometry's velocity and the integrated accelerations disagree by
  exactly it, so it is estimated all the time, moving or still.

Gravity in B, g_B = R_BI R_WI^T (0, 0, -|g|), comes from the IMU's orientation through a
complementary filter: between samples it turns with the gyro's rate (ġ_B = -ω × g_B: no lag
when the robot turns on a slope), and the orientation pulls it back with the time constant
``gravity_time_constant`` (its noise averages out).

Between measurements the state is predicted: the estimate at a joint state's stamp is
F(t - t_e) x_e from the latest measurement t_e, so odometry at 10 Hz and an IMU at 30 Hz
still give a platform state for every joint state.  The three linear (and the three angular)
components share their covariance and gains.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Optional, Tuple

import numpy as np

__all__ = ['PlatformEstimator', 'PlatformNoise']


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


def _rotate(vector: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate ``vector`` by the rotation vector ``angle`` [rad] (Rodrigues)."""
    theta = float(np.linalg.norm(angle))
    if theta < 1e-12:
        return vector + np.cross(angle, vector)
    axis = angle / theta
    return (vector * math.cos(theta) + np.cross(axis, vector) * math.sin(theta)
            + axis * float(axis @ vector) * (1.0 - math.cos(theta)))


def _transition(t: float) -> np.ndarray:
    return np.array([[1.0, t, t * t / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]])


# Q_ij = S t^(5-i-j) / ((5-i-j) (2-i)! (2-j)!): the exponents and the constant factors.
_Q_POWER = np.array([[5 - i - j for j in range(3)] for i in range(3)], dtype=float)
_Q_FACTOR = 1.0 / np.array([[(5 - i - j) * math.factorial(2 - i) * math.factorial(2 - j)
                             for j in range(3)] for i in range(3)])


def _process_noise(t: float, psd: float) -> np.ndarray:
    return (psd * _Q_FACTOR) * t ** _Q_POWER


class _Group:
    """
    Components that share a covariance (the linear ones; tilt; yaw).

    State rows ν, ν̇, ν̈ (and the bias b for the linear group), columns the components.
    """

    def __init__(self, psd: float, bias: Optional[Tuple[float, float]] = None,
                 columns: int = 3):
        self.psd = psd
        self.bias = bias                   # (prior σ, walk density) or None
        self.n = 3 if bias is None else 4
        self.columns = columns
        self.x = np.zeros((self.n, columns))
        self.p = self._p0(1e2)
        self.prior = self.p                # the covariance before the latest sample's update
        self.started = False

    def _p0(self, sigma: float) -> np.ndarray:
        variances = [sigma * sigma, 1e4, 1e6] + ([self.bias[0] ** 2] if self.bias else [])
        return np.diag(variances)

    def predict(self, t: float) -> None:
        if t > 0.0:
            f = _transition(t)
            q = _process_noise(t, self.psd)
            if self.bias:                  # the bias block: identity, a random walk
                f4 = np.eye(4)
                f4[:3, :3] = f
                q4 = np.zeros((4, 4))
                q4[:3, :3] = q
                q4[3, 3] = self.bias[1] * t
                f, q = f4, q4
            self.x = f @ self.x
            self.p = f @ self.p @ f.T + q
        self.prior = self.p

    def update(self, h: np.ndarray, z: np.ndarray, sigma: float) -> None:
        """Measure h·x of all the components (h over the state rows), noise σ."""
        h = h[:self.n]
        if not self.started:               # the first odometry sample sets ν
            if h[0] == 1.0 and not h[1:].any():
                self.x = np.zeros((self.n, self.columns))
                self.x[0] = z
                self.p = self._p0(sigma)
                self.started = True
            return
        p = self.p
        ph = p @ h
        gain = ph / (h @ ph + sigma * sigma)
        self.x = self.x + gain[:, None] * (z - h @ self.x)[None, :]
        p = p - gain[:, None] * ph[None, :]     # (I - K h) P, kept symmetric
        self.p = 0.5 * (p + p.T)


_VELOCITY = np.array([1.0, 0.0, 0.0, 0.0])       # h of a velocity measurement
_ACCELERATION_AND_BIAS = np.array([0.0, 1.0, 0.0, 1.0])   # h of the accelerometer's


class _Angular:
    """The angular components: tilt (ω_x, ω_y) and yaw (ω_z), each with its process noise."""

    def __init__(self, tilt_psd: float, yaw_psd: float):
        self.tilt = _Group(tilt_psd, columns=2)
        self.yaw = _Group(yaw_psd, columns=1)

    @property
    def x(self) -> np.ndarray:
        return np.hstack([self.tilt.x, self.yaw.x])

    @property
    def started(self) -> bool:
        return self.yaw.started

    def predict(self, t: float) -> None:
        self.tilt.predict(t)
        self.yaw.predict(t)

    def update(self, h: np.ndarray, z: np.ndarray, sigma: float) -> None:
        self.tilt.update(h, z[:2], sigma)
        self.yaw.update(h, z[2:], sigma)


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
        self.default_gravity = np.array(gravity, dtype=float)
        self.warmup = float(warmup)
        self.origin: Optional[int] = None     # [ns] the first sample's stamp: snapshot times
        self.reset()

    def reset(self) -> None:
        """Forget everything (the next odometry sample starts afresh)."""
        self._linear = _Group(self.noise.linear_psd,
                              (self.noise.bias_prior, self.noise.bias_walk))
        self._angular = _Angular(self.noise.tilt_psd, self.noise.angular_psd)
        self._ns: Optional[int] = None
        self._first_odom: Optional[int] = None
        self._odom_count = 0
        self.gravity: Optional[np.ndarray] = None
        self._gravity_ns = 0
        self._snapshots = 0
        self._started_before = False

    @property
    def ready(self) -> bool:
        """Return True once odometry has warmed the filter up."""
        return (self._odom_count >= 2 and self._ns is not None
                and (self._ns - self._first_odom) * 1e-9 >= self.warmup - 1e-12)

    def _advance(self, ns: int) -> None:
        """Predict to ``ns``; a sample stamped before the latest one is applied there."""
        if self.origin is None:
            self.origin = ns
        if self._ns is not None:
            dt = (ns - self._ns) * 1e-9
            if dt <= 0.0:
                return
            self._linear.predict(dt)
            self._angular.predict(dt)
        self._ns = ns

    def odometry(self, ns: int, twist: np.ndarray) -> None:
        """Measure the twist [v; ω] in B [m/s, rad/s] at ``ns`` (after the previous sample)."""
        twist = np.asarray(twist, dtype=float)
        self._advance(ns)
        self._linear.update(_VELOCITY, twist[:3], self.noise.odom_linear)
        self._angular.update(_VELOCITY, twist[3:], self.noise.odom_angular)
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
            else:
                dt = max((ns - self._gravity_ns) * 1e-9, 0.0)
                # Gravity is fixed in the world: in B it turns at -ω (the gyro's rotation,
                # no lag); the orientation corrects it slowly (its noise averages out).
                rate = rotation @ gyro if gyro is not None else self._angular.x[0]
                turned = _rotate(self.gravity, -rate * dt)
                blend = -math.expm1(-dt / noise.gravity_time_constant)
                self.gravity = turned + blend * (gravity - turned)
            self._gravity_ns = ns
        g_b = self.gravity if self.gravity is not None else self.default_gravity
        if self._first_odom is None:
            self._ns = ns if self._ns is None else max(self._ns, ns)
            return                        # no state to measure into before odometry
        self._advance(ns)
        if gyro is not None:
            self._angular.update(_VELOCITY, rotation @ gyro, noise.gyro)
        omega, alpha = self._angular.x[0], self._angular.x[1]
        v = self._linear.x[0]
        measured = (rotation @ specific_force + g_b - np.cross(alpha, position)
                    - np.cross(omega, np.cross(omega, position)) - np.cross(omega, v))
        self._linear.update(_ACCELERATION_AND_BIAS, measured, noise.accel)

    @property
    def bias(self) -> np.ndarray:
        """Return the estimated accelerometer bias in B [m/s²]."""
        return self._linear.x[3].copy()

    SNAPSHOT_SIZE = 23
    """Floats in a ``snapshot``: time [ns], linear and angular states, gravity, run start."""
    COVARIANCE_SIZE = 54
    """Floats added by ``snapshot(covariances=True)``: P and prior P of the three groups."""

    @property
    def finite(self) -> bool:
        """Return False if the state overflowed (finite inputs, non-finite estimates)."""
        angular = self._angular
        return math.isfinite(float(self._linear.x.sum() + angular.tilt.x.sum()
                                   + angular.yaw.x.sum()))

    def snapshot(self, covariances: bool = False) -> np.ndarray:
        """
        Return the filter's state after its latest sample, for ``batch_state``.

        ``covariances``: with the covariances, for ``smoothed_batch``.
        """
        gravity = self.gravity if self.gravity is not None else self.default_gravity
        starts = float(self._snapshots == 0 or not self._started_before)
        self._started_before = self._linear.started
        self._snapshots += 1
        linear = self._linear
        parts = [[float(self._ns - self.origin)], linear.x[:3].ravel(),
                 self._angular.x.ravel(), gravity, [starts]]
        if covariances:     # of ν, ν̇, ν̈ (the bias is a near-constant the smoother leaves)
            tilt, yaw = self._angular.tilt, self._angular.yaw
            parts += [linear.p[:3, :3].ravel(), tilt.p.ravel(), yaw.p.ravel(),
                      linear.prior[:3, :3].ravel(), tilt.prior.ravel(), yaw.prior.ravel()]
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
        for columns, cov, psd in ((slice(0, 3), 23, noise.linear_psd),
                                  (slice(3, 5), 32, noise.tilt_psd),
                                  (slice(5, 6), 41, noise.angular_psd)):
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
        linear = snapshots[:, 1:10].reshape(-1, 3, 3)
        angular = snapshots[:, 10:19].reshape(-1, 3, 3)
        out = []
        for x in (linear, angular):
            out.append((x[:, 0] + dt[:, None] * x[:, 1] + (dt * dt / 2.0)[:, None] * x[:, 2],
                        x[:, 1] + dt[:, None] * x[:, 2], x[:, 2]))
        (v, a, j), (w, alpha, jerk) = out
        return (np.hstack([v, w]), np.hstack([a, alpha]), np.hstack([j, jerk]),
                snapshots[:, 19:22])

    def state_at(self, ns: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (twist, acceleration, jerk) in B at ``ns``, each (6,).

        Predicted from the latest measurement, without changing the filter.
        """
        dt = 0.0 if self._ns is None else (ns - self._ns) * 1e-9
        x = np.hstack([self._linear.x[:3], self._angular.tilt.x, self._angular.yaw.x])
        # F(dt) x written out: the same as the matrix product, one pass over (3, 6)
        return (x[0] + dt * (x[1] + 0.5 * dt * x[2]), x[1] + dt * x[2], x[2].copy())
