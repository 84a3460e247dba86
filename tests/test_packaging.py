"""The project installs as a normal wheel: library, CLI (as sambar_cli) and spec (as sambar_spec)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_wheel_contains_library_cli_and_spec(tmp_path):
    pytest.importorskip("setuptools")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("sambar_artifacts-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("sambar_artifacts/bundle.py", "sambar_artifacts/policies/builtin.py", "sambar_artifacts/sim/metaworld/suite.py", "sambar_artifacts/data/read.py",
                     "sambar_cli/main.py", "sambar_spec/manifest.schema.json", "sambar_spec/SPEC.md", "sambar_spec/examples/finetuned.json"):
        assert required in names, required
    assert not any(n.startswith(("cli/", "spec/", "tests/")) for n in names)  # no generic top-level names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "sambar = sambar_cli.main:app" in zipfile.ZipFile(wheel).read(entry).decode()


def _broken_plugin_dir(root: Path) -> Path:
    """A folder whose dist-info registers a pytest11 plugin with no module behind it.

    The shape of the Hub 1.x lane's failure (issue 29): the main venv's huggingface_hub 2.x
    registers ``huggingface_hub._pytest_plugin``, which the 1.x client first on PYTHONPATH lacks.
    """
    info = root / "broken_plugin-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[pytest11]\nbroken = sambar_no_such_module_xyz\n")
    return root


@pytest.mark.slow
def test_hub_1x_lane_collects_whatever_plugins_are_registered(tmp_path):
    """The Hub 1.x lane's pytest starts under its real 1.x client with a broken plugin registered.

    Runs .ci/hub-majors.sh itself (installing requirements/lock/hub1.txt into .hub1/ when it is
    not there yet, as the lane does) with ``--collect-only``; the control shows that the planted
    plugin does break a plain pytest, so the lane's passing is not vacuous.
    """
    plugins = _broken_plugin_dir(tmp_path / "plugins")
    env = {**os.environ, "PYTHONPATH": str(plugins), "PY": sys.executable}
    plain = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "tests/test_hubserver.py"],
                           cwd=ROOT, env=env, capture_output=True, text=True)
    assert plain.returncode != 0 and "sambar_no_such_module_xyz" in plain.stdout + plain.stderr
    lane = subprocess.run(["bash", ".ci/hub-majors.sh", "--collect-only"], cwd=ROOT, env=env, capture_output=True, text=True)
    out = lane.stdout + lane.stderr
    assert lane.returncode == 0, out[-3000:]
    assert "hub-majors: huggingface_hub 1." in out
    collected = re.search(r"(\d+) tests? collected", out)
    assert collected and int(collected.group(1)) >= 20, out[-2000:]


def test_make_demo_uses_the_portable_cpu_setting_the_library_declares():
    """`make demo` exports exactly machine.PORTABLE_CPU_ENV (one declaration, two places it is used)."""
    from sambar_artifacts.machine import PORTABLE_CPU_ENV

    text = (ROOT / "Makefile").read_text()
    line = next(x for x in text.splitlines() if x.startswith("PORTABLE_CPU_ENV :="))
    declared = dict(item.split("=", 1) for item in line.split(":=", 1)[1].split())
    assert declared == PORTABLE_CPU_ENV
    assert "$(PORTABLE_CPU_ENV) $(VENV)/bin/sambar quickstart" in text
