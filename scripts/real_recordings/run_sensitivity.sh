#!/bin/sh
# Sensitivity runs on the Husky bag: run_replays.sh's settings plus one or two parameters.
# Usage: run_sensitivity.sh OUT [TOSM_REPLAY]
set -u
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-out/real_recordings}
REPLAY=${2:-$HERE/../../.venv/bin/tosm_replay}
ROBOT=$OUT/robot/reference_dual_arm_husky_imu.yaml
run() { tag=$1; shift
  "$REPLAY" "$OUT/husky_still_arms" --robot "$ROBOT" --odom-topic /husky_velocity_controller/odom \
      -p imu_topic:=/imu/data --output "$OUT/sensitivity/husky_$tag" --fail-on never --quiet \
      --jobs 1 --no-plot "$@" > "$OUT/sensitivity_$tag.log" 2>&1; echo "$tag exit $?"; }
# odometry noise (no IMU) and the low-pass estimator's max_gap (10 Hz odometry)
run kalman_odomlin0.03 -p use_imu:=false -p kalman.odom_linear_noise:=0.03 &
run lowpass_gap0.25 -p use_imu:=false -p estimator:=lowpass -p max_gap:=0.25
wait
run lowpass_imu_gap0.25 -p use_imu:=true -p estimator:=lowpass -p max_gap:=0.25 &
run kalman_imu_smoother -p use_imu:=true --smoother
wait
# IMU channels (Kalman, use_imu): accelerometer weight, tilt (roll/pitch) model, gyro weight
run kalman_imu_accel0.2 -p use_imu:=true -p kalman.imu_accel_noise:=0.2 &
run kalman_imu_accel0.7 -p use_imu:=true -p kalman.imu_accel_noise:=0.7
wait
run kalman_imu_tilt0.01 -p use_imu:=true -p kalman.platform_tilt_psd:=0.01 &
run kalman_imu_tilt0.01_accel0.7 -p use_imu:=true -p kalman.platform_tilt_psd:=0.01 -p kalman.imu_accel_noise:=0.7
wait
run kalman_imu_gyro0.05_accel0.7 -p use_imu:=true -p kalman.imu_gyro_noise:=0.05 -p kalman.imu_accel_noise:=0.7 &
run kalman_imu_tilt1e-4_accel0.7 -p use_imu:=true -p kalman.platform_tilt_psd:=0.0001 -p kalman.imu_accel_noise:=0.7
wait
run kalman_imu_tilt0.01_accel2 -p use_imu:=true -p kalman.platform_tilt_psd:=0.01 -p kalman.imu_accel_noise:=2.0 &
run kalman_imu_tilt0.01_accel5 -p use_imu:=true -p kalman.platform_tilt_psd:=0.01 -p kalman.imu_accel_noise:=5.0
wait
