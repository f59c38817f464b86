"""
The fleet dataset of ``tosm_replay``, and its Dask engine.

Every scored bag adds three partitions to one Parquet dataset under ``OUTPUT/fleet/``,
partitioned Hive-style by robot, day (UTC, of the bag's first joint state) and bag:

* ``timeseries/robot=R/day=D/bag=B/part-0.parquet`` (``part-1``, ... beyond ~1M rows): the
  bag's time series, the columns of ``timeseries.csv`` with ``time`` a UTC timestamp [ns]
  (the exact input stamp);
* ``events/robot=R/day=D/bag=B/part-0.parquet``: every alarm episode (level, start, end,
  duration, worst φ, its time and axis);
* ``bags/robot=R/day=D/bag=B/part-0.parquet``: one row, the bag's summary (status, span,
  coverage, minimum, time in WARN / CRITICAL, errors).

Each bag's partitions are written by whoever scored it (a worker process, a Dask worker), so
no time series travels back; scoring a bag again replaces its partitions, so runs into one
output folder accumulate a fleet's history.  DuckDB, Polars or pyarrow read the whole with
``read_parquet('OUTPUT/fleet/events/**/*.parquet', hive_partitioning = true)``.

``score_with_dask`` scores one bag per Dask task, on a ``LocalCluster`` of this machine or on
a running cluster (``--scheduler tcp://HOST:PORT``; its workers need this package installed
and the bags and the output folder at the same paths).
"""

from __future__ import annotations

from datetime import datetime, timezone
import math
from pathlib import Path
import shutil
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

__all__ = ['available', 'bag_partition', 'FLEET_FOLDER', 'score_with_dask', 'TimeseriesWriter',
           'write_bag_tables']

FLEET_FOLDER = 'fleet'
TIMESERIES_OUTPUT = f'../{FLEET_FOLDER}/timeseries'    # as listed in a report's outputs
TABLES = ('timeseries', 'events', 'bags')
_BAG_COLUMNS = ('status', 'samples_evaluated', 'duration', 'coverage_states', 'coverage_time',
                'min_margin', 'min_margin_axis', 'time_in_warn', 'time_in_critical',
                'max_level')


def available() -> bool:
    """Return True if pyarrow is installed (the dataset needs it)."""
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _day(start: Optional[float]) -> str:
    if start is None:
        return 'unknown'
    return datetime.fromtimestamp(start, tz=timezone.utc).strftime('%Y-%m-%d')


def bag_partition(fleet: Path, table: str, report: Dict[str, Any], bag: str) -> Path:
    """Return the folder of one bag's partition of ``table`` (robot / day / bag)."""
    return (fleet / table / f"robot={report.get('robot') or 'unknown'}"
            / f"day={_day(report.get('start'))}" / f'bag={bag}')


def _replace(fleet: Path, table: str, report: Dict[str, Any], bag: str) -> Path:
    """Remove every earlier partition of ``bag`` in ``table``; return its new folder."""
    for old in (fleet / table).glob(f'robot=*/day=*/bag={bag}'):
        shutil.rmtree(old, ignore_errors=True)
    folder = bag_partition(fleet, table, report, bag)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _timestamps(seconds: Sequence[Optional[float]]):
    """Return UTC timestamps [ns] of times [s]; None or NaN (a bag without data) is null."""
    import pyarrow
    values = np.array([math.nan if t is None else t for t in seconds], dtype=float)
    known = np.isfinite(values)
    ns = np.zeros(len(values), dtype=np.int64)     # a NaN cast would be 1677-09-21
    ns[known] = np.round(values[known] * 1e9).astype(np.int64)
    return pyarrow.array(ns, pyarrow.timestamp('ns', tz='UTC'), mask=~known)


def timeseries_table(stamp_ns: np.ndarray, columns: Sequence[str], numbers: np.ndarray,
                     axes: Sequence[int], levels: Sequence[str]):
    """
    Return rows of the time series as a pyarrow table (the CSV's columns).

    ``columns`` are ``time``, ``margin``, ``critical_axis``, ``alarm``, then the float columns
    of ``numbers`` after its first, φ; ``time`` [ns] is a UTC timestamp.
    """
    import pyarrow
    data = {'time': pyarrow.array(np.asarray(stamp_ns, dtype=np.int64),
                                  pyarrow.timestamp('ns', tz='UTC')),
            'margin': numbers[:, 0],
            'critical_axis': pyarrow.array(axes, pyarrow.int16()),
            'alarm': pyarrow.array(levels, pyarrow.string()).dictionary_encode()}
    data.update({c: numbers[:, k + 1] for k, c in enumerate(columns[4:])})
    return pyarrow.table(data)


