"""World Pilot's two steering modules attached to LeRobot's pi0.5 (`model.vla: pi05`).

pi0.5 (lerobot.policies.pi05, LeRobot's port of openpi) runs PaliGemma over a prefix [images][words],
the state discretised into 256 bins and written into the prompt ("Task: ..., State: 12 200 ...;
Action: "), and a Gemma action expert over a suffix [noisy actions] whose flow time enters each
expert layer by adaRMS; the expert attends the VLM's keys and values layer by layer. The steering
acts at the same two hooks as on SmolVLA (steered_vla.SteeringHooks), on `PI05Pytorch`, subclassed:

    embed_prefix:  H' = H + out_proj(CrossAttn(LayerNorm(H), D))   [images][words] as they enter PaliGemma
    embed_suffix:  [prior][noisy actions]                           the prior token gets the time's adaRMS too

LeRobot's pi0.5 cannot load a VLM alone, so a run starts from a pretrained pi0.5 policy
(`model.vla_init: hf:lerobot/pi05_base` or a folder) through LeRobot's `PI05Policy.from_pretrained`,
whose config.json is the whole architecture (paligemma_variant, action_expert_variant, image size,
max state/action dims, prompt length). `model.backbone` is the tokenizer (pi0.5's processor uses
google/paligemma-3b-pt-224); only its tokenizer files are fetched. `model.vlm_dtype` is pi0.5's
`dtype` (bfloat16: LeRobot's mixed precision, vision tower and norms kept float32); `model.vlm_train`
frozen is `train_expert_only`, full trains the VLM too; `model.vlm_gradient_checkpointing` is pi0.5's.
Flow matching, time draw (0.999 * Beta(1.5, 1) + 0.001 from the step's uniforms) and loss are pi0.5's;
the prompt is built by LeRobot's own `Pi05PrepareStateTokenizerProcessorStep` from our normalised
state (so a `minmax` normalisation puts it in pi0.5's [-1, 1]).

Saved like SmolVLA's (steered_vla.SteeredVLA.save_lerobot): config.json (type pi05), model.safetensors
(exactly what PI05Policy.save_pretrained writes), the pre/post-processors of
`make_pi05_pre_post_processors` with the tokenizer named by model.backbone, steering.json and
steering.safetensors. `PI05Policy.from_pretrained(DIR)` loads the base, the priors skipped.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import logging

import torch

from wp_data.core.errors import UserError
from wp_data.train.policy import PolicyConfig
from wp_data.train.vla_steering import STEERING, SteeredVLA, SteeringHooks, data_features, dims_fit, init_folder, \
    no_wam_drop, pretrained_config

TOKENIZER = "model.backbone (pi0.5's tokenizer)"


def _model_class():
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    class SteeredPI05Pytorch(SteeringHooks, PI05Pytorch):
        """pi0.5's PI05Pytorch with latent steering in `embed_prefix` and the prior token in `embed_suffix`."""

        def __init__(self, config, steering: PolicyConfig, rtc_processor=None):
            super().__init__(config, rtc_processor=rtc_processor)
            self.add_steering(steering, self.paligemma_with_expert.paligemma.config.text_config.hidden_size,
                              self.action_in_proj.out_features)

        def embed_prefix(self, images, img_masks, tokens, masks):
            embs, pad_masks, att_masks = super().embed_prefix(images, img_masks, tokens, masks)
            return self.steer_prefix(embs), pad_masks, att_masks

        def embed_suffix(self, noisy_actions, timestep):
            embs, pad_masks, att_masks, adarms_cond = super().embed_suffix(noisy_actions, timestep)
            return (*self.prior_first(embs, pad_masks, att_masks), adarms_cond)

    return SteeredPI05Pytorch


