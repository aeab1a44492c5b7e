# Franka Panda as LIBERO / robosuite record it (the robot_type our LIBERO and sim pipelines write):
# the state's finger joint qpos, metres; 7-D delta end-effector actions, gripper -1 open / +1 close.
robot_type: panda
description: Franka Panda (7 joints), parallel gripper, LIBERO / robosuite layout
arms: 1
joints: []
joint_units: "end-effector pose (LIBERO state: xyz, axis-angle)"
gripper:
  names: [gripper_left, gripper_q1]   # the left finger's qpos in the state (LIBERO HDF5, our simulator)
  command_names: [gripper]        # the action's last entry
  units: metres
  open: 0.04
  closed: 0.0
conventions:
  action: delta
  gripper_action: signed
  image_orientation: upright
