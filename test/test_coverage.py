"""``coverage.CoverageRecorder``: shares, gaps and their causes, log times, edge cases."""

import numpy as np
import pytest
from tosm_monitor.coverage import CoverageRecorder, NON_FINITE, shortfall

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
