# The demo recipe: a few minutes on 2 CPU cores, 64 px images, K=8.
# threads: 1 because on a shared 2-core box one intra-op thread is several times faster
# than two fighting other processes (measured); raise it on a dedicated machine.
# A recipe names no data (no output of another run): pass it, relative to where you run
# `wp-data train`, e.g.
#   wp-data train --recipe train/tiny_cpu.yaml data.dataset=out/ds data.cache=out/cache data.shards=out/shards --out runs/tiny
# (data.cache is not needed with model.priors=none; data.shards, when built, carries everything).
# It names no robot: the views are the shards' cameras (data.views: [a, b] picks some), the
# dims and which of them stay unscaled come from the data (docs/train.md, Shards).
version: 1
data:
  image_size: 64
  horizon: 8
  val_episodes: 2
  normalization: {mode: minmax}
model:
  d_model: 64
  n_heads: 4
  backbone_layers: 2
  head_layers: 2
  conv_channels: [16, 32, 64]
  future_queries: 4
  prior_hidden: 512
  trajectory_align: truncate
  priors: both
  condition_dropout: 0.3
  dropout_mode: sample
  inference_steps: 4
train:
  steps: 1200
  batch_size: 32
  lr: 1.0e-3
  min_lr: 1.0e-5
  warmup_steps: 100
  betas: [0.9, 0.95]
  weight_decay: 0.01
  grad_clip: 1.0
  ema_decay: null
  seed: 0
  noise_draws: 4
  log_every: 25
  ckpt_every: 500
  eval_every: 0
  num_workers: 0
  threads: 1