def _policy_class():
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.pretrained import PreTrainedPolicy

    class SteeredPI05Policy(PI05Policy):
        """A PI05Policy whose model carries the steering; LeRobot's API (predict_action_chunk,
        select_action) runs it without a WAM, the priors dropped as training dropped them."""

        def __init__(self, config, steering: PolicyConfig, **kwargs):
            PreTrainedPolicy.__init__(self, config)    # PI05Policy.__init__ would build the plain model
            config.validate_features()
            self.config, self.steering, self.loaded = config, steering, None
            self.init_rtc_processor()
            self.model = _model_class()(config, steering, rtc_processor=self.rtc_processor)
            if config.gradient_checkpointing:
                self.model.gradient_checkpointing_enable()
            self.model.to(config.device)
            self.reset()

        def predict_action_chunk(self, batch, **kwargs):
            with self.model.conditioned(None, None, no_wam_drop(self.steering)):
                return super().predict_action_chunk(batch, **kwargs)

        def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
            # PI05Policy.from_pretrained prints and swallows a failed load: what happened is kept here
            try:
                self.loaded = super().load_state_dict(state_dict, strict=False, assign=assign)
            except RuntimeError as e:
                self.loaded = e
                raise
            return self.loaded

    return SteeredPI05Policy


def pi05_config(cfg: PolicyConfig, views: list[str]):
    """model.vla_init's PI05Config with our data's features and the recipe's switches; its sizes kept."""
    spec = cfg.spec
    if spec.vlm_train == "lora":
        raise UserError("model.vla=pi05: model.vlm_train must be frozen (pi0.5's train_expert_only) or full")
    base = pretrained_config(cfg, "pi05")
    dims_fit(cfg, base)
    if spec.vlm_layer != -1:
        raise UserError(f"model.vla=pi05 uses every layer of its VLM (model.vlm_layer -1), not {spec.vlm_layer}")
    if base.use_relative_actions:
        raise UserError(f"model.vla_init {spec.vla_init}: trained on relative actions; our shards hold the "
                        "robot's actions as recorded")
    if (base.time_sampling_beta_alpha, base.time_sampling_beta_beta, base.time_sampling_scale,
            base.time_sampling_offset) != (1.5, 1.0, 0.999, 0.001):
        raise UserError(f"model.vla_init {spec.vla_init}: its flow time is not 0.999 * Beta(1.5, 1) + 0.001, "
                        "the one our steps draw")
    return dataclasses.replace(
        base, device="cpu", dtype=spec.vlm_dtype, train_expert_only=spec.vlm_train == "frozen",
        gradient_checkpointing=spec.vlm_gradient_checkpointing, chunk_size=cfg.horizon, n_action_steps=cfg.horizon,
        num_inference_steps=spec.inference_steps,
        **data_features(cfg, views))


def built_pi05(config, steering: PolicyConfig):
    """SteeredPI05Policy made from its config (random weights), as LeRobot's from_pretrained makes it."""
    from wp_data.train.vlm import quiet_transformers
    with quiet_transformers():
        return _policy_class()(config, steering)


def _from_pretrained(config, steering: PolicyConfig):
    """model.vla_init through LeRobot's PI05Policy.from_pretrained (our class: the steering is new)."""
    from wp_data.train.vlm import quiet_transformers
    folder = init_folder(steering)
    said = io.StringIO()
    logging.disable(logging.WARNING)        # its key-by-key notes on every load
    try:
        with quiet_transformers(), contextlib.redirect_stdout(said):
            policy = _policy_class().from_pretrained(folder, config=config, steering=steering, strict=False)
    finally:
        logging.disable(logging.NOTSET)
    keys = policy.loaded
    if keys is None or isinstance(keys, Exception):      # the error it printed, or its last word
        why = (str(keys) if keys is not None else said.getvalue()).strip().splitlines() or [""]
        raise UserError(f"model.vla_init {folder}: LeRobot's PI05Policy.from_pretrained loaded no weights into a "
                        f"pi0.5 of its config ({why[-1][:200]})")
    if keys.unexpected_keys or [k for k in keys.missing_keys if not k.startswith(STEERING)]:
        raise UserError(f"model.vla_init {folder}: not a pi0.5 policy's weights (missing "
                        f"{[k for k in keys.missing_keys if not k.startswith(STEERING)][:3]}, "
                        f"unexpected {keys.unexpected_keys[:3]})")
    return policy.train()


