"""Atomic writes: a file or a whole directory appears complete or not at all.

Everything is written into a temporary sibling on the same filesystem, fsynced, and renamed into
place. Replacing an existing directory uses Linux's ``renameat2(RENAME_EXCHANGE)`` so that the
old directory stays in place until the new one is complete; elsewhere it falls back to two
renames (a crash between them leaves the old copy beside the target, never a half-written one).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from .errors import SambarError

_RENAME_EXCHANGE = 2


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (created or renamed files) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file, then every directory bottom-up, so the tree is durable before a rename."""
    for dirpath, _dirs, files in os.walk(root, topdown=False):
        for f in files:
            fd = os.open(Path(dirpath) / f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def _exchange(a: Path, b: Path) -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def _tmp_sibling(path: Path, tag: str) -> Path:
    return path.parent / f".{path.name}.{tag}-{uuid.uuid4().hex[:8]}"


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False, what: str = "output") -> Iterator[Path]:
    """Yield a temporary directory that replaces ``path`` when the block exits without error.

    Args:
        path: The final directory.
        overwrite: Replace an existing ``path``; without it an existing path is refused.
        what: How error messages call the directory (e.g. "bundle").

    Raises:
        SambarError: ``path`` exists and ``overwrite`` is false, or is not a directory.
    """
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise SambarError(f"{path}: {what} directory already exists (pass --overwrite to replace it)")
        if not path.is_dir():
            raise SambarError(f"{path}: exists and is not a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path, "tmp")
    tmp.mkdir()
    try:
        yield tmp
        fsync_tree(tmp)  # cheap for files the writer already fsynced
        if path.exists():
            if _exchange(tmp, path):
                shutil.rmtree(tmp)  # tmp now holds the old content
            else:
                old = _tmp_sibling(path, "old")
                os.rename(path, old)
                os.rename(tmp, path)
                shutil.rmtree(old)
        else:
            os.rename(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace one file atomically (temp file in the same directory, fsync, rename)."""
    path = Path(path)
    tmp = _tmp_sibling(path, "tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace one text file atomically (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))
