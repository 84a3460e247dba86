"""Tiny random models and tensors for tests (imported by conftest and test modules)."""

from __future__ import annotations

import torch


def tiny_state_dict(seed: int = 0, hidden: int = 8) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "net.0.weight": torch.randn(hidden, 5, generator=g),
        "net.0.bias": torch.randn(hidden, generator=g),
        "net.2.weight": torch.randn(3, hidden, generator=g),
        "net.2.bias": torch.randn(3, generator=g),
        "norm.running_mean": torch.zeros(hidden),
    }


def tiny_importance(sd: dict[str, torch.Tensor], seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.rand(v.shape, generator=g) for k, v in sd.items() if not k.startswith("norm.")}
