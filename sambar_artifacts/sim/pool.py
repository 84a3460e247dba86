"""A process pool of suite envs with shared-memory observations, stepping against a batched actor.

Envs step in worker processes, a few env *slots* each, in two half-batches per worker; this
process calls the actor once per half-batch step, and while it computes one half's actions the
worker steps the other half, so the policy never stalls the physics. Observations of any
feature dict (float vectors as float32, uint8 images) and the actions travel through shared
memory; the pipes carry only slot lists and finished episodes. Each worker first claims the
episodes of a contiguous task range (few env builds), then steals from the others.

When a slot starts a new episode, the actor's ``reset(slot)`` is called before its next
``select_action``, so a chunking policy's action queue never spills into the next episode.
"""

from __future__ import annotations

import collections
import contextlib
import math
import multiprocessing as mp
import multiprocessing.connection as mpc
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SambarError
from ..policies.base import ACTION, Actor, FeatureType, PolicyFeature
from .base import Suite

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Slot:
    """Storage layout of one observation feature per env slot."""

    key: str
    shape: tuple[int, ...]
    dtype: str  # "f" float32 or "B" uint8 (multiprocessing typecodes)

    @property
    def numpy_dtype(self) -> type:
        return np.float32 if self.dtype == "f" else np.uint8


def storage_layout(features: dict[str, PolicyFeature]) -> list[Slot]:
    """Per-slot buffers for a suite's observation features: images ``(C,H,W)`` stored uint8 ``(H,W,C)``."""
    out = []
    for key, f in features.items():
        if key == ACTION:
            continue
        if f.type is FeatureType.VISUAL:
            c, h, w = f.shape
            out.append(Slot(key, (h, w, c), "B"))
        else:
            out.append(Slot(key, tuple(f.shape), "f"))
    return out


def _views(raws: dict[str, Any], layout: list[Slot], total: int) -> dict[str, np.ndarray]:
    return {s.key: np.frombuffer(raws[s.key], dtype=s.numpy_dtype).reshape(total, *s.shape) for s in layout}


def segments(n_jobs: int, n_workers: int) -> list[tuple[int, int]]:
    """Split the (task-major) job list into one contiguous segment per worker."""
    edges = [round(i * n_jobs / n_workers) for i in range(n_workers + 1)]
    return list(zip(edges[:-1], edges[1:]))


def _claim(cursors, segs: list[tuple[int, int]], worker: int) -> int:
    """Next job for ``worker``: from its own segment, else taken from the others (work stealing)."""
    n = len(segs)
    with cursors.get_lock():
        for k in range(n):
            seg = (worker + k) % n
            j = cursors[seg]
            if j < segs[seg][1]:
                cursors[seg] = j + 1
                return j
    return -1


@dataclass
class _WorkerArgs:
    suite: Suite
    worker: int
    base: int
    n_slots: int
    total_slots: int
    jobs: list[tuple[int, int, int]]
    tasks: list[str]
    segments: list[tuple[int, int]]
    layout: list[Slot]
    act_dim: int
    render: bool
    stop_on_success: bool


