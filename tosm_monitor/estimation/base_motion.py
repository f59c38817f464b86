"""
Platform motion from wheel odometry and an IMU: a Kalman filter on the base twist.

Model (README R9k).  State: per component c of the twist [v; ω] in the base frame B (REP-103;
Pinocchio's convention: the spatial acceleration is the time derivative of these components)
x_c = [ν, ν̇, ν̈, b] [m/s, m/s², m/s³ or rad/s, rad/s², rad/s³; b the bias of the sensor that
measures the component], ν driven by white noise of spectral density S on ν⃛ — the
constant-jerk model of ``kalman`` one order down — with one covariance over all 24 states.
Eight motion models are mixed by an interacting multiple model filter (``_Modes``): each of
three mode groups (v_x; v_y, v_z, ω_x, ω_y; ω_z) manoeuvring (S = ``linear_psd`` for v,
``tilt_psd`` for ω_x, ω_y, ``angular_psd`` for ω_z) or cruising (``quiet_ratio`` × S),
weighed by how well each predicted the samples.  Measurements, each at its own rate:

* odometry twist: ν (all six components; σ ``odom_linear``, ``odom_angular``), never
  differentiated raw;
* IMU gyro: ω_B + b_g = R_BI ω_I (σ ``gyro``), b_g the gyro's bias (prior σ
  ``gyro_bias_prior``, random walk ``gyro_bias_walk``);
* IMU accelerometer: the specific force f_I at the IMU point p gives the spatial linear
  acceleration of B's origin, the angular acceleration through the lever arm and the
  accelerometer bias b (in B),
  v̇ + ω̇ × p + b = R_BI f_I + g_B - ω × (ω × p) - ω × v
  (σ ``accel``), with ω and v the filter's current estimates (after the gyro update): one
  measurement of linear and angular acceleration together, so a yaw acceleration seen 0.4
  m off the axis is not read as a linear one.  The bias (prior σ ``bias_prior``, a random
  walk of density ``bias_walk``): odometry's velocity and the integrated accelerations
  disagree by exactly it, so it is estimated all the time, moving or still.

The IMU's noise is measured from its samples (``_ImuNoise``: vibration of its mount, or a
sensor better than its datasheet) and weighs it instead of the datasheet's ``accel`` /
``gyro``.

Gravity in B, g_B = R_BI R_WI^T (0, 0, -|g|), comes from the IMU's orientation through a
complementary filter: between samples it turns with the gyro's rate (ġ_B = -ω × g_B, ω the
gyro's less its bias: no lag when the robot turns on a slope), and the orientation pulls it
back with the time constant
``gravity_time_constant`` (its noise averages out; until its weight exceeds 1/n, gravity is the
mean of the n orientations so far, not the first alone).

Between measurements the state is predicted: the estimate at a joint state's stamp is
F(t - t_e) x_e from the latest measurement t_e (the jerk carried for at most the median interval
between measurements), so odometry at 10 Hz and an IMU at 30 Hz still give a platform state
for every joint state.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math
import statistics
from typing import Hashable, NamedTuple, Optional, Tuple

import numpy as np

from tosm_monitor.estimation import imm_kernels

__all__ = ['PlatformEstimator', 'PlatformNoise', 'PlatformState', 'SamplePeriod']

READY_SIGMA = 1.0       # [m/s², rad/s²] σ of ν̇ below which the priors no longer rule it
SETTLED_RATIO = 0.9     # [-] ν̇'s variance kept this much of itself over an odometry interval
MEASURED_NOISE_FLOOR = 0.01   # [-] the IMU's measured σ is used down to this × the datasheet's
VIBRATION_FACTOR = 3.0  # [-] measured IMU σ beyond this × the datasheet's: the mount's
ROBUST_ITERATIONS = 3   # variational Bayes steps of the Student-t update (``imm_kernels``)
NOISE_KNOWN = 8        # second differences after which the IMU's measured noise is known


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
        rate ω_z and the tilt rates ω_x, ω_y while the platform manoeuvres.  A robot on its
        wheels cannot roll or pitch until it tips (or its suspension gives), so tilt is
        modelled much stiffer than yaw: gyro noise on ω_x, ω_y would otherwise read as
        angular accelerations about the tip-over axes, where the robot's inertia is largest.
        With an IMU (the eight models).  ``linear_psd`` defaults to 1e3 (1e4 until
        2026-12-25): an accelerometer off the yaw axis sees v̇_x and the yaw acceleration
        through its lever arm as one sum, and at 1e4 the v_x model's broader prediction lost
        a drive ramp's small change to the yaw-manoeuvring model (README R9k, *Accuracy*).
    linear_psd_without_imu
        ``linear_psd`` of the one model that runs while no IMU sample has come (odometry
        alone) [m²/s⁷].  The PSD sets what the filter follows through its measurements: from
        an accelerometer at 200 Hz, 1e3 still gives the acceleration ~24 Hz of bandwidth;
        from 50 Hz velocities alone, 1e4 gives ~6.5 Hz, and 1e3 lagged every braking onset
        (the sample bags' brakes: 8.8 → 13.9% of TOM_norm).
    quiet_ratio
        The same while it cruises, as a fraction of the manoeuvring PSD [-].  With an IMU
        the filter runs every combination of cruising and manoeuvring mode groups and weighs
        them by how well each predicts the samples (``_Modes``): quiet while the platform's
        acceleration changes slowly, agile at once when it changes fast; from odometry
        alone the all-manoeuvring model runs alone.
    quiet_time, manoeuvre_time
        Mean time a mode group stays cruising, manoeuvring [s]: the rates 1 / time of a
        two-state Markov chain, whose switching probabilities over a step dt
        (``_Modes._switching``) each group's mode follows.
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
        Samples over which the IMU's noise is measured from its second differences [-]
        (``_ImuNoise``): the filter weighs the IMU by the measured noise, above the
        datasheet's ``accel`` / ``gyro`` when the mount vibrates, below it (down to
        ``MEASURED_NOISE_FLOOR`` of it) when the sensor is better; 0 uses the datasheet's.
    imu_outlier_dof
        The IMU's noise is Student-t with this many degrees of freedom ν [-]
        (``imm_kernels`` robust variance): samples far from the prediction — jolts of the
        mount — are weighed down instead of followed; 0 = Gaussian noise (every sample
        weighed alike).

    """

    odom_linear: float = 0.01
    odom_angular: float = 0.01
    accel: float = 0.02
    gyro: float = 0.002
    linear_psd: float = 1e3
    linear_psd_without_imu: float = 1e4
    angular_psd: float = 3e3
    tilt_psd: float = 10.0
    gravity_time_constant: float = 0.5
    bias_prior: float = 0.1
    bias_walk: float = 1e-6
    gyro_bias_prior: float = 0.05
    gyro_bias_walk: float = 1e-8
    imu_noise_window: int = 100
    imu_outlier_dof: float = 4.0
    quiet_ratio: float = 1e-3
    quiet_time: float = 2.0
    manoeuvre_time: float = 0.5


