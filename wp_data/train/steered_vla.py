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
(max_state_dim, max_action_dim), so no padded dim carries noise.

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
"""
from __future__ import annotations

import dataclasses
import json
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from wp_data.core import outputs
from wp_data.core.errors import UserError
from wp_data.train.policy import ActionSteering, LatentSteering, PolicyConfig

STEERING = ("model.latent_steering.", "model.action_steering.")   # keys LeRobot's SmolVLAPolicy lacks


def _at_width(cfg: PolicyConfig, width: int) -> PolicyConfig:
    """`cfg` with d_model set to a width of SmolVLA's (the VLM's or the expert's hidden size)."""
    return dataclasses.replace(cfg, spec=cfg.spec.model_copy(update={"d_model": width}))


class PrefixSteering(LatentSteering):
    """LatentSteering as a zero-initialised residual on SmolVLA's prefix embeddings (see the module doc)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__(cfg)
        nn.init.zeros_(self.attn.out_proj.weight)
        nn.init.zeros_(self.attn.out_proj.bias)

    def forward(self, H: torch.Tensor, latents: torch.Tensor | None, drop: torch.Tensor | None) -> torch.Tensor:
        if latents is None:
            D = self.null.expand(H.shape[0], -1, -1)
        else:
            D = self.dynamics(latents.flatten(2).float()) + self.future_tag
            if drop is not None:
                D = torch.where(drop[:, None, None], self.null, D)
        out, _ = self.attn(self.norm(H.float()), D, D, need_weights=False)
        return H + out.to(H.dtype)


def _flow_matching():
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    class SteeredFlowMatching(VLAFlowMatching):
        """SmolVLA's VLAFlowMatching with latent steering in `embed_prefix` and the prior token in `embed_suffix`."""

        def __init__(self, config, steering: PolicyConfig, rtc_processor=None):
            super().__init__(config, rtc_processor=rtc_processor)
            vlm_width = self.vlm_with_expert.config.text_config.hidden_size
            if steering.uses_latent and vlm_width % steering.spec.n_heads:
                raise UserError(f"model.n_heads {steering.spec.n_heads} must divide the VLM's hidden size "
                                f"{vlm_width} (latent steering attends at the VLM's width)")
            with torch.random.fork_rng(devices=[]):     # as WorldPilotPolicy: the base's init is the same
                self.latent_steering = PrefixSteering(_at_width(steering, vlm_width)) if steering.uses_latent else None
            with torch.random.fork_rng(devices=[]):
                self.action_steering = (ActionSteering(_at_width(steering, self.vlm_with_expert.expert_hidden_size))
                                        if steering.uses_action else None)
            self._cond = (None, None, "skip")

        @contextmanager
        def conditioned(self, latents, trajectory, drop):
            """The WAM conditions for the forward / sample_actions calls inside the block."""
            self._cond = (latents, trajectory, drop)
            try:
                yield
            finally:
                self._cond = (None, None, "skip")

        def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
            embs, pad_masks, att_masks = super().embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
            latents, _, drop = self._cond
            if self.latent_steering is not None and drop != "skip":
                embs = self.latent_steering(embs, latents, drop)
            return embs, pad_masks, att_masks

        def embed_suffix(self, noisy_actions, timestep):
            embs, pad_masks, att_masks = super().embed_suffix(noisy_actions, timestep)
            _, trajectory, drop = self._cond
            if self.action_steering is None or drop == "skip":
                return embs, pad_masks, att_masks
            B = embs.shape[0]
            prior = self.action_steering(trajectory, drop, B).to(embs.dtype)
            one = torch.ones(B, 1, dtype=pad_masks.dtype, device=pad_masks.device)
            return (torch.cat([prior, embs], dim=1), torch.cat([one, pad_masks], dim=1),
                    torch.cat([torch.ones(B, 1, dtype=att_masks.dtype, device=att_masks.device), att_masks], dim=1))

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


def no_wam_drop(cfg: PolicyConfig) -> str | None:
    """How a policy runs without a WAM: "skip" in batch mode (or without priors), else None,
    which with no latents and no trajectory puts the null tokens in (sample mode)."""
    return "skip" if cfg.spec.priors == "none" or cfg.spec.dropout_mode == "batch" else None


# ---------------------------------------------------------------- SmolVLA's config from ours

