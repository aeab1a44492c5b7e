"""World Pilot's two steering modules attached to LeRobot's SmolVLA (`model.vla: smolvla`).

SmolVLA (lerobot.policies.smolvla) runs a SmolVLM over a prefix [images][language][state]
and an action expert over a suffix [noisy actions + time] that attends the VLM's keys and
values layer by layer. The steering acts at two hooks of `VLAFlowMatching`, subclassed here:

    embed_prefix:  H = the prefix embeddings (what enters the VLM's first layer)
                   H' = H + out_proj(CrossAttn(q=LayerNorm(H), kv=D)),  D = Linear(Z_v) + future tag
    embed_suffix:  [prior][noisy actions + time],  prior = MLP(align_K(A_w))  (ActionSteering)

Latent steering acts on the prefix as it enters the VLM, not on the VLM's last hidden states:
the expert reads every VLM layer's keys and values, so a change after the last layer would
reach nothing. `out_proj` starts at zero and the residual is not renormalised, so at step 0
the VLM sees exactly its own (sqrt(d)-scaled) embeddings. The prior token has attention-block
mask 1, so the prefix never sees it and every action token does; position ids follow from
the pad masks; the actions stay the suffix's last `chunk_size` tokens, which SmolVLA slices.

Condition dropout as in `WorldPilotPolicy`: drop None (priors kept), a bool tensor [B]
(`sample` mode: those samples get the learned null tokens) or "skip" (`batch` mode / no WAM
in batch mode: no cross-attention and no prior token, i.e. the plain SmolVLA).

Flow matching is SmolVLA's own (x_t = t*noise + (1-t)*A, velocity noise - A, Euler from t=1);
its time t ~ 0.999*Beta(1.5, 1) + 0.001 is drawn here from the trainer's uniforms, so a step
stays a pure function of (seed, step). State and action widths are the data's
(max_state_dim, max_action_dim), so no padded dim carries noise (but from a pretrained policy).

Starting from a pretrained SmolVLA policy (`model.vla_init: hf:lerobot/smolvla_base@REV` or a
folder in LeRobot's layout; recorded as its commit or sha256, as the VLM is): its config.json
gives the architecture (the recipe's vlm_layer / head_layers / vla_expert_width must agree, or it is
refused by name; max state/action dims, image and prompt sizes stay its own), LeRobot's
`SmolVLAPolicy.from_pretrained` path loads its weights into our subclass, and only the steering
is new. At that start latent steering adds exactly zero, so a `priors: latent` policy's first
actions are the base policy's; the prior token is a new token the expert attends to, so a `both`
or `action` policy starts near, not at, the base. State, actions and noise are padded to the
pretrained widths (noise in every dim, loss on the data's dims only, as LeRobot trains).

Saved as a LeRobot pretrained-policy folder (`save_lerobot`): config.json (type smolvla),
model.safetensors (exactly SmolVLAPolicy's state dict), policy_{pre,post}processor files
(our shards' normalisation as LeRobot MEAN_STD stats), plus steering.json (our PolicyConfig)
and steering.safetensors (the two modules). `SmolVLAPolicy.from_pretrained(DIR)` loads the
base and ignores the steering files: that is the "skip" policy (trained as such only in
`batch` dropout mode). `load_steered(DIR)` loads both.

The modules, their hooks (`SteeringHooks`) and the trainer's interface (`SteeredVLA`) are shared
with pi0.5 (vla_steering.py, steered_pi05.py); this module holds SmolVLA's config, build and
loading, and the entry points for any `model.vla` (`steered`, `load_steered`, `steered_from_run`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from wp_data.core.errors import UserError
from wp_data.train.policy import PolicyConfig
from wp_data.train.vla_steering import (STEERING, SteeredVLA, SteeringHooks, data_features, dims_fit, init_folder,
                                        load_weights, no_wam_drop, pretrained_config, steering_meta)


def _flow_matching():
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    class SteeredFlowMatching(SteeringHooks, VLAFlowMatching):
        """SmolVLA's VLAFlowMatching with latent steering in `embed_prefix` and the prior token in `embed_suffix`."""

        def __init__(self, config, steering: PolicyConfig, rtc_processor=None):
            super().__init__(config, rtc_processor=rtc_processor)
            self.add_steering(steering, self.vlm_with_expert.config.text_config.hidden_size,
                              self.vlm_with_expert.expert_hidden_size)

        def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
            embs, pad_masks, att_masks = super().embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
            return self.steer_prefix(embs), pad_masks, att_masks

        def embed_suffix(self, noisy_actions, timestep):
            return self.prior_first(*super().embed_suffix(noisy_actions, timestep))

    return SteeredFlowMatching


