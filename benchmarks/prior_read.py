"""Random-access prior reads: our shards vs the World Pilot per-episode .npz layout.

Same priors (Cosmos shapes: latents [2, 16, 28, 28] f16, chunk [16, 7] f16, value f32) stored
both ways: World Pilot's np.savez_compressed episode files, read the way its trainer does
(an LRU of 4 decompressed episodes), and our prior cache made from them by
`wp-data cache import`. Both read the same random (episode, frame) samples.

    .venv/bin/python benchmarks/prior_read.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from wp_data.cache.prior_cache import PriorCache  # noqa: E402
from wp_data.cache.worldpilot_npz import import_npz  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "prior_read.json"


def write_npz_layout(root: Path, episodes: int, length: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    split = root / "libero_demo_no_noops_lerobot"
    split.mkdir(parents=True)
    for ep in range(episodes):
        # smooth-ish latents (a random walk over time) compress like real ones do, a little
        base = rng.standard_normal((1, 2, 16, 28, 28)).astype(np.float32)
        drift = rng.standard_normal((length, 1, 1, 1, 1)).astype(np.float32).cumsum(0) * 0.05
        np.savez_compressed(split / f"episode_{ep:06d}.npz",
                            future_image_latents=(base + drift).astype(np.float16),
                            action_chunk=rng.uniform(-1, 1, (length, 16, 7)).astype(np.float16),
                            value=np.linspace(0, 1, length, dtype=np.float32))
    return split


class NpzLruReader:
    """World Pilot's trainer pattern: join by (episode, frame), keep 4 decompressed episodes."""

    def __init__(self, split: Path, size: int = 4):
        self.split, self.size, self.lru = split, size, OrderedDict()

    def read(self, ep: int, frame: int):
        if ep in self.lru:
            self.lru.move_to_end(ep)
        else:
            with np.load(self.split / f"episode_{ep:06d}.npz", allow_pickle=False) as z:
                self.lru[ep] = {k: z[k] for k in ("future_image_latents", "action_chunk", "value")}
            if len(self.lru) > self.size:
                self.lru.popitem(last=False)
        e = self.lru[ep]
        return e["future_image_latents"][frame], e["action_chunk"][frame], e["value"][frame]


def timed_reads(read, samples: np.ndarray, budget_s: float) -> tuple[float, int]:
    start, n = time.perf_counter(), 0
    for ep, frame in samples:
        read(int(ep), int(frame))
        n += 1
        if n % 16 == 0 and time.perf_counter() - start > budget_s:
            break
    return n / (time.perf_counter() - start), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 episodes x 100 frames instead of 40 x 150")
    ap.add_argument("--seconds", type=float, default=None, help="time budget per reader")
    args = ap.parse_args()
    episodes, length = (10, 100) if args.quick else (40, 150)
    budget = args.seconds or (5.0 if args.quick else 15.0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        print(f"writing {episodes} x {length} frames of priors in the World Pilot layout ...", file=sys.stderr)
        split = write_npz_layout(root / "npz", episodes, length)
        import_npz(split, root / "cache")
        cache = PriorCache.open(root / "cache")
        rng = np.random.default_rng(1)
        samples = np.stack([rng.integers(0, episodes, 200_000), rng.integers(0, length, 200_000)], axis=1)

        def ours(ep, frame):
            return cache.read(cache.row(ep, frame))

        # the same answers, or the comparison means nothing
        ref = NpzLruReader(split)
        for ep, frame in samples[:20]:
            for a, b in zip(ours(ep, frame), ref.read(int(ep), int(frame))):
                assert np.array_equal(a, b)
        ours(0, 0)
        npz_rate, npz_n = timed_reads(NpzLruReader(split).read, samples, budget)
        our_rate, our_n = timed_reads(ours, samples, budget)
    result = {"episodes": episodes, "frames_per_episode": length, "latent_shape": [2, 16, 28, 28],
              "npz_lru4_reads_per_s": round(npz_rate, 1), "npz_reads": npz_n,
              "prior_cache_reads_per_s": round(our_rate, 1), "prior_cache_reads": our_n,
              "speedup": round(our_rate / npz_rate, 1), "goal_speedup": 200}
    print(f"{'reader':<36}{'reads/s':>12}{'reads':>10}")
    print(f"{'World Pilot .npz, LRU of 4 episodes':<36}{npz_rate:>12.1f}{npz_n:>10}")
    print(f"{'wp_data prior cache (memory map)':<36}{our_rate:>12.1f}{our_n:>10}")
    print(f"speedup x{result['speedup']} (goal >= x200)")
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
