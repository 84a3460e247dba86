"""Importance: the diagonal empirical Fisher of a demo set (Algorithm 1, eq. 10) and eq. (11).

``estimate_importance`` works with any ``nn.Module`` and any ``loss_fn(model, batch)`` that
returns the mean BC loss of a batch, so it drops into an existing trainer. Everything is
accumulated in float32 whatever the parameters' dtype: squared gradients of a trained policy are
tiny and would underflow in half precision.

Per-sample squares (eq. 10) come from one forward and one backward per batch, layer by layer
(:mod:`._persample`), for the layers policies are made of; parameters elsewhere fall back to
``torch.func`` vmap over the samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from torch import nn
from torch.utils import _pytree as pytree

from ._persample import LayerwiseSquares, add_squares
from .errors import TrainingError

Batch = Any  # a tensor, or a dict / tuple / list of tensors with the batch on dim 0 (other entries pass through)
LossFn = Callable[[nn.Module, Batch], torch.Tensor]

GRANULARITIES = ("batch", "sample")
SAMPLE_METHODS = ("hooks", "vmap")

# Per-sample gradients are materialised for a chunk of samples at once; bound that memory.
_SAMPLE_CHUNK_BYTES = 256 << 20
# Batch Fisher: Linear layers with more weight elements than this are squared block by block.
_BLOCKED_LINEAR_NUMEL = 1 << 18


def trainable_parameters(model: nn.Module) -> dict[str, nn.Parameter]:
    """The parameters that receive gradients, keyed like ``model.named_parameters()``."""
    return {k: p for k, p in model.named_parameters() if p.requires_grad}


def _batch_size(batch: Batch) -> int:
    """The size of dim 0 of the batch's first tensor of at least one dimension."""
    for leaf in pytree.tree_leaves(batch):
        if isinstance(leaf, torch.Tensor) and leaf.dim() > 0:
            return leaf.shape[0]
    raise TypeError(f"a batch must hold at least one tensor with the batch on dim 0, got {type(batch).__name__}")


def _is_batched(leaf: Any, n: int) -> bool:
    return isinstance(leaf, torch.Tensor) and leaf.dim() > 0 and leaf.shape[0] == n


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
    sample_method: str = "hooks",
    per_sample_loss_fn: Callable[[nn.Module, Batch], torch.Tensor | None] | None = None,
) -> dict[str, torch.Tensor]:
    """Diagonal empirical Fisher of the BC loss, the importance Ω of Algorithm 1.

    Args:
        model: The policy at θ*ᵢ₋₁. Its train/eval mode is used as is (record it).
        loss_fn: ``loss_fn(model, batch)`` returns the mean loss of a batch.
        batches: The N_B minibatches; each a tensor or a dict/tuple/list whose tensors have the
            batch on dim 0. Other entries (strings, numbers, tensors whose dim 0 is not the batch
            size) are passed to ``loss_fn`` unchanged.
        granularity: ``"batch"``: the mean over minibatches of the elementwise square of the
            minibatch gradient (Algorithm 1, IMPORTANCE). ``"sample"``: the mean over all samples
            of squared per-sample gradients (eq. 10).
        progress: Called with the number of batches done, for progress bars.
        sample_method: How ``"sample"`` gets per-sample gradients. ``"hooks"`` (default): one
            forward and backward of the whole batch, with the per-sample squares of Linear,
            Conv1d/2d, Embedding, LayerNorm and GroupNorm parameters computed layer by layer
            from their inputs and output gradients, and ``torch.func`` vmap over the samples for
            every other parameter. This assumes what the loss contract says: the batch loss is
            the mean of the samples' losses, samples do not interact (no batch norm in training
            mode). ``"vmap"``: vmap over the samples for every parameter (slow, for checking).
        per_sample_loss_fn: Optional ``fn(model, batch)`` returning the ``(B,)`` per-sample
            losses of one forward pass (LeRobot's ``reduction="none"``), or None where the
            policy cannot. For ``"sample"`` it replaces B forward passes by one forward and B
            backward passes.

    Returns:
        float32 tensors keyed like ``model.named_parameters()``, for the trainable parameters.

    Raises:
        ValueError: Unknown granularity or sample method, or no batches.
        TrainingError: The loss, or the accumulated squared gradients, are not finite.
    """
    if granularity not in GRANULARITIES:
        raise ValueError(f"granularity must be one of {GRANULARITIES}, got {granularity!r}")
    if sample_method not in SAMPLE_METHODS:
        raise ValueError(f"sample_method must be one of {SAMPLE_METHODS}, got {sample_method!r}")
    params = trainable_parameters(model)
    if not params:
        raise ValueError("the model has no trainable parameters")
    if granularity == "batch":
        # Not zeroed: each accumulator's first square is written, which saves a pass over them.
        acc = {k: torch.empty_like(p, dtype=torch.float32) for k, p in params.items()}
        count = batch_fisher_sums(model, loss_fn, batches, params, acc, progress)
    else:
        acc = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in params.items()}
        count = sample_fisher_sums(model, loss_fn, batches, params, acc, progress, sample_method, per_sample_loss_fn)
    if count == 0:
        raise ValueError("estimate_importance: no batches (the demo set is empty?)")
    bad = _divide_and_check(acc, count)
    if bad:
        what = "per-sample gradients" if granularity == "sample" else "gradients"
        raise TrainingError(f"importance: non-finite squared {what} for {bad[:3]}; cannot estimate importance")
    return acc


