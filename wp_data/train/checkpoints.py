"""Checkpoints of a run folder: written atomically (model, EMA, optimizer, scheduler, RNG,
counters), found through `checkpoints/latest.json`, loaded back for resume or serving.

    RUN/checkpoints/step_0000100/{model,ema}.safetensors optimizer.pt trainer.pt
    RUN/checkpoints/latest.json
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from wp_data.core import outputs
from wp_data.core.errors import UserError


def save_checkpoint(out: Path, step: int, model, ema, opt, sched, counters: dict) -> Path:
    """Write checkpoint `step` whole (staged beside it, fsynced, renamed) and point latest.json
    at it. A full disk leaves no partial `step_*.tmp` and is a UserError: the run resumes
    from the previous checkpoint once there is space."""
    from safetensors import SafetensorError
    final = out / "checkpoints" / f"step_{step:07d}"
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)   # a killed run's
    try:
        with outputs.staged_dir(final, "train checkpoint", staging=tmp) as tmp:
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
        outputs.write_text(out / "checkpoints" / "latest.json", json.dumps({"step": step, "path": final.name}))
    except (OSError, SafetensorError, RuntimeError) as e:
        if isinstance(e, RuntimeError) and not _disk_error(e):
            raise
        raise UserError(f"run {out}: cannot write checkpoint {final.name} ({_short(e)}); free space on "
                        f"{out} and rerun with --resume (it continues from the last whole checkpoint)") from None
    return final


def _disk_error(e: BaseException) -> bool:
    """torch.save reports a full disk as a RuntimeError from its zip writer."""
    text = str(e).lower()
    return any(w in text for w in ("no space", "file write failed", "unexpected pos", "disk quota"))


def _short(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return str(e).splitlines()[0][:200] if str(e) else type(e).__name__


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
