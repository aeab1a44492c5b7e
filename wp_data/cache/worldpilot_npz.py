"""The World Pilot "cosmos_cache_dir" layout, and `wp-data cache verify|export|import|info`.

World Pilot's trainer reads `<dir>/<split>/episode_{episode_index:06d}.npz` (np.savez_compressed,
one row per frame): `future_image_latents` float16 [T, V, C, h, w], `action_chunk` float16
[T, H, A], `value` float32 [T]. Export writes exactly that from a prior cache; import reads
it into our shards (optionally bound to its dataset, checking episode lengths). Values
round-trip exactly: float16 stays float16. Nothing is loaded with pickle.
"""
from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wp_data.cache.prior_cache import (DEFAULT_SHARD_ROWS, CacheError, CacheWriter, DatasetIdentity,
                                       PriorCache, WamIdentity, check_lengths, dataset_identity,
                                       episode_lengths, sha256_file)
from wp_data.core.errors import UserError
from wp_data.core.outputs import (MARKER, check_output, claim_output, mark_output, output_lock, own_output,
                             read_marker, remove_output, what_is, write_stream)

KEYS = {"future_image_latents": np.float16, "action_chunk": np.float16, "value": np.float32}
EPISODE_FILE = re.compile(r"episode_(\d{6})\.npz")
SPLIT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
SPLIT_MAX = 200     # a folder name (NAME_MAX 255), room left for temp names


def check_split_name(split: str) -> str:
    """A split names one folder under --out: no separators, no '..', nothing absolute, not too long."""
    if not isinstance(split, str) or not SPLIT_NAME.fullmatch(split) or ".." in split:
        raise UserError(f"--split {split!r}: expected one folder name (letters, digits, '.', '_', '-')")
    if len(split) > SPLIT_MAX:
        raise UserError(f"--split {split[:20]}...: {len(split)} characters; a split name has at most {SPLIT_MAX}")
    return split


EXPORT = "cache export"


def export_npz(cache_path: str | Path, out: str | Path, split: str) -> list[Path]:
    """Write one World Pilot .npz per cached episode under `<out>/<split>/`.

    The split folder's marker lists the files written, with their sha256 and the cache's WAM:
    a rerun replaces only those, never a file it did not write, and `cache import` refuses an
    .npz that is not one of them (another WAM's priors left in the split)."""
    folder = Path(out) / check_split_name(split)
    if folder.is_symlink():   # writing through it would put files wherever the link points
        raise UserError(f"{folder}: the split folder is a symlink (to {folder.resolve()}); export into a real folder")
    check_output(folder, EXPORT, inputs=[cache_path], overwrite=True)   # the layout's files are ours
    for where in (Path(out), folder):
        what = what_is(where)
        if what and not (where == folder and own_output(folder, EXPORT)):
            raise UserError(f"{where}: is {what}; export into a folder of its own")
    with output_lock(folder, EXPORT):
        cache = PriorCache.open(cache_path)
        _check_not_users(folder, [f"episode_{ep:06d}.npz" for ep in cache.episodes])
        # the checks `cache verify` makes (checksums against the manifest, finite values), before
        # anything is written: a corrupted or NaN prior never reaches World Pilot's trainer
        if findings := verify(cache_path):
            raise UserError(f"cache {cache_path}: {findings[0]}"
                            f"{f' (and {len(findings) - 1} more)' if len(findings) > 1 else ''}; nothing exported "
                            "(see wp-data cache verify)")
        return _export(cache, folder)


def _check_not_users(folder: Path, names: list[str]) -> None:
    """Refuse to write over a file in the split that an earlier export of ours did not write."""
    ours = set((read_marker(folder) or {}).get("files") or []) if own_output(folder, EXPORT) else set()
    theirs = [n for n in names if (folder / n).exists() and n not in ours]
    if theirs:
        raise UserError(f"{folder / theirs[0]}: exists and was not written by `wp-data {EXPORT}`"
                        f"{f' ({len(theirs)} such files)' if len(theirs) > 1 else ''}; move it away or export "
                        f"into another split")


