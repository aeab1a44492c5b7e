"""The training loop as a user runs it: train, resume, DDP, held-out MSE, smoke, act."""
from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from wp_data.cli import main
from wp_data.core.errors import UserError
from wp_data.train.data import build_recipe_shards
from wp_data.train.loop import train
from wp_data.train.recipe import load_recipe

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "train" / "tiny_cpu.yaml"


@pytest.fixture(scope="module")
def demo(demo_dataset):
    return demo_dataset


def small(demo, shards: Path, *extra: str):
    """A tiny recipe over the demo, its shards built (the shards stage, as `wp-data train` runs it)."""
    ds, cache = demo
    recipe = load_recipe(TINY, [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}",
                              "data.image_size=32", "model.d_model=32", "model.n_heads=2", "model.backbone_layers=1",
                              "model.head_layers=1", "model.conv_channels=[8,16]", "model.prior_hidden=64",
                              "train.batch_size=4", "train.warmup_steps=2", "train.log_every=1", *extra])
    build_recipe_shards(recipe)
    return recipe


def weights(run: Path) -> dict:
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())["path"]
    return load_file(run / "checkpoints" / latest / "model.safetensors")


def test_resume_equals_training_straight_through(demo, tmp_path):
    recipe = small(demo, tmp_path / "shards", "train.steps=6", "train.ckpt_every=3", "train.ema_decay=0.9")
    train(recipe, tmp_path / "straight", progress=False)
    train(recipe, tmp_path / "resumed", progress=False, stop_after=3)          # interrupted at step 3
    assert json.loads((tmp_path / "resumed/checkpoints/latest.json").read_text())["step"] == 3
    with pytest.raises(Exception, match="--resume"):
        train(recipe, tmp_path / "resumed", progress=False)
    train(recipe, tmp_path / "resumed", resume=True, progress=False)
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "resumed")
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(l) for l in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    straight = [json.loads(l) for l in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 7)) and [r["loss"] for r in rows] == [r["loss"] for r in straight]
    for f in ("recipe.yaml", "normalization.json", "shards_manifest.json", "policy_config.json"):
        assert (tmp_path / "resumed" / f).exists()


