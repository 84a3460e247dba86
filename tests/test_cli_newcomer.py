"""Issue #14, as a new user meets the CLI: one test per reported message, driven through a
pseudo-terminal at 80 columns where what the screen shows is the point."""

from __future__ import annotations

import json
import os
import pty
import re
import select
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.data import write_demos
from sambar_artifacts.finetune import TrainConfig, finetune, pretrain
from sambar_cli.main import app
from tests.factories import synthetic_demos

runner = CliRunner()
SAMBAR = str(Path(sys.executable).with_name("sambar"))
FAST = {"batch_size": 8, "fisher_batches": 2}
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")


def tty(args: list[str], cols: int = 80, timeout: float = 120, until: callable | None = None, env: dict | None = None) -> tuple[int, list[str]]:
    """Run ``sambar ARGS`` on a pseudo-terminal ``cols`` wide; return (exit status, screen lines).

    ``until()`` true sends Ctrl-C (SIGINT), as a person pressing it would. Screen lines are what
    a terminal shows: escape sequences removed, each line's last carriage-return rewrite kept.
    """
    master, slave = pty.openpty()
    import fcntl
    import struct
    import termios

    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, cols, 0, 0))
    e = {**os.environ, "COLUMNS": str(cols), "LINES": "50", "TERM": "xterm-256color", **(env or {})}
    e.pop("NO_COLOR", None)
    # SIGINT back to its default in the child: a runner started in the background (no job
    # control) ignores it, and an ignored signal stays ignored across exec.
    p = subprocess.Popen([SAMBAR, *args], stdin=slave, stdout=slave, stderr=slave, env=e, close_fds=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    os.close(slave)
    chunks, sent, deadline = [], False, time.monotonic() + timeout
    while True:
        r, _, _ = select.select([master], [], [], 0.1)
        if r:
            try:
                data = os.read(master, 65536)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        if until is not None and not sent and until():
            os.killpg(p.pid, signal.SIGINT)
            sent = True
        if p.poll() is not None and not r:
            break
        assert time.monotonic() < deadline, b"".join(chunks).decode(errors="replace")
    p.wait(timeout=30)
    os.close(master)
    text = _ANSI.sub("", b"".join(chunks).decode(errors="replace"))
    screen = [line.split("\r")[-1] if line.split("\r")[-1] else line.rstrip("\r").split("\r")[-1] for line in text.split("\n")]
    frames = [f for line in text.split("\n") for f in line.split("\r") if f.strip()]
    return p.returncode, screen + ["--- frames ---"] + frames


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("newcomer")
    pre = synthetic_demos({"reach-v3": "reach the goal position", "push-v3": "push the puck"}, episodes=2, length=10)
    write_demos(root / "reach-only", list(synthetic_demos({"reach-v3": "reach the goal position"}, episodes=2, length=10).episodes()))
    write_demos(root / "faucet", list(synthetic_demos({"faucet-open-v3": "open the faucet"}, episodes=2, length=10, seed=3).episodes()))
    write_demos(root / "door", list(synthetic_demos({"door-open-v3": "open the door"}, episodes=2, length=10, seed=4).episodes()))
    pretrain(pre, out=root / "pre", config=TrainConfig(steps=20, lr=1e-3, **FAST), policy_config={"hidden": [16]})
    return root


def _ft(world: Path, out: Path, *extra: str) -> list[str]:
    return ["finetune", str(world / "pre"), "--data", str(world / "faucet"), "--task", "faucet-open-v3", "-o", str(out),
            "--batch-size", "8", "--fisher-batches", "2", *extra]


# ---------------------------------------------------------------------------------------------
# 1. wrong data accepted silently


def test_task_name_that_is_not_the_demo_sets_task_is_refused(world, tmp_path):
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "reach-only"), "--task", "faucet-open-v3",
                            "-o", str(tmp_path / "x"), "--steps", "5"])
    assert r.exit_code == 1 and "'faucet-open-v3' is not the task of" in r.output and "reach-v3" in r.output
    assert "--allow-task-mismatch" in r.output and not (tmp_path / "x").exists()
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "faucet"), "--task", "faucet-opn-v3",
                            "-o", str(tmp_path / "x"), "--dry-run"])
    assert r.exit_code == 1 and "did you mean 'faucet-open-v3'?" in r.output
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "reach-only"), "--task", "my-reach",
                            "-o", str(tmp_path / "x"), "--dry-run", "--allow-task-mismatch", "--allow-repeat"])
    assert r.exit_code == 0, r.output


