"""Finetuning methods: SAMBAR and the paper's baselines, each a small class in one registry.

Add one from another package with an entry point in the group ``sambar_artifacts.methods``
(see docs/extending.md); its hyperparameters are declared with
:func:`sambar_artifacts.params.param` and become ``sambar finetune`` flags.
"""

from __future__ import annotations

from typing import Any

from ..constants import METHOD_ENTRY_POINT_GROUP
from ..params import split_known
from ..registry import Registry
from .base import COUNT_WEIGHTED_MEAN, CoTrain, Method, SFT
from .lora import LoRA
from .penalties import EWC, L2
from .retain import Retain
from .sambar import SambarExpected, SambarMethod, SambarNorm, SambarNormPost, SambarPost, SambarUniform

METHODS: Registry[type[Method]] = Registry("method", METHOD_ENTRY_POINT_GROUP)
for _cls in (SFT, L2, EWC, SambarUniform, SambarMethod, SambarNorm, SambarPost, SambarNormPost, LoRA, Retain, CoTrain, SambarExpected):
    METHODS.register()(_cls)


def get_method_class(name: str) -> type[Method]:
    """The method class registered as ``name`` (built-in or installed plug-in).

    Raises:
        RegistryError: Unknown name, with the closest known one.
    """
    cls = METHODS.get(name)
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        from ..errors import RegistryError

        raise RegistryError(f"method {name!r}: the plug-in is {cls!r}, not a Method subclass")
    return cls


def get_method(name: str, **hyperparameters: Any) -> Method:
    """Instantiate a registered method; ``None`` values mean "the method's default".

    Raises:
        RegistryError: Unknown method name.
        ParameterError: A hyperparameter the method does not declare, or one out of range.
    """
    cls = get_method_class(name)
    return cls(**split_known(name, cls.params(), hyperparameters))


def methods_markdown() -> str:
    """The methods table of docs/methods.md, from the registry and the declarations."""
    rows = ["| method | what it does | parameters (default, range) |", "| --- | --- | --- |"]
    for name in METHODS.names():
        cls = METHODS.get(name)
        ps = "; ".join(f"`--{p.flag or n.replace('_', '-')}` {p.default!r}" + (f" ({p.range_text()})" if p.range_text() else "") for n, p in cls.params().items())
        rows.append(f"| `{name}` | {cls.description} | {ps or '–'} |")
    return "\n".join(rows)


__all__ = [
    "methods_markdown",
    "COUNT_WEIGHTED_MEAN", "METHODS", "Method", "get_method", "get_method_class",
    "SFT", "L2", "EWC", "SambarExpected", "SambarMethod", "SambarUniform", "SambarNorm", "SambarPost", "SambarNormPost", "LoRA", "Retain", "CoTrain",
]
