# PAL Robotics TIAGo++ (tiago_dual.urdf from example-robot-data): torso and both 7-DoF arms
# monitored; everything else locked at the documented posture below.
robot:
  name: tiago_dual
  urdf: package://example-robot-data/robots/tiago_description/robots/tiago_dual.urdf
  base_frame: base_footprint             # on the ground under the drive-wheel axle, REP-105
  arms:
    - name: left
      mount_joint: arm_left_1_joint
      # Payload frame: the grasping frame, where an object held in the hand has its centre of
      # mass (0.13 m beyond the wrist flange hand_left_tool_link, 0.02 m off its axis); a
      # load given at the flange would be ~0.13 m too close to the wrist (with 5 kg ~10% of
      # TOM_norm). payload.com is relative to this frame.
      end_effector: hand_left_grasping_frame
      joints: [arm_left_1_joint, arm_left_2_joint, arm_left_3_joint, arm_left_4_joint,
               arm_left_5_joint, arm_left_6_joint, arm_left_7_joint]
      payload: {mass: 0.0, com: [0.0, 0.0, 0.0]}    # rated arm payload: 2 kg
    - name: right
      mount_joint: arm_right_1_joint
      end_effector: hand_right_grasping_frame   # as on the left
      joints: [arm_right_1_joint, arm_right_2_joint, arm_right_3_joint, arm_right_4_joint,
               arm_right_5_joint, arm_right_6_joint, arm_right_7_joint]
      payload: {mass: 0.0, com: [0.0, 0.0, 0.0]}
  extra_joints: [torso_lift_joint]       # the torso carries both arms: a module of its own
  # Locked posture: suspension at rest (0 m), casters trailing straight back (0 rad), drive
  # wheels and head at 0 rad, hands open (0 rad); unlisted non-monitored joints lock at 0.
  locked_joints:
    suspension_left_joint: 0.0
    suspension_right_joint: 0.0
    caster_back_left_1_joint: 0.0
    caster_back_right_1_joint: 0.0
    caster_front_left_1_joint: 0.0
    caster_front_right_1_joint: 0.0
    head_1_joint: 0.0
    head_2_joint: 0.0
  contacts:
    links:                               # contact = link origin - radius along base z
      - {link: wheel_left_link, radius: 0.0985}
      - {link: wheel_right_link, radius: 0.0985}
      - {link: caster_front_left_2_link, radius: 0.025}
      - {link: caster_front_right_2_link, radius: 0.025}
      - {link: caster_back_left_2_link, radius: 0.025}
      - {link: caster_back_right_2_link, radius: 0.025}
  reference_postures:
    # PAL's "home" posture (arms tucked), torso at mid-height.
    home:
      torso_lift_joint: 0.15
      arm_left_1_joint: 0.20
      arm_left_2_joint: -1.34
      arm_left_3_joint: -0.20
      arm_left_4_joint: 1.94
      arm_left_5_joint: -1.57
      arm_left_6_joint: 1.37
      arm_right_1_joint: 0.20
      arm_right_2_joint: -1.34
      arm_right_3_joint: -0.20
      arm_right_4_joint: 1.94
      arm_right_5_joint: -1.57
      arm_right_6_joint: 1.37
    # Every monitored joint at zero (torso down): the "initial state" the workspace maps hold
    # the other arm in, as the paper does.
    zero: {}
    # Both arms stretched sideways, torso up.
    reach_out:
      torso_lift_joint: 0.35
      arm_left_1_joint: 1.5
      arm_right_1_joint: 1.5
  tom_norm: {reference_posture: home}
  thresholds: {warn: 0.3, critical: 0.1}
  gravity: [0.0, 0.0, -9.80665]
  platform_inertia: true
