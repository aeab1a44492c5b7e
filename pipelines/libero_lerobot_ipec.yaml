# A LeRobot LIBERO dataset (e.g. IPEC-COMMUNITY libero_*_no_noops_1.0.0_lerobot, v2.x or v3.0)
# re-emitted as v3.0 in the IPEC layout. Without --profile, ingest passes every feature through.
# Usage: wp-data ingest IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot --profile pipelines/libero_lerobot_ipec.yaml --out data/libero_10
format: lerobot
robot_type: panda
features:
  observation.images.image: {key: observation.images.image, kind: image}
  observation.images.wrist_image: {key: observation.images.wrist_image, kind: image}
  observation.state: {key: observation.state}     # 8: eef pos, axis-angle, gripper qpos
  action: {key: action}                           # 7: delta pose + gripper
filters:
  noops: {enabled: false}
video: true
conventions: {action: delta, gripper_action: signed, image_orientation: upright}
