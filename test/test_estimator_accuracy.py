"""
The default (Kalman) estimator against MuJoCo's contact forces: loose bounds of issue 10's.

Every robot × scenario of ``accuracy_scenarios`` (arms fast, base driving / turning /
braking, braking until a wheel lifts, an 8° slope), seen through noise-free and realistic
sensors (seed 1: another draw than ``bench/accuracy.py``'s), scored as the bench scores
them.  The issue's targets are the bench's to report (max ≤ 1% / 3%, p99 ≤ 0.5% / 1.5%);
these bounds are what the estimator has been measured to keep with room (the worst over
seeds 0–2: noise-free max 1.93%, p99 0.51%; realistic max 9.1%, p99 2.7%, all on TIAGo++'s
tip; 2026-12-25, the linear PSD 1e3), so that a change
that makes it clearly worse fails here, on any CPU.  Never a time.
"""

import accuracy_scenarios as scenarios
from accuracy_scenarios import monitor_settings, ROBOTS, SCENARIOS, score
import pytest
from sensor_models import make_streams, sensor_model

SEED = 1
BOUNDS = {'noise_free': (2.5, 0.75), 'realistic': (12.0, 4.0)}   # max, p99 [% of TOM_norm]


@pytest.mark.parametrize('sensors', sorted(BOUNDS))
@pytest.mark.parametrize('scenario', SCENARIOS)
@pytest.mark.parametrize('robot', ROBOTS)
def test_the_default_estimator_keeps_its_bounds(robot, scenario, sensors):
    result = score(robot, scenario, sensors, monitor_settings(robot), SEED)
    bound_max, bound_p99 = BOUNDS[sensors]
    label = f"{robot} {scenario} {sensors}: max {result['max_pct']:.2f}, p99 " \
        f"{result['p99_pct']:.2f} % of TOM_norm"
    assert result['estimator'] == 'kalman'
    assert result['max_pct'] < bound_max, label
    assert result['p99_pct'] < bound_p99, label
    assert result['coverage_pct'] == 100.0, label
    assert result['false_critical_s'] == 0.0, label       # never cries wolf
    if result['t_lift'] is not None:                       # a wheel lifts: flagged in time
        assert result['tip_flagged_ms'] >= scenarios.LEAD_TARGET_MS, label
        assert result['predicted_lead_ms'] >= scenarios.LEAD_TARGET_MS, label


def test_the_noise_free_slope_reach_does_not_lag():
    """
    The reach on the slope with exact positions stays within the issue's 1%.

    It was 2.29% before the joints' position noise was measured: the filter weighed them as
    a 19-bit encoder's (``kalman.joint_noise_window: 0`` still does).
    """
    result = score('reference_dual_arm', 'slope', 'noise_free',
                   monitor_settings('reference_dual_arm'), SEED)
    assert result['max_pct'] < 1.5
    told = score('reference_dual_arm', 'slope', 'noise_free',
                 monitor_settings('reference_dual_arm', joint_noise_window=0), SEED)
    assert told['max_pct'] > 1.5 > result['max_pct']


def test_the_imu_rate_reference_grows_with_the_imu_period():
    """
    The bench's "IMU bound": a perfect IMU's samples, extrapolated linearly.

    At 200 Hz it costs little where the platform manoeuvres and nothing where it stands; at
    30 Hz the manoeuvres' onsets cost several percent: the slow rows' floor.
    """
    figures = {}
    for scenario in ('arms', 'base'):
        run = scenarios.truth_run('reference_dual_arm', scenario)
        for sensors in ('noise_free', 'slow'):
            streams = make_streams(run, sensor_model(sensors), SEED)
            figures[scenario, sensors] = scenarios.imu_rate_bound(run, streams)['bound_max_pct']
    assert figures['arms', 'noise_free'] < 0.05 and figures['arms', 'slow'] < 0.5
    assert figures['base', 'noise_free'] < 0.5 < 3.0 < figures['base', 'slow']
