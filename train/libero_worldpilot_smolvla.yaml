# World Pilot's steering attached to LeRobot's SmolVLA (wp_data/train/steered_vla.py): latent
# steering on SmolVLA's VLM prefix, the WAM trajectory prior as one token before the action
# expert's suffix, condition dropout 0.3 with learned null tokens. SmolVLA's own sizes: its VLM
# SmolVLM2-500M, the first 16 of its 32 layers (vlm_layer), an expert of 16 layers at 0.75 of the
# VLM's width, 10 Euler steps, one noise draw per sample. Download the VLM once, where the run
# may reach the Hub:  hf download HuggingFaceTB/SmolVLM2-500M-Video-Instruct
# Then, shards built:
#   torchrun --nproc_per_node 8 -m wp_data.train.loop --recipe train/libero_worldpilot_smolvla.yaml \
#       --out runs/libero-smolvla data.shards=SHARDS
# Each checkpoint holds RUN/checkpoints/step_N/pretrained_model, a LeRobot pretrained-policy
# folder (wp-data eval --policy lerobot:DIR). GPU memory and speed are not measured here.
version: 1
data:
  image_size: 256
  horizon: 50
  rows_per_shard: 1024
  val_episodes: 0
  normalization: {mode: meanstd}
model:
  vla: smolvla
  backbone: hf:HuggingFaceTB/SmolVLM2-500M-Video-Instruct
  # vla_init: hf:lerobot/smolvla_base   # start from the pretrained SmolVLA policy (hf download lerobot/smolvla_base);
  #                                       its sizes must equal those below, else the run is refused naming them
  vlm_train: frozen           # SmolVLA's train_expert_only; `full` trains the text model too
  vlm_dtype: bfloat16
  vlm_layer: 16               # SmolVLA's num_vlm_layers
  head_layers: 16             # the action expert's layers (they divide vlm_layer)
  vla_expert_width: 0.75
  n_heads: 8                  # latent steering's attention heads (they divide the VLM's width)
  prior_hidden: 512
  trajectory_align: truncate
  priors: both
  condition_dropout: 0.3
  dropout_mode: sample
  inference_steps: 10
train:
  steps: 30000
  batch_size: 8
  lr: 1.0e-4
  min_lr: 2.5e-6
  warmup_steps: 1000
  betas: [0.9, 0.95]
  weight_decay: 1.0e-10
  grad_clip: 10.0
  ema_decay: null
  amp: true
  seed: 42
  noise_draws: 1
  log_every: 50
  ckpt_every: 5000
  eval_every: 0
  num_workers: 8
