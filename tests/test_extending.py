"""A separate package adds plug-ins through entry points: installed for real, then used (docs/extending.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sambar_artifacts.bundle import Bundle, TaskCount, task_entry

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "plugin"


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """The example plug-in installed with pip into its own directory (no network, no deps)."""
    target = tmp_path_factory.mktemp("site")
    build = tmp_path_factory.mktemp("build")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index", "--target", str(target), str(PLUGIN)],
        capture_output=True, text=True, cwd=build,
    )
    assert r.returncode == 0, r.stderr
    assert list(target.glob("sambar_example_plugin-*.dist-info"))
    return target


def _run(plugin_path: Path, *args: str, code: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugin_path), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "sambar_cli.main", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


def test_registries_list_the_installed_plugins(plugin_path):
    r = _run(plugin_path, code=(
        "from sambar_artifacts.methods import METHODS; from sambar_artifacts.merge import METHODS as M;"
        "print(METHODS.names()[-1], M.names()[-1], METHODS.get('shrink').params()['kappa'].default)"
    ))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["shrink", "median", "0.01"]


def test_plugin_method_is_listed_and_its_parameter_becomes_a_flag(plugin_path):
    r = _run(plugin_path, "methods", "--json")
    assert r.returncode == 0, r.stderr
    shrink = next(m for m in json.loads(r.stdout) if m["name"] == "shrink")
    assert shrink["params"][0]["name"] == "kappa" and shrink["params"][0]["range"] == "in [0, 1]"
    r = _run(plugin_path, "finetune", "--help")
    assert "--kappa" in r.stdout


def _bundle(path: Path, seed: int) -> Path:
    g = torch.Generator().manual_seed(seed)
    Bundle.create({"w": torch.randn(4, 3, generator=g)}, policy={"family": "generic", "config": {}},
                  tasks=[task_entry("t", "t", "pretrain")], task_count=TaskCount(1, 0)).save(path)
    return path


def test_plugin_merge_method_merges_through_the_cli(plugin_path, tmp_path):
    paths = [_bundle(tmp_path / f"b{i}", i) for i in range(3)]
    r = _run(plugin_path, "merge", *map(str, paths), "--method", "median", "--out", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    got = Bundle.load(tmp_path / "m").weights["w"]
    want = torch.stack([Bundle.load(p).weights["w"] for p in paths]).median(0).values
    assert torch.equal(got, want)


def test_without_the_plugin_the_name_is_unknown(tmp_path):
    paths = [_bundle(tmp_path / f"b{i}", i) for i in range(3)]
    r = subprocess.run([sys.executable, "-m", "sambar_cli.main", "merge", *map(str, paths), "--method", "median", "--out", str(tmp_path / "m")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "unknown merge method 'median'" in r.stderr and not (tmp_path / "m").exists()


def test_plugin_family_and_suite_run_the_whole_path_with_the_plugin_method(plugin_path, tmp_path):
    """demos → pretrain (plug-in family on the plug-in suite) → finetune (plug-in method) → eval."""
    steps = [
        ("pretrain", "--suite", "point-reach", "--tasks", "reach-left,reach-right", "--episodes", "6", "--steps", "60",
         "--fisher-batches", "2", "--family", "small-gaussian", "--out", str(tmp_path / "pre"), "--no-progress"),
        ("demos", "generate", "--suite", "point-reach", "--task", "reach-up", "--episodes", "6", "--out", str(tmp_path / "up")),
        ("finetune", str(tmp_path / "pre"), "--data", str(tmp_path / "up"), "--task", "reach-up", "--method", "shrink",
         "--kappa", "0.05", "--steps", "40", "--fisher-batches", "2", "--out", str(tmp_path / "ft"), "--no-progress"),
        ("eval", str(tmp_path / "ft"), "--suite", "point-reach", "--tasks", "all", "--episodes", "2", "--seeds", "1", "--json"),
    ]
    outputs = []
    for args in steps:
        r = _run(plugin_path, *args)
        assert r.returncode == 0, (args[0], r.stdout + r.stderr)
        outputs.append(r.stdout)
    pre, ft = Bundle.load(tmp_path / "pre"), Bundle.load(tmp_path / "ft")
    assert pre.policy["family"] == "small-gaussian" and pre.policy["config"]["hidden"] == [32]
    op = ft.lineage["operation"]
    assert op["method"] == "shrink" and op["params"]["method"] == {"kappa": 0.05}
    assert ft.verify() == []
    record = json.loads(outputs[-1][outputs[-1].index("{"):])["evaluation"]
    assert set(record["per_task"]) == {"reach-left", "reach-right", "reach-up"}
