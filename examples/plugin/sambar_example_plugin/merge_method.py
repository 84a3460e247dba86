"""A merge method: the elementwise median of the inputs (robust to one outlying branch)."""

from __future__ import annotations

import torch

from sambar_artifacts.merge import MergeMethod


class Median(MergeMethod):
    """θ = median over inputs, elementwise, per row chunk."""

    name = "median"
    min_inputs = 3
    formula = "θ = medianⱼ θⱼ"

    def combine(self, job, rows, xs, base, state):
        return torch.stack(xs).median(0).values
