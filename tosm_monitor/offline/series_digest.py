"""
What the replay keeps of a scored series that it streams chunk by chunk (bounded memory).

The summary's figures (minimum, time per level, alarm episodes, critical-axis histogram, the
prediction's figures), the spans of each alarm level and the plot's points: every state while
there are at most ``points``, beyond that a per-bin envelope (least and largest φ, least φ_i,
the worst state) of between ``points / 2`` and ``points`` bins of equal counts, halved in
number by merging neighbours as the series grows.  Fed chunk by chunk, every figure is the
one the whole series gives (sums to rounding); none grows with the series.
"""

from __future__ import annotations

from typing import Any, Dict, List, NamedTuple, Optional

import numpy as np

from tosm_monitor.alarms import AlarmLevel
from tosm_monitor.monitor import ScoredSeries

__all__ = ['PlotData', 'SeriesDigest']


class PlotData(NamedTuple):
    """
    The points the replay's plot draws, times in [s] (stamps).

    ``long``: the series had more than ``points`` states and the arrays are bins (time = the
    mean of a bin's stamps); otherwise one row per state.
    """

    long: bool
    t: np.ndarray                  # (B,)
    margin_low: np.ndarray         # (B,) least φ
    margin_high: np.ndarray        # (B,) largest φ
    margins_low: np.ndarray        # (B, K) least φ_i
    worst_t: np.ndarray            # (B,) the stamp of the least φ
    worst_axis: np.ndarray         # (B,) its critical axis (1-based)
    level_spans: List[tuple]       # (start, end, level name) of each run of WARN / CRITICAL
    minimum: tuple                 # (stamp, φ, axis 1-based) of the least φ
    highest: float                 # the largest φ_i


class _Bins:
    """Per-bin envelope of equal-count bins, merged pairwise when there are too many."""

    def __init__(self, n_axes: int, points: int):
        self.points = points
        self.size = 1                                  # states per bin
        self.count = np.zeros(0, np.int64)
        self.t_sum = np.zeros(0)
        self.low = np.zeros(0)
        self.high = np.zeros(0)
        self.axes_low = np.zeros((0, n_axes))
        self.worst = np.zeros(0, np.int64)             # a row of ``rows`` per bin
        self.rows = np.zeros((0, 3))                   # (stamp, φ, axis) of each bin's worst
        self._pending: Optional[tuple] = None          # states not yet a whole bin

    def add(self, t: np.ndarray, margin: np.ndarray, margins: np.ndarray, axis: np.ndarray
            ) -> None:
        if self._pending is not None:
            t, margin, margins, axis = (np.concatenate([a, b]) for a, b in
                                        zip(self._pending, (t, margin, margins, axis)))
        whole = len(t) // self.size * self.size
        self._pending = (t[whole:], margin[whole:], margins[whole:], axis[whole:])
        if whole:
            self._append(*(a[:whole] for a in (t, margin, margins, axis)), self.size)
        while len(self.count) > self.points:
            self._merge()

    def _append(self, t, margin, margins, axis, size: int) -> None:
        n = len(t) // size
        shaped = margin.reshape(n, size)
        worst = np.argmin(shaped, axis=1) + np.arange(n) * size
        self.count = np.concatenate([self.count, np.full(n, size)])
        self.t_sum = np.concatenate([self.t_sum, t.reshape(n, size).sum(axis=1)])
        self.low = np.concatenate([self.low, shaped.min(axis=1)])
        self.high = np.concatenate([self.high, shaped.max(axis=1)])
        self.axes_low = np.concatenate([self.axes_low,
                                        margins.reshape(n, size, -1).min(axis=1)])
        self.rows = np.concatenate([self.rows, np.column_stack(
            [t[worst], margin[worst], axis[worst]])])

    def _merge(self) -> None:
        """Merge neighbouring bins pairwise (an odd last bin stays as it is)."""
        n = len(self.count) // 2 * 2
        pair = slice(0, n, 2), slice(1, n, 2)

        def merged(values, combine):
            return np.concatenate([combine(values[pair[0]], values[pair[1]]), values[n:]])
        first = self.rows[pair[0], 1] <= self.rows[pair[1], 1]   # ties: the earlier state
        rows = np.where(first[:, None], self.rows[pair[0]], self.rows[pair[1]])
        self.rows = np.concatenate([rows, self.rows[n:]])
        self.count = merged(self.count, np.add)
        self.t_sum = merged(self.t_sum, np.add)
        self.low = merged(self.low, np.minimum)
        self.high = merged(self.high, np.maximum)
        self.axes_low = merged(self.axes_low, np.minimum)
        self.size *= 2

    def arrays(self) -> tuple:
        """Return (t, low, high, axes low, worst rows), the last partial bin included."""
        count, t_sum, low, high = self.count, self.t_sum, self.low, self.high
        axes_low, rows = self.axes_low, self.rows
        if self._pending is not None and len(self._pending[0]):
            t, margin, margins, axis = self._pending
            k = int(np.argmin(margin))
            count = np.append(count, len(t))
            t_sum = np.append(t_sum, t.sum())
            low, high = np.append(low, margin.min()), np.append(high, margin.max())
            axes_low = np.vstack([axes_low, margins.min(axis=0)])
            rows = np.vstack([rows, [t[k], margin[k], axis[k]]])
        return t_sum / np.maximum(count, 1), low, high, axes_low, rows


