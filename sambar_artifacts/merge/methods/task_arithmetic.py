"""Task arithmetic: add the scaled task vectors to the base."""

from __future__ import annotations

from ...params import Param
from .base import MergeMethod, _per_input
from .registry import METHODS

@METHODS.register()
class TaskArithmetic(MergeMethod):
    """Add the inputs' task vectors (θⱼ − θ_base), scaled by λⱼ, to the base."""

    name = "task-arithmetic"
    parallel_chunks = True
    needs_base = True
    min_inputs = 1
    params = {"lambda": Param(1.0, "scale of each task vector", per_input=True)}
    formula = "θ = θ_base + Σ λⱼ (θⱼ − θ_base)"

    def combine(self, job, rows, xs, base, state):
        lam = _per_input(job.param("lambda"), len(xs))
        out = base.clone()
        for x, lj in zip(xs, lam):
            out.add_(x.sub_(base), alpha=lj)
        return out

    def combine_into(self, job, rows, state, out):
        lam = _per_input(job.param("lambda"), len(job.inputs))
        base = job.read_base_into(rows, job.buffer(0, rows))
        out.copy_(base)
        tau = job.buffer(1, rows)
        for j, lj in enumerate(lam):
            out.add_(job.read_input_into(j, rows, tau).sub_(base), alpha=lj)
