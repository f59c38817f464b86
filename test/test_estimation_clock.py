"""
The Kalman estimator's sampling clock: which times the samples are taken at.

Two samplers give the same stamps (a regular grid plus ±0.1 ms of jitter, lag-1
autocorrelation of the intervals −½): a regular sampler whose stamps jitter (a stamp taken
when the message is built), and a sampler that itself jitters but stamps each reading when
it takes it (a control loop stamping its read, as ros2_control does).  On the first the
regular clock must be used, on the second the stamps: the wrong choice puts q̇ δt into the
positions, which reads as acceleration noise (here ~12× the right choice's error) and as
"velocities not used" (the measured velocities disagree with the shifted positions).
Signals: 12 joints swinging at 0.5–1.6 Hz, 19-bit encoders, velocity noise 0.01 rad/s,
sampling at 500 Hz; errors against the exact acceleration after 1 s.
"""

import math
from typing import Optional

import numpy as np
import pytest
from tosm_monitor.estimation import JointNoise, KalmanJointEstimator, SampleClock

STEP = 2.0 * math.pi / 2 ** 19          # 19-bit encoder [rad]
PERIOD = 0.002                          # [s]
JITTER = 1e-4                           # σ of the stamps' (or the sampler's) jitter [s]
JOINTS = 12
OMEGA = 2.0 * math.pi * (0.5 + 0.1 * np.arange(JOINTS))
PHASE = np.arange(JOINTS, dtype=float)


def _stream(sampler_jitters: bool, seed: int, samples: int = 4000, moving: bool = True,
            period: float = PERIOD, jitters: Optional[dict] = None, amplitude: float = 0.3,
            rest=0.5):
    """
    Return [(stamp ns, positions, velocities, exact accelerations)] of one stream.

    ``jitters``: the jitter [s] of the samples it names (by index), instead of a draw;
    ``rest``: the positions about which the joints swing [rad].
    """
    rng = np.random.default_rng(seed)
    amplitude = amplitude if moving else 0.0
    out = []
    for k in range(samples):
        jitter = JITTER * rng.normal()
        if jitters and k in jitters:
            jitter = jitters[k]
        grid = 100.0 + k * period
        t = grid + jitter if sampler_jitters else grid        # when the reading is taken
        stamp = grid + jitter
        q = rest + amplitude * np.sin(OMEGA * t + PHASE)
        dq = amplitude * OMEGA * np.cos(OMEGA * t + PHASE)
        ddq = -amplitude * OMEGA ** 2 * np.sin(OMEGA * t + PHASE)
        out.append((round(stamp * 1e9), np.round(q / STEP) * STEP,
                    dq + 0.01 * rng.normal(size=JOINTS), ddq))
    return out


def _run(stream, measured: bool, clock: str = 'estimated', timing_test: bool = True):
    estimator = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS, clock=clock)
    if not timing_test:
        estimator._timing = None             # the interval rule alone (the earlier clock)
    errors = []
    for k, (ns, q, dq, ddq) in enumerate(stream):
        out = estimator.update(ns, q, dq if measured else None)
        if out is not None and k * PERIOD >= 1.0:
            errors.append(float(np.abs(out[1] - ddq).max()))
    return estimator, np.array(errors)


@pytest.mark.parametrize('measured', [True, False])
@pytest.mark.parametrize('seed', [0, 1])
def test_the_times_that_fit_the_positions_are_used(seed, measured):
    right = {}
    for sampler_jitters in (False, True):
        stream = _stream(sampler_jitters, seed)
        estimator, errors = _run(stream, measured)
        truth = 'stamps' if sampler_jitters else 'estimated'
        _, best = _run(stream, measured, clock=truth)       # told the right timing
        if sampler_jitters:       # the regular clock the intervals suggest
            _, worst = _run(stream, measured, timing_test=False)
        else:
            _, worst = _run(stream, measured, clock='stamps')
        clock = estimator.clock
        assert clock.regular                                 # the intervals alone: a clock
        assert estimator._timing.prefer_stamps == sampler_jitters
        # as good as being told (within 5%), far better than the wrong timing
        assert np.median(errors) <= 1.05 * np.median(best)
        assert np.median(worst) > 5.0 * np.median(errors)
        assert errors.max() <= 1.05 * best.max() + 1e-9
        if measured:
            assert estimator.velocity_rejections <= 5        # learning the clock: not counted
        right[sampler_jitters] = float(np.median(errors))
    # the two samplers are estimated equally well
    assert right[True] == pytest.approx(right[False], rel=0.1)


