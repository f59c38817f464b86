"""
Admissible planar base accelerations: the exact set that keeps every φ_i >= φ_min (R13).

Pure numpy + Pinocchio, no ROS; the node, the governor and the replay share it.

Derivation (README R13).  For a fixed configuration, velocity and joint accelerations, the
ground wrench is affine in the platform's spatial acceleration a_0 (the time derivative of
the twist's components in B, as everywhere in the core):

    W_c(a_0) = RNEA(q, v, [a_0 - g; ddq]) = W_c(0) + M_00(q) a_0,

M_00 the upper-left 6 × 6 block of the joint-space inertia matrix (CRBA): the composite
spatial inertia of the whole robot about B's origin (without the platform's own inertia
when ``platform_inertia`` is off, R6).  So every margin is affine in a_0 (R4, R5):

    φ_i(a_0) = φ_i(0) + G_i a_0,    G_i = L_i^T M_00 / TOM_norm.

Over the planar accelerations u = (a_x, a_y, α_z) (accel components 0, 1 and 5; the others
held at the state's values), {u : φ_i(u) >= φ_min for every i} is a convex polygon (prism):
the intersection of the half-spaces -G_i,u u <= φ_i(u = 0) - φ_min.  Along any direction w
the admissible scalings s w form one interval [low, high]; the braking that keeps the
path's curvature (v and ω scaled together, as a velocity smoother with ``scale_velocities``
does) is the direction w = -(v_x, v_y, ω_z), and s is then the rate at which the twist's
scale falls from 1 to 0 [1/s].  The velocity terms of W_c(0) shrink as the robot slows, so
the braking rate must be admissible at every twist λ (v_x, v_y, ω_z), λ from 1 to 0: those
terms are quadratic in the velocity, so φ_i(λ) = c_0 + c_1 λ + c_2 λ² exactly (three core
evaluations), and the least of each over [0, 1] gives the rate in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import NamedTuple, Optional, Sequence

import numpy as np
import pinocchio as pin

from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult

__all__ = ['AccelerationLimits', 'AdmissibleSet', 'Braking', 'Interval', 'PLANAR',
           'SUMMARY_NAMES', 'emergency_stop', 'limits_batch', 'stop_rate',
           'stoppable_scale', 'summary', 'summary_batch']

PLANAR = (0, 1, 5)
"""Indices of (a_x, a_y, α_z) in the core's 6-vector accel."""
_TINY_GAIN = 1e-12      # [1/(m/s²)] a gain below this does not bound a direction


class Interval(NamedTuple):
    """Admissible scalings s of a direction: [low, high] (NaN, NaN when empty) [-]."""

    low: float
    high: float

    @property
    def empty(self) -> bool:
        """Return True when no scaling is admissible."""
        return math.isnan(self.low)


