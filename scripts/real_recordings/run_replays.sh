#!/bin/sh
# Score the bags written by make_real_bags.py: Kalman (default) and low-pass estimators, each
# without and with the IMU, default parameters otherwise.  Usage: run_replays.sh OUT [TOSM_REPLAY]
set -u
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-out/real_recordings}
REPLAY=${2:-$HERE/../../.venv/bin/tosm_replay}
ROBOT=$OUT/robot/reference_dual_arm_husky_imu.yaml
for est in kalman lowpass; do
  for imu in false true; do
    tag=${est}_imu_${imu}
    for bag in husky jackal; do
      [ -d "$OUT/${bag}_still_arms" ] || continue
      "$REPLAY" "$OUT/${bag}_still_arms" --robot "$ROBOT" \
          --odom-topic /${bag}_velocity_controller/odom \
          -p estimator:=$est -p use_imu:=$imu -p imu_topic:=/imu/data \
          --output "$OUT/replay/${bag}_$tag" --fail-on never --quiet --jobs 1
      echo "$bag $tag exit $?"
    done
  done
done
