"""Walk every command's options (built through the COMMANDS table, as `sambar` builds them) and
enforce docs/cli.md: one convention per concept, help that fits one 80-column screen."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from sambar_cli.main import COMMANDS, LazyGroup, app

runner = CliRunner()
READ_COMMANDS = {"inspect", "verify", "methods", "eval"}
LONG_COMMANDS = {"fisher", "finetune", "pretrain", "eval", "quickstart", "demos generate", "merge", "bench sequential", "bench single"}
CONFIG_COMMANDS = {"finetune", "pretrain", "bench sequential", "bench single"}
MAX_HELP_LINES = 64


def _commands() -> dict[str, object]:
    import typer.main

    group = typer.main.get_group(app)
    assert isinstance(group, LazyGroup)
    out = {}
    for name in COMMANDS:
        cmd = group.get_command(None, name)
        subs = getattr(cmd, "commands", None)
        if subs:
            for sub_name, sub in subs.items():
                out[f"{name} {sub_name}"] = sub
        else:
            out[name] = cmd
    return out


COMMANDS_BUILT = _commands()


def _opts(cmd) -> dict[str, object]:
    return {o: p for p in cmd.params if p.param_type_name == "option" for o in [*p.opts, *p.secondary_opts]}


def test_every_command_is_walked():
    assert {"init", "finetune", "merge", "push", "demos generate", "bench single"} <= set(COMMANDS_BUILT)


@pytest.mark.parametrize("name", sorted(COMMANDS_BUILT))
def test_option_conventions(name):
    cmd = COMMANDS_BUILT[name]
    opts = _opts(cmd)
    # -m is --method and nothing else; -o is --out; -c is --config; -v/-q everywhere
    for short, long in (("-m", "--method"), ("-o", "--out"), ("-c", "--config"), ("-v", "--verbose"), ("-q", "--quiet")):
        if short in opts:
            assert long in opts[short].opts, f"{name}: {short} is not {long}"
    if "--out" in opts:
        assert "-o" in opts["--out"].opts, f"{name}: --out without -o"
    assert "-v" in opts and "-q" in opts, f"{name}: no -v/-q"
    # --task is one task; --tasks a comma-separated list (or sets like mt10)
    if "--task" in opts and "--tasks" not in opts:
        assert not opts["--task"].multiple, f"{name}: --task takes one task; a list is --tasks"
    # --seeds is a count (0..N-1) everywhere
    if "--seeds" in opts:
        assert opts["--seeds"].display_type(None) == "<int>", f"{name}: --seeds is a count"
    # success-rate thresholds are percentages like --max-drop: documented in the help
    for o in ("--min-pretrain-sr", "--min-finetune-sr", "--max-drop"):
        if o in opts:
            assert "percent" in opts[o].help or "(%)" in opts[o].help, f"{name}: {o} must say it is in percent"
    # switches that are off by default are one flag; --progress/--no-progress is the pair
    for p in cmd.params:
        if getattr(p, "is_flag", False) and p.default is False and p.name != "progress":
            assert not p.secondary_opts, f"{name}: {p.opts[0]} has a --no- form"
    if name in READ_COMMANDS:
        assert "--json" in opts, f"{name}: read commands print --json"
    if name in LONG_COMMANDS:
        assert "--progress" in opts and "--no-progress" in opts, f"{name}: long work has --progress/--no-progress"
    if name in CONFIG_COMMANDS:
        assert "--config" in opts, f"{name}: no --config FILE"
    if name in ("finetune", "merge"):
        assert "--dry-run" in opts


@pytest.mark.parametrize("name", sorted(COMMANDS_BUILT))
def test_help_is_one_screen_with_examples_and_no_internals(name):
    r = runner.invoke(app, [*name.split(), "--help"], terminal_width=80)
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert len(lines) <= MAX_HELP_LINES, f"{name}: {len(lines)} lines"
    assert all(len(line) <= 80 for line in lines), [line for line in lines if len(line) > 80]
    assert "Examples:" in r.output and re.search(r"^\s+\$ sambar ", r.output, re.M), f"{name}: no example"
    for noise in ("<list[", "<bool>", "<path>", "<str>", "<int>", "<float>", "[default: 5368709120]", "[bold]"):
        assert noise not in r.output, f"{name}: {noise!r} in help"
    assert "{" not in lines[0], f"{name}: usage {lines[0]!r}"


def test_root_help_fits_and_lists_commands():
    r = runner.invoke(app, ["--help"], terminal_width=80)
    assert r.exit_code == 0 and all(len(line) <= 80 for line in r.output.splitlines())
    assert "╭" not in r.output and "<bool>" not in r.output
    for name in COMMANDS:
        assert f"  {name} " in r.output


def test_fraction_for_a_percentage_is_refused_with_the_fix(tmp_path):
    r = runner.invoke(app, ["eval", str(tmp_path), "--min-finetune-sr", "0.8"])
    assert r.exit_code == 1 and "success rates are in percent (0–100), as --max-drop and the tables; did you mean 80?" in r.output
    r = runner.invoke(app, ["eval", str(tmp_path), "--min-pretrain-sr", "150"])
    assert r.exit_code == 1 and "--min-pretrain-sr: a success rate in percent (0–100), got 150" in r.output


def test_push_has_no_short_m():
    r = runner.invoke(app, ["push", "b", "org/name", "-m", "msg"])
    assert r.exit_code == 2 and "-m" in r.output
