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
"SAMBAR w/o importance", whose anchor is θ* itself), optionally with θ* and q in bfloat16; plus
one scratch buffer the size of the largest parameter. Every operation is in place.

Note what Algorithm 1 implies for a parameter no earlier task cares about (Ω̄ = 0, w = 0): the
constraint θ = z holds trivially, yet u still accumulates ρ(θᵏ − θᵏ⁻¹), i.e. u = ρ(θ − θ*): a
fixed spring of stiffness ρ toward θ*, not a free parameter. Tests pin this behaviour down.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from .errors import TrainingError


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
                self._q[k] = ((task + self.eps) / (prior + task + self.eps)).to(state_dtype)
        self._u = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in self._params.items()}  # u ← 0
        # One scratch buffer the size of the largest parameter, not one per tensor.
        self._scratch = torch.empty(max((p.numel() for p in self._params.values()), default=0), dtype=torch.float32,
                                    device=next(iter(self._params.values())).device if self._params else "cpu")
        self._pending = False
        self.steps = 0

    # ------------------------------------------------------------------ hooks
    def _drift(self, k: str, p: torch.Tensor) -> torch.Tensor:
        """θ − θ* in the shared scratch buffer (valid until the next call)."""
        s = self._scratch[: p.numel()].view(p.shape)
        return torch.sub(p.detach(), self._anchor[k], out=s)

    @torch.no_grad()
    def augment_gradients(self) -> None:
        """Add u + ρ(θ − z) to every constrained gradient (call after backward, before the step)."""
        if self._pending:
            raise RuntimeError("Sambar.augment_gradients called twice without dual_update() after the optimizer step")
        rho = self.rho
        for k, p in self._params.items():
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            g = p.grad if p.grad.dtype == torch.float32 else p.grad.float()
            s = self._drift(k, p)
            u = self._u[k]
            g.add_(u).add_(s, alpha=rho)
            if self._q is not None:
                q = self._q[k]
                g.addcmul_(s, q, value=-rho)  # ρ(θ − z) = ρ(1 − q)(θ − θ*)
                u.addcmul_(s, q, value=-rho)  # first half of u += ρ(θᵏ − zᵏ⁻¹)
            if g is not p.grad:
                p.grad.copy_(g)
        self._pending = True

    @torch.no_grad()
    def dual_update(self) -> None:
        """Dual ascent u ← u + ρ(θ − z), with z from before the step (call after the optimizer step)."""
        if not self._pending:
            raise RuntimeError("Sambar.dual_update called without augment_gradients() before the optimizer step")
        rho = self.rho
        for k, p in self._params.items():
            self._u[k].add_(self._drift(k, p), alpha=rho)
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
