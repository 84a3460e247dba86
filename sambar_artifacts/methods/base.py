"""The method contract: data (declared hyperparameters) + hooks into the one training loop.

A method sees the model, the anchor θ*ᵢ₋₁ (the weights at the start of the stage), the prior
importance Ω̄ᵢ₋₁ and the task importance Ωᵢ, and contributes hooks to the loop in
:mod:`sambar_artifacts.finetune`: ``augment_gradients`` (after backward), ``after_step`` (after
the optimizer step) and ``finish`` (a post-hoc transform, RETAIN). ``prepare`` may swap in a
different module to train (LoRA wraps the policy with adapters), and ``finish`` then returns the
module whose weights the new bundle keeps. ``update_statistics`` is how the bundle's Ω̄ moves
after the stage (eq. 11 by default). A method that learns in a simulator (``needs_suite``, srw)
also gets ``check_interaction`` while the stage is prepared and ``reinforce`` once the demo
phase has trained, before ``finish``; ``configure`` lets a method fix the stage's config (srw:
the demo phase is its warm-up).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from ..params import Param, check_declared, declared

# torch is imported inside the hooks: the CLI reads the declared hyperparameters at start-up,
# and `sambar --help` / `--version` must not pay torch's import.
if TYPE_CHECKING:
    from pathlib import Path

    import torch
    from torch import nn

    from ..policies import PolicyFamily
    from ..training.config import TrainConfig

Tensors = Mapping[str, "torch.Tensor"]

# The only statistics rule `merge` can combine: Ω̄ is a task-count-weighted mean of per-task Fishers.
COUNT_WEIGHTED_MEAN = "count-weighted-mean"


@dataclass
class Method:
    """Base class: plain SFT (no hooks). Subclasses declare hyperparameters with :func:`~sambar_artifacts.params.param`.

    Class attributes:
        name: The registered name (``--method``).
        description: One line for ``sambar methods`` and ``--help``.
        needs_importance: The stage needs the bundle's Ω̄ (and computes Ωᵢ).
        needs_replay: The stage needs earlier tasks' demos.
        needs_suite: The stage rolls the policy out in a simulator (:meth:`reinforce`).
        statistics_rule: What :meth:`update_statistics` computes, recorded in the importance
            provenance (``update_rule``); merge refuses anything but a count-weighted mean.
    """

    name: ClassVar[str] = "sft"
    description: ClassVar[str] = "supervised finetuning on the new task, no protection against forgetting"
    needs_importance: ClassVar[bool] = False
    needs_replay: ClassVar[bool] = False
    needs_suite: ClassVar[bool] = False
    statistics_rule: ClassVar[str] = COUNT_WEIGHTED_MEAN
    # An importance estimator the method requires (sambar_artifacts.estimators), or None: the stage's.
    estimator: ClassVar[str | None] = None
    # True where a decision reads every parameter (so an FSDP rank, which holds shards, cannot make it).
    whole_parameters: ClassVar[bool] = False

    def __post_init__(self) -> None:
        check_declared(self)
        self._params: dict[str, "nn.Parameter"] = {}

    @classmethod
    def params(cls) -> dict[str, Param]:
        """The declared hyperparameters (name → :class:`~sambar_artifacts.params.Param`)."""
        return declared(cls)

    def hyperparameters(self) -> dict[str, Any]:
        """The method's hyperparameters, recorded in the bundle."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def configure(self, config: TrainConfig) -> TrainConfig:
        """The stage's config as this method runs it (by default ``config`` itself)."""
        return config

    def suite_name(self) -> str | None:
        """The simulator suite a ``needs_suite`` method rolls out in; the stage resolves it (methods sit
        below the simulators, so they are handed the suite and the rollout function, never import them)."""
        return None

    def check_interaction(self, family: PolicyFamily, policy_config: Mapping[str, Any], task: str, *, suite: Any, strategy: str, resume: bool) -> None:
        """Refuse, before any work, a stage this method cannot roll out (``needs_suite`` methods)."""

    def reinforce(self, model: nn.Module, family: PolicyFamily, policy_config: Mapping[str, Any], *, task: str, instruction: str,
                  config: TrainConfig, suite: Any, collect: Callable[..., Any], metrics_path: Path | None = None) -> dict[str, Any]:
        """Train ``model`` in the simulator after the demo phase (``needs_suite`` methods); returns a summary for the ledger."""
        raise NotImplementedError(f"{self.name} does not learn in a simulator")

    def prepare(self, model: nn.Module) -> nn.Module:
        """The module to train (called before :meth:`start`); by default ``model`` itself."""
        return model

    def start(self, model: nn.Module, anchor: Tensors, prior_importance: Tensors | None, task_importance: Tensors | None) -> None:
        """Set up for a stage starting at θ = ``anchor``."""
        self._params = {k: p for k, p in model.named_parameters() if p.requires_grad}

    def augment_gradients(self) -> None:
        """Modify gradients after backward, before the optimizer step."""

    def after_step(self) -> None:
        """Called after every optimizer step."""

    def finish(self, model: nn.Module) -> nn.Module | None:
        """Transform the weights once training ends; may return the module to keep (else ``model``)."""

    def update_statistics(
        self, prior: Tensors, count: int, task_importance: Tensors, refit: Callable[[], Tensors]
    ) -> dict[str, torch.Tensor]:
        """Ω̄ᵢ after the stage: eq. (11) with Ωᵢ at θ*ᵢ₋₁ (Algorithm 1).

        Args:
            prior: Ω̄ᵢ₋₁.
            count: The number of tasks Ω̄ᵢ₋₁ averages over (m + i − 1).
            task_importance: Ωᵢ, estimated at θ*ᵢ₋₁ before training.
            refit: Recomputes the new task's importance at the finetuned θ*ᵢ (one more pass).
        """
        from ..importance import accumulate_importance

        return accumulate_importance(prior, count, task_importance)

    def metrics(self) -> dict[str, float]:
        return {}

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors to checkpoint (besides model and optimizer)."""
        return {}

    def state_scalars(self) -> dict[str, Any]:
        return {}

    def load_state(self, tensors: Tensors, scalars: Mapping[str, Any]) -> None:
        """Restore :meth:`state_tensors` / :meth:`state_scalars`."""


@dataclass
class SFT(Method):
    pass


@dataclass
class CoTrain(Method):
    """Co-training (replay): batches drawn equally from the new demos and earlier tasks' demos.

    An upper bound that needs the old data (``replay=``), for benchmarks."""

    name: ClassVar[str] = "cotrain"
    needs_replay: ClassVar[bool] = True
    description: ClassVar[str] = "replay: half of every batch from earlier tasks' demos (needs old data)"
