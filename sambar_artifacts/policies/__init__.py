"""Policy families: the only place that knows a model's architecture, loss and action interface.

A family rebuilds the module from a bundle's ``policy.config``, computes its BC loss on a batch,
turns demonstrations into batches, and acts in simulation. Families are found by name:

* built-in names (``mlp-gaussian``);
* a Python entry point ``package.module:factory`` written in the bundle (the factory returns a
  :class:`PolicyFamily`);
* a name registered by a third-party package under the entry-point group
  ``sambar_artifacts.policies`` (e.g. a LeRobot pi0.5 adapter), so policies plug in without
  changes here.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

import numpy as np
import torch
from torch import nn

from ..constants import POLICY_ENTRY_POINT_GROUP
from ..errors import SambarError


class PolicyFamily:
    """Interface of a policy family. Subclass it and implement every method.

    Attributes:
        name: The family name written into bundles.
        loss_name: The BC loss, recorded in importance provenance (e.g. ``gaussian-nll``).
    """

    name: str = ""
    loss_name: str = ""

    def default_config(self, obs_dim: int, act_dim: int, **overrides: Any) -> dict[str, Any]:
        """A config for a new policy with these observation and action sizes."""
        raise NotImplementedError

    def build(self, config: dict[str, Any]) -> nn.Module:
        """A module with the architecture ``config`` describes (weights are loaded separately)."""
        raise NotImplementedError

    def io_dims(self, config: dict[str, Any]) -> tuple[int, int]:
        """(observation size, action size) the policy expects."""
        raise NotImplementedError

    def dataset(self, model: nn.Module, observations: np.ndarray, actions: np.ndarray, instructions: list[str]) -> dict[str, torch.Tensor]:
        """Tensors for every frame (dim 0 = frame); a batch is these tensors indexed by frame."""
        raise NotImplementedError

    def loss(self, model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The mean BC loss (eq. 1, negative log-likelihood of the demonstrated actions)."""
        raise NotImplementedError

    def fit_normalization(self, model: nn.Module, observations: np.ndarray, actions: np.ndarray) -> None:
        """Set input/output normalization from pretraining data (a no-op for families without one)."""

    def act(self, model: nn.Module, observations: np.ndarray, instructions: list[str]) -> np.ndarray:
        """Deterministic actions for a batch of observations and their instructions."""
        raise NotImplementedError


_BUILTIN = {"mlp-gaussian": "sambar_artifacts.policies.builtin:MLPGaussianFamily"}


def _load_object(spec: str) -> Any:
    module, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(module)
    except ImportError as exc:
        raise SambarError(f"policy family {spec!r}: cannot import {module!r} ({exc})") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise SambarError(f"policy family {spec!r}: {module!r} has no attribute {attr!r}") from None
    return obj


def list_families() -> list[str]:
    """Built-in and entry-point-registered family names."""
    names = set(_BUILTIN)
    names.update(ep.name for ep in entry_points(group=POLICY_ENTRY_POINT_GROUP))
    return sorted(names)


def get_family(name: str) -> PolicyFamily:
    """The family a bundle's ``policy.family`` names.

    Raises:
        SambarError: Unknown family, or one that does not say how to rebuild the module.
    """
    if name in _BUILTIN:
        obj = _load_object(_BUILTIN[name])
    elif ":" in name:
        obj = _load_object(name)
    else:
        eps = [ep for ep in entry_points(group=POLICY_ENTRY_POINT_GROUP) if ep.name == name]
        if not eps:
            hint = " ('generic' bundles carry weights without a way to rebuild the module; re-create the bundle with --family)" if name == "generic" else ""
            raise SambarError(f"unknown policy family {name!r}; known: {', '.join(list_families())}, or 'package.module:factory'{hint}")
        obj = eps[0].load()
    family = obj() if callable(obj) and not isinstance(obj, PolicyFamily) else obj
    if not isinstance(family, PolicyFamily):
        raise SambarError(f"policy family {name!r}: the factory returned {type(family).__name__}, not a PolicyFamily")
    return family


__all__ = ["PolicyFamily", "get_family", "list_families"]
