"""Precompute throughput: our pipelined, batching client vs the reference per-frame pattern,
and the whole precompute pipeline vs a bare batched forward of the same model.

One demo dataset (blob episodes, two 64 px cameras, AV1 video) and one tiny WAM (the
`wam train` defaults; untrained weights: throughput does not depend on them).
  A  reference pattern: one blocking `infer` request per frame, to `wp-data serve wam`
  B  our client (open_wam(url)):: `infer_batch` requests, several in flight, same server, same frames
  C  `precompute --wam WAM_DIR`: decode, batch, infer, write shards (in process), with 1 and
     with --workers decode-ahead threads (inference itself is always one thread, in order)
  D  bare batched forward: TinyWam.predict on the same frames, already decoded, same batches
Goals: B/A >= 5, 1 - C/D <= 15% (medians of per-repetition ratios). Torch runs 1 thread everywhere (a shared 2-core box).

    .venv/bin/python benchmarks/precompute.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
RESULTS = Path(__file__).parent / "results" / "precompute.json"


def start_server(wam_dir: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "wp_data.cli", "serve", "wam", str(wam_dir), "--port", "0",
                             "--threads", "1"], cwd=REPO, env={**os.environ, "HF_HUB_OFFLINE": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if "serving WAM" not in line:
        proc.kill()
        raise SystemExit(f"server did not start: {line!r}")
    return proc, line.strip().rsplit(" ", 1)[-1]


def per_frame_reference(url: str, batches) -> int:
    from wp_data.wire.protocol import Client
    n = 0
    with Client(url) as c:
        for b in batches:
            for i in range(len(b)):
                r = c.call({"type": "infer", "primary": b.images["primary"][i], "wrist": b.images["wrist"][i],
                            "lang": b.instructions[i], "proprio": b.proprio[i].tolist(), "flip_images": False})
                assert r["ok"], r
                n += 1
    return n


def ours_client(url: str, batches, batch_size: int) -> int:
    from wp_data.wam.open import open_wam
    with open_wam(url, batch_size=batch_size, in_flight=4) as wam:
        return sum(len(wam.predict(b).value) for b in batches)


def bare_forward(wam, batches, batch_size: int) -> int:
    return sum(len(wam.predict(b.slice(s, s + batch_size)).value)
               for b in batches for s in range(0, len(b), batch_size))


def paired(num: list[float], den: list[float]) -> float:
    """Median over repetitions of num_i / den_i (the shared box's load drifts between repetitions)."""
    return round(float(sorted(n / d for n, d in zip(num, den))[len(num) // 2]), 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 episodes x 60 frames instead of 12 x 100")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--image-px", type=int, default=64, help="camera size in the dataset (the WAM sees 32)")
    ap.add_argument("--workers", type=int, default=2, help="precompute decode-ahead workers")
    ap.add_argument("--repeat", type=int, default=5, help="interleaved repetitions; ratios are medians of pairs")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    torch.set_num_threads(1)
    from support.blob_episodes import blob_dataset, untrained_wam_dir
    from wp_data.cache.episode_worker import EpisodeWorker
    from wp_data.cache.precompute import PrecomputeOptions, precompute
    from wp_data.core.executor import Executor
    from wp_data.wam.tiny import TinyWam

    episodes, length = (6, 60) if args.quick else (12, 100)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(f"writing {episodes} x {length} demo frames ...", file=sys.stderr)
        dataset = blob_dataset(tmp / "ds", episodes, length, size=args.image_px)
        wam_dir = untrained_wam_dir(tmp / "wam")
        wam = TinyWam.load(wam_dir)
        worker = EpisodeWorker(dataset, str(wam_dir), PrecomputeOptions(batch_size=args.batch_size), wam=wam)
        batches = [worker.load(ep) for ep in worker.reader.episodes]
        frames = sum(len(b) for b in batches)
        bare_forward(wam, batches[:1], args.batch_size)   # warm up
        runs: dict[str, list[float]] = {}

        def timed(name: str, fn) -> None:
            t = time.perf_counter()
            n = fn()
            runs.setdefault(name, []).append(n / (time.perf_counter() - t))

        proc, url = start_server(wam_dir)
        try:
            ours_client(url, batches[:1], args.batch_size)   # warm up the server
            for rep in range(args.repeat):   # interleaved, paired: the box is shared
                timed("D_bare_batched_forward", lambda: bare_forward(wam, batches, args.batch_size))
                for workers in sorted({1, args.workers}):
                    timed(f"C_precompute_pipeline_workers{workers}", lambda: precompute(
                        dataset, str(wam_dir), tmp / f"cache{workers}_{rep}",
                        PrecomputeOptions(batch_size=args.batch_size), executor=Executor(workers=workers))["rows"])
                timed("A_reference_per_frame", lambda: per_frame_reference(url, batches))
                timed("B_our_client", lambda: ours_client(url, batches, args.batch_size))
                timed("E_precompute_via_server", lambda: precompute(
                    dataset, url, tmp / f"cache_ws_{rep}", PrecomputeOptions(batch_size=args.batch_size),
                    executor=Executor(workers=args.workers))["rows"])
        finally:
            proc.kill()
            proc.wait()
        rates = {k: max(v) for k, v in runs.items()}
        same = all((tmp / "cache1_0" / f).read_bytes() == (tmp / "cache_ws_0" / f).read_bytes()
                   for f in ("manifest.json", "index.npy", "shards/shard-00000.npy"))
    result = {"frames": frames, "episodes": episodes, "image_px": args.image_px, "wam_input_px": wam.spec.preprocessing["size"],
              "batch_size": args.batch_size, "workers": args.workers,
              "repeat": args.repeat, "frames_per_s_best": {k: round(v, 1) for k, v in rates.items()},
              "frames_per_s_all": {k: [round(x, 1) for x in v] for k, v in runs.items()},
              # paired: each repetition's two figures were measured back to back, then the median
              "client_speedup_vs_per_frame": paired(runs["B_our_client"], runs["A_reference_per_frame"]),
              "pipeline_overhead_vs_bare_forward": round(1 - paired(runs["C_precompute_pipeline_workers1"],
                                                                    runs["D_bare_batched_forward"]), 3),
              # decode (client process) and inference (server process) on separate cores, no shared GIL
              "pipeline_via_server_overhead_vs_bare_forward": round(1 - paired(runs["E_precompute_via_server"],
                                                                               runs["D_bare_batched_forward"]), 3),
              "server_cache_equals_local_cache": same,
              "load_average_1min_at_end": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
              "goals": {"client_speedup": ">= 5", "pipeline_overhead": "<= 0.15"}}
    print(f"{'path':<34}{'best frames/s':>14}   all repetitions")
    for k, v in rates.items():
        print(f"{k:<34}{v:>14.1f}   {' '.join(f'{x:.0f}' for x in runs[k])}")
    print(f"our client vs per-frame requests (median of paired runs): x{result['client_speedup_vs_per_frame']} "
          "(goal >= x5)")
    print(f"pipeline (1 worker) overhead vs bare forward (median of paired runs): "
          f"{result['pipeline_overhead_vs_bare_forward']:.1%} "
          "(goal <= 15%)")
    print(f"pipeline via serve wam overhead vs bare forward (median of paired runs): "
          f"{result['pipeline_via_server_overhead_vs_bare_forward']:.1%}")
    out = RESULTS if args.image_px == 64 else RESULTS.with_name(f"precompute_{args.image_px}px.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
