"""Fisher merging: the importance-weighted mean, with the Ω̄ the bundles carry."""

from __future__ import annotations

from typing import Any

import torch

from ...params import Param
from .base import MergeMethod, TensorJob
from .registry import METHODS

@METHODS.register()
class Fisher(MergeMethod):
    """Importance-weighted mean, with the importances the bundles carry (Fisher merging).

    ``epsilon`` is relative to the largest importance of the tensor over all inputs (so it means
    the same for Fisher values of 1e-9 and of 1), and pulls toward the plain mean rather than
    toward 0: where no input finds an element important, it gets the plain mean. A tensor that
    some input does not cover (frozen there, no Ω̄ entry) gets the plain mean.
    """

    name = "fisher"
    uses_importance = True
    params = {"epsilon": Param(1e-8, "regularizer, relative to the tensor's largest importance", ge=0.0)}
    formula = "θ = (Σ Ω̄ⱼ θⱼ + ε θ̄) / (Σ Ω̄ⱼ + ε), ε relative to max Ω̄, θ̄ the plain mean"

    def prepare(self, job: TensorJob) -> Any:
        if job.importances is None:
            return None
        scale = 0.0
        for rows in job.chunks():
            for imp in job.read_importances(rows):
                if imp.numel():
                    scale = max(scale, float(imp.max()))
        return scale

    def combine(self, job, rows, xs, base, state):
        mean = torch.stack(xs).mean(0) if len(xs) > 1 else xs[0]
        if job.importances is None:
            return mean
        scale = state or 0.0
        eps = float(job.param("epsilon"))  # type: ignore[arg-type]
        num = mean.mul(eps)
        den = torch.full_like(mean, eps)
        if scale > 0:
            for x, imp in zip(xs, job.read_importances(rows)):
                imp.div_(scale)
                num.addcmul_(imp, x)
                den.add_(imp)
        return torch.where(den > 0, num / den.clamp_min(torch.finfo(torch.float32).tiny), mean)
