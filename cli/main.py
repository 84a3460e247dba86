"""The `sambar` command: a thin Typer layer over the sambar_artifacts library."""

from __future__ import annotations

from typing import Annotated

import typer

from sambar_artifacts import __version__

from . import bench, bundles, hub, lerobot, merge, sim, training

app = typer.Typer(
    name="sambar",
    help="Continual finetuning of robot policies without forgetting: SAMBAR bundles, training, evaluation, Hub.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _module in (bundles, training, sim, merge, hub, lerobot):
    for _cmd in _module.app.registered_commands:
        app.registered_commands.append(_cmd)
app.add_typer(sim.demos_app, name="demos")
app.add_typer(bench.bench_app, name="bench")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"sambar-artifacts {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version and exit.")] = False,
) -> None:
    """SAMBAR: learn new tasks from a few demonstrations without forgetting the old ones."""


if __name__ == "__main__":  # pragma: no cover
    app()
