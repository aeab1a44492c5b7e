"""Tiny pretrained LeRobot VLAs, saved in LeRobot's pretrained-policy layout, the way
`lerobot/smolvla_base` comes from the Hub (config.json + model.safetensors).

`tiny_smolvla(folder, vlm)` builds a SmolVLAPolicy from SmolVLA's own config classes over a tiny
SmolVLM folder (tests/support/vlm_tiny.py): its first 2 VLM layers, a 1-layer expert, state and
action padded to 12 and 10 dims, other camera names than our shards'. Random weights, seeded,
then `save_pretrained`: a stand-in for a policy someone else trained. `tiny_pi05(folder)` does the
same for pi0.5, inside `tiny_pi05_sizes()`, which shrinks LeRobot's pi0.5 sizes (see there).
"""
from __future__ import annotations

from contextlib import contextmanager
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


# ---------------------------------------------------------------- pi0.5, shrunk in the tests only
# LeRobot's PI05Config builds only paligemma/expert variants gemma_300m and gemma_2b, and
# PaliGemmaWithExpertModel fixes SigLIP so400m inside (27 layers, width 1152, MLP 4304, patch 14,
# projection 2048; vocabulary 257152): the smallest pi0.5 has 4.14B parameters. `tiny_pi05_sizes()`
# shrinks exactly three things, for the block it wraps, and nothing else of LeRobot's code:
# - the variant table (`modeling_pi05.get_gemma_config`): both variants 2 layers of 8 heads of 8
#   (LeRobot's joint attention hard-codes 8 heads), widths 64 (VLM) and 32 (expert);
# - the SigLIP config PaliGemmaWithExpertModel builds: 1 layer, width 32, MLP 64, patch 8,
#   projection = the VLM's width;
# - the vocabulary it gives PaliGemma and the expert: 512 words, not 257152 (the three 257152-row
#   tables were 41M of the tiny model's 41.3M parameters and more than a third of the test's time).
PI05_VARIANTS = {"gemma_2b": dict(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8),
                 "gemma_300m": dict(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8)}
PI05_VOCAB = 512
PI05_SIGLIP = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, patch_size=8)
PROMPT_WORDS = ["Task", "State", "Action", ":", ",", ";"] + [str(i) for i in range(-1, 257)]


@contextmanager
def tiny_pi05_sizes():
    """LeRobot's pi0.5 variant table and its SigLIP config shrunk inside the block (see above)."""
    import pytest
    from lerobot.policies.pi05 import modeling_pi05 as pi05
    real_vlm, real_expert = pi05.PaliGemmaForConditionalGenerationWithPiGemma, pi05.PiGemmaForCausalLM

    def small_vlm(config):
        for k, v in PI05_SIGLIP.items():
            setattr(config.vision_config, k, v)
        config.vision_config.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = PI05_VOCAB
        return real_vlm(config=config)

    def small_expert(config):
        config.vocab_size = PI05_VOCAB
        return real_expert(config=config)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pi05, "get_gemma_config", lambda variant: pi05.GemmaConfig(**PI05_VARIANTS[variant]))
        mp.setattr(pi05, "PaliGemmaForConditionalGenerationWithPiGemma", small_vlm)
        mp.setattr(pi05, "PiGemmaForCausalLM", small_expert)
        yield


def pi05_tokenizer(folder: Path) -> Path:
    """A word-level tokenizer that knows pi0.5's prompt ("Task: ..., State: 0..255 bins;\\nAction: ")."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast
    from support.vlm_tiny import WORDS
    vocab = {t: i for i, t in enumerate(["<pad>", "<unk>", "<bos>", "<eos>", *PROMPT_WORDS, *WORDS])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()        # "State:" -> "State", ":"
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>",
                            eos_token="<eos>").save_pretrained(folder)
    return Path(folder)


def tiny_pi05(folder: Path, seed: int = 2) -> Path:
    """A tiny random PI05Policy (inside tiny_pi05_sizes) saved with save_pretrained: 32 px images,
    state/action padded to 12/10, 48 prompt tokens, other camera names than our shards'."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    config = PI05Config(
        device="cpu", image_resolution=(32, 32), max_state_dim=12, max_action_dim=10, chunk_size=6, n_action_steps=6,
        tokenizer_max_length=48,
        input_features={"observation.images.base_0_rgb": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (6,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))})
    torch.manual_seed(seed)
    policy = PI05Policy(config)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    policy.save_pretrained(folder)
    return Path(folder)
