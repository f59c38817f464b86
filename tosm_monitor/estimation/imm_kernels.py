"""
The platform filter's arithmetic for all its motion models at once: compiled, or numpy.

The interacting multiple model filter of ``base_motion`` (README R9k) keeps eight models of a
24-state constant-jerk Kalman filter.  Its matrices are small — (8, 24, 24) stacks, a few
thousand multiply-adds per step — so with numpy an IMU sample is ~60 numpy calls of a few µs
each, ~0.4 ms (``bench/platform_filter.py``), most of it the calls' own cost: at a 200 Hz IMU
several times the rest of the replay per joint state.  No maintained library offers an IMM
over stacked models (filterpy runs one filter object per model), so its steps are written
here twice, with the same signatures and the same equations (``backend``):

* 'numba': as loops, compiled by numba.  Compiled on first use and cached on disk
  (``cache=True``); numba's import and the loaded kernels cost a process ~0.8 s and ~100 MB of
  resident memory (compiling ~10-20 s once per machine and version of this file, when the
  first such filter is made: ``backend`` compiles every step for the arrays the filter
  passes, C-ordered float64), so it is used where it pays: by a filter that fuses an IMU
  (``base_motion.PlatformEstimator``), ~3× less per IMU sample.  numba is in
  ``requirements.txt``; ROS 2 Jazzy's rosdep has no key for it on Ubuntu 24.04, so a colcon
  install may lack it: then numpy's runs;
* 'numpy': with numpy over the stacks; odometry alone (10-100 Hz), or every filter with the
  environment variable ``TOSM_MONITOR_IMM=numpy`` (numba is then never imported).

Whichever the backend, the pinned filter (one model, odometry alone, before the first IMU
sample) runs its six twist components as the independent four-state filters they are
(``pinned_predict``, ``pinned_update``).

The steps:

* ``predict``: the IMM's mixing (each model starts from the mixture of the models it may come
  from) and the constant-jerk prediction P ← F P Fᵀ + Q, F = I + t N₁ + t²/2 N₂ per component
  (ν̇ → ν, ν̈ → ν̇, ν̈ → ν; the bias stays);
* ``update``: one measurement z = H x + noise in every model, the Student-t reweighing of its
  noise (``robust_variance``), and the models' probabilities by their likelihoods;
* ``imu_update``: an IMU sample, the gyro's update then the accelerometer's;
* ``imu_step``: ``predict`` then ``imu_update`` in one call (the prior is kept for the
  smoother);
* ``switching``, ``process_noise``: the models' switching probabilities and Q(t) over an
  interval;
* ``gravity``: gravity in the base frame, turned at the platform's rate and pulled toward the
  sample's orientation (the complementary filter of ``base_motion``);
* ``measured_variance``: an IMU sample taken into its measured noise (second differences),
  the variance to weigh it by;
* ``imu_sample``: a raw IMU sample's whole step, ``gravity``, the sample rotated into the base
  frame, ``measured_variance`` of the accelerometer and the gyro, the interval's
  ``switching`` and ``process_noise`` (an IMU's stamps jitter: every interval is new), then
  ``imu_step``: one call per IMU sample (before, in Python around the kernels, these cost
  about a third of an IMU sample: ``bench/platform_filter.py``, 117 → 83 µs, and with
  jittered stamps 153 → 87 µs).

Both are plain IEEE 754 floating point (no fast-math); they differ in the order of their
sums, so they agree to rounding, not to the bit (``test/test_imm_kernels.py`` checks each
against the textbook equations).  The choice follows the settings alone (``choose``): the
node's and the replay's numbers on one machine come from the same backend, and the replay's
summary states which (``settings.estimator.imm_backend``).
"""

import importlib.util
import math
import os
from typing import Callable, Dict, NamedTuple, Optional, Tuple

import numpy as np

__all__ = ['Backend', 'backend', 'choose', 'describe', 'numba_available', 'pinned_predict',
           'pinned_update']

ROWS = 4            # rows of each twist component in the state: ν, ν̇, ν̈, sensor bias


def _predict_loops(xs, ps, mu, switching, t, q):  # pragma: no cover - compiled
    """
    Return the models' (states, covariances, probabilities) predicted by ``t``.

    Parameters
    ----------
    xs, ps, mu
        States (M, n), covariances (M, n, n) and probabilities (M,) of the M models; n a
        multiple of ``ROWS``.
    switching
        P(model j after t | model i before) [i, j], (M, M); unused when M = 1.
    t
        The interval [s], > 0.
    q
        Each model's process noise Q(t) (M, n, n).

    Returns
    -------
    tuple
        New arrays (the inputs are left as they are): with M > 1 each model mixed first,
        x_j = Σ_i w_ij x_i, P_j = Σ_i w_ij (P_i + (x_i - x_j)(x_i - x_j)ᵀ),
        w_ij = μ_i π_ij / c_j, c_j = Σ_i μ_i π_ij the predicted probabilities; then
        x ← F x, P ← F P Fᵀ + Q.

    """
    m, n = xs.shape
    if m > 1:
        c = np.zeros(m)
        for i in range(m):
            for j in range(m):
                c[j] += mu[i] * switching[i, j]
        mixed = np.zeros((m, n))
        start = np.zeros((m, n, n))
        d = np.empty(n)
        for j in range(m):
            for i in range(m):
                w = mu[i] * switching[i, j] / c[j]
                for a in range(n):
                    mixed[j, a] += w * xs[i, a]
            out = start[j]
            for i in range(m):
                w = mu[i] * switching[i, j] / c[j]
                for a in range(n):
                    d[a] = xs[i, a] - mixed[j, a]
                p = ps[i]
                for a in range(n):
                    wd = w * d[a]
                    for b in range(n):
                        out[a, b] += w * p[a, b] + wd * d[b]
        xs, ps, mu = mixed, start, c
    half = 0.5 * t * t
    x_out = xs.copy()
    p_out = np.empty_like(ps)
    rows = np.empty((n, n))                 # F P
    for k in range(m):
        for r in range(0, n, ROWS):
            x_out[k, r] = xs[k, r] + t * xs[k, r + 1] + half * xs[k, r + 2]
            x_out[k, r + 1] = xs[k, r + 1] + t * xs[k, r + 2]
        p = ps[k]
        for r in range(0, n, ROWS):
            for b in range(n):
                rows[r, b] = p[r, b] + t * p[r + 1, b] + half * p[r + 2, b]
                rows[r + 1, b] = p[r + 1, b] + t * p[r + 2, b]
                rows[r + 2, b] = p[r + 2, b]
                rows[r + 3, b] = p[r + 3, b]
        out = p_out[k]
        for a in range(n):
            for r in range(0, n, ROWS):
                out[a, r] = rows[a, r] + t * rows[a, r + 1] + half * rows[a, r + 2]
                out[a, r + 1] = rows[a, r + 1] + t * rows[a, r + 2]
                out[a, r + 2] = rows[a, r + 2]
                out[a, r + 3] = rows[a, r + 3]
            for b in range(n):
                out[a, b] += q[k, a, b]
    return x_out, p_out, mu.copy()


