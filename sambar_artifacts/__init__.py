"""sambar-artifacts: continual finetuning of robot policies without forgetting.

The public face, one README page (names resolve lazily, so ``import sambar_artifacts`` stays
cheap and does not import torch; names that are also submodules, ``finetune`` and ``merge``, are
reached through them)::

    Bundle                        load / save / verify / derive a bundle
    fisher, pretrain              Ω of a demo set; BC + Ω̄₀ (one stage: sambar_artifacts.finetune.finetune)
    estimate_importance, accumulate_importance, Sambar   the pieces, for your own training loop
    MergeConfig                   merge bundles (sambar_artifacts.merge.merge; statistics exactly)
    push, pull                    the Hugging Face Hub
    evaluate_bundle, check_retention   success rates in simulation and the retention gate
    get_method, get_family, get_suite  the plug-in registries (docs/extending.md)
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "Bundle": "bundle",
    "TaskCount": "bundle",
    "task_entry": "bundle",
    "fisher": "finetune",
    "pretrain": "finetune",
    "TrainConfig": "finetune",
    "estimate_importance": "importance",
    "accumulate_importance": "importance",
    "Sambar": "sambar",
    "MergeConfig": "merge",
    "push": ("hub", "push_to_hub"),
    "pull": ("hub", "pull"),
    "evaluate_bundle": "experiments.retention",
    "check_retention": "experiments.retention",
    "get_method": "methods",
    "get_family": "policies",
    "get_suite": "sim",
    "SambarError": "errors",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    target = _EXPORTS.get(name)
    if target is None:
        raise AttributeError(f"module 'sambar_artifacts' has no attribute {name!r}")
    module, attr = target if isinstance(target, tuple) else (target, name)
    value = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
