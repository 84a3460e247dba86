"""The project installs as a normal wheel: library, CLI (as sambar_cli) and spec (as sambar_spec)."""

from __future__ import annotations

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
