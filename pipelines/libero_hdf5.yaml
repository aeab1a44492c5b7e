# LIBERO HDF5 demo files (LIBERO's scripts/create_dataset.py) -> the IPEC / OpenVLA LeRobot layout.
# Usage: wp-data ingest 'libero_10/*.hdf5' --profile pipelines/libero_hdf5.yaml --out data/libero_10
format: hdf5
fps: 20                      # LIBERO's control rate (HDF5 files do not store it)
robot_type: panda
task: {from_attrs: true}     # problem_info.language_instruction, else the file name
features:
  observation.images.image: {key: obs/agentview_rgb, kind: image, flip: auto}       # auto: by macros_image_convention
  observation.images.wrist_image: {key: obs/eye_in_hand_rgb, kind: image, flip: auto}
  observation.state:
    key: [obs/ee_states, obs/gripper_states]     # eef pos (3) + axis-angle (3) + gripper qpos (2)
    names: [x, y, z, axis_angle1, axis_angle2, axis_angle3, gripper_left, gripper_right]
  action:
    key: actions
    names: [x, y, z, roll, pitch, yaw, gripper]
filters:
  noops: {enabled: true, threshold: 1.0e-4, arm_dims: 6, gripper_dim: -1}   # LIBERO "no_noops"
  idle_trim: {enabled: false}
video: true
conventions: {action: delta, gripper_action: signed, image_orientation: upright}
