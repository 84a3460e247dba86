"""Planning a merge (load, check, build the lazy merged bundle) and writing it."""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..atomic import locks_output
from ..bundle import Bundle, TaskCount, agreement_problems, check_bundle_output
from ..constants import DEFAULT_MAX_SHARD_BYTES
from ..errors import BundleError, SambarError
from .config import MergeConfig
from . import stream
from .methods import METHODS
from .statistics import StatTerm, _ancestor_ids, _merged_provenance, _not_a_count_weighted_mean, _provenance_differences, _statistics_terms, _union_ledger
from .stream import torch_threads
from .tensors import MergedImportance, MergedWeights

@dataclass
class MergePlan:
    """A checked merge, ready to save: the unsaved bundle and what went into its statistics."""

    config: MergeConfig
    bundle: Bundle
    terms: list[StatTerm]
    inputs: list[Bundle]
    base: Bundle | None

    @property
    def weights(self) -> MergedWeights:
        return self.bundle.weights  # type: ignore[return-value]

    @property
    def importance(self) -> MergedImportance | None:
        return self.bundle.importance  # type: ignore[return-value]


@dataclass
class MergeResult:
    """A merge written to disk."""

    path: Path
    bundle: Bundle  # reloaded from ``path``
    plan: MergePlan
    clamped: int  # importance values clamped from below 0 to 0, over all tensors



def _check_same_tensors(ref: Bundle, ref_label: str, other: Bundle, label: str) -> None:
    a, b = ref.weights.infos(), other.weights.infos()
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    if only_a or only_b:
        which = f"{only_b[:3]} only in {label}" if only_b else f"{only_a[:3]} only in {ref_label}"
        raise BundleError(f"{label}: tensor names differ from {ref_label} ({which})")
    for name in a:
        if a[name].shape != b[name].shape:
            raise BundleError(f"{label}: tensor {name!r} has shape {list(b[name].shape)}, {ref_label} has {list(a[name].shape)}")



