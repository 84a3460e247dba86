"""One training stage end to end: `sambar fisher` / `sambar finetune`, methods, Ω̄ update, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from typer.testing import CliRunner

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.data import write_demos
from sambar_artifacts.errors import DemoError, ParameterError, SambarError, TrainingError
from sambar_artifacts.finetune import TrainConfig, finetune, fisher, pretrain
from sambar_cli.main import app

from .factories import synthetic_demos

runner = CliRunner()
FAST = dict(fisher_batches=4, batch_size=32)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A pretrained 2-task bundle and a new task's demos on disk (real LeRobot v3 files)."""
    root = tmp_path_factory.mktemp("world")
    pre = synthetic_demos({"a-v3": "do task a", "b-v3": "do task b"}, episodes=3)
    new = synthetic_demos({"c-v3": "do task c"}, episodes=3, seed=7)
    write_demos(root / "new-demos", list(new.episodes()))
    write_demos(root / "old-demos", list(pre.episodes()))
    pretrain(pre, out=root / "pre", config=TrainConfig(steps=150, lr=1e-3, **FAST), policy_config={"hidden": [32, 32]})
    return root


def test_pretrain_records_m_tasks_and_mean_importance(world):
    b = Bundle.load(world / "pre")
    assert b.verify() == []
    assert b.task_count.pretrain == 2 and b.task_count.finetune == 0
    prov = b.manifest.importance_provenance
    assert prov["task_count"] == 2 and prov["loss"] == "gaussian-nll" and prov["num_batches"] == 4
    assert set(b.importance) == {k for k in b.weights if not k.startswith("obs_")}  # buffers are frozen


def test_cli_finetune_end_to_end_updates_importance_with_eq_11(world, tmp_path):
    out = tmp_path / "ft"
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "new-demos"), "--task", "c-v3",
                            "--method", "sambar", "--steps", "60", "--fisher-batches", "4", "--batch-size", "32",
                            "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert runner.invoke(app, ["verify", str(out)]).exit_code == 0
    child, parent = Bundle.load(out), Bundle.load(world / "pre")
    assert child.task_count.pretrain == 2 and child.task_count.finetune == 1
    entry = child.tasks[-1]
    assert entry["name"] == "c-v3" and entry["instruction"] == "do task c" and entry["role"] == "finetune"
    assert entry["demos"]["sha256"] and entry["demos"]["episodes"] == 3
    assert entry["hyperparameters"]["method"]["rho"] == 0.02 and entry["hyperparameters"]["steps"] == 60
    assert child.lineage["parents"][0]["content_id"] == parent.content_id
    assert child.lineage["operation"] == {"kind": "finetune", "method": "sambar", "params": child.lineage["operation"]["params"]}
    # Ω̄₁ = (m Ω̄₀ + Ω₁) / (m + 1), Ω₁ estimated at θ*₀ on the new demos with the same draw
    omega, _ = fisher(parent, world / "new-demos", TrainConfig(**FAST))
    for k, v in omega.items():
        expected = (2 * parent.importance[k] + v) / 3
        torch.testing.assert_close(child.importance[k], expected, rtol=1e-5, atol=1e-12)
    assert child.manifest.importance_provenance["task_count"] == 3
    assert (tmp_path / "ft.metrics.jsonl").read_text().count("\n") >= 1
    # weights moved, frozen buffers did not
    assert not torch.equal(child.weights["mean.weight"], parent.weights["mean.weight"])
    assert torch.equal(child.weights["obs_mean"], parent.weights["obs_mean"])


def test_cli_fisher_writes_importance_with_provenance(world, tmp_path):
    out = tmp_path / "omega.safetensors"
    r = runner.invoke(app, ["fisher", str(world / "pre"), "--data", str(world / "new-demos"), "--out", str(out), "--batches", "3"])
    assert r.exit_code == 0, r.output
    from safetensors import safe_open

    with safe_open(str(out), "pt") as f:
        meta = json.loads(f.metadata()["sambar_provenance"])
        assert meta["num_batches"] == 3 and meta["granularity"] == "batch"
        assert all(f.get_tensor(k).dtype == torch.float32 for k in f.keys())


@pytest.mark.parametrize("method", ["sft", "l2", "ewc", "sambar-uniform", "retain"])
def test_every_method_produces_a_valid_bundle(world, tmp_path, method):
    child = finetune(world / "pre", world / "new-demos", task="c-v3", method=method, out=tmp_path / method, config=TrainConfig(steps=20, **FAST))
    assert Bundle.load(tmp_path / method).verify() == []
    assert child.tasks[-1]["method"] == method


