"""Crash safety: SIGKILL `ingest`, `precompute`, `shards build` and `train` at seeded random
points, rerun, and the result equals an uninterrupted run.

Each stage runs as a real child process (forked from a zygote that has the heavy imports
done, see zygote.py). Per stage: one uninterrupted run (timed: D seconds), then a chain of
runs killed at seeded random times in [0.1 D, 0.8 D] and rerun with the same command, and a
last rerun to the end. Outputs compared: datasets by parquet tables + every decoded video
frame, caches and shards by the sha256 of every file, training by the parameters after N
steps (CPU, torch deterministic algorithms). Kill points are written to
benchmarks/results/crash_resume.json for docs/reliability.md.
"""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from reliability.common import REPO, RESULTS, tree_hashes

pytestmark = pytest.mark.slow   # minutes on 2 cores: `./wp test --fast` leaves it out


SEED = 20261213
KILLS_PER_STAGE = 3
LIBERO_PROFILE = REPO / "pipelines" / "libero_hdf5.yaml"
TRAIN_RECIPE = REPO / "train" / "tiny_cpu.yaml"
KILL_LOG: dict[str, list[dict]] = {}


class Zygote:
    def __init__(self, work: Path):
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("zygote.py"))], cwd=work,
                                     env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert "ready" in json.loads(self.proc.stdout.readline())
        self.work = work
        self.n = 0

    def _ask(self, req: dict) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def start(self, argv: list[str], deterministic: bool = False) -> tuple[int, Path]:
        self.n += 1
        log = self.work / f"run{self.n:03d}.log"
        return self._ask({"run": argv, "log": str(log), "deterministic": deterministic})["pid"], log

    def wait(self, pid: int) -> int:
        return self._ask({"wait": pid})["rc"]

    def run(self, argv: list[str], **kw) -> float:
        t0 = time.perf_counter()
        pid, log = self.start(argv, **kw)
        rc = self.wait(pid)
        assert rc == 0, f"wp-data {' '.join(argv)} exited {rc}:\n{log.read_text()[-3000:]}"
        return time.perf_counter() - t0

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("crash"))
    yield z
    z.close()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "crash_resume.json").write_text(json.dumps({"seed": SEED, "stages": KILL_LOG}, indent=2))


def files_of(out: Path) -> int:
    """Files the stage has on disk for `out`: the output itself and its hidden staging /
    temp folders beside it (.ds.wp_staging, .shards.tmp-*), never the reference copy."""
    n = 0
    for child in out.parent.iterdir():
        if child.name == out.name or child.name.startswith(f".{out.name}."):
            n += sum(1 for f in child.rglob("*") if f.is_file()) if child.is_dir() else 1
    return n


def run_polled(z: Zygote, argv: list[str], out: Path, kill_at_files: int | None = None,
               kill_after_s: float | None = None, jitter_s: float = 0.0, **kw) -> dict:
    """Run once; SIGKILL when `kill_at_files` files exist (plus a seeded jitter) or after
    `kill_after_s`. Returns what happened, including the most files seen."""
    t0 = time.perf_counter()
    pid, log = z.start(argv, **kw)
    seen, killed_at, counts = 0, None, set()
    while True:
        now = files_of(out)
        seen = max(seen, now)
        counts.add(now)
        elapsed = time.perf_counter() - t0
        if killed_at is None and ((kill_at_files is not None and seen >= kill_at_files)
                                  or (kill_after_s is not None and elapsed >= kill_after_s)):
            time.sleep(jitter_s)
            os.kill(pid, signal.SIGKILL)
            killed_at = (time.perf_counter() - t0, max(seen, files_of(out)))
            break
        try:   # exited already? (a zombie until the zygote reaps it)
            if open(f"/proc/{pid}/stat").read().split(")")[-1].split()[0] == "Z":
                break
        except FileNotFoundError:
            break
        time.sleep(0.01)
    rc = z.wait(pid)
    return {"rc": rc, "seconds": time.perf_counter() - t0, "max_files": seen, "counts": sorted(counts),
            "killed_at": killed_at, "log": log}


