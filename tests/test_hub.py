"""Hub push (what would be sent, checked offline) and pull (from a populated local HF cache)."""
from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from support.blob_episodes import shared_blob_dataset, untrained_wam_dir  # noqa: E402

from wp_data.cache.prior_cache import PriorCache, dataset_fingerprint  # noqa: E402
from wp_data.cli import main  # noqa: E402
from wp_data.core.errors import UserError  # noqa: E402
from wp_data.hub.transfer import plan_push, pull  # noqa: E402

COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    dataset = shared_blob_dataset(tmp_path_factory)
    out = root / "cache"
    assert main(["precompute", str(dataset), "--wam", str(untrained_wam_dir(root / "wam")), "--out", str(out),
                 "--shard-rows", "100"]) == 0
    return dataset, out


def hf_cache_with(tmp_path: Path, repo_id: str, folder: Path) -> Path:
    """A Hugging Face cache holding `folder` as dataset repo `repo_id` at COMMIT (its on-disk layout:
    blobs, a snapshot of links to them, refs/main)."""
    hf = tmp_path / "hf_cache"
    repo = hf / f"datasets--{repo_id.replace('/', '--')}"
    snap = repo / "snapshots" / COMMIT
    for f in folder.rglob("*"):
        if f.is_file():
            blob = repo / "blobs" / hashlib.sha256(f.read_bytes()).hexdigest()   # LFS blobs are named so
            blob.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(f, blob)
            link = snap / f.relative_to(folder)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(blob)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(COMMIT)
    return hf


def test_push_dry_run_shows_files_and_provenance_card(cache, capsys):
    dataset, out = cache
    (out / ".precompute_plan.json.tmp").write_text("{}")   # work files never travel
    assert main(["hub", "push", str(out), "--repo-id", "lab/blob-priors", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "push cache" in text and "not sent: --dry-run" in text
    plan = plan_push(out, "lab/blob-priors")
    assert plan.files == ["index.npy", "manifest.json", "shards/shard-00000.npy", "shards/shard-00001.npy",
                          "shards/shard-00002.npy"]
    m = PriorCache.open(out).manifest
    assert m["wam"]["weights_sha256"] in plan.card and dataset_fingerprint(dataset) in plan.card
    assert "image_orientation" in plan.card

    ds_plan = plan_push(dataset, "lab/blob")
    assert ds_plan.kind == "dataset" and "meta/info.json" in ds_plan.files
    assert any(f.startswith("videos/observation.images.wrist/") for f in ds_plan.files)
    assert "240 frames at 20 fps" in ds_plan.card and dataset_fingerprint(dataset) in ds_plan.card
    with pytest.raises(UserError, match="expected OWNER/NAME"):
        plan_push(out, "noslash")


def test_pull_from_local_hf_cache_offline(cache, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    dataset, out = cache
    hf = hf_cache_with(tmp_path, "lab/blob-priors", out)
    got = pull("lab/blob-priors", tmp_path / "pulled", cache_dir=hf)
    c = PriorCache.open(got)
    c.check_dataset(dataset)
    assert not any(p.is_symlink() for p in got.rglob("*"))
    assert (got / "shards" / "shard-00001.npy").read_bytes() == (out / "shards" / "shard-00001.npy").read_bytes()

    with pytest.raises(UserError, match="not in the local Hugging Face cache"):
        pull("lab/missing", tmp_path / "nothing", cache_dir=hf)

    # a cache corrupted on the way is refused, and nothing lands at --out
    bad = tmp_path / "bad_src"
    shutil.copytree(out, bad)
    shard = bad / "shards" / "shard-00000.npy"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\x01")
    hf2 = hf_cache_with(tmp_path / "two", "lab/bad", bad)
    with pytest.raises(UserError, match="fails verify: shards/shard-00000.npy"):
        pull("lab/bad", tmp_path / "bad_out", cache_dir=hf2)
    assert not (tmp_path / "bad_out").exists()


def test_push_refuses_a_symlink_out_of_the_dataset_and_the_card_names_sources_relatively(cache, tmp_path):
    dataset, _ = cache
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    (ds / "ingest_report.json").write_text(
        '{"sources": ["/home/alice/rigs/secret_lab/run_0042.mcap"], "profile": "/home/alice/p.yaml"}')
    card = plan_push(ds, "lab/blob").card
    assert "run_0042.mcap" in card and "/home/alice" not in card and str(tmp_path) not in card
    (ds / "meta" / "notes.txt").symlink_to("/etc/hostname")
    with pytest.raises(UserError, match=r"meta/notes.txt: a symlink to /etc/hostname, outside"):
        plan_push(ds, "lab/blob")
    assert main(["hub", "push", str(ds), "--repo-id", "lab/blob", "--dry-run"]) == 2
    (ds / "meta" / "notes.txt").unlink()
    (ds / "meta" / "notes.txt").symlink_to(ds / "meta" / "info.json")       # inside the root: fine
    assert "meta/notes.txt" in plan_push(ds, "lab/blob").files