def _robust_variance_loops(e2, a, gaussian, excess, dof, iterations):  # pragma: no cover
    """
    Return the variance to weigh a scalar measurement by whose noise is partly heavy-tailed.

    The noise is the sensor's own, Gaussian of variance ``gaussian``, plus what its mount adds
    (vibration, jolts: ``excess``), which is not Gaussian: Student-t of ``dof`` degrees of
    freedom ν, i.e. Gaussian of variance excess / λ with λ ~ Gamma(ν/2, ν/2).  λ by the
    variational Bayes update of Piché, Särkkä & Hartikainen (2012, "Recursive outlier-robust
    filtering and smoothing for nonlinear systems using the multivariate Student-t
    distribution"), for a scalar measurement: λ = (ν + 1) / (ν + E[n_x²] / excess), n_x the
    mount's part of the residual under the posterior that the variance gaussian + excess / λ
    gives, iterated ``iterations`` times from λ = 1.  A sample that agrees with the
    prediction keeps λ ≈ 1 (the Kalman update with the measured noise); a jolt far off is
    weighed down by as much as it is off, and not followed.  ``excess`` 0 (a sensor within
    ``base_motion.VIBRATION_FACTOR`` of its datasheet's noise) is weighed as Gaussian: a
    good IMU's samples are believed, however far they are from a prediction (a manoeuvre the
    model did not expect).  ``e2`` the squared innovation, ``a`` = h P hᵀ the prediction's
    variance [the measurement's unit²].
    """
    if excess <= 0.0:
        return gaussian + excess
    lam = 1.0
    for _ in range(iterations):
        part = excess / lam
        noise = gaussian + part
        shrink = noise / (a + noise)     # the posterior residual: innovation · noise / s
        residual2 = e2 * shrink * shrink + a * shrink
        share = part / noise             # the heavy-tailed part's share of the residual
        tail2 = residual2 * share * share + gaussian * share
        lam = (dof + 1.0) / (dof + tail2 / excess)
    return gaussian + excess / lam


def _update_loops(xs, ps, mu, h, z, r, gaussian, dof, iterations, weigh):  # pragma: no cover
    """
    Return the models' (states, covariances, probabilities) after measuring ``z``.

    Parameters
    ----------
    xs, ps, mu
        States (M, n), covariances (M, n, n) and probabilities (M,) of the models.
    h
        The measurement matrix H (k, n).
    z
        The measurement (k,).
    r
        The variance of its noise per channel (k,) (independent channels).
    gaussian
        The Gaussian part of ``r`` (k,).
    dof
        > 0: the rest of ``r`` (r - gaussian where r exceeds it) is Student-t with ``dof``
        degrees of freedom (``robust_variance``, channel by channel with the model's own
        prediction); 0: all of ``r`` is Gaussian.
    iterations
        Variational Bayes steps of the Student-t reweighing.
    weigh
        True: the probabilities become μ_m L_m / Σ μ L, L_m = N(e_m; 0, S_m) each model's
        likelihood of the sample; False: they stay.

    Returns
    -------
    tuple
        New arrays: x + K e, (P - K H P) symmetrised, μ; K = P Hᵀ S⁻¹ by the Cholesky
        factor of S = H P Hᵀ + R, e = z - H x.

    """
    m, n = xs.shape
    k = len(z)
    xs = xs.copy()
    ps = ps.copy()
    mu = mu.copy()
    hp = np.empty((k, n))            # H P
    solved = np.empty((k, n))        # S⁻¹ H P
    s = np.empty((k, k))
    low = np.zeros((k, k))           # S = L Lᵀ
    e = np.empty(k)
    y = np.empty(k)
    log_like = np.empty(m)
    for model in range(m):
        x, p = xs[model], ps[model]
        for i in range(k):
            acc = z[i]
            for j in range(n):
                acc -= h[i, j] * x[j]
            e[i] = acc
            for b in range(n):
                hp[i, b] = 0.0
            for j in range(n):
                if h[i, j] != 0.0:               # H is sparse: a few terms per row
                    for b in range(n):
                        hp[i, b] += h[i, j] * p[j, b]
        for i in range(k):
            for i2 in range(k):
                acc = 0.0
                for j in range(n):
                    acc += hp[i, j] * h[i2, j]
                s[i, i2] = acc
        for i in range(k):
            variance = r[i]
            if dof > 0.0 and variance > gaussian[i]:
                variance = _robust_variance_loops(e[i] * e[i], s[i, i], gaussian[i],
                                                  variance - gaussian[i], dof, iterations)
            s[i, i] += variance
        log_det = 0.0
        for i in range(k):
            for j in range(i + 1):
                acc = s[i, j]
                for c in range(j):
                    acc -= low[i, c] * low[j, c]
                if i == j:
                    low[i, i] = math.sqrt(acc)
                    log_det += 2.0 * math.log(low[i, i])
                else:
                    low[i, j] = acc / low[j, j]
        # S⁻¹ [H P | e]: forward, then back substitution, all columns at once
        for i in range(k):
            for b in range(n):
                acc = hp[i, b]
                for c in range(i):
                    acc -= low[i, c] * solved[c, b]
                solved[i, b] = acc / low[i, i]
            acc = e[i]
            for c in range(i):
                acc -= low[i, c] * y[c]
            y[i] = acc / low[i, i]
        for i in range(k - 1, -1, -1):
            for b in range(n):
                acc = solved[i, b]
                for c in range(i + 1, k):
                    acc -= low[c, i] * solved[c, b]
                solved[i, b] = acc / low[i, i]
            acc = y[i]
            for c in range(i + 1, k):
                acc -= low[c, i] * y[c]
            y[i] = acc / low[i, i]
        quadratic = 0.0
        for i in range(k):
            quadratic += e[i] * y[i]
        log_like[model] = -0.5 * (quadratic + log_det)
        for b in range(n):                       # x + (H P)ᵀ S⁻¹ e
            acc = 0.0
            for i in range(k):
                acc += hp[i, b] * y[i]
            x[b] += acc
        for i in range(k):                       # P - (H P)ᵀ S⁻¹ H P
            for a in range(n):
                f = hp[i, a]
                for b in range(n):
                    p[a, b] -= f * solved[i, b]
        for a in range(n):
            for b in range(a + 1, n):
                mean = 0.5 * (p[a, b] + p[b, a])
                p[a, b] = mean
                p[b, a] = mean
    if weigh and m > 1:
        # scaled by the likeliest model among the possible ones (μ > 0): scaled by a model of
        # μ = 0 whose likelihood outweighs theirs by more than exp's range, every product
        # would be 0 (0/0); a model of μ = 0 stays 0 (0 · e^(ℓ - best) with ℓ - best capped
        # at 0, not 0 · inf)
        best = -math.inf
        for model in range(m):
            if mu[model] > 0.0 and log_like[model] > best:
                best = log_like[model]
        total = 0.0
        for model in range(m):
            mu[model] *= math.exp(min(log_like[model] - best, 0.0))
            total += mu[model]
        for model in range(m):
            mu[model] /= total
    return xs, ps, mu


