"""The user's story: LIBERO demos ingested with `wp-data ingest`, then LeRobot's own trainer,
`lerobot-train`, run on the result from this environment (the `lerobot-train` extra), offline;
a checkpoint LeRobot can load back appears."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from support.factories import write_libero_hdf5

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# ACT at its smallest that still builds: the ResNet-18 backbone is fixed, the transformer is not
TINY_ACT = ["--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
            "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
            "--policy.n_vae_encoder_layers=1", "--policy.latent_dim=8",
            "--policy.chunk_size=4", "--policy.n_action_steps=4"]


@pytest.mark.slow
def test_lerobot_train_runs_on_an_ingested_dataset(tmp_path):
    src = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    write_libero_hdf5(src, n_demos=2, T=12, size=32)
    data = tmp_path / "libero"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    subprocess.run([str(BIN / "wp-data"), "ingest", str(src), "--profile", str(ROOT / "pipelines" / "libero_hdf5.yaml"),
                    "--out", str(data), "--repo-id", "local/libero_toy"], check=True, env=env)

    out = tmp_path / "run"
    r = subprocess.run([str(BIN / "lerobot-train"), "--policy.type=act", "--policy.device=cpu",
                        "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false", *TINY_ACT,
                        "--dataset.repo_id=local/libero_toy", f"--dataset.root={data}",
                        "--dataset.video_backend=pyav", f"--output_dir={out}", "--wandb.enable=false",
                        "--steps=2", "--batch_size=2", "--num_workers=0", "--log_freq=1",
                        "--save_checkpoint=true", "--save_freq=2"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]

    model = out / "checkpoints" / "000002" / "pretrained_model"
    assert (model / "model.safetensors").stat().st_size > 0
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "act" and config["dim_model"] == 32
    # the policy saw the ingested features under their LeRobot names
    assert {"observation.images.image", "observation.images.wrist_image",
            "observation.state"} <= set(config["input_features"])
    assert config["output_features"]["action"]["shape"] == [7]
    from lerobot.policies.act.modeling_act import ACTPolicy
    assert ACTPolicy.from_pretrained(model).config.chunk_size == 4
