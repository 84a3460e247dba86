"""`sambar init / inspect / verify` through the real Typer app and the installed console script."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from sambar_cli.main import app

from .factories import tiny_importance, tiny_state_dict

runner = CliRunner()


def _ckpt(tmp_path: Path) -> tuple[Path, Path]:
    sd = tiny_state_dict()
    save_file(sd, tmp_path / "ckpt.safetensors")
    save_file(tiny_importance(sd), tmp_path / "imp.safetensors", metadata={"sambar_provenance": json.dumps({"granularity": "sample", "batch_size": 8, "num_batches": 3, "task_count": 1})})
    return tmp_path / "ckpt.safetensors", tmp_path / "imp.safetensors"


def test_init_inspect_verify(tmp_path):
    ckpt, imp = _ckpt(tmp_path)
    tasks = tmp_path / "tasks.yaml"
    tasks.write_text("- {name: reach-v3, instruction: reach the goal}\n- {name: push-v3, instruction: push the puck}\n")
    out = tmp_path / "b"
    r = runner.invoke(app, ["init", str(ckpt), "--out", str(out), "--importance", str(imp), "--tasks", str(tasks), "--pretrain-tasks", "10"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["inspect", str(out), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["task_count"] == {"pretrain": 10, "finetune": 0}
    assert [t["name"] for t in s["tasks"]] == ["reach-v3", "push-v3"]
    assert s["importance"]["provenance"]["granularity"] == "sample"
    assert s["importance"]["provenance"]["task_count"] == 10
    r = runner.invoke(app, ["inspect", str(out)])
    assert r.exit_code == 0 and "m = 10 pretraining" in r.output
    r = runner.invoke(app, ["verify", str(out)])
    assert r.exit_code == 0 and "OK" in r.output


def test_verify_fails_with_report(tmp_path):
    ckpt, imp = _ckpt(tmp_path)
    out = tmp_path / "b"
    assert runner.invoke(app, ["init", str(ckpt), "--out", str(out), "--importance", str(imp)]).exit_code == 0
    f = out / "model.safetensors"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 1
    f.write_bytes(bytes(raw))
    (out / "stray.bin").write_bytes(b"x")
    r = runner.invoke(app, ["verify", str(out)])
    assert r.exit_code == 1
    assert "model.safetensors: sha256 is" in r.output and "stray.bin: pickle file" in r.output


def test_init_refusals_write_nothing(tmp_path):
    ckpt, imp = _ckpt(tmp_path)
    half = tmp_path / "half.safetensors"
    save_file({k: v.half() for k, v in tiny_importance(tiny_state_dict()).items()}, half)
    cases = [
        (["--importance", str(half), "--pretrain-tasks", "1"], "must be stored as float32"),
        (["--importance", str(tmp_path / "missing.safetensors")], "missing.safetensors: file is missing"),
        (["--tasks", str(tmp_path / "nope.json")], "nope.json: no such task list"),
        (["--pretrain-tasks", "0", "--tasks", str(_tasks(tmp_path))], "--pretrain-tasks: 0 is fewer than the 1"),
    ]
    for extra, message in cases:
        out = tmp_path / "never"
        r = runner.invoke(app, ["init", str(ckpt), "--out", str(out), *extra])
        assert r.exit_code == 1, (extra, r.output)
        assert message in " ".join(r.output.split()), (extra, r.output)
        assert len(r.output.strip().splitlines()) <= 3  # a short message, no traceback
        assert not out.exists()
    pt = tmp_path / "model.pt"
    torch.save({"x": torch.zeros(1)}, pt)  # written here only to prove we refuse to read it
    r = runner.invoke(app, ["init", str(pt), "--out", str(tmp_path / "never")])
    assert r.exit_code == 1 and "pickle" in r.output


def _tasks(tmp_path: Path) -> Path:
    p = tmp_path / "t.json"
    p.write_text(json.dumps([{"name": "a", "instruction": "do a"}]))
    return p


def test_existing_output_needs_overwrite(tmp_path):
    ckpt, _ = _ckpt(tmp_path)
    out = tmp_path / "b"
    assert runner.invoke(app, ["init", str(ckpt), "--out", str(out)]).exit_code == 0
    before = (out / "sambar.json").read_text()
    r = runner.invoke(app, ["init", str(ckpt), "--out", str(out), "--family", "other"])
    assert r.exit_code == 1 and "already exists" in r.output
    assert (out / "sambar.json").read_text() == before
    assert runner.invoke(app, ["init", str(ckpt), "--out", str(out), "--family", "other", "--overwrite"]).exit_code == 0
    assert json.loads((out / "sambar.json").read_text())["policy"]["family"] == "other"


def test_console_script_is_installed(tmp_path):
    exe = shutil.which("sambar") or str(Path(sys.executable).parent / "sambar")
    r = subprocess.run([exe, "--version"], capture_output=True, text=True, check=False)
    assert r.returncode == 0 and r.stdout.startswith("sambar-artifacts ")
    r = subprocess.run([exe, "inspect", str(tmp_path / "nothing")], capture_output=True, text=True, check=False)
    assert r.returncode == 1 and "no such bundle directory" in r.stderr and "Traceback" not in r.stderr
