"""Meta-World v3 (metaworld 3.1.1): task names, instructions, scripted demos and batched evaluation.

Environment setting: the multi-task (MT1/MT10/MT50) one — goal observable (the last three of
the 39 observation dims are the goal), 500-step horizon, a fresh random object/goal layout
per episode. An episode ends at the first step with ``info["success"]`` or after 500 steps.

How goals are drawn (and why demo and evaluation goals never coincide):
    metaworld 3.1.1 builds ``MT1``/``ML1`` goals by seeding NumPy's *global* RNG and pickling 50
    pre-sampled ``rand_vec`` s per task into ``Task`` objects. Neither fits here (global state;
    only 50 goals; pickles), so this module drives the environment's own seeded path instead:
    the env is built goal-observable with ``seeded_rand_vec=True`` and, before each reset, its
    ``np_random`` is replaced by a generator seeded from

        ``SeedSequence([stream, crc32(task), seed, episode])``

    with ``stream`` = 0 for evaluation (:data:`EVAL_STREAM`) and 1 for demonstrations
    (:data:`DEMO_STREAM`). The env then samples its layout exactly as metaworld does when it
    builds its tasks (uniform over ``_random_reset_space``, with the env's own rejection loop,
    e.g. puck and goal at least 15 cm apart in pick-place). The layout ("goal vector",
    ``env._last_rand_vec``) is therefore a pure function of (stream, task, seed, episode):
    evaluation results do not depend on worker count or scheduling, and because the two
    streams feed different entropy into ``SeedSequence``, demo goals and evaluation goals are
    independent continuous draws — identical vectors would need a hash collision (the test
    suite also checks that none coincide). Any seed may be used for either purpose.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import math
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import sys
import time
import traceback
import warnings
import zlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..demos import Episode
from ..errors import SambarError

SUITE = "metaworld"
OBS_DIM = 39
ACT_DIM = 4
MAX_EPISODE_STEPS = 500
EVAL_STREAM = 0
DEMO_STREAM = 1
_STREAMS = {"eval": EVAL_STREAM, "demo": DEMO_STREAM}

# One short instruction per Meta-World v3 task (all 50), used as LeRobot's "task" string and as
# the language input of instruction-conditioned policies. They must stay unique.
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the ball and dunk it into the basket",
    "bin-picking-v3": "pick the puck out of the red bin and place it into the blue bin",
    "box-close-v3": "pick up the lid and place it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button from the front",
    "button-press-wall-v3": "press the button from the front behind the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial half a turn",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "turn the faucet handle to open it",
    "faucet-close-v3": "turn the faucet handle to close it",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal around the wall",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position over the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "push the window open",
    "window-close-v3": "push the window closed",
}
TASKS: list[str] = list(INSTRUCTIONS)
# metaworld.env_dict.MT10_V3, in its order.
MT10: list[str] = [
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
]
TASK_SETS: dict[str, list[str]] = {"mt10": MT10, "mt50": TASKS, "all": TASKS}
_TASK_OF_INSTRUCTION = {v: k for k, v in INSTRUCTIONS.items()}

ActFn = Callable[[np.ndarray, list[str]], Any]
Progress = Callable[[int, int], None]


# ---------------------------------------------------------------------------------------------
# task names


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Resolve a task list: ``"mt10"``, ``"all"``/``"mt50"``, ``"a-v3,b-v3"`` or a list of names.

    Set names and task names may be mixed (``"mt10,hammer-v3"``); duplicates are dropped, order
    is kept.

    Raises:
        SambarError: An unknown name, listing the valid ones.
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    unknown: list[str] = []
    for raw in items:
        name = str(raw).strip()
        if not name:
            continue
        if name.lower() in TASK_SETS:
            out.extend(TASK_SETS[name.lower()])
        elif name in INSTRUCTIONS:
            out.append(name)
        else:
            unknown.append(name)
    if unknown:
        import difflib

        hints = []
        for name in unknown:
            close = difflib.get_close_matches(name, [*TASK_SETS, *TASKS], n=1)
            hints.append(f"{name!r} (did you mean {close[0]!r}?)" if close else repr(name))
        raise SambarError(f"unknown Meta-World task(s) {', '.join(hints)}; task sets: {', '.join(TASK_SETS)}")
    if not out:
        raise SambarError(f"empty Meta-World task list {spec!r}")
    return list(dict.fromkeys(out))


def instruction(task: str) -> str:
    """The language instruction of a task name."""
    resolve_tasks([task])
    return INSTRUCTIONS[task]


def task_of_instruction(text: str) -> str:
    """The task name of one of :data:`INSTRUCTIONS`' values."""
    try:
        return _TASK_OF_INSTRUCTION[text]
    except KeyError:
        raise SambarError(f"instruction {text!r} is not one of the Meta-World instructions") from None


