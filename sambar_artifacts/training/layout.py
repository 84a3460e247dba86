"""The process layout of a stage, as a strategy: one process here, DDP/FSDP2 in :mod:`sambar_artifacts.distributed`.

The one training loop (:mod:`.loop`) and the one stage pipeline (:mod:`sambar_artifacts.stage`) ask
the layout for everything that depends on how many processes hold the model: where batches and
tensors live, the wrapping, each rank's slice of a minibatch and the reductions that undo it,
gradient sync during accumulation, checkpoint I/O, and gathering the result onto the one writer.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .. import hardware
from ..constants import PRECISIONS
from ..errors import TrainingError
from ..methods import Method
from ..policies import FrameBatches, PolicyFamily
from .checkpoint import load_checkpoint, save_checkpoint
from .config import TrainConfig
from .importance import task_importance
from .sampler import Sampler

STRATEGIES = ("none", "ddp", "fsdp")


def check_strategy(strategy: str, precision: str = "fp32") -> None:
    """Refuse an unknown strategy or precision with a one-line error."""
    if strategy not in STRATEGIES:
        raise TrainingError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if precision not in PRECISIONS:
        raise TrainingError(f"precision must be one of {PRECISIONS}, got {precision!r}")


class Layout:
    """One process on one device (``strategy='none'``); the base every layout refines.

    Attributes:
        device: Where the model, its batches and the method's state live.
        precision: ``fp32`` or ``bf16`` autocast.
    """

    strategy = "none"
    is_main = True
    world_size = 1

    def __init__(self, device: str | torch.device = "cpu", precision: str = "fp32") -> None:
        self.device = hardware.resolve_device(device) if isinstance(device, str) else device
        self.precision = precision

    # -- setting up
    def check(self, method: Method, cfg: TrainConfig) -> None:
        """Refuse a stage this layout cannot run (nothing to refuse in one process)."""

    def data_device(self) -> torch.device:
        """Where the stage's frames are gathered (a distributed layout moves each rank's slice itself)."""
        return self.device

    def place(self, tensors: Mapping[str, torch.Tensor] | None, model: nn.Module) -> dict[str, torch.Tensor] | None:
        """Whole tensors laid out like ``model``'s parameters (here: on the device)."""
        return hardware.to_device(tensors, self.device)

    def wrap(self, model: nn.Module) -> nn.Module:
        """The module the loop trains (here: ``model`` on the device)."""
        return model.to(self.device)

    def inner(self, model: nn.Module) -> nn.Module:
        """The module whose parameter names match the bundle."""
        return model

    def importance_before_wrap(self, cfg: TrainConfig) -> bool:
        """Whether Ωᵢ is estimated on the plain replica before :meth:`wrap` (else on the wrapped model)."""
        return True

    def importance(self, family: PolicyFamily, model: nn.Module, data: FrameBatches, cfg: TrainConfig) -> dict[str, torch.Tensor]:
        """Ωᵢ of ``data`` at ``model``'s weights, laid out like its parameters."""
        return task_importance(family, model, data, cfg)

    # -- the loop
    def split(self, batch: Any) -> tuple[Any, float]:
        """This process's share of a global minibatch and the loss scale that makes the average exact."""
        return batch, 1.0

    def global_loss(self, loss: torch.Tensor, scale: float) -> float:
        """The minibatch's mean loss (every rank gets the same value, so all stop together on a NaN)."""
        return float(loss.detach())

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        return hardware.autocast(self.device, self.precision)

    def no_sync(self, model: nn.Module, last: bool) -> contextlib.AbstractContextManager[Any]:
        """Around one micro-batch's backward under gradient accumulation: skip the gradient sync unless ``last``."""
        return contextlib.nullcontext()

    def metrics(self, values: Mapping[str, float]) -> dict[str, float]:
        """A method's metrics (norms over its parameters) over the whole model."""
        return dict(values)

    def save_checkpoint(self, path: Path, step: int, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler, metrics_lines: int) -> None:
        save_checkpoint(path, step, fingerprint, model, opt, method, sampler, metrics_lines)

    def load_checkpoint(self, path: Path, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler) -> tuple[int, int]:
        """Restore a checkpoint of this layout; returns (step, metrics lines)."""
        return load_checkpoint(path, fingerprint, model, opt, method, sampler)

    # -- closing
    def gather(self, tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Whole CPU tensors on the writer (an empty dict on the other ranks)."""
        return hardware.to_cpu(tensors)

    def full_state(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """``model``'s whole state dict on the writer's CPU (empty on the other ranks)."""
        return hardware.to_cpu(model.state_dict())

    def record(self) -> dict[str, Any]:
        """What the bundle records about the layout (nothing for one process)."""
        return {}

    def barrier(self) -> None:
        """Wait for every rank (nothing to wait for in one process)."""

    def run_on_main(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` on the writer alone, then a barrier; its result there, ``None`` elsewhere."""
        result = fn() if self.is_main else None
        self.barrier()
        return result

    def close(self) -> None:
        """Release what the layout set up (a process group)."""
