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
import datetime
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from .atomic import atomic_dir
from .bundle import Bundle
from .data import DemoSet
from .errors import TrainingError
from .importance import batch_fisher_sums, sample_fisher_sums
from .methods import Method
from .policies import FrameBatches, PolicyFamily, get_family, load_policy, policy_demos, threads_for
from .training.checkpoint import fingerprint_differences, fingerprint_fields
from .training.config import TrainConfig
from .training.importance import importance_losses, provenance
from .constants import PRECISIONS
from .training.layout import STRATEGIES, Layout, check_strategy
from .training.sampler import Sampler, importance_batches

__all__ = ["PRECISIONS", "STRATEGIES", "DistEnv", "DistLayout", "check_strategy", "fisher_distributed", "full_state_on_main", "gather_to_main",
           "importance_replicated", "importance_sharded", "init", "inner", "rank_batches", "rank_slice", "shard_like", "shutdown", "split_batch", "wrap"]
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
            count = batch_fisher_sums(model, loss_fn, mine, params, acc, None)
        else:
            count = sample_fisher_sums(model, loss_fn, mine, params, acc, None, sample_method, per_sample_loss_fn)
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


def task_importance(family: PolicyFamily, model: nn.Module, data: FrameBatches, cfg: TrainConfig, env: DistEnv) -> dict[str, torch.Tensor]:
    """Ωᵢ on a whole replica (any strategy; the FSDP batch path is :func:`importance_sharded`)."""
    model.to(env.device).train()
    with threads_for(model, cfg.threads):
        loss, per_sample, sample_method = importance_losses(family, cfg, seed_offset=env.rank)
        return importance_replicated(model, loss, importance_batches(data, cfg), env, cfg.granularity, sample_method=sample_method, per_sample_loss_fn=per_sample)


