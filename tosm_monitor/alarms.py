"""
Threshold alarms on the margin φ: OK / WARN / CRITICAL with hysteresis and a minimum dwell.

Pure Python; the node and the replay tool share it so that both report the same episodes
(the replay feeds a batch at once: ``AlarmMonitor.run``).

Rules (φ the margin, w > c the warn and critical thresholds, h >= 0 the hysteresis, d >= 0
the dwell [s]):

* escalation is immediate: φ <= c gives CRITICAL, φ <= w gives at least WARN;
* de-escalation needs the margin to clear the threshold by the hysteresis, φ > c + h to leave
  CRITICAL and φ > w + h to leave WARN, continuously for at least d seconds; the level then
  drops to the least severe level that those conditions allow.
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass
import enum
import math
from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ['AlarmLevel', 'AlarmMonitor', 'AlarmTransition']


class AlarmLevel(enum.IntEnum):
    """Alarm levels, ordered by severity."""

    OK = 0
    WARN = 1
    CRITICAL = 2


@dataclass(frozen=True)
class AlarmTransition:
    """
    A change of alarm level.

    Attributes
    ----------
    time
        Time of the sample that caused it [s].
    previous, level
        Levels before and after.
    margin
        φ of that sample [-].

    """

    time: float
    previous: AlarmLevel
    level: AlarmLevel
    margin: float


class AlarmMonitor:
    """
    Stateful alarm on a stream of (time, φ) samples.

    Parameters
    ----------
    warn, critical
        Thresholds on φ [-], warn > critical.
    hysteresis
        Margin above a threshold needed to leave its level [-], >= 0.
    min_dwell
        Time the calmer condition must hold before de-escalating [s], >= 0.

    """

    def __init__(self, warn: float, critical: float, hysteresis: float = 0.02,
                 min_dwell: float = 0.5):
        self.level = AlarmLevel.OK
        self._calm_since: Optional[float] = None
        self._calm_level = AlarmLevel.OK
        self.configure(warn, critical, hysteresis, min_dwell)

    def configure(self, warn: float, critical: float, hysteresis: float,
                  min_dwell: float) -> None:
        """
        Set thresholds; the current level is kept and re-evaluated at the next sample.

        Raises
        ------
        ValueError
            If warn <= critical, hysteresis < 0, min_dwell < 0 or a value is not finite.

        """
        values = (warn, critical, hysteresis, min_dwell)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'alarm settings must be finite, got {values}')
        if not warn > critical:
            raise ValueError(f'warn threshold ({warn}) must be above critical ({critical})')
        if hysteresis < 0.0 or min_dwell < 0.0:
            raise ValueError('hysteresis and min_dwell must be >= 0')
        self.warn, self.critical = float(warn), float(critical)
        self.hysteresis, self.min_dwell = float(hysteresis), float(min_dwell)

    def raw_level(self, margin: float) -> AlarmLevel:
        """Return the level the thresholds alone give φ (no hysteresis, no dwell)."""
        if margin <= self.critical:
            return AlarmLevel.CRITICAL
        if margin <= self.warn:
            return AlarmLevel.WARN
        return AlarmLevel.OK

    def _calm_level_for(self, margin: float) -> AlarmLevel:
        if margin > self.warn + self.hysteresis:
            return AlarmLevel.OK
        if margin > self.critical + self.hysteresis:
            return AlarmLevel.WARN
        return AlarmLevel.CRITICAL

    def update(self, time: float, margin: float) -> Optional[AlarmTransition]:
        """
        Feed one sample; return the transition it causes, if any.

        A non-finite margin raises ValueError: the caller must not feed unknown states (it
        reports them as stale or errors instead).
        """
        if not math.isfinite(margin):
            raise ValueError(f'non-finite margin {margin}')
        previous = self.level
        raw = self.raw_level(margin)
        if raw > self.level:
            self.level = raw
            self._calm_since = None
        else:
            calm = self._calm_level_for(margin)      # >= raw: the hysteresis band is stricter
            if calm >= self.level:
                self._calm_since = None
            else:
                if self._calm_since is None:
                    self._calm_since, self._calm_level = time, calm
                else:   # drop only as far as the worst calm sample of the dwell window allows
                    self._calm_level = max(self._calm_level, calm)
                if time - self._calm_since >= self.min_dwell:
                    self.level = self._calm_level
                    self._calm_since = None
        if self.level != previous:
            return AlarmTransition(time, previous, self.level, margin)
        return None

    def run(self, times: Sequence[float], margins: np.ndarray
            ) -> Tuple[List[int], List[AlarmTransition]]:
        """
        ``update`` by each sample in turn; return the level after each and the transitions.

        A stretch of samples that hold the level changes nothing (``update`` would only stop
        a dwell, which none is then running) and is passed at once: at OK φ > w, at WARN
        c < φ <= w + h, at CRITICAL φ <= c + h (escalation none, de-escalation no calmer
        level); the others sample by sample.  ``margins`` (n,) [-], ``times`` [s].
        """
        margins = np.asarray(margins, dtype=float)
        finite = np.isfinite(margins)                 # else ``update``, which raises there
        warn, critical, hysteresis = self.warn, self.critical, self.hysteresis
        holds = {AlarmLevel.OK: finite & (margins > warn),
                 AlarmLevel.WARN: (margins > critical) & (margins <= warn + hysteresis),
                 AlarmLevel.CRITICAL: finite & (margins <= critical + hysteresis)}
        moves = {level: np.flatnonzero(~held).tolist() + [len(margins)]
                 for level, held in holds.items()}      # the samples that may change it
        values = margins.tolist()
        levels: List[int] = []
        transitions: List[AlarmTransition] = []
        k, n = 0, len(values)
        while k < n:
            end = moves[self.level][bisect_left(moves[self.level], k)]
            if end > k:                               # held until ``end``: nothing changes
                levels.extend([int(self.level)] * (end - k))
                self._calm_since = None
                k = end
                continue
            transition = self.update(times[k], values[k])
            if transition is not None:
                transitions.append(transition)
            levels.append(int(self.level))
            k += 1
        return levels, transitions

    def reset(self) -> None:
        """Forget the state (level OK, no dwell running)."""
        self.level = AlarmLevel.OK
        self._calm_since = None
