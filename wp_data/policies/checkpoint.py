"""A trained run folder as a policy that acts on live observations.

`load_policy(RUN, wam=...)` needs nothing but the run folder (policy_config.json, the shard
manifest with the normalisation and task table, the latest checkpoint; EMA weights when
the run kept them) and, when the policy uses WAM priors, a WAM to query online from the
live observation: a tiny-WAM directory or a `ws://host:port` Cosmos-protocol server. The
WAM is fed through the same WAM input transform as precompute (`LivePriors`): the cached
views by their camera names, flipped when live frames are stored otherwise than the WAM
expects, the state mapped to the WAM's proprio. Without a WAM the priors are dropped the
way training dropped them (null tokens in `sample` mode, skipped in `batch` mode).

    obs = {CAMERA: HxWx3 uint8 (upright) for each camera of the dataset, "state": the dataset's
           state (its dim), "instruction": "put the bowl on the plate"}
    policy.act(obs) -> np.ndarray [K, action dim] un-normalised actions

What the policy takes and gives is declared by `policy.io` (wp_data.policies.io), built
from the shard manifest: the cameras, the state and action names and dims, the normalisation.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from wp_data.core.errors import UserError
from wp_data.train.checkpoints import latest_checkpoint
from wp_data.train.policy import PolicyConfig, WorldPilotPolicy
from wp_data.policies.io import PolicyIO
from wp_data.shards import ShardManifest, embed_instruction, resize_square_bilinear
from wp_data.wam.interface import Wam
from wp_data.wam.live import LivePriors, live_cameras
from wp_data.wam.open import open_wam

log = logging.getLogger(__name__)


class Policy:
    """reset() at an episode start; act(obs) -> [K, A] actions in the robot's units.

    `model`: our WorldPilotPolicy or a steered LeRobot VLA (wp_data.train.steered_vla), each with
    `cfg` and `sample(batch, drop, noise=)` over the same batch keys (images, state, instruction
    embedding and text, latents, trajectory). `image_orientation`: how the live frames are stored
    (the simulator's are upright)."""

    def __init__(self, model: WorldPilotPolicy | torch.nn.Module, manifest: ShardManifest, wam: Wam | None = None, seed: int = 0,
                 image_orientation: str = "upright"):
        self.model, self.manifest, self.wam, self.seed = model.eval(), manifest, wam, seed
        self.cfg: PolicyConfig = model.cfg
        self.io = PolicyIO.from_manifest(manifest)
        self.device = next(model.parameters()).device
        self.priors = None if wam is None else LivePriors(wam, live_cameras(manifest.wam), self.cfg.state_dim,
                                                          image_orientation)
        self.seconds = {"wam": 0.0}   # time in WAM calls so far (the evaluator's profile)
        self.reset()

    @property
    def metadata(self) -> dict:
        return {"horizon": self.cfg.horizon, **self.io.describe(), "priors": self.cfg.spec.priors,
                "wam": bool(self.wam)}

    def reset(self) -> None:
        self._noise = torch.Generator().manual_seed(self.seed)

    def act(self, obs: dict) -> np.ndarray:
        batch = self._batch(obs)
        drop = None
        if self.cfg.spec.priors != "none":
            if self.wam is None:
                drop = "skip" if self.cfg.spec.dropout_mode == "batch" else torch.ones(1, dtype=torch.bool)
            else:
                start = time.perf_counter()
                batch.update(self._priors(obs))
                self.seconds["wam"] += time.perf_counter() - start
        noise = torch.randn(1, self.cfg.horizon, getattr(self.model, "noise_width", self.cfg.action_dim),
                            generator=self._noise)
        with torch.no_grad():
            out = self.model.sample({k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()},
                                    drop=drop if not torch.is_tensor(drop) else drop.to(self.device),
                                    noise=noise.to(self.device))
        return self.io.actions(out[0].float().cpu().numpy())

    def _batch(self, obs: dict) -> dict:
        obs = self.io.observation(obs)
        size = self.manifest.image_size
        images = np.stack([resize_square_bilinear(np.asarray(obs[v], np.uint8), size) for v in self.io.cameras])
        state = obs["state"]
        return {"images": torch.from_numpy(images)[None], "state": torch.from_numpy(state)[None],
                "instruction": torch.from_numpy(embed_instruction(obs["instruction"]))[None],
                "instruction_text": [str(obs["instruction"])]}      # the words, for a VLM backbone

    def _priors(self, obs: dict) -> dict:
        out = self.priors(obs)
        return {"latents": torch.from_numpy(np.asarray(out.latents, np.float32)),
                "trajectory": torch.from_numpy(np.asarray(out.trajectory, np.float32))}


def check_wam(manifest: ShardManifest, wam: Wam) -> None:
    """Refuse an online WAM other than the one whose cache the policy was trained on."""
    trained = manifest.wam or {}
    spec = wam.spec
    if trained.get("latent_shape") and list(spec.latent_shape) != list(trained["latent_shape"]):
        raise UserError(f"WAM {spec.name}: latent shape {spec.latent_shape}, the policy was trained on "
                        f"{trained['latent_shape']}")
    if trained.get("name") and trained["name"] != spec.name:
        raise UserError(f"WAM {spec.name!r} is not the WAM the policy was trained with ({trained['name']!r})")
    if trained.get("weights_sha256") and spec.weights_sha256 and trained["weights_sha256"] != spec.weights_sha256:
        raise UserError(f"WAM {spec.name}: weights {spec.weights_sha256[:12]} differ from training's "
                        f"{trained['weights_sha256'][:12]}")


def trained_priors(run_dir: str | Path) -> str:
    """Which WAM priors a run was trained with (`model.priors`): both, latent, action or none."""
    try:
        return PolicyConfig.from_dict(json.loads((Path(run_dir) / "policy_config.json").read_text())).spec.priors
    except FileNotFoundError:
        raise UserError(f"run {run_dir}: not a training run folder (missing policy_config.json)") from None


def trained_image_size(run_dir: str | Path) -> int | None:
    """The frame size a run's policy consumes (its shards' image size); None when `run_dir`
    is not a training run folder."""
    try:
        return int(json.loads((Path(run_dir) / "policy_config.json").read_text())["image_size"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def check_priors(run_dir: str | Path, wam, no_priors: bool) -> None:
    """Refuse to run a policy trained with WAM priors without a WAM, unless the user says so."""
    priors = trained_priors(run_dir)
    if priors != "none" and wam is None and not no_priors:
        raise UserError(f"run {run_dir}: trained with WAM priors (model.priors={priors}); pass --wam WAM "
                        "(the WAM its cache came from: a tiny-WAM folder or ws://HOST:PORT), or --no-priors "
                        "to run it with the priors dropped as in condition dropout")


def load_policy(run_dir: str | Path, wam: str | Path | Wam | None = None, device: str = "cpu", ema: bool = True,
                image_orientation: str = "upright") -> Policy:
    """The latest checkpoint of a run folder as a Policy; `wam` is a WAM_DIR, ws:// URL or open Wam;
    `image_orientation` says how the live frames it will be given are stored."""
    run = Path(run_dir)
    try:
        cfg = PolicyConfig.from_dict(json.loads((run / "policy_config.json").read_text()))
        manifest = ShardManifest.model_validate_json((run / "shards_manifest.json").read_text())
    except FileNotFoundError as e:
        raise UserError(f"run {run}: not a training run folder (missing {Path(e.filename).name})") from None
    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise UserError(f"run {run}: no checkpoint yet (checkpoints/latest.json)")
    weights = ckpt / "ema.safetensors" if ema and (ckpt / "ema.safetensors").exists() else ckpt / "model.safetensors"
    if cfg.spec.vla != "none":      # a LeRobot VLA under the steering, built as the trainer built it
        from wp_data.train.steered_vla import steered_from_run
        model = steered_from_run(cfg, manifest.views, load_file(weights))
    else:
        model = WorldPilotPolicy(cfg)
        model.load_state_dict(load_file(weights))
    model.to(device)
    if cfg.spec.priors != "none" and wam is not None:
        if isinstance(wam, (str, Path)):
            wam = open_wam(str(wam), batch_size=1)
        check_wam(manifest, wam)
    elif cfg.spec.priors != "none":
        log.warning("policy %s uses WAM priors but runs without a WAM: priors dropped (%s mode)",
                    run, cfg.spec.dropout_mode)
    return Policy(model, manifest, wam if cfg.spec.priors != "none" else None, image_orientation=image_orientation)