def smolvla_config(cfg: PolicyConfig, views: list[str], vlm_name: str, load_vlm_weights: bool):
    """SmolVLA's config for our data: features from the shard shapes, sizes from the recipe and the VLM."""
    from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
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
        normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD,
                               "ACTION": NormalizationMode.MEAN_STD},
        input_features={**{f"observation.images.{v}": PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size))
                           for v in views},
                        "observation.state": PolicyFeature(FeatureType.STATE, (cfg.state_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))})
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
    _dims_fit(cfg, base)
    _same_vlm(cfg, base.vlm_model_name)
    # the architecture (layers, widths, max state/action dims, image and prompt sizes) stays the pretrained one
    return dataclasses.replace(base, vlm_model_name=vlm_name, load_vlm_weights=False, **ours)


def pretrained_config(cfg: PolicyConfig, kind: str):
    """model.vla_init's config.json (LeRobot's PreTrainedConfig), from its recorded, pinned folder."""
    from lerobot.configs.policies import PreTrainedConfig
    config = PreTrainedConfig.from_pretrained(init_folder(cfg))
    if config.type != kind:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: a {config.type} policy, but model.vla is {kind}")
    return config


def init_folder(cfg: PolicyConfig) -> Path:
    """The folder of model.vla_init: the Hub snapshot (the commit the run recorded) or the local folder."""
    from wp_data.train.vlm import resolve_weights, weights_folder
    return weights_folder(cfg.vla_init_weights or resolve_weights(cfg.spec.vla_init, "model.vla_init"),
                          "model.vla_init")


def _sizes_agree(cfg: PolicyConfig, sizes: dict) -> None:
    """The recipe describes the pretrained architecture it starts from, or is refused by name."""
    if bad := [f"{k} {ours} (the pretrained policy's: {theirs})" for k, (ours, theirs) in sizes.items() if ours != theirs]:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: the recipe's sizes differ from the pretrained "
                        f"policy's: {', '.join(bad)}; set them to the pretrained policy's")


def _dims_fit(cfg: PolicyConfig, base) -> None:
    if cfg.state_dim > base.max_state_dim or cfg.action_dim > base.max_action_dim:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: its state/action widths {base.max_state_dim}/"
                        f"{base.max_action_dim} are narrower than the data's {cfg.state_dim}/{cfg.action_dim}")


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
    from wp_data.train.vlm import DTYPES, _quiet_transformers
    with _quiet_transformers(), contextlib.redirect_stdout(io.StringIO()):    # LeRobot prints "Loading weights"
        policy = _policy_class().from_pretrained(init_folder(steering), config=config, steering=steering)
    policy.model.vlm_with_expert.vlm.to(DTYPES[steering.spec.vlm_dtype])
    return policy.train()


def _built(config, steering: PolicyConfig):
    """SteeredSmolVLAPolicy with a float32 VLM made from its config, as LeRobot's from_pretrained makes it."""
    from wp_data.train.vlm import _quiet_transformers
    with _quiet_transformers():
        return _policy_class()(config, steering)


def _load_vlm(policy, folder: str) -> None:
    """The VLM's pretrained weights into a SmolVLA built from config. SmolVLA's own load_vlm_weights
    loads in bf16, whose non-persistent buffers (rotary frequencies) then differ from the float32 ones
    LeRobot's from_pretrained builds: loading into the float32 model keeps train and reload the same."""
    from transformers import AutoModelForImageTextToText
    from wp_data.train.vlm import DTYPES, _quiet_transformers
    vlm = policy.model.vlm_with_expert.vlm
    with _quiet_transformers():
        weights = AutoModelForImageTextToText.from_pretrained(folder, dtype=torch.float32).state_dict()
    missing, _ = vlm.load_state_dict(weights, strict=False)     # the unused later layers are left out
    if missing:
        raise UserError(f"VLM {folder}: its weights lack {sorted(missing)[:3]}; not a complete SmolVLM checkpoint")
    vlm.to(DTYPES[policy.steering.spec.vlm_dtype])


# ---------------------------------------------------------------- the policy our loop trains

