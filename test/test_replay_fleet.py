"""
``tosm_replay``'s fleet dataset and its Dask engine (``--engine dask``, ``--scheduler``).

The dataset (robot / day / bag partitions of the time series, the alarm episodes and the bag
summaries) must hold exactly what the per-bag outputs say; the Dask engine, on a LocalCluster
of two workers or on a running scheduler, must give what the process pool gives; and the
README's DuckDB queries must run on it.
"""

import os
from pathlib import Path
import re
import time

from bag_helpers import assert_summaries_equivalent, BAGS, read_summary, synthetic_records
from bag_helpers import write_bag
import duckdb
import numpy as np
import pyarrow.parquet
import pytest
from test_replay import run_replay
from tosm_monitor.offline import replay

BRAKE = BAGS / 'reference_reach_brake'
TIP = BAGS / 'tiago_tip_over'
DAY = 24 * 3600 * 10 ** 9


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Return two bundled bags with alarms, of two robots, and a synthetic one of a day ago."""
    folder = tmp_path_factory.mktemp('fleet_bags')
    recent = write_bag(folder / 'yesterday',
                       synthetic_records(count=300, start_ns=time.time_ns() - DAY))
    return [BRAKE, TIP, recent]


@pytest.fixture(scope='module')
def pooled(tmp_path_factory, bags):
    """Return the run of the bags by the process pool (the default engine)."""
    return run_replay(tmp_path_factory.mktemp('pooled'), *bags, '--jobs', '2')


def _table(output: Path, name: str):
    """Return a dataset table, its timestamps as int64 [ns] (Python datetimes stop at µs)."""
    table = pyarrow.parquet.read_table(output / 'fleet' / name, partitioning='hive')
    for k, column in enumerate(table.schema):
        if pyarrow.types.is_timestamp(column.type):
            table = table.set_column(k, column.name, table[column.name].cast('int64'))
    return table


def _sorted_rows(table, keys):
    rows = table.to_pylist()
    return sorted(rows, key=lambda row: tuple(str(row[k]) for k in keys))


def test_the_dataset_holds_what_each_bag_s_outputs_say(pooled, bags):
    assert pooled.code == replay.EXIT_FAIL_LEVEL
    fleet = pooled.output / 'fleet'
    for bag in bags:
        s = pooled.summary(bag.name)
        day = time.strftime('%Y-%m-%d', time.gmtime(s['start']))
        for table in ('timeseries', 'events', 'bags'):
            parts = list((fleet / table).glob(f'robot=*/day=*/bag={bag.name}/part-0.parquet'))
            assert [p.parent.parent.parent.name for p in parts] == [f"robot={s['robot']}"]
            assert parts[0].parent.parent.name == f'day={day}'
        series = pyarrow.parquet.read_table(next((fleet / 'timeseries').glob(
            f'*/*/bag={bag.name}/part-0.parquet')))
        ts = pooled.timeseries(bag.name)
        assert series.num_rows == s['samples_evaluated'] == len(ts['margin'])
        np.testing.assert_array_equal(series['margin'].to_numpy(), ts['margin'])
        stamps = series['time'].cast('int64').to_numpy() * 1e-9
        np.testing.assert_allclose(stamps, ts['time'], rtol=0, atol=1e-6)
        assert series['alarm'].to_pylist() == list(ts['alarm'])
    events = _table(pooled.output, 'events')
    expected = [(bag.name, e['level'], e['worst_margin']) for bag in bags
                for e in pooled.summary(bag.name)['episodes']]
    assert len(expected) >= 3
    assert sorted(zip(events['bag'].to_pylist(), events['level'].to_pylist(),
                      events['worst_margin'].to_pylist())) == sorted(expected)
    rows = {row['bag']: row for row in _table(pooled.output, 'bags').to_pylist()}
    for bag in bags:
        s = pooled.summary(bag.name)
        for key in ('status', 'min_margin', 'time_in_warn', 'coverage_states'):
            assert rows[bag.name][key] == s[key], key


def test_scoring_again_replaces_a_bag_s_partitions(tmp_path):
    bag = write_bag(tmp_path / 'again', synthetic_records(count=200))
    out = tmp_path / 'out'
    run_replay(out, bag)
    run_replay(out, bag, '-p', 'warn_threshold:=1.2', '-p', 'critical_threshold:=0.9')
    assert len(_table(out, 'bags')) == 1 and len(_table(out, 'events')) >= 1
    assert len(_table(out, 'timeseries')) == read_summary(out, 'again')['samples_evaluated']
    run_replay(out, bag, '--no-timeseries')                 # the three tables: one run
    assert not list((out / 'fleet' / 'timeseries').rglob('*.parquet'))
    assert len(_table(out, 'events')) == 0


def test_a_bag_without_data_has_no_start_in_the_dataset(tmp_path):
    """A bag that cannot be read has a row in the bags table, its times null (not 1677)."""
    broken = tmp_path / 'broken.mcap'
    broken.write_bytes(b'not a bag')
    run = run_replay(tmp_path / 'out', broken)
    assert run.code == replay.EXIT_ERROR
    rows = _table(run.output, 'bags').to_pylist()
    assert [(row['start'], row['end']) for row in rows] == [(None, None)]
    assert rows[0]['errors']


def test_a_long_time_series_is_written_as_several_part_files(tmp_path, monkeypatch, pooled):
    """Part files of a few row groups each (memory bounded): together the one file's rows."""
    monkeypatch.setattr(replay, '_CHUNK', 200)
    monkeypatch.setattr(replay.fleet.TimeseriesWriter, 'ROW_GROUPS_PER_FILE', 3)
    run = run_replay(tmp_path / 'out', BRAKE, '--no-csv')
    folder = next((tmp_path / 'out' / 'fleet' / 'timeseries').glob(f'*/*/bag={BRAKE.name}'))
    parts = sorted(p.name for p in folder.iterdir())
    assert len(parts) >= 4 and parts == [f'part-{k}.parquet' for k in range(len(parts))]
    assert not list((tmp_path / 'out' / BRAKE.name).glob('.*partial'))
    assert all(pyarrow.parquet.ParquetFile(folder / p).metadata.num_row_groups <= 3
               for p in parts)
    table = _table(tmp_path / 'out', 'timeseries')
    ts = pooled.timeseries(BRAKE.name)
    order = np.argsort(table['time'].to_numpy())
    assert table.num_rows == run.summary(BRAKE.name)['samples_evaluated'] == len(ts['margin'])
    # other chunks: the same to rounding (vectorised maths may round a row apart by its place)
    np.testing.assert_allclose(table['margin'].to_numpy()[order], ts['margin'], rtol=0,
                               atol=1e-12)
    assert run.summary(BRAKE.name)['min_margin'] == pytest.approx(
        pooled.summary(BRAKE.name)['min_margin'], rel=0, abs=1e-12)


