"""Meta-World v3 as a :class:`~sambar_artifacts.sim.base.Suite` (the built-in ``metaworld``)."""

from __future__ import annotations

from collections.abc import Sequence

from ...policies.base import ACTION, OBS_STATE, FeatureType, PolicyFeature
from ..base import Env, Expert, Suite
from . import catalogue
from .env import CAMERA, IMAGE_SIZE, MetaWorldEnv, _metaworld, check_rendering
from .expert import expert_on_state


class MetaWorldSuite(Suite):
    """The 50 Meta-World v3 tasks in the MT setting (goal observable, 500 steps), scripted experts for all."""

    name = "metaworld"
    preload = ("sambar_artifacts.sim.metaworld.suite", "metaworld")

    def features(self, render: bool = False) -> dict[str, PolicyFeature]:
        out = {OBS_STATE: PolicyFeature(FeatureType.STATE, (catalogue.OBS_DIM,))}
        if render:
            out[f"observation.images.{CAMERA}"] = PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE))
        out[ACTION] = PolicyFeature(FeatureType.ACTION, (catalogue.ACT_DIM,))
        return out

    def resolve_tasks(self, spec: str | Sequence[str]) -> list[str]:
        return catalogue.resolve_tasks(spec)

    def instruction(self, task: str) -> str:
        return catalogue.instruction(task)

    def max_steps(self, task: str) -> int:
        return catalogue.MAX_EPISODE_STEPS

    def make_env(self, task: str, *, render: bool = False, stream: str = "eval") -> Env:
        return MetaWorldEnv(task, stream=stream, render=render)

    def expert(self, task: str) -> Expert | None:
        return expert_on_state(task)

    def available(self, render: bool = False) -> None:
        _metaworld()
        if render:
            check_rendering()
