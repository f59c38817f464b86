# Parameters of tosm_monitor_node for the tiago_dual robot:
#   ros2 run tosm_monitor tosm_monitor_node --ros-args --params-file config/params/tiago_dual.yaml
# (or the stand-alone console script tosm_monitor_node with the same arguments).
# '/**' (any namespace, any node name): the values apply under `-r __ns:=/robot1` and
# `-r __node:=my_monitor` too; a section keyed by one node name would be skipped there.
/**:
  ros__parameters:
    robot_config: tiago_dual          # bundled robot name or a robot YAML path (read-only)
    joint_state_topics: [joint_states]  # merged by joint name (read-only)
    odom_topic: odom                    # '' = no odometry: platform at rest (read-only)
    odom_child_frame: ''                # '' = the robot's base frame, '*' = any (read-only)
    cutoff_hz: 25.0                     # q̇/q̈ and platform-acceleration low-pass [Hz]
    joint_timeout: 0.1                  # [s]
    odom_timeout: 0.2                   # [s]
    max_gap: 0.1                        # [s] longer gaps restart the filters
    stale_timeout: 0.5                  # [s] no margin this long: alarm STALE
    warn_threshold: 0.3                 # live
    critical_threshold: 0.1             # live
    hysteresis: 0.02                    # live
    min_dwell: 0.5                      # [s], live
    diagnostics_period: 1.0             # [s]
    markers_period: 0.1                 # [s], 0 = off
    log_period: 1.0                     # [s], 0 = off
    payload:
      left: {mass: 0.0, com: [0.0, 0.0, 0.0]}
      right: {mass: 0.0, com: [0.0, 0.0, 0.0]}