@pytest.mark.parametrize('period', [PERIOD, 0.001])
@pytest.mark.parametrize('sampler_jitters', [False, True])
def test_a_stream_started_in_motion_gives_no_estimate_before_its_times_are_known(
        sampler_jitters, period):
    """
    A stream's first estimates, in motion, are as good as its later ones (both samplers).

    While a fresh clock learns (``CLOCK_WINDOW`` intervals) the stamps' jitter is visible and
    it is not yet known which times are the samples': a young clock's (``SampleClock.young``:
    least squares over its first stamps), or the stamps.  Read on the wrong ones, q̇ δt was
    acceleration: 4-20 rad/s² (against ~0.5 later) over the first 0.4 s, and with σ = 0.1 ms
    at 1 kHz the first intervals' jitter made a clock of 0.6 ms that counted some intervals
    twice.  Now a run's first estimate waits until the timing test has weighed its residuals
    on a clock no longer young (``_times_known``; the run starts afresh until then): within
    0.15 s, and with a clock's stamps not before the clock is young no more.
    """
    worst = []
    for seed in range(4):
        stream = _stream(sampler_jitters, 20 + seed, samples=round(2.0 / period), period=period)
        estimator = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS,
                                         noise_window=32)
        early, late, first = [], [], None
        for k, (ns, q, dq, ddq) in enumerate(stream):
            out = estimator.update(ns, q, dq if seed % 2 else None)
            if out is not None:
                first = k if first is None else first
                (early if k * period < 1.0 else late).append(float(np.abs(out[1] - ddq).max()))
        assert estimator._timing.prefer_stamps == sampler_jitters
        assert first * period < 0.15
        if not sampler_jitters:
            assert first >= 48                       # the clock young no more (CLOCK_SETTLED)
        worst.append((max(early), max(late)))
    for early, late in worst:
        assert early < 2.0 * late, worst


def test_a_short_first_interval_does_not_halve_the_clock():
    """
    A fresh clock counts its first ``YOUNG_INTERVALS`` intervals as one period each.

    σ = 0.1 ms at 1 kHz, the first interval 0.65 ms: a clock whose period came from it took
    some of the next intervals (1 ms ± 0.14) for two, and kept a period of ~0.6 ms.
    """
    stream = _stream(False, 3, samples=1500, period=0.001,
                     jitters={0: 2e-4, 1: -1.5e-4})
    estimator, errors = _run(stream, True)
    assert estimator.clock.period == pytest.approx(0.001, rel=1e-3)
    assert estimator.clock.resyncs == 0 and not estimator._timing.prefer_stamps
    assert errors.max() < 1.0


def test_a_stamp_far_off_the_clock_that_the_positions_place_on_it_is_an_outlier():
    """
    One stamp a third of a period off a settled clock, in motion: the jitter's outlier.

    The positions fit the clock's time (the quadratic through the three samples before),
    not the stamp's: no resync (a resync took the period from the interval before it and
    made the clock young again: times noisy by a good part of the jitter for ~50 samples).
    Two off in a row resync.
    """
    outliers = dict.fromkeys(range(600, 2000, 250), 0.7e-3)     # 0.35 periods late
    clean, expected = _run(_stream(False, 5), True)
    estimator, errors = _run(_stream(False, 5, jitters=outliers), True)
    assert estimator.clock.resyncs == 0 and clean.clock.resyncs == 0
    assert errors.max() < 1.2 * expected.max()
    twice = dict.fromkeys(range(600, 602), 0.7e-3)              # two in a row
    assert _run(_stream(False, 5, jitters=twice), True)[0].clock.resyncs == 1


