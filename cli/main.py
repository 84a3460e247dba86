"""The `sambar` command: a thin Typer layer over the sambar_artifacts library.

Command modules are imported only when their command runs: `sambar --help` and `--version`
import neither torch nor the simulators. The table below is the one place that lists the
commands; tests/test_cli_main.py checks it against what each module registers.
"""

from __future__ import annotations

import importlib
from typing import Annotated, Any

import typer
from typer._click import Command, Context  # typer vendors its own click
from typer._click.exceptions import UsageError
from typer.core import TyperCommand, TyperGroup

from sambar_artifacts import __version__

from ._coercion import light_command, lighten

# name -> (module, Typer attribute, short help). The short help is what `sambar --help` lists.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "init": ("bundles", "app", "Turn a safetensors checkpoint (+ importance, + task list) into a bundle."),
    "inspect": ("bundles", "app", "Summarize a bundle: policy, tasks and counts, importance, sizes, lineage."),
    "verify": ("bundles", "app", "Check every file, hash and invariant of a bundle; exit 1 with a report if anything is wrong."),
    "methods": ("training", "app", "List the finetuning methods, what each does, and its parameters with defaults and ranges."),
    "fisher": ("training", "app", "Compute the importance Ω (diagonal empirical Fisher) of a demo set for a bundle's policy."),
    "finetune": ("training", "app", "Learn one new task into a bundle: new θ*, Ω̄ by eq. (11), task appended."),
    "pretrain": ("sim", "app", "Multi-task BC of the built-in policy on m tasks, then Ω̄₀ = the mean per-task importance."),
    "eval": ("sim", "app", "Per-task success rates, Pretrain / Finetune / Weighted Avg SR (mean ± 95% CI over seeds); optional retention gate."),
    "quickstart": ("sim", "app", "The main job: demos → pretrain with Ω̄₀ → finetune a new task with sft, sambar, sambar-ramp and cotrain (replay, the ceiling) → evaluate → compare."),
    "demos": ("sim", "demos_app", "Make demonstration sets."),
    "merge": ("merge", "app", "Merge bundles: weights by METHOD, Ω̄ and task counts exactly (a shared ancestor's tasks counted once)."),
    "push": ("hub", "app", "Verify a bundle and push it to ORG/NAME as one commit (unchanged files are not re-uploaded)."),
    "pull": ("hub", "app", "Download a bundle, verify every file's size and sha256, and write it to DIR."),
    "bench": ("bench", "bench_app", "Reproduce the paper's single-task and sequential tables (resumable)."),
    "export": ("lerobot", "app", "Write a bundle's policy as a LeRobot folder that `from_pretrained` and `lerobot-train` load."),
    "import-lerobot-checkpoint": ("lerobot", "app", "Turn the checkpoint of `lerobot-train --optimizer.type=sambar` into the child bundle (Ω̄ by eq. 11)."),
}
# Typer attributes that are command groups of their own (`sambar demos generate`).
_GROUP_ATTRS = {"demos_app", "bench_app"}


_METAVARS = {"path": "PATH", "int": "N", "float": "NUMBER", "str": "TEXT"}


def tidy_help(cmd: Any) -> Any:
    """Plain, compact help at 80 columns: click's layout, PATH/N/TEXT metavars, BUNDLE arguments.

    Typer's boxed layout spends half of an 80-column screen on empty columns and ``<bool>``.
    """
    cmd.rich_markup_mode = None
    light_command(cmd)  # not help: coercion without pydantic (cli/_coercion.py), here because every command passes here
    for sub in getattr(cmd, "commands", {}).values():
        tidy_help(sub)
    for p in getattr(cmd, "params", []):
        if p.param_type_name == "argument":
            _plain_argument(p)
            continue
        if getattr(p, "is_flag", False) and p.default is False:
            # A switch that is off by default is one flag (--overwrite), not --overwrite/--no-overwrite.
            p.secondary_opts = []
            p.show_default = False
        if getattr(p, "count", False):
            p.show_default = False
        if p.metavar is not None:
            continue
        if not getattr(p, "is_flag", False) and not getattr(p, "count", False):
            raw = p.display_type(None).strip("<>").lower()
            inner = raw[5:-1] if raw.startswith("list[") else raw
            if inner in _METAVARS:
                p.metavar = _METAVARS[inner]
    return cmd


def _plain_argument(p: Any) -> None:
    name = p.metavar or p.name.upper()
    p.metavar = name
    dots = "..." if p.nargs != 1 else ""
    p.display_type_rich = lambda ctx=None: None  # the help says what it is; no <path> after the name
    p._usage_display_name = lambda: f"{name}{dots}" if p.required else f"[{name}]{dots}"


class _Listed(TyperCommand):
    """What `--help` shows for a command without importing its module."""

    def __init__(self, name: str, short_help: str):
        super().__init__(name, short_help=short_help, help=short_help)


class LazyGroup(TyperGroup):
    """A group whose commands are imported on first use (see :data:`COMMANDS`)."""

    _listing = False

    def get_params(self, ctx: Context) -> list[Any]:
        return lighten(super().get_params(ctx))  # --verbose, --help, ...: coerced without pydantic (cli/_coercion.py)

    def list_commands(self, ctx: Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: Context, name: str) -> Command | None:
        if name not in COMMANDS:
            return None
        module, attr, short = COMMANDS[name]
        if self._listing:
            return _Listed(name, short)
        app = getattr(importlib.import_module(f"{__package__}.{module}"), attr)
        if attr in _GROUP_ATTRS:
            group = typer.main.get_group(app)
            group.name = name
            return tidy_help(group)
        cmd = typer.main.get_group(app).get_command(ctx, name)
        return tidy_help(cmd) if cmd is not None else None

    def format_help(self, ctx: Context, formatter: Any) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False

    def resolve_command(self, ctx: Context, args: list[str]) -> Any:
        name = args[0] if args else ""
        if name and name not in COMMANDS and not name.startswith("-"):
            import difflib

            close = difflib.get_close_matches(name, list(COMMANDS), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise UsageError(f"no such command {name!r}{hint}", ctx)
        return super().resolve_command(ctx, args)


app = typer.Typer(
    name="sambar",
    cls=LazyGroup,
    help="Continual finetuning of robot policies without forgetting: SAMBAR bundles, training, evaluation, Hub.",
    no_args_is_help=True,
    rich_markup_mode=None,  # click's compact layout (see tidy_help)
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"sambar-artifacts {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version and exit.")] = False,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="More detail (tracebacks on errors); also per command.")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only results and errors; also per command.")] = False,
) -> None:
    """SAMBAR: learn new tasks from a few demonstrations without forgetting the old ones."""
    from ._common import state

    state.verbosity = -1 if quiet else verbose


def main() -> None:
    """Entry point of the `sambar` script and `python -m sambar_cli`."""
    app(prog_name="sambar")


if __name__ == "__main__":  # pragma: no cover
    main()