@dataclass(frozen=True)
class AdmissibleSet:
    """
    The planar base accelerations u = (a_x, a_y, α_z) that keep every φ_i >= φ_min.

    Attributes
    ----------
    gains
        (n, 3) dφ_i/du [1/(m/s²), 1/(m/s²), 1/(rad/s²)].
    margins0
        (n,) φ_i at u = 0, the other accel components as in the state [-].
    phi_min
        The threshold [-].
    current
        (3,) the state's own u [m/s², m/s², rad/s²].

    Notes
    -----
    Half-spaces A u <= b with A = -gains, b = margins0 - phi_min (``halfspaces``).

    """

    gains: np.ndarray
    margins0: np.ndarray
    phi_min: float
    current: np.ndarray

    def halfspaces(self) -> tuple:
        """Return (A, b): the set is {u : A u <= b}, A (n, 3), b (n,)."""
        return -self.gains, self.margins0 - self.phi_min

    def margins(self, u: Sequence[float]) -> np.ndarray:
        """Return φ_i at planar acceleration(s) ``u`` (..., 3) [-], exactly (affine)."""
        return self.margins0 + np.asarray(u, dtype=float) @ self.gains.T

    def contains(self, u: Sequence[float]) -> bool:
        """Return True if ``u`` keeps every φ_i >= φ_min."""
        return bool(np.all(self.margins(u) >= self.phi_min))

    def interval(self, direction: Sequence[float]) -> Interval:
        """
        Return the scalings s >= 0 for which s · direction is admissible.

        ``direction`` (3,) [m/s², m/s², rad/s² per unit s].  ``high`` is inf when nothing
        bounds it; ``low`` > 0 when even u = 0 is not admissible but enough of this
        acceleration would be (NaN, NaN: none is).
        """
        rate = self.gains @ np.asarray(direction, dtype=float)    # dφ_i/ds
        slack = self.margins0 - self.phi_min                      # φ_i(0) - φ_min
        low, high = 0.0, math.inf
        for r, b in zip(rate.tolist(), slack.tolist()):
            if r > _TINY_GAIN:                 # φ_i rises with s: s >= -b / r
                low = max(low, -b / r)
            elif r < -_TINY_GAIN:              # φ_i falls with s: s <= b / -r
                high = min(high, b / -r)
            elif b < 0.0:                      # below φ_min whatever s
                return Interval(math.nan, math.nan)
        if low > high:
            return Interval(math.nan, math.nan)
        return Interval(low, high)

    def limit(self, direction: Sequence[float]) -> float:
        """
        Return the largest admissible s >= 0 along ``direction`` with [0, s] admissible.

        0.0 when u = 0 itself is not admissible (no acceleration along it is safe to ask for).
        """
        interval = self.interval(direction)
        if interval.empty or interval.low > 0.0:
            return 0.0
        return interval.high

    def section(self, alpha: float = 0.0, bound: float = 100.0) -> np.ndarray:
        """
        Return the vertices (k, 2) [m/s²] of the set's section at α_z = ``alpha``.

        Counter-clockwise; clipped to |a_x|, |a_y| <= ``bound`` where the set is unbounded;
        empty (0, 2) when the section is.
        """
        a, b = self.halfspaces()
        b = b - a[:, 2] * alpha
        a = a[:, :2]
        box = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        a = np.vstack([a, box])
        b = np.concatenate([b, np.full(4, bound)])
        # A handful of half-planes: every pairwise intersection, kept if feasible (no
        # polygon-clipping library is among the dependencies, and this is 10 lines).
        points = []
        for i in range(len(a)):
            for j in range(i + 1, len(a)):
                matrix = np.array([a[i], a[j]])
                if abs(np.linalg.det(matrix)) < 1e-12:
                    continue
                point = np.linalg.solve(matrix, [b[i], b[j]])
                if np.all(a @ point <= b + 1e-9 * (1.0 + np.abs(b))):
                    points.append(point)
        if not points:
            return np.zeros((0, 2))
        points = np.unique(np.round(np.array(points), 12), axis=0)
        centre = points.mean(axis=0)
        order = np.argsort(np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0]))
        return points[order]


class Braking(NamedTuple):
    """
    A stop from the current twist with its curvature kept, at the admissible rate.

    Attributes
    ----------
    rate
        Fall rate of the twist's scale [1/s] (inf: nothing bounds it; 0: not admissible).
    deceleration
        Linear deceleration of B's origin [m/s²] (rate × |v|).
    yaw_deceleration
        Of the yaw rate [rad/s²] (rate × |ω_z|).
    time
        Time to stop [s] (0 at rest; inf when no braking is admissible).
    distance
        Path length of B's origin until it stops [m].

    """

    rate: float
    deceleration: float
    yaw_deceleration: float
    time: float
    distance: float


