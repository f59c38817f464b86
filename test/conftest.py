"""Test-session settings: keep ROS 2 traffic on this machine and off other sessions' graphs."""

import os

# Set before any rclpy context exists (pytest imports conftest first).  DDS discovery stays on
# the loopback interface, and a domain id of this session's own keeps parallel runs apart.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 90))
