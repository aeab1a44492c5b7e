"""What the evaluator can run: an `EvalPolicy`, `reset()` + `act(obs) -> [n, 7]` action chunk.

SPEC strings: a trained run folder (wp_data.train.runtime.load_policy), `ws://host:port`
(a policy server speaking the protocol of wp_data.serving.protocol), `openpi://host:port` (a
server speaking openpi's, e.g. openpi's own serve_policy.py), `expert` (the scripted
expert; it reads privileged state, so it checks the harness, not vision), `zero`, `random`.
`cameras` says which images a policy needs rendered (rendering is most of the cost).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from wp_data.errors import UserError
from wp_data.sim.envs import SimEnv

REQUEST_CAMERAS = ["wrist", "agentview"]   # the sim cameras in a policy request's order (WAM order: wrist, primary)
ALL_CAMERAS = ("agentview", "wrist")


class EvalPolicy(Protocol):
    """A policy the evaluator runs, one episode at a time."""
    cameras: tuple[str, ...]     # the images it looks at (only these are rendered)

    def bind(self, env: SimEnv, seed: int) -> None:
        """The env and seed of the episode about to start (only the scripted expert reads them)."""
        ...

    def reset(self) -> None:
        """A new episode starts: forget the last one."""
        ...

    def act(self, obs: dict) -> np.ndarray:
        """The next action chunk for `obs` (SimEnv's observation dict): [n, 7], n >= 1."""
        ...


class ZeroPolicy:
    cameras: tuple[str, ...] = ()

    def __init__(self, chunk: int = 8):
        self.chunk = chunk

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.zeros((self.chunk, 7))


class RandomPolicy(ZeroPolicy):
    def __init__(self, chunk: int = 8, seed: int = 0):
        super().__init__(chunk)
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        return self.rng.uniform(-1, 1, (self.chunk, 7))


class ExpertPolicy:
    """The scripted expert as a policy; `bind` gives it the episode's task (a SimTask, or a
    LiberoTask for `wp_data.sim.envs.libero_experts.LiberoExpert(task, seed)`) and seed."""

    cameras: tuple[str, ...] = ()

    def __init__(self):
        self.expert = None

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


class WebsocketPolicy:
    """A remote policy: sends {"examples": [{"image": [wrist, agentview], "lang", "state"}]}."""

    cameras = ALL_CAMERAS

    def __init__(self, url: str):
        from wp_data.serving.protocol import Client
        self.client = Client(url)
        self.metadata = self.client.metadata

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        self.client.call({"type": "reset"})   # servers that do not know it answer an error: fine

    def act(self, obs: dict) -> np.ndarray:
        request = {"type": "infer", "examples": [{
            "image": [np.asarray(obs[v], np.uint8) for v in REQUEST_CAMERAS],
            "lang": obs["instruction"], "state": np.asarray(obs["state"], np.float32)}]}
        response = self.client.call(request)
        if not response.get("ok", response.get("status") == "ok"):
            raise UserError(f"policy server {self.client.url}: {response.get('error', response)}")
        try:
            actions = np.asarray(response["data"]["normalized_actions"], np.float64)
        except (KeyError, TypeError):
            raise UserError(f"policy server {self.client.url}: response has no data.normalized_actions") from None
        if actions.ndim != 3 or actions.shape[0] != 1 or actions.shape[2] < 7:
            raise UserError(f"policy server {self.client.url}: normalized_actions shape {actions.shape}, "
                            f"expected (1, K, >=7)")
        return actions[0, :, :7]


class OpenpiPolicy:
    """A remote policy on openpi's protocol: sends the bare observation map openpi's LIBERO
    example sends and reads `reply["actions"]`; a text frame is the server's error."""

    cameras = ALL_CAMERAS

    def __init__(self, url: str):
        from wp_data.serving.protocol import Client
        self.client = Client("ws://" + url.removeprefix("openpi://"))
        self.metadata = self.client.metadata

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        pass   # openpi's servers keep no episode state

    def act(self, obs: dict) -> np.ndarray:
        from wp_data.serving.protocol import unpackb
        from wp_data.serving.openpi_adapter import IMAGE, PROMPT, STATE, WRIST
        self.client.send({IMAGE: np.asarray(obs["agentview"], np.uint8), WRIST: np.asarray(obs["wrist"], np.uint8),
                          STATE: np.asarray(obs["state"], np.float64), PROMPT: obs["instruction"]})
        raw = self.client._recv()
        if isinstance(raw, str):
            raise UserError(f"openpi server {self.client.url}: {raw}")
        actions = np.asarray(unpackb(raw).get("actions"), np.float64)
        if actions.ndim != 2 or actions.shape[1] < 7:
            raise UserError(f"openpi server {self.client.url}: actions shape {actions.shape}, expected (K, >=7)")
        return actions[:, :7]


class CheckpointPolicy:
    """A trained run folder, loaded through the trainer's runtime."""

    cameras = ALL_CAMERAS

    def __init__(self, run_dir: str, wam: str | None = None):
        from wp_data.train.runtime import load_policy
        self.policy = load_policy(run_dir, wam=wam)

    def bind(self, env: SimEnv, seed: int) -> None:
        pass

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: dict) -> np.ndarray:
        return np.asarray(self.policy.act(obs), np.float64).reshape(-1, 7)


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
    if Path(spec).is_dir():
        return CheckpointPolicy(spec, wam)
    raise UserError(f"--policy {spec!r}: not a run folder, ws:// or openpi:// URL, expert, zero or random")
