"""RETAIN: interpolate from the base toward one finetuned input."""

from __future__ import annotations

from ...params import Param
from .base import MergeMethod
from .registry import METHODS

@METHODS.register()
class Retain(MergeMethod):
    """RETAIN: interpolate from the base toward one finetuned input."""

    name = "retain"
    parallel_chunks = True
    needs_base = True
    min_inputs = 1
    max_inputs = 1
    params = {"alpha": Param(0.9, "weight of the finetuned input", ge=0.0, le=1.0)}
    formula = "θ = (1 − α) θ_base + α θ_ft"

    def combine(self, job, rows, xs, base, state):
        a = float(job.param("alpha"))  # type: ignore[arg-type]
        return base.mul_(1.0 - a).add_(xs[0], alpha=a)

    def combine_into(self, job, rows, state, out):
        a = float(job.param("alpha"))  # type: ignore[arg-type]
        job.read_base_into(rows, out).mul_(1.0 - a).add_(job.read_input_into(0, rows, job.buffer(0, rows)), alpha=a)