def _transitions(t: np.ndarray) -> np.ndarray:
    """Return F(t) = [[1, t, t²/2], [0, 1, t], [0, 0, 1]] of every interval of ``t``, (n, 3, 3)."""
    f = np.zeros((len(t), 3, 3))
    f[:, 0, 0] = f[:, 1, 1] = f[:, 2, 2] = 1.0
    f[:, 0, 1] = f[:, 1, 2] = t
    f[:, 0, 2] = t * t / 2.0
    return f


# Q_ij = S t^(5-i-j) / ((5-i-j) (2-i)! (2-j)!): the exponents and the constant factors.
_Q_POWER = np.array([[5 - i - j for j in range(3)] for i in range(3)], dtype=float)
_Q_FACTOR = 1.0 / np.array([[(5 - i - j) * math.factorial(2 - i) * math.factorial(2 - j)
                             for j in range(3)] for i in range(3)])


def _process_noise(t, psd):
    """Return Q(t) of spectral density ``psd``, (..., 3, 3); both broadcast (numbers or arrays)."""
    return (psd * _Q_FACTOR) * t ** _Q_POWER


# The twist's components in three groups that share their noise parameters (process noise,
# sensor σ): linear (v_x, v_y, v_z), tilt (ω_x, ω_y), yaw (ω_z).
_GROUP_OF = np.array([0, 0, 0, 1, 1, 2])


# The state vector: row r (ν, ν̇, ν̈, the bias of the sensor that measures the component) of
# component c of the twist (v_x, v_y, v_z, ω_x, ω_y, ω_z) at index 4 c + r.
_SIZE = 24
_ROWS = 4
_RATE_ROWS = np.arange(6) * _ROWS + 1              # the ν̇ of each component
_JERK_ROWS = _RATE_ROWS + 1                        # and its ν̈
# The motion models: each mode group — v_x; the motions a base on its wheels makes only when
# it slips, tips or its ground or suspension moves (v_y, v_z, ω_x, ω_y: a differential or
# Ackermann drive has no lateral wheel motion); the yaw rate ω_z — manoeuvring (its bit set,
# the first group the highest bit) or cruising.
_MODE_GROUP_OF = np.array([0, 1, 1, 1, 1, 2])
_MODE_GROUPS = 3
_MODELS = 2 ** _MODE_GROUPS
_ALL_MANOEUVRING = _MODELS - 1
_MANOEUVRING = np.array([[(m >> (_MODE_GROUPS - 1 - g)) & 1 for g in range(_MODE_GROUPS)]
                         for m in range(_MODELS)])


def _q_powers() -> np.ndarray:
    """
    Return the exponents of t in Q(t) = factor · t^power (24, 24), block-diagonal.

    Per component the constant-jerk model's over [ν, ν̇, ν̈] and the bias's random walk (t¹);
    0 off the blocks (where every factor is 0).
    """
    block = np.zeros((_ROWS, _ROWS), dtype=np.int64)
    block[:3, :3] = _Q_POWER
    block[3, 3] = 1
    return np.kron(np.eye(6, dtype=np.int64), block)


_Q_POWERS = _q_powers()


def _diagonal_blocks(matrix: np.ndarray) -> np.ndarray:
    """Return the six diagonal blocks (6, 4, 4) of a (24, 24) matrix (a copy)."""
    every = np.arange(6)
    return matrix.reshape(6, _ROWS, 6, _ROWS)[every, :, every, :]


def _block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """Return the block-diagonal (24, 24) matrix of six blocks (6, 4, 4)."""
    matrix = np.zeros((6, _ROWS, 6, _ROWS))
    every = np.arange(6)
    matrix[every, :, every, :] = blocks
    return matrix.reshape(_SIZE, _SIZE)


def _measurement_matrix(pairs) -> np.ndarray:
    """Return H (k, 24) of k measured sums, each a list of (component, row, coefficient)."""
    h = np.zeros((len(pairs), _SIZE))
    for i, terms in enumerate(pairs):
        for component, row, coefficient in terms:
            h[i, component * _ROWS + row] += coefficient
    return h


_ODOMETRY_H = _measurement_matrix([[(c, 0, 1.0)] for c in range(6)])            # ν
_GYRO_H = _measurement_matrix([[(c, 0, 1.0), (c, 3, 1.0)] for c in (3, 4, 5)])   # ω + b_g
_NO_GYRO_H = _GYRO_H[:0]             # an IMU sample without angular velocity
_NONE = np.zeros(0)
_ZERO3 = np.zeros(3)


def _accelerometer_h(position: np.ndarray) -> np.ndarray:
    """Return H (3, 24) of v̇ + b + ω̇ × p, p the IMU's position in B [m]."""
    px, py, pz = position.tolist()
    arm = ((0.0, pz, -py), (-pz, 0.0, px), (py, -px, 0.0))       # ω̇ × p = arm @ ω̇
    return _measurement_matrix([[(i, 1, 1.0), (i, 3, 1.0)]
                                + [(3 + j, 1, arm[i][j]) for j in range(3) if arm[i][j]]
                                for i in range(3)])


_UNUSED = np.eye(1)
_CACHED = 64             # intervals kept in ``_Modes``' caches


def _cache(cache: dict, key: Hashable, value: np.ndarray) -> np.ndarray:
    """Keep ``value`` in ``cache`` under ``key`` (emptied when full); return it."""
    if len(cache) >= _CACHED:
        cache.clear()
    cache[key] = value
    return value


