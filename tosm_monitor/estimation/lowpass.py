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

Two ways to run the same filters.  ``update`` computes each estimate as its sample arrives
(the online node).  ``record`` applies the same sample-by-sample bookkeeping (stamp order,
gap restarts, warm-up) and only stores the sample; ``recorded`` then computes every stored
estimate at once (the replay tool): the recursion y_k = c_k y_{k-1} + α_k u_k, with
c_k = exp(-2π f_c Δt_k) and α_k = 1 - c_k, is a first-order linear recurrence, solved for
all k by a parallel prefix scan (``first_order_scan``).  The two agree to rounding
(~1e-15 relative, tested within 1e-11), not bit for bit.  ``recorded`` may be called
again and again (the replay does, every few thousand states, to bound its memory): each call
gives the rows recorded since the previous one and frees them, the recursion carrying on from
the last row it gave (``_Tail``); the rows are the same to rounding however they are cut.
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Tuple

import numpy as np

__all__ = ['Differentiator', 'JointMotionEstimator', 'LowPass', 'RowBuffer', 'filter_delay',
           'first_order_scan']


def filter_delay(cutoff_hz: float, sample_dt: float, stages: int = 1) -> float:
    """Return the low-frequency delay of ``stages`` difference + low-pass stages [s]."""
    return stages * (sample_dt / 2.0
                     + sample_dt / math.expm1(2.0 * math.pi * cutoff_hz * sample_dt))