@pytest.mark.parametrize(("variant", "base"), [("sambar-post", "sambar"), ("sambar-norm-post", "sambar-norm")])
def test_post_variants_update_importance_with_the_fisher_at_the_finetuned_weights(world, tmp_path, variant, base):
    cfg = TrainConfig(steps=40, **FAST)
    parent = Bundle.load(world / "pre")
    post = finetune(parent, world / "new-demos", task="c-v3", method=variant, out=tmp_path / "post", config=cfg)
    plain = finetune(parent, world / "new-demos", task="c-v3", method=base, out=tmp_path / "plain", config=cfg)
    # The stage itself is the base method's: the same weights.
    for k in plain.weights:
        assert torch.equal(post.weights[k], plain.weights[k])
    # Ω̄₁ = (m Ω̄₀ + Ω(θ*₁)) / (m + 1): the new task's Fisher at the finetuned weights, not at θ*₀.
    at_end, _ = fisher(tmp_path / "post", world / "new-demos", TrainConfig(**FAST))
    at_start, _ = fisher(parent, world / "new-demos", TrainConfig(**FAST))
    for k, v in at_end.items():
        torch.testing.assert_close(post.importance[k], (2 * parent.importance[k] + v) / 3, rtol=1e-5, atol=1e-12)
    assert any(not torch.allclose(at_end[k], at_start[k]) for k in at_end)
    assert post.tasks[-1]["method"] == variant and post.verify() == []


def test_retain_interpolates_between_start_and_sft(world, tmp_path):
    cfg = TrainConfig(steps=30, **FAST)
    parent = Bundle.load(world / "pre")
    sft = finetune(parent, world / "new-demos", task="c-v3", method="sft", out=tmp_path / "sft", config=cfg)
    ret = finetune(parent, world / "new-demos", task="c-v3", method="retain", method_params={"alpha": 0.25}, out=tmp_path / "ret", config=cfg)
    k = "mean.weight"
    expected = 0.75 * parent.weights[k] + 0.25 * sft.weights[k]
    torch.testing.assert_close(ret.weights[k], expected, rtol=1e-5, atol=1e-6)


def test_cotrain_uses_replay(world, tmp_path):
    with pytest.raises(TrainingError, match="needs replay=DEMOS"):
        finetune(world / "pre", world / "new-demos", task="c-v3", method="cotrain", out=tmp_path / "x", config=TrainConfig(steps=5, **FAST))
    child = finetune(world / "pre", world / "new-demos", task="c-v3", method="cotrain", replay=world / "old-demos", out=tmp_path / "co", config=TrainConfig(steps=10, **FAST))
    assert child.task_count.finetune == 1


def test_bad_inputs_write_nothing(world, tmp_path):
    out = tmp_path / "never"
    cfg = TrainConfig(steps=5, **FAST)
    with pytest.raises(SambarError, match="already in the task ledger"):
        finetune(world / "pre", world / "new-demos", task="a-v3", out=out, config=cfg)
    with pytest.raises(ParameterError, match="sambar: rho must be > 0"):
        finetune(world / "pre", world / "new-demos", task="c-v3", method_params={"rho": 0}, out=out, config=cfg)
    with pytest.raises(ParameterError, match="sambar: eps must be > 0"):
        finetune(world / "pre", world / "new-demos", task="c-v3", method_params={"eps": -1.0}, out=out, config=cfg)
    wrong = synthetic_demos({"d-v3": "do d"}, obs_dim=12)
    with pytest.raises(DemoError, match="observation size 12 does not match the policy's 39"):
        finetune(world / "pre", wrong, task="d-v3", out=out, config=cfg)
    with pytest.raises(TrainingError, match="loss is nan"):
        finetune(world / "pre", world / "new-demos", task="c-v3", method="sft", out=out, config=TrainConfig(steps=50, lr=1e30, **FAST))
    assert not out.exists()
    # a bundle without importance cannot run sambar, and the message says what makes one
    no_imp = Bundle.load(world / "pre")
    stripped = Bundle.create(no_imp.weights, policy=no_imp.policy, tasks=no_imp.tasks, task_count=no_imp.task_count)
    stripped.save(tmp_path / "noimp")
    with pytest.raises(TrainingError, match="sambar fisher"):
        finetune(tmp_path / "noimp", world / "new-demos", task="c-v3", out=out, config=cfg)
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "new-demos"), "--task", "c-v3", "--out", str(out), "--rho", "-1", "--no-progress"])
    assert r.exit_code == 1 and "sambar: --rho must be > 0" in r.output and not out.exists()  # the CLI names the flag


