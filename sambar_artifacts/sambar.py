"""SAMBAR's method-of-multipliers state and its two training-loop hooks (Algorithm 1).

Per stage i, with θ* = θ*ᵢ₋₁, prior importance Ω̄ = Ω̄ᵢ₋₁ and task importance Ω = Ωᵢ:

    z = (Ω̄ ⊙ θ* + (Ω + ε) ⊙ θ) / (Ω̄ + Ω + ε)            (anchor)
    g = ∇L(θ; b) + u + ρ (θ − z)                        (augment_gradients)
    θ ← AdamW step with g                               (your optimizer)
    u ← u + ρ (θ − z)   with z from before the step     (dual ascent)
    z recomputed from the new θ

Two identities keep the bookkeeping cheap and exact without storing z or the previous θ:

* θ − z = w ⊙ (θ − θ*) with w = Ω̄ / (Ω̄ + Ω + ε), fixed for the stage. We store q = 1 − w =
  (Ω + ε) / (Ω̄ + Ω + ε).
* The dual step uses z from before the step: θᵏ − zᵏ⁻¹ = (θᵏ − θ*) − q ⊙ (θᵏ⁻¹ − θ*). So
  ``augment_gradients`` (θᵏ⁻¹ at hand) adds ∇L + u + ρ w ⊙ (θ − θ*) to the gradient and
  subtracts ρ q ⊙ (θᵏ⁻¹ − θ*) from u; ``dual_update`` (θᵏ at hand) adds ρ (θᵏ − θ*). Both
  terms are drifts from θ*, small numbers, so the split loses no precision worth speaking of.

State beyond the optimizer's: u, θ* and q (q is omitted for ``use_importance=False``, the paper's
"SAMBAR w/o importance", whose anchor is θ* itself), optionally with θ* and q in bfloat16:
exactly 3 fp32 copies of the parameters, nothing else kept between steps. Each hook allocates
transient drift tensors, freed when it returns: a buffer of at most ``_CHUNK`` floats (1 MiB)
used chunk by chunk for the large parameters, and a group's drifts (at most ``_GROUP`` floats)
for the small ones. Every operation on the state is in place.

Cost. Per parameter chunk, ``augment_gradients`` computes s = θ − θ* into the buffer, then
u ← u − ρ q ⊙ s and g ← g + u + ρ s (the updated u already holds −ρ q ⊙ s, so ρ(1 − q) ⊙ s
needs no separate pass): four in-place kernels, s staying in cache between them;
``dual_update`` two more. Chunking changes no element's arithmetic, only which elements a
kernel sees: results are bit-identical to unchunked kernels. Parameters of at most
``_GROUP`` elements are packed into groups handled with one ``torch._foreach_*`` call per
operation, so a small policy costs a handful of calls per step rather than several per tensor.
``fused=True`` runs the large parameters through two ``torch.compile``-generated kernels, one
pass each over θ, θ*, q, u and the gradient; it falls back to the eager
path (with a warning) where compilation is unavailable. Both paths sum the same terms in
different orders, so gradients, θ, u and z agree to float32 rounding, not to the bit.

Note what Algorithm 1 implies for a parameter no earlier task cares about (Ω̄ = 0, w = 0): the
constraint θ = z holds trivially, yet u still accumulates ρ(θᵏ − θᵏ⁻¹), i.e. u = ρ(θ − θ*): a
fixed spring of stiffness ρ toward θ*, not a free parameter. Tests pin this behaviour down.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from .errors import TrainingError

# Parameters with at most this many elements are packed into foreach groups of at most this
# many elements in all (and left to the eager path when ``fused=True``).
_GROUP = 1 << 16
# Larger parameters are processed this many elements at a time (the drift buffer's size).
_CHUNK = 1 << 18


# The fused kernels (``fused=True``): the eager path's arithmetic on flat views, for torch.compile.
def _augment_kernel(p: torch.Tensor, a: torch.Tensor, q: torch.Tensor, u: torch.Tensor, g: torch.Tensor, rho: float) -> None:
    s = p - a
    u.addcmul_(s, q, value=-rho)
    g.add_(u).add_(s, alpha=rho)


def _augment_kernel_plain(p: torch.Tensor, a: torch.Tensor, u: torch.Tensor, g: torch.Tensor, rho: float) -> None:
    g.add_(u).add_(p - a, alpha=rho)


def _dual_kernel(p: torch.Tensor, a: torch.Tensor, u: torch.Tensor, rho: float) -> None:
    u.add_(p - a, alpha=rho)


_KERNELS: dict[str, Callable[..., None]] = {"augment": _augment_kernel, "augment_plain": _augment_kernel_plain, "dual": _dual_kernel}
_COMPILED: dict[str, Callable[..., None]] = {}


def _compiled(name: str) -> Callable[..., None]:
    fn = _COMPILED.get(name)
    if fn is None:
        # One graph for every length (dynamic shapes), so a model compiles each kernel once.
        fn = _COMPILED[name] = torch.compile(_KERNELS[name], dynamic=True, fullgraph=True)
    return fn


def _is_subclass(p: torch.Tensor) -> bool:
    """True for tensor subclasses such as DTensor (FSDP2's sharded parameters): their state is sharded like them."""
    return type(p.detach()) is not torch.Tensor


class Sambar:
    """The SAMBAR constraint for one finetuning stage, as two hooks for any training loop.

    Example:
        >>> sambar = Sambar(model, anchor=theta_star, prior_importance=omega_bar, task_importance=omega)
        >>> for batch in loader:
        ...     loss = loss_fn(model, batch); loss.backward()
        ...     sambar.augment_gradients()   # after backward, before the step
        ...     optimizer.step(); optimizer.zero_grad()
        ...     sambar.dual_update()         # after the step

    Args:
        model: The policy being finetuned; its trainable parameters must all be constrained.
        anchor: θ*ᵢ₋₁ by parameter name (copied).
        prior_importance: Ω̄ᵢ₋₁ by name (ignored when ``use_importance`` is false).
        task_importance: Ωᵢ by name, estimated at θ*ᵢ₋₁ on the new task's demos.
        rho: Penalty ρ > 0 of the augmented Lagrangian; also the dual ascent step.
        eps: Stabilizer ε > 0 in the anchor's denominator.
        use_importance: False gives SAMBAR w/o importance (z = θ*ᵢ₋₁, eqs. 8–9).
        state_dtype: dtype for θ* and q = 1 − w (``torch.bfloat16`` halves their memory on large
            models, at bfloat16 precision of the anchor); u is always float32.
        fused: Opt-in: update the large float32 parameters with ``torch.compile``-fused kernels
            (fewer memory passes, no full-size scratch buffer; the first step compiles, tens of
            seconds on a CPU). Falls back to the eager path, with a warning, where compilation
            is unavailable or fails.

    Raises:
        TrainingError: ρ or ε not positive, or names/shapes that do not match the model.
    """

    def __init__(
        self,
        model: nn.Module,
        anchor: Mapping[str, torch.Tensor],
        prior_importance: Mapping[str, torch.Tensor] | None,
        task_importance: Mapping[str, torch.Tensor] | None,
        rho: float = 0.02,
        eps: float = 1e-8,
        use_importance: bool = True,
        state_dtype: torch.dtype = torch.float32,
        fused: bool = False,
    ):
        if not rho > 0:
            raise TrainingError(f"--rho must be > 0, got {rho}")
        if not eps > 0:
            raise TrainingError(f"--eps must be > 0, got {eps}")
        self.rho = float(rho)
        self.eps = float(eps)
        self.use_importance = bool(use_importance)
        self._params: dict[str, nn.Parameter] = {k: p for k, p in model.named_parameters() if p.requires_grad}
        missing = [k for k in self._params if k not in anchor]
        if missing:
            raise TrainingError(f"Sambar: no anchor for trainable parameters {missing[:3]}")
        self._anchor = {k: anchor[k].detach().to(state_dtype).clone() for k in self._params}
        self._q: dict[str, torch.Tensor] | None = None
        if self.use_importance:
            if prior_importance is None or task_importance is None:
                raise TrainingError("Sambar: use_importance needs prior_importance and task_importance")
            self._q = {}
            for k, p in self._params.items():
                if k not in prior_importance or k not in task_importance:
                    raise TrainingError(f"Sambar: no importance for trainable parameter {k!r}")
                prior = prior_importance[k].detach().float()
                task = task_importance[k].detach().float()
                if prior.shape != p.shape or task.shape != p.shape:
                    raise TrainingError(f"Sambar: importance for {k!r} has shape {list(prior.shape)}/{list(task.shape)}, parameter has {list(p.shape)}")
                # (Ω + ε) / (Ω̄ + Ω + ε) with one temporary instead of three (the same roundings).
                q = torch.add(task, self.eps)
                den = torch.add(prior, task)
                q.div_(den.add_(self.eps))
                del den
                self._q[k] = q.to(state_dtype)
        self._u = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in self._params.items()}  # u ← 0
        self.fused = bool(fused)
        self._plan()
        self._pending = False
        self.steps = 0

    def _plan(self) -> None:
        """Sort the parameters into foreach groups, fused ones and the rest; size the drift buffer.

        Groups are lists of ``(name, offset)`` (the parameter's place in the group's elements); a
        float32 parameter of at most ``_GROUP`` elements goes into one, whose drifts are computed
        by one ``torch._foreach_sub`` into transient tensors. With ``fused``, the other contiguous float32 parameters (with contiguous state) are
        fused; everything else is handled ``_CHUNK`` elements at a time.
        """
        self._device = next(iter(self._params.values())).device if self._params else torch.device("cpu")
        small, self._fusable, self._whole = [], set(), []
        for k, p in self._params.items():
            # A tensor subclass (an FSDP2 DTensor shard) stays out of the plain foreach groups.
            if p.dtype == torch.float32 and 0 < p.numel() <= _GROUP and p.device == self._device and not _is_subclass(p):
                small.append(k)
                continue
            self._whole.append(k)
            states = [p, self._u[k], self._anchor[k]] + ([self._q[k]] if self._q is not None else [])
            if self.fused and not _is_subclass(p) and p.dtype == torch.float32 and p.numel() > 1 and all(t.is_contiguous() for t in states):
                self._fusable.add(k)
        self._groups: list[list[tuple[str, int]]] = []
        used = _GROUP
        for k in small:
            n = self._params[k].numel()
            if used + n > _GROUP:
                self._groups.append([])
                used = 0
            self._groups[-1].append((k, used))
            used += n
        self._buffer_numel = max((min(_CHUNK, self._params[k].numel()) for k in self._whole if k not in self._fusable), default=0)

    def _buffer(self) -> torch.Tensor:
        """A fresh drift buffer for one hook call (transient: freed when the call returns)."""
        return torch.empty(self._buffer_numel, dtype=torch.float32, device=self._device)

    def _chunks(self, k: str, *tensors: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
        """Flat views of ``tensors`` (shaped like parameter ``k``), ``_CHUNK`` elements at a time."""
        flat = [t.reshape(-1) for t in tensors]  # views: parameters and state are contiguous
        n = flat[0].numel()
        return [tuple(f[i : i + _CHUNK] for f in flat) for i in range(0, n, _CHUNK)]

    def _unfuse(self, exc: BaseException) -> None:
        """Give up on the fused kernels for good (the eager path gives the same results to rounding)."""
        warnings.warn(f"Sambar(fused=True): torch.compile is unavailable or failed ({type(exc).__name__}: {exc}); using the eager path", RuntimeWarning, stacklevel=3)
        self.fused = False
        self._plan()

    def _run_fused(self, name: str, k: str, *tensors: torch.Tensor) -> bool:
        """One fused kernel on parameter ``k``'s flat views; False (nothing changed) if it cannot run."""
        if not self.fused or k not in self._fusable:
            return False
        try:
            _compiled(name)(*(t.view(-1) for t in tensors), self.rho)
        except Exception as exc:  # noqa: BLE001 -- any compile failure: fall back (before any write)
            self._unfuse(exc)
            return False
        return True

    # ------------------------------------------------------------------ hooks
    def _drift(self, k: str, p: torch.Tensor) -> torch.Tensor:
        """θ − θ*, a fresh float32 tensor (for inspection; the hooks use the chunked buffer)."""
        return torch.sub(p.detach().float(), self._anchor[k].float())

    @staticmethod
    def _contiguous(*tensors: torch.Tensor) -> bool:
        # DTensor shards (FSDP2) take the whole-tensor path: their flat views cannot be chunked.
        return all(t.is_contiguous() and not _is_subclass(t) for t in tensors)

    @torch.no_grad()
    def augment_gradients(self) -> None:
        """Add u + ρ(θ − z) to every constrained gradient (call after backward, before the step)."""
        if self._pending:
            raise RuntimeError("Sambar.augment_gradients called twice without dual_update() after the optimizer step")
        rho = self.rho
        for p in self._params.values():
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        buf = self._buffer()
        rest: list[str] = []
        for group in self._groups:
            if any(self._params[k].grad.dtype != torch.float32 for k, _ in group):
                rest.extend(k for k, _ in group)
                continue
            ps = [self._params[k] for k, _ in group]
            us = [self._u[k] for k, _ in group]
            gs = [p.grad for p in ps]
            ds = torch._foreach_sub(ps, [self._anchor[k] for k, _ in group])  # s = θ − θ*, transient (≤ _GROUP floats)
            if self._q is not None:
                torch._foreach_addcmul_(us, ds, [self._q[k] for k, _ in group], value=-rho)  # first half of u += ρ(θᵏ − zᵏ⁻¹)
            torch._foreach_add_(gs, us)
            torch._foreach_add_(gs, ds, alpha=rho)  # g + u − ρqs + ρs = g + u + ρ(θ − z)
        for k in rest + self._whole:
            p = self._params[k]
            u = self._u[k]
            if p.grad.dtype == torch.float32 and p.grad.is_contiguous():
                done = self._run_fused("augment", k, p.detach(), self._anchor[k], self._q[k], u, p.grad) if self._q is not None else \
                    self._run_fused("augment_plain", k, p.detach(), self._anchor[k], u, p.grad)
                if done:
                    continue
            q = self._q[k] if self._q is not None else None
            g = p.grad if p.grad.dtype == torch.float32 else p.grad.float()
            state = [p.detach(), self._anchor[k], u, g] + ([q] if q is not None else [])
            if not self._contiguous(*state):  # rare (a strided parameter): one whole-tensor pass, fresh drift
                s = self._drift(k, p)
                if q is not None:
                    u.addcmul_(s, q, value=-rho)
                g.add_(u).add_(s, alpha=rho)
            else:
                for c in self._chunks(k, *state):
                    pc, ac, uc, gc = c[:4]
                    sc = torch.sub(pc, ac, out=buf[: pc.numel()])  # s = θ − θ*, in cache for the next three
                    if q is not None:
                        uc.addcmul_(sc, c[4], value=-rho)  # first half of u += ρ(θᵏ − zᵏ⁻¹)
                    gc.add_(uc).add_(sc, alpha=rho)  # ρ(θ − z) = ρ(1 − q)(θ − θ*) = ρs − ρqs, the latter now in u
            if g is not p.grad:
                p.grad.copy_(g)
        self._pending = True

    @torch.no_grad()
    def dual_update(self) -> None:
        """Dual ascent u ← u + ρ(θ − z), with z from before the step (call after the optimizer step)."""
        if not self._pending:
            raise RuntimeError("Sambar.dual_update called without augment_gradients() before the optimizer step")
        rho = self.rho
        buf = self._buffer()
        for group in self._groups:
            ds = torch._foreach_sub([self._params[k] for k, _ in group], [self._anchor[k] for k, _ in group])
            torch._foreach_add_([self._u[k] for k, _ in group], ds, alpha=rho)
            del ds
        for k in self._whole:
            p = self._params[k]
            if self._run_fused("dual", k, p.detach(), self._anchor[k], self._u[k]):
                continue
            if not self._contiguous(p.detach(), self._anchor[k], self._u[k]):
                self._u[k].add_(self._drift(k, p), alpha=rho)
                continue
            for pc, ac, uc in self._chunks(k, p.detach(), self._anchor[k], self._u[k]):
                uc.add_(torch.sub(pc, ac, out=buf[: pc.numel()]), alpha=rho)
        self._pending = False
        self.steps += 1

    # ------------------------------------------------------------------ inspection
    def _violation(self, k: str, p: torch.Tensor) -> torch.Tensor:
        """θ − z = (1 − q)(θ − θ*), a fresh tensor."""
        s = self._drift(k, p)
        return s.clone() if self._q is None else s - s * self._q[k]

    @property
    def u(self) -> dict[str, torch.Tensor]:
        """The dual variables u (copies; read between steps, after :meth:`dual_update`)."""
        return {k: v.clone() for k, v in self._u.items()}

    @property
    def z(self) -> dict[str, torch.Tensor]:
        """The anchor z at the current θ (fresh tensors)."""
        return {k: p.detach().float() - self._violation(k, p) for k, p in self._params.items()}

    @property
    def w(self) -> dict[str, torch.Tensor] | None:
        """w = Ω̄ / (Ω̄ + Ω + ε), or ``None`` without importance (w = 1)."""
        return None if self._q is None else {k: 1 - v.float() for k, v in self._q.items()}

    @torch.no_grad()
    def metrics(self) -> dict[str, float]:
        """‖θ − z‖ (constraint violation), ‖u‖ and ‖θ − θ*‖ over all constrained parameters."""
        viol = drift = unorm = 0.0
        for k, p in self._params.items():
            viol += float(self._violation(k, p).square().sum())
            drift += float(self._drift(k, p).square().sum())
            unorm += float(self._u[k].square().sum())
        return {"violation": viol**0.5, "u_norm": unorm**0.5, "drift": drift**0.5}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit-identically: tensors by name plus hyperparameters."""
        if self._pending:
            raise RuntimeError("Sambar.state_dict: call dual_update() first (mid-step state)")
        out: dict[str, Any] = {"rho": self.rho, "eps": self.eps, "use_importance": self.use_importance, "steps": self.steps}
        tensors = {f"u.{k}": t for k, t in self._u.items()}
        tensors.update({f"anchor.{k}": t for k, t in self._anchor.items()})
        if self._q is not None:
            tensors.update({f"q.{k}": t for k, t in self._q.items()})
        out["tensors"] = tensors
        return out

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` output (same model, same parameter names)."""
        if state["use_importance"] != self.use_importance:
            raise TrainingError("Sambar.load_state_dict: saved use_importance differs")
        self.rho, self.eps, self.steps = float(state["rho"]), float(state["eps"]), int(state["steps"])
        t = state["tensors"]
        for k in self._params:
            self._u[k].copy_(t[f"u.{k}"])
            self._anchor[k].copy_(t[f"anchor.{k}"])
            if self._q is not None:
                self._q[k].copy_(t[f"q.{k}"])
        self._pending = False