def _export(cache: PriorCache, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    old = set((read_marker(folder) or {}).get("files") or []) if own_output(folder, EXPORT) else set()
    written = []
    for ep in tqdm(cache.episodes, desc="export npz", unit="ep", file=sys.stderr):
        rows = cache.rows_for_episode(ep)
        # a file object, so savez does not append another ".npz"; atomic and fsynced
        written.append(write_stream(folder / f"episode_{ep:06d}.npz", lambda f: np.savez_compressed(
            f, future_image_latents=cache.latents[rows], action_chunk=cache.trajectory[rows], value=cache.value[rows])))
    names = [p.name for p in written]
    for stale in old - set(names):   # an earlier export's episode this cache does not have
        (folder / stale).unlink(missing_ok=True)
    mark_output(folder, EXPORT, files=names, wam=cache.manifest.get("wam"),
                sha256={p.name: sha256_file(p) for p in written})
    return written


def check_exported(folder: Path, files: list[tuple[int, Path]]) -> None:
    """An exported split holds only what its export wrote: refuse an .npz it did not (another
    WAM's priors, a hand-edited file), which would mix priors silently."""
    marker = read_marker(folder) or {}
    sums = marker.get("sha256")
    if marker.get("command") != EXPORT or not isinstance(sums, dict):
        return   # a split from World Pilot itself: nothing to check against
    wam = (marker.get("wam") or {}).get("name", "?")
    for _, f in files:
        if f.name not in sums:
            raise UserError(f"{f}: not written by the export in {folder / MARKER} (WAM {wam}); an .npz of another "
                            "WAM or run: remove it from the split")
        if sha256_file(f) != sums[f.name]:
            raise UserError(f"{f}: differs from the one exported with WAM {wam} (sha256, see {folder / MARKER}); "
                            "another WAM's priors or an edited file: export again")


def _split_dir(src: Path, split: str | None) -> Path:
    if split is not None:
        return src / check_split_name(split)
    if any(src.glob("episode_*.npz")):
        return src
    subs = [d for d in sorted(src.iterdir()) if d.is_dir() and any(d.glob("episode_*.npz"))] if src.is_dir() else []
    if len(subs) != 1:
        raise UserError(f"{src}: {'several splits ' + str([d.name for d in subs]) if subs else 'no episode_*.npz'}"
                        f"; pass --split NAME")
    return subs[0]


def read_episode_npz(f: Path) -> dict[str, np.ndarray]:
    """One episode file, checked: the three keys, their dtypes, one row per frame."""
    try:
        with np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in KEYS if k in z.files}
    except Exception as e:   # zipfile / format errors come in many types
        raise UserError(f"{f}: unreadable .npz ({type(e).__name__}: {e})") from None
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise UserError(f"{f}: missing arrays {missing}")
    for k, dt in KEYS.items():
        if arrays[k].dtype != dt:
            raise UserError(f"{f}: {k} is {arrays[k].dtype}, the World Pilot layout has {np.dtype(dt)}")
    t = {len(a) for a in arrays.values()}
    if len(t) != 1 or arrays["future_image_latents"].ndim != 5 or arrays["action_chunk"].ndim != 3 \
            or arrays["value"].ndim != 1:
        raise UserError(f"{f}: inconsistent shapes {({k: a.shape for k, a in arrays.items()})}")
    for k, a in arrays.items():   # a NaN prior trains a NaN policy: refuse it here
        bad = non_finite_rows(a)
        if len(bad):
            raise UserError(f"{f}: {k} has non-finite values (NaN/Inf) at frames {bad[:5].tolist()}"
                            f"{' ...' if len(bad) > 5 else ''}")
    return arrays


def non_finite_rows(a: np.ndarray) -> np.ndarray:
    """The rows (frames) of `a` holding a NaN or Inf: the one finite check of import, export and verify."""
    return np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))


def import_npz(src: str | Path, out: str | Path, split: str | None = None, dataset: str | Path | None = None,
               shard_rows: int = DEFAULT_SHARD_ROWS, wam_name: str | None = None, overwrite: bool = False) -> dict:
    """Read a World Pilot cache split into a prior cache at `out`; returns its manifest.

    `out` follows the output rule (`wp_data.core.outputs`): new or empty, or replaced with `overwrite`."""
    folder = _split_dir(Path(src), split)
    files = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := EPISODE_FILE.fullmatch(p.name)))
    if not files:
        raise UserError(f"{folder}: no episode_XXXXXX.npz files")
    inputs = [folder] + ([dataset] if dataset else [])
    with claim_output(out, "cache import", inputs=inputs, overwrite=overwrite) as out:
        if overwrite:
            remove_output(out)
        elif out.exists() and any(out.iterdir()):
            raise UserError(f"{out}: exists; import into a new folder (or pass --overwrite)")
        return _import(files, folder, out, dataset, shard_rows, wam_name)


def _import(files: list[tuple[int, Path]], folder: Path, out: Path, dataset, shard_rows: int,
            wam_name: str | None) -> dict:
    lengths = episode_lengths(dataset) if dataset else None
    if lengths is not None:
        missing = sorted(set(lengths) - {ep for ep, _ in files})
        if missing:
            raise UserError(f"{folder}: no .npz for {len(missing)} of the {len(lengths)} episodes of dataset {dataset} "
                            f"(missing episode_{missing[0]:06d}.npz{' ...' if len(missing) > 1 else ''})")
    first = read_episode_npz(files[0][1])
    latent_shape, traj_shape = first["future_image_latents"].shape[1:], first["action_chunk"].shape[1:]
    wam = WamIdentity(name=wam_name or f"imported:{folder.name}", weights_sha256=None, horizon=int(traj_shape[0]),
                      action_dim=int(traj_shape[1]), views=["wrist", "primary"], latent_shape=list(latent_shape))
    ident = dataset_identity(dataset) if dataset else DatasetIdentity(repo_id=folder.name)
    writer = CacheWriter(out, latent_shape, traj_shape, shard_rows)
    try:
        index = _import_rows(files, writer, lengths, dataset)
        return writer.finish(index, wam, ident)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)   # nothing half-imported stays behind
        raise


