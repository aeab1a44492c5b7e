"""The user's story: a LeRobot policy checkpoint (ACT, trained by `lerobot-train` on a dataset
`ingest` wrote, or saved by LeRobot's own `save_pretrained`) evaluated closed loop by
`wp-data eval --policy lerobot:DIR`, on a LIBERO task and on a LIBERO-Plus task, with its own
pre- and post-processors; the camera names it was trained on found through the env's aliases."""
from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wp_data.core.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
# ACT at its smallest that still builds (the ResNet-18 backbone is fixed, the transformer is not)
TINY_ACT = {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 8, "chunk_size": 8, "n_action_steps": 8}


def save_random_act(folder: Path, cameras: list[str], size: int = 32, state_dim: int = 8, action_dim: int = 7,
                    **act) -> None:
    """A randomly initialised ACT policy (TINY_ACT, `act` over it) and its processors, saved as
    LeRobot saves a checkpoint."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, size, size)) for c in cameras}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    config = ACTConfig(input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
                       pretrained_backbone_weights=None, device="cpu", **{**TINY_ACT, **act})
    stats = {k: {"mean": torch.zeros(f.shape[0], *([1, 1] if f.type is FeatureType.VISUAL else [])),
                 "std": torch.ones(f.shape[0], *([1, 1] if f.type is FeatureType.VISUAL else []))}
             for k, f in {**inputs, **config.output_features}.items()}
    stats["action"]["mean"] = torch.full((action_dim,), 0.5)   # the postprocessor's unnormalisation shows
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=stats)
    ACTPolicy(config).save_pretrained(folder)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)


def libero_observation(size: int = 64) -> dict:
    """What the LIBERO env hands a policy: its rendered cameras by our names, the 8-D state, the instruction."""
    rng = np.random.default_rng(0)
    return {"agentview": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "instruction": "pick up the ketchup"}


def test_a_folder_that_is_not_a_lerobot_checkpoint_is_refused_by_name(tmp_path):
    from wp_data.policies.adapters import make_policy
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(UserError, match=r"lacks \['model.safetensors', 'policy_preprocessor.json'"):
        make_policy(f"lerobot:{tmp_path}")
    # given as a plain folder, it is not taken for one of our run folders
    with pytest.raises(UserError, match="run it as --policy lerobot:"):
        make_policy(str(tmp_path))


def test_an_eval_cannot_write_into_the_lerobot_checkpoint_it_reads(tmp_path):
    """`lerobot:DIR` is an input like a run folder: --out inside it is refused before anything runs."""
    from wp_data.sim.evaluation.evaluate import evaluate
    with pytest.raises(UserError, match="lies inside the input"):
        evaluate(policy=f"lerobot:{tmp_path}", tasks=["lift"], episodes=1, out=tmp_path / "eval")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.slow   # importing lerobot's policies alone takes ~30 s on a loaded 2-core machine
def test_a_saved_act_policy_acts_on_a_libero_observation_through_the_env_aliases(tmp_path):
    from wp_data.policies.adapters import make_policy, render_size
    from wp_data.sim.envs.libero_env import LiberoTask
    from wp_data.sim.envs.tasks import SimTask
    folder = tmp_path / "act"
    save_random_act(folder, ["image", "wrist_image"])   # a LeRobot LIBERO dataset's camera names
    spec = f"lerobot:{folder}"
    assert render_size(spec, 128) == 32                 # the size the policy's image features have

    policy = make_policy(spec)
    config = json.loads((folder / "config.json").read_text())
    policy.find_cameras(LiberoTask.embodiment)          # image -> agentview, wrist_image -> wrist
    assert set(policy.views.values()) <= set(LiberoTask.embodiment.cameras)
    policy.io.check_env(LiberoTask.embodiment, spec, "libero_object")
    policy.reset()
    actions = policy.act(libero_observation(64))        # rendered at 64, resized to the features' 32
    assert actions.shape == (config["n_action_steps"], config["output_features"]["action"]["shape"][0])
    assert np.isfinite(actions).all() and actions.dtype == np.float64

    obs = libero_observation()
    del obs["wrist"]
    with pytest.raises(UserError, match=r"observation has .* \(no \['wrist'\]\)"):
        policy.act(obs)
    # temporal ensembling needs select_action every step: one action a query
    save_random_act(tmp_path / "act_ensembling", ["image", "wrist_image"], n_action_steps=1, temporal_ensemble_coeff=0.01)
    ensembling = make_policy(f"lerobot:{tmp_path / 'act_ensembling'}")
    ensembling.find_cameras(LiberoTask.embodiment)
    ensembling.reset()
    assert [ensembling.act(libero_observation()).shape for _ in range(2)] == [(1, 7), (1, 7)]
    # the robosuite Panda has no camera named like LeRobot's LIBERO views
    with pytest.raises(UserError, match=r"reads cameras \['image', 'wrist_image'\].*the env renders"):
        make_policy(spec).find_cameras(SimTask.embodiment)


def readme_lines() -> list[list[str]]:
    """The README's "LeRobot policies" block, each line split as a shell would."""
    block = re.search(r"## LeRobot policies\n.*?```\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert block, "README.md: no 'LeRobot policies' block"
    return [shlex.split(line) for line in block.group(1).splitlines() if line.strip()]


# flags appended to the README's lines (the last value wins): tiny sizes, CPU, no loader processes
TINY_TRAIN = ["--policy.device=cpu", *[f"--policy.{k}={v}" for k, v in TINY_ACT.items()], "--dataset.video_backend=pyav",
              "--steps=1", "--batch_size=1", "--num_workers=0", "--save_checkpoint=true", "--save_freq=1"]
TINY_EVAL = {"suite": ["--episodes", "1", "--horizon", "12"], "plus": ["--tasks-per-category", "1", "--horizon", "12"]}


def run_readme_line(argv: list[str], here: Path) -> subprocess.CompletedProcess:
    extra = (TINY_TRAIN if argv[0] == "lerobot-train" else [] if argv[1] != "eval"
             else TINY_EVAL["plus" if "--benchmark" in argv else "suite"])
    r = subprocess.run([str(BIN / argv[0]), *argv[1:], *extra], cwd=here, env=ENV, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, f"{' '.join(argv)}\n{r.stderr[-4000:]}"
    return r


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory) -> Path:
    """The README block's ingest and lerobot-train lines, as written (tiny flags appended), in a
    folder holding LIBERO demo files: ACT trained offline for one step on what `ingest` wrote."""
    from support.factories import write_libero_hdf5
    here = tmp_path_factory.mktemp("lerobot_act")
    (here / "pipelines").symlink_to(ROOT / "pipelines")
    (here / "libero_10").mkdir()
    write_libero_hdf5(here / "libero_10" / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", n_demos=2, T=12, size=32)
    lines = readme_lines()
    assert [line[:2] for line in lines] == [["wp-data", "ingest"], ["lerobot-train", "--policy.type=act"],
                                            ["wp-data", "eval"], ["wp-data", "eval"]]
    for argv in lines[:2]:
        run_readme_line(argv, here)
    return here


@pytest.fixture(scope="module")
def act_checkpoint(readme_run) -> Path:
    return readme_run / "runs" / "act" / "checkpoints" / "last" / "pretrained_model"


def assert_one_episode_ran(out: Path, checkpoint: Path, horizon: int) -> None:
    """results.json counts the episode; the chunks the env stepped through were the policy's own:
    `n_action_steps` actions a query (the Runner reshapes each answer to the env's action dim)."""
    config = json.loads((checkpoint / "config.json").read_text())
    result = json.loads((out / "results.json").read_text())
    assert result["total"]["trials"] == 1 and result["policy"].startswith("lerobot:")
    assert (out.parents[1] / result["policy"].removeprefix("lerobot:")).resolve() == checkpoint.resolve()
    assert result["config"]["image_size"] == config["input_features"]["observation.images.image"]["shape"][1]
    [trial] = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    from wp_data.sim.envs.libero_env import WAIT_STEPS, LiberoTask
    assert config["output_features"]["action"]["shape"] == [LiberoTask.embodiment.action_dim]
    assert trial["steps"] == horizon + WAIT_STEPS
    assert trial["queries"] == math.ceil(horizon / config["n_action_steps"])


@pytest.mark.slow
@pytest.mark.libero
def test_lerobot_act_checkpoint_evaluated_on_a_libero_task(readme_run, act_checkpoint):
    run_readme_line(readme_lines()[2], readme_run)
    assert_one_episode_ran(readme_run / "eval" / "act", act_checkpoint, 12)


@pytest.mark.slow
@pytest.mark.libero
def test_lerobot_act_checkpoint_evaluated_on_a_libero_plus_task(readme_run, act_checkpoint):
    r = run_readme_line(readme_lines()[3], readme_run)
    out = readme_run / "eval" / "act_plus"
    assert_one_episode_ran(out, act_checkpoint, 12)
    assert json.loads((out / "results.json").read_text())["by_category"]["camera"]["trials"] == 1
    assert "camera" in r.stdout
