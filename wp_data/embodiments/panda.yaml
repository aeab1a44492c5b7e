# Franka Panda as robosuite records it (the robot_type our LIBERO and sim pipelines write): the
# state's finger joint qpos, metres; 7-D delta end-effector actions, gripper -1 open / +1 close.
# `sim` is the embedded robosuite suite's Panda (wp_data/sim/envs/tasks.py); LIBERO's is libero_panda.yaml.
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
sim:
  robosuite_robot: Panda
  controller: OSC_POSE          # 7-D delta end-effector input in [-1, 1]
  control_hz: 20
  state_names: [eef_x, eef_y, eef_z, eef_ax, eef_ay, eef_az, gripper_q1, gripper_q2]
  action_names: [dx, dy, dz, droll, dpitch, dyaw, gripper]
  cameras: {agentview: agentview, wrist: robot0_eye_in_hand}
  scene_camera: agentview
  image_flip: rows            # OpenGL rows flipped: robosuite's "opencv" convention
  wait_action: [0, 0, 0, 0, 0, 0, -1]
  arm_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  finger_joints: [panda_finger_joint1, panda_finger_joint2]
  base_frame: panda_link0
  hand_frame: panda_hand
  wam_views: {wrist: wrist, primary: agentview}   # Cosmos's view order
  openpi_keys: {agentview: observation/image, wrist: observation/wrist_image}
