"""The training loop, written once for every method.

Sample a minibatch, backward, ``augment_gradients``, AdamW step, ``after_step``. Deterministic under
a seed on CPU; metrics go to JSONL; checkpoints every N steps and resumes bit-identically."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .. import hardware
from ..atomic import open_output_file
from ..errors import TrainingError
from ..methods import Method
from ..policies import threads_for
from .checkpoint import _CKPT_JSON, _load_checkpoint, _save_checkpoint
from .config import TrainConfig
from .sampler import Sampler

ProgressFn = Callable[[int, int, dict[str, float]], None]


# --------------------------------------------------------------------------- the loop


@dataclass
class StageResult:
    steps: int
    final_loss: float
    seconds: float
    metrics: dict[str, float]


def train_stage(
    model: nn.Module,
    loss_fn: Callable[[nn.Module, Any], torch.Tensor],
    sampler: Sampler,
    method: Method,
    cfg: TrainConfig,
    *,
    fingerprint: str | Mapping[str, Any] = "",
    checkpoint_dir: Path | None = None,
    resume: bool = False,
    metrics_path: Path | None = None,
    progress: ProgressFn | None = None,
) -> StageResult:
    """Run K optimizer steps of ``method`` on ``model`` (already at θ*ᵢ₋₁ and ``method.start``-ed).

    Raises:
        TrainingError: A non-finite loss (the last good checkpoint is kept).
    """
    params = [p for p in model.parameters() if p.requires_grad]
    with threads_for(model, cfg.threads):
        return _train_stage(model, loss_fn, sampler, method, cfg, params, fingerprint, checkpoint_dir, resume, metrics_path, progress)


def optimizer_step(method: Method, opt: torch.optim.Optimizer, params: Any, grad_clip: float | None) -> None:
    """One update once the gradients are in: the method's two hooks around clipping and the optimizer step.

    The order is the method's contract (Algorithm 1's gradient term before clipping and the step,
    the dual update after it), shared by the single-process and the torchrun loops.
    """
    method.augment_gradients()
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    method.after_step()


def open_metrics(metrics_path: Path | None, resume: bool, lines: int) -> Any:
    """The metrics JSONL opened for appending: emptied for a new run, cut back to the checkpoint's
    ``lines`` on resume (so lines logged after the checkpoint are not repeated); None without a path."""
    if metrics_path is None:
        return None
    if resume and metrics_path.exists():
        with open_output_file(metrics_path, "r") as fh:  # never through a symlink planted there
            kept = fh.read().splitlines(keepends=True)[:lines]
        with open_output_file(metrics_path, "w") as fh:
            fh.write("".join(kept))
    elif not resume:
        open_output_file(metrics_path, "w").close()
    return open_output_file(metrics_path, "a")


def _train_stage(model, loss_fn, sampler, method, cfg, params, fingerprint, checkpoint_dir, resume, metrics_path, progress) -> StageResult:
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, lines = 0, 0
    if resume:
        if checkpoint_dir is None or not (checkpoint_dir / _CKPT_JSON).is_file():
            raise TrainingError(f"--resume: no checkpoint at {checkpoint_dir}")
        start, lines = _load_checkpoint(checkpoint_dir, fingerprint, model, opt, method, sampler)
    mfile = open_metrics(metrics_path, resume, lines)
    model.train()
    t0 = time.perf_counter()
    loss_val = float("nan")
    info: dict[str, float] = {}
    try:
        for step in range(start + 1, cfg.steps + 1):
            batch = next(sampler)
            with hardware.autocast(cfg.device, cfg.precision):
                loss = loss_fn(model, batch)
            loss_val = float(loss.detach())
            if not math.isfinite(loss_val):
                where = f"; the last good checkpoint is {checkpoint_dir}" if checkpoint_dir and (checkpoint_dir / _CKPT_JSON).exists() else ""
                raise TrainingError(f"loss is {loss_val} at step {step}; stopping (try a lower --lr){where}")
            opt.zero_grad(set_to_none=True)
            if cfg.grad_accum == 1:
                loss.backward()
            else:  # the mean over grad_accum minibatches: each backward adds loss / grad_accum
                (loss / cfg.grad_accum).backward()
                for _ in range(cfg.grad_accum - 1):
                    with hardware.autocast(cfg.device, cfg.precision):
                        more = loss_fn(model, next(sampler))
                    loss_val += float(more.detach())
                    (more / cfg.grad_accum).backward()
                loss_val /= cfg.grad_accum
                if not math.isfinite(loss_val):
                    raise TrainingError(f"loss is {loss_val} at step {step}; stopping (try a lower --lr)")
            optimizer_step(method, opt, params, cfg.grad_clip)
            if step % cfg.log_every == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - t0
                info = {"loss": loss_val, **method.metrics(), "steps_per_s": (step - start) / max(elapsed, 1e-9)}
                if mfile:
                    mfile.write(json.dumps({"step": step, **info}) + "\n")
                    mfile.flush()
                    lines += 1
            if progress:
                progress(step, cfg.steps, info or {"loss": loss_val})
            if checkpoint_dir is not None and cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                _save_checkpoint(checkpoint_dir, step, fingerprint, model, opt, method, sampler, lines)
    finally:
        if mfile:
            mfile.close()
    return StageResult(cfg.steps, loss_val, time.perf_counter() - t0, info)