def _imu_update_loops(xs, ps, mu, gyro_h, gyro, gyro_r, gyro_gaussian, gyro_dof, accel_h,
                      specific, position, accel_r, accel_gaussian, accel_dof, iterations,
                      weigh):  # pragma: no cover - compiled
    """
    Return the models' (states, covariances, probabilities) after one IMU sample.

    The gyro's update first (``update`` with ``gyro_h``, ``gyro`` and its noise ``gyro_r``,
    ``gyro_gaussian``, ``gyro_dof``; no rows in ``gyro_h``: none), then the accelerometer's:
    z = ``specific`` - ω × (ω × p) - ω × v (``specific`` = R_BI f_I + g_B [m/s²], p =
    ``position`` the IMU in B [m], ω and v the combined estimate's after the gyro), measured
    through ``accel_h`` with ``accel_r``, ``accel_gaussian``, ``accel_dof``
    (``base_motion.PlatformEstimator.imu``).  ``iterations``, ``weigh``: as ``update``'s.
    """
    if gyro_h.shape[0] > 0:
        xs, ps, mu = _update_loops(xs, ps, mu, gyro_h, gyro, gyro_r, gyro_gaussian,
                                   gyro_dof, iterations, weigh)
    v = np.zeros(3)
    w = np.zeros(3)
    for model in range(len(mu)):
        for c in range(3):
            v[c] += mu[model] * xs[model, ROWS * c]
            w[c] += mu[model] * xs[model, ROWS * (3 + c)]
    px, py, pz = position[0], position[1], position[2]
    wp = np.array([w[1] * pz - w[2] * py, w[2] * px - w[0] * pz, w[0] * py - w[1] * px])
    z = np.empty(3)
    z[0] = specific[0] - (w[1] * wp[2] - w[2] * wp[1]) - (w[1] * v[2] - w[2] * v[1])
    z[1] = specific[1] - (w[2] * wp[0] - w[0] * wp[2]) - (w[2] * v[0] - w[0] * v[2])
    z[2] = specific[2] - (w[0] * wp[1] - w[1] * wp[0]) - (w[0] * v[1] - w[1] * v[0])
    return _update_loops(xs, ps, mu, accel_h, z, accel_r, accel_gaussian, accel_dof,
                         iterations, weigh)


def _imu_step_loops(xs, ps, mu, switching, t, q, gyro_h, gyro, gyro_r, gyro_gaussian,
                    gyro_dof, accel_h, specific, position, accel_r, accel_gaussian, accel_dof,
                    iterations, weigh):  # pragma: no cover - compiled
    """
    Return the prior and the posterior of one IMU sample ``t`` [s] after the latest one.

    ``predict`` by ``t`` (``switching``, ``q`` as its), then ``imu_update`` of the prediction:
    (prior states, covariances, probabilities, then the posterior's), in one call.
    """
    pxs, pps, pmu = _predict_loops(xs, ps, mu, switching, t, q)
    uxs, ups, umu = _imu_update_loops(pxs, pps, pmu, gyro_h, gyro, gyro_r, gyro_gaussian,
                                      gyro_dof, accel_h, specific, position, accel_r,
                                      accel_gaussian, accel_dof, iterations, weigh)
    return pxs, pps, pmu, uxs, ups, umu


