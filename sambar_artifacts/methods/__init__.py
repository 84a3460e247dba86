"""Finetuning methods: SAMBAR and the paper's baselines, each a small class in one registry.

Add one from another package with an entry point in the group ``sambar_artifacts.methods``
(see docs/extending.md); its hyperparameters are declared with
:func:`sambar_artifacts.params.param` and become ``sambar finetune`` flags.
"""

from __future__ import annotations

from typing import Any

from ..constants import METHOD_ENTRY_POINT_GROUP
from ..params import markdown_grid, markdown_params, split_known
from ..registry import Registry
from .base import COUNT_WEIGHTED_MEAN, CoTrain, Method, SFT
from .lora import LoRA
from .penalties import EWC, L2
from .retain import Retain
from .sambar import SambarExpected, SambarMethod, SambarNorm, SambarNormPost, SambarPost, SambarRamp, SambarUniform
from .srw import SimpleRecipe

# `sambar finetune`'s own flags besides the training ones: a method parameter may not take one.
STAGE_FLAGS = frozenset({
    "--data", "--task", "--out", "--config", "--instruction", "--method", "--replay", "--resume", "--restart", "--allow-repeat",
    "--allow-task-mismatch", "--overwrite", "--dry-run", "--log-to", "--progress", "--strategy", "--trust-remote-code", "--param",
    "--verbose", "--quiet", "--help",
})


def reserved_flags() -> dict[str, str]:
    """Flag → what owns it, for every ``sambar finetune`` flag a method parameter must not reuse."""
    from ..params import declared
    from ..training.config import TrainConfig

    out = {f: "sambar finetune" for f in STAGE_FLAGS}
    out.update({p.flag_for(n): f"TrainConfig.{n}" for n, p in declared(TrainConfig).items()})
    return out


def check_method_params(name: str, cls: Any) -> None:
    """Refuse a method whose parameter would take a flag of the stage or the training config (two ``--seed`` options)."""
    from ..errors import RegistryError

    params = cls.params() if isinstance(cls, type) and issubclass(cls, Method) else {}
    reserved = reserved_flags()
    for pname, p in params.items():
        flag = p.flag_for(pname)
        if flag in reserved:
            raise RegistryError(f"method {name!r}: parameter {pname!r} would take the flag {flag} of {reserved[flag]}; "
                                f"declare it with another flag (param(..., flag='{name}-{pname.replace('_', '-')}'))")


METHODS: Registry[type[Method]] = Registry("method", METHOD_ENTRY_POINT_GROUP, validate=check_method_params)
for _cls in (SFT, L2, EWC, SambarUniform, SambarMethod, SambarNorm, SambarPost, SambarNormPost, LoRA, Retain, CoTrain, SambarExpected, SimpleRecipe, SambarRamp):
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


def training_markdown() -> str:
    """The training-settings table of docs/methods.md, from :class:`~sambar_artifacts.training.config.TrainConfig`'s declarations."""
    from ..params import declared, markdown_table
    from ..training.config import TrainConfig

    return markdown_table(declared(TrainConfig))


def methods_markdown() -> str:
    """The methods table of docs/methods.md, from the registry and the declarations."""
    rows = ((f"`{name}`", cls.description, markdown_params(cls.params())) for name, cls in ((n, METHODS.get(n)) for n in METHODS.names()))
    return markdown_grid(("method", "what it does", "parameters (default, range)"), rows)


__all__ = [
    "methods_markdown", "training_markdown", "check_method_params", "reserved_flags",
    "COUNT_WEIGHTED_MEAN", "METHODS", "Method", "get_method", "get_method_class",
    "SFT", "L2", "EWC", "SambarExpected", "SambarMethod", "SambarUniform", "SambarNorm", "SambarPost", "SambarNormPost", "LoRA", "Retain", "CoTrain", "SimpleRecipe",
]
