"""Benchmark `wp-data validate` on a large LeRobot v3.0 dataset with two cameras.

Measures validation throughput (frames/s, every check, every frame decoded) against the
anchor: reading the same dataset once through `LeRobotDataset` (sequential `ds[i]`, its
best case; measured on a prefix, it is slow), and the resident memory over the run,
sampled every 0.1 s, to show it stays flat as episodes stream past.

    .venv/bin/python benchmarks/validate.py            # 100k frames (generation ~7 min once)
    .venv/bin/python benchmarks/validate.py --quick    # 5k frames
    .venv/bin/python benchmarks/validate.py --frames 20000 --data /tmp/ds20k

Writes benchmarks/results/validate.json. The generated dataset is cached under --data.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "validate.json"


def generate(root: Path, frames: int, episode_len: int, size: int) -> float:
    """Write the dataset with lerobot's own API (streaming video encoder); returns seconds."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    feats = {f"observation.images.{c}": {"dtype": "video", "shape": (size, size, 3),
                                         "names": ["height", "width", "channels"]}
             for c in ("agentview", "wrist")}
    feats["observation.state"] = {"dtype": "float32", "shape": (8,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    t0 = time.perf_counter()
    ds = LeRobotDataset.create("bench/validate", fps=20, features=feats, root=tmp,
                               use_videos=True, streaming_encoding=True)
    rng = np.random.default_rng(0)
    scene = rng.integers(20, 235, (size, 3 * size, 3), dtype=np.uint8)
    n_eps = max(1, frames // episode_len)
    for e in tqdm(range(n_eps), desc="generate", unit="ep", file=sys.stderr):
        t = np.arange(episode_len)
        act = np.zeros((episode_len, 7), np.float32)
        act[:, :6] = 0.5 * np.sin(0.1 * t[:, None] + e + np.arange(6))
        act[:, 6] = np.where(t >= episode_len // 2, 1.0, -1.0)
        state = np.zeros((episode_len, 8), np.float32)
        state[:, :6] = np.array([0.1, 0, 0.8, 3.0, 0.1, 0]) + 0.01 * np.cumsum(act[:, :6], 0)
        grip = 0.04 * (1 - np.clip((t - episode_len // 2) / 3, 0, 1))
        state[:, 6], state[:, 7] = grip, -grip
        for i in range(episode_len):
            view = scene[:, (i + e) % (2 * size):(i + e) % (2 * size) + size]
            ds.add_frame({"observation.images.agentview": view, "observation.images.wrist": view[::-1],
                          "observation.state": state[i], "action": act[i], "task": f"task {e % 4}"})
        ds.save_episode()
    ds.finalize()
    os.replace(tmp, root)
    return time.perf_counter() - t0


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_ours_fresh(root: Path) -> dict:
    """In a fresh interpreter, so the memory figure is validation's, not the generator's."""
    import subprocess
    out = subprocess.run([sys.executable, __file__, "--_ours", str(root)], check=True,
                         stdout=subprocess.PIPE, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def run_ours(root: Path) -> dict:
    from wp_data.validate import validate
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample():
        while not done.is_set():
            samples.append((time.perf_counter(), _rss_mb()))
            time.sleep(0.1)

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    report = validate(root, progress=True).report
    wall = time.perf_counter() - t0
    done.set()
    def peak_by(share: float) -> float:     # highest RSS seen in the first `share` of the run
        return round(max([m for t, m in samples if t - t0 <= share * wall] or [samples[0][1]]), 1)

    return {"frames": report.frames, "episodes": report.episodes, "seconds": round(wall, 2),
            "frames_per_s": round(report.frames / wall, 1),
            "rss_peak_mb_by_share_of_run": {s: peak_by(s) for s in (0.25, 0.5, 0.75, 1.0)},
            "findings": report.counts}


def run_anchor(root: Path, n: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("bench/validate", root=root)
    n = min(n, len(ds))
    ds[0]                                          # open the decoders outside the timing
    t0 = time.perf_counter()
    for i in range(n):
        ds[i]
    wall = time.perf_counter() - t0
    return {"frames": n, "seconds": round(wall, 2), "frames_per_s": round(n / wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="5,000 frames, 1,000 anchor frames")
    ap.add_argument("--episode-len", type=int, default=250)
    ap.add_argument("--size", type=int, default=64, help="camera image side (px)")
    ap.add_argument("--anchor-frames", type=int, default=2000)
    ap.add_argument("--data", type=Path, default=None, help="dataset cache folder")
    ap.add_argument("--_ours", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args._ours:
        print(json.dumps(run_ours(args._ours)))
        return
    if args.quick:
        args.frames, args.anchor_frames = 5000, 1000
    root = args.data or Path(f"/tmp/wp_data_bench/validate_{args.frames}_{args.size}px")
    root.parent.mkdir(parents=True, exist_ok=True)
    gen_s = None
    if not (root / "meta" / "info.json").exists():
        gen_s = round(generate(root, args.frames, args.episode_len, args.size), 1)
    ours = run_ours_fresh(root)
    anchor = run_anchor(root, args.anchor_frames)
    result = {"dataset": str(root), "frames": ours["frames"], "episodes": ours["episodes"],
              "cameras": 2, "image_px": args.size, "codec": "av1 (lerobot default)",
              "cpu_cores": os.cpu_count(), "generate_s": gen_s, "validate": ours,
              "anchor_lerobotdataset_sequential": anchor,
              "speedup_vs_anchor": round(ours["frames_per_s"] / anchor["frames_per_s"], 2)}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\n{'':28}{'frames':>9}{'seconds':>10}{'frames/s':>11}")
    print(f"{'wp-data validate (all)':28}{ours['frames']:>9}{ours['seconds']:>10}{ours['frames_per_s']:>11}")
    print(f"{'LeRobotDataset read once':28}{anchor['frames']:>9}{anchor['seconds']:>10}"
          f"{anchor['frames_per_s']:>11}")
    rss = ours["rss_peak_mb_by_share_of_run"]
    print(f"speedup {result['speedup_vs_anchor']}x; peak RSS after 25/50/75/100% of the run: "
          f"{' / '.join(f'{v:.0f}' for v in rss.values())} MB -> {RESULTS}")


if __name__ == "__main__":
    main()
