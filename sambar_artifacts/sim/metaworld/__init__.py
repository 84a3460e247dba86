"""Meta-World v3 (metaworld 3.1.1): the built-in suite.

* :mod:`.catalogue` — the 50 task names, instructions, MT10 (no simulator import);
* :mod:`.env` — seeded goal layouts, cached MuJoCo models, the :class:`MetaWorldEnv` wrapper;
* :mod:`.expert` — scripted experts;
* :mod:`.suite` — :class:`MetaWorldSuite`, the contract the pool and evaluation run on.

The functions below keep the module-level API of the single-file module this package replaced
(``mw.evaluate(act_fn, ...)``, ``mw.generate_demos(...)``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ...policies.base import OBS_STATE, Actor
from ..evaluation import Rollouts, default_workers
from ..evaluation import evaluate as _evaluate
from ..pool import Progress
from ..recording import record_demos
from .catalogue import (
    ACT_DIM,
    INSTRUCTIONS,
    MAX_EPISODE_STEPS,
    MT10,
    OBS_DIM,
    SUITE,
    TASK_SETS,
    TASKS,
    check_policy_dims,
    instruction,
    require_policy_dims,
    resolve_tasks,
    task_of_instruction,
)
from .env import DEMO_STREAM, EVAL_STREAM, MetaWorldEnv, check_rendering, goal_rng, make_env, reset_env, sample_goals
from .expert import ExpertActFn, expert_policy
from .suite import MetaWorldSuite

ActFn = Callable[[np.ndarray, list[str]], Any]


class FunctionActor(Actor):
    """An :class:`Actor` around a stateless ``act_fn(states (B, 39), instructions) -> (B, 4)``."""

    def __init__(self, act_fn: ActFn, num_envs: int):
        super().__init__(num_envs)
        self.act_fn = act_fn

    def select_action(self, observation: Mapping[str, np.ndarray], instructions: Sequence[str], env_indices: Sequence[int] | None = None) -> Any:
        return self.act_fn(observation[OBS_STATE], list(instructions))


def evaluate(
    act_fn: ActFn,
    tasks: str | Sequence[str],
    episodes: int,
    seeds: int | Sequence[int],
    workers: int = 2,
    progress: Progress | None = None,
    *,
    envs_per_worker: int = 8,
    torch_threads: int | None = 1,
    stop_on_success: bool = True,
) -> Rollouts:
    """Evaluate a stateless batched ``act_fn`` on Meta-World v3 (see :func:`sambar_artifacts.sim.evaluation.evaluate`).

    Args:
        act_fn: ``act_fn(observations (B, 39) float32, instructions: list[str]) -> (B, 4)``
            (NumPy or a torch tensor); actions are clipped to [-1, 1].
    """
    return _evaluate("metaworld", lambda n: FunctionActor(act_fn, n), tasks, seeds, episodes, workers=workers, progress=progress,
                     envs_per_worker=envs_per_worker, torch_threads=torch_threads, stop_on_success=stop_on_success)


def generate_demos(
    task: str,
    episodes: int,
    seed: int,
    progress: Progress | None = None,
    *,
    max_attempts: int | None = None,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[list, dict]:
    """Roll out the scripted expert (or ``policy``: ``state (39,) float64 -> action``) and keep the successes.

    Attempt ``a`` uses the layout of (``DEMO_STREAM``, task, seed, a); see
    :func:`sambar_artifacts.sim.recording.record_demos` for the stats.
    """
    wrapped = (lambda obs: policy(obs[OBS_STATE])) if policy is not None else None
    return record_demos("metaworld", task, episodes, seed, progress, max_attempts=max_attempts, policy=wrapped)


__all__ = [
    "ACT_DIM", "DEMO_STREAM", "EVAL_STREAM", "INSTRUCTIONS", "MAX_EPISODE_STEPS", "MT10", "OBS_DIM", "SUITE", "TASKS", "TASK_SETS",
    "ExpertActFn", "FunctionActor", "MetaWorldEnv", "MetaWorldSuite", "Rollouts", "check_policy_dims", "check_rendering",
    "default_workers", "evaluate", "expert_policy", "generate_demos", "goal_rng", "instruction", "make_env", "require_policy_dims",
    "reset_env", "resolve_tasks", "sample_goals", "task_of_instruction",
]
