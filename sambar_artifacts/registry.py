"""One registry for every kind of plug-in: finetuning methods, merge methods, policy families, suites.

A name resolves, in order, to a built-in (registered with the decorator or lazily by
``"module:attr"``), then to an installed distribution's entry point in the registry's group, and
only with an explicit ``trust_remote_code=True`` to an arbitrary ``"module:attr"`` string, since such
strings can arrive inside a downloaded bundle and importing one runs its code.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar

from .errors import RegistryError

T = TypeVar("T")


def import_object(target: str, what: str) -> Any:
    """Import ``"package.module:attr.sub"``.

    Raises:
        RegistryError: The module or attribute does not exist.
    """
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise RegistryError(f"{what} {target!r}: expected 'package.module:attribute'")
    try:
        obj: Any = importlib.import_module(module)
    except ImportError as exc:
        raise RegistryError(f"{what} {target!r}: cannot import {module!r} ({exc})") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise RegistryError(f"{what} {target!r}: {module!r} has no attribute {attr!r}") from None
    return obj


class Registry(Generic[T]):
    """Named plug-ins of one kind.

    Args:
        kind: What the entries are, for messages (``"policy family"``).
        group: The entry-point group installed packages register under
            (``"sambar_artifacts.policies"``).
        validate: Called as ``validate(name, obj)`` when an entry is registered or a plug-in
            loads; raises :class:`RegistryError` for an entry the registry must refuse.
    """

    def __init__(self, kind: str, group: str, validate: Callable[[str, T], None] | None = None):
        self.kind = kind
        self.group = group
        self.validate = validate
        self._objects: dict[str, T] = {}
        self._lazy: dict[str, str] = {}
        self._order: list[str] = []

    def register(self, name: str | None = None) -> Callable[[T], T]:
        """Decorator adding ``obj`` under ``name`` (default: its ``name`` attribute)."""

        def add(obj: T) -> T:
            key = name or getattr(obj, "name", None)
            if not isinstance(key, str) or not key:
                raise RegistryError(f"{self.kind} {obj!r}: no name to register it under")
            if key in self._objects or key in self._lazy:
                raise RegistryError(f"{self.kind} {key!r} is registered twice")
            self._check(key, obj)
            self._objects[key] = obj
            self._order.append(key)
            return obj

        return add

    def add_lazy(self, name: str, target: str) -> None:
        """Register a built-in by ``"module:attr"``, imported on first use (keeps imports cheap)."""
        if name in self._objects or name in self._lazy:
            raise RegistryError(f"{self.kind} {name!r} is registered twice")
        self._lazy[name] = target
        self._order.append(name)

    def _entry_points(self) -> dict[str, Any]:
        return {ep.name: ep for ep in entry_points(group=self.group)}

    def names(self) -> list[str]:
        """Built-in names in registration order, then installed plug-ins, sorted."""
        return self._order + sorted(set(self._entry_points()) - set(self._order))

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    def __getitem__(self, name: str) -> T:
        return self.get(name)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (name in self._objects or name in self._lazy or name in self._entry_points())

    def get(self, name: str, *, trust_remote_code: bool = False) -> T:
        """The entry registered as ``name``.

        Args:
            name: A registered name, or ``"module:attr"`` (only with ``trust_remote_code``).
            trust_remote_code: Allow importing a ``"module:attr"`` that is neither built in nor an
                installed plug-in.

        Raises:
            RegistryError: Unknown name (with a suggestion), an untrusted ``"module:attr"``, or a
                plug-in that fails to import.
        """
        if name in self._objects:
            return self._objects[name]
        if name in self._lazy:
            obj = import_object(self._lazy[name], self.kind)
            self._check(name, obj)
            del self._lazy[name]
            self._objects[name] = obj
            return obj
        eps = self._entry_points()
        if name in eps:
            try:
                obj = eps[name].load()
            except Exception as exc:  # a broken plug-in must not crash with its own traceback
                raise RegistryError(f"{self.kind} {name!r}: the installed plug-in failed to load ({type(exc).__name__}: {exc})") from None
            self._check(name, obj)
            self._objects[name] = obj
            self._order.append(name)
            return obj
        if ":" in name:
            if not trust_remote_code:
                raise RegistryError(
                    f"{self.kind} {name!r} is not a built-in or installed plug-in; importing it would run its code: "
                    "pass trust_remote_code=True (--trust-remote-code) if you trust its source"
                )
            obj = import_object(name, self.kind)
            self._check(name, obj)
            return obj
        raise RegistryError(self.unknown_message(name))

    def _check(self, name: str, obj: T) -> None:
        if self.validate is not None:
            self.validate(name, obj)

    def unknown_message(self, name: str) -> str:
        """``unknown <kind> 'x'; did you mean 'y'?`` (or the list of known names)."""
        known = self.names()
        close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        if close:
            return f"unknown {self.kind} {name!r}; did you mean {close[0]!r}?"
        return f"unknown {self.kind} {name!r}; known: {', '.join(known) or '(none)'}"


__all__ = ["Registry", "import_object"]
