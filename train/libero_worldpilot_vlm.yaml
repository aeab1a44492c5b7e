# World Pilot on LIBERO with a pretrained VLM backbone, as the reference has: SmolVLM2-256M
# (SmolVLA's VLM, Idefics3 architecture) with LoRA adapters, weights in bf16. The rest is
# train/libero_worldpilot.yaml. Download the weights once, where the run may reach the Hub:
#   hf download HuggingFaceTB/SmolVLM2-256M-Video-Instruct
# (the run records the commit it resolved to; pin one with hf:REPO@REVISION). Then, shards built:
#   torchrun --nproc_per_node 8 -m wp_data.train.loop --recipe train/libero_worldpilot_vlm.yaml \
#       --out runs/libero-vlm data.shards=SHARDS
# Another VLM: model.backbone=hf:Qwen/Qwen2.5-VL-3B-Instruct, hf:google/paligemma2-3b-pt-224
# or a local folder (docs/train.md, VLM backbones). GPU memory and speed are not measured here.
version: 1
data:
  image_size: 224
  horizon: 10
  rows_per_shard: 1024
  val_episodes: 0
  normalization: {mode: minmax}
model:
  backbone: hf:HuggingFaceTB/SmolVLM2-256M-Video-Instruct
  vlm_train: lora
  vlm_lora_rank: 16
  vlm_dtype: bfloat16
  vlm_layer: -1
  vlm_gradient_checkpointing: true
  d_model: 512
  n_heads: 8
  backbone_layers: 6          # the conv backbone's; unused with a VLM
  head_layers: 6
  future_queries: 8
  prior_hidden: 512
  trajectory_align: truncate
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
  ema_decay: null             # an EMA would hold a second copy of the VLM
  amp: true
  seed: 42
  noise_draws: 4
  log_every: 50
  ckpt_every: 5000
  eval_every: 0
  num_workers: 8
