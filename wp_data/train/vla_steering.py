"""What World Pilot's steering needs of any LeRobot VLA it is attached to (steered_vla.py: SmolVLA,
steered_pi05.py: pi0.5): the two modules and their hooks on the flow-matching model
(`SteeringHooks`), the trainer's policy interface over the steered LeRobot policy (`SteeredVLA`:
loss, sample, save in LeRobot's layout), and the pretrained policy a run starts from
(`model.vla_init`: `pretrained_config`, `init_folder`). See steered_vla.py's docstring for where
each module acts and why.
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

STEERING = ("model.latent_steering.", "model.action_steering.")   # keys LeRobot's own policy classes lack


def _at_width(cfg: PolicyConfig, width: int) -> PolicyConfig:
    """`cfg` with d_model set to a width of the VLA's (the VLM's or the expert's hidden size)."""
    return dataclasses.replace(cfg, spec=cfg.spec.model_copy(update={"d_model": width}))


class PrefixSteering(LatentSteering):
    """LatentSteering as a zero-initialised residual on a VLA's prefix embeddings (steered_vla.py's doc)."""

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


class SteeringHooks:
    """The two modules and the WAM conditions, mixed into a LeRobot flow-matching model (SmolVLA's
    VLAFlowMatching, pi0.5's PI05Pytorch): `steer_prefix` in its embed_prefix, `prior_first` in its
    embed_suffix, the conditions set around a forward / sample_actions call by `conditioned`."""

    def add_steering(self, steering: PolicyConfig, vlm_width: int, expert_width: int) -> None:
        if steering.uses_latent and vlm_width % steering.spec.n_heads:
            raise UserError(f"model.n_heads {steering.spec.n_heads} must divide the VLM's hidden size "
                            f"{vlm_width} (latent steering attends at the VLM's width)")
        with torch.random.fork_rng(devices=[]):     # as WorldPilotPolicy: the base's init is the same
            self.latent_steering = PrefixSteering(_at_width(steering, vlm_width)) if steering.uses_latent else None
        with torch.random.fork_rng(devices=[]):
            self.action_steering = (ActionSteering(_at_width(steering, expert_width))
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

    def steer_prefix(self, embs: torch.Tensor) -> torch.Tensor:
        latents, _, drop = self._cond
        if self.latent_steering is not None and drop != "skip":
            embs = self.latent_steering(embs, latents, drop)
        return embs

    def prior_first(self, embs: torch.Tensor, pad_masks: torch.Tensor, att_masks: torch.Tensor) -> tuple:
        """[prior][suffix]: pad mask 1 and attention-block mask 1, so the prefix never sees it, every action does."""
        _, trajectory, drop = self._cond
        if self.action_steering is None or drop == "skip":
            return embs, pad_masks, att_masks
        B = embs.shape[0]
        prior = self.action_steering(trajectory, drop, B).to(embs.dtype)
        one = torch.ones(B, 1, dtype=pad_masks.dtype, device=pad_masks.device)
        return (torch.cat([prior, embs], dim=1), torch.cat([one, pad_masks], dim=1),
                torch.cat([torch.ones(B, 1, dtype=att_masks.dtype, device=att_masks.device), att_masks], dim=1))


def no_wam_drop(cfg: PolicyConfig) -> str | None:
    """How a policy runs without a WAM: "skip" in batch mode (or without priors), else None,
    which with no latents and no trajectory puts the null tokens in (sample mode)."""
    return "skip" if cfg.spec.priors == "none" or cfg.spec.dropout_mode == "batch" else None


def data_features(cfg: PolicyConfig, views: list[str]) -> dict:
    """A LeRobot policy config's features and normalisation from our shards: one image per
    view at the shards' size, the state and the action, mean/std normalised (images as they are)."""
    from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
    return dict(
        normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD,
                               "ACTION": NormalizationMode.MEAN_STD},
        input_features={**{f"observation.images.{v}": PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size))
                           for v in views},
                        "observation.state": PolicyFeature(FeatureType.STATE, (cfg.state_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))})


def pretrained_config(cfg: PolicyConfig, kind: str):
    """model.vla_init's config.json (LeRobot's PreTrainedConfig), from its recorded, pinned folder."""
    import lerobot.policies  # noqa: F401  (registers every policy type's config with PreTrainedConfig)
    from lerobot.configs.policies import PreTrainedConfig
    folder = init_folder(cfg)
    try:
        config = PreTrainedConfig.from_pretrained(folder)
    except Exception as e:   # draccus names the field it could not parse (a config of another LeRobot)
        raise UserError(f"model.vla_init {folder / 'config.json'}: LeRobot cannot read it "
                        f"({(str(e).strip().splitlines() or [type(e).__name__])[0][:200]})") from None
    if config.type != kind:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: a {config.type} policy, but model.vla is {kind}")
    return config


