"""The replay plot's drawing rules: levels shaded as they were, gaps unbridged, long bags."""

import numpy as np
from tosm_monitor import plots


def test_each_span_is_shaded_in_the_level_it_had():
    """An episode that is WARN, then CRITICAL, then WARN is three spans, not one red one."""
    t = np.arange(10.0)
    levels = np.array([0, 1, 1, 2, 2, 2, 1, 0, 0, 1])
    assert plots._level_spans(t, levels) == [(1.0, 3.0, 'WARN'), (3.0, 6.0, 'CRITICAL'),
                                             (6.0, 7.0, 'WARN'), (9.0, 9.0, 'WARN')]
    assert plots._level_spans(t, np.zeros(10, int)) == []


def test_no_line_bridges_an_interval_over_max_gap():
    t = np.array([0.0, 0.01, 0.02, 1.5, 1.51])
    values = np.arange(5.0)
    broken_t, broken = plots._broken(t, values, 0.1)
    assert np.isnan(broken_t[3]) and np.isnan(broken[3]) and len(broken) == 6
    np.testing.assert_array_equal(broken[~np.isnan(broken)], values)
    same_t, same = plots._broken(t[:3], values[:3], 0.1)
    np.testing.assert_array_equal(same, values[:3])
    two_d_t, two_d = plots._broken(t, np.column_stack([values, -values]), 0.1)
    assert two_d.shape == (6, 2) and np.isnan(two_d[3]).all()


def test_a_long_series_is_drawn_as_its_envelope():
    """An hour at 500 Hz: 2,000 bins that keep every bin's least and largest φ."""
    t = np.arange(1_800_000) / 500.0
    phi = 0.5 + 0.3 * np.sin(t / 60.0)
    phi[1_234_567] = -0.2                              # one dip must survive the binning
    mid, low, high = plots._envelope(t, phi, 2000)
    assert len(mid) == len(low) == len(high) == 2000
    assert low.min() == -0.2 and high.max() == phi.max()
    assert np.all(low <= high) and np.all(np.diff(mid) > 0)
