"""
Velocity and acceleration estimates from timed samples (joint states, platform twist).

Pure numpy; the node and the replay tool share it.

Filter: a backward difference (x_k - x_{k-1}) / Δt followed by a first-order low-pass with
cut-off f_c [Hz], discretised exactly for the actual, possibly irregular, sample interval:
y_k = y_{k-1} + α (u_k - y_{k-1}), α = 1 - exp(-2π f_c Δt).  The low-pass starts at its
first input (no start-up transient from zero).

Delay, for signal frequencies well below f_c: the backward difference lags by Δt/2 and the
discrete low-pass by Δt / (exp(2π f_c Δt) - 1) ≈ 1/(2π f_c) - Δt/2, so one stage lags by
d = Δt/2 + Δt / expm1(2π f_c Δt) ≈ 1/(2π f_c):

* one stage (q̇ from positions, q̈ from measured velocities, platform acceleration from
  odometry twist): d;
* q̈ from positions (two stages): 2 d.

At f_c = 25 Hz and 500 Hz input, d = 6.4 ms (12.8 ms for q̈ from positions).
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

__all__ = ['Differentiator', 'JointMotionEstimator', 'LowPass', 'filter_delay']


def filter_delay(cutoff_hz: float, sample_dt: float, stages: int = 1) -> float:
    """Return the low-frequency delay of ``stages`` difference + low-pass stages [s]."""
    return stages * (sample_dt / 2.0
                     + sample_dt / math.expm1(2.0 * math.pi * cutoff_hz * sample_dt))


class LowPass:
    """
    First-order low-pass of a vector signal at irregular times.

    Its low-frequency delay is Δt / expm1(2π f_c Δt) ≈ 1/(2π f_c) - Δt/2.

    Parameters
    ----------
    cutoff_hz
        Cut-off f_c [Hz], > 0.

    """

    def __init__(self, cutoff_hz: float):
        if not cutoff_hz > 0.0:
            raise ValueError(f'cut-off must be > 0 Hz, got {cutoff_hz}')
        self._omega = 2.0 * math.pi * float(cutoff_hz)
        self.reset()

    def reset(self) -> None:
        """Forget all samples."""
        self._t: Optional[float] = None
        self.value: Optional[np.ndarray] = None

    def update(self, t: float, x: np.ndarray) -> np.ndarray:
        """Feed ``x`` at time ``t`` [s] (after the previous sample); return the output."""
        x = np.array(x, dtype=float)
        if self._t is None or self.value is None:
            self.value = x
        else:
            dt = t - self._t
            if not dt > 0.0:
                raise ValueError(f'sample time {t} not after the previous one {self._t}')
            self.value = self.value + (1.0 - math.exp(-self._omega * dt)) * (x - self.value)
        self._t = t
        return self.value


class Differentiator:
    """
    Low-passed derivative of a vector signal sampled at irregular times.

    Parameters
    ----------
    size
        Length of the signal.
    cutoff_hz
        Low-pass cut-off f_c [Hz], > 0.

    """

    def __init__(self, size: int, cutoff_hz: float):
        if not cutoff_hz > 0.0:
            raise ValueError(f'cut-off must be > 0 Hz, got {cutoff_hz}')
        self.size = size
        self.cutoff_hz = float(cutoff_hz)
        self._omega = 2.0 * math.pi * self.cutoff_hz
        self.reset()

    def reset(self) -> None:
        """Forget all samples."""
        self._t: Optional[float] = None
        self._x: Optional[np.ndarray] = None
        self.value: Optional[np.ndarray] = None

    def update(self, t: float, x: np.ndarray) -> Optional[np.ndarray]:
        """
        Feed the sample ``x`` at time ``t`` [s]; return the derivative once two are known.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time.

        """
        x = np.array(x, dtype=float)
        if self._t is not None:
            dt = t - self._t
            if not dt > 0.0:
                raise ValueError(f'sample time {t} not after the previous one {self._t}')
            slope = (x - self._x) / dt
            if self.value is None:
                self.value = slope
            else:
                alpha = 1.0 - math.exp(-self._omega * dt)
                self.value = self.value + alpha * (slope - self.value)
        self._t, self._x = t, x
        return self.value


class JointMotionEstimator:
    """
    Joint velocities and accelerations from JointState-like samples.

    Velocities are the measured ones when given (JointState.velocity), otherwise the
    low-passed derivative of the positions; accelerations are the low-passed derivative of
    those velocities.  After a gap longer than ``max_gap`` the filters restart.

    Parameters
    ----------
    size
        Number of joints.
    cutoff_hz
        Cut-off of every low-pass [Hz].
    max_gap
        Longest tolerated interval between samples [s].

    """

    def __init__(self, size: int, cutoff_hz: float, max_gap: float = 0.1):
        self.size = size
        self.max_gap = float(max_gap)
        self._velocity = Differentiator(size, cutoff_hz)
        self._acceleration = Differentiator(size, cutoff_hz)
        self._last_t: Optional[float] = None

    @property
    def cutoff_hz(self) -> float:
        """Return the low-pass cut-off [Hz]."""
        return self._velocity.cutoff_hz

    def reset(self) -> None:
        """Forget all samples (the next estimates need fresh samples)."""
        self._velocity.reset()
        self._acceleration.reset()
        self._last_t = None

    def update(self, t: float, q: np.ndarray, dq: Optional[np.ndarray] = None
               ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Feed one sample; return (q̇, q̈) once the filters have enough samples, else None.

        Parameters
        ----------
        t
            Sample time [s], increasing.
        q
            Positions [rad or m].
        dq
            Measured velocities [rad/s or m/s], or None to differentiate the positions.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time (the sample is ignored).

        """
        if self._last_t is not None:
            if not t > self._last_t:
                raise ValueError(f'sample time {t} not after the previous one {self._last_t}')
            if t - self._last_t > self.max_gap:
                self.reset()
        self._last_t = t
        velocity = np.array(dq, dtype=float) if dq is not None else self._velocity.update(t, q)
        if velocity is None:
            return None
        acceleration = self._acceleration.update(t, velocity)
        if acceleration is None:
            return None
        if not (np.isfinite(acceleration).all() and np.isfinite(velocity).all()):
            self.reset()       # finite inputs whose differences overflowed: start afresh
            self._last_t = t
            return None
        return velocity, acceleration
