# A lab's own teleop recordings -> validated dataset -> prior cache -> policy -> eval.
# Edit the vars, then: wp-data run pipelines/teleop_mcap.yaml --out runs/my_rig
#   (override any var on the command line: --set recordings=/data/session_02)
# Each stage calls a library function with keyword arguments (`call`, `args`).
name: teleop_mcap
description: ROS 2 / MCAP teleop recordings of a Panda-style rig through the whole World Pilot data loop
out: runs/teleop
vars:
  recordings: /data/teleop/recordings          # a folder of .mcap files / ROS 2 bag folders / .bag files
  profile: "{here}/teleop_ros2_panda.yaml"      # which topic is which camera, state, gripper, action
  wam: ws://127.0.0.1:8100                      # a Cosmos Policy / World Pilot server, or a tiny-WAM folder
  recipe: "{here}/../train/tiny_cpu.yaml"
  image_size: 224
  horizon: 10
  eval_task: lift
  eval_axes: [none, camera, light, background, noise]
  workers: 2
stages:
  - name: validate_recordings
    call: wp_data.validate.run:validate_to_files
    args:
      target: "{recordings}"
      profile: "{profile}"
      json: "{out}/validation/recordings.json"
      html: "{out}/validation/recordings.html"
      horizon: "{horizon}"
    inputs: ["{recordings}"]
    outputs: ["{out}/validation/recordings.json"]
  - name: ingest
    call: wp_data.ingest.run:ingest
    args: {sources: ["{recordings}"], profile_path: "{profile}", out: "{out}/dataset", executor: {workers: "{workers}"}}
    inputs: ["{recordings}"]
    outputs: ["{out}/dataset/meta/info.json"]
  - name: validate_dataset          # the gate: an error-level finding stops the pipeline here
    call: wp_data.validate.run:validate_to_files
    args:
      target: "{out}/dataset"
      profile: "{profile}"
      json: "{out}/validation/dataset.json"
      html: "{out}/validation/dataset.html"
      horizon: "{horizon}"
      fail_on: error
    outputs: ["{out}/validation/dataset.json"]
  - name: precompute
    call: wp_data.cache.precompute:precompute
    args: {dataset: "{out}/dataset", wam_source: "{wam}", out: "{out}/prior_cache", opts: {batch_size: 32}}
    outputs: ["{out}/prior_cache/manifest.json"]
  - name: shards
    call: wp_data.shards:build_shards
    args:
      dataset: "{out}/dataset"
      cache: "{out}/prior_cache"
      out: "{out}/shards"
      image_size: "{image_size}"
      horizon: "{horizon}"
    outputs: ["{out}/shards/manifest.json"]
  - name: train
    call: wp_data.train.loop:train_recipe
    args:
      recipe: "{recipe}"
      out: "{out}/policy"
      overrides: ["data.dataset={out}/dataset", "data.cache={out}/prior_cache", "data.shards={out}/shards",
                  "data.horizon={horizon}", "data.image_size={image_size}"]
    outputs: ["{out}/policy/checkpoints/latest.json"]
  - name: eval
    call: wp_data.sim.evaluation.evaluate:evaluate
    args:
      policy: "{out}/policy"
      wam: "{wam}"
      tasks: ["{eval_task}"]
      axes: "{eval_axes}"
      levels: 1-5
      episodes: 10
      out: "{out}/eval"
      executor: {workers: "{workers}"}
    outputs: ["{out}/eval/results.json"]
