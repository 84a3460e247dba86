"""The policy-family registry: built-ins, installed plug-ins, and trusted ``module:attr`` strings."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ..constants import POLICY_ENTRY_POINT_GROUP
from ..errors import RegistryError, SambarError
from ..registry import Registry
from .base import PolicyFamily

if TYPE_CHECKING:
    from torch import nn

FAMILIES: Registry[Any] = Registry("policy family", POLICY_ENTRY_POINT_GROUP)
FAMILIES.add_lazy("mlp-gaussian", "sambar_artifacts.policies.builtin:MLPGaussianFamily")
FAMILIES.add_lazy("mlp-mse", "sambar_artifacts.policies.heads:MLPMSEFamily")
FAMILIES.add_lazy("mlp-flow", "sambar_artifacts.policies.heads:MLPFlowFamily")
FAMILIES.add_lazy("lerobot", "sambar_artifacts.policies.lerobot:LeRobotFamily")


def list_families() -> list[str]:
    """Built-in and installed family names."""
    return FAMILIES.names()


def get_family(name: str, trust_remote_code: bool = False) -> PolicyFamily:
    """The family a bundle's ``policy.family`` names.

    Args:
        name: A built-in or installed name, or ``"package.module:factory"``.
        trust_remote_code: Allow a ``"module:factory"`` that is neither built in nor installed
            (a bundle from the Hub can name any module; importing it runs its code).

    Raises:
        RegistryError: Unknown or untrusted family, or a factory that returns no PolicyFamily.
    """
    try:
        obj = FAMILIES.get(name, trust_remote_code=trust_remote_code)
    except RegistryError as exc:
        if name == "generic":
            raise RegistryError(f"{exc} ('generic' bundles carry weights without a way to rebuild the module; re-create the bundle with --family)") from None
        raise
    family = obj() if callable(obj) and not isinstance(obj, PolicyFamily) else obj
    if not isinstance(family, PolicyFamily):
        raise RegistryError(f"policy family {name!r}: the factory returned {type(family).__name__}, not a PolicyFamily")
    return family


def build_policy(family: PolicyFamily, config: dict[str, Any]) -> nn.Module:
    """``family.build(config)`` with the config attached as ``model.sambar_config`` (read by the default :meth:`PolicyFamily.batches`)."""
    from torch import nn

    model = family.build(config)
    if not isinstance(model, nn.Module):
        raise SambarError(f"policy family {family.name!r}: build() returned {type(model).__name__}, not an nn.Module")
    object.__setattr__(model, "sambar_config", config)
    return model


__all__ = ["FAMILIES", "build_policy", "get_family", "list_families"]
