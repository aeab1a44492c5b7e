# ALOHA (bimanual ViperX 300, 14-D) as in lerobot's aloha datasets (lerobot/aloha_sim_*,
# names under {"motors": [...]}); lerobot 0.6.1 no longer ships the robot class.
robot_type: aloha
description: bimanual ALOHA (2 x 6 joints + 2 grippers)
arms: 2
joints: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle, left_wrist_rotate,
         right_waist, right_shoulder, right_elbow, right_forearm_roll, right_wrist_angle, right_wrist_rotate]
joint_units: radians
gripper:
  names: [left_gripper, right_gripper]
  # ACT's PUPPET_GRIPPER_POSITION_NORMALIZE_FN: 0 closed .. 1 open
  units: "0..1"
  open: 1.0
  closed: 0.0
conventions:
  action: absolute
  gripper_action: absolute   # normalised like the state: 1 open, 0 closed (not `unit`, which is 0 open)
  image_orientation: upright
