# World Pilot's steering attached to LeRobot's pi0.5 (wp_data/train/steered_pi05.py): latent
# steering on the PaliGemma prefix [images][words], the WAM trajectory prior as one token before
# the action expert's suffix, condition dropout 0.3 with learned null tokens. It starts from the
# pretrained pi0.5 policy (its config is the whole architecture: Gemma 2B + SigLIP so400m + a
# Gemma 300M expert, 224 px, state/action padded to 32) and LeRobot's pi0.5 fine-tuning settings
# (the VLM trained too, lr 2.5e-5, weight decay 0.01, grad clip 1.0, 10 Euler steps, chunk 50).
# Download once, where the run may reach the Hub (PaliGemma is gated: accept its licence first):
#   hf download lerobot/pi05_base
#   hf download google/paligemma-3b-pt-224 --include 'tokenizer*' special_tokens_map.json added_tokens.json
# Then, shards built:
#   torchrun --nproc_per_node 8 -m wp_data.train.loop --recipe train/libero_worldpilot_pi05.yaml \
#       --out runs/libero-pi05 data.shards=SHARDS
# Each checkpoint holds RUN/checkpoints/step_N/pretrained_model, a LeRobot pretrained-policy
# folder (PI05Policy.from_pretrained loads its base). GPU memory and speed are not measured here.
version: 1
data:
  image_size: 224
  horizon: 50
  rows_per_shard: 1024
  val_episodes: 0
  normalization: {mode: minmax}   # pi0.5 writes the state into its prompt as bins of [-1, 1]
model:
  vla: pi05
  vla_init: hf:lerobot/pi05_base
  backbone: hf:google/paligemma-3b-pt-224    # the tokenizer only
  vlm_train: full                 # `frozen`: pi0.5's train_expert_only
  vlm_dtype: bfloat16
  vlm_gradient_checkpointing: true
  n_heads: 8                      # latent steering's attention heads (they divide the VLM's width, 2048)
  prior_hidden: 512
  trajectory_align: truncate
  priors: both
  condition_dropout: 0.3
  dropout_mode: sample
  inference_steps: 10
train:
  steps: 30000
  batch_size: 4
  lr: 2.5e-5
  min_lr: 2.5e-6
  warmup_steps: 1000
  betas: [0.9, 0.95]
  weight_decay: 0.01
  grad_clip: 1.0
  ema_decay: null
  amp: true
  seed: 42
  noise_draws: 1
  log_every: 50
  ckpt_every: 5000
  eval_every: 0
  num_workers: 8
