"""GPU training benchmark: samples/s, peak memory and data wait of a training step, for the
ConvBackbone policy and each VLM family, in bf16, at batch sizes doubling up to memory.

The step is the training loop's (wp_data/train/loop.py): the recipe's shards through
ShardDataset, StepSampler and a torch DataLoader, the loop's draws and dropout, bf16 autocast,
AdamW, grad clipping, the EMA where the recipe keeps one, DDP under torchrun. The recipes
are the shipped ones: train/libero_worldpilot.yaml (conv) and train/libero_worldpilot_vlm.yaml
(a VLM: LoRA, bf16 weights, gradient checkpointing), with `model.backbone` set per case.
Data: a synthetic demo dataset (tests/support/train_synthetic.py) and its oracle prior cache, built
in a temp folder, then shards at the recipe's image size; the sampler's rows are the shard
rows repeated, so a large batch draws real rows through the real loader. Per case and batch:

  samples/s          global batch x timed steps / their wall time (after warmup steps)
  peak memory        torch.cuda.max_memory_allocated over the model, optimizer and steps
                     (the largest rank's under torchrun)
  data wait share    time blocked on the loader (next batch + its copy to the device) over
                     the whole step; compute ends with a cuda synchronize

The batch doubles from 1 until CUDA runs out of memory (that batch is recorded as oom) or
--max-batch. VLMs: a family's Hub weights where they are in the Hugging Face cache
(HF_HUB_OFFLINE is set; nothing is downloaded), else a tiny random model of the family
(tests/support/vlm_tiny.py: its figures measure the pipeline, not the VLM); or name one with
--backbone hf:REPO@REV (or a model folder). With --nproc N the cases run again under
`torchrun --standalone --nproc_per_node N` (this script launches it), at the batch sizes that
fit one GPU. Without CUDA only the smallest case runs, on the CPU (conv, batch 1, 64 px), and
the results say the GPU figures are not measured.

    .venv/bin/python benchmarks/gpu.py                  # every case on one GPU
    .venv/bin/python benchmarks/gpu.py --nproc 8        # and under torchrun on 8
Writes benchmarks/results/gpu.json (--out elsewhere).
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))          # the synthetic demo writer and the tiny VLMs
os.environ.setdefault("HF_HUB_OFFLINE", "1")     # cached weights only: a benchmark downloads nothing
RESULTS = ROOT / "benchmarks" / "results" / "gpu.json"
CONV_RECIPE = ROOT / "train" / "libero_worldpilot.yaml"
VLM_RECIPE = ROOT / "train" / "libero_worldpilot_vlm.yaml"
# each family's Hub weights (the reference's sizes), used where cached; else tests/support/vlm_tiny.py's
HUB = {"smolvlm": "hf:HuggingFaceTB/SmolVLM2-256M-Video-Instruct", "qwen2_5_vl": "hf:Qwen/Qwen2.5-VL-3B-Instruct",
       "paligemma": "hf:google/paligemma2-3b-pt-224"}
CASES = ["conv", *HUB]
NOT_MEASURED = "GPU figures are not measured"


# ---------------------------------------------------------------- data and backbones

def build_data(work: Path, image_size: int, episodes: int, length: int) -> dict[str, Path]:
    """Synthetic demos, their oracle prior cache and shards at `image_size`, in `work` (reused)."""
    from support.train_synthetic import write_demo_dataset, write_oracle_cache
    from wp_data.shards import build_shards
    ds, cache, shards = work / "dataset", work / "cache", work / f"shards-{image_size}"
    if not (ds / "meta" / "info.json").exists():
        write_demo_dataset(ds, episodes=episodes, size=min(image_size, 128), length=length)
    if not (cache / "manifest.json").exists():
        write_oracle_cache(ds, cache)
    if not (shards / "manifest.json").exists():
        build_shards(ds, shards, cache=cache, image_size=image_size, horizon=10)
    return {"dataset": ds, "cache": cache, "shards": shards}


def backbone_for(case: str, work: Path) -> tuple[str, str]:
    """(model.backbone value, what the weights are) for a case name, a hf: name or a folder."""
    from wp_data.core.errors import UserError
    from wp_data.train.vlm import resolve_weights
    if case == "conv":
        return "conv", "trained from scratch"
    if case in HUB:
        try:
            ref = resolve_weights(HUB[case])
            return HUB[case], f"{ref['repo']}@{ref['commit']}"
        except UserError:          # not cached: the family's tiny random model
            from support.vlm_tiny import tiny_vlm
            folder = work / "tiny" / case
            if not (folder / "config.json").exists():
                tiny_vlm(case, folder)
            return str(folder), f"tiny random {case} (tests/support/vlm_tiny.py; {HUB[case][3:]} is not cached)"
    ref = resolve_weights(case)
    return case, f"{ref['repo']}@{ref['commit']}" if "repo" in ref else f"{ref['path']} (sha256 {ref['sha256'][:12]})"


def recipe_for(backbone: str, data: dict, image_size: int, batch: int, workers: int, on_gpu: bool):
    from wp_data.train.recipe import load_recipe
    over = [f"data.dataset={data['dataset']}", f"data.cache={data['cache']}", f"data.shards={data['shards']}",
            f"data.image_size={image_size}", f"train.batch_size={batch}", f"train.num_workers={workers}",
            "data.verify_checksums=false"]
    if backbone != "conv":
        over.append(f"model.backbone={backbone}")
    if not on_gpu:
        over.append("train.threads=1")
    return load_recipe(CONV_RECIPE if backbone == "conv" else VLM_RECIPE, over)


# ---------------------------------------------------------------- one case: the loop's step, timed

def measure(backbone: str, data: dict, image_size: int, batch: int, workers: int, warmup: int, steps: int,
            seconds: float) -> dict:
    """Train steps of the recipe's policy at per-device `batch`: samples/s, peak memory, data wait."""
    import numpy as np
    import torch
    from wp_data.train.data import open_shards, split_rows
    from wp_data.train.distributed import Dist, StepSampler, step_draws
    from wp_data.train.loop import dropout_for, policy_config, to_device
    from wp_data.train.optim import optimizer
    from wp_data.train.policy import WorldPilotPolicy
    from wp_data.train.vlm import parameter_counts
    dist = Dist.from_env()
    cuda = dist.device.type == "cuda"
    recipe = recipe_for(backbone, data, image_size, batch, workers, cuda)
    t = recipe.train
    if not cuda:
        torch.set_num_threads(t.threads)
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dist.device)
    ds = open_shards(recipe)
    rows, _ = split_rows(ds, 0)
    need = (warmup + steps) * batch * dist.world
    rows = np.tile(rows, max(1, math.ceil(need / len(rows))))   # real rows, repeated to fill big batches
    torch.manual_seed(t.seed)
    cfg = policy_config(recipe, ds)
    model = WorldPilotPolicy(cfg).to(dist.device)
    ema = WorldPilotPolicy(cfg).to(dist.device).requires_grad_(False) if t.ema_decay else None
    if ema is not None:
        ema.load_state_dict(model.state_dict())
    counts = parameter_counts(model)
    net = model
    if dist.world > 1:
        unused = recipe.model.dropout_mode == "batch" and recipe.model.condition_dropout > 0
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dist.device.index] if cuda else None,
                                                        find_unused_parameters=unused)
    opt = optimizer(model, recipe)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=StepSampler(rows, batch, dist, t.seed, 0, warmup + steps),
                                         collate_fn=ds.collate, num_workers=t.num_workers, pin_memory=cuda)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if (t.amp and cuda) else nullcontext()
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    wait = busy = 0.0
    done = 0
    it = iter(loader)
    for step in range(warmup + steps):
        if step == warmup:                       # first steps: worker start, allocator, cudnn choices
            dist.barrier()
            wait = busy = 0.0
            start = time.perf_counter()
        tick = time.perf_counter()
        b = to_device(next(it), dist.device)
        sync()
        now = time.perf_counter()
        draws = step_draws(recipe, step, dist, (cfg.horizon, cfg.action_dim))
        drop, _ = dropout_for(recipe, draws, dist.device)
        with amp:
            loss = net(b, draws["noise"].to(dist.device), draws["u"].to(dist.device), drop)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
        opt.step()
        if ema is not None:
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.lerp_(pm, 1 - t.ema_decay)
        sync()
        end = time.perf_counter()
        wait, busy = wait + now - tick, busy + end - now
        if step >= warmup:
            done += 1
            if dist.world == 1 and end - start > seconds:   # ranks must stop at the same step: steps only
                break
    dist.barrier()
    elapsed = time.perf_counter() - start
    del it, loader
    peak = None
    if cuda:
        peak = torch.tensor(float(torch.cuda.max_memory_allocated(dist.device)), device=dist.device)
        if dist.world > 1:
            torch.distributed.all_reduce(peak, op=torch.distributed.ReduceOp.MAX)
        peak = round(float(peak) / 2**30, 3)
    return {"batch": batch, "global_batch": batch * dist.world, "steps": done,
            "samples_per_s": round(batch * dist.world * done / elapsed, 2),
            "step_s": round(elapsed / done, 4), "peak_memory_gb": peak,
            "data_wait_share": round(wait / max(wait + busy, 1e-9), 4), "loss": round(float(loss.detach()), 4),
            "parameters": counts, "amp_bf16": bool(t.amp and cuda), "vlm_dtype": recipe.model.vlm_dtype
            if backbone != "conv" else None, "vlm_train": recipe.model.vlm_train if backbone != "conv" else None}