def _shifted_stream(seed: int, shift: float, at: int = 1500, samples: int = 2500,
                    jitter: float = JITTER):
    """Return ``_stream``'s regular sampler, every sample from ``at`` on ``shift`` [s] later."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(samples):
        t = 100.0 + k * PERIOD + (shift if k >= at else 0.0)
        q = np.round((0.5 + 0.3 * np.sin(OMEGA * t + PHASE)) / STEP) * STEP
        ddq = -0.3 * OMEGA ** 2 * np.sin(OMEGA * t + PHASE)
        out.append((round((t + jitter * rng.normal()) * 1e9), q, None, ddq))
    return out


@pytest.mark.parametrize('jitter', [JITTER, 1e-5])
@pytest.mark.parametrize('shift', [0.4, -0.4, 2.5])
def test_a_shifted_phase_resyncs_the_clock_at_once_and_keeps_its_period(shift, jitter):
    """
    A pause of k + ½ periods or a shifted phase: one resync, the period kept.

    The first stamp off the clock is taken as it is (its positions fit it, not the clock's
    time) and resyncs the phase.  The resync takes the period from the interval before it,
    0.4 periods longer or shorter here, and the next stamp fits the old period better: it
    comes back.  Before: the first shifted stamp taken for an outlier and given the clock's
    time, half a period off (q̈ off by 45–58 rad/s²; with 10 µs of jitter the timing test
    then decided for good for the stamps), or the period relearnt from the interval (19–35).
    """
    estimator, errors = _run(_shifted_stream(3, shift * PERIOD, jitter=jitter), False)
    _, clean = _run(_shifted_stream(3, 0.0, jitter=jitter), False)
    assert estimator.clock.resyncs == 1
    assert estimator.clock.period == pytest.approx(PERIOD, rel=1e-3)
    assert not estimator._timing.prefer_stamps
    assert errors.max() < 15.0 * clean.max()                  # ~0.4 without, ~3-6 with it
    assert np.median(errors[-500:]) < 1.1 * np.median(clean[-500:])


@pytest.mark.parametrize('ratio', [1.1, 4.0 / 3.0, 1.4])
def test_a_rate_change_is_learnt(ratio):
    """
    The period of a slower sampler is relearnt (the resync takes it from the interval).

    With the first stamp off the clock taken for an outlier when nothing placed it, a rate
    of 1.4 periods alternated stamps off the clock with stamps two periods on, never two off
    in a row: the clock kept its period, every interval 0.4-1.2 ms off.
    """
    rng = np.random.default_rng(0)
    true = np.concatenate([100.0 + PERIOD * np.arange(600),
                           100.0 + PERIOD * 600 + ratio * PERIOD * np.arange(3000)])
    clock = SampleClock(0.02)
    intervals = [clock.update(round((t + 1e-5 * rng.normal()) * 1e9))[1] for t in true]
    assert clock.period == pytest.approx(ratio * PERIOD, rel=1e-3)
    assert np.abs(np.array(intervals[-1000:]) - ratio * PERIOD).max() < 0.1 * PERIOD


def test_dropped_samples_among_a_fresh_clocks_first_do_not_skew_it():
    """
    Samples 3 and 4 of a fresh stream dropped (discovery, a late subscription).

    The young clock counts an interval's periods by the median of its first intervals and
    this one; each counted as one period, the 3-period interval skewed the least-squares
    line (2.5 ms at sample 6), the timing test chose the stamps and the estimates were off
    by 17–37 rad/s², 18–22 after 1 s.
    """
    for seed in (0, 2, 3):
        stream = [sample for k, sample in enumerate(_stream(False, seed, samples=2000))
                  if k not in (3, 4)]
        estimator = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS)
        errors = [float(np.abs(out[1] - ddq).max()) for out, ddq in
                  ((estimator.update(ns, q), ddq) for ns, q, _, ddq in stream)
                  if out is not None]
        assert estimator.clock.period == pytest.approx(PERIOD, rel=1e-3)
        assert not estimator._timing.prefer_stamps and estimator.clock.regular
        assert max(errors) < 1.5, seed


def test_a_clock_gain_must_be_positive():
    with pytest.raises(ValueError, match='clock gain'):
        SampleClock(0.0)          # (its growing memory never reached the gain: a hang)


@pytest.mark.parametrize('amplitude', [0.0, 4e-5])
@pytest.mark.parametrize('seed', range(3))
def test_positions_at_rest_do_not_choose_the_timing(seed, amplitude):
    """
    Residuals of rounding or quantisation alone never tip the timing test to the stamps.

    Joints at rest, or moving a few encoder counts (the stamps' jitter invisible in them):
    the residuals on either timing are the rounding of the extrapolation (~1e-16 rad) or
    the encoder's.  Without the noise they hold (a floor on both sums) one of them won at
    random, and a stream at rest chose the jittering stamps until it moved
    (``bench/accuracy.py``, reference slope: max 3.2% instead of 2.9% of TOM_norm).
    """
    rest = 0.5 + 0.7 * np.sin(PHASE + seed)             # arbitrary, quantised, postures
    for k in range(2):
        stream = _stream(False, 10 * seed + k, samples=1500, amplitude=amplitude, rest=rest)
        estimator, _ = _run(stream, True)
        assert estimator._timing.residuals > 1000 and not estimator._timing.prefer_stamps


def test_without_motion_the_interval_rule_stands():
    estimator, _ = _run(_stream(True, 3, samples=3000, moving=False), measured=True)
    assert estimator.clock.regular
    assert not estimator._timing.prefer_stamps              # nothing to tell them apart
    assert estimator.velocity_rejections == 0


def test_record_and_update_choose_the_same_times():
    stream = _stream(True, 4, samples=2500)
    online = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS)
    deferred = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * JOINTS)
    rows = []
    for ns, q, dq, _ in stream:
        out = online.update(ns, q, dq)
        rows.append(None if out is None else out[1].copy())
        deferred.record(ns, q, dq)
    _, _, ddq, ready = deferred.recorded()
    assert online._timing.prefer_stamps and deferred._timing.prefer_stamps
    for k, row in enumerate(rows):
        assert (row is not None) == bool(ready[k])
        if row is not None:
            np.testing.assert_allclose(ddq[k], row, rtol=1e-9, atol=1e-9)
    assert online.velocity_rejections == deferred.velocity_rejections


def test_a_gap_keeps_the_clock_and_resyncs_its_phase():
    clock = SampleClock(0.02)
    rng = np.random.default_rng(5)
    for k in range(400):
        clock.update(round((100.0 + k * PERIOD + JITTER * rng.normal()) * 1e9))
    assert clock.regular and not clock.learning
    period = clock.period
    clock.restart()                                          # the estimator's gap rule
    start = 100.0 + 1.0                                      # 0.6 s later
    times = [clock.update(round((start + k * PERIOD + JITTER * rng.normal()) * 1e9))[0]
             for k in range(50)]
    assert clock.regular and clock.period == pytest.approx(period, rel=1e-3)
    # on the clock from the new run's first stamp: within the jitter of the true grid
    grid = np.arange(50) * PERIOD
    assert np.abs(np.array(times) - grid).max() < 5 * JITTER
    clock.reset()
    assert clock.period is None and not clock.regular          # forgotten


def test_stamps_clock_is_never_regular():
    estimator, errors = _run(_stream(False, 6, samples=1500), measured=False, clock='stamps')
    assert not estimator.clock.regular and estimator._timing is None
    assert len(errors) > 0


@pytest.mark.parametrize('deferred', [False, True])
def test_the_gain_tables_stay_bounded_and_the_estimates_unchanged(monkeypatch, deferred):
    """
    The gain tables stay bounded: compacting them changes no estimate.

    Every run start adds the gains of its first samples: a filter restarted by gaps for days
    would keep them all.  ``_GainSchedule.compact`` drops the unused ones (here beyond 300
    entries).
    """
    from tosm_monitor.estimation import kalman

    def run(limit: int):
        monkeypatch.setattr(kalman._GainSchedule, 'LIMIT', limit)
        estimator = KalmanJointEstimator([JointNoise(STEP, 0.01, 1e4)] * 2)
        rng = np.random.default_rng(7)
        ns, out, sizes = 10 ** 18, [], []
        for k in range(6000):
            ns += int(2e6 + rng.normal(0, 1e5)) + (int(3e8) if k % 150 == 0 else 0)  # gaps
            q = 0.3 * np.sin(np.array([1.0, 2.0]) * ns * 1e-9)
            dq = None if (k // 700) % 2 else 0.3 * np.cos(np.array([1.0, 2.0]) * ns * 1e-9)
            if deferred:
                estimator.record(ns, q, dq)
                if k % 997 == 0:
                    out.append(np.hstack(estimator.recorded()[1:3]))
            else:
                motion = estimator.update(ns, q, dq)
                out.append(np.zeros(4) if motion is None else np.hstack(motion))
            sizes.append(max(len(s.gains) for ss in estimator._schedules.values() for s in ss))
        if deferred:
            out.append(np.hstack(estimator.recorded()[1:3]))
        return np.vstack(out), max(sizes)

    bounded, size = run(300)
    unbounded, unbounded_size = run(10 ** 9)
    np.testing.assert_array_equal(bounded, unbounded)
    # online: compacted at every run start; deferred: at every recorded() call, after ~7 runs
    assert unbounded_size > 2000 and size < 300 + (7 if deferred else 1) * 100 + 50


def test_the_smoother_gives_its_rows_in_parts_as_in_one_call():
    """
    ``recorded(smooth=True, emit=k)`` holds the newest rows back for the next backward pass.

    Rows given in parts, each call holding back its newest 0.6 s (300 rows), equal one call's
    to 1e-9, across a gap (a new run) and a switch of measured velocities; a recording is
    smoothed or filtered, not both.
    """
    noises = [JointNoise(STEP, 0.01, 1e4)] * 3
    whole, parts = KalmanJointEstimator(noises), KalmanJointEstimator(noises)
    rng = np.random.default_rng(3)
    ns, pending, given = 10 ** 18, 0, []
    for k in range(3000):
        ns += int(2e6 + rng.normal(0, 1e5)) + (int(3e8) if k == 1200 else 0)
        t = ns * 1e-9
        q = 0.3 * np.sin(np.array([1.0, 2.0, 3.0]) * t)
        dq = None if 1500 < k < 2200 else 0.3 * np.cos(np.array([1.0, 2.0, 3.0]) * t)
        for estimator in (whole, parts):
            estimator.record(ns, q, dq)
        pending += 1
        if k % 400 == 399:
            rows = parts.recorded(True, emit=pending - 300)
            given.append(rows + (parts.recorded_jerk,))
            pending = 300
    given.append(parts.recorded(True) + (parts.recorded_jerk,))
    expected = whole.recorded(True) + (whole.recorded_jerk,)
    assert [len(g[0]) for g in given[:3]] == [100, 400, 400]
    for k, name in enumerate(('q', 'dq', 'ddq', 'ready', 'jerk')):
        np.testing.assert_allclose(np.concatenate([g[k] for g in given]), expected[k],
                                   rtol=0, atol=1e-9, err_msg=name)
    with pytest.raises(RuntimeError, match='smoothed or filtered'):
        whole.recorded()


def _irregular_stream(seed: int, samples: int = 7000):
    """
    Return ``_stream``'s samples with what a run must carry through as sample by sample.

    A pause of 12.5 periods (the clock resyncs), the rate halved for a while (the gains
    of another interval), and from sample 3000 on the positions of joints 0-5 noisier by 8
    encoder steps for 600 samples (their class's measured noise rises and falls again: gains
    retuned while residuals are sparse).
    """
    rng = np.random.default_rng(seed)
    out, shift = [], 0
    for k, (ns, q, dq, _) in enumerate(_stream(seed % 2 == 1, seed, samples)):
        if k == 1500:
            shift += round(12.5 * PERIOD * 1e9)
        if 4000 <= k < 4600 and k % 2:
            continue                                  # 250 Hz for a while
        if 3000 <= k < 3600:
            q = q.copy()
            q[:6] += 8 * STEP * rng.normal(size=6)
        out.append((ns + shift, q, dq))
    return out


@pytest.mark.parametrize('seed, measured, clock', [
    (7, True, 'estimated'), (8, False, 'estimated'), (9, True, 'stamps'),
    (10, False, 'estimated')])
def test_a_run_recorded_at_once_is_recorded_sample_by_sample(seed, measured, clock):
    """
    ``record_run`` (the replay's runs) gives ``record``'s rows, sample for sample.

    Two noise classes (gains per class) configured coarser than the encoders (their
    measured noise retunes the gains), the noise measured (window 20) and remeasured within
    runs, the clock learning, regular, resynced, and the timing test
    deciding while runs go on; runs of random length, each taken whole where ``continues``
    allows it.  The clock, the noise, the gain keys, intervals and every estimate agree.
    """
    noises = [JointNoise(32 * STEP, 0.01, 1e4)] * 6 + [JointNoise(16 * STEP, 0.02, 1e4)] * 6

    def estimator():
        return KalmanJointEstimator(noises, clock=clock, noise_window=20)
    single, runs = estimator(), estimator()
    stream = _irregular_stream(seed)
    for ns, q, dq in stream:
        single.record(ns, q, dq if measured else None)
    rng = np.random.default_rng(seed)
    taken, retuned, resynced, k = 0, 0, 0, 0
    while k < len(stream):
        part = stream[k:k + int(rng.integers(1, 400))]
        k += len(part)
        ts = [ns for ns, _, _ in part]
        q = np.array([row for _, row, _ in part])
        dq = np.array([row for _, _, row in part]) if measured else None
        if len(part) > 1 and runs.continues(ts, measured):
            steps, resyncs = list(runs.position_noise.steps), runs.clock.resyncs
            runs.record_run(ts, q, dq)
            taken += 1
            retuned += runs.position_noise.steps != steps
            resynced += runs.clock.resyncs != resyncs
        else:
            for ns, row, velocities in part:
                runs.record(ns, row, velocities if measured else None)
    assert taken > 10 and retuned >= 1 and resynced >= 1, (taken, retuned, resynced)
    runs.record_run([], np.zeros((0, 12)))                     # nothing: nothing changes
    assert runs._rec_keys == single._rec_keys
    np.testing.assert_allclose(runs._rec_interval, single._rec_interval, rtol=1e-12, atol=0)
    assert runs._rec_counted == single._rec_counted
    assert runs._rec_ready == single._rec_ready
    for name in ('regular', 'resyncs', 'stamp_time', 'clock_time', 'period'):
        assert getattr(runs.clock, name) == pytest.approx(getattr(single.clock, name),
                                                          rel=1e-12), name
    if clock == 'estimated':
        assert runs._timing.prefer_stamps == single._timing.prefer_stamps
        assert runs._timing.decided == single._timing.decided
    assert runs.position_noise.steps == single.position_noise.steps
    np.testing.assert_allclose(runs.position_noise.measured, single.position_noise.measured,
                               rtol=1e-12)
    for got, expected in zip(runs.recorded(), single.recorded()):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(runs.recorded_jerk, single.recorded_jerk, rtol=1e-12,
                               atol=1e-9)
    assert runs.velocity_rejections == single.velocity_rejections


@pytest.mark.parametrize('bits, rate, measured', [
    (19, 500.0, False), (19, 500.0, True), (19, 1000.0, False), (12, 1000.0, False)])
def test_a_runs_first_estimate_waits_until_its_acceleration_is_known(bits, rate, measured):
    """
    A run's first estimate comes once q̈'s σ is within 2× its steady value, not before.

    From its first three positions alone σ(q̈) is ~20 rad/s² (19 bits, 500 Hz) to ~100
    (12 bits, 1 kHz): a margin from those read the encoder's steps as accelerations.  The
    first estimate's error, and every later one's, is within a few steady σ.
    """
    step = 2.0 * math.pi / 2 ** bits
    estimator = KalmanJointEstimator([JointNoise(step, 0.01, 1e4)], clock='stamps', warmup=0.0)
    schedule = estimator._schedules[measured][0]
    first, errors = None, []
    for k in range(int(0.3 * rate)):
        t = k / rate
        q = np.array([round(0.5 * math.sin(3.0 * t + 1.0) / step) * step])
        dq = np.array([1.5 * math.cos(3.0 * t + 1.0)])
        out = estimator.update(round(t * 1e9), q, dq if measured else None)
        if out is not None:
            first = k if first is None else first
            errors.append(abs(out[1][0] + 4.5 * math.sin(3.0 * t + 1.0)))
    steady = math.sqrt(schedule._p[2, 2])                  # the gains steady by now
    assert first is not None and first >= 4            # not from the first 3 samples
    assert max(errors) < 6.0 * steady + 0.05, (first, max(errors), steady)


def test_a_switch_of_velocity_mode_keeps_the_learned_clock():
    """
    A new filter of the same joints (velocities gone) takes the stream's learned clock.

    Jittering stamps of a regular sampler: a fresh clock learns for ``CLOCK_WINDOW``
    intervals, and its first estimates wait until its tracker has settled (a filter started
    in mid-motion on the stamps, or on a young clock, read q̇ δt as acceleration); the
    learned clock gives them at once, both as accurate.
    """
    stream = _stream(False, 12, samples=1600)
    noises = [JointNoise(STEP, 0.01, 1e4)] * JOINTS
    before = KalmanJointEstimator(noises)
    for ns, q, dq, _ in stream[:1200]:
        before.update(ns, q, dq)
    assert before.clock.regular and not before.clock.learning
    errors, first = {}, {}
    for adopted in (True, False):
        after = KalmanJointEstimator(noises)
        if adopted:
            after.adopt_clock(before)
            assert after.clock.regular and after.clock.period == before.clock.period
        rows = [(k, float(np.abs(out[1] - ddq).max())) for k, (out, ddq) in enumerate(
            (after.update(ns, q), ddq) for ns, q, _, ddq in stream[1200:1450])
            if out is not None]
        first[adopted], errors[adopted] = rows[0][0], max(error for _, error in rows)
    assert errors[True] < 1.0 and errors[False] < 1.0, errors
    assert first[True] < 20 and first[False] > 40, first       # the clock settled: 50 samples
