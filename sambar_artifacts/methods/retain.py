"""RETAIN: SFT, then interpolate back toward the stage's starting weights."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..params import param
from .base import Method

if TYPE_CHECKING:
    import torch
    from torch import nn


@dataclass
class Retain(Method):
    """RETAIN: SFT, then θ = (1 − α) θ_start + α θ_ft."""

    name: ClassVar[str] = "retain"
    description: ClassVar[str] = "SFT, then interpolate θ = (1 − α) θ* + α θ_ft"
    alpha: float = param(0.9, "interpolation α toward θ_ft", ge=0, le=1)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._start: dict[str, "torch.Tensor"] = {}

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._start = {k: anchor[k].detach().clone() for k in self._params}

    def finish(self, model: nn.Module) -> None:
        import torch

        with torch.no_grad():
            for k, p in self._params.items():
                p.mul_(self.alpha).add_(self._start[k].to(p.dtype), alpha=1 - self.alpha)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {f"start.{k}": v for k, v in self._start.items()}

    def load_state(self, tensors, scalars) -> None:
        for k in self._start:
            self._start[k].copy_(tensors[f"start.{k}"])
