# OMX follower arm as lerobot-record writes it (lerobot 0.6.1, lerobot/robots/omx_follower).
robot_type: omx_follower
description: OMX arm (5 joints + gripper), Dynamixel servos
arms: 1
joints: [shoulder_pan.pos, shoulder_lift.pos, elbow_flex.pos, wrist_flex.pos, wrist_roll.pos]
# OmxFollowerConfig.use_degrees defaults to false: MotorNormMode.RANGE_M100_100 for the body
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
