#!/bin/sh
# Fetch the two ROS 1 recordings (robot_localization, BSD-3-Clause) into DIR and check them.
# Usage: get_sources.sh DIR
set -eu
DIR=${1:-out/real_recordings/sources}
COMMIT=1cb953379378d13b3e0935ed73d0c7407bd80543     # cra-ros-pkg/robot_localization, branch ros2
mkdir -p "$DIR"
for f in test1 test2; do
  [ -f "$DIR/$f.bag" ] || curl -fsSL -o "$DIR/$f.bag" \
      "https://raw.githubusercontent.com/cra-ros-pkg/robot_localization/$COMMIT/test/$f.bag"
done
cd "$DIR" && sha256sum -c <<'SUMS'
fd759aa942a3ef549412ff724d15e7280a347a366996a012cf9079329ec28f4a  test1.bag
dfe8598a24e997c7a9646002552589e007ed7b92cf8e3fa70cac4d108e299ae7  test2.bag
SUMS
