"""A stage's task importance Ωᵢ: which loss it is estimated from, its batches, its provenance."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from .. import hardware
from ..estimators import PROVENANCE_NAMES, loss_for
from ..importance import estimate_importance
from ..policies import FrameBatches, PolicyFamily, threads_for
from .config import TrainConfig
from .sampler import importance_batches


def importance_losses(family: PolicyFamily, cfg: TrainConfig, seed_offset: int = 0) -> tuple[Callable[..., torch.Tensor], Callable[..., torch.Tensor | None] | None, str]:
    """What Ωᵢ is estimated from, for ``cfg``: (loss, per-sample loss or None, per-sample method).

    One choice for every process layout. ``seed_offset`` gives each rank its own action samples
    under ``estimator='expected'``.
    """
    loss = loss_for(family, cfg.estimator, seed=cfg.seed + 2_000_003 + seed_offset)
    # Per-sample losses only where a batch couples its samples (batch norm): elsewhere the
    # layer-wise hooks of estimate_importance are exact and far faster.
    per_sample = family.per_sample_loss if family.samples_interact and cfg.estimator == "empirical" else None
    # Where samples interact (or a layer keeps the batch off dim 0, as ACT's transformer does),
    # the layer hooks do not apply: vmap, or one backward per sample, is exact.
    sample_method = "vmap" if family.samples_interact else "hooks"
    return loss, per_sample, sample_method


def task_importance(family: PolicyFamily, model: nn.Module, data: FrameBatches, cfg: TrainConfig, progress: Callable[[int], None] | None = None) -> dict[str, torch.Tensor]:
    """Ωᵢ ← IMPORTANCE(θ*ᵢ₋₁, Dᵢ) with ``cfg.estimator`` (the BC loss by default), model in train mode."""
    model.train()
    with threads_for(model, cfg.threads):
        loss, per_sample, sample_method = importance_losses(family, cfg)
        loss = hardware.with_autocast(loss, cfg.device, cfg.precision)
        if per_sample is not None:
            per_sample = hardware.with_autocast(per_sample, cfg.device, cfg.precision)
        return estimate_importance(model, loss, importance_batches(data, cfg), granularity=cfg.granularity, progress=progress,
                                   per_sample_loss_fn=per_sample, sample_method=sample_method)


def provenance(family: PolicyFamily, cfg: TrainConfig) -> dict[str, Any]:
    """Importance provenance fields for a bundle written by a stage."""
    return {
        "granularity": cfg.granularity,
        "estimator": PROVENANCE_NAMES[cfg.estimator],
        "batch_size": cfg.fisher_batch_size or cfg.batch_size,
        "num_batches": cfg.fisher_batches,
        "loss": family.loss_name,
        "reduction": "mean",
        "seed": cfg.seed,
        "model_mode": "train",
    }
