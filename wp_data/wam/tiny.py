"""The embedded tiny WAM: a small world-action model that trains on CPU in minutes.

Per view, a convolutional encoder maps the image to a latent map (the role of Cosmos's
VAE latent) and a decoder maps it back (so the latent must keep the scene). A dynamics
network predicts the latent `horizon` steps ahead from the current latents, conditioned
(FiLM) on the instruction (hashed bag of words, no tokenizer download) and proprio; an
action head predicts the normalised [horizon, action_dim] chunk and a value head the
episode progress. Weights: `weights.safetensors`; everything else: `config.json`.
"""
from __future__ import annotations

import functools
import json
import re
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from wp_data.core.errors import UserError
from wp_data.wam.interface import WAM_VIEWS, WamBackend, WamBatch, WamOutput, WamSpec

WEIGHTS, CONFIG = "weights.safetensors", "config.json"


@dataclass
class TinyWamConfig:
    image_size: int = 32
    latent_channels: int = 8
    width: int = 32
    horizon: int = 16
    action_dim: int | None = None      # the dataset's action size (`wam train` fills it in)
    proprio_dim: int | None = None     # the dataset's state size; None: no proprio
    views: list[str] = field(default_factory=lambda: list(WAM_VIEWS))
    # view -> the dataset image key it was trained on: `wam train` records it once, precompute
    # reuses it (and refuses another); empty in configs from before it was kept
    view_keys: dict[str, str] = field(default_factory=dict)
    vocab_buckets: int = 512
    cond_dim: int = 64
    hidden: int = 256
    trajectory_normalisation: dict = field(default_factory=dict)

    @property
    def latent_size(self) -> int:
        return self.image_size // 4


@functools.lru_cache(maxsize=4096)   # an episode repeats one instruction on every frame
def instruction_tokens(text: str, buckets: int) -> tuple[int, ...]:
    """Hashed bag of words: stable across processes (crc32, not Python's salted hash)."""
    words = re.findall(r"[a-z0-9]+", text.lower()) or [""]
    return tuple(zlib.crc32(w.encode()) % buckets for w in words)


class FiLMBlock(nn.Module):
    def __init__(self, width: int, cond_dim: int):
        super().__init__()
        self.conv1, self.conv2 = nn.Conv2d(width, width, 3, padding=1), nn.Conv2d(width, width, 3, padding=1)
        self.film = nn.Linear(cond_dim, 2 * width)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond)[:, :, None, None].chunk(2, dim=1)
        h = F.gelu(self.conv1(x)) * (1 + scale) + shift
        return x + self.conv2(F.gelu(h))


