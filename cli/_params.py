"""CLI flags generated from declared hyperparameters (sambar_artifacts.params), one source for all.

``@method_options(sources)`` replaces a command's ``method_params`` argument by one ``--NAME``
option per hyperparameter that the methods in ``sources`` declare, plus ``--param KEY=VALUE`` for
plug-ins' own parameters, and hands the command the given values as one dict.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Optional

import typer

from sambar_artifacts.params import Param, parse_assignments

_PREFIX = "param_"


def _default_text(p: Param) -> str:
    return f"{p.default:g}" if isinstance(p.default, float) else str(p.default)


def collect(sources: Mapping[str, Mapping[str, Param]]) -> dict[str, tuple[Param, dict[str, Param]]]:
    """Hyperparameter name → (its first declaration, owner → declaration), in declaration order."""
    out: dict[str, tuple[Param, dict[str, Param]]] = {}
    for owner, params in sources.items():
        for name, p in params.items():
            out.setdefault(name, (p, {}))[1][owner] = p
    return out


def _help(name: str, first: Param, owners: dict[str, Param]) -> str:
    # One line in an 80-column help: who takes it and its default; `sambar methods` says the rest.
    defaults = {_default_text(p) for p in owners.values()}
    default = f"default {defaults.pop()}" if len(defaults) == 1 else "default " + ", ".join(f"{o} {_default_text(p)}" for o, p in owners.items())
    short = first.help.split(" (")[0].split("; ")[0]
    per_input = "; or one per input: 0.7,0.3" if first.per_input else ""
    return f"{short} ({default}{per_input})."


def method_options(sources: Callable[[], Mapping[str, Mapping[str, Param]]], target: str = "method_params") -> Callable:
    """Decorator: generate the hyperparameter options of a command from ``sources()``."""

    def deco(fn: Callable) -> Callable:
        sig = inspect.signature(fn, eval_str=True)
        declared = collect(sources())
        extra: list[inspect.Parameter] = []
        for name, (first, owners) in declared.items():
            # Per-input values arrive as "0.7,0.3" and are split by the command.
            typ = str if first.choices or first.per_input or isinstance(first.default, str) else type(first.default)
            flag = "--" + (first.flag or name.replace("_", "-"))
            option = typer.Option(flag, help=_help(name, first, owners), show_default=False, rich_help_panel="Method parameters")
            extra.append(inspect.Parameter(_PREFIX + name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[Optional[typ], option]))
        extra.append(inspect.Parameter(
            _PREFIX + "_assignments", inspect.Parameter.KEYWORD_ONLY, default=None,
            annotation=Annotated[Optional[list[str]], typer.Option("--param", help="A plug-in method's KEY=VALUE (repeatable).", show_default=False, rich_help_panel="Method parameters")],
        ))
        kept = [p for p in sig.parameters.values() if p.name != target]

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            given = {name: kwargs.pop(_PREFIX + name, None) for name in declared}
            given = {k: v for k, v in given.items() if v is not None}
            given.update(parse_assignments(kwargs.pop(_PREFIX + "_assignments", None) or []))
            kwargs[target] = given
            return fn(*args, **kwargs)

        params = sorted([*kept, *extra], key=lambda p: p.kind)
        wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return deco


def finetuning_sources() -> dict[str, dict[str, Param]]:
    """The registered finetuning methods' declared hyperparameters."""
    from sambar_artifacts.methods import METHODS

    return {name: METHODS.get(name).params() for name in METHODS.names()}


def merge_sources() -> dict[str, dict[str, Param]]:
    """The registered merge methods' declared parameters."""
    from sambar_artifacts.merge.methods import METHODS

    return {name: METHODS.get(name).params for name in METHODS.names()}