def _switching_loops(t, rates, m):  # pragma: no cover - compiled
    """
    Return P(model j after ``t`` | model i before) [i, j] (m, m) of m = 2^G models.

    Each of the G mode groups is a two-state Markov chain (cruising, manoeuvring) with the
    rates ``rates`` = (1 / quiet time, 1 / manoeuvre time) [1/s]; model i has group g
    manoeuvring where bit G - 1 - g of i is set; the groups switch independently
    (``base_motion._Modes._switching`` gives the model).
    """
    leave_cruise, leave_manoeuvre = rates[0], rates[1]
    total = leave_cruise + leave_manoeuvre
    settled = -math.expm1(-t * total)
    a = leave_cruise / total * settled            # cruise -> manoeuvre
    b = leave_manoeuvre / total * settled         # manoeuvre -> cruise
    group = np.empty((2, 2))
    group[0, 0], group[0, 1], group[1, 0], group[1, 1] = 1.0 - a, a, b, 1.0 - b
    groups = 0
    while (1 << groups) < m:
        groups += 1
    out = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            prod = 1.0
            for g in range(groups):               # the first group the highest bit
                shift = groups - 1 - g
                factor = group[(i >> shift) & 1, (j >> shift) & 1]
                prod = factor if g == 0 else prod * factor
            out[i, j] = prod
    return out


def _process_noise_loops(t, factor, power):  # pragma: no cover - compiled
    """Return Q(t) = ``factor`` · t^``power`` (M, n, n), the exponents (n, n) 0-5."""
    powers = np.empty(6)
    for k in range(6):
        powers[k] = t ** float(k)
    m, n = factor.shape[0], factor.shape[1]
    q = np.empty((m, n, n))
    for model in range(m):
        for a in range(n):
            for b in range(n):
                q[model, a, b] = factor[model, a, b] * powers[power[a, b]]
    return q


def _gravity_loops(gravity, observed, blend, dt, rotation, gyro, has_gyro, xs,
                   mu):  # pragma: no cover - compiled
    """
    Return gravity in B (3,) after ``dt`` [s]: turned at the platform's rate, blended.

    ``gravity`` g_B before [m/s²], turned by -ω dt (Rodrigues), ω = R_BI ω_I less the gyro
    bias (``has_gyro``; ``gyro`` ω_I [rad/s], ``rotation`` R_BI) or else the estimate's
    angular velocity (both the combined estimate of ``xs``, ``mu``), then pulled toward
    ``observed`` (g_B from the sample's orientation) by ``blend`` (0-1; README R9k).
    """
    m = len(mu)
    rate = np.empty(3)
    for c in range(3):
        bias = 0.0
        omega = 0.0
        for model in range(m):
            bias += mu[model] * xs[model, ROWS * (3 + c) + 3]
            omega += mu[model] * xs[model, ROWS * (3 + c)]
        if has_gyro:
            rate[c] = (rotation[c, 0] * gyro[0] + rotation[c, 1] * gyro[1]
                       + rotation[c, 2] * gyro[2]) - bias
        else:
            rate[c] = omega
    v0, v1, v2 = gravity[0], gravity[1], gravity[2]
    a0, a1, a2 = -rate[0] * dt, -rate[1] * dt, -rate[2] * dt
    theta = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if theta < 1e-12:                      # v + angle × v
        cos, sin, along = 1.0, 1.0, 0.0
    else:
        a0, a1, a2 = a0 / theta, a1 / theta, a2 / theta
        cos, sin = math.cos(theta), math.sin(theta)
        along = (a0 * v0 + a1 * v1 + a2 * v2) * (1.0 - cos)
    turned = np.empty(3)
    turned[0] = v0 * cos + (a1 * v2 - a2 * v1) * sin + a0 * along
    turned[1] = v1 * cos + (a2 * v0 - a0 * v2) * sin + a1 * along
    turned[2] = v2 * cos + (a0 * v1 - a1 * v0) * sin + a2 * along
    out = np.empty(3)
    for c in range(3):
        out[c] = turned[c] + blend * (observed[c] - turned[c])
    return out


def _measured_variance_loops(sample, last, counts, level, sheet, groups,
                             window):  # pragma: no cover - compiled
    """
    Take an IMU sample into its measured noise; return the variance per channel to use.

    The second differences of ``base_motion._ImuNoise`` (its docstring): ``sample``
    (k,) in B; ``last`` (2, k) the two samples before, ``counts`` [samples held in
    ``last`` (0-2), second differences so far] and ``level`` (per group: their mean / 6),
    all updated in place; ``sheet`` (3, k) per channel the datasheet's variance, the floor
    and the Gaussian part; ``groups`` (k,) each channel's group (ascending); ``window`` the
    average's length (0: the datasheet's variance, nothing measured).
    """
    k = len(sample)
    out = np.empty(k)
    if window == 0:
        for c in range(k):
            out[c] = sheet[0, c]
        return out
    if counts[0] == 2:
        counts[1] += 1                    # the mean of the first ``window``, then exponential
        count = counts[1]
        n = min(count, window)
        i = 0
        while i < k:
            group = groups[i]
            j = i
            acc = 0.0
            while j < k and groups[j] == group:
                d = sample[j] - 2.0 * last[1, j] + last[0, j]
                acc += d * d
                j += 1
            shown = acc / (6.0 * (j - i))
            level[group] = shown if count == 1 else level[group] + (shown - level[group]) / n
            i = j
        for c in range(k):
            last[0, c] = last[1, c]
            last[1, c] = sample[c]
    else:
        for c in range(k):
            last[counts[0], c] = sample[c]
        counts[0] += 1
    for c in range(k):
        if counts[1] == 0:
            out[c] = sheet[0, c]
        else:        # the floor where the level is below it (a NaN level stays NaN)
            out[c] = sheet[1, c] if sheet[1, c] > level[groups[c]] else level[groups[c]]
    return out


