"""Importance: the diagonal empirical Fisher of a demo set (Algorithm 1, eq. 10) and eq. (11).

``estimate_importance`` works with any ``nn.Module`` and any ``loss_fn(model, batch)`` that
returns the mean BC loss of a batch, so it drops into an existing trainer. Everything is
accumulated in float32 whatever the parameters' dtype: squared gradients of a trained policy are
tiny and would underflow in half precision.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from torch import nn

from .errors import TrainingError

Batch = Any  # a tensor, or a dict / tuple / list of tensors with the batch on dim 0
LossFn = Callable[[nn.Module, Batch], torch.Tensor]

GRANULARITIES = ("batch", "sample")

# Per-sample gradients are materialised for a chunk of samples at once; bound that memory.
_SAMPLE_CHUNK_BYTES = 256 << 20


def trainable_parameters(model: nn.Module) -> dict[str, nn.Parameter]:
    """The parameters that receive gradients, keyed like ``model.named_parameters()``."""
    return {k: p for k, p in model.named_parameters() if p.requires_grad}


def _batch_size(batch: Batch) -> int:
    if isinstance(batch, torch.Tensor):
        return batch.shape[0]
    if isinstance(batch, Mapping):
        return _batch_size(next(iter(batch.values())))
    if isinstance(batch, (tuple, list)):
        return _batch_size(batch[0])
    raise TypeError(f"a batch must be a tensor or a dict/tuple of tensors, got {type(batch).__name__}")


def _select(batch: Batch, idx: slice | torch.Tensor) -> Batch:
    if isinstance(batch, torch.Tensor):
        return batch[idx]
    if isinstance(batch, Mapping):
        return {k: _select(v, idx) for k, v in batch.items()}
    if isinstance(batch, (tuple, list)):
        if batch and not any(isinstance(v, (torch.Tensor, Mapping, tuple, list)) for v in batch) and isinstance(idx, slice):
            return type(batch)(batch[idx])  # per-sample items (e.g. instruction strings)
        return type(batch)(_select(v, idx) for v in batch)
    return batch


class _LossModule(nn.Module):
    """Wraps ``loss_fn(model, batch)`` as a module so ``torch.func.functional_call`` can swap its parameters."""

    def __init__(self, model: nn.Module, loss_fn: LossFn):
        super().__init__()
        self.model = model
        self._loss_fn = loss_fn

    def forward(self, batch: Batch) -> torch.Tensor:
        return self._loss_fn(self.model, batch)


def estimate_importance(
    model: nn.Module,
    loss_fn: LossFn,
    batches: Iterable[Batch],
    granularity: str = "batch",
    *,
    progress: Callable[[int], None] | None = None,
    per_sample_loss_fn: Callable[[nn.Module, Batch], torch.Tensor | None] | None = None,
) -> dict[str, torch.Tensor]:
    """Diagonal empirical Fisher of the BC loss, the importance Ω of Algorithm 1.

    Args:
        model: The policy at θ*ᵢ₋₁. Its train/eval mode is used as is (record it).
        loss_fn: ``loss_fn(model, batch)`` returns the mean loss of a batch.
        batches: The N_B minibatches; each a tensor or a dict/tuple of tensors, batch on dim 0.
        granularity: ``"batch"``: the mean over minibatches of the elementwise square of the
            minibatch gradient (Algorithm 1, IMPORTANCE). ``"sample"``: the mean over all samples
            of squared per-sample gradients (eq. 10), computed with ``torch.func`` (vmap over a
            chunk of samples) and falling back to a loop for models vmap cannot handle.
        progress: Called with the number of batches done, for progress bars.
        per_sample_loss_fn: Optional ``fn(model, batch)`` returning the ``(B,)`` per-sample
            losses of one forward pass (LeRobot's ``reduction="none"``), or None where the
            policy cannot. For ``"sample"`` it replaces B forward passes by one forward and B
            backward passes.

    Returns:
        float32 tensors keyed like ``model.named_parameters()``, for the trainable parameters.

    Raises:
        ValueError: Unknown granularity or no batches.
        TrainingError: The loss is not finite.
    """
    if granularity not in GRANULARITIES:
        raise ValueError(f"granularity must be one of {GRANULARITIES}, got {granularity!r}")
    params = trainable_parameters(model)
    if not params:
        raise ValueError("the model has no trainable parameters")
    acc = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in params.items()}
    inputs = list(params.values())
    accs = list(acc.values())
    count = 0
    for i, batch in enumerate(batches):
        if granularity == "batch":
            loss = loss_fn(model, batch)
            _check_finite(loss, i)
            grads = torch.autograd.grad(loss, inputs, allow_unused=True)
            # acc += g ⊙ g for every gradient in one foreach call (the same kernel per tensor,
            # without a Python round trip per parameter: that overhead shows on small policies).
            a_l = [a for a, g in zip(accs, grads) if g is not None]
            g_l = [g if g.dtype == torch.float32 else g.float() for g in grads if g is not None]
            if g_l:
                torch._foreach_addcmul_(a_l, g_l, g_l)
            count += 1
        else:
            losses = per_sample_loss_fn(model, batch) if per_sample_loss_fn is not None else None
            if losses is not None:
                count += _accumulate_from_losses(losses, params, acc, i)
            else:
                count += _accumulate_per_sample(model, loss_fn, batch, params, acc, i)
        if progress is not None:
            progress(i + 1)
    if count == 0:
        raise ValueError("estimate_importance: no batches (the demo set is empty?)")
    for t in acc.values():
        t.div_(count)
    return acc


def _check_finite(loss: torch.Tensor, i: int) -> None:
    # A scalar loss (the usual case) is checked with one conversion instead of three kernels.
    finite = math.isfinite(float(loss.detach())) if loss.numel() == 1 else bool(torch.isfinite(loss.detach()).all())
    if not finite:
        raise TrainingError(f"importance: loss is {float(loss.detach().sum())} on batch {i}; cannot estimate importance")


def _accumulate_from_losses(losses: torch.Tensor, params: dict[str, nn.Parameter], acc: dict[str, torch.Tensor], batch_no: int) -> int:
    """Squared gradients of each per-sample loss of one forward pass (one backward per sample)."""
    if losses.ndim != 1:
        raise TrainingError(f"importance: per-sample losses must have shape (B,), got {tuple(losses.shape)} on batch {batch_no}")
    _check_finite(losses, batch_no)
    inputs = list(params.values())
    accs = list(acc.values())
    n = losses.shape[0]
    for j in range(n):
        grads = torch.autograd.grad(losses[j], inputs, retain_graph=j < n - 1, allow_unused=True)
        a_l = [a for a, g in zip(accs, grads) if g is not None]
        g_l = [g.float() for g in grads if g is not None]
        if any(not bool(torch.isfinite(g).all()) for g in g_l):
            raise TrainingError(f"importance: non-finite per-sample gradient on batch {batch_no}")
        if g_l:
            torch._foreach_addcmul_(a_l, g_l, g_l)
    return n


def _accumulate_per_sample(
    model: nn.Module,
    loss_fn: LossFn,
    batch: Batch,
    params: dict[str, nn.Parameter],
    acc: dict[str, torch.Tensor],
    batch_no: int,
) -> int:
    n = _batch_size(batch)
    numel = sum(p.numel() for p in params.values())
    chunk = max(1, min(n, _SAMPLE_CHUNK_BYTES // max(1, 4 * numel)))
    wrapper = _LossModule(model, loss_fn)
    detached = {f"model.{k}": p.detach() for k, p in params.items()}

    def one(p: dict[str, torch.Tensor], sample: Batch) -> torch.Tensor:
        # vmap strips the batch dim; the loss function expects one.
        single = torch.utils._pytree.tree_map(lambda t: t.unsqueeze(0) if isinstance(t, torch.Tensor) else t, sample)
        return torch.func.functional_call(wrapper, p, (single,), strict=False)

    per_sample_grad = torch.func.vmap(torch.func.grad(one), in_dims=(None, 0), randomness="different")
    for start in range(0, n, chunk):
        part = _select(batch, slice(start, start + chunk))
        try:
            grads = per_sample_grad(detached, part)
        except (RuntimeError, NotImplementedError, ValueError, TypeError):
            # vmap cannot run this model or batch (in-place ops, .item(), non-tensor entries
            # such as a preprocessed batch's "task" strings): one forward per sample instead.
            grads = _loop_per_sample(model, loss_fn, part, params)
        for k in params:
            g = grads[f"model.{k}"].float()
            if not bool(torch.isfinite(g).all()):
                raise TrainingError(f"importance: non-finite per-sample gradient on batch {batch_no}")
            acc[k].add_((g * g).sum(0))
    return n


def _loop_per_sample(model: nn.Module, loss_fn: LossFn, part: Batch, params: dict[str, nn.Parameter]) -> dict[str, torch.Tensor]:
    out: dict[str, list[torch.Tensor]] = {f"model.{k}": [] for k in params}
    for j in range(_batch_size(part)):
        loss = loss_fn(model, _select(part, slice(j, j + 1)))
        grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
        for k, p, g in zip(params, params.values(), grads):
            out[f"model.{k}"].append(torch.zeros_like(p) if g is None else g)
    return {k: torch.stack(v) for k, v in out.items()}


def accumulate_importance(
    prior: Mapping[str, torch.Tensor] | None,
    prior_count: int,
    new: Mapping[str, torch.Tensor],
    new_count: int = 1,
) -> dict[str, torch.Tensor]:
    """The count-weighted running mean of eq. (11): ((m+i−1) Ω̄ᵢ₋₁ + Ωᵢ) / (m+i).

    Args:
        prior: Ω̄ over ``prior_count`` tasks (``None`` or count 0 when there is none).
        prior_count: The number of tasks ``prior`` averages over (m+i−1).
        new: The importance of the new task(s).
        new_count: How many tasks ``new`` averages over (1 for one new task).

    Returns:
        float32 Ω̄ averaging ``prior_count + new_count`` tasks.

    Raises:
        ValueError: Negative counts, or prior and new cover different parameters.
    """
    if prior_count < 0 or new_count < 1:
        raise ValueError(f"counts must be prior_count >= 0 and new_count >= 1, got {prior_count}, {new_count}")
    if prior is None or prior_count == 0:
        return {k: v.detach().float().clone() for k, v in new.items()}
    if set(prior) != set(new):
        only_prior = sorted(set(prior) - set(new))[:3]
        only_new = sorted(set(new) - set(prior))[:3]
        raise ValueError(f"importance keys differ: only in prior {only_prior}, only in new {only_new}")
    total = prior_count + new_count
    out = {}
    for k in new:
        t = prior[k].detach().float() * (prior_count / total)
        t.add_(new[k].detach().float(), alpha=new_count / total)
        out[k] = t
    return out
