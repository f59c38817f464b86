"""``coverage.CoverageRecorder``: shares, gaps and their causes, log times, edge cases."""

import numpy as np
import pytest
from tosm_monitor.offline.coverage import CoverageRecorder, NON_FINITE, shortfall

MS = 1_000_000


def _recorder(stamps_ms, causes=None, log_delay_ms=2):
    joints = CoverageRecorder()
    for k, t in enumerate(stamps_ms):
        joints.add(None if t is None else t * MS,
                   (0 if t is None else t + log_delay_ms) * MS,
                   '' if causes is None else causes[k])
    return joints


def test_a_fully_covered_recording():
    stamps = list(range(0, 1000, 10))
    cover = _recorder(stamps).result(np.array(stamps) * MS, 0.1)
    assert cover['joint_states'] == cover['with_margin'] == 100
    assert cover['states_share'] == cover['time_share'] == 1.0
    assert cover['gaps'] == [] and cover['span'] == pytest.approx(0.99)
    assert shortfall(cover, 0.95) is None


def test_gaps_their_causes_and_the_time_share():
    """10 ms joint states; 200-500 ms odometry stale; nothing 600-900 ms; end not covered."""
    stamps = [t for t in range(0, 1200, 10) if not 600 < t < 900]
    causes = ['odometry stale' if 200 < t < 500 else 'warming up' if 900 <= t < 930
              else 'rejected: out_of_order' if t >= 1050 else '' for t in stamps]
    margins = [t for t, c in zip(stamps, causes) if not c]
    cover = _recorder(stamps, causes).result(np.array(margins) * MS, 0.1)
    assert cover['joint_states'] == len(stamps) and cover['with_margin'] == len(margins)
    stale, hole, tail = cover['gaps']
    assert (stale['start'], stale['end'], stale['cause']) == (0.2, 0.5, 'odometry stale')
    assert stale['joint_states'] == 29
    assert hole['start'] == pytest.approx(0.6) and hole['end'] == pytest.approx(0.93)
    assert hole['cause'] == 'no joint states for 0.30 s and warming up'
    assert tail['cause'] == 'rejected: out_of_order' and tail['end'] == pytest.approx(1.19)
    uncovered = sum(g['duration'] for g in cover['gaps'])
    assert cover['time_share'] == pytest.approx(1 - uncovered / 1.19)
    assert 'below --min-coverage 95%' in shortfall(cover, 0.95)


def test_states_without_a_cause_and_without_a_margin_are_non_finite():
    stamps = list(range(0, 1000, 10))
    margins = [t for t in stamps if not 300 <= t < 500]
    cover = _recorder(stamps).result(np.array(margins) * MS, 0.1)
    assert [g['cause'] for g in cover['gaps']] == [NON_FINITE]


def test_unplaced_joint_states_count_but_have_no_time():
    cover = _recorder([0, None, 10, 20]).result(np.array([0, 10, 20]) * MS, 0.1)
    assert cover['joint_states'] == 4 and cover['states_share'] == 0.75
    assert cover['time_share'] == 1.0
    empty = _recorder([None, None]).result(np.zeros(0, np.int64), 0.1)
    assert empty['states_share'] == empty['time_share'] == 0.0 and empty['gaps'] == []


def test_log_times_are_the_latest_of_equal_stamps():
    joints = CoverageRecorder()
    joints.add(10 * MS, 13 * MS)                  # two publishers stamping alike
    joints.add(10 * MS, 15 * MS)
    joints.add(20 * MS, 21 * MS)
    np.testing.assert_array_equal(joints.log_times(np.array([10, 20, 30]) * MS),
                                  np.array([15, 21, 30]) * MS)


def test_joint_states_stamped_alike_count_once_per_margin():
    """Per-arm publishers: two joint states per stamp; one of the last pair got no margin."""
    stamps = [t for t in range(0, 100, 10) for _ in range(2)]
    margins = stamps[:-1]
    cover = _recorder(stamps).result(np.array(margins) * MS, 0.1)
    assert cover['joint_states'] == 20 and cover['with_margin'] == 19


