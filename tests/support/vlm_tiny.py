"""Tiny random vision-language models, saved as a Hugging Face folder the way Hub weights come.

`tiny_vlm(family, folder)` builds a model of the family from its transformers config class
(2 text layers, hidden 32-64, a 40-word vocabulary, 32 px images) plus a processor made here:
a word-level tokenizer (the `tokenizers` library) with the family's special tokens and the
family's own image processor at small sizes. Both are `save_pretrained` into `folder`, so the
backbone loads them through `AutoProcessor` / `AutoModel.from_pretrained`, as it loads Hub weights.
"""
from __future__ import annotations

from pathlib import Path

import torch

WORDS = ("reach the red blue target put bowl on plate pick up open close drawer a an of to in "
         "and left right top bottom place push move").split()
SPECIAL = {  # each family's image and framing tokens
    "smolvlm": ["<fake_token_around_image>", "<image>", "<global-img>", "<end_of_utterance>", "<video>"],
    "qwen2_5_vl": ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"],
    "paligemma": ["<image>"],
}


def _tokenizer(family: str):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast
    vocab = {t: i for i, t in enumerate(["<pad>", "<unk>", "<bos>", "<eos>", *SPECIAL[family], *WORDS])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>",
                                   eos_token="<eos>", extra_special_tokens=None)
    fast.add_special_tokens({"additional_special_tokens": SPECIAL[family]})
    return fast, vocab


def tiny_vlm(family: str, folder: Path, seed: int = 0) -> Path:
    """Save a tiny random `family` VLM (smolvlm, qwen2_5_vl, paligemma) and its processor in `folder`."""
    tok, vocab = _tokenizer(family)
    n = len(vocab) + 8          # a few spare rows: PaliGemma's processor adds its own tokens
    torch.manual_seed(seed)
    if family == "smolvlm":
        from transformers import (SmolVLMConfig, SmolVLMForConditionalGeneration, SmolVLMImageProcessor,
                                  SmolVLMProcessor, SmolVLMVideoProcessor)
        cfg = SmolVLMConfig(
            vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                               image_size=32, patch_size=8),
            text_config=dict(vocab_size=n, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                             num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=256,
                             pad_token_id=0),
            scale_factor=2, image_token_id=vocab["<image>"], pad_token_id=0)
        model = SmolVLMForConditionalGeneration(cfg)
        size = {"longest_edge": 32}
        proc = SmolVLMProcessor(
            image_processor=SmolVLMImageProcessor(size=size, max_image_size=size, do_image_splitting=False),
            tokenizer=tok, video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
            image_seq_len=(32 // 8) ** 2 // 2 ** 2)
    elif family == "qwen2_5_vl":
        from transformers import (Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor,
                                  Qwen2VLImageProcessor, Qwen2VLVideoProcessor)
        cfg = Qwen2_5_VLConfig(
            vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                               patch_size=8, spatial_merge_size=2, temporal_patch_size=2, window_size=16,
                               fullatt_block_indexes=[0]),
            text_config=dict(vocab_size=n, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                             num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=256,
                             rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                              "mrope_section": [4, 6, 6]}),
            image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
            vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"])
        model = Qwen2_5_VLForConditionalGeneration(cfg)
        px = dict(patch_size=8, merge_size=2, temporal_patch_size=2, min_pixels=32 * 32, max_pixels=32 * 32)
        proc = Qwen2_5_VLProcessor(image_processor=Qwen2VLImageProcessor(**px), tokenizer=tok,
                                   video_processor=Qwen2VLVideoProcessor(**px))
    elif family == "paligemma":
        from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration, PaliGemmaProcessor, \
            SiglipImageProcessor
        cfg = PaliGemmaConfig(
            vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                               image_size=32, patch_size=8, projection_dim=64),
            text_config=dict(vocab_size=n, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                             num_attention_heads=2, num_key_value_heads=1, head_dim=32,
                             max_position_embeddings=256),
            image_token_id=vocab["<image>"], projection_dim=64)
        model = PaliGemmaForConditionalGeneration(cfg)
        ip = SiglipImageProcessor(size={"height": 32, "width": 32})
        ip.image_seq_length = (32 // 8) ** 2
        proc = PaliGemmaProcessor(image_processor=ip, tokenizer=tok)
    else:
        raise ValueError(family)
    folder = Path(folder)
    model.save_pretrained(folder)
    proc.save_pretrained(folder)
    return folder


# ----------------------------------------------------------------------------- a tiny run, trained and run

def draws(model, n: int, seed: int = 0):
    """Flow-matching noise at the model's noise width, and flow times, for `n` examples, seeded."""
    from wp_data.train.loop import noise_width
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, model.cfg.horizon, noise_width(model), generator=g), torch.rand(n, generator=g)


def fit(model, recipe, batch, steps: int) -> list[float]:
    """Train on one memorised batch, priors kept, the same noise each step; the losses."""
    from wp_data.train.optim import optimizer
    opt = optimizer(model, recipe)
    noise, u = draws(model, len(batch["actions"]))
    losses = []
    for _ in range(steps):
        loss = model.loss(batch, noise, u)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def eval_lift_once(run: Path, out: Path) -> None:
    """`wp-data eval --policy RUN` closed loop: one 5-step episode of robosuite's Lift without
    priors; the run answers and is asked again after its chunk (chunks of 4)."""
    import json
    from wp_data.cli import main
    assert main(["eval", "--policy", str(run), "--no-priors", "--tasks", "lift", "--axes", "none",
                 "--episodes", "1", "--horizon", "5", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["total"]["trials"] == 1 and res["cells"][0]["task"] == "lift", res["total"]
    (trial,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert trial["steps"] == 5 and trial["queries"] >= 2, trial
