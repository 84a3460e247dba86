"""One training stage: bundle + demos + method → new bundle (and multi-task pretraining).

The loop is written once for every method (see :mod:`sambar_artifacts.methods`): sample a
minibatch, backward, ``augment_gradients``, AdamW step, ``after_step``. It is deterministic under
a seed on CPU, writes metrics as JSONL, checkpoints its full state atomically (weights,
optimizer, method state, RNG, step) and resumes bit-identically.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from .atomic import atomic_dir
from .bundle import Bundle, TaskCount, task_entry
from .demos import DemoSet, load_demos
from .errors import DemoError, SambarError, TrainingError
from .estimators import ESTIMATORS, PROVENANCE_NAMES, estimate, estimator_of
from .importance import accumulate_importance
from .methods import Method, get_method
from .policies import PolicyFamily, get_family
from .spec import canonical_json

ProgressFn = Callable[[int, int, dict[str, float]], None]


@dataclass(frozen=True)
class TrainConfig:
    """Optimization hyperparameters of a stage (all recorded in the bundle).

    Attributes:
        steps: Optimizer steps K.
        batch_size: Minibatch size.
        lr: AdamW learning rate η.
        weight_decay: AdamW decoupled weight decay (0 by default: decay toward zero is itself
            a form of forgetting).
        seed: Seeds minibatch sampling (training and importance streams are separate).
        grad_clip: Clip the (augmented) gradient norm; ``None`` for no clipping.
        fisher_batches: N_B, minibatches for the importance estimate.
        fisher_batch_size: Their size (default: ``batch_size``).
        granularity: ``batch`` (Algorithm 1) or ``sample`` (eq. 10).
        estimator: ``empirical`` (Algorithm 1: the demonstrated actions) or ``expected`` (the
            policy's own sampled actions); see :mod:`sambar_artifacts.estimators`.
        checkpoint_every: Save a resumable checkpoint every N steps (0: never).
        log_every: Metrics line every N steps.
        threads: torch intra-op threads while training; ``None`` picks 1 for small models
            (under 2M parameters, where threading overhead outweighs the work) and the torch
            default otherwise. Fixed per run, so results are reproducible.
    """

    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.0
    seed: int = 0
    grad_clip: float | None = None
    fisher_batches: int = 50
    fisher_batch_size: int | None = None
    granularity: str = "batch"
    estimator: str = "empirical"
    checkpoint_every: int = 0
    log_every: int = 50
    threads: int | None = None

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "fisher_batches"):
            if getattr(self, name) < 1:
                raise TrainingError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise TrainingError(f"--lr must be > 0, got {self.lr}")
        if self.granularity not in ("batch", "sample"):
            raise TrainingError(f"--granularity must be 'batch' or 'sample', got {self.granularity!r}")
        if self.estimator not in ESTIMATORS:
            raise TrainingError(f"--estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.checkpoint_every < 0:
            raise TrainingError("--checkpoint-every must be >= 0")


# --------------------------------------------------------------------------- data


def _frame_instructions(demos: DemoSet) -> list[str]:
    return [demos.instructions[i] for i in demos.task_index.tolist()]


class Sampler:
    """Minibatches drawn uniformly with replacement from frame tensors, from a seeded generator.

    With ``replay``, half of each batch comes from the replay tensors (co-training).
    """

    def __init__(self, data: Mapping[str, torch.Tensor], batch_size: int, seed: int, replay: Mapping[str, torch.Tensor] | None = None):
        self.data = data
        self.replay = replay
        self.batch_size = batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.n = len(next(iter(data.values())))
        if self.n == 0:
            raise DemoError("the demo set has no frames")

    def __next__(self) -> dict[str, torch.Tensor]:
        if self.replay is None:
            idx = torch.randint(self.n, (self.batch_size,), generator=self.generator)
            return {k: v[idx] for k, v in self.data.items()}
        half = self.batch_size // 2
        m = len(next(iter(self.replay.values())))
        a = torch.randint(self.n, (self.batch_size - half,), generator=self.generator)
        b = torch.randint(m, (half,), generator=self.generator)
        return {k: torch.cat([self.data[k][a], self.replay[k][b]]) for k in self.data}

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return self


def importance_batches(data: Mapping[str, torch.Tensor], cfg: TrainConfig) -> list[dict[str, torch.Tensor]]:
    """The N_B minibatches IMPORTANCE(θ, D) draws, from their own seeded stream."""
    sampler = Sampler(data, cfg.fisher_batch_size or cfg.batch_size, seed=cfg.seed + 1_000_003)
    return [next(sampler) for _ in range(cfg.fisher_batches)]


def task_importance(family: PolicyFamily, model: nn.Module, data: Mapping[str, torch.Tensor], cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """Ωᵢ ← IMPORTANCE(θ*ᵢ₋₁, Dᵢ) with ``cfg.estimator`` (the BC loss by default), model in train mode."""
    model.train()
    with threads_for(model, cfg.threads):
        return estimate(family, model, importance_batches(data, cfg), cfg.estimator, cfg.granularity, seed=cfg.seed + 2_000_003)


def provenance(family: PolicyFamily, cfg: TrainConfig) -> dict[str, Any]:
    """Importance provenance fields for a bundle written by this module."""
    return {
        "granularity": cfg.granularity,
        "estimator": PROVENANCE_NAMES[cfg.estimator],
        "batch_size": cfg.fisher_batch_size or cfg.batch_size,
        "num_batches": cfg.fisher_batches,
        "loss": family.loss_name,
        "reduction": "mean",
        "seed": cfg.seed,
        "model_mode": "train",
    }


# --------------------------------------------------------------------------- checkpoints

_CKPT_TENSORS = "state.safetensors"
_CKPT_JSON = "state.json"


def _generator_state(g: torch.Generator) -> list[int]:
    return g.get_state().tolist()


def _save_checkpoint(path: Path, step: int, fingerprint: str, model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler, metrics_lines: int) -> None:
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    osd = opt.state_dict()
    for i, st in osd["state"].items():
        for key, val in st.items():
            tensors[f"opt.{i}.{key}"] = val.detach().clone().contiguous() if torch.is_tensor(val) else torch.tensor(val)
    tensors.update({f"method.{k}": v.detach().contiguous() for k, v in method.state_tensors().items()})
    meta = {
        "step": step,
        "fingerprint": fingerprint,
        "param_groups": osd["param_groups"],
        "opt_keys": {str(i): sorted(st) for i, st in osd["state"].items()},
        "generator": _generator_state(sampler.generator),
        "torch_rng": torch.get_rng_state().tolist(),
        "method": method.state_scalars(),
        "metrics_lines": metrics_lines,
    }
    with atomic_dir(path, overwrite=True, what="checkpoint") as tmp:
        save_file(tensors, str(tmp / _CKPT_TENSORS), metadata={"format": "pt"})
        (tmp / _CKPT_JSON).write_text(json.dumps(meta))


def _load_checkpoint(path: Path, fingerprint: str, model: nn.Module, opt: torch.optim.Optimizer, method: Method, sampler: Sampler) -> tuple[int, int]:
    try:
        meta = json.loads((path / _CKPT_JSON).read_text())
        tensors = load_file(str(path / _CKPT_TENSORS))
    except (OSError, ValueError) as exc:
        raise TrainingError(f"{path}: cannot read checkpoint ({exc})") from None
    if meta["fingerprint"] != fingerprint:
        raise TrainingError(f"{path}: checkpoint is from a run with other inputs or hyperparameters; remove it or rerun without --resume")
    model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    state = {int(i): {key: tensors[f"opt.{i}.{key}"] for key in keys} for i, keys in meta["opt_keys"].items()}
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    method.load_state({k[len("method."):]: v for k, v in tensors.items() if k.startswith("method.")}, meta["method"])
    sampler.generator.set_state(torch.tensor(meta["generator"], dtype=torch.uint8))
    torch.set_rng_state(torch.tensor(meta["torch_rng"], dtype=torch.uint8))
    return int(meta["step"]), int(meta["metrics_lines"])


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
    fingerprint: str = "",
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


@contextlib.contextmanager
def threads_for(model: nn.Module, threads: int | None) -> Iterator[None]:
    """Set torch's intra-op threads for a model's size for the duration of a block."""
    before = torch.get_num_threads()
    if threads is None:
        threads = 1 if sum(p.numel() for p in model.parameters()) < 2_000_000 else before
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train_stage(model, loss_fn, sampler, method, cfg, params, fingerprint, checkpoint_dir, resume, metrics_path, progress) -> StageResult:
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, lines = 0, 0
    if resume:
        if checkpoint_dir is None or not (checkpoint_dir / _CKPT_JSON).is_file():
            raise TrainingError(f"--resume: no checkpoint at {checkpoint_dir}")
        start, lines = _load_checkpoint(checkpoint_dir, fingerprint, model, opt, method, sampler)
    mfile = None
    if metrics_path is not None:
        if resume and metrics_path.exists():
            kept = metrics_path.read_text().splitlines(keepends=True)[:lines]
            metrics_path.write_text("".join(kept))
        elif not resume:
            metrics_path.write_text("")
        mfile = open(metrics_path, "a")
    model.train()
    t0 = time.perf_counter()
    loss_val = float("nan")
    info: dict[str, float] = {}
    try:
        for step in range(start + 1, cfg.steps + 1):
            batch = next(sampler)
            loss = loss_fn(model, batch)
            loss_val = float(loss.detach())
            if not math.isfinite(loss_val):
                where = f"; the last good checkpoint is {checkpoint_dir}" if checkpoint_dir and (checkpoint_dir / _CKPT_JSON).exists() else ""
                raise TrainingError(f"loss is {loss_val} at step {step}; stopping (try a lower --lr){where}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            method.augment_gradients()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            method.after_step()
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


# --------------------------------------------------------------------------- bundle level


def load_policy(bundle: Bundle) -> tuple[PolicyFamily, nn.Module]:
    """Rebuild a bundle's policy module and load its weights (strictly).

    Parameters without an importance entry are frozen when the bundle has importance (SPEC §2).
    """
    family = get_family(bundle.policy["family"])
    model = family.build(bundle.policy["config"])
    state = bundle.state_dict()
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise SambarError(f"{bundle.path}: weights do not fit the {family.name} policy (missing {missing[:3]}, unexpected {unexpected[:3]})")
    if bundle.importance is not None:
        covered = set(bundle.importance)
        for k, p in model.named_parameters():
            p.requires_grad_(k in covered)
    return family, model


def check_demos_fit(family: PolicyFamily, config: dict[str, Any], demos: DemoSet) -> None:
    """Refuse demos whose state/action sizes do not match the policy."""
    obs_dim, act_dim = family.io_dims(config)
    where = demos.path or "demos"
    if demos.obs_dim != obs_dim:
        raise DemoError(f"{where}: observation size {demos.obs_dim} does not match the policy's {obs_dim}")
    if demos.act_dim != act_dim:
        raise DemoError(f"{where}: action size {demos.act_dim} does not match the policy's {act_dim}")
    if demos.num_frames == 0:
        raise DemoError(f"{where}: the demo set is empty")


def _fingerprint(*parts: Any) -> str:
    return hashlib.sha256(canonical_json([str(p) if not isinstance(p, (dict, list, int, float, str, type(None))) else p for p in parts])).hexdigest()


def finetune(
    bundle: Bundle | str | Path,
    demos: DemoSet | str | Path,
    *,
    task: str,
    out: str | Path,
    instruction: str | None = None,
    method: str = "sambar",
    method_params: Mapping[str, Any] | None = None,
    config: TrainConfig = TrainConfig(),
    replay: DemoSet | str | Path | None = None,
    allow_repeat: bool = False,
    overwrite: bool = False,
    resume: bool = False,
    progress: ProgressFn | None = None,
) -> Bundle:
    """Learn one new task into a bundle: Ωᵢ, the method's training stage, Ω̄ update (eq. 11).

    Args:
        bundle: The parent bundle (θ*ᵢ₋₁, Ω̄ᵢ₋₁, m+i−1 tasks).
        demos: The new task's demonstrations (a :class:`DemoSet` or a LeRobot v3 directory).
        task: Name of the new task in the ledger.
        out: Directory of the new bundle. Metrics go to ``OUT.metrics.jsonl`` and checkpoints
            to ``OUT.ckpt/`` beside it.
        instruction: The task's language instruction (default: the demo set's, if it has one).
        method: A name from :data:`sambar_artifacts.methods.METHODS`.
        method_params: The method's hyperparameters (rho, eps, lam, alpha, fisher).
        config: Optimization hyperparameters.
        replay: Earlier tasks' demos, for ``cotrain`` only.
        allow_repeat: Accept a task name already in the ledger.
        overwrite: Replace an existing ``out``.
        resume: Continue from ``OUT.ckpt/``.
        progress: Called as ``progress(step, total, metrics)``.

    Returns:
        The saved new bundle: weights θ*ᵢ, Ω̄ᵢ, the task appended (count m+i), lineage → parent.
    """
    parent = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
    demo_set = demos if isinstance(demos, DemoSet) else load_demos(demos)
    out = Path(out)
    if out.exists() and not overwrite:
        raise SambarError(f"{out}: bundle directory already exists (pass --overwrite to replace it)")
    if task in {t["name"] for t in parent.tasks} and not allow_repeat:
        raise SambarError(f"--task: {task!r} is already in the task ledger of {parent.path} (pass --allow-repeat to learn it again)")
    if instruction is None:
        if len(set(demo_set.instructions)) != 1:
            raise SambarError("--instruction: the demo set holds several tasks; say which instruction the new task has")
        instruction = demo_set.instructions[0]
    m = get_method(method, **dict(method_params or {}))
    if getattr(m, "estimator", None):  # a method that fixes its importance estimator (sambar-xf)
        config = dataclasses.replace(config, estimator=m.estimator)
    if m.needs_importance and parent.importance is None:
        raise TrainingError(f"--method {method} needs the bundle's importance Ω̄, and {parent.path} has none (make one with `sambar fisher` then `sambar init --importance`, or `sambar pretrain`)")
    replay_set = None
    if m.needs_replay:
        if replay is None:
            raise TrainingError(f"--method {method} needs --replay DEMOS (earlier tasks' demonstrations)")
        replay_set = replay if isinstance(replay, DemoSet) else load_demos(replay)
    family, model = load_policy(parent)
    check_demos_fit(family, parent.policy["config"], demo_set)
    torch.manual_seed(config.seed)
    data = family.dataset(model, demo_set.observations, demo_set.actions, _frame_instructions(demo_set))
    replay_data = None
    if replay_set is not None:
        check_demos_fit(family, parent.policy["config"], replay_set)
        replay_data = family.dataset(model, replay_set.observations, replay_set.actions, _frame_instructions(replay_set))
    prior = parent.importance.to_dict() if parent.importance is not None else None
    if prior is not None and estimator_of(parent.manifest.importance_provenance) != config.estimator:
        raise TrainingError(f"estimator: {parent.path} carries Ω̄ from the {estimator_of(parent.manifest.importance_provenance)!r} estimator and this stage would add {config.estimator!r}; eq. (11) only averages importances of one estimator")
    omega = task_importance(family, model, data, config) if prior is not None else None
    # The method may train another module (LoRA: the policy wrapped with adapters).
    train_model = m.prepare(model)
    anchor = {k: p.detach().clone() for k, p in train_model.named_parameters() if p.requires_grad}
    m.start(train_model, anchor, prior, omega)

    fingerprint = _fingerprint(parent.content_id, demo_set.sha256, task, instruction, method, m.hyperparameters(), dataclasses.asdict(config), replay_set.sha256 if replay_set else None)
    sampler = Sampler(data, config.batch_size, config.seed, replay_data)
    ckpt = out.parent / f"{out.name}.ckpt"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = train_stage(
        train_model, family.loss, sampler, m, config,
        fingerprint=fingerprint, checkpoint_dir=ckpt if (config.checkpoint_every or resume) else None, resume=resume,
        metrics_path=out.parent / f"{out.name}.metrics.jsonl", progress=progress,
    )
    kept = m.finish(train_model)
    model = kept if isinstance(kept, nn.Module) else model

    tc = parent.task_count
    new_importance = None
    if prior is not None:
        if m.statistics_fisher == "end":
            omega = task_importance(family, model, data, config)
        new_importance = accumulate_importance(prior, tc.total, omega)
    hyper = {"method": m.hyperparameters(), **dataclasses.asdict(config), "final_loss": result.final_loss, "seconds": round(result.seconds, 3)}
    entry = task_entry(task, instruction, "finetune", demos=demo_set.reference(), method=method, hyperparameters=hyper)
    child = parent.derive(
        operation={"kind": "finetune", "method": method, "params": hyper},
        weights={k: v.detach().clone() for k, v in model.state_dict().items()},
        importance=new_importance,
        provenance=provenance(family, config) if new_importance is not None else None,
        new_tasks=[entry],
        task_count=TaskCount(tc.pretrain, tc.finetune + 1),
    )
    child.save(out, overwrite=overwrite)
    if ckpt.exists():
        shutil.rmtree(ckpt, ignore_errors=True)
    return child


def fisher(bundle: Bundle | str | Path, demos: DemoSet | str | Path, config: TrainConfig = TrainConfig()) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Ω of a demo set for a bundle's policy, and its provenance (for ``sambar fisher``)."""
    b = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
    demo_set = demos if isinstance(demos, DemoSet) else load_demos(demos)
    family, model = load_policy(b)
    check_demos_fit(family, b.policy["config"], demo_set)
    data = family.dataset(model, demo_set.observations, demo_set.actions, _frame_instructions(demo_set))
    omega = task_importance(family, model, data, config)
    return omega, {**provenance(family, config), "task_count": 1, "demos": demo_set.reference()}


