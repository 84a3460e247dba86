"""Meta-World's scripted experts (``metaworld.policies``) and demos recorded with them."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ...policies.base import OBS_STATE
from .catalogue import ACT_DIM, resolve_tasks, task_of_instruction
from .env import _metaworld, _quiet_experts


def expert_policy(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The scripted expert of ``task`` (``metaworld.policies.ENV_POLICY_MAP``) as ``obs -> action``."""
    _, policies = _metaworld()
    resolve_tasks([task])
    _quiet_experts()
    return policies[task]().get_action


def expert_on_state(task: str) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """The expert as the suite contract's ``observation dict -> action`` (it reads the float64 state)."""
    fn = expert_policy(task)
    return lambda obs: fn(obs[OBS_STATE])


class ExpertActFn:
    """A batched ``act_fn`` that runs each row's scripted expert (chosen by its instruction).

    Used to test the rollout path and as the benchmark's baseline.
    """

    def __init__(self) -> None:
        self._experts: dict[str, Callable[[np.ndarray], np.ndarray]] = {}

    def __call__(self, observations: np.ndarray, instructions: list[str]) -> np.ndarray:
        out = np.empty((len(observations), ACT_DIM), dtype=np.float32)
        for i, (o, text) in enumerate(zip(observations, instructions)):
            fn = self._experts.get(text)
            if fn is None:
                fn = self._experts[text] = expert_policy(task_of_instruction(text))
            out[i] = fn(np.asarray(o, dtype=np.float64))
        return out
