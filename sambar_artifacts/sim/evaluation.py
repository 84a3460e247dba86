"""Batched evaluation of an actor in any suite: ``evaluate(suite, actor, tasks, seeds, episodes)``."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence

from ..errors import SambarError
from ..policies.base import Actor
from .base import Suite, get_suite
from .pool import Progress, run_pool


class Rollouts(dict):
    """``dict[task][seed] -> list[bool]`` (success per episode), plus rollout facts.

    Attributes:
        lengths: ``dict[task][seed] -> list[int]`` steps per episode.
        goals: ``dict[task][seed] -> list[list[float]]`` layout vector per episode (suites
            whose envs report ``episode_info()["goal"]``; else empty lists).
        steps: Total env steps.
        seconds: Wall time of the rollout loop (workers started, envs built lazily inside).
        wall_seconds: Wall time of the whole call, process start-up included.
        steps_per_second: ``steps / seconds``.
        workers: Worker processes used; envs_per_worker: env slots per worker.
        policy_seconds: Time spent inside the actor.
    """

    lengths: dict
    goals: dict
    steps: int = 0
    seconds: float = 0.0
    wall_seconds: float = 0.0
    steps_per_second: float = 0.0
    workers: int = 0
    envs_per_worker: int = 0
    policy_seconds: float = 0.0
    worker_seconds: dict | None = None

    def summary(self) -> dict:
        """The rollout facts as a JSON-able dict."""
        return {
            "steps": self.steps,
            "seconds": round(self.seconds, 3),
            "wall_seconds": round(self.wall_seconds, 3),
            "steps_per_second": round(self.steps_per_second, 1),
            "policy_seconds": round(self.policy_seconds, 3),
            "worker_seconds": self.worker_seconds,
            "workers": self.workers,
            "envs_per_worker": self.envs_per_worker,
        }


def default_workers() -> int:
    """Worker processes to use by default: one per available core."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def evaluate(
    suite: str | Suite,
    actor: Actor | Callable[[int], Actor],
    tasks: str | Sequence[str],
    seeds: int | Sequence[int],
    episodes: int,
    *,
    instructions: Mapping[str, str] | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    envs_per_worker: int = 8,
    torch_threads: int | None = 1,
    stop_on_success: bool = True,
    render: bool = False,
) -> Rollouts:
    """Evaluate an actor on a suite's tasks, batched across env worker processes.

    Episode ``e`` of ``seed`` is a pure function of (task, seed, e) in the suite, so results do
    not depend on ``workers`` or ``envs_per_worker``.

    Args:
        suite: A suite or its name.
        actor: An :class:`Actor`, or ``num_envs -> Actor`` (e.g. ``functools.partial(family.actor, model)``).
        tasks: Task names or a spec for the suite's ``resolve_tasks``.
        seeds: Evaluation seeds, or an int ``n`` for seeds ``0..n-1``.
        episodes: Episodes per (task, seed).
        instructions: Instruction per task to tell the actor (default: the suite's).
        workers: Worker processes (default: one per core; capped at the number of episodes).
        progress: Called as ``progress(done_episodes, total_episodes)``.
        envs_per_worker: Env slots per worker. They step in two halves, double-buffered
            against the policy, so the actor sees batches of up to ``envs_per_worker / 2``.
        torch_threads: If torch is imported, its intra-op threads during the rollout (restored
            after); 1 keeps the policy from competing with the env workers for the cores.
            ``None`` leaves it alone.
        stop_on_success: End an episode at its first success (the evaluation protocol). False
            runs every episode to the step limit (success = succeeded at any step).
        render: Give the actor image observations too (the suite must render).

    Returns:
        :class:`Rollouts`, a ``dict[task][seed] -> list[bool]`` with lengths, goals and steps/s.

    Raises:
        SambarError: Bad arguments, an actor returning the wrong shape or NaN, or a worker failure.
    """
    t_call = time.perf_counter()
    s = get_suite(suite)
    task_list = s.resolve_tasks(tasks)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(x) for x in seeds]
    workers = default_workers() if workers is None else workers
    if episodes < 1 or not seed_list or workers < 1 or envs_per_worker < 1:
        raise SambarError(
            f"need episodes >= 1, at least one seed, workers >= 1 and envs_per_worker >= 1 "
            f"(got episodes={episodes}, seeds={seed_list}, workers={workers}, envs_per_worker={envs_per_worker})"
        )
    if len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
        raise SambarError(f"seeds must be distinct and >= 0, got {seed_list}")
    s.available(render=render)  # fail here, not in a worker, if the simulator is missing
    jobs = [(t, seed, e) for t in range(len(task_list)) for seed in seed_list for e in range(episodes)]
    told = dict(instructions or {})
    texts = [told.get(t, s.instruction(t)) for t in task_list]

    torch_mod = sys.modules.get("torch")
    prev_threads = None
    if torch_mod is not None and torch_threads is not None:
        prev_threads = torch_mod.get_num_threads()
        torch_mod.set_num_threads(torch_threads)
    try:
        res = run_pool(s, actor, task_list, texts, jobs, workers=workers, envs_per_worker=envs_per_worker,
                       render=render, stop_on_success=stop_on_success, progress=progress)
    finally:
        if prev_threads is not None:
            torch_mod.set_num_threads(prev_threads)

    out = Rollouts()
    out.lengths, out.goals = {}, {}
    for j, (t, seed, _e) in enumerate(jobs):
        name = task_list[t]
        out.setdefault(name, {}).setdefault(seed, []).append(bool(res.success[j]))
        out.lengths.setdefault(name, {}).setdefault(seed, []).append(int(res.lengths[j]))
        out.goals.setdefault(name, {}).setdefault(seed, []).append(res.infos[j].get("goal", []))
    out.steps = int(res.lengths.sum())
    out.seconds = res.seconds
    out.wall_seconds = time.perf_counter() - t_call
    out.steps_per_second = out.steps / out.seconds if out.seconds > 0 else 0.0
    out.workers, out.envs_per_worker = res.workers, res.envs_per_worker
    out.policy_seconds = res.policy_seconds
    out.worker_seconds = res.worker_seconds  # summed over workers
    return out
