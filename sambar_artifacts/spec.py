"""The manifest model: parse, validate against the JSON Schema, check versions, migrate.

The manifest (``sambar.json``) is kept as plain JSON data so that keys written by a newer minor
version survive a read-modify-write by this one (forward compatibility, like PEFT's configs).
"""

from __future__ import annotations

import copy
import datetime as _dt
import functools
import hashlib
import importlib.resources
import json
import warnings
from pathlib import Path
from typing import Any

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


@functools.lru_cache(maxsize=1)
def schema() -> dict[str, Any]:
    """The manifest JSON Schema shipped in ``spec/`` (package ``sambar_spec``)."""
    text = importlib.resources.files("sambar_spec").joinpath("manifest.schema.json").read_text()
    return json.loads(text)


@functools.lru_cache(maxsize=1)
def _validator() -> jsonschema.protocols.Validator:
    cls = jsonschema.validators.validator_for(schema())
    return cls(schema(), format_checker=cls.FORMAT_CHECKER)


def utc_now() -> str:
    """Current time as an RFC 3339 UTC timestamp, second precision."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def schema_errors(data: Any) -> list[str]:
    """Every schema violation of ``data``, each as ``at PATH: message``."""
    errors = sorted(_validator().iter_errors(data), key=lambda e: list(e.absolute_path))
    out = []
    for err in errors:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        out.append(f"at {where}: {err.message}")
    return out


def _migrate(data: dict[str, Any], major: int, minor: int) -> dict[str, Any]:
    # Format 1.0 is the first release: nothing older exists to migrate from yet. A future 2.0
    # reader adds a step here per older major (1.x -> 2.0), applied in order.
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
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BundleError(f"{path}: no manifest (is this a bundle directory?)") from None
    except UnicodeDecodeError:
        raise BundleError(f"{path}: manifest is not UTF-8 text") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: manifest is not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    return parse_manifest(data, where=str(path))


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no whitespace) for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


def compute_content_id(data: dict[str, Any]) -> str:
    """The content id: sha256 over the tensor files' digests, the policy and the task ledger.

    It covers every key except ``created_at``, ``tool``, ``files`` (only the digests of tensor
    files enter), ``evaluations``, ``lineage.source`` and the content id itself, so recording an evaluation or
    regenerating the model card keeps the id, while any change to weights, importance, policy,
    ledger, counts or lineage changes it.
    """
    body = {k: v for k, v in data.items() if k not in _NON_CONTENT_KEYS}
    # Where a copy was pulled from is not content: a pulled bundle keeps its id, so branches
    # derived from the original and from a pulled copy still share their ancestors.
    body["lineage"] = {k: v for k, v in data["lineage"].items() if k != "source"}
    tensor_files = set(data["weights"]["files"])
    if data.get("importance"):
        tensor_files |= set(data["importance"]["files"])
    body["tensor_digests"] = sorted(
        [f["path"], f["sha256"]] for f in data["files"] if f["path"] in tensor_files
    )
    body["spec_major"] = _parse_version(data["spec_version"], "manifest")[0]
    return "sha256:" + hashlib.sha256(canonical_json(body)).hexdigest()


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
