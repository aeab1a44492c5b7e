"""The World Pilot policy, one module whose forward mirrors the paper's diagram:

    images, instruction, proprio --backbone--> H
    WAM latent Z    --latent steering-->  H' = LayerNorm(H + CrossAttn(H, D)),  D = Linear(Z_v) + future tag
    WAM trajectory  --action steering-->  one prior token = MLP(align_K(A_w))
    [state][prior][future queries][noisy actions] --DiT head, cross-attending H'--> A_hat

Flow matching with the clean-action parameterisation: x_tau = tau*A + (1-tau)*eps, the head
predicts A_hat, the loss is the MSE of the implied velocity (A_hat - x_tau)/max(1-tau, 0.05)
against (A - x_tau)/max(1-tau, 0.05), masked to real action dims and unpadded steps;
tau = (0.999 - Beta(1.5, 1))/0.999. Inference integrates 4 Euler steps from noise at tau=0.

WAM-condition dropout: `sample` mode drops both priors per sample and puts learned null
tokens in their place (so the policy also runs without a WAM); `batch` mode is the
reference's one coin per step that skips the priors (no cross-attention, one token fewer).

Backbone: anything with `forward(images, instruction, state) -> H [B, L, d_model]` fits (or
`-> (H, pad)`, pad [B, L] True where H is padding the head must not attend);
`ConvBackbone` is the small embedded default, `model.backbone: hf:REPO@REV` a Hugging Face VLM
(SmolVLM, Qwen-VL, PaliGemma; wp_data/train/vlm.py) whose hidden states are projected to d_model.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from wp_data.core.errors import UserError
from wp_data.train.recipe import ModelSpec


@dataclass
class PolicyConfig:
    """ModelSpec plus the data shapes (from the shard manifest); saved with every run."""
    spec: ModelSpec
    image_size: int
    n_views: int
    state_dim: int
    action_dim: int
    horizon: int
    instruction_dim: int
    latent_shape: list[int] | None = None       # [V, C, h, w] per row
    trajectory_shape: list[int] | None = None   # [H, A_w]
    backbone_weights: dict | None = None        # a VLM backbone's resolved weights (wp_data.train.vlm)
    vla_init_weights: dict | None = None        # model.vla_init's resolved pretrained policy (the same record)

    @property
    def uses_latent(self) -> bool:
        return self.spec.priors in ("both", "latent")

    @property
    def uses_action(self) -> bool:
        return self.spec.priors in ("both", "action")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["spec"] = self.spec.model_dump()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        d = {k: v for k, v in d.items() if k != "action_dim_mask"}        # written by runs before 2026-12
        return cls(**{**d, "spec": ModelSpec.model_validate(d["spec"])})   # older runs' backbone was "conv"


# ---------------------------------------------------------------- backbone

class ConvEncoder(nn.Module):
    """One camera view -> a grid of tokens (stride 16) with learned positions."""

    def __init__(self, image_size: int, channels: list[int], d_model: int):
        super().__init__()
        layers, c_in = [], 3
        for c in [*channels, d_model]:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        grid = image_size
        for _ in range(len(channels) + 1):
            grid = (grid + 1) // 2
        self.pos = nn.Parameter(torch.randn(grid * grid, d_model) * 0.02)

    def forward(self, img: torch.Tensor) -> torch.Tensor:       # [B, S, S, 3] uint8
        x = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        return self.net(x).flatten(2).transpose(1, 2) + self.pos


def transformer(d: int, heads: int, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d, heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ConvBackbone(nn.Module):
    """Per-view conv encoders + instruction embedding + proprio, fused by a transformer -> H."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.spec.d_model
        self.views = nn.ModuleList(ConvEncoder(cfg.image_size, cfg.spec.conv_channels, d)
                                   for _ in range(cfg.n_views))
        self.view_tag = nn.Parameter(torch.randn(cfg.n_views, d) * 0.02)
        self.language = nn.Linear(cfg.instruction_dim, d)
        self.proprio = nn.Linear(cfg.state_dim, d)
        self.fuse = transformer(d, cfg.spec.n_heads, cfg.spec.backbone_layers)
        self.norm = nn.LayerNorm(d)

    def forward(self, images: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        tokens = [enc(images[:, v]) + self.view_tag[v] for v, enc in enumerate(self.views)]
        tokens += [self.language(instruction)[:, None], self.proprio(state)[:, None]]
        return self.norm(self.fuse(torch.cat(tokens, dim=1)))


def backbone(cfg: PolicyConfig) -> nn.Module:
    """The recipe's backbone: `conv`, or a Hugging Face VLM (imported only then)."""
    if cfg.spec.backbone == "conv":
        return ConvBackbone(cfg)
    from wp_data.train.vlm import VlmBackbone
    return VlmBackbone(cfg)


# ---------------------------------------------------------------- the two WAM priors

class LatentSteering(nn.Module):
    """Future-scene latent -> tokens D; H' = LayerNorm(H + out_proj(CrossAttn(q=H, kv=D)))."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.spec.d_model
        views, *per_view = cfg.latent_shape
        self.dynamics = nn.Linear(math.prod(per_view), d)
        self.future_tag = nn.Parameter(torch.randn(d) * 0.02)
        self.null = nn.Parameter(torch.randn(views, d) * 0.02)        # sample-mode dropout
        self.attn = nn.MultiheadAttention(d, cfg.spec.n_heads, batch_first=True)
        self.norm = nn.LayerNorm(d)

    def forward(self, H: torch.Tensor, latents: torch.Tensor | None, drop: torch.Tensor | None) -> torch.Tensor:
        if latents is None:
            D = self.null.expand(H.shape[0], -1, -1)
        else:
            D = self.dynamics(latents.flatten(2).to(H.dtype)) + self.future_tag
            if drop is not None:
                D = torch.where(drop[:, None, None], self.null.to(D.dtype), D)
        out, _ = self.attn(H, D, D, need_weights=False)
        return self.norm(H + out)


class ActionSteering(nn.Module):
    """Anticipated trajectory, aligned to K, flattened, MLP (K*A -> 512 -> ReLU -> d) -> ONE token."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.horizon, self.align = cfg.horizon, cfg.spec.trajectory_align
        a = cfg.trajectory_shape[-1]
        self.mlp = nn.Sequential(nn.Linear(cfg.horizon * a, cfg.spec.prior_hidden), nn.ReLU(),
                                 nn.Linear(cfg.spec.prior_hidden, cfg.spec.d_model))
        self.null = nn.Parameter(torch.randn(cfg.spec.d_model) * 0.02)

    def aligned(self, traj: torch.Tensor) -> torch.Tensor:
        traj, K = traj.float(), self.horizon
        if self.align == "resample":      # the paper: resample the WAM chunk onto K steps
            return F.interpolate(traj.transpose(1, 2), size=K, mode="linear", align_corners=True).transpose(1, 2)
        if traj.shape[1] < K:             # the public code: truncate (repeat the last step if short)
            traj = torch.cat([traj, traj[:, -1:].expand(-1, K - traj.shape[1], -1)], dim=1)
        return traj[:, :K]

    def forward(self, traj: torch.Tensor | None, drop: torch.Tensor | None, batch: int) -> torch.Tensor:
        if traj is None:
            return self.null.expand(batch, 1, -1)
        tok = self.mlp(self.aligned(traj).flatten(1))[:, None]
        if drop is not None:
            tok = torch.where(drop[:, None, None], self.null.to(tok.dtype), tok)
        return tok


# ---------------------------------------------------------------- flow-matching head

def timestep_embedding(tau: torch.Tensor, d: int) -> torch.Tensor:
    half = d // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device) / half)
    args = 1000.0 * tau[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class DiTBlock(nn.Module):
    """adaLN-Zero self-attention + cross-attention to H' + MLP, modulated by tau."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False)
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm_x = nn.LayerNorm(d)
        self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.ada = nn.Linear(d, 6 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, H: torch.Tensor,
                pad: torch.Tensor | None = None) -> torch.Tensor:
        s1, g1, b1, s2, g2, b2 = self.ada(F.silu(c))[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + g1) + s1
        x = x + b1 * self.self_attn(h, h, h, need_weights=False)[0]
        x = x + self.cross_attn(self.norm_x(x), H, H, key_padding_mask=pad, need_weights=False)[0]
        return x + b2 * self.mlp(self.norm2(x) * (1 + g2) + s2)


class FlowHead(nn.Module):
    """[state][prior][future queries][noisy actions] -> clean actions A_hat [B, K, A]."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d, K = cfg.spec.d_model, cfg.horizon
        self.state = nn.Linear(cfg.state_dim, d)
        self.future = nn.Parameter(torch.randn(cfg.spec.future_queries, d) * 0.02)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(K, d) * 0.02)
        self.time = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.spec.n_heads) for _ in range(cfg.spec.head_layers))
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.ada = nn.Linear(d, 2 * d)
        self.action_out = nn.Linear(d, cfg.action_dim)
        self.d, self.K = d, K

    def forward(self, x_tau, tau, state, prior, H, pad=None) -> torch.Tensor:
        B = x_tau.shape[0]
        seq = [self.state(state)[:, None]]
        if prior is not None:                              # context only, never denoised
            seq.append(prior)
        seq += [self.future.expand(B, -1, -1), self.action_in(x_tau) + self.action_pos]
        x = torch.cat(seq, dim=1)
        c = self.time(timestep_embedding(tau, self.d))
        for block in self.blocks:
            x = block(x, c, H, pad)
        shift, scale = self.ada(F.silu(c))[:, None].chunk(2, dim=-1)
        return self.action_out(self.norm(x[:, -self.K:]) * (1 + scale) + shift)


