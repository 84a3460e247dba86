"""The architecture, enforced: a format floor without torch or network, one module that talks to the Hub."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOOR = ["constants", "errors", "spec", "tensorio", "atomic", "card", "bundle", "importance_file", "registry", "params"]
NETWORK = re.compile(r"^\s*(import|from)\s+(huggingface_hub|httpx|requests|urllib\.request|http\.client|socket)\b", re.M)


@pytest.mark.parametrize("module", FLOOR)
def test_format_floor_imports_neither_torch_nor_the_network(module):
    code = (
        f"import sys, sambar_artifacts.{module}\n"
        "bad = [m for m in ('torch', 'huggingface_hub', 'httpx', 'requests') if m in sys.modules]\n"
        "print(bad)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_only_the_hub_module_talks_to_the_network():
    talkers = []
    for path in sorted((ROOT / "sambar_artifacts").rglob("*.py")) + sorted((ROOT / "cli").rglob("*.py")):
        if NETWORK.search(path.read_text()):
            talkers.append(str(path.relative_to(ROOT)))
    # atomic.py records the host name of a lock holder (socket.gethostname), nothing else.
    assert set(talkers) <= {"sambar_artifacts/hub.py", "sambar_artifacts/atomic.py"}, talkers
    assert "sambar_artifacts/hub.py" in talkers
