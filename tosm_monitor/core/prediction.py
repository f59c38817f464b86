"""
The predicted margin: the state a short horizon ahead, from the estimated jerks (pure numpy).

README R9p.  The Kalman estimator gives, per joint, q, q̇, q̈ and q⃛, and for the platform the
twist, its rate and its jerk (all in the base frame B).  Over a horizon h, at constant jerk,

    q(h) = q + q̇ h + q̈ h²/2 + q⃛ h³/6,   q̇(h) = q̇ + q̈ h + q⃛ h²/2,   q̈(h) = q̈ + q⃛ h,
    V(h) = V + V̇ h + V̈ h²/2,            V̇(h) = V̇ + V̈ h             (V = [v; ω] in B),

gravity in B unchanged; the core evaluated there gives the predicted margin φ(h) and its axes.
The time to critical extrapolates φ linearly through φ(0) and φ(h):
t_c = (φ - φ_crit) / ((φ - φ(h)) / h) when φ(h) < φ - ``FALLING``, 0 when φ ≤ φ_crit already,
and ∞ when φ is not falling (a fall below ``FALLING`` over the horizon is the rounding of the
two evaluations, ~1e-15 at rest: it gave t_c of 1e15 s).  Works on single states (1-D
arrays) and batches (leading dimension N).
"""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np

__all__ = ['FALLING', 'extrapolate', 'time_to_critical']

FALLING = 1e-9      # [-] the least fall of φ over the horizon that is one (not rounding)


def extrapolate(horizon: float, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                dddq: np.ndarray, twist: np.ndarray, accel: np.ndarray, jerk: np.ndarray
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Return (q, q̇, q̈, twist, accel) ``horizon`` [s] ahead, at constant jerk.

    Units as the inputs: joints [rad or m, /s, /s², /s³], twist [m/s, rad/s], its rate and
    jerk [/s, /s²].
    """
    h = float(horizon)
    return (q + h * (dq + h * (ddq / 2.0 + h * dddq / 6.0)),
            dq + h * (ddq + h * dddq / 2.0),
            ddq + h * dddq,
            twist + h * (accel + h * jerk / 2.0),
            accel + h * jerk)


def time_to_critical(margin, predicted, horizon: float, critical: float):
    """
    Return the time until φ reaches ``critical`` [s] (see the module docstring).

    ``margin`` and ``predicted`` are φ now and ``horizon`` [s] ahead (scalars or arrays).
    """
    if np.ndim(margin) == 0 and np.ndim(predicted) == 0:
        # One state (the node, every cycle): plain floats, the same IEEE operations as the
        # array form below, without its ~20 µs of array set-up and errstate.
        m, p = float(margin), float(predicted)
        if m <= critical:
            return 0.0
        fall = m - p
        return (m - critical) / (fall / float(horizon)) if fall > FALLING else math.inf
    margin = np.asarray(margin, dtype=float)
    predicted = np.asarray(predicted, dtype=float)
    fall = margin - predicted                             # > FALLING: φ falling
    with np.errstate(divide='ignore', invalid='ignore'):
        ahead = np.where(fall > FALLING, (margin - critical) / (fall / float(horizon)), np.inf)
    out = np.where(margin <= critical, 0.0, ahead)
    return float(out) if out.ndim == 0 else out