def _tokenizer(cfg: PolicyConfig):
    from transformers import AutoTokenizer
    from wp_data.train.vlm import TOKENIZER_FILES, resolve_weights, weights_folder
    ref = cfg.backbone_weights or resolve_weights(cfg.spec.backbone, TOKENIZER, TOKENIZER_FILES)
    return AutoTokenizer.from_pretrained(weights_folder(ref, TOKENIZER, TOKENIZER_FILES)), ref


def prompts(state: torch.Tensor, instructions: list[str]) -> list[str]:
    """pi0.5's prompts ("Task: ..., State: <256 bins>;\\nAction: "), by LeRobot's own processor step."""
    from lerobot.lerobot_types import TransitionKey
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    transition = {TransitionKey.OBSERVATION: {"observation.state": state.detach().float().cpu()},
                  TransitionKey.COMPLEMENTARY_DATA: {"task": list(instructions)}}
    return Pi05PrepareStateTokenizerProcessorStep()(transition)[TransitionKey.COMPLEMENTARY_DATA]["task"]


class SteeredPI05(SteeredVLA):
    """The steered pi0.5 (`model.vla: pi05`)."""

    kind = "pi05"

    def __init__(self, cfg: PolicyConfig, views: list[str] | None = None, policy=None):
        views = list(views or [f"view{i}" for i in range(cfg.n_views)])
        if policy is None:
            policy = _from_pretrained(pi05_config(cfg, views), cfg)
        super().__init__(cfg, views, policy)
        self.tokenizer, self._tokenizer_ref = _tokenizer(cfg)

    @property
    def steps(self) -> int:
        return self.policy.config.num_inference_steps

    def _inputs(self, batch: dict) -> tuple:
        """Our batch -> pi0.5's (images, img_masks, tokens, masks), as its pre-processor (normalised
        state into the prompt, tokenised to tokenizer_max_length) and _preprocess_images make them."""
        imgs, img_masks = self.policy._preprocess_images(self._frames(batch))
        c, device = self.policy.config, batch["images"].device
        tok = self.tokenizer(prompts(batch["state"], batch["instruction_text"]), max_length=c.tokenizer_max_length,
                             truncation=True, padding="max_length", padding_side="right", return_tensors="pt")
        return imgs, img_masks, tok["input_ids"].to(device), tok["attention_mask"].bool().to(device)

    def _lerobot_config(self):
        return self.policy.config

    def _processors(self, config, stats) -> tuple:
        """make_pi05_pre_post_processors' steps, the tokenizer named as model.backbone names it
        (LeRobot's function names google/paligemma-3b-pt-224 itself)."""
        from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
        from lerobot.processor import (AbsoluteActionsProcessorStep, RelativeActionsProcessorStep,
                                       TokenizerProcessorStep, make_default_policy_processor_steps,
                                       make_policy_processor_pipelines)
        ref = self._tokenizer_ref
        relative = RelativeActionsProcessorStep(enabled=config.use_relative_actions,
                                                exclude_joints=getattr(config, "relative_exclude_joints", []),
                                                action_names=getattr(config, "action_feature_names", None))
        steps = make_default_policy_processor_steps(config, stats)
        return make_policy_processor_pipelines(
            input_steps=[steps.rename_observations, steps.add_batch_dim, relative, steps.normalize,
                         Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
                         TokenizerProcessorStep(tokenizer_name=ref.get("repo", ref.get("path")),
                                                max_length=config.tokenizer_max_length, padding_side="right",
                                                padding="max_length"),
                         steps.to_device],
            output_steps=[steps.unnormalize,
                          AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative),
                          steps.to_cpu])
