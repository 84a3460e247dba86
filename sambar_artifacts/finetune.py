"""One training stage: bundle + demos + method → new bundle (and multi-task pretraining).

This module is the stage: checks, Ωᵢ, the method's training run (:mod:`sambar_artifacts.training`:
config, sampler, checkpoints, the loop written once for every method), the Ω̄ update, the child
bundle.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import hardware
from .atomic import locks_output
from .bundle import Bundle, TaskCount, check_bundle_output, task_entry
from .data import DemoSet, load_demos
from .errors import DemoError, SambarError, TrainingError
from .estimators import PROVENANCE_NAMES, estimator_of, loss_for
from .importance import accumulate_importance, estimate_importance
from .methods import Method, get_method
from .policies import FrameBatches, PolicyFamily, PolicyFeature, build_policy, get_family, load_policy, threads_for
from .policies import check_demos_fit as _check_features
from .policies.base import feature_type_of
from .spec import canonical_json
from .training.checkpoint import _CKPT_JSON, _fields_and_hash, _jsonable, checkpoint_path, checkpoint_step, fingerprint_differences  # noqa: F401  (re-exported)
from .training.config import TrainConfig
from .training.loop import StageResult, train_stage  # noqa: F401  (re-exported)
from .training.sampler import Sampler, importance_batches

ProgressFn = Callable[[int, int, dict[str, float]], None]



def importance_losses(family: PolicyFamily, cfg: TrainConfig, seed_offset: int = 0) -> tuple[Callable[..., torch.Tensor], Callable[..., torch.Tensor | None] | None, str]:
    """What Ωᵢ is estimated from, for ``cfg``: (loss, per-sample loss or None, per-sample method).

    One choice for the single-process and the torchrun paths. ``seed_offset`` gives each rank
    its own action samples under ``estimator='expected'``.
    """
    loss = loss_for(family, cfg.estimator, seed=cfg.seed + 2_000_003 + seed_offset)
    # Per-sample losses only where a batch couples its samples (batch norm): elsewhere the
    # layer-wise hooks of estimate_importance are exact and far faster.
    per_sample = family.per_sample_loss if family.samples_interact and cfg.estimator == "empirical" else None
    # Where samples interact (or a layer keeps the batch off dim 0, as ACT's transformer does),
    # the layer hooks do not apply: vmap, or one backward per sample, is exact.
    sample_method = "vmap" if family.samples_interact else "hooks"
    return loss, per_sample, sample_method


def task_importance(family: PolicyFamily, model: nn.Module, data: FrameBatches, cfg: TrainConfig, progress: Callable[[int], None] | None = None) -> dict[str, torch.Tensor]:
    """Ωᵢ ← IMPORTANCE(θ*ᵢ₋₁, Dᵢ) with ``cfg.estimator`` (the BC loss by default), model in train mode."""
    model.train()
    with threads_for(model, cfg.threads):
        loss, per_sample, sample_method = importance_losses(family, cfg)
        loss = hardware.with_autocast(loss, cfg.device, cfg.precision)
        if per_sample is not None:
            per_sample = hardware.with_autocast(per_sample, cfg.device, cfg.precision)
        return estimate_importance(model, loss, importance_batches(data, cfg), granularity=cfg.granularity, progress=progress,
                                   per_sample_loss_fn=per_sample, sample_method=sample_method)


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


# --------------------------------------------------------------------------- bundle level


def check_demos_fit(family: PolicyFamily, config: dict[str, Any], demos: DemoSet) -> None:
    """Refuse demos that lack a feature the policy reads or whose shapes do not match it."""
    _check_features(family, config, demos)


def policy_demos(family: PolicyFamily, config: dict[str, Any], demos: DemoSet | str | Path) -> DemoSet:
    """A demo set as the policy reads it: only the features it uses are loaded, then checked to fit.

    A camera (video, depth) the policy never reads is neither decoded nor refused.
    """
    if not isinstance(demos, DemoSet):
        used = {*family.input_features(config), *family.output_features(config)}
        demos = load_demos(demos, features=used)
    check_demos_fit(family, config, demos)
    return demos


def demo_features(demos: DemoSet) -> dict[str, PolicyFeature]:
    """A demo set's data features as policy features (images as ``(C, H, W)``)."""
    out = {}
    for key in demos.feature_keys:
        shape = tuple(demos.features[key]["shape"])
        if demos.features[key]["dtype"] in ("image", "video"):
            shape = (shape[2], shape[0], shape[1])
        out[key] = PolicyFeature(feature_type_of(key), shape)
    return out


