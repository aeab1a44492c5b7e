# The LIBERO demo recipe (pipelines/libero_demo.yaml): the multi-task, language-conditioned
# policy on scripted libero_object demos, tiny for 2 CPU cores: 64 px, K=8, the dataset's
# cameras (both of LIBERO's). threads: 1 as in tiny_cpu.yaml (a shared 2-core box).
# Paths are overridden by the pipeline (data.dataset=..., data.cache=..., data.shards=...).
version: 1
data:
  dataset: libero_demo_out/dataset
  cache: libero_demo_out/prior_cache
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
