"""
Coverage of a recording: which of its joint states got a margin, and the gaps between them.

Pure bookkeeping (numpy), used by the replay.  Definitions (README, "Coverage"):

* the span is the time from the first to the last joint state read (header stamps), margins
  or not — a bag's length is not counted from its first margin;
* the share of joint states is the joint states with a margin over every joint state read
  (rejected and undecodable ones included);
* the time between consecutive margins, and from the span's start to the first margin and
  from the last to its end, is covered when it is at most ``max_gap`` (the node's own
  limit: a longer interval restarts its estimate), and a *gap* otherwise, uncovered whole;
  the share of time is the covered time over the span;
* each gap's cause is the most frequent reason its joint states got no margin, preceded by
  ``no joint states for T s`` where the recording itself has none for longer than
  ``max_gap`` inside it.

Streamed (the replay settles the joint states read so far each time it has scored them,
every few thousand states): the margins are kept as *runs* (stamps no more than ``max_gap``
apart), the joint states read as runs too (for the holes), and of the joint states without a
margin only those outside every run of margins — the others can never fall in a gap, as more
margins only shorten gaps.  Memory grows with the gaps, not with the recording.
"""

from __future__ import annotations

from array import array
from collections import Counter
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

__all__ = ['CoverageRecorder', 'NO_JOINT_STATES', 'NON_FINITE', 'shortfall']

NO_JOINT_STATES = 'no joint states'
NON_FINITE = 'no margin: non-finite state'
_UNPLACED = -(2 ** 63)         # a joint state whose stamp is unknown (it did not decode)
_EMPTY = np.zeros(0, np.int64)


class _Runs:
    """
    A set of stamps [ns] as runs: (first, last) of stamps no more than ``limit`` apart.

    Merging runs of two sets gives the runs of their union (a point added only shortens the
    intervals around it), so the set can be grown chunk by chunk.
    """

    def __init__(self, limit: int):
        self.limit = limit
        self.low, self.high = _EMPTY, _EMPTY

    def add(self, stamps: np.ndarray) -> None:
        """Add stamps (any order, repeats allowed)."""
        if not len(stamps):
            return
        stamps = np.unique(stamps)
        cut = np.flatnonzero(np.diff(stamps) > self.limit) + 1
        low = np.concatenate([self.low, stamps[np.concatenate([[0], cut])]])
        high = np.concatenate([self.high, stamps[np.concatenate([cut - 1, [len(stamps) - 1]])]])
        order = np.argsort(low, kind='stable')
        low, high = low[order], high[order]
        reach = np.maximum.accumulate(high)       # the furthest stamp of the runs so far
        start = np.concatenate([[True], low[1:] - reach[:-1] > self.limit])
        first = np.flatnonzero(start)
        self.low = low[first]
        self.high = np.maximum.reduceat(high, first)

    def covers(self, stamps: np.ndarray) -> np.ndarray:
        """Return, per stamp, whether it lies within a run (ends included)."""
        at = np.searchsorted(self.low, stamps, 'right') - 1
        return (at >= 0) & (stamps <= self.high[np.maximum(at, 0)]) if len(self.low) else (
            np.zeros(len(stamps), bool))

    def largest_hole(self, low: int, high: int) -> int:
        """Return the longest interval without a stamp inside [low, high] (both stamps)."""
        inside = (self.high >= low) & (self.low <= high)
        holes = self.low[inside][1:] - self.high[inside][:-1]
        return int(holes.max()) if len(holes) else 0