def test_pretrain_tasks_the_data_lacks_are_an_error(world, tmp_path):
    r = runner.invoke(app, ["pretrain", "--tasks", "reach-v3,door-open-v3", "--data", str(world / "reach-only"), "-o", str(tmp_path / "p"),
                            "--steps", "5", "--no-progress"])
    assert r.exit_code == 1 and "door-open-v3" in r.output and "reach-v3" in r.output, r.output
    assert not (tmp_path / "p").exists()
    # a task the one-task data lacks
    r = runner.invoke(app, ["pretrain", "--tasks", "push-v3", "--data", str(world / "faucet"), "-o", str(tmp_path / "q"),
                            "--steps", "5", "--no-progress"])
    assert r.exit_code == 1 and "push-v3" in r.output


def test_pretrain_training_flags_are_trainconfigs_with_the_pretraining_defaults(world, tmp_path):
    """`sambar pretrain` takes every TrainConfig field as `sambar finetune` does (bar --checkpoint-every:
    no resume), defaulting to the paper's pretraining setting; the bundle records what it trained with."""
    import dataclasses

    import typer.main

    from sambar_artifacts.training.config import PRETRAIN_DEFAULTS

    cmd = typer.main.get_group(app).get_command(None, "pretrain")
    opts = {o: p for p in cmd.params for o in p.opts}
    fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"checkpoint_every"}
    assert {"--" + f.replace("_", "-") for f in fields} <= set(opts) and "--checkpoint-every" not in opts
    assert {k: opts["--" + k.replace("_", "-")].default for k in PRETRAIN_DEFAULTS} == PRETRAIN_DEFAULTS
    r = runner.invoke(app, ["pretrain", "--data", str(world / "reach-only"), "-o", str(tmp_path / "p"), "--hidden", "8", "--no-progress",
                            "--steps", "4", "--batch-size", "8", "--fisher-batches", "1", "--weight-decay", "0.1", "--grad-accum", "2"])
    assert r.exit_code == 0, r.output
    params = Bundle.load(tmp_path / "p").lineage["operation"]["params"]
    assert {k: params[k] for k in ("steps", "batch_size", "fisher_batches", "weight_decay", "grad_accum", "lr")} == {
        "steps": 4, "batch_size": 8, "fisher_batches": 1, "weight_decay": 0.1, "grad_accum": 2, "lr": PRETRAIN_DEFAULTS["lr"]}
    r = runner.invoke(app, ["pretrain", "--data", str(world / "reach-only"), "-o", str(tmp_path / "q"), "--log-every", "0"])
    assert r.exit_code == 1 and "--log-every must be >= 1, got 0" in r.output and not (tmp_path / "q").exists()


# ---------------------------------------------------------------------------------------------
# 2. checks before the work


@pytest.mark.parametrize("case", ["method", "out", "repeat"])
def test_argument_errors_come_before_any_progress_bar(world, tmp_path, case):
    (tmp_path / "exists").mkdir()
    args = {
        "method": _ft(world, tmp_path / "new", "--method", "sambar-nrom", "--steps", "5"),
        "out": _ft(world, tmp_path / "exists", "--steps", "5"),
        "repeat": ["finetune", str(world / "pre"), "--data", str(world / "reach-only"), "--task", "reach-v3", "-o", str(tmp_path / "n"), "--steps", "5"],
    }[case]
    rc, screen = tty(args)
    text = "\n".join(screen)
    assert rc == 1, text
    want = {"method": "did you mean 'sambar-norm'?", "out": "already exists", "repeat": "already in the task ledger"}[case]
    assert want in text
    assert not re.search(r"\d+/5\b|-:--:--", text), text  # no bar was drawn
    errors = [line for line in screen[: screen.index("--- frames ---")] if line.startswith("error:")]
    assert len(errors) == 1


def test_max_drop_without_against_fails_before_evaluating(world):
    t0 = time.monotonic()
    r = runner.invoke(app, ["eval", str(world / "pre"), "--max-drop", "10", "--episodes", "50"])
    assert r.exit_code == 1 and "--max-drop needs --against" in r.output
    assert time.monotonic() - t0 < 5


def test_task_typo_suggests_the_closest_name_instead_of_listing_all(world):
    rc, screen = tty(["eval", str(world / "pre"), "--tasks", "faucet-opn-v3"])
    err = [line for line in screen[: screen.index("--- frames ---")] if line.startswith("error:")]
    assert rc == 1 and len(err) == 1 and "did you mean 'faucet-open-v3'?" in err[0]
    assert "assembly-v3" not in "\n".join(screen)  # not the ~50 names


# ---------------------------------------------------------------------------------------------
# 3. Ctrl-C and resume