def sweep(backbone: str, batches: list[int], a, data: dict) -> list[dict]:
    """`measure` at each batch until CUDA runs out of memory (that row says oom)."""
    import torch
    rows = []
    for batch in batches:
        oom = False
        try:
            rows.append(measure(backbone, data, a.image_size, batch, a.workers, a.warmup, a.steps, a.seconds))
        except torch.cuda.OutOfMemoryError:
            oom = True
        gc.collect()                 # outside the except: the traceback's frames hold the tensors
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        if oom:
            rows.append({"batch": batch, "oom": True})
            break
        r = rows[-1]
        if int(os.environ.get("RANK", "0")) == 0:        # one line per batch under torchrun too
                print(f"  batch {batch:>5}: {r['samples_per_s']:>9.1f} samples/s  peak {r['peak_memory_gb'] or 0:>7.2f} GB  "
                  f"data wait {100 * r['data_wait_share']:>5.1f}%", flush=True)
    return rows


def doubling(limit: int) -> list[int]:
    return [1 << i for i in range(limit.bit_length()) if 1 << i <= limit]


# ---------------------------------------------------------------- torchrun

def torchrun_line(nproc: int, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
            str(Path(__file__).resolve()), *extra]


def run_torchrun(a, cases: list[dict], work: Path) -> dict:
    """The cases again on `a.nproc` GPUs (DDP), at the batch sizes that fit one GPU."""
    plan = [{"case": c["case"], "backbone": c["backbone"], "batches": [r["batch"] for r in c["rows"] if not r.get("oom")]}
            for c in cases]
    (work / "plan.json").write_text(json.dumps(plan))
    part = work / "torchrun.json"
    cmd = torchrun_line(a.nproc, ["--worker", str(work), "--image-size", str(a.image_size), "--workers",
                                  str(a.workers), "--warmup", str(a.warmup), "--steps", str(a.steps),
                                  "--seconds", str(a.seconds)])
    print(" ".join(cmd), flush=True)
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    done = json.loads(part.read_text()) if part.exists() else []
    return {"nproc": a.nproc, "torchrun": "torchrun " + " ".join(cmd[3:]), "exit_code": rc, "cases": done}


