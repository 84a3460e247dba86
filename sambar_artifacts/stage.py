"""One finetuning stage, one pipeline: request → prepare → set up → train → close.

A :class:`StageRequest` says "learn task T from demos D into bundle B with method M and config C";
the CLI, the library (:func:`sambar_artifacts.finetune.finetune`), the bench and every torchrun
rank build one. :func:`prepare_stage` does every check, cheapest first, loading the parent and
hashing the demos once; :func:`run_stage` trains it under a process layout
(:mod:`sambar_artifacts.training.layout`: one process, or DDP / FSDP2 from
:mod:`sambar_artifacts.distributed`) with the one training loop; :func:`close_stage` turns the
result into the child bundle (Ω̄ by the method's ``update_statistics``, the ledger entry, lineage,
an atomic save under the output lock). ``import-lerobot-checkpoint`` closes its stage with it too.
"""

from __future__ import annotations

import dataclasses
import shutil
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import hardware
from .atomic import locks_output, output_lock
from .bundle import Bundle, TaskCount, check_bundle_output, task_entry
from .data import DemoSet, load_demos
from .errors import DemoError, SambarError, TrainingError
from .estimators import estimator_of
from .methods import Method, get_method
from .policies import PolicyFamily, get_family, load_policy, policy_demos
from .training.checkpoint import checkpoint_path, checkpoint_step, jsonable
from .training.config import TrainConfig
from .training.importance import provenance
from .training.layout import Layout, check_strategy
from .training.loop import train_stage
from .training.sampler import Sampler

ProgressFn = Callable[[int, int, dict[str, float]], None]


@dataclass(frozen=True)
class StageRequest:
    """Learn ``task`` from ``demos`` into a child of ``bundle`` at ``out``, with ``method`` and ``config``.

    Attributes:
        bundle: The parent bundle (θ*ᵢ₋₁, Ω̄ᵢ₋₁, m+i−1 tasks), or its path.
        demos: The new task's demonstrations, or a LeRobot v3 directory.
        task: The ledger name of the new task.
        out: The child bundle's directory (metrics ``OUT.metrics.jsonl``, checkpoints ``OUT.ckpt/``).
        instruction: The task's instruction (default: the demo set's, when it has one).
        method: A registered finetuning method.
        method_params: Its hyperparameters (checked against its declarations).
        config: The optimization hyperparameters.
        replay: Earlier tasks' demos (methods that need replay).
        allow_repeat: Accept a task already in the ledger.
        overwrite: Replace an existing ``out``.
        resume: Continue from ``OUT.ckpt/``; ``restart``: discard it.
        allow_task_mismatch: Accept a ``task`` that is not the demo set's named task.
        trust_remote_code: Allow a ``"module:factory"`` policy family named by the bundle.
        strategy: ``none`` (this process), or ``ddp`` / ``fsdp`` on every rank of a torchrun job.
    """

    bundle: Bundle | str | Path
    demos: DemoSet | str | Path
    task: str
    out: Path
    instruction: str | None = None
    method: str = "sambar"
    method_params: Mapping[str, Any] = field(default_factory=dict)
    config: TrainConfig = TrainConfig()
    replay: DemoSet | str | Path | None = None
    allow_repeat: bool = False
    overwrite: bool = False
    resume: bool = False
    restart: bool = False
    allow_task_mismatch: bool = False
    trust_remote_code: bool = False
    strategy: str = "none"

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "method_params", types.MappingProxyType(dict(self.method_params or {})))
        if self.resume and self.restart:
            raise TrainingError("resume and restart exclude each other (resume continues OUT.ckpt, restart discards it)")
        check_strategy(self.strategy, self.config.precision)


