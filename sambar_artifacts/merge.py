"""Merge bundles: their weights (linear, retain, fisher, task-arithmetic, ties) and their statistics.

Statistics merge exactly. Ω̄ is a task-count-weighted mean (eq. 11), so the Ω̄ of the union of
the inputs' tasks is ``Σ cⱼ Ω̄ⱼ / Σ cⱼ`` (``cⱼ`` = m+n of input j) when the inputs share no task.
When they share an ancestor P (two branches finetuned from the same pretrained bundle), P's tasks
are in both sums, so they are counted once by inclusion–exclusion::

    Ω̄ = (c_A Ω̄_A + c_B Ω̄_B − c_P Ω̄_P) / (c_A + c_B − c_P)

and so are the task counts (m and n separately). Shared ancestors are found through the
``lineage.ancestors`` content ids every bundle carries; P's Ω̄ must be supplied (``ancestors=``,
the base, or P itself as an input). The subtraction can leave values a few ulps below zero
(floating-point cancellation where only P's tasks were important); those are clamped to 0.

Weights merge with one of a small registry of methods (:data:`METHODS`, mergekit style), all
computed in float32 and cast back to each tensor's dtype; importance is always float32.

Everything streams: tensors are described by their headers, and each output tensor is computed
from row chunks read through ``safe_open`` when :meth:`Bundle.save` asks for it, one tensor at a
time. Each read opens and closes the file, because a kept-open ``safe_open`` maps the file and
every page it touched stays in the process's RSS until it is closed (a 2 GB input would show as
2 GB). Peak memory is about the output tensor being computed, the one being written, and a few
chunks (see ``docs/benchmarks-merge.md``).
"""

from __future__ import annotations

import copy
import ctypes
import json
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from safetensors import safe_open

from .atomic import locks_output
from .bundle import Bundle, TaskCount, agreement_problems
from .constants import DEFAULT_MAX_SHARD_BYTES
from .errors import BundleError, SambarError
from .tensorio import LazyTensors, TensorInfo, TensorSet

# Elements per chunk read from each source: 2 Mi float32 = 8 MiB per buffer. TIES holds about
# ten such buffers, so the working set stays near 100-170 MiB besides the output tensor; smaller
# chunks cost more CPU (a safe_open per read), larger ones more memory.
CHUNK_ELEMS = 1 << 21

# Provenance fields that must agree for two importances to be combined (SPEC.md §3.1).
PROVENANCE_KEYS = ("estimator", "granularity", "loss")

# A merged Ω̄ value below -NEG_TOLERANCE * (the sum of |terms| at that element) is more than
# float32 rounding: it means an ancestor's Ω̄ was not the one the branches started from.
NEG_TOLERANCE = 64 * torch.finfo(torch.float32).eps


# ============================================================================ configuration
ParamValue = float | tuple[float, ...]


@dataclass(frozen=True)
class PrefixRule:
    """One value of a method parameter for the tensors whose name starts with ``prefix``.

    ``prefix=""`` is the default for every tensor. A tuple value gives one number per input
    (``weights`` of ``linear``, ``lambda`` of ``task-arithmetic``).
    """

    prefix: str
    value: ParamValue


