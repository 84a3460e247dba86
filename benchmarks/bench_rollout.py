"""Env steps/s of Meta-World rollouts: scripted expert vs a batched torch MLP through ``evaluate``.

Every configuration runs the same workload — the same tasks, goals and full 500-step episodes
(``stop_on_success=False``) — so per-step costs are comparable:

    expert-serial     scripted expert in a plain loop, one process (the raw env rate, 1 core)
    expert-evaluate   scripted expert as a batched act_fn through ``evaluate`` (env workers)
    mlp-evaluate      a 2x256 torch MLP as a batched act_fn through ``evaluate``
    mlp-evaluate-tN   the same with torch left at its default thread count

The headline ratio is mlp-evaluate / expert-evaluate (target >= 0.8: the policy call must not
be what limits evaluation). Writes docs/benchmarks-rollout.md with the numbers of this run.

Usage: python benchmarks/bench_rollout.py [--tasks mt10] [--episodes 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sambar_artifacts.sim import metaworld as mw
from _common import cpu_model  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

ROOT = Path(__file__).resolve().parents[1]


def expert_serial(tasks: list[str], episodes: int, seed: int) -> tuple[int, float]:
    """The scripted expert in one process, same goals and episode lengths as ``evaluate``."""
    steps, t0 = 0, time.perf_counter()
    for task in tasks:
        env, policy = mw.make_env(task), mw.expert_policy(task)
        for ep in range(episodes):
            obs, _ = mw.reset_env(env, task, "eval", seed, ep)
            for _ in range(mw.MAX_EPISODE_STEPS):
                obs, _r, _term, trunc, _info = env.step(np.clip(policy(obs), -1, 1))
                steps += 1
                if trunc:
                    break
        env.close()
    return steps, time.perf_counter() - t0


def expert_serial_parallel(tasks: list[str], episodes: int, seed: int, procs: int) -> tuple[int, float]:
    """``procs`` copies of :func:`expert_serial` at once: what the cores give with no policy/IPC."""
    ctx = mp.get_context("forkserver")
    with cf.ProcessPoolExecutor(procs, mp_context=ctx) as pool:
        list(pool.map(_noop, range(procs)))  # start the processes before timing
        t0 = time.perf_counter()
        outs = list(pool.map(expert_serial, [tasks] * procs, [episodes] * procs, [seed] * procs))
        sec = time.perf_counter() - t0
    return sum(o[0] for o in outs), sec


def _noop(_: int) -> None:
    import sambar_artifacts.sim.metaworld  # noqa: F401


def make_mlp_act_fn(seed: int = 0):
    """A 39 -> 256 -> 256 -> 4 MLP (tanh head) as a batched act_fn; instructions are ignored."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(mw.OBS_DIM, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, mw.ACT_DIM), torch.nn.Tanh(),
    ).eval()

    def act(observations: np.ndarray, instructions: list[str]) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(observations)).numpy()

    return act


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="mt10")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task (500 steps each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--envs-per-worker", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks-rollout.md")
    args = ap.parse_args(argv)
    tasks = mw.resolve_tasks(args.tasks)
    kw = dict(episodes=args.episodes, seeds=[args.seed], workers=args.workers,
              envs_per_worker=args.envs_per_worker, stop_on_success=False)

    load_start = os.getloadavg()
    # Warm-up: start the forkserver (imports metaworld once) so no configuration pays for it.
    mw.evaluate(mw.ExpertActFn(), tasks[:1], episodes=1, seeds=[args.seed], workers=args.workers)

    # This machine is shared and its throughput drifts by 1.5x within a minute, so the
    # configurations run interleaved, --repeats times, and the table reports medians; the
    # ratio is the median of the per-round ratios (paired, so drift between rounds cancels).
    n_threads = torch.get_num_threads()
    t_name = f"mlp-evaluate-t{n_threads}"
    configs = [
        ("expert-evaluate", mw.ExpertActFn, 1),
        ("mlp-evaluate", make_mlp_act_fn, 1),
        (t_name, make_mlp_act_fn, None),
    ]
    par_name = f"expert-serial-x{args.workers}"
    runs: dict[str, list] = {"expert-serial": [], par_name: []}
    runs.update({name: [] for name, *_ in configs})
    for rnd in range(args.repeats):
        steps, sec = expert_serial(tasks, args.episodes, args.seed)
        runs["expert-serial"].append({"steps": steps, "seconds": sec, "rate": steps / sec})
        steps, sec = expert_serial_parallel(tasks, args.episodes, args.seed, args.workers)
        runs[par_name].append({"steps": steps, "seconds": sec, "rate": steps / sec,
                               "where": f"{args.workers} processes"})
        for name, factory, threads in configs:
            r = mw.evaluate(factory(), tasks, torch_threads=threads, **kw)
            runs[name].append({"steps": r.steps, "seconds": r.seconds, "rate": r.steps_per_second,
                               "policy": r.policy_seconds, "workers": r.worker_seconds,
                               "where": f"{r.workers} workers x {r.envs_per_worker} envs"})
        print(f"round {rnd + 1}: " + ", ".join(f"{k} {v[-1]['rate']:.0f}" for k, v in runs.items()), flush=True)
    assert torch.get_num_threads() == n_threads

    def med(name: str, key: str = "rate") -> float:
        return statistics.median(x[key] for x in runs[name])

    def paired(a: str, b: str) -> list[float]:
        return [x["rate"] / y["rate"] for x, y in zip(runs[a], runs[b])]

    ratio_r = paired("mlp-evaluate", "expert-evaluate")
    ratio = statistics.median(ratio_r)
    ratio_serial = statistics.median(paired("mlp-evaluate", "expert-serial"))
    t_ratio_r = paired(t_name, "mlp-evaluate")
    speedup = statistics.median(paired("expert-evaluate", "expert-serial"))
    print(f"ratio mlp/expert (evaluate) = {ratio:.2f} (rounds {', '.join(f'{x:.2f}' for x in ratio_r)})")

    load_end = os.getloadavg()
    # Policy cost alone, for the write-up: one act_fn call at the evaluate batch size.
    act = make_mlp_act_fn()
    batch = np.random.default_rng(0).normal(size=((args.envs_per_worker + 1) // 2, mw.OBS_DIM)).astype(np.float32)
    torch.set_num_threads(1)
    for _ in range(50):
        act(batch, [])
    t0 = time.perf_counter()
    for _ in range(500):
        act(batch, [])
    per_call_us = (time.perf_counter() - t0) / 500 * 1e6
    torch.set_num_threads(n_threads)

    cpu = cpu_model()
    import mujoco

    lines = [
        "# Rollout throughput: scripted expert vs batched MLP policy",
        "",
        "Generated by `benchmarks/bench_rollout.py` (one run; numbers below are from that run).",
        "",
        f"- Machine: {os.cpu_count()} cores ({cpu}), no GPU; Python {platform.python_version()}, "
        f"torch {torch.__version__}, mujoco {mujoco.__version__}, metaworld 3.1.1",
        f"- 1-minute load average at start / end: {load_start[0]:.1f} / {load_end[0]:.1f} "
        f"(on {os.cpu_count()} cores; anything above ~{os.cpu_count() + 1} means other jobs shared "
        "the machine and absolute rates are low; the paired ratios are the robust numbers)",
        f"- Workload per configuration: {len(tasks)} tasks ({args.tasks}) x {args.episodes} episodes, "
        f"evaluation goals of seed {args.seed}, every episode run to 500 steps "
        "(`stop_on_success=False`), i.e. the same env work for every policy",
        f"- `evaluate`: {args.workers} env worker processes x {args.envs_per_worker} envs each; "
        "the policy runs batched in the main process, one call per half-batch (each worker steps "
        "one half of its envs while the policy computes the other half's actions)",
        "",
        f"Each configuration ran {args.repeats} times, interleaved; medians (min-max over rounds):",
        "",
        "| configuration | where | env steps | seconds | steps/s | act_fn s | worker build / reset / step / wait s |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for name, rs in runs.items():
        rates = [x["rate"] for x in rs]
        where = rs[0].get("where", "1 process")
        pol = f"{med(name, 'policy'):.2f}" if "policy" in rs[0] else ""
        wk = ""
        if rs[0].get("workers"):
            w = {k: statistics.median(x["workers"][k] for x in rs) for k in ("build", "reset", "step", "wait")}
            wk = " / ".join(f"{w[k]:.2f}" for k in ("build", "reset", "step", "wait"))
        lines.append(
            f"| {name} | {where} | {rs[0]['steps']} | {med(name, 'seconds'):.2f} | "
            f"{statistics.median(rates):.0f} ({min(rates):.0f}-{max(rates):.0f}) | {pol} | {wk} |"
        )
    lines += [
        "",
        f"**Ratio mlp-evaluate / expert-evaluate = {ratio:.2f}** (target >= 0.8; per round: "
        + ", ".join(f"{x:.2f}" for x in ratio_r) + ").",
        "",
        f"- mlp-evaluate / expert-serial (the scripted expert in a single-process loop) = {ratio_serial:.2f}; "
        f"expert-evaluate / expert-serial = {speedup:.2f}. `{par_name}` ({args.workers} independent "
        f"serial loops at once, no policy process, no IPC) is the ceiling for {args.workers} workers on "
        f"this machine: {statistics.median(paired(par_name, 'expert-serial')):.2f}x one process.",
        "- Per-step physics is not identical across policies: the expert grasps and pushes (contacts), "
        "the untrained MLP mostly flails, so its steps are somewhat cheaper; `step` seconds show it.",
        f"- One MLP act_fn call (batch {len(batch)}, 1 torch thread): {per_call_us:.0f} us, against "
        f"~{1e6 / med('expert-serial') * len(batch):.0f} us of physics for that batch's env steps.",
        f"- torch threads: `{t_name}` (torch's default of {n_threads} intra-op threads in the main process) "
        f"ran at " + ", ".join(f"{x:.2f}" for x in t_ratio_r) + "x the 1-thread rate per round. "
        "`evaluate` therefore sets torch to 1 thread during rollouts (`torch_threads=1`, restored "
        "afterwards): the env workers already use every core, and intra-op threads spinning in "
        "the main process take cycles from them while a 2x256 MLP at batch of 4 gains nothing.",
        "- `worker` seconds are summed over workers: build = env construction (first MuJoCo "
        "compile of a task's XML per worker, then copies), wait = time a worker waited for actions.",
        "",
        f"Command: `{' '.join([Path(sys.executable).name, 'benchmarks/bench_rollout.py', *(argv if argv is not None else sys.argv[1:])])}`",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
