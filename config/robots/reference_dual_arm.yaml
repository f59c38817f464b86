# The reference wheeled mobile dual-arm robot of Li, Wu, Sun & Song (J. Robotics, 2021),
# Table 1, with two UR5-parameter arms (see scripts/make_reference_robot.py).
robot:
  name: reference_dual_arm
  urdf: reference_dual_arm.urdf          # relative to this file, absolute, or package://
  base_frame: base_link                  # body frame O_S: on the ground, x forward, z up
  arms:
    - name: left
      mount_joint: left_shoulder_pan_joint
      end_effector: left_tool0
      joints: [left_shoulder_pan_joint, left_shoulder_lift_joint, left_elbow_joint,
               left_wrist_1_joint, left_wrist_2_joint, left_wrist_3_joint]
      payload: {mass: 5.0, com: [0.0, 0.0, 0.0]}     # [kg], [m] in the end-effector frame
    - name: right
      mount_joint: right_shoulder_pan_joint
      end_effector: right_tool0
      joints: [right_shoulder_pan_joint, right_shoulder_lift_joint, right_elbow_joint,
               right_wrist_1_joint, right_wrist_2_joint, right_wrist_3_joint]
      payload: {mass: 5.0, com: [0.0, 0.0, 0.0]}
  contacts:
    points:                              # p1..p4 of Table 1, base frame [m]
      - [0.604, 0.0, 0.0]
      - [0.0, 0.604, 0.0]
      - [-0.604, 0.0, 0.0]
      - [0.0, -0.604, 0.0]
  reference_postures:
    # Both arms upright (UR "up" posture): the steady state that defines TOM_norm.
    home:
      left_shoulder_lift_joint: -1.5707963267948966
      left_wrist_1_joint: -1.5707963267948966
      right_shoulder_lift_joint: -1.5707963267948966
      right_wrist_1_joint: -1.5707963267948966
    # Arms stretched forward (all joints zero): the paper's initial state, Fig. 2(a).
    zero: {}
  tom_norm: {reference_posture: home}    # or a number [N·m]
  thresholds: {warn: 0.3, critical: 0.1}
  gravity: [0.0, 0.0, -9.80665]          # base frame [m/s²]
  platform_inertia: true                 # false: the paper's exact form
