"""Importance estimators: which Fisher diagonal stands in for Ω (docs/protocol.md, section 4).

Every estimator is :func:`sambar_artifacts.importance.estimate_importance` with a different
loss, so the batch/sample granularity, fp32 accumulation and chunking stay in one place:

* ``empirical`` (the default, Algorithm 1): the squared gradient of the BC loss on the
  *demonstrated* actions. At a fitted optimum those gradients average to ~0, and on a task not
  yet learned they are large, so the estimate of learned tasks is tiny next to a new task's.
* ``expected``: the Fisher of the policy's *own* action distribution: actions are sampled from
  the policy at the weights where Ω is estimated (``family.sampled_loss``), and the same squared
  NLL gradient is taken of them. Its expectation does not depend on the labels, so it neither
  vanishes at an optimum nor is inflated on an unlearned task.

With ``granularity="batch"`` both are Algorithm 1's IMPORTANCE shape (square of the minibatch
gradient); for ``expected`` that is the per-sample Fisher divided by the batch size in
expectation (the sampled scores have mean zero), the same scale for Ω̄ and Ω when their
minibatches have the same size. ``granularity="sample"`` gives the per-sample form of either.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

from .constants import ESTIMATORS
from .errors import TrainingError
from .importance import Batch, estimate_importance

# The name each estimator is recorded under in importance provenance (spec/SPEC.md §3.1).
PROVENANCE_NAMES = {"empirical": "diagonal-empirical-fisher", "expected": "diagonal-expected-fisher"}


def estimator_of(provenance: dict[str, Any] | None) -> str | None:
    """The :data:`ESTIMATORS` name a provenance records (bundles older than this key: empirical)."""
    if provenance is None:
        return None
    recorded = provenance.get("estimator") or PROVENANCE_NAMES["empirical"]
    return next((k for k, v in PROVENANCE_NAMES.items() if v == recorded), recorded)


def check_estimator(estimator: str) -> None:
    """Raise :class:`TrainingError` for an unknown estimator name."""
    if estimator not in ESTIMATORS:
        raise TrainingError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")


def loss_for(family: Any, estimator: str, seed: int) -> Callable[[nn.Module, Batch], torch.Tensor]:
    """The loss whose squared gradient ``estimator`` averages, for a policy family.

    Args:
        family: A :class:`~sambar_artifacts.policies.PolicyFamily`.
        estimator: A name from :data:`ESTIMATORS`.
        seed: Seeds the action samples of ``expected`` (a fresh generator per call, so the
            estimate is deterministic under the seed).

    Raises:
        TrainingError: Unknown estimator, or ``expected`` for a family without ``sampled_loss``.
    """
    check_estimator(estimator)
    if estimator == "empirical":
        return family.loss
    sampled = getattr(family, "sampled_loss", None)
    if sampled is None:
        raise TrainingError(f"estimator 'expected' needs a policy family that can sample its actions (sampled_loss); {family.name!r} cannot")
    generator = torch.Generator().manual_seed(seed)
    return lambda model, batch: sampled(model, batch, generator)


def estimate(
    family: Any,
    model: nn.Module,
    batches: Iterable[Batch],
    estimator: str = "empirical",
    granularity: str = "batch",
    *,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> dict[str, torch.Tensor]:
    """Ω of ``batches`` at the model's current weights with the named estimator.

    Args:
        family: The policy family (its BC loss, and ``sampled_loss`` for ``expected``).
        model: The policy, in the mode to record (train, as everywhere in this project).
        batches: The N_B minibatches.
        estimator: ``empirical`` or ``expected`` (see the module docs).
        granularity: ``batch`` or ``sample``, as in :func:`estimate_importance`.
        seed: Seeds ``expected``'s action samples (ignored by ``empirical``).
        progress: Called with the number of batches done.

    Returns:
        float32 tensors keyed like ``model.named_parameters()``.
    """
    return estimate_importance(model, loss_for(family, estimator, seed), batches, granularity=granularity, progress=progress)