def init_folder(cfg: PolicyConfig) -> Path:
    """The folder of model.vla_init: the Hub snapshot (the commit the run recorded) or the local folder."""
    from wp_data.train.vlm import resolve_weights, weights_folder
    return weights_folder(cfg.vla_init_weights or resolve_weights(cfg.spec.vla_init, "model.vla_init"),
                          "model.vla_init")


def dims_fit(cfg: PolicyConfig, base) -> None:
    """The data's state and action fit the pretrained policy's padded widths."""
    if cfg.state_dim > base.max_state_dim or cfg.action_dim > base.max_action_dim:
        raise UserError(f"model.vla_init {cfg.spec.vla_init}: its state/action widths {base.max_state_dim}/"
                        f"{base.max_action_dim} are narrower than the data's {cfg.state_dim}/{cfg.action_dim}")


# ---------------------------------------------------------------- the policy our loop trains

class SteeredVLA(nn.Module):
    """The trainer's policy interface (loss, sample, cfg) over a steered LeRobot policy, fed from
    our shards. A subclass says how a batch becomes the model's prefix inputs (`_inputs`: the
    arguments of its forward / sample_actions before the actions) and how it is saved."""

    kind = ""           # LeRobot's policy type

    def __init__(self, cfg: PolicyConfig, views: list[str] | None, policy):
        super().__init__()
        self.cfg = cfg
        self.views = list(views or [f"view{i}" for i in range(cfg.n_views)])
        self.policy = policy
        # a tied embedding and head (pi0.5's PaliGemma) is one tensor under two names; a checkpoint
        # (safetensors) holds it under one, as save_model does, and loading it fills both
        from safetensors.torch import _remove_duplicate_names
        self._tied = {n for names in _remove_duplicate_names(self.state_dict()).values() for n in names}
        self.register_state_dict_post_hook(_drop_tied)
        self.register_load_state_dict_post_hook(_tied_not_missing)

    @property
    def model(self):
        return self.policy.model

    @property
    def noise_width(self) -> int:
        """The model's action width (max_action_dim): the data's, or a pretrained policy's padded one."""
        return self.policy.config.max_action_dim

    def _frames(self, batch: dict) -> dict:
        """Our images [B, V, S, S, 3] uint8 -> LeRobot's observation.images.<view> [B, 3, S, S] in [0, 1]."""
        if "instruction_text" not in batch:
            raise UserError(f"model.vla={self.kind} reads the instruction text: the batch carries none "
                            "(open the shards with ShardDataset(..., text=True))")
        images = batch["images"]
        if images.shape[1] != len(self.views):
            raise UserError(f"{self.kind} steered policy: trained on views {self.views}, the batch has {images.shape[1]}")
        return {f"observation.images.{v}": images[:, i].permute(0, 3, 1, 2).float() / 255
                for i, v in enumerate(self.views)}

    def _inputs(self, batch: dict) -> tuple:
        raise NotImplementedError

    def _time(self, u: torch.Tensor) -> torch.Tensor:
        """Beta(1.5, 1) * 0.999 + 0.001 (SmolVLA's and pi0.5's time) by its inverse CDF, from the step's uniforms."""
        return u.pow(1 / 1.5) * 0.999 + 0.001

    def _conditions(self, batch: dict, drop, R: int = 1):
        """The batch's WAM conditions, each sample repeated for its R noise draws."""
        rep = lambda t: t.repeat_interleave(R, dim=0) if torch.is_tensor(t) else t
        return self.model.conditioned(rep(batch.get("latents")), rep(batch.get("trajectory")), rep(drop))

    def loss(self, batch: dict, noise: torch.Tensor, u: torch.Tensor, drop=None) -> torch.Tensor:
        """The model's flow loss (velocity MSE), masked to unpadded steps and the data's action dims;
        per-sample mean, then the batch mean."""
        prefix = self._inputs(batch)
        R = noise.shape[0] // len(batch["actions"])
        rep = lambda t: [rep(x) for x in t] if isinstance(t, list) else t.repeat_interleave(R, dim=0)
        actions = batch["actions"].float()
        A = actions.shape[-1]
        actions = torch.nn.functional.pad(actions, (0, self.noise_width - A))          # as LeRobot's prepare_action
        with self._conditions(batch, drop, R):
            err = self.model.forward(*[rep(x) for x in prefix], rep(actions), noise, self._time(u))[..., :A]
        mask = (~rep(batch["action_pad"]))[..., None].expand_as(err).float()
        return ((err * mask).sum((1, 2)) / mask.sum((1, 2)).clamp(min=1)).mean()

    forward = loss

    @torch.no_grad()
    def sample(self, batch: dict, drop=None, steps: int | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The model's sample_actions (Euler from noise at t=1) -> normalised actions [B, K, A]."""
        if steps is not None and steps != self.steps:
            raise UserError(f"{self.kind} integrates {self.steps} steps (model.inference_steps)")
        prefix = self._inputs(batch)
        with self._conditions(batch, drop):
            actions = self.model.sample_actions(*prefix, noise=noise)
        return actions[..., :self.cfg.action_dim].float()

    # ------------------------------------------------------------ LeRobot's layout

    def save_lerobot(self, folder: Path, normalization) -> Path:
        """Write a LeRobot pretrained-policy folder (see the module doc); `normalization` is the shards'."""
        with outputs.staged_dir(folder, "train: LeRobot policy folder") as tmp:   # whole or not at all
            tmp.mkdir(parents=True)
            self._write_lerobot(tmp, normalization)
        return Path(folder)

    def _write_lerobot(self, folder: Path, normalization) -> None:
        from safetensors.torch import save_file
        config = self._lerobot_config()
        config._save_pretrained(folder)
        state = {k: v.detach().contiguous() for k, v in self.policy.state_dict().items()}
        save_file(_untied({k: v for k, v in state.items() if not k.startswith(STEERING)}), folder / "model.safetensors")
        steering = {k: v for k, v in state.items() if k.startswith(STEERING)}
        if steering:
            save_file(steering, folder / "steering.safetensors")
        (folder / "steering.json").write_text(json.dumps({"policy_config": self.cfg.to_dict(), "views": self.views},
                                                         indent=1, default=str))
        n = normalization     # our normalisation, whatever its mode, as LeRobot's (x - mean) / std
        stats = {"observation.state": {"mean": torch.tensor(n.state_offset), "std": torch.tensor(n.state_scale)},
                 "action": {"mean": torch.tensor(n.action_offset), "std": torch.tensor(n.action_scale)}}
        for pipeline in self._processors(config, stats):
            pipeline.save_pretrained(folder)


def _drop_tied(module: SteeredVLA, state: dict, prefix: str, _meta) -> None:
    for name in module._tied:
        state.pop(prefix + name, None)


def _tied_not_missing(module: SteeredVLA, keys) -> None:
    keys.missing_keys[:] = [k for k in keys.missing_keys if not any(k.endswith(n) for n in module._tied)]


def _untied(state: dict) -> dict:
    """One name per shared tensor (a tied embedding and head), the one safetensors' save_model keeps,
    which LeRobot's save_pretrained uses: the file is the one LeRobot itself would write."""
    from safetensors.torch import _remove_duplicate_names
    for names in _remove_duplicate_names(state).values():
        for name in names:
            del state[name]
    return state


def steering_meta(folder: Path) -> tuple[PolicyConfig, list[str]]:
    try:
        meta = json.loads((folder / "steering.json").read_text())
    except FileNotFoundError:
        raise UserError(f"{folder}: not a steered LeRobot VLA folder (no steering.json)") from None
    return PolicyConfig.from_dict(meta["policy_config"]), meta["views"]


def load_weights(policy, folder: Path, steering: PolicyConfig) -> None:
    """model.safetensors (every base key) and steering.safetensors (every steering key) into `policy`."""
    from safetensors.torch import load_file, load_model
    missing, unexpected = load_model(policy, folder / "model.safetensors", strict=False)
    if unexpected or [k for k in missing if not k.startswith(STEERING)]:
        raise UserError(f"{folder / 'model.safetensors'}: not this policy's weights (missing {missing[:3]}, "
                        f"unexpected {unexpected[:3]})")
    if steering.spec.priors != "none":
        keys = policy.load_state_dict(load_file(folder / "steering.safetensors"), strict=False)
        if keys.unexpected_keys or [k for k in keys.missing_keys if k.startswith(STEERING)]:
            raise UserError(f"{folder / 'steering.safetensors'}: not the steering of {folder / 'steering.json'} "
                            f"(missing {keys.missing_keys[:3]}, unexpected {keys.unexpected_keys[:3]})")