class _Modes:
    """
    The filter's state and covariance: eight motion models, mixed (IMM).

    One state of all six components (``_SIZE`` = 24: rows ν, ν̇, ν̈ and the bias of the
    sensor that measures the component, the accelerometer's for v, the gyro's for ω) with one
    covariance across them.  The accelerometer measures v̇ + ω̇ × p, linear and angular
    accelerations together (``_accelerometer_h``): it informs both, and the covariance keeps
    what it leaves ambiguous, so a yaw acceleration seen through the IMU's lever arm is not
    read as a linear one, and the gyro and the odometry settle the rest.

    Each mode group (``_MODE_GROUP_OF``: v_x; v_y, v_z, ω_x and ω_y; ω_z) is cruising (its
    jerk changes slowly: ``quiet_ratio`` × its PSD) or manoeuvring (the full PSD); the
    eight models are the combinations, model m with the groups of ``_MANOEUVRING[m]``
    manoeuvring.  The interacting multiple model filter (Blom & Bar-Shalom 1988) mixes them
    before each sample by the groups' Markov switching probabilities (mean stays
    ``quiet_time``, ``manoeuvre_time``, each group on its own), runs all, and weighs them by
    how well each predicted the sample (``mu``).  v_x has a group of its own: in a model in
    which it could manoeuvre only with v_y (and v_z) their broader prediction is paid for at
    every sample, so a braking onset was read as a yaw acceleration through the IMU's lever
    arm (measured: realistic max 4.5% instead of 2.6% of TOM_norm on the reference base).  An
    omnidirectional base's v_y manoeuvres: its roll and pitch then share that agility.

    ``xs`` (M, 24) and ``ps`` (M, 24, 24) are the running models' states and covariances,
    ``x`` (4, 6) the combined estimate by row and component, ``p`` (6, 4, 4) each
    component's block of its covariance and ``prior`` the same before the latest sample.
    While pinned (below) the covariance is block-diagonal and kept as its blocks (``_pb``;
    ``ps`` is formed when asked): the six components are independent four-state filters
    (``imm_kernels.pinned_predict``, ``pinned_update``), a fraction of the full products.
    Until ``unpin`` (the first IMU sample) the all-manoeuvring model alone runs (M = 1):
    odometry's velocities at 10-50 Hz, with their noise, hardly tell the models apart (a
    braking onset's lag in acceleration shows as millimetres per second), so a cruising
    model's narrower prediction would win and lag every manoeuvre; the IMU's accelerometer
    and gyro see the difference within samples.  That one model has its own linear PSD
    (``PlatformNoise.linear_psd_without_imu``): velocities alone need more of it to follow
    a braking onset.
    The arithmetic, for all models at once, is ``kernels`` (``imm_kernels``: compiled or
    numpy; no maintained library offers an IMM over stacked models).
    """

    def __init__(self, noise: 'PlatformNoise', kernels: imm_kernels.Backend):
        self._kernels = kernels
        group_psd = np.array([noise.linear_psd, noise.tilt_psd, noise.angular_psd])
        quiet = np.array([noise.quiet_ratio, 1.0])
        self.psd = quiet[_MANOEUVRING[:, _MODE_GROUP_OF]] * group_psd[_GROUP_OF]   # (8, 6)
        # the one model of odometry alone (before ``unpin``): all-manoeuvring, its own linear PSD
        self._psd_alone = self.psd[_ALL_MANOEUVRING:_ALL_MANOEUVRING + 1].copy()
        self._psd_alone[0, _GROUP_OF == 0] = noise.linear_psd_without_imu
        self.bias_prior = np.array([noise.bias_prior] * 3 + [noise.gyro_bias_prior] * 3)
        walk = np.array([noise.bias_walk] * 3 + [noise.gyro_bias_walk] * 3)
        # Q(t) = factor · t^power per model (``_Q_POWERS``); the biases' random walk: walk · t
        self._q_power = _Q_POWERS
        self._q_factor = self._q_factors(self.psd, walk)
        self._q_alone = self._q_factors(self._psd_alone, walk)
        self._q_alone_blocks = _diagonal_blocks(self._q_alone[0])
        # numpy's Q(t) for the pinned model's blocks (any backend: ``imm_kernels``)
        self._block_noise = imm_kernels.backend('numpy').process_noise
        self._rates = np.array([1.0 / noise.quiet_time, 1.0 / noise.manoeuvre_time])
        self.xs = np.zeros((1, _SIZE))
        # the covariances (M, 24, 24), or None while pinned until asked (``ps``); pinned, the
        # blocks (6, 4, 4) of the one model's, else None (and after a fallback to ``ps``)
        self._ps: Optional[np.ndarray] = None
        self._pb: Optional[np.ndarray] = self._p0(np.full(6, 1e2))
        self.mu = np.ones(1)
        self._prior: Optional[tuple] = None     # (xs, ps, mu, pb) before the latest sample
        # Q(t) and the switching probabilities by t, for odometry and the IMU's first samples
        # (``imu_sample`` makes its own: an IMU's jittered stamps never repeat an interval)
        self._noises: dict = {}
        self._noise_blocks: dict = {}
        self._switchings: dict = {}
        self._x: Optional[np.ndarray] = None   # the combined estimate (``x``), once asked,
        self._x_of: tuple = ()                   # of these xs and mu
        self.started = False

    @staticmethod
    def _q_factors(psd: np.ndarray, walk: np.ndarray) -> np.ndarray:
        """Return Q(t)'s factors (M, 24, 24) of models of PSDs ``psd`` (M, 6), biases' ``walk``."""
        factor = np.zeros((len(psd), _SIZE, _SIZE))
        for c in range(6):
            block = slice(_ROWS * c, _ROWS * (c + 1))
            factor[:, block, block][:, :3, :3] = psd[:, c, None, None] * _Q_FACTOR
            factor[:, block, block][:, 3, 3] = walk[c]
        return factor

    @property
    def pinned(self) -> bool:
        """Return True while the all-manoeuvring model alone runs (before ``unpin``)."""
        return len(self.mu) == 1

    @property
    def ps(self) -> np.ndarray:
        """Return the running models' covariances (M, 24, 24)."""
        if self._ps is None:
            self._ps = _block_diagonal(self._pb)[None]
        return self._ps

    def _p0(self, sigma: np.ndarray) -> np.ndarray:
        """
        Return the blocks (6, 4, 4) of a start's covariance: ν to ``sigma``, the rest unknown.

        (``_block_diagonal`` forms the whole matrix.)
        """
        diagonal = np.empty((6, _ROWS))
        diagonal[:, 0] = sigma * sigma
        diagonal[:, 1], diagonal[:, 2] = 1e4, 1e6
        diagonal[:, 3] = self.bias_prior ** 2
        blocks = np.zeros((6, _ROWS, _ROWS))
        blocks[:, np.arange(_ROWS), np.arange(_ROWS)] = diagonal
        return blocks

    @staticmethod
    def _blocks(xs: np.ndarray, ps: Optional[np.ndarray], mu: np.ndarray,
                pb: Optional[np.ndarray] = None) -> np.ndarray:
        """Return each component's block (6, 4, 4) of the models' mixture's covariance."""
        if pb is not None:
            return pb
        if len(mu) == 1:
            p = ps[0]
        else:           # moment matched: Σ μ (P + (x - x̄)(x - x̄)ᵀ)
            d = xs - mu @ xs
            p = np.tensordot(mu, ps, axes=1) + (d.T * mu) @ d
        blocks = p.reshape(6, _ROWS, 6, _ROWS)
        return blocks[np.arange(6), :, np.arange(6), :]

    @property
    def x(self) -> np.ndarray:
        """Return the combined estimate (4, 6): row r of component c at [r, c] (read-only)."""
        if self._x is None or self._x_of[0] is not self.xs or self._x_of[1] is not self.mu:
            self._x = (self.mu @ self.xs).reshape(6, _ROWS).T   # kept until they change
            self._x.flags.writeable = False
            self._x_of = (self.xs, self.mu)
        return self._x

    @property
    def p(self) -> np.ndarray:
        """Return each component's block (6, 4, 4) of the combined covariance (read-only)."""
        return self._blocks(self.xs, self._ps, self.mu, self._pb)

    @property
    def prior(self) -> np.ndarray:
        """Return the blocks (6, 4, 4) of the combined covariance before the latest sample."""
        return self.p if self._prior is None else self._blocks(*self._prior)

    def rate_variance(self) -> np.ndarray:
        """Return the combined variance of each component's ν̇ (6,)."""
        if self._pb is not None:
            return self._pb[:, 1, 1].copy()
        rates = self.xs[:, _RATE_ROWS]
        d = rates - self.mu @ rates
        return self.mu @ (self.ps[:, _RATE_ROWS, _RATE_ROWS] + d * d)

    @property
    def effective_psd(self) -> np.ndarray:
        """Return the models' process noise weighed by their probabilities, per component."""
        return self.mu @ (self._psd_alone if self.pinned else self.psd)

    def unpin(self) -> None:
        """Let the cruising models take part (from a sample that sees accelerations)."""
        if self.pinned:                   # they start from the estimate so far
            self.mu = np.full(_MODELS, 1.0 / _MODELS)
            self.xs = np.repeat(self.xs, _MODELS, axis=0)
            self._ps, self._pb = np.repeat(self.ps, _MODELS, axis=0), None

    def _switching(self, t: float) -> np.ndarray:
        """
        Return P(model j after t | model i before) [i, j]: each group switches on its own.

        A group's mode is a two-state Markov chain with rates λ_c = 1 / ``quiet_time`` (leaving
        cruise), λ_m = 1 / ``manoeuvre_time``: over t it leaves cruise with probability
        λ_c / (λ_c + λ_m) (1 - e^{-(λ_c + λ_m) t}), manoeuvre with λ_m / (λ_c + λ_m) (...),
        both > 0 for t > 0 and at most the stationary shares (1 - e^{-t/stay} for each on its
        own reached 1 after a long gap, and a model of probability 0 then divided by 0).
        Cached by ``t`` (an IMU's and odometry's intervals repeat, unless their stamps jitter:
        ``imu_sample`` makes them itself).
        """
        switching = self._switchings.get(t)
        if switching is None:          # the kernels' (the same arithmetic as ``imu_sample``'s)
            switching = _cache(self._switchings, t,
                               self._kernels.switching(t, self._rates, _MODELS))
        return switching

    def predict(self, t: float) -> None:
        """Predict every model by ``t`` [s], after mixing them (the kernels' ``predict``)."""
        if t > 0.0 and self.started:
            if self._pb is not None:
                xb, pb = imm_kernels.pinned_predict(self.xs.reshape(6, _ROWS), self._pb, t,
                                                    self._pinned_noise(t))
                self._set_blocks(xb, pb)
            else:
                switching = _UNUSED if self.pinned else self._switching(t)   # M = 1: no mixing
                self._set(*self._kernels.predict(self.xs, self.ps, self.mu, switching, t,
                                                 self._process_noise(t)))
        self.hold()

    def hold(self) -> None:
        """Take a sample at the latest one's time (or before it): its prior is the state now."""
        self._prior = (self.xs, self._ps, self.mu, self._pb)

    def _process_noise(self, t: float) -> np.ndarray:
        """Return Q(t) of the running models (M, 24, 24), cached by ``t`` and ``pinned``."""
        key = (t, self.pinned)
        q = self._noises.get(key)
        if q is None:
            q = _cache(self._noises, key, self._kernels.process_noise(
                t, self._q_alone if self.pinned else self._q_factor, self._q_power))
        return q

    def _pinned_noise(self, t: float) -> np.ndarray:
        """Return the blocks (6, 4, 4) of the pinned model's Q(t), cached by ``t``."""
        q = self._noise_blocks.get(t)
        if q is None:
            q = _cache(self._noise_blocks, t, self._block_noise(
                t, self._q_alone_blocks, _Q_POWERS[:_ROWS, :_ROWS]))
        return q

    def start(self, twist: np.ndarray, variance: np.ndarray) -> None:
        """Start at the first odometry sample: ν = ``twist``, its variance per component."""
        x = np.zeros((6, _ROWS))
        x[:, 0] = twist
        blocks = self._p0(np.sqrt(variance))
        if self.pinned:
            self._set_blocks(x, blocks)
        else:
            self.xs = np.repeat(x.reshape(1, _SIZE), len(self.mu), axis=0)
            self._ps = np.repeat(_block_diagonal(blocks)[None], len(self.mu), axis=0)
        self._prior = None
        self.started = True

    def update(self, h: np.ndarray, z: np.ndarray, r: np.ndarray,
               dof: float = 0.0, gaussian: Optional[np.ndarray] = None,
               unit_row: Optional[int] = None) -> None:
        """
        Measure ``z`` (k,) = H x + noise (``h`` (k, 24)), the noise's variance ``r`` (k,).

        ``dof`` > 0: the part of ``r`` beyond ``gaussian`` (k,) is Student-t with ``dof``
        degrees of freedom (``imm_kernels`` robust variance, channel by channel); 0: all
        Gaussian.  The models' probabilities are weighed by their likelihoods once unpinned.
        ``unit_row``: H's rows are the unit rows of this row of every component (the
        odometry's, ν): while pinned, ``imm_kernels.pinned_update``.
        """
        if not self.started:
            return
        if unit_row is not None and self._pb is not None and not dof:
            updated = imm_kernels.pinned_update(self.xs.reshape(6, _ROWS), self._pb, unit_row,
                                                z, r)
            if updated is not None:
                self._set_blocks(*updated)
                return
        self._set(*self._kernels.update(
            self.xs, self.ps, self.mu, h, z, r, r if gaussian is None else gaussian,
            float(dof), ROBUST_ITERATIONS, not self.pinned))

    def measure_imu(self, gyro_h: np.ndarray, gyro: np.ndarray, gyro_noise: tuple,
                    accel_h: np.ndarray, specific: np.ndarray, position: np.ndarray,
                    accel_noise: tuple) -> None:
        """
        Measure one IMU sample: the gyro, then the accelerometer (``imu_update``).

        ``gyro_h`` (0 or 3, 24) and ``gyro`` (in B) [rad/s]; ``accel_h`` (3, 24),
        ``specific`` = R_BI f_I + g_B [m/s²], ``position`` p [m]; each noise (variance,
        Gaussian part, Student-t ν) as ``update``'s ``r``, ``gaussian``, ``dof``.
        """
        if self.started:
            (gyro_r, gyro_gaussian, gyro_dof), (r, gaussian, dof) = gyro_noise, accel_noise
            self._set(*self._kernels.imu_update(
                self.xs, self.ps, self.mu, gyro_h, gyro, gyro_r, gyro_gaussian,
                float(gyro_dof), accel_h, specific, position, r, gaussian, float(dof),
                ROBUST_ITERATIONS, not self.pinned))

    def imu_sample(self, t: float, gravity: np.ndarray, observed: Optional[np.ndarray],
                   blend: float, gravity_dt: float, rotation: np.ndarray, position: np.ndarray,
                   gyro: np.ndarray, has_gyro: bool, force: np.ndarray, gyro_h: np.ndarray,
                   accel_h: np.ndarray, noises: '_ImuNoise', dof: float) -> np.ndarray:
        """
        ``predict`` by ``t`` [s] (> 0), then measure one raw IMU sample: one kernel call.

        The kernels' ``imu_sample`` (its arguments; ``noises`` holds the measured noise's
        state, ``dof`` its Student-t ν).  Started and not pinned (else ``predict``, ``unpin``
        and ``measure_imu`` in turn).  Returns g_B after the sample (``gravity`` if ``blend``
        < 0).
        """
        step = self._kernels.imu_sample(
            self.xs, self.ps, self.mu, t, self._rates, self._q_factor, self._q_power, gravity,
            gravity if observed is None else observed, blend, gravity_dt, rotation, position,
            gyro, has_gyro, force, gyro_h, accel_h, noises.last, noises.counts, noises.levels,
            noises.sheet, noises.groups, noises.window, noises.known, float(dof),
            ROBUST_ITERATIONS)
        self._prior = (*step[:3], None)
        self._set(*step[3:6])
        return step[6]

    def _set(self, xs: np.ndarray, ps: np.ndarray, mu: np.ndarray) -> None:
        """Take the models' new states, covariances and probabilities."""
        self.xs, self._ps, self.mu, self._pb = xs, ps, mu, None

    def _set_blocks(self, xb: np.ndarray, pb: np.ndarray) -> None:
        """Take the pinned model's new state (6, 4) and covariance blocks (6, 4, 4)."""
        pb.flags.writeable = False
        self.xs, self._ps, self._pb = xb.reshape(1, _SIZE), None, pb