def test_no_csv_keeps_the_time_series_in_parquet_alone(tmp_path, pooled):
    """--no-csv: no timeseries.csv, the same rows and numbers in the dataset, same summary."""
    run = run_replay(tmp_path / 'out', BRAKE, '--no-csv')
    assert run.code == replay.EXIT_FAIL_LEVEL
    assert not (tmp_path / 'out' / BRAKE.name / 'timeseries.csv').exists()
    assert not list((tmp_path / 'out' / BRAKE.name).glob('.*partial'))
    summary = run.summary(BRAKE.name)
    assert replay.fleet.TIMESERIES_OUTPUT in summary['outputs']
    assert 'timeseries.csv' not in summary['outputs']
    ts = pooled.timeseries(BRAKE.name)
    table = _table(tmp_path / 'out', 'timeseries')
    assert table.num_rows == summary['samples_evaluated'] == len(ts['margin'])
    for column in ('margin', 'margin_1', 'tom_1', 'zmp_x', 'predicted_margin'):
        np.testing.assert_array_equal(table[column].to_numpy(), ts[column])
    assert table['alarm'].to_pylist() == list(ts['alarm'])
    full = pooled.summary(BRAKE.name)
    for key in ('status', 'min_margin', 'time_in_warn', 'coverage_states', 'episodes'):
        assert summary[key] == full[key], key


def _equivalent_runs(a, b, bags):
    assert a.code == b.code
    for bag in bags:
        one, other = a.summary(bag.name), b.summary(bag.name)
        one.pop('seconds_to_score'), other.pop('seconds_to_score')
        assert_summaries_equivalent(one, other)
    for name, keys in (('events', ('bag', 'start')), ('bags', ('bag',)),
                       ('timeseries', ('bag', 'time'))):
        rows_a = _sorted_rows(_table(a.output, name), keys)
        rows_b = _sorted_rows(_table(b.output, name), keys)
        assert len(rows_a) == len(rows_b) > 0
        skip = {'errors', 'source'}
        for x, y in zip(rows_a, rows_b):
            assert {k: v for k, v in x.items() if k not in skip} == \
                {k: v for k, v in y.items() if k not in skip}


