# Koch v1.1 follower arm as lerobot-record writes it (lerobot 0.6.1, lerobot/robots/koch_follower).
robot_type: koch_follower
description: Koch v1.1 arm (5 joints + gripper), Dynamixel XL430/XL330 servos
arms: 1
joints: [shoulder_pan.pos, shoulder_lift.pos, elbow_flex.pos, wrist_flex.pos, wrist_roll.pos]
# KochFollowerConfig.use_degrees defaults to false: MotorNormMode.RANGE_M100_100 for the body
joint_units: "-100..100"
gripper:
  names: [gripper.pos]
  # RANGE_0_100 as on the SO arms; which end is open follows the calibration (taken as on the SO arms)
  units: "0..100"
  open: 0.0
  closed: 100.0
conventions:
  action: absolute
  gripper_action: absolute
  image_orientation: upright
