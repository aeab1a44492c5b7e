# The demo: `wp-data demo` runs this file (`--quick` uses the quick preset); so does
# `wp-data run pipelines/demo.yaml [--preset quick] [--set name=value]`.
# Every stage is a wp-data command; a stage whose command and inputs did not change is skipped.
# Variables: those below, {out} (the output folder) and {here} (this file's folder).
name: demo
description: MuJoCo demos as MCAP -> validate -> ingest -> tiny WAM -> prior cache -> shards -> policy with/without priors -> closed-loop eval
out: demo_out
vars:
  task: lift
  episodes: 20            # policy demos (scripted expert, MCAP with realistic timing)
  wam_episodes: 20        # extra randomised demos for the WAM only (camera, light, background)
  image_size: 64
  horizon: 8              # policy chunk K
  wam_steps: 800
  train_steps: 1000
  eval_episodes: 12       # per (axis, level)
  eval_levels: "3"
  eval_axes: none,camera,robot,language,light,background,noise,layout
  eval_horizon: 50        # steps per episode (lift's own horizon is 80; the expert needs ~32)
  workers: 2
presets:
  quick:
    episodes: 4
    wam_episodes: 2
    wam_steps: 60
    train_steps: 40
    eval_episodes: 1
    eval_levels: "5"
    eval_horizon: 40
stages:
  - name: record
    run: >-
      sim record --task {task} --episodes {episodes} --out {out}/recordings --format mcap --seed 0
      --image-size {image_size} --workers {workers}
      --camera-lag-ms agentview=35,wrist=5 --camera-jitter-ms 3 --drop-rate 0.03 --clock-offset-ms 40
    outputs: ["{out}/recordings/truth.json"]
    clean: ["{out}/recordings"]
  - name: record_corrupt          # one more recording, then cut short: ingest must quarantine it
    run: sim record --task {task} --episodes 1 --out {out}/recordings_corrupt --format mcap --seed 999 --image-size {image_size}
    outputs: ["{out}/recordings_corrupt/truth.json"]
    clean: ["{out}/recordings_corrupt"]
  - name: corrupt
    truncate: {file: "{out}/recordings_corrupt/episode_0000.mcap", keep_fraction: 0.5}
  - name: validate_recordings     # raw-stream checks: sync, drops, clock offsets
    run: >-
      validate {out}/recordings --profile {here}/sim_mcap.yaml --json {out}/validation/recordings.json
      --html {out}/validation/recordings.html --horizon {horizon} --no-progress
    ok_exit: [0, 1]
    outputs: ["{out}/validation/recordings.json"]
  - name: ingest
    run: ingest {out}/recordings {out}/recordings_corrupt --profile {here}/sim_mcap.yaml --out {out}/dataset --workers {workers}
    outputs: ["{out}/dataset/meta/info.json"]
  - name: validate_dataset
    run: >-
      validate {out}/dataset --profile {here}/sim_mcap.yaml --json {out}/validation/dataset.json
      --html {out}/validation/dataset.html --horizon {horizon} --no-progress
    ok_exit: [0, 1]
    outputs: ["{out}/validation/dataset.json"]
  - name: record_wam_corpus       # the stand-in for video pretraining: broader scenes than the policy sees
    run: >-
      sim record --task {task} --episodes {wam_episodes} --out {out}/wam_recordings --format mcap --seed 1000
      --image-size {image_size} --workers {workers} --randomize camera,light,background
    outputs: ["{out}/wam_recordings/truth.json"]
    clean: ["{out}/wam_recordings"]
  - name: ingest_wam_corpus
    run: ingest {out}/wam_recordings --profile {here}/sim_mcap.yaml --out {out}/wam_dataset --workers {workers}
    outputs: ["{out}/wam_dataset/meta/info.json"]
  - name: wam_train
    run: wam train {out}/dataset {out}/wam_dataset --out {out}/wam --steps {wam_steps} --image-size {image_size}
    outputs: ["{out}/wam/heldout.json"]
  - name: precompute
    run: precompute {out}/dataset --wam {out}/wam --out {out}/prior_cache --workers 1
    outputs: ["{out}/prior_cache/manifest.json"]
  - name: shards
    run: shards build {out}/dataset --cache {out}/prior_cache --out {out}/shards --image-size {image_size} --horizon {horizon}
    outputs: ["{out}/shards/manifest.json"]
  - name: train_priors
    run: >-
      train --recipe {here}/../train/tiny_cpu.yaml --out {out}/runs/priors data.dataset={out}/dataset
      data.cache={out}/prior_cache data.shards={out}/shards data.horizon={horizon} data.image_size={image_size}
      train.steps={train_steps} model.priors=both
    outputs: ["{out}/runs/priors/checkpoints/latest.json"]
  - name: train_no_priors
    run: >-
      train --recipe {here}/../train/tiny_cpu.yaml --out {out}/runs/no_priors data.dataset={out}/dataset
      data.cache={out}/prior_cache data.shards={out}/shards data.horizon={horizon} data.image_size={image_size}
      train.steps={train_steps} model.priors=none
    outputs: ["{out}/runs/no_priors/checkpoints/latest.json"]
  - name: eval_priors
    run: >-
      eval --policy {out}/runs/priors --wam {out}/wam --tasks {task} --axes {eval_axes} --levels {eval_levels}
      --episodes {eval_episodes} --horizon {eval_horizon} --out {out}/eval/priors --workers {workers} --video 1 --image-size {image_size}
    outputs: ["{out}/eval/priors/results.json"]
  - name: eval_no_priors
    run: >-
      eval --policy {out}/runs/no_priors --tasks {task} --axes {eval_axes} --levels {eval_levels}
      --episodes {eval_episodes} --horizon {eval_horizon} --out {out}/eval/no_priors --workers {workers} --video 1 --image-size {image_size}
    outputs: ["{out}/eval/no_priors/results.json"]
  - name: summary
    run: summarize {out}
    outputs: ["{out}/summary.md"]