def check_policy_dims(obs_dim: int, act_dim: int) -> str | None:
    """Return why a policy with these dims cannot run on Meta-World, or ``None`` if it can."""
    problems = []
    if obs_dim != OBS_DIM:
        problems.append(f"observation dim {obs_dim} != {OBS_DIM}")
    if act_dim != ACT_DIM:
        problems.append(f"action dim {act_dim} != {ACT_DIM}")
    if problems:
        return "policy does not fit Meta-World v3 (" + "; ".join(problems) + ")"
    return None


def require_policy_dims(obs_dim: int, act_dim: int) -> None:
    """Raise :class:`SambarError` with the reason if the dims do not fit Meta-World."""
    reason = check_policy_dims(obs_dim, act_dim)
    if reason:
        raise SambarError(reason)


# ---------------------------------------------------------------------------------------------
# environments, goals, experts


def _metaworld():
    try:
        import metaworld  # noqa: F401
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SambarError(
            f"Meta-World is not installed ({exc}); install the 'sim' extra: "
            "pip install 'sambar-artifacts[sim]'"
        ) from None
    return ALL_V3_ENVIRONMENTS, ENV_POLICY_MAP


def _quiet_experts() -> None:
    # metaworld.policies.policy.move() warns on nearly every step; the env clips anyway.
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")


def goal_rng(stream: int | str, task: str, seed: int, episode: int) -> np.random.Generator:
    """The generator that lays out episode ``episode`` of ``task`` under ``seed`` in ``stream``."""
    stream = _STREAMS.get(stream, stream) if isinstance(stream, str) else stream
    if stream not in (EVAL_STREAM, DEMO_STREAM):
        raise SambarError(f"unknown goal stream {stream!r}; use 'eval' or 'demo'")
    if seed < 0 or episode < 0:
        raise SambarError(f"seed and episode must be >= 0, got seed={seed}, episode={episode}")
    key = [int(stream), zlib.crc32(task.encode("utf-8")), int(seed), int(episode)]
    return np.random.default_rng(np.random.SeedSequence(key))


# Compiled MjModels by XML path, per process. Compiling the XML is ~0.2-0.3 s of a Meta-World
# env's construction; a copy of the compiled model takes a few ms and is identical.
_MODEL_CACHE: dict[str, Any] = {}
_CACHED_CLASSES: dict[str, type] = {}


def _cached_initialize_simulation(self):
    import mujoco

    pristine = _MODEL_CACHE.get(self.fullpath)
    if pristine is None:
        pristine = _MODEL_CACHE[self.fullpath] = mujoco.MjModel.from_xml_path(self.fullpath)
    model = copy.copy(pristine)  # a full mj_copyModel: each env mutates its own sites/bodies
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
    return model, mujoco.MjData(model)