def _policy_class():
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    class SteeredSmolVLAPolicy(SmolVLAPolicy):
        """A SmolVLAPolicy whose model carries the steering; LeRobot's API (predict_action_chunk,
        select_action) runs it without a WAM, the priors dropped as training dropped them."""

        def __init__(self, config, steering: PolicyConfig):
            PreTrainedPolicy.__init__(self, config)    # SmolVLAPolicy.__init__ would build the plain model
            config.validate_features()
            self.config, self.steering = config, steering
            self.init_rtc_processor()
            self.model = _flow_matching()(config, steering, rtc_processor=self.rtc_processor)
            self.reset()

        def _get_action_chunk(self, batch, noise=None, **kwargs):
            with self.model.conditioned(None, None, no_wam_drop(self.steering)):
                return super()._get_action_chunk(batch, noise, **kwargs)

        @classmethod
        def _load_as_safetensor(cls, model, model_file, map_location, strict):
            """LeRobot's loader (strict=False), then: every key but the new steering's came from the file."""
            from safetensors.torch import load_model
            try:
                missing, unexpected = load_model(model, model_file, strict=False, device=map_location)
            except RuntimeError as e:      # a tensor of another shape: another architecture
                raise UserError(f"model.vla_init {model_file}: not a SmolVLA of these sizes "
                                f"({str(e).strip().splitlines()[-1].strip()[:200]})") from None
            if unexpected or [k for k in missing if not k.startswith(STEERING)]:
                raise UserError(f"model.vla_init {model_file}: not a SmolVLA policy's weights (missing "
                                f"{[k for k in missing if not k.startswith(STEERING)][:3]}, unexpected {unexpected[:3]})")
            return model

    return SteeredSmolVLAPolicy


# ---------------------------------------------------------------- SmolVLA's config from ours

