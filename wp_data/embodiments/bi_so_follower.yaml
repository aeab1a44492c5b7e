# Two SO arms as one robot (lerobot 0.6.1, lerobot/robots/bi_so_follower): each arm's names
# prefixed left_ / right_, 12-D.
robot_type: bi_so_follower
description: bimanual SO-100/SO-101 (2 x 5 joints + 2 grippers)
arms: 2
joints: [left_shoulder_pan.pos, left_shoulder_lift.pos, left_elbow_flex.pos, left_wrist_flex.pos,
         left_wrist_roll.pos, right_shoulder_pan.pos, right_shoulder_lift.pos, right_elbow_flex.pos,
         right_wrist_flex.pos, right_wrist_roll.pos]
joint_units: degrees
gripper:
  names: [left_gripper.pos, right_gripper.pos]
  units: "0..100"
  open: 0.0
  closed: 100.0
conventions:
  action: absolute
  gripper_action: absolute
  image_orientation: upright