def _fingerprint(*parts: Any) -> str:
    return hashlib.sha256(canonical_json([str(p) if not isinstance(p, (dict, list, int, float, str, type(None))) else p for p in parts])).hexdigest()


def _named_tasks(demos: DemoSet) -> list[str] | None:
    """The demo set's task names, or ``None`` when it has none of its own (names = instructions)."""
    names = list(dict.fromkeys(demos.task_names))
    return None if demos.task_names == demos.instructions else names


def check_task_matches(task: str, demos: DemoSet, allow_task_mismatch: bool = False, instruction: str | None = None) -> None:
    """Refuse a task name that the demo set's own tasks contradict.

    A set written by ``sambar`` names its tasks (``reach-v3``); one written by LeRobot names
    them by their instruction (``"push the puck"``), so there ``task`` or ``instruction`` must be
    one of them (the ledger name may then be a short label).

    Raises:
        DemoError: ``task`` is not among the set's tasks (unless ``allow_task_mismatch``).
    """
    if allow_task_mismatch:
        return
    import difflib

    names = _named_tasks(demos)
    where = demos.path or "demos"
    if names is None:
        held = list(dict.fromkeys(demos.instructions))
        if task in held or instruction in held:
            return
        close = difflib.get_close_matches(task, held, n=1)
        pick = close[0] if close else held[0]
        raise DemoError(
            f"task {task!r} is not a task of {where} (it holds {', '.join(map(repr, held))}); pass --task {pick!r}, "
            f"or --instruction {pick!r} to learn it under the name {task!r}, or --allow-task-mismatch if the data is right"
        )
    if task in names:
        return
    close = difflib.get_close_matches(task, names, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise DemoError(
        f"task {task!r} is not the task of {where} (it holds {', '.join(names)}); {hint}"
        "pass allow_task_mismatch=True (--allow-task-mismatch) if the name is right"
    )


@dataclass
class _Prepared:
    parent: Bundle
    demo_set: DemoSet
    replay_set: DemoSet | None
    method: Method
    instruction: str
    out: Path
    ckpt: Path
    fields: dict[str, Any]
    config: TrainConfig


def _prepare(bundle, demos, *, task, out, instruction, method, method_params, config, replay, allow_repeat, overwrite, resume, restart, allow_task_mismatch, trust_remote_code=False) -> _Prepared:
    """Every check of :func:`finetune`, cheapest first, before any training or importance work."""
    if resume and restart:
        raise TrainingError("resume and restart exclude each other (--resume continues OUT.ckpt, --restart discards it)")
    m = get_method(method, **dict(method_params or {}))  # unknown name → "did you mean"; bad values → their range
    hardware.resolve_device(config.device)  # --device cuda without CUDA fails here, not after loading
    out = Path(out)
    check_bundle_output(out, overwrite)
    ckpt = checkpoint_path(out)
    step = checkpoint_step(ckpt)
    if resume and step is None:
        raise TrainingError(f"--resume: no checkpoint at {ckpt}")
    if step is not None and not (resume or restart):
        raise TrainingError(f"{ckpt}: a checkpoint of an interrupted run (step {step}) exists; pass --resume to continue it or --restart to discard it")
    return _check_inputs(bundle, demos, m, out, ckpt, task=task, instruction=instruction, method=method, config=config, replay=replay,
                         allow_repeat=allow_repeat, allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)


def _check_inputs(bundle, demos, m: Method, out: Path, ckpt: Path, *, task, instruction, method, config, replay, allow_repeat, allow_task_mismatch, trust_remote_code) -> _Prepared:
    """The checks of the inputs (bundle, demos, method, estimator), shared with the torchrun path."""
    parent = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
    if task in {t["name"] for t in parent.tasks} and not allow_repeat:
        raise SambarError(f"--task: {task!r} is already in the task ledger of {parent.path} (pass --allow-repeat to learn it again)")
    if m.needs_importance and parent.importance is None:
        raise TrainingError(f"--method {method} needs the bundle's importance Ω̄, and {parent.path} has none (make one with `sambar fisher` then `sambar init --importance`, or `sambar pretrain`)")
    if m.estimator:  # a method that fixes its importance estimator (sambar-xf)
        config = dataclasses.replace(config, estimator=m.estimator)
    recorded = estimator_of(parent.manifest.importance_provenance) if parent.importance is not None else None
    if recorded is not None and recorded != config.estimator:
        raise TrainingError(f"estimator: {parent.path} carries Ω̄ from the {recorded!r} estimator and this stage would add {config.estimator!r}; eq. (11) only averages importances of one estimator")
    if m.needs_replay and replay is None:
        raise TrainingError(f"--method {method} needs --replay DEMOS (earlier tasks' demonstrations)")
    family = get_family(parent.policy["family"], trust_remote_code=trust_remote_code)
    demo_set = policy_demos(family, parent.policy["config"], demos)
    check_task_matches(task, demo_set, allow_task_mismatch, instruction)
    if instruction is None:
        if len(set(demo_set.instructions)) != 1:
            raise SambarError("--instruction: the demo set holds several tasks; say which instruction the new task has")
        instruction = demo_set.instructions[0]
    replay_set = None
    if m.needs_replay:
        replay_set = policy_demos(family, parent.policy["config"], replay)
    config_fields = dataclasses.asdict(config)
    hyper = m.hyperparameters()
    fields = {
        "bundle": parent.content_id, "demos": demo_set.sha256, "task": task, "instruction": instruction, "method": method,
        **{(k if k not in config_fields else f"method.{k}"): v for k, v in hyper.items()},
        **config_fields, "replay": replay_set.sha256 if replay_set else None,
    }
    return _Prepared(parent, demo_set, replay_set, m, instruction, out, ckpt, fields, config)


def plan_finetune(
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
    restart: bool = False,
    allow_task_mismatch: bool = False,
    trust_remote_code: bool = False,
) -> dict[str, Any]:
    """What :func:`finetune` with these arguments would do, after all its checks, without training.

    Returns:
        A JSON-able plan: the parent and its task count, the demo set, the resolved method
        hyperparameters (declared defaults filled in), the optimization config and the paths
        it would write.
    """
    p = _prepare(bundle, demos, task=task, out=out, instruction=instruction, method=method, method_params=method_params,
                 config=config, replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, restart=restart,
                 allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)
    tc = p.parent.task_count
    return {
        "bundle": {"path": str(p.parent.path), "content_id": p.parent.content_id, "tasks": f"{tc.pretrain} + {tc.finetune}"},
        "demos": {"path": str(p.demo_set.path or ""), "tasks": list(dict.fromkeys(p.demo_set.task_names)),
                  "episodes": p.demo_set.num_episodes, "frames": p.demo_set.num_frames},
        "task": {"name": task, "instruction": p.instruction},
        "method": {"name": method, **_jsonable(p.method.hyperparameters())},
        "config": dataclasses.asdict(p.config),  # as the method resolved it (sambar-xf fixes the estimator)
        "replay": str(replay) if p.replay_set is not None and not isinstance(replay, DemoSet) else None,
        "writes": {"bundle": str(p.out), "metrics": str(p.out.parent / f"{p.out.name}.metrics.jsonl"),
                   "checkpoint": str(p.ckpt) if (p.config.checkpoint_every or resume) else None},
        "resume_from_step": checkpoint_step(p.ckpt) if resume else None,
        "result_tasks": f"{tc.pretrain} + {tc.finetune + 1}",
    }


@locks_output("out")  # before any work: a second writer to OUT is refused at once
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
    restart: bool = False,
    allow_task_mismatch: bool = False,
    progress: ProgressFn | None = None,
    strategy: str = "none",
    trust_remote_code: bool = False,
) -> Bundle | None:
    """Learn one new task into a bundle: Ωᵢ, the method's training stage, Ω̄ update (eq. 11).

    Every argument is checked (see :func:`plan_finetune`) before any work starts.

    Args:
        bundle: The parent bundle (θ*ᵢ₋₁, Ω̄ᵢ₋₁, m+i−1 tasks).
        demos: The new task's demonstrations (a :class:`DemoSet` or a LeRobot v3 directory).
        task: Name of the new task in the ledger; must be the demo set's task when the set
            names its tasks.
        out: Directory of the new bundle. Metrics go to ``OUT.metrics.jsonl`` and checkpoints
            to ``OUT.ckpt/`` beside it.
        instruction: The task's language instruction (default: the demo set's, if it has one).
        method: A name from :data:`sambar_artifacts.methods.METHODS`.
        method_params: The method's hyperparameters (rho, eps, lam, alpha, fisher).
        config: Optimization hyperparameters.
        replay: Earlier tasks' demos, for ``cotrain`` only.
        allow_repeat: Accept a task name already in the ledger.
        overwrite: Replace an existing ``out``.
        resume: Continue from ``OUT.ckpt/`` (its recorded settings must match these).
        restart: Discard an existing ``OUT.ckpt/`` and start from step 0 (without ``resume`` or
            ``restart`` an existing checkpoint is refused, never silently overwritten).
        allow_task_mismatch: Accept a ``task`` that is not the demo set's named task.
        progress: Called as ``progress(step, total, metrics)``.
        strategy: ``none`` (this process), or ``ddp`` / ``fsdp`` on every rank of a torchrun job
            (:mod:`sambar_artifacts.distributed`).
        trust_remote_code: Allow a ``"module:factory"`` policy family named by the bundle.

    Returns:
        The saved new bundle: weights θ*ᵢ, Ω̄ᵢ, the task appended (count m+i), lineage → parent
        (``None`` on the ranks other than 0 of a distributed run).
    """
    if strategy != "none":
        from . import distributed

        distributed.check_strategy(strategy, config.precision)
        return distributed.finetune_distributed(
            bundle, demos, task=task, out=out, instruction=instruction, method=method, method_params=method_params, config=config,
            replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, restart=restart, allow_task_mismatch=allow_task_mismatch,
            progress=progress, strategy=strategy, precision=config.precision, trust_remote_code=trust_remote_code,
        )
    p = _prepare(bundle, demos, task=task, out=out, instruction=instruction, method=method, method_params=method_params,
                 config=config, replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, restart=restart,
                 allow_task_mismatch=allow_task_mismatch, trust_remote_code=trust_remote_code)
    parent, demo_set, replay_set, m, instruction, out, ckpt, config = p.parent, p.demo_set, p.replay_set, p.method, p.instruction, p.out, p.ckpt, p.config
    if restart and ckpt.exists():
        shutil.rmtree(ckpt)
    family, model = load_policy(parent, trust_remote_code=trust_remote_code)
    device = hardware.resolve_device(config.device)
    model.to(device)
    torch.manual_seed(config.seed)
    data = family.batches(model, demo_set, device=device)
    replay_data = None
    if replay_set is not None:
        replay_data = family.batches(model, replay_set, device=device)
    prior = hardware.to_device(parent.importance.to_dict(), device) if parent.importance is not None else None
    omega = task_importance(family, model, data, config) if prior is not None else None
    # The method may train another module (LoRA: the policy wrapped with adapters).
    train_model = m.prepare(model)
    anchor = {k: p.detach().clone() for k, p in train_model.named_parameters() if p.requires_grad}
    m.start(train_model, anchor, prior, omega)

    sampler = Sampler(data, config.batch_size, config.seed, replay_data, num_workers=config.num_workers)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = train_stage(
        train_model, family.loss, sampler, m, config,
        fingerprint=p.fields, checkpoint_dir=ckpt if (config.checkpoint_every or resume) else None, resume=resume,
        metrics_path=out.parent / f"{out.name}.metrics.jsonl", progress=progress,
    )
    kept = m.finish(train_model)
    model = kept if isinstance(kept, nn.Module) else model

    tc = parent.task_count
    new_importance = None
    if prior is not None:
        new_importance = hardware.to_cpu(m.update_statistics(prior, tc.total, omega, lambda: task_importance(family, model, data, config)))
    hyper = {"method": m.hyperparameters(), **dataclasses.asdict(config), "final_loss": result.final_loss, "seconds": round(result.seconds, 3)}
    entry = task_entry(task, instruction, "finetune", demos=demo_set.reference(), method=method, hyperparameters=hyper)
    child = parent.derive(
        operation={"kind": "finetune", "method": method, "params": hyper},
        weights=_stored_like(parent, hardware.to_cpu(model.state_dict())),
        importance=new_importance,
        provenance={**provenance(family, config), "update_rule": m.statistics_rule} if new_importance is not None else None,
        new_tasks=[entry],
        task_count=TaskCount(tc.pretrain, tc.finetune + 1),
    )
    child.save(out, overwrite=overwrite)
    if ckpt.exists():
        shutil.rmtree(ckpt, ignore_errors=True)
    return child