_FINISH_CHUNK = 1 << 18  # float32 elements (1 MiB) divided and checked while in cache


def _divide_and_check(acc: dict[str, torch.Tensor], count: int) -> list[str]:
    """acc /= count in place and the names of the sums that are not finite, in one pass over memory.

    One finiteness check on the sums (a non-finite gradient anywhere leaves them non-finite):
    the max of each cache-sized chunk right after dividing it (sums of squares are ≥ 0, so NaN
    or Inf shows in the max, and dividing by a positive count keeps it there).
    """
    maxes, owners = [], []
    for k, t in acc.items():
        if not t.numel():
            continue
        # a tensor with a parameter's unusual strides is done whole
        chunks = [t.view(-1)[i : i + _FINISH_CHUNK] for i in range(0, t.numel(), _FINISH_CHUNK)] if t.is_contiguous() else [t]
        for c in chunks:
            c.div_(count)
            maxes.append(c.amax())
            owners.append(k)
    if not maxes or bool(torch.isfinite(torch.stack(maxes)).all()):
        return []
    ok = torch.isfinite(torch.stack(maxes)).tolist()
    return list(dict.fromkeys(k for k, good in zip(owners, ok) if not good))


def batch_fisher_sums(
    model: nn.Module,
    loss_fn: LossFn,
    batches: Iterable[Batch],
    params: dict[str, nn.Parameter],
    acc: dict[str, torch.Tensor],
    progress: Callable[[int], None] | None,
) -> int:
    """acc = Σ g ⊙ g over the batches, from one backward pass each (``torch.autograd.grad``: ``.grad`` is left alone).

    ``acc``'s contents are overwritten (it may come from ``torch.empty``): the first square of
    each tensor is written, and tensors no batch reaches are zeroed at the end.

    Linear layers' gradients are built and squared block by block from their inputs and output
    gradients (:meth:`LayerwiseSquares.accumulate_batch`), so they never go through memory; the
    other parameters' gradients come from the same backward and are squared in one foreach call.
    """
    count = 0
    layerwise = LayerwiseSquares(model, params, _SAMPLE_CHUNK_BYTES, only_linear_over=_BLOCKED_LINEAR_NUMEL)
    names, inputs = list(params), list(params.values())
    fresh = set(names)  # accumulators not written yet (``acc`` comes uninitialised)
    accs = [acc[k] for k in names]
    all_fp32 = all(p.dtype == torch.float32 for p in inputs)
    losses = _LossCheck()
    try:
        for i, batch in enumerate(batches):
            if layerwise.hooked:
                with layerwise.recording():
                    loss = loss_fn(model, batch)
                losses.add(loss)
                layerwise.accumulate_batch(loss, acc, fresh)
            else:  # small layers only: one backward and one foreach call (the hooks' bookkeeping would cost more)
                loss = loss_fn(model, batch)
                losses.add(loss)
                grads = torch.autograd.grad(loss, inputs, allow_unused=True)
                if not fresh and all_fp32 and not any(g is None for g in grads):
                    torch._foreach_addcmul_(accs, grads, grads)  # add_squares' call, without its per-batch lists
                else:
                    add_squares(acc, [(k, g if g.dtype == torch.float32 else g.float()) for k, g in zip(names, grads) if g is not None], fresh)
                # Freed before the next batch's backward, which then gets the same (cached) memory.
                del grads
            count += 1
            if progress is not None:
                progress(i + 1)
        layerwise.flush(acc, fresh)
        losses.check()
    finally:
        layerwise.remove()
    for k in fresh:  # parameters no batch reached
        acc[k].zero_()
    return count