@dataclass(frozen=True)
class ParamSpec:
    """What a method parameter accepts."""

    default: float
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    per_input: bool = False
    help: str = ""

    def check(self, method: str, name: str, value: float) -> None:
        if not math.isfinite(value):
            raise SambarError(f"{method}: parameter {name!r} must be a finite number, got {value}")
        if value < self.low or (self.low_open and value == self.low) or value > self.high:
            lo = "(" if self.low_open else "["
            raise SambarError(f"{method}: parameter {name!r} must be in {lo}{self.low}, {self.high}], got {value}")


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SambarError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _normalize_rules(method: str, name: str, raw: Any, n_inputs: int, spec: ParamSpec) -> tuple[PrefixRule, ...]:
    """Turn a parameter as written (number, list per input, or prefix rules) into rules."""
    where = f"{method}: parameter {name!r}"
    items: list[tuple[str, Any]]
    if isinstance(raw, PrefixRule):
        items = [(raw.prefix, raw.value)]
    elif isinstance(raw, (list, tuple)) and raw and all(isinstance(r, (dict, PrefixRule)) for r in raw):
        items = []
        for r in raw:
            if isinstance(r, PrefixRule):
                items.append((r.prefix, r.value))
                continue
            unknown = set(r) - {"prefix", "value"}
            if unknown or "value" not in r:
                raise SambarError(f"{where}: a rule is {{prefix: NAME_PREFIX, value: NUMBER}}, got {r!r}")
            prefix = r.get("prefix", "") or ""
            if not isinstance(prefix, str):
                raise SambarError(f"{where}: rule prefix must be a string, got {prefix!r}")
            items.append((prefix, r["value"]))
    else:
        items = [("", raw)]
    prefixes = [p for p, _ in items]
    if len(set(prefixes)) != len(prefixes):
        raise SambarError(f"{where}: prefix rules repeat a prefix ({sorted(p for p in set(prefixes) if prefixes.count(p) > 1)})")
    rules = []
    for prefix, value in items:
        if isinstance(value, (list, tuple)):
            if not spec.per_input:
                raise SambarError(f"{where}: takes one number, not one per input")
            if len(value) != n_inputs:
                raise SambarError(f"{where}: has {len(value)} values for {n_inputs} inputs")
            nums = tuple(_number(v, where) for v in value)
            for v in nums:
                spec.check(method, name, v)
            rules.append(PrefixRule(prefix, nums))
        else:
            v = _number(value, where)
            spec.check(method, name, v)
            rules.append(PrefixRule(prefix, v))
    return tuple(sorted(rules, key=lambda r: r.prefix))


def resolve(rules: Sequence[PrefixRule], name: str, default: ParamValue) -> ParamValue:
    """The value of the longest-prefix rule matching tensor ``name`` (``default`` when none does)."""
    best: PrefixRule | None = None
    for r in rules:
        if name.startswith(r.prefix) and (best is None or len(r.prefix) > len(best.prefix)):
            best = r
    return default if best is None else best.value


