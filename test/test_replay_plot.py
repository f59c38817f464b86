"""
The replay plot's drawing rules and the digest it draws from (``series_digest``).

Levels shaded as they were, gaps unbridged, long bags as an envelope; fed in chunks, the
digest's figures are those of the whole series.
"""

from types import SimpleNamespace

from matplotlib.collections import PolyCollection
import numpy as np
import pytest
from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.core.stability import StabilityResult
from tosm_monitor.monitor import ScoredSeries
from tosm_monitor.offline import plots
from tosm_monitor.offline.series_digest import SeriesDigest


def _series(t, phi, levels, axes=None, predicted=None) -> ScoredSeries:
    """Return a series of two-axis states with margins ``phi`` (axis 2 at 1 - φ)."""
    n = len(t)
    margins = np.column_stack([phi, 1.0 - phi])
    axes = np.zeros(n, int) if axes is None else axes
    zeros = np.zeros(n)
    result = StabilityResult(100 * margins, margins, np.asarray(phi, float), axes,
                             np.zeros((n, 2, 3)), np.zeros((n, 6)), np.zeros((n, 3)), zeros,
                             np.ones(n, bool))
    prediction = time_left = None
    if predicted is not None:
        prediction = StabilityResult(100 * margins, margins, np.asarray(predicted, float), axes,
                                     np.zeros((n, 2, 3)), np.zeros((n, 6)), np.zeros((n, 3)),
                                     zeros, np.ones(n, bool))
        time_left = np.where(np.asarray(predicted) < 0.1, 0.5, np.inf)
    return ScoredSeries(np.asarray(t, float), [None] * n, result,
                        np.asarray(levels, np.int64), [], zeros, zeros, np.zeros((n, 1)),
                        prediction, time_left, 0.2 if predicted is not None else 0.0)


def _fed(series: ScoredSeries, cuts, points: int = 4000) -> SeriesDigest:
    digest = SeriesDigest(0.1, 0.1, 2, points)
    edges = [0] + list(cuts) + [len(series)]
    for a, b in zip(edges[:-1], edges[1:]):
        rows = np.arange(a, b)
        part = _series(series.stamp[rows], series.result.margin[rows], series.level[rows],
                       series.result.critical_axis[rows],
                       None if series.predicted is None else series.predicted.margin[rows])
        digest.add(part)
    return digest


def test_each_span_is_shaded_in_the_level_it_had():
    """An episode that is WARN, then CRITICAL, then WARN is three spans, not one red one."""
    t = np.arange(10.0)
    levels = np.array([0, 1, 1, 2, 2, 2, 1, 0, 0, 1])
    series = _series(t, np.full(10, 0.5), levels)
    for cuts in ([], [1], [3, 4], [6, 7, 9], range(1, 10)):
        spans = _fed(series, cuts).plot_data().level_spans
        assert spans == [(1.0, 3.0, 'WARN'), (3.0, 6.0, 'CRITICAL'), (6.0, 7.0, 'WARN'),
                         (9.0, 9.0, 'WARN')], cuts
    assert _fed(_series(t, np.full(10, 0.5), np.zeros(10, int)), [4]).plot_data(
    ).level_spans == []


