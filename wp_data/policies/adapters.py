"""What the evaluator can run: an `EvalPolicy`, `reset()` + `act(obs) -> [n, A]` action chunk.

A policy declares what it takes and gives (`io`, a wp_data.policies.io.PolicyIO: cameras,
state and action dims and names) when it knows them: a run folder from its shard manifest, a
server from its metadata; `zero` / `random` take the env's they are bound to (the robosuite
Panda's before). The evaluator checks them against the env's declared embodiment.

SPEC strings: a trained run folder (wp_data.policies.checkpoint.load_policy), `ws://host:port`
(a policy server speaking the protocol of wp_data.wire.protocol), `openpi://host:port` (a
server speaking openpi's, e.g. openpi's own serve_policy.py), `lerobot:DIR` (a LeRobot
pretrained-policy folder, wp_data.policies.lerobot), `expert` (the scripted
expert; it reads privileged state, so it checks the harness, not vision), `zero`, `random`.
`cameras` says which images a policy needs rendered (rendering is most of the cost).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from wp_data.core.errors import UserError
from wp_data.embodiments import sim_cameras
from wp_data.sim.envs import Embodiment, SimEnv
from wp_data.sim.envs.tasks import PANDA
from wp_data.policies.io import ActionChunk, PolicyIO

ALL_CAMERAS = sim_cameras()      # what the simulators render (wp_data/embodiments/)


@runtime_checkable
class EvalPolicy(Protocol):
    """A policy the evaluator runs, one episode at a time."""
    cameras: tuple[str, ...]     # the images it looks at (only these are rendered)
    io: PolicyIO | None          # what it takes and gives, when it declares it
    seconds: dict[str, float]    # time so far in the parts it can tell apart, for the evaluator's
    #                              profile: "wam" (WAM calls), "server" (a remote's own compute)

    def bind(self, env: SimEnv, seed: int) -> None:
        """The env and seed of the episode about to start (only the scripted expert reads them)."""
        ...

    def reset(self) -> None:
        """A new episode starts: forget the last one."""
        ...

    def act(self, obs: dict) -> np.ndarray:
        """The next action chunk for `obs` (SimEnv's observation dict): [n, action dim], n >= 1."""
        ...

    # optional: close() ends what the policy holds open (a server's websocket, a WAM)


class ZeroPolicy:
    """Zero actions of the bound env's action dim (`embodiment` until bound: the robosuite Panda)."""
    cameras: tuple[str, ...] = ()

    def __init__(self, chunk: int = 8, embodiment: Embodiment = PANDA):
        self.chunk = chunk
        self.io = PolicyIO.from_embodiment(embodiment, chunk)
        self.seconds = {}

    def bind(self, env: SimEnv, seed: int) -> None:
        self.io = PolicyIO.from_embodiment(env.embodiment, self.chunk)

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.zeros((self.chunk, self.io.action_dim))


class RandomPolicy(ZeroPolicy):
    def __init__(self, chunk: int = 8, seed: int = 0, embodiment: Embodiment = PANDA):
        super().__init__(chunk, embodiment)
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        return self.rng.uniform(-1, 1, (self.chunk, self.io.action_dim))


class ExpertPolicy:
    """The scripted expert as a policy; `bind` gives it the episode's task (a SimTask, or a
    LiberoTask for `wp_data.sim.envs.libero_experts.LiberoExpert(task, seed)`) and seed."""

    cameras: tuple[str, ...] = ()
    io = None   # acts in whatever env it is bound to

    def __init__(self):
        self.expert = None
        self.seconds = {}

    def bind(self, task: SimEnv, seed: int) -> None:
        if task.fixed_init_states:   # a LiberoTask: the LIBERO experts
            from wp_data.sim.envs.libero_experts import LiberoExpert
            self.expert = LiberoExpert(task, seed)
            return
        from wp_data.sim.envs.experts import Expert
        self.expert = Expert(task, seed)

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return self.expert.act(obs)[None]


def _served_io(metadata: dict, chunk: int = 0) -> PolicyIO | None:
    """The interface a server declares in its metadata (views, state and action dims), if it does."""
    views, sd, ad = metadata.get("views"), metadata.get("state_dim"), metadata.get("action_dim")
    if not (isinstance(views, list) and isinstance(sd, int) and isinstance(ad, int)):
        return None
    names = lambda key, n, p: metadata.get(key) if len(metadata.get(key) or ()) == n else [f"{p}_{i}" for i in range(n)]
    return PolicyIO(tuple(views), tuple(names("state_names", sd, "state")), tuple(names("action_names", ad, "action")),
                    int(metadata.get("chunk_size") or chunk))


class WebsocketPolicy:
    """A remote policy: sends {"examples": [{"image": [one per metadata `views`], "lang", "state"}]}."""

    cameras = ALL_CAMERAS

    def __init__(self, url: str):
        from wp_data.wire.protocol import Client
        self.client = Client(url)
        self.metadata = self.client.metadata
        self.io = _served_io(self.metadata)
        self.views = list(self.io.cameras) if self.io else list(PANDA.cameras)
        self.chunk = ActionChunk(self.io.action_dim if self.io else PANDA.action_dim, f"policy server {url}")
        self.seconds = {"server": 0.0, "wam": 0.0}

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        self.client.call({"type": "reset"})   # servers that do not know it answer an error: fine

    def act(self, obs: dict) -> np.ndarray:
        request = {"type": "infer", "examples": [{
            "image": [np.asarray(obs[v], np.uint8) for v in self.views],
            "lang": obs["instruction"], "state": np.asarray(obs["state"], np.float32)}]}
        response = self.client.call(request)
        if not response.get("ok", response.get("status") == "ok"):
            raise UserError(f"policy server {self.client.url}: {response.get('error', response)}")
        timing = (response.get("data") or {}).get("server_timing") or {}   # our servers report it
        self.seconds["server"] += float(timing.get("infer_ms", 0.0)) / 1000
        self.seconds["wam"] += float(timing.get("wam_ms", 0.0)) / 1000
        try:
            actions = np.asarray(response["data"]["normalized_actions"], np.float64)
        except (KeyError, TypeError):
            raise UserError(f"policy server {self.client.url}: response has no data.normalized_actions") from None
        if actions.ndim != 3 or actions.shape[0] != 1:
            raise UserError(f"policy server {self.client.url}: normalized_actions shape {actions.shape}, "
                            f"expected (1, K, {self.chunk.dim})")
        return self.chunk({"actions": actions[0]})["actions"].astype(np.float64)

    def close(self) -> None:
        self.client.close()


class OpenpiPolicy:
    """A remote policy on openpi's protocol: sends the bare observation map openpi's LIBERO
    example sends and reads `reply["actions"]`; a text frame is the server's error."""

    cameras = ALL_CAMERAS

    def __init__(self, url: str):
        from wp_data.wire.protocol import Client
        self.client = Client("ws://" + url.removeprefix("openpi://"))
        self.metadata = self.client.metadata
        self.io = _served_io(self.metadata)   # openpi's own servers declare none
        self.chunk = ActionChunk(self.io.action_dim if self.io else PANDA.action_dim, f"openpi server {url}")
        self.seconds = {"server": 0.0}

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        pass   # openpi's servers keep no episode state

    def act(self, obs: dict) -> np.ndarray:
        from wp_data.wire.protocol import unpackb
        from wp_data.wire.openpi import OPENPI_KEYS, PROMPT, STATE
        images = {key: np.asarray(obs[cam], np.uint8) for cam, key in OPENPI_KEYS.items() if cam in obs}
        self.client.send({**images, STATE: np.asarray(obs["state"], np.float64), PROMPT: obs["instruction"]})
        raw = self.client._recv()
        if isinstance(raw, str):
            raise UserError(f"openpi server {self.client.url}: {raw}")
        reply = unpackb(raw)
        actions = np.asarray(reply.get("actions"), np.float64)
        # openpi's servers report their own compute as server_timing.infer_ms
        self.seconds["server"] += float((reply.get("server_timing") or {}).get("infer_ms", 0.0)) / 1000
        if actions.ndim != 2:
            raise UserError(f"openpi server {self.client.url}: actions shape {actions.shape}, "
                            f"expected (K, {self.chunk.dim})")
        return self.chunk({"actions": actions})["actions"].astype(np.float64)

    def close(self) -> None:
        self.client.close()


class CheckpointPolicy:
    """A trained run folder, loaded through the trainer's runtime."""

    cameras = ALL_CAMERAS

    def __init__(self, run_dir: str, wam: str | None = None):
        from wp_data.policies.checkpoint import load_policy
        self.policy = load_policy(run_dir, wam=wam)
        self.io = self.policy.io
        self.seconds = self.policy.seconds

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: dict) -> np.ndarray:
        return np.asarray(self.policy.act(obs), np.float64).reshape(-1, self.io.action_dim)

    def close(self) -> None:
        if self.policy.wam is not None:   # opened here from --wam (a folder or a ws:// server)
            self.policy.wam.close()