@dataclass
class PreparedStage:
    """A request after every check: the loaded inputs, the method, the config it resolved."""

    request: StageRequest
    parent: Bundle
    demo_set: DemoSet
    replay_set: DemoSet | None
    method: Method
    instruction: str
    config: TrainConfig
    checkpoint: Path
    fields: dict[str, Any]  # what a checkpoint's fingerprint covers

    def plan(self) -> dict[str, Any]:
        """A JSON-able plan: the parent and its task count, the demo set, the resolved method
        hyperparameters (declared defaults filled in), the config and the paths it would write."""
        r, tc, out = self.request, self.parent.task_count, self.request.out
        return {
            "bundle": {"path": str(self.parent.path), "content_id": self.parent.content_id, "tasks": f"{tc.pretrain} + {tc.finetune}"},
            "demos": {"path": str(self.demo_set.path or ""), "tasks": list(dict.fromkeys(self.demo_set.task_names)),
                      "episodes": self.demo_set.num_episodes, "frames": self.demo_set.num_frames},
            "task": {"name": r.task, "instruction": self.instruction},
            "method": {"name": r.method, **jsonable(self.method.hyperparameters())},
            "config": dataclasses.asdict(self.config),  # as the method resolved it (sambar-xf fixes the estimator)
            "replay": str(r.replay) if self.replay_set is not None and not isinstance(r.replay, DemoSet) else None,
            "writes": {"bundle": str(out), "metrics": str(metrics_path(out)),
                       "checkpoint": str(self.checkpoint) if (self.config.checkpoint_every or r.resume) else None},
            "resume_from_step": checkpoint_step(self.checkpoint) if r.resume else None,
            "result_tasks": f"{tc.pretrain} + {tc.finetune + 1}",
        }


def metrics_path(out: Path) -> Path:
    """Where a stage writing ``out`` logs its metrics: ``OUT.metrics.jsonl`` beside it."""
    return out.parent / f"{out.name}.metrics.jsonl"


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
        "pass allow_task_mismatch=True if the name is right"
    )


def prepare_stage(request: StageRequest) -> PreparedStage:
    """Every check of a stage, cheapest first, before any training or importance work.

    Loads the parent and the demos (hashing them) once; every rank of a torchrun job runs it
    before a process group exists, so all fail alike at once.
    """
    r = request
    m = get_method(r.method, **dict(r.method_params))  # unknown name → "did you mean"; bad values → their range
    if r.strategy == "none":
        hardware.resolve_device(r.config.device)  # --device cuda without CUDA fails here, not after loading
    check_bundle_output(r.out, r.overwrite)
    ckpt = checkpoint_path(r.out)
    step = checkpoint_step(ckpt)
    if r.resume and step is None:
        raise TrainingError(f"resume: no checkpoint at {ckpt}")
    if step is not None and not (r.resume or r.restart):
        raise TrainingError(f"{ckpt}: a checkpoint of an interrupted run (step {step}) exists; pass resume=True to continue it or restart=True to discard it")
    parent = r.bundle if isinstance(r.bundle, Bundle) else Bundle.load(r.bundle)
    if r.task in {t["name"] for t in parent.tasks} and not r.allow_repeat:
        raise SambarError(f"task: {r.task!r} is already in the task ledger of {parent.path} (pass allow_repeat=True to learn it again)")
    if m.needs_importance and parent.importance is None:
        raise TrainingError(f"method: {r.method} needs the bundle's importance Ω̄, and {parent.path} has none (make one with `sambar fisher` then `sambar init --importance`, or `sambar pretrain`)")
    config = r.config
    if m.estimator:  # a method that fixes its importance estimator (sambar-xf)
        config = dataclasses.replace(config, estimator=m.estimator)
    config = m.configure(config)  # srw: the demo phase is its warm-up of its own length
    recorded = estimator_of(parent.manifest.importance_provenance) if parent.importance is not None else None
    if recorded is not None and recorded != config.estimator:
        raise TrainingError(f"estimator: {parent.path} carries Ω̄ from the {recorded!r} estimator and this stage would add {config.estimator!r}; eq. (11) only averages importances of one estimator")
    if r.strategy == "fsdp" and m.whole_parameters:  # an FSDP rank holds shards, not the whole
        raise TrainingError(f"method {r.method!r} decides from all parameters at once, which strategy 'fsdp' shards; use strategy 'ddp' or 'none'")
    if m.needs_replay and r.replay is None:
        raise TrainingError(f"method: {r.method} needs replay=DEMOS (earlier tasks' demonstrations)")
    family = get_family(parent.policy["family"], trust_remote_code=r.trust_remote_code)
    if m.needs_suite:  # a method that learns in a simulator: the task must be one it can roll out
        from .sim import get_suite

        m.check_interaction(family, parent.policy["config"], r.task, suite=get_suite(m.suite_name()), strategy=r.strategy, resume=r.resume)
    demo_set = policy_demos(family, parent.policy["config"], r.demos)  # only the features the policy reads
    check_task_matches(r.task, demo_set, r.allow_task_mismatch, r.instruction)
    instruction = r.instruction
    if instruction is None:
        if len(set(demo_set.instructions)) != 1:
            raise SambarError("instruction: the demo set holds several tasks; say which instruction the new task has")
        instruction = demo_set.instructions[0]
    replay_set = policy_demos(family, parent.policy["config"], r.replay) if m.needs_replay else None
    config_fields = dataclasses.asdict(config)
    fields = {
        "bundle": parent.content_id, "demos": demo_set.sha256, "task": r.task, "instruction": instruction, "method": r.method,
        **{(k if k not in config_fields else f"method.{k}"): v for k, v in m.hyperparameters().items()},
        **config_fields, "replay": replay_set.sha256 if replay_set else None,
    }
    return PreparedStage(r, parent, demo_set, replay_set, m, instruction, config, ckpt, fields)


