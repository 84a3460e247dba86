"""Training machinery shared by every stage: config, sampler, checkpoints, the loop."""

from __future__ import annotations

from .checkpoint import checkpoint_path, checkpoint_step, fingerprint_differences
from .config import TrainConfig
from .loop import StageResult, train_stage
from .sampler import Sampler, importance_batches

__all__ = ["Sampler", "StageResult", "TrainConfig", "checkpoint_path", "checkpoint_step", "fingerprint_differences", "importance_batches", "train_stage"]
