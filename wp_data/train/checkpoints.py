"""Checkpoints of a run folder: written atomically (model, EMA, optimizer, scheduler, RNG,
counters), found through `checkpoints/latest.json`, loaded back for resume or serving.

    RUN/checkpoints/step_0000100/{model,ema}.safetensors optimizer.pt trainer.pt
    RUN/checkpoints/latest.json
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def save_checkpoint(out: Path, step: int, model, ema, opt, sched, counters: dict) -> Path:
    final = out / "checkpoints" / f"step_{step:07d}"
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
    if ema is not None:
        save_file({k: v.contiguous() for k, v in ema.state_dict().items()}, tmp / "ema.safetensors")
    torch.save(opt.state_dict(), tmp / "optimizer.pt")
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    torch.save({"step": step, "scheduler": sched.state_dict(), "sampler": {"step": step},
                "counters": counters, "rng": rng}, tmp / "trainer.pt")
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    latest = out / "checkpoints" / "latest.json"
    (out / "checkpoints" / ".latest.tmp").write_text(json.dumps({"step": step, "path": final.name}))
    os.replace(out / "checkpoints" / ".latest.tmp", latest)
    return final


def latest_checkpoint(out: Path) -> Path | None:
    latest = out / "checkpoints" / "latest.json"
    return out / "checkpoints" / json.loads(latest.read_text())["path"] if latest.exists() else None


def load_checkpoint(path: Path, model, ema, opt, sched) -> tuple[int, dict]:
    model.load_state_dict(load_file(path / "model.safetensors"))
    if ema is not None and (path / "ema.safetensors").exists():
        ema.load_state_dict(load_file(path / "ema.safetensors"))
    opt.load_state_dict(torch.load(path / "optimizer.pt", weights_only=True))
    state = torch.load(path / "trainer.pt", weights_only=True)
    sched.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["rng"]["torch"])
    if "cuda" in state["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    return int(state["sampler"]["step"]), dict(state["counters"])
