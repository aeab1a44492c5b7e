# SO-100 follower arm as lerobot-record writes it (lerobot 0.6.1, lerobot/robots/so_follower).
robot_type: so100_follower
description: SO-100 arm (5 joints + gripper), Feetech STS3215 servos
arms: 1
# names in observation.state and action, in order (SOFollower._motors_ft)
joints: [shoulder_pan.pos, shoulder_lift.pos, elbow_flex.pos, wrist_flex.pos, wrist_roll.pos]
# SOFollowerRobotConfig.use_degrees defaults to true: MotorNormMode.DEGREES for the body
joint_units: degrees
gripper:
  names: [gripper.pos]
  # MotorNormMode.RANGE_0_100: the calibrated range mapped onto 0..100; lerobot's
  # GripperVelocityToJoint says "SO100 sign (joint position increases on close)"
  units: "0..100"
  open: 0.0
  closed: 100.0
conventions:
  action: absolute           # the leader arm's positions: joint targets for the follower
  gripper_action: absolute   # the gripper's target position, in the state's 0..100
  image_orientation: upright