def _worker_main(conn, args: _WorkerArgs, cursors, obs_raws, act_raw) -> None:
    """Worker loop: own ``n_slots`` env slots; claim jobs (see :func:`_claim`); step on command.

    Protocol, per slot group: the worker sends ``("obs", active_slots, job_ids, finished)`` with
    the observations in shared-memory rows ``base + slot``, and the main process answers
    ``("act",)`` once those rows' actions are in shared memory (replies come in FIFO order).
    ``finished`` lists ``(job, success, length, info)`` of episodes that just ended; a group
    that ran out of jobs reports its last ones with ``("idle", finished)``. At the end the
    worker sends ``("done", finished, clock)`` and waits for ``("close",)``. Errors are sent as
    ``("error", traceback)``.
    """
    envs: list[Any] = [None] * args.n_slots
    try:
        suite, base, jobs, tasks = args.suite, args.base, args.jobs, args.tasks
        obs_buf = _views(obs_raws, args.layout, args.total_slots)
        act_buf = np.frombuffer(act_raw, dtype=np.float32).reshape(args.total_slots, args.act_dim)
        env_task = [-1] * args.n_slots
        job_of = [-1] * args.n_slots
        steps = [0] * args.n_slots
        limit = [0] * args.n_slots
        succeeded = [False] * args.n_slots
        # Where a worker's time goes: building envs, resetting them, stepping, waiting for actions.
        clock = {"build": 0.0, "reset": 0.0, "step": 0.0, "wait": 0.0}

        def write(slot: int, obs: dict[str, np.ndarray]) -> None:
            for s in args.layout:
                obs_buf[s.key][base + slot] = obs[s.key]

        def start(slot: int) -> bool:
            j = _claim(cursors, args.segments, args.worker)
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
                envs[slot] = suite.make_env(tasks[t], render=args.render)  # jobs are task-major: slots rarely switch
                clock["build"] += time.perf_counter() - t0
                env_task[slot] = t
                limit[slot] = suite.max_steps(tasks[t])
            t0 = time.perf_counter()
            write(slot, envs[slot].reset(seed, ep))
            clock["reset"] += time.perf_counter() - t0
            job_of[slot], steps[slot], succeeded[slot] = j, 0, False
            return True

        def info_of(slot: int) -> dict:
            fn = getattr(envs[slot], "episode_info", None)
            return dict(fn()) if fn is not None else {}

        for s in range(args.n_slots):
            start(s)
        # Two groups of slots, double-buffered: while the main process computes one group's
        # actions, this worker steps the other group, so neither side waits for the other.
        half = (args.n_slots + 1) // 2
        groups = [g for g in (list(range(half)), list(range(half, args.n_slots))) if g]
        finished: list[tuple[int, bool, int, dict]] = []
        queue: collections.deque = collections.deque()

        def send_group(g: int) -> None:
            active = [s for s in groups[g] if job_of[s] >= 0]
            if active:
                conn.send(("obs", active, [job_of[s] for s in active], finished[:]))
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
                obs, ok, done = envs[s].step(act_buf[base + s])
                steps[s] += 1
                write(s, obs)
                succeeded[s] = succeeded[s] or bool(ok)
                if (succeeded[s] and args.stop_on_success) or done or steps[s] >= limit[s]:
                    finished.append((job_of[s], succeeded[s], steps[s], info_of(s)))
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
        for env in envs:
            if env is not None:
                try:
                    env.close()
                except Exception:
                    pass


def _context(preload: Sequence[str]) -> mp.context.BaseContext:
    # forkserver: workers fork from a clean server that already imported the simulator (fast
    # start, no fork of this possibly multi-threaded process, e.g. torch or a progress bar thread).
    if sys.platform != "win32" and "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__, *preload])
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


def as_actions(raw: Any, batch: int, act_dim: int) -> np.ndarray:
    """An actor's output as checked, clipped float32 ``(batch, act_dim)``."""
    if hasattr(raw, "detach"):  # torch tensor
        raw = raw.detach().cpu().numpy()
    a = np.asarray(raw, dtype=np.float32)
    if a.shape != (batch, act_dim):
        raise SambarError(f"the actor returned actions of shape {a.shape}, expected ({batch}, {act_dim})")
    if not np.isfinite(a).all():
        raise SambarError("the actor returned NaN/inf actions")
    return np.clip(a, -1.0, 1.0)


@dataclass
class PoolResult:
    """What :func:`run_pool` measured; per job: success, length, env info."""

    success: np.ndarray
    lengths: np.ndarray
    infos: list[dict]
    seconds: float
    policy_seconds: float
    worker_seconds: dict[str, float]
    workers: int
    envs_per_worker: int


