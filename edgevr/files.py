"""File-system steps shared by everything that writes run directories: JSON files, sha256 digests, atomic
directory replacement (write into a temporary sibling, then rename it over the target, so readers never see half
a directory) and the exclusive lock a run holds on its directory."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from edgevr.errors import EdgevrError


class DirInUse(EdgevrError):
    """Another process holds the run directory's lock (lock_dir)."""


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextmanager
def lock_dir(root):
    """Holds an exclusive, non-blocking flock on ROOT/.lock (ROOT created) for the block; the file keeps the
    holder's pid. A second holder, in this process or another, gets DirInUse("ROOT is in use by pid N"). The lock
    goes with the process, so a killed run never leaves a stale one."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise DirInUse(f"{root} is in use by pid {pid}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield root
    finally:
        os.close(fd)  # releases the lock


def write_json(path, obj, indent: int = 1) -> None:
    Path(path).write_text(json.dumps(obj, indent=indent) + "\n")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, files in os.walk(root):
        for name in files:
            _fsync(Path(dirpath) / name)
        _fsync(Path(dirpath))


def replace_dir(tmp: Path, final: Path, durable: bool = False) -> Path:
    """Puts the finished directory `tmp` at `final`, replacing what was there. durable=True fsyncs tmp's files
    before and the parent folder after the rename, so a crash leaves the old or the new directory on disk."""
    tmp, final = Path(tmp), Path(final)
    if durable:
        _fsync_tree(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    if durable:
        _fsync(final.parent)
    return final


@contextmanager
def atomic_dir(final, durable: bool = False):
    """`with atomic_dir(out) as tmp:` write into the empty folder tmp (OUT.tmp); when the block ends it replaces
    out, and when it raises it is removed and out is left as it was."""
    final = Path(final)
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir(tmp, final, durable)
