"""Rebuilding a bundle's policy module (used by training, evaluation and importance alike)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import SambarError
from .base import PolicyFamily
from .registry import build_policy, get_family

if TYPE_CHECKING:
    from torch import nn

    from ..bundle import Bundle
    from ..data import DemoSet


def load_policy(bundle: Bundle, *, trust_remote_code: bool = False) -> tuple[PolicyFamily, nn.Module]:
    """Rebuild a bundle's policy module and load its weights (strictly).

    Parameters without an importance entry are frozen when the bundle has importance (SPEC §2);
    otherwise the family's ``trainable`` parameters train.

    Args:
        bundle: A loaded bundle.
        trust_remote_code: Allow a ``policy.family`` of the form ``"module:factory"`` that is
            neither built in nor installed (importing it runs code named by the bundle).

    Raises:
        RegistryError: Unknown or untrusted family.
        SambarError: Weights that do not fit the rebuilt module.
    """
    family = get_family(bundle.policy["family"], trust_remote_code=trust_remote_code)
    model = build_policy(family, bundle.policy["config"])
    state = bundle.state_dict()
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise SambarError(f"{bundle.path}: weights do not fit the {family.name} policy (missing {missing[:3]}, unexpected {unexpected[:3]})")
    covered = set(bundle.importance) if bundle.importance is not None else set(family.trainable(model))
    for k, p in model.named_parameters():
        p.requires_grad_(k in covered)
    return family, model


@contextlib.contextmanager
def threads_for(model: nn.Module, threads: int | None) -> Iterator[None]:
    """Set torch's intra-op threads for a model's size for the duration of a block.

    ``None`` picks 1 for small models (under 2M parameters, where threading overhead outweighs
    the work) and the torch default otherwise.
    """
    import torch

    before = torch.get_num_threads()
    if threads is None:
        threads = 1 if sum(p.numel() for p in model.parameters()) < 2_000_000 else before
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def policy_demos(family: PolicyFamily, config: dict[str, Any], demos: DemoSet | str | Path) -> DemoSet:
    """A demo set as the policy reads it: only the features it uses are loaded, then checked to fit.

    A camera (video, depth) the policy never reads is neither decoded nor refused.
    """
    from ..data import DemoSet, load_demos
    from .base import check_demos_fit

    if not isinstance(demos, DemoSet):
        used = {*family.input_features(config), *family.output_features(config)}
        demos = load_demos(demos, features=used)
    check_demos_fit(family, config, demos)
    return demos
