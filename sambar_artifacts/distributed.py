"""Past one GPU: ``sambar fisher`` / ``sambar finetune`` under ``torchrun`` with DDP or FSDP2.

Launch with torchrun (single node or several: ``--nnodes``, ``--rdzv-endpoint``); every rank runs
the same command with ``strategy="ddp"`` or ``"fsdp"``. NCCL on CUDA (one GPU per local rank),
gloo on CPU. The results equal one process's to float32 rounding (tests/test_distributed.py):

* **Data.** Every rank draws the single-process minibatch stream under the seed (the same
  generator, the same indices), and keeps a contiguous slice of each minibatch: rank r of W takes
  samples [r·B/W, (r+1)·B/W). The loss of a slice is scaled by n_r·W/B (1 for an even split), so
  the strategy's gradient average is exactly the full minibatch's mean gradient. The stream is
  independent of W, so a checkpoint resumes on another world size.
* **Fisher (batch granularity).** Ω is the mean of *squared* minibatch gradients, so squares come
  before any reduction of different minibatches. Under DDP (and the FSDP replica pass below) the
  N_B minibatches are dealt round-robin to the ranks; each rank sums the squares of its own
  minibatch gradients on the plain module (no DDP hooks run), then one ``all_reduce(SUM)`` of the
  sums and one division by N_B. Under FSDP2 each minibatch is instead split across the ranks
  (as in training): FSDP's reduce-scatter then yields each rank's shard of that minibatch's exact
  gradient, which the rank squares into its shard of Ω. That needs no full copy of the model and
  no private FSDP API (no custom reduce-scatter), at the price of one all-gather/reduce-scatter
  per minibatch.
* **Fisher (sample granularity, eq. 10).** Per-sample gradients need whole parameters, so under
  both strategies they run on a whole replica of the model (under FSDP2: before ``fully_shard``,
  while the bundle's weights are whole anyway), minibatches dealt round-robin, squares summed per
  rank, one ``all_reduce(SUM)``, one division by the number of samples.
* **SAMBAR.** The same :class:`~sambar_artifacts.sambar.Sambar` class. Under DDP its hooks run on
  the replicated module after DDP's reduced gradients, so ranks stay bitwise identical. Under
  FSDP2 θ*, q and u are DTensors sharded like the parameters (``zeros_like`` of a sharded
  parameter keeps ``Shard(0)``); Sambar's elementwise updates run shard by shard.
* **Checkpoints.** ``torch.distributed.checkpoint`` (DCP) with the safetensors storage
  (``HuggingFaceStorageWriter(save_distributed=True)``: every rank writes its shards, no pickle),
  plus one JSON file of scalars and RNG states; resharded on load, so ``--resume`` works on another
  world size. A checkpoint is written to a hidden sibling and renamed into place by rank 0 after
  every rank finished, so a rank killed mid-save leaves the previous checkpoint intact.
* **The bundle** is written once, by rank 0, from the shards gathered one tensor at a time to
  its CPU (``get_model_state_dict(full_state_dict=True, cpu_offload=True)``): no rank holds the
  full model twice. Its importance provenance and operation record ``distributed`` =
  ``{"strategy", "world_size", "nnodes", "backend", "precision"}``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from .atomic import atomic_dir
from .errors import TrainingError
from .importance import _batch_fisher, _sample_fisher

STRATEGIES = ("none", "ddp", "fsdp")
PRECISIONS = ("fp32", "bf16")
_CKPT_FORMAT = "sambar-dcp-1"
_CKPT_JSON = "state.json"
_CKPT_SHARDS = "shards"

Batch = Any
LossFn = Callable[[nn.Module, Batch], torch.Tensor]


# --------------------------------------------------------------------------- process group


@dataclass(frozen=True)
class DistEnv:
    """Where this process stands in the torchrun job.

    Attributes:
        strategy: ``ddp`` or ``fsdp``.
        rank: Global rank.
        world_size: Number of ranks.
        local_rank: Rank on this node (selects the GPU).
        nnodes: Number of nodes (world size / local world size).
        device: ``cuda:<local_rank>`` with NCCL, ``cpu`` with gloo.
        backend: ``nccl`` or ``gloo``.
        precision: ``fp32``, or ``bf16`` (FSDP2 ``MixedPrecisionPolicy`` plus autocast; autocast under DDP).
        owns_group: This module initialised the process group (and destroys it).
    """

    strategy: str
    rank: int
    world_size: int
    local_rank: int
    nnodes: int
    device: torch.device
    backend: str
    precision: str = "fp32"
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def record(self) -> dict[str, Any]:
        """What the bundle's provenance records about the run."""
        return {"strategy": self.strategy, "world_size": self.world_size, "nnodes": self.nnodes, "backend": self.backend, "precision": self.precision}