@dataclass
class ActiveStage:
    """A prepared stage set up under a layout, ready for :func:`~sambar_artifacts.training.loop.train_stage`.

    Attributes:
        family: The policy family.
        policy: The bundle's policy module (under FSDP2: the sharded root itself).
        model: The module the loop trains (LoRA: the policy with adapters; DDP: the wrapper).
        method: The method, ``start``-ed with its state laid out like the parameters.
        sampler: The minibatch stream (under torchrun every rank draws it and keeps its slice).
        data: The new task's frames.
        prior: Ω̄ᵢ₋₁ laid out like the parameters (``None`` without importance).
        omega: Ωᵢ laid out like the parameters (``None`` without importance).
        fingerprint: What a checkpoint of this stage must match.
    """

    family: PolicyFamily
    policy: nn.Module
    model: nn.Module
    method: Method
    sampler: Sampler
    data: Any
    prior: dict[str, torch.Tensor] | None
    omega: dict[str, torch.Tensor] | None
    fingerprint: dict[str, Any]


def setup_stage(p: PreparedStage, layout: Layout) -> ActiveStage:
    """The policy, Ωᵢ (before or after wrapping, as the layout computes it exactly), the wrapped model and the started method."""
    cfg, m = p.config, p.method
    layout.check(m, cfg)
    family, policy = load_policy(p.parent, trust_remote_code=p.request.trust_remote_code)
    policy.to(layout.device)
    torch.manual_seed(cfg.seed)
    data = family.batches(policy, p.demo_set, device=layout.data_device())
    replay_data = family.batches(policy, p.replay_set, device=layout.data_device()) if p.replay_set is not None else None
    prior_full = p.parent.importance.to_dict() if p.parent.importance is not None else None
    before = prior_full is not None and layout.importance_before_wrap(cfg)
    omega = layout.importance(family, policy, data, cfg) if before else None
    # The method may train another module (LoRA: the policy wrapped with adapters).
    model = layout.wrap(m.prepare(policy))
    if prior_full is not None and not before:
        omega = layout.importance(family, policy, data, cfg)  # on the wrapped model, laid out like it
    prior = layout.place(prior_full, model)
    del prior_full
    if before:
        omega = layout.place(omega, model)
    module = layout.inner(model)
    anchor = {k: t.detach().clone() for k, t in module.named_parameters() if t.requires_grad}
    m.start(module, anchor, prior, omega)
    del anchor
    sampler = Sampler(data, cfg.batch_size, cfg.seed, replay_data, num_workers=cfg.num_workers)
    # A torchrun checkpoint (DCP shards) is not a one-process one: the strategy is part of what must match.
    fingerprint = p.fields if layout.strategy == "none" else {**p.fields, "strategy": layout.strategy}
    return ActiveStage(family, policy, model, m, sampler, data, prior, omega, fingerprint)


