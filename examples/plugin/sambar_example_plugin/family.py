"""A policy family: the built-in Gaussian head on a one-layer trunk (a small policy for small suites).

A family owns a model's architecture, loss and action interface; deriving from the built-in one
keeps this example short. A family written from scratch implements every method of
:class:`sambar_artifacts.policies.PolicyFamily` (see docs/policies.md).
"""

from __future__ import annotations

from typing import Any

from sambar_artifacts.policies.builtin import MLPGaussianFamily


class SmallGaussianFamily(MLPGaussianFamily):
    name = "small-gaussian"

    def default_config(self, features, **overrides: Any) -> dict[str, Any]:
        return super().default_config(features, **{"hidden": [32], "text_dim": 16, **overrides})