def test_training_settings_are_checked_as_declared_and_named_by_flag_in_the_cli(world, tmp_path):
    with pytest.raises(ParameterError, match=r"^TrainConfig: log_every must be >= 1, got 0$"):
        TrainConfig(log_every=0)  # once accepted, then a ZeroDivisionError mid-run
    with pytest.raises(ParameterError, match="TrainConfig: grad_clip must be > 0"):
        TrainConfig(grad_clip=0)
    with pytest.raises(ParameterError, match="TrainConfig: steps must be an integer"):
        TrainConfig(steps=2.5)
    assert TrainConfig(lr=1, grad_clip=2).lr == 1.0 and isinstance(TrainConfig(grad_clip=2).grad_clip, float)
    out = tmp_path / "never"
    r = runner.invoke(app, ["finetune", str(world / "pre"), "--data", str(world / "new-demos"), "--task", "c-v3", "--out", str(out), "--log-every", "0", "--no-progress"])
    assert r.exit_code == 1 and "--log-every must be >= 1, got 0" in r.output and "TrainConfig" not in r.output and not out.exists()


def test_pretrain_trains_on_the_configured_device(tmp_path):
    """pretrain() once ignored config.device and trained on the CPU whatever it said."""
    demos = synthetic_demos({"a-v3": "do a"}, episodes=1, length=8)
    if torch.cuda.is_available():
        pytest.skip("needs a machine without CUDA to see the device refused")
    with pytest.raises(TrainingError, match="cuda"):
        pretrain(demos, out=tmp_path / "p", config=TrainConfig(steps=2, fisher_batches=1, batch_size=4, device="cuda"))
    assert not (tmp_path / "p").exists()


def test_deterministic_under_seed(world, tmp_path):
    cfg = TrainConfig(steps=25, **FAST)
    a = finetune(world / "pre", world / "new-demos", task="c-v3", out=tmp_path / "a", config=cfg)
    b = finetune(world / "pre", world / "new-demos", task="c-v3", out=tmp_path / "b", config=cfg)
    assert all(torch.equal(a.weights[k], b.weights[k]) for k in a.weights)


