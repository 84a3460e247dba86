"""The merged statistics: Ω̄ and the task counts of the union of the inputs' tasks, counted once.

Ω̄ is a task-count-weighted mean (eq. 11), so the Ω̄ of the union of the inputs' tasks is
``Σ cⱼ Ω̄ⱼ / Σ cⱼ`` when the inputs share no task; a shared ancestor P is counted once by
inclusion–exclusion, ``(c_A Ω̄_A + c_B Ω̄_B − c_P Ω̄_P) / (c_A + c_B − c_P)``. Only importances
whose update rule is a count-weighted mean can be combined this way.
"""

from __future__ import annotations

import copy
import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..bundle import Bundle, TaskCount
from ..errors import SambarError

# Provenance fields that must agree for two importances to be combined (SPEC.md §3.1).
PROVENANCE_KEYS = ("estimator", "granularity", "loss")

# A merged Ω̄ value below -NEG_TOLERANCE * (the sum of |terms| at that element) is more than
# float32 rounding: it means an ancestor's Ω̄ was not the one the branches started from.
NEG_TOLERANCE = 64 * torch.finfo(torch.float32).eps


@dataclass(frozen=True)
class StatTerm:
    """One bundle in the inclusion–exclusion sum of the statistics: ``sign · c · Ω̄``."""

    label: str
    content_id: str
    sign: int
    task_count: TaskCount
    bundle: Bundle | None = field(default=None, compare=False)



def _ancestor_ids(b: Bundle) -> list[str]:
    return list(b.lineage.get("ancestors", []))



def _provenance_differences(terms: Sequence[StatTerm]) -> list[str]:
    """``field: A=x, B=y`` for each provenance field that must agree but does not."""
    out = []
    provs = [(t.label, (t.bundle.manifest.importance_provenance or {})) for t in terms if t.bundle is not None]
    for key in PROVENANCE_KEYS:
        values = {label: p.get(key) for label, p in provs}
        if len(set(map(json.dumps, values.values()))) > 1:
            out.append(f"{key}: " + ", ".join(f"{label}={v!r}" for label, v in values.items()))
    return out


def _not_a_count_weighted_mean(terms: Sequence[StatTerm]) -> str | None:
    """The first input whose Ω̄ was not updated as a count-weighted mean (absent = eq. 11), or None."""
    from ..methods import COUNT_WEIGHTED_MEAN

    for t in terms:
        rule = ((t.bundle.manifest.importance_provenance or {}) if t.bundle is not None else {}).get("update_rule", COUNT_WEIGHTED_MEAN)
        if rule != COUNT_WEIGHTED_MEAN:
            return f"{t.label}: its importance was updated by the rule {rule!r}, not a task-count-weighted mean; merging it would be wrong"
    return None


def _merged_provenance(terms: Sequence[StatTerm], total: int) -> dict[str, Any]:
    """Fields every input agrees on are kept; the others become null (the schema's required
    fields keep the first input's value, which only happens under ``force``)."""
    provs = [copy.deepcopy(t.bundle.manifest.importance_provenance or {}) for t in terms if t.bundle is not None and t.sign > 0]
    out: dict[str, Any] = {}
    for key in dict.fromkeys(k for p in provs for k in p):
        values = [p.get(key) for p in provs]
        same = all(json.dumps(v, sort_keys=True) == json.dumps(values[0], sort_keys=True) for v in values)
        out[key] = values[0] if same or key in ("estimator", "granularity", "dtype") else None
    out["dtype"] = "float32"
    out["task_count"] = total
    return out