def plan_slots(n_jobs: int, workers: int, envs_per_worker: int, max_slots: int | None) -> tuple[int, int]:
    """(workers, slots per worker) for ``n_jobs`` episodes, at most ``max_slots`` slots in all."""
    n_workers = min(workers, n_jobs)
    if max_slots is not None:
        n_workers = min(n_workers, max_slots)
    n_slots = min(envs_per_worker, math.ceil(n_jobs / n_workers))
    if max_slots is not None:
        n_slots = max(1, min(n_slots, max_slots // n_workers))
    return n_workers, n_slots


def run_pool(
    suite: Suite,
    actor: Actor | Callable[[int], Actor],
    tasks: list[str],
    instructions: list[str],
    jobs: list[tuple[int, int, int]],
    *,
    workers: int,
    envs_per_worker: int,
    render: bool = False,
    stop_on_success: bool = True,
    progress: Progress | None = None,
) -> PoolResult:
    """Run ``jobs`` = ``(task index, seed, episode)`` in worker processes against ``actor``.

    Args:
        suite: The suite (it travels to the workers by name).
        actor: An :class:`Actor` (its ``num_envs`` caps the slots) or a factory
            ``num_envs -> Actor`` called once the slot count is known.
        tasks: Task names; ``instructions[t]`` is what the actor is told for task ``t``.
        jobs: Task-major episodes to run.
        workers: Worker processes (capped at the number of jobs).
        envs_per_worker: Env slots per worker (two half-batches each).
        render: Ask the envs for image observations.
        stop_on_success: End an episode at its first success.
        progress: Called as ``progress(done_episodes, total_episodes)``.

    Raises:
        SambarError: A bad actor output or a worker failure (with its last traceback line).
    """
    features = suite.features(render)
    layout = storage_layout(features)
    act_dim = int(features[ACTION].shape[0])
    max_slots = actor.num_envs if isinstance(actor, Actor) else None
    n_workers, n_slots = plan_slots(len(jobs), workers, envs_per_worker, max_slots)
    total_slots = n_workers * n_slots
    if not isinstance(actor, Actor):
        actor = actor(total_slots)
    ctx = _context(suite.preload)
    obs_raws = {s.key: ctx.RawArray(s.dtype, total_slots * int(np.prod(s.shape))) for s in layout}
    act_raw = ctx.RawArray("f", total_slots * act_dim)
    obs_buf = _views(obs_raws, layout, total_slots)
    act_buf = np.frombuffer(act_raw, dtype=np.float32).reshape(total_slots, act_dim)
    segs = segments(len(jobs), n_workers)
    cursors = ctx.Array("q", [a for a, _ in segs])

    success = np.zeros(len(jobs), dtype=bool)
    lengths = np.zeros(len(jobs), dtype=np.int64)
    infos: list[dict] = [{} for _ in jobs]
    slot_job = [-1] * total_slots  # the episode each slot last acted in; a change means reset
    done, policy_s = 0, 0.0
    worker_clock: dict[str, float] = {}
    procs, conns = [], []
    t_loop = time.perf_counter()
    actor.reset(None)
    try:
        with _main_module_hidden():
            for w in range(n_workers):
                parent, child = ctx.Pipe()
                args = _WorkerArgs(suite, w, w * n_slots, n_slots, total_slots, jobs, tasks, segs, layout, act_dim, render, stop_on_success)
                p = ctx.Process(target=_worker_main, args=(child, args, cursors, obs_raws, act_raw), daemon=True, name=f"sambar-{suite.name}-{w}")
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
                    raise SambarError(f"a {suite.name} worker exited unexpectedly") from None
                if msg[0] == "error":
                    last = msg[1].strip().splitlines()[-1]
                    raise SambarError(f"{suite.name} worker failed: {last}")
                kind, finished = msg[0], msg[-2] if msg[0] == "done" else msg[-1]
                for j, ok, length, info in finished:
                    success[j], lengths[j], infos[j] = ok, length, info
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
                _, active, job_ids, _ = msg
                rows = [base_of[id(conn)] + s for s in active]
                for r, j in zip(rows, job_ids):
                    if slot_job[r] != j:
                        actor.reset(r)
                        slot_job[r] = j
                t0 = time.perf_counter()
                obs = {k: v[rows] for k, v in obs_buf.items()}  # fancy indexing copies
                raw = actor.select_action(obs, [instructions[jobs[j][0]] for j in job_ids], env_indices=rows)
                policy_s += time.perf_counter() - t0
                act_buf[rows] = as_actions(raw, len(rows), act_dim)
                conn.send(("act",))
        t_end = time.perf_counter()
        if done != len(jobs):  # would mean a scheduling bug; never report partial results as whole
            raise SambarError(f"{suite.name} workers finished {done} of {len(jobs)} episodes")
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
    return PoolResult(success, lengths, infos, t_end - t_loop, policy_s, {k: round(v, 3) for k, v in worker_clock.items()}, n_workers, n_slots)