def test_ctrl_c_prints_the_resume_command_and_a_rerun_never_overwrites_the_checkpoint(world, tmp_path):
    out = tmp_path / "ft"
    ckpt = tmp_path / "ft.ckpt"
    args = _ft(world, out, "--method", "sft", "--steps", "2000000", "--checkpoint-every", "20")
    rc, screen = tty(args, until=lambda: (ckpt / "state.json").exists())
    text = "\n".join(screen)
    assert rc == 130, text
    line = next(i for i, s in enumerate(screen) if "interrupted" in s)
    assert "resume with:" in text and f"{ckpt} is at step" in screen[line]
    cmd = next(s.strip() for s in screen if s.strip().startswith("sambar finetune"))
    assert cmd.endswith("--resume") and "--checkpoint-every 20" in cmd
    step = json.loads((ckpt / "state.json").read_text())["step"]

    # the same command again: refused, checkpoint and metrics kept
    metrics = (tmp_path / "ft.metrics.jsonl").read_text()
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "--resume" in r.output and "--restart" in r.output and f"step {step}" in r.output
    assert json.loads((ckpt / "state.json").read_text())["step"] == step
    assert (tmp_path / "ft.metrics.jsonl").read_text() == metrics

    # the printed command is exact: it passes every check and resumes from that step
    r = runner.invoke(app, [*shlex.split(cmd)[1:], "--dry-run"])
    assert r.exit_code == 0 and f"resume_from_step: {step}" in r.output, r.output

    # a mismatch names the field and both values
    r = runner.invoke(app, [*shlex.split(cmd)[1:], "--lr", "3e-4"])
    assert r.exit_code == 1 and "lr: checkpoint 0.0001, this run 0.0003" in r.output, r.output


# ---------------------------------------------------------------------------------------------
# 4. 80 columns


def test_training_bar_keeps_bar_count_and_eta_at_80_columns(world, tmp_path):
    rc, screen = tty(_ft(world, tmp_path / "ft", "--method", "sambar", "--steps", "400"))
    assert rc == 0, "\n".join(screen)
    frames = screen[screen.index("--- frames ---") + 1:]
    bars = [f for f in frames if f.startswith("finetune faucet-open-v3")]
    assert bars, frames
    for f in bars:
        assert len(f.rstrip()) <= 80, f
        assert "━" * 10 in f and re.search(r" \d+/400 ", f) and re.search(r"(\d:\d\d:\d\d|-:--:--)", f), f
    assert any("400/400" in f for f in bars)


def test_fit_line_drops_extras_before_bar_count_and_eta():
    from sambar_cli._common import fit_line

    stats = ["loss -1.38", "‖θ−z‖ 0.931", "‖u‖ 0.2", "it/s 812"]
    desc, bar, kept = fit_line("finetune faucet-open-v3 (sambar)", 500, 3000, "0:01:23", stats, 80)
    assert bar >= 10 and len(desc) + 1 + bar + len(" 500/3000 0:01:23") + sum(len(s) + 2 for s in kept) <= 80
    assert kept[:1] == ["loss -1.38"] and len(kept) < len(stats)  # extras go first
    desc, bar, kept = fit_line("finetune faucet-open-v3 (sambar)", 500, 3000, "0:01:23", stats, 40)
    assert kept == [] and bar >= 10 and desc.endswith("…")
    _, _, kept = fit_line("x", 1, 2, "0:00:01", stats, 200)
    assert kept == stats


