"""One read of a file: its sha256 and, for a safetensors file, its tensors' values, from the same bytes.

``sambar verify``, ``push`` and ``pull`` read each file of a bundle once through :func:`check_file`
(docs/benchmarks-scale.md measured them reading it two to four times): the chunk just read is
hashed, and the tensors in it are checked, against the header parsed from those same bytes, before
the next chunk is read, so memory stays at one chunk whatever the file's size. The checks use
numpy, not torch: ``verify``, ``push`` and ``pull`` never import torch (about 3.5 s of CPU here,
more than checking a 1 GB bundle takes).
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .bounded import open_regular
from .constants import SAFETENSORS_MAX_HEADER_BYTES
from .errors import BundleError
from .tensor_read import F8_NONFINITE_MASK, FLOAT_DTYPES, ITEMSIZE, TensorInfo, parse_header

CHECK_CHUNK_BYTES = 16 << 20  # bytes per read of check_file: its memory, whatever the file's size
_preadv = getattr(os, "preadv", None)


@dataclass
class FileCheck:
    """What one read of a file found (:func:`check_file`)."""

    sha256: str
    size: int  # bytes read
    # The safetensors header parsed from the bytes read, when the file's values were checked
    # (``None``: not asked, or the bytes hold no valid header, which the header check reports).
    infos: dict[str, TensorInfo] | None = None
    problems: dict[str, str] = field(default_factory=dict)  # tensor name -> what is wrong with its values
    data: bytes | None = None  # the bytes, when the file was small enough to keep (``keep``)


class _ValueCheck:
    """The value checks of one safetensors file, fed its bytes in order, in pieces of any size.

    ``kind`` ``"weights"``: NaN or Inf in floating-point tensors; ``"importance"``: NaN, Inf or
    negative entries in float32 tensors (a tensor of another dtype is left to the dtype check).
    The header is parsed from the bytes fed, so the values checked are those of the bytes hashed.
    """

    def __init__(self, kind: str, size: int, where: str):
        self.kind, self.size, self.where = kind, size, where
        self.head = bytearray()
        self.need = 8  # header bytes wanted before the spans are known
        self.n: int | None = None
        self.spans: list[tuple[int, int, str, str]] | None = None  # (begin, end, name, dtype), file offsets
        self.i = 0
        self.pos = 0
        self.dead = False  # no valid header: nothing to check
        self.infos: dict[str, TensorInfo] | None = None
        self.problems: dict[str, str] = {}
        self.pending = bytearray()  # the start of an element split between two pieces
        self.fn: Callable[[memoryview], None] | None = None
        self.itemsize = 1
        self.bad = False
        self.lo = math.inf

    def feed(self, mv: memoryview) -> None:
        if self.dead:
            return
        while self.spans is None:
            take = min(len(mv), self.need - len(self.head))
            self.head += mv[:take]
            mv = mv[take:]
            if len(self.head) < self.need:
                return
            if self.n is None:
                (n,) = struct.unpack("<Q", self.head[:8])
                if n > SAFETENSORS_MAX_HEADER_BYTES or 8 + n > self.size:
                    self.dead = True
                    return
                self.n, self.need = n, 8 + n
                continue
            try:
                infos, _meta, spans = parse_header(self.where, bytes(self.head[8:]), self.n, self.size)
            except BundleError:
                self.dead = True
                return
            base = self.pos = self.need
            self.infos, self.head = infos, bytearray()
            self.spans = [(base + b, base + e, name, infos[name].dtype) for b, e, name in spans]
            self._start()
        while self.i < len(self.spans):
            _begin, end, _name, _dtype = self.spans[self.i]
            if self.pos >= end:
                self._end()
                self.i += 1
                self._start()
                continue
            if not len(mv):
                return
            take = min(len(mv), end - self.pos)
            self._piece(mv[:take])
            mv = mv[take:]
            self.pos += take

    def finish(self) -> tuple[dict[str, TensorInfo] | None, dict[str, str]]:
        self.feed(memoryview(b""))
        if self.dead or self.spans is None or self.i < len(self.spans):
            return None, {}  # the bytes ended before the tensors did: nothing is claimed about them
        return self.infos, self.problems

    def _start(self) -> None:
        self.fn, self.bad, self.lo = None, False, math.inf
        self.pending.clear()
        if self.spans is None or self.i >= len(self.spans):
            return
        dtype = self.spans[self.i][3]
        self.itemsize = ITEMSIZE[dtype]
        if self.kind == "importance":
            self.fn = self._importance if dtype == "F32" else None
        elif dtype in ("F8_E4M3", "F8_E5M2"):
            self.fn = self._f8(F8_NONFINITE_MASK[dtype])
        elif dtype in FLOAT_DTYPES:
            self.fn = self._weights(dtype)

    def _piece(self, mv: memoryview) -> None:
        if self.fn is None or self.bad:
            return
        size = self.itemsize
        if self.pending:
            take = size - len(self.pending)
            self.pending += mv[:take]
            mv = mv[take:]
            if len(self.pending) < size:
                return
            self.fn(memoryview(self.pending))
            self.pending.clear()
        whole = len(mv) // size * size
        if whole:
            self.fn(mv[:whole])
        if whole < len(mv):
            self.pending += mv[whole:]

    def _weights(self, dtype: str) -> Callable[[memoryview], None]:
        import numpy as np

        if dtype == "BF16":  # numpy has no bfloat16: NaN or Inf is an all-ones exponent (bits 7..14)
            return self._bits(np.uint16, 0x7FFF, 0x7F80)

        ndt = {"F64": np.float64, "F32": np.float32, "F16": np.float16}[dtype]

        def check(mv: memoryview) -> None:
            a = np.frombuffer(mv, dtype=ndt)
            lo, hi = a.min(), a.max()  # NaN propagates, Inf is an extreme
            if not (math.isfinite(float(lo)) and math.isfinite(float(hi))):
                self.bad = True

        return check

    def _f8(self, mask: int) -> Callable[[memoryview], None]:
        import numpy as np

        return self._bits(np.uint8, mask, mask)

    def _bits(self, udt: Any, mask: int, bad_from: int) -> Callable[[memoryview], None]:
        """Bad when ``bits & mask >= bad_from`` for any element (the magnitude's all-ones exponent)."""
        import numpy as np

        def check(mv: memoryview) -> None:
            if int(np.bitwise_and(np.frombuffer(mv, dtype=udt), udt(mask)).max(initial=0)) >= bad_from:
                self.bad = True

        return check

    def _importance(self, mv: memoryview) -> None:
        import numpy as np

        a = np.frombuffer(mv, dtype=np.float32)
        lo, hi = float(a.min()), float(a.max())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            self.bad = True
        else:
            self.lo = min(self.lo, lo)

    def _end(self) -> None:
        name = self.spans[self.i][2] if self.spans is not None else ""
        if self.fn is None:
            return
        if self.bad:
            self.problems[name] = f"{self.kind}: tensor {name!r} has NaN or Inf values"
        elif self.kind == "importance" and self.lo < 0:
            self.problems[name] = f"{self.kind}: tensor {name!r} has negative values (min {self.lo:.3g})"


def check_file(fd: int, kind: str | None = None, where: str = "", *, keep: int = 0,
               sink: Callable[[memoryview], None] | None = None) -> FileCheck:
    """Read the open file ``fd`` once, from its start to its end, and return its sha256 and what its
    values are (see :class:`FileCheck`).

    One pass over the bytes, in chunks of :data:`CHECK_CHUNK_BYTES` (the memory it takes,
    whatever the file's size): each chunk is hashed, and with ``kind`` (``"weights"`` or
    ``"importance"``) the tensors in it are checked as the chunk goes by, against the header
    read from the same bytes. ``sink`` gets every chunk too (a copy written while it is read);
    a file of at most ``keep`` bytes is returned in ``data``. The descriptor's offset is not
    moved (positional reads).

    Raises:
        OSError: The file cannot be read (and whatever ``sink`` raises).
    """
    size = os.fstat(fd).st_size
    values = _ValueCheck(kind, size, where) if kind else None
    h = hashlib.sha256()
    buf = bytearray(min(CHECK_CHUNK_BYTES, size + 1))
    view = memoryview(buf)
    kept: bytearray | None = bytearray() if size <= keep else None
    off = 0
    while True:
        if _preadv is not None:
            k = _preadv(fd, [view], off)
        else:  # pragma: no cover - no preadv (not Linux)
            got = os.pread(fd, len(buf), off)
            k = len(got)
            view[:k] = got
        if not k:
            break
        chunk = view[:k]
        h.update(chunk)
        if values is not None:
            values.feed(chunk)
        if sink is not None:
            sink(chunk)
        if kept is not None:
            kept += chunk
            if len(kept) > keep:
                kept = None
        off += k
    infos, problems = values.finish() if values is not None else (None, {})
    return FileCheck(h.hexdigest(), off, infos, problems, bytes(kept) if kept is not None else None)


def each_in_threads(fns: Sequence[Callable[[], Any]]) -> list[tuple[Any, BaseException | None]]:
    """Call every function of ``fns`` on up to one thread per core (at most 8) and return
    ``(result, None)`` or ``(None, exception)`` for each, in order.

    The file checks spend their time in sha256, ``preadv`` and numpy reductions, which all
    release the GIL, so a bundle's files are checked side by side: a 29 GB pi0.5 bundle is
    read at the speed of several cores rather than one sha256 (about 1 GB/s here)."""
    def call(fn: Callable[[], Any]) -> tuple[Any, BaseException | None]:
        try:
            return fn(), None
        except Exception as exc:  # handed back in order: the caller decides what each failure means
            return None, exc

    workers = min(len(fns), os.cpu_count() or 1, 8)
    if workers <= 1:
        return [call(fn) for fn in fns]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers, thread_name_prefix="sambar-check") as pool:
        return list(pool.map(call, fns))


def check_path(path: str | Path, kind: str | None = None, **kw: Any) -> FileCheck:
    """:func:`check_file` of a regular file named by ``path`` (anything else is refused: see
    :func:`~.bounded.open_regular`)."""
    fd = open_regular(path)
    try:
        return check_file(fd, kind, str(path), **kw)
    finally:
        os.close(fd)
