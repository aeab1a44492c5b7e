"""Loader benchmark: our shard Dataset vs LeRobotDataset for the same training samples.

Both sides serve the same frames, the same K-step action chunks (LeRobot through
delta_timestamps, with its `action_is_pad` mask) and the same images (two AV1 video views,
stored at the training resolution so neither side resizes), through a torch DataLoader
with random sampling, the same batch size and worker count, in the same run. Ours also
serves the WAM priors. The anchors, side by side: LeRobotDataset with PyAV, with torchcodec
(float frames, and uint8 frames: its best configuration), and StreamingLeRobotDataset (an
iterable dataset: its own shuffle buffer, timed from the start so the buffer fill counts).
torchcodec needs FFmpeg's shared libraries (`apt-get install ffmpeg`); without them those
rows are null with the reason. The physical ceiling: bytes per shard sample times samples/s
against np.copyto of one batch of the same bytes. Then the share of a training step spent
waiting for data, on the tiny recipe at the same image size.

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
                  collate_fn=None, iterable: bool = False) -> tuple[float, int]:
    import torch
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, shuffle=not iterable, num_workers=workers,
                                         generator=torch.Generator().manual_seed(0), collate_fn=collate_fn)
    it, n = iter(loader), 0
    start = time.perf_counter()
    if not iterable:       # first batch opens files / starts workers; a stream's first fills its buffer
        next(it)
        start = time.perf_counter()
    for i, b in enumerate(it):
        n += len(b["action"] if "action" in b else b["actions"])
        if time.perf_counter() - start > budget_s or i + 1 >= max_batches:
            break
    return n / (time.perf_counter() - start), n


def torchcodec_missing() -> str | None:
    """Why torchcodec cannot decode here (its FFmpeg shared libraries), or None."""
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401  (loads libavcodec)
    except (ImportError, OSError, RuntimeError) as e:
        return f"torchcodec unavailable ({type(e).__name__}); apt-get install ffmpeg"
    return None


def memcpy_ceiling(ours, batch: int, repeats: int = 50) -> dict:
    """np.copyto of one batch's bytes (as the shard loader serves it) between two buffers."""
    import numpy as np
    sample = ours.__getitems__(list(range(batch)))
    nbytes = sum(v.numpy().nbytes for v in sample.values())
    src, dst = np.random.default_rng(0).integers(0, 255, nbytes, np.uint8), np.empty(nbytes, np.uint8)
    np.copyto(dst, src)
    start = time.perf_counter()
    for _ in range(repeats):
        np.copyto(dst, src)
    return {"sample_bytes": nbytes // batch, "bytes_per_s": repeats * nbytes / (time.perf_counter() - start)}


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
    from support.train_synthetic import write_demo_dataset, write_oracle_cache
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

    deltas = {"action": [k / 20 for k in range(a.horizon)]}
    ours = ShardDataset(shards)
    ours_rate, ours_n = samples_per_s(ours, a.batch, a.workers, a.seconds, 10_000,
                                      collate_fn=ShardDataset.collate)   # as the training loop loads
    lr_rate, lr_n = samples_per_s(LeRobotDataset("local/synthetic", root=ds, delta_timestamps=deltas,
                                                 video_backend="pyav"), a.batch, a.workers, a.seconds, 10_000)
    anchors = {"lerobot_pyav": {"samples_per_s": round(lr_rate, 1), "samples": lr_n}}
    why_not = torchcodec_missing()
    for name, kw in (("lerobot_torchcodec", {}), ("lerobot_torchcodec_uint8", {"return_uint8": True})):
        if why_not:
            anchors[name] = {"samples_per_s": None, "skipped": why_not}
            continue
        rate, n = samples_per_s(LeRobotDataset("local/synthetic", root=ds, delta_timestamps=deltas,
                                               video_backend="torchcodec", **kw), a.batch, a.workers, a.seconds, 10_000)
        anchors[name] = {"samples_per_s": round(rate, 1), "samples": n}
    if why_not:
        anchors["streaming_lerobot"] = {"samples_per_s": None, "skipped": why_not}
    else:
        from lerobot.datasets.streaming_dataset import StreamingLeRobotDataset
        stream = StreamingLeRobotDataset("local/synthetic", root=ds, delta_timestamps=deltas, return_uint8=True)
        rate, n = samples_per_s(stream, a.batch, a.workers, a.seconds, 10_000, iterable=True)
        anchors["streaming_lerobot"] = {"samples_per_s": round(rate, 1), "samples": n}
    best = max((k for k in anchors if anchors[k]["samples_per_s"]), key=lambda k: anchors[k]["samples_per_s"])
    ceiling = memcpy_ceiling(ours, a.batch)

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
        "anchors": anchors, "best_anchor": best,
        "speedup_vs_best": round(ours_rate / anchors[best]["samples_per_s"], 1),
        "sample_bytes": ceiling["sample_bytes"],
        "shards_bytes_per_s": round(ours_rate * ceiling["sample_bytes"]),
        "memcpy_bytes_per_s": round(ceiling["bytes_per_s"]),
        "memcpy_samples_per_s": round(ceiling["bytes_per_s"] / ceiling["sample_bytes"], 1),
        "share_of_memcpy": round(ours_rate * ceiling["sample_bytes"] / ceiling["bytes_per_s"], 4),
        "dataset_write_s": round(write_s, 1), "shards_build_s": round(build_s, 1),
        "train_steps": a.train_steps, "train_step_s": round(step_s, 3),
        "data_wait_share": round(wait, 4), "goal_data_wait_share": 0.05,
        "note": "same run, same data, same DataLoader settings (random sampling; the stream shuffles itself)",
    }
    print(f"{'loader':<28}{'samples/s':>12}")
    print(f"{'shards (ShardDataset)':<28}{ours_rate:>12.1f}")
    for name, row in anchors.items():
        print(f"{name:<28}{row['samples_per_s'] or float('nan'):>12.1f}  {row.get('skipped', '')}")
    print(f"{'speedup vs PyAV (goal 50x)':<28}{ours_rate / lr_rate:>11.1f}x")
    print(f"{'speedup vs best anchor':<28}{result['speedup_vs_best']:>11.1f}x  ({best})")
    print(f"{'memcpy ceiling':<28}{result['memcpy_samples_per_s']:>12.1f}  ({ceiling['sample_bytes']} B/sample; "
          f"shards reach {100 * result['share_of_memcpy']:.1f}% of it)")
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