def input_folders(spec: str, wam: str | None = None) -> list[str]:
    """The folders an evaluation with SPEC (and `wam`) reads: a run folder, a LeRobot checkpoint
    given as lerobot:DIR, a WAM folder; its --out must stay out of them."""
    return [p for p in (spec and spec.removeprefix("lerobot:"), wam) if p and Path(p).exists()]


def render_size(spec: str, default: int) -> int:
    """The size to render frames at for SPEC: what a run folder's policy consumes (rendering
    more only to resize it down costs render time, most of an episode's), else `default`."""
    if spec.startswith("lerobot:"):
        from wp_data.policies.lerobot import image_size
        return image_size(spec.removeprefix("lerobot:")) or default
    if Path(spec).is_dir():
        from wp_data.policies.checkpoint import trained_image_size
        return trained_image_size(spec) or default
    return default


def make_policy(spec: str, wam: str | None = None, seed: int = 0) -> EvalPolicy:
    """A policy object for SPEC (see the module docstring)."""
    if spec == "zero":
        return ZeroPolicy()
    if spec == "random":
        return RandomPolicy(seed=seed)
    if spec == "expert":
        return ExpertPolicy()
    if spec.startswith(("ws://", "wss://")):
        return WebsocketPolicy(spec)
    if spec.startswith("openpi://"):
        return OpenpiPolicy(spec)
    if spec.startswith("lerobot:"):
        from wp_data.policies.lerobot import LeRobotPolicy
        return LeRobotPolicy(spec.removeprefix("lerobot:"))
    if Path(spec).is_dir():
        from wp_data.policies.lerobot import is_lerobot_folder
        if is_lerobot_folder(spec):
            raise UserError(f"--policy {spec}: a LeRobot policy folder; run it as --policy lerobot:{spec}")
        return CheckpointPolicy(spec, wam)
    raise UserError(f"--policy {spec!r}: not a run folder, ws:// or openpi:// URL, lerobot:DIR, expert, zero or random")
