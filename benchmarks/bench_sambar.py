"""SAMBAR bookkeeping benchmark: the cost of the constraint next to the optimizer it rides on.

Four measurements, each a ratio of two sides timed back to back in this one run (the sides take
turns, the order reversed every other round, and their medians are compared), on three models:

- ``mlp-gaussian``: the built-in policy (Meta-World state 39-D, 4-D actions, hidden [256, 256],
  94k parameters), on ``family.dataset`` batches of 64 with ``family.loss``;
- ``mlp-21m``: a 21.6M-parameter ReLU MLP 256 → 6 × 2048 → 32, batch 64, MSE loss;
- ``stack-100m``: a 101M-parameter "transformer-ish" stack of Linear layers, fp32: input
  projection 256 → 1024, 12 pre-LayerNorm residual MLP blocks 1024 → 4096 → 1024 (GELU), head
  1024 → 32; 64 rows per batch, MSE loss. Skipped with ``--quick``.

1. bookkeeping: ``Sambar.augment_gradients()`` + ``Sambar.dual_update()`` vs
   ``torch.optim.AdamW.step()`` (default settings: on CPU the single-tensor implementation), both
   timed inside the same training steps. Goal ≤ 1.0×. The default (eager) Sambar and, on the
   large models, the opt-in ``Sambar(..., fused=True)``.
2. whole step: zero_grad + forward + backward + augment + AdamW step + dual update vs the same
   without Sambar, interleaved with the steps of 1 (the issue asks for the built-in policy and
   the 100M model; the 21M rows are for information).
3. memory: the bytes of Sambar's state (u, θ*, q, anything else kept) over the parameters' bytes, fp32 and
   ``state_dtype=torch.bfloat16``, eager and fused (goal ≤ 3 fp32 copies), and the RSS growth
   and peaks of a fresh child process when Sambar is constructed and run, next to AdamW's.
4. importance: ``estimate_importance(granularity="batch")`` samples/s vs a plain
   ``zero_grad`` + ``loss.backward()`` loop over the same batches (goal ≥ 0.9×); the per-sample
   granularity (layer-wise hooks) is reported for information (``bench_importance.py`` has more).

Threads follow ``finetune.train_stage``'s rule (``threads_for``: 1 thread under 2M parameters,
torch's default otherwise); the large models are also measured at 1 thread, because on a shared
machine multi-threaded elementwise kernels wait for descheduled worker threads and their times
scatter widely.

    python benchmarks/bench_sambar.py                 # all three models (about 5 minutes on 2 cores)
    python benchmarks/bench_sambar.py --quick         # without the 100M model
    python benchmarks/bench_sambar.py --write-docs    # also write the section of docs/benchmarks-sambar.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from _common import cpu_model, reset_hwm, trim  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

DOC_PATH = ROOT / "docs" / "benchmarks-sambar.md"
SECTION = "## SAMBAR bookkeeping"
MB = 1 << 20
BATCH = 64


# ---------------------------------------------------------------------------- models
class MSEModel(nn.Module):
    """A net plus its loss on {"x", "y"} batches."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def mse_loss(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return nn.functional.mse_loss(model(batch["x"]), batch["y"])