def check_strategy(strategy: str, precision: str = "fp32") -> None:
    """Refuse an unknown strategy or precision with a one-line error."""
    if strategy not in STRATEGIES:
        raise TrainingError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if precision not in PRECISIONS:
        raise TrainingError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def init(strategy: str, precision: str = "fp32", timeout_s: float = 600.0) -> DistEnv:
    """Join the torchrun job (from RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT).

    An already initialised default process group is reused (and left alone by :func:`shutdown`).

    Raises:
        TrainingError: Unknown strategy/precision, or not launched by torchrun.
    """
    check_strategy(strategy, precision)
    if strategy == "none":
        raise TrainingError("distributed.init: strategy 'none' runs in one process; call the single-process functions")
    if not dist.is_available():
        raise TrainingError(f"strategy {strategy!r} needs torch.distributed, which this torch build lacks")
    owns = False
    if not dist.is_initialized():
        missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
        if missing:
            raise TrainingError(f"strategy {strategy!r} needs the torchrun environment ({', '.join(missing)} unset); launch with `torchrun --nproc-per-node N -m sambar_cli ...`")
        cuda = torch.cuda.is_available()
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if cuda:
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=timeout_s))
        owns = True
    backend = dist.get_backend()
    rank, world = dist.get_rank(), dist.get_world_size()
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    device = torch.device("cuda", local) if backend == "nccl" else torch.device("cpu")
    return DistEnv(strategy, rank, world, local, max(1, world // max(1, local_world)), device, backend, precision, owns)


def shutdown(env: DistEnv) -> None:
    """Destroy the process group if :func:`init` created it."""
    if env.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def _broadcast_str(text: str | None, env: DistEnv) -> str:
    obj = [text]
    dist.broadcast_object_list(obj, src=0)  # our own ranks, in memory
    return str(obj[0])


# --------------------------------------------------------------------------- data split


def _batch_len(batch: Batch) -> int:
    if isinstance(batch, torch.Tensor):
        return batch.shape[0]
    if isinstance(batch, Mapping):
        return _batch_len(next(iter(batch.values())))
    return _batch_len(batch[0])


def _select(batch: Batch, sl: slice, device: torch.device) -> Batch:
    if isinstance(batch, torch.Tensor):
        return batch[sl].to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _select(v, sl, device) for k, v in batch.items()}
    return type(batch)(_select(v, sl, device) for v in batch)


def rank_slice(n: int, rank: int, world_size: int) -> slice:
    """Rank ``rank``'s contiguous share of ``n`` samples (sizes differ by at most one)."""
    return slice(rank * n // world_size, (rank + 1) * n // world_size)


def split_batch(batch: Batch, env: DistEnv) -> tuple[Batch, float]:
    """This rank's slice of a global minibatch, on its device, and its loss scale n_r·W/B.

    Averaging ``scale × mean loss of the slice`` over the ranks gives the minibatch's mean loss,
    so DDP's and FSDP's gradient average is the full minibatch gradient.
    """
    n = _batch_len(batch)
    sl = rank_slice(n, env.rank, env.world_size)
    return _select(batch, sl, env.device), (sl.stop - sl.start) * env.world_size / n


def rank_batches(batches: Sequence[Batch], env: DistEnv) -> list[Batch]:
    """The minibatches a rank handles in a replicated Fisher pass: every W-th, from its rank."""
    return [batches[i] for i in range(env.rank, len(batches), env.world_size)]


def _autocast(env: DistEnv) -> contextlib.AbstractContextManager[Any]:
    # Under FSDP2 too: parameters arrive in bf16, but a model may mix them with fp32 buffers
    # (normalization statistics), which autocast reconciles.
    if env.precision == "bf16":
        return torch.autocast(device_type=env.device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# --------------------------------------------------------------------------- wrapping


def wrap(model: nn.Module, env: DistEnv) -> nn.Module:
    """Move ``model`` to the rank's device and wrap it: DDP, or FSDP2 ``fully_shard``.

    Under FSDP2 every element of an ``nn.ModuleList`` (a transformer's blocks) is its own FSDP
    unit, then the root; parameters are sharded on dim 0 (uneven shards are fine).
    """
    model.to(env.device)
    if env.strategy == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        if not any(p.requires_grad for p in model.parameters()):
            raise TrainingError("the model has no trainable parameters")
        return DDP(model, device_ids=[env.device.index] if env.device.type == "cuda" else None)
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    mesh = init_device_mesh(env.device.type, (env.world_size,))
    mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if env.precision == "bf16" else MixedPrecisionPolicy()
    for mod in list(model.modules()):
        if isinstance(mod, nn.ModuleList):
            for block in mod:
                if any(True for _ in block.parameters()):
                    fully_shard(block, mesh=mesh, mp_policy=mp)
    fully_shard(model, mesh=mesh, mp_policy=mp)
    return model


def inner(model: nn.Module) -> nn.Module:
    """The module whose parameter names match the bundle (DDP's ``.module``; FSDP2 keeps names)."""
    return model.module if hasattr(model, "module") and isinstance(getattr(model, "module"), nn.Module) and type(model).__name__ == "DistributedDataParallel" else model


def shard_like(tensors: Mapping[str, torch.Tensor], model: nn.Module, env: DistEnv) -> dict[str, torch.Tensor]:
    """Whole tensors (identical on every rank) → laid out like ``model``'s parameters.

    Under FSDP2: DTensors with each parameter's mesh and placements, cut locally (no
    communication). Under DDP: the tensors on the rank's device.
    """
    params = dict(inner(model).named_parameters())
    out = {}
    for k, t in tensors.items():
        p = params.get(k)
        if env.strategy == "fsdp" and p is not None and _is_dtensor(p):
            from torch.distributed.tensor import distribute_tensor

            out[k] = distribute_tensor(t.detach().to(env.device), p.device_mesh, p.placements, src_data_rank=None)
        else:
            out[k] = t.detach().to(env.device)
    return out


def _is_dtensor(t: torch.Tensor) -> bool:
    from torch.distributed.tensor import DTensor

    return isinstance(t, DTensor)


def gather_to_main(tensors: Mapping[str, torch.Tensor], env: DistEnv) -> dict[str, torch.Tensor]:
    """Whole CPU tensors on rank 0 (an empty dict elsewhere), gathered one tensor at a time."""
    out = {}
    for k, t in tensors.items():
        full = t.full_tensor() if _is_dtensor(t) else t
        if env.is_main:
            out[k] = full.detach().to("cpu", copy=True)
        del full
    return out


def full_state_on_main(model: nn.Module, env: DistEnv) -> dict[str, torch.Tensor]:
    """The model's whole state dict on rank 0's CPU (empty elsewhere), streamed from the shards."""
    if env.strategy == "ddp":
        return {k: v.detach().to("cpu", copy=True) for k, v in inner(model).state_dict().items()} if env.is_main else {}
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def global_norms(metrics: Mapping[str, float], env: DistEnv) -> dict[str, float]:
    """Method metrics (norms over the constrained parameters) over all shards.

    Under FSDP2 each rank's norm covers its shards only; the global norm is the root of the sum
    of the squares. Under DDP the values are already global.
    """
    if env.strategy != "fsdp" or not metrics:
        return dict(metrics)
    keys = sorted(metrics)
    t = torch.tensor([metrics[k] ** 2 for k in keys], dtype=torch.float64, device=env.device)
    dist.all_reduce(t)
    return {k: float(v) ** 0.5 for k, v in zip(keys, t.tolist())}


# --------------------------------------------------------------------------- Fisher


def importance_replicated(
    model: nn.Module,
    loss_fn: LossFn,
    batches: Sequence[Batch],
    env: DistEnv,
    granularity: str = "batch",
    *,
    sample_method: str = "hooks",
    per_sample_loss_fn: Callable[[nn.Module, Batch], torch.Tensor | None] | None = None,
) -> dict[str, torch.Tensor]:
    """Ω on a whole (unwrapped) replica: batches dealt round-robin, squares summed per rank, one all_reduce.

    Args:
        model: The plain module on every rank (DDP's ``.module``, or before ``fully_shard``).
        loss_fn: ``loss_fn(model, batch)``, the mean loss of a batch.
        batches: All N_B minibatches (the same list on every rank).
        env: The job.
        granularity: ``batch`` or ``sample``.
        sample_method: How ``sample`` gets per-sample gradients (as in
            :func:`~sambar_artifacts.importance.estimate_importance`).
        per_sample_loss_fn: Per-sample losses for families whose samples interact.

    Returns:
        Whole float32 Ω on every rank, keyed like ``model.named_parameters()`` (trainable ones).
    """
    if granularity not in ("batch", "sample"):
        raise ValueError(f"granularity must be one of ('batch', 'sample'), got {granularity!r}")
    params = {k: p for k, p in model.named_parameters() if p.requires_grad}
    if not params:
        raise ValueError("the model has no trainable parameters")
    acc = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in params.items()}
    mine = [_select(batch, slice(None), env.device) for batch in rank_batches(batches, env)]
    # The single-process estimators, on this rank's share of the batches: same sums of squares.
    with _autocast(env):
        if granularity == "batch":
            count = _batch_fisher(model, loss_fn, mine, params, acc, None)
        else:
            count = _sample_fisher(model, loss_fn, mine, params, acc, None, sample_method, per_sample_loss_fn)
    # Sums of squares, then one reduction and one division: exact up to float32 rounding.
    flat = torch.cat([a.reshape(-1) for a in acc.values()] + [torch.tensor([float(count)], device=env.device)])
    dist.all_reduce(flat)
    total = float(flat[-1])
    if total == 0:
        raise ValueError("importance: no batches (the demo set is empty?)")
    out, off = {}, 0
    for k, a in acc.items():
        out[k] = flat[off : off + a.numel()].view(a.shape).div_(total).clone()
        off += a.numel()
    return out


def importance_sharded(model: nn.Module, loss_fn: LossFn, batches: Sequence[Batch], env: DistEnv) -> dict[str, torch.Tensor]:
    """Batch-granularity Ω on an FSDP2 model, sharded like its parameters.

    Each minibatch is split across the ranks; FSDP's reduce-scatter averages the scaled slice
    gradients into each rank's shard of the *minibatch* gradient, which is squared locally.
    """
    params = {k: p for k, p in model.named_parameters() if p.requires_grad}
    acc = {k: torch.zeros_like(p, dtype=torch.float32) for k, p in params.items()}
    model.zero_grad(set_to_none=True)
    for i, batch in enumerate(batches):
        local, scale = split_batch(batch, env)
        with _autocast(env):
            loss = loss_fn(model, local)
        value = _global_loss(loss.detach() * scale, env)
        if not math.isfinite(value):
            raise TrainingError(f"importance: loss is {value} on batch {i}; cannot estimate importance")
        (loss * scale if scale != 1 else loss).backward()
        ps = [p for p in params.values() if p.grad is not None]
        gs = [p.grad.float() for p in ps]
        if gs:
            torch._foreach_addcmul_([acc[k] for k, p in params.items() if p.grad is not None], gs, gs)
        model.zero_grad(set_to_none=True)
    for a in acc.values():
        a.div_(len(batches))
    return acc


def _global_loss(scaled_loss: torch.Tensor, env: DistEnv) -> float:
    """The minibatch's mean loss from the ranks' scaled slice losses (all ranks agree, so they stop together on a NaN)."""
    t = scaled_loss.detach().float().reshape(1).clone()
    dist.all_reduce(t)
    return float(t) / env.world_size


def task_importance(family: Any, model: nn.Module, data: Mapping[str, torch.Tensor], cfg: Any, env: DistEnv) -> dict[str, torch.Tensor]:
    """Ωᵢ on a whole replica (any strategy; the FSDP batch path is :func:`importance_sharded`)."""
    from .finetune import importance_batches, importance_losses, threads_for

    model.to(env.device).train()
    with threads_for(model, cfg.threads):
        loss, per_sample, sample_method = importance_losses(family, cfg, seed_offset=env.rank)
        return importance_replicated(model, loss, importance_batches(data, cfg), env, cfg.granularity, sample_method=sample_method, per_sample_loss_fn=per_sample)


# --------------------------------------------------------------------------- checkpoints


def _opt_templates(model: nn.Module, opt: torch.optim.Optimizer) -> None:
    """Give a fresh AdamW its state tensors (zeros, laid out like the parameters) so DCP loads into them."""
    for group in opt.param_groups:
        for p in group["params"]:
            if p not in opt.state or not opt.state[p]:
                opt.state[p] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format), "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}


def _tensor_state(model: nn.Module, opt: torch.optim.Optimizer, method: Any) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

    m = inner(model)
    osd = get_optimizer_state_dict(m, opt)
    state = {"model": get_model_state_dict(m), "optim": osd["state"], "method": dict(method.state_tensors())}
    return state, osd["param_groups"]


def save_checkpoint(path: Path, step: int, fingerprint: str, model: nn.Module, opt: torch.optim.Optimizer, method: Any, generator: torch.Generator, metrics_lines: int, env: DistEnv) -> None:
    """A sharded DCP checkpoint of {model, optimizer, method state} plus scalars, replacing ``path`` atomically.

    Every rank writes its shards into a hidden sibling directory; rank 0 renames it into place
    only after all ranks finished (a rank killed midway leaves the previous checkpoint as it was).
    """
    import torch.distributed.checkpoint as dcp

    state, groups = _tensor_state(model, opt, method)
    ctx = atomic_dir(path, overwrite=True, what="checkpoint") if env.is_main else contextlib.nullcontext(None)
    with ctx as tmp:
        where = Path(_broadcast_str(str(tmp) if tmp is not None else None, env))
        dcp.save(state, storage_writer=dcp.HuggingFaceStorageWriter(str(where / _CKPT_SHARDS), save_distributed=True))
        if env.is_main:
            meta = {
                "format": _CKPT_FORMAT, "step": step, "fingerprint": fingerprint, "param_groups": groups,
                "generator": generator.get_state().tolist(), "torch_rng": torch.get_rng_state().tolist(),
                "method": method.state_scalars(), "metrics_lines": metrics_lines, "distributed": env.record(),
            }
            (where / _CKPT_JSON).write_text(json.dumps(meta))
        dist.barrier()  # every rank's shards are on disk before rank 0 renames the directory
    dist.barrier()


def load_checkpoint(path: Path, fingerprint: str, model: nn.Module, opt: torch.optim.Optimizer, method: Any, generator: torch.Generator, env: DistEnv) -> tuple[int, int]:
    """Restore :func:`save_checkpoint` output, resharding to this world size; returns (step, metrics lines)."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

    try:
        meta = json.loads((path / _CKPT_JSON).read_text())
    except (OSError, ValueError) as exc:
        raise TrainingError(f"{path}: cannot read checkpoint ({exc})") from None
    if meta.get("format") != _CKPT_FORMAT:
        raise TrainingError(f"{path}: not a distributed checkpoint (written by a single-process run?); rerun without --resume or with strategy 'none'")
    if meta["fingerprint"] != fingerprint:
        raise TrainingError(f"{path}: checkpoint is from a run with other inputs or hyperparameters; remove it or rerun without --resume")
    # DTensor templates first: a fresh optimizer has no state for DCP to load into.
    _opt_templates(model, opt)
    state, _ = _tensor_state(model, opt, method)
    try:
        dcp.load(state, storage_reader=dcp.HuggingFaceStorageReader(str(path / _CKPT_SHARDS)))
    except Exception as exc:  # noqa: BLE001 -- DCP raises several types for a damaged checkpoint
        raise TrainingError(f"{path}: cannot read checkpoint shards ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    m = inner(model)
    set_model_state_dict(m, state["model"])
    set_optimizer_state_dict(m, opt, {"state": state["optim"], "param_groups": meta["param_groups"]})
    method.load_state(state["method"], meta["method"])
    generator.set_state(torch.tensor(meta["generator"], dtype=torch.uint8))
    torch.set_rng_state(torch.tensor(meta["torch_rng"], dtype=torch.uint8))
    return int(meta["step"]), int(meta["metrics_lines"])


# --------------------------------------------------------------------------- the loop


def train_stage(model: nn.Module, loss_fn: LossFn, sampler: Any, method: Any, cfg: Any, env: DistEnv, *, fingerprint: str = "", checkpoint_dir: Path | None = None, resume: bool = False, metrics_path: Path | None = None, progress: Callable[[int, int, dict[str, float]], None] | None = None) -> Any:
    """K optimizer steps of ``method`` on the wrapped ``model`` (its hooks already ``start``-ed).

    The single-process loop of :func:`sambar_artifacts.finetune.train_stage`, with each minibatch
    split across the ranks, metrics and progress on rank 0, and DCP checkpoints.
    """
    from .finetune import StageResult, threads_for
    from .training.loop import open_metrics, optimizer_step

    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, lines = 0, 0
    if resume:
        if checkpoint_dir is None or not (checkpoint_dir / _CKPT_JSON).is_file():
            raise TrainingError(f"--resume: no checkpoint at {checkpoint_dir}")
        start, lines = load_checkpoint(checkpoint_dir, fingerprint, model, opt, method, sampler.generator, env)
    mfile = open_metrics(metrics_path if env.is_main else None, resume, lines)  # rank 0 alone logs
    model.train()
    t0 = time.perf_counter()
    loss_val = float("nan")
    info: dict[str, float] = {}
    try:
        with threads_for(inner(model), cfg.threads):
            for step in range(start + 1, cfg.steps + 1):
                local, scale = split_batch(next(sampler), env)
                with _autocast(env):
                    loss = loss_fn(model, local)
                loss_val = _global_loss(loss.detach() * scale, env)
                if not math.isfinite(loss_val):
                    where = f"; the last good checkpoint is {checkpoint_dir}" if checkpoint_dir and (checkpoint_dir / _CKPT_JSON).exists() else ""
                    raise TrainingError(f"loss is {loss_val} at step {step}; stopping (try a lower --lr){where}")
                opt.zero_grad(set_to_none=True)
                (loss * scale if scale != 1 else loss).backward()
                optimizer_step(method, opt, params, cfg.grad_clip)
                if step % cfg.log_every == 0 or step == cfg.steps:
                    elapsed = time.perf_counter() - t0
                    info = {"loss": loss_val, **global_norms(method.metrics(), env), "steps_per_s": (step - start) / max(elapsed, 1e-9)}
                    if mfile:
                        mfile.write(json.dumps({"step": step, **info}) + "\n")
                        mfile.flush()
                    lines += 1
                if progress and env.is_main:
                    progress(step, cfg.steps, info or {"loss": loss_val})
                if checkpoint_dir is not None and cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                    save_checkpoint(checkpoint_dir, step, fingerprint, model, opt, method, sampler.generator, lines, env)
    finally:
        if mfile:
            mfile.close()
    return StageResult(cfg.steps, loss_val, time.perf_counter() - t0, info)


# --------------------------------------------------------------------------- commands


def _check_method(m: Any, env: DistEnv) -> None:
    from .methods import Method

    if type(m).prepare is not Method.prepare or type(m).finish is not Method.finish:
        raise TrainingError(f"method {m.name!r} swaps or transforms the trained module; it is not supported with strategy {env.strategy!r} (use strategy 'none')")


@dataclass
class DistStage:
    """One finetuning stage set up on this rank (:func:`prepare_finetune`), ready for :func:`train_stage`.

    Attributes:
        model: The wrapped model (DDP, or the FSDP2 root).
        method: The method, ``start``-ed with state laid out like the parameters.
        sampler: The single-process minibatch stream (every rank draws it, keeps its slice).
        prior: Ω̄ᵢ₋₁ laid out like the parameters (``None`` without importance).
        omega: Ωᵢ laid out like the parameters (``None`` without importance).
        config: The TrainConfig in force (a method may fix the estimator, as sambar-xf does).
    """

    parent: Any
    demo_set: Any
    family: Any
    model: nn.Module
    method: Any
    sampler: Any
    data: Mapping[str, torch.Tensor]
    prior: dict[str, torch.Tensor] | None
    omega: dict[str, torch.Tensor] | None
    instruction: str
    fingerprint: str
    config: Any


def prepare_finetune(parent: Any, demo_set: Any, *, task: str, instruction: str | None, method: str, method_params: Mapping[str, Any] | None, config: Any, env: DistEnv, replay: Any = None, allow_repeat: bool = False, allow_task_mismatch: bool = False, trust_remote_code: bool = False) -> DistStage:
    """Checks, Ωᵢ (exact, see the module docstring), the wrapped model and the ``start``-ed method on this rank.

    The input checks are :func:`sambar_artifacts.finetune.finetune`'s own (every rank runs them and
    fails alike); the checks below them are the ones a torchrun job adds.
    """
    from . import finetune as ft
    from .methods import Method, get_method

    m = get_method(method, **dict(method_params or {}))
    p = ft._check_inputs(parent, demo_set, m, Path(), Path(), task=task, instruction=instruction, method=method, config=config, replay=replay,
                         allow_repeat=allow_repeat, allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)
    parent, demo_set, replay_set, instruction, cfg = p.parent, p.demo_set, p.replay_set, p.instruction, p.config
    _check_method(m, env)
    refits = type(m).update_statistics is not Method.update_statistics
    if env.strategy == "fsdp" and refits and cfg.granularity == "sample":
        raise TrainingError(f"method {method!r} with granularity 'sample' recomputes a per-sample Fisher on the finetuned weights, which strategy 'fsdp' does not hold whole; use granularity 'batch' or strategy 'ddp'")
    if cfg.batch_size < env.world_size:
        raise TrainingError(f"batch_size ({cfg.batch_size}) must be >= the world size ({env.world_size}): every rank needs a slice of each minibatch")
    family, model = ft.load_policy(parent, trust_remote_code=trust_remote_code)
    torch.manual_seed(cfg.seed)
    data = family.batches(model, demo_set)
    replay_data = family.batches(model, replay_set) if replay_set is not None else None
    prior_full = parent.importance.to_dict() if parent.importance is not None else None
    sharded_fisher = env.strategy == "fsdp" and cfg.granularity == "batch"
    omega = None
    if prior_full is not None and not sharded_fisher:
        omega = task_importance(family, model, data, cfg, env)  # whole, on the replica
    wrapped = wrap(model, env)
    if prior_full is not None and sharded_fisher:
        omega = _fisher_on_wrapped(family, wrapped, data, cfg, env)
    prior = shard_like(prior_full, wrapped, env) if prior_full is not None else None
    del prior_full
    if omega is not None and not sharded_fisher:
        omega = shard_like(omega, wrapped, env)
    module = inner(wrapped)
    anchor = {k: p.detach().clone() for k, p in module.named_parameters() if p.requires_grad}
    m.start(module, anchor, prior, omega)
    del anchor
    fingerprint = ft._fingerprint(parent.content_id, demo_set.sha256, task, instruction, method, m.hyperparameters(), dataclasses.asdict(cfg), replay_set.sha256 if replay_set else None, "distributed", env.strategy, env.precision)
    sampler = ft.Sampler(data, cfg.batch_size, cfg.seed, replay_data)
    return DistStage(parent, demo_set, family, wrapped, m, sampler, data, prior, omega, instruction, fingerprint, cfg)


def finetune_distributed(
    bundle: Any,
    demos: Any,
    *,
    task: str,
    out: str | Path,
    instruction: str | None = None,
    method: str = "sambar",
    method_params: Mapping[str, Any] | None = None,
    config: Any = None,
    replay: Any = None,
    allow_repeat: bool = False,
    overwrite: bool = False,
    resume: bool = False,
    restart: bool = False,
    allow_task_mismatch: bool = False,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
    strategy: str = "ddp",
    precision: str = "fp32",
    trust_remote_code: bool = False,
) -> Any:
    """:func:`sambar_artifacts.finetune.finetune` on every rank of a torchrun job.

    Returns:
        The saved bundle on rank 0, ``None`` on the other ranks (rank 0 alone writes it).
    """
    from . import finetune as ft
    from .bundle import TaskCount, task_entry

    cfg = config or ft.TrainConfig()
    # finetune's own checks, before a process group exists (every rank fails alike, at once).
    p = ft._prepare(bundle, demos, task=task, out=out, instruction=instruction, method=method, method_params=method_params, config=cfg,
                    replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, restart=restart,
                    allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)
    env = init(strategy, precision)
    try:
        parent, demo_set, out, ckpt = p.parent, p.demo_set, p.out, p.ckpt
        if restart and ckpt.exists() and env.is_main:
            shutil.rmtree(ckpt)
        st = prepare_finetune(parent, demo_set, task=task, instruction=p.instruction, method=method, method_params=method_params, config=cfg, env=env,
                              replay=p.replay_set, allow_repeat=allow_repeat, allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)
        cfg = st.config
        m, family = st.method, st.family
        if env.is_main:
            out.parent.mkdir(parents=True, exist_ok=True)
        dist.barrier()
        result = train_stage(
            st.model, family.loss, st.sampler, m, cfg, env,
            fingerprint=st.fingerprint, checkpoint_dir=ckpt if (cfg.checkpoint_every or resume) else None, resume=resume,
            metrics_path=out.parent / f"{out.name}.metrics.jsonl", progress=progress,
        )
        tc = parent.task_count
        new_importance = None
        if st.prior is not None:
            updated = m.update_statistics(st.prior, tc.total, st.omega, lambda: _fisher_on_wrapped(family, st.model, st.data, cfg, env))
            new_importance = gather_to_main(updated, env)
            st.prior = st.omega = updated = None
        weights = full_state_on_main(st.model, env)
        child = None
        if env.is_main:
            hyper = {"method": m.hyperparameters(), **dataclasses.asdict(cfg), "final_loss": result.final_loss, "seconds": round(result.seconds, 3), "distributed": env.record()}
            entry = task_entry(task, st.instruction, "finetune", demos=demo_set.reference(), method=method, hyperparameters=hyper)
            prov = {**ft.provenance(family, cfg), "update_rule": m.statistics_rule, "distributed": env.record()} if new_importance is not None else None
            child = parent.derive(
                operation={"kind": "finetune", "method": method, "params": hyper},
                weights=weights, importance=new_importance, provenance=prov, new_tasks=[entry],
                task_count=TaskCount(tc.pretrain, tc.finetune + 1),
            )
            child.save(out, overwrite=overwrite)
            if ckpt.exists():
                shutil.rmtree(ckpt, ignore_errors=True)
        dist.barrier()
        return child
    finally:
        shutdown(env)


def _fisher_on_wrapped(family: Any, wrapped: nn.Module, data: Mapping[str, torch.Tensor], cfg: Any, env: DistEnv) -> dict[str, torch.Tensor]:
    """Ω on the wrapped model, laid out like its parameters (FSDP: sharded; DDP: on the module)."""
    from .finetune import importance_batches, importance_losses, threads_for

    batches = importance_batches(data, cfg)
    wrapped.train()
    loss, per_sample, sample_method = importance_losses(family, cfg, seed_offset=env.rank)
    with threads_for(inner(wrapped), cfg.threads):
        if env.strategy == "fsdp":
            return importance_sharded(wrapped, loss, batches, env)
        return importance_replicated(inner(wrapped), loss, batches, env, cfg.granularity, sample_method=sample_method, per_sample_loss_fn=per_sample)


def fisher_distributed(bundle: Any, demos: Any, config: Any = None, *, strategy: str = "ddp", precision: str = "fp32", trust_remote_code: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """:func:`sambar_artifacts.finetune.fisher` on every rank of a torchrun job.

    Returns:
        (Ω, provenance) with whole CPU tensors on rank 0; ``({}, provenance)`` on the other ranks.
    """
    from . import finetune as ft
    from .bundle import Bundle

    env = init(strategy, precision)
    try:
        cfg = config or ft.TrainConfig()
        b = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
        demo_set = ft.policy_demos(ft.get_family(b.policy["family"], trust_remote_code=trust_remote_code), b.policy["config"], demos)
        family, model = ft.load_policy(b, trust_remote_code=trust_remote_code)
        data = family.batches(model, demo_set)
        if env.strategy == "fsdp" and cfg.granularity == "batch":
            omega = _fisher_on_wrapped(family, wrap(model, env), data, cfg, env)
        else:
            omega = task_importance(family, model, data, cfg, env)
        prov = {**ft.provenance(family, cfg), "task_count": 1, "demos": {**demo_set.reference(), "ref": None}, "distributed": env.record()}
        return gather_to_main(omega, env), prov
    finally:
        shutdown(env)
