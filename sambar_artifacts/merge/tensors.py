"""The merged weights and importance as lazy tensor sets, computed one tensor at a time on save."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence

import torch

from ..tensorio import TensorInfo, TensorSet
from .config import MergeConfig
from .methods import METHODS
from .methods.base import TensorJob
from .statistics import NEG_TOLERANCE, StatTerm
from .stream import _chunks, _read, _release_freed_memory

class MergedWeights(TensorSet):
    """The merged weights, computed one tensor at a time when :meth:`Bundle.save` asks for them."""

    def __init__(
        self,
        config: MergeConfig,
        inputs: Sequence[TensorSet],
        base: TensorSet | None,
        importances: Sequence[TensorSet | None],
        infos: Mapping[str, TensorInfo],
    ):
        self._config = config
        self._method = METHODS[config.method]()
        self._inputs = list(inputs)
        self._base = base
        self._imps = list(importances)
        self._infos = dict(sorted(infos.items()))
        self.progress: Callable[[int, int], None] | None = None  # called as progress(done, total) per tensor merged
        self._done: set[str] = set()

    def __iter__(self) -> Iterator[str]:
        return iter(self._infos)

    def __len__(self) -> int:
        return len(self._infos)

    def info(self, name: str) -> TensorInfo:
        return self._infos[name]

    def passthrough(self, name: str) -> bool:
        """Whether ``name`` is copied rather than merged (outside ``include``, or not floating point)."""
        return not self._config.includes(name) or not self._infos[name].torch_dtype.is_floating_point

    def __getitem__(self, name: str) -> torch.Tensor:
        info = self._infos[name]
        out = torch.empty(info.shape, dtype=info.torch_dtype)
        if self.passthrough(name):
            src = self._base if self._base is not None else self._inputs[0]
            for rows in _chunks(info.shape):
                part = _read(src, name, rows, dtype=None)
                (out if rows is None else out[rows]).copy_(part)
            del part
            _release_freed_memory()
            self._tick(name)
            return out
        imps = None
        if self._method.uses_importance and all(i is not None and name in i for i in self._imps):
            imps = self._imps
        job = TensorJob(name, info, self._config, self._inputs, self._base, imps)  # type: ignore[arg-type]
        state = self._method.prepare(job)
        for rows in job.chunks():
            xs = job.read_inputs(rows)
            base = job.read_base(rows) if self._base is not None else None
            merged = self._method.combine(job, rows, xs, base, state)
            (out if rows is None else out[rows]).copy_(merged)
        del xs, base, merged
        _release_freed_memory()
        self._tick(name)
        return out

    def _tick(self, name: str) -> None:
        self._done.add(name)
        if self.progress is not None:
            self.progress(len(self._done), len(self._infos))



class MergedImportance(TensorSet):
    """Ω̄ of the union of the inputs' tasks: ``Σ sign·c·Ω̄ / Σ sign·c``, clamped at 0, float32."""

    def __init__(self, terms: Sequence[StatTerm], names: Sequence[str], infos: Mapping[str, TensorInfo]):
        self._terms = [t for t in terms if t.task_count.total > 0]
        self._total = sum(t.sign * t.task_count.total for t in terms)
        self._names = sorted(names)
        self._infos = {n: TensorInfo("F32", infos[n].shape) for n in self._names}
        self.clamped: dict[str, int] = {}  # tensor -> values below 0 set to 0 (last computation)
        self._warned: set[str] = set()

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def info(self, name: str) -> TensorInfo:
        return self._infos[name]

    def __getitem__(self, name: str) -> torch.Tensor:
        info = self._infos[name]
        out = torch.empty(info.shape, dtype=torch.float32)
        clamped = 0
        worst = 0.0
        for rows in _chunks(info.shape):
            # Positive and subtracted terms are summed apart: their difference is the result and
            # their sum the scale rounding errors are relative to.
            pos = neg = None
            for t in self._terms:
                coef = t.task_count.total / self._total
                x = _read(t.bundle.importance, name, rows)  # type: ignore[union-attr]
                if t.sign > 0:
                    pos = x.mul_(coef) if pos is None else pos.add_(x, alpha=coef)
                else:
                    neg = x.mul_(coef) if neg is None else neg.add_(x, alpha=coef)
            assert pos is not None
            dst = out if rows is None else out[rows]
            if neg is None:
                dst.copy_(pos)
                continue
            torch.sub(pos, neg, out=dst)
            if dst.numel() and float(dst.min()) < 0:
                below = dst < 0
                clamped += int(below.sum())
                # pos − neg < −tol·(pos + neg): more than float32 cancellation can explain
                beyond = below & (neg * (1 - NEG_TOLERANCE) > pos * (1 + NEG_TOLERANCE))
                if bool(beyond.any()):
                    rel = (neg[beyond] - pos[beyond]) / (neg[beyond] + pos[beyond])
                    worst = max(worst, float(rel.max()))
                dst.clamp_min_(0.0)
        self.clamped[name] = clamped
        pos = neg = None
        _release_freed_memory()
        if worst > 0 and name not in self._warned:
            self._warned.add(name)
            warnings.warn(
                f"importance {name!r}: inclusion–exclusion left values below 0 by up to {worst:.2g} of their terms "
                "(more than rounding), clamped to 0; was the ancestor's Ω̄ the one the branches started from?",
                stacklevel=2,
            )
        return out