class AccelerationLimits:
    """
    Admissible planar base accelerations of a configured robot (README R13).

    Parameters
    ----------
    evaluator
        The core evaluator (its robot, payloads, TOM_norm and ``platform_inertia``).

    """

    def __init__(self, evaluator: StabilityEvaluator):
        self.evaluator = evaluator
        self.model = evaluator.model
        self.data = self.model.createData()
        self._lines_t = np.ascontiguousarray(evaluator.polygon.plucker.T)     # (6, n)

    def gains(self, q: Sequence[float]) -> np.ndarray:
        """
        Return G (n, 6) = L^T M_00(q) / TOM_norm: dφ_i / d accel [1/(m/s²), 1/(rad/s²)].

        M_00 is the composite inertia of the free-flyer's subtree after Pinocchio's CRBA
        (``Ycrb[1]``, in B at the identity); without the platform's inertia (R6) when the
        evaluator leaves it out.
        """
        evaluator = self.evaluator
        pin.crba(self.model, self.data, evaluator.configuration(q))
        block = self.data.Ycrb[1].matrix()
        if not evaluator.platform_inertia:
            block = block - self.model.inertias[1].matrix()
        return (block @ self._lines_t).T * (1.0 / evaluator.tom_norm)

    def from_result(self, q, result: StabilityResult, accel=None, phi_min: float = 0.0
                    ) -> AdmissibleSet:
        """
        Return the admissible set from the core's result of the state (no second RNEA).

        ``accel`` is the state's (the one ``result`` was evaluated with): φ_i(u = 0) =
        φ_i - G_i,u u_state, exact since φ_i is affine in u.
        """
        accel = np.zeros(6) if accel is None else np.asarray(accel, dtype=float)
        current = accel[list(PLANAR)].copy()
        gains = np.ascontiguousarray(self.gains(q)[:, list(PLANAR)])
        margins0 = np.asarray(result.margins, dtype=float) - gains @ current
        return AdmissibleSet(gains, margins0, float(phi_min), current)

    def admissible_set(self, q, dq=None, ddq=None, twist=None, accel=None, gravity=None,
                       phi_min: float = 0.0, gains: Optional[np.ndarray] = None
                       ) -> AdmissibleSet:
        """
        Return the admissible set of the state (core conventions) for ``phi_min`` [-].

        ``gains`` (from ``gains(q)``) may be passed to save the CRBA when q is unchanged.

        Raises
        ------
        ValueError
            If the state is not finite.

        """
        accel = np.zeros(6) if accel is None else np.array(accel, dtype=float)
        current = accel[list(PLANAR)].copy()
        accel[list(PLANAR)] = 0.0
        result = self.evaluator.evaluate(q, dq, ddq, twist, accel, gravity)
        gains = self.gains(q) if gains is None else gains
        return AdmissibleSet(np.ascontiguousarray(gains[:, list(PLANAR)]),
                             np.array(result.margins, dtype=float), float(phi_min), current)

    def twist_quadratic(self, q, dq=None, ddq=None, twist=None, accel=None, gravity=None,
                        at_one: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Return (3, n) c with φ_i(λ) = c_0 + c_1 λ + c_2 λ² at the twist λ · ``twist``.

        With the planar acceleration zero (the other components of ``accel`` kept).  The
        ground wrench's velocity terms are quadratic in the velocity [λ twist; q̇] (R2: RNEA's
        bias forces, and the platform's v ×* I v): so three evaluations, λ = 0, 1, -1, give
        it exactly.  ``at_one``: φ_i at λ = 1 if known (an admissible set's ``margins0``).
        """
        twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=float)
        still = np.zeros(6) if accel is None else np.array(accel, dtype=float)
        still[list(PLANAR)] = 0.0
        evaluator = self.evaluator
        # the three passes differ only in the twist: the configuration and the acceleration
        # are made once, the velocity's first six entries set before each pass (the
        # evaluator's reused buffers; RNEA keeps no reference to them)
        config = evaluator.configuration(q)
        acceleration = evaluator._acceleration(still, ddq, gravity)
        velocity = evaluator._velocity(None, dq)
        wrenches = np.empty((3, 6))
        for row, sign in enumerate((0.0, 1.0, -1.0) if at_one is None else (0.0, -1.0)):
            velocity[:6] = sign * twist
            wrenches[row] = pin.rnea(self.model, evaluator.data, config, velocity,
                                     acceleration)[:6]
            if not evaluator.platform_inertia:
                wrenches[row] -= evaluator._platform_inertial_wrench(sign * twist, still)
        phi = (wrenches @ self._lines_t) * (1.0 / evaluator.tom_norm)
        if at_one is None:
            zero, one, minus = phi
        else:
            zero, minus, one = phi[0], phi[1], np.asarray(at_one, dtype=float)
        return np.array([zero, 0.5 * (one - minus), 0.5 * (one + minus) - zero])

    def braking(self, q, dq=None, ddq=None, twist=None, accel=None, gravity=None,
                phi_min: float = 0.0, current: Optional[AdmissibleSet] = None) -> Braking:
        """
        Return the stop from ``twist`` with its curvature kept, at the admissible rate.

        The rate is the largest s for which s (-v_x, -v_y, -ω_z) is admissible at every twist
        of the stop, λ (v_x, v_y, ω_z) for λ from 1 to 0 (their other components scaled
        alike): exact, from ``twist_quadratic`` (``stop_rate``).  ``current``: the state's own
        admissible set for ``phi_min``, to save its evaluation and its CRBA.
        """
        twist = np.zeros(6) if twist is None else np.asarray(twist, dtype=float)
        planar = twist[list(PLANAR)]
        speed, yaw = math.hypot(planar[0], planar[1]), abs(float(planar[2]))
        if speed == 0.0 and yaw == 0.0:
            return Braking(math.inf, 0.0, 0.0, 0.0, 0.0)
        gains = (self.gains(q)[:, list(PLANAR)] if current is None else current.gains)
        coefficients = self.twist_quadratic(q, dq, ddq, twist, accel, gravity,
                                            None if current is None else current.margins0)
        rate = stop_rate(coefficients, gains @ -planar, phi_min)
        if rate == 0.0:
            return Braking(0.0, 0.0, 0.0, math.inf, math.inf)
        stop = 1.0 / rate
        return Braking(rate, rate * speed, rate * yaw, stop, 0.5 * speed * stop)

    def emergency_stop_margins(self, q, dq=None, ddq=None, twist=None, accel=None,
                               gravity=None, deceleration: float = 1.0) -> np.ndarray:
        """Return φ_i (n,) if the base braked now at ``deceleration`` (``emergency_stop``)."""
        admissible = self.admissible_set(q, dq, ddq, twist, accel, gravity)
        return admissible.margins(emergency_stop(twist, deceleration))


def emergency_stop(twist: Optional[Sequence[float]], deceleration: float) -> np.ndarray:
    """
    Return the planar acceleration u (3,) of a stop at ``deceleration`` [m/s²], curvature kept.

    u = -(deceleration / |v|) (v_x, v_y, ω_z); turning on the spot (|v| = 0), the yaw rate
    braked at ``deceleration`` [rad/s²]; standing still, 0.
    """
    if twist is None:
        return np.zeros(3)
    planar = np.asarray(twist, dtype=float)[list(PLANAR)]
    speed = math.hypot(planar[0], planar[1])
    if speed > 0.0:
        return -deceleration / speed * planar
    if planar[2] != 0.0:
        return np.array([0.0, 0.0, -math.copysign(deceleration, planar[2])])
    return np.zeros(3)


def _quadratic_min(c0: float, c1: float, c2: float, end: float) -> float:
    """Return the least of c0 + c1 λ + c2 λ² over λ in [0, end]."""
    least = min(c0, c0 + c1 * end + c2 * end * end)
    if c2 > 0.0:
        vertex = -c1 / (2.0 * c2)
        if 0.0 < vertex < end:
            least = min(least, c0 + c1 * vertex + c2 * vertex * vertex)
    return least


def stop_rate(coefficients: np.ndarray, rates: np.ndarray, phi_min: float,
              end: float = 1.0) -> float:
    """
    Return the largest admissible braking rate s [1/s] over the twist scales λ in [0, end].

    ``coefficients`` (3, n): φ_i(λ) (``twist_quadratic``); ``rates`` (n,): dφ_i/ds of the
    braking acceleration s (-v_x, -v_y, -ω_z).  The interval rule of
    ``AdmissibleSet.interval`` at every λ: an axis whose φ_i falls with s bounds s by
    (φ_i(λ) - φ_min) / -rate_i, its least over λ; one whose φ_i rises needs s at least
    (φ_min - φ_i(λ)) / rate_i, its most; 0 when even s = 0 is not admissible at some λ
    (as ``AdmissibleSet.limit``), inf when nothing bounds it.
    """
    low, high = 0.0, math.inf
    for c0, c1, c2, r in zip(*coefficients.tolist(), rates.tolist()):
        least = _quadratic_min(c0 - phi_min, c1, c2, end)
        if r > _TINY_GAIN:
            low = max(low, -least / r)
        elif r < -_TINY_GAIN:
            high = min(high, least / -r)
        elif least < 0.0:
            return 0.0
    if low > high or low > 0.0:
        return 0.0
    return high


def stoppable_scale(coefficients: np.ndarray, rates: np.ndarray, phi_min: float,
                    needed: float) -> float:
    """
    Return the largest λ in [0, 1] with ``stop_rate(coefficients, λ rates, phi_min, λ)`` >= needed.

    The governor's speed cap: braking from λ times a twist at the rate ``needed`` [1/s], its
    acceleration -needed λ c, dφ_i/ds = λ rates_i, through the twist scales μ in [0, λ].
    Per axis, with q_i(μ) = φ_i(μ) - φ_min and m_i(λ) its least over [0, λ] (non-increasing
    in λ), ``stop_rate`` >= needed holds exactly when m_i(λ) >= k_i λ for every axis, k_i =
    needed |rates_i| for an axis whose φ_i falls with the braking, else 0 (a gain below
    1e-12 bounds nothing).  k_i λ does not fall, so the condition holds on [0, λ*_i] and
    λ*_i is where g_i = m_i - k_i λ reaches 0: a root of q_i(λ) = k_i λ, or m_i's value at 0
    or at the vertex of a convex q_i over k_i.  λ* = the largest such candidate (or 1) at
    which g_i >= 0, the least over the axes: exact, where a bisection on ``stop_rate`` took
    14 calls for 6e-5 of the target.  0 when even λ = 0 is not admissible.
    """
    scale = 1.0
    for c0, c1, c2, rate in zip(*coefficients.tolist(), rates.tolist()):
        c0 -= phi_min
        k = needed * -rate if rate < -_TINY_GAIN else 0.0
        if c0 < 0.0:
            return 0.0
        candidates = [1.0]
        a, b = c2, c1 - k                          # q_i(λ) - k λ = a λ² + b λ + c0
        disc = b * b - 4.0 * a * c0
        if disc >= 0.0 and (a != 0.0 or b != 0.0):
            # the stable pair (no cancellation when a is small): q / a and c0 / q
            half = -0.5 * (b + math.copysign(math.sqrt(disc), b))
            if a != 0.0:
                candidates.append(half / a)
            if half != 0.0:
                candidates.append(c0 / half)
        if k > 0.0:
            candidates.append(c0 / k)
            if c2 > 0.0:
                vertex = -c1 / (2.0 * c2)
                if vertex > 0.0:
                    candidates.append((c0 + c1 * vertex + c2 * vertex * vertex) / k)
        tolerance = 1e-12 * (1.0 + abs(c0) + abs(c1) + abs(c2) + k)
        best = 0.0
        for lam in candidates:
            if best < lam <= 1.0 and _quadratic_min(c0, c1, c2, lam) - k * lam >= -tolerance:
                best = lam
        scale = min(scale, best)
    return scale


SUMMARY_NAMES = ('phi_min', 'admissible', 'current.a_x', 'current.a_y', 'current.alpha_z',
                 'accel.forward', 'decel.forward', 'accel.left', 'accel.right', 'yaw.ccw',
                 'yaw.cw', 'braking.rate', 'braking.deceleration', 'braking.time',
                 'braking.distance', 'emergency.deceleration', 'emergency.margin')
"""Names of ``summary``'s values, in order (the node's ``~/acceleration_limits``)."""


def summary(admissible: AdmissibleSet, braking: Braking, emergency_deceleration: float,
            emergency_margin: float) -> list:
    """
    Return the values named by ``SUMMARY_NAMES`` (README R13, units there).

    φ_min [-]; 1.0 if the current planar acceleration is admissible, else 0.0; the current
    (a_x, a_y, α_z); the largest accelerations along +x, -x (braking while driving
    forward), +y, -y [m/s²] and +α_z, -α_z [rad/s²] (positive numbers; 0 when even no
    acceleration is admissible, inf when unbounded); the braking with curvature kept (rate
    [1/s], deceleration [m/s²], time [s], distance [m]); the emergency-stop deceleration
    [m/s²] and φ if the base braked at it now [-].
    """
    along = [admissible.limit(d) for d in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                           (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))]
    return ([admissible.phi_min, float(admissible.contains(admissible.current))]
            + [float(v) for v in admissible.current] + along
            + [braking.rate, braking.deceleration, braking.time, braking.distance,
               float(emergency_deceleration), float(emergency_margin)])


def limits_batch(gains: np.ndarray, slack: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """
    Return ``AdmissibleSet.limit`` of N sets at once, (N,) [per unit of ``direction``].

    ``gains`` (N, n, 3) dφ_i/du; ``slack`` (N, n) φ_i(u = 0) - φ_min; ``direction`` (3,)
    or (N, 3).  The same rule as ``AdmissibleSet.interval`` row by row, vectorised.
    """
    rate = np.einsum('kij,kj->ki', gains, np.broadcast_to(direction, (len(gains), 3)))
    rising, falling = rate > _TINY_GAIN, rate < -_TINY_GAIN
    with np.errstate(divide='ignore', invalid='ignore'):
        low = np.where(rising, -slack / np.where(rising, rate, 1.0), 0.0).max(axis=1)
        high = np.where(falling, slack / np.where(falling, -rate, 1.0), np.inf).min(axis=1)
    low = np.maximum(low, 0.0)
    blocked = (~rising & ~falling & (slack < 0.0)).any(axis=1)
    return np.where(blocked | (low > high) | (low > 0.0), 0.0, high)


def summary_batch(limits: AccelerationLimits, q: np.ndarray, dq: np.ndarray,
                  ddq: np.ndarray, twist: np.ndarray, accel: np.ndarray,
                  gravity: Optional[np.ndarray], margins: np.ndarray, phi_min: float,
                  emergency_deceleration: float) -> np.ndarray:
    """
    Return ``summary`` of N states, (N, len(SUMMARY_NAMES)), as the node computes it.

    ``margins`` (N, n): the core's φ_i of the states.  One CRBA per state (a Python loop),
    the braking's ``twist_quadratic`` from two batched RNEA passes (λ = 0, -1; λ = 1 is the
    states' own, less their planar acceleration).
    """
    count = len(q)
    gains = np.stack([limits.gains(q[k])[:, list(PLANAR)] for k in range(count)]) if count \
        else np.zeros((0, len(margins[0]) if len(margins) else 0, 3))
    current = accel[:, list(PLANAR)]
    margins0 = margins - np.einsum('kij,kj->ki', gains, current)
    slack = margins0 - phi_min
    out = np.empty((count, len(SUMMARY_NAMES)))
    out[:, 0] = phi_min
    out[:, 1] = (margins >= phi_min).all(axis=1)
    out[:, 2:5] = current
    for column, direction in enumerate(((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                        (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))):
        out[:, 5 + column] = limits_batch(gains, slack, np.array(direction))
    planar = twist[:, list(PLANAR)]
    still = accel.copy()
    still[:, list(PLANAR)] = 0.0
    evaluate = limits.evaluator.evaluate_batch
    zero = evaluate(q, dq, ddq, 0.0 * twist, still, gravity).margins
    minus = evaluate(q, dq, ddq, -twist, still, gravity).margins
    c1, c2 = 0.5 * (margins0 - minus), 0.5 * (margins0 + minus) - zero
    least = np.minimum(zero, zero + c1 + c2)              # φ_i(λ) at the ends of [0, 1] ...
    with np.errstate(divide='ignore', invalid='ignore'):
        vertex = np.where(c2 > 0.0, -c1 / np.where(c2 > 0.0, 2.0 * c2, 1.0), -1.0)
    inside = (vertex > 0.0) & (vertex < 1.0)               # ... and at a minimum inside
    least = np.where(inside, np.minimum(least, zero + c1 * vertex + c2 * vertex ** 2), least)
    rate = limits_batch(gains, least - phi_min, -planar)
    speed = np.hypot(planar[:, 0], planar[:, 1])
    moving = (speed > 0.0) | (planar[:, 2] != 0.0)
    rate = np.where(moving, rate, np.inf)
    with np.errstate(divide='ignore', invalid='ignore'):
        stop = np.where(moving, np.where(rate > 0.0, 1.0 / rate, np.inf), 0.0)
        out[:, 11] = rate
        out[:, 12] = np.where(moving, np.where(rate > 0.0, rate * speed, 0.0), 0.0)
        out[:, 13] = stop
        out[:, 14] = np.where(moving, np.where(rate > 0.0, 0.5 * speed * stop, np.inf), 0.0)
    out[:, 15] = emergency_deceleration
    braking = np.array([emergency_stop(t, emergency_deceleration) for t in twist]).reshape(-1, 3)
    out[:, 16] = (margins0 + np.einsum('kij,kj->ki', gains, braking)).min(axis=1)
    return out