def make_layout(strategy: str, config: TrainConfig) -> Layout:
    """The process layout of ``strategy``: this process on ``config.device``, or this rank of a torchrun job."""
    if strategy == "none":
        return Layout(config.device, config.precision)
    from . import distributed

    return distributed.DistLayout(distributed.init(strategy, config.precision))


def run_stage(p: PreparedStage, progress: ProgressFn | None = None) -> Bundle | None:
    """Train a prepared stage under its request's strategy and close it.

    Returns:
        The saved child bundle (``None`` on the ranks other than 0 of a torchrun job).
    """
    r, cfg = p.request, p.config
    layout = make_layout(r.strategy, cfg)
    try:
        if r.restart and p.checkpoint.exists() and layout.is_main:
            shutil.rmtree(p.checkpoint)
        st = setup_stage(p, layout)
        if layout.is_main:
            r.out.parent.mkdir(parents=True, exist_ok=True)
        layout.barrier()
        result = train_stage(
            st.model, st.family.loss, st.sampler, st.method, cfg, layout=layout,
            fingerprint=st.fingerprint, checkpoint_dir=p.checkpoint if (cfg.checkpoint_every or r.resume) else None, resume=r.resume,
            metrics_path=metrics_path(r.out), progress=progress,
        )
        rl = None
        if st.method.needs_suite:  # after the demo phase (srw's BC warm-up), on the same adapters
            from .sim import get_suite
            from .sim.rollout import collect

            rl = st.method.reinforce(st.model, st.family, p.parent.policy["config"], task=r.task, instruction=p.instruction,
                                     config=cfg, suite=get_suite(st.method.suite_name()), collect=collect, metrics_path=metrics_path(r.out))
        kept = st.method.finish(st.model)
        final = kept if isinstance(kept, nn.Module) else st.policy
        hyper = {"method": st.method.hyperparameters(), **dataclasses.asdict(cfg), "final_loss": result.final_loss,
                 "seconds": round(result.seconds, 3), **layout.record(), **({"rl": rl} if rl is not None else {})}
        return close_stage(
            p.parent, out=r.out, task=r.task, instruction=p.instruction, method=st.method, method_name=r.method,
            hyperparameters=hyper, model=final, prior=st.prior, task_importance=st.omega,
            refit=lambda: layout.importance(st.family, final, st.data, cfg),
            provenance=provenance(st.family, cfg), demos=p.demo_set.reference(), overwrite=r.overwrite,
            checkpoint=p.checkpoint, layout=layout,
        )
    finally:
        layout.close()


def _stored_like(parent: Bundle, weights: Mapping[str, torch.Tensor], trained: set[str]) -> dict[str, torch.Tensor]:
    """The weights that did not train in the parent's storage dtypes, wherever that loses no bit.

    Frozen weights and buffers of a bfloat16 bundle stay bfloat16, bit for bit. Trained entries
    stay in the dtype they trained in (float32): rounding them to bfloat16 would erase a stage's
    updates (a step at lr 1e-5 is below bf16's resolution). The child's manifest says each dtype.
    """
    infos = parent.weights.infos()
    out = {}
    for k, v in weights.items():
        want = infos[k].torch_dtype if k in infos else v.dtype
        if k not in trained and v.is_floating_point() and want != v.dtype:
            narrow = v.to(want)
            if torch.equal(narrow.to(v.dtype), v):  # a frozen entry that moved (a merged adapter) keeps its bits
                v = narrow
        out[k] = v
    return out


