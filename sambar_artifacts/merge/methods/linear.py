"""Linear: the weighted mean of the inputs."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...errors import SambarError
from ...params import Param
from .base import MergeMethod, _per_input
from .registry import METHODS

if TYPE_CHECKING:
    from ..config import MergeConfig

@METHODS.register()
class Linear(MergeMethod):
    """Weighted mean of the inputs."""

    name = "linear"
    parallel_chunks = True
    params = {"weights": Param(1.0, "weight of each input (normalized to sum 1)", ge=0.0, per_input=True)}
    formula = "θ = Σ wⱼ θⱼ / Σ wⱼ"

    @classmethod
    def validate(cls, config: MergeConfig) -> None:
        for r in config.params["weights"]:
            if sum(_per_input(r.value, len(config.inputs))) <= 0:
                raise SambarError(f"linear: parameter 'weights' must not all be 0 (prefix {r.prefix!r})")

    def combine(self, job, rows, xs, base, state):
        w = _per_input(job.param("weights"), len(xs))
        total = sum(w)
        acc = xs[0].mul_(w[0] / total)  # chunks are our own copies: work in place
        for x, wj in zip(xs[1:], w[1:]):
            acc.add_(x, alpha=wj / total)
        return acc

    def combine_into(self, job, rows, state, out):
        # The same operations as combine, in the same order, on the output's memory.
        w = _per_input(job.param("weights"), len(job.inputs))
        total = sum(w)
        job.read_input_into(0, rows, out).mul_(w[0] / total)
        x = job.buffer(0, rows)
        for j, wj in enumerate(w[1:], start=1):
            out.add_(job.read_input_into(j, rows, x), alpha=wj / total)
