"""A corpus of bad inputs, generated here with the real writers (mcap_ros2, rosbags, h5py,
lerobot, our own precompute / shards build) and then corrupted. Every case must give a
specific one-line-per-cause message (no traceback), exit 2, and leave the existing output
folder byte-for-byte as it was (sha256 of every file before and after).
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

from reliability.common import (REPO, jpeg_bomb, mcap_with_backwards_log_time, mcap_with_corrupt_jpeg, mcap_with_jpeg,
                                tree_hashes)
from wp_data.cli import main

PANDA = REPO / "pipelines" / "teleop_ros2_panda.yaml"
LIBERO = REPO / "pipelines" / "libero_hdf5.yaml"
TRAIN_RECIPE = REPO / "train" / "tiny_cpu.yaml"


# ---------------------------------------------------------------- shared valid inputs

@pytest.fixture(scope="module")
def base(tmp_path_factory, tiny_dataset, tiny_wam, tiny_recording):
    """Valid inputs every case starts from: a profile, a Panda recording, a LIBERO file, a v3.0
    dataset written by our ingest (conftest's tiny_dataset), a prior cache and training shards of it."""
    root = tmp_path_factory.mktemp("bad_inputs")
    spec = yaml.safe_load(PANDA.read_text())
    spec["episodes"] = {"split": "per_file"}
    for c in spec["cameras"]:
        c["resize"] = [48, 64]
    (root / "panda.yaml").write_text(yaml.safe_dump(spec))
    ds, wam = tiny_dataset["ds"], tiny_wam
    views = ["--view", "primary=observation.images.image", "--view", "wrist=observation.images.wrist_image"]
    assert main(["precompute", str(ds), "--wam", str(wam), "--out", str(root / "cache"), "--batch-size", "8",
                 "--shard-rows", "8", *views]) == 0
    assert main(["shards", "build", str(ds), "--cache", str(root / "cache"), "--out", str(root / "shards"),
                 "--image-size", "32", "--horizon", "4", "--rows-per-shard", "8"]) == 0
    return {"root": root, "profile": root / "panda.yaml", "hdf5": tiny_dataset["hdf5"], "ds": ds,
            "wam": wam, "cache": root / "cache", "shards": root / "shards", "views": views,
            "recording": tiny_recording}


@dataclass
class Case:
    argv: list[str]
    out: Path               # the existing output that must stay untouched
    words: list[str]        # what the message must say (cause + where)
    absent: Path | None = None   # a new output that must not appear (no partial result)


def existing_output(tmp: Path, base: dict, name: str = "out") -> Path:
    """A previous good result where the failing command would write."""
    out = tmp / name
    shutil.copytree(base["ds"], out)
    return out


# ---------------------------------------------------------------- recordings (MCAP, ROS 1, ROS 2)

SUFFIX = {"mcap": ".mcap", "rosbag1": ".bag", "rosbag2_sqlite3": "", "rosbag2_mcap": ""}


def recording(tmp: Path, base: dict, fmt: str, defects: dict, words: list[str], topic: str | None = None) -> Case:
    from support.recording_factory import TOPICS, write_teleop_recording
    path = tmp / f"rec_{fmt}{SUFFIX[fmt]}"
    write_teleop_recording(path, fmt, seconds=1.0, defects=defects)
    words = [*words, path.name] + ([TOPICS[topic]] if topic else [])
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", words)


def log_clock_profile(tmp: Path, base: dict) -> Path:
    """The corpus profile with the joint states on the log clock."""
    spec = yaml.safe_load(base["profile"].read_text())
    spec["state"][0]["clock"] = "log"
    (tmp / "log_clock.yaml").write_text(yaml.safe_dump(spec))
    return tmp / "log_clock.yaml"


def mcap_log_backwards(tmp: Path, base: dict) -> Case:
    """A log-clocked stream whose log time steps back 30 ms (was re-sorted, the sample lost)."""
    from support.recording_factory import TOPICS
    path = tmp / "log_back.mcap"
    t = mcap_with_backwards_log_time(base["recording"], path, TOPICS["joints"])
    return Case(["ingest", str(path), "--profile", str(log_clock_profile(tmp, base)), "--out",
                 str(existing_output(tmp, base)), "--strict"], tmp / "out",
                ["TIMESTAMP_NON_MONOTONIC", "log timestamps go backwards by 30.000 ms", f"{t / 1e9:.6f}s",
                 TOPICS["joints"], path.name])


def mcap_corrupt_jpeg(tmp: Path, base: dict) -> Case:
    """JPEG frames libjpeg decodes with a warning only ("Corrupt JPEG data: N extraneous bytes")."""
    from support.recording_factory import TOPICS
    path = tmp / "bad_jpeg.mcap"
    mcap_with_corrupt_jpeg(base["recording"], path, TOPICS["front"])
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", ["Corrupt JPEG data", "extraneous bytes", "camera agentview",
                                             TOPICS["front"], path.name, "t=1700000000.5"])


