"""A yes/no JSON Schema check for the keywords the manifest schema uses, without jsonschema.

Importing jsonschema (its format checkers, ``referencing``, ``attrs``, ``rpds``) costs more than
reading a bundle's manifest and headers, and every command that loads a bundle validates its
manifest. This module answers only "valid or not", with jsonschema's semantics for draft 2020-12
(copied keyword by keyword from jsonschema 4's ``_keywords``/``_types``/``_utils``); the caller
asks jsonschema itself for the messages when the answer is no. A schema keyword outside the
subset below raises :class:`Unsupported`, so a schema that grows past it falls back to jsonschema
rather than being checked loosely. tests/test_spec.py compares the answers with jsonschema's on
the shipped examples and on thousands of mutated manifests.
"""

from __future__ import annotations

import functools
import numbers
import re
from typing import Any

# Keywords that only annotate (no assertion).
_ANNOTATIONS = frozenset({"$schema", "$id", "$defs", "title", "description", "$comment"})
_SUPPORTED = frozenset(
    {"type", "required", "properties", "additionalProperties", "$ref", "minimum", "pattern", "items", "oneOf", "anyOf", "not",
     "enum", "const", "minItems", "minLength", "format"}
)


class Unsupported(Exception):
    """The schema uses something this checker does not implement (ask jsonschema)."""


def _is_type(instance: Any, name: str) -> bool:
    if name == "object":
        return isinstance(instance, dict)
    if name == "array":
        return isinstance(instance, list)
    if name == "string":
        return isinstance(instance, str)
    if name == "null":
        return instance is None
    if name == "boolean":
        return isinstance(instance, bool)
    if isinstance(instance, bool):  # bool is an int in Python, never a number in JSON Schema
        return False
    if name == "integer":  # draft 6+: 1.0 is an integer
        return isinstance(instance, int) or (isinstance(instance, float) and instance.is_integer())
    if name == "number":
        return isinstance(instance, numbers.Number)
    raise Unsupported(f"type {name!r}")


def _scalar_equal(one: Any, two: Any) -> bool:
    """jsonschema's ``equal`` where one side is a string, null or number (containers: Unsupported)."""
    if one is two:
        return True
    if isinstance(one, str) or isinstance(two, str):
        return bool(one == two)
    containers = [isinstance(v, (list, dict)) for v in (one, two)]
    if all(containers):
        raise Unsupported("enum/const of containers")
    if any(containers):  # a container never equals a scalar
        return False
    if isinstance(one, bool) or isinstance(two, bool):  # jsonschema's unbool: True is not 1
        return one is two
    return bool(one == two)


@functools.lru_cache(maxsize=1)
def _rfc3339() -> Any:
    # jsonschema checks "date-time" only when rfc3339-validator is installed (and then as below).
    try:
        from rfc3339_validator import validate_rfc3339
    except ImportError:
        return None
    return validate_rfc3339


def _date_time(instance: Any) -> bool:
    check = _rfc3339()
    return check is None or not isinstance(instance, str) or bool(check(instance.upper()))


class Checker:
    """``Checker(schema).is_valid(instance)`` with jsonschema's answer, for the supported subset."""

    def __init__(self, schema: dict[str, Any]):
        self.root = schema
        self._patterns: dict[str, re.Pattern[str]] = {}

    def _ref(self, ref: str) -> Any:
        if not ref.startswith("#/"):
            raise Unsupported(f"$ref {ref!r}")
        node: Any = self.root
        for part in ref[2:].split("/"):
            part = part.replace("~1", "/").replace("~0", "~")
            if not isinstance(node, dict) or part not in node:
                raise Unsupported(f"$ref {ref!r}")
            node = node[part]
        return node

    def _search(self, pattern: str, text: str) -> bool:
        rx = self._patterns.get(pattern)
        if rx is None:
            rx = self._patterns[pattern] = re.compile(pattern)
        return rx.search(text) is not None

    def is_valid(self, instance: Any, schema: Any = None) -> bool:
        """Whether ``instance`` is valid under ``schema`` (the root schema by default)."""
        schema = self.root if schema is None else schema
        if not isinstance(schema, dict):
            raise Unsupported("boolean schema")
        for key, value in schema.items():
            if key in _ANNOTATIONS:
                continue
            if key not in _SUPPORTED:
                raise Unsupported(key)
            if not self._keyword(key, value, instance, schema):
                return False
        return True

    def _keyword(self, key: str, value: Any, instance: Any, schema: dict[str, Any]) -> bool:
        if key == "type":
            return any(_is_type(instance, t) for t in (value if isinstance(value, list) else [value]))
        if key == "required":
            return not isinstance(instance, dict) or all(k in instance for k in value)
        if key == "properties":
            return not isinstance(instance, dict) or all(self.is_valid(instance[k], s) for k, s in value.items() if k in instance)
        if key == "additionalProperties":
            if "patternProperties" in schema:
                raise Unsupported("patternProperties")
            if not isinstance(instance, dict):
                return True
            extras = [k for k in instance if k not in schema.get("properties", {})]
            if isinstance(value, dict):
                return all(self.is_valid(instance[k], value) for k in extras)
            if isinstance(value, bool):
                return value or not extras
            raise Unsupported("additionalProperties")
        if key == "$ref":
            return self.is_valid(instance, self._ref(value))
        if key == "minimum":
            if not _is_type(instance, "number"):
                return True
            return not instance < value  # NaN compares False, as in jsonschema
        if key == "pattern":
            return not isinstance(instance, str) or self._search(value, instance)
        if key == "items":
            if "prefixItems" in schema or not isinstance(value, dict):
                raise Unsupported("items")
            return not isinstance(instance, list) or all(self.is_valid(v, value) for v in instance)
        if key == "oneOf":
            return sum(self.is_valid(instance, s) for s in value) == 1
        if key == "anyOf":
            return any(self.is_valid(instance, s) for s in value)
        if key == "not":
            return not self.is_valid(instance, value)
        if key == "enum":
            return any(_scalar_equal(each, instance) for each in value)
        if key == "const":
            return _scalar_equal(instance, value)
        if key == "minItems":
            return not isinstance(instance, list) or len(instance) >= value
        if key == "minLength":
            return not isinstance(instance, str) or len(instance) >= value
        if key == "format":
            if value != "date-time":
                raise Unsupported(f"format {value!r}")
            return _date_time(instance)
        raise Unsupported(key)  # pragma: no cover -- _SUPPORTED and the branches above agree
