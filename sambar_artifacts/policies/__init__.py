"""Policy families: the only place that knows a model's architecture, loss and action interface.

The contract (:mod:`.base`) follows LeRobot's ``PreTrainedPolicy``: typed input/output features,
``delta_indices`` for action chunks, episode-aware training samples, and an :class:`Actor` with
per-slot ``reset`` and an action queue. Families are found by name in :data:`FAMILIES`: the
built-in ``mlp-gaussian``, packages registered under the entry-point group
``sambar_artifacts.policies``, and — only with ``trust_remote_code=True`` — a
``"package.module:factory"`` string.
"""

from __future__ import annotations

from .base import (
    ACTION,
    OBS_ENV_STATE,
    OBS_IMAGES,
    OBS_STATE,
    ActionQueue,
    Actor,
    ChunkingActor,
    FeatureType,
    FrameBatches,
    PolicyFamily,
    PolicyFeature,
    TensorFrames,
    WindowFrames,
    check_demos_fit,
    check_suite_fit,
)
from .loading import load_policy, policy_demos, threads_for
from .registry import FAMILIES, build_policy, get_family, list_families

__all__ = [
    "ACTION", "OBS_ENV_STATE", "OBS_IMAGES", "OBS_STATE",
    "FAMILIES", "ActionQueue", "Actor", "ChunkingActor", "FeatureType", "FrameBatches", "PolicyFamily",
    "PolicyFeature", "TensorFrames", "WindowFrames", "build_policy", "check_demos_fit", "check_suite_fit",
    "get_family", "list_families", "load_policy", "policy_demos", "threads_for",
]
