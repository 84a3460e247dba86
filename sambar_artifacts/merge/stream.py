"""Reading tensors in row chunks, one file handle per read, and giving freed memory back.

Each read opens and closes the file, because a kept-open ``safe_open`` maps the file and every
page it touched stays in the process's RSS until it is closed (a 2 GB input would show as 2 GB).
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import torch
from safetensors import safe_open

from ..tensorio import LazyTensors, TensorSet


# Elements per chunk read from each source: 2 Mi float32 = 8 MiB per buffer. TIES holds about
# ten such buffers, so the working set stays near 100-170 MiB besides the output tensor; smaller
# chunks cost more CPU (a safe_open per read), larger ones more memory.
CHUNK_ELEMS = 1 << 21


def _load_malloc_trim() -> Any:
    try:
        fn = ctypes.CDLL(None).malloc_trim  # glibc; absent on musl/macOS
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_malloc_trim = _load_malloc_trim()


def _release_freed_memory() -> None:
    """Hand freed chunk buffers back to the OS after each tensor.

    Once glibc has seen 16 MiB blocks freed it serves them from its heap instead of mmap, and
    keeps them when they are freed again: a merge would otherwise carry its peak working set of
    chunks (≈ 100-250 MiB at 16 MiB chunks) on top of the tensor being written.
    """
    if _malloc_trim is not None:
        _malloc_trim(0)


def _chunks(shape: tuple[int, ...], chunk_elems: int | None = None) -> list[slice | None]:
    """Row ranges of a tensor to read at a time (``None``: the whole tensor)."""
    chunk_elems = chunk_elems or CHUNK_ELEMS
    numel = math.prod(shape)
    if not shape or numel <= chunk_elems or shape[0] <= 1:
        return [None]
    row = numel // shape[0]
    rows = max(1, chunk_elems // row)
    return [slice(a, min(a + rows, shape[0])) for a in range(0, shape[0], rows)]


def _read(tensors: TensorSet, name: str, rows: slice | None, dtype: torch.dtype | None = torch.float32) -> torch.Tensor:
    """A copy of ``tensors[name][rows]`` (as ``dtype``; ``None`` keeps it).

    Files are opened for this read only: a ``safe_open`` tensor is a view of the file's mapping,
    and pages it touched count in the RSS until the mapping is closed.
    """
    if isinstance(tensors, LazyTensors):
        with safe_open(str(tensors.file_of(name)), framework="pt", device="cpu") as f:
            t = f.get_tensor(name) if rows is None else f.get_slice(name)[rows]
            return t.to(dtype=dtype or t.dtype, copy=True)
    t = tensors[name] if rows is None else tensors[name][rows]
    return t.to(dtype=dtype or t.dtype, copy=True)