def _ddp_worker(rank: int, world: int, port: int, recipe_json: str, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from wp_data.train.recipe import Recipe
    train(Recipe.model_validate_json(recipe_json), Path(out), progress=False)
    torch.distributed.destroy_process_group()


def test_ddp_two_processes_match_one_at_equal_global_batch(demo, tmp_path):
    steps = ["train.steps=4", "train.ckpt_every=4", "model.dropout_mode=batch"]
    one = small(demo, tmp_path / "shards", "train.batch_size=4", *steps)
    two = small(demo, tmp_path / "shards", "train.batch_size=2", *steps)
    train(one, tmp_path / "one", progress=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.start_processes(_ddp_worker, args=(2, port, two.model_dump_json(), str(tmp_path / "two")),
                                          nprocs=2, join=True, start_method="fork")
    losses = [[json.loads(l)["loss"] for l in (tmp_path / r / "metrics.jsonl").read_text().splitlines()]
              for r in ("one", "two")]
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-4)        # same global batches, same draws
    a, b = weights(tmp_path / "one"), weights(tmp_path / "two")
    diff = torch.cat([(a[k] - b[k]).abs().flatten() for k in a])
    # float reduction order differs; Adam can turn a near-zero gradient's rounding into a
    # full lr-sized step, so the bound is steps * lr, and nearly all weights agree closely
    assert float(diff.max()) < 4 * 1e-3 and float(diff.median()) < 1e-6


def test_tiny_recipe_beats_the_mean_action_baseline(demo, tmp_path, capsys):
    ds, cache = demo
    rc = main(["train", "--recipe", str(TINY), "--out", str(tmp_path / "run"), f"data.dataset={ds}",
               f"data.cache={cache}", f"data.shards={tmp_path / 'shards'}", "data.image_size=32",
               "model.d_model=32", "model.conv_channels=[8,16]", "model.prior_hidden=128",
               "train.steps=200", "train.batch_size=16", "train.warmup_steps=20", "train.log_every=50"])
    assert rc == 0
    result = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert result["heldout_rows"] == 60
    assert result["heldout_mse"] < 0.7 * result["mean_action_mse"], result
    metrics = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert 0.2 < metrics[-1]["drop_rate_realised"] < 0.4         # sample mode, 0.3 over 200 x 16 draws
    assert (tmp_path / "run" / "tb").is_dir()

    from wp_data.policies.checkpoint import load_policy
    policy = load_policy(tmp_path / "run")                        # no WAM: the learned null tokens
    policy.reset()
    rng = np.random.default_rng(0)
    obs = {"agentview": rng.integers(0, 255, (48, 48, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 255, (48, 48, 3), dtype=np.uint8),
           "state": np.zeros(8, np.float32), "instruction": "reach the red target"}
    act = policy.act(obs)
    actions = json.loads((ds / "meta" / "stats.json").read_text())["action"]
    lo, hi = np.array(actions["min"]), np.array(actions["max"])
    # un-normalised back into the data's range: half a span beyond it for moving dims, and
    # near zero for the dims that never move (their scale is 1, the head's error stays small)
    slack = np.where(hi > lo, 0.5 * (hi - lo), 0.5)
    assert act.shape == (8, 7) and np.isfinite(act).all()
    assert ((act >= lo - slack) & (act <= hi + slack)).all(), (act, lo, hi)


def test_a_nan_prior_stops_training_naming_the_step_and_the_episodes(demo, tmp_path, capsys):
    from wp_data.core.outputs import sha256_file
    recipe = small(demo, tmp_path / "shards", "train.steps=1")
    shards = tmp_path / "shards"
    m = json.loads((shards / "manifest.json").read_text())
    shard = m["shards"][0]
    key = next(k for k in shard["files"] if "latent" in k)
    f = shards / shard["name"] / f"{key}.npy"
    arr = np.load(f)
    arr[:] = np.nan                                              # a poisoned prior, checksum made to match
    np.save(f, arr)
    shard["files"][key]["sha256"] = sha256_file(f)
    (shards / "manifest.json").write_text(json.dumps(m))
    episodes = np.load(shards / shard["name"] / "episode_index.npy")
    ds, cache = demo
    rc = main(["train", "--recipe", str(TINY), "--out", str(tmp_path / "run"), f"data.dataset={ds}",
               f"data.cache={cache}", f"data.shards={shards}", "data.image_size=32", "model.d_model=32",
               "model.n_heads=2", "model.backbone_layers=1", "model.head_layers=1", "model.conv_channels=[8,16]",
               "model.prior_hidden=64", "train.batch_size=4", "train.warmup_steps=2", "train.steps=3",
               "model.condition_dropout=0"])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "step 0" in err and "not finite" in err and key in err, err
    assert any(f"{int(e)} ({key})" in err for e in set(episodes.tolist())), err
    assert not (tmp_path / "run" / "checkpoints" / "latest.json").exists()   # nothing trained on NaN is kept


def test_smoke_checklist_passes_and_names_a_bad_cache(demo, tmp_path, capsys):
    ds, cache = demo
    args = ["train", "--smoke", "--smoke-steps", "30", "--recipe", str(TINY), "--out", str(tmp_path / "run"),
            f"data.dataset={ds}", f"data.shards={tmp_path / 'shards'}", "data.image_size=32", "train.batch_size=8",
            "model.d_model=32", "model.conv_channels=[8,16]"]
    assert main([*args, f"data.cache={cache}"]) == 0
    table = capsys.readouterr().out
    assert table.count("PASS") == 8 and "loss falls" in table
    assert main([*args, f"data.cache={tmp_path / 'nowhere'}", f"data.shards={tmp_path / 'other'}"]) == 1
    table = capsys.readouterr().out
    assert "FAIL" in table and "nowhere" in table and "SKIP" in table


def test_a_batch_too_big_for_the_data_names_the_fix_and_leaves_no_run_folder(demo, tmp_path, capsys):
    ds, cache = demo                                      # 10 episodes x 30 frames; the recipe holds out 2
    args = ["train", "--recipe", str(TINY), "--out", str(tmp_path / "runs" / "small"), f"data.dataset={ds}",
            f"data.cache={cache}", f"data.shards={tmp_path / 'shards'}", "data.image_size=32", "train.batch_size=4096"]
    for _shards_built_before in (False, True):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "cannot fill one global batch of 4096" in err
        assert "train.batch_size=128" in err and "data.val_episodes=0" in err
        assert (tmp_path / "shards" / "manifest.json").exists()    # the shards stage ran first
        assert not (tmp_path / "runs").exists()          # refused before anything of the run is written


def test_the_recipe_names_no_data_of_another_run(tmp_path, capsys):
    r = load_recipe(TINY)
    assert r.data.dataset is None and r.data.cache is None and r.data.shards is None
    rc = main(["train", "--recipe", str(TINY), "--out", str(tmp_path / "run"), f"data.dataset={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 2 and "data.cache=CACHE" in err and "model.priors=none" in err and not (tmp_path / "run").exists()
    assert main(["train", "--recipe", str(TINY), "data.dataset=x"]) == 2
    assert "--out RUN is required" in capsys.readouterr().err


def test_smoke_needs_no_out_and_priors_none_needs_no_cache(demo, tmp_path, capsys, monkeypatch):
    ds, _ = demo
    monkeypatch.chdir(tmp_path)
    rc = main(["train", "--smoke", "--smoke-steps", "20", "--recipe", str(TINY), f"data.dataset={ds}",
               "data.shards=shards", "data.image_size=32", "train.batch_size=8", "model.d_model=32",
               "model.conv_channels=[8,16]", "model.priors=none"])
    table = capsys.readouterr().out
    assert rc == 0 and table.count("PASS") == 8 and "no cache (model.priors=none)" in table
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shards"]      # the loss check ran in a temp folder


def test_a_policy_trained_with_priors_is_not_served_without_its_wam(demo, tmp_path, capsys):
    recipe = small(demo, tmp_path / "shards", "train.steps=2", "model.priors=both")
    train(recipe, tmp_path / "run", progress=False)
    assert main(["serve", "policy", str(tmp_path / "run"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "model.priors=both" in err and "--wam" in err and "--no-priors" in err
    from wp_data.serving.probe import probe
    [row] = probe(policy=str(tmp_path / "run"))
    assert not row["ok"] and "--no-priors" in row["detail"]
    from wp_data.serving.policy_server import load_served_policy, metadata_for
    meta = metadata_for(load_served_policy(str(tmp_path / "run")), "run")    # what a probe of the server sees
    assert meta["priors"] == "both" and meta["wam"] is False


def test_train_reads_the_shards_it_is_given_and_names_the_build_line(demo, tmp_path):
    ds, cache = demo
    recipe = load_recipe(TINY, [f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={tmp_path / 'shards'}",
                                "data.image_size=32", "data.horizon=8"])
    with pytest.raises(UserError, match="wp-data shards build") as e:
        train(recipe, tmp_path / "run", progress=False)
    assert f"--cache {cache} --out {tmp_path / 'shards'} --image-size 32 --horizon 8" in str(e.value)
    assert not (tmp_path / "shards").exists() and not (tmp_path / "run").exists()


def _files(run: Path) -> dict:
    return {p.relative_to(run): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file() and "tb" not in p.parts}


def test_resume_with_a_changed_recipe_is_refused_before_anything_is_written(demo, tmp_path, capsys):
    from wp_data.policies.checkpoint import load_policy
    recipe = small(demo, tmp_path / "shards", "train.steps=4", "train.ckpt_every=2")
    train(recipe, tmp_path / "run", progress=False, stop_after=2)
    before = _files(tmp_path / "run")
    ds, cache = demo
    args = ["train", "--recipe", str(TINY), "--out", str(tmp_path / "run"), "--resume", f"data.dataset={ds}",
            f"data.cache={cache}", f"data.shards={tmp_path / 'shards'}", "data.image_size=32", "model.d_model=32",
            "model.n_heads=2", "model.backbone_layers=1", "model.head_layers=1", "model.conv_channels=[8,16]",
            "model.prior_hidden=64", "train.batch_size=4", "train.warmup_steps=2", "train.log_every=1",
            "train.steps=4", "train.ckpt_every=2"]
    for change, key in ((["model.priors=none"], "model.priors"), (["model.d_model=64"], "model.d_model"),
                        (["train.lr=0.5"], "train.lr")):
        assert main([*args, *change]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and "differs from the one it was trained with" in err and key in err, err
        assert _files(tmp_path / "run") == before                     # nothing rewritten
    assert "--allow-change train.lr" in err
    load_policy(tmp_path / "run")                                     # the run still loads
    assert main([*args, "model.priors=none", "--allow-change", "model.priors"]) == 2
    assert "can change only" in capsys.readouterr().err

    assert main([*args, "train.lr=0.5", "--allow-change", "train.lr"]) == 0
    run = tmp_path / "run"
    assert load_recipe(run / "recipe.yaml").train.lr == 0.5
    [row] = [json.loads(l) for l in (run / "recipe_changes.jsonl").read_text().splitlines()]
    assert row == {"step": 2, "changes": {"train.lr": {"old": recipe.train.lr, "new": 0.5}}}
    lrs = {json.loads(l)["step"]: json.loads(l)["lr"] for l in (run / "metrics.jsonl").read_text().splitlines()}
    assert lrs[3] > 100 * lrs[2]                                      # applied from the resumed step on
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 4
