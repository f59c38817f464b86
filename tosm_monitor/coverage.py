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
"""

from __future__ import annotations

from array import array
from collections import Counter
from typing import Any, Dict, List, Optional

import numpy as np

__all__ = ['CoverageRecorder', 'NO_JOINT_STATES', 'NON_FINITE', 'shortfall']

NO_JOINT_STATES = 'no joint states'
NON_FINITE = 'no margin: non-finite state'
_UNPLACED = -(2 ** 63)         # a joint state whose stamp is unknown (it did not decode)


class CoverageRecorder:
    """
    Every joint state read: its stamp, its log time and why it gave no state.

    ``result`` compares them with the margins; ``log_times`` tells when each margin's input
    was logged.  Kept in arrays (18 bytes per joint state), causes as indices into a short
    list.
    """

    def __init__(self):
        self._ns = array('q')
        self._log = array('q')
        self._cause = array('H')
        self._causes: List[str] = ['']          # index 0: the state was recorded
        self._index: Dict[str, int] = {'': 0}

    def __len__(self) -> int:
        return len(self._ns)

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
            Why it gave no state ('' if it did, or may have: ``result`` finds out).

        """
        code = self._index.get(cause)
        if code is None:
            code = self._index[cause] = len(self._causes)
            self._causes.append(cause)
        self._ns.append(_UNPLACED if stamp_ns is None else int(stamp_ns))
        self._log.append(int(log_ns))
        self._cause.append(code)

    def log_times(self, stamp_ns: np.ndarray) -> np.ndarray:
        """
        Return, for each stamp [ns], the latest log time [ns] of a joint state stamped so.

        A margin exists once its last input has arrived: with two publishers stamping alike,
        the later one.  A stamp no joint state has gets its own value.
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

    def result(self, margin_ns: np.ndarray, max_gap: float) -> Dict[str, Any]:
        """
        Return the coverage of the margins at ``margin_ns`` [ns] (see the module docstring).

        Times in the result are seconds (float, from the stamps); ``gaps`` lists each gap's
        ``start``, ``end``, ``duration`` [s], ``cause`` and ``joint_states`` (those inside it
        without a margin).
        """
        ns = np.frombuffer(self._ns, dtype=np.int64) if len(self._ns) else np.zeros(0, np.int64)
        causes = (np.frombuffer(self._cause, dtype=np.uint16) if len(self._cause)
                  else np.zeros(0, np.uint16))
        margins, per_margin = np.unique(np.asarray(margin_ns, dtype=np.int64),
                                        return_counts=True)
        total = int(len(ns))
        # joint states with a margin: per stamp, as many as there are margins there (two
        # per-arm publishers stamping alike give two joint states and two margins)
        stamps, per_stamp = np.unique(ns[ns != _UNPLACED], return_counts=True)
        _, at_margin, at_stamp = np.intersect1d(margins, stamps, return_indices=True)
        with_margin = int(np.minimum(per_margin[at_margin], per_stamp[at_stamp]).sum())
        report: Dict[str, Any] = {'joint_states': total, 'with_margin': with_margin,
                                  'states_share': with_margin / total if total else 0.0,
                                  'time_share': 0.0, 'span': 0.0, 'gaps': []}
        placed = ns[ns != _UNPLACED]
        placed_causes = causes[ns != _UNPLACED]
        if not len(placed):
            return report
        start, end = int(placed.min()), int(placed.max())
        if with_margin:
            start, end = min(start, int(margins[0])), max(end, int(margins[-1]))
        report.update({'start': start * 1e-9, 'end': end * 1e-9, 'span': (end - start) * 1e-9})
        edges = np.concatenate([[start], margins, [end]])
        intervals = np.diff(edges)
        limit = round(max_gap * 1e9)
        long = np.flatnonzero(intervals > limit)
        span = end - start
        covered = int(intervals.sum() - intervals[long].sum())
        report['time_share'] = covered / span if span > 0 else float(with_margin > 0)
        # the joint states without a margin, in stamp order, with their causes
        lost = ~np.isin(placed, margins)
        order = np.argsort(placed[lost], kind='stable')
        lost_ns = placed[lost][order]
        lost_causes = placed_causes[lost][order]
        every = np.sort(placed)
        for k in long.tolist():
            low, high = int(edges[k]), int(edges[k + 1])
            inside = slice(np.searchsorted(lost_ns, low, 'left' if k == 0 else 'right'),
                           np.searchsorted(lost_ns, high, 'right'))
            counted = Counter(lost_causes[inside].tolist())
            causes = [self._causes[code] or NON_FINITE for code, _ in counted.most_common(1)]
            # a hole in the recording itself: no joint state for longer than max_gap
            stamps = every[np.searchsorted(every, low):np.searchsorted(every, high, 'right')]
            hole = int(np.diff(np.concatenate([[low], stamps, [high]])).max())
            if hole > limit or not causes:
                causes.insert(0, f'{NO_JOINT_STATES} for {hole * 1e-9:.2f} s')
            report['gaps'].append({'start': low * 1e-9, 'end': high * 1e-9,
                                   'duration': (high - low) * 1e-9, 'cause': ' and '.join(causes),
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