def _imu_sample_loops(xs, ps, mu, t, rates, q_factor, q_power, gravity, observed, blend,
                      gravity_dt, rotation, position, gyro, has_gyro, force, gyro_h, accel_h,
                      last, counts, level, sheet, groups, window, known, dof,
                      iterations):  # pragma: no cover - compiled
    """
    Return one raw IMU sample's filter step: ``imu_step`` with its inputs made first.

    The switching probabilities over ``t`` (``switching``, ``rates``) and Q(t)
    (``process_noise``, ``q_factor``, ``q_power``); gravity (``gravity`` g_B before, and when
    ``blend`` >= 0 turned over ``gravity_dt`` and blended toward ``observed``: ``gravity``'s
    arguments), the sample's specific force
    R_BI f_I + g_B and rate R_BI ω_I in B (``force`` f_I, ``gyro`` ω_I, ``has_gyro``), their
    measured noise (``measured_variance`` of the accelerometer, index 0 of ``last``,
    ``counts``, ``level``, ``sheet``, ``groups``, and of the gyro, index 1; Student-t of
    ``dof`` once ``known`` second differences are in (``known`` 0: never)), then ``imu_step``
    by ``t`` with ``gyro_h`` (no rows without a gyro) and ``accel_h`` at ``position``.

    Returns
    -------
    tuple
        ``imu_step``'s six arrays, then g_B (3,).

    """
    g = _gravity_loops(gravity, observed, blend, gravity_dt, rotation, gyro, has_gyro, xs,
                       mu) if blend >= 0.0 else gravity.copy()
    specific = np.empty(3)
    rate = np.empty(3)
    for c in range(3):
        specific[c] = (rotation[c, 0] * force[0] + rotation[c, 1] * force[1]
                       + rotation[c, 2] * force[2])
        rate[c] = (rotation[c, 0] * gyro[0] + rotation[c, 1] * gyro[1]
                   + rotation[c, 2] * gyro[2])
    accel_r = _measured_variance_loops(specific, last[0], counts[0], level[0], sheet[0],
                                       groups[0], window)
    accel_dof = dof if known > 0 and counts[0, 1] >= known else 0.0
    for c in range(3):
        specific[c] += g[c]
    if has_gyro:
        gyro_r = _measured_variance_loops(rate, last[1], counts[1], level[1], sheet[1],
                                          groups[1], window)
        gyro_dof = dof if known > 0 and counts[1, 1] >= known else 0.0
    else:
        gyro_r = np.empty(0)
        gyro_dof = 0.0
    pxs, pps, pmu, uxs, ups, umu = _imu_step_loops(
        xs, ps, mu, _switching_loops(t, rates, len(mu)), t,
        _process_noise_loops(t, q_factor, q_power), gyro_h, rate, gyro_r, sheet[1, 2], gyro_dof,
        accel_h, specific, position, accel_r, sheet[0, 2], accel_dof, iterations, True)
    return pxs, pps, pmu, uxs, ups, umu, g


def _robust_variance_numpy(e2, a, gaussian, excess, dof, iterations):
    """Return ``_robust_variance_loops`` of arrays (or numbers), element by element."""
    e2, a, gaussian, excess = np.broadcast_arrays(*map(np.asarray, (e2, a, gaussian, excess)))
    lam = np.ones_like(e2, dtype=float)
    tail = excess > 0.0
    scale = np.where(tail, excess, 1.0)
    for _ in range(iterations):
        part = excess / lam
        noise = gaussian + part
        shrink = noise / (a + noise)
        residual2 = e2 * shrink * shrink + a * shrink
        share = np.divide(part, noise, out=np.zeros_like(part), where=noise > 0.0)
        tail2 = residual2 * share * share + gaussian * share
        lam = np.where(tail, (dof + 1.0) / (dof + tail2 / scale), 1.0)
    return gaussian + excess / lam


_STEPS: Dict[int, tuple] = {}        # I, N₁, N₂ of F(t) = I + t N₁ + t²/2 N₂, by state size
_EYES: Dict[int, np.ndarray] = {}    # the identity (k, k) by k
_TRANSITIONS: Dict[tuple, np.ndarray] = {}     # F(t) by (t, n): the intervals repeat


def _transition(t: float, n: int) -> np.ndarray:
    """Return F(t) (n, n): per component ν += t ν̇ + t²/2 ν̈, ν̇ += t ν̈; the bias stays."""
    f = _TRANSITIONS.get((t, n))
    if f is not None:
        return f
    steps = _STEPS.get(n)
    if steps is None:
        rate = np.arange(0, n, ROWS) + 1
        one, two = np.zeros((n, n)), np.zeros((n, n))
        one[rate - 1, rate] = one[rate, rate + 1] = 1.0
        two[rate - 1, rate + 1] = 1.0
        steps = _STEPS[n] = (np.eye(n), one, two)
    eye, one, two = steps
    if len(_TRANSITIONS) >= 64:                # jittered stamps: bounded
        _TRANSITIONS.clear()
    f = _TRANSITIONS[(t, n)] = eye + t * one + (0.5 * t * t) * two
    return f


def _eye(k: int) -> np.ndarray:
    """Return the identity (k, k), cached."""
    eye = _EYES.get(k)
    if eye is None:
        eye = _EYES[k] = np.eye(k)
    return eye


def _predict_numpy(xs, ps, mu, switching, t, q):
    """Return ``_predict_loops``'s result, with numpy over the stacks."""
    if len(mu) > 1:
        c = mu @ switching                         # predicted model probabilities
        w = mu[:, None] * switching / c            # w[i, j]: model i's share in j
        mixed = w.T @ xs
        d = xs[None, :, :] - mixed[:, None, :]     # [j, i]: x_i - x_j
        ps = ((w.T @ ps.reshape(len(ps), -1)).reshape(ps.shape)       # Σ_i w_ij P_i
              + np.swapaxes(d * w.T[:, :, None], 1, 2) @ d)
        xs, mu = mixed, c
    f = _transition(t, xs.shape[1])
    return xs @ f.T, f @ ps @ f.T + q, mu.copy()


