"""
Joint motion by a constant-jerk Kalman filter per joint, on an estimated sampling clock.

Model (README R9k), per joint, state x = [q, q̇, q̈, q⃛] [rad, rad/s, rad/s², rad/s³] (m for a
prismatic joint), driven by white snap (the 4th derivative) of power spectral density S
[rad²/s⁷]: over an interval T

    x_k = F(T) x_{k-1} + w_k,
    F = [[1, T, T²/2, T³/6], [0, 1, T, T²/2], [0, 0, 1, T], [0, 0, 0, 1]],
    Q_ij = S T^(7-i-j) / ((7-i-j) (3-i)! (3-j)!)      (i, j = 0..3),

measured z = [q] or [q, q̇] (JointState.velocity when given) with noise R = diag(σ_q², σ_v²);
σ_q = resolution / √12 (the quantisation of an encoder of that resolution).  The estimate at a
sample is the filter's posterior there: no delay for motions of constant jerk.

Sample times: a stamp may be the sampling instant (a real-time loop that stamps what it
reads) or that instant plus a jitter δt (a stamp taken when the message is built), and a
jitter read as time turns into a position error q̇ δt — at 1 rad/s and ±0.1 ms already 30
times an encoder step of 19 bits.  ``SampleClock`` tells the two apart from the stamps
themselves.  With d_k the deviation of an interval from the period, stamp noise e on a
regular clock gives a lag-1 autocorrelation ρ = cov(d_k, d_{k-1}) / var d = -1/2, while
irregular but true sampling instants (each interval drawn afresh) give ρ = 0.  While
ρ < ``REGULAR_RHO`` (over ``CLOCK_WINDOW`` intervals) the samples are taken to lie on a
regular clock, tracked by a critically damped α-β filter (t̂_k = t̂_{k-1} + m T̂ + α r,
T̂ += β r / m, β = α² / (2 - α), r the stamp's residual, m the periods since the last sample:
dropped samples are accepted); otherwise, and until enough intervals are seen, the stamps
are the sampling instants.  A stamp more than ``RESYNC`` periods off resyncs the clock (a rate
change, a pause).  ``clock='stamps'`` always uses the stamps.

The intervals alone cannot tell a regular sampler with jittering stamps from a sampler that
itself jitters and stamps each reading when it is taken (a control loop stamping its read;
ros2_control does): both give ρ = -1/2, and the regular clock would then add the error the
stamps did not have.  The positions tell them apart (``TimingTest``): each is extrapolated
from the three before it on either timing, and the timing with the clearly smaller residuals
(q̇ δt on the wrong one) is used; without motion the ρ rule stands.  What is learned of the
clock survives a gap (a new run resyncs its phase).  Measured velocities that the gate drops
while the clock of jittering stamps is still learned (the first ``CLOCK_WINDOW`` intervals of
a stream) are not counted as inconsistent: they are the clock's, not the driver's, fault.

Gains: every joint of one noise class shares its covariance and gains, which depend only on
the intervals.  The covariance recursion runs on intervals rounded to a relative
``GAIN_QUANTUM``, so a regular stream soon reaches steady gains that are reused; the state is
propagated over the exact estimated interval, A_k = (I - K H) F(T_k).  ``update`` (the node)
and ``record`` + ``recorded`` (the replay) run the same clock and gain sequence, so they
agree to rounding.
"""

from __future__ import annotations

from collections import OrderedDict
import copy
from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from tosm_monitor.estimation.lowpass import JointRuns, RowBuffer

__all__ = ['JointNoise', 'KalmanJointEstimator', 'PositionNoise', 'SampleClock', 'TimingTest']

GAIN_QUANTUM = 0.005        # [-] relative resolution of the intervals the gains are made for
_LOG_STEP = math.log1p(GAIN_QUANTUM)
RESYNC = 0.3                 # [periods] a stamp farther from the clock resyncs it
CLOCK_WINDOW = 200           # [samples] window of the clock's noise statistics
REGULAR_RHO = (-0.35, -0.25)  # ρ below the first: a regular clock; above the second: stamps
JITTER_VISIBLE = 1e-3        # [periods] interval deviations that show stamp jitter
TIMING_DECIDED = 20.0        # TimingTest: how much better, over a window, to decide for good
TIMING_RATIO = 2.0           # TimingTest: how much better one timing must fit to be chosen
_STEADY_RTOL = 1e-12         # covariance change below which the gains are steady
_PRIOR_STD = (10.0, 100.0, 1.0e4)   # prior std of q̇, q̈, q⃛ at a run's first sample
VELOCITY_GATE = 6.0          # [σ] a measured velocity farther from the prediction is not used
READY_FACTOR = 2.0           # a run's first estimate: σ of q̈ within this × its steady value
_READY_STEP = math.log1p(0.1)  # ... that of the interval rounded to a relative 10%
_SETTLE_STEPS = 100          # samples of a run with gains made sample by sample
_SETTLE_ITERATIONS = 5000    # at most, to the fixed point of one interval's covariance
_SETTLE_RTOL = 1e-6          # close enough to it (the gains then agree to about as much)
NOISE_MOTION = 0.5           # [resolutions per interval] a joint this fast shows its noise
NOISE_EQUAL = 1e-3           # [resolutions] increments this close are a quantised step's
NOISE_MARGIN = 2.0           # the σ_q used: this times the measured bound, at most configured
NOISE_STEPS = 6              # ... in factors of 2 down to 2^-6 of the configured (gains remade)
NOISE_EVERY = 32             # [samples] between two residuals, once measured (cost)
_RING_ORDER = [[(slot + k) & 3 for k in (1, 2, 3, 0)] for slot in range(4)]   # oldest first
_NONE: Tuple[int, ...] = ()    # PositionNoise.add's answer when nothing changed


@dataclass(frozen=True)
class JointNoise:
    """
    Noise model of one joint (see the module docstring).

    Attributes
    ----------
    resolution
        Position resolution [rad or m]; σ_q = resolution / √12.
    velocity_sigma
        Noise of a measured velocity [rad/s or m/s].
    snap_psd
        Process noise: power spectral density S of the snap [rad²/s⁷ or m²/s⁷].

    """

    resolution: float
    velocity_sigma: float
    snap_psd: float

    @property
    def position_sigma(self) -> float:
        """Return σ_q [rad or m]."""
        return self.resolution / math.sqrt(12.0)


def _visible(period: Optional[float], c0: float) -> bool:
    """Return True if deviations of variance ``c0`` [s²] show jitter of a ``period`` [s] clock."""
    return period is not None and c0 > (JITTER_VISIBLE * period) ** 2


def _learning(samples: int, alpha: float, period: Optional[float], c0: float) -> bool:
    """Return True while a clock of gain ``alpha`` learns (``SampleClock.learning``)."""
    return samples < CLOCK_WINDOW and alpha < 1.0 and _visible(period, c0)


