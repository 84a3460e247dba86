"""LoRA through ``peft`` (the paper's LoRA baseline; peft is the well-kept implementation)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from ..errors import TrainingError
from ..params import param
from .base import Method

if TYPE_CHECKING:
    from torch import nn


@dataclass
class LoRA(Method):
    """LoRA: adapters on every Linear layer, only they train, merged at the end.

    The merged bundle keeps the original architecture and tensor names, so a LoRA stage can be
    followed by any other method (or another LoRA stage, with fresh adapters).
    """

    name: ClassVar[str] = "lora"
    description: ClassVar[str] = "low-rank adapters (peft) on every Linear layer, merged back after training"
    rank: int = param(8, "adapter rank r", ge=1)
    lora_alpha: float = param(16.0, "adapter scaling α (the update is scaled by α/r)", gt=0)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._peft: "nn.Module | None" = None

    def prepare(self, model: nn.Module) -> nn.Module:
        from peft import LoraConfig, get_peft_model  # heavy import; only LoRA stages pay it
        from torch import nn

        targets = [n for n, mod in model.named_modules() if isinstance(mod, nn.Linear)]
        if not targets:
            raise TrainingError("lora: the policy has no Linear layers to adapt")
        cfg = LoraConfig(r=self.rank, lora_alpha=self.lora_alpha, target_modules=targets, lora_dropout=0.0, bias="none")
        self._peft = get_peft_model(model, cfg)
        return self._peft

    def finish(self, model: nn.Module) -> nn.Module:
        merged = (self._peft or model).merge_and_unload()
        for p in merged.parameters():
            p.requires_grad_(True)
        return merged
