"""The output rule every stage follows, and the one place files are written atomically.

- A file appears whole or not at all: written to a temp name beside it, fsynced, renamed.
- One writer per output: an advisory lock (`fcntl.flock` on `.NAME.wp_lock` beside the
  output, holding pid, host and command) makes a second writer refuse at once, naming the
  holder. The kernel drops the lock when its process dies, so a stale lock (kill -9) is
  simply taken over.
- An existing output is replaced only when it is this command's own output, recognised by
  the marker file it wrote (`.wp_output.json`), and never when it is or contains an input.
  Anything else is refused (exit 2) unless the user passes --overwrite; inputs never.
- Before the work starts: the output's folder must be writable, have the space the stage
  expects, and the output must not be a mount point (it could not be renamed into place).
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

from wp_data.errors import UserError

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


def _write_atomically(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """`write(file)` into a temp file beside `path`, fsync, rename onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:100]}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        _shared_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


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


def own_output(out: Path, command: str) -> bool:
    """True when `out` carries this command's marker."""
    try:
        return json.loads((Path(out) / MARKER).read_text()).get("command") == command
    except (OSError, ValueError, AttributeError):
        return False


def mark_output(folder: str | Path, command: str, **extra) -> None:
    """Record that `folder` is `command`'s output, so a rerun may replace it."""
    write_json(Path(folder) / MARKER, {"command": command, **extra})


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
            raise UserError(f"{out}: exists and is not an output of `wp-data {command}`; choose another --out "
                            "(or pass --overwrite to replace it)")
    check_writable(out.parent, need_bytes)
    return out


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


def publish_dir(tmp: str | Path, out: str | Path, command: str) -> Path:
    """Mark the finished folder `tmp` as `command`'s output and rename it onto `out`.

    `out` was checked by `check_output` when the stage started; whatever is there now is
    moved aside first and removed only after the new output is in place.
    """
    tmp, out = Path(tmp), Path(out)
    mark_output(tmp, command)
    old = out.with_name(f".{out.name[:100]}.wp_old")
    remove_output(old)
    if out.exists() or out.is_symlink():
        os.replace(out, old)
    os.replace(tmp, out)
    remove_output(old)
    return out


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
            try:
                holder = json.loads(lock.read_text())
            except (OSError, ValueError):
                holder = {}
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