def test_killed_run_resumes_bit_identical(world, tmp_path):
    common = ["finetune", str(world / "pre"), "--data", str(world / "new-demos"), "--task", "c-v3", "--method", "sambar",
              "--steps", "1500", "--fisher-batches", "4", "--batch-size", "32", "--checkpoint-every", "100", "--no-progress"]
    exe = [sys.executable, "-m", "sambar_cli.main"]
    # uninterrupted reference
    assert subprocess.run([*exe, *common, "--out", str(tmp_path / "ref")], capture_output=True).returncode == 0
    # a run killed after its first checkpoints
    out = tmp_path / "killed"
    proc = subprocess.Popen([*exe, *common, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "killed.ckpt" / "state.json"
    deadline = time.time() + 60
    while time.time() < deadline and not (ckpt.exists() and json.loads(ckpt.read_text())["step"] >= 200):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not out.exists(), "the run should have been killed mid-way"
    step = json.loads(ckpt.read_text())["step"]
    assert 200 <= step < 1500
    r = subprocess.run([*exe, *common, "--out", str(out), "--resume"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ref, res = Bundle.load(tmp_path / "ref"), Bundle.load(out)
    for k in ref.weights:
        assert torch.equal(ref.weights[k], res.weights[k]), k
    for k in ref.importance:
        assert torch.equal(ref.importance[k], res.importance[k]), k
    lines_ref = (tmp_path / "ref.metrics.jsonl").read_text().splitlines()
    lines_res = (tmp_path / "killed.metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in lines_ref] == [json.loads(x)["loss"] for x in lines_res]
    assert not (tmp_path / "killed.ckpt").exists()  # cleaned up after success


def test_close_stage_updates_importance_appends_the_task_and_saves(world, tmp_path):
    """The one stage close (finetune, torchrun and import-lerobot-checkpoint use it), on its own."""
    from sambar_artifacts.importance import accumulate_importance
    from sambar_artifacts.methods import get_method
    from sambar_artifacts.stage import close_stage

    parent = Bundle.load(world / "pre")
    omega, _ = fisher(parent, world / "new-demos", TrainConfig(**FAST))
    weights = {k: v + 0.5 for k, v in parent.state_dict().items()}
    ckpt = tmp_path / "child.ckpt"
    ckpt.mkdir()
    child = close_stage(parent, out=tmp_path / "child", task="c-v3", instruction="do task c", method=get_method("sambar"),
                        hyperparameters={"trainer": "elsewhere", "steps": 7}, weights=weights, prior=parent.importance.to_dict(),
                        task_importance=omega, checkpoint=ckpt)
    saved = Bundle.load(tmp_path / "child")
    assert saved.content_id == child.content_id and saved.verify() == []
    want = accumulate_importance(parent.importance.to_dict(), parent.task_count.total, omega)  # eq. (11), m = 2
    assert all(torch.equal(saved.importance[k], want[k]) for k in want)
    assert all(torch.equal(saved.weights[k], weights[k]) for k in weights)
    assert saved.task_count.pretrain == 2 and saved.task_count.finetune == 1
    entry = saved.tasks[-1]
    assert entry["name"] == "c-v3" and entry["method"] == "sambar" and entry["hyperparameters"] == {"trainer": "elsewhere", "steps": 7}
    assert saved.lineage["operation"] == {"kind": "finetune", "method": "sambar", "params": {"trainer": "elsewhere", "steps": 7}}
    assert not ckpt.exists()  # the stage's checkpoint goes once the child is saved
    with pytest.raises(SambarError, match="already exists"):  # never replaces what is there
        close_stage(parent, out=tmp_path / "child", task="c-v3", instruction="do task c", method=get_method("sft"), hyperparameters={}, weights=weights,
                    prior=parent.importance.to_dict(), task_importance=omega)
    assert Bundle.load(tmp_path / "child").content_id == child.content_id


def test_sambar_state_dtype_bfloat16_keeps_the_anchor_in_bf16_and_stays_close_to_fp32(world, tmp_path):
    """``--state-dtype bfloat16`` (a method parameter, so a CLI flag): θ* and q in bf16, u fp32,
    recorded in the ledger; the stage's weights stay within a few bf16 roundings of fp32 state's."""
    from sambar_artifacts.errors import ParameterError
    from sambar_artifacts.methods import get_method

    cfg = TrainConfig(steps=30, lr=1e-3, **FAST)
    runs = {}
    for dt in ("float32", "bfloat16"):
        finetune(world / "pre", world / "new-demos", task="c-v3", out=tmp_path / dt, method="sambar",
                 method_params={"state_dtype": dt}, config=cfg)
        runs[dt] = Bundle.load(tmp_path / dt)
        assert runs[dt].tasks[-1]["hyperparameters"]["method"]["state_dtype"] == dt
    m = get_method("sambar", state_dtype="bfloat16")
    lin = torch.nn.Linear(3, 2)
    anchor = {k: v.detach().clone() for k, v in lin.named_parameters()}
    m.start(lin, anchor, {k: torch.rand_like(v) for k, v in anchor.items()}, {k: torch.rand_like(v) for k, v in anchor.items()})
    dtypes = {k: v.dtype for k, v in m.state_tensors().items()}
    assert torch.bfloat16 in dtypes.values() and torch.float32 in dtypes.values(), dtypes  # θ*, q bf16; u fp32
    w32, w16 = runs["float32"].weights, runs["bfloat16"].weights
    diff = max((w32[k] - w16[k]).abs().max().item() for k in w32 if w32[k].is_floating_point())
    assert 0 < diff < 1e-2, diff
    with pytest.raises(ParameterError, match="state_dtype"):
        get_method("sambar", state_dtype="float16")


def test_sambar_ramp_runs_a_stage_logs_its_rho_and_is_refused_under_fsdp(world, tmp_path):
    from sambar_artifacts.stage import StageRequest, prepare_stage

    cfg = TrainConfig(steps=40, lr=1e-3, **FAST)
    finetune(world / "pre", world / "new-demos", task="c-v3", out=tmp_path / "ramp", method="sambar-ramp",
             method_params={"rho_max": 0.5}, config=cfg)
    rhos = [json.loads(x)["rho"] for x in (tmp_path / "ramp.metrics.jsonl").read_text().splitlines()]
    assert rhos[0] >= 0.02 and rhos[-1] > 0.02 and max(rhos) <= 0.5 and rhos == sorted(rhos)
    assert Bundle.load(tmp_path / "ramp").tasks[-1]["hyperparameters"]["method"]["rho_max"] == 0.5
    with pytest.raises(TrainingError, match="sambar-ramp.*strategy 'fsdp' shards; use strategy 'ddp' or 'none'"):
        prepare_stage(StageRequest(world / "pre", world / "new-demos", task="c-v3", out=tmp_path / "f", method="sambar-ramp", config=cfg, strategy="fsdp"))
