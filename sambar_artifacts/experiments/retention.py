"""Retention checks: evaluate a bundle's policy in a simulator suite and gate on forgetting.

Joins the pieces: the bundle's policy family acts, the suite rolls out, :mod:`evaluate` does
the math, and the record goes into the bundle's manifest.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

from ..bundle import Bundle
from ..errors import SambarError
from ..evaluate import result_record, retention_gate
from ..policies import check_suite_fit, load_policy, threads_for
from ..sim import evaluate, get_suite


def select_tasks(bundle: Bundle, spec: str | Sequence[str], suite: Any) -> list[str]:
    """Resolve ``all`` / ``pretrain`` / ``finetune`` (the bundle's ledger) or explicit names."""
    ledger = [t["name"] for t in bundle.tasks]
    if isinstance(spec, str) and spec in ("all", "pretrain", "finetune"):
        names = ledger if spec == "all" else [t["name"] for t in bundle.tasks if t["role"] == spec]
        if not names:
            raise SambarError(f"--tasks {spec}: the bundle's ledger has no {'' if spec == 'all' else spec + ' '}tasks; name the tasks to evaluate")
        return suite.resolve_tasks(names)
    return suite.resolve_tasks(spec)


def evaluate_bundle(
    bundle: Bundle,
    *,
    suite: str = "metaworld",
    tasks: str | Sequence[str] = "all",
    episodes: int = 10,
    seeds: int | Sequence[int] = 5,
    workers: int | None = None,
    record: bool = False,
    progress: Callable[[int, int], None] | None = None,
    finetune_tasks: Sequence[str] | None = None,
    trust_remote_code: bool = False,
) -> dict[str, Any]:
    """Roll out a bundle's policy and compute per-task SR, Pretrain / Finetune / Weighted Avg SR.

    Tasks are counted as pretraining or finetuning by the bundle's ledger; a task outside the
    ledger counts as a pretraining task. The policy is given each task's instruction from the
    ledger (what it was trained with), falling back to the suite's.

    Args:
        bundle: A loaded bundle with weights.
        suite: Suite name (``metaworld``).
        tasks: ``all``, ``pretrain``, ``finetune`` or task names.
        episodes: Episodes per task and seed.
        seeds: Number of seeds (0..n−1) or explicit seeds.
        workers: Rollout processes (default: the suite's default, all cores).
        record: Append the result to the bundle's manifest (the content id stays the same). Off by
            default: evaluating a bundle does not write into it unless asked.
        progress: ``progress(done_episodes, total_episodes)``.
        finetune_tasks: Count these as finetuning tasks instead of the ledger's (to compare a
            parent that has not learned a task yet with its children on equal terms).
        trust_remote_code: Allow a ``"module:factory"`` policy family named by the bundle.

    Returns:
        The evaluation record (see :func:`sambar_artifacts.evaluate.result_record`).

    Raises:
        SambarError: Unknown tasks, or a policy that cannot act in the suite.
    """
    s = get_suite(suite)
    names = select_tasks(bundle, tasks, s)
    family, model = load_policy(bundle, trust_remote_code=trust_remote_code)
    config = bundle.policy["config"]
    render = any(f.type.value == "VISUAL" for f in family.input_features(config).values())
    problem = check_suite_fit(family, config, s.features(render))
    if problem:
        raise SambarError(f"{bundle.path}: policy cannot act in {s.name}: {problem}")
    ledger = {t["name"]: t for t in bundle.tasks}
    told = {n: ledger[n]["instruction"] for n in names if n in ledger and ledger[n]["instruction"]}
    model.eval()
    with threads_for(model, None):
        rollouts = evaluate(s, functools.partial(family.actor, model), names, seeds, episodes, instructions=told,
                            workers=workers, progress=progress, render=render)
    if finetune_tasks is None:
        finetune_tasks = [n for n in names if n in ledger and ledger[n]["role"] == "finetune"]
    finetune_tasks = [n for n in names if n in set(finetune_tasks)]
    rec = result_record(
        rollouts,
        suite=s.name,
        pretrain_tasks=[n for n in names if n not in finetune_tasks],
        finetune_tasks=finetune_tasks,
        episodes=episodes,
        extra={"content_id": bundle.content_id, "steps_per_second": round(getattr(rollouts, "steps_per_second", 0.0), 1),
               **({"suite_info": s.record_info()} if hasattr(s, "record_info") else {})},  # e.g. which LIBERO backend ran
    )
    if record:
        bundle.record_evaluation(rec)
    return rec


def latest_evaluation(bundle: Bundle, suite: str, tasks: Sequence[str] | None = None, episodes: int | None = None) -> dict[str, Any] | None:
    """The newest recorded evaluation in ``suite`` covering ``tasks`` (and with ``episodes``).

    Only records bound to this bundle count: made for its content id, with a digest that matches
    their body (a record copied from another bundle, edited, or made before records were bound
    is skipped). A digest is no signature: whoever can write the manifest can forge a record, so
    a gate that matters evaluates afresh (``sambar eval --against`` does unless ``--use-recorded``).
    """
    from ..bundle import evaluation_digest

    for rec in reversed(bundle.manifest.evaluations):
        if rec.get("content_id") != bundle.content_id or rec.get("digest") != evaluation_digest(rec):
            continue
        if rec.get("suite") != suite:
            continue
        if tasks is not None and not set(tasks) <= set(rec.get("per_task", {})):
            continue
        if episodes is not None and rec.get("episodes") != episodes:
            continue
        return rec
    return None


def check_retention(
    new: dict[str, Any],
    parent: dict[str, Any] | None,
    *,
    max_drop: float | None = None,
    min_pretrain_sr: float | None = None,
    min_finetune_sr: float | None = None,
) -> list[str]:
    """Gate messages (empty when the new policy passes), naming the tasks that broke the gate."""
    violations = retention_gate(
        new, parent, max_drop=max_drop, min_pretrain_sr=min_pretrain_sr, min_finetune_sr=min_finetune_sr,
        pretrain_tasks=new.get("pretrain_tasks"), finetune_tasks=new.get("finetune_tasks"),
    )
    return [v.message for v in violations]


__all__ = ["check_retention", "evaluate_bundle", "latest_evaluation", "select_tasks"]
