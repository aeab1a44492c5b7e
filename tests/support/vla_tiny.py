"""Tiny pretrained LeRobot VLAs, saved in LeRobot's pretrained-policy layout, the way
`lerobot/smolvla_base` comes from the Hub (config.json + model.safetensors).

`tiny_smolvla(folder, vlm)` builds a SmolVLAPolicy from SmolVLA's own config classes over a tiny
SmolVLM folder (tests/support/vlm_tiny.py): its first 2 VLM layers, a 1-layer expert, state and
action padded to 12 and 10 dims, other camera names than our shards'. Random weights, seeded,
then `save_pretrained`: a stand-in for a policy someone else trained.
"""
from __future__ import annotations

from pathlib import Path

import torch


def tiny_smolvla(folder: Path, vlm: Path, seed: int = 1) -> Path:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    config = SmolVLAConfig(
        vlm_model_name=str(vlm), load_vlm_weights=False, num_vlm_layers=2, num_expert_layers=1,
        expert_width_multiplier=0.75, max_state_dim=12, max_action_dim=10, chunk_size=6, n_action_steps=6,
        resize_imgs_with_padding=(32, 32), device="cpu",
        input_features={"observation.images.camera1": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                        "observation.images.camera2": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (6,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))})
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(config)
    with torch.no_grad():   # no weight left at a fresh init's value (norms' ones, zero biases): a load shows in each
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    policy.save_pretrained(folder)
    return Path(folder)