def close_stage(
    parent: Bundle,
    *,
    out: str | Path,
    task: str,
    instruction: str,
    method: Method,
    method_name: str | None = None,
    hyperparameters: Mapping[str, Any],
    model: nn.Module | None = None,
    weights: Mapping[str, torch.Tensor] | None = None,
    prior: Mapping[str, torch.Tensor] | None = None,
    task_importance: Mapping[str, torch.Tensor] | None = None,
    refit: Callable[[], Mapping[str, torch.Tensor]] | None = None,
    provenance: Mapping[str, Any] | None = None,
    demos: Mapping[str, Any] | None = None,
    policy: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    checkpoint: Path | None = None,
    layout: Layout | None = None,
) -> Bundle | None:
    """The child bundle of a trained stage: Ω̄ᵢ by the method's ``update_statistics``, the ledger entry, saved.

    Under the output lock of ``out`` (re-entrant: a caller that locked it early keeps it). The
    writer (rank 0) alone saves; the other ranks take part in the gathers and return ``None``.

    Args:
        parent: The bundle the stage started from (its Ω̄ averages ``task_count.total`` tasks).
        method: Whose ``update_statistics`` moves Ω̄ (and whose ``statistics_rule`` is recorded).
        method_name: The ledger's method name (default ``method.name``).
        hyperparameters: What the ledger entry and the operation record.
        model: The trained module whose whole state is the child's weights; or ``weights`` given.
        prior, task_importance, refit: Ω̄ᵢ₋₁, Ωᵢ and the refit at θ*ᵢ (``None`` prior: no importance).
        provenance: The child's importance provenance (``None``: the parent's is kept).
        demos: The demo set's reference for the ledger entry.
        policy: A new policy record (default: the parent's).
        checkpoint: A stage checkpoint to remove once the child is saved.
        layout: Gathers from the ranks (default: one process).
    """
    layout = layout or Layout()
    out = Path(out)
    name = method_name or method.name
    with output_lock(out):
        tc = parent.task_count
        importance = None
        if prior is not None:
            if task_importance is None:
                raise TrainingError("close_stage: a prior importance needs the task importance Ωᵢ")
            importance = layout.gather(method.update_statistics(prior, tc.total, task_importance, refit or _no_refit))
        if weights is None:
            if model is None:
                raise TrainingError("close_stage: pass the trained model or its weights")
            weights = layout.full_state(model)
        trained = {k for k, p in model.named_parameters() if p.requires_grad} if model is not None else set(task_importance or {})
        weights = _stored_like(parent, weights, trained)
        prov = {**provenance, "update_rule": method.statistics_rule, **layout.record()} if importance is not None and provenance is not None else None

        def write() -> Bundle:
            entry = task_entry(task, instruction, "finetune", demos=demos, method=name, hyperparameters=dict(hyperparameters))
            child = parent.derive(
                operation={"kind": "finetune", "method": name, "params": dict(hyperparameters)},
                weights=weights, importance=importance, provenance=prov, new_tasks=[entry],
                task_count=TaskCount(tc.pretrain, tc.finetune + 1), policy=policy,
            )
            child.save(out, overwrite=overwrite)
            if checkpoint is not None and checkpoint.exists():
                shutil.rmtree(checkpoint, ignore_errors=True)
            return child

        return layout.run_on_main(write)


def _no_refit() -> Mapping[str, torch.Tensor]:
    raise TrainingError("this stage cannot recompute the task importance at the finetuned weights")


def run(request: StageRequest, progress: ProgressFn | None = None) -> Bundle | None:
    """Prepare, train and close ``request`` under the output lock of its ``out`` (taken before any work)."""
    with output_lock(request.out):
        return run_stage(prepare_stage(request), progress)


# --------------------------------------------------------------------------- lerobot-train's stages