def _reference(ns, causes, names, margin_ns, max_gap):
    """Return the coverage of every joint state at once, as the whole-bag replay did."""
    from collections import Counter
    ns, causes = np.asarray(ns, np.int64), np.asarray(causes)
    margins, per_margin = np.unique(np.asarray(margin_ns, dtype=np.int64), return_counts=True)
    stamps, per_stamp = np.unique(ns, return_counts=True)
    _, at_margin, at_stamp = np.intersect1d(margins, stamps, return_indices=True)
    with_margin = int(np.minimum(per_margin[at_margin], per_stamp[at_stamp]).sum())
    start, end = min(int(ns.min()), int(margins[0])), max(int(ns.max()), int(margins[-1]))
    edges = np.concatenate([[start], margins, [end]])
    intervals = np.diff(edges)
    limit = round(max_gap * 1e9)
    long = np.flatnonzero(intervals > limit)
    covered = int(intervals.sum() - intervals[long].sum())
    lost = ~np.isin(ns, margins)
    order = np.argsort(ns[lost], kind='stable')
    lost_ns, lost_causes = ns[lost][order], causes[lost][order]
    every = np.sort(ns)
    gaps = []
    for k in long.tolist():
        low, high = int(edges[k]), int(edges[k + 1])
        inside = slice(np.searchsorted(lost_ns, low, 'left' if k == 0 else 'right'),
                       np.searchsorted(lost_ns, high, 'right'))
        counted = Counter(lost_causes[inside].tolist())
        found = [names[code] or NON_FINITE for code, _ in counted.most_common(1)]
        inner = every[np.searchsorted(every, low):np.searchsorted(every, high, 'right')]
        hole = int(np.diff(np.concatenate([[low], inner, [high]])).max())
        if hole > limit or not found:
            found.insert(0, f'no joint states for {hole * 1e-9:.2f} s')
        gaps.append((low * 1e-9, high * 1e-9, ' and '.join(found), sum(counted.values())))
    return with_margin, covered / (end - start), gaps


@pytest.mark.parametrize('seed', range(6))
def test_settling_in_chunks_gives_the_coverage_of_the_whole(seed):
    """Streamed coverage (runs, lost joint states kept only outside them) equals the whole."""
    rng = np.random.default_rng(seed)
    names = ['', 'odometry stale', 'rejected: out_of_order', 'warming up']
    stamps = np.cumsum(rng.choice([10, 10, 10, 9, 11, 0, 150, 400], 3000, p=[
        0.3, 0.2, 0.2, 0.1, 0.1, 0.05, 0.03, 0.02])) * MS
    stamps[rng.random(len(stamps)) < 0.02] -= 300 * MS            # out of order
    causes = rng.choice(4, len(stamps), p=[0.8, 0.1, 0.05, 0.05])
    slow = (stamps // (2000 * MS)) % 3 == 1                       # long spans without margins
    causes[slow & (rng.random(len(stamps)) < 0.9)] = 1
    gives = (causes == 0) & (rng.random(len(stamps)) < 0.97)      # the rest: non-finite
    joints = CoverageRecorder(0.1)
    cuts = np.sort(rng.choice(len(stamps), 25, replace=False))
    pending = []
    for k, (ns, code) in enumerate(zip(stamps.tolist(), causes.tolist())):
        joints.add(ns, ns + 2 * MS, names[code])
        if gives[k]:
            pending.append(ns)
        if k in cuts:
            joints.settle(np.array(pending, np.int64))
            pending = []
    cover = joints.result(np.array(pending, np.int64), 0.1)
    with_margin, share, gaps = _reference(stamps, causes, names, stamps[gives], 0.1)
    assert cover['with_margin'] == with_margin and cover['joint_states'] == len(stamps)
    assert cover['time_share'] == pytest.approx(share, rel=1e-12)
    assert len(gaps) >= 5
    assert [(g['start'], g['end'], g['cause'], g['joint_states']) for g in cover['gaps']] == gaps