def smolvla_config(cfg: PolicyConfig, views: list[str], vlm_name: str, load_vlm_weights: bool):
    """SmolVLA's config for our data: features from the shard shapes, sizes from the recipe and the VLM."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from transformers import AutoConfig
    spec = cfg.spec
    if spec.vlm_train == "lora" or spec.vlm_gradient_checkpointing:
        raise UserError("model.vla=smolvla: model.vlm_train must be frozen (SmolVLA's train_expert_only) or full, "
                        "without model.vlm_gradient_checkpointing (SmolVLA has neither LoRA nor checkpointing)")
    vlm = AutoConfig.from_pretrained(vlm_name)
    layers, side = vlm.text_config.num_hidden_layers, vlm.vision_config.image_size
    used = spec.vlm_layer if spec.vlm_layer > 0 else layers + 1 + spec.vlm_layer    # -1: every layer
    if not 0 < used <= layers or used % spec.head_layers:
        raise UserError(f"model.vlm_layer {spec.vlm_layer} and model.head_layers {spec.head_layers}: SmolVLA uses the "
                        f"VLM's first N of its {layers} layers (N from vlm_layer, >= 1) and an expert whose layer "
                        f"count divides N")
    ours = dict(   # what the data and the recipe decide; the rest is SmolVLA's (or the pretrained policy's)
        train_expert_only=spec.vlm_train == "frozen", freeze_vision_encoder=True,
        chunk_size=cfg.horizon, n_action_steps=cfg.horizon, num_steps=spec.inference_steps, device="cpu",
        **data_features(cfg, views))
    if spec.vla_init is None:
        return SmolVLAConfig(
            vlm_model_name=vlm_name, load_vlm_weights=load_vlm_weights, num_vlm_layers=used,
            num_expert_layers=spec.head_layers, expert_width_multiplier=spec.vla_expert_width,
            max_state_dim=cfg.state_dim, max_action_dim=cfg.action_dim, resize_imgs_with_padding=(side, side), **ours)
    base = pretrained_config(cfg, "smolvla")
    _sizes_agree(cfg, {"model.vlm_layer": (used, base.num_vlm_layers),
                       "model.head_layers": (spec.head_layers, base.num_expert_layers if base.num_expert_layers > 0
                                             else base.num_vlm_layers),
                       "model.vla_expert_width": (spec.vla_expert_width, base.expert_width_multiplier)})
    dims_fit(cfg, base)
    _same_vlm(cfg, base.vlm_model_name)
    # the architecture (layers, widths, max state/action dims, image and prompt sizes) stays the pretrained one
    return dataclasses.replace(base, vlm_model_name=vlm_name, load_vlm_weights=False, **ours)


def _sizes_agree(cfg: PolicyConfig, sizes: dict) -> None:
    """The recipe describes the pretrained architecture it starts from, or is refused by name."""
    if bad := [f"{k} {ours} (the pretrained policy's: {theirs})" for k, (ours, theirs) in sizes.items() if ours != theirs]:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: the recipe's sizes differ from the pretrained "
                        f"policy's: {', '.join(bad)}; set them to the pretrained policy's")


def _same_vlm(cfg: PolicyConfig, theirs: str) -> None:
    """A Hub VLM named by both must be the same repo (a local folder is checked by the weights' shapes)."""
    ours = (cfg.backbone_weights or {}).get("repo")
    if ours and not Path(theirs).exists() and theirs != ours:
        raise UserError(f"model.vla_init {cfg.spec.vla_init} was trained on the VLM {theirs}, but model.backbone is "
                        f"{cfg.spec.backbone}; set model.backbone=hf:{theirs}")


def _vlm_name(cfg: PolicyConfig) -> tuple[str, str]:
    """(the folder to load the VLM from, the name LeRobot's config.json records): a Hub VLM is
    recorded by its repo id (LeRobot's config has no revision), a local one by its path."""
    from wp_data.train.vlm import resolve_weights, weights_folder
    ref = cfg.backbone_weights or resolve_weights(cfg.spec.backbone)
    folder = weights_folder(ref)
    return str(folder), ref.get("repo", str(folder))


def _from_pretrained(config, steering: PolicyConfig):
    """model.vla_init through LeRobot's SmolVLAPolicy.from_pretrained (our class: the steering is new)."""
    import contextlib
    import io
    from wp_data.train.vlm import DTYPES, quiet_transformers
    with quiet_transformers(), contextlib.redirect_stdout(io.StringIO()):    # LeRobot prints "Loading weights"
        policy = _policy_class().from_pretrained(init_folder(steering), config=config, steering=steering)
    policy.model.vlm_with_expert.vlm.to(DTYPES[steering.spec.vlm_dtype])
    return policy.train()


def _built(config, steering: PolicyConfig):
    """SteeredSmolVLAPolicy with a float32 VLM made from its config, as LeRobot's from_pretrained makes it."""
    from wp_data.train.vlm import quiet_transformers
    with quiet_transformers():
        return _policy_class()(config, steering)


def _load_vlm(policy, folder: str) -> None:
    """The VLM's pretrained weights into a SmolVLA built from config. SmolVLA's own load_vlm_weights
    loads in bf16, whose non-persistent buffers (rotary frequencies) then differ from the float32 ones
    LeRobot's from_pretrained builds: loading into the float32 model keeps train and reload the same."""
    from transformers import AutoModelForImageTextToText
    from wp_data.train.vlm import DTYPES, quiet_transformers
    vlm = policy.model.vlm_with_expert.vlm
    with quiet_transformers():
        weights = AutoModelForImageTextToText.from_pretrained(folder, dtype=torch.float32).state_dict()
    missing, _ = vlm.load_state_dict(weights, strict=False)     # the unused later layers are left out
    if missing:
        raise UserError(f"VLM {folder}: its weights lack {sorted(missing)[:3]}; not a complete SmolVLM checkpoint")
    vlm.to(DTYPES[policy.steering.spec.vlm_dtype])


class SteeredSmolVLA(SteeredVLA):
    """The steered SmolVLA (`model.vla: smolvla`)."""

    kind = "smolvla"

    def __init__(self, cfg: PolicyConfig, views: list[str] | None = None, policy=None):
        views = list(views or [f"view{i}" for i in range(cfg.n_views)])
        if policy is None:
            folder, _ = _vlm_name(cfg)
            config = smolvla_config(cfg, views, folder, load_vlm_weights=False)
            if cfg.spec.vla_init is None:
                policy = _built(config, cfg)
                _load_vlm(policy, folder)
            else:
                policy = _from_pretrained(config, cfg)
        super().__init__(cfg, views, policy)

    @property
    def steps(self) -> int:
        return self.policy.config.num_steps

    def _inputs(self, batch: dict) -> tuple:
        """Our batch -> SmolVLA's (images, img_masks, lang_tokens, lang_masks, state), as its
        pre-processor and prepare_images would make them from a LeRobot frame."""
        imgs, img_masks = self.policy.prepare_images(self._frames(batch))
        c = self.policy.config
        tok = self.model.vlm_with_expert.processor.tokenizer(
            [t if t.endswith("\n") else t + "\n" for t in batch["instruction_text"]], max_length=c.tokenizer_max_length,
            truncation=True, padding=c.pad_language_to, padding_side="right", return_tensors="pt")
        device = batch["images"].device
        state = batch["state"].float()
        state = torch.nn.functional.pad(state, (0, c.max_state_dim - state.shape[-1]))   # as SmolVLA's prepare_state
        return (imgs, img_masks, tok["input_ids"].to(device), tok["attention_mask"].bool().to(device), state)

    def _lerobot_config(self):
        return dataclasses.replace(self.policy.config, load_vlm_weights=False,   # the weights are in model.safetensors
                                   vlm_model_name=_vlm_name(self.cfg)[1])

    def _processors(self, config, stats) -> tuple:
        from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
        return make_smolvla_pre_post_processors(config, dataset_stats=stats)


def steered(cfg: PolicyConfig, views: list[str]) -> SteeredVLA:
    """The recipe's steered LeRobot VLA (`model.vla`), built for training."""
    if cfg.spec.vla == "pi05":
        from wp_data.train.steered_pi05 import SteeredPI05
        return SteeredPI05(cfg, views)
    return SteeredSmolVLA(cfg, views)


def load_steered(folder: str | Path, device: str = "cpu"):
    """A folder `save_lerobot` wrote -> the steered LeRobot policy (LeRobot's API: SteeredSmolVLAPolicy
    or SteeredPI05Policy), base and steering weights loaded."""
    import lerobot.policies  # noqa: F401  (registers every policy type's config with PreTrainedConfig)
    from lerobot.configs.policies import PreTrainedConfig
    folder = Path(folder)
    steering, _ = steering_meta(folder)
    config = PreTrainedConfig.from_pretrained(folder)
    config.device = device
    if config.type == "pi05":
        from wp_data.train.steered_pi05 import built_pi05
        policy = built_pi05(config, steering)
    else:
        from wp_data.train.vlm import DTYPES
        policy = _built(config, steering)
        policy.model.vlm_with_expert.vlm.to(DTYPES[steering.spec.vlm_dtype])    # as the run trained it
    load_weights(policy, folder, steering)
    return policy.to(device).eval()


def steered_from_run(cfg: PolicyConfig, views: list[str], weights: dict[str, torch.Tensor]) -> SteeredVLA:
    """A run checkpoint's state dict (model or EMA) as the trainer's policy interface, built as
    loop.py's build_policy built it (the architecture from `model.backbone` / `model.vla_init`,
    every weight from the checkpoint, at the dtype the run trained it in)."""
    if cfg.spec.vla == "pi05":
        from wp_data.train.steered_pi05 import SteeredPI05, built_pi05, pi05_config
        model = SteeredPI05(cfg, views, policy=built_pi05(pi05_config(cfg, views), cfg))
    else:
        from wp_data.train.vlm import DTYPES
        folder, _ = _vlm_name(cfg)
        policy = _built(smolvla_config(cfg, views, folder, load_vlm_weights=False), cfg)
        policy.model.vlm_with_expert.vlm.to(DTYPES[cfg.spec.vlm_dtype])
        model = SteeredSmolVLA(cfg, views, policy=policy)
    model.load_state_dict(weights)
    return model


def steered_from_lerobot(folder: str | Path, device: str = "cpu") -> SteeredVLA:
    """A saved folder as the trainer's policy interface (the same `sample` as the run that saved it)."""
    policy = load_steered(folder, device)
    _, views = steering_meta(Path(folder))
    if policy.config.type == "pi05":
        from wp_data.train.steered_pi05 import SteeredPI05
        return SteeredPI05(policy.steering, views, policy=policy)
    return SteeredSmolVLA(policy.steering, views, policy=policy)
