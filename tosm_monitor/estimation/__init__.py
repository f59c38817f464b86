"""
State estimation: joint and platform motion from timed, noisy samples (pure numpy).

``lowpass``: backward differences and first-order low-passes (README R9), the estimator of
earlier releases, selectable with ``estimator: lowpass``.  ``kalman``: the default, a
constant-jerk Kalman filter per joint on an estimated sampling clock (README R9k).
"""

from tosm_monitor.estimation.kalman import JointNoise, KalmanJointEstimator, SampleClock
from tosm_monitor.estimation.kalman import TimingTest
from tosm_monitor.estimation.lowpass import (Differentiator, filter_delay, first_order_scan,
                                             JointMotionEstimator, LowPass, RowBuffer)

__all__ = ['Differentiator', 'JointMotionEstimator', 'JointNoise', 'KalmanJointEstimator',
           'LowPass', 'RowBuffer', 'SampleClock', 'TimingTest', 'filter_delay',
           'first_order_scan']
