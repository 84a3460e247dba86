"""sambar-artifacts: continual finetuning of robot policies without forgetting.

The public face, one README page (names resolve lazily, so ``import sambar_artifacts`` stays
cheap and does not import torch)::

    Bundle                        load / save / verify / derive a bundle
    fisher, finetune, pretrain    Ω of a demo set; one SAMBAR (or baseline) stage; BC + Ω̄₀
    estimate_importance, accumulate_importance, Sambar   the pieces, for your own training loop
    merge, MergeConfig            merge bundles (weights by method, statistics exactly)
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
    "finetune": "finetune",
    "pretrain": "finetune",
    "TrainConfig": "finetune",
    "estimate_importance": "importance",
    "accumulate_importance": "importance",
    "Sambar": "sambar",
    "merge": "merge",
    "MergeConfig": "merge",
    "push": ("hub", "push_to_hub"),
    "pull": ("hub", "pull"),
    "evaluate_bundle": "retention",
    "check_retention": "retention",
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
