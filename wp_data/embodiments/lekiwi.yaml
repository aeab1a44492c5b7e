# LeKiwi: an SO arm on a three-wheel base (lerobot 0.6.1, lerobot/robots/lekiwi); the state
# and action end with the base's x.vel, y.vel (m/s) and theta.vel (deg/s).
robot_type: lekiwi
description: SO arm (5 joints + gripper) on an omnidirectional base
arms: 1
joints: [arm_shoulder_pan.pos, arm_shoulder_lift.pos, arm_elbow_flex.pos, arm_wrist_flex.pos,
         arm_wrist_roll.pos]
joint_units: degrees
gripper:
  names: [arm_gripper.pos]
  units: "0..100"
  open: 0.0
  closed: 100.0
conventions:
  action: absolute
  gripper_action: absolute
  image_orientation: upright
