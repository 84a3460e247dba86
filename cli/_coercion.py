"""Typer's coercion of the plain parameters, without pydantic.

Typer (0.2x) coerces every parameter of the command being run through a pydantic
``TypeAdapter`` built on first use, so any command imports pydantic and builds adapters: about a
third of `sambar inspect`'s start-up. For the annotations whose adapter is a pass-through (a
``Path`` without path options beyond typer's checks, and ``int``/``float``/``str``/``bool``
values that already have their type) the result is computed here the way typer's adapter
computes it; every other value or annotation goes to typer's own coercion, built when first
needed. With a typer that lacks these internals (older ones coerce through click) nothing is
changed. tests/test_cli_main.py checks these results against typer's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    from typer._coercion import RuntimeParam, TypeDescriptor, build_runtime_param
    from typer._param_types import coerce_cli_path
except ImportError:  # a typer without adapters: its coercion does not import pydantic
    RuntimeParam = None  # type: ignore[assignment,misc]

_SCALARS = (int, float, str, bool)


def _plain(descriptor: Any) -> bool:
    """Whether typer's adapter for this parameter is a pass-through we can reproduce exactly."""
    info = descriptor.parameter_info
    if getattr(info, "parser", None) is not None or getattr(info, "click_type", None) is not None or descriptor.file_annotation is not None:
        return False
    ann = descriptor.validation_annotation
    if ann is Path:
        return info.path_type is None
    return ann in _SCALARS and info.min is None and info.max is None and not info.clamp


if RuntimeParam is not None:

    @dataclass(frozen=True)
    class LightParam(RuntimeParam):  # type: ignore[misc,valid-type]
        """Typer's result for the values :func:`_plain` vouches for; typer's coercion for the rest."""

        descriptor: Any = None
        _full: list = field(default_factory=list, compare=False, repr=False)

        def _coerce_value(self, value: Any, param: Any, ctx: Any) -> Any:
            ann = self.descriptor.validation_annotation
            if ann is Path:
                if isinstance(value, Path):  # typer's adapter: coerce_cli_path with path_type Path
                    return coerce_cli_path(value, self.parameter_info, path_type=Path, param=param, ctx=ctx)
                if isinstance(value, str) and str(Path(value)) == value:
                    # pydantic's str -> Path is Path(str); typer then checks that Path and names the
                    # string in its messages: the same text here, as Path(value) prints as value.
                    return coerce_cli_path(Path(value), self.parameter_info, path_type=Path, param=param, ctx=ctx)
            elif type(value) is ann:  # an int for int, a str for str...: the adapter returns it as it is
                return value
            if not self._full:
                self._full.append(build_runtime_param(self.descriptor))
            return self._full[0]._coerce_value(value, param=param, ctx=ctx)


def lighten(params: list[Any]) -> list[Any]:
    """Give each plain typer parameter a :class:`LightParam` before it is first coerced; returns ``params``."""
    if RuntimeParam is None:
        return params
    for p in params:
        d = getattr(p, "type_descriptor", None)
        if isinstance(d, TypeDescriptor) and getattr(p, "_runtime_param", "absent") is None and _plain(d):
            p._runtime_param = LightParam(parameter_info=d.parameter_info, annotation=d.annotation, descriptor=d)
    return params


def light_command(cmd: Any) -> None:
    """Lighten every parameter ``cmd`` parses, the ``--help`` option click adds at parse time included."""
    get_params = cmd.get_params
    cmd.get_params = lambda ctx: lighten(get_params(ctx))
