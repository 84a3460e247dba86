"""A stage's optimization hyperparameters, frozen and validated (all recorded in the bundle)."""

from __future__ import annotations

import math
from dataclasses import dataclass


from .. import hardware
from ..errors import TrainingError


@dataclass(frozen=True)
class TrainConfig:
    """Optimization hyperparameters of a stage (all recorded in the bundle).

    Attributes:
        steps: Optimizer steps K.
        batch_size: Minibatch size.
        lr: AdamW learning rate η.
        weight_decay: AdamW decoupled weight decay (0 by default: decay toward zero is itself
            a form of forgetting).
        seed: Seeds minibatch sampling (training and importance streams are separate).
        grad_clip: Clip the (augmented) gradient norm; ``None`` for no clipping.
        fisher_batches: N_B, minibatches for the importance estimate.
        fisher_batch_size: Their size (default: ``batch_size``).
        granularity: ``batch`` (Algorithm 1) or ``sample`` (eq. 10).
        estimator: ``empirical`` (Algorithm 1: the demonstrated actions) or ``expected`` (the
            policy's own sampled actions); see :mod:`sambar_artifacts.estimators`.
        checkpoint_every: Save a resumable checkpoint every N steps (0: never).
        log_every: Metrics line every N steps.
        threads: torch intra-op threads while training; ``None`` picks 1 for small models
            (under 2M parameters, where threading overhead outweighs the work) and the torch
            default otherwise. Fixed per run, so results are reproducible.
    """

    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.0
    seed: int = 0
    grad_clip: float | None = None
    fisher_batches: int = 50
    fisher_batch_size: int | None = None
    granularity: str = "batch"
    estimator: str = "empirical"
    checkpoint_every: int = 0
    log_every: int = 50
    threads: int | None = None
    device: str = "cpu"
    precision: str = "fp32"
    grad_accum: int = 1
    num_workers: int = 0

    def __post_init__(self) -> None:
        # device / precision / grad_accum / num_workers: see sambar_artifacts.hardware.
        hardware.check_device_spec(self.device)
        hardware.check_precision(self.precision)
        if self.grad_accum < 1:
            raise TrainingError(f"grad_accum must be >= 1, got {self.grad_accum}")
        if self.num_workers < 0:
            raise TrainingError(f"num_workers must be >= 0, got {self.num_workers}")
        for name in ("steps", "batch_size", "fisher_batches"):
            if getattr(self, name) < 1:
                raise TrainingError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainingError(f"--lr must be a finite number > 0, got {self.lr}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise TrainingError(f"--weight-decay must be a finite number >= 0, got {self.weight_decay}")
        if self.grad_clip is not None and not (self.grad_clip > 0 and math.isfinite(self.grad_clip)):
            raise TrainingError(f"--grad-clip must be a finite number > 0 (or absent for no clipping), got {self.grad_clip}")
        if self.granularity not in ("batch", "sample"):
            raise TrainingError(f"--granularity must be 'batch' or 'sample', got {self.granularity!r}")
        from ..estimators import check_estimator

        check_estimator(self.estimator)
        if self.checkpoint_every < 0:
            raise TrainingError("--checkpoint-every must be >= 0")
