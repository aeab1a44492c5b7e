"""A LeRobot pretrained-policy folder as an `EvalPolicy` (ACT, Diffusion, SmolVLA, pi0.5, ...).

The folder is what `lerobot-train` saves as `checkpoints/<step>/pretrained_model` (or
`save_pretrained` writes): config.json, model.safetensors and the policy's pre- and
post-processor pipelines (policy_preprocessor.json, policy_postprocessor.json and their
state files). Everything is loaded with LeRobot's own API, and each query runs as LeRobot's
own rollout does (lerobot.rollout.inference.sync): `prepare_observation_for_inference`,
the preprocessor (normalisation, tokenising), the policy, the postprocessor (back to the
robot's units).

Our observation (each camera by name HxWx3 uint8 upright, "state", "instruction") maps
onto the policy's input features by the names in its config: `observation.images.<cam>`
(or `observation.image`, camera `image`) takes the env's camera `<cam>`, found through the
env's embodiment (`rendered`, its aliases: a LeRobot LIBERO dataset's `image` and
`wrist_image` are our `agentview` and `wrist`); `observation.state` takes "state"; `task`
the instruction. Frames are resized to the feature's (H, W) when rendered at another size.

A chunk policy (no temporal ensembling, one observation step, no observation queue: ACT,
SmolVLA, pi0.5) answers its first `n_action_steps` actions at once, as its `select_action`
queue would hand them out, so the evaluator renders only before each query; any other
(Diffusion's observation history, ACT with temporal ensembling) goes through
`select_action` once per step.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import sim_cameras
from wp_data.policies.io import ActionChunk, CheckState, PolicyIO, compose
from wp_data.sim.envs import Embodiment, SimEnv

FILES = ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")


def is_lerobot_folder(path: str | Path) -> bool:
    """Whether `path` looks like a LeRobot pretrained-policy folder (config.json naming a policy type)."""
    import json
    config = Path(path) / "config.json"
    try:
        return config.is_file() and "type" in json.loads(config.read_text())
    except (OSError, ValueError):
        return False


def image_size(folder: str | Path) -> int | None:
    """The frame size the policy in `folder` takes (its image features' largest side), None
    when it takes no images or the folder cannot be read."""
    import json
    try:
        features = json.loads((Path(folder) / "config.json").read_text()).get("input_features") or {}
    except (OSError, ValueError):
        return None
    sides = [max(f["shape"][1:]) for f in features.values() if f.get("type") == "VISUAL" and len(f.get("shape", ())) == 3]
    return max(sides) if sides else None


def _camera(key: str) -> str:
    """The camera a LeRobot image feature names: observation.images.<cam> -> <cam>, observation.image -> image."""
    return key.removeprefix("observation.images.") if key.startswith("observation.images.") else key.removeprefix("observation.")


def load(folder: Path, device: str | None = None) -> tuple:
    """(config, policy, preprocessor, postprocessor) of a LeRobot pretrained-policy folder, by
    LeRobot's own loaders, on `device` (default: the config's, else the CPU where it has no CUDA)."""
    missing = [f for f in FILES if not (folder / f).is_file()]
    if missing:
        raise UserError(f"LeRobot policy {folder}: not a LeRobot pretrained-policy folder, it lacks {missing} "
                        f"(lerobot-train saves one as OUT/checkpoints/last/pretrained_model)")
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    try:
        config = PreTrainedConfig.from_pretrained(folder)
    except Exception as e:   # draccus names the field it could not parse
        raise UserError(f"{folder / 'config.json'}: LeRobot cannot read it ({e})") from None
    config.device = device or ("cpu" if config.device == "cuda" and not torch.cuda.is_available() else config.device)
    try:
        if (folder / "steering.json").is_file():     # World Pilot's steering on it: priors dropped as trained
            from wp_data.train.steered_vla import load_steered
            policy = load_steered(folder, config.device)
        else:
            policy = get_policy_class(config.type).from_pretrained(folder, config=config)
    except (ValueError, ImportError) as e:
        raise UserError(f"LeRobot policy {folder}: LeRobot cannot build policy type {config.type!r} here ({e})") from None
    policy.to(config.device).eval()
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": config.device}},
        postprocessor_overrides={"device_processor": {"device": "cpu"}})
    return config, policy, preprocessor, postprocessor


def answers_chunks(config, policy) -> bool:
    """Whether `select_action` only hands out `predict_action_chunk`'s first `n_action_steps`
    (no temporal ensembling, one observation step, no observation queue), so a whole chunk can
    be asked for at once."""
    return (getattr(config, "temporal_ensemble_coeff", None) is None and config.n_obs_steps == 1
            and hasattr(config, "n_action_steps")
            and set(getattr(policy, "_queues", None) or {"action": None}) <= {"action"})


class LeRobotPolicy:
    """A LeRobot pretrained-policy folder, run with its own pre- and post-processors."""

    # the evaluator picks what to render before any env exists: every camera the simulators
    # render; which of them the policy reads, under the env's names, is known at `bind`
    cameras = sim_cameras()

    def __init__(self, folder: str | Path, device: str | None = None):
        self.folder = Path(folder)
        self.where = f"LeRobot policy {self.folder}"
        self.config, self.policy, self.preprocessor, self.postprocessor = load(self.folder, device)
        self.device = self.config.device
        self.images = {key: _camera(key) for key in self.config.image_features}   # feature -> its camera name
        self.views = {cam: cam for cam in self.images.values()}                   # camera -> observation key
        if self.config.env_state_feature is not None:
            raise UserError(f"{self.where} takes observation.environment_state, which no simulator here gives")
        state, action = self.config.robot_state_feature, self.config.action_feature
        if action is None:
            raise UserError(f"{self.folder / 'config.json'}: output_features has no `action`")
        self.state_dim = state.shape[0] if state is not None else 0
        self.chunked = answers_chunks(self.config, self.policy)
        self.io = PolicyIO(tuple(self.images.values()), tuple(f"state_{i}" for i in range(self.state_dim)),
                           tuple(f"action_{i}" for i in range(action.shape[0])),
                           self.config.n_action_steps if self.chunked else 1,
                           inputs=(CheckState(self.state_dim, f"{self.where}: observation state"),) if state else (),
                           outputs=(ActionChunk(action.shape[0], self.where),))
        self.seconds: dict[str, float] = {}   # all of its time is the policy's own (the evaluator's "policy")

    def bind(self, env: SimEnv, seed: int) -> None:
        self.find_cameras(env.embodiment)

    def find_cameras(self, embodiment: Embodiment) -> None:
        """Find each camera the policy reads among the env's rendered cameras and their aliases."""
        found = {cam: embodiment.rendered(cam) for cam in self.views}
        if missing := [cam for cam, rendered in found.items() if rendered is None]:
            raise UserError(f"{self.where} reads cameras {list(self.views)} (features "
                            f"{[k for k, c in self.images.items() if c in missing]}); the env renders "
                            f"{list(embodiment.cameras)}, also named {[a for a, _ in embodiment.aliases]} "
                            f"(no {missing})")
        self.views = found

    def reset(self) -> None:
        self.policy.reset()
        self.preprocessor.reset()
        self.postprocessor.reset()

    def act(self, obs: dict) -> np.ndarray:
        """The next actions for `obs`: [n_action_steps, action dim] for a chunk policy, else [1, action dim]."""
        import torch
        from lerobot.policies.utils import prepare_observation_for_inference
        frame = self._frame(obs)
        with torch.inference_mode():
            batch = self.preprocessor(prepare_observation_for_inference(frame, self.device, obs["instruction"]))
            if self.chunked:
                actions = self.policy.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            else:
                actions = self.policy.select_action(batch)[:, None]
            actions = self.postprocessor(actions)
        return self.io.actions(actions[0].float().cpu().numpy()).astype(np.float64)

    def _frame(self, obs: dict) -> dict[str, np.ndarray]:
        """The policy's input features from our observation (images at the features' size)."""
        from lerobot.utils.constants import OBS_STATE
        from wp_data.core.images import resize_area_linear
        wanted = [*self.views.values(), "instruction", *(["state"] if self.state_dim else [])]
        if missing := [k for k in wanted if k not in obs]:
            raise UserError(f"{self.where} reads cameras {list(self.views)} (as {list(self.views.values())}), "
                            f"the state and the instruction; the observation has {sorted(obs)} (no {missing})")
        frame = {}
        for key, cam in self.images.items():
            img = np.asarray(obs[self.views[cam]])
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise UserError(f"{self.where}: camera {self.views[cam]} must be HxWx3 uint8, got {img.dtype} {img.shape}")
            size = tuple(self.config.input_features[key].shape[1:])
            frame[key] = np.ascontiguousarray(resize_area_linear(img, size) if img.shape[:2] != size else img)
        if self.state_dim:
            frame[OBS_STATE] = compose(self.io.inputs)({"state": obs["state"]})["state"]
        return frame