def fisher(
    bundle: Bundle | str | Path,
    demos: DemoSet | str | Path,
    config: TrainConfig = TrainConfig(),
    strategy: str = "none",
    *,
    trust_remote_code: bool = False,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Ω of a demo set for a bundle's policy, and its provenance (for ``sambar fisher``).

    With ``strategy`` ``ddp`` / ``fsdp`` (every rank of a torchrun job), Ω is whole on rank 0 and
    empty on the other ranks. ``trust_remote_code`` allows a ``"module:factory"`` policy family
    named by the bundle. ``progress(done)`` is called after each minibatch.
    """
    if strategy != "none":
        from . import distributed

        distributed.check_strategy(strategy, config.precision)
        return distributed.fisher_distributed(bundle, demos, config, strategy=strategy, precision=config.precision, trust_remote_code=trust_remote_code)
    b = bundle if isinstance(bundle, Bundle) else Bundle.load(bundle)
    device = hardware.resolve_device(config.device)
    # The data is checked before the policy is built (a LeRobot policy takes seconds to build).
    demo_set = policy_demos(get_family(b.policy["family"], trust_remote_code=trust_remote_code), b.policy["config"], demos)
    family, model = load_policy(b, trust_remote_code=trust_remote_code)
    model.to(device)
    torch.manual_seed(config.seed)  # policies whose loss samples (flow-matching noise, ACT's latent): Ω is reproducible
    data = family.batches(model, demo_set, device=device)
    omega = hardware.to_cpu(task_importance(family, model, data, config, progress))
    # The demo set is named by its sha256, never by where it lies here: provenance is content
    return omega, {**provenance(family, config), "task_count": 1, "demos": {**demo_set.reference(), "ref": None}}


def _stored_like(parent: Bundle, weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The trained weights in the parent's storage dtypes (a bfloat16 bundle stays bfloat16;
    training itself runs in the model's dtype)."""
    infos = parent.weights.infos()
    return {k: v.to(infos[k].torch_dtype) if k in infos and v.is_floating_point() and infos[k].torch_dtype != v.dtype else v
            for k, v in weights.items()}


def check_pretrain(family_name: str, config: TrainConfig, *, trust_remote_code: bool = False) -> PolicyFamily:
    """What :func:`pretrain` can check before any demo exists: the device and the policy family.

    ``sambar pretrain`` calls it before it generates demos (minutes of simulation).
    """
    hardware.resolve_device(config.device)
    return get_family(family_name, trust_remote_code=trust_remote_code)


@locks_output("out")
def pretrain(
    demos: DemoSet,
    *,
    out: str | Path,
    family_name: str = "mlp-gaussian",
    policy_config: Mapping[str, Any] | None = None,
    config: TrainConfig = TrainConfig(steps=6000, lr=1e-3),
    tasks: Sequence[str] | None = None,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    importance_progress: Callable[[int, int], None] | None = None,
    trust_remote_code: bool = False,
) -> Bundle:
    """Multi-task BC of a new policy on m tasks, then Ω̄₀ = the mean of the per-task importances.

    This is "the importance released with the pretrained model": each task's Ω is estimated as
    in :func:`finetune` (N_B minibatches of that task's demos at the final weights), and m is
    recorded so the first finetuning weights Ω̄₀ by m (eq. 11). The family's ``trainable``
    parameters train; the others are frozen and get no importance. ``trust_remote_code``
    allows a ``"module:factory"`` ``family_name``. ``tasks`` picks the pretraining tasks from
    ``demos`` (default: every task it holds); a task the demo set lacks is an error, never
    silently dropped.
    """
    out = Path(out)
    check_bundle_output(out, overwrite)
    family = check_pretrain(family_name, config, trust_remote_code=trust_remote_code)
    if tasks is not None:
        demos = demos.subset(list(tasks))  # raises DemoError naming the tasks the set lacks
    cfg = family.default_config(demo_features(demos), **dict(policy_config or {}))
    torch.manual_seed(config.seed)
    model = build_policy(family, cfg)
    trainable = family.trainable(model)
    for k, p in model.named_parameters():
        p.requires_grad_(k in trainable)  # frozen modules get no importance
    family.fit_normalization(model, demos)
    data = family.batches(model, demos)
    sampler = Sampler(data, config.batch_size, config.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = train_stage(model, family.loss, sampler, get_method("sft"), config, metrics_path=out.parent / f"{out.name}.metrics.jsonl", progress=progress)
    names = list(dict.fromkeys(demos.task_names))
    per_task: list[dict[str, torch.Tensor]] = []
    for i, name in enumerate(names):
        sub = demos.subset([name])
        sub_data = family.batches(model, sub)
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
