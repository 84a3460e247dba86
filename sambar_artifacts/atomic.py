"""Atomic writes: a file or a whole directory appears complete or not at all, and never over another writer's.

Everything is written into a temporary sibling on the same filesystem, fsynced, and renamed into
place. Three rules keep concurrent and interrupted writers from losing work:

- **No-replace rename.** Without ``overwrite`` the final rename fails if the target appeared
  meanwhile (Linux ``renameat2(RENAME_NOREPLACE)``; elsewhere an exclusive ``mkdir``/``link`` of
  the target first), so the existence check and the rename are one step. Replacing an existing
  directory (``overwrite``) uses ``renameat2(RENAME_EXCHANGE)`` so the old directory stays in
  place until the new one is complete; elsewhere two renames (a crash between them leaves the old
  copy beside the target, never a half-written one).
- **An advisory lock per output.** :func:`output_lock` takes ``flock`` on ``.OUT.lock`` next to
  ``OUT`` (recording pid and host) before any work; a second writer is refused at once with the
  holder's pid. Locks are re-entrant within a process, so a command can take the lock at its
  entry point and :func:`atomic_dir` takes it again around the rename.
- **Leftovers are cleaned up.** Each temporary directory has an owner file
  (``.OUT.tmp-XXXXXXXX.owner``: pid, host, process start time). The next write to the same
  ``OUT`` (holding the lock, so no live writer of ours is using them) removes temporaries whose
  owner process is gone on this host, and warns naming them.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import functools
import inspect
import json
import os
import shutil
import socket
import sys
import threading
import uuid
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from .errors import SambarError

_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_OWNER_SUFFIX = ".owner"

F = TypeVar("F", bound=Callable[..., Any])


# --------------------------------------------------------------------------------------------
# fsync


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


# --------------------------------------------------------------------------------------------
# renames


@functools.lru_cache(maxsize=1)
def _renameat2() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _renameat2_call(a: Path, b: Path, flags: int) -> int:
    """0 on success, else the errno; ``errno.ENOSYS`` when the call does not exist here."""
    fn = _renameat2()
    if fn is None:
        return errno.ENOSYS
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), flags) == 0:
        return 0
    return ctypes.get_errno()


# Filesystems or kernels without renameat2 flags answer one of these; then the fallback runs.
_UNSUPPORTED = {errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP)}


def _exchange(a: Path, b: Path) -> bool:
    return _renameat2_call(a, b, _RENAME_EXCHANGE) == 0


def rename_noreplace(src: str | Path, dst: str | Path) -> None:
    """Rename ``src`` to ``dst``, failing if ``dst`` exists, atomically with the check.

    On Linux this is ``renameat2(RENAME_NOREPLACE)``. Where that is missing (other systems,
    some filesystems), a directory is renamed onto an empty placeholder made with ``mkdir``
    (which fails if ``dst`` exists; a plain ``rename`` of a directory would silently replace
    an empty directory made meanwhile), and a file is hard-linked to ``dst`` (``link`` fails if
    ``dst`` exists) and then unlinked. A reader may see the empty placeholder for a moment, never
    a half-written ``dst``.

    Raises:
        FileExistsError: ``dst`` exists (or appeared while renaming).
        OSError: Any other failure of the rename.
    """
    src, dst = Path(src), Path(dst)
    err = _renameat2_call(src, dst, _RENAME_NOREPLACE)
    if err == 0:
        return
    if err not in _UNSUPPORTED:
        if err in (errno.EEXIST, errno.ENOTEMPTY):
            raise FileExistsError(err, os.strerror(err), str(dst))
        raise OSError(err, os.strerror(err), str(dst))
    if src.is_dir() and not src.is_symlink():
        os.mkdir(dst)  # FileExistsError if another writer got there first
        try:
            os.rename(src, dst)  # replaces only our own empty placeholder
        except BaseException:
            with contextlib.suppress(OSError):
                os.rmdir(dst)
            raise
    else:
        os.link(src, dst)  # FileExistsError if dst exists
        os.unlink(src)


def _tmp_sibling(path: Path, tag: str) -> Path:
    return path.parent / f".{path.name}.{tag}-{uuid.uuid4().hex[:8]}"


# --------------------------------------------------------------------------------------------
# owners of temporaries and locks


def _proc_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), to tell a reused pid apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def owner_record() -> dict[str, Any]:
    """Who is writing: pid, host name and process start time."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "start": _proc_start(os.getpid())}


def owner_alive(owner: dict[str, Any]) -> bool | None:
    """Whether the recorded owner still runs: ``None`` when it ran on another host (unknowable)."""
    if owner.get("host") != socket.gethostname():
        return None
    pid = owner.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by someone else
    start = owner.get("start")
    return start is None or _proc_start(pid) in (None, start)