class TimeseriesWriter:
    """
    One bag's time series partition, written chunk by chunk (``add``), placed by ``finish``.

    The rows go to a file in the bag's output folder; ``finish`` moves it into the dataset,
    under the robot and day the finished summary names (``discard`` removes it).
    ``columns`` are the CSV's (``time``, ``margin``, ``critical_axis``, ``alarm``, then the
    float columns of each chunk's ``numbers`` after its first, φ).
    """

    ROW_GROUPS_PER_FILE = 64     # then the next part file: the open file's footer stays small

    def __init__(self, folder: Path, columns: Sequence[str]):
        self.folder = folder
        self.columns = list(columns)
        self.parts: List[Path] = []          # finished and open part files, in order
        self._writer = None
        self._groups = 0

    @property
    def path(self) -> Path:
        """Return the part file being written (``.timeseries.parquet.partial`` first)."""
        k = len(self.parts) - 1 if self._writer is not None else len(self.parts)
        return self.folder / ('.timeseries.parquet.partial' if k == 0
                              else f'.timeseries-{k}.parquet.partial')

    def add(self, table) -> None:
        """
        Append rows (``timeseries_table``): one row group per call, its own dictionary.

        A writer keeps every row group's metadata (~50 kB of ~70 columns) until it closes, so
        a bag of any length is written as part files of ``ROW_GROUPS_PER_FILE`` row groups
        each (~1M rows): the memory stays bounded.
        """
        import pyarrow.parquet
        if self._writer is not None and self._groups >= self.ROW_GROUPS_PER_FILE:
            self._writer.close()
            self._writer = None
        if self._writer is None:
            self.folder.mkdir(parents=True, exist_ok=True)
            path = self.path
            self._writer = pyarrow.parquet.ParquetWriter(path, table.schema)
            self.parts.append(path)
            self._groups = 0
        self._writer.write_table(table)
        self._groups += 1

    def finish(self, fleet: Path, report: Dict[str, Any], bag: str) -> bool:
        """Move the rows into the dataset (``part-0.parquet``, ...); False if there were none."""
        if self._writer is None:
            return False
        self._writer.close()
        self._writer = None
        folder = _replace(fleet, 'timeseries', report, bag)
        for k, part in enumerate(self.parts):
            part.replace(folder / f'part-{k}.parquet')
        self.parts = []
        return True

    def discard(self) -> None:
        """Forget the rows written."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        for part in self.parts:
            part.unlink(missing_ok=True)
        self.parts = []


def write_bag_tables(fleet: Path, report: Dict[str, Any], bag: str) -> None:
    """
    Write one bag's ``events`` and ``bags`` partitions from its summary.

    A time series partition of the bag that this run did not write (no margin, or
    ``--no-timeseries``) is removed: the three tables always describe the same run.
    """
    import pyarrow
    import pyarrow.parquet
    if TIMESERIES_OUTPUT not in report.get('outputs', []):
        for old in (fleet / 'timeseries').glob(f'robot=*/day=*/bag={bag}'):
            shutil.rmtree(old, ignore_errors=True)
    episodes = report.get('episodes') or []
    events = pyarrow.table({
        'level': pyarrow.array([e['level'] for e in episodes], pyarrow.string()),
        'start': _timestamps([e['start'] for e in episodes]),
        'end': _timestamps([e['end'] for e in episodes]),
        'duration': pyarrow.array([e['duration'] for e in episodes], pyarrow.float64()),
        'worst_margin': pyarrow.array([e['worst_margin'] for e in episodes],
                                      pyarrow.float64()),
        'worst_time': _timestamps([e['worst_time'] for e in episodes]),
        'axis': pyarrow.array([e['axis'] for e in episodes], pyarrow.int16()),
        'source': pyarrow.array([report['bag']] * len(episodes), pyarrow.string())})
    pyarrow.parquet.write_table(events, _replace(fleet, 'events', report, bag)
                                / 'part-0.parquet')
    start, end = report.get('start'), report.get('end')
    row = {'source': [report['bag']],
           'start': _timestamps([start]), 'end': _timestamps([end]),
           'errors': ['; '.join(' '.join(e.split()) for e in report.get('errors', []))]}
    for key in _BAG_COLUMNS:
        row[key] = [report.get(key)]
    pyarrow.parquet.write_table(pyarrow.table(row), _replace(fleet, 'bags', report, bag)
                                / 'part-0.parquet')


def score_with_dask(score: Callable[[tuple], Dict[str, Any]], jobs: List[tuple],
                    scheduler: Optional[str] = None, workers: int = 1) -> List[Dict[str, Any]]:
    """
    Score one bag per Dask task; return the reports in the order of ``jobs``.

    Parameters
    ----------
    score
        The task: ``score(job)`` returns a bag's report (``replay._score_safely``).
    jobs
        One argument tuple per bag.
    scheduler
        Address of a running Dask scheduler (``tcp://HOST:PORT``); None starts a
        ``LocalCluster`` of ``workers`` single-threaded worker processes here.
    workers
        Local workers (ignored with ``scheduler``).

    """
    from dask.distributed import Client, LocalCluster
    if scheduler:
        with Client(scheduler) as client:
            return client.gather(client.map(score, jobs, pure=False))
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        return client.gather(client.map(score, jobs, pure=False))
