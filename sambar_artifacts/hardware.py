"""Where and in what precision training and importance run: devices, autocast, parallel batch gathering.

* :func:`resolve_device` turns ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` into a ``torch.device``,
  refusing one this machine does not have (one line naming the argument).
* :func:`autocast` is the forward/backward context of a precision: ``fp32`` runs as is, ``bf16``
  runs the forward under ``torch.autocast`` with bfloat16. Parameters, their gradients,
  optimizer state and the importance accumulators stay float32 (autocast casts per op), so Ω is
  accumulated in fp32 whatever the precision.
* :func:`gather_parallel` builds one minibatch from several index chunks in worker threads
  (``num_workers``), in a fixed order, so the result is the same as gathering it at once.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch

from .constants import PRECISIONS
from .errors import TrainingError

_DEVICE_RE = re.compile(r"^(cpu|mps|cuda)(:\d+)?$")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`.

    Raises:
        TrainingError: Any other value.
    """
    if precision not in PRECISIONS:
        raise TrainingError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def check_device_spec(device: str) -> str:
    """``device`` if it is spelled ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` (availability is not checked).

    Raises:
        TrainingError: Another spelling.
    """
    if not isinstance(device, str) or not _DEVICE_RE.match(device) or (device.startswith(("cpu:", "mps:"))):
        raise TrainingError(f"device must be cpu, cuda, cuda:N or mps, got {device!r}")
    return device


def resolve_device(device: str) -> torch.device:
    """The ``torch.device`` for ``device``, checked against this machine.

    Raises:
        TrainingError: A bad spelling, or a device that is not available here.
    """
    check_device_spec(device)
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise TrainingError(f"device {device!r}: CUDA is not available on this machine (torch {torch.__version__}, built for CUDA {torch.version.cuda})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise TrainingError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise TrainingError(f"device {device!r}: MPS is not available on this machine")
    return dev


def autocast(device: torch.device | str, precision: str) -> contextlib.AbstractContextManager:
    """The context a forward pass runs in for ``precision`` (``bf16``: autocast to bfloat16)."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    dev = torch.device(device)
    return torch.autocast(device_type=dev.type, dtype=torch.bfloat16)


def with_autocast(loss_fn: Callable[..., torch.Tensor], device: torch.device | str, precision: str) -> Callable[..., torch.Tensor]:
    """``loss_fn`` run under :func:`autocast`, its result as float32 (so backward starts in fp32)."""
    if precision == "fp32":
        return loss_fn

    def wrapped(*args: Any, **kwargs: Any) -> torch.Tensor:
        with autocast(device, precision):
            out = loss_fn(*args, **kwargs)
        return out.float() if isinstance(out, torch.Tensor) else out

    return wrapped


def gather_parallel(data: Any, idx: torch.Tensor, num_workers: int, pool: ThreadPoolExecutor | None = None) -> dict[str, torch.Tensor]:
    """``data[idx]`` built from ``num_workers`` chunks of ``idx`` in threads, concatenated in order.

    Deterministic: the chunks are the same whatever the scheduling, and concatenated in index
    order. With ``num_workers <= 1`` (or a tiny batch) it is ``data[idx]``.
    """
    if num_workers <= 1 or len(idx) < 2 * num_workers:
        return data[idx]
    chunks = list(torch.tensor_split(idx, num_workers))
    own = pool is None
    pool = pool or ThreadPoolExecutor(num_workers, thread_name_prefix="sambar-gather")
    try:
        parts = list(pool.map(data.__getitem__, chunks))
    finally:
        if own:
            pool.shutdown()
    first = parts[0]
    return {k: torch.cat([p[k] for p in parts]) for k in first}


def to_device(tensors: Mapping[str, torch.Tensor] | None, device: torch.device | str) -> dict[str, torch.Tensor] | None:
    """A copy of a tensor dict on ``device`` (``None`` stays ``None``)."""
    if tensors is None:
        return None
    return {k: v.to(device) for k, v in tensors.items()}


def to_cpu(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached CPU copies (for saving: bundles are written from host memory)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in tensors.items()}


@contextlib.contextmanager
def pool_for(num_workers: int) -> Iterator[ThreadPoolExecutor | None]:
    """A thread pool for :func:`gather_parallel` for a block (``None`` for ``num_workers <= 1``)."""
    if num_workers <= 1:
        yield None
        return
    pool = ThreadPoolExecutor(num_workers, thread_name_prefix="sambar-gather")
    try:
        yield pool
    finally:
        pool.shutdown()


__all__ = [
    "PRECISIONS", "autocast", "check_device_spec", "check_precision", "gather_parallel", "pool_for",
    "resolve_device", "to_cpu", "to_device", "with_autocast",
]