def _read_owner(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Remove temporaries of ``path`` (``.NAME.tmp-*``, ``.NAME.old-*``) whose owner is gone.

    Call it while holding :func:`output_lock` on ``path``. A temporary whose owner runs on
    another host, or without an owner file (written by an older version), is left alone. Each
    removal is reported with a warning.

    Returns:
        The temporaries removed.
    """
    path = Path(path)
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    prefixes = (f".{path.name}.tmp-", f".{path.name}.old-")
    for entry in entries:
        name = entry.name
        if not name.startswith(prefixes):
            continue
        if name.endswith(_OWNER_SUFFIX):
            if not Path(str(entry)[: -len(_OWNER_SUFFIX)]).exists() and owner_alive(_read_owner(entry) or {}) is False:
                with contextlib.suppress(OSError):
                    entry.unlink()  # the owner file of a temp that was renamed or removed
            continue
        owner = _read_owner(entry.parent / (name + _OWNER_SUFFIX))
        if owner is None or owner_alive(owner) is not False:
            continue
        size = _tree_bytes(entry)
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError:
            continue
        with contextlib.suppress(OSError):
            (entry.parent / (name + _OWNER_SUFFIX)).unlink()
        removed.append(entry)
        warnings.warn(
            f"{entry}: removed the leftover of an interrupted write to {path} "
            f"(pid {owner.get('pid')} on {owner.get('host')} is gone; {size} bytes)",
            stacklevel=2,
        )
    return removed


def _tree_bytes(root: Path) -> int:
    if not root.is_dir():
        return root.stat().st_size if root.exists() else 0
    total = 0
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            with contextlib.suppress(OSError):
                total += (Path(dirpath) / f).stat().st_size
    return total


# --------------------------------------------------------------------------------------------
# the output lock


_held: dict[str, list[Any]] = {}  # lock file -> [fd, depth]
_held_guard = threading.Lock()


def lock_path(path: str | Path) -> Path:
    """The lock file of an output: ``.NAME.lock`` next to it."""
    path = Path(path)
    return path.parent / f".{path.name}.lock"


def _os_error(exc: OSError, path: Path, doing: str) -> SambarError:
    """An OS error while writing an output, as one line naming the path."""
    reason = exc.strerror or type(exc).__name__
    if isinstance(exc, PermissionError):
        return SambarError(f"{path}: cannot {doing}: permission denied")
    if isinstance(exc, (FileExistsError, NotADirectoryError)) or exc.errno == errno.ENOTDIR:
        return SambarError(f"{path}: cannot {doing}: a parent path is a file, not a directory")
    if exc.errno == errno.EROFS:
        return SambarError(f"{path}: cannot {doing}: read-only filesystem")
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return SambarError(f"{path}: cannot {doing}: {reason} (nothing was written)")
    return SambarError(f"{path}: cannot {doing}: {reason}")


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _os_error(exc, path.parent, "create the output's parent directory") from None
    if not path.parent.is_dir():
        raise SambarError(f"{path.parent}: cannot create the output's parent directory: a parent path is a file, not a directory")


def _acquire(lock: Path, target: Path) -> int:
    import fcntl

    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise _os_error(exc, target, f"write in {lock.parent}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_owner(lock) or {}
            os.close(fd)
            who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}"
            raise SambarError(
                f"{target}: another writer ({who}) is writing this output; wait for it to finish "
                f"(lock {lock.name})"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise _os_error(exc, target, "take the output lock") from None
        # The previous holder unlinks the lock file before releasing it: if the file we locked
        # is no longer the one at that path, start over on the new one.
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps(owner_record()).encode())
    return fd


@contextlib.contextmanager
def output_lock(path: str | Path) -> Iterator[Path]:
    """Hold the advisory lock of output ``path`` for the block (re-entrant within the process).

    The lock is ``fcntl.flock`` on ``.NAME.lock`` next to ``path``, created if needed and
    holding the holder's pid and host. It is released (and the lock file removed) when the
    block ends, and by the kernel when the process dies, so a killed writer never blocks the
    next one. Taking it also removes leftovers of dead writers (:func:`remove_stale_temps`).

    Raises:
        SambarError: Another process holds the lock (naming its pid), or the lock file cannot
            be created (read-only directory, a parent that is a file).
    """
    path = Path(path)
    if not sys.platform.startswith(("linux", "darwin", "freebsd")):
        yield path  # no flock: rely on the no-replace rename alone
        return
    if os.environ.get("RANK", "0") != "0" and "LOCAL_RANK" in os.environ:
        yield path  # a torchrun job: rank 0 is the one writer of OUT and holds its lock
        return
    _make_parent(path)
    lock = lock_path(path)
    key = str(lock.resolve())
    with _held_guard:
        entry = _held.get(key)
        if entry is not None:
            entry[1] += 1
    if entry is None:
        fd = _acquire(lock, path)
        with _held_guard:
            _held[key] = [fd, 1]
        remove_stale_temps(path)
    try:
        yield path
    finally:
        with _held_guard:
            entry = _held[key]
            entry[1] -= 1
            done = entry[1] == 0
            if done:
                del _held[key]
        if done:
            with contextlib.suppress(OSError):
                os.unlink(lock)  # while still holding it; see _acquire
            os.close(entry[0])


def locks_output(arg: str = "out") -> Callable[[F], F]:
    """Decorate a command so that it holds :func:`output_lock` on its ``arg`` argument throughout.

    One line at a command's entry point: the lock is taken before any work (loading, training),
    so a second writer to the same output is refused at once instead of after it has trained.
    """

    def wrap(fn: F) -> F:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            target = sig.bind_partial(*args, **kwargs).arguments.get(arg)
            if target is None:
                return fn(*args, **kwargs)
            with output_lock(target):
                return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return wrap


# --------------------------------------------------------------------------------------------
# atomic directories and files


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False, what: str = "output") -> Iterator[Path]:
    """Yield a temporary directory that becomes ``path`` when the block exits without error.

    Holds :func:`output_lock` on ``path`` throughout. Without ``overwrite`` the final rename
    refuses a ``path`` that appeared while the block ran (no-replace rename), so another
    writer's result is never replaced.

    Args:
        path: The final directory.
        overwrite: Replace an existing ``path``; without it an existing path is refused.
        what: How error messages call the directory (e.g. "bundle").

    Raises:
        SambarError: ``path`` exists (or appeared meanwhile) and ``overwrite`` is false, is not
            a directory, or cannot be written (permissions, a parent that is a file, full disk).
    """
    path = Path(path)
    with output_lock(path):
        if path.exists() or path.is_symlink():
            if not overwrite:
                raise SambarError(f"{path}: {what} directory already exists (pass --overwrite to replace it)")
            if not path.is_dir():
                raise SambarError(f"{path}: exists and is not a directory")
        _make_parent(path)
        tmp = _tmp_sibling(path, "tmp")
        owner = tmp.parent / (tmp.name + _OWNER_SUFFIX)
        try:
            owner.write_text(json.dumps(owner_record()))
            tmp.mkdir()
        except OSError as exc:
            with contextlib.suppress(OSError):
                owner.unlink()
            raise _os_error(exc, path, f"write the {what}") from None
        try:
            try:
                yield tmp
                fsync_tree(tmp)  # cheap for files the writer already fsynced
                _place(tmp, path, overwrite, what)
                fsync_dir(path.parent)
            except OSError as exc:
                raise _os_error(exc, path, f"write the {what}") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        finally:
            with contextlib.suppress(OSError):
                owner.unlink()


def _place(tmp: Path, path: Path, overwrite: bool, what: str) -> None:
    """Rename the finished ``tmp`` to ``path``: exchange or no-replace, never a blind replace."""
    if overwrite and (path.exists() or path.is_symlink()):
        if _exchange(tmp, path):
            shutil.rmtree(tmp)  # tmp now holds the old content
            return
        old = _tmp_sibling(path, "old")
        os.rename(path, old)
        os.rename(tmp, path)
        shutil.rmtree(old)
        return
    try:
        rename_noreplace(tmp, path)
    except FileExistsError:
        if overwrite:  # appeared between the check and the rename: replace it as asked
            _place(tmp, path, True, what)
            return
        raise SambarError(
            f"{path}: another writer created this {what} while this one was writing; "
            "it was not replaced (pass --overwrite to replace it)"
        ) from None


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace one file atomically (temp file in the same directory, fsync, rename).

    Raises:
        SambarError: The file cannot be written (permissions, full disk, a parent that is a file).
    """
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write (and fsync); it replaces ``path`` when the block succeeds.

    For files written by a streaming writer (``tensorio.write_safetensors``) rather than from
    bytes in memory. On any error the temporary is removed and ``path`` is left as it was.

    Raises:
        SambarError: The file cannot be written (permissions, full disk, a parent that is a file).
    """
    path = Path(path)
    tmp = _tmp_sibling(path, "tmp")
    try:
        yield tmp
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise _os_error(exc, path, "write the file") from None
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace one text file atomically (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))
