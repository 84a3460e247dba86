"""The bundle: weights + running importance Ω̄ + task count and ledger + lineage, on disk.

A :class:`Bundle` is loaded lazily (tensors are read through ``safe_open`` on access), saved
atomically (a temporary sibling directory renamed into place), and verified against its
manifest. See ``spec/SPEC.md`` for the format.
"""

# Over 600 lines: the Bundle class (create, load, derive, save, verify) and the manifest checks that
# load and verify share; splitting the class across modules would split the invariants it keeps.

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import __version__
from .constants import (
    CARD_NAME,
    DEFAULT_MAX_SHARD_BYTES,
    FORMAT_NAME,
    IMPORTANCE_ESTIMATOR,
    MANIFEST_NAME,
    PICKLE_SUFFIXES,
    SPEC_VERSION,
)
from .errors import BundleError, SambarError
from .spec import (
    TOOL_NAME,
    Manifest,
    canonical_json,
    compact_demo_ref,
    compute_content_id,
    read_manifest,
    schema_errors,
    upgrade_manifest,
    utc_now,
)
if TYPE_CHECKING:  # torch is imported where tensors are made: `sambar inspect` reads headers only
    import torch

from .file_check import FileCheck, check_path, each_in_threads
from .tensor_read import (
    F8_NONFINITE_MASK, FLOAT_DTYPES, LazyTensors, MemoryTensors, TensorInfo, TensorSet, check_index, dtype_name_of, files_from_index, os_reason,
    sha256_file,
)

ROLES = ("pretrain", "finetune")
MAX_TASKS = 10**9  # a task count above this is damage, not a ledger (and would overflow the averages' float32)


@dataclass(frozen=True)
class TaskCount:
    """The number of tasks a bundle has learned: ``m`` pretraining and ``n`` finetuned."""

    pretrain: int
    finetune: int

    @property
    def total(self) -> int:
        return self.pretrain + self.finetune


def task_entry(
    name: str,
    instruction: str,
    role: str = "finetune",
    demos: Mapping[str, Any] | None = None,
    method: str | None = None,
    hyperparameters: Mapping[str, Any] | None = None,
    added_at: str | None = None,
) -> dict[str, Any]:
    """One task-ledger entry (see SPEC.md, "Task ledger")."""
    if role not in ROLES:
        raise BundleError(f"task {name!r}: role must be one of {ROLES}, got {role!r}")
    return {
        "name": name,
        "instruction": instruction,
        "role": role,
        "demos": compact_demo_ref(dict(demos)) if demos is not None else None,
        "added_at": added_at or utc_now(),
        "method": method,
        "hyperparameters": dict(hyperparameters or {}),
    }