class _Measurement(NamedTuple):
    """
    The noise groups of what one sensor measures: the twist components ``columns``.

    ``groups`` each column's noise group (linear, tilt, yaw) counted from the first one
    measured (ascending), ``variance`` the datasheet's per group [(m/s)², (m/s²)² or
    (rad/s)²].
    """

    groups: np.ndarray
    variance: np.ndarray

    @classmethod
    def of(cls, columns: slice, sigma: Tuple[float, float, float]) -> '_Measurement':
        """Return the groups of ``columns``; ``sigma`` the σ of each of the three groups."""
        groups = _GROUP_OF[columns] - _GROUP_OF[columns][0]
        first, last = int(_GROUP_OF[columns][0]), int(_GROUP_OF[columns][-1]) + 1
        return cls(groups, np.array(sigma, dtype=float)[first:last] ** 2)


class _ImuNoise:
    """
    The noise of the IMU's accelerometer and gyro as their samples show it: second differences.

    A rigid body's acceleration and rate change smoothly from one IMU sample to the next,
    so the second difference u_k - 2 u_{k-1} + u_{k-2} of a measured vector is its noise
    (variance 6 σ² for white noise) plus vibration of the mount: whatever changes faster
    than the platform can.  Its mean, / 6, per group of the measurement (``_Measurement``) —
    over the samples so far until there are ``window`` of them, then exponential with weight
    1/``window`` (not exponential from the first: that one sample's draw would weigh
    e⁻¹ after ``window`` samples) — is the variance the filter uses: larger than the datasheet's
    when the mount vibrates, smaller when the sensor is better than its datasheet (or
    simulated without noise), but never below ``MEASURED_NOISE_FLOOR``² of it.
    Independent of the filter's estimate, so the filter cannot explain vibration away by
    following it.  The arithmetic is ``imm_kernels.measured_variance`` (also inside
    ``imu_sample``); this holds its state, per sensor: 0 the accelerometer, 1 the gyro.
    """

    def __init__(self, kinds: Tuple[_Measurement, _Measurement], window: int):
        self.window = max(int(window), 0)
        # per sensor and channel: the datasheet's variance, the floor, and the sensor's own
        # Gaussian noise at most (``imm_kernels`` robust variance: the measured variance up to
        # VIBRATION_FACTOR² × the datasheet's, as datasheets are optimistic and at a low rate
        # the second differences also hold some of the motion)
        self.sheet = np.stack([np.stack([kind.variance[kind.groups],
                                         (kind.variance * MEASURED_NOISE_FLOOR ** 2)[kind.groups],
                                         VIBRATION_FACTOR ** 2 * kind.variance[kind.groups]])
                               for kind in kinds])
        self.groups = np.stack([kind.groups for kind in kinds]).astype(np.int64)
        # the state ``measured_variance`` updates in place, per sensor: the latest two samples,
        # [samples of them held, second differences seen], the level per group (mean squared
        # second difference / 6; known once one second difference is seen)
        self.last = np.zeros((2, 2, 3))
        self.counts = np.zeros((2, 2), dtype=np.int64)
        self.levels = np.zeros((2, 3))
        self.known = min(self.window, NOISE_KNOWN)   # second differences that make it known

    def reset(self) -> None:
        """Forget the latest samples (after a gap); the levels learned stay."""
        self.counts[:, 0] = 0

    def level(self, sensor: int) -> Optional[np.ndarray]:
        """Return the measured variance per group of ``sensor`` (None before three samples)."""
        if not self.counts[sensor, 1]:
            return None
        return self.levels[sensor, :int(self.groups[sensor, -1]) + 1].copy()

    def settled(self, sensor: int) -> bool:
        """
        Return True once ``sensor``'s level is known: ``NOISE_KNOWN`` second differences.

        (Or ``window``.)  Their mean is then rough (successive second differences overlap:
        1σ ~40% of the variance for white noise), but the split of the noise into the
        sensor's Gaussian part and the mount's heavy-tailed excess needs its order of
        magnitude only.
        """
        return self.counts[sensor, 1] >= self.known > 0


