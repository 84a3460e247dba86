"""docs/lerobot.md as a new user walks it (issue 26): every marked block, as written, in order.

The blocks marked ``<!-- walk -->`` (``<!-- walk: hub -->`` for the push/pull one) run in an
empty folder: ``python`` blocks through the lane's Python, ``bash`` blocks through bash with
``sambar``, ``lerobot-train`` and ``python`` on PATH as the install makes them. Offline
(``HF_HUB_OFFLINE=1``) except the hub block, which talks to the test suite's local Hub server.
Then the results are checked: the bundles verify, Ω̄ of the imported child is eq. (11) exactly,
the exported folder loads strictly with the child's weights.

The main lane checks the page itself (the install from a checkout, the marked blocks).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.policies.lerobot import lerobot_available

DOC = Path(__file__).parent.parent / "docs" / "lerobot.md"
_BLOCK = re.compile(r"^<!-- walk(?:: (?P<tags>[\w ,-]+))? -->\n```(?P<lang>\w+)\n(?P<code>.*?)^```$", re.M | re.S)


def walk_blocks(text: str) -> list[tuple[str, str, set[str]]]:
    """(language, code, tags) of every marked block, in page order."""
    return [(m["lang"], m["code"], set((m["tags"] or "").replace(",", " ").split())) for m in _BLOCK.finditer(text)]


def test_the_page_installs_from_a_checkout_and_marks_its_walk():
    """Item 2: no `pip install 'sambar-artifacts[lerobot]'` (not on PyPI); a checkout install and a CPU-only torch."""
    from sambar_artifacts.policies.lerobot import INSTALL_HINT

    text = DOC.read_text()
    assert "pip install -e '.[lerobot" in text and "pip install -e '.[lerobot]'" in INSTALL_HINT
    assert "--index-url https://download.pytorch.org/whl/cpu" in text
    assert re.search(r"^pip install 'sambar-artifacts\[lerobot\]'", text, re.M) is None
    blocks = walk_blocks(text)
    langs = [b[0] for b in blocks]
    assert langs.count("python") >= 2 and langs.count("bash") >= 5 and any("hub" in b[2] for b in blocks)
    code = "\n".join(b[1] for b in blocks)
    for step in ("sambar init", "sambar fisher", "sambar finetune", "lerobot-train", "sambar import-lerobot-checkpoint",
                 "sambar eval", "sambar export", "sambar push", "--dataset.root="):
        assert step in code, step


@pytest.mark.lerobot
@pytest.mark.skipif(not lerobot_available() and os.environ.get("SAMBAR_LEROBOT_LANE") != "1", reason="lerobot is not installed (LeRobot lane only)")
def test_the_docs_walk_runs_as_written(tmp_path, hub):
    """Items 3, 4 and the walk: install → demos → policy → init → fisher → finetune → lerobot-train →
    import → eval → export → push, each block of docs/lerobot.md as written."""
    from sambar_artifacts.importance import accumulate_importance
    from sambar_artifacts.sim.metaworld.env import check_rendering

    check_rendering()  # MUJOCO_GL=egl: fails with the fix in the message rather than skipping
    shims = tmp_path / "bin"
    shims.mkdir()
    for name, target in (("python", ""), ("sambar", "-m sambar_cli"), ("lerobot-train", "-m lerobot.scripts.lerobot_train")):
        (shims / name).write_text(f'#!/bin/sh\nexec "{sys.executable}" {target} "$@"\n')
        (shims / name).chmod(0o755)
    work = tmp_path / "walk"
    work.mkdir()
    base_env = {**os.environ, "PATH": f"{shims}{os.pathsep}{os.environ['PATH']}", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    for i, (lang, code, tags) in enumerate(walk_blocks(DOC.read_text())):
        env = dict(base_env)
        if "hub" in tags:
            env.pop("HF_HUB_OFFLINE")
            env["HF_TOKEN"] = hub.token  # HF_ENDPOINT already points at the local server (tests/hub_fixtures.py)
        cmd = [sys.executable, "-c", code] if lang == "python" else ["bash", "-euo", "pipefail", "-c", code]
        res = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, f"block {i} ({lang}) of {DOC.name} failed:\n{code}\n--- output ---\n{(res.stdout + res.stderr)[-4000:]}"
        if "sambar export child" in code:
            assert "push_to_hub" not in res.stderr or "→ false" in res.stderr
            assert 'pretrained_backbone_weights: "ResNet18_Weights.IMAGENET1K_V1" → null' in res.stderr

    for name in ("child", "child-lt", "pulled-child"):
        assert Bundle.load(work / name).verify() == [], name
    child, base = Bundle.load(work / "child-lt"), Bundle.load(work / "base")
    assert [t["name"] for t in child.tasks] == ["reach-v3", "drawer-open-v3"] and child.task_count.total == 2
    expected = accumulate_importance(base.importance.to_dict(), 1, load_file(str(work / "omega.safetensors")))
    assert all(torch.equal(v, expected[k]) for k, v in child.importance.to_dict().items())
    import json

    opt = json.loads((work / "outputs/new-task/checkpoints/last/pretrained_model/train_config.json").read_text())["optimizer"]
    assert opt["bundle_content_id"] == base.content_id  # item 3: the anchor by content
    from lerobot.policies.act.modeling_act import ACTPolicy

    loaded = ACTPolicy.from_pretrained(work / "child-policy", strict=True)
    ours = Bundle.load(work / "child").weights
    assert all(torch.equal(v, ours[k]) for k, v in loaded.state_dict().items() if k in ours)
    assert Bundle.load(work / "pulled-child").content_id == Bundle.load(work / "child").content_id


def _lerobot_lane() -> bool:
    return lerobot_available() or os.environ.get("SAMBAR_LEROBOT_LANE") == "1"


@pytest.mark.lerobot
@pytest.mark.skipif(not _lerobot_lane(), reason="lerobot is not installed (LeRobot lane only)")
def test_a_depth_camera_the_policy_never_reads_is_not_read(tmp_path):
    """Item 6: a LeRobot-written video set with an RGB camera the ACT reads and a depth camera it does not:
    fisher and finetune work (the depth video is never opened); reading every feature still refuses it."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from typer.testing import CliRunner

    from sambar_artifacts.data import load_demos
    from sambar_artifacts.errors import DemoError
    from sambar_cli.main import app
    from tests.test_lerobot import tiny_act_folder

    feats = {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "observation.images.top": {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "observation.images.depth": {"dtype": "video", "shape": (32, 32, 1), "names": ["height", "width", "channels"], "info": {"is_depth_map": True}},
    }
    root = tmp_path / "demos"
    ds = LeRobotDataset.create(repo_id="local/depth", fps=10, features=feats, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(6):
            ds.add_frame({"observation.state": rng.normal(size=4).astype(np.float32), "action": rng.uniform(-1, 1, 2).astype(np.float32),
                          "observation.images.top": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                          "observation.images.depth": rng.integers(200, 2000, (32, 32, 1), dtype=np.uint16), "task": "push the puck"})
        ds.save_episode()
    ds.finalize()
    with pytest.raises(DemoError, match="depth-map video"):
        load_demos(root)  # every feature: the depth camera is refused (only RGB video decodes)
    # an ACT that reads the RGB camera only (tiny_act_folder takes every camera: hide the depth one while it looks)
    info_file = root / "meta/info.json"
    info = info_file.read_text()
    import json

    slim = json.loads(info)
    del slim["features"]["observation.images.depth"]
    info_file.write_text(json.dumps(slim))
    folder = tiny_act_folder(tmp_path / "act", root, image=True, chunk=3)
    info_file.write_text(info)
    runner = CliRunner()
    for args in (["init", folder, "-o", tmp_path / "b"],
                 ["fisher", tmp_path / "b", "--data", root, "-o", tmp_path / "o.safetensors", "--batches", 1, "--batch-size", 4],
                 ["finetune", tmp_path / "b", "--data", root, "--task", "push", "--instruction", "push the puck", "-o", tmp_path / "c",
                  "--method", "sft", "--steps", 1, "--batch-size", 4, "--no-progress"]):
        r = runner.invoke(app, [str(a) for a in args])
        assert r.exit_code == 0, (args[0], r.output)