def _update_numpy(xs, ps, mu, h, z, r, gaussian, dof, iterations, weigh):
    """Return ``_update_loops``'s result, with numpy over the stacks."""
    hp = h @ ps                                    # (M, k, n) = (P Hᵀ)ᵀ
    hph = hp @ h.T                                 # (M, k, k)
    innovation = z - xs @ h.T                      # (M, k)
    if dof > 0.0 and (r > gaussian).any():         # the noise beyond the Gaussian: Student-t
        own = np.minimum(r, gaussian)
        r = _robust_variance_numpy(innovation * innovation,
                                   np.diagonal(hph, axis1=1, axis2=2), own, r - own, dof,
                                   iterations)
    k = len(z)
    if not hph.reshape(len(hph), -1)[:, :-1].reshape(len(hph), k - 1, k + 1)[:, :, 1:].any():
        # S is diagonal (each channel measures one component, and no measurement has yet
        # coupled them: odometry alone): a scalar update per channel, no solve
        s = np.diagonal(hph, axis1=1, axis2=2) + r           # (M, k)
        broken = None if (s > 0.0).all() else ~(s > 0.0).all(axis=1)
        if broken is not None:
            s = np.where(broken[:, None], 1.0, s)
        weighed = innovation / s                             # S⁻¹ e
        updated = ps - (np.swapaxes(hp, 1, 2) / s[:, None, :]) @ hp
        log_det = np.log(s).sum(axis=1)
    else:
        s = hph + r[..., :, None] * _eye(k)                  # (M, k, k)
        broken = _not_positive_definite(s)
        if broken is not None:
            s = np.where(broken[:, None, None], _eye(k), s)
        # S⁻¹ [H P, e] in one solve: the gain's transpose, and the innovation weighed
        solved = np.linalg.solve(s, np.concatenate([hp, innovation[..., None]], axis=2))
        weighed = solved[..., -1]
        updated = ps - np.swapaxes(solved[..., :-1], 1, 2) @ hp
        log_det = np.linalg.slogdet(s)[1]
    if broken is not None:
        # S not positive definite (P has lost it): NaN in those models, as the loops' Cholesky
        # factor gives (the filter is then not finite and the monitor restarts it), not a
        # finite update of no meaning (nor LinAlgError of a singular S out of the filter).
        # A non-finite S is not caught here (numpy's Cholesky passes NaN and inf through);
        # its update is not finite anyway
        weighed[broken], updated[broken], log_det[broken] = np.nan, np.nan, np.nan
    new_mu = mu.copy()
    if weigh and len(mu) > 1:        # each model's likelihood of the sample
        log_like = -0.5 * ((innovation * weighed).sum(axis=1) + log_det)
        # scaled by the likeliest possible model (μ > 0; ``_update_loops``)
        best = log_like[mu > 0.0].max(initial=-np.inf)
        weighted = mu * np.exp(np.minimum(log_like - best, 0.0))
        new_mu = weighted / weighted.sum()
    return (xs + (weighed[:, None, :] @ hp)[:, 0], 0.5 * (updated + np.swapaxes(updated, 1, 2)),
            new_mu)