class SteeredSmolVLA(nn.Module):
    """The trainer's policy interface (loss, sample, cfg) over a SteeredSmolVLAPolicy, fed from our shards."""

    def __init__(self, cfg: PolicyConfig, views: list[str] | None = None, policy=None):
        super().__init__()
        self.cfg = cfg
        self.views = list(views or [f"view{i}" for i in range(cfg.n_views)])
        if policy is None:
            folder, _ = _vlm_name(cfg)
            config = smolvla_config(cfg, self.views, folder, load_vlm_weights=False)
            if cfg.spec.vla_init is None:
                policy = _built(config, cfg)
                _load_vlm(policy, folder)
            else:
                policy = _from_pretrained(config, cfg)
        self.policy = policy

    @property
    def model(self):
        return self.policy.model

    @property
    def noise_width(self) -> int:
        """SmolVLA's action width (max_action_dim): the data's, or a pretrained policy's padded one."""
        return self.policy.config.max_action_dim

    def _inputs(self, batch: dict) -> tuple:
        """Our batch -> SmolVLA's (images, img_masks, lang_tokens, lang_masks, state), as its
        pre-processor and prepare_images would make them from a LeRobot frame."""
        if "instruction_text" not in batch:
            raise UserError("model.vla=smolvla reads the instruction text: the batch carries none "
                            "(open the shards with ShardDataset(..., text=True))")
        images = batch["images"]
        if images.shape[1] != len(self.views):
            raise UserError(f"SmolVLA steered policy: trained on views {self.views}, the batch has {images.shape[1]}")
        frames = {f"observation.images.{v}": images[:, i].permute(0, 3, 1, 2).float() / 255
                  for i, v in enumerate(self.views)}
        imgs, img_masks = self.policy.prepare_images(frames)
        c = self.policy.config
        tok = self.model.vlm_with_expert.processor.tokenizer(
            [t if t.endswith("\n") else t + "\n" for t in batch["instruction_text"]], max_length=c.tokenizer_max_length,
            truncation=True, padding=c.pad_language_to, padding_side="right", return_tensors="pt")
        device = images.device
        state = batch["state"].float()
        state = torch.nn.functional.pad(state, (0, c.max_state_dim - state.shape[-1]))   # as SmolVLA's prepare_state
        return (imgs, img_masks, tok["input_ids"].to(device), tok["attention_mask"].bool().to(device), state)

    def _conditions(self, batch: dict, drop, R: int = 1):
        """The batch's WAM conditions, each sample repeated for its R noise draws."""
        rep = lambda t: t.repeat_interleave(R, dim=0) if torch.is_tensor(t) else t
        return self.model.conditioned(rep(batch.get("latents")), rep(batch.get("trajectory")), rep(drop))

    def loss(self, batch: dict, noise: torch.Tensor, u: torch.Tensor, drop=None) -> torch.Tensor:
        """SmolVLA's flow loss (velocity MSE), masked to unpadded steps; per-sample mean, then the batch mean."""
        imgs, img_masks, tokens, lang_masks, state = self._inputs(batch)
        R = noise.shape[0] // state.shape[0]
        rep = lambda t: t.repeat_interleave(R, dim=0)
        time = u.pow(1 / 1.5) * 0.999 + 0.001           # SmolVLA's Beta(1.5, 1) time, from the step's uniforms
        actions = batch["actions"].float()
        A = actions.shape[-1]
        actions = torch.nn.functional.pad(actions, (0, self.noise_width - A))          # as SmolVLA's prepare_action
        with self._conditions(batch, drop, R):
            err = self.model.forward([rep(i) for i in imgs], [rep(m) for m in img_masks], rep(tokens), rep(lang_masks),
                                     rep(state), rep(actions), noise, time)[..., :A]       # padded dims: no loss
        mask = (~rep(batch["action_pad"]))[..., None].expand_as(err).float()
        return ((err * mask).sum((1, 2)) / mask.sum((1, 2)).clamp(min=1)).mean()

    forward = loss

    @torch.no_grad()
    def sample(self, batch: dict, drop=None, steps: int | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """SmolVLA's sample_actions (Euler from noise at t=1) -> normalised actions [B, K, A]."""
        if steps is not None and steps != self.policy.config.num_steps:
            raise UserError(f"SmolVLA integrates {self.policy.config.num_steps} steps (model.inference_steps)")
        imgs, img_masks, tokens, lang_masks, state = self._inputs(batch)
        with self._conditions(batch, drop):
            actions = self.model.sample_actions(imgs, img_masks, tokens, lang_masks, state, noise=noise)
        return actions[..., :self.cfg.action_dim].float()

    # ------------------------------------------------------------ LeRobot's layout

    def save_lerobot(self, folder: Path, normalization) -> Path:
        """Write a LeRobot pretrained-policy folder (see the module doc); `normalization` is the shards'."""
        with outputs.staged_dir(folder, "train: LeRobot policy folder") as tmp:   # whole or not at all
            tmp.mkdir(parents=True)
            self._write_lerobot(tmp, normalization)
        return Path(folder)

    def _write_lerobot(self, folder: Path, normalization) -> None:
        from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
        from safetensors.torch import save_file
        config = dataclasses.replace(self.policy.config, load_vlm_weights=False,   # the weights are in model.safetensors
                                     vlm_model_name=_vlm_name(self.cfg)[1])
        config._save_pretrained(folder)
        state = {k: v.detach().contiguous() for k, v in self.policy.state_dict().items()}
        save_file({k: v for k, v in state.items() if not k.startswith(STEERING)}, folder / "model.safetensors")
        steering = {k: v for k, v in state.items() if k.startswith(STEERING)}
        if steering:
            save_file(steering, folder / "steering.safetensors")
        (folder / "steering.json").write_text(json.dumps({"policy_config": self.cfg.to_dict(), "views": self.views},
                                                         indent=1, default=str))
        n = normalization
        stats = {"observation.state": {"mean": torch.tensor(n.state_offset), "std": torch.tensor(n.state_scale)},
                 "action": {"mean": torch.tensor(n.action_offset), "std": torch.tensor(n.action_scale)}}
        pre, post = make_smolvla_pre_post_processors(config, dataset_stats=stats)
        pre.save_pretrained(folder)
        post.save_pretrained(folder)


def load_steered(folder: str | Path, device: str = "cpu"):
    """A folder `save_lerobot` wrote -> SteeredSmolVLAPolicy (LeRobot's API), base and steering weights loaded."""
    from lerobot.configs.policies import PreTrainedConfig
    from safetensors.torch import load_file, load_model
    from wp_data.train.vlm import DTYPES
    folder = Path(folder)
    try:
        meta = json.loads((folder / "steering.json").read_text())
    except FileNotFoundError:
        raise UserError(f"{folder}: not a steered SmolVLA folder (no steering.json)") from None
    steering = PolicyConfig.from_dict(meta["policy_config"])
    config = PreTrainedConfig.from_pretrained(folder)
    config.device = device
    policy = _built(config, steering)
    policy.model.vlm_with_expert.vlm.to(DTYPES[steering.spec.vlm_dtype])    # as the run trained it
    missing, unexpected = load_model(policy, folder / "model.safetensors", strict=False)
    if unexpected or [k for k in missing if not k.startswith(STEERING)]:
        raise UserError(f"{folder / 'model.safetensors'}: not this SmolVLA's weights (missing {missing[:3]}, "
                        f"unexpected {unexpected[:3]})")
    if steering.spec.priors != "none":
        keys = policy.load_state_dict(load_file(folder / "steering.safetensors"), strict=False)
        if keys.unexpected_keys or [k for k in keys.missing_keys if k.startswith(STEERING)]:
            raise UserError(f"{folder / 'steering.safetensors'}: not the steering of {folder / 'steering.json'} "
                            f"(missing {keys.missing_keys[:3]}, unexpected {keys.unexpected_keys[:3]})")
    return policy.to(device).eval()


def steered_from_run(cfg: PolicyConfig, views: list[str], weights: dict[str, torch.Tensor]) -> SteeredSmolVLA:
    """A run checkpoint's state dict (model or EMA) as the trainer's policy interface, built as
    loop.py's build_policy built it (the VLM's config and processor from `model.backbone`, its
    weights from the checkpoint, at the dtype the run trained it in)."""
    from wp_data.train.vlm import DTYPES
    folder, _ = _vlm_name(cfg)
    policy = _built(smolvla_config(cfg, views, folder, load_vlm_weights=False), cfg)
    policy.model.vlm_with_expert.vlm.to(DTYPES[cfg.spec.vlm_dtype])
    model = SteeredSmolVLA(cfg, views, policy=policy)
    model.load_state_dict(weights)
    return model


def steered_from_lerobot(folder: str | Path, device: str = "cpu") -> SteeredSmolVLA:
    """A saved folder as the trainer's policy interface (the same `sample` as the run that saved it)."""
    policy = load_steered(folder, device)
    meta = json.loads((Path(folder) / "steering.json").read_text())
    return SteeredSmolVLA(policy.steering, meta["views"], policy=policy)