def _statistics_terms(
    inputs: Sequence[Bundle],
    labels: Sequence[str],
    pool: Mapping[str, tuple[Bundle, str]],
    need_importance: bool,
) -> list[StatTerm]:
    """Inclusion–exclusion terms for the union of the inputs' tasks.

    Inputs are added one at a time: the tasks input k shares with the union so far are those of
    its nearest ancestor that is also an earlier input or an earlier input's ancestor (lineages
    are nested: a bundle's tasks include all of its ancestors'), which is subtracted once.
    """
    known_counts: dict[str, TaskCount] = {}
    for b, _ in pool.values():
        known_counts[b.content_id] = b.task_count  # type: ignore[index]
        for p in b.lineage.get("parents", []):
            tc = p.get("task_count") or {}
            if "pretrain" in tc and "finetune" in tc:
                known_counts.setdefault(p["content_id"], TaskCount(tc["pretrain"], tc["finetune"]))
    terms: list[StatTerm] = []
    seen: dict[str, str] = {}  # content id -> label of the earlier input it belongs to
    input_ids: set[str] = set()
    for b, label in zip(inputs, labels):
        cid = b.content_id
        assert cid is not None
        if cid in seen:
            what = "the same bundle as" if cid in input_ids else "an ancestor of"
            warnings.warn(f"{label}: is {what} {seen[cid]}; it adds no tasks to the merged statistics", stacklevel=3)
            continue
        input_ids.add(cid)
        shared = [a for a in _ancestor_ids(b) if a in seen]
        terms.append(StatTerm(label, cid, +1, b.task_count, b))
        if shared:
            # The deepest shared ancestor: the one whose own ancestors are all the other shared
            # ones. (``ancestors`` is nearest-first along each parent's chain, so after a merge the
            # first entry need not be the deepest.)
            nearest = next(
                (a for a in shared if a in pool and set(shared) <= {a, *_ancestor_ids(pool[a][0])}),
                None,
            )
            if nearest is None:
                missing = [a for a in shared if a not in pool]
                if missing and (need_importance or shared[0] not in known_counts or shared[0] in pool):
                    from .locate import find_bundles

                    where = find_bundles([missing[0]], labels).get(missing[0])
                    how = f"pass --ancestor {where}" if where else "pass that bundle with --ancestor PATH (not found beside the inputs nor in the Hub cache)"
                    raise SambarError(
                        f"{label} and {seen[missing[0]]} share the ancestor {missing[0]}; its tasks must be counted once: {how}"
                    )
                if not missing:
                    raise SambarError(
                        f"{label}: shares ancestors {shared[0]} and {shared[1]} with earlier inputs that do not descend from "
                        "one another; their shared tasks cannot be counted exactly (merge in two steps)"
                    )
                # Counts only (no Ω̄ needed), from the lineage: assume the nearest-first entry.
                terms.append(StatTerm(shared[0], shared[0], -1, known_counts[shared[0]], None))
            else:
                anc, anc_label = pool[nearest]
                if need_importance and anc.importance is None:
                    raise SambarError(f"{anc_label}: the shared ancestor has no importance; its Ω̄ is needed to count its tasks once")
                terms.append(StatTerm(anc_label, nearest, -1, anc.task_count, anc))
        for a in [cid, *_ancestor_ids(b)]:
            seen.setdefault(a, label)
    return terms


def _union_ledger(inputs: Sequence[Bundle], labels: Sequence[str], terms: Sequence[StatTerm], force: bool) -> list[dict[str, Any]]:
    """The inputs' task ledgers merged by name, in input order; conflicting entries are refused.

    A name in two inputs is expected when it comes from a shared ancestor; otherwise the task was
    learned twice (and counted twice by Ω̄ and the task count), which is warned about.
    """
    subtracted = [t for t in terms if t.sign < 0]
    ancestor_names = {task["name"] for t in subtracted if t.bundle is not None for task in t.bundle.tasks}
    # Without the ancestor's ledger (counts from the lineage only) we cannot tell: stay quiet.
    know_ancestors = all(t.bundle is not None for t in subtracted)
    counted = {t.label for t in terms if t.sign > 0}
    out: list[dict[str, Any]] = []
    where: dict[str, tuple[int, str]] = {}
    for b, label in zip(inputs, labels):
        for task in b.tasks:
            name = task["name"]
            if name not in where:
                where[name] = (len(out), label)
                out.append(copy.deepcopy(task))
                continue
            first, first_label = out[where[name][0]], where[name][1]
            sha_a = (first.get("demos") or {}).get("sha256")
            sha_b = (task.get("demos") or {}).get("sha256")
            problem = None
            if first["role"] != task["role"]:
                problem = f"is a {first['role']} task in {first_label} and a {task['role']} task in {label}"
            elif sha_a != sha_b:
                problem = f"has demos sha256 {sha_a} in {first_label} and {sha_b} in {label}"
            if problem:
                if not force:
                    raise SambarError(f"{label}: task {name!r} {problem} (pass --force to keep {first_label}'s entry)")
                warnings.warn(f"{label}: task {name!r} {problem}; keeping {first_label}'s entry (--force)", stacklevel=3)
            elif label in counted and know_ancestors and name not in ancestor_names:
                warnings.warn(
                    f"{label}: task {name!r} is also in {first_label} but not in a shared ancestor; it was learned twice "
                    "and the merged Ω̄ and task count include it twice",
                    stacklevel=3,
                )
    return out
