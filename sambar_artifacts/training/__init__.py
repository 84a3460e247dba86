"""Training machinery shared by every stage: config, sampler, checkpoints, the process layout, the loop.

Names resolve lazily: :class:`TrainConfig` (and its declarations, which the CLI reads at start-up)
needs no torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "TrainConfig": "config", "Sampler": "sampler", "importance_batches": "sampler", "StageResult": "loop", "train_stage": "loop",
    "Layout": "layout", "checkpoint_path": "checkpoint", "checkpoint_step": "checkpoint", "fingerprint_differences": "checkpoint",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