def test_thousands_of_alarm_runs_are_shaded_as_a_few_collections(tmp_path, monkeypatch):
    """
    An hour of alarm runs every second: one collection per level and panel, no patch each.

    As ``axvspan``s the plot of an hour-long bag held ~24 MB more per hour of bag; spans
    closer than a pixel are merged, and each shaded time stays shaded.
    """
    t = np.arange(0.0, 3600.0, 0.05)
    levels = np.where((t % 1.0) < 0.3, int(AlarmLevel.WARN), int(AlarmLevel.OK))
    levels[(t % 7.0) < 0.1] = int(AlarmLevel.CRITICAL)
    data = _fed(_series(t, 0.5 + 0.1 * np.sin(t), levels), [30000]).plot_data()
    assert len(data.level_spans) > 3600
    figures = []
    monkeypatch.setattr(plots.Figure, 'savefig', lambda self, *a, **k: figures.append(self))
    report = {'bag': 'long', 'robot': 'reference_dual_arm', 'start': 0.0,
              'warn_threshold': 0.3, 'critical_threshold': 0.1,
              'coverage': {'gaps': [{'start': 100.0 + k, 'end': 100.5 + k}
                                    for k in range(0, 2000, 2)]}}
    evaluator = SimpleNamespace(polygon=SimpleNamespace(
        n_axes=2, edge=lambda i: (np.zeros(2), np.ones(2))))
    plots.plot_replay(tmp_path / 'plot.png', data, report, evaluator)
    for ax in figures[0].axes:
        assert len(ax.patches) <= 2                      # the threshold bands alone
        shades = [c for c in ax.collections if isinstance(c, PolyCollection)
                  and c.get_transform() == ax.get_xaxis_transform()]
        assert len(shades) == 3                          # WARN, CRITICAL, no margin
        boxes = sum(len(c.get_paths()) for c in shades)
        assert boxes <= 3 * plots._PIXELS
        warn = shades[0].get_paths()
        starts = np.array([p.vertices[0, 0] for p in warn])
        ends = np.array([p.vertices[2, 0] for p in warn])
        for a, b, name in data.level_spans[::97]:        # every run is inside a box
            if name == 'WARN':
                k = np.searchsorted(starts, a, 'right') - 1
                assert starts[k] <= a and b <= ends[k]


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
    """An hour at 500 Hz, in chunks: at most 4,000 bins that keep every bin's extremes."""
    t = np.arange(1_800_000) / 500.0
    phi = 0.5 + 0.3 * np.sin(t / 60.0)
    phi[1_234_567] = -0.2                              # one dip must survive the binning
    data = _fed(_series(t, phi, np.zeros(len(t), int)), range(16384, len(t), 16384)
                ).plot_data()
    assert data.long and 2000 <= len(data.t) <= 4000
    assert len(data.margin_low) == len(data.margin_high) == len(data.worst_t) == len(data.t)
    assert data.margin_low.min() == -0.2 and data.margin_high.max() == phi.max()
    assert data.minimum == (t[1_234_567], -0.2, 1) and data.highest == pytest.approx(1.2)
    assert np.all(data.margin_low <= data.margin_high) and np.all(np.diff(data.t) > 0)
    assert data.t[0] < 10.0 and data.t[-1] > t[-1] - 10.0
    short = _fed(_series(t[:4000], phi[:4000], np.zeros(4000, int)), [1000]).plot_data()
    assert not short.long
    np.testing.assert_array_equal(short.t, t[:4000])
    np.testing.assert_array_equal(short.margin_low, phi[:4000])


@pytest.mark.parametrize('seed', range(4))
def test_the_digest_in_chunks_gives_the_figures_of_the_whole(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    t = np.cumsum(rng.choice([0.002, 0.002, 0.5], n, p=[0.5, 0.49, 0.01]))
    phi = 0.5 + 0.45 * np.sin(t * 3.0) + rng.normal(0, 0.01, n)
    levels = np.where(phi < 0.1, 2, np.where(phi < 0.3, 1, 0))
    axes = rng.integers(0, 2, n)
    series = _series(t, phi, levels, axes, predicted=phi - 0.05)
    whole = _fed(series, []).summary()
    assert len(whole['episodes']) >= 4
    for cuts in (np.sort(rng.choice(np.arange(1, n), 30, replace=False)), range(1, n, 7)):
        part = _fed(series, cuts).summary()
        for key in ('time_in_warn', 'time_in_critical'):
            assert part[key] == pytest.approx(whole[key], rel=1e-12)
            part[key] = whole[key]
        assert part == whole
    # against the definitions, directly
    dt = np.minimum(np.diff(t), 0.1)
    assert whole['time_in_warn'] == pytest.approx(dt[levels[:-1] == 1].sum(), rel=1e-12)
    assert whole['min_margin'] == phi.min() and whole['max_level'] == 'CRITICAL'
    assert whole['min_margin_time'] == t[np.argmin(phi)]
    assert whole['critical_axis_histogram'] == {'1': int((axes == 0).sum()),
                                                '2': int((axes == 1).sum())}
    active = levels > AlarmLevel.OK
    starts = np.flatnonzero(active & ~np.concatenate([[False], active[:-1]]))
    assert [e['start'] for e in whole['episodes']] == t[starts].tolist()
    assert whole['prediction']['min_predicted_margin'] == pytest.approx(phi.min() - 0.05)
    assert whole['prediction']['first_critical_time'] == t[np.flatnonzero(phi <= 0.1)[0]]
