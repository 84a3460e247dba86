"""Fixed quadratic penalties toward θ*ᵢ₋₁: L2 and EWC."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import TrainingError
from ..params import param
from .base import Method

if TYPE_CHECKING:
    import torch


@dataclass
class _FixedPenalty(Method):
    """λ Σ F (θ − θ*)²; gradient 2λ F (θ − θ*) added after backward."""

    lam: float = param(0.02, "penalty weight λ", gt=0)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._anchor: dict[str, "torch.Tensor"] = {}
        self._f: dict[str, "torch.Tensor"] | None = None

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._anchor = {k: anchor[k].detach().float().clone() for k in self._params}

    def augment_gradients(self) -> None:
        import torch

        with torch.no_grad():
            for k, p in self._params.items():
                d = p.detach().float() - self._anchor[k]
                if self._f is not None:
                    d.mul_(self._f[k])
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                p.grad.add_(d.to(p.grad.dtype), alpha=2 * self.lam)

    def metrics(self) -> dict[str, float]:
        drift = sum(float((p.detach().float() - self._anchor[k]).square().sum()) for k, p in self._params.items())
        return {"drift": drift**0.5}


@dataclass
class L2(_FixedPenalty):
    name: ClassVar[str] = "l2"
    description: ClassVar[str] = "fixed penalty λ‖θ − θ*ᵢ₋₁‖²"


@dataclass
class EWC(_FixedPenalty):
    """EWC's penalty with F = Ω̄ᵢ₋₁ by default: the Fisher of the tasks to protect, which the
    bundle carries. ``fisher="task"`` uses the stage-start Fisher of the current data instead
    (what the paper's wording, "estimated at the start of each stage", suggests)."""

    name: ClassVar[str] = "ewc"
    needs_importance: ClassVar[bool] = True
    description: ClassVar[str] = "fixed penalty λ Σ F (θ − θ*ᵢ₋₁)², F = Ω̄ (or the stage-start Fisher)"
    fisher: str = param("prior", "F from the bundle's Ω̄ ('prior') or the stage-start Fisher ('task')", choices=("prior", "task"), flag="ewc-fisher")

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        source = prior_importance if self.fisher == "prior" else task_importance
        if source is None:
            raise TrainingError("ewc needs importance (make one with `sambar fisher` or `sambar pretrain`)")
        self._f = {k: source[k].detach().float() for k in self._params}