class Block(nn.Module):
    def __init__(self, d: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.up = nn.Linear(d, hidden)
        self.down = nn.Linear(hidden, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.down(nn.functional.gelu(self.up(self.norm(x))))


def build(name: str, seed: int = 0):
    """(model, loss_fn, make_batch(rng) -> batch) for a model name."""
    torch.manual_seed(seed)
    if name == "mlp-gaussian":
        from sambar_artifacts.data import DemoSet
        from sambar_artifacts.policies import FeatureType, PolicyFeature, get_family

        family = get_family("mlp-gaussian")
        features = {"observation.state": PolicyFeature(FeatureType.STATE, (39,)), "action": PolicyFeature(FeatureType.ACTION, (4,))}
        model = family.build(family.default_config(features))
        words = ["reach", "push", "pick", "place", "open", "close", "drawer", "door", "window", "button", "the", "red", "puck"]

        def make_batch(rng: np.random.Generator):
            obs = rng.standard_normal((BATCH, 39)).astype(np.float32)
            act = rng.uniform(-1, 1, (BATCH, 4)).astype(np.float32)
            instr = [" ".join(rng.choice(words, 4)) for _ in range(BATCH)]
            table = list(dict.fromkeys(instr))
            # One frame per episode: the batch is every frame of a tiny demo set.
            demo = DemoSet(obs, act, np.arange(BATCH), np.array([table.index(s) for s in instr]), table)
            return family.batches(model, demo)[torch.arange(BATCH)]

        return model, family.loss, make_batch
    if name == "mlp-21m":
        sizes = [256] + [2048] * 6 + [32]
        layers: list[nn.Module] = []
        for a, b in zip(sizes, sizes[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        model = MSEModel(nn.Sequential(*layers[:-1]))
        d_in, d_out = 256, 32
    elif name == "stack-100m":
        d, hidden = 1024, 4096
        model = MSEModel(nn.Sequential(nn.Linear(256, d), *[Block(d, hidden) for _ in range(12)], nn.LayerNorm(d), nn.Linear(d, 32)))
        d_in, d_out = 256, 32
    else:
        raise ValueError(name)

    def make_batch(rng: np.random.Generator):
        return {"x": torch.from_numpy(rng.standard_normal((BATCH, d_in)).astype(np.float32)),
                "y": torch.from_numpy(rng.standard_normal((BATCH, d_out)).astype(np.float32))}

    return model, mse_loss, make_batch


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def default_threads(model: nn.Module) -> int:
    """The thread count finetune.train_stage would use (its threads_for rule)."""
    return 1 if n_params(model) < 2_000_000 else torch.get_num_threads()


def sambar_inputs(model: nn.Module, seed: int = 1):
    """θ* (the current weights plus a small drift, so θ − θ* ≠ 0), Ω̄ and Ω (positive, varied)."""
    g = torch.Generator().manual_seed(seed)
    named = {k: p for k, p in model.named_parameters() if p.requires_grad}
    anchor = {k: p.detach() + 1e-3 * torch.randn(p.shape, generator=g) for k, p in named.items()}
    prior = {k: torch.rand(p.shape, generator=g).square_().mul_(1e-4) for k, p in named.items()}
    task = {k: torch.rand(p.shape, generator=g).square_().mul_(1e-4) for k, p in named.items()}
    return anchor, prior, task


# ---------------------------------------------------------------------------- timing
def interleaved(fa, fb, reps: int, inner: int = 1, warmup: int = 1) -> tuple[list[float], list[float]]:
    """Per-call seconds of fa and fb, alternating A B B A A B ... (``inner`` calls per sample)."""
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []

    def once(f, out):
        t0 = time.perf_counter()
        for _ in range(inner):
            f()
        out.append((time.perf_counter() - t0) / inner)

    for r in range(reps):
        if r % 2 == 0:
            once(fa, ta)
            once(fb, tb)
        else:
            once(fb, tb)
            once(fa, ta)
    return ta, tb


def med(xs: list[float]) -> float:
    return statistics.median(xs)


def spread(ta: list[float], tb: list[float]) -> str:
    """Range of the pairwise ratios b/a, as 'lo–hi'."""
    rs = sorted(b / a for a, b in zip(ta, tb))
    return f"{rs[0]:.2f}–{rs[-1]:.2f}"


def fmt_s(s: float) -> str:
    return f"{s * 1e3:.3f} ms" if s < 0.01 else f"{s * 1e3:.1f} ms" if s < 10 else f"{s:.2f} s"


# ---------------------------------------------------------------------------- 1 + 2: time
def bench_time(name: str, threads: int, reps: int, fused: bool) -> dict:
    """Training steps with and without Sambar, interleaved; the SAMBAR steps time their parts.

    One model and one AdamW; a plain step, a step with the eager Sambar and (``fused``) one with
    ``Sambar(fused=True)`` take turns (order reversed every other round). In the SAMBAR steps,
    ``augment_gradients`` + ``dual_update`` and ``opt.step()`` are timed separately, so the
    bookkeeping ratio compares the two within the same steps, with the allocator and caches in
    the state a training loop leaves them in.
    """
    from sambar_artifacts.sambar import Sambar

    model, loss_fn, make_batch = build(name)
    rng = np.random.default_rng(0)
    batch = make_batch(rng)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-4)
        model.train()
        anchor, prior, task = sambar_inputs(model)
        variants = {"eager": Sambar(model, anchor, prior, task, rho=0.02)}
        if fused:
            variants["fused"] = Sambar(model, anchor, prior, task, rho=0.02, fused=True)
        del anchor, prior, task
        gc.collect()
        times: dict[str, list[float]] = {"plain": []}
        parts: dict[str, dict[str, list[float]]] = {}
        for v in variants:
            times[v] = []
            parts[v] = {"book": [], "adamw": []}
        plain_adamw: list[float] = []

        def step(v: str, record: bool) -> None:
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss_fn(model, batch).backward()  # noqa: F821 (step runs before `del model` below)
            s = variants.get(v)
            t1 = time.perf_counter()
            if s is not None:
                s.augment_gradients()
            t2 = time.perf_counter()
            opt.step()
            t3 = time.perf_counter()
            if s is not None:
                s.dual_update()
            t4 = time.perf_counter()
            if record:
                times[v].append(t4 - t0)
                if s is None:
                    plain_adamw.append(t3 - t2)
                else:
                    parts[v]["book"].append((t2 - t1) + (t4 - t3))
                    parts[v]["adamw"].append(t3 - t2)

        order = ["plain", *variants]
        compile_s = None
        for v in order:  # warm-up (the fused variant compiles here)
            t0 = time.perf_counter()
            step(v, False)
            if v == "fused":
                compile_s = time.perf_counter() - t0
            step(v, False)
        for r in range(reps):
            for v in order if r % 2 == 0 else order[::-1]:
                step(v, True)
        out = {"model": name, "params": n_params(model), "threads": threads, "n": reps, "plain_step_s": med(times["plain"]),
               "plain_adamw_s": med(plain_adamw), "variants": {}, "compile_s": compile_s}
        for v, s in variants.items():
            book, adamw = parts[v]["book"], parts[v]["adamw"]
            out["variants"][v] = {
                "book_s": med(book), "adamw_s": med(adamw), "ratio": med(book) / med(adamw), "spread": spread(adamw, book),
                "step_s": med(times[v]), "step_ratio": med(times[v]) / med(times["plain"]), "step_spread": spread(times["plain"], times[v]),
                "fused_active": bool(getattr(s, "fused", False)),
            }
        return out
    finally:
        torch.set_num_threads(before)
        del model
        gc.collect()


# ---------------------------------------------------------------------------- 3: memory
def state_bytes(name: str) -> dict:
    """Sambar's state bytes over the parameter bytes, fp32 and bf16 state."""
    from sambar_artifacts.sambar import Sambar

    model, _, _ = build(name)
    pbytes = sum(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
    largest = max(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
    anchor, prior, task = sambar_inputs(model)
    out = {"model": name, "params": n_params(model), "param_bytes": pbytes, "largest_param_bytes": largest}
    for label, dtype, fused in (("fp32", torch.float32, False), ("bf16", torch.bfloat16, False), ("fp32 fused", torch.float32, True),
                                ("bf16 fused", torch.bfloat16, True)):
        s = Sambar(model, anchor, prior, task, state_dtype=dtype, fused=fused)
        parts = {
            "u": sum(t.numel() * t.element_size() for t in s._u.values()),
            "anchor": sum(t.numel() * t.element_size() for t in s._anchor.values()),
            "q": sum(t.numel() * t.element_size() for t in (s._q or {}).values()),
            # Tensors Sambar keeps between steps beyond u, θ* and q (none since the drift buffer became transient).
            "scratch": sum(v.numel() * v.element_size() for v in vars(s).values() if isinstance(v, torch.Tensor)),
        }
        out[label + " transient"] = s._buffer_numel * 4 / pbytes
        out[label] = {k: v / pbytes for k, v in parts.items()} | {"total": sum(parts.values()) / pbytes, "total_bytes": sum(parts.values())}
        del s
    return out


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return -1


def child(spec: dict) -> None:
    """RSS growth of AdamW's first step, then of constructing and running Sambar (JSON line)."""
    from sambar_artifacts.sambar import Sambar

    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[spec["state"]]
    model, loss_fn, make_batch = build(spec["model"])
    batch = make_batch(np.random.default_rng(0))
    params = [p for p in model.parameters() if p.requires_grad]
    pbytes = sum(p.numel() * p.element_size() for p in params)
    opt = torch.optim.AdamW(params, lr=1e-4)
    loss_fn(model, batch).backward()
    trim()
    r0 = _status_kb("VmRSS")
    opt.step()
    opt.zero_grad(set_to_none=False)  # keep the gradients allocated: a steady-state step
    trim()
    r1 = _status_kb("VmRSS")
    anchor, prior, task = sambar_inputs(model)  # inputs the caller owns (a bundle's tensors)
    trim()
    r2 = _status_kb("VmRSS")

    def steps(sambar=None) -> None:
        for _ in range(2):
            opt.zero_grad(set_to_none=False)
            loss_fn(model, batch).backward()
            if sambar is not None:
                sambar.augment_gradients()
            opt.step()
            if sambar is not None:
                sambar.dual_update()

    reset = reset_hwm()
    steps()
    plain_peak = _status_kb("VmHWM") - r2  # a plain step's own transients (backward, AdamW's temporaries)
    trim()
    reset_hwm()
    sambar = Sambar(model, anchor, prior, task, state_dtype=dtype)
    construct_peak = _status_kb("VmHWM") - r2
    reset_hwm()
    steps(sambar)
    step_peak = _status_kb("VmHWM") - r2
    trim()
    r3 = _status_kb("VmRSS")
    print(json.dumps({"param_bytes": pbytes, "adamw_kb": r1 - r0, "sambar_kb": r3 - r2, "hwm_reset": reset,
                      "plain_peak_kb": plain_peak if reset else None, "construct_peak_kb": construct_peak if reset else None,
                      "step_peak_kb": step_peak if reset else None}))


def run_child(spec: dict) -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    r = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"child {spec} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------- 4: importance
def bench_importance(name: str, threads: int, n_batches: int, reps: int, sample_n: int) -> dict:
    from sambar_artifacts.importance import estimate_importance

    model, loss_fn, make_batch = build(name)
    rng = np.random.default_rng(0)
    batches = [make_batch(rng) for _ in range(n_batches)]
    model.train()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        def plain():
            for b in batches:
                model.zero_grad(set_to_none=True)
                loss_fn(model, b).backward()
            model.zero_grad(set_to_none=True)

        def fisher():
            estimate_importance(model, loss_fn, batches, granularity="batch")

        ta, tb = interleaved(plain, fisher, reps)
        samples = n_batches * BATCH
        out = {"model": name, "params": n_params(model), "threads": threads, "batches": n_batches,
               "plain_sps": samples / med(ta), "batch_sps": samples / med(tb), "ratio": med(ta) / med(tb),
               "spread": spread(tb, ta), "n": len(ta)}
        # Per-sample, for information: on the first sample_n samples (whole batches of 64 where possible).
        out["sample_sps"], out["sample_n"] = None, sample_n
        if sample_n:
            sub = [{k: v[:sample_n] for k, v in batches[0].items()}] if sample_n < BATCH else batches[: sample_n // BATCH]
            t0 = time.perf_counter()
            estimate_importance(model, loss_fn, sub, granularity="sample")
            out["sample_sps"] = sample_n / (time.perf_counter() - t0)
        return out
    finally:
        torch.set_num_threads(before)


# ---------------------------------------------------------------------------- report
def machine() -> dict:
    cpu = cpu_model()
    return {"cpu": cpu, "nproc": os.cpu_count(), "linux": platform.release(), "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def verdict(ok: bool) -> str:
    return "met" if ok else "**missed**"


def render(res: dict, args: argparse.Namespace) -> str:
    m = res["machine"]
    L: list[str] = []
    cmd = "python benchmarks/bench_sambar.py" + (" --quick" if res.get("quick") else "")
    L.append(f"`{cmd}`, {res['date']}, {res['wall_s']:.0f} s. Machine: {m['nproc']} CPUs ({m['cpu']}), Linux {m['linux']}; Python {m['python']}, "
             f"torch {m['torch']} ({m['torch_threads']} intra-op threads by default). Load average {res['load_start']} at the start and "
             f"{res['load_end']} at the end: the machine is shared, so read the ratios, whose two sides were measured back to back "
             "(interleaved, order reversed every other round, medians compared), rather than the absolute times. The range after a "
             "ratio is that of the per-repetition ratios.")
    L.append("")
    L.append("Models: `mlp-gaussian` is the built-in policy (39-D state, 4-D actions, hidden [256, 256]); `mlp-21m` a ReLU MLP "
             "256 → 6 × 2048 → 32; `stack-100m` 12 pre-LayerNorm residual blocks 1024 → 4096 → 1024 (GELU) between input and output "
             "projections, fp32. Batches of 64, AdamW lr 1e-4 with default settings, Sambar with importance (q stored, ρ = 0.02) and "
             "fp32 state unless stated. Threads: as `train_stage` sets them (1 under 2M parameters, else torch's default), plus 1-thread "
             "rows for the large models.")
    L.append("")
    L.append("### 1. Bookkeeping vs the AdamW update")
    L.append("")
    L.append("`augment_gradients()` + `dual_update()` vs `torch.optim.AdamW.step()` on the same parameters, both timed inside the same "
             "training steps. Goal ≤ 1.0×. `eager` is the default `Sambar(...)`; `fused` is the opt-in `Sambar(..., fused=True)` "
             "(torch.compile kernels for parameters over 64K elements; the built-in policy has none, so it has no fused row).")
    L.append("")
    L.append("| model | params | threads | Sambar | AdamW step | bookkeeping | ratio | range | goal |")
    L.append("|---|---:|---:|---|---:|---:|---:|---|---|")
    for r in res["time"]:
        for v, x in r["variants"].items():
            goal = verdict(x["ratio"] <= 1.0) if r["primary"] else "(1 thread)"
            if v == "fused":
                goal = (goal + ", opt-in") if r["primary"] else goal
            L.append(f"| {r['model']} | {r['params'] / 1e6:.2f}M | {r['threads']} | {v} | {fmt_s(x['adamw_s'])} | {fmt_s(x['book_s'])} | "
                     f"{x['ratio']:.2f} | {x['spread']} (n={r['n']}) | {goal} |")
    L.append("")
    L.append("### 2. Whole training step")
    L.append("")
    L.append("zero_grad + forward + backward + `augment_gradients` + AdamW step + `dual_update` vs the same without Sambar "
             "(the issue asks for the built-in policy and the 100M model; the 21M rows are for information). No numeric goal: "
             "the ratio is what SAMBAR adds to a step.")
    L.append("")
    L.append("| model | threads | plain step | Sambar | SAMBAR step | ratio | range |")
    L.append("|---|---:|---:|---|---:|---:|---|")
    for r in res["time"]:
        for v, x in r["variants"].items():
            L.append(f"| {r['model']} | {r['threads']} | {fmt_s(r['plain_step_s'])} | {v} | {fmt_s(x['step_s'])} | {x['step_ratio']:.3f} | "
                     f"{x['step_spread']} (n={r['n']}) |")
    comp = [f"{r['model']} {r['compile_s']:.1f} s" for r in res["time"] if r.get("compile_s") and r["primary"]]
    if comp:
        L.append("")
        L.append("The fused variant's first step, compile included: " + ", ".join(comp) + ". The kernels are compiled once per "
                 "process (one graph for all lengths), so only the first model pays; inductor also caches them on disk, and this "
                 "figure depends on that cache being warm (a cold compile took 17-21 s on this machine).")
    L.append("")
    L.append("### 3. Memory beyond AdamW")
    L.append("")
    L.append("Sambar's state in multiples of the parameters' fp32 bytes, counted from its tensors. Goal: ≤ 3 copies.")
    L.append("")
    L.append("| model | param MB | state | u | θ* | q | other tensors kept | total copies | total MB | goal | transient drift buffer per hook |")
    L.append("|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|")
    for r in res["mem"]:
        for label in ("fp32", "bf16", "fp32 fused", "bf16 fused"):
            x = r[label]
            goal = "met" if x["total"] <= 3.0 + 1e-9 else f"**missed** (+{x['total'] - 3:.4f})"
            L.append(f"| {r['model']} | {r['param_bytes'] / MB:.1f} | {label} | {x['u']:.2f} | {x['anchor']:.2f} | {x['q']:.2f} | {x['scratch']:.4f} | "
                     f"{x['total']:.4f} | {x['total_bytes'] / MB:.1f} | {goal} | {r.get(label + ' transient', 0):.4f} |")
    if res["rss"]:
        L.append("")
        L.append("RSS in a fresh child process (`VmRSS` after `malloc_trim`, 1 thread, eager Sambar), in multiples of the parameter "
                 "bytes: AdamW's first step (its m and v); then, over a baseline that already holds the caller's inputs (θ*, Ω̄, Ω, as a "
                 "bundle's tensors would be), the growth from constructing Sambar and running two SAMBAR steps. The peaks are `VmHWM` "
                 "over the same baseline: of two plain steps (backward's and AdamW's own temporaries), of the constructor (which "
                 "computes q through temporaries), and of two SAMBAR steps.")
        L.append("")
        L.append("| model | state | AdamW growth | Sambar growth | peak: plain steps | peak: constructor | peak: SAMBAR steps |")
        L.append("|---|---|---:|---:|---:|---:|---:|")

        def x(kb, r):
            return "n/a" if kb is None else f"{kb / 1024:.0f} MB ({kb * 1024 / r['param_bytes']:.2f}×)"

        for r in res["rss"]:
            L.append(f"| {r['model']} | {r['state']} | {x(r['adamw_kb'], r)} | {x(r['sambar_kb'], r)} | {x(r['plain_peak_kb'], r)} | "
                     f"{x(r['construct_peak_kb'], r)} | {x(r['step_peak_kb'], r)} |")
    L.append("")
    L.append("### 4. Importance throughput")
    L.append("")
    L.append("`estimate_importance(granularity=\"batch\")` vs a plain loop of `model.zero_grad()` + `loss.backward()` over the same "
             "batches of 64. Goal: batch Fisher ≥ 0.9× the plain throughput. Per-sample (eq. 10, layer-wise hooks) for information.")
    L.append("")
    L.append("| model | threads | batches | plain fwd+bwd | batch Fisher | ratio | range | goal | per-sample Fisher |")
    L.append("|---|---:|---:|---:|---:|---:|---|---|---:|")
    for r in res["fisher"]:
        goal = verdict(r["ratio"] >= 0.9) if r["primary"] else "(1 thread)"
        per_sample = f"{r['sample_sps']:.1f} samples/s ({r['sample_n']} samples)" if r["sample_sps"] else ""
        L.append(f"| {r['model']} | {r['threads']} | {r['batches']} | {r['plain_sps']:.0f} samples/s | {r['batch_sps']:.0f} samples/s | "
                 f"{r['ratio']:.2f} | {r['spread']} (n={r['n']}) | {goal} | {per_sample} |")
    L.append("")
    L.append("How to read it:")
    L.append("")
    for note in NOTES:
        L.append(f"- {note}")
    L.append("")
    return "\n".join(L)


NOTES = [
    "**Bookkeeping.** AdamW's default CPU step is the single-tensor path (`foreach` is the default only on accelerators): about "
    "eight kernels per parameter, one of which allocates a temporary for `sqrt(v)` whose pages are faulted in whenever the "
    "allocator hands back fresh memory, so its time depends on the allocator's state, which is why both sides are timed in the "
    "same training steps. Eager Sambar runs six in-place kernels per parameter per step (drift θ − θ* into a scratch buffer; "
    "u −= ρ q s; g += u; g += ρ s; and in `dual_update` the drift again and u += ρ s), with the small parameters packed into "
    "groups done with one `torch._foreach_*` call per operation. The fused variant does the same arithmetic in two compiled "
    "kernels, one pass each over θ, θ*, q, u and the gradient.",
    "**Threads.** On a shared machine the multi-threaded rows scatter: an elementwise kernel split across threads finishes only "
    "when its slowest worker is scheduled again, and the two sides suffer from that by different amounts (here AdamW more, "
    "which flatters the 2-thread ratios). The 1-thread rows of the large models are the steadier comparison: there eager "
    "Sambar costs about as much as the AdamW step (both make about 20 passes over parameter-sized tensors) and the fused "
    "variant about half. Even so they move from run to run with the allocator state of AdamW's temporaries: in three full "
    "runs on 2026-12-14 the 1-thread eager ratio was 1.01, 1.00 and 0.70 on the 21M MLP and 0.99, 0.94 and 0.96 on the "
    "100M stack (fused: 0.51, 0.54, 0.39 and 0.50, 0.55, 0.52). Read eager as \"about 1×\", at the goal's edge.",
    "**Whole step.** At batch 64 these MLPs' forward + backward costs about as much as the AdamW step, so bookkeeping as "
    "expensive as AdamW adds 30-50 % to a step (eager) and the fused kernels 12-30 % (ranges over the runs above); with "
    "larger batches or sequences the share shrinks. The built-in policy's step is dominated by per-call overhead on its 8 "
    "small tensors; Sambar adds about a quarter to it.",
    "**Memory.** u is always fp32; θ* and q are fp32 or bf16 (`state_dtype`), and Sambar keeps no other tensor between "
    "steps: fp32 state is exactly 3 copies, bf16 state 2. The drifts θ − θ* live in transient tensors that each hook "
    "allocates and frees: a buffer of at most 256K floats (1 MiB) reused chunk by chunk for the large parameters (the "
    "drift stays in cache for the three kernels that read it, which made the eager hooks about 10 % faster than a "
    "full-size drift on the 21M MLP: old and new `Sambar` in one process, augment + dual update interleaved, 15 rounds, 1 "
    "thread, CPU time 114 vs 129 ms median, 106 vs 119 ms min, load average about 11; on the built-in policy 0.5 ms both), and one `torch._foreach_sub` output per group of small parameters (at most 64K "
    "floats). The last column gives that buffer's size in parameter copies; chunking changes no element's arithmetic, "
    "so results are bit-identical to the unchunked kernels (tested). The RSS rows count what the process holds, including "
    "these transients and a plain step's own (backward's and AdamW's temporaries).",
    "**Importance.** The batch Fisher is one backward per batch (`torch.autograd.grad`, the caller's `.grad` left alone); "
    "Linear layers over 256K weights have their gradient built block by block from inputs and output gradients and "
    "squared in cache, the other parameters' squares are one `torch._foreach_addcmul_` call. "
    "The per-sample column is eq. 10 through layer-wise hooks (one batched forward and backward, "
    "`sambar_artifacts/_persample.py`); `benchmarks/bench_importance.py` measures both ratios with more rounds "
    "(section \"Importance throughput\").",
]


MEMORY_SECTION = "## SAMBAR state memory"


def render_memory(mem: list[dict], quick: bool) -> str:
    """The state-bytes table alone (``--memory-only``): counted from Sambar's tensors, no timing."""
    cmd = "python benchmarks/bench_sambar.py --memory-only" + (" --quick" if quick else "")
    L = [f"`{cmd}`, {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; torch {torch.__version__}. Sambar's tensors "
         "after construction, in multiples of the parameters' fp32 bytes (u, θ*, q and any other tensor it keeps between steps), "
         "and the transient drift buffer each hook allocates and frees. Goal: ≤ 3 fp32 copies. Counts, not timings: the load "
         "does not enter.", "",
         "| model | param MB | state | u | θ* | q | other tensors kept | total copies | goal | transient drift buffer per hook |",
         "|---|---:|---|---:|---:|---:|---:|---:|---|---:|"]
    for r in mem:
        for label in ("fp32", "bf16", "fp32 fused", "bf16 fused"):
            x = r[label]
            goal = "met" if x["total"] <= 3.0 + 1e-9 else f"**missed** (+{x['total'] - 3:.4f})"
            L.append(f"| {r['model']} | {r['param_bytes'] / MB:.1f} | {label} | {x['u']:.2f} | {x['anchor']:.2f} | {x['q']:.2f} | "
                     f"{x['scratch']:.4f} | {x['total']:.4f} | {goal} | {r.get(label + ' transient', 0):.4f} |")
    L += ["", "- " + NOTES[3]]
    return "\n".join(L) + "\n"


def write_docs(section: str) -> None:
    body = f"{SECTION}\n\n{section}"
    if DOC_PATH.exists():
        text = DOC_PATH.read_text()
        if SECTION in text:
            head, rest = text.split(SECTION, 1)
            nxt = rest.find("\n## ")
            tail = rest[nxt + 1:] if nxt >= 0 else ""
            text = head + body + ("\n" + tail if tail else "")
        else:
            text = text.rstrip() + "\n\n" + body
    else:
        text = "# SAMBAR benchmarks\n\nEach section is written by the script it names, under `benchmarks/`.\n\n" + body
    DOC_PATH.parent.mkdir(parents=True, exist_ok=True)
    DOC_PATH.write_text(text.rstrip() + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="skip the 100M model")
    ap.add_argument("--write-docs", action="store_true", help=f"write the section of {DOC_PATH.relative_to(ROOT)}")
    ap.add_argument("--no-rss", action="store_true", help="skip the RSS child processes")
    ap.add_argument("--json", type=Path, help="also dump the raw results here")
    ap.add_argument("--from-json", type=Path, help="render (and with --write-docs write) results saved with --json; runs nothing")
    ap.add_argument("--memory-only", action="store_true",
                    help="only count Sambar's state bytes (seconds); with --write-docs writes the 'SAMBAR state memory' section")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(json.loads(args.child))
        return
    if args.from_json:
        res = json.loads(args.from_json.read_text())
        text = render(res, args)
        print(SECTION + "\n\n" + text)
        if args.write_docs:
            write_docs(text)
        return

    if args.memory_only:
        text = render_memory([state_bytes(n) for n in ["mlp-gaussian", "mlp-21m"] + ([] if args.quick else ["stack-100m"])], args.quick)
        print(MEMORY_SECTION + "\n\n" + text)
        if args.write_docs:
            from _common import write_section

            write_section(DOC_PATH, MEMORY_SECTION, text, title="# SAMBAR benchmarks")
        return

    t_start = time.perf_counter()
    res: dict = {"machine": machine(), "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "load_start": loadavg(),
                 "quick": args.quick}
    big = ["mlp-21m"] + ([] if args.quick else ["stack-100m"])
    reps = {"mlp-gaussian": 300, "mlp-21m": 9, "stack-100m": 5}

    def log(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    res["time"] = []
    for name in ["mlp-gaussian"] + big:
        model, _, _ = build(name)
        t_default = default_threads(model)
        del model
        runs = [(t_default, True)] + ([(1, False)] if t_default != 1 else [])
        for threads, primary in runs:
            log(f"steps {name} threads={threads}")
            r = bench_time(name, threads, reps[name], fused=name != "mlp-gaussian")
            r["primary"] = primary
            res["time"].append(r)
            log("  " + ", ".join(f"{v}: bookkeeping/AdamW {x['ratio']:.2f}, step {x['step_ratio']:.3f}" for v, x in r["variants"].items()))

    res["mem"] = []
    for name in ["mlp-gaussian"] + big:
        log(f"state bytes {name}")
        res["mem"].append(state_bytes(name))
        gc.collect()
    res["rss"] = []
    if not args.no_rss:
        for name in big:
            for state in ("fp32", "bf16"):
                log(f"rss child {name} {state}")
                res["rss"].append({"model": name, "state": state, **run_child({"model": name, "state": state})})

    res["fisher"] = []
    for name, nb, rp, sn in (("mlp-gaussian", 50, 31, 640), ("mlp-21m", 8, 5, 16)):
        model, _, _ = build(name)
        t_default = default_threads(model)
        del model
        for threads, primary in [(t_default, True)] + ([(1, False)] if t_default != 1 else []):
            log(f"importance {name} threads={threads}")
            r = bench_importance(name, threads, nb, rp, sn if primary else 0)
            r["primary"] = primary
            res["fisher"].append(r)
            log(f"  batch/plain {r['ratio']:.2f}")
    res["load_end"] = loadavg()
    res["wall_s"] = time.perf_counter() - t_start

    text = render(res, args)
    print(SECTION + "\n\n" + text)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    if args.write_docs:
        write_docs(text)
        log(f"wrote {DOC_PATH}")


if __name__ == "__main__":
    main()
