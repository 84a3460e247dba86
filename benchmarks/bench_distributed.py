"""Distributed benchmark: 2 ranks vs 1 for the Fisher and SAMBAR finetuning, FSDP2 vs DDP memory.

All numbers are ratios of sides measured in this one run (the machine is shared and noisy):

1. throughput: samples/s of the batch-granularity Fisher and of SAMBAR finetuning steps (forward,
   backward, ``augment_gradients``, AdamW, ``dual_update``) with 2 ranks under DDP and under FSDP2,
   over the same work in one process (the single-process library path). Each rank runs 1 thread,
   so 2 ranks use 2 cores where the baseline uses 1.
2. memory: per-rank bytes of the training state a rank holds (parameters, gradients, AdamW's two
   moments, SAMBAR's u, θ* and q) under FSDP2 over DDP, counted from the local tensors (target
   ≈ 1/N), and each rank's peak RSS (which includes the torch runtime, the data and the
   all-gathered parameters, so it shrinks less).

The model is a stack of residual Linear blocks in an ``nn.ModuleList`` (each block its own FSDP2
unit), fp32, MSE loss on random data. The GPU variant (``--device cuda``) runs the same on NCCL
when there are at least 2 GPUs and says so and skips otherwise.

    python benchmarks/bench_distributed.py                # CPU, gloo (a few minutes on 2 shared cores)
    python benchmarks/bench_distributed.py --device cuda  # NCCL, one rank per GPU (needs >= 2 GPUs)
    python benchmarks/bench_distributed.py --write-docs   # also write docs/distributed-bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks._common import cpu_model  # noqa: E402
from sambar_artifacts import distributed as D  # noqa: E402
from sambar_artifacts.importance import estimate_importance  # noqa: E402
from sambar_artifacts.sambar import Sambar  # noqa: E402


class Block(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, 2 * d)
        self.fc2 = nn.Linear(2 * d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.relu(self.fc1(self.norm(x))))


class Stack(nn.Module):
    def __init__(self, d: int, depth: int, out: int = 16):
        super().__init__()
        self.blocks = nn.ModuleList(Block(d) for _ in range(depth))
        self.head = nn.Linear(d, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.blocks:
            x = b(x)
        return self.head(x)


def loss_fn(model: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return (model(batch["x"]) - batch["y"]).square().mean()


def make(args: argparse.Namespace) -> tuple[nn.Module, list[dict[str, torch.Tensor]]]:
    torch.manual_seed(0)
    model = Stack(args.width, args.depth)
    g = torch.Generator().manual_seed(1)
    batches = [{"x": torch.randn(args.batch, args.width, generator=g), "y": torch.randn(args.batch, 16, generator=g)} for _ in range(args.batches)]
    return model, batches


def _local_bytes(t: torch.Tensor) -> int:
    t = t.to_local() if D._is_dtensor(t) else t
    return t.numel() * t.element_size()


def state_bytes(model: nn.Module, opt: torch.optim.Optimizer, sambar: Sambar) -> int:
    """Bytes of parameters, gradients, AdamW moments and SAMBAR state held by this rank."""
    n = 0
    for p in model.parameters():
        n += _local_bytes(p) + (_local_bytes(p.grad) if p.grad is not None else 0)
        n += sum(_local_bytes(v) for v in opt.state[p].values() if torch.is_tensor(v) and v.dim() > 0)
    n += sum(_local_bytes(v) for v in sambar.state_dict()["tensors"].values())
    return n


def train_steps(model: nn.Module, sambar: Sambar, opt: torch.optim.Optimizer, batches, env: D.DistEnv | None, steps: int) -> float:
    """Seconds for ``steps`` SAMBAR steps (after one warm-up step)."""
    t0 = 0.0
    for i in range(steps + 1):
        if i == 1:
            if env is not None:
                dist.barrier()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t0 = time.perf_counter()
        batch = batches[i % len(batches)]
        local, scale = D.split_batch(batch, env) if env is not None else (batch, 1.0)
        loss = loss_fn(model, local)
        opt.zero_grad(set_to_none=True)
        (loss * scale if scale != 1 else loss).backward()
        sambar.augment_gradients()
        opt.step()
        sambar.dual_update()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def run_rank(rank: int, world: int, port: int, args: argparse.Namespace, out: str) -> None:
    """One side of the comparison on one rank: world 1 = the single-process library path."""
    torch.set_num_threads(1)
    result: dict[str, float] = {}
    model, batches = make(args)
    cuda = args.device == "cuda"
    if world == 1:
        dev = torch.device("cuda", 0) if cuda else torch.device("cpu")
        model.to(dev)
        batches = [{k: v.to(dev) for k, v in b.items()} for b in batches]
        t0 = time.perf_counter()
        estimate_importance(model, loss_fn, batches)
        result["fisher_s"] = time.perf_counter() - t0
        params = {k: p for k, p in model.named_parameters()}
        omega = {k: torch.rand_like(p) for k, p in params.items()}
        sambar = Sambar(model, {k: p.detach() for k, p in params.items()}, omega, omega, rho=0.1)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        result["train_s"] = train_steps(model, sambar, opt, batches, None, args.steps)
        result["state_bytes"] = state_bytes(model, opt, sambar)
    else:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
        env = D.init(args.strategy)
        if env.strategy == "ddp":
            dist.barrier()
            t0 = time.perf_counter()
            D.importance_replicated(model.to(env.device), loss_fn, batches, env)
            result["fisher_s"] = time.perf_counter() - t0
            wrapped = D.wrap(model, env)
        else:
            wrapped = D.wrap(model, env)
            dist.barrier()
            t0 = time.perf_counter()
            D.importance_sharded(wrapped, loss_fn, batches, env)
            result["fisher_s"] = time.perf_counter() - t0
        module = D.inner(wrapped)
        params = {k: p for k, p in module.named_parameters()}
        omega = {k: torch.rand_like(p) for k, p in params.items()}  # laid out like the parameter (DTensor under FSDP2)
        sambar = Sambar(module, {k: p.detach().clone() for k, p in params.items()}, omega, omega, rho=0.1)
        opt = torch.optim.AdamW(wrapped.parameters(), lr=1e-4)
        result["train_s"] = train_steps(wrapped, sambar, opt, batches, env, args.steps)
        result["state_bytes"] = state_bytes(module, opt, sambar)
        D.shutdown(env)
    result["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if cuda:
        result["peak_cuda_bytes"] = torch.cuda.max_memory_allocated()
    Path(out, f"rank{rank}.json").write_text(json.dumps(result))


def side(strategy: str, world: int, args: argparse.Namespace, tmp: Path) -> list[dict[str, float]]:
    """Run one side in fresh processes (fresh RSS) and read back each rank's numbers."""
    import torch.multiprocessing as mp

    d = tmp / f"{strategy}-{world}"
    d.mkdir(parents=True, exist_ok=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args.strategy = strategy
    mp.spawn(run_rank, args=(world, port, args, str(d)), nprocs=world, join=True)
    return [json.loads((d / f"rank{r}.json").read_text()) for r in range(world)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=16, help="Fisher minibatches (N_B)")
    ap.add_argument("--steps", type=int, default=16, help="timed SAMBAR steps")
    ap.add_argument("--rounds", type=int, default=2, help="repeat every side, keep the median-free best (least disturbed) run")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    world = 2
    if args.device == "cuda" and torch.cuda.device_count() < world:
        print(f"GPU variant skipped: needs >= {world} CUDA devices, found {torch.cuda.device_count()}")
        return
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="bench-dist-"))
    best: dict[str, list[dict[str, float]]] = {}
    for r in range(args.rounds):
        order = [("single", 1), ("ddp", world), ("fsdp", world)]
        for strategy, w in order if r % 2 == 0 else reversed(order):
            res = side(strategy if w > 1 else "ddp", w, args, tmp / f"r{r}")
            key = strategy
            if key not in best or max(x["train_s"] for x in res) < max(x["train_s"] for x in best[key]):
                best[key] = res
    n_params = sum(p.numel() for p in make(args)[0].parameters())
    fisher_samples = args.batches * args.batch
    train_samples = args.steps * args.batch
    rows = {}
    single = best["single"][0]
    for key, res in best.items():
        fisher_s = max(x["fisher_s"] for x in res)
        train_s = max(x["train_s"] for x in res)
        rows[key] = {
            "ranks": len(res),
            "fisher_samples_per_s": fisher_samples / fisher_s,
            "train_samples_per_s": train_samples / train_s,
            "state_bytes_per_rank": max(x["state_bytes"] for x in res),
            "peak_rss_bytes_per_rank": max(x["peak_rss_bytes"] for x in res),
            **({"peak_cuda_bytes_per_rank": max(x["peak_cuda_bytes"] for x in res)} if "peak_cuda_bytes" in res[0] else {}),
        }
    ratios = {
        "fisher_ddp2_over_1": rows["ddp"]["fisher_samples_per_s"] / rows["single"]["fisher_samples_per_s"],
        "fisher_fsdp2_over_1": rows["fsdp"]["fisher_samples_per_s"] / rows["single"]["fisher_samples_per_s"],
        "finetune_ddp2_over_1": rows["ddp"]["train_samples_per_s"] / rows["single"]["train_samples_per_s"],
        "finetune_fsdp2_over_1": rows["fsdp"]["train_samples_per_s"] / rows["single"]["train_samples_per_s"],
        "state_bytes_fsdp_over_ddp": rows["fsdp"]["state_bytes_per_rank"] / rows["ddp"]["state_bytes_per_rank"],
        "peak_rss_fsdp_over_ddp": rows["fsdp"]["peak_rss_bytes_per_rank"] / rows["ddp"]["peak_rss_bytes_per_rank"],
    }
    if "peak_cuda_bytes_per_rank" in rows["ddp"]:
        ratios["peak_cuda_fsdp_over_ddp"] = rows["fsdp"]["peak_cuda_bytes_per_rank"] / rows["ddp"]["peak_cuda_bytes_per_rank"]
    report = {
        "device": args.device, "cpu": cpu_model(), "torch": torch.__version__, "world_size": world, "parameters": n_params,
        "model": f"{args.depth} residual blocks {args.width} -> {2 * args.width} -> {args.width}, fp32", "batch": args.batch,
        "fisher_batches": args.batches, "steps": args.steps, "rounds": args.rounds, "threads_per_rank": 1,
        "single_state_bytes": single["state_bytes"], "rows": rows, "ratios": ratios,
    }
    print(f"{n_params / 1e6:.1f}M parameters, batch {args.batch}, {args.device}, world {world}, 1 thread per rank")
    print(f"{'side':8} {'ranks':>5} {'fisher samp/s':>14} {'train samp/s':>13} {'state MB/rank':>14} {'peak RSS MB':>12}")
    for key, row in rows.items():
        print(f"{key:8} {row['ranks']:5d} {row['fisher_samples_per_s']:14.1f} {row['train_samples_per_s']:13.1f} {row['state_bytes_per_rank'] / 2**20:14.1f} {row['peak_rss_bytes_per_rank'] / 2**20:12.1f}")
    for k, v in ratios.items():
        print(f"{k:28} {v:6.3f}")
    if args.write_docs:
        path = Path(__file__).resolve().parent.parent / "docs" / f"distributed-bench-{args.device}.json"
        path.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