def sample_fisher_sums(
    model: nn.Module,
    loss_fn: LossFn,
    batches: Iterable[Batch],
    params: dict[str, nn.Parameter],
    acc: dict[str, torch.Tensor],
    progress: Callable[[int], None] | None,
    method: str,
    per_sample_loss_fn: Callable[[nn.Module, Batch], torch.Tensor | None] | None = None,
) -> int:
    count = 0
    layerwise = LayerwiseSquares(model, params, _SAMPLE_CHUNK_BYTES) if method == "hooks" else None
    checked = _LossCheck()
    try:
        for i, batch in enumerate(batches):
            # A policy that gives its per-sample losses from one forward (LeRobot's reduction="none").
            losses = per_sample_loss_fn(model, batch) if per_sample_loss_fn is not None else None
            if losses is not None:
                count += _accumulate_from_losses(losses, params, acc, i)
                if progress is not None:
                    progress(i + 1)
                continue
            n = _batch_size(batch)
            rest = params
            if layerwise is not None:
                with layerwise.recording():
                    loss = loss_fn(model, batch)
                checked.add(loss)
                rest = layerwise.accumulate(loss, n, acc)
            if rest:
                _accumulate_vmap(model, loss_fn, batch, n, {k: params[k] for k in rest}, acc)
            count += n
            if progress is not None:
                progress(i + 1)
        checked.check()
    finally:
        if layerwise is not None:
            layerwise.remove()
    return count


class _LossCheck:
    """The batch losses' finiteness, checked every ``EVERY`` batches in one go instead of per batch.

    Reading a loss's value waits for the device to finish the batch (a sync per batch on a
    GPU); stacking the detached losses and testing them together costs one wait per
    ``EVERY`` batches. A bad loss is still reported by its batch number.
    """

    EVERY = 32

    def __init__(self) -> None:
        self._losses: list[torch.Tensor] = []
        self._first = 0  # batch number of self._losses[0]

    def add(self, loss: torch.Tensor) -> None:
        # one op for the usual scalar loss (a non-finite element leaves a sum non-finite)
        self._losses.append(loss.detach() if loss.dim() == 0 else loss.detach().sum())
        if len(self._losses) >= self.EVERY:
            self.check()

    def check(self) -> None:
        """Raise :class:`TrainingError` naming the first batch whose loss was not finite."""
        losses, self._losses = self._losses, []
        first, self._first = self._first, self._first + len(losses)
        if not losses:
            return
        values = torch.stack([x.float() for x in losses])
        if bool(torch.isfinite(values).all()):
            return
        i = int((~torch.isfinite(values)).nonzero()[0, 0])
        raise TrainingError(f"importance: loss is {float(values[i])} on batch {first + i}; cannot estimate importance")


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
        if g_l:  # (a non-finite gradient shows in the sums, checked once at the end)
            torch._foreach_addcmul_(a_l, g_l, g_l)
    return n


def _accumulate_vmap(
    model: nn.Module,
    loss_fn: LossFn,
    batch: Batch,
    n: int,
    params: dict[str, nn.Parameter],
    acc: dict[str, torch.Tensor],
) -> None:
    """acc += Σᵢ gᵢ ⊙ gᵢ for ``params``, per-sample gradients from vmap (a loop where vmap fails).

    Only the batch's tensors whose dim 0 is the batch size are vmapped over; the other leaves
    (strings, floats, unbatched tensors) reach ``loss_fn`` as they are.
    """
    numel = sum(p.numel() for p in params.values())
    chunk = max(1, min(n, _SAMPLE_CHUNK_BYTES // max(1, 4 * numel)))
    wrapper = _LossModule(model, loss_fn)
    detached = {f"model.{k}": p.detach() for k, p in params.items()}
    leaves, spec = pytree.tree_flatten(batch)
    batched = [j for j, x in enumerate(leaves) if _is_batched(x, n)]

    def one(p: dict[str, torch.Tensor], rows: list[torch.Tensor]) -> torch.Tensor:
        # vmap strips the batch dim of the batched leaves; the loss function expects one.
        full = list(leaves)
        for j, r in zip(batched, rows):
            full[j] = r.unsqueeze(0)
        return torch.func.functional_call(wrapper, p, (pytree.tree_unflatten(full, spec),), strict=False)

    per_sample_grad = torch.func.vmap(torch.func.grad(one), in_dims=(None, 0), randomness="different")
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        try:
            grads = per_sample_grad(detached, [leaves[j][sl] for j in batched])
        except (RuntimeError, NotImplementedError, ValueError, TypeError):
            grads = _loop_per_sample(model, loss_fn, leaves, spec, batched, range(n)[sl], params)
        for k in params:
            g = grads[f"model.{k}"].float()
            acc[k].add_(torch.einsum("n...,n...->...", g, g))


def _loop_per_sample(
    model: nn.Module,
    loss_fn: LossFn,
    leaves: list[Any],
    spec: pytree.TreeSpec,
    batched: list[int],
    rows: range,
    params: dict[str, nn.Parameter],
) -> dict[str, torch.Tensor]:
    """Per-sample gradients one sample at a time (for models vmap cannot handle)."""
    out: dict[str, list[torch.Tensor]] = {f"model.{k}": [] for k in params}
    for r in rows:
        full = list(leaves)
        for j in batched:
            full[j] = leaves[j][r : r + 1]
        loss = loss_fn(model, pytree.tree_unflatten(full, spec))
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
