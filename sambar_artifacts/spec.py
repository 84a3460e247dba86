"""The manifest model: parse, validate against the JSON Schema, check versions, migrate.

The manifest (``sambar.json``) is kept as plain JSON data so that keys written by a newer minor
version survive a read-modify-write by this one (forward compatibility, like PEFT's configs).
"""

from __future__ import annotations

import copy
import datetime as _dt
import functools
import hashlib
import json
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import jsonschema

from . import __version__
from .constants import FORMAT_NAME, SPEC_VERSION
from .errors import BundleError, SpecVersionError

TOOL_NAME = "sambar-artifacts"

# Top-level keys this version knows; anything else is kept and reported once on read.
KNOWN_KEYS = frozenset(
    {
        "format", "spec_version", "tool", "created_at", "content_id", "files", "policy",
        "weights", "importance", "task_count", "tasks", "lineage", "evaluations",
    }
)

# Keys that do not take part in the content id: they describe files or results, not content.
_NON_CONTENT_KEYS = ("created_at", "content_id", "files", "evaluations", "tool")


def _parse_version(text: str, where: str) -> tuple[int, int]:
    try:
        major, minor = (int(p) for p in str(text).split("."))
    except ValueError:
        raise BundleError(f"{where}: spec_version {text!r} is not MAJOR.MINOR") from None
    return major, minor


SUPPORTED = _parse_version(SPEC_VERSION, "constants")
FIRST = (1, 0)  # the first released format; nothing older exists


@functools.lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    """The manifest JSON Schema shipped in ``spec/`` (package ``sambar_spec``)."""
    import sambar_spec

    beside = Path(sambar_spec.__file__).with_name("manifest.schema.json")
    if beside.is_file():  # a plain install or checkout: no importlib.resources (and its zipfile) at start-up
        return json.loads(beside.read_text(encoding="utf-8"))
    import importlib.resources  # a zipped install

    return json.loads(importlib.resources.files("sambar_spec").joinpath("manifest.schema.json").read_text(encoding="utf-8"))


@functools.lru_cache(maxsize=1)
def _validator() -> "jsonschema.protocols.Validator":
    # Imported on the first validation, not with the package (a third of a second here).
    import jsonschema.validators

    cls = jsonschema.validators.validator_for(schema())
    return cls(schema(), format_checker=cls.FORMAT_CHECKER)


