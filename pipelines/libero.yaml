# LIBERO (HDF5 demo files or a LeRobot LIBERO set) -> LeRobot v3.0 -> Cosmos prior cache -> World Pilot policy.
# Edit the vars, then: wp-data run pipelines/libero.yaml --out runs/libero_10
# Each stage calls a library function with keyword arguments (`call`, `args`).
# The reference recipe wants a GPU: torchrun --nproc_per_node 8 -m wp_data.train.loop ... (see README).
name: libero
description: LIBERO data through ingest, validation, a Cosmos Policy prior cache and World Pilot training
out: runs/libero
vars:
  source: "/data/libero/libero_10/*.hdf5"        # or a LeRobot repo id in the local HF cache
  profile: "{here}/libero_hdf5.yaml"            # or {here}/libero_lerobot_ipec.yaml
  wam: ws://127.0.0.1:8100                      # Cosmos Policy server (the World Pilot advisor)
  split: libero_10_no_noops_1.0.0_lerobot       # the World Pilot cache split name, for export
  recipe: "{here}/../train/libero_worldpilot.yaml"
  workers: 2
stages:
  - name: ingest
    call: wp_data.ingest.run:ingest
    args: {sources: ["{source}"], profile_path: "{profile}", out: "{out}/dataset", executor: {workers: "{workers}"}}
    outputs: ["{out}/dataset/meta/info.json"]
  - name: validate
    call: wp_data.validate.run:validate_to_files
    args:
      target: "{out}/dataset"
      profile: "{profile}"
      json: "{out}/validation/dataset.json"
      html: "{out}/validation/dataset.html"
      horizon: 10
    outputs: ["{out}/validation/dataset.json"]
  - name: precompute
    call: wp_data.cache.precompute:precompute
    args:
      dataset: "{out}/dataset"
      wam_source: "{wam}"
      out: "{out}/prior_cache"
      opts: {batch_size: 16, views: {primary: observation.images.image, wrist: observation.images.wrist_image}}
    outputs: ["{out}/prior_cache/manifest.json"]
  - name: export_worldpilot_cache     # the per-episode .npz layout the World Pilot trainer reads
    call: wp_data.cache.worldpilot_npz:export_npz
    args: {cache_path: "{out}/prior_cache", out: "{out}/cosmos_cache", split: "{split}"}
    outputs: ["{out}/cosmos_cache/{split}"]
  - name: train
    call: wp_data.train.loop:train_recipe
    args: {recipe: "{recipe}", out: "{out}/policy", overrides: ["data.dataset={out}/dataset", "data.cache={out}/prior_cache"]}
    outputs: ["{out}/policy/checkpoints/latest.json"]