def first_order_scan(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """
    Solve y_k = c_k y_{k-1} + d_k for every row k at once (y_{-1} = 0).

    Hillis-Steele doubling: after the step with shift s, row k holds the sum over the last
    2s inputs and ``c`` their product of decays; log2(N) vector steps replace N Python
    steps.  Written here because numpy has no recurrence with varying coefficients.  All
    weights are positive and sum to at most 1, so the rounding stays ~log2(N) ulp.  The
    steps go on until every product of decays is 0 (it underflows after a few thousand
    samples), so nothing is cut short.

    Parameters
    ----------
    c
        (N,) decays, in [0, 1]; 0 starts afresh at that row.
    d
        (N, M) inputs (already weighted).

    """
    c = np.array(c, dtype=float)
    y = np.array(d, dtype=float)
    # A restart (c = 0) must ignore the past even where it is not finite: 0 · inf is NaN.
    guard = not np.isfinite(y).all()
    shift = 1
    while shift < len(y) and c[shift:].any():
        carried = c[shift:, None] * y[:-shift]
        if guard:
            carried[c[shift:] == 0.0] = 0.0
        y[shift:] = y[shift:] + carried
        c[shift:] = c[shift:] * c[:-shift]
        shift *= 2
    return y


class _Tail(NamedTuple):
    """The last row a filter gave: where ``recorded``'s next call carries on from."""

    t: float                # its time [time_unit s]
    x: np.ndarray           # its input
    has_slope: bool         # it continued a run (``_slopes_filtered``)
    y: np.ndarray           # its output


def _slopes_filtered(omega: float, t: np.ndarray, x: np.ndarray, has_slope: np.ndarray,
                     time_unit: float, before: Optional[_Tail] = None) -> np.ndarray:
    """
    Low-passed backward differences of the rows of ``x``, as ``Differentiator`` gives them.

    ``has_slope[k]``: row k and row k-1 are consecutive samples of one run of the filter;
    the first such row of a run starts the low-pass at its slope.  Other rows give 0.
    ``t`` is in units of ``time_unit`` seconds (integer nanoseconds stay exact).  ``before``:
    the row before the first (its output is the low-pass's state), or None.
    """
    if before is not None:       # that row comes first, its output given
        t = np.concatenate([np.array([before.t], dtype=t.dtype if len(t) else None), t])
        x = np.concatenate([before.x[None, :], x])
        has_slope = np.concatenate([[before.has_slope], has_slope])
    slope = np.zeros_like(x)
    c = np.zeros(len(t))
    alpha = np.zeros(len(t))
    rows = np.flatnonzero(has_slope)
    rows = rows[rows > 0]                 # row 0 has no predecessor
    if len(rows):
        dt = (t[rows] - t[rows - 1]) * time_unit
        slope[rows] = (x[rows] - x[rows - 1]) / dt[:, None]
        c[rows] = np.exp(-omega * dt)
        alpha[rows] = -np.expm1(-omega * dt)
        first = rows[~has_slope[rows - 1]]
        c[first], alpha[first] = 0.0, 1.0
    inputs = alpha[:, None] * slope
    if before is None:
        return first_order_scan(c, inputs)
    inputs[0] = before.y         # c[0] = 0: row 0 is the given output
    return first_order_scan(c, inputs)[1:]


def _tail(t: np.ndarray, x: np.ndarray, has_slope: np.ndarray, y: np.ndarray,
          previous: Optional[_Tail]) -> Optional[_Tail]:
    """Return the last row of a ``_slopes_filtered`` call (``previous`` if it had none)."""
    if not len(t):
        return previous
    return _Tail(t[-1], x[-1].copy(), bool(has_slope[-1]), y[-1].copy())


class RowBuffer:
    """
    Rows appended to a 2-D array that doubles its capacity when full.

    Cheaper than a list of small arrays turned into one array at the end (per row ~0.3 µs
    instead of ~0.7 µs), and half the memory.
    """

    def __init__(self, width: int, dtype: type = float):
        self._data = np.empty((256, width), dtype=dtype)
        self.size = 0

    def append(self, row) -> int:
        """Append one row (anything that broadcasts to the width); return its index."""
        if self.size == len(self._data):
            self._grow(1)
        self._data[self.size] = row
        self.size += 1
        return self.size - 1

    def extend(self, rows: np.ndarray) -> int:
        """Append rows (n, width) at once; return the index of the first."""
        first, n = self.size, len(rows)
        if first + n > len(self._data):
            self._grow(n)
        self._data[first:first + n] = rows
        self.size = first + n
        return first

    def _grow(self, count: int) -> None:
        """Make room for ``count`` more rows: double the capacity (or more, if that is short)."""
        capacity = max(2 * len(self._data), self.size + count)
        grown = np.empty((capacity, self._data.shape[1]), dtype=self._data.dtype)
        grown[:self.size] = self._data[:self.size]
        self._data = grown

    def array(self) -> np.ndarray:
        """Return the rows so far, (size, width) (a view: later appends may change it)."""
        return self._data[:self.size]

    def drop(self, count: int) -> None:
        """Remove the first ``count`` rows (the others move up)."""
        kept = self.size - count
        self._data[:kept] = self._data[count:self.size]
        self.size = kept

    def take(self, count: Optional[int] = None) -> np.ndarray:
        """
        Return the first ``count`` rows (None: all) and drop them; the rows returned stay.

        The rows after them are kept, moved up.
        """
        if count is not None and count < self.size:
            rows = self._data[:count].copy()
            self.drop(count)
            return rows
        rows = self._data[:self.size]
        self._data = np.empty((256, self._data.shape[1]), dtype=self._data.dtype)
        self.size = 0
        return rows


class _Recorder:
    """
    Samples stored by ``record``: times [s], values, index within the filter's run.

    Rows are numbered from the first ever recorded; ``take`` releases those stored so far.
    """

    def __init__(self, size: int):
        self.times: List[float] = []
        self.values = RowBuffer(size)
        self.run_index: List[int] = []
        self.base = 0               # rows taken before the stored ones

    def add(self, t: float, x: np.ndarray, run_index: int) -> int:
        self.times.append(t)
        self.run_index.append(run_index)
        return self.base + self.values.append(x)

    def take(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (times, values, run indices) of the stored rows, and release them."""
        # Integer times (nanoseconds) stay int64: their differences are exact.
        times = np.array(self.times)
        arrays = (times if times.dtype.kind == 'i' else times.astype(float),
                  self.values.take(), np.array(self.run_index, dtype=int))
        self.base += len(times)
        self.times, self.run_index = [], []
        return arrays


class LowPass:
    """
    First-order low-pass of a vector signal at irregular times.

    Its low-frequency delay is Δt / expm1(2π f_c Δt) ≈ 1/(2π f_c) - Δt/2.

    Parameters
    ----------
    cutoff_hz
        Cut-off f_c [Hz], > 0.
    time_unit
        Seconds per unit of the sample times ``t`` (1e-9: integer nanoseconds, whose
        differences are exact).

    """

    def __init__(self, cutoff_hz: float, time_unit: float = 1.0):
        if not cutoff_hz > 0.0:
            raise ValueError(f'cut-off must be > 0 Hz, got {cutoff_hz}')
        self._omega = 2.0 * math.pi * float(cutoff_hz)
        self.time_unit = float(time_unit)
        self._recorder: Optional[_Recorder] = None     # made by the first record()
        self._last: Optional[Tuple[float, np.ndarray]] = None   # recorded(): last (t, y)
        self.reset()

    def reset(self) -> None:
        """Forget all samples (recorded ones stay stored; the next one starts afresh)."""
        self._t: Optional[float] = None
        self.value: Optional[np.ndarray] = None
        self._count = 0

    def _advance(self, t: float) -> int:
        if self._t is not None and not t > self._t:
            raise ValueError(f'sample time {t} not after the previous one {self._t}')
        self._t = t
        self._count += 1
        return self._count - 1

    def update(self, t: float, x: np.ndarray) -> np.ndarray:
        """Feed ``x`` at time ``t`` (after the previous sample's); return the output."""
        x = np.array(x, dtype=float)
        previous = self._t
        if self._advance(t) == 0 or self.value is None:
            self.value = x
        else:
            dt = (t - previous) * self.time_unit
            self.value = math.exp(-self._omega * dt) * self.value \
                - math.expm1(-self._omega * dt) * x
        return self.value

    def record(self, t: float, x: np.ndarray) -> int:
        """Store ``x`` at time ``t`` (checked as ``update``); return its row (from 0 on)."""
        x = np.asarray(x, dtype=float)
        if self._recorder is None:
            self._recorder = _Recorder(len(x))
        return self._recorder.add(t, x, self._advance(t))

    def recorded(self) -> np.ndarray:
        """Return the outputs at the rows recorded since the last call, (rows, size)."""
        if self._recorder is None:
            return np.zeros((0, 0))
        t, x, run = self._recorder.take()
        if not len(t):
            return x
        last = self._last
        if last is not None:      # the previous call's last row first: output = input
            t = np.concatenate([np.array([last[0]], dtype=t.dtype), t])
            x = np.concatenate([last[1][None, :], x])
            run = np.concatenate([[0], run])
        rows = np.flatnonzero(run > 0)              # rows that continue a run
        dt = (t[rows] - t[rows - 1]) * self.time_unit
        c, alpha = np.zeros(len(t)), np.ones(len(t))
        c[rows], alpha[rows] = np.exp(-self._omega * dt), -np.expm1(-self._omega * dt)
        y = first_order_scan(c, alpha[:, None] * x)
        if last is not None:
            y = y[1:]
        self._last = (t[-1], y[-1].copy())
        return y


class Differentiator:
    """
    Low-passed derivative of a vector signal sampled at irregular times.

    Parameters
    ----------
    size
        Length of the signal.
    cutoff_hz
        Low-pass cut-off f_c [Hz], > 0.
    time_unit
        Seconds per unit of the sample times ``t`` (1e-9: integer nanoseconds, whose
        differences are exact).

    """

    def __init__(self, size: int, cutoff_hz: float, time_unit: float = 1.0):
        if not cutoff_hz > 0.0:
            raise ValueError(f'cut-off must be > 0 Hz, got {cutoff_hz}')
        self.size = size
        self.cutoff_hz = float(cutoff_hz)
        self.time_unit = float(time_unit)
        self._omega = 2.0 * math.pi * self.cutoff_hz
        self._recorder = _Recorder(size)
        self._tail: Optional[_Tail] = None       # recorded(): the last row it gave
        self.reset()

    def reset(self) -> None:
        """Forget all samples (recorded ones stay stored; the next one starts afresh)."""
        self._t: Optional[float] = None
        self._x: Optional[np.ndarray] = None
        self.value: Optional[np.ndarray] = None
        self._count = 0

    def _advance(self, t: float) -> int:
        if self._t is not None and not t > self._t:
            raise ValueError(f'sample time {t} not after the previous one {self._t}')
        self._count += 1
        return self._count - 1

    def update(self, t: float, x: np.ndarray) -> Optional[np.ndarray]:
        """
        Feed the sample ``x`` at time ``t``; return the derivative once two are known.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time.

        """
        x = np.array(x, dtype=float)
        run_index = self._advance(t)
        if run_index > 0:
            dt = (t - self._t) * self.time_unit
            slope = (x - self._x) / dt
            if run_index == 1:
                self.value = slope
            else:
                self.value = math.exp(-self._omega * dt) * self.value \
                    - math.expm1(-self._omega * dt) * slope
        self._t, self._x = t, x
        return self.value

    def record(self, t: float, x: np.ndarray) -> bool:
        """
        Store the sample (checked as ``update``); return True if it will have a derivative.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time.

        """
        run_index = self._advance(t)
        self._t = t
        self._recorder.add(t, x, run_index)
        return run_index > 0

    def recorded(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (inputs, derivatives, ready) at the rows recorded since the last call."""
        t, x, run = self._recorder.take()
        ready = run > 0
        y = _slopes_filtered(self._omega, t, x, ready, self.time_unit, self._tail)
        self._tail = _tail(t, x, ready, y, self._tail)
        return x, y, ready


# Index within a run of the first sample with (q̇, q̈): the 2nd with measured velocities (q̈
# needs two of them), else the 3rd (q̇ needs two positions, q̈ two q̇).
_FIRST_ESTIMATE = {True: 1, False: 2}


class JointRuns:
    """
    The run rules of a joint estimator (both of them): stamp order, gaps, velocity mode.

    A mixin: the estimator has ``max_gap`` [s], ``time_unit`` [s per unit of t],
    ``_last_t``, ``_measured``, ``_count`` and a ``reset()`` that sets ``_last_t`` to None and
    ``_count`` to 0.
    """

    def _next_in_run(self, t: float, measured: bool) -> int:
        """Apply the stamp order, gap and mode rules; return the sample's index in its run."""
        if self._last_t is not None:
            if not t > self._last_t:
                raise ValueError(f'sample time {t} not after the previous one {self._last_t}')
            if ((t - self._last_t) * self.time_unit > self.max_gap
                    or measured != self._measured):
                self.reset()
        self._last_t, self._measured = t, measured
        self._count += 1
        return self._count - 1


class JointMotionEstimator(JointRuns):
    """
    Joint velocities and accelerations from JointState-like samples.

    Velocities are the measured ones when given (JointState.velocity), otherwise the
    low-passed derivative of the positions; accelerations are the low-passed derivative of
    those velocities.  After a gap longer than ``max_gap``, and when the samples switch
    between measured and differentiated velocities, the filters restart.

    Parameters
    ----------
    size
        Number of joints.
    cutoff_hz
        Cut-off of every low-pass [Hz].
    max_gap
        Longest tolerated interval between samples [s].
    time_unit
        Seconds per unit of the sample times ``t`` (1e-9: integer nanoseconds, whose
        differences are exact).

    """

    def __init__(self, size: int, cutoff_hz: float, max_gap: float = 0.1,
                 time_unit: float = 1.0):
        self.size = size
        self.max_gap = float(max_gap)
        self.time_unit = float(time_unit)
        self._velocity = Differentiator(size, cutoff_hz, time_unit)
        self._acceleration = Differentiator(size, cutoff_hz, time_unit)
        self._recorder = _Recorder(size)
        self._measured_velocities = RowBuffer(size)   # zeros where not measured
        self._measured_rows: List[bool] = []
        self._last_t: Optional[float] = None
        self._measured: Optional[bool] = None
        self._count = 0
        # recorded(): the last row of its velocity and acceleration filters
        self._tails: Tuple[Optional[_Tail], Optional[_Tail]] = (None, None)

    @property
    def cutoff_hz(self) -> float:
        """Return the low-pass cut-off [Hz]."""
        return self._velocity.cutoff_hz

    def reset(self) -> None:
        """Forget all samples (the next estimates need fresh samples)."""
        self._velocity.reset()
        self._acceleration.reset()
        self._last_t = None
        self._count = 0

    def update(self, t: float, q: np.ndarray, dq: Optional[np.ndarray] = None
               ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Feed one sample; return (q̇, q̈) once the filters have enough samples, else None.

        Parameters
        ----------
        t
            Sample time [time_unit s], increasing.
        q
            Positions [rad or m].
        dq
            Measured velocities [rad/s or m/s], or None to differentiate the positions.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time (the sample is ignored).

        """
        self._next_in_run(t, dq is not None)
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

    def record(self, t: float, q: np.ndarray, dq: Optional[np.ndarray] = None) -> bool:
        """
        Store one sample (rules as ``update``); return True if it will have estimates.

        ``recorded`` computes them.  An overflow, which ``update`` answers with a restart,
        shows up there as non-finite estimates.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time (the sample is ignored).

        """
        measured = dq is not None
        run_index = self._next_in_run(t, measured)
        self._recorder.add(t, q, run_index)
        self._measured_velocities.append(0.0 if dq is None else dq)
        self._measured_rows.append(measured)
        return run_index >= _FIRST_ESTIMATE[measured]

    def recorded(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (q, q̇, q̈, ready) at the rows recorded since the last call; (rows, size)."""
        t, q, run = self._recorder.take()
        measured = np.array(self._measured_rows, dtype=bool)
        measured_velocities = self._measured_velocities.take()
        self._measured_rows = []
        omega = self._velocity._omega
        unit = self.time_unit
        velocity_tail, acceleration_tail = self._tails
        differentiated = ~measured & (run >= 1)
        velocity = _slopes_filtered(omega, t, q, differentiated, unit, velocity_tail)
        velocity_tail = _tail(t, q, differentiated, velocity, velocity_tail)
        if measured.any():
            velocity[measured] = measured_velocities[measured]
        # q̈ exists from the first estimate on: the rows after the first velocity of a run.
        ready = run >= np.where(measured, _FIRST_ESTIMATE[True], _FIRST_ESTIMATE[False])
        acceleration = _slopes_filtered(omega, t, velocity, ready, unit, acceleration_tail)
        self._tails = (velocity_tail,
                       _tail(t, velocity, ready, acceleration, acceleration_tail))
        return q, velocity, acceleration, ready