class TinyWamNet(nn.Module):
    def __init__(self, cfg: TinyWamConfig):
        super().__init__()
        if not cfg.action_dim:
            raise UserError("tiny WAM: action_dim is not set (`wam train` takes it from the dataset's action feature)")
        self.cfg = cfg
        w, c, v = cfg.width, cfg.latent_channels, len(cfg.views)
        self.encoders = nn.ModuleList(nn.Sequential(
            nn.Conv2d(3, w, 4, 2, 1), nn.GELU(), nn.Conv2d(w, w, 4, 2, 1), nn.GELU(), nn.Conv2d(w, c, 3, padding=1))
            for _ in range(v))
        self.decoders = nn.ModuleList(nn.Sequential(
            nn.Conv2d(c, w, 3, padding=1), nn.GELU(), nn.ConvTranspose2d(w, w, 4, 2, 1), nn.GELU(),
            nn.ConvTranspose2d(w, 3, 4, 2, 1)) for _ in range(v))
        self.words = nn.EmbeddingBag(cfg.vocab_buckets, cfg.cond_dim, mode="mean")
        self.proprio = nn.Linear(cfg.proprio_dim, cfg.cond_dim) if cfg.proprio_dim else None
        self.cond = nn.Sequential(nn.GELU(), nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.dyn_in = nn.Conv2d(v * c, w, 3, padding=1)
        self.dyn_blocks = nn.ModuleList(FiLMBlock(w, cfg.cond_dim) for _ in range(2))
        self.dyn_out = nn.Conv2d(w, v * c, 3, padding=1)
        flat = w * (cfg.latent_size // 2) ** 2
        self.head = nn.Sequential(nn.Linear(flat + cfg.cond_dim, cfg.hidden), nn.GELU())
        self.action = nn.Linear(cfg.hidden, cfg.horizon * cfg.action_dim)
        self.value = nn.Linear(cfg.hidden, 1)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """[B, V, 3, S, S] in [0, 1] -> latents [B, V, C, S/4, S/4]."""
        return torch.stack([enc(images[:, i]) for i, enc in enumerate(self.encoders)], dim=1)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return torch.stack([torch.sigmoid(dec(latents[:, i])) for i, dec in enumerate(self.decoders)], dim=1)

    def condition(self, tokens: torch.Tensor, offsets: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        cond = self.words(tokens, offsets)
        if self.proprio is not None:
            cond = cond + self.proprio(proprio)
        return self.cond(cond)

    def forward(self, latents: torch.Tensor, cond: torch.Tensor):
        """Current latents + condition -> (future latents, normalised chunk, value)."""
        b, v, c, h, w = latents.shape
        x = self.dyn_in(latents.reshape(b, v * c, h, w))
        for block in self.dyn_blocks:
            x = block(x, cond)
        future = latents + self.dyn_out(F.gelu(x)).reshape(b, v, c, h, w)
        feat = self.head(torch.cat([F.avg_pool2d(x, 2).flatten(1), cond], dim=1))
        chunk = torch.tanh(self.action(feat)).reshape(b, self.cfg.horizon, self.cfg.action_dim)
        return future, chunk, torch.sigmoid(self.value(feat)).squeeze(1)


def preprocess(images: np.ndarray, size: int, crop: float = 1.0, flip: bool = False) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, size, size] in [0, 1] (rotate 180, centre crop, resize)."""
    x = torch.from_numpy(np.array(images, dtype=np.uint8)).permute(0, 3, 1, 2).float() / 255.0  # owned copy
    if flip:
        x = torch.flip(x, dims=(2, 3))
    if crop < 1.0:
        hh, ww = x.shape[2:]
        ch, cw = round(hh * crop ** 0.5), round(ww * crop ** 0.5)
        top, left = (hh - ch) // 2, (ww - cw) // 2
        x = x[:, :, top:top + ch, left:left + cw]
    if x.shape[2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


class TinyWam(WamBackend):
    """The tiny WAM as a `Wam` backend (CPU, no gradients), `batch_size` frames per pass."""

    name = "wp_data/tiny-wam"
    max_batch = 256

    def __init__(self, net: TinyWamNet, weights_sha256: str | None = None, preprocessing: dict | None = None,
                 batch_size: int = 32):
        self.net = net.eval()
        self.batch_size = max(1, min(batch_size, self.max_batch))
        cfg = net.cfg
        self.preprocessing = preprocessing or {"size": cfg.image_size, "crop": 1.0, "flip": False,
                                               "image_orientation": "upright"}
        self.spec = WamSpec(
            name=self.name, horizon=cfg.horizon, action_dim=cfg.action_dim,
            latent_shape=[len(cfg.views), cfg.latent_channels, cfg.latent_size, cfg.latent_size],
            views=list(cfg.views), view_keys=dict(cfg.view_keys), proprio_dim=cfg.proprio_dim, weights_sha256=weights_sha256,
            preprocessing=self.preprocessing, trajectory_normalisation=cfg.trajectory_normalisation,
            max_batch=self.max_batch)

    @classmethod
    def load(cls, wam_dir: str | Path, batch_size: int = 32) -> "TinyWam":
        from safetensors.torch import load_file
        from wp_data.core.outputs import sha256_file

        d = Path(wam_dir)
        if not (d / CONFIG).exists() or not (d / WEIGHTS).exists():
            raise UserError(f"{d}: not a tiny WAM directory (needs {CONFIG} and {WEIGHTS}; make one with "
                            "`wp-data wam train`)")
        doc = json.loads((d / CONFIG).read_text())
        net = TinyWamNet(TinyWamConfig(**doc["model"]))
        try:
            net.load_state_dict(load_file(d / WEIGHTS))
        except (RuntimeError, OSError) as e:
            raise UserError(f"{d / WEIGHTS}: does not match {CONFIG}: {str(e).splitlines()[0]}") from None
        return cls(net, sha256_file(d / WEIGHTS), doc.get("preprocessing"), batch_size)

    def save(self, wam_dir: str | Path, extra: dict | None = None) -> None:
        from safetensors.torch import save_file
        from wp_data.core.outputs import sha256_file

        d = Path(wam_dir)
        d.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.net.state_dict().items()}, d / f".{WEIGHTS}.tmp")
        (d / f".{WEIGHTS}.tmp").replace(d / WEIGHTS)
        doc = {"model": asdict(self.net.cfg), "preprocessing": self.preprocessing, **(extra or {})}
        (d / f".{CONFIG}.tmp").write_text(json.dumps(doc, indent=2) + "\n")
        (d / f".{CONFIG}.tmp").replace(d / CONFIG)
        self.spec.weights_sha256 = sha256_file(d / WEIGHTS)

    def images(self, batch: WamBatch) -> torch.Tensor:
        """Preprocessed views [B, V, 3, S, S] in the spec's view order."""
        p = self.preprocessing
        missing = [v for v in self.spec.views if v not in batch.images]
        if missing:
            raise UserError(f"{self.name}: batch lacks views {missing} (has {list(batch.images)})")
        return torch.stack([preprocess(batch.images[v], p["size"], p.get("crop", 1.0), p.get("flip", False))
                            for v in self.spec.views], dim=1)

    def condition(self, batch: WamBatch) -> torch.Tensor:
        """Instruction (hashed words) + proprio -> condition [B, cond_dim]."""
        cfg = self.net.cfg
        tokens = [instruction_tokens(t, cfg.vocab_buckets) for t in batch.instructions]
        offsets = torch.tensor(np.cumsum([0] + [len(t) for t in tokens[:-1]]), dtype=torch.long)
        flat = torch.tensor([i for t in tokens for i in t], dtype=torch.long)
        proprio = None
        if cfg.proprio_dim:
            if batch.proprio is None or batch.proprio.shape[1:] != (cfg.proprio_dim,):
                got = None if batch.proprio is None else batch.proprio.shape
                raise UserError(f"{self.name}: needs proprio [B, {cfg.proprio_dim}], got {got}")
            proprio = torch.from_numpy(np.array(batch.proprio, np.float32))   # owned: msgpack arrays are read-only
        return self.net.condition(flat, offsets, proprio)

    def predict(self, batch: WamBatch) -> WamOutput:
        """Every frame of `batch`, in forward passes of `batch_size` frames."""
        parts = [self._forward(batch.slice(s, s + self.batch_size))[0] for s in range(0, len(batch), self.batch_size)]
        return WamOutput.concat(parts)

    @torch.inference_mode()
    def predict_with_images(self, batch: WamBatch) -> tuple[WamOutput, dict[str, np.ndarray]]:
        """One pass over `batch`, plus the decoded future image of each view (the server's
        future_primary / future_wrist)."""
        out, future = self._forward(batch)
        pixels = (self.net.decode(future).permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8).numpy()
        return out, {v: pixels[:, i] for i, v in enumerate(self.spec.views)}

    @torch.inference_mode()
    def _forward(self, batch: WamBatch) -> tuple[WamOutput, torch.Tensor]:
        future, chunk, value = self.net(self.net.encode(self.images(batch)), self.condition(batch))
        return WamOutput(future.numpy(), chunk.numpy(), value.numpy()), future
