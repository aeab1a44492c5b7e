# The demo: `wp-data demo` runs this file (`--quick` uses the quick preset); so does
# `wp-data run pipelines/demo.yaml [--preset quick] [--set name=value]`.
# Every stage calls a library function with keyword arguments (`call`, `args`); a stage
# whose call, arguments and inputs did not change is skipped.
# `executor: {workers: N}` (or `{engine: ray}`) says where a stage's items run.
# Variables: those below, {out} (the output folder) and {here} (this file's folder);
# "{name}" alone keeps the variable's type (a number, a list).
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
  eval_axes: [none, camera, robot, language, light, background, noise, layout]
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
    call: wp_data.sim.recording.recorder:record
    args:
      task: "{task}"
      episodes: "{episodes}"
      out: "{out}/recordings"
      fmt: mcap
      seed: 0
      image_size: "{image_size}"
      executor: {workers: "{workers}"}
      knobs: {camera_lag_ms: {agentview: 35, wrist: 5}, camera_jitter_ms: 3, drop_rate: 0.03, clock_offset_ms: 40}
    outputs: ["{out}/recordings/truth.json"]
    clean: ["{out}/recordings"]
  - name: record_corrupt          # one more recording, then cut short: ingest must quarantine it
    call: wp_data.sim.recording.recorder:record
    args: {task: "{task}", episodes: 1, out: "{out}/recordings_corrupt", fmt: mcap, seed: 999, image_size: "{image_size}"}
    outputs: ["{out}/recordings_corrupt/truth.json"]
    clean: ["{out}/recordings_corrupt"]
  - name: corrupt
    call: wp_data.examples.demo:truncate
    args: {file: "{out}/recordings_corrupt/episode_0000.mcap", keep_fraction: 0.5}
  - name: validate_recordings     # raw-stream checks: sync, drops, clock offsets
    call: wp_data.validate.run:validate_to_files
    args:
      target: "{out}/recordings"
      profile: "{here}/sim_mcap.yaml"
      json: "{out}/validation/recordings.json"
      html: "{out}/validation/recordings.html"
      horizon: "{horizon}"
      progress: false
    outputs: ["{out}/validation/recordings.json"]
  - name: ingest
    call: wp_data.ingest.run:ingest
    args:
      sources: ["{out}/recordings", "{out}/recordings_corrupt"]
      profile_path: "{here}/sim_mcap.yaml"
      out: "{out}/dataset"
      executor: {workers: "{workers}"}
    outputs: ["{out}/dataset/meta/info.json"]
  - name: validate_dataset
    call: wp_data.validate.run:validate_to_files
    args:
      target: "{out}/dataset"
      profile: "{here}/sim_mcap.yaml"
      json: "{out}/validation/dataset.json"
      html: "{out}/validation/dataset.html"
      horizon: "{horizon}"
      progress: false
    outputs: ["{out}/validation/dataset.json"]
  - name: record_wam_corpus       # the stand-in for video pretraining: broader scenes than the policy sees
    call: wp_data.sim.recording.recorder:record
    args:
      task: "{task}"
      episodes: "{wam_episodes}"
      out: "{out}/wam_recordings"
      fmt: mcap
      seed: 1000
      image_size: "{image_size}"
      executor: {workers: "{workers}"}
      knobs: {randomize: [camera, light, background]}
    outputs: ["{out}/wam_recordings/truth.json"]
    clean: ["{out}/wam_recordings"]
  - name: ingest_wam_corpus
    call: wp_data.ingest.run:ingest
    args: {sources: ["{out}/wam_recordings"], profile_path: "{here}/sim_mcap.yaml", out: "{out}/wam_dataset", executor: {workers: "{workers}"}}
    outputs: ["{out}/wam_dataset/meta/info.json"]
  - name: wam_train
    call: wp_data.wam.training:train
    args:
      datasets: ["{out}/dataset", "{out}/wam_dataset"]
      out: "{out}/wam"
      cfg: {image_size: "{image_size}"}
      opts: {steps: "{wam_steps}"}
    outputs: ["{out}/wam/heldout.json"]
  - name: precompute
    call: wp_data.cache.precompute:precompute
    args: {dataset: "{out}/dataset", wam_source: "{out}/wam", out: "{out}/prior_cache"}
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
  - name: train_priors
    call: wp_data.train.loop:train_recipe
    args:
      recipe: "{here}/../train/tiny_cpu.yaml"
      out: "{out}/runs/priors"
      overrides: ["data.dataset={out}/dataset", "data.cache={out}/prior_cache", "data.shards={out}/shards",
                  "data.horizon={horizon}", "data.image_size={image_size}", "train.steps={train_steps}",
                  "model.priors=both"]
    outputs: ["{out}/runs/priors/checkpoints/latest.json"]
  - name: train_no_priors
    call: wp_data.train.loop:train_recipe
    args:
      recipe: "{here}/../train/tiny_cpu.yaml"
      out: "{out}/runs/no_priors"
      overrides: ["data.dataset={out}/dataset", "data.cache={out}/prior_cache", "data.shards={out}/shards",
                  "data.horizon={horizon}", "data.image_size={image_size}", "train.steps={train_steps}",
                  "model.priors=none"]
    outputs: ["{out}/runs/no_priors/checkpoints/latest.json"]
  - name: eval_priors
    call: wp_data.sim.evaluation.evaluate:evaluate
    args:
      policy: "{out}/runs/priors"
      wam: "{out}/wam"
      tasks: ["{task}"]
      axes: "{eval_axes}"
      levels: "{eval_levels}"
      episodes: "{eval_episodes}"
      horizon: "{eval_horizon}"
      out: "{out}/eval/priors"
      executor: {workers: "{workers}"}
      videos: 1
      image_size: "{image_size}"
    outputs: ["{out}/eval/priors/results.json"]
  - name: eval_no_priors
    call: wp_data.sim.evaluation.evaluate:evaluate
    args:
      policy: "{out}/runs/no_priors"
      tasks: ["{task}"]
      axes: "{eval_axes}"
      levels: "{eval_levels}"
      episodes: "{eval_episodes}"
      horizon: "{eval_horizon}"
      out: "{out}/eval/no_priors"
      executor: {workers: "{workers}"}
      videos: 1
      image_size: "{image_size}"
    outputs: ["{out}/eval/no_priors/results.json"]
  - name: summary
    call: wp_data.examples.demo_report:write_summary
    args:
      out: "{out}"
      stages: "{out}/.pipeline/last_run.json"
      truth: "{out}/recordings/truth.json"
      recordings_report: "{out}/validation/recordings.json"
      ingest_report: "{out}/dataset/ingest_report.json"
      dataset_report: "{out}/validation/dataset.json"
      wam: "{out}/wam"
      runs: {priors: "{out}/runs/priors", no_priors: "{out}/runs/no_priors"}
      evals: {"with priors": "{out}/eval/priors", "without priors": "{out}/eval/no_priors"}
    outputs: ["{out}/summary.md"]