def killed_chain(z: Zygote, stage: str, argv: list[str], rerun: list[str], out: Path,
                 finished_if_exists: bool = False, after_kill=None, **kw) -> Path:
    """Uninterrupted run -> out.ref; then a chain of runs killed at seeded points, each
    rerun with `rerun`, and a last rerun to the end, into `out`. Returns out.ref.

    `finished_if_exists`: the stage appears by one rename and refuses an existing --out, so
    a kill that lands after the rename leaves the finished output, which a user keeps.
    `after_kill(ref, out)` checks what a kill left: nothing half-written may look finished."""
    straight = run_polled(z, argv, out, **kw)
    assert straight["rc"] == 0, straight["log"].read_text()[-3000:]
    ref = out.with_name(out.name + ".ref")
    os.replace(out, ref)
    rng = random.Random(f"{SEED}-{stage}")
    log = KILL_LOG.setdefault(stage, [])
    cmd = argv
    kills = 0
    for i in range(4 * KILLS_PER_STAGE):   # a run that outruns its kill point is tried again, earlier
        if kills == KILLS_PER_STAGE:
            break
        if finished_if_exists and out.exists():
            if kills:
                break
            shutil.rmtree(out)   # it finished before any kill landed: that proves nothing yet
        have = files_of(out)
        reachable = [c for c in straight["counts"] if have < c < straight["max_files"]]   # seen while polling
        # a seeded number of files beyond those already on disk (mid-write); after a run that
        # outran its target, or when few files are left to write, a seeded early time instead
        target = rng.choice(reachable) if reachable and i < KILLS_PER_STAGE else None
        after = None if target else rng.uniform(0.05, 0.6) * straight["seconds"] / (1 + i // KILLS_PER_STAGE)
        r = run_polled(z, cmd, out, kill_at_files=target, kill_after_s=after, jitter_s=rng.uniform(0.0, 0.02), **kw)
        killed = r["rc"] == -signal.SIGKILL
        kills += killed
        log.append({"kill": i, "files_before": have, "target_files": target, "straight_files": straight["max_files"],
                    "after_s": round(r["killed_at"][0], 3) if r["killed_at"] else None,
                    "files_on_disk_at_kill": r["killed_at"][1] if r["killed_at"] else None,
                    "killed": killed, "straight_run_s": round(straight["seconds"], 3)})
        if after_kill is not None:
            after_kill(ref, out)
        cmd = rerun
    if not (finished_if_exists and out.exists()):
        z.run(rerun, **kw)
    assert any(k["killed"] for k in log), f"{stage}: every run finished before its kill: {log}"
    return ref


def differing_files(a: Path, b: Path) -> list[str]:
    """The files that one tree has and the other lacks, or that differ in sha256."""
    ha, hb = tree_hashes(a), tree_hashes(b)
    return sorted(set(ha) ^ set(hb)) + sorted(f for f in set(ha) & set(hb) if ha[f] != hb[f])


def assert_same_files(a: Path, b: Path) -> None:
    differ = differing_files(a, b)
    assert not differ, f"file sets or sha256 differ for {differ}"


def decoded_frames(mp4: Path) -> np.ndarray:
    import av
    with av.open(str(mp4)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def assert_same_dataset(a: Path, b: Path) -> None:
    import pyarrow.parquet as pq
    pa_, pb = sorted(p.relative_to(a) for p in a.rglob("*.parquet")), sorted(p.relative_to(b) for p in b.rglob("*.parquet"))
    assert pa_ == pb and pa_, f"parquet files differ: {pa_} vs {pb}"
    for f in pa_:
        assert pq.read_table(a / f).equals(pq.read_table(b / f)), f"{f}: tables differ"
    va, vb = sorted(p.relative_to(a) for p in a.rglob("*.mp4")), sorted(p.relative_to(b) for p in b.rglob("*.mp4"))
    assert va == vb and va, f"videos differ: {va} vs {vb}"
    for f in va:
        fa, fb = decoded_frames(a / f), decoded_frames(b / f)
        assert fa.shape == fb.shape and np.array_equal(fa, fb), f"{f}: decoded frames differ"
    for f in ("meta/info.json", "meta/tasks.parquet", "meta/stats.json"):
        if (a / f).exists():
            assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.fixture(scope="module")
def source(zygote):
    from support.factories import write_libero_hdf5
    src = zygote.work / "src"
    src.mkdir()
    write_libero_hdf5(src / "demo.hdf5", n_demos=4, T=14, size=32)
    return src


@pytest.fixture(scope="module")
def wam(zygote):
    from support.blob_episodes import untrained_wam_dir
    return untrained_wam_dir(zygote.work / "wam")


@pytest.fixture(scope="module")
def inputs(zygote, source, wam) -> Path:
    """Each stage's inputs, built once by uninterrupted runs in their own folder: no test
    reads what another test's killed-and-resumed run left."""
    root = zygote.work / "inputs"
    root.mkdir()
    zygote.run(ingest_argv(source, root / "ds"))
    zygote.run(precompute_argv(root / "ds", wam, root / "cache"))
    zygote.run(shards_argv(root / "ds", root / "cache", root / "shards"))
    return root


def own(zygote, name: str) -> Path:
    """A fresh folder for one test's output."""
    folder = zygote.work / name
    folder.mkdir()
    return folder


def ingest_argv(src: Path, out: Path) -> list[str]:
    return ["ingest", str(src), "--profile", str(LIBERO_PROFILE), "--out", str(out), "--segment-size", "1"]


def precompute_argv(ds: Path, wam: Path, out: Path) -> list[str]:
    return ["precompute", str(ds), "--wam", str(wam), "--out", str(out),
            "--batch-size", "4", "--shard-rows", "8",
            "--view", "primary=observation.images.image", "--view", "wrist=observation.images.wrist_image"]


def shards_argv(ds: Path, cache: Path, out: Path) -> list[str]:
    return ["shards", "build", str(ds), "--cache", str(cache), "--out", str(out),
            "--image-size", "32", "--horizon", "4", "--rows-per-shard", "8"]


def train_argv(inputs: Path, out: Path) -> list[str]:
    return ["train", "--recipe", str(TRAIN_RECIPE), "--out", str(out),
            f"data.dataset={inputs / 'ds'}", f"data.cache={inputs / 'cache'}", f"data.shards={inputs / 'shards'}",
            "data.image_size=32", "data.horizon=4", "data.views=[image,wrist_image]", "data.val_episodes=1",
            "model.d_model=16", "model.n_heads=2", "model.backbone_layers=1", "model.head_layers=1",
            "model.conv_channels=[4,8]", "model.prior_hidden=16", "model.future_queries=2",
            "train.batch_size=4", "train.warmup_steps=1", "train.log_every=1", "train.steps=8",
            "train.ckpt_every=2", "train.noise_draws=1"]


def complete_or_absent(ref: Path, out: Path) -> None:
    """The output appears by one rename: after a kill it is missing or whole."""
    if out.exists():
        assert_same_files(ref, out) if not (out / "meta").exists() else assert_same_dataset(ref, out)


def cache_whole_once_manifest(ref: Path, out: Path) -> None:
    """The manifest is written last: a cache that has one is the finished cache."""
    if (out / "manifest.json").exists():
        assert_same_files(ref, out)


def checkpoint_loadable(ref: Path, out: Path) -> None:
    """latest.json only ever names a checkpoint that was written whole."""
    from safetensors.numpy import load_file
    latest = out / "checkpoints" / "latest.json"
    if latest.exists():
        ck = out / "checkpoints" / json.loads(latest.read_text())["path"]
        ref_ck = ref / "checkpoints" / ck.name
        a, b = load_file(ck / "model.safetensors"), load_file(ref_ck / "model.safetensors")
        assert all(np.array_equal(a[k], b[k]) for k in b), f"{ck.name} differs from the uninterrupted run's"


def test_killed_ingest_reruns_to_the_same_dataset(zygote, source):
    out = own(zygote, "ingest") / "ds"
    argv = ingest_argv(source, out)
    ref = killed_chain(zygote, "ingest", argv, argv, out, after_kill=complete_or_absent)
    assert_same_dataset(ref, out)
    assert not (out.parent / ".ds.wp_staging").exists()


def test_killed_precompute_reruns_to_the_same_cache(zygote, inputs, wam):
    out = own(zygote, "precompute") / "cache"
    argv = precompute_argv(inputs / "ds", wam, out)
    ref = killed_chain(zygote, "precompute", argv, argv, out, after_kill=cache_whole_once_manifest)
    assert (out / "manifest.json").exists() and not differing_files(ref, out), differing_files(ref, out)


def test_killed_shards_build_reruns_to_the_same_shards(zygote, inputs):
    out = own(zygote, "shards") / "shards"
    argv = shards_argv(inputs / "ds", inputs / "cache", out)
    ref = killed_chain(zygote, "shards build", argv, argv, out, finished_if_exists=True,
                       after_kill=complete_or_absent)
    assert (out / "manifest.json").exists() and not differing_files(ref, out), differing_files(ref, out)


def test_killed_train_resumes_to_the_same_parameters(zygote, inputs):
    from safetensors.numpy import load_file
    out = own(zygote, "train") / "run"
    argv = train_argv(inputs, out)
    ref = killed_chain(zygote, "train", argv, argv + ["--resume"], out, deterministic=True,
                       after_kill=checkpoint_loadable)

    def final(run: Path) -> dict:
        latest = json.loads((run / "checkpoints" / "latest.json").read_text())
        assert latest["step"] == 8
        return load_file(run / "checkpoints" / latest["path"] / "model.safetensors")
    a, b = final(ref), final(out)
    assert sorted(a) == sorted(b) and a
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), f"parameter {k} differs"
    rows = lambda run: [json.loads(l)["loss"] for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows(ref) == rows(out)