class PlatformState(NamedTuple):
    """The platform filter's state after one measurement (``PlatformEstimator.saved``)."""

    ns: Optional[int]          # the measurement's stamp [ns] (None: no measurement yet)
    x: np.ndarray              # (4, 6) rows ν, ν̇, ν̈ and the sensor bias, per component
    jerk_horizon: float        # how long the jerk is extrapolated [s]

    def at(self, ns: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (twist, acceleration, jerk) in B at ``ns``, each (6,).

        Predicted from the measurement: at constant jerk for up to ``jerk_horizon`` (the
        median interval between the platform's measurements), then at constant acceleration.
        The jerk is the noisiest state; carried on over a gap (a 10 Hz odometry sample late)
        it would make up accelerations.
        """
        dt = 0.0 if self.ns is None else (ns - self.ns) * 1e-9
        x = self.x
        h = min(dt, self.jerk_horizon)
        # F(dt) x written out (the same as the matrix product while dt <= the horizon)
        return (x[0] + dt * x[1] + (h * dt - 0.5 * h * h) * x[2], x[1] + h * x[2],
                x[2].copy() if dt <= self.jerk_horizon else np.zeros(6))


class SamplePeriod:
    """
    A stream's sample period: the median of its latest ``WINDOW`` intervals [s].

    The median, not the mean: a gap (seconds, minutes) is not the stream's rate.  The running
    mean carried one into every rule that scales with the period for the samples after it:
    after a 130 s gap of 50 Hz odometry its timeout was 4.8 s half a second later, and a
    margin was given from odometry 4.8 s old.  A change of rate moves the median within
    ``WINDOW`` / 2 samples.
    """

    WINDOW = 20

    def __init__(self):
        self.period = 0.0
        self._last: Optional[int] = None
        self._recent: deque = deque(maxlen=self.WINDOW)    # the latest intervals [s]

    @property
    def count(self) -> int:
        """Return the intervals the period is of (up to ``WINDOW``)."""
        return len(self._recent)

    @property
    def rate(self) -> float:
        """
        Return the period that timeouts and gap rules may scale with [s] (0: not yet known).

        Not before two intervals (the first may be a gap), the shortest of them until
        ``WINDOW`` / 2, then the median: a gap never sets it (an IMU's two samples 5 ms
        apart and one 5 s later made the median 2.5 s and its timeout 6.25 s).
        """
        n = len(self._recent)
        if n < 2:
            return 0.0
        return min(self._recent) if n < self.WINDOW // 2 else self.period

    def add(self, interval: float) -> float:
        """Add one interval [s]; return the period [s]."""
        self._recent.append(interval)
        self.period = statistics.median(self._recent)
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
    backend
        The arithmetic of its models (``imm_kernels.backend``): 'numpy', or 'numba' (compiled:
        ~3× less per IMU sample, for ~100 MB and ~0.8 s per process; ``imm_kernels.choose``).

    """

    def __init__(self, noise: PlatformNoise, gravity: np.ndarray, warmup: float = 0.05,
                 backend: str = 'numpy'):
        self.noise = noise
        self.backend = backend
        self._kernels = imm_kernels.backend(backend)
        # σ per noise group (linear, tilt, yaw) of each sensor, and the components it measures
        self._odom_kind = _Measurement.of(slice(0, 6), (
            noise.odom_linear, noise.odom_angular, noise.odom_angular))
        self._imu_noise = _ImuNoise((_Measurement.of(slice(0, 3), (noise.accel, 0.0, 0.0)),
                                     _Measurement.of(slice(3, 6), (0.0, noise.gyro, noise.gyro))),
                                    noise.imu_noise_window)
        self.default_gravity = np.array(gravity, dtype=float)
        self._accelerometers: dict = {}       # the accelerometer's H per IMU position
        self.warmup = float(warmup)
        self.origin: Optional[int] = None     # [ns] the first sample's stamp: snapshot times
        self.reset()

    def reset(self) -> None:
        """Forget everything (the next odometry sample starts afresh)."""
        self._state = _Modes(self.noise, self._kernels)
        self._imu_noise.reset()
        self._ns: Optional[int] = None
        self._first_odom: Optional[int] = None
        self._odom_count = 0
        self.gravity: Optional[np.ndarray] = None
        self._gravity_ns = 0
        self._gravity_count = 0           # orientations since the first
        self._snapshots = 0
        self._started_before = False
        self._converged = False
        self._rate_variance: Optional[np.ndarray] = None   # ν̇'s at the latest odometry sample
        self._settled = np.zeros(6, dtype=bool)
        self._intervals = SamplePeriod()  # between measurements

    @property
    def started(self) -> bool:
        """Return True once odometry has started the filter (IMU samples before are not fused)."""
        return self._first_odom is not None

    def imu_gap(self) -> None:
        """After a gap of the IMU: its measured noise's second differences start afresh."""
        self._imu_noise.reset()

    @property
    def ready(self) -> bool:
        """
        Return True once odometry has warmed the filter up.

        Two odometry samples, ``warmup`` since the first, and every component's acceleration
        known to ``READY_SIGMA`` (1 σ of ν̇) or settled: from the third sample on, its variance
        shrank over the latest odometry interval but kept ``SETTLED_RATIO`` of itself (the
        priors, which it sheds by orders of
        magnitude per sample while they rule, no longer do: the sensors' noise does; slow,
        noisy odometry may never know ν̇ to 1 m/s², and gave no margin at all).  A run's first
        estimates, from a few samples and the priors, are not margins.
        """
        if not (self._odom_count >= 2 and self._ns is not None
                and (self._ns - self._first_odom) * 1e-9 >= self.warmup - 1e-12):
            return False
        if self._converged:
            return True
        self._converged = bool(((self._state.rate_variance() <= READY_SIGMA ** 2)
                                | self._settled).all())
        return self._converged

    def _advance(self, ns: int) -> None:
        """Predict to ``ns``; a sample stamped before the latest one is applied there."""
        self._predict(self._step(ns))

    def _step(self, ns: int) -> float:
        """
        Move the filter's time to ``ns``; return the interval to predict by [s].

        0 for the first sample, and for one stamped at or before the latest: applied there.
        """
        if self.origin is None:
            self.origin = ns
        if self._ns is None:
            self._ns = ns
            return 0.0
        dt = (ns - self._ns) * 1e-9
        if dt <= 0.0:
            return 0.0
        self._intervals.add(dt)
        self._ns = ns
        return dt

    def _predict(self, dt: float) -> None:
        """Predict by ``dt`` [s]; 0: no prediction, the smoother's prior is the state now."""
        if dt > 0.0:
            self._state.predict(dt)
        else:
            self._state.hold()

    def odometry(self, ns: int, twist: np.ndarray) -> None:
        """Measure the twist [v; ω] in B [m/s, rad/s] at ``ns`` (after the previous sample)."""
        twist = np.asarray(twist, dtype=float)
        self._advance(ns)
        state, variance = self._state, self._odom_kind.variance[_GROUP_OF]
        if state.started:
            state.update(_ODOMETRY_H, twist, variance, unit_row=0)
        else:                                # the first odometry sample sets ν
            state.start(twist, variance)
        if not self._converged and self._odom_count >= 1:   # ν̇'s variance settled (``ready``)?
            # From the second sample on: the start's posterior is the prior itself, which a
            # long first interval's prediction grows ν̇'s variance back to.  Settled: it shrank,
            # by less than 1 - SETTLED_RATIO (one that grew, over a late sample, is not).
            rate_variance = state.rate_variance()
            if self._rate_variance is not None:
                previous = self._rate_variance
                self._settled = ((rate_variance >= SETTLED_RATIO * previous)
                                 & (rate_variance <= previous))
            self._rate_variance = rate_variance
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
        kernels = self._kernels
        # C-ordered float64, as the kernels were compiled for (pinocchio's rotations are
        # F-ordered: numba would compile anew, seconds, at the first sample)
        rotation = np.ascontiguousarray(rotation, dtype=float)
        position = np.ascontiguousarray(position, dtype=float)
        specific_force = np.ascontiguousarray(specific_force, dtype=float)
        has_gyro = gyro is not None
        gyro = np.ascontiguousarray(gyro, dtype=float) if has_gyro else _ZERO3
        blend, gravity_dt = -1.0, 0.0            # blend < 0: gravity stays as it is
        if gravity is not None:
            gravity = np.ascontiguousarray(gravity, dtype=float)
            if self.gravity is None:
                self.gravity = np.array(gravity, dtype=float)
                self._gravity_count = 1
            else:
                # Gravity is fixed in the world: in B it turns at -ω (the gyro's rotation,
                # no lag); the orientation corrects it slowly (its noise averages out): at
                # first the mean of the orientations so far, until the time constant's
                # low-pass weighs a sample more (one noisy sample would set gravity for τ)
                gravity_dt = max((ns - self._gravity_ns) * 1e-9, 0.0)
                self._gravity_count += 1
                blend = max(-math.expm1(-gravity_dt / self.noise.gravity_time_constant),
                            1.0 / self._gravity_count)
            self._gravity_ns = ns
        state = self._state
        if self._first_odom is None:
            if blend >= 0.0:
                self.gravity = kernels.gravity(self.gravity, gravity, blend, gravity_dt,
                                               rotation, gyro, has_gyro, state.xs, state.mu)
            if self.origin is None:
                self.origin = ns
            self._ns = ns if self._ns is None else max(self._ns, ns)
            return                        # no state to measure into before odometry
        # the gyro, then the accelerometer: v̇ + b + ω̇ × p = the specific force less gravity
        # and the velocity terms, ω × (ω × p) + ω × v with ω and v the estimate's after the
        # gyro; ω̇ × p is part of the measurement (``_accelerometer_h``)
        gyro_h = _GYRO_H if has_gyro else _NO_GYRO_H
        accel_h = self._accelerometer(position)
        dt = self._step(ns)
        if dt > 0.0 and state.started and not state.pinned:    # the usual sample: one call
            g = state.imu_sample(
                dt, self.gravity if self.gravity is not None else self.default_gravity, gravity,
                blend, gravity_dt, rotation, position, gyro, has_gyro, specific_force, gyro_h,
                accel_h, self._imu_noise, self.noise.imu_outlier_dof)
            if blend >= 0.0:
                self.gravity = g
            return
        if blend >= 0.0:
            self.gravity = kernels.gravity(self.gravity, gravity, blend, gravity_dt, rotation,
                                           gyro, has_gyro, state.xs, state.mu)
        g_b = self.gravity if self.gravity is not None else self.default_gravity
        force = rotation @ specific_force
        accel = self._weights(0, force)
        if has_gyro:
            rate = rotation @ gyro
            gyro_weights = self._weights(1, rate)
        else:
            rate, gyro_weights = _NONE, (_NONE, _NONE, 0.0)
        self._predict(dt)
        state.unpin()
        state.measure_imu(gyro_h, rate, gyro_weights, accel_h, force + g_b, position, accel)

    def _weights(self, sensor: int, sample: np.ndarray) -> Tuple[np.ndarray, np.ndarray, float]:
        """
        Return the noise of an IMU measurement: (variance, Gaussian part, Student-t ν).

        Per channel, from the sample's measured noise (``imm_kernels.measured_variance``,
        which takes the sample in) of ``sensor`` (0 the accelerometer, 1 the gyro).  The part
        beyond ``VIBRATION_FACTOR``² × the datasheet's is heavy-tailed once the noise is
        known (``_ImuNoise.settled``: it counts the sample just added).
        """
        noises = self._imu_noise
        variance = self._kernels.measured_variance(
            sample, noises.last[sensor], noises.counts[sensor], noises.levels[sensor],
            noises.sheet[sensor], noises.groups[sensor], noises.window)
        return (variance, noises.sheet[sensor, 2],
                self.noise.imu_outlier_dof if noises.settled(sensor) else 0.0)

    def _accelerometer(self, position: np.ndarray) -> np.ndarray:
        """Return the accelerometer's H (3, 24) at the IMU position p (cached by p)."""
        key = tuple(position.tolist())
        h = self._accelerometers.get(key)
        if h is None:
            if len(self._accelerometers) > 16:        # IMU frames are few: bound it anyway
                self._accelerometers.clear()
            h = self._accelerometers[key] = _accelerometer_h(position)
        return h

    @property
    def bias(self) -> np.ndarray:
        """Return the estimated accelerometer bias in B [m/s²]."""
        return self._state.x[3, :3].copy()

    def measured_noise(self) -> Tuple[Optional[float], Optional[float]]:
        """
        Return σ of the accelerometer and of the gyro as their samples show it (or None).

        [m/s², rad/s]: from the second differences (``_ImuNoise``), the gyro's the larger
        of tilt and yaw; None before three IMU samples or with ``imu_noise_window`` 0.
        """
        accel, gyro = self._imu_noise.level(0), self._imu_noise.level(1)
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
    COVARIANCE_SIZE = 114
    """Floats added by ``snapshot(covariances=True)``: P and prior P of the six components,
    and their models' mixed process noise."""

    @property
    def finite(self) -> bool:
        """Return False if the state overflowed (finite inputs, non-finite estimates)."""
        return math.isfinite(float(self._state.x.sum()))

    def saved(self) -> PlatformState:
        """Return the filter's state after its latest measurement (a copy; ``state_at``)."""
        return PlatformState(self._ns, self._state.x.copy(), self.jerk_horizon)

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
        x = state.x
        out = np.empty(self.SNAPSHOT_SIZE + (self.COVARIANCE_SIZE if covariances else 0))
        out[0] = 0 if self._ns is None else self._ns - self.origin     # none yet: just reset
        out[1:10].reshape(3, 3)[:] = x[:3, :3]
        out[10:19].reshape(3, 3)[:] = x[:3, 3:]
        out[19:22] = gravity
        out[22] = starts
        out[23] = self.jerk_horizon
        if covariances:     # of ν, ν̇, ν̈ (the bias is a near-constant the smoother leaves)
            out[24:78] = state.p[:, :3, :3].ravel()
            out[78:132] = state.prior[:, :3, :3].ravel()
            out[132:] = state.effective_psd
        return out

    @staticmethod
    def smoothed_batch(snapshots: np.ndarray, rows: np.ndarray, ns: np.ndarray
                       ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Return the Rauch-Tung-Striebel estimates (twist, rate, jerk, gravity) at ``ns``.

        ``snapshots`` are every sample's (with covariances), ``rows[k]`` the latest one
        before query k, ``ns`` [ns] counts from ``origin``.  Each query between samples e and
        e + 1 of one run gets F x_e + C (x̂_{e+1} - x⁻_{e+1}), C = P(t|e) F(t_{e+1} - t)ᵀ
        (P⁻_{e+1})⁻¹ (P and P⁻ each component's block of the models' mixture, Q(t) at their
        mixed process noise: component by component, without the cross-covariances the
        accelerometer's lever arm adds, which the 3 × 3 stacks keep cheap); after a run's last
        sample, the smoothed state predicted as the filter predicts (``batch_state``: the jerk
        carried for at most its horizon).  Not causal: for post-analysis only.
        """
        n = len(snapshots)
        times = snapshots[:, 0] * 1e-9
        starts = snapshots[:, 22] > 0.0
        x_all = np.concatenate([snapshots[:, 1:10].reshape(n, 3, 3),
                                snapshots[:, 10:19].reshape(n, 3, 3)], axis=2)   # (n, 3, 6)
        x = np.moveaxis(x_all, 2, 0)[..., None]                                 # (6, n, 3, 1)
        size = PlatformEstimator.SNAPSHOT_SIZE
        cov = snapshots[:, size:size + 108].reshape(n, 2, 6, 3, 3)
        p, p_prior = np.moveaxis(cov[:, 0], 1, 0), np.moveaxis(cov[:, 1], 1, 0)  # (6, n, 3, 3)
        psd = snapshots[:, size + 108:size + 114].T                              # (6, n)
        # Backward pass: the gains C_e = P_e Fᵀ (P⁻_{e+1})⁻¹ of every step at once (numpy's
        # solve over a stack), then the recursion x̂_e = x_e + C_e (x̂_{e+1} - F x_e) step by
        # step, all six components together (it has no vectorised form).
        smoothed = x.copy()
        if n > 1:
            f = _transitions(np.diff(times))                                     # (n-1, 3, 3)
            gains = np.swapaxes(np.linalg.solve(p_prior[:, 1:], f @ p[:, :-1]), -1, -2)
            rest = x[:, :-1] - gains @ (f @ x[:, :-1])
            linked = ~starts[1:]
            for e in range(n - 2, -1, -1):
                if linked[e]:
                    smoothed[:, e] = rest[:, e] + gains[:, e] @ smoothed[:, e + 1]
        t_query = np.asarray(ns, dtype=float) * 1e-9
        # the latest sample of the query's run at or before it, also one that arrived after
        # it: within a run the times never go back (across a reset they may: the running
        # maximum is searched, and a sample of another run is not taken)
        rows = np.asarray(rows, dtype=np.int64)
        later = np.searchsorted(np.maximum.accumulate(times), t_query, side='right') - 1
        run = np.cumsum(starts)
        later = np.maximum(later, rows)
        rows = np.where(run[later] == run[rows], later, rows)
        dt = t_query - times[rows]
        after = np.minimum(rows + 1, n - 1)
        linked = (rows + 1 < n) & ~starts[after] & (dt > 0.0) & (times[after] > t_query)
        # every query first as after a run's last sample: the smoothed state predicted as the
        # filter's is (``batch_state``: the jerk carried for at most its horizon)
        ahead = snapshots[rows].copy()
        state = np.moveaxis(smoothed[..., 0][:, rows], 0, 2)                     # (K, 3, 6)
        ahead[:, 1:10] = state[:, :, :3].reshape(-1, 9)
        ahead[:, 10:19] = state[:, :, 3:].reshape(-1, 9)
        out = np.array(PlatformEstimator.batch_state(ahead, ns)[:3])              # (3, K, 6)
        k = np.flatnonzero(linked)
        if len(k):                        # between two samples of a run: interpolated
            e, f = rows[k], _transitions(dt[k])
            p_t = f @ p[:, e] @ np.swapaxes(f, -1, -2) + _process_noise(
                dt[k, None, None], psd[:, e, None, None])
            f_next = _transitions(times[e + 1] - t_query[k])
            gain = np.swapaxes(np.linalg.solve(p_prior[:, e + 1], f_next @ p_t), -1, -2)
            predicted = f @ x[:, e]
            between = predicted + gain @ (smoothed[:, e + 1] - f_next @ predicted)
            out[:, k] = np.moveaxis(between[..., 0], (0, 2), (2, 0))              # (3, k, 6)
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

        Predicted from the latest measurement, without changing the filter
        (``PlatformState.at``).
        """
        return PlatformState(self._ns, self._state.x, self.jerk_horizon).at(ns)