def pinned_predict(xb: np.ndarray, pb: np.ndarray, t: float, qb: np.ndarray
                   ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return ``predict``'s state and covariance for the pinned model, component by component.

    ``xb`` (6, 4) and ``pb`` (6, 4, 4): each twist component's rows (ν, ν̇, ν̈, bias) and its
    block of a block-diagonal covariance, ``qb`` (6, 4, 4) the blocks of Q(t).  The pinned
    filter (one model, odometry alone) keeps P block-diagonal: its start is diagonal, F(t)
    and Q(t) are block-diagonal and odometry's H has one unit row per component, so it is
    six independent four-state filters; their (4, 4) products cost a fraction of the full
    (24, 24) ones, whose sums add zeros (``PlatformEstimator.odometry`` with its readiness
    and snapshot: 64 -> 47 µs a sample, a scratch loop in alternating processes).
    """
    f = _transition(t, ROWS)
    return xb @ f.T, f @ pb @ f.T + qb


def pinned_update(xb: np.ndarray, pb: np.ndarray, row: int, z: np.ndarray, r: np.ndarray
                  ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """
    Return ``update``'s state and covariance for the pinned model, or None.

    ``xb`` (6, 4), ``pb`` (6, 4, 4) as ``pinned_predict``'s; the measurement z (6,) =
    x[:, ``row``] + Gaussian noise of variance ``r`` (6,), one row of every component
    (odometry's velocities): the channels are independent, each a scalar update of its block,
    x += K e and P -= P Hᵀ H P / s with K = P Hᵀ / s.  The numbers are those of numpy's
    ``update`` on the full matrices up to rounding (its sums over H's zeros and the other
    blocks add exact zeros; the products are grouped differently).  None when an S is not
    positive or P not finite (then ``update`` on the full matrices, which answers a broken S,
    and spreads a non-finite P into the state, which restarts the filter).
    """
    column = pb[:, :, row]                             # (6, 4): P Hᵀ per block
    s = column[:, row] + r
    if not (s.min() > 0.0 and math.isfinite(pb.sum())):
        return None
    xb = xb + (column / s[:, None]) * (z - xb[:, row])[:, None]
    pb = pb - (column[:, :, None] * column[:, None, :]) / s[:, None, None]
    return xb, 0.5 * (pb + np.swapaxes(pb, 1, 2))


def _not_positive_definite(s: np.ndarray) -> Optional[np.ndarray]:
    """Return which matrices of ``s`` (M, k, k) have no Cholesky factor (None: all have)."""
    try:
        np.linalg.cholesky(s)
        return None
    except np.linalg.LinAlgError:
        pass
    broken = np.zeros(len(s), dtype=bool)
    for model, one in enumerate(s):
        try:
            np.linalg.cholesky(one)
        except np.linalg.LinAlgError:
            broken[model] = True
    return broken


def _imu_update_numpy(xs, ps, mu, gyro_h, gyro, gyro_r, gyro_gaussian, gyro_dof, accel_h,
                      specific, position, accel_r, accel_gaussian, accel_dof, iterations,
                      weigh):
    """Return ``_imu_update_loops``'s result, with numpy over the stacks."""
    if len(gyro_h):
        xs, ps, mu = _update_numpy(xs, ps, mu, gyro_h, gyro, gyro_r, gyro_gaussian, gyro_dof,
                                   iterations, weigh)
    nu = (mu @ xs)[::ROWS].tolist()
    v, w = np.array(nu[:3]), np.array(nu[3:6])
    z = specific - _cross(w, _cross(w, position)) - _cross(w, v)
    return _update_numpy(xs, ps, mu, accel_h, z, accel_r, accel_gaussian, accel_dof,
                         iterations, weigh)


def _imu_step_numpy(xs, ps, mu, switching, t, q, gyro_h, gyro, gyro_r, gyro_gaussian, gyro_dof,
                    accel_h, specific, position, accel_r, accel_gaussian, accel_dof, iterations,
                    weigh):
    """Return ``_imu_step_loops``'s result, with numpy over the stacks."""
    prior = _predict_numpy(xs, ps, mu, switching, t, q)
    return prior + _imu_update_numpy(*prior, gyro_h, gyro, gyro_r, gyro_gaussian, gyro_dof,
                                     accel_h, specific, position, accel_r, accel_gaussian,
                                     accel_dof, iterations, weigh)


def _switching_numpy(t, rates, m):
    """Return ``_switching_loops``'s result, with numpy (the Kronecker product of the groups)."""
    leave_cruise, leave_manoeuvre = rates[0], rates[1]
    total = leave_cruise + leave_manoeuvre
    settled = -math.expm1(-t * total)
    a = leave_cruise / total * settled            # cruise -> manoeuvre
    b = leave_manoeuvre / total * settled         # manoeuvre -> cruise
    group = np.array([[1.0 - a, a], [b, 1.0 - b]])
    switching = group
    while len(switching) < m:
        n = 2 * len(switching)
        switching = (switching[:, None, :, None] * group[None, :, None, :]).reshape(n, n)
    return switching


_POWERS = np.arange(6, dtype=float)     # the exponents of t in Q(t)


def _process_noise_numpy(t, factor, power):
    """Return ``_process_noise_loops``'s result, with numpy."""
    return factor * (t ** _POWERS)[power]


def _gravity_numpy(gravity, observed, blend, dt, rotation, gyro, has_gyro, xs, mu):
    """Return ``_gravity_loops``'s result, with numpy (and the rotation in floats)."""
    x = (mu @ xs).reshape(-1, ROWS).T
    rate = rotation @ gyro - x[3, 3:] if has_gyro else x[0, 3:]
    turned = _rotate(gravity, -rate * dt)
    return turned + blend * (observed - turned)


def _rotate(vector: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate ``vector`` by the rotation vector ``angle`` [rad] (Rodrigues; in floats: fast)."""
    v0, v1, v2 = vector.tolist()
    a0, a1, a2 = angle.tolist()
    theta = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if theta < 1e-12:                      # v + angle × v
        cos, sin, along = 1.0, 1.0, 0.0
    elif not theta < math.inf:             # an overflowed rate: NaN, as the loops' (not raised)
        return np.full(3, math.nan)
    else:
        a0, a1, a2 = a0 / theta, a1 / theta, a2 / theta
        cos, sin = math.cos(theta), math.sin(theta)
        along = (a0 * v0 + a1 * v1 + a2 * v2) * (1.0 - cos)
    return np.array([v0 * cos + (a1 * v2 - a2 * v1) * sin + a0 * along,
                     v1 * cos + (a2 * v0 - a0 * v2) * sin + a1 * along,
                     v2 * cos + (a0 * v1 - a1 * v0) * sin + a2 * along])


def _measured_variance_numpy(sample, last, counts, level, sheet, groups, window):
    """Return ``_measured_variance_loops``'s result (the same updates in place), in floats."""
    if not window:
        return sheet[0]
    held = int(counts[0])
    channel_groups = groups.tolist()
    if held == 2:
        before, latest = last.tolist()
        size = channel_groups[-1] + 1
        sums, widths = [0.0] * size, [0] * size
        for u, b, a, group in zip(sample.tolist(), latest, before, channel_groups):
            d = u - 2.0 * b + a
            sums[group] += d * d           # (inf beyond the range, as the loops', not raised)
            widths[group] += 1
        shown = [total / (6.0 * width) for total, width in zip(sums, widths)]
        count = int(counts[1]) + 1        # the mean of the first ``window``, then exponential
        counts[1] = count
        n = min(count, window)
        level[:size] = shown if count == 1 else [
            old + (new - old) / n for old, new in zip(level.tolist(), shown)]
        last[0] = last[1]
        last[1] = sample
    else:
        last[held] = sample
        counts[0] = held + 1
    if counts[1] == 0:
        return sheet[0]
    levels = level.tolist()
    # the floor where the level is below it (a NaN level stays NaN, as numpy's maximum)
    return np.array([floor if floor > levels[g] else levels[g]
                     for floor, g in zip(sheet[1].tolist(), channel_groups)])


def _imu_sample_numpy(xs, ps, mu, t, rates, q_factor, q_power, gravity, observed, blend,
                      gravity_dt, rotation, position, gyro, has_gyro, force, gyro_h, accel_h,
                      last, counts, level, sheet, groups, window, known, dof, iterations):
    """Return ``_imu_sample_loops``'s result, with numpy."""
    g = (_gravity_numpy(gravity, observed, blend, gravity_dt, rotation, gyro, has_gyro, xs, mu)
         if blend >= 0.0 else gravity.copy())
    specific = rotation @ force
    accel_r = _measured_variance_numpy(specific, last[0], counts[0], level[0], sheet[0],
                                       groups[0], window)
    accel_dof = dof if known > 0 and counts[0, 1] >= known else 0.0
    if has_gyro:
        rate = rotation @ gyro
        gyro_r = _measured_variance_numpy(rate, last[1], counts[1], level[1], sheet[1],
                                          groups[1], window)
        gyro_dof = dof if known > 0 and counts[1, 1] >= known else 0.0
    else:
        rate, gyro_r, gyro_dof = _NONE, _NONE, 0.0
    return _imu_step_numpy(xs, ps, mu, _switching_numpy(t, rates, len(mu)), t,
                           _process_noise_numpy(t, q_factor, q_power), gyro_h, rate, gyro_r,
                           sheet[1, 2], gyro_dof, accel_h, specific + g, position, accel_r,
                           sheet[0, 2], accel_dof, iterations, True) + (g,)


_NONE = np.zeros(0)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return a × b of two 3-vectors (np.cross costs ~10-30 µs a call on 3-vectors)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


class Backend(NamedTuple):
    """One implementation of the steps (module docstring)."""

    predict: Callable
    update: Callable
    imu_update: Callable
    robust_variance: Callable
    imu_step: Callable          # predict, then imu_update
    switching: Callable         # the models' switching probabilities over an interval
    process_noise: Callable     # the models' Q(t)
    gravity: Callable           # gravity in B turned and blended (complementary filter)
    measured_variance: Callable  # an IMU sample's measured noise
    imu_sample: Callable        # gravity, measured noise, imu_step: one call per IMU sample


# The loops, in the order numba compiles them (each calls those before it by its global name,
# which ``_compile`` rebinds to its compiled dispatcher first).
_LOOPS = ('_robust_variance_loops', '_update_loops', '_imu_update_loops', '_predict_loops',
          '_imu_step_loops', '_switching_loops', '_process_noise_loops', '_gravity_loops',
          '_measured_variance_loops', '_imu_sample_loops')
_BACKENDS: Dict[str, Backend] = {
    'numpy': Backend(_predict_numpy, _update_numpy, _imu_update_numpy, _robust_variance_numpy,
                     _imu_step_numpy, _switching_numpy, _process_noise_numpy, _gravity_numpy,
                     _measured_variance_numpy, _imu_sample_numpy)}


def numba_available() -> bool:
    """Return True if numba can be used (installed, and not ``TOSM_MONITOR_IMM=numpy``)."""
    if os.environ.get('TOSM_MONITOR_IMM', '') == 'numpy':
        return False
    return importlib.util.find_spec('numba') is not None


def choose(with_imu: bool) -> str:
    """Return the backend a platform filter uses: 'numba' to fuse an IMU (if available)."""
    return 'numba' if with_imu and numba_available() else 'numpy'


def backend(name: str) -> Backend:
    """
    Return the backend ``name`` ('numba' or 'numpy'), ready to run.

    'numba': numba imported, the loops compiled (or loaded from the disk cache) and run once
    on a tiny problem, the first time in a process; ImportError without numba.
    """
    found = _BACKENDS.get(name)
    if found is None:
        if name != 'numba':
            raise ValueError(f'unknown IMM backend {name!r}: numba or numpy')
        found = _BACKENDS[name] = _compile()
    return found


def describe(name: str) -> str:
    """Return the backend ``name`` with its library's version (for reports)."""
    if name == 'numba':
        import numba
        return f'numba {numba.__version__} (compiled)'
    return f'numpy {np.__version__}'


def _compile() -> Backend:
    """Return the loops compiled by numba (``cache=True``), each run once."""
    import numba
    module = globals()
    for name in _LOOPS:                # once per process (``backend`` keeps the result)
        # error_model='numpy': a division by zero gives inf / NaN as numpy's does (numba's
        # default raises ZeroDivisionError): model probabilities that all underflow
        # become NaN, the filter is not ``finite`` and the monitor restarts it, as with
        # numpy's backend, instead of an exception out of the node's callback
        module[name] = numba.njit(cache=True, error_model='numpy')(module[name])
    compiled = Backend(_predict_loops, _update_loops, _imu_update_loops, _robust_variance_loops,
                       _imu_step_loops, _switching_loops, _process_noise_loops, _gravity_loops,
                       _measured_variance_loops, _imu_sample_loops)
    _warm_up(compiled)
    return compiled


def _warm_up(kernels: Backend) -> None:
    """Run each step on a tiny problem (numba compiles, or loads its disk cache)."""
    n = 6 * ROWS
    xs, ps, mu = np.zeros((2, n)), np.stack([np.eye(n)] * 2), np.full(2, 0.5)
    xs, ps, mu = kernels.predict(xs, ps, mu, np.full((2, 2), 0.5), 0.01, ps)
    h, ones = np.eye(n)[:3], np.ones(3)
    kernels.update(xs, ps, mu, h, ones, ones, ones, 4.0, 3, True)
    kernels.imu_update(xs, ps, mu, h, ones, ones, ones, 4.0, h, ones, ones, ones, ones, 4.0, 3,
                       True)
    kernels.imu_step(xs, ps, mu, np.full((2, 2), 0.5), 0.01, ps, h, ones, ones, ones, 4.0, h,
                     ones, ones, ones, ones, 4.0, 3, True)
    # the IMU's steps with the arrays ``base_motion`` passes (C-ordered float64, int64
    # indices, the noise's state as slices of its stacks): nothing is compiled at a sample
    power = np.zeros((n, n), dtype=np.int64)
    last, counts = np.zeros((2, 2, 3)), np.zeros((2, 2), dtype=np.int64)
    levels, sheet, groups = np.zeros((2, 3)), np.ones((2, 3, 3)), np.zeros((2, 3), dtype=np.int64)
    kernels.switching(0.01, np.ones(2), 2)
    kernels.process_noise(0.01, ps, power)
    kernels.gravity(ones, ones, 0.5, 0.01, np.eye(3), ones, True, xs, mu)
    kernels.measured_variance(ones, last[0], counts[0], levels[0], sheet[0], groups[0], 10)
    kernels.imu_sample(xs, ps, mu, 0.01, np.ones(2), ps, power, ones, ones, 0.5, 0.01,
                       np.eye(3), ones, ones, True, ones, h, h, last, counts, levels, sheet,
                       groups, 10, 8, 4.0, 3)
