"""Seeded minibatches of a demo set's frames (with replay for co-training) and the importance batches."""

from __future__ import annotations

from collections.abc import Iterator

import torch

from .. import hardware
from ..errors import DemoError
from ..policies import FrameBatches
from .config import TrainConfig


class Sampler:
    """Minibatches of frames drawn uniformly with replacement, from a seeded generator.

    ``data`` is the family's :class:`FrameBatches` (episode-aware samples, indexed by frame).
    With ``replay``, half of each batch comes from the replay samples (co-training).
    """

    def __init__(self, data: FrameBatches, batch_size: int, seed: int, replay: FrameBatches | None = None, num_workers: int = 0):
        self.num_workers = num_workers
        self.data = data
        self.replay = replay
        self.batch_size = batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.n = len(data)
        if self.n == 0:
            raise DemoError("the demo set has no frames")

    def __next__(self) -> dict[str, torch.Tensor]:
        if self.replay is None:
            idx = torch.randint(self.n, (self.batch_size,), generator=self.generator)
            return hardware.gather_parallel(self.data, idx, self.num_workers)
        half = self.batch_size // 2
        m = len(self.replay)
        a = torch.randint(self.n, (self.batch_size - half,), generator=self.generator)
        b = torch.randint(m, (half,), generator=self.generator)
        first, second = self.data[a], self.replay[b]
        return {k: torch.cat([first[k], second[k]]) for k in first}

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return self


def importance_batches(data: FrameBatches, cfg: TrainConfig) -> list[dict[str, torch.Tensor]]:
    """The N_B minibatches IMPORTANCE(θ, D) draws, from their own seeded stream."""
    sampler = Sampler(data, cfg.fisher_batch_size or cfg.batch_size, seed=cfg.seed + 1_000_003, num_workers=cfg.num_workers)
    return [next(sampler) for _ in range(cfg.fisher_batches)]
