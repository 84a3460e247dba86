"""Per-sample squared gradients summed over a batch, layer by layer, from one backward pass.

For a layer's call with input aᵢ and output gradient δᵢ of sample i, the per-sample weight
gradient is a function of (aᵢ, δᵢ) alone, so Σᵢ gᵢ ⊙ gᵢ (eq. 10) needs only what one batched
forward and backward already compute: a forward hook keeps each call's input and output, and
``torch.autograd.grad`` of the loss with respect to those outputs gives the δᵢ (without the
weight gradients, which are not needed). For a Linear layer on 2-D inputs the sum is one matmul,
Σᵢ gᵢ² = (δ²)ᵀ (a²), with no per-sample gradient ever materialised; with a sequence dimension
(transformers) a sample's gradient sums over its positions before squaring, so per-sample
gradients are materialised for a chunk of samples at a time, as for convolutions. Embeddings
sum each sample's rows with one ``index_add_``; norm layers' per-sample gradients are small.

What is checked rather than assumed: a layer is used only if every call saw the batch on dim 0,
and if the autograd graph uses each of its parameters exactly once per recorded call (a
parameter shared with another module, used outside the module's own forward, as
``nn.MultiheadAttention`` does with ``out_proj``, or a layer that was not called, is left to the
caller's fallback). Parameters the loss does not reach get nothing added.

Why not Opacus (``GradSampleModule``, maintained, the same layer-wise idea): its samplers
return per-sample gradients (``einsum("n...i,n...j->nij")`` for Linear), n times the
parameters' memory at once (5.5 GB for a 21M-parameter model at batch 64), where the diagonal
Fisher needs only their sum of squares; and it wraps the model and brings its own validators
and privacy-engine dependencies. BackPACK's ``SumGradSquared`` computes the same quantity but
extends only models built from its supported modules in ``nn.Sequential`` style (no custom
forward), and its last release is 2024.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# (input, output, input version, whether the input was computed in this forward) of each call
# of a module during the recorded forward; None for a call that cannot be used (no positional
# tensor input).
_Call = tuple[torch.Tensor, torch.Tensor, int, bool] | None
# Rows of a Linear layer's batch gradient computed at once (batch Fisher): about 1 MiB, in cache.
_BLOCK_BYTES = 1 << 20
# Batch Fisher: the inputs and output gradients of large Linear layers are kept for up to this
# many bytes, so that one pass over the accumulator adds the squares of several batches.
_DEFER_BYTES = 32 << 20
_Sampler = Callable[[nn.Module, list[tuple[torch.Tensor, torch.Tensor]], int, dict[str, torch.Tensor], float, int], None]


def _graph_uses(loss: torch.Tensor) -> dict[int, int]:
    """How many edges of the autograd graph of ``loss`` lead into each leaf tensor (by id)."""
    uses: dict[int, int] = defaultdict(int)
    fn = loss.grad_fn
    if fn is None:
        return uses
    seen = {fn}
    stack = [fn]
    while stack:
        node = stack.pop()
        for nxt, _ in node.next_functions:
            if nxt is None:
                continue
            var = getattr(nxt, "variable", None)
            if var is not None:  # AccumulateGrad: a leaf
                uses[id(var)] += 1
            if nxt not in seen:
                seen.add(nxt)
                stack.append(nxt)
    return uses


# ---------------------------------------------------------------------------- samplers
# Each adds scale · Σᵢ (Σ_calls gᵢ)² for the module's parameters into acc (keyed by the
# parameter's local name). scale = n²: δ is the gradient of the batch mean, 1/n of a sample's.
def _linear(m: nn.Module, calls: list[tuple[torch.Tensor, torch.Tensor]], n: int, acc: dict[str, torch.Tensor], scale: float, chunk_bytes: int) -> None:
    xs = [x.float().reshape(n, -1, x.shape[-1]) for x, _ in calls]
    gs = [g.float().reshape(n, -1, g.shape[-1]) for _, g in calls]
    if len(calls) == 1 and xs[0].shape[1] == 1:  # one call, no sequence: no per-sample gradient needed
        x, g = xs[0][:, 0], gs[0][:, 0]
        g2 = g * g
        if "weight" in acc:
            acc["weight"].addmm_(g2.t(), x * x, alpha=scale)
        if "bias" in acc:
            acc["bias"].add_(g2.sum(0), alpha=scale)
        return
    if "bias" in acc:
        b = sum(g.sum(1) for g in gs)
        acc["bias"].add_((b * b).sum(0), alpha=scale)
    if "weight" in acc:
        out_f, in_f = m.weight.shape
        k = max(1, chunk_bytes // (4 * out_f * in_f))
        for s in range(0, n, k):
            w = sum(torch.bmm(g[s : s + k].transpose(1, 2), x[s : s + k]) for x, g in zip(xs, gs))
            acc["weight"].add_(torch.einsum("kij,kij->ij", w, w), alpha=scale)


def _conv(m: nn.Module, calls: list[tuple[torch.Tensor, torch.Tensor]], n: int, acc: dict[str, torch.Tensor], scale: float, chunk_bytes: int) -> None:
    one_d = isinstance(m, nn.Conv1d)
    pad = (0,) * len(m.kernel_size) if m.padding == "valid" else m.padding
    ks, st, dil = m.kernel_size, m.stride, m.dilation
    if one_d:  # a 1-D convolution is a 2-D one over a height of 1
        ks, st, dil, pad = (1, ks[0]), (1, st[0]), (1, dil[0]), (0, pad[0])
    groups = m.groups
    o = m.out_channels

    def patches(x: torch.Tensor) -> torch.Tensor:
        x = x.float()
        if one_d:
            x = x.unsqueeze(2)
        p = F.unfold(x, ks, dilation=dil, padding=pad, stride=st)  # (k, C·kh·kw, L)
        return p.view(p.shape[0], groups, -1, p.shape[-1])

    if "bias" in acc:
        b = sum(g.float().reshape(n, o, -1).sum(-1) for _, g in calls)
        acc["bias"].add_((b * b).sum(0), alpha=scale)
    if "weight" in acc:
        wshape = m.weight.shape
        per = 4 * max(m.weight.numel(), calls[0][0][:1].numel() * ks[0] * ks[1])
        k = max(1, chunk_bytes // per)
        for s in range(0, n, k):
            w = None
            for x, g in calls:
                gg = g[s : s + k].float().reshape(-1, groups, o // groups, g[0].numel() // o)
                t = torch.einsum("ngol,ngil->ngoi", gg, patches(x[s : s + k]))
                w = t if w is None else w + t
            w = w.reshape(-1, *wshape)
            acc["weight"].add_(torch.einsum("k...,k...->...", w, w), alpha=scale)


def _embedding(m: nn.Module, calls: list[tuple[torch.Tensor, torch.Tensor]], n: int, acc: dict[str, torch.Tensor], scale: float, chunk_bytes: int) -> None:
    v = m.num_embeddings
    keys, rows = [], []
    for idx, g in calls:
        sample = torch.arange(n, device=idx.device).view(n, *([1] * (idx.dim() - 1))).expand_as(idx)
        keys.append((sample * v + idx).reshape(-1))
        rows.append(g.float().reshape(-1, g.shape[-1]))
    key, row = torch.cat(keys), torch.cat(rows)
    if m.padding_idx is not None:  # the padding row gets no gradient
        keep = key % v != m.padding_idx
        key, row = key[keep], row[keep]
    uniq, inv = torch.unique(key, return_inverse=True)
    per = torch.zeros(uniq.numel(), row.shape[1], dtype=torch.float32, device=row.device).index_add_(0, inv, row)
    acc["weight"].index_add_(0, uniq % v, per * per, alpha=scale)


def _norm_affine(m: nn.Module, calls: list[tuple[torch.Tensor, torch.Tensor]], n: int, acc: dict[str, torch.Tensor], scale: float, chunk_bytes: int) -> None:
    gw = gb = None
    for x, g in calls:
        x, g = x.float(), g.float()
        if isinstance(m, nn.LayerNorm):
            xhat = F.layer_norm(x, m.normalized_shape, None, None, m.eps)
            dims = tuple(range(1, x.dim() - len(m.normalized_shape)))
        else:  # GroupNorm: per channel, over the spatial dims
            xhat = F.group_norm(x, m.num_groups, None, None, m.eps)
            dims = tuple(range(2, x.dim()))
        w = g * xhat
        if dims:  # (a sum over no dims would sum over all of them)
            w, g = w.sum(dims), g.sum(dims)
        gw = w if gw is None else gw + w
        gb = g if gb is None else gb + g
    if "weight" in acc:
        acc["weight"].add_((gw * gw).sum(0), alpha=scale)
    if "bias" in acc:
        acc["bias"].add_((gb * gb).sum(0), alpha=scale)


_SAMPLERS: dict[type, _Sampler] = {
    nn.Linear: _linear,
    nn.Conv1d: _conv,
    nn.Conv2d: _conv,
    nn.Embedding: _embedding,
    nn.LayerNorm: _norm_affine,
    nn.GroupNorm: _norm_affine,
}


def add_squares(acc: dict[str, torch.Tensor], grads: list[tuple[str, torch.Tensor]], fresh: set[str]) -> None:
    """acc[k] += g ⊙ g for each (k, g) in one foreach call; names in ``fresh`` are written (g ⊙ g) and leave the set."""
    a_l, g_l = [], []
    for k, g in grads:
        if k in fresh:
            torch.mul(g, g, out=acc[k])  # bitwise what 0 + g * g gives
            fresh.discard(k)
        else:
            a_l.append(acc[k])
            g_l.append(g)
    if a_l:
        torch._foreach_addcmul_(a_l, g_l, g_l)


def _add_squared_blocks(w_acc: torch.Tensor, batches: list[list[tuple[torch.Tensor, torch.Tensor]]], fresh: bool = False) -> None:
    """w_acc += G_b ⊙ G_b for each batch b in turn, G_b = Σ δᵀa over its (a, δ) pairs, a block of rows at a time.

    Each block of G_b is made and squared in cache, and the block of ``w_acc`` stays in cache
    while every batch's square is added to it, so the accumulator is read and written once
    per call whatever the number of batches. Each element gets the same additions in the same
    order as one call per batch would give it (bitwise the same result). ``fresh``: ``w_acc``
    holds no values yet (``torch.empty``); the first square is written, not added.
    """
    rows = max(1, _BLOCK_BYTES // (4 * w_acc.shape[1]))
    for r in range(0, w_acc.shape[0], rows):
        out = w_acc[r : r + rows]
        for k, pairs in enumerate(batches):
            blk = None
            for x, g in pairs:
                t = g[:, r : r + rows].t() @ x
                blk = t if blk is None else blk.add_(t)
            if fresh and k == 0:
                torch.mul(blk, blk, out=out)
            else:
                out.addcmul_(blk, blk)


def _supported(m: nn.Module) -> bool:
    """An exact supported type (a subclass may change forward) in a configuration the sampler covers."""
    t = type(m)
    if t not in _SAMPLERS:
        return False
    if t in (nn.Conv1d, nn.Conv2d):
        return m.padding_mode == "zeros" and (m.padding == "valid" or not isinstance(m.padding, str))
    if t is nn.Embedding:
        return m.max_norm is None and not m.scale_grad_by_freq and not m.sparse
    return True


class LayerwiseSquares:
    """Hooks on a model's supported layers that turn one forward + backward into Σᵢ gᵢ ⊙ gᵢ.

    Usage per batch: run the forward (the loss) inside :meth:`recording`, then
    :meth:`accumulate`, which backpropagates and returns the parameters it did not cover
    (to be done another way). :meth:`remove` takes the hooks off the model.
    """

    def __init__(self, model: nn.Module, params: dict[str, nn.Parameter], chunk_bytes: int, only_linear_over: int | None = None):
        """Hook the supported layers of ``model`` that hold parameters of ``params``.

        Args:
            only_linear_over: Hook only Linear layers with more weight elements than this (for
                :meth:`accumulate_batch`, where small layers gain nothing from it).
        """
        self._chunk = chunk_bytes
        self._params = params
        name_of = {id(p): k for k, p in params.items()}
        owners: dict[int, int] = defaultdict(int)
        for m in model.modules():
            for p in m._parameters.values():
                if p is not None:
                    owners[id(p)] += 1
        self._layers: dict[nn.Module, dict[str, str]] = {}  # module -> local name -> full name
        for m in model.modules():
            if not _supported(m):
                continue
            if only_linear_over is not None and (type(m) is not nn.Linear or m.weight.numel() <= only_linear_over):
                continue
            mine = {loc: name_of[id(p)] for loc, p in m._parameters.items() if p is not None and id(p) in name_of}
            if mine and all(owners[id(m._parameters[loc])] == 1 for loc in mine):
                self._layers[m] = mine
        self._calls: dict[nn.Module, list[_Call]] = defaultdict(list)
        # accumulate_batch: per Linear layer, the (input, output gradient) pairs of batches not yet added
        self._pending: dict[nn.Module, list[list[tuple[torch.Tensor, torch.Tensor]]]] = defaultdict(list)
        self._pending_bytes = 0
        self._on = False
        self._handles = [m.register_forward_hook(self._hook) for m in self._layers]

    @property
    def hooked(self) -> int:
        """How many layers are hooked."""
        return len(self._layers)

    def _hook(self, m: nn.Module, args: tuple[Any, ...], out: Any) -> Any:
        if not self._on:
            return None
        x = args[0] if args else None
        if not isinstance(out, torch.Tensor):
            self._calls[m].append(None)
        elif out.requires_grad:  # else the call contributes no gradient (no_grad, frozen path)
            if not isinstance(x, torch.Tensor):
                self._calls[m].append(None)
                return None
            self._calls[m].append((x.detach(), out, x._version, x.grad_fn is not None))
            # The rest of the model gets a copy, so that an in-place op after the layer
            # (ReLU(inplace=True)) cannot turn ``out`` into another node of the graph. The copy
            # is one pass over the output, small next to the layer's own work.
            return out.clone()
        return None

    @contextlib.contextmanager
    def recording(self) -> Iterator[None]:
        """Record the supported layers' calls during the forward run inside this block."""
        self._calls = defaultdict(list)
        self._on = True
        try:
            yield
        finally:
            self._on = False

    def accumulate(self, loss: torch.Tensor, n: int, acc: dict[str, torch.Tensor]) -> list[str]:
        """Backpropagate ``loss`` (the mean over ``n`` samples) and add Σᵢ gᵢ ⊙ gᵢ into ``acc``.

        Returns:
            The names of the parameters the loss reaches that were not covered here.
        """
        calls, self._calls = self._calls, defaultdict(list)
        uses = _graph_uses(loss)
        done: set[str] = set()
        layers = []
        for m, local in self._layers.items():
            cs = calls.get(m, [])
            # Every call usable, batch on dim 0, inputs not modified in place since.
            if not cs or any(c is None or c[0].shape[:1] != (n,) or c[1].shape[:1] != (n,) or c[0]._version != c[2] for c in cs):
                continue
            if all(uses.get(id(m._parameters[loc]), 0) == len(cs) for loc in local):
                layers.append((m, local, cs))
                done.update(local.values())
        if layers:
            outs = [out for _, _, cs in layers for _, out, *_ in cs]
            grads = torch.autograd.grad(loss, outs, allow_unused=True)
            it = iter(grads)
            scale = float(n) * float(n)
            for m, local, cs in layers:
                pairs = [(x, g) for (x, *_), g in zip(cs, (next(it) for _ in cs)) if g is not None]
                if pairs:
                    _SAMPLERS[type(m)](m, pairs, n, {loc: acc[full] for loc, full in local.items()}, scale, self._chunk)
        return [k for k, p in self._params.items() if k not in done and uses.get(id(p), 0) > 0]

    def accumulate_batch(self, loss: torch.Tensor, acc: dict[str, torch.Tensor], fresh: set[str]) -> None:
        """Backpropagate ``loss`` and add the square of the batch gradient, g ⊙ g, into ``acc``.

        A Linear layer's gradient G = Σ δᵀa is computed here, ``_BLOCK_BYTES`` of rows at a
        time, and each block squared while it is in cache, so G never reaches memory (backward
        computes only the input gradients for these layers); every other parameter the loss
        reaches gets its gradient from autograd in the same backward pass. The layers' inputs
        and output gradients are kept for up to ``_DEFER_BYTES`` (inputs computed in the
        forward only, never the caller's batch tensors, which it may reuse), so that one pass
        over a weight's accumulator adds the squares of several batches: call :meth:`flush`
        after the last batch. ``fresh``: the names whose accumulators hold no values yet
        (``torch.empty``), which are written instead of added to, and taken out of the set.
        """
        calls, self._calls = self._calls, defaultdict(list)
        uses = _graph_uses(loss)
        layers, done = [], set()
        for m, local in self._layers.items():
            cs = calls.get(m, [])
            if type(m) is not nn.Linear or not cs or any(c is None or c[0]._version != c[2] for c in cs):
                continue
            if all(uses.get(id(m._parameters[loc]), 0) == len(cs) for loc in local):
                layers.append((m, local, cs))
                done.update(local.values())
        others = [k for k, p in self._params.items() if k not in done and uses.get(id(p), 0) > 0]
        outs = [c[1] for _, _, cs in layers for c in cs]
        grads = torch.autograd.grad(loss, outs + [self._params[k] for k in others], allow_unused=True)
        it = iter(grads[: len(outs)])
        for m, local, cs in layers:
            used = [(c, g) for c, g in zip(cs, (next(it) for _ in cs)) if g is not None]
            pairs = [(x.float().reshape(-1, x.shape[-1]), g.float().reshape(-1, g.shape[-1])) for (x, *_), g in used]
            if not pairs:
                continue
            if "bias" in local:
                b = sum(g.sum(0) for _, g in pairs)
                add_squares(acc, [(local["bias"], b)], fresh)
            if "weight" in local:
                if all(c[3] for c, _ in used):  # inputs made in this forward: nobody else changes them
                    self._pending[m].append(pairs)
                    self._pending_bytes += sum(4 * (x.numel() + g.numel()) for x, g in pairs)
                else:
                    name = local["weight"]
                    _add_squared_blocks(acc[name], [pairs], fresh=name in fresh)
                    fresh.discard(name)
        rest = [(k, g if g.dtype == torch.float32 else g.float()) for k, g in zip(others, grads[len(outs):]) if g is not None]
        add_squares(acc, rest, fresh)
        if self._pending_bytes > _DEFER_BYTES:
            self.flush(acc, fresh)

    def flush(self, acc: dict[str, torch.Tensor], fresh: set[str]) -> None:
        """Add the squares of the batches :meth:`accumulate_batch` kept back into ``acc``."""
        pending, self._pending, self._pending_bytes = self._pending, defaultdict(list), 0
        for m, batches in pending.items():
            name = self._layers[m]["weight"]
            _add_squared_blocks(acc[name], batches, fresh=name in fresh)
            fresh.discard(name)

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []
