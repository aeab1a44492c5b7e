"""Loader benchmark: our shard Dataset vs LeRobotDataset for the same training samples.

Both sides serve the same frames, the same K-step action chunks (LeRobot through
delta_timestamps, with its `action_is_pad` mask) and the same images (two AV1 video views,
stored at the training resolution so neither side resizes), through a torch DataLoader
with random sampling, the same batch size and worker count, in the same run. Ours also
serves the WAM priors. Then the share of a training step spent waiting for data, on the
tiny recipe at the same image size.

    .venv/bin/python benchmarks/loader.py --quick      # a few minutes on 2 cores
Writes benchmarks/results/loader.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))          # the synthetic demo writer the tests use
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def samples_per_s(dataset, batch: int, workers: int, budget_s: float, max_batches: int,
                  collate_fn=None) -> tuple[float, int]:
    import torch
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, shuffle=True, num_workers=workers,
                                         generator=torch.Generator().manual_seed(0), collate_fn=collate_fn)
    it, n = iter(loader), 0
    next(it)                                      # first batch opens files / starts workers
    start = time.perf_counter()
    for i, b in enumerate(it):
        n += len(b["action"] if "action" in b else b["actions"])
        if time.perf_counter() - start > budget_s or i + 1 >= max_batches:
            break
    return n / (time.perf_counter() - start), n


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small data, short budgets")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--length", type=int, default=50)
    p.add_argument("--size", type=int, default=128, help="image side (stored = training resolution)")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--seconds", type=float, default=30.0, help="time budget per loader")
    p.add_argument("--train-steps", type=int, default=100)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads, both sides (on a shared 2-core box 2 threads make collation ~18x slower)")
    p.add_argument("--keep", type=Path, help="keep (and reuse) the data in this folder")
    a = p.parse_args()
    if a.quick:
        a.episodes, a.length, a.size, a.seconds, a.train_steps = 16, 40, 64, 12.0, 40
    import torch
    torch.set_num_threads(a.threads)
    from train_synthetic import write_demo_dataset, write_oracle_cache
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from wp_data.train.loop import train
    from wp_data.train.recipe import load_recipe
    from wp_data.shards import ShardDataset, build_shards

    work = a.keep or Path(tempfile.mkdtemp(prefix="wp-loader-"))
    ds, cache, shards = work / "dataset", work / "cache", work / "shards"
    t0 = time.perf_counter()
    if not (ds / "meta" / "info.json").exists():
        write_demo_dataset(ds, episodes=a.episodes, size=a.size, length=a.length)
    if not (cache / "manifest.json").exists():
        write_oracle_cache(ds, cache)
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not (shards / "manifest.json").exists():
        build_shards(ds, shards, cache=cache, image_size=a.size, horizon=a.horizon)
    build_s = time.perf_counter() - t0

    lerobot = LeRobotDataset("local/synthetic", root=ds,
                             delta_timestamps={"action": [k / 20 for k in range(a.horizon)]})
    ours_rate, ours_n = samples_per_s(ShardDataset(shards), a.batch, a.workers, a.seconds, 10_000,
                                      collate_fn=ShardDataset.collate)   # as the training loop loads
    lr_rate, lr_n = samples_per_s(lerobot, a.batch, a.workers, a.seconds, 10_000)

    recipe = load_recipe(ROOT / "train" / "tiny_cpu.yaml", [
        f"data.dataset={ds}", f"data.cache={cache}", f"data.shards={shards}", f"data.image_size={a.size}",
        f"data.horizon={a.horizon}", f"train.steps={a.train_steps}", f"train.log_every={a.train_steps}",
        f"train.ckpt_every={a.train_steps}", f"train.batch_size={a.batch}", f"train.num_workers={a.workers}",
        f"train.threads={a.threads}"])
    run = work / "run"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    train(recipe, run, progress=False)
    step_s = (time.perf_counter() - t0) / a.train_steps
    wait = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["data_wait_frac"]

    result = {
        "frames": a.episodes * a.length, "image_size": a.size, "views": 2, "horizon": a.horizon,
        "batch": a.batch, "workers": a.workers, "torch_threads": a.threads,
        "shards_samples_per_s": round(ours_rate, 1), "shards_samples": ours_n,
        "lerobot_samples_per_s": round(lr_rate, 1), "lerobot_samples": lr_n,
        "speedup": round(ours_rate / lr_rate, 1), "goal_speedup": 50,
        "dataset_write_s": round(write_s, 1), "shards_build_s": round(build_s, 1),
        "train_steps": a.train_steps, "train_step_s": round(step_s, 3),
        "data_wait_share": round(wait, 4), "goal_data_wait_share": 0.05,
        "note": "same run, same DataLoader settings; LeRobot decodes AV1 with PyAV (torchcodec unavailable)",
    }
    print(f"{'loader':<28}{'samples/s':>12}")
    print(f"{'shards (ShardDataset)':<28}{ours_rate:>12.1f}")
    print(f"{'LeRobotDataset + deltas':<28}{lr_rate:>12.1f}")
    print(f"{'speedup (goal >= 50x)':<28}{ours_rate / lr_rate:>11.1f}x")
    print(f"{'data wait share (goal <5%)':<28}{100 * wait:>11.2f}%  (tiny recipe, {step_s:.3f} s/step)")
    out = ROOT / "benchmarks" / "results" / "loader.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
