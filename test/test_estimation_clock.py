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

import numpy as np
import pytest
from tosm_monitor.estimation import JointNoise, KalmanJointEstimator, SampleClock

STEP = 2.0 * math.pi / 2 ** 19          # 19-bit encoder [rad]
PERIOD = 0.002                          # [s]
JITTER = 1e-4                           # σ of the stamps' (or the sampler's) jitter [s]
JOINTS = 12
OMEGA = 2.0 * math.pi * (0.5 + 0.1 * np.arange(JOINTS))
PHASE = np.arange(JOINTS, dtype=float)


def _stream(sampler_jitters: bool, seed: int, samples: int = 4000, moving: bool = True):
    """Return [(stamp ns, positions, velocities, exact accelerations)] of one stream."""
    rng = np.random.default_rng(seed)
    amplitude = 0.3 if moving else 0.0
    out = []
    for k in range(samples):
        jitter = JITTER * rng.normal()
        grid = 100.0 + k * PERIOD
        t = grid + jitter if sampler_jitters else grid        # when the reading is taken
        stamp = grid + jitter
        q = 0.5 + amplitude * np.sin(OMEGA * t + PHASE)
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

    Jittering stamps of a regular sampler: a fresh clock takes them for sampling instants
    while it learns, and a filter started so in mid-motion read q̇ δt as acceleration.
    """
    stream = _stream(False, 12, samples=1600)
    noises = [JointNoise(STEP, 0.01, 1e4)] * JOINTS
    before = KalmanJointEstimator(noises)
    for ns, q, dq, _ in stream[:1200]:
        before.update(ns, q, dq)
    assert before.clock.regular and not before.clock.learning
    errors = {}
    for adopted in (True, False):
        after = KalmanJointEstimator(noises)
        if adopted:
            after.adopt_clock(before)
            assert after.clock.regular and after.clock.period == before.clock.period
        errors[adopted] = max(
            float(np.abs(out[1] - ddq).max()) for out, ddq in
            ((after.update(ns, q), ddq) for ns, q, _, ddq in stream[1200:1450])
            if out is not None)
    assert errors[True] < 1.0 and errors[False] > 3.0 * errors[True], errors