def _import_rows(files: list[tuple[int, Path]], writer: CacheWriter, lengths: dict[int, int] | None,
                 dataset) -> np.ndarray:
    latent_shape, traj_shape = tuple(writer.latent_shape), tuple(writer.trajectory_shape)
    index, start = [], 0
    for ep, f in tqdm(files, desc="import npz", unit="ep", file=sys.stderr):
        arrays = read_episode_npz(f)
        check_exported(f.parent, [(ep, f)])   # after the content checks, which name the bad frames
        n = len(arrays["value"])
        if arrays["future_image_latents"].shape[1:] != latent_shape or arrays["action_chunk"].shape[1:] != traj_shape:
            raise UserError(f"{f}: shapes {arrays['future_image_latents'].shape[1:]} / {arrays['action_chunk'].shape[1:]}"
                            f" differ from the first episode's {latent_shape} / {traj_shape}")
        if lengths is not None and lengths.get(ep) != n:
            raise UserError(f"{f}: episode {ep} has {n} rows but dataset {dataset} has "
                            f"{lengths.get(ep, 'no such episode')} frames")
        writer.append(writer.rows(arrays["future_image_latents"], arrays["action_chunk"], arrays["value"]))
        index.append((ep, start, n))
        start += n
    return np.asarray(index, np.int64)


def verify(cache_path: str | Path, dataset: str | Path | None = None) -> list[str]:
    """Findings (empty = good): checksums per shard (naming its rows), shapes, finite values,
    index coverage, and, given the dataset, its fingerprint and every episode's length."""
    cache = PriorCache.open(cache_path)   # manifest, index and shard shapes are checked here
    path, m = Path(cache_path), cache.manifest
    findings = []
    if sha256_file(path / m["index"]["file"]) != m["index"]["sha256"]:
        findings.append(f"{m['index']['file']}: sha256 does not match the manifest")
    for s in tqdm(m["shards"], desc="verify shards", unit="shard", file=sys.stderr):
        rows = f"rows {s['row_start']}..{s['row_start'] + s['rows'] - 1}"
        if sha256_file(path / s["file"]) != s["sha256"]:
            findings.append(f"{s['file']} ({rows}): sha256 does not match the manifest (corrupted)")
            continue
        data = np.load(path / s["file"], mmap_mode="r", allow_pickle=False)
        for field in ("latents", "trajectory", "value"):
            if len(bad := non_finite_rows(data[field])):
                findings.append(f"{s['file']} ({rows}): {field} not finite at rows {(s['row_start'] + bad[:5]).tolist()}")
    starts = cache.index[:, 1]
    if len(starts) and (starts[0] != 0 or (np.diff(starts) != cache.index[:-1, 2]).any()):
        findings.append(f"{m['index']['file']}: episode row ranges are not contiguous")
    if dataset is not None:
        try:
            cache.check_dataset(dataset)
        except CacheError as e:
            findings.append(str(e))
        lengths = episode_lengths(dataset)
        try:
            check_lengths(cache, lengths, dataset)
        except CacheError as e:
            findings.append(str(e))
        missing = sorted(set(lengths) - set(cache.episodes))
        if missing:
            findings.append(f"coverage: {len(missing)} of {len(lengths)} dataset episodes have no priors "
                            f"(e.g. {missing[:5]})")
    return findings


def info(cache_path: str | Path) -> str:
    cache = PriorCache.open(cache_path)
    m = cache.manifest
    w, d = m["wam"], m["dataset"]
    size = sum((Path(cache_path) / s["file"]).stat().st_size for s in m["shards"])
    return "\n".join([
        f"prior cache {cache_path} (format {m['format_version']})",
        f"  WAM       {w['name']} weights {str(w['weights_sha256'])[:12]} horizon {w['horizon']} "
        f"action_dim {w['action_dim']} views {w['views']} latents {w['latent_shape']}",
        f"  input     {w.get('preprocessing')}",
        f"  dataset   {d.get('repo_id')} at {d.get('root')} fingerprint {str(d.get('fingerprint'))[:12]} "
        f"({d.get('total_episodes')} episodes, {d.get('total_frames')} frames)",
        f"  rows      {m['rows']} in {len(m['shards'])} shards of {m['shard_rows']} ({size / 1e6:.1f} MB), "
        f"{m['index']['episodes']} episodes",
    ])
