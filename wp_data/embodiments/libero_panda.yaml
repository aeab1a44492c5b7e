# The Panda in LIBERO's scenes (LIBERO, LIBERO-PRO, LIBERO-Plus: wp_data/sim/envs/libero_env.py):
# frames rotated 180 degrees from the raw render (the public LeRobot LIBERO layout), its cameras
# also under that layout's names, LIBERO's 10 settling steps with the wait action, openpi's keys
# and Cosmos's LIBERO proprio (gripper qpos 2, eef xyz, eef quaternion).
robot_type: panda
description: Franka Panda (7 joints), parallel gripper, as LIBERO builds and renders it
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
  image_flip: rotate_180
  wait_action: [0, 0, 0, 0, 0, 0, -1]
  arm_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  finger_joints: [panda_finger_joint1, panda_finger_joint2]
  base_frame: panda_link0
  hand_frame: panda_hand
  aliases: {image: agentview, wrist_image: wrist}   # the public LeRobot LIBERO layout's names
  wam_views: {wrist: wrist, primary: agentview}   # Cosmos's view order
  wam_proprio: {name: libero_8_to_9, gripper: [6, 8], eef_pos: [0, 3], eef_axis_angle: [3, 6]}
  openpi_keys: {agentview: observation/image, image: observation/image, wrist: observation/wrist_image, wrist_image: observation/wrist_image}
  hdf5_cameras: {agentview_rgb: agentview, eye_in_hand_rgb: wrist}
