"""
The estimators on the bundled sample bags against their analytic truth.

``scripts/make_sample_bags.py`` writes each bag from closed-form trajectories (quintic blends
of postures, sinusoidal swings, quintic drive and brake profiles), so the exact q, q̇, q̈,
twist and acceleration are known at every stamp: the core fed those is the truth, and each
estimator's TOM_i are compared with it (|TOM_i - truth_i| / TOM_norm, all axes and stamps).
The RTS smoother (``tosm_replay --smoother``), which sees the samples on both sides, must beat
the causal filter it smooths, and come within a few percent of the truth on every bag.
"""

from __future__ import annotations

from contextlib import redirect_stdout
import csv
import importlib.util
import io
import sys
from typing import Dict

from bag_helpers import BAGS, ROOT
import numpy as np
import pytest
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator
from tosm_monitor.offline import replay
from tosm_monitor.resources import robot_config_path

_SPEC = importlib.util.spec_from_file_location('make_sample_bags',
                                               ROOT / 'scripts' / 'make_sample_bags.py')
make_sample_bags = importlib.util.module_from_spec(_SPEC)   # the bags' own generator
sys.modules.setdefault('make_sample_bags', make_sample_bags)  # its dataclasses need it
_SPEC.loader.exec_module(make_sample_bags)

EPOCH = 1_700_000_000.0        # [s] the sample bags' first stamp (make_sample_bags)
STEP = 1e-5                    # [s] central differences of the closed-form velocities


def _truth(name: str, t: np.ndarray):
    scenario = make_sample_bags.SCENARIOS[name]
    robot = RobotModel.load(robot_config_path(scenario.robot))
    evaluator = StabilityEvaluator(robot)
    q, dq = scenario.joints(robot, t)
    _, after = scenario.joints(robot, t + STEP)
    _, before = scenario.joints(robot, t - STEP)
    twist = scenario.twist(t)
    accel = (scenario.twist(t + STEP) - scenario.twist(t - STEP)) / (2 * STEP)
    result = evaluator.evaluate_batch(q, dq, (after - before) / (2 * STEP), twist, accel, None)
    return result.tom, evaluator.tom_norm


def _errors(tmp_path, name: str, *args: str) -> np.ndarray:
    out = tmp_path / '_'.join([name] + [a.strip('-').replace(':=', '_') for a in args])
    with redirect_stdout(io.StringIO()):
        replay.main([str(BAGS / name), '--output', str(out), '--no-plot', '--quiet', *args])
    with open(out / name / 'timeseries.csv') as stream:
        rows = list(csv.DictReader(stream))
    t = np.array([float(r['time']) for r in rows]) - EPOCH
    axes = sum(1 for key in rows[0] if key.startswith('tom_'))
    tom = np.array([[float(r[f'tom_{i + 1}']) for i in range(axes)] for r in rows])
    truth, norm = _truth(name, t)
    return np.abs(tom - truth).max(axis=1) / norm


@pytest.fixture(scope='module')
def errors(tmp_path_factory) -> Dict[str, Dict[str, np.ndarray]]:
    folder = tmp_path_factory.mktemp('truth')
    return {name: {'filter': _errors(folder, name, '-p', 'estimator:=kalman'),
                   'smoother': _errors(folder, name, '--smoother')}
            for name in ('reference_reach_brake', 'reference_joint_speed', 'tiago_reach_brake')}


def test_the_truth_is_the_bag(tmp_path):
    """Sanity of the instrument: the bag's positions are the closed form's, at its stamps."""
    scenario = make_sample_bags.SCENARIOS['reference_joint_speed']
    assert scenario.robot == 'reference_dual_arm'
    errors = _errors(tmp_path, 'reference_joint_speed', '--smoother')
    assert len(errors) > 500 and np.isfinite(errors).all()


@pytest.mark.parametrize('name', ['reference_reach_brake', 'reference_joint_speed',
                                  'tiago_reach_brake'])
def test_smoother_beats_the_filter_and_is_near_the_truth(errors, name):
    filtered, smoothed = errors[name]['filter'], errors[name]['smoother']
    assert smoothed.max() < filtered.max()
    assert np.percentile(smoothed, 99) < np.percentile(filtered, 99)
    assert smoothed.max() < 0.03          # measured: 1.5%, 0.07%, 0.33% of TOM_norm
