"""The output rule every stage follows, and the one place files are written atomically.

- A file appears whole or not at all: written to a temp name beside it, fsynced, renamed.
- One writer per output: an advisory lock (`fcntl.flock` on `.NAME.wp_lock` beside the
  output, holding pid, host and command) makes a second writer refuse at once, naming the
  holder. The kernel drops the lock when its process dies, so a stale lock (kill -9) is
  simply taken over.
- An existing output is replaced only when it is this command's own output, recognised by
  the marker file it wrote (`.wp_output.json`, with the list of files it wrote), and never
  when it is, contains or lies inside an input. Only the listed files are replaced: anything
  a user added inside (notes, another command's folder) is carried over into the new output.
  Anything else is refused (exit 2), naming what the folder is, unless --overwrite; inputs never.
- A folder is published whole (`staged_dir`): built in a staging folder beside the output,
  fsynced, renamed into place; a failed run removes its staging, unless it can resume from it
  (and then it says so).
- Before the work starts: the output's folder must be writable, have the space the stage
  expects, and the output must not be a mount point (it could not be renamed into place).
- A single file a command writes (a report, a starter profile: `check_file_output`) follows the same
  rule: never an input or inside one, never a folder, and an existing file only when it is this
  command's own earlier output (recognised by a mark in its first bytes), else with --overwrite.
  A refusal leaves the file as it was.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import numpy as np

from wp_data.core.errors import UserError

MARKER = ".wp_output.json"


# ----------------------------------------------------------------------------- files

def sha256_file(path: str | Path, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _shared_mode(path: str) -> None:
    # mkstemp makes 0600; outputs are for sharing, so honour the umask like open() does
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


@contextmanager
def _temp_beside(path: Path, suffix: str) -> Iterator[Path]:
    """A temp file beside `path` (`.<name>.XXXX<suffix>`): fsynced and renamed onto `path`
    when the block ends, removed if it fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:100]}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        _shared_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_atomically(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """`write(file)` into a temp file beside `path`, fsync, rename onto `path`."""
    path = Path(path)
    # the `.tmp` suffix is what a resumed precompute sweeps up after a kill
    with _temp_beside(path, ".tmp") as tmp, open(tmp, "wb") as f:
        write(f)
    return path


@contextmanager
def staged_file(path: str | Path) -> Iterator[Path]:
    """A temp name beside `path`, ending in its suffix, for writers that want a file name
    (h5py, PyAV, matplotlib, PIL): fsynced and renamed onto `path` when the block ends,
    removed if it fails."""
    path = Path(path)
    with _temp_beside(path, f".tmp{path.suffix}") as tmp:
        yield tmp


def write_stream(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """`write(file)` into `path` atomically (temp beside it, fsync, rename); returns `path`."""
    return _write_atomically(path, write)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp beside it, fsync, rename)."""
    return _write_atomically(path, lambda f: f.write(data))


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: str | Path, obj, indent: int | None = 2) -> Path:
    """JSON with sorted keys, so two identical runs give the same bytes."""
    return write_text(path, json.dumps(obj, indent=indent, sort_keys=True, default=str) + "\n")


def save_npy(path: str | Path, array: np.ndarray) -> Path:
    """np.save, atomically and without pickle."""
    return _write_atomically(path, lambda f: np.save(f, array, allow_pickle=False))


def require_finite(array: np.ndarray, what: str) -> None:
    """Non-finite values never pass a stage: name the first bad element."""
    arr = np.asarray(array)
    if arr.dtype.kind != "f":
        return
    bad = ~np.isfinite(arr)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise UserError(f"{what}: {int(bad.sum())} non-finite values (first at index {first}: {arr[first]})")


# ----------------------------------------------------------------------------- the output rule

def _overlaps(out: Path, inp: Path) -> bool:
    """True when `out` is `inp`, holds it, or lies inside an input folder (a dataset, a bag
    directory): replacing `out` would delete input."""
    return out == inp or out in inp.parents or (inp.is_dir() and inp in out.parents)


def read_marker(out: str | Path) -> dict | None:
    """The marker of the command that wrote `out`; None when there is none (or it is unreadable)."""
    try:
        doc = json.loads((Path(out) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def own_output(out: Path, command: str) -> bool:
    """True when `out` carries this command's marker."""
    return (read_marker(out) or {}).get("command") == command


def what_is(folder: str | Path) -> str | None:
    """What a folder is, in a user's words, from its marker or its layout; None for a plain folder."""
    folder = Path(folder)
    command = (read_marker(folder) or {}).get("command")
    if command:
        return f"the output of `wp-data {command}`"
    if (folder / "meta" / "info.json").is_file():
        return "a LeRobot dataset"
    return None


def listed_files(folder: Path) -> list[str]:
    """Every file under `folder` (relative, sorted), the marker excepted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if (p.is_file() or p.is_symlink()) and p.name != MARKER)


def mark_output(folder: str | Path, command: str, files: list[str] | None = None, **extra) -> None:
    """Record that `folder` is `command`'s output, so a rerun may replace it; `files`: the
    files it wrote (a rerun replaces only those and keeps whatever else it finds)."""
    doc = {"command": command, **extra}
    if files is not None:
        doc["files"] = files
    write_json(Path(folder) / MARKER, doc)


def foreign_entries(out: Path) -> list[Path]:
    """What inside our own output `out` its marker does not list (a user's notes, another
    command's folder), as the topmost such paths. A marker without a file list: none."""
    marker = read_marker(out) or {}
    if not isinstance(marker.get("files"), list):
        return []
    ours = set(marker["files"])
    ancestors = {str(p) for f in ours for p in Path(f).parents}
    found: list[Path] = []

    def walk(folder: Path) -> None:
        for p in sorted(folder.iterdir()):
            rel = str(p.relative_to(out))
            if p.name == MARKER and folder == out:
                continue
            if p.is_dir() and not p.is_symlink():
                if rel in ancestors:
                    walk(p)
                else:
                    found.append(p)
            elif rel not in ours:
                found.append(p)
    walk(out)
    return found


def check_output(out: str | Path, command: str, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                 need_bytes: int = 0, recognised: bool = False) -> Path:
    """Refuse an output that would destroy what this command did not write; returns it resolved.

    This command's own output passes (its marker, or `recognised`: the stage knew it by its
    own manifest); the stage itself decides to resume it or replace it.
    """
    out = Path(out).resolve()
    for inp in inputs:
        inp = Path(inp).resolve()
        if _overlaps(out, inp):
            raise UserError(f"{out}: is, contains or lies inside the input {inp}; write the output somewhere else")
    if out.exists() or out.is_symlink():
        if out.is_symlink() or not out.is_dir():
            if not overwrite:
                raise UserError(f"{out}: exists and is not a folder this command wrote; "
                                "choose another --out (or pass --overwrite to replace it)")
        elif os.path.ismount(out):
            raise UserError(f"{out}: is a mount point and cannot be replaced; write into a folder inside it")
        elif any(out.iterdir()) and not (own_output(out, command) or recognised or overwrite):
            what = what_is(out)
            raise UserError(f"{out}: exists and is {what + ', ' if what else ''}not an output of `wp-data {command}`;"
                            " choose another --out (or pass --overwrite to replace it)")
    check_writable(out.parent, need_bytes)
    return out


def check_file_output(out: str | Path, command: str, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                      need_bytes: int = 0, mark: bytes = b"", can_overwrite: bool = True) -> Path:
    """`check_output` for a single file; returns it resolved. An existing file passes when its
    first 4 kB hold `mark` (this command's own earlier output) or with `overwrite`; an input,
    a file inside an input folder, or a folder never. `can_overwrite`: the command has --overwrite."""
    out = Path(out).resolve()
    for inp in inputs:
        inp = Path(inp).resolve()
        if _overlaps(out, inp):
            raise UserError(f"{out}: is or lies inside the input {inp}; write it somewhere else")
    if out.is_dir():
        raise UserError(f"{out}: is a folder; name a file to write")
    if out.exists() and not overwrite and not (mark and mark in _head(out)):
        raise UserError(f"{out}: exists and is not an earlier output of `wp-data {command}`; choose another file"
                        + (" (or pass --overwrite to replace it)" if can_overwrite else " or remove it first"))
    check_writable(out.parent, need_bytes)
    return out


def _head(path: Path, size: int = 4096) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(size)
    except OSError:
        return b""


def check_writable(folder: Path, need_bytes: int = 0) -> None:
    """The folder exists (or can be made), takes a file, and has `need_bytes` free."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".wp_probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"{folder}: cannot write here ({e.strerror or e})") from None
    free = shutil.disk_usage(folder).free
    if need_bytes and free < need_bytes:
        raise UserError(f"{folder}: {free / 1e6:.0f} MB free, this output needs about {need_bytes / 1e6:.0f} MB")


def remove_output(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


def _fsync_tree(folder: Path) -> None:
    """Flush every file under `folder` and the folders themselves: after the rename a power
    cut must not leave a published output of empty files."""
    for p in [*folder.rglob("*"), folder]:
        if p.is_symlink():
            continue
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _carry_over(out: Path, tmp: Path) -> None:
    """Move what a user added inside our old output `out` into the new one `tmp`; refuse when
    the new output writes a file of the same name."""
    for p in foreign_entries(out):
        dest = tmp / p.relative_to(out)
        if dest.exists() or dest.is_symlink():
            raise UserError(f"{p}: is not a file this command wrote, and the new output writes {dest.name} there; "
                            f"move it out of {out} and rerun")
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(p, dest)


def publish_dir(tmp: str | Path, out: str | Path, command: str, fsync: bool = True, **extra) -> Path:
    """Mark the finished folder `tmp` as `command`'s output (with its file list) and rename it onto `out`.

    `out` was checked by `check_output` when the stage started. When it is this command's
    own earlier output, what a user added inside it is carried over first; whatever is there
    then is moved aside and removed only after the new output is in place.
    """
    tmp, out = Path(tmp), Path(out)
    files = listed_files(tmp)
    if own_output(out, command):
        _carry_over(out, tmp)
    mark_output(tmp, command, files=files, **extra)
    if fsync:
        _fsync_tree(tmp)
    old = out.with_name(f".{out.name[:100]}.wp_old")
    remove_output(old)
    if out.exists() or out.is_symlink():
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old.exists() or old.is_symlink():   # the earlier output goes back: nothing lost
            os.replace(old, out)
        raise
    try:
        if fsync:
            _fsync_dir(out.parent)
    finally:
        remove_output(old)
    return out


def staging_name(out: Path, kind: str = "wp_tmp") -> Path:
    """A hidden folder beside `out` (same file system, so the final rename never copies)."""
    return out.with_name(f".{out.name[:100]}.{kind}")


@contextmanager
def scratch(path: str | Path, resumable: bool = False, keep: bool = False) -> Iterator[Path]:
    """A staging folder that a failure removes. `resumable`: a crash or an interrupt keeps it
    (a rerun of the same command resumes from it) and says so on stderr; a refusal (UserError)
    still removes it, since the rerun must change something anyway. `keep`: left on success."""
    path = Path(path)
    try:
        yield path
    except BaseException as e:
        if resumable and not isinstance(e, UserError) and path.exists():
            _say(f"{path}: kept the staging of this run; rerun the same command to resume from it "
                 f"(or remove it to start over)")
        else:
            _remove_staging(path)
        raise
    if not keep:
        remove_output(path)


def _say(line: str) -> None:
    import sys
    print(line, file=sys.stderr)


def _remove_staging(path: Path) -> None:
    """Remove a failed run's staging; if that fails too, say what is left (the run's own error follows)."""
    try:
        remove_output(path)
    except OSError as e:
        _say(f"{path}: could not remove the staging of this failed run ({e.strerror or e}); remove it by hand")


@contextmanager
def staged_dir(out: str | Path, command: str, resumable: bool = False, staging: str | Path | None = None,
               fsync: bool = True, **extra) -> Iterator[Path]:
    """Stage a folder beside `out`, publish it onto `out` by rename when the block succeeds.

    Yields the staging path (not created: the caller or the library it calls makes it). On
    success it is marked as `command`'s output with the list of its files, fsynced and renamed
    onto `out` (see `publish_dir`); on failure it is removed, unless `resumable` (see `scratch`).
    `staging`: the caller's own staging path (it may hold work already); by default
    `.<out>.wp_tmp`, where a stale one of a killed run is removed first. `resumable` needs the
    caller's own `staging`: only the caller knows how to resume from it, and the default one is
    removed by the rerun, so keeping it would promise a resume that never comes.
    """
    out = Path(out)
    if resumable and staging is None:
        raise ValueError("staged_dir(resumable=True) needs the caller's own staging path")
    tmp = Path(staging) if staging is not None else staging_name(out)
    if staging is None:
        remove_output(tmp)
    with scratch(tmp, resumable, keep=True):
        yield tmp
        publish_dir(tmp, out, command, fsync=fsync, **extra)


def _lock_holder(lock: Path, wait_s: float = 2.0) -> dict:
    """The holder's pid/host/command. The holder writes them just after taking the lock, so
    an empty (or half-written) file means "being written": read again for up to `wait_s`."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            holder = json.loads(lock.read_text())
            if isinstance(holder, dict) and holder:
                return holder
        except (OSError, ValueError):
            pass
        if time.monotonic() > deadline:
            return {}
        time.sleep(0.02)


@contextmanager
def output_lock(out: str | Path, command: str) -> Iterator[Path]:
    """Hold the advisory lock on `out` for this process; a second writer gets a UserError."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = out.with_name(f".{out.name[:100]}.wp_lock")
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = _lock_holder(lock)
            raise UserError(f"{out}: in use by `wp-data {holder.get('command', '?')}` (pid {holder.get('pid', '?')} "
                            f"on {holder.get('host', '?')}, since {holder.get('since', '?')}); wait for it to finish"
                            ) from None
        try:   # the holder before us may have removed the file while we waited: lock the live one
            if os.fstat(fd).st_ino == os.stat(lock).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"command": command, "pid": os.getpid(), "host": socket.gethostname(),
                                 "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode())
        yield lock
    finally:
        lock.unlink(missing_ok=True)
        os.close(fd)


@contextmanager
def claim_output(out: str | Path, command: str, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                 need_bytes: int = 0, recognised: bool = False) -> Iterator[Path]:
    """`check_output` under `output_lock`: the whole stage runs inside this block."""
    out = Path(out).resolve()
    inputs = list(inputs)
    check_output(out, command, inputs, overwrite, need_bytes, recognised)   # fail fast, before waiting
    with output_lock(out, command):
        yield check_output(out, command, inputs, overwrite, need_bytes, recognised)