def test_the_csv_reads_the_same_without_pyarrow(tmp_path, monkeypatch):
    """
    timeseries.csv by pyarrow's writer and by Python's formatting: the same header and rows.

    The texts of the floats differ (shortest round trip, %.17g); their values may not, and
    the stamps, axes and alarm levels are the same text.
    """
    import dataclasses
    config = replay.ReplayConfig(robot='auto', output=tmp_path / 'arrow', plot=False)
    replay.score_bag(BRAKE, config)
    monkeypatch.setattr(replay.fleet, 'available', lambda: False)
    replay.score_bag(BRAKE, dataclasses.replace(config, output=tmp_path / 'python'))
    arrow, python = ((tmp_path / out / BRAKE.name / 'timeseries.csv').read_text().splitlines()
                     for out in ('arrow', 'python'))
    assert arrow[0] == python[0] and len(arrow) == len(python) > 1000
    for a, b in zip(arrow[1:], python[1:]):
        a, b = a.split(','), b.split(',')
        assert [a[0], a[2], a[3]] == [b[0], b[2], b[3]]     # stamp, axis, alarm
        assert float(a[1]) == float(b[1])
        np.testing.assert_array_equal(np.array(a[4:], dtype=float),
                                      np.array(b[4:], dtype=float))


def test_a_chunk_of_other_columns_is_refused_not_written(tmp_path):
    """A chunk whose float columns are not the header's raises (pyarrow's writer crashed)."""
    rows = replay._CsvRows(tmp_path / 'series.csv', ['time', 'margin', 'critical_axis',
                                                     'alarm', 'margin_1'])
    rows.write(['1.000000000'], np.array([[0.5, 0.5]]), [1], ['OK'])
    with pytest.raises(ValueError, match='float columns'):
        rows.write(['1.002000000'], np.array([[0.5]]), [1], ['OK'])
    rows.close()
    assert (tmp_path / 'series.csv').read_text().splitlines() == [
        'time,margin,critical_axis,alarm,margin_1', '1.000000000,0.5,1,OK,0.5']


def test_a_bag_failing_part_way_leaves_no_partial_files(tmp_path, monkeypatch):
    """An error after the first chunk: the summary says so, no .partial time series is left."""
    written = replay._TimeseriesFiles.add

    def add_then_fail(self, series, stamps_ns):
        written(self, series, stamps_ns)
        raise RuntimeError('failed after the first chunk')

    monkeypatch.setattr(replay._TimeseriesFiles, 'add', add_then_fail)
    config = replay.ReplayConfig(robot='auto', output=tmp_path, plot=False)
    report = replay._score_safely((BRAKE, config, 'brake'))
    assert report['status'] == 'error' and 'failed after the first chunk' in report['errors'][0]
    assert sorted(p.name for p in (tmp_path / 'brake').iterdir()) == ['summary.json']


def test_the_dask_engine_on_two_local_workers_gives_the_process_pool_s_results(
        tmp_path, pooled, bags):
    run = run_replay(tmp_path, *bags, '--engine', 'dask', '--jobs', '2')
    assert 'Traceback' not in run.out + run.err
    _equivalent_runs(run, pooled, bags)


def test_the_dask_engine_on_a_running_scheduler(tmp_path, pooled, bags):
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        run = run_replay(tmp_path, *bags, '--scheduler', cluster.scheduler_address)
    _equivalent_runs(run, pooled, bags)


def test_the_dask_engine_keeps_the_exit_code_rules(tmp_path, bags):
    broken = tmp_path / 'broken.mcap'
    broken.write_bytes(b'not a bag')
    run = run_replay(tmp_path / 'out', bags[2], broken, '--engine', 'dask', '--jobs', '2')
    assert run.code == replay.EXIT_ERROR
    assert run.summary('broken')['status'] == 'error'
    assert run.summary('yesterday')['status'] == 'ok'


def test_the_readme_queries_run_on_the_dataset(tmp_path, bags):
    """Every ```sql block of the README's fleet section, on a run into out/replay."""
    text = (Path(__file__).resolve().parent.parent / 'README.md').read_text()
    section = text[text.index('**Fleet scale**'):]
    queries = re.findall(r'```sql\n(.*?)```', section[:section.index('\n## ')], flags=re.S)
    assert len(queries) >= 2
    here = os.getcwd()
    os.chdir(tmp_path)
    try:
        run_replay(Path('out/replay'), bags[2], BRAKE, '-p', 'warn_threshold:=1.2',
                   '-p', 'critical_threshold:=0.9')
        results = [duckdb.sql(query).fetchall() for query in queries]
    finally:
        os.chdir(here)
    worst, per_robot = results[0], results[1]
    assert 1 <= len(worst) <= 10                  # this week: only the bag of yesterday
    assert {row[1] for row in worst} == {'yesterday'}
    assert sorted(row[0] for row in per_robot) == ['reference_dual_arm']