def make_env(task: str, cache_model: bool = True):
    """A goal-observable Meta-World v3 env for ``task`` (the MT1 setting), ready for :func:`reset_env`.

    Args:
        task: Task name.
        cache_model: Reuse this process's compiled MuJoCo model of the task's XML (copied per
            env) instead of compiling it again, as gymnasium's ``MujocoEnv`` would.
    """
    envs, _ = _metaworld()
    resolve_tasks([task])
    cls = envs[task]
    if cache_model:
        sub = _CACHED_CLASSES.get(task)
        if sub is None:
            sub = _CACHED_CLASSES[task] = type(
                cls.__name__, (cls,), {"_initialize_simulation": _cached_initialize_simulation}
            )
        cls = sub
    env = cls()
    env._partially_observable = False  # MT setting: the goal is part of the observation
    env.__dict__.pop("sawyer_observation_space", None)  # cached_property; recompute with goal bounds
    env._set_task_called = True
    env.seeded_rand_vec = True  # sample layouts from env.np_random, which reset_env seeds
    env.max_path_length = MAX_EPISODE_STEPS
    return env


def reset_env(env, task: str, stream: int | str, seed: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """Reset ``env`` to the layout of (stream, task, seed, episode).

    Returns:
        ``(obs, goal)``: the first observation (float64, 39) and the layout vector the env
        drew (object and goal positions, ``env._last_rand_vec``).
    """
    env.np_random = goal_rng(stream, task, seed, episode)
    env._freeze_rand_vec = False
    obs, _ = env.reset()
    # Freeze so nothing during the episode can redraw the layout.
    env._freeze_rand_vec = True
    return obs, np.array(env._last_rand_vec, dtype=np.float64)


def sample_goals(task: str, stream: int | str, seed: int, episodes: int) -> np.ndarray:
    """The layout vectors of episodes ``0..episodes-1`` (shape ``(episodes, d)``), without rollouts."""
    env = make_env(task)
    try:
        return np.stack([reset_env(env, task, stream, seed, e)[1] for e in range(episodes)])
    finally:
        env.close()


def expert_policy(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The scripted expert of ``task`` (``metaworld.policies.ENV_POLICY_MAP``) as ``obs -> action``."""
    _, policies = _metaworld()
    resolve_tasks([task])
    _quiet_experts()
    return policies[task]().get_action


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


def _run_episode(env, policy, task: str, stream: int, seed: int, episode: int):
    obs, goal = reset_env(env, task, stream, seed, episode)
    observations, actions = [], []
    success = False
    for _ in range(MAX_EPISODE_STEPS):
        act = np.clip(np.asarray(policy(obs), dtype=np.float32), -1.0, 1.0)
        observations.append(obs.astype(np.float32))
        actions.append(act)
        obs, _r, _term, trunc, info = env.step(act)
        if info["success"]:
            success = True
            break
        if trunc:
            break
    return np.stack(observations), np.stack(actions), success, goal


def generate_demos(
    task: str,
    episodes: int,
    seed: int,
    progress: Progress | None = None,
    *,
    max_attempts: int | None = None,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[list[Episode], dict]:
    """Roll out the scripted expert and keep successful episodes.

    Attempt ``a`` (0, 1, 2, ...) uses the layout of (``DEMO_STREAM``, task, seed, a); failed
    attempts are dropped and counted. Deterministic in (task, episodes, seed). Actions are
    stored clipped to the action space [-1, 1], i.e. as the env applies them.

    Args:
        task: Meta-World v3 task name.
        episodes: Successful episodes wanted.
        seed: Demo seed (its goals never coincide with evaluation goals; see module docs).
        progress: Called as ``progress(kept, episodes)`` after each attempt.
        max_attempts: Give up after this many attempts (default ``2 * episodes + 10``); then
            fewer than ``episodes`` are returned and ``stats["kept"]`` says how many.
        policy: ``obs (39,) float64 -> action (4,)`` to use instead of the scripted expert
            (e.g. a noisy expert); stats then report ``"policy": "custom"``.

    Returns:
        ``(episodes, stats)`` with stats keys ``task``, ``seed``, ``stream``, ``requested``,
        ``attempted``, ``kept``, ``failed``, ``frames``, ``success_rate`` (kept/attempted) and
        ``goals`` (layout vectors of the kept episodes).
    """
    resolve_tasks([task])
    if episodes < 1:
        raise SambarError(f"episodes must be >= 1, got {episodes}")
    limit = max_attempts if max_attempts is not None else 2 * episodes + 10
    env = make_env(task)
    custom = policy is not None
    policy = policy if custom else expert_policy(task)
    text = INSTRUCTIONS[task]
    kept: list[Episode] = []
    goals: list[list[float]] = []
    attempted = 0
    try:
        while len(kept) < episodes and attempted < limit:
            obs, act, ok, goal = _run_episode(env, policy, task, DEMO_STREAM, seed, attempted)
            attempted += 1
            if ok:
                kept.append(Episode(observations=obs, actions=act, task=task, instruction=text))
                goals.append(goal.tolist())
            if progress is not None:
                progress(len(kept), episodes)
    finally:
        env.close()
    stats = {
        "task": task,
        "seed": int(seed),
        "stream": "demo",
        "policy": "custom" if custom else "scripted-expert",
        "requested": int(episodes),
        "attempted": attempted,
        "kept": len(kept),
        "failed": attempted - len(kept),
        "frames": int(sum(len(e) for e in kept)),
        "success_rate": len(kept) / attempted if attempted else 0.0,
        "goals": goals,
    }
    return kept, stats


# ---------------------------------------------------------------------------------------------
# batched evaluation: envs step in worker processes, the policy runs batched in this process


class Rollouts(dict):
    """``dict[task][seed] -> list[bool]`` (success per episode), plus rollout facts.

    Attributes:
        lengths: ``dict[task][seed] -> list[int]`` steps per episode.
        goals: ``dict[task][seed] -> list[list[float]]`` layout vector per episode.
        steps: Total env steps.
        seconds: Wall time of the rollout loop (workers started, envs built lazily inside).
        wall_seconds: Wall time of the whole call, process start-up included.
        steps_per_second: ``steps / seconds``.
        workers: Worker processes used; envs_per_worker: env slots per worker.
        policy_seconds: Time spent inside ``act_fn``.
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


def _segments(n_jobs: int, n_workers: int) -> list[tuple[int, int]]:
    """Split the (task-major) job list into one contiguous segment per worker."""
    edges = [round(i * n_jobs / n_workers) for i in range(n_workers + 1)]
    return list(zip(edges[:-1], edges[1:]))


def _claim(cursors, segments: list[tuple[int, int]], worker: int) -> int:
    """Next job for ``worker``: from its own segment, else taken from the others (work stealing).

    Own segments keep each task's episodes on few workers, so each worker compiles few task
    models; stealing keeps all workers busy to the end.
    """
    n = len(segments)
    with cursors.get_lock():
        for k in range(n):
            seg = (worker + k) % n
            j = cursors[seg]
            if j < segments[seg][1]:
                cursors[seg] = j + 1
                return j
    return -1


def _worker_main(
    conn, worker, base, n_slots, jobs, tasks, cursors, segments, obs_raw, act_raw, stream, stop_on_success
) -> None:
    """Worker loop: own ``n_slots`` env slots; claim jobs (see :func:`_claim`); step on command.

    Protocol, per slot group: the worker sends ``("obs", active_slots, task_ids, finished)``
    with the observations in shared-memory rows ``base + slot``, and the main process answers
    ``("act",)`` once those rows' actions are in shared memory (replies come in FIFO order).
    ``finished`` lists ``(job, success, length, goal)`` of episodes that just ended; a group
    that ran out of jobs reports its last ones with ``("idle", finished)``. At the end the
    worker sends ``("done", finished, clock)`` and waits for ``("close",)``. Errors are sent as
    ``("error", traceback)``.
    """
    try:
        _quiet_experts()
        obs_buf = np.frombuffer(obs_raw, dtype=np.float32).reshape(-1, OBS_DIM)
        act_buf = np.frombuffer(act_raw, dtype=np.float32).reshape(-1, ACT_DIM)
        envs: list[Any] = [None] * n_slots
        env_task: list[int] = [-1] * n_slots
        job_of: list[int] = [-1] * n_slots
        steps: list[int] = [0] * n_slots
        succeeded: list[bool] = [False] * n_slots
        goal_of: list[list[float]] = [[] for _ in range(n_slots)]
        # Where a worker's time goes: building envs, resetting them, stepping, waiting for actions.
        clock = {"build": 0.0, "reset": 0.0, "step": 0.0, "wait": 0.0}

        def start(slot: int) -> bool:
            j = _claim(cursors, segments, worker)
            if j < 0:
                job_of[slot] = -1
                if envs[slot] is not None:
                    envs[slot].close()
                    envs[slot] = None
                return False
            t, seed, ep = jobs[j]
            if env_task[slot] != t:
                if envs[slot] is not None:
                    envs[slot].close()
                t0 = time.perf_counter()
                envs[slot] = make_env(tasks[t])  # jobs are task-major, so slots rarely switch
                clock["build"] += time.perf_counter() - t0
                env_task[slot] = t
            t0 = time.perf_counter()
            obs, goal = reset_env(envs[slot], tasks[t], stream, seed, ep)
            clock["reset"] += time.perf_counter() - t0
            obs_buf[base + slot] = obs
            job_of[slot], steps[slot], goal_of[slot], succeeded[slot] = j, 0, goal.tolist(), False
            return True

        for s in range(n_slots):
            start(s)
        # Two groups of slots, double-buffered: while the main process computes one group's
        # actions, this worker steps the other group, so neither side waits for the other.
        half = (n_slots + 1) // 2
        groups = [g for g in (list(range(half)), list(range(half, n_slots))) if g]
        finished: list[tuple[int, bool, int, list[float]]] = []
        queue: collections.deque = collections.deque()

        def send_group(g: int) -> None:
            active = [s for s in groups[g] if job_of[s] >= 0]
            if active:
                conn.send(("obs", active, [jobs[job_of[s]][0] for s in active], finished[:]))
                queue.append(active)
            elif finished:
                conn.send(("idle", finished[:]))
            finished.clear()

        for g in range(len(groups)):
            send_group(g)
        group_of = {s: g for g, slots in enumerate(groups) for s in slots}
        while queue:
            active = queue.popleft()
            t0 = time.perf_counter()
            msg = conn.recv()
            clock["wait"] += time.perf_counter() - t0
            if msg[0] != "act":
                return  # closed early (the main process failed or was interrupted)
            t0, other0 = time.perf_counter(), clock["build"] + clock["reset"]
            for s in active:
                obs, _r, _term, trunc, info = envs[s].step(act_buf[base + s])
                steps[s] += 1
                obs_buf[base + s] = obs
                succeeded[s] = succeeded[s] or bool(info["success"])
                if (succeeded[s] and stop_on_success) or trunc or steps[s] >= MAX_EPISODE_STEPS:
                    finished.append((job_of[s], succeeded[s], steps[s], goal_of[s]))
                    start(s)
            clock["step"] += time.perf_counter() - t0 - (clock["build"] + clock["reset"] - other0)
            send_group(group_of[active[0]])
        conn.send(("done", finished[:], clock))
        conn.recv()  # all jobs done: wait for the main process to close
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    except BaseException:  # report instead of dying silently
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass
    finally:
        for env in locals().get("envs", []) or []:
            if env is not None:
                try:
                    env.close()
                except Exception:
                    pass


def _context() -> mp.context.BaseContext:
    # forkserver: workers fork from a clean server that already imported metaworld (fast start,
    # no fork of this possibly multi-threaded process, e.g. torch or a progress bar thread).
    if sys.platform != "win32" and "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__, "metaworld"])
        return ctx
    return mp.get_context("spawn")


@contextlib.contextmanager
def _main_module_hidden():
    """Keep spawn/forkserver children from re-running the caller's ``__main__``.

    multiprocessing re-imports the parent's main script in every child so that targets defined
    there can be found; a script without an ``if __name__ == "__main__":`` guard would then
    start evaluating again inside each worker. The worker target lives in this module and
    gets only plain data, so the main script is not needed there: hide its path while the
    processes start.
    """
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if main is not None and k in main.__dict__}
    try:
        if main is not None:
            main.__dict__.pop("__file__", None)
            main.__dict__["__spec__"] = None
        yield
    finally:
        if main is not None:
            main.__dict__.pop("__spec__", None)
            main.__dict__.update(saved)


def _as_actions(raw: Any, batch: int) -> np.ndarray:
    if hasattr(raw, "detach"):  # torch tensor
        raw = raw.detach().cpu().numpy()
    a = np.asarray(raw, dtype=np.float32)
    if a.shape != (batch, ACT_DIM):
        raise SambarError(f"act_fn returned actions of shape {a.shape}, expected ({batch}, {ACT_DIM})")
    if not np.isfinite(a).all():
        raise SambarError("act_fn returned NaN/inf actions")
    return np.clip(a, -1.0, 1.0)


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
    """Evaluate a batched policy on Meta-World v3.

    Envs step in ``workers`` processes, ``envs_per_worker`` episodes at a time each, in two
    half-batches per worker; this process calls ``act_fn`` once per half-batch step, and while it
    computes one half's actions the worker steps the other half, so the policy never stalls the
    physics (each worker claims the episodes of a contiguous task range first, so it compiles
    few task models, and steals from the others when done). Episode ``e`` of ``seed`` uses the
    layout of (``EVAL_STREAM``, task, seed, e), so results do not depend on ``workers`` or
    ``envs_per_worker``.

    Args:
        act_fn: ``act_fn(observations (B, 39) float32, instructions: list[str]) -> (B, 4)``
            (NumPy or a torch tensor); actions are clipped to [-1, 1].
        tasks: Task names or a spec for :func:`resolve_tasks`.
        episodes: Episodes per (task, seed).
        seeds: Evaluation seeds, or an int ``n`` for seeds ``0..n-1``.
        workers: Worker processes (capped at the number of episodes).
        progress: Called as ``progress(done_episodes, total_episodes)``.
        envs_per_worker: Env slots per worker. They step in two halves, double-buffered
            against the policy, so ``act_fn`` sees batches of up to ``envs_per_worker / 2``.
        torch_threads: If torch is imported, its intra-op threads during the rollout (restored
            after); 1 keeps the policy from competing with the env workers for the cores.
            ``None`` leaves it alone.
        stop_on_success: End an episode at its first success (the evaluation protocol). False
            runs every episode for 500 steps (success = succeeded at any step), which gives
            benchmarks the same per-step workload for every policy.

    Returns:
        :class:`Rollouts`, a ``dict[task][seed] -> list[bool]`` with lengths, goals and
        steps/s attached.

    Raises:
        SambarError: Bad arguments, an act_fn returning the wrong shape or NaN, or a worker
            failure (with the worker's last traceback line).
    """
    t_call = time.perf_counter()
    task_list = resolve_tasks(tasks)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if episodes < 1 or not seed_list or workers < 1 or envs_per_worker < 1:
        raise SambarError(
            f"need episodes >= 1, at least one seed, workers >= 1 and envs_per_worker >= 1 "
            f"(got episodes={episodes}, seeds={seed_list}, workers={workers}, "
            f"envs_per_worker={envs_per_worker})"
        )
    if len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
        raise SambarError(f"seeds must be distinct and >= 0, got {seed_list}")
    _metaworld()  # fail here, not in a worker, if metaworld is missing
    jobs = [(t, s, e) for t in range(len(task_list)) for s in seed_list for e in range(episodes)]
    n_workers = min(workers, len(jobs))
    n_slots = min(envs_per_worker, math.ceil(len(jobs) / n_workers))
    total_slots = n_workers * n_slots
    instructions = [INSTRUCTIONS[t] for t in task_list]

    ctx = _context()
    obs_raw = ctx.RawArray("f", total_slots * OBS_DIM)
    act_raw = ctx.RawArray("f", total_slots * ACT_DIM)
    obs_buf = np.frombuffer(obs_raw, dtype=np.float32).reshape(total_slots, OBS_DIM)
    act_buf = np.frombuffer(act_raw, dtype=np.float32).reshape(total_slots, ACT_DIM)
    segments = _segments(len(jobs), n_workers)
    cursors = ctx.Array("q", [a for a, _ in segments])

    success = np.zeros(len(jobs), dtype=bool)
    lengths = np.zeros(len(jobs), dtype=np.int64)
    goals: list[list[float]] = [[] for _ in jobs]
    done = 0
    policy_s = 0.0
    worker_clock: dict[str, float] = {}

    torch_mod = sys.modules.get("torch")
    prev_threads = None
    if torch_mod is not None and torch_threads is not None:
        prev_threads = torch_mod.get_num_threads()
        torch_mod.set_num_threads(torch_threads)

    procs, conns = [], []
    t_loop = None
    try:
        with _main_module_hidden():
            for w in range(n_workers):
                parent, child = ctx.Pipe()
                p = ctx.Process(
                    target=_worker_main,
                    args=(
                        child, w, w * n_slots, n_slots, jobs, task_list, cursors, segments, obs_raw, act_raw,
                        EVAL_STREAM, stop_on_success,
                    ),
                    daemon=True,
                    name=f"sambar-metaworld-{w}",
                )
                p.start()
                child.close()
                procs.append(p)
                conns.append(parent)
        base_of = {id(c): w * n_slots for w, c in enumerate(conns)}
        pending = list(conns)
        t_loop = time.perf_counter()
        while pending:
            for conn in mpc.wait(pending):
                try:
                    msg = conn.recv()
                except EOFError:
                    raise SambarError("a Meta-World worker exited unexpectedly") from None
                if msg[0] == "error":
                    last = msg[1].strip().splitlines()[-1]
                    raise SambarError(f"Meta-World worker failed: {last}")
                kind, finished = msg[0], msg[-2] if msg[0] == "done" else msg[-1]
                for j, ok, length, goal in finished:
                    success[j], lengths[j], goals[j] = ok, length, goal
                if finished:
                    done += len(finished)
                    if progress is not None:
                        progress(done, len(jobs))
                if kind == "done":
                    for k, v in msg[2].items():
                        worker_clock[k] = worker_clock.get(k, 0.0) + v
                    conn.send(("close",))
                    pending.remove(conn)
                    continue
                if kind == "idle":
                    continue
                _, active, task_ids, _ = msg
                rows = [base_of[id(conn)] + s for s in active]
                t0 = time.perf_counter()
                raw = act_fn(obs_buf[rows].copy(), [instructions[t] for t in task_ids])
                policy_s += time.perf_counter() - t0
                act_buf[rows] = _as_actions(raw, len(rows))
                conn.send(("act",))
        t_end = time.perf_counter()
        if done != len(jobs):  # would mean a scheduling bug; never report partial results as whole
            raise SambarError(f"Meta-World workers finished {done} of {len(jobs)} episodes")
    finally:
        for conn in conns:
            try:
                conn.send(("close",))
            except (OSError, ValueError):
                pass
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for conn in conns:
            conn.close()
        if prev_threads is not None:
            torch_mod.set_num_threads(prev_threads)

    out = Rollouts()
    out.lengths, out.goals = {}, {}
    for j, (t, s, e) in enumerate(jobs):
        name = task_list[t]
        out.setdefault(name, {}).setdefault(s, []).append(bool(success[j]))
        out.lengths.setdefault(name, {}).setdefault(s, []).append(int(lengths[j]))
        out.goals.setdefault(name, {}).setdefault(s, []).append(goals[j])
    out.steps = int(lengths.sum())
    out.seconds = t_end - (t_loop or t_end)
    out.wall_seconds = time.perf_counter() - t_call
    out.steps_per_second = out.steps / out.seconds if out.seconds > 0 else 0.0
    out.workers, out.envs_per_worker = n_workers, n_slots
    out.policy_seconds = policy_s
    out.worker_seconds = {k: round(v, 3) for k, v in worker_clock.items()}  # summed over workers
    return out


def default_workers() -> int:
    """Worker processes to use by default: one per available core."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)