def plan_merge(config: MergeConfig, config_file: str | None = None) -> MergePlan:
    """Load and check every bundle of a merge and build the (unsaved, lazy) merged bundle.

    Args:
        config: What to merge and how.
        config_file: The config file's name, recorded in the lineage next to the config.

    Raises:
        SambarError: Bundles that cannot be merged, with the argument and the problem.
    """
    method = METHODS[config.method]
    inputs = [Bundle.load(p) for p in config.inputs]
    labels = list(config.inputs)
    base = Bundle.load(config.base) if config.base else None
    ancestors = [Bundle.load(p) for p in config.ancestors]
    for b, label in [*zip(inputs, labels), *([(base, config.base)] if base else [])]:
        if not b.has_weights:
            ref = b.manifest.weights_ref or {}
            raise BundleError(f"{label}: weights are pinned to {ref.get('repo_id')}@{ref.get('revision')} and not attached; pull the bundle first")
    ref, ref_label = inputs[0], labels[0]
    family = ref.policy["family"]
    others = [*zip(inputs[1:], labels[1:]), *([(base, config.base)] if base else [])]
    for b, label in others:
        if b.policy["family"] != family:
            raise BundleError(f"{label}: policy family {b.policy['family']!r} differs from {ref_label}'s {family!r}")
        _check_same_tensors(ref, ref_label, b, label)
        if b.policy.get("config") != ref.policy.get("config"):
            warnings.warn(f"{label}: policy config differs from {ref_label}'s (tensor shapes agree); the merge keeps {ref_label}'s", stacklevel=2)
    for b, label in zip(ancestors, config.ancestors):
        if b.policy["family"] != family:
            raise BundleError(f"{label}: policy family {b.policy['family']!r} differs from {ref_label}'s {family!r}")
    if base is not None:
        for b, label in zip(inputs, labels):
            if base.content_id != b.content_id and base.content_id not in _ancestor_ids(b):
                warnings.warn(f"--base {config.base}: is not an ancestor of {label}; its task vector θ − θ_base may mean little", stacklevel=2)

    # Weights: dtype of the first input (merged in float32, cast back).
    infos = dict(ref.weights.infos())
    for b, label in zip(inputs[1:], labels[1:]):
        diff = [n for n, i in b.weights.infos().items() if i.dtype != infos[n].dtype]
        if diff:
            warnings.warn(f"{label}: {len(diff)} tensor(s) differ in dtype from {ref_label} (e.g. {diff[0]!r}); the merge uses {ref_label}'s dtypes", stacklevel=2)
    if method.uses_importance:
        missing = [label for b, label in zip(inputs, labels) if b.importance is None]
        if missing:
            raise SambarError(f"{missing[0]}: has no importance; method {config.method} weights by every input's Ω̄")

    # Statistics.
    has_imp = [b.importance is not None for b in inputs]
    need_importance = any(has_imp) and not config.drop_importance
    if need_importance and not all(has_imp):
        missing = labels[has_imp.index(False)]
        with_imp = labels[has_imp.index(True)]
        raise SambarError(
            f"{missing}: has no importance while {with_imp} has; the merged Ω̄ could not count its tasks "
            "(pass --drop-importance to write the merge without Ω̄)"
        )
    pool: dict[str, tuple[Bundle, str]] = {}
    for b, label in [*zip(inputs, labels), *([(base, config.base)] if base else []), *zip(ancestors, config.ancestors)]:
        pool.setdefault(b.content_id, (b, label))  # type: ignore[arg-type]
    terms = _statistics_terms(inputs, labels, pool, need_importance)
    m = sum(t.sign * t.task_count.pretrain for t in terms)
    n = sum(t.sign * t.task_count.finetune for t in terms)
    if m < 0 or n < 0:
        raise SambarError(f"statistics: the shared ancestors hold more tasks than the inputs (m={m}, n={n}); is the lineage consistent?")
    count = TaskCount(m, n)
    importance = None
    provenance = None
    if need_importance:
        for t in terms:
            if t.bundle is not None and t.sign < 0:  # an ancestor may carry Ω̄ only (weights by reference)
                problems = agreement_problems(infos, t.bundle.importance.infos())  # type: ignore[union-attr]
                if problems:
                    raise BundleError(f"{t.label}: {problems[0]}")
        problem = _not_a_count_weighted_mean(terms)
        if problem:
            raise SambarError(problem)
        diffs = _provenance_differences(terms)
        if diffs:
            if not config.force:
                raise SambarError(f"statistics: importance provenance differs ({'; '.join(diffs)}); pass --force to merge anyway")
            warnings.warn(f"statistics: merging importances whose provenance differs ({'; '.join(diffs)}) (--force)", stacklevel=2)
        name_sets = [(t.label, set(t.bundle.importance)) for t in terms if t.bundle is not None]  # type: ignore[union-attr]
        names = set.intersection(*(s for _, s in name_sets))
        for label, s in name_sets:
            if s != names:
                extra = sorted(s - names)
                if not config.force:
                    raise SambarError(
                        f"{label}: importance covers tensors the other bundles' does not ({extra[:3]}); "
                        "pass --force to keep only the tensors every bundle covers"
                    )
                warnings.warn(f"{label}: importance of {extra[:3]} dropped: not covered by every bundle (--force)", stacklevel=2)
        if count.total <= 0:
            raise SambarError("statistics: the merged bundle would average Ω̄ over 0 tasks")
        importance = MergedImportance(terms, sorted(names), infos)
        provenance = _merged_provenance(terms, count.total)
    elif any(has_imp):
        warnings.warn("statistics: writing the merge without Ω̄ (--drop-importance)", stacklevel=2)

    tasks = _union_ledger(inputs, labels, terms, config.force)
    weights = MergedWeights(config, [b.weights for b in inputs], base.weights if base else None, [b.importance for b in inputs], infos)
    parents = list(inputs)
    if base is not None and base.content_id not in {b.content_id for b in inputs}:
        parents.append(base)
    config_dict = config.to_dict()
    params: dict[str, Any] = {
        "formula": method.formula,
        **config_dict["parameters"],
        "include": list(config.include),
        "inputs": [b.content_id for b in inputs],
        "base": base.content_id if base else None,
        "statistics": None
        if importance is None
        else {
            "rule": "count-weighted inclusion-exclusion (Ω̄ = Σ sign·c·Ω̄ / Σ sign·c, clamped at 0)",
            "terms": [{"content_id": t.content_id, "sign": t.sign, "task_count": t.task_count.total} for t in terms],
        },
        "force": config.force,
        "config": config_dict,
        "config_file": config_file,
    }
    bundle = Bundle.create(
        weights,
        policy={"family": family, "config": copy.deepcopy(ref.policy.get("config") or {})},
        importance=importance,
        provenance=provenance,
        tasks=tasks,
        task_count=count,
        operation={"kind": "merge", "method": config.method, "params": copy.deepcopy(params)},
        parents=parents,
    )
    return MergePlan(config, bundle, terms, inputs, base)


@locks_output("out")  # before any work: a second writer to OUT is refused at once
def merge(
    config: MergeConfig,
    out: str | Path,
    *,
    overwrite: bool = False,
    max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
    config_file: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MergeResult:
    """Merge bundles and write the result atomically with :meth:`Bundle.save`.

    Args:
        config: What to merge and how.
        out: The output bundle directory.
        overwrite: Replace an existing ``out`` (atomically).
        max_shard_bytes: Shard the output's tensor files above this size.
        config_file: The config file's name, recorded in the lineage next to the config.
        progress: Called as ``progress(done, total)`` after each merged weight tensor.

    Returns:
        The written bundle (reloaded from disk) and the plan it came from.

    Raises:
        SambarError: The bundles cannot be merged (nothing is written).
    """
    out = Path(out)
    check_bundle_output(out, overwrite)
    plan = plan_merge(config, config_file)
    if progress is not None and isinstance(plan.bundle.weights, MergedWeights):
        plan.bundle.weights.progress = progress
    with torch_threads(stream.THREADS):  # Bundle.save's own passes (Ω̄ value checks) too
        plan.bundle.save(out, overwrite=overwrite, max_shard_bytes=max_shard_bytes)
    clamped = sum(plan.importance.clamped.values()) if plan.importance is not None else 0
    return MergeResult(out, Bundle.load(out), plan, clamped)


def method_help() -> str:
    """One line per method: name, formula and parameters (for the CLI help)."""
    lines = []
    for name in METHODS.names():
        cls = METHODS.get(name)
        ps = ", ".join(f"{p}={s.default:g}" for p, s in cls.params.items())
        lines.append(f"{name}: {cls.formula} [{ps}]" + (" (needs --base)" if cls.needs_base else ""))
    return "\n".join(lines)