def _is_fsdp(model: nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(model, FSDPModule)


def _fisher_on_wrapped(family: PolicyFamily, wrapped: nn.Module, data: FrameBatches, cfg: TrainConfig, env: DistEnv) -> dict[str, torch.Tensor]:
    """Ω on the FSDP2-sharded model, sharded like its parameters (each minibatch split across the ranks)."""
    wrapped.train()
    loss, _, _ = importance_losses(family, cfg, seed_offset=env.rank)
    with threads_for(wrapped, cfg.threads):
        return importance_sharded(wrapped, loss, importance_batches(data, cfg), env)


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


def save_checkpoint(path: Path, step: int, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Any, generator: torch.Generator, metrics_lines: int, env: DistEnv) -> None:
    """A sharded DCP checkpoint of {model, optimizer, method state} plus scalars, replacing ``path`` atomically.

    Every rank writes its shards into a hidden sibling directory; rank 0 renames it into place
    only after all ranks finished (a rank killed midway leaves the previous checkpoint as it was).
    """
    import torch.distributed.checkpoint as dcp

    state, groups = _tensor_state(model, opt, method)
    fields, digest = fingerprint_fields(fingerprint)
    ctx = atomic_dir(path, overwrite=True, what="checkpoint") if env.is_main else contextlib.nullcontext(None)
    with ctx as tmp:
        where = Path(_broadcast_str(str(tmp) if tmp is not None else None, env))
        dcp.save(state, storage_writer=dcp.HuggingFaceStorageWriter(str(where / _CKPT_SHARDS), save_distributed=True))
        if env.is_main:
            meta = {
                "format": _CKPT_FORMAT, "step": step, "fingerprint": digest, "fields": fields, "param_groups": groups,
                "generator": generator.get_state().tolist(), "torch_rng": torch.get_rng_state().tolist(),
                "method": method.state_scalars(), "metrics_lines": metrics_lines, "distributed": env.record(),
            }
            (where / _CKPT_JSON).write_text(json.dumps(meta))
        dist.barrier()  # every rank's shards are on disk before rank 0 renames the directory
    dist.barrier()


def load_checkpoint(path: Path, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Any, generator: torch.Generator, env: DistEnv) -> tuple[int, int]:
    """Restore :func:`save_checkpoint` output, resharding to this world size; returns (step, metrics lines)."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

    try:
        from .bounded import read_json_limited

        meta = read_json_limited(path / _CKPT_JSON)
    except (OSError, ValueError) as exc:
        raise TrainingError(f"{path}: cannot read checkpoint ({exc})") from None
    if meta.get("format") != _CKPT_FORMAT:
        raise TrainingError(f"{path}: not a distributed checkpoint (written by a single-process run?); rerun without --resume or with strategy 'none'")
    fields, digest = fingerprint_fields(fingerprint)
    if meta["fingerprint"] != digest:
        diffs = fingerprint_differences(meta.get("fields") or {}, fields) if meta.get("fields") and fields else []
        what = "; ".join(diffs) if diffs else "other inputs or hyperparameters"
        raise TrainingError(f"{path}: checkpoint is from a run with different settings ({what}); rerun with the checkpoint's values, or pass restart=True to discard it")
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


# --------------------------------------------------------------------------- the layout


class DistLayout(Layout):
    """This rank of a torchrun job as the stage's process layout (DDP or FSDP2; see the module docstring)."""

    def __init__(self, env: DistEnv) -> None:
        super().__init__(env.device, env.precision)
        self.env = env
        self.strategy = env.strategy
        self.is_main = env.is_main
        self.world_size = env.world_size

    def check(self, method: Method, cfg: TrainConfig) -> None:
        env = self.env
        if type(method).prepare is not Method.prepare or type(method).finish is not Method.finish:
            raise TrainingError(f"method {method.name!r} swaps or transforms the trained module; it is not supported with strategy {env.strategy!r} (use strategy 'none')")
        refits = type(method).update_statistics is not Method.update_statistics
        if env.strategy == "fsdp" and refits and cfg.granularity == "sample":
            raise TrainingError(f"method {method.name!r} with granularity 'sample' recomputes a per-sample Fisher on the finetuned weights, which strategy 'fsdp' does not hold whole; use granularity 'batch' or strategy 'ddp'")
        if cfg.batch_size < env.world_size:
            raise TrainingError(f"batch_size ({cfg.batch_size}) must be >= the world size ({env.world_size}): every rank needs a slice of each minibatch")

    def data_device(self) -> torch.device:
        return torch.device("cpu")  # each rank moves its slice (split_batch)

    def place(self, tensors: Mapping[str, torch.Tensor] | None, model: nn.Module) -> dict[str, torch.Tensor] | None:
        return shard_like(tensors, model, self.env) if tensors is not None else None

    def wrap(self, model: nn.Module) -> nn.Module:
        return wrap(model, self.env)

    def inner(self, model: nn.Module) -> nn.Module:
        return inner(model)

    def importance_before_wrap(self, cfg: TrainConfig) -> bool:
        # FSDP2's batch Fisher runs on the shards; everything else on a whole replica, before sharding.
        return not (self.env.strategy == "fsdp" and cfg.granularity == "batch")

    def importance(self, family: PolicyFamily, model: nn.Module, data: FrameBatches, cfg: TrainConfig) -> dict[str, torch.Tensor]:
        if _is_fsdp(model):
            return _fisher_on_wrapped(family, model, data, cfg, self.env)
        return task_importance(family, inner(model), data, cfg, self.env)

    def split(self, batch: Any) -> tuple[Any, float]:
        return split_batch(batch, self.env)

    def global_loss(self, loss: torch.Tensor, scale: float) -> float:
        return _global_loss(loss.detach() * scale, self.env)

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        return _autocast(self.env)

    def no_sync(self, model: nn.Module, last: bool) -> contextlib.AbstractContextManager[Any]:
        # DDP all-reduces once, on the last micro-batch; FSDP2 reduce-scatters each one into the sharded grads.
        if self.env.strategy == "ddp" and not last:
            return model.no_sync()  # type: ignore[operator]
        return contextlib.nullcontext()

    def metrics(self, values: Mapping[str, float]) -> dict[str, float]:
        return global_norms(values, self.env)

    def save_checkpoint(self, path: Path, step: int, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler, metrics_lines: int) -> None:
        save_checkpoint(path, step, fingerprint, model, opt, method, sampler.generator, metrics_lines, self.env)

    def load_checkpoint(self, path: Path, fingerprint: str | Mapping[str, Any], model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler) -> tuple[int, int]:
        return load_checkpoint(path, fingerprint, model, opt, method, sampler.generator, self.env)

    def gather(self, tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return gather_to_main(tensors, self.env)

    def full_state(self, model: nn.Module) -> dict[str, torch.Tensor]:
        return full_state_on_main(model, self.env)

    def record(self) -> dict[str, Any]:
        return {"distributed": self.env.record()}

    def barrier(self) -> None:
        dist.barrier()

    def close(self) -> None:
        shutdown(self.env)


# --------------------------------------------------------------------------- sambar fisher


def fisher_distributed(bundle: Bundle | str | Path, demos: DemoSet | str | Path, config: TrainConfig | None = None, *, strategy: str = "ddp", precision: str = "fp32", trust_remote_code: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """:func:`sambar_artifacts.finetune.fisher` on every rank of a torchrun job.

    Returns:
        (Ω, provenance) with whole CPU tensors on rank 0; ``({}, provenance)`` on the other ranks.
    """
    env = init(strategy, precision)
    try:
        cfg = config or TrainConfig()
        b = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
        demo_set = policy_demos(get_family(b.policy["family"], trust_remote_code=trust_remote_code), b.policy["config"], demos)
        family, model = load_policy(b, trust_remote_code=trust_remote_code)
        data = family.batches(model, demo_set)
        if env.strategy == "fsdp" and cfg.granularity == "batch":
            omega = _fisher_on_wrapped(family, wrap(model, env), data, cfg, env)
        else:
            omega = task_importance(family, model, data, cfg, env)
        prov = {**provenance(family, cfg), "task_count": 1, "demos": {**demo_set.reference(), "ref": None}, "distributed": env.record()}
        return gather_to_main(omega, env), prov
    finally:
        shutdown(env)