def mcap_bad_jpeg_payload(tmp: Path, base: dict, edit_jpeg, words: list[str]) -> Case:
    """One frame of the front camera replaced inside an episode (an empty payload, a bomb header)."""
    from support.recording_factory import TOPICS
    path = tmp / "bad_payload.mcap"
    t = mcap_with_jpeg(base["recording"], path, TOPICS["front"], edit_jpeg)
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", [*words, "camera agentview", TOPICS["front"], path.name, f"t={t / 1e9:.6f}s"])


def raw_file(tmp: Path, base: dict, name: str, data: bytes, words: list[str]) -> Case:
    path = tmp / name
    path.write_bytes(data)
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", [*words, name])


def ros2_bad_metadata(tmp: Path, base: dict) -> Case:
    from support.recording_factory import write_teleop_recording
    path = tmp / "bag2"
    write_teleop_recording(path, "rosbag2_sqlite3", seconds=1.0)
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5, storage_identifier: [unclosed\n")
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", ["bag2", "metadata.yaml"])


def ros2_missing_storage(tmp: Path, base: dict) -> Case:
    from support.recording_factory import write_teleop_recording
    path = tmp / "bag2"
    write_teleop_recording(path, "rosbag2_mcap", seconds=1.0)
    for f in path.glob("*.mcap"):
        f.unlink()
    return Case(["ingest", str(path), "--profile", str(base["profile"]), "--out", str(existing_output(tmp, base)),
                 "--strict"], tmp / "out", ["bag2", "database files are missing"])


# ---------------------------------------------------------------- LIBERO HDF5

def hdf5(tmp: Path, base: dict, edit: Callable, words: list[str]) -> Case:
    import h5py
    path = tmp / "demo.hdf5"
    shutil.copy(base["hdf5"], path)
    with h5py.File(path, "r+") as f:
        edit(f["data/demo_1"])
    return Case(["ingest", str(path), "--profile", str(LIBERO), "--out", str(existing_output(tmp, base)), "--strict"],
                tmp / "out", [*words, "demo.hdf5"])


def _replace(g, key: str, value) -> None:
    del g[key]
    g.create_dataset(key, data=value)


def truncated(tmp: Path, base: dict, src: Path, name: str, fraction: float, words: list[str], profile=LIBERO) -> Case:
    path = tmp / name
    data = src.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return Case(["ingest", str(path), "--profile", str(profile), "--out", str(existing_output(tmp, base)), "--strict"],
                tmp / "out", [*words, name])


# ---------------------------------------------------------------- LeRobot v2.1 / v3.0 folders

def v21(tmp: Path, base: dict, edit: Callable[[Path], None], words: list[str]) -> Case:
    from support.factories import write_lerobot_v21
    src = tmp / "v21"
    write_lerobot_v21(src, n_episodes=2, T=10, size=32)
    edit(src)
    return Case(["ingest", str(src), "--out", str(existing_output(tmp, base)), "--strict"], tmp / "out", [*words, "v21"])


def v30(tmp: Path, base: dict, edit: Callable[[Path], None], words: list[str]) -> Case:
    src = tmp / "v30"
    shutil.copytree(base["ds"], src)
    edit(src)
    return Case(["ingest", str(src), "--out", str(existing_output(tmp, base)), "--strict"], tmp / "out", [*words, "v30"])


def _jsonl_edit(path: Path, fn: Callable[[list[dict]], list[dict]]) -> None:
    rows = [json.loads(l) for l in path.read_text().splitlines() if l.strip()]
    path.write_text("".join(json.dumps(r) + "\n" for r in fn(rows)))


def _parquet_edit(path: Path, fn) -> None:
    import pyarrow.parquet as pq
    pq.write_table(fn(pq.read_table(path)), path)


def _set_column(table, name: str, values):
    import pyarrow as pa
    i = table.schema.get_field_index(name)
    return table.set_column(i, name, pa.array(values, type=table.schema.field(name).type))


def _info_edit(root: Path, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info.update(changes)
    (root / "meta/info.json").write_text(json.dumps(info))


def _short_video(root: Path) -> None:
    from support.factories import _encode_mp4
    p = root / "videos/chunk-000/observation.images.image/episode_000001.mp4"
    _encode_mp4(p, np.zeros((4, 32, 32, 3), np.uint8), 20)


def _v30_episode_lengths(root: Path, fn) -> None:
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        _parquet_edit(p, lambda t: _set_column(t, "length", fn(t.column("length").to_pylist())))


def _v21_consistent_lie(root: Path) -> None:
    """Episode lengths and total_frames agree with each other, not with the data files."""
    _jsonl_edit(root / "meta/episodes.jsonl", lambda rows: [dict(e, length=e["length"] + 5) for e in rows])
    info = json.loads((root / "meta/info.json").read_text())
    _info_edit(root, total_frames=info["total_frames"] + 5 * info["total_episodes"])


def _v30_consistent_lie(root: Path) -> None:
    _v30_episode_lengths(root, lambda ls: [n + 7 for n in ls])
    info = json.loads((root / "meta/info.json").read_text())
    _info_edit(root, total_frames=info["total_frames"] + 7 * info["total_episodes"])


def _v30_video_from_another_recording(tmp: Path, base: dict):
    """Replace the camera video with another recording's that has the same frame counts."""
    from support.factories import write_libero_hdf5
    write_libero_hdf5(tmp / "another.hdf5", n_demos=2, T=12, size=32, seed=7)
    assert main(["ingest", str(tmp / "another.hdf5"), "--profile", str(LIBERO), "--out", str(tmp / "another")]) == 0
    rel = "videos/observation.images.image/chunk-000/file-000.mp4"
    return lambda root: shutil.copy(tmp / "another" / rel, root / rel)


def _v30_video_bytes_garbled(root: Path) -> None:
    """40 bytes mid-way through the camera video: PyAV's decoder error must not pass."""
    p = root / "videos/observation.images.image/chunk-000/file-000.mp4"
    data = bytearray(p.read_bytes())
    at = len(data) // 2
    data[at:at + 40] = bytes(b ^ 0x5A for b in data[at:at + 40])
    p.write_bytes(bytes(data))


def _v30_data(root: Path, fn) -> None:
    for p in sorted((root / "data").rglob("*.parquet")):
        _parquet_edit(p, fn)


# ---------------------------------------------------------------- caches and shards

def copy_of(tmp: Path, base: dict, key: str) -> Path:
    dst = tmp / key
    shutil.copytree(base[key], dst)
    return dst


def shards_with_cache(tmp: Path, base: dict, cache: Path, words: list[str], dataset: Path | None = None) -> Case:
    """shards build refuses an existing --out, so: the cache read must stay as it was, and
    no shard folder (not even a partial one) may appear."""
    out = tmp / "shards_out"
    return Case(["shards", "build", str(dataset or base["ds"]), "--cache", str(cache), "--out", str(out),
                 "--image-size", "32", "--horizon", "4"], cache, words, absent=out)


def _flip_byte(path: Path, at: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0xFF
    path.write_bytes(bytes(data))


def bad_cache_shard(tmp: Path, base: dict) -> Case:
    cache = copy_of(tmp, base, "cache")
    shard = sorted((cache / "shards").glob("*.npy"))[0]
    _flip_byte(shard, 0.9)
    return shards_with_cache(tmp, base, cache, ["sha256", shard.name])


def cache_wrong_shape(tmp: Path, base: dict) -> Case:
    """A shard rewritten with latents of another shape; its sha256 updated, so only the shape tells."""
    from wp_data.core.outputs import sha256_file
    cache = copy_of(tmp, base, "cache")
    shard = cache / "shards" / "shard-00000.npy"
    rows = np.load(shard, allow_pickle=False)
    dt = np.dtype([(n, rows.dtype[n].base, rows.dtype[n].shape[:1] + (4,) + rows.dtype[n].shape[2:])
                   if n == "latents" else (n, rows.dtype[n]) for n in rows.dtype.names])
    np.save(shard, np.zeros(len(rows), dt), allow_pickle=False)
    m = json.loads((cache / "manifest.json").read_text())
    m["shards"][0]["sha256"] = sha256_file(shard)
    (cache / "manifest.json").write_text(json.dumps(m))
    return shards_with_cache(tmp, base, cache, ["shard-00000.npy", "manifest"])


def cache_other_dataset(tmp: Path, base: dict) -> Case:
    other = v30_copy_with(tmp, base, lambda r: _v30_data(r, lambda t: _set_column(
        t, "action", [[float(x) + 0.5 for x in a] for a in t.column("action").to_pylist()])))
    return shards_with_cache(tmp, base, base["cache"], ["different dataset"], dataset=other)


def v30_copy_with(tmp: Path, base: dict, edit) -> Path:
    d = tmp / "other_ds"
    shutil.copytree(base["ds"], d)
    edit(d)
    return d


def cache_other_orientation(tmp: Path, base: dict) -> Case:
    """Resuming / rebuilding a finished cache with the frames read the other way up."""
    cache = copy_of(tmp, base, "cache")
    return Case(["precompute", str(base["ds"]), "--wam", str(base["wam"]), "--out", str(cache), "--batch-size", "8",
                 "--shard-rows", "8", "--image-orientation", "rotated_180", *base["views"]], cache, ["cache", "another"])


def cache_truncated_manifest(tmp: Path, base: dict) -> Case:
    cache = copy_of(tmp, base, "cache")
    text = (cache / "manifest.json").read_text()
    (cache / "manifest.json").write_text(text[: len(text) // 2])
    return shards_with_cache(tmp, base, cache, ["manifest.json"])


def train_case(tmp: Path, base: dict, shards: Path, words: list[str], *extra: str) -> Case:
    run = tmp / "run"
    run.mkdir()
    (run / "keep.txt").write_text("an earlier run's file")
    from wp_data.core.outputs import mark_output
    mark_output(run, "train")   # an earlier run: the output rule lets train proceed to its input checks
    return Case(["train", "--recipe", str(TRAIN_RECIPE), "--out", str(run), f"data.dataset={base['ds']}",
                 f"data.cache={base['cache']}", f"data.shards={shards}", "data.image_size=32", "data.horizon=4",
                 "data.views=[image,wrist_image]", "data.val_episodes=0", "train.steps=1", "train.batch_size=2",
                 "model.d_model=16", "model.n_heads=2", "model.backbone_layers=1", "model.head_layers=1",
                 "model.conv_channels=[4,8]", "model.prior_hidden=16", *extra], run, words)


def bad_shard_checksum(tmp: Path, base: dict) -> Case:
    shards = copy_of(tmp, base, "shards")
    f = sorted(shards.rglob("*.npy"))[1]
    _flip_byte(f, 0.95)
    return train_case(tmp, base, shards, ["sha256", f.name])


def shard_truncated(tmp: Path, base: dict) -> Case:
    shards = copy_of(tmp, base, "shards")
    f = sorted(p for p in shards.rglob("*.npy") if "images" in p.name or p.stat().st_size > 1000)[0]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    return train_case(tmp, base, shards, [f.name])


def shard_manifest_lies(tmp: Path, base: dict) -> Case:
    shards = copy_of(tmp, base, "shards")
    m = json.loads((shards / "manifest.json").read_text())
    m["rows"] = m["rows"] * 10
    (shards / "manifest.json").write_text(json.dumps(m))
    return train_case(tmp, base, shards, ["rows"])


# ---------------------------------------------------------------- World Pilot .npz caches (cache import)

def npz_case(tmp: Path, base: dict, edit: Callable[[Path], None], words: list[str], *extra: str) -> Case:
    """`cache import` of an exported split after `edit`: the split stays as it was, and no
    cache (not even a partial one) appears."""
    from wp_data.cache.worldpilot_npz import export_npz
    export_npz(base["cache"], tmp / "npz", "split")
    edit(tmp / "npz" / "split")
    out = tmp / "imported"
    return Case(["cache", "import", str(tmp / "npz"), "--out", str(out), "--split", "split", *extra],
                tmp / "npz", words, absent=out)


def _npz_edit(folder: Path, episode: int, key: str, value: float) -> None:
    f = folder / f"episode_{episode:06d}.npz"
    with np.load(f) as z:
        arrays = {k: z[k].copy() for k in z.files}
    arrays[key][len(arrays[key]) // 2] = value
    with open(f, "wb") as fh:
        np.savez_compressed(fh, **arrays)


# ---------------------------------------------------------------- outputs in the wrong place (issue 25)

def out_inside_input_folder(tmp: Path, base: dict) -> Case:
    """`ingest rec --out rec/sub`: the next `ingest rec` would ingest the dataset's files."""
    rec = tmp / "rec"
    rec.mkdir()
    shutil.copy(base["hdf5"], rec / "libero.hdf5")
    return Case(["ingest", str(rec), "--profile", str(LIBERO), "--out", str(rec / "sub")], rec,
                ["lies inside the input", "rec"], absent=rec / "sub")


def export_over_users_file(tmp: Path, base: dict) -> Case:
    split = tmp / "npz" / "split"
    split.mkdir(parents=True)
    (split / "episode_000000.npz").write_bytes(b"the user's own file")
    return Case(["cache", "export", str(base["cache"]), "--out", str(tmp / "npz"), "--split", "split"], tmp / "npz",
                ["episode_000000.npz", "not written by `wp-data cache export`"])


def export_into_dataset(tmp: Path, base: dict) -> Case:
    ds = existing_output(tmp, base, "ds_copy")
    return Case(["cache", "export", str(base["cache"]), "--out", str(ds), "--split", "split"], ds,
                ["ds_copy", "is the output of `wp-data ingest`", "folder of its own"])


def npz_of_another_wam(folder: Path) -> None:
    """A second .npz left in the split (here: a copy under a new name, as another WAM's export would be)."""
    shutil.copy(folder / "episode_000000.npz", folder / "episode_000002.npz")


def onto_shards(tmp: Path, base: dict, command: list[str], words: list[str]) -> Case:
    shards = copy_of(tmp, base, "shards")
    return Case([*command, "--out", str(shards)], shards, ["is the output of `wp-data shards build`", *words])


# ---------------------------------------------------------------- profiles, pipelines, recipes

def yaml_file(tmp: Path, name: str, text: str | bytes) -> Path:
    p = tmp / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


def profile_case(tmp: Path, base: dict, text, words: list[str]) -> Case:
    p = yaml_file(tmp, "profile.yaml", text)
    return Case(["ingest", str(base["hdf5"]), "--profile", str(p), "--out", str(existing_output(tmp, base))],
                tmp / "out", [*words, "profile.yaml"])


def pipeline_case(tmp: Path, base: dict, text, words: list[str], named: bool = True) -> Case:
    p = yaml_file(tmp, "pipe.yaml", text)
    out = existing_output(tmp, base)
    return Case(["run", str(p)], out, [*words, "pipe.yaml"] if named else words)


def recipe_case(tmp: Path, base: dict, text, words: list[str], *overrides: str) -> Case:
    p = yaml_file(tmp, "recipe.yaml", text)
    run = tmp / "run"
    run.mkdir()
    (run / "keep.txt").write_text("x")
    return Case(["train", "--recipe", str(p), "--out", str(run), *overrides], run, words)


def wam_train_case(tmp: Path, base: dict, edit: Callable[[Path], None], words: list[str]) -> Case:
    """`wam train` on a copy of the dataset after `edit`: refused, the copy untouched, no WAM written."""
    src = v30_copy_with(tmp, base, edit)
    out = tmp / "wam_out"
    return Case(["wam", "train", str(src), "--out", str(out), "--steps", "1", "--batch-size", "2", "--width", "8"],
                src, words, absent=out)


def _v30_cell(root: Path, column: str, row: int, value: float | None = None, all_rows: bool = False) -> None:
    """One row's (or every row's) `column` of the first data file set to `value` (NaN by default)."""
    value = float("nan") if value is None else value
    p = sorted((root / "data").rglob("*.parquet"))[0]
    _parquet_edit(p, lambda t: _set_column(t, column, [[value] * len(v) if all_rows or i == row else v
                                                       for i, v in enumerate(t.column(column).to_pylist())]))


def argument_case(tmp: Path, base: dict, argv: list[str], words: list[str]) -> Case:
    """A command with one argument out of range: refused where it is parsed, its input untouched."""
    out = tmp / "new_out"
    return Case([a.format(ds=base["ds"], cache=base["cache"], wam=base["wam"], hdf5=base["hdf5"], out=out)
                 for a in argv], base["ds"], words, absent=out)


SHARDS = ["shards", "build", "{ds}", "--cache", "{cache}", "--out", "{out}"]
PRECOMPUTE = ["precompute", "{ds}", "--wam", "{wam}", "--out", "{out}"]
WAM_TRAIN = ["wam", "train", "{ds}", "--out", "{out}", "--steps", "1"]

GOOD_PROFILE = LIBERO.read_text()

CASES: dict[str, Callable[[Path, dict], Case]] = {
    # MCAP
    "mcap_truncated": lambda t, b: recording(t, b, "mcap", {"truncate": 0.6}, ["not a complete mcap"]),
    "mcap_bad_crc": lambda t, b: recording(t, b, "mcap", {"bad_crc": True}, ["crc", "corrupt mcap data before the first message"]),
    "mcap_missing_topic": lambda t, b: recording(t, b, "mcap", {"missing_topic": "joints"}, ["required topic"], "joints"),
    "mcap_nan": lambda t, b: recording(t, b, "mcap", {"nan": "joints"}, ["NaN"], "joints"),
    "mcap_wrong_schema": lambda t, b: recording(t, b, "mcap", {"type_change": "twist"}, ["message type changes"], "twist"),
    "mcap_image_size_changes": lambda t, b: recording(t, b, "mcap", {"size_change": "wrist"}, ["image size changes"], "wrist"),
    "mcap_log_time_backwards": mcap_log_backwards,
    "mcap_corrupt_jpeg": mcap_corrupt_jpeg,
    "mcap_empty_jpeg_payload": lambda t, b: mcap_bad_jpeg_payload(t, b, lambda j: b"", ["empty jpeg payload (0 bytes)"]),
    "mcap_jpeg_decompression_bomb": lambda t, b: mcap_bad_jpeg_payload(t, b, jpeg_bomb, ["30000x30000", "over the limit", "not decoded"]),
    "mcap_empty": lambda t, b: recording(t, b, "mcap", {"empty": True}, ["empty"]),
    "mcap_not_mcap": lambda t, b: raw_file(t, b, "garbage.mcap", b"\x89MCAP0\r\n" + bytes(range(256)) * 8, ["not a complete mcap"]),
    "mcap_zero_bytes": lambda t, b: raw_file(t, b, "zero.mcap", b"", ["not a recognised source"]),
    # ROS 1
    "rosbag1_truncated": lambda t, b: recording(t, b, "rosbag1", {"truncate": 0.5}, ["cannot open bag"]),
    "rosbag1_reversed_time": lambda t, b: recording(t, b, "rosbag1", {"non_monotonic": "joints"}, ["backwards"], "joints"),
    "rosbag1_not_a_bag": lambda t, b: raw_file(t, b, "noise.bag", b"#ROSBAG V2.0\n" + b"\x07" * 3000, ["cannot open bag"]),
    # ROS 2
    "rosbag2_negative_time": lambda t, b: recording(t, b, "rosbag2_mcap", {"negative_stamp": "gripper"}, ["negative"], "gripper"),
    "rosbag2_empty": lambda t, b: recording(t, b, "rosbag2_sqlite3", {"empty": True}, ["empty"]),
    "rosbag2_bad_metadata": ros2_bad_metadata,
    "rosbag2_missing_storage": ros2_missing_storage,
    # LIBERO HDF5
    "hdf5_truncated": lambda t, b: truncated(t, b, b["hdf5"], "cut.hdf5", 0.5, ["cannot open as hdf5"]),
    "hdf5_missing_key": lambda t, b: hdf5(t, b, lambda g: g.__delitem__("obs/agentview_rgb"), ["missing key", "obs/agentview_rgb", "demo_1"]),
    "hdf5_nan_action": lambda t, b: hdf5(t, b, lambda g: _replace(g, "actions", np.where(np.arange(g["actions"].shape[0])[:, None] == 3, np.nan, g["actions"][:])), ["non-finite", "actions", "demo_1"]),
    "hdf5_inf_state": lambda t, b: hdf5(t, b, lambda g: _replace(g, "obs/ee_states", np.full(g["obs/ee_states"].shape, np.inf)), ["non-finite", "ee_states", "demo_1"]),
    "hdf5_absurd_image_shape": lambda t, b: hdf5(t, b, lambda g: _replace(g, "obs/agentview_rgb", np.zeros((g["actions"].shape[0], 32, 32, 7), np.uint8)), ["uint8 images", "agentview_rgb", "demo_1"]),
    "hdf5_length_mismatch": lambda t, b: hdf5(t, b, lambda g: _replace(g, "actions", g["actions"][:-3]), ["number of steps", "demo_1"]),
    "hdf5_no_data_group": lambda t, b: truncated(t, b, _empty_hdf5(t), "empty.hdf5", 1.0, ["no 'data' group"]),
    # LeRobot v2.1
    "v21_episode_length_lies": lambda t, b: v21(t, b, _v21_consistent_lie, ["metadata says", "data file holds", "episode_000000.parquet"]),
    "v21_duplicate_episode_index": lambda t, b: v21(t, b, lambda r: _jsonl_edit(r / "meta/episodes.jsonl", lambda rows: [dict(e, episode_index=0) for e in rows]), ["duplicate episode_index"]),
    "v21_video_shorter_than_data": lambda t, b: v21(t, b, _short_video, ["episode_000001", "frames"]),
    "v21_info_not_json": lambda t, b: v21(t, b, lambda r: (r / "meta/info.json").write_text("{\"codebase_version\": \"v2.1\","), ["info.json"]),
    "v21_parquet_truncated": lambda t, b: v21(t, b, lambda r: _cut(r / "data/chunk-000/episode_000001.parquet"), ["episode_000001.parquet"]),
    "v21_reversed_timestamps": lambda t, b: v21(t, b, lambda r: _parquet_edit(r / "data/chunk-000/episode_000000.parquet", lambda tb: _set_column(tb, "timestamp", tb.column("timestamp").to_numpy()[::-1].copy())), ["timestamp"]),
    "v21_action_missing": lambda t, b: v21(t, b, lambda r: _parquet_edit(r / "data/chunk-000/episode_000000.parquet", lambda tb: tb.drop(["action"])), ["action"]),
    # LeRobot v3.0
    "v30_unknown_version": lambda t, b: v30(t, b, lambda r: _info_edit(r, codebase_version="v9.9"), ["v9.9"]),
    "v30_total_frames_lie": lambda t, b: v30(t, b, lambda r: _info_edit(r, total_frames=10_000), ["total_frames"]),
    "v30_episode_length_lies": lambda t, b: v30(t, b, _v30_consistent_lie, ["metadata says", "data file holds"]),
    "v30_data_parquet_truncated": lambda t, b: v30(t, b, lambda r: _cut(sorted((r / "data").rglob("*.parquet"))[0]), ["parquet"]),
    "v30_negative_timestamps": lambda t, b: v30(t, b, lambda r: _v30_data(r, lambda tb: _set_column(tb, "timestamp", -tb.column("timestamp").to_numpy())), ["timestamp"]),
    "v30_fps_lies": lambda t, b: v30(t, b, lambda r: _info_edit(r, fps=10), ["frame_index / fps", "info.json fps 10", "timestamps step at 20.00 hz"]),
    "v30_video_from_another_recording": lambda t, b: v30(t, b, _v30_video_from_another_recording(t, b), ["observation.images.image", "fingerprint", "does not hold this episode's frames"]),
    "v30_video_bytes_garbled": lambda t, b: v30(t, b, _v30_video_bytes_garbled, ["cannot decode video", "invalid data", "observation.images.image"]),
    "v30_nan_action": lambda t, b: v30(t, b, lambda r: _v30_data(r, lambda tb: _set_column(tb, "action", [[float("nan")] * 7] + tb.column("action").to_pylist()[1:])), ["action"]),
    # prior caches
    "cache_checksum_mismatch": bad_cache_shard,
    "cache_wrong_shape": cache_wrong_shape,
    "cache_for_another_dataset": cache_other_dataset,
    "cache_for_another_orientation": cache_other_orientation,
    "cache_manifest_truncated": cache_truncated_manifest,
    # World Pilot .npz caches
    "npz_nan_latents": lambda t, b: npz_case(t, b, lambda d: _npz_edit(d, 1, "future_image_latents", np.nan), ["episode_000001.npz", "future_image_latents", "non-finite", "frames [6]"]),
    "npz_inf_action_chunk": lambda t, b: npz_case(t, b, lambda d: _npz_edit(d, 0, "action_chunk", np.inf), ["episode_000000.npz", "action_chunk", "non-finite"]),
    "npz_missing_episode": lambda t, b: npz_case(t, b, lambda d: (d / "episode_000001.npz").unlink(), ["missing episode_000001.npz", "1 of the 2 episodes"], "--dataset", str(b["ds"])),
    # training shards
    "shards_checksum_mismatch": bad_shard_checksum,
    "shards_file_truncated": shard_truncated,
    "shards_manifest_lies_about_rows": shard_manifest_lies,
    # World Pilot WAM training data
    "wam_train_all_nan_actions": lambda t, b: wam_train_case(t, b, lambda r: _v30_cell(r, "action", 0, all_rows=True), ["action", "non-finite", "episode 0", "frame 0"]),
    "wam_train_nan_state": lambda t, b: wam_train_case(t, b, lambda r: _v30_cell(r, "observation.state", 3), ["observation.state", "non-finite", "episode 0", "frame 3"]),
    "wam_train_inf_action": lambda t, b: wam_train_case(t, b, lambda r: _v30_cell(r, "action", 5, float("inf")), ["action", "non-finite", "episode 0", "frame 5"]),
    # arguments out of range
    "arg_rows_per_shard_0": lambda t, b: argument_case(t, b, [*SHARDS, "--rows-per-shard", "0"], ["--rows-per-shard", "0 is out of range", ">= 1"]),
    "arg_horizon_0": lambda t, b: argument_case(t, b, [*SHARDS, "--horizon", "0"], ["--horizon", "0 is out of range", ">= 1"]),
    "arg_horizon_negative": lambda t, b: argument_case(t, b, [*SHARDS, "--horizon", "-2"], ["--horizon", "-2 is out of range", ">= 1"]),
    "arg_image_size_4096": lambda t, b: argument_case(t, b, [*SHARDS, "--image-size", "4096"], ["--image-size", "4096 is out of range", "8..1024"]),
    "arg_precompute_shard_rows_0": lambda t, b: argument_case(t, b, [*PRECOMPUTE, "--shard-rows", "0"], ["--shard-rows", ">= 1"]),
    "arg_wam_batch_size_0": lambda t, b: argument_case(t, b, [*WAM_TRAIN, "--batch-size", "0"], ["--batch-size", ">= 1"]),
    "arg_wam_horizon_0": lambda t, b: argument_case(t, b, [*WAM_TRAIN, "--horizon", "0"], ["--horizon", ">= 1"]),
    "arg_ingest_segment_size_negative": lambda t, b: argument_case(t, b, ["ingest", "{hdf5}", "--profile", str(LIBERO), "--out", "{out}", "--segment-size", "-1"], ["--segment-size", "-1 is out of range", ">= 1"]),
    "npz_of_another_wam": lambda t, b: npz_case(t, b, npz_of_another_wam, ["episode_000002.npz", "not written by the export", "another wam"]),
    # outputs in the wrong place
    "out_inside_input_folder": out_inside_input_folder,
    "cache_export_over_a_users_file": export_over_users_file,
    "cache_export_into_a_dataset": export_into_dataset,
    "precompute_onto_shards": lambda t, b: onto_shards(t, b, ["precompute", str(b["ds"]), "--wam", str(b["wam"]), "--batch-size", "8", *b["views"]], ["not an output of `wp-data precompute`"]),
    "ingest_onto_shards": lambda t, b: onto_shards(t, b, ["ingest", str(b["hdf5"]), "--profile", str(LIBERO)], ["not an output of `wp-data ingest`"]),
    # profiles
    "profile_not_yaml": lambda t, b: profile_case(t, b, "format: hdf5\nfps: [20\n", ["cannot read"]),
    "profile_unknown_field": lambda t, b: profile_case(t, b, GOOD_PROFILE + "\nframerate: 20\n", ["framerate"]),
    "profile_wrong_type": lambda t, b: profile_case(t, b, GOOD_PROFILE.replace("fps: 20", "fps: fast"), ["fps"]),
    "profile_python_tag": lambda t, b: profile_case(t, b, "!!python/object/apply:os.system ['echo pwned']\n", ["cannot read"]),
    "profile_not_utf8": lambda t, b: profile_case(t, b, b"format: hdf5\nfps: \xff\xfe\x00\x81\n", ["cannot read"]),
    "profile_a_list": lambda t, b: profile_case(t, b, "- format: hdf5\n", ["mapping"]),
    "profile_negative_fps": lambda t, b: profile_case(t, b, GOOD_PROFILE.replace("fps: 20", "fps: -20"), ["fps", "greater than 0"]),
    "profile_negative_tolerance": lambda t, b: profile_case(t, b, GOOD_PROFILE + "\nalign: {tolerance_ms: -50}\n", ["tolerance_ms", "greater than or equal to 0"]),
    "profile_huge_resize": lambda t, b: profile_case(t, b, GOOD_PROFILE + "\ncameras: [{name: front, topic: /c, resize: [100000, 100000]}]\n", ["resize", "1..4096", "front"]),
    "profile_zero_resize": lambda t, b: profile_case(t, b, GOOD_PROFILE + "\ncameras: [{name: front, topic: /c, resize: [0, 64]}]\n", ["resize", "1..4096"]),
    "profile_gripper_open_is_closed": lambda t, b: profile_case(t, b, GOOD_PROFILE + "\ngripper: {topic: /g, open: 0.04, closed: 0.04}\n", ["gripper", "open", "closed", "must differ"]),
    # pipeline files
    "pipeline_not_yaml": lambda t, b: pipeline_case(t, b, "name: x\nstages: [\n", ["cannot read"]),
    "pipeline_no_stages": lambda t, b: pipeline_case(t, b, "name: x\n", ["stages"]),
    "pipeline_unknown_variable": lambda t, b: pipeline_case(t, b, f"name: x\nout: {t / 'pipe_out'}\nstages:\n  - name: a\n    call: wp_data.ingest.run:ingest\n    args: {{sources: ['{{nope}}'], out: '{t / 'out'}'}}\n", ["unknown variable", "nope"], named=False),
    "pipeline_not_utf8": lambda t, b: pipeline_case(t, b, b"name: \xff\xfe\n", ["cannot read"]),
    # train recipes
    "recipe_unknown_key": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text() + "\nextra: 1\n", ["extra"]),
    "recipe_bad_override": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text(), ["train.steps"], "train.steps=many"),
    "recipe_batch_size_0": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text(), ["train.batch_size", "greater than 0"], "train.batch_size=0"),
    "recipe_steps_0": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text(), ["train.steps", "greater than 0"], "train.steps=0"),
    "recipe_horizon_0": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text(), ["data.horizon", "greater than 0"], "data.horizon=0"),
    "recipe_image_size_4096": lambda t, b: recipe_case(t, b, TRAIN_RECIPE.read_text(), ["data.image_size", "less than or equal to 1024"], "data.image_size=4096"),
    "recipe_a_list": lambda t, b: recipe_case(t, b, "- 1\n- 2\n", ["recipe.yaml"], "train.steps=3"),
}


def _empty_hdf5(tmp: Path) -> Path:
    import h5py
    p = tmp / "src_empty.hdf5"
    with h5py.File(p, "w") as f:
        f.create_group("not_data")
    return p


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_refused_clearly_and_leaves_outputs_alone(name, base, tmp_path, capsys):
    case = CASES[name](tmp_path, base)
    before = tree_hashes(case.out)
    assert before, "the case must start from an existing output"
    capsys.readouterr()
    rc = main(case.argv)
    err = capsys.readouterr().err
    print(f"[{name}] rc={rc} err={err.strip()[:600]}")
    assert "Traceback" not in err
    assert rc == 2, f"exit {rc}, expected 2 (bad input): {err}"
    lower = err.lower()
    missing = [w for w in case.words if w.lower() not in lower]
    assert not missing, f"message lacks {missing}: {err}"
    assert tree_hashes(case.out) == before, "the existing output was modified"
    if case.absent is not None:
        assert not case.absent.exists(), f"a partial output {case.absent} was left"


@pytest.mark.slow
def test_a_real_process_exits_2_with_the_message_last_and_no_traceback(tmp_path):
    """The same contract seen from outside: `wp-data` as a process, stderr as the user sees it."""
    import os
    import subprocess
    import sys
    bad = tmp_path / "zero.mcap"
    bad.write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "wp_data.cli", "ingest", str(bad), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=300, cwd=REPO, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("wp-data ingest: error: ") and "zero.mcap" in last and "not a recognised source" in last
    assert not (tmp_path / "out").exists()
