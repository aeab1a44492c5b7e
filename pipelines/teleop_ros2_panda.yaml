# Recording profile: a ROS 2 Panda-style teleop rig (wp-data ingest/inspect --profile).
# Two cameras (the front JPEG CompressedImage as agentview, the role name the recipes and the
# simulator use; wrist raw Image), 7 arm joints on
# /joint_states, the Franka hand on /gripper/joint_states, SpaceMouse-style twist commands
# on /teleop/twist and a gripper width command on /teleop/gripper (std_msgs/Float64).
format: auto
fps: 20
robot_type: panda
episodes: {split: marker, topic: /episode_event, start: start, stop: stop}
task: {topic: /task}
cameras:
  - {name: agentview, topic: /cam_front/image_raw/compressed, clock: header, resize: [224, 224]}
  - {name: wrist, topic: /cam_wrist/image_raw, clock: header, resize: [224, 224]}
state:
  - topic: /joint_states
    field: position
    names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
    clock: header
gripper: {topic: /gripper/joint_states, field: position, index: 0, open: 0.04, closed: 0.0,
          normalize: unit, clock: header}
action: {from: command, topic: /teleop/twist, type: twist, gripper_topic: /teleop/gripper,
         gripper_field: data, clock: header}
align:
  reference: agentview
  policy: nearest
  tolerance_ms: 50
  overrides:
    # the gripper width command comes at 10 Hz without a header: hold the latest one
    action.gripper: {policy: hold, tolerance_ms: 150}
conventions: {action: delta, gripper_action: signed, image_orientation: upright}
validate:
  # the state is joint space and the action a Cartesian twist: the action/state comparisons
  # do not apply
  ACTION_STATE_DIVERGENCE: {enabled: false}
  ACTION_DELTA_ABSOLUTE: {enabled: false}
  # smoothness of the arm: the 7 joints (the gripper width is appended last)
  SMOOTHNESS_LOW: {state_dims: "0,1,2,3,4,5,6"}
  # Franka Panda joint limits (rad, panda_joint1..7, the robot's datasheet); the gripper
  # width the aligner appends last has no entry
  JOINT_LIMIT_SATURATION:
    lower: "-2.8973,-1.7628,-2.8973,-3.0718,-2.8973,-0.0175,-2.8973"
    upper: "2.8973,1.7628,2.8973,-0.0698,2.8973,3.7525,2.8973"
    margin: 0.05
    max_share: 0.1
