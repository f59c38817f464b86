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
  acceleration of B's origin,
  v̇ = R_BI (f_I - b) + g_B - ω̇ × p - ω × (ω × p) - ω × v
  (σ ``accel``), with ω, ω̇, v the filter's current estimates (after the gyro update) and
  b the accelerometer bias.

Gravity in B, g_B = R_BI R_WI^T (0, 0, -|g|), comes from the IMU's orientation, low-passed with
``gravity_time_constant`` (a slope changes slowly; orientation noise does not).  The bias b is
estimated while the robot stands still — odometry below ``still_speed`` and the gyro below
``still_rate`` for ``still_time`` — as the running mean of f_I + R_BI^T g_B (what an IMU at
rest measures beyond gravity), over at most ``bias_window`` seconds.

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
    linear_psd, angular_psd
        Process noise on the jerk's rate [m²/s⁷, rad²/s⁷].
    gravity_time_constant
        Low-pass of the gravity direction [s].
    still_speed, still_rate, still_time
        Stillness for the bias: odometry speed [m/s] and turn rate [rad/s], gyro rate
        [rad/s] below these for this long [s].
    bias_window
        Longest averaging of the bias [s].

    """

    odom_linear: float = 0.01
    odom_angular: float = 0.01
    accel: float = 0.02
    gyro: float = 0.002
    linear_psd: float = 1e3
    angular_psd: float = 1e3
    gravity_time_constant: float = 0.5
    still_speed: float = 0.005
    still_rate: float = 0.01
    still_time: float = 0.5
    bias_window: float = 5.0


def _transition(t: float) -> np.ndarray:
    return np.array([[1.0, t, t * t / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]])


def _process_noise(t: float, psd: float) -> np.ndarray:
    q = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            power = 5 - i - j
            q[i, j] = psd * t ** power / (power * math.factorial(2 - i) * math.factorial(2 - j))
    return q


class _Group:
    """Three components (linear or angular) that share a covariance: (3, 3) P, (3, 3) x."""

    def __init__(self, psd: float):
        self.psd = psd
        self.x = np.zeros((3, 3))          # rows ν, ν̇, ν̈; columns the components
        self.p = np.diag([1e4, 1e4, 1e6])
        self.prior = self.p                # the covariance before the latest sample's update
        self.started = False

    def predict(self, t: float) -> None:
        if t > 0.0:
            f = _transition(t)
            self.x = f @ self.x
            self.p = f @ self.p @ f.T + _process_noise(t, self.psd)
        self.prior = self.p

    def update(self, row: int, z: np.ndarray, sigma: float) -> None:
        """Measure state row ``row`` (0: ν, 1: ν̇) of all three components, noise σ."""
        if not self.started:               # the first odometry sample sets ν
            if row == 0:
                self.x = np.zeros((3, 3))
                self.x[0] = z
                self.p = np.diag([sigma * sigma, 1e4, 1e6])
                self.started = True
            return
        p = self.p
        gain = p[:, row] / (p[row, row] + sigma * sigma)
        self.x = self.x + np.outer(gain, z - self.x[row])
        i_kh = np.eye(3)
        i_kh[:, row] -= gain
        self.p = i_kh @ p @ i_kh.T + sigma * sigma * np.outer(gain, gain)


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
        self._linear = _Group(self.noise.linear_psd)
        self._angular = _Group(self.noise.angular_psd)
        self._ns: Optional[int] = None
        self._first_odom: Optional[int] = None
        self._odom_count = 0
        self.gravity: Optional[np.ndarray] = None
        self.bias = np.zeros(3)
        self._bias_weight = 0.0
        self._still_since: Optional[int] = None
        self._last_odom = np.full(6, np.inf)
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
        self._linear.update(0, twist[:3], self.noise.odom_linear)
        self._angular.update(0, twist[3:], self.noise.odom_angular)
        if self._first_odom is None:
            self._first_odom = ns
        self._odom_count += 1
        self._last_odom = twist

    def imu(self, ns: int, rotation: np.ndarray, position: np.ndarray,
            gravity: Optional[np.ndarray], gyro: np.ndarray, specific_force: np.ndarray
            ) -> None:
        """
        Measure one IMU sample at ``ns``.

        Parameters
        ----------
        rotation, position
            R_BI and p (the IMU in B) [-, m].
        gravity
            g_B from the sample's orientation [m/s²], or None without orientation.
        gyro, specific_force
            ω_I [rad/s] and f_I [m/s²] in the IMU frame.

        """
        noise = self.noise
        if gravity is not None:
            if self.gravity is None or self._ns is None:
                self.gravity = np.array(gravity, dtype=float)
            else:
                dt = max((ns - self._ns) * 1e-9, 0.0)
                self.gravity = self.gravity + (-math.expm1(
                    -dt / noise.gravity_time_constant)) * (gravity - self.gravity)
        g_b = self.gravity if self.gravity is not None else self.default_gravity
        self._still(ns, gyro, specific_force, rotation, g_b)
        if self._first_odom is None:
            self._ns = ns if self._ns is None else max(self._ns, ns)
            return                        # no state to measure into before odometry
        self._advance(ns)
        if gyro is not None:
            self._angular.update(0, rotation @ gyro, noise.gyro)
        omega, alpha = self._angular.x[0], self._angular.x[1]
        v = self._linear.x[0]
        measured = (rotation @ (specific_force - self.bias) + g_b
                    - np.cross(alpha, position)
                    - np.cross(omega, np.cross(omega, position)) - np.cross(omega, v))
        self._linear.update(1, measured, noise.accel)

    def _still(self, ns: int, gyro: np.ndarray, specific_force: np.ndarray,
               rotation: np.ndarray, g_b: np.ndarray) -> None:
        """Track stillness; while still, average the accelerometer bias."""
        noise = self.noise
        still = (np.linalg.norm(self._last_odom[:3]) < noise.still_speed
                 and np.linalg.norm(self._last_odom[3:]) < noise.still_rate
                 and (gyro is None or np.linalg.norm(gyro) < noise.still_rate))
        if not still:
            self._still_since = None
            return
        if self._still_since is None:
            self._still_since = ns
        if (ns - self._still_since) * 1e-9 < noise.still_time:
            return
        offset = specific_force + rotation.T @ g_b      # what rest adds to -g in the IMU frame
        self._bias_weight = min(self._bias_weight + 1.0, noise.bias_window * 200.0)
        self.bias = self.bias + (offset - self.bias) / self._bias_weight

    SNAPSHOT_SIZE = 23
    """Floats in a ``snapshot``: time [ns], linear and angular states, gravity, run start."""
    COVARIANCE_SIZE = 36
    """Floats added by ``snapshot(covariances=True)``: P and the prior P of both groups."""

    @property
    def finite(self) -> bool:
        """Return False if the state overflowed (finite inputs, non-finite estimates)."""
        return math.isfinite(float(self._linear.x.sum() + self._angular.x.sum()))

    def snapshot(self, covariances: bool = False) -> np.ndarray:
        """
        Return the filter's state after its latest sample, for ``batch_state``.

        ``covariances``: with the covariances, for ``smoothed_batch``.
        """
        gravity = self.gravity if self.gravity is not None else self.default_gravity
        starts = float(self._snapshots == 0 or not self._started_before)
        self._started_before = self._linear.started
        self._snapshots += 1
        parts = [[float(self._ns - self.origin)], self._linear.x.ravel(),
                 self._angular.x.ravel(), gravity, [starts]]
        if covariances:
            parts += [self._linear.p.ravel(), self._angular.p.ravel(),
                      self._linear.prior.ravel(), self._angular.prior.ravel()]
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
        groups = []
        for offset, cov, prior, psd in ((1, 23, 41, noise.linear_psd),
                                        (10, 32, 50, noise.angular_psd)):
            x = snapshots[:, offset:offset + 9].reshape(n, 3, 3)
            p = snapshots[:, cov:cov + 9].reshape(n, 3, 3)
            p_prior = snapshots[:, prior:prior + 9].reshape(n, 3, 3)
            smoothed = x.copy()
            for e in range(n - 2, -1, -1):
                if starts[e + 1]:
                    continue
                f = _transition(times[e + 1] - times[e])
                gain = np.linalg.solve(p_prior[e + 1], f @ p[e]).T
                smoothed[e] = x[e] + gain @ (smoothed[e + 1] - f @ x[e])
            groups.append((x, p, p_prior, smoothed, psd))
        count = len(rows)
        out = np.zeros((3, count, 6))
        t_query = np.asarray(ns, dtype=float) * 1e-9
        for g, (x, p, p_prior, smoothed, psd) in enumerate(groups):
            columns = slice(3 * g, 3 * g + 3)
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
        f = _transition(dt)
        linear, angular = f @ self._linear.x, f @ self._angular.x
        return (np.concatenate([linear[0], angular[0]]),
                np.concatenate([linear[1], angular[1]]),
                np.concatenate([linear[2], angular[2]]))