class CoverageRecorder:
    """
    Every joint state read: its stamp, its log time and why it gave no state.

    ``settle`` compares the joint states read since its last call with the margins they
    gave, and tells when each margin's input was logged (``log_times``); ``result`` reports
    the coverage.

    Parameters
    ----------
    max_gap
        The gap rule [s] (the node's ``max_gap``).

    """

    def __init__(self, max_gap: float = 0.1):
        self._limit = round(max_gap * 1e9)
        self._ns, self._log, self._cause = array('q'), array('q'), array('H')  # unsettled
        self._causes: List[str] = ['']          # index 0: the state was recorded
        self._index: Dict[str, int] = {'': 0}
        self._total = self._with_margin = 0
        self._span: Optional[Tuple[int, int]] = None        # placed stamps' (min, max)
        self._margins = _Runs(self._limit)
        self._placed = _Runs(self._limit)
        self._lost_ns, self._lost_cause = _EMPTY, np.zeros(0, np.uint16)

    def __len__(self) -> int:
        return self._total + len(self._ns)

    def add(self, stamp_ns: Optional[int], log_ns: int, cause: str = '') -> None:
        """
        Add one joint state read.

        Parameters
        ----------
        stamp_ns
            Its header stamp [ns], or None if it could not be read.
        log_ns
            When the recorder logged it [ns].
        cause
            Why it gave no state ('' if it did, or may have: ``settle`` finds out).

        """
        code = self._index.get(cause)
        if code is None:
            code = self._index[cause] = len(self._causes)
            self._causes.append(cause)
        self._ns.append(_UNPLACED if stamp_ns is None else int(stamp_ns))
        self._log.append(int(log_ns))
        self._cause.append(code)

    def add_recorded(self, stamps_ns: List[int], log_ns: List[int]) -> None:
        """Add joint states read that each gave a state (``add`` with cause '' for each)."""
        self._ns.extend(stamps_ns)
        self._log.extend(log_ns)
        self._cause.extend([0] * len(stamps_ns))

    def settle(self, margin_ns: np.ndarray, rows: Optional[int] = None) -> np.ndarray:
        """
        Match the joint states read since the last call with their margins, at ``margin_ns``.

        Every margin comes from a joint state read since then (the replay calls this after
        scoring all the states recorded so far); ``rows``: only the first so many of them
        are matched, the others wait for the next call (the smoother holds their states).
        Returns the log time of each margin's input [ns] (``log_times``).
        """
        log_ns = self.log_times(margin_ns)
        ns = np.frombuffer(self._ns, dtype=np.int64) if len(self._ns) else _EMPTY
        causes = (np.frombuffer(self._cause, dtype=np.uint16) if len(self._cause)
                  else np.zeros(0, np.uint16))
        held = (self._ns[rows:], self._log[rows:], self._cause[rows:]) if rows is not None \
            else (array('q'), array('q'), array('H'))
        if rows is not None:
            ns, causes = ns[:rows], causes[:rows]
        margins, per_margin = np.unique(np.asarray(margin_ns, dtype=np.int64),
                                        return_counts=True)
        self._total += len(ns)
        placed = ns != _UNPLACED
        ns, causes = ns[placed], causes[placed]
        # with a margin: per stamp, as many as there are margins there (two per-arm
        # publishers stamping alike give two joint states and two margins)
        stamps, per_stamp = np.unique(ns, return_counts=True)
        _, at_margin, at_stamp = np.intersect1d(margins, stamps, return_indices=True)
        self._with_margin += int(np.minimum(per_margin[at_margin], per_stamp[at_stamp]).sum())
        if len(ns):
            low, high = int(ns.min()), int(ns.max())
            if self._span is not None:
                low, high = min(low, self._span[0]), max(high, self._span[1])
            self._span = (low, high)
        self._placed.add(ns)
        self._margins.add(margins)
        lost = ~np.isin(ns, margins)
        lost_ns = np.concatenate([self._lost_ns, ns[lost]])
        lost_cause = np.concatenate([self._lost_cause, causes[lost]])
        outside = ~self._margins.covers(lost_ns)     # inside a run: never in a gap
        self._lost_ns, self._lost_cause = lost_ns[outside], lost_cause[outside]
        self._ns, self._log, self._cause = held
        return log_ns

    def log_times(self, stamp_ns: np.ndarray) -> np.ndarray:
        """
        Return, for each stamp [ns], the latest log time [ns] of a joint state stamped so.

        A margin exists once its last input has arrived: with two publishers stamping alike,
        the later one.  Of the joint states not yet settled; a stamp none of them has gets its
        own value.
        """
        stamps = np.asarray(stamp_ns, dtype=np.int64)
        if not len(self._ns):
            return stamps.copy()
        ns = np.frombuffer(self._ns, dtype=np.int64)
        log = np.frombuffer(self._log, dtype=np.int64)
        order = np.lexsort((log, ns))            # by stamp, then log time
        ns, log = ns[order], log[order]
        at = np.searchsorted(ns, stamps, 'right') - 1
        found = (at >= 0) & (ns[np.maximum(at, 0)] == stamps)
        return np.where(found, log[np.maximum(at, 0)], stamps)

    def result(self, margin_ns: Optional[np.ndarray] = None,
               max_gap: Optional[float] = None) -> Dict[str, Any]:
        """
        Return the coverage (see the module docstring); ``margin_ns``: settle them first.

        Times in the result are seconds (float, from the stamps); ``gaps`` lists each gap's
        ``start``, ``end``, ``duration`` [s], ``cause`` and ``joint_states`` (those inside it
        without a margin).  ``max_gap`` [s], if given, replaces the recorder's.
        """
        if max_gap is not None and round(max_gap * 1e9) != self._limit:
            if self._total:
                raise ValueError('max_gap changed after joint states were settled')
            self._limit = round(max_gap * 1e9)
            self._margins, self._placed = _Runs(self._limit), _Runs(self._limit)
        if margin_ns is not None or len(self._ns):
            self.settle(_EMPTY if margin_ns is None else margin_ns)
        total, with_margin = self._total, self._with_margin
        report: Dict[str, Any] = {'joint_states': total, 'with_margin': with_margin,
                                  'states_share': with_margin / total if total else 0.0,
                                  'time_share': 0.0, 'span': 0.0, 'gaps': []}
        if self._span is None:
            return report
        start, end = self._span
        runs = self._margins
        if with_margin:
            start, end = min(start, int(runs.low[0])), max(end, int(runs.high[-1]))
        report.update({'start': start * 1e-9, 'end': end * 1e-9, 'span': (end - start) * 1e-9})
        # the intervals between margins longer than max_gap: between runs, and at the ends
        edges = np.concatenate([[start], np.ravel(np.column_stack([runs.low, runs.high])),
                                [end]])
        low, high = edges[0::2], edges[1::2]          # the intervals between runs
        long = np.flatnonzero(high - low > self._limit)
        span = end - start
        covered = span - int((high[long] - low[long]).sum())
        report['time_share'] = covered / span if span > 0 else float(with_margin > 0)
        order = np.argsort(self._lost_ns, kind='stable')
        lost_ns, lost_causes = self._lost_ns[order], self._lost_cause[order]
        for k in long.tolist():
            a, b = int(low[k]), int(high[k])
            inside = slice(np.searchsorted(lost_ns, a, 'left' if k == 0 else 'right'),
                           np.searchsorted(lost_ns, b, 'right'))
            counted = Counter(lost_causes[inside].tolist())
            causes = [self._causes[code] or NON_FINITE for code, _ in counted.most_common(1)]
            # a hole in the recording itself: no joint state for longer than max_gap
            hole = self._placed.largest_hole(a, b)
            if hole > self._limit or not causes:
                causes.insert(0, f'{NO_JOINT_STATES} for {hole * 1e-9:.2f} s')
            report['gaps'].append({'start': a * 1e-9, 'end': b * 1e-9,
                                   'duration': (b - a) * 1e-9, 'cause': ' and '.join(causes),
                                   'joint_states': int(sum(counted.values()))})
        return report


def shortfall(coverage: Dict[str, Any], minimum: float) -> Optional[str]:
    """Return why ``coverage`` is below ``minimum`` (a share, 0–1), or None if it is not."""
    states, share = coverage['states_share'], coverage['time_share']
    if min(states, share) >= minimum:
        return None
    return (f'coverage below --min-coverage {100 * minimum:g}%: margins for '
            f'{100 * states:.1f}% of the {coverage["joint_states"]} joint states and '
            f'{100 * share:.1f}% of the {coverage["span"]:.1f} s they span')