class SampleClock:
    """
    The sampling instants behind the stamps of one stream (see the module docstring).

    Two clocks run side by side: the stamps as they are, and a regular clock fitted to
    them (α-β).  ``update`` returns the regular clock's time while ``regular`` (the stamps'
    intervals look like a regular clock with jitter) and the caller has not found that the
    stamps fit the data better (``prefer_stamps``, see ``TimingTest``); else the stamp.

    Parameters
    ----------
    gain
        α of the regular clock's tracker [-]; 1 (or more) always follows the stamps.

    Attributes
    ----------
    regular
        True while the stamps' intervals look like a regular clock with jitter.
    period
        Estimated sample period [s].
    resyncs
        How often the stamps left the clock.
    stamp_time, clock_time
        The latest sample's time by the stamps and by the regular clock [s from the first
        stamp].

    """

    def __init__(self, gain: float = 0.02):
        self.alpha = min(float(gain), 1.0)
        self.beta = self.alpha ** 2 / (2.0 - self.alpha)
        self.reset()

    def reset(self) -> None:
        """Start afresh at the next stamp: forget the clock and its statistics."""
        self.period: Optional[float] = None     # the regular clock's
        self.regular = False
        self.resyncs = 0
        self._c0 = self._c1 = self._mean = 0.0
        self._last_d: Optional[float] = None
        self._samples = 0
        self.restart()

    def restart(self) -> None:
        """Start a new run at the next stamp (after a gap): keep what is known of the clock."""
        self._origin: Optional[int] = None
        self._t = 0.0                     # the latest time returned
        self.stamp_time = self.clock_time = 0.0
        self._on_clock = False            # the latest time returned was the clock's

    @property
    def jitter_visible(self) -> bool:
        """
        Return True if the intervals deviate by more than ``JITTER_VISIBLE`` periods (rms).

        Stamps more exact than that (a clock's own, rounded to nanoseconds) need no clock.
        """
        return _visible(self.period, self._c0)

    @property
    def learning(self) -> bool:
        """
        Return True while the clock of jittering stamps is learned (estimated clock).

        That is: fewer than ``CLOCK_WINDOW`` intervals judged, and their jitter visible.
        """
        return _learning(self._samples, self.alpha, self.period, self._c0)

    @property
    def autocorrelation(self) -> float:
        """Return ρ, the lag-1 autocorrelation of the interval deviations [-]."""
        return self._c1 / self._c0 if self._c0 > 0.0 else 0.0

    def update(self, ns: int, prefer_stamps: bool = False) -> Tuple[float, float]:
        """
        Return (sample time, interval from the previous one) [s] of stamp ``ns``.

        Times are seconds from the run's first stamp; the first interval is 0.
        ``prefer_stamps``: return the stamp's time even while ``regular``.
        """
        times: List[float] = []
        intervals: List[float] = []
        self.run((ns,), 0, prefer_stamps, False, times, intervals, [])
        return times[0], intervals[0]

    def run(self, stamps: Sequence[int], start: int, prefer_stamps: bool, watch: bool,
            times: List[float], intervals: List[float], learning: List[bool]) -> int:
        """
        ``update`` by ``stamps[start:]`` in turn; return the index after the last one taken.

        The one implementation of the clock (``update`` is a run of one): a run's samples in
        one loop over local variables (the replay's runs of joint states).

        Parameters
        ----------
        stamps
            Sample stamps [ns].
        start
            Index of the first stamp to take.
        prefer_stamps
            ``update``'s, for every sample taken.
        watch
            Stop after the first sample after which the intervals look regular or the clock
            learns (the samples ``TimingTest`` takes, which may change ``prefer_stamps`` for
            the next).
        times, intervals, learning
            Appended per sample taken: its time and interval [s] (``update``'s) and whether
            the clock still learns after it.

        Returns
        -------
        int
            The index after the last stamp taken.

        """
        alpha, beta, window = self.alpha, self.beta, CLOCK_WINDOW
        origin, t, stamp_time, clock_time = self._origin, self._t, self.stamp_time, self.clock_time
        period, mean, on_clock_before = self.period, self._mean, self._on_clock
        samples, c0, c1, last_d, regular = (self._samples, self._c0, self._c1, self._last_d,
                                            self.regular)
        resyncs = self.resyncs
        k, end = start, len(stamps)
        while k < end:
            ns = stamps[k]
            k += 1
            if origin is None:
                origin = ns
                t = 0.0                 # (restart set it so)
                times.append(0.0)
                intervals.append(0.0)
            else:
                stamp = (ns - origin) * 1e-9
                previous, last_stamp = t, stamp_time
                stamp_time = stamp
                if period is None:
                    period = mean = stamp - last_stamp
                    t = clock_time = stamp
                    times.append(stamp)
                    intervals.append(stamp - previous)
                else:
                    periods = max(1.0, round((stamp - clock_time) / period))
                    predicted = clock_time + periods * period
                    residual = stamp - predicted
                    if abs(residual) > RESYNC * period:   # a rate change, a pause: start over
                        resyncs += 1
                        if periods == 1.0:
                            period = stamp - last_stamp
                        clock_time = stamp
                        t = max(stamp, previous + 1e-9)
                        on_clock_before = False
                        times.append(t)
                        intervals.append(t - previous)
                    else:
                        raw = (stamp - last_stamp) / periods
                        # the interval statistics: c0, c1 the deviations' variance and
                        # lag-1 covariance over up to CLOCK_WINDOW intervals; regular by
                        # ρ = c1 / c0 once the window is full (the period before this one)
                        d = raw - mean
                        w = 1.0 / min(samples + 1, window)
                        c0 += w * (d * d - c0)
                        if last_d is not None:
                            c1 += w * (d * last_d - c1)
                        last_d = d
                        samples += 1
                        if samples >= window and alpha < 1.0:
                            rho = c1 / c0 if c0 > 0.0 else 0.0
                            visible = _visible(period, c0)
                            if regular and (rho > REGULAR_RHO[1] or not visible):
                                regular = False
                            elif not regular and rho < REGULAR_RHO[0] and visible:
                                regular = True
                        mean += (raw - mean) / min(samples, window)
                        if samples < window:
                            period = mean        # until the tracker has a good start
                            clock_time = stamp
                        else:
                            clock_time = predicted + alpha * residual
                            period += beta * residual / periods
                        on_clock = regular and not prefer_stamps
                        if on_clock and on_clock_before:
                            # On the clock: the interval is the period; the phase correction
                            # α r moves the clock's time but is not read as motion (it is the
                            # stamps' noise, filtered).
                            interval = periods * period
                            t = clock_time
                        else:
                            t = max(clock_time if on_clock else stamp, previous + 1e-9)
                            interval = t - previous
                        on_clock_before = on_clock
                        times.append(t)
                        intervals.append(interval)
            learns = _learning(samples, alpha, period, c0)
            learning.append(learns)
            if watch and (regular or learns):
                break
        self._origin, self._t, self.stamp_time, self.clock_time = origin, t, stamp_time, clock_time
        self.period, self._mean, self._on_clock = period, mean, on_clock_before
        self._samples, self._c0, self._c1, self._last_d, self.regular = (samples, c0, c1, last_d,
                                                                         regular)
        self.resyncs = resyncs
        return k


