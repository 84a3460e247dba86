"""A finetuning method: after every optimizer step, move θ a fraction κ back toward θ*ᵢ₋₁."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from sambar_artifacts.methods import Method
from sambar_artifacts.params import param


@dataclass
class Shrink(Method):
    """θ ← θ − κ (θ − θ*ᵢ₋₁) after each step: a decay toward the stage's starting weights."""

    name: ClassVar[str] = "shrink"
    description: ClassVar[str] = "SFT with a decay of κ toward θ*ᵢ₋₁ after every step"
    kappa: float = param(0.01, "fraction of the drift undone after each step", ge=0, le=1)

    def start(self, model, anchor, prior_importance, task_importance) -> None:
        super().start(model, anchor, prior_importance, task_importance)
        self._anchor = {k: anchor[k].detach().clone() for k in self._params}

    @torch.no_grad()
    def after_step(self) -> None:
        for k, p in self._params.items():
            p.sub_(p - self._anchor[k], alpha=self.kappa)