@locks_output("out")
def import_lerobot_checkpoint(
    checkpoint: str | Path,
    parent: Bundle | str | Path,
    importance: str | Path,
    *,
    task: str,
    out: str | Path,
    instruction: str | None = None,
    allow_repeat: bool = False,
    overwrite: bool = False,
    allow_other_anchor: bool = False,
) -> tuple[Bundle, list[str]]:
    """The child bundle of a ``lerobot-train --optimizer.type=sambar`` run: θ*ᵢ, Ω̄ᵢ by eq. (11), task appended.

    Args:
        checkpoint: ``…/checkpoints/STEP`` (or its ``pretrained_model``).
        parent: The parent bundle (or its path) the run was anchored at.
        importance: Ωᵢ, the file the optimizer read.
        task, instruction: The new ledger entry.
        out: Where to save the child bundle.
        allow_other_anchor: Import even when the optimizer read another bundle or importance
            file than ``parent`` / ``importance`` (by content; eq. 11 then mixes anchors).

    Returns:
        (the saved child bundle, notes for the user).

    Raises:
        SambarError: A checkpoint not trained by the sambar optimizer from this parent, a policy
            type or weights that do not fit, or an importance file that does not match Ω̄.
    """
    from .policies.lerobot import FAMILY, check_anchor, checkpoint_policy_config
    from .tensor_read import load_tensors, open_checkpoint

    folder = Path(checkpoint)
    if (folder / "pretrained_model").is_dir():
        folder = folder / "pretrained_model"
    p = parent if isinstance(parent, Bundle) else Bundle.load(parent)
    out = Path(out)
    check_bundle_output(out, overwrite)
    if p.policy.get("family") != FAMILY or p.importance is None:
        raise SambarError(f"{p.path}: the parent must be a {FAMILY!r} bundle with importance Ω̄")
    if task in {t["name"] for t in p.tasks} and not allow_repeat:
        raise SambarError(f"task: {task!r} is already in the task ledger of {p.path} (pass allow_repeat=True to learn it again)")
    weights = open_checkpoint(folder)
    blob = checkpoint_policy_config(folder, weights)
    if blob["config"]["type"] != p.policy["config"]["config"]["type"]:
        raise SambarError(f"{folder}: a {blob['config']['type']} policy, the parent is {p.policy['config']['config']['type']}")
    opt = (blob.get("train_config") or {}).get("optimizer") or {}
    if opt.get("type") != "sambar":
        raise SambarError(f"{folder}: trained with optimizer {opt.get('type')!r}, not 'sambar' (lerobot-train --optimizer.type=sambar); its bundle would claim SAMBAR")
    if not allow_other_anchor:
        check_anchor(folder, opt, p, Path(importance))
    try:
        omega = load_tensors(importance)
    except (OSError, RuntimeError) as exc:
        raise SambarError(f"{importance}: cannot read importance ({exc})") from None
    if set(omega) != set(p.importance):
        raise SambarError(f"{importance}: covers {len(omega)} tensors, the parent's Ω̄ {len(p.importance)}; use the Ω `sambar fisher` wrote for this bundle")
    notes = []
    if blob["processor_state"] != p.policy["config"].get("processor_state"):
        notes.append(
            "the checkpoint's processor statistics differ from the parent's (lerobot-train recomputes normalization "
            "from the new dataset): the earlier tasks now see other normalized inputs; the child keeps the checkpoint's"
        )
    tcfg = blob.get("train_config") or {}
    hyper = {"trainer": "lerobot-train", "optimizer": opt, "steps": tcfg.get("steps"), "batch_size": tcfg.get("batch_size"), "seed": tcfg.get("seed")}
    ds = tcfg.get("dataset") or {}
    hyper["dataset"] = {"repo_id": ds.get("repo_id"), "root": ds.get("root"), "revision": ds.get("revision")}
    demos = None
    if ds.get("root") and Path(ds["root"]).is_dir():
        demos = load_demos(ds["root"]).reference()  # the ledger pins the frames by their hash
    child = close_stage(
        p, out=out, task=task, instruction=instruction or task, method=get_method("sambar"), hyperparameters=hyper,
        weights=weights.to_dict(), prior=p.importance.to_dict(), task_importance=omega, demos=demos,
        policy={"family": FAMILY, "config": blob}, overwrite=overwrite,
    )
    assert child is not None  # one process: the writer
    return child, notes


__all__ = ["ActiveStage", "PreparedStage", "StageRequest", "check_task_matches", "close_stage", "import_lerobot_checkpoint",
           "make_layout", "metrics_path", "prepare_stage", "run", "run_stage", "setup_stage"]