def default_provenance(task_count: int, fields: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Importance provenance with the fields a caller did not know left as null."""
    prov = {
        "estimator": IMPORTANCE_ESTIMATOR,
        "granularity": "batch",
        "batch_size": None,
        "num_batches": None,
        "loss": None,
        "reduction": None,
        "seed": None,
        "dtype": "float32",
        "model_mode": None,
        "task_count": task_count,
    }
    prov.update({k: v for k, v in (fields or {}).items() if v is not None or k not in prov})
    return prov


def _importance_dtype_problem(name: str, info: TensorInfo, where: str = "importance") -> str | None:
    if info.dtype == "F32":
        return None
    hint = " (float16 underflows small Fisher values)" if info.dtype in ("F16", "BF16") else ""
    return f"{where}: tensor {name!r} is {info.dtype}; importance must be stored as float32{hint}"


def check_importance_values(importance: TensorSet, where: str = "importance", values: bool = True) -> list[str]:
    """Problems with importance values: non-float32 storage, NaN, Inf or negative entries.

    With ``values=False`` only the storage dtype is checked (no tensor data is read).
    """
    problems = []
    for name in sorted(importance):
        dtype_problem = _importance_dtype_problem(name, importance.info(name), where)
        if dtype_problem:
            problems.append(dtype_problem)
            continue
        if not values:
            continue
        t = importance[name]
        if not t.numel():
            continue
        lo, hi = (float(x) for x in t.aminmax())  # one pass; NaN propagates, Inf is an extreme
        if not (math.isfinite(lo) and math.isfinite(hi)):
            problems.append(f"{where}: tensor {name!r} has NaN or Inf values")
        elif lo < 0:
            problems.append(f"{where}: tensor {name!r} has negative values (min {lo:.3g})")
    return problems


def _checked_importance(name: str, t: torch.Tensor) -> torch.Tensor:
    """The tensor as float32, or a BundleError (aborting an atomic save) for NaN, Inf or negatives."""
    import torch

    problems = check_importance_values(MemoryTensors({name: t.to(torch.float32)}))
    if problems:
        raise BundleError(problems[0])
    return t.to(torch.float32)


def _checked_weight(name: str, t: torch.Tensor) -> torch.Tensor:
    """The tensor, or a BundleError (aborting an atomic save) for NaN or Inf values: a bundle of
    non-finite weights is no policy (a diverged run, an overflowing merge)."""
    if t.is_floating_point() and t.numel() and not _all_finite(t):
        raise BundleError(f"weights: tensor {name!r} has NaN or Inf values; refusing to write the bundle")
    return t


def _all_finite(t: torch.Tensor) -> bool:
    """No NaN or Inf in a floating-point tensor: one reduction (NaN propagates through aminmax,
    Inf is an extreme), about 20× faster than ``isfinite().all()``, which writes a bool tensor
    first (a save checks every weight). float8 has neither: checked by its bits, as verify does
    (``F8_NONFINITE_MASK``)."""
    if t.element_size() == 1:
        import torch

        mask = F8_NONFINITE_MASK[dtype_name_of(t.dtype)]
        return not bool(((t.contiguous().view(torch.uint8) & mask) == mask).any())
    lo, hi = (float(x) for x in t.aminmax())
    return math.isfinite(lo) and math.isfinite(hi)


def weight_value_problems(weights: TensorSet) -> list[str]:
    """Weight tensors holding NaN or Inf values."""
    problems = []
    for name in sorted(weights):
        try:
            _checked_weight(name, weights[name])
        except BundleError as exc:
            problems.append(str(exc).replace("; refusing to write the bundle", ""))
    return problems


def _resident(tensors: TensorSet) -> bool:
    """Whether ``tensors`` stay alive while a save runs (in memory, or mapped from files), so
    the hashers may hold on to them without a limit. A computed source (a merge) is held
    only up to the hashers' lag budget."""
    return isinstance(tensors, (MemoryTensors, LazyTensors))


def _refuse_bad_importance(where: Path) -> Any:
    """A first-read check for importance tensors loaded from ``where``: NaN, Inf or negatives are refused."""

    def check(name: str, t: torch.Tensor) -> None:
        problems = check_importance_values(MemoryTensors({name: t}), where=str(where))
        if problems:
            raise BundleError(problems[0] + " (run sambar verify)")

    return check


def agreement_problems(weights: Mapping[str, TensorInfo], importance: Mapping[str, TensorInfo]) -> list[str]:
    """Problems where importance disagrees with the weights on names or shapes."""
    problems = []
    for name in sorted(set(importance) - set(weights)):
        problems.append(f"importance: tensor {name!r} has no weight of that name")
    for name in sorted(set(importance) & set(weights)):
        w, i = weights[name], importance[name]
        if w.shape != i.shape:
            problems.append(f"importance: tensor {name!r} has shape {list(i.shape)}, the weight has {list(w.shape)}")
        if w.dtype not in FLOAT_DTYPES:
            problems.append(f"importance: tensor {name!r} covers a {w.dtype} weight (only floating-point weights are trained)")
    return problems


def _count_dtypes(infos: Mapping[str, TensorInfo]) -> dict[str, int]:
    out: dict[str, int] = {}
    for info in infos.values():
        key = info.dtype_name
        out[key] = out.get(key, 0) + info.numel
    return dict(sorted(out.items()))


def _safe_relpath(root: Path, rel: str) -> Path:
    """Resolve a manifest path inside ``root``, refusing anything that escapes it."""
    if not rel or rel.startswith("/") or "\\" in rel or ".." in Path(rel).parts or os.path.isabs(rel):
        raise BundleError(f"{root / MANIFEST_NAME}: file entry {rel!r} points outside the bundle")
    p = root / rel
    real_root = root.resolve()
    try:
        p.resolve().relative_to(real_root)
    except ValueError:
        raise BundleError(f"{root / MANIFEST_NAME}: file entry {rel!r} points outside the bundle (symlink to {p.resolve()})") from None
    if p.suffix.lower() in PICKLE_SUFFIXES:
        raise BundleError(f"{root / MANIFEST_NAME}: file entry {rel!r} is a pickle file, which is never loaded")
    return p


def _dir_id(root: Path) -> tuple[int, int] | None:
    """The identity of the directory at ``root`` now (``None`` if there is none)."""
    try:
        st = os.stat(root)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _inside(root: Path, p: Path) -> bool:
    try:
        p.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def _tensor_files(root: Path, files: Sequence[str], index: str | None) -> list[Path]:
    if index:
        paths = files_from_index(_safe_relpath(root, index))
        listed = {str(p.relative_to(root)) for p in paths}
        if listed != set(files):
            raise BundleError(f"{root / index}: shards {sorted(listed)} differ from the manifest's {sorted(files)}")
    return [_safe_relpath(root, f) for f in files]


def _ledger_problems(data: Mapping[str, Any]) -> list[str]:
    """Contradictions between the ledger, the task count and the importance provenance."""
    problems = []
    from collections import Counter

    dupes = sorted(n for n, k in Counter(t["name"] for t in data["tasks"]).items() if k > 1)  # O(m)
    if dupes:
        problems.append(f"task ledger: task names repeat: {dupes}")
    for role in ROLES:
        if data["task_count"][role] > MAX_TASKS:
            problems.append(f"task_count: {role} is {data['task_count'][role]}, more than any ledger holds (at most {MAX_TASKS})")
            continue
        listed = sum(t["role"] == role for t in data["tasks"])
        if data["task_count"][role] < listed:
            problems.append(f"task_count: {role} is {data['task_count'][role]} but the ledger lists {listed} {role} tasks")
    if data["importance"]:
        tc = data["task_count"]["pretrain"] + data["task_count"]["finetune"]
        pc = data["importance"]["provenance"]["task_count"]
        if pc != tc:
            problems.append(f"importance: provenance says Ω̄ averages {pc} tasks, task_count says {tc}")
    return problems


def _count_problems(data: Mapping[str, Any], winfo: Mapping[str, TensorInfo]) -> list[str]:
    """The policy's parameter count and dtypes against the weight headers."""
    problems = []
    n = sum(i.numel for i in winfo.values())
    if n != data["policy"]["num_parameters"]:
        problems.append(f"policy: num_parameters is {data['policy']['num_parameters']}, the weights hold {n}")
    if _count_dtypes(winfo) != data["policy"]["dtypes"]:
        problems.append(f"policy: dtypes {data['policy']['dtypes']} differ from the weights' {_count_dtypes(winfo)}")
    return problems


def _file_problems(root: Path, entries: Iterable[Mapping[str, Any]], *, hashes: bool,
                   kinds: Mapping[str, str] | None = None, checked: Mapping[str, FileCheck] | None = None,
                   results: dict[str, FileCheck] | None = None) -> list[str]:
    """What is wrong with the manifest's files: a path outside the bundle, a missing file, another
    size and, with ``hashes``, another sha256. The one file check of :meth:`Bundle.load` (sizes:
    cheap, so loading stays lazy) and :meth:`Bundle.verify` (every byte hashed).

    With ``hashes`` each file is read once (:func:`~.file_check.check_file`): the tensor files
    named in ``kinds`` (path -> ``"weights"`` or ``"importance"``) have their values checked in
    the same read. A file in ``checked`` was read already (by the caller, from a descriptor it
    holds) and is not read again. Every read's result goes into ``results``."""
    found: list[list[str]] = []  # per entry, so the problems keep the manifest's order
    reads: list[tuple[int, Mapping[str, Any], Path]] = []
    for entry in entries:
        found.append([])
        try:
            p = _safe_relpath(root, entry["path"])
        except BundleError as exc:
            found[-1].append(str(exc))
            continue
        if not p.is_file():
            found[-1].append(f"{entry['path']}: listed in the manifest but missing")
            continue
        size = p.stat().st_size
        if size != entry["size"]:
            found[-1].append(f"{entry['path']}: size is {size} bytes, the manifest says {entry['size']}")
            continue
        if hashes:
            reads.append((len(found) - 1, entry, p))
    todo = [(i, e, p) for i, e, p in reads if (checked or {}).get(e["path"]) is None]
    done = each_in_threads([functools.partial(check_path, p, (kinds or {}).get(e["path"])) for _, e, p in todo])
    fresh = {i: r for (i, _, _), r in zip(todo, done)}
    for i, entry, _p in reads:
        result, failure = fresh.get(i, ((checked or {}).get(entry["path"]), None))
        if failure is not None:
            if not isinstance(failure, OSError):
                raise failure
            found[i].append(f"{entry['path']}: cannot read the file ({os_reason(failure)})")
            continue
        if results is not None:
            results[entry["path"]] = result
        if result.sha256 != entry["sha256"]:
            found[i].append(f"{entry['path']}: sha256 is {result.sha256}, the manifest says {entry['sha256']}")
    return [msg for msgs in found for msg in msgs]


def _value_problems(lazy: LazyTensors, files: Sequence[str], results: Mapping[str, FileCheck],
                    problems: list[str]) -> dict[str, str]:
    """The value problems that the reads of a group's ``files`` found, by tensor name. A file whose bytes held another header than the one read first changed during
    the check: that is a problem of its own (appended to ``problems``)."""
    values: dict[str, str] = {}
    by_file: dict[Path, dict[str, TensorInfo]] = {}
    for name in lazy:
        by_file.setdefault(lazy.file_of(name), {})[name] = lazy.info(name)
    for rel, path in zip(files, lazy.files):
        result = results.get(rel)
        if result is None:
            continue  # not read: missing, or of another size (reported)
        if result.infos != by_file.get(path, {}):
            problems.append(f"{rel}: changed while verifying (its header differs between two reads); verify again")
            continue
        values.update(result.problems)
    return values


def _extra_files(root: Path, listed: set[str]) -> list[str]:
    """Files in the bundle directory that the manifest does not list (pickles first)."""
    problems, extra = [], []
    listed = listed | {MANIFEST_NAME}
    try:
        paths = sorted(root.rglob("*"))
    except OSError as exc:
        return [f"cannot list the bundle directory ({os_reason(exc)})"]
    for p in paths:
        if p.is_dir() and not p.is_symlink():
            continue
        rel = str(p.relative_to(root))
        if p.suffix.lower() in PICKLE_SUFFIXES:
            problems.append(f"{rel}: pickle file in the bundle (never loaded; remove it)")
        elif rel not in listed:
            extra.append(f"{rel}: file is not listed in the manifest")
    return problems + extra


def evaluation_digest(record: Mapping[str, Any]) -> str:
    """The sha256 of an evaluation record's body (everything but its ``digest``)."""
    body = {k: v for k, v in record.items() if k != "digest"}
    return "sha256:" + hashlib.sha256(canonical_json(body)).hexdigest()


def evaluation_problems(data: Mapping[str, Any]) -> list[str]:
    """Evaluation records that do not hold what they claim: another bundle's, or changed since made."""
    problems = []
    for i, rec in enumerate(data.get("evaluations") or []):
        where = f"evaluations[{i}]"
        if "digest" not in rec:
            continue  # recorded by a version before records were bound; the gate does not use it
        if rec.get("content_id") != data.get("content_id"):
            problems.append(f"{where}: evaluated {rec.get('content_id')}, not this bundle ({data.get('content_id')})")
        else:
            try:
                ok = evaluation_digest(rec) == rec["digest"]
            except (TypeError, ValueError):
                ok = False
            if not ok:
                problems.append(f"{where}: its body does not match its digest (changed after it was recorded)")
    return problems


def not_a_bundle(path: Path) -> str | None:
    """Why ``path`` is not a bundle directory (for ``--overwrite``), or ``None`` when its manifest parses."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            read_manifest(Path(path) / MANIFEST_NAME)
        except SambarError as exc:
            return f"no valid {MANIFEST_NAME}: {str(exc).removeprefix(str(Path(path) / MANIFEST_NAME) + ': ')}"
    return None


def check_bundle_output(out: str | Path, overwrite: bool, what: str = "bundle") -> None:
    """Refuse, before any work, an output a command may not write: an existing ``out`` without
    ``overwrite``; with it, anything but a bundle or an empty directory (never a symlink, a file,
    the working directory or a parent of it).

    Raises:
        SambarError: Naming ``out`` and the reason.
    """
    out = Path(out)
    if not (out.exists() or out.is_symlink()):
        return
    if not overwrite:
        raise SambarError(f"{out}: {what} directory already exists (pass overwrite=True to replace it)")
    from .atomic import check_replaceable  # writers are imported by what writes (inspect starts faster)
    check_replaceable(out, what, not_a_bundle)


class Bundle:
    """A SAMBAR bundle: policy weights, running importance Ω̄, task count, ledger and lineage.

    Create one with :meth:`create` (from a state dict or tensors) or :meth:`load` (from a
    directory); write it with :meth:`save`; check it with :meth:`verify`.
    """

    def __init__(
        self,
        manifest: dict[str, Any],
        weights: TensorSet | None,
        importance: TensorSet | None,
        path: Path | None = None,
    ):
        self._data = manifest
        self._weights = weights
        self._importance = importance
        self.path = path
        self._dir: tuple[int, int] | None = None  # identity of the directory loaded or saved

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        weights: Mapping[str, torch.Tensor] | TensorSet,
        *,
        policy: Mapping[str, Any],
        importance: Mapping[str, torch.Tensor] | TensorSet | None = None,
        provenance: Mapping[str, Any] | None = None,
        tasks: Iterable[Mapping[str, Any]] = (),
        task_count: TaskCount | None = None,
        operation: Mapping[str, Any] | None = None,
        parents: Sequence["Bundle"] = (),
        weights_ref: Mapping[str, Any] | None = None,
    ) -> "Bundle":
        """Build an unsaved bundle from tensors.

        Args:
            weights: Parameter tensors (a state dict, or a lazy :class:`TensorSet`).
            policy: ``{"family": ..., "config": {...}}``; parameter count and dtypes are filled in.
            importance: Ω̄ keyed like ``weights`` (a subset: see SPEC.md); stored as float32.
            provenance: How Ω̄ was estimated; missing fields are null, ``task_count`` defaults to m+n.
            tasks: Task-ledger entries (see :func:`task_entry`).
            task_count: m and n; defaults to the ledger's counts per role.
            operation: ``{"kind": "init"|"pretrain"|"finetune"|"merge", "method", "params"}``.
            parents: Bundles this one was made from (their content ids enter the lineage).
            weights_ref: Pin the weights to another repo instead of storing them
                (``{"repo_id", "revision", "files": [{"path", "size", "sha256"}]}``).

        Raises:
            BundleError: Importance disagrees with the weights or has bad values, counts are
                smaller than the ledger, or a task name repeats.
        """
        wset = weights if isinstance(weights, TensorSet) else MemoryTensors(weights)
        iset = None
        if importance is not None:
            iset = importance if isinstance(importance, TensorSet) else MemoryTensors(importance)
            problems = agreement_problems(wset.infos(), iset.infos())
            if isinstance(iset, MemoryTensors):
                problems += check_importance_values(iset)
            else:
                # Lazy sources (files, merges): dtypes from the headers now, values tensor by
                # tensor as save() writes them, so a computed Ω̄ is not computed twice.
                problems += check_importance_values(iset, values=False)
            if problems:
                raise BundleError(problems[0] + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""))
        tasks = [dict(t) for t in tasks]
        if task_count is None:
            task_count = TaskCount(
                sum(t["role"] == "pretrain" for t in tasks), sum(t["role"] == "finetune" for t in tasks)
            )
        infos = wset.infos()
        ancestors: list[str] = []
        for p in parents:
            for cid in [p.content_id, *p.lineage.get("ancestors", [])]:
                if cid is not None and cid not in ancestors:
                    ancestors.append(cid)
        data: dict[str, Any] = {
            "format": FORMAT_NAME,
            "spec_version": SPEC_VERSION,
            "tool": {"name": TOOL_NAME, "version": __version__},
            "created_at": utc_now(),
            "content_id": None,
            "files": [],
            "policy": {
                "family": policy["family"],
                "config": dict(policy.get("config") or {}),
                "num_parameters": sum(i.numel for i in infos.values()),
                "dtypes": _count_dtypes(infos),
            },
            "weights": {"files": [], "index": None, "ref": copy.deepcopy(dict(weights_ref)) if weights_ref else None},
            "importance": None
            if iset is None
            else {"files": [], "index": None, "provenance": default_provenance(task_count.total, dict(provenance or {}))},
            "task_count": {"pretrain": task_count.pretrain, "finetune": task_count.finetune},
            "tasks": tasks,
            "lineage": {
                "operation": {"kind": "init", "method": None, "params": {}, **dict(operation or {})},
                "parents": [
                    {"content_id": p.content_id, "task_count": dict(p.manifest.task_count), "source": p.lineage.get("source")}
                    for p in parents
                ],
                "ancestors": ancestors,
                "source": None,
            },
            "evaluations": [],
        }
        bundle = cls(data, wset, iset)
        problems = bundle._ledger_problems()
        if problems:
            raise BundleError(problems[0])
        return bundle

    @classmethod
    def load(cls, path: str | Path, check: bool = True) -> "Bundle":
        """Open a bundle directory lazily and run the cheap checks.

        Reads the manifest (schema, version), checks that every listed file is inside the
        bundle and has its recorded size, and parses the safetensors headers (truncation,
        key/shape/dtype agreement of weights and importance). With ``check`` it also refuses
        what the manifest and headers contradict: task counts below the ledger, a provenance
        count that disagrees, repeated task names, unlisted or pickle files in the directory,
        shard indexes that disagree with their shards, parameter counts and dtypes. Hashes are
        checked by :meth:`verify` (reading every byte would defeat lazy loading); importance
        values are checked as each tensor is first read (NaN, Inf or negatives are refused).

        Args:
            path: The bundle directory.
            check: Run the consistency checks (``verify`` loads with ``False`` and reports
                every problem instead of the first).

        Raises:
            BundleError: With the file and the problem.
        """
        root = Path(path)
        for _ in range(3):
            before = _dir_id(root)
            bundle = cls._load(root, check)
            if _dir_id(root) == before:
                bundle._dir = before
                return bundle
            # replaced while loading (an --overwrite renames a whole directory): load what is there now
        raise BundleError(f"{root}: the bundle was replaced three times while loading; try again")

    @classmethod
    def _load(cls, root: Path, check: bool) -> "Bundle":
        if root.is_file():
            if root.suffix.lower() in PICKLE_SUFFIXES:
                raise BundleError(f"{root}: is a pickle file, which is never loaded; a bundle is a directory")
            raise BundleError(f"{root}: is a file; a bundle is a directory with {MANIFEST_NAME}")
        if not root.is_dir():
            raise BundleError(f"{root}: no such bundle directory")
        mpath = root / MANIFEST_NAME
        if mpath.is_symlink() and not _inside(root, mpath):
            raise BundleError(f"{mpath}: is a symlink to {mpath.resolve()}, outside the bundle")
        manifest = read_manifest(mpath)
        data = manifest.data
        # Without ``check`` (verify) only the tensor files must be readable; verify() lists the rest.
        tensor_files = {f for g in ("weights", "importance") if data.get(g) for f in [data[g].get("index"), *data[g].get("files", [])] if f}
        problems = _file_problems(root, [e for e in data["files"] if check or e["path"] in tensor_files], hashes=False)
        if problems:
            raise BundleError(f"{root}: {problems[0]}")
        listed = {f["path"] for f in data["files"]}
        for group in ("weights", "importance"):
            section = data[group]
            for f in ([section["index"]] if section and section["index"] else []) + (section["files"] if section else []):
                if f not in listed:
                    raise BundleError(f"{root / MANIFEST_NAME}: {group} file {f!r} has no entry in 'files'")
        for problem in _extra_files(root, listed) if check else []:
            raise BundleError(f"{root}: {problem}")
        problems = _ledger_problems(data) if check else []
        if problems:
            raise BundleError(f"{root / MANIFEST_NAME}: {problems[0]}")
        w = data["weights"]
        weights = None
        if w["files"]:
            weights = LazyTensors(_tensor_files(root, w["files"], w["index"]))
            if w["index"] and check:
                problems = check_index(root / w["index"], weights)
                if problems:
                    raise BundleError(f"{root}: {problems[0]}")
        elif not w["ref"]:
            raise BundleError(f"{root / MANIFEST_NAME}: bundle has neither weight files nor a weights reference")
        importance = None
        if data["importance"]:
            imp = data["importance"]
            importance = LazyTensors(_tensor_files(root, imp["files"], imp["index"]), check=_refuse_bad_importance(root))
            if imp["index"] and check:
                problems = check_index(root / imp["index"], importance)
                if problems:
                    raise BundleError(f"{root}: {problems[0]}")
            for name in importance:
                dt = importance.info(name).dtype
                if dt != "F32":
                    raise BundleError(f"{importance.file_of(name)}: importance tensor {name!r} is {dt}; importance must be float32 (float16 underflows small Fisher values)")
            if weights is not None:
                problems = agreement_problems(weights.infos(), importance.infos())
                if problems:
                    raise BundleError(f"{root}: {problems[0]}")
        if weights is not None and check:
            problems = _count_problems(data, weights.infos())
            if problems:
                raise BundleError(f"{root / MANIFEST_NAME}: {problems[0]}")
        return cls(data, weights, importance, root)

    # ------------------------------------------------------------------ accessors
    @property
    def manifest(self) -> Manifest:
        """The manifest (``manifest.data`` is the JSON dict of ``sambar.json``)."""
        return Manifest(self._data)

    @property
    def weights(self) -> TensorSet:
        """The policy parameters, a lazy mapping name -> tensor."""
        if self._weights is None:
            ref = self._data["weights"]["ref"]
            raise BundleError(
                f"{self.path or 'bundle'}: weights are pinned to {ref['repo_id']}@{ref['revision']} and not attached; "
                "pull the bundle (sambar pull / sambar_artifacts.hub.from_pretrained) to fetch them"
            )
        return self._weights

    @property
    def has_weights(self) -> bool:
        return self._weights is not None

    @property
    def importance(self) -> TensorSet | None:
        """Ω̄, the running importance of every task learned so far, or ``None``."""
        return self._importance

    @property
    def task_count(self) -> TaskCount:
        tc = self._data["task_count"]
        return TaskCount(tc["pretrain"], tc["finetune"])

    @property
    def tasks(self) -> list[dict[str, Any]]:
        return self._data["tasks"]

    @property
    def lineage(self) -> dict[str, Any]:
        return self._data["lineage"]

    @property
    def content_id(self) -> str | None:
        """The content id, known once the bundle has been saved or loaded."""
        return self._data["content_id"]

    @property
    def policy(self) -> dict[str, Any]:
        return self._data["policy"]

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every weight tensor, loaded into memory."""
        return self.weights.to_dict()

    def __repr__(self) -> str:
        tc = self.task_count
        return f"Bundle({str(self.path) if self.path else '<unsaved>'}, family={self.policy['family']!r}, tasks={tc.pretrain}+{tc.finetune})"

    def attach_weights(self, directory: str | Path, verify: bool = True) -> None:
        """Attach the pinned weights of a weights-by-reference bundle from a local directory.

        Args:
            directory: Holds the files named in ``weights.ref.files`` (e.g. a Hub snapshot,
                whose files may be symlinks into the cache: the pin's sha256 is what is trusted).
            verify: Check each file's size and sha256 against the pin.

        Raises:
            BundleError: A pinned file is missing or does not match.
        """
        ref = self._data["weights"]["ref"]
        if not ref:
            raise BundleError(f"{self.path or 'bundle'}: has no weights reference to attach")
        directory = Path(directory)
        files = []
        for entry in ref["files"]:
            rel = entry["path"]
            if rel.startswith("/") or ".." in Path(rel).parts:
                raise BundleError(f"weights.ref: pinned path {rel!r} points outside the checkpoint")
            p = directory / rel
            if not p.is_file():
                raise BundleError(f"{p}: pinned weight file is missing")
            if verify:
                if p.stat().st_size != entry["size"]:
                    raise BundleError(f"{p}: size {p.stat().st_size} differs from the pinned {entry['size']}")
                if sha256_file(p) != entry["sha256"]:
                    raise BundleError(f"{p}: sha256 differs from the pinned {entry['sha256']}")
            files.append(p)
        self.attach_weight_files(files, where=str(directory))

    def attach_weight_files(self, files: Sequence[str | Path], where: str = "weights") -> None:
        """Attach already-verified safetensors weight files (non-safetensors entries are skipped).

        Raises:
            BundleError: The weights disagree with the importance.
        """
        weights = LazyTensors([Path(f) for f in files if str(f).endswith(".safetensors")])
        if self._importance is not None:
            problems = agreement_problems(weights.infos(), self._importance.infos())
            if problems:
                raise BundleError(f"{where}: {problems[0]}")
        self._weights = weights

    # ------------------------------------------------------------------ derivation
    def derive(
        self,
        *,
        operation: Mapping[str, Any],
        weights: Mapping[str, torch.Tensor] | TensorSet | None = None,
        importance: Mapping[str, torch.Tensor] | TensorSet | None = None,
        provenance: Mapping[str, Any] | None = None,
        new_tasks: Iterable[Mapping[str, Any]] = (),
        task_count: TaskCount | None = None,
        policy: Mapping[str, Any] | None = None,
        drop_importance: bool = False,
    ) -> "Bundle":
        """A new unsaved bundle made from this one: lineage points here, the ledger grows.

        Unchanged parts (weights, importance, provenance) are carried over when not given. The
        provenance's ``task_count`` is always the new total m+n.
        """
        if self.content_id is None:
            raise BundleError("derive: save the parent bundle first (it has no content id yet)")
        new_tasks = [dict(t) for t in new_tasks]
        if task_count is None:
            tc = self.task_count
            task_count = TaskCount(
                tc.pretrain + sum(t["role"] == "pretrain" for t in new_tasks),
                tc.finetune + sum(t["role"] == "finetune" for t in new_tasks),
            )
        if importance is None and self._importance is not None and not drop_importance:
            if task_count != self.task_count:
                raise BundleError(
                    "derive: the task count changes but no new importance was given; Ω̄ would average "
                    "fewer tasks than the ledger (pass importance= updated with eq. 11, or drop_importance=True)"
                )
            importance = self._importance
        if drop_importance:
            importance = None
        prov = None
        if importance is not None:
            base = self.manifest.importance_provenance or {}
            prov = {**base, **dict(provenance or {})}
            prov["task_count"] = task_count.total
        return Bundle.create(
            weights if weights is not None else self.weights,
            policy=policy or self.policy,
            importance=importance,
            provenance=prov,
            tasks=[*copy.deepcopy(self.tasks), *new_tasks],
            task_count=task_count,
            operation=operation,
            parents=[self],
            weights_ref=self._data["weights"]["ref"] if weights is None else None,
        )

    # ------------------------------------------------------------------ saving
    def save(self, path: str | Path, *, overwrite: bool = False, max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES) -> Path:
        """Write the bundle to ``path`` atomically and return the path.

        Tensors are streamed one at a time; files are written to a temporary sibling directory,
        fsynced and renamed into place, so an interrupted save never leaves a half bundle where a
        good one was. Shards above ``max_shard_bytes`` (Hugging Face naming and index).

        Raises:
            SambarError: ``path`` exists and ``overwrite`` is false.
        """
        path = Path(path)
        data = upgrade_manifest(copy.deepcopy(self._data))
        # Saving over the directory this bundle was read from is fine: the lazy sources keep
        # reading the old files (open handles keep the old inodes) until the swap.
        from .atomic import atomic_dir
        from .hashed_write import PendingHashes
        from .tensor_write import write_sharded

        with atomic_dir(path, overwrite=overwrite, what="bundle", replaceable=not_a_bundle) as tmp:
            files: list[dict[str, Any]] = []
            pending = PendingHashes()  # weights and importance hash on threads of their own
            if not data["weights"]["ref"]:
                w = self.weights
                entries, index = write_sharded(
                    tmp, "model", w.infos(), lambda k: _checked_weight(k, w[k]), max_shard_bytes, pending=pending,
                    hold_source=_resident(w),
                )
                for e in entries:
                    e["role"] = "weights-index" if e["path"] == index else "weights"
                files += entries
                data["weights"]["files"] = [e["path"] for e in entries if e["path"] != index]
                data["weights"]["index"] = index
            if self._importance is not None:
                imp = self._importance
                meta = {"sambar_task_count": str(data["importance"]["provenance"]["task_count"])}
                entries, index = write_sharded(
                    tmp, "importance", imp.infos(), lambda k: _checked_importance(k, imp[k]), max_shard_bytes, meta,
                    pending=pending, hold_source=_resident(imp),
                )
                for e in entries:
                    e["role"] = "importance-index" if e["path"] == index else "importance"
                files += entries
                data["importance"]["files"] = [e["path"] for e in entries if e["path"] != index]
                data["importance"]["index"] = index
            pending.wait()
            data["files"] = files
            data["content_id"] = compute_content_id(data)
            problems = schema_errors(data)
            if problems:  # never publish a manifest our own reader would refuse
                raise BundleError(f"{path}: refusing to write an invalid manifest ({problems[0]})")
            _write_card_and_manifest(tmp, data, atomic=False)
        self._data = data
        self.path = path
        self._dir = _dir_id(path)
        return path

    def record_evaluation(self, record: Mapping[str, Any]) -> None:
        """Append an evaluation record and rewrite the card and manifest in place (atomically).

        Evaluations do not enter the content id, so the bundle keeps its identity. The record is
        bound to this bundle (``content_id``) and carries the digest of its own body
        (:func:`evaluation_digest`), which ``verify`` checks. The read-modify-write holds the
        bundle's output lock and starts from the manifest on disk, so two records made at once
        are both kept (a writer holding the lock for longer than 30 s is named instead).
        """
        if self.path is None:
            raise BundleError("record_evaluation: save the bundle first")
        rec = json.loads(json.dumps(record))
        rec["content_id"] = self.content_id
        rec.pop("digest", None)
        rec["digest"] = evaluation_digest(rec)
        from .atomic import output_lock

        with output_lock(self.path, wait=30.0):  # another record takes milliseconds; a training run is refused after 30 s
            data = read_manifest(Path(self.path) / MANIFEST_NAME).data
            if data["content_id"] != self.content_id:
                raise BundleError(f"{self.path}: the bundle on disk is now {data['content_id']}, not the {self.content_id} evaluated; nothing recorded")
            data["evaluations"].append(rec)
            _write_card_and_manifest(self.path, data, atomic=True)
        self._data = data

    # ------------------------------------------------------------------ verification
    def _ledger_problems(self) -> list[str]:
        return _ledger_problems(self._data)

    def verify(self, *, checked: Mapping[str, FileCheck] | None = None) -> list[str]:
        """Check everything and return every problem found (an empty list means the bundle is good).

        Covers the schema, file paths, sizes and sha256, unlisted or pickle files, safetensors
        headers and indexes, weights/importance agreement, weight and importance values, counts
        and the content id. Each file is read once: its sha256 and its tensors' values come from
        the same read (:func:`~.file_check.check_file`).

        Args:
            checked: Files (manifest path -> :class:`~.file_check.FileCheck`) the caller has
                read already through :func:`~.file_check.check_file` with the file's kind
                (``"weights"``, ``"importance"``, else ``None``); they are not read again. Dropped
                if the directory is replaced (then every file is read here).
        """
        if self.path is None:
            return ["bundle is not saved; nothing to verify on disk"]
        # What is checked is the directory at ``path``: if it was replaced (an --overwrite renames
        # a whole directory) since the load or during the check, this bundle becomes the new one
        # and the check starts again, so a reader never reports a mix of two good bundles.
        for _ in range(3):
            start = _dir_id(Path(self.path))
            if self._reload_if_replaced(start):
                checked = None  # read from the directory that was there before
                continue
            problems = self._verify(checked)
            if _dir_id(Path(self.path)) == start:
                return problems
            self._dir = (-1, -1)  # replaced during the check
        return [f"{self.path}: the bundle was replaced three times while verifying; try again"]

    def _reload_if_replaced(self, now: tuple[int, int] | None) -> bool:
        """If the directory at ``path`` is not the one loaded (``now`` is its identity), become the
        bundle there now (loaded without the consistency checks); say whether it was replaced."""
        if self._dir is None or self._dir == now:
            return False
        assert self.path is not None
        fresh = Bundle.load(self.path, check=False)
        self._data, self._weights, self._importance, self._dir = fresh._data, fresh._weights, fresh._importance, fresh._dir
        return True

    def file_kinds(self) -> dict[str, str]:
        """Which value check each tensor file gets: manifest path -> ``"weights"`` or ``"importance"``."""
        data = self._data
        return {f: g for g in ("weights", "importance") if data.get(g) for f in data[g].get("files", [])}

    def _verify(self, checked: Mapping[str, FileCheck] | None = None) -> list[str]:
        root = self.path
        assert root is not None  # verify() refuses a bundle without a directory first
        data = self._data
        problems = [f"{MANIFEST_NAME}: schema {p}" for p in schema_errors(data)]
        if problems:
            return problems
        tensor_groups = [("weights", data["weights"])] + ([("importance", data["importance"])] if data["importance"] else [])
        # Headers first (a few bytes each), so that the one read of every file below knows which
        # tensors it holds and checks their values as it hashes them.
        opened: dict[str, LazyTensors | BundleError] = {}
        for group, section in tensor_groups:
            if section["files"]:
                try:
                    opened[group] = LazyTensors(_tensor_files(root, section["files"], section["index"]))
                except BundleError as exc:
                    opened[group] = exc
        kinds = {f: g for g, section in tensor_groups if isinstance(opened.get(g), LazyTensors) for f in section["files"]}
        results: dict[str, FileCheck] = {}
        try:
            file_problems = _file_problems(root, data["files"], hashes=True, kinds=kinds, checked=checked, results=results)
            files_ok = not file_problems
            problems += file_problems
            problems += _extra_files(root, {f["path"] for f in data["files"]})
            winfo: dict[str, TensorInfo] | None = None
            for group, section in tensor_groups:
                lazy = opened.get(group)
                if lazy is None:
                    continue
                if isinstance(lazy, BundleError):
                    problems.append(str(lazy))
                    continue
                if section["index"]:
                    problems += check_index(root / section["index"], lazy)
                values = _value_problems(lazy, section["files"], results, problems)
                if group == "weights":
                    winfo = lazy.infos()
                    problems += _count_problems(data, winfo)
                    if files_ok:
                        problems += [values[n] for n in sorted(values)]
                else:
                    # by tensor name, as check_importance_values lists them: a dtype problem (from the
                    # header) or a value problem (from the read)
                    found = {**values, **{n: m for n in lazy if (m := _importance_dtype_problem(n, lazy.info(n)))}}
                    problems += [found[n] for n in sorted(found)]
                    if winfo is not None:
                        problems += agreement_problems(winfo, lazy.infos())
        finally:
            for lazy in opened.values():
                if isinstance(lazy, LazyTensors):
                    lazy.close()
        if not data["weights"]["files"] and not data["weights"]["ref"]:
            problems.append(f"{MANIFEST_NAME}: bundle has neither weight files nor a weights reference")
        problems += self._ledger_problems()
        problems += evaluation_problems(data)
        if files_ok:
            cid = compute_content_id(data)
            if cid != data["content_id"]:
                problems.append(f"{MANIFEST_NAME}: content_id is {data['content_id']}, the content hashes to {cid}")
        return problems

    def summary(self) -> dict[str, Any]:
        """A JSON-able summary for ``sambar inspect --json``."""
        data = self._data
        sizes = {f["path"]: f["size"] for f in data["files"]}
        imp = data["importance"]
        return {
            "path": str(self.path) if self.path else None,
            "content_id": data["content_id"],
            "spec_version": data["spec_version"],
            "tool": data["tool"],
            "created_at": data["created_at"],
            "policy": {k: data["policy"][k] for k in ("family", "num_parameters", "dtypes")},
            "task_count": data["task_count"],
            "tasks": [{k: t.get(k) for k in ("name", "role", "instruction", "method")} for t in data["tasks"]],
            "weights": {"files": data["weights"]["files"], "ref": data["weights"]["ref"], "bytes": sum(sizes.get(f, 0) for f in data["weights"]["files"])},
            "importance": None if not imp else {"files": imp["files"], "bytes": sum(sizes.get(f, 0) for f in imp["files"]), "provenance": imp["provenance"]},
            "lineage": data["lineage"],
            "evaluations": len(data["evaluations"]),
            "total_bytes": sum(sizes.values()),
            # load checks sizes, headers and the manifest's own consistency, not hashes or values
            "verified": False,
        }


def card_and_manifest_bytes(data: dict[str, Any]) -> tuple[bytes, bytes]:
    """Render the card from ``data``, list it in ``data["files"]`` (in place), and return the
    card's and the manifest's bytes, as a save writes them."""
    from .card import render_card

    card = render_card(data).encode("utf-8")
    data["files"] = [f for f in data["files"] if f["path"] != CARD_NAME]
    data["files"].append({"path": CARD_NAME, "size": len(card), "sha256": hashlib.sha256(card).hexdigest(), "role": "card"})
    return card, Manifest(data).to_json().encode("utf-8")


def _write_card_and_manifest(directory: Path, data: dict[str, Any], atomic: bool) -> None:
    """Render the card, list it in ``files``, then write the manifest last."""
    from .atomic import atomic_write_bytes
    from .tensor_write import write_bytes

    write = atomic_write_bytes if atomic else write_bytes
    card, manifest = card_and_manifest_bytes(data)
    write(directory / CARD_NAME, card)
    write(directory / MANIFEST_NAME, manifest)



def read_task_list(path: str | Path, default_role: str = "pretrain") -> list[dict[str, Any]]:
    """Read a task list for ``sambar init``: JSON or YAML, a list of ``{name, instruction, role?}``
    (or of plain names), or a mapping name -> instruction.

    Raises:
        BundleError: The file cannot be read or an entry is malformed.
    """
    import yaml

    from .bounded import json_loads_bounded, read_text_limited, yaml_loads_bounded

    path = Path(path)
    try:
        text = read_text_limited(path)
        raw = json_loads_bounded(text) if path.suffix == ".json" else yaml_loads_bounded(text)
    except FileNotFoundError:
        raise BundleError(f"{path}: no such task list") from None
    except OSError as exc:
        raise BundleError(f"{path}: cannot read the task list ({os_reason(exc)})") from None
    except UnicodeDecodeError:
        raise BundleError(f"{path}: task list is not UTF-8 text") from None
    except (ValueError, yaml.YAMLError) as exc:
        raise BundleError(f"{path}: task list is not valid JSON/YAML ({str(exc).splitlines()[0]})") from None
    if isinstance(raw, dict):
        raw = [{"name": k, "instruction": v} for k, v in raw.items()]
    if not isinstance(raw, list):
        raise BundleError(f"{path}: task list must be a list of tasks or a mapping name -> instruction")
    out = []
    for i, item in enumerate(raw):
        if isinstance(item, str):
            item = {"name": item, "instruction": item}
        if not isinstance(item, dict) or not isinstance(item.get("name"), str) or not item["name"]:
            raise BundleError(f"{path}: task #{i + 1} needs a 'name'")
        out.append(
            task_entry(
                item["name"],
                str(item.get("instruction", item["name"])),
                item.get("role", default_role),
                demos=item.get("demos"),
                method=item.get("method"),
                hyperparameters=item.get("hyperparameters"),
            )
        )
    return out