def utc_now() -> str:
    """Current time as an RFC 3339 UTC timestamp, second precision."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


@functools.lru_cache(maxsize=1)
def _checker() -> Any:
    from ._fastschema import Checker

    return Checker(schema())


def _surely_valid(data: Any) -> bool:
    """True only where jsonschema finds no error (``_fastschema``: no jsonschema import); False: ask it."""
    from ._fastschema import Unsupported

    try:
        return bool(_checker().is_valid(data))
    except Unsupported:
        return False


def schema_errors(data: Any) -> list[str]:
    """Every schema violation of ``data``, each as ``at PATH: message``."""
    if _surely_valid(data):  # the common case, without importing jsonschema (a third of `sambar inspect`)
        return []
    errors = sorted(_validator().iter_errors(data), key=lambda e: list(e.absolute_path))
    out = []
    for err in errors:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        out.append(f"at {where}: {err.message}")
    return out


def _migrate(data: dict[str, Any], major: int, minor: int) -> dict[str, Any]:
    # Read side: a 1.0 manifest is read as written (its content id follows the 1.0 rule, see
    # compute_content_id); it is brought to the current minor when saved (upgrade_manifest). A
    # future 2.0 reader adds a step here per older major (1.x -> 2.0), applied in order.
    return data


def compact_demo_ref(demos: Any) -> Any:
    """A task's demos record with the sets it was built from named by hash only (spec 1.1).

    A pretraining task's demos are a subset of the joint set, whose reference used to embed every
    task's reference: O(m) per entry, O(m²) per ledger. Each source is kept as ``{"sha256",
    "subset"}``; the task's own set keeps its full description.
    """
    if not isinstance(demos, dict) or "sources" not in demos:
        return demos
    out = {k: v for k, v in demos.items() if k != "sources"}
    sources = []
    for src in demos["sources"] if isinstance(demos["sources"], list) else []:
        if isinstance(src, dict):
            sources.append({k: src[k] for k in ("sha256", "subset") if k in src})
    out["sources"] = sources
    return out


def upgrade_manifest(data: dict[str, Any]) -> dict[str, Any]:
    """Bring manifest data of an older minor (1.0) to the current one before it is written.

    1.0 -> 1.1: demo references in the ledger name their source sets by hash only
    (:func:`compact_demo_ref`), and the content id follows the 1.1 rule. Writing always
    recomputes the content id, so a 1.0 bundle saved again gets a 1.1 id (its children keep
    naming the 1.0 id as their parent's, which the 1.0 copy still carries).
    """
    major, minor = _parse_version(data.get("spec_version", ""), "manifest")
    if (major, minor) < SUPPORTED:
        data["spec_version"] = SPEC_VERSION
    for task in data.get("tasks") or []:
        if isinstance(task, dict) and task.get("demos"):
            task["demos"] = compact_demo_ref(task["demos"])
    return data


def parse_manifest(data: Any, where: str = "sambar.json") -> "Manifest":
    """Validate manifest JSON data and return a :class:`Manifest`.

    Args:
        data: The decoded JSON object.
        where: The file name used in error messages.

    Raises:
        SpecVersionError: The manifest's major version is newer than this reader's.
        BundleError: The data is not a valid manifest.
    """
    if not isinstance(data, dict):
        raise BundleError(f"{where}: manifest must be a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT_NAME:
        raise BundleError(f"{where}: not a SAMBAR bundle manifest (format is {data.get('format')!r}, expected {FORMAT_NAME!r})")
    major, minor = _parse_version(data.get("spec_version", ""), where)
    if (major, minor) < FIRST:
        raise BundleError(
            f"{where}: spec_version {data.get('spec_version')!r} is older than any released format "
            f"({FIRST[0]}.{FIRST[1]} is the first); this is not a bundle this tool wrote"
        )
    if major > SUPPORTED[0]:
        raise SpecVersionError(
            f"{where}: bundle format {major}.{minor} is newer than this reader supports "
            f"({SPEC_VERSION}, sambar-artifacts {__version__}); upgrade sambar-artifacts"
        )
    data = _migrate(copy.deepcopy(data), major, minor)
    problems = schema_errors(data)
    if problems:
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        raise BundleError(f"{where}: manifest fails the schema {problems[0]}{more}")
    unknown = sorted(set(data) - KNOWN_KEYS)
    if unknown:
        warnings.warn(
            f"{where}: keeping unknown manifest keys {unknown} (written by spec {major}.{minor}, "
            f"this reader knows {SPEC_VERSION})",
            stacklevel=2,
        )
    return Manifest(data)


def read_manifest(path: str | Path) -> "Manifest":
    """Read and validate ``sambar.json`` at ``path``."""
    from .bounded import MANIFEST_MAX_BYTES, read_text_limited
    from .tensor_read import os_reason

    path = Path(path)
    try:
        text = read_text_limited(path, MANIFEST_MAX_BYTES)
    except FileNotFoundError:
        raise BundleError(f"{path}: no manifest (is this a bundle directory?)") from None
    except IsADirectoryError:
        raise BundleError(f"{path}: is a directory, expected the manifest file") from None
    except UnicodeDecodeError:
        raise BundleError(f"{path}: manifest is not UTF-8 text") from None
    except OSError as exc:
        raise BundleError(f"{path}: cannot read the manifest ({os_reason(exc)})") from None
    return parse_manifest(loads_manifest(text, str(path)), where=str(path))


def loads_manifest(text: str | bytes, where: str) -> Any:
    """Decode manifest JSON text, as one-line :class:`BundleError` on bad or hostile input."""
    from .bounded import MANIFEST_MAX_BYTES, json_loads_bounded

    if len(text) > MANIFEST_MAX_BYTES:
        raise BundleError(f"{where}: manifest of {len(text)} bytes is over the {MANIFEST_MAX_BYTES}-byte limit")
    try:
        return json_loads_bounded(text)
    except json.JSONDecodeError as exc:
        raise BundleError(f"{where}: manifest is not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError:
        raise BundleError(f"{where}: manifest is not UTF-8 text") from None
    except ValueError as exc:
        raise BundleError(f"{where}: manifest is not valid JSON ({exc})") from None


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no whitespace) for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


# Keys of ``lineage.operation.params`` that name where inputs were on the writer's machine.
_LOCAL_PARAMS: dict[Any, tuple[str, ...]] = {"init": ("checkpoint", "importance"), "merge": ("config", "config_file")}


def _without_ref(demos: Any) -> Any:
    if not isinstance(demos, dict):
        return demos
    out = {k: v for k, v in demos.items() if k != "ref"}
    if isinstance(out.get("sources"), list):
        out["sources"] = [_without_ref(s) for s in out["sources"]]
    return out


def content_body(data: dict[str, Any]) -> dict[str, Any]:
    """What the content id hashes (spec 1.1, §4): the content, not the circumstances.

    Left out besides the 1.0 exclusions (``created_at``, ``tool``, ``files`` except tensor
    digests, ``evaluations``, ``lineage.source``): each task's ``added_at``, its demos' local
    ``ref`` paths and the wall-clock ``seconds`` of its hyperparameters; the parents' ``source``;
    and in ``lineage.operation.params`` the ``seconds`` and the local paths of the inputs (init's
    ``checkpoint``/``importance``, merge's ``config``/``config_file``; the inputs themselves are
    named by content id). Two runs with the same inputs and outcome get the same id.
    """
    body = {k: v for k, v in data.items() if k not in _NON_CONTENT_KEYS}
    tasks = []
    for t in data["tasks"]:
        t = {k: v for k, v in t.items() if k != "added_at"}
        if t.get("demos") is not None:
            t["demos"] = _without_ref(t["demos"])
        if isinstance(t.get("hyperparameters"), dict):
            t["hyperparameters"] = {k: v for k, v in t["hyperparameters"].items() if k != "seconds"}
        tasks.append(t)
    body["tasks"] = tasks
    lineage = {k: v for k, v in data["lineage"].items() if k != "source"}
    lineage["parents"] = [{k: v for k, v in p.items() if k != "source"} for p in lineage.get("parents") or []]
    op = dict(lineage.get("operation") or {})
    if isinstance(op.get("params"), dict):
        drop = {"seconds", *_LOCAL_PARAMS.get(op.get("kind"), ())}
        op["params"] = {k: v for k, v in op["params"].items() if k not in drop}
    lineage["operation"] = op
    body["lineage"] = lineage
    return body


def _content_body_1_0(data: dict[str, Any]) -> dict[str, Any]:
    body = {k: v for k, v in data.items() if k not in _NON_CONTENT_KEYS}
    body["lineage"] = {k: v for k, v in data["lineage"].items() if k != "source"}
    return body


def compute_content_id(data: dict[str, Any]) -> str:
    """The content id: sha256 over the tensor files' digests, the policy, the ledger and the lineage.

    Manifests of spec 1.0 keep the 1.0 rule (so bundles written then still verify); from 1.1 on
    it covers :func:`content_body`. Recording an evaluation, regenerating the model card,
    pulling a copy, or retraining identically at another time or from another directory keeps
    the id, while any change to weights, importance, policy, ledger, counts or lineage changes it.
    """
    version = _parse_version(data["spec_version"], "manifest")
    body = _content_body_1_0(data) if version <= (1, 0) else content_body(data)
    tensor_files = set(data["weights"]["files"])
    if data.get("importance"):
        tensor_files |= set(data["importance"]["files"])
    body["tensor_digests"] = sorted(
        [f["path"], f["sha256"]] for f in data["files"] if f["path"] in tensor_files
    )
    body["spec_major"] = version[0]
    return "sha256:" + hashlib.sha256(canonical_json(body)).hexdigest()


def _public_path(value: Any) -> Any:
    """A local path reduced to its last component; URLs (``hf://...``) and non-strings unchanged."""
    if not isinstance(value, str) or "://" in value or not value:
        return value
    return Path(value.rstrip("/\\")).name or value


def public_manifest(data: dict[str, Any], local_paths: bool = False) -> dict[str, Any]:
    """A copy of manifest data fit to publish: the same content id, nothing about this machine.

    ``lineage.source`` (where this local copy was pulled from) is cleared, and unless
    ``local_paths`` the local paths that are not content (demo ``ref`` paths, init's checkpoint
    and importance paths, merge input paths) are reduced to their last component, so a push
    does not publish the writer's directory layout.
    """
    out = copy.deepcopy(data)
    out["lineage"]["source"] = None
    if local_paths:
        return out

    def scrub(demos: Any) -> None:
        if isinstance(demos, dict):
            if "ref" in demos:
                demos["ref"] = _public_path(demos["ref"])
            for src in demos.get("sources") or []:
                scrub(src)

    for task in out.get("tasks") or []:
        scrub(task.get("demos"))
    op = out["lineage"].get("operation") or {}
    params = op.get("params")
    if isinstance(params, dict):
        for key in ("checkpoint", "importance", "config_file"):
            if key in params:
                params[key] = _public_path(params[key])
        cfg = params.get("config")
        if op.get("kind") == "merge" and isinstance(cfg, dict):
            for key in ("inputs", "ancestors"):
                if isinstance(cfg.get(key), list):
                    cfg[key] = [_public_path(p) for p in cfg[key]]
            if "base" in cfg:
                cfg["base"] = _public_path(cfg["base"])
    return out


class Manifest:
    """A validated manifest. ``data`` is the JSON dict; typed accessors read from it."""

    def __init__(self, data: dict[str, Any]):
        self.data = data

    def __repr__(self) -> str:
        return f"Manifest(content_id={self.content_id!r}, tasks={len(self.tasks)})"

    @property
    def spec_version(self) -> str:
        return self.data["spec_version"]

    @property
    def content_id(self) -> str:
        return self.data["content_id"]

    @property
    def files(self) -> list[dict[str, Any]]:
        return self.data["files"]

    @property
    def policy(self) -> dict[str, Any]:
        return self.data["policy"]

    @property
    def tasks(self) -> list[dict[str, Any]]:
        return self.data["tasks"]

    @property
    def task_count(self) -> dict[str, int]:
        return self.data["task_count"]

    @property
    def lineage(self) -> dict[str, Any]:
        return self.data["lineage"]

    @property
    def evaluations(self) -> list[dict[str, Any]]:
        return self.data["evaluations"]

    @property
    def weights_ref(self) -> dict[str, Any] | None:
        return self.data["weights"]["ref"]

    @property
    def importance_provenance(self) -> dict[str, Any] | None:
        imp = self.data["importance"]
        return imp["provenance"] if imp else None

    def file_entry(self, path: str) -> dict[str, Any] | None:
        """The ``files`` entry for ``path``, if any."""
        return next((f for f in self.files if f["path"] == path), None)

    def to_json(self) -> str:
        """The manifest as pretty JSON text (what ``sambar.json`` holds)."""
        return json.dumps(self.data, indent=2, sort_keys=False, ensure_ascii=False, allow_nan=False) + "\n"
