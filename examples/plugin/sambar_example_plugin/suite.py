"""A suite: a point in the plane that must reach the goal its instruction names.

Pure NumPy, so it runs anywhere; the observation is the point's position only, so the policy
must read the instruction to know which goal it is after (a tiny continual-learning benchmark).
"""

from __future__ import annotations

import difflib

import numpy as np

from sambar_artifacts.errors import SambarError
from sambar_artifacts.policies import FeatureType, PolicyFeature
from sambar_artifacts.sim import Suite

GOALS = {"reach-left": (-1.0, 0.0), "reach-right": (1.0, 0.0), "reach-up": (0.0, 1.0), "reach-down": (0.0, -1.0)}
STEP = 0.1


class PointEnv:
    def __init__(self, goal: tuple[float, float], stream: str):
        self.goal = np.array(goal)
        self.offset = 0 if stream == "eval" else 10_000  # demo layouts never coincide with evaluation ones

    def reset(self, seed: int, episode: int = 0) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([seed, episode + self.offset])
        self.pos = rng.uniform(-0.5, 0.5, size=2)
        return {"observation.state": self.pos.copy()}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        self.pos = self.pos + STEP * np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        success = bool(np.linalg.norm(self.pos - self.goal) < 0.1)
        return {"observation.state": self.pos.copy()}, success, success

    def close(self) -> None:
        pass


class PointReachSuite(Suite):
    name = "point-reach"

    def features(self, render: bool = False) -> dict[str, PolicyFeature]:
        if render:
            raise SambarError("point-reach renders no images")
        return {"observation.state": PolicyFeature(FeatureType.STATE, (2,)), "action": PolicyFeature(FeatureType.ACTION, (2,))}

    def resolve_tasks(self, spec):
        names = list(GOALS) if spec in ("all", ["all"]) else [spec] if isinstance(spec, str) else list(spec)
        names = [n.strip() for part in names for n in part.split(",") if n.strip()]
        for n in names:
            if n not in GOALS:
                close = difflib.get_close_matches(n, list(GOALS), n=1)
                raise SambarError(f"unknown point-reach task {n!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
        return names

    def instruction(self, task: str) -> str:
        return f"move the point {task.split('-')[1]}"

    def max_steps(self, task: str) -> int:
        return 40

    def make_env(self, task: str, *, render: bool = False, stream: str = "eval") -> PointEnv:
        return PointEnv(GOALS[task], stream)

    def expert(self, task: str):
        goal = np.array(GOALS[task])
        return lambda obs: np.clip((goal - obs["observation.state"]) * 5, -1, 1)