class TimingTest:
    """
    Which times fit the positions better: the stamps or the regular clock (``SampleClock``).

    A regular sampler whose stamps jitter (a stamp taken when the message is built) and a
    sampler that itself jitters but stamps each reading when it is taken (a control loop's
    read) give the same stamps; only the positions tell them apart.  Each sample's position
    is extrapolated from the three before it by the quadratic through them, once on the
    stamps' times and once on the clock's: with the wrong times the residual holds q̇ δt
    (δt the difference of the two times), with the right ones the positions' own noise and
    q⃛ T³.  The sums of the squared residuals over all joints, exponentially weighted over
    ``CLOCK_WINDOW`` samples, decide with a factor ``TIMING_RATIO`` of hysteresis; without
    motion the two are alike and nothing changes.

    Once one timing fits ``TIMING_DECIDED`` times better over ``CLOCK_WINDOW`` samples the
    choice is final (it is the driver's; the test then costs nothing).  It runs only while the
    intervals look regular or the clock is still learned: otherwise the stamps are used and
    there is nothing to choose.

    Attributes
    ----------
    prefer_stamps
        True once the stamps fit the positions clearly better than the clock.
    decided
        True once the choice is final.

    """

    def __init__(self, size: int):
        self._q = np.zeros((3, size))       # the last three positions, oldest first
        self.prefer_stamps = False
        self.decided = False
        self.energy = [0.0, 0.0]            # weighted Σ r² on (stamp, clock) times [rad²]
        self._samples = 0
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new run); the decision stays (it is the driver's)."""
        self._times: List[Tuple[float, float]] = []

    @staticmethod
    def _weights(t: Sequence[float], at: float) -> Tuple[float, float, float]:
        """Return the Lagrange weights of the quadratic through times ``t`` at ``at``."""
        t0, t1, t2 = t
        return ((at - t1) * (at - t2) / ((t0 - t1) * (t0 - t2)),
                (at - t0) * (at - t2) / ((t1 - t0) * (t1 - t2)),
                (at - t0) * (at - t1) / ((t2 - t0) * (t2 - t1)))

    def add(self, stamp_time: float, clock_time: float, q: np.ndarray) -> None:
        """Add one sample: its times by the stamps and by the clock [s], positions."""
        times = self._times
        if len(times) == 3:
            s, c = zip(*times)
            if min(s[1] - s[0], s[2] - s[1], c[1] - c[0], c[2] - c[1]) > 0.0:
                weights = np.array([self._weights(s, stamp_time),
                                    self._weights(c, clock_time)])
                residual = q - weights @ self._q
                energy = (residual * residual).sum(axis=1).tolist()
                keep = 1.0 - 1.0 / CLOCK_WINDOW
                self.energy = [keep * e + r for e, r in zip(self.energy, energy)]
                stamps, clock = self.energy
                if self.prefer_stamps and clock * TIMING_RATIO < stamps:
                    self.prefer_stamps = False
                elif not self.prefer_stamps and stamps * TIMING_RATIO < clock:
                    self.prefer_stamps = True
                self._samples += 1
                self.decided = self._samples >= CLOCK_WINDOW and (
                    min(stamps, clock) * TIMING_DECIDED < max(stamps, clock))
            times.pop(0)
        times.append((stamp_time, clock_time))
        self._q[:-1] = self._q[1:]
        self._q[-1] = q


class PositionNoise:
    """
    The joints' position noise as their positions show it: an upper bound, per noise class.

    Each sample's positions (every ``NOISE_EVERY``-th once a class is measured) are
    extrapolated from the three before it by the quadratic through them, on the filter's own
    times (``TimingTest._weights``).  The residual r holds the positions' noise, of variance
    (1 + Σ w²) σ_q² for white noise (20 σ_q² on a regular clock), plus q⃛ T³ and what the
    times are off: σ̂² = an average of r² / (1 + Σ w²) (the mean of a joint's first ``window``
    residuals, then an exponential average of weight 1/``window``) bounds σ_q² from above.
    Only joints moving more than ``NOISE_MOTION`` configured resolutions in each of the three
    intervals count (an encoder of the configured resolution: at least a count in each), and
    not with three increments equal to within ``NOISE_EQUAL`` resolutions: a quantised
    encoder at rest reads one count, and one stepping the same count three times has a
    residual of 0; both hide its noise (exact positions never repeat an increment so).  Each
    joint has its own σ̂; a class's is the largest of its joints with ``window`` residuals
    (a joint that has not moved yet is not known; one that is measured noisier raises the
    class).  The σ_q used is ``NOISE_MARGIN`` σ̂ rounded up to a factor of 2 of the
    configured (√2–4 σ̂ with half a factor of hysteresis, so that the gains are remade rarely:
    ``_GainSchedule.retune``), never above the configured (an encoder finer than configured,
    or a simulation's exact positions, is weighed by what it shows; a coarser one stays at its
    configuration: a residual above it may be the motion's jerk) and not below
    2^-``NOISE_STEPS`` of it.  The statistics survive a gap (they are the sensor's).  Noise
    correlated from sample to sample (positions a driver low-passes) shows less in third
    differences than it has: the bound holds for white noise, as of an encoder.

    Parameters
    ----------
    classes
        The joints (column indices) of each noise class.
    sigmas, resolutions
        Configured σ_q and resolution of each class [rad or m].
    window
        Residuals per joint that make a measurement (0: never measured).

    """

    def __init__(self, classes: Sequence[np.ndarray], sigmas: Sequence[float],
                 resolutions: Sequence[float], window: int):
        self.window = int(window)
        self._classes = list(classes)
        self.configured = [float(v) for v in sigmas]
        size = sum(len(c) for c in classes)
        self._threshold = np.zeros(size)
        self._equal = np.zeros(size)
        for index, resolution in zip(classes, resolutions):
            self._threshold[index] = NOISE_MOTION * resolution
            self._equal[index] = NOISE_EQUAL * resolution
        self.measured: List[Optional[float]] = [None] * len(self._classes)
        self.steps = [0] * len(self._classes)        # σ_q used = configured · 2^-steps
        self._mean = np.zeros(size)                  # per joint: the average of r² / (1 + Σw²)
        self._count = np.zeros(size)                 # per joint: residuals so far
        self._q = np.zeros((4, size))                # the last four positions, a ring
        self._sparse = False                         # a class is measured: residuals sparse
        self._t = [0.0] * 4
        self.reset()

    def reset(self) -> None:
        """Forget the last positions (a new run); the measurement stays."""
        self._samples = 0                        # of this run

    def used(self, c: int) -> float:
        """Return the σ_q that class ``c``'s gains are made for [rad or m]."""
        return self.configured[c] * 2.0 ** -self.steps[c]

    def add(self, t: float, q: np.ndarray) -> Sequence[int]:
        """
        Add a sample (filter time [s], positions); return the classes whose σ_q changed.

        A residual is taken at every sample until a class is measured, then at every
        ``NOISE_EVERY``-th (a residual costs about what the filter's own update does).
        """
        slot = self._samples & 3
        self._q[slot] = q
        self._t[slot] = t
        self._samples += 1
        if self._samples < 4:
            return _NONE
        if self._sparse:                         # a residual now and then
            if self._samples % NOISE_EVERY:
                return _NONE
        elif not (np.abs(q - self._q[(slot - 1) & 3]) > self._threshold).any():
            return _NONE                          # learning, but nothing moves: no residual
        return self._residual(slot)

    def add_run(self, times: Sequence[float], q: np.ndarray) -> List[Tuple[int, int, float]]:
        """
        ``add`` each of a run's samples (times [s], rows of ``q``) in turn.

        Returns (row, class, σ_q used from that row on) of each change, in order.  Once a
        class is measured only the rows with a residual are looked at (and the last four
        kept): the same residuals and changes as ``add`` row by row.
        """
        changes: List[Tuple[int, int, float]] = []
        k, n = 0, len(times)
        while k < n and not self._sparse:
            changes.extend((k, c, self.used(c)) for c in self.add(times[k], q[k]))
            k += 1
        before = self._samples - k               # this run's samples before its row 0
        first = max(k, 3 - before)               # the rows of 4 samples or more
        due = first + (-(before + first + 1)) % NOISE_EVERY      # samples % NOISE_EVERY == 0
        for row in range(due, n, NOISE_EVERY):
            self._keep(times, q, max(k, row - 3), row + 1, before)
            changes.extend((row, c, self.used(c)) for c in self._residual((before + row) & 3))
        self._keep(times, q, max(k, n - 4), n, before)
        return changes

    def _keep(self, times: Sequence[float], q: np.ndarray, begin: int, end: int,
              before: int) -> None:
        """Put rows ``begin``..``end`` of a run into the ring, as ``add`` would have."""
        for row in range(begin, end):
            slot = (before + row) & 3
            self._q[slot] = q[row]
            self._t[slot] = times[row]
        self._samples = max(self._samples, before + end)

    def _residual(self, slot: int) -> Sequence[int]:
        """Take the residual of the sample in ``slot`` (its three before it in the ring)."""
        order = _RING_ORDER[slot]                                  # oldest first
        window = self._q[order]
        times = [self._t[k] for k in order]
        weights = TimingTest._weights(times[:3], times[3])
        residual = np.array([-weights[0], -weights[1], -weights[2], 1.0]) @ window
        steps = window[1:] - window[:-1]
        moving = np.flatnonzero((np.abs(steps).min(axis=0) > self._threshold)
                                & (steps.max(axis=0) - steps.min(axis=0) > self._equal))
        if not len(moving):
            return _NONE
        scale = 1.0 + weights[0] ** 2 + weights[1] ** 2 + weights[2] ** 2
        count = self._count[moving] + 1.0
        self._count[moving] = count
        mean = self._mean[moving]
        self._mean[moving] = mean + (residual[moving] ** 2 / scale - mean) / np.minimum(
            count, self.window)
        if count.max() < self.window:
            return _NONE
        return [c for c in range(len(self._classes)) if self._judge(c)]

    def _judge(self, c: int) -> bool:
        """Set class ``c``'s measured σ̂ (its joints' largest); return True if σ_q used changes."""
        index = self._classes[c]
        known = self._count[index] >= self.window
        if not known.any():
            return False
        self._sparse = True
        sigma = math.sqrt(float(self._mean[index][known].max()))
        self.measured[c] = sigma
        ratio = self.configured[c] / max(NOISE_MARGIN * sigma, 1e-300)
        x = min(max(math.log2(ratio), 0.0), float(NOISE_STEPS))
        steps = self.steps[c]
        if math.floor(x) > steps:
            steps = math.floor(x)
        elif x < steps - 0.5:
            steps = max(0, math.floor(x + 0.5))
        if steps == self.steps[c]:
            return False
        self.steps[c] = steps
        return True


def _transition(interval: float) -> np.ndarray:
    t = interval
    return np.array([[1.0, t, t * t / 2.0, t ** 3 / 6.0],
                     [0.0, 1.0, t, t * t / 2.0],
                     [0.0, 0.0, 1.0, t],
                     [0.0, 0.0, 0.0, 1.0]])


def _process_noise(interval: float, psd: float) -> np.ndarray:
    q = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            power = 7 - i - j
            q[i, j] = psd * interval ** power / (
                power * math.factorial(3 - i) * math.factorial(3 - j))
    return q


class _GainSchedule:
    """
    Covariance and gains of one noise class, sample by sample (see the module docstring).

    ``start`` returns the gains of a run's first sample, ``step`` those of the next; each is
    an index into ``gains``: (I - K H, K), so that x_k = (I - K H) F(T_k) x_{k-1} + K z_k
    (the first sample's entry sets x from the measurement).
    """

    CACHE = 512              # steady gains kept (intervals within ±GAIN_QUANTUM share one)
    LIMIT = 4 * CACHE        # gain entries kept before ``compact`` drops the unused ones

    def __init__(self, noise: JointNoise, measured: bool):
        self.measured = measured
        self.psd = noise.snap_psd
        sigma_v = noise.velocity_sigma
        self.r = np.diag([noise.position_sigma ** 2] + ([sigma_v ** 2] if measured else []))
        self.h = np.eye(4)[:2 if measured else 1]
        prior = [noise.position_sigma ** 2, (sigma_v if measured else _PRIOR_STD[0]) ** 2,
                 _PRIOR_STD[1] ** 2, _PRIOR_STD[2] ** 2]
        self._p0 = np.diag(prior)
        init = np.zeros((4, len(self.r)))
        init[0, 0] = 1.0
        if measured:
            init[1, 1] = 1.0
        self.gains: List[Tuple[np.ndarray, np.ndarray]] = [(np.zeros((4, 4)), init)]
        # [I - K H | K] per entry, K padded to two columns: x_k = that @ [F x_{k-1}; q; q̇]
        # in one product (update and recorded alike; q̇ = 0 without measured velocities)
        self.combined: List[np.ndarray] = [_combined(*self.gains[0])]
        self.smoother_gains: List[np.ndarray] = [np.zeros((4, 4))]
        self.gates: List[float] = [math.inf]     # velocity innovation bound per gain entry
        self._steady: 'OrderedDict[int, Tuple[int, np.ndarray]]' = OrderedDict()
        self._steady_q2: Dict[int, float] = {}    # q̈'s steady variance by 10% interval
        self._models: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}
        self._p = self._p0
        self._interval: Optional[int] = None
        self._is_steady = False
        self._steps = 0

    def compact(self) -> None:
        """
        Drop the gain entries no later sample can use, once there are more than ``LIMIT``.

        Every run start adds the entries of its first samples (made sample by sample): a
        filter that runs for days would keep them all.  Kept: the start's entry and the
        steady ones; call only when no sample holds an index yet to be used (between runs,
        nothing recorded and unresolved).
        """
        if len(self.gains) <= self.LIMIT:
            return
        keep = [0] + sorted({index for index, _ in self._steady.values()})
        moved = {old: new for new, old in enumerate(keep)}
        for name in ('gains', 'combined', 'gates', 'smoother_gains'):
            entries = getattr(self, name)
            setattr(self, name, [entries[k] for k in keep])
        self._steady = OrderedDict((key, (moved[index], p))
                                   for key, (index, p) in self._steady.items())

    def retune(self, position_sigma: float) -> None:
        """
        Make the gains from here on for position noise ``position_sigma`` [rad or m].

        The covariance carries on sample by sample from where it is (the gains follow the
        Riccati recursion from there, as at a run's start, instead of switching to the new
        steady ones with a covariance that does not belong to them), then settles; the steady
        gains of every interval are made anew.
        """
        self.r = self.r.copy()
        self.r[0, 0] = position_sigma ** 2
        self._steady.clear()
        self._steady_q2.clear()
        self._interval = None
        self._is_steady = False
        self._steps = 0

    def settled(self) -> bool:
        """
        Return True if q̈'s variance is within ``READY_FACTOR``² of its steady value.

        After the latest sample, against the steady value of that interval (True once the
        gains are steady).  A run's first estimates come from its first samples and the
        priors: from three 19-bit positions 2 ms apart σ(q̈) is ~20 rad/s², and ~100 from
        12-bit ones at 1 kHz, against 0.1 and 7 once steady (the covariance alone tells, so
        the rule holds for ``record`` as for ``update``).
        """
        if self._is_steady:
            return True
        if self._interval is None:
            return False
        # the steady value of the interval rounded to 10% (a factor of 2 of σ does not tell
        # closer intervals apart; jittered stamps would make a fixed point per 0.5% key, ms
        # each, at every run's start)
        key = round(self._interval * _LOG_STEP / _READY_STEP)
        steady = self._steady_q2.get(key)
        if steady is None:              # the covariance's fixed point (``_settle``'s), its q̈
            t = math.exp(key * _READY_STEP)        # to 1e-4 of q̈'s: enough for a bound
            p = self._fixed_point(_transition(t), _process_noise(t, self.psd), self._p0, 1e-4,
                                  (2, 2))
            steady = self._steady_q2[key] = float(p[2, 2])
        return float(self._p[2, 2]) <= READY_FACTOR ** 2 * steady

    def start(self) -> int:
        """Return the gain index of a run's first sample (state set from the measurement)."""
        self._p = self._p0
        self._interval = None
        self._is_steady = False
        self._steps = 0
        return 0

    def _model(self, key: int) -> Tuple[np.ndarray, np.ndarray]:
        model = self._models.get(key)
        if model is None:
            t = math.exp(key * _LOG_STEP)
            model = self._models[key] = (_transition(t), _process_noise(t, self.psd))
            if len(self._models) > 4 * self.CACHE:
                self._models.clear()
        return model

    def _recursion(self, f: np.ndarray, q: np.ndarray, p: np.ndarray) -> tuple:
        """Return (prior, innovation covariance, gain, I - K H, posterior) after P."""
        prior = f @ p @ f.T + q
        s = self.h @ prior @ self.h.T + self.r
        k = np.linalg.solve(s, self.h @ prior).T      # P Hᵀ S⁻¹ (S, P symmetric)
        i_kh = np.eye(4) - k @ self.h
        return prior, s, k, i_kh, i_kh @ prior @ i_kh.T + k @ self.r @ k.T   # Joseph form

    def _entry(self, f: np.ndarray, p_before: np.ndarray, prior: np.ndarray, s: np.ndarray,
               k: np.ndarray, i_kh: np.ndarray) -> int:
        self.gains.append((i_kh, k))
        self.combined.append(_combined(i_kh, k))
        self.gates.append(VELOCITY_GATE * math.sqrt(s[1, 1]) if self.measured else math.inf)
        # RTS smoother gain of the previous sample: P_{k-1} Fᵀ (P⁻_k)⁻¹ (``recorded(smooth)``)
        self.smoother_gains.append(np.linalg.solve(prior, f @ p_before).T)
        return len(self.gains) - 1

    def _fixed_point(self, f: np.ndarray, q: np.ndarray, p: np.ndarray, rtol: float,
                     part: tuple = ()) -> np.ndarray:
        """
        Return the covariance iterated from ``p`` until ``part`` of it (all: ``()``) settles.

        That is: until a step changes it by at most ``rtol`` of itself (at most
        ``_SETTLE_ITERATIONS`` steps of model ``f``, ``q``).
        """
        for _ in range(_SETTLE_ITERATIONS):
            after = self._recursion(f, q, p)[4]
            done = np.all(np.abs(after[part] - p[part]) <= rtol * np.abs(after[part]))
            p = after
            if done:
                break
        return p

    def _settle(self, key: int) -> Tuple[int, np.ndarray]:
        """Return the steady gains of one interval: the covariance iterated to its fixed point."""
        f, q = self._model(key)
        p = self._fixed_point(f, q, self._p, _SETTLE_RTOL)
        prior, s, k, i_kh, p = self._recursion(f, q, p)
        entry = (self._entry(f, p, prior, s, k, i_kh), p)
        self._steady[key] = entry
        if len(self._steady) > self.CACHE:
            self._steady.popitem(last=False)
        return entry

    def step(self, interval: float) -> int:
        """
        Return the gain index for the next sample, ``interval`` [s] after the previous.

        The covariance runs on the interval rounded to a relative ``GAIN_QUANTUM``: sample by
        sample while a run starts, then (or as soon as it has converged) the steady gains of
        that interval, made once and reused (irregular streams cost a look-up, too).
        """
        return self.steps((interval,))[0]

    def steps(self, intervals: Sequence[float]) -> List[int]:
        """Return ``step``'s gain index of each of a run's intervals [s], in turn."""
        indices: List[int] = []
        steady = self._steady[self._interval][0] if self._is_steady else -1
        log, size = math.log, _LOG_STEP
        for interval in intervals:
            key = round(log(max(interval, 1e-9)) / size)
            if steady >= 0 and key == self._interval:
                indices.append(steady)
            else:
                indices.append(self._step(key))
                steady = self._steady[key][0] if self._is_steady else -1
        return indices

    def _step(self, key: int) -> int:
        """``step`` of an interval's key, unless the gains are steady at that key."""
        self._steps += 1
        if self._is_steady or self._steps > _SETTLE_STEPS:
            entry = self._steady.get(key)
            if entry is None:
                entry = self._settle(key)
            else:
                self._steady.move_to_end(key)
            self._p, self._interval, self._is_steady = entry[1], key, True
            return entry[0]
        f, q = self._model(key)
        prior, s, k, i_kh, p = self._recursion(f, q, self._p)
        converged = key == self._interval and np.all(
            np.abs(p - self._p) <= _STEADY_RTOL * np.abs(p))
        index = self._entry(f, self._p, prior, s, k, i_kh)
        self._is_steady = bool(converged)
        if converged:
            self._steady[key] = (index, p)
            if len(self._steady) > self.CACHE:
                self._steady.popitem(last=False)
        self._p = p
        self._interval = key
        return index