def worker(a) -> int:
    """A torchrun rank: run plan.json's cases; rank 0 writes torchrun.json after each."""
    import torch
    work = Path(a.worker)
    data = json.loads((work / "data.json").read_text())
    results = []
    for p in json.loads((work / "plan.json").read_text()):
        rows = sweep(p["backbone"], p["batches"], a, data)
        results.append({"case": p["case"], "rows": rows})
        if int(os.environ.get("RANK", "0")) == 0:
            (work / "torchrun.json").write_text(json.dumps(results))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0


# ---------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backbone", action="append", default=None, metavar="CASE",
                   help=f"conv, a family ({', '.join(HUB)}), hf:REPO@REV or a model folder; repeat for more "
                        "(default: conv and every family)")
    p.add_argument("--nproc", type=int, default=0, help="also run the cases under torchrun on N GPUs")
    p.add_argument("--image-size", type=int, default=224, help="px a side (the recipes': 224)")
    p.add_argument("--max-batch", type=int, default=2048, help="largest per-device batch tried")
    p.add_argument("--workers", type=int, default=8, help="DataLoader workers (the recipes': 8)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps per batch size")
    p.add_argument("--steps", type=int, default=20, help="timed steps per batch size, at most")
    p.add_argument("--seconds", type=float, default=30.0, help="timed seconds per batch size, at most")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--keep", type=Path, help="keep (and reuse) the data in this folder")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)   # a torchrun rank (this script launches it)
    a = p.parse_args(argv)
    if a.worker:
        return worker(a)
    import torch
    cuda = torch.cuda.is_available()
    cases = a.backbone or CASES
    if not cuda:       # the smallest case only, on the CPU: proves the path, measures no GPU
        a.image_size, a.workers, a.warmup, a.steps, a.episodes, a.length = 64, 0, 1, 3, 4, 20
        cases, batches = ["conv"], [1]
    else:
        batches = doubling(a.max_batch)
    work = a.keep or Path(tempfile.mkdtemp(prefix="wp-gpu-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = build_data(work, a.image_size, a.episodes, a.length)
    (work / "data.json").write_text(json.dumps({k: str(v) for k, v in data.items()}))
    data_s = time.perf_counter() - t0
    results = []
    for case in cases:
        backbone, weights = backbone_for(case, work)
        print(f"{case}: {weights}", flush=True)
        results.append({"case": case, "backbone": backbone, "weights": weights,
                        "rows": sweep(backbone, batches, a, data)})
    device = torch.cuda.get_device_name(0) if cuda else f"CPU ({platform.processor() or platform.machine()})"
    if not cuda:
        multi = {"not_measured": f"{NOT_MEASURED} (no CUDA device)",
                 "command": ".venv/bin/python benchmarks/gpu.py --nproc N (it launches torchrun --standalone "
                            "--nproc_per_node N benchmarks/gpu.py --worker ...)"}
    elif a.nproc > 1:
        multi = run_torchrun(a, results, work)
    else:
        multi = {"not_measured": "not run (pass --nproc N)", "command": ".venv/bin/python benchmarks/gpu.py --nproc N"}
    doc = {
        "gpu_figures": "measured" if cuda else f"{NOT_MEASURED} (no CUDA device; the smallest case ran on the CPU)",
        "device": device, "gpus": torch.cuda.device_count() if cuda else 0, "torch": torch.__version__,
        "cuda": torch.version.cuda if cuda else None, "image_size": a.image_size, "workers": a.workers,
        "warmup_steps": a.warmup, "max_timed_steps": a.steps, "rows_in_shards": a.episodes * a.length,
        "data_build_s": round(data_s, 1), "single_gpu" if cuda else "cpu_smallest_case": results, "torchrun": multi,
        "command": ".venv/bin/python benchmarks/gpu.py" + (f" --nproc {a.nproc}" if a.nproc else ""),
        "note": "the training loop's step (loader, draws, bf16 autocast, AdamW, clip, EMA, DDP); peak memory is "
                "torch.cuda.max_memory_allocated; a tiny random VLM's figures measure the pipeline, not the VLM",
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    if not cuda:
        print(f"{NOT_MEASURED}: no CUDA device here; ran the smallest case (conv, batch 1, {a.image_size} px) on the CPU")
    print(f"wrote {a.out}")
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
