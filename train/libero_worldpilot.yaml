# The reference's settings (World Pilot on LIBERO): K=10, 224 px, per-device batch 8,
# 50k steps, AdamW (0.9, 0.95), lr 1e-4 cosine to 1e-6, grad clip 1.0, dropout 0.3.
# Launch on 8 GPUs, once the shards are built
# (wp-data shards build DATASET --cache CACHE --out SHARDS --image-size 224 --horizon 10):
#   torchrun --nproc_per_node 8 -m wp_data.train.loop --recipe train/libero_worldpilot.yaml \
#       --out runs/libero data.shards=SHARDS data.dataset=... data.cache=...
# The reference uses a VLM backbone; ours is the small conv backbone (see wp_data/train/policy.py
# for the extension point). The reference flips one dropout coin per batch: dropout_mode: batch.
version: 1
data:
  image_size: 224
  horizon: 10
  rows_per_shard: 1024
  val_episodes: 0
  normalization: {mode: minmax}
model:
  d_model: 512
  n_heads: 8
  backbone_layers: 6
  head_layers: 6
  conv_channels: [64, 128, 256]
  future_queries: 8
  prior_hidden: 512
  trajectory_align: truncate      # the public code keeps the first 10 of the 16 Cosmos steps
  priors: both
  condition_dropout: 0.3
  dropout_mode: sample
  inference_steps: 4
train:
  steps: 50000
  batch_size: 8
  lr: 1.0e-4
  min_lr: 1.0e-6
  warmup_steps: 1000
  betas: [0.9, 0.95]
  weight_decay: 0.01
  grad_clip: 1.0
  ema_decay: 0.999
  amp: true
  seed: 42
  noise_draws: 4
  log_every: 50
  ckpt_every: 5000
  eval_every: 0
  num_workers: 8