@dataclass(frozen=True)
class MergeConfig:
    """A validated merge: method, inputs and their parameters (frozen; YAML/JSON via :meth:`from_dict`).

    Attributes:
        method: A key of :data:`METHODS`.
        inputs: Bundle directories, in order (the first one wins ties: policy, dtypes, ledger order).
        base: The bundle task vectors are taken against (task-arithmetic, ties, retain) and where
            tensors outside ``include`` come from.
        ancestors: Bundles whose Ω̄ is needed to count a shared ancestor's tasks once.
        parameters: Method parameter -> prefix rules (see :func:`resolve`); defaults are filled in.
        include: Tensor-name prefixes to merge; the others are copied from ``base`` (or the first
            input without one). Empty: merge every tensor.
        force: Merge importances of incompatible provenance, conflicting ledger entries, or
            importances covering different tensors (intersection).
        drop_importance: Write the merge without Ω̄ (when some input has none).
    """

    method: str
    inputs: tuple[str, ...]
    base: str | None = None
    ancestors: tuple[str, ...] = ()
    parameters: tuple[tuple[str, tuple[PrefixRule, ...]], ...] | Mapping[str, Any] = ()
    include: tuple[str, ...] = ()
    force: bool = False
    drop_importance: bool = False

    def __post_init__(self) -> None:
        cls = METHODS.get(self.method)
        if cls is None:
            raise SambarError(f"--method: unknown merge method {self.method!r} (choose from {', '.join(METHODS)})")
        if isinstance(self.inputs, (str, Path)):
            raise SambarError(f"inputs: expected a list of bundle paths, got {str(self.inputs)!r}")
        inputs = tuple(str(p) for p in self.inputs)
        object.__setattr__(self, "inputs", inputs)
        object.__setattr__(self, "ancestors", tuple(str(p) for p in self.ancestors))
        object.__setattr__(self, "include", tuple(self.include))
        if self.base is not None:
            object.__setattr__(self, "base", str(self.base))
        if len(inputs) < cls.min_inputs:
            raise SambarError(f"{self.method}: needs at least {cls.min_inputs} input bundle(s), got {len(inputs)}")
        if cls.max_inputs is not None and len(inputs) > cls.max_inputs:
            raise SambarError(f"{self.method}: takes at most {cls.max_inputs} input bundle(s) besides --base, got {len(inputs)}")
        if cls.needs_base and self.base is None:
            raise SambarError(f"--base: method {self.method} needs a base bundle (the one the inputs were finetuned from)")
        for p in self.include:
            if not isinstance(p, str) or not p:
                raise SambarError(f"include: prefixes must be non-empty strings, got {p!r}")
        raw = dict(self.parameters) if isinstance(self.parameters, Mapping) else dict(self.parameters)
        unknown = sorted(set(raw) - set(cls.params))
        if unknown:
            takes = ", ".join(cls.params) or "no parameters"
            raise SambarError(f"{self.method}: unknown parameter(s) {unknown} (it takes {takes})")
        params = []
        for name, spec in cls.params.items():
            rules = _normalize_rules(self.method, name, raw[name], len(inputs), spec) if name in raw else ()
            if not any(r.prefix == "" for r in rules):
                rules = (PrefixRule("", spec.default), *rules)
            params.append((name, tuple(sorted(rules, key=lambda r: r.prefix))))
        object.__setattr__(self, "parameters", tuple(params))
        cls.validate(self)

    @property
    def params(self) -> dict[str, tuple[PrefixRule, ...]]:
        """Parameter name -> its prefix rules (always with a default rule ``prefix=""``)."""
        return dict(self.parameters)  # type: ignore[arg-type]

    def value(self, param: str, tensor: str) -> ParamValue:
        """The value of ``param`` for the tensor named ``tensor``."""
        spec = METHODS[self.method].params[param]
        return resolve(self.params[param], tensor, spec.default)

    def includes(self, tensor: str) -> bool:
        """Whether ``tensor`` is merged (else it is copied from the base or first input)."""
        return not self.include or any(tensor.startswith(p) for p in self.include)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "merge config", relative_to: Path | None = None) -> "MergeConfig":
        """Build a config from its YAML/JSON form (see ``docs/merge.md``).

        Args:
            data: ``{method, inputs, base?, ancestors?, parameters?, include?, force?, drop_importance?}``.
            where: Names the source in error messages.
            relative_to: Resolve relative bundle paths against this directory (the config file's).

        Raises:
            SambarError: Unknown keys, wrong types or invalid values, naming ``where``.
        """
        if not isinstance(data, Mapping):
            raise SambarError(f"{where}: expected a mapping with 'method' and 'inputs'")
        known = {"method", "inputs", "base", "ancestors", "ancestor", "parameters", "include", "force", "drop_importance"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SambarError(f"{where}: unknown key(s) {unknown} (known: {', '.join(sorted(known))})")
        for key in ("method", "inputs"):
            if key not in data:
                raise SambarError(f"{where}: missing {key!r}")
        if not isinstance(data["method"], str):
            raise SambarError(f"{where}: 'method' must be a string")

        def path(p: Any, key: str) -> str:
            if not isinstance(p, str) or not p:
                raise SambarError(f"{where}: {key} must be a bundle path, got {p!r}")
            if relative_to is not None and not Path(p).is_absolute():
                return str(relative_to / p)
            return p

        def paths(v: Any, key: str) -> tuple[str, ...]:
            if v is None:
                return ()
            items = [v] if isinstance(v, str) else v
            if not isinstance(items, list):
                raise SambarError(f"{where}: {key!r} must be a list of bundle paths")
            return tuple(path(p, key) for p in items)

        anc = paths(data.get("ancestors"), "ancestors") + paths(data.get("ancestor"), "ancestor")
        include = data.get("include") or []
        if isinstance(include, str):
            include = [include]
        if not isinstance(include, list):
            raise SambarError(f"{where}: 'include' must be a list of tensor-name prefixes")
        params = data.get("parameters") or {}
        if not isinstance(params, Mapping):
            raise SambarError(f"{where}: 'parameters' must be a mapping name -> value")
        for key in ("force", "drop_importance"):
            if not isinstance(data.get(key, False), bool):
                raise SambarError(f"{where}: {key!r} must be true or false")
        try:
            return cls(
                method=data["method"],
                inputs=paths(data["inputs"], "inputs"),
                base=path(data["base"], "base") if data.get("base") is not None else None,
                ancestors=anc,
                parameters=dict(params),
                include=tuple(include),
                force=bool(data.get("force", False)),
                drop_importance=bool(data.get("drop_importance", False)),
            )
        except SambarError as exc:
            raise SambarError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """The YAML/JSON form (what :meth:`from_dict` reads back), with defaults made explicit."""
        params: dict[str, Any] = {}
        for name, rules in self.params.items():
            enc = [{"prefix": r.prefix, "value": list(r.value) if isinstance(r.value, tuple) else r.value} for r in rules]
            params[name] = enc[0]["value"] if len(enc) == 1 else enc
        return {
            "method": self.method,
            "inputs": list(self.inputs),
            "base": self.base,
            "ancestors": list(self.ancestors),
            "parameters": params,
            "include": list(self.include),
            "force": self.force,
            "drop_importance": self.drop_importance,
        }


def read_config(path: str | Path) -> tuple[MergeConfig, dict[str, Any]]:
    """Read a merge config file (YAML or JSON).

    Relative bundle paths are taken relative to the file's directory. The keys ``out``,
    ``overwrite`` and ``max_shard_size`` are output options, returned separately.

    Returns:
        The config, and the output options found (``out`` resolved like the bundle paths).

    Raises:
        SambarError: The file is missing, not YAML, or invalid (one line naming the file).
    """
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SambarError(f"{path}: no such merge config") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise SambarError(f"{path}: merge config is not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise SambarError(f"{path}: merge config must be a mapping with 'method' and 'inputs'")
    options = {k: raw.pop(k) for k in ("out", "overwrite", "max_shard_size") if k in raw}
    if "out" in options:
        if not isinstance(options["out"], str):
            raise SambarError(f"{path}: 'out' must be a directory path")
        if not Path(options["out"]).is_absolute():
            options["out"] = str(path.parent / options["out"])
    return MergeConfig.from_dict(raw, where=str(path), relative_to=path.parent), options


# ============================================================================ reading sources
def _load_malloc_trim() -> Any:
    try:
        fn = ctypes.CDLL(None).malloc_trim  # glibc; absent on musl/macOS
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_malloc_trim = _load_malloc_trim()


def _release_freed_memory() -> None:
    """Hand freed chunk buffers back to the OS after each tensor.

    Once glibc has seen 16 MiB blocks freed it serves them from its heap instead of mmap, and
    keeps them when they are freed again: a merge would otherwise carry its peak working set of
    chunks (≈ 100-250 MiB at 16 MiB chunks) on top of the tensor being written.
    """
    if _malloc_trim is not None:
        _malloc_trim(0)


def _chunks(shape: tuple[int, ...], chunk_elems: int | None = None) -> list[slice | None]:
    """Row ranges of a tensor to read at a time (``None``: the whole tensor)."""
    chunk_elems = chunk_elems or CHUNK_ELEMS
    numel = math.prod(shape)
    if not shape or numel <= chunk_elems or shape[0] <= 1:
        return [None]
    row = numel // shape[0]
    rows = max(1, chunk_elems // row)
    return [slice(a, min(a + rows, shape[0])) for a in range(0, shape[0], rows)]


def _read(tensors: TensorSet, name: str, rows: slice | None, dtype: torch.dtype | None = torch.float32) -> torch.Tensor:
    """A copy of ``tensors[name][rows]`` (as ``dtype``; ``None`` keeps it).

    Files are opened for this read only: a ``safe_open`` tensor is a view of the file's mapping,
    and pages it touched count in the RSS until the mapping is closed.
    """
    if isinstance(tensors, LazyTensors):
        with safe_open(str(tensors.file_of(name)), framework="pt", device="cpu") as f:
            t = f.get_tensor(name) if rows is None else f.get_slice(name)[rows]
            return t.to(dtype=dtype or t.dtype, copy=True)
    t = tensors[name] if rows is None else tensors[name][rows]
    return t.to(dtype=dtype or t.dtype, copy=True)


@dataclass
class TensorJob:
    """What a method sees of one tensor: its name, parameters and row-chunk readers."""

    name: str
    info: TensorInfo
    config: MergeConfig
    inputs: Sequence[TensorSet]
    base: TensorSet | None
    importances: Sequence[TensorSet] | None  # every input's Ω̄ covers this tensor, or None

    def param(self, name: str) -> ParamValue:
        return self.config.value(name, self.name)

    def chunks(self) -> list[slice | None]:
        return _chunks(self.info.shape)

    def read_inputs(self, rows: slice | None) -> list[torch.Tensor]:
        return [_read(t, self.name, rows) for t in self.inputs]

    def read_base(self, rows: slice | None) -> torch.Tensor:
        assert self.base is not None
        return _read(self.base, self.name, rows)

    def read_importances(self, rows: slice | None) -> list[torch.Tensor]:
        assert self.importances is not None
        return [_read(t, self.name, rows) for t in self.importances]


# ============================================================================ methods
class MergeMethod:
    """A weight-merge method: per-chunk elementwise arithmetic in float32.

    Subclasses set the class attributes, implement :meth:`combine`, and may implement
    :meth:`prepare` (a pass over the tensor before combining, e.g. TIES thresholds).
    """

    name: ClassVar[str]
    needs_base: ClassVar[bool] = False
    min_inputs: ClassVar[int] = 2
    max_inputs: ClassVar[int | None] = None
    uses_importance: ClassVar[bool] = False
    params: ClassVar[dict[str, ParamSpec]] = {}
    formula: ClassVar[str] = ""

    @classmethod
    def validate(cls, config: MergeConfig) -> None:
        """Cross-parameter checks (ranges are checked by :class:`ParamSpec`)."""

    def prepare(self, job: TensorJob) -> Any:
        return None

    def combine(self, job: TensorJob, rows: slice | None, xs: list[torch.Tensor], base: torch.Tensor | None, state: Any) -> torch.Tensor:
        raise NotImplementedError


METHODS: dict[str, type[MergeMethod]] = {}


def register_method(cls: type[MergeMethod]) -> type[MergeMethod]:
    """Add a method class to :data:`METHODS` under ``cls.name``."""
    METHODS[cls.name] = cls
    return cls


def _per_input(value: ParamValue, n: int) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (float(value),) * n


@register_method
class Linear(MergeMethod):
    """Weighted mean of the inputs."""

    name = "linear"
    params = {"weights": ParamSpec(1.0, low=0.0, per_input=True, help="weight of each input (normalized to sum 1)")}
    formula = "θ = Σ wⱼ θⱼ / Σ wⱼ"

    @classmethod
    def validate(cls, config: MergeConfig) -> None:
        for r in config.params["weights"]:
            if sum(_per_input(r.value, len(config.inputs))) <= 0:
                raise SambarError(f"linear: parameter 'weights' must not all be 0 (prefix {r.prefix!r})")

    def combine(self, job, rows, xs, base, state):
        w = _per_input(job.param("weights"), len(xs))
        total = sum(w)
        acc = xs[0].mul_(w[0] / total)  # chunks are our own copies: work in place
        for x, wj in zip(xs[1:], w[1:]):
            acc.add_(x, alpha=wj / total)
        return acc


@register_method
class Retain(MergeMethod):
    """RETAIN: interpolate from the base toward one finetuned input."""

    name = "retain"
    needs_base = True
    min_inputs = 1
    max_inputs = 1
    params = {"alpha": ParamSpec(0.9, low=0.0, high=1.0, help="weight of the finetuned input")}
    formula = "θ = (1 − α) θ_base + α θ_ft"

    def combine(self, job, rows, xs, base, state):
        a = float(job.param("alpha"))  # type: ignore[arg-type]
        return base.mul_(1.0 - a).add_(xs[0], alpha=a)


@register_method
class Fisher(MergeMethod):
    """Importance-weighted mean, with the importances the bundles carry (Fisher merging).

    ``epsilon`` is relative to the largest importance of the tensor over all inputs (so it means
    the same for Fisher values of 1e-9 and of 1), and pulls toward the plain mean rather than
    toward 0: where no input finds an element important, it gets the plain mean. A tensor that
    some input does not cover (frozen there, no Ω̄ entry) gets the plain mean.
    """

    name = "fisher"
    uses_importance = True
    params = {"epsilon": ParamSpec(1e-8, low=0.0, help="regularizer, relative to the tensor's largest importance")}
    formula = "θ = (Σ Ω̄ⱼ θⱼ + ε θ̄) / (Σ Ω̄ⱼ + ε), ε relative to max Ω̄, θ̄ the plain mean"

    def prepare(self, job: TensorJob) -> Any:
        if job.importances is None:
            return None
        scale = 0.0
        for rows in job.chunks():
            for imp in job.read_importances(rows):
                if imp.numel():
                    scale = max(scale, float(imp.max()))
        return scale

    def combine(self, job, rows, xs, base, state):
        mean = torch.stack(xs).mean(0) if len(xs) > 1 else xs[0]
        if job.importances is None:
            return mean
        scale = state or 0.0
        eps = float(job.param("epsilon"))  # type: ignore[arg-type]
        num = mean.mul(eps)
        den = torch.full_like(mean, eps)
        if scale > 0:
            for x, imp in zip(xs, job.read_importances(rows)):
                imp.div_(scale)
                num.addcmul_(imp, x)
                den.add_(imp)
        return torch.where(den > 0, num / den.clamp_min(torch.finfo(torch.float32).tiny), mean)


@register_method
class TaskArithmetic(MergeMethod):
    """Add the inputs' task vectors (θⱼ − θ_base), scaled by λⱼ, to the base."""

    name = "task-arithmetic"
    needs_base = True
    min_inputs = 1
    params = {"lambda": ParamSpec(1.0, per_input=True, help="scale of each task vector")}
    formula = "θ = θ_base + Σ λⱼ (θⱼ − θ_base)"

    def combine(self, job, rows, xs, base, state):
        lam = _per_input(job.param("lambda"), len(xs))
        out = base.clone()
        for x, lj in zip(xs, lam):
            out.add_(x.sub_(base), alpha=lj)
        return out


def _top_bucket(hist: torch.Tensor, k: int) -> tuple[int, int]:
    """The highest bucket ``h`` with at least ``k`` values at or above it, and how many of the
    k largest values fall inside it."""
    at_or_above = hist.numpy()[::-1].cumsum()[::-1]  # [h] = count of values in buckets >= h
    h = int((at_or_above >= k).nonzero()[0].max())
    above = int(at_or_above[h + 1]) if h + 1 < len(at_or_above) else 0
    return h, k - above


def _kth_largest(job: TensorJob, k: int) -> list[float]:
    """Exact k-th largest |θⱼ − θ_base| of a tensor for every input j, in two counting passes.

    Non-negative float32 values sort like their bit patterns, so a histogram of the top 16 bits
    finds the bucket holding the k-th value and a second one over the low 16 bits inside that
    bucket finds the value itself; memory stays at a few chunks whatever the tensor size, and
    the base is read once per chunk for all inputs.
    """

    def bits(rows: slice | None) -> list[torch.Tensor]:
        base = job.read_base(rows)
        return [x.sub_(base).abs_().reshape(-1).view(torch.int32) for x in job.read_inputs(rows)]

    n = len(job.inputs)
    high = [torch.zeros(1 << 15, dtype=torch.int64) for _ in range(n)]
    for rows in job.chunks():
        for h, b in zip(high, bits(rows)):
            h += torch.bincount(b >> 16, minlength=1 << 15)[: 1 << 15]
    buckets = [_top_bucket(h, k) for h in high]
    low = [torch.zeros(1 << 16, dtype=torch.int64) for _ in range(n)]
    for rows in job.chunks():
        for lo, b, (hi, _) in zip(low, bits(rows), buckets):
            lo += torch.bincount(b[(b >> 16) == hi] & 0xFFFF, minlength=1 << 16)
    out = []
    for lo, (hi, k_in) in zip(low, buckets):
        lo_bucket, _ = _top_bucket(lo, k_in)
        out.append(float(torch.tensor([(hi << 16) | lo_bucket], dtype=torch.int32).view(torch.float32)))
    return out


@register_method
class Ties(MergeMethod):
    """TIES-merging: trim task vectors to their top-``density`` magnitudes, elect a sign per
    element by the sum, and average the entries that agree with it (disjoint mean)."""

    name = "ties"
    needs_base = True
    min_inputs = 1
    params = {
        "density": ParamSpec(0.2, low=0.0, high=1.0, low_open=True, help="fraction of each task vector kept (by magnitude)"),
        "lambda": ParamSpec(1.0, help="scale of the merged task vector"),
    }
    formula = "τ̂ⱼ = top-k(θⱼ − θ_base); γ = sign Σ τ̂ⱼ; θ = θ_base + λ mean{τ̂ⱼ : sign τ̂ⱼ = γ}"

    def prepare(self, job: TensorJob) -> Any:
        density = float(job.param("density"))  # type: ignore[arg-type]
        n = job.info.numel
        k = int(round(density * n))
        if density >= 1.0 or n == 0:
            return [0.0] * len(job.inputs)
        if k == 0:
            return [math.inf] * len(job.inputs)
        # Keep |τ| >= the k-th largest value (ties at the threshold are all kept).
        return _kth_largest(job, k)

    def combine(self, job, rows, xs, base, state):
        lam = float(job.param("lambda"))  # type: ignore[arg-type]
        taus = []
        for x, thr in zip(xs, state):
            tau = x.sub_(base)
            if thr > 0:
                tau.masked_fill_(tau.abs() < thr, 0.0)
            taus.append(tau)
        elected = torch.sign(sum(taus))
        num = torch.zeros_like(base)
        cnt = torch.zeros_like(base)
        for tau in taus:
            agree = (tau * elected > 0).to(torch.float32)  # nonzero and of the elected sign
            num.addcmul_(tau, agree)
            cnt.add_(agree)
        return base.add_(num.div_(cnt.clamp_min_(1.0)), alpha=lam)


# ============================================================================ lazy tensor sets
class MergedWeights(TensorSet):
    """The merged weights, computed one tensor at a time when :meth:`Bundle.save` asks for them."""

    def __init__(
        self,
        config: MergeConfig,
        inputs: Sequence[TensorSet],
        base: TensorSet | None,
        importances: Sequence[TensorSet | None],
        infos: Mapping[str, TensorInfo],
    ):
        self._config = config
        self._method = METHODS[config.method]()
        self._inputs = list(inputs)
        self._base = base
        self._imps = list(importances)
        self._infos = dict(sorted(infos.items()))

    def __iter__(self) -> Iterator[str]:
        return iter(self._infos)

    def __len__(self) -> int:
        return len(self._infos)

    def info(self, name: str) -> TensorInfo:
        return self._infos[name]

    def passthrough(self, name: str) -> bool:
        """Whether ``name`` is copied rather than merged (outside ``include``, or not floating point)."""
        return not self._config.includes(name) or not self._infos[name].torch_dtype.is_floating_point

    def __getitem__(self, name: str) -> torch.Tensor:
        info = self._infos[name]
        out = torch.empty(info.shape, dtype=info.torch_dtype)
        if self.passthrough(name):
            src = self._base if self._base is not None else self._inputs[0]
            for rows in _chunks(info.shape):
                part = _read(src, name, rows, dtype=None)
                (out if rows is None else out[rows]).copy_(part)
            del part
            _release_freed_memory()
            return out
        imps = None
        if self._method.uses_importance and all(i is not None and name in i for i in self._imps):
            imps = self._imps
        job = TensorJob(name, info, self._config, self._inputs, self._base, imps)  # type: ignore[arg-type]
        state = self._method.prepare(job)
        for rows in job.chunks():
            xs = job.read_inputs(rows)
            base = job.read_base(rows) if self._base is not None else None
            merged = self._method.combine(job, rows, xs, base, state)
            (out if rows is None else out[rows]).copy_(merged)
        del xs, base, merged
        _release_freed_memory()
        return out


@dataclass(frozen=True)
class StatTerm:
    """One bundle in the inclusion–exclusion sum of the statistics: ``sign · c · Ω̄``."""

    label: str
    content_id: str
    sign: int
    task_count: TaskCount
    bundle: Bundle | None = field(default=None, compare=False)


class MergedImportance(TensorSet):
    """Ω̄ of the union of the inputs' tasks: ``Σ sign·c·Ω̄ / Σ sign·c``, clamped at 0, float32."""

    def __init__(self, terms: Sequence[StatTerm], names: Sequence[str], infos: Mapping[str, TensorInfo]):
        self._terms = [t for t in terms if t.task_count.total > 0]
        self._total = sum(t.sign * t.task_count.total for t in terms)
        self._names = sorted(names)
        self._infos = {n: TensorInfo("F32", infos[n].shape) for n in self._names}
        self.clamped: dict[str, int] = {}  # tensor -> values below 0 set to 0 (last computation)
        self._warned: set[str] = set()

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def info(self, name: str) -> TensorInfo:
        return self._infos[name]

    def __getitem__(self, name: str) -> torch.Tensor:
        info = self._infos[name]
        out = torch.empty(info.shape, dtype=torch.float32)
        clamped = 0
        worst = 0.0
        for rows in _chunks(info.shape):
            # Positive and subtracted terms are summed apart: their difference is the result and
            # their sum the scale rounding errors are relative to.
            pos = neg = None
            for t in self._terms:
                coef = t.task_count.total / self._total
                x = _read(t.bundle.importance, name, rows)  # type: ignore[union-attr]
                if t.sign > 0:
                    pos = x.mul_(coef) if pos is None else pos.add_(x, alpha=coef)
                else:
                    neg = x.mul_(coef) if neg is None else neg.add_(x, alpha=coef)
            assert pos is not None
            dst = out if rows is None else out[rows]
            if neg is None:
                dst.copy_(pos)
                continue
            torch.sub(pos, neg, out=dst)
            if dst.numel() and float(dst.min()) < 0:
                below = dst < 0
                clamped += int(below.sum())
                # pos − neg < −tol·(pos + neg): more than float32 cancellation can explain
                beyond = below & (neg * (1 - NEG_TOLERANCE) > pos * (1 + NEG_TOLERANCE))
                if bool(beyond.any()):
                    rel = (neg[beyond] - pos[beyond]) / (neg[beyond] + pos[beyond])
                    worst = max(worst, float(rel.max()))
                dst.clamp_min_(0.0)
        self.clamped[name] = clamped
        pos = neg = None
        _release_freed_memory()
        if worst > 0 and name not in self._warned:
            self._warned.add(name)
            warnings.warn(
                f"importance {name!r}: inclusion–exclusion left values below 0 by up to {worst:.2g} of their terms "
                "(more than rounding), clamped to 0; was the ancestor's Ω̄ the one the branches started from?",
                stacklevel=2,
            )
        return out


# ============================================================================ planning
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


def _ancestor_ids(b: Bundle) -> list[str]:
    return list(b.lineage.get("ancestors", []))


def _check_same_tensors(ref: Bundle, ref_label: str, other: Bundle, label: str) -> None:
    a, b = ref.weights.infos(), other.weights.infos()
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    if only_a or only_b:
        which = f"{only_b[:3]} only in {label}" if only_b else f"{only_a[:3]} only in {ref_label}"
        raise BundleError(f"{label}: tensor names differ from {ref_label} ({which})")
    for name in a:
        if a[name].shape != b[name].shape:
            raise BundleError(f"{label}: tensor {name!r} has shape {list(b[name].shape)}, {ref_label} has {list(a[name].shape)}")


def _provenance_differences(terms: Sequence[StatTerm]) -> list[str]:
    """``field: A=x, B=y`` for each provenance field that must agree but does not."""
    out = []
    provs = [(t.label, (t.bundle.manifest.importance_provenance or {})) for t in terms if t.bundle is not None]
    for key in PROVENANCE_KEYS:
        values = {label: p.get(key) for label, p in provs}
        if len(set(map(json.dumps, values.values()))) > 1:
            out.append(f"{key}: " + ", ".join(f"{label}={v!r}" for label, v in values.items()))
    return out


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
                    raise SambarError(
                        f"{label} and {seen[missing[0]]} share the ancestor {missing[0]}; its tasks must be counted once: "
                        "pass that bundle with --ancestor PATH"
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
    params: dict[str, Any] = {
        "formula": method.formula,
        **{k: v for k, v in config.to_dict()["parameters"].items()},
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
        "config": config.to_dict(),
        "config_file": config_file,
    }
    bundle = Bundle.create(
        weights,
        policy={"family": family, "config": copy.deepcopy(ref.policy.get("config") or {})},
        importance=importance,
        provenance=provenance,
        tasks=tasks,
        task_count=count,
        operation={"kind": "merge", "method": config.method, "params": json.loads(json.dumps(params))},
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
) -> MergeResult:
    """Merge bundles and write the result atomically with :meth:`Bundle.save`.

    Args:
        config: What to merge and how.
        out: The output bundle directory.
        overwrite: Replace an existing ``out`` (atomically).
        max_shard_bytes: Shard the output's tensor files above this size.
        config_file: The config file's name, recorded in the lineage next to the config.

    Returns:
        The written bundle (reloaded from disk) and the plan it came from.

    Raises:
        SambarError: The bundles cannot be merged (nothing is written).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise SambarError(f"{out}: bundle directory already exists (pass --overwrite to replace it)")
    plan = plan_merge(config, config_file)
    plan.bundle.save(out, overwrite=overwrite, max_shard_bytes=max_shard_bytes)
    clamped = sum(plan.importance.clamped.values()) if plan.importance is not None else 0
    return MergeResult(out, Bundle.load(out), plan, clamped)


def method_help() -> str:
    """One line per method: name, formula and parameters (for the CLI help)."""
    lines = []
    for name, cls in METHODS.items():
        ps = ", ".join(f"{p}={s.default:g}" for p, s in cls.params.items())
        lines.append(f"{name}: {cls.formula} [{ps}]" + (" (needs --base)" if cls.needs_base else ""))
    return "\n".join(lines)


__all__ = [
    "CHUNK_ELEMS",
    "METHODS",
    "MergeConfig",
    "MergeMethod",
    "MergePlan",
    "MergeResult",
    "MergedImportance",
    "MergedWeights",
    "ParamSpec",
    "PrefixRule",
    "StatTerm",
    "TensorJob",
    "merge",
    "plan_merge",
    "read_config",
    "register_method",
    "resolve",
]