def test_non_tty_output_logs_a_line_every_n_steps(world, tmp_path):
    r = subprocess.run([SAMBAR, *_ft(world, tmp_path / "ft", "--method", "sft", "--steps", "100")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("finetune faucet-open-v3 (sft): ")]
    assert [int(re.search(r": (\d+)/100", line).group(1)) for line in lines] == list(range(10, 101, 10))
    assert "ETA" in lines[0] and "\r" not in r.stderr and "━" not in r.stderr


# ---------------------------------------------------------------------------------------------
# 7. conventions users expect


def test_config_file_sets_every_flag_the_command_line_overrides_and_is_saved(world, tmp_path):
    cfg = tmp_path / "ft.yaml"
    cfg.write_text(yaml.safe_dump({"bundle": str(world / "pre"), "data": str(world / "faucet"), "task": "faucet-open-v3",
                                   "out": str(tmp_path / "a"), "steps": 7, "batch-size": 8, "fisher_batches": 2, "rho": 0.5, "method": "sambar"}))
    r = runner.invoke(app, ["finetune", "--config", str(cfg), "--steps", "9", "--dry-run"])
    assert r.exit_code == 0, r.output
    plan = yaml.safe_load(r.output.split("\n", 1)[1])
    assert plan["config"]["steps"] == 9 and plan["config"]["batch_size"] == 8 and plan["method"]["rho"] == 0.5
    cfg.write_text(yaml.safe_dump({"data": str(world / "faucet"), "stesp": 7}))
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--config", str(cfg)])
    assert r.exit_code == 2 and "unknown key 'stesp'; did you mean 'steps'?" in r.output
    # a real run saves the resolved options beside the bundle; they rerun it
    r = runner.invoke(app, [*_ft(world, tmp_path / "b", "--steps", "6", "--rho", "0.3"), "--no-progress"])
    assert r.exit_code == 0, r.output
    saved = yaml.safe_load((tmp_path / "b.config.yaml").read_text())
    assert saved["steps"] == 6 and saved["rho"] == 0.3 and saved["task"] == "faucet-open-v3"
    r = runner.invoke(app, ["finetune", "--config", str(tmp_path / "b.config.yaml"), "-o", str(tmp_path / "c"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert Bundle.load(tmp_path / "c").content_id == Bundle.load(tmp_path / "b").content_id


def test_quiet_and_verbose(world, tmp_path):
    rc, screen = tty([*_ft(world, tmp_path / "q", "--steps", "50"), "-q"])
    text = "\n".join(screen)
    assert rc == 0 and "━" not in text and "options in" not in text and "wrote" in text
    rc, screen = tty(["-v", *_ft(world, tmp_path / "q", "--steps", "5")])
    text = "\n".join(screen)
    assert rc == 1 and "Traceback" in text and "error:" in text


def test_completion_and_python_m():
    r = runner.invoke(app, ["--help"], terminal_width=80)
    assert "--install-completion" in r.output and "--show-completion" in r.output
    r = subprocess.run([sys.executable, "-m", "sambar_cli", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("sambar-artifacts ")


def test_finetune_dry_run_prints_the_resolved_plan_and_writes_nothing(world, tmp_path):
    r = runner.invoke(app, [*_ft(world, tmp_path / "d", "--method", "sambar")[:-4], "--dry-run"])
    assert r.exit_code == 0, r.output
    plan = yaml.safe_load(r.output.split("\n", 1)[1])
    assert plan["method"] == {"name": "sambar", "rho": 0.02, "eps": 1e-08, **{k: v for k, v in plan["method"].items() if k not in ("name", "rho", "eps")}}
    assert plan["result_tasks"] == "2 + 1" and plan["config"]["steps"] == 3000
    assert list(tmp_path.iterdir()) == []
    # Under a strategy too: the checks run (no torchrun environment is needed for a dry run).
    r = runner.invoke(app, [*_ft(world, tmp_path / "d"), "--dry-run", "--strategy", "ddp"])
    assert r.exit_code == 0, r.output
    assert yaml.safe_load(r.output.split("\n", 1)[1])["strategy"] == "ddp"
    r = runner.invoke(app, [*_ft(world, tmp_path / "d", "--method", "sambar-xf"), "--dry-run", "--strategy", "ddp"])
    assert r.exit_code == 1 and "only averages importances of one estimator" in r.output, r.output
    assert list(tmp_path.iterdir()) == []


def test_log_to_an_uninstalled_backend_is_a_clear_error_before_work(world, tmp_path):
    import importlib.util

    if importlib.util.find_spec("tensorboard") is not None:
        pytest.skip("tensorboard is installed here")
    r = runner.invoke(app, [*_ft(world, tmp_path / "t", "--steps", "5"), "--log-to", "tensorboard"])
    assert r.exit_code == 1 and "--log-to tensorboard: the tensorboard package is not installed (pip install tensorboard)" in r.output
    r = runner.invoke(app, [*_ft(world, tmp_path / "t", "--steps", "5"), "--log-to", "mlflow"])
    assert r.exit_code == 1 and "'mlflow' is not one of tensorboard, wandb" in r.output
    assert not (tmp_path / "t").exists()


@pytest.fixture(scope="module")
def two_children(world):
    cfg = TrainConfig(steps=5, **FAST)
    finetune(world / "pre", world / "faucet", task="faucet-open-v3", method="sambar", config=cfg, out=world / "kids" / "a")
    finetune(world / "pre", world / "door", task="door-open-v3", method="sambar", config=cfg, out=world / "kids" / "b")
    return world / "kids"


def test_merge_dry_run_and_the_ancestor_found_by_path(world, two_children, tmp_path):
    a, b = str(two_children / "a"), str(two_children / "b")
    r = runner.invoke(app, ["merge", a, b, "-m", "fisher", "-o", str(tmp_path / "m")])
    assert r.exit_code == 1 and "share the ancestor" in r.output
    # the ancestor is not beside the inputs; copy it there to be found
    import shutil

    shutil.copytree(world / "pre", two_children / "pretrained")
    r = runner.invoke(app, ["merge", a, b, "-m", "fisher", "-o", str(tmp_path / "m")])
    assert r.exit_code == 1 and f"pass --ancestor {two_children / 'pretrained'}" in r.output, r.output
    r = runner.invoke(app, ["merge", a, b, "-m", "fisher", "--ancestor", str(world / "pre"), "-o", str(tmp_path / "m"), "--dry-run"])
    assert r.exit_code == 0 and "dry run" in r.output and "m = 2 pretraining, n = 2 finetuned" in r.output, r.output
    assert "Ω̄ = (+3·Ω̄[" in r.output and "−2·Ω̄[" in r.output
    assert not (tmp_path / "m").exists()


# ---------------------------------------------------------------------------------------------
# 8-10. plots, one default ρ, verify lists everything


def test_eval_plot_legend_covers_no_bar_and_parent_is_beside_the_child():
    from matplotlib.patches import Rectangle

    from sambar_artifacts.evaluate import task_success_figure

    child = {"per_task": {"reach-v3": {"sr": 0.9, "ci": 0.2}, "push-v3": {"sr": 1.0, "ci": 0.0}, "faucet-open-v3": {"sr": 1.0, "ci": 0.1}},
             "finetune_tasks": ["faucet-open-v3"]}
    parent = {"per_task": {"reach-v3": {"sr": 1.0, "ci": 0.0}, "push-v3": {"sr": 0.95, "ci": 0.3}}}
    fig = task_success_figure(child, title="t", parent=parent, parent_label="pre")
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    ax = fig.axes[0]
    bars = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(bars) == 5  # 3 child bars + 2 parent bars (faucet is new)
    legend = ax.get_legend().get_window_extent(r)
    for b in bars:
        assert not legend.overlaps(b.get_window_extent(r))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["pre", "pretrain", "finetune"]
    # the error bars stay inside 0..100 %
    for line in ax.lines:
        ys = line.get_ydata()
        assert all(0 <= y <= 100 for y in ys)
    for coll in ax.collections:
        for seg in coll.get_segments():
            assert all(0 - 1e-9 <= y <= 100 + 1e-9 for _, y in seg)


def test_quickstart_summary_error_bars_are_clipped(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from sambar_artifacts.experiments import quickstart as qs

    figs = []
    real = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: (figs.append(self), real(self, *a, **k))[1])
    m = {"mean": 0.95, "ci": 0.3}
    low = {"mean": 0.05, "ci": 0.3}
    qs._plot({"results": {"pretrained": {"pretrain_sr": m, "finetune_sr": low, "weighted_avg_sr": m},
                          "sambar": {"pretrain_sr": m, "finetune_sr": m, "weighted_avg_sr": low}}}, tmp_path / "s.png", "faucet-open-v3")
    ax = figs[0].axes[0]
    ys = [y for coll in ax.collections for seg in coll.get_segments() for _, y in seg]
    assert ys and min(ys) >= -1e-9 and max(ys) <= 100 + 1e-9


def test_quickstart_uses_the_declared_rho():
    from sambar_artifacts.methods import METHODS
    from sambar_artifacts.experiments.quickstart import QuickstartConfig

    assert QuickstartConfig().rho == METHODS.get("sambar").params()["rho"].default == 0.02
    assert QuickstartConfig().rho_max == 1.0 and "rho_max" in METHODS.get("sambar-ramp").params()  # selected on A (protocol, sixth note)


def test_verify_lists_every_problem_in_one_run(world, tmp_path):
    import shutil

    b = tmp_path / "b"
    shutil.copytree(world / "pre", b)
    (b / "README.md").unlink()
    m = json.loads((b / "sambar.json").read_text())
    weights = next(f["path"] for f in m["files"] if f["path"].endswith(".safetensors"))
    data = bytearray((b / weights).read_bytes())
    data[-1] ^= 0xFF  # same size, other sha256
    (b / weights).write_bytes(bytes(data))
    (b / "notes.txt").write_text("left here")
    r = runner.invoke(app, ["verify", str(b), "--json"])
    assert r.exit_code == 1
    problems = json.loads(r.output)["problems"]
    text = "\n".join(problems)
    assert "README.md" in text and weights in text and "sha256" in text and "notes.txt" in text, problems
    r = runner.invoke(app, ["verify", str(b)], terminal_width=80)
    assert r.exit_code == 1 and f"{len(problems)} problem(s)" in r.output
