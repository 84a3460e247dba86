"""The main job, end to end at toy size: demos → pretrain → sft / sambar / cotrain → evaluate → summary."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from sambar_artifacts.experiments.quickstart import QuickstartConfig, run
from sambar_artifacts.finetune import TrainConfig



@pytest.mark.parametrize("family", ["mlp-mse", "mlp-gaussian", "mlp-flow"])
def test_quickstart_runs_every_method_and_writes_the_summary(tmp_path, family):
    cfg = QuickstartConfig(family=family,
        pretrain_tasks=("reach-v3",), new_task="drawer-close-v3", demo_episodes=2,
        pretrain=TrainConfig(steps=30, lr=1e-3, batch_size=32, fisher_batches=2),
        finetune=TrainConfig(steps=20, lr=1e-4, batch_size=32, fisher_batches=2), sambar_steps=20,
        eval_episodes=1, eval_seeds=1,
    )
    summary = run(tmp_path / "qs", cfg)
    assert set(summary["results"]) == {"pretrained", "sft", "sambar", "sambar-ramp", "cotrain"}
    from sambar_artifacts.bundle import Bundle

    assert Bundle.load(tmp_path / "qs" / "sambar-ramp").tasks[-1]["hyperparameters"]["method"]["rho_max"] == cfg.rho_max
    for row in summary["results"].values():
        assert 0.0 <= row["weighted_avg_sr"]["mean"] <= 1.0
    written = json.loads((tmp_path / "qs" / "summary.json").read_text())
    assert set(written["results"]) == set(summary["results"])
    assert (tmp_path / "qs" / "summary.png").stat().st_size > 0
    assert written["config"]["family"] == family and written["machine"]["torch_cpu_capability"]
    assert json.loads((tmp_path / "qs" / "sambar" / "sambar.json").read_text())["policy"]["family"] == family


def test_quickstart_refuses_an_unknown_family_before_any_demo(tmp_path):
    from sambar_cli.main import app

    res = CliRunner().invoke(app, ["quickstart", "--out", str(tmp_path / "qs"), "--family", "mlp-nope", "--no-progress"])
    assert res.exit_code != 0 and "mlp-nope" in res.output
    assert not (tmp_path / "qs").exists()