def pretrain(
    demos: DemoSet,
    *,
    out: str | Path,
    family_name: str = "mlp-gaussian",
    policy_config: Mapping[str, Any] | None = None,
    config: TrainConfig = TrainConfig(steps=6000, lr=1e-3),
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    importance_progress: Callable[[int, int], None] | None = None,
) -> Bundle:
    """Multi-task BC of a new policy on m tasks, then Ω̄₀ = the mean of the per-task importances.

    This is "the importance released with the pretrained model": each task's Ω is estimated as
    in :func:`finetune` (N_B minibatches of that task's demos at the final weights), and m is
    recorded so the first finetuning weights Ω̄₀ by m (eq. 11).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise SambarError(f"{out}: bundle directory already exists (pass --overwrite to replace it)")
    family = get_family(family_name)
    cfg = family.default_config(demos.obs_dim, demos.act_dim, **dict(policy_config or {}))
    torch.manual_seed(config.seed)
    model = family.build(cfg)
    family.fit_normalization(model, demos.observations, demos.actions)
    data = family.dataset(model, demos.observations, demos.actions, _frame_instructions(demos))
    sampler = Sampler(data, config.batch_size, config.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = train_stage(model, family.loss, sampler, get_method("sft"), config, metrics_path=out.parent / f"{out.name}.metrics.jsonl", progress=progress)
    names = list(dict.fromkeys(demos.task_names))
    per_task: list[dict[str, torch.Tensor]] = []
    for i, name in enumerate(names):
        sub = demos.subset([name])
        sub_data = family.dataset(model, sub.observations, sub.actions, _frame_instructions(sub))
        per_task.append(task_importance(family, model, sub_data, config))
        if importance_progress:
            importance_progress(i + 1, len(names))
    omega_bar: dict[str, torch.Tensor] | None = None
    for i, om in enumerate(per_task):
        omega_bar = accumulate_importance(omega_bar, i, om)
    hyper = {**dataclasses.asdict(config), "final_loss": result.final_loss, "seconds": round(result.seconds, 3)}
    tasks = []
    for name in names:
        sub = demos.subset([name])
        tasks.append(task_entry(name, sub.instructions[0], "pretrain", demos=sub.reference(), method="bc", hyperparameters={"joint": True}))
    bundle = Bundle.create(
        {k: v.detach().clone() for k, v in model.state_dict().items()},
        policy={"family": family.name, "config": cfg},
        importance=omega_bar,
        provenance=provenance(family, config),
        tasks=tasks,
        task_count=TaskCount(len(names), 0),
        operation={"kind": "pretrain", "method": "bc", "params": hyper},
    )
    bundle.save(out, overwrite=overwrite)
    return bundle