# ---------------------------------------------------------------- the policy

def sample_tau(u: torch.Tensor) -> torch.Tensor:
    """tau = (0.999 - Beta(1.5, 1)) / 0.999, from uniforms u (Beta(a, 1) = u**(1/a))."""
    return (0.999 - u.pow(1 / 1.5)) / 0.999


def _forked(module: type[nn.Module], cfg: PolicyConfig) -> nn.Module:
    """`module(cfg)` initialised without moving the caller's RNG on."""
    with torch.random.fork_rng(devices=[]):
        return module(cfg)


class WorldPilotPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = backbone(cfg)
        self.head = FlowHead(cfg)
        # each pathway draws its init from a fork of the RNG, so under one seed the four
        # `priors` variants start from the same backbone and head (and a pathway two variants
        # share from the same weights): the ablation compares pathways, not initialisations
        self.latent_steering = _forked(LatentSteering, cfg) if cfg.uses_latent else None
        self.action_steering = _forked(ActionSteering, cfg) if cfg.uses_action else None

    def encode(self, batch: dict, drop: torch.Tensor | str | None):
        """Backbone -> latent steering -> action steering. drop: None (keep priors), a bool
        tensor [B] (sample mode: those samples get null tokens) or "skip" (batch mode / no WAM)."""
        H, prior, _ = self.encode_padded(batch, drop)
        return H, prior

    def encode_padded(self, batch: dict, drop: torch.Tensor | str | None):
        """`encode`, plus H's key padding mask [B, L] (None when the backbone pads nothing)."""
        if getattr(self.backbone, "wants_text", False):     # a VLM reads the words themselves
            if "instruction_text" not in batch:
                raise UserError("the VLM backbone needs the instruction text: the batch carries none "
                                "(open the shards with ShardDataset(..., text=True))")
            instruction = batch["instruction_text"]
        else:
            instruction = batch["instruction"]
        H = self.backbone(batch["images"], instruction, batch["state"])
        H, pad = H if isinstance(H, tuple) else (H, None)
        if drop == "skip":
            return H, None, pad
        if self.latent_steering is not None:
            H = self.latent_steering(H, batch.get("latents"), drop)
        prior = None
        if self.action_steering is not None:
            prior = self.action_steering(batch.get("trajectory"), drop, H.shape[0])
        return H, prior, pad

    def loss(self, batch: dict, noise: torch.Tensor, u: torch.Tensor,
             drop: torch.Tensor | str | None = None) -> torch.Tensor:
        """Flow loss; noise [B*R, K, A] and u [B*R] come from the trainer (R noise draws)."""
        H, prior, pad = self.encode_padded(batch, drop)
        R = noise.shape[0] // H.shape[0]
        rep = lambda t: None if t is None else t.repeat_interleave(R, dim=0)
        A, tau = rep(batch["actions"]), sample_tau(u)
        t = tau[:, None, None]
        x_tau = t * A + (1 - t) * noise
        A_hat = self.head(x_tau, tau, rep(batch["state"]), rep(prior), rep(H), rep(pad))
        w = 1.0 / (1 - t).clamp(min=0.05)
        err = ((A_hat.float() - x_tau) * w - (A - x_tau) * w) ** 2
        mask = (~rep(batch["action_pad"]))[..., None].expand_as(err).float()
        # per-sample mean, then the batch mean: every sample weighs the same, so rank means
        # average to the global-batch mean under DDP
        return ((err * mask).sum((1, 2)) / mask.sum((1, 2)).clamp(min=1)).mean()

    forward = loss     # DDP synchronises gradients through forward()

    @torch.no_grad()
    def sample(self, batch: dict, drop: torch.Tensor | str | None = None, steps: int | None = None,
               noise: torch.Tensor | None = None) -> torch.Tensor:
        """Euler integration from noise at tau=0 -> normalised actions [B, K, A]."""
        steps = steps or self.cfg.spec.inference_steps
        H, prior, pad = self.encode_padded(batch, drop)
        B = H.shape[0]
        x = noise if noise is not None else torch.randn(B, self.cfg.horizon, self.cfg.action_dim, device=H.device)
        for i in range(steps):
            tau = torch.full((B,), i / steps, device=H.device)
            A_hat = self.head(x, tau, batch["state"], prior, H, pad).float()
            x = x + (A_hat - x) / max(1 - i / steps, 0.05) / steps
        return x
