"""The `sambar` entry: lazily imported commands, the command table, start-up without torch."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.testing import CliRunner

from sambar_cli.main import COMMANDS, app

runner = CliRunner()


def _registered() -> dict[str, str]:
    """Every command the command modules register -> its docstring's first line."""
    out: dict[str, str] = {}
    for module, attr, _ in COMMANDS.values():
        typer_app = getattr(importlib.import_module(f"sambar_cli.{module}"), attr)
        if typer_app.info.help and attr != "app":
            name = next(n for n, (m, a, _) in COMMANDS.items() if (m, a) == (module, attr))
            out[name] = typer_app.info.help
            continue
        for c in typer_app.registered_commands:
            out[c.name] = (c.callback.__doc__ or "").strip().splitlines()[0]
    return out


def test_command_table_matches_what_the_modules_register():
    registered = _registered()
    assert set(registered) == set(COMMANDS), "add new commands to sambar_cli.main.COMMANDS"
    for name, (_, _, short) in COMMANDS.items():
        assert short == registered[name], f"{name}: short help differs from its docstring"


def test_help_lists_every_command_and_version_works():
    r = runner.invoke(app, ["--help"], terminal_width=200)
    assert r.exit_code == 0
    for name in COMMANDS:
        assert f" {name} " in r.output
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("sambar-artifacts ")


def test_typo_suggests_the_command():
    r = runner.invoke(app, ["merg"])
    assert r.exit_code == 2 and "did you mean 'merge'" in r.output


def test_version_and_help_do_not_import_torch():
    code = (
        "import sys\nfrom sambar_cli.main import app\n"
        "for args in (['--version'], ['--help']):\n"
        "    try:\n        app(args, prog_name='sambar')\n    except SystemExit:\n        pass\n"
        "print('TORCH', 'torch' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "TORCH False" in r.stdout, r.stdout + r.stderr


def test_library_errors_name_python_arguments_and_the_cli_says_flags():
    import inspect

    from sambar_cli._common import option_flags, with_flags

    def cmd(data: Annotated[str, typer.Option("--data")], allow_repeat: Annotated[bool, typer.Option("--allow-repeat")] = False,
            out: Annotated[str, typer.Option("--out", "-o")] = "", replay: Annotated[str, typer.Option()] = "") -> None: ...

    flags = option_flags(inspect.signature(cmd, eval_str=True))
    assert flags == {"data": "--data", "allow_repeat": "--allow-repeat", "out": "--out", "replay": "--replay"}
    assert with_flags("task 'a' is in the ledger (pass allow_repeat=True to learn it again)", flags) == "task 'a' is in the ledger (pass --allow-repeat to learn it again)"
    assert with_flags("method: cotrain needs replay=DEMOS (old demos)", flags) == "method: cotrain needs --replay DEMOS (old demos)"
    assert with_flags("out: exists", flags) == "--out: exists"
    assert with_flags("x.y=True and other=True stay", flags) == "x.y=True and other=True stay"  # not this command's arguments


def test_inspect_does_not_import_torch(saved_bundle, tmp_path):
    """`sambar inspect` reads headers and the manifest only: loading a bundle no longer maps its
    files through safe_open(framework="pt"), which imported torch (80 % of inspect's start-up)."""
    code = (
        "import sys\nfrom sambar_cli.main import app\n"
        "try:\n    app(['inspect', sys.argv[1]], prog_name='sambar')\nexcept SystemExit as e:\n    print('RC', e.code)\n"
        "print('TORCH', 'torch' in sys.modules)\n"
        "print('HEAVY', sorted(m for m in ('pydantic', 'jsonschema') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "bundle")], capture_output=True, text=True, timeout=300)
    assert "RC 0" in r.stdout and "TORCH False" in r.stdout, r.stdout + r.stderr
    # typer's pydantic adapters (cli/_coercion.py) and jsonschema (sambar_artifacts/_fastschema.py)
    # were the two largest shares of what remained of inspect's start-up.
    assert "HEAVY []" in r.stdout, r.stdout + r.stderr


def test_light_coercion_gives_typers_results(tmp_path):
    """cli/_coercion.py's LightParam against typer's own (pydantic) coercion: the same values, the same errors."""
    import typer._coercion as tc
    from typer._click import Context
    from typer._click.exceptions import BadParameter

    from sambar_cli._coercion import LightParam, _plain

    (tmp_path / "file").write_text("x")
    (tmp_path / "dir").mkdir()
    app = typer.Typer()

    @app.command()
    def cmd(a: Path, b: Annotated[Path, typer.Option(exists=True)] = Path("."), c: Annotated[Path, typer.Option(file_okay=False)] = Path("."),
            d: Annotated[Path, typer.Option(dir_okay=False, resolve_path=True)] = Path("."),
            e: Annotated[Path, typer.Option(allow_dash=True, exists=True)] = Path("."), n: int = 0, x: float = 0.0, s: str = "",
            f: bool = False, m: Annotated[int, typer.Option(min=1)] = 1, o: Optional[Path] = None) -> None: ...

    command = typer.main.get_command(app)
    ctx = Context(command)
    values = ["x", "./x", "", "a//b", "-", str(tmp_path / "file"), str(tmp_path / "dir"), str(tmp_path / "none"), "./" + str(tmp_path / "file"),
              Path("x"), tmp_path / "file", tmp_path / "dir", b"x", 0, 5, -3, "5", "1.5", 5.0, 1.5, True, False, "true", "no", None]
    plain = set()
    for param in command.params:
        d = param.type_descriptor
        if not _plain(d):
            assert param.name in ("m", "o"), param.name  # a range, an Optional: typer's coercion only
            continue
        plain.add(param.name)
        light = LightParam(parameter_info=d.parameter_info, annotation=d.annotation, descriptor=d)
        full = tc.build_runtime_param(d)
        for v in values:
            results = []
            for runtime in (light, full):
                try:
                    out = runtime.coerce(v, param=param, ctx=ctx)
                    results.append(("ok", type(out), out))
                except BadParameter as exc:
                    results.append(("error", exc.format_message()))
            assert results[0] == results[1], (param.name, v, results)
    assert set("abcdenxsf") <= plain  # (and typer's completion flags)
