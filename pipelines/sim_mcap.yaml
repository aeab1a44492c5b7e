# Recording profile for `wp-data sim record` (MCAP, ROS 1 .bag or ROS 2 bag folders alike):
#   wp-data sim record --task lift --episodes 10 --out rec/lift --format mcap
#   wp-data ingest rec/lift --profile pipelines/sim_mcap.yaml --out data/sim_lift
# One recording per episode. State: eef xyz + axis-angle from /eef_state (6) and the two
# finger joints from /gripper/joint_states (raw, robosuite signs) = LIBERO's 8-D state.
# Action: the teleop twist in OSC controller units (6) + the gripper width command mapped
# to -1 open / +1 close = LIBERO's 7-D action. Images are upright (the sim flips them).
format: auto
fps: 20
robot_type: panda
episodes: {split: per_file}
task: {topic: /task}
cameras:
  - {name: agentview, topic: /cam_agentview/image_raw/compressed, clock: header}
  - {name: wrist, topic: /cam_wrist/image_raw/compressed, clock: header}
state:
  - {topic: /eef_state, field: data, clock: log}
gripper: {topic: /gripper/joint_states, field: position, open: 0.04, closed: 0.0,
          normalize: none, clock: header}
action: {from: command, topic: /teleop/twist, type: twist, gripper_topic: /teleop/gripper,
         gripper_field: data, clock: header}
align:
  reference: agentview
  policy: nearest
  tolerance_ms: 60          # one dropped 20 Hz frame still finds a neighbour (50 ms); a longer gap quarantines the episode
conventions: {action: delta, gripper_action: signed, image_orientation: upright}
# the finger joints are appended raw: validate the gripper on finger 1 (finger 2 is its
# mirror, negative by the MuJoCo model's convention, like LIBERO's gripper_states)
validate:
  GRIPPER_RANGE: {state_dim: -2}
  GRIPPER_POLARITY: {state_dim: -2}
  GRIPPER_INERT: {state_dim: -2}
  GRIPPER_CHATTER: {state_dim: -2}
  GRIPPER_LAG: {state_dim: -2}
  GRIPPER_NOT_NORMALIZED: {state_dim: -2}