class KalmanJointEstimator(JointRuns):
    """
    Joint velocities, accelerations and jerks from JointState-like samples.

    The interface of ``lowpass.JointMotionEstimator``: ``update`` returns (q̇, q̈) once a run
    has lasted ``warmup`` [s] (and at least 3 samples, 2 with measured velocities); ``jerk``
    holds q⃛ of the last update; ``record`` / ``recorded`` give the same for a whole
    recording.  A gap longer than ``max_gap``, or a switch between measured and estimated
    velocities, restarts the run.

    Parameters
    ----------
    noises
        One ``JointNoise`` per joint.
    max_gap
        Longest tolerated interval between samples [s].
    time_unit
        Seconds per unit of the sample times (1e-9: integer nanoseconds).
    clock
        'estimated' (``SampleClock``) or 'stamps'.
    clock_gain
        ``SampleClock`` gain α.
    warmup
        Time from a run's first sample to its first estimate, at least [s] (the estimate
        also waits for q̈'s σ within ``READY_FACTOR`` × its steady value: ``_ready``).
    noise_window
        Residuals over which ``PositionNoise`` measures each class's position noise; the
        gains are then made for what it finds (0: the configured noise only).

    """

    def __init__(self, noises: Sequence[JointNoise], max_gap: float = 0.1,
                 time_unit: float = 1e-9, clock: str = 'estimated', clock_gain: float = 0.02,
                 warmup: float = 0.025, noise_window: int = 0):
        if clock not in ('estimated', 'stamps'):
            raise ValueError(f"clock must be 'estimated' or 'stamps', got {clock!r}")
        self.size = len(noises)
        self.max_gap = float(max_gap)
        self.time_unit = float(time_unit)
        self.warmup = float(warmup)
        self.clock = SampleClock(clock_gain if clock == 'estimated' else 1.0)
        self._timing = TimingTest(self.size) if clock == 'estimated' else None
        classes: Dict[JointNoise, List[int]] = {}
        for k, noise in enumerate(noises):
            classes.setdefault(noise, []).append(k)
        self._classes = [np.array(index, dtype=int) for index in classes.values()]
        self._whole = len(self._classes) == 1
        self._schedules: Dict[bool, List[_GainSchedule]] = {
            measured: [_GainSchedule(noise, measured) for noise in classes]
            for measured in (False, True)}
        self.position_noise = PositionNoise(
            self._classes, [noise.position_sigma for noise in classes],
            [noise.resolution for noise in classes], noise_window) if noise_window else None
        self._x = np.zeros((4, self.size))
        # update()'s work space: the prior F x, then z = [q; q̇]
        self._stacked = np.empty((6, self.size))
        self.jerk: Optional[np.ndarray] = None
        self.velocity_rejections = 0      # measured velocities not used (inconsistent)
        self._last_t: Optional[float] = None
        self._measured: Optional[bool] = None
        self._count = 0
        self._run_ready = False           # the run has given estimates (``_ready``)
        # record(): positions, measured velocities and their row (-1: none), intervals,
        # gain keys (2 × gain index + measured, per class), ready
        self._rec_q = RowBuffer(self.size)
        self._rec_v = RowBuffer(self.size)
        self._rec_vrow: List[int] = []
        self._rec_interval: List[float] = []
        self._rec_keys: list = []
        self._rec_ready: List[bool] = []
        self._rec_counted: List[bool] = []      # velocities not used are counted
        self._rec_x = np.zeros((4, self.size))   # recorded(): the state after its last row
        self._rec_smoothed: Optional[bool] = None   # recorded() gave rows: smoothed or not
        # recorded(smooth, emit): the rows filtered forward but not yet given, for the next
        # backward pass (q, ready, filtered states, transitions, run starts, per class the
        # smoother gains)
        self._held: Optional[Tuple[np.ndarray, ...]] = None
        self._held_gains: List[np.ndarray] = []

    @property
    def classes(self) -> List[np.ndarray]:
        """Return the columns of each noise class (``position_noise``'s classes, in order)."""
        return self._classes

    def reset(self) -> None:
        """Forget all samples (the next estimates need a fresh run; the clock stays known)."""
        self.clock.restart()
        if self._timing is not None:
            self._timing.reset()
        if self.position_noise is not None:
            self.position_noise.reset()
        self._last_t = None
        self._count = 0
        self._run_ready = False
        self.jerk = None

    def adopt_clock(self, other: 'KalmanJointEstimator') -> None:
        """
        Take ``other``'s sampling clock and timing choice, from a new run (nothing recorded).

        The stamps' clock is the stream's, not the filter's: a switch between measured and
        estimated velocities (a new filter of the same joints) keeps what was learned of it.
        A fresh clock uses the jittering stamps as sampling instants while it learns
        (``CLOCK_WINDOW`` intervals), and a filter started so in mid-motion read q̇ δt as
        motion: q̈ off by 150 rad/s² (19-bit encoders, ±0.1 ms jitter, 2.6 rad/s).
        """
        self.clock = copy.deepcopy(other.clock)
        self.clock.restart()
        if self._timing is not None and other._timing is not None:
            self._timing = copy.deepcopy(other._timing)
            self._timing.reset()

    def _advance(self, t: float, measured: bool, q: np.ndarray) -> Tuple[int, float, float]:
        """Apply the run rules (``JointRuns``); return (index in run, time, interval)."""
        run_index = self._next_in_run(t, measured)
        self._bound_gains(run_index)
        clock = self.clock
        if self._timing is None:
            timed = clock.update(self._ns(t))
        else:
            timed = clock.update(self._ns(t), self._timing.prefer_stamps)
            if self._timing_takes():
                self._timing.add(clock.stamp_time, clock.clock_time, q)
        if self.position_noise is not None:
            for c in self.position_noise.add(timed[0], q):      # the noise measured anew
                self._retune(c, self.position_noise.used(c))
        return (run_index,) + timed

    def _ns(self, t: float) -> int:
        """Return a sample time in nanoseconds (``time_unit``)."""
        return int(t) if self.time_unit == 1e-9 else int(round(t * self.time_unit * 1e9))

    def _bound_gains(self, run_index: int) -> None:
        """Compact the gain tables every 1024 samples of a run, when no gain index is held."""
        if not run_index & 1023 and not self._rec_keys:
            self._compact()

    def _timing_takes(self) -> bool:
        """
        Return True if ``TimingTest`` takes the latest sample.

        Only while the choice can matter: the intervals look regular, or may come to.
        """
        clock = self.clock
        return (self._timing is not None and not self._timing.decided
                and (clock.regular or clock.learning))

    def _retune(self, c: int, sigma: float) -> None:
        """Make class ``c``'s gains, with and without velocities, for σ_q ``sigma`` [rad or m]."""
        for schedules in self._schedules.values():
            schedules[c].retune(sigma)

    def _compact(self) -> None:
        """Bound the gain tables (``_GainSchedule.compact``); no sample may hold an index."""
        for schedules in self._schedules.values():
            for schedule in schedules:
                schedule.compact()

    def _gain_ids(self, run_index: int, interval: float, measured: bool) -> List[int]:
        schedules = self._schedules[measured]
        if run_index == 0:
            return [s.start() for s in schedules]
        return [s.step(interval) for s in schedules]

    def _gain_key(self, run_index: int, interval: float, measured: bool):
        """Return a recorded sample's gain key: 2 × gain index + measured (a tuple per class)."""
        ids = self._gain_ids(run_index, interval, measured)
        return 2 * ids[0] + measured if self._whole else tuple(2 * i + measured for i in ids)

    def _ready(self, run_index: int, sample_time: float, measured: bool) -> bool:
        """
        Return True if a sample gives estimates: from the run's first that does on.

        That is: the 2nd sample with measured velocities, else the 3rd, ``warmup`` after the
        run's first, and every class's q̈ known to ``READY_FACTOR`` × its steady σ
        (``_GainSchedule.settled``).
        """
        if not self._run_ready:
            self._run_ready = (run_index >= (1 if measured else 2)
                               and sample_time >= self.warmup - 1e-12
                               and all(s.settled() for s in self._schedules[measured]))
        return self._run_ready

    def update(self, t: float, q: np.ndarray, dq: Optional[np.ndarray] = None
               ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Feed one sample; return (q̇, q̈) once the run has warmed up, else None.

        The arrays returned (and ``jerk``) are views of the state, replaced at the next update.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time (the sample is ignored).

        """
        measured = dq is not None
        run_index, sample_time, interval = self._advance(t, measured, q)
        schedules = self._schedules[measured]
        if self._whole:        # one noise class: [F x; q; q̇] and one product (the common case)
            schedule = schedules[0]
            gain = schedule.step(interval) if run_index else schedule.start()
            stacked = self._stacked
            if run_index:
                np.matmul(_transition(interval), self._x, out=stacked[:4])
            else:
                stacked[:4] = self._x
            stacked[4] = q
            stacked[5] = (self._gated(dq, stacked[1], schedule.gates[gain]) if measured
                          else 0.0)
            x = schedule.combined[gain] @ stacked
        else:
            ids = self._gain_ids(run_index, interval, measured)
            prior = _transition(interval) @ self._x if run_index else self._x
            x = np.empty_like(prior)
            for index, schedule, gain in zip(self._classes, schedules, ids):
                a, b = schedule.gains[gain]
                z = b[:, :1] * q[index]
                if measured:
                    z = z + b[:, 1:] * self._gated(dq[index], prior[1, index],
                                                   schedule.gates[gain])
                x[:, index] = a @ prior[:, index] + z
        self._x = x
        if not math.isfinite(float(x[1:].sum())):
            self.reset()            # finite inputs whose estimates overflowed: start afresh
            self._last_t = t
            self._x = np.zeros((4, self.size))
            return None
        if not self._ready(run_index, sample_time, measured):
            return None
        self.jerk = x[3]
        return x[1], x[2]

    def _gated(self, measured: np.ndarray, predicted: np.ndarray, gate: float) -> np.ndarray:
        """Return ``_gate``'s velocities; count those not used (unless the clock learns)."""
        velocities, off = _gate(measured, predicted, gate)
        if off and not self.clock.learning:
            self.velocity_rejections += off
        return velocities

    def record(self, t: float, q: np.ndarray, dq: Optional[np.ndarray] = None) -> bool:
        """
        Store one sample (rules as ``update``); return True if it will have estimates.

        Raises
        ------
        ValueError
            If ``t`` is not after the previous sample's time (the sample is ignored).

        """
        measured = dq is not None
        run_index, sample_time, interval = self._advance(t, measured, q)
        key = self._gain_key(run_index, interval, measured)
        ready = self._ready(run_index, sample_time, measured)
        self._rec_q.append(q)
        self._rec_vrow.append(self._rec_v.append(dq) if measured else -1)
        self._rec_interval.append(interval if run_index else -1.0)
        self._rec_keys.append(key)
        self._rec_ready.append(ready)
        self._rec_counted.append(not self.clock.learning)
        return ready

    def continues(self, ts: Sequence[float], measured: bool) -> bool:
        """
        Return True if samples at times ``ts`` would each continue the run, with estimates.

        That is: each after the one before it (the first after the latest sample), none
        after a gap, the same velocity mode, and the run giving estimates already (``_ready``:
        every later sample of the run then does), so ``record_run`` may take them.
        """
        if (self._last_t is None or measured != self._measured or not self._run_ready
                or not len(ts)):
            return False
        last, unit, max_gap = self._last_t, self.time_unit, self.max_gap
        for t in ts:
            if not t > last or (t - last) * unit > max_gap:
                return False
            last = t
        return True

    def record_run(self, ts: Sequence[float], q: np.ndarray, dq: Optional[np.ndarray] = None
                   ) -> None:
        """
        Store samples (times ``ts`` (n,), rows of ``q`` and ``dq``) that ``continues`` allows.

        The same as ``record`` of each in turn, stage by stage over the run: the clock (with
        the timing test at the samples it takes: its choice is the clock's next input), the
        position noise (at the samples with a residual, once measured), then the gain
        schedule (retuned at the rows where the noise changed), and the rows stored at once.
        Each stage depends only on those before it, so the order is ``record``'s.
        """
        measured = dq is not None
        n = len(ts)
        if not n:
            return
        self._bound_gains(self._count)               # ``_advance``'s, at the run's first row
        self._last_t, self._measured = ts[-1], measured    # the run rules (``continues``)
        self._count += n
        ns = [self._ns(t) for t in ts]
        clock, timing = self.clock, self._timing
        times: List[float] = []
        intervals: List[float] = []
        learning: List[bool] = []
        k = 0
        while k < n:
            watch = timing is not None and not timing.decided
            k = clock.run(ns, k, timing is not None and timing.prefer_stamps, watch, times,
                          intervals, learning)
            if watch and self._timing_takes():
                timing.add(clock.stamp_time, clock.clock_time, q[k - 1])
        changes = [] if self.position_noise is None else self.position_noise.add_run(times, q)
        schedules = self._schedules[measured]
        ids: List[List[int]] = [[] for _ in schedules]
        begin = 0
        for row, c, sigma in changes + [(n, -1, 0.0)]:
            for gains, schedule in zip(ids, schedules):
                gains.extend(schedule.steps(intervals[begin:row]))
            begin = row
            if c >= 0:                                       # the noise measured anew
                self._retune(c, sigma)
        keys = [[2 * i + measured for i in gains] for gains in ids]
        self._rec_keys.extend(keys[0] if self._whole else zip(*keys))
        self._rec_interval.extend(intervals)
        self._rec_counted.extend([not learns for learns in learning])
        self._rec_ready.extend([True] * n)
        self._rec_q.extend(q)
        if measured:
            first = self._rec_v.extend(dq)
            self._rec_vrow.extend(range(first, first + n))
        else:
            self._rec_vrow.extend([-1] * n)

    def recorded(self, smooth: bool = False, emit: Optional[int] = None
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Return (q, q̇, q̈, ready) at every recorded row; (rows, size) arrays.

        ``recorded_jerk`` then holds q⃛ of every row.  The same recursion as ``update``'s,
        with the matrices of all rows made at once.  An overflow, which ``update`` answers
        with a restart, shows up as non-finite estimates.  ``smooth``: the
        Rauch-Tung-Striebel smoother instead (every row from the samples of its run before
        and after it; not causal, for post-analysis).

        Each call gives the rows recorded since the previous one and frees them; the filter
        carries on from its state after the last row given, so the rows are the same however
        the calls cut them.  The smoother, with ``emit``, gives only the first ``emit`` rows
        not yet given and holds the others, filtered forward: the next call's backward pass
        starts at its newest row and runs through them.  A row given so has seen the samples
        up to the newest of its call, not the whole run's: the gains contract the rest (by
        ~0.885 per sample at 500 Hz with the default noise), so a fixed lookahead gives the
        whole-run smoother to rounding (``StabilityMonitor``'s ``SMOOTHER_LOOKAHEAD``).

        Raises
        ------
        RuntimeError
            If ``smooth`` differs from that of an earlier call that gave rows.

        """
        if self._rec_smoothed is not None and smooth != self._rec_smoothed:
            raise RuntimeError('a recording is smoothed or filtered from its first recorded() '
                               'call on, not both')
        q = self._rec_q.take()
        rows = len(q)
        v = np.zeros_like(q)
        vrow = np.array(self._rec_vrow, dtype=np.int64)
        if (vrow >= 0).any():
            v[vrow >= 0] = self._rec_v.take()[vrow[vrow >= 0]]
        else:
            self._rec_v.take()
        interval = np.array(self._rec_interval)
        start = interval < 0.0
        transition = _transitions(np.where(start, 0.0, interval))
        counted = np.array(self._rec_counted, dtype=bool)
        keys = np.array(self._rec_keys, dtype=np.int64).reshape(rows, len(self._classes))
        states = np.zeros((rows, 4, self.size))
        smoother_gains = []
        for c, index in enumerate(self._classes):
            tables = [np.array(self._schedules[m][c].combined) for m in (False, True)]
            key = keys[:, c]
            measured = (key & 1).astype(bool)
            gain = key >> 1
            combined = np.where(measured[:, None, None],
                                tables[1][np.minimum(gain, len(tables[1]) - 1)],
                                tables[0][np.minimum(gain, len(tables[0]) - 1)])
            gates = np.array(self._schedules[True][c].gates)[np.minimum(
                gain, len(self._schedules[True][c].gates) - 1)]
            gates = np.where(measured, gates, np.inf)
            combined[start, :, :4] = 0.0
            states[:, :, index], gated = _linear_recursion(combined, transition, q[:, index],
                                                           v[:, index], gates, counted,
                                                           self._rec_x[:, index])
            self.velocity_rejections += gated
            if smooth:
                smoother = [np.array(self._schedules[m][c].smoother_gains) for m in (0, 1)]
                smoother_gains.append(np.where(
                    measured[:, None, None], smoother[1][np.minimum(gain, len(smoother[1]) - 1)],
                    smoother[0][np.minimum(gain, len(smoother[0]) - 1)]))
        ready = np.array(self._rec_ready, dtype=bool)
        if rows:
            self._rec_x = states[-1].copy()
            self._rec_smoothed = smooth
        for stored in (self._rec_vrow, self._rec_interval, self._rec_keys, self._rec_ready,
                       self._rec_counted):
            stored.clear()
        self._compact()
        if smooth:
            return self._smoothed(q, ready, states, transition, start, smoother_gains, emit)
        self.recorded_jerk = states[:, 3]
        return q, states[:, 1], states[:, 2], ready

    def _smoothed(self, q: np.ndarray, ready: np.ndarray, filtered: np.ndarray,
                  transition: np.ndarray, start: np.ndarray, gains: List[np.ndarray],
                  emit: Optional[int]) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``recorded(smooth=True)``: the backward pass over the held and the new rows."""
        if self._held is not None:
            q, ready, filtered, transition, start = (
                np.concatenate([held, new]) for held, new
                in zip(self._held, (q, ready, filtered, transition, start)))
            gains = [np.concatenate([held, new]) for held, new in zip(self._held_gains, gains)]
        smoothed = filtered.copy()
        for index, c_rows in zip(self._classes, gains):
            smoothed[:, :, index] = _rts(filtered[:, :, index], c_rows, transition, start)
        given = len(q) if emit is None else min(max(int(emit), 0), len(q))
        self._held, self._held_gains = None, []
        if given < len(q):
            self._held = tuple(a[given:].copy() for a in (q, ready, filtered, transition, start))
            self._held_gains = [c_rows[given:].copy() for c_rows in gains]
        self.recorded_jerk = smoothed[:given, 3]
        return q[:given], smoothed[:given, 1], smoothed[:given, 2], ready[:given]


def _gate(measured: np.ndarray, predicted: np.ndarray, gate: float) -> Tuple[np.ndarray, int]:
    """
    Return (velocities to use, how many measured ones were not).

    The measured velocities, the prediction where one is off by more than ``gate``
    [rad/s or m/s; inf: never].
    """
    off = np.abs(measured - predicted) > gate
    if not off.any():
        return measured, 0
    return np.where(off, predicted, measured), int(off.sum())


def _combined(i_kh: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Return [I - K H | K] with K padded to two columns (4, 6)."""
    return np.hstack((i_kh, gain, np.zeros((4, 2 - gain.shape[1]))))


def _rts(filtered: np.ndarray, gains: np.ndarray, f: np.ndarray, start: np.ndarray
         ) -> np.ndarray:
    """
    Rauch-Tung-Striebel backward pass: x̂_k = x_k + C_{k+1} (x̂_{k+1} - F_{k+1} x_k).

    ``gains[k]`` holds C for the step into row k (made with the covariances of the forward
    pass), ``f[k]`` that step's transition; a row where a run starts is not linked to the
    one before it.
    """
    out = filtered.copy()
    for k in range(len(out) - 2, -1, -1):
        if not start[k + 1]:
            out[k] = filtered[k] + gains[k + 1] @ (out[k + 1] - f[k + 1] @ filtered[k])
    return out


def _transitions(intervals: np.ndarray) -> np.ndarray:
    """Return F(T) for every interval, (n, 4, 4)."""
    t = intervals
    f = np.zeros((len(t), 4, 4))
    f[:, range(4), range(4)] = 1.0
    f[:, 0, 1] = f[:, 1, 2] = f[:, 2, 3] = t
    f[:, 0, 2] = f[:, 1, 3] = t * t / 2.0
    f[:, 0, 3] = t ** 3 / 6.0
    return f


def _linear_recursion(combined: np.ndarray, f: np.ndarray, q: np.ndarray, v: np.ndarray,
                      gates: np.ndarray, counted: np.ndarray, start: np.ndarray
                      ) -> Tuple[np.ndarray, int]:
    """
    Return (x, velocities not used): x_k = M_k [F_k x_{k-1}; q_k; v_k], M_k = [A_k | B_k].

    x is (n, 4, m), every row; x_{-1} = ``start`` (4, m).

    v_k is replaced by the prediction (F_k x_{k-1})[1] for a joint where it is off by more
    than ``gates[k]`` (inf: never; no velocity measured: v_k = 0 and B's second column is 0),
    counted where ``counted[k]``.  Step by step with the matrices made beforehand: the same
    products, in the same order, as the online filter (numpy has no linear recurrence with
    matrix coefficients).  The gates are checked for all rows at once afterwards (velocities
    that contradict the positions are rare); from the first row that fails, the rows are made
    again one by one with the check.
    """
    n, m = q.shape
    out = np.empty((n, 4, m))
    if n == 0:
        return out, 0
    stacked = np.empty((n, 6, m))         # [F_k x_{k-1}; q_k; v_k] of every row
    stacked[:, 4] = q
    stacked[:, 5] = v
    x = np.array(start, dtype=float)
    matmul = np.matmul
    for k in range(n):                    # each product into its place: no temporaries
        row = stacked[k]
        matmul(f[k], x, out=row[:4])
        x = matmul(combined[k], row, out=out[k])
    gated = np.flatnonzero(np.isfinite(gates))
    if len(gated) == 0:
        return out, 0
    previous = np.concatenate([np.asarray(start, dtype=float)[None], out[:-1]])
    predicted = np.einsum('kj,kjm->km', f[gated, 1], previous[gated])
    failed = (np.abs(v[gated] - predicted) > gates[gated][:, None]).any(axis=1)
    if not failed.any():
        return out, 0
    first = int(gated[np.argmax(failed)])
    x = previous[first].copy()
    rejected = 0
    for k in range(first, n):
        row = stacked[k]
        matmul(f[k], x, out=row[:4])
        row[5], off = _gate(v[k], row[1], gates[k])
        if counted[k]:
            rejected += off
        x = matmul(combined[k], row, out=out[k])
    return out, rejected