def _finished(episode: Dict[str, Any]) -> Dict[str, Any]:
    """Return an episode as the summary lists it (level by name, its duration)."""
    return {'level': AlarmLevel(episode['level']).name, 'start': episode['start'],
            'end': episode['end'], 'duration': episode['end'] - episode['start'],
            'worst_margin': episode['worst_margin'], 'worst_time': episode['worst_time'],
            'axis': episode['axis']}


class SeriesDigest:
    """
    The replay's summary figures and plot data of a series fed chunk by chunk (``add``).

    Parameters
    ----------
    critical
        The CRITICAL threshold (the prediction's first critical times).
    max_gap
        The cap on each interval counted in a level [s].
    n_axes
        Tip-over axes.
    points
        The plot's most points (see the module docstring).

    """

    def __init__(self, critical: float, max_gap: float, n_axes: int, points: int = 4000):
        self.critical, self.max_gap, self.n_axes = critical, max_gap, n_axes
        self.count = 0
        self._first: Optional[float] = None
        self._last: Optional[float] = None
        self._last_level = int(AlarmLevel.OK)
        self._minimum: Optional[tuple] = None       # (φ, stamp, axis, edge)
        self._time_in = {int(AlarmLevel.WARN): 0.0, int(AlarmLevel.CRITICAL): 0.0}
        self._max_level = int(AlarmLevel.OK)
        self.episodes: List[Dict[str, Any]] = []
        self._episode: Optional[Dict[str, Any]] = None     # the open one
        self._histogram = np.zeros(n_axes, np.int64)
        self._highest = -np.inf                             # the largest φ_i
        self._run: Optional[list] = None                    # [level, start] of the open span
        self._spans: List[tuple] = []
        self._bins = _Bins(n_axes, points)
        self._predicted = False
        self.horizon = 0.0
        self._min_predicted: Optional[tuple] = None        # (φ̂, stamp)
        self._first_predicted_critical: Optional[float] = None
        self._first_critical: Optional[float] = None
        self._min_time_to_critical = float('inf')

    def __len__(self) -> int:
        return self.count

    def add(self, series: ScoredSeries) -> None:
        """Take the next chunk of the series (states in order)."""
        n = len(series)
        if not n:
            return
        stamps, result = series.stamp, series.result
        margins, axes = result.margin, result.critical_axis
        levels = np.asarray(series.level, dtype=np.int64)
        if self._first is None:
            self._first = float(stamps[0])
        worst = int(np.argmin(margins))
        if self._minimum is None or margins[worst] < self._minimum[0]:
            self._minimum = (float(margins[worst]), float(stamps[worst]), int(axes[worst]),
                             result.critical_edge[worst].tolist())
        # time per level: each interval counts at the level of the state it starts from
        t = stamps if self._last is None else np.concatenate([[self._last], stamps])
        start_levels = levels[:-1] if self._last is None else np.concatenate(
            [[self._last_level], levels[:-1]])
        dt = np.minimum(np.diff(t), self.max_gap)
        for level in self._time_in:
            self._time_in[level] += float(dt[start_levels == level].sum())
        self._max_level = max(self._max_level, int(levels.max()))
        self._highest = max(self._highest, float(result.margins.max()))
        self._histogram += np.bincount(axes, minlength=self.n_axes)[:self.n_axes]
        self._add_episodes(stamps, levels, margins, axes)
        self._add_spans(stamps, levels)
        self._bins.add(stamps, margins, result.margins, axes + 1)
        if series.predicted is not None:
            self._add_prediction(series)
        self._last, self._last_level = float(stamps[-1]), int(levels[-1])
        self.count += n

    def _add_episodes(self, stamps, levels, margins, axes) -> None:
        """Add the spans where the alarm was WARN or CRITICAL, with their worst sample."""
        active = levels > AlarmLevel.OK
        if not active[0]:
            self._close_episode()          # one open at the last chunk's end ended there
        edges = np.flatnonzero(np.diff(np.concatenate([[False], active, [False]]).astype(int)))
        for start, stop in zip(edges[0::2].tolist(), edges[1::2].tolist()):
            worst = start + int(np.argmin(margins[start:stop]))
            part = {'level': int(levels[start:stop].max()), 'start': float(stamps[start]),
                    'end': float(stamps[stop - 1]), 'worst_margin': float(margins[worst]),
                    'worst_time': float(stamps[worst]), 'axis': int(axes[worst]) + 1}
            episode = self._episode
            if start == 0 and episode is not None:       # the open episode goes on
                episode['level'] = max(episode['level'], part['level'])
                episode['end'] = part['end']
                if part['worst_margin'] < episode['worst_margin']:
                    for key in ('worst_margin', 'worst_time', 'axis'):
                        episode[key] = part[key]
            else:
                self._close_episode()
                self._episode = part
            if stop < len(levels):
                self._close_episode()

    def _close_episode(self) -> None:
        if self._episode is not None:
            self.episodes.append(_finished(self._episode))
            self._episode = None

    def _add_spans(self, stamps, levels) -> None:
        """Add the runs of one level: each ends at the next run's first state (or the last)."""
        change = np.flatnonzero(np.diff(levels)) + 1
        if self._run is not None and self._run[0] != levels[0]:
            change = np.concatenate([[0], change])
        elif self._run is None:
            self._run = [int(levels[0]), float(stamps[0])]
        for k in change.tolist():
            self._close_span(float(stamps[k]))
            self._run = [int(levels[k]), float(stamps[k])]

    def _close_span(self, end: float) -> None:
        names = {int(AlarmLevel.WARN): 'WARN', int(AlarmLevel.CRITICAL): 'CRITICAL'}
        if self._run is not None and self._run[0] in names:
            self._spans.append((self._run[1], end, names[self._run[0]]))

    def _add_prediction(self, series: ScoredSeries) -> None:
        self._predicted, self.horizon = True, series.horizon
        stamps, predicted = series.stamp, series.predicted.margin
        low = int(np.argmin(predicted))
        if self._min_predicted is None or predicted[low] < self._min_predicted[0]:
            self._min_predicted = (float(predicted[low]), float(stamps[low]))
        if self._first_predicted_critical is None:
            found = np.flatnonzero(predicted <= self.critical)
            if len(found):
                self._first_predicted_critical = float(stamps[found[0]])
        if self._first_critical is None:
            found = np.flatnonzero(series.result.margin <= self.critical)
            if len(found):
                self._first_critical = float(stamps[found[0]])
        self._min_time_to_critical = min(self._min_time_to_critical,
                                         float(np.min(series.time_to_critical)))

    def summary(self) -> Dict[str, Any]:
        """Return the summary's figures of the series so far (``summary.json``'s keys)."""
        if not self.count:
            return {'max_level': None}
        margin, stamp, axis, edge = self._minimum
        episodes = self.episodes + ([_finished(self._episode)] if self._episode else [])
        report = {
            'start': self._first, 'end': self._last, 'duration': self._last - self._first,
            'min_margin': margin, 'min_margin_time': stamp, 'min_margin_axis': axis + 1,
            'min_margin_edge': edge,
            'time_in_warn': self._time_in[int(AlarmLevel.WARN)],
            'time_in_critical': self._time_in[int(AlarmLevel.CRITICAL)],
            'max_level': AlarmLevel(self._max_level).name,
            'episodes': episodes,
            'critical_axis_histogram': {str(i + 1): int(c)
                                        for i, c in enumerate(self._histogram.tolist())},
        }
        if self._predicted:
            report['prediction'] = {
                'horizon': self.horizon,
                'min_predicted_margin': self._min_predicted[0],
                'min_predicted_margin_time': self._min_predicted[1],
                'first_predicted_critical_time': self._first_predicted_critical,
                'first_critical_time': self._first_critical,
                'min_time_to_critical': self._min_time_to_critical}
        return report

    def plot_data(self) -> PlotData:
        """Return the plot's points of the series so far."""
        t, low, high, axes_low, rows = self._bins.arrays()
        spans = list(self._spans)
        if self._run is not None and self._run[0] > AlarmLevel.OK:
            spans.append((self._run[1], self._last,
                          'WARN' if self._run[0] == AlarmLevel.WARN else 'CRITICAL'))
        margin, stamp, axis, _ = self._minimum
        return PlotData(self._bins.size > 1, t, low, high, axes_low, rows[:, 0],
                        rows[:, 2].astype(int), spans, (stamp, margin, axis + 1),
                        self._highest)
